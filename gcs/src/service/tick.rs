//! The control tick: at the configured rate, one consistent snapshot of every vehicle's
//! telemetry; each vehicle's flight sequence advanced ([`super::machine`]) on it, on the acks of
//! its commands ([`super::commands`]) and on the safety guard's findings ([`super::guard`]); who
//! is in the law decided in one place ([`super::membership`]) after every change; the
//! rate-mode law stepped over the measured interval with the plan's reference and offsets; and
//! a setpoint (body rates + normalised thrust) per vehicle.
//!
//! [`Controller`] does all of it without sockets or a clock: the caller passes `now`, the
//! telemetry, the acks and a [`Wire`] that puts frames on the links, so that a test can drive
//! the whole service in lockstep with a simulator. The thread around it is
//! [`super::runner`]; requests are applied between ticks by [`super::requests`]; what the tick
//! publishes is projected by [`super::projection`].

use std::sync::Arc;
use std::time::Instant;

use mavlink::dialects::common::{MavMessage, MavResult};
use nalgebra::Vector3;
use tokio::sync::oneshot;

use super::commands::{command_message, CommandQueue};
use super::config::{Config, LAW_THREADS_MIN_VEHICLES};
use super::events::{EventKind, Events};
use super::fleet::Fleet;
use super::guard::{Breach, Guard, GuardInput, SafetyConfig};
use super::handle::{CommandOutcome, CommandResult, ErrorKind, ServiceError, VehicleAction};
use super::machine::{self, Action, Command, Machine, Mode, Outcome, Phase, Seen, Timing};
use super::membership::{Decision, Member, Membership};
use super::outbox::Setpoint;
use super::telemetry::VehicleSnapshot;
use crate::law::{CtrlState, FormationLaw, LawError, Measurement, OutputMode, Quat};
use crate::plan::FlightPlan;

type V3 = Vector3<f64>;

/// Where the tick's frames go: the links in the service, a simulator in a lockstep test.
pub trait Wire {
    /// Sends `msg` to vehicle `j`; false when there is nobody to send to yet.
    fn send(&mut self, j: usize, msg: &MavMessage) -> bool;
}

/// An operator's order waiting for its answer.
struct Order {
    action: VehicleAction,
    reply: Option<oneshot::Sender<CommandOutcome>>,
    results: Vec<CommandResult>,
}

/// The law, the plan, the flight sequences and their membership, driven one tick at a time.
pub struct Controller {
    pub(crate) cfg: Arc<Config>,
    t0: Instant,
    pub(crate) fleet: Arc<Fleet>,
    pub(crate) events: Arc<Events>,
    pub(crate) law: FormationLaw,
    pub(crate) plan: FlightPlan,
    pub(crate) machines: Vec<Machine>,
    membership: Membership,
    guard: Guard,
    pub(crate) saturation: super::saturation::Monitor,
    commands: Vec<CommandQueue>,
    orders: Vec<Option<Order>>,
    pub(crate) states: Vec<CtrlState>,
    pub(crate) meas: Vec<Measurement>,
    pub(crate) has_meas: Vec<bool>,
    /// The telemetry of the last tick (the projection reads it).
    pub(crate) snap: Vec<VehicleSnapshot>,
    pub(crate) outbox: Vec<Option<Setpoint>>,
    pub(crate) clamp_count: Vec<u64>,
    pub(crate) t_law_s: f64,
    pub(crate) engaged: bool,
    was_blending: (bool, bool),
    pub(crate) graph_version: u64,
    /// Bumped by every accepted change of gains or edges (the checks' stability is of those).
    pub(crate) tuning_version: u64,
    /// Ever flew in the law, per vehicle (for the benchmarks' self-check).
    flew: Vec<bool>,
    /// When each vehicle last left the law, s (service time).
    left_law_s: Vec<f64>,
    /// Ticks run so far (the snapshot's `seq`).
    pub(crate) ticks: u64,
    /// The law's velocity estimate per vehicle (see [`Self::estimate_velocities`]).
    pub(crate) v_est: Vec<Option<V3>>,
    xi_hat_before: Vec<V3>,
    pub(crate) in_law: Vec<bool>,
    now_s: f64,
    /// The formation engaged since the last step: the next tick only evaluates the law.
    just_started: bool,
    // Scratch space, reused every tick.
    actions: Vec<Action>,
    decisions: Vec<Decision>,
    members: Vec<Member>,
    breaches: Vec<Breach>,
    done: Vec<(Command, Outcome)>,
    seen: Vec<Seen>,
}

/// A tick's verdict on whether the law ran, for the statistics.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct TickReport {
    pub in_law: usize,
    pub stalled: bool,
}

impl Controller {
    /// A controller for `cfg`, its clock starting at `t0`.
    pub fn new(
        cfg: Config,
        t0: Instant,
        fleet: Arc<Fleet>,
        events: Arc<Events>,
    ) -> anyhow::Result<Self> {
        let n = cfg.vehicles.len();
        let mut law = FormationLaw::new(cfg.graph.clone(), cfg.gains, cfg.models())?;
        law.set_observer(cfg.observer)?;
        // The multi-core step pays only for large formations; below the threshold the law keeps
        // no pool at all (its threads would only wait).
        if n >= LAW_THREADS_MIN_VEHICLES && cfg.law_threads > 1 {
            law.set_threads(cfg.law_threads)?;
        }
        law.set_parallel_min_vehicles(LAW_THREADS_MIN_VEHICLES);
        for j in 0..n {
            law.set_active(j, false);
        }
        let plan = cfg.flight_plan()?;
        let timing = Timing {
            telemetry_rate_hz: cfg.telemetry_rate_hz,
            warmup_s: cfg.setpoint_warmup_s,
            ready_timeout_s: cfg.ready_timeout_s,
            stale_after_s: cfg.stale_after_s,
            land_timeout_s: cfg.land_timeout_s,
            autostart: cfg.autostart,
            takeoff: cfg.takeoff,
        };
        Ok(Self {
            t0,
            fleet,
            events,
            law,
            plan,
            machines: vec![Machine::new(timing); n],
            membership: Membership::new(n),
            guard: Guard::new(cfg.safety, n),
            saturation: super::saturation::Monitor::new(n),
            commands: vec![CommandQueue::new(cfg.command_timeout_s, cfg.command_retries); n],
            orders: (0..n).map(|_| None).collect(),
            states: vec![CtrlState::default(); n],
            meas: vec![
                Measurement {
                    p_m: V3::zeros(),
                    q: Quat::IDENTITY,
                    omega_radps: V3::zeros(),
                    position_age_s: None,
                };
                n
            ],
            has_meas: vec![false; n],
            snap: Vec::with_capacity(n),
            outbox: vec![None; n],
            clamp_count: vec![0; n],
            t_law_s: 0.0,
            engaged: false,
            was_blending: (false, false),
            graph_version: 0,
            tuning_version: 0,
            flew: vec![false; n],
            left_law_s: vec![f64::NEG_INFINITY; n],
            ticks: 0,
            v_est: vec![None; n],
            xi_hat_before: vec![V3::zeros(); n],
            in_law: vec![false; n],
            now_s: 0.0,
            just_started: false,
            actions: Vec::new(),
            decisions: Vec::with_capacity(4 * n),
            members: Vec::with_capacity(n),
            breaches: Vec::new(),
            done: Vec::new(),
            seen: Vec::with_capacity(n),
            cfg: Arc::new(cfg),
        })
    }

    /// The configuration as it was loaded: vehicles, links, timing. The live gains and graph are
    /// the law's ([`Self::law`]), the live reference and offsets the plan's ([`Self::plan`]).
    pub fn config(&self) -> &Config {
        &self.cfg
    }

    /// The setpoints of the last tick (`None`: nothing sent to that vehicle).
    pub fn outbox(&self) -> &[Option<Setpoint>] {
        &self.outbox
    }

    /// Who is in the law after the last tick.
    pub fn in_law(&self) -> &[bool] {
        &self.in_law
    }

    pub fn law(&self) -> &FormationLaw {
        &self.law
    }

    pub fn plan(&self) -> &FlightPlan {
        &self.plan
    }

    pub fn states(&self) -> &[CtrlState] {
        &self.states
    }

    pub fn phase(&self, j: usize) -> Phase {
        self.machines[j].phase()
    }

    pub fn phases(&self) -> Vec<Phase> {
        self.machines.iter().map(Machine::phase).collect()
    }

    pub fn hold_cause(&self, j: usize) -> Option<machine::HoldCause> {
        self.machines[j].hold_cause()
    }

    /// Law time since the formation engaged (`None` before).
    pub fn t_law_s(&self) -> Option<f64> {
        self.engaged.then_some(self.t_law_s)
    }

    /// Vehicles that ever flew in the law.
    pub fn flew(&self) -> &[bool] {
        &self.flew
    }

    /// The safety guard's speed estimate of vehicle `j`, m/s.
    pub fn guard_speed_mps(&self, j: usize) -> Option<f64> {
        self.guard.speed_mps(j)
    }

    /// Seconds since `t0` at `now`.
    pub fn seconds(&self, now: Instant) -> f64 {
        now.saturating_duration_since(self.t0).as_secs_f64()
    }

    pub(crate) fn name(&self, j: usize) -> &str {
        &self.cfg.vehicles[j].name
    }

    pub(crate) fn emit(&self, j: Option<usize>, kind: EventKind) {
        self.events
            .emit_at(self.now_s, j.map(|j| self.name(j)), kind);
    }

    /// Whether vehicle `j`'s last heartbeat shows OFFBOARD (a hold must then be commanded).
    fn offboard(&self, j: usize) -> bool {
        self.snap.get(j).is_some_and(|s| {
            s.heartbeat_age_s < machine::HEARTBEAT_TRUSTED_S
                && s.heartbeat
                    .is_some_and(|h| Mode::Offboard.is(h.px4_main_mode(), h.px4_sub_mode()))
        })
    }

    /// One control tick at `now`, `dt_s` after the previous one, on telemetry `snap` and the
    /// command acks `acks` (vehicle, command id, result) that arrived since the last tick.
    pub fn tick(
        &mut self,
        now: Instant,
        dt_s: f64,
        snap: &[VehicleSnapshot],
        acks: &[(usize, u32, MavResult)],
        wire: &mut dyn Wire,
    ) -> TickReport {
        self.ticks += 1;
        self.now_s = self.seconds(now);
        let now_s = self.now_s;
        let stalled = dt_s > self.cfg.stale_after_s;
        if stalled {
            // Whoever is still in the law re-engages in step_law; the vehicles' own failsafe
            // may have taken them out of OFFBOARD meanwhile, which their heartbeats will show.
            self.emit(None, EventKind::Stall { interval_s: dt_s });
        }
        self.snap.clear();
        self.snap.extend_from_slice(snap);
        let n = self.cfg.vehicles.len();
        for j in 0..n {
            if let (Some(p), Some(a)) = (snap[j].position_local_m, snap[j].attitude) {
                self.meas[j] = Measurement {
                    p_m: p + self.cfg.vehicles[j].origin_ned_m,
                    q: a.q,
                    omega_radps: a.omega_radps,
                    position_age_s: Some(snap[j].position_age_s),
                };
                self.has_meas[j] = true;
            }
        }

        // The commands' acks and timeouts, then each sequence's own time-driven moves.
        for &(j, command, result) in acks {
            let mut done = std::mem::take(&mut self.done);
            self.commands[j].on_ack(now_s, command, result, &mut done);
            self.finish_commands(j, &mut done);
            self.done = done;
        }
        self.poll_commands(wire);
        self.seen.clear();
        self.seen.extend(snap.iter().take(n).map(|s| s.seen(now_s)));
        for j in 0..n {
            let mut actions = std::mem::take(&mut self.actions);
            let seen = self.seen[j];
            self.machines[j].on_tick(&seen, &mut actions);
            self.apply(j, &mut actions);
            self.actions = actions;
        }
        self.settle_membership();

        // The safety guard, on what is measured, independently of the law.
        self.check_guard();

        if self.in_law.iter().any(|&x| x) {
            let t0 = self.t_law_s;
            // The first tick of the formation only evaluates: its state is the engagement state.
            let h = if std::mem::take(&mut self.just_started) {
                0.0
            } else {
                dt_s
            };
            for (prev, s) in self.xi_hat_before.iter_mut().zip(&self.states) {
                *prev = s.xi_hat;
            }
            let re_engaged = self.step_law(t0, h, stalled);
            // A re-engagement resets ξ̂: its increment over this tick is not a velocity.
            self.estimate_velocities(if re_engaged { 0.0 } else { h });
            self.t_law_s = t0 + h;
            self.note_transitions_done();
            self.plan.prune(self.t_law_s);
        } else {
            self.finish_if_unflown();
        }
        self.fill_outbox();
        self.watch_saturation();
        for j in 0..n {
            if let Some(sp) = self.outbox[j] {
                let msg = super::outbox::setpoint_message(
                    &self.cfg.vehicles[j],
                    &sp,
                    (now_s * 1e3) as u32,
                );
                wire.send(j, &msg);
            }
        }
        // Commands queued by this tick's moves go out now rather than a tick later.
        self.poll_commands(wire);
        self.publish_phases();
        TickReport {
            in_law: self.in_law.iter().filter(|&&x| x).count(),
            stalled,
        }
    }

    /// Sends what the command queues have due and hands the ended commands to the sequences.
    fn poll_commands(&mut self, wire: &mut dyn Wire) {
        let now_s = self.now_s;
        for j in 0..self.commands.len() {
            let v = &self.cfg.vehicles[j];
            let (sys, comp) = (v.system_id, v.component_id);
            let mut done = std::mem::take(&mut self.done);
            self.commands[j].poll(
                now_s,
                |c, confirmation| wire.send(j, &command_message(c, sys, comp, confirmation)),
                &mut done,
            );
            self.finish_commands(j, &mut done);
            self.done = done;
        }
    }

    fn finish_commands(&mut self, j: usize, done: &mut Vec<(Command, Outcome)>) {
        for (cmd, outcome) in done.drain(..) {
            let result = outcome.text();
            self.emit(
                Some(j),
                EventKind::CommandResult {
                    command: cmd.name().into(),
                    result: result.clone(),
                },
            );
            if outcome != Outcome::Accepted {
                self.emit(
                    Some(j),
                    EventKind::CommandFailed {
                        command: cmd.name().into(),
                        reason: format!("{}: {result}", cmd.name()),
                    },
                );
            }
            if let Some(o) = &mut self.orders[j] {
                o.results.push(CommandResult {
                    command: cmd.name().into(),
                    result,
                });
            }
            let mut actions = std::mem::take(&mut self.actions);
            self.machines[j].on_done(self.now_s, cmd, &outcome, &mut actions);
            self.apply(j, &mut actions);
            self.actions = actions;
        }
    }

    /// Carries out a sequence's actions.
    pub(crate) fn apply(&mut self, j: usize, actions: &mut Vec<Action>) {
        for a in actions.drain(..) {
            match a {
                Action::Send(c) => self.commands[j].push(c),
                Action::Emit(kind) => self.emit(Some(j), kind),
                Action::Answer { ok, reason } => self.answer(j, ok, reason),
            }
        }
    }

    fn answer(&mut self, j: usize, ok: bool, reason: Option<String>) {
        let Some(mut o) = self.orders[j].take() else {
            return;
        };
        if let Some(reply) = o.reply.take() {
            let _ = reply.send(CommandOutcome {
                vehicle: self.name(j).to_string(),
                action: o.action,
                ok,
                phase: self.machines[j].phase(),
                results: std::mem::take(&mut o.results),
                reason,
            });
        }
    }

    /// An operator's command to vehicle `j`, applied now: refused with the reason when it does
    /// not apply to the vehicle's phase; otherwise the receiver gets the answer once the
    /// vehicle acknowledged it.
    pub fn operator(
        &mut self,
        j: usize,
        action: VehicleAction,
    ) -> Result<oneshot::Receiver<CommandOutcome>, String> {
        let offboard = self.offboard(j);
        let mut actions = std::mem::take(&mut self.actions);
        let r = self.machines[j].on_operator(self.now_s, action, offboard, &mut actions);
        let (tx, rx) = oneshot::channel();
        if r.is_ok() {
            // An answer in `actions` for the order it supersedes goes to that order first.
            let supersedes = actions
                .iter()
                .position(|a| matches!(a, Action::Answer { .. }));
            if let Some(k) = supersedes.filter(|_| self.orders[j].is_some()) {
                let a = actions.remove(k);
                let mut one = vec![a];
                self.apply(j, &mut one);
            }
            self.orders[j] = Some(Order {
                action,
                reply: Some(tx),
                results: Vec::new(),
            });
        }
        self.apply(j, &mut actions);
        self.actions = actions;
        r.map_err(|why| format!("{} {why}", self.name(j)))?;
        Ok(rx)
    }

    /// The operator's command to one vehicle, with the membership decided after it.
    pub fn vehicle_command(
        &mut self,
        j: usize,
        action: VehicleAction,
    ) -> Result<oneshot::Receiver<CommandOutcome>, ServiceError> {
        let r = self.operator(j, action);
        self.settle_membership();
        self.publish_phases();
        r.map_err(|why| ServiceError::new(ErrorKind::Conflict, "action", why))
    }

    /// The same command to every vehicle at once, and only then the membership: a fleet hold
    /// takes everyone out together instead of leaving the last ones alone one after the other,
    /// and a fleet resume brings them back as one batch.
    pub fn fleet_command(
        &mut self,
        action: VehicleAction,
    ) -> Vec<(
        usize,
        Result<oneshot::Receiver<CommandOutcome>, ServiceError>,
    )> {
        let out = (0..self.machines.len())
            .map(|j| {
                let r = self
                    .operator(j, action)
                    .map_err(|why| ServiceError::new(ErrorKind::Conflict, "action", why));
                (j, r)
            })
            .collect();
        self.settle_membership();
        self.publish_phases();
        out
    }

    /// A task serving vehicle `j` is gone (its receive loop or heartbeat): it is failed.
    pub fn task_failed(&mut self, j: usize) {
        let mut actions = std::mem::take(&mut self.actions);
        self.machines[j].on_task_failed(self.now_s, &mut actions);
        self.apply(j, &mut actions);
        self.actions = actions;
        self.settle_membership();
        self.publish_phases();
    }

    /// Decides who is in the law from every vehicle's phase, hands each vehicle the decision,
    /// and brings the law's active set in line (engaging those that join). The one place where
    /// membership changes; called after every batch of phase changes and after an edge
    /// change.
    pub(crate) fn settle_membership(&mut self) {
        for _ in 0..3 {
            self.members.clear();
            for j in 0..self.machines.len() {
                let m = &self.machines[j];
                self.members.push(Member {
                    phase: m.phase(),
                    hold: m.hold_cause(),
                    fresh: self
                        .snap
                        .get(j)
                        .is_some_and(|s| s.age_s <= self.cfg.stale_after_s),
                    landing: m.landing(),
                });
            }
            let mut decisions = std::mem::take(&mut self.decisions);
            let members = std::mem::take(&mut self.members);
            self.membership
                .decide(self.now_s, &members, self.law.graph(), &mut decisions);
            self.members = members;
            let changed = !decisions.is_empty();
            for d in &decisions {
                let (j, m) = match *d {
                    Decision::FormationStart => {
                        self.engaged = true;
                        self.t_law_s = 0.0;
                        self.just_started = true;
                        continue;
                    }
                    Decision::Split { ref components } => {
                        let text = self.law.graph().describe_components(components);
                        self.emit(None, EventKind::GraphSplit { components: text });
                        continue;
                    }
                    Decision::Joined => {
                        self.emit(None, EventKind::GraphJoined);
                        continue;
                    }
                    Decision::Engage(j) => (j, machine::Membership::Engage),
                    Decision::Lone(j) => (j, machine::Membership::Lone),
                    Decision::Rejoin(j) => (j, machine::Membership::Rejoin),
                };
                let offboard = self.offboard(j);
                let mut actions = std::mem::take(&mut self.actions);
                self.machines[j].on_membership(self.now_s, m, offboard, &mut actions);
                self.apply(j, &mut actions);
                self.actions = actions;
            }
            self.decisions = decisions;
            self.sync_law();
            // An engagement can leave someone else alone (and a hold can free a rejoin): decide
            // again until nothing changes; two rounds settle every case, the third is a bound.
            if !changed {
                break;
            }
        }
    }

    /// The law's active set follows the sequences: a vehicle entering Flying is engaged afresh
    /// from where it is (docs/design.md §8).
    fn sync_law(&mut self) {
        let engaging: Vec<usize> = (0..self.machines.len())
            .filter(|&j| self.machines[j].in_law() && !self.in_law[j])
            .collect();
        if !engaging.is_empty() {
            let placed = self.in_law.clone();
            self.engage_states(&engaging, &placed, self.t_law_s);
            for &j in &engaging {
                self.flew[j] = true;
            }
        }
        for j in 0..self.machines.len() {
            let flying = self.machines[j].in_law();
            if flying != self.in_law[j] {
                self.law.set_active(j, flying);
                self.in_law[j] = flying;
                if !flying {
                    self.v_est[j] = None;
                    self.left_law_s[j] = self.now_s;
                }
            }
        }
    }

    /// Engagement states for `js` (docs/design.md §8). Every engagement, the formation's first
    /// included, puts the vehicle's error from its place in the formation into `θ`, where the
    /// law's saturations bound what it asks for: with `θ = 0` the whole formation error drives
    /// `θ̈` through the formation sum, a vehicle metres from its place gets a `u̇` of tens to
    /// hundreds of m/s², and (27)'s coupling of `u` into the body rates tips it over (Table I's
    /// start over a lossy link: uav2 past 90° within a second). Its place is where its
    /// neighbours already in the law (`placed`) put it, `ξ_k + δ_j − δ_k` weighted by the
    /// edges; vehicles with no such neighbour are fitted to the formation as a group (their
    /// mean position less offset).
    fn engage_states(&mut self, js: &[usize], placed: &[bool], t: f64) {
        let mut xi: Vec<Option<V3>> = (0..self.states.len())
            .map(|k| placed[k].then(|| self.meas[k].p_m - self.states[k].theta))
            .collect();
        let offsets = self.plan.offsets.current(t);
        let graph = self.law.graph();
        let mut progress = true;
        while progress {
            progress = false;
            for &j in js {
                if xi[j].is_some() {
                    continue;
                }
                let (mut sum, mut w) = (V3::zeros(), 0.0);
                for &(k, kjk) in graph.neighbours(j) {
                    if let Some(xk) = xi[k] {
                        sum += (xk + offsets[j] - offsets[k]) * kjk;
                        w += kjk;
                    }
                }
                if w > 0.0 {
                    xi[j] = Some(sum / w);
                    progress = true;
                }
            }
        }
        let rest: Vec<usize> = js.iter().copied().filter(|&j| xi[j].is_none()).collect();
        if !rest.is_empty() {
            let mean = rest
                .iter()
                .map(|&k| self.meas[k].p_m - offsets[k])
                .sum::<V3>()
                / rest.len() as f64;
            let slots: Vec<V3> = rest.iter().map(|&k| offsets[k]).collect();
            let centre = inside_envelope(&self.cfg.safety, mean, &slots);
            for &j in &rest {
                xi[j] = Some(centre + offsets[j]);
            }
        }
        for &j in js {
            let p = self.meas[j].p_m;
            // Every vehicle engaging has a place by now: from its neighbours, or the group's.
            let x = xi[j].unwrap_or(p);
            let mut s = CtrlState::engage(&p);
            s.theta = p - x;
            s.psi = x;
            s.xi_hat = x;
            s.obs.v_hat = self.plan.vehicle_reference(j, t).v;
            self.states[j] = s;
        }
    }

    fn check_guard(&mut self) {
        let n = self.machines.len();
        let mut inputs = Vec::with_capacity(n);
        for j in 0..n {
            let m = &self.machines[j];
            let fresh = self.snap[j].age_s <= self.cfg.stale_after_s;
            inputs.push(GuardInput {
                in_law: self.in_law[j],
                airborne: m.flown() && fresh && airborne_phase(m.phase()),
                p_m: (self.has_meas[j] && fresh).then_some(&self.meas[j].p_m),
                q: (self.has_meas[j] && fresh).then_some(&self.meas[j].q),
                state: self.in_law[j].then_some(&self.states[j]),
            });
        }
        let mut breaches = std::mem::take(&mut self.breaches);
        self.guard.check(self.now_s, &inputs, &mut breaches);
        drop(inputs);
        if breaches.is_empty() {
            self.breaches = breaches;
            return;
        }
        let land = self.cfg.safety.land;
        for b in breaches.drain(..) {
            let offboard = self.offboard(b.vehicle);
            let mut actions = std::mem::take(&mut self.actions);
            self.machines[b.vehicle].on_breach(
                self.now_s,
                b.rule,
                b.detail,
                land,
                offboard,
                &mut actions,
            );
            self.apply(b.vehicle, &mut actions);
            self.actions = actions;
        }
        self.breaches = breaches;
        self.settle_membership();
    }

    fn law_error(&mut self, j: usize, reason: String) {
        let offboard = self.offboard(j);
        let mut actions = std::mem::take(&mut self.actions);
        self.machines[j].on_law_error(self.now_s, reason, offboard, &mut actions);
        self.apply(j, &mut actions);
        self.actions = actions;
        self.sync_law();
    }

    /// The law's own velocity estimate of every vehicle in the law
    /// ([`crate::law::CtrlState::velocity_estimate`]; `ẑ` at the step's end would be 7 % off
    /// at 0.5 m/s, measured).
    fn estimate_velocities(&mut self, h: f64) {
        for j in 0..self.states.len() {
            if !self.in_law[j] {
                self.v_est[j] = None;
            } else if h > 0.0 {
                self.v_est[j] = Some(self.states[j].velocity_estimate(&self.xi_hat_before[j], h));
            }
        }
    }

    /// Integrates the law over `h`: in sub-steps of at most one period, since a late tick
    /// must not become one long RK4 step; after a stall longer than `stale_after_s` the held
    /// measurements say nothing about the interval, so the vehicles re-engage from where they
    /// are instead. Returns whether the vehicles were re-engaged.
    fn step_law(&mut self, t0: f64, h: f64, stalled: bool) -> bool {
        let period = 1.0 / self.cfg.rate_hz;
        if stalled && h > 0.0 {
            let all: Vec<usize> = (0..self.states.len()).filter(|&j| self.in_law[j]).collect();
            let none = vec![false; self.states.len()];
            self.engage_states(&all, &none, t0 + h);
            self.step_once(t0 + h, 0.0);
            return true;
        }
        let (n, sub) = sub_steps(h, period);
        for i in 0..n {
            // The samples' ages are to now, the end of the last sub-step; an earlier sub-step
            // ends before now, so for it the sample is younger (negative: taken after it) by
            // that much. The last sub-step, and so an on-time tick, shifts nothing.
            let before_now_s = (n - 1 - i) as f64 * sub;
            if before_now_s > 0.0 {
                shift_position_ages(&mut self.meas, -before_now_s);
            }
            let stepped = self.step_once(t0 + i as f64 * sub, sub);
            if before_now_s > 0.0 {
                shift_position_ages(&mut self.meas, before_now_s);
            }
            if !stepped {
                break;
            }
        }
        false
    }

    /// One atomic law step (or evaluation when `h` is 0); a vehicle whose law fails is taken out
    /// and held, and the step is retried for the others from the same states. False when nobody
    /// is left.
    fn step_once(&mut self, t0: f64, h: f64) -> bool {
        for _ in 0..=self.states.len() {
            let r = if h > 0.0 {
                self.law
                    .step_rate(t0, h, &self.plan, &self.meas, &mut self.states)
            } else {
                self.law
                    .evaluate_plan(OutputMode::Rate, t0, &self.plan, &self.meas, &self.states)
            };
            match r {
                Ok(()) => return true,
                Err(e @ (LawError::Extraction { .. } | LawError::NonFinite { .. })) => {
                    let (LawError::Extraction { vehicle, .. } | LawError::NonFinite { vehicle }) =
                        e
                    else {
                        unreachable!()
                    };
                    self.law_error(vehicle, e.to_string());
                    self.settle_membership();
                    if !self.in_law.iter().any(|&x| x) {
                        return false;
                    }
                }
                Err(e) => {
                    // Not a vehicle's fault (lengths, gains): nothing flies on a broken law.
                    for j in 0..self.states.len() {
                        if self.in_law[j] {
                            self.law_error(j, e.to_string());
                        }
                    }
                    self.settle_membership();
                    return false;
                }
            }
        }
        false
    }

    /// With every vehicle out of the law after the formation engaged, law time stands still: a
    /// transition under way would never end and would refuse every later change (issue 15's
    /// model-based test: "a formation transition is under way until t_law = 27.12 s" for a
    /// minute of a held fleet). It ends on its target at once, said so; the vehicles engage on
    /// it when they come back, their error from it in `θ` (§8).
    pub(crate) fn finish_if_unflown(&mut self) {
        if self.flew.iter().any(|&f| f) && !self.in_law.iter().any(|&x| x) {
            self.finish_unflown_transitions();
        }
    }

    fn finish_unflown_transitions(&mut self) {
        let (reference, formation) = self.plan.finish_transitions(self.t_law_s);
        for (ended, what) in [(reference, "reference"), (formation, "formation")] {
            if ended {
                self.emit(
                    None,
                    EventKind::Info {
                        text: format!(
                            "no vehicle flies the {what} transition: it ends now on its target, \
                             which the vehicles engage on when they come back"
                        ),
                    },
                );
                self.emit(None, EventKind::TransitionDone { what: what.into() });
            }
        }
        self.was_blending = (false, false);
    }

    fn note_transitions_done(&mut self) {
        let t = self.t_law_s;
        let now = (
            self.plan.reference.is_blending(t),
            self.plan.offsets.is_moving(t),
        );
        if self.was_blending.0 && !now.0 {
            self.emit(
                None,
                EventKind::TransitionDone {
                    what: "reference".into(),
                },
            );
        }
        if self.was_blending.1 && !now.1 {
            self.emit(
                None,
                EventKind::TransitionDone {
                    what: "formation".into(),
                },
            );
        }
        self.was_blending = now;
    }

    fn fill_outbox(&mut self) {
        let n = self.cfg.vehicles.len();
        let g = self.law.gains().g_mps2;
        for j in 0..n {
            let v = &self.cfg.vehicles[j];
            let in_law = self.in_law[j];
            let (thrust_n, rates) = if in_law {
                let e = &self.law.evals()[j];
                (e.thrust_n, e.rate_sp)
            } else if self.machines[j].phase().streams_hover()
                || self.now_s - self.left_law_s[j] < NEUTRAL_AFTER_LAW_S
            {
                (v.mass_kg * g, V3::zeros())
            } else {
                self.outbox[j] = None;
                continue;
            };
            if !(thrust_n.is_finite() && rates.iter().all(|x| x.is_finite())) {
                // `NaN > max` is false: a non-finite setpoint would pass every clamp below.
                self.outbox[j] = None;
                self.law_error(
                    j,
                    format!(
                        "vehicle {j}: the setpoint is not finite (thrust {thrust_n} N, rates {:?} rad/s)",
                        rates.as_slice()
                    ),
                );
                self.settle_membership();
                continue;
            }
            let sp = Setpoint::shaped(
                thrust_n,
                rates,
                v.thrust_max_n,
                self.cfg.max_rate_radps,
                in_law,
            );
            let was_clamped = self.outbox[j].is_some_and(|s| s.clamped);
            if sp.clamped {
                self.clamp_count[j] += 1;
                if !was_clamped {
                    self.emit(
                        Some(j),
                        EventKind::ThrustClamped {
                            thrust_n,
                            thrust_max_n: v.thrust_max_n,
                        },
                    );
                }
            }
            self.outbox[j] = Some(sp);
        }
    }

    /// Reports a disturbance estimate or a thrust that has sat at its limit (docs/disturbance.md).
    fn watch_saturation(&mut self) {
        let max = self.law.observer().map(|o| o.max_mps2);
        let mut reports = Vec::new();
        for j in 0..self.machines.len() {
            if !self.in_law[j] {
                self.saturation.clear(j);
                continue;
            }
            let e = &self.law.evals()[j];
            let sp = self.outbox[j];
            self.saturation.observe(
                self.now_s,
                j,
                max.map(|m| (e.d_comp.norm(), m)),
                e.thrust_n,
                self.cfg.vehicles[j].thrust_max_n,
                sp.is_some_and(|s| s.clamped),
                &mut reports,
            );
        }
        for r in reports {
            let what = match r.limit {
                super::saturation::Limit::Disturbance => "disturbance",
                super::saturation::Limit::Thrust => "thrust",
            };
            self.emit(
                Some(r.vehicle),
                EventKind::Saturated {
                    what: what.into(),
                    value: r.value,
                    limit: r.bound,
                    advice: r.advice,
                },
            );
        }
    }

    /// The published mirror of every vehicle's phase (the CLI and the handle read it).
    fn publish_phases(&self) {
        self.fleet.publish(&self.machines);
    }
}

/// Phases in which a vehicle that has flown is in the air near the formation.
/// How long a vehicle that left the law is sent zero body rates and hover thrust before the
/// stream stops, s. PX4 flies the last setpoint it got until COM_OF_LOSS_T (1 s) has passed:
/// had the stream stopped on the law's last one, a vehicle taken out while the law turned it
/// at 1.5 rad/s would turn on for that second, 90° (a stale attitude at its engagement, in the
/// model-based test). Zero rates stop it where it is; PX4's failsafe or the Hold sent then
/// levels it.
pub const NEUTRAL_AFTER_LAW_S: f64 = 0.2;

/// How far inside the guard's envelope a formation fitted at engagement is placed, m.
const ENGAGE_INSIDE_M: f64 = 2.0;

/// `centre` moved, axis by axis, the least that puts every `centre + offset` at least
/// [`ENGAGE_INSIDE_M`] inside the guard's altitude range and geofence (when it is on and that
/// fits): vehicles scattered by their failsafes (one landed far below the others, say) fitted
/// as a group would otherwise be sent to a formation outside it, and held for that.
fn inside_envelope(safety: &SafetyConfig, centre: V3, offsets: &[V3]) -> V3 {
    if !safety.enabled || offsets.is_empty() {
        return centre;
    }
    let fit = |c: f64, lo: f64, hi: f64, axis: usize, sign: f64| -> f64 {
        let (mut min, mut max) = (f64::INFINITY, f64::NEG_INFINITY);
        for o in offsets {
            let x = sign * (c + o[axis]);
            min = min.min(x);
            max = max.max(x);
        }
        let (lo, hi) = (lo + ENGAGE_INSIDE_M, hi - ENGAGE_INSIDE_M);
        let shift = if max - min > hi - lo {
            0.0
        } else if min < lo {
            lo - min
        } else if max > hi {
            hi - max
        } else {
            0.0
        };
        c + sign * shift
    };
    V3::new(
        fit(centre.x, safety.north_m[0], safety.north_m[1], 0, 1.0),
        fit(centre.y, safety.east_m[0], safety.east_m[1], 1, 1.0),
        // Altitude is −z.
        fit(
            centre.z,
            safety.min_altitude_m,
            safety.max_altitude_m,
            2,
            -1.0,
        ),
    )
}

pub fn airborne_phase(p: Phase) -> bool {
    matches!(
        p,
        Phase::Flying | Phase::Ready | Phase::Holding | Phase::Warmup | Phase::Arming
    )
}

/// Moves every sample's age by `by_s` (the instant it is measured to moves the other way).
fn shift_position_ages(meas: &mut [Measurement], by_s: f64) {
    for m in meas {
        if let Some(a) = &mut m.position_age_s {
            *a += by_s;
        }
    }
}

/// How an interval `h` is integrated: in `n` equal steps of at most one `period`.
fn sub_steps(h: f64, period: f64) -> (usize, f64) {
    let n = ((h / period) - 1e-9).ceil().max(1.0) as usize;
    (n, h / n as f64)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A ring of `n` vehicles on udpin links (nothing is bound: the controller alone).
    fn ring_config(n: usize) -> Config {
        let mut t = String::from("[service]\nrate_hz = 50.0\n");
        for j in 0..n {
            t += &format!(
                "[[vehicle]]\nname = \"v{j}\"\naddress = \"udpin:127.0.0.1:{}\"\n\
                 system_id = {}\nmass_kg = 1.5\nthrust_max_n = 30.0\n\
                 offset_m = [{}.0, 0.0, 0.0]\n",
                20000 + j,
                1 + j % 254,
                3 * j
            );
        }
        for j in 0..n {
            t += &format!(
                "[[edge]]\na = \"v{j}\"\nb = \"v{}\"\nk = 1.0\n",
                (j + 1) % n
            );
        }
        Config::parse(&t).unwrap()
    }

    fn law_threads_for(n: usize, law_threads: usize) -> usize {
        let mut cfg = ring_config(n);
        cfg.law_threads = law_threads;
        let t0 = Instant::now();
        let c =
            Controller::new(cfg, t0, Arc::new(Fleet::new(n)), Arc::new(Events::new(t0))).unwrap();
        assert_eq!(c.law().parallel_min_vehicles(), LAW_THREADS_MIN_VEHICLES);
        c.law().threads()
    }

    #[test]
    fn the_law_is_stepped_on_several_threads_only_from_the_threshold_on() {
        assert_eq!(law_threads_for(LAW_THREADS_MIN_VEHICLES - 1, 2), 1);
        assert_eq!(law_threads_for(LAW_THREADS_MIN_VEHICLES, 2), 2);
        assert_eq!(law_threads_for(LAW_THREADS_MIN_VEHICLES, 1), 1);
    }

    #[test]
    fn a_late_interval_is_cut_into_steps_of_at_most_one_period() {
        assert_eq!(sub_steps(0.02, 0.02), (1, 0.02));
        assert_eq!(sub_steps(0.021, 0.02).0, 2);
        let (n, h) = sub_steps(0.3, 0.02);
        assert_eq!(n, 15);
        assert!((h - 0.02).abs() < 1e-15);
        assert_eq!(sub_steps(0.0001, 0.02), (1, 0.0001));
    }

    #[test]
    fn a_formation_fitted_below_the_floor_is_raised_inside_it_and_one_inside_is_left() {
        let safety = SafetyConfig {
            min_altitude_m: -20.0,
            max_altitude_m: 500.0,
            ..SafetyConfig::default()
        };
        let offsets = [
            V3::new(2.0, 2.0, 0.0),
            V3::new(-2.0, 2.0, 1.0),
            V3::new(0.0, 0.0, -1.0),
        ];
        // The mean of vehicles scattered by their failsafes, 20.45 m below the origin.
        let c = inside_envelope(&safety, V3::new(1.0, 2.0, 20.45), &offsets);
        let lowest_alt = offsets
            .iter()
            .map(|o| -(c.z + o.z))
            .fold(f64::INFINITY, f64::min);
        assert!(
            (lowest_alt - (-20.0 + ENGAGE_INSIDE_M)).abs() < 1e-12,
            "{lowest_alt}"
        );
        assert_eq!((c.x, c.y), (1.0, 2.0));
        let inside = V3::new(1.0, 2.0, -10.0);
        assert_eq!(inside_envelope(&safety, inside, &offsets), inside);
        // Beyond the geofence's north edge: moved back in; with the guard off: left.
        let c = inside_envelope(&safety, V3::new(1500.0, 0.0, -10.0), &offsets);
        assert!((c.x + 2.0 - (1000.0 - ENGAGE_INSIDE_M)).abs() < 1e-9, "{c}");
        let off = SafetyConfig {
            enabled: false,
            ..safety
        };
        let far = V3::new(1500.0, 0.0, 30.0);
        assert_eq!(inside_envelope(&off, far, &offsets), far);
    }
}
