//! Unmodelled accelerations (drag, wind, a wrong mass or T_max), flown in lockstep with the
//! simulator (simulated clock, deterministic), docs/disturbance.md:
//!
//! - with the disturbance estimate off, the paper's law settles where its own equations say it
//!   must: velocity error `(λ/k_d) mean(d)` and formation offsets `L⁺ (d − mean d) + atanh(d/kθ1)`
//!   — a test of the law's fidelity, not only of convergence;
//! - with it on, the same flights plus wind and a 10 % wrong `T_max` settle on `v_d` and the
//!   formation, thrust within `T^b + m·max_mps2`, condition (8) never broken, and identically
//!   with NaN velocity fields.

mod support;

use gcs::law::{DisturbanceModel, Edge, FormationGraph, ObserverConfig, ReferenceKind};
use gcs::service::events::EventKind;
use gcs::service::Config;
use nalgebra::{DMatrix, DVector, Vector3};
use support::demo_config_ephemeral;
use support::lockstep::LockstepFlight;
use vehicle_sim::faults::VelocityFields;
use vehicle_sim::{SimConfig, WindConfig};

type V3 = Vector3<f64>;

const V_D: [f64; 3] = [0.6, 0.0, -0.3];

/// A vehicle as the simulator flies it (the configuration keeps the nominal 3 kg).
#[derive(Clone, Copy)]
struct Body {
    mass_kg: f64,
    drag_n_per_mps: f64,
}

const EQUAL: [Body; 4] = [Body {
    mass_kg: 3.0,
    drag_n_per_mps: 3.0,
}; 4];

/// ±7 % in mass and ±20 % in drag around the nominal vehicle.
const MIXED: [Body; 4] = [
    Body {
        mass_kg: 2.9,
        drag_n_per_mps: 2.4,
    },
    Body {
        mass_kg: 3.0,
        drag_n_per_mps: 2.8,
    },
    Body {
        mass_kg: 3.1,
        drag_n_per_mps: 3.2,
    },
    Body {
        mass_kg: 3.2,
        drag_n_per_mps: 3.6,
    },
];

fn config(observer: Option<ObserverConfig>, soft_gains: bool, thrust_max_n: f64) -> Config {
    config_at(observer, soft_gains, thrust_max_n, 50.0)
}

/// The same at control rate `rate_hz` (telemetry asked for at that rate too).
fn config_at(
    observer: Option<ObserverConfig>,
    soft_gains: bool,
    thrust_max_n: f64,
    rate_hz: f64,
) -> Config {
    let mut cfg = demo_config_ephemeral();
    cfg.rate_hz = rate_hz;
    cfg.telemetry_rate_hz = rate_hz;
    cfg.reference = ReferenceKind::Constant { velocity_mps: V_D };
    if soft_gains {
        // Room under g for the compensation: √3 (kθ1 + kθ2) = 3.46 m/s² instead of 6.93.
        cfg.gains.k_theta1 = 1.0;
        cfg.gains.k_theta2 = 1.0;
    }
    cfg.observer = observer;
    for v in &mut cfg.vehicles {
        v.thrust_max_n = thrust_max_n;
    }
    cfg.check_derived().expect("a valid configuration");
    cfg
}

fn sim(bodies: &[Body; 4], wind: WindConfig, fields: VelocityFields) -> SimConfig {
    let mut s = SimConfig::paper(4).unwrap();
    s.ready_delay_s = 0.2;
    s.velocity_fields = fields;
    s.wind = wind;
    for (v, b) in s.vehicles.iter_mut().zip(bodies) {
        v.airframe.params.mass_kg = b.mass_kg;
        v.airframe.drag_n_per_mps = b.drag_n_per_mps;
    }
    s
}

/// Means over the last `window_s` of a flight of `t_s` law seconds: velocity (of the formation)
/// and pairwise relative positions `p_j − p_k − δ_jk`, and the worst thrust seen.
struct Settled {
    v_mps: V3,
    /// `[j][k]`
    rel_m: Vec<Vec<V3>>,
    max_velocity_error_mps: f64,
    max_formation_error_m: f64,
    /// Means over the window of the worst vehicle's `‖v_j − v_d‖` and the worst pair's error.
    mean_velocity_error_mps: f64,
    mean_formation_error_m: f64,
    peak_thrust_n: Vec<f64>,
    trajectory: Vec<Vec<V3>>,
    law_errors: usize,
    all_in_law_throughout: bool,
}

fn fly(cfg: Config, sim_cfg: SimConfig, t_s: f64, window_s: f64) -> Settled {
    let offsets = cfg.graph.offsets().to_vec();
    let mut f = LockstepFlight::new(cfg, sim_cfg);
    f.engage(5.0);
    let mut n = 0usize;
    let mut v = V3::zeros();
    let mut rel = vec![vec![V3::zeros(); 4]; 4];
    let mut max_ve: f64 = 0.0;
    let mut max_fe: f64 = 0.0;
    let (mut sum_ve, mut sum_fe) = (0.0, 0.0);
    let mut peak = vec![0.0f64; 4];
    let mut trajectory = Vec::new();
    let mut all_in = true;
    f.run_until(t_s, |f| {
        let t = f.t_law_s().unwrap();
        for (j, e) in f.controller.law().evals().iter().enumerate() {
            peak[j] = peak[j].max(e.thrust_n);
        }
        all_in &= f.controller.in_law().iter().all(|&x| x);
        trajectory.push(f.truth().iter().map(|x| x.p_ned_m).collect());
        if t < t_s - window_s {
            return;
        }
        let tr = f.truth();
        n += 1;
        let mean_v = tr.iter().map(|x| x.v_ned_mps).sum::<V3>() / 4.0;
        v += mean_v;
        let (mut ve, mut fe): (f64, f64) = (0.0, 0.0);
        for j in 0..4 {
            ve = ve.max((tr[j].v_ned_mps - V3::from(V_D)).norm());
            for k in 0..4 {
                let r = tr[j].p_ned_m - tr[k].p_ned_m - (offsets[j] - offsets[k]);
                rel[j][k] += r;
                fe = fe.max(r.norm());
            }
        }
        max_ve = max_ve.max(ve);
        max_fe = max_fe.max(fe);
        sum_ve += ve;
        sum_fe += fe;
    });
    let law_errors = f
        .events
        .history()
        .iter()
        .filter(|e| matches!(e.kind, EventKind::LawError { .. }))
        .count();
    for row in &mut rel {
        for r in row.iter_mut() {
            *r /= n as f64;
        }
    }
    Settled {
        v_mps: v / n as f64,
        rel_m: rel,
        max_velocity_error_mps: max_ve,
        max_formation_error_m: max_fe,
        mean_velocity_error_mps: sum_ve / n as f64,
        mean_formation_error_m: sum_fe / n as f64,
        peak_thrust_n: peak,
        trajectory,
        law_errors,
        all_in_law_throughout: all_in,
    }
}

/// One vehicle's steady state at formation velocity `v`: the intermediary control `F` and the
/// attitude error `q̃` at which the plant does not accelerate (`g e3 − (T/m_j) R(q)ᵀ e3 −
/// (c_j/m_j) v = 0`) and the rate setpoint is zero (`β = 0` with `ω_d = 0`). Without the
/// second condition (`q̃ = 0`, the first-order reading) `F = −d_j(v)`; the coupling of `β` to
/// `u − v_d` tilts the vehicle a little and shifts `F` by `(T/m) f(q, q_d)`.
fn vehicle_steady_state(cfg: &Config, b: &Body, v: &V3) -> V3 {
    use gcs::law::{attitude, extraction, Quat};
    let g = cfg.gains;
    let m = cfg.vehicles[0].mass_kg;
    let vd = V3::from(V_D);
    let residual = |x: &nalgebra::SVector<f64, 6>| -> nalgebra::SVector<f64, 6> {
        let f = V3::new(x[0], x[1], x[2]);
        let qt = V3::new(x[3], x[4], x[5]);
        let ex = extraction::extract(&f, m, g.g_mps2).unwrap();
        let q_tilde = Quat::new(qt, (1.0 - qt.norm_squared()).sqrt());
        let q = ex.q_d.mul(&q_tilde);
        let r = q.rot();
        let z_body = V3::new(r[(2, 0)], r[(2, 1)], r[(2, 2)]);
        let plant = V3::new(0.0, 0.0, g.g_mps2)
            - z_body * (ex.thrust_n / b.mass_kg)
            - v * (b.drag_n_per_mps / b.mass_kg);
        let f_att = attitude::f_attitude(&r, &ex.q_d);
        let xi_tilde = (f - f_att * (ex.thrust_n / m)) / (g.l_v * g.l_v);
        let u = v + xi_tilde * g.l_p;
        let att = attitude::attitude_error(&ex.q_d, &q, &V3::zeros(), &V3::zeros());
        let beta = attitude::beta(g.k_beta, g.k_q, m, ex.thrust_n, &att, &r, &u, &vd);
        nalgebra::SVector::<f64, 6>::from_iterator(plant.iter().chain(beta.iter()).copied())
    };
    // From the first-order solution (no attitude error, F = −d).
    let d0 = V3::new(0.0, 0.0, (b.mass_kg / m - 1.0) * g.g_mps2) - v * (b.drag_n_per_mps / m);
    let mut x = nalgebra::SVector::<f64, 6>::zeros();
    x[0] = -d0.x;
    x[1] = -d0.y;
    x[2] = -d0.z;
    for _ in 0..50 {
        let r0 = residual(&x);
        let mut jac = nalgebra::SMatrix::<f64, 6, 6>::zeros();
        for i in 0..6 {
            let mut dx = nalgebra::SVector::<f64, 6>::zeros();
            dx[i] = 1e-7;
            jac.set_column(i, &((residual(&(x + dx)) - residual(&(x - dx))) / 2e-7));
        }
        x -= jac.lu().solve(&r0).expect("a regular steady state");
        if r0.norm() < 1e-13 {
            break;
        }
    }
    V3::new(x[0], x[1], x[2])
}

/// The paper's closed loop in steady state under constant accelerations (see the module doc):
/// returns the formation velocity and the pairwise offsets `[j][k]`. With `first_order`, the
/// attitude error is taken as zero (`F_j = −d_j`), as the usual derivation does.
fn predict(cfg: &Config, bodies: &[Body; 4], first_order: bool) -> (V3, Vec<Vec<V3>>) {
    let g = cfg.gains;
    let m = cfg.vehicles[0].mass_kg;
    // d_j(v) = (m_j/m − 1) g e3 − (c_j/m) v: the law's thrust scales with its nominal mass.
    let d = |b: &Body, v: &V3| {
        V3::new(0.0, 0.0, (b.mass_kg / m - 1.0) * g.g_mps2) - v * (b.drag_n_per_mps / m)
    };
    // v − v_d = (λ/k_d) mean(Θ_j), Θ_j = −F_j: a fixed point in v.
    let mut v = V3::from(V_D);
    let mut f = vec![V3::zeros(); 4];
    for _ in 0..200 {
        for (j, b) in bodies.iter().enumerate() {
            f[j] = if first_order {
                -d(b, &v)
            } else {
                vehicle_steady_state(cfg, b, &v)
            };
        }
        let mean_theta = -f.iter().sum::<V3>() / 4.0;
        let next = V3::from(V_D) + mean_theta * (g.lambda / g.k_d);
        // Damped: the map contracts, but not fast for drag of 1 /s.
        let step = (next - v) * 0.5;
        v += step;
        if step.norm() < 1e-13 {
            break;
        }
    }
    let big_theta: Vec<V3> = f.iter().map(|x| -x).collect();
    let mean = big_theta.iter().sum::<V3>() / 4.0;
    // The weighted Laplacian of the graph: L x = Θ − mean(Θ), x_j = ξ_j − δ_j.
    let mut lap = DMatrix::<f64>::zeros(4, 4);
    for e in cfg.graph.edges() {
        lap[(e.a, e.b)] -= e.k;
        lap[(e.b, e.a)] -= e.k;
        lap[(e.a, e.a)] += e.k;
        lap[(e.b, e.b)] += e.k;
    }
    let lp = lap.pseudo_inverse(1e-12).unwrap();
    let mut x = vec![V3::zeros(); 4];
    for axis in 0..3 {
        let rhs = DVector::from_iterator(4, big_theta.iter().map(|t| t[axis] - mean[axis]));
        let xa = &lp * rhs;
        for j in 0..4 {
            x[j][axis] = xa[j];
        }
    }
    // θ̇ = 0: tanh θ_j = Θ_j / kθ1, and p_j − δ_j = x_j + θ_j.
    let theta: Vec<V3> = big_theta
        .iter()
        .map(|t| t.map(|c| (c / g.k_theta1).atanh()))
        .collect();
    let rel = (0..4)
        .map(|j| (0..4).map(|k| x[j] - x[k] + theta[j] - theta[k]).collect())
        .collect();
    (v, rel)
}

fn check_prediction(bodies: &[Body; 4], label: &str) {
    let cfg = config(None, false, 64.0);
    let (v_pred, rel_pred) = predict(&cfg, bodies, false);
    let (v_first, rel_first) = predict(&cfg, bodies, true);
    let s = fly(
        cfg,
        sim(bodies, WindConfig::default(), VelocityFields::Real),
        90.0,
        10.0,
    );
    let vd = V3::from(V_D);
    let (e_meas, e_pred) = (s.v_mps - vd, v_pred - vd);
    eprintln!(
        "{label}: velocity error measured {:.4?} predicted {:.4?} (first order {:.4?}) m/s",
        e_meas.as_slice(),
        e_pred.as_slice(),
        (v_first - vd).as_slice()
    );
    assert!(
        (e_meas - e_pred).norm() <= 0.1 * e_pred.norm(),
        "{label}: velocity error {e_meas:?} vs predicted {e_pred:?}"
    );
    let largest = rel_pred
        .iter()
        .flatten()
        .map(|r| r.norm())
        .fold(0.0, f64::max);
    let mut worst: f64 = 0.0;
    for j in 0..4 {
        for k in j + 1..4 {
            let (m, p) = (s.rel_m[j][k], rel_pred[j][k]);
            eprintln!(
                "{label}: uav{}-uav{}: measured {:.4?} predicted {:.4?} (first order {:.4?}) m",
                j + 1,
                k + 1,
                m.as_slice(),
                p.as_slice(),
                rel_first[j][k].as_slice()
            );
            worst = worst.max((m - p).norm());
        }
    }
    if largest > 0.01 {
        assert!(
            worst <= 0.2 * largest,
            "{label}: pairwise offsets differ from the prediction by {worst} m (largest {largest} m)"
        );
    } else {
        assert!(
            worst < 0.01,
            "{label}: equal vehicles should keep formation, off by {worst} m"
        );
    }
}

#[test]
fn without_the_estimate_the_law_settles_where_its_equations_predict_for_equal_drag() {
    // Closed form: v = v_d / (1 + λc/k_d) with c = 1 /s and λ = k_d: half of v_d.
    let cfg = config(None, false, 64.0);
    let (v, _) = predict(&cfg, &EQUAL, true);
    assert!((v - V3::from(V_D) * 0.5).norm() < 1e-12);
    check_prediction(&EQUAL, "equal drag");
}

#[test]
fn without_the_estimate_the_law_settles_where_its_equations_predict_for_mixed_vehicles() {
    check_prediction(&MIXED, "mixed drags and masses");
}

/// The compensation must cover the largest disturbance with the gusts on top: uav4 (3.2 kg,
/// 3.6 N/(m/s)) in 3 m/s of wind with a 9 % weak thrust needs ‖d‖ ≈ 3.1 m/s², gusts of 0.3 m/s
/// std add ≈ 0.34 m/s² std. (With a harsher set, 3.3 kg and 5 N/(m/s), ‖d‖ reached 5.1 m/s²:
/// at a 4.5 m/s² limit the estimate saturated and the formation settled 1.08 m off.) The
/// constant model at 3 rad/s as `config/px4-sitl.toml` first shipped it; the ramp model at
/// 8 rad/s, within its limit of 9.
fn observer(model: DisturbanceModel) -> ObserverConfig {
    ObserverConfig {
        bandwidth_radps: match model {
            DisturbanceModel::Constant => 3.0,
            DisturbanceModel::Ramp => 8.0,
        },
        max_mps2: 5.0,
        model,
        rate_feedforward: false,
    }
}

/// The issue's rejection flight: mixed vehicles, 3 m/s of mean wind (plus gusts of
/// `gust_std_mps`), `T_max` configured 10 % too high, so every thrust comes out 9 % weak.
fn rejection(
    model: DisturbanceModel,
    gust_std_mps: f64,
    fields: VelocityFields,
    window_s: f64,
) -> Settled {
    fly_rejection(
        rejection_config(observer(model), 50.0),
        gust_std_mps,
        fields,
        window_s,
    )
}

fn rejection_config(observer: ObserverConfig, rate_hz: f64) -> Config {
    config_at(Some(observer), true, 64.0 * 1.1, rate_hz)
}

fn fly_rejection(cfg: Config, gust_std_mps: f64, fields: VelocityFields, window_s: f64) -> Settled {
    let wind = WindConfig {
        mean_ned_mps: [3.0, 0.0, 0.0],
        gust_std_mps,
        gust_tau_s: 2.0,
        ..WindConfig::default()
    };
    fly(cfg, sim(&MIXED, wind, fields), 80.0, window_s)
}

fn assert_bounded(s: &Settled, model: DisturbanceModel, label: &str) {
    assert_bounded_with(s, &rejection_config(observer(model), 50.0), label);
}

fn assert_bounded_with(s: &Settled, cfg: &Config, label: &str) {
    let report = gcs::service::gain_report(cfg);
    for (j, t) in report.thrust.iter().enumerate() {
        // The report's T^b already includes m·max_mps2 (the compensation's share).
        assert!(
            s.peak_thrust_n[j] <= t.thrust_bound_n,
            "{label}: uav{} thrust {} N above T^b + m·max_mps2 = {} N",
            j + 1,
            s.peak_thrust_n[j],
            t.thrust_bound_n
        );
    }
    assert_eq!(s.law_errors, 0, "{label}: the law failed (condition (8)?)");
    assert!(s.all_in_law_throughout, "{label}: a vehicle left the law");
}

fn largest_difference_m(a: &Settled, b: &Settled) -> f64 {
    a.trajectory
        .iter()
        .zip(&b.trajectory)
        .flat_map(|(p, q)| p.iter().zip(q).map(|(x, y)| (x - y).norm()))
        .fold(0.0, f64::max)
}

#[test]
fn with_the_estimate_wind_drag_mass_and_thrust_errors_are_rejected() {
    for model in [DisturbanceModel::Constant, DisturbanceModel::Ramp] {
        let s = rejection(model, 0.0, VelocityFields::Real, 10.0);
        eprintln!(
            "{model:?}, steady wind: worst velocity error {:.4} m/s, worst formation error {:.4} m over the last 10 s, peak thrust {:.1?} N",
            s.max_velocity_error_mps, s.max_formation_error_m, s.peak_thrust_n
        );
        assert!(
            s.max_velocity_error_mps < 0.02,
            "{model:?}: velocity error {} m/s",
            s.max_velocity_error_mps
        );
        assert!(
            s.max_formation_error_m < 0.02,
            "{model:?}: formation error {} m",
            s.max_formation_error_m
        );
        assert_bounded(&s, model, "steady wind");
        // The service never reads a velocity field: NaN in every one changes nothing at all.
        let nan = rejection(model, 0.0, VelocityFields::Nan, 10.0);
        let worst = largest_difference_m(&s, &nan);
        assert!(
            worst <= 1e-9,
            "{model:?}: NaN velocity fields changed the flight by {worst} m"
        );
    }
}

/// Gusts of 0.3 m/s std per axis with 2 s correlation, each vehicle its own, on equal vehicles
/// with Table I's gains. Means over the last 30 s of the worst pair's formation error and the
/// worst vehicle's velocity error, measured: the paper's law alone 0.83 m / 0.51 m/s, the
/// constant model at 5 rad/s 0.36 m / 0.21 m/s, the ramp model at its 50 Hz limit of 9 rad/s
/// 0.080 m / 0.095 m/s, and at 125 Hz the ramp model at its limit of 18 rad/s 0.043 m /
/// 0.053 m/s: the issue's 5 cm is reached there, its 5 cm/s not quite. Both are reached with `ŝ`
/// fed forward (`rate_feedforward`), 0.028 m / 0.048 m/s, and without it with k_d = 20 and
/// every k_jk = 9.5, 0.034 m / 0.048 m/s (docs/disturbance.md §5).
#[test]
fn gusts_are_cut_by_the_constant_model_and_cut_again_by_the_ramp_model() {
    let gusts = WindConfig {
        gust_std_mps: 0.3,
        gust_tau_s: 2.0,
        ..WindConfig::default()
    };
    let run = |observer: Option<ObserverConfig>, rate_hz: f64| {
        fly(
            config_at(observer, false, 64.0, rate_hz),
            sim(&EQUAL, gusts.clone(), VelocityFields::Real),
            60.0,
            30.0,
        )
    };
    let off = run(None, 50.0);
    let constant = run(
        Some(ObserverConfig {
            bandwidth_radps: 5.0,
            max_mps2: 2.0,
            model: DisturbanceModel::Constant,
            rate_feedforward: false,
        }),
        50.0,
    );
    let ramp_at = |bandwidth_radps: f64, rate_hz: f64| {
        run(
            Some(ObserverConfig {
                bandwidth_radps,
                max_mps2: 2.0,
                model: DisturbanceModel::Ramp,
                rate_feedforward: false,
            }),
            rate_hz,
        )
    };
    // Its limit at 50 Hz, 9 rad/s: 8 is refused there by the stability check (docs/stability.md).
    let ramp = ramp_at(DisturbanceModel::Ramp.max_bandwidth_radps(50.0), 50.0);
    let fast_observer = ObserverConfig {
        bandwidth_radps: DisturbanceModel::Ramp.max_bandwidth_radps(125.0),
        max_mps2: 2.0,
        model: DisturbanceModel::Ramp,
        rate_feedforward: false,
    };
    let fast = run(Some(fast_observer), 125.0);
    let fast_ff = run(
        Some(ObserverConfig {
            rate_feedforward: true,
            ..fast_observer
        }),
        125.0,
    );
    // Stiffer formation gains than Table I's: k_d = 20 and every k_jk = 9.5 (10 is refused at 125 Hz by the stability check; 9.52 is its limit).
    let mut stiff_cfg = config_at(Some(fast_observer), false, 64.0, 125.0);
    stiff_cfg.gains.k_d = 20.0;
    let edges = stiff_cfg
        .graph
        .edges()
        .iter()
        .map(|e| Edge { k: 9.5, ..*e })
        .collect();
    stiff_cfg.graph = FormationGraph::new(
        stiff_cfg.graph.names().to_vec(),
        stiff_cfg.graph.offsets().to_vec(),
        edges,
    )
    .unwrap();
    stiff_cfg.check_derived().unwrap();
    let stiff = fly(
        stiff_cfg,
        sim(&EQUAL, gusts.clone(), VelocityFields::Real),
        60.0,
        30.0,
    );
    for (label, s) in [
        ("off", &off),
        ("constant", &constant),
        ("ramp", &ramp),
        ("ramp at 18 rad/s and 125 Hz", &fast),
        ("the same with the rate feedforward", &fast_ff),
        ("the same without it but k_d = 20, k_jk = 9.5", &stiff),
    ] {
        eprintln!(
            "gusts, {label}: mean over the last 30 s of the worst formation error {:.3} m (max {:.3}), of the worst velocity error {:.3} m/s (max {:.3})",
            s.mean_formation_error_m, s.max_formation_error_m, s.mean_velocity_error_mps, s.max_velocity_error_mps
        );
    }
    assert!(constant.mean_formation_error_m < 0.5 * off.mean_formation_error_m);
    assert!(constant.mean_velocity_error_mps < 0.5 * off.mean_velocity_error_mps);
    assert!(ramp.mean_formation_error_m < 0.4 * constant.mean_formation_error_m);
    assert!(ramp.mean_velocity_error_mps < 0.7 * constant.mean_velocity_error_mps);
    assert!(
        fast.mean_formation_error_m < 0.05,
        "{} m",
        fast.mean_formation_error_m
    );
    assert!(fast.mean_velocity_error_mps < 0.6 * ramp.mean_velocity_error_mps);
    // The issue's 5 cm and 5 cm/s: with Table I's gains once ŝ is fed forward, or with the
    // stiffer gains without it.
    for (label, s) in [("rate feedforward", &fast_ff), ("stiffer gains", &stiff)] {
        assert!(
            s.mean_formation_error_m < 0.05 && s.mean_velocity_error_mps < 0.05,
            "{label}: {} m, {} m/s",
            s.mean_formation_error_m,
            s.mean_velocity_error_mps
        );
    }
    assert!(fast_ff.mean_formation_error_m < 0.75 * fast.mean_formation_error_m);
    assert!(fast_ff.mean_velocity_error_mps < fast.mean_velocity_error_mps);
    for s in [&constant, &ramp, &fast, &fast_ff, &stiff] {
        assert_eq!(s.law_errors, 0);
        assert!(s.all_in_law_throughout);
    }
}

/// The issue's rejection flight with the gusts on top (means over the last 30 s, measured: the
/// constant model 0.78 m / 0.32 m/s, the ramp model 0.150 m / 0.127 m/s at 50 Hz,
/// 0.068 m / 0.060 m/s at its limit of 18 rad/s at 125 Hz, and with `ŝ` fed forward there
/// 0.039 m / 0.049 m/s, within the issue's 5 cm and 5 cm/s): thrust within `T^b + m·max_mps2`,
/// (8) never broken, each step well ahead of the one before, and NaN velocity fields change
/// nothing.
#[test]
fn gusts_on_top_of_wind_and_model_errors_stay_bounded_and_the_ramp_model_cuts_them() {
    let constant = rejection(DisturbanceModel::Constant, 0.3, VelocityFields::Real, 30.0);
    let ramp = rejection(DisturbanceModel::Ramp, 0.3, VelocityFields::Real, 30.0);
    let fast_cfg = rejection_config(
        ObserverConfig {
            bandwidth_radps: DisturbanceModel::Ramp.max_bandwidth_radps(125.0),
            ..observer(DisturbanceModel::Ramp)
        },
        125.0,
    );
    let fast = fly_rejection(fast_cfg.clone(), 0.3, VelocityFields::Real, 30.0);
    let ff_cfg = feedforward_config();
    let fast_ff = fly_rejection(ff_cfg.clone(), 0.3, VelocityFields::Real, 30.0);
    for (label, s) in [
        ("constant", &constant),
        ("ramp", &ramp),
        ("ramp at 18 rad/s and 125 Hz", &fast),
        ("the same with the rate feedforward", &fast_ff),
    ] {
        eprintln!(
            "wind, model errors and gusts, {label}: mean worst formation error {:.3} m (max {:.3}), mean worst velocity error {:.3} m/s (max {:.3}), peak thrust {:.1?} N",
            s.mean_formation_error_m, s.max_formation_error_m, s.mean_velocity_error_mps, s.max_velocity_error_mps, s.peak_thrust_n
        );
    }
    assert_bounded(&constant, DisturbanceModel::Constant, "gusts, constant");
    assert_bounded(&ramp, DisturbanceModel::Ramp, "gusts, ramp");
    assert!(ramp.mean_formation_error_m < 0.3 * constant.mean_formation_error_m);
    assert!(ramp.mean_velocity_error_mps < 0.6 * constant.mean_velocity_error_mps);
    assert_bounded_with(&fast, &fast_cfg, "gusts, ramp at 125 Hz");
    assert!(fast.mean_formation_error_m < 0.6 * ramp.mean_formation_error_m);
    assert!(fast.mean_velocity_error_mps < 0.6 * ramp.mean_velocity_error_mps);
    assert_bounded_with(&fast_ff, &ff_cfg, "gusts, rate feedforward at 125 Hz");
    assert!(fast_ff.mean_formation_error_m < 0.7 * fast.mean_formation_error_m);
    assert!(fast_ff.mean_velocity_error_mps < fast.mean_velocity_error_mps);
    let nan = fly_rejection(ff_cfg, 0.3, VelocityFields::Nan, 30.0);
    let worst = largest_difference_m(&fast_ff, &nan);
    assert!(
        worst <= 1e-9,
        "NaN velocity fields changed the gusty flight by {worst} m"
    );
}

/// The issue's rejection flight at 125 Hz with the ramp model at 18 rad/s and `ŝ` fed forward.
fn feedforward_config() -> Config {
    rejection_config(
        ObserverConfig {
            bandwidth_radps: DisturbanceModel::Ramp.max_bandwidth_radps(125.0),
            rate_feedforward: true,
            ..observer(DisturbanceModel::Ramp)
        },
        125.0,
    )
}

/// The issue's gust targets, 5 cm and 5 cm/s (means over the last 30 s of the worst pair and
/// the worst vehicle), over five draws of the gusts, for its rejection flight (mixed vehicles,
/// 3 m/s wind, `T_max` 10 % wrong, kθ = 1) and for equal vehicles with Table I's gains: the
/// ramp model at 18 rad/s and 125 Hz with `ŝ` fed forward. Measured: 0.035-0.039 m and
/// 0.045-0.049 m/s for the issue's flight, 0.025-0.030 m and 0.045-0.048 m/s for equal vehicles;
/// without the feedforward the issue's flight gave 0.066-0.068 m and 0.052-0.059 m/s (at
/// commit 952877f, before the samples' ages). The
/// positions are exact here: white noise on them reaches `d̂` amplified by `ω²` and `ŝ` by `ω³`
/// (docs/disturbance.md §5 has the figures: 1 mm per sample still nearly holds, 5 mm does not).
#[test]
fn with_the_rate_feedforward_gusts_stay_within_5_cm_and_5_cm_per_s_over_five_draws() {
    let gusts = WindConfig {
        gust_std_mps: 0.3,
        gust_tau_s: 2.0,
        ..WindConfig::default()
    };
    let issue_cfg = feedforward_config();
    let equal_cfg = config_at(
        Some(ObserverConfig {
            max_mps2: 2.0,
            ..issue_cfg.observer.unwrap()
        }),
        false,
        64.0,
        125.0,
    );
    for seed in 1..=5u64 {
        let mut issue_sim = sim(
            &MIXED,
            WindConfig {
                mean_ned_mps: [3.0, 0.0, 0.0],
                ..gusts.clone()
            },
            VelocityFields::Real,
        );
        issue_sim.seed = seed;
        let issue = fly(issue_cfg.clone(), issue_sim, 80.0, 30.0);
        let mut equal_sim = sim(&EQUAL, gusts.clone(), VelocityFields::Real);
        equal_sim.seed = seed;
        let equal = fly(equal_cfg.clone(), equal_sim, 60.0, 30.0);
        for (label, s, cfg) in [
            ("the issue's flight", &issue, &issue_cfg),
            ("equal vehicles", &equal, &equal_cfg),
        ] {
            eprintln!(
                "gust seed {seed}, {label}: mean worst formation error {:.4} m, mean worst velocity error {:.4} m/s",
                s.mean_formation_error_m, s.mean_velocity_error_mps
            );
            assert_bounded_with(s, cfg, label);
            assert!(
                s.mean_formation_error_m < 0.05 && s.mean_velocity_error_mps < 0.05,
                "seed {seed}, {label}: {} m, {} m/s",
                s.mean_formation_error_m,
                s.mean_velocity_error_mps
            );
        }
    }
}
