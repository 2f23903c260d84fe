//! The service flying `vehicle-sim` in-process over UDP loopback, the paper scenario at 50 Hz:
//! convergence with real and with NaN velocity fields (the service never reads them, so the
//! trajectories must agree), under packet loss and latency, and with a vehicle cut off.

mod support;

use std::time::Duration;

use gcs::service::events::EventKind;
use gcs::service::fleet::Phase;
use support::{demo_config_ephemeral, formation_error, start, velocity_error, Sample};
use vehicle_sim::faults::{Impairment, VelocityFields};
use vehicle_sim::Fault;

const ALL: [usize; 4] = [0, 1, 2, 3];

fn final_errors(cfg: &gcs::service::Config, samples: &[Sample], among: &[usize]) -> (f64, f64) {
    let last = samples.last().unwrap();
    (
        formation_error(cfg, last, among),
        velocity_error(last, among),
    )
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn paper_scenario_converges_with_real_and_with_nan_velocity_fields() {
    let cfg = demo_config_ephemeral();
    let (real, nan) = tokio::join!(
        start(cfg.clone(), |c| c.velocity_fields = VelocityFields::Real),
        start(cfg.clone(), |c| c.velocity_fields = VelocityFields::Nan),
    );
    let every = Duration::from_millis(250);
    let (a, b) = tokio::join!(
        real.record_until(60.0, every),
        nan.record_until(60.0, every)
    );
    let (fe_a, ve_a) = final_errors(&cfg, &a, &ALL);
    let (fe_b, ve_b) = final_errors(&cfg, &b, &ALL);
    eprintln!("real velocity fields: formation {fe_a:.4} m, velocity {ve_a:.4} m/s");
    eprintln!("NaN velocity fields:  formation {fe_b:.4} m, velocity {ve_b:.4} m/s");
    assert!(
        fe_a < 0.05 && ve_a < 0.05,
        "real: formation {fe_a} m, velocity {ve_a} m/s"
    );
    assert!(
        fe_b < 0.05 && ve_b < 0.05,
        "NaN: formation {fe_b} m, velocity {ve_b} m/s"
    );
    // The NaN run really published NaN: nothing was dropped for it because nothing read it.
    for j in 0..4 {
        assert_eq!(
            nan.service.shared.store.get(j).drops.non_finite,
            0,
            "a velocity field was inspected"
        );
    }
    // Same law time, same trajectory, up to the scheduling of two real-time runs: the service
    // never reads the velocity fields, so nothing else differs. Alone on the machine the two
    // runs stay within 0.1 m of each other (0.02 m once converged); with other flights competing
    // for the two cores, a few ms of tick jitter during the transient (rates at their limit) has
    // been seen to grow into 1.3 m, which then persists as an offset of the whole formation
    // (nothing in the law anchors absolute position). Velocities carry no such memory, so after
    // convergence they must agree closely; a service that used the NaN fields would not fly.
    let mut worst_dp: f64 = 0.0;
    let mut worst_dv_late: f64 = 0.0;
    let mut worst_at = 0.0;
    let mut compared = 0;
    for sa in a.iter().filter(|s| s.t_law_s > 1.0) {
        let sb = b
            .iter()
            .min_by(|x, y| {
                (x.t_law_s - sa.t_law_s)
                    .abs()
                    .total_cmp(&(y.t_law_s - sa.t_law_s).abs())
            })
            .unwrap();
        let dt = sb.t_law_s - sa.t_law_s;
        if dt.abs() > 0.05 {
            continue;
        }
        compared += 1;
        for j in 0..4 {
            let pb = sb.truth[j].p_ned_m - sb.truth[j].v_ned_mps * dt;
            let d = (sa.truth[j].p_ned_m - pb).norm();
            if d > worst_dp {
                worst_dp = d;
                worst_at = sa.t_law_s;
            }
            if sa.t_law_s > 20.0 {
                worst_dv_late =
                    worst_dv_late.max((sa.truth[j].v_ned_mps - sb.truth[j].v_ned_mps).norm());
            }
        }
    }
    eprintln!(
        "the two runs: largest position difference {worst_dp:.4} m (t = {worst_at:.1} s), \
         largest velocity difference after 20 s {worst_dv_late:.4} m/s, {compared} instants compared"
    );
    assert!(compared > 100, "too few instants matched: {compared}");
    assert!(
        worst_dp < 2.5,
        "trajectories differ by {worst_dp} m at t = {worst_at} s"
    );
    assert!(
        worst_dv_late < 0.05,
        "velocities differ by {worst_dv_late} m/s after convergence"
    );
    real.service.stop().await;
    nan.service.stop().await;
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
    let (fe, ve) = final_errors(&cfg, &s, &ALL);
    eprintln!("10 % loss, 20 ms each way: formation {fe:.4} m, velocity {ve:.4} m/s");
    // Looser than the clean run: 40 ms of round-trip delay and lost setpoints cost some accuracy.
    assert!(fe < 0.15, "formation error {fe} m");
    assert!(ve < 0.15, "velocity error {ve} m/s");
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
    let (fe, ve) = final_errors(&cfg, &s, &[0, 2]);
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
    let uav4 = svc.vehicle("uav4").unwrap();
    assert!(svc.vehicle("uav9").is_err());
    svc.hold(uav4).unwrap();
    assert!(svc.hold(uav4).is_err(), "holding twice must be refused");
    let held = wait_for(|| {
        f.sim
            .vehicle_truth(uav4)
            .is_some_and(|t| t.main_mode == 4 && t.sub_mode == 3)
    })
    .await;
    assert!(held, "uav4 never switched to PX4 Hold");
    f.record_until(14.0, Duration::from_millis(200)).await;
    svc.resume(uav4).unwrap();
    let back = wait_for(|| svc.phases()[uav4] == Phase::Flying).await;
    assert!(
        back,
        "uav4 did not rejoin: {:?}",
        svc.shared.events.history()
    );
    let s = f.record_until(40.0, Duration::from_millis(500)).await;
    let (fe, ve) = final_errors(&cfg, &s, &ALL);
    eprintln!("after hold and resume of uav4: formation {fe:.4} m, velocity {ve:.4} m/s");
    assert!(
        fe < 0.05 && ve < 0.05,
        "formation {fe} m, velocity {ve} m/s"
    );
    svc.land(uav4);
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
