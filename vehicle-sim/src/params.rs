//! The parameters a vehicle exposes over the MAVLink parameter protocol: only those the
//! simulator really reads, under PX4's names where PX4 has the same parameter (`COM_*`, `MPC_*`,
//! `MC_*`, `MAV_SYS_ID`) and under `SIM_*` for the simulated airframe.
//!
//! Values are kept as `f64`; integers go on the wire byte-wise in the float field, as PX4 does
//! (AUTOPILOT_VERSION advertises MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE).

use thiserror::Error;

use crate::bounds::{self, Bound};

/// Every parameter, in wire order (the PARAM_VALUE index).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ParamId {
    ComOfLossT,
    ComDisarmLand,
    ComDisarmPrflt,
    SimOblHoldT,
    MpcThrHover,
    MpcLandSpeed,
    McRollP,
    McPitchP,
    McYawP,
    MavSysId,
    SimMass,
    SimThrustMax,
    SimTorqMaxXy,
    SimTorqMaxZ,
    SimMotorTau,
    SimDrag,
    SimAngDrag,
    SimRateP,
    SimRateI,
    SimRateD,
    SimRateFf,
    SimYawrateP,
    SimYawrateI,
    MisTakeoffAlt,
    MpcTkoSpeed,
    MpcTkoRampT,
    ComSpoolupTime,
    NavMcAltRad,
}

/// Static description of one parameter.
#[derive(Debug, Clone, Copy)]
pub struct ParamDef {
    pub id: ParamId,
    pub name: &'static str,
    pub is_int: bool,
    pub min: f64,
    pub max: f64,
    pub read_only: bool,
    pub doc: &'static str,
}

/// A real parameter whose range is a shared [`Bound`] (the same range a scenario file accepts).
const fn bounded(id: ParamId, name: &'static str, b: Bound, doc: &'static str) -> ParamDef {
    real(id, name, b.min, b.max, doc)
}

const fn real(id: ParamId, name: &'static str, min: f64, max: f64, doc: &'static str) -> ParamDef {
    ParamDef {
        id,
        name,
        is_int: false,
        min,
        max,
        read_only: false,
        doc,
    }
}

/// The table, in the order of [`ParamId`].
pub const PARAMS: &[ParamDef] = &[
    real(
        ParamId::ComOfLossT,
        "COM_OF_LOSS_T",
        0.0,
        60.0,
        "setpoint silence that counts as offboard loss, s",
    ),
    real(
        ParamId::ComDisarmLand,
        "COM_DISARM_LAND",
        -1.0,
        20.0,
        "auto-disarm this long after landing, s (<= 0: never)",
    ),
    real(
        ParamId::ComDisarmPrflt,
        "COM_DISARM_PRFLT",
        -1.0,
        60.0,
        "auto-disarm when armed this long without takeoff, s (<= 0: never)",
    ),
    real(
        ParamId::SimOblHoldT,
        "SIM_OBL_HOLD_T",
        -1.0,
        600.0,
        "hold time after offboard loss before landing, s (< 0: hold)",
    ),
    real(
        ParamId::MpcThrHover,
        "MPC_THR_HOVER",
        0.05,
        0.95,
        "normalised hover thrust used by hold and land",
    ),
    real(
        ParamId::MpcLandSpeed,
        "MPC_LAND_SPEED",
        0.1,
        5.0,
        "descent speed in land mode, m/s",
    ),
    real(
        ParamId::McRollP,
        "MC_ROLL_P",
        0.0,
        20.0,
        "roll attitude gain, 1/s",
    ),
    real(
        ParamId::McPitchP,
        "MC_PITCH_P",
        0.0,
        20.0,
        "pitch attitude gain, 1/s",
    ),
    real(
        ParamId::McYawP,
        "MC_YAW_P",
        0.0,
        10.0,
        "yaw attitude gain, 1/s",
    ),
    ParamDef {
        id: ParamId::MavSysId,
        name: "MAV_SYS_ID",
        is_int: true,
        min: 1.0,
        max: 254.0,
        read_only: true,
        doc: "system id (fixed by the vehicle index and --system-id-base)",
    },
    bounded(
        ParamId::SimMass,
        "SIM_MASS",
        bounds::MASS_KG,
        "vehicle mass, kg",
    ),
    bounded(
        ParamId::SimThrustMax,
        "SIM_THRUST_MAX",
        bounds::THRUST_MAX_N,
        "total thrust at full throttle, N",
    ),
    bounded(
        ParamId::SimTorqMaxXy,
        "SIM_TORQ_MAX_XY",
        bounds::TORQUE_MAX_NM,
        "roll/pitch torque limit, N m",
    ),
    bounded(
        ParamId::SimTorqMaxZ,
        "SIM_TORQ_MAX_Z",
        bounds::TORQUE_MAX_NM,
        "yaw torque limit, N m",
    ),
    bounded(
        ParamId::SimMotorTau,
        "SIM_MOTOR_TAU",
        bounds::MOTOR_TAU_S,
        "motor (thrust and torque) lag time constant, s",
    ),
    bounded(
        ParamId::SimDrag,
        "SIM_DRAG",
        bounds::DRAG_N_PER_MPS,
        "linear drag, N per m/s of airspeed",
    ),
    bounded(
        ParamId::SimAngDrag,
        "SIM_ANG_DRAG",
        bounds::ANGULAR_DRAG_NM_PER_RADPS,
        "angular damping, N m per rad/s of body rate (PX4 SIH's SIH_KDW)",
    ),
    bounded(
        ParamId::SimRateP,
        "SIM_RATE_P",
        bounds::RATE_P,
        "roll/pitch rate P, rad/s^2 per rad/s",
    ),
    bounded(
        ParamId::SimRateI,
        "SIM_RATE_I",
        bounds::RATE_I,
        "roll/pitch rate I, rad/s^2 per rad",
    ),
    bounded(
        ParamId::SimRateD,
        "SIM_RATE_D",
        bounds::RATE_D,
        "roll/pitch rate D, rad/s^2 per rad/s^2",
    ),
    bounded(
        ParamId::SimRateFf,
        "SIM_RATE_FF",
        bounds::RATE_FF,
        "roll/pitch rate feed-forward, rad/s^2 per rad/s",
    ),
    bounded(
        ParamId::SimYawrateP,
        "SIM_YAWRATE_P",
        bounds::RATE_P,
        "yaw rate P, rad/s^2 per rad/s",
    ),
    bounded(
        ParamId::SimYawrateI,
        "SIM_YAWRATE_I",
        bounds::RATE_I,
        "yaw rate I, rad/s^2 per rad",
    ),
    // PX4 v1.15 gives MIS_TAKEOFF_ALT no maximum; every range here is finite.
    real(
        ParamId::MisTakeoffAlt,
        "MIS_TAKEOFF_ALT",
        0.0,
        10_000.0,
        "default takeoff height above the current altitude (NAV_TAKEOFF with NaN altitude), m",
    ),
    real(
        ParamId::MpcTkoSpeed,
        "MPC_TKO_SPEED",
        1.0,
        5.0,
        "takeoff climb speed, m/s (capped at MPC_Z_VEL_MAX_UP, 3 m/s, as in PX4)",
    ),
    real(
        ParamId::MpcTkoRampT,
        "MPC_TKO_RAMP_T",
        0.0,
        5.0,
        "takeoff ramp time of the upward speed limit, s (0: no ramp)",
    ),
    real(
        ParamId::ComSpoolupTime,
        "COM_SPOOLUP_TIME",
        0.0,
        30.0,
        "motors at idle this long after arming before a takeoff can start, s",
    ),
    real(
        ParamId::NavMcAltRad,
        "NAV_MC_ALT_RAD",
        0.05,
        200.0,
        "altitude acceptance of the takeoff item: Takeoff switches to Hold this far below, m",
    ),
];

/// Why a parameter write was refused.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum ParamError {
    #[error("unknown parameter {0}")]
    Unknown(String),
    #[error("{0} is read-only")]
    ReadOnly(&'static str),
    #[error(
        "{name} = {} is outside [{}, {}]",
        bounds::num(*.value),
        bounds::num(*.min),
        bounds::num(*.max)
    )]
    OutOfRange {
        name: &'static str,
        value: f64,
        min: f64,
        max: f64,
    },
}

/// One vehicle's parameter values.
#[derive(Debug, Clone, PartialEq)]
pub struct Params {
    values: Vec<f64>,
}

impl Params {
    /// All parameters with the given values (index = [`ParamId`] order); see [`PARAMS`].
    pub fn new(initial: impl Fn(ParamId) -> f64) -> Self {
        Self {
            values: PARAMS.iter().map(|d| initial(d.id)).collect(),
        }
    }

    pub fn count(&self) -> usize {
        self.values.len()
    }

    pub fn get(&self, id: ParamId) -> f64 {
        self.values[id as usize]
    }

    /// Sets a value, ignoring read-only (used when building a vehicle).
    pub fn init(&mut self, id: ParamId, value: f64) {
        self.values[id as usize] = value;
    }

    pub fn find(name: &str) -> Option<&'static ParamDef> {
        PARAMS.iter().find(|d| d.name == name)
    }

    pub fn def_at(index: usize) -> Option<&'static ParamDef> {
        PARAMS.get(index)
    }

    /// A write from outside (parameter protocol, `--param`): checked against the table.
    pub fn set(&mut self, name: &str, value: f64) -> Result<ParamId, ParamError> {
        let def = Self::find(name).ok_or_else(|| ParamError::Unknown(name.to_string()))?;
        if def.read_only {
            return Err(ParamError::ReadOnly(def.name));
        }
        if !value.is_finite() || value < def.min || value > def.max {
            return Err(ParamError::OutOfRange {
                name: def.name,
                value,
                min: def.min,
                max: def.max,
            });
        }
        let value = if def.is_int { value.round() } else { value };
        self.values[def.id as usize] = value;
        Ok(def.id)
    }

    /// The PARAM_VALUE float for `id`: the value itself, or an int32's bytes.
    pub fn wire_value(&self, id: ParamId) -> f32 {
        let def = &PARAMS[id as usize];
        let v = self.get(id);
        if def.is_int {
            f32::from_bits((v as i32) as u32)
        } else {
            v as f32
        }
    }

    /// Decodes a PARAM_SET float for the parameter `def`.
    pub fn from_wire(def: &ParamDef, raw: f32) -> f64 {
        if def.is_int {
            f64::from(raw.to_bits() as i32)
        } else {
            f64::from(raw)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn table_is_in_id_order_with_short_unique_names() {
        for (i, d) in PARAMS.iter().enumerate() {
            assert_eq!(d.id as usize, i, "{}", d.name);
            assert!(d.name.len() <= 16, "{}", d.name);
            assert_eq!(PARAMS.iter().filter(|o| o.name == d.name).count(), 1);
        }
    }

    #[test]
    fn set_checks_range_and_read_only() {
        let mut p = Params::new(|_| 1.0);
        assert_eq!(p.set("COM_OF_LOSS_T", 2.5), Ok(ParamId::ComOfLossT));
        assert_eq!(p.get(ParamId::ComOfLossT), 2.5);
        assert!(matches!(
            p.set("COM_OF_LOSS_T", -3.0),
            Err(ParamError::OutOfRange { .. })
        ));
        assert!(matches!(
            p.set("MAV_SYS_ID", 3.0),
            Err(ParamError::ReadOnly(_))
        ));
        assert!(matches!(p.set("NOPE", 3.0), Err(ParamError::Unknown(_))));
    }

    #[test]
    fn integers_travel_bytewise() {
        let mut p = Params::new(|_| 0.0);
        p.init(ParamId::MavSysId, 7.0);
        let raw = p.wire_value(ParamId::MavSysId);
        assert_eq!(raw.to_bits(), 7);
        let def = Params::find("MAV_SYS_ID").unwrap();
        assert_eq!(Params::from_wire(def, raw), 7.0);
    }
}
