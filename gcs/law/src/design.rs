//! Gains designed for the vehicles (docs/disturbance.md §7): `kθ1 = kθ2`, the disturbance
//! estimate's limit `max_mps2`, its model and bandwidth, chosen from what a configuration knows
//! (masses, `T_max`, the control rate, the reference's acceleration and margin, an expected
//! disturbance) so that the estimate gets the most authority that conditions (26) and (16) allow
//! with stated margins and the closed loop passes [`stability`](crate::stability) at the rate;
//! and the trade-off behind the choice as a table.
//!
//! Every term of the bound (15) on `‖F_cmd‖` is paid from one budget: the reference's
//! acceleration `δ_d`, the law's feedback `√3 (kθ1 + kθ2)` and the compensation `max_mps2`. (26)
//! caps their sum below `g`, (16) below `T_max/m − g`. The design keeps the reference its share,
//! gives the feedback its floor and the estimate the rest. It lives beside the checks it is
//! built from and is as pure as they are: no I/O, no clock.

use std::f64::consts::{FRAC_PI_2, PI};

use nalgebra::Complex;

use super::disturbance::{DisturbanceModel, ObserverConfig};
use super::formation::VehicleModel;
use super::gains::{GainReport, Gains, ThrustCheck};
use super::graph::FormationGraph;
use super::stability::{self, PlantModel, Setup, StabilityError};

/// The floor of `kθ1 = kθ2` when the estimate's authority is maximised: the θ loop
/// `θ̈ + kθ2 θ̇ + kθ1 θ` then has `ω_n = 1 rad/s` and `ζ = 0.5`, and what the estimate misses
/// reaches `θ` with the static gain `1/kθ1 = 1 s²`. Below it the formation converges slower and
/// softer for every centimetre of authority gained. (kθ = 1 is what flew the mixed
/// vehicles to 1.9 cm.)
pub const K_THETA_MIN: f64 = 1.0;
/// The ceiling: Table I's 2. Above it (26) leaves less than 2.9 m/s² for anything else.
pub const K_THETA_MAX: f64 = 2.0;
/// Kept between `T^b` of (16) and `T_max`, as a fraction of `T_max` (for the attitude loop's
/// differential thrust; `T^b` already adds every term's worst case at once).
pub const THRUST_MARGIN: f64 = 0.02;
/// With an expected disturbance, `max_mps2` covers it by this much more (the estimate's noise
/// and the gusts ride on top of the mean; at exactly the mean the estimate sits on its limit).
pub const DISTURBANCE_MARGIN: f64 = 0.25;
/// The reference keeps at least this `sup ‖v̇_d‖`, m/s², whatever the configured one needs:
/// reference and formation changes in flight are blended within it (a 1 m/s step of a constant
/// `v_d` in 35/16 = 2.2 s).
pub const REFERENCE_ACCEL_MIN_MPS2: f64 = 1.0;
/// The highest bandwidth the design picks by itself, rad/s: position noise reaches `d̂`
/// amplified by `ω²`. On PX4 SIH (EKF2's estimate) 7.5-11 rad/s were alike and 15 followed the
/// estimator's noise (docs/px4.md §12.9). Exact positions (motion capture) can take the rate's
/// limit, set by hand.
pub const BANDWIDTH_CAP_RADPS: f64 = 9.0;
/// The gusts the rejection figures are for: first-order (Ornstein-Uhlenbeck, as vehicle-sim's)
/// with this correlation time, s; their corner is at `1/τ` = 0.5 rad/s.
pub const GUST_TAU_S: f64 = 2.0;
/// The control rates the gust table compares, Hz.
pub const GUST_RATES_HZ: [f64; 4] = [25.0, 50.0, 100.0, 125.0];
/// The candidate `kθ` of the trade-off table (the chosen one is added).
pub const K_THETA_GRID: [f64; 7] = [0.5, 0.75, 1.0, 1.25, 1.5, 1.75, 2.0];
/// The bandwidths tried for a model: its limit times this ratio, again and again, down to
/// [`BANDWIDTH_FLOOR_RADPS`].
const BANDWIDTH_STEP: f64 = 0.9;
/// Up to this many vehicles the table has a thrust column each; beyond, the least headroom.
const MAX_VEHICLE_COLUMNS: usize = 6;
const BANDWIDTH_FLOOR_RADPS: f64 = 1.0;

const SQRT3: f64 = 1.732_050_807_568_877_2;

/// What the configuration fixed; `None` is `"auto"`, for the design to choose.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Held {
    /// `(kθ1, kθ2)`.
    pub k_theta: Option<(f64, f64)>,
    pub max_mps2: Option<f64>,
    pub model: Option<DisturbanceModel>,
    pub bandwidth_radps: Option<f64>,
    /// Always as configured (it needs the ramp model).
    pub rate_feedforward: bool,
}

/// What the design is given.
#[derive(Debug, Clone, Copy)]
pub struct DesignInputs<'a> {
    /// Every gain but `kθ1`, `kθ2` is held as it is (and those too when [`Held::k_theta`] is
    /// set); `g_mps2` is the law's gravity.
    pub gains: Gains,
    pub graph: &'a FormationGraph,
    pub models: &'a [VehicleModel],
    pub rate_hz: f64,
    /// `reference.accel_margin`: the reference's limit is the (26) room times `1 − margin`.
    pub accel_margin: f64,
    /// `sup ‖v̇_d‖` of the configured reference, m/s² (the design keeps at least
    /// [`REFERENCE_ACCEL_MIN_MPS2`]).
    pub reference_accel_mps2: f64,
    /// The largest disturbance expected, m/s² (`disturbance.expected_mps2`), if known.
    pub expected_mps2: Option<f64>,
    pub held: Held,
}

/// The designed values and how they sit against the conditions.
#[derive(Debug, Clone, PartialEq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize))]
pub struct GainDesign {
    pub k_theta1: f64,
    pub k_theta2: f64,
    /// The estimate's limit, m/s²: its authority.
    pub max_mps2: f64,
    pub model: DisturbanceModel,
    pub bandwidth_radps: f64,
    pub rate_feedforward: bool,
    /// `reference.accel_margin` to fly with: the configured one, or higher where (16) binds (the
    /// reference's limit must then stay below what (26) alone would give it).
    pub accel_margin: f64,
    /// The service's limit on `sup ‖v̇_d‖` with these values, m/s².
    pub reference_limit_mps2: f64,
    /// The reference's share kept by the design, m/s².
    pub reference_reserved_mps2: f64,
    /// Room for `√3 (kθ1 + kθ2) + max_mps2` with the reference's share kept: by (26) with the
    /// margin, `g − reserved/(1 − accel_margin)`, and by (16) with [`THRUST_MARGIN`],
    /// `min_j (1 − margin) T_max_j/m_j − g − reserved`, m/s².
    pub budget_26_mps2: f64,
    pub budget_16_mps2: f64,
    /// Which of them binds: `"(26)"` or `"(16) <vehicle>"`.
    pub binding: String,
    /// The configuration keys the design chose (the rest were held).
    pub designed: Vec<String>,
    /// (16) per vehicle at the service's limit, `T^b` against `T_max`.
    pub thrust: Vec<ThrustCheck>,
    /// The stability check's largest `|z|` of one vehicle's own loop and over the couplings.
    pub own_radius: f64,
    pub coupled_radius: f64,
}

impl GainDesign {
    pub fn observer(&self) -> ObserverConfig {
        ObserverConfig {
            bandwidth_radps: self.bandwidth_radps,
            max_mps2: self.max_mps2,
            model: self.model,
            rate_feedforward: self.rate_feedforward,
        }
    }

    /// `gains` with the designed `kθ1`, `kθ2`.
    pub fn gains(&self, gains: &Gains) -> Gains {
        Gains {
            k_theta1: self.k_theta1,
            k_theta2: self.k_theta2,
            ..*gains
        }
    }
}

/// One candidate `kθ` of the trade-off.
#[derive(Debug, Clone, PartialEq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize))]
pub struct KThetaRow {
    /// `kθ1 = kθ2`.
    pub k_theta: f64,
    /// `1/kθ1`: what the estimate misses reaches `θ` with this static gain, s².
    pub static_gain_s2: f64,
    /// `ζ = kθ2 / (2 √kθ1)` of the θ loop.
    pub damping: f64,
    /// The largest `max_mps2` (26) and (16) allow with the reference's share kept, m/s²
    /// (`None`: no room at all).
    pub max_mps2: Option<f64>,
    /// The reference's limit at this `kθ` with the chosen `max_mps2` kept, m/s² (`None`: that
    /// authority does not fit).
    pub reference_limit_mps2: Option<f64>,
    /// (16) per vehicle at this `kθ`, the chosen `max_mps2` and that limit.
    pub thrust: Vec<ThrustCheck>,
    /// Whether `max_mps2` covers the expected disturbance with [`DISTURBANCE_MARGIN`].
    pub covers_expected: Option<bool>,
    /// The gusts' effect at this `kθ` with the chosen estimate: RMS of `θ` per m/s² RMS of
    /// their acceleration, m ([`gust_theta_rms`]).
    pub theta_rms_m_per_mps2: f64,
    /// The stability check at the rate with the chosen estimate.
    pub stable: bool,
}

/// What gust rejection a control rate and a bandwidth buy.
#[derive(Debug, Clone, PartialEq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize))]
pub struct GustRow {
    pub rate_hz: f64,
    pub model: DisturbanceModel,
    pub bandwidth_radps: f64,
    /// `|1 − G(j/τ)|` ([`residual_gain`]) at the gusts' corner.
    pub residual_at_corner: f64,
    /// RMS of `θ` per m/s² RMS of the gusts' acceleration, m ([`gust_theta_rms`], the chosen
    /// `kθ`).
    pub theta_rms_m_per_mps2: f64,
    /// The same as a fraction of what it is without the estimate.
    pub fraction_left: f64,
    /// The stability check at this rate with the chosen gains and this estimate.
    pub stable: bool,
}

/// The trade-off table of a design.
#[derive(Debug, Clone, PartialEq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize))]
pub struct TradeOff {
    pub rate_hz: f64,
    pub g_mps2: f64,
    /// `reference.accel_margin` as configured.
    pub accel_margin: f64,
    pub thrust_margin: f64,
    pub disturbance_margin: f64,
    pub expected_mps2: Option<f64>,
    pub k_theta_min: f64,
    pub k_theta_max: f64,
    pub bandwidth_cap_radps: f64,
    pub gust_tau_s: f64,
    /// What the design chooses (with every value the configuration left to it).
    pub design: GainDesign,
    /// Whether the configuration flies it (else it is what `"auto"` would give).
    pub applied: bool,
    pub rows: Vec<KThetaRow>,
    pub gusts: Vec<GustRow>,
}

/// Why no design exists: the configuration key to change and why.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{key}: {reason}")]
pub struct DesignError {
    pub key: &'static str,
    pub reason: String,
    /// The stability check's refusal, when that is the reason.
    pub stability: Option<Box<StabilityError>>,
}

fn fail(key: &'static str, reason: impl Into<String>) -> DesignError {
    DesignError {
        key,
        reason: reason.into(),
        stability: None,
    }
}

/// `1 − G(s)` at `s = jω`: the part of a disturbance at `omega_radps` the estimate leaves, for
/// the observer's continuous-time error dynamics (docs/disturbance.md §2):
/// `s (s² + 3ω_o s + 3ω_o²) / (s + ω_o)³` for the constant model, `s² (s² + 4ω_o s + 6ω_o²) /
/// (s + ω_o)⁴` for the ramp model, `ω_o` the bandwidth. The hold of the measurement over a tick
/// and the tick of delay are not in it (the stability check has them).
pub fn residual_gain(model: DisturbanceModel, bandwidth_radps: f64, omega_radps: f64) -> f64 {
    let s = Complex::new(0.0, omega_radps);
    let w = bandwidth_radps;
    let r = match model {
        DisturbanceModel::Constant => s * (s * s + s * (3.0 * w) + 3.0 * w * w) / (s + w).powi(3),
        DisturbanceModel::Ramp => s * s * (s * s + s * (4.0 * w) + 6.0 * w * w) / (s + w).powi(4),
    };
    r.norm()
}

/// How far first-order gusts move `θ`, per unit of their acceleration: the RMS of `θ`, m, per
/// m/s² RMS of a disturbance with the spectrum `S(ω) ∝ 1/(1 + ω²τ²)` (correlation time `tau_s`,
/// as vehicle-sim's gusts), through what the estimate leaves, `1 − G` ([`residual_gain`]; all of
/// it for `None`), and the θ loop of (13) linearised, `H(s) = 1/(s² + kθ2 s + kθ1)`:
/// `(∫ |1 − G|² |H|² S dω / ∫ S dω)^½`. With `ω = tan(φ)/τ` the weight becomes uniform in
/// `φ ∈ [0, π/2)`; Simpson's rule. The θ loop stands for the formation's softest response (the
/// formation modes add the Laplacian's stiffness, docs/disturbance.md §5).
pub fn gust_theta_rms(
    estimate: Option<(DisturbanceModel, f64)>,
    k_theta1: f64,
    k_theta2: f64,
    tau_s: f64,
) -> f64 {
    const N: usize = 2048;
    let h = FRAC_PI_2 / N as f64;
    let f = |i: usize| {
        if i == N {
            // ω → ∞: H vanishes.
            return 0.0;
        }
        let omega = (i as f64 * h).tan() / tau_s;
        let left = estimate.map_or(1.0, |(m, b)| residual_gain(m, b, omega));
        let s = Complex::new(0.0, omega);
        let theta = 1.0 / (s * s + s * k_theta2 + k_theta1);
        (left * theta.norm()).powi(2)
    };
    let mut sum = f(0) + f(N);
    for i in 1..N {
        sum += f(i) * if i % 2 == 1 { 4.0 } else { 2.0 };
    }
    (sum * h / 3.0 * 2.0 / PI).sqrt()
}

/// The budget and the reference's share for these inputs.
struct Budget {
    reserved: f64,
    b26: f64,
    b16: f64,
    /// `min_j (1 − THRUST_MARGIN) T_max_j/m_j − g`: the (16) room for `‖F_cmd‖`.
    a16: f64,
    worst: usize,
}

impl Budget {
    fn new(i: &DesignInputs<'_>) -> Self {
        let g = i.gains.g_mps2;
        let reserved = i.reference_accel_mps2.max(REFERENCE_ACCEL_MIN_MPS2);
        let (worst, a16) = i
            .models
            .iter()
            .map(|m| (1.0 - THRUST_MARGIN) * m.thrust_max_n / m.mass_kg - g)
            .enumerate()
            .min_by(|a, b| a.1.total_cmp(&b.1))
            .unwrap_or((0, f64::INFINITY));
        Self {
            reserved,
            b26: g - reserved / (1.0 - i.accel_margin),
            b16: a16 - reserved,
            a16,
            worst,
        }
    }

    fn total(&self) -> f64 {
        self.b26.min(self.b16)
    }

    /// The reference's limit for `x = √3 (kθ1 + kθ2) + max_mps2`, and the margin that gives it:
    /// the (26) room less the configured margin, or less where (16) needs it.
    fn limit(&self, g: f64, margin: f64, x: f64) -> (f64, f64) {
        let by26 = (g - x) * (1.0 - margin);
        let by16 = self.a16 - x;
        if by16 < by26 {
            (by16, 1.0 - by16 / (g - x))
        } else {
            (by26, margin)
        }
    }
}

fn check_inputs(i: &DesignInputs<'_>) -> Result<(), DesignError> {
    i.gains
        .validate()
        .map_err(|e| fail("gains", e.to_string()))?;
    let g = i.gains.g_mps2;
    if !(i.rate_hz.is_finite() && i.rate_hz > 0.0) {
        return Err(fail("service.rate_hz", "must be finite and positive"));
    }
    if !(0.0..=0.99).contains(&i.accel_margin) {
        return Err(fail("reference.accel_margin", "must be in [0, 0.99]"));
    }
    if i.held.rate_feedforward && i.held.model == Some(DisturbanceModel::Constant) {
        return Err(fail(
            "disturbance",
            "rate_feedforward needs model = \"ramp\"",
        ));
    }
    if !(i.reference_accel_mps2.is_finite() && i.reference_accel_mps2 >= 0.0) {
        return Err(fail("reference", "its sup ‖v̇_d‖ must be finite"));
    }
    if let Some(e) = i.expected_mps2 {
        if !(e.is_finite() && e >= 0.0 && e < g) {
            return Err(fail(
                "disturbance.expected_mps2",
                format!("{e} must be finite and in [0, g = {g})"),
            ));
        }
    }
    if i.models.is_empty() || i.models.len() != i.graph.len() {
        return Err(fail(
            "vehicle",
            format!(
                "{} vehicle models for {} vehicles in the graph",
                i.models.len(),
                i.graph.len()
            ),
        ));
    }
    for (j, m) in i.models.iter().enumerate() {
        if !(m.mass_kg.is_finite() && m.mass_kg > 0.0 && m.thrust_max_n > m.mass_kg * g) {
            return Err(fail(
                "vehicle",
                format!("{}: T_max must exceed m g", i.graph.names()[j]),
            ));
        }
    }
    Ok(())
}

/// `kθ1, kθ2` and `max_mps2` from the budget (or as held).
fn split(i: &DesignInputs<'_>, b: &Budget) -> Result<(f64, f64, f64), DesignError> {
    let g = i.gains.g_mps2;
    let total = b.total();
    let need = i.expected_mps2.map(|e| e * (1.0 + DISTURBANCE_MARGIN));
    let binding = if b.b16 < b.b26 {
        let j = b.worst;
        let m = &i.models[j];
        format!(
            "(16) binds: {}'s thrust, {} N for {} kg, gives (1 − {THRUST_MARGIN}) T_max/m − g = \
             {:.4} m/s² in all",
            i.graph.names()[j],
            m.thrust_max_n,
            m.mass_kg,
            b.a16
        )
    } else {
        format!("(26) binds: the law's bound (15) must stay below g = {g}")
    };
    let room = |what: &str| {
        format!(
            "{what}: (26) with reference.accel_margin = {} leaves {:.4} m/s² and (16) with {} % of \
             T_max kept leaves {:.4} m/s² for √3 (kθ1 + kθ2) + max_mps2 once the reference keeps \
             {:.4} m/s²; {binding}",
            i.accel_margin,
            b.b26,
            THRUST_MARGIN * 100.0,
            b.b16,
            b.reserved
        )
    };
    let (k1, k2, c) = match (i.held.k_theta, i.held.max_mps2) {
        (Some((k1, k2)), Some(c)) => (k1, k2, c),
        (Some((k1, k2)), None) => {
            let c = total - SQRT3 * (k1 + k2);
            if c <= 0.0 {
                return Err(fail(
                    "disturbance.max_mps2",
                    room(&format!(
                        "no room for the estimate with kθ1 = {k1}, kθ2 = {k2} held"
                    )),
                ));
            }
            (k1, k2, c)
        }
        (None, held_c) => {
            let c_min = held_c.or(need).unwrap_or(0.0);
            let k = match (held_c, need) {
                (None, None) => K_THETA_MIN,
                _ => ((total - c_min) / (2.0 * SQRT3)).min(K_THETA_MAX),
            };
            if k < K_THETA_MIN {
                let key = if held_c.is_some() {
                    "disturbance.max_mps2"
                } else if need.is_some() {
                    "disturbance.expected_mps2"
                } else {
                    "gains"
                };
                return Err(fail(
                    key,
                    room(&format!(
                        "{c_min:.4} m/s² of compensation leaves kθ = {k:.4}, below the floor \
                         {K_THETA_MIN}"
                    )),
                ));
            }
            let c = held_c.unwrap_or(total - 2.0 * SQRT3 * k);
            if c <= 0.0 {
                return Err(fail(
                    "gains",
                    room(&format!(
                        "no room for the estimate even at kθ = {K_THETA_MIN}"
                    )),
                ));
            }
            (k, k, c)
        }
    };
    if c >= g {
        return Err(fail(
            "disturbance.max_mps2",
            format!("{c:.4} must stay below g = {g}"),
        ));
    }
    Ok((k1, k2, c))
}

/// The observers to try, best gust rejection first.
fn observer_candidates(
    i: &DesignInputs<'_>,
    k_theta: (f64, f64),
    max_mps2: f64,
) -> Vec<ObserverConfig> {
    let models: Vec<DisturbanceModel> = match i.held.model {
        Some(m) => vec![m],
        None if i.held.rate_feedforward => vec![DisturbanceModel::Ramp],
        None => vec![DisturbanceModel::Ramp, DisturbanceModel::Constant],
    };
    let mut out = Vec::new();
    for model in models {
        let limit = model.max_bandwidth_radps(i.rate_hz);
        match i.held.bandwidth_radps {
            Some(b) if b <= limit => out.push((model, b)),
            Some(_) => {}
            None => {
                let mut b = limit.min(BANDWIDTH_CAP_RADPS);
                while b >= BANDWIDTH_FLOOR_RADPS.min(limit) {
                    out.push((model, b));
                    b *= BANDWIDTH_STEP;
                }
            }
        }
    }
    let mut scored: Vec<(f64, ObserverConfig)> = out
        .into_iter()
        .map(|(model, bandwidth_radps)| {
            (
                gust_theta_rms(
                    Some((model, bandwidth_radps)),
                    k_theta.0,
                    k_theta.1,
                    GUST_TAU_S,
                ),
                ObserverConfig {
                    bandwidth_radps,
                    max_mps2,
                    model,
                    rate_feedforward: i.held.rate_feedforward,
                },
            )
        })
        .collect();
    scored.sort_by(|a, b| a.0.total_cmp(&b.0));
    scored.into_iter().map(|(_, o)| o).collect()
}

/// The stability check's verdict alone: no search for a bound (a refusal's bisection costs up to
/// a second).
fn passes(
    gains: &Gains,
    i: &DesignInputs<'_>,
    o: &ObserverConfig,
    rate_hz: f64,
) -> Option<stability::StabilityReport> {
    let plant = PlantModel::default();
    let setup = Setup {
        gains,
        graph: i.graph,
        models: i.models,
        observer: Some(o),
        rate_hz,
        plant: &plant,
    };
    stability::check_setup(&setup, &[]).ok()
}

/// Chooses `kθ1 = kθ2`, `max_mps2`, the model and the bandwidth (whatever [`Held`] leaves open):
///
/// 1. The reference keeps `δ = max(its sup ‖v̇_d‖, REFERENCE_ACCEL_MIN_MPS2)`. With it, (26)
///    leaves `g − δ/(1 − accel_margin)` and (16) leaves `min_j 0.98 T_max_j/m_j − g − δ` for
///    `√3 (kθ1 + kθ2) + max_mps2`; the smaller is the budget.
/// 2. Without an expected disturbance, `kθ = K_THETA_MIN` and the estimate gets the rest: the
///    most authority the budget allows. With one, `max_mps2` must cover it by
///    `DISTURBANCE_MARGIN`, and `kθ` is the largest (up to `K_THETA_MAX`) that leaves that much;
///    the estimate gets the rest. A held `max_mps2` is treated as that need; held `kθ`s leave
///    the estimate the rest.
/// 3. The model and bandwidth: of each model's bandwidths (its limit at the rate, capped at
///    `BANDWIDTH_CAP_RADPS`, and 0.9 times less, down to 1 rad/s), the one that passes the
///    stability check at the rate with the smallest [`gust_theta_rms`] of `GUST_TAU_S` gusts.
/// 4. `accel_margin` is raised where (16) binds, so that the service's reference limit is no more
///    than what (16) leaves.
pub fn design(i: &DesignInputs<'_>) -> Result<GainDesign, DesignError> {
    check_inputs(i)?;
    let g = i.gains.g_mps2;
    let b = Budget::new(i);
    let (k1, k2, c) = split(i, &b)?;
    let gains = Gains {
        k_theta1: k1,
        k_theta2: k2,
        ..i.gains
    };
    gains.validate().map_err(|e| fail("gains", e.to_string()))?;
    let candidates = observer_candidates(i, (k1, k2), c);
    let Some(first) = candidates.first().copied() else {
        return Err(fail(
            "disturbance.bandwidth_radps",
            format!(
                "{:?} rad/s is above every allowed model's limit at {} Hz",
                i.held.bandwidth_radps, i.rate_hz
            ),
        ));
    };
    let mut chosen = None;
    for o in &candidates {
        if o.validate(g, i.rate_hz).is_err() {
            continue;
        }
        if let Some(r) = passes(&gains, i, o, i.rate_hz) {
            chosen = Some((*o, r));
            break;
        }
    }
    let Some((o, report)) = chosen else {
        // Name what fails, with its bound, for the estimate that would have been best.
        let e = stability::check(&gains, i.graph, i.models, Some(&first), i.rate_hz)
            .err()
            .unwrap_or_else(|| unreachable_stability(i.rate_hz));
        return Err(DesignError {
            key: "gains",
            reason: format!(
                "no estimate the design may choose passes the stability check at {} Hz with \
                 kθ1 = {k1:.4}, kθ2 = {k2:.4} (the best, {} at {:.3} rad/s: {e})",
                i.rate_hz,
                first.model.name(),
                first.bandwidth_radps
            ),
            stability: Some(Box::new(e)),
        });
    };
    let x = SQRT3 * (k1 + k2) + c;
    let (limit, margin) = b.limit(g, i.accel_margin, x);
    if limit <= 0.0 || margin > 0.99 {
        return Err(fail(
            "disturbance.max_mps2",
            format!(
                "√3 (kθ1 + kθ2) + max_mps2 = {x:.4} m/s² leaves the reference no room under (26) \
                 and (16)"
            ),
        ));
    }
    let thrust = thrust_checks(&gains, i, limit, c);
    let binding = if b.b16 < b.b26 {
        format!("(16) {}", i.graph.names()[b.worst])
    } else {
        "(26)".to_string()
    };
    let mut designed = Vec::new();
    if i.held.k_theta.is_none() {
        designed.extend(["gains.k_theta1".to_string(), "gains.k_theta2".to_string()]);
    }
    for (held, key) in [
        (i.held.max_mps2.is_some(), "disturbance.max_mps2"),
        (i.held.model.is_some(), "disturbance.model"),
        (
            i.held.bandwidth_radps.is_some(),
            "disturbance.bandwidth_radps",
        ),
    ] {
        if !held {
            designed.push(key.to_string());
        }
    }
    if margin > i.accel_margin {
        designed.push("reference.accel_margin".to_string());
    }
    Ok(GainDesign {
        k_theta1: k1,
        k_theta2: k2,
        max_mps2: c,
        model: o.model,
        bandwidth_radps: o.bandwidth_radps,
        rate_feedforward: o.rate_feedforward,
        accel_margin: margin,
        reference_limit_mps2: limit,
        reference_reserved_mps2: b.reserved,
        budget_26_mps2: b.b26,
        budget_16_mps2: b.b16,
        binding,
        designed,
        thrust,
        own_radius: report.own_radius,
        coupled_radius: report.coupled_radius,
    })
}

fn unreachable_stability(rate_hz: f64) -> StabilityError {
    // The cheap verdict and the full check run the same loop; should they ever disagree, the
    // refusal still says what was refused.
    StabilityError {
        parameter: stability::Parameter::Setup,
        value: f64::NAN,
        rate_hz,
        reason: stability::Reason::Invalid("the stability check disagreed with itself".into()),
        bound: None,
        alone: false,
    }
}

/// (16) per vehicle at the reference limit `limit` and compensation `c`.
fn thrust_checks(gains: &Gains, i: &DesignInputs<'_>, limit: f64, c: f64) -> Vec<ThrustCheck> {
    let vehicles: Vec<(String, f64, f64)> = i
        .graph
        .names()
        .iter()
        .zip(i.models)
        .map(|(n, m)| (n.clone(), m.mass_kg, m.thrust_max_n))
        .collect();
    GainReport::new_with_compensation(gains, limit, c, &vehicles).thrust
}

/// The trade-off around design `d`: the candidate `kθ` at the rate with `d`'s estimate, and the
/// gust rejection of each model at each of [`GUST_RATES_HZ`] (at its limit there, and at the
/// cap where that is lower), with `d`'s gains. `applied`: whether the configuration flies `d`.
pub fn trade_off(i: &DesignInputs<'_>, d: &GainDesign, applied: bool) -> TradeOff {
    let g = i.gains.g_mps2;
    let b = Budget::new(i);
    let o = d.observer();
    let need = i.expected_mps2.map(|e| e * (1.0 + DISTURBANCE_MARGIN));
    let mut ks: Vec<f64> = K_THETA_GRID.to_vec();
    if d.k_theta1 == d.k_theta2 && !ks.contains(&d.k_theta1) {
        ks.push(d.k_theta1);
        ks.sort_by(f64::total_cmp);
    }
    let rows = ks
        .into_iter()
        .map(|k| {
            let gains = Gains {
                k_theta1: k,
                k_theta2: k,
                ..i.gains
            };
            let c_max = b.total() - 2.0 * SQRT3 * k;
            let max_mps2 = (c_max > 0.0).then_some(c_max.min(g));
            let (limit, _) = b.limit(g, i.accel_margin, 2.0 * SQRT3 * k + d.max_mps2);
            let reference_limit_mps2 = (limit > 0.0).then_some(limit);
            let thrust = if limit > 0.0 {
                thrust_checks(&gains, i, limit, d.max_mps2)
            } else {
                Vec::new()
            };
            KThetaRow {
                k_theta: k,
                static_gain_s2: 1.0 / k,
                damping: k / (2.0 * k.sqrt()),
                max_mps2,
                reference_limit_mps2,
                thrust,
                covers_expected: need.map(|n| max_mps2.is_some_and(|m| m >= n)),
                theta_rms_m_per_mps2: gust_theta_rms(
                    Some((o.model, o.bandwidth_radps)),
                    k,
                    k,
                    GUST_TAU_S,
                ),
                stable: gains.validate().is_ok() && passes(&gains, i, &o, i.rate_hz).is_some(),
            }
        })
        .collect();
    let gains = d.gains(&i.gains);
    let without = gust_theta_rms(None, d.k_theta1, d.k_theta2, GUST_TAU_S);
    let mut gusts = Vec::new();
    for rate_hz in GUST_RATES_HZ {
        for model in [DisturbanceModel::Constant, DisturbanceModel::Ramp] {
            let limit = model.max_bandwidth_radps(rate_hz);
            let mut bandwidths = vec![limit];
            if BANDWIDTH_CAP_RADPS < limit {
                bandwidths.insert(0, BANDWIDTH_CAP_RADPS);
            }
            for bandwidth_radps in bandwidths {
                let rms = gust_theta_rms(
                    Some((model, bandwidth_radps)),
                    d.k_theta1,
                    d.k_theta2,
                    GUST_TAU_S,
                );
                let o = ObserverConfig {
                    bandwidth_radps,
                    max_mps2: d.max_mps2,
                    model,
                    rate_feedforward: false,
                };
                gusts.push(GustRow {
                    rate_hz,
                    model,
                    bandwidth_radps,
                    residual_at_corner: residual_gain(model, bandwidth_radps, 1.0 / GUST_TAU_S),
                    theta_rms_m_per_mps2: rms,
                    fraction_left: rms / without,
                    stable: passes(&gains, i, &o, rate_hz).is_some(),
                });
            }
        }
    }
    TradeOff {
        rate_hz: i.rate_hz,
        g_mps2: g,
        accel_margin: i.accel_margin,
        thrust_margin: THRUST_MARGIN,
        disturbance_margin: DISTURBANCE_MARGIN,
        expected_mps2: i.expected_mps2,
        k_theta_min: K_THETA_MIN,
        k_theta_max: K_THETA_MAX,
        bandwidth_cap_radps: BANDWIDTH_CAP_RADPS,
        gust_tau_s: GUST_TAU_S,
        design: d.clone(),
        applied,
        rows,
        gusts,
    }
}

impl std::fmt::Display for TradeOff {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let d = &self.design;
        writeln!(
            f,
            "gain design at {} Hz ({}): kθ1 = {:.4}, kθ2 = {:.4}, max_mps2 = {:.4} m/s², {} model at \
             {:.3} rad/s, reference.accel_margin = {:.4}",
            self.rate_hz,
            if self.applied {
                "flown"
            } else {
                "what \"auto\" would choose; not flown"
            },
            d.k_theta1,
            d.k_theta2,
            d.max_mps2,
            d.model.name(),
            d.bandwidth_radps,
            d.accel_margin
        )?;
        writeln!(
            f,
            "  designed: {}",
            if d.designed.is_empty() {
                "nothing (every value held)".to_string()
            } else {
                d.designed.join(", ")
            }
        )?;
        writeln!(
            f,
            "  rule: the reference keeps {:.4} m/s² (its own sup‖v̇_d‖, at least {}); (26) with \
             accel_margin {} leaves {:.4} m/s² and (16) with {:.0} % of T_max kept leaves {:.4} \
             m/s² for √3(kθ1+kθ2) + max_mps2: {} binds; kθ in [{}, {}]{}; the bandwidth at most \
             {} rad/s by itself",
            d.reference_reserved_mps2,
            REFERENCE_ACCEL_MIN_MPS2,
            self.accel_margin,
            d.budget_26_mps2,
            self.thrust_margin * 100.0,
            d.budget_16_mps2,
            d.binding,
            self.k_theta_min,
            self.k_theta_max,
            match self.expected_mps2 {
                Some(e) => format!(
                    ", max_mps2 ≥ {:.4} (the expected {e} m/s² and {:.0} %)",
                    e * (1.0 + self.disturbance_margin),
                    self.disturbance_margin * 100.0
                ),
                None => ", no expected disturbance given: the floor, and the estimate the rest"
                    .to_string(),
            },
            self.bandwidth_cap_radps
        )?;
        writeln!(
            f,
            "  reference limit {:.4} m/s²; stability: own loop |z| = {:.6}, couplings |z| ≤ {:.6}",
            d.reference_limit_mps2, d.own_radius, d.coupled_radius
        )?;
        writeln!(
            f,
            "  kθ trade-off at {} Hz with the {} model at {:.3} rad/s. max_mps2: the most (26) and \
             (16) allow with the reference's share kept; ref. limit and T_max − T^b: with \
             max_mps2 = {:.4} kept; gusts: RMS of θ per m/s² RMS of gust acceleration:",
            self.rate_hz,
            d.model.name(),
            d.bandwidth_radps,
            d.max_mps2
        )?;
        let names: Vec<&str> = self
            .rows
            .iter()
            .find(|r| !r.thrust.is_empty())
            .map(|r| r.thrust.iter().map(|t| t.name.as_str()).collect())
            .unwrap_or_default();
        let per_vehicle = names.len() <= MAX_VEHICLE_COLUMNS;
        write!(
            f,
            "    {:>6} {:>8} {:>6} {:>9} {:>10} {:>11}",
            "kθ", "1/kθ1 s²", "ζ", "gusts m", "max_mps2", "ref. limit"
        )?;
        if per_vehicle {
            for n in &names {
                write!(f, " {:>12}", format!("{n} T_max−T^b"))?;
            }
        } else {
            write!(f, " {:>24}", "least T_max−T^b")?;
        }
        writeln!(
            f,
            " {:>7}{}",
            "stable",
            if self.expected_mps2.is_some() {
                "  covers expected"
            } else {
                ""
            }
        )?;
        let opt = |x: Option<f64>| x.map_or("none".to_string(), |v| format!("{v:.4}"));
        for r in &self.rows {
            let mark = if r.k_theta == d.k_theta1 && d.k_theta1 == d.k_theta2 {
                "*"
            } else {
                " "
            };
            write!(
                f,
                "   {mark}{:>6.3} {:>8.3} {:>6.3} {:>9.4} {:>10} {:>11}",
                r.k_theta,
                r.static_gain_s2,
                r.damping,
                r.theta_rms_m_per_mps2,
                opt(r.max_mps2),
                opt(r.reference_limit_mps2)
            )?;
            if r.thrust.is_empty() {
                write!(
                    f,
                    " {:>w$}",
                    "(does not fit)",
                    w = if per_vehicle {
                        13 * names.len() - 1
                    } else {
                        24
                    }
                )?;
            } else if per_vehicle {
                for t in &r.thrust {
                    write!(f, " {:>10.2} N", t.thrust_max_n - t.thrust_bound_n)?;
                }
            } else if let Some(t) = r.thrust.iter().min_by(|a, b| {
                (a.thrust_max_n - a.thrust_bound_n).total_cmp(&(b.thrust_max_n - b.thrust_bound_n))
            }) {
                write!(
                    f,
                    " {:>24}",
                    format!("{:.2} N ({})", t.thrust_max_n - t.thrust_bound_n, t.name)
                )?;
            }
            writeln!(
                f,
                " {:>7}{}",
                if r.stable { "yes" } else { "NO" },
                match r.covers_expected {
                    Some(true) => "  yes",
                    Some(false) => "  no",
                    None => "",
                }
            )?;
        }
        writeln!(
            f,
            "  gust rejection by control rate and bandwidth, kθ1 = {:.4}, kθ2 = {:.4} (first-order \
             gusts of {} s correlation, corner {:.2} rad/s; the observer in continuous time): \
             |1 − G| at the corner, RMS of θ per m/s² RMS of gust acceleration and its fraction \
             left of the {:.4} m without the estimate; stability at that rate:",
            d.k_theta1,
            d.k_theta2,
            self.gust_tau_s,
            1.0 / self.gust_tau_s,
            self.gusts
                .first()
                .map_or(f64::NAN, |r| r.theta_rms_m_per_mps2 / r.fraction_left)
        )?;
        writeln!(
            f,
            "    {:>7} {:>9} {:>10} {:>12} {:>9} {:>9} {:>7}",
            "rate Hz", "model", "ω rad/s", "|1−G| corner", "gusts m", "fraction", "stable"
        )?;
        for r in &self.gusts {
            let mark = if r.rate_hz == self.rate_hz
                && r.model == d.model
                && r.bandwidth_radps == d.bandwidth_radps
            {
                "*"
            } else {
                " "
            };
            writeln!(
                f,
                "   {mark}{:>7} {:>9} {:>10.3} {:>12.4} {:>9.4} {:>9.4} {:>7}",
                r.rate_hz,
                r.model.name(),
                r.bandwidth_radps,
                r.residual_at_corner,
                r.theta_rms_m_per_mps2,
                r.fraction_left,
                if r.stable { "yes" } else { "NO" }
            )?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::disturbance::{state_dot, ObserverState};
    use crate::graph::Edge;
    use nalgebra::{Matrix3, Vector3};

    /// Table I's square and graph for `n = 4` vehicles of mass `m` and thrust `t_max`.
    fn square(m: f64, t_max: f64) -> (FormationGraph, Vec<VehicleModel>) {
        let names = ["uav1", "uav2", "uav3", "uav4"].map(String::from).to_vec();
        let offsets = [(2.0, 2.0), (-2.0, 2.0), (-2.0, -2.0), (2.0, -2.0)]
            .map(|(x, y)| Vector3::new(x, y, 0.0))
            .to_vec();
        let edges = [(0, 1), (0, 2), (1, 2), (1, 3)]
            .map(|(a, b)| Edge { a, b, k: 3.0 })
            .to_vec();
        let graph = FormationGraph::new(names, offsets, edges).unwrap();
        let model = VehicleModel {
            mass_kg: m,
            inertia_kgm2: Matrix3::from_diagonal(&Vector3::new(0.03, 0.03, 0.05)),
            thrust_max_n: t_max,
        };
        (graph, vec![model; 4])
    }

    fn inputs<'a>(
        graph: &'a FormationGraph,
        models: &'a [VehicleModel],
        g: f64,
        rate_hz: f64,
    ) -> DesignInputs<'a> {
        DesignInputs {
            gains: Gains {
                g_mps2: g,
                ..Gains::paper()
            },
            graph,
            models,
            rate_hz,
            accel_margin: 0.1,
            reference_accel_mps2: 0.0,
            expected_mps2: None,
            held: Held::default(),
        }
    }

    /// (26) and (16) with the stated margins, and the stability check, for a design.
    fn assert_conditions(i: &DesignInputs<'_>, d: &GainDesign, label: &str) {
        let g = i.gains.g_mps2;
        let x = SQRT3 * (d.k_theta1 + d.k_theta2) + d.max_mps2;
        // (26): the service's limit keeps the reference's share and the configured margin.
        let l26 = (g - x) * (1.0 - i.accel_margin);
        assert!(d.accel_margin >= i.accel_margin, "{label}");
        let l = (g - x) * (1.0 - d.accel_margin);
        assert!((l - d.reference_limit_mps2).abs() < 1e-9, "{label}: {l}");
        assert!(l <= l26 + 1e-12, "{label}");
        assert!(
            l >= d.reference_reserved_mps2 - 1e-9,
            "{label}: reference limit {l} below its share {}",
            d.reference_reserved_mps2
        );
        let report = GainReport::new_with_compensation(
            &d.gains(&i.gains),
            l,
            d.max_mps2,
            &i.graph
                .names()
                .iter()
                .zip(i.models)
                .map(|(n, m)| (n.clone(), m.mass_kg, m.thrust_max_n))
                .collect::<Vec<_>>(),
        );
        assert!(report.cond26_ok, "{label}: {report}");
        assert!(
            report.cond26_margin_mps2 >= i.accel_margin * (g - x) - 1e-9,
            "{label}: (26) margin {}",
            report.cond26_margin_mps2
        );
        // (16): T^b within T_max less the thrust margin, for every vehicle.
        for t in &report.thrust {
            assert!(
                t.thrust_bound_n <= (1.0 - THRUST_MARGIN) * t.thrust_max_n + 1e-9,
                "{label}: {}: T^b = {} N, T_max = {} N",
                t.name,
                t.thrust_bound_n,
                t.thrust_max_n
            );
        }
        assert_eq!(report.thrust, d.thrust, "{label}");
        let o = d.observer();
        o.validate(g, i.rate_hz).unwrap();
        assert!(o.bandwidth_radps <= o.model.max_bandwidth_radps(i.rate_hz));
        let r = stability::check(&d.gains(&i.gains), i.graph, i.models, Some(&o), i.rate_hz)
            .unwrap_or_else(|e| panic!("{label}: {e}"));
        assert!(r.coupled_radius < 1.0 && r.own_radius < 1.0, "{label}");
    }

    /// vehicle-sim's default quadrotor (1.5 kg, 30 N, g = 9.81), PX4 SIH's (1 kg, 20 N) and a heavy
    /// one (8 kg, 120 N: thrust-to-weight 1.53, so (16) binds rather than (26)).
    #[test]
    fn designs_for_three_airframes_keep_26_16_and_stability_with_their_margins() {
        for (label, m, t, g, rate, binds16) in [
            ("vehicle-sim quad", 1.5, 30.0, 9.81, 50.0, false),
            ("px4-sih", 1.0, 20.0, 9.8, 100.0, false),
            ("heavy", 8.0, 120.0, 9.8, 50.0, true),
        ] {
            let (graph, models) = square(m, t);
            let i = inputs(&graph, &models, g, rate);
            let d = design(&i).unwrap_or_else(|e| panic!("{label}: {e}"));
            eprintln!("{label}: {d:?}");
            assert_conditions(&i, &d, label);
            // No expected disturbance: kθ at its floor and every remaining m/s² to the estimate.
            assert_eq!(
                (d.k_theta1, d.k_theta2),
                (K_THETA_MIN, K_THETA_MIN),
                "{label}"
            );
            let budget = d.budget_26_mps2.min(d.budget_16_mps2);
            assert!(
                (SQRT3 * 2.0 * K_THETA_MIN + d.max_mps2 - budget).abs() < 1e-9,
                "{label}"
            );
            assert_eq!(
                d.binding.starts_with("(16)"),
                binds16,
                "{label}: {}",
                d.binding
            );
            assert_eq!(d.accel_margin > i.accel_margin, binds16, "{label}");
            assert_eq!(d.reference_reserved_mps2, REFERENCE_ACCEL_MIN_MPS2);
            assert!(
                (d.reference_limit_mps2 - REFERENCE_ACCEL_MIN_MPS2).abs() < 1e-9,
                "{label}: the reference keeps exactly its share: {}",
                d.reference_limit_mps2
            );
            // The ramp model wins on gusts wherever it is stable.
            assert_eq!(d.model, DisturbanceModel::Ramp, "{label}");
            // The trade-off's rows: less kθ, more authority, and the chosen row is the design.
            let table = trade_off(&i, &d, true);
            let auth: Vec<f64> = table.rows.iter().filter_map(|r| r.max_mps2).collect();
            assert!(auth.windows(2).all(|w| w[1] < w[0]), "{label}: {auth:?}");
            let row = table.rows.iter().find(|r| r.k_theta == d.k_theta1).unwrap();
            assert!((row.max_mps2.unwrap() - d.max_mps2).abs() < 1e-12);
            assert!((row.reference_limit_mps2.unwrap() - d.reference_limit_mps2).abs() < 1e-9);
            assert_eq!(row.thrust, d.thrust);
            assert!(row.stable);
            // Each model at each rate, at its limit there.
            for rate_hz in GUST_RATES_HZ {
                for model in [DisturbanceModel::Constant, DisturbanceModel::Ramp] {
                    assert!(table.gusts.iter().any(|r| r.rate_hz == rate_hz
                        && r.model == model
                        && r.bandwidth_radps == model.max_bandwidth_radps(rate_hz)));
                }
            }
            eprintln!("{table}");
        }
    }

    /// With an expected disturbance the estimate covers it by the margin and kθ takes the rest,
    /// up to Table I's; one too large for the budget is refused naming the key.
    #[test]
    fn an_expected_disturbance_is_covered_and_k_theta_gets_the_rest() {
        let (graph, models) = square(1.0, 20.0);
        let mut i = inputs(&graph, &models, 9.8, 100.0);
        i.expected_mps2 = Some(2.4);
        let d = design(&i).unwrap();
        assert_conditions(&i, &d, "expected 2.4");
        assert!((d.max_mps2 - 3.0).abs() < 1e-9, "{}", d.max_mps2);
        assert!(d.k_theta1 > K_THETA_MIN && d.k_theta1 < K_THETA_MAX);
        // A small one: kθ is capped at Table I's and the estimate still gets the rest.
        i.expected_mps2 = Some(0.5);
        let d = design(&i).unwrap();
        assert_eq!(d.k_theta1, K_THETA_MAX);
        assert!(d.max_mps2 > 0.5 * (1.0 + DISTURBANCE_MARGIN));
        assert_conditions(&i, &d, "expected 0.5");
        i.expected_mps2 = Some(6.0);
        let e = design(&i).unwrap_err();
        assert_eq!(e.key, "disturbance.expected_mps2");
        assert!(e.reason.contains("below the floor"), "{e}");
        // The heavy airframe has little room: an expected 1 m/s² does not fit.
        let (graph, models) = square(8.0, 120.0);
        let mut i = inputs(&graph, &models, 9.8, 50.0);
        i.expected_mps2 = Some(1.0);
        let e = design(&i).unwrap_err();
        assert_eq!(e.key, "disturbance.expected_mps2", "{e}");
    }

    /// Held values stay as they are; a held kθ that leaves nothing is refused naming the
    /// estimate's limit; a held bandwidth above every model's limit names the bandwidth.
    #[test]
    fn held_values_are_kept_and_impossible_ones_name_their_key() {
        let (graph, models) = square(3.0, 64.0);
        let mut i = inputs(&graph, &models, 9.8, 50.0);
        i.held.k_theta = Some((1.5, 1.5));
        i.held.model = Some(DisturbanceModel::Constant);
        let d = design(&i).unwrap();
        assert_eq!(
            (d.k_theta1, d.k_theta2, d.model),
            (1.5, 1.5, DisturbanceModel::Constant)
        );
        assert_eq!(
            d.designed,
            ["disturbance.max_mps2", "disturbance.bandwidth_radps"]
        );
        assert_conditions(&i, &d, "held kθ");
        i.held.k_theta = Some((2.6, 2.6));
        let e = design(&i).unwrap_err();
        assert_eq!(e.key, "disturbance.max_mps2", "{e}");
        i.held.k_theta = None;
        i.held.max_mps2 = Some(4.5);
        i.held.model = None;
        let d = design(&i).unwrap();
        assert_eq!(d.max_mps2, 4.5);
        assert!(d.k_theta1 > K_THETA_MIN);
        assert_conditions(&i, &d, "held max_mps2");
        i.held.bandwidth_radps = Some(40.0);
        let e = design(&i).unwrap_err();
        assert_eq!(e.key, "disturbance.bandwidth_radps", "{e}");
        // The rate feedforward needs the ramp model, which the design then keeps to.
        i.held.bandwidth_radps = None;
        i.held.rate_feedforward = true;
        let d = design(&i).unwrap();
        assert_eq!(d.model, DisturbanceModel::Ramp);
        assert!(d.rate_feedforward);
    }

    /// A loop the rate cannot carry is refused with the stability check's words: Table I's
    /// k_β = 20 at 25 Hz.
    #[test]
    fn an_unstable_loop_is_refused_with_the_stability_checks_reason() {
        let (graph, models) = square(1.5, 30.0);
        let i = inputs(&graph, &models, 9.81, 25.0);
        let e = design(&i).unwrap_err();
        assert_eq!(e.key, "gains");
        let s = e.stability.clone().expect("the stability check's refusal");
        assert_eq!(s.rate_hz, 25.0);
        assert!(e.reason.contains("25 Hz"), "{e}");
    }

    /// The residual is the observer's own: a sinusoidal disturbance tracked by the law's
    /// observer equations leaves `|1 − G(jω)|` of its amplitude; the asymptotes are `3ω/ω_o` and
    /// `6 (ω/ω_o)²`, and docs/disturbance.md's figures (ramp at 8 rad/s leaves 9 % of a 1 rad/s
    /// disturbance, constant at 5 about half) are these.
    #[test]
    fn the_residual_is_the_observers_error_transfer() {
        assert!((residual_gain(DisturbanceModel::Ramp, 8.0, 1.0) - 0.091).abs() < 1e-3);
        assert!((residual_gain(DisturbanceModel::Constant, 5.0, 1.0) - 0.57).abs() < 1e-2);
        let w = 1e-3;
        assert!(
            (residual_gain(DisturbanceModel::Constant, 4.0, w) / (3.0 * w / 4.0) - 1.0).abs()
                < 1e-2
        );
        assert!(
            (residual_gain(DisturbanceModel::Ramp, 4.0, w) / (6.0 * (w / 4.0).powi(2)) - 1.0).abs()
                < 1e-2
        );
        for (model, bw, omega) in [
            (DisturbanceModel::Constant, 3.0, 1.5),
            (DisturbanceModel::Ramp, 6.0, 2.0),
        ] {
            let c = ObserverConfig {
                bandwidth_radps: bw,
                max_mps2: 5.0,
                model,
                rate_feedforward: false,
            };
            // d(t) = sin(ω t) along x; no commanded acceleration.
            let dt = 1e-4;
            let (mut p, mut v) = (Vector3::zeros(), Vector3::zeros());
            let mut s = ObserverState::engage(&p, &v);
            let t_end = 40.0;
            let mut amp: f64 = 0.0;
            let steps = (t_end / dt) as usize;
            for k in 0..steps {
                let t = k as f64 * dt;
                let d = Vector3::new((omega * t).sin(), 0.0, 0.0);
                let ds = state_dot(&c, &s, &p, 0.0, &Vector3::zeros());
                s.p_hat += ds.p_hat * dt;
                s.v_hat += ds.v_hat * dt;
                s.d_hat += ds.d_hat * dt;
                s.s_hat += ds.s_hat * dt;
                v += d * dt;
                p += v * dt;
                if t > t_end - 2.0 * PI / omega {
                    amp = amp.max((d - s.d_hat).x.abs());
                }
            }
            let predicted = residual_gain(model, bw, omega);
            assert!(
                (amp / predicted - 1.0).abs() < 0.01,
                "{model:?}: simulated {amp}, |1 − G| {predicted}"
            );
        }
        // The gusts' effect on θ: the estimate's share falls with the bandwidth, the ramp model
        // is ahead of the constant one at the same bandwidth, and a softer θ loop (smaller kθ)
        // moves further for the same residual.
        let r = |m, b, k| gust_theta_rms(Some((m, b)), k, k, GUST_TAU_S);
        let off = gust_theta_rms(None, 1.0, 1.0, GUST_TAU_S);
        assert!((r(DisturbanceModel::Ramp, 1e-6, 1.0) / off - 1.0).abs() < 1e-3);
        assert!(r(DisturbanceModel::Ramp, 9.0, 1.0) < r(DisturbanceModel::Ramp, 4.5, 1.0));
        assert!(r(DisturbanceModel::Ramp, 9.0, 1.0) < r(DisturbanceModel::Constant, 9.0, 1.0));
        assert!(r(DisturbanceModel::Ramp, 9.0, 1.0) < r(DisturbanceModel::Constant, 15.0, 1.0));
        assert!(r(DisturbanceModel::Ramp, 9.0, 0.5) > r(DisturbanceModel::Ramp, 9.0, 1.0));
        // Without the estimate, in closed form: first-order noise of corner a = 1/τ through
        // 1/(s² + b s + c) is white noise through 1/(s³ + (a+b) s² + (ab+c) s + ac), and
        // var θ / var d = (a + b) / (c ((a + b)(ab + c) − ac)).
        for (k1, k2, tau) in [(1.0f64, 1.0f64, 2.0f64), (2.0, 2.0, 2.0), (1.5, 0.8, 0.5)] {
            let (a, b, c) = (1.0 / tau, k2, k1);
            let exact = ((a + b) / (c * ((a + b) * (a * b + c) - a * c))).sqrt();
            let got = gust_theta_rms(None, k1, k2, tau);
            assert!((got / exact - 1.0).abs() < 1e-6, "{got} vs {exact}");
        }
    }
}
