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
//! whose error dynamics have the triple pole `−ω` (`ω` the configured bandwidth). That model
//! takes `d` as constant and lags a changing one by about `3ḋ/ω`; the `ramp` model adds an
//! estimate `ŝ` of `ḋ` (`d̂̇ = ŝ + 4ω³ (p − p̂)`, `ŝ̇ = ω⁴ (p − p̂)`, gains `4ω, 6ω²` on the first
//! two), with the quadruple pole `−ω`: its error is of second order in `s/ω` (about `6 s²/ω²`
//! below the bandwidth) instead of first, which is what gusts and a wandering estimator bias
//! need (docs/disturbance.md §2). The law's
//! intermediary control is then realised as `F − sat(d̂)` (`sat` limits the norm to `max_mps2`),
//! so that the plant sees `F + (d − sat(d̂))` and, once `d̂ = d`, the paper's closed loop again.
//! The estimate enters the thrust and the desired attitude, not the feedforward rate
//! `ω_d = Ξ Ḟ` (docs/disturbance.md §3 says why).
//! `v̂` is an internal state of the observer; it never comes from a velocity measurement and the
//! law does not feed it back.

use nalgebra::{Matrix3, Vector3};

type V3 = Vector3<f64>;
type M3 = Matrix3<f64>;

/// How the observer models the disturbance between measurements.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[cfg_attr(feature = "serde", serde(rename_all = "lowercase"))]
pub enum DisturbanceModel {
    /// `ḋ = 0`: states `p̂, v̂, d̂`, triple pole.
    #[default]
    Constant,
    /// `d̈ = 0`: states `p̂, v̂, d̂, ŝ` (`ŝ` estimates `ḋ`), quadruple pole.
    Ramp,
}

impl DisturbanceModel {
    /// Largest bandwidth accepted at control rate `rate_hz`, rad/s. What limits it is the
    /// sampling: the observer is integrated against a measurement held over each tick and its
    /// estimate reaches the vehicle a tick later, so the limit is a fraction of the rate. The
    /// closed loop with a 50 ms rate loop, 50 ms motor lag and a tick of setpoint delay
    /// (gcs/tests/disturbance_linear.rs) at 50 Hz is stable to 12 rad/s and unstable at 20 with
    /// the constant model; with the ramp model, whose four poles leave less phase, it is stable
    /// to 10 and no longer settles at 11 (with 5 ms of motor lag instead of 50 it is still
    /// unstable at 12: the lags are not the limit). At 100 Hz the ramp model is stable to 18.
    /// Hence `0.3 rate_hz` and `0.18 rate_hz` (15 and 9 rad/s at 50 Hz), capped at what was
    /// checked: 15 and 18 rad/s (docs/disturbance.md §4). The law, which does not know the
    /// rate, checks the caps alone (`rate_hz` = ∞); the service's configuration checks its rate.
    pub fn max_bandwidth_radps(self, rate_hz: f64) -> f64 {
        let (per_hz, cap) = match self {
            DisturbanceModel::Constant => (0.3, 15.0),
            DisturbanceModel::Ramp => (0.18, 18.0),
        };
        (per_hz * rate_hz).min(cap)
    }

    pub fn name(self) -> &'static str {
        match self {
            DisturbanceModel::Constant => "constant",
            DisturbanceModel::Ramp => "ramp",
        }
    }
}

/// The `[disturbance]` settings.
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[cfg_attr(feature = "serde", serde(deny_unknown_fields))]
pub struct ObserverConfig {
    /// `ω` of the observer's multiple pole, rad/s.
    pub bandwidth_radps: f64,
    /// Largest `‖sat(d̂)‖` fed to the law, m/s².
    pub max_mps2: f64,
    /// What the observer assumes of `d` between measurements.
    #[cfg_attr(feature = "serde", serde(default))]
    pub model: DisturbanceModel,
    /// Feed the ramp model's `ŝ` (its estimate of `ḋ`) forward into the rate setpoint, so that
    /// the compensation turns the vehicle without waiting for the attitude loop's feedback. It
    /// rejects real, fast disturbances (gusts) sooner, and it passes a noisy position estimate's
    /// noise to the attitude (docs/disturbance.md §3).
    #[cfg_attr(feature = "serde", serde(default))]
    pub rate_feedforward: bool,
}

/// Why observer settings cannot be used.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ObserverError {
    #[error(
        "bandwidth_radps = {value} must be finite and in (0, {max}] rad/s with the {model} model at a control rate of {rate_hz} Hz"
    )]
    Bandwidth {
        value: f64,
        max: f64,
        model: &'static str,
        rate_hz: f64,
    },
    #[error("max_mps2 = {0} must be finite and in [0, g)")]
    Max(f64),
    #[error(
        "rate_feedforward needs model = \"ramp\": the constant model has no estimate of the disturbance's rate"
    )]
    FeedforwardWithoutRamp,
}

impl ObserverConfig {
    /// Checks the settings against gravity `g_mps2` (the compensation alone must not be able to
    /// cancel gravity, or (8) could fail) and the control rate `rate_hz` (∞ when unknown: the
    /// bandwidth's caps alone).
    pub fn validate(&self, g_mps2: f64, rate_hz: f64) -> Result<(), ObserverError> {
        let max = self.model.max_bandwidth_radps(rate_hz);
        if !(self.bandwidth_radps.is_finite()
            && self.bandwidth_radps > 0.0
            && self.bandwidth_radps <= max)
        {
            return Err(ObserverError::Bandwidth {
                value: self.bandwidth_radps,
                max,
                model: self.model.name(),
                rate_hz,
            });
        }
        if !(self.max_mps2.is_finite() && self.max_mps2 >= 0.0 && self.max_mps2 < g_mps2) {
            return Err(ObserverError::Max(self.max_mps2));
        }
        if self.rate_feedforward && self.model != DisturbanceModel::Ramp {
            return Err(ObserverError::FeedforwardWithoutRamp);
        }
        Ok(())
    }

    /// Gains `(l1, l2, l3, l4)`: `(3ω, 3ω², ω³, 0)` for the constant model, `(s + ω)³` as the
    /// error's characteristic polynomial; `(4ω, 6ω², 4ω³, ω⁴)` for the ramp model, `(s + ω)⁴`.
    #[inline]
    pub fn gains(&self) -> [f64; 4] {
        let w = self.bandwidth_radps;
        let w2 = w * w;
        match self.model {
            DisturbanceModel::Constant => [3.0 * w, 3.0 * w2, w2 * w, 0.0],
            DisturbanceModel::Ramp => [4.0 * w, 6.0 * w2, 4.0 * w2 * w, w2 * w2],
        }
    }
}

/// The observer's state for one vehicle: position, velocity and disturbance estimates, and the
/// estimate of the disturbance's rate (zero throughout with the constant model).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ObserverState {
    pub p_hat: V3,
    pub v_hat: V3,
    pub d_hat: V3,
    pub s_hat: V3,
    /// `ℓ`: the vertical acceleration lost, on average, to the attitude error, m/s² down
    /// (see [`tilt_loss_dot`]).
    pub tilt_loss_mps2: f64,
}

impl ObserverState {
    /// At engagement: the measured position, the velocity the vehicle is asked to fly (its best
    /// guess without a measurement) and no disturbance.
    pub fn engage(p_m: &V3, v_guess_mps: &V3) -> Self {
        Self {
            p_hat: *p_m,
            v_hat: *v_guess_mps,
            d_hat: V3::zeros(),
            s_hat: V3::zeros(),
            tilt_loss_mps2: 0.0,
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

/// The rate of `sat(d)` along `ḋ`: `ḋ` inside the limit; on it, the part of `ḋ` that turns the
/// vector, scaled by `max/‖d‖` (the norm is held, so its radial part does not pass).
#[inline]
pub fn saturate_rate(d: &V3, d_dot: &V3, max_mps2: f64) -> V3 {
    let n = d.norm();
    if n <= max_mps2 {
        *d_dot
    } else {
        let u = d / n;
        (d_dot - u * u.dot(d_dot)) * (max_mps2 / n)
    }
}

/// The commanded acceleration `a_c = g e3 − (T/m) R(q)ᵀ e3` (eq. (1) with the thrust the service
/// sends): `r_q` is `R(q)` (inertial into body), so `R(q)ᵀ e3` is its third row.
#[inline]
pub fn commanded_accel(g_mps2: f64, thrust_n: f64, mass_kg: f64, r_q: &M3) -> V3 {
    let z_body_in_ned = V3::new(r_q[(2, 0)], r_q[(2, 1)], r_q[(2, 2)]);
    commanded_accel_z(g_mps2, thrust_n, mass_kg, &z_body_in_ned)
}

/// [`commanded_accel`] from `R(q)ᵀ e3` alone, the body z axis in NED, which is all it reads.
#[inline]
pub fn commanded_accel_z(g_mps2: f64, thrust_n: f64, mass_kg: f64, z_body_in_ned: &V3) -> V3 {
    V3::new(0.0, 0.0, g_mps2) - z_body_in_ned * (thrust_n / mass_kg)
}

/// Time constant of `ℓ`, the tilt loss: long against the attitude loop (its errors come and go
/// in a fraction of a second), short against the flight.
pub const TILT_LOSS_TAU_S: f64 = 1.0;

/// `ℓ̇ = (−(T/m) f_z(q, q_d) − ℓ) / τ_ℓ`: `ℓ` follows the mean of the vertical acceleration the
/// attitude error costs. The plant flies `F_cmd − (T/m) f(q, q_d) + d`; the paper's law drives
/// `f` to zero, but when the attitude keeps chasing a moving `q_d` (an estimator's wander, gusts)
/// the thrust is tilted off its target both ways and `f_z ≈ −ε²/2` on average: a loss of lift
/// that `d̂` never sees (its model flies the measured attitude) and that the law's own loop
/// leaves as a velocity error, `(λ/k_d) ℓ` (docs/disturbance.md §3). Only the vertical part
/// is taken: horizontally `f` is the law's own transient, and feeding its mean forward cost
/// formation accuracy.
#[inline]
pub fn tilt_loss_dot(tilt_loss_mps2: f64, thrust_per_mass_mps2: f64, f_att: &V3) -> f64 {
    (-thrust_per_mass_mps2 * f_att.z - tilt_loss_mps2) / TILT_LOSS_TAU_S
}

/// The longest the ramp model carries a sample forward (or back), s. Carrying it by `v̂ τ`
/// feeds `v̂` back into the innovation with gain `τ`, and past a few ticks that loop runs
/// away: a sample 0.41 s old, compared over the sub-steps of the tick after a hold-up of the
/// service, drove `d̂` to its limit and back and the formation 2.9 m apart (over UDP against
/// vehicle-sim). An older sample is not compared at all: the observer predicts from its model
/// until a fresh one comes. 50 ms is past PX4 SIH's longest gap between estimates (32 ms).
pub const MAX_CARRY_S: f64 = 0.05;

/// The observer's time derivative at measured position `p_m`, sampled `held_s` before this
/// instant (negative for a sample taken after it), under commanded acceleration `a_c`.
///
/// The ramp model compares `p̂` with the measurement carried forward by its own `v̂` to this
/// instant: a measurement held over a step is a sawtooth against a moving `p̂`, and the ramp
/// model's extra integration turns that sawtooth into a bias of `d̂` proportional to the speed
/// (docs/disturbance.md §2); beyond [`MAX_CARRY_S`] it only predicts. The constant model is
/// left as it was validated.
#[inline]
pub fn state_dot(
    cfg: &ObserverConfig,
    s: &ObserverState,
    p_m: &V3,
    held_s: f64,
    a_c: &V3,
) -> ObserverState {
    let [l1, l2, l3, l4] = cfg.gains();
    // The constant model has no rate state (l4 = 0 keeps ŝ at zero) and compares p̂ with the
    // measurement as held.
    let (e, s_hat) = match cfg.model {
        DisturbanceModel::Constant => (p_m - s.p_hat, V3::zeros()),
        DisturbanceModel::Ramp if held_s.abs() > MAX_CARRY_S => (V3::zeros(), s.s_hat),
        DisturbanceModel::Ramp => (p_m + s.v_hat * held_s - s.p_hat, s.s_hat),
    };
    ObserverState {
        p_hat: s.v_hat + e * l1,
        v_hat: a_c + s.d_hat + e * l2,
        d_hat: s_hat + e * l3,
        s_hat: e * l4,
        tilt_loss_mps2: 0.0,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cfg() -> ObserverConfig {
        ObserverConfig {
            bandwidth_radps: 3.0,
            max_mps2: 2.0,
            model: DisturbanceModel::Constant,
            rate_feedforward: false,
        }
    }

    /// Integrates the observer for `t_s` along a trajectory driven by `a_c` and the disturbance
    /// `d(t)` (forward Euler, 0.1 ms); returns the final state, the disturbance of the last step
    /// and the true velocity.
    fn track(c: &ObserverConfig, d: impl Fn(f64) -> V3, t_s: f64) -> (ObserverState, V3, V3) {
        let a_c = V3::new(0.2, 0.0, -0.1);
        let (mut p, mut v) = (V3::new(1.0, 2.0, -3.0), V3::new(0.5, -0.2, 0.0));
        let mut s = ObserverState::engage(&p, &V3::zeros());
        let dt = 1e-4;
        let steps = (t_s / dt).round() as usize;
        for i in 0..steps {
            let ds = state_dot(c, &s, &p, 0.0, &a_c);
            s.p_hat += ds.p_hat * dt;
            s.v_hat += ds.v_hat * dt;
            s.d_hat += ds.d_hat * dt;
            s.s_hat += ds.s_hat * dt;
            v += (a_c + d(i as f64 * dt)) * dt;
            p += v * dt;
        }
        (s, d((steps - 1) as f64 * dt), v)
    }

    /// A constant disturbance is recovered from positions and the commanded acceleration alone,
    /// by either model.
    #[test]
    fn a_constant_disturbance_is_recovered_from_positions() {
        let d_true = V3::new(-0.7, 0.3, 0.5);
        for model in [DisturbanceModel::Constant, DisturbanceModel::Ramp] {
            let (s, d, v) = track(&ObserverConfig { model, ..cfg() }, |_| d_true, 10.0);
            assert!((s.d_hat - d).norm() < 1e-3, "{model:?}: d̂ = {:?}", s.d_hat);
            assert!((s.v_hat - v).norm() < 1e-3, "{model:?}");
            assert!(s.s_hat.norm() < 1e-3, "{model:?}: ŝ = {:?}", s.s_hat);
        }
    }

    /// A disturbance changing at a constant rate: the constant model lags it by `3ḋ/ω` (the
    /// first-order error of its transfer function; 1 % for the Euler steps), the ramp model
    /// catches it and its rate.
    #[test]
    fn a_ramp_is_lagged_by_the_constant_model_and_caught_by_the_ramp_model() {
        let rate = V3::new(0.1, -0.05, 0.02);
        let d = |t: f64| V3::new(-0.7, 0.3, 0.5) + rate * t;
        let (s, d_end, _) = track(&cfg(), d, 10.0);
        let lag = d_end - s.d_hat;
        let expected = rate * (3.0 / cfg().bandwidth_radps);
        assert!(
            (lag - expected).norm() < 0.01 * expected.norm(),
            "constant model lags by {lag:?}, expected {expected:?}"
        );
        let ramp = ObserverConfig {
            model: DisturbanceModel::Ramp,
            ..cfg()
        };
        let (s, d_end, _) = track(&ramp, d, 10.0);
        assert!(
            (s.d_hat - d_end).norm() < 1e-4,
            "ramp model: d̂ − d = {:?}",
            s.d_hat - d_end
        );
        assert!(
            (s.s_hat - rate).norm() < 1e-4,
            "ramp model: ŝ = {:?}",
            s.s_hat
        );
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

    /// A sample older (or younger) than `MAX_CARRY_S` is not compared: the ramp model only
    /// predicts, and within the limit it compares the sample carried by `v̂` over its age.
    #[test]
    fn the_ramp_model_only_predicts_past_the_carry_limit() {
        let c = ObserverConfig {
            model: DisturbanceModel::Ramp,
            ..cfg()
        };
        let s = ObserverState {
            p_hat: V3::new(1.0, 2.0, -3.0),
            v_hat: V3::new(0.5, 0.0, -0.5),
            d_hat: V3::new(0.1, -0.2, 0.3),
            s_hat: V3::new(0.01, 0.02, 0.0),
            tilt_loss_mps2: 0.0,
        };
        let a_c = V3::new(0.0, 0.1, -0.2);
        let p_m = V3::new(1.3, 1.9, -3.4);
        for held_s in [MAX_CARRY_S * 1.01, -MAX_CARRY_S * 1.01, 0.4] {
            let d = state_dot(&c, &s, &p_m, held_s, &a_c);
            assert_eq!(d.p_hat, s.v_hat);
            assert_eq!(d.v_hat, a_c + s.d_hat);
            assert_eq!(d.d_hat, s.s_hat);
            assert_eq!(d.s_hat, V3::zeros());
        }
        let [_, _, _, l4] = c.gains();
        let held_s = 0.9 * MAX_CARRY_S;
        let d = state_dot(&c, &s, &p_m, held_s, &a_c);
        assert!((d.s_hat - (p_m + s.v_hat * held_s - s.p_hat) * l4).norm() < 1e-12);
    }

    /// `saturate_rate` is the derivative of `saturate`, checked by a central difference inside
    /// the limit and on it.
    #[test]
    fn the_saturated_estimate_moves_at_saturate_rate() {
        let d_dot = V3::new(0.4, -1.1, 0.7);
        for d in [V3::new(0.3, 0.2, -0.5), V3::new(3.0, -1.0, 2.0)] {
            let h = 1e-6;
            let numeric =
                (saturate(&(d + d_dot * h), 2.0) - saturate(&(d - d_dot * h), 2.0)) / (2.0 * h);
            let analytic = saturate_rate(&d, &d_dot, 2.0);
            assert!(
                (numeric - analytic).norm() < 1e-7,
                "at {d:?}: {analytic:?} against {numeric:?}"
            );
        }
    }

    #[test]
    fn commanded_accel_of_a_level_hover_is_zero() {
        let r = M3::identity();
        assert!(commanded_accel(9.8, 9.8 * 1.5, 1.5, &r).norm() < 1e-12);
        assert!(cfg().validate(9.8, 50.0).is_ok());
        assert!(ObserverConfig {
            max_mps2: 9.8,
            ..cfg()
        }
        .validate(9.8, 50.0)
        .is_err());
        assert!(ObserverConfig {
            bandwidth_radps: f64::NAN,
            ..cfg()
        }
        .validate(9.8, 50.0)
        .is_err());
        for model in [DisturbanceModel::Constant, DisturbanceModel::Ramp] {
            let at = |w: f64| {
                ObserverConfig {
                    bandwidth_radps: w,
                    model,
                    ..cfg()
                }
                .validate(9.8, 50.0)
            };
            let max = model.max_bandwidth_radps(50.0);
            assert!(at(max).is_ok());
            let err = at(max * 1.01).unwrap_err().to_string();
            assert!(
                err.contains(model.name()) && err.contains(&format!("{max}")),
                "{err}"
            );
        }
    }

    /// A thrust tilted off its target costs lift (`f_z < 0` in the paper's frame, where `Rᵀ e3`
    /// is the body's z axis seen from the world): `ℓ` rises towards the loss, settles on it
    /// with the 1 s time constant, and the horizontal part of `f` leaves it alone.
    #[test]
    fn the_tilt_loss_settles_on_the_lift_a_tilted_thrust_loses() {
        let (t, tilt) = (10.0_f64, 0.1_f64);
        // Thrust tilted by 0.1 rad about x while the target is level.
        let f = V3::new(0.0, -tilt.sin(), tilt.cos() - 1.0);
        let lost = -t * f.z;
        assert!(lost > 0.0);
        let mut l = 0.0;
        let dt = 1e-3;
        for _ in 0..(5.0 * TILT_LOSS_TAU_S / dt) as usize {
            l += tilt_loss_dot(l, t, &f) * dt;
        }
        assert!((l - lost).abs() < 0.01 * lost, "ℓ = {l}, lost {lost}");
        let sideways = V3::new(0.3, -0.2, 0.0);
        assert_eq!(tilt_loss_dot(0.0, t, &sideways), 0.0);
    }

    #[test]
    fn the_bandwidth_limit_follows_the_control_rate_up_to_what_was_checked() {
        use DisturbanceModel::{Constant, Ramp};
        assert_eq!(Constant.max_bandwidth_radps(50.0), 15.0);
        assert_eq!(Ramp.max_bandwidth_radps(50.0), 9.0);
        assert_eq!(Ramp.max_bandwidth_radps(25.0), 4.5);
        assert_eq!(Ramp.max_bandwidth_radps(100.0), 18.0);
        assert_eq!(Ramp.max_bandwidth_radps(250.0), 18.0);
        assert_eq!(Constant.max_bandwidth_radps(20.0), 6.0);
        assert_eq!(Constant.max_bandwidth_radps(f64::INFINITY), 15.0);
        let ramp = |w: f64| ObserverConfig {
            bandwidth_radps: w,
            model: Ramp,
            ..cfg()
        };
        assert!(ramp(12.0).validate(9.8, 100.0).is_ok());
        let err = ramp(12.0).validate(9.8, 50.0).unwrap_err().to_string();
        assert!(err.contains("50 Hz") && err.contains("(0, 9]"), "{err}");
    }
}
