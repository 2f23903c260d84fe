//! The reference velocity `v_d` and its first three derivatives (docs/design.md §10).
//!
//! `F`, `Ḟ` and `Ψ1` use `v̇_d`, `v̈_d`, `v_d⁽³⁾`, so the reference is C³ and `sup ‖v̇_d‖` must keep
//! (26). A change is therefore never a step: from a steady reference it is a blend to the new one
//! through the septic smoothstep; during a blend it starts from the sampled current value and
//! derivatives (a degree-7 Hermite residual), so the program never nests and a request costs the
//! same whatever came before. A blend too short to keep (26) is refused with the shortest
//! acceptable duration in the error, one longer than the configured maximum is refused, and a
//! blend under way can be cancelled. Changes are planned (pure, all the sampling) and committed
//! (cheap) separately. Time is the law's own time in seconds; nothing here reads a clock.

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
#[cfg_attr(
    feature = "serde",
    serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)
)]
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
    #[error(
        "a {requested_s:.3} s transition from the blend under way would need sup‖v̇_d‖ = \
         {sup_mps2:.4} m/s² (limit {limit_mps2:.4} m/s² from (26)): it carries that blend's rates \
         too far; {minimum_s:.3} s keeps (26)"
    )]
    NoFitFromBlend {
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
    #[error(
        "transition_s = {requested_s} s is longer than the maximum transition of {max_s} s \
         (max_transition_s)"
    )]
    TooLong { requested_s: f64, max_s: f64 },
    #[error("max_transition_s = {0} must be finite and in (0, {LONGEST_MAX_TRANSITION_S}] s")]
    BadMaximum(f64),
    #[error("no reference blend is under way: nothing to cancel")]
    NothingToCancel,
    #[error(
        "the reference change was planned on revision {planned_on}, the generator is at \
         {revision}: plan it again"
    )]
    Stale { planned_on: u64, revision: u64 },
    #[error(
        "the reference change was to start at t_law = {t_start_s:.3} s, already passed \
         (t_law = {t_now_s:.3} s): plan it again"
    )]
    StartPassed { t_start_s: f64, t_now_s: f64 },
    #[error("a reference change starts at t_law = {starts_s:.3} s; try again then")]
    Pending { starts_s: f64 },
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
        #[cfg(test)]
        tests::KIND_SAMPLES.with(|c| c.set(c.get() + 1));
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

/// Coefficients, in ascending powers of `x`, of the degree-7 Hermite basis on `[0, 1]`:
/// `H_k(x) = x^k/k! (1 − x)⁴ Σ_{i=0}^{3−k} C(3+i, i) x^i`, so that `H_k⁽ᵐ⁾(0) = [k = m]` and
/// `H_k⁽ᵐ⁾(1) = 0` for `m = 0..3`. `H_0 = 1 − s` with `s` the septic smoothstep.
const HERMITE7: [[f64; 8]; 4] = [
    [1.0, 0.0, 0.0, 0.0, -35.0, 84.0, -70.0, 20.0],
    [0.0, 1.0, 0.0, 0.0, -20.0, 45.0, -36.0, 10.0],
    [0.0, 0.0, 0.5, 0.0, -5.0, 10.0, -7.5, 2.0],
    [
        0.0,
        0.0,
        0.0,
        1.0 / 6.0,
        -2.0 / 3.0,
        1.0,
        -2.0 / 3.0,
        1.0 / 6.0,
    ],
];

/// `H_k⁽ᵐ⁾(x)` for `k = 0..3` (rows) and `m = 0..4` (columns): all zero from `x = 1` on, and
/// the values at `x = 0` below it. Like `s⁗`, `H_k⁗` jumps at both ends and is bounded.
pub fn hermite7(x: f64) -> [[f64; 5]; 4] {
    std::array::from_fn(|k| hermite7_row(k, x))
}

/// One row of [`hermite7`]: `H_k⁽ᵐ⁾(x)` for `m = 0..4`.
fn hermite7_row(k: usize, x: f64) -> [f64; 5] {
    if x >= 1.0 {
        return [0.0; 5];
    }
    std::array::from_fn(|m| hermite7_derivative(k, m, x.max(0.0)))
}

/// `[m][k][p]`: the coefficient of `x^p` in `H_k⁽ᵐ⁾`, that is `c_{p+m} (p+m)!/p!`.
const HERMITE7_DERIVATIVES: [[[f64; 8]; 4]; 5] = {
    let mut t = [[[0.0; 8]; 4]; 5];
    let mut m = 0;
    while m < 5 {
        let mut k = 0;
        while k < 4 {
            let mut i = m;
            while i < 8 {
                let mut falling = 1.0;
                let mut f = i - m + 1;
                while f <= i {
                    falling *= f as f64;
                    f += 1;
                }
                t[m][k][i - m] = HERMITE7[k][i] * falling;
                i += 1;
            }
            k += 1;
        }
        m += 1;
    }
    t
};

/// `H_k⁽ᵐ⁾(x)` by Horner.
#[inline]
fn hermite7_derivative(k: usize, m: usize, x: f64) -> f64 {
    HERMITE7_DERIVATIVES[m][k][..8 - m]
        .iter()
        .rev()
        .fold(0.0, |acc, c| acc * x + c)
}

/// A C³ residual that starts at a sampled value and three derivatives `e_0..e_3` and dies out:
/// `h(τ) = Σ_k e_k L_k^k H_k(τ/L_k)`, order `k` living `L_k` seconds. Since `H_k⁽ᵐ⁾(0) = [k = m]`
/// whatever `L_k`, each order may die out on its own time scale: the value over the blend, the
/// rates sooner, so that rates sampled from a brisk blend are not carried through a long one.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Residual {
    scaled: [V3; 4],
    life_s: [f64; 4],
}

impl Residual {
    /// Value and derivatives `e` at `τ = 0`; every life finite and > 0.
    pub fn new(e: [V3; 4], life_s: [f64; 4]) -> Self {
        let scaled = std::array::from_fn(|k| e[k] * life_s[k].powi(k as i32));
        Self { scaled, life_s }
    }

    /// How long each order lives, s.
    pub fn life_s(&self) -> [f64; 4] {
        self.life_s
    }

    /// When the last order has died out, s after the start.
    pub fn end_s(&self) -> f64 {
        self.life_s.iter().copied().fold(0.0, f64::max)
    }

    /// `h⁽ᵐ⁾(τ)` for `m = 0..4` (`h⁗` bounded, jumping where an order dies out).
    pub fn at(&self, tau_s: f64) -> [V3; 5] {
        let mut out = [V3::zeros(); 5];
        for (k, (scaled, &l)) in self.scaled.iter().zip(&self.life_s).enumerate() {
            if tau_s >= l {
                continue;
            }
            let h = hermite7_row(k, tau_s / l);
            let mut scale = 1.0;
            for (o, hm) in out.iter_mut().zip(h) {
                *o += scaled * (hm / scale);
                scale *= l;
            }
        }
        out
    }

    /// `h'(τ)` alone, the part of the reference's (26) check.
    pub fn rate(&self, tau_s: f64) -> V3 {
        self.derivative(1, tau_s)
    }

    /// `h⁽ᵐ⁾(τ)` alone (`m ≤ 4`).
    pub fn derivative(&self, m: usize, tau_s: f64) -> V3 {
        self.combine(&self.basis(m, tau_s))
    }

    /// `H_k⁽ᵐ⁾(τ/L_k) / L_k^m` for each order: what [`Self::combine`] weighs. Residuals with the
    /// same lives share it, so a check over many vehicles computes it once per instant.
    pub fn basis(&self, m: usize, tau_s: f64) -> [f64; 4] {
        std::array::from_fn(|k| {
            let l = self.life_s[k];
            if tau_s >= l {
                0.0
            } else {
                hermite7_derivative(k, m, (tau_s / l).max(0.0)) / l.powi(m as i32)
            }
        })
    }

    /// `Σ_k e_k L_k^k basis_k`.
    pub fn combine(&self, basis: &[f64; 4]) -> V3 {
        self.scaled
            .iter()
            .zip(basis)
            .fold(V3::zeros(), |acc, (c, b)| acc + c * *b)
    }
}

/// The lives a residual of a blend lasting `duration_s` is tried with, in order: the value over
/// `value_s` (at most `duration_s`), then over `duration_s`; for each, the rates as long, then
/// half as long, and so on down to a 32nd. The rates of a brisk blend under way (large `v̈_d`,
/// `v_d⁽³⁾`) carried over a long life would break (26): they must die out sooner.
pub fn residual_lives(value_s: f64, duration_s: f64) -> impl Iterator<Item = [f64; 4]> {
    let first = value_s.min(duration_s);
    let values = if first < duration_s {
        vec![first, duration_s]
    } else {
        vec![duration_s]
    };
    values.into_iter().flat_map(|v| {
        [1.0, 0.5, 0.25, 0.125, 0.0625, 0.03125]
            .into_iter()
            .map(move |f| {
                let r = v * f;
                [v, r, r, r]
            })
    })
}

/// How a cancel ends a transition under way (docs/design.md §10 and §12.6). Either way the
/// cancel is a state-based blend from the sampled value and derivatives at the cancel.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[cfg_attr(feature = "serde", serde(rename_all = "snake_case"))]
pub enum CancelMode {
    /// Come to rest where the transition is at the cancel: the value sampled then becomes the
    /// one held (the reference the constant `v_d(t0)`, the offsets `δ_j(t0)`). The blend
    /// starts with the transition's rate, so it passes beyond that value and comes back.
    Hold,
    /// Go back to what was held before the transition began (before the first of a chain of
    /// changes made mid-blend).
    Revert,
}

/// One piece of the reference program, in effect from its start time on.
#[derive(Debug, Clone, PartialEq)]
enum Shape {
    Steady(ReferenceKind),
    /// `v = a + s(x) (b − a)` from a steady `a`: the blend every change from rest uses.
    Blend {
        from: ReferenceKind,
        to: ReferenceKind,
        t0_s: f64,
        duration_s: f64,
    },
    /// A change made during a blend: `v = a + s(x) (b − a) + h(t − t0)` with `a` the target of
    /// the blend it replaces and `h` the [`Residual`] whose value and first three derivatives
    /// start at those of (current − a) at `t0` and die out within `duration_s`. C³ at both
    /// joins, and it keeps only the sampled state of the blend it replaces, never the blend.
    Replan {
        from: ReferenceKind,
        to: ReferenceKind,
        residual: Residual,
        t0_s: f64,
        duration_s: f64,
    },
}

impl Shape {
    fn t0_s(&self) -> f64 {
        match self {
            Shape::Steady(_) => f64::NEG_INFINITY,
            Shape::Blend { t0_s, .. } | Shape::Replan { t0_s, .. } => *t0_s,
        }
    }

    fn end_s(&self) -> f64 {
        match self {
            Shape::Steady(_) => f64::NEG_INFINITY,
            Shape::Blend {
                t0_s, duration_s, ..
            }
            | Shape::Replan {
                t0_s, duration_s, ..
            } => t0_s + duration_s,
        }
    }

    /// The windows a (26) check samples from `t_s` on: the blend, and each life of the residual
    /// under half of it, so that a short life is resolved as finely as the blend.
    fn windows(&self, t_s: f64) -> Vec<(f64, f64)> {
        let from = t_s.max(self.t0_s());
        let mut ends = vec![self.end_s()];
        if let Shape::Replan {
            residual,
            t0_s,
            duration_s,
            ..
        } = self
        {
            for l in residual.life_s() {
                if l < 0.5 * duration_s && !ends.contains(&(t0_s + l)) {
                    ends.push(t0_s + l);
                }
            }
        }
        ends.into_iter()
            .filter(|&b| from < b)
            .map(|b| (from, b))
            .collect()
    }

    /// Largest `‖v̇_d‖` from `t_s` to the end of the shape, sampled.
    fn peak_accel_from(&self, t_s: f64) -> f64 {
        self.windows(t_s)
            .into_iter()
            .map(|(a, b)| peak_accel(|t| self.sample(t), a, b))
            .fold(0.0, f64::max)
    }

    fn sample(&self, t_s: f64) -> RefSample {
        match self {
            Shape::Steady(k) => k.sample(t_s),
            Shape::Blend {
                from,
                to,
                t0_s,
                duration_s,
            } => smooth_blend(from, to, *t0_s, *duration_s, t_s),
            Shape::Replan {
                from,
                to,
                residual,
                t0_s,
                duration_s,
            } => {
                let mut r = smooth_blend(from, to, *t0_s, *duration_s, t_s);
                if t_s < t0_s + duration_s {
                    let h = residual.at(t_s - t0_s);
                    r.v += h[0];
                    r.v_dot += h[1];
                    r.v_ddot += h[2];
                    r.v_dddot += h[3];
                }
                r
            }
        }
    }
}

/// `v = a + s(x) (b − a)`, `x = (t − t0)/D`, and its derivatives by Leibniz's rule: `a` before
/// the blend, `b` after it.
fn smooth_blend(
    from: &ReferenceKind,
    to: &ReferenceKind,
    t0_s: f64,
    duration_s: f64,
    t_s: f64,
) -> RefSample {
    let b = to.sample(t_s);
    if t_s >= t0_s + duration_s {
        return b;
    }
    let a = from.sample(t_s);
    if t_s <= t0_s {
        return a;
    }
    let d = duration_s;
    let [s, s1, s2, s3] = smoothstep7((t_s - t0_s) / d);
    let (s1, s2, s3) = (s1 / d, s2 / (d * d), s3 / (d * d * d));
    let dv = b.v - a.v;
    let dv1 = b.v_dot - a.v_dot;
    let dv2 = b.v_ddot - a.v_ddot;
    let dv3 = b.v_dddot - a.v_dddot;
    RefSample {
        v: a.v + dv * s,
        v_dot: a.v_dot + dv * s1 + dv1 * s,
        v_ddot: a.v_ddot + dv * s2 + dv1 * (2.0 * s1) + dv2 * s,
        v_dddot: a.v_dddot + dv * s3 + dv1 * (3.0 * s2) + dv2 * (3.0 * s1) + dv3 * s,
    }
}

/// The reference over law time: one shape, and the one it replaced only until the newer
/// starts (a change committed a little before its start time). Never deeper than that,
/// whatever the history of requests.
#[derive(Debug, Clone, PartialEq)]
struct Program {
    shape: Shape,
    prior: Option<Shape>,
}

impl Program {
    fn sample(&self, t_s: f64) -> RefSample {
        match &self.prior {
            Some(p) if t_s < self.shape.t0_s() => p.sample(t_s),
            _ => self.shape.sample(t_s),
        }
    }
}

/// Samples per blend window when measuring its peak `‖v̇_d‖`.
const BLEND_SAMPLES: usize = 2048;

/// The longest transition accepted unless configured otherwise, s.
pub const DEFAULT_MAX_TRANSITION_S: f64 = 600.0;

/// The longest maximum that may be configured, s.
pub const LONGEST_MAX_TRANSITION_S: f64 = 3600.0;

/// A cancel takes at least this long when a blend that long keeps (26), s: a blend from a
/// moving state can be arbitrarily short within (26), which bounds `v̇_d` only, while `v̈_d` and
/// `v_d⁽³⁾` grow as `1/D` and `1/D²`. It is also the floor of every default duration.
pub const MIN_CANCEL_S: f64 = 1.0;

/// The shortest blend searched for, s.
const SHORTEST_S: f64 = 1e-3;

/// A change of the reference planned against one revision of a generator by
/// [`ReferenceGenerator::plan_request`] or [`ReferenceGenerator::plan_cancel`], applied by
/// [`ReferenceGenerator::commit`]. Planning is pure and does all the sampling; committing only
/// swaps the shape in.
#[derive(Debug, Clone, PartialEq)]
pub struct PlannedBlend {
    revision: u64,
    shape: Shape,
    held: ReferenceKind,
    /// Law time the blend starts, s.
    pub t_start_s: f64,
    /// The reference held once it has ended.
    pub target: ReferenceKind,
    pub duration_s: f64,
    /// The shortest duration that keeps (26) for this change, s.
    pub min_duration_s: f64,
    /// True when it starts from the sampled state of a blend under way, false from a steady
    /// reference (the septic smoothstep alone).
    pub from_blend: bool,
}

/// A reference that changes only through C³ blends that keep (26).
#[derive(Debug, Clone, PartialEq)]
pub struct ReferenceGenerator {
    program: Program,
    target: ReferenceKind,
    /// What was held before the transition under way began: where `Revert` goes.
    held: ReferenceKind,
    limit_mps2: f64,
    max_duration_s: f64,
    revision: u64,
}

impl ReferenceGenerator {
    /// Starts on `kind`; `limit_mps2` is the largest `sup ‖v̇_d‖` allowed (from (26), with margin).
    pub fn new(kind: ReferenceKind, limit_mps2: f64) -> Result<Self, ReferenceError> {
        check_kind(&kind, limit_mps2)?;
        Ok(Self {
            program: Program {
                shape: Shape::Steady(kind.clone()),
                prior: None,
            },
            held: kind.clone(),
            target: kind,
            limit_mps2,
            max_duration_s: DEFAULT_MAX_TRANSITION_S,
            revision: 0,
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

    /// The longest transition accepted, s.
    pub fn max_duration_s(&self) -> f64 {
        self.max_duration_s
    }

    /// Bumped by every commit and every change of the limits: a planned blend applies only to
    /// the revision it was planned on.
    pub fn revision(&self) -> u64 {
        self.revision
    }

    /// How many blends a sample may evaluate: 0 when steady, 1 during a blend, 2 only between
    /// the commit of a change and its start time. Bounded whatever the history of requests.
    pub fn blend_depth(&self) -> usize {
        let is_blend = |s: &Shape| usize::from(!matches!(s, Shape::Steady(_)));
        is_blend(&self.program.shape) + self.program.prior.as_ref().map_or(0, is_blend)
    }

    /// Sets the longest transition accepted (finite, in `(0, 3600]` s).
    pub fn set_max_duration_s(&mut self, max_s: f64) -> Result<(), ReferenceError> {
        if !(max_s.is_finite() && max_s > 0.0 && max_s <= LONGEST_MAX_TRANSITION_S) {
            return Err(ReferenceError::BadMaximum(max_s));
        }
        self.max_duration_s = max_s;
        self.revision += 1;
        Ok(())
    }

    /// Changes the (26) limit (new gains or margin): refused while a blend is under way at
    /// `t_s`, or when the reference held would no longer keep it.
    pub fn set_limit_mps2(&mut self, t_s: f64, limit_mps2: f64) -> Result<(), ReferenceError> {
        if let Some((t0, d)) = self.blend_window(t_s) {
            return Err(ReferenceError::BlendInProgress { until_s: t0 + d });
        }
        check_kind(&self.target, limit_mps2)?;
        self.prune(t_s);
        self.limit_mps2 = limit_mps2;
        self.revision += 1;
        Ok(())
    }

    /// True while a blend is under way (or committed and about to start) at `t_s`.
    pub fn is_blending(&self, t_s: f64) -> bool {
        t_s < self.program.shape.end_s()
    }

    /// `(start, duration)` of the newest blend, if one is under way at `t_s`.
    pub fn blend_window(&self, t_s: f64) -> Option<(f64, f64)> {
        match &self.program.shape {
            Shape::Blend {
                t0_s, duration_s, ..
            }
            | Shape::Replan {
                t0_s, duration_s, ..
            } if t_s < t0_s + duration_s => Some((*t0_s, *duration_s)),
            _ => None,
        }
    }

    /// `sup ‖v̇_d‖` of everything this generator can still produce from `t_s` on.
    pub fn sup_accel_mps2(&self, t_s: f64) -> f64 {
        let shape = &self.program.shape;
        let mut window = shape.peak_accel_from(t_s);
        if let Some(p) = &self.program.prior {
            if t_s < shape.t0_s() {
                window = window.max(peak_accel(|t| p.sample(t), t_s, shape.t0_s()));
            }
        }
        window.max(self.target.sup_accel_mps2())
    }

    /// Ends a blend at once on its target (the caller's reason: nothing flies it; law time
    /// stands still while no vehicle is in the law, so the blend would never end).
    pub fn finish(&mut self) {
        self.program = Program {
            shape: Shape::Steady(self.target.clone()),
            prior: None,
        };
        self.held = self.target.clone();
        self.revision += 1;
    }

    /// Drops what no sample from `t_s` on can reach, so the program does not grow.
    pub fn prune(&mut self, t_s: f64) {
        if t_s >= self.program.shape.t0_s() {
            self.program.prior = None;
        }
        if t_s >= self.program.shape.end_s() && !matches!(self.program.shape, Shape::Steady(_)) {
            self.program.shape = Shape::Steady(self.target.clone());
        }
    }

    /// Starts a blend at `t_s` to `to` lasting `duration_s`, or the default duration when
    /// `None`: [`Self::plan_request`] and [`Self::commit`] at `t_s`. Returns the duration used.
    pub fn request(
        &mut self,
        t_s: f64,
        to: ReferenceKind,
        duration_s: Option<f64>,
    ) -> Result<f64, ReferenceError> {
        let planned = self.plan_request(t_s, to, duration_s)?;
        let d = planned.duration_s;
        self.commit(t_s, planned)?;
        Ok(d)
    }

    /// Cancels the blend under way at `t_s` ([`Self::plan_cancel`] and [`Self::commit`] at
    /// `t_s`); returns what was applied.
    pub fn cancel(&mut self, t_s: f64, mode: CancelMode) -> Result<PlannedBlend, ReferenceError> {
        let planned = self.plan_cancel(t_s, mode)?;
        let applied = planned.clone();
        self.commit(t_s, planned)?;
        Ok(applied)
    }

    /// Plans a blend from law time `t_start_s` to `to`, lasting `duration_s` or, when `None`,
    /// the shortest that keeps (26) plus 10 %, rounded up to whole seconds and at least 1 s
    /// (capped at the maximum). From a steady reference it is the septic smoothstep from the
    /// reference held; during a blend it starts from the current reference's sampled value and
    /// three derivatives (no nesting; see `candidate`). Pure: nothing changes until
    /// [`Self::commit`].
    pub fn plan_request(
        &self,
        t_start_s: f64,
        to: ReferenceKind,
        duration_s: Option<f64>,
    ) -> Result<PlannedBlend, ReferenceError> {
        check_kind(&to, self.limit_mps2)?;
        if let Some(d) = duration_s {
            self.check_duration(d)?;
        }
        self.check_not_pending(t_start_s)?;
        let from_blend = self.is_blending(t_start_s);
        let minimum_s = self.min_blend_duration_s(t_start_s, &to)?;
        let fits = |d: f64| self.candidate(t_start_s, &to, d).1 <= self.limit_mps2;
        let d = match duration_s {
            // From rest a blend at least as long as the minimum fits, as it always has.
            Some(d) if !from_blend && d >= minimum_s => d,
            Some(d) => {
                let (_, sup) = self.candidate(t_start_s, &to, d);
                if sup > self.limit_mps2 {
                    let (requested_s, limit_mps2) = (d, self.limit_mps2);
                    return Err(if d < minimum_s {
                        ReferenceError::BlendTooShort {
                            requested_s,
                            minimum_s,
                            sup_mps2: sup,
                            limit_mps2,
                        }
                    } else {
                        ReferenceError::NoFitFromBlend {
                            requested_s,
                            minimum_s,
                            sup_mps2: sup,
                            limit_mps2,
                        }
                    });
                }
                d
            }
            None => {
                let rounded = (minimum_s * 1.1).max(1.0).ceil().min(self.max_duration_s);
                // From rest every longer blend fits too; from a moving state not always.
                if !from_blend || fits(rounded) {
                    rounded
                } else if fits(minimum_s * 1.1) {
                    minimum_s * 1.1
                } else {
                    minimum_s
                }
            }
        };
        Ok(PlannedBlend {
            revision: self.revision,
            shape: self.candidate(t_start_s, &to, d).0,
            held: if from_blend {
                self.held.clone()
            } else {
                self.target.clone()
            },
            t_start_s,
            target: to,
            duration_s: d,
            min_duration_s: minimum_s,
            from_blend,
        })
    }

    /// Plans the cancel of the blend under way at `t_start_s` (`Hold`: to the constant
    /// `v_d(t_start)`; `Revert`: back to the reference held before the blend began) from the
    /// sampled state, by the shortest blend that keeps (26), lengthened to [`MIN_CANCEL_S`]
    /// if that keeps (26) too.
    /// Refused with `NothingToCancel` when no blend is under way.
    pub fn plan_cancel(
        &self,
        t_start_s: f64,
        mode: CancelMode,
    ) -> Result<PlannedBlend, ReferenceError> {
        self.check_not_pending(t_start_s)?;
        if !self.is_blending(t_start_s) {
            return Err(ReferenceError::NothingToCancel);
        }
        let to = match mode {
            CancelMode::Hold => ReferenceKind::Constant {
                velocity_mps: self.sample(t_start_s).v.into(),
            },
            CancelMode::Revert => self.held.clone(),
        };
        check_kind(&to, self.limit_mps2)?;
        let minimum_s = self.min_blend_duration_s(t_start_s, &to)?;
        let fits = |d: f64| self.candidate(t_start_s, &to, d).1 <= self.limit_mps2;
        let d = if minimum_s < MIN_CANCEL_S && fits(MIN_CANCEL_S) {
            MIN_CANCEL_S
        } else {
            minimum_s
        };
        Ok(PlannedBlend {
            revision: self.revision,
            shape: self.candidate(t_start_s, &to, d).0,
            held: self.held.clone(),
            t_start_s,
            target: to,
            duration_s: d,
            min_duration_s: minimum_s,
            from_blend: true,
        })
    }

    /// Applies a planned blend at law time `t_now_s` (a tick boundary at or before its start).
    /// Refused when it was planned on another revision, when its start has passed, or while a
    /// change committed earlier has not started yet. Cheap: no sampling.
    pub fn commit(&mut self, t_now_s: f64, planned: PlannedBlend) -> Result<(), ReferenceError> {
        if planned.revision != self.revision {
            return Err(ReferenceError::Stale {
                planned_on: planned.revision,
                revision: self.revision,
            });
        }
        if t_now_s > planned.t_start_s {
            return Err(ReferenceError::StartPassed {
                t_start_s: planned.t_start_s,
                t_now_s,
            });
        }
        self.check_not_pending(t_now_s)?;
        let old = std::mem::replace(&mut self.program.shape, planned.shape);
        // The shape replaced still gives the reference until the new one starts.
        self.program.prior = (planned.t_start_s > t_now_s).then_some(old);
        self.target = planned.target;
        self.held = planned.held;
        self.revision += 1;
        Ok(())
    }

    /// The shortest blend from the current reference at `t_s` to `to` that keeps
    /// `sup ‖v̇_d‖ ≤ limit` over the blend (to 0.1 %), no longer than the maximum.
    pub fn min_blend_duration_s(
        &self,
        t_s: f64,
        to: &ReferenceKind,
    ) -> Result<f64, ReferenceError> {
        let fits = |d: f64| self.candidate(t_s, to, d).1 <= self.limit_mps2;
        // A first guess from the velocity jump alone: ‖Δv‖ s'_max / D.
        let jump = (to.sample(t_s).v - self.sample(t_s).v).norm();
        let first = jump * SMOOTHSTEP7_PEAK_SLOPE / self.limit_mps2;
        let found = if self.is_blending(t_s) {
            shortest_fitting_from(&fits, first, self.max_duration_s)
        } else {
            shortest_fitting(fits, first, self.max_duration_s)
        };
        found.ok_or(ReferenceError::Unreachable(self.max_duration_s))
    }

    /// The blend to `to` from `t_s` over `d`, and its sampled peak `‖v̇_d‖`. From a steady
    /// reference: the smoothstep from the reference held. During a blend: the smoothstep from
    /// that blend's target `a` plus the [`Residual`] (current − a), sampled at `t_s` with three
    /// derivatives. Its value lives over `d` for a `Hold` (so that value and smoothstep cancel
    /// and only the rates move), otherwise over the time the blend under way had left (at most
    /// `d`: this reproduces a blend between constants exactly) or else over `d`; its rates live
    /// as long or shorter ([`residual_lives`]): the first of these that keeps (26).
    fn candidate(&self, t_s: f64, to: &ReferenceKind, d: f64) -> (Shape, f64) {
        if !self.is_blending(t_s) {
            let shape = Shape::Blend {
                from: self.target.clone(),
                to: to.clone(),
                t0_s: t_s,
                duration_s: d,
            };
            let peak = shape.peak_accel_from(t_s);
            return (shape, peak);
        }
        let (now, a) = (self.sample(t_s), self.target.sample(t_s));
        let e = [
            now.v - a.v,
            now.v_dot - a.v_dot,
            now.v_ddot - a.v_ddot,
            now.v_dddot - a.v_dddot,
        ];
        let hold = *to
            == ReferenceKind::Constant {
                velocity_mps: now.v.into(),
            };
        let value_s = if hold {
            d
        } else {
            (self.program.shape.end_s() - t_s).min(d)
        };
        let tp = TargetPart::new(&self.target, to, t_s, d);
        let mut best: Option<(Residual, f64, bool)> = None;
        for lives in residual_lives(value_s, d) {
            let residual = Residual::new(e, lives);
            // A trial stops as soon as it breaks (26): its peak is then only a lower bound.
            let peak = tp.peak_with(&residual, self.limit_mps2);
            let fits = peak <= self.limit_mps2;
            if fits || best.is_none_or(|b| peak < b.1) {
                best = Some((residual, peak, fits));
            }
            if fits {
                break;
            }
        }
        let (residual, mut peak, fits) = best.expect("at least one set of lives");
        if !fits {
            peak = tp.peak_with(&residual, f64::INFINITY);
        }
        (
            Shape::Replan {
                from: self.target.clone(),
                to: to.clone(),
                residual,
                t0_s: t_s,
                duration_s: d,
            },
            peak,
        )
    }

    fn check_duration(&self, d: f64) -> Result<(), ReferenceError> {
        if !(d.is_finite() && d > 0.0) {
            return Err(ReferenceError::BadDuration(d));
        }
        if d > self.max_duration_s {
            return Err(ReferenceError::TooLong {
                requested_s: d,
                max_s: self.max_duration_s,
            });
        }
        Ok(())
    }

    fn check_not_pending(&self, t_s: f64) -> Result<(), ReferenceError> {
        let starts_s = self.program.shape.t0_s();
        if t_s < starts_s {
            return Err(ReferenceError::Pending { starts_s });
        }
        Ok(())
    }
}

/// The shortest `d` with `fits(d)`, to 0.1 %, for blends where a longer one fits whenever a
/// shorter one does (from rest): doubling from `first_guess` (at least 1 ms) until it fits,
/// then bisection from zero; `None` when nothing up to `longest_s` fits.
pub fn shortest_fitting(
    fits: impl Fn(f64) -> bool,
    first_guess: f64,
    longest_s: f64,
) -> Option<f64> {
    let mut hi = first_guess.max(SHORTEST_S).min(longest_s);
    while !fits(hi) {
        if hi >= longest_s {
            return None;
        }
        hi = (hi * 2.0).min(longest_s);
    }
    Some(bisect(&fits, 0.0, hi))
}

/// The shortest `d` with `fits(d)` to 0.1 %, for blends from a moving state, which fit on
/// intervals of durations rather than a half-line (too short: the jump; too long: the sampled
/// rates carried too far). Finds a fitting duration at `first_guess`, else doubling from it up
/// to `longest_s`, else halving from it down to 1 ms, and returns the lower edge of the
/// interval that holds it; `None` when none fits.
pub fn shortest_fitting_from(
    fits: &impl Fn(f64) -> bool,
    first_guess: f64,
    longest_s: f64,
) -> Option<f64> {
    let start = first_guess.max(SHORTEST_S).min(longest_s);
    let mut found = fits(start).then_some(start);
    let mut d = start;
    while found.is_none() && d < longest_s {
        d = (d * 2.0).min(longest_s);
        found = fits(d).then_some(d);
    }
    d = start;
    while found.is_none() && d > SHORTEST_S {
        d = (d * 0.5).max(SHORTEST_S);
        found = fits(d).then_some(d);
    }
    let mut hi = found?;
    while hi > SHORTEST_S {
        let lo = (hi * 0.5).max(SHORTEST_S);
        if !fits(lo) {
            return Some(bisect(fits, lo, hi));
        }
        hi = lo;
    }
    Some(hi)
}

/// The shortest fitting `d` in `(lo, hi]` to 0.1 %, given `!fits(lo)` (or `lo = 0`) and `fits(hi)`.
fn bisect(fits: &impl Fn(f64) -> bool, mut lo: f64, mut hi: f64) -> f64 {
    while hi - lo > 1e-3 * hi {
        let mid = 0.5 * (lo + hi);
        if fits(mid) {
            hi = mid;
        } else {
            lo = mid;
        }
    }
    hi
}

/// The smoothstep part of a [`Shape::Replan`] under trial, its `v̇` sampled once per window
/// length so that trying several residuals costs no more kind samples.
struct TargetPart<'a> {
    from: &'a ReferenceKind,
    to: &'a ReferenceKind,
    t0_s: f64,
    duration_s: f64,
    grids: std::cell::RefCell<Vec<(f64, Vec<V3>)>>,
}

impl<'a> TargetPart<'a> {
    fn new(from: &'a ReferenceKind, to: &'a ReferenceKind, t0_s: f64, duration_s: f64) -> Self {
        Self {
            from,
            to,
            t0_s,
            duration_s,
            grids: std::cell::RefCell::new(Vec::new()),
        }
    }

    /// Peak `‖v̇‖` of smoothstep plus `residual` over the blend and over each life under half
    /// of it (the windows of [`Shape::peak_accel_from`]).
    /// It stops as soon as the peak exceeds `stop_above_mps2`.
    fn peak_with(&self, residual: &Residual, stop_above_mps2: f64) -> f64 {
        let mut lengths = vec![self.duration_s];
        for l in residual.life_s() {
            if l < 0.5 * self.duration_s && !lengths.contains(&l) {
                lengths.push(l);
            }
        }
        let mut peak: f64 = 0.0;
        for len in lengths {
            let mut grids = self.grids.borrow_mut();
            let i = match grids.iter().position(|(l, _)| *l == len) {
                Some(i) => i,
                None => {
                    let g = (0..=BLEND_SAMPLES)
                        .map(|i| {
                            let t = self.t0_s + len * (i as f64) / (BLEND_SAMPLES as f64);
                            smooth_blend(self.from, self.to, self.t0_s, self.duration_s, t).v_dot
                        })
                        .collect();
                    grids.push((len, g));
                    grids.len() - 1
                }
            };
            for (i, a) in grids[i].1.iter().enumerate() {
                let tau = len * (i as f64) / (BLEND_SAMPLES as f64);
                peak = peak.max((a + residual.rate(tau)).norm());
                if peak > stop_above_mps2 {
                    return peak;
                }
            }
        }
        peak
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
fn peak_accel(sample: impl Fn(f64) -> RefSample, t0_s: f64, t1_s: f64) -> f64 {
    (0..=BLEND_SAMPLES)
        .map(|i| {
            let t = t0_s + (t1_s - t0_s) * (i as f64) / (BLEND_SAMPLES as f64);
            sample(t).v_dot.norm()
        })
        .fold(0.0, f64::max)
}

#[cfg(test)]
mod tests {
    use super::*;

    thread_local! {
        /// `ReferenceKind::sample` calls on this thread: the work a check does.
        pub(super) static KIND_SAMPLES: std::cell::Cell<u64> = const { std::cell::Cell::new(0) };
    }

    fn kind_samples() -> u64 {
        KIND_SAMPLES.with(|c| c.get())
    }

    /// Value and first three derivatives agree to `tol` (relative to 1 + size).
    fn same_state(a: &RefSample, b: &RefSample, tol: f64) -> bool {
        [
            (a.v, b.v),
            (a.v_dot, b.v_dot),
            (a.v_ddot, b.v_ddot),
            (a.v_dddot, b.v_dddot),
        ]
        .iter()
        .all(|(x, y)| (x - y).norm() <= tol * (1.0 + y.norm()))
    }

    fn constant(x: f64, y: f64) -> ReferenceKind {
        ReferenceKind::Constant {
            velocity_mps: [x, y, 0.0],
        }
    }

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

    #[test]
    fn hermite_basis_meets_its_end_conditions_and_is_the_product_formula() {
        let choose = |n: u64, k: u64| (1..=k).fold(1.0, |a, i| a * (n + 1 - i) as f64 / i as f64);
        let fact = [1.0, 1.0, 2.0, 6.0];
        for x in [0.0, 0.13, 0.5, 0.77, 0.999] {
            let h = hermite7(x);
            for (k, fk) in fact.iter().enumerate() {
                let sum: f64 = (0..=(3 - k) as u64)
                    .map(|i| choose(3 + i, i) * x.powi(i as i32))
                    .sum();
                let direct = x.powi(k as i32) / fk * (1.0 - x).powi(4) * sum;
                assert!((h[k][0] - direct).abs() < 1e-14, "H_{k}({x})");
            }
            assert!((h[0][0] - (1.0 - smoothstep7(x)[0])).abs() < 1e-13);
        }
        let (at0, near1) = (hermite7(0.0), hermite7(1.0 - 1e-10));
        for k in 0..4 {
            for m in 0..4 {
                let want = if k == m { 1.0 } else { 0.0 };
                assert!((at0[k][m] - want).abs() < 1e-15, "H_{k}^({m})(0)");
                assert!(near1[k][m].abs() < 1e-6, "H_{k}^({m})(1)");
            }
        }
        let e = 1e-6;
        for x in [0.2, 0.6] {
            let (p, q, c) = (hermite7(x + e), hermite7(x - e), hermite7(x));
            for k in 0..4 {
                for m in 0..4 {
                    let fd = (p[k][m] - q[k][m]) / (2.0 * e);
                    assert!(
                        (fd - c[k][m + 1]).abs() < 1e-5 * (1.0 + fd.abs()),
                        "{k} {m} {x}"
                    );
                }
            }
        }
        assert_eq!(hermite7(1.0), [[0.0; 5]; 4]);
    }

    #[test]
    fn a_blend_from_a_steady_reference_is_the_smoothstep_to_the_bit() {
        let limit = Gains26::limit();
        let a = ReferenceKind::PaperSinusoid;
        let b = constant(1.5, -0.5);
        let mut g = ReferenceGenerator::new(a.clone(), limit).unwrap();
        let d = g.request(3.0, b.clone(), None).unwrap();
        assert_eq!(g.blend_depth(), 1);
        for x in [0.0, 0.01, 0.25, 0.5, 0.9, 1.0] {
            let t = 3.0 + x * d;
            let (sa, sb) = (a.sample(t), b.sample(t));
            let [s, _, _, _] = smoothstep7((t - 3.0) / d);
            let want = if t >= 3.0 + d {
                sb.v
            } else {
                sa.v + (sb.v - sa.v) * s
            };
            assert_eq!(g.sample(t).v, want, "x = {x}");
        }
    }

    /// 200 changes of mind, every `gap_s`, to `targets` in turn over `duration_s` (`None`: the
    /// default): each comes during a blend, joins the reference it replaces in value and three
    /// derivatives, keeps (26), and leaves a program one blend deep. Returns the kind samples
    /// each request's checks took.
    fn two_hundred_changes(gap_s: f64, duration_s: Option<f64>) -> Vec<u64> {
        let limit = Gains26::limit();
        let targets = [
            constant(3.0, 0.0),
            constant(0.0, 3.0),
            ReferenceKind::PaperSinusoid,
            constant(-2.0, 1.0),
            ReferenceKind::Hold,
        ];
        let mut g = ReferenceGenerator::new(ReferenceKind::Hold, limit).unwrap();
        let mut t = 0.0;
        g.request(t, targets[0].clone(), duration_s).unwrap();
        let mut costs = Vec::new();
        for i in 1..=200 {
            t += gap_s;
            assert!(g.is_blending(t), "request {i} must come during a blend");
            let before = g.sample(t);
            let n0 = kind_samples();
            g.request(t, targets[i % targets.len()].clone(), duration_s)
                .unwrap_or_else(|e| panic!("request {i} at t = {t}: {e}"));
            costs.push(kind_samples() - n0);
            assert_eq!(g.blend_depth(), 1, "request {i}");
            assert!(
                same_state(&g.sample(t), &before, 1e-9),
                "join at request {i}"
            );
            assert!(g.sup_accel_mps2(t) <= limit * 1.0001, "(26) at request {i}");
        }
        costs
    }

    /// Fails on the old code: each request during a blend wrapped the previous blend, so after
    /// 200 of them the program was 200 blends deep and, the blends replaced being still under
    /// way, a request's checks sampled one kind more per instant for each (the 200th about 100
    /// times what the first did).
    #[test]
    fn requests_during_blends_do_not_nest_and_cost_the_same_whatever_came_before() {
        let costs = two_hundred_changes(0.3, Some(100.0));
        // Each check is a bounded search (doubling, halving and bisection: under 64 trials),
        // each trial sampling two kinds at 2049 instants of at most a few windows (the blend
        // and the residual's lives).
        let bound = 64 * 8 * (BLEND_SAMPLES as u64 + 1) * 2;
        let mean = |c: &[u64]| c.iter().sum::<u64>() as f64 / c.len() as f64;
        let (first, last) = (mean(&costs[..50]), mean(&costs[150..]));
        let worst = *costs.iter().max().unwrap();
        eprintln!(
            "kind samples per request: mean of the first 50 {first:.0}, of the last 50 \
             {last:.0}, worst {worst}"
        );
        assert!(
            worst <= bound,
            "a request sampled {worst} kinds (bound {bound})"
        );
        assert!(last <= 2.0 * first, "cost grew from {first} to {last}");
    }

    /// Brisk changes of mind (every 0.3 s, each over the default duration, close to the
    /// shortest): the state sampled carries large `v̈_d`, `v_d⁽³⁾`, which the residual's shorter
    /// lives for the rates absorb.
    #[test]
    fn brisk_changes_of_mind_keep_26_and_stay_one_blend_deep() {
        let costs = two_hundred_changes(0.3, None);
        assert!(costs.iter().all(|&c| c > 0));
    }

    #[test]
    fn a_change_mid_blend_is_c3_at_both_joins_and_keeps_the_limit() {
        let limit = Gains26::limit();
        let kinds = [
            constant(2.0, -1.0),
            ReferenceKind::PaperSinusoid,
            ReferenceKind::Sinusoid {
                offset_mps: [0.0, 1.0, 0.0],
                amplitude_mps: [0.5, 0.0, 0.3],
                omega_radps: [0.4, 0.0, 0.9],
                phase_rad: [0.0, 0.0, 1.0],
            },
        ];
        for b in &kinds {
            for c in &kinds {
                let mut g = ReferenceGenerator::new(ReferenceKind::Hold, limit).unwrap();
                let d1 = g.request(10.0, b.clone(), None).unwrap();
                let t = 10.0 + 0.4 * d1;
                let before = g.clone();
                let planned = g.plan_request(t, c.clone(), None).unwrap();
                assert!(planned.from_blend && planned.duration_s >= planned.min_duration_s);
                let d = planned.duration_s;
                g.commit(t, planned).unwrap();
                assert!(same_state(&g.sample(t), &before.sample(t), 1e-12));
                // Off the instants where an order of the residual dies out (its h⁗ jumps there).
                for x in [0.01, 0.29, 0.5, 0.97] {
                    fd_check(|s| g.sample(s), t + x * d);
                }
                let (l, r) = (g.sample(t + d - 1e-9), g.sample(t + d + 1e-9));
                assert!(same_state(&l, &r, 1e-5), "{b:?} -> {c:?} at the end");
                assert_eq!(g.sample(t + d + 0.5), c.sample(t + d + 0.5));
                assert!(g.sup_accel_mps2(t) <= limit * 1.0001);
            }
        }
    }

    /// Fails on the old code: a transition had no upper bound, so `1e300` s was accepted and
    /// the blend never ended.
    #[test]
    fn a_transition_longer_than_the_maximum_is_refused_naming_it() {
        let mut g = ReferenceGenerator::new(ReferenceKind::Hold, 2.5).unwrap();
        let e = g
            .request(0.0, ReferenceKind::PaperSinusoid, Some(1e300))
            .unwrap_err();
        assert_eq!(
            e,
            ReferenceError::TooLong {
                requested_s: 1e300,
                max_s: DEFAULT_MAX_TRANSITION_S
            }
        );
        assert!(e.to_string().contains("600"), "{e}");
        assert!(!g.is_blending(0.0));
        assert_eq!(
            g.request(0.0, ReferenceKind::PaperSinusoid, Some(600.0)),
            Ok(600.0)
        );
        assert_eq!(
            g.set_max_duration_s(f64::INFINITY),
            Err(ReferenceError::BadMaximum(f64::INFINITY))
        );
        g.set_max_duration_s(30.0).unwrap();
        assert!(matches!(
            g.request(1.0, ReferenceKind::Hold, Some(31.0)),
            Err(ReferenceError::TooLong { max_s, .. }) if max_s == 30.0
        ));
        // A change that needs longer than the maximum is unreachable.
        let mut slow = ReferenceGenerator::new(ReferenceKind::Hold, 2.5).unwrap();
        slow.set_max_duration_s(1.0).unwrap();
        assert_eq!(
            slow.request(0.0, constant(50.0, 0.0), None),
            Err(ReferenceError::Unreachable(1.0))
        );
    }

    #[test]
    fn cancel_holds_or_reverts_by_the_shortest_blend_that_keeps_26() {
        let limit = Gains26::limit();
        let mut g = ReferenceGenerator::new(ReferenceKind::Hold, limit).unwrap();
        assert_eq!(
            g.cancel(0.0, CancelMode::Hold),
            Err(ReferenceError::NothingToCancel)
        );
        g.request(0.0, constant(3.0, 0.0), Some(500.0)).unwrap();
        let t0 = 200.0;
        let v0 = g.sample(t0);
        let before = g.clone();
        let hold = g.cancel(t0, CancelMode::Hold).unwrap();
        assert_eq!(
            hold.target,
            ReferenceKind::Constant {
                velocity_mps: v0.v.into()
            }
        );
        assert!(hold.duration_s >= MIN_CANCEL_S && hold.duration_s >= hold.min_duration_s);
        assert!(same_state(&g.sample(t0), &before.sample(t0), 1e-12));
        assert!(g.sup_accel_mps2(t0) <= limit * 1.0001);
        let end = t0 + hold.duration_s;
        assert_eq!(g.sample(end + 1.0).v, v0.v);
        assert!(same_state(
            &g.sample(end - 1e-9),
            &g.sample(end + 1e-9),
            1e-5
        ));
        assert!(!g.is_blending(end));

        // Revert goes back to what was held before the first of a chain of changes.
        let mut g = ReferenceGenerator::new(ReferenceKind::PaperSinusoid, limit).unwrap();
        let d = g.request(0.0, constant(3.0, 0.0), None).unwrap();
        g.request(0.5 * d, constant(0.0, 3.0), None).unwrap();
        let r = g.cancel(0.6 * d, CancelMode::Revert).unwrap();
        assert_eq!(r.target, ReferenceKind::PaperSinusoid);
        // The shortest that keeps (26), unless the floor lengthened it.
        assert!(r.duration_s >= r.min_duration_s);
        if r.duration_s > MIN_CANCEL_S {
            assert_eq!(r.duration_s, r.min_duration_s);
        }
        let t_end = 0.6 * d + r.duration_s;
        assert_eq!(
            g.sample(t_end + 2.0),
            ReferenceKind::PaperSinusoid.sample(t_end + 2.0)
        );
        assert_eq!(g.blend_depth(), 1);
        g.prune(t_end);
        assert_eq!(g.blend_depth(), 0);
        assert_eq!(
            g.cancel(t_end, CancelMode::Revert),
            Err(ReferenceError::NothingToCancel)
        );
    }

    #[test]
    fn planning_is_pure_and_commit_refuses_stale_late_or_early_changes() {
        let mut g = ReferenceGenerator::new(ReferenceKind::Hold, 2.5).unwrap();
        let snapshot = g.clone();
        let a = g.plan_request(1.0, constant(2.0, 0.0), None).unwrap();
        let b = g.plan_request(1.0, constant(0.0, 2.0), None).unwrap();
        assert_eq!(g, snapshot, "planning changed nothing");
        // The start has passed.
        assert!(matches!(
            g.clone().commit(1.5, a.clone()),
            Err(ReferenceError::StartPassed { .. })
        ));
        // Committed a little before its start: until then the old reference, to the bit.
        g.commit(0.98, a).unwrap();
        assert_eq!(g.blend_depth(), 1);
        assert_eq!(g.sample(0.99), snapshot.sample(0.99));
        assert!(g.is_blending(0.99));
        // Planned on the revision before.
        assert!(matches!(
            g.clone().commit(0.99, b),
            Err(ReferenceError::Stale { .. })
        ));
        // Nothing may be planned before the committed change starts, nor committed before then.
        assert!(matches!(
            g.plan_request(0.99, ReferenceKind::Hold, None),
            Err(ReferenceError::Pending { .. })
        ));
        let c = g.plan_request(1.2, ReferenceKind::Hold, None).unwrap();
        assert!(c.from_blend);
        assert!(matches!(
            g.clone().commit(0.99, c.clone()),
            Err(ReferenceError::Pending { .. })
        ));
        g.commit(1.1, c).unwrap();
        assert_eq!(g.blend_depth(), 2, "the blend it replaces runs until 1.2 s");
        g.prune(1.2);
        assert_eq!(g.blend_depth(), 1);
    }

    /// Table I's (26) limit with a 10 % margin.
    struct Gains26;
    impl Gains26 {
        fn limit() -> f64 {
            0.9 * super::super::gains::Gains::paper().v_d_dot_limit_mps2()
        }
    }
}
