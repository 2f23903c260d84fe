//! The paper's unit quaternion `(q, η)` (vector part, scalar part), its Hamilton product and its
//! rotation matrix, plus the bridge to MAVLink's and nalgebra's `(w, x, y, z)` order.
//!
//! docs/design.md §4: MAVLink's ATTITUDE_QUATERNION is the body-to-NED rotation, which is the same
//! quaternion as the paper's; only the matrix convention differs: the paper's `R(q)` maps inertial
//! vectors into the body frame, so `R_paper(q) = R_hamilton(q)ᵀ`.

use nalgebra::{Matrix3, Quaternion, UnitQuaternion, Vector3};

/// `S(x)`: the skew-symmetric matrix with `S(x) y = x × y`.
#[inline]
pub fn skew(x: &Vector3<f64>) -> Matrix3<f64> {
    Matrix3::new(0.0, -x.z, x.y, x.z, 0.0, -x.x, -x.y, x.x, 0.0)
}

/// A quaternion in the paper's order: `v` is the vector part `q`, `eta` the scalar part `η`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Quat {
    pub v: Vector3<f64>,
    pub eta: f64,
}

impl Quat {
    pub const IDENTITY: Quat = Quat {
        v: Vector3::new(0.0, 0.0, 0.0),
        eta: 1.0,
    };

    pub fn new(v: Vector3<f64>, eta: f64) -> Self {
        Self { v, eta }
    }

    /// From MAVLink's ATTITUDE_QUATERNION fields `q1 = w, q2 = x, q3 = y, q4 = z`.
    pub fn from_wxyz(w: f64, x: f64, y: f64, z: f64) -> Self {
        Self {
            v: Vector3::new(x, y, z),
            eta: w,
        }
    }

    /// `[w, x, y, z]`, MAVLink's order.
    pub fn to_wxyz(&self) -> [f64; 4] {
        [self.eta, self.v.x, self.v.y, self.v.z]
    }

    pub fn from_nalgebra(q: &UnitQuaternion<f64>) -> Self {
        Self::from_wxyz(q.w, q.i, q.j, q.k)
    }

    pub fn to_nalgebra(&self) -> UnitQuaternion<f64> {
        UnitQuaternion::from_quaternion(Quaternion::new(self.eta, self.v.x, self.v.y, self.v.z))
    }

    pub fn norm(&self) -> f64 {
        (self.v.norm_squared() + self.eta * self.eta).sqrt()
    }

    /// `q⁻¹ = (−q, η)` for a unit quaternion.
    #[inline]
    pub fn inverse(&self) -> Quat {
        Quat {
            v: -self.v,
            eta: self.eta,
        }
    }

    /// `q ⊙ p = (η p + ε q + S(q) p, η ε − qᵀ p)` (Section II).
    #[inline]
    pub fn mul(&self, p: &Quat) -> Quat {
        Quat {
            v: p.v * self.eta + self.v * p.eta + self.v.cross(&p.v),
            eta: self.eta * p.eta - self.v.dot(&p.v),
        }
    }

    /// `R(q) = (η² − qᵀq) I + 2 q qᵀ − 2 η S(q)`: inertial to body (Section II).
    #[inline]
    pub fn rot(&self) -> Matrix3<f64> {
        let q = &self.v;
        let e = self.eta;
        Matrix3::identity() * (e * e - q.norm_squared()) + q * q.transpose() * 2.0
            - skew(q) * (2.0 * e)
    }
}

impl Quat {
    /// `R(q)ᵀ e3`, the third row of `R(q)`: the body z axis in inertial coordinates, without
    /// forming the whole matrix.
    #[inline]
    pub fn rot_t_e3(&self) -> Vector3<f64> {
        let (q, e) = (&self.v, self.eta);
        Vector3::new(
            2.0 * (q.x * q.z + e * q.y),
            2.0 * (q.y * q.z - e * q.x),
            e * e - q.x * q.x - q.y * q.y + q.z * q.z,
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample_quats() -> Vec<UnitQuaternion<f64>> {
        vec![
            UnitQuaternion::from_euler_angles(0.3, -0.7, 2.1),
            UnitQuaternion::from_euler_angles(-1.2, 0.1, -0.4),
            UnitQuaternion::from_euler_angles(0.0, 0.0, 3.0),
        ]
    }

    #[test]
    fn paper_rotation_is_transposed_nalgebra_rotation() {
        for uq in sample_quats() {
            let r_paper = Quat::from_nalgebra(&uq).rot();
            let r_na_t = uq.to_rotation_matrix().matrix().transpose();
            assert!((r_paper - r_na_t).norm() < 1e-14);
        }
    }

    #[test]
    fn product_is_hamilton_and_inverse_undoes_it() {
        let qs = sample_quats();
        let (a, b) = (qs[0], qs[1]);
        let prod = Quat::from_nalgebra(&a).mul(&Quat::from_nalgebra(&b));
        let expect = Quat::from_nalgebra(&(a * b));
        assert!((prod.v - expect.v).norm() < 1e-14 && (prod.eta - expect.eta).abs() < 1e-14);
        let id = Quat::from_nalgebra(&a)
            .inverse()
            .mul(&Quat::from_nalgebra(&a));
        assert!(id.v.norm() < 1e-15 && (id.eta - 1.0).abs() < 1e-15);
        // R(a ⊙ b) = R(b) R(a) in the paper's inertial-to-body convention.
        let r = prod.rot();
        let r2 = Quat::from_nalgebra(&b).rot() * Quat::from_nalgebra(&a).rot();
        assert!((r - r2).norm() < 1e-14);
    }

    #[test]
    fn rot_t_e3_is_the_third_row() {
        for uq in sample_quats() {
            let q = Quat::from_nalgebra(&uq);
            assert!((q.rot_t_e3() - q.rot().row(2).transpose()).norm() < 1e-15);
        }
    }

    #[test]
    fn skew_is_the_cross_product() {
        let x = Vector3::new(0.3, -1.0, 2.0);
        let y = Vector3::new(-0.5, 0.25, 4.0);
        assert!((skew(&x) * y - x.cross(&y)).norm() < 1e-15);
    }

    #[test]
    fn mavlink_order_round_trips() {
        let q = Quat::from_wxyz(0.5, 0.5, -0.5, 0.5);
        assert_eq!(q.to_wxyz(), [0.5, 0.5, -0.5, 0.5]);
        assert_eq!(q.v, Vector3::new(0.5, -0.5, 0.5));
    }
}
