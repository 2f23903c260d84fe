//! A service held up (a stalled process, a starved thread) must not turn the pause into one
//! long integration step of the law: a late tick is sub-stepped, and a pause longer than
//! `stale_after_s` re-engages the vehicles from where they are (the held measurements say
//! nothing about the interval), reported as a `stall` event; the formation recovers.

mod support;

use gcs::service::events::EventKind;
use support::demo_config_ephemeral;
use support::lockstep::LockstepFlight;
use vehicle_sim::SimConfig;

fn converged() -> LockstepFlight {
    let mut sim = SimConfig::paper(4).unwrap();
    sim.ready_delay_s = 0.2;
    let mut f = LockstepFlight::new(demo_config_ephemeral(), sim);
    f.engage(5.0);
    f.run_until(25.0, |_| {});
    f
}

fn stalls(f: &LockstepFlight) -> usize {
    f.events
        .history()
        .iter()
        .filter(|e| matches!(e.kind, EventKind::Stall { .. }))
        .count()
}

#[test]
fn a_late_tick_advances_law_time_by_its_interval_and_stays_with_the_on_time_flight() {
    // Two identical flights; in one, three ticks' worth of time arrives as one late tick.
    let (mut a, mut b) = (converged(), converged());
    let steps = 3 * 5; // three ticks of 20 ms at 250 Hz
    for _ in 0..steps {
        a.step_plant();
        b.step();
    }
    a.tick(0.06);
    assert_eq!(stalls(&a), 0, "a 60 ms tick is late, not a stall");
    // Held measurements differ between the two (a saw the plant only at the end, and its
    // vehicles flew one setpoint for 60 ms), so the states are not identical; the law time is,
    // and the late flight's states stay close to the on-time one's. (Sub-stepping itself is
    // control.rs's unit test.)
    assert!((a.t_law_s().unwrap() - b.t_law_s().unwrap()).abs() < 1e-9);
    for (x, y) in a.controller.states().iter().zip(b.controller.states()) {
        assert!(x.is_finite());
        assert!(
            (x.theta_dot - y.theta_dot).norm() < 0.05,
            "{:?} vs {:?}",
            x.theta_dot,
            y.theta_dot
        );
    }
}

/// Longer than `stale_after_s` (0.5 s), shorter than PX4's COM_OF_LOSS_T (1 s): the vehicles
/// are still in OFFBOARD, the law re-engages from where they are, and the formation recovers.
#[test]
fn a_stall_under_a_second_re_engages_and_the_formation_recovers() {
    let mut f = converged();
    for _ in 0..(0.8 * 250.0) as usize {
        f.step_plant();
    }
    f.tick(0.8);
    assert_eq!(stalls(&f), 1, "a 0.8 s pause must be reported as a stall");
    assert!(f.controller.in_law().iter().all(|&x| x));
    for s in f.controller.states() {
        assert_eq!(
            s.theta,
            nalgebra::Vector3::zeros(),
            "re-engaged states start at θ = 0"
        );
    }
    let t = f.t_law_s().unwrap();
    f.run_until(t + 20.0, |_| {});
    eprintln!(
        "20 s after a 0.8 s stall: formation error {:.4} m",
        f.formation_error_m()
    );
    assert!(f.formation_error_m() < 0.05);
}

/// Past COM_OF_LOSS_T PX4's failsafe holds the vehicles: the service takes them as lost (its own
/// fault), so that its flight sequence brings them back to OFFBOARD by itself.
#[test]
fn a_two_second_stall_hands_the_vehicles_back_to_their_flight_sequence() {
    let mut f = converged();
    for _ in 0..(2.0 * 250.0) as usize {
        f.step_plant();
    }
    f.tick(2.0);
    assert_eq!(stalls(&f), 1);
    for _ in 0..(2.0 * 250.0) as usize {
        f.step();
    }
    let phases = f.fleet.phases();
    assert!(
        phases
            .iter()
            .all(|p| *p == gcs::service::fleet::Phase::Lost),
        "{phases:?}"
    );
    for s in f.controller.states() {
        assert!(s.is_finite());
    }
}
