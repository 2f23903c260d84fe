//! Position and velocity control for the autopilot's own modes (hold, takeoff, land), after PX4's
//! `PositionControl` and `ControlMath` (`mc_pos_control`).
//!
//! Cascade: position error → velocity setpoint (P, limited) → acceleration setpoint (PI on the
//! velocity error) → thrust vector via the hover thrust → attitude setpoint with the held yaw.
//! [`PositionControl`] keeps the integrator; [`thrust_to_attitude`] and [`limit_tilt`] are the
//! stateless math. Frames: NED, body-to-NED quaternions.

use nalgebra::{Matrix3, Rotation3, UnitQuaternion, Vector3};

use crate::model::RigidBodyState;

/// Gains and limits, with PX4's default values where PX4 has the same parameter.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PositionGains {
    /// MPC_XY_P, MPC_Z_P: 1/s.
    pub pos_p: Vector3<f64>,
    /// MPC_XY_VEL_P_ACC, MPC_Z_VEL_P_ACC: 1/s.
    pub vel_p: Vector3<f64>,
    /// MPC_XY_VEL_I_ACC, MPC_Z_VEL_I_ACC: 1/s².
    pub vel_i: Vector3<f64>,
    /// MPC_XY_VEL_MAX, m/s.
    pub vel_max_xy_mps: f64,
    /// MPC_Z_VEL_MAX_UP / DN, m/s.
    pub vel_max_up_mps: f64,
    pub vel_max_down_mps: f64,
    /// MPC_TILTMAX_AIR, rad.
    pub tilt_max_rad: f64,
    /// MPC_THR_MIN (normalised).
    pub thrust_min: f64,
}

impl Default for PositionGains {
    fn default() -> Self {
        Self {
            pos_p: Vector3::new(0.95, 0.95, 1.0),
            vel_p: Vector3::new(1.8, 1.8, 4.0),
            vel_i: Vector3::new(0.4, 0.4, 2.0),
            vel_max_xy_mps: 5.0,
            vel_max_up_mps: 3.0,
            vel_max_down_mps: 1.5,
            tilt_max_rad: 35f64.to_radians(),
            thrust_min: 0.12,
        }
    }
}

/// What the position controller is asked to do.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum PositionTarget {
    /// Hold this NED position.
    Hold { p_ned_m: Vector3<f64> },
    /// Hold this horizontal position and descend at `descent_mps` (positive down; negative
    /// climbs, as the takeoff does).
    Descend {
        xy_ned_m: [f64; 2],
        descent_mps: f64,
    },
}

/// Limits PX4's `MulticopterPositionControl` sets per step (`setVelocityLimits`,
/// `setThrustLimits`, `setTiltLimit`); the takeoff ramp changes them.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Limits {
    /// Upward speed limit, m/s; negative during the start of the takeoff ramp, which then
    /// demands a descent of at least that speed (PX4's `constrain` with min > max).
    pub vel_max_up_mps: f64,
    /// Minimum normalised thrust (0 before the vehicle is flying).
    pub thrust_min: f64,
    /// Tilt limit, rad (MPC_TILTMAX_LND until flying).
    pub tilt_max_rad: f64,
}

impl Limits {
    /// The limits of a flying vehicle: the gains' own.
    pub fn flying(gains: &PositionGains) -> Self {
        Self {
            vel_max_up_mps: gains.vel_max_up_mps,
            thrust_min: gains.thrust_min,
            tilt_max_rad: gains.tilt_max_rad,
        }
    }
}

/// Attitude and collective thrust for the inner loops.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AttitudeThrust {
    pub q_sp: UnitQuaternion<f64>,
    /// Normalised collective thrust, 0..1 of the vehicle's maximum.
    pub thrust: f64,
}

/// The stateful part: the velocity integrator.
#[derive(Debug, Clone, Default)]
pub struct PositionControl {
    pub gains: PositionGains,
    vel_int: Vector3<f64>,
}

impl PositionControl {
    pub fn new(gains: PositionGains) -> Self {
        Self {
            gains,
            vel_int: Vector3::zeros(),
        }
    }

    pub fn reset(&mut self) {
        self.vel_int = Vector3::zeros();
    }

    /// One control step from the (estimated) position and velocity.
    pub fn update(
        &mut self,
        target: &PositionTarget,
        state: &RigidBodyState,
        yaw_sp_rad: f64,
        hover_thrust: f64,
        gravity_mps2: f64,
        dt_s: f64,
    ) -> AttitudeThrust {
        let limits = Limits::flying(&self.gains);
        self.update_limited(
            target,
            state,
            yaw_sp_rad,
            hover_thrust,
            gravity_mps2,
            dt_s,
            &limits,
        )
    }

    /// [`PositionControl::update`] under the step's `limits`.
    #[allow(clippy::too_many_arguments)]
    pub fn update_limited(
        &mut self,
        target: &PositionTarget,
        state: &RigidBodyState,
        yaw_sp_rad: f64,
        hover_thrust: f64,
        gravity_mps2: f64,
        dt_s: f64,
        limits: &Limits,
    ) -> AttitudeThrust {
        let mut g = self.gains;
        g.thrust_min = limits.thrust_min;
        g.tilt_max_rad = limits.tilt_max_rad;
        let (p_ned_m, v_ned_mps) = (&state.p_m, &state.v_mps);
        let mut vel_sp = match *target {
            PositionTarget::Hold { p_ned_m: sp } => (sp - p_ned_m).component_mul(&g.pos_p),
            PositionTarget::Descend {
                xy_ned_m,
                descent_mps,
            } => {
                let e = Vector3::new(xy_ned_m[0] - p_ned_m.x, xy_ned_m[1] - p_ned_m.y, 0.0);
                let mut v = e.component_mul(&g.pos_p);
                v.z = descent_mps;
                v
            }
        };
        let xy = vel_sp.xy().norm();
        if xy > g.vel_max_xy_mps {
            let s = g.vel_max_xy_mps / xy;
            vel_sp.x *= s;
            vel_sp.y *= s;
        }
        if let PositionTarget::Hold { .. } = target {
            vel_sp.z = vel_sp.z.min(g.vel_max_down_mps);
        }
        // PX4's math::constrain(v, -up, down): the lower bound wins when up < 0 (the start of
        // the takeoff ramp demands a descent).
        vel_sp.z = vel_sp.z.max(-limits.vel_max_up_mps);

        let vel_err = vel_sp - v_ned_mps;
        let acc_sp = vel_err.component_mul(&g.vel_p) + self.vel_int;
        let out = thrust_to_attitude(&acc_sp, yaw_sp_rad, hover_thrust, gravity_mps2, &g);

        // Anti-windup: stop integrating vertically when the thrust is at a limit, horizontally
        // when the tilt is.
        let thrust_saturated = out.thrust >= 1.0 || out.thrust <= g.thrust_min;
        let mut d_int = vel_err.component_mul(&g.vel_i) * dt_s;
        if thrust_saturated {
            d_int.z = 0.0;
        }
        self.vel_int += d_int;
        self.vel_int.x = self.vel_int.x.clamp(-3.0, 3.0);
        self.vel_int.y = self.vel_int.y.clamp(-3.0, 3.0);
        self.vel_int.z = self.vel_int.z.clamp(-gravity_mps2, gravity_mps2);
        out
    }
}

/// Thrust and attitude that produce the NED acceleration `acc_sp` (gravity included by this
/// function), given the normalised thrust that hovers.
pub fn thrust_to_attitude(
    acc_sp: &Vector3<f64>,
    yaw_sp_rad: f64,
    hover_thrust: f64,
    gravity_mps2: f64,
    gains: &PositionGains,
) -> AttitudeThrust {
    // Direction of the body z axis (down through the vehicle): opposite to the thrust.
    let body_z = limit_tilt(
        &Vector3::new(-acc_sp.x, -acc_sp.y, gravity_mps2).normalize(),
        gains.tilt_max_rad,
    );
    // Collective thrust that gives the vertical acceleration along that tilted axis.
    let vertical = acc_sp.z * (hover_thrust / gravity_mps2) - hover_thrust;
    let collective = (vertical / body_z.z).min(-gains.thrust_min).max(-1.0);
    AttitudeThrust {
        q_sp: body_z_to_attitude(&body_z, yaw_sp_rad),
        thrust: -collective,
    }
}

/// Tilts `body_z` (unit) back toward NED down if it is more than `max_rad` away from it.
pub fn limit_tilt(body_z: &Vector3<f64>, max_rad: f64) -> Vector3<f64> {
    let down = Vector3::z();
    let cos_tilt = body_z.dot(&down).clamp(-1.0, 1.0);
    if cos_tilt.acos() <= max_rad {
        return *body_z;
    }
    let rejection = body_z - down * cos_tilt;
    if rejection.norm() < 1e-12 {
        return down;
    }
    down * max_rad.cos() + rejection.normalize() * max_rad.sin()
}

/// Attitude whose body z axis is `body_z` and whose nose points as close to `yaw_rad` as it can
/// (PX4's `bodyzToAttitude`).
pub fn body_z_to_attitude(body_z: &Vector3<f64>, yaw_rad: f64) -> UnitQuaternion<f64> {
    let body_z = if body_z.norm_squared() < 1e-12 {
        Vector3::z()
    } else {
        body_z.normalize()
    };
    let y_c = Vector3::new(-yaw_rad.sin(), yaw_rad.cos(), 0.0);
    let mut body_x = y_c.cross(&body_z);
    if body_z.z < 0.0 {
        body_x = -body_x;
    }
    if body_z.z.abs() < 1e-6 {
        body_x = Vector3::z();
    }
    let body_x = body_x.normalize();
    let body_y = body_z.cross(&body_x);
    let m = Matrix3::from_columns(&[body_x, body_y, body_z]);
    UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(m))
}

#[cfg(test)]
mod tests {
    use super::*;

    const G: f64 = 9.81;

    #[test]
    fn at_the_target_at_rest_it_commands_level_hover() {
        let mut pc = PositionControl::new(PositionGains::default());
        let p = Vector3::new(1.0, 2.0, -5.0);
        let out = pc.update(
            &PositionTarget::Hold { p_ned_m: p },
            &RigidBodyState::at_rest(p),
            0.3,
            0.46,
            G,
            0.004,
        );
        assert!((out.thrust - 0.46).abs() < 1e-12);
        let (roll, pitch, yaw) = out.q_sp.euler_angles();
        assert!(roll.abs() < 1e-12 && pitch.abs() < 1e-12);
        assert!((yaw - 0.3).abs() < 1e-12);
    }

    #[test]
    fn below_the_target_it_pushes_up_and_north_of_it_it_tilts_south() {
        let mut pc = PositionControl::new(PositionGains::default());
        let target = PositionTarget::Hold {
            p_ned_m: Vector3::new(0.0, 0.0, -5.0),
        };
        let at = |p: Vector3<f64>| RigidBodyState::at_rest(p);
        let low = pc.update(&target, &at(Vector3::new(0.0, 0.0, -4.0)), 0.0, 0.5, G, 0.0);
        assert!(low.thrust > 0.5);
        let north = pc.update(&target, &at(Vector3::new(3.0, 0.0, -5.0)), 0.0, 0.5, G, 0.0);
        let thrust_dir = north.q_sp * Vector3::new(0.0, 0.0, -1.0);
        assert!(thrust_dir.x < -0.1, "thrust toward south: {thrust_dir}");
    }

    #[test]
    fn the_start_of_the_takeoff_ramp_demands_a_descent_which_is_zero_thrust() {
        // PX4's ramp starts at an upward limit of -g / MPC_Z_VEL_P_ACC with a zero thrust floor:
        // a target above is ignored and nothing pushes the vehicle into the ground.
        let mut pc = PositionControl::new(PositionGains::default());
        let ramp_start = Limits {
            vel_max_up_mps: -crate::takeoff::PX4_ONE_G / 4.0,
            thrust_min: 0.0,
            tilt_max_rad: 12f64.to_radians(),
        };
        let target = PositionTarget::Hold {
            p_ned_m: Vector3::new(0.0, 0.0, -2.5),
        };
        let ground = RigidBodyState::at_rest(Vector3::zeros());
        let out = pc.update_limited(&target, &ground, 0.0, 0.5, G, 0.004, &ramp_start);
        assert!(out.thrust.abs() < 1e-3, "{}", out.thrust);
        // Half-way (limit 0): hover thrust; once the limit is positive, more.
        let half = Limits {
            vel_max_up_mps: 0.0,
            ..ramp_start
        };
        pc.reset();
        let out = pc.update_limited(&target, &ground, 0.0, 0.5, G, 0.0, &half);
        assert!((out.thrust - 0.5).abs() < 1e-9);
        // A flying vehicle keeps the gains' limits: update() is update_limited(flying).
        let mut a = PositionControl::new(PositionGains::default());
        let mut b = a.clone();
        let g = a.gains;
        assert_eq!(
            a.update(&target, &ground, 0.0, 0.5, G, 0.004),
            b.update_limited(&target, &ground, 0.0, 0.5, G, 0.004, &Limits::flying(&g))
        );
    }

    #[test]
    fn tilt_is_limited() {
        let g = PositionGains::default();
        let out = thrust_to_attitude(&Vector3::new(100.0, 0.0, 0.0), 0.0, 0.5, G, &g);
        let tilt = (out.q_sp * Vector3::z()).dot(&Vector3::z()).acos();
        assert!((tilt - g.tilt_max_rad).abs() < 1e-9, "tilt {tilt}");
    }

    #[test]
    fn descending_at_the_commanded_speed_needs_hover_thrust() {
        let mut pc = PositionControl::new(PositionGains::default());
        let out = pc.update(
            &PositionTarget::Descend {
                xy_ned_m: [0.0, 0.0],
                descent_mps: 0.7,
            },
            &RigidBodyState {
                v_mps: Vector3::new(0.0, 0.0, 0.7),
                ..RigidBodyState::at_rest(Vector3::new(0.0, 0.0, -3.0))
            },
            0.0,
            0.5,
            G,
            0.004,
        );
        assert!((out.thrust - 0.5).abs() < 1e-12);
    }

    #[test]
    fn body_z_to_attitude_round_trips() {
        let q = UnitQuaternion::from_euler_angles(0.2, -0.1, 0.7);
        let z = q * Vector3::z();
        let back = body_z_to_attitude(&z, 0.7);
        assert!((back * Vector3::z() - z).norm() < 1e-9);
        let heading = back * Vector3::x();
        let yaw = heading.y.atan2(heading.x);
        assert!((yaw - 0.7).abs() < 0.05, "yaw {yaw}");
    }
}
