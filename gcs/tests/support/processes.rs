//! Shared code of the process tests of the decentralised mode (tests/decentralised_processes):
//! `vehicle-sim --vehicles 4 --scenario hover` and four `gcs agent` processes (the target
//! directory's binaries) over loopback, a child process whose output is collected, the
//! simulator's truth log, and the formation error by the truth.
//!
//! The formation is vehicle-sim's 3 m spawn grid asked to spread to 3.5 m ([`OFFSET_M`]), on
//! a square graph, `v_d = 0`. Ports are picked here (free UDP and TCP ports of 127.0.0.1,
//! never 8080 or 14540-14543).

#![allow(dead_code)]

use std::io::{BufRead, BufReader, Read};
use std::net::{TcpListener, UdpSocket};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::Mutex;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

pub const N: usize = 4;
pub const NAMES: [&str; N] = ["uav1", "uav2", "uav3", "uav4"];
/// The formation asked for: the same square at 3.5 m.
pub const OFFSET_M: [[f64; 2]; N] = [[0.0, 0.0], [0.0, 3.5], [3.5, 0.0], [3.5, 3.5]];
/// The square's sides: uav1-uav2, uav2-uav4, uav4-uav3, uav3-uav1.
pub const EDGES: [(usize, usize); 4] = [(0, 1), (1, 3), (3, 2), (2, 0)];
/// PX4's OFFBOARD main mode (HEARTBEAT custom_mode), as the truth log writes it.
pub const OFFBOARD: f64 = 6.0;

pub fn bin_dir() -> PathBuf {
    Path::new(env!("CARGO_BIN_EXE_gcs"))
        .parent()
        .expect("the binary has a directory")
        .to_path_buf()
}

pub fn sim_bin() -> PathBuf {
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

/// Where the flights' ports come from: below Linux's ephemeral range (32768-60999), which
/// `bind(0)` and every outgoing connection draw from, so that no agent's connection to another
/// takes a port picked for a listener that has not bound it yet; above 14543.
const PORTS: std::ops::Range<u16> = 20_000..32_000;

/// The next port to try, and the ports handed out so far by this test process: the flights of
/// one test binary run side by side and each picks its ports before its processes bind them, so
/// a port free when one flight looked could be another's by the time it binds (two flights on
/// one port hear each other's vehicles and states).
static NEXT_PORT: std::sync::Mutex<Option<u16>> = std::sync::Mutex::new(None);

/// `count` consecutive ports of 127.0.0.1, free for UDP and TCP now and given to no other
/// flight of this test process.
fn take_ports(count: u16) -> u16 {
    let mut next = NEXT_PORT.lock().unwrap_or_else(|p| p.into_inner());
    // From a place of its own per process, so that two test processes seldom try the same.
    let mut base = next.unwrap_or(PORTS.start + (std::process::id() % 4000) as u16 * 3);
    for _ in 0..2000 {
        if base + count > PORTS.end {
            base = PORTS.start;
        }
        let free = (0..count).all(|i| {
            UdpSocket::bind(("127.0.0.1", base + i)).is_ok()
                && TcpListener::bind(("127.0.0.1", base + i)).is_ok()
        });
        if free {
            *next = Some(base + count);
            return base;
        }
        base += 1;
    }
    panic!("no {count} consecutive free ports in {PORTS:?}");
}

/// `count` consecutive UDP ports of 127.0.0.1 nobody holds now (see [`PORTS`]).
pub fn free_udp_range(count: u16) -> u16 {
    take_ports(count)
}

/// A TCP port of 127.0.0.1 nobody holds now (see [`PORTS`]).
pub fn free_tcp_port() -> u16 {
    take_ports(1)
}

pub fn config_text(udp_base: u16) -> String {
    config_text_with(udp_base, "")
}

/// The configuration with `extra` appended (a `[decentralised]` section).
pub fn config_text_with(udp_base: u16, extra: &str) -> String {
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
    t + extra
}

/// A child process whose output is collected by a thread (so that it never blocks on a full
/// pipe), killed if the test ends first.
pub struct Proc {
    pub name: String,
    pub child: Child,
    out: std::sync::Arc<Mutex<String>>,
    readers: Vec<std::thread::JoinHandle<()>>,
}

impl Proc {
    pub fn start(name: &str, cmd: &mut Command) -> Proc {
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

    pub fn output(&self) -> String {
        self.out.lock().unwrap().clone()
    }

    pub fn wait(&mut self, timeout: Duration) -> ExitStatus {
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

    pub fn signal(&self, sig: &str) {
        let ok = Command::new("kill")
            .args([sig, &self.child.id().to_string()])
            .status()
            .unwrap()
            .success();
        assert!(ok, "kill {sig} {}", self.name);
    }

    /// The JSON of the agent's `agent summary:` line.
    pub fn summary(&self) -> serde_json::Value {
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
pub fn figures(name: &str, s: &serde_json::Value) -> String {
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
pub type Step = (f64, Vec<Option<([f64; 3], f64, bool)>>);

pub fn read_truth(path: &Path) -> Vec<Step> {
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
pub fn formation_error_m(step: &Step, among: &[usize]) -> f64 {
    formation_error_to_m(step, among, &OFFSET_M)
}

/// The same against the offsets `offsets` (horizontal, m).
pub fn formation_error_to_m(step: &Step, among: &[usize], offsets: &[[f64; 2]; N]) -> f64 {
    let mut worst: f64 = 0.0;
    for &j in among {
        for &k in among {
            let (pj, pk) = (step.1[j].unwrap().0, step.1[k].unwrap().0);
            let e = [
                pj[0] - pk[0] - (offsets[j][0] - offsets[k][0]),
                pj[1] - pk[1] - (offsets[j][1] - offsets[k][1]),
                pj[2] - pk[2],
            ];
            worst = worst.max((e[0] * e[0] + e[1] * e[1] + e[2] * e[2]).sqrt());
        }
    }
    worst
}

pub fn in_offboard(step: &Step, j: usize) -> bool {
    step.1[j].is_some_and(|(_, mode, armed)| armed && mode == OFFBOARD)
}

pub struct Fleet {
    pub sim: Proc,
    pub agents: Vec<Option<Proc>>,
    /// Each agent's command line (after the binary), to restart one.
    pub agent_args: Vec<Vec<String>>,
    pub truth: PathBuf,
    /// The configuration file every process reads.
    pub config: PathBuf,
    _dir: TempDir,
}

pub struct TempDir(pub PathBuf);

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

pub fn start_agent(name: &str, args: &[String]) -> Proc {
    Proc::start(
        name,
        Command::new(env!("CARGO_BIN_EXE_gcs"))
            .args(args)
            .env("RUST_LOG", "info"),
    )
}

/// Starts the four agents (landing together at law time `duration_s`) and the simulator.
pub fn start_fleet(tag: &str, duration_s: f64) -> Fleet {
    start_fleet_with(tag, duration_s, false)
}

/// The same; with `station`, the configuration has a `[decentralised]` section (fleet
/// `proc`, the epoch, a station connecting to every agent's endpoint, each agent's session)
/// from which the agents take their fleet id, epoch and Zenoh endpoints (no `--fleet`,
/// `--epoch-unix-s`, `--listen`, `--connect`), and `gcs run --config`
/// on it is the fleet's station ([`Fleet::start_station`]).
pub fn start_fleet_with(tag: &str, duration_s: f64, station: bool) -> Fleet {
    start_fleet_args(tag, duration_s, station, &[])
}

/// How the fleet's Zenoh sessions meet.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Sessions {
    /// A full mesh of peers from the agents' command lines; no `[decentralised]` section.
    Flags,
    /// A full mesh of peers from `[decentralised]`; the station connects to every agent.
    Config,
    /// From `[decentralised]`: every agent a client of the router listening on this port, the
    /// station a peer connecting to it.
    Router(u16),
}

/// The same, with `extra[j]` appended to agent `j`'s command line (missing: none).
pub fn start_fleet_args(tag: &str, duration_s: f64, station: bool, extra: &[Vec<String>]) -> Fleet {
    let sessions = if station {
        Sessions::Config
    } else {
        Sessions::Flags
    };
    start_fleet_sessions(tag, duration_s, sessions, extra)
}

/// The fleet with its sessions as `sessions` says.
pub fn start_fleet_sessions(
    tag: &str,
    duration_s: f64,
    sessions: Sessions,
    extra: &[Vec<String>],
) -> Fleet {
    let station = sessions != Sessions::Flags;
    let dir = std::env::temp_dir().join(format!("gcs-agent-process-{tag}-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let udp_base = free_udp_range(N as u16);
    let config = dir.join("fleet.toml");
    let zenoh: Vec<u16> = (0..N).map(|_| free_tcp_port()).collect();
    let epoch_s = SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .unwrap()
        .as_secs_f64();
    let section = if let Sessions::Router(router) = sessions {
        let at = format!("\"tcp/127.0.0.1:{router}\"");
        let mut agents = String::new();
        for name in NAMES {
            agents +=
                &format!("[decentralised.agents.{name}]\nmode = \"client\"\nconnect = [{at}]\n");
        }
        format!(
            "[decentralised]\nfleet = \"proc\"\nepoch_unix_s = {epoch_s:.6}\nconnect = [{at}]\n{agents}"
        )
    } else if station {
        let connect: Vec<String> = zenoh
            .iter()
            .map(|p| format!("\"tcp/127.0.0.1:{p}\""))
            .collect();
        // Each agent's session from the configuration too: it listens on its port and
        // connects to every agent's before it (a full mesh).
        let mut agents = String::new();
        for j in 0..N {
            agents += &format!(
                "[decentralised.agents.{}]\nlisten = [\"tcp/127.0.0.1:{}\"]\nconnect = [{}]\n",
                NAMES[j],
                zenoh[j],
                connect[..j].join(", ")
            );
        }
        format!(
            "[decentralised]\nfleet = \"proc\"\nepoch_unix_s = {epoch_s:.6}\nconnect = [{}]\n{agents}",
            connect.join(", ")
        )
    } else {
        String::new()
    };
    std::fs::write(&config, config_text_with(udp_base, &section)).unwrap();
    let mut agents = Vec::new();
    let mut agent_args = Vec::new();
    for j in 0..N {
        let mut args: Vec<String> = vec!["agent".into(), "--config".into()];
        args.push(config.to_str().unwrap().into());
        args.extend(["--vehicle".to_string(), NAMES[j].to_string()]);
        if !station {
            args.extend([
                "--fleet".to_string(),
                "proc".to_string(),
                "--epoch-unix-s".to_string(),
                format!("{epoch_s:.6}"),
            ]);
        }
        for a in [
            "--land-at-law-s",
            &duration_s.to_string(),
            "--land-timeout-s",
            "40",
        ] {
            args.push(a.to_string());
        }
        // A full mesh: each agent connects to every one started before it, and listens for
        // those after it (a restarted agent connects to the same ones again); with the
        // station, the configuration says so instead.
        if !station {
            args.extend(["--listen".into(), format!("tcp/127.0.0.1:{}", zenoh[j])]);
            for port in &zenoh[..j] {
                args.push("--connect".into());
                args.push(format!("tcp/127.0.0.1:{port}"));
            }
        }
        args.extend(extra.get(j).cloned().unwrap_or_default());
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
        config,
        _dir: TempDir(dir),
    }
}

impl Fleet {
    /// Waits for every remaining agent to exit, then stops the simulator; the truth log.
    pub fn finish(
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

    pub fn log(&self, j: usize) -> String {
        self.agents[j].as_ref().map_or(String::new(), Proc::output)
    }

    /// `gcs run --config` on the fleet's configuration (its station, with `[decentralised]`),
    /// the API on `api` (127.0.0.1).
    pub fn start_station(&self, api: u16) -> Proc {
        Proc::start(
            "station",
            Command::new(env!("CARGO_BIN_EXE_gcs"))
                .arg("run")
                .arg("--config")
                .arg(&self.config)
                .args(["--api", &format!("127.0.0.1:{api}")])
                .env("RUST_LOG", "info"),
        )
    }
}

/// The first step from which every vehicle of `among` is armed in OFFBOARD, and the first
/// after it at which one is not (the landing).
pub fn flying_window(steps: &[Step], among: &[usize]) -> (f64, f64) {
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

pub fn worst_error_m(steps: &[Step], among: &[usize], t0: f64, t1: f64) -> (f64, usize) {
    worst_error_to_m(steps, among, t0, t1, &OFFSET_M)
}

/// The same against the offsets `offsets`.
pub fn worst_error_to_m(
    steps: &[Step],
    among: &[usize],
    t0: f64,
    t1: f64,
    offsets: &[[f64; 2]; N],
) -> (f64, usize) {
    let w: Vec<&Step> = steps.iter().filter(|s| s.0 >= t0 && s.0 <= t1).collect();
    let worst = w
        .iter()
        .map(|s| formation_error_to_m(s, among, offsets))
        .fold(0.0, f64::max);
    (worst, w.len())
}
