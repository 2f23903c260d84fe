//! What a vehicle does with what it receives: commands (COMMAND_LONG / COMMAND_INT, each answered
//! by a COMMAND_ACK, with a STATUSTEXT on refusal), offboard setpoints, the parameter protocol,
//! TIMESYNC and the few requests clients make while connecting — the way PX4 answers them.
//!
//! Frames from the vehicle's own system and component are ignored, as are commands and
//! setpoints addressed to another system. A frame that passes its CRC but does not decode is
//! counted and dropped. A vehicle with a signing key first drops, and counts, every frame that
//! is unsigned, wrongly signed or replayed, except those PX4 accepts unsigned (`signing.rs`);
//! those few do not move the link's peer, so that an unsigned HEARTBEAT cannot steer the
//! telemetry elsewhere. SETUP_SIGNING sets, changes or clears the key.

use std::net::SocketAddr;

use mavlink::dialects::common::{
    MavMessage, MavParamType, MavSeverity, MESSAGE_INTERVAL_DATA, MISSION_COUNT_DATA,
    PARAM_VALUE_DATA, STATUSTEXT_DATA, TIMESYNC_DATA,
};
use nalgebra::{Quaternion, UnitQuaternion, Vector3};

use crate::autopilot::OffboardSetpoint;
use crate::commander::{CmdResult, FlightMode, Notice, Severity, Verdict};
use crate::frame::{self, CommandFields, RawFrame, RxCounters, COMMAND_INT_ID, COMMAND_LONG_ID};
use crate::instance::{Env, Instance};
use crate::params::{ParamId, Params, PARAMS};
use crate::signing::Admission;
use crate::streams::{IntervalError, Stream};
use crate::telemetry;

/// MAV_CMD ids handled here.
pub mod cmd {
    pub const NAV_LAND: u16 = 21;
    pub const NAV_TAKEOFF: u16 = 22;
    pub const DO_SET_MODE: u16 = 176;
    pub const COMPONENT_ARM_DISARM: u16 = 400;
    pub const GET_HOME_POSITION: u16 = 410;
    pub const GET_MESSAGE_INTERVAL: u16 = 510;
    pub const SET_MESSAGE_INTERVAL: u16 = 511;
    pub const REQUEST_MESSAGE: u16 = 512;
    pub const REQUEST_AUTOPILOT_CAPABILITIES: u16 = 520;
}

/// param2 of COMPONENT_ARM_DISARM that forces a disarm in the air.
pub const FORCE_MAGIC: i32 = 21196;
const AUTOPILOT_VERSION_ID: u32 = 148;

/// Counts kept beside the frame decoder's.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct ProtocolCounters {
    pub commands: u64,
    pub setpoints: u64,
    /// SET_ATTITUDE_TARGETs that carried nothing PX4 would fly (e.g. a rate ignored) or NaN.
    pub setpoints_ignored: u64,
    /// Frames addressed to another system.
    pub not_for_us: u64,
}

/// Handles one received datagram on link `l` of `inst`.
pub fn handle_datagram(
    inst: &mut Instance,
    l: usize,
    bytes: &[u8],
    from: SocketAddr,
    env: &mut Env,
    counters: &mut ProtocolCounters,
) {
    let mut rx = RxCounters::default();
    let mut undecodable = 0;
    frame::for_each_frame(bytes, &mut rx, |f| {
        let admission = if inst.signing.is_active() {
            let now = env.signing_clock.now(env.t_s);
            inst.signing.admit(&f, now)
        } else {
            Admission::Verified
        };
        if admission == Admission::Dropped {
            return;
        }
        let peer = (admission == Admission::Verified).then_some(from);
        if !handle_frame(inst, l, &f, peer, env, counters) {
            undecodable += 1;
        }
    });
    rx.undecodable += undecodable;
    inst.links[l].stats.rx.add(&rx);
}

/// Returns false if the frame's payload did not decode. `peer` is where the frame came from, if
/// it may become the link's peer.
fn handle_frame(
    inst: &mut Instance,
    l: usize,
    f: &RawFrame<'_>,
    peer: Option<SocketAddr>,
    env: &mut Env,
    counters: &mut ProtocolCounters,
) -> bool {
    if f.header.system_id == inst.system_id && f.header.component_id == 1 {
        return true;
    }
    if let Some(from) = peer {
        inst.links[l].peer = from;
    }
    let sender = (f.header.system_id, f.header.component_id);
    if f.message_id == COMMAND_LONG_ID || f.message_id == COMMAND_INT_ID {
        let Some(c) = frame::command_fields(f) else {
            return false;
        };
        if !addressed_to(inst, c.target_system, c.target_component) {
            counters.not_for_us += 1;
            return true;
        }
        counters.commands += 1;
        handle_command(inst, l, &c, sender, env);
        return true;
    }
    match frame::parse(f) {
        Ok(msg) => {
            handle_message(inst, l, msg, sender, env, counters);
            true
        }
        Err(_) => false,
    }
}

fn addressed_to(inst: &Instance, system: u8, component: u8) -> bool {
    (system == inst.system_id || system == 0) && (component == 1 || component == 0)
}

fn handle_message(
    inst: &mut Instance,
    l: usize,
    msg: MavMessage,
    sender: (u8, u8),
    env: &mut Env,
    counters: &mut ProtocolCounters,
) {
    match msg {
        MavMessage::SET_ATTITUDE_TARGET(d) => {
            if !addressed_to(inst, d.target_system, d.target_component) {
                counters.not_for_us += 1;
                return;
            }
            match decode_attitude_target(&d) {
                Some(sp) => {
                    counters.setpoints += 1;
                    inst.autopilot.on_setpoint(sp, env.t_s);
                }
                None => counters.setpoints_ignored += 1,
            }
        }
        MavMessage::PARAM_REQUEST_LIST(d)
            if addressed_to(inst, d.target_system, d.target_component) =>
        {
            for def in PARAMS {
                send_param(inst, l, def.id, env);
            }
        }
        MavMessage::PARAM_REQUEST_READ(d) => {
            if !addressed_to(inst, d.target_system, d.target_component) {
                return;
            }
            let def = if d.param_index >= 0 {
                Params::def_at(d.param_index as usize)
            } else {
                d.param_id.to_str().ok().and_then(Params::find)
            };
            if let Some(def) = def {
                send_param(inst, l, def.id, env);
            }
        }
        MavMessage::PARAM_SET(d) => {
            if !addressed_to(inst, d.target_system, d.target_component) {
                return;
            }
            let Some(def) = d.param_id.to_str().ok().and_then(Params::find) else {
                return;
            };
            let value = Params::from_wire(def, d.param_value);
            match inst.params.set(def.name, value) {
                Ok(_) => inst.apply_params(),
                Err(e) => broadcast(
                    inst,
                    &Notice {
                        severity: Severity::Critical,
                        text: format!("Param rejected: {e}").into(),
                    },
                    env,
                ),
            }
            send_param(inst, l, def.id, env);
        }
        // A request (tc1 = 0) is answered with our clock; a reply to us is of no use.
        MavMessage::TIMESYNC(d) if d.tc1 == 0 => {
            let reply = TIMESYNC_DATA {
                tc1: (env.t_s * 1e9) as i64,
                ts1: d.ts1,
            };
            inst.send(l, &reply, env);
        }
        MavMessage::SETUP_SIGNING(d) => {
            if !addressed_to(inst, d.target_system, d.target_component) {
                counters.not_for_us += 1;
                return;
            }
            let armed = inst.autopilot.commander.armed();
            let now = env.signing_clock.now(env.t_s);
            inst.signing
                .setup(d.secret_key, d.initial_timestamp, armed, now);
        }
        // No missions: clients that ask get an empty list and finish connecting.
        MavMessage::MISSION_REQUEST_LIST(d)
            if addressed_to(inst, d.target_system, d.target_component) =>
        {
            let reply = MISSION_COUNT_DATA {
                count: 0,
                target_system: sender.0,
                target_component: sender.1,
            };
            inst.send(l, &reply, env);
        }
        _ => {}
    }
}

/// SET_ATTITUDE_TARGET as PX4's receiver reads it: attitude + thrust unless the attitude is
/// ignored (bit 128); otherwise body rates + thrust, but only if no rate is ignored (PX4 then
/// publishes no setpoint at all); bit 64 keeps the previous thrust.
pub fn decode_attitude_target(
    d: &mavlink::dialects::common::SET_ATTITUDE_TARGET_DATA,
) -> Option<OffboardSetpoint> {
    let mask = d.type_mask.bits();
    let thrust = if mask & 64 != 0 {
        None
    } else if d.thrust.is_finite() {
        Some(f64::from(d.thrust))
    } else {
        return None;
    };
    if mask & 128 == 0 {
        let q = Quaternion::new(
            f64::from(d.q[0]),
            f64::from(d.q[1]),
            f64::from(d.q[2]),
            f64::from(d.q[3]),
        );
        if !q.coords.iter().all(|c| c.is_finite()) || q.norm() < 0.5 {
            return None;
        }
        let yaw_rate_ff_radps = if mask & 4 != 0 {
            f64::NAN
        } else {
            f64::from(d.body_yaw_rate)
        };
        return Some(OffboardSetpoint::Attitude {
            q: UnitQuaternion::from_quaternion(q),
            yaw_rate_ff_radps,
            thrust,
        });
    }
    if mask & 7 != 0 {
        return None;
    }
    let rates = Vector3::new(
        f64::from(d.body_roll_rate),
        f64::from(d.body_pitch_rate),
        f64::from(d.body_yaw_rate),
    );
    if !rates.iter().all(|r| r.is_finite()) {
        return None;
    }
    Some(OffboardSetpoint::Rates {
        rates_radps: rates,
        thrust,
    })
}

fn send_param(inst: &mut Instance, l: usize, id: ParamId, env: &mut Env) {
    let def = &PARAMS[id as usize];
    let msg = PARAM_VALUE_DATA {
        param_value: inst.params.wire_value(id),
        param_count: inst.params.count() as u16,
        param_index: id as u16,
        param_id: def.name.into(),
        param_type: if def.is_int {
            MavParamType::MAV_PARAM_TYPE_INT32
        } else {
            MavParamType::MAV_PARAM_TYPE_REAL32
        },
    };
    inst.send(l, &msg, env);
}

/// A STATUSTEXT on every link of `inst` (PX4 sends its log messages to all links).
pub fn broadcast(inst: &mut Instance, notice: &Notice, env: &mut Env) {
    let severity = match notice.severity {
        Severity::Critical => MavSeverity::MAV_SEVERITY_CRITICAL,
        Severity::Warning => MavSeverity::MAV_SEVERITY_WARNING,
        Severity::Info => MavSeverity::MAV_SEVERITY_INFO,
    };
    let msg = STATUSTEXT_DATA {
        severity,
        text: notice.text.as_ref().into(),
    };
    for l in 0..inst.links.len() {
        inst.send(l, &msg, env);
    }
}

/// Sends the notices the flight stack queued.
pub fn send_notices(inst: &mut Instance, env: &mut Env) {
    if inst.notices.is_empty() {
        return;
    }
    let notices = std::mem::take(&mut inst.notices);
    for n in &notices {
        broadcast(inst, n, env);
    }
    inst.notices = notices;
    inst.notices.clear();
}

fn verdict(result: CmdResult) -> Verdict {
    Verdict {
        result,
        notice: None,
    }
}

/// A message a command asks for, sent after its ACK.
enum FollowUp {
    None,
    Stream(Stream),
    AutopilotVersion,
    MessageInterval(u32),
}

fn handle_command(
    inst: &mut Instance,
    l: usize,
    c: &CommandFields,
    sender: (u8, u8),
    env: &mut Env,
) {
    let t = env.t_s;
    let p = c.params;
    let ready = inst.autopilot.commander.ready();
    let (v, follow) = match c.command {
        cmd::COMPONENT_ARM_DISARM => {
            let action = p[0].round();
            let forced = p[1].is_finite() && p[1].round() as i32 == FORCE_MAGIC;
            let v = if action == 1.0 {
                inst.autopilot.commander.request_arm(t)
            } else if action == 0.0 {
                // PX4 refuses by the land detector's verdict ("Disarming denied: not landed").
                let in_air = !inst.autopilot.landed() || inst.physics.is_frozen();
                inst.autopilot.commander.request_disarm(in_air, forced)
            } else {
                Verdict {
                    result: CmdResult::Unsupported,
                    notice: Some(Notice {
                        severity: Severity::Critical,
                        text: format!("Unsupported ARM_DISARM param: {:.3}", p[0]).into(),
                    }),
                }
            };
            (v, FollowUp::None)
        }
        cmd::DO_SET_MODE => {
            let base = if p[0].is_finite() { p[0] as u8 } else { 0 };
            // PX4 casts the floats to uint8: a packed 32-bit custom mode in param2 lands as main
            // mode 0, which is acknowledged and changes nothing.
            let main = if p[1].is_finite() {
                (p[1] as i64 & 0xFF) as u8
            } else {
                0
            };
            let sub = if p[2].is_finite() {
                (p[2] as i64 & 0xFF) as u8
            } else {
                0
            };
            let v = if base & 1 == 0 {
                Verdict {
                    result: CmdResult::TemporarilyRejected,
                    notice: Some(Notice {
                        severity: Severity::Critical,
                        text: "Only custom modes (param1 = 1) are supported".into(),
                    }),
                }
            } else if main == 0 {
                verdict(CmdResult::Accepted)
            } else {
                inst.autopilot.commander.request_px4_mode(main, sub, t)
            };
            (v, FollowUp::None)
        }
        cmd::NAV_LAND => (
            inst.autopilot.commander.request_mode(FlightMode::Land, t),
            FollowUp::None,
        ),
        cmd::NAV_TAKEOFF => {
            // PX4 v1.15: the navigator keeps param7 (altitude AMSL; COMMAND_INT's z, whatever
            // the frame) for the next takeoff, and the commander does nothing but switch to
            // AUTO.TAKEOFF, armed or not. param4 (yaw) is ignored by PX4's navigator;
            // param5/6 (latitude/longitude) are not modelled: the climb is over the current
            // position.
            let z_ned_m = p[6]
                .is_finite()
                .then(|| crate::instance::HOME_ALT_M - f64::from(p[6]));
            inst.autopilot
                .request_takeoff(crate::takeoff::TakeoffRequest { z_ned_m });
            (
                inst.autopilot
                    .commander
                    .request_mode(FlightMode::Takeoff, t),
                FollowUp::None,
            )
        }
        cmd::SET_MESSAGE_INTERVAL => {
            let id = if p[0].is_finite() && p[0] >= 0.0 {
                p[0] as u32
            } else {
                u32::MAX
            };
            let r = match inst.links[l].streams.set_interval_us(id, p[1], t) {
                Ok(()) => CmdResult::Accepted,
                Err(IntervalError::Fixed) | Err(IntervalError::NotStreamable) => CmdResult::Failed,
            };
            (verdict(r), FollowUp::None)
        }
        cmd::GET_MESSAGE_INTERVAL => {
            let id = if p[0].is_finite() && p[0] >= 0.0 {
                p[0] as u32
            } else {
                u32::MAX
            };
            (verdict(CmdResult::Accepted), FollowUp::MessageInterval(id))
        }
        cmd::REQUEST_MESSAGE => {
            let id = if p[0].is_finite() && p[0] >= 0.0 {
                p[0] as u32
            } else {
                u32::MAX
            };
            if id == AUTOPILOT_VERSION_ID {
                (verdict(CmdResult::Accepted), FollowUp::AutopilotVersion)
            } else if let Some(s) = Stream::from_message_id(id) {
                if s.needs_estimate() && !ready {
                    (verdict(CmdResult::TemporarilyRejected), FollowUp::None)
                } else {
                    (verdict(CmdResult::Accepted), FollowUp::Stream(s))
                }
            } else {
                (verdict(CmdResult::Denied), FollowUp::None)
            }
        }
        cmd::REQUEST_AUTOPILOT_CAPABILITIES => {
            (verdict(CmdResult::Accepted), FollowUp::AutopilotVersion)
        }
        cmd::GET_HOME_POSITION => {
            if ready {
                (
                    verdict(CmdResult::Accepted),
                    FollowUp::Stream(Stream::HomePosition),
                )
            } else {
                (verdict(CmdResult::TemporarilyRejected), FollowUp::None)
            }
        }
        _ => (verdict(CmdResult::Unsupported), FollowUp::None),
    };
    inst.send_ack(l, c.command, v.result as u8, sender, env);
    if let Some(n) = &v.notice {
        broadcast(inst, n, env);
    }
    match follow {
        FollowUp::None => {}
        FollowUp::Stream(s) => {
            let mut est = None;
            telemetry::send_stream(inst, l, s, &mut est, env);
        }
        FollowUp::AutopilotVersion => {
            let m = telemetry::autopilot_version(inst);
            inst.send(l, &m, env);
        }
        FollowUp::MessageInterval(id) => {
            let interval_us = match Stream::from_message_id(id) {
                Some(s) => inst.links[l].streams.interval_us(s),
                None => 0,
            };
            let m = MESSAGE_INTERVAL_DATA {
                interval_us,
                message_id: id.min(u32::from(u16::MAX)) as u16,
            };
            inst.send(l, &m, env);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use mavlink::dialects::common::{AttitudeTargetTypemask, SET_ATTITUDE_TARGET_DATA};

    fn sat(mask: u8, thrust: f32) -> SET_ATTITUDE_TARGET_DATA {
        SET_ATTITUDE_TARGET_DATA {
            time_boot_ms: 0,
            q: [1.0, 0.0, 0.0, 0.0],
            body_roll_rate: 0.1,
            body_pitch_rate: -0.2,
            body_yaw_rate: 0.3,
            thrust,
            target_system: 1,
            target_component: 1,
            type_mask: AttitudeTargetTypemask::from_bits_retain(mask),
        }
    }

    #[test]
    fn rates_and_thrust_with_mask_128() {
        match decode_attitude_target(&sat(128, 0.6)) {
            Some(OffboardSetpoint::Rates {
                rates_radps,
                thrust,
            }) => {
                assert!((rates_radps - Vector3::new(0.1, -0.2, 0.3)).norm() < 1e-6);
                assert!((thrust.unwrap() - 0.6).abs() < 1e-6);
            }
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn an_ignored_rate_with_attitude_ignored_gives_nothing_like_px4() {
        assert!(decode_attitude_target(&sat(128 | 1, 0.6)).is_none());
        assert!(decode_attitude_target(&sat(128 | 4, 0.6)).is_none());
    }

    #[test]
    fn attitude_mode_and_thrust_ignore() {
        match decode_attitude_target(&sat(64 | 4, 0.6)) {
            Some(OffboardSetpoint::Attitude {
                thrust,
                yaw_rate_ff_radps,
                ..
            }) => {
                assert!(thrust.is_none());
                assert!(yaw_rate_ff_radps.is_nan());
            }
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn nan_setpoints_are_refused() {
        assert!(decode_attitude_target(&sat(128, f32::NAN)).is_none());
        let mut d = sat(0, 0.5);
        d.q = [f32::NAN, 0.0, 0.0, 0.0];
        assert!(decode_attitude_target(&d).is_none());
    }
}
