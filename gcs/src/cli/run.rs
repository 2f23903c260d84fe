//! `gcs run --config FILE`: fly the formation of a configuration file (PX4 SITL, real vehicles,
//! or a `vehicle-sim` started separately).

use std::path::PathBuf;

use anyhow::Context;
use clap::Args;

use crate::service::{Config, Service, ServiceOptions};

/// The gain check, for the fastest reference the service accepts (any later change of `v_d` is
/// held to that limit), with the configured reference's own `δ_d` for comparison.
pub fn print_gain_report(config: &Config) {
    println!(
        "gain check for the fastest reference the service accepts (sup‖v̇_d‖ ≤ {:.4} m/s²: the (26) \
         limit less {:.0} %); the configured reference alone has sup‖v̇_d‖ = {:.4} m/s²",
        config.accel_limit_mps2(),
        config.accel_margin * 100.0,
        config.reference.sup_accel_mps2()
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
    /// Land every vehicle and exit after this many seconds (default: fly until Ctrl-C).
    #[arg(long, value_name = "S")]
    pub duration_s: Option<f64>,
    /// Longest a landing may take before it is reported as failed, s.
    #[arg(long, default_value_t = 180.0, value_name = "S")]
    pub land_timeout_s: f64,
    /// Write the run's figures (tick compute time, jitter, telemetry-in to setpoint-out
    /// latency, CPU, drop counts) as JSON to FILE when the flight ends.
    #[arg(long, value_name = "FILE")]
    pub stats_json: Option<PathBuf>,
}

pub fn main(args: RunArgs) -> anyhow::Result<()> {
    super::init_tracing();
    let config = Config::load(&args.config)
        .map_err(|e| anyhow::anyhow!("{}: {e}", args.config.display()))?;
    if let Some(d) = args.duration_s {
        anyhow::ensure!(
            d.is_finite() && d > 0.0,
            "--duration-s must be a positive number of seconds"
        );
    }
    print_gain_report(&config);
    let rt = tokio::runtime::Runtime::new().context("starting the async runtime")?;
    rt.block_on(async move {
        let opts = ServiceOptions {
            record_dir: args.record.clone(),
            land_timeout_s: args.land_timeout_s,
            ..ServiceOptions::default()
        };
        let service = Service::start(config, opts).await?;
        for l in &service.links {
            tracing::info!("{}: link {} (system id {})", l.name, l.address, l.system_id);
        }
        if let Some(dir) = &args.record {
            tracing::info!("recording into {}", dir.display());
        }
        super::fly_until_stopped(
            service,
            args.duration_s,
            args.land_timeout_s,
            args.stats_json.as_deref(),
        )
        .await;
        Ok(())
    })
}
