//! In-process flights for the integration tests.
//!
//! - [`start`]: the service and `vehicle-sim` over UDP loopback on OS-chosen ports, paced by
//!   the wall clock (tests run in parallel without colliding).
//! - [`lockstep`]: the service's control tick and receive path driven in lockstep with
//!   `vehicle_sim::Lockstep`, no sockets and no clock: deterministic, and faster than real time.

#![allow(dead_code)]

pub mod lockstep;

use std::net::SocketAddr;
use std::time::{Duration, Instant};

use gcs::service::fleet::Phase;
use gcs::service::{Config, Service, ServiceHandle, ServiceOptions};
use nalgebra::Vector3;
use vehicle_sim::{PortScheme, SimConfig, SimHandle, Simulator, VehicleTruth};

pub const DEMO: &str = include_str!("../../../config/demo.toml");

/// The demo configuration with every link on an OS-chosen port and no API.
pub fn demo_config_ephemeral() -> Config {
    let mut text = DEMO.to_string();
    for i in 0..4 {
        text = text.replace(
            &format!("udpin:127.0.0.1:{}", 14540 + i),
            "udpin:127.0.0.1:0",
        );
    }
    let mut cfg = Config::parse(&text).expect("demo config");
    cfg.api = None;
    cfg
}

pub struct Flight {
    pub service: Service,
    pub handle: ServiceHandle,
    pub sim: SimHandle,
    /// Wall time at which every vehicle was in the law.
    pub engaged_at: Instant,
}

/// Starts the service on `config`, then the paper scenario's simulator sending to the service's
/// ports, and waits until every vehicle flies in the law and has been stepped once.
pub async fn start(config: Config, sim_cfg: impl FnOnce(&mut SimConfig)) -> Flight {
    let n = config.vehicles.len();
    let mut cfg = SimConfig::paper(n).expect("paper scenario");
    cfg.ready_delay_s = 0.5;
    sim_cfg(&mut cfg);
    start_with(config, cfg, Duration::from_secs(40)).await
}

/// The same with any simulator configuration (its ports are replaced by the service's);
/// `engage_within` bounds the wait for every vehicle to fly (a takeoff takes about 10 s).
pub async fn start_with(config: Config, mut cfg: SimConfig, engage_within: Duration) -> Flight {
    let opts = ServiceOptions {
        status_lines: false,
        ..ServiceOptions::default()
    };
    let service = Service::start(config, opts).await.expect("service starts");
    let remotes: Vec<SocketAddr> = service
        .links
        .iter()
        .map(|l| l.local_addr().unwrap())
        .collect();
    cfg.ports = PortScheme {
        onboard_remotes: Some(remotes),
        ..PortScheme::ephemeral(0)
    };
    cfg.status_period_s = None;
    let sim = Simulator::spawn(cfg).expect("simulator starts");
    let until = Instant::now() + engage_within;
    loop {
        // Flying, and stepped once since the engagement (the snapshot then has every figure).
        let snap = service.handle().snapshot();
        if service.phases().iter().all(|p| *p == Phase::Flying)
            && snap.vehicles.iter().all(|v| v.v_est_mps.is_some())
        {
            break;
        }
        assert!(
            Instant::now() < until,
            "not every vehicle engaged in {engage_within:?}: {:?}\nevents: {:#?}",
            service.phases(),
            service.shared.events.history()
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    Flight {
        handle: service.handle(),
        service,
        sim,
        engaged_at: Instant::now(),
    }
}

/// A truth sample with the service's law time and reference at (nearly) the same instant.
#[derive(Debug, Clone)]
pub struct Sample {
    pub t_law_s: f64,
    pub v_d: Vector3<f64>,
    /// The offsets `δ_j(t)` the law flew at that instant.
    pub offsets: Vec<Vector3<f64>>,
    pub truth: Vec<VehicleTruth>,
}

impl Flight {
    /// Samples truth every `every` until the law has run `t_law_s`.
    pub async fn record_until(&self, t_law_s: f64, every: Duration) -> Vec<Sample> {
        let mut out = Vec::new();
        loop {
            let v = self.handle.snapshot();
            let truth = self.sim.truth();
            let t = v.t_law_s.unwrap_or(0.0);
            out.push(Sample {
                t_law_s: t,
                v_d: Vector3::from(v.v_d_mps),
                offsets: v
                    .vehicles
                    .iter()
                    .map(|x| Vector3::from(x.offset_m))
                    .collect(),
                truth,
            });
            if t >= t_law_s {
                return out;
            }
            tokio::time::sleep(every).await;
        }
    }
}

/// `max ‖p_j − p_k − (δ_j − δ_k)‖` over the given vehicles (all pairs), from truth, against the
/// offsets flown at that instant.
pub fn formation_error(s: &Sample, among: &[usize]) -> f64 {
    let mut worst: f64 = 0.0;
    for &j in among {
        for &k in among {
            let d = s.truth[j].p_ned_m - s.truth[k].p_ned_m - (s.offsets[j] - s.offsets[k]);
            worst = worst.max(d.norm());
        }
    }
    worst
}

/// `max_j ‖v_j − v_d‖` over the given vehicles, from truth.
pub fn velocity_error(s: &Sample, among: &[usize]) -> f64 {
    among
        .iter()
        .map(|&j| (s.truth[j].v_ned_mps - s.v_d).norm())
        .fold(0.0, f64::max)
}
