//! The law's gains and the checker of docs/design.md §9: condition (26), the thrust bound (16) against
//! each vehicle's `T_max`, and the sufficient conditions (28) with the best `σ1, σ2` they allow.

use std::fmt;

use super::translational::f_bound;

/// Largest gain accepted (beyond it the law's numbers only lose precision).
pub const MAX_GAIN: f64 = 1e6;
/// Largest gravity accepted, m/s².
pub const MAX_G_MPS2: f64 = 100.0;

/// Gains of eqs. (13), (14), (21), (24) and (27), shared by every vehicle (as in Table I).
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[cfg_attr(feature = "serde", serde(deny_unknown_fields))]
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
    #[cfg_attr(feature = "serde", serde(default = "default_g"))]
    pub g_mps2: f64,
}

#[cfg(feature = "serde")]
fn default_g() -> f64 {
    9.8
}

/// A gain that cannot be used at all.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum GainError {
    #[error("gain {name} = {value} must be finite and in (0, {max}]")]
    NotPositive {
        name: &'static str,
        value: f64,
        max: f64,
    },
    #[error(
        "condition (26) fails: √3 (kθ1 + kθ2) = {bound:.4} m/s² is not below g = {g} m/s²; \
         F could break (8) and the thrust could vanish"
    )]
    Condition26 { bound: f64, g: f64 },
}

impl Gains {
    /// Table I.
    pub fn paper() -> Self {
        Self {
            lambda: 5.0,
            l_p: 8.0,
            l_v: 3.0,
            k_d: 5.0,
            k_beta: 20.0,
            k_q: 20.0,
            k_omega: 30.0,
            k_theta1: 2.0,
            k_theta2: 2.0,
            g_mps2: 9.8,
        }
    }

    /// Every gain finite and positive, and (26) satisfiable by some reference (`δ_d = 0`).
    pub fn validate(&self) -> Result<(), GainError> {
        let all = [
            ("lambda", self.lambda),
            ("l_p", self.l_p),
            ("l_v", self.l_v),
            ("k_d", self.k_d),
            ("k_beta", self.k_beta),
            ("k_q", self.k_q),
            ("k_omega", self.k_omega),
            ("k_theta1", self.k_theta1),
            ("k_theta2", self.k_theta2),
            ("g_mps2", self.g_mps2),
        ];
        for (name, value) in all {
            let max = if name == "g_mps2" {
                MAX_G_MPS2
            } else {
                MAX_GAIN
            };
            if !(value.is_finite() && value > 0.0 && value <= max) {
                return Err(GainError::NotPositive { name, value, max });
            }
        }
        let bound = f_bound(0.0, self.k_theta1, self.k_theta2);
        if bound >= self.g_mps2 {
            return Err(GainError::Condition26 {
                bound,
                g: self.g_mps2,
            });
        }
        Ok(())
    }

    /// `g − √3 (kθ1 + kθ2)`: the supremum of `‖v̇_d‖` that (26) allows, m/s².
    pub fn v_d_dot_limit_mps2(&self) -> f64 {
        self.g_mps2 - f_bound(0.0, self.k_theta1, self.k_theta2)
    }

    /// `T^b / m = g + δ_d + √3 (kθ1 + kθ2)`, eq. (16), m/s².
    pub fn thrust_bound_per_mass(&self, delta_d_mps2: f64) -> f64 {
        self.g_mps2 + f_bound(delta_d_mps2, self.k_theta1, self.k_theta2)
    }
}

/// One vehicle's thrust check (16).
#[derive(Debug, Clone, PartialEq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize))]
pub struct ThrustCheck {
    pub name: String,
    pub mass_kg: f64,
    /// `T^b` of (16), N.
    pub thrust_bound_n: f64,
    pub thrust_max_n: f64,
    pub ok: bool,
}

/// What (28) says about the gains.
#[derive(Debug, Clone, PartialEq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize))]
pub struct Condition28 {
    /// `a = T^b/m`, m/s².
    pub a_mps2: f64,
    /// `σ1` must stay below `(L_p − L_v)/a` (second inequality); `None` if `L_p ≤ L_v`.
    pub sigma1_sup: Option<f64>,
    /// `σ2` must stay below `L_v³/a` (third inequality).
    pub sigma2_sup: f64,
    /// The smallest `kβ kq` any admissible `σ1, σ2` allow: `a²/(L_p − L_v) + a² L_p²/L_v³`
    /// (an infimum: `kβ kq` must exceed it).
    pub min_kbeta_kq: Option<f64>,
    pub kbeta_kq: f64,
    /// `σ1, σ2` that satisfy all three, when some do.
    pub sigmas: Option<(f64, f64)>,
    pub ok: bool,
}

/// The gain checker's report: printed at start, warnings only except for (26).
#[derive(Debug, Clone, PartialEq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize))]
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
}

impl GainReport {
    /// Checks the gains for a reference with `sup ‖v̇_d‖ = delta_d_mps2` and vehicles
    /// `(name, mass_kg, thrust_max_n)`.
    pub fn new(gains: &Gains, delta_d_mps2: f64, vehicles: &[(String, f64, f64)]) -> Self {
        Self::new_with_compensation(gains, delta_d_mps2, 0.0, vehicles)
    }

    /// The same with a disturbance compensation of up to `compensation_mps2` realised in `F`:
    /// bound (15) grows by it, and so does `T^b/m` in (16) (docs/disturbance.md).
    pub fn new_with_compensation(
        gains: &Gains,
        delta_d_mps2: f64,
        compensation_mps2: f64,
        vehicles: &[(String, f64, f64)],
    ) -> Self {
        let fb = f_bound(delta_d_mps2, gains.k_theta1, gains.k_theta2) + compensation_mps2;
        let a = gains.thrust_bound_per_mass(delta_d_mps2) + compensation_mps2;
        let thrust = vehicles
            .iter()
            .map(|(name, m, tmax)| {
                let tb = m * a;
                ThrustCheck {
                    name: name.clone(),
                    mass_kg: *m,
                    thrust_bound_n: tb,
                    thrust_max_n: *tmax,
                    ok: tb <= *tmax,
                }
            })
            .collect();
        Self {
            delta_d_mps2,
            compensation_mps2,
            f_bound_mps2: fb,
            g_mps2: gains.g_mps2,
            cond26_ok: fb < gains.g_mps2,
            cond26_margin_mps2: gains.g_mps2 - fb,
            thrust,
            cond28: condition_28(gains, a),
        }
    }

    /// True when nothing is worth a warning.
    pub fn all_ok(&self) -> bool {
        self.cond26_ok && self.cond28.ok && self.thrust.iter().all(|t| t.ok)
    }
}

/// (28): `kβ kq > a (1/σ1 + L_p²/σ2)`, `L_p − L_v > σ1 a`, `L_v³ > σ2 a`.
fn condition_28(gains: &Gains, a: f64) -> Condition28 {
    let kk = gains.k_beta * gains.k_q;
    let sigma2_sup = gains.l_v.powi(3) / a;
    let dl = gains.l_p - gains.l_v;
    if dl <= 0.0 {
        return Condition28 {
            a_mps2: a,
            sigma1_sup: None,
            sigma2_sup,
            min_kbeta_kq: None,
            kbeta_kq: kk,
            sigmas: None,
            ok: false,
        };
    }
    let sigma1_sup = dl / a;
    let min_kk = a / sigma1_sup + a * gains.l_p * gains.l_p / sigma2_sup;
    // Scaling both σ's by s ∈ (min/kk, 1) satisfies all three; the middle of that range leaves
    // the same relative margin on each side.
    let sigmas = (kk > min_kk).then(|| {
        let s = 0.5 * (min_kk / kk + 1.0);
        (s * sigma1_sup, s * sigma2_sup)
    });
    Condition28 {
        a_mps2: a,
        sigma1_sup: Some(sigma1_sup),
        sigma2_sup,
        min_kbeta_kq: Some(min_kk),
        kbeta_kq: kk,
        sigmas,
        ok: sigmas.is_some(),
    }
}

impl fmt::Display for GainReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(
            f,
            "gain check (δ_d = sup‖v̇_d‖ = {:.4} m/s²{})",
            self.delta_d_mps2,
            if self.compensation_mps2 > 0.0 {
                format!(
                    ", disturbance compensation up to {:.4} m/s² added to ‖F‖ and T^b/m",
                    self.compensation_mps2
                )
            } else {
                String::new()
            }
        )?;
        writeln!(
            f,
            "  (15) ‖F‖ ≤ {:.4} m/s²; (26) δ_d + √3(kθ1+kθ2){} < g: {} (margin {:+.4} m/s²)",
            self.f_bound_mps2,
            if self.compensation_mps2 > 0.0 {
                " + max_mps2"
            } else {
                ""
            },
            if self.cond26_ok { "ok" } else { "FAILS" },
            self.cond26_margin_mps2
        )?;
        for t in &self.thrust {
            writeln!(
                f,
                "  (16) {}: T^b = {:.2} N vs T_max = {:.2} N: {}",
                t.name,
                t.thrust_bound_n,
                t.thrust_max_n,
                if t.ok {
                    "ok"
                } else {
                    "WARNING: the law may ask for more thrust than the vehicle has (clamped)"
                }
            )?;
        }
        let c = &self.cond28;
        match (c.sigma1_sup, c.min_kbeta_kq) {
            (Some(s1), Some(min_kk)) => {
                writeln!(
                    f,
                    "  (28) with T^b/m = {:.4}: σ1 < {:.5}, σ2 < {:.5}; smallest kβ·kq allowed ≈ {:.1}, have {:.1}: {}",
                    c.a_mps2,
                    s1,
                    c.sigma2_sup,
                    min_kk,
                    c.kbeta_kq,
                    match c.sigmas {
                        Some((a, b)) => format!("ok (e.g. σ1 = {a:.5}, σ2 = {b:.5})"),
                        None => format!(
                            "WARNING: first inequality fails by {:.1} even at the best σ's \
                             (sufficient, not necessary: flying anyway)",
                            min_kk - c.kbeta_kq
                        ),
                    }
                )?;
            }
            _ => writeln!(
                f,
                "  (28) WARNING: L_p − L_v > σ1 T^b/m fails for every σ1 > 0 (L_p must exceed L_v)"
            )?,
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn table_i_fails_28_at_about_728_against_400() {
        let r = GainReport::new(&Gains::paper(), 0.1, &[("uav1".into(), 3.0, 60.0)]);
        assert!(r.cond26_ok);
        let min_kk = r.cond28.min_kbeta_kq.unwrap();
        assert!((min_kk - 728.0).abs() < 1.0, "min kβkq {min_kk}");
        assert_eq!(r.cond28.kbeta_kq, 400.0);
        assert!(!r.cond28.ok);
        let text = r.to_string();
        assert!(text.contains("727.9"), "{text}");
        assert!(text.contains("fails by 327.9"), "{text}");
        // T^b = 3 (9.8 + 0.1 + 4√3) = 50.48 N.
        assert!((r.thrust[0].thrust_bound_n - 50.485).abs() < 1e-2);
    }

    #[test]
    fn sigmas_reported_satisfy_all_three_inequalities() {
        let g = Gains {
            k_beta: 40.0,
            ..Gains::paper()
        };
        let r = GainReport::new(&g, 0.1, &[]);
        let (s1, s2) = r.cond28.sigmas.expect("800 > 728 must pass");
        let a = r.cond28.a_mps2;
        assert!(g.k_beta * g.k_q > a * (1.0 / s1 + g.l_p * g.l_p / s2));
        assert!(g.l_p - g.l_v > s1 * a);
        assert!(g.l_v.powi(3) > s2 * a);
    }

    #[test]
    fn thrust_bound_above_t_max_is_flagged_and_26_violation_is_an_error() {
        let r = GainReport::new(&Gains::paper(), 0.1, &[("sih".into(), 1.0, 15.0)]);
        assert!(!r.thrust[0].ok);
        let bad = Gains {
            k_theta1: 3.0,
            k_theta2: 3.0,
            ..Gains::paper()
        };
        assert!(matches!(bad.validate(), Err(GainError::Condition26 { .. })));
        let neg = Gains {
            l_v: -1.0,
            ..Gains::paper()
        };
        assert_eq!(
            neg.validate(),
            Err(GainError::NotPositive {
                name: "l_v",
                value: -1.0,
                max: MAX_GAIN
            })
        );
        assert!((Gains::paper().v_d_dot_limit_mps2() - 2.8718).abs() < 1e-4);
    }

    #[test]
    fn l_p_not_above_l_v_is_reported() {
        let g = Gains {
            l_p: 3.0,
            ..Gains::paper()
        };
        let r = GainReport::new(&g, 0.0, &[]);
        assert!(!r.cond28.ok && r.cond28.sigma1_sup.is_none());
        assert!(r.to_string().contains("L_p must exceed L_v"));
    }
}
