//! The service's configuration file (TOML): vehicles and their links, the formation, the gains, the
//! control rate and the initial reference. Everything is checked before anything is sent, and
//! every error names the key and the reason.

use std::collections::BTreeMap;
use std::net::SocketAddr;
use std::path::Path;

use nalgebra::{Matrix3, Vector3};
use serde::Deserialize;

use super::auto::{self, Auto, DesignState, RawGains};
use super::guard::SafetyConfig;

use crate::law::{
    DisturbanceModel, Edge, FormationGraph, Gains, ObserverConfig, ReferenceGenerator,
    ReferenceKind, VehicleModel,
};

/// A configuration problem: which key, and why.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{key}: {reason}")]
pub struct ConfigError {
    pub key: String,
    pub reason: String,
}

fn bad(key: impl Into<String>, reason: impl Into<String>) -> ConfigError {
    ConfigError {
        key: key.into(),
        reason: reason.into(),
    }
}

/// How the service reaches a vehicle, in rust-mavlink's address syntax.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LinkAddress {
    /// `udpin:HOST:PORT`: listen; reply to whoever spoke last (PX4 SITL's offboard link).
    UdpIn(SocketAddr),
    /// `udpout:HOST:PORT`: send to a fixed peer from an ephemeral port.
    UdpOut(SocketAddr),
}

impl LinkAddress {
    pub fn parse(s: &str) -> Result<Self, String> {
        let (scheme, rest) = s.split_once(':').ok_or_else(|| {
            format!("'{s}' is not of the form udpin:HOST:PORT or udpout:HOST:PORT")
        })?;
        let addr: SocketAddr = rest
            .parse()
            .map_err(|e| format!("'{rest}' is not HOST:PORT with a numeric IP ({e})"))?;
        match scheme {
            "udpin" => Ok(LinkAddress::UdpIn(addr)),
            "udpout" | "udp" => Ok(LinkAddress::UdpOut(addr)),
            "tcpin" | "tcpout" | "serial" | "file" | "udpbcast" => Err(format!(
                "'{scheme}' links are not built into this service (only udpin and udpout)"
            )),
            other => Err(format!(
                "unknown link scheme '{other}' (use udpin: or udpout:)"
            )),
        }
    }
}

impl std::fmt::Display for LinkAddress {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            LinkAddress::UdpIn(a) => write!(f, "udpin:{a}"),
            LinkAddress::UdpOut(a) => write!(f, "udpout:{a}"),
        }
    }
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawFile {
    #[serde(default)]
    service: RawService,
    #[serde(default)]
    reference: toml::Table,
    gains: Option<RawGains>,
    disturbance: Option<RawDisturbance>,
    #[serde(default)]
    safety: RawSafety,
    #[serde(default, rename = "vehicle")]
    vehicles: Vec<RawVehicle>,
    #[serde(default, rename = "edge")]
    edges: Vec<RawEdge>,
    decentralised: Option<RawDecentralised>,
}

/// The `[decentralised]` section as written (docs/design.md §19).
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawDecentralised {
    fleet: String,
    epoch_unix_s: f64,
    #[serde(default)]
    listen: Vec<String>,
    #[serde(default)]
    connect: Vec<String>,
    /// `[decentralised.agents.<vehicle>]`: each agent's Zenoh session.
    #[serde(default)]
    agents: BTreeMap<String, RawAgentSession>,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawAgentSession {
    #[serde(default)]
    mode: Option<String>,
    #[serde(default)]
    listen: Vec<String>,
    #[serde(default)]
    connect: Vec<String>,
}

/// One agent's Zenoh session as the configuration gives it (`gcs agent`'s `--zenoh-mode`,
/// `--listen`, `--connect` override it as a whole).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct AgentSession {
    /// Client of a router (`mode = "client"`), else a peer.
    pub client: bool,
    pub listen: Vec<String>,
    pub connect: Vec<String>,
}

/// The rule of a session's endpoints, for the command line and the configuration alike: a peer
/// needs something to listen on or connect to (scouting is off), a client its router to
/// connect to and nothing to listen on. The reason, without the option's name.
pub fn check_session(client: bool, listen: &[String], connect: &[String]) -> Result<(), String> {
    if client && (connect.is_empty() || !listen.is_empty()) {
        return Err(
            "a client talks only to its router: give the router to connect to and \
                    nothing to listen on"
                .into(),
        );
    }
    if !client && listen.is_empty() && connect.is_empty() {
        return Err(
            "no Zenoh endpoint to listen on or connect to (scouting is off, so a \
                    session without either hears nobody)"
                .into(),
        );
    }
    Ok(())
}

/// The decentralised mode (`[decentralised]`, docs/design.md §19): every vehicle's law runs in
/// its own `gcs agent`, and `gcs run` is the operator's station (no MAVLink link of its own).
/// `fleet` and `epoch_unix_s` are also `gcs agent`'s defaults (its flags override them).
#[derive(Debug, Clone, PartialEq)]
pub struct Decentralised {
    /// The fleet id of the Zenoh keys, `formation/<fleet>/...`: 1-32 of `[A-Za-z0-9_-]`.
    pub fleet: String,
    /// Law time zero, s since the UNIX epoch (UTC), shared by the agents and the station.
    pub epoch_unix_s: f64,
    /// The station's Zenoh endpoints, `tcp/IP:PORT` each: where it listens, whom it connects
    /// to (the agents' or a router's listen endpoints).
    pub listen: Vec<String>,
    pub connect: Vec<String>,
    /// Each agent's session, by vehicle name (`[decentralised.agents.<vehicle>]`).
    pub agents: BTreeMap<String, AgentSession>,
}

/// Accepted `decentralised.epoch_unix_s` (and `gcs agent --epoch-unix-s`): after 1970, before
/// about the year 5000.
pub const EPOCH_UNIX_S: Range = Range::above(0.0, 1e11);

/// Whether `e` is a Zenoh endpoint this build can use: `tcp/IP:PORT` (TCP only). The one
/// test of an endpoint, for the configuration, `gcs agent` and `gcs router` alike.
pub fn is_tcp_endpoint(e: &str) -> bool {
    e.strip_prefix("tcp/")
        .is_some_and(|a| a.parse::<SocketAddr>().is_ok())
}

/// Checks a Zenoh endpoint of the configuration (see [`is_tcp_endpoint`]).
pub fn check_endpoint(key: &str, e: &str) -> Result<(), ConfigError> {
    if is_tcp_endpoint(e) {
        Ok(())
    } else {
        Err(bad(
            key,
            format!("{e:?}: expected tcp/IP:PORT (this build has TCP only)"),
        ))
    }
}

fn parse_decentralised(
    r: &RawDecentralised,
    vehicles: &[String],
) -> Result<Decentralised, ConfigError> {
    crate::agent::state::check_id(&r.fleet)
        .map_err(|e| bad("decentralised.fleet", e.to_string()))?;
    let epoch_unix_s = EPOCH_UNIX_S.check("decentralised.epoch_unix_s", r.epoch_unix_s)?;
    for (key, list) in [
        ("decentralised.listen", &r.listen),
        ("decentralised.connect", &r.connect),
    ] {
        for e in list {
            check_endpoint(key, e)?;
        }
    }
    if r.listen.is_empty() && r.connect.is_empty() {
        return Err(bad(
            "decentralised",
            "no Zenoh endpoint for the station: give listen = [\"tcp/IP:PORT\"] and/or \
             connect = [...] (multicast scouting is off, so a station without either hears nobody)",
        ));
    }
    let mut agents = BTreeMap::new();
    for (name, a) in &r.agents {
        let key = format!("decentralised.agents.{name}");
        if !vehicles.contains(name) {
            return Err(bad(
                &key,
                format!("no such vehicle; the vehicles are: {}", vehicles.join(", ")),
            ));
        }
        let client = match a.mode.as_deref() {
            None | Some("peer") => false,
            Some("client") => true,
            Some(m) => {
                return Err(bad(
                    &format!("{key}.mode"),
                    format!("{m:?}: expected \"peer\" or \"client\""),
                ))
            }
        };
        for (k, list) in [("listen", &a.listen), ("connect", &a.connect)] {
            for e in list {
                check_endpoint(&format!("{key}.{k}"), e)?;
            }
        }
        check_session(client, &a.listen, &a.connect).map_err(|why| bad(&key, why))?;
        agents.insert(
            name.clone(),
            AgentSession {
                client,
                listen: a.listen.clone(),
                connect: a.connect.clone(),
            },
        );
    }
    Ok(Decentralised {
        fleet: r.fleet.clone(),
        epoch_unix_s,
        listen: r.listen.clone(),
        connect: r.connect.clone(),
        agents,
    })
}

/// Integers are read wide so that an out-of-range id is reported with its key, not as a type
/// error of the TOML parser.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields, default)]
struct RawService {
    rate_hz: f64,
    telemetry_rate_hz: f64,
    gcs_system_id: i64,
    gcs_component_id: i64,
    stale_after_s: f64,
    setpoint_warmup_s: f64,
    command_timeout_s: f64,
    command_retries: i64,
    ready_timeout_s: f64,
    status_every_s: f64,
    max_rate_radps: f64,
    api: String,
    api_token_file: Option<String>,
    api_cors_origin: Option<String>,
    autostart: bool,
    takeoff: bool,
    ws_rate_hz: f64,
    min_separation_m: f64,
    max_transition_s: f64,
    signing_key_file: Option<String>,
}

/// The `[safety]` section as written (docs/design.md §13.9): every key optional.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields, default)]
struct RawSafety {
    enabled: bool,
    action: String,
    max_speed_mps: f64,
    max_tilt_deg: f64,
    min_altitude_m: f64,
    max_altitude_m: f64,
    geofence_north_m: [f64; 2],
    geofence_east_m: [f64; 2],
    min_separation_m: f64,
    max_law_state_m: f64,
    persist_s: f64,
}

impl Default for RawSafety {
    fn default() -> Self {
        let d = SafetyConfig::default();
        Self {
            enabled: d.enabled,
            action: "hold".into(),
            max_speed_mps: d.max_speed_mps,
            max_tilt_deg: d.max_tilt_deg,
            min_altitude_m: d.min_altitude_m,
            max_altitude_m: d.max_altitude_m,
            geofence_north_m: d.north_m,
            geofence_east_m: d.east_m,
            min_separation_m: d.min_separation_m,
            max_law_state_m: d.max_law_state_m,
            persist_s: d.persist_s,
        }
    }
}

/// The API's default address: loopback only.
pub const DEFAULT_API: &str = "127.0.0.1:8080";

impl Default for RawService {
    fn default() -> Self {
        Self {
            rate_hz: 50.0,
            telemetry_rate_hz: 50.0,
            gcs_system_id: 255,
            gcs_component_id: 190,
            stale_after_s: 0.5,
            setpoint_warmup_s: 1.5,
            command_timeout_s: 1.0,
            command_retries: 4,
            ready_timeout_s: 120.0,
            status_every_s: 5.0,
            max_rate_radps: 3.5,
            api: DEFAULT_API.into(),
            api_token_file: None,
            api_cors_origin: None,
            autostart: true,
            takeoff: true,
            ws_rate_hz: 20.0,
            min_separation_m: 1.0,
            max_transition_s: 600.0,
            signing_key_file: None,
        }
    }
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawDisturbance {
    enabled: bool,
    #[serde(default = "default_bandwidth")]
    bandwidth_radps: Auto<f64>,
    #[serde(default = "default_max_disturbance")]
    max_mps2: Auto<f64>,
    #[serde(default = "default_model")]
    model: Auto<DisturbanceModel>,
    #[serde(default)]
    rate_feedforward: bool,
    /// The largest disturbance expected, m/s²: what an `"auto"` `max_mps2` must cover.
    expected_mps2: Option<f64>,
}

fn default_bandwidth() -> Auto<f64> {
    Auto::Given(3.0)
}

fn default_max_disturbance() -> Auto<f64> {
    Auto::Given(1.5)
}

fn default_model() -> Auto<DisturbanceModel> {
    Auto::Given(DisturbanceModel::Constant)
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawVehicle {
    name: String,
    address: String,
    system_id: i64,
    #[serde(default = "default_component")]
    component_id: i64,
    mass_kg: f64,
    thrust_max_n: f64,
    #[serde(default)]
    inertia_kgm2: Option<[f64; 3]>,
    #[serde(default)]
    origin_ned_m: [f64; 3],
    offset_m: [f64; 3],
    #[serde(default)]
    signing_key_file: Option<String>,
}

fn default_component() -> i64 {
    1
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawEdge {
    a: String,
    b: String,
    k: f64,
}

/// One vehicle as the service sees it.
#[derive(Debug, Clone, PartialEq)]
pub struct VehicleConfig {
    pub name: String,
    pub address: LinkAddress,
    /// The system id its frames must carry; frames from any other are dropped and counted.
    pub system_id: u8,
    pub component_id: u8,
    pub mass_kg: f64,
    pub thrust_max_n: f64,
    pub inertia_kgm2: Matrix3<f64>,
    /// Its local NED origin in the common frame: common = local + origin, m.
    pub origin_ned_m: Vector3<f64>,
    /// MAVLink 2 signing key of its link: every frame sent is signed, and only frames signed
    /// with it are read (docs/signing.md). `None`: unsigned, as PX4 before v1.17.
    pub signing_key: Option<super::signing::SigningKey>,
}

/// The validated configuration.
#[derive(Debug, Clone)]
pub struct Config {
    pub rate_hz: f64,
    pub telemetry_rate_hz: f64,
    pub gcs_system_id: u8,
    pub gcs_component_id: u8,
    pub stale_after_s: f64,
    pub setpoint_warmup_s: f64,
    pub command_timeout_s: f64,
    pub command_retries: u32,
    pub ready_timeout_s: f64,
    pub status_every_s: f64,
    /// Largest body-rate setpoint sent, rad/s: a real rate loop cannot follow more.
    pub max_rate_radps: f64,
    /// Where the HTTP/WebSocket API listens (`None`: no API).
    pub api: Option<SocketAddr>,
    pub api_token_file: Option<std::path::PathBuf>,
    pub api_cors_origin: Option<String>,
    /// Start flying as soon as the vehicles are ready (else wait for `fleet/start`).
    pub autostart: bool,
    /// Take a vehicle on the ground off with PX4's Takeoff mode before the offboard switch.
    pub takeoff: bool,
    pub ws_rate_hz: f64,
    /// Closest two vehicles' planned offsets may come, m (0 = no check).
    pub min_separation_m: f64,
    /// The disturbance estimate (`None`: the paper's law alone).
    pub observer: Option<ObserverConfig>,
    pub vehicles: Vec<VehicleConfig>,
    pub graph: FormationGraph,
    pub gains: Gains,
    pub reference: ReferenceKind,
    pub accel_margin: f64,
    /// Longest formation or reference transition a request may ask for, s.
    pub max_transition_s: f64,
    /// How long a landing may take before it is reported as failed, s (`gcs run
    /// --land-timeout-s`).
    pub land_timeout_s: f64,
    /// The safety guard's limits.
    pub safety: SafetyConfig,
    /// Worker threads of the law step once the formation has
    /// [`LAW_THREADS_MIN_VEHICLES`] vehicles or more (`gcs run --law-threads`; 1: always
    /// single-threaded). The results are the same bits either way (docs/performance.md).
    pub law_threads: usize,
    /// What the gain design chose for `"auto"` values, and its trade-off (docs/disturbance.md §7).
    pub design: DesignState,
    /// `[decentralised]`: the fleet flies with `gcs agent`s and `gcs run` is its station.
    pub decentralised: Option<Decentralised>,
}

/// An accepted range of a number: `lo` (open or closed) to `hi` (closed).
#[derive(Debug, Clone, Copy)]
pub struct Range {
    pub lo: f64,
    pub lo_open: bool,
    pub hi: f64,
}

impl Range {
    pub const fn closed(lo: f64, hi: f64) -> Self {
        Self {
            lo,
            lo_open: false,
            hi,
        }
    }

    pub const fn above(lo: f64, hi: f64) -> Self {
        Self {
            lo,
            lo_open: true,
            hi,
        }
    }

    pub fn contains(&self, x: f64) -> bool {
        x.is_finite()
            && (if self.lo_open {
                x > self.lo
            } else {
                x >= self.lo
            })
            && x <= self.hi
    }

    /// Checks `x`, naming `key` and the accepted range when it is outside.
    pub fn check(&self, key: &str, x: f64) -> Result<f64, ConfigError> {
        if self.contains(x) {
            Ok(x)
        } else {
            Err(bad(
                key,
                format!("must be a finite number in {self}, got {x}"),
            ))
        }
    }
}

impl std::fmt::Display for Range {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{}{}, {}]",
            if self.lo_open { "(" } else { "[" },
            self.lo,
            self.hi
        )
    }
}

fn int_in(key: &str, x: i64, lo: i64, hi: i64) -> Result<i64, ConfigError> {
    if (lo..=hi).contains(&x) {
        Ok(x)
    } else {
        Err(bad(
            key,
            format!("must be an integer in [{lo}, {hi}], got {x}"),
        ))
    }
}

/// From how many vehicles on the service steps the law on [`Config::law_threads`] threads.
/// Measured (`cargo bench -p gcs --bench law -- --quick`, docs/performance.md "Law step"): two
/// threads cost about as much as one at 100 vehicles and win from a few hundred on, when the
/// second core is free.
pub const LAW_THREADS_MIN_VEHICLES: usize = 250;

/// The default [`Config::law_threads`]: the cores left over by the sender thread and the
/// receive workers, which take about one core between them at 1000 vehicles (docs/performance.md
/// "The service"), so one on a 2-core machine: there a second law thread competed with them and
/// the simulator and took the tick's compute p99 at N = 1000 from 3.5 ms to 10.6 ms (p50 2.5 ->
/// 2.3 ms).
pub fn default_law_threads() -> usize {
    std::thread::available_parallelism().map_or(1, |n| n.get().saturating_sub(2).max(1))
}

/// Ranges of the `[service]` numbers (documented in config/demo.toml).
pub mod ranges {
    use super::Range;
    /// `gcs run --law-threads`.
    pub const LAW_THREADS: Range = Range::closed(1.0, 64.0);
    pub const RATE_HZ: Range = Range::closed(1.0, 1000.0);
    pub const TELEMETRY_RATE_HZ: Range = Range::closed(1.0, 1000.0);
    pub const STALE_AFTER_S: Range = Range::closed(0.02, 60.0);
    pub const SETPOINT_WARMUP_S: Range = Range::closed(0.0, 60.0);
    pub const COMMAND_TIMEOUT_S: Range = Range::closed(0.01, 60.0);
    pub const READY_TIMEOUT_S: Range = Range::closed(1.0, 86_400.0);
    pub const STATUS_EVERY_S: Range = Range::closed(0.1, 86_400.0);
    pub const MAX_RATE_RADPS: Range = Range::above(0.0, 100.0);
    pub const WS_RATE_HZ: Range = Range::closed(0.1, 100.0);
    pub const MIN_SEPARATION_M: Range = Range::closed(0.0, 1000.0);
    pub const MASS_KG: Range = Range::above(0.0, 10_000.0);
    pub const THRUST_MAX_N: Range = Range::above(0.0, 1e6);
    pub const INERTIA_KGM2: Range = Range::above(0.0, 1e4);
    /// Local origins in the common frame, m.
    pub const ORIGIN_M: Range = Range::closed(-1e6, 1e6);
    pub const OFFSET_M: Range = Range::closed(
        -crate::law::graph::MAX_OFFSET_M,
        crate::law::graph::MAX_OFFSET_M,
    );
    pub const EDGE_K: Range = Range::above(0.0, crate::law::graph::MAX_GAIN);
    pub const MAX_TRANSITION_S: Range =
        Range::above(0.0, crate::law::reference::LONGEST_MAX_TRANSITION_S);
    pub const SAFETY_SPEED_MPS: Range = Range::above(0.0, 200.0);
    pub const SAFETY_TILT_DEG: Range = Range::above(0.0, 90.0);
    pub const SAFETY_ALTITUDE_M: Range = Range::closed(-1e5, 1e5);
    pub const SAFETY_BOX_M: Range = Range::closed(-1e7, 1e7);
    pub const SAFETY_SEPARATION_M: Range = Range::closed(0.0, 1000.0);
    pub const SAFETY_LAW_STATE_M: Range = Range::above(0.0, 1e6);
    pub const SAFETY_PERSIST_S: Range = Range::closed(0.0, 10.0);
    pub const ACCEL_MARGIN: Range = Range {
        lo: 0.0,
        lo_open: false,
        hi: 0.99,
    };
}

impl Config {
    /// Reads and validates a configuration file; key files it names are found relative to its
    /// directory.
    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| bad(path.display().to_string(), e.to_string()))?;
        let dir = path.parent().unwrap_or_else(|| Path::new("."));
        Self::parse_in(&text, dir)
    }

    /// Parses and validates a configuration text (key files relative to the working directory).
    pub fn parse(text: &str) -> Result<Self, ConfigError> {
        Self::parse_in(text, Path::new("."))
    }

    /// Parses and validates a configuration text whose relative paths are relative to `dir`.
    pub fn parse_in(text: &str, dir: &Path) -> Result<Self, ConfigError> {
        let raw: RawFile = toml::from_str(text).map_err(|e| {
            let msg = e.message().to_string();
            let key = e
                .span()
                .map(|s| {
                    let line = text[..s.start].matches('\n').count() + 1;
                    match key_at(text, line) {
                        Some(k) => format!("line {line} ({k})"),
                        None => format!("line {line}"),
                    }
                })
                .unwrap_or_else(|| "config".into());
            bad(key, msg)
        })?;
        let s = raw.service;
        use ranges::*;
        let rate_hz = RATE_HZ.check("service.rate_hz", s.rate_hz)?;
        let telemetry_rate_hz =
            TELEMETRY_RATE_HZ.check("service.telemetry_rate_hz", s.telemetry_rate_hz)?;
        if telemetry_rate_hz < rate_hz {
            return Err(bad(
                "service.telemetry_rate_hz",
                format!(
                    "{telemetry_rate_hz} Hz is below service.rate_hz = {rate_hz} Hz: the law would run on repeated samples"
                ),
            ));
        }
        let stale_after_s = STALE_AFTER_S.check("service.stale_after_s", s.stale_after_s)?;
        let setpoint_warmup_s =
            SETPOINT_WARMUP_S.check("service.setpoint_warmup_s", s.setpoint_warmup_s)?;
        let command_timeout_s =
            COMMAND_TIMEOUT_S.check("service.command_timeout_s", s.command_timeout_s)?;
        let command_retries = int_in("service.command_retries", s.command_retries, 1, 20)? as u32;
        let ready_timeout_s =
            READY_TIMEOUT_S.check("service.ready_timeout_s", s.ready_timeout_s)?;
        let status_every_s = STATUS_EVERY_S.check("service.status_every_s", s.status_every_s)?;
        let max_rate_radps = MAX_RATE_RADPS.check("service.max_rate_radps", s.max_rate_radps)?;
        let ws_rate_hz = WS_RATE_HZ.check("service.ws_rate_hz", s.ws_rate_hz)?;
        let min_separation_m =
            MIN_SEPARATION_M.check("service.min_separation_m", s.min_separation_m)?;
        let max_transition_s =
            MAX_TRANSITION_S.check("service.max_transition_s", s.max_transition_s)?;
        let safety = parse_safety(&raw.safety)?;
        let gcs_system_id = int_in("service.gcs_system_id", s.gcs_system_id, 0, 255)?;
        if gcs_system_id == 0 {
            return Err(bad(
                "service.gcs_system_id",
                "0 is the broadcast id; use 255 or another free id in [1, 255]",
            ));
        }
        let gcs_system_id = gcs_system_id as u8;
        let gcs_component_id =
            int_in("service.gcs_component_id", s.gcs_component_id, 1, 255)? as u8;
        let api = match s.api.trim() {
            "off" | "" => None,
            a => Some(a.parse::<SocketAddr>().map_err(|e| {
                bad(
                    "service.api",
                    format!("'{a}' is not IP:PORT or \"off\": {e}"),
                )
            })?),
        };
        let api_token_file = s.api_token_file.map(std::path::PathBuf::from);

        let (mut gains, k_theta_auto) = match &raw.gains {
            Some(g) => g.gains()?,
            None => (Gains::paper(), false),
        };
        gains.validate().map_err(|e| bad("gains", e.to_string()))?;
        let mut design = DesignState {
            k_theta: k_theta_auto,
            ..DesignState::default()
        };
        let mut observer = match raw.disturbance {
            Some(d) if d.enabled => {
                design.max_mps2 = d.max_mps2.is_auto();
                design.model = d.model.is_auto();
                design.bandwidth_radps = d.bandwidth_radps.is_auto();
                if let Some(e) = d.expected_mps2 {
                    if !(e.is_finite() && (0.0..gains.g_mps2).contains(&e)) {
                        return Err(bad(
                            "disturbance.expected_mps2",
                            format!(
                                "must be a finite number in [0, g = {}), got {e}",
                                gains.g_mps2
                            ),
                        ));
                    }
                }
                design.expected_mps2 = d.expected_mps2;
                if let (Some(e), Some(m)) = (d.expected_mps2, d.max_mps2.given()) {
                    if m < e {
                        return Err(bad(
                            "disturbance.max_mps2",
                            format!(
                                "{m} m/s² does not cover disturbance.expected_mps2 = {e} m/s²: \
                                 the estimate would sit at its limit (raise it, or \"auto\")"
                            ),
                        ));
                    }
                }
                // Stand-ins for "auto" (valid ones) until the design replaces them, so that the
                // given values are checked now, each by its own rule. An "auto" model stands in
                // as the one whose bandwidth limit is the higher at this rate (the ramp model
                // with the rate feedforward): a given bandwidth above it fits no model.
                let model = d.model.given().unwrap_or_else(|| {
                    let (c, r) = (DisturbanceModel::Constant, DisturbanceModel::Ramp);
                    if d.rate_feedforward
                        || r.max_bandwidth_radps(rate_hz) >= c.max_bandwidth_radps(rate_hz)
                    {
                        r
                    } else {
                        c
                    }
                });
                let o = ObserverConfig {
                    bandwidth_radps: d.bandwidth_radps.given().unwrap_or(1.0),
                    max_mps2: d.max_mps2.given().unwrap_or(0.0),
                    model,
                    rate_feedforward: d.rate_feedforward,
                };
                o.validate(gains.g_mps2, rate_hz)
                    .map_err(|e| bad("disturbance", e.to_string()))?;
                Some(o)
            }
            _ => None,
        };

        if raw.vehicles.is_empty() {
            return Err(bad("vehicle", "no [[vehicle]] given"));
        }
        let mut vehicles = Vec::with_capacity(raw.vehicles.len());
        let mut offsets = Vec::with_capacity(raw.vehicles.len());
        for (i, v) in raw.vehicles.iter().enumerate() {
            let key = |f: &str| format!("vehicle[{i}] ({}).{f}", v.name);
            if v.name.trim().is_empty() {
                return Err(bad(format!("vehicle[{i}].name"), "must not be empty"));
            }
            let address = LinkAddress::parse(&v.address).map_err(|r| bad(key("address"), r))?;
            let system_id = int_in(&key("system_id"), v.system_id, 0, 255)?;
            if system_id == 0 {
                return Err(bad(key("system_id"), "0 is the broadcast id"));
            }
            if system_id == gcs_system_id as i64 {
                return Err(bad(
                    key("system_id"),
                    format!("{system_id} is the GCS's own system id (service.gcs_system_id)"),
                ));
            }
            let component_id = int_in(&key("component_id"), v.component_id, 1, 255)? as u8;
            let signing_key = match v.signing_key_file.as_ref().or(s.signing_key_file.as_ref()) {
                None => None,
                Some(f) => {
                    let which = if v.signing_key_file.is_some() {
                        key("signing_key_file")
                    } else {
                        "service.signing_key_file".to_string()
                    };
                    let path = dir.join(f);
                    Some(
                        super::signing::SigningKey::load(&path)
                            .map_err(|e| bad(which, e.to_string()))?,
                    )
                }
            };
            let mass_kg = MASS_KG.check(&key("mass_kg"), v.mass_kg)?;
            let thrust_max_n = THRUST_MAX_N.check(&key("thrust_max_n"), v.thrust_max_n)?;
            let hover = mass_kg * gains.g_mps2;
            if thrust_max_n <= hover {
                return Err(bad(
                    key("thrust_max_n"),
                    format!("{thrust_max_n} N cannot lift {mass_kg} kg (hover needs {hover:.2} N)"),
                ));
            }
            let inertia = v.inertia_kgm2.unwrap_or([0.03, 0.03, 0.05]);
            for (a, x) in inertia.iter().enumerate() {
                INERTIA_KGM2.check(&format!("{}[{a}]", key("inertia_kgm2")), *x)?;
            }
            for (a, x) in v.origin_ned_m.iter().enumerate() {
                ORIGIN_M.check(&format!("{}[{a}]", key("origin_ned_m")), *x)?;
            }
            for (a, x) in v.offset_m.iter().enumerate() {
                OFFSET_M.check(&format!("{}[{a}]", key("offset_m")), *x)?;
            }
            for (j, other) in vehicles.iter().enumerate() {
                let o: &VehicleConfig = other;
                if o.name == v.name {
                    return Err(bad(key("name"), format!("duplicate of vehicle[{j}]")));
                }
                // Port 0 asks the OS for a free port each time: no clash possible.
                if o.address == address && matches!(address, LinkAddress::UdpIn(a) if a.port() != 0)
                {
                    return Err(bad(
                        key("address"),
                        format!("{address} is already vehicle[{j}] ({})'s link", o.name),
                    ));
                }
            }
            vehicles.push(VehicleConfig {
                name: v.name.clone(),
                address,
                system_id: system_id as u8,
                component_id,
                mass_kg,
                thrust_max_n,
                inertia_kgm2: Matrix3::from_diagonal(&Vector3::from(inertia)),
                origin_ned_m: Vector3::from(v.origin_ned_m),
                signing_key,
            });
            offsets.push((v.name.clone(), Vector3::from(v.offset_m)));
        }
        if min_separation_m > 0.0 {
            for (a, (na, da)) in offsets.iter().enumerate() {
                for (nb, db) in &offsets[a + 1..] {
                    let d = (da - db).norm();
                    if d < min_separation_m {
                        return Err(bad(
                            format!("vehicle[{a}] ({na}).offset_m"),
                            format!(
                                "{na} and {nb} are {d:.3} m apart in the formation, closer than \
                                 service.min_separation_m = {min_separation_m} m"
                            ),
                        ));
                    }
                }
            }
        }
        let names: Vec<String> = vehicles.iter().map(|v| v.name.clone()).collect();
        for (i, e) in raw.edges.iter().enumerate() {
            EDGE_K.check(&format!("edge[{i}] ({}-{}).k", e.a, e.b), e.k)?;
        }
        let edges: Vec<(String, String, f64)> = raw
            .edges
            .iter()
            .map(|e| (e.a.clone(), e.b.clone(), e.k))
            .collect();
        let graph = FormationGraph::from_named(names, &offsets, &edges)
            .map_err(|e| bad("edge", e.to_string()))?;

        let mut table = raw.reference;
        let accel_margin = match table.remove("accel_margin") {
            None => 0.1,
            Some(v) => v
                .as_float()
                .or_else(|| v.as_integer().map(|i| i as f64))
                .ok_or_else(|| bad("reference.accel_margin", "must be a number"))?,
        };
        let mut accel_margin = ACCEL_MARGIN.check("reference.accel_margin", accel_margin)?;
        let reference = if table.is_empty() {
            ReferenceKind::Hold
        } else {
            ReferenceKind::deserialize(toml::Value::Table(table))
                .map_err(|e| bad("reference", e.message().to_string()))?
        };
        design.accel_margin = accel_margin;
        auto::resolve(
            &mut design,
            &mut gains,
            &mut observer,
            &mut accel_margin,
            &vehicles,
            &graph,
            rate_hz,
            &reference,
        )?;
        if design.any() {
            // What the design chose meets the rules a given value meets, checked by the same
            // code (the stability check at rate_hz follows for both).
            gains.validate().map_err(|e| bad("gains", e.to_string()))?;
            if let Some(o) = &observer {
                o.validate(gains.g_mps2, rate_hz)
                    .map_err(|e| bad("disturbance", e.to_string()))?;
            }
        }
        let limit = accel_limit(&gains, observer.as_ref(), accel_margin);
        if limit <= 0.0 {
            return Err(bad(
                "disturbance.max_mps2",
                format!(
                    "with the compensation up to {} m/s², condition (26) leaves no room for \
                     the reference: √3 (kθ1 + kθ2) + max_mps2 must stay below g",
                    observer.map_or(0.0, |o| o.max_mps2)
                ),
            ));
        }
        ReferenceGenerator::new(reference.clone(), limit)
            .map_err(|e| bad("reference", e.to_string()))?;
        let models: Vec<VehicleModel> = vehicles
            .iter()
            .map(|v| VehicleModel {
                mass_kg: v.mass_kg,
                inertia_kgm2: v.inertia_kgm2,
                thrust_max_n: v.thrust_max_n,
            })
            .collect();
        check_stability(&gains, &graph, &models, observer.as_ref(), rate_hz)?;
        if safety.enabled {
            if min_separation_m > 0.0 && safety.min_separation_m > min_separation_m {
                return Err(bad(
                    "safety.min_separation_m",
                    format!(
                        "{} m is above service.min_separation_m = {min_separation_m} m: the guard \
                         would hold vehicles for flying a formation the service accepts",
                        safety.min_separation_m
                    ),
                ));
            }
            let sup = super::checks::sup_speed_mps(&reference);
            let share = super::checks::REFERENCE_SPEED_SHARE;
            if sup > share * safety.max_speed_mps {
                return Err(bad(
                    "reference",
                    format!(
                        "the reference reaches {sup:.2} m/s, above {:.0} % of \
                         safety.max_speed_mps = {} m/s",
                        share * 100.0,
                        safety.max_speed_mps
                    ),
                ));
            }
        }

        let decentralised = raw
            .decentralised
            .as_ref()
            .map(|d| {
                let names: Vec<String> = vehicles.iter().map(|v| v.name.clone()).collect();
                parse_decentralised(d, &names)
            })
            .transpose()?;
        let cfg = Config {
            decentralised,
            rate_hz,
            telemetry_rate_hz,
            gcs_system_id,
            gcs_component_id,
            stale_after_s,
            setpoint_warmup_s,
            command_timeout_s,
            command_retries,
            ready_timeout_s,
            status_every_s,
            max_rate_radps,
            api,
            api_token_file,
            api_cors_origin: s.api_cors_origin,
            autostart: s.autostart,
            takeoff: s.takeoff,
            ws_rate_hz,
            min_separation_m,
            observer,
            vehicles,
            graph,
            gains,
            reference,
            accel_margin,
            max_transition_s,
            land_timeout_s: 180.0,
            safety,
            law_threads: default_law_threads(),
            design,
        };
        if cfg.design.any() {
            // The designed gains pass what `PUT /api/gains` would ask of them, (16) included:
            // a given value's (16) failure is a warning, a design's would be a bug.
            super::checks::check_gains(&cfg.gains, &cfg).map_err(|e| bad(e.field, e.reason))?;
        }
        Ok(cfg)
    }

    /// The checks that tie several fields together, for a configuration changed in code after
    /// parsing (`gcs demo --scenario ground` builds its own from the demo file).
    pub fn check_derived(&self) -> Result<(), ConfigError> {
        self.gains
            .validate()
            .map_err(|e| bad("gains", e.to_string()))?;
        if let Some(o) = &self.observer {
            o.validate(self.gains.g_mps2, self.rate_hz)
                .map_err(|e| bad("disturbance", e.to_string()))?;
        }
        for (i, v) in self.vehicles.iter().enumerate() {
            let hover = v.mass_kg * self.gains.g_mps2;
            if v.thrust_max_n <= hover || v.thrust_max_n.is_nan() {
                return Err(bad(
                    format!("vehicle[{i}] ({}).thrust_max_n", v.name),
                    format!(
                        "{} N cannot lift {} kg (hover needs {hover:.2} N)",
                        v.thrust_max_n, v.mass_kg
                    ),
                ));
            }
        }
        let limit = self.accel_limit_mps2();
        if limit <= 0.0 {
            return Err(bad(
                "disturbance.max_mps2",
                "condition (26) leaves no room for the reference with this compensation",
            ));
        }
        ReferenceGenerator::new(self.reference.clone(), limit)
            .map_err(|e| bad("reference", e.to_string()))?;
        check_stability(
            &self.gains,
            &self.graph,
            &self.models(),
            self.observer.as_ref(),
            self.rate_hz,
        )?;
        if self.design.any() {
            super::checks::check_gains(&self.gains, self).map_err(|e| bad(e.field, e.reason))?;
        }
        Ok(())
    }

    /// The law's view of the vehicles.
    pub fn models(&self) -> Vec<VehicleModel> {
        self.vehicles
            .iter()
            .map(|v| VehicleModel {
                mass_kg: v.mass_kg,
                inertia_kgm2: v.inertia_kgm2,
                thrust_max_n: v.thrust_max_n,
            })
            .collect()
    }

    /// The flight plan this configuration starts from (reference, offsets, transition limit),
    /// as `gcs run` and `gcs agent` both fly it.
    pub fn flight_plan(&self) -> Result<crate::plan::FlightPlan, crate::plan::PlanError> {
        let mut plan = crate::plan::FlightPlan::new(
            self.reference.clone(),
            self.accel_limit_mps2(),
            self.graph.names().to_vec(),
            self.graph.offsets().to_vec(),
        )?;
        plan.set_max_transition_s(self.max_transition_s)?;
        Ok(plan)
    }

    /// `sup ‖v̇_dj‖` allowed: the (26) limit, less the disturbance compensation's share, less the
    /// margin.
    pub fn accel_limit_mps2(&self) -> f64 {
        accel_limit(&self.gains, self.observer.as_ref(), self.accel_margin)
    }

    pub fn edges(&self) -> &[Edge] {
        self.graph.edges()
    }
}

/// The law's discrete-time stability at the control rate (docs/stability.md): the gains, the
/// edge weights and the estimate's bandwidth together, refused naming the one at fault.
fn check_stability(
    gains: &Gains,
    graph: &FormationGraph,
    models: &[VehicleModel],
    observer: Option<&ObserverConfig>,
    rate_hz: f64,
) -> Result<(), ConfigError> {
    use crate::law::stability::{check, Parameter};
    check(gains, graph, models, observer, rate_hz)
        .map(|_| ())
        .map_err(|e| {
            let key = match &e.parameter {
                Parameter::Gain(name) => format!("gains.{name}"),
                Parameter::Edge { a, b } => format!("edge ({a}-{b}).k"),
                Parameter::AllEdges => "edge".into(),
                Parameter::Bandwidth => "disturbance.bandwidth_radps".into(),
                Parameter::Setup => "service.rate_hz".into(),
            };
            bad(key, e.to_string())
        })
}

fn parse_safety(r: &RawSafety) -> Result<SafetyConfig, ConfigError> {
    use ranges::*;
    let land = match r.action.as_str() {
        "hold" => false,
        "land" => true,
        other => {
            return Err(bad(
                "safety.action",
                format!("'{other}' is not hold or land"),
            ))
        }
    };
    let pair = |key: &str, v: [f64; 2]| -> Result<[f64; 2], ConfigError> {
        for (i, x) in v.iter().enumerate() {
            SAFETY_BOX_M.check(&format!("{key}[{i}]"), *x)?;
        }
        if v[0] >= v[1] {
            return Err(bad(
                key,
                format!(
                    "[{}, {}] is empty: the first must be below the second",
                    v[0], v[1]
                ),
            ));
        }
        Ok(v)
    };
    let c = SafetyConfig {
        enabled: r.enabled,
        land,
        max_speed_mps: SAFETY_SPEED_MPS.check("safety.max_speed_mps", r.max_speed_mps)?,
        max_tilt_deg: SAFETY_TILT_DEG.check("safety.max_tilt_deg", r.max_tilt_deg)?,
        min_altitude_m: SAFETY_ALTITUDE_M.check("safety.min_altitude_m", r.min_altitude_m)?,
        max_altitude_m: SAFETY_ALTITUDE_M.check("safety.max_altitude_m", r.max_altitude_m)?,
        north_m: pair("safety.geofence_north_m", r.geofence_north_m)?,
        east_m: pair("safety.geofence_east_m", r.geofence_east_m)?,
        min_separation_m: SAFETY_SEPARATION_M
            .check("safety.min_separation_m", r.min_separation_m)?,
        max_law_state_m: SAFETY_LAW_STATE_M.check("safety.max_law_state_m", r.max_law_state_m)?,
        persist_s: SAFETY_PERSIST_S.check("safety.persist_s", r.persist_s)?,
    };
    if c.min_altitude_m >= c.max_altitude_m {
        return Err(bad(
            "safety.min_altitude_m",
            format!(
                "{} m is not below safety.max_altitude_m = {} m",
                c.min_altitude_m, c.max_altitude_m
            ),
        ));
    }
    Ok(c)
}

/// The `section.key` set on line `line` (1-based) of a TOML text, for errors the TOML parser
/// reports by position only.
fn key_at(text: &str, line: usize) -> Option<String> {
    let mut section = String::new();
    for (i, l) in text.lines().enumerate() {
        let l = l.trim();
        if l.starts_with('[') {
            section = l.trim_matches(&['[', ']'][..]).trim().to_string();
        }
        if i + 1 == line {
            let (k, _) = l.split_once('=')?;
            let k = k.trim();
            return Some(if section.is_empty() {
                k.to_string()
            } else {
                format!("{section}.{k}")
            });
        }
    }
    None
}

/// `(g − √3 (kθ1 + kθ2) − max_mps2) (1 − margin)`: with `‖F − sat(d̂)‖ ≤ ‖F‖ + max_mps2`, this
/// keeps (26) for the realised control.
pub fn accel_limit(gains: &Gains, observer: Option<&ObserverConfig>, margin: f64) -> f64 {
    (gains.v_d_dot_limit_mps2() - observer.map_or(0.0, |o| o.max_mps2)) * (1.0 - margin)
}

#[cfg(test)]
mod tests {
    use super::*;

    const DEMO: &str = include_str!("../../../config/demo.toml");
    const SITL: &str = include_str!("../../../config/px4-sitl.toml");

    #[test]
    fn shipped_configs_parse() {
        let demo = Config::parse(DEMO).unwrap();
        assert_eq!(demo.vehicles.len(), 4);
        assert_eq!(demo.graph.edges().len(), 4);
        assert_eq!(demo.reference, ReferenceKind::PaperSinusoid);
        let sitl = Config::parse(SITL).unwrap();
        assert_eq!(sitl.vehicles.len(), 4);
        for (i, v) in sitl.vehicles.iter().enumerate() {
            assert_eq!(v.system_id as usize, i + 1);
            assert_eq!(
                v.address,
                LinkAddress::UdpIn(format!("127.0.0.1:{}", 14540 + i).parse().unwrap())
            );
            assert_eq!(v.thrust_max_n, 20.0);
            assert_eq!(v.mass_kg, 1.0);
        }
    }

    /// `[decentralised]` is read and every field checked, each error naming its key.
    #[test]
    fn the_decentralised_section_is_checked_key_by_key() {
        let with = |section: &str| Config::parse(&format!("{DEMO}\n[decentralised]\n{section}"));
        assert!(Config::parse(DEMO).unwrap().decentralised.is_none());
        let c = with(
            "fleet = \"f-1\"\nepoch_unix_s = 1.8e9\nlisten = [\"tcp/127.0.0.1:7447\"]\n\
             connect = [\"tcp/127.0.0.1:7448\", \"tcp/10.0.0.2:7447\"]",
        )
        .unwrap();
        assert_eq!(
            c.decentralised,
            Some(Decentralised {
                fleet: "f-1".into(),
                epoch_unix_s: 1.8e9,
                listen: vec!["tcp/127.0.0.1:7447".into()],
                connect: vec!["tcp/127.0.0.1:7448".into(), "tcp/10.0.0.2:7447".into()],
                agents: BTreeMap::new(),
            })
        );
        // Each agent's session, by vehicle name.
        let head = "fleet = \"f\"\nepoch_unix_s = 1.8e9\nlisten = [\"tcp/127.0.0.1:1\"]\n";
        let c = with(&format!(
            "{head}[decentralised.agents.uav1]\nlisten = [\"tcp/127.0.0.1:2\"]\n\
             [decentralised.agents.uav2]\nmode = \"client\"\nconnect = [\"tcp/10.0.0.9:7447\"]"
        ))
        .unwrap();
        let agents = c.decentralised.unwrap().agents;
        assert_eq!(
            agents["uav1"],
            AgentSession {
                client: false,
                listen: vec!["tcp/127.0.0.1:2".into()],
                connect: vec![],
            }
        );
        assert!(agents["uav2"].client);
        assert_eq!(agents.len(), 2);
        for (agent, key, says) in [
            (
                "[decentralised.agents.uav9]\nlisten = [\"tcp/127.0.0.1:2\"]",
                "decentralised.agents.uav9",
                "no such vehicle; the vehicles are: uav1",
            ),
            (
                "[decentralised.agents.uav1]\nmode = \"router\"\nconnect = [\"tcp/127.0.0.1:2\"]",
                "decentralised.agents.uav1.mode",
                "expected \"peer\" or \"client\"",
            ),
            (
                "[decentralised.agents.uav1]\nmode = \"client\"\nlisten = [\"tcp/127.0.0.1:2\"]",
                "decentralised.agents.uav1",
                "a client talks only to its router",
            ),
            (
                "[decentralised.agents.uav1]\nconnect = []",
                "decentralised.agents.uav1",
                "no Zenoh endpoint",
            ),
            (
                "[decentralised.agents.uav1]\nconnect = [\"tcp/x:1\"]",
                "decentralised.agents.uav1.connect",
                "expected tcp/IP:PORT",
            ),
        ] {
            let e = with(&format!("{head}{agent}")).unwrap_err();
            assert_eq!(e.key, key, "{agent}: {e}");
            assert!(e.reason.contains(says), "{agent}: {e}");
        }
        for (section, key, says) in [
            (
                "fleet = \"a b\"\nepoch_unix_s = 1.8e9\nlisten = [\"tcp/127.0.0.1:1\"]",
                "decentralised.fleet",
                "only letters, digits",
            ),
            (
                "fleet = \"f\"\nepoch_unix_s = -1.0\nlisten = [\"tcp/127.0.0.1:1\"]",
                "decentralised.epoch_unix_s",
                "",
            ),
            (
                "fleet = \"f\"\nepoch_unix_s = 1.8e9\nlisten = [\"udp/127.0.0.1:1\"]",
                "decentralised.listen",
                "expected tcp/IP:PORT",
            ),
            (
                "fleet = \"f\"\nepoch_unix_s = 1.8e9\nconnect = [\"tcp/localhost:1\"]",
                "decentralised.connect",
                "expected tcp/IP:PORT",
            ),
            (
                "fleet = \"f\"\nepoch_unix_s = 1.8e9",
                "decentralised",
                "no Zenoh endpoint",
            ),
        ] {
            let e = with(section).unwrap_err();
            assert_eq!(e.key, key, "{section}: {e}");
            assert!(e.reason.contains(says), "{section}: {e}");
        }
        let e = with("fleet = \"f\"\nepoch_unix_s = 1.8e9\nlisten = []\nrouter = 1").unwrap_err();
        assert!(e.reason.contains("unknown field `router`"), "{e}");
        let e = with("epoch_unix_s = 1.8e9\nlisten = [\"tcp/127.0.0.1:1\"]").unwrap_err();
        assert!(e.reason.contains("missing field `fleet`"), "{e}");
    }

    #[test]
    fn the_disturbance_model_is_chosen_by_name_and_bounds_its_bandwidth() {
        let sitl = |model: &str, bw: f64| {
            // The shipped file names its model and feedforward already: keep only those under
            // test.
            let text: String = SITL
                .lines()
                .filter(|l| !l.starts_with("model =") && !l.starts_with("rate_feedforward"))
                .map(|l| {
                    if l.starts_with("bandwidth_radps") {
                        format!("bandwidth_radps = {bw}\n{model}\n")
                    } else {
                        format!("{l}\n")
                    }
                })
                .collect();
            Config::parse(&text)
        };
        let ramp = sitl("model = \"ramp\"", 8.0).unwrap().observer.unwrap();
        assert_eq!(ramp.model, DisturbanceModel::Ramp);
        assert_eq!(ramp.bandwidth_radps, 8.0);
        let constant = sitl("model = \"constant\"", 12.0)
            .unwrap()
            .observer
            .unwrap();
        assert_eq!(constant.model, DisturbanceModel::Constant);
        let default = sitl("", 3.0).unwrap().observer.unwrap();
        assert_eq!(default.model, DisturbanceModel::Constant);
        // px4-sitl.toml runs at 100 Hz: the ramp model may go to 18 rad/s there.
        assert!(sitl("model = \"ramp\"", 12.0).is_ok());
        let e = sitl("model = \"ramp\"", 19.0).unwrap_err();
        assert_eq!(e.key, "disturbance");
        assert!(
            e.reason.contains("(0, 18]")
                && e.reason.contains("ramp")
                && e.reason.contains("100 Hz"),
            "{e}"
        );
        let e = sitl("model = \"quadratic\"", 3.0).unwrap_err();
        assert!(
            e.key.starts_with("line") && e.key.contains("disturbance.model"),
            "{e}"
        );
        assert!(e.reason.contains("quadratic"), "{e}");
        // The rate feedforward: off unless asked for, and only with the model that has a rate.
        assert!(!ramp.rate_feedforward);
        let ff = sitl("model = \"ramp\"\nrate_feedforward = true", 9.0)
            .unwrap()
            .observer
            .unwrap();
        assert!(ff.rate_feedforward);
        let e = sitl("model = \"constant\"\nrate_feedforward = true", 3.0).unwrap_err();
        assert_eq!(e.key, "disturbance");
        assert!(
            e.reason.contains("rate_feedforward needs model = \"ramp\""),
            "{e}"
        );
    }

    fn with(replace: &str, by: &str) -> Result<Config, ConfigError> {
        assert!(DEMO.contains(replace), "fixture lacks {replace}");
        Config::parse(&DEMO.replacen(replace, by, 1))
    }

    #[test]
    fn errors_name_the_key_and_the_reason() {
        let e = with("mass_kg = 3.0", "mass_kg = -3.0").unwrap_err();
        assert_eq!(e.key, "vehicle[0] (uav1).mass_kg");
        assert!(e.reason.contains("in (0, 10000]"), "{e}");
        let e = with(
            "address = \"udpin:127.0.0.1:14540\"",
            "address = \"tcpout:1.2.3.4:5\"",
        )
        .unwrap_err();
        assert!(
            e.key.ends_with(".address") && e.reason.contains("not built"),
            "{e}"
        );
        let e = with("system_id = 1", "system_id = 255").unwrap_err();
        assert!(e.reason.contains("GCS's own"), "{e}");
        let e = with("b = \"uav2\"", "b = \"uav9\"").unwrap_err();
        assert_eq!(e.key, "edge");
        assert!(e.reason.contains("unknown vehicle 'uav9'"), "{e}");
        let e = with("rate_hz = 50", "rate_hz = 0").unwrap_err();
        assert_eq!(e.key, "service.rate_hz");
        let e = with("kind = \"paper_sinusoid\"", "kind = \"warp\"").unwrap_err();
        assert_eq!(e.key, "reference");
        assert!(e.reason.contains("warp"), "{e}");
        let e = with("gcs_system_id = 255", "gcs_system_id = \"x\"").unwrap_err();
        assert!(e.key.starts_with("line"), "{e}");
        let e = with("thrust_max_n = 64.0", "thrust_max_n = 20.0").unwrap_err();
        assert!(e.reason.contains("cannot lift"), "{e}");
        let e = with("k_theta1 = 2.0", "k_theta1 = 4.0").unwrap_err();
        assert_eq!(e.key, "gains");
        assert!(e.reason.contains("(26)"), "{e}");
    }

    #[test]
    fn a_too_fast_initial_reference_is_refused() {
        let text = DEMO.replace(
            "kind = \"paper_sinusoid\"",
            "kind = \"sinusoid\"\noffset_mps = [0.0, 0.0, 0.0]\namplitude_mps = [5.0, 0.0, 0.0]\nomega_radps = [1.0, 0.0, 0.0]",
        );
        let e = Config::parse(&text).unwrap_err();
        assert_eq!(e.key, "reference");
        assert!(e.reason.contains("(26)"), "{e}");
    }

    #[test]
    fn unknown_keys_are_refused() {
        let e = with("rate_hz = 50", "rate_hz = 50\nrate_khz = 1").unwrap_err();
        assert!(e.reason.contains("rate_khz"), "{e}");
    }
}
