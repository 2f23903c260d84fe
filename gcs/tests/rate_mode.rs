//! Rate mode (docs/design.md §7) closed around an ideal inner loop: the body rate follows
//! `ω_c = R(q̃) ω_d + β` exactly, the thrust is `T`, and the controller state advances by RK4 at
//! the service's 50 Hz with the measurements held over each tick. With `Ω ≡ 0` the paper's
//! Lyapunov argument holds term by term, so the formation must converge as in torque mode.

use gcs::law::{Common, CtrlState, FormationLaw, Measurement, OutputMode, VehicleModel};
use gcs::paper::{measure, table_i};
use nalgebra::{Quaternion, Vector3};
use vehicle_sim::model::{RigidBodyState, VehicleParams};

type V3 = Vector3<f64>;

/// Plant kinematics with the rate imposed: `ṗ = v`, `v̇ = g e3 − (T/m) R(q)ᵀ e3`, `q̇ = ½ q ⊙ ω`.
fn step_plant(s: &mut RigidBodyState, thrust_n: f64, rate: &V3, params: &VehicleParams, dt: f64) {
    let f = |s: &RigidBodyState| {
        let thrust_dir = s.attitude() * V3::new(0.0, 0.0, -1.0);
        RigidBodyState {
            p_m: s.v_mps,
            v_mps: V3::new(0.0, 0.0, params.gravity_mps2)
                + thrust_dir * (thrust_n / params.mass_kg),
            q: s.q * Quaternion::new(0.0, rate.x, rate.y, rate.z) * 0.5,
            w_radps: V3::zeros(),
        }
    };
    *s = vehicle_sim::model::rk4_step(s, dt, f);
    s.w_radps = *rate;
}

#[test]
fn rate_mode_with_an_ideal_inner_loop_converges_at_50_hz() {
    let sc = table_i();
    let params = sc.vehicles[0].clone();
    let models = vec![
        VehicleModel {
            mass_kg: params.mass_kg,
            inertia_kgm2: params.inertia_kgm2,
            thrust_max_n: f64::INFINITY,
        };
        4
    ];
    let reference = sc.reference.clone();
    let mut law = FormationLaw::new(sc.graph.clone(), sc.gains, models).unwrap();
    let mut plants = sc.plants.clone();
    let mut meas = vec![
        Measurement {
            p_m: V3::zeros(),
            q: gcs::law::Quat::IDENTITY,
            omega_radps: V3::zeros(),
            position_age_s: None,
        };
        4
    ];
    measure(&plants, &mut meas);
    // Engagement as the service does it: from the first measurement.
    let mut states: Vec<CtrlState> = meas.iter().map(|m| CtrlState::engage(&m.p_m)).collect();
    law.evaluate(OutputMode::Rate, &reference.sample(0.0), &meas, &states)
        .unwrap();
    let tick_s = 0.02;
    let sub = 20;
    let mut t = 0.0;
    let mut worst_thrust: f64 = 0.0;
    let mut worst_lag: f64 = 0.0;
    for _ in 0..(60.0 / tick_s) as usize {
        let sp: Vec<(f64, V3)> = law
            .evals()
            .iter()
            .map(|e| (e.thrust_n, e.rate_sp))
            .collect();
        for (j, p) in plants.iter_mut().enumerate() {
            for _ in 0..sub {
                step_plant(p, sp[j].0, &sp[j].1, &params, tick_s / sub as f64);
            }
            worst_thrust = worst_thrust.max(sp[j].0);
        }
        measure(&plants, &mut meas);
        law.step_rate(
            t,
            tick_s,
            &Common(|s| reference.sample(s)),
            &meas,
            &mut states,
        )
        .unwrap();
        t += tick_s;
        // Ω is the inner loop's tracking error. The ideal loop flew last tick's setpoint exactly,
        // so the measured rate is that setpoint and Ω is precisely the one-tick lag of ω_c.
        for (j, e) in law.evals().iter().enumerate() {
            let lag = sp[j].1 - e.rate_sp;
            assert!(
                (e.omega_err - lag).norm() <= 1e-9 * (1.0 + lag.norm()),
                "vehicle {j} at t = {t}: Ω = {:?}, ω_c lag {lag:?}",
                e.omega_err
            );
            worst_lag = worst_lag.max(lag.norm());
        }
    }
    eprintln!("largest one-tick change of ω_c: {worst_lag:.3e} rad/s");
    let vd = reference.sample(t).v;
    let g = law.graph();
    let mut formation: f64 = 0.0;
    for j in 0..4 {
        for k in 0..4 {
            formation = formation.max((plants[j].p_m - plants[k].p_m - g.delta_jk(j, k)).norm());
        }
    }
    let vel: f64 = plants
        .iter()
        .map(|p| (p.v_mps - vd).norm())
        .fold(0.0, f64::max);
    eprintln!("after 60 s: formation error {formation:.3e} m, velocity error {vel:.3e} m/s");
    assert!(formation < 1e-3, "formation error {formation} m after 60 s");
    assert!(vel < 1e-2, "velocity error {vel} m/s after 60 s");
    assert!(
        worst_thrust < 3.0 * 9.8 + 3.0 * 7.03 + 1e-6,
        "thrust exceeded (16): {worst_thrust}"
    );
}
