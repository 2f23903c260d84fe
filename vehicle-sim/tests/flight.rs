//! Closed-loop physics through the public API: the rate loop against the airframe, hover, free
//! fall and the ground, at the simulator's default 250 Hz step.

use nalgebra::Vector3;
use vehicle_sim::model::{RigidBodyState, Wrench};
use vehicle_sim::rate_control::{torque_from_accel, RateControl, RateGains};
use vehicle_sim::vehicle::{Airframe, VehiclePhysics};

const DT: f64 = 0.004;

/// Flies a body-rate setpoint step from rest and returns the rate of `axis` at every step.
fn rate_step(airframe: &Airframe, axis: usize, step_radps: f64, seconds: f64) -> Vec<f64> {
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
    let mut rc = RateControl::new(RateGains::default());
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
