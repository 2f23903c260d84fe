//! Whether the service's closed loop is stable at its control rate: the law stepped by RK4 once
//! a tick, the vehicle's rate loop and motors behind it, and the delay between the two, linearised
//! about a level hover (docs/stability.md). The service runs it at start and on every change of
//! the gains or the edges, so that a gain or an edge weight its rate cannot carry is refused with
//! its name, the reason and the bound instead of flown into a divergence.
//!
//! For vehicles of one loop the formation's linearisation splits by the eigenvalues `μ` of the
//! weighted Laplacian (in rate mode the vehicles are coupled only through `Σ k_jk (ξ_j − ξ_k)` in
//! (13)): each `μ` is one vehicle's loop with that coupling. The check therefore linearises one
//! vehicle's loop for `μ = 0` and for a grid of couplings up to the graph's largest `μ`, for a
//! vehicle [`MARGIN`] times slower than its [`PlantModel`], numerically, through
//! [`FormationLaw::step_rate`] itself so that it can never disagree with the law the service
//! flies. A cheap first stage, [`precheck`], asks only whether RK4 can integrate the law's own
//! state at the tick.

use std::fmt;

use nalgebra::{Complex, DMatrix, Matrix3, SymmetricEigen, UnitQuaternion, Vector3};

use super::disturbance::{DisturbanceModel, ObserverConfig};
use super::formation::{Common, CtrlState, FormationLaw, Measurement, VehicleModel};
use super::gains::Gains;
use super::graph::{self, Edge, FormationGraph};
use super::quat::Quat;
use super::reference::RefSample;

type V3 = Vector3<f64>;

/// The room every limit keeps: the loop must be stable with a vehicle this much slower than the
/// [`PlantModel`] (its rate loop and motors stretched in time by this factor, the tick and its
/// delay as they are), and RK4 must integrate the law's own poles with a step this much longer.
/// The plant is a guess: given the simulator's own plants, the check placed the onsets of
/// instability up to 35 % from where the lockstep flights found them (docs/stability.md §4).
pub const MARGIN: f64 = 1.25;

/// Longest time constant accepted for a mode of one vehicle's own loop (no coupling), s: beyond,
/// the loop is stable on paper but its estimate or its velocity would take minutes to settle.
/// Table I's slowest is 4.1 s at 50 Hz and 2.5 s at 100 Hz (for the slowed plant).
pub const SLOWEST_OWN_MODE_S: f64 = 60.0;

/// A mode with `|z|` above `1 − RADIUS_TOL` counts as unstable: well above the linearisation's
/// error (finite differences and eigenvalues agree to about 1e-9 between step sizes).
pub const RADIUS_TOL: f64 = 1e-7;

/// Smallest coupling of the grid, /s², at the least (see [`mu_grid_floor`]). Below it a formation
/// mode is a small perturbation of a translation at `z = 1`, which the coupling moves inwards
/// (at least at `μ / (2 (λ + k_d))` per second in the ideal loop), while the other modes stay
/// near the uncoupled loop's, which has its margin.
pub const MU_GRID_MIN: f64 = 0.01;

/// The grid's smallest coupling for these gains at this rate: [`MU_GRID_MIN`], or higher where
/// a formation mode that weakly coupled would sit within 200 [`RADIUS_TOL`] of the unit circle
/// per tick and so be too close to 1 to tell from it.
pub fn mu_grid_floor(gains: &Gains, rate_hz: f64) -> f64 {
    MU_GRID_MIN.max(200.0 * RADIUS_TOL * 2.0 * (gains.lambda + gains.k_d) * rate_hz)
}

/// Ratio between neighbouring couplings of the grid: the unstable bands measured are wider than
/// a factor of 1.4 in `μ` (docs/stability.md §3).
pub const MU_GRID_RATIO: f64 = 1.15;

/// Largest graph whose Laplacian spectrum is computed exactly; beyond, its largest eigenvalue is
/// bounded by `max over edges (d_a + d_b)` (Anderson and Morley, weighted degrees).
pub const EXACT_SPECTRUM_MAX_N: usize = 64;

/// What the check assumes of the vehicle between the service's setpoint and its motion. The
/// service knows none of it; the defaults are PX4 v1.15 SIH's default quadrotor flown by PX4's
/// default rate gains (vehicle-sim's `px4-sih` airframe, `vehicle-sim/src/px4_sih.rs`), the
/// slowest of the plants the project flies (its yaw rate loop above all), without what would
/// help: no linear drag (the paper airframe has none, and it damps), and a whole tick from a
/// measurement to the vehicle flying the setpoint made from it, none of which the law is told
/// about. Each makes the check stricter than a faster vehicle needs; the check then runs on this
/// plant slowed by [`MARGIN`] (docs/stability.md §4 compares it with flights).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlantModel {
    /// The rate loop per body axis (roll, pitch, yaw) in angular-acceleration units,
    /// `α_c = P (ω_c − ω) + ∫ I (ω_c − ω) − D ω̇`: `P`, /s.
    pub rate_p_per_s: [f64; 3],
    /// `I`, /s².
    pub rate_i_per_s2: [f64; 3],
    /// `D` (on the measured angular acceleration, as PX4), dimensionless.
    pub rate_d: [f64; 3],
    /// The rate loop's torque follows its demand with this first-order lag (the motors'), s.
    pub torque_tau_s: f64,
    /// The thrust follows its setpoint with this first-order lag (the same motors'), s.
    pub thrust_tau_s: f64,
    /// Linear drag per unit mass, /s (it damps the loop, so 0 is the cautious choice).
    pub drag_per_s: f64,
    /// Angular damping per unit inertia per body axis, /s (PX4 SIH's `SIH_KDW` over its inertia:
    /// without it SIH's slow yaw loop would be slower than SIH's).
    pub angular_drag_per_s: [f64; 3],
    /// How old the position is when the law steps on it, in ticks (the service passes the age it
    /// knows to the law).
    pub measurement_age_ticks: f64,
    /// From the measurement to the vehicle flying the setpoint computed from it, in ticks, in
    /// `[measurement_age_ticks, 1]`: the sample's age, the uplink and the autopilot's own delay.
    pub setpoint_delay_ticks: f64,
    /// Longest step of the plant's integration, s.
    pub sub_step_s: f64,
}

/// PX4 v1.15's `MC_ROLLRATE_P` and `MC_YAWRATE_P` (0.15, 0.2), `_I` (0.2, 0.1), `_D` (0.003, 0)
/// in angular acceleration: one unit of PX4's normalised torque is `4 (√2/2) 0.2 m × 5 N` about
/// roll and pitch and `4 × 0.1 N m` about yaw on SIH's quadrotor, over its inertia
/// (0.025, 0.025, 0.03) kg m².
const SIH_TORQUE_PER_UNIT_OVER_INERTIA: [f64; 3] = [
    4.0 * std::f64::consts::FRAC_1_SQRT_2 * 0.2 * 5.0 / 0.025,
    4.0 * std::f64::consts::FRAC_1_SQRT_2 * 0.2 * 5.0 / 0.025,
    4.0 * 0.1 / 0.03,
];

impl Default for PlantModel {
    fn default() -> Self {
        let s = SIH_TORQUE_PER_UNIT_OVER_INERTIA;
        Self {
            rate_p_per_s: [0.15 * s[0], 0.15 * s[1], 0.2 * s[2]],
            rate_i_per_s2: [0.2 * s[0], 0.2 * s[1], 0.1 * s[2]],
            rate_d: [0.003 * s[0], 0.003 * s[1], 0.0],
            torque_tau_s: 0.05,
            thrust_tau_s: 0.05,
            drag_per_s: 0.0,
            // SIH_KDW = 0.025 N m/(rad/s) over the inertia.
            angular_drag_per_s: [1.0, 1.0, 0.025 / 0.03],
            measurement_age_ticks: 0.0,
            setpoint_delay_ticks: 1.0,
            sub_step_s: 0.002,
        }
    }
}

impl PlantModel {
    /// The same vehicle `factor` times slower: its rate loop and motors stretched in time (`P`,
    /// the drags over `factor`, `I` over its square, the motor lag times it; `D` is a ratio). The
    /// delays are the service's and stay.
    pub fn slowed(&self, factor: f64) -> Self {
        Self {
            rate_p_per_s: self.rate_p_per_s.map(|x| x / factor),
            rate_i_per_s2: self.rate_i_per_s2.map(|x| x / (factor * factor)),
            torque_tau_s: self.torque_tau_s * factor,
            thrust_tau_s: self.thrust_tau_s * factor,
            drag_per_s: self.drag_per_s / factor,
            angular_drag_per_s: self.angular_drag_per_s.map(|x| x / factor),
            ..*self
        }
    }

    fn validate(&self) -> Result<(), String> {
        let finite_nonneg = |x: f64| x.is_finite() && x >= 0.0;
        if !self.rate_p_per_s.iter().all(|&p| p.is_finite() && p > 0.0) {
            return Err("plant rate_p_per_s must be finite and positive".into());
        }
        if !(self.rate_i_per_s2.iter().all(|&x| finite_nonneg(x))
            && self.rate_d.iter().all(|&x| finite_nonneg(x))
            && finite_nonneg(self.torque_tau_s)
            && finite_nonneg(self.thrust_tau_s)
            && finite_nonneg(self.drag_per_s)
            && self.angular_drag_per_s.iter().all(|&x| finite_nonneg(x)))
        {
            return Err("plant rate_i_per_s2, rate_d, the lags and the drags must be finite and not negative".into());
        }
        if !(finite_nonneg(self.measurement_age_ticks)
            && self.setpoint_delay_ticks <= 1.0
            && self.setpoint_delay_ticks >= self.measurement_age_ticks)
        {
            return Err(
                "plant delays: 0 <= measurement_age_ticks <= setpoint_delay_ticks <= 1".into(),
            );
        }
        if !(self.sub_step_s.is_finite() && self.sub_step_s > 0.0) {
            return Err("plant sub_step_s must be finite and positive".into());
        }
        Ok(())
    }
}

/// A value the check can name in a refusal.
#[derive(Debug, Clone, PartialEq)]
pub enum Parameter {
    /// A field of [`Gains`] (not `g_mps2`).
    Gain(&'static str),
    /// The weight `k_jk` of the edge between two vehicles, by name.
    Edge { a: Box<str>, b: Box<str> },
    /// Every edge's weight at once, in proportion; its value is the heaviest edge's.
    AllEdges,
    /// The disturbance estimate's `bandwidth_radps`.
    Bandwidth,
    /// Something that is not a tuning value (a vehicle model, the control rate, the inputs'
    /// shapes): see the reason.
    Setup,
}

/// The tuning gains the check may blame, by their names in [`Gains`].
pub const GAIN_NAMES: [&str; 9] = [
    "lambda", "l_p", "l_v", "k_d", "k_beta", "k_q", "k_omega", "k_theta1", "k_theta2",
];

impl Parameter {
    /// The gain called `name` (one of [`GAIN_NAMES`]).
    pub fn gain(name: &str) -> Option<Self> {
        GAIN_NAMES
            .iter()
            .find(|&&n| n == name)
            .map(|&n| Parameter::Gain(n))
    }

    /// What differs between two setups: the gains whose values changed, the edges that are new
    /// or whose weight changed, and the bandwidth. This is the list to pass to
    /// [`check_change`] so that a refusal names what a request changed.
    pub fn changed(
        before: (&Gains, &FormationGraph, Option<&ObserverConfig>),
        after: (&Gains, &FormationGraph, Option<&ObserverConfig>),
    ) -> Vec<Parameter> {
        let mut out = Vec::new();
        for name in GAIN_NAMES {
            if gain_value(before.0, name) != gain_value(after.0, name) {
                out.push(Parameter::Gain(name));
            }
        }
        for e in after.1.edges() {
            let (a, b) = (&after.1.names()[e.a], &after.1.names()[e.b]);
            let old = edge_weight(before.1, a, b);
            if old != Some(e.k) {
                out.push(Parameter::Edge {
                    a: a.as_str().into(),
                    b: b.as_str().into(),
                });
            }
        }
        if before.2.map(|o| o.bandwidth_radps) != after.2.map(|o| o.bandwidth_radps) {
            out.push(Parameter::Bandwidth);
        }
        out
    }
}

impl fmt::Display for Parameter {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Parameter::Gain(n) => write!(f, "gain {n}"),
            Parameter::Edge { a, b } => write!(f, "edge {a}-{b} k"),
            Parameter::AllEdges => write!(f, "the heaviest edge's k (every edge in proportion)"),
            Parameter::Bandwidth => write!(f, "disturbance bandwidth_radps"),
            Parameter::Setup => write!(f, "setup"),
        }
    }
}

/// Which side of the value passes.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Bound {
    /// The largest value that passes, the rest held.
    AtMost(f64),
    /// The smallest value that passes, the rest held.
    AtLeast(f64),
}

/// Why the loop is refused.
#[derive(Debug, Clone, PartialEq)]
pub enum Reason {
    /// RK4 at the tick cannot integrate a pole of the law's own state (measurements held):
    /// `|R(MARGIN h s)| > 1` for the stage's pole `s`.
    Rk4 {
        stage: &'static str,
        pole_radps: Complex<f64>,
    },
    /// One vehicle's own loop (no coupling) has a mode slower than [`SLOWEST_OWN_MODE_S`] or
    /// outside the unit circle.
    OwnLoop { radius: f64, time_constant_s: f64 },
    /// The formation mode of coupling `mu` (at most the graph's `mu_max`) has `|z| = radius`.
    Coupling {
        mu_per_s2: f64,
        radius: f64,
        mu_max_per_s2: f64,
    },
    /// A vehicle's `T_max` does not hold it in a hover.
    NoHover { vehicle: usize },
    /// The inputs cannot be checked (the law refuses them, or a plant value is out of range).
    Invalid(String),
    /// The eigenvalues did not converge at this coupling; refused to be safe.
    Numerical { mu_per_s2: f64 },
}

impl fmt::Display for Reason {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Reason::Rk4 { stage, pole_radps } => write!(
                f,
                "the law's {stage} has a pole at {:.4}{:+.4}i rad/s that RK4 at one step a tick \
                 does not integrate stably with a {MARGIN}x margin",
                pole_radps.re, pole_radps.im
            ),
            Reason::OwnLoop {
                radius,
                time_constant_s,
            } => {
                if *radius >= 1.0 - RADIUS_TOL {
                    write!(
                        f,
                        "each vehicle's own closed loop is unstable (|z| = {radius:.6}) for a \
                         vehicle {MARGIN}x slower than the plant model"
                    )
                } else {
                    write!(
                        f,
                        "each vehicle's own closed loop has a mode of {time_constant_s:.0} s \
                         (|z| = {radius:.6}), slower than the {SLOWEST_OWN_MODE_S} s accepted"
                    )
                }
            }
            Reason::Coupling {
                mu_per_s2,
                radius,
                mu_max_per_s2,
            } => write!(
                f,
                "a formation mode of coupling {mu_per_s2:.4} /s² is unstable (|z| = {radius:.6}) \
                 for a vehicle {MARGIN}x slower than the plant model; the graph's couplings reach \
                 {mu_max_per_s2:.4} /s²"
            ),
            Reason::NoHover { vehicle } => {
                write!(f, "vehicle {vehicle}'s T_max cannot hold it in a hover")
            }
            Reason::Invalid(s) => write!(f, "{s}"),
            Reason::Numerical { mu_per_s2 } => write!(
                f,
                "the eigenvalues at coupling {mu_per_s2:.4} /s² did not converge (refused to be safe)"
            ),
        }
    }
}

/// A refusal: what, its value, why, at which rate, and what would pass.
#[derive(Debug, Clone, PartialEq)]
pub struct StabilityError {
    pub parameter: Parameter,
    /// The parameter's value (NaN for [`Parameter::Setup`]).
    pub value: f64,
    pub rate_hz: f64,
    pub reason: Reason,
    /// The nearest value of this parameter that passes at this rate, the rest held; `None` when
    /// no value of it does.
    pub bound: Option<Bound>,
    /// Whether `bound` passes the whole check; if not (no single value passed), it clears this
    /// reason and the loop fails further on, so something else must change too.
    pub alone: bool,
}

impl fmt::Display for StabilityError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        if self.parameter == Parameter::Setup {
            return write!(f, "stability check at {} Hz: {}", self.rate_hz, self.reason);
        }
        write!(
            f,
            "{} = {} is refused at {} Hz: {}; ",
            self.parameter, self.value, self.rate_hz, self.reason
        )?;
        let what = if self.alone {
            "passes"
        } else {
            "clears this (something else must change too)"
        };
        match self.bound {
            Some(Bound::AtMost(v)) => write!(
                f,
                "the largest value of it that {what} at {} Hz is {}",
                self.rate_hz,
                four_figures(v, false)
            ),
            Some(Bound::AtLeast(v)) => write!(
                f,
                "the smallest value of it that {what} at {} Hz is {}",
                self.rate_hz,
                four_figures(v, true)
            ),
            None => write!(f, "no value of it alone passes at {} Hz", self.rate_hz),
        }
    }
}

/// `v` to four significant figures, rounded up or down (towards the side that passes).
fn four_figures(v: f64, up: bool) -> String {
    if v == 0.0 || !v.is_finite() {
        return format!("{v}");
    }
    let digits = 3 - v.abs().log10().floor() as i32;
    let s = 10f64.powi(digits);
    let r = if up { (v * s).ceil() } else { (v * s).floor() } / s;
    format!("{:.*}", digits.max(0) as usize, r)
}

impl std::error::Error for StabilityError {}

/// What the check found.
#[derive(Debug, Clone, PartialEq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize))]
pub struct StabilityReport {
    pub rate_hz: f64,
    /// The graph's largest Laplacian eigenvalue (exact, or an upper bound), /s².
    pub mu_max_per_s2: f64,
    pub mu_max_exact: bool,
    /// Couplings checked: `(0, mu_max]` on the grid.
    pub couplings_checked: usize,
    /// Largest `|z|` of one vehicle's own loop (no coupling), without the translations.
    pub own_radius: f64,
    /// Its time constant, s.
    pub own_time_constant_s: f64,
    /// Largest `|z|` over the couplings checked, and where.
    pub coupled_radius: f64,
    pub coupled_radius_mu_per_s2: f64,
}

/// The spectrum of the graph the check needs.
#[derive(Debug, Clone, PartialEq)]
pub struct LaplacianSpectrum {
    /// Largest eigenvalue, or an upper bound of it, /s².
    pub mu_max: f64,
    /// Whether `mu_max` is the eigenvalue itself.
    pub exact: bool,
    /// Every eigenvalue, ascending, when computed exactly.
    pub eigenvalues: Option<Vec<f64>>,
}

/// The weighted Laplacian `L_jj = Σ_k k_jk`, `L_jk = −k_jk`.
pub fn laplacian(graph: &FormationGraph) -> DMatrix<f64> {
    let n = graph.len();
    let mut l = DMatrix::zeros(n, n);
    for e in graph.edges() {
        l[(e.a, e.a)] += e.k;
        l[(e.b, e.b)] += e.k;
        l[(e.a, e.b)] -= e.k;
        l[(e.b, e.a)] -= e.k;
    }
    l
}

/// The graph's largest Laplacian eigenvalue: exact up to [`EXACT_SPECTRUM_MAX_N`] vehicles,
/// beyond them the bound `max over edges (d_a + d_b)` (the weighted degrees; Gershgorin on the
/// edge-side matrix `W^½ Bᵀ B W^½` scaled by `W^½`), which the eigenvalue never exceeds and
/// which is exact for regular graphs. Removing edges or vehicles (vehicles out of the law) only
/// lowers the eigenvalues, so the full graph covers every subset that flies.
pub fn laplacian_spectrum(graph: &FormationGraph) -> LaplacianSpectrum {
    let n = graph.len();
    if n <= EXACT_SPECTRUM_MAX_N {
        let mut ev: Vec<f64> = SymmetricEigen::new(laplacian(graph))
            .eigenvalues
            .iter()
            .copied()
            .collect();
        ev.sort_by(f64::total_cmp);
        return LaplacianSpectrum {
            mu_max: ev.last().copied().unwrap_or(0.0).max(0.0),
            exact: true,
            eigenvalues: Some(ev),
        };
    }
    LaplacianSpectrum {
        mu_max: anderson_morley(graph),
        exact: false,
        eigenvalues: None,
    }
}

fn anderson_morley(graph: &FormationGraph) -> f64 {
    let deg: Vec<f64> = (0..graph.len())
        .map(|j| graph.neighbours(j).iter().map(|&(_, k)| k).sum())
        .collect();
    graph
        .edges()
        .iter()
        .map(|e| deg[e.a] + deg[e.b])
        .fold(0.0, f64::max)
}

/// The couplings the check linearises for a graph whose largest eigenvalue is `mu_max`:
/// `mu_max` and down from it by [`MU_GRID_RATIO`] while at least `floor`, ascending (none if
/// `mu_max` is below the floor).
pub fn coupling_grid(mu_max: f64, floor: f64) -> Vec<f64> {
    let mut out = Vec::new();
    let mut mu = mu_max;
    while mu >= floor && mu > 0.0 {
        out.push(mu);
        mu /= MU_GRID_RATIO;
    }
    out.reverse();
    out
}

/// RK4's amplification of `ż = s z` over one step `h`: `R(h s)`.
pub fn rk4_amplification(hs: Complex<f64>) -> f64 {
    let one = Complex::new(1.0, 0.0);
    let r = one + hs + hs * hs / 2.0 + hs * hs * hs / 6.0 + hs * hs * hs * hs / 24.0;
    r.norm()
}

/// Roots of `s³ + a s² + b s + c`.
fn cubic_roots(a: f64, b: f64, c: f64) -> Option<[Complex<f64>; 3]> {
    let m = Matrix3::new(0.0, 0.0, -c, 1.0, 0.0, -b, 0.0, 1.0, -a);
    let schur = nalgebra::linalg::Schur::try_new(m, f64::EPSILON, 10_000)?;
    let z = schur.complex_eigenvalues();
    Some([z[0], z[1], z[2]])
}

/// The poles of the law's own state with the measurements held, at a level hover, per stage:
/// (13)-(14) at coupling `mu` (`θ, θ̇, ψ`: `s³ + (kθ2 + λ) s² + (kθ2 λ + kθ1 + k_d + μ) s
/// + λ (kθ1 + μ)`), the estimator (21) (`s² + L_p s + L_v²`, the rest of (21) only feeds it) and
/// the disturbance estimate (`(s + ω)³` or `(s + ω)⁴`).
fn internal_poles(
    gains: &Gains,
    observer: Option<&ObserverConfig>,
    mu: f64,
) -> Vec<(&'static str, Complex<f64>)> {
    let g = gains;
    let mut out = Vec::new();
    let a = g.k_theta2 + g.lambda;
    let b = g.k_theta2 * g.lambda + g.k_theta1 + g.k_d + mu;
    let c = g.lambda * (g.k_theta1 + mu);
    match cubic_roots(a, b, c) {
        Some(r) => out.extend(r.map(|s| ("translational stage (13)-(14)", s))),
        None => out.push((
            "translational stage (13)-(14)",
            Complex::new(f64::INFINITY, 0.0),
        )),
    }
    let disc = g.l_p * g.l_p - 4.0 * g.l_v * g.l_v;
    let sq = Complex::new(disc, 0.0).sqrt();
    for s in [(-g.l_p + sq) / 2.0, (-g.l_p - sq) / 2.0] {
        out.push(("estimator (21)", Complex::new(s.re, s.im)));
    }
    if let Some(o) = observer {
        out.push((
            "disturbance estimate",
            Complex::new(-o.bandwidth_radps, 0.0),
        ));
    }
    out
}

/// The cheap first stage: can RK4 at one step a tick integrate the law's own state? Every pole
/// of [`internal_poles`] at the couplings 0 and `mu_max` (the stage's poles are the roots of a
/// cubic whose coupling term grows with `μ`) must satisfy `|R(MARGIN h s)| ≤ 1`. Microseconds;
/// it refuses what the issue reports (`l_p = 1e6`, an edge of `k = 1e6` at 50 Hz) and is the
/// first thing [`check`] does, so that what it refuses the full check refuses too.
pub fn precheck(
    gains: &Gains,
    observer: Option<&ObserverConfig>,
    mu_max: f64,
    rate_hz: f64,
) -> Result<(), Reason> {
    let h = 1.0 / rate_hz;
    for mu in [0.0, mu_max] {
        for (stage, s) in internal_poles(gains, observer, mu) {
            if !(s.re.is_finite() && s.im.is_finite()) || rk4_amplification(s * (MARGIN * h)) > 1.0
            {
                return Err(Reason::Rk4 {
                    stage,
                    pole_radps: s,
                });
            }
        }
    }
    Ok(())
}

#[derive(Debug, Clone, Copy)]
struct Body {
    p: V3,
    v: V3,
    q: UnitQuaternion<f64>,
    w: V3,
    /// Angular acceleration, which lags the rate loop's demand with the motors.
    alpha: V3,
    /// `∫ I (ω_c − ω)`.
    rate_integral: V3,
    thrust_n: f64,
}

/// One vehicle's loop: its body, the law's state, the setpoint it flies.
#[derive(Debug, Clone, Copy)]
struct VehicleLoop {
    body: Body,
    ctrl: CtrlState,
    held_rate: V3,
    held_thrust_n: f64,
}

/// Which observer and rate-integral states the loop has (absent ones would be modes at exactly
/// 1 that nothing sees).
#[derive(Debug, Clone, Copy)]
struct Layout {
    observer: bool,
    ramp: bool,
    /// Per body axis: the rate loop integrates.
    integral: [bool; 3],
    /// Per body axis: the angular acceleration has a memory (a torque lag, or PX4's `D` on it).
    alpha: [bool; 3],
}

/// Indices in [`flatten`]'s vector.
mod idx {
    pub const P: usize = 0;
    pub const V: usize = 3;
    pub const ROT: usize = 6;
    pub const W: usize = 9;
    pub const THRUST: usize = 12;
    pub const THETA: usize = 13;
    pub const THETA_DOT: usize = 16;
    pub const PSI: usize = 19;
    pub const XI_HAT: usize = 22;
    pub const U: usize = 25;
    pub const HELD_RATE: usize = 28;
    pub const HELD_THRUST: usize = 31;
    pub const ALPHA: usize = 32;
    pub const RATE_INT: usize = 35;
    pub const BASE: usize = 38;
    pub const P_HAT: usize = 38;
    pub const V_HAT: usize = 41;
    pub const D_HAT: usize = 44;
    pub const TILT: usize = 47;
    pub const S_HAT: usize = 48;
}

impl Layout {
    fn dim(&self) -> usize {
        idx::BASE + if self.observer { 10 } else { 0 } + if self.ramp { 3 } else { 0 }
    }

    /// The blocks a level hover splits the linearisation into: north with the pitch, east with
    /// the roll, the vertical with the thrust, the yaw. The positions come first in each.
    fn blocks(&self) -> [Vec<usize>; 4] {
        use idx::*;
        let lateral = |a: usize, r: usize| {
            let mut b = vec![
                P + a,
                V + a,
                ROT + r,
                W + r,
                THETA + a,
                THETA_DOT + a,
                PSI + a,
                XI_HAT + a,
                U + a,
                HELD_RATE + r,
            ];
            if self.alpha[r] {
                b.push(ALPHA + r);
            }
            if self.integral[r] {
                b.push(RATE_INT + r);
            }
            if self.observer {
                b.extend([P_HAT + a, V_HAT + a, D_HAT + a]);
                if self.ramp {
                    b.push(S_HAT + a);
                }
            }
            b
        };
        let mut z = vec![
            P + 2,
            V + 2,
            THRUST,
            THETA + 2,
            THETA_DOT + 2,
            PSI + 2,
            XI_HAT + 2,
            U + 2,
            HELD_THRUST,
        ];
        if self.observer {
            z.extend([P_HAT + 2, V_HAT + 2, D_HAT + 2, TILT]);
            if self.ramp {
                z.push(S_HAT + 2);
            }
        }
        let mut yaw = vec![ROT + 2, W + 2, HELD_RATE + 2];
        if self.alpha[2] {
            yaw.push(ALPHA + 2);
        }
        if self.integral[2] {
            yaw.push(RATE_INT + 2);
        }
        [lateral(0, 1), lateral(1, 0), z, yaw]
    }
}

fn put3(x: &mut [f64], at: usize, v: V3) {
    x[at..at + 3].copy_from_slice(v.as_slice());
}

fn get3(x: &[f64], at: usize) -> V3 {
    V3::new(x[at], x[at + 1], x[at + 2])
}

/// `s − eq` as a vector: attitudes as rotation vectors, and `ψ`, `ξ̂`, `p̂` relative to the
/// position, so that a translation moves the position alone.
fn flatten(l: Layout, s: &VehicleLoop, eq: &VehicleLoop, x: &mut [f64]) {
    use idx::*;
    let (b, e) = (&s.body, &eq.body);
    let (c, ce) = (&s.ctrl, &eq.ctrl);
    let rel = |a: V3, ae: V3| (a - b.p) - (ae - e.p);
    put3(x, P, b.p - e.p);
    put3(x, V, b.v - e.v);
    put3(x, ROT, (e.q.inverse() * b.q).scaled_axis());
    put3(x, W, b.w - e.w);
    x[THRUST] = b.thrust_n - e.thrust_n;
    put3(x, THETA, c.theta - ce.theta);
    put3(x, THETA_DOT, c.theta_dot - ce.theta_dot);
    put3(x, PSI, rel(c.psi, ce.psi));
    put3(x, XI_HAT, rel(c.xi_hat, ce.xi_hat));
    put3(x, U, c.u - ce.u);
    put3(x, HELD_RATE, s.held_rate - eq.held_rate);
    x[HELD_THRUST] = s.held_thrust_n - eq.held_thrust_n;
    put3(x, ALPHA, b.alpha - e.alpha);
    put3(x, RATE_INT, b.rate_integral - e.rate_integral);
    if l.observer {
        put3(x, P_HAT, rel(c.obs.p_hat, ce.obs.p_hat));
        put3(x, V_HAT, c.obs.v_hat - ce.obs.v_hat);
        put3(x, D_HAT, c.obs.d_hat - ce.obs.d_hat);
        x[TILT] = c.obs.tilt_loss_mps2 - ce.obs.tilt_loss_mps2;
        if l.ramp {
            put3(x, S_HAT, c.obs.s_hat - ce.obs.s_hat);
        }
    }
}

/// `eq` moved by `sign · x` in [`flatten`]'s coordinates.
fn displaced(l: Layout, eq: &VehicleLoop, x: &[f64], sign: f64) -> VehicleLoop {
    use idx::*;
    let d3 = |at: usize| get3(x, at) * sign;
    let mut s = *eq;
    let dp = d3(P);
    s.body.p += dp;
    s.body.v += d3(V);
    s.body.q = eq.body.q * UnitQuaternion::from_scaled_axis(d3(ROT));
    s.body.w += d3(W);
    s.body.thrust_n += x[THRUST] * sign;
    s.ctrl.theta += d3(THETA);
    s.ctrl.theta_dot += d3(THETA_DOT);
    s.ctrl.psi += dp + d3(PSI);
    s.ctrl.xi_hat += dp + d3(XI_HAT);
    s.ctrl.u += d3(U);
    s.held_rate += d3(HELD_RATE);
    s.held_thrust_n += x[HELD_THRUST] * sign;
    s.body.alpha += d3(ALPHA);
    s.body.rate_integral += d3(RATE_INT);
    if l.observer {
        s.ctrl.obs.p_hat += dp + d3(P_HAT);
        s.ctrl.obs.v_hat += d3(V_HAT);
        s.ctrl.obs.d_hat += d3(D_HAT);
        s.ctrl.obs.tilt_loss_mps2 += x[TILT] * sign;
        if l.ramp {
            s.ctrl.obs.s_hat += d3(S_HAT);
        }
    }
    s
}

/// One semi-implicit Euler step of a first-order lag of `tau_s` (none at 0).
fn lag<T>(x: T, target: T, h: f64, tau_s: f64) -> T
where
    T: std::ops::Add<Output = T>
        + std::ops::Sub<Output = T>
        + std::ops::Mul<f64, Output = T>
        + Copy,
{
    if tau_s > 0.0 {
        x + (target - x) * (h / tau_s)
    } else {
        target
    }
}

/// Finite-difference step of the linearisation, in SI units about a hover at the origin.
const FD_STEP: f64 = 1e-6;

/// One vehicle's closed loop in the formation mode of coupling `μ`. For `μ > 0` it is two
/// vehicles joined by an edge of `μ/2` and displaced in opposite directions, whose difference
/// feels `Σ k (ξ_j − ξ_k) = μ ξ`: the law itself, not a copy of its equations.
struct ModalLoop {
    law: FormationLaw,
    plant: PlantModel,
    layout: Layout,
    tick_s: f64,
    mass_kg: f64,
    thrust_max_n: f64,
    g_mps2: f64,
    eq: VehicleLoop,
    coupled: bool,
    meas: Vec<Measurement>,
    ctrl: Vec<CtrlState>,
    states: Vec<VehicleLoop>,
}

impl ModalLoop {
    fn new(
        gains: &Gains,
        model: &VehicleModel,
        observer: Option<&ObserverConfig>,
        plant: PlantModel,
        rate_hz: f64,
        mu: f64,
    ) -> Result<Self, String> {
        let coupled = mu > 0.0;
        let n = if coupled { 2 } else { 1 };
        let names = (0..n).map(|i| format!("v{i}")).collect();
        let edges = if coupled {
            vec![Edge {
                a: 0,
                b: 1,
                k: 0.5 * mu,
            }]
        } else {
            Vec::new()
        };
        let graph =
            FormationGraph::new(names, vec![V3::zeros(); n], edges).map_err(|e| e.to_string())?;
        let mut law =
            FormationLaw::new(graph, *gains, vec![model.clone(); n]).map_err(|e| e.to_string())?;
        law.set_observer(observer.copied())
            .map_err(|e| e.to_string())?;
        let t_eq = model.mass_kg * gains.g_mps2;
        let eq = VehicleLoop {
            body: Body {
                p: V3::zeros(),
                v: V3::zeros(),
                q: UnitQuaternion::identity(),
                w: V3::zeros(),
                alpha: V3::zeros(),
                rate_integral: V3::zeros(),
                thrust_n: t_eq,
            },
            ctrl: CtrlState::engage(&V3::zeros()),
            held_rate: V3::zeros(),
            held_thrust_n: t_eq,
        };
        Ok(Self {
            law,
            plant,
            layout: Layout {
                observer: observer.is_some(),
                ramp: observer.is_some_and(|o| o.model == DisturbanceModel::Ramp),
                integral: plant.rate_i_per_s2.map(|i| i > 0.0),
                alpha: plant.rate_d.map(|d| d > 0.0 || plant.torque_tau_s > 0.0),
            },
            tick_s: 1.0 / rate_hz,
            mass_kg: model.mass_kg,
            thrust_max_n: model.thrust_max_n,
            g_mps2: gains.g_mps2,
            eq,
            coupled,
            meas: Vec::with_capacity(n),
            ctrl: Vec::with_capacity(n),
            states: Vec::with_capacity(n),
        })
    }

    /// One tick of `self.states`: the law steps on the positions measured now (the sample as
    /// old as the plant says), the vehicles fly the previous setpoint until the delay has passed
    /// and the new one after it. False if the law refused the step.
    fn tick(&mut self) -> bool {
        let p = self.plant;
        self.meas.clear();
        self.ctrl.clear();
        for (j, x) in self.states.iter().enumerate() {
            // The law remembers the thrust it sent last; here that is the state's own.
            self.law.set_flown_thrust_n(j, x.held_thrust_n);
            self.meas.push(Measurement {
                p_m: x.body.p,
                q: Quat::from_nalgebra(&x.body.q),
                omega_radps: x.body.w,
                position_age_s: Some(p.measurement_age_ticks * self.tick_s),
            });
            self.ctrl.push(x.ctrl);
        }
        let hold = Common(|_| RefSample::default());
        if self
            .law
            .step_rate(0.0, self.tick_s, &hold, &self.meas, &mut self.ctrl)
            .is_err()
        {
            return false;
        }
        let sub = (self.tick_s / p.sub_step_s).ceil().max(1.0);
        let h = self.tick_s / sub;
        let sub = sub as usize;
        let switch_at = (p.setpoint_delay_ticks * sub as f64).round() as usize;
        let [kp, ki, kd, kw] = [
            p.rate_p_per_s,
            p.rate_i_per_s2,
            p.rate_d,
            p.angular_drag_per_s,
        ]
        .map(V3::from);
        for (j, x) in self.states.iter_mut().enumerate() {
            let e = &self.law.evals()[j];
            let new = (e.rate_sp, e.thrust_n.clamp(0.0, self.thrust_max_n));
            let old = (x.held_rate, x.held_thrust_n);
            let b = &mut x.body;
            for i in 0..sub {
                let (w_c, t_c) = if i < switch_at { old } else { new };
                // Semi-implicit Euler at 2 ms: plenty for a linearisation of 10-40 ms ticks.
                let err = w_c - b.w;
                // PX4's D acts on the angular acceleration measured over the last step.
                let w_dot_measured = b.alpha - kw.component_mul(&b.w);
                let demand =
                    kp.component_mul(&err) + b.rate_integral - kd.component_mul(&w_dot_measured);
                b.rate_integral += ki.component_mul(&err) * h;
                b.alpha = lag(b.alpha, demand, h, p.torque_tau_s);
                b.thrust_n = lag(b.thrust_n, t_c, h, p.thrust_tau_s);
                b.w += (b.alpha - kw.component_mul(&b.w)) * h;
                let acc = V3::new(0.0, 0.0, self.g_mps2)
                    - b.q * V3::new(0.0, 0.0, b.thrust_n / self.mass_kg)
                    - b.v * p.drag_per_s;
                b.v += acc * h;
                b.p += b.v * h;
                b.q *= UnitQuaternion::from_scaled_axis(b.w * h);
            }
            x.ctrl = self.ctrl[j];
            x.held_rate = new.0;
            x.held_thrust_n = new.1;
        }
        true
    }

    /// The one-tick map's Jacobian restricted to `block` (columns and rows), by central
    /// differences, and the largest entry that fell outside the block's rows.
    fn block_jacobian(&mut self, block: &[usize]) -> Option<(DMatrix<f64>, f64)> {
        let l = self.layout;
        let dim = l.dim();
        let m = block.len();
        let mut jac = DMatrix::zeros(m, m);
        let mut x = vec![0.0; dim];
        let mut out = [vec![0.0; dim], vec![0.0; dim]];
        let mut leak: f64 = 0.0;
        let mut row_of = vec![usize::MAX; dim];
        for (r, &i) in block.iter().enumerate() {
            row_of[i] = r;
        }
        for (c, &ci) in block.iter().enumerate() {
            x.fill(0.0);
            x[ci] = FD_STEP;
            for (k, sign) in [1.0, -1.0].into_iter().enumerate() {
                self.states.clear();
                self.states.push(displaced(l, &self.eq, &x, sign));
                if self.coupled {
                    self.states.push(displaced(l, &self.eq, &x, -sign));
                }
                if !self.tick() {
                    return None;
                }
                flatten(l, &self.states[0], &self.eq, &mut out[k]);
            }
            for r in 0..dim {
                let d = (out[0][r] - out[1][r]) / (2.0 * FD_STEP);
                if row_of[r] != usize::MAX {
                    jac[(row_of[r], c)] = d;
                } else if self.coupled || r >= 3 {
                    leak = leak.max(d.abs());
                }
            }
        }
        Some((jac, leak))
    }

    /// The eigenvalues of the one-tick map, block by block; east (the mirror of north) only if
    /// `with_east`. Without coupling the positions are left out: a translation of the vehicle
    /// changes nothing else, so they add exactly the three modes at 1 and nothing more.
    fn spectrum(&mut self, with_east: bool) -> Result<Vec<Complex<f64>>, SpectrumError> {
        let mut z = Vec::new();
        for (bi, block) in self.layout.blocks().iter().enumerate() {
            if bi == 1 && !with_east {
                continue;
            }
            let block: Vec<usize> = block
                .iter()
                .copied()
                .filter(|&i| self.coupled || i >= 3)
                .collect();
            let (jac, leak) = self.block_jacobian(&block).ok_or(SpectrumError::Law)?;
            let scale = jac.amax().max(1.0);
            if leak > 1e-6 * scale {
                // The hover no longer splits by axes (a change in the law): the whole matrix.
                return self.full_spectrum();
            }
            z.extend(eigenvalues(jac).ok_or(SpectrumError::Numerical)?);
        }
        Ok(z)
    }

    fn full_spectrum(&mut self) -> Result<Vec<Complex<f64>>, SpectrumError> {
        let mut all: Vec<usize> = self.layout.blocks().concat();
        all.retain(|&i| self.coupled || i >= 3);
        all.sort_unstable();
        let (jac, _) = self.block_jacobian(&all).ok_or(SpectrumError::Law)?;
        eigenvalues(jac).ok_or(SpectrumError::Numerical)
    }
}

impl ModalLoop {
    /// The coupled loop's block Jacobians (north, vertical, yaw), or `None` for the law's
    /// refusal; `Err(())` when the hover no longer splits by axes.
    fn coupled_blocks(&mut self) -> Blocks {
        let blocks = self.layout.blocks();
        let mut out = Vec::with_capacity(3);
        for (bi, block) in blocks.iter().enumerate() {
            if bi == 1 {
                continue;
            }
            let Some((jac, leak)) = self.block_jacobian(block) else {
                return Ok(None);
            };
            if leak > 1e-6 * jac.amax().max(1.0) {
                return Err(());
            }
            out.push(jac);
        }
        Ok(Some(out))
    }
}

/// A coupled loop's block Jacobians: `Ok(None)` where the law refused a step, `Err(())` where the
/// hover does not split by axes.
type Blocks = Result<Option<Vec<DMatrix<f64>>>, ()>;

/// Number of couplings the block Jacobians are interpolated from: the one-tick map is a
/// polynomial of degree 5 in `μ` (RK4's four stages each apply (13) once, and the setpoint made
/// at the new state adds one more through `Ḟ`), so six Chebyshev nodes give it exactly.
const INTERP_NODES: usize = 6;

/// The Lagrange weights of `nodes` at `x`.
fn lagrange(nodes: &[f64], x: f64) -> Vec<f64> {
    (0..nodes.len())
        .map(|i| {
            nodes
                .iter()
                .enumerate()
                .filter(|&(j, _)| j != i)
                .map(|(_, &nj)| (x - nj) / (nodes[i] - nj))
                .product()
        })
        .collect()
}

/// The coupled loop's block Jacobians at any `μ` in `[0, top]`, interpolated from
/// [`INTERP_NODES`] Chebyshev nodes (checked against a direct linearisation at both ends of the
/// grid), or computed directly where the interpolation does not hold.
struct CoupledLoop<'a> {
    s: &'a Setup<'a>,
    plant: PlantModel,
    model: &'a VehicleModel,
    nodes: Vec<f64>,
    at_nodes: Option<Vec<Vec<DMatrix<f64>>>>,
}

impl<'a> CoupledLoop<'a> {
    fn new(s: &'a Setup<'a>, plant: PlantModel, grid: &[f64]) -> Result<Self, Reason> {
        let model = &s.models[0];
        let (lo, top) = (grid[0], grid[grid.len() - 1]);
        let nodes: Vec<f64> = (0..INTERP_NODES)
            .map(|i| {
                let c =
                    ((2 * i + 1) as f64 * std::f64::consts::PI / (2 * INTERP_NODES) as f64).cos();
                0.5 * top * (1.0 - c)
            })
            .collect();
        let mut me = Self {
            s,
            plant,
            model,
            nodes,
            at_nodes: None,
        };
        let mut at = Vec::with_capacity(INTERP_NODES);
        for &mu in &me.nodes {
            match me.direct(mu)? {
                Ok(Some(b)) => at.push(b),
                _ => return Ok(me),
            }
        }
        me.at_nodes = Some(at);
        for mu in [lo, top] {
            let Ok(Some(direct)) = me.direct(mu)? else {
                me.at_nodes = None;
                return Ok(me);
            };
            let interp = me.interpolated(mu).expect("nodes are set");
            let agree = direct
                .iter()
                .zip(&interp)
                .all(|(d, i)| (d - i).amax() <= 1e-8 * d.amax().max(1.0));
            if !agree {
                me.at_nodes = None;
                return Ok(me);
            }
        }
        Ok(me)
    }

    fn direct(&self, mu: f64) -> Result<Blocks, Reason> {
        let s = self.s;
        let mut ml = ModalLoop::new(s.gains, self.model, s.observer, self.plant, s.rate_hz, mu)
            .map_err(Reason::Invalid)?;
        Ok(ml.coupled_blocks())
    }

    fn interpolated(&self, mu: f64) -> Option<Vec<DMatrix<f64>>> {
        let at = self.at_nodes.as_ref()?;
        let w = lagrange(&self.nodes, mu);
        Some(
            (0..at[0].len())
                .map(|b| {
                    let mut m = at[0][b].clone() * w[0];
                    for (i, wi) in w.iter().enumerate().skip(1) {
                        m += &at[i][b] * *wi;
                    }
                    m
                })
                .collect(),
        )
    }

    /// Largest `|z|` at coupling `mu` (∞ where the law refused a step).
    fn radius(&self, mu: f64) -> Result<f64, Reason> {
        let blocks = match self.interpolated(mu) {
            Some(b) => b,
            None => match self.direct(mu)? {
                Ok(Some(b)) => b,
                Ok(None) => return Ok(f64::INFINITY),
                Err(()) => {
                    let mut ml = ModalLoop::new(
                        self.s.gains,
                        self.model,
                        self.s.observer,
                        self.plant,
                        self.s.rate_hz,
                        mu,
                    )
                    .map_err(Reason::Invalid)?;
                    return match ml.full_spectrum() {
                        Ok(z) => Ok(radius(&z)),
                        Err(SpectrumError::Law) => Ok(f64::INFINITY),
                        Err(SpectrumError::Numerical) => Err(Reason::Numerical { mu_per_s2: mu }),
                    };
                }
            },
        };
        let mut r: f64 = 0.0;
        for b in blocks {
            let z = eigenvalues(b).ok_or(Reason::Numerical { mu_per_s2: mu })?;
            r = r.max(radius(&z));
        }
        Ok(r)
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum SpectrumError {
    /// The law refused a perturbed step (its RK4 ran away): unstable.
    Law,
    Numerical,
}

/// Eigenvalues by nalgebra's Schur decomposition with a bounded number of sweeps; a tolerance
/// of 1e-12 converges where the machine epsilon sometimes did not.
fn eigenvalues(jac: DMatrix<f64>) -> Option<Vec<Complex<f64>>> {
    for eps in [1e-12, 1e-10] {
        if let Some(s) = nalgebra::linalg::Schur::try_new(jac.clone(), eps, 100_000) {
            return Some(s.complex_eigenvalues().iter().copied().collect());
        }
    }
    None
}

fn radius(z: &[Complex<f64>]) -> f64 {
    z.iter().map(|z| z.norm()).fold(0.0, f64::max)
}

/// Every eigenvalue of the one-tick map of one vehicle's loop at coupling `mu_per_s2` (a
/// Laplacian eigenvalue of the formation, /s²), about a level hover. At `mu = 0` the three
/// translations (modes at exactly 1) are left out; every other mode is there, east included.
/// For a formation of vehicles of one loop, the union over its Laplacian eigenvalues is the
/// spectrum of the whole formation's loop (gcs/tests/stability.rs checks it).
pub fn modal_spectrum(
    gains: &Gains,
    model: &VehicleModel,
    observer: Option<&ObserverConfig>,
    plant: &PlantModel,
    rate_hz: f64,
    mu_per_s2: f64,
) -> Result<Vec<Complex<f64>>, Reason> {
    plant.validate().map_err(Reason::Invalid)?;
    let mut ml = ModalLoop::new(gains, model, observer, *plant, rate_hz, mu_per_s2)
        .map_err(Reason::Invalid)?;
    ml.spectrum(true).map_err(|e| match e {
        SpectrumError::Law => Reason::Invalid("the law refused a step of the linearisation".into()),
        SpectrumError::Numerical => Reason::Numerical { mu_per_s2 },
    })
}

/// What the check runs on; borrowed from the caller's configuration.
#[derive(Debug, Clone, Copy)]
pub struct Setup<'a> {
    pub gains: &'a Gains,
    pub graph: &'a FormationGraph,
    pub models: &'a [VehicleModel],
    pub observer: Option<&'a ObserverConfig>,
    pub rate_hz: f64,
    pub plant: &'a PlantModel,
}

/// The loop's verdict without naming anything: the reason of the first failure.
fn verdict(s: &Setup<'_>) -> Result<StabilityReport, Reason> {
    if !(s.rate_hz.is_finite() && s.rate_hz > 0.0) {
        return Err(Reason::Invalid(format!(
            "rate_hz = {} must be finite and positive",
            s.rate_hz
        )));
    }
    s.plant.validate().map_err(Reason::Invalid)?;
    s.gains
        .validate()
        .map_err(|e| Reason::Invalid(e.to_string()))?;
    if s.models.len() != s.graph.len() {
        return Err(Reason::Invalid(format!(
            "{} vehicles in the graph but {} vehicle models",
            s.graph.len(),
            s.models.len()
        )));
    }
    for (j, m) in s.models.iter().enumerate() {
        if !(m.mass_kg.is_finite() && m.mass_kg > 0.0) {
            return Err(Reason::Invalid(format!(
                "vehicle {j}: mass_kg = {} must be finite and positive",
                m.mass_kg
            )));
        }
        if m.thrust_max_n.is_nan() || m.thrust_max_n <= m.mass_kg * s.gains.g_mps2 {
            return Err(Reason::NoHover { vehicle: j });
        }
    }
    if let Some(o) = s.observer {
        o.validate(s.gains.g_mps2, f64::INFINITY)
            .map_err(|e| Reason::Invalid(e.to_string()))?;
    }
    let spec = laplacian_spectrum(s.graph);
    precheck(s.gains, s.observer, spec.mu_max, s.rate_hz)?;
    // The loop in acceleration units does not depend on the mass (the law commands `m γ`, the
    // body accelerates by `T/m`) nor, at a hover inside `T_max`, on `T_max` or the inertia (rate
    // mode): one vehicle's model stands for every one (a unit test shows the spectra equal).
    let model = &s.models[0];
    let plant = s.plant.slowed(MARGIN);
    let h = 1.0 / s.rate_hz;
    let mut own_loop = ModalLoop::new(s.gains, model, s.observer, plant, s.rate_hz, 0.0)
        .map_err(Reason::Invalid)?;
    let own = match own_loop.spectrum(false) {
        Ok(z) => radius(&z),
        Err(SpectrumError::Law) => f64::INFINITY,
        Err(SpectrumError::Numerical) => return Err(Reason::Numerical { mu_per_s2: 0.0 }),
    };
    let own_tc = -h / own.ln();
    if own.is_nan() || own > (-h / SLOWEST_OWN_MODE_S).exp() {
        return Err(Reason::OwnLoop {
            radius: own,
            time_constant_s: own_tc,
        });
    }
    let grid = if s.graph.len() > 1 {
        coupling_grid(spec.mu_max, mu_grid_floor(s.gains, s.rate_hz))
    } else {
        Vec::new()
    };
    let (mut worst, mut worst_mu) = (0.0, 0.0);
    if !grid.is_empty() {
        let coupled = CoupledLoop::new(s, plant, &grid)?;
        // From the top: the couplings most likely to fail come first.
        for &mu in grid.iter().rev() {
            let r = coupled.radius(mu)?;
            if r.is_nan() || r >= 1.0 - RADIUS_TOL {
                return Err(Reason::Coupling {
                    mu_per_s2: mu,
                    radius: r,
                    mu_max_per_s2: spec.mu_max,
                });
            }
            if r > worst {
                (worst, worst_mu) = (r, mu);
            }
        }
    }
    Ok(StabilityReport {
        rate_hz: s.rate_hz,
        mu_max_per_s2: spec.mu_max,
        mu_max_exact: spec.exact,
        couplings_checked: grid.len(),
        own_radius: own,
        own_time_constant_s: own_tc,
        coupled_radius: worst,
        coupled_radius_mu_per_s2: worst_mu,
    })
}

/// Whether the service's closed loop is stable at `rate_hz` with these gains, this graph and
/// this disturbance estimate, for the default [`PlantModel`]. A refusal names the parameter whose
/// smallest change (in ratio) makes the loop pass, with that value; when nothing alone passes,
/// the first candidate. Looking for it costs a bisection per gain (up to about a second for a
/// refusal at start); [`check_change`] looks only at what a request changed.
pub fn check(
    gains: &Gains,
    graph: &FormationGraph,
    models: &[VehicleModel],
    observer: Option<&ObserverConfig>,
    rate_hz: f64,
) -> Result<StabilityReport, StabilityError> {
    let plant = PlantModel::default();
    let setup = Setup {
        gains,
        graph,
        models,
        observer,
        rate_hz,
        plant: &plant,
    };
    check_setup(&setup, &all_candidates(&setup))
}

/// As [`check`], blaming a refusal on one of `changed` (see [`Parameter::changed`]); with
/// nothing changed (a start), on any.
pub fn check_change(
    gains: &Gains,
    graph: &FormationGraph,
    models: &[VehicleModel],
    observer: Option<&ObserverConfig>,
    rate_hz: f64,
    changed: &[Parameter],
) -> Result<StabilityReport, StabilityError> {
    let plant = PlantModel::default();
    let setup = Setup {
        gains,
        graph,
        models,
        observer,
        rate_hz,
        plant: &plant,
    };
    if changed.is_empty() {
        check_setup(&setup, &all_candidates(&setup))
    } else {
        check_setup(&setup, changed)
    }
}

/// The check on any [`Setup`] (another plant), blaming one of `candidates`.
pub fn check_setup(
    setup: &Setup<'_>,
    candidates: &[Parameter],
) -> Result<StabilityReport, StabilityError> {
    let reason = match verdict(setup) {
        Ok(r) => return Ok(r),
        Err(r) => r,
    };
    let fail = |parameter, value, bound| StabilityError {
        parameter,
        value,
        rate_hz: setup.rate_hz,
        reason: reason.clone(),
        bound,
        alone: true,
    };
    if matches!(reason, Reason::Invalid(_) | Reason::NoHover { .. }) {
        return Err(fail(Parameter::Setup, f64::NAN, None));
    }
    // The parameter whose smallest change passes; failing that, the one whose smallest change
    // clears this reason (the loop then fails further on, so more than one value must change).
    let here = stage(&Err(reason.clone()));
    for (past, alone) in [(3, true), (here, false)] {
        let mut best: Option<(f64, StabilityError)> = None;
        for c in candidates {
            let Some(value) = parameter_value(setup, c) else {
                continue;
            };
            let Some(bound) = nearest_passing(setup, c, value, past) else {
                continue;
            };
            let (Bound::AtMost(v) | Bound::AtLeast(v)) = bound;
            let distance = (value / v).ln().abs();
            if best.as_ref().is_none_or(|(d, _)| distance < *d) {
                let mut e = fail(c.clone(), value, Some(bound));
                e.alone = alone;
                best = Some((distance, e));
            }
        }
        if let Some((_, e)) = best {
            return Err(e);
        }
    }
    let first = candidates
        .iter()
        .find_map(|c| parameter_value(setup, c).map(|v| (c.clone(), v)));
    Err(match first {
        Some((c, v)) => fail(c, v, None),
        None => fail(Parameter::Setup, f64::NAN, None),
    })
}

/// Every gain, the bandwidth, the heaviest edge (where a graph is too strong, its heaviest edge
/// is what a change would touch first) and every edge in proportion.
fn all_candidates(s: &Setup<'_>) -> Vec<Parameter> {
    let mut out: Vec<Parameter> = GAIN_NAMES.iter().map(|&n| Parameter::Gain(n)).collect();
    if !s.graph.edges().is_empty() {
        out.push(Parameter::AllEdges);
    }
    if s.observer.is_some() {
        out.push(Parameter::Bandwidth);
    }
    if let Some(e) = s.graph.edges().iter().max_by(|x, y| x.k.total_cmp(&y.k)) {
        out.push(Parameter::Edge {
            a: s.graph.names()[e.a].as_str().into(),
            b: s.graph.names()[e.b].as_str().into(),
        });
    }
    out
}

fn gain_value(g: &Gains, name: &str) -> Option<f64> {
    Some(match name {
        "lambda" => g.lambda,
        "l_p" => g.l_p,
        "l_v" => g.l_v,
        "k_d" => g.k_d,
        "k_beta" => g.k_beta,
        "k_q" => g.k_q,
        "k_omega" => g.k_omega,
        "k_theta1" => g.k_theta1,
        "k_theta2" => g.k_theta2,
        _ => return None,
    })
}

fn with_gain(g: &Gains, name: &str, v: f64) -> Gains {
    let mut g = *g;
    let slot = match name {
        "lambda" => &mut g.lambda,
        "l_p" => &mut g.l_p,
        "l_v" => &mut g.l_v,
        "k_d" => &mut g.k_d,
        "k_beta" => &mut g.k_beta,
        "k_q" => &mut g.k_q,
        "k_omega" => &mut g.k_omega,
        "k_theta1" => &mut g.k_theta1,
        _ => &mut g.k_theta2,
    };
    *slot = v;
    g
}

fn edge_weight(graph: &FormationGraph, a: &str, b: &str) -> Option<f64> {
    let (ia, ib) = (graph.index_of(a)?, graph.index_of(b)?);
    graph
        .edges()
        .iter()
        .find(|e| (e.a, e.b) == (ia, ib) || (e.a, e.b) == (ib, ia))
        .map(|e| e.k)
}

fn with_edge(graph: &FormationGraph, a: &str, b: &str, k: f64) -> Option<FormationGraph> {
    let (ia, ib) = (graph.index_of(a)?, graph.index_of(b)?);
    let edges = graph
        .edges()
        .iter()
        .map(|e| {
            if (e.a, e.b) == (ia, ib) || (e.a, e.b) == (ib, ia) {
                Edge { k, ..*e }
            } else {
                *e
            }
        })
        .collect();
    FormationGraph::new(graph.names().to_vec(), graph.offsets().to_vec(), edges).ok()
}

fn parameter_value(s: &Setup<'_>, p: &Parameter) -> Option<f64> {
    match p {
        Parameter::Gain(n) => gain_value(s.gains, n),
        Parameter::Edge { a, b } => edge_weight(s.graph, a, b),
        Parameter::AllEdges => s.graph.edges().iter().map(|e| e.k).reduce(f64::max),
        Parameter::Bandwidth => s.observer.map(|o| o.bandwidth_radps),
        Parameter::Setup => None,
    }
}

/// The graph with every weight times `factor`.
fn scaled_edges(graph: &FormationGraph, factor: f64) -> Option<FormationGraph> {
    let edges = graph
        .edges()
        .iter()
        .map(|e| Edge {
            k: e.k * factor,
            ..*e
        })
        .collect();
    FormationGraph::new(graph.names().to_vec(), graph.offsets().to_vec(), edges).ok()
}

/// The verdict with parameter `p` at `v`, the rest as in `s` (`None` where `p` cannot take `v`).
fn verdict_with(s: &Setup<'_>, p: &Parameter, v: f64) -> Option<Result<StabilityReport, Reason>> {
    Some(match p {
        Parameter::Gain(n) => {
            let g = with_gain(s.gains, n, v);
            verdict(&Setup { gains: &g, ..*s })
        }
        Parameter::Edge { a, b } => {
            if !(v > 0.0 && v <= graph::MAX_GAIN) {
                return None;
            }
            let graph = with_edge(s.graph, a, b, v)?;
            verdict(&Setup {
                graph: &graph,
                ..*s
            })
        }
        Parameter::AllEdges => {
            let graph = scaled_edges(s.graph, v / parameter_value(s, p)?)?;
            verdict(&Setup {
                graph: &graph,
                ..*s
            })
        }
        Parameter::Bandwidth => {
            let o = ObserverConfig {
                bandwidth_radps: v,
                ..*s.observer?
            };
            verdict(&Setup {
                observer: Some(&o),
                ..*s
            })
        }
        Parameter::Setup => return None,
    })
}

/// How far through the check a verdict got: the precheck, one vehicle's loop, the couplings.
fn stage(r: &Result<StabilityReport, Reason>) -> u8 {
    match r {
        Err(Reason::Invalid(_) | Reason::NoHover { .. }) => 0,
        Err(Reason::Rk4 { .. }) => 1,
        Err(Reason::OwnLoop { .. }) => 2,
        Err(Reason::Coupling { .. } | Reason::Numerical { .. }) => 3,
        Ok(_) => 4,
    }
}

/// The nearest value of `p` alone, in ratio, for which the verdict gets past stage `past` (see
/// [`stage`]): the first power of 2 times `value`, down or up, that does, refined by bisection in
/// the logarithm to 0.3 %. `None` if neither direction does within a factor of 2^20.
fn nearest_passing(s: &Setup<'_>, p: &Parameter, value: f64, past: u8) -> Option<Bound> {
    if !(value.is_finite() && value > 0.0) {
        return None;
    }
    let ok = |v: f64| verdict_with(s, p, v).is_some_and(|r| stage(&r) > past);
    let refine = |pass: f64, fail: f64| {
        let (mut lo, mut hi) = (pass.ln(), fail.ln());
        for _ in 0..8 {
            let mid = 0.5 * (lo + hi);
            if ok(mid.exp()) {
                lo = mid;
            } else {
                hi = mid;
            }
        }
        lo.exp()
    };
    for k in 1..=20 {
        let f = 2f64.powi(k);
        let (down, up) = (value / f, value * f);
        let at_most = ok(down).then(|| refine(down, 2.0 * down));
        let at_least = ok(up).then(|| refine(up, 0.5 * up));
        match (at_most, at_least) {
            (Some(a), Some(b)) => {
                return Some(if (value / a).ln() <= (b / value).ln() {
                    Bound::AtMost(a)
                } else {
                    Bound::AtLeast(b)
                })
            }
            (Some(a), None) => return Some(Bound::AtMost(a)),
            (None, Some(b)) => return Some(Bound::AtLeast(b)),
            (None, None) => {}
        }
    }
    None
}

#[cfg(test)]
mod tests {
    use super::*;

    fn model(mass_kg: f64) -> VehicleModel {
        VehicleModel {
            mass_kg,
            inertia_kgm2: Matrix3::from_diagonal(&V3::new(0.13, 0.13, 0.04)),
            thrust_max_n: 21.0 * mass_kg,
        }
    }

    fn table_i_graph(k: f64) -> FormationGraph {
        let names = (1..=4).map(|i| format!("uav{i}")).collect();
        let offsets = vec![
            V3::new(2.0, 2.0, 0.0),
            V3::new(-2.0, 2.0, 0.0),
            V3::new(-2.0, -2.0, 0.0),
            V3::new(2.0, -2.0, 0.0),
        ];
        let edges = [(0, 1), (0, 2), (1, 2), (1, 3)]
            .iter()
            .map(|&(a, b)| Edge { a, b, k })
            .collect();
        FormationGraph::new(names, offsets, edges).unwrap()
    }

    fn observers() -> [Option<ObserverConfig>; 4] {
        let constant = ObserverConfig {
            bandwidth_radps: 3.0,
            max_mps2: 2.5,
            model: DisturbanceModel::Constant,
            rate_feedforward: false,
        };
        let ramp = ObserverConfig {
            bandwidth_radps: 9.0,
            model: DisturbanceModel::Ramp,
            ..constant
        };
        let feedforward = ObserverConfig {
            rate_feedforward: true,
            ..ramp
        };
        [None, Some(constant), Some(ramp), Some(feedforward)]
    }

    /// Greedy pairing distance between two spectra of equal size.
    fn distance(a: &[Complex<f64>], b: &[Complex<f64>]) -> f64 {
        assert_eq!(a.len(), b.len());
        let mut taken = vec![false; b.len()];
        let mut worst: f64 = 0.0;
        for z in a {
            let (i, d) = b
                .iter()
                .enumerate()
                .filter(|(i, _)| !taken[*i])
                .map(|(i, w)| (i, (z - w).norm()))
                .min_by(|x, y| x.1.total_cmp(&y.1))
                .unwrap();
            taken[i] = true;
            worst = worst.max(d);
        }
        worst
    }

    fn loop_at(o: Option<&ObserverConfig>, mu: f64) -> ModalLoop {
        ModalLoop::new(
            &Gains::paper(),
            &model(3.0),
            o,
            PlantModel::default(),
            50.0,
            mu,
        )
        .unwrap()
    }

    /// About a level hover the one-tick map splits by axes, exactly (nothing leaks out of a
    /// block), east has north's spectrum, and the blocks' spectra are the whole matrix's.
    #[test]
    fn the_hover_splits_by_axes_and_east_mirrors_north() {
        for o in observers() {
            for mu in [0.0, 12.0] {
                let mut ml = loop_at(o.as_ref(), mu);
                let blocks = ml.layout.blocks();
                let mut per_block = Vec::new();
                for b in &blocks {
                    let b: Vec<usize> = b.iter().copied().filter(|&i| mu > 0.0 || i >= 3).collect();
                    let (jac, leak) = ml.block_jacobian(&b).unwrap();
                    assert!(leak < 1e-9, "{o:?} μ = {mu}: {leak} leaked");
                    per_block.push(eigenvalues(jac).unwrap());
                }
                let d = distance(&per_block[0], &per_block[1]);
                assert!(d < 1e-9, "{o:?} μ = {mu}: east differs from north by {d}");
                let blockwise = ml.spectrum(true).unwrap();
                let full = ml.full_spectrum().unwrap();
                let d = distance(&blockwise, &full);
                assert!(d < 1e-8, "{o:?} μ = {mu}: blocks and whole differ by {d}");
            }
        }
    }

    /// Without coupling, the positions add exactly three modes at 1 (the translations) and
    /// leave every other mode as it is: leaving them out is exact.
    #[test]
    fn the_positions_add_exactly_the_three_translations() {
        for o in observers() {
            let mut ml = loop_at(o.as_ref(), 0.0);
            let without = ml.spectrum(true).unwrap();
            let mut all: Vec<usize> = ml.layout.blocks().concat();
            all.sort_unstable();
            let (jac, _) = ml.block_jacobian(&all).unwrap();
            let with = eigenvalues(jac).unwrap();
            let mut expected = without.clone();
            expected.extend([Complex::new(1.0, 0.0); 3]);
            let d = distance(&with, &expected);
            assert!(d < 1e-6, "{o:?}: {d}");
            assert!(radius(&without) < 0.999, "{o:?}: {}", radius(&without));
        }
    }

    /// The loop in acceleration units is the same for any mass (and `T_max` above the hover):
    /// one vehicle's model stands for a formation of different ones.
    #[test]
    fn the_spectrum_does_not_depend_on_the_mass() {
        let plant = PlantModel::default();
        for o in observers() {
            for mu in [0.0, 9.0] {
                let z = |m: &VehicleModel| {
                    modal_spectrum(&Gains::paper(), m, o.as_ref(), &plant, 50.0, mu).unwrap()
                };
                let light = z(&VehicleModel {
                    thrust_max_n: 20.0,
                    ..model(1.0)
                });
                let heavy = z(&model(3.0));
                let d = distance(&light, &heavy);
                assert!(d < 1e-7, "{o:?} μ = {mu}: 1 kg and 3 kg differ by {d}");
            }
        }
    }

    /// Halving or doubling the finite-difference step moves no eigenvalue by more than 1e-7,
    /// far below `RADIUS_TOL`'s role: the linearisation is converged.
    #[test]
    fn the_linearisation_does_not_depend_on_the_step() {
        let ramp = observers()[2];
        let z = |eps: f64| {
            let mut ml = loop_at(ramp.as_ref(), 12.0);
            let mut all: Vec<usize> = ml.layout.blocks().concat();
            all.sort_unstable();
            let dim = ml.layout.dim();
            let l = ml.layout;
            let mut jac = DMatrix::zeros(all.len(), all.len());
            let mut x = vec![0.0; dim];
            let (mut fp, mut fm) = (vec![0.0; dim], vec![0.0; dim]);
            for (c, &ci) in all.iter().enumerate() {
                x.fill(0.0);
                x[ci] = eps;
                for (sign, out) in [(1.0, &mut fp), (-1.0, &mut fm)] {
                    ml.states = vec![
                        displaced(l, &ml.eq, &x, sign),
                        displaced(l, &ml.eq, &x, -sign),
                    ];
                    assert!(ml.tick());
                    flatten(l, &ml.states[0], &ml.eq, out);
                }
                for (r, &ri) in all.iter().enumerate() {
                    jac[(r, c)] = (fp[ri] - fm[ri]) / (2.0 * eps);
                }
            }
            eigenvalues(jac).unwrap()
        };
        let base = z(FD_STEP);
        for eps in [0.5 * FD_STEP, 2.0 * FD_STEP, 10.0 * FD_STEP] {
            let d = distance(&base, &z(eps));
            assert!(d < 1e-7, "step {eps}: {d}");
        }
    }

    /// The one-tick map is a polynomial of degree 5 in the coupling: interpolated from six
    /// couplings it matches a direct linearisation anywhere in the range.
    #[test]
    fn the_interpolation_in_the_coupling_is_exact() {
        let plant = PlantModel::default();
        for o in observers() {
            let graph = table_i_graph(3.0);
            let models = vec![model(3.0); 4];
            let s = Setup {
                gains: &Gains::paper(),
                graph: &graph,
                models: &models,
                observer: o.as_ref(),
                rate_hz: 50.0,
                plant: &plant,
            };
            let grid = coupling_grid(12.0, MU_GRID_MIN);
            let c = CoupledLoop::new(&s, plant, &grid).unwrap();
            assert!(
                c.at_nodes.is_some(),
                "{o:?}: the interpolation was not used"
            );
            for mu in [0.013, 0.7, 3.0, 7.77, 11.9] {
                let direct = c.direct(mu).unwrap().unwrap().unwrap();
                let interp = c.interpolated(mu).unwrap();
                for (d, i) in direct.iter().zip(&interp) {
                    let e = (d - i).amax();
                    assert!(e < 1e-8 * d.amax().max(1.0), "{o:?} μ = {mu}: {e}");
                }
            }
        }
    }

    #[test]
    fn the_laplacian_bound_holds_and_is_exact_for_a_ring() {
        let ring = |n: usize, k: f64| {
            let names = (0..n).map(|i| format!("v{i}")).collect();
            let edges = (0..n)
                .map(|i| Edge {
                    a: i,
                    b: (i + 1) % n,
                    k,
                })
                .collect();
            FormationGraph::new(names, vec![V3::zeros(); n], edges).unwrap()
        };
        let exact = laplacian_spectrum(&ring(10, 3.0));
        assert!(exact.exact && (exact.mu_max - 12.0).abs() < 1e-9);
        assert!((anderson_morley(&ring(10, 3.0)) - 12.0).abs() < 1e-12);
        let big = laplacian_spectrum(&ring(1000, 3.0));
        assert!(!big.exact && (big.mu_max - 12.0).abs() < 1e-12);
        // A weighted, irregular graph: the bound is above the eigenvalue.
        let names = (0..6).map(|i| format!("v{i}")).collect();
        let edges = [
            (0, 1, 1.0),
            (1, 2, 7.0),
            (2, 3, 0.5),
            (3, 4, 2.0),
            (4, 5, 9.0),
            (0, 5, 3.0),
            (1, 4, 4.0),
        ]
        .iter()
        .map(|&(a, b, k)| Edge { a, b, k })
        .collect();
        let g = FormationGraph::new(names, vec![V3::zeros(); 6], edges).unwrap();
        let s = laplacian_spectrum(&g);
        let ev = s.eigenvalues.unwrap();
        assert!(ev[0].abs() < 1e-9 && ev[1] > 0.0, "{ev:?}");
        assert!(
            anderson_morley(&g) >= s.mu_max,
            "{} < {}",
            anderson_morley(&g),
            s.mu_max
        );
        let t = laplacian_spectrum(&table_i_graph(3.0)).eigenvalues.unwrap();
        for (a, b) in t.iter().zip([0.0, 3.0, 9.0, 12.0]) {
            assert!((a - b).abs() < 1e-12, "{t:?}");
        }
    }

    #[test]
    fn rk4s_real_axis_limit_and_the_precheck() {
        // RK4's interval of stability on the negative real axis ends at about −2.785.
        assert!(rk4_amplification(Complex::new(-2.78, 0.0)) <= 1.0);
        assert!(rk4_amplification(Complex::new(-2.79, 0.0)) > 1.0);
        assert!(rk4_amplification(Complex::new(0.0, 2.8)) <= 1.0);
        assert!(rk4_amplification(Complex::new(0.0, 2.9)) > 1.0);
        let paper = Gains::paper();
        assert_eq!(precheck(&paper, None, 12.0, 50.0), Ok(()));
        let l_p = Gains { l_p: 1e6, ..paper };
        assert!(matches!(
            precheck(&l_p, None, 12.0, 50.0),
            Err(Reason::Rk4 {
                stage: "estimator (21)",
                ..
            })
        ));
        // Every edge of Table I's graph at 1e6: μ_max = 4e6.
        assert!(matches!(
            precheck(&paper, None, 4e6, 50.0),
            Err(Reason::Rk4 {
                stage: "translational stage (13)-(14)",
                ..
            })
        ));
        // l_p's estimator pole is about −l_p: RK4 with the margin holds to 2.785 / (1.25 h).
        let limit = 2.785 * 50.0 / MARGIN;
        for (v, ok) in [(0.98 * limit, true), (1.02 * limit, false)] {
            let g = Gains { l_p: v, ..paper };
            assert_eq!(precheck(&g, None, 12.0, 50.0).is_ok(), ok, "l_p = {v}");
        }
    }

    fn check_t1(
        g: &Gains,
        k: f64,
        o: Option<&ObserverConfig>,
        rate_hz: f64,
    ) -> Result<StabilityReport, StabilityError> {
        check(
            g,
            &table_i_graph(k),
            &[model(3.0), model(3.0), model(3.0), model(3.0)],
            o,
            rate_hz,
        )
    }

    /// Table I's gains pass at 50 and 100 Hz with and without either model of the estimate,
    /// config/px4-sitl.toml's at 100 Hz.
    #[test]
    fn table_i_passes_at_50_and_100_hz_with_and_without_the_estimate() {
        for rate_hz in [50.0, 100.0] {
            for o in observers().iter().take(3) {
                let r = check_t1(&Gains::paper(), 3.0, o.as_ref(), rate_hz)
                    .unwrap_or_else(|e| panic!("{o:?} at {rate_hz} Hz: {e}"));
                assert!(r.mu_max_exact && (r.mu_max_per_s2 - 12.0).abs() < 1e-9);
                assert!(r.own_time_constant_s < 10.0, "{r:?}");
                assert!(r.coupled_radius < 1.0 && r.couplings_checked > 40);
            }
        }
        let px4 = Gains {
            k_theta1: 1.5,
            k_theta2: 1.5,
            ..Gains::paper()
        };
        let ramp = ObserverConfig {
            max_mps2: 3.0,
            ..observers()[2].unwrap()
        };
        let sih = VehicleModel {
            thrust_max_n: 20.0,
            ..model(1.0)
        };
        check(&px4, &table_i_graph(3.0), &vec![sih; 4], Some(&ramp), 100.0).unwrap();
    }

    /// What the issue reports, at 50 Hz: each refused with the parameter, its value, the rate,
    /// the reason, and a bound that passes while 2 % beyond it does not.
    #[test]
    fn absurd_values_are_refused_with_their_name_the_rate_and_a_bound_that_passes() {
        let paper = Gains::paper();
        let cases: [(Gains, f64, &str, &str); 4] = [
            (
                Gains { l_p: 1e6, ..paper },
                3.0,
                "gain l_p = 1000000",
                "estimator (21)",
            ),
            (
                Gains {
                    k_beta: 500.0,
                    ..paper
                },
                3.0,
                "gain k_beta = 500",
                "own closed loop",
            ),
            (
                Gains { k_q: 1.0, ..paper },
                3.0,
                "gain k_q = 1",
                "own closed loop",
            ),
            (paper, 1e6, "the heaviest edge's k", "translational stage"),
        ];
        for (g, k, name, why) in cases {
            let e = check_t1(&g, k, None, 50.0).unwrap_err();
            let text = e.to_string();
            assert!(
                text.contains(name) && text.contains(why) && text.contains("50 Hz"),
                "{text}"
            );
            let (bound, beyond) = match e.bound {
                Some(Bound::AtMost(b)) => (b, 1.02 * b),
                Some(Bound::AtLeast(b)) => (b, b / 1.02),
                None => panic!("no bound: {text}"),
            };
            let at = |v: f64| match &e.parameter {
                Parameter::Gain(n) => check_t1(&with_gain(&g, n, v), k, None, 50.0),
                Parameter::AllEdges => check_t1(&g, v, None, 50.0),
                p => panic!("{p:?}"),
            };
            assert!(at(bound).is_ok(), "{text}: the bound fails");
            assert!(at(beyond).is_err(), "{text}: 2 % beyond the bound passes");
        }
        // k_q: the direction that passes is up.
        let e = check_t1(&Gains { k_q: 1.0, ..paper }, 3.0, None, 50.0).unwrap_err();
        assert!(
            matches!(e.bound, Some(Bound::AtLeast(b)) if b > 1.0 && b < 20.0),
            "{e}"
        );
    }

    /// A large `k_β` is refused at 50 Hz, and a request that changed `k_d` alone is blamed on
    /// `k_d`, not on the gain the search would find nearest.
    #[test]
    fn a_refusal_names_what_the_request_changed() {
        let paper = Gains::paper();
        let g = Gains { k_d: 0.2, ..paper };
        let graph = table_i_graph(3.0);
        let changed = Parameter::changed((&paper, &graph, None), (&g, &graph, None));
        assert_eq!(changed, vec![Parameter::Gain("k_d")]);
        let models = vec![model(3.0); 4];
        let e = check_change(&g, &graph, &models, None, 50.0, &changed).unwrap_err();
        assert_eq!(e.parameter, Parameter::Gain("k_d"), "{e}");
        assert!(
            matches!(e.bound, Some(Bound::AtLeast(b)) if b > 0.2 && b < 5.0),
            "{e}"
        );
        assert!(e.to_string().contains("gain k_d = 0.2"), "{e}");
    }

    /// Two problems at once (at 25 Hz Table I's `k_β` and a ramp model at twice its bandwidth
    /// limit there): no single value passes, so the refusal names the change that clears the
    /// first problem and says that something else must change too.
    #[test]
    fn with_two_problems_the_refusal_names_the_first_and_says_so() {
        let ramp = observers()[2];
        let e = check_t1(&Gains::paper(), 3.0, ramp.as_ref(), 25.0).unwrap_err();
        assert!(!e.alone, "{e}");
        assert_eq!(e.parameter, Parameter::Gain("k_beta"), "{e}");
        assert!(matches!(e.reason, Reason::OwnLoop { .. }), "{e}");
        let Some(Bound::AtMost(b)) = e.bound else {
            panic!("{e}")
        };
        let g = Gains {
            k_beta: b,
            ..Gains::paper()
        };
        let after = check_t1(&g, 3.0, ramp.as_ref(), 25.0).unwrap_err();
        assert!(matches!(after.reason, Reason::Coupling { .. }), "{after}");
        assert!(
            e.to_string().contains("something else must change too"),
            "{e}"
        );
    }

    /// Edges far too weak to matter have no coupling on the grid: their formation modes are
    /// translations moved inwards by too little to tell from 1, not instabilities.
    #[test]
    fn a_very_weak_graph_is_not_mistaken_for_an_unstable_one() {
        assert!(coupling_grid(1e-4, mu_grid_floor(&Gains::paper(), 100.0)).is_empty());
        check_t1(&Gains::paper(), 1e-5, None, 100.0).unwrap();
    }

    #[test]
    fn inputs_that_cannot_be_checked_are_refused_without_a_panic() {
        let paper = Gains::paper();
        let graph = table_i_graph(3.0);
        let models = vec![model(3.0); 4];
        let e = check(&paper, &graph, &models[..3], None, 50.0).unwrap_err();
        assert_eq!(e.parameter, Parameter::Setup);
        assert!(
            e.to_string().contains("4 vehicles in the graph but 3"),
            "{e}"
        );
        for rate_hz in [0.0, f64::NAN, -50.0] {
            let e = check(&paper, &graph, &models, None, rate_hz).unwrap_err();
            assert!(e.to_string().contains("rate_hz"), "{e}");
        }
        let weak = vec![
            VehicleModel {
                thrust_max_n: 20.0,
                ..model(3.0)
            };
            4
        ];
        let e = check(&paper, &graph, &weak, None, 50.0).unwrap_err();
        assert!(matches!(e.reason, Reason::NoHover { vehicle: 0 }), "{e}");
        let bad = Gains { l_v: -1.0, ..paper };
        let e = check(&bad, &graph, &models, None, 50.0).unwrap_err();
        assert!(e.to_string().contains("l_v"), "{e}");
        let plant = PlantModel {
            setpoint_delay_ticks: 2.0,
            ..PlantModel::default()
        };
        let s = Setup {
            gains: &paper,
            graph: &graph,
            models: &models,
            observer: None,
            rate_hz: 50.0,
            plant: &plant,
        };
        let e = check_setup(&s, &[]).unwrap_err();
        assert!(e.to_string().contains("setpoint_delay_ticks"), "{e}");
    }

    /// One vehicle has no formation modes: its own loop alone decides.
    #[test]
    fn a_single_vehicle_is_checked_on_its_own_loop() {
        let g = FormationGraph::new(vec!["solo".into()], vec![V3::zeros()], vec![]).unwrap();
        let r = check(&Gains::paper(), &g, &[model(3.0)], None, 50.0).unwrap();
        assert_eq!(r.couplings_checked, 0);
        let big = Gains {
            k_beta: 500.0,
            ..Gains::paper()
        };
        assert!(check(&big, &g, &[model(3.0)], None, 50.0).is_err());
    }
}
