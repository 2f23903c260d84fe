//! Issue 17: "the disturbance estimate saturates silently". A vehicle whose unmodelled
//! acceleration exceeds `[disturbance] max_mps2` gets a `saturated` event naming it, the value
//! and the limit, and a warning in its snapshot, within 2 s of the estimate reaching the limit;
//! a flight within the limit never raises it. Lockstep with vehicle-sim (drag in a wind).

mod support;

use gcs::law::{DisturbanceModel, ObserverConfig, ReferenceKind};
use gcs::service::events::EventKind;
use support::demo_config_ephemeral;
use support::lockstep::LockstepFlight;
use vehicle_sim::{SimConfig, WindConfig};

/// The demo vehicles with the estimate on (Table I's gains softened to leave it room in (26)),
/// flown by vehicle-sim with `drag_n_per_mps` each in a steady east wind of `wind_mps`.
fn flight(drag_n_per_mps: [f64; 4], wind_mps: f64) -> LockstepFlight {
    let mut cfg = demo_config_ephemeral();
    cfg.gains.k_theta1 = 1.0;
    cfg.gains.k_theta2 = 1.0;
    cfg.reference = ReferenceKind::Hold;
    cfg.observer = Some(ObserverConfig {
        bandwidth_radps: 3.0,
        max_mps2: 1.5,
        model: DisturbanceModel::Constant,
        rate_feedforward: false,
    });
    cfg.check_derived().unwrap();
    let mut sim = SimConfig::paper(4).unwrap();
    sim.ready_delay_s = 0.2;
    sim.wind = WindConfig {
        mean_ned_mps: [0.0, wind_mps, 0.0],
        ..WindConfig::default()
    };
    for (v, d) in sim.vehicles.iter_mut().zip(drag_n_per_mps) {
        v.airframe.drag_n_per_mps = d;
    }
    let mut f = LockstepFlight::new(cfg, sim);
    f.engage(5.0);
    f
}

fn saturated(f: &LockstepFlight) -> Vec<(Option<String>, String, f64, f64, f64)> {
    f.events
        .history()
        .into_iter()
        .filter_map(|e| match e.kind {
            EventKind::Saturated {
                what, value, limit, ..
            } => Some((e.vehicle, what, value, limit, e.t_s)),
            _ => None,
        })
        .collect()
}

#[test]
fn an_estimate_held_at_its_limit_is_reported_within_2_s_naming_the_vehicle() {
    // uav2 drags 3 N/(m/s) in 2 m/s of wind: 6 N on 3 kg, 2 m/s², beyond the 1.5 m/s² the
    // estimate may give; the others drag 1 N/(m/s): 0.67 m/s², within it.
    let mut f = flight([1.0, 3.0, 1.0, 1.0], 2.0);
    let mut reached_s = None;
    let mut reported = Vec::new();
    f.run_until(40.0, |f| {
        let s = f.snapshot();
        if reached_s.is_none()
            && s.vehicles[1]
                .disturbance_fraction
                .is_some_and(|x| x >= 0.999)
        {
            reached_s = Some(f.sim.t_s());
        }
        if reported.is_empty() {
            reported = saturated(f);
        }
    });
    let reached_s = reached_s.expect("uav2's estimate reaches its limit");
    assert_eq!(reported.len(), 1, "{reported:?}");
    let (who, what, value, limit, at_s) = reported[0].clone();
    assert_eq!(who.as_deref(), Some("uav2"));
    assert_eq!(what, "disturbance");
    assert!(
        (value - 1.5).abs() < 1e-6 && limit == 1.5,
        "{value} {limit}"
    );
    let delay = at_s - reached_s;
    eprintln!("uav2 at its limit from t = {reached_s:.2} s, reported {delay:.2} s later");
    assert!((0.0..=2.0).contains(&delay), "{delay} s");
    let s = f.snapshot();
    assert_eq!(
        s.vehicles[1].saturated.as_deref(),
        Some("disturbance estimate at its limit")
    );
    assert!(s
        .vehicles
        .iter()
        .enumerate()
        .all(|(j, v)| j == 1 || v.saturated.is_none()));
    assert_eq!(
        saturated(&f).len(),
        1,
        "said once, not every tick: {:?}",
        saturated(&f)
    );
}

#[test]
fn a_flight_within_the_limit_never_raises_it() {
    let mut f = flight([1.0; 4], 2.0);
    f.run_until(60.0, |_| {});
    assert!(saturated(&f).is_empty(), "{:?}", saturated(&f));
    let s = f.snapshot();
    let worst = s
        .vehicles
        .iter()
        .map(|v| v.disturbance_fraction.unwrap())
        .fold(0.0, f64::max);
    eprintln!(
        "within the limit: the estimate uses at most {:.0} % of it",
        worst * 100.0
    );
    assert!(worst < 0.9, "{worst}");
}
