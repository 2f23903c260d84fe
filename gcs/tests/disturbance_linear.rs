//! The stability check of the disturbance estimate (docs/disturbance.md §4): the discrete-time
//! closed loop of the formation — the service's rate-mode law with the observer at 50 Hz, a
//! one-tick setpoint delay, a first-order rate loop and motor lag, linear drag in a steady wind —
//! linearised numerically about its converged state. Every mode must be inside the unit circle
//! except the three translations of the whole formation, which nothing in a velocity-tracking law
//! anchors (they sit at exactly 1).

use gcs::law::{
    Common, CtrlState, DisturbanceModel, Edge, FormationGraph, FormationLaw, Gains, Measurement,
    ObserverConfig, Quat, RefSample, VehicleModel,
};
use nalgebra::{DMatrix, DVector, Matrix3, UnitQuaternion, Vector3};

type V3 = Vector3<f64>;

const N: usize = 4;
/// Plant sub-step.
const SUB_S: f64 = 0.002;
const MASS_KG: f64 = 1.0;
const DRAG_PER_S: f64 = 1.0;
const RATE_TAU_S: f64 = 0.05;
const MOTOR_TAU_S: f64 = 0.05;
const G: f64 = 9.8;
/// Within the compensation's 2.5 m/s²: 2 m/s of wind through 1 /s of drag.
const WIND_MPS: [f64; 3] = [2.0, 0.0, 0.0];

/// Per vehicle: position, velocity, attitude, body rate, thrust.
#[derive(Clone, Copy)]
struct Body {
    p: V3,
    v: V3,
    q: UnitQuaternion<f64>,
    w: V3,
    thrust_n: f64,
}

/// Everything that evolves: the bodies, the controller states, the setpoints held for the tick.
#[derive(Clone)]
struct Loop {
    bodies: Vec<Body>,
    ctrl: Vec<CtrlState>,
    /// (rate, thrust) sent last tick, flown during the next one.
    held: Vec<(V3, f64)>,
    /// The control tick, s (a parameter: the linearisation leaves it out).
    tick_s: f64,
}

/// One closed loop to check: Table I's gains, the paper's edge weight, and this observer.
#[derive(Clone, Copy, Debug)]
struct Case {
    bandwidth_radps: f64,
    model: DisturbanceModel,
    rate_hz: f64,
    rate_feedforward: bool,
}

impl Case {
    fn paper(bandwidth_radps: f64, model: DisturbanceModel) -> Self {
        Case {
            bandwidth_radps,
            model,
            rate_hz: 50.0,
            rate_feedforward: false,
        }
    }
}

fn law(case: Case) -> FormationLaw {
    let names = (1..=N).map(|i| format!("uav{i}")).collect();
    let offsets = vec![
        V3::new(2.0, 2.0, 0.0),
        V3::new(-2.0, 2.0, 0.0),
        V3::new(-2.0, -2.0, 0.0),
        V3::new(2.0, -2.0, 0.0),
    ];
    let edges = [(0, 1), (0, 2), (1, 2), (1, 3)]
        .iter()
        .map(|&(a, b)| Edge { a, b, k: 3.0 })
        .collect();
    let graph = FormationGraph::new(names, offsets, edges).unwrap();
    let model = VehicleModel {
        mass_kg: MASS_KG,
        inertia_kgm2: Matrix3::from_diagonal(&V3::new(0.025, 0.025, 0.03)),
        thrust_max_n: 20.0,
    };
    let mut l = FormationLaw::new(graph, Gains::paper(), vec![model; N]).unwrap();
    l.set_observer(Some(ObserverConfig {
        bandwidth_radps: case.bandwidth_radps,
        max_mps2: 2.5,
        model: case.model,
        rate_feedforward: case.rate_feedforward,
    }))
    .unwrap();
    l
}

fn measure(b: &[Body]) -> Vec<Measurement> {
    b.iter()
        .map(|x| Measurement {
            p_m: x.p,
            q: Quat::from_nalgebra(&x.q),
            omega_radps: x.w,
            position_age_s: None,
        })
        .collect()
}

/// One tick: the plant flies the held setpoints while the law steps on the measurements taken
/// at the tick's start; the new setpoints are held for the next tick.
fn tick(law: &mut FormationLaw, s: &Loop) -> Loop {
    let meas = measure(&s.bodies);
    let mut ctrl = s.ctrl.clone();
    let hold = Common(|_| RefSample::default());
    law.step_rate(0.0, s.tick_s, &hold, &meas, &mut ctrl)
        .unwrap();
    let held = law
        .evals()
        .iter()
        .map(|e| (e.rate_sp, e.thrust_n.clamp(0.0, 20.0)))
        .collect();
    let wind = V3::from(WIND_MPS);
    let sub = (s.tick_s / SUB_S).round() as usize;
    let h = s.tick_s / sub as f64;
    let bodies = s
        .bodies
        .iter()
        .zip(&s.held)
        .map(|(b, &(w_c, t_c))| {
            let mut b = *b;
            for _ in 0..sub {
                // Semi-implicit Euler at 2 ms is plenty for a linearisation of 20 ms steps.
                b.w += (w_c - b.w) * (h / RATE_TAU_S);
                b.thrust_n += (t_c - b.thrust_n) * (h / MOTOR_TAU_S);
                let acc = V3::new(0.0, 0.0, G)
                    - b.q * V3::new(0.0, 0.0, b.thrust_n / MASS_KG)
                    - (b.v - wind) * DRAG_PER_S;
                b.v += acc * h;
                b.p += b.v * h;
                b.q *= UnitQuaternion::from_scaled_axis(b.w * h);
            }
            b
        })
        .collect();
    Loop {
        bodies,
        ctrl,
        held,
        tick_s: s.tick_s,
    }
}

const PER_BODY: usize = 13;
const PER_CTRL: usize = 28;
const PER_HELD: usize = 4;
const DIM: usize = N * (PER_BODY + PER_CTRL + PER_HELD);

/// The state as a vector around `eq`: attitudes as rotation vectors relative to `eq`'s.
fn flatten(s: &Loop, eq: &Loop) -> DVector<f64> {
    let mut x = Vec::with_capacity(DIM);
    for (b, e) in s.bodies.iter().zip(&eq.bodies) {
        x.extend(b.p.iter());
        x.extend(b.v.iter());
        x.extend((e.q.inverse() * b.q).scaled_axis().iter());
        x.extend(b.w.iter());
        x.push(b.thrust_n);
    }
    for c in &s.ctrl {
        for v in [
            c.theta,
            c.theta_dot,
            c.psi,
            c.xi_hat,
            c.u,
            c.obs.p_hat,
            c.obs.v_hat,
            c.obs.d_hat,
            c.obs.s_hat,
        ] {
            x.extend(v.iter());
        }
        x.push(c.obs.tilt_loss_mps2);
    }
    for (w, t) in &s.held {
        x.extend(w.iter());
        x.push(*t);
    }
    DVector::from_vec(x)
}

fn unflatten(x: &DVector<f64>, eq: &Loop) -> Loop {
    let v3 = |i: usize| V3::new(x[i], x[i + 1], x[i + 2]);
    let mut i = 0;
    let mut bodies = Vec::with_capacity(N);
    for e in &eq.bodies {
        bodies.push(Body {
            p: v3(i),
            v: v3(i + 3),
            q: e.q * UnitQuaternion::from_scaled_axis(v3(i + 6)),
            w: v3(i + 9),
            thrust_n: x[i + 12],
        });
        i += PER_BODY;
    }
    let mut ctrl = Vec::with_capacity(N);
    for _ in 0..N {
        let mut c = CtrlState::default();
        for (k, slot) in [
            &mut c.theta,
            &mut c.theta_dot,
            &mut c.psi,
            &mut c.xi_hat,
            &mut c.u,
            &mut c.obs.p_hat,
            &mut c.obs.v_hat,
            &mut c.obs.d_hat,
            &mut c.obs.s_hat,
        ]
        .into_iter()
        .enumerate()
        {
            *slot = v3(i + 3 * k);
        }
        c.obs.tilt_loss_mps2 = x[i + 27];
        ctrl.push(c);
        i += PER_CTRL;
    }
    let mut held = Vec::with_capacity(N);
    for _ in 0..N {
        held.push((v3(i), x[i + 3]));
        i += PER_HELD;
    }
    Loop {
        bodies,
        ctrl,
        held,
        tick_s: eq.tick_s,
    }
}

/// Flies from a hover near the formation until it has settled; returns the settled loop.
fn converged(law: &mut FormationLaw, tick_s: f64) -> Loop {
    let p0 = [
        V3::new(2.3, 1.8, -10.0),
        V3::new(-1.9, 2.2, -10.2),
        V3::new(-2.1, -1.7, -9.9),
        V3::new(1.8, -2.3, -10.1),
    ];
    let hover = UnitQuaternion::identity();
    let bodies: Vec<Body> = p0
        .iter()
        .map(|p| Body {
            p: *p,
            v: V3::zeros(),
            q: hover,
            w: V3::zeros(),
            thrust_n: MASS_KG * G,
        })
        .collect();
    let ctrl = p0.iter().map(CtrlState::engage).collect();
    let mut s = Loop {
        bodies,
        ctrl,
        held: vec![(V3::zeros(), MASS_KG * G); N],
        tick_s,
    };
    for _ in 0..(200.0 / tick_s) as usize {
        s = tick(law, &s);
    }
    s
}

fn spectral_radius_without_translations(case: Case) -> (f64, usize) {
    let mut l = law(case);
    let eq = converged(&mut l, 1.0 / case.rate_hz);
    // Settled: one more tick changes nothing but the translation-free parts by rounding.
    let x0 = flatten(&eq, &eq);
    let x1 = flatten(&tick(&mut l, &eq), &eq);
    let moved = (&x1 - &x0).abs();
    let worst = moved.argmax();
    assert!(
        worst.1 < 1e-6,
        "not settled: component {} moved {}",
        worst.0,
        worst.1
    );
    let mut jac = DMatrix::<f64>::zeros(DIM, DIM);
    for i in 0..DIM {
        let eps = 1e-6 * (1.0 + x0[i].abs());
        let (mut xp, mut xm) = (x0.clone(), x0.clone());
        xp[i] += eps;
        xm[i] -= eps;
        let fp = flatten(&tick(&mut l, &unflatten(&xp, &eq)), &eq);
        let fm = flatten(&tick(&mut l, &unflatten(&xm, &eq)), &eq);
        jac.set_column(i, &((fp - fm) / (2.0 * eps)));
    }
    // A bounded number of QR sweeps: nalgebra's unbounded Schur iteration can stall on the
    // repeated unit eigenvalues of the translations.
    let schur = nalgebra::linalg::Schur::try_new(jac, 1e-13, 100_000)
        .expect("the Schur decomposition converges");
    let eig = schur.complex_eigenvalues();
    let mut mags: Vec<f64> = eig.iter().map(|z| z.norm()).collect();
    mags.sort_by(|a, b| b.total_cmp(a));
    // The translations sit at 1 up to the finite differences' error (about 2e-5 here); a
    // mode within 2e-4 of 1 would have a time constant beyond 100 s.
    let unit = mags.iter().filter(|m| (**m - 1.0).abs() < 2e-4).count();
    let rest = mags
        .iter()
        .copied()
        .find(|m| (m - 1.0).abs() >= 2e-4)
        .unwrap_or(0.0);
    (rest, unit)
}

/// Every case must be stable: exactly the three translations at `|z| = 1`, every other mode
/// inside the unit circle.
fn assert_stable(cases: &[Case]) {
    for &case in cases {
        let (rho, unit) = spectral_radius_without_translations(case);
        eprintln!(
            "{case:?}: spectral radius {rho:.6} (|z| = 1: {unit} modes), slowest time constant {:.1} s",
            -1.0 / (case.rate_hz * rho.ln())
        );
        // The constant model never moves `ŝ`: its 3 N components are modes at exactly 1 that
        // nothing else sees.
        let expected = match case.model {
            DisturbanceModel::Constant => 3 + 3 * N,
            DisturbanceModel::Ramp => 3,
        };
        assert_eq!(
            unit, expected,
            "{case:?}: expected exactly the 3 translations (and any unused ŝ) at |z| = 1"
        );
        assert!(rho < 1.0, "{case:?}: unstable mode |z| = {rho}");
    }
}

#[test]
fn the_closed_loop_with_the_estimate_is_stable_about_the_converged_formation() {
    let mut cases: Vec<Case> = [1.0, 2.0, 3.0, 5.0, 8.0, 12.0]
        .iter()
        .map(|&w| Case::paper(w, DisturbanceModel::Constant))
        .collect();
    cases.push(Case {
        rate_hz: 100.0,
        ..Case::paper(
            DisturbanceModel::Constant.max_bandwidth_radps(100.0),
            DisturbanceModel::Constant,
        )
    });
    assert_stable(&cases);
}

/// Up to its limit at 50 Hz, and at the limit of faster control rates; at each limit also with
/// `ŝ` fed forward into the rate setpoint (`rate_feedforward`), which leaves the limits where
/// they were: 12 rad/s at 50 Hz and 22.5 at 125 Hz do not settle either way.
#[test]
fn the_ramp_model_is_stable_up_to_its_bandwidth_limit() {
    let ramp = DisturbanceModel::Ramp;
    let mut cases: Vec<Case> = [1.0, 3.0, 5.0, 8.0, ramp.max_bandwidth_radps(50.0)]
        .iter()
        .map(|&w| Case::paper(w, ramp))
        .collect();
    for rate_hz in [100.0, 125.0] {
        cases.push(Case {
            rate_hz,
            ..Case::paper(ramp.max_bandwidth_radps(rate_hz), ramp)
        });
    }
    for rate_hz in [50.0, 100.0, 125.0] {
        cases.push(Case {
            rate_hz,
            rate_feedforward: true,
            ..Case::paper(ramp.max_bandwidth_radps(rate_hz), ramp)
        });
    }
    assert_stable(&cases);
}
