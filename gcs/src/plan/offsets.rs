//! The formation offsets `δ_j(t)` as a program in law time: fixed, or blended from the old
//! offsets to new ones along the septic smoothstep, with every derivative the law needs.
//!
//! Feeding a blend forward keeps the paper's law exact: in the coordinates `p_j − δ_j(t)` the
//! closed loop is the paper's with fixed offsets, which amounts to flying vehicle `j` with its own
//! reference `v_d + δ̇_j` (docs/design.md §12). Two checks decide whether a blend may start: every
//! pair keeps `min_separation_m` along the way, and `sup ‖v̇_d + δ̈_j‖` keeps condition (26).

use nalgebra::Vector3;

use crate::law::reference::{smoothstep7, smoothstep7_d4, SMOOTHSTEP7_PEAK_CURVATURE};
use crate::law::ReferenceGenerator;

type V3 = Vector3<f64>;

/// `δ_j` and its first four time derivatives at one instant.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct OffsetSample {
    pub d: V3,
    pub d1: V3,
    pub d2: V3,
    pub d3: V3,
    pub d4: V3,
}

/// The offsets over law time.
#[derive(Debug, Clone, PartialEq)]
pub struct OffsetProgram {
    from: Vec<V3>,
    to: Vec<V3>,
    t0_s: f64,
    duration_s: f64,
}

/// The closest two vehicles come during a blend.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ClosestApproach {
    pub a: usize,
    pub b: usize,
    pub distance_m: f64,
    /// Fraction of the blend's duration at which it happens, in [0, 1].
    pub at_fraction: f64,
}

/// Samples per blend window when measuring `sup ‖v̇_d + δ̈_j‖`.
const WINDOW_SAMPLES: usize = 1024;
/// The longest blend searched for.
pub const LONGEST_TRANSITION_S: f64 = 3600.0;

impl OffsetProgram {
    pub fn fixed(offsets: Vec<V3>) -> Self {
        Self {
            from: offsets.clone(),
            to: offsets,
            t0_s: 0.0,
            duration_s: 0.0,
        }
    }

    pub fn len(&self) -> usize {
        self.to.len()
    }

    pub fn is_empty(&self) -> bool {
        self.to.is_empty()
    }

    /// The offsets held once any blend has ended.
    pub fn target(&self) -> &[V3] {
        &self.to
    }

    /// True while a blend is under way at `t_s`.
    pub fn is_moving(&self, t_s: f64) -> bool {
        self.duration_s > 0.0 && t_s < self.t0_s + self.duration_s
    }

    /// `(start, duration)` of the blend, if one is under way at `t_s`.
    pub fn transition(&self, t_s: f64) -> Option<(f64, f64)> {
        self.is_moving(t_s).then_some((self.t0_s, self.duration_s))
    }

    /// `δ_j(t)` and its derivatives.
    #[inline]
    pub fn sample(&self, j: usize, t_s: f64) -> OffsetSample {
        let held = if !self.is_moving(t_s) {
            Some(self.to[j])
        } else if t_s <= self.t0_s {
            Some(self.from[j])
        } else {
            None
        };
        if let Some(d) = held {
            return OffsetSample {
                d,
                ..OffsetSample::default()
            };
        }
        let dur = self.duration_s;
        let [s, s1, s2, s3, s4] = smoothstep7_d4((t_s - self.t0_s) / dur);
        let delta = self.to[j] - self.from[j];
        OffsetSample {
            d: self.from[j] + delta * s,
            d1: delta * (s1 / dur),
            d2: delta * (s2 / (dur * dur)),
            d3: delta * (s3 / (dur * dur * dur)),
            d4: delta * (s4 / (dur * dur * dur * dur)),
        }
    }

    /// Every `δ_j(t)`.
    pub fn current_into(&self, t_s: f64, out: &mut [V3]) {
        for (j, o) in out.iter_mut().enumerate() {
            *o = self.sample(j, t_s).d;
        }
    }

    pub fn current(&self, t_s: f64) -> Vec<V3> {
        let mut out = vec![V3::zeros(); self.len()];
        self.current_into(t_s, &mut out);
        out
    }

    /// Starts a blend at `t0_s` from the current offsets to `to` over `duration_s` (0 = a step).
    pub fn start(&mut self, t0_s: f64, to: Vec<V3>, duration_s: f64) {
        let from = self.current(t0_s);
        *self = Self {
            from,
            to,
            t0_s,
            duration_s,
        };
    }

    /// Forgets a blend that ended before `t_s`.
    pub fn prune(&mut self, t_s: f64) {
        if self.duration_s > 0.0 && !self.is_moving(t_s) {
            *self = Self::fixed(std::mem::take(&mut self.to));
        }
    }
}

/// The closest approach of any two vehicles when every one moves along the straight line from
/// `from_j` to `to_j` in step (the blend shares one smoothstep, so relative positions move along
/// straight segments too).
pub fn closest_approach(from: &[V3], to: &[V3]) -> Option<ClosestApproach> {
    let mut best: Option<ClosestApproach> = None;
    for a in 0..from.len() {
        for b in a + 1..from.len() {
            let r0 = from[a] - from[b];
            let r1 = to[a] - to[b];
            let dr = r1 - r0;
            let dd = dr.norm_squared();
            let s = if dd > 0.0 {
                (-r0.dot(&dr) / dd).clamp(0.0, 1.0)
            } else {
                0.0
            };
            let d = (r0 + dr * s).norm();
            if best.is_none_or(|x| d < x.distance_m) {
                best = Some(ClosestApproach {
                    a,
                    b,
                    distance_m: d,
                    at_fraction: s,
                });
            }
        }
    }
    best
}

/// The time fraction `x` of a blend at which the smoothstep reaches `s` (it is monotone).
pub fn fraction_of_progress(s: f64) -> f64 {
    let (mut lo, mut hi) = (0.0, 1.0);
    for _ in 0..60 {
        let mid = 0.5 * (lo + hi);
        if smoothstep7(mid)[0] < s {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    0.5 * (lo + hi)
}

/// `max_j sup_t ‖v̇_d(t) + δ̈_j(t)‖` over a blend of `duration_s` from `t0_s`, sampled.
pub fn peak_accel(
    reference: &ReferenceGenerator,
    t0_s: f64,
    from: &[V3],
    to: &[V3],
    duration_s: f64,
) -> f64 {
    let mut peak: f64 = 0.0;
    for i in 0..=WINDOW_SAMPLES {
        let x = i as f64 / WINDOW_SAMPLES as f64;
        let a = reference.sample(t0_s + x * duration_s).v_dot;
        let c = smoothstep7(x)[2] / (duration_s * duration_s);
        for (f, t) in from.iter().zip(to) {
            peak = peak.max((a + (t - f) * c).norm());
        }
    }
    peak
}

/// The shortest blend from `from` to `to` starting at `t0_s` that keeps
/// `sup ‖v̇_d + δ̈_j‖ ≤ limit_mps2` for every vehicle (to 0.1 %), or `None` when no blend shorter
/// than [`LONGEST_TRANSITION_S`] does.
pub fn min_duration_s(
    reference: &ReferenceGenerator,
    t0_s: f64,
    from: &[V3],
    to: &[V3],
    limit_mps2: f64,
) -> Option<f64> {
    let jump = from
        .iter()
        .zip(to)
        .map(|(f, t)| (t - f).norm())
        .fold(0.0, f64::max);
    if jump == 0.0 {
        return Some(0.0);
    }
    let room = limit_mps2 - reference.sup_accel_mps2(t0_s);
    if room <= 0.0 {
        return None;
    }
    let fits = |d: f64| peak_accel(reference, t0_s, from, to, d) <= limit_mps2;
    // By the triangle inequality no blend shorter than this can fit.
    let mut lo = (jump * SMOOTHSTEP7_PEAK_CURVATURE / (limit_mps2 + 1e-12)).sqrt() * 0.999;
    let mut hi = (jump * SMOOTHSTEP7_PEAK_CURVATURE / room).sqrt().max(1e-3);
    while !fits(hi) {
        hi *= 2.0;
        if hi > LONGEST_TRANSITION_S {
            return None;
        }
    }
    lo = lo.min(hi);
    while hi - lo > 1e-3 * hi {
        let mid = 0.5 * (lo + hi);
        if fits(mid) {
            hi = mid;
        } else {
            lo = mid;
        }
    }
    Some(hi)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::law::ReferenceKind;

    fn square() -> Vec<V3> {
        vec![
            V3::new(2.0, 2.0, 0.0),
            V3::new(-2.0, 2.0, 0.0),
            V3::new(-2.0, -2.0, 0.0),
            V3::new(2.0, -2.0, 0.0),
        ]
    }

    /// A line along east, assigned to the square's vehicles so that paths do not cross.
    fn line() -> Vec<V3> {
        let slots: Vec<V3> = (0..4)
            .map(|i| V3::new(0.0, -6.0 + 4.0 * i as f64, 0.0))
            .collect();
        let a = crate::plan::assignment::min_squared_displacement(&square(), &slots);
        a.iter().map(|&s| slots[s]).collect()
    }

    #[test]
    fn a_blend_is_c3_and_its_derivatives_match_differences() {
        let mut p = OffsetProgram::fixed(square());
        p.start(10.0, line(), 8.0);
        let h = 1e-5;
        for t in [10.5, 13.0, 14.0, 17.7] {
            for j in 0..4 {
                let (a, b, c) = (p.sample(j, t + h), p.sample(j, t - h), p.sample(j, t));
                assert!(((a.d - b.d) / (2.0 * h) - c.d1).norm() < 1e-6);
                assert!(((a.d1 - b.d1) / (2.0 * h) - c.d2).norm() < 1e-6);
                assert!(((a.d2 - b.d2) / (2.0 * h) - c.d3).norm() < 1e-6);
                assert!(((a.d3 - b.d3) / (2.0 * h) - c.d4).norm() < 1e-5);
            }
        }
        assert_eq!(p.sample(0, 9.0).d, square()[0]);
        assert_eq!(p.sample(0, 18.0).d, line()[0]);
        assert!(p.is_moving(12.0) && !p.is_moving(18.0));
        p.prune(18.0);
        assert_eq!(p.target(), &line()[..]);
        assert!(p.transition(18.0).is_none());
    }

    #[test]
    fn the_minimum_duration_keeps_26_and_a_shorter_one_does_not() {
        let r = ReferenceGenerator::new(ReferenceKind::Hold, 2.5).unwrap();
        let d = min_duration_s(&r, 0.0, &square(), &line(), 2.5).unwrap();
        // Hold: the bound is exact, D = √(max‖Δ‖ s''max / limit).
        let jump = square()
            .iter()
            .zip(line())
            .map(|(a, b)| (b - a).norm())
            .fold(0.0, f64::max);
        let exact = (jump * SMOOTHSTEP7_PEAK_CURVATURE / 2.5).sqrt();
        assert!((d - exact).abs() < 3e-3 * exact, "{d} vs {exact}");
        assert!(peak_accel(&r, 0.0, &square(), &line(), d) <= 2.5);
        assert!(peak_accel(&r, 0.0, &square(), &line(), 0.95 * d) > 2.5);
        // With a reference that already uses part of the budget, the blend must be longer.
        let moving = ReferenceGenerator::new(ReferenceKind::PaperSinusoid, 2.5).unwrap();
        let d2 = min_duration_s(&moving, 0.0, &square(), &line(), 2.5).unwrap();
        assert!(d2 > d);
        assert!(min_duration_s(&r, 0.0, &square(), &square(), 2.5) == Some(0.0));
    }

    #[test]
    fn closest_approach_names_the_pair_and_when() {
        // Two vehicles swapping places through each other meet half-way.
        let from = vec![V3::new(0.0, -2.0, 0.0), V3::new(0.0, 2.0, 0.0)];
        let to = vec![V3::new(0.0, 2.0, 0.0), V3::new(0.0, -2.0, 0.0)];
        let c = closest_approach(&from, &to).unwrap();
        assert!(c.distance_m < 1e-12 && (c.at_fraction - 0.5).abs() < 1e-12);
        assert!((fraction_of_progress(0.5) - 0.5).abs() < 1e-9);
        let c = closest_approach(&square(), &line()).unwrap();
        assert!(c.distance_m > 1.0, "{c:?}");
    }
}
