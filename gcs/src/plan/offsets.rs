//! The formation offsets `δ_j(t)` as a program in law time: fixed, blended from the old
//! offsets to new ones along the septic smoothstep, or, for a cancel, blended from the sampled
//! state of a blend under way, with every derivative the law needs.
//!
//! Feeding a blend forward keeps the paper's law exact: in the coordinates `p_j − δ_j(t)` the
//! closed loop is the paper's with fixed offsets, which amounts to flying vehicle `j` with its own
//! reference `v_d + δ̇_j` (docs/design.md §12). Two checks decide whether a blend may start: every
//! pair keeps `min_separation_m` along the way, and `sup ‖v̇_d + δ̈_j‖` keeps condition (26).

use nalgebra::Vector3;

use crate::law::reference::{
    residual_lives, smoothstep7, smoothstep7_d4, Residual, SMOOTHSTEP7_PEAK_CURVATURE,
};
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

/// One piece of the offsets' program, in effect from its start time on.
#[derive(Debug, Clone, PartialEq)]
enum Segment {
    /// `δ_j = from_j + s(x) (to_j − from_j)`, `x = (t − t0)/D`: fixed when `D = 0`.
    Smooth {
        from: Vec<V3>,
        to: Vec<V3>,
        t0_s: f64,
        duration_s: f64,
    },
    /// A cancel: `δ_j = from_j + s(x) (to_j − from_j) + h_j(t − t0)`, `from` the target of the
    /// blend it replaced and `h_j` the residual (δ_j − from_j) sampled at `t0` with three
    /// derivatives, dying out within `D`. `held` is what was held before the transition began.
    Replan {
        from: Vec<V3>,
        to: Vec<V3>,
        residual: Vec<Residual>,
        held: Vec<V3>,
        t0_s: f64,
        duration_s: f64,
    },
}

impl Segment {
    fn to(&self) -> &[V3] {
        match self {
            Segment::Smooth { to, .. } | Segment::Replan { to, .. } => to,
        }
    }

    fn t0_s(&self) -> f64 {
        match self {
            Segment::Smooth { t0_s, .. } | Segment::Replan { t0_s, .. } => *t0_s,
        }
    }

    fn duration_s(&self) -> f64 {
        match self {
            Segment::Smooth { duration_s, .. } | Segment::Replan { duration_s, .. } => *duration_s,
        }
    }

    fn moving(&self, t_s: f64) -> bool {
        self.duration_s() > 0.0 && t_s < self.t0_s() + self.duration_s()
    }

    /// The shorter windows a check must resolve as finely as the blend: each order's life under
    /// half the blend.
    fn lives_s(&self) -> Vec<f64> {
        let mut out = Vec::new();
        if let Segment::Replan {
            residual,
            duration_s,
            ..
        } = self
        {
            if let Some(r) = residual.first() {
                for l in r.life_s() {
                    if l < 0.5 * duration_s && !out.contains(&l) {
                        out.push(l);
                    }
                }
            }
        }
        out
    }

    #[inline]
    fn sample(&self, j: usize, t_s: f64) -> OffsetSample {
        let (from, to, t0, dur) = match self {
            Segment::Smooth {
                from,
                to,
                t0_s,
                duration_s,
            }
            | Segment::Replan {
                from,
                to,
                t0_s,
                duration_s,
                ..
            } => (from, to, *t0_s, *duration_s),
        };
        if !self.moving(t_s) {
            return OffsetSample {
                d: to[j],
                ..OffsetSample::default()
            };
        }
        let mut out = if t_s <= t0 {
            OffsetSample {
                d: from[j],
                ..OffsetSample::default()
            }
        } else {
            let [s, s1, s2, s3, s4] = smoothstep7_d4((t_s - t0) / dur);
            let delta = to[j] - from[j];
            OffsetSample {
                d: from[j] + delta * s,
                d1: delta * (s1 / dur),
                d2: delta * (s2 / (dur * dur)),
                d3: delta * (s3 / (dur * dur * dur)),
                d4: delta * (s4 / (dur * dur * dur * dur)),
            }
        };
        if let Segment::Replan { residual, .. } = self {
            let h = residual[j].at(t_s - t0);
            out.d += h[0];
            out.d1 += h[1];
            out.d2 += h[2];
            out.d3 += h[3];
            out.d4 += h[4];
        }
        out
    }

    /// `δ_j(t)` alone.
    fn position(&self, j: usize, t_s: f64) -> V3 {
        let mut one = [V3::zeros()];
        self.positions_range_into(t_s, j..j + 1, &mut one);
        one[0]
    }

    /// Every `δ_j(t)` into `out`, the bases computed once; returns the largest `‖δ̇_j(t)‖`.
    fn positions_into(&self, t_s: f64, out: &mut [V3]) -> f64 {
        self.positions_range_into(t_s, 0..out.len(), out)
    }

    /// `δ_j(t)` for `j` in `range` into `out`; returns the largest `‖δ̇_j(t)‖` among them.
    fn positions_range_into(&self, t_s: f64, range: std::ops::Range<usize>, out: &mut [V3]) -> f64 {
        let (from, to, residual) = match self {
            Segment::Smooth { from, to, .. } => (from, to, None),
            Segment::Replan {
                from, to, residual, ..
            } => (from, to, Some(residual)),
        };
        if !self.moving(t_s) {
            for (o, j) in out.iter_mut().zip(range) {
                *o = to[j];
            }
            return 0.0;
        }
        let (t0, d) = (self.t0_s(), self.duration_s());
        let x = ((t_s - t0) / d).max(0.0);
        let [s, s1, ..] = smoothstep7(x);
        let bases = residual
            .and_then(|r| r.first())
            .map(|r| (r.basis(0, t_s - t0), r.basis(1, t_s - t0)));
        let mut max_speed: f64 = 0.0;
        for (o, j) in out.iter_mut().zip(range) {
            let delta = to[j] - from[j];
            let (mut p, mut v) = (from[j] + delta * s, delta * (s1 / d));
            if let (Some(r), Some((b0, b1))) = (residual, &bases) {
                p += r[j].combine(b0);
                v += r[j].combine(b1);
            }
            *o = p;
            max_speed = max_speed.max(v.norm());
        }
        max_speed
    }
}

/// The offsets over law time: one segment, and the one it replaced only until the newer starts
/// (a change committed a little before its start time).
#[derive(Debug, Clone, PartialEq)]
pub struct OffsetProgram {
    segment: Segment,
    prior: Option<Segment>,
}

/// The closest two vehicles come during a blend.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ClosestApproach {
    pub a: usize,
    pub b: usize,
    pub distance_m: f64,
    /// Where along the blend it happens, in [0, 1]: for [`closest_approach`] the progress `s`
    /// of the straight segments (the time follows from [`fraction_of_progress`]), for
    /// [`closest_approach_sampled`] the fraction of the duration.
    pub at_fraction: f64,
}

/// Samples per blend window when measuring `sup ‖v̇_d + δ̈_j‖` or a sampled closest approach.
const WINDOW_SAMPLES: usize = 1024;
/// The longest blend searched for when no smaller maximum is configured.
pub const LONGEST_TRANSITION_S: f64 = 3600.0;

impl OffsetProgram {
    pub fn fixed(offsets: Vec<V3>) -> Self {
        Self {
            segment: Segment::Smooth {
                from: offsets.clone(),
                to: offsets,
                t0_s: 0.0,
                duration_s: 0.0,
            },
            prior: None,
        }
    }

    pub fn len(&self) -> usize {
        self.segment.to().len()
    }

    pub fn is_empty(&self) -> bool {
        self.segment.to().is_empty()
    }

    /// The offsets held once any blend has ended.
    pub fn target(&self) -> &[V3] {
        self.segment.to()
    }

    /// What a `Revert` goes back to: the offsets held before the transition under way began.
    pub fn held_before(&self) -> &[V3] {
        match &self.segment {
            Segment::Smooth { from, .. } => from,
            Segment::Replan { held, .. } => held,
        }
    }

    /// The segment that gives the offsets at `t_s`.
    fn segment_at(&self, t_s: f64) -> &Segment {
        match &self.prior {
            Some(p) if t_s < self.segment.t0_s() => p,
            _ => &self.segment,
        }
    }

    /// True while a blend is under way at `t_s`.
    pub fn is_moving(&self, t_s: f64) -> bool {
        self.segment_at(t_s).moving(t_s)
    }

    /// The offsets at `t_s` when they are not moving then.
    pub fn fixed_at(&self, t_s: f64) -> Option<&[V3]> {
        let s = self.segment_at(t_s);
        (!s.moving(t_s)).then(|| s.to())
    }

    /// `(start, duration)` of the newest blend under way (or committed and about to start) at
    /// `t_s`, if any.
    pub fn transition(&self, t_s: f64) -> Option<(f64, f64)> {
        let s = &self.segment;
        if s.moving(t_s) {
            return Some((s.t0_s(), s.duration_s()));
        }
        match &self.prior {
            Some(p) if t_s < s.t0_s() && p.moving(t_s) => Some((p.t0_s(), p.duration_s())),
            _ => None,
        }
    }

    /// The start of the newest segment when it is still to come at `t_s`: nothing may be
    /// planned or committed before it.
    pub fn pending_at(&self, t_s: f64) -> Option<f64> {
        (self.prior.is_some() && t_s < self.segment.t0_s()).then(|| self.segment.t0_s())
    }

    /// `δ_j(t)` and its derivatives.
    #[inline]
    pub fn sample(&self, j: usize, t_s: f64) -> OffsetSample {
        self.segment_at(t_s).sample(j, t_s)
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
        let next = self.planned_smooth(t0_s, to, duration_s);
        self.commit(t0_s, next);
    }

    /// The blend from the offsets at `t0_s` to `to` over `duration_s` (0 = a step), as a
    /// program of its own from `t0_s` on (for the checks, then [`Self::commit`]).
    pub fn planned_smooth(&self, t0_s: f64, to: Vec<V3>, duration_s: f64) -> OffsetProgram {
        OffsetProgram {
            segment: Segment::Smooth {
                from: self.current(t0_s),
                to,
                t0_s,
                duration_s,
            },
            prior: None,
        }
    }

    /// The blend under way at `t0_s` replaced by one to `to` over `duration_s` from the
    /// sampled state: the smoothstep from the blend's target plus each vehicle's residual
    /// (δ_j − target_j) with three derivatives, whose orders live `lives_s`.
    pub fn planned_replan(
        &self,
        t0_s: f64,
        to: Vec<V3>,
        duration_s: f64,
        lives_s: [f64; 4],
    ) -> OffsetProgram {
        let from = self.segment_at(t0_s).to().to_vec();
        let residual = (0..self.len())
            .map(|j| {
                let o = self.sample(j, t0_s);
                Residual::new([o.d - from[j], o.d1, o.d2, o.d3], lives_s)
            })
            .collect();
        OffsetProgram {
            segment: Segment::Replan {
                from,
                to,
                residual,
                held: self.held_before().to_vec(),
                t0_s,
                duration_s,
            },
            prior: None,
        }
    }

    /// Applies a program planned from this one ([`Self::planned_smooth`],
    /// [`Self::planned_replan`]) at `t_now_s`, at or before its start; the segment it replaces
    /// still gives the offsets until then. The caller checks that it was planned on this state.
    pub fn commit(&mut self, t_now_s: f64, next: OffsetProgram) {
        let old = std::mem::replace(&mut self.segment, next.segment);
        self.prior = (self.segment.t0_s() > t_now_s).then_some(old);
    }

    /// Ends a transition at once on its target: nothing flies it (law time stands still while
    /// no vehicle is in the law), and the vehicles engage on the target when they come back.
    pub fn finish(&mut self) {
        *self = Self::fixed(self.segment.to().to_vec());
    }

    /// Forgets what no sample from `t_s` on can reach.
    pub fn prune(&mut self, t_s: f64) {
        if t_s >= self.segment.t0_s() {
            self.prior = None;
        }
        if self.segment.duration_s() > 0.0 && t_s >= self.segment.t0_s() && !self.is_moving(t_s) {
            *self = Self::fixed(self.segment.to().to_vec());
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
/// `sup ‖v̇_d + δ̈_j‖ ≤ limit_mps2` for every vehicle (to 0.1 %), or `None` when no blend up to
/// `longest_s` does.
pub fn min_duration_s(
    reference: &ReferenceGenerator,
    t0_s: f64,
    from: &[V3],
    to: &[V3],
    limit_mps2: f64,
    longest_s: f64,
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
    hi = hi.min(longest_s);
    while !fits(hi) {
        if hi >= longest_s {
            return None;
        }
        hi = (hi * 2.0).min(longest_s);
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

/// The closest approach of any two vehicles along a planned program (any segment), sampled at
/// 1025 instants of the blend and of each shorter life of its residual, then refined by
/// golden-section search between the neighbours of a pair's closest sample. Pairs are refined
/// closest first, until the next one's sampled distance, less what it can lose between samples
/// (the largest relative speed times half the widest gap), cannot beat the best refined.
/// `at_fraction` is the fraction of the duration.
pub fn closest_approach_sampled(program: &OffsetProgram) -> Option<ClosestApproach> {
    let seg = &program.segment;
    let (t0, d, n) = (seg.t0_s(), seg.duration_s(), program.len());
    if n < 2 {
        return None;
    }
    if d <= 0.0 {
        return closest_approach(seg.to(), seg.to());
    }
    let mut times: Vec<f64> = Vec::new();
    for len in std::iter::once(d).chain(seg.lives_s()) {
        times.extend((0..=WINDOW_SAMPLES).map(|i| t0 + len * i as f64 / WINDOW_SAMPLES as f64));
    }
    times.sort_by(f64::total_cmp);
    times.dedup();
    let mut max_speed: f64 = 0.0;
    let positions: Vec<Vec<V3>> = times
        .iter()
        .map(|&t| {
            let mut p = vec![V3::zeros(); n];
            max_speed = max_speed.max(seg.positions_into(t, &mut p));
            p
        })
        .collect();
    let widest_gap = times.windows(2).map(|w| w[1] - w[0]).fold(0.0, f64::max);
    // 10 % over the sampled speeds for what falls between samples.
    let slack = 2.0 * 1.1 * max_speed * 0.5 * widest_gap;
    let mut pairs: Vec<(f64, usize, usize, usize)> = Vec::with_capacity(n * (n - 1) / 2);
    for a in 0..n {
        for b in a + 1..n {
            let (i, dd) = positions
                .iter()
                .map(|p| (p[a] - p[b]).norm_squared())
                .enumerate()
                .fold(
                    (0, f64::INFINITY),
                    |m, (i, x)| if x < m.1 { (i, x) } else { m },
                );
            pairs.push((dd.sqrt(), a, b, i));
        }
    }
    pairs.sort_by(|x, y| x.0.total_cmp(&y.0));
    let mut best: Option<ClosestApproach> = None;
    for &(sampled, a, b, i) in &pairs {
        if best.is_some_and(|x| sampled - slack >= x.distance_m) {
            break;
        }
        let dist = |t: f64| (seg.position(a, t) - seg.position(b, t)).norm();
        let (mut lo, mut hi) = (
            times[i.saturating_sub(1)],
            times[(i + 1).min(times.len() - 1)],
        );
        // Golden-section search: the distance is smooth and has one minimum this close.
        let g = 0.5 * (5f64.sqrt() - 1.0);
        for _ in 0..40 {
            let (x1, x2) = (hi - g * (hi - lo), lo + g * (hi - lo));
            if dist(x1) < dist(x2) {
                hi = x2;
            } else {
                lo = x1;
            }
        }
        let mid = 0.5 * (lo + hi);
        let (t, dm) = if dist(mid) < sampled {
            (mid, dist(mid))
        } else {
            (times[i], sampled)
        };
        if best.is_none_or(|x| dm < x.distance_m) {
            best = Some(ClosestApproach {
                a,
                b,
                distance_m: dm,
                at_fraction: ((t - t0) / d).clamp(0.0, 1.0),
            });
        }
    }
    best
}

/// `v̇_d` sampled once per window length, so that trying several residuals of one duration
/// costs no more reference samples.
struct ReferenceGrid<'a> {
    reference: &'a ReferenceGenerator,
    t0_s: f64,
    grids: std::cell::RefCell<Vec<(f64, std::rc::Rc<Vec<V3>>)>>,
}

impl<'a> ReferenceGrid<'a> {
    fn new(reference: &'a ReferenceGenerator, t0_s: f64) -> Self {
        Self {
            reference,
            t0_s,
            grids: std::cell::RefCell::new(Vec::new()),
        }
    }

    fn over(&self, len: f64) -> std::rc::Rc<Vec<V3>> {
        let mut grids = self.grids.borrow_mut();
        if let Some((_, g)) = grids.iter().find(|(l, _)| *l == len) {
            return g.clone();
        }
        let g: std::rc::Rc<Vec<V3>> = std::rc::Rc::new(
            (0..=WINDOW_SAMPLES)
                .map(|i| {
                    let t = self.t0_s + len * i as f64 / WINDOW_SAMPLES as f64;
                    self.reference.sample(t).v_dot
                })
                .collect(),
        );
        grids.push((len, g.clone()));
        g
    }

    /// `max_j sup ‖v̇_d + δ̈_j‖` over a planned program's blend and its residual's lives,
    /// stopping as soon as it exceeds `stop_above_mps2`. The smoothstep's and the residual's
    /// bases are computed once per instant for every vehicle (they share the lives).
    fn peak_accel(&self, program: &OffsetProgram, stop_above_mps2: f64) -> f64 {
        let seg = &program.segment;
        let d = seg.duration_s();
        if d <= 0.0 {
            return 0.0;
        }
        let (from, to, residual) = match seg {
            Segment::Smooth { from, to, .. } => (from, to, None),
            Segment::Replan {
                from, to, residual, ..
            } => (from, to, Some(residual)),
        };
        let mut peak: f64 = 0.0;
        for len in std::iter::once(d).chain(seg.lives_s()) {
            let grid = self.over(len);
            for (i, a) in grid.iter().enumerate() {
                let tau = len * i as f64 / WINDOW_SAMPLES as f64;
                let curvature = smoothstep7(tau / d)[2] / (d * d);
                let basis = residual.and_then(|r| r.first()).map(|r| r.basis(2, tau));
                for j in 0..program.len() {
                    let mut accel = a + (to[j] - from[j]) * curvature;
                    if let (Some(r), Some(b)) = (residual, &basis) {
                        accel += r[j].combine(b);
                    }
                    peak = peak.max(accel.norm());
                }
                if peak > stop_above_mps2 {
                    return peak;
                }
            }
        }
        peak
    }
}

/// `max_j sup_t ‖v̇_d(t) + δ̈_j(t)‖` over a planned program (from its start), sampled.
pub fn peak_accel_program(reference: &ReferenceGenerator, program: &OffsetProgram) -> f64 {
    ReferenceGrid::new(reference, program.segment.t0_s()).peak_accel(program, f64::INFINITY)
}

/// The state-based blend of the offsets under way at `t0_s` to `to` over `duration_s` that
/// keeps (26) with the first residual lives that do ([`residual_lives`]: the value over
/// `value_life_s` or the whole blend, the rates as long or shorter), or the one that peaks
/// lowest when none does; with its peak `max_j sup ‖v̇_d + δ̈_j‖`.
pub fn replan_candidate(
    reference: &ReferenceGenerator,
    program: &OffsetProgram,
    t0_s: f64,
    to: &[V3],
    duration_s: f64,
    value_life_s: f64,
    limit_mps2: f64,
) -> (OffsetProgram, f64) {
    let grid = ReferenceGrid::new(reference, t0_s);
    let mut best: Option<(OffsetProgram, f64, bool)> = None;
    for lives in residual_lives(value_life_s, duration_s) {
        let p = program.planned_replan(t0_s, to.to_vec(), duration_s, lives);
        // A trial stops as soon as it breaks (26): its peak is then only a lower bound.
        let peak = grid.peak_accel(&p, limit_mps2);
        let fits = peak <= limit_mps2;
        if fits || best.as_ref().is_none_or(|b| peak < b.1) {
            best = Some((p, peak, fits));
        }
        if fits {
            break;
        }
    }
    let (p, peak, fits) = best.expect("at least one set of lives");
    let peak = if fits {
        peak
    } else {
        grid.peak_accel(&p, f64::INFINITY)
    };
    (p, peak)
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
        let d = min_duration_s(&r, 0.0, &square(), &line(), 2.5, LONGEST_TRANSITION_S).unwrap();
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
        let d2 =
            min_duration_s(&moving, 0.0, &square(), &line(), 2.5, LONGEST_TRANSITION_S).unwrap();
        assert!(d2 > d);
        assert!(
            min_duration_s(&r, 0.0, &square(), &square(), 2.5, LONGEST_TRANSITION_S) == Some(0.0)
        );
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

    fn next_of(p: &OffsetProgram, t0: f64, to: &[V3], lives: [f64; 4]) -> OffsetProgram {
        p.planned_replan(t0, to.to_vec(), 6.0, lives)
    }

    #[test]
    fn a_replan_starts_from_the_sampled_state_and_ends_on_its_target() {
        let r = ReferenceGenerator::new(ReferenceKind::PaperSinusoid, 2.5).unwrap();
        let mut p = OffsetProgram::fixed(square());
        p.start(10.0, line(), 8.0);
        let t0 = 13.0;
        let to = square();
        for lives in residual_lives(3.0, 6.0) {
            let next = next_of(&p, t0, &to, lives);
            let mut q = p.clone();
            q.commit(t0, next);
            for (j, target) in to.iter().enumerate() {
                let (a, b) = (p.sample(j, t0), q.sample(j, t0));
                for (x, y) in [(a.d, b.d), (a.d1, b.d1), (a.d2, b.d2), (a.d3, b.d3)] {
                    assert!((x - y).norm() < 1e-12, "join of vehicle {j} with {lives:?}");
                }
                assert_eq!(q.sample(j, t0 + 6.0).d, *target);
                let e = q.sample(j, t0 + 6.0 - 1e-7);
                assert!((e.d - target).norm() < 1e-9 && e.d1.norm() < 1e-6 && e.d3.norm() < 1e-3);
            }
            // Derivatives match differences, off the instants where an order dies out.
            let h = 1e-5;
            for t in [13.37, 15.1, 18.2] {
                for j in 0..4 {
                    let (a, b, c) = (q.sample(j, t + h), q.sample(j, t - h), q.sample(j, t));
                    assert!(((a.d - b.d) / (2.0 * h) - c.d1).norm() < 1e-6);
                    assert!(((a.d1 - b.d1) / (2.0 * h) - c.d2).norm() < 1e-6);
                    assert!(((a.d2 - b.d2) / (2.0 * h) - c.d3).norm() < 1e-5);
                    assert!(((a.d3 - b.d3) / (2.0 * h) - c.d4).norm() < 1e-3);
                }
            }
            assert_eq!(q.target(), &to[..]);
            assert_eq!(q.held_before(), &square()[..]);
            // The check's shared bases give what sampling every vehicle gives, on its instants.
            let mut windows = vec![6.0];
            windows.extend(lives.iter().copied().filter(|&l| l < 3.0));
            let brute = windows
                .iter()
                .flat_map(|&len| (0..=WINDOW_SAMPLES).map(move |i| t0 + len * i as f64 / 1024.0))
                .flat_map(|t| (0..4).map(move |j| (t, j)))
                .map(|(t, j)| (r.sample(t).v_dot + q.sample(j, t).d2).norm())
                .fold(0.0, f64::max);
            let fast = peak_accel_program(&r, &next_of(&p, t0, &to, lives));
            assert!((fast - brute).abs() < 1e-9, "{fast} vs {brute}");
        }
    }

    #[test]
    fn the_sampled_closest_approach_agrees_with_the_closed_form_on_straight_blends() {
        let mut fixed = OffsetProgram::fixed(square());
        let planned = fixed.planned_smooth(0.0, line(), 5.0);
        let exact = closest_approach(&square(), &line()).unwrap();
        let sampled = closest_approach_sampled(&planned).unwrap();
        assert_eq!((sampled.a, sampled.b), (exact.a, exact.b));
        assert!(
            (sampled.distance_m - exact.distance_m).abs() < 1e-9,
            "{sampled:?} {exact:?}"
        );
        assert!((sampled.at_fraction - fraction_of_progress(exact.at_fraction)).abs() < 1e-6);
        // Through each other: the sampled search finds the meeting too.
        let from = vec![V3::new(0.0, -2.0, 0.0), V3::new(0.0, 2.0, 0.0)];
        let to = vec![V3::new(0.0, 2.0, 0.0), V3::new(0.0, -2.0, 0.0)];
        let swap = OffsetProgram::fixed(from).planned_smooth(0.0, to, 3.0);
        let c = closest_approach_sampled(&swap).unwrap();
        assert!(
            c.distance_m < 1e-9 && (c.at_fraction - 0.5).abs() < 1e-6,
            "{c:?}"
        );
        fixed.commit(0.0, planned);
        assert!(fixed.is_moving(1.0));
    }
}
