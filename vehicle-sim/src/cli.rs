//! The command line: every option of `vehicle-sim`, turned into a [`SimConfig`].
//!
//! Every number is parsed against its range from `bounds.rs`, so a bad value is refused by the
//! parser with the option's name, the accepted range and the value, before anything runs; the
//! assembled configuration is then checked once more by [`SimConfig::validate`].

use std::net::IpAddr;
use std::path::PathBuf;

use clap::Parser;
use nalgebra::Vector3;

use crate::bounds::{self, Bound};
use crate::config::{SimConfig, TruthLogConfig};
use crate::faults::{parse_vehicle_at, Fault, Impairment, ScheduledFault, VelocityFields};
use crate::scenario::{self, AirframeKind, LocalOrigin, ScenarioKind};

/// `--status-period-s`: 0 means "never", anything else is a period.
const STATUS_PERIOD_OR_ZERO_S: Bound = Bound::closed(0.0, bounds::STATUS_PERIOD_S.max, "s");

fn parse_param(s: &str) -> Result<(String, f64), String> {
    let (name, value) = s
        .split_once('=')
        .ok_or_else(|| format!("expected NAME=VALUE, got {s:?}"))?;
    let value = value
        .trim()
        .parse::<f64>()
        .map_err(|_| format!("parameter {name}: {value:?} is not a number"))?;
    Ok((name.trim().to_string(), value))
}

fn parse_wind(s: &str) -> Result<[f64; 3], String> {
    let parts: Vec<&str> = s.split(',').collect();
    if parts.len() != 3 {
        return Err(format!(
            "expected three comma-separated numbers N,E,D each in {}, got {s:?}",
            bounds::WIND_MPS
        ));
    }
    let mut v = [0.0; 3];
    for (slot, p) in v.iter_mut().zip(parts) {
        *slot = bounds::WIND_MPS.parse(p)?;
    }
    Ok(v)
}

/// Multirotor simulator that speaks MAVLink 2 over UDP the way PX4 SITL does.
///
/// Vehicle i (from 0) is system id 1 + ((B - 1 + i) mod 254) with B = --system-id-base (1 by
/// default: ids 1..254, then 1 again), component 1. Its onboard link sends from
/// 127.0.0.1:(14580+i) to 127.0.0.1:(14540+i) and takes commands on 14580+i; its monitoring link
/// sends from 18570+i to 14550. After the first datagram from a peer, a link answers that peer.
/// The default ports fit ten vehicles; move them with --port-offset or the *-base options.
#[derive(Debug, Parser)]
#[command(name = "vehicle-sim", version, about, long_about)]
pub struct Cli {
    /// Number of vehicles, 1..=65000 [default: 1 for ground/hover, 4 for paper, the file's count
    /// for a file].
    #[arg(long, value_name = "N", value_parser = bounds::VEHICLES.parser::<usize>())]
    pub vehicles: Option<usize>,

    /// ground: disarmed quadrotors on a 3 m grid; hover: quadrotors armed in Hold at 10 m;
    /// paper: the paper's Table I vehicles, frozen in the air until flown in offboard;
    /// FILE.toml: a scenario file (see vehicle-sim/scenarios/example.toml).
    #[arg(
        long,
        default_value = "ground",
        value_name = "ground|hover|paper|FILE.toml"
    )]
    pub scenario: ScenarioKind,

    /// Airframe of the ground and hover scenarios: quad (1.5 kg, on a grid) or px4-sih (PX4
    /// v1.15 SIH's default quadrotor and PX4's rate gains, every vehicle on one spot with one
    /// local origin, as PX4 SIH instances start) [default: quad].
    #[arg(long, value_name = "quad|px4-sih")]
    pub airframe: Option<AirframeKind>,

    /// Physics and controller rate, in [50, 20000].
    #[arg(long, default_value_t = 250.0, value_name = "HZ", value_parser = bounds::PHYSICS_HZ.parser())]
    pub physics_hz: f64,

    /// Simulated seconds per wall second (1 = real time), in [0.01, 1000].
    #[arg(long, default_value_t = 1.0, value_parser = bounds::SPEED.parser())]
    pub speed: f64,

    /// Stop after this much simulated time, in (0, 1e9] [default: run until Ctrl-C].
    #[arg(long, value_name = "S", value_parser = bounds::DURATION_S.parser())]
    pub duration_s: Option<f64>,

    /// Seconds until the vehicles are "ready" (estimator aligned): before, no
    /// ATTITUDE_QUATERNION/ATTITUDE/LOCAL_POSITION_NED/HOME_POSITION, arming and mode changes
    /// refused. In [0, 1e6].
    #[arg(long, default_value_t = 2.0, value_name = "S", value_parser = bounds::READY_DELAY_S.parser())]
    pub ready_delay_s: f64,

    /// Rate of ATTITUDE_QUATERNION, ATTITUDE and LOCAL_POSITION_NED on the onboard link
    /// (0 = off, at most the physics rate).
    #[arg(long, default_value_t = 50.0, value_name = "HZ", value_parser = bounds::RATE_HZ.parser())]
    pub telemetry_hz: f64,

    /// Rate of the same three messages on the monitoring (GCS) link.
    #[arg(long, default_value_t = 10.0, value_name = "HZ", value_parser = bounds::RATE_HZ.parser())]
    pub gcs_telemetry_hz: f64,

    /// Rate of SYS_STATUS on both links.
    #[arg(long, default_value_t = 2.0, value_name = "HZ", value_parser = bounds::RATE_HZ.parser())]
    pub sys_status_hz: f64,

    /// Rate of EXTENDED_SYS_STATE on both links.
    #[arg(long, default_value_t = 1.0, value_name = "HZ", value_parser = bounds::RATE_HZ.parser())]
    pub extended_sys_state_hz: f64,

    /// Rate of HOME_POSITION on both links.
    #[arg(long, default_value_t = 0.5, value_name = "HZ", value_parser = bounds::RATE_HZ.parser())]
    pub home_position_hz: f64,

    /// Pack the messages a link sends in one physics step into one datagram
    /// (PX4 sends one per datagram; this cuts syscalls for large fleets).
    #[arg(long)]
    pub pack_datagrams: bool,

    /// Start every vehicle's streams at the same phase, as PX4 instances started together on
    /// one clock would (default: spread over the period, so that a large fleet does not send
    /// all in one physics step).
    #[arg(long)]
    pub aligned_streams: bool,

    /// Address the vehicles bind.
    #[arg(long, default_value = "127.0.0.1")]
    pub bind_ip: IpAddr,

    /// Address the vehicles send to.
    #[arg(long, default_value = "127.0.0.1")]
    pub remote_ip: IpAddr,

    /// Adds this to every port of the scheme (both links, both ends).
    #[arg(long, default_value_t = 0, value_name = "K", value_parser = bounds::LOCAL_PORT.parser::<u16>())]
    pub port_offset: u16,

    /// Onboard link: vehicle i binds this + i (0 = OS-chosen ports).
    #[arg(long, default_value_t = 14580, value_name = "PORT", value_parser = bounds::LOCAL_PORT.parser::<u16>())]
    pub onboard_local_base: u16,

    /// Onboard link: vehicle i sends to this + i.
    #[arg(long, default_value_t = 14540, value_name = "PORT", value_parser = bounds::REMOTE_PORT.parser::<u16>())]
    pub onboard_remote_base: u16,

    /// Monitoring link: vehicle i binds this + i (0 = OS-chosen ports).
    #[arg(long, default_value_t = 18570, value_name = "PORT", value_parser = bounds::LOCAL_PORT.parser::<u16>())]
    pub gcs_local_base: u16,

    /// Monitoring link: every vehicle sends to this port.
    #[arg(long, default_value_t = 14550, value_name = "PORT", value_parser = bounds::REMOTE_PORT.parser::<u16>())]
    pub gcs_port: u16,

    /// System id of vehicle 0, in 1..=254; vehicle i gets 1 + ((B - 1 + i) mod 254).
    #[arg(long, default_value_t = 1, value_name = "B", value_parser = bounds::SYSTEM_ID_BASE.parser::<u8>())]
    pub system_id_base: u8,

    /// No monitoring link.
    #[arg(long)]
    pub no_gcs_link: bool,

    /// Where each vehicle's local frame starts: its spawn point (PX4 SITL; default for ground,
    /// hover and files) or the common origin (default for paper).
    #[arg(long, value_name = "spawn|common")]
    pub local_origin: Option<LocalOrigin>,

    /// What LOCAL_POSITION_NED's vx, vy, vz carry: real, zero, nan or noise (the truth log
    /// always has the true velocity).
    #[arg(long, default_value = "real", value_name = "real|zero|nan|noise")]
    pub velocity_fields: VelocityFields,

    /// Std of the noise published by --velocity-fields noise, in [0, 1000].
    #[arg(long, default_value_t = 1.0, value_name = "MPS", value_parser = bounds::VELOCITY_NOISE_STD_MPS.parser())]
    pub velocity_noise_std_mps: f64,

    /// Std of the Gaussian noise on LOCAL_POSITION_NED x, y, z, in [0, 1000] (0 = none).
    #[arg(long, default_value_t = 0.0, value_name = "M", value_parser = bounds::POSITION_NOISE_STD_M.parser())]
    pub position_noise_std_m: f64,

    /// A slow error of the published position, north and east, as an autopilot's estimator
    /// wanders from the truth: stationary std in [0, 1000] of a second-order Gauss-Markov process
    /// per axis (0 = none). PX4 v1.15 SIH's EKF2 is like 0.14 m with 1.5 s (docs/px4.md). The
    /// truth log stays exact.
    #[arg(long, default_value_t = 0.0, value_name = "M", value_parser = bounds::POSITION_NOISE_STD_M.parser())]
    pub position_drift_std_m: f64,

    /// The same error, down, in [0, 1000].
    #[arg(long, default_value_t = 0.0, value_name = "M", value_parser = bounds::POSITION_NOISE_STD_M.parser())]
    pub position_drift_down_std_m: f64,

    /// Time constant of each of the drift's two lags, in [0.01, 1e4].
    #[arg(long, default_value_t = 1.5, value_name = "S", value_parser = bounds::DRIFT_TAU_S.parser())]
    pub position_drift_tau_s: f64,

    /// Std of a random rotation applied to the published attitude, in [0, pi] (0 = none).
    #[arg(long, default_value_t = 0.0, value_name = "RAD", value_parser = bounds::ATTITUDE_NOISE_STD_RAD.parser())]
    pub attitude_noise_std_rad: f64,

    /// Std of the Gaussian noise on the published body rates, in [0, 100] (0 = none).
    #[arg(long, default_value_t = 0.0, value_name = "RADPS", value_parser = bounds::RATE_NOISE_STD_RADPS.parser())]
    pub rate_noise_std_radps: f64,

    /// Uplink (to the vehicles): probability a datagram is lost, in [0, 1].
    #[arg(long, default_value_t = 0.0, value_name = "P", value_parser = bounds::PROBABILITY.parser())]
    pub up_loss: f64,
    /// Uplink: fixed latency, in [0, 60].
    #[arg(long, default_value_t = 0.0, value_name = "S", value_parser = bounds::LATENCY_S.parser())]
    pub up_latency_s: f64,
    /// Uplink: extra delay uniform in [0, J) per datagram (may reorder), J in [0, 60].
    #[arg(long, default_value_t = 0.0, value_name = "S", value_parser = bounds::LATENCY_S.parser())]
    pub up_jitter_s: f64,
    /// Uplink: probability a datagram is delivered twice, in [0, 1].
    #[arg(long, default_value_t = 0.0, value_name = "P", value_parser = bounds::PROBABILITY.parser())]
    pub up_duplicate: f64,

    /// Downlink (from the vehicles): probability a datagram is lost, in [0, 1].
    #[arg(long, default_value_t = 0.0, value_name = "P", value_parser = bounds::PROBABILITY.parser())]
    pub down_loss: f64,
    /// Downlink: fixed latency, in [0, 60].
    #[arg(long, default_value_t = 0.0, value_name = "S", value_parser = bounds::LATENCY_S.parser())]
    pub down_latency_s: f64,
    /// Downlink: extra delay uniform in [0, J) per datagram (may reorder), J in [0, 60].
    #[arg(long, default_value_t = 0.0, value_name = "S", value_parser = bounds::LATENCY_S.parser())]
    pub down_jitter_s: f64,
    /// Downlink: probability a datagram is delivered twice, in [0, 1].
    #[arg(long, default_value_t = 0.0, value_name = "P", value_parser = bounds::PROBABILITY.parser())]
    pub down_duplicate: f64,

    /// Cut both links of vehicle K (index from 0) at time T, for D seconds or for good
    /// (repeatable). Example: --link-cut 1@10+5
    #[arg(long, value_name = "K@T[+D]")]
    pub link_cut: Vec<String>,

    /// Vehicle K publishes NaN attitude from T for D seconds (repeatable). Example: --nan-attitude 0@5+2
    #[arg(long, value_name = "K@T+D")]
    pub nan_attitude: Vec<String>,

    /// Mean wind, NED m/s, each in [-100, 100] (acts through each vehicle's linear drag).
    #[arg(long, value_name = "N,E,D", value_parser = parse_wind)]
    pub wind_ned_mps: Option<[f64; 3]>,

    /// Std of the wind gusts per axis, in [0, 100].
    #[arg(long, value_name = "MPS", value_parser = bounds::GUST_STD_MPS.parser())]
    pub gust_std_mps: Option<f64>,

    /// Correlation time of the gusts, in [0.01, 1e4].
    #[arg(long, value_name = "S", value_parser = bounds::GUST_TAU_S.parser())]
    pub gust_tau_s: Option<f64>,

    /// Linear drag of every vehicle, N per m/s of airspeed, in [0, 100] [default: the
    /// airframe's].
    #[arg(long, value_name = "N_PER_MPS", value_parser = bounds::DRAG_N_PER_MPS.parser())]
    pub drag_n_per_mps: Option<f64>,

    /// Write the truth (position, velocity, attitude, rates, thrust, mode, armed) as CSV.
    #[arg(long, value_name = "FILE")]
    pub truth_log: Option<PathBuf>,

    /// Write the truth log every N physics steps, in 1..=1000000.
    #[arg(long, default_value_t = 1, value_name = "N", value_parser = bounds::TRUTH_LOG_EVERY.parser::<u32>())]
    pub truth_log_every: u32,

    /// Print a status line per vehicle this often, in [0, 1e6] (0 = never).
    #[arg(long, default_value_t = 5.0, value_name = "S", value_parser = STATUS_PERIOD_OR_ZERO_S.parser())]
    pub status_period_s: f64,

    /// Status lines name at most this many vehicles, then one summary line (0..=65000).
    #[arg(long, default_value_t = 16, value_name = "N", value_parser = bounds::STATUS_MAX_VEHICLES.parser::<usize>())]
    pub status_max_vehicles: usize,

    /// Set a parameter on every vehicle at start (repeatable), e.g. --param COM_OF_LOSS_T=0.5.
    /// Names: COM_OF_LOSS_T COM_DISARM_LAND COM_DISARM_PRFLT SIM_OBL_HOLD_T MPC_THR_HOVER
    /// MPC_LAND_SPEED MC_ROLL_P MC_PITCH_P MC_YAW_P SIM_MASS SIM_THRUST_MAX SIM_TORQ_MAX_XY
    /// SIM_TORQ_MAX_Z SIM_MOTOR_TAU SIM_DRAG SIM_ANG_DRAG SIM_RATE_P SIM_RATE_I SIM_RATE_D
    /// SIM_RATE_FF SIM_YAWRATE_P SIM_YAWRATE_I MIS_TAKEOFF_ALT MPC_TKO_SPEED MPC_TKO_RAMP_T
    /// COM_SPOOLUP_TIME NAV_MC_ALT_RAD.
    #[arg(long, value_name = "NAME=VALUE", value_parser = parse_param)]
    pub param: Vec<(String, f64)>,

    /// Keep each vehicle's MAVLink 2 signing key and timestamp in DIR, as PX4 keeps them on its
    /// SD card: read at start, written when SETUP_SIGNING sets, changes or clears a key and at
    /// the end of the run. Created (mode 0700) if missing. Without it SETUP_SIGNING is refused
    /// and, unless --signing-key-file is given, nothing is signed.
    #[arg(long, value_name = "DIR")]
    pub signing_key_dir: Option<PathBuf>,

    /// Start every vehicle with this MAVLink 2 signing key (a vehicle whose record in
    /// --signing-key-dir exists keeps that one): 64 hexadecimal digits, 32 raw bytes or PX4's
    /// 40-byte mavlink-signing-key.bin. Refused unless only its owner may read it (chmod 600).
    #[arg(long, value_name = "FILE")]
    pub signing_key_file: Option<PathBuf>,

    /// Seed of every random draw (noise, gusts, impairments), 0..=2^64-1.
    #[arg(long, default_value_t = 1, value_parser = bounds::SEED.parser::<u64>())]
    pub seed: u64,

    /// The ground and hover grids laid out for a fleet of this many vehicles, of which this
    /// process simulates `--vehicles` from index `--grid-first` on (several simulator processes
    /// sharing one fleet's grid, each vehicle where it would be in one process).
    #[arg(long, value_name = "N", value_parser = bounds::VEHICLES.parser::<usize>())]
    pub grid_vehicles: Option<usize>,

    /// With `--grid-vehicles`: the grid index of this process's first vehicle (default 0).
    #[arg(long, default_value_t = 0, value_name = "I", value_parser = bounds::GRID_FIRST.parser::<usize>())]
    pub grid_first: usize,

    /// At the end, print the real-time factor, CPU time, peak memory, the fleet's state and the
    /// link counters.
    #[arg(long)]
    pub report: bool,
}

impl Cli {
    /// `--grid-vehicles`, `--grid-first`: every vehicle's spawn point (height kept) on the grid
    /// of a fleet of `total`.
    fn place_on_grid(&self, cfg: &mut SimConfig, total: usize) -> Result<(), String> {
        if !matches!(self.scenario, ScenarioKind::Ground | ScenarioKind::Hover)
            || self.airframe == Some(AirframeKind::Px4Sih)
        {
            return Err(
                "--grid-vehicles applies to the ground and hover scenarios' grid (not to PX4 \
                 SIH vehicles, which share one home)"
                    .into(),
            );
        }
        let n = cfg.vehicles.len();
        if self.grid_first + n > total {
            return Err(format!(
                "--grid-first {} + --vehicles {n} exceeds --grid-vehicles {total}",
                self.grid_first
            ));
        }
        for (i, v) in cfg.vehicles.iter_mut().enumerate() {
            let g = scenario::grid_position(self.grid_first + i, total, scenario::GRID_SPACING_M);
            v.spawn.p_m.x = g.x;
            v.spawn.p_m.y = g.y;
        }
        Ok(())
    }

    /// The vehicles of the built-in scenarios, with `--airframe`.
    fn builtin_vehicles(&self) -> Result<SimConfig, String> {
        let kind = self.airframe.unwrap_or(AirframeKind::Quad);
        let n = self.vehicles.unwrap_or(1);
        match (&self.scenario, kind) {
            (ScenarioKind::Paper, _) if self.airframe.is_some() => Err(
                "--airframe applies to the ground and hover scenarios; the paper scenario flies \
                 its own airframe"
                    .into(),
            ),
            (ScenarioKind::File(path), _) if self.airframe.is_some() => Err(format!(
                "--airframe applies to the ground and hover scenarios; {} names its airframes \
                 (airframe = \"px4-sih\" in [defaults] or a [[vehicle]])",
                path.display()
            )),
            (ScenarioKind::Ground | ScenarioKind::Hover, AirframeKind::Paper) => Err(
                "--airframe paper has no ground contact: fly it with --scenario paper or a \
                 scenario file (accepted here: quad, px4-sih)"
                    .into(),
            ),
            (ScenarioKind::Ground, kind) => Ok(SimConfig {
                vehicles: scenario::ground_with(n, kind),
                ..SimConfig::default()
            }),
            (ScenarioKind::Hover, kind) => Ok(SimConfig {
                vehicles: scenario::hover_with(n, kind),
                ..SimConfig::default()
            }),
            (ScenarioKind::Paper, _) => SimConfig::paper(self.vehicles.unwrap_or(4)),
            (ScenarioKind::File(path), _) => {
                let cfg = SimConfig::from_file(path)?;
                if let Some(n) = self.vehicles {
                    if n != cfg.vehicles.len() {
                        return Err(format!(
                            "--vehicles {n} but {} has {} vehicles",
                            path.display(),
                            cfg.vehicles.len()
                        ));
                    }
                }
                Ok(cfg)
            }
        }
    }

    /// The configuration these options describe.
    pub fn to_config(&self) -> Result<SimConfig, String> {
        let mut cfg = self.builtin_vehicles()?;
        if cfg.vehicles.is_empty() {
            return Err("--vehicles must be at least 1".into());
        }
        if let Some(total) = self.grid_vehicles {
            self.place_on_grid(&mut cfg, total)?;
        }
        if let Some(o) = self.local_origin {
            scenario::set_local_origin(&mut cfg.vehicles, o);
        }
        if let Some(d) = self.drag_n_per_mps {
            for v in &mut cfg.vehicles {
                v.airframe.drag_n_per_mps = d;
            }
        }
        cfg.physics_hz = self.physics_hz;
        cfg.speed = self.speed;
        cfg.duration_s = self.duration_s;
        cfg.ready_delay_s = self.ready_delay_s;
        cfg.telemetry.onboard_state_hz = self.telemetry_hz;
        cfg.telemetry.gcs_state_hz = self.gcs_telemetry_hz;
        cfg.telemetry.sys_status_hz = self.sys_status_hz;
        cfg.telemetry.extended_sys_state_hz = self.extended_sys_state_hz;
        cfg.telemetry.home_position_hz = self.home_position_hz;
        cfg.pack_datagrams = self.pack_datagrams;
        cfg.aligned_streams = self.aligned_streams;
        cfg.system_id_base = self.system_id_base;

        let k = self.port_offset;
        let shift = |base: u16, what: &str| -> Result<u16, String> {
            if base == 0 {
                return Ok(0);
            }
            base.checked_add(k)
                .ok_or_else(|| format!("{what} {base} + --port-offset {k} is past port 65535"))
        };
        cfg.ports.bind_ip = self.bind_ip;
        cfg.ports.remote_ip = self.remote_ip;
        cfg.ports.onboard_local_base = shift(self.onboard_local_base, "--onboard-local-base")?;
        cfg.ports.onboard_remote_base = shift(self.onboard_remote_base, "--onboard-remote-base")?;
        cfg.ports.gcs_local_base = shift(self.gcs_local_base, "--gcs-local-base")?;
        cfg.ports.gcs_remote_port = shift(self.gcs_port, "--gcs-port")?;
        cfg.ports.gcs_link = !self.no_gcs_link;

        cfg.velocity_fields = self.velocity_fields;
        cfg.noise.velocity_noise_std_mps = self.velocity_noise_std_mps;
        cfg.noise.position_std_m = self.position_noise_std_m;
        cfg.noise.attitude_std_rad = self.attitude_noise_std_rad;
        cfg.noise.position_drift_std_m = self.position_drift_std_m;
        cfg.noise.position_drift_down_std_m = self.position_drift_down_std_m;
        cfg.noise.position_drift_tau_s = self.position_drift_tau_s;
        cfg.noise.rate_std_radps = self.rate_noise_std_radps;
        cfg.uplink = Impairment {
            loss: self.up_loss,
            latency_s: self.up_latency_s,
            jitter_s: self.up_jitter_s,
            duplicate: self.up_duplicate,
        };
        cfg.downlink = Impairment {
            loss: self.down_loss,
            latency_s: self.down_latency_s,
            jitter_s: self.down_jitter_s,
            duplicate: self.down_duplicate,
        };
        if let Some(w) = self.wind_ned_mps {
            cfg.wind.mean_ned_mps = w;
        }
        if let Some(g) = self.gust_std_mps {
            cfg.wind.gust_std_mps = g;
        }
        if let Some(t) = self.gust_tau_s {
            cfg.wind.gust_tau_s = t;
        }
        if !cfg.wind.is_calm()
            && cfg
                .vehicles
                .iter()
                .all(|v| v.airframe.drag_n_per_mps == 0.0)
        {
            return Err(
                "wind needs drag to act: every vehicle has drag 0 (set --drag-n-per-mps)".into(),
            );
        }
        for s in &self.link_cut {
            let (vehicle, at_s, duration_s) =
                parse_vehicle_at(s).map_err(|e| format!("--link-cut: {e}"))?;
            cfg.faults.push(ScheduledFault {
                at_s,
                fault: Fault::LinkCut {
                    vehicle,
                    duration_s,
                },
            });
        }
        for s in &self.nan_attitude {
            let (vehicle, at_s, duration_s) =
                parse_vehicle_at(s).map_err(|e| format!("--nan-attitude: {e}"))?;
            let duration_s = duration_s.ok_or("--nan-attitude needs a duration: K@T+D")?;
            cfg.faults.push(ScheduledFault {
                at_s,
                fault: Fault::NanAttitude {
                    vehicle,
                    duration_s,
                },
            });
        }
        cfg.truth_log = self.truth_log.as_ref().map(|path| TruthLogConfig {
            path: path.clone(),
            every_steps: self.truth_log_every,
        });
        cfg.status_period_s = (self.status_period_s > 0.0).then_some(self.status_period_s);
        cfg.status_max_vehicles = self.status_max_vehicles;
        cfg.params = self.param.clone();
        cfg.seed = self.seed;
        cfg.signing.key_dir = self.signing_key_dir.clone();
        cfg.signing.key_file = self.signing_key_file.clone();
        for f in &cfg.faults {
            f.validate(cfg.vehicles.len()).map_err(|e| {
                let option = match f.fault {
                    Fault::NanAttitude { .. } => "--nan-attitude",
                    _ => "--link-cut",
                };
                format!("{option}: {e}")
            })?;
        }
        cfg.validate()?;
        Ok(cfg)
    }
}

/// The origin of vehicle `i`'s local frame, for the start banner.
pub fn origin_text(o: &Vector3<f64>) -> String {
    format!("({:.1}, {:.1}, {:.1})", o.x, o.y, o.z)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cli(args: &[&str]) -> Cli {
        let mut full = vec!["vehicle-sim"];
        full.extend_from_slice(args);
        Cli::try_parse_from(full).unwrap()
    }

    #[test]
    fn two_processes_on_one_grid_place_each_vehicle_where_one_process_would() {
        let one = cli(&["--scenario", "hover", "--vehicles", "10"])
            .to_config()
            .unwrap();
        let first = cli(&[
            "--scenario",
            "hover",
            "--vehicles",
            "6",
            "--grid-vehicles",
            "10",
        ])
        .to_config()
        .unwrap();
        let rest = cli(&[
            "--scenario",
            "hover",
            "--vehicles",
            "4",
            "--grid-vehicles",
            "10",
            "--grid-first",
            "6",
        ])
        .to_config()
        .unwrap();
        let split: Vec<_> = first.vehicles.iter().chain(&rest.vehicles).collect();
        assert_eq!(split.len(), 10);
        for (a, b) in one.vehicles.iter().zip(split) {
            assert_eq!(a.spawn.p_m, b.spawn.p_m);
        }
        for bad in [
            &[
                "--scenario",
                "hover",
                "--vehicles",
                "4",
                "--grid-vehicles",
                "10",
                "--grid-first",
                "7",
            ][..],
            &["--scenario", "paper", "--grid-vehicles", "10"][..],
        ] {
            assert!(cli(bad).to_config().is_err(), "{bad:?} was accepted");
        }
    }

    #[test]
    fn aligned_streams_is_off_unless_asked_for() {
        assert!(
            !cli(&["--scenario", "hover"])
                .to_config()
                .unwrap()
                .aligned_streams
        );
        assert!(
            cli(&["--scenario", "hover", "--aligned-streams"])
                .to_config()
                .unwrap()
                .aligned_streams
        );
    }

    #[test]
    fn defaults_give_one_ground_vehicle_on_px4_ports() {
        let c = cli(&[]).to_config().unwrap();
        assert_eq!(c.vehicles.len(), 1);
        assert_eq!(c.ports.onboard_local_base, 14580);
        assert_eq!(c.physics_hz, 250.0);
        assert_eq!(c.status_period_s, Some(5.0));
    }

    #[test]
    fn paper_defaults_to_four_and_refuses_five() {
        assert_eq!(
            cli(&["--scenario", "paper"])
                .to_config()
                .unwrap()
                .vehicles
                .len(),
            4
        );
        assert!(cli(&["--scenario", "paper", "--vehicles", "5"])
            .to_config()
            .is_err());
    }

    #[test]
    fn eleven_vehicles_need_moved_ports() {
        let e = cli(&["--vehicles", "11"]).to_config().unwrap_err();
        assert!(e.contains("overlap"), "{e}");
        let ok = cli(&["--vehicles", "11", "--onboard-remote-base", "24540"]).to_config();
        assert!(ok.is_ok(), "{ok:?}");
    }

    #[test]
    fn faults_and_params_parse() {
        let c = cli(&[
            "--vehicles",
            "2",
            "--link-cut",
            "1@3+2",
            "--nan-attitude",
            "0@1+0.5",
            "--param",
            "COM_OF_LOSS_T=0.5",
            "--port-offset",
            "1000",
        ])
        .to_config()
        .unwrap();
        assert_eq!(c.faults.len(), 2);
        assert_eq!(c.params, vec![("COM_OF_LOSS_T".to_string(), 0.5)]);
        assert_eq!(c.ports.gcs_remote_port, 15550);
        assert!(cli(&["--param", "NOPE=1"]).to_config().is_err());
        assert!(cli(&["--link-cut", "3@1"]).to_config().is_err());
    }

    #[test]
    fn airframe_px4_sih_with_four_vehicles_is_the_shipped_four_instance_scenario() {
        let from_option = cli(&["--airframe", "px4-sih", "--vehicles", "4"])
            .to_config()
            .unwrap();
        let file = concat!(env!("CARGO_MANIFEST_DIR"), "/scenarios/px4-sih-4.toml");
        let from_file = cli(&["--scenario", file]).to_config().unwrap();
        assert_eq!(from_option, from_file);
        assert_eq!(from_option.vehicles.len(), 4);
        let first = &from_option.vehicles[0];
        assert_eq!(first.airframe, crate::px4_sih::airframe());
        assert_eq!(first.rate_gains, crate::px4_sih::rate_gains());
        assert!(
            from_option
                .vehicles
                .iter()
                .all(|v| v.spawn.p_m == first.spawn.p_m && v.origin_ned_m == first.origin_ned_m),
            "one spawn point, one local origin"
        );
    }

    #[test]
    fn airframe_is_refused_where_the_scenario_fixes_it() {
        for args in [
            &["--scenario", "paper", "--airframe", "px4-sih"][..],
            &["--airframe", "paper"][..],
        ] {
            let e = cli(args).to_config().unwrap_err();
            assert!(e.contains("--airframe"), "{args:?}: {e}");
        }
        let e = Cli::try_parse_from(["vehicle-sim", "--airframe", "iris"]).unwrap_err();
        assert!(e.to_string().contains("px4-sih"), "{e}");
    }

    #[test]
    fn system_id_base_sets_the_ids_and_0_or_255_are_refused_by_the_parser() {
        let c = cli(&["--system-id-base", "254", "--vehicles", "2"])
            .to_config()
            .unwrap();
        assert_eq!((c.system_id(0), c.system_id(1)), (254, 1));
        for bad in ["0", "255", "-1", "1.5"] {
            let arg = format!("--system-id-base={bad}");
            let e = Cli::try_parse_from(["vehicle-sim", arg.as_str()]).unwrap_err();
            let text = e.to_string();
            assert!(
                text.contains("--system-id-base") && text.contains("1..=254"),
                "{bad}: {text}"
            );
        }
    }

    #[test]
    fn a_negative_status_period_is_refused_not_taken_for_never() {
        let e = Cli::try_parse_from(["vehicle-sim", "--status-period-s=-1"]).unwrap_err();
        assert!(e.to_string().contains("--status-period-s"), "{e}");
        assert_eq!(
            cli(&["--status-period-s", "0"])
                .to_config()
                .unwrap()
                .status_period_s,
            None
        );
    }
}
