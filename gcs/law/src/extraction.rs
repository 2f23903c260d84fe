//! Thrust and desired attitude from the intermediary control `F` (Lemma 1): eqs. (6)-(9), and the
//! time derivative of `Ξ(F)` the Appendix needs for `Ψ1`.
//!
//! Stateless math, in the spirit of PX4's `ControlMath`: every function takes plain vectors.

use nalgebra::{Matrix3, Vector3};

use super::quat::Quat;

/// Below this value of `γ2 = γ1 + g − μ3` (m/s²) the extraction is treated as singular: `η_d`
/// would vanish and `q_d`, `Ξ(F)` blow up.
const GAMMA2_MIN_MPS2: f64 = 1e-9;

/// Why an `F` cannot be turned into a thrust and an attitude.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum ExtractionError {
    /// Condition (8) fails: `F = (0, 0, x)` with `x ≥ g` asks for thrust pointing down (or none).
    #[error("condition (8) fails: F = ({0:.6}, {1:.6}, {2:.6}) asks for downward or zero thrust (μ1 = μ2 = 0, μ3 ≥ g)")]
    Condition8(f64, f64, f64),
    #[error("F is not finite: ({0}, {1}, {2})")]
    NonFinite(f64, f64, f64),
}

/// The outcome of eqs. (6)-(7) for one vehicle.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Extraction {
    /// `T`, eq. (6), N.
    pub thrust_n: f64,
    /// `q_d`, eq. (7): unit, zero yaw.
    pub q_d: Quat,
    /// `γ1 = T/m`, m/s².
    pub gamma1: f64,
    /// `γ2 = γ1 + (g − μ3)`, m/s².
    pub gamma2: f64,
}

/// Eqs. (6)-(7): `T = m ((g − μ3)² + μ1² + μ2²)^½`,
/// `q_d = m / (2 T η_d) (μ2, −μ1, 0)`, `η_d = (½ + m (g − μ3) / (2T))^½`; refuses an `F` that
/// breaks (8).
pub fn extract(f: &Vector3<f64>, mass_kg: f64, g_mps2: f64) -> Result<Extraction, ExtractionError> {
    let (mu1, mu2, mu3) = (f.x, f.y, f.z);
    if !(mu1.is_finite() && mu2.is_finite() && mu3.is_finite()) {
        return Err(ExtractionError::NonFinite(mu1, mu2, mu3));
    }
    let gz = g_mps2 - mu3;
    let gamma1 = (gz * gz + mu1 * mu1 + mu2 * mu2).sqrt();
    let gamma2 = gamma1 + gz;
    if gamma2 <= GAMMA2_MIN_MPS2 * g_mps2.max(1.0) {
        return Err(ExtractionError::Condition8(mu1, mu2, mu3));
    }
    // η_d² = γ2 / (2 γ1); written this way it stays accurate when g − μ3 < 0.
    let eta_d = (gamma2 / (2.0 * gamma1)).sqrt();
    let k = 1.0 / (2.0 * gamma1 * eta_d);
    Ok(Extraction {
        thrust_n: mass_kg * gamma1,
        q_d: Quat::new(Vector3::new(k * mu2, -k * mu1, 0.0), eta_d),
        gamma1,
        gamma2,
    })
}

/// The matrix of eq. (9) before its scale `1/(γ1² γ2)`.
#[inline]
fn xi_numerator(f: &Vector3<f64>, g1: f64, g2: f64) -> Matrix3<f64> {
    let (m1, m2) = (f.x, f.y);
    Matrix3::new(
        -m1 * m2,
        -m2 * m2 + g1 * g2,
        m2 * g2,
        m1 * m1 - g1 * g2,
        m1 * m2,
        -m1 * g2,
        m2 * g1,
        -m1 * g1,
        0.0,
    )
}

/// `Ξ(F)` of eq. (9), so that `ω_d = Ξ(F) Ḟ`.
#[inline]
pub fn xi(f: &Vector3<f64>, ex: &Extraction) -> Matrix3<f64> {
    let (g1, g2) = (ex.gamma1, ex.gamma2);
    xi_numerator(f, g1, g2) / (g1 * g1 * g2)
}

/// `γ̇1` and `γ̇2` along `Ḟ`.
#[inline]
pub fn gamma_dots(
    f: &Vector3<f64>,
    f_dot: &Vector3<f64>,
    ex: &Extraction,
    g_mps2: f64,
) -> (f64, f64) {
    let g1_dot = (f.x * f_dot.x + f.y * f_dot.y + (f.z - g_mps2) * f_dot.z) / ex.gamma1;
    (g1_dot, g1_dot - f_dot.z)
}

/// `Ξ̇(F)`: the exact time derivative of eq. (9) along `Ḟ` (Appendix: "`Ξ̇(F)` can be directly
/// obtained from `Ḟ`").
pub fn xi_dot(
    f: &Vector3<f64>,
    f_dot: &Vector3<f64>,
    ex: &Extraction,
    g_mps2: f64,
) -> Matrix3<f64> {
    let (g1, g2) = (ex.gamma1, ex.gamma2);
    let (g1d, g2d) = gamma_dots(f, f_dot, ex, g_mps2);
    let (m1, m2) = (f.x, f.y);
    let (d1, d2) = (f_dot.x, f_dot.y);
    let num_dot = Matrix3::new(
        -d1 * m2 - m1 * d2,
        -2.0 * m2 * d2 + g1d * g2 + g1 * g2d,
        d2 * g2 + m2 * g2d,
        2.0 * m1 * d1 - g1d * g2 - g1 * g2d,
        d1 * m2 + m1 * d2,
        -d1 * g2 - m1 * g2d,
        d2 * g1 + m2 * g1d,
        -d1 * g1 - m1 * g1d,
        0.0,
    );
    let c = 1.0 / (g1 * g1 * g2);
    let c_dot = -c * (2.0 * g1d / g1 + g2d / g2);
    xi_numerator(f, g1, g2) * c_dot + num_dot * c
}

#[cfg(test)]
mod tests {
    use super::*;

    const G: f64 = 9.8;

    /// Deterministic pseudo-random numbers so the test needs no RNG crate and always sees the
    /// same cases.
    struct Lcg(u64);
    impl Lcg {
        fn next(&mut self) -> f64 {
            self.0 = self
                .0
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((self.0 >> 11) as f64) / ((1u64 << 53) as f64)
        }
        fn range(&mut self, lo: f64, hi: f64) -> f64 {
            lo + (hi - lo) * self.next()
        }
    }

    #[test]
    fn extraction_rebuilds_f_through_eq5_for_random_admissible_f() {
        let mut rng = Lcg(7);
        for _ in 0..10_000 {
            let m = rng.range(0.2, 20.0);
            // Admissible: ‖F‖ < g (what (26) guarantees) and also beyond, away from (8).
            let f = Vector3::new(
                rng.range(-15.0, 15.0),
                rng.range(-15.0, 15.0),
                rng.range(-15.0, 9.0),
            );
            let ex = extract(&f, m, G).unwrap();
            let qn = ex.q_d.norm();
            assert!((qn - 1.0).abs() < 1e-12, "q_d not unit: {qn}");
            assert_eq!(ex.q_d.v.z, 0.0, "extraction must give zero yaw");
            // Eq. (5): F = g e3 − (T/m) R(q_d)ᵀ e3.
            let rebuilt = Vector3::new(0.0, 0.0, G)
                - ex.q_d.rot().transpose() * Vector3::z() * (ex.thrust_n / m);
            assert!(
                (rebuilt - f).norm() < 1e-12 * (1.0 + f.norm()),
                "F {f:?} rebuilt {rebuilt:?}"
            );
        }
    }

    #[test]
    fn f_breaking_condition_8_is_refused() {
        for x in [G, G + 0.1, 30.0] {
            let err = extract(&Vector3::new(0.0, 0.0, x), 3.0, G).unwrap_err();
            assert!(matches!(err, ExtractionError::Condition8(..)), "{err}");
        }
        assert!(matches!(
            extract(&Vector3::new(f64::NAN, 0.0, 0.0), 3.0, G),
            Err(ExtractionError::NonFinite(..))
        ));
        // Just inside (8): μ3 > g but a small lateral part is still extractable.
        assert!(extract(&Vector3::new(1e-3, 0.0, 12.0), 3.0, G).is_ok());
    }

    /// `ω = 2 vec(q⁻¹ ⊙ q̇)` from a central difference of `q(t)`.
    fn omega_from_fd(q: impl Fn(f64) -> Quat, t: f64, h: f64) -> Vector3<f64> {
        let (qp, qm, q0) = (q(t + h), q(t - h), q(t));
        let qdot = Quat::new((qp.v - qm.v) / (2.0 * h), (qp.eta - qm.eta) / (2.0 * h));
        q0.inverse().mul(&qdot).v * 2.0
    }

    fn curve(t: f64) -> (Vector3<f64>, Vector3<f64>) {
        let f = Vector3::new(
            3.0 * (0.7 * t).sin(),
            -2.0 * (1.3 * t).cos(),
            2.5 * (0.9 * t).sin() - 1.0,
        );
        let fd = Vector3::new(
            2.1 * (0.7 * t).cos(),
            2.6 * (1.3 * t).sin(),
            2.25 * (0.9 * t).cos(),
        );
        (f, fd)
    }

    #[test]
    fn omega_d_is_xi_times_f_dot() {
        for &t in &[0.0, 0.4, 1.1, 2.7, 5.0] {
            let (f, fd) = curve(t);
            let ex = extract(&f, 3.0, G).unwrap();
            let w = xi(&f, &ex) * fd;
            let w_fd = omega_from_fd(|s| extract(&curve(s).0, 3.0, G).unwrap().q_d, t, 1e-5);
            let rel = (w - w_fd).norm() / w.norm().max(1e-3);
            assert!(
                rel < 1e-6,
                "t={t}: Ξ Ḟ = {w:?}, finite difference {w_fd:?}, rel {rel:e}"
            );
        }
    }

    #[test]
    fn xi_dot_matches_a_finite_difference_of_xi() {
        for &t in &[0.2, 1.5, 3.3] {
            let (f, fd) = curve(t);
            let ex = extract(&f, 3.0, G).unwrap();
            let exact = xi_dot(&f, &fd, &ex, G);
            let h = 1e-5;
            let xi_at = |s: f64| {
                let fs = curve(s).0;
                xi(&fs, &extract(&fs, 3.0, G).unwrap())
            };
            let numeric = (xi_at(t + h) - xi_at(t - h)) / (2.0 * h);
            let rel = (exact - numeric).norm() / exact.norm();
            assert!(rel < 1e-6, "t={t}: rel {rel:e}");
        }
    }
}
