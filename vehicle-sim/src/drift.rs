//! An estimator's slow error of the published position. PX4's EKF2 does not publish the true
//! position: fusing its GPS it wanders from it, smoothly (the IMU carries the fast part), by
//! several cm over a few seconds. A ground station that flies a formation from LOCAL_POSITION_NED
//! must follow that wander, which is what limits it on PX4 long before the airframe does.
//!
//! Each axis is a second-order Gauss-Markov process: white noise through two first-order lags of
//! the same time constant `τ`. Its spectrum falls as `f⁻⁴` above `1/(2πτ)`, as EKF2's error
//! does in PX4 v1.15 SIH between 0.15 and 2.3 Hz, and `std = 0.14 m`, `τ = 1.5 s` fit that
//! spectrum within a factor of 2 north, east and down (docs/px4.md §12.8). Pure.

use nalgebra::Vector3;

use crate::config::NoiseConfig;
use crate::wind::GaussMarkov;

/// One vehicle's drift state.
#[derive(Debug, Clone, Default)]
pub struct Drift {
    /// The first lag's output (an Ornstein-Uhlenbeck process), m.
    inner_m: Vector3<f64>,
    /// The second lag's output: the error added to the published position, m.
    error_m: Vector3<f64>,
}

impl Drift {
    /// The error added to the published position now, m.
    pub fn error_m(&self) -> Vector3<f64> {
        self.error_m
    }

    /// Advances the drift by `dt_s`; does nothing (and draws nothing) when it is off.
    pub fn step(&mut self, cfg: &NoiseConfig, rng: &mut fastrand::Rng, dt_s: f64) {
        if !cfg.drifts() {
            return;
        }
        let tau_s = cfg.position_drift_tau_s;
        // Two equal lags halve the variance: the inner process carries √2 of the std.
        let horizontal = GaussMarkov::new(
            cfg.position_drift_std_m * std::f64::consts::SQRT_2,
            tau_s,
            dt_s,
        );
        let down = GaussMarkov::new(
            cfg.position_drift_down_std_m * std::f64::consts::SQRT_2,
            tau_s,
            dt_s,
        );
        for (axis, step) in [&horizontal, &horizontal, &down].into_iter().enumerate() {
            self.inner_m[axis] = step.next(self.inner_m[axis], rng);
            // The second lag, exact for an input held over the step.
            self.error_m[axis] =
                self.inner_m[axis] + (self.error_m[axis] - self.inner_m[axis]) * step.decay;
        }
    }
}
