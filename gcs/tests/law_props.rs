//! Property tests of the law's a-priori bounds: whatever the state, the number of neighbours and
//! the graph, `‖F‖` stays within (15), `T` within (16), and the extraction never fails while (26)
//! holds.

use gcs::law::translational::f_bound;
use gcs::law::{
    CtrlState, Edge, FormationGraph, FormationLaw, Gains, Measurement, OutputMode, Quat,
    ReferenceKind, VehicleModel,
};
use nalgebra::{Matrix3, UnitQuaternion, Vector3};
use proptest::prelude::*;

type V3 = Vector3<f64>;

fn v3(range: f64) -> impl Strategy<Value = V3> {
    (-range..range, -range..range, -range..range).prop_map(|(a, b, c)| V3::new(a, b, c))
}

/// Values spread over many magnitudes, since saturation matters for large ones.
fn wide_v3() -> impl Strategy<Value = V3> {
    prop_oneof![v3(1e-3), v3(1.0), v3(50.0), v3(1e6)]
}

#[derive(Debug, Clone)]
struct Case {
    n: usize,
    edges: Vec<Edge>,
    states: Vec<CtrlState>,
    meas: Vec<Measurement>,
    masses: Vec<f64>,
    t_s: f64,
    amp: [f64; 3],
    omega: [f64; 3],
}

fn case() -> impl Strategy<Value = Case> {
    (2usize..=12).prop_flat_map(|n| {
        let tree = proptest::collection::vec((0.0f64..1.0, 0.1f64..50.0), n - 1);
        let extra = proptest::collection::vec((0..n, 0..n, 0.1f64..50.0), 0..(2 * n));
        let state =
            (wide_v3(), wide_v3(), wide_v3(), wide_v3(), wide_v3()).prop_map(|(a, b, c, d, e)| {
                CtrlState {
                    theta: a,
                    theta_dot: b,
                    psi: c,
                    xi_hat: d,
                    u: e,
                    ..CtrlState::default()
                }
            });
        let meas = (wide_v3(), v3(3.2), v3(20.0)).prop_map(|(p, e, w)| Measurement {
            p_m: p,
            q: Quat::from_nalgebra(&UnitQuaternion::from_euler_angles(e.x, e.y, e.z)),
            omega_radps: w,
            position_age_s: None,
        });
        (
            tree,
            extra,
            proptest::collection::vec(state, n),
            proptest::collection::vec(meas, n),
            proptest::collection::vec(0.2f64..30.0, n),
            0.0f64..1e4,
            (0.0f64..1.0, 0.0f64..1.0, 0.0f64..1.0),
            (0.0f64..1.2, 0.0f64..1.2, 0.0f64..1.2),
        )
            .prop_map(
                move |(tree, extra, states, meas, masses, t_s, amp, omega)| {
                    let mut edges: Vec<Edge> = tree
                        .iter()
                        .enumerate()
                        .map(|(i, &(r, k))| Edge {
                            a: i + 1,
                            b: ((r * (i + 1) as f64) as usize).min(i),
                            k,
                        })
                        .collect();
                    for (a, b, k) in extra {
                        let dup = edges
                            .iter()
                            .any(|e| (e.a == a && e.b == b) || (e.a == b && e.b == a));
                        if a != b && !dup {
                            edges.push(Edge { a, b, k });
                        }
                    }
                    Case {
                        n,
                        edges,
                        states,
                        meas,
                        masses,
                        t_s,
                        amp: [amp.0, amp.1, amp.2],
                        omega: [omega.0, omega.1, omega.2],
                    }
                },
            )
    })
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(400))]

    #[test]
    fn bounds_15_and_16_hold_for_any_state_and_neighbour_count(c in case()) {
        let gains = Gains::paper();
        let names = (0..c.n).map(|i| format!("v{i}")).collect();
        let offsets = (0..c.n).map(|i| V3::new(i as f64, -(i as f64), 0.5)).collect();
        let graph = FormationGraph::new(names, offsets, c.edges.clone()).unwrap();
        let reference = ReferenceKind::Sinusoid {
            offset_mps: [0.3, -0.2, -1.0],
            amplitude_mps: c.amp,
            omega_radps: c.omega,
            phase_rad: [0.0, 1.0, 2.0],
        };
        let delta_d = reference.sup_accel_mps2();
        prop_assume!(delta_d + f_bound(0.0, gains.k_theta1, gains.k_theta2) < gains.g_mps2);
        let models = c.masses.iter().map(|&m| VehicleModel {
            mass_kg: m,
            inertia_kgm2: Matrix3::from_diagonal(&V3::new(0.02, 0.02, 0.04)) * m,
            thrust_max_n: f64::INFINITY,
        }).collect();
        let mut law = FormationLaw::new(graph, gains, models).unwrap();
        let bound = f_bound(delta_d, gains.k_theta1, gains.k_theta2);
        for mode in [OutputMode::Rate, OutputMode::Torque] {
            law.evaluate(mode, &reference.sample(c.t_s), &c.meas, &c.states).unwrap();
            for (j, e) in law.evals().iter().enumerate() {
                prop_assert!(e.f.norm() <= bound + 1e-9, "vehicle {j}: ‖F‖ {} > {bound}", e.f.norm());
                let tb = c.masses[j] * gains.thrust_bound_per_mass(delta_d);
                prop_assert!(e.thrust_n <= tb * (1.0 + 1e-12), "vehicle {j}: T {} > T^b {tb}", e.thrust_n);
                prop_assert!(e.thrust_n > 0.0);
                prop_assert!((e.q_d.norm() - 1.0).abs() < 1e-12);
            }
        }
    }
}
