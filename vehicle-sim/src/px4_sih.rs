//! PX4 v1.15 SIH's default quadrotor (airframe `sihsim_quadx`, SIH_VEHICLE_TYPE 0) as a
//! vehicle-sim airframe, and PX4's default multicopter rate-loop gains converted into
//! vehicle-sim's angular-acceleration units, so that `--airframe px4-sih` flies and answers a rate
//! setpoint the way a PX4 SIH instance does. Pure data and arithmetic.
//!
//! SIH's quadrotor (PX4 `src/modules/simulation/simulator_sih/sih.cpp`, `sih_params.c`):
//! - four rotors of SIH_T_MAX = 5 N: thrust `T_MAX Σ u_i` along body −z, each `u_i` in [0, 1];
//! - roll torque `L_ROLL T_MAX (−u0 + u1 + u2 − u3)`, pitch `L_PITCH T_MAX (u0 − u1 + u2 − u3)`,
//!   yaw `Q_MAX (u0 + u1 − u2 − u3)`, with SIH_L_ROLL = SIH_L_PITCH = 0.2 m, SIH_Q_MAX = 0.1 N m;
//! - drag `−KDV v_air` (earth frame, linear, SIH_KDV = 1 N/(m/s)) and angular damping
//!   `−KDW ω` (body frame, SIH_KDW = 0.025 N m/(rad/s));
//! - every motor lags its command with the time constant SIH_T_TAU = 0.05 s;
//! - SIH_MASS = 1 kg, inertia diag(SIH_IXX, SIH_IYY, SIH_IZZ) = (0.025, 0.025, 0.030) kg m².
//!
//! PX4's control allocation (`ControlAllocationPseudoInverse`, roll/pitch/yaw normalised) turns
//! one unit of normalised roll or pitch torque into motor deltas of ±√2/2 for rotors at
//! (±1, ±1) (the scale `√(‖column‖² / (n/2))`), one unit of yaw into ±1 (the column's maximum),
//! and a collective thrust `t` into `u_i = t`. One unit of the rate controller's output is
//! therefore `4 (√2/2) L T_MAX` N m in roll and pitch and `4 Q_MAX` N m in yaw, and a PX4 gain
//! becomes a vehicle-sim gain as `gain × torque_per_unit / inertia`.

use std::f64::consts::FRAC_1_SQRT_2;

use nalgebra::{Matrix3, Vector3};

use crate::model::VehicleParams;
use crate::rate_control::RateGains;
use crate::vehicle::Airframe;

/// SIH's per-mass linear drag (SIH_KDV / SIH_MASS), N/(m/s) per kg: what the built-in `ground`
/// and `hover` quadrotors use too.
pub const DRAG_N_PER_MPS_PER_KG: f64 = 1.0;

/// The SIH_* parameters of a SIH quadrotor.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SihQuad {
    /// SIH_MASS.
    pub mass_kg: f64,
    /// SIH_IXX, SIH_IYY, SIH_IZZ (the cross terms are 0).
    pub inertia_kgm2: [f64; 3],
    /// SIH_T_MAX: one rotor at full throttle.
    pub rotor_thrust_max_n: f64,
    /// SIH_Q_MAX: one rotor's reaction torque at full throttle.
    pub rotor_torque_max_nm: f64,
    /// SIH_L_ROLL, SIH_L_PITCH.
    pub arm_roll_m: f64,
    pub arm_pitch_m: f64,
    /// SIH_KDV.
    pub drag_n_per_mps: f64,
    /// SIH_KDW.
    pub angular_drag_nm_per_radps: f64,
    /// SIH_T_TAU.
    pub motor_tau_s: f64,
}

/// PX4 v1.15's defaults for `sihsim_quadx` (the airframe file sets none of these).
pub const SIHSIM_QUADX: SihQuad = SihQuad {
    mass_kg: 1.0,
    inertia_kgm2: [0.025, 0.025, 0.030],
    rotor_thrust_max_n: 5.0,
    rotor_torque_max_nm: 0.1,
    arm_roll_m: 0.2,
    arm_pitch_m: 0.2,
    drag_n_per_mps: 1.0,
    angular_drag_nm_per_radps: 0.025,
    motor_tau_s: 0.05,
};

impl SihQuad {
    /// All four rotors at full throttle, N.
    pub fn thrust_max_n(&self) -> f64 {
        4.0 * self.rotor_thrust_max_n
    }

    /// Body torque, N m, produced by one unit of PX4's normalised torque through PX4's control
    /// allocation and SIH's mixer (see the module header).
    pub fn torque_per_unit_nm(&self) -> Vector3<f64> {
        let t = self.rotor_thrust_max_n;
        Vector3::new(
            4.0 * FRAC_1_SQRT_2 * self.arm_roll_m * t,
            4.0 * FRAC_1_SQRT_2 * self.arm_pitch_m * t,
            4.0 * self.rotor_torque_max_nm,
        )
    }

    /// The largest torque SIH's mixer gives at hover: two rotors at full throttle, two at zero
    /// (`2 L T_MAX` in roll/pitch, `2 Q_MAX` in yaw), N m.
    pub fn torque_max_nm(&self) -> Vector3<f64> {
        Vector3::new(
            2.0 * self.arm_roll_m * self.rotor_thrust_max_n,
            2.0 * self.arm_pitch_m * self.rotor_thrust_max_n,
            2.0 * self.rotor_torque_max_nm,
        )
    }

    /// The airframe vehicle-sim flies: ground at z = 0, g = 9.81 m/s².
    pub fn airframe(&self) -> Airframe {
        Airframe {
            params: VehicleParams {
                mass_kg: self.mass_kg,
                inertia_kgm2: Matrix3::from_diagonal(&Vector3::from(self.inertia_kgm2)),
                thrust_max_n: self.thrust_max_n(),
                torque_max_nm: self.torque_max_nm(),
                gravity_mps2: 9.81,
            },
            motor_tau_s: self.motor_tau_s,
            drag_n_per_mps: self.drag_n_per_mps,
            angular_drag_nm_per_radps: self.angular_drag_nm_per_radps,
            ground_z_m: Some(0.0),
        }
    }

    /// PX4's rate gains `px4` in vehicle-sim's units for this airframe.
    pub fn rate_gains(&self, px4: &Px4RateGains) -> RateGains {
        let per_unit = self.torque_per_unit_nm();
        let to_accel =
            |k: [f64; 3]| Vector3::from_fn(|a, _| k[a] * per_unit[a] / self.inertia_kgm2[a]);
        RateGains {
            p: to_accel(px4.p),
            i: to_accel(px4.i),
            d: to_accel(px4.d),
            ff: to_accel(px4.ff),
            i_limit: to_accel(px4.integrator_limit),
        }
    }
}

/// PX4's multicopter rate-loop gains, in PX4's units (normalised torque per rad/s and so on),
/// roll, pitch, yaw. MC_*RATE_K multiplies P, I and D and is folded in.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Px4RateGains {
    pub p: [f64; 3],
    pub i: [f64; 3],
    pub d: [f64; 3],
    pub ff: [f64; 3],
    /// MC_RR_INT_LIM, MC_PR_INT_LIM, MC_YR_INT_LIM.
    pub integrator_limit: [f64; 3],
}

/// PX4 v1.15's defaults (`mc_rate_control_params.c`; MC_*RATE_K = 1).
pub const PX4_V1_15_RATE_GAINS: Px4RateGains = Px4RateGains {
    p: [0.15, 0.15, 0.2],
    i: [0.2, 0.2, 0.1],
    d: [0.003, 0.003, 0.0],
    ff: [0.0, 0.0, 0.0],
    integrator_limit: [0.3, 0.3, 0.3],
};

/// The `px4-sih` airframe.
pub fn airframe() -> Airframe {
    SIHSIM_QUADX.airframe()
}

/// The `px4-sih` rate gains: PX4 v1.15's defaults on SIH's default quadrotor.
pub fn rate_gains() -> RateGains {
    SIHSIM_QUADX.rate_gains(&PX4_V1_15_RATE_GAINS)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn one_unit_of_roll_torque_is_the_allocated_motor_deltas_through_the_sih_mixer() {
        // PX4's allocation for rotors 0..3 at (1,1), (-1,-1), (1,-1), (-1,1): a unit roll command
        // moves the motors by ±√2/2 with SIH's signs (−, +, +, −).
        let q = SIHSIM_QUADX;
        let du = [-FRAC_1_SQRT_2, FRAC_1_SQRT_2, FRAC_1_SQRT_2, -FRAC_1_SQRT_2];
        let roll = q.arm_roll_m * q.rotor_thrust_max_n * (-du[0] + du[1] + du[2] - du[3]);
        assert!((q.torque_per_unit_nm().x - roll).abs() < 1e-12);
        let yaw = q.rotor_torque_max_nm * (1.0 + 1.0 + 1.0 + 1.0);
        assert!((q.torque_per_unit_nm().z - yaw).abs() < 1e-12);
    }

    #[test]
    fn converted_gains_give_the_same_torque_as_px4_for_the_same_error() {
        let q = SIHSIM_QUADX;
        let g = rate_gains();
        let error = 0.3;
        for axis in 0..3 {
            let px4_torque = PX4_V1_15_RATE_GAINS.p[axis] * error * q.torque_per_unit_nm()[axis];
            let sim_torque = g.p[axis] * error * q.inertia_kgm2[axis];
            assert!((px4_torque - sim_torque).abs() < 1e-12, "axis {axis}");
        }
    }

    #[test]
    fn the_airframe_has_sih_mass_thrust_drag_and_lag() {
        let a = airframe();
        assert_eq!(a.params.mass_kg, 1.0);
        assert_eq!(a.params.thrust_max_n, 20.0);
        assert_eq!(a.drag_n_per_mps, 1.0);
        assert_eq!(a.angular_drag_nm_per_radps, 0.025);
        assert_eq!(a.motor_tau_s, 0.05);
        assert_eq!(
            a.params.inertia_kgm2.diagonal(),
            Vector3::new(0.025, 0.025, 0.030)
        );
    }
}
