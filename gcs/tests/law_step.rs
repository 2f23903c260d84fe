//! The rate-mode step is atomic: a step that fails for one vehicle leaves every controller state
//! as it was, so the service can take that vehicle out and retry without integrating the others
//! twice; and a plan that moves the offsets is the paper's law in moving coordinates.

use gcs::law::{Common, CtrlState, FormationLaw, Measurement, OutputMode, Plan, RefSample};
use gcs::paper::{measure, table_i};
use nalgebra::Vector3;

type V3 = Vector3<f64>;

fn setup() -> (FormationLaw, Vec<Measurement>, Vec<CtrlState>) {
    let sc = table_i();
    let models = sc
        .vehicles
        .iter()
        .map(|v| gcs::law::VehicleModel {
            mass_kg: v.mass_kg,
            inertia_kgm2: v.inertia_kgm2,
            thrust_max_n: v.thrust_max_n,
        })
        .collect();
    let law = FormationLaw::new(sc.graph.clone(), sc.gains, models).unwrap();
    let mut meas = vec![
        Measurement {
            p_m: V3::zeros(),
            q: gcs::law::Quat::IDENTITY,
            omega_radps: V3::zeros(),
            position_age_s: None,
        };
        4
    ];
    measure(&sc.plants, &mut meas);
    let mut states = sc.ctrl.clone();
    // Somewhere along a flight rather than at the symmetric start.
    for (j, s) in states.iter_mut().enumerate() {
        s.theta = V3::new(0.1 * j as f64, -0.2, 0.05);
        s.theta_dot = V3::new(-0.3, 0.1 * j as f64, 0.2);
        s.u = V3::new(0.2, -0.1, 0.3 * j as f64);
    }
    (law, meas, states)
}

fn bits(states: &[CtrlState]) -> Vec<u64> {
    states
        .iter()
        .flat_map(|s| {
            [s.theta, s.theta_dot, s.psi, s.xi_hat, s.u]
                .into_iter()
                .flat_map(|v| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>())
        })
        .collect()
}

#[test]
fn a_failed_step_leaves_every_state_bit_identical_and_a_retry_equals_one_step() {
    let reference = gcs::law::ReferenceKind::PaperSinusoid;
    let plan = Common(|t| reference.sample(t));
    let (mut law, meas, mut states) = setup();
    // Vehicle 4's u is corrupt: u feeds only its own β and the integration, so vehicles 1-3 step
    // fine and the failure shows only when vehicle 4's new state is formed — after the others'.
    states[3].u.x = f64::NAN;
    let before = bits(&states);
    let err = law
        .step_rate(3.0, 0.02, &plan, &meas, &mut states)
        .unwrap_err();
    assert!(
        matches!(err, gcs::law::LawError::NonFinite { vehicle: 3 }),
        "{err}"
    );
    assert_eq!(
        bits(&states),
        before,
        "a failed step must not change any state"
    );

    // The service's retry: vehicle 4 out, same t0, same states.
    law.set_active(3, false);
    law.step_rate(3.0, 0.02, &plan, &meas, &mut states).unwrap();

    // One step of a fresh law with vehicle 4 out from the original states.
    let (mut fresh, meas2, mut expect) = setup();
    expect[3].u.x = f64::NAN;
    fresh.set_active(3, false);
    fresh
        .step_rate(3.0, 0.02, &plan, &meas2, &mut expect)
        .unwrap();
    assert_eq!(
        bits(&states[..3]),
        bits(&expect[..3]),
        "the retry integrated the others more than once"
    );
    assert_eq!(states[3].u.x.to_bits(), f64::NAN.to_bits());
}

/// Moving offsets with `v_dj = v_d + δ̇_j` is the paper's law in the coordinates `p − δ(t)`:
/// evaluating with positions `p_j` and offsets `δ_j` gives the same translational quantities as
/// evaluating `p_j − δ_j` with zero offsets (ξ shifted by δ, everything else equal).
#[test]
fn moving_offsets_are_the_paper_law_in_shifted_coordinates() {
    let (mut law, meas, states) = setup();
    let t = 7.0;
    let offsets: Vec<V3> = (0..4)
        .map(|j| V3::new(1.5 * j as f64, -0.5, 0.3 * j as f64))
        .collect();
    let rates: Vec<V3> = (0..4)
        .map(|j| V3::new(0.2, -0.1 * j as f64, 0.05))
        .collect();
    struct Moving {
        offsets: Vec<V3>,
        rates: Vec<V3>,
    }
    impl Plan for Moving {
        fn sample_into(&self, t: f64, refs: &mut [RefSample], offs: &mut [V3]) {
            let r = gcs::law::ReferenceKind::PaperSinusoid.sample(t);
            for j in 0..refs.len() {
                refs[j] = RefSample {
                    v: r.v + self.rates[j],
                    ..r
                };
                offs[j] = self.offsets[j];
            }
        }
    }
    let moving = Moving {
        offsets: offsets.clone(),
        rates: rates.clone(),
    };
    law.evaluate_plan(OutputMode::Rate, t, &moving, &meas, &states)
        .unwrap();
    let a = law.evals().to_vec();

    // Shifted: p − δ, ψ − δ, ξ̂ − δ with zero offsets and the same per-vehicle references.
    let shifted_meas: Vec<Measurement> = meas
        .iter()
        .zip(&offsets)
        .map(|(m, d)| Measurement {
            p_m: m.p_m - d,
            ..*m
        })
        .collect();
    let shifted_states: Vec<CtrlState> = states
        .iter()
        .zip(&offsets)
        .map(|(s, d)| CtrlState {
            psi: s.psi - d,
            xi_hat: s.xi_hat - d,
            ..*s
        })
        .collect();
    let zero = Moving {
        offsets: vec![V3::zeros(); 4],
        rates,
    };
    law.evaluate_plan(OutputMode::Rate, t, &zero, &shifted_meas, &shifted_states)
        .unwrap();
    for (j, (x, y)) in a.iter().zip(law.evals()).enumerate() {
        for (what, u, v) in [
            ("θ̈", x.theta_ddot, y.theta_ddot),
            ("ψ̇", x.psi_dot, y.psi_dot),
            ("u̇", x.u_dot, y.u_dot),
            ("F", x.f, y.f),
            ("ω_c", x.rate_sp, y.rate_sp),
        ] {
            assert!((u - v).norm() < 1e-12, "vehicle {j} {what}: {u:?} vs {v:?}");
        }
        assert!((x.xi - y.xi - offsets[j]).norm() < 1e-12);
    }
}

/// With `rate_feedforward`, the compensation's rate in `ω_d = Ξ (Ḟ − d/dt sat(d̂))` is the ramp
/// model's `ŝ` and nothing else: a different `ŝ` moves `ω_d` by exactly `−Ξ ŝ`, while the
/// observer's innovation (here a `p̂` off the measurement) leaves the feedforward untouched.
/// Without the option `ŝ` does not reach `ω_d` at all.
#[test]
fn the_feedforward_takes_the_ramp_models_rate_estimate_and_not_the_innovation() {
    let (mut law, meas, mut states) = setup();
    for (j, s) in states.iter_mut().enumerate() {
        s.obs.p_hat = meas[j].p_m;
        s.obs.d_hat = V3::new(0.3, -0.2, 0.1 * j as f64);
    }
    let s_hat = V3::new(0.8, -0.5, 0.3);
    let mut with_rate = states.clone();
    for s in &mut with_rate {
        s.obs.s_hat = s_hat;
    }
    let mut innovation = states.clone();
    for s in &mut innovation {
        s.obs.p_hat += V3::new(0.05, -0.03, 0.02);
    }
    let r = RefSample::default();
    for rate_feedforward in [true, false] {
        law.set_observer(Some(gcs::law::ObserverConfig {
            bandwidth_radps: 8.0,
            max_mps2: 5.0,
            model: gcs::law::DisturbanceModel::Ramp,
            rate_feedforward,
        }))
        .unwrap();
        law.evaluate(OutputMode::Rate, &r, &meas, &states).unwrap();
        let base: Vec<_> = law.evals().to_vec();

        law.evaluate(OutputMode::Rate, &r, &meas, &with_rate)
            .unwrap();
        for (j, (b, e)) in base.iter().zip(law.evals()).enumerate() {
            assert_eq!(e.f_cmd, b.f_cmd, "vehicle {j}: ŝ moved F_cmd");
            if rate_feedforward {
                let expected = b.omega_d - b.xi_mat * s_hat;
                assert!(
                    (e.omega_d - expected).norm() < 1e-12 && (e.omega_d - b.omega_d).norm() > 1e-3,
                    "vehicle {j}: ω_d {:?}, expected {expected:?}",
                    e.omega_d
                );
            } else {
                assert_eq!(e.omega_d, b.omega_d, "vehicle {j}: ŝ reached ω_d when off");
            }
        }

        law.evaluate(OutputMode::Rate, &r, &meas, &innovation)
            .unwrap();
        for (j, (b, e)) in base.iter().zip(law.evals()).enumerate() {
            assert_eq!(
                e.omega_d, b.omega_d,
                "vehicle {j}: the innovation reached ω_d"
            );
            assert_ne!(
                e.obs_dot.d_hat, b.obs_dot.d_hat,
                "vehicle {j}: no innovation"
            );
        }
    }
}

/// The ramp model compares `p̂` with the sample carried forward by `v̂` to the evaluation's
/// instant: a sample `a` old at an evaluation enters as `p + v̂ a`. A sample without an age is
/// taken as held from the step's start, which is the same as an age of one step at its end.
#[test]
fn the_ramp_model_carries_each_sample_forward_by_its_own_age() {
    let (mut law, mut meas, mut states) = setup();
    let observer = gcs::law::ObserverConfig {
        bandwidth_radps: 8.0,
        max_mps2: 5.0,
        model: gcs::law::DisturbanceModel::Ramp,
        rate_feedforward: false,
    };
    law.set_observer(Some(observer)).unwrap();
    for (j, s) in states.iter_mut().enumerate() {
        s.obs.p_hat = meas[j].p_m + V3::new(0.01, -0.02, 0.005 * j as f64);
        s.obs.v_hat = V3::new(0.4, -0.3, -0.5);
        s.obs.s_hat = V3::new(0.1, 0.0, -0.1);
    }
    let [_, _, l3, _] = observer.gains();
    let r = RefSample::default();
    for age_s in [0.0, 0.0065, -0.004] {
        for m in &mut meas {
            m.position_age_s = Some(age_s);
        }
        law.evaluate(OutputMode::Rate, &r, &meas, &states).unwrap();
        for (j, e) in law.evals().iter().enumerate() {
            let s = &states[j].obs;
            let expected = s.s_hat + (meas[j].p_m + s.v_hat * age_s - s.p_hat) * l3;
            assert!(
                (e.obs_dot.d_hat - expected).norm() < 1e-9,
                "age {age_s}, vehicle {j}: {:?} against {expected:?}",
                e.obs_dot.d_hat
            );
        }
    }
    let plan = Common(|_| RefSample::default());
    let h = 0.01;
    // A fresh law each time: a step remembers the thrust it sent, the observer's next input.
    let step = |age_s: Option<f64>| {
        let (mut law, mut meas, _) = setup();
        law.set_observer(Some(observer)).unwrap();
        for m in &mut meas {
            m.position_age_s = age_s;
        }
        let mut s = states.clone();
        law.step_rate(0.0, h, &plan, &meas, &mut s).unwrap();
        s
    };
    let held = step(None);
    let aged = step(Some(h));
    for (a, b) in held.iter().zip(&aged) {
        assert!((a.obs.d_hat - b.obs.d_hat).norm() < 1e-12);
        assert!((a.obs.p_hat - b.obs.p_hat).norm() < 1e-12);
    }
    let fresh = step(Some(0.0));
    assert!(
        (fresh[0].obs.d_hat - held[0].obs.d_hat).norm() > 1e-6,
        "a fresh sample must differ from one held over the step"
    );
}
