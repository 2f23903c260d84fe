//! The checks of a request, planned off the control thread: every expensive test of a change
//! (the shortest blend that keeps (26), the separation along the way, the discrete-time
//! stability of new gains or edges at `rate_hz`) runs here on a [`PlanView`], a copy of the
//! plan and the tuning as they were, and yields a planned change. The control thread commits
//! it at a tick boundary only if nothing changed meanwhile (the plan's and the tuning's
//! versions), so a slow check never holds up a tick and never applies to a state it did not
//! see (docs/design.md §13.8).
//!
//! Pure: no clock, no I/O; the same functions serve the service (on a blocking worker) and a
//! lockstep test (in place).

use std::sync::Arc;

use nalgebra::Vector3;

use super::config::{accel_limit, Config};
use super::handle::{
    CancelRequest, ErrorKind, FormationChangeSpec, GainsPatch, ReferenceRequest, ServiceError,
};
use super::projection::gain_report_for;
use crate::law::reference::CancelMode;
use crate::law::stability::{self, Parameter};
use crate::law::{FormationGraph, GainReport, Gains, ReferenceKind};
use crate::plan::{FlightPlan, OffsetChange, PlanError, ReferenceChange};

type V3 = Vector3<f64>;

/// The fraction of the safety guard's speed limit a reference may ask for: the law tracks
/// `v_d` with some overshoot, and the guard must not take a vehicle out for flying the plan.
pub const REFERENCE_SPEED_SHARE: f64 = 0.8;

/// What a check may read: the plan and the tuning at one tick boundary.
#[derive(Debug, Clone)]
pub struct PlanView {
    pub plan: FlightPlan,
    pub t_law_s: f64,
    /// Law time runs (the formation engaged once): a change blends; before, it is a step.
    pub engaged: bool,
    pub anyone_flying: bool,
    pub gains: Gains,
    pub graph: FormationGraph,
    /// Bumped by every accepted change of gains or edges.
    pub tuning_version: u64,
    pub cfg: Arc<Config>,
}

/// A formation change, checked.
#[derive(Debug, Clone)]
pub struct PlannedFormation {
    pub offsets: Option<OffsetChange>,
    /// The new graph (edges), carrying the offsets it flies to.
    pub graph: Option<FormationGraph>,
    pub tuning_version: u64,
    pub assignment: Option<Vec<usize>>,
}

/// A gains change, checked.
#[derive(Debug, Clone)]
pub struct PlannedGains {
    pub gains: Gains,
    pub limit_mps2: f64,
    pub report: GainReport,
    pub tuning_version: u64,
    pub plan_version: u64,
}

/// A cancel, checked: the formation's, the reference's, or both.
#[derive(Debug, Clone)]
pub struct PlannedCancel {
    pub formation: Option<OffsetChange>,
    pub reference: Option<ReferenceChange>,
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

/// Refuses a reference the safety guard would take the vehicles out for flying.
pub fn check_reference_speed(cfg: &Config, k: &ReferenceKind) -> Result<(), ServiceError> {
    let limit = cfg.safety.max_speed_mps * REFERENCE_SPEED_SHARE;
    let sup = sup_speed_mps(k);
    if cfg.safety.enabled && sup > limit {
        return Err(ServiceError::new(
            ErrorKind::Unprocessable,
            "reference",
            format!(
                "the reference reaches {sup:.2} m/s, above {limit:.2} m/s ({:.0} % of \
                 safety.max_speed_mps = {} m/s, which the safety guard holds a vehicle for)",
                REFERENCE_SPEED_SHARE * 100.0,
                cfg.safety.max_speed_mps
            ),
        ));
    }
    Ok(())
}

/// The stability of the tuning `gains`/`graph` at the configured rate, naming what changed.
fn check_stability(
    view: &PlanView,
    gains: &Gains,
    graph: &FormationGraph,
    field: &str,
) -> Result<(), ServiceError> {
    let cfg = &view.cfg;
    let changed = Parameter::changed(
        (&view.gains, &view.graph, cfg.observer.as_ref()),
        (gains, graph, cfg.observer.as_ref()),
    );
    if changed.is_empty() {
        return Ok(());
    }
    stability::check_change(
        gains,
        graph,
        &cfg.models(),
        cfg.observer.as_ref(),
        cfg.rate_hz,
        &changed,
    )
    .map(|_| ())
    .map_err(|e| {
        let field = match &e.parameter {
            Parameter::Gain(name) => format!("gains.{name}"),
            Parameter::Edge { a, b } => format!("edges.{a}-{b}"),
            _ => field.to_string(),
        };
        ServiceError::new(ErrorKind::Unprocessable, field, e.to_string())
    })
}

/// A formation change of `spec` starting at law time `t_start_s`.
pub fn plan_formation(
    view: &PlanView,
    spec: &FormationChangeSpec,
    t_start_s: f64,
) -> Result<PlannedFormation, ServiceError> {
    let cfg = &view.cfg;
    let names = view.graph.names().to_vec();
    let graph = match &spec.edges {
        Some(edges) => {
            let named: Vec<(String, String, f64)> = edges
                .iter()
                .map(|e| (e.a.clone(), e.b.clone(), e.k))
                .collect();
            let offsets: Vec<(String, V3)> = names
                .iter()
                .cloned()
                .zip(view.plan.offsets.target().iter().copied())
                .collect();
            let g = FormationGraph::from_named(names.clone(), &offsets, &named)
                .map_err(|e| ServiceError::new(ErrorKind::Unprocessable, "edges", e.to_string()))?;
            check_stability(view, &view.gains, &g, "edges")?;
            Some(g)
        }
        None => None,
    };
    let offsets = match &spec.offsets_m {
        Some(to) => {
            // Before the formation engages law time stands still: a change is a step then.
            let transition = if view.engaged {
                spec.transition_s
            } else {
                Some(0.0)
            };
            Some(
                view.plan
                    .plan_offsets(
                        t_start_s,
                        to.clone(),
                        transition,
                        spec.force || !view.anyone_flying,
                        cfg.min_separation_m,
                    )
                    .map_err(|e| plan_error(e, "transition_s"))?,
            )
        }
        None => None,
    };
    Ok(PlannedFormation {
        offsets,
        graph,
        tuning_version: view.tuning_version,
        assignment: spec.assignment.clone(),
    })
}

/// A reference change starting at law time `t_start_s`.
pub fn plan_reference(
    view: &PlanView,
    req: &ReferenceRequest,
    t_start_s: f64,
) -> Result<ReferenceChange, ServiceError> {
    check_reference_speed(&view.cfg, &req.reference)?;
    view.plan
        .plan_reference(t_start_s, req.reference.clone(), req.transition_s)
        .map_err(|e| plan_error(e, "reference"))
}

/// A cancel of the transitions under way at law time `t_start_s`.
pub fn plan_cancel(
    view: &PlanView,
    req: &CancelRequest,
    t_start_s: f64,
) -> Result<PlannedCancel, ServiceError> {
    let t = t_start_s;
    let mode = req.mode.unwrap_or(CancelMode::Hold);
    let formation_moving = view.plan.offsets.is_moving(t);
    let reference_moving = view.plan.reference.is_blending(t);
    let what = req.what.as_deref().unwrap_or("all");
    let (f, r) = match what {
        "formation" => (true, false),
        "reference" => (false, true),
        "all" => (formation_moving, reference_moving),
        other => {
            return Err(ServiceError::new(
                ErrorKind::BadRequest,
                "what",
                format!("'{other}' is not formation, reference or all"),
            ))
        }
    };
    if !(f || r) {
        return Err(ServiceError::new(
            ErrorKind::Conflict,
            "what",
            "nothing to cancel: neither the formation nor the reference is in a transition",
        ));
    }
    // A reference change is refused while the offsets move, so the formation goes first and
    // the reference is planned against the formation's cancel.
    let formation = if f {
        Some(
            view.plan
                .plan_cancel_formation(t, mode, view.cfg.min_separation_m)
                .map_err(|e| plan_error(e, "what"))?,
        )
    } else {
        None
    };
    let reference = if r {
        if formation.is_some() {
            return Err(ServiceError::new(
                ErrorKind::Conflict,
                "what",
                "the formation and the reference are both in a transition: cancel the formation \
                 first (what = formation), then the reference",
            ));
        }
        Some(
            view.plan
                .plan_cancel_reference(t, mode)
                .map_err(|e| plan_error(e, "what"))?,
        )
    } else {
        None
    };
    Ok(PlannedCancel {
        formation,
        reference,
    })
}

/// A gains change: each gain within its range, condition (26) and bound (16) with the margins,
/// and the discrete-time stability of the law at the configured rate.
pub fn plan_gains(view: &PlanView, patch: &GainsPatch) -> Result<PlannedGains, ServiceError> {
    let cfg = &view.cfg;
    let new = patch.apply(&view.gains);
    new.validate().map_err(|e| {
        let field = match &e {
            crate::law::gains::GainError::NotPositive { name, .. } => format!("gains.{name}"),
            _ => "gains".into(),
        };
        ServiceError::new(ErrorKind::Unprocessable, field, e.to_string())
    })?;
    let limit = accel_limit(&new, cfg.observer.as_ref(), cfg.accel_margin);
    if limit <= 0.0 {
        return Err(ServiceError::new(
            ErrorKind::Unprocessable,
            "gains",
            "condition (26) fails: √3 (kθ1 + kθ2) plus the disturbance compensation leaves no room below g",
        ));
    }
    let report = gain_report_for(&new, cfg);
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
    check_stability(view, &new, &view.graph, "gains")?;
    let mut plan = view.plan.clone();
    plan.set_limit(view.t_law_s, limit)
        .map_err(|e| plan_error(e, "gains"))?;
    Ok(PlannedGains {
        gains: new,
        limit_mps2: limit,
        report,
        tuning_version: view.tuning_version,
        plan_version: view.plan.version(),
    })
}

/// A plan's refusal as the API says it: the field at fault and the HTTP class.
pub fn plan_error(e: PlanError, field: &str) -> ServiceError {
    use crate::law::ReferenceError as R;
    let field = match &e {
        PlanError::TooClose { .. }
        | PlanError::NonFinite { .. }
        | PlanError::OffsetCount { .. } => "offsets_m",
        PlanError::TransitionTooShort { .. }
        | PlanError::BadDuration(_)
        | PlanError::TransitionTooLong { .. }
        | PlanError::Reference(R::BlendTooShort { .. })
        | PlanError::Reference(R::BadDuration(_))
        | PlanError::Reference(R::NoFitFromBlend { .. })
        | PlanError::Reference(R::TooLong { .. }) => "transition_s",
        PlanError::BadMaximum(_) => "max_transition_s",
        _ => field,
    };
    let kind = if e.is_conflict() {
        ErrorKind::Conflict
    } else {
        ErrorKind::Unprocessable
    };
    ServiceError::new(kind, field, e.to_string())
}

/// Whether a refused commit should simply be planned again on a fresh view: the plan changed
/// meanwhile, or the start time passed while the check ran.
pub fn worth_replanning(e: &PlanError) -> bool {
    use crate::law::ReferenceError as R;
    matches!(
        e,
        PlanError::Stale { .. }
            | PlanError::StartPassed { .. }
            | PlanError::Reference(R::Stale { .. })
            | PlanError::Reference(R::StartPassed { .. })
    )
}
