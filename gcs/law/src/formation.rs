//! The whole law for a formation: one evaluation of every stage for every vehicle (translational
//! (13)-(14), extraction (6)-(9), attitude error (17), dynamic system (21), `β` (27), then either
//! the torque (24) or the rate setpoint of docs/design.md §7), and the RK4 step of the controller
//! state used by the service in rate mode.
//!
//! Stateful in the way PX4's `PositionControl` is: it keeps scratch buffers and the active mask,
//! while the per-stage math lives in the stateless sibling modules. Inputs are positions,
//! attitudes and body rates only; there is no velocity anywhere in its signature.
//!
//! A rate-mode step computes only the state derivative at its RK4 stages and the full
//! evaluation once, at the new state; with [`FormationLaw::set_threads`] its passes over the
//! vehicles are split among worker threads with the same results to the bit
//! (docs/performance.md, "Law step").
//!
//! Every vehicle may fly its own reference `v_dj` with moving offsets `δ_j(t)` (a [`Plan`]): a
//! formation change blended over time is the paper's closed loop in the coordinates
//! `p_j − δ_j(t)` with `v_dj = v_d + δ̇_j` (docs/design.md §12). With a [`ObserverConfig`] the
//! intermediary control is realised as `F − sat(d̂)` (docs/disturbance.md).

use std::sync::Arc;

use nalgebra::{Matrix3, Vector3};
use rayon::prelude::*;
use rayon::ThreadPool;

use super::attitude::{self, AttitudeError, BetaRates};
use super::disturbance::{self, ObserverConfig, ObserverState};
use super::extraction::{self, Extraction, ExtractionError};
use super::gains::{GainError, Gains};
use super::graph::FormationGraph;
use super::quat::Quat;
use super::reference::RefSample;
use super::translational as tr;

/// The evaluation context of a `FormationLaw` (`$law`) over its measurements, plan samples and
/// times. A macro, not a method: it borrows the law's fields one by one, beside the mutable
/// borrows of its scratch space that the stage functions take at the same time.
macro_rules! law_ctx {
    ($law:ident, $meas:expr, $refs:expr, $offsets:expr, $elapsed_s:expr, $step_s:expr) => {
        Ctx {
            graph: &$law.graph,
            gains: &$law.gains,
            models: &$law.models,
            observer: $law.observer.as_ref(),
            active: &$law.active,
            refs: $refs,
            offsets: $offsets,
            flown_thrust_n: &$law.flown_thrust_n,
            meas: $meas,
            elapsed_s: $elapsed_s,
            step_s: $step_s,
        }
    };
}

/// The plan samples RK4 stage `$s` evaluates at: the step's start, its middle (stages 1 and 2),
/// its end.
macro_rules! stage_plan {
    ($law:ident, $s:expr) => {
        match $s {
            0 => (&$law.stage_refs[0], &$law.stage_offsets[0]),
            1 | 2 => (&$law.stage_refs[1], &$law.stage_offsets[1]),
            _ => (&$law.refs, &$law.offsets),
        }
    };
}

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

    /// The velocity the law's states imply over a step of `h_s` that began with `ξ̂` at
    /// `xi_hat_before` and ended in `self`: the step's increment of `ξ̂` (which follows
    /// `ξ = p − θ`) plus `θ̇`, from the states only (never a measured velocity). The increment
    /// averages `ξ̂̇` over the step; `ẑ = ξ̂̇` read at the step's end is biased by `L_p` times the
    /// measurement's age times the speed, and `u` by `L_p d/L_v²` under an unmodelled
    /// acceleration `d`. What the service and an agent show as `v_est`.
    pub fn velocity_estimate(&self, xi_hat_before: &V3, h_s: f64) -> V3 {
        (self.xi_hat - xi_hat_before) / h_s + self.theta_dot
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
    /// The `θ, θ̇` that `sat` was computed from: the next step starts from the state this
    /// evaluation was made at, and its first stage takes `sat` instead of six `tanh` again.
    sat_of: Option<[V3; 2]>,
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
            sat_of: None,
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
    #[error("the law's worker threads: {0}")]
    Threads(String),
    #[error("vehicle {vehicle} is not in the law, or its step is not under way")]
    NotStepped { vehicle: usize },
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
    /// `ξ` of every vehicle at the evaluation or RK4 stage under way.
    xi: Vec<V3>,
    /// `ξ` of the next RK4 stage.
    xi_next: Vec<V3>,
    /// `R(q)ᵀ e3` of every measured attitude, over a step.
    z_body: Vec<V3>,
    /// The state of the RK4 stage under way.
    stage: Vec<CtrlState>,
    /// The RK4 sum the step integrates into; committed only when every active vehicle succeeded.
    acc: Vec<CtrlState>,
    refs: Vec<RefSample>,
    offsets: Vec<V3>,
    /// The plan at a step's start and middle (`refs`/`offsets` hold its end).
    stage_refs: [Vec<RefSample>; 2],
    stage_offsets: [Vec<V3>; 2],
    /// The thrust each vehicle flies until the next setpoint: the last committed evaluation's,
    /// clamped as it is sent (NaN before one). The disturbance estimate's model input.
    flown_thrust_n: Vec<f64>,
    /// The worker threads of the multi-core path, none for the single-threaded one.
    pool: Option<Arc<ThreadPool>>,
    /// From how many vehicles on the pool is used.
    parallel_min_vehicles: usize,
    /// The length of the per-vehicle step under way, s.
    step_s: f64,
}

/// From how many vehicles on [`FormationLaw::set_threads`] takes effect unless
/// [`FormationLaw::set_parallel_min_vehicles`] says otherwise: below it a pass over the vehicles
/// costs less than handing it to the threads and back (docs/performance.md, "Law step").
pub const PARALLEL_MIN_VEHICLES: usize = 128;

/// Blocks per thread in a parallel pass: a few, so that work stealing evens out uneven degrees.
const BLOCKS_PER_THREAD: usize = 4;

/// The vehicles of one block of a parallel pass over `n` vehicles on `threads` threads.
fn block_len(n: usize, threads: usize) -> usize {
    n.div_ceil(threads.max(1) * BLOCKS_PER_THREAD).max(1)
}

/// The error a single pass would have returned: the one of the lowest failing block (each
/// block stops at its lowest failing vehicle).
fn lowest_error(e: Option<(usize, LawError)>) -> Result<(), LawError> {
    e.map_or(Ok(()), |(_, e)| Err(e))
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
            xi: vec![V3::zeros(); n],
            xi_next: vec![V3::zeros(); n],
            z_body: vec![V3::zeros(); n],
            stage: blank(),
            acc: blank(),
            refs: vec![RefSample::default(); n],
            stage_refs: [vec![RefSample::default(); n], vec![RefSample::default(); n]],
            stage_offsets: [vec![V3::zeros(); n], vec![V3::zeros(); n]],
            flown_thrust_n: vec![f64::NAN; n],
            pool: None,
            parallel_min_vehicles: PARALLEL_MIN_VEHICLES,
            step_s: 0.0,
        })
    }

    pub fn len(&self) -> usize {
        self.graph.len()
    }

    /// Spreads the evaluations over `threads` worker threads of the law's own pool (1: the
    /// single-threaded path, the default) once the formation has at least
    /// [`Self::parallel_min_vehicles`] vehicles. The results are the same to the bit: each
    /// vehicle's evaluation reads only its own entries and its neighbours' values of the same
    /// stage, and every sum keeps its order.
    pub fn set_threads(&mut self, threads: usize) -> Result<(), LawError> {
        if threads == 0 {
            return Err(LawError::Threads(
                "the number of threads must be at least 1".into(),
            ));
        }
        self.pool = if threads == 1 {
            None
        } else {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .thread_name(|i| format!("law-{i}"))
                .build()
                .map_err(|e| LawError::Threads(e.to_string()))?;
            Some(Arc::new(pool))
        };
        Ok(())
    }

    /// The worker threads [`Self::set_threads`] set (1: single-threaded).
    pub fn threads(&self) -> usize {
        self.pool.as_ref().map_or(1, |p| p.current_num_threads())
    }

    /// From how many vehicles on the worker threads are used ([`PARALLEL_MIN_VEHICLES`] unless
    /// set).
    pub fn set_parallel_min_vehicles(&mut self, vehicles: usize) {
        self.parallel_min_vehicles = vehicles;
    }

    pub fn parallel_min_vehicles(&self) -> usize {
        self.parallel_min_vehicles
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
        let ctx = law_ctx!(self, meas, &self.refs, &self.offsets, elapsed_s, step_s);
        for (j, xi) in self.xi.iter_mut().enumerate() {
            if ctx.active[j] {
                *xi = meas[j].p_m - states[j].theta;
            }
        }
        let pool = match &self.pool {
            Some(p) if self.graph.len() >= self.parallel_min_vehicles => Some(p),
            _ => None,
        };
        let Some(pool) = pool else {
            evaluate_block(
                &ctx,
                mode,
                states,
                &self.xi,
                0,
                &mut self.evals,
                &mut self.chi_t_omega,
                &mut self.z_lv,
            )?;
            if mode == OutputMode::Torque {
                coupling_block(
                    &ctx,
                    states,
                    &self.chi_t_omega,
                    &self.z_lv,
                    0,
                    &mut self.evals,
                );
            }
            return Ok(());
        };
        let b = block_len(self.graph.len(), pool.current_num_threads());
        let xi = &self.xi;
        let (evals, chi_t_omega, z_lv) = (&mut self.evals, &mut self.chi_t_omega, &mut self.z_lv);
        pool.install(|| {
            lowest_error(
                evals
                    .par_chunks_mut(b)
                    .zip(chi_t_omega.par_chunks_mut(b))
                    .zip(z_lv.par_chunks_mut(b))
                    .enumerate()
                    .filter_map(|(bi, ((e, c), z))| {
                        evaluate_block(&ctx, mode, states, xi, bi * b, e, c, z)
                            .err()
                            .map(|err| (bi, err))
                    })
                    .min_by_key(|(bi, _)| *bi),
            )
        })?;
        if mode == OutputMode::Torque {
            let (chi_t_omega, z_lv) = (&self.chi_t_omega, &self.z_lv);
            pool.install(|| {
                evals
                    .par_chunks_mut(b)
                    .enumerate()
                    .for_each(|(bi, e)| coupling_block(&ctx, states, chi_t_omega, z_lv, bi * b, e))
            });
        }
        Ok(())
    }

    /// Advances the controller state of every active vehicle by `dt_s` from law time `t_s` with
    /// classical RK4 in rate mode (`Ω = 0` in (21)), the measurements held over the step
    /// (docs/design.md §8), then evaluates the law at the new state so that [`Self::evals`] holds
    /// the setpoints for `t_s + dt_s`.
    ///
    /// Atomic: the step integrates into scratch space and `states` changes only if every active
    /// vehicle succeeded, so a caller that takes a failing vehicle out can retry from the same
    /// `t_s` without integrating the others twice.
    ///
    /// The four stages compute only the state derivative (in rate mode nothing of (21) needs
    /// `Ξ(F)`, `q̃`, `β` or `Ψ2`), fold it into the sum `x + h/6 k1 + h/3 k2 + h/3 k3 + h/6 k4`
    /// as it comes, in that order, and form the next stage's state at once: the same operations
    /// in the same order as four full evaluations would do, so the same bits (docs/performance.md).
    pub fn step_rate<P: Plan + ?Sized>(
        &mut self,
        t_s: f64,
        dt_s: f64,
        plan: &P,
        meas: &[Measurement],
        states: &mut [CtrlState],
    ) -> Result<(), LawError> {
        self.check_lengths(meas, states)?;
        let h = dt_s;
        // The plan at the stages' three instants, in order, before any work: the stages may run
        // on the worker threads, which the plan need not be shareable with. Stages 2 and 3 share
        // their instant; the step's end stays in `refs`/`offsets` for the final evaluation.
        for (i, t) in [t_s, t_s + 0.5 * h].into_iter().enumerate() {
            self.stage_offsets[i].copy_from_slice(self.graph.offsets());
            plan.sample_into(t, &mut self.stage_refs[i], &mut self.stage_offsets[i]);
        }
        self.sample_plan(plan, t_s + h);
        let pool = match &self.pool {
            Some(p) if self.graph.len() >= self.parallel_min_vehicles => Some(p.clone()),
            _ => None,
        };
        match pool {
            // One hand-over to the pool for the whole step: the passes inside it then split
            // among threads already awake.
            Some(pool) => pool.install(|| self.integrate(Some(&pool), h, meas, states)),
            None => self.integrate(None, h, meas, states),
        }
    }

    /// The four stages of [`Self::step_rate`], its checks, the final evaluation and the commit,
    /// with the plan already sampled.
    fn integrate(
        &mut self,
        pool: Option<&ThreadPool>,
        h: f64,
        meas: &[Measurement],
        states: &mut [CtrlState],
    ) -> Result<(), LawError> {
        let stage_scales = [0.0, 0.5 * h, 0.5 * h, h];
        let weights = [h / 6.0, h / 3.0, h / 3.0, h / 6.0];
        for (j, m) in meas.iter().enumerate() {
            // R(q)ᵀ e3, the third row of R(q): all the stages need of the measured attitude.
            self.z_body[j] = m.q.rot().row(2).transpose();
            if self.active[j] {
                self.xi[j] = m.p_m - states[j].theta;
            }
        }
        for s in 0..4 {
            let (refs, offsets) = stage_plan!(self, s);
            let ctx = law_ctx!(self, meas, refs, offsets, stage_scales[s], h);
            let rk = RkStage {
                states,
                xi: &self.xi,
                z_body: &self.z_body,
                weight: weights[s],
                next_scale: stage_scales.get(s + 1).copied(),
                last: if s == 0 { Some(&self.evals) } else { None },
            };
            match pool {
                None => rk_stage_block(
                    &ctx,
                    &rk,
                    0,
                    &mut self.acc,
                    &mut self.stage,
                    &mut self.xi_next,
                )?,
                Some(pool) => {
                    let b = block_len(self.graph.len(), pool.current_num_threads());
                    let (acc, stage, xi_next) = (&mut self.acc, &mut self.stage, &mut self.xi_next);
                    pool.install(|| {
                        lowest_error(
                            acc.par_chunks_mut(b)
                                .zip(stage.par_chunks_mut(b))
                                .zip(xi_next.par_chunks_mut(b))
                                .enumerate()
                                .filter_map(|(bi, ((a, st), xn))| {
                                    rk_stage_block(&ctx, &rk, bi * b, a, st, xn)
                                        .err()
                                        .map(|err| (bi, err))
                                })
                                .min_by_key(|(bi, _)| *bi),
                        )
                    })?;
                }
            }
            std::mem::swap(&mut self.xi, &mut self.xi_next);
        }
        for (j, next) in self.acc.iter().enumerate() {
            if self.active[j] && !next.is_finite() {
                return Err(LawError::NonFinite { vehicle: j });
            }
        }
        let next = std::mem::take(&mut self.acc);
        let r = self.evaluate_at(OutputMode::Rate, meas, &next, h, h);
        if r.is_ok() {
            states.copy_from_slice(&next);
            self.note_flown_thrust();
        }
        self.acc = next;
        r
    }
}

/// A rate-mode step of one vehicle alone ([`FormationLaw::begin_vehicle_step`]): how far it is.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VehicleStep {
    vehicle: usize,
    /// RK4 stages integrated (0..=4); 5 once the new state is committed.
    done: usize,
    /// The step's length, s.
    dt_s: f64,
}

impl VehicleStep {
    pub fn vehicle(&self) -> usize {
        self.vehicle
    }

    /// The step's length, s.
    pub fn dt_s(&self) -> f64 {
        self.dt_s
    }

    /// Exchanges of `ξ` the step still needs: one per RK4 stage, then the new state's.
    pub fn remaining_exchanges(&self) -> usize {
        VEHICLE_STEP_EXCHANGES - self.done
    }
}

/// Exchanges of `ξ` with the neighbours in one per-vehicle step: each of the four RK4 stages
/// reads the neighbours' `ξ` of the same stage in (13), and the evaluation at the new state
/// reads theirs at the new state.
pub const VEHICLE_STEP_EXCHANGES: usize = 5;

/// The per-vehicle form of [`FormationLaw::step_rate`] for the decentralised mode: vehicle `j`
/// steps from its own measurement and state and its neighbours' `ξ_k` only, which is all the
/// paper's law (13) couples it by in rate mode. The formation step is one RK4 over the whole
/// formation, so each of its stages reads the neighbours' `ξ` of that same stage; a per-vehicle
/// step gives the same bits only if it gets those, hence [`VEHICLE_STEP_EXCHANGES`] exchanges
/// per step. A neighbour whose `ξ` is missing at an exchange is left out of that stage's sum,
/// as an inactive neighbour is.
///
/// Only entry `j` of `meas` and `states` is read or written; the other entries may hold
/// anything. The law's other vehicles' scratch entries are left as they are.
impl FormationLaw {
    /// Starts a step of vehicle `j` by `dt_s` from law time `t_s`: samples the plan and returns
    /// `ξ_j` of the first RK4 stage, to be sent to the neighbours.
    pub fn begin_vehicle_step<P: Plan + ?Sized>(
        &mut self,
        j: usize,
        t_s: f64,
        dt_s: f64,
        plan: &P,
        meas: &[Measurement],
        states: &[CtrlState],
    ) -> Result<(VehicleStep, V3), LawError> {
        self.check_lengths(meas, states)?;
        if j >= self.len() || !self.active[j] {
            return Err(LawError::NotStepped { vehicle: j });
        }
        self.step_s = dt_s;
        for (i, t) in [t_s, t_s + 0.5 * dt_s].into_iter().enumerate() {
            self.stage_offsets[i].copy_from_slice(self.graph.offsets());
            plan.sample_into(t, &mut self.stage_refs[i], &mut self.stage_offsets[i]);
        }
        self.sample_plan(plan, t_s + dt_s);
        self.z_body[j] = meas[j].q.rot().row(2).transpose();
        self.xi[j] = meas[j].p_m - states[j].theta;
        Ok((
            VehicleStep {
                vehicle: j,
                done: 0,
                dt_s,
            },
            self.xi[j],
        ))
    }

    /// One exchange of `step`: `neighbour_xi[i]` is the `ξ` of the `i`-th neighbour of
    /// [`FormationGraph::neighbours`] at this exchange (`None`: not received). Returns `ξ_j` for
    /// the next exchange, or `None` once the step is done: `states[j]` then holds the new state
    /// and [`Self::evals`]`[j]` the setpoints for `t_s + dt_s`. Atomic as the formation step:
    /// `states[j]` changes only when the last exchange succeeds.
    pub fn advance_vehicle_step(
        &mut self,
        step: &mut VehicleStep,
        meas: &[Measurement],
        states: &mut [CtrlState],
        neighbour_xi: &[Option<V3>],
    ) -> Result<Option<V3>, LawError> {
        self.check_lengths(meas, states)?;
        let j = step.vehicle;
        self.check_degree(j, neighbour_xi)?;
        if step.done >= VEHICLE_STEP_EXCHANGES {
            return Err(LawError::NotStepped { vehicle: j });
        }
        let mask = self.install_neighbour_xi(j, neighbour_xi);
        let r = self.vehicle_exchange(step, meas, states);
        self.restore_active(j, &mask);
        r
    }

    /// The per-vehicle calls take one `ξ` (or `None`) per neighbour of `j`, in the graph's order.
    fn check_degree(&self, j: usize, neighbour_xi: &[Option<V3>]) -> Result<(), LawError> {
        let degree = self.graph.neighbours(j).len();
        if neighbour_xi.len() != degree {
            return Err(LawError::Length {
                what: "neighbour ξ",
                expected: degree,
                got: neighbour_xi.len(),
            });
        }
        Ok(())
    }

    /// Puts the neighbours' received `ξ` where the formation step reads them; a missing one is
    /// left out of the sums by marking it inactive. Returns the neighbours' activity before,
    /// for [`Self::restore_active`] once the call is done.
    fn install_neighbour_xi(&mut self, j: usize, neighbour_xi: &[Option<V3>]) -> Vec<bool> {
        let mask = self
            .graph
            .neighbours(j)
            .iter()
            .map(|&(k, _)| self.active[k])
            .collect();
        for (&(k, _), xi) in self.graph.neighbours(j).iter().zip(neighbour_xi) {
            match xi {
                Some(xi) => self.xi[k] = *xi,
                None => self.active[k] = false,
            }
        }
        mask
    }

    fn restore_active(&mut self, j: usize, mask: &[bool]) {
        for (&(k, _), was) in self.graph.neighbours(j).iter().zip(mask) {
            self.active[k] = *was;
        }
    }

    /// Evaluates vehicle `j` alone in rate mode at law time `t_s` (the first setpoints at
    /// engagement, before any step), from its own entries and its neighbours' `ξ` at this
    /// instant (`None`: not received, left out as in [`Self::advance_vehicle_step`]): what
    /// [`Self::evaluate_plan`] gives vehicle `j`, to the bit.
    pub fn evaluate_vehicle<P: Plan + ?Sized>(
        &mut self,
        j: usize,
        t_s: f64,
        plan: &P,
        meas: &[Measurement],
        states: &[CtrlState],
        neighbour_xi: &[Option<V3>],
    ) -> Result<(), LawError> {
        self.check_lengths(meas, states)?;
        if j >= self.len() || !self.active[j] {
            return Err(LawError::NotStepped { vehicle: j });
        }
        self.check_degree(j, neighbour_xi)?;
        self.sample_plan(plan, t_s);
        let mask = self.install_neighbour_xi(j, neighbour_xi);
        self.xi[j] = meas[j].p_m - states[j].theta;
        let one = j..j + 1;
        let ctx = law_ctx!(self, meas, &self.refs, &self.offsets, 0.0, 0.0);
        let r = evaluate_block(
            &ctx,
            OutputMode::Rate,
            states,
            &self.xi,
            j,
            &mut self.evals[one.clone()],
            &mut self.chi_t_omega[one.clone()],
            &mut self.z_lv[one],
        );
        self.restore_active(j, &mask);
        r?;
        self.flown_thrust_n[j] = self.evals[j]
            .thrust_n
            .clamp(0.0, self.models[j].thrust_max_n);
        Ok(())
    }

    fn vehicle_exchange(
        &mut self,
        step: &mut VehicleStep,
        meas: &[Measurement],
        states: &mut [CtrlState],
    ) -> Result<Option<V3>, LawError> {
        let j = step.vehicle;
        let h = self.step_s;
        let one = j..j + 1;
        if step.done < 4 {
            let s = step.done;
            let stage_scales = [0.0, 0.5 * h, 0.5 * h, h];
            let weights = [h / 6.0, h / 3.0, h / 3.0, h / 6.0];
            let (refs, offsets) = stage_plan!(self, s);
            let ctx = law_ctx!(self, meas, refs, offsets, stage_scales[s], h);
            let rk = RkStage {
                states,
                xi: &self.xi,
                z_body: &self.z_body,
                weight: weights[s],
                next_scale: stage_scales.get(s + 1).copied(),
                last: if s == 0 { Some(&self.evals) } else { None },
            };
            rk_stage_block(
                &ctx,
                &rk,
                j,
                &mut self.acc[one.clone()],
                &mut self.stage[one.clone()],
                &mut self.xi_next[one],
            )?;
            step.done += 1;
            if step.done < 4 {
                self.xi[j] = self.xi_next[j];
                return Ok(Some(self.xi[j]));
            }
            if !self.acc[j].is_finite() {
                return Err(LawError::NonFinite { vehicle: j });
            }
            self.xi[j] = meas[j].p_m - self.acc[j].theta;
            return Ok(Some(self.xi[j]));
        }
        let old = states[j];
        states[j] = self.acc[j];
        let ctx = law_ctx!(self, meas, &self.refs, &self.offsets, h, h);
        let r = evaluate_block(
            &ctx,
            OutputMode::Rate,
            states,
            &self.xi,
            j,
            &mut self.evals[one.clone()],
            &mut self.chi_t_omega[one.clone()],
            &mut self.z_lv[one],
        );
        if let Err(e) = r {
            states[j] = old;
            return Err(e);
        }
        self.flown_thrust_n[j] = self.evals[j]
            .thrust_n
            .clamp(0.0, self.models[j].thrust_max_n);
        step.done = VEHICLE_STEP_EXCHANGES;
        Ok(None)
    }
}

/// What every vehicle's evaluation at one instant reads besides its own state.
struct Ctx<'a> {
    graph: &'a FormationGraph,
    gains: &'a Gains,
    models: &'a [VehicleModel],
    observer: Option<&'a ObserverConfig>,
    active: &'a [bool],
    refs: &'a [RefSample],
    offsets: &'a [V3],
    flown_thrust_n: &'a [f64],
    meas: &'a [Measurement],
    /// How far into the step this evaluation is, s (0 at a step's start).
    elapsed_s: f64,
    /// The step's length, s (0 for an evaluation alone).
    step_s: f64,
}

impl Ctx<'_> {
    /// `Σ_k kjk (ξ_jk − δ_jk)` over the active neighbours of `j`, eq. (13).
    #[inline(always)]
    fn formation_sum(&self, j: usize, xi: &V3, xi_all: &[V3]) -> V3 {
        let mut sum = V3::zeros();
        for &(k, kjk) in self.graph.neighbours(j) {
            if self.active[k] {
                let delta_jk = self.offsets[j] - self.offsets[k];
                sum += (xi - xi_all[k] - delta_jk) * kjk;
            }
        }
        sum
    }
}

/// The stages of the law before the extraction for vehicle `j` at state `s`: (13)-(14) and the
/// realised control `F − sat(d̂ + ℓ e3)` (docs/disturbance.md §3).
struct Pre {
    sat: tr::Saturations,
    f: V3,
    theta_ddot: V3,
    psi_dot: V3,
    /// `d̂ + ℓ e3` before saturation.
    raw_d: V3,
    d_comp: V3,
    f_cmd: V3,
}

#[inline(always)]
fn pre(
    ctx: &Ctx<'_>,
    j: usize,
    s: &CtrlState,
    xi: &V3,
    formation_sum: &V3,
    last: Option<&Eval>,
) -> Pre {
    let g = ctx.gains;
    let r = &ctx.refs[j];
    let same_bits = |a: &V3, b: &V3| {
        a.iter()
            .zip(b.iter())
            .all(|(x, y)| x.to_bits() == y.to_bits())
    };
    let sat = match last {
        Some(Eval {
            sat,
            sat_of: Some([theta, theta_dot]),
            ..
        }) if same_bits(theta, &s.theta) && same_bits(theta_dot, &s.theta_dot) => *sat,
        _ => tr::Saturations::new(&s.theta, &s.theta_dot),
    };
    let big_theta = tr::big_theta(g.k_theta1, g.k_theta2, &sat);
    let f = tr::intermediary_f(&r.v_dot, &big_theta);
    let theta_ddot = tr::theta_ddot(&big_theta, g.k_d, xi, &s.psi, formation_sum);
    let psi_dot = tr::psi_dot(&r.v, g.lambda, xi, &s.psi);
    let (raw_d, d_comp, f_cmd) = match ctx.observer {
        Some(o) => {
            let raw = s.obs.d_hat + V3::new(0.0, 0.0, s.obs.tilt_loss_mps2);
            let d_comp = disturbance::saturate(&raw, o.max_mps2);
            (raw, d_comp, f - d_comp)
        }
        None => (V3::zeros(), V3::zeros(), f),
    };
    Pre {
        sat,
        f,
        theta_ddot,
        psi_dot,
        raw_d,
        d_comp,
        f_cmd,
    }
}

/// Thrust and desired attitude (6)-(7) of vehicle `j` from its realised control.
#[inline(always)]
fn extract(ctx: &Ctx<'_>, j: usize, f_cmd: &V3) -> Result<Extraction, LawError> {
    extraction::extract(f_cmd, ctx.models[j].mass_kg, ctx.gains.g_mps2)
        .map_err(|source| LawError::Extraction { vehicle: j, source })
}

/// What both the state derivative and the full evaluation need of one vehicle.
struct Core {
    pre: Pre,
    ex: Extraction,
    xi_tilde: V3,
    z_hat: V3,
    f_att: V3,
    phi: V3,
    obs_dot: ObserverState,
}

impl Core {
    /// `u̇` of (21) in rate mode (`Ω = 0`).
    #[inline(always)]
    fn rate_u_dot(&self, g: &Gains) -> V3 {
        // The coupling χᵀΩ terms are exactly +0 in rate mode; adding them keeps a −0 of Φ at
        // +0 as the torque mode's form does, so that both modes share the same bits.
        self.phi + V3::zeros() - self.xi_tilde * (g.l_v * g.l_v)
    }

    /// The controller state's derivative in rate mode, as [`Eval::state_dot`] gives it.
    #[inline(always)]
    fn rate_state_dot(&self, g: &Gains, s: &CtrlState) -> CtrlState {
        CtrlState {
            theta: s.theta_dot,
            theta_dot: self.pre.theta_ddot,
            psi: self.pre.psi_dot,
            xi_hat: self.z_hat,
            u: self.rate_u_dot(g),
            obs: self.obs_dot,
        }
    }
}

/// The stages after the extraction up to `Φ` and the observer's derivative for vehicle `j` at
/// state `s`: `f(q, q_d)` (4), `ξ̃`, `ẑ` and `Φ` of (21). `z_body` is `R(q)ᵀ e3` of the measured
/// attitude.
#[inline(always)]
fn post(
    ctx: &Ctx<'_>,
    j: usize,
    s: &CtrlState,
    xi: &V3,
    pre: Pre,
    ex: Extraction,
    z_body: &V3,
) -> Core {
    let g = ctx.gains;
    let model = &ctx.models[j];
    let m = &ctx.meas[j];
    let xi_tilde = s.xi_hat - xi;
    let z_hat = s.u - xi_tilde * g.l_p;
    // f(q, q_d) = (R(q)ᵀ − R(q_d)ᵀ) e3, eq. (4).
    let f_att = z_body - ex.q_d.rot_t_e3();
    // Φ keeps the designed F: the plant sees F_cmd + d ≈ F once d̂ = d.
    let phi = pre.f - pre.theta_ddot - f_att * (ex.thrust_n / model.mass_kg);
    let obs_dot = match ctx.observer {
        Some(o) => {
            // The thrust the vehicle flies over this step is the one sent after the last
            // (clamped as sent), not this stage's: matching them removes a tick of model
            // error from d̂ (docs/disturbance.md §3).
            let flown = ctx.flown_thrust_n[j];
            let thrust_n = if flown.is_finite() {
                flown
            } else {
                ex.thrust_n.clamp(0.0, model.thrust_max_n)
            };
            let a_c = disturbance::commanded_accel_z(g.g_mps2, thrust_n, model.mass_kg, z_body);
            // How old the sample is at this evaluation's instant.
            let held_s = match m.position_age_s {
                Some(age_s) => ctx.elapsed_s - ctx.step_s + age_s,
                None => ctx.elapsed_s,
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
    Core {
        pre,
        ex,
        xi_tilde,
        z_hat,
        f_att,
        phi,
        obs_dot,
    }
}

/// What one RK4 stage reads besides [`Ctx`].
struct RkStage<'a> {
    /// The states at the step's start.
    states: &'a [CtrlState],
    /// `ξ` of this stage's states.
    xi: &'a [V3],
    /// `R(q)ᵀ e3` of every measured attitude.
    z_body: &'a [V3],
    /// This stage's weight in the RK4 sum.
    weight: f64,
    /// The next stage's offset from the step's start in units of its derivative, none after
    /// the last.
    next_scale: Option<f64>,
    /// The last evaluation of every vehicle, given for the first stage only (see [`Eval`]'s
    /// `sat_of`).
    last: Option<&'a [Eval]>,
}

/// Vehicles a stage takes through each phase together: the extraction's chain of square roots
/// and divisions is long, and with several vehicles' chains side by side the core overlaps
/// them instead of waiting on each (docs/performance.md).
const BATCH: usize = 8;

/// One RK4 stage for the vehicles `j0..j0 + acc.len()`: their state derivative at `stage`,
/// added to `acc` with the stage's weight, and the next stage's state and `ξ` from it. Reads
/// only the vehicle's own entries and its neighbours' `ξ` of this stage; stops at the lowest
/// vehicle whose extraction fails.
fn rk_stage_block(
    ctx: &Ctx<'_>,
    rk: &RkStage<'_>,
    j0: usize,
    acc: &mut [CtrlState],
    stage: &mut [CtrlState],
    xi_next: &mut [V3],
) -> Result<(), LawError> {
    let g = ctx.gains;
    let n = acc.len();
    // The first stage is at the step's start: it reads the states themselves and starts the sum
    // from them, instead of copies made for it.
    let first = rk.last.is_some();
    let mut b0 = 0;
    while b0 < n {
        let b1 = (b0 + BATCH).min(n);
        let mut pres: [Option<Pre>; BATCH] = Default::default();
        for i in b0..b1 {
            let j = j0 + i;
            if ctx.active[j] {
                let xi = rk.xi[j];
                let formation_sum = ctx.formation_sum(j, &xi, rk.xi);
                let last = rk.last.map(|e| &e[j]);
                let st = if first { &rk.states[j] } else { &stage[i] };
                pres[i - b0] = Some(pre(ctx, j, st, &xi, &formation_sum, last));
            } else if first {
                // An inactive vehicle's state is committed as it is.
                acc[i] = rk.states[j];
            }
        }
        let mut exs: [Option<Extraction>; BATCH] = [None; BATCH];
        for i in b0..b1 {
            if let Some(p) = &pres[i - b0] {
                exs[i - b0] = Some(extract(ctx, j0 + i, &p.f_cmd)?);
            }
        }
        for i in b0..b1 {
            let (Some(p), Some(ex)) = (pres[i - b0].take(), exs[i - b0]) else {
                continue;
            };
            let j = j0 + i;
            let st = if first { &rk.states[j] } else { &stage[i] };
            let c = post(ctx, j, st, &rk.xi[j], p, ex, &rk.z_body[j]);
            let k = c.rate_state_dot(g, st);
            acc[i] = if first { st } else { &acc[i] }.add_scaled(&k, rk.weight);
            if let Some(scale) = rk.next_scale {
                stage[i] = rk.states[j].add_scaled(&k, scale);
                xi_next[i] = ctx.meas[j].p_m - stage[i].theta;
            }
        }
        b0 = b1;
    }
    Ok(())
}

/// The full evaluation of the vehicles `j0..j0 + evals.len()` given every vehicle's `ξ`; in
/// torque mode it leaves `u̇` and the torque to [`coupling_block`], which needs every vehicle's
/// `χᵀΩ` and `ẑ + L_v ξ̃` (written here).
#[allow(clippy::too_many_arguments)]
fn evaluate_block(
    ctx: &Ctx<'_>,
    mode: OutputMode,
    states: &[CtrlState],
    xi_all: &[V3],
    j0: usize,
    evals: &mut [Eval],
    chi_t_omega: &mut [V3],
    z_lv: &mut [V3],
) -> Result<(), LawError> {
    let g = ctx.gains;
    for (i, e) in evals.iter_mut().enumerate() {
        let j = j0 + i;
        if !ctx.active[j] {
            continue;
        }
        let s = &states[j];
        let m = &ctx.meas[j];
        let model = &ctx.models[j];
        let r = &ctx.refs[j];
        let xi = xi_all[j];
        let formation_sum = ctx.formation_sum(j, &xi, xi_all);
        let r_q = m.q.rot();
        let p = pre(ctx, j, s, &xi, &formation_sum, None);
        let ex = extract(ctx, j, &p.f_cmd)?;
        let c = post(ctx, j, s, &xi, p, ex, &r_q.row(2).transpose());
        let f_dot = tr::f_dot(
            &r.v_ddot,
            g.k_theta1,
            g.k_theta2,
            &c.pre.sat,
            &s.theta_dot,
            &c.pre.theta_ddot,
        );
        // The rate of F_cmd takes from the estimate at most ŝ, the ramp model's own estimate
        // of ḋ: the rest of d̂̇ is the observer's innovation, which the held measurement (a tick
        // and a latency older than p̂) biases with the speed, and fed forward as a body rate
        // that tilts the vehicle. Without ŝ the compensation reaches the attitude only through
        // the attitude loop's feedback, late by its lag; with it, a noisy estimate's noise
        // reaches the attitude too, hence the option (docs/disturbance.md §3).
        let f_cmd_dot = match ctx.observer {
            Some(o) if o.rate_feedforward => {
                f_dot - disturbance::saturate_rate(&c.pre.raw_d, &s.obs.s_hat, o.max_mps2)
            }
            _ => f_dot,
        };
        let xi_mat = extraction::xi(&c.pre.f_cmd, &c.ex);
        let omega_d = xi_mat * f_cmd_dot;
        let att = attitude::attitude_error(&c.ex.q_d, &m.q, &m.omega_radps, &omega_d);
        let beta = attitude::beta(
            g.k_beta,
            g.k_q,
            model.mass_kg,
            c.ex.thrust_n,
            &att,
            &r_q,
            &s.u,
            &r.v,
        );
        let omega_err = att.omega_tilde - beta;
        let psi2 = attitude::psi2(g.k_theta2, &xi_mat, &c.pre.sat.h_theta_dot);
        e.xi = xi;
        e.f = c.pre.f;
        e.f_dot = f_dot;
        e.d_comp = c.pre.d_comp;
        e.f_cmd = c.pre.f_cmd;
        e.obs_dot = c.obs_dot;
        e.thrust_n = c.ex.thrust_n;
        e.q_d = c.ex.q_d;
        e.xi_mat = xi_mat;
        e.omega_d = omega_d;
        e.att = att;
        e.beta = beta;
        e.omega_err = omega_err;
        e.theta_ddot = c.pre.theta_ddot;
        e.psi_dot = c.pre.psi_dot;
        e.xi_tilde = c.xi_tilde;
        e.z_hat = c.z_hat;
        e.f_att = c.f_att;
        e.phi = c.phi;
        e.psi2 = psi2;
        e.extraction = c.ex;
        e.sat = c.pre.sat;
        e.sat_of = Some([s.theta, s.theta_dot]);
        e.r_q = r_q;
        match mode {
            OutputMode::Rate => {
                e.rate_sp = att.r_tilde * omega_d + beta;
                // Eq. (21) with Ω = 0 (docs/design.md §7): no neighbour term.
                e.u_dot = c.rate_u_dot(g);
            }
            OutputMode::Torque => {
                chi_t_omega[i] =
                    attitude::chi_t_mul(&model.inertia_kgm2, &att.r_tilde, &psi2, &omega_err);
                z_lv[i] = c.z_hat + c.xi_tilde * g.l_v;
            }
        }
    }
    Ok(())
}

/// Torque mode: `u̇` of (21) with the neighbours' `χᵀΩ`, and the torque (24), for the vehicles
/// `j0..j0 + evals.len()`.
fn coupling_block(
    ctx: &Ctx<'_>,
    states: &[CtrlState],
    chi_t_omega: &[V3],
    z_lv: &[V3],
    j0: usize,
    evals: &mut [Eval],
) {
    let g = ctx.gains;
    for (i, e) in evals.iter_mut().enumerate() {
        let j = j0 + i;
        if !ctx.active[j] {
            continue;
        }
        let mut coupling = chi_t_omega[j] * g.k_d;
        let mut formation_term = V3::zeros();
        for &(k, kjk) in ctx.graph.neighbours(j) {
            if ctx.active[k] {
                coupling += (chi_t_omega[j] - chi_t_omega[k]) * kjk;
                formation_term += (z_lv[j] - z_lv[k]) * kjk;
            }
        }
        // Eq. (21).
        e.u_dot = e.phi + coupling - e.xi_tilde * (g.l_v * g.l_v);
        torque_stage(
            g,
            &ctx.models[j],
            &ctx.refs[j],
            &ctx.meas[j],
            &states[j],
            e,
            &z_lv[j],
            &formation_term,
        );
    }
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
