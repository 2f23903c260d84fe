//! The velocity-free translational stage: eqs. (13)-(14), the bound (15) and the derivatives of `F`
//! given in the Appendix. Nothing here sees a velocity: `θ`, `θ̇`, `ψ` are controller states and `ξ`
//! comes from positions only.

use nalgebra::Vector3;

type V3 = Vector3<f64>;

/// `tanh` applied per component.
#[inline]
pub fn tanh3(x: &V3) -> V3 {
    x.map(tanh)
}

/// `tanh`, accurate to a few ulp, written out because it is the costliest call of the law (six
/// per vehicle per evaluation, most of them near zero once the formation has converged): a Taylor
/// polynomial below 1/16 (the first omitted term is below 1e-19 relative), `expm1` up to 0.55
/// where `1 − 2/(e^{2x} + 1)` would cancel, `exp` beyond, exactly 1 past 20; NaN stays NaN.
#[inline]
pub fn tanh(x: f64) -> f64 {
    let a = x.abs();
    let t = if a < 0.0625 {
        let a2 = a * a;
        let p = 21844.0 / 6081075.0;
        let p = p * a2 - 1382.0 / 155925.0;
        let p = p * a2 + 62.0 / 2835.0;
        let p = p * a2 - 17.0 / 315.0;
        let p = p * a2 + 2.0 / 15.0;
        let p = p * a2 - 1.0 / 3.0;
        a + a * a2 * p
    } else if a < 0.55 {
        let e = (2.0 * a).exp_m1();
        e / (e + 2.0)
    } else if a < 20.0 {
        1.0 - 2.0 / ((2.0 * a).exp() + 1.0)
    } else if a >= 20.0 {
        1.0
    } else {
        return x;
    };
    t.copysign(x)
}

/// `tanh θ`, `tanh θ̇` and the diagonals of `h(θ)`, `h(θ̇)`, computed once per evaluation: every
/// later stage needs them and `tanh` dominates the cost of the law.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Saturations {
    pub tanh_theta: V3,
    pub tanh_theta_dot: V3,
    /// `h(θ) = diag(1 − tanh²(θ_i))` (Appendix), as its diagonal.
    pub h_theta: V3,
    /// `h(θ̇)`, as its diagonal.
    pub h_theta_dot: V3,
}

impl Saturations {
    #[inline]
    pub fn new(theta: &V3, theta_dot: &V3) -> Self {
        let tanh_theta = tanh3(theta);
        let tanh_theta_dot = tanh3(theta_dot);
        Self {
            tanh_theta,
            tanh_theta_dot,
            h_theta: tanh_theta.map(|t| 1.0 - t * t),
            h_theta_dot: tanh_theta_dot.map(|t| 1.0 - t * t),
        }
    }
}

/// `h(x) = diag(1 − tanh²(x_i))` (Appendix), returned as its diagonal.
#[inline]
pub fn h_diag(x: &V3) -> V3 {
    x.map(|xi| {
        let t = tanh(xi);
        1.0 - t * t
    })
}

/// `h̄(x) = diag(−2 ẋ_i (1 − tanh²(x_i)) tanh(x_i))` (Appendix): the time derivative of `h(x)`,
/// from `tanh x` and `h(x)` already computed.
#[inline]
pub fn h_bar_diag(tanh_x: &V3, h_x: &V3, x_dot: &V3) -> V3 {
    (x_dot.component_mul(h_x).component_mul(tanh_x)) * -2.0
}

/// `Θ = kθ1 tanh(θ) + kθ2 tanh(θ̇)`, eq. (13).
#[inline]
pub fn big_theta(k_theta1: f64, k_theta2: f64, sat: &Saturations) -> V3 {
    sat.tanh_theta * k_theta1 + sat.tanh_theta_dot * k_theta2
}

/// `F = v̇_d − Θ`, eq. (13).
#[inline]
pub fn intermediary_f(v_d_dot: &V3, big_theta: &V3) -> V3 {
    v_d_dot - big_theta
}

/// `θ̈ = −Θ + kd (ξ − ψ) + Σ_k kjk (ξ_jk − δ_jk)`, eq. (13); `formation_sum` is the sum over the
/// neighbours.
#[inline]
pub fn theta_ddot(big_theta: &V3, k_d: f64, xi: &V3, psi: &V3, formation_sum: &V3) -> V3 {
    -big_theta + (xi - psi) * k_d + formation_sum
}

/// `ψ̇ = v_d + λ (ξ − ψ)`, eq. (14).
#[inline]
pub fn psi_dot(v_d: &V3, lambda: f64, xi: &V3, psi: &V3) -> V3 {
    v_d + (xi - psi) * lambda
}

/// `‖F‖ ≤ δ_d + √3 (kθ1 + kθ2)`, eq. (15), whatever the number of neighbours.
#[inline]
pub fn f_bound(delta_d_mps2: f64, k_theta1: f64, k_theta2: f64) -> f64 {
    delta_d_mps2 + 3f64.sqrt() * (k_theta1 + k_theta2)
}

/// `Ḟ = v̈_d − kθ1 h(θ) θ̇ − kθ2 h(θ̇) θ̈` (Appendix).
#[inline]
pub fn f_dot(
    v_d_ddot: &V3,
    k_theta1: f64,
    k_theta2: f64,
    sat: &Saturations,
    theta_dot: &V3,
    theta_ddot: &V3,
) -> V3 {
    v_d_ddot
        - sat.h_theta.component_mul(theta_dot) * k_theta1
        - sat.h_theta_dot.component_mul(theta_ddot) * k_theta2
}

/// The velocity-free part of `F̈` that multiplies by `Ξ(F)`:
/// `v_d⁽³⁾ − kθ1 h̄(θ) θ̇ − (kθ1 h(θ) + kθ2 h̄(θ̇)) θ̈
///  − kθ2 h(θ̇) {−kθ1 h(θ) θ̇ − kθ2 h(θ̇) θ̈ + kd (v_d − ψ̇)}`.
/// The rest of `F̈`, `−kθ2 h(θ̇) (kd z + Σ kjk (z_j − z_k))`, depends on velocities and is what
/// `Ψ2` carries in eq. (18).
#[allow(clippy::too_many_arguments)]
#[inline]
pub fn f_ddot_known(
    v_d: &V3,
    v_d_dddot: &V3,
    k_theta1: f64,
    k_theta2: f64,
    k_d: f64,
    sat: &Saturations,
    theta_dot: &V3,
    theta_ddot: &V3,
    psi_dot: &V3,
) -> V3 {
    let hb_th = h_bar_diag(&sat.tanh_theta, &sat.h_theta, theta_dot);
    let hb_thd = h_bar_diag(&sat.tanh_theta_dot, &sat.h_theta_dot, theta_ddot);
    let inner = -(sat.h_theta.component_mul(theta_dot) * k_theta1)
        - sat.h_theta_dot.component_mul(theta_ddot) * k_theta2
        + (v_d - psi_dot) * k_d;
    v_d_dddot
        - hb_th.component_mul(theta_dot) * k_theta1
        - (sat.h_theta * k_theta1 + hb_thd * k_theta2).component_mul(theta_ddot)
        - sat.h_theta_dot.component_mul(&inner) * k_theta2
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tanh_agrees_with_libm_to_a_few_ulp() {
        let samples = (-4000..=4000)
            .map(|i| i as f64 * 0.01 + 1e-7 * (i as f64).sin())
            .chain((-2000..=2000).map(|i| i as f64 * 1e-4 + 1e-9 * (i as f64).cos()));
        for x in samples {
            let (a, b) = (tanh(x), x.tanh());
            assert!(
                (a - b).abs() <= 4.0 * f64::EPSILON * b.abs().max(f64::MIN_POSITIVE),
                "x={x}: {a} vs {b}"
            );
        }
        for x in [0.0, -0.0, 1e-300, -1e-12, 1e3, -1e300, f64::INFINITY] {
            assert_eq!(tanh(x), x.tanh(), "x={x}");
        }
        assert!(tanh(f64::NAN).is_nan());
    }

    #[test]
    fn h_bar_is_the_time_derivative_of_h() {
        let x = |t: f64| V3::new((1.3 * t).sin(), 0.5 * t, -2.0 * t * t);
        let xd = |t: f64| V3::new(1.3 * (1.3 * t).cos(), 0.5, -4.0 * t);
        let (t, e) = (0.7, 1e-6);
        let numeric = (h_diag(&x(t + e)) - h_diag(&x(t - e))) / (2.0 * e);
        let exact = h_bar_diag(&tanh3(&x(t)), &h_diag(&x(t)), &xd(t));
        assert!((exact - numeric).norm() < 1e-8);
    }

    #[test]
    fn f_stays_within_bound_15_for_any_state() {
        let (k1, k2) = (2.0, 2.0);
        let vdd = V3::new(0.1, -0.05, 0.0);
        for s in [-1e6, -3.0, -0.1, 0.0, 0.2, 5.0, 1e9] {
            let th = V3::new(s, -s, 0.5 * s);
            let thd = V3::new(-s, 2.0 * s, s);
            let f = intermediary_f(&vdd, &big_theta(k1, k2, &Saturations::new(&th, &thd)));
            assert!(f.norm() <= f_bound(vdd.norm(), k1, k2) + 1e-12);
        }
    }
}
