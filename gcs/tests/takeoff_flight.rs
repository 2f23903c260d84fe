//! The whole flight sequence from the ground, over UDP in real time, as against PX4 SIH:
//! `config/px4-sitl.toml` on vehicle-sim's px4-sih airframe standing on one spot. Each vehicle
//! is armed and taken off with PX4's Takeoff mode, switched to OFFBOARD in Hold, engaged, and the
//! formation spreads into its square and climbs; then every vehicle lands and disarms.

mod support;

use std::time::Duration;

use gcs::service::config::LinkAddress;
use gcs::service::events::EventKind;
use gcs::service::fleet::Phase;
use gcs::service::Config;
use support::{formation_error, start_with};
use vehicle_sim::SimConfig;

const PX4_SITL: &str = include_str!("../../config/px4-sitl.toml");

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn from_the_ground_the_sih_fleet_takes_off_flies_its_formation_and_lands() {
    let mut cfg = Config::parse(PX4_SITL).unwrap();
    cfg.api = None;
    for v in &mut cfg.vehicles {
        v.address = LinkAddress::UdpIn("127.0.0.1:0".parse().unwrap());
    }
    let mut sim = SimConfig::px4_sih(4);
    sim.ready_delay_s = 0.5;
    let f = start_with(cfg, sim, Duration::from_secs(60)).await;
    let events = f.service.shared.events.history();
    for name in ["uav1", "uav2", "uav3", "uav4"] {
        assert!(
            events.iter().any(|e| e.vehicle.as_deref() == Some(name)
                && matches!(&e.kind, EventKind::CommandResult { command, result }
                    if command == "MAV_CMD_NAV_TAKEOFF" && result == "MAV_RESULT_ACCEPTED")),
            "{name} was not taken off with NAV_TAKEOFF: {events:#?}"
        );
    }
    // Engaged in the air: the takeoff ended above 2 m for every vehicle.
    for t in f.sim.truth() {
        assert!(
            -t.p_ned_m.z > 2.0,
            "vehicle {} engaged at {:.2} m",
            t.index,
            -t.p_ned_m.z
        );
    }
    let s = f.record_until(25.0, Duration::from_millis(250)).await;
    let all = [0, 1, 2, 3];
    let last = s.last().unwrap();
    let fe = formation_error(last, &all);
    let tail: Vec<_> = s.iter().filter(|x| x.t_law_s >= 15.0).collect();
    let (first, end) = (tail.first().unwrap(), tail.last().unwrap());
    // Over the simulator's own time: a loop that falls 0.25 s behind the wall clock gives the
    // time up (a slip), and over the law's (wall) time such a pause would read as a slow climb.
    // The law has no absolute position to catch up on, so over simulated time it is v_d.
    let sim_s = end.truth[0].t_s - first.truth[0].t_s;
    let climb = -(end.truth.iter().map(|t| t.p_ned_m.z).sum::<f64>()
        - first.truth.iter().map(|t| t.p_ned_m.z).sum::<f64>())
        / 4.0
        / sim_s;
    eprintln!(
        "from the ground: formation error {fe:.4} m at 25 s, climb {climb:.4} m/s over law time 15..25 s ({:.3} s of law time, {sim_s:.3} s simulated)",
        end.t_law_s - first.t_law_s
    );
    assert!(fe < 0.05, "formation error {fe} m");
    assert!((climb - 0.5).abs() < 0.02, "climb rate {climb} m/s");
    let landed = f.service.land_all(Duration::from_secs(90)).await;
    assert!(landed, "not every vehicle landed: {:?}", f.service.phases());
    assert!(f.service.phases().iter().all(|p| *p == Phase::Landed));
    assert!(f.sim.truth().iter().all(|t| !t.armed && t.landed));
    f.service.stop().await;
    let report = f.sim.stop().unwrap();
    eprintln!(
        "vehicle-sim: {} slips ({:.3} s given up)",
        report.slips, report.slipped_s
    );
}
