//! The ground-control service around the law.
//!
//! Layout (one concern per file):
//! - [`config`]: the TOML configuration, validated before anything is sent.
//! - [`frame`]: MAVLink frames in datagrams: split, check, encode.
//! - [`link`]: one UDP link per vehicle: GCS heartbeat, receive loop, commands with acks.
//! - [`telemetry`]: the validated latest position/attitude per vehicle and drop counters.
//! - [`fleet`]: each vehicle's phase in its flight sequence.
//! - [`flight`]: the per-vehicle sequence (ready, offboard, arm, hold, land, disarm).
//! - [`control`]: the control tick: snapshot, rate-mode law, SET_ATTITUDE_TARGET.
//! - [`stats`]: per-tick compute time, jitter and telemetry age.
//! - [`events`]: flight events, logged, kept and broadcast.
//! - [`record`]: `--record`: the `.tlog` and the law's CSV.

pub mod config;
pub mod control;
pub mod events;
pub mod fleet;
pub mod flight;
pub mod frame;
pub mod link;
pub mod record;
pub mod stats;
pub mod telemetry;

use std::path::PathBuf;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use tokio::sync::{mpsc, oneshot};
use tokio::task::JoinSet;

pub use config::{Config, ConfigError, LinkAddress, VehicleConfig};
use control::{ControlRequest, ControlView, Controller};
use events::Events;
use fleet::{Fleet, Phase};
use flight::{FlightCtx, FlightParams};
use link::Link;
use record::Recorder;
use stats::{StatsSummary, TickStats};
use telemetry::Store;

use crate::law::{GainReport, ReferenceError, ReferenceKind};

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
    pub recorder: Option<Arc<Recorder>>,
    pub stats: Arc<Mutex<TickStats>>,
    pub view: Arc<Mutex<ControlView>>,
}

/// A running service.
pub struct Service {
    pub config: Config,
    pub links: Vec<Arc<Link>>,
    pub shared: Shared,
    requests: mpsc::Sender<ControlRequest>,
    tasks: JoinSet<()>,
    recorder: Option<(Arc<Recorder>, std::thread::JoinHandle<std::io::Result<()>>)>,
}

/// The gain checker's report for a configuration (printed at start).
pub fn gain_report(cfg: &Config) -> GainReport {
    let vehicles: Vec<(String, f64, f64)> = cfg
        .vehicles
        .iter()
        .map(|v| (v.name.clone(), v.mass_kg, v.thrust_max_n))
        .collect();
    // Any reference the service will accept keeps sup‖v̇_d‖ within the limit: check against it.
    GainReport::new(
        &cfg.gains,
        cfg.accel_limit_mps2().max(cfg.reference.sup_accel_mps2()),
        &vehicles,
    )
}

impl Service {
    /// Binds every link and starts the tasks. Fails, before anything is sent, if a socket cannot
    /// be bound or the law refuses the configuration.
    pub async fn start(config: Config, opts: ServiceOptions) -> anyhow::Result<Service> {
        let start = Instant::now();
        let n = config.vehicles.len();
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
        let store = Arc::new(Store::new(n));
        let fleet = Arc::new(Fleet::new(n, start));
        let events = Arc::new(Events::new(start));
        let stats = Arc::new(Mutex::new(TickStats::default()));
        let view = Arc::new(Mutex::new(ControlView::default()));
        let shared = Shared {
            store,
            fleet,
            events,
            recorder: rec.clone(),
            stats,
            view,
        };
        let controller = Controller::new(config.clone(), links.clone(), shared.clone(), start)?;
        let (tx, rx) = mpsc::channel(64);
        let mut tasks = JoinSet::new();
        let params = FlightParams {
            telemetry_rate_hz: config.telemetry_rate_hz,
            warmup_s: config.setpoint_warmup_s,
            command_timeout_s: config.command_timeout_s,
            command_retries: config.command_retries,
            ready_timeout_s: config.ready_timeout_s,
            stale_after_s: config.stale_after_s,
            land_timeout_s: opts.land_timeout_s,
        };
        for link in &links {
            tasks.spawn(
                link.clone()
                    .receive_loop(shared.store.clone(), shared.events.clone()),
            );
            tasks.spawn(link.clone().heartbeat_loop());
            tasks.spawn(flight::run(FlightCtx {
                link: link.clone(),
                store: shared.store.clone(),
                fleet: shared.fleet.clone(),
                events: shared.events.clone(),
                params: params.clone(),
            }));
        }
        tasks.spawn(controller.run(rx));
        if opts.status_lines {
            tasks.spawn(status_lines(
                config.clone(),
                shared.store.clone(),
                shared.fleet.clone(),
                shared.view.clone(),
                shared.stats.clone(),
                Duration::from_secs_f64(config.status_every_s),
            ));
        }
        Ok(Service {
            config,
            links,
            shared,
            requests: tx,
            tasks,
            recorder,
        })
    }

    pub fn stats(&self) -> StatsSummary {
        self.shared
            .stats
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .summary()
    }

    pub fn view(&self) -> ControlView {
        self.shared
            .view
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .clone()
    }

    pub fn phases(&self) -> Vec<Phase> {
        self.shared.fleet.phases()
    }

    /// Blends the reference to `kind` (C³, keeping (26)); returns the duration used.
    pub async fn set_reference(
        &self,
        kind: ReferenceKind,
        duration_s: Option<f64>,
    ) -> anyhow::Result<Result<f64, ReferenceError>> {
        let (reply, rx) = oneshot::channel();
        self.requests
            .send(ControlRequest::SetReference {
                kind,
                duration_s,
                reply,
            })
            .await
            .map_err(|_| anyhow::anyhow!("the control loop has stopped"))?;
        Ok(rx.await?)
    }

    /// Replaces the offsets `δ_j` (common NED, m), in vehicle order.
    pub async fn set_offsets(
        &self,
        offsets_m: Vec<nalgebra::Vector3<f64>>,
    ) -> anyhow::Result<Result<(), String>> {
        let (reply, rx) = oneshot::channel();
        self.requests
            .send(ControlRequest::SetOffsets { offsets_m, reply })
            .await
            .map_err(|_| anyhow::anyhow!("the control loop has stopped"))?;
        Ok(rx.await?)
    }

    /// Index of the vehicle called `name`.
    pub fn vehicle(&self, name: &str) -> anyhow::Result<usize> {
        self.config
            .vehicles
            .iter()
            .position(|v| v.name == name)
            .ok_or_else(|| anyhow::anyhow!("unknown vehicle '{name}'"))
    }

    /// Takes a flying vehicle out of the law and has it hold position on its own (PX4 Hold).
    pub fn hold(&self, j: usize) -> anyhow::Result<()> {
        anyhow::ensure!(
            self.shared
                .fleet
                .transition(j, Phase::Flying, Phase::Holding),
            "{} is {:?}, not flying in the formation",
            self.config.vehicles[j].name,
            self.shared.fleet.phase(j)
        );
        self.shared.events.emit(
            Some(&self.config.vehicles[j].name),
            events::EventKind::Holding {
                reason: "asked to hold".into(),
            },
        );
        Ok(())
    }

    /// Brings a holding vehicle back into the formation (setpoints, offboard, engagement).
    pub fn resume(&self, j: usize) -> anyhow::Result<()> {
        anyhow::ensure!(
            self.shared
                .fleet
                .transition(j, Phase::Holding, Phase::Warmup),
            "{} is {:?}, not holding",
            self.config.vehicles[j].name,
            self.shared.fleet.phase(j)
        );
        Ok(())
    }

    /// Lands one vehicle (and disarms it once down); the others keep flying.
    pub fn land(&self, j: usize) {
        self.shared.fleet.request_land(j);
    }

    /// Asks every vehicle that may be airborne to land and waits until all are down (or failed)
    /// or `timeout` passes. Returns whether all settled.
    pub async fn land_all(&self, timeout: Duration) -> bool {
        self.shared.fleet.request_land_all();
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
        self.tasks.abort_all();
        while self.tasks.join_next().await.is_some() {}
        // The writer thread ends when the last handle to the recorder goes: the links' and the
        // shared state's copies first, then ours.
        drop(self.links);
        self.shared.recorder = None;
        if let Some((r, h)) = self.recorder.take() {
            r.flush();
            drop(r);
            match h.join() {
                Ok(Ok(())) => {}
                Ok(Err(e)) => tracing::error!("recording: {e}"),
                Err(_) => tracing::error!("recording thread panicked"),
            }
        }
    }
}

/// One line per vehicle every `every`: phase, PX4 mode, armed, altitude, telemetry age, drops.
async fn status_lines(
    cfg: Config,
    store: Arc<Store>,
    fleet: Arc<Fleet>,
    view: Arc<Mutex<ControlView>>,
    stats: Arc<Mutex<TickStats>>,
    every: Duration,
) {
    let mut tick = tokio::time::interval(every);
    tick.tick().await;
    loop {
        tick.tick().await;
        let v = view.lock().unwrap_or_else(|p| p.into_inner()).clone();
        let s = stats.lock().unwrap_or_else(|p| p.into_inner()).summary();
        let shown = cfg.vehicles.len().min(12);
        for (j, vc) in cfg.vehicles.iter().enumerate().take(shown) {
            let t = store.get(j);
            let (mode, armed) = t
                .heartbeat
                .map_or(("-", false), |h| (h.value.mode_name(), h.value.armed()));
            let alt = t.position_local_m.map_or("-".to_string(), |p| {
                format!("{:.1} m", -(p.value.z + vc.origin_ned_m.z))
            });
            let age = v
                .vehicles
                .get(j)
                .map_or(f64::INFINITY, |x| x.telemetry_age_s);
            tracing::info!(
                "{:<8} {:<12} {:<9} {:<8} alt {:>8}  age {:>6.3} s  dropped {}",
                vc.name,
                format!("{:?}", fleet.phase(j)),
                mode,
                if armed { "armed" } else { "disarmed" },
                alt,
                age,
                t.drops.total()
            );
        }
        if cfg.vehicles.len() > shown {
            tracing::info!("… and {} more vehicles", cfg.vehicles.len() - shown);
        }
        if let Some(t) = v.t_law_s {
            tracing::info!(
                "formation t = {t:.1} s, v_d = ({:.2}, {:.2}, {:.2}) m/s, formation error {} , tick compute p99 {:.3} ms, jitter p99 {:.3} ms",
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

/// What `gcs run` reports when it stops (and writes with `--stats-json`).
#[derive(Debug, Clone, serde::Serialize)]
pub struct RunSummary {
    pub vehicles: usize,
    pub rate_hz: f64,
    pub wall_s: f64,
    pub cpu_s: f64,
    pub stats: StatsSummary,
    pub dropped: telemetry::DropCounts,
    pub frames_received: u64,
    pub frames_sent: u64,
    pub recorder_dropped: u64,
}

impl std::fmt::Display for RunSummary {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let s = &self.stats;
        let ms = |x: f64| x * 1e3;
        writeln!(
            f,
            "{} vehicles, {} ticks at {} Hz over {:.1} s; CPU {:.2} s ({:.1} % of one core)",
            self.vehicles,
            s.ticks,
            self.rate_hz,
            self.wall_s,
            self.cpu_s,
            100.0 * self.cpu_s / self.wall_s.max(1e-9)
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
            "frames received {}, sent {}; dropped input: {} undecodable, {} wrong system, {} non-finite, {} non-unit, {} out of order",
            self.frames_received,
            self.frames_sent,
            self.dropped.undecodable,
            self.dropped.wrong_system,
            self.dropped.non_finite,
            self.dropped.non_unit,
            self.dropped.out_of_order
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
            let d = t.drops;
            dropped.undecodable += d.undecodable;
            dropped.wrong_system += d.wrong_system;
            dropped.non_finite += d.non_finite;
            dropped.non_unit += d.non_unit;
            dropped.out_of_order += d.out_of_order;
        }
        RunSummary {
            vehicles: self.links.len(),
            rate_hz: self.config.rate_hz,
            wall_s,
            cpu_s: process_cpu_s(),
            stats: self.stats(),
            dropped,
            frames_received,
            frames_sent: self
                .links
                .iter()
                .map(|l| {
                    l.counters
                        .frames_sent
                        .load(std::sync::atomic::Ordering::Relaxed)
                })
                .sum(),
            recorder_dropped: self.recorder.as_ref().map_or(0, |(r, _)| r.dropped()),
        }
    }
}
