//! What an operator does and what goes wrong, in sequence, against the simulator in lockstep
//! with the whole flight sequence (commands sent and acknowledged): hold then resume of the
//! fleet, holding the hub vehicle, stalls of the service short and long, a pilot taking a
//! vehicle right after a stall, an edge change that leaves a vehicle alone, an absurd
//! transition, a vehicle leaving the geofence. Each test names the finding of issue 15 it
//! guards against; each of those fails on `2fcdaa8`, where the finding was measured.

mod support;

use gcs::service::events::EventKind;
use gcs::service::fleet::{HoldCause, Phase};
use gcs::service::handle::{ErrorKind, FormationChangeSpec, VehicleAction};
use gcs::service::snapshot::EdgeView;
use support::demo_config_ephemeral;
use support::lockstep::LockstepFlight;
use vehicle_sim::SimConfig;

/// PX4's Hold (AUTO.LOITER), as another ground station or a pilot's switch selects it
/// (vehicle-sim flies no manual mode).
const HOLD: (u8, u8) = (4, 3);
const OFFBOARD: u8 = 6;

fn flight(cfg: gcs::service::Config) -> LockstepFlight {
    let mut sim = SimConfig::paper(4).unwrap();
    sim.ready_delay_s = 0.2;
    let mut f = LockstepFlight::new(cfg, sim);
    f.engage(5.0);
    f
}

fn converged() -> LockstepFlight {
    let mut f = flight(demo_config_ephemeral());
    f.run_until(25.0, |_| {});
    assert!(f.formation_error_m() < 0.03, "{}", f.formation_error_m());
    f
}

fn phases(f: &LockstepFlight) -> Vec<Phase> {
    f.controller.phases()
}

fn causes(f: &LockstepFlight) -> Vec<Option<HoldCause>> {
    (0..4).map(|j| f.controller.hold_cause(j)).collect()
}

/// Runs `seconds` and returns whether vehicle `j` was ever back in OFFBOARD meanwhile.
fn offboard_during(f: &mut LockstepFlight, j: usize, seconds: f64) -> bool {
    let steps = (seconds * f.sim.config().physics_hz).round() as u64;
    let mut seen = false;
    for _ in 0..steps {
        f.step();
        seen |= f.truth()[j].main_mode == OFFBOARD;
    }
    seen
}

/// Runs until every vehicle flies (or `seconds` pass) and then `settle_s` more; returns the
/// formation error from truth.
fn reform(f: &mut LockstepFlight, seconds: f64, settle_s: f64) -> f64 {
    let until = f.sim.t_s() + seconds;
    while f.sim.t_s() < until && !phases(f).iter().all(|p| *p == Phase::Flying) {
        f.step();
    }
    assert!(
        phases(f).iter().all(|p| *p == Phase::Flying),
        "not every vehicle flies again: {:?} {:?}",
        phases(f),
        causes(f)
    );
    f.run_for(settle_s);
    f.formation_error_m()
}

/// The fleet's hold, as the dashboard's button sends it, and 4 s for every vehicle to hold.
fn hold_fleet(f: &mut LockstepFlight) {
    assert!(f.fleet(VehicleAction::Hold).is_empty());
    f.run_for(4.0);
    assert!(
        phases(f).iter().all(|p| *p == Phase::Holding),
        "{:?}",
        phases(f)
    );
}

fn lone_holds(f: &LockstepFlight, after_id: u64) -> usize {
    f.events
        .since(after_id, 10_000)
        .iter()
        .filter(|e| {
            matches!(
                e.kind,
                EventKind::Holding {
                    cause: HoldCause::Lone,
                    ..
                }
            )
        })
        .count()
}

/// Issue 15: "Fleet hold, then fleet resume, never re-forms" (the dashboard's own buttons): on
/// 2fcdaa8 each vehicle was engaged alone, found alone, held again, and all four stayed held.
#[test]
fn a_fleet_hold_then_resume_reforms_as_one() {
    let mut f = converged();
    hold_fleet(&mut f);
    assert!(causes(&f).iter().all(|c| *c == Some(HoldCause::Operator)));
    assert!(
        f.truth().iter().all(|t| t.main_mode != OFFBOARD),
        "held in Hold"
    );
    let mark = f.events.last_id();
    assert!(f.fleet(VehicleAction::Resume).is_empty());
    let err = reform(&mut f, 15.0, 20.0);
    eprintln!("fleet hold 4 s, resume: formation error 20 s after all flew {err:.4} m");
    assert!(err < 0.05, "{err}");
    assert_eq!(
        lone_holds(&f, mark),
        0,
        "a resumed fleet came back one at a time"
    );
    assert!(
        f.busiest_second() <= 10,
        "{} events in a second",
        f.busiest_second()
    );
}

/// Issue 15: "Holding the hub vehicle": on 2fcdaa8 uav4, whose only edge is to uav2, stayed
/// flying in the law with no neighbour, no event, and a formation error of 1.3 mm because the
/// error counted only edges between vehicles in the law.
#[test]
fn holding_the_hub_holds_the_vehicle_left_alone_and_the_error_still_sees_it() {
    let mut f = converged();
    f.command(1, VehicleAction::Hold).unwrap();
    f.run_for(1.0);
    assert_eq!(phases(&f)[3], Phase::Holding, "{:?}", phases(&f));
    assert_eq!(f.controller.hold_cause(3), Some(HoldCause::Lone));
    assert_eq!(f.controller.in_law(), &[true, false, true, false]);
    assert_eq!(lone_holds(&f, 0), 1);
    // The reported error covers every edge between airborne vehicles, held ones included.
    let s = f.snapshot();
    let p = |j: usize| nalgebra::Vector3::from(s.vehicles[j].p_m.unwrap());
    let o = |j: usize| nalgebra::Vector3::from(s.vehicles[j].offset_m);
    let want = f
        .cfg
        .graph
        .edges()
        .iter()
        .map(|e| (p(e.a) - p(e.b) - (o(e.a) - o(e.b))).norm())
        .fold(0.0, f64::max);
    assert_eq!(s.formation_error_m, Some(want));
    // The paper's reference keeps moving; the held pair falls behind, and the error says so.
    f.run_for(5.0);
    let behind = f.snapshot().formation_error_m.unwrap();
    assert!(behind > 1.0, "uav2 and uav4 held 6 s: {behind} m");
    // Resumed, the hub comes back and brings uav4 with it.
    f.command(1, VehicleAction::Resume).unwrap();
    let err = reform(&mut f, 20.0, 30.0);
    eprintln!("hub held 6 s, resumed: formation error 30 s after all flew {err:.4} m");
    assert!(err < 0.05, "{err}");
}

/// Longer than `stale_after_s`, shorter than COM_OF_LOSS_T: every vehicle is still in OFFBOARD
/// and rejoins by itself.
#[test]
fn after_a_short_stall_the_vehicles_still_in_offboard_rejoin_by_themselves() {
    let mut f = converged();
    f.stall(0.7);
    let err = reform(&mut f, 10.0, 20.0);
    eprintln!("0.7 s stall: formation error 20 s after {err:.4} m");
    assert!(err < 0.05, "{err}");
}

/// Issue 15: "A 2 s stall of the service": on 2fcdaa8 the vehicles came back one at a time and
/// were held one after the other; and "a pilot's takeover within 3 s of a stall is
/// overridden". Past COM_OF_LOSS_T the vehicles' failsafe has taken them out of OFFBOARD: they
/// stay out until the operator resumes them, and then re-form together.
#[test]
fn after_a_long_stall_the_vehicles_out_of_offboard_stay_out_until_resumed_then_reform() {
    let mut f = converged();
    f.stall(2.0);
    f.run_for(2.0);
    assert!(
        phases(&f).iter().all(|p| *p == Phase::Holding),
        "{:?}",
        phases(&f)
    );
    assert!(
        causes(&f).iter().all(|c| *c == Some(HoldCause::Pilot)),
        "{:?}",
        causes(&f)
    );
    for j in 0..4 {
        assert!(
            !offboard_during(&mut f, j, 2.5),
            "uav{} back in OFFBOARD by itself",
            j + 1
        );
    }
    let mark = f.events.last_id();
    assert!(f.fleet(VehicleAction::Resume).is_empty());
    let err = reform(&mut f, 15.0, 25.0);
    eprintln!("2 s stall, resumed: formation error 25 s after all flew {err:.4} m");
    assert!(err < 0.05, "{err}");
    assert_eq!(lone_holds(&f, mark), 0);
}

/// Issue 15: "A pilot's takeover within 3 s of a stall is overridden": on 2fcdaa8 a vehicle
/// found out of OFFBOARD during the stall recovery was marked lost and switched back.
#[test]
fn a_pilot_taking_a_vehicle_right_after_a_stall_keeps_it() {
    let mut f = converged();
    f.stall(0.7);
    f.pilot_mode(0, HOLD.0, HOLD.1);
    f.run_for(1.5);
    assert_eq!(
        f.controller.hold_cause(0),
        Some(HoldCause::Pilot),
        "{:?}",
        phases(&f)
    );
    assert!(
        !offboard_during(&mut f, 0, 10.0),
        "the service took uav1 back"
    );
    assert_eq!(
        (f.truth()[0].main_mode, f.truth()[0].sub_mode),
        HOLD,
        "still the pilot's mode"
    );
    // uav1 was a neighbour of uav2 and uav3 (which still have each other) and flies no more.
    assert_eq!(f.controller.in_law(), &[false, true, true, true]);
}

/// Issue 15: "an edge change over the API is not checked against who is in the law".
#[test]
fn an_edge_change_that_leaves_a_vehicle_without_a_neighbour_in_the_law_holds_it() {
    let mut f = converged();
    f.command(0, VehicleAction::Hold).unwrap();
    f.run_for(1.0);
    assert_eq!(f.controller.in_law(), &[false, true, true, true]);
    // uav3's only edge becomes the one to the held uav1.
    let edge = |a: &str, b: &str| EdgeView {
        a: a.into(),
        b: b.into(),
        k: 3.0,
    };
    f.controller
        .set_formation(FormationChangeSpec {
            offsets_m: None,
            edges: Some(vec![
                edge("uav1", "uav2"),
                edge("uav1", "uav3"),
                edge("uav2", "uav4"),
            ]),
            transition_s: None,
            force: false,
            assignment: None,
        })
        .unwrap();
    f.run_for(0.5);
    assert_eq!(f.controller.hold_cause(2), Some(HoldCause::Lone));
    assert_eq!(f.controller.in_law(), &[false, true, false, true]);
    // uav1 resumed: uav3 has a neighbour again and comes back with it.
    f.command(0, VehicleAction::Resume).unwrap();
    let err = reform(&mut f, 20.0, 30.0);
    assert!(err < 0.05, "{err}");
}

/// Issue 15: "`transition_s` has no upper bound": 1e300 s was accepted and every later change
/// refused with 409 for ever.
#[test]
fn an_absurd_transition_is_refused_naming_the_maximum_and_later_changes_go_through() {
    let mut f = converged();
    let line = gcs::plan::preset_offsets(
        gcs::plan::presets::Preset::Line,
        &f.controller.plan().offsets.current(f.t_law_s().unwrap()),
        Some(3.0),
    )
    .0;
    let spec = |t| FormationChangeSpec {
        offsets_m: Some(line.clone()),
        edges: None,
        transition_s: t,
        force: false,
        assignment: None,
    };
    let e = f.controller.set_formation(spec(Some(1e300))).unwrap_err();
    assert_eq!(e.kind, ErrorKind::Unprocessable);
    assert_eq!(e.field, "transition_s");
    assert!(e.reason.contains("max_transition_s = 600"), "{}", e.reason);
    let a = f.controller.set_formation(spec(None)).unwrap();
    assert!(a.transition_s > 0.0 && a.transition_s <= 600.0);
}

/// The safety guard, independent of the law: a vehicle flying the plan out of the geofence is
/// held with an event that names the rule and the values, and stays out until resumed.
#[test]
fn the_guard_holds_a_vehicle_that_leaves_the_geofence_and_only_the_operator_brings_it_back() {
    let mut cfg = demo_config_ephemeral();
    // The paper's v_d carries the square north by 10 (1 − cos 0.1 t) m: uav1 (offset +2 m
    // from a centroid near 9.75 m) crosses 20 m north near t = 20 s.
    cfg.safety.north_m = [-100.0, 20.0];
    let mut f = flight(cfg);
    let mut breach = None;
    while breach.is_none() {
        assert!(f.sim.t_s() < 60.0, "no breach in 60 s: {:?}", phases(&f));
        f.step();
        breach = f.events.history().into_iter().find_map(|e| match e.kind {
            EventKind::SafetyBreach { rule, detail, .. } => Some((e.vehicle, rule, detail)),
            _ => None,
        });
    }
    let (who, rule, detail) = breach.expect("a vehicle crossed 20 m north");
    assert_eq!(rule, "geofence");
    assert!(
        detail.contains("north") && detail.contains("20"),
        "{detail}"
    );
    let j = f
        .cfg
        .vehicles
        .iter()
        .position(|v| Some(&v.name) == who.as_ref())
        .unwrap();
    assert_eq!(f.controller.hold_cause(j), Some(HoldCause::Safety));
    let x_at_breach = f.truth()[j].p_ned_m.x;
    f.run_for(10.0);
    assert_eq!(
        f.controller.hold_cause(j),
        Some(HoldCause::Safety),
        "no rejoin by itself"
    );
    let x = f.truth()[j].p_ned_m.x;
    assert!(
        x < 22.0 && (x - x_at_breach).abs() < 2.0,
        "held near the fence: {x} m"
    );
}

/// The model-based test's finding: a vehicle resumed far from its place (a landing left to
/// run 30 s in the paper's groundless world while the others climb: 51 m below them) was engaged with its whole
/// error in the formation sum, its `u` ran to 50 m/s within 0.3 s and (27)'s coupling turned it
/// past 90°. Engaged with the error in `θ` (docs/design.md §8) it climbs back level, and the
/// guard lets it return from below the floor it sank through.
#[test]
fn a_vehicle_resumed_fifty_metres_below_its_place_climbs_back_level_and_reforms() {
    let mut f = converged();
    f.command(1, VehicleAction::Land).unwrap();
    f.run_for(30.0);
    let formation_z = f.truth()[0].p_ned_m.z;
    let below_m = f.truth()[1].p_ned_m.z - formation_z;
    assert!(below_m > 18.0, "sank {below_m} m below the others");
    f.command(1, VehicleAction::Resume).unwrap();
    let mut worst_tilt_deg: f64 = 0.0;
    let until = f.sim.t_s() + 60.0;
    while f.sim.t_s() < until {
        f.step();
        let q = f.truth()[1].q;
        worst_tilt_deg = worst_tilt_deg.max(
            (q * nalgebra::Vector3::z())
                .z
                .clamp(-1.0, 1.0)
                .acos()
                .to_degrees(),
        );
    }
    let fe = f.formation_error_m();
    eprintln!("resumed {below_m:.1} m below: worst tilt {worst_tilt_deg:.1}°, formation error after 60 s {fe:.4} m");
    assert!(
        phases(&f).iter().all(|p| *p == Phase::Flying),
        "{:?} {:?}",
        phases(&f),
        causes(&f)
    );
    assert!(worst_tilt_deg < 30.0, "tilted {worst_tilt_deg}°");
    assert!(fe < 0.05, "formation error {fe} m");
}

/// The model-based test's finding: with the whole fleet held, law time stands still, so a
/// formation change asked for then started a transition that never ended, and every later
/// formation, reference and gains change was refused as "a formation transition is under way
/// until t_law = …" for as long as the fleet stayed held. It now ends at once on its target,
/// with an event, and the fleet resumed re-forms on it.
#[test]
fn changes_while_the_whole_fleet_is_held_all_go_through_and_the_resumed_fleet_flies_the_last() {
    let mut f = converged();
    hold_fleet(&mut f);
    let t = f.t_law_s().unwrap();
    let spec = |f: &LockstepFlight, preset| {
        let current = f.controller.plan().offsets.current(t);
        FormationChangeSpec {
            offsets_m: Some(gcs::plan::preset_offsets(preset, &current, Some(4.0)).0),
            edges: None,
            transition_s: None,
            force: false,
            assignment: None,
        }
    };
    let line = spec(&f, gcs::plan::presets::Preset::Line);
    f.controller.set_formation(line).expect("the first change");
    f.run_for(0.5);
    let ended = f
        .events
        .history()
        .iter()
        .any(|e| matches!(&e.kind, EventKind::TransitionDone { what } if what == "formation"));
    assert!(ended, "the unflown transition ends, and says so");
    let wedge = spec(&f, gcs::plan::presets::Preset::Wedge);
    let target = wedge.offsets_m.clone().unwrap();
    f.controller
        .set_formation(wedge)
        .expect("a second change while held is not refused as one under way");
    f.controller
        .set_gains(gcs::service::handle::GainsPatch {
            l_p: Some(7.5),
            ..Default::default()
        })
        .expect("nor is a gains change");
    f.run_for(0.5);
    assert_eq!(f.t_law_s().unwrap(), t, "law time stood still meanwhile");
    assert!(f.fleet(VehicleAction::Resume).is_empty());
    let err = reform(&mut f, 15.0, 25.0);
    let flown = f.controller.plan().offsets.current(f.t_law_s().unwrap());
    for (a, b) in flown.iter().zip(&target) {
        assert!((a - b).norm() < 1e-9, "flies {a:?}, asked {b:?}");
    }
    eprintln!("changes while held, then resume: formation error 25 s after all flew {err:.4} m");
    assert!(err < 0.05, "{err}");
}
