//! The command-line front ends, one file per subcommand; `main.rs` only parses and dispatches.

pub mod demo;
pub mod paper;
pub mod run;

use std::time::Duration;

use crate::service::Service;

/// Starts the `tracing` subscriber: `RUST_LOG` when set, `info` otherwise.
pub fn init_tracing() {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    let _ = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_target(false)
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stdout()))
        .try_init();
}

/// Flies until Ctrl-C (or `duration_s`), then lands every airborne vehicle before returning; a
/// second Ctrl-C stops waiting for the landings.
pub async fn fly_until_stopped(
    service: Service,
    duration_s: Option<f64>,
    land_timeout_s: f64,
    stats_json: Option<&std::path::Path>,
) {
    let started = std::time::Instant::now();
    let stop = async {
        match duration_s {
            Some(d) => tokio::time::sleep(Duration::from_secs_f64(d)).await,
            None => std::future::pending::<()>().await,
        }
    };
    tokio::select! {
        _ = tokio::signal::ctrl_c() => tracing::info!("Ctrl-C: landing every vehicle (Ctrl-C again to exit now)"),
        _ = stop => tracing::info!("duration reached: landing every vehicle (Ctrl-C to exit now)"),
    }
    // The flight's figures, before the landing's idle ticks dilute them.
    let summary = service.summary(started.elapsed().as_secs_f64());
    tokio::select! {
        all = service.land_all(Duration::from_secs_f64(land_timeout_s)) => {
            if all {
                tracing::info!("every vehicle is down");
            } else {
                tracing::warn!("not every vehicle reported landed within {land_timeout_s} s");
            }
        }
        _ = tokio::signal::ctrl_c() => tracing::warn!("second Ctrl-C: exiting without waiting for the landings"),
    }
    service.stop().await;
    println!("{summary}");
    if let Some(path) = stats_json {
        match serde_json::to_string_pretty(&summary) {
            Ok(text) => {
                if let Err(e) = std::fs::write(path, text) {
                    tracing::error!("--stats-json {}: {e}", path.display());
                }
            }
            Err(e) => tracing::error!("--stats-json: {e}"),
        }
    }
}
