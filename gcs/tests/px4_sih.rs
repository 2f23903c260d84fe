//! `config/px4-sitl.toml` flown against vehicle-sim's px4-sih airframe (PX4 v1.15 SIH's default
//! quadrotor: 1 kg, 4 × 5 N, SIH_KDV = 1 N/(m/s) of drag, 50 ms motor lag, PX4's rate gains),
//! in lockstep: with the disturbance estimate on, the formation holds to 5 cm and climbs within
//! 2 cm/s of v_d after 20 s; with it off, the paper's law settles where its equations say for
//! equal vehicles with drag c: `v = v_d / (1 + λc/k_d)`, no formation offset.

mod support;

use gcs::law::{DisturbanceModel, ObserverConfig};
use gcs::service::Config;
use nalgebra::Vector3;
use support::lockstep::{px4_sih_hover, LockstepFlight};

type V3 = Vector3<f64>;

const PX4_SITL: &str = include_str!("../../config/px4-sitl.toml");

/// Climb rate and worst formation error over law time 20..40 s.
fn fly(observer: Option<ObserverConfig>) -> (f64, f64, V3) {
    let mut cfg = Config::parse(PX4_SITL).unwrap();
    cfg.observer = observer;
    cfg.check_derived().expect("a valid configuration");
    let mut f = LockstepFlight::new(cfg, px4_sih_hover(4));
    f.engage(5.0);
    f.run_until(20.0, |_| {});
    let z0: f64 = f.truth().iter().map(|t| t.p_ned_m.z).sum::<f64>() / 4.0;
    let mut worst: f64 = 0.0;
    let mut v = V3::zeros();
    let mut n = 0.0;
    f.run_until(40.0, |f| {
        worst = worst.max(f.formation_error_m());
        v += f.truth().iter().map(|t| t.v_ned_mps).sum::<V3>() / 4.0;
        n += 1.0;
    });
    let z1: f64 = f.truth().iter().map(|t| t.p_ned_m.z).sum::<f64>() / 4.0;
    // What the dashboard shows as each vehicle's velocity is the law's own estimate, never a
    // velocity field: it must agree with the truth once the flight is steady.
    let snap = f.snapshot();
    for (v, t) in snap.vehicles.iter().zip(f.truth()) {
        let est = V3::from(v.v_est_mps.expect("in the law"));
        assert!(
            (est - t.v_ned_mps).norm() < 0.01,
            "{}: estimate {est:?} vs {:?}",
            v.name,
            t.v_ned_mps
        );
    }
    (-(z1 - z0) / 20.0, worst, v / n)
}

/// The shipped estimate, and each model at the bandwidth the configuration's comments offer.
#[test]
fn with_the_estimate_the_sih_formation_holds_5_cm_and_climbs_within_2_cm_per_s() {
    let shipped = Config::parse(PX4_SITL).unwrap().observer;
    assert!(
        shipped.is_some(),
        "config/px4-sitl.toml flies with the estimate"
    );
    let constant = ObserverConfig {
        bandwidth_radps: 3.0,
        max_mps2: 1.5,
        model: DisturbanceModel::Constant,
        rate_feedforward: false,
    };
    let ramp = ObserverConfig {
        bandwidth_radps: 8.0,
        model: DisturbanceModel::Ramp,
        ..constant
    };
    for o in [shipped, Some(constant), Some(ramp)] {
        let (climb, fe, v) = fly(o);
        eprintln!("estimate {o:?}: climb {climb:.4} m/s (v_d 0.5), worst formation error {fe:.4} m, mean velocity {:.4?}", v.as_slice());
        assert!((climb - 0.5).abs() < 0.02, "{o:?}: climb rate {climb} m/s");
        assert!(fe < 0.05, "{o:?}: formation error {fe} m");
        assert!(v.xy().norm() < 0.02, "{o:?}: horizontal drift {:?}", v.xy());
    }
}

#[test]
fn without_the_estimate_the_sih_formation_climbs_at_the_predicted_fraction_of_v_d() {
    let cfg = Config::parse(PX4_SITL).unwrap();
    let g = cfg.gains;
    let c = 1.0; // SIH_KDV / mass, 1/s
    let predicted = 0.5 / (1.0 + g.lambda * c / g.k_d);
    let (climb, fe, _) = fly(None);
    eprintln!("estimate off: climb {climb:.4} m/s, predicted {predicted:.4} m/s; worst formation error {fe:.4} m");
    assert!(
        (climb - predicted).abs() < 0.1 * predicted,
        "climb {climb} vs {predicted}"
    );
    // Equal vehicles: the same disturbance on each, so no formation offset.
    assert!(fe < 0.05, "formation error {fe} m");
}
