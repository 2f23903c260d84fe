//! The multi-core law step (`FormationLaw::set_threads`) gives the single-threaded step's results
//! to the bit: on random graphs (up to 300 vehicles, random edges and gains, some vehicles out of
//! the law), random controller states and measurements, with and without the disturbance
//! estimate, with one reference or a per-vehicle plan, every f64 of the states, of every
//! evaluation and of the flown thrusts is compared with `to_bits`, over several rate-mode steps
//! and torque-mode evaluations; so is the error of a step that fails.

use gcs::law::{
    Common, CtrlState, DisturbanceModel, Eval, FormationGraph, FormationLaw, Gains, LawError,
    Measurement, ObserverConfig, ObserverState, OutputMode, Plan, Quat, RefSample, ReferenceKind,
    VehicleModel,
};
use nalgebra::{Matrix3, UnitQuaternion, Vector3};
use proptest::prelude::*;

type V3 = Vector3<f64>;

#[path = "../law/tests/support/random_graph.rs"]
mod random_graph;
use random_graph::Lcg;

/// A random connected graph: a random spanning tree plus up to `chords` random chords, gains in
/// (0.1, 5), offsets up to 30 m horizontally and 3 m vertically.
fn graph(n: usize, chords: usize, rng: &mut Lcg) -> FormationGraph {
    random_graph::graph(n, chords, 4.9, [30.0, 30.0, 3.0], rng)
}

/// A reference of its own for every vehicle and offsets that move: the per-vehicle plan of a
/// formation change.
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
        p_m: V3::new(rng.sym(40.0), rng.sym(40.0), -10.0 + rng.sym(5.0)),
        q: Quat::from_nalgebra(&UnitQuaternion::from_euler_angles(
            rng.sym(0.4),
            rng.sym(0.4),
            rng.sym(3.1),
        )),
        omega_radps: rng.v3(1.0),
        position_age_s: if rng.next() < 0.5 {
            None
        } else {
            Some(rng.sym(0.07))
        },
    }
}

/// A controller state away from engagement, over every branch of `tanh` (near zero, moderate,
/// large, saturated).
fn state(p_m: &V3, rng: &mut Lcg) -> CtrlState {
    let scale = [0.05, 0.5, 3.0, 30.0][rng.below(4)];
    CtrlState {
        theta: rng.v3(scale),
        theta_dot: rng.v3(scale),
        psi: p_m + rng.v3(2.0),
        xi_hat: p_m + rng.v3(2.0),
        u: rng.v3(2.0),
        obs: ObserverState {
            p_hat: p_m + rng.v3(0.5),
            v_hat: rng.v3(1.0),
            d_hat: rng.v3(1.0),
            s_hat: rng.v3(0.2),
            tilt_loss_mps2: rng.sym(0.3),
        },
    }
}

fn v3_bits(v: &V3, out: &mut Vec<u64>) {
    out.extend(v.iter().map(|x| x.to_bits()));
}

/// Every f64 of a state, as bits.
fn state_bits(s: &CtrlState, out: &mut Vec<u64>) {
    for v in [
        &s.theta,
        &s.theta_dot,
        &s.psi,
        &s.xi_hat,
        &s.u,
        &s.obs.p_hat,
        &s.obs.v_hat,
        &s.obs.d_hat,
        &s.obs.s_hat,
    ] {
        v3_bits(v, out);
    }
    out.push(s.obs.tilt_loss_mps2.to_bits());
}

/// Every public f64 of an evaluation, as bits.
fn eval_bits(e: &Eval, out: &mut Vec<u64>) {
    for v in [
        &e.xi,
        &e.f,
        &e.f_dot,
        &e.d_comp,
        &e.f_cmd,
        &e.omega_d,
        &e.att.q_tilde.v,
        &e.att.omega_tilde,
        &e.att.q_bar,
        &e.beta,
        &e.omega_err,
        &e.theta_ddot,
        &e.psi_dot,
        &e.xi_tilde,
        &e.z_hat,
        &e.f_att,
        &e.phi,
        &e.u_dot,
        &e.psi1,
        &e.beta_dot,
        &e.h,
        &e.tau,
        &e.rate_sp,
        &e.q_d.v,
    ] {
        v3_bits(v, out);
    }
    let o = &e.obs_dot;
    for v in [&o.p_hat, &o.v_hat, &o.d_hat, &o.s_hat] {
        v3_bits(v, out);
    }
    out.push(o.tilt_loss_mps2.to_bits());
    out.extend(
        [e.thrust_n, e.q_d.eta, e.att.q_tilde.eta]
            .iter()
            .map(|x| x.to_bits()),
    );
    for m in [&e.xi_mat, &e.att.r_tilde, &e.psi2] {
        out.extend(m.iter().map(|x| x.to_bits()));
    }
}

/// The bits of everything the law exposes after a call: states, and for the active vehicles
/// (the only entries a call defines) the evaluations and their private parts (through `Debug`,
/// which prints an f64 so that it reads back to the same bits).
fn snapshot(law: &FormationLaw, states: &[CtrlState]) -> (Vec<u64>, Vec<String>) {
    let mut bits = Vec::new();
    let mut debug = Vec::new();
    for s in states {
        state_bits(s, &mut bits);
    }
    for (j, e) in law.evals().iter().enumerate() {
        if law.active()[j] {
            eval_bits(e, &mut bits);
            debug.push(format!("{e:?}"));
        }
    }
    bits.extend(law.flown_thrust_n().iter().map(|x| x.to_bits()));
    (bits, debug)
}

#[derive(Debug, Clone)]
struct Case {
    seed: u64,
    n: usize,
    threads: usize,
    /// 0: none, 1: constant, 2: ramp, 3: ramp with the rate feed-forward.
    observer: usize,
    per_vehicle_plan: bool,
    /// Vehicles taken out of the law, per thousand.
    inactive_permille: u32,
}

fn case() -> impl Strategy<Value = Case> {
    (
        any::<u64>(),
        prop_oneof![1usize..=8, 9usize..=300],
        2usize..=4,
        0usize..4,
        any::<bool>(),
        prop_oneof![Just(0u32), 1u32..300],
    )
        .prop_map(
            |(seed, n, threads, observer, per_vehicle_plan, inactive_permille)| Case {
                seed,
                n,
                threads,
                observer,
                per_vehicle_plan,
                inactive_permille,
            },
        )
}

fn observer(kind: usize) -> Option<ObserverConfig> {
    let ramp = ObserverConfig {
        bandwidth_radps: 6.0,
        max_mps2: 1.5,
        model: DisturbanceModel::Ramp,
        rate_feedforward: false,
    };
    match kind {
        1 => Some(ObserverConfig {
            bandwidth_radps: 3.0,
            model: DisturbanceModel::Constant,
            ..ramp
        }),
        2 => Some(ramp),
        3 => Some(ObserverConfig {
            rate_feedforward: true,
            ..ramp
        }),
        _ => None,
    }
}

/// Steps per case; a vehicle's measurement turns NaN before the step of that index, which must
/// fail the same way on both paths.
const STEPS: usize = 6;
const NAN_STEP: usize = 4;
const DT_S: f64 = 0.02;

fn step(
    law: &mut FormationLaw,
    per_vehicle_plan: bool,
    t_s: f64,
    meas: &[Measurement],
    states: &mut [CtrlState],
) -> Result<(), LawError> {
    if per_vehicle_plan {
        law.step_rate(t_s, DT_S, &PerVehicle, meas, states)
    } else {
        let k = ReferenceKind::PaperSinusoid;
        law.step_rate(t_s, DT_S, &Common(|s| k.sample(s)), meas, states)
    }
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(64))]

    #[test]
    fn the_multi_core_step_equals_the_single_threaded_step_bit_for_bit(c in case()) {
        let mut rng = Lcg(c.seed);
        let g = graph(c.n, c.n + rng.below(2 * c.n + 1), &mut rng);
        let models: Vec<VehicleModel> = (0..c.n)
            .map(|_| VehicleModel {
                mass_kg: 0.8 + 2.0 * rng.next(),
                inertia_kgm2: Matrix3::from_diagonal(&V3::new(0.03, 0.03, 0.05)),
                thrust_max_n: 30.0,
            })
            .collect();
        let mut single = FormationLaw::new(g, Gains::paper(), models).unwrap();
        single.set_observer(observer(c.observer)).unwrap();
        for j in 0..c.n {
            if rng.next() * 1000.0 < c.inactive_permille as f64 {
                single.set_active(j, false);
            }
        }
        let mut multi = single.clone();
        multi.set_threads(c.threads).unwrap();
        // Every N takes the multi-core path here, the smallest included.
        multi.set_parallel_min_vehicles(1);
        prop_assert_eq!(multi.threads(), c.threads);
        prop_assert_eq!(single.threads(), 1);

        let mut meas: Vec<Measurement> = (0..c.n).map(|_| measurement(&mut rng)).collect();
        let mut states: Vec<CtrlState> = meas.iter().map(|m| state(&m.p_m, &mut rng)).collect();
        let mut states_multi = states.clone();
        let nan_vehicle = rng.below(c.n);
        let mut t_s = rng.sym(100.0);
        for k in 0..STEPS {
            for m in meas.iter_mut() {
                m.p_m += rng.v3(0.1);
                m.omega_radps = rng.v3(1.0);
            }
            if k == NAN_STEP {
                meas[nan_vehicle].p_m.y = f64::NAN;
            }
            let r1 = step(&mut single, c.per_vehicle_plan, t_s, &meas, &mut states);
            let r2 = step(&mut multi, c.per_vehicle_plan, t_s, &meas, &mut states_multi);
            // Through Debug, which tells the NaN an error may carry from a number.
            prop_assert_eq!(format!("{r1:?}"), format!("{r2:?}"), "step {}", k);
            if let Err(LawError::Extraction { vehicle, .. } | LawError::NonFinite { vehicle }) = r1 {
                single.set_active(vehicle, false);
                multi.set_active(vehicle, false);
                meas[nan_vehicle].p_m.y = 0.0;
            }
            let (b1, d1) = snapshot(&single, &states);
            let (b2, d2) = snapshot(&multi, &states_multi);
            if r1.is_ok() {
                prop_assert!(b1 == b2, "step {}: the bits differ", k);
                prop_assert_eq!(d1, d2, "step {}", k);
            } else {
                // After a failed step only the states (unchanged) are defined.
                let n_state = states.len() * 28;
                prop_assert!(b1[..n_state] == b2[..n_state], "step {}: states differ", k);
            }
            if c.observer == 0 {
                let r = ReferenceKind::PaperSinusoid.sample(t_s);
                let e1 = single.evaluate(OutputMode::Torque, &r, &meas, &states);
                let e2 = multi.evaluate(OutputMode::Torque, &r, &meas, &states_multi);
                prop_assert_eq!(
                    format!("{e1:?}"),
                    format!("{e2:?}"),
                    "torque evaluation after step {}",
                    k
                );
                if e1.is_ok() {
                    let (b1, d1) = snapshot(&single, &states);
                    let (b2, d2) = snapshot(&multi, &states_multi);
                    prop_assert!(b1 == b2, "torque evaluation after step {}: bits differ", k);
                    prop_assert_eq!(d1, d2);
                }
            }
            t_s += DT_S;
        }
    }
}

#[test]
fn zero_threads_is_refused_and_one_is_the_single_threaded_path() {
    let names = vec!["a".to_string()];
    let g = FormationGraph::new(names, vec![V3::zeros()], vec![]).unwrap();
    let model = VehicleModel {
        mass_kg: 1.5,
        inertia_kgm2: Matrix3::identity(),
        thrust_max_n: 30.0,
    };
    let mut law = FormationLaw::new(g, Gains::paper(), vec![model]).unwrap();
    let err = law.set_threads(0).unwrap_err();
    assert!(matches!(err, LawError::Threads(_)), "{err}");
    assert_eq!(law.threads(), 1);
    law.set_threads(3).unwrap();
    assert_eq!(law.threads(), 3);
    law.set_threads(1).unwrap();
    assert_eq!(law.threads(), 1);
}
