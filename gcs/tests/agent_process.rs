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
//! 14540-14543). The two tests fly one after the other (a lock): each is five processes
//! flying in real time on a shared 2-core machine.

use std::io::{BufRead, BufReader, Read};
use std::net::{TcpListener, UdpSocket};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::Mutex;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

const N: usize = 4;
const NAMES: [&str; N] = ["uav1", "uav2", "uav3", "uav4"];
/// The formation asked for: the same square at 3.5 m.
const OFFSET_M: [[f64; 2]; N] = [[0.0, 0.0], [0.0, 3.5], [3.5, 0.0], [3.5, 3.5]];
/// The square's sides: uav1-uav2, uav2-uav4, uav4-uav3, uav3-uav1.
const EDGES: [(usize, usize); 4] = [(0, 1), (1, 3), (3, 2), (2, 0)];
/// PX4's OFFBOARD main mode (HEARTBEAT custom_mode), as the truth log writes it.
const OFFBOARD: f64 = 6.0;

fn bin_dir() -> PathBuf {
    Path::new(env!("CARGO_BIN_EXE_gcs"))
        .parent()
        .expect("the binary has a directory")
        .to_path_buf()
}

fn sim_bin() -> PathBuf {
    let p = std::env::var_os("SIM_BIN")
        .map(PathBuf::from)
        .unwrap_or_else(|| bin_dir().join("vehicle-sim"));
    assert!(
        p.exists(),
        "{} is missing: build it with `cargo build --release -p vehicle-sim` (or set SIM_BIN)",
        p.display()
    );
    p
}

/// `count` consecutive UDP ports of 127.0.0.1 that nobody holds now, outside 14540-14543.
fn free_udp_range(count: u16) -> u16 {
    for _ in 0..200 {
        let base = UdpSocket::bind("127.0.0.1:0")
            .unwrap()
            .local_addr()
            .unwrap()
            .port();
        if base > 65535 - count || (base <= 14543 && base + count > 14540) {
            continue;
        }
        let held: Vec<_> = (0..count)
            .map_while(|i| UdpSocket::bind(("127.0.0.1", base + i)).ok())
            .collect();
        if held.len() == count as usize {
            return base;
        }
    }
    panic!("no {count} consecutive free UDP ports");
}

fn free_tcp_port() -> u16 {
    TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

fn config_text(udp_base: u16) -> String {
    let mut t = String::from(
        "[service]\nrate_hz = 50\ntelemetry_rate_hz = 50\nstale_after_s = 0.5\n\
         setpoint_warmup_s = 1.5\nready_timeout_s = 60\nstatus_every_s = 5\napi = \"off\"\n\n\
         [reference]\nkind = \"hold\"\n\n\
         [safety]\nmin_separation_m = 0.0\n\n\
         [gains]\nlambda = 5.0\nl_p = 8.0\nl_v = 3.0\nk_d = 5.0\nk_beta = 20.0\nk_q = 20.0\n\
         k_omega = 30.0\nk_theta1 = 2.0\nk_theta2 = 2.0\ng_mps2 = 9.81\n\n",
    );
    for j in 0..N {
        t += &format!(
            "[[vehicle]]\nname = \"{}\"\naddress = \"udpin:127.0.0.1:{}\"\nsystem_id = {}\n\
             mass_kg = 1.5\nthrust_max_n = 30.0\ninertia_kgm2 = [0.029, 0.029, 0.055]\n\
             offset_m = [{}, {}, 0.0]\n\n",
            NAMES[j],
            udp_base + j as u16,
            j + 1,
            OFFSET_M[j][0],
            OFFSET_M[j][1]
        );
    }
    for (a, b) in EDGES {
        t += &format!(
            "[[edge]]\na = \"{}\"\nb = \"{}\"\nk = 1.0\n\n",
            NAMES[a], NAMES[b]
        );
    }
    t
}

/// A child process whose output is collected by a thread (so that it never blocks on a full
/// pipe), killed if the test ends first.
struct Proc {
    name: String,
    child: Child,
    out: std::sync::Arc<Mutex<String>>,
    readers: Vec<std::thread::JoinHandle<()>>,
}

impl Proc {
    fn start(name: &str, cmd: &mut Command) -> Proc {
        let mut child = cmd
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap_or_else(|e| panic!("{name}: {e}"));
        let out = std::sync::Arc::new(Mutex::new(String::new()));
        let mut readers = Vec::new();
        let streams: [Box<dyn Read + Send>; 2] = [
            Box::new(child.stdout.take().unwrap()),
            Box::new(child.stderr.take().unwrap()),
        ];
        for s in streams {
            let out = out.clone();
            readers.push(std::thread::spawn(move || {
                for line in BufReader::new(s).lines().map_while(Result::ok) {
                    let mut o = out.lock().unwrap();
                    o.push_str(&line);
                    o.push('\n');
                }
            }));
        }
        Proc {
            name: name.to_string(),
            child,
            out,
            readers,
        }
    }

    fn output(&self) -> String {
        self.out.lock().unwrap().clone()
    }

    fn wait(&mut self, timeout: Duration) -> ExitStatus {
        let until = Instant::now() + timeout;
        loop {
            if let Some(s) = self.child.try_wait().unwrap() {
                for r in self.readers.drain(..) {
                    let _ = r.join();
                }
                return s;
            }
            assert!(
                Instant::now() < until,
                "{} still running after {timeout:?}; its output:\n{}",
                self.name,
                self.output()
            );
            std::thread::sleep(Duration::from_millis(100));
        }
    }

    fn signal(&self, sig: &str) {
        let ok = Command::new("kill")
            .args([sig, &self.child.id().to_string()])
            .status()
            .unwrap()
            .success();
        assert!(ok, "kill {sig} {}", self.name);
    }

    /// The JSON of the agent's `agent summary:` line.
    fn summary(&self) -> serde_json::Value {
        let out = self.output();
        let line = out
            .lines()
            .find_map(|l| l.strip_prefix("agent summary: "))
            .unwrap_or_else(|| panic!("{}: no summary line in:\n{out}", self.name));
        serde_json::from_str(line).unwrap()
    }
}

/// One line of an agent's figures: CPU, the law's time per tick, and per neighbour the
/// apparent offset + latency (publication to pickup by this agent's tick).
fn figures(name: &str, s: &serde_json::Value) -> String {
    let f = |v: &serde_json::Value| v.as_f64().unwrap_or(f64::NAN);
    let mut line = format!(
        "{name}: CPU {:.2} s over {:.1} s ({:.1} % of a core), law p50 {:.3} ms p99 {:.3} ms, tick late p99 {:.3} ms;",
        f(&s["cpu_s"]),
        f(&s["wall_s"]),
        100.0 * f(&s["cpu_s"]) / f(&s["wall_s"]),
        f(&s["law_p50_ms"]),
        f(&s["law_p99_ms"]),
        f(&s["tick_late_p99_ms"])
    );
    for nb in s["neighbours"].as_array().unwrap() {
        line += &format!(
            " {} p50 {:.2} p99 {:.2} max {:.2} min {:.2} ms ({} msgs, {} missing spells)",
            nb["name"].as_str().unwrap(),
            f(&nb["apparent_offset_latency_p50_ms"]),
            f(&nb["apparent_offset_latency_p99_ms"]),
            f(&nb["apparent_offset_latency_max_ms"]),
            f(&nb["apparent_offset_latency_min_ms"]),
            nb["messages"],
            nb["missing_spells"]
        );
    }
    line
}

impl Drop for Proc {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// One logged physics step: sim time, and per system id (1..=4) position NED, main mode, armed.
type Step = (f64, Vec<Option<([f64; 3], f64, bool)>>);

fn read_truth(path: &Path) -> Vec<Step> {
    let text = std::fs::read_to_string(path).unwrap();
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().expect("a header").split(',').collect();
    let col = |name: &str| header.iter().position(|h| *h == name).unwrap();
    let (t, sys, x, y, z, mode, armed) = (
        col("t_s"),
        col("system_id"),
        col("x_m"),
        col("y_m"),
        col("z_m"),
        col("main_mode"),
        col("armed"),
    );
    let mut steps: Vec<Step> = Vec::new();
    for l in lines {
        let f: Vec<f64> = l
            .split(',')
            .map(|v| v.parse().unwrap_or(f64::NAN))
            .collect();
        if f.len() != header.len() {
            continue;
        }
        if steps.last().is_none_or(|s| s.0 != f[t]) {
            steps.push((f[t], vec![None; N]));
        }
        let j = f[sys] as usize - 1;
        steps.last_mut().unwrap().1[j] = Some(([f[x], f[y], f[z]], f[mode], f[armed] != 0.0));
    }
    steps
}

/// max over pairs of `among` of `|p_j − p_k − (δ_j − δ_k)|` in the horizontal plane and
/// altitude, m (the offsets have no down component).
fn formation_error_m(step: &Step, among: &[usize]) -> f64 {
    let mut worst: f64 = 0.0;
    for &j in among {
        for &k in among {
            let (pj, pk) = (step.1[j].unwrap().0, step.1[k].unwrap().0);
            let e = [
                pj[0] - pk[0] - (OFFSET_M[j][0] - OFFSET_M[k][0]),
                pj[1] - pk[1] - (OFFSET_M[j][1] - OFFSET_M[k][1]),
                pj[2] - pk[2],
            ];
            worst = worst.max((e[0] * e[0] + e[1] * e[1] + e[2] * e[2]).sqrt());
        }
    }
    worst
}

fn in_offboard(step: &Step, j: usize) -> bool {
    step.1[j].is_some_and(|(_, mode, armed)| armed && mode == OFFBOARD)
}

struct Fleet {
    sim: Proc,
    agents: Vec<Option<Proc>>,
    /// Each agent's command line (after the binary), to restart one.
    agent_args: Vec<Vec<String>>,
    truth: PathBuf,
    _dir: TempDir,
}

struct TempDir(PathBuf);

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

fn start_agent(name: &str, args: &[String]) -> Proc {
    Proc::start(
        name,
        Command::new(env!("CARGO_BIN_EXE_gcs"))
            .args(args)
            .env("RUST_LOG", "info"),
    )
}

/// Starts the four agents (landing together at law time `duration_s`) and the simulator.
fn start_fleet(tag: &str, duration_s: f64) -> Fleet {
    let dir = std::env::temp_dir().join(format!("gcs-agent-process-{tag}-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let udp_base = free_udp_range(N as u16);
    let config = dir.join("fleet.toml");
    std::fs::write(&config, config_text(udp_base)).unwrap();
    let zenoh: Vec<u16> = (0..N).map(|_| free_tcp_port()).collect();
    let epoch_s = SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .unwrap()
        .as_secs_f64();
    let mut agents = Vec::new();
    let mut agent_args = Vec::new();
    for j in 0..N {
        let mut args: Vec<String> = vec!["agent".into(), "--config".into()];
        args.push(config.to_str().unwrap().into());
        for a in [
            "--vehicle",
            NAMES[j],
            "--fleet",
            "proc",
            "--epoch-unix-s",
            &format!("{epoch_s:.6}"),
            "--land-at-law-s",
            &duration_s.to_string(),
            "--land-timeout-s",
            "40",
            "--listen",
            &format!("tcp/127.0.0.1:{}", zenoh[j]),
        ] {
            args.push(a.to_string());
        }
        // A full mesh: each agent connects to every one started before it, and listens for
        // those after it (a restarted agent connects to the same ones again).
        for port in &zenoh[..j] {
            args.push("--connect".into());
            args.push(format!("tcp/127.0.0.1:{port}"));
        }
        agents.push(Some(start_agent(NAMES[j], &args)));
        agent_args.push(args);
    }
    let truth = dir.join("truth.csv");
    let sim = Proc::start(
        "vehicle-sim",
        Command::new(sim_bin())
            .args([
                "--vehicles",
                "4",
                "--scenario",
                "hover",
                "--local-origin",
                "common",
            ])
            .args([
                "--ready-delay-s",
                "0.5",
                "--status-period-s",
                "0",
                "--no-gcs-link",
            ])
            .args(["--onboard-local-base", "0"])
            .args(["--onboard-remote-base", &udp_base.to_string()])
            .arg("--truth-log")
            .arg(&truth)
            .args(["--truth-log-every", "25"]),
    );
    Fleet {
        sim,
        agents,
        agent_args,
        truth,
        _dir: TempDir(dir),
    }
}

impl Fleet {
    /// Waits for every remaining agent to exit, then stops the simulator; the truth log.
    fn finish(
        &mut self,
        timeout: Duration,
    ) -> (Vec<Option<(ExitStatus, serde_json::Value)>>, Vec<Step>) {
        let mut ends = Vec::new();
        for a in &mut self.agents {
            ends.push(a.as_mut().map(|a| {
                let status = a.wait(timeout);
                (status, a.summary())
            }));
        }
        self.sim.signal("-TERM");
        let s = self.sim.wait(Duration::from_secs(10));
        assert!(s.success(), "vehicle-sim: {s}\n{}", self.sim.output());
        (ends, read_truth(&self.truth))
    }

    fn log(&self, j: usize) -> String {
        self.agents[j].as_ref().map_or(String::new(), Proc::output)
    }
}

/// The first step from which every vehicle of `among` is armed in OFFBOARD, and the first
/// after it at which one is not (the landing).
fn flying_window(steps: &[Step], among: &[usize]) -> (f64, f64) {
    let start = steps
        .iter()
        .position(|s| among.iter().all(|&j| in_offboard(s, j)))
        .expect("the vehicles never were all in OFFBOARD");
    let end = steps[start..]
        .iter()
        .position(|s| !among.iter().all(|&j| in_offboard(s, j)))
        .map_or(steps.len() - 1, |k| start + k);
    (steps[start].0, steps[end].0)
}

fn worst_error_m(steps: &[Step], among: &[usize], t0: f64, t1: f64) -> (f64, usize) {
    let w: Vec<&Step> = steps.iter().filter(|s| s.0 >= t0 && s.0 <= t1).collect();
    let worst = w
        .iter()
        .map(|s| formation_error_m(s, among))
        .fold(0.0, f64::max);
    (worst, w.len())
}

#[test]
fn four_agent_processes_fly_the_formation_and_land() {
    let mut fleet = start_fleet("all", 35.0);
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
        }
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

/// `gcs agent` refuses, before opening anything, a vehicle the configuration does not have
/// (naming the ones it has) and an endpoint that is not `tcp/IP:PORT`.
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
}
