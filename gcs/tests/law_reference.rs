//! Agreement with controller evaluations from an independent implementation of the paper
//! (`tests/data/law_samples.json`, a copy of `shared/reference/law_samples.json`): inputs and every
//! output and intermediate, to a relative 1e-9.

use gcs::law::{
    CtrlState, Edge, FormationGraph, FormationLaw, Gains, Measurement, OutputMode, Quat,
    ReferenceKind, VehicleModel,
};
use nalgebra::{Matrix3, Vector3};
use serde_json::Value;

const REL_TOL: f64 = 1e-9;

fn v3(v: &Value) -> Vector3<f64> {
    let a: Vec<f64> = serde_json::from_value(v.clone()).unwrap();
    Vector3::new(a[0], a[1], a[2])
}

fn m3(v: &Value) -> Matrix3<f64> {
    let a: Vec<Vec<f64>> = serde_json::from_value(v.clone()).unwrap();
    Matrix3::from_fn(|r, c| a[r][c])
}

fn quat(v: &Value) -> Quat {
    let a: Vec<f64> = serde_json::from_value(v.clone()).unwrap();
    Quat::new(Vector3::new(a[0], a[1], a[2]), a[3])
}

fn close(what: &str, t: f64, j: usize, got: &[f64], want: &[f64]) -> Result<(), String> {
    let diff: f64 = got
        .iter()
        .zip(want)
        .map(|(a, b)| (a - b).powi(2))
        .sum::<f64>()
        .sqrt();
    let scale: f64 = want.iter().map(|b| b * b).sum::<f64>().sqrt();
    if diff <= REL_TOL * scale + 1e-13 {
        Ok(())
    } else {
        Err(format!(
            "t={t} vehicle {j} {what}: got {got:?}, want {want:?} (rel {:.3e})",
            diff / scale.max(1e-300)
        ))
    }
}

#[test]
fn torque_mode_matches_the_independent_implementation() {
    let text = std::fs::read_to_string(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/data/law_samples.json"
    ))
    .unwrap();
    let doc: Value = serde_json::from_str(&text).unwrap();
    let p = &doc["meta"]["params"];
    let n = p["n"].as_u64().unwrap() as usize;
    let f = |k: &str| p[k].as_f64().unwrap();
    let gains = Gains {
        lambda: f("lam"),
        l_p: f("Lp"),
        l_v: f("Lv"),
        k_d: f("kd"),
        k_beta: f("kbeta"),
        k_q: f("kq"),
        k_omega: f("kOmega"),
        k_theta1: f("kth1"),
        k_theta2: f("kth2"),
        g_mps2: f("g"),
    };
    assert_eq!(
        gains,
        Gains::paper(),
        "Table I in the samples differs from Gains::paper()"
    );
    let names: Vec<String> = (1..=n).map(|i| format!("uav{i}")).collect();
    let offsets: Vec<Vector3<f64>> = p["delta"].as_array().unwrap().iter().map(v3).collect();
    let k: Vec<Vec<f64>> = serde_json::from_value(p["K"].clone()).unwrap();
    let graph = FormationGraph::from_matrix(names, offsets, &k).unwrap();
    let expected_edges: Vec<(usize, usize)> =
        graph.edges().iter().map(|e: &Edge| (e.a, e.b)).collect();
    assert_eq!(expected_edges, vec![(0, 1), (0, 2), (1, 2), (1, 3)]);
    let model = VehicleModel {
        mass_kg: f("m"),
        inertia_kgm2: m3(&p["If"]),
        thrust_max_n: f64::INFINITY,
    };
    let mut law = FormationLaw::new(graph, gains, vec![model; n]).unwrap();

    let mut failures = Vec::new();
    let mut checked = 0;
    for sample in doc["samples"].as_array().unwrap() {
        let inp = &sample["inputs"];
        let t = inp["t"].as_f64().unwrap();
        let meas: Vec<Measurement> = (0..n)
            .map(|j| Measurement {
                p_m: v3(&inp["positions"][j]),
                q: quat(&inp["quaternions"][j]),
                omega_radps: v3(&inp["omegas"][j]),
                position_age_s: None,
            })
            .collect();
        let states: Vec<CtrlState> = (0..n)
            .map(|j| CtrlState {
                theta: v3(&inp["theta"][j]),
                theta_dot: v3(&inp["theta_dot"][j]),
                psi: v3(&inp["psi"][j]),
                xi_hat: v3(&inp["xi_hat"][j]),
                u: v3(&inp["u"][j]),
                ..CtrlState::default()
            })
            .collect();
        law.evaluate(
            OutputMode::Torque,
            &ReferenceKind::PaperSinusoid.sample(t),
            &meas,
            &states,
        )
        .unwrap();
        let out = &sample["outputs"];
        for j in 0..n {
            let e = &law.evals()[j];
            let sd = e.state_dot(&states[j]);
            let q = |q: &Quat| vec![q.v.x, q.v.y, q.v.z, q.eta];
            let vecs: Vec<(&str, Vec<f64>)> = vec![
                ("F", e.f.as_slice().to_vec()),
                ("q_d", q(&e.q_d)),
                ("omega_d", e.omega_d.as_slice().to_vec()),
                ("beta", e.beta.as_slice().to_vec()),
                ("tau", e.tau.as_slice().to_vec()),
                ("theta_dot", sd.theta.as_slice().to_vec()),
                ("theta_ddot", sd.theta_dot.as_slice().to_vec()),
                ("psi_dot", sd.psi.as_slice().to_vec()),
                ("xi_hat_dot", sd.xi_hat.as_slice().to_vec()),
                ("u_dot", sd.u.as_slice().to_vec()),
                ("q_tilde", q(&e.att.q_tilde)),
                ("omega_tilde", e.att.omega_tilde.as_slice().to_vec()),
                ("Omega", e.omega_err.as_slice().to_vec()),
                ("Psi1", e.psi1.as_slice().to_vec()),
                ("beta_dot", e.beta_dot.as_slice().to_vec()),
                ("H", e.h.as_slice().to_vec()),
                ("f", e.f_att.as_slice().to_vec()),
                ("Phi", e.phi.as_slice().to_vec()),
                ("xi_tilde", e.xi_tilde.as_slice().to_vec()),
                ("F_dot", e.f_dot.as_slice().to_vec()),
            ];
            for (name, got) in vecs {
                let want: Vec<f64> = serde_json::from_value(out[name][j].clone()).unwrap();
                checked += 1;
                if let Err(msg) = close(name, t, j, &got, &want) {
                    failures.push(msg);
                }
            }
            for (name, got) in [("Psi2", e.psi2), ("chi", e.chi(&law.models()[j]))] {
                let want = m3(&out[name][j]);
                checked += 1;
                if let Err(msg) = close(
                    name,
                    t,
                    j,
                    got.transpose().as_slice(),
                    want.transpose().as_slice(),
                ) {
                    failures.push(msg);
                }
            }
            let want_t = out["T"][j].as_f64().unwrap();
            checked += 1;
            if let Err(msg) = close("T", t, j, &[e.thrust_n], &[want_t]) {
                failures.push(msg);
            }
        }
    }
    assert_eq!(
        checked,
        5 * 4 * 23,
        "every sample, vehicle and quantity must be compared"
    );
    assert!(
        failures.is_empty(),
        "{} mismatches:\n{}",
        failures.len(),
        failures.join("\n")
    );
}
