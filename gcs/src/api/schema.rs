//! OpenAPI schemas of the law's types that the API carries (`Gains`, `ReferenceKind`, the gain
//! report and its gain design's trade-off). The law is a crate of its own with no HTTP documentation dependency, so its types
//! cannot derive `utoipa::ToSchema`; these mirrors describe the same JSON, and the test below
//! proves it: every real value written by serde reads back into its mirror with unknown keys
//! refused and writes out to the same JSON.
//!
//! Fields of API types that hold a law type name their mirror with
//! `#[schema(value_type = crate::api::schema::X)]`.

use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

/// Gains of eqs. (13), (14), (21), (24) and (27), shared by every vehicle (as in Table I).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct Gains {
    /// `λ` of (14).
    pub lambda: f64,
    /// `L_p` of (21).
    pub l_p: f64,
    /// `L_v` of (21).
    pub l_v: f64,
    /// `k_d` of (13).
    pub k_d: f64,
    /// `k_β` of (27).
    pub k_beta: f64,
    /// `k_q` of (24), (27).
    pub k_q: f64,
    /// `k_Ω` of (24).
    pub k_omega: f64,
    /// `k_θ1` of (13).
    pub k_theta1: f64,
    /// `k_θ2` of (13).
    pub k_theta2: f64,
    /// Gravity `g` used by the law, m/s².
    pub g_mps2: f64,
}

/// A reference velocity profile.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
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
        /// rad; 0 when left out.
        phase_rad: [f64; 3],
    },
}

/// One vehicle's thrust check (16).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct ThrustCheck {
    pub name: String,
    pub mass_kg: f64,
    /// `T^b` of (16), N.
    pub thrust_bound_n: f64,
    pub thrust_max_n: f64,
    pub ok: bool,
}

/// What (28) says about the gains.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct Condition28 {
    /// `a = T^b/m`, m/s².
    pub a_mps2: f64,
    /// `σ1` must stay below `(L_p − L_v)/a`; null if `L_p ≤ L_v`.
    pub sigma1_sup: Option<f64>,
    /// `σ2` must stay below `L_v³/a`.
    pub sigma2_sup: f64,
    /// The smallest `kβ kq` any admissible `σ1, σ2` allow.
    pub min_kbeta_kq: Option<f64>,
    pub kbeta_kq: f64,
    /// `σ1, σ2` that satisfy all three, when some do.
    pub sigmas: Option<(f64, f64)>,
    pub ok: bool,
}

/// The gain checker's report.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct GainReport {
    /// `δ_d = sup ‖v̇_d‖` the report assumes, m/s².
    pub delta_d_mps2: f64,
    /// Largest disturbance compensation `‖sat(d̂)‖` added to `F`, m/s² (0 without it).
    pub compensation_mps2: f64,
    /// Bound (15) on `‖F‖`, m/s².
    pub f_bound_mps2: f64,
    pub g_mps2: f64,
    /// (26): `δ_d + √3 (kθ1 + kθ2) < g`.
    pub cond26_ok: bool,
    /// `g − (δ_d + √3 (kθ1 + kθ2))`, m/s² (negative when (26) fails).
    pub cond26_margin_mps2: f64,
    pub thrust: Vec<ThrustCheck>,
    pub cond28: Condition28,
    /// The gain design's trade-off for the configuration (docs/disturbance.md §7); null without
    /// the disturbance estimate.
    pub trade_off: Option<TradeOff>,
}

/// The disturbance estimate's model.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "lowercase")]
pub enum DisturbanceModel {
    Constant,
    Ramp,
}

/// The designed values and how they sit against (26) and (16).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct GainDesign {
    pub k_theta1: f64,
    pub k_theta2: f64,
    /// The estimate's limit (its authority), m/s².
    pub max_mps2: f64,
    pub model: DisturbanceModel,
    pub bandwidth_radps: f64,
    pub rate_feedforward: bool,
    /// `reference.accel_margin` flown: the configured one, or higher where (16) binds.
    pub accel_margin: f64,
    /// The service's limit on `sup ‖v̇_d‖` with these values, m/s².
    pub reference_limit_mps2: f64,
    /// The reference's share the design kept, m/s².
    pub reference_reserved_mps2: f64,
    /// Room (26) leaves for `√3 (kθ1 + kθ2) + max_mps2`, m/s².
    pub budget_26_mps2: f64,
    /// Room (16) leaves for it, m/s².
    pub budget_16_mps2: f64,
    /// `"(26)"` or `"(16) <vehicle>"`.
    pub binding: String,
    /// The configuration keys the design chose.
    pub designed: Vec<String>,
    /// (16) per vehicle at the service's limit.
    pub thrust: Vec<ThrustCheck>,
    pub own_radius: f64,
    pub coupled_radius: f64,
}

/// One candidate `kθ1 = kθ2` of the trade-off.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct KThetaRow {
    pub k_theta: f64,
    /// `1/kθ1`, s².
    pub static_gain_s2: f64,
    /// `ζ` of the θ loop.
    pub damping: f64,
    /// The largest `max_mps2` with the reference's share kept, m/s²; null: no room.
    pub max_mps2: Option<f64>,
    /// The reference's limit with the chosen `max_mps2` kept, m/s²; null: it does not fit.
    pub reference_limit_mps2: Option<f64>,
    /// (16) per vehicle there (empty when it does not fit).
    pub thrust: Vec<ThrustCheck>,
    pub covers_expected: Option<bool>,
    /// RMS of θ per m/s² RMS of gust acceleration, m.
    pub theta_rms_m_per_mps2: f64,
    pub stable: bool,
}

/// What gust rejection a control rate and a bandwidth buy.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct GustRow {
    pub rate_hz: f64,
    pub model: DisturbanceModel,
    pub bandwidth_radps: f64,
    /// `|1 − G(j/τ)|` at the gusts' corner.
    pub residual_at_corner: f64,
    /// RMS of θ per m/s² RMS of gust acceleration, m.
    pub theta_rms_m_per_mps2: f64,
    /// The same as a fraction of what it is without the estimate.
    pub fraction_left: f64,
    pub stable: bool,
}

/// The gain design's trade-off table.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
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
    pub design: GainDesign,
    /// Whether the configuration flies the design (else it is what "auto" would choose).
    pub applied: bool,
    pub rows: Vec<KThetaRow>,
    pub gusts: Vec<GustRow>,
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::law;
    use serde::de::DeserializeOwned;

    /// `real` as JSON reads into the mirror `M` (unknown keys refused) and writes back the same.
    fn same_json<M: Serialize + DeserializeOwned>(real: &impl Serialize) {
        let v = serde_json::to_value(real).unwrap();
        let m: M = serde_json::from_value(v.clone())
            .unwrap_or_else(|e| panic!("the mirror does not read {v}: {e}"));
        assert_eq!(serde_json::to_value(&m).unwrap(), v);
    }

    #[test]
    fn every_mirror_describes_the_json_the_law_writes() {
        let g = law::Gains::paper();
        same_json::<Gains>(&g);
        for k in [
            law::ReferenceKind::Hold,
            law::ReferenceKind::Constant {
                velocity_mps: [1.0, 0.0, -0.5],
            },
            law::ReferenceKind::PaperSinusoid,
            law::ReferenceKind::Sinusoid {
                offset_mps: [0.0; 3],
                amplitude_mps: [1.0, 0.5, 0.0],
                omega_radps: [0.1; 3],
                phase_rad: [0.0, 1.0, 0.0],
            },
        ] {
            same_json::<ReferenceKind>(&k);
        }
        let vehicles = vec![("uav1".to_string(), 3.0, 64.0), ("uav2".into(), 3.0, 10.0)];
        let report = law::GainReport::new(&g, 0.5, &vehicles);
        same_json::<GainReport>(&report);
        // The branch of (28) without σ1 (L_p ≤ L_v) has nulls where the other has numbers.
        let flat = law::Gains { l_p: 2.0, ..g };
        same_json::<GainReport>(&law::GainReport::new(&flat, 0.5, &vehicles));
        // With the gain design's trade-off, for the px4-sih airframe with an expected
        // disturbance (every optional field with a value) and for a heavy airframe (8 kg, 120 N)
        // without one (rows that do not fit, with nulls).
        let sitl = crate::service::Config::parse(&px4_sitl_with_autos(Some(2.0), None)).unwrap();
        let mut report = crate::service::gain_report(&sitl);
        report.trade_off = crate::service::auto::trade_off_for(&sitl).unwrap();
        let t = report.trade_off.as_ref().expect("the estimate is on");
        assert!(t.applied && t.expected_mps2.is_some());
        assert!(t.rows.iter().all(|r| r.covers_expected.is_some()));
        same_json::<GainReport>(&report);
        let heavy =
            crate::service::Config::parse(&px4_sitl_with_autos(None, Some((8.0, 120.0)))).unwrap();
        let mut report = crate::service::gain_report(&heavy);
        report.trade_off = crate::service::auto::trade_off_for(&heavy).unwrap();
        let t = report.trade_off.as_ref().expect("the estimate is on");
        assert!(t.applied && t.expected_mps2.is_none());
        assert!(t.rows.iter().any(|r| r.reference_limit_mps2.is_none()));
        assert!(t.rows.iter().any(|r| r.max_mps2.is_none()));
        same_json::<GainReport>(&report);
    }

    /// config/px4-sitl.toml with every value the design may choose left to it, `expected_mps2`
    /// if given, and every vehicle's (mass, T_max) replaced if given.
    fn px4_sitl_with_autos(expected_mps2: Option<f64>, airframe: Option<(f64, f64)>) -> String {
        const SITL: &str = include_str!("../../../config/px4-sitl.toml");
        SITL.lines()
            .map(|l| {
                let key = l.split('=').next().unwrap_or("").trim();
                match (key, airframe) {
                    ("k_theta1" | "k_theta2" | "max_mps2" | "model" | "bandwidth_radps", _) => {
                        format!("{key} = \"auto\"\n")
                    }
                    ("enabled", _) => match expected_mps2 {
                        Some(e) => format!("{l}\nexpected_mps2 = {e:?}\n"),
                        None => format!("{l}\n"),
                    },
                    ("mass_kg", Some((m, _))) => format!("mass_kg = {m:?}\n"),
                    ("thrust_max_n", Some((_, t))) => format!("thrust_max_n = {t:?}\n"),
                    _ => format!("{l}\n"),
                }
            })
            .collect()
    }
}
