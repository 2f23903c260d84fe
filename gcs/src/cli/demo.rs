//! `gcs demo`: the bundled simulator and the service in one process, with the dashboard, nothing
//! to edit. The paper scenario flies Table I's square from the paper's initial states for the
//! paper's 60 s, then blends the reference to hold so that the fleet hovers in formation and
//! waits for changes from the dashboard; the ground scenario takes off four quadrotors from a
//! grid, climbs them in formation and holds.

use std::path::PathBuf;

use anyhow::Context;
use clap::{Args, ValueEnum};
use nalgebra::{Matrix3, Vector3};
use vehicle_sim::{PortScheme, SimConfig, Simulator};

use super::{check, ApiArgs, Exit, DURATION};
use crate::law::{DisturbanceModel, ObserverConfig, ReferenceKind};
use crate::service::auto::{self, DesignState};
use crate::service::config::{LinkAddress, Range};
use crate::service::handle::ReferenceRequest;
use crate::service::{Config, Service, ServiceHandle, ServiceOptions};

const DEMO_CONFIG: &str = include_str!("../../../config/demo.toml");

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum DemoScenario {
    /// Table I's four vehicles at the paper's initial positions and velocities, v_d of the paper
    /// for 60 s, then hold.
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
    /// Land and exit after this many seconds, in (0, 1e7] (default: fly until Ctrl-C).
    #[arg(long, value_name = "S")]
    pub duration_s: Option<f64>,
    /// Move every MAVLink port by K (vehicles on 14540+K+i, monitoring on 14550+K), so that a
    /// demo can run beside PX4 SITL or another demo; in [0, 40000].
    #[arg(long, default_value_t = 0, value_name = "K")]
    pub port_offset: u32,
    /// When to blend the reference to hold, s of law time (paper: 60, ground: 10), in
    /// (0, 1e7].
    #[arg(long, value_name = "S")]
    pub hold_after_s: Option<f64>,
    #[command(flatten)]
    pub api: ApiArgs,
}

impl DemoArgs {
    /// Range-checks every number before anything starts.
    pub fn validate(&self) -> anyhow::Result<()> {
        if let Some(d) = self.duration_s {
            check("--duration-s", d, DURATION)?;
        }
        if let Some(h) = self.hold_after_s {
            check("--hold-after-s", h, DURATION)?;
        }
        check(
            "--port-offset",
            self.port_offset as f64,
            Range::closed(0.0, MAX_PORT_OFFSET as f64),
        )?;
        self.api.validate()?;
        Ok(())
    }
}

/// Keeps 14540+K+i, 14580+K+i and 18570+K+i below 65536 for the four vehicles.
const MAX_PORT_OFFSET: u32 = 40_000;

/// The paper scenario gets a ground 10 m below the origin so that a landing ends.
const PAPER_GROUND_Z_M: f64 = 10.0;
const PAPER_HOLD_AFTER_S: f64 = 60.0;
const GROUND_HOLD_AFTER_S: f64 = 10.0;
/// The disturbance the ground scenario's gains are designed for, m/s²: the quadrotor's drag
/// (1 N/(m/s) per kg) at its 1 m/s climb.
const GROUND_EXPECTED_MPS2: f64 = 1.0;

/// The demo configuration with every link moved by `offset`.
fn paper_config(offset: u32) -> anyhow::Result<Config> {
    let mut cfg =
        Config::parse(DEMO_CONFIG).map_err(|e| anyhow::anyhow!("built-in demo config: {e}"))?;
    for v in &mut cfg.vehicles {
        if let LinkAddress::UdpIn(a) = &mut v.address {
            a.set_port((u32::from(a.port()) + offset) as u16);
        }
    }
    Ok(cfg)
}

/// The ground scenario: the paper's graph and offsets on vehicle-sim's 1.5 kg quadrotors, each
/// in its own local frame at its spawn point (`origins_ned_m`, the simulator's), climbing at
/// 1 m/s. Built from the parsed demo configuration, so a change of the file's comments or layout
/// cannot break it silently.
pub fn ground_config(offset: u32, origins_ned_m: &[Vector3<f64>]) -> anyhow::Result<Config> {
    let mut cfg = paper_config(offset)?;
    let airframe = vehicle_sim::Airframe::quad();
    let p = &airframe.params;
    cfg.gains.g_mps2 = p.gravity_mps2;
    anyhow::ensure!(
        origins_ned_m.len() == cfg.vehicles.len(),
        "the simulator has {} vehicles, the demo configuration {}",
        origins_ned_m.len(),
        cfg.vehicles.len()
    );
    for (v, origin) in cfg.vehicles.iter_mut().zip(origins_ned_m) {
        v.mass_kg = p.mass_kg;
        v.thrust_max_n = p.thrust_max_n;
        v.inertia_kgm2 = Matrix3::from_diagonal(&Vector3::new(
            p.inertia_kgm2[(0, 0)],
            p.inertia_kgm2[(1, 1)],
            p.inertia_kgm2[(2, 2)],
        ));
        v.origin_ned_m = *origin;
    }
    cfg.reference = ReferenceKind::Constant {
        velocity_mps: [0.0, 0.0, -1.0],
    };
    // The quadrotors have drag: without integral action the paper's law would climb at half
    // of v_d (docs/disturbance.md), so the demo flies with the disturbance estimate, its gains
    // designed for the quadrotor as "auto" would (docs/disturbance.md §7).
    cfg.observer = Some(ObserverConfig {
        bandwidth_radps: 1.0,
        max_mps2: 0.0,
        model: DisturbanceModel::Ramp,
        rate_feedforward: false,
    });
    cfg.design = DesignState {
        k_theta: true,
        max_mps2: true,
        model: true,
        bandwidth_radps: true,
        accel_margin: cfg.accel_margin,
        expected_mps2: Some(GROUND_EXPECTED_MPS2),
        ..DesignState::default()
    };
    auto::redesign(&mut cfg).map_err(|e| anyhow::anyhow!("built-in ground demo config: {e}"))?;
    cfg.check_derived()
        .map_err(|e| anyhow::anyhow!("built-in ground demo config: {e}"))?;
    Ok(cfg)
}

pub fn main(args: DemoArgs) -> anyhow::Result<Exit> {
    super::init_tracing();
    args.validate()?;
    crate::api::check_exposure(
        if args.api.no_api {
            None
        } else {
            args.api
                .api
                .or(Some(crate::service::config::DEFAULT_API.parse()?))
        },
        args.api.api_token.is_some(),
    )?;
    let mut sim_cfg = match args.scenario {
        DemoScenario::Paper => SimConfig::paper(4).map_err(|e| anyhow::anyhow!(e))?,
        DemoScenario::Ground => SimConfig::ground(4),
    };
    if args.scenario == DemoScenario::Paper {
        for v in &mut sim_cfg.vehicles {
            v.airframe.ground_z_m = Some(PAPER_GROUND_Z_M);
        }
    }
    sim_cfg.ports = PortScheme::with_offset(args.port_offset as u16);
    sim_cfg.status_period_s = None;
    let sim = Simulator::spawn(sim_cfg).with_context(|| {
        let b = 14540 + args.port_offset;
        format!(
            "starting the bundled simulator (are ports {b}-{} and {}-{} free? --port-offset moves them)",
            b + 3,
            b + 40,
            b + 43
        )
    })?;
    let config = match args.scenario {
        DemoScenario::Paper => paper_config(args.port_offset)?,
        DemoScenario::Ground => {
            let origins: Vec<Vector3<f64>> =
                sim.endpoints().iter().map(|e| e.origin_ned_m).collect();
            ground_config(args.port_offset, &origins)?
        }
    };
    let mut config = config;
    if let Some(e) = crate::service::auto::fill_trade_off(&mut config) {
        tracing::warn!("gain design: {e} (the configuration flies as written)");
    }
    super::run::print_gain_report(&config);
    let hold_after_s = args.hold_after_s.unwrap_or(match args.scenario {
        DemoScenario::Paper => PAPER_HOLD_AFTER_S,
        DemoScenario::Ground => GROUND_HOLD_AFTER_S,
    });
    let rt = tokio::runtime::Runtime::new().context("starting the async runtime")?;
    let exit = rt.block_on(async {
        let opts = ServiceOptions {
            record_dir: args.record.clone(),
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
        println!(
            "simulator: {} vehicles; each sends MAVLink to the service on 127.0.0.1:{}+i",
            sim.endpoints().len(),
            14540 + args.port_offset
        );
        if let Some(g) = sim.endpoints().first().and_then(|e| e.gcs_remote) {
            println!("monitor:   every vehicle is also on udp {g} (MAVProxy: mavproxy.py --master=udpin:{g})");
        }
        match api {
            Some(a) => println!("dashboard: http://{a}/  (API: http://{a}/api/state)"),
            None => println!("dashboard: off (--no-api)"),
        }
        if let Some(dir) = &args.record {
            println!("recording: {}", dir.display());
        }
        println!(
            "plan:      the reference blends to hold after {hold_after_s:.0} s of formation flight; \
             the fleet then hovers and waits for changes from the dashboard"
        );
        println!("stop:      Ctrl-C lands every vehicle first");
        tokio::spawn(hold_after(service.handle(), hold_after_s));
        Ok::<_, anyhow::Error>(super::fly_until_stopped(service, args.duration_s, 180.0, None).await)
    })?;
    let report = sim.stop().map_err(|e| anyhow::anyhow!("simulator: {e}"))?;
    println!("{report}");
    Ok(exit)
}

/// Waits until the formation has flown `after_s` of law time, then blends the reference to hold.
async fn hold_after(handle: ServiceHandle, after_s: f64) {
    let mut rx = handle.subscribe_snapshots();
    loop {
        if rx.borrow().t_law_s.is_some_and(|t| t >= after_s) {
            break;
        }
        if rx.changed().await.is_err() {
            return;
        }
    }
    let req = ReferenceRequest {
        reference: ReferenceKind::Hold,
        transition_s: None,
    };
    match handle.set_reference(req).await {
        Ok(a) => tracing::info!(
            "demo: {after_s:.0} s of formation flight done: blending v_d to hold over {:.1} s; the fleet will hover in formation",
            a.transition_s
        ),
        Err(e) => tracing::warn!("demo: the blend to hold was refused: {e}"),
    }
}
