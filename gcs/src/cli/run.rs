//! `gcs run --config FILE`: fly the formation of a configuration file (PX4 SITL, real vehicles,
//! or a `vehicle-sim` started separately), with the API and the dashboard.

use std::path::PathBuf;

use anyhow::Context;
use clap::Args;

use super::{check, ApiArgs, Exit, DURATION, LAND_TIMEOUT};
use crate::service::config::ranges;
use crate::service::{Config, Service, ServiceOptions};

/// The gain check, for the fastest reference the service accepts (any later change of `v_d` is
/// held to that limit), with the configured reference's own `δ_d` for comparison.
pub fn print_gain_report(config: &Config) {
    println!(
        "gain check for the fastest reference the service accepts (sup‖v̇_d‖ ≤ {:.4} m/s²: the (26) \
         limit less {:.0} %{}); the configured reference alone has sup‖v̇_d‖ = {:.4} m/s²",
        config.accel_limit_mps2(),
        config.accel_margin * 100.0,
        config.observer.map_or(String::new(), |o| format!(
            " and the disturbance compensation's {} m/s²",
            o.max_mps2
        )),
        config.reference.sup_accel_mps2().abs()
    );
    println!("{}", crate::service::gain_report(config));
}

/// Options of `gcs run`.
#[derive(Debug, Args)]
pub struct RunArgs {
    /// The flight configuration (TOML): vehicles and links, graph, offsets, gains, rate, reference.
    #[arg(long)]
    pub config: PathBuf,
    /// Record a MAVLink telemetry log (flight.tlog) and the law's internals (law.csv) into DIR.
    #[arg(long, value_name = "DIR")]
    pub record: Option<PathBuf>,
    /// Land every vehicle and exit after this many seconds, in (0, 1e7] (default: fly until
    /// Ctrl-C).
    #[arg(long, value_name = "S")]
    pub duration_s: Option<f64>,
    /// Longest a landing may take before it is reported as failed, s, in (0, 86400].
    #[arg(long, default_value_t = 180.0, value_name = "S")]
    pub land_timeout_s: f64,
    /// Write the run's figures (tick compute time, jitter, telemetry-in to setpoint-out
    /// latency, CPU, memory, drop counts, vehicles flown) as JSON to FILE when the flight ends.
    #[arg(long, value_name = "FILE")]
    pub stats_json: Option<PathBuf>,
    /// Worker threads of the law step for a formation of 250 vehicles or more (below, one), in
    /// [1, 64] (default: the machine's cores less two, at least 1: the sender thread and the
    /// receive workers take about one core at 1000 vehicles). The setpoints are the same bits
    /// with any number; more threads pay only with cores to spare.
    #[arg(long, value_name = "N")]
    pub law_threads: Option<usize>,
    /// Wait for `POST /api/fleet/start` before flying (as `service.autostart = false`).
    #[arg(long)]
    pub no_autostart: bool,
    #[command(flatten)]
    pub api: ApiArgs,
}

impl RunArgs {
    /// Range-checks every number before anything starts.
    pub fn validate(&self) -> anyhow::Result<()> {
        if let Some(d) = self.duration_s {
            check("--duration-s", d, DURATION)?;
        }
        check("--land-timeout-s", self.land_timeout_s, LAND_TIMEOUT)?;
        if let Some(t) = self.law_threads {
            check("--law-threads", t as f64, ranges::LAW_THREADS)?;
        }
        self.api.validate()?;
        Ok(())
    }
}

pub fn main(args: RunArgs) -> anyhow::Result<Exit> {
    super::init_tracing();
    args.validate()?;
    let mut config = Config::load(&args.config)
        .map_err(|e| anyhow::anyhow!("{}: {e}", args.config.display()))?;
    if args.no_autostart {
        config.autostart = false;
    }
    if let Some(t) = args.law_threads {
        config.law_threads = t;
    }
    crate::api::check_exposure(
        if args.api.no_api {
            None
        } else {
            args.api.api.or(config.api)
        },
        args.api.api_token.is_some() || config.api_token_file.is_some(),
    )?;
    if let Some(e) = crate::service::auto::fill_trade_off(&mut config) {
        tracing::warn!("gain design: {e} (the configuration flies as written)");
    }
    print_gain_report(&config);
    if config.decentralised.is_some() {
        return station(config, &args);
    }
    let rt = tokio::runtime::Runtime::new().context("starting the async runtime")?;
    rt.block_on(async move {
        let opts = ServiceOptions {
            record_dir: args.record.clone(),
            land_timeout_s: args.land_timeout_s,
            ..ServiceOptions::default()
        };
        let service = Service::start(config, opts).await?;
        let api = match super::start_api(&service, &args.api).await {
            Ok(a) => a,
            Err(e) => {
                service.stop().await;
                return Err(e);
            }
        };
        for l in &service.links {
            tracing::info!("{}: link {} (system id {})", l.name, l.address, l.system_id);
        }
        if let Some(a) = api {
            tracing::info!("API and dashboard on http://{a}/");
        }
        if let Some(dir) = &args.record {
            tracing::info!("recording into {}", dir.display());
        }
        if !service.config.autostart {
            tracing::info!("waiting for POST /api/fleet/start (autostart is off)");
        }
        Ok(super::fly_until_stopped(
            service,
            args.duration_s,
            args.land_timeout_s,
            args.stats_json.as_deref(),
        )
        .await)
    })
}

/// `gcs run` as the station of a decentralised fleet (`[decentralised]`, docs/design.md §19):
/// no MAVLink link; the API and the dashboard over the agents' states, changes published as
/// plans. Ctrl-C, SIGTERM or `--duration-s` stop the station only: the fleet flies on.
#[cfg(feature = "zenoh")]
fn station(config: Config, args: &RunArgs) -> anyhow::Result<Exit> {
    use crate::agent::transport::{ZenohEndpoints, ZenohMode, ZenohTransport};
    use crate::service::station::StationService;
    let d = config
        .decentralised
        .clone()
        .expect("called for a decentralised configuration");
    for (given, option) in [
        (args.record.is_some(), "--record"),
        (args.stats_json.is_some(), "--stats-json"),
        (args.law_threads.is_some(), "--law-threads"),
        (args.no_autostart, "--no-autostart"),
    ] {
        if given {
            anyhow::bail!(
                "{option} does not apply to the station of a decentralised fleet \
                 ([decentralised] in the configuration): the agents fly the vehicles"
            );
        }
    }
    let rt = tokio::runtime::Runtime::new().context("starting the async runtime")?;
    rt.block_on(async move {
        // Peer mode: a peer also joins a router when its connect endpoint is the router's.
        let endpoints = ZenohEndpoints {
            mode: ZenohMode::Peer,
            listen: d.listen.clone(),
            connect: d.connect.clone(),
        };
        let fleet = d.fleet.clone();
        let transport =
            tokio::task::spawn_blocking(move || ZenohTransport::open_station(&fleet, &endpoints))
                .await?
                .map_err(|e| anyhow::anyhow!("Zenoh session: {e}"))?;
        let station = StationService::start(config.clone(), &d.fleet, d.epoch_unix_s, transport)?;
        let api = match super::start_api_on(station.handle(), &config, &args.api).await {
            Ok(a) => a,
            Err(e) => {
                tokio::task::spawn_blocking(move || station.stop()).await?;
                return Err(e);
            }
        };
        tracing::info!(
            "station of fleet {}: zenoh listen {:?}, connect {:?}, law time from epoch {} s; \
             no MAVLink link (the agents hold them); nothing is published before the first change",
            d.fleet,
            d.listen,
            d.connect,
            d.epoch_unix_s
        );
        if let Some(a) = api {
            tracing::info!("API and dashboard on http://{a}/");
        }
        let mut term = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate())
            .context("SIGTERM handler")?;
        let stop = async {
            match args.duration_s {
                Some(s) => tokio::time::sleep(std::time::Duration::from_secs_f64(s)).await,
                None => std::future::pending::<()>().await,
            }
        };
        tokio::select! {
            _ = tokio::signal::ctrl_c() => {}
            _ = term.recv() => {}
            _ = stop => {}
        }
        tracing::info!("station stopping: the fleet flies on without it");
        tokio::task::spawn_blocking(move || station.stop()).await?;
        Ok(Exit::Ok)
    })
}

#[cfg(not(feature = "zenoh"))]
fn station(_config: Config, _args: &RunArgs) -> anyhow::Result<Exit> {
    anyhow::bail!(
        "[decentralised]: this build has no Zenoh transport (built without the `zenoh` feature)"
    )
}
