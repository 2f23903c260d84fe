//! The flight stack of one vehicle: the [`Commander`] decides the mode, and this module picks the
//! controller chain that mode flies and turns it into a rotor command.
//!
//! - OFFBOARD, rates: body-rate setpoint → rate PID.
//! - OFFBOARD, attitude: attitude controller → rate PID.
//! - Hold / Land: position controller → attitude controller → rate PID (idle on the ground).
//! - Disarmed: no thrust, no torque.
//!
//! Offboard setpoints are only flown in OFFBOARD; they are kept, and their arrival feeds the
//! commander's proof of life, in every mode. Pure: time and state are passed in.

use nalgebra::{UnitQuaternion, Vector3};

use crate::attitude_control::{self, AttitudeGains};
use crate::commander::{Commander, FlightMode, Notice};
use crate::model::Wrench;
use crate::position_control::{PositionControl, PositionTarget};
use crate::rate_control::{torque_from_accel, RateControl};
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
    setpoint: Option<OffboardSetpoint>,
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
            setpoint: None,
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

    /// Runs the commander and the controllers for the step starting at `t_s`.
    pub fn update(
        &mut self,
        t_s: f64,
        dt_s: f64,
        vehicle: &VehiclePhysics,
        notices: &mut Vec<Notice>,
    ) -> Wrench {
        let landed = vehicle.landed() && !vehicle.is_frozen();
        self.commander.update(t_s, landed, notices);
        let state = *vehicle.state();
        let q = state.attitude();
        let mode = self.commander.mode();
        let armed = self.commander.armed();

        if self.last_mode != Some(mode) || self.last_armed != armed {
            self.enter(mode, &state.p_m, &q);
            self.last_mode = Some(mode);
            self.last_armed = armed;
        }

        if !armed {
            self.rate.reset_integral();
            self.output = ControlOutput::default();
            return Wrench::default();
        }

        let on_ground = vehicle.in_contact();
        let (rate_sp, thrust) = match mode {
            FlightMode::Offboard => match self.setpoint {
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
            FlightMode::Hold | FlightMode::Land
                if on_ground && (mode == FlightMode::Land || landed) =>
            {
                // Motors at idle on the ground: PX4 does not fight the ground in hold or land.
                self.position.reset();
                (Vector3::zeros(), 0.0)
            }
            FlightMode::Hold | FlightMode::Land => {
                let target = if mode == FlightMode::Hold {
                    PositionTarget::Hold {
                        p_ned_m: self.hold_target_m,
                    }
                } else {
                    PositionTarget::Descend {
                        xy_ned_m: [self.hold_target_m.x, self.hold_target_m.y],
                        descent_mps: self.land_speed_mps,
                    }
                };
                let sp = self.position.update(
                    &target,
                    &state,
                    self.yaw_sp_rad,
                    self.hover_thrust,
                    vehicle.airframe.params.gravity_mps2,
                    dt_s,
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

    fn enter(&mut self, mode: FlightMode, p_m: &Vector3<f64>, q: &UnitQuaternion<f64>) {
        self.hold_target_m = *p_m;
        self.yaw_sp_rad = q.euler_angles().2;
        self.position.reset();
        if mode != FlightMode::Offboard {
            self.offboard_thrust = 0.0;
        }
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
}
