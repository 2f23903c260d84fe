//! What the formation is asked to do over law time: the reference velocity `v_d(t)` and the
//! offsets `δ_j(t)`, with the checks that decide whether a change may start. Pure: no I/O, no
//! clock; the control task owns one [`FlightPlan`] and applies changes at tick boundaries.
//!
//! Every change is planned and then committed. Planning (`plan_*`, `&self`) does all the
//! expensive work, the sampled (26) checks, the duration search and the separation check, on a
//! cheap clone if the caller likes, off the control task; committing (`commit_*`) only swaps the
//! result in, and refuses a change planned on another [`FlightPlan::version`] or whose start
//! time has passed. `request_*` and `cancel_*` do both at once.
//!
//! Layout:
//! - [`offsets`]: `δ_j(t)` fixed or blended, the separation check and the (26) check of a blend.
//! - [`presets`]: square, line, wedge, circle and grid slots.
//! - [`assignment`]: which vehicle takes which slot (least squared displacement).

pub mod assignment;
pub mod offsets;
pub mod presets;

use std::sync::Arc;

use nalgebra::Vector3;

pub use crate::law::reference::CancelMode;
use crate::law::reference::{shortest_fitting_from, PlannedBlend, MIN_CANCEL_S};
use crate::law::{Plan, RefSample, ReferenceError, ReferenceGenerator, ReferenceKind};
use offsets::{
    closest_approach, closest_approach_sampled, fraction_of_progress, min_duration_s,
    replan_candidate, ClosestApproach, OffsetProgram,
};

type V3 = Vector3<f64>;

/// The resolution at which the plan stores offsets it is given, m: a nanometre, far below any
/// formation error, and coarse enough that `3.0` stays `3.0` after a centroid is added and
/// taken away.
pub const OFFSET_RESOLUTION_M: f64 = 1e-9;

/// `x` rounded to whole [`OFFSET_RESOLUTION_M`]: the double nearest to `k · 10⁻⁹` for an
/// integer `k`, so it prints with at most nine decimals; never `-0`.
pub fn round_offset_m(x: f64) -> f64 {
    (x * 1e9).round() / 1e9 + 0.0
}

/// [`round_offset_m`] on every coordinate.
pub fn round_offsets(v: &V3) -> V3 {
    v.map(round_offset_m)
}

/// How much closer than `min_separation_m` a pair may plan to come before it is refused:
/// twice the rounding of the offsets, so that rounding alone never decides.
const SEPARATION_SLACK_M: f64 = 2.0 * OFFSET_RESOLUTION_M;

/// A preset's slots for vehicles now at `current`: centred on their centroid, `spacing_m`
/// apart (default: the current smallest pair distance), each vehicle given the slot that
/// minimises the sum of squared displacements. Returns the offsets in vehicle order, rounded
/// to [`OFFSET_RESOLUTION_M`], and each vehicle's slot.
pub fn preset_offsets(
    preset: presets::Preset,
    current: &[V3],
    spacing_m: Option<f64>,
) -> (Vec<V3>, Vec<usize>) {
    let spacing = spacing_m.unwrap_or_else(|| presets::min_pair_distance(current).unwrap_or(1.0));
    let centre = current.iter().fold(V3::zeros(), |a, x| a + x) / current.len().max(1) as f64;
    let slots: Vec<V3> = preset
        .slots(current.len(), spacing)
        .into_iter()
        .map(|s| s + centre)
        .collect();
    let a = assignment::min_squared_displacement(current, &slots);
    (a.iter().map(|&s| round_offsets(&slots[s])).collect(), a)
}

/// `x` as a person reads it back: plain below a million, else in exponent form (1e300, not 301
/// digits).
fn readable(x: f64) -> String {
    if x.is_finite() && x.abs() < 1e6 {
        format!("{x}")
    } else {
        format!("{x:e}")
    }
}

/// Why a change of the plan is refused. Nothing changes on a refusal.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PlanError {
    #[error("a formation transition is under way until t_law = {until_s:.2} s; try again then")]
    FormationMoving { until_s: f64 },
    #[error(
        "a step change of the offsets (transition_s = 0) is allowed only while no vehicle is in \
         the law, or with \"force\": true"
    )]
    StepWhileFlying,
    #[error("transition_s = {0} must be finite and >= 0")]
    BadDuration(f64),
    #[error(
        "transition_s = {} s is longer than the longest transition allowed, max_transition_s = \
         {max_s} s",
        readable(*requested_s)
    )]
    TransitionTooLong { requested_s: f64, max_s: f64 },
    #[error(
        "max_transition_s = {0} must be finite and in (0, {max}] s",
        max = crate::law::reference::LONGEST_MAX_TRANSITION_S
    )]
    BadMaximum(f64),
    #[error(
        "vehicles {a} and {b} would come within {distance_m:.3} m of each other (at t_law = \
         {at_s:.2} s), closer than min_separation_m = {min_m} m"
    )]
    TooClose {
        a: String,
        b: String,
        distance_m: f64,
        at_s: f64,
        min_m: f64,
    },
    #[error(
        "a {requested_s:.3} s transition is too short: sup‖v̇_d + δ̈_j‖ would exceed the {limit_mps2:.4} \
         m/s² that condition (26) leaves; the shortest acceptable is {minimum_s:.3} s"
    )]
    TransitionTooShort {
        requested_s: f64,
        minimum_s: f64,
        limit_mps2: f64,
    },
    #[error(
        "no transition shorter than {0:.0} s keeps condition (26) for this change with the current \
         reference"
    )]
    Unreachable(f64),
    #[error("offset of vehicle {vehicle} must be finite and within ±{max} m", max = crate::law::graph::MAX_OFFSET_M)]
    NonFinite { vehicle: String },
    #[error("{got} offsets given for {expected} vehicles: one per vehicle")]
    OffsetCount { expected: usize, got: usize },
    #[error("no {what} transition is under way: nothing to cancel")]
    NothingToCancel { what: &'static str },
    #[error(
        "the change was planned on version {planned_on} of the plan, which is now at {version}: \
         plan it again"
    )]
    Stale { planned_on: u64, version: u64 },
    #[error(
        "the change was to start at t_law = {t_start_s:.3} s, already passed (t_law = \
         {t_now_s:.3} s): plan it again"
    )]
    StartPassed { t_start_s: f64, t_now_s: f64 },
    #[error("a change committed earlier starts at t_law = {starts_s:.3} s; try again then")]
    Pending { starts_s: f64 },
    #[error(transparent)]
    Reference(#[from] ReferenceError),
}

impl PlanError {
    /// True when the request conflicts with the plan's state (it may succeed later), rather than
    /// being invalid in itself.
    pub fn is_conflict(&self) -> bool {
        matches!(
            self,
            PlanError::FormationMoving { .. }
                | PlanError::StepWhileFlying
                | PlanError::NothingToCancel { .. }
                | PlanError::Stale { .. }
                | PlanError::StartPassed { .. }
                | PlanError::Pending { .. }
                | PlanError::Reference(
                    ReferenceError::BlendInProgress { .. }
                        | ReferenceError::NothingToCancel
                        | ReferenceError::Stale { .. }
                        | ReferenceError::StartPassed { .. }
                        | ReferenceError::Pending { .. }
                )
        )
    }
}

/// The outcome of an accepted formation change or cancel.
#[derive(Debug, Clone, PartialEq)]
pub struct FormationChange {
    /// 0 for a step, and when nothing changes.
    pub transition_s: f64,
    pub min_transition_s: f64,
    pub min_pair_distance_m: Option<f64>,
    pub closest_pair: Option<(usize, usize)>,
    /// The offsets asked for equal those held (to [`OFFSET_RESOLUTION_M`]): nothing starts, the
    /// version does not change, and the answer says so.
    pub unchanged: bool,
    /// The offsets held once the transition has ended, in vehicle order.
    pub offsets_m: Vec<V3>,
    /// `Some` for a cancel.
    pub cancel: Option<CancelMode>,
}

/// A formation change planned by [`FlightPlan::plan_offsets`] or
/// [`FlightPlan::plan_cancel_formation`], applied by [`FlightPlan::commit_offsets`].
#[derive(Debug, Clone, PartialEq)]
pub struct OffsetChange {
    planned_on: u64,
    /// Law time the change starts, s.
    pub t_start_s: f64,
    program: Option<OffsetProgram>,
    pub outcome: FormationChange,
}

/// The outcome of an accepted reference change or cancel.
#[derive(Debug, Clone, PartialEq)]
pub struct ReferenceOutcome {
    /// The reference held once the blend has ended (for a `Hold` cancel, the constant
    /// `v_d(t_start)`).
    pub target: ReferenceKind,
    pub t_start_s: f64,
    pub transition_s: f64,
    pub min_transition_s: f64,
    /// True when it starts from the sampled state of a blend under way.
    pub from_blend: bool,
    /// `Some` for a cancel.
    pub cancel: Option<CancelMode>,
}

/// A reference change planned by [`FlightPlan::plan_reference`] or
/// [`FlightPlan::plan_cancel_reference`], applied by [`FlightPlan::commit_reference`].
#[derive(Debug, Clone, PartialEq)]
pub struct ReferenceChange {
    planned_on: u64,
    blend: PlannedBlend,
    pub outcome: ReferenceOutcome,
}

impl ReferenceChange {
    fn new(planned_on: u64, blend: PlannedBlend, cancel: Option<CancelMode>) -> Self {
        let outcome = ReferenceOutcome {
            target: blend.target.clone(),
            t_start_s: blend.t_start_s,
            transition_s: blend.duration_s,
            min_transition_s: blend.min_duration_s,
            from_blend: blend.from_blend,
            cancel,
        };
        Self {
            planned_on,
            blend,
            outcome,
        }
    }
}

/// The reference and the offsets, sampled by the law at every stage of every step. Cheap to
/// clone (the names are shared, the programs hold a few vectors per vehicle). Change it through
/// its methods: they keep [`Self::version`].
#[derive(Debug, Clone)]
pub struct FlightPlan {
    pub reference: ReferenceGenerator,
    pub offsets: OffsetProgram,
    names: Arc<[String]>,
    version: u64,
}

impl FlightPlan {
    /// `limit_mps2` is the largest `sup ‖v̇_d + δ̈_j‖` allowed (condition (26) less the margin
    /// and the disturbance compensation's share). The initial offsets are kept as given; the
    /// longest transition is `reference::DEFAULT_MAX_TRANSITION_S` until
    /// [`Self::set_max_transition_s`].
    pub fn new(
        reference: ReferenceKind,
        limit_mps2: f64,
        names: Vec<String>,
        offsets: Vec<V3>,
    ) -> Result<Self, PlanError> {
        Ok(Self {
            reference: ReferenceGenerator::new(reference, limit_mps2)?,
            offsets: OffsetProgram::fixed(offsets),
            names: names.into(),
            version: 0,
        })
    }

    pub fn limit_mps2(&self) -> f64 {
        self.reference.limit_mps2()
    }

    /// Bumped by every commit that changes something and by every change of the limits.
    pub fn version(&self) -> u64 {
        self.version
    }

    pub fn names(&self) -> &[String] {
        &self.names
    }

    /// The longest transition accepted for the offsets and the reference, s.
    pub fn max_transition_s(&self) -> f64 {
        self.reference.max_duration_s()
    }

    /// Sets the longest transition accepted (finite, in `(0, 3600]` s; default 600 s).
    pub fn set_max_transition_s(&mut self, max_s: f64) -> Result<(), PlanError> {
        self.reference
            .set_max_duration_s(max_s)
            .map_err(|_| PlanError::BadMaximum(max_s))?;
        self.version += 1;
        Ok(())
    }

    /// Ends the transitions under way (or committed to start) at `t_s` on their targets, for
    /// when no vehicle is in the law: law time stands still then, so they would never end and
    /// every later change would be refused as one under way. Returns which ended (reference,
    /// formation).
    pub fn finish_transitions(&mut self, t_s: f64) -> (bool, bool) {
        let reference = self.reference.is_blending(t_s);
        let formation = self.offsets.is_moving(t_s) || self.offsets.pending_at(t_s).is_some();
        if reference {
            self.reference.finish();
        }
        if formation {
            self.offsets.finish();
        }
        if reference || formation {
            self.version += 1;
        }
        (reference, formation)
    }

    /// Drops blends that ended before `t_s` (the plan from `t_s` on is unchanged, and so is the
    /// version).
    pub fn prune(&mut self, t_s: f64) {
        self.reference.prune(t_s);
        self.offsets.prune(t_s);
    }

    /// Vehicle `j`'s own reference `v_d + δ̇_j` (and derivatives) at `t_s`.
    pub fn vehicle_reference(&self, j: usize, t_s: f64) -> RefSample {
        let r = self.reference.sample(t_s);
        if self.offsets.fixed_at(t_s).is_some() {
            return r;
        }
        let o = self.offsets.sample(j, t_s);
        RefSample {
            v: r.v + o.d1,
            v_dot: r.v_dot + o.d2,
            v_ddot: r.v_ddot + o.d3,
            v_dddot: r.v_dddot + o.d4,
        }
    }

    /// Plans a blend of the reference to `kind` from `t_start_s` ([`ReferenceGenerator::plan_request`]);
    /// refused while the offsets move (the blend's (26) check could not account for both at
    /// once without being loose) and when `duration_s` exceeds the maximum.
    pub fn plan_reference(
        &self,
        t_start_s: f64,
        kind: ReferenceKind,
        duration_s: Option<f64>,
    ) -> Result<ReferenceChange, PlanError> {
        if let Some((t0, d)) = self.offsets.transition(t_start_s) {
            return Err(PlanError::FormationMoving { until_s: t0 + d });
        }
        if let Some(d) = duration_s {
            self.check_not_too_long(d)?;
        }
        let blend = self
            .reference
            .plan_request(t_start_s, kind, duration_s)
            .map_err(plan_error_of)?;
        Ok(ReferenceChange::new(self.version, blend, None))
    }

    /// Plans the cancel of the reference blend under way at `t_start_s`
    /// ([`ReferenceGenerator::plan_cancel`]: `Hold` to the constant `v_d(t_start)`, `Revert` to
    /// the reference held before; the shortest blend from the sampled state that keeps (26),
    /// at least 1 s when that keeps it too). Refused while the offsets move, as every reference
    /// change is: cancel the formation's transition first.
    pub fn plan_cancel_reference(
        &self,
        t_start_s: f64,
        mode: CancelMode,
    ) -> Result<ReferenceChange, PlanError> {
        if let Some((t0, d)) = self.offsets.transition(t_start_s) {
            return Err(PlanError::FormationMoving { until_s: t0 + d });
        }
        let blend = self
            .reference
            .plan_cancel(t_start_s, mode)
            .map_err(plan_error_of)?;
        Ok(ReferenceChange::new(self.version, blend, Some(mode)))
    }

    /// Applies a planned reference change at `t_now_s` (a tick boundary at or before its start).
    pub fn commit_reference(
        &mut self,
        t_now_s: f64,
        change: ReferenceChange,
    ) -> Result<ReferenceOutcome, PlanError> {
        self.check_commit(change.planned_on, change.outcome.t_start_s, t_now_s)?;
        self.reference
            .commit(t_now_s, change.blend)
            .map_err(plan_error_of)?;
        self.version += 1;
        Ok(change.outcome)
    }

    /// Blends the reference to `kind` from `t_s`: [`Self::plan_reference`] and
    /// [`Self::commit_reference`] at `t_s`. Returns the duration.
    pub fn request_reference(
        &mut self,
        t_s: f64,
        kind: ReferenceKind,
        duration_s: Option<f64>,
    ) -> Result<f64, PlanError> {
        let change = self.plan_reference(t_s, kind, duration_s)?;
        Ok(self.commit_reference(t_s, change)?.transition_s)
    }

    /// Cancels the reference blend under way at `t_s`: [`Self::plan_cancel_reference`] and
    /// [`Self::commit_reference`] at `t_s`.
    pub fn cancel_reference(
        &mut self,
        t_s: f64,
        mode: CancelMode,
    ) -> Result<ReferenceOutcome, PlanError> {
        let change = self.plan_cancel_reference(t_s, mode)?;
        self.commit_reference(t_s, change)
    }

    /// Plans moving the offsets to `to` from `t_start_s` over `transition_s` (default: the
    /// shortest that keeps (26) plus 10 %, rounded up to whole seconds, at least 1 s, at most
    /// the maximum); `step_allowed` permits `transition_s = 0`. The targets are rounded to
    /// [`OFFSET_RESOLUTION_M`]; when they equal the offsets held, the outcome is `unchanged`
    /// and nothing will start.
    pub fn plan_offsets(
        &self,
        t_start_s: f64,
        to: Vec<V3>,
        transition_s: Option<f64>,
        step_allowed: bool,
        min_separation_m: f64,
    ) -> Result<OffsetChange, PlanError> {
        self.check_offsets_not_pending(t_start_s)?;
        if let Some((t0, d)) = self.offsets.transition(t_start_s) {
            return Err(PlanError::FormationMoving { until_s: t0 + d });
        }
        if to.len() != self.offsets.len() {
            return Err(PlanError::OffsetCount {
                expected: self.offsets.len(),
                got: to.len(),
            });
        }
        let ok = |x: &f64| x.is_finite() && x.abs() <= crate::law::graph::MAX_OFFSET_M;
        if let Some(j) = to.iter().position(|d| !d.iter().all(ok)) {
            return Err(PlanError::NonFinite {
                vehicle: self.names[j].clone(),
            });
        }
        let to: Vec<V3> = to.iter().map(round_offsets).collect();
        if let Some(d) = transition_s {
            if !(d.is_finite() && d >= 0.0) {
                return Err(PlanError::BadDuration(d));
            }
            self.check_not_too_long(d)?;
        }
        let from = self.offsets.current(t_start_s);
        let same = from
            .iter()
            .zip(&to)
            .all(|(a, b)| (a - b).amax() <= OFFSET_RESOLUTION_M);
        if same {
            let closest = closest_approach(&from, &from);
            return Ok(OffsetChange {
                planned_on: self.version,
                t_start_s,
                program: None,
                outcome: FormationChange {
                    transition_s: 0.0,
                    min_transition_s: 0.0,
                    min_pair_distance_m: closest.map(|c| c.distance_m),
                    closest_pair: closest.map(|c| (c.a, c.b)),
                    unchanged: true,
                    offsets_m: from,
                    cancel: None,
                },
            });
        }
        if transition_s == Some(0.0) && !step_allowed {
            return Err(PlanError::StepWhileFlying);
        }
        let (limit, max_s) = (self.limit_mps2(), self.max_transition_s());
        let min_s = min_duration_s(&self.reference, t_start_s, &from, &to, limit, max_s)
            .ok_or(PlanError::Unreachable(max_s))?;
        let d = match transition_s {
            Some(d) if d > 0.0 && d < min_s => {
                if offsets::peak_accel(&self.reference, t_start_s, &from, &to, d) > limit {
                    return Err(PlanError::TransitionTooShort {
                        requested_s: d,
                        minimum_s: min_s,
                        limit_mps2: limit,
                    });
                }
                d
            }
            Some(d) => d,
            None => (min_s * 1.1).max(1.0).ceil().min(max_s),
        };
        // A step jumps from the old offsets to the new: only the end points matter then.
        let closest = if d == 0.0 {
            closest_approach(&to, &to)
        } else {
            closest_approach(&from, &to)
        };
        let at_s = |c: &ClosestApproach| t_start_s + fraction_of_progress(c.at_fraction) * d;
        self.check_separation(closest.as_ref(), min_separation_m, at_s)?;
        Ok(OffsetChange {
            planned_on: self.version,
            t_start_s,
            program: Some(self.offsets.planned_smooth(t_start_s, to.clone(), d)),
            outcome: FormationChange {
                transition_s: d,
                min_transition_s: min_s,
                min_pair_distance_m: closest.map(|c| c.distance_m),
                closest_pair: closest.map(|c| (c.a, c.b)),
                unchanged: false,
                offsets_m: to,
                cancel: None,
            },
        })
    }

    /// Plans the cancel of the formation transition under way at `t_start_s`: `Hold` comes to
    /// rest at the offsets of `t_start_s` (rounded), `Revert` goes back to the offsets held
    /// before the transition began. Either blends from the sampled offsets and their three
    /// derivatives (C³), by the shortest duration that keeps (26) for every vehicle, lengthened
    /// to 1 s when that keeps it too; the separation check covers the path it takes (which,
    /// starting with the transition's rates, is no straight line). Refused with
    /// `NothingToCancel` when the offsets are not moving.
    pub fn plan_cancel_formation(
        &self,
        t_start_s: f64,
        mode: CancelMode,
        min_separation_m: f64,
    ) -> Result<OffsetChange, PlanError> {
        self.check_offsets_not_pending(t_start_s)?;
        let Some((t0, d_old)) = self.offsets.transition(t_start_s) else {
            return Err(PlanError::NothingToCancel { what: "formation" });
        };
        let to: Vec<V3> = match mode {
            CancelMode::Hold => self
                .offsets
                .current(t_start_s)
                .iter()
                .map(round_offsets)
                .collect(),
            CancelMode::Revert => self.offsets.held_before().to_vec(),
        };
        let remaining_s = t0 + d_old - t_start_s;
        // Hold: the value lives over the whole cancel, so that it cancels the smoothstep back
        // and only the rates move; Revert: the rest of the transition dies out on its own
        // schedule while the smoothstep takes the offsets back.
        let value_life = |d: f64| match mode {
            CancelMode::Hold => d,
            CancelMode::Revert => remaining_s.min(d),
        };
        let (limit, max_s) = (self.limit_mps2(), self.max_transition_s());
        let trial = |d: f64| {
            replan_candidate(
                &self.reference,
                &self.offsets,
                t_start_s,
                &to,
                d,
                value_life(d),
                limit,
            )
        };
        let fits = |d: f64| trial(d).1 <= limit;
        let min_s = shortest_fitting_from(&fits, MIN_CANCEL_S, max_s)
            .ok_or(PlanError::Unreachable(max_s))?;
        let d = if min_s < MIN_CANCEL_S && fits(MIN_CANCEL_S) {
            MIN_CANCEL_S
        } else {
            min_s
        };
        let (program, _) = trial(d);
        let closest = closest_approach_sampled(&program);
        let at_s = |c: &ClosestApproach| t_start_s + c.at_fraction * d;
        self.check_separation(closest.as_ref(), min_separation_m, at_s)?;
        Ok(OffsetChange {
            planned_on: self.version,
            t_start_s,
            program: Some(program),
            outcome: FormationChange {
                transition_s: d,
                min_transition_s: min_s,
                min_pair_distance_m: closest.map(|c| c.distance_m),
                closest_pair: closest.map(|c| (c.a, c.b)),
                unchanged: false,
                offsets_m: to,
                cancel: Some(mode),
            },
        })
    }

    /// Applies a planned formation change at `t_now_s` (a tick boundary at or before its start);
    /// an `unchanged` one changes nothing.
    pub fn commit_offsets(
        &mut self,
        t_now_s: f64,
        change: OffsetChange,
    ) -> Result<FormationChange, PlanError> {
        self.check_commit(change.planned_on, change.t_start_s, t_now_s)?;
        if let Some(program) = change.program {
            self.check_offsets_not_pending(t_now_s)?;
            self.offsets.commit(t_now_s, program);
            self.version += 1;
        }
        Ok(change.outcome)
    }

    /// Starts moving the offsets to `to` at `t_s`: [`Self::plan_offsets`] and
    /// [`Self::commit_offsets`] at `t_s`.
    pub fn request_offsets(
        &mut self,
        t_s: f64,
        to: Vec<V3>,
        transition_s: Option<f64>,
        step_allowed: bool,
        min_separation_m: f64,
    ) -> Result<FormationChange, PlanError> {
        let change = self.plan_offsets(t_s, to, transition_s, step_allowed, min_separation_m)?;
        self.commit_offsets(t_s, change)
    }

    /// Cancels the formation transition under way at `t_s`: [`Self::plan_cancel_formation`]
    /// and [`Self::commit_offsets`] at `t_s`.
    pub fn cancel_formation(
        &mut self,
        t_s: f64,
        mode: CancelMode,
        min_separation_m: f64,
    ) -> Result<FormationChange, PlanError> {
        let change = self.plan_cancel_formation(t_s, mode, min_separation_m)?;
        self.commit_offsets(t_s, change)
    }

    /// Changes the (26) limit (new gains or margin): refused while anything moves, or when the
    /// reference held would no longer keep it.
    pub fn set_limit(&mut self, t_s: f64, limit_mps2: f64) -> Result<(), PlanError> {
        if let Some((t0, d)) = self.offsets.transition(t_s) {
            return Err(PlanError::FormationMoving { until_s: t0 + d });
        }
        self.reference.set_limit_mps2(t_s, limit_mps2)?;
        self.version += 1;
        Ok(())
    }

    fn check_not_too_long(&self, d: f64) -> Result<(), PlanError> {
        let max_s = self.max_transition_s();
        if d.is_finite() && d > max_s {
            return Err(PlanError::TransitionTooLong {
                requested_s: d,
                max_s,
            });
        }
        Ok(())
    }

    fn check_offsets_not_pending(&self, t_s: f64) -> Result<(), PlanError> {
        match self.offsets.pending_at(t_s) {
            Some(starts_s) => Err(PlanError::Pending { starts_s }),
            None => Ok(()),
        }
    }

    fn check_commit(&self, planned_on: u64, t_start_s: f64, t_now_s: f64) -> Result<(), PlanError> {
        if planned_on != self.version {
            return Err(PlanError::Stale {
                planned_on,
                version: self.version,
            });
        }
        if t_now_s > t_start_s {
            return Err(PlanError::StartPassed { t_start_s, t_now_s });
        }
        Ok(())
    }

    fn check_separation(
        &self,
        closest: Option<&ClosestApproach>,
        min_separation_m: f64,
        at_s: impl Fn(&ClosestApproach) -> f64,
    ) -> Result<(), PlanError> {
        match closest {
            Some(c) if c.distance_m < min_separation_m - SEPARATION_SLACK_M => {
                Err(PlanError::TooClose {
                    a: self.names[c.a].clone(),
                    b: self.names[c.b].clone(),
                    distance_m: c.distance_m,
                    at_s: at_s(c),
                    min_m: min_separation_m,
                })
            }
            _ => Ok(()),
        }
    }
}

/// The reference's refusals that concern the plan as a whole, as the plan's own.
fn plan_error_of(e: ReferenceError) -> PlanError {
    match e {
        ReferenceError::NothingToCancel => PlanError::NothingToCancel { what: "reference" },
        ReferenceError::Pending { starts_s } => PlanError::Pending { starts_s },
        ReferenceError::TooLong { requested_s, max_s } => {
            PlanError::TransitionTooLong { requested_s, max_s }
        }
        e => PlanError::Reference(e),
    }
}

impl Plan for FlightPlan {
    #[inline]
    fn sample_into(&self, t_s: f64, refs: &mut [RefSample], offsets: &mut [V3]) {
        let r = self.reference.sample(t_s);
        if let Some(fixed) = self.offsets.fixed_at(t_s) {
            refs.fill(r);
            offsets.copy_from_slice(fixed);
            return;
        }
        for (j, (rj, oj)) in refs.iter_mut().zip(offsets.iter_mut()).enumerate() {
            let o = self.offsets.sample(j, t_s);
            *oj = o.d;
            *rj = RefSample {
                v: r.v + o.d1,
                v_dot: r.v_dot + o.d2,
                v_ddot: r.v_ddot + o.d3,
                v_dddot: r.v_dddot + o.d4,
            };
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn plan() -> FlightPlan {
        FlightPlan::new(
            ReferenceKind::Hold,
            2.5,
            (1..=4).map(|i| format!("uav{i}")).collect(),
            vec![
                V3::new(2.0, 2.0, 0.0),
                V3::new(-2.0, 2.0, 0.0),
                V3::new(-2.0, -2.0, 0.0),
                V3::new(2.0, -2.0, 0.0),
            ],
        )
        .unwrap()
    }

    /// The line preset, assigned to the square's vehicles.
    fn line() -> Vec<V3> {
        let slots = presets::Preset::Line.slots(4, 3.0);
        let a = assignment::min_squared_displacement(plan().offsets.target(), &slots);
        a.iter().map(|&s| slots[s]).collect()
    }

    #[test]
    fn a_formation_change_feeds_every_vehicle_its_own_reference() {
        let mut p = plan();
        let c = p.request_offsets(5.0, line(), None, false, 1.0).unwrap();
        assert!(c.transition_s >= c.min_transition_s && c.transition_s >= 1.0);
        let t = 5.0 + 0.4 * c.transition_s;
        let mut refs = vec![RefSample::default(); 4];
        let mut offs = vec![V3::zeros(); 4];
        p.sample_into(t, &mut refs, &mut offs);
        for j in 0..4 {
            let o = p.offsets.sample(j, t);
            assert_eq!(refs[j].v, o.d1, "v_dj = v_d + δ̇_j with v_d = 0");
            assert_eq!(offs[j], o.d);
            assert!(refs[j].v_dot.norm() <= 2.5);
        }
        // A second change while the first runs is refused with 409 semantics, state unchanged.
        let before = p.offsets.clone();
        let e = p.request_offsets(t, line(), None, false, 1.0).unwrap_err();
        assert!(e.is_conflict(), "{e}");
        assert_eq!(p.offsets, before);
        // So is a change of reference.
        assert!(p
            .request_reference(t, ReferenceKind::PaperSinusoid, None)
            .unwrap_err()
            .is_conflict());
    }

    #[test]
    fn refusals_name_the_reason_and_change_nothing() {
        let mut p = plan();
        let before = p.offsets.clone();
        let e = p
            .request_offsets(0.0, line(), Some(0.1), false, 1.0)
            .unwrap_err();
        assert!(matches!(e, PlanError::TransitionTooShort { minimum_s, .. } if minimum_s > 0.1));
        assert!(e.to_string().contains("shortest acceptable"), "{e}");
        assert!(p
            .request_offsets(0.0, line(), Some(0.0), false, 1.0)
            .unwrap_err()
            .is_conflict());
        // Swapping two neighbours through each other passes closer than 1 m.
        let mut swapped = p.offsets.target().to_vec();
        swapped.swap(0, 1);
        let e = p
            .request_offsets(0.0, swapped, None, false, 1.0)
            .unwrap_err();
        assert!(
            matches!(&e, PlanError::TooClose { a, b, .. } if a == "uav1" && b == "uav2"),
            "{e}"
        );
        let mut nan = line();
        nan[2].x = f64::NAN;
        assert!(matches!(
            p.request_offsets(0.0, nan, None, false, 1.0),
            Err(PlanError::NonFinite { .. })
        ));
        assert_eq!(p.offsets, before);
        // A step on the ground is fine.
        p.request_offsets(0.0, line(), Some(0.0), true, 1.0)
            .unwrap();
        assert_eq!(p.offsets.target(), &line()[..]);
        assert!(!p.offsets.is_moving(0.0));
    }

    fn two_vehicles(a: V3, b: V3) -> FlightPlan {
        FlightPlan::new(
            ReferenceKind::Hold,
            2.5,
            vec!["uav1".into(), "uav2".into()],
            vec![a, b],
        )
        .unwrap()
    }

    /// Value and first three derivatives of every offset agree to `tol` at `t` in two plans.
    fn same_offsets(p: &FlightPlan, q: &FlightPlan, t: f64, tol: f64) -> bool {
        (0..p.offsets.len()).all(|j| {
            let (a, b) = (p.offsets.sample(j, t), q.offsets.sample(j, t));
            [(a.d, b.d), (a.d1, b.d1), (a.d2, b.d2), (a.d3, b.d3)]
                .iter()
                .all(|(x, y)| (x - y).norm() <= tol)
        })
    }

    /// `max_j ‖v̇_d + δ̈_j‖` over `[t0, t1]` on 20 001 instants, denser than the checks sample.
    fn dense_peak(p: &FlightPlan, t0: f64, t1: f64) -> f64 {
        (0..=20_000)
            .flat_map(|i| {
                let t = t0 + (t1 - t0) * i as f64 / 20_000.0;
                (0..p.offsets.len()).map(move |j| p.vehicle_reference(j, t).v_dot.norm())
            })
            .fold(0.0, f64::max)
    }

    /// Fails on the old code: `transition_s` had no upper bound, so `1e300` was accepted for
    /// the offsets and the reference alike, and every later change got 409 for ever.
    #[test]
    fn a_transition_longer_than_the_maximum_is_refused_naming_it() {
        let mut p = plan();
        let before = p.offsets.clone();
        let e = p
            .request_offsets(0.0, line(), Some(1e300), false, 1.0)
            .unwrap_err();
        assert_eq!(
            e,
            PlanError::TransitionTooLong {
                requested_s: 1e300,
                max_s: 600.0
            }
        );
        assert!(
            e.to_string().contains("600") && e.to_string().contains("max_transition_s"),
            "{e}"
        );
        let e = p
            .request_reference(0.0, ReferenceKind::PaperSinusoid, Some(1e300))
            .unwrap_err();
        assert!(matches!(e, PlanError::TransitionTooLong { max_s, .. } if max_s == 600.0));
        assert_eq!(p.offsets, before);
        assert!(!p.reference.is_blending(0.0));
        // The maximum itself is accepted; a smaller one can be configured, a silly one not.
        let mut q = plan();
        assert_eq!(
            q.request_offsets(0.0, line(), Some(600.0), false, 1.0)
                .unwrap()
                .transition_s,
            600.0
        );
        for bad in [0.0, -1.0, f64::NAN, f64::INFINITY, 3600.5] {
            assert!(matches!(
                p.set_max_transition_s(bad),
                Err(PlanError::BadMaximum(_))
            ));
        }
        p.set_max_transition_s(30.0).unwrap();
        assert!(matches!(
            p.request_offsets(0.0, line(), Some(31.0), false, 1.0),
            Err(PlanError::TransitionTooLong { max_s, .. }) if max_s == 30.0
        ));
        // A change that needs longer than the maximum is unreachable, naming the maximum.
        p.set_max_transition_s(1.0).unwrap();
        assert_eq!(
            p.request_offsets(0.0, line(), None, false, 1.0),
            Err(PlanError::Unreachable(1.0))
        );
    }

    #[test]
    fn a_formation_transition_can_be_reverted_or_held_from_its_sampled_state() {
        let limit = 2.5;
        let square = plan().offsets.target().to_vec();
        // The longest transition there is, cancelled a third of the way through.
        let mut p = plan();
        p.request_offsets(0.0, line(), Some(600.0), false, 1.0)
            .unwrap();
        let t = 200.0;
        let before = p.clone();
        let c = p.cancel_formation(t, CancelMode::Revert, 1.0).unwrap();
        assert_eq!(c.cancel, Some(CancelMode::Revert));
        assert_eq!(c.offsets_m, square);
        assert_eq!(p.offsets.target(), &square[..]);
        assert!(c.transition_s >= c.min_transition_s && c.transition_s >= 1.0);
        assert!(c.transition_s < 600.0 - t, "{c:?}");
        assert!(same_offsets(&p, &before, t, 1e-12), "C³ at the cancel");
        let end = t + c.transition_s;
        let peak = dense_peak(&p, t, end);
        eprintln!(
            "revert at {t} s of 600: {:.3} s (minimum {:.3} s), peak ‖v̇_d + δ̈_j‖ {peak:.4} m/s²",
            c.transition_s, c.min_transition_s
        );
        assert!(peak <= limit * 1.001, "(26) over the cancel");
        assert!((0..4).all(|j| {
            let (l, r) = (
                p.offsets.sample(j, end - 1e-9),
                p.offsets.sample(j, end + 1e-9),
            );
            (l.d - r.d).norm() < 1e-9 && l.d1.norm() < 1e-6 && l.d2.norm() < 1e-4
        }));
        assert!(!p.offsets.is_moving(end));
        assert_eq!(p.offsets.current(end + 1.0), square);
        p.prune(end);
        assert!(p.request_offsets(end, line(), None, false, 1.0).is_ok());

        // Hold: the offsets come to rest where they were at the cancel.
        let mut p = plan();
        let d = p
            .request_offsets(0.0, line(), None, false, 1.0)
            .unwrap()
            .transition_s;
        let t = 0.4 * d;
        let at_cancel: Vec<V3> = p.offsets.current(t).iter().map(round_offsets).collect();
        let before = p.clone();
        let c = p.cancel_formation(t, CancelMode::Hold, 1.0).unwrap();
        assert_eq!(c.offsets_m, at_cancel);
        assert!(same_offsets(&p, &before, t, 1e-12));
        let end = t + c.transition_s;
        let peak = dense_peak(&p, t, end);
        eprintln!(
            "hold at {t:.2} s of {d} s: {:.3} s (minimum {:.3} s), peak {peak:.4} m/s²",
            c.transition_s, c.min_transition_s
        );
        assert!(peak <= limit * 1.001);
        assert_eq!(p.offsets.current(end), at_cancel);
        // Nothing moves any more: nothing to cancel, with 409 semantics.
        let e = p.cancel_formation(end, CancelMode::Hold, 1.0).unwrap_err();
        assert_eq!(e, PlanError::NothingToCancel { what: "formation" });
        assert!(
            e.is_conflict() && e.to_string().contains("nothing to cancel"),
            "{e}"
        );
        let e = p.cancel_reference(end, CancelMode::Revert).unwrap_err();
        assert_eq!(e, PlanError::NothingToCancel { what: "reference" });
    }

    #[test]
    fn a_reference_blend_can_be_cancelled_but_not_while_the_offsets_move() {
        let mut p = plan();
        p.request_reference(0.0, ReferenceKind::PaperSinusoid, Some(600.0))
            .unwrap();
        let c = p.cancel_reference(100.0, CancelMode::Revert).unwrap();
        assert_eq!(c.target, ReferenceKind::Hold);
        assert!(c.from_blend && c.cancel == Some(CancelMode::Revert));
        let end = 100.0 + c.transition_s;
        assert_eq!(p.reference.sample(end + 1.0).v, V3::zeros());
        // While the offsets move a reference cancel is refused, as every reference change is.
        let mut p = plan();
        p.request_reference(0.0, ReferenceKind::PaperSinusoid, Some(600.0))
            .unwrap();
        p.request_offsets(1.0, line(), None, false, 1.0).unwrap();
        assert!(matches!(
            p.cancel_reference(2.0, CancelMode::Hold),
            Err(PlanError::FormationMoving { .. })
        ));
    }

    #[test]
    fn the_separation_check_covers_the_path_a_cancel_takes() {
        // uav1 runs at uav2 and is held half-way: starting with its speed, it passes beyond
        // where it was held and comes back, so the closest approach is on neither end.
        let (a, b) = (V3::new(0.0, -6.0, 0.0), V3::zeros());
        let mut p = two_vehicles(a, b);
        p.request_offsets(0.0, vec![V3::new(0.0, -1.5, 0.0), b], Some(4.0), false, 1.0)
            .unwrap();
        let t = 2.0;
        let held_gap = (p.offsets.current(t)[0] - b).norm();
        let c = p.plan_cancel_formation(t, CancelMode::Hold, 0.0).unwrap();
        let closest = c.outcome.min_pair_distance_m.unwrap();
        assert!(
            closest < held_gap - 0.1,
            "closest {closest} m, held at {held_gap} m"
        );
        // The sampled and refined closest approach is the true one over the path.
        let mut q = p.clone();
        q.commit_offsets(t, c.clone()).unwrap();
        let d = c.outcome.transition_s;
        let brute = (0..=200_000)
            .map(|i| {
                let s = t + d * i as f64 / 200_000.0;
                let o = q.offsets.current(s);
                (o[0] - o[1]).norm()
            })
            .fold(f64::INFINITY, f64::min);
        eprintln!("held {held_gap:.3} m apart, closest {closest:.4} m on the way (dense {brute:.4} m) over {d:.3} s");
        assert!((closest - brute).abs() < 1e-6, "{closest} vs {brute}");
        let before = p.clone();
        let e = p
            .plan_cancel_formation(t, CancelMode::Hold, closest + 0.01)
            .unwrap_err();
        assert!(
            matches!(&e, PlanError::TooClose { a, b, distance_m, at_s, .. }
                if a == "uav1" && b == "uav2" && (distance_m - closest).abs() < 1e-12
                    && *at_s > t && *at_s < t + d),
            "{e}"
        );
        assert_eq!(p.offsets, before.offsets);
        assert!(p
            .plan_cancel_formation(t, CancelMode::Hold, closest - 0.01)
            .is_ok());
    }

    /// Fails on the old code: a request for the offsets already held started a 1 s blend of
    /// nothing, during which every reference and gains change got 409.
    #[test]
    fn offsets_equal_to_those_held_answer_unchanged_and_start_nothing() {
        let mut p = plan();
        let held = p.offsets.target().to_vec();
        let version = p.version();
        let nearly: Vec<V3> = held
            .iter()
            .map(|x| x + V3::new(4e-10, -4e-10, 0.0))
            .collect();
        let c = p.request_offsets(3.0, nearly, None, false, 1.0).unwrap();
        assert!(c.unchanged);
        assert_eq!(c.transition_s, 0.0);
        assert_eq!(c.offsets_m, held);
        assert!(p.offsets.transition(3.0).is_none());
        assert_eq!(p.version(), version);
        assert!(p
            .request_reference(3.0, ReferenceKind::PaperSinusoid, None)
            .is_ok());
        // A step to them is no step either, even in flight; 2 nm away is a change.
        let mut q = plan();
        assert!(
            q.request_offsets(0.0, held.clone(), Some(0.0), false, 1.0)
                .unwrap()
                .unchanged
        );
        let moved: Vec<V3> = held.iter().map(|x| x + V3::new(2e-9, 0.0, 0.0)).collect();
        assert!(
            !q.request_offsets(0.0, moved, None, false, 1.0)
                .unwrap()
                .unchanged
        );
    }

    /// Fails on the old code: a preset's slots plus the centroid came out as
    /// `3.0000000000000004` and `3.03e-16` rather than `3` and `0`.
    #[test]
    fn presets_and_accepted_targets_lie_on_the_nanometre_grid() {
        let on_grid = |x: f64| {
            let text = serde_json::to_string(&x).unwrap();
            let decimals = text.split('.').nth(1).map_or(0, str::len);
            round_offset_m(x) == x && !text.contains('e') && text != "-0.0" && decimals <= 9
        };
        let awkward: Vec<V3> = (0..9)
            .map(|i| V3::new(0.1 * i as f64 + 1.0 / 3.0, 0.7 * (i % 3) as f64 - 0.2, 0.0))
            .collect();
        for preset in presets::Preset::ALL {
            for n in [2usize, 3, 4, 5, 7, 9] {
                for spacing in [None, Some(3.0), Some(2.2)] {
                    let (out, _) = preset_offsets(preset, &awkward[..n], spacing);
                    for x in out.iter().flat_map(|v| v.iter().copied()) {
                        assert!(on_grid(x), "{preset:?} n={n} {spacing:?}: {x:?}");
                    }
                }
            }
        }
        assert_eq!(round_offset_m(3.0000000000000004), 3.0);
        assert_eq!(
            serde_json::to_string(&round_offset_m(-3.03e-16)).unwrap(),
            "0.0"
        );
        // Targets given directly are stored rounded too.
        let mut p = plan();
        let mut to = line();
        to[0].x += 1.0 / 3.0;
        p.request_offsets(0.0, to, None, false, 1.0).unwrap();
        assert!(p
            .offsets
            .target()
            .iter()
            .flat_map(|v| v.iter())
            .all(|&x| on_grid(x)));
    }

    #[test]
    fn planning_is_pure_and_a_commit_refuses_stale_late_or_early_changes() {
        let p0 = plan();
        let a = p0.plan_offsets(1.0, line(), None, false, 1.0).unwrap();
        let r = p0
            .plan_reference(1.0, ReferenceKind::PaperSinusoid, None)
            .unwrap();
        assert_eq!(p0.version(), 0);
        assert_eq!(p0.offsets, plan().offsets);
        // Its start has passed.
        let mut p = p0.clone();
        assert_eq!(
            p.commit_offsets(1.5, a.clone()),
            Err(PlanError::StartPassed {
                t_start_s: 1.0,
                t_now_s: 1.5
            })
        );
        // Committed a little before its start: until then the offsets are the old ones.
        let outcome = p.commit_offsets(0.98, a.clone()).unwrap();
        assert_eq!(outcome, a.outcome);
        assert_eq!(p.version(), 1);
        assert_eq!(p.offsets.current(0.99), p0.offsets.current(0.99));
        assert!(p.offsets.is_moving(1.2));
        // Planned on version 0: stale now, for either part of the plan.
        assert_eq!(
            p.clone().commit_reference(0.99, r),
            Err(PlanError::Stale {
                planned_on: 0,
                version: 1
            })
        );
        assert!(matches!(
            p.clone().commit_offsets(0.99, a),
            Err(PlanError::Stale { .. })
        ));
        // Nothing may be planned to start before the committed change does.
        assert!(matches!(
            p.plan_cancel_formation(0.99, CancelMode::Hold, 1.0),
            Err(PlanError::Pending { starts_s }) if starts_s == 1.0
        ));
        let cancel = p
            .plan_cancel_formation(1.5, CancelMode::Revert, 1.0)
            .unwrap();
        assert!(matches!(
            p.clone().commit_offsets(0.99, cancel.clone()),
            Err(PlanError::Pending { .. })
        ));
        p.commit_offsets(1.2, cancel).unwrap();
        assert_eq!(p.version(), 2);
        p.prune(1.5);
        assert!(p.offsets.is_moving(1.6));
    }
}
