//! The attitude stage: the error quaternion (17), the identity (19), the design variable `β` (27)
//! with its exact time derivative, the Appendix terms `Ψ1` and `Ψ2`, `χ` and `H` of (20),
//! and the torque (24).

use nalgebra::{Matrix3, Vector3};

use super::quat::{skew, Quat};

type V3 = Vector3<f64>;
type M3 = Matrix3<f64>;

/// The attitude error of eq. (17) and the quantities derived from it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AttitudeError {
    /// `q̃ = q_d⁻¹ ⊙ q`.
    pub q_tilde: Quat,
    /// `R(q̃) = R(q) R(q_d)ᵀ`.
    pub r_tilde: M3,
    /// `ω̃ = ω − R(q̃) ω_d`.
    pub omega_tilde: V3,
    /// `q̄ = (q̃2, −q̃1, −η̃)` (19).
    pub q_bar: V3,
}

/// Eq. (17): `q̃ = q_d⁻¹ ⊙ q`, `ω̃ = ω − R(q̃) ω_d`, and `q̄` of (19).
#[inline]
pub fn attitude_error(q_d: &Quat, q: &Quat, omega: &V3, omega_d: &V3) -> AttitudeError {
    let q_tilde = q_d.inverse().mul(q);
    let r_tilde = q_tilde.rot();
    AttitudeError {
        q_tilde,
        r_tilde,
        omega_tilde: omega - r_tilde * omega_d,
        q_bar: V3::new(q_tilde.v.y, -q_tilde.v.x, -q_tilde.eta),
    }
}

/// `f(q, q_d) = (R(q)ᵀ − R(q_d)ᵀ) e3`, eq. (4).
#[inline]
pub fn f_attitude(r_q: &M3, q_d: &Quat) -> V3 {
    // Rᵀ e3 is the third row of R.
    r_q.row(2).transpose() - q_d.rot_t_e3()
}

/// `β = −kβ q̃ + (2T / (kq m)) S(q̄)ᵀ R(q) (u − v_d)`, eq. (27).
#[allow(clippy::too_many_arguments)]
#[inline]
pub fn beta(
    k_beta: f64,
    k_q: f64,
    mass_kg: f64,
    thrust_n: f64,
    err: &AttitudeError,
    r_q: &M3,
    u: &V3,
    v_d: &V3,
) -> V3 {
    // S(x)ᵀ y = −x × y.
    let w = r_q * (u - v_d);
    -err.q_tilde.v * k_beta - err.q_bar.cross(&w) * (2.0 * thrust_n / (k_q * mass_kg))
}

/// Time derivatives along the closed-loop flow that `β̇` is built from; all are available without
/// velocity (Remark 1).
#[derive(Debug, Clone, Copy)]
pub struct BetaRates {
    /// `Ṫ`, N/s.
    pub thrust_dot: f64,
    /// `u̇` from (21).
    pub u_dot: V3,
    /// `v̇_d`.
    pub v_d_dot: V3,
    /// `ω`, body rate: `Ṙ(q) = −S(ω) R(q)`.
    pub omega: V3,
}

/// The exact `β̇`: the time derivative of (27), using `q̃̇ = ½ (η̃ I + S(q̃)) ω̃`, `η̃̇ = −½ q̃ᵀ ω̃`
/// (17), `Ṙ(q) = −S(ω) R(q)` and `u̇` of (21).
#[allow(clippy::too_many_arguments)]
#[inline]
pub fn beta_dot(
    k_beta: f64,
    k_q: f64,
    mass_kg: f64,
    thrust_n: f64,
    err: &AttitudeError,
    r_q: &M3,
    u: &V3,
    v_d: &V3,
    rates: &BetaRates,
) -> V3 {
    let qt = &err.q_tilde;
    let wt = &err.omega_tilde;
    let q_tilde_dot = (wt * qt.eta + qt.v.cross(wt)) * 0.5;
    let eta_tilde_dot = -0.5 * qt.v.dot(wt);
    let q_bar_dot = V3::new(q_tilde_dot.y, -q_tilde_dot.x, -eta_tilde_dot);
    let e = u - v_d;
    let w = r_q * e;
    // d/dt (R e) = −ω × (R e) + R ė.
    let w_dot = -rates.omega.cross(&w) + r_q * (rates.u_dot - rates.v_d_dot);
    let c = 2.0 / (k_q * mass_kg);
    -q_tilde_dot * k_beta
        - (err.q_bar.cross(&w) * rates.thrust_dot
            + (q_bar_dot.cross(&w) + err.q_bar.cross(&w_dot)) * thrust_n)
            * c
}

/// `Ψ2 = kθ2 Ξ(F) h(θ̇)`, eq..
#[inline]
pub fn psi2(k_theta2: f64, xi: &M3, h_theta_dot: &V3) -> M3 {
    // Ξ diag(h): scale the columns.
    let mut m = xi * k_theta2;
    for c in 0..3 {
        let s = h_theta_dot[c];
        m.column_mut(c).scale_mut(s);
    }
    m
}

/// `χ = I_f R(q̃) Ψ2`, after eq. (20).
#[inline]
pub fn chi(inertia: &M3, r_tilde: &M3, psi2: &M3) -> M3 {
    inertia * r_tilde * psi2
}

/// `χ x` without forming `χ`: three products of a matrix and a vector instead of two of
/// matrices, in the control tick.
#[inline]
pub fn chi_mul(inertia: &M3, r_tilde: &M3, psi2: &M3, x: &V3) -> V3 {
    inertia * (r_tilde * (psi2 * x))
}

/// `χᵀ x = Ψ2ᵀ R(q̃)ᵀ I_f x` without forming `χ`.
#[inline]
pub fn chi_t_mul(inertia: &M3, r_tilde: &M3, psi2: &M3, x: &V3) -> V3 {
    psi2.tr_mul(&(r_tilde.tr_mul(&(inertia.tr_mul(x)))))
}

/// `Ψ1 = Ξ̇(F) Ḟ + Ξ(F) {…}`, eq., with the braces given by
/// [`super::translational::f_ddot_known`].
#[inline]
pub fn psi1(xi_dot: &M3, f_dot: &V3, xi: &M3, f_ddot_known: &V3) -> V3 {
    xi_dot * f_dot + xi * f_ddot_known
}

/// `H = S(ω) I_f ω − I_f S(ω̃) R(q̃) ω_d + I_f R(q̃) Ψ1 + I_f β̇`, after eq. (20).
#[inline]
pub fn h_term(
    inertia: &M3,
    omega: &V3,
    err: &AttitudeError,
    omega_d: &V3,
    psi1: &V3,
    beta_dot: &V3,
) -> V3 {
    omega.cross(&(inertia * omega))
        + inertia
            * (-err.omega_tilde.cross(&(err.r_tilde * omega_d)) + err.r_tilde * psi1 + beta_dot)
}

/// `τ = H − kq q̃ − kΩ Ω − kd χ (ẑ + Lv ξ̃ − v_d) − χ Σ_k kjk ((ẑ_j + Lv ξ̃_j) − (ẑ_k + Lv ξ̃_k))`,
/// eq. (24), given `chi_term = χ (kd (ẑ + Lv ξ̃ − v_d) + Σ_k …)`.
#[inline]
pub fn torque(h: &V3, k_q: f64, k_omega: f64, q_tilde: &Quat, omega_err: &V3, chi_term: &V3) -> V3 {
    h - q_tilde.v * k_q - omega_err * k_omega - chi_term
}

/// The identity (19): `R(q) f(q, q_d) = (I − R(q̃)) e3 = 2 S(q̄) q̃`.
pub fn identity_19_residual(r_q: &M3, f: &V3, err: &AttitudeError) -> f64 {
    let lhs = r_q * f;
    let mid = (M3::identity() - err.r_tilde) * V3::z();
    let rhs = skew(&err.q_bar) * err.q_tilde.v * 2.0;
    (lhs - mid).norm().max((mid - rhs).norm())
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::UnitQuaternion;

    #[test]
    fn identity_19_holds() {
        for (a, b) in [
            ((0.3, -0.2, 1.0), (0.1, 0.5, 0.0)),
            ((-1.0, 0.7, 2.0), (0.4, -0.3, 0.0)),
        ] {
            let q = Quat::from_nalgebra(&UnitQuaternion::from_euler_angles(a.0, a.1, a.2));
            let q_d = Quat::from_nalgebra(&UnitQuaternion::from_euler_angles(b.0, b.1, b.2));
            let err = attitude_error(&q_d, &q, &V3::zeros(), &V3::zeros());
            let f = f_attitude(&q.rot(), &q_d);
            assert!(identity_19_residual(&q.rot(), &f, &err) < 1e-14);
            assert!((err.r_tilde - q.rot() * q_d.rot().transpose()).norm() < 1e-14);
        }
    }

    #[test]
    fn chi_products_match_the_matrix() {
        let i = M3::new(0.13, 0.01, 0.0, 0.01, 0.12, 0.02, 0.0, 0.02, 0.04);
        let r = Quat::from_nalgebra(&UnitQuaternion::from_euler_angles(0.3, -0.2, 1.1)).rot();
        let p = M3::new(1.0, -2.0, 0.5, 0.3, 0.7, -1.1, 2.0, 0.1, 0.4);
        let x = V3::new(0.4, -1.3, 2.2);
        let c = chi(&i, &r, &p);
        assert!((chi_mul(&i, &r, &p, &x) - c * x).norm() < 1e-14);
        assert!((chi_t_mul(&i, &r, &p, &x) - c.transpose() * x).norm() < 1e-14);
    }

    #[test]
    fn psi2_scales_columns_like_a_diagonal_product() {
        let xi = M3::new(1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 9.0);
        let h = V3::new(0.5, 0.25, 2.0);
        let expect = xi * 2.0 * M3::from_diagonal(&h);
        assert_eq!(psi2(2.0, &xi, &h), expect);
    }
}
