//! Everything a run is started with, as one plain struct ([`SimConfig`]) that code builds
//! directly and the command line fills in (see `cli.rs`). Defaults are the CLI's defaults, except
//! that the library prints no status lines unless asked.

use std::net::{IpAddr, Ipv4Addr, SocketAddr};
use std::path::PathBuf;

use crate::faults::{Impairment, ScheduledFault, VelocityFields};
use crate::scenario::{self, VehicleSpec};
use crate::wind::WindConfig;

/// PX4 SITL's ports for instance `i`: sends from 14580+i to 14540+i (onboard link) and from
/// 18570+i to 14550 (GCS link).
pub const PX4_ONBOARD_LOCAL_BASE: u16 = 14580;
pub const PX4_ONBOARD_REMOTE_BASE: u16 = 14540;
pub const PX4_GCS_LOCAL_BASE: u16 = 18570;
pub const PX4_GCS_REMOTE_PORT: u16 = 14550;

/// Where each vehicle's two links live. Vehicle `i` binds `bind_ip:onboard_local_base+i` and
/// sends to `remote_ip:onboard_remote_base+i` until a peer talks to it (then it answers that
/// peer, as PX4 does); its monitoring link binds `gcs_local_base+i` and sends to
/// `remote_ip:gcs_remote_port`. A local base of 0 lets the OS pick free ports (read them back
/// from [`crate::SimHandle::endpoints`]).
#[derive(Debug, Clone, PartialEq)]
pub struct PortScheme {
    pub bind_ip: IpAddr,
    pub remote_ip: IpAddr,
    pub onboard_local_base: u16,
    pub onboard_remote_base: u16,
    /// Explicit onboard destinations per vehicle, replacing `onboard_remote_base + i`.
    pub onboard_remotes: Option<Vec<SocketAddr>>,
    /// The per-vehicle monitoring link toward `gcs_remote_port`.
    pub gcs_link: bool,
    pub gcs_local_base: u16,
    pub gcs_remote_port: u16,
}

impl Default for PortScheme {
    fn default() -> Self {
        Self {
            bind_ip: IpAddr::V4(Ipv4Addr::LOCALHOST),
            remote_ip: IpAddr::V4(Ipv4Addr::LOCALHOST),
            onboard_local_base: PX4_ONBOARD_LOCAL_BASE,
            onboard_remote_base: PX4_ONBOARD_REMOTE_BASE,
            onboard_remotes: None,
            gcs_link: true,
            gcs_local_base: PX4_GCS_LOCAL_BASE,
            gcs_remote_port: PX4_GCS_REMOTE_PORT,
        }
    }
}

impl PortScheme {
    /// PX4's scheme moved by `offset` on every port (so parallel runs do not collide).
    pub fn with_offset(offset: u16) -> Self {
        let d = Self::default();
        Self {
            onboard_local_base: d.onboard_local_base + offset,
            onboard_remote_base: d.onboard_remote_base + offset,
            gcs_local_base: d.gcs_local_base + offset,
            gcs_remote_port: d.gcs_remote_port + offset,
            ..d
        }
    }

    /// OS-chosen local ports, no monitoring link, onboard traffic to `onboard_remote_base + i`:
    /// what an in-process test wants.
    pub fn ephemeral(onboard_remote_base: u16) -> Self {
        Self {
            onboard_local_base: 0,
            onboard_remote_base,
            gcs_link: false,
            gcs_local_base: 0,
            ..Self::default()
        }
    }

    /// The onboard destination of vehicle `i`.
    pub fn onboard_remote(&self, i: usize) -> SocketAddr {
        match &self.onboard_remotes {
            Some(list) => list[i],
            None => SocketAddr::new(self.remote_ip, self.onboard_remote_base + i as u16),
        }
    }

    /// Checks that `n` vehicles fit: every range inside 1..=65535, and no port used twice.
    pub fn validate(&self, n: usize) -> Result<(), String> {
        let n16 =
            u16::try_from(n).map_err(|_| format!("{n} vehicles do not fit in the port space"))?;
        let range = |base: u16, what: &str| -> Result<Option<(u32, u32, String)>, String> {
            if base == 0 {
                return Ok(None);
            }
            let end = u32::from(base) + u32::from(n16);
            if end > 65_536 {
                return Err(format!("{what} {base}+{n} runs past port 65535"));
            }
            Ok(Some((u32::from(base), end, what.to_string())))
        };
        let mut ranges = Vec::new();
        ranges.extend(range(self.onboard_local_base, "--onboard-local-base")?);
        if let Some(list) = &self.onboard_remotes {
            if list.len() != n {
                return Err(format!(
                    "{} onboard destinations given for {n} vehicles",
                    list.len()
                ));
            }
        } else {
            ranges.extend(range(self.onboard_remote_base, "--onboard-remote-base")?);
        }
        if self.gcs_link {
            ranges.extend(range(self.gcs_local_base, "--gcs-local-base")?);
            ranges.push((
                u32::from(self.gcs_remote_port),
                u32::from(self.gcs_remote_port) + 1,
                "--gcs-port".to_string(),
            ));
        }
        for (i, a) in ranges.iter().enumerate() {
            for b in &ranges[i + 1..] {
                if a.0 < b.1 && b.0 < a.1 {
                    return Err(format!(
                        "port ranges overlap for {n} vehicles: {} covers {}..{} and {} covers {}..{}; \
                         move one with its option (e.g. --port-offset or --onboard-remote-base)",
                        a.2,
                        a.0,
                        a.1 - 1,
                        b.2,
                        b.0,
                        b.1 - 1
                    ));
                }
            }
        }
        Ok(())
    }
}

/// Measurement noise on what the vehicles publish (the truth log stays exact).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct NoiseConfig {
    /// Std of LOCAL_POSITION_NED x, y, z, m.
    pub position_std_m: f64,
    /// Std of a random rotation applied to the published attitude, rad.
    pub attitude_std_rad: f64,
    /// Std of the published body rates, rad/s.
    pub rate_std_radps: f64,
    /// Std of the velocity fields in `--velocity-fields noise`, m/s.
    pub velocity_noise_std_mps: f64,
}

/// The CSV truth log.
#[derive(Debug, Clone, PartialEq)]
pub struct TruthLogConfig {
    pub path: PathBuf,
    /// Write every this many physics steps (1 = every step).
    pub every_steps: u32,
}

/// Rates of the periodic messages on the two links, Hz.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TelemetryRates {
    /// ATTITUDE_QUATERNION, ATTITUDE and LOCAL_POSITION_NED on the onboard link.
    pub onboard_state_hz: f64,
    /// The same three on the monitoring link (PX4's GCS link also streams slower).
    pub gcs_state_hz: f64,
    pub sys_status_hz: f64,
    pub extended_sys_state_hz: f64,
    pub home_position_hz: f64,
}

impl Default for TelemetryRates {
    fn default() -> Self {
        Self {
            onboard_state_hz: 50.0,
            gcs_state_hz: 10.0,
            sys_status_hz: 2.0,
            extended_sys_state_hz: 1.0,
            home_position_hz: 0.5,
        }
    }
}

/// A complete run description.
#[derive(Debug, Clone, PartialEq)]
pub struct SimConfig {
    pub vehicles: Vec<VehicleSpec>,
    /// Physics (and controller) rate, Hz.
    pub physics_hz: f64,
    /// Simulated seconds per wall second (1 = real time).
    pub speed: f64,
    /// Stop after this much simulated time.
    pub duration_s: Option<f64>,
    pub ports: PortScheme,
    /// Seconds before the "estimator" is ready: no attitude/position stream and no arming before.
    pub ready_delay_s: f64,
    pub telemetry: TelemetryRates,
    /// Pack the messages a link sends in one physics step into one datagram (fewer syscalls;
    /// PX4 sends one message per datagram, which stays the default).
    pub pack_datagrams: bool,
    pub velocity_fields: VelocityFields,
    pub noise: NoiseConfig,
    /// Ground station → vehicle.
    pub uplink: Impairment,
    /// Vehicle → ground station.
    pub downlink: Impairment,
    pub wind: WindConfig,
    pub faults: Vec<ScheduledFault>,
    pub truth_log: Option<TruthLogConfig>,
    /// One status line per vehicle this often (simulated s); `None` = silent.
    pub status_period_s: Option<f64>,
    /// Status lines name at most this many vehicles, then a summary.
    pub status_max_vehicles: usize,
    /// Parameter overrides applied to every vehicle at start (name, value).
    pub params: Vec<(String, f64)>,
    pub seed: u64,
}

impl Default for SimConfig {
    fn default() -> Self {
        Self {
            vehicles: scenario::ground(1),
            physics_hz: 250.0,
            speed: 1.0,
            duration_s: None,
            ports: PortScheme::default(),
            ready_delay_s: 2.0,
            telemetry: TelemetryRates::default(),
            pack_datagrams: false,
            velocity_fields: VelocityFields::Real,
            noise: NoiseConfig {
                velocity_noise_std_mps: 1.0,
                ..NoiseConfig::default()
            },
            uplink: Impairment::default(),
            downlink: Impairment::default(),
            wind: WindConfig::default(),
            faults: Vec::new(),
            truth_log: None,
            status_period_s: None,
            status_max_vehicles: 16,
            params: Vec::new(),
            seed: 1,
        }
    }
}

impl SimConfig {
    /// `n` disarmed quadrotors on a ground grid.
    pub fn ground(n: usize) -> Self {
        Self {
            vehicles: scenario::ground(n),
            ..Self::default()
        }
    }

    /// `n` quadrotors armed in Hold at 10 m.
    pub fn hover(n: usize) -> Self {
        Self {
            vehicles: scenario::hover(n),
            ..Self::default()
        }
    }

    /// The first `n` (1..=4) vehicles of the paper's Table I, frozen until flown in offboard.
    pub fn paper(n: usize) -> Result<Self, String> {
        Ok(Self {
            vehicles: scenario::paper(n)?,
            ..Self::default()
        })
    }

    /// A scenario file: its vehicles, wind and faults.
    pub fn from_file(path: &std::path::Path) -> Result<Self, String> {
        let f = scenario::load_file(path)?;
        Ok(Self {
            vehicles: f.vehicles,
            wind: f.wind.unwrap_or_default(),
            faults: f.faults,
            ..Self::default()
        })
    }

    pub fn dt_s(&self) -> f64 {
        1.0 / self.physics_hz
    }

    /// Checks the whole configuration, naming the first problem found.
    pub fn validate(&self) -> Result<(), String> {
        if self.vehicles.is_empty() {
            return Err("no vehicles".into());
        }
        if self.vehicles.len() > 65_000 {
            return Err(format!(
                "{} vehicles is more than the port space allows",
                self.vehicles.len()
            ));
        }
        if !(self.physics_hz >= 50.0 && self.physics_hz <= 20_000.0) {
            return Err(format!(
                "physics rate must be in [50, 20000] Hz, got {}",
                self.physics_hz
            ));
        }
        if !(self.speed > 0.0 && self.speed <= 1000.0) {
            return Err(format!("speed must be in (0, 1000], got {}", self.speed));
        }
        if let Some(d) = self.duration_s {
            if d.is_nan() || d <= 0.0 {
                return Err(format!("duration must be > 0 s, got {d}"));
            }
        }
        if !(self.ready_delay_s >= 0.0 && self.ready_delay_s.is_finite()) {
            return Err(format!(
                "ready delay must be >= 0 s, got {}",
                self.ready_delay_s
            ));
        }
        let t = &self.telemetry;
        for (v, what) in [
            (t.onboard_state_hz, "telemetry rate"),
            (t.gcs_state_hz, "monitoring-link rate"),
            (t.sys_status_hz, "SYS_STATUS rate"),
            (t.extended_sys_state_hz, "EXTENDED_SYS_STATE rate"),
            (t.home_position_hz, "HOME_POSITION rate"),
        ] {
            if !(v >= 0.0 && v <= self.physics_hz) {
                return Err(format!(
                    "{what} must be in [0, physics rate {}] Hz, got {v}",
                    self.physics_hz
                ));
            }
        }
        let n = &self.noise;
        for (v, what) in [
            (n.position_std_m, "position noise"),
            (n.attitude_std_rad, "attitude noise"),
            (n.rate_std_radps, "rate noise"),
            (n.velocity_noise_std_mps, "velocity noise"),
        ] {
            if !(v >= 0.0 && v.is_finite()) {
                return Err(format!("{what} must be >= 0, got {v}"));
            }
        }
        self.uplink.validate("uplink")?;
        self.downlink.validate("downlink")?;
        if !(self.wind.gust_std_mps >= 0.0 && self.wind.gust_tau_s > 0.0) {
            return Err("wind gusts need gust_std_mps >= 0 and gust_tau_s > 0".into());
        }
        for (i, v) in self.vehicles.iter().enumerate() {
            scenario::validate_airframe(&v.airframe, &format!("vehicle {i}"))?;
        }
        for f in &self.faults {
            if let Some(k) = f.fault.vehicle() {
                if k >= self.vehicles.len() {
                    return Err(format!(
                        "fault at {} s names vehicle {k}, but there are {} (indices from 0)",
                        f.at_s,
                        self.vehicles.len()
                    ));
                }
            }
        }
        if let Some(p) = self.status_period_s {
            if p.is_nan() || p <= 0.0 {
                return Err(format!("status period must be > 0 s, got {p}"));
            }
        }
        if let Some(log) = &self.truth_log {
            if log.every_steps == 0 {
                return Err("truth log decimation must be >= 1 step".into());
            }
        }
        for (name, value) in &self.params {
            let mut probe = crate::params::Params::new(|_| 0.0);
            probe
                .set(name, *value)
                .map_err(|e| format!("--param: {e}"))?;
        }
        self.ports.validate(self.vehicles.len())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn default_scheme_fits_ten_vehicles_not_eleven() {
        let p = PortScheme::default();
        assert!(p.validate(10).is_ok());
        let e = p.validate(11).unwrap_err();
        assert!(e.contains("overlap"), "{e}");
    }

    #[test]
    fn moved_remote_base_fits_a_thousand() {
        let p = PortScheme {
            onboard_remote_base: 24_540,
            onboard_local_base: 34_580,
            gcs_local_base: 44_570,
            ..PortScheme::default()
        };
        assert!(p.validate(1000).is_ok());
    }

    #[test]
    fn offset_moves_every_port() {
        let p = PortScheme::with_offset(100);
        assert_eq!(p.onboard_remote(3).port(), 14_643);
        assert_eq!(p.gcs_remote_port, 14_650);
    }

    #[test]
    fn validation_reports_bad_values() {
        let mut c = SimConfig::ground(2);
        assert!(c.validate().is_ok());
        c.physics_hz = 10.0;
        assert!(c.validate().unwrap_err().contains("physics"));
        let mut c = SimConfig::ground(2);
        c.params.push(("COM_OF_LOSS_T".into(), -5.0));
        assert!(c.validate().unwrap_err().contains("COM_OF_LOSS_T"));
    }
}
