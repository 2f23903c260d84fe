//! The control tick: at the configured rate, one consistent snapshot of every vehicle's
//! telemetry, the policy's decisions on who is in the law ([`super::policy`]), the rate-mode law
//! over the measured interval with the plan's reference and offsets, and a setpoint (body rates
//! + normalised thrust) per vehicle.
//!
//! Two parts: [`Controller`] does all of it without sockets or a clock (the caller passes `now`
//! and the telemetry snapshot and takes the setpoints from [`Controller::outbox`]), so that a
//! test can drive it in lockstep with a simulator; [`ControlTask`] wraps it with the interval
//! timer, the links, the statistics and the snapshot channel, and applies requests from the
//! [`super::handle::ServiceHandle`] between ticks, where they take effect atomically.

use std::collections::BTreeMap;
use std::sync::Arc;
use std::time::{Duration, Instant};

use mavlink::dialects::common::{AttitudeTargetTypemask, MavMessage, SET_ATTITUDE_TARGET_DATA};
use nalgebra::Vector3;
use tokio::sync::{mpsc, oneshot};
use tokio_util::sync::CancellationToken;

use super::config::{accel_limit, Config, VehicleConfig};
use super::events::{EventKind, Events};
use super::fleet::{Fleet, Phase};
use super::flight::Order;
use super::handle::{
    ErrorKind, FormationAnswer, FormationChangeSpec, FormationState, GainsPatch, GainsState,
    Pending, ReferenceAnswer, ReferenceRequest, ReferenceState, Request, ServiceError,
    VehicleAction,
};
use super::link::Link;
use super::policy::{Decision, Policy, VehicleStatus};
use super::record::Recorder;
use super::snapshot::{
    EdgeView, LinkState, Publisher, Snapshot, StatsView, Transition, LINK_LOST_S,
};
use super::stats::SharedStats;
use super::telemetry::{Store, VehicleSnapshot};
use crate::law::{
    CtrlState, FormationGraph, FormationLaw, GainReport, LawError, Measurement, OutputMode, Quat,
};
use crate::plan::{FlightPlan, PlanError};

type V3 = Vector3<f64>;

/// What the tick sends one vehicle.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Setpoint {
    /// `T / T_max`, clamped to [0, 1].
    pub thrust_norm: f64,
    /// Body FRD rates, limited to `service.max_rate_radps`, rad/s.
    pub rates_radps: V3,
    /// The thrust had to be clamped.
    pub clamped: bool,
    /// From the law (otherwise a hover setpoint before engagement).
    pub from_law: bool,
}

/// SET_ATTITUDE_TARGET with body rates and thrust, attitude ignored (type_mask 128 exactly).
pub fn setpoint_message(v: &VehicleConfig, sp: &Setpoint, boot_ms: u32) -> MavMessage {
    MavMessage::SET_ATTITUDE_TARGET(SET_ATTITUDE_TARGET_DATA {
        time_boot_ms: boot_ms,
        q: [1.0, 0.0, 0.0, 0.0],
        body_roll_rate: sp.rates_radps.x as f32,
        body_pitch_rate: sp.rates_radps.y as f32,
        body_yaw_rate: sp.rates_radps.z as f32,
        thrust: sp.thrust_norm as f32,
        target_system: v.system_id,
        target_component: v.component_id,
        type_mask: AttitudeTargetTypemask::ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE,
    })
}

/// The law, the plan and the policy, driven one tick at a time.
pub struct Controller {
    cfg: Config,
    fleet: Arc<Fleet>,
    events: Arc<Events>,
    orders: Vec<mpsc::Sender<Order>>,
    law: FormationLaw,
    plan: FlightPlan,
    policy: Policy,
    states: Vec<CtrlState>,
    meas: Vec<Measurement>,
    has_meas: Vec<bool>,
    fleet_status: Vec<(Phase, bool)>,
    status: Vec<VehicleStatus>,
    decisions: Vec<Decision>,
    outbox: Vec<Option<Setpoint>>,
    clamp_count: Vec<u64>,
    t_law_s: f64,
    engaged: bool,
    was_blending: (bool, bool),
    graph_version: u64,
    /// Ever reached Flying, per vehicle (for the benchmarks' self-check).
    flew: Vec<bool>,
    /// Ticks run so far (the snapshot's `seq`).
    ticks: u64,
    /// When the last stall of the service was seen.
    stalled_at: Option<Instant>,
    /// The law's velocity estimate per vehicle (see [`Self::estimate_velocities`]).
    v_est: Vec<Option<V3>>,
    xi_hat_before: Vec<V3>,
}

/// How long after a stall a vehicle found out of OFFBOARD is taken to have lost it because of
/// the stall (its heartbeat shows a mode change up to a second late).
const STALL_RECOVERY: Duration = Duration::from_secs(3);

impl Controller {
    /// `orders[j]` reaches vehicle `j`'s flight task (an empty vector: no flight tasks, as in a
    /// lockstep test; vehicle commands are then refused).
    pub fn new(
        cfg: Config,
        fleet: Arc<Fleet>,
        events: Arc<Events>,
        orders: Vec<mpsc::Sender<Order>>,
    ) -> anyhow::Result<Self> {
        let n = cfg.vehicles.len();
        let mut law = FormationLaw::new(cfg.graph.clone(), cfg.gains, cfg.models())?;
        law.set_observer(cfg.observer)?;
        for j in 0..n {
            law.set_active(j, false);
        }
        let plan = FlightPlan::new(
            cfg.reference.clone(),
            cfg.accel_limit_mps2(),
            cfg.graph.names().to_vec(),
            cfg.graph.offsets().to_vec(),
        )?;
        Ok(Self {
            fleet,
            events,
            orders,
            law,
            plan,
            policy: Policy::new(n, cfg.stale_after_s),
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
            fleet_status: Vec::with_capacity(n),
            status: Vec::with_capacity(n),
            decisions: Vec::with_capacity(4 * n),
            outbox: vec![None; n],
            clamp_count: vec![0; n],
            t_law_s: 0.0,
            engaged: false,
            was_blending: (false, false),
            graph_version: 0,
            flew: vec![false; n],
            ticks: 0,
            stalled_at: None,
            v_est: vec![None; n],
            xi_hat_before: vec![V3::zeros(); n],
            cfg,
        })
    }

    pub fn config(&self) -> &Config {
        &self.cfg
    }

    /// The setpoints of the last tick (`None`: send nothing to that vehicle).
    pub fn outbox(&self) -> &[Option<Setpoint>] {
        &self.outbox
    }

    pub fn in_law(&self) -> &[bool] {
        self.policy.in_law()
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

    /// Law time since the formation engaged (`None` before).
    pub fn t_law_s(&self) -> Option<f64> {
        self.engaged.then_some(self.t_law_s)
    }

    /// Vehicles that ever flew in the law.
    pub fn flew(&self) -> &[bool] {
        &self.flew
    }

    fn name(&self, j: usize) -> &str {
        &self.cfg.vehicles[j].name
    }

    fn emit(&self, j: Option<usize>, kind: EventKind) {
        self.events.emit(j.map(|j| self.name(j)), kind);
    }

    /// One control tick at `now`, `dt_s` after the previous one, on telemetry `snap`.
    pub fn tick(&mut self, now: Instant, dt_s: f64, snap: &[VehicleSnapshot]) {
        self.ticks += 1;
        if dt_s > self.cfg.stale_after_s {
            // Whoever is still in the law re-engages in step_law; the vehicles' own failsafe
            // may have taken them out of OFFBOARD meanwhile (below).
            self.emit(None, EventKind::Stall { interval_s: dt_s });
            self.stalled_at = Some(now);
        }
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
        self.fleet.statuses_into(&mut self.fleet_status);
        self.status.clear();
        for j in 0..n {
            let (phase, land_requested) = self.fleet_status[j];
            self.status.push(VehicleStatus {
                phase,
                age_s: snap[j].age_s,
                land_requested,
            });
        }
        self.leave_if_out_of_offboard(now, snap);
        let mut decisions = std::mem::take(&mut self.decisions);
        self.policy
            .decide(now, &self.status, self.law.graph(), &mut decisions);
        let mut started_now = false;
        for d in &decisions {
            started_now |= self.apply(d);
        }
        self.decisions = decisions;

        if self.policy.in_law().iter().any(|&x| x) {
            let t0 = self.t_law_s;
            // The first tick of the formation only evaluates: its state is the engagement state.
            let h = if started_now { 0.0 } else { dt_s };
            for (prev, s) in self.xi_hat_before.iter_mut().zip(&self.states) {
                *prev = s.xi_hat;
            }
            let re_engaged = self.step_law(t0, h);
            // A re-engagement resets ξ̂: its increment over this tick is not a velocity.
            self.estimate_velocities(if re_engaged { 0.0 } else { h });
            self.t_law_s = t0 + h;
            self.note_transitions_done();
            self.plan.prune(self.t_law_s);
        }
        self.fill_outbox();
    }

    /// The law's own velocity estimate, from its states only (never a velocity field): the
    /// step's increment of `ξ̂` (which follows `ξ = p − θ`) plus `θ̇`. The increment averages
    /// `ξ̂̇` over the step; `ẑ = ξ̂̇` read at the step's end is biased by `L_p` times the
    /// measurement's age times the speed (7 % at 0.5 m/s, measured), and `u` by `L_p d/L_v²`
    /// under an unmodelled acceleration `d`.
    fn estimate_velocities(&mut self, h: f64) {
        for j in 0..self.states.len() {
            if !self.policy.in_law()[j] {
                self.v_est[j] = None;
            } else if h > 0.0 {
                let s = &self.states[j];
                self.v_est[j] = Some((s.xi_hat - self.xi_hat_before[j]) / h + s.theta_dot);
            }
        }
    }

    /// A flying vehicle whose heartbeat shows it left OFFBOARD is taken out of the law. After a
    /// stall of the service its offboard-loss failsafe was the service's own doing: it is
    /// treated as lost and comes back by itself. Otherwise (an RC takeover, a failsafe of its
    /// own) it is held: the service does not fight the vehicle for control.
    fn leave_if_out_of_offboard(&mut self, now: Instant, snap: &[VehicleSnapshot]) {
        let after_stall = self
            .stalled_at
            .is_some_and(|t| now.duration_since(t) < STALL_RECOVERY);
        for j in 0..self.status.len() {
            if self.status[j].phase != Phase::Flying || !self.policy.in_law()[j] {
                continue;
            }
            let Some(hb) = snap[j].heartbeat else {
                continue;
            };
            if hb.px4_main_mode() == 6 || snap[j].heartbeat_age_s >= LINK_LOST_S {
                continue;
            }
            self.policy.take_out(j);
            self.law.set_active(j, false);
            let (to, reason) = if after_stall {
                (
                    Phase::Lost,
                    "left OFFBOARD during a stall of the service: rejoining",
                )
            } else {
                (Phase::Holding, "left OFFBOARD")
            };
            if self.fleet.transition(j, Phase::Flying, to) {
                self.status[j].phase = to;
                let text = format!("{reason}: the vehicle is in {}", hb.mode_name());
                let kind = if to == Phase::Holding {
                    EventKind::Holding { reason: text }
                } else {
                    EventKind::Info { text }
                };
                self.emit(Some(j), kind);
            }
        }
    }

    /// Carries out one decision; true when the formation starts now.
    fn apply(&mut self, d: &Decision) -> bool {
        match *d {
            Decision::Stale { vehicle: j, age_s } => {
                self.emit(Some(j), EventKind::Stale { age_s });
                self.fleet.transition(j, Phase::Flying, Phase::Lost);
                self.law.set_active(j, false);
            }
            Decision::Leave { vehicle: j } => self.law.set_active(j, false),
            Decision::FormationStart => {
                self.engaged = true;
                self.t_law_s = 0.0;
                return true;
            }
            Decision::Engage { vehicle: j } => {
                let p = self.meas[j].p_m;
                let mut s = CtrlState::engage(&p);
                s.obs.v_hat = self.plan.vehicle_reference(j, self.t_law_s).v;
                self.states[j] = s;
                self.law.set_active(j, true);
                self.flew[j] = true;
                self.fleet.transition(j, Phase::Ready, Phase::Flying);
                self.emit(Some(j), EventKind::Engaged);
            }
            Decision::Split { ref components } => {
                let text = self.law.graph().describe_components(components);
                self.emit(None, EventKind::GraphSplit { components: text });
            }
            Decision::Joined => self.emit(None, EventKind::GraphJoined),
            Decision::LoneHold { vehicle: j } => {
                self.law.set_active(j, false);
                self.fleet.transition(j, Phase::Flying, Phase::Holding);
                self.emit(
                    Some(j),
                    EventKind::Holding {
                        reason: "no neighbour left in the formation".into(),
                    },
                );
            }
            Decision::Rejoin { vehicle: j } => {
                self.fleet.transition(j, Phase::Holding, Phase::Warmup);
                self.emit(
                    Some(j),
                    EventKind::Info {
                        text: "rejoining the formation".into(),
                    },
                );
            }
        }
        false
    }

    /// Integrates the law over `h`: in sub-steps of at most one period, since a late tick
    /// must not become one long RK4 step; after a stall longer than `stale_after_s` the held
    /// measurements say nothing about the interval, so the vehicles re-engage from where they
    /// are instead.
    /// Returns whether the vehicles were re-engaged.
    fn step_law(&mut self, t0: f64, h: f64) -> bool {
        let period = 1.0 / self.cfg.rate_hz;
        if h > self.cfg.stale_after_s {
            for j in 0..self.states.len() {
                if self.policy.in_law()[j] {
                    let mut s = CtrlState::engage(&self.meas[j].p_m);
                    s.obs.v_hat = self.plan.vehicle_reference(j, t0 + h).v;
                    self.states[j] = s;
                }
            }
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
                    self.emit(
                        Some(vehicle),
                        EventKind::LawError {
                            reason: e.to_string(),
                        },
                    );
                    self.policy.take_out_and_hold(vehicle);
                    self.law.set_active(vehicle, false);
                    self.fleet
                        .transition(vehicle, Phase::Flying, Phase::Holding);
                    if !self.policy.in_law().iter().any(|&x| x) {
                        return false;
                    }
                }
                Err(e) => {
                    // Not a vehicle's fault (lengths, gains): nothing flies on a broken law.
                    self.emit(
                        None,
                        EventKind::LawError {
                            reason: e.to_string(),
                        },
                    );
                    for j in 0..self.states.len() {
                        if self.policy.in_law()[j] {
                            self.policy.take_out_and_hold(j);
                            self.law.set_active(j, false);
                            self.fleet.transition(j, Phase::Flying, Phase::Holding);
                        }
                    }
                    return false;
                }
            }
        }
        false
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
        for j in 0..n {
            let v = &self.cfg.vehicles[j];
            let in_law = self.policy.in_law()[j];
            let (thrust_n, rates) = if in_law {
                let e = &self.law.evals()[j];
                (e.thrust_n, e.rate_sp)
            } else if self.status[j].phase.streams_hover() {
                (v.mass_kg * self.cfg.gains.g_mps2, V3::zeros())
            } else {
                self.outbox[j] = None;
                continue;
            };
            let norm = thrust_n / v.thrust_max_n;
            let clamped = !(0.0..=1.0).contains(&norm);
            let was_clamped = self.outbox[j].is_some_and(|s| s.clamped);
            if clamped {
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
            let rate_norm = rates.norm();
            let rates = if rate_norm > self.cfg.max_rate_radps {
                rates * (self.cfg.max_rate_radps / rate_norm)
            } else {
                rates
            };
            self.outbox[j] = Some(Setpoint {
                thrust_norm: norm.clamp(0.0, 1.0),
                rates_radps: rates,
                clamped,
                from_law: in_law,
            });
        }
    }

    /// A `law.csv` row for vehicle `j` after this tick.
    pub fn csv_row(&self, j: usize) -> Option<String> {
        use std::fmt::Write as _;
        let sp = self.outbox[j].filter(|s| s.from_law)?;
        let e = &self.law.evals()[j];
        let m = &self.meas[j];
        let s = &self.states[j];
        let r = &self.law.references()[j];
        let mut row = format!("{},{},1", self.t_law_s, self.cfg.vehicles[j].name);
        let mut put = |xs: &[f64]| {
            for x in xs {
                let _ = write!(row, ",{x}");
            }
        };
        put(m.p_m.as_slice());
        put(&m.q.to_wxyz());
        put(m.omega_radps.as_slice());
        put(e.f.as_slice());
        put(&[e.thrust_n, sp.thrust_norm, sp.clamped as u8 as f64]);
        for v in [
            &e.rate_sp,
            &e.omega_d,
            &e.beta,
            &e.omega_err,
            &s.theta,
            &s.theta_dot,
            &s.psi,
            &s.xi_hat,
            &s.u,
            // v_dj = v_d + δ̇_j, δ_j(t) and the disturbance compensation sat(d̂_j).
            &r.v,
            &self.law.offsets()[j],
            &e.d_comp,
        ] {
            put(v.as_slice());
        }
        put(&[self.status[j].age_s, 1.0 / self.cfg.rate_hz]);
        Some(row)
    }

    /// Fills the published snapshot in place (no allocation once its buffers are sized).
    pub fn fill_snapshot(
        &self,
        out: &mut Snapshot,
        snap: &[VehicleSnapshot],
        t_s: f64,
        stats: StatsView,
    ) {
        let t = self.t_law_s;
        let in_law = self.policy.in_law();
        let offsets = self.law.offsets();
        out.seq = self.ticks;
        out.t_s = t_s;
        out.t_law_s = self.t_law_s();
        out.v_d_mps = self.plan.reference.sample(t).v.into();
        if &out.reference != self.plan.reference.target() {
            out.reference = self.plan.reference.target().clone();
        }
        out.reference_transition = self
            .plan
            .reference
            .blend_window(t)
            .map(|w| Transition::at(t, w));
        out.formation_transition = self
            .plan
            .offsets
            .transition(t)
            .map(|w| Transition::at(t, w));
        let g = self.law.graph();
        let mut fe: Option<f64> = None;
        for e in g.edges() {
            if in_law[e.a] && in_law[e.b] {
                let d = (self.meas[e.a].p_m - self.meas[e.b].p_m - (offsets[e.a] - offsets[e.b]))
                    .norm();
                fe = Some(fe.map_or(d, |x: f64| x.max(d)));
            }
        }
        out.formation_error_m = fe;
        let (mut c, mut k) = (V3::zeros(), 0usize);
        for j in 0..in_law.len() {
            if in_law[j] {
                c += self.meas[j].p_m;
                k += 1;
            }
        }
        out.centroid_m = (k > 0).then(|| (c / k as f64).into());
        if out.graph_version != self.graph_version {
            out.edges = edge_views(g);
            out.graph_version = self.graph_version;
        }
        out.stats = stats;
        for (j, v) in out.vehicles.iter_mut().enumerate() {
            let sn = &snap[j];
            let (phase, _) = self
                .fleet_status
                .get(j)
                .copied()
                .unwrap_or((Phase::Connecting, false));
            v.phase = phase;
            v.mode = sn.heartbeat.map(|h| h.mode_name());
            v.armed = sn.heartbeat.is_some_and(|h| h.armed());
            v.link = if sn.heartbeat.is_none() {
                LinkState::Waiting
            } else if sn.heartbeat_age_s > LINK_LOST_S {
                LinkState::Lost
            } else if sn.age_s > self.cfg.stale_after_s {
                LinkState::Stale
            } else {
                LinkState::Ok
            };
            v.telemetry_age_s = sn.age_s.is_finite().then_some(sn.age_s);
            v.in_law = in_law[j];
            v.p_m = self.has_meas[j].then(|| self.meas[j].p_m.into());
            v.q_wxyz = self.has_meas[j].then(|| self.meas[j].q.to_wxyz());
            v.omega_radps = self.has_meas[j].then(|| self.meas[j].omega_radps.into());
            v.offset_m = offsets[j].into();
            let v_ref = self.plan.vehicle_reference(j, t).v;
            v.v_ref_mps = v_ref.into();
            let sp = self.outbox[j];
            v.rate_sp_radps = sp.map(|s| s.rates_radps.into());
            v.thrust_norm = sp.map(|s| s.thrust_norm);
            v.clamped = sp.is_some_and(|s| s.clamped);
            v.thrust_clamps = self.clamp_count[j];
            v.frames_received = sn.frames_received;
            v.dropped = sn.drops;
            if in_law[j] {
                let e = &self.law.evals()[j];
                v.v_est_mps = self.v_est[j].map(Into::into);
                v.v_err_mps = self.v_est[j].map(|est| (est - v_ref).norm());
                v.thrust_n = Some(e.thrust_n);
                v.omega_err_radps = Some(e.omega_err.into());
                v.disturbance_mps2 = self.law.observer().map(|_| e.d_comp.into());
            } else {
                v.v_est_mps = None;
                v.v_err_mps = None;
                v.thrust_n = None;
                v.omega_err_radps = None;
                v.disturbance_mps2 = None;
            }
        }
    }

    // ---- requests, applied between ticks ----

    /// Applies one request from the handle (between ticks: atomically).
    pub(crate) fn handle(&mut self, req: Request) {
        match req {
            Request::SetReference { req, reply } => {
                let _ = reply.send(self.set_reference(req));
            }
            Request::SetFormation { spec, reply } => {
                let _ = reply.send(self.set_formation(spec));
            }
            Request::SetGains { patch, reply } => {
                let _ = reply.send(self.set_gains(patch));
            }
            Request::GetFormation { reply } => {
                let _ = reply.send(self.formation_state());
            }
            Request::GetReference { reply } => {
                let _ = reply.send(self.reference_state());
            }
            Request::GetGains { reply } => {
                let _ = reply.send(self.gains_state());
            }
            Request::Vehicle {
                vehicle,
                action,
                reply,
            } => {
                let _ = reply.send(self.vehicle_command(vehicle, action));
            }
            Request::Fleet { action, reply } => {
                let n = self.cfg.vehicles.len();
                let out = (0..n)
                    .map(|j| (j, self.vehicle_command(j, action)))
                    .collect();
                let _ = reply.send(out);
            }
        }
    }

    pub fn set_reference(
        &mut self,
        req: ReferenceRequest,
    ) -> Result<ReferenceAnswer, ServiceError> {
        let d = self
            .plan
            .request_reference(self.t_law_s, req.reference.clone(), req.transition_s)
            .map_err(|e| plan_error(e, "reference"))?;
        self.emit(
            None,
            EventKind::ReferenceChanged {
                reference: req.reference.clone(),
                duration_s: d,
            },
        );
        Ok(ReferenceAnswer {
            reference: req.reference,
            transition_s: d,
        })
    }

    pub fn set_formation(
        &mut self,
        spec: FormationChangeSpec,
    ) -> Result<FormationAnswer, ServiceError> {
        let names = self.law.graph().names().to_vec();
        // Validate the graph first, apply it only once the offsets are accepted too.
        let new_graph = match &spec.edges {
            Some(edges) => {
                let named: Vec<(String, String, f64)> = edges
                    .iter()
                    .map(|e| (e.a.clone(), e.b.clone(), e.k))
                    .collect();
                let offsets: Vec<(String, V3)> = names
                    .iter()
                    .cloned()
                    .zip(self.plan.offsets.target().iter().copied())
                    .collect();
                Some(
                    FormationGraph::from_named(names.clone(), &offsets, &named).map_err(|e| {
                        ServiceError::new(ErrorKind::Unprocessable, "edges", e.to_string())
                    })?,
                )
            }
            None => None,
        };
        let anyone_flying = self.policy.in_law().iter().any(|&x| x);
        let change = match &spec.offsets_m {
            Some(to) => {
                // Before the formation engages law time stands still: a change is a step then.
                let transition = if self.engaged {
                    spec.transition_s
                } else {
                    Some(0.0)
                };
                Some(
                    self.plan
                        .request_offsets(
                            self.t_law_s,
                            to.clone(),
                            transition,
                            spec.force || !anyone_flying,
                            self.cfg.min_separation_m,
                        )
                        .map_err(|e| plan_error(e, "transition_s"))?,
                )
            }
            None => None,
        };
        if let Some(mut g) = new_graph {
            // The graph carries the offsets being flown to.
            let _ = g.set_offsets(self.plan.offsets.target().to_vec());
            let _ = self.law.set_graph(g);
            self.graph_version += 1;
        } else if change.is_some() {
            let mut g = self.law.graph().clone();
            let _ = g.set_offsets(self.plan.offsets.target().to_vec());
            let _ = self.law.set_graph(g);
        }
        let offsets_m = by_name(&names, self.plan.offsets.target());
        let (transition_s, min_transition_s) = change
            .as_ref()
            .map_or((0.0, 0.0), |c| (c.transition_s, c.min_transition_s));
        self.emit(
            None,
            EventKind::FormationChanged {
                duration_s: transition_s,
                offsets_m: offsets_m.clone(),
            },
        );
        Ok(FormationAnswer {
            offsets_m,
            assignment: spec.assignment.map(|a| {
                names
                    .iter()
                    .cloned()
                    .zip(a)
                    .collect::<BTreeMap<String, usize>>()
            }),
            transition_s,
            min_transition_s,
            min_pair_distance_m: change.as_ref().and_then(|c| c.min_pair_distance_m),
            closest_pair: change
                .as_ref()
                .and_then(|c| c.closest_pair)
                .map(|(a, b)| [names[a].clone(), names[b].clone()]),
            edges: edge_views(self.law.graph()),
        })
    }

    pub fn formation_state(&self) -> FormationState {
        let names = self.law.graph().names();
        FormationState {
            offsets_m: by_name(names, self.plan.offsets.target()),
            current_offsets_m: by_name(names, &self.plan.offsets.current(self.t_law_s)),
            edges: edge_views(self.law.graph()),
            transition: self
                .plan
                .offsets
                .transition(self.t_law_s)
                .map(|w| Transition::at(self.t_law_s, w)),
            min_separation_m: self.cfg.min_separation_m,
            presets: crate::plan::presets::Preset::ALL.to_vec(),
        }
    }

    pub fn reference_state(&self) -> ReferenceState {
        let t = self.t_law_s;
        ReferenceState {
            reference: self.plan.reference.target().clone(),
            v_d_mps: self.plan.reference.sample(t).v.into(),
            transition: self
                .plan
                .reference
                .blend_window(t)
                .map(|w| Transition::at(t, w)),
            limit_mps2: self.plan.limit_mps2(),
            kinds: ["hold", "constant", "paper_sinusoid", "sinusoid"]
                .map(String::from)
                .to_vec(),
        }
    }

    fn report_for(&self, gains: &crate::law::Gains) -> GainReport {
        let vehicles: Vec<(String, f64, f64)> = self
            .cfg
            .vehicles
            .iter()
            .map(|v| (v.name.clone(), v.mass_kg, v.thrust_max_n))
            .collect();
        gain_report_for(gains, &self.cfg, &vehicles)
    }

    pub fn gains_state(&self) -> GainsState {
        let g = *self.law.gains();
        GainsState {
            gains: g,
            report: self.report_for(&g),
        }
    }

    pub fn set_gains(&mut self, patch: GainsPatch) -> Result<GainsState, ServiceError> {
        let new = patch.apply(self.law.gains());
        new.validate().map_err(|e| {
            let field = match &e {
                crate::law::gains::GainError::NotPositive { name, .. } => format!("gains.{name}"),
                _ => "gains".into(),
            };
            ServiceError::new(ErrorKind::Unprocessable, field, e.to_string())
        })?;
        let limit = accel_limit(&new, self.cfg.observer.as_ref(), self.cfg.accel_margin);
        if limit <= 0.0 {
            return Err(ServiceError::new(
                ErrorKind::Unprocessable,
                "gains",
                "condition (26) fails: √3 (kθ1 + kθ2) plus the disturbance compensation leaves no room below g",
            ));
        }
        let report = self.report_for(&new);
        if let Some(t) = report.thrust.iter().find(|t| !t.ok) {
            return Err(ServiceError::new(
                ErrorKind::Unprocessable,
                "gains",
                format!(
                    "bound (16) fails for {}: T^b = {:.2} N exceeds T_max = {:.2} N",
                    t.name, t.thrust_bound_n, t.thrust_max_n
                ),
            ));
        }
        let mut plan = self.plan.clone();
        plan.set_limit(self.t_law_s, limit)
            .map_err(|e| plan_error(e, "gains"))?;
        self.law
            .set_gains(new)
            .map_err(|e| ServiceError::new(ErrorKind::Unprocessable, "gains", e.to_string()))?;
        self.plan = plan;
        self.cfg.gains = new;
        self.emit(None, EventKind::GainsChanged);
        Ok(GainsState { gains: new, report })
    }

    /// Validates and applies an operator's command to vehicle `j` at this tick boundary, and
    /// hands it to the vehicle's flight task, which answers once its commands are acknowledged.
    fn vehicle_command(
        &mut self,
        j: usize,
        action: VehicleAction,
    ) -> Result<Pending, ServiceError> {
        let name = self.name(j).to_string();
        let phase = self.fleet.phase(j);
        let conflict = |why: String| Err(ServiceError::new(ErrorKind::Conflict, "action", why));
        let Some(orders) = self.orders.get(j) else {
            return conflict(format!("{name} has no flight sequence to command"));
        };
        let (tx, rx) = oneshot::channel();
        let order = Order { action, reply: tx };
        // Check that the order can be queued before changing anything.
        let permit = match orders.try_reserve() {
            Ok(p) => p,
            Err(_) => return conflict(format!("{name} is busy with earlier commands")),
        };
        match action {
            VehicleAction::Hold => {
                if phase != Phase::Flying {
                    return conflict(format!(
                        "{name} is {}, not flying in the formation",
                        phase.name()
                    ));
                }
                self.policy.take_out(j);
                self.law.set_active(j, false);
                self.fleet.transition(j, Phase::Flying, Phase::Holding);
                self.emit(
                    Some(j),
                    EventKind::Holding {
                        reason: "asked to hold".into(),
                    },
                );
            }
            VehicleAction::Resume => {
                if phase != Phase::Holding {
                    return conflict(format!("{name} is {}, not holding", phase.name()));
                }
                self.fleet.transition(j, Phase::Holding, Phase::Warmup);
            }
            VehicleAction::Land => {
                if !(phase.airborne_possible() || phase == Phase::Idle) || phase == Phase::Landing {
                    return conflict(format!("{name} is {}", phase.name()));
                }
                self.fleet.request_land(j);
            }
            VehicleAction::Start => {
                if phase != Phase::Idle {
                    return conflict(format!(
                        "{name} is {}, not idle (start applies with service.autostart = false)",
                        phase.name()
                    ));
                }
                self.fleet.transition(j, Phase::Idle, Phase::Warmup);
            }
        }
        permit.send(order);
        Ok(rx)
    }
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

fn by_name(names: &[String], xs: &[V3]) -> BTreeMap<String, [f64; 3]> {
    names
        .iter()
        .cloned()
        .zip(xs.iter().map(|d| (*d).into()))
        .collect()
}

fn edge_views(g: &FormationGraph) -> Vec<EdgeView> {
    g.edges()
        .iter()
        .map(|e| EdgeView {
            a: g.names()[e.a].clone(),
            b: g.names()[e.b].clone(),
            k: e.k,
        })
        .collect()
}

fn plan_error(e: PlanError, field: &str) -> ServiceError {
    let field = match &e {
        PlanError::TooClose { .. } => "offsets_m",
        PlanError::NonFinite { .. } => "offsets_m",
        PlanError::TransitionTooShort { .. } | PlanError::BadDuration(_) => "transition_s",
        PlanError::Reference(crate::law::ReferenceError::BlendTooShort { .. })
        | PlanError::Reference(crate::law::ReferenceError::BadDuration(_)) => "transition_s",
        _ => field,
    };
    let kind = if e.is_conflict() {
        ErrorKind::Conflict
    } else {
        ErrorKind::Unprocessable
    };
    ServiceError::new(kind, field, e.to_string())
}

/// The gain check for gains `g` on `cfg`'s vehicles: at the fastest reference the service
/// accepts, with the disturbance compensation's thrust share added to `T^b`.
pub fn gain_report_for(
    g: &crate::law::Gains,
    cfg: &Config,
    vehicles: &[(String, f64, f64)],
) -> GainReport {
    let limit = accel_limit(g, cfg.observer.as_ref(), cfg.accel_margin);
    let extra = cfg.observer.map_or(0.0, |o| o.max_mps2);
    GainReport::new_with_compensation(g, limit.max(0.0), extra, vehicles)
}

/// The I/O around the [`Controller`]: timer, links, statistics, recording, snapshot channel.
pub struct ControlTask {
    pub controller: Controller,
    pub links: Vec<Arc<Link>>,
    pub store: Arc<Store>,
    pub stats: Arc<SharedStats>,
    pub publisher: Publisher,
    pub recorder: Option<Arc<Recorder>>,
    pub start: Instant,
}

impl ControlTask {
    /// Runs the tick until `cancel` fires; requests are applied between ticks.
    pub(crate) async fn run(
        mut self,
        mut requests: mpsc::Receiver<Request>,
        cancel: CancellationToken,
    ) {
        let period_s = 1.0 / self.controller.cfg.rate_hz;
        let mut interval = tokio::time::interval(Duration::from_secs_f64(period_s));
        interval.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
        let n = self.links.len();
        let mut snap = Vec::with_capacity(n);
        let mut last = Instant::now();
        let mut stats_view = StatsView::default();
        let mut stats_at = Instant::now();
        loop {
            tokio::select! {
                biased;
                _ = cancel.cancelled() => return,
                _ = interval.tick() => {}
                Some(req) = requests.recv() => {
                    self.controller.handle(req);
                    continue;
                }
            }
            let now = Instant::now();
            let dt_s = now.duration_since(last).as_secs_f64();
            last = now;
            self.store.snapshot_into(now, &mut snap);
            self.controller.tick(now, dt_s, &snap);
            let boot_ms = now.duration_since(self.start).as_millis() as u32;
            for j in 0..n {
                if let Some(sp) = self.controller.outbox()[j] {
                    let msg = setpoint_message(&self.controller.cfg.vehicles[j], &sp, boot_ms);
                    self.links[j].send(&msg);
                }
            }
            if let Some(rec) = &self.recorder {
                for j in 0..n {
                    if let Some(row) = self.controller.csv_row(j) {
                        rec.csv_row(row);
                    }
                }
            }
            let compute_s = now.elapsed().as_secs_f64();
            let in_law = self.controller.in_law();
            let flying = in_law.iter().filter(|&&x| x).count();
            let flew = self.controller.flew();
            let all_in_law = flew.iter().zip(in_law).all(|(&f, &i)| !f || i);
            let all_flew = flew.iter().all(|&f| f);
            self.stats.with(|st| {
                st.record(dt_s, period_s, compute_s, &snap, in_law);
                st.record_coverage(self.controller.engaged, all_in_law, flying, all_flew);
                for j in 0..n {
                    if self.controller.outbox()[j].is_some_and(|s| s.from_law) {
                        st.record_latency(compute_s + snap[j].attitude_age_s);
                    }
                }
            });
            if stats_at.elapsed() >= Duration::from_secs(1) {
                stats_at = Instant::now();
                let r = self.stats.recent();
                stats_view = StatsView {
                    ticks: r.ticks,
                    compute_p99_ms: r.compute_s.p99 * 1e3,
                    jitter_p99_ms: r.jitter_s.p99 * 1e3,
                };
            }
            let t_s = now.duration_since(self.start).as_secs_f64();
            let controller = &self.controller;
            self.publisher
                .publish(|s| controller.fill_snapshot(s, &snap, t_s, stats_view));
        }
    }
}

/// The published state before the first tick.
pub fn initial_snapshot(cfg: &Config) -> Snapshot {
    let names: Vec<String> = cfg.vehicles.iter().map(|v| v.name.clone()).collect();
    let mut s = Snapshot::new(&names, cfg.rate_hz);
    s.reference = cfg.reference.clone();
    s.edges = edge_views(&cfg.graph);
    s.graph_version = 0;
    for (v, d) in s.vehicles.iter_mut().zip(cfg.graph.offsets()) {
        v.offset_m = (*d).into();
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_late_interval_is_cut_into_steps_of_at_most_one_period() {
        assert_eq!(sub_steps(0.02, 0.02), (1, 0.02));
        assert_eq!(sub_steps(0.021, 0.02).0, 2);
        let (n, h) = sub_steps(0.3, 0.02);
        assert_eq!(n, 15);
        assert!((h - 0.02).abs() < 1e-15);
        assert_eq!(sub_steps(0.0001, 0.02), (1, 0.0001));
    }
}
