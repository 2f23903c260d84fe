//! `gcs replay DIR`: the dashboard and the API served from a recording that `gcs run` or
//! `gcs demo` made with `--record DIR` (or any tlog of PX4 flights, with or without law.csv),
//! with play, pause, speed and a time slider; read-only.

use std::net::SocketAddr;
use std::path::PathBuf;

use anyhow::Context;
use clap::Args;

use super::{check, Exit};
use crate::replay::player::{MAX_SPEED, MIN_SPEED};
use crate::replay::recording::Recording;
use crate::replay::Replay;
use crate::service::config::Range;
use crate::service::Config;

/// Options of `gcs replay`.
#[derive(Debug, Args)]
pub struct ReplayArgs {
    /// The recording: a directory holding flight.tlog (MAVLink 1/2 records, each after its
    /// 64-bit big-endian µs timestamp) and, if there, law.csv (the law's views stay empty
    /// without it; positions and attitudes still play).
    #[arg(value_name = "DIR")]
    pub dir: PathBuf,
    /// The flight's configuration: vehicle names by system id, their origins (positions are
    /// shown in the common frame, local + origin), the graph, reference and gains. Without it:
    /// names from law.csv, else sys<ID>; origins 0; every pair of vehicles in law.csv an edge.
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// Serve the API and the dashboard on ADDR (IP:PORT). A non-loopback address needs a token.
    #[arg(long, value_name = "ADDR", default_value = crate::service::config::DEFAULT_API)]
    pub api: SocketAddr,
    /// Require `Authorization: Bearer TOKEN` on every API route but /api/health.
    #[arg(long, value_name = "TOKEN")]
    pub api_token: Option<String>,
    /// Another name this service is reached by, accepted in Host and Origin; repeatable.
    #[arg(long, value_name = "NAME")]
    pub api_allow_host: Vec<String>,
    /// Playback speed, times real time, in [0.01, 100].
    #[arg(long, default_value_t = 1.0, value_name = "X")]
    pub speed: f64,
    /// Start paused at the beginning (play from the dashboard or PUT /api/replay).
    #[arg(long)]
    pub paused: bool,
}

impl ReplayArgs {
    /// The numbers' bounds, before anything is read.
    pub fn validate(&self) -> anyhow::Result<()> {
        check("--speed", self.speed, Range::closed(MIN_SPEED, MAX_SPEED))?;
        Ok(())
    }
}

pub fn main(args: ReplayArgs) -> anyhow::Result<Exit> {
    super::init_tracing();
    args.validate()?;
    crate::api::check_exposure(Some(args.api), args.api_token.is_some())?;
    let config = match &args.config {
        Some(p) => Some(Config::load(p).map_err(|e| anyhow::anyhow!("{}: {e}", p.display()))?),
        None => None,
    };
    let recording = Recording::load(&args.dir, config.as_ref())?;
    let r = &recording.report;
    println!(
        "recording: {} ({:.1} s, {} records; {} unknown frames, {} bytes skipped, {} cut off)",
        args.dir.display(),
        recording.duration_us as f64 / 1e6,
        r.tlog.records,
        r.tlog.unknown_frames,
        r.tlog.garbage_bytes,
        r.tlog.truncated_bytes
    );
    for t in &recording.tracks {
        println!(
            "vehicle:   {} (system id {}): {} positions, {} law rows",
            t.name,
            t.system_id,
            t.positions.len(),
            t.law.len()
        );
    }
    if let Some(l) = &r.law {
        println!(
            "law.csv:   {} rows, {} unreadable, {} placed on the tlog's clock",
            l.rows, l.bad_rows, r.law_rows_placed
        );
    }
    if let Some(note) = &r.law_note {
        println!("note:      {note}");
    }
    let ws_rate_hz = config.as_ref().map_or(20.0, |c| c.ws_rate_hz);
    let rt = tokio::runtime::Runtime::new().context("starting the async runtime")?;
    rt.block_on(async move {
        let (_replay, handle) =
            Replay::start(recording, config, args.speed, args.paused, ws_rate_hz);
        let opts = crate::api::ApiOptions {
            addr: args.api,
            token: args.api_token.clone(),
            allowed_hosts: args.api_allow_host.clone(),
            ..crate::api::ApiOptions::default()
        };
        let bound = crate::api::serve(handle.clone(), opts).await?;
        println!("dashboard: http://{bound}/  (a replay: nothing can be changed but the playback)");
        println!("stop:      Ctrl-C");
        tokio::signal::ctrl_c().await.ok();
        handle.shutdown();
        Ok(Exit::Ok)
    })
}
