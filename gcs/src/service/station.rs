//! `gcs run` as the operator's station of a decentralised fleet (docs/design.md §19): no
//! MAVLink link and no law of its own; it serves the same [`ServiceHandle`] as the central
//! service, so that the same API and dashboard work unchanged. The snapshot is built from the
//! agents' newest law states (each vehicle shown or missing, with the age of its state); a
//! change of the formation, the reference or the gains is checked by the central service's own
//! checks ([`super::checks`], on a [`PlanView`] of the station's plan) and then published as a
//! plan message ([`crate::agent::station::Station`]) switching [`STATION_LEAD_S`] of law time
//! after the request, so that it reaches every agent before its switch; the fleet's hold,
//! resume and land are the plan's mode. A vehicle command is refused: the agent holds the link.
//!
//! A fresh station publishes nothing of its own: republishing the configuration's plan would
//! undo what an earlier station changed. It learns the fleet's plan back instead (docs/design.md
//! §19.4): the agents' states carry the sequence number of their newest plan, the station asks
//! one of them for it and adopts it (the formation, reference, gains and mode the API then
//! shows), and when every vehicle is heard with no plan at all, the fleet flies the
//! configuration's, which the station then knows it does. Its next change carries the whole
//! plan, from a sequence number above the fleet's. So that nothing moves the formation by
//! surprise, until the station knows the fleet's offsets (adopted, the configuration's as just
//! said, or a formation change of its own) it refuses what would carry the configuration's
//! offsets into the law: a resume, a reference or a gains change; a hold and a landing go
//! through (they take the vehicles out of the law at the switch, where the offsets are not
//! flown).

use std::collections::BTreeMap;
use std::sync::Arc;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use nalgebra::Vector3;
use tokio::sync::{mpsc, oneshot};
use tokio_util::sync::CancellationToken;

use super::checks::{plan_error, worth_replanning, PlanView, PlannedFormation, PlannedGains};
use super::config::Config;
use super::events::{EventKind, Events};
use super::fleet::{HoldCause, Phase};
use super::handle::{
    CommandOutcome, Commit, ErrorKind, FormationAnswer, FormationState, GainsState,
    ReferenceAnswer, ReferenceState, Request, ServiceError, ServiceHandle, ServiceInfo,
    VehicleAction,
};
use super::history::History;
use super::outbox::Setpoint;
use super::projection::{by_name, edge_views, gain_report_for, initial_snapshot};
use super::snapshot::{LinkState, Publisher, Snapshot, LINK_LOST_S};
use crate::agent::plan::{AgentPlan, FleetMode, PlanMsg};
use crate::agent::state::{Internals, INTERNALS_EVERY};
use crate::agent::station::Station;
use crate::agent::transport::StateTransport;
use crate::law::{FormationGraph, Gains, Plan, RefSample};
use crate::plan::{FlightPlan, ReferenceChange};

type V3 = Vector3<f64>;

/// How long after a request (in law time) a published plan switches, s: it must reach every
/// agent before its switch (a late one is still applied as of its switch, with a jump of what
/// the blend covered meanwhile, docs/design.md §16.5). 0.5 s covers a loopback or LAN hop (a
/// few ms), the station's tick (one period) and a lost message or two (republished every
/// [`REPUBLISH_S`]); the one place this bound is set.
pub const STATION_LEAD_S: f64 = 0.5;

/// How often the station republishes its newest plan, s of law time (for an agent that lost
/// it or started after it).
pub const REPUBLISH_S: f64 = 0.2;

/// Seconds since the UNIX epoch by this machine's clock.
fn unix_now_s() -> f64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0.0, |d| d.as_secs_f64())
}

/// The refusal of what a station cannot do, with why.
fn refused(field: &str, reason: &str) -> ServiceError {
    ServiceError::new(ErrorKind::Unprocessable, field, reason)
}

/// Why a per-vehicle command is refused in station mode.
pub const VEHICLE_COMMAND_REFUSAL: &str = "decentralised mode: this station has no MAVLink link \
     (each vehicle's gcs agent holds its own); the fleet's hold, resume and land go to every \
     agent as the plan's mode (POST /api/fleet/{action})";

/// The station's state: the plan as it publishes it, the tuning, and what it shows.
pub struct StationCore<T: StateTransport> {
    cfg: Arc<Config>,
    names: Vec<String>,
    station: Station<T>,
    plan: FlightPlan,
    gains: Gains,
    graph: FormationGraph,
    tuning_version: u64,
    mode: FleetMode,
    /// The station's offsets are the fleet's: adopted from the fleet, the configuration's with
    /// every vehicle heard on no plan, or its own formation change published.
    knows_offsets: bool,
    events: Arc<Events>,
    ticks: u64,
    /// Per vehicle: shown fresh at the last tick.
    fresh: Vec<bool>,
    refs: Vec<RefSample>,
    offsets: Vec<V3>,
}

impl<T: StateTransport> StationCore<T> {
    /// A station for `cfg`'s fleet on `transport`; its first plan gets sequence number
    /// `first_seq` (a process gives its clock in ms since the UNIX epoch).
    pub fn new(
        cfg: Arc<Config>,
        fleet: &str,
        transport: T,
        first_seq: u64,
        events: Arc<Events>,
    ) -> anyhow::Result<Self> {
        let n = cfg.vehicles.len();
        let station = Station::new(fleet, n, transport, first_seq, REPUBLISH_S)?;
        Ok(Self {
            names: cfg.vehicles.iter().map(|v| v.name.clone()).collect(),
            station,
            plan: cfg.flight_plan()?,
            gains: cfg.gains,
            graph: cfg.graph.clone(),
            tuning_version: 0,
            mode: FleetMode::Fly,
            knows_offsets: false,
            events,
            ticks: 0,
            fresh: vec![false; n],
            refs: vec![RefSample::default(); n],
            offsets: vec![V3::zeros(); n],
            cfg,
        })
    }

    /// Takes in the agents' states and republishes the plan, at law time `t_law_s`; reports
    /// each vehicle heard or missing as it changes.
    pub fn tick(&mut self, t_law_s: f64, t_s: f64) {
        self.ticks += 1;
        if let Err(e) = self.station.tick(t_law_s) {
            tracing::warn!("station: {e}");
        }
        if let Some(m) = self.station.take_adopted() {
            self.adopt(m, t_law_s, t_s);
        }
        if !self.knows_offsets && self.station.newest_plan().is_none() {
            let all_on_configuration = self.station.shown().iter().all(|s| {
                s.as_ref().is_some_and(|s| {
                    s.state.plan_seq.is_none()
                        && (t_law_s - s.state.law_time_s).abs() <= self.cfg.stale_after_s
                })
            });
            if all_on_configuration {
                self.knows_offsets = true;
                self.events.emit_at(
                    t_s,
                    None,
                    EventKind::Info {
                        text: "every vehicle heard flying the configuration's plan (none has \
                               received a plan): the station's plan is the fleet's"
                            .into(),
                    },
                );
            }
        }
        for j in 0..self.names.len() {
            let fresh = self
                .age_s(j, t_law_s)
                .is_some_and(|a| a <= self.cfg.stale_after_s);
            if fresh != self.fresh[j] {
                self.fresh[j] = fresh;
                let text = if fresh {
                    "heard by the station".to_string()
                } else {
                    format!(
                        "missing: no state within {} s of law time",
                        self.cfg.stale_after_s
                    )
                };
                self.events
                    .emit_at(t_s, Some(&self.names[j]), EventKind::Info { text });
            }
        }
    }

    /// Makes `m`, the fleet's newest plan heard from elsewhere, the station's: its plan is the
    /// configuration's with `m` applied as every agent applies it (so the API shows what the
    /// fleet flies once any blend under way is over; during one, the blend's start may differ
    /// from the agents', which blend from the plan before `m`), its gains `m`'s, else the
    /// configuration's, and its mode `m`'s.
    fn adopt(&mut self, m: PlanMsg, t_law_s: f64, t_s: f64) {
        let fleet = self.station.fleet().to_string();
        let built = self
            .cfg
            .flight_plan()
            .map_err(|e| e.to_string())
            .and_then(|flight| {
                let mut p = AgentPlan::new(&fleet, flight).map_err(|e| e.to_string())?;
                p.receive(m.clone());
                p.advance(t_law_s, t_law_s.max(m.switch_at_s));
                if p.switches().is_empty() {
                    return Err(
                        "the plan's reference change is refused by the reference generator".into(),
                    );
                }
                Ok(p.flight().clone())
            });
        let plan = match built {
            Ok(p) => p,
            Err(e) => {
                tracing::warn!("station: the fleet's plan {} not adopted: {e}", m.seq);
                return;
            }
        };
        self.plan = plan;
        self.mode = m.mode;
        self.gains = m.gains.unwrap_or(self.cfg.gains);
        self.tuning_version += 1;
        self.knows_offsets = true;
        let _ = self.graph.set_offsets(m.offsets_m.clone());
        self.events.emit_at(
            t_s,
            None,
            EventKind::Info {
                text: format!(
                    "adopted the fleet's plan {} ({:?}, switched at law time {:.3} s) from the agents",
                    m.seq, m.mode, m.switch_at_s
                ),
            },
        );
    }

    /// Law time since vehicle `j`'s newest state, s (`None`: never heard).
    fn age_s(&self, j: usize, t_law_s: f64) -> Option<f64> {
        self.station.shown()[j]
            .as_ref()
            .map(|s| (t_law_s - s.state.law_time_s).max(0.0))
    }

    fn in_law(&self, j: usize, t_law_s: f64) -> bool {
        self.station.shown()[j]
            .as_ref()
            .is_some_and(|s| s.state.active)
            && self
                .age_s(j, t_law_s)
                .is_some_and(|a| a <= self.cfg.stale_after_s)
    }

    /// The snapshot at law time `t_law_s` (`t_s` since the station started).
    pub fn fill(&mut self, s: &mut Snapshot, t_law_s: f64, t_s: f64) {
        let t = t_law_s;
        self.offsets.copy_from_slice(self.graph.offsets());
        self.plan.sample_into(t, &mut self.refs, &mut self.offsets);
        s.seq = self.ticks;
        s.t_s = t_s;
        s.t_law_s = Some(t);
        super::projection::fill_plan(s, &self.plan, t);
        s.edges = edge_views(&self.graph);
        s.stats.ticks = self.ticks;
        let mut positions: Vec<Option<V3>> = Vec::with_capacity(self.names.len());
        for (j, v) in s.vehicles.iter_mut().enumerate() {
            let age = self.age_s(j, t);
            let in_law = self.in_law(j, t);
            let shown = self.station.shown()[j].as_ref();
            let fresh = age.is_some_and(|a| a <= self.cfg.stale_after_s);
            v.telemetry_age_s = age;
            v.link = match age {
                None => LinkState::Waiting,
                Some(_) if fresh => LinkState::Ok,
                Some(a) if a < LINK_LOST_S => LinkState::Stale,
                Some(_) => LinkState::Lost,
            };
            // What a law state says: in the law, or out of it with fresh telemetry (waiting
            // to engage, or held by the plan), or nothing heard lately.
            (v.phase, v.hold) = match (age, in_law, fresh, self.mode) {
                (None, ..) => (Phase::Connecting, None),
                (_, true, ..) => (Phase::Flying, None),
                (_, false, true, FleetMode::Hold) => (Phase::Holding, Some(HoldCause::Operator)),
                (_, false, true, FleetMode::Land) => (Phase::Landing, None),
                (_, false, true, FleetMode::Fly) => (Phase::Ready, None),
                (_, false, false, _) => (Phase::Lost, None),
            };
            v.in_law = in_law;
            let p = shown.and_then(|s| s.state.position_m).filter(|_| fresh);
            positions.push(p);
            v.p_m = p.map(Into::into);
            v.offset_m = self.offsets[j].into();
            v.v_ref_mps = self.refs[j].v.into();
            v.frames_received = u64::from(shown.is_some());
            self.fill_internals(v, j, shown.filter(|_| in_law).and_then(|s| s.internals), t);
        }
        // As the central snapshot: the worst edge error among the vehicles shown, and the
        // centroid of those in the law.
        s.formation_error_m =
            super::projection::worst_edge_error_m(&self.graph, &self.offsets, |j| positions[j]);
        let flying: Vec<V3> = (0..self.names.len())
            .filter(|&j| s.vehicles[j].in_law)
            .filter_map(|j| positions[j])
            .collect();
        s.centroid_m =
            (!flying.is_empty()).then(|| (flying.iter().sum::<V3>() / flying.len() as f64).into());
    }

    /// What the vehicle's law computed, from the newest internals its agent sent (one state in
    /// ten carries them), while it is in the law and they are at most `stale_after_s` plus
    /// their period old: the thrust and rates shaped as its agent shapes them for PX4, the
    /// velocity estimate and its error to the plan's reference, the disturbance estimate when
    /// the configuration has one. Empty otherwise, as the central snapshot out of the law.
    fn fill_internals(
        &self,
        v: &mut super::snapshot::VehicleView,
        j: usize,
        internals: Option<(Internals, f64)>,
        t_law_s: f64,
    ) {
        let max_age_s = self.cfg.stale_after_s + INTERNALS_EVERY as f64 / self.cfg.rate_hz;
        let fresh = internals.filter(|(_, at)| (t_law_s - at).abs() <= max_age_s);
        let Some((i, _)) = fresh else {
            v.thrust_n = None;
            v.thrust_norm = None;
            v.clamped = false;
            v.rate_sp_radps = None;
            v.v_est_mps = None;
            v.v_err_mps = None;
            v.disturbance_mps2 = None;
            v.disturbance_fraction = None;
            return;
        };
        let sp = Setpoint::shaped(
            i.thrust_n,
            i.rate_sp_radps,
            self.cfg.vehicles[j].thrust_max_n,
            self.cfg.max_rate_radps,
            true,
        );
        v.thrust_n = Some(i.thrust_n);
        v.thrust_norm = Some(sp.thrust_norm);
        v.clamped = sp.clamped;
        v.rate_sp_radps = Some(sp.rates_radps.into());
        v.v_est_mps = Some(i.v_est_mps.into());
        v.v_err_mps = Some((i.v_est_mps - self.refs[j].v).norm());
        v.disturbance_mps2 = self.cfg.observer.map(|_| i.d_comp_mps2.into());
        v.disturbance_fraction = self.cfg.observer.map(|o| i.d_comp_mps2.norm() / o.max_mps2);
    }

    /// The plan and the tuning for a check, as of [`STATION_LEAD_S`] after `t_law_s`: a change
    /// planned on it starts after its message had time to reach every agent. Law time always
    /// runs (from the fleet's epoch), so a change blends.
    pub fn view(&self, t_law_s: f64) -> PlanView {
        PlanView {
            plan: self.plan.clone(),
            t_law_s: t_law_s + STATION_LEAD_S,
            engaged: true,
            anyone_flying: (0..self.names.len()).any(|j| self.in_law(j, t_law_s)),
            gains: self.gains,
            graph: self.graph.clone(),
            tuning_version: self.tuning_version,
            cfg: self.cfg.clone(),
        }
    }

    /// Refuses a change that would fly this station's offsets before it has set them.
    fn check_knows_offsets(&self, field: &str) -> Result<(), ServiceError> {
        if self.knows_offsets {
            return Ok(());
        }
        Err(ServiceError::new(
            ErrorKind::Conflict,
            field,
            "decentralised mode: this station does not know the fleet's offsets yet (it learns \
             the fleet's plan from the agents once it hears them: none heard carrying a plan \
             has answered yet, or not every vehicle is heard); a plan carries every offset, so \
             wait, or change the formation first (PUT /api/formation with every vehicle's \
             offset, transition_s given)",
        ))
    }

    /// Publishes the whole plan as it stands, switching at `switch_at_s` (a blend of
    /// `transition_s`; `gains`: new gains from the switch on).
    fn publish(
        &mut self,
        t_law_s: f64,
        switch_at_s: f64,
        transition_s: f64,
        gains: Option<Gains>,
    ) -> Result<u64, ServiceError> {
        let seq = self
            .station
            .publish_plan(
                t_law_s,
                switch_at_s,
                transition_s,
                self.mode,
                self.plan.reference.target().clone(),
                self.plan.offsets.target().to_vec(),
                gains,
            )
            .map_err(|e| ServiceError::new(ErrorKind::Unavailable, "plan", e.to_string()))?;
        tracing::info!(
            "plan {seq} published: {:?}, switch at law time {switch_at_s:.3} s, transition {transition_s} s",
            self.mode
        );
        Ok(seq)
    }

    /// Applies one request at law time `t_law_s`.
    pub(crate) fn handle(&mut self, req: Request, t_law_s: f64, t_s: f64) {
        match req {
            Request::GetFormation { reply } => {
                let _ = reply.send(self.formation_state(t_law_s));
            }
            Request::GetReference { reply } => {
                let _ = reply.send(self.reference_state(t_law_s));
            }
            Request::GetGains { reply } => {
                let _ = reply.send(GainsState {
                    gains: self.gains,
                    report: gain_report_for(&self.gains, &self.cfg),
                });
            }
            Request::Vehicle { reply, .. } => {
                let _ = reply.send(Err(refused("vehicle", VEHICLE_COMMAND_REFUSAL)));
            }
            Request::Fleet { action, reply } => {
                let _ = reply.send(self.fleet_command(action, t_law_s, t_s));
            }
            Request::TaskFailed { .. } => {}
            Request::View { reply } => {
                let _ = reply.send(self.view(t_law_s));
            }
            Request::CommitFormation { planned, reply } => {
                let _ = reply.send(self.commit_formation(planned, t_law_s, t_s));
            }
            Request::CommitReference { planned, reply } => {
                let _ = reply.send(self.commit_reference(planned, t_law_s, t_s));
            }
            Request::CommitGains { planned, reply } => {
                let _ = reply.send(self.commit_gains(planned, t_law_s, t_s));
            }
            Request::CommitCancel { reply, .. } => {
                let _ = reply.send(Commit::Refused(refused(
                    "what",
                    "decentralised mode: a transition under way cannot be cancelled (every \
                     agent refuses a plan that changes the offsets or the reference while the \
                     offsets move); wait for its end and change the formation again",
                )));
            }
        }
    }

    fn formation_state(&self, t: f64) -> FormationState {
        super::projection::formation_state(&self.plan, &self.graph, &self.cfg, t)
    }

    fn reference_state(&self, t: f64) -> ReferenceState {
        super::projection::reference_state(&self.plan, &self.cfg, t)
    }

    fn commit_formation(
        &mut self,
        planned: PlannedFormation,
        t_law_s: f64,
        t_s: f64,
    ) -> Commit<FormationAnswer> {
        if planned.graph.is_some() {
            return Commit::Refused(refused(
                "edges",
                "decentralised mode: every agent builds the graph from the configuration; a \
                 plan message carries the offsets, the reference and the gains, not edges",
            ));
        }
        let Some(c) = planned.offsets else {
            return Commit::Refused(refused("formation", "nothing to change"));
        };
        let t_start_s = c.t_start_s;
        let change = match self.plan.commit_offsets(t_law_s, c) {
            Ok(c) => c,
            Err(e) if worth_replanning(&e) => return Commit::Replan,
            Err(e) => return Commit::Refused(plan_error(e, "transition_s")),
        };
        if !change.unchanged {
            if let Err(e) = self.publish(t_law_s, t_start_s, change.transition_s, None) {
                return Commit::Refused(e);
            }
            self.knows_offsets = true;
            let _ = self.graph.set_offsets(self.plan.offsets.target().to_vec());
            self.events.emit_at(
                t_s,
                None,
                EventKind::FormationChanged {
                    duration_s: change.transition_s,
                    offsets_m: by_name(&self.names, self.plan.offsets.target()),
                },
            );
        }
        Commit::Done(FormationAnswer {
            offsets_m: by_name(&self.names, self.plan.offsets.target()),
            assignment: planned.assignment.map(|a| {
                self.names
                    .iter()
                    .cloned()
                    .zip(a)
                    .collect::<BTreeMap<String, usize>>()
            }),
            transition_s: change.transition_s,
            min_transition_s: change.min_transition_s,
            min_pair_distance_m: change.min_pair_distance_m,
            closest_pair: change
                .closest_pair
                .map(|(a, b)| [self.names[a].clone(), self.names[b].clone()]),
            edges: edge_views(&self.graph),
            unchanged: change.unchanged,
            start_law_s: t_start_s,
        })
    }

    fn commit_reference(
        &mut self,
        planned: ReferenceChange,
        t_law_s: f64,
        t_s: f64,
    ) -> Commit<ReferenceAnswer> {
        if let Err(e) = self.check_knows_offsets("reference") {
            return Commit::Refused(e);
        }
        match self.plan.commit_reference(t_law_s, planned) {
            Ok(o) => {
                if let Err(e) = self.publish(t_law_s, o.t_start_s, o.transition_s, None) {
                    return Commit::Refused(e);
                }
                self.events.emit_at(
                    t_s,
                    None,
                    EventKind::ReferenceChanged {
                        reference: o.target.clone(),
                        duration_s: o.transition_s,
                    },
                );
                Commit::Done(ReferenceAnswer {
                    reference: o.target,
                    transition_s: o.transition_s,
                    start_law_s: o.t_start_s,
                })
            }
            Err(e) if worth_replanning(&e) => Commit::Replan,
            Err(e) => Commit::Refused(plan_error(e, "reference")),
        }
    }

    fn commit_gains(
        &mut self,
        planned: PlannedGains,
        t_law_s: f64,
        t_s: f64,
    ) -> Commit<GainsState> {
        if let Err(e) = self.check_knows_offsets("gains") {
            return Commit::Refused(e);
        }
        if planned.tuning_version != self.tuning_version
            || planned.plan_version != self.plan.version()
        {
            return Commit::Replan;
        }
        if let Err(e) = self.plan.set_limit(t_law_s, planned.limit_mps2) {
            return Commit::Refused(plan_error(e, "gains"));
        }
        self.gains = planned.gains;
        self.tuning_version += 1;
        if let Err(e) = self.publish(t_law_s, t_law_s + STATION_LEAD_S, 0.0, Some(planned.gains)) {
            return Commit::Refused(e);
        }
        self.events.emit_at(t_s, None, EventKind::GainsChanged);
        Commit::Done(GainsState {
            gains: planned.gains,
            report: planned.report,
        })
    }

    /// Hold, resume and land as the plan's mode, every vehicle answered at once (the agents
    /// carry it out at the switch; the snapshot shows them do it).
    fn fleet_command(
        &mut self,
        action: VehicleAction,
        t_law_s: f64,
        t_s: f64,
    ) -> Vec<(usize, Result<super::handle::Pending, ServiceError>)> {
        let mode = match action {
            VehicleAction::Hold => Ok(FleetMode::Hold),
            VehicleAction::Resume => Ok(FleetMode::Fly),
            VehicleAction::Land => Ok(FleetMode::Land),
            VehicleAction::Start => Err(refused(
                "action",
                "decentralised mode: every gcs agent starts its vehicle by itself",
            )),
        };
        let mode = mode.and_then(|m| match m {
            FleetMode::Fly => self.check_knows_offsets("action").map(|()| m),
            _ => Ok(m),
        });
        let published = mode.and_then(|mode| {
            let was = self.mode;
            self.mode = mode;
            let switch_at_s = t_law_s + STATION_LEAD_S;
            match self.publish(t_law_s, switch_at_s, 0.0, None) {
                Ok(seq) => Ok((seq, switch_at_s)),
                Err(e) => {
                    self.mode = was;
                    Err(e)
                }
            }
        });
        if let Ok((seq, switch_at_s)) = &published {
            self.events.emit_at(
                t_s,
                None,
                EventKind::Info {
                    text: format!(
                        "plan {seq}: the fleet's mode {:?} from law time {switch_at_s:.3} s",
                        self.mode
                    ),
                },
            );
        }
        (0..self.names.len())
            .map(|j| {
                let r = published.clone().map(|(seq, switch_at_s)| {
                    let (tx, rx) = oneshot::channel();
                    let _ = tx.send(CommandOutcome {
                        vehicle: self.names[j].clone(),
                        action,
                        ok: true,
                        phase: if self.in_law(j, t_law_s) {
                            Phase::Flying
                        } else {
                            Phase::Ready
                        },
                        results: Vec::new(),
                        reason: Some(format!(
                            "published as plan {seq}: its agent switches at law time {switch_at_s:.3} s"
                        )),
                    });
                    rx
                });
                (j, r)
            })
            .collect()
    }

    /// Whether the station has published a plan yet (a fresh one has not: see the module).
    pub fn has_published(&self) -> bool {
        self.station.newest_plan().is_some()
    }

    pub fn station(&self) -> &Station<T> {
        &self.station
    }
}

/// The running station: its handle, and the thread that ticks it.
pub struct StationService {
    handle: ServiceHandle,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl StationService {
    /// Starts the station's thread on `transport` (ticking at `cfg.rate_hz`, law time from
    /// `epoch_unix_s`) behind a [`ServiceHandle`]; call it within a tokio runtime.
    pub fn start<T: StateTransport + Send + 'static>(
        cfg: Config,
        fleet: &str,
        epoch_unix_s: f64,
        transport: T,
    ) -> anyhow::Result<Self> {
        let t0 = Instant::now();
        let events = Arc::new(Events::new(t0));
        let names: Vec<String> = cfg.vehicles.iter().map(|v| v.name.clone()).collect();
        let first_seq = SystemTime::now()
            .duration_since(UNIX_EPOCH)
            .map_or(0, |d| d.as_millis() as u64);
        let cfg = Arc::new(cfg);
        let mut core = StationCore::new(cfg.clone(), fleet, transport, first_seq, events.clone())?;
        let (mut publisher, snapshot) = Publisher::new(initial_snapshot(&cfg));
        let history = Arc::new(History::new(names.clone()));
        let cancel = CancellationToken::new();
        let (tx, mut rx) = mpsc::channel::<Request>(64);
        let handle = ServiceHandle {
            requests: tx,
            snapshot,
            events,
            history: history.clone(),
            cancel: cancel.clone(),
            info: Arc::new(ServiceInfo {
                names,
                rate_hz: cfg.rate_hz,
                ws_rate_hz: cfg.ws_rate_hz,
                command_wait: Duration::from_secs(5),
                auth_required: Default::default(),
                replay: None,
                station: true,
            }),
        };
        // The same sampling task as the central service's (needs the caller's runtime).
        tokio::spawn(super::history::record(
            history,
            handle.subscribe_snapshots(),
        ));
        let period = Duration::from_secs_f64(1.0 / cfg.rate_hz);
        let thread = std::thread::Builder::new()
            .name("station".into())
            .spawn(move || {
                let mut next = Instant::now();
                while !cancel.is_cancelled() {
                    let t_s = t0.elapsed().as_secs_f64();
                    let t_law_s = unix_now_s() - epoch_unix_s;
                    while let Ok(req) = rx.try_recv() {
                        core.handle(req, t_law_s, t_s);
                    }
                    core.tick(t_law_s, t_s);
                    publisher.publish(|s| core.fill(s, t_law_s, t_s));
                    next += period;
                    let now = Instant::now();
                    if next > now {
                        std::thread::sleep(next - now);
                    } else {
                        next = now;
                    }
                }
            })?;
        Ok(Self {
            handle,
            thread: Some(thread),
        })
    }

    pub fn handle(&self) -> ServiceHandle {
        self.handle.clone()
    }

    /// Stops the thread (the fleet flies on: the station is not in the control loop).
    pub fn stop(mut self) {
        self.handle.shutdown();
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::agent::plan::{AgentPlan, PlanMsg, PLAN_MAGIC};
    use crate::agent::state::LawState;
    use crate::agent::transport::{Inbound, MemoryBus, MemoryTransport};
    use crate::service::checks::plan_formation;
    use crate::service::handle::FormationRequest;

    const DEMO: &str = include_str!("../../../config/demo.toml");

    fn core(bus: &MemoryBus) -> StationCore<MemoryTransport> {
        let cfg = Arc::new(Config::parse(DEMO).unwrap());
        let t0 = Instant::now();
        StationCore::new(
            cfg,
            "f",
            bus.endpoint(Inbound::PERFECT),
            1000,
            Arc::new(Events::new(t0)),
        )
        .unwrap()
    }

    /// The plan messages `agent` received since its last poll.
    fn plans(agent: &mut MemoryTransport) -> Vec<PlanMsg> {
        let mut out = Vec::new();
        agent.poll(&mut |b| {
            if b.get(..2) == Some(&PLAN_MAGIC[..]) {
                out.push(PlanMsg::decode(b).unwrap());
            }
        });
        out
    }

    /// Every vehicle in the law, heard at `t` (so that a change is a blend among flyers), each
    /// state carrying `plan_seq`.
    fn hear_all(
        bus: &MemoryBus,
        agent: &mut MemoryTransport,
        c: &StationCore<MemoryTransport>,
        t: f64,
        plan_seq: Option<u64>,
    ) {
        for (j, d) in c.cfg.graph.offsets().iter().enumerate() {
            agent
                .publish(&LawState {
                    fleet: "f".into(),
                    vehicle: j as u16,
                    seq: 1,
                    exchange: 0,
                    law_time_s: t,
                    sent_unix_ns: 0,
                    active: true,
                    xi_m: *d,
                    torque: None,
                    position_m: Some(*d + V3::new(0.0, 0.0, -5.0)),
                    echo: None,
                    plan_seq,
                    internals: None,
                })
                .unwrap();
        }
        bus.set_time(t);
    }

    fn ask<T>(
        c: &mut StationCore<MemoryTransport>,
        t: f64,
        make: impl FnOnce(oneshot::Sender<T>) -> Request,
    ) -> T {
        let (tx, mut rx) = oneshot::channel();
        c.handle(make(tx), t, t);
        rx.try_recv().expect("answered at once")
    }

    /// A fresh station publishes nothing, then a checked formation change goes out whole with
    /// its switch after the lead, is republished, and an agent's plan flies it.
    #[test]
    fn a_fresh_station_is_silent_until_a_change_which_an_agent_flies() {
        let bus = MemoryBus::new();
        let mut c = core(&bus);
        let mut agent = bus.endpoint(Inbound::PERFECT);
        for k in 0..50 {
            let t = 10.0 + 0.02 * f64::from(k);
            hear_all(&bus, &mut agent, &c, t, None);
            c.tick(t, t);
        }
        assert!(plans(&mut agent).is_empty(), "a fresh station published");
        assert!(!c.has_published());
        let t = 11.0;
        let mut snap = initial_snapshot(&c.cfg);
        c.fill(&mut snap, t, t);
        assert!(snap
            .vehicles
            .iter()
            .all(|v| v.phase == Phase::Flying && v.p_m.is_some()));
        assert_eq!(snap.formation_error_m, Some(0.0));
        let names: Vec<String> = c.names.clone();
        let to: BTreeMap<String, [f64; 3]> = c
            .cfg
            .graph
            .offsets()
            .iter()
            .zip(&names)
            .map(|(d, n)| (n.clone(), [d.x * 1.5, d.y * 1.5, d.z]))
            .collect();
        let (spec, _) = FormationRequest {
            offsets_m: Some(to.clone()),
            ..Default::default()
        }
        .to_spec(&names)
        .unwrap();
        let view = ask(&mut c, t, |reply| Request::View { reply });
        assert_eq!(view.t_law_s, t + STATION_LEAD_S);
        let planned = plan_formation(&view, &spec, view.t_law_s).unwrap();
        let answer = match ask(&mut c, t, |reply| Request::CommitFormation {
            planned,
            reply,
        }) {
            Commit::Done(a) => a,
            other => panic!("{other:?}"),
        };
        assert_eq!(answer.start_law_s, t + STATION_LEAD_S);
        let sent = plans(&mut agent);
        assert_eq!(sent.len(), 1);
        let m = &sent[0];
        assert_eq!(
            (m.seq, m.switch_at_s, m.mode),
            (1000, t + STATION_LEAD_S, FleetMode::Fly)
        );
        assert_eq!(m.transition_s, answer.transition_s);
        assert_eq!(
            m.reference, c.cfg.reference,
            "the whole plan: the reference too"
        );
        // Republished, same sequence number, at the first tick REPUBLISH_S after.
        let t_next = t + REPUBLISH_S + 0.02;
        c.tick(t_next, t_next);
        bus.set_time(t_next);
        let again = plans(&mut agent);
        assert_eq!(again.len(), 1);
        assert_eq!(again[0].seq, 1000);
        // An agent that starts on the configuration's plan flies the station's.
        let mut p = AgentPlan::new("f", c.cfg.flight_plan().unwrap()).unwrap();
        assert!(p.receive(m.clone()));
        assert!(!p.receive(again[0].clone()), "a republication is not newer");
        p.advance(m.switch_at_s - 0.02, m.switch_at_s);
        assert_eq!(p.switches().len(), 1);
        assert!(!p.switches()[0].late);
        let end = m.switch_at_s + m.transition_s;
        let flown = p.flight().offsets.current(end);
        for (j, n) in names.iter().enumerate() {
            assert!((flown[j] - V3::from(to[n])).norm() < 1e-9, "{n}");
        }
        let f = ask(&mut c, end, |reply| Request::GetFormation { reply });
        assert_eq!(f.offsets_m, to);
    }

    /// What a station cannot do is refused with why, and changes nothing; a resume waits for
    /// the fleet's offsets (here the vehicles carry a plan nobody answers for), a hold does not.
    #[test]
    fn what_a_station_cannot_do_is_refused_with_the_reason() {
        let bus = MemoryBus::new();
        let mut c = core(&bus);
        let mut agent = bus.endpoint(Inbound::PERFECT);
        hear_all(&bus, &mut agent, &c, 5.0, Some(7));
        c.tick(5.0, 5.0);
        let r = ask(&mut c, 5.0, |reply| Request::Vehicle {
            vehicle: 0,
            action: VehicleAction::Hold,
            reply,
        });
        let e = r.unwrap_err();
        assert_eq!(e.kind, ErrorKind::Unprocessable);
        assert!(e.reason.contains("no MAVLink link"), "{e}");
        let per = ask(&mut c, 5.0, |reply| Request::Fleet {
            action: VehicleAction::Resume,
            reply,
        });
        for (_, r) in per {
            let e = r.unwrap_err();
            assert_eq!(e.kind, ErrorKind::Conflict);
            assert!(
                e.reason.contains("does not know the fleet's offsets yet"),
                "{e}"
            );
        }
        assert!(plans(&mut agent).is_empty());
        let per = ask(&mut c, 5.0, |reply| Request::Fleet {
            action: VehicleAction::Hold,
            reply,
        });
        for (_, r) in per {
            let mut rx = r.unwrap();
            let o = rx.try_recv().unwrap();
            assert!(o.ok && o.reason.unwrap().contains("plan 1000"));
        }
        let sent = plans(&mut agent);
        assert_eq!(sent.len(), 1);
        assert_eq!(sent[0].mode, FleetMode::Hold);
        assert_eq!(sent[0].switch_at_s, 5.0 + STATION_LEAD_S);
        let mut snap = initial_snapshot(&c.cfg);
        c.fill(&mut snap, 5.0, 5.0);
        assert!(
            snap.vehicles.iter().all(|v| v.phase == Phase::Flying),
            "still in the law"
        );
    }

    /// The law's columns of the snapshot come from the newest internals a vehicle sent, kept
    /// over the states without them, shaped as its agent shapes its setpoint; stale ones and a
    /// vehicle out of the law show none.
    #[test]
    fn the_snapshot_shows_the_internals_the_agents_send() {
        let bus = MemoryBus::new();
        let mut c = core(&bus);
        let mut agent = bus.endpoint(Inbound::PERFECT);
        let internals = Internals {
            thrust_n: 1e3,
            rate_sp_radps: V3::new(10.0, 0.0, 0.0),
            v_est_mps: V3::new(0.3, -0.4, 0.0),
            d_comp_mps2: V3::new(0.0, 0.5, 0.0),
        };
        let state = |j: u16, t: f64, with: bool, active: bool| LawState {
            fleet: "f".into(),
            vehicle: j,
            seq: (t * 50.0) as u64,
            exchange: 0,
            law_time_s: t,
            sent_unix_ns: 0,
            active,
            xi_m: V3::zeros(),
            torque: None,
            position_m: Some(V3::new(0.0, 0.0, -5.0)),
            echo: None,
            plan_seq: None,
            internals: with.then_some(internals),
        };
        // Vehicle 0 sends internals at 10.0 s, then states without them; vehicle 1 none;
        // vehicle 2 internals while out of the law.
        agent.publish(&state(0, 10.0, true, true)).unwrap();
        agent.publish(&state(2, 10.0, true, false)).unwrap();
        bus.set_time(10.0);
        c.tick(10.0, 10.0);
        agent.publish(&state(0, 10.1, false, true)).unwrap();
        agent.publish(&state(1, 10.1, false, true)).unwrap();
        agent.publish(&state(2, 10.1, false, false)).unwrap();
        bus.set_time(10.1);
        c.tick(10.1, 10.1);
        let mut snap = initial_snapshot(&c.cfg);
        c.fill(&mut snap, 10.1, 10.1);
        let v = &snap.vehicles[0];
        let max_rate = c.cfg.max_rate_radps;
        assert_eq!(v.thrust_n, Some(1e3));
        assert_eq!(
            (v.thrust_norm, v.clamped),
            (Some(1.0), true),
            "shaped as for PX4"
        );
        assert!((V3::from(v.rate_sp_radps.unwrap()).norm() - max_rate).abs() < 1e-12);
        assert_eq!(v.v_est_mps, Some([0.3, -0.4, 0.0]));
        let v_ref = V3::from(v.v_ref_mps);
        assert!((v.v_err_mps.unwrap() - (V3::new(0.3, -0.4, 0.0) - v_ref).norm()).abs() < 1e-12);
        assert_eq!(v.disturbance_mps2.is_some(), c.cfg.observer.is_some());
        for j in [1, 2] {
            let v = &snap.vehicles[j];
            assert_eq!((v.thrust_n, v.v_est_mps), (None, None), "vehicle {j}");
        }
        // Stale: more than stale_after_s plus their period after their state.
        let late = 10.0 + c.cfg.stale_after_s + INTERNALS_EVERY as f64 / c.cfg.rate_hz + 0.05;
        agent.publish(&state(0, late, false, true)).unwrap();
        bus.set_time(late);
        c.tick(late, late);
        c.fill(&mut snap, late, late);
        assert_eq!(snap.vehicles[0].thrust_n, None);
    }

    /// The asks (and plans) on the plan key since the endpoint's last poll.
    fn asks(agent: &mut MemoryTransport) -> Vec<crate::agent::plan::PlanAsk> {
        let mut out = Vec::new();
        agent.poll(&mut |b| {
            if let Ok(a) = crate::agent::plan::PlanAsk::decode(b) {
                out.push(a);
            }
        });
        out
    }

    /// A fresh station among vehicles that carry plan 5000 asks one of them for it (every
    /// PLAN_ASK_GAP_S, the carriers in turn), adopts the plan an agent answers with (its
    /// offsets, gains and mode shown by the API, its next plan numbered above it), and takes a
    /// resume then; among vehicles all on no plan it knows the configuration's is flown.
    #[test]
    fn a_fresh_station_learns_the_fleets_plan_from_the_agents() {
        use crate::agent::plan::PLAN_ASK_GAP_S;
        let bus = MemoryBus::new();
        let mut c = core(&bus);
        let mut agent = bus.endpoint(Inbound::PERFECT);
        let mut t = 20.0;
        let mut sent = Vec::new();
        for _ in 0..60 {
            hear_all(&bus, &mut agent, &c, t, Some(5000));
            c.tick(t, t);
            bus.set_time(t);
            sent.extend(asks(&mut agent));
            t += 0.02;
        }
        let expected = (60.0 * 0.02 / PLAN_ASK_GAP_S).ceil() as usize;
        assert_eq!(sent.len(), expected, "{sent:?}");
        assert!(sent.iter().all(|a| a.seq == 5000 && a.fleet == "f"));
        let answerers: Vec<u16> = sent.iter().map(|a| a.answerer).collect();
        assert_eq!(
            answerers,
            (0..expected as u16).collect::<Vec<_>>(),
            "in turn"
        );
        let per = ask(&mut c, t, |reply| Request::Fleet {
            action: VehicleAction::Resume,
            reply,
        });
        assert!(
            per.iter().all(|(_, r)| r.is_err()),
            "resume before the plan"
        );
        // An agent answers: plan 5000, the wide square, faster gains, the fleet held.
        let wide: Vec<V3> = c.cfg.graph.offsets().iter().map(|d| d * 1.5).collect();
        let gains = Gains {
            k_d: c.cfg.gains.k_d * 1.5,
            ..c.cfg.gains
        };
        agent
            .publish_plan(&PlanMsg {
                fleet: "f".into(),
                seq: 5000,
                switch_at_s: 3.0,
                transition_s: 2.0,
                sent_unix_ns: 0,
                mode: FleetMode::Hold,
                reference: c.cfg.reference.clone(),
                offsets_m: wide.clone(),
                gains: Some(gains),
            })
            .unwrap();
        bus.set_time(t);
        c.tick(t, t);
        assert_eq!(c.station().plans_adopted(), 1);
        let f = ask(&mut c, t, |reply| Request::GetFormation { reply });
        for (j, n) in c.names.clone().iter().enumerate() {
            assert_eq!(f.offsets_m[n], <[f64; 3]>::from(wide[j]), "{n}");
        }
        let g = ask(&mut c, t, |reply| Request::GetGains { reply });
        assert_eq!(g.gains, gains);
        let mut snap = initial_snapshot(&c.cfg);
        hear_all(&bus, &mut agent, &c, t, Some(5000));
        c.tick(t, t);
        c.fill(&mut snap, t, t);
        assert_eq!(
            snap.formation_error_m.map(|e| e > 1.0),
            Some(true),
            "against the wide square"
        );
        // No more asks once it has the plan; it republishes the adopted plan instead.
        let _ = plans(&mut agent);
        for _ in 0..30 {
            t += 0.02;
            c.tick(t, t);
            bus.set_time(t);
        }
        let mut heard = (0, 0);
        agent.poll(&mut |b| match b.get(..2) {
            Some(m) if m == &PLAN_MAGIC[..] => heard.0 += 1,
            Some(m) if m == &crate::agent::plan::ASK_MAGIC[..] => heard.1 += 1,
            _ => {}
        });
        assert!(heard.0 >= 2 && heard.1 == 0, "{heard:?}");
        let per = ask(&mut c, t, |reply| Request::Fleet {
            action: VehicleAction::Resume,
            reply,
        });
        assert!(
            per.iter().all(|(_, r)| r.is_ok()),
            "resume with the fleet's plan"
        );
        let out = plans(&mut agent);
        assert_eq!(out.len(), 1);
        assert_eq!((out[0].seq, out[0].mode), (5001, FleetMode::Fly));
        assert_eq!(
            out[0].offsets_m, wide,
            "the fleet's offsets, not the configuration's"
        );

        // Another fresh station among vehicles on no plan at all: the configuration's plan is
        // the fleet's, so a resume goes through at once and nobody is asked.
        let bus = MemoryBus::new();
        let mut c = core(&bus);
        let mut agent = bus.endpoint(Inbound::PERFECT);
        hear_all(&bus, &mut agent, &c, 5.0, None);
        c.tick(5.0, 5.0);
        assert!(asks(&mut agent).is_empty());
        let per = ask(&mut c, 5.0, |reply| Request::Fleet {
            action: VehicleAction::Resume,
            reply,
        });
        assert!(per.iter().all(|(_, r)| r.is_ok()));
    }
}
