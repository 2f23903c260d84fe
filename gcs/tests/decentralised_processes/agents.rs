//! The decentralised mode as processes: `vehicle-sim --vehicles 4 --scenario hover` and four
//! `gcs agent` processes (the target directory's binaries), one per vehicle, each with its own
//! MAVLink link and a Zenoh peer session over loopback (explicit endpoints, a full mesh, no
//! multicast), law time from one epoch. The formation is vehicle-sim's 3 m spawn grid asked
//! to spread to 3.5 m, on a square graph, `v_d = 0`.
//!
//! - All four fly: each engages, the truth formation error (the simulator's own positions) is
//!   under 5 cm once converged, and each process lands its vehicle and exits with status 0.
//! - One agent killed (SIGKILL) mid-flight and started again a second later: while it is gone
//!   the other three keep their formation (truth under 5 cm among them) and its two neighbours
//!   report it missing; the new agent takes its vehicle back from the failsafe's Hold into
//!   OFFBOARD, its neighbours hear it again, and all four are under 5 cm again 10 s later; every
//!   process lands and exits with status 0.
//!
//! Ports are picked by the test (free UDP and TCP ports of 127.0.0.1, never 8080 or
//! 14540-14543); the processes and the truth log: support/processes.rs, shared with
//! the station test ([`super::station`]).

use std::process::Command;
use std::time::Duration;

use crate::processes::*;

/// uav3's clock is 40 ms ahead (`--clock-skew-s`), as an unsynchronised companion computer's
/// may be: the fleet's clock offset estimation brings every agent's corrected clock to within a
/// millisecond of its neighbours' (docs/design.md §17.2), uav3's correction taking out most of it.
const SKEWED: usize = 2;
const SKEW_S: f64 = 0.04;

#[test]
fn four_agent_processes_fly_the_formation_and_land() {
    let mut extra = vec![Vec::new(); N];
    extra[SKEWED] = vec!["--clock-skew-s".into(), SKEW_S.to_string()];
    let mut fleet = start_fleet_args("all", 35.0, false, &extra);
    let (ends, steps) = fleet.finish(Duration::from_secs(100));
    let all = [0, 1, 2, 3];
    let (t_on, t_off) = flying_window(&steps, &all);
    let start_error = formation_error_m(steps.iter().find(|s| s.0 >= t_on).unwrap(), &all);
    // Converged: from 15 s after the last vehicle entered OFFBOARD to the first landing.
    let (worst, samples) = worst_error_m(&steps, &all, t_on + 15.0, t_off);
    eprintln!(
        "all in OFFBOARD {t_on:.1}-{t_off:.1} s (sim time); formation error {start_error:.3} m at the start, \
         {:.3} mm at worst once converged ({samples} samples)",
        worst * 1e3
    );
    assert!(samples >= 50, "{samples} samples: the flight was too short");
    assert!(
        start_error > 0.3,
        "the formation had nothing to do: {start_error} m"
    );
    assert!(worst < 0.05, "{worst} m");
    let mut corrections_ms = Vec::new();
    for (j, end) in ends.into_iter().enumerate() {
        let (status, summary) = end.unwrap();
        eprintln!("{}", figures(NAMES[j], &summary));
        assert!(status.success(), "{}: {status}\n{}", NAMES[j], fleet.log(j));
        assert_eq!(summary["flew"], true, "{summary}");
        assert_eq!(summary["phase"], "landed", "{summary}");
        assert!(
            summary["ticks_in_law"].as_u64().unwrap() > 1000,
            "{summary}"
        );
        for nb in summary["neighbours"].as_array().unwrap() {
            assert!(nb["messages"].as_u64().unwrap() > 1000, "{summary}");
            assert_eq!(nb["missing_when_last_in_law"], false, "{summary}");
            // On one machine the round trip is well under a millisecond and so is the error
            // it allows (half its asymmetry); what is left is the consensus still settling.
            let offset_ms = nb["clock_offset_ms"].as_f64().unwrap();
            assert!(offset_ms.abs() < 1.0, "{}: {summary}", NAMES[j]);
        }
        assert!(
            summary["clock_samples"].as_u64().unwrap() > 100,
            "{summary}"
        );
        assert_eq!(summary["clock_refused"]["delay"], 0, "{summary}");
        let correction_ms = summary["clock_correction_ms"].as_f64().unwrap();
        corrections_ms.push(correction_ms);
    }
    // The fleet meets at a weighted mean of its clocks: uav3 moved back by most of its 40 ms,
    // the others forward by the rest, and their corrected clocks agree.
    eprintln!("clock corrections {corrections_ms:?} ms");
    assert!(
        corrections_ms[SKEWED] < -0.5 * SKEW_S * 1e3,
        "{corrections_ms:?}"
    );
    for (j, c) in corrections_ms.iter().enumerate() {
        let corrected_ms = c + if j == SKEWED { SKEW_S * 1e3 } else { 0.0 };
        let reference_ms = corrections_ms[0];
        assert!(
            (corrected_ms - reference_ms).abs() < 1.5,
            "{}: {corrections_ms:?}",
            NAMES[j]
        );
    }
    // Landed on the ground and disarmed, by the truth.
    let last = steps.last().unwrap();
    for j in all {
        let (p, _, armed) = last.1[j].unwrap();
        assert!(
            !armed && p[2] > -0.2,
            "vehicle {j} at the end: {:?}",
            last.1[j]
        );
    }
}

#[test]
fn an_agent_killed_mid_flight_is_left_out_and_restarted_rejoins() {
    let mut fleet = start_fleet("kill", 50.0);
    // uav4 (neighbours uav2 and uav3) is killed once everyone has flown a while, and started
    // again a second later, while PX4's offboard-loss failsafe holds its vehicle.
    let killed = 3;
    std::thread::sleep(Duration::from_secs(22));
    let victim = fleet.agents[killed].take().unwrap();
    let log = victim.output();
    assert!(
        log.contains("engaged at law time"),
        "uav4 never engaged:\n{log}"
    );
    victim.signal("-KILL");
    drop(victim);
    std::thread::sleep(Duration::from_secs(1));
    fleet.agents[killed] = Some(start_agent(NAMES[killed], &fleet.agent_args[killed]));
    let (ends, steps) = fleet.finish(Duration::from_secs(100));
    let (rest, all) = ([0, 1, 2], [0, 1, 2, 3]);
    let (t_on, _) = flying_window(&steps, &all);
    // uav4 leaves OFFBOARD a moment after its agent died, and is back once the new one has it.
    let t_lost = steps
        .iter()
        .find(|s| s.0 > t_on && !in_offboard(s, killed))
        .expect("uav4 never left OFFBOARD")
        .0;
    let t_back = steps
        .iter()
        .find(|s| s.0 > t_lost && in_offboard(s, killed))
        .expect("uav4 never came back into OFFBOARD")
        .0;
    let (_, t_off) = flying_window(
        &steps
            .iter()
            .filter(|s| s.0 >= t_back)
            .cloned()
            .collect::<Vec<_>>(),
        &all,
    );
    let (worst_rest, n_rest) = worst_error_m(&steps, &rest, t_lost, t_back);
    let (worst_all, n_all) = worst_error_m(&steps, &all, t_back + 10.0, t_off);
    eprintln!(
        "uav4 out of OFFBOARD {t_lost:.1}-{t_back:.1} s: formation error among the others {:.3} mm \
         at worst meanwhile ({n_rest} samples); all four from 10 s after its return until {t_off:.1} s: \
         {:.3} mm at worst ({n_all} samples)",
        worst_rest * 1e3,
        worst_all * 1e3
    );
    assert!(n_rest >= 10 && n_all >= 50, "{n_rest}, {n_all} samples");
    assert!(worst_rest < 0.05, "{worst_rest} m");
    assert!(worst_all < 0.05, "{worst_all} m");
    for (j, end) in ends.into_iter().enumerate() {
        let (status, summary) = end.unwrap();
        eprintln!("{}", figures(NAMES[j], &summary));
        assert!(status.success(), "{}: {status}\n{}", NAMES[j], fleet.log(j));
        assert_eq!(summary["phase"], "landed", "{summary}");
        assert_eq!(summary["flew"], true, "{summary}");
        for nb in summary["neighbours"].as_array().unwrap() {
            assert_eq!(nb["missing_when_last_in_law"], false, "{summary}");
            if nb["name"] == NAMES[killed] {
                // Left out while gone, heard again after.
                let log = fleet.log(j);
                let gone = log
                    .rfind("neighbour uav4 missing")
                    .unwrap_or_else(|| panic!("{} did not report uav4 missing:\n{log}", NAMES[j]));
                assert!(
                    log[gone..].contains("neighbour uav4 heard"),
                    "{} did not hear uav4 again:\n{log}",
                    NAMES[j]
                );
                assert!(nb["missing_spells"].as_u64().unwrap() >= 1, "{summary}");
            }
        }
    }
}

/// uav2's and uav3's agents killed together: uav1 and uav4 (whose only neighbours they are)
/// hear nobody, and are held alone (PX4 Hold, out of OFFBOARD) instead of flying on by
/// themselves, as the central service holds a vehicle left without a neighbour; the two agents
/// started again 4 s later, all four come back into the law by themselves and re-form.
#[test]
fn agents_left_without_neighbours_hold_and_rejoin() {
    let mut fleet = start_fleet("lone", 55.0);
    let (killed, alone) = ([1, 2], [0, 3]);
    std::thread::sleep(Duration::from_secs(22));
    for &k in &killed {
        let victim = fleet.agents[k].take().unwrap();
        victim.signal("-KILL");
    }
    std::thread::sleep(Duration::from_secs(4));
    for &k in &killed {
        fleet.agents[k] = Some(start_agent(NAMES[k], &fleet.agent_args[k]));
    }
    let (ends, steps) = fleet.finish(Duration::from_secs(100));
    let all = [0, 1, 2, 3];
    let (t_on, _) = flying_window(&steps, &all);
    // Every vehicle leaves OFFBOARD: uav1 and uav4 held alone, uav2 and uav3 by PX4's
    // offboard-loss failsafe when their agents die.
    let mut t_last_out: f64 = 0.0;
    for j in all {
        let t_out = steps
            .iter()
            .find(|s| s.0 > t_on && !in_offboard(s, j))
            .unwrap_or_else(|| panic!("{} never left OFFBOARD", NAMES[j]))
            .0;
        t_last_out = t_last_out.max(t_out);
        if alone.contains(&j) {
            eprintln!("{} out of OFFBOARD at {t_out:.1} s (sim time)", NAMES[j]);
            let log = fleet.log(j);
            let held = log
                .find("held alone until one is")
                .unwrap_or_else(|| panic!("{} was not held alone:\n{log}", NAMES[j]));
            assert!(
                log[held..].contains("coming back into the law"),
                "{} did not come back:\n{log}",
                NAMES[j]
            );
        }
    }
    let last_back = steps
        .iter()
        .find(|s| s.0 > t_last_out && all.iter().all(|&j| in_offboard(s, j)))
        .expect("all four never back in OFFBOARD")
        .0;
    let (_, t_off) = flying_window(
        &steps
            .iter()
            .filter(|s| s.0 >= last_back)
            .cloned()
            .collect::<Vec<_>>(),
        &all,
    );
    let (worst, n) = worst_error_m(&steps, &all, last_back + 12.0, t_off);
    eprintln!(
        "all four back at {last_back:.1} s: {:.3} mm at worst from 12 s after until {t_off:.1} s ({n} samples)",
        worst * 1e3
    );
    assert!(n >= 20, "{n} samples");
    assert!(worst < 0.05, "{worst} m");
    for (j, end) in ends.into_iter().enumerate() {
        let (status, summary) = end.unwrap();
        eprintln!("{}", figures(NAMES[j], &summary));
        assert!(status.success(), "{}: {status}\n{}", NAMES[j], fleet.log(j));
        assert_eq!(summary["phase"], "landed", "{summary}");
        let lone = summary["lone_holds"].as_u64().unwrap();
        if alone.contains(&j) {
            assert!(lone >= 1, "{summary}");
        } else {
            assert_eq!(lone, 0, "{summary}");
        }
    }
}

/// `gcs agent` refuses, before opening anything, a vehicle the configuration does not have
/// (naming the ones it has), an endpoint that is not `tcp/IP:PORT`, and no epoch at all.
#[test]
fn an_unknown_vehicle_or_endpoint_is_refused_with_what_is_accepted() {
    let dir = std::env::temp_dir().join(format!("gcs-agent-args-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let _dir = TempDir(dir.clone());
    let config = dir.join("fleet.toml");
    std::fs::write(&config, config_text(free_udp_range(N as u16))).unwrap();
    let run = |vehicle: &str, listen: &str| {
        let out = Command::new(env!("CARGO_BIN_EXE_gcs"))
            .args(["agent", "--config"])
            .arg(&config)
            .args([
                "--vehicle",
                vehicle,
                "--epoch-unix-s",
                "1.8e9",
                "--listen",
                listen,
            ])
            .output()
            .unwrap();
        (
            out.status.code(),
            String::from_utf8_lossy(&out.stderr).into_owned(),
        )
    };
    let (code, err) = run("uav9", "tcp/127.0.0.1:7447");
    assert_eq!(code, Some(1), "{err}");
    assert!(
        err.contains(
            "\"uav9\" is not in the configuration; its vehicles are: uav1, uav2, uav3, uav4"
        ),
        "{err}"
    );
    let (code, err) = run("uav1", "udp/127.0.0.1:7447");
    assert_eq!(code, Some(1), "{err}");
    assert!(
        err.contains("--listen \"udp/127.0.0.1:7447\": expected tcp/IP:PORT"),
        "{err}"
    );
    // No epoch on the command line and no [decentralised] section to take it from.
    let out = Command::new(env!("CARGO_BIN_EXE_gcs"))
        .args(["agent", "--config"])
        .arg(&config)
        .args(["--vehicle", "uav1", "--listen", "tcp/127.0.0.1:7447"])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert!(
        err.contains("no epoch: give --epoch-unix-s S or decentralised.epoch_unix_s"),
        "{err}"
    );
}
