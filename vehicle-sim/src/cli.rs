//! The command line: every option of `vehicle-sim`, turned into a [`SimConfig`].

use std::net::IpAddr;
use std::path::PathBuf;

use clap::Parser;
use nalgebra::Vector3;

use crate::config::{SimConfig, TruthLogConfig};
use crate::faults::{parse_vehicle_at, Fault, Impairment, ScheduledFault, VelocityFields};
use crate::scenario::{self, LocalOrigin, ScenarioKind};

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

fn parse_vec3(s: &str) -> Result<[f64; 3], String> {
    let parts: Vec<&str> = s.split(',').collect();
    if parts.len() != 3 {
        return Err(format!(
            "expected three comma-separated numbers N,E,D, got {s:?}"
        ));
    }
    let mut v = [0.0; 3];
    for (slot, p) in v.iter_mut().zip(parts) {
        *slot = p
            .trim()
            .parse()
            .map_err(|_| format!("{p:?} is not a number"))?;
    }
    Ok(v)
}

/// Multirotor simulator that speaks MAVLink 2 over UDP the way PX4 SITL does.
///
/// Vehicle i (from 0) is system id i+1, component 1. Its onboard link sends from
/// 127.0.0.1:(14580+i) to 127.0.0.1:(14540+i) and takes commands on 14580+i; its monitoring link
/// sends from 18570+i to 14550. After the first datagram from a peer, a link answers that peer.
/// The default ports fit ten vehicles; move them with --port-offset or the *-base options.
#[derive(Debug, Parser)]
#[command(name = "vehicle-sim", version, about, long_about)]
pub struct Cli {
    /// Number of vehicles [default: 1 for ground/hover, 4 for paper, the file's count for a file].
    #[arg(long, value_name = "N")]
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

    /// Physics and controller rate.
    #[arg(long, default_value_t = 250.0, value_name = "HZ")]
    pub physics_hz: f64,

    /// Simulated seconds per wall second (1 = real time).
    #[arg(long, default_value_t = 1.0)]
    pub speed: f64,

    /// Stop after this much simulated time [default: run until Ctrl-C].
    #[arg(long, value_name = "S")]
    pub duration_s: Option<f64>,

    /// Seconds until the vehicles are "ready" (estimator aligned): before, no
    /// ATTITUDE_QUATERNION/ATTITUDE/LOCAL_POSITION_NED/HOME_POSITION, arming and mode changes refused.
    #[arg(long, default_value_t = 2.0, value_name = "S")]
    pub ready_delay_s: f64,

    /// Rate of ATTITUDE_QUATERNION, ATTITUDE and LOCAL_POSITION_NED on the onboard link.
    #[arg(long, default_value_t = 50.0, value_name = "HZ")]
    pub telemetry_hz: f64,

    /// Rate of the same three messages on the monitoring (GCS) link.
    #[arg(long, default_value_t = 10.0, value_name = "HZ")]
    pub gcs_telemetry_hz: f64,

    /// Rate of SYS_STATUS on both links.
    #[arg(long, default_value_t = 2.0, value_name = "HZ")]
    pub sys_status_hz: f64,

    /// Rate of EXTENDED_SYS_STATE on both links.
    #[arg(long, default_value_t = 1.0, value_name = "HZ")]
    pub extended_sys_state_hz: f64,

    /// Rate of HOME_POSITION on both links.
    #[arg(long, default_value_t = 0.5, value_name = "HZ")]
    pub home_position_hz: f64,

    /// Pack the messages a link sends in one physics step into one datagram
    /// (PX4 sends one per datagram; this cuts syscalls for large fleets).
    #[arg(long)]
    pub pack_datagrams: bool,

    /// Address the vehicles bind.
    #[arg(long, default_value = "127.0.0.1")]
    pub bind_ip: IpAddr,

    /// Address the vehicles send to.
    #[arg(long, default_value = "127.0.0.1")]
    pub remote_ip: IpAddr,

    /// Adds this to every port of the scheme (both links, both ends).
    #[arg(long, default_value_t = 0, value_name = "K")]
    pub port_offset: u16,

    /// Onboard link: vehicle i binds this + i (0 = OS-chosen ports).
    #[arg(long, default_value_t = 14580, value_name = "PORT")]
    pub onboard_local_base: u16,

    /// Onboard link: vehicle i sends to this + i.
    #[arg(long, default_value_t = 14540, value_name = "PORT")]
    pub onboard_remote_base: u16,

    /// Monitoring link: vehicle i binds this + i (0 = OS-chosen ports).
    #[arg(long, default_value_t = 18570, value_name = "PORT")]
    pub gcs_local_base: u16,

    /// Monitoring link: every vehicle sends to this port.
    #[arg(long, default_value_t = 14550, value_name = "PORT")]
    pub gcs_port: u16,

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

    /// Std of the noise published by --velocity-fields noise.
    #[arg(long, default_value_t = 1.0, value_name = "MPS")]
    pub velocity_noise_std_mps: f64,

    /// Std of the Gaussian noise on LOCAL_POSITION_NED x, y, z.
    #[arg(long, default_value_t = 0.0, value_name = "M")]
    pub position_noise_std_m: f64,

    /// Std of a random rotation applied to the published attitude.
    #[arg(long, default_value_t = 0.0, value_name = "RAD")]
    pub attitude_noise_std_rad: f64,

    /// Std of the Gaussian noise on the published body rates.
    #[arg(long, default_value_t = 0.0, value_name = "RADPS")]
    pub rate_noise_std_radps: f64,

    /// Uplink (to the vehicles): probability a datagram is lost.
    #[arg(long, default_value_t = 0.0, value_name = "P")]
    pub up_loss: f64,
    /// Uplink: fixed latency.
    #[arg(long, default_value_t = 0.0, value_name = "S")]
    pub up_latency_s: f64,
    /// Uplink: extra delay uniform in [0, J) per datagram (may reorder).
    #[arg(long, default_value_t = 0.0, value_name = "S")]
    pub up_jitter_s: f64,
    /// Uplink: probability a datagram is delivered twice.
    #[arg(long, default_value_t = 0.0, value_name = "P")]
    pub up_duplicate: f64,

    /// Downlink (from the vehicles): probability a datagram is lost.
    #[arg(long, default_value_t = 0.0, value_name = "P")]
    pub down_loss: f64,
    /// Downlink: fixed latency.
    #[arg(long, default_value_t = 0.0, value_name = "S")]
    pub down_latency_s: f64,
    /// Downlink: extra delay uniform in [0, J) per datagram (may reorder).
    #[arg(long, default_value_t = 0.0, value_name = "S")]
    pub down_jitter_s: f64,
    /// Downlink: probability a datagram is delivered twice.
    #[arg(long, default_value_t = 0.0, value_name = "P")]
    pub down_duplicate: f64,

    /// Cut both links of vehicle K (index from 0) at time T, for D seconds or for good
    /// (repeatable). Example: --link-cut 1@10+5
    #[arg(long, value_name = "K@T[+D]")]
    pub link_cut: Vec<String>,

    /// Vehicle K publishes NaN attitude from T for D seconds (repeatable). Example: --nan-attitude 0@5+2
    #[arg(long, value_name = "K@T+D")]
    pub nan_attitude: Vec<String>,

    /// Mean wind, NED m/s (acts through each vehicle's linear drag).
    #[arg(long, value_name = "N,E,D", value_parser = parse_vec3)]
    pub wind_ned_mps: Option<[f64; 3]>,

    /// Std of the wind gusts per axis.
    #[arg(long, value_name = "MPS")]
    pub gust_std_mps: Option<f64>,

    /// Correlation time of the gusts.
    #[arg(long, value_name = "S")]
    pub gust_tau_s: Option<f64>,

    /// Linear drag of every vehicle, N per m/s of airspeed [default: the airframe's].
    #[arg(long, value_name = "N_PER_MPS")]
    pub drag_n_per_mps: Option<f64>,

    /// Write the truth (position, velocity, attitude, rates, thrust, mode, armed) as CSV.
    #[arg(long, value_name = "FILE")]
    pub truth_log: Option<PathBuf>,

    /// Write the truth log every N physics steps.
    #[arg(long, default_value_t = 1, value_name = "N")]
    pub truth_log_every: u32,

    /// Print a status line per vehicle this often (0 = never).
    #[arg(long, default_value_t = 5.0, value_name = "S")]
    pub status_period_s: f64,

    /// Status lines name at most this many vehicles, then one summary line.
    #[arg(long, default_value_t = 16, value_name = "N")]
    pub status_max_vehicles: usize,

    /// Set a parameter on every vehicle at start (repeatable), e.g. --param COM_OF_LOSS_T=0.5.
    /// Names: COM_OF_LOSS_T COM_DISARM_LAND COM_DISARM_PRFLT SIM_OBL_HOLD_T MPC_THR_HOVER
    /// MPC_LAND_SPEED MC_ROLL_P MC_PITCH_P MC_YAW_P SIM_MASS SIM_THRUST_MAX SIM_TORQ_MAX_XY
    /// SIM_TORQ_MAX_Z SIM_MOTOR_TAU SIM_DRAG SIM_RATE_P SIM_RATE_I SIM_RATE_D SIM_RATE_FF
    /// SIM_YAWRATE_P SIM_YAWRATE_I.
    #[arg(long, value_name = "NAME=VALUE", value_parser = parse_param)]
    pub param: Vec<(String, f64)>,

    /// Seed of every random draw (noise, gusts, impairments).
    #[arg(long, default_value_t = 1)]
    pub seed: u64,

    /// At the end, print the real-time factor, CPU time and link counters.
    #[arg(long)]
    pub report: bool,
}

impl Cli {
    /// The configuration these options describe.
    pub fn to_config(&self) -> Result<SimConfig, String> {
        let mut cfg = match &self.scenario {
            ScenarioKind::Ground => SimConfig::ground(self.vehicles.unwrap_or(1)),
            ScenarioKind::Hover => SimConfig::hover(self.vehicles.unwrap_or(1)),
            ScenarioKind::Paper => SimConfig::paper(self.vehicles.unwrap_or(4))?,
            ScenarioKind::File(path) => {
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
                cfg
            }
        };
        if cfg.vehicles.is_empty() {
            return Err("--vehicles must be at least 1".into());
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
        if self.truth_log.is_some() && self.truth_log_every == 0 {
            return Err("--truth-log-every must be at least 1".into());
        }
        cfg.status_period_s = (self.status_period_s > 0.0).then_some(self.status_period_s);
        cfg.status_max_vehicles = self.status_max_vehicles;
        cfg.params = self.param.clone();
        cfg.seed = self.seed;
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
}
