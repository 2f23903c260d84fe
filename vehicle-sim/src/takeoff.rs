//! PX4 v1.15's takeoff below the commander, in two pure pieces:
//!
//! - the navigator's takeoff item (`navigator/takeoff.cpp`, `Takeoff::set_takeoff_position`):
//!   the target altitude is MAV_CMD_NAV_TAKEOFF's param7 (AMSL) when it is finite, otherwise
//!   MIS_TAKEOFF_ALT above the *current* altitude ("Using default takeoff altitude: 2.5 m"); a
//!   target below the vehicle is raised to it ("Already higher than takeoff altitude"). The item
//!   counts as reached (`MissionBlock::position_achieved`, NAV_CMD_TAKEOFF on a rotary wing) once
//!   the altitude is above the target minus NAV_MC_ALT_RAD (half the takeoff height when that is
//!   smaller than NAV_MC_ALT_RAD), only altitude being checked, and never while landed;
//! - FlightTaskAuto's takeoff trajectory below MPC_LAND_ALT1 (10 m above home,
//!   `_updateTrajConstraints`): the vertical position of the smoothed trajectory is held at the
//!   vehicle's (`forceSetPosition`), so the climb is the trajectory's velocity: jerk-limited
//!   (MPC_JERK_AUTO) with the acceleration limited to MPC_TKO_SPEED / MPC_TKO_RAMP_T ("to emulate
//!   the motor ramp"), at most MPC_TKO_SPEED, braking to arrive at the target
//!   (`math::trajectory::computeMaxSpeedFromDistance`). FlightModeManager re-activates the task,
//!   which restarts it from rest, until the ramp-up begins ([`ClimbProfile`]);
//! - mc_pos_control's smooth takeoff (`mc_pos_control/Takeoff/Takeoff.cpp`, `TakeoffHandling`):
//!   disarmed → spool-up (COM_SPOOLUP_TIME after arming, motors at idle) → ready for takeoff
//!   (idle until the setpoint asks to go up) → ramp-up (the upward speed limit rises linearly over
//!   MPC_TKO_RAMP_T from −g / MPC_Z_VEL_P_ACC, which means zero thrust, to the climb speed) →
//!   flight (back to ready for takeoff when landed). Modes without position control (OFFBOARD
//!   with attitude or rate setpoints) skip straight to flight.
//!
//! Frames: NED, z positive down; altitudes AMSL are converted by the caller.

use crate::commander::{Notice, Severity};

/// PX4's CONSTANTS_ONE_G, used for the initial value of the takeoff ramp.
pub const PX4_ONE_G: f64 = 9.806_65;

/// FlightTask::_checkTakeoff: a position setpoint this far above the vehicle asks for takeoff, m.
pub const WANT_TAKEOFF_MIN_ALT_M: f64 = 0.2;

/// The takeoff parameters, PX4 names and v1.15 defaults.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TakeoffParams {
    /// MIS_TAKEOFF_ALT: default takeoff height above the current altitude, m.
    pub mis_takeoff_alt_m: f64,
    /// MPC_TKO_SPEED: climb speed of the takeoff, m/s.
    pub tko_speed_mps: f64,
    /// MPC_TKO_RAMP_T: ramp time of the upward speed limit, s (0 = no ramp).
    pub tko_ramp_t_s: f64,
    /// COM_SPOOLUP_TIME: motors at idle this long after arming, s.
    pub spoolup_time_s: f64,
    /// NAV_MC_ALT_RAD: altitude acceptance radius of the takeoff item, m.
    pub alt_acceptance_m: f64,
}

impl Default for TakeoffParams {
    fn default() -> Self {
        Self {
            mis_takeoff_alt_m: 2.5,
            tko_speed_mps: 1.5,
            tko_ramp_t_s: 3.0,
            spoolup_time_s: 1.0,
            alt_acceptance_m: 0.8,
        }
    }
}

/// MPC_LAND_ALT1: below this height above home the takeoff climbs on [`ClimbProfile`], m.
pub const TAKEOFF_PROFILE_BELOW_M: f64 = 10.0;
/// MPC_ACC_UP_MAX, m/s².
pub const ACC_UP_MAX_MPS2: f64 = 4.0;
/// MPC_JERK_AUTO, m/s³.
pub const JERK_AUTO_MPS3: f64 = 4.0;

/// `math::trajectory::computeMaxSpeedFromDistance`: the highest speed from which a jerk- and
/// acceleration-limited stop at `final_speed` still fits into `distance`.
pub fn max_speed_from_distance(jerk: f64, accel: f64, distance: f64, final_speed: f64) -> f64 {
    let b = 4.0 * accel * accel / jerk;
    let c = -2.0 * accel * distance - final_speed * final_speed;
    let max_speed = 0.5 * (-b + (b * b - 4.0 * c).max(0.0).sqrt());
    max_speed.max(final_speed)
}

/// The climb speed of the takeoff trajectory (upward positive), jerk-limited toward the speed
/// that still stops at the target.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct ClimbProfile {
    v_mps: f64,
    a_mps2: f64,
}

impl ClimbProfile {
    /// Back to rest (FlightTask::reActivate while the takeoff has not begun).
    pub fn reset(&mut self) {
        *self = Self::default();
    }

    pub fn speed_mps(&self) -> f64 {
        self.v_mps
    }

    /// One step; `distance_m` is what is left to climb. Returns the climb speed.
    pub fn update(
        &mut self,
        dt_s: f64,
        distance_m: f64,
        params: &TakeoffParams,
        max_up_mps: f64,
    ) -> f64 {
        let v_max = params.tko_speed_mps.min(max_up_mps);
        let a_max = ACC_UP_MAX_MPS2.min(params.tko_speed_mps / params.tko_ramp_t_s);
        let j = JERK_AUTO_MPS3;
        let v_des = v_max.min(max_speed_from_distance(j, a_max, distance_m.max(0.0), 0.0));
        let dv = v_des - self.v_mps;
        // The acceleration that can still be taken back to zero (at the jerk limit) by the time
        // the speed arrives.
        let a_target = dv.signum() * a_max.min((2.0 * j * dv.abs()).sqrt());
        self.a_mps2 += (a_target - self.a_mps2).clamp(-j * dt_s, j * dt_s);
        self.v_mps += self.a_mps2 * dt_s;
        self.v_mps
    }
}

/// What a MAV_CMD_NAV_TAKEOFF asked for (PX4's takeoff triplet, kept until a takeoff uses it).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TakeoffRequest {
    /// The target as a NED z of the common frame (param7 AMSL converted); `None` = param7 NaN.
    pub z_ned_m: Option<f64>,
}

/// The takeoff target z (NED) for a vehicle at `current_z_m`, and the texts PX4 sends with it.
pub fn target_z(
    current_z_m: f64,
    requested_z_m: Option<f64>,
    params: &TakeoffParams,
    notices: &mut Vec<Notice>,
) -> f64 {
    let mut z = match requested_z_m.filter(|z| z.is_finite()) {
        Some(z) => z,
        None => {
            notices.push(Notice {
                severity: Severity::Info,
                text: format!(
                    "Using default takeoff altitude: {:.1} m",
                    params.mis_takeoff_alt_m
                )
                .into(),
            });
            current_z_m - params.mis_takeoff_alt_m
        }
    };
    if z > current_z_m {
        z = current_z_m;
        notices.push(Notice {
            severity: Severity::Critical,
            text: "Already higher than takeoff altitude".into(),
        });
    }
    z
}

/// Whether the takeoff item is reached: altitude above target − acceptance, not landed.
pub fn reached(
    current_z_m: f64,
    target_z_m: f64,
    home_z_m: f64,
    landed: bool,
    params: &TakeoffParams,
) -> bool {
    if landed {
        return false;
    }
    let takeoff_height = home_z_m - target_z_m;
    let mut acceptance = params.alt_acceptance_m;
    if takeoff_height > 0.0 && takeoff_height < acceptance {
        acceptance = takeoff_height / 2.0;
    }
    -current_z_m > -target_z_m - acceptance
}

/// mc_pos_control's takeoff states, in PX4's order.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum TakeoffState {
    Disarmed,
    Spoolup,
    ReadyForTakeoff,
    Rampup,
    Flight,
}

/// PX4's `TakeoffHandling`.
#[derive(Debug, Clone)]
pub struct TakeoffHandling {
    state: TakeoffState,
    armed_since_s: Option<f64>,
    ramp_progress: f64,
}

impl TakeoffHandling {
    /// Starts in flight for a vehicle that starts armed in the air, disarmed otherwise.
    pub fn new(flying: bool) -> Self {
        Self {
            state: if flying {
                TakeoffState::Flight
            } else {
                TakeoffState::Disarmed
            },
            armed_since_s: None,
            ramp_progress: 0.0,
        }
    }

    pub fn state(&self) -> TakeoffState {
        self.state
    }

    /// `updateTakeoffState`: `want_takeoff` is the setpoint asking to go up; `skip_takeoff`
    /// is a mode without position control.
    pub fn update_state(
        &mut self,
        t_s: f64,
        armed: bool,
        landed: bool,
        want_takeoff: bool,
        skip_takeoff: bool,
        spoolup_time_s: f64,
    ) {
        // PX4's spool-up hysteresis: true once armed for COM_SPOOLUP_TIME.
        if armed {
            self.armed_since_s.get_or_insert(t_s);
        } else {
            self.armed_since_s = None;
        }
        let spooled_up = self
            .armed_since_s
            .is_some_and(|since| t_s - since >= spoolup_time_s);
        // The cases fall through as in PX4's switch.
        if self.state == TakeoffState::Disarmed && armed {
            self.state = TakeoffState::Spoolup;
        }
        if self.state == TakeoffState::Spoolup && spooled_up {
            self.state = TakeoffState::ReadyForTakeoff;
        }
        if self.state == TakeoffState::ReadyForTakeoff && want_takeoff {
            self.state = TakeoffState::Rampup;
            self.ramp_progress = 0.0;
        }
        if self.state == TakeoffState::Rampup && self.ramp_progress >= 1.0 {
            self.state = TakeoffState::Flight;
        }
        if self.state == TakeoffState::Flight && landed {
            self.state = TakeoffState::ReadyForTakeoff;
        }
        if armed && skip_takeoff {
            self.state = TakeoffState::Flight;
        }
        if !armed {
            self.state = TakeoffState::Disarmed;
        }
    }

    /// `updateRamp`: the upward speed limit for this step, m/s (negative = a descent is
    /// demanded, which on the ground is zero thrust). `ramp_vz_init_mps` is
    /// `-g / MPC_Z_VEL_P_ACC`.
    pub fn update_ramp(
        &mut self,
        dt_s: f64,
        desired_up_mps: f64,
        ramp_time_s: f64,
        ramp_vz_init_mps: f64,
    ) -> f64 {
        match self.state {
            TakeoffState::Disarmed | TakeoffState::Spoolup | TakeoffState::ReadyForTakeoff => {
                ramp_vz_init_mps
            }
            TakeoffState::Rampup => {
                if ramp_time_s > dt_s {
                    self.ramp_progress += dt_s / ramp_time_s;
                } else {
                    self.ramp_progress = 1.0;
                }
                if self.ramp_progress < 1.0 {
                    ramp_vz_init_mps + self.ramp_progress * (desired_up_mps - ramp_vz_init_mps)
                } else {
                    desired_up_mps
                }
            }
            TakeoffState::Flight => desired_up_mps,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nan_altitude_is_mis_takeoff_alt_above_the_current_altitude_with_px4_s_text() {
        let mut n = Vec::new();
        let z = target_z(-0.0, None, &TakeoffParams::default(), &mut n);
        assert_eq!(z, -2.5);
        assert_eq!(n.len(), 1);
        assert_eq!(n[0].text, "Using default takeoff altitude: 2.5 m");
        let mut n = Vec::new();
        assert_eq!(
            target_z(-10.0, Some(f64::NAN), &TakeoffParams::default(), &mut n),
            -12.5
        );
    }

    #[test]
    fn a_requested_altitude_below_the_vehicle_is_raised_to_it() {
        let mut n = Vec::new();
        assert_eq!(
            target_z(-3.0, Some(-8.0), &TakeoffParams::default(), &mut n),
            -8.0
        );
        assert!(n.is_empty(), "{n:?}");
        assert_eq!(
            target_z(-3.0, Some(-1.0), &TakeoffParams::default(), &mut n),
            -3.0
        );
        assert_eq!(n[0].text, "Already higher than takeoff altitude");
        assert_eq!(n[0].severity, Severity::Critical);
    }

    #[test]
    fn reached_within_nav_mc_alt_rad_or_half_a_low_takeoff_never_landed() {
        let p = TakeoffParams::default();
        assert!(!reached(-1.69, -2.5, 0.0, false, &p));
        assert!(reached(-1.71, -2.5, 0.0, false, &p), "2.5 - 0.8 m");
        assert!(!reached(-3.0, -2.5, 0.0, true, &p), "landed");
        // A 1 m takeoff is still 1 m above NAV_MC_ALT_RAD: 0.2 m is enough.
        assert!(reached(-0.21, -1.0, 0.0, false, &p));
        // A 0.6 m takeoff: half of it.
        assert!(!reached(-0.29, -0.6, 0.0, false, &p));
        assert!(reached(-0.31, -0.6, 0.0, false, &p));
    }

    #[test]
    fn state_machine_spools_up_waits_ramps_and_flies() {
        let mut h = TakeoffHandling::new(false);
        let dt = 0.004;
        let vz0 = -PX4_ONE_G / 4.0;
        h.update_state(0.0, true, true, true, false, 1.0);
        assert_eq!(h.state(), TakeoffState::Spoolup);
        assert_eq!(h.update_ramp(dt, 1.5, 3.0, vz0), vz0);
        h.update_state(0.99, true, true, true, false, 1.0);
        assert_eq!(h.state(), TakeoffState::Spoolup);
        h.update_state(1.0, true, true, false, false, 1.0);
        assert_eq!(
            h.state(),
            TakeoffState::ReadyForTakeoff,
            "no takeoff wanted"
        );
        h.update_state(1.1, true, true, true, false, 1.0);
        assert_eq!(h.state(), TakeoffState::Rampup);
        let mut t = 1.1;
        let mut limits = Vec::new();
        while h.state() == TakeoffState::Rampup {
            limits.push(h.update_ramp(dt, 1.5, 3.0, vz0));
            t += dt;
            h.update_state(t, true, false, true, false, 1.0);
        }
        assert!(
            (t - 1.1 - 3.0).abs() < 2.0 * dt,
            "ramp of 3 s, ended at {t}"
        );
        assert!((limits[0] - vz0).abs() < 0.01 && (limits.last().unwrap() - 1.5).abs() < 0.01);
        assert!(limits.windows(2).all(|w| w[1] > w[0]));
        assert_eq!(h.state(), TakeoffState::Flight);
        h.update_state(t, true, true, true, false, 1.0);
        assert_eq!(h.state(), TakeoffState::ReadyForTakeoff, "landed again");
        h.update_state(t, false, true, true, false, 1.0);
        assert_eq!(h.state(), TakeoffState::Disarmed);
    }

    #[test]
    fn max_speed_from_distance_matches_px4_s_formula() {
        // b = 4 a²/j = 0.25, c = -2 a d = -2.5: v = (-0.25 + sqrt(0.0625 + 10)) / 2.
        let v = max_speed_from_distance(4.0, 0.5, 2.5, 0.0);
        assert!((v - 1.4610).abs() < 1e-3, "{v}");
        assert_eq!(max_speed_from_distance(4.0, 0.5, 0.0, 0.0), 0.0);
    }

    #[test]
    fn the_climb_profile_accelerates_at_tko_speed_over_ramp_time_and_brakes_to_stop() {
        let p = TakeoffParams::default();
        let mut c = ClimbProfile::default();
        let dt = 0.004;
        let (mut z, mut t, mut v_peak) = (0.0, 0.0, 0.0f64);
        // 20 m to go: the speed reaches MPC_TKO_SPEED at about 0.5 m/s².
        while c.speed_mps() < 1.49 {
            c.update(dt, 20.0 - z, &p, 3.0);
            z += c.speed_mps() * dt;
            t += dt;
        }
        assert!((3.0..3.7).contains(&t), "1.5 m/s after {t} s");
        while t < 60.0 {
            let v = c.update(dt, 20.0 - z, &p, 3.0);
            v_peak = v_peak.max(v);
            z += v * dt;
            t += dt;
        }
        assert!(v_peak <= 1.505, "{v_peak}");
        assert!((z - 20.0).abs() < 0.1, "stopped at {z}");
    }

    #[test]
    fn modes_without_position_control_skip_the_takeoff() {
        let mut h = TakeoffHandling::new(false);
        h.update_state(0.0, true, true, false, true, 1.0);
        assert_eq!(h.state(), TakeoffState::Flight);
        assert!(TakeoffHandling::new(true).state() == TakeoffState::Flight);
    }
}
