//! The reference velocity `v_d` and its first three derivatives (docs/design.md §10).
//!
//! `F`, `Ḟ` and `Ψ1` use `v̇_d`, `v̈_d`, `v_d⁽³⁾`, so the reference is C³ and `sup ‖v̇_d‖` must keep
//! (26). A change is therefore never a step: it is a blend from the current reference to the new
//! one through the septic smoothstep, and a blend too short to keep (26) is refused with the
//! shortest acceptable duration in the error. Time is the law's own time in seconds; nothing here
//! reads a clock.

use nalgebra::Vector3;

type V3 = Vector3<f64>;

/// Largest reference speed component accepted, m/s.
pub const MAX_SPEED_MPS: f64 = 100.0;
/// Largest reference frequency accepted, rad/s.
pub const MAX_OMEGA_RADPS: f64 = 100.0;
/// Largest phase accepted, rad.
pub const MAX_PHASE_RAD: f64 = 1e6;

/// `v_d` and its derivatives at one instant.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct RefSample {
    /// `v_d`, m/s.
    pub v: V3,
    /// `v̇_d`, m/s².
    pub v_dot: V3,
    /// `v̈_d`, m/s³.
    pub v_ddot: V3,
    /// `v_d⁽³⁾`, m/s⁴.
    pub v_dddot: V3,
}

/// A reference velocity profile.
#[derive(Debug, Clone, PartialEq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[cfg_attr(feature = "serde", serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields))]
pub enum ReferenceKind {
    /// `v_d = 0`.
    Hold,
    /// A constant `v_d` (NED), m/s.
    Constant { velocity_mps: [f64; 3] },
    /// The paper's `v_d(t) = (sin 0.1t, 0.5 cos 0.1t, −1)`.
    PaperSinusoid,
    /// `v_d,i(t) = offset_i + amplitude_i sin(ω_i t + phase_i)` per NED axis.
    Sinusoid {
        offset_mps: [f64; 3],
        amplitude_mps: [f64; 3],
        omega_radps: [f64; 3],
        #[cfg_attr(feature = "serde", serde(default))]
        phase_rad: [f64; 3],
    },
}

/// Why a reference (or a change of reference) is refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ReferenceError {
    #[error("reference has a non-finite parameter")]
    NonFinite,
    #[error(
        "reference {what} = {value} is out of range: speeds within ±{MAX_SPEED_MPS} m/s, \
         frequencies within ±{MAX_OMEGA_RADPS} rad/s, phases within ±{MAX_PHASE_RAD} rad"
    )]
    OutOfRange { what: &'static str, value: f64 },
    #[error(
        "reference needs sup‖v̇_d‖ = {sup_mps2:.4} m/s², above the {limit_mps2:.4} m/s² that \
         condition (26) leaves with the configured margin"
    )]
    TooFast { sup_mps2: f64, limit_mps2: f64 },
    #[error(
        "a {requested_s:.3} s transition is too short: it would need sup‖v̇_d‖ = {sup_mps2:.4} m/s² \
         (limit {limit_mps2:.4} m/s² from (26)); the shortest acceptable is {minimum_s:.3} s"
    )]
    BlendTooShort {
        requested_s: f64,
        minimum_s: f64,
        sup_mps2: f64,
        limit_mps2: f64,
    },
    #[error("transition duration {0} s must be finite and > 0")]
    BadDuration(f64),
    #[error("no transition shorter than {0:.0} s keeps (26) for this change")]
    Unreachable(f64),
    #[error("a reference blend is under way until t_law = {until_s:.2} s; try again then")]
    BlendInProgress { until_s: f64 },
}

impl ReferenceKind {
    /// As a general sinusoid (every kind is one).
    fn as_sinusoid(&self) -> ([f64; 3], [f64; 3], [f64; 3], [f64; 3]) {
        match *self {
            ReferenceKind::Hold => ([0.0; 3], [0.0; 3], [0.0; 3], [0.0; 3]),
            ReferenceKind::Constant { velocity_mps } => {
                (velocity_mps, [0.0; 3], [0.0; 3], [0.0; 3])
            }
            ReferenceKind::PaperSinusoid => (
                [0.0, 0.0, -1.0],
                [1.0, 0.5, 0.0],
                [0.1, 0.1, 0.1],
                [0.0, std::f64::consts::FRAC_PI_2, 0.0],
            ),
            ReferenceKind::Sinusoid {
                offset_mps,
                amplitude_mps,
                omega_radps,
                phase_rad,
            } => (offset_mps, amplitude_mps, omega_radps, phase_rad),
        }
    }

    pub fn is_finite(&self) -> bool {
        let (o, a, w, p) = self.as_sinusoid();
        o.iter()
            .chain(&a)
            .chain(&w)
            .chain(&p)
            .all(|x| x.is_finite())
    }

    /// `v_d(t)` and its derivatives.
    pub fn sample(&self, t_s: f64) -> RefSample {
        if let ReferenceKind::PaperSinusoid = self {
            // Written out rather than through the phase so that it is the paper's formula
            // to the last bit.
            let (s, c) = (0.1 * t_s).sin_cos();
            return RefSample {
                v: V3::new(s, 0.5 * c, -1.0),
                v_dot: V3::new(0.1 * c, -0.05 * s, 0.0),
                v_ddot: V3::new(-0.01 * s, -0.005 * c, 0.0),
                v_dddot: V3::new(-0.001 * c, 0.0005 * s, 0.0),
            };
        }
        let (o, a, w, p) = self.as_sinusoid();
        let mut r = RefSample::default();
        for i in 0..3 {
            let (s, c) = (w[i] * t_s + p[i]).sin_cos();
            let (ai, wi) = (a[i], w[i]);
            r.v[i] = o[i] + ai * s;
            r.v_dot[i] = ai * wi * c;
            r.v_ddot[i] = -ai * wi * wi * s;
            r.v_dddot[i] = -ai * wi * wi * wi * c;
        }
        r
    }

    /// `sup_t ‖v̇_d(t)‖`: exact when the moving axes share one frequency (the paper's case gives
    /// 0.1), otherwise the sum of the per-frequency suprema, an upper bound that is exact for
    /// incommensurate frequencies.
    pub fn sup_accel_mps2(&self) -> f64 {
        let (_, a, w, p) = self.as_sinusoid();
        let mut groups: Vec<(f64, f64, f64, f64)> = Vec::new();
        for i in 0..3 {
            let c = a[i] * w[i];
            if c == 0.0 {
                continue;
            }
            // v̇_i² = c² cos²(ω t + φ) = ½ c² (1 + cos(2ωt + 2φ)): add phasors of equal ω.
            let (re, im) = ((2.0 * p[i]).cos() * c * c, (2.0 * p[i]).sin() * c * c);
            match groups.iter_mut().find(|g| g.0 == w[i].abs()) {
                Some(g) => {
                    g.1 += c * c;
                    g.2 += re;
                    g.3 += im;
                }
                None => groups.push((w[i].abs(), c * c, re, im)),
            }
        }
        groups
            .iter()
            .map(|&(_, sum, re, im)| (0.5 * sum + 0.5 * (re * re + im * im).sqrt()).sqrt())
            .sum()
    }
}

/// The septic smoothstep `s(x) = 35x⁴ − 84x⁵ + 70x⁶ − 20x⁷` and its first three derivatives,
/// all zero at both ends beyond the value: C³ joins.
#[inline]
pub fn smoothstep7(x: f64) -> [f64; 4] {
    if x <= 0.0 {
        return [0.0; 4];
    }
    if x >= 1.0 {
        return [1.0, 0.0, 0.0, 0.0];
    }
    let x2 = x * x;
    let x3 = x2 * x;
    let y = 1.0 - x;
    [
        x2 * x2 * (35.0 - 84.0 * x + 70.0 * x2 - 20.0 * x3),
        140.0 * x3 * y * y * y,
        420.0 * x2 * y * y * (1.0 - 2.0 * x),
        840.0 * x * y * (1.0 - 5.0 * x + 5.0 * x2),
    ]
}

/// Peak of `s'`: `35/16`.
pub const SMOOTHSTEP7_PEAK_SLOPE: f64 = 35.0 / 16.0;

/// Peak of `|s''|` (at `x = ½ ± 1/√20`): `84 / (5√5)`.
pub const SMOOTHSTEP7_PEAK_CURVATURE: f64 = 7.513_188_404_399_293;

/// [`smoothstep7`] with its fourth derivative `s⁗ = 840 (1 − 12x + 30x² − 20x³)` as well, which
/// the torque law needs of an offset blend (`δ⁗` enters `v_dj⁽³⁾`). `s⁗` jumps at both ends: it
/// is bounded, which is all the paper asks of `v_d⁽³⁾`.
#[inline]
pub fn smoothstep7_d4(x: f64) -> [f64; 5] {
    let [s, s1, s2, s3] = smoothstep7(x);
    let s4 = if x > 0.0 && x < 1.0 {
        840.0 * (1.0 - 12.0 * x + 30.0 * x * x - 20.0 * x * x * x)
    } else {
        0.0
    };
    [s, s1, s2, s3, s4]
}

#[derive(Debug, Clone, PartialEq)]
enum Program {
    Base(ReferenceKind),
    Blend {
        from: Box<Program>,
        to: ReferenceKind,
        t0_s: f64,
        duration_s: f64,
    },
}

impl Program {
    fn sample(&self, t_s: f64) -> RefSample {
        match self {
            Program::Base(k) => k.sample(t_s),
            Program::Blend {
                from,
                to,
                t0_s,
                duration_s,
            } => {
                let b = to.sample(t_s);
                if t_s >= t0_s + duration_s {
                    return b;
                }
                let a = from.sample(t_s);
                if t_s <= *t0_s {
                    return a;
                }
                let d = *duration_s;
                let [s, s1, s2, s3] = smoothstep7((t_s - t0_s) / d);
                let (s1, s2, s3) = (s1 / d, s2 / (d * d), s3 / (d * d * d));
                let dv = b.v - a.v;
                let dv1 = b.v_dot - a.v_dot;
                let dv2 = b.v_ddot - a.v_ddot;
                let dv3 = b.v_dddot - a.v_dddot;
                // Leibniz rule on v = a + s (b − a).
                RefSample {
                    v: a.v + dv * s,
                    v_dot: a.v_dot + dv * s1 + dv1 * s,
                    v_ddot: a.v_ddot + dv * s2 + dv1 * (2.0 * s1) + dv2 * s,
                    v_dddot: a.v_dddot + dv * s3 + dv1 * (3.0 * s2) + dv2 * (3.0 * s1) + dv3 * s,
                }
            }
        }
    }

    fn end_s(&self) -> f64 {
        match self {
            Program::Base(_) => f64::NEG_INFINITY,
            Program::Blend {
                t0_s, duration_s, ..
            } => t0_s + duration_s,
        }
    }
}

/// Samples per blend window when measuring its peak `‖v̇_d‖`.
const BLEND_SAMPLES: usize = 2048;

/// A reference that changes only through C³ blends that keep (26).
#[derive(Debug, Clone, PartialEq)]
pub struct ReferenceGenerator {
    program: Program,
    target: ReferenceKind,
    limit_mps2: f64,
}

impl ReferenceGenerator {
    /// Starts on `kind`; `limit_mps2` is the largest `sup ‖v̇_d‖` allowed (from (26), with margin).
    pub fn new(kind: ReferenceKind, limit_mps2: f64) -> Result<Self, ReferenceError> {
        check_kind(&kind, limit_mps2)?;
        Ok(Self {
            program: Program::Base(kind.clone()),
            target: kind,
            limit_mps2,
        })
    }

    pub fn sample(&self, t_s: f64) -> RefSample {
        self.program.sample(t_s)
    }

    /// The reference being blended to (or held).
    pub fn target(&self) -> &ReferenceKind {
        &self.target
    }

    pub fn limit_mps2(&self) -> f64 {
        self.limit_mps2
    }

    /// True while a blend is under way at `t_s`.
    pub fn is_blending(&self, t_s: f64) -> bool {
        t_s < self.program.end_s()
    }

    /// `(start, duration)` of the newest blend, if one is under way at `t_s`.
    pub fn blend_window(&self, t_s: f64) -> Option<(f64, f64)> {
        match &self.program {
            Program::Blend {
                t0_s, duration_s, ..
            } if t_s < t0_s + duration_s => Some((*t0_s, *duration_s)),
            _ => None,
        }
    }

    /// `sup ‖v̇_d‖` of everything this generator can still produce from `t_s` on.
    pub fn sup_accel_mps2(&self, t_s: f64) -> f64 {
        let window = match &self.program {
            Program::Blend {
                t0_s, duration_s, ..
            } if t_s < t0_s + duration_s => {
                peak_accel(&self.program, t_s.max(*t0_s), t0_s + duration_s)
            }
            _ => 0.0,
        };
        window.max(self.target.sup_accel_mps2())
    }

    /// Drops blends that ended before `t_s` so the program does not grow.
    pub fn prune(&mut self, t_s: f64) {
        if t_s >= self.program.end_s() && matches!(self.program, Program::Blend { .. }) {
            self.program = Program::Base(self.target.clone());
        }
    }

    /// Starts a blend at `t_s` from the current reference (itself possibly mid-blend) to `to`,
    /// lasting `duration_s`, or the shortest acceptable duration (rounded up, at least 1 s)
    /// when `None`. Returns the duration used.
    pub fn request(
        &mut self,
        t_s: f64,
        to: ReferenceKind,
        duration_s: Option<f64>,
    ) -> Result<f64, ReferenceError> {
        check_kind(&to, self.limit_mps2)?;
        self.prune(t_s);
        let minimum_s = self.min_blend_duration_s(t_s, &to)?;
        let d = match duration_s {
            Some(d) if !(d.is_finite() && d > 0.0) => return Err(ReferenceError::BadDuration(d)),
            Some(d) => {
                if d < minimum_s {
                    let sup = peak_accel(&self.blended(t_s, &to, d), t_s, t_s + d);
                    if sup > self.limit_mps2 {
                        return Err(ReferenceError::BlendTooShort {
                            requested_s: d,
                            minimum_s,
                            sup_mps2: sup,
                            limit_mps2: self.limit_mps2,
                        });
                    }
                }
                d
            }
            None => (minimum_s * 1.1).max(1.0).ceil(),
        };
        self.program = self.blended(t_s, &to, d);
        self.target = to;
        Ok(d)
    }

    /// The shortest blend from the current reference at `t_s` to `to` that keeps
    /// `sup ‖v̇_d‖ ≤ limit` over the blend (to 0.1 %).
    pub fn min_blend_duration_s(
        &self,
        t_s: f64,
        to: &ReferenceKind,
    ) -> Result<f64, ReferenceError> {
        const LONGEST_S: f64 = 3600.0;
        let fits = |d: f64| peak_accel(&self.blended(t_s, to, d), t_s, t_s + d) <= self.limit_mps2;
        // A first guess from the velocity jump alone: ‖Δv‖ s'_max / D.
        let jump = (to.sample(t_s).v - self.sample(t_s).v).norm();
        let mut hi = (jump * SMOOTHSTEP7_PEAK_SLOPE / self.limit_mps2).max(1e-3);
        while !fits(hi) {
            hi *= 2.0;
            if hi > LONGEST_S {
                return Err(ReferenceError::Unreachable(LONGEST_S));
            }
        }
        let mut lo = 0.0;
        while hi - lo > 1e-3 * hi {
            let mid = 0.5 * (lo + hi);
            if fits(mid) {
                hi = mid;
            } else {
                lo = mid;
            }
        }
        Ok(hi)
    }

    fn blended(&self, t_s: f64, to: &ReferenceKind, d: f64) -> Program {
        Program::Blend {
            from: Box::new(self.program.clone()),
            to: to.clone(),
            t0_s: t_s,
            duration_s: d,
        }
    }
}

fn check_kind(kind: &ReferenceKind, limit_mps2: f64) -> Result<(), ReferenceError> {
    if !kind.is_finite() {
        return Err(ReferenceError::NonFinite);
    }
    let (o, a, w, p) = kind.as_sinusoid();
    for (what, xs, max) in [
        ("offset/velocity", o, MAX_SPEED_MPS),
        ("amplitude", a, MAX_SPEED_MPS),
        ("omega", w, MAX_OMEGA_RADPS),
        ("phase", p, MAX_PHASE_RAD),
    ] {
        if let Some(&value) = xs.iter().find(|x| x.abs() > max) {
            return Err(ReferenceError::OutOfRange { what, value });
        }
    }
    // Offset plus amplitude is the largest speed the reference reaches on an axis.
    if let Some(i) = (0..3).find(|&i| o[i].abs() + a[i].abs() > MAX_SPEED_MPS) {
        return Err(ReferenceError::OutOfRange {
            what: "peak speed",
            value: o[i].abs() + a[i].abs(),
        });
    }
    let sup = kind.sup_accel_mps2();
    if sup > limit_mps2 {
        return Err(ReferenceError::TooFast {
            sup_mps2: sup,
            limit_mps2,
        });
    }
    Ok(())
}

/// Largest `‖v̇_d‖` over `[t0, t1]`, sampled.
fn peak_accel(p: &Program, t0_s: f64, t1_s: f64) -> f64 {
    (0..=BLEND_SAMPLES)
        .map(|i| {
            let t = t0_s + (t1_s - t0_s) * (i as f64) / (BLEND_SAMPLES as f64);
            p.sample(t).v_dot.norm()
        })
        .fold(0.0, f64::max)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn fd_check(sample: impl Fn(f64) -> RefSample, t: f64) {
        let h = 1e-5;
        let (p, m, c) = (sample(t + h), sample(t - h), sample(t));
        let tol = |x: &V3| 1e-6 * (1.0 + x.norm());
        assert!(
            ((p.v - m.v) / (2.0 * h) - c.v_dot).norm() < tol(&c.v_dot),
            "v̇ at {t}"
        );
        assert!(
            ((p.v_dot - m.v_dot) / (2.0 * h) - c.v_ddot).norm() < tol(&c.v_ddot),
            "v̈ at {t}"
        );
        assert!(
            ((p.v_ddot - m.v_ddot) / (2.0 * h) - c.v_dddot).norm() < tol(&c.v_dddot),
            "v⃛ at {t}"
        );
    }

    #[test]
    fn paper_sinusoid_is_the_paper_formula_and_sup_is_0_1() {
        let r = ReferenceKind::PaperSinusoid.sample(3.0);
        let x = 0.1 * 3.0f64;
        assert_eq!(r.v, V3::new(x.sin(), 0.5 * x.cos(), -1.0));
        assert!((ReferenceKind::PaperSinusoid.sup_accel_mps2() - 0.1).abs() < 1e-15);
        for t in [0.0, 1.0, 17.0] {
            fd_check(|s| ReferenceKind::PaperSinusoid.sample(s), t);
        }
        // The general sinusoid with the paper's parameters agrees.
        let (o, a, w, p) = ReferenceKind::PaperSinusoid.as_sinusoid();
        let gen = ReferenceKind::Sinusoid {
            offset_mps: o,
            amplitude_mps: a,
            omega_radps: w,
            phase_rad: p,
        };
        assert!((gen.sample(4.2).v - ReferenceKind::PaperSinusoid.sample(4.2).v).norm() < 1e-15);
    }

    #[test]
    fn smoothstep_fourth_derivative_and_peak_curvature() {
        let h = 1e-5;
        for x in [0.1, 0.37, 0.5, 0.8] {
            let n = (smoothstep7(x + h)[3] - smoothstep7(x - h)[3]) / (2.0 * h);
            assert!((smoothstep7_d4(x)[4] - n).abs() < 1e-4, "x={x}");
        }
        let peak = (0..=100_000)
            .map(|i| smoothstep7(i as f64 / 100_000.0)[2].abs())
            .fold(0.0, f64::max);
        assert!((peak - SMOOTHSTEP7_PEAK_CURVATURE).abs() < 1e-6, "{peak}");
    }

    #[test]
    fn smoothstep_is_c3_with_peak_slope_35_over_16() {
        let [s, s1, s2, s3] = smoothstep7(0.5);
        assert!((s - 0.5).abs() < 1e-15 && (s1 - SMOOTHSTEP7_PEAK_SLOPE).abs() < 1e-13);
        assert!(s2.abs() < 1e-12);
        assert!(s3 < 0.0);
        for x in [1e-9, 1.0 - 1e-9] {
            let [_, d1, d2, d3] = smoothstep7(x);
            assert!(d1.abs() < 1e-6 && d2.abs() < 1e-6 && d3.abs() < 1e-5);
        }
    }

    #[test]
    fn blend_between_any_two_kinds_is_c3_and_keeps_the_limit() {
        let kinds = [
            ReferenceKind::Hold,
            ReferenceKind::Constant {
                velocity_mps: [2.0, -1.0, 0.5],
            },
            ReferenceKind::PaperSinusoid,
            ReferenceKind::Sinusoid {
                offset_mps: [0.0, 1.0, 0.0],
                amplitude_mps: [0.5, 0.0, 0.3],
                omega_radps: [0.4, 0.0, 0.9],
                phase_rad: [0.0, 0.0, 1.0],
            },
        ];
        let limit = Gains26::limit();
        for a in &kinds {
            for b in &kinds {
                let mut g = ReferenceGenerator::new(a.clone(), limit).unwrap();
                let d = g.request(10.0, b.clone(), None).unwrap();
                for t in [
                    9.0,
                    10.0 + 0.1 * d,
                    10.0 + 0.5 * d,
                    10.0 + 0.97 * d,
                    10.0 + d + 1.0,
                ] {
                    fd_check(|s| g.sample(s), t);
                }
                // Continuity of every derivative across both joins.
                for t in [10.0, 10.0 + d] {
                    let (l, r) = (g.sample(t - 1e-9), g.sample(t + 1e-9));
                    assert!(
                        (l.v_dddot - r.v_dddot).norm() < 1e-5,
                        "{a:?} -> {b:?} at {t}"
                    );
                }
                assert!(g.sup_accel_mps2(10.0) <= limit * 1.0001);
                assert_eq!(g.target(), b);
            }
        }
    }

    #[test]
    fn too_short_blend_is_refused_with_the_minimum_duration() {
        let limit = Gains26::limit();
        let mut g = ReferenceGenerator::new(ReferenceKind::Hold, limit).unwrap();
        let to = ReferenceKind::Constant {
            velocity_mps: [5.0, 0.0, 0.0],
        };
        let err = g.request(0.0, to.clone(), Some(1.0)).unwrap_err();
        let ReferenceError::BlendTooShort { minimum_s, .. } = err else {
            panic!("{err}");
        };
        // Constant to constant: D_min = ‖Δv‖ (35/16) / limit.
        let expect = 5.0 * SMOOTHSTEP7_PEAK_SLOPE / limit;
        assert!(
            (minimum_s - expect).abs() < 2e-3 * expect,
            "{minimum_s} vs {expect}"
        );
        assert!(err.to_string().contains("shortest acceptable"));
        // Nothing changed on refusal.
        assert_eq!(g.target(), &ReferenceKind::Hold);
        assert_eq!(g.sample(0.5).v, V3::zeros());
        let d = g.request(0.0, to, Some(minimum_s * 1.01)).unwrap();
        assert!((d - minimum_s * 1.01).abs() < 1e-12);
    }

    #[test]
    fn too_fast_reference_and_bad_input_are_refused() {
        let fast = ReferenceKind::Sinusoid {
            offset_mps: [0.0; 3],
            amplitude_mps: [10.0, 0.0, 0.0],
            omega_radps: [1.0, 0.0, 0.0],
            phase_rad: [0.0; 3],
        };
        assert!(matches!(
            ReferenceGenerator::new(fast.clone(), 2.5),
            Err(ReferenceError::TooFast { .. })
        ));
        let mut g = ReferenceGenerator::new(ReferenceKind::Hold, 2.5).unwrap();
        assert!(matches!(
            g.request(0.0, fast, None),
            Err(ReferenceError::TooFast { .. })
        ));
        let nan = ReferenceKind::Constant {
            velocity_mps: [f64::NAN, 0.0, 0.0],
        };
        assert_eq!(g.request(0.0, nan, None), Err(ReferenceError::NonFinite));
        assert_eq!(
            g.request(0.0, ReferenceKind::PaperSinusoid, Some(-1.0)),
            Err(ReferenceError::BadDuration(-1.0))
        );
    }

    #[test]
    fn a_blend_can_start_mid_blend_and_prune_collapses_it() {
        let mut g = ReferenceGenerator::new(ReferenceKind::Hold, 2.5).unwrap();
        g.request(
            0.0,
            ReferenceKind::Constant {
                velocity_mps: [3.0, 0.0, 0.0],
            },
            Some(5.0),
        )
        .unwrap();
        let d = g
            .request(
                2.0,
                ReferenceKind::Constant {
                    velocity_mps: [0.0, 3.0, 0.0],
                },
                None,
            )
            .unwrap();
        for t in [2.0 + 0.01 * d, 2.0 + 0.3 * d, 4.9] {
            fd_check(|s| g.sample(s), t);
        }
        assert!(g.sup_accel_mps2(2.0) <= 2.5 * 1.0001);
        g.prune(2.0 + d + 0.1);
        assert!(!g.is_blending(2.0 + d + 0.1));
        assert_eq!(g.sample(100.0).v, V3::new(0.0, 3.0, 0.0));
    }

    /// Table I's (26) limit with a 10 % margin.
    struct Gains26;
    impl Gains26 {
        fn limit() -> f64 {
            0.9 * super::super::gains::Gains::paper().v_d_dot_limit_mps2()
        }
    }
}
