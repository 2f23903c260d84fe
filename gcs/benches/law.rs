//! One rate-mode law step (RK4 of the controller state plus the setpoint evaluation, what the
//! service does every tick) for N vehicles on ring and random connected graphs.
//! Target: under 2 µs per vehicle per step. Run: `cargo bench -p gcs --bench law`.

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};
use gcs::law::{
    Common, CtrlState, Edge, FormationGraph, FormationLaw, Gains, Measurement, Quat, ReferenceKind,
    VehicleModel,
};
use nalgebra::{Matrix3, UnitQuaternion, Vector3};

struct Lcg(u64);
impl Lcg {
    fn next(&mut self) -> f64 {
        self.0 = self
            .0
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        ((self.0 >> 11) as f64) / ((1u64 << 53) as f64)
    }
}

fn graph(n: usize, random: bool, rng: &mut Lcg) -> FormationGraph {
    let mut edges = Vec::new();
    if random {
        // A random spanning tree plus as many random chords: connected, mean degree about 4.
        for i in 1..n {
            let j = (rng.next() * i as f64) as usize;
            edges.push(Edge { a: i, b: j, k: 3.0 });
        }
        let mut seen: std::collections::HashSet<(usize, usize)> =
            edges.iter().map(|e| (e.a.min(e.b), e.a.max(e.b))).collect();
        let target = (2 * n - 1).min(n * (n - 1) / 2);
        while edges.len() < target {
            let (a, b) = (
                (rng.next() * n as f64) as usize,
                (rng.next() * n as f64) as usize,
            );
            if a != b && seen.insert((a.min(b), a.max(b))) {
                edges.push(Edge { a, b, k: 3.0 });
            }
        }
    } else {
        for i in 0..n {
            let j = (i + 1) % n;
            if n > 2 || i == 0 {
                edges.push(Edge { a: i, b: j, k: 3.0 });
            }
        }
    }
    let names = (0..n).map(|i| format!("v{i}")).collect();
    let offsets = (0..n)
        .map(|i| {
            let a = i as f64 / n as f64 * std::f64::consts::TAU;
            Vector3::new(10.0 * a.cos(), 10.0 * a.sin(), 0.0)
        })
        .collect();
    FormationGraph::new(names, offsets, edges).unwrap()
}

fn bench_rate_step(c: &mut Criterion) {
    let mut group = c.benchmark_group("rate_step");
    for &n in &[4usize, 100, 1000] {
        for random in [false, true] {
            let mut rng = Lcg(42);
            let g = graph(n, random, &mut rng);
            let model = VehicleModel {
                mass_kg: 1.5,
                inertia_kgm2: Matrix3::from_diagonal(&Vector3::new(0.03, 0.03, 0.05)),
                thrust_max_n: 30.0,
            };
            let mut law = FormationLaw::new(g, Gains::paper(), vec![model; n]).unwrap();
            let meas: Vec<Measurement> = (0..n)
                .map(|_| Measurement {
                    p_m: Vector3::new(
                        rng.next() * 50.0,
                        rng.next() * 50.0,
                        -10.0 - rng.next() * 5.0,
                    ),
                    q: Quat::from_nalgebra(&UnitQuaternion::from_euler_angles(
                        0.1 * rng.next(),
                        -0.1 * rng.next(),
                        rng.next(),
                    )),
                    omega_radps: Vector3::new(0.1, -0.2, 0.05),
                })
                .collect();
            let mut states: Vec<CtrlState> =
                meas.iter().map(|m| CtrlState::engage(&m.p_m)).collect();
            let reference = ReferenceKind::PaperSinusoid;
            let mut t = 0.0;
            group.throughput(Throughput::Elements(n as u64));
            let name = if random { "random" } else { "ring" };
            group.bench_with_input(BenchmarkId::new(name, n), &n, |b, _| {
                b.iter(|| {
                    law.step_rate(
                        t,
                        0.02,
                        &Common(|s| reference.sample(s)),
                        &meas,
                        &mut states,
                    )
                    .unwrap();
                    t += 0.02;
                })
            });
        }
    }
    group.finish();
}

criterion_group!(benches, bench_rate_step);
criterion_main!(benches);
