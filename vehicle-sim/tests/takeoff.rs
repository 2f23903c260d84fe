//! PX4 v1.15's takeoff through the lockstep API, as a ground station flies it: COMMAND_LONG arm,
//! COMMAND_LONG NAV_TAKEOFF with a NaN altitude (MIS_TAKEOFF_ALT, 2.5 m), every answer drained
//! from the in-memory link: the ACKs, HEARTBEAT Hold → Takeoff → Hold, EXTENDED_SYS_STATE
//! ON_GROUND → TAKEOFF → IN_AIR, PX4's STATUSTEXTs, LOCAL_POSITION_NED and the truth of the climb;
//! then OFFBOARD from the hover after a SET_ATTITUDE_TARGET, as the formation controller engages.
//! `cargo test --release -p vehicle-sim --test takeoff -- --nocapture` prints the climb figures.

use mavlink::dialects::common::{
    AttitudeTargetTypemask, MavCmd, MavFrame, MavLandedState, MavMessage, MavResult,
    COMMAND_INT_DATA, COMMAND_LONG_DATA, SET_ATTITUDE_TARGET_DATA,
};
use mavlink::MessageData;
use vehicle_sim::frame::{self, FrameHeader, RxCounters};
use vehicle_sim::instance::HOME_ALT_M;
use vehicle_sim::lockstep::Lockstep;
use vehicle_sim::SimConfig;

const TAKEOFF: u32 = (4 << 16) | (2 << 24);
const LOITER: u32 = (4 << 16) | (3 << 24);
const OFFBOARD: u32 = 6 << 16;

struct Gcs {
    seq: u8,
}

impl Gcs {
    fn frame<D: MessageData>(&mut self, msg: &D) -> Vec<u8> {
        let mut out = Vec::new();
        let header = FrameHeader {
            system_id: 255,
            component_id: 190,
            sequence: self.seq,
        };
        self.seq = self.seq.wrapping_add(1);
        frame::encode(&mut out, header, msg);
        out
    }
}

fn command_long(cmd: MavCmd, p: [f32; 7]) -> COMMAND_LONG_DATA {
    COMMAND_LONG_DATA {
        command: cmd,
        param1: p[0],
        param2: p[1],
        param3: p[2],
        param4: p[3],
        param5: p[4],
        param6: p[5],
        param7: p[6],
        target_system: 1,
        target_component: 1,
        confirmation: 0,
    }
}

/// MAVSDK's `action.takeoff()`: NAV_TAKEOFF with everything NaN (altitude: MIS_TAKEOFF_ALT).
fn nav_takeoff(altitude_amsl_m: f32) -> COMMAND_LONG_DATA {
    let nan = f32::NAN;
    command_long(
        MavCmd::MAV_CMD_NAV_TAKEOFF,
        [nan, nan, nan, nan, nan, nan, altitude_amsl_m],
    )
}

fn arm() -> COMMAND_LONG_DATA {
    command_long(
        MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
        [1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
    )
}

fn rates(thrust: f32) -> SET_ATTITUDE_TARGET_DATA {
    SET_ATTITUDE_TARGET_DATA {
        time_boot_ms: 0,
        q: [1.0, 0.0, 0.0, 0.0],
        body_roll_rate: 0.0,
        body_pitch_rate: 0.0,
        body_yaw_rate: 0.0,
        thrust,
        target_system: 1,
        target_component: 1,
        type_mask: AttitudeTargetTypemask::ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE,
    }
}

/// Everything the vehicle said, with the simulated time it was drained at.
#[derive(Default)]
struct Log {
    msgs: Vec<(f64, MavMessage)>,
    /// (t, z, vz) of the truth at every step.
    truth: Vec<(f64, f64, f64)>,
}

impl Log {
    fn drain(&mut self, sim: &mut Lockstep) {
        let t = sim.t_s();
        let mut rx = RxCounters::default();
        let msgs = &mut self.msgs;
        sim.drain_outgoing(|_, d| {
            frame::for_each_frame(d, &mut rx, |f| {
                if let Ok(m) = frame::parse(&f) {
                    msgs.push((t, m));
                }
            })
        });
    }

    fn step_until(&mut self, sim: &mut Lockstep, t_s: f64) {
        while sim.t_s() < t_s - 1e-9 {
            sim.step();
            let tr = &sim.truth()[0];
            self.truth.push((tr.t_s, tr.p_ned_m.z, tr.v_ned_mps.z));
            self.drain(sim);
        }
    }

    fn acks(&self, cmd: MavCmd) -> Vec<MavResult> {
        self.msgs
            .iter()
            .filter_map(|(_, m)| match m {
                MavMessage::COMMAND_ACK(a) if a.command == cmd => Some(a.result),
                _ => None,
            })
            .collect()
    }

    /// HEARTBEAT custom modes from `from_s` on, repeats removed.
    fn modes(&self, from_s: f64) -> Vec<(f64, u32)> {
        let mut out: Vec<(f64, u32)> = Vec::new();
        for (t, m) in &self.msgs {
            if let MavMessage::HEARTBEAT(h) = m {
                if *t >= from_s && out.last().map(|l| l.1) != Some(h.custom_mode) {
                    out.push((*t, h.custom_mode));
                }
            }
        }
        out
    }

    fn landed_states(&self) -> Vec<(f64, MavLandedState)> {
        let mut out: Vec<(f64, MavLandedState)> = Vec::new();
        for (t, m) in &self.msgs {
            if let MavMessage::EXTENDED_SYS_STATE(e) = m {
                if out.last().map(|l| l.1) != Some(e.landed_state) {
                    out.push((*t, e.landed_state));
                }
            }
        }
        out
    }

    fn texts(&self) -> Vec<(f64, String)> {
        self.msgs
            .iter()
            .filter_map(|(t, m)| match m {
                MavMessage::STATUSTEXT(s) => Some((*t, s.text.to_str().unwrap_or("?").to_string())),
                _ => None,
            })
            .collect()
    }

    fn last_local_z(&self) -> f32 {
        self.msgs
            .iter()
            .rev()
            .find_map(|(_, m)| match m {
                MavMessage::LOCAL_POSITION_NED(p) => Some(p.z),
                _ => None,
            })
            .unwrap()
    }
}

fn ground_config(px4_sih: bool) -> SimConfig {
    let mut cfg = if px4_sih {
        SimConfig::px4_sih(1)
    } else {
        SimConfig::ground(1)
    };
    cfg.ready_delay_s = 0.5;
    cfg
}

/// Arm, then NAV_TAKEOFF: returns the log and the simulator at 16 s.
fn fly_takeoff(px4_sih: bool, takeoff: &[u8]) -> (Log, Lockstep) {
    let mut sim = Lockstep::new(ground_config(px4_sih)).unwrap();
    let mut gcs = Gcs { seq: 0 };
    let mut log = Log::default();
    log.step_until(&mut sim, 1.0);
    sim.deliver(0, &gcs.frame(&arm())).unwrap();
    log.step_until(&mut sim, 1.2);
    assert_eq!(
        log.acks(MavCmd::MAV_CMD_COMPONENT_ARM_DISARM),
        [MavResult::MAV_RESULT_ACCEPTED]
    );
    sim.deliver(0, takeoff).unwrap();
    log.step_until(&mut sim, 16.0);
    (log, sim)
}

#[test]
fn arm_then_nav_takeoff_climbs_to_mis_takeoff_alt_and_holds_on_every_airframe() {
    for px4_sih in [false, true] {
        let name = if px4_sih { "px4-sih" } else { "quad" };
        let mut gcs = Gcs { seq: 100 };
        let (log, sim) = fly_takeoff(px4_sih, &gcs.frame(&nav_takeoff(f32::NAN)));
        assert_eq!(
            log.acks(MavCmd::MAV_CMD_NAV_TAKEOFF),
            [MavResult::MAV_RESULT_ACCEPTED]
        );

        // HEARTBEAT: Hold (armed) → Takeoff → Hold.
        let modes = log.modes(1.0);
        let seq: Vec<u32> = modes.iter().map(|m| m.1).collect();
        assert_eq!(seq, [LOITER, TAKEOFF, LOITER], "{name}: {modes:x?}");
        // EXTENDED_SYS_STATE: ON_GROUND → TAKEOFF → IN_AIR.
        let landed = log.landed_states();
        let states: Vec<_> = landed.iter().map(|l| l.1).collect();
        assert_eq!(
            states,
            [
                MavLandedState::MAV_LANDED_STATE_ON_GROUND,
                MavLandedState::MAV_LANDED_STATE_TAKEOFF,
                MavLandedState::MAV_LANDED_STATE_IN_AIR
            ],
            "{name}: {landed:?}"
        );
        let texts = log.texts();
        let has = |s: &str| texts.iter().find(|(_, t)| t == s).map(|(t, _)| *t);
        let default_alt = has("Using default takeoff altitude: 2.5 m").expect("default altitude");
        let detected = has("Takeoff detected").expect("takeoff detected");
        assert!(default_alt < detected, "{texts:?}");

        // The truth: on the ground through the spool-up, a vertical climb, Hold at 2.5 m.
        let t_cmd = 1.2;
        let lift_off = log.truth.iter().find(|s| s.1 < -0.01).unwrap().0;
        let peak = log.truth.iter().map(|s| -s.2).fold(0.0, f64::max);
        let at = |z: f64| log.truth.iter().find(|s| s.1 < z).unwrap().0;
        let hold_t = modes[2].0;
        let end = sim.truth()[0];
        eprintln!(
            "{name}: takeoff detected {:.2} s after NAV_TAKEOFF, lift-off {:.2} s, peak climb \
             {peak:.2} m/s, 1 m at {:.2} s, Hold (HEARTBEAT) at {:.2} s, 2.45 m at {:.2} s, \
             z at 16 s {:.3} m, drift {:.3} m",
            detected - t_cmd,
            lift_off - t_cmd,
            at(-1.0) - t_cmd,
            hold_t - t_cmd,
            at(-2.45) - t_cmd,
            end.p_ned_m.z,
            end.p_ned_m.xy().norm()
        );
        assert!(
            lift_off - t_cmd > 1.0 + 0.5,
            "{name}: spool-up, then the ramp"
        );
        assert!((0.65..1.2).contains(&peak), "{name}: peak climb {peak}");
        assert!(
            log.truth.iter().all(|s| s.1 > -2.53),
            "{name}: no overshoot"
        );
        assert!(
            end.armed && end.main_mode == 4 && end.sub_mode == 3,
            "{name}: {end:?}"
        );
        assert!(
            (end.p_ned_m.z + 2.5).abs() < 0.01,
            "{name}: {}",
            end.p_ned_m.z
        );
        assert!(end.p_ned_m.xy().norm() < 0.02 && end.v_ned_mps.norm() < 0.02);
        assert!((log.last_local_z() + 2.5).abs() < 0.02);
    }
}

#[test]
fn nav_takeoff_altitude_is_amsl_by_command_long_and_command_int() {
    // HOME_POSITION reports HOME_ALT_M for a vehicle on the ground: 5 m above it is 5 m up.
    let target = (HOME_ALT_M + 5.0) as f32;
    let mut gcs = Gcs { seq: 0 };
    let long = gcs.frame(&nav_takeoff(target));
    let int = gcs.frame(&COMMAND_INT_DATA {
        param1: f32::NAN,
        param2: f32::NAN,
        param3: f32::NAN,
        param4: f32::NAN,
        x: i32::MAX,
        y: i32::MAX,
        z: target,
        command: MavCmd::MAV_CMD_NAV_TAKEOFF,
        target_system: 1,
        target_component: 1,
        frame: MavFrame::MAV_FRAME_GLOBAL,
        current: 0,
        autocontinue: 0,
    });
    for takeoff in [long, int] {
        let (log, sim) = fly_takeoff(true, &takeoff);
        assert_eq!(
            log.acks(MavCmd::MAV_CMD_NAV_TAKEOFF),
            [MavResult::MAV_RESULT_ACCEPTED]
        );
        let z = sim.truth()[0].p_ned_m.z;
        assert!((z + 5.0).abs() < 0.05, "at {z}");
        assert!(!log.texts().iter().any(|(_, t)| t.contains("default")));
    }
}

#[test]
fn nav_takeoff_while_disarmed_is_accepted_and_flies_once_armed() {
    let mut sim = Lockstep::new(ground_config(false)).unwrap();
    let mut gcs = Gcs { seq: 0 };
    let mut log = Log::default();
    log.step_until(&mut sim, 1.0);
    sim.deliver(0, &gcs.frame(&nav_takeoff(f32::NAN))).unwrap();
    log.step_until(&mut sim, 4.0);
    assert_eq!(
        log.acks(MavCmd::MAV_CMD_NAV_TAKEOFF),
        [MavResult::MAV_RESULT_ACCEPTED]
    );
    let t = sim.truth()[0];
    assert!(
        !t.armed && (t.main_mode, t.sub_mode) == (4, 2) && t.p_ned_m.z == 0.0,
        "{t:?}"
    );
    sim.deliver(0, &gcs.frame(&arm())).unwrap();
    log.step_until(&mut sim, 18.0);
    let t = sim.truth()[0];
    assert!(t.armed && (t.main_mode, t.sub_mode) == (4, 3), "{t:?}");
    assert!((t.p_ned_m.z + 2.5).abs() < 0.02, "{}", t.p_ned_m.z);
}

#[test]
fn do_set_mode_auto_takeoff_takes_off_to_mis_takeoff_alt() {
    let mut sim = Lockstep::new(ground_config(true)).unwrap();
    sim.set_param(Some(0), "MIS_TAKEOFF_ALT", 4.0).unwrap();
    let mut gcs = Gcs { seq: 0 };
    let mut log = Log::default();
    log.step_until(&mut sim, 1.0);
    sim.deliver(0, &gcs.frame(&arm())).unwrap();
    let mode = command_long(
        MavCmd::MAV_CMD_DO_SET_MODE,
        [1.0, 4.0, 2.0, 0.0, 0.0, 0.0, 0.0],
    );
    sim.deliver(0, &gcs.frame(&mode)).unwrap();
    log.step_until(&mut sim, 16.0);
    assert_eq!(
        log.acks(MavCmd::MAV_CMD_DO_SET_MODE),
        [MavResult::MAV_RESULT_ACCEPTED]
    );
    assert!((sim.truth()[0].p_ned_m.z + 4.0).abs() < 0.05);
    assert!(log
        .texts()
        .iter()
        .any(|(_, t)| t == "Using default takeoff altitude: 4.0 m"));
}

#[test]
fn offboard_from_the_takeoff_hover_after_a_setpoint() {
    let mut gcs = Gcs { seq: 0 };
    let (mut log, mut sim) = fly_takeoff(true, &gcs.frame(&nav_takeoff(f32::NAN)));
    // The formation controller's way in: stream setpoints, then switch to OFFBOARD.
    let hover = 9.81 / 20.0;
    let mut t = sim.t_s();
    let mut switched = false;
    while t < 20.0 {
        sim.deliver(0, &gcs.frame(&rates(hover))).unwrap();
        if !switched && t > 16.5 {
            let mode = command_long(
                MavCmd::MAV_CMD_DO_SET_MODE,
                [1.0, 6.0, 0.0, 0.0, 0.0, 0.0, 0.0],
            );
            sim.deliver(0, &gcs.frame(&mode)).unwrap();
            switched = true;
        }
        t += 0.02;
        log.step_until(&mut sim, t);
    }
    assert_eq!(
        log.acks(MavCmd::MAV_CMD_DO_SET_MODE),
        [MavResult::MAV_RESULT_ACCEPTED]
    );
    assert_eq!(log.modes(16.0).last().unwrap().1, OFFBOARD);
    let end = sim.truth()[0];
    assert!(end.armed && end.main_mode == 6, "{end:?}");
    // Hover thrust from 2.5 m: still in the air 3.5 s later.
    assert!(end.p_ned_m.z < -1.5, "{}", end.p_ned_m.z);
    assert_eq!(
        log.landed_states().last().unwrap().1,
        MavLandedState::MAV_LANDED_STATE_IN_AIR
    );
}
