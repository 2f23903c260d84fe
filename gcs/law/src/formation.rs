//! The whole law for a formation: one evaluation of every stage for every vehicle (translational
//! (13)-(14), extraction (6)-(9), attitude error (17), dynamic system (21), `β` (27), then either
//! the torque (24) or the rate setpoint of docs/design.md §7), and the RK4 step of the controller
//! state used by the service in rate mode.
//!
//! Stateful in the way PX4's `PositionControl` is: it keeps scratch buffers and the active mask,
//! while the per-stage math lives in the stateless sibling modules. Inputs are positions,
//! attitudes and body rates only; there is no velocity anywhere in its signature.
//!
//! Every vehicle may fly its own reference `v_dj` with moving offsets `δ_j(t)` (a [`Plan`]): a
//! formation change blended over time is the paper's closed loop in the coordinates
//! `p_j − δ_j(t)` with `v_dj = v_d + δ̇_j` (docs/design.md §12). With a [`ObserverConfig`] the
//! intermediary control is realised as `F − sat(d̂)` (docs/disturbance.md).

use nalgebra::{Matrix3, Vector3};

use super::attitude::{self, AttitudeError, BetaRates};
use super::disturbance::{self, ObserverConfig, ObserverState};
use super::extraction::{self, Extraction, ExtractionError};
use super::gains::{GainError, Gains};
use super::graph::FormationGraph;
use super::quat::Quat;
use super::reference::RefSample;
use super::translational as tr;

type V3 = Vector3<f64>;
type M3 = Matrix3<f64>;

/// What the law knows of a vehicle's body.
#[derive(Debug, Clone, PartialEq)]
pub struct VehicleModel {
    pub mass_kg: f64,
    /// Body FRD inertia `I_f`, kg·m² (torque mode only).
    pub inertia_kgm2: M3,
    /// Largest thrust, N: the normalised thrust is `T / T_max`.
    pub thrust_max_n: f64,
}

/// One vehicle's measurement: exactly what the law may read (docs/design.md §5).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Measurement {
    /// Position in the common NED frame, m.
    pub p_m: V3,
    /// Attitude (body to NED, the paper's `(q, η)`).
    pub q: Quat,
    /// Body FRD rate, rad/s.
    pub omega_radps: V3,
    /// How long before the end of the step (or the instant of an evaluation) the position was
    /// sampled, s; negative for a sample taken after it (a sub-step of a late tick). `None`:
    /// sampled at the step's start and held over it. Only the ramp model's comparison uses it
    /// (docs/disturbance.md §2).
    pub position_age_s: Option<f64>,
}

impl Measurement {
    pub fn is_finite(&self) -> bool {
        self.p_m.iter().all(|x| x.is_finite())
            && self.q.v.iter().all(|x| x.is_finite())
            && self.q.eta.is_finite()
            && self.omega_radps.iter().all(|x| x.is_finite())
    }
}

/// The controller state of one vehicle: `θ, θ̇, ψ` of (13)-(14), `ξ̂, u` of (21), and the
/// disturbance observer's state (which stays at its engagement value when the observer is off).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct CtrlState {
    pub theta: V3,
    pub theta_dot: V3,
    pub psi: V3,
    pub xi_hat: V3,
    pub u: V3,
    pub obs: ObserverState,
}

impl CtrlState {
    /// The state at engagement (docs/design.md §8): `θ = θ̇ = 0`, `u = 0`, `ξ̂ = ξ = p`, `ψ = ξ`.
    pub fn engage(p_m: &V3) -> Self {
        Self {
            theta: V3::zeros(),
            theta_dot: V3::zeros(),
            psi: *p_m,
            xi_hat: *p_m,
            u: V3::zeros(),
            obs: ObserverState::engage(p_m, &V3::zeros()),
        }
    }

    /// `self + h d`.
    #[inline]
    pub fn add_scaled(&self, d: &CtrlState, h: f64) -> CtrlState {
        CtrlState {
            theta: self.theta + d.theta * h,
            theta_dot: self.theta_dot + d.theta_dot * h,
            psi: self.psi + d.psi * h,
            xi_hat: self.xi_hat + d.xi_hat * h,
            u: self.u + d.u * h,
            obs: ObserverState {
                p_hat: self.obs.p_hat + d.obs.p_hat * h,
                v_hat: self.obs.v_hat + d.obs.v_hat * h,
                d_hat: self.obs.d_hat + d.obs.d_hat * h,
                s_hat: self.obs.s_hat + d.obs.s_hat * h,
                tilt_loss_mps2: self.obs.tilt_loss_mps2 + d.obs.tilt_loss_mps2 * h,
            },
        }
    }

    pub fn is_finite(&self) -> bool {
        [
            self.theta,
            self.theta_dot,
            self.psi,
            self.xi_hat,
            self.u,
            self.obs.p_hat,
            self.obs.v_hat,
            self.obs.d_hat,
            self.obs.s_hat,
        ]
        .iter()
        .all(|v| v.iter().all(|x| x.is_finite()))
            && self.obs.tilt_loss_mps2.is_finite()
    }
}

/// What the law needs of the reference and the formation at one instant: every vehicle's own
/// reference `v_dj` and its derivatives, and the offsets `δ_j(t)`.
pub trait Plan {
    /// Fills `refs[j]` and `offsets[j]` for law time `t_s`; `offsets` arrives holding the graph's
    /// fixed offsets, which a plan without a formation change leaves as they are.
    fn sample_into(&self, t_s: f64, refs: &mut [RefSample], offsets: &mut [V3]);
}

/// One reference for every vehicle and the graph's fixed offsets: the paper's setting.
pub struct Common<F>(pub F);

impl<F: Fn(f64) -> RefSample> Plan for Common<F> {
    fn sample_into(&self, t_s: f64, refs: &mut [RefSample], _offsets: &mut [V3]) {
        refs.fill((self.0)(t_s));
    }
}

/// Which output stage runs (docs/design.md §6.7).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum OutputMode {
    /// Torque (24), with `Ψ1`, the exact `β̇` and the measured `Ω` in (21): the paper's law.
    Torque,
    /// Body-rate setpoint `ω_c = R(q̃) ω_d + β` and thrust `T`, with `Ω = 0` in (21).
    Rate,
}

/// Everything the law computes for one vehicle at one instant.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Eval {
    /// `ξ = p − θ`, eq. (10).
    pub xi: V3,
    /// `F`, eq. (13).
    pub f: V3,
    /// `Ḟ` (Appendix).
    pub f_dot: V3,
    /// `sat(d̂)`: the disturbance estimate the realised control compensates (zero when off).
    pub d_comp: V3,
    /// The intermediary control realised through thrust and attitude, `F − sat(d̂)`.
    pub f_cmd: V3,
    /// The observer's state derivative (zero when off).
    pub obs_dot: ObserverState,
    /// `T`, eq. (6), N.
    pub thrust_n: f64,
    /// `q_d`, eq. (7).
    pub q_d: Quat,
    /// `Ξ(F)`, eq. (9).
    pub xi_mat: M3,
    /// `ω_d = Ξ(F) Ḟ`, eq. (9).
    pub omega_d: V3,
    /// `q̃, R(q̃), ω̃, q̄`, eqs. (17), (19).
    pub att: AttitudeError,
    /// `β`, eq. (27).
    pub beta: V3,
    /// `Ω = ω̃ − β`: in rate mode the inner loop's tracking error (it is not fed back).
    pub omega_err: V3,
    /// `θ̈`, eq. (13).
    pub theta_ddot: V3,
    /// `ψ̇`, eq. (14).
    pub psi_dot: V3,
    /// `ξ̃ = ξ̂ − ξ`, eq. (21).
    pub xi_tilde: V3,
    /// `ẑ = ξ̂̇ = u − L_p ξ̃`, eq. (21).
    pub z_hat: V3,
    /// `f(q, q_d)`, eq. (4).
    pub f_att: V3,
    /// `Φ = F − θ̈ − (T/m) f`, after eq. (21).
    pub phi: V3,
    /// `Ψ2`, eq..
    pub psi2: M3,
    /// `u̇`, eq. (21).
    pub u_dot: V3,
    /// `Ψ1`, eq. (A-1) (torque mode).
    pub psi1: V3,
    /// `β̇`, exact (torque mode).
    pub beta_dot: V3,
    /// `H`, after eq. (20) (torque mode).
    pub h: V3,
    /// `τ`, eq. (24) (torque mode), N·m.
    pub tau: V3,
    /// `ω_c = R(q̃) ω_d + β` (rate mode), rad/s body FRD.
    pub rate_sp: V3,
    extraction: Extraction,
    sat: tr::Saturations,
    r_q: M3,
}

impl Default for Eval {
    fn default() -> Self {
        let z = V3::zeros();
        let m = M3::zeros();
        Eval {
            xi: z,
            f: z,
            f_dot: z,
            d_comp: z,
            f_cmd: z,
            obs_dot: ObserverState::default(),
            thrust_n: 0.0,
            q_d: Quat::IDENTITY,
            xi_mat: m,
            omega_d: z,
            att: AttitudeError {
                q_tilde: Quat::IDENTITY,
                r_tilde: M3::identity(),
                omega_tilde: z,
                q_bar: V3::new(0.0, 0.0, -1.0),
            },
            beta: z,
            omega_err: z,
            theta_ddot: z,
            psi_dot: z,
            xi_tilde: z,
            z_hat: z,
            f_att: z,
            phi: z,
            psi2: m,
            u_dot: z,
            psi1: z,
            beta_dot: z,
            h: z,
            tau: z,
            rate_sp: z,
            extraction: Extraction {
                thrust_n: 0.0,
                q_d: Quat::IDENTITY,
                gamma1: 0.0,
                gamma2: 0.0,
            },
            sat: tr::Saturations::default(),
            r_q: M3::identity(),
        }
    }
}

impl Eval {
    /// `χ = I_f R(q̃) Ψ2`, after eq. (20) (the evaluation itself only needs its products).
    pub fn chi(&self, model: &VehicleModel) -> M3 {
        attitude::chi(&model.inertia_kgm2, &self.att.r_tilde, &self.psi2)
    }

    /// The time derivative of the controller state this evaluation implies.
    #[inline]
    pub fn state_dot(&self, s: &CtrlState) -> CtrlState {
        CtrlState {
            theta: s.theta_dot,
            theta_dot: self.theta_ddot,
            psi: self.psi_dot,
            xi_hat: self.z_hat,
            u: self.u_dot,
            obs: self.obs_dot,
        }
    }
}

/// Why an evaluation could not be completed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum LawError {
    #[error("{vehicles} vehicles in the graph but {models} vehicle models")]
    ModelCount { vehicles: usize, models: usize },
    #[error("{what}: expected {expected} entries, got {got}")]
    Length {
        what: &'static str,
        expected: usize,
        got: usize,
    },
    #[error("vehicle model {vehicle}: mass, inertia and T_max must be finite and positive")]
    BadModel { vehicle: usize },
    #[error(transparent)]
    Gains(#[from] GainError),
    #[error("vehicle {vehicle}: {source}")]
    Extraction {
        vehicle: usize,
        source: ExtractionError,
    },
    #[error("vehicle {vehicle}: controller state became non-finite")]
    NonFinite { vehicle: usize },
    #[error(transparent)]
    Observer(#[from] disturbance::ObserverError),
    #[error(
        "the disturbance estimate is available in rate mode only (its F̈ would need a velocity)"
    )]
    ObserverInTorqueMode,
}

/// The formation law with its scratch space.
#[derive(Debug, Clone)]
pub struct FormationLaw {
    graph: FormationGraph,
    gains: Gains,
    models: Vec<VehicleModel>,
    observer: Option<ObserverConfig>,
    active: Vec<bool>,
    evals: Vec<Eval>,
    /// `χᵀΩ` per vehicle (torque mode).
    chi_t_omega: Vec<V3>,
    /// `ẑ + L_v ξ̃` per vehicle (torque mode).
    z_lv: Vec<V3>,
    k: [Vec<CtrlState>; 4],
    stage: Vec<CtrlState>,
    /// The states a step integrates into; committed only when every active vehicle succeeded.
    next: Vec<CtrlState>,
    refs: Vec<RefSample>,
    offsets: Vec<V3>,
    /// The thrust each vehicle flies until the next setpoint: the last committed evaluation's,
    /// clamped as it is sent (NaN before one). The disturbance estimate's model input.
    flown_thrust_n: Vec<f64>,
}

/// The per-vehicle inputs of one evaluation besides measurements and states.
struct Inputs<'a> {
    mode: OutputMode,
    refs: &'a [RefSample],
    offsets: &'a [V3],
    flown_thrust_n: &'a [f64],
    /// How far into the step this evaluation is, s (0 at a step's start).
    elapsed_s: f64,
    /// The step's length, s (0 for an evaluation alone).
    step_s: f64,
}

impl FormationLaw {
    pub fn new(
        graph: FormationGraph,
        gains: Gains,
        models: Vec<VehicleModel>,
    ) -> Result<Self, LawError> {
        gains.validate()?;
        let n = graph.len();
        if models.len() != n {
            return Err(LawError::ModelCount {
                vehicles: n,
                models: models.len(),
            });
        }
        for (i, m) in models.iter().enumerate() {
            let ok = m.mass_kg.is_finite()
                && m.mass_kg > 0.0
                && m.thrust_max_n > 0.0
                && !m.thrust_max_n.is_nan()
                && m.inertia_kgm2.iter().all(|x| x.is_finite())
                && (0..3).all(|a| m.inertia_kgm2[(a, a)] > 0.0);
            if !ok {
                return Err(LawError::BadModel { vehicle: i });
            }
        }
        let blank = || vec![CtrlState::default(); n];
        Ok(Self {
            offsets: graph.offsets().to_vec(),
            graph,
            gains,
            models,
            observer: None,
            active: vec![true; n],
            evals: vec![Eval::default(); n],
            chi_t_omega: vec![V3::zeros(); n],
            z_lv: vec![V3::zeros(); n],
            k: [blank(), blank(), blank(), blank()],
            stage: blank(),
            next: blank(),
            refs: vec![RefSample::default(); n],
            flown_thrust_n: vec![f64::NAN; n],
        })
    }

    pub fn len(&self) -> usize {
        self.graph.len()
    }

    pub fn is_empty(&self) -> bool {
        self.graph.is_empty()
    }

    pub fn graph(&self) -> &FormationGraph {
        &self.graph
    }

    /// Replaces the graph (edges, gains `kjk`, offsets `δ_j`); it must have the same vehicles.
    pub fn set_graph(&mut self, graph: FormationGraph) -> Result<(), LawError> {
        if graph.len() != self.graph.len() {
            return Err(LawError::ModelCount {
                vehicles: graph.len(),
                models: self.models.len(),
            });
        }
        self.graph = graph;
        Ok(())
    }

    pub fn gains(&self) -> &Gains {
        &self.gains
    }

    /// Replaces the gains (validated as at construction).
    pub fn set_gains(&mut self, gains: Gains) -> Result<(), LawError> {
        gains.validate()?;
        self.gains = gains;
        Ok(())
    }

    pub fn models(&self) -> &[VehicleModel] {
        &self.models
    }

    /// Switches the disturbance estimate on (rate mode only) or off.
    pub fn set_observer(&mut self, observer: Option<ObserverConfig>) -> Result<(), LawError> {
        if let Some(o) = &observer {
            o.validate(self.gains.g_mps2, f64::INFINITY)?;
        }
        self.observer = observer;
        Ok(())
    }

    pub fn observer(&self) -> Option<&ObserverConfig> {
        self.observer.as_ref()
    }

    /// Takes a vehicle in or out of the law; edges to inactive vehicles are ignored, so each
    /// remaining component keeps its own formation.
    pub fn set_active(&mut self, vehicle: usize, active: bool) {
        self.active[vehicle] = active;
        if active {
            self.flown_thrust_n[vehicle] = f64::NAN;
        }
    }

    pub fn active(&self) -> &[bool] {
        &self.active
    }

    /// The thrust each vehicle flies until the next setpoint, as the disturbance estimate takes
    /// it (NaN before a first evaluation), N.
    pub fn flown_thrust_n(&self) -> &[f64] {
        &self.flown_thrust_n
    }

    /// Sets the thrust vehicle `vehicle` flies until the next setpoint. The law remembers it from
    /// its last step; a caller that replays the loop from states of its own (a linearisation,
    /// which steps from many perturbed states in turn) must hand it over with the state, or each
    /// step would see the thrust the previous, unrelated one sent.
    pub fn set_flown_thrust_n(&mut self, vehicle: usize, thrust_n: f64) {
        self.flown_thrust_n[vehicle] = thrust_n;
    }

    /// The last evaluation of every vehicle (entries of inactive vehicles are stale; after a
    /// failed call every entry is).
    pub fn evals(&self) -> &[Eval] {
        &self.evals
    }

    /// The offsets `δ_j` of the last evaluation (the graph's own unless a plan moved them).
    pub fn offsets(&self) -> &[V3] {
        &self.offsets
    }

    /// The per-vehicle references of the last evaluation.
    pub fn references(&self) -> &[RefSample] {
        &self.refs
    }

    fn check_lengths(&self, meas: &[Measurement], states: &[CtrlState]) -> Result<(), LawError> {
        let n = self.len();
        if meas.len() != n {
            return Err(LawError::Length {
                what: "measurements",
                expected: n,
                got: meas.len(),
            });
        }
        if states.len() != n {
            return Err(LawError::Length {
                what: "controller states",
                expected: n,
                got: states.len(),
            });
        }
        Ok(())
    }

    /// Evaluates the law for every active vehicle at one instant with one reference for all and
    /// the graph's offsets (the paper's setting); results in [`Self::evals`].
    pub fn evaluate(
        &mut self,
        mode: OutputMode,
        r: &RefSample,
        meas: &[Measurement],
        states: &[CtrlState],
    ) -> Result<(), LawError> {
        let r = *r;
        self.evaluate_plan(mode, 0.0, &Common(move |_| r), meas, states)
    }

    /// Evaluates the law for every active vehicle at law time `t_s` of `plan`.
    pub fn evaluate_plan<P: Plan + ?Sized>(
        &mut self,
        mode: OutputMode,
        t_s: f64,
        plan: &P,
        meas: &[Measurement],
        states: &[CtrlState],
    ) -> Result<(), LawError> {
        self.check_lengths(meas, states)?;
        self.sample_plan(plan, t_s);
        self.evaluate_at(mode, meas, states, 0.0, 0.0)?;
        self.note_flown_thrust();
        Ok(())
    }

    /// The setpoints of the last evaluation are what the vehicles fly next.
    fn note_flown_thrust(&mut self) {
        for j in 0..self.len() {
            if self.active[j] {
                self.flown_thrust_n[j] = self.evals[j]
                    .thrust_n
                    .clamp(0.0, self.models[j].thrust_max_n);
            }
        }
    }

    fn sample_plan<P: Plan + ?Sized>(&mut self, plan: &P, t_s: f64) {
        self.offsets.copy_from_slice(self.graph.offsets());
        plan.sample_into(t_s, &mut self.refs, &mut self.offsets);
    }

    /// Evaluates `states` with the plan sample held in `self.refs`/`self.offsets`.
    fn evaluate_at(
        &mut self,
        mode: OutputMode,
        meas: &[Measurement],
        states: &[CtrlState],
        elapsed_s: f64,
        step_s: f64,
    ) -> Result<(), LawError> {
        if mode == OutputMode::Torque && self.observer.is_some() {
            return Err(LawError::ObserverInTorqueMode);
        }
        evaluate_into(
            &self.graph,
            &self.gains,
            &self.models,
            self.observer.as_ref(),
            &self.active,
            &Inputs {
                mode,
                refs: &self.refs,
                offsets: &self.offsets,
                flown_thrust_n: &self.flown_thrust_n,
                elapsed_s,
                step_s,
            },
            meas,
            states,
            &mut self.evals,
            &mut self.chi_t_omega,
            &mut self.z_lv,
        )
    }

    /// Advances the controller state of every active vehicle by `dt_s` from law time `t_s` with
    /// classical RK4 in rate mode (`Ω = 0` in (21)), the measurements held over the step
    /// (docs/design.md §8), then evaluates the law at the new state so that [`Self::evals`] holds
    /// the setpoints for `t_s + dt_s`.
    ///
    /// Atomic: the step integrates into scratch space and `states` changes only if every active
    /// vehicle succeeded, so a caller that takes a failing vehicle out can retry from the same
    /// `t_s` without integrating the others twice.
    pub fn step_rate<P: Plan + ?Sized>(
        &mut self,
        t_s: f64,
        dt_s: f64,
        plan: &P,
        meas: &[Measurement],
        states: &mut [CtrlState],
    ) -> Result<(), LawError> {
        self.check_lengths(meas, states)?;
        let n = self.len();
        let h = dt_s;
        let stage_times = [t_s, t_s + 0.5 * h, t_s + 0.5 * h, t_s + h];
        let stage_scales = [0.0, 0.5 * h, 0.5 * h, h];
        for s in 0..4 {
            // Stages 2 and 3 share their instant: sample the plan once for both.
            if s != 2 {
                self.sample_plan(plan, stage_times[s]);
            }
            if s == 0 {
                self.stage.copy_from_slice(states);
            } else {
                let (prev, scale) = (&self.k[s - 1], stage_scales[s]);
                for j in 0..n {
                    self.stage[j] = states[j].add_scaled(&prev[j], scale);
                }
            }
            let stage = std::mem::take(&mut self.stage);
            let r = self.evaluate_at(OutputMode::Rate, meas, &stage, stage_scales[s], h);
            self.stage = stage;
            r?;
            for j in 0..n {
                self.k[s][j] = self.evals[j].state_dot(&self.stage[j]);
            }
        }
        for j in 0..n {
            let x = &states[j];
            if !self.active[j] {
                self.next[j] = *x;
                continue;
            }
            let [k1, k2, k3, k4] = [&self.k[0][j], &self.k[1][j], &self.k[2][j], &self.k[3][j]];
            let next = x
                .add_scaled(k1, h / 6.0)
                .add_scaled(k2, h / 3.0)
                .add_scaled(k3, h / 3.0)
                .add_scaled(k4, h / 6.0);
            if !next.is_finite() {
                return Err(LawError::NonFinite { vehicle: j });
            }
            self.next[j] = next;
        }
        let next = std::mem::take(&mut self.next);
        let r = self.evaluate_at(OutputMode::Rate, meas, &next, h, h);
        if r.is_ok() {
            states.copy_from_slice(&next);
            self.note_flown_thrust();
        }
        self.next = next;
        r
    }
}

/// The evaluation itself, on borrowed parts so that [`FormationLaw::step_rate`] can reuse its
/// buffers.
#[allow(clippy::too_many_arguments)]
fn evaluate_into(
    graph: &FormationGraph,
    gains: &Gains,
    models: &[VehicleModel],
    observer: Option<&ObserverConfig>,
    active: &[bool],
    inputs: &Inputs<'_>,
    meas: &[Measurement],
    states: &[CtrlState],
    evals: &mut [Eval],
    chi_t_omega: &mut [V3],
    z_lv: &mut [V3],
) -> Result<(), LawError> {
    let g = gains;
    let n = graph.len();
    let mode = inputs.mode;
    for j in 0..n {
        if active[j] {
            evals[j].xi = meas[j].p_m - states[j].theta;
        }
    }
    for j in 0..n {
        if !active[j] {
            continue;
        }
        let s = &states[j];
        let m = &meas[j];
        let model = &models[j];
        let r = &inputs.refs[j];
        let xi = evals[j].xi;
        let mut formation_sum = V3::zeros();
        for &(k, kjk) in graph.neighbours(j) {
            if active[k] {
                let delta_jk = inputs.offsets[j] - inputs.offsets[k];
                formation_sum += (xi - evals[k].xi - delta_jk) * kjk;
            }
        }
        let sat = tr::Saturations::new(&s.theta, &s.theta_dot);
        let big_theta = tr::big_theta(g.k_theta1, g.k_theta2, &sat);
        let f = tr::intermediary_f(&r.v_dot, &big_theta);
        let theta_ddot = tr::theta_ddot(&big_theta, g.k_d, &xi, &s.psi, &formation_sum);
        let psi_dot = tr::psi_dot(&r.v, g.lambda, &xi, &s.psi);
        let f_dot = tr::f_dot(
            &r.v_ddot,
            g.k_theta1,
            g.k_theta2,
            &sat,
            &s.theta_dot,
            &theta_ddot,
        );
        // The realised control: F − sat(d̂ + ℓ e3). Its rate takes from the estimate at most ŝ,
        // the ramp model's own estimate of ḋ: the rest of d̂̇ is the observer's innovation, which
        // the held measurement (a tick and a latency older than p̂) biases with the speed, and
        // fed forward as a body rate that tilts the vehicle. Without ŝ the compensation reaches
        // the attitude only through the attitude loop's feedback, late by its lag; with it, a
        // noisy estimate's noise reaches the attitude too, hence the option
        // (docs/disturbance.md §3).
        let (d_comp, f_cmd, f_cmd_dot) = match observer {
            Some(o) => {
                let raw = s.obs.d_hat + V3::new(0.0, 0.0, s.obs.tilt_loss_mps2);
                let d_comp = disturbance::saturate(&raw, o.max_mps2);
                let f_cmd_dot = if o.rate_feedforward {
                    f_dot - disturbance::saturate_rate(&raw, &s.obs.s_hat, o.max_mps2)
                } else {
                    f_dot
                };
                (d_comp, f - d_comp, f_cmd_dot)
            }
            None => (V3::zeros(), f, f_dot),
        };
        let ex = extraction::extract(&f_cmd, model.mass_kg, g.g_mps2)
            .map_err(|source| LawError::Extraction { vehicle: j, source })?;
        let xi_mat = extraction::xi(&f_cmd, &ex);
        let omega_d = xi_mat * f_cmd_dot;
        let att = attitude::attitude_error(&ex.q_d, &m.q, &m.omega_radps, &omega_d);
        let r_q = m.q.rot();
        let beta = attitude::beta(
            g.k_beta,
            g.k_q,
            model.mass_kg,
            ex.thrust_n,
            &att,
            &r_q,
            &s.u,
            &r.v,
        );
        let omega_err = att.omega_tilde - beta;
        let xi_tilde = s.xi_hat - xi;
        let z_hat = s.u - xi_tilde * g.l_p;
        let f_att = attitude::f_attitude(&r_q, &ex.q_d);
        // Φ keeps the designed F: the plant sees F_cmd + d ≈ F once d̂ = d.
        let phi = f - theta_ddot - f_att * (ex.thrust_n / model.mass_kg);
        let psi2 = attitude::psi2(g.k_theta2, &xi_mat, &sat.h_theta_dot);
        let obs_dot = match observer {
            Some(o) => {
                // The thrust the vehicle flies over this step is the one sent after the last
                // (clamped as sent), not this stage's: matching them removes a tick of model
                // error from d̂ (docs/disturbance.md §3).
                let flown = inputs.flown_thrust_n[j];
                let thrust_n = if flown.is_finite() {
                    flown
                } else {
                    ex.thrust_n.clamp(0.0, model.thrust_max_n)
                };
                let a_c = disturbance::commanded_accel(g.g_mps2, thrust_n, model.mass_kg, &r_q);
                // How old the sample is at this evaluation's instant.
                let held_s = match m.position_age_s {
                    Some(age_s) => inputs.elapsed_s - inputs.step_s + age_s,
                    None => inputs.elapsed_s,
                };
                let mut d = disturbance::state_dot(o, &s.obs, &m.p_m, held_s, &a_c);
                d.tilt_loss_mps2 = disturbance::tilt_loss_dot(
                    s.obs.tilt_loss_mps2,
                    ex.thrust_n / model.mass_kg,
                    &f_att,
                );
                d
            }
            None => ObserverState::default(),
        };
        let e = &mut evals[j];
        e.f = f;
        e.f_dot = f_dot;
        e.d_comp = d_comp;
        e.f_cmd = f_cmd;
        e.obs_dot = obs_dot;
        e.thrust_n = ex.thrust_n;
        e.q_d = ex.q_d;
        e.xi_mat = xi_mat;
        e.omega_d = omega_d;
        e.att = att;
        e.beta = beta;
        e.omega_err = omega_err;
        e.theta_ddot = theta_ddot;
        e.psi_dot = psi_dot;
        e.xi_tilde = xi_tilde;
        e.z_hat = z_hat;
        e.f_att = f_att;
        e.phi = phi;
        e.psi2 = psi2;
        e.extraction = ex;
        e.sat = sat;
        e.r_q = r_q;
        if mode == OutputMode::Rate {
            e.rate_sp = att.r_tilde * omega_d + beta;
        }
        // Eq. (21) with Ω = 0 in rate mode (docs/design.md §7).
        chi_t_omega[j] = match mode {
            OutputMode::Torque => {
                attitude::chi_t_mul(&model.inertia_kgm2, &att.r_tilde, &psi2, &omega_err)
            }
            OutputMode::Rate => V3::zeros(),
        };
        z_lv[j] = z_hat + xi_tilde * g.l_v;
    }
    for j in 0..n {
        if !active[j] {
            continue;
        }
        let mut coupling = chi_t_omega[j] * g.k_d;
        let mut formation_term = V3::zeros();
        for &(k, kjk) in graph.neighbours(j) {
            if active[k] {
                coupling += (chi_t_omega[j] - chi_t_omega[k]) * kjk;
                formation_term += (z_lv[j] - z_lv[k]) * kjk;
            }
        }
        let e = &mut evals[j];
        // Eq. (21).
        e.u_dot = e.phi + coupling - e.xi_tilde * (g.l_v * g.l_v);
        if mode == OutputMode::Torque {
            torque_stage(
                g,
                &models[j],
                &inputs.refs[j],
                &meas[j],
                &states[j],
                e,
                &z_lv[j],
                &formation_term,
            );
        }
    }
    Ok(())
}

/// `Ψ1`, `β̇`, `H` and `τ` (24) for one vehicle whose other quantities are already in `e`.
#[allow(clippy::too_many_arguments)]
#[inline]
fn torque_stage(
    g: &Gains,
    model: &VehicleModel,
    r: &RefSample,
    m: &Measurement,
    s: &CtrlState,
    e: &mut Eval,
    z_lv: &V3,
    formation_term: &V3,
) {
    let (g1_dot, _) = extraction::gamma_dots(&e.f, &e.f_dot, &e.extraction, g.g_mps2);
    let xi_dot = extraction::xi_dot(&e.f, &e.f_dot, &e.extraction, g.g_mps2);
    let f_ddot_known = tr::f_ddot_known(
        &r.v,
        &r.v_dddot,
        g.k_theta1,
        g.k_theta2,
        g.k_d,
        &e.sat,
        &s.theta_dot,
        &e.theta_ddot,
        &e.psi_dot,
    );
    let psi1 = attitude::psi1(&xi_dot, &e.f_dot, &e.xi_mat, &f_ddot_known);
    let r_q = e.r_q;
    let rates = BetaRates {
        thrust_dot: model.mass_kg * g1_dot,
        u_dot: e.u_dot,
        v_d_dot: r.v_dot,
        omega: m.omega_radps,
    };
    let beta_dot = attitude::beta_dot(
        g.k_beta,
        g.k_q,
        model.mass_kg,
        e.thrust_n,
        &e.att,
        &r_q,
        &s.u,
        &r.v,
        &rates,
    );
    let h = attitude::h_term(
        &model.inertia_kgm2,
        &m.omega_radps,
        &e.att,
        &e.omega_d,
        &psi1,
        &beta_dot,
    );
    let own_term = z_lv - r.v;
    e.psi1 = psi1;
    e.beta_dot = beta_dot;
    e.h = h;
    let chi_term = attitude::chi_mul(
        &model.inertia_kgm2,
        &e.att.r_tilde,
        &e.psi2,
        &(own_term * g.k_d + formation_term),
    );
    e.tau = attitude::torque(
        &h,
        g.k_q,
        g.k_omega,
        &e.att.q_tilde,
        &e.omega_err,
        &chi_term,
    );
}
