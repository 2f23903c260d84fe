//! The service's one seam: a cloneable [`ServiceHandle`] that the command line, the HTTP API and
//! the tests all use. Every change goes to the control task as a request with a reply channel
//! and takes effect at a tick boundary, atomically, or is refused with a typed
//! [`ServiceError`] and changes nothing. State comes out through a `watch` of the latest
//! snapshot and a `broadcast` of events; shutdown is a cancellation token.

use std::collections::BTreeMap;
use std::sync::Arc;
use std::time::Duration;

use nalgebra::Vector3;
use serde::{Deserialize, Serialize};
use tokio::sync::{broadcast, mpsc, oneshot, watch};
use tokio_util::sync::CancellationToken;

use super::events::{Event, Events};
use super::fleet::Phase;
use super::history::{History, HistoryPage};
use super::snapshot::{EdgeView, Snapshot, Transition};
use crate::law::{GainReport, Gains, ReferenceKind};
use crate::plan::presets::Preset;

type V3 = Vector3<f64>;

/// How a request failed; the API maps it to an HTTP status (docs/api.md §1).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, utoipa::ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum ErrorKind {
    /// Malformed: wrong shape, unknown key, bad JSON (400).
    BadRequest,
    /// Unknown vehicle (404).
    NotFound,
    /// Conflicts with the current state; may succeed later (409).
    Conflict,
    /// Well-formed but refused by a check (422).
    Unprocessable,
    /// The vehicle refused or did not answer (502).
    Vehicle,
    /// The control loop has stopped (503).
    Unavailable,
}

/// A refusal: what, and why.
#[derive(Debug, Clone, PartialEq, Serialize, utoipa::ToSchema, thiserror::Error)]
#[error("{field}: {reason}")]
pub struct ServiceError {
    pub kind: ErrorKind,
    /// The request field at fault (`offsets_m.uav9`, `transition_s`, `gains.k_d`, ...).
    pub field: String,
    pub reason: String,
}

impl ServiceError {
    pub fn new(kind: ErrorKind, field: impl Into<String>, reason: impl Into<String>) -> Self {
        Self {
            kind,
            field: field.into(),
            reason: reason.into(),
        }
    }

    fn stopped() -> Self {
        Self::new(
            ErrorKind::Unavailable,
            "service",
            "the control loop has stopped",
        )
    }
}

/// `PUT /api/reference`.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct ReferenceRequest {
    #[schema(value_type = crate::api::schema::ReferenceKind)]
    pub reference: ReferenceKind,
    /// Blend duration, s (default: the shortest that keeps (26), at least 1 s).
    pub transition_s: Option<f64>,
}

/// What a reference change did.
#[derive(Debug, Clone, PartialEq, Serialize, utoipa::ToSchema)]
pub struct ReferenceAnswer {
    #[schema(value_type = crate::api::schema::ReferenceKind)]
    pub reference: ReferenceKind,
    pub transition_s: f64,
    /// Law time the blend starts, s.
    pub start_law_s: f64,
}

/// `GET /api/reference`.
#[derive(Debug, Clone, PartialEq, Serialize, utoipa::ToSchema)]
pub struct ReferenceState {
    #[schema(value_type = crate::api::schema::ReferenceKind)]
    pub reference: ReferenceKind,
    pub v_d_mps: [f64; 3],
    pub transition: Option<Transition>,
    /// Largest `sup ‖v̇_d‖` a reference may have (condition (26) less the margins), m/s².
    pub limit_mps2: f64,
    /// Longest transition accepted (`service.max_transition_s`), s.
    pub max_transition_s: f64,
    pub kinds: Vec<String>,
}

/// `PUT /api/formation`: a preset, explicit offsets, new edges, or offsets and edges together.
#[derive(Debug, Clone, PartialEq, Default, Deserialize, Serialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct FormationRequest {
    pub preset: Option<Preset>,
    /// Neighbour spacing of a preset, m (default: the current smallest pair distance).
    pub spacing_m: Option<f64>,
    /// Offsets `δ_j` by vehicle name (every vehicle once), common NED, m.
    pub offsets_m: Option<BTreeMap<String, [f64; 3]>>,
    pub edges: Option<Vec<EdgeView>>,
    /// Blend duration, s; 0 = a step (only with no vehicle in the law, or `force`).
    pub transition_s: Option<f64>,
    #[serde(default)]
    pub force: bool,
}

impl FormationRequest {
    /// The request's shape checked against the vehicles `names` (pure): the change as the
    /// control thread applies it, and the preset still to be placed (with its spacing) once
    /// the current offsets are known.
    pub fn to_spec(
        &self,
        names: &[String],
    ) -> Result<(FormationChangeSpec, Option<(Preset, Option<f64>)>), ServiceError> {
        let bad = |field: &str, reason: String| {
            Err(ServiceError::new(ErrorKind::Unprocessable, field, reason))
        };
        if self.preset.is_some() && self.offsets_m.is_some() {
            return Err(ServiceError::new(
                ErrorKind::BadRequest,
                "preset",
                "give either a preset or offsets_m, not both",
            ));
        }
        if self.preset.is_none() && self.offsets_m.is_none() && self.edges.is_none() {
            return Err(ServiceError::new(
                ErrorKind::BadRequest,
                "formation",
                "nothing to change: give a preset, offsets_m or edges",
            ));
        }
        if self.spacing_m.is_some() && self.preset.is_none() {
            return Err(ServiceError::new(
                ErrorKind::BadRequest,
                "spacing_m",
                "spacing_m applies to a preset only",
            ));
        }
        if let Some(s) = self.spacing_m {
            if !(s.is_finite() && s > 0.0 && s <= crate::law::graph::MAX_OFFSET_M) {
                return bad(
                    "spacing_m",
                    format!("must be a finite number in (0, 10000], got {s}"),
                );
            }
        }
        let mut spec = FormationChangeSpec {
            offsets_m: None,
            edges: self.edges.clone(),
            transition_s: self.transition_s,
            force: self.force,
            assignment: None,
        };
        if let Some(map) = &self.offsets_m {
            let mut out = vec![None; names.len()];
            for (name, d) in map {
                let Some(j) = names.iter().position(|n| n == name) else {
                    return bad(
                        &format!("offsets_m.{name}"),
                        format!("unknown vehicle '{name}'; known: {}", names.join(", ")),
                    );
                };
                if !d.iter().all(|x| x.is_finite()) {
                    return bad(
                        &format!("offsets_m.{name}"),
                        "offsets must be finite".into(),
                    );
                }
                out[j] = Some(V3::from(*d));
            }
            if let Some(j) = out.iter().position(Option::is_none) {
                return bad(
                    "offsets_m",
                    format!("every vehicle needs an offset; '{}' has none", names[j]),
                );
            }
            spec.offsets_m = Some(out.into_iter().map(|d| d.unwrap_or_default()).collect());
        }
        Ok((spec, self.preset.map(|p| (p, self.spacing_m))))
    }
}

/// What a formation change did.
#[derive(Debug, Clone, PartialEq, Serialize, utoipa::ToSchema)]
pub struct FormationAnswer {
    pub offsets_m: BTreeMap<String, [f64; 3]>,
    /// The slot of a preset each vehicle was given.
    pub assignment: Option<BTreeMap<String, usize>>,
    pub transition_s: f64,
    pub min_transition_s: f64,
    /// Smallest distance between two vehicles' planned offsets over the blend, m.
    pub min_pair_distance_m: Option<f64>,
    pub closest_pair: Option<[String; 2]>,
    pub edges: Vec<EdgeView>,
    /// The offsets asked for are those held: nothing starts.
    pub unchanged: bool,
    /// Law time the transition starts (a tick or two after the request was checked), s.
    pub start_law_s: f64,
}

/// `POST /api/transition/cancel`: stop a formation or reference transition under way.
#[derive(Debug, Clone, PartialEq, Default, Deserialize, Serialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct CancelRequest {
    /// `formation`, `reference` or `all` (default: whatever is in a transition).
    pub what: Option<String>,
    /// `hold` (default): come to rest where the transition is; `revert`: go back to what was
    /// held before it. Either by the shortest blend that keeps (26), at least 1 s.
    #[schema(value_type = Option<String>)]
    pub mode: Option<crate::law::reference::CancelMode>,
}

/// What a cancel did.
#[derive(Debug, Clone, PartialEq, Serialize, utoipa::ToSchema)]
pub struct CancelAnswer {
    /// The formation's cancel: the offsets it comes to and over how long.
    pub formation: Option<FormationAnswer>,
    /// The reference's cancel.
    pub reference: Option<ReferenceAnswer>,
}

/// `GET /api/formation`.
#[derive(Debug, Clone, PartialEq, Serialize, utoipa::ToSchema)]
pub struct FormationState {
    /// The offsets held, or blended to.
    pub offsets_m: BTreeMap<String, [f64; 3]>,
    /// `δ_j(t)` now.
    pub current_offsets_m: BTreeMap<String, [f64; 3]>,
    pub edges: Vec<EdgeView>,
    pub transition: Option<Transition>,
    pub min_separation_m: f64,
    /// Longest transition accepted (`service.max_transition_s`), s.
    pub max_transition_s: f64,
    pub presets: Vec<Preset>,
}

/// `PUT /api/gains`: any subset of the gains.
#[derive(Debug, Clone, Copy, PartialEq, Default, Deserialize, Serialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct GainsPatch {
    pub lambda: Option<f64>,
    pub l_p: Option<f64>,
    pub l_v: Option<f64>,
    pub k_d: Option<f64>,
    pub k_beta: Option<f64>,
    pub k_q: Option<f64>,
    pub k_omega: Option<f64>,
    pub k_theta1: Option<f64>,
    pub k_theta2: Option<f64>,
    pub g_mps2: Option<f64>,
}

impl GainsPatch {
    pub fn apply(&self, g: &Gains) -> Gains {
        Gains {
            lambda: self.lambda.unwrap_or(g.lambda),
            l_p: self.l_p.unwrap_or(g.l_p),
            l_v: self.l_v.unwrap_or(g.l_v),
            k_d: self.k_d.unwrap_or(g.k_d),
            k_beta: self.k_beta.unwrap_or(g.k_beta),
            k_q: self.k_q.unwrap_or(g.k_q),
            k_omega: self.k_omega.unwrap_or(g.k_omega),
            k_theta1: self.k_theta1.unwrap_or(g.k_theta1),
            k_theta2: self.k_theta2.unwrap_or(g.k_theta2),
            g_mps2: self.g_mps2.unwrap_or(g.g_mps2),
        }
    }
}

/// `GET /api/gains`.
#[derive(Debug, Clone, PartialEq, Serialize, utoipa::ToSchema)]
pub struct GainsState {
    #[schema(value_type = crate::api::schema::Gains)]
    pub gains: Gains,
    #[schema(value_type = crate::api::schema::GainReport)]
    pub report: GainReport,
}

/// What one vehicle can be asked to do.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum VehicleAction {
    Hold,
    Resume,
    Land,
    /// Leave `idle` and fly (`service.autostart = false`).
    Start,
}

impl std::str::FromStr for VehicleAction {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "hold" => Ok(Self::Hold),
            "resume" => Ok(Self::Resume),
            "land" => Ok(Self::Land),
            "start" => Ok(Self::Start),
            other => Err(format!(
                "unknown action '{other}': expected hold, resume, land or start"
            )),
        }
    }
}

/// One command the vehicle answered.
#[derive(Debug, Clone, PartialEq, Serialize, utoipa::ToSchema)]
pub struct CommandResult {
    pub command: String,
    /// The MAV_RESULT, or why there is none (timeout, no peer).
    pub result: String,
}

/// How a vehicle command ended.
#[derive(Debug, Clone, PartialEq, Serialize, utoipa::ToSchema)]
pub struct CommandOutcome {
    pub vehicle: String,
    pub action: VehicleAction,
    pub ok: bool,
    pub phase: Phase,
    pub results: Vec<CommandResult>,
    pub reason: Option<String>,
}

/// How a fleet command ended, vehicle by vehicle.
#[derive(Debug, Clone, PartialEq, Serialize, utoipa::ToSchema)]
pub struct FleetOutcome {
    pub action: VehicleAction,
    pub vehicles: Vec<CommandOutcome>,
}

/// `GET /api/health`.
#[derive(Debug, Clone, PartialEq, Serialize, utoipa::ToSchema)]
pub struct Health {
    pub status: String,
    /// Mutating requests and the WebSocket need `Authorization: Bearer`.
    pub auth_required: bool,
    pub version: String,
    pub uptime_s: f64,
    pub vehicles: usize,
    pub flying: usize,
    pub t_law_s: Option<f64>,
    /// `live` (a flight), `station` (a decentralised fleet's station: the agents fly it) or
    /// `replay` (`gcs replay`: nothing can be changed).
    pub mode: String,
    /// The recording's directory in a replay.
    pub replay_of: Option<String>,
}

/// A formation change as the control task applies it: offsets in vehicle order.
#[derive(Debug, Clone, PartialEq)]
pub struct FormationChangeSpec {
    pub offsets_m: Option<Vec<V3>>,
    pub edges: Option<Vec<EdgeView>>,
    pub transition_s: Option<f64>,
    pub force: bool,
    pub assignment: Option<Vec<usize>>,
}

pub(crate) type Reply<T> = oneshot::Sender<Result<T, ServiceError>>;
/// The answer to a vehicle command, once the vehicle acknowledged what it asked.
pub(crate) type Pending = oneshot::Receiver<CommandOutcome>;

/// Requests to the control task.
#[derive(Debug)]
pub(crate) enum Request {
    GetFormation {
        reply: oneshot::Sender<FormationState>,
    },
    GetReference {
        reply: oneshot::Sender<ReferenceState>,
    },
    GetGains {
        reply: oneshot::Sender<GainsState>,
    },
    Vehicle {
        vehicle: usize,
        action: VehicleAction,
        reply: Reply<Pending>,
    },
    Fleet {
        action: VehicleAction,
        reply: oneshot::Sender<Vec<(usize, Result<Pending, ServiceError>)>>,
    },
    /// A task serving this vehicle ended (its receive loop or heartbeat).
    TaskFailed {
        vehicle: usize,
    },
    /// The plan and the tuning as they are, for a check off the control thread.
    View {
        reply: oneshot::Sender<super::checks::PlanView>,
    },
    CommitFormation {
        planned: super::checks::PlannedFormation,
        reply: oneshot::Sender<Commit<FormationAnswer>>,
    },
    CommitReference {
        planned: crate::plan::ReferenceChange,
        reply: oneshot::Sender<Commit<ReferenceAnswer>>,
    },
    CommitGains {
        planned: super::checks::PlannedGains,
        reply: oneshot::Sender<Commit<GainsState>>,
    },
    CommitCancel {
        planned: super::checks::PlannedCancel,
        reply: oneshot::Sender<Commit<CancelAnswer>>,
    },
}

/// How a commit of a checked change ended.
#[derive(Debug)]
pub(crate) enum Commit<T> {
    Done(T),
    Refused(ServiceError),
    /// The plan or the tuning changed while the check ran: check again.
    Replan,
}

/// How many times a request is checked again when the plan keeps changing under it.
const REPLANS: u32 = 4;

/// What the handle knows without asking the control task.
#[derive(Debug)]
pub struct ServiceInfo {
    pub names: Vec<String>,
    pub rate_hz: f64,
    pub ws_rate_hz: f64,
    /// Longest a vehicle command may take before it is reported as unanswered.
    pub command_wait: Duration,
    /// Set by the API when it serves with a token.
    pub auth_required: std::sync::atomic::AtomicBool,
    /// `gcs replay`: the recording served instead of a flight.
    pub replay: Option<Arc<crate::replay::Replay>>,
    /// `gcs run` as the station of a decentralised fleet (docs/design.md §19).
    pub station: bool,
}

/// The handle.
#[derive(Clone)]
pub struct ServiceHandle {
    pub(crate) requests: mpsc::Sender<Request>,
    pub(crate) snapshot: watch::Receiver<Arc<Snapshot>>,
    pub(crate) events: Arc<Events>,
    pub(crate) history: Arc<History>,
    pub(crate) cancel: CancellationToken,
    pub(crate) info: Arc<ServiceInfo>,
}

impl ServiceHandle {
    pub fn info(&self) -> &ServiceInfo {
        &self.info
    }

    /// Index of the vehicle called `name`.
    pub fn vehicle_index(&self, name: &str) -> Result<usize, ServiceError> {
        self.info
            .names
            .iter()
            .position(|n| n == name)
            .ok_or_else(|| {
                ServiceError::new(
                    ErrorKind::NotFound,
                    "vehicle",
                    format!(
                        "unknown vehicle '{name}'; known: {}",
                        self.info.names.join(", ")
                    ),
                )
            })
    }

    /// The latest snapshot.
    pub fn snapshot(&self) -> Arc<Snapshot> {
        self.snapshot.borrow().clone()
    }

    pub fn subscribe_snapshots(&self) -> watch::Receiver<Arc<Snapshot>> {
        self.snapshot.clone()
    }

    pub fn subscribe_events(&self) -> broadcast::Receiver<Event> {
        self.events.subscribe()
    }

    pub fn events_since(&self, since: u64, limit: usize) -> Vec<Event> {
        self.events.since(since, limit)
    }

    pub fn events(&self) -> &Events {
        &self.events
    }

    /// The snapshot series sampled since `since_s` (everything kept with `None`), for
    /// `GET /api/history`.
    pub fn history(&self, since_s: Option<f64>) -> HistoryPage {
        self.history.page(since_s)
    }

    /// The history itself: its capacity and bounds.
    pub fn history_store(&self) -> &History {
        &self.history
    }

    /// The replay served, in `gcs replay`.
    pub fn replay(&self) -> Option<&Arc<crate::replay::Replay>> {
        self.info.replay.as_ref()
    }

    /// Refuses any change in a replay: there is no flight to change (docs/api.md §11).
    pub fn refuse_in_replay(&self) -> Result<(), ServiceError> {
        match &self.info.replay {
            Some(r) => Err(r.refusal()),
            None => Ok(()),
        }
    }

    /// `GET /api/replay`.
    pub fn replay_state(&self) -> Result<crate::replay::ReplayState, ServiceError> {
        Ok(self.replay_or_live()?.state())
    }

    /// `PUT /api/replay`: moves the playback cursor, the one thing a replay changes.
    pub fn set_replay(
        &self,
        patch: &crate::replay::player::ReplayPatch,
    ) -> Result<crate::replay::ReplayState, ServiceError> {
        self.replay_or_live()?.set(patch)
    }

    fn replay_or_live(&self) -> Result<&Arc<crate::replay::Replay>, ServiceError> {
        self.info.replay.as_ref().ok_or_else(|| {
            ServiceError::new(
                ErrorKind::NotFound,
                "replay",
                "this service flies live: there is no replay to control (see `gcs replay`)",
            )
        })
    }

    /// Asks every task to stop (the CLI then lands or exits).
    pub fn shutdown(&self) {
        self.cancel.cancel();
    }

    pub fn is_shut_down(&self) -> bool {
        self.cancel.is_cancelled()
    }

    pub async fn shut_down(&self) {
        self.cancel.cancelled().await
    }

    async fn ask<T>(
        &self,
        make: impl FnOnce(oneshot::Sender<T>) -> Request,
    ) -> Result<T, ServiceError> {
        let (tx, rx) = oneshot::channel();
        self.requests
            .send(make(tx))
            .await
            .map_err(|_| ServiceError::stopped())?;
        rx.await.map_err(|_| ServiceError::stopped())
    }

    /// Checks a change off the control thread on a view of the plan, then commits it at a
    /// tick boundary; checked again (a little later in law time) when the plan changed meanwhile.
    async fn plan_and_commit<P: Send + 'static, T>(
        &self,
        check: impl Fn(&super::checks::PlanView, f64) -> Result<P, ServiceError>
            + Send
            + Sync
            + Clone
            + 'static,
        commit: impl Fn(P, oneshot::Sender<Commit<T>>) -> Request,
    ) -> Result<T, ServiceError> {
        let period_s = 1.0 / self.info.rate_hz;
        for attempt in 0..REPLANS {
            let view = self.ask(|reply| Request::View { reply }).await?;
            // Law time moves on while the check runs: start the change a few ticks ahead (at
            // once before the formation engages, when law time stands still).
            let lead_s = if view.engaged {
                2.0 * period_s * f64::from(1u32 << attempt)
            } else {
                0.0
            };
            let t_start_s = view.t_law_s + lead_s;
            let check = check.clone();
            let planned = tokio::task::spawn_blocking(move || check(&view, t_start_s))
                .await
                .map_err(|e| {
                    ServiceError::new(ErrorKind::Unavailable, "service", e.to_string())
                })??;
            match self.ask(|reply| commit(planned, reply)).await? {
                Commit::Done(t) => return Ok(t),
                Commit::Refused(e) => return Err(e),
                Commit::Replan => continue,
            }
        }
        Err(ServiceError::new(
            ErrorKind::Conflict,
            "plan",
            format!("the plan changed {REPLANS} times while this request was checked; try again"),
        ))
    }

    pub async fn set_reference(
        &self,
        req: ReferenceRequest,
    ) -> Result<ReferenceAnswer, ServiceError> {
        self.refuse_in_replay()?;
        self.plan_and_commit(
            move |view, t| super::checks::plan_reference(view, &req, t),
            |planned, reply| Request::CommitReference { planned, reply },
        )
        .await
    }

    /// Cancels a transition under way (`POST /api/transition/cancel`).
    pub async fn cancel_transition(
        &self,
        req: CancelRequest,
    ) -> Result<CancelAnswer, ServiceError> {
        self.refuse_in_replay()?;
        self.plan_and_commit(
            move |view, t| super::checks::plan_cancel(view, &req, t),
            |planned, reply| Request::CommitCancel { planned, reply },
        )
        .await
    }

    pub async fn reference(&self) -> Result<ReferenceState, ServiceError> {
        if let Some(r) = &self.info.replay {
            return Ok(r.reference(&self.snapshot()));
        }
        self.ask(|reply| Request::GetReference { reply }).await
    }

    pub async fn formation(&self) -> Result<FormationState, ServiceError> {
        if let Some(r) = &self.info.replay {
            return Ok(r.formation(&self.snapshot()));
        }
        self.ask(|reply| Request::GetFormation { reply }).await
    }

    pub async fn gains(&self) -> Result<GainsState, ServiceError> {
        if let Some(r) = &self.info.replay {
            return r.gains();
        }
        self.ask(|reply| Request::GetGains { reply }).await
    }

    pub async fn set_gains(&self, patch: GainsPatch) -> Result<GainsState, ServiceError> {
        self.refuse_in_replay()?;
        self.plan_and_commit(
            move |view, _| super::checks::plan_gains(view, &patch),
            |planned, reply| Request::CommitGains { planned, reply },
        )
        .await
    }

    /// Changes the formation: a preset is generated for the current vehicles and assigned by
    /// least squared displacement, then checked like explicit offsets; all of it off the control
    /// thread (the assignment is O(n³)).
    pub async fn set_formation(
        &self,
        req: FormationRequest,
    ) -> Result<FormationAnswer, ServiceError> {
        self.refuse_in_replay()?;
        let (spec, preset) = req.to_spec(&self.info.names)?;
        self.plan_and_commit(
            move |view, t| {
                let mut spec = spec.clone();
                if let Some((preset, spacing)) = preset {
                    let now = view.plan.offsets.current(view.t_law_s);
                    let (offsets, assignment) = crate::plan::preset_offsets(preset, &now, spacing);
                    spec.offsets_m = Some(offsets);
                    spec.assignment = Some(assignment);
                }
                super::checks::plan_formation(view, &spec, t)
            },
            |planned, reply| Request::CommitFormation { planned, reply },
        )
        .await
    }

    /// Holds, resumes, lands or starts one vehicle; answers once its commands were acknowledged.
    pub async fn vehicle_command(
        &self,
        name: &str,
        action: VehicleAction,
    ) -> Result<CommandOutcome, ServiceError> {
        self.refuse_in_replay()?;
        let vehicle = self.vehicle_index(name)?;
        let pending = self
            .ask(|reply| Request::Vehicle {
                vehicle,
                action,
                reply,
            })
            .await??;
        let outcome = self.wait_outcome(vehicle, action, pending).await;
        if outcome.ok {
            Ok(outcome)
        } else {
            Err(ServiceError::new(
                ErrorKind::Vehicle,
                "vehicle",
                format!(
                    "{} {:?}: {}{}",
                    outcome.vehicle,
                    action,
                    outcome.reason.clone().unwrap_or_default(),
                    if outcome.results.is_empty() {
                        String::new()
                    } else {
                        format!(
                            " ({})",
                            outcome
                                .results
                                .iter()
                                .map(|r| format!("{} {}", r.command, r.result))
                                .collect::<Vec<_>>()
                                .join(", ")
                        )
                    }
                ),
            ))
        }
    }

    /// The same for every vehicle the action applies to; the others are listed with the reason.
    pub async fn fleet_command(&self, action: VehicleAction) -> Result<FleetOutcome, ServiceError> {
        self.refuse_in_replay()?;
        let per = self.ask(|reply| Request::Fleet { action, reply }).await?;
        let snap = self.snapshot();
        let waits = per.into_iter().map(|(j, r)| {
            let snap = snap.clone();
            async move {
                match r {
                    Ok(pending) => self.wait_outcome(j, action, pending).await,
                    Err(e) => CommandOutcome {
                        vehicle: self.info.names[j].clone(),
                        action,
                        ok: false,
                        phase: snap.vehicles[j].phase,
                        results: Vec::new(),
                        reason: Some(e.reason),
                    },
                }
            }
        });
        let vehicles = futures::future::join_all(waits).await;
        Ok(FleetOutcome { action, vehicles })
    }

    async fn wait_outcome(
        &self,
        j: usize,
        action: VehicleAction,
        pending: Pending,
    ) -> CommandOutcome {
        match tokio::time::timeout(self.info.command_wait, pending).await {
            Ok(Ok(o)) => o,
            Ok(Err(_)) | Err(_) => CommandOutcome {
                vehicle: self.info.names[j].clone(),
                action,
                ok: false,
                phase: self.snapshot().vehicles[j].phase,
                results: Vec::new(),
                reason: Some(format!(
                    "no answer from the vehicle within {:.0} s",
                    self.info.command_wait.as_secs_f64()
                )),
            },
        }
    }

    /// `GET /api/health`.
    pub fn health(&self) -> Health {
        let s = self.snapshot();
        Health {
            status: if self.is_shut_down() {
                "stopping"
            } else {
                "ok"
            }
            .into(),
            auth_required: self
                .info
                .auth_required
                .load(std::sync::atomic::Ordering::Relaxed),
            version: env!("CARGO_PKG_VERSION").into(),
            uptime_s: self.events.elapsed_s(),
            vehicles: s.vehicles.len(),
            flying: s
                .vehicles
                .iter()
                .filter(|v| v.phase == Phase::Flying)
                .count(),
            t_law_s: s.t_law_s,
            mode: if self.info.replay.is_some() {
                "replay"
            } else if self.info.station {
                "station"
            } else {
                "live"
            }
            .into(),
            replay_of: self.info.replay.as_ref().map(|r| r.dir().to_string()),
        }
    }
}
