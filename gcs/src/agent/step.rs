//! One vehicle's law in the decentralised mode: its own measurement and controller state, its
//! neighbours' `ξ` as received, and a rate-mode step in one of two forms. No clock and no
//! sockets of its own: the caller says the law time and owns the loop, so the same code runs in
//! lockstep tests and in `gcs agent`.
//!
//! - Five exchanges per step (`FormationLaw::begin_vehicle_step`, [`Agent::exchange`]): at each
//!   exchange the agent uses each neighbour's newest fresh `ξ`, whichever exchange it is from.
//!   With no delay that is the neighbour's `ξ` of the same RK4 stage, and the step equals the
//!   centralised one to the bit; possible in lockstep, not over a network at 50 Hz.
//! - One exchange per tick ([`Agent::begin_step`], [`Agent::receive`], [`Agent::end_step`]): the
//!   agent publishes only `ξ = p − θ` at the tick, and every RK4 stage uses each neighbour's
//!   newest `ξ` carried to the tick's law time along the plan's `v_dk` (docs/design.md §16.4:
//!   the law holds the measurement over the step, so the tick, not the stage, is the instant
//!   the neighbour's `ξ` must be carried to).
//!
//! A neighbour with nothing fresher than the allowed age is left out of the sum, as missing
//! telemetry leaves a vehicle out of the law. Engagement puts the vehicle's error from its place
//! in the formation into `θ`, as the centralised service does (docs/design.md §8).

use gcs_law::{
    Common, CtrlState, FormationLaw, LawError, Measurement, Plan, RefSample, VehicleStep,
};
use nalgebra::Vector3;

use super::neighbours::Neighbours;
use super::plan::{AgentPlan, PlanAsk, ASK_MAGIC, PLAN_ASK_GAP_S, PLAN_MAGIC};
use super::state::{FleetError, Internals, LawState, EXCHANGES, INTERNALS_EVERY};
use super::transport::{StateTransport, TransportError};

type V3 = Vector3<f64>;

/// Why an agent's step failed.
#[derive(Debug, thiserror::Error)]
pub enum AgentError {
    #[error(transparent)]
    Law(#[from] LawError),
    #[error(transparent)]
    Transport(#[from] TransportError),
    #[error("fleet id: {0}")]
    Fleet(#[from] FleetError),
    #[error("vehicle {vehicle} is not in a formation of {vehicles}")]
    NoSuchVehicle { vehicle: usize, vehicles: usize },
    #[error("no step under way")]
    NoStep,
    #[error("the agent has no plan of its own (Agent::set_plan)")]
    NoPlan,
    #[error("vehicle {0}'s measurement is not finite")]
    Measurement(usize),
}

/// One vehicle's law, stepped from its own entries and its neighbours' messages.
pub struct Agent<T: StateTransport> {
    fleet: String,
    vehicle: usize,
    law: FormationLaw,
    transport: T,
    neighbours: Neighbours,
    /// Only entry `vehicle` is meaningful: the law's per-vehicle step reads no other.
    meas: Vec<Measurement>,
    states: Vec<CtrlState>,
    step: Option<(VehicleStep, u64, f64)>,
    seq: u64,
    scratch: Vec<Option<V3>>,
    extrapolation: Extrapolation,
    /// The plan the station's messages change, when the agent has one ([`Agent::set_plan`]).
    plan: Option<AgentPlan>,
    /// Plan messages received with no plan of its own to apply them to.
    plans_ignored: u64,
    /// The newest plan a [`PlanAsk`] addressed to this vehicle asked for, not answered yet.
    asked_for: Option<u64>,
    plan_asks: PlanAsks,
    /// The newest plan's sequence number, as published in the law state: kept apart from
    /// `plan`, which the planned steps take out while they publish.
    plan_seq: Option<u64>,
    /// `ξ̂` at the step's start, and the law's velocity estimate from the last step (as the
    /// central service's: the step's increment of `ξ̂` plus `θ̇`; `None` until a step ends).
    xi_hat_before: V3,
    v_est: Option<V3>,
    /// Plan samples for carrying neighbours' `ξ` along `v_dk` (whole-formation arrays).
    refs: Vec<RefSample>,
    offsets: Vec<V3>,
}

/// An agent's part in bringing the fleet's newest plan back ([`Agent::exchange_plans`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlanAsks {
    /// Asks sent for a plan a neighbour has and this agent does not.
    pub sent: u64,
    /// Asks addressed to this vehicle answered with its newest plan.
    pub answered: u64,
    /// Asks addressed to another vehicle or fleet (heard on the plan key, not for us).
    pub others: u64,
    /// Asks that do not decode.
    pub undecodable: u64,
    last_ask_s: f64,
    last_answer_s: f64,
}

impl Default for PlanAsks {
    fn default() -> Self {
        Self {
            sent: 0,
            answered: 0,
            others: 0,
            undecodable: 0,
            last_ask_s: f64::NEG_INFINITY,
            last_answer_s: f64::NEG_INFINITY,
        }
    }
}

/// How, in the one-exchange step, a neighbour's newest `ξ_k` (law time `t_k`) is carried to the
/// instants the step reads it at (docs/design.md §16.4). In the formation `ξ̇_k → v_dk`, the
/// plan's velocity of vehicle `k` (`v_d + δ̇_k`), which every agent knows.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Extrapolation {
    /// `ξ_k` as received.
    Hold,
    /// `ξ_k + ∫_{t_k}^{t} v_dk` with `t` the tick the step starts from, for every stage: the
    /// law holds the measurement over the step, so the centralised stages see a neighbour's
    /// `ξ` move only by `−θ̇_k` (which vanishes in the formation), not by `v_dk`.
    #[default]
    ToTick,
    /// `ξ_k + ∫_{t_k}^{τ} v_dk` with `τ` each stage's own law time (measured worse: it moves the
    /// neighbour with the formation while the vehicle's own held position does not).
    ToStage,
}

/// `∫_a^b v_dk dt` by Simpson's rule on the plan's samples (error `O((b − a)⁵)`); zero, to
/// the bit, when `a = b`.
fn reference_integral<P: Plan + ?Sized>(
    plan: &P,
    k: usize,
    a: f64,
    b: f64,
    graph_offsets: &[V3],
    refs: &mut [RefSample],
    offsets: &mut [V3],
) -> V3 {
    if a == b {
        return V3::zeros();
    }
    let mut v = |t: f64| {
        offsets.copy_from_slice(graph_offsets);
        plan.sample_into(t, refs, offsets);
        refs[k].v
    };
    (v(a) + v(0.5 * (a + b)) * 4.0 + v(b)) * ((b - a) / 6.0)
}

impl<T: StateTransport> Agent<T> {
    /// `law` is the whole formation's law (graph, gains, models, observer) as the centralised
    /// service builds it; the agent steps only `vehicle` with it. A neighbour's state older
    /// than `max_age_s` of law time is treated as missing.
    pub fn new(
        fleet: &str,
        vehicle: usize,
        law: FormationLaw,
        transport: T,
        max_age_s: f64,
    ) -> Result<Self, AgentError> {
        let n = law.len();
        if vehicle >= n {
            return Err(AgentError::NoSuchVehicle {
                vehicle,
                vehicles: n,
            });
        }
        let indices = law
            .graph()
            .neighbours(vehicle)
            .iter()
            .map(|&(k, _)| k)
            .collect();
        let placeholder = Measurement {
            p_m: V3::zeros(),
            q: gcs_law::Quat::IDENTITY,
            omega_radps: V3::zeros(),
            position_age_s: None,
        };
        Ok(Self {
            neighbours: Neighbours::new(fleet, vehicle as u16, indices, max_age_s)?,
            fleet: fleet.to_string(),
            vehicle,
            law,
            transport,
            meas: vec![placeholder; n],
            states: vec![CtrlState::default(); n],
            step: None,
            seq: 0,
            scratch: Vec::new(),
            extrapolation: Extrapolation::default(),
            plan: None,
            plans_ignored: 0,
            asked_for: None,
            plan_asks: PlanAsks::default(),
            plan_seq: None,
            xi_hat_before: V3::zeros(),
            v_est: None,
            refs: vec![RefSample::default(); n],
            offsets: vec![V3::zeros(); n],
        })
    }

    /// Engages at law time `t_s` and measurement `m` in the agent's own plan
    /// ([`Self::set_plan`]) or, without one, with the graph's fixed offsets and `v_d = 0` (the
    /// disturbance estimate's `v̂`): [`Self::engage_in`].
    pub fn engage(&mut self, t_s: f64, m: Measurement) -> Result<(), AgentError> {
        match self.plan.take() {
            Some(plan) => {
                let r = self.engage_in(t_s, &plan, m);
                self.plan = Some(plan);
                r
            }
            None => self.engage_in(t_s, &Common(|_| RefSample::default()), m),
        }
    }

    /// Engages at law time `t_s` and measurement `m` with the vehicle's error from its place in
    /// `plan`'s formation in `θ`, as the centralised service does (`Controller::engage_states`,
    /// docs/design.md §8; `θ = 0` puts the whole error into `θ̈` and tipped vehicles over):
    /// `ξ̂ = ψ = ξ` = its place, `θ = p − ξ`, `v̂ = v_dj(t_s)`. Its place is where its
    /// neighbours already in the law put it, `Σ kjk (ξ_k + δ_j − δ_k) / Σ kjk` with each `ξ_k`
    /// carried to `t_s` along `v_dk`; with none, the vehicles engaging together (those whose
    /// [`Self::announce`] it holds, fresh) are fitted as a group from what it knows,
    /// `ξ_j = c + δ_j` with `c` the mean of its own and those neighbours' `p − δ`; alone, its
    /// own position (`θ = 0`, no formation error to carry). Published as step 0's last exchange
    /// so that the neighbours can evaluate their first setpoints ([`Self::evaluate_engaged`]).
    pub fn engage_in<P: Plan + ?Sized>(
        &mut self,
        t_s: f64,
        plan: &P,
        m: Measurement,
    ) -> Result<(), AgentError> {
        let j = self.vehicle;
        if !m.is_finite() {
            return Err(AgentError::Measurement(j));
        }
        self.v_est = None;
        self.offsets.copy_from_slice(self.law.graph().offsets());
        plan.sample_into(t_s, &mut self.refs, &mut self.offsets);
        let (offsets_now, v_dj) = (self.offsets.clone(), self.refs[j].v);
        let graph_offsets = self.law.graph().offsets().to_vec();
        let (mut sum, mut w) = (V3::zeros(), 0.0);
        let (mut group, mut members) = (m.p_m - offsets_now[j], 1.0);
        for (slot, &(k, kjk)) in self.law.graph().neighbours(j).iter().enumerate() {
            let Some(s) = self.neighbours.fresh(slot, t_s) else {
                continue;
            };
            if s.active {
                let xk = s.xi_m
                    + reference_integral(
                        plan,
                        k,
                        s.law_time_s,
                        t_s,
                        &graph_offsets,
                        &mut self.refs,
                        &mut self.offsets,
                    );
                sum += (xk + offsets_now[j] - offsets_now[k]) * kjk;
                w += kjk;
            } else {
                group += s.xi_m - offsets_now[k];
                members += 1.0;
            }
        }
        let place = if w > 0.0 {
            sum / w
        } else {
            group / members + offsets_now[j]
        };
        let mut s = CtrlState::engage(&m.p_m);
        s.theta = m.p_m - place;
        s.psi = place;
        s.xi_hat = place;
        s.obs.v_hat = v_dj;
        self.meas[j] = m;
        self.states[j] = s;
        self.step = None;
        self.publish(EXCHANGES - 1, t_s, place, true)
    }

    /// Publishes the vehicle's position as a state out of the law (`ξ = p`), so that neighbours
    /// engaging at the same time can fit themselves as a group with it ([`Self::engage_in`]).
    pub fn announce(&mut self, t_s: f64, m: Measurement) -> Result<(), AgentError> {
        if !m.is_finite() {
            return Err(AgentError::Measurement(self.vehicle));
        }
        // Kept so that the state carries the position the station shows (out of the law too).
        self.meas[self.vehicle] = m;
        self.publish(0, t_s, m.p_m, false)
    }

    /// The first setpoints after [`Self::engage`] and [`Self::receive`], in
    /// [`Self::law`]`.evals()[vehicle]`.
    pub fn evaluate_engaged<P: Plan + ?Sized>(
        &mut self,
        t_s: f64,
        plan: &P,
    ) -> Result<(), AgentError> {
        self.gather(t_s);
        self.law.evaluate_vehicle(
            self.vehicle,
            t_s,
            plan,
            &self.meas,
            &self.states,
            &self.scratch,
        )?;
        Ok(())
    }

    /// Each neighbour's newest fresh `ξ` at law time `t_s` into `scratch`, `None` for one
    /// missing, late or out of the law.
    fn gather(&mut self, t_s: f64) {
        self.scratch.clear();
        for slot in 0..self.neighbours.indices().len() {
            let xi = self
                .neighbours
                .fresh(slot, t_s)
                .filter(|s| s.active)
                .map(|s| s.xi_m);
            self.scratch.push(xi);
        }
    }

    /// Starts the step from law time `t_s` by `dt_s` with the measurement `m` and publishes the
    /// first exchange's `ξ`.
    pub fn begin_step<P: Plan + ?Sized>(
        &mut self,
        t_s: f64,
        dt_s: f64,
        plan: &P,
        m: Measurement,
    ) -> Result<(), AgentError> {
        if !m.is_finite() {
            return Err(AgentError::Measurement(self.vehicle));
        }
        self.meas[self.vehicle] = m;
        self.xi_hat_before = self.states[self.vehicle].xi_hat;
        let (step, xi) =
            self.law
                .begin_vehicle_step(self.vehicle, t_s, dt_s, plan, &self.meas, &self.states)?;
        self.seq += 1;
        self.step = Some((step, self.seq, t_s));
        self.publish(0, t_s, xi, true)
    }

    /// Takes in what the transport has received (before [`Self::exchange`], so that a lockstep
    /// driver can let every agent receive before any publishes the next exchange): law states
    /// into the neighbour table, plans into the agent's plan (counted and ignored without one).
    pub fn receive(&mut self) {
        let (table, plan, ignored) = (
            &mut self.neighbours,
            &mut self.plan,
            &mut self.plans_ignored,
        );
        let (asked_for, asks, fleet, own) = (
            &mut self.asked_for,
            &mut self.plan_asks,
            &self.fleet,
            self.vehicle,
        );
        self.transport.poll(&mut |b| {
            if b.get(..2) == Some(&ASK_MAGIC[..]) {
                match PlanAsk::decode(b) {
                    Ok(a) if &a.fleet == fleet && a.answerer as usize == own => {
                        *asked_for = (*asked_for).max(Some(a.seq));
                    }
                    Ok(_) => asks.others += 1,
                    Err(_) => asks.undecodable += 1,
                }
            } else if b.get(..2) == Some(&PLAN_MAGIC[..]) {
                match plan {
                    Some(p) => {
                        p.receive_bytes(b);
                    }
                    None => *ignored += 1,
                }
            } else {
                table.receive_bytes(b);
            }
        });
        if let Some(p) = &self.plan {
            self.plan_seq = p.newest_seq();
        }
    }

    /// Gives the agent a plan of its own, which the station's plan messages change
    /// ([`AgentPlan`]) and which [`Self::engage`], [`Self::begin_planned_step`],
    /// [`Self::end_planned_step`] and [`Self::evaluate_engaged_planned`] fly.
    pub fn set_plan(&mut self, plan: AgentPlan) {
        self.plan_seq = plan.newest_seq();
        self.plan = Some(plan);
    }

    pub fn plan(&self) -> Option<&AgentPlan> {
        self.plan.as_ref()
    }

    /// The agent's own plan, to advance it while the vehicle is out of the law (the fleet's
    /// mode changes at its switch time whether or not the law steps).
    pub fn plan_mut(&mut self) -> Option<&mut AgentPlan> {
        self.plan.as_mut()
    }

    /// Plan messages received while the agent had no plan of its own.
    pub fn plans_ignored(&self) -> u64 {
        self.plans_ignored
    }

    /// Where plans come back from when the station cannot send them (docs/design.md §19.4),
    /// at law time `t_s`, after [`Self::receive`]: answers an ask addressed to this vehicle
    /// with the newest plan it has, and asks a fresh neighbour whose state carries a newer plan
    /// than this agent's for it (a neighbour with that plan, in turn). Each at most once per
    /// [`PLAN_ASK_GAP_S`] of law time. Nothing without a plan of its own.
    pub fn exchange_plans(&mut self, t_s: f64) -> Result<(), AgentError> {
        let Some(plan) = &self.plan else {
            return Ok(());
        };
        let a = &mut self.plan_asks;
        if let Some(seq) = self.asked_for {
            if let Some(m) = plan.newest_plan().filter(|m| m.seq >= seq) {
                if t_s - a.last_answer_s >= PLAN_ASK_GAP_S {
                    self.asked_for = None;
                    a.last_answer_s = t_s;
                    a.answered += 1;
                    self.transport.publish_plan(m)?;
                }
            } else {
                // Asked for a plan this agent does not have (yet): nothing to answer with.
                self.asked_for = None;
            }
        }
        // Within the gap nothing is looked at: the control tick pays for a scan of the
        // neighbours at most every PLAN_ASK_GAP_S.
        if t_s - a.last_ask_s < PLAN_ASK_GAP_S {
            return Ok(());
        }
        let own = plan.newest_seq();
        let neighbours = &self.neighbours;
        let newer = (0..neighbours.indices().len())
            .filter_map(|slot| neighbours.fresh(slot, t_s))
            .filter_map(|m| m.plan_seq.map(|seq| (seq, m.vehicle)))
            .filter(|(seq, _)| own.is_none_or(|o| *seq > o));
        let Some(ask) = PlanAsk::to_carrier(&self.fleet, newer, a.sent) else {
            return Ok(());
        };
        a.last_ask_s = t_s;
        a.sent += 1;
        self.transport.publish_ask(&ask)?;
        Ok(())
    }

    /// The plan asks this agent sent, answered and ignored.
    pub fn plan_asks(&self) -> PlanAsks {
        self.plan_asks
    }

    /// [`Self::evaluate_engaged`] in the agent's own plan.
    pub fn evaluate_engaged_planned(&mut self, t_s: f64) -> Result<(), AgentError> {
        let plan = self.plan.take().ok_or(AgentError::NoPlan)?;
        let r = self.evaluate_engaged(t_s, &plan);
        self.plan = Some(plan);
        r
    }

    /// [`Self::begin_step`] in the agent's own plan, after applying every plan change whose
    /// switch falls by the step's end (each at exactly its switch time, [`AgentPlan::advance`]),
    /// with the gains of the newest plan carrying gains that switched by `t_s` (a gain is not a
    /// function of law time inside a step: it takes over at the first tick at or after its
    /// switch, the same tick on every agent).
    pub fn begin_planned_step(
        &mut self,
        t_s: f64,
        dt_s: f64,
        m: Measurement,
    ) -> Result<(), AgentError> {
        let mut plan = self.plan.take().ok_or(AgentError::NoPlan)?;
        plan.advance(t_s, t_s + dt_s);
        let gains = plan
            .gains_at(t_s)
            .filter(|g| *g != self.law.gains())
            .copied();
        let r = match gains {
            Some(g) => self.law.set_gains(g).map_err(AgentError::from),
            None => Ok(()),
        };
        let r = r.and_then(|()| self.begin_step(t_s, dt_s, &plan, m));
        self.plan = Some(plan);
        r
    }

    /// [`Self::end_step`] in the agent's own plan.
    pub fn end_planned_step(&mut self) -> Result<(), AgentError> {
        let plan = self.plan.take().ok_or(AgentError::NoPlan)?;
        let r = self.end_step(&plan);
        self.plan = Some(plan);
        r
    }

    /// Advances the step by one exchange with the neighbours' newest fresh `ξ` and publishes
    /// the next exchange's own `ξ`. Returns true when the step is done: the new state is
    /// committed and [`Self::law`]`.evals()[vehicle]` holds the setpoints.
    pub fn exchange(&mut self) -> Result<bool, AgentError> {
        let Some((mut step, _, t_s)) = self.step else {
            return Err(AgentError::NoStep);
        };
        self.gather(t_s);
        let r =
            self.law
                .advance_vehicle_step(&mut step, &self.meas, &mut self.states, &self.scratch);
        let next = match r {
            Ok(next) => next,
            Err(e) => {
                self.step = None;
                return Err(e.into());
            }
        };
        let exchange = (EXCHANGES as usize - step.remaining_exchanges()) as u8;
        match next {
            Some(xi) => {
                self.step = Some((step, self.seq, t_s));
                self.publish(exchange, t_s, xi, true)?;
                Ok(false)
            }
            None => {
                self.step = None;
                self.estimate_velocity(step.dt_s());
                Ok(true)
            }
        }
    }

    /// Ends the step begun by [`Self::begin_step`] with no further exchange: every RK4 stage
    /// and the evaluation at the new state use each neighbour's newest fresh `ξ`, carried along
    /// `plan`'s `v_dk` as [`Self::set_extrapolation`] says (docs/design.md §16.4). `plan` must
    /// be the one the step began with. The new state is committed and
    /// [`Self::law`]`.evals()[vehicle]` holds the setpoints.
    pub fn end_step<P: Plan + ?Sized>(&mut self, plan: &P) -> Result<(), AgentError> {
        let Some((mut step, _, t_s)) = self.step.take() else {
            return Err(AgentError::NoStep);
        };
        let h = step.dt_s();
        let stage_t = [t_s, t_s + 0.5 * h, t_s + 0.5 * h, t_s + h, t_s + h];
        let graph_offsets = self.law.graph().offsets().to_vec();
        for (e, &tau) in stage_t.iter().enumerate() {
            // Each neighbour's ξ carried to the instant; computed once when it does not move.
            if e == 0 || self.extrapolation == Extrapolation::ToStage {
                let until = match self.extrapolation {
                    Extrapolation::Hold => None,
                    Extrapolation::ToTick => Some(t_s),
                    Extrapolation::ToStage => Some(tau),
                };
                self.scratch.clear();
                for slot in 0..self.neighbours.indices().len() {
                    let k = self.neighbours.indices()[slot];
                    let xi = match self.neighbours.fresh(slot, t_s).filter(|s| s.active) {
                        None => None,
                        Some(s) => Some(match until {
                            None => s.xi_m,
                            Some(b) => {
                                s.xi_m
                                    + reference_integral(
                                        plan,
                                        k,
                                        s.law_time_s,
                                        b,
                                        &graph_offsets,
                                        &mut self.refs,
                                        &mut self.offsets,
                                    )
                            }
                        }),
                    };
                    self.scratch.push(xi);
                }
            }
            let r = self.law.advance_vehicle_step(
                &mut step,
                &self.meas,
                &mut self.states,
                &self.scratch,
            )?;
            debug_assert_eq!(r.is_none(), e == stage_t.len() - 1);
        }
        self.estimate_velocity(h);
        Ok(())
    }

    /// The law's own velocity estimate after a step of `h` (`CtrlState::velocity_estimate`,
    /// as the central service's).
    fn estimate_velocity(&mut self, h: f64) {
        if h > 0.0 {
            self.v_est = Some(self.states[self.vehicle].velocity_estimate(&self.xi_hat_before, h));
        }
    }

    /// How [`Self::end_step`] carries a neighbour's `ξ` (default [`Extrapolation::ToTick`]).
    pub fn set_extrapolation(&mut self, e: Extrapolation) {
        self.extrapolation = e;
    }

    fn publish(&mut self, exchange: u8, t_s: f64, xi: V3, active: bool) -> Result<(), AgentError> {
        let msg = LawState {
            fleet: self.fleet.clone(),
            vehicle: self.vehicle as u16,
            seq: self.seq,
            exchange,
            law_time_s: t_s,
            sent_unix_ns: std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .map_or(0, |d| d.as_nanos() as u64),
            active,
            xi_m: xi,
            torque: None,
            position_m: Some(self.meas[self.vehicle].p_m),
            echo: None,
            plan_seq: self.plan_seq,
            internals: self
                .v_est
                .filter(|_| active && self.seq.is_multiple_of(INTERNALS_EVERY))
                .map(|v_est_mps| {
                    let e = &self.law.evals()[self.vehicle];
                    Internals {
                        thrust_n: e.thrust_n,
                        rate_sp_radps: e.rate_sp,
                        v_est_mps,
                        d_comp_mps2: e.d_comp,
                    }
                }),
        };
        self.transport.publish(&msg)?;
        Ok(())
    }

    pub fn law(&self) -> &FormationLaw {
        &self.law
    }

    pub fn vehicle(&self) -> usize {
        self.vehicle
    }

    /// The vehicle's controller state.
    pub fn state(&self) -> &CtrlState {
        &self.states[self.vehicle]
    }

    pub fn neighbours(&self) -> &Neighbours {
        &self.neighbours
    }

    pub fn transport(&self) -> &T {
        &self.transport
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::agent::transport::{Inbound, MemoryBus};
    use gcs_law::VehicleModel;

    fn agent(bus: &MemoryBus) -> Agent<crate::agent::transport::MemoryTransport> {
        let sc = crate::paper::table_i();
        let models = vec![
            VehicleModel {
                mass_kg: 3.0,
                inertia_kgm2: sc.vehicles[0].inertia_kgm2,
                thrust_max_n: f64::INFINITY,
            };
            4
        ];
        let law = FormationLaw::new(sc.graph, sc.gains, models).unwrap();
        Agent::new("f", 0, law, bus.endpoint(Inbound::PERFECT), 0.1).unwrap()
    }

    /// A non-finite measurement is refused before anything changes or is published.
    #[test]
    fn a_non_finite_measurement_is_refused_and_changes_nothing() {
        let bus = MemoryBus::new();
        let mut a = agent(&bus);
        let mut other = bus.endpoint(Inbound::PERFECT);
        let good = Measurement {
            p_m: V3::new(1.0, 2.0, -3.0),
            q: gcs_law::Quat::IDENTITY,
            omega_radps: V3::zeros(),
            position_age_s: None,
        };
        a.engage(0.0, good).unwrap();
        let before = *a.state();
        let bad = Measurement {
            p_m: V3::new(f64::NAN, 0.0, 0.0),
            ..good
        };
        let plan = Common(|_| RefSample::default());
        assert!(matches!(
            a.engage(0.0, bad),
            Err(AgentError::Measurement(0))
        ));
        assert!(matches!(
            a.announce(0.0, bad),
            Err(AgentError::Measurement(0))
        ));
        assert!(matches!(
            a.begin_step(0.0, 0.02, &plan, bad),
            Err(AgentError::Measurement(0))
        ));
        assert_eq!(a.state(), &before);
        let mut published = 0;
        other.poll(&mut |_| published += 1);
        assert_eq!(published, 1, "only the good engagement went out");
        assert!(matches!(a.end_step(&plan), Err(AgentError::NoStep)));
    }
}
