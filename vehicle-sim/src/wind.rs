//! Wind: a mean NED velocity plus gusts, each axis an Ornstein-Uhlenbeck process (first-order
//! filtered white noise, the usual cheap stand-in for a Dryden model). The wind reaches a vehicle
//! only through its linear drag (see [`crate::vehicle::Airframe::drag_n_per_mps`]).

use nalgebra::Vector3;
use serde::Deserialize;

use crate::bounds;
use crate::rng::gaussian;

/// Wind seen by every vehicle (each vehicle draws its own gusts).
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct WindConfig {
    /// Mean wind, NED m/s (the direction the air moves toward).
    pub mean_ned_mps: [f64; 3],
    /// Standard deviation of the gust velocity per axis, m/s. 0 = steady wind.
    pub gust_std_mps: f64,
    /// Correlation time of the gusts, s.
    pub gust_tau_s: f64,
}

impl Default for WindConfig {
    fn default() -> Self {
        Self {
            mean_ned_mps: [0.0; 3],
            gust_std_mps: 0.0,
            gust_tau_s: 2.0,
        }
    }
}

impl WindConfig {
    pub fn is_calm(&self) -> bool {
        self.gust_std_mps == 0.0 && self.mean_ned_mps.iter().all(|v| *v == 0.0)
    }

    /// Checks every value against its range; `names` are what the mean wind, the gust std and
    /// the gust time are called where they came from (options or file keys).
    pub fn validate(&self, names: [&str; 3]) -> Result<(), String> {
        for (axis, v) in ["north", "east", "down"].iter().zip(self.mean_ned_mps) {
            bounds::WIND_MPS.check(&format!("{} ({axis})", names[0]), v)?;
        }
        bounds::GUST_STD_MPS.check(names[1], self.gust_std_mps)?;
        bounds::GUST_TAU_S.check(names[2], self.gust_tau_s)?;
        Ok(())
    }
}

/// One vehicle's gust state.
#[derive(Debug, Clone, Default)]
pub struct Gust {
    velocity_mps: Vector3<f64>,
}

impl Gust {
    /// Advances the gust by `dt_s` and returns the total wind velocity.
    pub fn step(&mut self, cfg: &WindConfig, rng: &mut fastrand::Rng, dt_s: f64) -> Vector3<f64> {
        let mean = Vector3::from(cfg.mean_ned_mps);
        if cfg.gust_std_mps <= 0.0 || cfg.gust_tau_s <= 0.0 {
            return mean;
        }
        let step = GaussMarkov::new(cfg.gust_std_mps, cfg.gust_tau_s, dt_s);
        for axis in 0..3 {
            self.velocity_mps[axis] = step.next(self.velocity_mps[axis], rng);
        }
        mean + self.velocity_mps
    }
}

/// One step of `dt_s` of a first-order Gauss-Markov (Ornstein-Uhlenbeck) process of stationary
/// std `std` and correlation time `tau_s`: the exact discretisation of
/// `dx = -x/τ dt + σ √(2/τ) dW`, so the std stays `std` at any `dt_s`. Built once per step and
/// applied to every axis.
pub(crate) struct GaussMarkov {
    /// `exp(−dt/τ)`, the decay over the step.
    pub decay: f64,
    noise: f64,
}

impl GaussMarkov {
    pub fn new(std: f64, tau_s: f64, dt_s: f64) -> Self {
        let decay = (-dt_s / tau_s).exp();
        Self {
            decay,
            noise: std * (1.0 - decay * decay).sqrt(),
        }
    }

    pub fn next(&self, x: f64, rng: &mut fastrand::Rng) -> f64 {
        self.decay * x + self.noise * gaussian(rng)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn calm_air_is_zero_and_steady_wind_is_the_mean() {
        let mut rng = fastrand::Rng::with_seed(1);
        let mut g = Gust::default();
        assert_eq!(
            g.step(&WindConfig::default(), &mut rng, 0.004),
            Vector3::zeros()
        );
        let cfg = WindConfig {
            mean_ned_mps: [1.0, -2.0, 0.0],
            ..WindConfig::default()
        };
        assert_eq!(g.step(&cfg, &mut rng, 0.004), Vector3::new(1.0, -2.0, 0.0));
    }

    #[test]
    fn gusts_have_the_configured_spread() {
        let cfg = WindConfig {
            gust_std_mps: 1.5,
            gust_tau_s: 0.5,
            ..WindConfig::default()
        };
        let mut rng = fastrand::Rng::with_seed(7);
        let mut g = Gust::default();
        let n = 200_000;
        let mut sum_sq = 0.0;
        for _ in 0..n {
            sum_sq += g.step(&cfg, &mut rng, 0.01).x.powi(2);
        }
        let std = (sum_sq / n as f64).sqrt();
        assert!((std - 1.5).abs() < 0.1, "std {std}");
    }
}
