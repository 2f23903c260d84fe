//! The control tick: at the configured rate, one consistent snapshot of every vehicle's
//! telemetry, the rate-mode law for all engaged vehicles over the measured interval, and a
//! SET_ATTITUDE_TARGET (body rates + normalised thrust, attitude ignored) to each. It also decides
//! who is in the law: it engages ready vehicles, takes out those whose telemetry went stale or
//! that a split graph left alone, and lets them back in.

use std::sync::Arc;
use std::time::{Duration, Instant};

use mavlink::dialects::common::{AttitudeTargetTypemask, MavMessage, SET_ATTITUDE_TARGET_DATA};
use nalgebra::Vector3;
use serde::Serialize;
use tokio::sync::mpsc;

use super::config::Config;
use super::events::EventKind;
use super::fleet::Phase;
use super::link::Link;
use super::telemetry::VehicleSnapshot;
use crate::law::{
    CtrlState, FormationGraph, FormationLaw, LawError, Measurement, Quat, RefSample,
    ReferenceError, ReferenceGenerator, ReferenceKind,
};

type V3 = Vector3<f64>;

/// How long after the first vehicle is ready the formation waits for the others before it
/// engages those it has.
const ENGAGE_GRACE: Duration = Duration::from_secs(10);

/// Requests from the outside (API, shutdown) handled between ticks.
#[derive(Debug)]
pub enum ControlRequest {
    SetReference {
        kind: ReferenceKind,
        duration_s: Option<f64>,
        reply: tokio::sync::oneshot::Sender<Result<f64, ReferenceError>>,
    },
    SetOffsets {
        offsets_m: Vec<V3>,
        reply: tokio::sync::oneshot::Sender<Result<(), String>>,
    },
}

/// What the tick publishes for status lines and the API.
#[derive(Debug, Clone, Default, Serialize)]
pub struct ControlView {
    /// Law time since the formation engaged, s (`None` before).
    pub t_law_s: Option<f64>,
    pub v_d_mps: [f64; 3],
    pub reference: Option<ReferenceKind>,
    pub vehicles: Vec<VehicleView>,
    /// `max ‖p_j − p_k − δ_jk‖` over the graph's edges between engaged vehicles, m (measured).
    pub formation_error_m: Option<f64>,
}

#[derive(Debug, Clone, Default, Serialize)]
pub struct VehicleView {
    pub name: String,
    pub in_law: bool,
    pub p_m: Option<[f64; 3]>,
    pub thrust_n: f64,
    pub thrust_norm: f64,
    pub rate_sp_radps: [f64; 3],
    /// `Ω = ω̃ − β`: how far the vehicle's body rate is from the law's rate, rad/s.
    pub omega_err_radps: [f64; 3],
    pub telemetry_age_s: f64,
    pub thrust_clamps: u64,
}

/// The control loop and everything it owns.
pub struct Controller {
    cfg: Config,
    links: Vec<Arc<Link>>,
    shared: super::Shared,
    law: FormationLaw,
    reference: ReferenceGenerator,
    states: Vec<CtrlState>,
    meas: Vec<Measurement>,
    snap: Vec<VehicleSnapshot>,
    phases: Vec<Phase>,
    in_law: Vec<bool>,
    lone_hold: Vec<bool>,
    clamped: Vec<bool>,
    clamp_count: Vec<u64>,
    engaged_at: Option<Instant>,
    first_ready_at: Option<Instant>,
    t_law_s: f64,
    start: Instant,
    last_components: usize,
    /// Telemetry-in to setpoint-out of the last tick, per vehicle in the law, s.
    latencies: Vec<f64>,
    /// What was last sent to each vehicle: normalised thrust and (limited) body rates.
    sent: Vec<(f64, V3)>,
}

impl Controller {
    pub fn new(
        cfg: Config,
        links: Vec<Arc<Link>>,
        shared: super::Shared,
        start: Instant,
    ) -> anyhow::Result<Self> {
        let n = cfg.vehicles.len();
        let mut law = FormationLaw::new(cfg.graph.clone(), cfg.gains, cfg.models())?;
        let reference = ReferenceGenerator::new(cfg.reference.clone(), cfg.accel_limit_mps2())?;
        for j in 0..n {
            law.set_active(j, false);
        }
        Ok(Self {
            links,
            shared,
            law,
            reference,
            states: vec![CtrlState::default(); n],
            meas: vec![
                Measurement {
                    p_m: V3::zeros(),
                    q: Quat::IDENTITY,
                    omega_radps: V3::zeros(),
                };
                n
            ],
            snap: Vec::with_capacity(n),
            phases: Vec::with_capacity(n),
            in_law: vec![false; n],
            lone_hold: vec![false; n],
            clamped: vec![false; n],
            clamp_count: vec![0; n],
            engaged_at: None,
            first_ready_at: None,
            t_law_s: 0.0,
            start,
            last_components: 1,
            latencies: Vec::with_capacity(n),
            sent: vec![(0.0, V3::zeros()); n],
            cfg,
        })
    }

    /// Runs the tick until the task is dropped.
    pub async fn run(mut self, mut requests: mpsc::Receiver<ControlRequest>) {
        let period = Duration::from_secs_f64(1.0 / self.cfg.rate_hz);
        let mut interval = tokio::time::interval(period);
        interval.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
        let mut last = Instant::now();
        loop {
            tokio::select! {
                _ = interval.tick() => {}
                Some(req) = requests.recv() => {
                    self.handle(req);
                    continue;
                }
            }
            let now = Instant::now();
            let dt_s = now.duration_since(last).as_secs_f64();
            last = now;
            self.tick(now, dt_s);
            let compute_s = now.elapsed().as_secs_f64();
            let mut st = self.shared.stats.lock().unwrap_or_else(|p| p.into_inner());
            st.record(
                dt_s,
                1.0 / self.cfg.rate_hz,
                compute_s,
                &self.snap,
                &self.in_law,
            );
            for &l in &self.latencies {
                st.record_latency(l);
            }
        }
    }

    fn handle(&mut self, req: ControlRequest) {
        match req {
            ControlRequest::SetReference {
                kind,
                duration_s,
                reply,
            } => {
                let r = self
                    .reference
                    .request(self.t_law_s, kind.clone(), duration_s);
                if let Ok(d) = &r {
                    self.shared.events.emit(
                        None,
                        EventKind::ReferenceChanged {
                            reference: format!("{kind:?}"),
                            duration_s: *d,
                        },
                    );
                }
                let _ = reply.send(r);
            }
            ControlRequest::SetOffsets { offsets_m, reply } => {
                let mut g: FormationGraph = self.law.graph().clone();
                let r = g
                    .set_offsets(offsets_m)
                    .map_err(|e| e.to_string())
                    .and_then(|()| self.law.set_graph(g).map_err(|e| e.to_string()));
                if r.is_ok() {
                    self.shared.events.emit(
                        None,
                        EventKind::Info {
                            text: "formation offsets changed".into(),
                        },
                    );
                }
                let _ = reply.send(r);
            }
        }
    }

    fn measurement(&self, j: usize) -> Option<Measurement> {
        let s = &self.snap[j];
        let p = s.position_local_m?;
        let a = s.attitude?;
        Some(Measurement {
            p_m: p + self.cfg.vehicles[j].origin_ned_m,
            q: a.q,
            omega_radps: a.omega_radps,
        })
    }

    /// One control tick at `now`, `dt_s` after the previous one.
    pub fn tick(&mut self, now: Instant, dt_s: f64) {
        self.shared.store.snapshot_into(now, &mut self.snap);
        self.shared.fleet.phases_into(&mut self.phases);
        let n = self.links.len();
        let stale = self.cfg.stale_after_s;
        for j in 0..n {
            if let Some(m) = self.measurement(j) {
                self.meas[j] = m;
            }
        }
        // Who leaves the law; a landing asked for is not a loss worth a split report.
        let mut changed = false;
        let mut unplanned = false;
        for j in 0..n {
            if !self.in_law[j] {
                continue;
            }
            let leave = match self.phases[j] {
                Phase::Flying if self.snap[j].age_s > stale => {
                    self.shared.events.emit(
                        Some(&self.cfg.vehicles[j].name),
                        EventKind::Stale {
                            age_s: self.snap[j].age_s,
                        },
                    );
                    self.shared.fleet.transition(j, Phase::Flying, Phase::Lost);
                    true
                }
                Phase::Flying => false,
                _ => true,
            };
            if leave {
                unplanned |= !self.shared.fleet.land_requested(j);
                self.take_out(j);
                changed = true;
            }
        }
        // Who joins: everyone ready once all are (or after a grace period), then anyone ready.
        let ready = |c: &Self, j: usize| c.phases[j] == Phase::Ready && c.snap[j].age_s <= stale;
        if (0..n).any(|j| ready(self, j)) && self.first_ready_at.is_none() {
            self.first_ready_at = Some(now);
        }
        let waiting_for_others = self.engaged_at.is_none()
            && (0..n).any(|j| {
                matches!(
                    self.phases[j],
                    Phase::Connecting | Phase::WaitingReady | Phase::Warmup | Phase::Arming
                )
            })
            && self
                .first_ready_at
                .is_some_and(|t| now.duration_since(t) < ENGAGE_GRACE);
        let mut started_now = false;
        if !waiting_for_others {
            for j in 0..n {
                if !ready(self, j) {
                    continue;
                }
                if self.engaged_at.is_none() {
                    started_now = true;
                    self.engaged_at = Some(now);
                    self.t_law_s = 0.0;
                }
                self.states[j] = CtrlState::engage(&self.meas[j].p_m);
                self.law.set_active(j, true);
                self.in_law[j] = true;
                self.lone_hold[j] = false;
                self.shared.fleet.transition(j, Phase::Ready, Phase::Flying);
                self.shared
                    .events
                    .emit(Some(&self.cfg.vehicles[j].name), EventKind::Engaged);
                changed = true;
            }
        }
        if changed {
            self.check_graph(unplanned);
        }
        self.rejoin_lone_vehicles();
        // The law, over the measured interval.
        let engaged = self.in_law.iter().any(|&x| x);
        if engaged {
            let t0 = self.t_law_s;
            // The first tick of the formation only evaluates: its state is the engagement state.
            let h = if started_now { 0.0 } else { dt_s };
            self.step_law(t0, h);
            self.t_law_s = t0 + h;
            self.reference.prune(self.t_law_s);
        }
        self.send_setpoints(now);
        self.publish();
    }

    fn take_out(&mut self, j: usize) {
        self.law.set_active(j, false);
        self.in_law[j] = false;
    }

    fn step_law(&mut self, t0: f64, h: f64) {
        // A vehicle whose law fails is taken out and the step is retried for the others.
        for _ in 0..self.links.len().max(1) {
            let reference = &self.reference;
            let r = if h > 0.0 {
                self.law
                    .step_rate(t0, h, |t| reference.sample(t), &self.meas, &mut self.states)
            } else {
                self.law.evaluate(
                    crate::law::OutputMode::Rate,
                    &reference.sample(t0),
                    &self.meas,
                    &self.states,
                )
            };
            match r {
                Ok(()) => return,
                Err(LawError::Extraction { vehicle, .. } | LawError::NonFinite { vehicle }) => {
                    self.shared.events.emit(
                        Some(&self.cfg.vehicles[vehicle].name),
                        EventKind::LawError {
                            reason: r.err().map(|e| e.to_string()).unwrap_or_default(),
                        },
                    );
                    self.take_out(vehicle);
                    self.lone_hold[vehicle] = true;
                    self.shared
                        .fleet
                        .transition(vehicle, Phase::Flying, Phase::Holding);
                }
                Err(e) => {
                    tracing::error!("law step failed: {e}");
                    return;
                }
            }
        }
    }

    /// Components of the engaged vehicles: a split is reported, a vehicle left without any
    /// engaged neighbour holds on its own.
    fn check_graph(&mut self, unplanned: bool) {
        let n = self.links.len();
        if n < 2 {
            return;
        }
        let comps = self.law.graph().components(&self.in_law);
        if unplanned && comps.len() > 1 && comps.len() != self.last_components {
            let text = self.law.graph().describe_components(&comps);
            self.shared
                .events
                .emit(None, EventKind::GraphSplit { components: text });
        } else if comps.len() == 1 && self.last_components > 1 {
            self.shared.events.emit(None, EventKind::GraphJoined);
        }
        self.last_components = comps.len().max(1);
        for c in &comps {
            if c.len() == 1 && !self.shared.fleet.land_requested(c[0]) {
                let j = c[0];
                self.take_out(j);
                self.lone_hold[j] = true;
                self.shared
                    .fleet
                    .transition(j, Phase::Flying, Phase::Holding);
                self.shared.events.emit(
                    Some(&self.cfg.vehicles[j].name),
                    EventKind::Holding {
                        reason: "no neighbour left in the formation".into(),
                    },
                );
            }
        }
    }

    fn rejoin_lone_vehicles(&mut self) {
        for j in 0..self.links.len() {
            if self.lone_hold[j]
                && self.phases[j] == Phase::Holding
                && self
                    .law
                    .graph()
                    .neighbours(j)
                    .iter()
                    .any(|&(k, _)| self.in_law[k])
                && self.snap[j].age_s <= self.cfg.stale_after_s
            {
                self.lone_hold[j] = false;
                self.shared
                    .fleet
                    .transition(j, Phase::Holding, Phase::Warmup);
                self.shared.events.emit(
                    Some(&self.cfg.vehicles[j].name),
                    EventKind::Info {
                        text: "rejoining the formation".into(),
                    },
                );
            }
        }
    }

    fn send_setpoints(&mut self, now: Instant) {
        let boot_ms = now.duration_since(self.start).as_millis() as u32;
        self.latencies.clear();
        let r = self.reference.sample(self.t_law_s);
        for j in 0..self.links.len() {
            let v = &self.cfg.vehicles[j];
            let (thrust_n, rates) = if self.in_law[j] {
                let e = &self.law.evals()[j];
                (e.thrust_n, e.rate_sp)
            } else if self.phases[j].streams_hover() {
                (v.mass_kg * self.cfg.gains.g_mps2, V3::zeros())
            } else {
                continue;
            };
            let norm = thrust_n / v.thrust_max_n;
            let clamped = !(0.0..=1.0).contains(&norm);
            if clamped {
                self.clamp_count[j] += 1;
                if !self.clamped[j] {
                    self.shared.events.emit(
                        Some(&v.name),
                        EventKind::ThrustClamped {
                            thrust_n,
                            thrust_max_n: v.thrust_max_n,
                        },
                    );
                }
            }
            self.clamped[j] = clamped;
            let thrust = norm.clamp(0.0, 1.0);
            let rate_norm = rates.norm();
            let rates = if rate_norm > self.cfg.max_rate_radps {
                rates * (self.cfg.max_rate_radps / rate_norm)
            } else {
                rates
            };
            let msg = MavMessage::SET_ATTITUDE_TARGET(SET_ATTITUDE_TARGET_DATA {
                time_boot_ms: boot_ms,
                q: [1.0, 0.0, 0.0, 0.0],
                body_roll_rate: rates.x as f32,
                body_pitch_rate: rates.y as f32,
                body_yaw_rate: rates.z as f32,
                thrust: thrust as f32,
                target_system: v.system_id,
                target_component: v.component_id,
                type_mask: AttitudeTargetTypemask::ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE,
            });
            self.links[j].send(&msg);
            self.sent[j] = (thrust, rates);
            if self.in_law[j] {
                self.latencies
                    .push(now.elapsed().as_secs_f64() + self.snap[j].attitude_age_s);
            }
            if let (Some(rec), true) = (&self.shared.recorder, self.in_law[j]) {
                rec.csv_row(self.csv_row(j, thrust, clamped, &r));
            }
        }
    }

    fn csv_row(&self, j: usize, thrust_norm: f64, clamped: bool, r: &RefSample) -> String {
        use std::fmt::Write as _;
        let e = &self.law.evals()[j];
        let m = &self.meas[j];
        let s = &self.states[j];
        let mut row = format!(
            "{},{},{}",
            self.t_law_s, self.cfg.vehicles[j].name, self.in_law[j] as u8
        );
        let mut put = |xs: &[f64]| {
            for x in xs {
                let _ = write!(row, ",{x}");
            }
        };
        put(m.p_m.as_slice());
        put(&m.q.to_wxyz());
        put(m.omega_radps.as_slice());
        put(e.f.as_slice());
        put(&[e.thrust_n, thrust_norm, clamped as u8 as f64]);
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
            &r.v,
        ] {
            put(v.as_slice());
        }
        put(&[self.snap[j].age_s, 1.0 / self.cfg.rate_hz]);
        row
    }

    /// Updates the shared view in place (no allocation per tick once it is sized).
    fn publish(&self) {
        let g = self.law.graph();
        let mut fe: Option<f64> = None;
        for e in g.edges() {
            if self.in_law[e.a] && self.in_law[e.b] {
                let d = (self.meas[e.a].p_m - self.meas[e.b].p_m - g.delta_jk(e.a, e.b)).norm();
                fe = Some(fe.map_or(d, |x: f64| x.max(d)));
            }
        }
        let evals = self.law.evals();
        let vd = self.reference.sample(self.t_law_s).v;
        let mut view = self.shared.view.lock().unwrap_or_else(|p| p.into_inner());
        if view.vehicles.len() != self.links.len() {
            view.vehicles = self
                .cfg
                .vehicles
                .iter()
                .map(|v| VehicleView {
                    name: v.name.clone(),
                    ..VehicleView::default()
                })
                .collect();
        }
        for (j, out) in view.vehicles.iter_mut().enumerate() {
            let e = &evals[j];
            let on = self.in_law[j];
            out.in_law = on;
            out.p_m = self.measurement(j).map(|m| [m.p_m.x, m.p_m.y, m.p_m.z]);
            out.thrust_n = if on { e.thrust_n } else { 0.0 };
            out.thrust_norm = if on { self.sent[j].0 } else { 0.0 };
            let r = self.sent[j].1;
            out.rate_sp_radps = if on { [r.x, r.y, r.z] } else { [0.0; 3] };
            out.omega_err_radps = if on {
                [e.omega_err.x, e.omega_err.y, e.omega_err.z]
            } else {
                [0.0; 3]
            };
            out.telemetry_age_s = self.snap[j].age_s;
            out.thrust_clamps = self.clamp_count[j];
        }
        view.t_law_s = self.engaged_at.map(|_| self.t_law_s);
        view.v_d_mps = [vd.x, vd.y, vd.z];
        if view.reference.as_ref() != Some(self.reference.target()) {
            view.reference = Some(self.reference.target().clone());
        }
        view.formation_error_m = fe;
    }
}
