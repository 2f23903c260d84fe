//! One rate-mode law step (RK4 of the controller state plus the setpoint evaluation, what the
//! service does every tick) for N vehicles on ring and random connected graphs, and on the ring
//! with the disturbance estimate's ramp model (what `config/px4-sitl.toml` flies), and on ring and
//! random graphs over two worker threads (`FormationLaw::set_threads`, taken at every N here so
//! that the crossover shows). Target: 0.3 µs per vehicle per step at N = 1000 (issue 18).
//! Run: `cargo bench -p gcs --bench law`; docs/performance.md has the figures.
//!
//! Before a configuration is timed it is validated: every vehicle must be active in the law, and
//! over a warm-up of [`WARMUP_STEPS`] steps (from the same state the timing then continues) every
//! step must succeed and every vehicle's controller state, body-rate setpoint and thrust must stay
//! finite. After the timing the states are checked again. A failed check panics, so `cargo bench`
//! exits non-zero instead of timing a law that errors out or runs on NaNs.

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};
use gcs::law::{
    Common, CtrlState, DisturbanceModel, Edge, FormationGraph, FormationLaw, Gains, Measurement,
    ObserverConfig, Quat, ReferenceKind, VehicleModel,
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

/// Warm-up steps before timing: 5 s of law time at the service's 50 Hz.
const WARMUP_STEPS: usize = 250;
const DT_S: f64 = 0.02;

/// Panics unless every vehicle is active, its controller state is finite and its last
/// evaluation has a finite body-rate setpoint and a finite, non-negative thrust.
fn check_vehicles(id: &str, when: &str, law: &FormationLaw, states: &[CtrlState]) {
    assert_eq!(
        law.len(),
        states.len(),
        "{id}: {when}: law and states disagree on N"
    );
    for (j, (s, e)) in states.iter().zip(law.evals()).enumerate() {
        assert!(
            law.active()[j],
            "{id}: {when}: vehicle {j} is not active in the law"
        );
        assert!(
            s.is_finite(),
            "{id}: {when}: vehicle {j}: controller state is not finite: {s:?}"
        );
        assert!(
            e.rate_sp.iter().all(|x| x.is_finite()),
            "{id}: {when}: vehicle {j}: body-rate setpoint is not finite: {:?}",
            e.rate_sp
        );
        assert!(
            e.thrust_n.is_finite() && e.thrust_n >= 0.0,
            "{id}: {when}: vehicle {j}: thrust {} N is not finite and non-negative",
            e.thrust_n
        );
    }
}

fn bench_rate_step(c: &mut Criterion) {
    let mut group = c.benchmark_group("rate_step");
    let ramp = ObserverConfig {
        bandwidth_radps: 6.0,
        max_mps2: 1.5,
        model: DisturbanceModel::Ramp,
        rate_feedforward: false,
    };
    // 250 and 500 place the crossover of the two-thread path (the service's
    // LAW_THREADS_MIN_VEHICLES); only the ring is timed there.
    for &n in &[4usize, 100, 250, 500, 1000, 2000] {
        let crossover_only = n == 250 || n == 500;
        for (name, random, observer, threads) in [
            ("ring", false, None, 1),
            ("random", true, None, 1),
            ("ring_ramp_estimate", false, Some(ramp), 1),
            ("ring_2_threads", false, None, 2),
            ("random_2_threads", true, None, 2),
        ] {
            if crossover_only && (random || observer.is_some()) {
                continue;
            }
            let mut rng = Lcg(42);
            let g = graph(n, random, &mut rng);
            let model = VehicleModel {
                mass_kg: 1.5,
                inertia_kgm2: Matrix3::from_diagonal(&Vector3::new(0.03, 0.03, 0.05)),
                thrust_max_n: 30.0,
            };
            let mut law = FormationLaw::new(g, Gains::paper(), vec![model; n]).unwrap();
            law.set_observer(observer).unwrap();
            // The multi-core variants take their path at every N, to show where it pays.
            law.set_threads(threads).unwrap();
            law.set_parallel_min_vehicles(1);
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
                    position_age_s: None,
                })
                .collect();
            let mut states: Vec<CtrlState> =
                meas.iter().map(|m| CtrlState::engage(&m.p_m)).collect();
            let reference = ReferenceKind::PaperSinusoid;
            let mut t = 0.0;
            let id = format!("rate_step/{name}/{n}");
            assert!(
                law.active().iter().all(|&a| a),
                "{id}: not every vehicle is active at the start"
            );
            for k in 0..WARMUP_STEPS {
                if let Err(e) = law.step_rate(
                    t,
                    DT_S,
                    &Common(|s| reference.sample(s)),
                    &meas,
                    &mut states,
                ) {
                    panic!("{id}: warm-up step {k} (t = {t:.2} s) failed: {e}");
                }
                t += DT_S;
                check_vehicles(&id, &format!("after warm-up step {k}"), &law, &states);
            }
            group.throughput(Throughput::Elements(n as u64));
            group.bench_with_input(BenchmarkId::new(name, n), &n, |b, _| {
                b.iter(|| {
                    if let Err(e) = law.step_rate(
                        t,
                        DT_S,
                        &Common(|s| reference.sample(s)),
                        &meas,
                        &mut states,
                    ) {
                        panic!("{id}: step at t = {t:.2} s failed: {e}");
                    }
                    t += DT_S;
                })
            });
            check_vehicles(&id, &format!("after timing (t = {t:.0} s)"), &law, &states);
        }
    }
    group.finish();
}

criterion_group!(benches, bench_rate_step);
criterion_main!(benches);
