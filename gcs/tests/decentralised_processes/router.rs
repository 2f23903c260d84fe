//! The router deployment as processes (docs/design.md §18): `gcs router` on a port the test
//! picks, four `gcs agent`s each a Zenoh client of it and `gcs run` as the station, a peer
//! connecting to it, every session from the configuration (`[decentralised]`,
//! `[decentralised.agents.<vehicle>] mode = "client"`). No session connects to another but
//! through the router:
//!
//! - the station shows every vehicle flying, with its position;
//! - its formation change is applied by all four at one switch law time, none late, and flown
//!   (the truth within 5 cm of the new offsets after the blend);
//! - the router killed for 3 s and started again on its port: every agent, alone meanwhile, is
//!   held alone (its lone hold), every session reconnects by itself, the station shows all four
//!   flying again and the formation is back within 5 cm;
//! - its landing lands all four; every agent, the station and the router exit with status 0.

use std::net::TcpStream;
use std::process::Command;
use std::time::{Duration, Instant};

use crate::api::*;
use crate::processes::*;

/// The formation asked for through the router: the square at 4 m.
const NEW_M: [[f64; 2]; N] = [[0.0, 0.0], [0.0, 4.0], [4.0, 0.0], [4.0, 4.0]];

/// `gcs router` listening on `port`, once it accepts connections (clients give up on a router
/// they cannot reach when they open).
fn start_router(port: u16) -> Proc {
    let router = Proc::start(
        "router",
        Command::new(env!("CARGO_BIN_EXE_gcs"))
            .args(["router", "--listen", &format!("tcp/127.0.0.1:{port}")])
            .env("RUST_LOG", "info"),
    );
    let up = Instant::now();
    while TcpStream::connect(("127.0.0.1", port)).is_err() {
        assert!(
            up.elapsed() < Duration::from_secs(10),
            "the router never listened:\n{}",
            router.output()
        );
        std::thread::sleep(Duration::from_millis(50));
    }
    router
}

#[test]
fn agents_and_the_station_fly_change_and_land_through_a_router() {
    let router_port = free_tcp_port();
    let mut router = start_router(router_port);
    let mut fleet = start_fleet_sessions("router", 300.0, Sessions::Router(router_port), &[]);
    // The truth log's clock: the simulator started just now.
    let t0 = Instant::now();
    let sim_s = || t0.elapsed().as_secs_f64();
    let port = free_tcp_port();
    let mut station = fleet.start_station(port);
    let api = Api::new(port);
    let all = [0, 1, 2, 3];

    api.wait_state(
        "all four flying, shown through the router",
        Duration::from_secs(60),
        all_flying_with_positions,
    );
    // Converged from the spawn grid first (as in station.rs).
    std::thread::sleep(Duration::from_secs(12));
    let (start_s, transition_s) = api.change_formation(&NEW_M);
    let settled = start_s + transition_s + 12.0;
    api.wait_state("the transition's end", Duration::from_secs(120), |s| {
        t_law(s) > settled
    });
    let t_changed = sim_s();
    std::thread::sleep(Duration::from_secs(3));
    let t_checked = sim_s();

    // The router lost for 3 s (SIGKILL), then started again on its port.
    router.signal("-KILL");
    let _ = router.wait(Duration::from_secs(10));
    let t_lost = sim_s();
    std::thread::sleep(Duration::from_secs(3));
    router = start_router(router_port);
    api.wait_state(
        "all four flying again once the router is back",
        Duration::from_secs(60),
        all_flying_with_positions,
    );
    let t_back = sim_s();
    eprintln!("router lost at {t_lost:.1} s, all four flying again at {t_back:.1} s");
    std::thread::sleep(Duration::from_secs(15));
    let t_reformed = sim_s();
    let (ends, steps) = api.land_fleet(&mut fleet, &mut station);
    router.signal("-TERM");
    let rt = router.wait(Duration::from_secs(10));
    assert!(rt.success(), "router: {rt}\n{}", router.output());

    let (worst, samples) = worst_error_to_m(&steps, &all, t_changed, t_checked, &NEW_M);
    let (again, again_n) = worst_error_to_m(&steps, &all, t_back + 12.0, t_reformed, &NEW_M);
    eprintln!(
        "after the router's loss: {:.1} mm from 12 s after all four flew again ({again_n} samples)",
        again * 1e3
    );
    assert!(
        again_n >= 10 && again < 0.05,
        "{again} m over {again_n} samples"
    );
    eprintln!(
        "through the router: {:.1} mm from the new offsets over {samples} samples",
        worst * 1e3
    );
    assert!(samples >= 3, "{samples} samples");
    assert!(worst < 0.05, "{worst} m from the new offsets");
    let mut applied = Vec::new();
    for (j, end) in ends.into_iter().enumerate() {
        let (status, summary) = end.unwrap();
        eprintln!("{}", figures(NAMES[j], &summary));
        assert!(status.success(), "{}: {status}\n{}", NAMES[j], fleet.log(j));
        assert_eq!(summary["phase"], "landed", "{summary}");
        assert!(
            summary["lone_holds"].as_u64().unwrap() >= 1,
            "{}: not held alone while the router was gone: {summary}",
            NAMES[j]
        );
        let plans: Vec<(u64, f64, bool)> = summary["plans_applied"]
            .as_array()
            .unwrap()
            .iter()
            .map(|p| {
                (
                    p["seq"].as_u64().unwrap(),
                    p["switch_at_s"].as_f64().unwrap(),
                    p["late"].as_bool().unwrap(),
                )
            })
            .collect();
        applied.push(plans);
    }
    eprintln!(
        "plans applied (seq, switch law time, late): {:?}",
        applied[0]
    );
    assert_eq!(applied[0].len(), 2, "formation, land: {applied:?}");
    assert_eq!(applied[0][0].1, start_s, "the formation's switch");
    assert!(applied[0].iter().all(|p| !p.2), "none late: {applied:?}");
    for a in &applied[1..] {
        assert_eq!(
            a, &applied[0],
            "every agent the same plans at the same times"
        );
    }
}
