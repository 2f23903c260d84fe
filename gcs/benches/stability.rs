//! The stability check (`gcs::law::stability`) as the service would run it off the control
//! task, at start and per gains or edge request: Table I's four vehicles, rings of 100 and 1000
//! (past 64 vehicles the graph's largest Laplacian eigenvalue is bounded, not computed), with and
//! without the disturbance estimate's ramp model, at 50 Hz; a refusal of one changed gain with
//! its bisection; and the precheck alone. Target: under 50 ms per check at N = 1000.
//! Run: `cargo bench -p gcs --bench stability`.
//!
//! Each configuration's verdict is checked before it is timed (a check that passes must pass, a
//! refusal must name the gain and carry a bound), so the bench never times an error path it
//! did not mean to.

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion};
use gcs::law::stability::{self, Bound, Parameter};
use gcs::law::{DisturbanceModel, Edge, FormationGraph, Gains, ObserverConfig, VehicleModel};
use nalgebra::{Matrix3, Vector3};

fn ring(n: usize) -> FormationGraph {
    let names = (0..n).map(|i| format!("v{i}")).collect();
    let edges = (0..n)
        .filter(|&i| n > 2 || i == 0)
        .map(|i| Edge {
            a: i,
            b: (i + 1) % n,
            k: 3.0,
        })
        .collect();
    let offsets = (0..n)
        .map(|i| {
            let a = i as f64 / n as f64 * std::f64::consts::TAU;
            Vector3::new(10.0 * a.cos(), 10.0 * a.sin(), 0.0)
        })
        .collect();
    FormationGraph::new(names, offsets, edges).unwrap()
}

fn table_i() -> FormationGraph {
    let names = (1..=4).map(|i| format!("uav{i}")).collect();
    let offsets = vec![
        Vector3::new(2.0, 2.0, 0.0),
        Vector3::new(-2.0, 2.0, 0.0),
        Vector3::new(-2.0, -2.0, 0.0),
        Vector3::new(2.0, -2.0, 0.0),
    ];
    let edges = [(0, 1), (0, 2), (1, 2), (1, 3)]
        .iter()
        .map(|&(a, b)| Edge { a, b, k: 3.0 })
        .collect();
    FormationGraph::new(names, offsets, edges).unwrap()
}

fn model() -> VehicleModel {
    VehicleModel {
        mass_kg: 3.0,
        inertia_kgm2: Matrix3::from_diagonal(&Vector3::new(0.13, 0.13, 0.04)),
        thrust_max_n: 64.0,
    }
}

fn bench_check(c: &mut Criterion) {
    let mut group = c.benchmark_group("stability_check");
    group.sample_size(20);
    let ramp = ObserverConfig {
        bandwidth_radps: 9.0,
        max_mps2: 2.5,
        model: DisturbanceModel::Ramp,
        rate_feedforward: false,
    };
    let gains = Gains::paper();
    for (name, graph) in [
        ("table_i", table_i()),
        ("ring", ring(100)),
        ("ring", ring(1000)),
    ] {
        let n = graph.len();
        let models = vec![model(); n];
        for (label, observer) in [("", None), ("_ramp_estimate", Some(&ramp))] {
            let id = format!("{name}{label}");
            let r = stability::check(&gains, &graph, &models, observer, 50.0);
            assert!(r.is_ok(), "{id} N = {n}: {r:?}");
            group.bench_with_input(BenchmarkId::new(id, n), &n, |b, _| {
                b.iter(|| stability::check(&gains, &graph, &models, observer, 50.0))
            });
        }
    }
    let graph = ring(1000);
    let models = vec![model(); 1000];
    let high = Gains {
        k_beta: 100.0,
        ..gains
    };
    let changed = [Parameter::Gain("k_beta")];
    let e = stability::check_change(&high, &graph, &models, None, 50.0, &changed).unwrap_err();
    assert!(
        e.parameter == changed[0] && matches!(e.bound, Some(Bound::AtMost(_))),
        "{e}"
    );
    group.bench_function(
        BenchmarkId::new("refusal_k_beta_100_with_bound", 1000),
        |b| b.iter(|| stability::check_change(&high, &graph, &models, None, 50.0, &changed)),
    );
    let mu_max = stability::laplacian_spectrum(&graph).mu_max;
    assert!(stability::precheck(&gains, None, mu_max, 50.0).is_ok());
    group.bench_function(BenchmarkId::new("precheck", 1000), |b| {
        b.iter(|| stability::precheck(&gains, None, mu_max, 50.0))
    });
    group.finish();
}

criterion_group!(benches, bench_check);
criterion_main!(benches);
