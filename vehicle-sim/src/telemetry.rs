//! What a vehicle says without being asked: the periodic messages of each link, built from the
//! truth through the "estimator" (noise, NaN attitude, the chosen velocity fields), plus the
//! builders that commands reuse (REQUEST_MESSAGE, GET_HOME_POSITION).

use mavlink::dialects::common::{
    MavAutopilot, MavLandedState, MavModeFlag, MavProtocolCapability, MavState, MavSysStatusSensor,
    MavType, MavVtolState, ATTITUDE_DATA, ATTITUDE_QUATERNION_DATA, AUTOPILOT_VERSION_DATA,
    EXTENDED_SYS_STATE_DATA, HEARTBEAT_DATA, HOME_POSITION_DATA, LOCAL_POSITION_NED_DATA,
    SYS_STATUS_DATA,
};
use nalgebra::{UnitQuaternion, Vector3};

use crate::commander::FlightMode;
use crate::faults::VelocityFields;
use crate::instance::{Env, Instance};
use crate::rng::gaussian;
use crate::streams::{Stream, ALL_STREAMS, STREAM_COUNT};

/// PX4 release the link imitates, as AUTOPILOT_VERSION.flight_sw_version (1.15.0, official).
pub const FLIGHT_SW_VERSION: u32 = (1 << 24) | (15 << 16) | 255;

/// What the vehicle believes about itself this instant (the published values).
#[derive(Debug, Clone, Copy)]
pub struct Estimate {
    pub time_boot_ms: u32,
    pub p_local_m: Vector3<f32>,
    pub v_mps: Vector3<f32>,
    /// w, x, y, z.
    pub q: [f32; 4],
    pub euler_rad: [f32; 3],
    pub w_radps: Vector3<f32>,
}

/// Draws this instant's estimate of `inst` (noise is drawn here, once per call).
pub fn estimate(inst: &mut Instance, env: &Env) -> Estimate {
    let s = *inst.physics.state();
    let n = &env.noise;
    let rng = &mut inst.rng;
    let mut p = s.p_m - inst.origin_ned_m + inst.drift.error_m();
    if n.position_std_m > 0.0 {
        p += Vector3::new(gaussian(rng), gaussian(rng), gaussian(rng)) * n.position_std_m;
    }
    let mut q = s.attitude();
    if n.attitude_std_rad > 0.0 {
        let e = Vector3::new(gaussian(rng), gaussian(rng), gaussian(rng)) * n.attitude_std_rad;
        q *= UnitQuaternion::from_scaled_axis(e);
    }
    let mut w = s.w_radps;
    if n.rate_std_radps > 0.0 {
        w += Vector3::new(gaussian(rng), gaussian(rng), gaussian(rng)) * n.rate_std_radps;
    }
    let v = match env.velocity_fields {
        VelocityFields::Real => s.v_mps,
        VelocityFields::Zero => Vector3::zeros(),
        VelocityFields::Nan => Vector3::repeat(f64::NAN),
        VelocityFields::Noise => {
            Vector3::new(gaussian(rng), gaussian(rng), gaussian(rng)) * n.velocity_noise_std_mps
        }
    };
    let (mut qa, mut euler) = {
        let c = q.quaternion();
        let (r, pi, y) = q.euler_angles();
        (
            [c.w as f32, c.i as f32, c.j as f32, c.k as f32],
            [r as f32, pi as f32, y as f32],
        )
    };
    if inst.nan_attitude(env.t_s) {
        qa = [f32::NAN; 4];
        euler = [f32::NAN; 3];
    }
    Estimate {
        time_boot_ms: (env.t_s * 1000.0).round() as u32,
        p_local_m: p.cast(),
        v_mps: v.cast(),
        q: qa,
        euler_rad: euler,
        w_radps: w.cast(),
    }
}

pub fn heartbeat(inst: &Instance) -> HEARTBEAT_DATA {
    let c = &inst.autopilot.commander;
    let mut base = MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        | MavModeFlag::MAV_MODE_FLAG_STABILIZE_ENABLED
        | MavModeFlag::MAV_MODE_FLAG_GUIDED_ENABLED
        | MavModeFlag::MAV_MODE_FLAG_AUTO_ENABLED;
    if c.armed() {
        base |= MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED;
    }
    let system_status = if c.in_failsafe() {
        MavState::MAV_STATE_CRITICAL
    } else if c.armed() {
        MavState::MAV_STATE_ACTIVE
    } else {
        MavState::MAV_STATE_STANDBY
    };
    HEARTBEAT_DATA {
        custom_mode: c.mode().custom_mode(),
        mavtype: MavType::MAV_TYPE_QUADROTOR,
        autopilot: MavAutopilot::MAV_AUTOPILOT_PX4,
        base_mode: base,
        system_status,
        mavlink_version: 3,
    }
}

pub fn sys_status(inst: &Instance, env: &Env) -> SYS_STATUS_DATA {
    let sensors = MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_3D_GYRO
        | MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_3D_ACCEL
        | MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_3D_MAG
        | MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
        | MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_GPS
        | MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
        | MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
        | MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
        | MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
        | MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
        | MavSysStatusSensor::MAV_SYS_STATUS_AHRS;
    let c = &inst.autopilot.commander;
    let mut health = if c.ready() {
        sensors
    } else {
        sensors & !MavSysStatusSensor::MAV_SYS_STATUS_AHRS
    };
    // PX4 reports "arming would be allowed in this mode" in the health word only; MAVSDK's
    // `is_armable` reads exactly this bit.
    if c.can_arm(env.t_s) {
        health |= MavSysStatusSensor::MAV_SYS_STATUS_PREARM_CHECK;
    }
    let errors: u64 = inst.links.iter().map(|l| l.stats.rx.errors()).sum();
    SYS_STATUS_DATA {
        onboard_control_sensors_present: sensors,
        onboard_control_sensors_enabled: sensors,
        onboard_control_sensors_health: health,
        load: env.load_permille.min(1000),
        voltage_battery: 16_200,
        current_battery: -1,
        drop_rate_comm: 0,
        errors_comm: errors.min(u64::from(u16::MAX)) as u16,
        errors_count1: 0,
        errors_count2: 0,
        errors_count3: 0,
        errors_count4: 0,
        battery_remaining: 100,
    }
}

/// PX4's EXTENDED_SYS_STATE stream: ON_GROUND while the land detector says landed; otherwise
/// TAKEOFF / LANDING while the navigator's current setpoint is a takeoff / land one, IN_AIR else.
pub fn extended_sys_state(inst: &Instance) -> EXTENDED_SYS_STATE_DATA {
    let c = &inst.autopilot.commander;
    let landed_state = if inst.autopilot.landed() && !inst.physics.is_frozen() {
        MavLandedState::MAV_LANDED_STATE_ON_GROUND
    } else if c.mode() == FlightMode::Land {
        MavLandedState::MAV_LANDED_STATE_LANDING
    } else if c.mode() == FlightMode::Takeoff && c.armed() {
        MavLandedState::MAV_LANDED_STATE_TAKEOFF
    } else {
        MavLandedState::MAV_LANDED_STATE_IN_AIR
    };
    EXTENDED_SYS_STATE_DATA {
        vtol_state: MavVtolState::MAV_VTOL_STATE_UNDEFINED,
        landed_state,
    }
}

pub fn home_position(inst: &Instance) -> HOME_POSITION_DATA {
    let (latitude, longitude, altitude) = inst.home_global;
    let h = inst.home_local_m.cast::<f32>();
    HOME_POSITION_DATA {
        latitude,
        longitude,
        altitude,
        x: h.x,
        y: h.y,
        z: h.z,
        q: [1.0, 0.0, 0.0, 0.0],
        approach_x: 0.0,
        approach_y: 0.0,
        approach_z: 0.0,
    }
}

pub fn autopilot_version(inst: &Instance) -> AUTOPILOT_VERSION_DATA {
    AUTOPILOT_VERSION_DATA {
        capabilities: MavProtocolCapability::MAV_PROTOCOL_CAPABILITY_MAVLINK2
            | MavProtocolCapability::MAV_PROTOCOL_CAPABILITY_COMMAND_INT
            | MavProtocolCapability::MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
            | MavProtocolCapability::MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE,
        uid: 0x5349_4D00_0000_0000 | u64::from(inst.system_id),
        flight_sw_version: FLIGHT_SW_VERSION,
        middleware_sw_version: FLIGHT_SW_VERSION,
        os_sw_version: 0,
        board_version: 0,
        vendor_id: 0,
        product_id: 0,
        flight_custom_version: *b"vehsim\0\0",
        middleware_custom_version: [0; 8],
        os_custom_version: [0; 8],
    }
}

pub fn attitude_quaternion(e: &Estimate) -> ATTITUDE_QUATERNION_DATA {
    ATTITUDE_QUATERNION_DATA {
        time_boot_ms: e.time_boot_ms,
        q1: e.q[0],
        q2: e.q[1],
        q3: e.q[2],
        q4: e.q[3],
        rollspeed: e.w_radps.x,
        pitchspeed: e.w_radps.y,
        yawspeed: e.w_radps.z,
    }
}

pub fn attitude(e: &Estimate) -> ATTITUDE_DATA {
    ATTITUDE_DATA {
        time_boot_ms: e.time_boot_ms,
        roll: e.euler_rad[0],
        pitch: e.euler_rad[1],
        yaw: e.euler_rad[2],
        rollspeed: e.w_radps.x,
        pitchspeed: e.w_radps.y,
        yawspeed: e.w_radps.z,
    }
}

pub fn local_position_ned(e: &Estimate) -> LOCAL_POSITION_NED_DATA {
    LOCAL_POSITION_NED_DATA {
        time_boot_ms: e.time_boot_ms,
        x: e.p_local_m.x,
        y: e.p_local_m.y,
        z: e.p_local_m.z,
        vx: e.v_mps.x,
        vy: e.v_mps.y,
        vz: e.v_mps.z,
    }
}

/// Sends a stream's message on link `l` now (also used for REQUEST_MESSAGE).
pub fn send_stream(
    inst: &mut Instance,
    l: usize,
    stream: Stream,
    est: &mut Option<Estimate>,
    env: &mut Env,
) {
    match stream {
        Stream::Heartbeat => {
            let m = heartbeat(inst);
            inst.send(l, &m, env);
        }
        Stream::SysStatus => {
            let m = sys_status(inst, env);
            inst.send(l, &m, env);
        }
        Stream::ExtendedSysState => {
            let m = extended_sys_state(inst);
            inst.send(l, &m, env);
        }
        Stream::HomePosition => {
            let m = home_position(inst);
            inst.send(l, &m, env);
        }
        Stream::AttitudeQuaternion | Stream::Attitude | Stream::LocalPositionNed => {
            let e = *est.get_or_insert_with(|| estimate(inst, env));
            match stream {
                Stream::AttitudeQuaternion => inst.send(l, &attitude_quaternion(&e), env),
                Stream::Attitude => inst.send(l, &attitude(&e), env),
                _ => inst.send(l, &local_position_ned(&e), env),
            }
        }
    }
}

/// Sends every stream that is due at `env.t_s` on every link of `inst`.
pub fn send_due(inst: &mut Instance, env: &mut Env) {
    let ready = inst.autopilot.commander.ready();
    let mut est = None;
    let mut due = [false; STREAM_COUNT];
    for l in 0..inst.links.len() {
        if !inst.links[l].streams.take_due(env.t_s, &mut due) {
            continue;
        }
        for stream in ALL_STREAMS {
            if due[stream as usize] && (ready || !stream.needs_estimate()) {
                send_stream(inst, l, stream, &mut est, env);
            }
        }
    }
}
