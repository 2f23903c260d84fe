//! `config/px4-sitl.toml` on the px4-sih airframe whose published position wanders from the
//! truth as PX4 v1.15 SIH's EKF2 does (`noise.position_drift_*`: 0.14 m, 1.5 s, fitted to
//! EKF2's error in docs/px4.md §12.8), in lockstep. What PX4 shows and an exact position hides:
//!
//! - the formation error measured as PX4's logs measure it (from the published positions, over
//!   the configured edges) stays within what was measured, and the shipped configuration (the
//!   ramp model at 9 rad/s, 100 Hz) cuts it against the one it replaced (6 rad/s at 50 Hz);
//! - the climb stays within 2 cm/s of v_d: chasing the wander tilts the thrust off its target
//!   both ways, a loss of lift the tilt-loss term `ℓ` of docs/disturbance.md §3 takes out; `ℓ`
//!   settles on the mean of `−(T/m) f_z(q, q_d)`, which is what it is defined to follow;
//! - with 30 ms more loop delay, a faster estimate (15 rad/s) loses to the shipped one as it
//!   did on PX4, where without delay this model prefers it.

mod support;

use gcs::law::ObserverConfig;
use gcs::service::Config;
use support::lockstep::{px4_sih_hover, LockstepFlight};
use vehicle_sim::SimConfig;

const PX4_SITL: &str = include_str!("../../config/px4-sitl.toml");

/// EKF2's wander in PX4 v1.15 SIH, north, east and down (docs/px4.md §12.8).
const DRIFT_STD_M: f64 = 0.14;
const DRIFT_TAU_S: f64 = 1.5;

struct Flown {
    /// Mean and 95th percentile over law time 20..60 s of the formation error from the
    /// published positions.
    measured_mean_m: f64,
    measured_p95_m: f64,
    /// From the truth's heights, m/s up.
    climb_mps: f64,
    /// Means over the same window and the four vehicles.
    tilt_loss_mps2: f64,
    lift_lost_mps2: f64,
}

fn fly(cfg: Config, seed: u64) -> Flown {
    fly_delayed(cfg, seed, 0.0)
}

/// The same with `uplink_latency_s` between the service's setpoints and the vehicles once
/// they fly (set after engaging: the harness arms as soon as one tick of setpoints arrived).
fn fly_delayed(cfg: Config, seed: u64, uplink_latency_s: f64) -> Flown {
    let mut sim = SimConfig {
        seed,
        ..px4_sih_hover(4)
    };
    sim.noise.position_drift_std_m = DRIFT_STD_M;
    sim.noise.position_drift_down_std_m = DRIFT_STD_M;
    sim.noise.position_drift_tau_s = DRIFT_TAU_S;
    let mass_kg: Vec<f64> = cfg.vehicles.iter().map(|v| v.mass_kg).collect();
    let mut f = LockstepFlight::new(cfg, sim);
    f.engage(5.0);
    f.uplink_latency_s = uplink_latency_s;
    f.run_until(20.0, |_| {});
    let height = |f: &LockstepFlight| -f.truth().iter().map(|t| t.p_ned_m.z).sum::<f64>() / 4.0;
    let h0 = height(&f);
    let mut errors = Vec::new();
    let (mut tilt_loss, mut lift_lost, mut n) = (0.0, 0.0, 0.0);
    f.run_until(60.0, |f| {
        errors.push(f.measured_formation_error_m());
        for ((e, s), m) in f
            .controller
            .law()
            .evals()
            .iter()
            .zip(f.controller.states())
            .zip(&mass_kg)
        {
            tilt_loss += s.obs.tilt_loss_mps2;
            lift_lost -= e.thrust_n / m * e.f_att.z;
            n += 1.0;
        }
    });
    let climb_mps = (height(&f) - h0) / 40.0;
    let measured_mean_m = errors.iter().sum::<f64>() / errors.len() as f64;
    errors.sort_by(f64::total_cmp);
    Flown {
        measured_mean_m,
        measured_p95_m: errors[errors.len() * 95 / 100],
        climb_mps,
        tilt_loss_mps2: tilt_loss / n,
        lift_lost_mps2: lift_lost / n,
    }
}

fn shipped() -> Config {
    let cfg = Config::parse(PX4_SITL).unwrap();
    assert!(
        cfg.observer.is_some(),
        "px4-sitl.toml flies with the estimate"
    );
    cfg
}

#[test]
fn through_ekf2_like_drift_the_shipped_estimate_climbs_within_2_cm_per_s_and_follows_the_lost_lift()
{
    for seed in 1..=3 {
        let r = fly(shipped(), seed);
        eprintln!(
            "drift {DRIFT_STD_M} m / {DRIFT_TAU_S} s, seed {seed}: measured formation error mean {:.4} m, p95 {:.4} m; climb {:.4} m/s; tilt loss {:.4} m/s² for {:.4} lost",
            r.measured_mean_m, r.measured_p95_m, r.climb_mps, r.tilt_loss_mps2, r.lift_lost_mps2
        );
        assert!(
            (r.climb_mps - 0.5).abs() < 0.02,
            "seed {seed}: climb {} m/s",
            r.climb_mps
        );
        // Measured 0.070-0.075 m over these seeds (PX4 SIH: 0.053-0.055 m, its instances
        // sharing part of their noise, docs/px4.md §12.8).
        assert!(
            r.measured_mean_m < 0.09,
            "seed {seed}: formation error {} m",
            r.measured_mean_m
        );
        assert!(
            r.lift_lost_mps2 > 0.005,
            "seed {seed}: the drift should cost lift, {} m/s²",
            r.lift_lost_mps2
        );
        assert!(
            (r.tilt_loss_mps2 - r.lift_lost_mps2).abs() < 0.1 * r.lift_lost_mps2,
            "seed {seed}: ℓ = {} m/s² for {} m/s² lost",
            r.tilt_loss_mps2,
            r.lift_lost_mps2
        );
    }
}

/// The configuration px4-sitl.toml shipped before: 50 Hz, the ramp model at 6 rad/s with
/// 1.5 m/s², Table I's kθ1 = kθ2 = 2. The service now refuses it (6 rad/s is below what the
/// stability check passes at 50 Hz for these gains); it is flown here anyway, past the check,
/// to measure what the change of rate and bandwidth bought.
#[test]
fn the_shipped_rate_and_bandwidth_cut_the_measured_error_against_the_previous_ones() {
    let mut before = shipped();
    before.rate_hz = 50.0;
    before.telemetry_rate_hz = 50.0;
    before.gains.k_theta1 = 2.0;
    before.gains.k_theta2 = 2.0;
    before.observer = Some(ObserverConfig {
        bandwidth_radps: 6.0,
        max_mps2: 1.5,
        ..before.observer.unwrap()
    });
    let refused = before.check_derived().unwrap_err();
    assert_eq!(refused.key, "disturbance.bandwidth_radps", "{refused:?}");
    let old = fly(before, 1);
    let new = fly(shipped(), 1);
    eprintln!(
        "measured formation error: before {:.4} m (p95 {:.4}), shipped {:.4} m (p95 {:.4})",
        old.measured_mean_m, old.measured_p95_m, new.measured_mean_m, new.measured_p95_m
    );
    assert!(
        new.measured_mean_m < 0.7 * old.measured_mean_m,
        "{} m against {} m",
        new.measured_mean_m,
        old.measured_mean_m
    );
}

/// PX4 SIH ranks the estimate's bandwidths the other way round from this model without delay:
/// 15 rad/s flew 0.080 m where the shipped 9 rad/s flies 0.040-0.054 m (docs/px4.md §12.8,
/// §12.10), while here 15 rad/s comes out best (0.053-0.057 m). With 30 ms more between the
/// service's setpoints and the vehicles the model ranks them as PX4 did, and the shipped
/// bandwidth is the one that holds up. The 30 ms is a fit, not a measurement: the service's
/// own telemetry-to-setpoint latency on SIH is 5.5 ms p50, and what PX4 and SIH add was not
/// measured; 10 ms already costs 15 rad/s more than 9, and at 20 ms they are even.
#[test]
fn with_30_ms_more_loop_delay_the_shipped_bandwidth_beats_15_rad_per_s_as_on_px4() {
    let fast = || {
        let mut c = shipped();
        c.observer = Some(ObserverConfig {
            bandwidth_radps: 15.0,
            ..c.observer.unwrap()
        });
        c.check_derived().unwrap();
        c
    };
    let mean = |cfg: &dyn Fn() -> Config, latency_s: f64| {
        (1..=2)
            .map(|seed| fly_delayed(cfg(), seed, latency_s).measured_mean_m)
            .sum::<f64>()
            / 2.0
    };
    let (shipped_now, fast_now) = (mean(&shipped, 0.0), mean(&fast, 0.0));
    let (shipped_late, fast_late) = (mean(&shipped, 0.03), mean(&fast, 0.03));
    eprintln!(
        "measured formation error, 9 / 15 rad/s: {shipped_now:.4} / {fast_now:.4} m without delay, {shipped_late:.4} / {fast_late:.4} m with 30 ms"
    );
    // Measured 0.0728 / 0.0547 m and 0.0832 / 0.1107 m.
    assert!(
        fast_now < shipped_now,
        "without delay the model should prefer 15 rad/s: {fast_now} m against {shipped_now} m"
    );
    assert!(
        shipped_late < 0.85 * fast_late,
        "with 30 ms: {shipped_late} m against {fast_late} m"
    );
}
