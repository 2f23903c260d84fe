//! What the tick sends a vehicle: a setpoint of body rates and normalised thrust, encoded as
//! SET_ATTITUDE_TARGET with the attitude ignored (docs/px4.md §6).

use mavlink::dialects::common::{AttitudeTargetTypemask, MavMessage, SET_ATTITUDE_TARGET_DATA};
use nalgebra::Vector3;

use super::config::VehicleConfig;

/// One vehicle's setpoint.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Setpoint {
    /// `T / T_max`, clamped to [0, 1].
    pub thrust_norm: f64,
    /// Body FRD rates, limited to `service.max_rate_radps`, rad/s.
    pub rates_radps: Vector3<f64>,
    /// The thrust had to be clamped.
    pub clamped: bool,
    /// From the law (otherwise a hover setpoint before engagement).
    pub from_law: bool,
}

/// SET_ATTITUDE_TARGET with body rates and thrust, attitude ignored (type_mask 128 exactly).
pub fn setpoint_message(v: &VehicleConfig, sp: &Setpoint, boot_ms: u32) -> MavMessage {
    MavMessage::SET_ATTITUDE_TARGET(SET_ATTITUDE_TARGET_DATA {
        time_boot_ms: boot_ms,
        q: [1.0, 0.0, 0.0, 0.0],
        body_roll_rate: sp.rates_radps.x as f32,
        body_pitch_rate: sp.rates_radps.y as f32,
        body_yaw_rate: sp.rates_radps.z as f32,
        thrust: sp.thrust_norm as f32,
        target_system: v.system_id,
        target_component: v.component_id,
        type_mask: AttitudeTargetTypemask::ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE,
    })
}
