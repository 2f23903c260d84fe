//! The ground-control service around the law.
//!
//! Layout (one concern per file):
//! - [`config`]: the TOML configuration, validated before anything is sent.
//! - [`frame`]: MAVLink frames in datagrams: split, check, encode.
//! - [`link`]: one UDP link per vehicle: GCS heartbeat, receive path, commands with acks.
//! - [`telemetry`]: the validated latest position/attitude per vehicle, acks and drop counters.
//! - [`machine`]: each vehicle's flight sequence as one state machine, pure: the only place a
//!   phase changes (ready, offboard, arm, takeoff, hold, land, disarm; pilot authority).
//! - [`membership`]: who is in the law, decided in one place, pure.
//! - [`guard`]: the safety guard, independent of the law, pure.
//! - [`commands`]: COMMAND_LONG with its ack, retries and timeout, driven by the tick.
//! - [`tick`]: the control tick ([`tick::Controller`]): telemetry, sequences, membership,
//!   guard, the rate-mode law, setpoints; no sockets, no clock.
//! - [`checks`]: a request's checks on a copy of the plan, off the control thread, pure.
//! - [`requests`]: the requests of the handle, committed between ticks.
//! - [`projection`]: the snapshot, CSV rows and GET answers projected from the tick's state.
//! - [`outbox`]: the setpoint and its SET_ATTITUDE_TARGET.
//! - [`runner`]: the tick on its own OS thread.
//! - [`saturation`]: a disturbance estimate or thrust at its limit, reported with advice.
//! - [`fleet`]: the phases as the tick last published them, for everyone else.
//! - [`handle`]: [`ServiceHandle`], the one seam the CLI, the API and the tests use.
//! - [`snapshot`]: the published state (API, WebSocket, status lines).
//! - [`history`]: the snapshot series of the last minutes, sampled for `GET /api/history`.
//! - [`stats`]: per-tick compute time, jitter, telemetry age and latency histograms.
//! - [`events`]: flight events, logged, kept and broadcast.
//! - [`supervisor`]: the tasks, with panics noticed and reported.
//! - [`record`]: `--record`: the `.tlog` and the law's CSV.
//! - [`signing`]: MAVLink 2 message signing: keys, signer, verifier (docs/signing.md).

pub mod auto;
pub mod checks;
pub mod commands;
pub mod config;
pub mod events;
pub mod fleet;
pub mod frame;
pub mod guard;
pub mod handle;
pub mod history;
pub mod link;
pub mod machine;
pub mod membership;
pub mod mmsg;
pub mod outbox;
pub mod phase;
pub mod projection;
pub mod record;
pub mod requests;
pub mod runner;
pub mod saturation;
pub mod signing;
pub mod snapshot;
pub mod station;
pub mod stats;
pub mod supervisor;
pub mod telemetry;
pub mod tick;

use std::path::PathBuf;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use tokio::sync::mpsc;
use tokio_util::sync::CancellationToken;

pub use config::{Config, ConfigError, LinkAddress, VehicleConfig};
use events::{EventKind, Events};
use fleet::{Fleet, Phase};
use handle::{Request, ServiceInfo, VehicleAction};
pub use handle::{ServiceError, ServiceHandle};
use link::Link;
use record::Recorder;
use runner::ControlTask;
use snapshot::Publisher;
use stats::{SharedStats, StatsSummary};
use supervisor::Supervisor;
use telemetry::Store;
use tick::Controller;

use crate::law::GainReport;

/// Options that are not part of the flight configuration.
#[derive(Debug, Clone)]
pub struct ServiceOptions {
    /// Directory for `flight.tlog` and `law.csv`.
    pub record_dir: Option<PathBuf>,
    /// How long a landing may take before it is reported as failed, s.
    pub land_timeout_s: f64,
    /// Print a status line per vehicle every `status_every_s` of the config.
    pub status_lines: bool,
}

impl Default for ServiceOptions {
    fn default() -> Self {
        Self {
            record_dir: None,
            land_timeout_s: 180.0,
            status_lines: true,
        }
    }
}

/// The state the service's tasks share.
#[derive(Debug, Clone)]
pub struct Shared {
    pub store: Arc<Store>,
    pub fleet: Arc<Fleet>,
    pub events: Arc<Events>,
    pub stats: Arc<SharedStats>,
    /// Tasks that panicked or ended on their own.
    pub task_failures: Arc<AtomicU64>,
}

/// A running service.
pub struct Service {
    pub config: Config,
    pub links: Vec<Arc<Link>>,
    pub shared: Shared,
    handle: ServiceHandle,
    supervisor: tokio::task::JoinHandle<()>,
    tick_thread: Option<std::thread::JoinHandle<()>>,
    recorder: Option<(Arc<Recorder>, std::thread::JoinHandle<std::io::Result<()>>)>,
    started: Instant,
}

/// The gain checker's report for a configuration (printed at start): any reference the service
/// accepts keeps `sup ‖v̇_d‖` within its limit, so the check assumes that limit.
pub fn gain_report(cfg: &Config) -> GainReport {
    projection::gain_report_for(&cfg.gains, cfg)
}

impl Service {
    /// Binds every link and starts the tasks. Fails, before anything is sent, if a socket cannot
    /// be bound or the law refuses the configuration.
    pub async fn start(mut config: Config, opts: ServiceOptions) -> anyhow::Result<Service> {
        let start = Instant::now();
        let n = config.vehicles.len();
        config.land_timeout_s = opts.land_timeout_s;
        // The gain design's table for GET /api/gains: a few stability checks, before the tick
        // runs (the tick must not wait on them).
        if let Some(e) = auto::fill_trade_off(&mut config) {
            tracing::warn!("gain design: {e} (the configuration flies as written)");
        }
        let recorder = match &opts.record_dir {
            Some(dir) => {
                let (r, h) = Recorder::start(dir)
                    .map_err(|e| anyhow::anyhow!("--record {}: {e}", dir.display()))?;
                Some((Arc::new(r), h))
            }
            None => None,
        };
        let rec = recorder.as_ref().map(|(r, _)| r.clone());
        let mut links = Vec::with_capacity(n);
        for (j, v) in config.vehicles.iter().enumerate() {
            links.push(
                Link::open(
                    j,
                    v,
                    config.gcs_system_id,
                    config.gcs_component_id,
                    rec.clone(),
                )
                .await?,
            );
        }
        let shared = Shared {
            store: Arc::new(Store::new(n)),
            fleet: Arc::new(Fleet::new(n)),
            events: Arc::new(Events::new(start)),
            stats: Arc::new(SharedStats::default()),
            task_failures: Arc::new(AtomicU64::new(0)),
        };
        let mut sup = Supervisor::default();
        // First, so that it prints every event from the start.
        sup.spawn("log", None, Events::log_all(shared.events.subscribe()));
        let controller = Controller::new(
            config.clone(),
            start,
            shared.fleet.clone(),
            shared.events.clone(),
        )?;
        let (publisher, snapshot_rx) = Publisher::new(projection::initial_snapshot(&config));
        let cancel = CancellationToken::new();
        let (tx, rx) = mpsc::channel(64);
        let handle = ServiceHandle {
            requests: tx.clone(),
            snapshot: snapshot_rx,
            events: shared.events.clone(),
            history: Arc::new(history::History::new(
                config.vehicles.iter().map(|v| v.name.clone()).collect(),
            )),
            cancel: cancel.clone(),
            info: Arc::new(ServiceInfo {
                names: config.vehicles.iter().map(|v| v.name.clone()).collect(),
                rate_hz: config.rate_hz,
                ws_rate_hz: config.ws_rate_hz,
                // A start may include a takeoff before its arming is acknowledged.
                command_wait: Duration::from_secs_f64(
                    config.setpoint_warmup_s
                        + 3.0 * (config.command_timeout_s * config.command_retries as f64 + 3.0)
                        + 5.0
                        + if config.takeoff {
                            machine::TAKEOFF_TIMEOUT_S
                        } else {
                            0.0
                        },
                ),
                auth_required: Default::default(),
                replay: None,
                station: false,
            }),
        };
        sup.spawn(
            "history",
            None,
            history::record(handle.history.clone(), handle.subscribe_snapshots()),
        );
        for link in &links {
            let j = link.index;
            sup.spawn(
                "receive",
                Some(j),
                link.clone()
                    .receive_loop(shared.store.clone(), shared.events.clone()),
            );
            sup.spawn("heartbeat", Some(j), link.clone().heartbeat_loop());
        }
        let task = ControlTask {
            controller,
            links: links.clone(),
            store: shared.store.clone(),
            stats: shared.stats.clone(),
            publisher,
            recorder: rec.clone(),
            start,
        };
        let tick_thread = {
            let events = shared.events.clone();
            let failures = shared.task_failures.clone();
            let cancel = cancel.clone();
            task.spawn(rx, cancel.clone(), move |reason| {
                failures.fetch_add(1, Ordering::Relaxed);
                events.emit(
                    None,
                    EventKind::TaskFailed {
                        task: "control".into(),
                        reason: format!("panicked: {reason}"),
                    },
                );
                // Without the control tick nobody sends setpoints: PX4's offboard-loss
                // failsafe takes over. Stop so that the operator knows at once.
                cancel.cancel();
            })?
        };
        if opts.status_lines {
            sup.spawn(
                "status",
                None,
                status_lines(
                    handle.clone(),
                    shared.stats.clone(),
                    Duration::from_secs_f64(config.status_every_s),
                ),
            );
        }
        let on_failure = {
            let shared = shared.clone();
            let names: Vec<String> = config.vehicles.iter().map(|v| v.name.clone()).collect();
            move |info: &supervisor::TaskInfo, reason: String| {
                shared.task_failures.fetch_add(1, Ordering::Relaxed);
                let who = info.vehicle.map(|j| names[j].as_str());
                shared.events.emit(
                    who,
                    EventKind::TaskFailed {
                        task: info.what.into(),
                        reason,
                    },
                );
                // Its link is gone: the vehicle is on its own; the tick marks it failed.
                if let Some(j) = info.vehicle {
                    let _ = tx.try_send(Request::TaskFailed { vehicle: j });
                }
            }
        };
        let supervisor = tokio::spawn(sup.run(cancel, on_failure));
        Ok(Service {
            config,
            links,
            shared,
            handle,
            supervisor,
            tick_thread: Some(tick_thread),
            recorder,
            started: start,
        })
    }

    /// The seam for everything outside the service.
    pub fn handle(&self) -> ServiceHandle {
        self.handle.clone()
    }

    pub fn stats(&self) -> StatsSummary {
        self.shared.stats.summary().0
    }

    pub fn phases(&self) -> Vec<Phase> {
        self.shared.fleet.phases()
    }

    /// Asks every vehicle that may be airborne to land and waits until all are down (or failed)
    /// or `timeout` passes. Returns whether all settled.
    pub async fn land_all(&self, timeout: Duration) -> bool {
        // Through the handle, so that each landing is applied at a tick boundary like any
        // other command; vehicles that cannot land (not flying) are simply listed as such.
        let h = self.handle.clone();
        tokio::spawn(async move {
            let _ = h.fleet_command(VehicleAction::Land).await;
        });
        let until = Instant::now() + timeout;
        while Instant::now() < until {
            if self.shared.fleet.all_settled() {
                return true;
            }
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
        self.shared.fleet.all_settled()
    }

    /// Stops every task and flushes the recording.
    pub async fn stop(mut self) {
        self.handle.shutdown();
        let _ = (&mut self.supervisor).await;
        if let Some(t) = self.tick_thread.take() {
            let _ = tokio::task::spawn_blocking(move || t.join()).await;
        }
        // The writer thread ends when the last handle to the recorder goes: the links' copies
        // first, then ours.
        drop(self.links);
        if let Some((r, h)) = self.recorder.take() {
            r.flush();
            drop(r);
            match tokio::task::spawn_blocking(move || h.join()).await {
                Ok(Ok(Ok(()))) => {}
                Ok(Ok(Err(e))) => tracing::error!("recording: {e}"),
                _ => tracing::error!("recording thread panicked"),
            }
        }
    }

    pub fn uptime_s(&self) -> f64 {
        self.started.elapsed().as_secs_f64()
    }
}

/// One line per vehicle every `every`: phase, PX4 mode, armed, altitude, telemetry age, drops.
async fn status_lines(handle: ServiceHandle, stats: Arc<SharedStats>, every: Duration) {
    let mut tick = tokio::time::interval(every);
    tick.tick().await;
    loop {
        tick.tick().await;
        let v = handle.snapshot();
        let s = stats.recent();
        let shown = v.vehicles.len().min(12);
        for x in v.vehicles.iter().take(shown) {
            tracing::info!(
                "{:<8} {:<13} {:<9} {:<8} alt {:>8}  age {:>6}  dropped {}",
                x.name,
                x.phase.name(),
                x.mode.unwrap_or("-"),
                if x.armed { "armed" } else { "disarmed" },
                x.p_m.map_or("-".to_string(), |p| format!("{:.1} m", -p[2])),
                x.telemetry_age_s
                    .map_or("-".to_string(), |a| format!("{a:.3} s")),
                x.dropped.total()
            );
        }
        if v.vehicles.len() > shown {
            tracing::info!("… and {} more vehicles", v.vehicles.len() - shown);
        }
        if let Some(t) = v.t_law_s {
            tracing::info!(
                "formation t = {t:.1} s, v_d = ({:.2}, {:.2}, {:.2}) m/s, formation error {}, tick compute p99 {:.3} ms, jitter p99 {:.3} ms",
                v.v_d_mps[0],
                v.v_d_mps[1],
                v.v_d_mps[2],
                v.formation_error_m.map_or("-".into(), |e| format!("{e:.3} m")),
                s.compute_s.p99 * 1e3,
                s.jitter_s.p99 * 1e3
            );
        }
    }
}

/// CPU time this process has used so far (user + system), s.
pub fn process_cpu_s() -> f64 {
    // SAFETY: getrusage only writes the struct it is given.
    let mut ru: libc::rusage = unsafe { std::mem::zeroed() };
    if unsafe { libc::getrusage(libc::RUSAGE_SELF, &mut ru) } != 0 {
        return f64::NAN;
    }
    let tv = |t: libc::timeval| t.tv_sec as f64 + t.tv_usec as f64 * 1e-6;
    tv(ru.ru_utime) + tv(ru.ru_stime)
}

/// Peak resident memory of this process so far, bytes.
pub fn peak_rss_bytes() -> u64 {
    // SAFETY: getrusage only writes the struct it is given.
    let mut ru: libc::rusage = unsafe { std::mem::zeroed() };
    if unsafe { libc::getrusage(libc::RUSAGE_SELF, &mut ru) } != 0 {
        return 0;
    }
    // Linux reports ru_maxrss in KiB.
    ru.ru_maxrss as u64 * 1024
}

/// What `gcs run` reports when it stops (and writes with `--stats-json`).
#[derive(Debug, Clone, serde::Serialize)]
pub struct RunSummary {
    pub vehicles: usize,
    pub rate_hz: f64,
    pub wall_s: f64,
    pub cpu_s: f64,
    pub peak_rss_bytes: u64,
    pub stats: StatsSummary,
    pub dropped: telemetry::DropCounts,
    pub frames_received: u64,
    pub frames_sent: u64,
    pub recorder_dropped: u64,
    /// Vehicles that flew in the law at some point.
    pub vehicles_flown: usize,
    /// Ticks since the formation engaged, and how many of them had every vehicle that had
    /// flown in the law (the benchmarks require all of them).
    pub ticks_engaged: u64,
    pub ticks_all_in_law: u64,
    /// Fewest vehicles in the law over the ticks after every vehicle had flown.
    pub min_in_law_after_all_flew: Option<usize>,
    pub task_failures: u64,
}

impl std::fmt::Display for RunSummary {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let s = &self.stats;
        let ms = |x: f64| x * 1e3;
        writeln!(
            f,
            "{} vehicles ({} flew), {} ticks at {} Hz over {:.1} s; CPU {:.2} s ({:.1} % of one core); peak RSS {:.1} MiB",
            self.vehicles,
            self.vehicles_flown,
            s.ticks,
            self.rate_hz,
            self.wall_s,
            self.cpu_s,
            100.0 * self.cpu_s / self.wall_s.max(1e-9),
            self.peak_rss_bytes as f64 / (1024.0 * 1024.0)
        )?;
        writeln!(
            f,
            "tick compute p50 {:.3} ms p99 {:.3} ms max {:.3} ms; interval jitter p50 {:.3} ms p99 {:.3} ms",
            ms(s.compute_s.p50),
            ms(s.compute_s.p99),
            ms(s.compute_s.max),
            ms(s.jitter_s.p50),
            ms(s.jitter_s.p99)
        )?;
        writeln!(
            f,
            "telemetry-in to setpoint-out p50 {:.3} ms p99 {:.3} ms ({} samples)",
            ms(s.latency_s.p50),
            ms(s.latency_s.p99),
            s.latency_samples
        )?;
        write!(
            f,
            "frames received {}, sent {}; dropped input: {} undecodable, {} unknown message, {} unknown value, {} wrong system, {} other source, {} non-finite, {} non-unit, {} out of order, {} unsigned, {} bad signature, {} replayed",
            self.frames_received,
            self.frames_sent,
            self.dropped.undecodable,
            self.dropped.unknown_message,
            self.dropped.unknown_value,
            self.dropped.wrong_system,
            self.dropped.other_source,
            self.dropped.non_finite,
            self.dropped.non_unit,
            self.dropped.out_of_order,
            self.dropped.unsigned,
            self.dropped.bad_signature,
            self.dropped.replayed
        )
    }
}

impl Service {
    /// The figures of the run so far.
    pub fn summary(&self, wall_s: f64) -> RunSummary {
        let mut dropped = telemetry::DropCounts::default();
        let mut frames_received = 0;
        for j in 0..self.links.len() {
            let t = self.shared.store.get(j);
            frames_received += t.frames_received;
            dropped.add(&t.drops);
        }
        let (stats, ticks) = self.shared.stats.summary();
        RunSummary {
            vehicles: self.links.len(),
            rate_hz: self.config.rate_hz,
            wall_s,
            cpu_s: process_cpu_s(),
            peak_rss_bytes: peak_rss_bytes(),
            stats,
            dropped,
            frames_received,
            frames_sent: self
                .links
                .iter()
                .map(|l| l.counters.frames_sent.load(Ordering::Relaxed))
                .sum(),
            recorder_dropped: self.recorder.as_ref().map_or(0, |(r, _)| r.dropped()),
            vehicles_flown: self.shared.fleet.ever_flown(),
            ticks_engaged: ticks.ticks_engaged,
            ticks_all_in_law: ticks.ticks_all_in_law,
            min_in_law_after_all_flew: ticks.min_in_law_after_all_flew,
            task_failures: self.shared.task_failures.load(Ordering::Relaxed),
        }
    }
}
