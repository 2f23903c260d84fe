//! Quaternion attitude controller, after PX4's `AttitudeControl` (`mc_att_control`).
//!
//! Turns an attitude setpoint into a body-rate setpoint: roll and pitch (the thrust direction) are
//! corrected first and yaw only with the weight `yaw_p / roll_p`, so that a large yaw error never
//! tilts the thrust away from where it is needed. Pure: quaternions in, rates out.
//! Quaternions are body-to-NED (Hamilton), rates body FRD.

use nalgebra::{Quaternion, UnitQuaternion, Vector3};

/// Gains and limits of the attitude loop (PX4's MC_ROLL_P, MC_PITCH_P, MC_YAW_P and
/// MC_*RATE_MAX defaults).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AttitudeGains {
    /// Rate setpoint per rad of attitude error, 1/s (roll, pitch, yaw).
    pub p: Vector3<f64>,
    /// Largest rate setpoint per axis, rad/s.
    pub rate_limit_radps: Vector3<f64>,
}

impl Default for AttitudeGains {
    fn default() -> Self {
        Self {
            p: Vector3::new(6.5, 6.5, 2.8),
            rate_limit_radps: Vector3::new(
                220f64.to_radians(),
                220f64.to_radians(),
                200f64.to_radians(),
            ),
        }
    }
}

/// Body-rate setpoint that turns `q` toward `q_sp`; `yaw_rate_ff_radps` is a rotation about the
/// NED down axis added on top (NaN or 0 for none).
pub fn rate_setpoint(
    q: &UnitQuaternion<f64>,
    q_sp: &UnitQuaternion<f64>,
    yaw_rate_ff_radps: f64,
    gains: &AttitudeGains,
) -> Vector3<f64> {
    let yaw_w = if gains.p.x > 0.0 {
        (gains.p.z / gains.p.x).clamp(0.0, 1.0)
    } else {
        0.0
    };
    let mut p = gains.p;
    if yaw_w > 1e-4 {
        // The mixing below scales the yaw error by yaw_w; dividing restores yaw_p as the gain.
        p.z /= yaw_w;
    }

    let e_z = q * Vector3::z();
    let e_z_d = q_sp * Vector3::z();
    // Reduced setpoint: the current attitude tilted so that its thrust axis matches the setpoint's.
    let qd_red = match UnitQuaternion::rotation_between(&e_z, &e_z_d) {
        Some(tilt) if tilt.i.abs() <= 1.0 - 1e-5 && tilt.j.abs() <= 1.0 - 1e-5 => tilt * q,
        _ => *q_sp,
    };
    let mut q_mix = (qd_red.inverse() * q_sp).into_inner();
    if q_mix.w < 0.0 {
        q_mix = -q_mix;
    }
    let w = q_mix.w.clamp(-1.0, 1.0);
    let z = q_mix.k.clamp(-1.0, 1.0);
    let yaw_part = UnitQuaternion::from_quaternion(Quaternion::new(
        (yaw_w * w.acos()).cos(),
        0.0,
        0.0,
        (yaw_w * z.asin()).sin(),
    ));
    let qd = qd_red * yaw_part;

    let mut qe = (q.inverse() * qd).into_inner();
    if qe.w < 0.0 {
        qe = -qe;
    }
    let eq = Vector3::new(qe.i, qe.j, qe.k) * 2.0;
    let mut rate_sp = eq.component_mul(&p);
    if yaw_rate_ff_radps.is_finite() {
        rate_sp += q.inverse() * Vector3::z() * yaw_rate_ff_radps;
    }
    for axis in 0..3 {
        let lim = gains.rate_limit_radps[axis];
        rate_sp[axis] = rate_sp[axis].clamp(-lim, lim);
    }
    rate_sp
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn no_error_no_rate() {
        let q = UnitQuaternion::from_euler_angles(0.1, -0.2, 1.0);
        let r = rate_setpoint(&q, &q, 0.0, &AttitudeGains::default());
        assert!(r.norm() < 1e-12, "{r}");
    }

    #[test]
    fn small_roll_error_gives_roll_rate_with_gain_p() {
        let q = UnitQuaternion::identity();
        let q_sp = UnitQuaternion::from_euler_angles(0.05, 0.0, 0.0);
        let r = rate_setpoint(&q, &q_sp, 0.0, &AttitudeGains::default());
        assert!((r.x - 6.5 * 0.05).abs() < 1e-3, "{r}");
        assert!(r.y.abs() < 1e-9 && r.z.abs() < 1e-9, "{r}");
    }

    #[test]
    fn pitch_and_yaw_errors_have_the_right_signs() {
        let q = UnitQuaternion::identity();
        let nose_up = UnitQuaternion::from_euler_angles(0.0, 0.1, 0.0);
        assert!(rate_setpoint(&q, &nose_up, 0.0, &AttitudeGains::default()).y > 0.0);
        let yaw_right = UnitQuaternion::from_euler_angles(0.0, 0.0, 0.1);
        let r = rate_setpoint(&q, &yaw_right, 0.0, &AttitudeGains::default());
        assert!((r.z - 2.8 * 0.1).abs() < 1e-3, "{r}");
    }

    #[test]
    fn rates_are_limited() {
        let q = UnitQuaternion::identity();
        let q_sp = UnitQuaternion::from_euler_angles(2.5, 0.0, 0.0);
        let g = AttitudeGains::default();
        let r = rate_setpoint(&q, &q_sp, 0.0, &g);
        assert!((r.x - g.rate_limit_radps.x).abs() < 1e-12, "{r}");
    }

    #[test]
    fn yaw_rate_feed_forward_is_about_ned_down() {
        let q = UnitQuaternion::identity();
        let r = rate_setpoint(&q, &q, 0.5, &AttitudeGains::default());
        assert!((r - Vector3::new(0.0, 0.0, 0.5)).norm() < 1e-12);
    }
}
