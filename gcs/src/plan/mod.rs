//! What the formation is asked to do over law time: the reference velocity `v_d(t)` and the
//! offsets `δ_j(t)`, with the checks that decide whether a change may start. Pure: no I/O, no
//! clock; the control task owns one [`FlightPlan`] and applies changes at tick boundaries.
//!
//! Layout:
//! - [`offsets`]: `δ_j(t)` fixed or blended, the separation check and the (26) check of a blend.
//! - [`presets`]: square, line, wedge, circle and grid slots.
//! - [`assignment`]: which vehicle takes which slot (least squared displacement).

pub mod assignment;
pub mod offsets;
pub mod presets;

use nalgebra::Vector3;

use crate::law::{Plan, RefSample, ReferenceError, ReferenceGenerator, ReferenceKind};
use offsets::{closest_approach, fraction_of_progress, min_duration_s, OffsetProgram};

type V3 = Vector3<f64>;

/// A preset's slots for vehicles now at `current`: centred on their centroid, `spacing_m`
/// apart (default: the current smallest pair distance), each vehicle given the slot that
/// minimises the sum of squared displacements. Returns the offsets in vehicle order and each
/// vehicle's slot.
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
    (a.iter().map(|&s| slots[s]).collect(), a)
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
                | PlanError::Reference(ReferenceError::BlendInProgress { .. })
        )
    }
}

/// The outcome of an accepted formation change.
#[derive(Debug, Clone, PartialEq)]
pub struct FormationChange {
    pub transition_s: f64,
    pub min_transition_s: f64,
    pub min_pair_distance_m: Option<f64>,
    pub closest_pair: Option<(usize, usize)>,
}

/// The reference and the offsets, sampled by the law at every stage of every step.
#[derive(Debug, Clone)]
pub struct FlightPlan {
    pub reference: ReferenceGenerator,
    pub offsets: OffsetProgram,
    names: Vec<String>,
}

impl FlightPlan {
    /// `limit_mps2` is the largest `sup ‖v̇_d + δ̈_j‖` allowed (condition (26) less the margin
    /// and the disturbance compensation's share).
    pub fn new(
        reference: ReferenceKind,
        limit_mps2: f64,
        names: Vec<String>,
        offsets: Vec<V3>,
    ) -> Result<Self, PlanError> {
        Ok(Self {
            reference: ReferenceGenerator::new(reference, limit_mps2)?,
            offsets: OffsetProgram::fixed(offsets),
            names,
        })
    }

    pub fn limit_mps2(&self) -> f64 {
        self.reference.limit_mps2()
    }

    /// Drops blends that ended before `t_s`.
    pub fn prune(&mut self, t_s: f64) {
        self.reference.prune(t_s);
        self.offsets.prune(t_s);
    }

    /// Vehicle `j`'s own reference `v_d + δ̇_j` (and derivatives) at `t_s`.
    pub fn vehicle_reference(&self, j: usize, t_s: f64) -> RefSample {
        let r = self.reference.sample(t_s);
        if !self.offsets.is_moving(t_s) {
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

    /// Blends the reference to `kind` from `t_s`; refused while the offsets move (the blend's
    /// (26) check could not account for both at once without being loose).
    pub fn request_reference(
        &mut self,
        t_s: f64,
        kind: ReferenceKind,
        duration_s: Option<f64>,
    ) -> Result<f64, PlanError> {
        if let Some((t0, d)) = self.offsets.transition(t_s) {
            return Err(PlanError::FormationMoving { until_s: t0 + d });
        }
        Ok(self.reference.request(t_s, kind, duration_s)?)
    }

    /// Starts moving the offsets to `to` at `t_s` over `transition_s` (default: the shortest
    /// that keeps (26), at least 1 s); `step_allowed` permits `transition_s = 0`.
    pub fn request_offsets(
        &mut self,
        t_s: f64,
        to: Vec<V3>,
        transition_s: Option<f64>,
        step_allowed: bool,
        min_separation_m: f64,
    ) -> Result<FormationChange, PlanError> {
        if let Some((t0, d)) = self.offsets.transition(t_s) {
            return Err(PlanError::FormationMoving { until_s: t0 + d });
        }
        assert_eq!(to.len(), self.offsets.len(), "one offset per vehicle");
        let ok = |x: &f64| x.is_finite() && x.abs() <= crate::law::graph::MAX_OFFSET_M;
        if let Some(j) = to.iter().position(|d| !d.iter().all(ok)) {
            return Err(PlanError::NonFinite {
                vehicle: self.names[j].clone(),
            });
        }
        let from = self.offsets.current(t_s);
        let limit = self.limit_mps2();
        let min_s = min_duration_s(&self.reference, t_s, &from, &to, limit)
            .ok_or(PlanError::Unreachable(offsets::LONGEST_TRANSITION_S))?;
        let d = match transition_s {
            Some(d) if !(d.is_finite() && d >= 0.0) => return Err(PlanError::BadDuration(d)),
            Some(d) if d == 0.0 && !step_allowed => return Err(PlanError::StepWhileFlying),
            Some(d) if d > 0.0 && d < min_s => {
                if offsets::peak_accel(&self.reference, t_s, &from, &to, d) > limit {
                    return Err(PlanError::TransitionTooShort {
                        requested_s: d,
                        minimum_s: min_s,
                        limit_mps2: limit,
                    });
                }
                d
            }
            Some(d) => d,
            None => (min_s * 1.1).max(1.0).ceil(),
        };
        // A step jumps from the old offsets to the new: only the end points matter then.
        let closest = if d == 0.0 {
            closest_approach(&to, &to)
        } else {
            closest_approach(&from, &to)
        };
        if let Some(c) = closest {
            if c.distance_m < min_separation_m {
                return Err(PlanError::TooClose {
                    a: self.names[c.a].clone(),
                    b: self.names[c.b].clone(),
                    distance_m: c.distance_m,
                    at_s: t_s + fraction_of_progress(c.at_fraction) * d,
                    min_m: min_separation_m,
                });
            }
        }
        self.offsets.start(t_s, to, d);
        Ok(FormationChange {
            transition_s: d,
            min_transition_s: min_s,
            min_pair_distance_m: closest.map(|c| c.distance_m),
            closest_pair: closest.map(|c| (c.a, c.b)),
        })
    }

    /// Changes the (26) limit (new gains or margin): refused while anything moves, or when the
    /// reference held would no longer keep it.
    pub fn set_limit(&mut self, t_s: f64, limit_mps2: f64) -> Result<(), PlanError> {
        if let Some((t0, d)) = self.offsets.transition(t_s) {
            return Err(PlanError::FormationMoving { until_s: t0 + d });
        }
        if let Some((t0, d)) = self.reference.blend_window(t_s) {
            return Err(PlanError::Reference(ReferenceError::BlendInProgress {
                until_s: t0 + d,
            }));
        }
        self.reference = ReferenceGenerator::new(self.reference.target().clone(), limit_mps2)?;
        Ok(())
    }
}

impl Plan for FlightPlan {
    #[inline]
    fn sample_into(&self, t_s: f64, refs: &mut [RefSample], offsets: &mut [V3]) {
        let r = self.reference.sample(t_s);
        if !self.offsets.is_moving(t_s) {
            refs.fill(r);
            offsets.copy_from_slice(self.offsets.target());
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
}
