//! The per-vehicle step of the decentralised mode (`FormationLaw::begin_vehicle_step` /
//! `advance_vehicle_step`) gives each vehicle the formation step's results to the bit when it
//! gets its neighbours' `ξ` at each of the five exchanges: on random graphs, states and
//! measurements, with and without the disturbance estimate, with a per-vehicle plan, every f64
//! of the new states and of the setpoints' evaluation is compared with `to_bits` over several
//! steps after a first evaluation (`evaluate_vehicle`, one exchange), each vehicle stepped by a
//! law of its own that sees no other vehicle's entries. A
//! neighbour missing at every exchange gives what the formation step gives with that neighbour
//! out of the law.

use gcs_law::{
    CtrlState, DisturbanceModel, FormationGraph, FormationLaw, Gains, Measurement, ObserverConfig,
    ObserverState, OutputMode, Plan, Quat, RefSample, ReferenceKind, VehicleModel,
    VEHICLE_STEP_EXCHANGES,
};
use nalgebra::{Matrix3, UnitQuaternion, Vector3};

type V3 = Vector3<f64>;

#[path = "support/random_graph.rs"]
mod random_graph;
use random_graph::Lcg;

/// Weights in (0.1, 2.1), offsets within 5 m.
fn graph(n: usize, chords: usize, rng: &mut Lcg) -> FormationGraph {
    random_graph::graph(n, chords, 2.0, [5.0; 3], rng)
}

/// Every vehicle its own reference and moving offsets (a formation change under way).
struct PerVehicle;
impl Plan for PerVehicle {
    fn sample_into(&self, t_s: f64, refs: &mut [RefSample], offsets: &mut [V3]) {
        for (j, (r, o)) in refs.iter_mut().zip(offsets.iter_mut()).enumerate() {
            *r = ReferenceKind::PaperSinusoid.sample(t_s + 0.37 * j as f64);
            *o += V3::new((0.3 * t_s).sin(), 0.01 * j as f64 * t_s, 0.0);
        }
    }
}

fn measurement(rng: &mut Lcg) -> Measurement {
    Measurement {
        p_m: V3::new(rng.sym(10.0), rng.sym(10.0), -10.0 + rng.sym(2.0)),
        q: Quat::from_nalgebra(&UnitQuaternion::from_euler_angles(
            rng.sym(0.3),
            rng.sym(0.3),
            rng.sym(3.1),
        )),
        omega_radps: rng.v3(0.5),
        position_age_s: Some(rng.sym(0.03)),
    }
}

fn state(p_m: &V3, rng: &mut Lcg) -> CtrlState {
    CtrlState {
        theta: rng.v3(0.5),
        theta_dot: rng.v3(0.5),
        psi: p_m + rng.v3(1.0),
        xi_hat: p_m + rng.v3(1.0),
        u: rng.v3(1.0),
        obs: ObserverState {
            p_hat: p_m + rng.v3(0.2),
            v_hat: rng.v3(0.5),
            d_hat: rng.v3(0.5),
            s_hat: rng.v3(0.1),
            tilt_loss_mps2: rng.sym(0.1),
        },
    }
}

fn law(graph: FormationGraph, observer: bool) -> FormationLaw {
    let n = graph.len();
    let model = VehicleModel {
        mass_kg: 1.5,
        inertia_kgm2: Matrix3::from_diagonal(&V3::new(0.03, 0.03, 0.05)),
        thrust_max_n: 40.0,
    };
    let mut law = FormationLaw::new(graph, Gains::paper(), vec![model; n]).unwrap();
    if observer {
        let o = ObserverConfig {
            bandwidth_radps: 6.0,
            max_mps2: 1.5,
            model: DisturbanceModel::Ramp,
            rate_feedforward: true,
        };
        law.set_observer(Some(o)).unwrap();
    }
    law
}

/// Every f64 of a state and of the evaluation parts a setpoint is made of, as bits (the
/// evaluation through `Debug`, which prints an f64 so that it reads back to the same bits).
fn bits(s: &CtrlState, e: &gcs_law::Eval) -> String {
    format!("{s:?} {e:?}")
}

/// Steps the vehicles `stepped`, each by its own law, in lockstep: each exchange, every
/// vehicle's outgoing `ξ` is handed to its neighbours (unless `missing(j, k)`: `k`'s never
/// reaches `j`). `meas[j]` and `states[j]` are vehicle `j`'s own arrays, in which only entry `j`
/// is meaningful.
fn step_per_vehicle(
    laws: &mut [FormationLaw],
    stepped: &[usize],
    t_s: f64,
    dt_s: f64,
    meas: &[Vec<Measurement>],
    states: &mut [Vec<CtrlState>],
    missing: &impl Fn(usize, usize) -> bool,
) {
    let n = laws.len();
    let mut steps = Vec::new();
    let mut out = vec![V3::from_element(f64::NAN); n];
    for &j in stepped {
        let (step, xi) = laws[j]
            .begin_vehicle_step(j, t_s, dt_s, &PerVehicle, &meas[j], &states[j])
            .unwrap();
        steps.push(step);
        out[j] = xi;
    }
    for exchange in 0..VEHICLE_STEP_EXCHANGES {
        let mut next = out.clone();
        for (step, &j) in steps.iter_mut().zip(stepped) {
            let nb: Vec<Option<V3>> = laws[j]
                .graph()
                .neighbours(j)
                .iter()
                .map(|&(k, _)| (!missing(j, k)).then_some(out[k]))
                .collect();
            let r = laws[j]
                .advance_vehicle_step(step, &meas[j], &mut states[j], &nb)
                .unwrap();
            assert_eq!(r.is_none(), exchange + 1 == VEHICLE_STEP_EXCHANGES);
            if let Some(xi) = r {
                next[j] = xi;
            }
        }
        out = next;
    }
}

/// One case: `n` vehicles, a few steps at 50 Hz, the measurements moved between steps as a
/// plant would move them. `out_of_law`: a vehicle the formation step has out of the law and
/// whose `ξ` never reaches the per-vehicle steps (nor is it stepped).
fn compare(seed: u64, n: usize, chords: usize, observer: bool, out_of_law: Option<usize>) {
    let mut rng = Lcg(seed);
    let g = graph(n, chords, &mut rng);
    let mut central = law(g.clone(), observer);
    if let Some(k) = out_of_law {
        central.set_active(k, false);
    }
    let mut meas: Vec<Measurement> = (0..n).map(|_| measurement(&mut rng)).collect();
    let mut states: Vec<CtrlState> = meas.iter().map(|m| state(&m.p_m, &mut rng)).collect();
    let stepped: Vec<usize> = (0..n).filter(|&j| Some(j) != out_of_law).collect();
    let mut laws: Vec<FormationLaw> = (0..n).map(|_| law(g.clone(), observer)).collect();
    // Each vehicle's law sees its own entries only: the others hold garbage.
    let garbage_state = state(&V3::new(1e3, -1e3, 1e3), &mut Lcg(7));
    let garbage_meas = measurement(&mut Lcg(99));
    let mut own: Vec<Vec<CtrlState>> = (0..n)
        .map(|j| {
            let mut v = vec![garbage_state; n];
            v[j] = states[j];
            v
        })
        .collect();
    let missing = |_j: usize, k: usize| Some(k) == out_of_law;
    let dt_s = 0.02;
    // The first setpoints, as at engagement: one evaluation, one exchange of ξ = p − θ.
    central
        .evaluate_plan(OutputMode::Rate, 2.98, &PerVehicle, &meas, &states)
        .unwrap();
    for &j in &stepped {
        let mut mj = vec![garbage_meas; n];
        mj[j] = meas[j];
        let nb: Vec<Option<V3>> = g
            .neighbours(j)
            .iter()
            .map(|&(k, _)| (!missing(j, k)).then(|| meas[k].p_m - states[k].theta))
            .collect();
        laws[j]
            .evaluate_vehicle(j, 2.98, &PerVehicle, &mj, &own[j], &nb)
            .unwrap();
        assert_eq!(
            bits(&own[j][j], &laws[j].evals()[j]),
            bits(&states[j], &central.evals()[j]),
            "seed {seed}, first evaluation, vehicle {j}"
        );
    }
    for step in 0..6 {
        let t_s = 3.0 + step as f64 * dt_s;
        central
            .step_rate(t_s, dt_s, &PerVehicle, &meas, &mut states)
            .unwrap();
        let own_meas: Vec<Vec<Measurement>> = (0..n)
            .map(|j| {
                let mut m = vec![garbage_meas; n];
                m[j] = meas[j];
                m
            })
            .collect();
        step_per_vehicle(
            &mut laws, &stepped, t_s, dt_s, &own_meas, &mut own, &missing,
        );
        for &j in &stepped {
            assert_eq!(
                bits(&own[j][j], &laws[j].evals()[j]),
                bits(&states[j], &central.evals()[j]),
                "seed {seed}, step {step}, vehicle {j}"
            );
        }
        for (m, e) in meas.iter_mut().zip(central.evals()) {
            m.p_m += V3::new(0.01, -0.02, 0.005) + e.f * 1e-4;
            m.omega_radps = e.rate_sp;
        }
    }
}

#[test]
fn per_vehicle_steps_equal_the_formation_step_to_the_bit() {
    for seed in 1..=12 {
        let n = [4, 7, 20][seed as usize % 3];
        compare(seed, n, n, seed % 2 == 0, None);
    }
}

#[test]
fn a_neighbour_never_heard_is_a_neighbour_out_of_the_law() {
    for seed in 20..=27 {
        compare(seed, 6, 4, seed % 2 == 0, Some(seed as usize % 6));
    }
}

#[test]
fn a_step_refuses_a_wrong_neighbour_count_and_a_vehicle_out_of_the_law() {
    let mut rng = Lcg(5);
    let g = graph(4, 2, &mut rng);
    let mut law = law(g, false);
    let meas: Vec<Measurement> = (0..4).map(|_| measurement(&mut rng)).collect();
    let mut states: Vec<CtrlState> = meas.iter().map(|m| state(&m.p_m, &mut rng)).collect();
    let (mut step, _) = law
        .begin_vehicle_step(0, 0.0, 0.02, &PerVehicle, &meas, &states)
        .unwrap();
    let degree = law.graph().neighbours(0).len();
    let wrong = vec![Some(V3::zeros()); degree + 1];
    let before = states.clone();
    assert!(law
        .advance_vehicle_step(&mut step, &meas, &mut states, &wrong)
        .is_err());
    assert_eq!(states, before);
    assert_eq!(step.remaining_exchanges(), VEHICLE_STEP_EXCHANGES);
    law.set_active(2, false);
    assert!(law
        .begin_vehicle_step(2, 0.0, 0.02, &PerVehicle, &meas, &states)
        .is_err());
}
