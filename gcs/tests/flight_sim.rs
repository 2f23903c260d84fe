//! The service flying `vehicle-sim` in-process, the paper scenario at 50 Hz: identical
//! trajectories with real and NaN velocity fields (lockstep, simulated clock), convergence over
//! UDP in real time, under packet loss and latency, with a vehicle cut off, and with one vehicle
//! held, resumed and landed through the service's handle.

mod support;

use std::time::Duration;

use gcs::service::events::EventKind;
use gcs::service::fleet::Phase;
use gcs::service::handle::VehicleAction;
use support::lockstep::LockstepFlight;
use support::{demo_config_ephemeral, formation_error, start, velocity_error, Sample};
use vehicle_sim::faults::{Impairment, VelocityFields};
use vehicle_sim::{Fault, SimConfig};

const ALL: [usize; 4] = [0, 1, 2, 3];

fn final_errors(samples: &[Sample], among: &[usize]) -> (f64, f64) {
    let last = samples.last().unwrap();
    (formation_error(last, among), velocity_error(last, among))
}

/// The claim "the service never reads a velocity field" as identity: the same deterministic
/// tick schedule (lockstep, simulated clock) with real and with NaN velocity fields on the wire
/// gives the same trajectories to 1e-9 m.
#[test]
fn real_and_nan_velocity_fields_fly_identical_trajectories_in_lockstep() {
    let run = |fields: VelocityFields| {
        let mut sim = SimConfig::paper(4).unwrap();
        sim.velocity_fields = fields;
        sim.ready_delay_s = 0.2;
        let mut f = LockstepFlight::new(demo_config_ephemeral(), sim);
        f.engage(5.0);
        let mut path = Vec::new();
        f.run_until(30.0, |f| {
            path.push(f.truth().iter().map(|t| t.p_ned_m).collect::<Vec<_>>())
        });
        (path, f.velocity_fields, f.formation_error_m())
    };
    let (real, real_counts, fe_real) = run(VelocityFields::Real);
    let (nan, nan_counts, _) = run(VelocityFields::Nan);
    // The NaN run really carried NaN on the wire, in every position frame; the real one none.
    assert!(nan_counts.position_frames > 1000, "{nan_counts:?}");
    assert_eq!(nan_counts.nan_velocity_frames, nan_counts.position_frames);
    assert_eq!(real_counts.nan_velocity_frames, 0);
    assert_eq!(real.len(), nan.len());
    let mut worst: f64 = 0.0;
    for (a, b) in real.iter().zip(&nan) {
        for (p, q) in a.iter().zip(b) {
            worst = worst.max((p - q).norm());
        }
    }
    eprintln!(
        "{} ticks compared, largest position difference {worst:.3e} m; formation error at 30 s {fe_real:.4} m",
        real.len()
    );
    assert!(worst <= 1e-9, "trajectories differ by {worst} m");
    // And it is a flight worth comparing: the formation converged.
    assert!(fe_real < 0.05, "formation error {fe_real} m");
}

/// Over a lossy link the vehicles reach OFFBOARD seconds apart (a lost command is retried), and
/// the paper's vehicles, released from Table I's start when they enter OFFBOARD, drift with
/// Table I's velocities until the last one is there and the formation engages. Engaged then
/// with `θ = 0`, the whole error drove `θ̈` and tipped uav2 to 84° here within a second, and
/// past 90° over UDP with loss (the guard held it and left uav4 alone:
/// `converges_with_ten_percent_loss…` failed about half its runs when its arming went so). Every engagement now starts with each vehicle's error in
/// `θ` (docs/design.md §8): no vehicle tilts past the guard's default 60°, and the formation
/// forms.
#[test]
fn a_fleet_that_enters_offboard_seconds_apart_engages_without_tipping_over() {
    let mut sim = SimConfig::paper(4).unwrap();
    sim.ready_delay_s = 0.2;
    let mut f = LockstepFlight::new(demo_config_ephemeral(), sim);
    while !(0..4).all(|j| f.controller.phase(j) == Phase::Warmup) {
        assert!(f.sim.t_s() < 10.0, "{:?}", f.controller.phases());
        f.step();
    }
    let arm_at = |f: &mut LockstepFlight, j: usize| {
        f.sim
            .arm_offboard(j)
            .expect("warmed up: OFFBOARD is available");
    };
    for _ in 0..10 {
        f.step();
    }
    arm_at(&mut f, 1);
    arm_at(&mut f, 2);
    let late = f.sim.t_s() + 3.0;
    while f.sim.t_s() < late {
        f.step();
    }
    arm_at(&mut f, 0);
    arm_at(&mut f, 3);
    while !f.controller.phases().iter().all(|p| *p == Phase::Flying) {
        assert!(f.sim.t_s() < late + 5.0, "{:?}", f.controller.phases());
        f.step();
    }
    let fe_engaged = f.formation_error_m();
    let mut worst = (0.0f64, 0usize);
    f.run_until(30.0, |f| {
        for (j, t) in f.truth().iter().enumerate() {
            let tilt = (t.q * nalgebra::Vector3::z())
                .z
                .clamp(-1.0, 1.0)
                .acos()
                .to_degrees();
            if tilt > worst.0 {
                worst = (tilt, j);
            }
        }
    });
    let fe = f.formation_error_m();
    eprintln!(
        "engaged {:.1} m from the formation; largest tilt {:.1}° (uav{}); formation error at 30 s {fe:.4} m",
        fe_engaged,
        worst.0,
        worst.1 + 1
    );
    assert!(worst.0 < 60.0, "uav{} tilted {:.1}°", worst.1 + 1, worst.0);
    assert!(
        f.controller.phases().iter().all(|p| *p == Phase::Flying),
        "{:?}",
        f.controller.phases()
    );
    assert!(fe < 0.05, "formation error {fe} m");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn paper_scenario_converges_over_udp_in_real_time() {
    let cfg = demo_config_ephemeral();
    let f = start(cfg.clone(), |c| c.velocity_fields = VelocityFields::Nan).await;
    let s = f.record_until(60.0, Duration::from_millis(500)).await;
    let (fe, ve) = final_errors(&s, &ALL);
    eprintln!("over UDP, NaN velocity fields: formation {fe:.4} m, velocity {ve:.4} m/s");
    assert!(
        fe < 0.05 && ve < 0.05,
        "formation {fe} m, velocity {ve} m/s"
    );
    f.service.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn converges_with_ten_percent_loss_and_20_ms_latency_each_way() {
    let cfg = demo_config_ephemeral();
    let bad = Impairment {
        loss: 0.10,
        latency_s: 0.020,
        jitter_s: 0.0,
        duplicate: 0.0,
    };
    let f = start(cfg.clone(), |c| {
        c.uplink = bad;
        c.downlink = bad;
    })
    .await;
    let s = f.record_until(60.0, Duration::from_millis(500)).await;
    let (fe, ve) = final_errors(&s, &ALL);
    eprintln!("10 % loss, 20 ms each way: formation {fe:.4} m, velocity {ve:.4} m/s");
    // Looser than the clean run: 40 ms of round-trip delay and lost setpoints cost some accuracy.
    let why = || {
        format!(
            "phases {:?}; events {:#?}",
            f.service.phases(),
            f.service.shared.events.history()
        )
    };
    assert!(fe < 0.15, "formation error {fe} m: {}", why());
    assert!(ve < 0.15, "velocity error {ve} m/s: {}", why());
    f.service.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_vehicle_cut_off_at_20_s_leaves_the_others_in_formation() {
    let cfg = demo_config_ephemeral();
    let f = start(cfg.clone(), |_| {}).await;
    f.record_until(20.0, Duration::from_millis(200)).await;
    // uav2 is the hub of Table I's graph: losing it leaves uav4 alone and {uav1, uav3} together.
    f.sim
        .inject(Fault::LinkCut {
            vehicle: 1,
            duration_s: None,
        })
        .unwrap();
    let s = f.record_until(60.0, Duration::from_millis(500)).await;
    let (fe, ve) = final_errors(&s, &[0, 2]);
    eprintln!("after the cut: formation of uav1/uav3 {fe:.4} m, velocity {ve:.4} m/s");
    assert!(fe < 0.05, "uav1/uav3 formation error {fe} m");
    assert!(ve < 0.05, "uav1/uav3 velocity error {ve} m/s");
    let events = f.service.shared.events.history();
    let has = |name: &str, pred: &dyn Fn(&EventKind) -> bool| {
        events
            .iter()
            .any(|e| e.vehicle.as_deref() == Some(name) && pred(&e.kind))
    };
    assert!(
        has("uav2", &|k| matches!(k, EventKind::Stale { .. })),
        "no stale event: {events:#?}"
    );
    assert!(events.iter().any(
        |e| matches!(&e.kind, EventKind::GraphSplit { components } if components.contains("{uav4}"))
    ));
    assert!(has("uav4", &|k| matches!(k, EventKind::Holding { .. })));
    let phases = f.service.phases();
    assert_eq!(phases[1], Phase::Lost);
    assert_eq!(phases[3], Phase::Holding);
    assert_eq!((phases[0], phases[2]), (Phase::Flying, Phase::Flying));
    // The lone vehicle holds where it was: PX4's hold keeps it near its position.
    let uav4 = &s.last().unwrap().truth[3];
    assert!(
        uav4.v_ned_mps.norm() < 0.5,
        "uav4 is not holding: {:?}",
        uav4.v_ned_mps
    );
    f.service.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn hold_resume_and_land_one_vehicle_while_the_others_fly() {
    let cfg = demo_config_ephemeral();
    let f = start(cfg.clone(), |_| {}).await;
    f.record_until(8.0, Duration::from_millis(200)).await;
    let svc = &f.service;
    let h = &f.handle;
    let uav4 = h.vehicle_index("uav4").unwrap();
    assert!(h.vehicle_index("uav9").is_err());
    let held = h
        .vehicle_command("uav4", VehicleAction::Hold)
        .await
        .unwrap();
    assert!(held.ok, "{held:?}");
    assert!(
        held.results
            .iter()
            .any(|r| r.command == "MAV_CMD_DO_SET_MODE" && r.result == "MAV_RESULT_ACCEPTED"),
        "the answer carries the vehicle's COMMAND_ACK: {held:?}"
    );
    let again = h
        .vehicle_command("uav4", VehicleAction::Hold)
        .await
        .unwrap_err();
    assert_eq!(
        again.kind,
        gcs::service::handle::ErrorKind::Conflict,
        "holding twice must be refused"
    );
    let in_hold = wait_for(|| {
        f.sim
            .vehicle_truth(uav4)
            .is_some_and(|t| t.main_mode == 4 && t.sub_mode == 3)
    })
    .await;
    assert!(in_hold, "uav4 never switched to PX4 Hold");
    f.record_until(14.0, Duration::from_millis(200)).await;
    let resumed = h
        .vehicle_command("uav4", VehicleAction::Resume)
        .await
        .unwrap();
    assert!(resumed.ok, "{resumed:?}");
    let back = wait_for(|| svc.phases()[uav4] == Phase::Flying).await;
    assert!(
        back,
        "uav4 did not rejoin: {:?}",
        svc.shared.events.history()
    );
    let s = f.record_until(40.0, Duration::from_millis(500)).await;
    let (fe, ve) = final_errors(&s, &ALL);
    eprintln!("after hold and resume of uav4: formation {fe:.4} m, velocity {ve:.4} m/s");
    assert!(
        fe < 0.05 && ve < 0.05,
        "formation {fe} m, velocity {ve} m/s"
    );
    let landed = h
        .vehicle_command("uav4", VehicleAction::Land)
        .await
        .unwrap();
    assert!(landed.ok, "{landed:?}");
    let landing = wait_for(|| {
        f.sim
            .vehicle_truth(uav4)
            .is_some_and(|t| t.main_mode == 4 && t.sub_mode == 6)
    })
    .await;
    assert!(landing, "uav4 never switched to Land");
    let phases = svc.phases();
    assert_eq!(phases[uav4], Phase::Landing);
    assert_eq!(
        &phases[..3],
        &[Phase::Flying; 3],
        "the other three keep flying"
    );
    f.service.stop().await;
}

async fn wait_for(mut pred: impl FnMut() -> bool) -> bool {
    let until = std::time::Instant::now() + Duration::from_secs(10);
    while std::time::Instant::now() < until {
        if pred() {
            return true;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    pred()
}
