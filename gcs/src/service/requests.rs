//! Requests from the [`super::handle::ServiceHandle`], applied by the control thread between
//! ticks, where they take effect atomically or are refused with a [`ServiceError`] that names
//! the field and the reason, changing nothing. Every number a request carries is checked here
//! against a bound that follows from what it means (docs/design.md §13.8): durations against
//! `service.max_transition_s`, gains and edge weights against the law's discrete-time
//! stability at `rate_hz`, references against the safety guard's speed limit and (26).

use std::collections::BTreeMap;

use super::config::accel_limit;
use super::events::EventKind;
use super::handle::{
    ErrorKind, FormationAnswer, FormationChangeSpec, GainsPatch, GainsState, ReferenceAnswer,
    ReferenceRequest, Request, ServiceError,
};
use super::projection::{by_name, edge_views, gain_report_for};
use super::tick::Controller;
use crate::law::{FormationGraph, ReferenceKind};
use crate::plan::PlanError;

type V3 = nalgebra::Vector3<f64>;

/// The fraction of the safety guard's speed limit a reference may ask for: the law tracks
/// `v_d` with some overshoot, and the guard must not take a vehicle out for flying the plan.
pub const REFERENCE_SPEED_SHARE: f64 = 0.8;

impl Controller {
    /// Applies one request (between ticks: atomically).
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
                let _ = reply.send(self.fleet_command(action));
            }
            Request::TaskFailed { vehicle } => self.task_failed(vehicle),
        }
    }

    fn check_transition(&self, transition_s: Option<f64>) -> Result<(), ServiceError> {
        match transition_s {
            Some(d) if d.is_finite() && d > self.cfg.max_transition_s => Err(ServiceError::new(
                ErrorKind::Unprocessable,
                "transition_s",
                format!(
                    "transition_s = {d} s exceeds service.max_transition_s = {} s: a longer \
                     transition would lock out every other change until it ends",
                    self.cfg.max_transition_s
                ),
            )),
            _ => Ok(()),
        }
    }

    pub fn set_reference(
        &mut self,
        req: ReferenceRequest,
    ) -> Result<ReferenceAnswer, ServiceError> {
        self.check_transition(req.transition_s)?;
        let limit = self.cfg.safety.max_speed_mps * REFERENCE_SPEED_SHARE;
        if self.cfg.safety.enabled {
            let sup = sup_speed_mps(&req.reference);
            if sup > limit {
                return Err(ServiceError::new(
                    ErrorKind::Unprocessable,
                    "reference",
                    format!(
                        "the reference reaches {sup:.2} m/s, above {limit:.2} m/s ({} % of \
                         safety.max_speed_mps = {} m/s, which the safety guard holds a vehicle for)",
                        (REFERENCE_SPEED_SHARE * 100.0).round(),
                        self.cfg.safety.max_speed_mps
                    ),
                ));
            }
        }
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
        self.check_transition(spec.transition_s)?;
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
        let anyone_flying = self.in_law.iter().any(|&x| x);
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
            // New edges may leave a vehicle in the law without a neighbour (or give one back).
            self.settle_membership();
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
        let report = gain_report_for(&new, &self.cfg);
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
        self.emit(None, EventKind::GainsChanged);
        Ok(GainsState { gains: new, report })
    }
}

/// An upper bound of `‖v_d(t)‖` over all `t`: per axis the offset plus the amplitude.
pub fn sup_speed_mps(k: &ReferenceKind) -> f64 {
    let per_axis = |o: [f64; 3], a: [f64; 3]| V3::from_fn(|i, _| o[i].abs() + a[i].abs()).norm();
    match k {
        ReferenceKind::Hold => 0.0,
        ReferenceKind::Constant { velocity_mps } => V3::from(*velocity_mps).norm(),
        // v_d = (sin 0.1t, 0.5 cos 0.1t, −1).
        ReferenceKind::PaperSinusoid => per_axis([0.0, 0.0, -1.0], [1.0, 0.5, 0.0]),
        ReferenceKind::Sinusoid {
            offset_mps,
            amplitude_mps,
            ..
        } => per_axis(*offset_mps, *amplitude_mps),
    }
}

pub(crate) fn plan_error(e: PlanError, field: &str) -> ServiceError {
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
