//! Closed-loop physics through the public API: the rate loop against the airframe (and, for the
//! PX4 SIH airframe, against PX4's own chain in PX4's units), hover, free fall and the ground, at
//! the simulator's default 250 Hz step.

use std::f64::consts::FRAC_1_SQRT_2;

use nalgebra::Vector3;
use vehicle_sim::model::{RigidBodyState, Wrench};
use vehicle_sim::px4_sih::{self, PX4_V1_15_RATE_GAINS, SIHSIM_QUADX};
use vehicle_sim::rate_control::{torque_from_accel, RateControl, RateGains};
use vehicle_sim::vehicle::{Airframe, VehiclePhysics};

const DT: f64 = 0.004;

/// Flies a body-rate setpoint step from rest and returns the rate of `axis` at every step.
fn rate_step(airframe: &Airframe, axis: usize, step_radps: f64, seconds: f64) -> Vec<f64> {
    rate_step_with(airframe, RateGains::default(), axis, step_radps, seconds)
}

fn rate_step_with(
    airframe: &Airframe,
    gains: RateGains,
    axis: usize,
    step_radps: f64,
    seconds: f64,
) -> Vec<f64> {
    let hover = Wrench {
        thrust_n: airframe.params.hover_thrust_n(),
        torque_nm: Vector3::zeros(),
    };
    let mut v = VehiclePhysics::new(
        airframe.clone(),
        RigidBodyState::at_rest(Vector3::new(0.0, 0.0, -100.0)),
        true,
    );
    v.release(&hover);
    let mut rc = RateControl::new(gains);
    let mut sp = Vector3::zeros();
    sp[axis] = step_radps;
    let mut out = Vec::new();
    for _ in 0..(seconds / DT).round() as usize {
        let s = *v.state();
        let accel = rc.update(&s.w_radps, &sp, v.angular_accel(), DT, false);
        let cmd = Wrench {
            thrust_n: hover.thrust_n,
            torque_nm: torque_from_accel(&airframe.params.inertia_kgm2, &s.w_radps, &accel),
        };
        let info = v.step(&cmd, &Vector3::zeros(), DT);
        rc.set_saturation(info.torque_saturated_pos, info.torque_saturated_neg);
        out.push(v.state().w_radps[axis]);
    }
    out
}

#[test]
fn a_rate_step_is_tracked_within_the_loop_time_constant() {
    for airframe in [Airframe::paper(), Airframe::quad()] {
        let tau = RateGains::default().time_constant_s(airframe.motor_tau_s);
        for axis in [0, 1] {
            let w = rate_step(&airframe, axis, 1.0, 10.0 * tau);
            let at_tau = w[(tau / DT).round() as usize - 1];
            assert!(
                at_tau >= 0.63,
                "axis {axis}: {at_tau:.3} rad/s after tau = {tau:.3} s"
            );
            let settled = w[(5.0 * tau / DT).round() as usize - 1];
            assert!(
                (settled - 1.0).abs() < 0.05,
                "axis {axis}: {settled:.3} rad/s after 5 tau"
            );
            let peak = w.iter().cloned().fold(f64::MIN, f64::max);
            assert!(peak < 1.2, "axis {axis}: overshoot to {peak:.3}");
        }
    }
}

/// PX4's chain for a roll-rate step, in PX4's own units and with SIH's own integration: PX4's
/// RateControl (normalised torque, integrator attenuated above 400 deg/s of error as PX4 does) ->
/// control allocation (rotors at (±1, ±1): roll moves the motors by ∓√2/2) -> SIH's per-motor lag
/// `u += dt/T_TAU (u_sp - u)` and mixer -> SIH's forward-Euler body with angular damping KDW.
fn px4_sih_reference_roll_step(step_radps: f64, seconds: f64) -> Vec<f64> {
    let q = SIHSIM_QUADX;
    let g = PX4_V1_15_RATE_GAINS;
    let hover_u = q.mass_kg * 9.81 / q.thrust_max_n();
    let roll_mix = [-FRAC_1_SQRT_2, FRAC_1_SQRT_2, FRAC_1_SQRT_2, -FRAC_1_SQRT_2];
    let mut u = [hover_u; 4];
    let (mut w, mut w_prev, mut integral) = (0.0f64, 0.0f64, 0.0f64);
    let mut out = Vec::new();
    for _ in 0..(seconds / DT).round() as usize {
        let error = step_radps - w;
        let accel = (w - w_prev) / DT;
        let torque_sp = g.p[0] * error + integral - g.d[0] * accel + g.ff[0] * step_radps;
        let i_factor = (1.0 - (error / 400f64.to_radians()).powi(2)).max(0.0);
        integral = (integral + i_factor * g.i[0] * error * DT)
            .clamp(-g.integrator_limit[0], g.integrator_limit[0]);
        for (ui, mix) in u.iter_mut().zip(roll_mix) {
            let u_sp = (hover_u + mix * torque_sp).clamp(0.0, 1.0);
            *ui += DT / q.motor_tau_s * (u_sp - *ui);
        }
        let roll_torque = q.arm_roll_m * q.rotor_thrust_max_n * (-u[0] + u[1] + u[2] - u[3]);
        let w_dot = (roll_torque - q.angular_drag_nm_per_radps * w) / q.inertia_kgm2[0];
        w_prev = w;
        w += w_dot * DT;
        out.push(w);
    }
    out
}

#[test]
fn the_px4_sih_rate_loop_answers_a_step_like_px4_on_sih() {
    let step = 1.0;
    let seconds = 1.5;
    let ours = rate_step_with(
        &Airframe::px4_sih(),
        px4_sih::rate_gains(),
        0,
        step,
        seconds,
    );
    let px4 = px4_sih_reference_roll_step(step, seconds);
    // Both integrate the same dynamics, RK4 and an exact motor lag here, forward Euler in SIH:
    // at 4 ms against a 50 ms motor lag that differs by a few percent of the step at most.
    let worst = ours
        .iter()
        .zip(&px4)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0, f64::max);
    assert!(worst < 0.05 * step, "largest difference {worst:.4} rad/s");
    let rise = |w: &[f64]| {
        w.iter()
            .position(|x| *x >= 0.63 * step)
            .map(|k| (k + 1) as f64 * DT)
    };
    let (r_ours, r_px4) = (rise(&ours).unwrap(), rise(&px4).unwrap());
    assert!(
        (r_ours - r_px4).abs() <= 2.0 * DT,
        "63 % rise {r_ours} s vs PX4's {r_px4} s"
    );
    let peak = |w: &[f64]| w.iter().cloned().fold(f64::MIN, f64::max);
    eprintln!(
        "px4-sih roll-rate step: largest difference {worst:.4} rad/s, 63 % rise {r_ours:.3} s \
         (PX4 {r_px4:.3} s), peak {:.4} rad/s (PX4 {:.4})",
        peak(&ours),
        peak(&px4)
    );
    assert!(
        (peak(&ours) - peak(&px4)).abs() < 0.05 * step,
        "overshoot differs"
    );
}

#[test]
fn a_yaw_rate_step_is_tracked_too() {
    let airframe = Airframe::paper();
    let gains = RateGains::default();
    let tau = 1.0 / gains.p.z + airframe.motor_tau_s;
    let w = rate_step(&airframe, 2, 0.5, 10.0 * tau);
    assert!(w[(tau / DT).round() as usize - 1] >= 0.63 * 0.5);
    assert!((w[w.len() - 1] - 0.5).abs() < 0.025);
}

#[test]
fn hover_at_mg_holds_position() {
    let airframe = Airframe::paper();
    let p0 = Vector3::new(9.0, -4.0, 1.0);
    let hover = Wrench {
        thrust_n: airframe.params.hover_thrust_n(),
        torque_nm: Vector3::zeros(),
    };
    let mut v = VehiclePhysics::new(airframe, RigidBodyState::at_rest(p0), true);
    v.release(&hover);
    for _ in 0..(20.0 / DT) as usize {
        v.step(&hover, &Vector3::zeros(), DT);
    }
    assert!((v.state().p_m - p0).norm() < 1e-9);
    assert!(v.state().w_radps.norm() < 1e-12);
}

#[test]
fn free_fall_follows_gravity_until_the_ground_stops_it_and_it_lands() {
    let airframe = Airframe {
        drag_n_per_mps: 0.0,
        ..Airframe::quad()
    };
    let g = airframe.params.gravity_mps2;
    let h = 20.0;
    let mut v = VehiclePhysics::new(
        airframe,
        RigidBodyState::at_rest(Vector3::new(0.0, 0.0, -h)),
        false,
    );
    let t_impact = (2.0 * h / g).sqrt();
    let mut t = 0.0;
    while t + DT < t_impact - 0.1 {
        v.step(&Wrench::default(), &Vector3::zeros(), DT);
        t += DT;
        let expected = -h + 0.5 * g * t * t;
        assert!(
            (v.state().p_m.z - expected).abs() < 1e-9,
            "z {} vs {expected} at {t}",
            v.state().p_m.z
        );
        assert!(!v.in_contact());
    }
    for _ in 0..(1.0 / DT) as usize {
        v.step(&Wrench::default(), &Vector3::zeros(), DT);
        assert!(v.state().p_m.z <= 0.0, "below ground: {}", v.state().p_m.z);
    }
    assert_eq!(v.state().v_mps, Vector3::zeros());
    assert!(v.landed());
}
