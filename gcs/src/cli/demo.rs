//! `gcs demo`: the bundled simulator and the service in one process, nothing to edit. The paper
//! scenario flies Table I's square from the paper's initial states; the ground scenario takes off
//! four quadrotors from a grid, climbs them in formation and holds.

use std::path::PathBuf;
use std::time::Duration;

use anyhow::Context;
use clap::{Args, ValueEnum};
use vehicle_sim::{SimConfig, Simulator};

use crate::law::ReferenceKind;
use crate::service::{Config, Service, ServiceOptions};

const DEMO_CONFIG: &str = include_str!("../../../config/demo.toml");

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum DemoScenario {
    /// Table I's four vehicles at the paper's initial positions and velocities, v_d of the paper.
    Paper,
    /// Four 1.5 kg quadrotors on the ground: climb at 1 m/s for 10 s in a square, then hold.
    Ground,
}

/// Options of `gcs demo`.
#[derive(Debug, Args)]
pub struct DemoArgs {
    #[arg(long, value_enum, default_value_t = DemoScenario::Paper)]
    pub scenario: DemoScenario,
    /// Record flight.tlog and law.csv into DIR.
    #[arg(long, value_name = "DIR")]
    pub record: Option<PathBuf>,
    /// Land and exit after this many seconds (default: fly until Ctrl-C).
    #[arg(long, value_name = "S")]
    pub duration_s: Option<f64>,
}

/// The paper scenario gets a ground 10 m below the origin so that a landing ends.
const PAPER_GROUND_Z_M: f64 = 10.0;
const CLIMB_S: f64 = 10.0;

fn ground_config(sim: &vehicle_sim::SimHandle) -> anyhow::Result<Config> {
    let mut text = DEMO_CONFIG
        .replace("mass_kg = 3.0", "mass_kg = 1.5")
        .replace("thrust_max_n = 64.0", "thrust_max_n = 30.0")
        .replace("inertia_kgm2 = [0.13, 0.13, 0.04]", "inertia_kgm2 = [0.029, 0.029, 0.055]")
        .replace("g_mps2 = 9.8", "g_mps2 = 9.81")
        .replace(
            "kind = \"paper_sinusoid\"   # v_d(t) = (sin 0.1t, 0.5 cos 0.1t, -1), t from engagement",
            "kind = \"constant\"\nvelocity_mps = [0.0, 0.0, -1.0]",
        );
    for (i, e) in sim.endpoints().iter().enumerate() {
        let o = e.origin_ned_m;
        text = text.replacen(
            "origin_ned_m = [0.0, 0.0, 0.0]",
            &format!("origin_ned_m = [{:.6}, {:.6}, {:.6}]", o.x, o.y, o.z),
            1,
        );
        anyhow::ensure!(e.index == i, "simulator endpoints out of order");
    }
    Config::parse(&text).map_err(|e| anyhow::anyhow!("built-in ground demo config: {e}"))
}

pub fn main(args: DemoArgs) -> anyhow::Result<()> {
    super::init_tracing();
    let mut sim_cfg = match args.scenario {
        DemoScenario::Paper => SimConfig::paper(4).map_err(|e| anyhow::anyhow!(e))?,
        DemoScenario::Ground => SimConfig::ground(4),
    };
    if args.scenario == DemoScenario::Paper {
        for v in &mut sim_cfg.vehicles {
            v.airframe.ground_z_m = Some(PAPER_GROUND_Z_M);
        }
    }
    sim_cfg.status_period_s = None;
    let sim = Simulator::spawn(sim_cfg).context(
        "starting the bundled simulator (are PX4's ports 14540-14543 / 14580-14583 free?)",
    )?;
    let config = match args.scenario {
        DemoScenario::Paper => {
            Config::parse(DEMO_CONFIG).map_err(|e| anyhow::anyhow!("built-in demo config: {e}"))?
        }
        DemoScenario::Ground => ground_config(&sim)?,
    };
    super::run::print_gain_report(&config);
    println!(
        "simulator: {} vehicles; each sends MAVLink to the service on 127.0.0.1:14540+i",
        sim.endpoints().len()
    );
    if let Some(g) = sim.endpoints().first().and_then(|e| e.gcs_remote) {
        println!("monitor:   every vehicle is also on udp {g} (MAVProxy: mavproxy.py --master=udpin:{g})");
    }
    if let Some(dir) = &args.record {
        println!("recording: {}", dir.display());
    }
    println!("stop:      Ctrl-C lands every vehicle first");
    let rt = tokio::runtime::Runtime::new().context("starting the async runtime")?;
    let scenario = args.scenario;
    rt.block_on(async move {
        let opts = ServiceOptions {
            record_dir: args.record.clone(),
            ..ServiceOptions::default()
        };
        let service = Service::start(config, opts).await?;
        if scenario == DemoScenario::Ground {
            hold_after_climb(&service).await;
        }
        super::fly_until_stopped(service, args.duration_s, 180.0, None).await;
        Ok::<_, anyhow::Error>(())
    })?;
    let report = sim.stop().map_err(|e| anyhow::anyhow!("simulator: {e}"))?;
    println!("{report}");
    Ok(())
}

/// Waits for the formation to engage, lets it climb, then blends the reference to hold.
async fn hold_after_climb(service: &Service) {
    let svc_view = || service.view();
    let climb = async {
        while svc_view().t_law_s.is_none_or(|t| t < CLIMB_S) {
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
    };
    tokio::select! {
        _ = climb => {}
        _ = tokio::signal::ctrl_c() => return,
    }
    match service.set_reference(ReferenceKind::Hold, None).await {
        Ok(Ok(d)) => tracing::info!("climb done: blending v_d to hold over {d:.1} s"),
        Ok(Err(e)) => tracing::warn!("hold refused: {e}"),
        Err(e) => tracing::warn!("{e}"),
    }
}
