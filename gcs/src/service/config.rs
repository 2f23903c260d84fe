//! The service's configuration file (TOML): vehicles and their links, the formation, the gains, the
//! control rate and the initial reference. Everything is checked before anything is sent, and
//! every error names the key and the reason.

use std::net::SocketAddr;
use std::path::Path;

use nalgebra::{Matrix3, Vector3};
use serde::Deserialize;

use crate::law::{Edge, FormationGraph, Gains, ReferenceGenerator, ReferenceKind, VehicleModel};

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
    gains: Option<Gains>,
    #[serde(default, rename = "vehicle")]
    vehicles: Vec<RawVehicle>,
    #[serde(default, rename = "edge")]
    edges: Vec<RawEdge>,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields, default)]
struct RawService {
    rate_hz: f64,
    telemetry_rate_hz: f64,
    gcs_system_id: u8,
    gcs_component_id: u8,
    stale_after_s: f64,
    setpoint_warmup_s: f64,
    command_timeout_s: f64,
    command_retries: u32,
    ready_timeout_s: f64,
    status_every_s: f64,
    max_rate_radps: f64,
    api: Option<String>,
}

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
            api: None,
        }
    }
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawVehicle {
    name: String,
    address: String,
    system_id: u8,
    #[serde(default = "default_component")]
    component_id: u8,
    mass_kg: f64,
    thrust_max_n: f64,
    #[serde(default)]
    inertia_kgm2: Option<[f64; 3]>,
    #[serde(default)]
    origin_ned_m: [f64; 3],
    offset_m: [f64; 3],
}

fn default_component() -> u8 {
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
    pub api: Option<SocketAddr>,
    pub vehicles: Vec<VehicleConfig>,
    pub graph: FormationGraph,
    pub gains: Gains,
    pub reference: ReferenceKind,
    pub accel_margin: f64,
}

impl Config {
    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| bad(path.display().to_string(), e.to_string()))?;
        Self::parse(&text)
    }

    /// Parses and validates a configuration text.
    pub fn parse(text: &str) -> Result<Self, ConfigError> {
        let raw: RawFile = toml::from_str(text).map_err(|e| {
            let msg = e.message().to_string();
            let key = e
                .span()
                .map(|s| {
                    let line = text[..s.start].lines().count().max(1);
                    format!("line {line}")
                })
                .unwrap_or_else(|| "config".into());
            bad(key, msg)
        })?;
        let s = raw.service;
        positive("service.rate_hz", s.rate_hz)?;
        if s.rate_hz > 1000.0 {
            return Err(bad(
                "service.rate_hz",
                format!(
                    "{} Hz is above the 1000 Hz this service supports",
                    s.rate_hz
                ),
            ));
        }
        positive("service.telemetry_rate_hz", s.telemetry_rate_hz)?;
        if s.telemetry_rate_hz < s.rate_hz {
            return Err(bad(
                "service.telemetry_rate_hz",
                format!(
                    "{} Hz is below service.rate_hz = {} Hz: the law would run on repeated samples",
                    s.telemetry_rate_hz, s.rate_hz
                ),
            ));
        }
        positive("service.stale_after_s", s.stale_after_s)?;
        positive("service.setpoint_warmup_s", s.setpoint_warmup_s)?;
        positive("service.command_timeout_s", s.command_timeout_s)?;
        positive("service.ready_timeout_s", s.ready_timeout_s)?;
        positive("service.status_every_s", s.status_every_s)?;
        positive("service.max_rate_radps", s.max_rate_radps)?;
        if s.gcs_system_id == 0 {
            return Err(bad(
                "service.gcs_system_id",
                "0 is the broadcast id; use 255 or another free id",
            ));
        }
        let api = s
            .api
            .as_deref()
            .map(|a| {
                a.parse::<SocketAddr>()
                    .map_err(|e| bad("service.api", format!("'{a}': {e}")))
            })
            .transpose()?;

        let gains = raw.gains.unwrap_or_else(Gains::paper);
        gains.validate().map_err(|e| bad("gains", e.to_string()))?;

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
            if v.system_id == 0 {
                return Err(bad(key("system_id"), "0 is the broadcast id"));
            }
            if v.system_id == s.gcs_system_id {
                return Err(bad(
                    key("system_id"),
                    format!(
                        "{} is the GCS's own system id (service.gcs_system_id)",
                        v.system_id
                    ),
                ));
            }
            positive(&key("mass_kg"), v.mass_kg)?;
            positive(&key("thrust_max_n"), v.thrust_max_n)?;
            let hover = v.mass_kg * gains.g_mps2;
            if v.thrust_max_n <= hover {
                return Err(bad(
                    key("thrust_max_n"),
                    format!(
                        "{} N cannot lift {} kg (hover needs {hover:.2} N)",
                        v.thrust_max_n, v.mass_kg
                    ),
                ));
            }
            let inertia = v.inertia_kgm2.unwrap_or([0.03, 0.03, 0.05]);
            for (a, x) in inertia.iter().enumerate() {
                positive(&format!("{}[{a}]", key("inertia_kgm2")), *x)?;
            }
            for (a, x) in v.origin_ned_m.iter().chain(v.offset_m.iter()).enumerate() {
                if !x.is_finite() {
                    let f = if a < 3 { "origin_ned_m" } else { "offset_m" };
                    return Err(bad(key(f), "must be finite"));
                }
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
                system_id: v.system_id,
                component_id: v.component_id,
                mass_kg: v.mass_kg,
                thrust_max_n: v.thrust_max_n,
                inertia_kgm2: Matrix3::from_diagonal(&Vector3::from(inertia)),
                origin_ned_m: Vector3::from(v.origin_ned_m),
            });
            offsets.push((v.name.clone(), Vector3::from(v.offset_m)));
        }
        let names: Vec<String> = vehicles.iter().map(|v| v.name.clone()).collect();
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
        if !(accel_margin.is_finite() && (0.0..1.0).contains(&accel_margin)) {
            return Err(bad("reference.accel_margin", "must be in [0, 1)"));
        }
        let reference = if table.is_empty() {
            ReferenceKind::Hold
        } else {
            ReferenceKind::deserialize(toml::Value::Table(table))
                .map_err(|e| bad("reference", e.message().to_string()))?
        };
        let limit = gains.v_d_dot_limit_mps2() * (1.0 - accel_margin);
        ReferenceGenerator::new(reference.clone(), limit)
            .map_err(|e| bad("reference", e.to_string()))?;

        Ok(Config {
            rate_hz: s.rate_hz,
            telemetry_rate_hz: s.telemetry_rate_hz,
            gcs_system_id: s.gcs_system_id,
            gcs_component_id: s.gcs_component_id,
            stale_after_s: s.stale_after_s,
            setpoint_warmup_s: s.setpoint_warmup_s,
            command_timeout_s: s.command_timeout_s,
            command_retries: s.command_retries,
            ready_timeout_s: s.ready_timeout_s,
            status_every_s: s.status_every_s,
            max_rate_radps: s.max_rate_radps,
            api,
            vehicles,
            graph,
            gains,
            reference,
            accel_margin,
        })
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

    /// `sup ‖v̇_d‖` allowed: the (26) limit less the margin.
    pub fn accel_limit_mps2(&self) -> f64 {
        self.gains.v_d_dot_limit_mps2() * (1.0 - self.accel_margin)
    }

    pub fn edges(&self) -> &[Edge] {
        self.graph.edges()
    }
}

fn positive(key: &str, x: f64) -> Result<(), ConfigError> {
    if x.is_finite() && x > 0.0 {
        Ok(())
    } else {
        Err(bad(key, format!("must be a finite number > 0, got {x}")))
    }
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

    fn with(replace: &str, by: &str) -> Result<Config, ConfigError> {
        assert!(DEMO.contains(replace), "fixture lacks {replace}");
        Config::parse(&DEMO.replacen(replace, by, 1))
    }

    #[test]
    fn errors_name_the_key_and_the_reason() {
        let e = with("mass_kg = 3.0", "mass_kg = -3.0").unwrap_err();
        assert_eq!(e.key, "vehicle[0] (uav1).mass_kg");
        assert!(e.reason.contains("> 0"));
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
