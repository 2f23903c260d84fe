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

impl Setpoint {
    /// The setpoint for a thrust and body rates from the law or a hover: the thrust normalised
    /// by `thrust_max_n` and clamped to [0, 1] (`clamped` says it had to be), the rates scaled
    /// down to `max_rate_radps` in norm. Both the service's tick and `gcs agent` send these.
    pub fn shaped(
        thrust_n: f64,
        rates_radps: Vector3<f64>,
        thrust_max_n: f64,
        max_rate_radps: f64,
        from_law: bool,
    ) -> Self {
        let norm = thrust_n / thrust_max_n;
        let rate_norm = rates_radps.norm();
        let rates_radps = if rate_norm > max_rate_radps {
            rates_radps * (max_rate_radps / rate_norm)
        } else {
            rates_radps
        };
        Self {
            thrust_norm: norm.clamp(0.0, 1.0),
            rates_radps,
            clamped: !(0.0..=1.0).contains(&norm),
            from_law,
        }
    }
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
