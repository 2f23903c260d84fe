//! The paced simulator: one thread, one loop, every vehicle, real UDP sockets.
//!
//! The loop is paced to the wall clock: physics step `k` is computed when the wall clock reaches
//! `k·dt` (divided by the speed factor), and the time in between is spent in `epoll` waiting for
//! datagrams on the vehicles' non-blocking sockets. A loop that falls more than
//! [`MAX_LAG_S`] behind stops catching up and counts a slip. Each step is [`World::step`]
//! (faults, delayed datagrams, readiness, flight stacks and physics, telemetry, truth), shared
//! with the lockstep API; around it this loop adds the sockets, the injected controls from the
//! [`SimHandle`], the loop's load, the truth log and the status lines.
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
use crate::faults::Fault;
use crate::link::{Link, LinkKind};
use crate::report::{peak_rss_bytes, thread_cpu_s, RunReport};
use crate::truth::{TruthLog, VehicleTruth};
use crate::world::{Control, World};

/// Largest backlog the loop catches up on before it gives the time up. A vehicle flies on
/// through a hold-up of its ground station, so a simulator held up with it (the same machine,
/// the same process in the tests) catches the time up rather than let the world stand still;
/// only a loop that cannot keep real time for good gives up (slips).
pub const MAX_LAG_S: f64 = 1.0;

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
        let paced = Paced::new(config, control_rx)?;
        let shared = paced.shared.clone();
        let endpoints = paced.endpoints();
        let thread = std::thread::Builder::new()
            .name("vehicle-sim".into())
            .spawn(move || paced.run(None))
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
        let paced = Paced::new(config, control_rx)?;
        on_start(&paced.endpoints());
        paced.run(Some(stop)).map_err(|e| anyhow!(e))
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
        let n = self.endpoints.len();
        if let Some(k) = fault.vehicle() {
            if k >= n {
                bail!("no vehicle {k}: there are {n} (indices from 0)");
            }
        }
        fault.validate(n).map_err(|e| anyhow!(e))?;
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

/// The paced loop around the shared [`World`].
struct Paced {
    world: World,
    poll: Poll,
    rx_buf: Vec<u8>,
    truth_log: Option<TruthLog>,
    next_status_s: f64,
    control: mpsc::Receiver<Control>,
    shared: Arc<Shared>,
    busy_s: f64,
    busy_window_start: Instant,
}

fn token(vehicle: usize, link: usize) -> Token {
    Token(vehicle * 2 + link)
}

impl Paced {
    fn new(cfg: SimConfig, control: mpsc::Receiver<Control>) -> Result<Self> {
        cfg.validate()
            .map_err(|e| anyhow!("invalid configuration: {e}"))?;
        let n = cfg.vehicles.len();
        let links_per_vehicle = if cfg.ports.gcs_link { 2 } else { 1 };
        ensure_fd_limit(n * links_per_vehicle)?;
        let poll = Poll::new().context("cannot create the poller")?;
        let ports = cfg.ports.clone();
        let pack = cfg.pack_datagrams;
        let next_status_s = cfg.status_period_s.unwrap_or(f64::INFINITY);
        let world = World::new(cfg, |plan| {
            let i = plan.index;
            let port = |base: u16| if base == 0 { 0 } else { base + i as u16 };
            let mut links = Vec::with_capacity(links_per_vehicle);
            let bind = SocketAddr::new(ports.bind_ip, port(ports.onboard_local_base));
            let mut onboard = Link::bind(
                LinkKind::Onboard,
                bind,
                ports.onboard_remote(i),
                plan.onboard_streams,
                plan.system_id,
                pack,
            )
            .with_context(|| format!("vehicle {i}: cannot bind the onboard link to {bind}"))?;
            if let Some(sock) = onboard.udp_socket_mut() {
                poll.registry()
                    .register(sock, token(i, 0), Interest::READABLE)
                    .context("cannot register a socket")?;
            }
            links.push(onboard);
            if ports.gcs_link {
                let bind = SocketAddr::new(ports.bind_ip, port(ports.gcs_local_base));
                let mut gcs = Link::bind(
                    LinkKind::Gcs,
                    bind,
                    SocketAddr::new(ports.remote_ip, ports.gcs_remote_port),
                    plan.gcs_streams,
                    plan.system_id,
                    pack,
                )
                .with_context(|| {
                    format!("vehicle {i}: cannot bind the monitoring link to {bind}")
                })?;
                if let Some(sock) = gcs.udp_socket_mut() {
                    poll.registry()
                        .register(sock, token(i, 1), Interest::READABLE)
                        .context("cannot register a socket")?;
                }
                links.push(gcs);
            }
            Ok(links)
        })?;
        // Created once every socket is bound, so a port in use leaves no empty log behind.
        let truth_log = match &world.cfg.truth_log {
            Some(l) => Some(
                TruthLog::create(&l.path)
                    .with_context(|| format!("cannot create the truth log {}", l.path.display()))?,
            ),
            None => None,
        };
        let shared = Arc::new(Shared {
            stop: AtomicBool::new(false),
            sim_time_bits: AtomicU64::new(0f64.to_bits()),
            truth: Mutex::new(world.truth.clone()),
            running: AtomicBool::new(true),
        });
        Ok(Self {
            world,
            poll,
            rx_buf: vec![0u8; 65_536],
            truth_log,
            next_status_s,
            control,
            shared,
            busy_s: 0.0,
            busy_window_start: Instant::now(),
        })
    }

    fn endpoints(&self) -> Vec<VehicleEndpoints> {
        self.world
            .vehicles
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
        let dt = self.world.cfg.dt_s();
        let speed = self.world.cfg.speed;
        let duration_s = self.world.cfg.duration_s;
        let start = Instant::now();
        let cpu0 = thread_cpu_s();
        let mut base = start;
        let mut events = Events::with_capacity(1024);
        let mut report = RunReport {
            vehicles: self.world.vehicles.len(),
            physics_hz: self.world.cfg.physics_hz,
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
            let t_s = self.world.tick as f64 * dt;
            if duration_s.is_some_and(|d| t_s >= d - 1e-9) {
                break;
            }
            let due = base + Duration::from_secs_f64((self.world.tick + 1) as f64 * dt / speed);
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
        report.sim_time_s = self.world.tick as f64 * dt;
        report.wall_s = start.elapsed().as_secs_f64();
        report.realtime_factor = if report.wall_s > 0.0 {
            report.sim_time_s / report.wall_s
        } else {
            0.0
        };
        report.cpu_s = thread_cpu_s() - cpu0;
        for v in &self.world.vehicles {
            for l in &v.links {
                report.links.add(&l.stats);
            }
        }
        report.protocol = self.world.counters;
        report.signing = self.world.signing_counters();
        report.signing_active_at_end = self.world.signing_active();
        self.world
            .persist_signing()
            .map_err(|e| format!("signing state: {e:#}"))?;
        (report.armed_at_end, report.airborne_at_end) = self.world.armed_and_airborne();
        report.peak_rss_bytes = peak_rss_bytes();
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
            if v < self.world.vehicles.len() && l < self.world.vehicles[v].links.len() {
                self.drain_socket(v, l);
            }
        }
        Ok(())
    }

    /// Reads a socket until it would block (the poller is edge-triggered).
    fn drain_socket(&mut self, v: usize, l: usize) {
        loop {
            let Some(socket) = self.world.vehicles[v].links[l].udp_socket_mut() else {
                return;
            };
            match socket.recv_from(&mut self.rx_buf) {
                Ok((n, from)) => self.world.receive(v, l, &self.rx_buf[..n], from),
                Err(e) if e.kind() == io::ErrorKind::WouldBlock => break,
                Err(e) if e.kind() == io::ErrorKind::Interrupted => continue,
                // ICMP errors (a peer's port closed) surface here on Linux; nothing to read.
                Err(_) => break,
            }
        }
    }

    fn step(&mut self) -> Result<()> {
        while let Ok(c) = self.control.try_recv() {
            self.world.queue(c);
        }
        let elapsed = self.busy_window_start.elapsed().as_secs_f64();
        if elapsed >= 1.0 {
            self.world.env.load_permille = ((self.busy_s / elapsed) * 1000.0).min(1000.0) as u16;
            self.busy_s = 0.0;
            self.busy_window_start = Instant::now();
        }
        self.world.step();
        let t1 = self.world.t_s();
        self.shared
            .sim_time_bits
            .store(t1.to_bits(), Ordering::Release);
        if let Ok(mut shared) = self.shared.truth.lock() {
            shared.copy_from_slice(&self.world.truth);
        }
        if let (Some(log), Some(cfg)) = (&mut self.truth_log, &self.world.cfg.truth_log) {
            if self.world.tick.is_multiple_of(u64::from(cfg.every_steps)) {
                for t in &self.world.truth {
                    log.write(t).context("cannot write the truth log")?;
                }
            }
        }
        if t1 + 1e-9 >= self.next_status_s {
            self.print_status(t1);
            self.next_status_s += self.world.cfg.status_period_s.unwrap_or(f64::INFINITY);
        }
        Ok(())
    }

    fn print_status(&self, t_s: f64) {
        let stdout = io::stdout();
        let mut out = stdout.lock();
        let max = self.world.cfg.status_max_vehicles;
        let truth = &self.world.truth;
        for tr in truth.iter().take(max) {
            let mode = match (tr.main_mode, tr.sub_mode) {
                (6, _) => FlightMode::Offboard.name(),
                (4, 6) => FlightMode::Land.name(),
                (4, 2) => FlightMode::Takeoff.name(),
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
        let n = truth.len();
        if n > max {
            let armed = truth.iter().filter(|t| t.armed).count();
            let offboard = truth.iter().filter(|t| t.main_mode == 6).count();
            let landed = truth.iter().filter(|t| t.landed).count();
            let _ = writeln!(
                out,
                "[{t_s:8.1} s] ... {} more; all {n}: {armed} armed, {offboard} in Offboard, {landed} landed, load {:.0} %",
                n - max,
                f64::from(self.world.env.load_permille) / 10.0
            );
        }
        let _ = out.flush();
    }
}
