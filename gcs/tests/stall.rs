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
    // Re-engaged as a group (docs/design.md §8): ξ̂ = ψ = p − θ placed exactly in the
    // formation's shape, each vehicle's error from it (here what is left of the converged
    // flight's, millimetres) in θ, and the fit's θ summing to zero.
    let t_law = f.t_law_s().unwrap();
    let offsets = f.controller.plan().offsets.current(t_law);
    let states = f.controller.states();
    let mut sum = nalgebra::Vector3::zeros();
    for (j, s) in states.iter().enumerate() {
        assert_eq!(s.psi, s.xi_hat);
        assert_eq!(s.theta_dot, nalgebra::Vector3::zeros());
        assert!(s.theta.norm() < 0.01, "θ = {:?}", s.theta);
        let shape = (s.xi_hat - states[0].xi_hat) - (offsets[j] - offsets[0]);
        assert!(shape.norm() < 1e-9, "vehicle {j}: {shape:?}");
        sum += s.theta;
    }
    assert!(sum.norm() < 1e-9, "Σθ = {sum:?}");
    let t = f.t_law_s().unwrap();
    f.run_until(t + 20.0, |_| {});
    eprintln!(
        "20 s after a 0.8 s stall: formation error {:.4} m",
        f.formation_error_m()
    );
    assert!(f.formation_error_m() < 0.05);
}

/// Past COM_OF_LOSS_T the vehicles' offboard-loss failsafe has taken them out of OFFBOARD (PX4
/// sets the user's intention to the failsafe's mode, so it does not return by itself): the
/// service holds them for the operator and never switches them back on its own
/// (docs/design.md §13.5; operator_sequences.rs resumes them).
#[test]
fn a_two_second_stall_leaves_the_vehicles_their_failsafe_took_out_held_for_the_operator() {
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
            .all(|p| *p == gcs::service::fleet::Phase::Holding),
        "{phases:?}"
    );
    for j in 0..4 {
        assert_eq!(
            f.controller.hold_cause(j),
            Some(gcs::service::fleet::HoldCause::Pilot)
        );
        assert_ne!(f.truth()[j].main_mode, 6, "back in OFFBOARD");
    }
    for s in f.controller.states() {
        assert!(s.is_finite());
    }
}

/// `config/px4-sitl.toml` (the ramp model at 9 rad/s) on the px4-sih airframe, climbing at
/// 0.5 m/s, the service held up for 0.4 s while the vehicles fly on; `read` says whether the
/// service read its sockets meanwhile or finds the backlog only after the late tick. Returns
/// how far from the reference's height the formation ends 10 s later, the worst of that on the
/// way, and the formation error at the end.
fn climb_through_a_hold_up(read: bool) -> (f64, f64, f64) {
    let cfg = gcs::service::Config::parse(include_str!("../../config/px4-sitl.toml")).unwrap();
    let mut f = LockstepFlight::new(cfg, support::lockstep::px4_sih_hover(4));
    f.engage(5.0);
    f.run_until(20.0, |_| {});
    let height = |f: &LockstepFlight| -f.truth().iter().map(|t| t.p_ned_m.z).sum::<f64>() / 4.0;
    let (t0, h0) = (f.truth()[0].t_s, height(&f));
    let off = |f: &LockstepFlight| height(f) - h0 - 0.5 * (f.truth()[0].t_s - t0);
    for _ in 0..200 {
        if read {
            f.step_plant();
        } else {
            f.step_plant_unread();
        }
    }
    f.tick(0.4);
    f.read_backlog();
    assert_eq!(stalls(&f), 0, "0.4 s is within stale_after_s: a late tick");
    let mut worst_m: f64 = 0.0;
    let t = f.t_law_s().unwrap();
    f.run_until(t + 10.0, |f| worst_m = worst_m.max(off(f).abs()));
    (off(&f), worst_m, f.formation_error_m())
}

/// A hiccup of the service while the vehicles fly on costs the formation no height. The late
/// tick is sub-stepped over the pause on the newest sample, and the ramp model compares each
/// sample at its own age (docs/disturbance.md §2), up to `MAX_CARRY_S`; older, it only
/// predicts. Measured 10 s after a 0.4 s hold-up, from the reference's height (worst on the
/// way), formation error:
/// - sockets read during the pause (the late tick has a fresh sample): +0.3 mm (26 mm), 3 mm;
///   when every sample was taken as held from each sub-step's start it ended 0.147 m low
///   (0.193 m), and a 0.2 s pause left it 0.05 m high;
/// - the backlog read after the late tick (a 0.4 s old sample, then a fresh one): the same;
///   carried forward by 0.4 s, without the limit, the observer ran away: over UDP against
///   vehicle-sim it drove `d̂` to its limit and back and the formation 2.9 m apart.
/// The law has no absolute position to come back to, so what a transient costs stays.
#[test]
fn a_short_hold_up_of_the_service_in_the_climb_costs_the_formation_no_height() {
    for read in [true, false] {
        let (end_m, worst_m, fe_m) = climb_through_a_hold_up(read);
        eprintln!(
            "0.4 s hold-up in the climb, sockets read meanwhile: {read}: 10 s later {end_m:+.4} m from the reference's height, {worst_m:.4} m at worst; formation error {fe_m:.4} m"
        );
        assert!(end_m.abs() < 0.01, "read {read}: {end_m} m");
        assert!(worst_m < 0.05, "read {read}: {worst_m} m");
        assert!(fe_m < 0.01, "read {read}: {fe_m} m");
    }
}
