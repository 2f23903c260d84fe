//! The physical vehicle around the rigid body: motor lag, actuator limits, linear drag against
//! the wind, angular damping, ground contact and the landed state. Pure: the caller passes `dt`
//! and the wind.
//!
//! Ground contact is a flat NED plane at `ground_z_m` (positive down). Touching it is inelastic;
//! while the thrust cannot lift the vehicle it rests level on its legs (position, velocity and
//! rates held, yaw kept), and after [`LANDED_AFTER_S`] of contact it counts as landed — the same
//! short confirmation PX4's land detector applies.

use nalgebra::{UnitQuaternion, Vector3};

use crate::model::{RigidBody, RigidBodyState, VehicleParams, Wrench};

/// Continuous ground contact needed before the vehicle reports itself landed.
pub const LANDED_AFTER_S: f64 = 0.5;

/// Everything physical about one vehicle that a scenario can set.
#[derive(Debug, Clone, PartialEq)]
pub struct Airframe {
    pub params: VehicleParams,
    /// First-order lag of thrust and torque behind the command (rotor spin-up), s. 0 = none.
    pub motor_tau_s: f64,
    /// Linear drag, N per m/s of velocity relative to the air. Wind acts only through it.
    pub drag_n_per_mps: f64,
    /// Angular damping, N m per rad/s of body rate (PX4 SIH's SIH_KDW). 0 = none.
    pub angular_drag_nm_per_radps: f64,
    /// NED z of the ground plane, m; `None` for no ground (the paper scenario flies at z > 0).
    pub ground_z_m: Option<f64>,
}

impl Airframe {
    /// The paper's vehicle made flyable: 3 kg, `I = diag(0.13, 0.13, 0.04)`, four rotors of
    /// 16 N (64 N in all, against a 44.6 N peak in the paper run), torque limits of 4 N·m in
    /// roll/pitch and 1 N·m in yaw, 20 ms motor lag, no drag, no ground.
    pub fn paper() -> Self {
        Self {
            params: VehicleParams {
                thrust_max_n: 64.0,
                torque_max_nm: Vector3::new(4.0, 4.0, 1.0),
                ..VehicleParams::paper()
            },
            motor_tau_s: 0.02,
            drag_n_per_mps: 0.0,
            angular_drag_nm_per_radps: 0.0,
            ground_z_m: None,
        }
    }

    /// A 1.5 kg quadrotor close to PX4's SITL iris: 4 × 7.5 N, `I = diag(0.029, 0.029, 0.055)`,
    /// 0.6/0.6/0.15 N·m torque limits, 20 ms motor lag, ground at z = 0, and PX4 SIH's drag per
    /// kilogram (1 N/(m/s) per kg, so 1.5 N/(m/s)): the same terminal speeds as a SIH vehicle.
    pub fn quad() -> Self {
        let mass_kg = 1.5;
        Self {
            params: VehicleParams {
                mass_kg,
                inertia_kgm2: nalgebra::Matrix3::from_diagonal(&Vector3::new(0.029, 0.029, 0.055)),
                thrust_max_n: 30.0,
                torque_max_nm: Vector3::new(0.6, 0.6, 0.15),
                gravity_mps2: 9.81,
            },
            motor_tau_s: 0.02,
            drag_n_per_mps: mass_kg * crate::px4_sih::DRAG_N_PER_MPS_PER_KG,
            angular_drag_nm_per_radps: 0.0,
            ground_z_m: Some(0.0),
        }
    }

    /// PX4 v1.15 SIH's default quadrotor (see [`crate::px4_sih`]).
    pub fn px4_sih() -> Self {
        crate::px4_sih::airframe()
    }

    /// Normalised thrust that balances gravity.
    pub fn hover_thrust(&self) -> f64 {
        (self.params.hover_thrust_n() / self.params.thrust_max_n).clamp(0.0, 1.0)
    }
}

/// What a step reports besides the new state.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct StepInfo {
    /// The wrench the rotors actually produced over the step (after lag and limits).
    pub applied: Wrench,
    /// Per-axis torque saturation of the command (positive, negative), for anti-windup.
    pub torque_saturated_pos: [bool; 3],
    pub torque_saturated_neg: [bool; 3],
}

/// One simulated airframe in flight or on the ground.
#[derive(Debug, Clone)]
pub struct VehiclePhysics {
    pub airframe: Airframe,
    body: RigidBody,
    actuator: Wrench,
    in_contact: bool,
    contact_s: f64,
    angular_accel: Vector3<f64>,
    /// Held at its state until [`VehiclePhysics::release`] (the paper scenario's initial state).
    frozen: bool,
}

impl VehiclePhysics {
    pub fn new(airframe: Airframe, state: RigidBodyState, frozen: bool) -> Self {
        let on_ground = airframe
            .ground_z_m
            .is_some_and(|z| state.p_m.z >= z - 1e-9 && state.v_mps.z >= 0.0);
        let mut s = state;
        if let (true, Some(z)) = (on_ground, airframe.ground_z_m) {
            s.p_m.z = z;
        }
        Self {
            body: RigidBody::new(airframe.params.clone(), s),
            airframe,
            actuator: Wrench::default(),
            in_contact: on_ground,
            contact_s: if on_ground { LANDED_AFTER_S } else { 0.0 },
            angular_accel: Vector3::zeros(),
            frozen,
        }
    }

    pub fn state(&self) -> &RigidBodyState {
        &self.body.state
    }

    pub fn actuator(&self) -> &Wrench {
        &self.actuator
    }

    pub fn angular_accel(&self) -> &Vector3<f64> {
        &self.angular_accel
    }

    pub fn is_frozen(&self) -> bool {
        self.frozen
    }

    pub fn in_contact(&self) -> bool {
        self.in_contact
    }

    /// On the ground long enough to count as landed.
    pub fn landed(&self) -> bool {
        self.in_contact && self.contact_s >= LANDED_AFTER_S
    }

    /// Changes the physical parameters in flight (parameter protocol).
    pub fn set_airframe(&mut self, airframe: Airframe) {
        self.body.params = airframe.params.clone();
        self.airframe = airframe;
    }

    /// Ends the kinematic hold: the rotors are taken to be already producing `command` (the
    /// vehicle was flying), so the release does not start with a lag transient.
    pub fn release(&mut self, command: &Wrench) {
        if self.frozen {
            self.frozen = false;
            self.actuator = command.saturated(&self.airframe.params);
        }
    }

    /// Advances by `dt_s` under the rotor `command` and the air moving at `wind_ned_mps`.
    pub fn step(&mut self, command: &Wrench, wind_ned_mps: &Vector3<f64>, dt_s: f64) -> StepInfo {
        let params = &self.airframe.params;
        let target = command.saturated(params);
        let mut info = StepInfo::default();
        for axis in 0..3 {
            info.torque_saturated_pos[axis] = command.torque_nm[axis] > params.torque_max_nm[axis];
            info.torque_saturated_neg[axis] = command.torque_nm[axis] < -params.torque_max_nm[axis];
        }
        if self.frozen {
            info.applied = target;
            return info;
        }

        let alpha = if self.airframe.motor_tau_s > 0.0 {
            1.0 - (-dt_s / self.airframe.motor_tau_s).exp()
        } else {
            1.0
        };
        self.actuator.thrust_n += (target.thrust_n - self.actuator.thrust_n) * alpha;
        self.actuator.torque_nm += (target.torque_nm - self.actuator.torque_nm) * alpha;
        info.applied = self.actuator;

        let w_before = self.body.state.w_radps;
        if self.in_contact && !self.can_lift() {
            self.rest_on_ground();
        } else {
            let f_ext_n = (wind_ned_mps - self.body.state.v_mps) * self.airframe.drag_n_per_mps;
            let tau_ext_nm = -self.body.state.w_radps * self.airframe.angular_drag_nm_per_radps;
            let actuator = self.actuator;
            self.body
                .step_with_torque(&actuator, &f_ext_n, &tau_ext_nm, dt_s);
            self.resolve_ground_contact();
        }
        self.angular_accel = (self.body.state.w_radps - w_before) / dt_s;
        self.contact_s = if self.in_contact {
            self.contact_s + dt_s
        } else {
            0.0
        };
        info
    }

    /// True if the rotors' upward force beats gravity (so a resting vehicle lifts off).
    fn can_lift(&self) -> bool {
        let up_dir = self.body.state.attitude() * Vector3::new(0.0, 0.0, -1.0);
        self.actuator.thrust_n * (-up_dir.z) > self.airframe.params.hover_thrust_n()
    }

    fn rest_on_ground(&mut self) {
        let Some(z) = self.airframe.ground_z_m else {
            return;
        };
        let s = &mut self.body.state;
        let yaw = s.attitude().euler_angles().2;
        s.p_m.z = z;
        s.v_mps = Vector3::zeros();
        s.w_radps = Vector3::zeros();
        s.q = *UnitQuaternion::from_euler_angles(0.0, 0.0, yaw).quaternion();
    }

    fn resolve_ground_contact(&mut self) {
        let Some(z) = self.airframe.ground_z_m else {
            self.in_contact = false;
            return;
        };
        let s = &mut self.body.state;
        if s.p_m.z < z {
            self.in_contact = false;
            return;
        }
        s.p_m.z = z;
        if s.v_mps.z > 0.0 {
            s.v_mps.z = 0.0;
        }
        self.in_contact = true;
        if !self.can_lift() {
            self.rest_on_ground();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn hover_command(a: &Airframe) -> Wrench {
        Wrench {
            thrust_n: a.params.hover_thrust_n(),
            torque_nm: Vector3::zeros(),
        }
    }

    #[test]
    fn hover_at_mg_holds_position_with_motor_lag_settled() {
        let airframe = Airframe::paper();
        let p0 = Vector3::new(14.0, 0.0, 2.0);
        // Created frozen and released at hover thrust: the rotors start already spun up.
        let mut v = VehiclePhysics::new(airframe.clone(), RigidBodyState::at_rest(p0), true);
        v.release(&hover_command(&airframe));
        let cmd = hover_command(&airframe);
        for _ in 0..2500 {
            v.step(&cmd, &Vector3::zeros(), 0.004);
        }
        assert!(
            (v.state().p_m - p0).norm() < 1e-9,
            "drift {}",
            (v.state().p_m - p0).norm()
        );
        assert!(v.state().v_mps.norm() < 1e-9);
        assert!(!v.in_contact());
    }

    #[test]
    fn free_fall_without_thrust_follows_half_g_t_squared() {
        let airframe = Airframe::paper();
        let g = airframe.params.gravity_mps2;
        let mut v = VehiclePhysics::new(airframe, RigidBodyState::at_rest(Vector3::zeros()), false);
        for _ in 0..500 {
            v.step(&Wrench::default(), &Vector3::zeros(), 0.004);
        }
        let t = 2.0;
        assert!(
            (v.state().p_m.z - 0.5 * g * t * t).abs() < 1e-9,
            "z {}",
            v.state().p_m.z
        );
        assert!((v.state().v_mps.z - g * t).abs() < 1e-9);
    }

    #[test]
    fn motor_lag_is_first_order() {
        let airframe = Airframe::paper();
        let tau = airframe.motor_tau_s;
        let mut v = VehiclePhysics::new(
            airframe,
            RigidBodyState::at_rest(Vector3::new(0.0, 0.0, -50.0)),
            false,
        );
        let cmd = Wrench {
            thrust_n: 40.0,
            torque_nm: Vector3::zeros(),
        };
        let dt = 0.001;
        let steps = (tau / dt).round() as usize;
        let mut applied = 0.0;
        for _ in 0..steps {
            applied = v.step(&cmd, &Vector3::zeros(), dt).applied.thrust_n;
        }
        let expected = 40.0 * (1.0 - (-1.0f64).exp());
        assert!((applied - expected).abs() < 0.05, "{applied} vs {expected}");
    }

    #[test]
    fn the_ground_stops_a_falling_vehicle_and_sets_landed() {
        let airframe = Airframe::quad();
        let mut v = VehiclePhysics::new(
            airframe,
            RigidBodyState::at_rest(Vector3::new(0.0, 0.0, -5.0)),
            false,
        );
        assert!(!v.landed());
        let mut max_z: f64 = -5.0;
        for _ in 0..(3.0 / 0.004) as usize {
            v.step(&Wrench::default(), &Vector3::zeros(), 0.004);
            max_z = max_z.max(v.state().p_m.z);
        }
        assert!(max_z <= 1e-12, "went below ground: {max_z}");
        assert_eq!(v.state().p_m.z, 0.0);
        assert_eq!(v.state().v_mps, Vector3::zeros());
        assert!(v.in_contact() && v.landed());
    }

    #[test]
    fn thrust_above_weight_lifts_off_the_ground() {
        let airframe = Airframe::quad();
        let mut v = VehiclePhysics::new(
            airframe.clone(),
            RigidBodyState::at_rest(Vector3::zeros()),
            false,
        );
        assert!(v.landed());
        let cmd = Wrench {
            thrust_n: airframe.params.hover_thrust_n() * 1.3,
            torque_nm: Vector3::zeros(),
        };
        for _ in 0..250 {
            v.step(&cmd, &Vector3::zeros(), 0.004);
        }
        assert!(v.state().p_m.z < -0.5, "z {}", v.state().p_m.z);
        assert!(!v.in_contact() && !v.landed());
    }

    #[test]
    fn frozen_vehicle_keeps_its_state_until_released() {
        let airframe = Airframe::paper();
        let s = RigidBodyState {
            v_mps: Vector3::new(-0.1, 0.9, -0.1),
            ..RigidBodyState::at_rest(Vector3::new(14.0, 0.0, 2.0))
        };
        let mut v = VehiclePhysics::new(airframe.clone(), s, true);
        for _ in 0..100 {
            v.step(&Wrench::default(), &Vector3::zeros(), 0.004);
        }
        assert_eq!(*v.state(), s);
        v.release(&hover_command(&airframe));
        v.step(&hover_command(&airframe), &Vector3::zeros(), 0.004);
        assert!((v.state().p_m - (s.p_m + s.v_mps * 0.004)).norm() < 1e-9);
    }

    #[test]
    fn drag_pulls_the_vehicle_toward_the_wind_speed() {
        let mut airframe = Airframe::paper();
        airframe.drag_n_per_mps = 1.0;
        let mut v = VehiclePhysics::new(
            airframe.clone(),
            RigidBodyState::at_rest(Vector3::zeros()),
            true,
        );
        v.release(&hover_command(&airframe));
        let wind = Vector3::new(2.0, 0.0, 0.0);
        for _ in 0..(30.0 / 0.004) as usize {
            v.step(&hover_command(&airframe), &wind, 0.004);
        }
        assert!(
            (v.state().v_mps.x - 2.0).abs() < 0.01,
            "vx {}",
            v.state().v_mps.x
        );
    }

    /// Flies `airframe` from rest high up with the body tilted by `roll_rad` and no torque, at the
    /// thrust whose vertical part balances gravity, and returns the velocity after `seconds`.
    fn velocity_under_constant_tilt(
        airframe: &Airframe,
        roll_rad: f64,
        seconds: f64,
    ) -> Vector3<f64> {
        let q = UnitQuaternion::from_euler_angles(roll_rad, 0.0, 0.0);
        let s = RigidBodyState {
            q: *q.quaternion(),
            ..RigidBodyState::at_rest(Vector3::new(0.0, 0.0, -1000.0))
        };
        let cmd = Wrench {
            thrust_n: airframe.params.hover_thrust_n() / roll_rad.cos(),
            torque_nm: Vector3::zeros(),
        };
        let mut v = VehiclePhysics::new(airframe.clone(), s, true);
        v.release(&cmd);
        for _ in 0..(seconds / 0.004).round() as usize {
            v.step(&cmd, &Vector3::zeros(), 0.004);
        }
        v.state().v_mps
    }

    #[test]
    fn px4_sih_terminal_velocity_under_a_constant_tilt_is_set_by_a_1_n_per_mps_drag() {
        let a = Airframe::px4_sih();
        let roll = 10f64.to_radians();
        // Tilted thrust m g tan(roll) sideways against drag k v: time constant m / k = 1 s.
        let v = velocity_under_constant_tilt(&a, roll, 25.0);
        let sideways_force_n = a.params.hover_thrust_n() * roll.tan();
        let measured_drag = sideways_force_n / v.y.abs();
        assert!(
            (measured_drag - 1.0).abs() < 1e-6,
            "drag {measured_drag} N/(m/s) from v = {v}"
        );
        assert!(v.z.abs() < 1e-6 && v.x.abs() < 1e-9, "level flight: {v}");
    }

    #[test]
    fn the_built_in_quad_has_px4_sih_drag_per_kilogram_so_the_same_terminal_speed() {
        let roll = 10f64.to_radians();
        let sih = velocity_under_constant_tilt(&Airframe::px4_sih(), roll, 25.0);
        let quad = velocity_under_constant_tilt(&Airframe::quad(), roll, 25.0);
        assert!(
            (sih.y - quad.y).abs() < 1e-6,
            "SIH {} m/s, quad {} m/s",
            sih.y,
            quad.y
        );
    }

    #[test]
    fn px4_sih_motor_lag_has_a_50_ms_time_constant_measured_from_a_step() {
        let a = Airframe::px4_sih();
        let hover = hover_command(&a);
        let mut v = VehiclePhysics::new(
            a.clone(),
            RigidBodyState::at_rest(Vector3::new(0.0, 0.0, -100.0)),
            true,
        );
        v.release(&hover);
        let step_n = 6.0;
        let cmd = Wrench {
            thrust_n: hover.thrust_n + step_n,
            torque_nm: Vector3::zeros(),
        };
        let dt = 0.004;
        let target = hover.thrust_n + step_n * (1.0 - (-1.0f64).exp());
        let (mut t, mut before) = (0.0, hover.thrust_n);
        let t63 = loop {
            let now = v.step(&cmd, &Vector3::zeros(), dt).applied.thrust_n;
            t += dt;
            if now >= target {
                break t - dt * (now - target) / (now - before);
            }
            before = now;
            assert!(t < 1.0, "never reached 63 %");
        };
        // Linear interpolation inside one 4 ms step of an exponential: good to a quarter step.
        assert!((t63 - 0.05).abs() < dt / 4.0, "63 % after {t63} s");
    }

    #[test]
    fn px4_sih_angular_drag_slows_a_spin_with_the_time_constant_izz_over_kdw() {
        let a = Airframe::px4_sih();
        let spin = RigidBodyState {
            w_radps: Vector3::new(0.0, 0.0, 1.0),
            ..RigidBodyState::at_rest(Vector3::new(0.0, 0.0, -100.0))
        };
        let mut v = VehiclePhysics::new(a.clone(), spin, true);
        v.release(&hover_command(&a));
        let seconds = 1.2;
        for _ in 0..(seconds / 0.004f64).round() as usize {
            v.step(&hover_command(&a), &Vector3::zeros(), 0.004);
        }
        // I_zz w' = -KDW w: w = exp(-KDW t / I_zz), 1/e after I_zz / KDW = 1.2 s.
        let w = v.state().w_radps.z;
        assert!(
            (w - (-1.0f64).exp()).abs() < 1e-3,
            "yaw rate {w} after {seconds} s"
        );
    }
}
