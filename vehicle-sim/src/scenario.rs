//! Who flies: the built-in scenarios (`ground`, `hover`, `paper`), the airframes they fly
//! (`quad`, `paper`, `px4-sih`), and scenario files (TOML) that set masses, inertias, limits,
//! spawn states, local origins, wind and faults per vehicle.
//!
//! The result is plain data, a list of [`VehicleSpec`] plus the wind and scheduled faults, which
//! [`crate::SimConfig`] carries and a caller may still edit before starting the simulator.
//! Every number of a file is checked against its range (`bounds.rs`) with the key in the error.
//! `vehicle-sim/scenarios/example.toml` documents the file format field by field.

use std::path::Path;

use nalgebra::{Matrix3, UnitQuaternion, Vector3};
use serde::Deserialize;

use crate::bounds::{self, Bound};
use crate::commander::FlightMode;
use crate::faults::{Fault, ScheduledFault};
use crate::model::RigidBodyState;
use crate::rate_control::RateGains;
use crate::vehicle::Airframe;
use crate::wind::WindConfig;

/// One vehicle as the simulator starts it.
#[derive(Debug, Clone, PartialEq)]
pub struct VehicleSpec {
    pub airframe: Airframe,
    pub rate_gains: RateGains,
    /// Initial state in the common NED frame (the truth frame).
    pub spawn: RigidBodyState,
    /// Origin of the vehicle's local frame (what LOCAL_POSITION_NED and HOME_POSITION are
    /// relative to), in the common frame. PX4 SITL puts it at each vehicle's spawn point.
    pub origin_ned_m: Vector3<f64>,
    /// Hold the spawn state until armed in OFFBOARD with a setpoint (the paper's initial state).
    pub frozen_until_offboard: bool,
    pub armed: bool,
    pub mode: FlightMode,
}

impl VehicleSpec {
    /// A vehicle of the given airframe at rest at `p_ned_m`, disarmed in Hold, local frame at
    /// the spawn point, with the default rate gains.
    pub fn at_rest(airframe: Airframe, p_ned_m: Vector3<f64>) -> Self {
        Self::of_kind_at_rest(AirframeKind::Quad, p_ned_m).with_airframe(airframe)
    }

    /// A vehicle of the airframe `kind` (its airframe and rate gains) at rest at `p_ned_m`,
    /// disarmed in Hold, local frame at the spawn point.
    pub fn of_kind_at_rest(kind: AirframeKind, p_ned_m: Vector3<f64>) -> Self {
        Self {
            airframe: kind.airframe(),
            rate_gains: kind.rate_gains(),
            spawn: RigidBodyState::at_rest(p_ned_m),
            origin_ned_m: p_ned_m,
            frozen_until_offboard: false,
            armed: false,
            mode: FlightMode::Hold,
        }
    }

    fn with_airframe(mut self, airframe: Airframe) -> Self {
        self.airframe = airframe;
        self
    }
}

/// The airframes a scenario can fly, as named on the command line and in files.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum AirframeKind {
    /// 1.5 kg quadrotor close to PX4's SITL iris ([`Airframe::quad`]).
    Quad,
    /// The paper's 3 kg vehicle, no ground ([`Airframe::paper`]).
    Paper,
    /// PX4 v1.15 SIH's default quadrotor with PX4's default rate gains ([`crate::px4_sih`]).
    Px4Sih,
}

impl AirframeKind {
    pub fn airframe(self) -> Airframe {
        match self {
            AirframeKind::Quad => Airframe::quad(),
            AirframeKind::Paper => Airframe::paper(),
            AirframeKind::Px4Sih => Airframe::px4_sih(),
        }
    }

    /// The rate-loop gains this airframe flies with unless a scenario sets its own.
    pub fn rate_gains(self) -> RateGains {
        match self {
            AirframeKind::Quad | AirframeKind::Paper => RateGains::default(),
            AirframeKind::Px4Sih => crate::px4_sih::rate_gains(),
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            AirframeKind::Quad => "quad",
            AirframeKind::Paper => "paper",
            AirframeKind::Px4Sih => "px4-sih",
        }
    }
}

impl std::str::FromStr for AirframeKind {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "quad" => Ok(Self::Quad),
            "paper" => Ok(Self::Paper),
            "px4-sih" => Ok(Self::Px4Sih),
            other => Err(format!(
                "unknown airframe {other:?}: expected quad, paper or px4-sih"
            )),
        }
    }
}

/// Built-in scenarios and the file form, as named on the command line.
#[derive(Debug, Clone, PartialEq)]
pub enum ScenarioKind {
    Ground,
    Hover,
    Paper,
    File(std::path::PathBuf),
}

impl std::str::FromStr for ScenarioKind {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        Ok(match s {
            "ground" => Self::Ground,
            "hover" => Self::Hover,
            "paper" => Self::Paper,
            path if path.ends_with(".toml") => Self::File(path.into()),
            other => {
                return Err(format!(
                    "unknown scenario {other:?}: expected ground, hover, paper or a FILE.toml"
                ))
            }
        })
    }
}

/// Spacing of the `ground` and `hover` grids, m.
pub const GRID_SPACING_M: f64 = 3.0;
/// Altitude of the `hover` scenario, m above the ground.
pub const HOVER_ALTITUDE_M: f64 = 10.0;

/// Grid position of vehicle `i` of `n`: rows of ⌈√n⌉ along north, columns along east.
pub fn grid_position(i: usize, n: usize, spacing_m: f64) -> Vector3<f64> {
    let cols = (n as f64).sqrt().ceil().max(1.0) as usize;
    Vector3::new(
        (i / cols) as f64 * spacing_m,
        (i % cols) as f64 * spacing_m,
        0.0,
    )
}

/// Where vehicle `i` of `n` of airframe `kind` starts on the ground. PX4 SIH vehicles all start
/// at the one home every SIH instance has (SIH_LOC_LAT0/LON0/H0), so they share a point and a
/// local origin; the others stand on a grid.
fn ground_point(kind: AirframeKind, i: usize, n: usize) -> Vector3<f64> {
    match kind {
        AirframeKind::Px4Sih => Vector3::zeros(),
        AirframeKind::Quad | AirframeKind::Paper => grid_position(i, n, GRID_SPACING_M),
    }
}

/// `n` disarmed quadrotors on the ground, on a grid.
pub fn ground(n: usize) -> Vec<VehicleSpec> {
    ground_with(n, AirframeKind::Quad)
}

/// `n` disarmed vehicles of airframe `kind` on the ground (a grid, or SIH's single home).
pub fn ground_with(n: usize, kind: AirframeKind) -> Vec<VehicleSpec> {
    (0..n)
        .map(|i| VehicleSpec::of_kind_at_rest(kind, ground_point(kind, i, n)))
        .collect()
}

/// `n` quadrotors armed in Hold at 10 m above a grid (for load tests and demos that start
/// in the air).
pub fn hover(n: usize) -> Vec<VehicleSpec> {
    hover_with(n, AirframeKind::Quad)
}

/// `n` vehicles of airframe `kind` armed in Hold at 10 m above their ground points.
pub fn hover_with(n: usize, kind: AirframeKind) -> Vec<VehicleSpec> {
    (0..n)
        .map(|i| {
            let mut spec = VehicleSpec::of_kind_at_rest(kind, ground_point(kind, i, n));
            spec.spawn.p_m.z = -HOVER_ALTITUDE_M;
            spec.armed = true;
            spec
        })
        .collect()
}

/// Table I's initial positions, NED m.
pub const PAPER_P0_M: [[f64; 3]; 4] = [
    [14.0, 0.0, 2.0],
    [10.0, -1.0, 2.0],
    [6.0, 0.0, -2.0],
    [9.0, -4.0, 1.0],
];
/// Table I's initial velocities, NED m/s.
pub const PAPER_V0_MPS: [[f64; 3]; 4] = [
    [-0.1, 0.9, -0.1],
    [-0.5, -0.8, 0.3],
    [-0.2, 0.4, -0.4],
    [0.8, -0.1, 0.1],
];

/// The first `n` (1..=4) vehicles of the paper's Section VII: Table I's states, level, held
/// frozen until flown in offboard, in one common frame (local origin 0), no ground.
pub fn paper(n: usize) -> Result<Vec<VehicleSpec>, String> {
    if !(1..=4).contains(&n) {
        return Err(format!("the paper scenario has 4 vehicles, asked for {n}"));
    }
    Ok((0..n)
        .map(|i| VehicleSpec {
            airframe: Airframe::paper(),
            rate_gains: RateGains::default(),
            spawn: RigidBodyState {
                v_mps: Vector3::from(PAPER_V0_MPS[i]),
                ..RigidBodyState::at_rest(Vector3::from(PAPER_P0_M[i]))
            },
            origin_ned_m: Vector3::zeros(),
            frozen_until_offboard: true,
            armed: false,
            mode: FlightMode::Hold,
        })
        .collect())
}

/// Where local frames start, for the scenarios that place vehicles on a grid.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum LocalOrigin {
    /// Each vehicle's own spawn point on the ground (PX4 SITL).
    Spawn,
    /// The common frame's origin for every vehicle.
    Common,
}

impl std::str::FromStr for LocalOrigin {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "spawn" => Ok(Self::Spawn),
            "common" => Ok(Self::Common),
            _ => Err(format!(
                "unknown local origin {s:?}: expected spawn or common"
            )),
        }
    }
}

/// Applies a local-origin choice to every vehicle.
pub fn set_local_origin(specs: &mut [VehicleSpec], origin: LocalOrigin) {
    for s in specs {
        s.origin_ned_m = match origin {
            LocalOrigin::Common => Vector3::zeros(),
            LocalOrigin::Spawn => {
                let mut o = s.spawn.p_m;
                o.z = s.airframe.ground_z_m.unwrap_or(0.0);
                o
            }
        };
    }
}

/// A scenario read from a file.
#[derive(Debug, Clone, PartialEq)]
pub struct ScenarioFile {
    pub vehicles: Vec<VehicleSpec>,
    pub wind: Option<WindConfig>,
    pub faults: Vec<ScheduledFault>,
}

#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields)]
struct AirframeFields {
    /// `preset` is the older name of the key.
    #[serde(alias = "preset")]
    airframe: Option<String>,
    mass_kg: Option<f64>,
    inertia_kgm2: Option<[f64; 3]>,
    thrust_max_n: Option<f64>,
    torque_max_nm: Option<[f64; 3]>,
    motor_tau_s: Option<f64>,
    drag_n_per_mps: Option<f64>,
    angular_drag_nm_per_radps: Option<f64>,
    ground: Option<bool>,
    ground_z_m: Option<f64>,
    gravity_mps2: Option<f64>,
    rate_p: Option<[f64; 3]>,
    rate_i: Option<[f64; 3]>,
    rate_d: Option<[f64; 3]>,
    rate_ff: Option<[f64; 3]>,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
struct VehicleFields {
    position_ned_m: [f64; 3],
    #[serde(default)]
    velocity_ned_mps: [f64; 3],
    #[serde(default)]
    yaw_deg: f64,
    #[serde(default)]
    rates_radps: [f64; 3],
    origin_ned_m: Option<[f64; 3]>,
    #[serde(default)]
    frozen_until_offboard: bool,
    #[serde(default)]
    armed: bool,
    mode: Option<String>,
    #[serde(flatten)]
    airframe: AirframeFields,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
struct FaultFields {
    kind: String,
    /// Read as a number so that a negative or fractional index is refused with the key's name.
    vehicle: f64,
    at_s: f64,
    duration_s: Option<f64>,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
struct FileFields {
    local_origin: Option<LocalOrigin>,
    #[serde(default)]
    defaults: AirframeFields,
    #[serde(default, rename = "vehicle")]
    vehicles: Vec<VehicleFields>,
    wind: Option<WindConfig>,
    #[serde(default, rename = "fault")]
    faults: Vec<FaultFields>,
}

fn checked(what: &str, key: &str, b: Bound, v: f64) -> Result<f64, String> {
    b.check(&format!("{what}: {key}"), v)
}

fn checked3(what: &str, key: &str, b: Bound, v: [f64; 3]) -> Result<Vector3<f64>, String> {
    for (i, x) in v.iter().enumerate() {
        b.check(&format!("{what}: {key}[{i}]"), *x)?;
    }
    Ok(Vector3::from(v))
}

fn apply_airframe(
    base: &AirframeFields,
    over: &AirframeFields,
    what: &str,
) -> Result<(Airframe, RateGains), String> {
    let pick = |f: fn(&AirframeFields) -> Option<f64>| f(over).or(f(base));
    let pick3 = |f: fn(&AirframeFields) -> Option<[f64; 3]>| f(over).or(f(base));
    let kind: AirframeKind = over
        .airframe
        .as_deref()
        .or(base.airframe.as_deref())
        .unwrap_or("quad")
        .parse()
        .map_err(|e| format!("{what}: airframe: {e}"))?;
    let mut a = kind.airframe();
    if let Some(m) = pick(|f| f.mass_kg) {
        a.params.mass_kg = checked(what, "mass_kg", bounds::MASS_KG, m)?;
    }
    if let Some(i) = pick3(|f| f.inertia_kgm2) {
        a.params.inertia_kgm2 =
            Matrix3::from_diagonal(&checked3(what, "inertia_kgm2", bounds::INERTIA_KGM2, i)?);
    }
    if let Some(t) = pick(|f| f.thrust_max_n) {
        a.params.thrust_max_n = checked(what, "thrust_max_n", bounds::THRUST_MAX_N, t)?;
    }
    if let Some(t) = pick3(|f| f.torque_max_nm) {
        a.params.torque_max_nm = checked3(what, "torque_max_nm", bounds::TORQUE_MAX_NM, t)?;
    }
    if let Some(t) = pick(|f| f.motor_tau_s) {
        a.motor_tau_s = checked(what, "motor_tau_s", bounds::MOTOR_TAU_S, t)?;
    }
    if let Some(d) = pick(|f| f.drag_n_per_mps) {
        a.drag_n_per_mps = checked(what, "drag_n_per_mps", bounds::DRAG_N_PER_MPS, d)?;
    }
    if let Some(d) = pick(|f| f.angular_drag_nm_per_radps) {
        a.angular_drag_nm_per_radps = checked(
            what,
            "angular_drag_nm_per_radps",
            bounds::ANGULAR_DRAG_NM_PER_RADPS,
            d,
        )?;
    }
    if let Some(g) = pick(|f| f.gravity_mps2) {
        a.params.gravity_mps2 = checked(what, "gravity_mps2", bounds::GRAVITY_MPS2, g)?;
    }
    let ground = over.ground.or(base.ground);
    let ground_z = pick(|f| f.ground_z_m)
        .map(|z| checked(what, "ground_z_m", bounds::GROUND_Z_M, z))
        .transpose()?;
    a.ground_z_m = match (ground, ground_z) {
        (Some(false), _) => None,
        (_, Some(z)) => Some(z),
        (Some(true), None) => Some(0.0),
        (None, None) => a.ground_z_m,
    };
    let mut gains = kind.rate_gains();
    if let Some(v) = pick3(|f| f.rate_p) {
        gains.p = checked3(what, "rate_p", bounds::RATE_P, v)?;
    }
    if let Some(v) = pick3(|f| f.rate_i) {
        gains.i = checked3(what, "rate_i", bounds::RATE_I, v)?;
    }
    if let Some(v) = pick3(|f| f.rate_d) {
        gains.d = checked3(what, "rate_d", bounds::RATE_D, v)?;
    }
    if let Some(v) = pick3(|f| f.rate_ff) {
        gains.ff = checked3(what, "rate_ff", bounds::RATE_FF, v)?;
    }
    validate_airframe(&a, what)?;
    Ok((a, gains))
}

/// Checks that an airframe can be simulated, naming the field, its range and the value.
pub fn validate_airframe(a: &Airframe, what: &str) -> Result<(), String> {
    let p = &a.params;
    checked(what, "mass_kg", bounds::MASS_KG, p.mass_kg)?;
    let d = p.inertia_kgm2.diagonal();
    checked3(what, "inertia_kgm2", bounds::INERTIA_KGM2, [d.x, d.y, d.z])?;
    let off_diagonal = (0..3).any(|r| (0..3).any(|c| r != c && p.inertia_kgm2[(r, c)] != 0.0));
    if off_diagonal {
        return Err(format!(
            "{what}: the inertia must be diagonal (body principal axes)"
        ));
    }
    checked(what, "thrust_max_n", bounds::THRUST_MAX_N, p.thrust_max_n)?;
    let t = p.torque_max_nm;
    checked3(
        what,
        "torque_max_nm",
        bounds::TORQUE_MAX_NM,
        [t.x, t.y, t.z],
    )?;
    checked(what, "motor_tau_s", bounds::MOTOR_TAU_S, a.motor_tau_s)?;
    checked(
        what,
        "drag_n_per_mps",
        bounds::DRAG_N_PER_MPS,
        a.drag_n_per_mps,
    )?;
    checked(
        what,
        "angular_drag_nm_per_radps",
        bounds::ANGULAR_DRAG_NM_PER_RADPS,
        a.angular_drag_nm_per_radps,
    )?;
    checked(what, "gravity_mps2", bounds::GRAVITY_MPS2, p.gravity_mps2)?;
    if let Some(z) = a.ground_z_m {
        checked(what, "ground_z_m", bounds::GROUND_Z_M, z)?;
    }
    Ok(())
}

/// Checks a whole vehicle: its airframe, rate gains, spawn state and local origin.
pub fn validate_spec(spec: &VehicleSpec, what: &str) -> Result<(), String> {
    validate_airframe(&spec.airframe, what)?;
    let g = &spec.rate_gains;
    for (key, b, v) in [
        ("rate_p", bounds::RATE_P, g.p),
        ("rate_i", bounds::RATE_I, g.i),
        ("rate_d", bounds::RATE_D, g.d),
        ("rate_ff", bounds::RATE_FF, g.ff),
    ] {
        checked3(what, key, b, [v.x, v.y, v.z])?;
    }
    let i_limit_bound = Bound::closed(0.0, 1e4, "rad/s^2");
    checked3(
        what,
        "rate integrator limit",
        i_limit_bound,
        [g.i_limit.x, g.i_limit.y, g.i_limit.z],
    )?;
    let s = &spec.spawn;
    checked3(what, "position_ned_m", bounds::POSITION_M, s.p_m.into())?;
    checked3(
        what,
        "velocity_ned_mps",
        bounds::VELOCITY_MPS,
        s.v_mps.into(),
    )?;
    checked3(
        what,
        "rates_radps",
        bounds::BODY_RATE_RADPS,
        s.w_radps.into(),
    )?;
    let q_norm = s.q.norm();
    if !(q_norm.is_finite() && (q_norm - 1.0).abs() < 1e-6) {
        return Err(format!(
            "{what}: the spawn attitude must be a unit quaternion, its norm is {q_norm}"
        ));
    }
    checked3(
        what,
        "origin_ned_m",
        bounds::POSITION_M,
        spec.origin_ned_m.into(),
    )?;
    Ok(())
}

fn parse_mode(s: &str, what: &str) -> Result<FlightMode, String> {
    match s {
        "hold" => Ok(FlightMode::Hold),
        "land" => Ok(FlightMode::Land),
        other => Err(format!(
            "{what}: initial mode {other:?} is not one of hold, land"
        )),
    }
}

/// Reads a scenario file (see `vehicle-sim/scenarios/example.toml`).
pub fn load_file(path: &Path) -> Result<ScenarioFile, String> {
    let text = std::fs::read_to_string(path)
        .map_err(|e| format!("cannot read scenario {}: {e}", path.display()))?;
    parse_file(&text).map_err(|e| format!("scenario {}: {e}", path.display()))
}

/// Parses the text of a scenario file.
pub fn parse_file(text: &str) -> Result<ScenarioFile, String> {
    let f: FileFields = toml::from_str(text).map_err(|e| match e.span() {
        // toml's own text names the line and the key.
        Some(_) => e.to_string(),
        // A problem of the document as a whole (nesting past toml's recursion limit): there is
        // no line to name, so the file is named (found by fuzzing, fuzz/README.md).
        None => format!("the file: {}", e.message().trim_end()),
    })?;
    if f.vehicles.is_empty() {
        return Err("no [[vehicle]] entries".into());
    }
    let mut vehicles = Vec::with_capacity(f.vehicles.len());
    for (i, v) in f.vehicles.iter().enumerate() {
        let what = format!("vehicle {i}");
        let (airframe, rate_gains) = apply_airframe(&f.defaults, &v.airframe, &what)?;
        let yaw_deg = checked(&what, "yaw_deg", bounds::YAW_DEG, v.yaw_deg)?;
        let q = UnitQuaternion::from_euler_angles(0.0, 0.0, yaw_deg.to_radians());
        let spawn = RigidBodyState {
            p_m: checked3(
                &what,
                "position_ned_m",
                bounds::POSITION_M,
                v.position_ned_m,
            )?,
            v_mps: checked3(
                &what,
                "velocity_ned_mps",
                bounds::VELOCITY_MPS,
                v.velocity_ned_mps,
            )?,
            q: *q.quaternion(),
            w_radps: checked3(&what, "rates_radps", bounds::BODY_RATE_RADPS, v.rates_radps)?,
        };
        let mut spec = VehicleSpec {
            airframe,
            rate_gains,
            spawn,
            origin_ned_m: Vector3::zeros(),
            frozen_until_offboard: v.frozen_until_offboard,
            armed: v.armed,
            mode: v
                .mode
                .as_deref()
                .map(|m| parse_mode(m, &what))
                .transpose()?
                .unwrap_or(FlightMode::Hold),
        };
        set_local_origin(
            std::slice::from_mut(&mut spec),
            f.local_origin.unwrap_or(LocalOrigin::Spawn),
        );
        if let Some(o) = v.origin_ned_m {
            spec.origin_ned_m = checked3(&what, "origin_ned_m", bounds::POSITION_M, o)?;
        }
        vehicles.push(spec);
    }
    let mut faults = Vec::new();
    for (i, ff) in f.faults.iter().enumerate() {
        let what = format!("fault {i}");
        let last = vehicles.len() as u64 - 1;
        let vehicle = bounds::check_index(
            &format!("{what}: vehicle (an index from 0)"),
            ff.vehicle,
            bounds::IntBound::new(0, last),
        )?;
        let at_s = checked(&what, "at_s", bounds::FAULT_AT_S, ff.at_s)?;
        let duration_s = ff
            .duration_s
            .map(|d| checked(&what, "duration_s", bounds::FAULT_DURATION_S, d))
            .transpose()?;
        let fault = match ff.kind.as_str() {
            "link_cut" => Fault::LinkCut {
                vehicle,
                duration_s,
            },
            "nan_attitude" => Fault::NanAttitude {
                vehicle,
                duration_s: duration_s
                    .ok_or_else(|| format!("{what}: nan_attitude needs duration_s"))?,
            },
            other => {
                return Err(format!(
                    "{what}: unknown kind {other:?} (expected link_cut or nan_attitude)"
                ))
            }
        };
        faults.push(ScheduledFault { at_s, fault });
    }
    if let Some(w) = &f.wind {
        w.validate(["wind.mean_ned_mps", "wind.gust_std_mps", "wind.gust_tau_s"])?;
    }
    Ok(ScenarioFile {
        vehicles,
        wind: f.wind,
        faults,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn paper_has_table_one_states() {
        let v = paper(4).unwrap();
        assert_eq!(v[0].spawn.p_m, Vector3::new(14.0, 0.0, 2.0));
        assert!((v[1].spawn.v_mps - Vector3::new(-0.5, -0.8, 0.3)).norm() < 1e-12);
        assert!(v
            .iter()
            .all(|s| s.frozen_until_offboard && s.airframe.ground_z_m.is_none()));
        assert!(v.iter().all(|s| s.airframe.params.thrust_max_n > 44.6));
        assert!(paper(5).is_err());
    }

    #[test]
    fn grid_is_square_and_distinct() {
        let specs = ground(10);
        for (i, a) in specs.iter().enumerate() {
            for b in &specs[i + 1..] {
                assert!((a.spawn.p_m - b.spawn.p_m).norm() >= GRID_SPACING_M - 1e-9);
            }
        }
        assert_eq!(grid_position(4, 9, 1.0), Vector3::new(1.0, 1.0, 0.0));
    }

    #[test]
    fn the_shipped_example_parses() {
        let text = include_str!("../scenarios/example.toml");
        let s = parse_file(text).unwrap();
        assert_eq!(s.vehicles.len(), 3);
        assert!(!s.faults.is_empty());
    }

    #[test]
    fn file_errors_name_the_problem() {
        let e = parse_file("[[vehicle]]\nposition_ned_m = [0, 0, 0]\nmass_kg = -1\n").unwrap_err();
        assert!(e.contains("mass"), "{e}");
        let e = parse_file("[[vehicle]]\nposition_ned_m = [0, 0, 0]\nmass = 1\n").unwrap_err();
        assert!(e.contains("mass"), "{e}");
        let e = parse_file("").unwrap_err();
        assert!(e.contains("vehicle"), "{e}");
    }
}
