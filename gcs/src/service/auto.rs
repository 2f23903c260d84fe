//! `"auto"` in a configuration: `[gains] k_theta1`, `k_theta2` and `[disturbance] max_mps2`,
//! `model`, `bandwidth_radps` left to the gain design of `gcs::law::design`
//! (docs/disturbance.md §7), resolved once the vehicles, the graph, the rate and the reference
//! are known; and the design's trade-off table for `gcs gains` and `GET /api/gains`.

use serde::de::{DeserializeOwned, Deserializer, Error as _};
use serde::Deserialize;

use super::config::{Config, ConfigError, VehicleConfig};
use crate::law::design::{self, DesignInputs, GainDesign, Held, TradeOff};
use crate::law::{FormationGraph, Gains, ObserverConfig, ReferenceKind, VehicleModel};

/// A value given, or `"auto"`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Auto<T> {
    Auto,
    Given(T),
}

impl<T: Copy> Auto<T> {
    pub fn given(self) -> Option<T> {
        match self {
            Auto::Auto => None,
            Auto::Given(x) => Some(x),
        }
    }

    pub fn is_auto(self) -> bool {
        matches!(self, Auto::Auto)
    }
}

impl<'de, T: DeserializeOwned> Deserialize<'de> for Auto<T> {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let v = toml::Value::deserialize(d)?;
        match v.as_str() {
            Some("auto") => Ok(Auto::Auto),
            _ => T::deserialize(v.clone())
                .map(Auto::Given)
                .map_err(|e| D::Error::custom(format!("{} (or \"auto\")", e.message().trim_end()))),
        }
    }
}

fn default_g() -> f64 {
    9.8
}

/// `[gains]` as written: the law's [`Gains`] with `kθ1`, `kθ2` possibly `"auto"`.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawGains {
    lambda: f64,
    l_p: f64,
    l_v: f64,
    k_d: f64,
    k_beta: f64,
    k_q: f64,
    k_omega: f64,
    k_theta1: Auto<f64>,
    k_theta2: Auto<f64>,
    #[serde(default = "default_g")]
    g_mps2: f64,
}

impl RawGains {
    /// The gains with the design's floor standing in for an `"auto"` `kθ` until it is
    /// resolved, and whether they were `"auto"`; both or neither.
    pub fn gains(&self) -> Result<(Gains, bool), ConfigError> {
        let auto = match (self.k_theta1, self.k_theta2) {
            (Auto::Auto, Auto::Auto) => true,
            (Auto::Given(_), Auto::Given(_)) => false,
            _ => {
                return Err(ConfigError {
                    key: "gains.k_theta1".into(),
                    reason: "k_theta1 and k_theta2 are designed together (kθ1 = kθ2): both \
                             \"auto\" or neither"
                        .into(),
                })
            }
        };
        let floor = design::K_THETA_MIN;
        Ok((
            Gains {
                lambda: self.lambda,
                l_p: self.l_p,
                l_v: self.l_v,
                k_d: self.k_d,
                k_beta: self.k_beta,
                k_q: self.k_q,
                k_omega: self.k_omega,
                k_theta1: self.k_theta1.given().unwrap_or(floor),
                k_theta2: self.k_theta2.given().unwrap_or(floor),
                g_mps2: self.g_mps2,
            },
            auto,
        ))
    }
}

/// What a configuration left to the gain design, and the design's figures once known.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct DesignState {
    pub k_theta: bool,
    pub max_mps2: bool,
    pub model: bool,
    pub bandwidth_radps: bool,
    /// `[disturbance] expected_mps2`.
    pub expected_mps2: Option<f64>,
    /// `reference.accel_margin` as written (the design may fly a higher one).
    pub accel_margin: f64,
    /// The design that resolved the `"auto"`s.
    pub design: Option<GainDesign>,
    /// The trade-off table ([`trade_off_for`]); computed off the tick, at start.
    pub trade_off: Option<TradeOff>,
}

impl DesignState {
    /// Whether anything is `"auto"`.
    pub fn any(&self) -> bool {
        self.k_theta || self.max_mps2 || self.model || self.bandwidth_radps
    }
}

fn to_config(e: design::DesignError) -> ConfigError {
    ConfigError {
        key: e.key.into(),
        reason: e.reason,
    }
}

fn models(vehicles: &[VehicleConfig]) -> Vec<VehicleModel> {
    vehicles
        .iter()
        .map(|v| VehicleModel {
            mass_kg: v.mass_kg,
            inertia_kgm2: v.inertia_kgm2,
            thrust_max_n: v.thrust_max_n,
        })
        .collect()
}

/// The design's inputs; `all_auto` leaves every value to it but the rate feedforward.
#[allow(clippy::too_many_arguments)]
fn inputs<'a>(
    state: &DesignState,
    all_auto: bool,
    gains: &Gains,
    observer: &ObserverConfig,
    graph: &'a FormationGraph,
    models: &'a [VehicleModel],
    rate_hz: f64,
    reference: &ReferenceKind,
) -> DesignInputs<'a> {
    let keep = |auto: bool| !(all_auto || auto);
    DesignInputs {
        gains: *gains,
        graph,
        models,
        rate_hz,
        accel_margin: state.accel_margin,
        reference_accel_mps2: reference.sup_accel_mps2().abs(),
        expected_mps2: state.expected_mps2,
        held: Held {
            k_theta: keep(state.k_theta).then_some((gains.k_theta1, gains.k_theta2)),
            max_mps2: keep(state.max_mps2).then_some(observer.max_mps2),
            model: keep(state.model).then_some(observer.model),
            bandwidth_radps: keep(state.bandwidth_radps).then_some(observer.bandwidth_radps),
            rate_feedforward: observer.rate_feedforward,
        },
    }
}

/// Replaces every `"auto"` by the design's value (and `accel_margin` by the design's where
/// (16) needs a higher one), keeping the design in `state`. Nothing to do without an `"auto"`.
#[allow(clippy::too_many_arguments)]
pub fn resolve(
    state: &mut DesignState,
    gains: &mut Gains,
    observer: &mut Option<ObserverConfig>,
    accel_margin: &mut f64,
    vehicles: &[VehicleConfig],
    graph: &FormationGraph,
    rate_hz: f64,
    reference: &ReferenceKind,
) -> Result<(), ConfigError> {
    if !state.any() {
        return Ok(());
    }
    let Some(o) = observer.as_mut() else {
        return Err(ConfigError {
            key: "gains.k_theta1".into(),
            reason: "\"auto\" designs kθ for the disturbance estimate: enable [disturbance] or \
                     give numbers"
                .into(),
        });
    };
    let models = models(vehicles);
    let i = inputs(state, false, gains, o, graph, &models, rate_hz, reference);
    let d = design::design(&i).map_err(to_config)?;
    *gains = d.gains(gains);
    *o = d.observer();
    *accel_margin = d.accel_margin;
    state.design = Some(d);
    Ok(())
}

/// Runs the design again on a configuration changed in code (the ground demo sets `cfg.design`'s
/// flags and its vehicles, then calls this), from `cfg.design.accel_margin`.
pub fn redesign(cfg: &mut Config) -> Result<(), ConfigError> {
    let mut state = std::mem::take(&mut cfg.design);
    let r = resolve(
        &mut state,
        &mut cfg.gains,
        &mut cfg.observer,
        &mut cfg.accel_margin,
        &cfg.vehicles,
        &cfg.graph,
        cfg.rate_hz,
        &cfg.reference,
    );
    cfg.design = state;
    r
}

/// The trade-off table for `cfg` (none without the disturbance estimate): around the design that
/// resolved its `"auto"`s, or, when it has none, around what `"auto"` everywhere would choose
/// (`applied = false`). A design that cannot be made is the error.
pub fn trade_off_for(cfg: &Config) -> Result<Option<TradeOff>, ConfigError> {
    let Some(o) = cfg.observer.as_ref() else {
        return Ok(None);
    };
    let models = cfg.models();
    let state = &cfg.design;
    let (d, all_auto) = match &state.design {
        Some(d) => (d.clone(), false),
        None => {
            let i = inputs(
                state,
                true,
                &cfg.gains,
                o,
                &cfg.graph,
                &models,
                cfg.rate_hz,
                &cfg.reference,
            );
            (design::design(&i).map_err(to_config)?, true)
        }
    };
    // The rows hold what the configuration holds (its own values where they are not "auto").
    let i = inputs(
        state,
        all_auto,
        &cfg.gains,
        o,
        &cfg.graph,
        &models,
        cfg.rate_hz,
        &cfg.reference,
    );
    let applied = state.design.is_some();
    Ok(Some(design::trade_off(&i, &d, applied)))
}

/// Fills `cfg.design.trade_off` if the estimate is on and it is missing; a design that cannot be
/// made leaves it empty (the configuration flies as written) and is returned for the log.
pub fn fill_trade_off(cfg: &mut Config) -> Option<ConfigError> {
    if cfg.design.trade_off.is_some() || cfg.observer.is_none() {
        return None;
    }
    match trade_off_for(cfg) {
        Ok(t) => {
            cfg.design.trade_off = t;
            None
        }
        Err(e) => Some(e),
    }
}
