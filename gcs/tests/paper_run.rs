//! The paper run as a test: convergence, the bounds (15)-(16), the closed-loop identity (25), the
//! exact derivatives `β̇` and `ω̇_d` against finite differences along the trajectory, agreement
//! with the independent implementation's trajectory, determinism, and proof that the law never
//! sees the plant's velocity.

use gcs::law::translational::f_bound;
use gcs::law::Eval;
use gcs::paper::{self, table_i, ClosedLoop, PaperOptions};
use nalgebra::{Matrix3, Vector3};
use serde_json::Value;

type V3 = Vector3<f64>;

fn run_to(t_s: f64, dt_s: f64) -> ClosedLoop {
    let mut cl = ClosedLoop::new(table_i()).unwrap();
    let steps = (t_s / dt_s).round() as usize;
    for _ in 0..steps {
        cl.step(dt_s).unwrap();
    }
    cl
}

fn evals_at(cl: &ClosedLoop) -> Vec<Eval> {
    let mut c = cl.clone();
    c.evaluate_now().unwrap().to_vec()
}

/// `f(t + h)` and `f(t − h)` by integrating the loop forward and backward from `cl`.
fn central<T>(cl: &ClosedLoop, h: f64, f: impl Fn(&ClosedLoop) -> T) -> (T, T) {
    let mut fwd = cl.clone();
    fwd.step(h).unwrap();
    let mut bwd = cl.clone();
    bwd.step(-h).unwrap();
    (f(&fwd), f(&bwd))
}

fn rel(a: &V3, b: &V3) -> f64 {
    (a - b).norm() / b.norm().max(1e-9)
}

#[test]
fn paper_run_converges_within_60_s_and_keeps_bounds_15_16_at_every_step() {
    let scenario = table_i();
    let gains = scenario.gains;
    let run = paper::run(scenario, &PaperOptions::default(), |_| {}).unwrap();
    let s = &run.summary;
    let delta_d = 0.1;
    let bound15 = f_bound(delta_d, gains.k_theta1, gains.k_theta2);
    let tb = 3.0 * gains.thrust_bound_per_mass(delta_d);
    for v in &s.vehicles {
        assert!(
            v.final_velocity_error_mps < 1e-3,
            "{}: {}",
            v.name,
            v.final_velocity_error_mps
        );
        let from = v.below_1e3_from_s.expect("below 1e-3 at the end");
        assert!(from < 55.0, "{} only settles at {from} s", v.name);
        // Peaks over the state at every step.
        assert!(
            v.peak_f_mps2 <= bound15 + 1e-12,
            "{}: ‖F‖ {} > {bound15}",
            v.name,
            v.peak_f_mps2
        );
        assert!(
            v.peak_thrust_n <= tb + 1e-9,
            "{}: T {} > {tb}",
            v.name,
            v.peak_thrust_n
        );
        assert!(
            v.peak_thrust_n > 3.0 * 9.8,
            "the run must actually manoeuvre"
        );
    }
    assert!(
        s.final_formation_error_m < 1e-3,
        "formation error {}",
        s.final_formation_error_m
    );
    assert!(s.formation_below_1e3_from_s.is_some_and(|t| t < 55.0));
    // Stays below until the end: the last recorded samples.
    for sample in run.samples.iter().rev().take(100) {
        assert!(sample.formation_error_m < 1e-3);
        for v in &sample.vehicles {
            assert!((v.v_mps - sample.v_d_mps).norm() < 1e-3);
        }
    }
}

#[test]
fn trajectory_agrees_with_the_independent_implementation() {
    let text = std::fs::read_to_string(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/data/law_samples.json"
    ))
    .unwrap();
    let doc: Value = serde_json::from_str(&text).unwrap();
    let v3 = |v: &Value| {
        let a: Vec<f64> = serde_json::from_value(v.clone()).unwrap();
        V3::new(a[0], a[1], a[2])
    };
    let mut cl = ClosedLoop::new(table_i()).unwrap();
    let dt = 1e-3;
    let mut compared = 0;
    for sample in doc["samples"].as_array().unwrap() {
        let inp = &sample["inputs"];
        let t = inp["t"].as_f64().unwrap();
        while cl.t_s < t - 0.5 * dt {
            cl.step(dt).unwrap();
        }
        for j in 0..4 {
            let pairs = [
                ("position", cl.plants[j].p_m, v3(&inp["positions"][j])),
                ("omega", cl.plants[j].w_radps, v3(&inp["omegas"][j])),
                ("theta", cl.ctrl[j].theta, v3(&inp["theta"][j])),
                ("theta_dot", cl.ctrl[j].theta_dot, v3(&inp["theta_dot"][j])),
                ("psi", cl.ctrl[j].psi, v3(&inp["psi"][j])),
                ("xi_hat", cl.ctrl[j].xi_hat, v3(&inp["xi_hat"][j])),
                ("u", cl.ctrl[j].u, v3(&inp["u"][j])),
                (
                    "true velocity",
                    cl.plants[j].v_mps,
                    v3(&sample["plant_velocity_not_used_by_controller"][j]),
                ),
            ];
            for (what, got, want) in pairs {
                let err = (got - want).norm();
                assert!(
                    err < 1e-6 * (1.0 + want.norm()),
                    "t={t} vehicle {j} {what}: {got:?} vs {want:?}"
                );
                compared += 1;
            }
        }
    }
    assert_eq!(compared, 5 * 4 * 8);
}

#[test]
fn beta_dot_and_omega_d_dot_match_finite_differences_along_the_trajectory() {
    let h = 1e-5;
    let mut cl = ClosedLoop::new(table_i()).unwrap();
    let gains = *cl.law.gains();
    let mut checked = 0;
    for t_target in [0.02, 0.3, 2.0, 5.0, 9.0] {
        while cl.t_s < t_target {
            cl.step(1e-3).unwrap();
        }
        let e0 = evals_at(&cl);
        let (ef, eb) = central(&cl, h, evals_at);
        // Velocity-dependent part of (18) needs z = v − v_d − θ̇ (test-side truth only).
        let vd = cl.reference.sample(cl.t_s).v;
        let z: Vec<V3> = (0..4)
            .map(|j| cl.plants[j].v_mps - vd - cl.ctrl[j].theta_dot)
            .collect();
        for j in 0..4 {
            let beta_fd = (ef[j].beta - eb[j].beta) / (2.0 * h);
            assert!(
                rel(&e0[j].beta_dot, &beta_fd) < 1e-6,
                "t={} vehicle {j}: β̇ {:?} fd {beta_fd:?}",
                cl.t_s,
                e0[j].beta_dot
            );
            let wd_fd = (ef[j].omega_d - eb[j].omega_d) / (2.0 * h);
            let mut zz = z[j] * gains.k_d;
            for &(k, kjk) in cl.law.graph().neighbours(j) {
                zz += (z[j] - z[k]) * kjk;
            }
            // Eq. (18).
            let wd_dot = e0[j].psi1 - e0[j].psi2 * zz;
            assert!(
                rel(&wd_dot, &wd_fd) < 1e-6,
                "t={} vehicle {j}: ω̇_d {wd_dot:?} fd {wd_fd:?}",
                cl.t_s
            );
            checked += 1;
        }
    }
    assert_eq!(checked, 20);
}

#[test]
fn closed_loop_identity_25_holds_at_sampled_instants() {
    let h = 1e-5;
    let mut cl = ClosedLoop::new(table_i()).unwrap();
    let g = *cl.law.gains();
    for t_target in [0.1, 1.0, 4.0, 12.0] {
        while cl.t_s < t_target {
            cl.step(1e-3).unwrap();
        }
        let e0 = evals_at(&cl);
        let (ef, eb) = central(&cl, h, evals_at);
        // z̃ = ẑ − z − v_d = ẑ − v + θ̇ (22): truth used only to check the identity.
        let zt_lv: Vec<V3> = (0..4)
            .map(|j| {
                e0[j].z_hat - cl.plants[j].v_mps + cl.ctrl[j].theta_dot + e0[j].xi_tilde * g.l_v
            })
            .collect();
        for j in 0..4 {
            let inertia: &Matrix3<f64> = cl.inertia(j);
            let lhs = inertia * (ef[j].omega_err - eb[j].omega_err) / (2.0 * h);
            let mut sum = V3::zeros();
            for &(k, kjk) in cl.law.graph().neighbours(j) {
                sum += (zt_lv[j] - zt_lv[k]) * kjk;
            }
            let rhs = -e0[j].att.q_tilde.v * g.k_q
                - e0[j].omega_err * g.k_omega
                - e0[j].chi(&cl.law.models()[j]) * (zt_lv[j] * g.k_d + sum);
            let err = (lhs - rhs).norm() / rhs.norm().max(1e-6);
            assert!(
                err < 1e-5,
                "t={} vehicle {j}: I Ω̇ = {lhs:?}, (25) gives {rhs:?}",
                cl.t_s
            );
        }
    }
}

#[test]
fn the_law_never_reads_the_plant_velocity() {
    let cl = run_to(2.0, 1e-3);
    let mut poisoned = cl.clone();
    for p in &mut poisoned.plants {
        p.v_mps = V3::new(f64::NAN, f64::INFINITY, -1e300);
    }
    let (a, b) = (evals_at(&cl), evals_at(&poisoned));
    assert_eq!(a, b, "an evaluation changed when only the velocities did");
    // The measurements handed to the law are the same too.
    let (mut c1, mut c2) = (cl.clone(), poisoned.clone());
    assert_eq!(c1.measurements(), c2.measurements());
}

#[test]
fn same_run_same_numbers() {
    let opts = PaperOptions {
        duration_s: 3.0,
        ..PaperOptions::default()
    };
    let a = paper::run(table_i(), &opts, |_| {}).unwrap();
    let b = paper::run(table_i(), &opts, |_| {}).unwrap();
    assert_eq!(a.samples, b.samples);
    assert_eq!(a.summary, b.summary);
    let dir = std::env::temp_dir().join(format!("gcs-paper-det-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let names = table_i().graph.names().to_vec();
    paper::write_csv(&dir.join("a.csv"), &names, &a.samples).unwrap();
    paper::write_csv(&dir.join("b.csv"), &names, &b.samples).unwrap();
    let (ca, cb) = (
        std::fs::read(dir.join("a.csv")).unwrap(),
        std::fs::read(dir.join("b.csv")).unwrap(),
    );
    assert_eq!(ca, cb);
    let text = String::from_utf8(ca).unwrap();
    let header = text.lines().next().unwrap();
    assert!(header.starts_with("t_s,vd_x_mps"));
    assert_eq!(header.split(',').count(), 5 + 4 * 35);
    assert_eq!(text.lines().count(), 1 + 301);
    std::fs::remove_dir_all(&dir).ok();
}
