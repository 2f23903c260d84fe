//! The stability check of `gcs::law::stability` against what it stands for: the linearisation of
//! the whole formation's loop (the loop of gcs/tests/disturbance_linear.rs, in still air) has
//! exactly the union of the check's per-coupling spectra; and in lockstep flights against
//! vehicle-sim, couplings and gains on either side of the onsets the linearisation predicts
//! converge and diverge as predicted, while the check with its margin refuses before the onset.

mod support;

use gcs::law::stability::{self, Bound, Parameter, PlantModel};
use gcs::law::{
    Common, CtrlState, DisturbanceModel, Edge, FormationGraph, FormationLaw, Gains, Measurement,
    ObserverConfig, Quat, RefSample, VehicleModel,
};
use gcs::service::Config;
use nalgebra::{Complex, DMatrix, DVector, Matrix3, UnitQuaternion, Vector3};

type V3 = Vector3<f64>;

const N: usize = 4;
const SUB_S: f64 = 0.002;
const MASS_KG: f64 = 1.0;
const DRAG_PER_S: f64 = 1.0;
const RATE_TAU_S: f64 = 0.05;
const MOTOR_TAU_S: f64 = 0.05;
const G: f64 = 9.8;

/// gcs/tests/disturbance_linear.rs's plant in the check's terms: a first-order rate loop of
/// 50 ms (`P` = 20 /s, no torque lag), a 50 ms thrust lag, 1 /s of drag, the setpoint flown a
/// tick after the measurement it was made from, which the law takes as held from the step's
/// start (an age of one tick at the step's end).
fn disturbance_linear_plant() -> PlantModel {
    PlantModel {
        rate_p_per_s: [1.0 / RATE_TAU_S; 3],
        rate_i_per_s2: [0.0; 3],
        rate_d: [0.0; 3],
        torque_tau_s: 0.0,
        thrust_tau_s: MOTOR_TAU_S,
        drag_per_s: DRAG_PER_S,
        angular_drag_per_s: [0.0; 3],
        measurement_age_ticks: 1.0,
        setpoint_delay_ticks: 1.0,
        sub_step_s: SUB_S,
    }
}

#[derive(Clone, Copy)]
struct Body {
    p: V3,
    v: V3,
    q: UnitQuaternion<f64>,
    w: V3,
    thrust_n: f64,
}

/// The formation's loop as disturbance_linear.rs flies it, in still air, and with the thrust the
/// law remembers handed over with the state (see `tick`).
#[derive(Clone)]
struct Loop {
    bodies: Vec<Body>,
    ctrl: Vec<CtrlState>,
    held: Vec<(V3, f64)>,
}

fn table_i_graph(k: f64) -> FormationGraph {
    let names = (1..=N).map(|i| format!("uav{i}")).collect();
    let offsets = vec![
        V3::new(2.0, 2.0, 0.0),
        V3::new(-2.0, 2.0, 0.0),
        V3::new(-2.0, -2.0, 0.0),
        V3::new(2.0, -2.0, 0.0),
    ];
    let edges = [(0, 1), (0, 2), (1, 2), (1, 3)]
        .iter()
        .map(|&(a, b)| Edge { a, b, k })
        .collect();
    FormationGraph::new(names, offsets, edges).unwrap()
}

fn sih_model() -> VehicleModel {
    VehicleModel {
        mass_kg: MASS_KG,
        inertia_kgm2: Matrix3::from_diagonal(&V3::new(0.025, 0.025, 0.03)),
        thrust_max_n: 20.0,
    }
}

fn formation_law(observer: Option<ObserverConfig>) -> FormationLaw {
    let mut l =
        FormationLaw::new(table_i_graph(3.0), Gains::paper(), vec![sih_model(); N]).unwrap();
    l.set_observer(observer).unwrap();
    l
}

/// One tick: the law steps on the measurements taken at the tick's start, the plant flies the
/// setpoints held from the last tick. The thrust the law's disturbance estimate takes as flown is
/// the held one: the law remembers the thrust it sent last, which for a state replayed out of
/// turn (each column of the Jacobian) is not that state's, so it is handed over.
fn tick(law: &mut FormationLaw, s: &Loop, tick_s: f64) -> Loop {
    let meas: Vec<Measurement> = s
        .bodies
        .iter()
        .map(|x| Measurement {
            p_m: x.p,
            q: Quat::from_nalgebra(&x.q),
            omega_radps: x.w,
            position_age_s: None,
        })
        .collect();
    for (j, (_, t)) in s.held.iter().enumerate() {
        law.set_flown_thrust_n(j, *t);
    }
    let mut ctrl = s.ctrl.clone();
    let hold = Common(|_| RefSample::default());
    law.step_rate(0.0, tick_s, &hold, &meas, &mut ctrl).unwrap();
    let held = law
        .evals()
        .iter()
        .map(|e| (e.rate_sp, e.thrust_n.clamp(0.0, 20.0)))
        .collect();
    let sub = (tick_s / SUB_S).round() as usize;
    let h = tick_s / sub as f64;
    let bodies = s
        .bodies
        .iter()
        .zip(&s.held)
        .map(|(b, &(w_c, t_c))| {
            let mut b = *b;
            for _ in 0..sub {
                b.w += (w_c - b.w) * (h / RATE_TAU_S);
                b.thrust_n += (t_c - b.thrust_n) * (h / MOTOR_TAU_S);
                let acc = V3::new(0.0, 0.0, G)
                    - b.q * V3::new(0.0, 0.0, b.thrust_n / MASS_KG)
                    - b.v * DRAG_PER_S;
                b.v += acc * h;
                b.p += b.v * h;
                b.q *= UnitQuaternion::from_scaled_axis(b.w * h);
            }
            b
        })
        .collect();
    Loop { bodies, ctrl, held }
}

/// The state as a vector around `eq` (attitudes as rotation vectors relative to `eq`'s); the
/// observer's states only when it is on (else they are constants, modes at 1 nothing sees), `ŝ`
/// only with the ramp model.
fn flatten(s: &Loop, eq: &Loop, obs: Option<DisturbanceModel>) -> DVector<f64> {
    let mut x = Vec::new();
    for (b, e) in s.bodies.iter().zip(&eq.bodies) {
        x.extend(b.p.iter());
        x.extend(b.v.iter());
        x.extend((e.q.inverse() * b.q).scaled_axis().iter());
        x.extend(b.w.iter());
        x.push(b.thrust_n);
    }
    for c in &s.ctrl {
        for v in [c.theta, c.theta_dot, c.psi, c.xi_hat, c.u] {
            x.extend(v.iter());
        }
        if let Some(m) = obs {
            for v in [c.obs.p_hat, c.obs.v_hat, c.obs.d_hat] {
                x.extend(v.iter());
            }
            x.push(c.obs.tilt_loss_mps2);
            if m == DisturbanceModel::Ramp {
                x.extend(c.obs.s_hat.iter());
            }
        }
    }
    for (w, t) in &s.held {
        x.extend(w.iter());
        x.push(*t);
    }
    DVector::from_vec(x)
}

fn unflatten(x: &DVector<f64>, eq: &Loop, obs: Option<DisturbanceModel>) -> Loop {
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
        i += 13;
    }
    let mut ctrl = Vec::with_capacity(N);
    for e in &eq.ctrl {
        let mut c = *e;
        for slot in [
            &mut c.theta,
            &mut c.theta_dot,
            &mut c.psi,
            &mut c.xi_hat,
            &mut c.u,
        ] {
            *slot = v3(i);
            i += 3;
        }
        if let Some(m) = obs {
            for slot in [&mut c.obs.p_hat, &mut c.obs.v_hat, &mut c.obs.d_hat] {
                *slot = v3(i);
                i += 3;
            }
            c.obs.tilt_loss_mps2 = x[i];
            i += 1;
            if m == DisturbanceModel::Ramp {
                c.obs.s_hat = v3(i);
                i += 3;
            }
        }
        ctrl.push(c);
    }
    let mut held = Vec::with_capacity(N);
    for _ in 0..N {
        held.push((v3(i), x[i + 3]));
        i += 4;
    }
    Loop { bodies, ctrl, held }
}

/// Flies from near the formation until settled (200 s, as disturbance_linear.rs).
fn converged(law: &mut FormationLaw, tick_s: f64) -> Loop {
    let p0 = [
        V3::new(2.3, 1.8, -10.0),
        V3::new(-1.9, 2.2, -10.2),
        V3::new(-2.1, -1.7, -9.9),
        V3::new(1.8, -2.3, -10.1),
    ];
    let mut s = Loop {
        bodies: p0
            .iter()
            .map(|p| Body {
                p: *p,
                v: V3::zeros(),
                q: UnitQuaternion::identity(),
                w: V3::zeros(),
                thrust_n: MASS_KG * G,
            })
            .collect(),
        ctrl: p0.iter().map(CtrlState::engage).collect(),
        held: vec![(V3::zeros(), MASS_KG * G); N],
    };
    for _ in 0..(200.0 / tick_s) as usize {
        s = tick(law, &s, tick_s);
    }
    s
}

/// Every eigenvalue of the whole formation's one-tick map about its converged state.
fn formation_spectrum(observer: Option<ObserverConfig>, rate_hz: f64) -> Vec<Complex<f64>> {
    let mut l = formation_law(observer);
    let obs = observer.map(|o| o.model);
    let tick_s = 1.0 / rate_hz;
    let eq = converged(&mut l, tick_s);
    let x0 = flatten(&eq, &eq, obs);
    let dim = x0.len();
    let mut jac = DMatrix::<f64>::zeros(dim, dim);
    for i in 0..dim {
        let eps = 1e-6 * (1.0 + x0[i].abs());
        let (mut xp, mut xm) = (x0.clone(), x0.clone());
        xp[i] += eps;
        xm[i] -= eps;
        let fp = flatten(&tick(&mut l, &unflatten(&xp, &eq, obs), tick_s), &eq, obs);
        let fm = flatten(&tick(&mut l, &unflatten(&xm, &eq, obs), tick_s), &eq, obs);
        jac.set_column(i, &((fp - fm) / (2.0 * eps)));
    }
    let schur = nalgebra::linalg::Schur::try_new(jac, 1e-12, 100_000).expect("Schur converges");
    schur.complex_eigenvalues().iter().copied().collect()
}

/// The largest distance from an eigenvalue of `a` to its partner in `b`, pairing each with the
/// nearest one not yet taken (the sets must have the same size).
fn spectra_distance(a: &[Complex<f64>], b: &[Complex<f64>]) -> f64 {
    assert_eq!(a.len(), b.len(), "as many eigenvalues on both sides");
    let mut a = a.to_vec();
    a.sort_by(|x, y| y.norm().total_cmp(&x.norm()));
    let mut taken = vec![false; b.len()];
    let mut worst: f64 = 0.0;
    for z in &a {
        let (i, d) = b
            .iter()
            .enumerate()
            .filter(|(i, _)| !taken[*i])
            .map(|(i, w)| (i, (z - w).norm()))
            .min_by(|x, y| x.1.total_cmp(&y.1))
            .unwrap();
        taken[i] = true;
        worst = worst.max(d);
    }
    worst
}

/// For Table I's four vehicles and graph (Laplacian eigenvalues 0, 3, 9 and 12), the spectrum of
/// the whole formation's loop is the union of the check's single-vehicle spectra at those
/// couplings, plus the three translations at 1: without the estimate, with the constant model and
/// with the ramp model at 50 Hz, and with the ramp model at 100 Hz.
#[test]
fn the_formation_spectrum_is_the_union_of_the_per_coupling_spectra() {
    let spec = stability::laplacian_spectrum(&table_i_graph(3.0));
    let mus = spec.eigenvalues.expect("exact for four vehicles");
    for (m, want) in mus.iter().zip([0.0, 3.0, 9.0, 12.0]) {
        assert!((m - want).abs() < 1e-12, "Laplacian eigenvalues {mus:?}");
    }
    let constant = ObserverConfig {
        bandwidth_radps: 3.0,
        max_mps2: 2.5,
        model: DisturbanceModel::Constant,
        rate_feedforward: false,
    };
    let ramp = ObserverConfig {
        bandwidth_radps: 9.0,
        model: DisturbanceModel::Ramp,
        ..constant
    };
    let plant = disturbance_linear_plant();
    for (observer, rate_hz) in [
        (None, 50.0),
        (Some(constant), 50.0),
        (Some(ramp), 50.0),
        (Some(ramp), 100.0),
    ] {
        let full = formation_spectrum(observer, rate_hz);
        let mut union = vec![Complex::new(1.0, 0.0); 3];
        for &mu in &mus {
            let mu = if mu.abs() < 1e-9 { 0.0 } else { mu };
            union.extend(
                stability::modal_spectrum(
                    &Gains::paper(),
                    &sih_model(),
                    observer.as_ref(),
                    &plant,
                    rate_hz,
                    mu,
                )
                .unwrap(),
            );
        }
        let d = spectra_distance(&full, &union);
        let rho = full.iter().map(|z| z.norm()).fold(0.0, f64::max);
        eprintln!(
            "{:?} at {rate_hz} Hz: {} eigenvalues, largest |z| {rho:.6}, farthest pair {d:.2e}",
            observer.map(|o| o.model),
            full.len()
        );
        assert!(
            d < 1e-6,
            "{observer:?} at {rate_hz} Hz: spectra differ by {d}"
        );
    }
}

/// vehicle-sim's plant for `spec` in the check's terms (its rate loop, motor lag and drags), the
/// sample `age_ticks` old when the law steps and the new setpoint flown `delay_ticks` after the
/// sample. In lockstep, with the telemetry at the control rate, a sample is on average half a
/// tick old and a setpoint reaches the vehicle one physics step (4 ms at 250 Hz) after the tick.
fn sim_plant(spec: &vehicle_sim::VehicleSpec, age_ticks: f64, delay_ticks: f64) -> PlantModel {
    let a = &spec.airframe;
    let g = &spec.rate_gains;
    let inertia = a.params.inertia_kgm2.diagonal();
    PlantModel {
        rate_p_per_s: g.p.into(),
        rate_i_per_s2: g.i.into(),
        rate_d: g.d.into(),
        torque_tau_s: a.motor_tau_s,
        thrust_tau_s: a.motor_tau_s,
        drag_per_s: a.drag_n_per_mps / a.params.mass_kg,
        angular_drag_per_s: (inertia.map(|i| a.angular_drag_nm_per_radps / i)).into(),
        measurement_age_ticks: age_ticks,
        setpoint_delay_ticks: delay_ticks,
        sub_step_s: SUB_S,
    }
}

fn radius(z: &[Complex<f64>]) -> f64 {
    z.iter().map(|z| z.norm()).fold(0.0, f64::max)
}

/// Where the linearisation with `plant` first goes unstable as `value` grows from `from` by
/// 1 % steps, `stable(value)` saying whether it is stable there.
fn onset(from: f64, mut stable: impl FnMut(f64) -> bool) -> f64 {
    let mut v = from;
    assert!(stable(v), "stable at the start of the scan, {from}");
    while stable(v * 1.01) {
        v *= 1.01;
        assert!(v < 1e4 * from, "no onset");
    }
    v * 1.005
}

fn with_uniform_edges(cfg: &mut Config, k: f64) {
    let edges = cfg.graph.edges().iter().map(|e| Edge { k, ..*e }).collect();
    cfg.graph = FormationGraph::new(
        cfg.graph.names().to_vec(),
        cfg.graph.offsets().to_vec(),
        edges,
    )
    .unwrap();
}

/// config/demo.toml (Table I, 50 Hz) against the paper airframe with every edge at `k`, from
/// Table I's initial positions, kicked at law time 10 s by a 1 m jump of uav2's position
/// estimate for 0.5 s (the service engages with each vehicle's error in `θ`, docs/design.md §8,
/// so the start alone barely excites the formation modes): the worst formation error over law
/// time 30-60 s. A stable formation is back on the reference's floor by then; an unstable mode
/// grows from the kick until the thrust and rate limits cut it short, into an oscillation that
/// does not decay.
fn fly_paper_square(k: f64) -> f64 {
    let mut cfg = support::demo_config_ephemeral();
    with_uniform_edges(&mut cfg, k);
    let mut sim = vehicle_sim::SimConfig::paper(N).unwrap();
    sim.ready_delay_s = 0.2;
    let mut f = support::lockstep::LockstepFlight::new(cfg, sim);
    f.engage(5.0);
    f.run_until(10.0, |_| {});
    f.downlink.position_jump_m[1] = nalgebra::Vector3::new(1.0, 0.0, 0.0);
    f.run_until(10.5, |_| {});
    f.downlink.position_jump_m[1] = nalgebra::Vector3::zeros();
    let mut worst: f64 = 0.0;
    f.run_until(60.0, |f| {
        if f.t_law_s().unwrap() > 30.0 {
            worst = worst.max(f.formation_error_m());
        }
    });
    worst
}

/// With Table I's gains at 50 Hz the formation modes of Table I's graph (couplings k, 3k and 4k
/// for every edge at k) go unstable where the linearisation with the paper airframe's own plant
/// says (k ≈ 16): 15 % below, a kicked flight settles back; 15 % above, the kick grows into an
/// oscillation the saturations bound. The service's check,
/// with its own plant (PX4 SIH's, slower) and margin, accepts a third of that, and what it
/// accepts flies.
#[test]
fn edge_weights_settle_below_the_predicted_onset_and_oscillate_above_it() {
    let cfg = support::demo_config_ephemeral();
    let spec = &vehicle_sim::SimConfig::paper(N).unwrap().vehicles[0];
    let plant = sim_plant(spec, 0.5, 0.7);
    let models = cfg.models();
    let k_on = onset(3.0, |k| {
        [k, 3.0 * k, 4.0 * k].iter().all(|&mu| {
            let z =
                stability::modal_spectrum(&cfg.gains, &models[0], None, &plant, 50.0, mu).unwrap();
            radius(&z) < 1.0
        })
    });
    eprintln!("predicted onset for the paper airframe: every edge at k = {k_on:.2}");
    assert!((12.0..20.0).contains(&k_on), "onset at k = {k_on}");
    let inside = fly_paper_square(0.85 * k_on);
    let outside = fly_paper_square(1.15 * k_on);
    eprintln!(
        "k = {:.2}: worst formation error 30-60 s {inside:.4} m; k = {:.2}: {outside:.3} m",
        0.85 * k_on,
        1.15 * k_on
    );
    assert!(
        inside < 0.05,
        "below the onset the square holds: {inside} m"
    );
    // Above, the kick grows into an oscillation several times the stable flight's floor (about
    // 0.1 m against 0.017 m when measured); it is bounded by the saturations, not by decay.
    assert!(
        outside > 4.0 * inside,
        "above the onset the kick does not die out: {outside} m against {inside} m below"
    );

    // The check: every edge scaled together, the bound it names passes and 2 % more does not.
    let mut strong = cfg.clone();
    with_uniform_edges(&mut strong, 1.15 * k_on);
    let e = stability::check(&strong.gains, &strong.graph, &models, None, 50.0).unwrap_err();
    eprintln!("{e}");
    let Some(Bound::AtMost(k_max)) = e.bound else {
        panic!("a largest value: {e}")
    };
    assert_eq!(e.parameter, Parameter::AllEdges, "{e}");
    assert!(
        k_max < 0.85 * k_on,
        "the check is stricter than the onset: {k_max}"
    );
    let text = e.to_string();
    assert!(text.contains("50 Hz") && text.contains("k"), "{text}");
    let mut at = cfg.clone();
    with_uniform_edges(&mut at, k_max);
    stability::check(&at.gains, &at.graph, &models, None, 50.0).expect("the bound passes");
    with_uniform_edges(&mut at, 1.02 * k_max);
    stability::check(&at.gains, &at.graph, &models, None, 50.0).expect_err("2 % above fails");
    let accepted = fly_paper_square(k_max);
    assert!(
        accepted < 0.05,
        "what the check accepts flies: {accepted} m"
    );
    // One edge changed by a request is named as such.
    let mut one = cfg.clone();
    let edges = one
        .graph
        .edges()
        .iter()
        .map(|e| {
            if e.a == 1 && e.b == 2 {
                Edge { k: 1e6, ..*e }
            } else {
                *e
            }
        })
        .collect();
    one.graph = FormationGraph::new(
        one.graph.names().to_vec(),
        one.graph.offsets().to_vec(),
        edges,
    )
    .unwrap();
    let changed = Parameter::changed(
        (&cfg.gains, &cfg.graph, None),
        (&one.gains, &one.graph, None),
    );
    assert_eq!(
        changed,
        vec![Parameter::Edge {
            a: "uav2".into(),
            b: "uav3".into()
        }]
    );
    let e =
        stability::check_change(&one.gains, &one.graph, &models, None, 50.0, &changed).unwrap_err();
    eprintln!("{e}");
    let text = e.to_string();
    assert!(
        text.contains("edge uav2-uav3") && text.contains("1000000") && text.contains("50 Hz"),
        "{text}"
    );
    let Some(Bound::AtMost(k_edge)) = e.bound else {
        panic!("a largest value: {e}")
    };
    assert!(k_edge > 3.0 && k_edge < 1.15 * k_on, "{e}");
    let edges = one
        .graph
        .edges()
        .iter()
        .map(|e| {
            if e.a == 1 && e.b == 2 {
                Edge { k: k_edge, ..*e }
            } else {
                *e
            }
        })
        .collect();
    let at_bound = FormationGraph::new(
        one.graph.names().to_vec(),
        one.graph.offsets().to_vec(),
        edges,
    )
    .unwrap();
    stability::check(&one.gains, &at_bound, &models, None, 50.0).expect("that edge's bound passes");
}

const PX4_SITL: &str = include_str!("../../config/px4-sitl.toml");

/// config/px4-sitl.toml's formation at `rate_hz` without the estimate, with `k_beta`, against
/// the px4-sih airframe hovering: the largest yaw rate over law time 50-60 s.
fn fly_sih_yaw(rate_hz: f64, k_beta: f64) -> f64 {
    let mut cfg = Config::parse(PX4_SITL).unwrap();
    cfg.rate_hz = rate_hz;
    cfg.telemetry_rate_hz = rate_hz;
    cfg.observer = None;
    cfg.gains.k_beta = k_beta;
    let mut f = support::lockstep::LockstepFlight::new(cfg, support::lockstep::px4_sih_hover(N));
    f.engage(5.0);
    let mut yaw_rate: f64 = 0.0;
    f.run_until(60.0, |f| {
        if f.t_law_s().unwrap() > 50.0 {
            for v in f.truth() {
                yaw_rate = yaw_rate.max(v.w_frd_radps.z.abs());
            }
        }
    });
    yaw_rate
}

/// PX4 SIH's yaw rate loop is slow (`MC_YAWRATE_P` 0.2 makes 2.7 /s), and `k_β` of (27) closes
/// the yaw attitude through it: at 25 Hz the linearisation with the px4-sih airframe's plant puts
/// the onset near 23; 15 % below it the vehicles hold their heading, 15 % above they oscillate in
/// yaw. The check refuses Table I's `k_β` = 20 at 25 Hz and names 25 Hz and the bound.
#[test]
fn the_yaw_loop_of_sih_goes_unstable_in_k_beta_where_predicted_and_the_check_refuses_before() {
    let cfg = Config::parse(PX4_SITL).unwrap();
    let spec = &support::lockstep::px4_sih_hover(1).vehicles[0];
    let plant = sim_plant(spec, 0.5, 0.7);
    let models = cfg.models();
    let kb_on = onset(10.0, |kb| {
        let g = Gains {
            k_beta: kb,
            ..cfg.gains
        };
        radius(&stability::modal_spectrum(&g, &models[0], None, &plant, 25.0, 0.0).unwrap()) < 1.0
    });
    eprintln!("predicted onset for the px4-sih airframe at 25 Hz: k_beta = {kb_on:.2}");
    assert!((20.0..26.0).contains(&kb_on), "onset at k_beta = {kb_on}");
    let inside = fly_sih_yaw(25.0, 0.85 * kb_on);
    let outside = fly_sih_yaw(25.0, 1.15 * kb_on);
    eprintln!(
        "k_beta = {:.2}: largest yaw rate 50-60 s {inside:.2e} rad/s; k_beta = {:.2}: {outside:.3} rad/s",
        0.85 * kb_on,
        1.15 * kb_on
    );
    assert!(
        inside < 1e-3,
        "below the onset the heading holds: {inside} rad/s"
    );
    assert!(
        outside > 0.1,
        "above the onset the yaw oscillates: {outside} rad/s"
    );

    let g20 = Gains {
        k_beta: 20.0,
        ..cfg.gains
    };
    let e = stability::check_change(
        &g20,
        &cfg.graph,
        &models,
        None,
        25.0,
        &[Parameter::Gain("k_beta")],
    )
    .unwrap_err();
    eprintln!("{e}");
    let text = e.to_string();
    assert!(
        text.contains("gain k_beta = 20") && text.contains("25 Hz"),
        "{text}"
    );
    let Some(Bound::AtMost(kb_max)) = e.bound else {
        panic!("a largest value: {e}")
    };
    assert!(kb_max < 0.85 * kb_on && kb_max > 10.0, "{kb_max}");
    let g = Gains {
        k_beta: kb_max,
        ..cfg.gains
    };
    stability::check(&g, &cfg.graph, &models, None, 25.0).expect("the bound passes");
    let flown = fly_sih_yaw(25.0, kb_max);
    assert!(
        flown < 1e-3,
        "what the check accepts holds its heading: {flown} rad/s"
    );
}

/// The shipped configurations pass at their rates, and config/demo.toml also with either model
/// of the disturbance estimate at 50 and 100 Hz (3 rad/s constant, 9 rad/s ramp).
#[test]
fn the_shipped_configurations_pass() {
    let px4 = Config::parse(PX4_SITL).unwrap();
    let demo = support::demo_config_ephemeral();
    let check = |cfg: &Config, observer: Option<&ObserverConfig>, rate_hz: f64| {
        let r = stability::check(&cfg.gains, &cfg.graph, &cfg.models(), observer, rate_hz);
        eprintln!(
            "{:?} at {rate_hz} Hz: {r:?}",
            observer.map(|o| (o.model, o.bandwidth_radps))
        );
        r.unwrap_or_else(|e| panic!("{e}"))
    };
    check(&px4, px4.observer.as_ref(), px4.rate_hz);
    check(&demo, None, demo.rate_hz);
    let constant = ObserverConfig {
        bandwidth_radps: 3.0,
        max_mps2: 2.5,
        model: DisturbanceModel::Constant,
        rate_feedforward: false,
    };
    let ramp = ObserverConfig {
        bandwidth_radps: 9.0,
        model: DisturbanceModel::Ramp,
        ..constant
    };
    for rate_hz in [50.0, 100.0] {
        for o in [constant, ramp] {
            let r = check(&demo, Some(&o), rate_hz);
            assert!(r.mu_max_exact && (r.mu_max_per_s2 - 12.0).abs() < 1e-9);
        }
    }
}
