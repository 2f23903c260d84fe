//! `gcs run` as the station of a decentralised fleet, as processes: `vehicle-sim --vehicles 4`,
//! four `gcs agent`s and `gcs run` on a configuration with `[decentralised]` (the agents take
//! their fleet id, epoch and Zenoh endpoints from it, `[decentralised.agents.<vehicle>]`; the
//! station connects to every agent's endpoint),
//! all over loopback, the API on a port the test picks. One flight, in order:
//!
//! - every vehicle shown flying, with its position, by the station's API;
//! - `PUT /api/formation` with new offsets: the truth (the simulator's positions) within 5 cm
//!   of them after the transition;
//! - `POST /api/fleet/hold` then `resume`: every vehicle out of OFFBOARD, in the air, while
//!   held; back in the law and within 5 cm of the new offsets after;
//! - the station killed (SIGKILL) and started again: the formation unchanged meanwhile (every
//!   vehicle in OFFBOARD, within 5 cm), the new station's API shows all four again and, within
//!   a few seconds, the fleet's formation (the plan learnt back from the agents,
//!   docs/design.md §19.4), so that it takes a resume (numbered above the old station's plans);
//!   it refuses an absurd offset with the central service's own error;
//! - `POST /api/fleet/land` from the new station: every agent lands and exits with status 0,
//!   and all four applied the same plans at the same switch law times, none late.

use std::collections::BTreeMap;
use std::sync::Arc;
use std::time::{Duration, Instant};

use crate::api::*;
use crate::processes::*;
use gcs::service::checks::{plan_formation, PlanView};
use gcs::service::handle::FormationRequest;
use gcs::service::Config;
use serde_json::json;

/// The formation the operator asks for: the square at 4.5 m.
const NEW_M: [[f64; 2]; N] = [[0.0, 0.0], [0.0, 4.5], [4.5, 0.0], [4.5, 4.5]];

#[test]
fn the_station_changes_holds_survives_a_restart_and_lands_the_fleet() {
    let mut fleet = start_fleet_with("station", 300.0, true);
    let t0 = Instant::now();
    let sim_s = || t0.elapsed().as_secs_f64();
    let port = free_tcp_port();
    let mut station = fleet.start_station(port);
    let mut api = Api::new(port);
    let all = [0, 1, 2, 3];

    // Shown flying by the station, every vehicle with its position.
    let s = api.wait_state(
        "all four flying",
        Duration::from_secs(60),
        all_flying_with_positions,
    );
    eprintln!(
        "all flying at law time {:.1} s ({:.1} s)",
        t_law(&s),
        sim_s()
    );
    assert!(s["vehicles"][0]["telemetry_age_s"].as_f64().unwrap() < 0.5);
    // With what each vehicle's law computes (its agent sends it in one state of ten).
    let s = api.wait_state(
        "every vehicle's thrust and velocity estimate",
        Duration::from_secs(5),
        |s| {
            s["vehicles"].as_array().is_some_and(|v| {
                v.iter()
                    .all(|v| v["thrust_norm"].is_number() && v["v_est_mps"].is_array())
            })
        },
    );
    for v in s["vehicles"].as_array().unwrap() {
        let thrust = v["thrust_norm"].as_f64().unwrap();
        assert!((0.3..0.7).contains(&thrust), "{v}");
    }
    let health = api.ok("GET", "/api/health", None);
    assert_eq!(health["mode"], "station", "{health}");
    assert_eq!(health["flying"], 4, "{health}");
    // Converged from the spawn grid first (about 15 s from the engagement, as in agents.rs).
    std::thread::sleep(Duration::from_secs(12));

    // A new formation through the API.
    let (start_s, transition_s) = api.change_formation(&NEW_M);
    let asked_at = t_law(&api.ok("GET", "/api/state", None));
    eprintln!("formation change: start {start_s:.3} s, transition {transition_s} s");
    assert!(
        start_s > asked_at && start_s < asked_at + 1.0,
        "the switch {start_s} s leads the request ({asked_at} s) by the station's lead"
    );
    let f = api.ok("GET", "/api/formation", None);
    assert_eq!(f["offsets_m"]["uav4"], json!([4.5, 4.5, 0.0]), "{f}");
    // The blend's end, then the law's own convergence to it (as from the engagement).
    let settled = start_s + transition_s + 12.0;
    api.wait_state("the transition's end", Duration::from_secs(120), |s| {
        t_law(s) > settled
    });
    let t_changed = sim_s();

    // Hold, then resume.
    let held = api.ok("POST", "/api/fleet/hold", None);
    for v in held["vehicles"].as_array().unwrap() {
        assert_eq!(v["ok"], true, "{held}");
    }
    api.wait_state("all four held", Duration::from_secs(10), |s| {
        all_phase(s, "holding")
    });
    let t_held = sim_s();
    std::thread::sleep(Duration::from_secs(3));
    let t_held_end = sim_s();
    api.ok("POST", "/api/fleet/resume", None);
    api.wait_state(
        "all four back in the law",
        Duration::from_secs(40),
        all_flying_with_positions,
    );
    let t_resumed = sim_s();
    std::thread::sleep(Duration::from_secs(8));

    // The station killed and started again (on another port: the API is the new station's).
    let t_kill = sim_s();
    station.signal("-KILL");
    let _ = station.wait(Duration::from_secs(10));
    std::thread::sleep(Duration::from_secs(2));
    let port2 = free_tcp_port();
    station = fleet.start_station(port2);
    api.at(port2);
    api.wait_state(
        "all four shown by the new station",
        Duration::from_secs(30),
        all_flying_with_positions,
    );
    let t_back = sim_s();
    // It learns the fleet's plan back from the agents: the formation set through the old
    // station, not the configuration's.
    let asked = Instant::now();
    loop {
        let f = api.ok("GET", "/api/formation", None);
        if f["offsets_m"]["uav4"] == json!([4.5, 4.5, 0.0]) {
            eprintln!(
                "the new station shows the fleet's formation {:.2} s after showing all four",
                asked.elapsed().as_secs_f64()
            );
            break;
        }
        assert!(
            asked.elapsed() < Duration::from_secs(10),
            "the new station never learnt the fleet's formation: {f}\n{}",
            station.output()
        );
        std::thread::sleep(Duration::from_millis(100));
    }
    // Knowing the fleet's offsets, it takes a resume (before the plan came back it refused
    // one: it would have flown the configuration's offsets).
    let r = api.ok("POST", "/api/fleet/resume", None);
    for v in r["vehicles"].as_array().unwrap() {
        assert_eq!(v["ok"], true, "{r}");
    }
    // An absurd offset: the central service's own check and error.
    let mut bad: BTreeMap<String, [f64; 3]> = (0..N)
        .map(|j| (NAMES[j].to_string(), [NEW_M[j][0], NEW_M[j][1], 0.0]))
        .collect();
    bad.insert("uav1".into(), [1e6, 0.0, 0.0]);
    let (status, body) = api
        .call("PUT", "/api/formation", Some(json!({ "offsets_m": bad })))
        .unwrap();
    let cfg = Config::load(&fleet.config).unwrap();
    let names: Vec<String> = NAMES.iter().map(|n| n.to_string()).collect();
    let (spec, _) = FormationRequest {
        offsets_m: Some(bad),
        ..Default::default()
    }
    .to_spec(&names)
    .unwrap();
    let view = PlanView {
        plan: cfg.flight_plan().unwrap(),
        t_law_s: 100.0,
        engaged: true,
        anyone_flying: true,
        gains: cfg.gains,
        graph: cfg.graph.clone(),
        tuning_version: 0,
        cfg: Arc::new(cfg),
    };
    let central = plan_formation(&view, &spec, 100.5).unwrap_err();
    assert_eq!(status, 422, "{body}");
    assert_eq!(body["error"]["field"], central.field, "{body}");
    assert_eq!(body["error"]["reason"], central.reason, "{body}");
    eprintln!("absurd offset refused: {body}");

    // Landed by the new station.
    let (ends, steps) = api.land_fleet(&mut fleet, &mut station);

    // The truth: the new formation after the transition, held in the air while held, back
    // after the resume, unchanged while the station was gone.
    let trace: Vec<String> = (0..(t_back as usize / 2))
        .map(|k| {
            let t = 2.0 * k as f64;
            let (w, _) = worst_error_to_m(&steps, &all, t, t + 2.0, &NEW_M);
            format!("{t:.0} s {:.0} mm", w * 1e3)
        })
        .collect();
    eprintln!(
        "truth error to the new offsets by 2 s: {}",
        trace.join(", ")
    );
    let (w_changed, n_changed) = worst_error_to_m(&steps, &all, t_changed - 1.0, t_held, &NEW_M);
    let (w_resumed, n_resumed) = worst_error_to_m(&steps, &all, t_resumed + 3.0, t_kill, &NEW_M);
    let (w_gone, n_gone) = worst_error_to_m(&steps, &all, t_kill, t_back + 1.0, &NEW_M);
    eprintln!(
        "truth error to the new offsets: {:.1} mm after the change ({n_changed} samples), \
         {:.1} mm after the resume ({n_resumed}), {:.1} mm while the station was gone and back \
         ({n_gone})",
        w_changed * 1e3,
        w_resumed * 1e3,
        w_gone * 1e3
    );
    assert!(n_changed >= 5 && n_resumed >= 5 && n_gone >= 5);
    assert!(w_changed < 0.05, "{w_changed} m after the change");
    assert!(w_resumed < 0.05, "{w_resumed} m after the resume");
    assert!(w_gone < 0.05, "{w_gone} m while the station was gone");
    let window = |a: f64, b: f64| steps.iter().filter(move |s| s.0 >= a && s.0 <= b);
    for s in window(t_held + 1.0, t_held_end) {
        for j in all {
            let (p, _, armed) = s.1[j].unwrap();
            assert!(
                !in_offboard(s, j),
                "vehicle {j} in OFFBOARD while held at {}",
                s.0
            );
            assert!(armed && p[2] < -1.0, "vehicle {j} held at {:?}", s.1[j]);
        }
    }
    for s in window(t_kill, t_back) {
        assert!(
            all.iter().all(|&j| in_offboard(s, j)),
            "at {}: {:?}",
            s.0,
            s.1
        );
    }

    // Every agent landed, and applied the same plans at the same law times.
    let mut applied: Vec<Vec<(u64, f64)>> = Vec::new();
    for (j, end) in ends.into_iter().enumerate() {
        let (status, summary) = end.unwrap();
        eprintln!("{}", figures(NAMES[j], &summary));
        assert!(status.success(), "{}: {status}\n{}", NAMES[j], fleet.log(j));
        assert_eq!(summary["phase"], "landed", "{summary}");
        let plans = summary["plans_applied"].as_array().unwrap();
        for p in plans {
            assert_eq!(p["late"], false, "{}: {summary}", NAMES[j]);
        }
        applied.push(
            plans
                .iter()
                .map(|p| {
                    (
                        p["seq"].as_u64().unwrap(),
                        p["switch_at_s"].as_f64().unwrap(),
                    )
                })
                .collect(),
        );
        let dropped = &summary["plans_dropped"];
        assert!(
            dropped["old"].as_u64().unwrap() > 0,
            "no republication heard: {summary}"
        );
        for k in [
            "undecodable",
            "other_fleet",
            "wrong_len",
            "refused",
            "ignored",
        ] {
            assert_eq!(dropped[k], 0, "{k}: {summary}");
        }
    }
    eprintln!("plans applied (seq, switch law time): {:?}", applied[0]);
    assert_eq!(
        applied[0].len(),
        5,
        "formation, hold, fly, the new station's fly, land: {applied:?}"
    );
    assert_eq!(applied[0][0].1, start_s, "the formation's switch");
    assert!(
        applied[0][3].0 > applied[0][2].0 && applied[0][4].0 > applied[0][3].0,
        "the new station's plans are newer"
    );
    for a in &applied[1..] {
        assert_eq!(
            a, &applied[0],
            "every agent the same plans at the same times"
        );
    }
}
