//! The simulator: one thread, one loop, every vehicle.
//!
//! The loop is paced to the wall clock: physics step `k` is computed when the wall clock reaches
//! `k·dt` (divided by the speed factor), and the time in between is spent in `epoll` waiting for
//! datagrams on the vehicles' non-blocking sockets. A loop that falls more than
//! [`MAX_LAG_S`] behind stops catching up and counts a slip. Each step runs, in order: scheduled
//! and injected faults, delayed datagrams, readiness, every vehicle's flight stack and physics,
//! then the telemetry that is due, the truth snapshot, the truth log and the status lines.
//!
//! [`Simulator::spawn`] binds every socket before it returns (so a port in use is an error
//! there, not later) and runs the loop on its own thread; [`SimHandle`] reads the truth, injects
//! faults and stops it (also on drop).

use std::io::{self, Write};
use std::net::SocketAddr;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc;
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use anyhow::{anyhow, bail, Context, Result};
use mio::{Events, Interest, Poll, Token};
use nalgebra::Vector3;

use crate::commander::FlightMode;
use crate::config::SimConfig;
use crate::faults::{Fault, ScheduledFault};
use crate::instance::{Env, Instance};
use crate::link::{DelayQueue, Direction, Link, LinkKind};
use crate::protocol::{self, ProtocolCounters};
use crate::report::{thread_cpu_s, RunReport};
use crate::streams::{interval_for_hz, stagger_phase, StreamTable, STREAM_COUNT};
use crate::telemetry;
use crate::truth::{TruthLog, VehicleTruth};

/// Largest backlog the loop catches up on before it gives the time up.
pub const MAX_LAG_S: f64 = 0.25;

/// The addresses of one vehicle's links, as bound.
#[derive(Debug, Clone, PartialEq)]
pub struct VehicleEndpoints {
    pub index: usize,
    pub system_id: u8,
    /// Where the vehicle takes commands and sends telemetry from (PX4: 14580+i).
    pub onboard_local: SocketAddr,
    /// Where it sends until a peer talks to it (PX4: 14540+i).
    pub onboard_remote: SocketAddr,
    /// The monitoring link's local address (PX4: 18570+i), if enabled.
    pub gcs_local: Option<SocketAddr>,
    /// The monitoring link's destination (PX4: 14550).
    pub gcs_remote: Option<SocketAddr>,
    /// The vehicle's local frame origin in the common frame.
    pub origin_ned_m: Vector3<f64>,
}

/// Requests from a [`SimHandle`] to the running loop.
#[derive(Debug, Clone)]
enum Control {
    Inject(Fault),
    SetParam {
        vehicle: Option<usize>,
        name: String,
        value: f64,
    },
}

struct Shared {
    stop: AtomicBool,
    sim_time_bits: AtomicU64,
    truth: Mutex<Vec<VehicleTruth>>,
    running: AtomicBool,
}

/// Entry points.
pub struct Simulator;

impl Simulator {
    /// Binds every vehicle's sockets and starts the loop on a thread of its own.
    pub fn spawn(config: SimConfig) -> Result<SimHandle> {
        let (control_tx, control_rx) = mpsc::channel();
        let world = World::new(config, control_rx)?;
        let shared = world.shared.clone();
        let endpoints = world.endpoints();
        let thread = std::thread::Builder::new()
            .name("vehicle-sim".into())
            .spawn(move || world.run(None))
            .context("cannot start the simulator thread")?;
        Ok(SimHandle {
            shared,
            control: control_tx,
            endpoints,
            thread: Some(thread),
        })
    }

    /// Runs in the calling thread until the configured duration ends or `stop` turns true
    /// (the binary's Ctrl-C flag). `on_start` sees the bound endpoints first.
    pub fn run_blocking(
        config: SimConfig,
        stop: &'static AtomicBool,
        on_start: impl FnOnce(&[VehicleEndpoints]),
    ) -> Result<RunReport> {
        let (_control_tx, control_rx) = mpsc::channel();
        let world = World::new(config, control_rx)?;
        on_start(&world.endpoints());
        world.run(Some(stop)).map_err(|e| anyhow!(e))
    }
}

/// A running simulator. Dropping it stops the loop and joins the thread.
pub struct SimHandle {
    shared: Arc<Shared>,
    control: mpsc::Sender<Control>,
    endpoints: Vec<VehicleEndpoints>,
    thread: Option<JoinHandle<Result<RunReport, String>>>,
}

impl SimHandle {
    /// The latest truth of every vehicle (updated every physics step).
    pub fn truth(&self) -> Vec<VehicleTruth> {
        self.shared
            .truth
            .lock()
            .map(|t| t.clone())
            .unwrap_or_default()
    }

    /// The latest truth of vehicle `index`.
    pub fn vehicle_truth(&self, index: usize) -> Option<VehicleTruth> {
        self.shared
            .truth
            .lock()
            .ok()
            .and_then(|t| t.get(index).copied())
    }

    /// Simulated time of the latest step, s.
    pub fn sim_time_s(&self) -> f64 {
        f64::from_bits(self.shared.sim_time_bits.load(Ordering::Acquire))
    }

    /// The bound addresses of every vehicle.
    pub fn endpoints(&self) -> &[VehicleEndpoints] {
        &self.endpoints
    }

    /// False once the loop has ended (duration reached, stopped, or failed).
    pub fn is_running(&self) -> bool {
        self.shared.running.load(Ordering::Acquire)
    }

    /// Applies a fault at the next physics step.
    pub fn inject(&self, fault: Fault) -> Result<()> {
        if let Some(k) = fault.vehicle() {
            if k >= self.endpoints.len() {
                bail!(
                    "no vehicle {k}: there are {} (indices from 0)",
                    self.endpoints.len()
                );
            }
        }
        self.control
            .send(Control::Inject(fault))
            .map_err(|_| anyhow!("the simulator has stopped"))
    }

    /// Sets a parameter on one vehicle (`Some(index)`) or on all, as PARAM_SET would.
    pub fn set_param(&self, vehicle: Option<usize>, name: &str, value: f64) -> Result<()> {
        let mut probe = crate::params::Params::new(|_| 0.0);
        probe.set(name, value).map_err(|e| anyhow!("{e}"))?;
        if let Some(k) = vehicle {
            if k >= self.endpoints.len() {
                bail!("no vehicle {k}: there are {}", self.endpoints.len());
            }
        }
        self.control
            .send(Control::SetParam {
                vehicle,
                name: name.to_string(),
                value,
            })
            .map_err(|_| anyhow!("the simulator has stopped"))
    }

    /// Blocks until simulated time reaches `t_s` (true) or `timeout` passes / the loop ends.
    pub fn wait_for_sim_time(&self, t_s: f64, timeout: Duration) -> bool {
        let deadline = Instant::now() + timeout;
        while self.sim_time_s() < t_s {
            if !self.is_running() || Instant::now() >= deadline {
                return self.sim_time_s() >= t_s;
            }
            std::thread::sleep(Duration::from_millis(2));
        }
        true
    }

    /// Waits for the loop to end by itself (configured duration) and returns its report.
    pub fn join(mut self) -> Result<RunReport> {
        self.join_inner()
    }

    /// Stops the loop and returns its report.
    pub fn stop(mut self) -> Result<RunReport> {
        self.shared.stop.store(true, Ordering::Release);
        self.join_inner()
    }

    fn join_inner(&mut self) -> Result<RunReport> {
        let Some(thread) = self.thread.take() else {
            bail!("the simulator was already joined");
        };
        match thread.join() {
            Ok(Ok(report)) => Ok(report),
            Ok(Err(e)) => Err(anyhow!(e)),
            Err(_) => Err(anyhow!("the simulator thread panicked")),
        }
    }
}

impl Drop for SimHandle {
    fn drop(&mut self) {
        self.shared.stop.store(true, Ordering::Release);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// Lets the process hold two sockets per vehicle.
fn ensure_fd_limit(sockets: usize) -> Result<()> {
    let need = (sockets + 64) as libc::rlim_t;
    let mut lim = libc::rlimit {
        rlim_cur: 0,
        rlim_max: 0,
    };
    // SAFETY: getrlimit/setrlimit read and write the struct they are given.
    unsafe {
        if libc::getrlimit(libc::RLIMIT_NOFILE, &mut lim) != 0 {
            return Ok(());
        }
        if lim.rlim_cur >= need {
            return Ok(());
        }
        if lim.rlim_max < need {
            bail!(
                "{sockets} sockets need {need} file descriptors but the hard limit is {} (ulimit -Hn)",
                lim.rlim_max
            );
        }
        lim.rlim_cur = need;
        if libc::setrlimit(libc::RLIMIT_NOFILE, &lim) != 0 {
            bail!("cannot raise the file descriptor limit to {need}");
        }
    }
    Ok(())
}

struct World {
    cfg: SimConfig,
    vehicles: Vec<Instance>,
    poll: Poll,
    env: Env,
    rx_buf: Vec<u8>,
    tick: u64,
    faults: Vec<ScheduledFault>,
    next_fault: usize,
    truth_log: Option<TruthLog>,
    truth_scratch: Vec<VehicleTruth>,
    ready_done: bool,
    next_status_s: f64,
    counters: ProtocolCounters,
    control: mpsc::Receiver<Control>,
    shared: Arc<Shared>,
    wind_calm: bool,
    busy_s: f64,
    busy_window_start: Instant,
}

fn token(vehicle: usize, link: usize) -> Token {
    Token(vehicle * 2 + link)
}

impl World {
    fn new(cfg: SimConfig, control: mpsc::Receiver<Control>) -> Result<Self> {
        cfg.validate()
            .map_err(|e| anyhow!("invalid configuration: {e}"))?;
        let n = cfg.vehicles.len();
        let links_per_vehicle = if cfg.ports.gcs_link { 2 } else { 1 };
        ensure_fd_limit(n * links_per_vehicle)?;
        let poll = Poll::new().context("cannot create the poller")?;
        let ports = &cfg.ports;
        let tel = cfg.telemetry;
        let onboard_defaults: [f64; STREAM_COUNT] = [
            1.0,
            interval_for_hz(tel.onboard_state_hz),
            interval_for_hz(tel.onboard_state_hz),
            interval_for_hz(tel.onboard_state_hz),
            interval_for_hz(tel.sys_status_hz),
            interval_for_hz(tel.extended_sys_state_hz),
            interval_for_hz(tel.home_position_hz),
        ];
        let mut gcs_defaults = onboard_defaults;
        for slot in &mut gcs_defaults[1..=3] {
            *slot = interval_for_hz(tel.gcs_state_hz);
        }

        let mut vehicles = Vec::with_capacity(n);
        for (i, spec) in cfg.vehicles.iter().enumerate() {
            let system_id = (i + 1) as u8;
            let port = |base: u16| if base == 0 { 0 } else { base + i as u16 };
            let mut links = Vec::with_capacity(links_per_vehicle);
            let bind = SocketAddr::new(ports.bind_ip, port(ports.onboard_local_base));
            let phase = stagger_phase(i);
            let mut onboard = Link::bind(
                LinkKind::Onboard,
                bind,
                ports.onboard_remote(i),
                StreamTable::new(onboard_defaults, phase, 0.0),
                system_id,
                cfg.pack_datagrams,
            )
            .with_context(|| format!("vehicle {i}: cannot bind the onboard link to {bind}"))?;
            poll.registry()
                .register(&mut onboard.socket, token(i, 0), Interest::READABLE)
                .context("cannot register a socket")?;
            links.push(onboard);
            if ports.gcs_link {
                let bind = SocketAddr::new(ports.bind_ip, port(ports.gcs_local_base));
                let mut gcs = Link::bind(
                    LinkKind::Gcs,
                    bind,
                    SocketAddr::new(ports.remote_ip, ports.gcs_remote_port),
                    StreamTable::new(gcs_defaults, (phase + 0.5).fract(), 0.0),
                    system_id,
                    cfg.pack_datagrams,
                )
                .with_context(|| {
                    format!("vehicle {i}: cannot bind the monitoring link to {bind}")
                })?;
                poll.registry()
                    .register(&mut gcs.socket, token(i, 1), Interest::READABLE)
                    .context("cannot register a socket")?;
                links.push(gcs);
            }
            vehicles.push(Instance::new(i, spec, &cfg, links));
        }

        let truth_log = match &cfg.truth_log {
            Some(l) => Some(
                TruthLog::create(&l.path)
                    .with_context(|| format!("cannot create the truth log {}", l.path.display()))?,
            ),
            None => None,
        };
        let mut faults = cfg.faults.clone();
        faults.sort_by(|a, b| a.at_s.total_cmp(&b.at_s));
        let truth_scratch: Vec<VehicleTruth> = vehicles.iter().map(|v| v.truth(0.0)).collect();
        let shared = Arc::new(Shared {
            stop: AtomicBool::new(false),
            sim_time_bits: AtomicU64::new(0f64.to_bits()),
            truth: Mutex::new(truth_scratch.clone()),
            running: AtomicBool::new(true),
        });
        let env = Env {
            t_s: 0.0,
            uplink: cfg.uplink,
            downlink: cfg.downlink,
            delay: DelayQueue::default(),
            velocity_fields: cfg.velocity_fields,
            noise: cfg.noise,
            load_permille: 0,
        };
        Ok(Self {
            wind_calm: cfg.wind.is_calm(),
            next_status_s: cfg.status_period_s.unwrap_or(f64::INFINITY),
            cfg,
            vehicles,
            poll,
            env,
            rx_buf: vec![0u8; 65_536],
            tick: 0,
            faults,
            next_fault: 0,
            truth_log,
            truth_scratch,
            ready_done: false,
            counters: ProtocolCounters::default(),
            control,
            shared,
            busy_s: 0.0,
            busy_window_start: Instant::now(),
        })
    }

    fn endpoints(&self) -> Vec<VehicleEndpoints> {
        self.vehicles
            .iter()
            .map(|v| VehicleEndpoints {
                index: v.index,
                system_id: v.system_id,
                onboard_local: v.links[0].local,
                onboard_remote: v.links[0].peer,
                gcs_local: v.links.get(1).map(|l| l.local),
                gcs_remote: v.links.get(1).map(|l| l.peer),
                origin_ned_m: v.origin_ned_m,
            })
            .collect()
    }

    fn run(mut self, external_stop: Option<&AtomicBool>) -> Result<RunReport, String> {
        let result = self.run_loop(external_stop);
        self.shared.running.store(false, Ordering::Release);
        result
    }

    fn run_loop(&mut self, external_stop: Option<&AtomicBool>) -> Result<RunReport, String> {
        let dt = self.cfg.dt_s();
        let speed = self.cfg.speed;
        let start = Instant::now();
        let cpu0 = thread_cpu_s();
        let mut base = start;
        let mut events = Events::with_capacity(1024);
        let mut report = RunReport {
            vehicles: self.vehicles.len(),
            physics_hz: self.cfg.physics_hz,
            ..RunReport::default()
        };
        let stop_requested = |shared: &Shared| {
            shared.stop.load(Ordering::Acquire)
                || external_stop.is_some_and(|s| s.load(Ordering::Acquire))
        };
        loop {
            if stop_requested(&self.shared) {
                break;
            }
            let t_s = self.tick as f64 * dt;
            if self.cfg.duration_s.is_some_and(|d| t_s >= d - 1e-9) {
                break;
            }
            let due = base + Duration::from_secs_f64((self.tick + 1) as f64 * dt / speed);
            loop {
                let now = Instant::now();
                if now >= due {
                    break;
                }
                let remaining = due - now;
                if remaining >= Duration::from_millis(2) {
                    // epoll waits in whole milliseconds; leave the last one to sleep().
                    let wait = Duration::from_millis(remaining.as_millis() as u64 - 1);
                    self.poll_io(&mut events, Some(wait))
                        .map_err(|e| e.to_string())?;
                } else {
                    std::thread::sleep(remaining);
                }
            }
            self.poll_io(&mut events, Some(Duration::ZERO))
                .map_err(|e| e.to_string())?;
            let now = Instant::now();
            let lag_s = now.saturating_duration_since(due).as_secs_f64();
            report.max_lag_s = report.max_lag_s.max(lag_s);
            if lag_s > dt / speed {
                report.late_steps += 1;
            }
            if lag_s > MAX_LAG_S {
                base += Duration::from_secs_f64(lag_s);
                report.slips += 1;
                report.slipped_s += lag_s * speed;
            }
            self.step().map_err(|e| e.to_string())?;
            self.busy_s += now.elapsed().as_secs_f64();
        }
        if let Some(log) = &mut self.truth_log {
            log.flush().map_err(|e| format!("truth log: {e}"))?;
        }
        report.sim_time_s = self.tick as f64 * dt;
        report.wall_s = start.elapsed().as_secs_f64();
        report.realtime_factor = if report.wall_s > 0.0 {
            report.sim_time_s / report.wall_s
        } else {
            0.0
        };
        report.cpu_s = thread_cpu_s() - cpu0;
        for v in &self.vehicles {
            for l in &v.links {
                report.links.add(&l.stats);
            }
        }
        report.protocol = self.counters;
        Ok(report)
    }

    /// Waits up to `timeout` for datagrams and handles every one that arrived.
    fn poll_io(&mut self, events: &mut Events, timeout: Option<Duration>) -> io::Result<()> {
        match self.poll.poll(events, timeout) {
            Ok(()) => {}
            Err(e) if e.kind() == io::ErrorKind::Interrupted => return Ok(()),
            Err(e) => return Err(e),
        }
        for ev in events.iter() {
            let Token(t) = ev.token();
            let (v, l) = (t / 2, t % 2);
            if v < self.vehicles.len() && l < self.vehicles[v].links.len() {
                self.drain_socket(v, l);
            }
        }
        Ok(())
    }

    /// Reads a socket until it would block (the poller is edge-triggered).
    fn drain_socket(&mut self, v: usize, l: usize) {
        loop {
            let received = self.vehicles[v].links[l].socket.recv_from(&mut self.rx_buf);
            match received {
                Ok((n, from)) => self.on_datagram(v, l, n, from),
                Err(e) if e.kind() == io::ErrorKind::WouldBlock => break,
                Err(e) if e.kind() == io::ErrorKind::Interrupted => continue,
                // ICMP errors (a peer's port closed) surface here on Linux; nothing to read.
                Err(_) => break,
            }
        }
    }

    /// A datagram of `n` bytes in `rx_buf` arrived on link `l` of vehicle `v`.
    fn on_datagram(&mut self, v: usize, l: usize, n: usize, from: SocketAddr) {
        let World {
            vehicles,
            env,
            rx_buf,
            counters,
            ..
        } = self;
        let inst = &mut vehicles[v];
        if inst.link_cut(env.t_s) {
            inst.links[l].stats.rx_impaired += 1;
            return;
        }
        let imp = env.uplink;
        if imp.is_none() {
            protocol::handle_datagram(inst, l, &rx_buf[..n], from, env, counters);
            return;
        }
        if imp.loss > 0.0 && inst.rng.f64() < imp.loss {
            inst.links[l].stats.rx_impaired += 1;
            return;
        }
        let copies = if imp.duplicate > 0.0 && inst.rng.f64() < imp.duplicate {
            2
        } else {
            1
        };
        for _ in 0..copies {
            let delay = imp.latency_s + imp.jitter_s * inst.rng.f64();
            if delay > 0.0 {
                env.delay
                    .push(env.t_s + delay, v, l, Direction::Up, from, &rx_buf[..n]);
            } else {
                protocol::handle_datagram(inst, l, &rx_buf[..n], from, env, counters);
            }
        }
    }

    fn apply_fault(&mut self, fault: Fault) {
        let t = self.env.t_s;
        match fault {
            Fault::LinkCut {
                vehicle,
                duration_s,
            } => {
                let v = &mut self.vehicles[vehicle];
                v.link_cut_from_s = t;
                v.link_cut_until_s = duration_s.map_or(f64::INFINITY, |d| t + d);
            }
            Fault::LinkRestore { vehicle } => {
                self.vehicles[vehicle].link_cut_until_s = f64::NEG_INFINITY;
            }
            Fault::NanAttitude {
                vehicle,
                duration_s,
            } => {
                let v = &mut self.vehicles[vehicle];
                v.nan_attitude_from_s = t;
                v.nan_attitude_until_s = t + duration_s;
            }
            Fault::Impair { uplink, downlink } => {
                self.env.uplink = uplink;
                self.env.downlink = downlink;
            }
            Fault::VelocityFields(vf) => self.env.velocity_fields = vf,
        }
    }

    fn step(&mut self) -> Result<()> {
        let dt = self.cfg.dt_s();
        let t = self.tick as f64 * dt;
        self.env.t_s = t;

        while self.next_fault < self.faults.len() && self.faults[self.next_fault].at_s <= t + 1e-9 {
            let f = self.faults[self.next_fault].fault;
            self.apply_fault(f);
            self.next_fault += 1;
        }
        while let Ok(c) = self.control.try_recv() {
            match c {
                Control::Inject(f) => self.apply_fault(f),
                Control::SetParam {
                    vehicle,
                    name,
                    value,
                } => {
                    for v in &mut self.vehicles {
                        if vehicle.is_none_or(|k| k == v.index)
                            && v.params.set(&name, value).is_ok()
                        {
                            v.apply_params();
                        }
                    }
                }
            }
        }
        self.release_delayed(t);

        if !self.ready_done && t >= self.cfg.ready_delay_s {
            self.ready_done = true;
            for v in &mut self.vehicles {
                v.autopilot.commander.set_ready();
            }
        }

        let wind = self.cfg.wind;
        for v in &mut self.vehicles {
            v.step(t, dt, &wind, self.wind_calm);
            protocol::send_notices(v, &mut self.env);
        }

        self.tick += 1;
        let t1 = self.tick as f64 * dt;
        self.env.t_s = t1;
        self.shared
            .sim_time_bits
            .store(t1.to_bits(), Ordering::Release);

        let elapsed = self.busy_window_start.elapsed().as_secs_f64();
        if elapsed >= 1.0 {
            self.env.load_permille = ((self.busy_s / elapsed) * 1000.0).min(1000.0) as u16;
            self.busy_s = 0.0;
            self.busy_window_start = Instant::now();
        }
        let pack = self.cfg.pack_datagrams;
        for v in &mut self.vehicles {
            telemetry::send_due(v, &mut self.env);
            if pack {
                v.flush(&mut self.env);
            }
        }

        for (slot, v) in self.truth_scratch.iter_mut().zip(&self.vehicles) {
            *slot = v.truth(t1);
        }
        if let Ok(mut shared) = self.shared.truth.lock() {
            shared.copy_from_slice(&self.truth_scratch);
        }
        if let (Some(log), Some(cfg)) = (&mut self.truth_log, &self.cfg.truth_log) {
            if self.tick.is_multiple_of(u64::from(cfg.every_steps)) {
                for t in &self.truth_scratch {
                    log.write(t).context("cannot write the truth log")?;
                }
            }
        }
        if t1 + 1e-9 >= self.next_status_s {
            self.print_status(t1);
            self.next_status_s += self.cfg.status_period_s.unwrap_or(f64::INFINITY);
        }
        Ok(())
    }

    fn release_delayed(&mut self, t: f64) {
        while let Some(d) = self.env.delay.pop_due(t) {
            match d.direction {
                Direction::Down => {
                    if let Some(link) = self
                        .vehicles
                        .get_mut(d.vehicle)
                        .and_then(|v| v.links.get_mut(d.link))
                    {
                        link.send_raw(&d.bytes, d.addr);
                    }
                }
                Direction::Up => {
                    let World {
                        vehicles,
                        env,
                        counters,
                        ..
                    } = self;
                    if let Some(inst) = vehicles.get_mut(d.vehicle) {
                        protocol::handle_datagram(inst, d.link, &d.bytes, d.addr, env, counters);
                    }
                }
            }
            self.env.delay.recycle(d);
        }
    }

    fn print_status(&self, t_s: f64) {
        let stdout = io::stdout();
        let mut out = stdout.lock();
        let max = self.cfg.status_max_vehicles;
        for tr in self.truth_scratch.iter().take(max) {
            let mode = match (tr.main_mode, tr.sub_mode) {
                (6, _) => FlightMode::Offboard.name(),
                (4, 6) => FlightMode::Land.name(),
                _ => FlightMode::Hold.name(),
            };
            let _ = writeln!(
                out,
                "[{t_s:8.1} s] vehicle {} (sys {}): {:<8} {:<8} alt {:7.2} m{}{}",
                tr.index,
                tr.system_id,
                mode,
                if tr.armed { "armed" } else { "disarmed" },
                -tr.local_p_ned_m().z + 0.0,
                if tr.landed { " landed" } else { "" },
                if tr.frozen { " frozen" } else { "" },
            );
        }
        let n = self.truth_scratch.len();
        if n > max {
            let armed = self.truth_scratch.iter().filter(|t| t.armed).count();
            let offboard = self
                .truth_scratch
                .iter()
                .filter(|t| t.main_mode == 6)
                .count();
            let landed = self.truth_scratch.iter().filter(|t| t.landed).count();
            let _ = writeln!(
                out,
                "[{t_s:8.1} s] ... {} more; all {n}: {armed} armed, {offboard} in Offboard, {landed} landed, load {:.0} %",
                n - max,
                f64::from(self.env.load_permille) / 10.0
            );
        }
        let _ = out.flush();
    }
}
