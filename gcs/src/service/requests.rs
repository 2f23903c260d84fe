//! Requests from the [`super::handle::ServiceHandle`], applied by the control thread between
//! ticks, where they take effect atomically or are refused with a [`ServiceError`] that names
//! the field and the reason, changing nothing. A change arrives checked ([`super::checks`], off
//! this thread) and is committed here only if the plan and the tuning are still those it was
//! checked on; otherwise the handle checks it again.

use std::collections::BTreeMap;

use super::checks::{
    self, plan_error, worth_replanning, PlanView, PlannedCancel, PlannedFormation, PlannedGains,
};
use super::events::EventKind;
use super::handle::{
    CancelAnswer, CancelRequest, Commit, ErrorKind, FormationAnswer, FormationChangeSpec,
    GainsPatch, GainsState, ReferenceAnswer, ReferenceRequest, Request, ServiceError,
};
use super::projection::{by_name, edge_views};
use super::tick::Controller;
use crate::plan::ReferenceChange;

impl Controller {
    /// Applies one request (between ticks: atomically).
    pub(crate) fn handle(&mut self, req: Request) {
        match req {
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
            Request::View { reply } => {
                let _ = reply.send(self.view());
            }
            Request::CommitFormation { planned, reply } => {
                let _ = reply.send(self.commit_formation(planned));
            }
            Request::CommitReference { planned, reply } => {
                let _ = reply.send(self.commit_reference(planned));
            }
            Request::CommitGains { planned, reply } => {
                let _ = reply.send(self.commit_gains(planned));
            }
            Request::CommitCancel { planned, reply } => {
                let _ = reply.send(self.commit_cancel(planned));
            }
        }
    }

    /// The plan and the tuning now, for a check.
    pub fn view(&self) -> PlanView {
        PlanView {
            plan: self.plan.clone(),
            t_law_s: self.t_law_s,
            engaged: self.engaged,
            anyone_flying: self.in_law.iter().any(|&x| x),
            gains: *self.law.gains(),
            graph: self.law.graph().clone(),
            tuning_version: self.tuning_version,
            cfg: self.cfg.clone(),
        }
    }

    /// Commits a checked formation change if nothing changed since its check.
    pub(crate) fn commit_formation(
        &mut self,
        planned: PlannedFormation,
    ) -> Commit<FormationAnswer> {
        if planned.graph.is_some() && planned.tuning_version != self.tuning_version {
            return Commit::Replan;
        }
        let names = self.law.graph().names().to_vec();
        let change = match planned.offsets {
            Some(c) => match self.plan.commit_offsets(self.t_law_s, c) {
                Ok(c) => Some(c),
                Err(e) if worth_replanning(&e) => return Commit::Replan,
                Err(e) => return Commit::Refused(plan_error(e, "transition_s")),
            },
            None => None,
        };
        let unchanged = change.as_ref().is_some_and(|c| c.unchanged) && planned.graph.is_none();
        if let Some(mut g) = planned.graph {
            // The graph carries the offsets being flown to.
            let _ = g.set_offsets(self.plan.offsets.target().to_vec());
            let _ = self.law.set_graph(g);
            self.graph_version += 1;
            self.tuning_version += 1;
            // New edges may leave a vehicle in the law without a neighbour (or give one back).
            self.settle_membership();
        } else if change.as_ref().is_some_and(|c| !c.unchanged) {
            let mut g = self.law.graph().clone();
            let _ = g.set_offsets(self.plan.offsets.target().to_vec());
            let _ = self.law.set_graph(g);
        }
        let offsets_m = by_name(&names, self.plan.offsets.target());
        let (transition_s, min_transition_s) = change
            .as_ref()
            .map_or((0.0, 0.0), |c| (c.transition_s, c.min_transition_s));
        if !unchanged {
            self.emit(
                None,
                EventKind::FormationChanged {
                    duration_s: transition_s,
                    offsets_m: offsets_m.clone(),
                },
            );
        }
        let answer = FormationAnswer {
            offsets_m,
            assignment: planned.assignment.map(|a| {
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
            unchanged,
            start_law_s: self.plan_start_s(),
        };
        self.finish_if_unflown();
        Commit::Done(answer)
    }

    /// Law time the change just committed starts (the formation's or the reference's newest).
    fn plan_start_s(&self) -> f64 {
        let f = self.plan.offsets.transition(f64::INFINITY).map(|w| w.0);
        let r = self.plan.reference.blend_window(f64::INFINITY).map(|w| w.0);
        f.or(r).unwrap_or(self.t_law_s)
    }

    pub(crate) fn commit_reference(&mut self, planned: ReferenceChange) -> Commit<ReferenceAnswer> {
        match self.plan.commit_reference(self.t_law_s, planned) {
            Ok(o) => {
                self.emit(
                    None,
                    EventKind::ReferenceChanged {
                        reference: o.target.clone(),
                        duration_s: o.transition_s,
                    },
                );
                self.finish_if_unflown();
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

    pub(crate) fn commit_gains(&mut self, planned: PlannedGains) -> Commit<GainsState> {
        if planned.tuning_version != self.tuning_version
            || planned.plan_version != self.plan.version()
        {
            return Commit::Replan;
        }
        if let Err(e) = self.plan.set_limit(self.t_law_s, planned.limit_mps2) {
            return Commit::Refused(plan_error(e, "gains"));
        }
        if let Err(e) = self.law.set_gains(planned.gains) {
            return Commit::Refused(ServiceError::new(
                ErrorKind::Unprocessable,
                "gains",
                e.to_string(),
            ));
        }
        self.tuning_version += 1;
        self.emit(None, EventKind::GainsChanged);
        Commit::Done(GainsState {
            gains: planned.gains,
            report: planned.report,
        })
    }

    pub(crate) fn commit_cancel(&mut self, planned: PlannedCancel) -> Commit<CancelAnswer> {
        let formation = match planned.formation {
            Some(c) => match self.commit_formation(PlannedFormation {
                offsets: Some(c),
                graph: None,
                tuning_version: self.tuning_version,
                assignment: None,
            }) {
                Commit::Done(a) => Some(a),
                Commit::Refused(e) => return Commit::Refused(e),
                Commit::Replan => return Commit::Replan,
            },
            None => None,
        };
        let reference = match planned.reference {
            Some(c) => match self.commit_reference(c) {
                Commit::Done(a) => Some(a),
                Commit::Refused(e) => return Commit::Refused(e),
                Commit::Replan => return Commit::Replan,
            },
            None => None,
        };
        Commit::Done(CancelAnswer {
            formation,
            reference,
        })
    }

    /// Checks and commits in place: the synchronous path of a lockstep test (the service checks
    /// off the control thread and commits here, [`super::handle::ServiceHandle`]).
    fn in_place<P, T>(
        &mut self,
        check: impl FnOnce(&PlanView, f64) -> Result<P, ServiceError>,
        commit: impl FnOnce(&mut Self, P) -> Commit<T>,
    ) -> Result<T, ServiceError> {
        let view = self.view();
        let planned = check(&view, self.t_law_s)?;
        match commit(self, planned) {
            Commit::Done(t) => Ok(t),
            Commit::Refused(e) => Err(e),
            Commit::Replan => {
                unreachable!("nothing can change between a check and its commit here")
            }
        }
    }

    pub fn set_reference(
        &mut self,
        req: ReferenceRequest,
    ) -> Result<ReferenceAnswer, ServiceError> {
        self.in_place(
            |v, t| checks::plan_reference(v, &req, t),
            Self::commit_reference,
        )
    }

    pub fn set_formation(
        &mut self,
        spec: FormationChangeSpec,
    ) -> Result<FormationAnswer, ServiceError> {
        self.in_place(
            |v, t| checks::plan_formation(v, &spec, t),
            Self::commit_formation,
        )
    }

    pub fn set_gains(&mut self, patch: GainsPatch) -> Result<GainsState, ServiceError> {
        self.in_place(|v, _| checks::plan_gains(v, &patch), Self::commit_gains)
    }

    pub fn cancel_transition(&mut self, req: CancelRequest) -> Result<CancelAnswer, ServiceError> {
        self.in_place(|v, t| checks::plan_cancel(v, &req, t), Self::commit_cancel)
    }
}
