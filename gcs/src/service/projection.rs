//! What the tick shows the world, projected from the [`Controller`]'s state without changing
//! it: the published snapshot (API, WebSocket, status lines), a `law.csv` row per vehicle,
//! and the answers to `GET /api/formation`, `/api/reference` and `/api/gains`.

use std::collections::BTreeMap;

use nalgebra::Vector3;

use super::config::{accel_limit, Config};
use super::handle::{FormationState, GainsState, ReferenceState};
use super::snapshot::{EdgeView, LinkState, Snapshot, StatsView, Transition, LINK_LOST_S};
use super::tick::{airborne_phase, Controller};
use crate::law::{FormationGraph, GainReport, Gains};
use crate::plan::FlightPlan;

type V3 = Vector3<f64>;

/// Offsets leave the service rounded to a nanometre: the float noise of a preset's trigonometry
/// (3.03e-16 for 0) is not information.
const OFFSET_STEPS_PER_M: f64 = 1e9;

/// `x` rounded to 1e-9 m, the nearest double to that decimal (so it prints as one).
pub fn round_offset_m(x: f64) -> f64 {
    let r = (x * OFFSET_STEPS_PER_M).round() / OFFSET_STEPS_PER_M;
    // −0 and 0 print differently; they mean the same.
    if r == 0.0 {
        0.0
    } else {
        r
    }
}

pub(crate) fn by_name(names: &[String], xs: &[V3]) -> BTreeMap<String, [f64; 3]> {
    names
        .iter()
        .cloned()
        .zip(xs.iter().map(|d| d.map(round_offset_m).into()))
        .collect()
}

pub(crate) fn edge_views(g: &FormationGraph) -> Vec<EdgeView> {
    g.edges()
        .iter()
        .map(|e| EdgeView {
            a: g.names()[e.a].clone(),
            b: g.names()[e.b].clone(),
            k: e.k,
        })
        .collect()
}

/// The gain check for gains `g` on `cfg`'s vehicles: at the fastest reference the service
/// accepts, with the disturbance compensation's thrust share added to `T^b`, and the gain
/// design's trade-off computed at start.
pub fn gain_report_for(g: &Gains, cfg: &Config) -> GainReport {
    let vehicles: Vec<(String, f64, f64)> = cfg
        .vehicles
        .iter()
        .map(|v| (v.name.clone(), v.mass_kg, v.thrust_max_n))
        .collect();
    let limit = accel_limit(g, cfg.observer.as_ref(), cfg.accel_margin);
    let extra = cfg.observer.map_or(0.0, |o| o.max_mps2);
    let mut report = GainReport::new_with_compensation(g, limit.max(0.0), extra, &vehicles);
    report.trade_off = cfg.design.trade_off.clone();
    report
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

impl Controller {
    /// Whether vehicle `j` is in the air near the formation and measured now: the formation
    /// error counts its edges whether or not it is in the law.
    fn airborne_measured(&self, j: usize) -> bool {
        let m = &self.machines[j];
        self.has_meas[j]
            && m.flown()
            && airborne_phase(m.phase())
            && self
                .snap
                .get(j)
                .is_some_and(|s| s.age_s <= self.cfg.stale_after_s)
    }

    /// `max ‖p_a − p_b − (δ_a(t) − δ_b(t))‖` over the graph's edges between airborne vehicles,
    /// in the law or not (a vehicle held away from the formation shows in it), m.
    pub fn formation_error_m(&self) -> Option<f64> {
        worst_edge_error_m(self.law.graph(), self.law.offsets(), |j| {
            self.airborne_measured(j).then_some(self.meas[j].p_m)
        })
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
        put(&[self.snap[j].age_s, 1.0 / self.cfg.rate_hz]);
        Some(row)
    }

    /// Fills the published snapshot in place (no allocation once its buffers are sized).
    pub fn fill_snapshot(&self, out: &mut Snapshot, t_s: f64, stats: StatsView) {
        let t = self.t_law_s;
        let in_law = &self.in_law;
        let offsets = self.law.offsets();
        out.seq = self.ticks;
        out.t_s = t_s;
        out.t_law_s = self.t_law_s();
        fill_plan(out, &self.plan, t);
        out.formation_error_m = self.formation_error_m();
        let (mut c, mut k) = (V3::zeros(), 0usize);
        for j in 0..in_law.len() {
            if in_law[j] {
                c += self.meas[j].p_m;
                k += 1;
            }
        }
        out.centroid_m = (k > 0).then(|| (c / k as f64).into());
        if out.graph_version != self.graph_version {
            out.edges = edge_views(self.law.graph());
            out.graph_version = self.graph_version;
        }
        out.stats = stats;
        for (j, v) in out.vehicles.iter_mut().enumerate() {
            let Some(sn) = self.snap.get(j) else {
                continue;
            };
            v.phase = self.machines[j].phase();
            v.hold = self.machines[j].hold_cause();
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
            v.speed_mps = self.guard_speed_mps(j);
            v.saturated = self.saturation.warning(j).map(str::to_string);
            if in_law[j] {
                let e = &self.law.evals()[j];
                v.v_est_mps = self.v_est[j].map(Into::into);
                v.v_err_mps = self.v_est[j].map(|est| (est - v_ref).norm());
                v.thrust_n = Some(e.thrust_n);
                v.omega_err_radps = Some(e.omega_err.into());
                v.disturbance_mps2 = self.law.observer().map(|_| e.d_comp.into());
                v.disturbance_fraction = self.law.observer().map(|o| e.d_comp.norm() / o.max_mps2);
            } else {
                v.v_est_mps = None;
                v.v_err_mps = None;
                v.thrust_n = None;
                v.omega_err_radps = None;
                v.disturbance_mps2 = None;
                v.disturbance_fraction = None;
            }
        }
    }

    pub fn formation_state(&self) -> FormationState {
        formation_state(&self.plan, self.law.graph(), &self.cfg, self.t_law_s)
    }

    pub fn reference_state(&self) -> ReferenceState {
        reference_state(&self.plan, &self.cfg, self.t_law_s)
    }

    pub fn gains_state(&self) -> GainsState {
        let g = *self.law.gains();
        GainsState {
            gains: g,
            report: gain_report_for(&g, &self.cfg),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn offsets_leave_rounded_to_a_nanometre_without_negative_zero() {
        assert_eq!(round_offset_m(3.03e-16), 0.0);
        assert!(round_offset_m(-1.11e-16).is_sign_positive());
        assert_eq!(round_offset_m(2.8284271247461903), 2.828427125);
        assert_eq!(round_offset_m(-2.0000000000000004), -2.0);
        let j = serde_json::to_string(&round_offset_m(std::f64::consts::SQRT_2)).unwrap();
        assert_eq!(j, "1.414213562");
    }
}

/// `GET /api/formation` of `plan` on `graph` at law time `t_s`: the central service's and the
/// decentralised station's answer alike.
pub fn formation_state(
    plan: &FlightPlan,
    graph: &FormationGraph,
    cfg: &Config,
    t_s: f64,
) -> FormationState {
    let names = graph.names();
    FormationState {
        offsets_m: by_name(names, plan.offsets.target()),
        current_offsets_m: by_name(names, &plan.offsets.current(t_s)),
        edges: edge_views(graph),
        transition: plan.offsets.transition(t_s).map(|w| Transition::at(t_s, w)),
        min_separation_m: cfg.min_separation_m,
        max_transition_s: cfg.max_transition_s,
        presets: crate::plan::presets::Preset::ALL.to_vec(),
    }
}

/// `GET /api/reference` of `plan` at law time `t_s`, for both as [`formation_state`].
pub fn reference_state(plan: &FlightPlan, cfg: &Config, t_s: f64) -> ReferenceState {
    ReferenceState {
        reference: plan.reference.target().clone(),
        v_d_mps: plan.reference.sample(t_s).v.into(),
        transition: plan
            .reference
            .blend_window(t_s)
            .map(|w| Transition::at(t_s, w)),
        limit_mps2: plan.limit_mps2(),
        max_transition_s: cfg.max_transition_s,
        kinds: ["hold", "constant", "paper_sinusoid", "sinusoid"]
            .map(String::from)
            .to_vec(),
    }
}

/// The snapshot's fields that follow from the plan at law time `t_s`: `v_d`, the reference and
/// the transitions under way (the central service's and the decentralised station's alike).
pub fn fill_plan(out: &mut Snapshot, plan: &FlightPlan, t_s: f64) {
    out.v_d_mps = plan.reference.sample(t_s).v.into();
    if &out.reference != plan.reference.target() {
        out.reference = plan.reference.target().clone();
    }
    out.reference_transition = plan
        .reference
        .blend_window(t_s)
        .map(|w| Transition::at(t_s, w));
    out.formation_transition = plan.offsets.transition(t_s).map(|w| Transition::at(t_s, w));
}

/// The formation error the snapshot shows: the worst over the edges whose two vehicles have a
/// position (`position`), of `‖p_a − p_b − (δ_a − δ_b)‖`, m.
pub fn worst_edge_error_m(
    graph: &FormationGraph,
    offsets: &[V3],
    position: impl Fn(usize) -> Option<V3>,
) -> Option<f64> {
    let mut fe: Option<f64> = None;
    for e in graph.edges() {
        if let (Some(pa), Some(pb)) = (position(e.a), position(e.b)) {
            let d = (pa - pb - (offsets[e.a] - offsets[e.b])).norm();
            fe = Some(fe.map_or(d, |x: f64| x.max(d)));
        }
    }
    fe
}
