//! Body-rate PID with feed-forward, shaped like PX4's `RateControl` (`src/lib/rate_control/`).
//!
//! PX4 closes the body rates with `torque = P e + I ∫e − D ω̇ + FF ω_sp` per axis, in normalised
//! torque units. Here the same structure works in angular acceleration (rad/s²) so that one set of
//! gains gives the same closed loop on vehicles of different inertia; [`torque_from_accel`] turns
//! the demand into N·m for a given inertia. Pure: no clock, the caller passes `dt`.
//!
//! With only the P term and a first-order motor lag `τ_m`, the loop is
//! `τ_m s² + s + P = 0`: the default `P = 20 /s` with `τ_m = 0.02 s` gives a damping ratio of 0.79
//! and a 63 % rise in about `1/P + τ_m` = 70 ms ([`RateGains::time_constant_s`]).

use nalgebra::{Matrix3, Vector3};

/// Per-axis gains (roll, pitch, yaw about body FRD), in angular-acceleration units.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RateGains {
    /// rad/s² per rad/s of rate error.
    pub p: Vector3<f64>,
    /// rad/s² per rad of integrated rate error.
    pub i: Vector3<f64>,
    /// rad/s² per rad/s² of measured angular acceleration (damping on the derivative of the
    /// measurement, as PX4 does, so that setpoint steps do not kick).
    pub d: Vector3<f64>,
    /// rad/s² per rad/s of rate setpoint.
    pub ff: Vector3<f64>,
    /// Largest magnitude of the integral term, rad/s².
    pub i_limit: Vector3<f64>,
}

impl Default for RateGains {
    /// The values used for every simulated vehicle unless a scenario says otherwise:
    /// roll/pitch P 20, I 10, D 0, FF 0; yaw P 10, I 5, D 0, FF 0; integral limit 10 rad/s².
    /// PX4's default FF is also 0; a non-zero FF only helps against rate-proportional drag,
    /// which this model lacks.
    fn default() -> Self {
        Self {
            p: Vector3::new(20.0, 20.0, 10.0),
            i: Vector3::new(10.0, 10.0, 5.0),
            d: Vector3::zeros(),
            ff: Vector3::zeros(),
            i_limit: Vector3::repeat(10.0),
        }
    }
}

impl RateGains {
    /// Nominal 63 % rise time of the roll/pitch loop behind a motor lag of `motor_tau_s`.
    pub fn time_constant_s(&self, motor_tau_s: f64) -> f64 {
        1.0 / self.p.x + motor_tau_s
    }
}

/// The rate loop's state: the integrator, and whether the last output saturated (anti-windup).
#[derive(Debug, Clone, Default)]
pub struct RateControl {
    pub gains: RateGains,
    integral: Vector3<f64>,
    saturated_pos: [bool; 3],
    saturated_neg: [bool; 3],
}

impl RateControl {
    pub fn new(gains: RateGains) -> Self {
        Self {
            gains,
            ..Self::default()
        }
    }

    /// Tells the controller which axes hit their torque limit on the last output, so that the
    /// integrator stops growing in the saturated direction (PX4's `setSaturationStatus`).
    pub fn set_saturation(&mut self, positive: [bool; 3], negative: [bool; 3]) {
        self.saturated_pos = positive;
        self.saturated_neg = negative;
    }

    pub fn reset_integral(&mut self) {
        self.integral = Vector3::zeros();
    }

    pub fn integral(&self) -> Vector3<f64> {
        self.integral
    }

    /// Angular-acceleration demand, rad/s², for the measured `rate`, its derivative
    /// `angular_accel` and the setpoint `rate_sp` (all body FRD). `landed` freezes the integrator
    /// so that it does not wind up against the ground.
    pub fn update(
        &mut self,
        rate: &Vector3<f64>,
        rate_sp: &Vector3<f64>,
        angular_accel: &Vector3<f64>,
        dt_s: f64,
        landed: bool,
    ) -> Vector3<f64> {
        let g = &self.gains;
        let error = rate_sp - rate;
        let out = g.p.component_mul(&error) + self.integral - g.d.component_mul(angular_accel)
            + g.ff.component_mul(rate_sp);
        if !landed && dt_s > 0.0 {
            for axis in 0..3 {
                let e = error[axis];
                if (self.saturated_pos[axis] && e > 0.0) || (self.saturated_neg[axis] && e < 0.0) {
                    continue;
                }
                let lim = g.i_limit[axis];
                self.integral[axis] = (self.integral[axis] + g.i[axis] * e * dt_s).clamp(-lim, lim);
            }
        }
        out
    }
}

/// Torque, N·m, that produces the angular acceleration `accel` at rate `w` for a body of inertia
/// `inertia`: `I α + ω × I ω` (the gyroscopic term is cancelled so that axes do not couple).
pub fn torque_from_accel(
    inertia: &Matrix3<f64>,
    w: &Vector3<f64>,
    accel: &Vector3<f64>,
) -> Vector3<f64> {
    inertia * accel + w.cross(&(inertia * w))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn zero_error_and_zero_setpoint_give_zero_output() {
        let mut rc = RateControl::new(RateGains::default());
        let out = rc.update(
            &Vector3::zeros(),
            &Vector3::zeros(),
            &Vector3::zeros(),
            0.004,
            false,
        );
        assert_eq!(out, Vector3::zeros());
    }

    #[test]
    fn proportional_term_has_the_sign_of_the_error() {
        let mut rc = RateControl::new(RateGains::default());
        let out = rc.update(
            &Vector3::zeros(),
            &Vector3::new(1.0, -0.5, 0.2),
            &Vector3::zeros(),
            0.0,
            false,
        );
        assert!((out.x - 20.0).abs() < 1e-12);
        assert!((out.y + 10.0).abs() < 1e-12);
        assert!((out.z - 2.0).abs() < 1e-12);
    }

    #[test]
    fn integrator_grows_is_limited_and_freezes_when_landed_or_saturated() {
        let mut rc = RateControl::new(RateGains::default());
        let sp = Vector3::new(1.0, 0.0, 0.0);
        for _ in 0..1000 {
            rc.update(&Vector3::zeros(), &sp, &Vector3::zeros(), 0.01, false);
        }
        assert!(
            (rc.integral().x - 10.0).abs() < 1e-12,
            "{}",
            rc.integral().x
        );

        rc.reset_integral();
        rc.update(&Vector3::zeros(), &sp, &Vector3::zeros(), 0.01, true);
        assert_eq!(rc.integral(), Vector3::zeros());

        rc.set_saturation([true, false, false], [false; 3]);
        rc.update(&Vector3::zeros(), &sp, &Vector3::zeros(), 0.01, false);
        assert_eq!(rc.integral().x, 0.0);
        rc.update(&Vector3::zeros(), &(-sp), &Vector3::zeros(), 0.01, false);
        assert!(rc.integral().x < 0.0, "unwinding is allowed");
    }

    #[test]
    fn derivative_opposes_measured_acceleration_and_ff_follows_setpoint() {
        let gains = RateGains {
            p: Vector3::zeros(),
            i: Vector3::zeros(),
            d: Vector3::repeat(0.1),
            ff: Vector3::repeat(0.5),
            ..RateGains::default()
        };
        let mut rc = RateControl::new(gains);
        let out = rc.update(
            &Vector3::zeros(),
            &Vector3::new(2.0, 0.0, 0.0),
            &Vector3::new(0.0, 10.0, 0.0),
            0.004,
            false,
        );
        assert!((out - Vector3::new(1.0, -1.0, 0.0)).norm() < 1e-12);
    }

    #[test]
    fn torque_cancels_gyroscopic_coupling() {
        let inertia = Matrix3::from_diagonal(&Vector3::new(0.1, 0.2, 0.3));
        let w = Vector3::new(1.0, 2.0, 0.5);
        let tau = torque_from_accel(&inertia, &w, &Vector3::zeros());
        // I ω̇ = τ − ω × I ω = 0: no acceleration results.
        assert!((tau - w.cross(&(inertia * w))).norm() < 1e-12);
    }
}
