//! The table of docs/stability.md §5: for Table I's gains and graph (four 3 kg vehicles, every
//! edge at 3), the range of each gain and of a uniform edge weight that `stability::check`
//! accepts at 25, 50 and 100 Hz, the others held, without the disturbance estimate and with its
//! ramp model at 9 rad/s. At 25 Hz the check refuses Table I's `k_beta` = 20, so that column
//! holds `k_beta` at 15 instead. Run: `cargo run --release -p gcs --example stability_table`.
//!
//! Each bound is found by doubling (or halving) from the held value until the check refuses,
//! then by bisection in the logarithm to 0.1 %, and the value printed is one the check accepts.

use gcs::law::stability;
use gcs::law::{DisturbanceModel, Edge, FormationGraph, Gains, ObserverConfig, VehicleModel};
use nalgebra::{Matrix3, Vector3};

fn graph(k: f64) -> FormationGraph {
    let names = (1..=4).map(|i| format!("uav{i}")).collect();
    let offsets = vec![
        Vector3::new(2.0, 2.0, 0.0),
        Vector3::new(-2.0, 2.0, 0.0),
        Vector3::new(-2.0, -2.0, 0.0),
        Vector3::new(2.0, -2.0, 0.0),
    ];
    let edges = [(0, 1), (0, 2), (1, 2), (1, 3)]
        .iter()
        .map(|&(a, b)| Edge { a, b, k })
        .collect();
    FormationGraph::new(names, offsets, edges).unwrap()
}

fn set(g: &Gains, name: &str, v: f64) -> Gains {
    let mut g = *g;
    *match name {
        "lambda" => &mut g.lambda,
        "l_p" => &mut g.l_p,
        "l_v" => &mut g.l_v,
        "k_d" => &mut g.k_d,
        "k_beta" => &mut g.k_beta,
        "k_q" => &mut g.k_q,
        "k_omega" => &mut g.k_omega,
        "k_theta1" => &mut g.k_theta1,
        _ => &mut g.k_theta2,
    } = v;
    g
}

/// The last accepted value from `v0` going up (`up`) or down, or `None` past a factor 2^20.
fn edge_of(v0: f64, up: bool, ok: &dyn Fn(f64) -> bool) -> Option<f64> {
    let f: f64 = if up { 2.0 } else { 0.5 };
    let mut pass = v0;
    for _ in 0..20 {
        let v = pass * f;
        if !ok(v) {
            let (mut lo, mut hi) = (pass.ln(), v.ln());
            for _ in 0..12 {
                let mid = 0.5 * (lo + hi);
                if ok(mid.exp()) {
                    lo = mid;
                } else {
                    hi = mid;
                }
            }
            return Some(lo.exp());
        }
        pass = v;
    }
    None
}

fn range(v0: f64, ok: &dyn Fn(f64) -> bool) -> String {
    if !ok(v0) {
        return "refused".into();
    }
    let show = |b: Option<f64>, open: &str| match b {
        None => open.to_string(),
        Some(x) if x > 0.999 * 1e6 => "1e6 (the gains' limit)".to_string(),
        Some(x) if (x - (9.8 / 3f64.sqrt() - 2.0)).abs() < 1e-3 => format!("{x:.3} ((26))"),
        Some(x) => format!("{x:.4}"),
    };
    format!(
        "{} – {}",
        show(edge_of(v0, false, ok), "→ 0"),
        show(edge_of(v0, true, ok), "→ ∞")
    )
}

/// Table I, with `k_beta` at 15 below 50 Hz.
fn held(rate_hz: f64) -> Gains {
    if rate_hz < 50.0 {
        set(&Gains::paper(), "k_beta", 15.0)
    } else {
        Gains::paper()
    }
}

fn main() {
    let models = vec![
        VehicleModel {
            mass_kg: 3.0,
            inertia_kgm2: Matrix3::from_diagonal(&Vector3::new(0.13, 0.13, 0.04)),
            thrust_max_n: 64.0,
        };
        4
    ];
    let ramp = ObserverConfig {
        bandwidth_radps: 9.0,
        max_mps2: 2.5,
        model: DisturbanceModel::Ramp,
        rate_feedforward: false,
    };
    for observer in [None, Some(ramp)] {
        println!(
            "\n{}",
            match observer {
                None => "without the estimate".to_string(),
                Some(o) => format!("ramp model at {} rad/s", o.bandwidth_radps),
            }
        );
        println!("| value (Table I) | 25 Hz | 50 Hz | 100 Hz |");
        println!("| --- | --- | --- | --- |");
        let mut rows: Vec<(String, Vec<String>)> = Vec::new();
        for name in stability::GAIN_NAMES {
            let v0 = match name {
                "lambda" => 5.0,
                "l_p" => 8.0,
                "l_v" => 3.0,
                "k_d" => 5.0,
                "k_beta" | "k_q" => 20.0,
                "k_omega" => 30.0,
                _ => 2.0,
            };
            let cells = [25.0, 50.0, 100.0]
                .iter()
                .map(|&rate_hz| {
                    let held = held(rate_hz);
                    if name == "k_beta" && rate_hz < 50.0 {
                        return range(15.0, &|v| {
                            let g = set(&held, name, v);
                            stability::check(&g, &graph(3.0), &models, observer.as_ref(), rate_hz)
                                .is_ok()
                        });
                    }
                    range(v0, &|v| {
                        let g = set(&held, name, v);
                        stability::check(&g, &graph(3.0), &models, observer.as_ref(), rate_hz)
                            .is_ok()
                    })
                })
                .collect();
            rows.push((format!("{name} ({v0})"), cells));
        }
        let cells = [25.0, 50.0, 100.0]
            .iter()
            .map(|&rate_hz| {
                range(3.0, &|k| {
                    k <= 1e6
                        && stability::check(
                            &held(rate_hz),
                            &graph(k),
                            &models,
                            observer.as_ref(),
                            rate_hz,
                        )
                        .is_ok()
                })
            })
            .collect();
        rows.push(("every edge's k (3)".into(), cells));
        for (name, cells) in rows {
            println!("| {name} | {} |", cells.join(" | "));
        }
        for rate_hz in [25.0, 50.0, 100.0] {
            if let Err(e) = stability::check(
                &Gains::paper(),
                &graph(3.0),
                &models,
                observer.as_ref(),
                rate_hz,
            ) {
                println!("\nTable I at {rate_hz} Hz: {e}");
            }
        }
    }
}
