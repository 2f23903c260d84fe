//! The flight stack of one vehicle: the [`Commander`] decides the mode, and this module picks the
//! controller chain that mode flies and turns it into a rotor command.
//!
//! - OFFBOARD, rates: body-rate setpoint → rate PID.
//! - OFFBOARD, attitude: attitude controller → rate PID.
//! - Hold / Takeoff / Land: position controller → attitude controller → rate PID, through
//!   PX4's smooth takeoff ([`crate::takeoff::TakeoffHandling`]: idle until spooled up and asked
//!   to climb, then the ramp of the upward speed limit); idle on the ground.
//! - Disarmed: no thrust, no torque.
//!
//! It also plays the parts of PX4's navigator that the modes need (the takeoff item: its
//! altitude, when it is reached, and that Hold after a takeoff keeps the takeoff target) and of
//! its multicopter land detector: landed is the ground contact of the physics (confirmed for
//! [`crate::vehicle::LANDED_AFTER_S`]) while the thrust demand is at or below PX4's minimum
//! throttle of `MulticopterLandDetector::_get_maybe_landed_state` (MPC_THR_MIN + 10 % of the way to
//! MPC_THR_HOVER in the position-controlled modes, MPC_MANTHR_MIN + 0.01 otherwise); more thrust
//! than that is "not landed" at once, as in PX4, before the vehicle has left the ground.
//!
//! Offboard setpoints are only flown in OFFBOARD; they are kept, and their arrival feeds the
//! commander's proof of life, in every mode. Pure: time and state are passed in.

use nalgebra::{UnitQuaternion, Vector3};

use crate::attitude_control::{self, AttitudeGains};
use crate::commander::{Commander, FlightMode, Notice};
use crate::model::Wrench;
use crate::position_control::{Limits, PositionControl, PositionTarget};
use crate::rate_control::{torque_from_accel, RateControl};
use crate::takeoff::{
    self, ClimbProfile, TakeoffHandling, TakeoffParams, TakeoffRequest, TakeoffState,
};
use crate::vehicle::{StepInfo, VehiclePhysics};

/// A SET_ATTITUDE_TARGET, decoded.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum OffboardSetpoint {
    /// Body FRD rates; `thrust` normalised 0..1, `None` = keep the previous thrust.
    Rates {
        rates_radps: Vector3<f64>,
        thrust: Option<f64>,
    },
    /// Body-to-NED attitude; `yaw_rate_ff_radps` NaN when absent.
    Attitude {
        q: UnitQuaternion<f64>,
        yaw_rate_ff_radps: f64,
        thrust: Option<f64>,
    },
}

/// What the inner loops were asked for on the last update (for the truth log).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ControlOutput {
    pub rate_sp_radps: Vector3<f64>,
    /// Normalised collective thrust demand.
    pub thrust: f64,
    pub command: Wrench,
}

/// MPC_TILTMAX_LND: the tilt limit until the takeoff is done.
pub const TILT_MAX_LANDING_RAD: f64 = 12.0 * std::f64::consts::PI / 180.0;

#[derive(Debug, Clone)]
pub struct Autopilot {
    pub commander: Commander,
    pub rate: RateControl,
    pub attitude: AttitudeGains,
    pub position: PositionControl,
    /// MPC_THR_HOVER.
    pub hover_thrust: f64,
    /// MPC_LAND_SPEED, m/s.
    pub land_speed_mps: f64,
    /// MIS_TAKEOFF_ALT, MPC_TKO_SPEED, MPC_TKO_RAMP_T, COM_SPOOLUP_TIME, NAV_MC_ALT_RAD.
    pub takeoff_params: TakeoffParams,
    /// Home (NED, common frame): the takeoff item's height is measured from it.
    pub home_ned_m: Vector3<f64>,
    setpoint: Option<OffboardSetpoint>,
    takeoff: Option<TakeoffHandling>,
    climb: ClimbProfile,
    /// A NAV_TAKEOFF not yet used by a takeoff (PX4's takeoff triplet).
    takeoff_request: Option<TakeoffRequest>,
    /// The takeoff item's position (NED, common frame).
    takeoff_target_m: Vector3<f64>,
    landed: bool,
    offboard_thrust: f64,
    hold_target_m: Vector3<f64>,
    yaw_sp_rad: f64,
    last_mode: Option<FlightMode>,
    last_armed: bool,
    output: ControlOutput,
}

impl Autopilot {
    pub fn new(
        commander: Commander,
        rate: RateControl,
        position: PositionControl,
        hover_thrust: f64,
    ) -> Self {
        Self {
            commander,
            rate,
            attitude: AttitudeGains::default(),
            position,
            hover_thrust,
            land_speed_mps: 0.7,
            takeoff_params: TakeoffParams::default(),
            home_ned_m: Vector3::zeros(),
            setpoint: None,
            takeoff: None,
            climb: ClimbProfile::default(),
            takeoff_request: None,
            takeoff_target_m: Vector3::zeros(),
            landed: false,
            offboard_thrust: 0.0,
            hold_target_m: Vector3::zeros(),
            yaw_sp_rad: 0.0,
            last_mode: None,
            last_armed: false,
            output: ControlOutput::default(),
        }
    }

    /// A valid setpoint arrived at `t_s`.
    pub fn on_setpoint(&mut self, setpoint: OffboardSetpoint, t_s: f64) {
        self.setpoint = Some(setpoint);
        self.commander.on_setpoint(t_s);
    }

    pub fn has_setpoint(&self) -> bool {
        self.setpoint.is_some()
    }

    pub fn output(&self) -> &ControlOutput {
        &self.output
    }

    /// Where hold keeps the vehicle (NED, common frame).
    pub fn hold_target_m(&self) -> Vector3<f64> {
        self.hold_target_m
    }

    /// Where the takeoff climbs to (NED, common frame), once a takeoff has started.
    pub fn takeoff_target_m(&self) -> Vector3<f64> {
        self.takeoff_target_m
    }

    /// mc_pos_control's takeoff state (Disarmed before the first update).
    pub fn takeoff_state(&self) -> TakeoffState {
        self.takeoff
            .as_ref()
            .map_or(TakeoffState::Disarmed, TakeoffHandling::state)
    }

    /// The land detector's verdict at the last update.
    pub fn landed(&self) -> bool {
        self.landed
    }

    /// A MAV_CMD_NAV_TAKEOFF arrived: kept until a takeoff uses it (at once if one is flying,
    /// otherwise when Takeoff next starts), as PX4's navigator keeps its takeoff triplet.
    pub fn request_takeoff(&mut self, request: TakeoffRequest) {
        self.takeoff_request = Some(request);
    }

    /// PX4's minimum throttle of the land detector for the current mode.
    fn landed_throttle(&self) -> f64 {
        let thr_min = self.position.gains.thrust_min;
        if self.commander.mode() == FlightMode::Offboard {
            // MPC_MANTHR_MIN + 0.01 when the climb rate is not controlled.
            0.08 + 0.01
        } else {
            thr_min + (self.hover_thrust - thr_min) * 0.1
        }
    }

    /// Runs the commander and the controllers for the step starting at `t_s`.
    pub fn update(
        &mut self,
        t_s: f64,
        dt_s: f64,
        vehicle: &VehiclePhysics,
        notices: &mut Vec<Notice>,
    ) -> Wrench {
        let armed_before = self.commander.armed();
        let landed = vehicle.landed()
            && !vehicle.is_frozen()
            && !(armed_before && self.output.thrust > self.landed_throttle());
        self.landed = landed;
        let taking_off = armed_before
            && self.commander.mode() == FlightMode::Takeoff
            && self.takeoff_state() >= TakeoffState::Rampup;
        self.commander.update(t_s, landed, taking_off, notices);
        let state = *vehicle.state();
        let q = state.attitude();
        let mut mode = self.commander.mode();
        let armed = self.commander.armed();

        if self.last_mode != Some(mode) || self.last_armed != armed {
            self.enter(mode, armed, &state.p_m, &q, notices);
            self.last_mode = Some(mode);
            self.last_armed = armed;
        } else if mode == FlightMode::Takeoff && armed && self.takeoff_request.is_some() {
            // A new NAV_TAKEOFF during the takeoff: a new target (`Takeoff::on_active`).
            self.start_takeoff(&state.p_m, notices);
        }
        if mode == FlightMode::Takeoff
            && armed
            && takeoff::reached(
                state.p_m.z,
                self.takeoff_target_m.z,
                self.home_ned_m.z,
                landed,
                &self.takeoff_params,
            )
            && self.commander.on_takeoff_complete(landed)
        {
            // Hold after a takeoff keeps the takeoff item as its target (the navigator does not
            // reset the triplet from Takeoff to Loiter), so the climb goes on to the altitude.
            mode = FlightMode::Hold;
            self.hold_target_m = self.takeoff_target_m;
            self.last_mode = Some(mode);
        }

        let handling = self
            .takeoff
            .get_or_insert_with(|| TakeoffHandling::new(armed && !landed));
        if !armed {
            handling.update_state(
                t_s,
                false,
                landed,
                false,
                false,
                self.takeoff_params.spoolup_time_s,
            );
            self.rate.reset_integral();
            self.output = ControlOutput::default();
            return Wrench::default();
        }

        let on_ground = vehicle.in_contact();
        let gains = self.position.gains;
        let p = self.takeoff_params;
        let tko = self.takeoff_target_m;
        // FlightTask::_checkTakeoff: a position setpoint above the vehicle asks to take off.
        let want_takeoff = match mode {
            FlightMode::Hold => self.hold_target_m.z,
            FlightMode::Takeoff => tko.z,
            _ => f64::INFINITY,
        } < state.p_m.z - takeoff::WANT_TAKEOFF_MIN_ALT_M;
        handling.update_state(
            t_s,
            true,
            landed,
            want_takeoff,
            mode == FlightMode::Offboard,
            p.spoolup_time_s,
        );
        // The ramp goes to FlightTaskAuto's vertical constraint (1.2 × MPC_Z_V_AUTO_UP, capped
        // at MPC_Z_VEL_MAX_UP); the takeoff speed itself is the trajectory's.
        let ramp_vz_init = -takeoff::PX4_ONE_G / gains.vel_p.z.max(0.01);
        let speed_up =
            handling.update_ramp(dt_s, gains.vel_max_up_mps, p.tko_ramp_t_s, ramp_vz_init);
        let takeoff_state = handling.state();
        if mode != FlightMode::Takeoff || takeoff_state < TakeoffState::Rampup {
            self.climb.reset();
        }
        let target = match mode {
            FlightMode::Hold => Some(PositionTarget::Hold {
                p_ned_m: self.hold_target_m,
            }),
            FlightMode::Takeoff
                if self.home_ned_m.z - state.p_m.z < takeoff::TAKEOFF_PROFILE_BELOW_M =>
            {
                let climb = self
                    .climb
                    .update(dt_s, state.p_m.z - tko.z, &p, gains.vel_max_up_mps);
                Some(PositionTarget::Descend {
                    xy_ned_m: [tko.x, tko.y],
                    descent_mps: -climb,
                })
            }
            FlightMode::Takeoff => Some(PositionTarget::Hold { p_ned_m: tko }),
            FlightMode::Land => Some(PositionTarget::Descend {
                xy_ned_m: [self.hold_target_m.x, self.hold_target_m.y],
                descent_mps: self.land_speed_mps,
            }),
            FlightMode::Offboard => None,
        };

        let (rate_sp, thrust) = match (mode, target) {
            (FlightMode::Offboard, _) | (_, None) => match self.setpoint {
                Some(OffboardSetpoint::Rates {
                    rates_radps,
                    thrust,
                }) => {
                    if let Some(t) = thrust {
                        self.offboard_thrust = t;
                    }
                    (rates_radps, self.offboard_thrust)
                }
                Some(OffboardSetpoint::Attitude {
                    q: q_sp,
                    yaw_rate_ff_radps,
                    thrust,
                }) => {
                    if let Some(t) = thrust {
                        self.offboard_thrust = t;
                    }
                    let rates = attitude_control::rate_setpoint(
                        &q,
                        &q_sp,
                        yaw_rate_ff_radps,
                        &self.attitude,
                    );
                    (rates, self.offboard_thrust)
                }
                None => (Vector3::zeros(), 0.0),
            },
            (_, Some(_)) if takeoff_state < TakeoffState::Rampup => {
                // Not taken off (spooling up, or nothing asks to climb): motors at idle, no
                // integrator windup, as mc_pos_control does.
                self.position.reset();
                (Vector3::zeros(), 0.0)
            }
            (FlightMode::Hold | FlightMode::Land, Some(_))
                if on_ground && (mode == FlightMode::Land || landed) =>
            {
                // Motors at idle on the ground: PX4 does not fight the ground in hold or land.
                self.position.reset();
                (Vector3::zeros(), 0.0)
            }
            (_, Some(target)) => {
                let flying = takeoff_state >= TakeoffState::Flight;
                let limits = Limits {
                    vel_max_up_mps: speed_up.min(gains.vel_max_up_mps),
                    // "Allow ramping from zero thrust on takeoff".
                    thrust_min: if flying { gains.thrust_min } else { 0.0 },
                    tilt_max_rad: if flying {
                        gains.tilt_max_rad
                    } else {
                        TILT_MAX_LANDING_RAD
                    },
                };
                let sp = self.position.update_limited(
                    &target,
                    &state,
                    self.yaw_sp_rad,
                    self.hover_thrust,
                    vehicle.airframe.params.gravity_mps2,
                    dt_s,
                    &limits,
                );
                let rates = attitude_control::rate_setpoint(&q, &sp.q_sp, f64::NAN, &self.attitude);
                (rates, sp.thrust)
            }
        };

        let thrust = if thrust.is_finite() {
            thrust.clamp(0.0, 1.0)
        } else {
            0.0
        };
        let accel = self.rate.update(
            &state.w_radps,
            &rate_sp,
            vehicle.angular_accel(),
            dt_s,
            on_ground,
        );
        let params = &vehicle.airframe.params;
        let command = Wrench {
            thrust_n: thrust * params.thrust_max_n,
            torque_nm: torque_from_accel(&params.inertia_kgm2, &state.w_radps, &accel),
        };
        self.output = ControlOutput {
            rate_sp_radps: rate_sp,
            thrust,
            command,
        };
        command
    }

    /// Feeds the actuator saturation of the last step back into the rate loop (anti-windup).
    pub fn after_step(&mut self, info: &StepInfo) {
        self.rate
            .set_saturation(info.torque_saturated_pos, info.torque_saturated_neg);
    }

    fn enter(
        &mut self,
        mode: FlightMode,
        armed: bool,
        p_m: &Vector3<f64>,
        q: &UnitQuaternion<f64>,
        notices: &mut Vec<Notice>,
    ) {
        self.hold_target_m = *p_m;
        self.yaw_sp_rad = q.euler_angles().2;
        self.position.reset();
        if mode != FlightMode::Offboard {
            self.offboard_thrust = 0.0;
        }
        if mode == FlightMode::Takeoff && armed {
            // The navigator runs only while armed: the takeoff starts at the switch to Takeoff
            // when armed, or at arming in Takeoff (`Takeoff::on_activation`).
            self.start_takeoff(p_m, notices);
        }
    }

    /// `Takeoff::set_takeoff_position`: over the current position, to the requested altitude
    /// or MIS_TAKEOFF_ALT above the current one; the request is used up.
    fn start_takeoff(&mut self, p_m: &Vector3<f64>, notices: &mut Vec<Notice>) {
        let requested = self.takeoff_request.take().and_then(|r| r.z_ned_m);
        let z = takeoff::target_z(p_m.z, requested, &self.takeoff_params, notices);
        self.takeoff_target_m = Vector3::new(p_m.x, p_m.y, z);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::commander::CommanderParams;
    use crate::model::RigidBodyState;
    use crate::position_control::PositionGains;
    use crate::rate_control::RateGains;
    use crate::vehicle::Airframe;

    const DT: f64 = 0.004;

    fn autopilot(airframe: &Airframe, mode: FlightMode, armed: bool) -> Autopilot {
        let mut c = Commander::new(CommanderParams::default(), mode, armed);
        c.set_ready();
        Autopilot::new(
            c,
            RateControl::new(RateGains::default()),
            PositionControl::new(PositionGains::default()),
            airframe.hover_thrust(),
        )
    }

    fn fly(ap: &mut Autopilot, v: &mut VehiclePhysics, from_s: f64, to_s: f64) {
        let mut t = from_s;
        let mut notices = Vec::new();
        while t < to_s {
            let cmd = ap.update(t, DT, v, &mut notices);
            let info = v.step(&cmd, &Vector3::zeros(), DT);
            ap.after_step(&info);
            t += DT;
        }
    }

    #[test]
    fn hold_keeps_position_in_the_air() {
        let airframe = Airframe::quad();
        let p0 = Vector3::new(3.0, -2.0, -10.0);
        let mut v = VehiclePhysics::new(airframe.clone(), RigidBodyState::at_rest(p0), false);
        let mut ap = autopilot(&airframe, FlightMode::Hold, true);
        fly(&mut ap, &mut v, 0.0, 10.0);
        let err = (v.state().p_m - p0).norm();
        assert!(err < 0.05, "hold error {err} m");
    }

    #[test]
    fn px4_sih_holds_position_at_half_throttle() {
        let airframe = Airframe::px4_sih();
        let p0 = Vector3::new(0.0, 0.0, -10.0);
        let mut v = VehiclePhysics::new(airframe.clone(), RigidBodyState::at_rest(p0), false);
        let mut c = Commander::new(CommanderParams::default(), FlightMode::Hold, true);
        c.set_ready();
        let mut ap = Autopilot::new(
            c,
            RateControl::new(crate::px4_sih::rate_gains()),
            PositionControl::new(PositionGains::default()),
            airframe.hover_thrust(),
        );
        fly(&mut ap, &mut v, 0.0, 10.0);
        assert!(
            (v.state().p_m - p0).norm() < 0.05,
            "held at {}",
            v.state().p_m
        );
        // The throttle the hold loop settles on: PX4's MPC_THR_HOVER of 0.5 for this airframe
        // (0.49 with g = 9.81 against 4 x 5 N).
        let thrust = ap.output().thrust;
        assert!((thrust - 0.5).abs() < 0.01, "hover throttle {thrust}");
    }

    #[test]
    fn hold_recovers_a_displacement() {
        let airframe = Airframe::quad();
        let mut v = VehiclePhysics::new(
            airframe.clone(),
            RigidBodyState {
                v_mps: Vector3::new(2.0, 0.0, -1.0),
                ..RigidBodyState::at_rest(Vector3::new(0.0, 0.0, -10.0))
            },
            false,
        );
        let mut ap = autopilot(&airframe, FlightMode::Hold, true);
        fly(&mut ap, &mut v, 0.0, 15.0);
        assert!(v.state().v_mps.norm() < 0.05, "v {}", v.state().v_mps);
        assert!((v.state().p_m - ap.hold_target_m()).norm() < 0.1);
    }

    #[test]
    fn land_descends_touches_down_and_goes_idle() {
        let airframe = Airframe::quad();
        let mut v = VehiclePhysics::new(
            airframe.clone(),
            RigidBodyState::at_rest(Vector3::new(0.0, 0.0, -3.0)),
            false,
        );
        let mut ap = autopilot(&airframe, FlightMode::Land, true);
        fly(&mut ap, &mut v, 0.0, 3.0);
        assert!(
            (v.state().v_mps.z - 0.7).abs() < 0.1,
            "descent {}",
            v.state().v_mps.z
        );
        fly(&mut ap, &mut v, 3.0, 8.0);
        assert!(v.landed());
        assert!(!ap.commander.armed(), "disarmed after landing");
    }

    #[test]
    fn offboard_rates_and_thrust_are_flown_only_in_offboard() {
        use crate::commander::CmdResult;
        let airframe = Airframe::quad();
        let mut v = VehiclePhysics::new(
            airframe.clone(),
            RigidBodyState::at_rest(Vector3::zeros()),
            false,
        );
        let mut ap = autopilot(&airframe, FlightMode::Hold, false);
        let mut notices = Vec::new();
        let climb = OffboardSetpoint::Rates {
            rates_radps: Vector3::zeros(),
            thrust: Some(0.8),
        };
        for step in 0..1000 {
            let t = step as f64 * DT;
            if step % 5 == 0 {
                ap.on_setpoint(climb, t);
            }
            if step == 300 {
                assert_eq!(ap.commander.request_arm(t).result, CmdResult::Accepted);
            }
            if step == 450 {
                assert!(v.landed(), "hold on the ground stays idle");
                assert_eq!(
                    ap.commander.request_px4_mode(6, 0, t).result,
                    CmdResult::Accepted
                );
            }
            let cmd = ap.update(t, DT, &v, &mut notices);
            let info = v.step(&cmd, &Vector3::zeros(), DT);
            ap.after_step(&info);
        }
        assert!(v.state().p_m.z < -2.0, "climbed to {}", v.state().p_m.z);
    }

    #[test]
    fn offboard_attitude_setpoints_are_tracked() {
        let airframe = Airframe::paper();
        let mut v = VehiclePhysics::new(
            airframe.clone(),
            RigidBodyState::at_rest(Vector3::new(0.0, 0.0, -20.0)),
            true,
        );
        let mut ap = autopilot(&airframe, FlightMode::Hold, false);
        let q_sp = UnitQuaternion::from_euler_angles(0.2, -0.1, 0.5);
        let sp = OffboardSetpoint::Attitude {
            q: q_sp,
            yaw_rate_ff_radps: f64::NAN,
            thrust: Some(airframe.hover_thrust()),
        };
        let mut notices = Vec::new();
        for step in 0..1000 {
            let t = step as f64 * DT;
            if step % 5 == 0 {
                ap.on_setpoint(sp, t);
            }
            if step == 300 {
                ap.commander.request_px4_mode(6, 0, t);
                ap.commander.request_arm(t);
            }
            let cmd = ap.update(t, DT, &v, &mut notices);
            if ap.commander.armed() {
                v.release(&cmd);
            }
            let info = v.step(&cmd, &Vector3::zeros(), DT);
            ap.after_step(&info);
        }
        let err = v.state().attitude().angle_to(&q_sp);
        assert!(err < 0.01, "attitude error {err} rad");
    }

    // --- Takeoff (PX4 v1.15: NAV_TAKEOFF / AUTO.TAKEOFF) -------------------------------------

    /// One recorded step of a takeoff flight.
    #[derive(Debug, Clone, Copy)]
    struct Sample {
        t: f64,
        z: f64,
        vz: f64,
        xy: f64,
        thrust: f64,
        mode: FlightMode,
        armed: bool,
        landed: bool,
    }

    struct TakeoffRun {
        samples: Vec<Sample>,
        notices: Vec<(f64, Notice)>,
    }

    impl TakeoffRun {
        fn texts(&self) -> Vec<&str> {
            self.notices.iter().map(|(_, n)| n.text.as_ref()).collect()
        }
        fn first(&self, pred: impl Fn(&Sample) -> bool) -> Option<Sample> {
            self.samples.iter().copied().find(|s| pred(s))
        }
        fn last(&self) -> Sample {
            *self.samples.last().unwrap()
        }
        fn peak_climb(&self) -> f64 {
            self.samples.iter().map(|s| -s.vz).fold(0.0, f64::max)
        }
    }

    fn ground_autopilot(airframe: &Airframe) -> (Autopilot, VehiclePhysics) {
        let gains = if airframe == &Airframe::px4_sih() {
            crate::px4_sih::rate_gains()
        } else {
            RateGains::default()
        };
        let mut c = Commander::new(CommanderParams::default(), FlightMode::Hold, false);
        c.set_ready();
        let ap = Autopilot::new(
            c,
            RateControl::new(gains),
            PositionControl::new(PositionGains::default()),
            airframe.hover_thrust(),
        );
        let v = VehiclePhysics::new(
            airframe.clone(),
            RigidBodyState::at_rest(Vector3::zeros()),
            false,
        );
        (ap, v)
    }

    /// Flies `to_s` seconds; `act(t, step, autopilot)` runs before each step's update.
    fn takeoff_run(
        ap: &mut Autopilot,
        v: &mut VehiclePhysics,
        to_s: f64,
        mut act: impl FnMut(f64, usize, &mut Autopilot),
    ) -> TakeoffRun {
        let mut run = TakeoffRun {
            samples: Vec::new(),
            notices: Vec::new(),
        };
        let mut notices = Vec::new();
        let mut step = 0;
        loop {
            let t = step as f64 * DT;
            if t >= to_s {
                break;
            }
            act(t, step, ap);
            let cmd = ap.update(t, DT, v, &mut notices);
            run.notices.extend(notices.drain(..).map(|n| (t, n)));
            let info = v.step(&cmd, &Vector3::zeros(), DT);
            ap.after_step(&info);
            let s = v.state();
            run.samples.push(Sample {
                t,
                z: s.p_m.z,
                vz: s.v_mps.z,
                xy: s.p_m.xy().norm(),
                thrust: ap.output().thrust,
                mode: ap.commander.mode(),
                armed: ap.commander.armed(),
                landed: ap.landed(),
            });
            step += 1;
        }
        run
    }

    /// As a ground station does it: arm at 0.1 s, NAV_TAKEOFF (altitude NaN) at 0.2 s.
    fn arm_then_takeoff(t: f64, step: usize, ap: &mut Autopilot) {
        if step == 25 {
            assert_eq!(ap.commander.request_arm(t).result, CmdResult::Accepted);
        }
        if step == 50 {
            ap.request_takeoff(TakeoffRequest { z_ned_m: None });
            assert_eq!(
                ap.commander.request_mode(FlightMode::Takeoff, t).result,
                CmdResult::Accepted
            );
        }
    }

    use crate::commander::CmdResult;

    #[test]
    fn takeoff_spools_up_ramps_climbs_to_mis_takeoff_alt_and_switches_to_hold() {
        for airframe in [Airframe::quad(), Airframe::px4_sih()] {
            let (mut ap, mut v) = ground_autopilot(&airframe);
            let run = takeoff_run(&mut ap, &mut v, 14.0, arm_then_takeoff);

            // Motors idle for COM_SPOOLUP_TIME (1 s) after arming at 0.1 s.
            for s in run.samples.iter().filter(|s| s.t < 1.1 - DT) {
                assert_eq!(s.thrust, 0.0, "idle at {}", s.t);
                assert_eq!(s.z, 0.0);
            }
            // The land detector: landed until the ramped throttle passes PX4's minimum, not
            // landed from then on; that is before the vehicle leaves the ground.
            let detected = run.first(|s| !s.landed).unwrap();
            let lift_off = run.first(|s| s.z < -0.01).unwrap();
            assert!(
                (1.5..2.5).contains(&detected.t) && detected.t < lift_off.t,
                "takeoff detected at {:.2} s, lift-off at {:.2} s",
                detected.t,
                lift_off.t
            );
            assert!(run
                .samples
                .iter()
                .filter(|s| s.t > detected.t)
                .all(|s| !s.landed));
            // Modes: Hold → Takeoff → Hold, the switch NAV_MC_ALT_RAD (0.8 m) below the target.
            let takeoff = run.first(|s| s.mode == FlightMode::Takeoff).unwrap();
            assert!((takeoff.t - 0.2).abs() < 1e-9);
            let hold = run
                .first(|s| s.t > takeoff.t && s.mode == FlightMode::Hold)
                .unwrap();
            assert!(
                (-1.75..=-1.69).contains(&hold.z),
                "Hold at z = {:.3} m",
                hold.z
            );
            assert!(run
                .samples
                .iter()
                .filter(|s| s.t >= takeoff.t && s.t < hold.t)
                .all(|s| s.mode == FlightMode::Takeoff));
            // The climb: vertical, about 0.8 m/s at its fastest to a 2.5 m target (PX4's
            // trajectory accelerates at MPC_TKO_SPEED / MPC_TKO_RAMP_T = 0.5 m/s² and brakes
            // to arrive), no overshoot, settled within 5 cm 3 s after the switch to Hold.
            let peak = run.peak_climb();
            assert!((0.65..1.2).contains(&peak), "peak climb {peak:.3} m/s");
            assert!(run.samples.iter().all(|s| s.z > -2.52 && s.xy < 0.02));
            let end = run.last();
            assert!(end.armed && end.mode == FlightMode::Hold);
            assert!((end.z + 2.5).abs() < 0.01, "holds at {:.3} m", end.z);
            let settled = run
                .first(|s| s.t > hold.t && (s.z + 2.5).abs() < 0.05)
                .unwrap();
            assert!(
                settled.t - hold.t < 4.0,
                "settled {:.2} s after Hold",
                settled.t - hold.t
            );
            assert_eq!(
                run.texts(),
                ["Using default takeoff altitude: 2.5 m", "Takeoff detected"]
            );
        }
    }

    #[test]
    fn a_takeoff_to_10_m_climbs_at_mpc_tko_speed() {
        for airframe in [Airframe::quad(), Airframe::px4_sih()] {
            let (mut ap, mut v) = ground_autopilot(&airframe);
            let run = takeoff_run(&mut ap, &mut v, 20.0, |t, step, ap| {
                if step == 0 {
                    ap.commander.request_arm(t);
                }
                if step == 300 {
                    ap.request_takeoff(TakeoffRequest {
                        z_ned_m: Some(-10.0),
                    });
                    ap.commander.request_mode(FlightMode::Takeoff, t);
                }
            });
            let peak = run.peak_climb();
            assert!((1.42..1.53).contains(&peak), "peak climb {peak:.3} m/s");
            // The trajectory cruises at 1.5 m/s; the vehicle follows within 0.1 m/s once the
            // velocity integrator has made up for the drag.
            let fast: Vec<_> = run.samples.iter().filter(|s| -s.vz > 1.3).collect();
            let climb_s = fast.last().unwrap().t - fast[0].t;
            assert!(climb_s > 3.0, "{climb_s:.1} s at 1.3 m/s or more");
            let hold = run
                .first(|s| s.t > 1.2 && s.mode == FlightMode::Hold)
                .unwrap();
            assert!((-9.25..=-9.19).contains(&hold.z), "Hold at {:.2}", hold.z);
            assert!((run.last().z + 10.0).abs() < 0.05, "{:.3}", run.last().z);
            assert!(!run.texts().iter().any(|t| t.contains("default")));
        }
    }

    #[test]
    fn takeoff_selected_while_disarmed_is_accepted_and_starts_at_arming() {
        let (mut ap, mut v) = ground_autopilot(&Airframe::px4_sih());
        let run = takeoff_run(&mut ap, &mut v, 14.0, |t, step, ap| {
            if step == 0 {
                // PX4 v1.15 accepts NAV_TAKEOFF disarmed: it is a mode change only.
                ap.request_takeoff(TakeoffRequest { z_ned_m: None });
                assert_eq!(
                    ap.commander.request_mode(FlightMode::Takeoff, t).result,
                    CmdResult::Accepted
                );
            }
            if step == 1000 {
                assert_eq!(ap.commander.request_arm(t).result, CmdResult::Accepted);
            }
        });
        let before: Vec<_> = run.samples.iter().filter(|s| s.t < 4.0).collect();
        assert!(before
            .iter()
            .all(|s| s.mode == FlightMode::Takeoff && !s.armed && s.z == 0.0 && s.landed));
        assert!(
            run.notices.iter().all(|(t, _)| *t >= 4.0),
            "nothing until armed"
        );
        let lift_off = run.first(|s| s.z < -0.01).unwrap();
        assert!(
            lift_off.t > 4.0 + 1.0 + 1.0,
            "spool-up and ramp after arming"
        );
        assert_eq!(run.last().mode, FlightMode::Hold);
        assert!((run.last().z + 2.5).abs() < 0.05);
        assert_eq!(
            run.texts(),
            ["Using default takeoff altitude: 2.5 m", "Takeoff detected"]
        );
    }

    #[test]
    fn a_takeoff_started_late_is_not_disarmed_by_com_disarm_prflt() {
        for takeoff_at_s in [9.5, 9.98] {
            let (mut ap, mut v) = ground_autopilot(&Airframe::quad());
            let step_at = (takeoff_at_s / DT).round() as usize;
            let run = takeoff_run(&mut ap, &mut v, 20.0, |t, step, ap| {
                if step == 0 {
                    ap.commander.request_arm(t);
                }
                if step == step_at {
                    ap.request_takeoff(TakeoffRequest { z_ned_m: None });
                    ap.commander.request_mode(FlightMode::Takeoff, t);
                }
            });
            assert!(run.samples.iter().all(|s| s.armed), "armed throughout");
            assert!((run.last().z + 2.5).abs() < 0.1);
        }
        // Without a takeoff the same vehicle disarms after COM_DISARM_PRFLT (10 s).
        let (mut ap, mut v) = ground_autopilot(&Airframe::quad());
        let run = takeoff_run(&mut ap, &mut v, 12.0, |t, step, ap| {
            if step == 0 {
                ap.commander.request_arm(t);
            }
        });
        let disarmed = run.first(|s| !s.armed).unwrap();
        assert!((disarmed.t - 10.0).abs() < 0.01, "{}", disarmed.t);
    }

    #[test]
    fn a_takeoff_that_asks_for_no_climb_stays_on_the_ground_and_disarms() {
        // param7 below the vehicle: PX4 raises it to the current altitude, nothing asks to
        // climb, the takeoff never counts as done while landed, and COM_DISARM_PRFLT applies.
        let (mut ap, mut v) = ground_autopilot(&Airframe::quad());
        let run = takeoff_run(&mut ap, &mut v, 12.0, |t, step, ap| {
            if step == 0 {
                ap.commander.request_arm(t);
                ap.request_takeoff(TakeoffRequest { z_ned_m: Some(5.0) });
                ap.commander.request_mode(FlightMode::Takeoff, t);
            }
        });
        assert!(run
            .samples
            .iter()
            .all(|s| s.z == 0.0 && s.mode == FlightMode::Takeoff));
        assert!(run.first(|s| !s.armed).unwrap().t < 10.1);
        assert_eq!(run.texts()[0], "Already higher than takeoff altitude");
    }

    #[test]
    fn a_new_nav_takeoff_during_the_climb_moves_the_target() {
        let (mut ap, mut v) = ground_autopilot(&Airframe::quad());
        let run = takeoff_run(&mut ap, &mut v, 20.0, |t, step, ap| {
            arm_then_takeoff(t, step, ap);
            if step == 1000 {
                assert_eq!(ap.commander.mode(), FlightMode::Takeoff);
                ap.request_takeoff(TakeoffRequest {
                    z_ned_m: Some(-6.0),
                });
                ap.commander.request_mode(FlightMode::Takeoff, t);
            }
        });
        let hold = run
            .first(|s| s.mode == FlightMode::Hold && s.t > 1.0)
            .unwrap();
        assert!(hold.z < -5.1, "Hold at {:.2}", hold.z);
        assert!((run.last().z + 6.0).abs() < 0.05);
    }

    #[test]
    fn takeoff_in_the_air_climbs_mis_takeoff_alt_above_the_current_altitude() {
        let airframe = Airframe::quad();
        let mut v = VehiclePhysics::new(
            airframe.clone(),
            RigidBodyState::at_rest(Vector3::new(0.0, 0.0, -12.0)),
            false,
        );
        let mut ap = autopilot(&airframe, FlightMode::Hold, true);
        let run = takeoff_run(&mut ap, &mut v, 12.0, |t, step, ap| {
            if step == 250 {
                ap.request_takeoff(TakeoffRequest { z_ned_m: None });
                ap.commander.request_mode(FlightMode::Takeoff, t);
            }
        });
        assert!(run.samples.iter().all(|s| s.armed && !s.landed));
        assert_eq!(run.last().mode, FlightMode::Hold);
        assert!((run.last().z + 14.5).abs() < 0.05, "{:.3}", run.last().z);
        assert_eq!(run.texts(), ["Using default takeoff altitude: 2.5 m"]);
    }
}
