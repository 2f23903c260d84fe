//! Rigid-body multirotor of the paper's eqs. (1)-(2), integrated with a fixed-step RK4.
//!
//! Frames follow docs/design.md §4: the inertial frame is NED (gravity `+g e3`), the body frame is FRD,
//! thrust acts along `-e3` of the body. The attitude is the body-to-NED unit quaternion (Hamilton,
//! the one MAVLink's ATTITUDE_QUATERNION carries), so a body vector `b` is `q * b` in NED and the
//! paper's inertial-to-body matrix is `R_paper(q) = R(q)ᵀ`.
//!
//! The model is pure: no I/O, no clock. Limits (thrust, torque) are applied to the commanded input
//! here so that every user of the model sees the same saturation; motor lag, drag, wind and ground
//! contact belong to the simulator around it.

use nalgebra::{Matrix3, Quaternion, UnitQuaternion, Vector3};

/// Standard gravity used by the paper (Table I: `g = 9.8`), in m/s².
pub const G_PAPER_MPS2: f64 = 9.8;

/// Physical parameters of one vehicle.
#[derive(Debug, Clone, PartialEq)]
pub struct VehicleParams {
    pub mass_kg: f64,
    /// Inertia about the body FRD axes, kg·m².
    pub inertia_kgm2: Matrix3<f64>,
    /// Largest total thrust the rotors produce, N. `f64::INFINITY` for the unlimited paper model.
    pub thrust_max_n: f64,
    /// Largest torque magnitude per body axis, N·m. `f64::INFINITY` for no limit.
    pub torque_max_nm: Vector3<f64>,
    pub gravity_mps2: f64,
}

impl VehicleParams {
    /// The paper's Section VII vehicle: `m = 3 kg`, `I_f = diag(0.13, 0.13, 0.04)`, no limits.
    pub fn paper() -> Self {
        Self {
            mass_kg: 3.0,
            inertia_kgm2: Matrix3::from_diagonal(&Vector3::new(0.13, 0.13, 0.04)),
            thrust_max_n: f64::INFINITY,
            torque_max_nm: Vector3::repeat(f64::INFINITY),
            gravity_mps2: G_PAPER_MPS2,
        }
    }

    /// Thrust that balances gravity, N.
    pub fn hover_thrust_n(&self) -> f64 {
        self.mass_kg * self.gravity_mps2
    }
}

/// Thrust magnitude and body torque applied over a step.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Wrench {
    pub thrust_n: f64,
    /// Body FRD torque, N·m.
    pub torque_nm: Vector3<f64>,
}

impl Wrench {
    /// The input clamped to what the vehicle can produce: thrust in `[0, thrust_max]`,
    /// each torque axis in `[-torque_max, torque_max]`.
    pub fn saturated(&self, params: &VehicleParams) -> Wrench {
        let thrust_n = self.thrust_n.clamp(0.0, params.thrust_max_n);
        let torque_nm = self
            .torque_nm
            .zip_map(&params.torque_max_nm, |t, lim| t.clamp(-lim, lim));
        Wrench {
            thrust_n,
            torque_nm,
        }
    }
}

/// Kinematic state of one rigid body. During an RK4 stage `q` is not exactly unit; it is
/// renormalised after every full step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RigidBodyState {
    /// Position in NED, m.
    pub p_m: Vector3<f64>,
    /// Velocity in NED, m/s.
    pub v_mps: Vector3<f64>,
    /// Body-to-NED attitude (Hamilton, `w` scalar).
    pub q: Quaternion<f64>,
    /// Body FRD angular rate, rad/s.
    pub w_radps: Vector3<f64>,
}

impl RigidBodyState {
    /// At rest, level, at `p_m`.
    pub fn at_rest(p_m: Vector3<f64>) -> Self {
        Self {
            p_m,
            v_mps: Vector3::zeros(),
            q: Quaternion::identity(),
            w_radps: Vector3::zeros(),
        }
    }

    /// The attitude as a unit quaternion (normalising away the RK4 drift of a stage).
    pub fn attitude(&self) -> UnitQuaternion<f64> {
        UnitQuaternion::from_quaternion(self.q)
    }

    /// `self + h * d`, component-wise: the building block of the integrator.
    pub fn add_scaled(&self, d: &RigidBodyState, h: f64) -> RigidBodyState {
        RigidBodyState {
            p_m: self.p_m + d.p_m * h,
            v_mps: self.v_mps + d.v_mps * h,
            q: self.q + d.q * h,
            w_radps: self.w_radps + d.w_radps * h,
        }
    }

    /// Puts the quaternion back on the unit sphere. Its sign is kept (no flip to `w ≥ 0`) so that
    /// the attitude evolves continuously.
    pub fn normalized(mut self) -> RigidBodyState {
        let n = self.q.norm();
        if n > 0.0 && n.is_finite() {
            self.q /= n;
        }
        self
    }

    /// True if every component is finite.
    pub fn is_finite(&self) -> bool {
        self.p_m.iter().all(|x| x.is_finite())
            && self.v_mps.iter().all(|x| x.is_finite())
            && self.q.coords.iter().all(|x| x.is_finite())
            && self.w_radps.iter().all(|x| x.is_finite())
    }
}

/// Time derivative of the state under a wrench (already saturated by the caller if it must be)
/// and an extra inertial force (drag, wind, ground reaction), N.
///
/// Eq. (1): `ṗ = v`, `v̇ = g e3 − (T/m) R(q)ᵀ e3` (+ `f_ext/m`).
/// Eq. (2) (as read in docs/paper-notes.md §3, erratum 1): `q̇ = ½ q ⊙ (ω, 0)`, `I ω̇ = τ − ω × I ω`.
pub fn derivative(
    s: &RigidBodyState,
    input: &Wrench,
    f_ext_n: &Vector3<f64>,
    params: &VehicleParams,
) -> RigidBodyState {
    let thrust_dir_ned = -body_z_in_ned(&s.q);
    let v_dot = Vector3::new(0.0, 0.0, params.gravity_mps2)
        + thrust_dir_ned * (input.thrust_n / params.mass_kg)
        + f_ext_n / params.mass_kg;
    let w = s.w_radps;
    let q_dot = s.q * Quaternion::new(0.0, w.x, w.y, w.z) * 0.5;
    let inertia = &params.inertia_kgm2;
    let iw = inertia * w;
    let rhs = input.torque_nm - w.cross(&iw);
    let is_diagonal = (0..3).all(|r| (0..3).all(|c| r == c || inertia[(r, c)] == 0.0));
    // Multirotors are almost always modelled with a diagonal inertia: skip the 3x3 inverse then.
    let w_dot = if is_diagonal {
        rhs.component_div(&inertia.diagonal())
    } else {
        inertia.try_inverse().unwrap_or_else(Matrix3::zeros) * rhs
    };
    RigidBodyState {
        p_m: s.v_mps,
        v_mps: v_dot,
        q: q_dot,
        w_radps: w_dot,
    }
}

/// The body z axis in NED for a possibly non-unit quaternion (as its normalised rotation), so
/// that RK4 stages see a proper rotation: `q e3 q* / |q|²`, without a square root.
#[inline]
fn body_z_in_ned(q: &Quaternion<f64>) -> Vector3<f64> {
    let (w, x, y, z) = (q.w, q.i, q.j, q.k);
    Vector3::new(
        2.0 * (x * z + w * y),
        2.0 * (y * z - w * x),
        w * w - x * x - y * y + z * z,
    ) / q.norm_squared()
}

/// One classical fourth-order Runge-Kutta step of `ds/dt = f(s)` over `dt_s`, the quaternion
/// renormalised at the end.
pub fn rk4_step<F>(s: &RigidBodyState, dt_s: f64, mut f: F) -> RigidBodyState
where
    F: FnMut(&RigidBodyState) -> RigidBodyState,
{
    let k1 = f(s);
    let k2 = f(&s.add_scaled(&k1, 0.5 * dt_s));
    let k3 = f(&s.add_scaled(&k2, 0.5 * dt_s));
    let k4 = f(&s.add_scaled(&k3, dt_s));
    let sum = k1
        .add_scaled(&k2, 2.0)
        .add_scaled(&k3, 2.0)
        .add_scaled(&k4, 1.0);
    s.add_scaled(&sum, dt_s / 6.0).normalized()
}

/// A vehicle model: parameters plus state, stepped with a held, saturated wrench.
#[derive(Debug, Clone)]
pub struct RigidBody {
    pub params: VehicleParams,
    pub state: RigidBodyState,
}

impl RigidBody {
    pub fn new(params: VehicleParams, state: RigidBodyState) -> Self {
        Self { params, state }
    }

    /// Advances by `dt_s` with `input` (saturated to the vehicle's limits) and an external force
    /// held over the step. Returns the wrench actually applied.
    pub fn step(&mut self, input: &Wrench, f_ext_n: &Vector3<f64>, dt_s: f64) -> Wrench {
        self.step_with_torque(input, f_ext_n, &Vector3::zeros(), dt_s)
    }

    /// [`RigidBody::step`] plus an external body torque (aerodynamic damping), N·m, held over the
    /// step and added after the rotors' limits (it is not produced by the rotors).
    pub fn step_with_torque(
        &mut self,
        input: &Wrench,
        f_ext_n: &Vector3<f64>,
        tau_ext_nm: &Vector3<f64>,
        dt_s: f64,
    ) -> Wrench {
        let applied = input.saturated(&self.params);
        let total = Wrench {
            thrust_n: applied.thrust_n,
            torque_nm: applied.torque_nm + tau_ext_nm,
        };
        let params = &self.params;
        self.state = rk4_step(&self.state, dt_s, |s| {
            derivative(s, &total, f_ext_n, params)
        });
        applied
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector3;

    fn hover_input(p: &VehicleParams) -> Wrench {
        Wrench {
            thrust_n: p.hover_thrust_n(),
            torque_nm: Vector3::zeros(),
        }
    }

    #[test]
    fn hover_at_mg_is_an_equilibrium() {
        let params = VehicleParams::paper();
        let start = RigidBodyState::at_rest(Vector3::new(1.0, -2.0, -10.0));
        let mut body = RigidBody::new(params.clone(), start);
        for _ in 0..10_000 {
            body.step(&hover_input(&params), &Vector3::zeros(), 0.001);
        }
        assert!((body.state.p_m - start.p_m).norm() < 1e-9);
        assert!(body.state.v_mps.norm() < 1e-9);
        assert!(body.state.w_radps.norm() < 1e-12);
    }

    #[test]
    fn free_fall_matches_half_g_t_squared() {
        let params = VehicleParams::paper();
        let mut body = RigidBody::new(params.clone(), RigidBodyState::at_rest(Vector3::zeros()));
        for _ in 0..1000 {
            body.step(&Wrench::default(), &Vector3::zeros(), 0.001);
        }
        let expected_z = 0.5 * params.gravity_mps2 * 1.0_f64.powi(2);
        assert!((body.state.p_m.z - expected_z).abs() < 1e-9);
        assert!((body.state.v_mps.z - params.gravity_mps2).abs() < 1e-9);
        assert!(body.state.p_m.xy().norm() < 1e-12);
    }

    #[test]
    fn pitched_forward_in_frd_accelerates_north() {
        let params = VehicleParams::paper();
        // Nose down in FRD is a negative pitch about body y.
        let q = UnitQuaternion::from_euler_angles(0.0, -0.2, 0.0);
        let s = RigidBodyState {
            q: *q.quaternion(),
            ..RigidBodyState::at_rest(Vector3::zeros())
        };
        let d = derivative(&s, &hover_input(&params), &Vector3::zeros(), &params);
        assert!(d.v_mps.x > 1.0, "north acceleration {}", d.v_mps.x);
        assert!(d.v_mps.y.abs() < 1e-12);
    }

    #[test]
    fn quaternion_stays_unit_and_spin_is_free_rotation() {
        let params = VehicleParams::paper();
        let mut s = RigidBodyState::at_rest(Vector3::zeros());
        s.w_radps = Vector3::new(0.0, 0.0, 1.0);
        let mut body = RigidBody::new(params.clone(), s);
        for _ in 0..1000 {
            body.step(&hover_input(&params), &Vector3::zeros(), 0.001);
        }
        assert!((body.state.q.norm() - 1.0).abs() < 1e-12);
        let yaw = body.state.attitude().euler_angles().2;
        assert!((yaw - 1.0).abs() < 1e-9, "yaw {yaw}");
    }

    #[test]
    fn body_z_axis_matches_the_rotation_even_for_a_scaled_quaternion() {
        let uq = UnitQuaternion::from_euler_angles(0.4, -0.9, 2.0);
        let scaled = uq.quaternion() * 1.3;
        let expect = uq * Vector3::z();
        assert!((body_z_in_ned(&scaled) - expect).norm() < 1e-14);
    }

    #[test]
    fn limits_saturate_the_input() {
        let params = VehicleParams {
            thrust_max_n: 20.0,
            torque_max_nm: Vector3::repeat(0.5),
            ..VehicleParams::paper()
        };
        let w = Wrench {
            thrust_n: 50.0,
            torque_nm: Vector3::new(2.0, -2.0, 0.1),
        }
        .saturated(&params);
        assert_eq!(w.thrust_n, 20.0);
        assert_eq!(w.torque_nm, Vector3::new(0.5, -0.5, 0.1));
        let neg = Wrench {
            thrust_n: -1.0,
            ..Wrench::default()
        }
        .saturated(&params);
        assert_eq!(neg.thrust_n, 0.0);
    }

    #[test]
    fn body_rate_integrates_into_attitude_with_gyroscopic_coupling() {
        // Torque-free spin about a principal axis keeps ω constant; about a tilted axis of an
        // asymmetric body, I ω stays constant in NED (angular momentum is conserved).
        let params = VehicleParams {
            inertia_kgm2: Matrix3::from_diagonal(&Vector3::new(0.1, 0.2, 0.3)),
            ..VehicleParams::paper()
        };
        let mut s = RigidBodyState::at_rest(Vector3::zeros());
        s.w_radps = Vector3::new(0.3, 1.0, 0.2);
        let h0 = s.attitude() * (params.inertia_kgm2 * s.w_radps);
        let mut body = RigidBody::new(params.clone(), s);
        for _ in 0..2000 {
            body.step(&hover_input(&params), &Vector3::zeros(), 0.001);
        }
        let h1 = body.state.attitude() * (params.inertia_kgm2 * body.state.w_radps);
        assert!(
            (h1 - h0).norm() < 1e-9,
            "momentum drift {}",
            (h1 - h0).norm()
        );
    }
}
