//! A velocity-free estimate of each vehicle's unmodelled acceleration, an extension beyond the
//! paper (docs/disturbance.md).
//!
//! The paper's law has no integral action: a constant unmodelled acceleration `d_j` (drag, wind,
//! a wrong mass or `T_max`) leaves a velocity error `(λ/k_d) mean(d)` and a formation offset. An
//! extended-state observer on the vehicle's position recovers `d_j` from what the law already
//! reads (position, attitude) and what the service itself commands (the thrust):
//!
//! `p̂̇ = v̂ + 3ω (p − p̂)`, `v̂̇ = a_c + d̂ + 3ω² (p − p̂)`, `d̂̇ = ω³ (p − p̂)`,
//! with `a_c = g e3 − (T/m) R(q)ᵀ e3`,
//!
//! whose error dynamics have the triple pole `−ω` (`ω` the configured bandwidth). The law's
//! intermediary control is then realised as `F − sat(d̂)` (`sat` limits the norm to `max_mps2`),
//! so that the plant sees `F + (d − sat(d̂))` and, once `d̂ = d`, the paper's closed loop again.
//! The estimate enters the thrust and the desired attitude, not the feedforward rate
//! `ω_d = Ξ Ḟ` (docs/disturbance.md §3 says why).
//! `v̂` is an internal state of the observer; it never comes from a velocity measurement and the
//! law does not feed it back.

use nalgebra::{Matrix3, Vector3};
use serde::{Deserialize, Serialize};

type V3 = Vector3<f64>;
type M3 = Matrix3<f64>;

/// Largest observer bandwidth accepted, rad/s. The closed loop at 50 Hz with a 50 ms rate loop,
/// 50 ms motor lag and a tick of setpoint delay stays stable to 12 rad/s and is unstable at 20
/// (gcs/tests/disturbance_linear.rs); beyond 15 the margin is gone.
pub const MAX_BANDWIDTH_RADPS: f64 = 15.0;

/// The `[disturbance]` settings.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ObserverConfig {
    /// `ω` of the observer's triple pole, rad/s.
    pub bandwidth_radps: f64,
    /// Largest `‖sat(d̂)‖` fed to the law, m/s².
    pub max_mps2: f64,
}

/// Why observer settings cannot be used.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ObserverError {
    #[error("bandwidth_radps = {0} must be finite and in (0, {MAX_BANDWIDTH_RADPS}] rad/s")]
    Bandwidth(f64),
    #[error("max_mps2 = {0} must be finite and in [0, g)")]
    Max(f64),
}

impl ObserverConfig {
    /// Checks the settings against gravity `g_mps2` (the compensation alone must not be able to
    /// cancel gravity, or (8) could fail).
    pub fn validate(&self, g_mps2: f64) -> Result<(), ObserverError> {
        if !(self.bandwidth_radps.is_finite()
            && self.bandwidth_radps > 0.0
            && self.bandwidth_radps <= MAX_BANDWIDTH_RADPS)
        {
            return Err(ObserverError::Bandwidth(self.bandwidth_radps));
        }
        if !(self.max_mps2.is_finite() && self.max_mps2 >= 0.0 && self.max_mps2 < g_mps2) {
            return Err(ObserverError::Max(self.max_mps2));
        }
        Ok(())
    }

    /// Gains `(l1, l2, l3) = (3ω, 3ω², ω³)`: `(s + ω)³` as the error's characteristic polynomial.
    #[inline]
    pub fn gains(&self) -> (f64, f64, f64) {
        let w = self.bandwidth_radps;
        (3.0 * w, 3.0 * w * w, w * w * w)
    }
}

/// The observer's state for one vehicle: position, velocity and disturbance estimates.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ObserverState {
    pub p_hat: V3,
    pub v_hat: V3,
    pub d_hat: V3,
}

impl ObserverState {
    /// At engagement: the measured position, the velocity the vehicle is asked to fly (its best
    /// guess without a measurement) and no disturbance.
    pub fn engage(p_m: &V3, v_guess_mps: &V3) -> Self {
        Self {
            p_hat: *p_m,
            v_hat: *v_guess_mps,
            d_hat: V3::zeros(),
        }
    }
}

/// `sat(d) = d min(1, max/‖d‖)`: the estimate the law compensates, limited in norm so that
/// `‖F − sat(d̂)‖` keeps the bound the gain check reports.
#[inline]
pub fn saturate(d: &V3, max_mps2: f64) -> V3 {
    let n = d.norm();
    if n <= max_mps2 {
        *d
    } else {
        d * (max_mps2 / n)
    }
}

/// The commanded acceleration `a_c = g e3 − (T/m) R(q)ᵀ e3` (eq. (1) with the thrust the service
/// sends): `r_q` is `R(q)` (inertial into body), so `R(q)ᵀ e3` is its third row.
#[inline]
pub fn commanded_accel(g_mps2: f64, thrust_n: f64, mass_kg: f64, r_q: &M3) -> V3 {
    let z_body_in_ned = V3::new(r_q[(2, 0)], r_q[(2, 1)], r_q[(2, 2)]);
    V3::new(0.0, 0.0, g_mps2) - z_body_in_ned * (thrust_n / mass_kg)
}

/// The observer's time derivative at measured position `p_m` under commanded acceleration `a_c`.
#[inline]
pub fn state_dot(cfg: &ObserverConfig, s: &ObserverState, p_m: &V3, a_c: &V3) -> ObserverState {
    let (l1, l2, l3) = cfg.gains();
    let e = p_m - s.p_hat;
    ObserverState {
        p_hat: s.v_hat + e * l1,
        v_hat: a_c + s.d_hat + e * l2,
        d_hat: e * l3,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cfg() -> ObserverConfig {
        ObserverConfig {
            bandwidth_radps: 3.0,
            max_mps2: 2.0,
        }
    }

    /// Integrates the observer along a known trajectory with a constant disturbance: the
    /// estimate converges to it, from positions and the commanded acceleration alone.
    #[test]
    fn a_constant_disturbance_is_recovered_from_positions() {
        let c = cfg();
        let d_true = V3::new(-0.7, 0.3, 0.5);
        let a_c = V3::new(0.2, 0.0, -0.1);
        let (mut p, mut v) = (V3::new(1.0, 2.0, -3.0), V3::new(0.5, -0.2, 0.0));
        let mut s = ObserverState::engage(&p, &V3::zeros());
        let dt = 1e-3;
        for _ in 0..10_000 {
            let ds = state_dot(&c, &s, &p, &a_c);
            s.p_hat += ds.p_hat * dt;
            s.v_hat += ds.v_hat * dt;
            s.d_hat += ds.d_hat * dt;
            v += (a_c + d_true) * dt;
            p += v * dt;
        }
        assert!((s.d_hat - d_true).norm() < 1e-3, "d̂ = {:?}", s.d_hat);
        assert!((s.v_hat - v).norm() < 1e-3);
    }

    #[test]
    fn saturation_limits_the_norm_and_keeps_the_direction() {
        let d = V3::new(3.0, -1.0, 2.0);
        let s = saturate(&d, 2.0);
        assert!((s.norm() - 2.0).abs() < 1e-12);
        assert!((s.normalize() - d.normalize()).norm() < 1e-12);
        let small = V3::new(0.1, 0.2, 0.3);
        assert_eq!(saturate(&small, 2.0), small);
    }

    #[test]
    fn commanded_accel_of_a_level_hover_is_zero() {
        let r = M3::identity();
        assert!(commanded_accel(9.8, 9.8 * 1.5, 1.5, &r).norm() < 1e-12);
        assert!(cfg().validate(9.8).is_ok());
        assert!(ObserverConfig {
            max_mps2: 9.8,
            ..cfg()
        }
        .validate(9.8)
        .is_err());
        assert!(ObserverConfig {
            bandwidth_radps: f64::NAN,
            ..cfg()
        }
        .validate(9.8)
        .is_err());
    }
}
