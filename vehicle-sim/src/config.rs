//! Everything a run is started with, as one plain struct ([`SimConfig`]) that code builds
//! directly and the command line fills in (see `cli.rs`). Defaults are the CLI's defaults, except
//! that the library prints no status lines unless asked.

use std::net::{IpAddr, Ipv4Addr, SocketAddr};
use std::path::PathBuf;

use crate::bounds;
use crate::faults::{Impairment, ScheduledFault, VelocityFields};
use crate::scenario::{self, AirframeKind, VehicleSpec};
use crate::signing::SigningConfig;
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

    /// Checks that `n` vehicles fit: every range inside 1..=65535, no destination port 0, and
    /// no port used twice.
    pub fn validate(&self, n: usize) -> Result<(), String> {
        let n16 =
            u16::try_from(n).map_err(|_| format!("{n} vehicles do not fit in the port space"))?;
        if self.onboard_remotes.is_none() && self.onboard_remote_base == 0 {
            return Err(format!(
                "--onboard-remote-base must be an integer in {}, got 0",
                bounds::REMOTE_PORT
            ));
        }
        if self.gcs_link && self.gcs_remote_port == 0 {
            return Err(format!(
                "--gcs-port must be an integer in {}, got 0",
                bounds::REMOTE_PORT
            ));
        }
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
    /// The estimator's slow error of the published position ([`crate::drift`]): stationary std
    /// north and east, m.
    pub position_drift_std_m: f64,
    /// The same, down, m.
    pub position_drift_down_std_m: f64,
    /// Time constant of each of the drift's two lags, s.
    pub position_drift_tau_s: f64,
}

impl NoiseConfig {
    /// Whether the published position drifts at all.
    pub fn drifts(&self) -> bool {
        self.position_drift_std_m > 0.0 || self.position_drift_down_std_m > 0.0
    }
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

/// How many vehicles share the system-id space before the ids repeat: 1..=254, leaving out 0
/// (broadcast) and 255 (the usual ground-station id).
pub const SYSTEM_ID_PERIOD: usize = 254;

/// The system id of vehicle `index` when the first vehicle has id `base` (1..=254):
/// `1 + ((base - 1 + index) mod 254)`. Ids never take 0 or 255 and repeat every 254 vehicles;
/// each vehicle has a link of its own, so a repeated id never meets its twin on one link.
/// A `base` outside 1..=254 is treated as 1 ([`SimConfig::validate`] refuses it first).
pub fn system_id_for(index: usize, base: u8) -> u8 {
    let base = if (1..=254).contains(&base) { base } else { 1 };
    let offset = (usize::from(base) - 1 + index % SYSTEM_ID_PERIOD) % SYSTEM_ID_PERIOD;
    (1 + offset) as u8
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
    /// System id of vehicle 0, 1..=254; vehicle `i` is [`system_id_for`]`(i, system_id_base)`.
    pub system_id_base: u8,
    /// Seconds before the "estimator" is ready: no attitude/position stream and no arming before.
    pub ready_delay_s: f64,
    pub telemetry: TelemetryRates,
    /// Pack the messages a link sends in one physics step into one datagram (fewer syscalls;
    /// PX4 sends one message per datagram, which stays the default).
    pub pack_datagrams: bool,
    /// Every vehicle's streams at the same phase (instances started together on one clock), so
    /// that one period's samples of the whole fleet go out together; the default spreads them
    /// over the period ([`crate::streams::stagger_phase`]).
    pub aligned_streams: bool,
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
    /// MAVLink 2 signing: none by default (nothing signed, everything accepted).
    pub signing: SigningConfig,
}

impl Default for SimConfig {
    fn default() -> Self {
        Self {
            vehicles: scenario::ground(1),
            physics_hz: 250.0,
            speed: 1.0,
            duration_s: None,
            ports: PortScheme::default(),
            system_id_base: 1,
            ready_delay_s: 2.0,
            telemetry: TelemetryRates::default(),
            pack_datagrams: false,
            aligned_streams: false,
            velocity_fields: VelocityFields::Real,
            noise: NoiseConfig {
                velocity_noise_std_mps: 1.0,
                position_drift_tau_s: 1.5,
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
            signing: SigningConfig::default(),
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

    /// `n` disarmed PX4 SIH quadrotors on one spot with one local origin, as `n` PX4 SIH
    /// instances start (`--airframe px4-sih`).
    pub fn px4_sih(n: usize) -> Self {
        Self {
            vehicles: scenario::ground_with(n, AirframeKind::Px4Sih),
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

    /// The system id of vehicle `index` in this run.
    pub fn system_id(&self, index: usize) -> u8 {
        system_id_for(index, self.system_id_base)
    }

    /// Checks the whole configuration, naming the first problem found (the field, the
    /// command-line option that sets it, the accepted range and the value).
    pub fn validate(&self) -> Result<(), String> {
        self.validate_simulation()?;
        self.ports.validate(self.vehicles.len())
    }

    /// Everything [`SimConfig::validate`] checks except the ports (the lockstep API has none).
    pub fn validate_simulation(&self) -> Result<(), String> {
        let n = self.vehicles.len();
        bounds::VEHICLES
            .check("the number of vehicles (--vehicles)", n as u64)
            .map_err(|e| format!("{e}: no vehicles, or more than the port space allows"))?;
        bounds::PHYSICS_HZ.check("physics_hz (--physics-hz)", self.physics_hz)?;
        bounds::SPEED.check("speed (--speed)", self.speed)?;
        if let Some(d) = self.duration_s {
            bounds::DURATION_S.check("duration_s (--duration-s)", d)?;
        }
        bounds::SYSTEM_ID_BASE.check(
            "system_id_base (--system-id-base)",
            u64::from(self.system_id_base),
        )?;
        bounds::READY_DELAY_S.check("ready_delay_s (--ready-delay-s)", self.ready_delay_s)?;
        let t = &self.telemetry;
        let rate_bound = bounds::Bound {
            max: self.physics_hz.min(bounds::RATE_HZ.max),
            ..bounds::RATE_HZ
        };
        for (v, what) in [
            (
                t.onboard_state_hz,
                "telemetry.onboard_state_hz (--telemetry-hz)",
            ),
            (
                t.gcs_state_hz,
                "telemetry.gcs_state_hz (--gcs-telemetry-hz)",
            ),
            (t.sys_status_hz, "telemetry.sys_status_hz (--sys-status-hz)"),
            (
                t.extended_sys_state_hz,
                "telemetry.extended_sys_state_hz (--extended-sys-state-hz)",
            ),
            (
                t.home_position_hz,
                "telemetry.home_position_hz (--home-position-hz)",
            ),
        ] {
            rate_bound
                .check(what, v)
                .map_err(|e| format!("{e} (at most the physics rate)"))?;
        }
        let no = &self.noise;
        bounds::POSITION_NOISE_STD_M.check(
            "noise.position_std_m (--position-noise-std-m)",
            no.position_std_m,
        )?;
        bounds::ATTITUDE_NOISE_STD_RAD.check(
            "noise.attitude_std_rad (--attitude-noise-std-rad)",
            no.attitude_std_rad,
        )?;
        bounds::RATE_NOISE_STD_RADPS.check(
            "noise.rate_std_radps (--rate-noise-std-radps)",
            no.rate_std_radps,
        )?;
        bounds::VELOCITY_NOISE_STD_MPS.check(
            "noise.velocity_noise_std_mps (--velocity-noise-std-mps)",
            no.velocity_noise_std_mps,
        )?;
        bounds::POSITION_NOISE_STD_M.check(
            "noise.position_drift_std_m (--position-drift-std-m)",
            no.position_drift_std_m,
        )?;
        bounds::POSITION_NOISE_STD_M.check(
            "noise.position_drift_down_std_m (--position-drift-down-std-m)",
            no.position_drift_down_std_m,
        )?;
        if no.drifts() {
            bounds::DRIFT_TAU_S.check(
                "noise.position_drift_tau_s (--position-drift-tau-s)",
                no.position_drift_tau_s,
            )?;
        }
        self.uplink.validate("--up")?;
        self.downlink.validate("--down")?;
        self.wind
            .validate(["--wind-ned-mps", "--gust-std-mps", "--gust-tau-s"])?;
        for (i, v) in self.vehicles.iter().enumerate() {
            scenario::validate_spec(v, &format!("vehicle {i}"))?;
        }
        for f in &self.faults {
            f.validate(n)?;
        }
        if let Some(p) = self.status_period_s {
            bounds::STATUS_PERIOD_S.check("status_period_s (--status-period-s)", p)?;
        }
        bounds::STATUS_MAX_VEHICLES.check(
            "status_max_vehicles (--status-max-vehicles)",
            self.status_max_vehicles as u64,
        )?;
        if let Some(log) = &self.truth_log {
            bounds::TRUTH_LOG_EVERY.check(
                "truth_log.every_steps (--truth-log-every)",
                u64::from(log.every_steps),
            )?;
        }
        for (name, value) in &self.params {
            let mut probe = crate::params::Params::new(|_| 0.0);
            probe
                .set(name, *value)
                .map_err(|e| format!("--param: {e}"))?;
        }
        Ok(())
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

    #[test]
    fn system_ids_of_a_thousand_vehicles_stay_in_1_to_254_and_wrap() {
        let ids: Vec<u8> = (0..1000).map(|i| system_id_for(i, 1)).collect();
        assert!(
            ids.iter().all(|id| (1..=254).contains(id)),
            "an id left 1..=254"
        );
        assert_eq!(ids[0], 1);
        assert_eq!(ids[253], 254);
        assert_eq!(ids[254], 1, "wraps instead of reaching 255");
        assert_eq!(ids[255], 2, "and never 0");
        for (i, id) in ids.iter().enumerate().skip(254) {
            assert_eq!(*id, ids[i - 254], "period 254 at {i}");
        }
        let mut c = SimConfig::ground(1000);
        c.system_id_base = 200;
        assert_eq!(c.system_id(0), 200);
        assert_eq!(c.system_id(54), 254);
        assert_eq!(c.system_id(55), 1);
    }

    #[test]
    fn system_id_base_0_and_255_are_refused_with_the_range() {
        for base in [0u8, 255] {
            let mut c = SimConfig::ground(1);
            c.system_id_base = base;
            let e = c.validate().unwrap_err();
            assert!(
                e.contains("--system-id-base") && e.contains("1..=254"),
                "{e}"
            );
        }
    }
}
