//! The paper's closed loop offline: the rigid-body model of `vehicle_sim` under the torque-mode law,
//! both integrated together with one RK4 step so that the law sees each stage's state.
//!
//! The only bridge from the plant to the law is [`measure`], which copies positions, attitudes
//! and body rates and nothing else: the law never receives a true velocity.

use nalgebra::{Matrix3, Vector3};
use vehicle_sim::model::{self, RigidBodyState, VehicleParams, Wrench};

use crate::law::{
    CtrlState, Edge, Eval, FormationGraph, FormationLaw, Gains, LawError, Measurement, OutputMode,
    Quat, ReferenceKind, VehicleModel,
};

type V3 = Vector3<f64>;

/// The scenario of Section VII (Table I, docs/paper-notes.md §1).
#[derive(Debug, Clone)]
pub struct Scenario {
    pub graph: FormationGraph,
    pub gains: Gains,
    pub vehicles: Vec<VehicleParams>,
    pub plants: Vec<RigidBodyState>,
    pub ctrl: Vec<CtrlState>,
    pub reference: ReferenceKind,
}

/// Table I: four 3 kg vehicles, edges (1,2), (1,3), (2,3), (2,4) with `kjk = 3`, the square
/// `δ_j = 2(±1, ±1, 0)`, the paper's initial states and `v_d(t) = (sin 0.1t, 0.5 cos 0.1t, −1)`.
pub fn table_i() -> Scenario {
    let names: Vec<String> = (1..=4).map(|i| format!("uav{i}")).collect();
    let offsets = vec![
        V3::new(2.0, 2.0, 0.0),
        V3::new(-2.0, 2.0, 0.0),
        V3::new(-2.0, -2.0, 0.0),
        V3::new(2.0, -2.0, 0.0),
    ];
    let edges = [(0, 1), (0, 2), (1, 2), (1, 3)]
        .iter()
        .map(|&(a, b)| Edge { a, b, k: 3.0 })
        .collect();
    let graph = FormationGraph::new(names, offsets, edges).expect("Table I's graph is valid");
    let p0 = [
        V3::new(14.0, 0.0, 2.0),
        V3::new(10.0, -1.0, 2.0),
        V3::new(6.0, 0.0, -2.0),
        V3::new(9.0, -4.0, 1.0),
    ];
    let v0 = [
        V3::new(-1.0, 9.0, -1.0) * 0.1,
        V3::new(-5.0, -8.0, 3.0) * 0.1,
        V3::new(-2.0, 4.0, -4.0) * 0.1,
        V3::new(8.0, -1.0, 1.0) * 0.1,
    ];
    let plants = p0
        .iter()
        .zip(&v0)
        .map(|(p, v)| RigidBodyState {
            v_mps: *v,
            ..RigidBodyState::at_rest(*p)
        })
        .collect();
    // Table I: θ = θ̇ = 0, ξ̃ = 0 (so ξ̂ = ξ = p), u = 0, ψ = (0, 1, −1).
    let ctrl = p0
        .iter()
        .map(|p| CtrlState {
            psi: V3::new(0.0, 1.0, -1.0),
            ..CtrlState::engage(p)
        })
        .collect();
    Scenario {
        graph,
        gains: Gains::paper(),
        vehicles: vec![VehicleParams::paper(); 4],
        plants,
        ctrl,
        reference: ReferenceKind::PaperSinusoid,
    }
}

/// Copies what the law may read of a plant (docs/design.md §5): position, attitude, body rate.
pub fn measure(plants: &[RigidBodyState], out: &mut [Measurement]) {
    for (s, m) in plants.iter().zip(out.iter_mut()) {
        let n = s.q.norm();
        *m = Measurement {
            p_m: s.p_m,
            q: Quat::from_wxyz(s.q.w / n, s.q.i / n, s.q.j / n, s.q.k / n),
            omega_radps: s.w_radps,
            position_age_s: None,
        };
    }
}

/// Per-vehicle peaks over the states the loop passed through (start of every step).
#[derive(Debug, Clone, Default)]
pub struct Peaks {
    pub thrust_n: Vec<f64>,
    pub f_norm_mps2: Vec<f64>,
    pub tau_norm_nm: Vec<f64>,
}

/// Plant and controller of every vehicle, integrated together.
#[derive(Debug, Clone)]
pub struct ClosedLoop {
    pub law: FormationLaw,
    pub vehicles: Vec<VehicleParams>,
    pub plants: Vec<RigidBodyState>,
    pub ctrl: Vec<CtrlState>,
    pub reference: ReferenceKind,
    pub t_s: f64,
    pub peaks: Peaks,
    /// Thrust, torque and `F` the law gave at the state the last step started from.
    pub start_outputs: Vec<(f64, V3, V3)>,
    meas: Vec<Measurement>,
    kp: [Vec<RigidBodyState>; 4],
    kc: [Vec<CtrlState>; 4],
    sp: Vec<RigidBodyState>,
    sc: Vec<CtrlState>,
}

impl ClosedLoop {
    pub fn new(s: Scenario) -> Result<Self, LawError> {
        let models = s
            .vehicles
            .iter()
            .map(|v| VehicleModel {
                mass_kg: v.mass_kg,
                inertia_kgm2: v.inertia_kgm2,
                thrust_max_n: v.thrust_max_n,
            })
            .collect();
        let n = s.plants.len();
        let law = FormationLaw::new(s.graph, s.gains, models)?;
        let meas = vec![
            Measurement {
                p_m: V3::zeros(),
                q: Quat::IDENTITY,
                omega_radps: V3::zeros(),
                position_age_s: None,
            };
            n
        ];
        let kp = std::array::from_fn(|_| s.plants.clone());
        let kc = std::array::from_fn(|_| s.ctrl.clone());
        Ok(Self {
            law,
            vehicles: s.vehicles,
            sp: s.plants.clone(),
            sc: s.ctrl.clone(),
            plants: s.plants,
            ctrl: s.ctrl,
            reference: s.reference,
            t_s: 0.0,
            peaks: Peaks {
                thrust_n: vec![0.0; n],
                f_norm_mps2: vec![0.0; n],
                tau_norm_nm: vec![0.0; n],
            },
            start_outputs: vec![(0.0, V3::zeros(), V3::zeros()); n],
            meas,
            kp,
            kc,
        })
    }

    /// Evaluates the law at the current state (for logging and checks); the evaluation is in
    /// `self.law.evals()`.
    pub fn evaluate_now(&mut self) -> Result<&[Eval], LawError> {
        measure(&self.plants, &mut self.meas);
        let r = self.reference.sample(self.t_s);
        self.law
            .evaluate(OutputMode::Torque, &r, &self.meas, &self.ctrl)?;
        Ok(self.law.evals())
    }

    /// The measurements of the current state.
    pub fn measurements(&mut self) -> &[Measurement] {
        measure(&self.plants, &mut self.meas);
        &self.meas
    }

    /// One RK4 step of plant and controller together.
    pub fn step(&mut self, dt_s: f64) -> Result<(), LawError> {
        let n = self.plants.len();
        let h = dt_s;
        let scales = [0.0, 0.5 * h, 0.5 * h, h];
        for (s, &scale) in scales.iter().enumerate() {
            if s == 0 {
                self.sp.copy_from_slice(&self.plants);
                self.sc.copy_from_slice(&self.ctrl);
            } else {
                for j in 0..n {
                    self.sp[j] = self.plants[j].add_scaled(&self.kp[s - 1][j], scale);
                    self.sc[j] = self.ctrl[j].add_scaled(&self.kc[s - 1][j], scale);
                }
            }
            measure(&self.sp, &mut self.meas);
            let r = self.reference.sample(self.t_s + scale);
            self.law
                .evaluate(OutputMode::Torque, &r, &self.meas, &self.sc)?;
            for j in 0..n {
                let e = &self.law.evals()[j];
                if s == 0 {
                    self.start_outputs[j] = (e.thrust_n, e.tau, e.f);
                    let pk = &mut self.peaks;
                    pk.thrust_n[j] = pk.thrust_n[j].max(e.thrust_n);
                    pk.f_norm_mps2[j] = pk.f_norm_mps2[j].max(e.f.norm());
                    pk.tau_norm_nm[j] = pk.tau_norm_nm[j].max(e.tau.norm());
                }
                self.kc[s][j] = e.state_dot(&self.sc[j]);
                let input = Wrench {
                    thrust_n: e.thrust_n,
                    torque_nm: e.tau,
                };
                self.kp[s][j] =
                    model::derivative(&self.sp[j], &input, &V3::zeros(), &self.vehicles[j]);
            }
        }
        for j in 0..n {
            let (p, c) = (&self.kp, &self.kc);
            self.plants[j] = self.plants[j]
                .add_scaled(&p[0][j], h / 6.0)
                .add_scaled(&p[1][j], h / 3.0)
                .add_scaled(&p[2][j], h / 3.0)
                .add_scaled(&p[3][j], h / 6.0)
                .normalized();
            self.ctrl[j] = self.ctrl[j]
                .add_scaled(&c[0][j], h / 6.0)
                .add_scaled(&c[1][j], h / 3.0)
                .add_scaled(&c[2][j], h / 3.0)
                .add_scaled(&c[3][j], h / 6.0);
            if !self.plants[j].is_finite() || !self.ctrl[j].is_finite() {
                return Err(LawError::NonFinite { vehicle: j });
            }
        }
        self.t_s += h;
        Ok(())
    }

    /// `max_{j,k} ‖p_j − p_k − δ_jk‖` over every pair, m.
    pub fn formation_error_m(&self) -> f64 {
        let g = self.law.graph();
        let mut worst: f64 = 0.0;
        for j in 0..self.plants.len() {
            for k in (j + 1)..self.plants.len() {
                let e = self.plants[j].p_m - self.plants[k].p_m - g.delta_jk(j, k);
                worst = worst.max(e.norm());
            }
        }
        worst
    }

    /// `‖v_j − v_d‖` from the plant's true velocity (for plots and checks only), m/s.
    pub fn velocity_error_mps(&self, j: usize) -> f64 {
        (self.plants[j].v_mps - self.reference.sample(self.t_s).v).norm()
    }

    pub fn inertia(&self, j: usize) -> &Matrix3<f64> {
        &self.vehicles[j].inertia_kgm2
    }
}
