//! The command-line front ends, one file per subcommand; `main.rs` only calls [`main`].
//!
//! Every number an option takes is range-checked before anything starts, with the option and the
//! accepted range in the error ([`RunArgs::validate`](run::RunArgs::validate) and its siblings),
//! and `gcs run` / `gcs demo` end with an [`Exit`] code that says how the flight went.

#[cfg(feature = "zenoh")]
pub mod agent;
pub mod demo;
pub mod gains;
pub mod paper;
pub mod replay;
#[cfg(feature = "zenoh")]
pub mod router;
pub mod run;

use std::net::SocketAddr;
use std::time::Duration;

use clap::{Args, Parser, Subcommand};

use crate::service::config::Range;
use crate::service::fleet::Phase;
use crate::service::Service;

/// Velocity-free formation flight over MAVLink: the law of "Formation Control of VTOL UAVs
/// Without Linear-Velocity Measurements" as a ground-control service. It reads only position
/// (LOCAL_POSITION_NED x, y, z) and attitude (ATTITUDE_QUATERNION) and sends body-rate + thrust
/// setpoints (SET_ATTITUDE_TARGET); an HTTP/WebSocket API and a dashboard change the formation
/// and the reference velocity in flight.
#[derive(Debug, Parser)]
#[command(
    name = "gcs",
    version,
    after_help = concat!(
        "Exit status of `run` and `demo`: 0 every vehicle flew and is down; 1 an error ",
        "(configuration, sockets, the law refused); 2 a command-line error; 3 a vehicle was ",
        "lost, failed or never flew (the others are down); 4 a landing was not confirmed ",
        "(timeout, or a second Ctrl-C). `gains`: 0 the configuration is accepted as `run` accepts it; ",
        "1 it is refused (the key at fault and why are printed). `replay`: 0 stopped by Ctrl-C; 1 the ",
        "recording cannot be read or the API cannot listen. `agent`: 0 its ",
        "vehicle flew and is down; 1 an error; 2 a command-line error; 3 its vehicle was lost, ",
        "failed or never flew; 4 the landing was not confirmed (timeout, or a second signal). ",
        "`router`: 0 stopped by SIGINT or SIGTERM; 1 it could not listen."
    )
)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Debug, Subcommand)]
pub enum Command {
    /// Fly the formation of a configuration file over MAVLink (PX4 SITL, vehicles, vehicle-sim),
    /// with the HTTP/WebSocket API and the dashboard; with a `[decentralised]` section, be the
    /// station of a fleet of `gcs agent`s instead (the same API and dashboard, no MAVLink link).
    Run(run::RunArgs),
    /// Start the bundled simulator and the service together, with the dashboard, nothing to edit.
    Demo(demo::DemoArgs),
    /// Reproduce the paper's Section VII offline (torque mode, Table I): CSV, Fig. 1, Fig. 2 and a
    /// summary.
    Paper(paper::PaperArgs),
    /// Check a configuration's gains ((26), (16), (28), stability at its rate) and print the
    /// gain design for its vehicles with its trade-off table; resolves "auto" values.
    Gains(gains::GainsArgs),
    /// Serve the dashboard from a recording (`--record DIR` of `run` or `demo`, or a PX4
    /// flight's tlog) with play, pause, speed and a time slider; read-only: every request
    /// that would change a flight is refused.
    Replay(replay::ReplayArgs),
    /// One vehicle's law as a process next to its autopilot (decentralised mode): one MAVLink
    /// link to its vehicle, its neighbours' law states over Zenoh (peer, or client of a router),
    /// law time from a shared epoch corrected by clock offset estimation. Absent from a build with `--no-default-features` (no Zenoh).
    #[cfg(feature = "zenoh")]
    Agent(agent::AgentArgs),
    /// A Zenoh router for the decentralised mode's agents and station in client mode (what
    /// `zenohd` does, in this process): `gcs router --listen tcp/IP:PORT`. Absent from a build
    /// with `--no-default-features`.
    #[cfg(feature = "zenoh")]
    Router(router::RouterArgs),
}

/// How a flight ended, as the process's exit status.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Exit {
    /// Every vehicle flew and is down.
    Ok = 0,
    /// The service could not start or failed (configuration, sockets, the law).
    Error = 1,
    /// The command line was wrong (clap's own code).
    Usage = 2,
    /// A vehicle was lost, failed, or never flew; every vehicle that flew is down.
    VehicleTrouble = 3,
    /// Not every landing was confirmed (timeout, or a second Ctrl-C).
    LandingIncomplete = 4,
}

/// Parses the command line and runs the subcommand.
pub fn main() -> std::process::ExitCode {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Run(args) => run::main(args),
        Command::Demo(args) => demo::main(args),
        Command::Paper(args) => paper::main(args).map(|()| Exit::Ok),
        Command::Gains(args) => gains::main(args),
        Command::Replay(args) => replay::main(args),
        #[cfg(feature = "zenoh")]
        Command::Agent(args) => agent::main(args),
        #[cfg(feature = "zenoh")]
        Command::Router(args) => router::main(args),
    };
    match result {
        Ok(exit) => std::process::ExitCode::from(exit as u8),
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::ExitCode::from(Exit::Error as u8)
        }
    }
}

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

/// Checks a numeric option's value.
pub fn check(option: &str, x: f64, range: Range) -> anyhow::Result<f64> {
    range
        .check(option, x)
        .map_err(|e| anyhow::anyhow!("{}: {}", e.key, e.reason))
}

/// The longest `--duration-s` accepted, s (about 115 days).
pub const MAX_DURATION_S: f64 = 1e7;
/// Accepted `--duration-s`.
pub const DURATION: Range = Range::above(0.0, MAX_DURATION_S);
/// Accepted `--land-timeout-s`.
pub const LAND_TIMEOUT: Range = Range::above(0.0, 86_400.0);

/// The API options of `run` and `demo`.
#[derive(Debug, Clone, Args)]
pub struct ApiArgs {
    /// Serve the HTTP/WebSocket API and the dashboard on ADDR (IP:PORT); default: the
    /// configuration's `service.api`, else 127.0.0.1:8080. A non-loopback address needs a token.
    #[arg(long, value_name = "ADDR")]
    pub api: Option<SocketAddr>,
    /// No API and no dashboard.
    #[arg(long, conflicts_with = "api")]
    pub no_api: bool,
    /// Require `Authorization: Bearer TOKEN` on every API route but /api/health, the
    /// WebSocket included (overrides `service.api_token_file`).
    #[arg(long, value_name = "TOKEN")]
    pub api_token: Option<String>,
    /// Another name this service is reached by (`gcs.lan`: any port; `gcs.lan:8443`: that
    /// port), accepted in Host and Origin beyond the bound address; repeatable.
    #[arg(long, value_name = "NAME")]
    pub api_allow_host: Vec<String>,
    /// WebSocket clients served at once; the next is refused with 503.
    #[arg(long, value_name = "N", default_value_t = crate::api::WS_MAX_CLIENTS)]
    pub api_ws_max_clients: usize,
    /// Mutating requests (and WebSocket upgrades) a second per client address, on average.
    #[arg(long, value_name = "PER_S", default_value_t = crate::api::RateLimit::default().per_s)]
    pub api_rate_limit: f64,
    /// Mutating requests a client address may send at once before the rate applies.
    #[arg(long, value_name = "N", default_value_t = crate::api::RateLimit::default().burst)]
    pub api_rate_burst: u32,
}

/// Accepted `--api-ws-max-clients`.
pub const API_WS_MAX_CLIENTS: Range = Range::closed(1.0, 100_000.0);
/// Accepted `--api-rate-limit`, requests a second.
pub const API_RATE_LIMIT: Range = Range::above(0.0, 1e6);
/// Accepted `--api-rate-burst`.
pub const API_RATE_BURST: Range = Range::closed(1.0, 1e6);

impl ApiArgs {
    pub fn validate(&self) -> anyhow::Result<()> {
        check(
            "--api-ws-max-clients",
            self.api_ws_max_clients as f64,
            API_WS_MAX_CLIENTS,
        )?;
        check("--api-rate-limit", self.api_rate_limit, API_RATE_LIMIT)?;
        check(
            "--api-rate-burst",
            f64::from(self.api_rate_burst),
            API_RATE_BURST,
        )?;
        Ok(())
    }
}

/// Starts the API as the options and the configuration say; returns where it listens.
pub async fn start_api(service: &Service, args: &ApiArgs) -> anyhow::Result<Option<SocketAddr>> {
    start_api_on(service.handle(), &service.config, args).await
}

/// The same for any [`crate::service::ServiceHandle`] (the central service's or the
/// decentralised fleet's station's, `gcs run` in either mode).
pub async fn start_api_on(
    handle: crate::service::ServiceHandle,
    cfg: &crate::service::Config,
    args: &ApiArgs,
) -> anyhow::Result<Option<SocketAddr>> {
    let addr = match (args.no_api, args.api, cfg.api) {
        (true, _, _) => return Ok(None),
        (_, Some(a), _) => a,
        (_, None, Some(a)) => a,
        (_, None, None) => return Ok(None),
    };
    let token = match (&args.api_token, &cfg.api_token_file) {
        (Some(t), _) => Some(t.clone()),
        (None, Some(path)) => {
            let t = std::fs::read_to_string(path)
                .map_err(|e| anyhow::anyhow!("service.api_token_file {}: {e}", path.display()))?;
            Some(t.trim().to_string())
        }
        (None, None) => None,
    };
    let opts = crate::api::ApiOptions {
        addr,
        token,
        cors_origin: cfg.api_cors_origin.clone(),
        allowed_hosts: args.api_allow_host.clone(),
        ws_max_clients: args.api_ws_max_clients,
        rate_limit: Some(crate::api::RateLimit {
            per_s: args.api_rate_limit,
            burst: args.api_rate_burst,
        }),
    };
    let bound = crate::api::serve(handle, opts).await?;
    Ok(Some(bound))
}

/// Flies until Ctrl-C (or `duration_s`, or a shutdown through the handle), then lands every
/// airborne vehicle before returning how it went; a second Ctrl-C stops waiting for the
/// landings.
pub async fn fly_until_stopped(
    service: Service,
    duration_s: Option<f64>,
    land_timeout_s: f64,
    stats_json: Option<&std::path::Path>,
) -> Exit {
    let started = std::time::Instant::now();
    let handle = service.handle();
    let stop = async {
        match duration_s {
            Some(d) => tokio::time::sleep(Duration::from_secs_f64(d)).await,
            None => std::future::pending::<()>().await,
        }
    };
    tokio::select! {
        _ = tokio::signal::ctrl_c() => tracing::info!("Ctrl-C: landing every vehicle (Ctrl-C again to exit now)"),
        _ = stop => tracing::info!("duration reached: landing every vehicle (Ctrl-C to exit now)"),
        _ = handle.shut_down() => tracing::error!("the service stopped: PX4's offboard-loss failsafe takes over the vehicles"),
    }
    // The flight's figures, before the landing's idle ticks dilute them.
    let summary = service.summary(started.elapsed().as_secs_f64());
    let mut landed = false;
    if !handle.is_shut_down() {
        tokio::select! {
            all = service.land_all(Duration::from_secs_f64(land_timeout_s)) => {
                landed = all;
                if all {
                    tracing::info!("every vehicle is down");
                } else {
                    tracing::warn!("not every vehicle reported landed within {land_timeout_s} s");
                }
            }
            _ = tokio::signal::ctrl_c() => tracing::warn!("second Ctrl-C: exiting without waiting for the landings"),
        }
    }
    let phases = service.phases();
    let trouble = service.shared.fleet.troubled();
    let names: Vec<String> = service
        .config
        .vehicles
        .iter()
        .map(|v| v.name.clone())
        .collect();
    let failures = service
        .shared
        .task_failures
        .load(std::sync::atomic::Ordering::Relaxed);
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
    let exit = if !landed || phases.iter().any(|p| p.airborne_possible()) {
        Exit::LandingIncomplete
    } else if !trouble.is_empty() || failures > 0 || phases.contains(&Phase::Failed) {
        Exit::VehicleTrouble
    } else {
        Exit::Ok
    };
    match exit {
        Exit::Ok => {}
        Exit::LandingIncomplete => {
            let up: Vec<&str> = phases
                .iter()
                .zip(&names)
                .filter(|(p, _)| p.airborne_possible())
                .map(|(_, n)| n.as_str())
                .collect();
            eprintln!(
                "exit {}: landing not confirmed{}",
                exit as u8,
                if up.is_empty() {
                    String::new()
                } else {
                    format!(" for {}", up.join(", "))
                }
            );
        }
        _ => {
            let who: Vec<&str> = trouble.iter().map(|&j| names[j].as_str()).collect();
            eprintln!(
                "exit {}: vehicles lost, failed or never flown: {}{}",
                exit as u8,
                if who.is_empty() {
                    "-".into()
                } else {
                    who.join(", ")
                },
                if failures > 0 {
                    format!("; {failures} service task(s) failed")
                } else {
                    String::new()
                }
            );
        }
    }
    exit
}
