//! The vehicle's state machine, after PX4's `commander`: arming, flight modes, the offboard proof
//! of life, the offboard-loss failsafe (hold, then land) and the disarm after landing.
//!
//! Takeoff follows PX4 v1.15: MAV_CMD_NAV_TAKEOFF is a mode change to AUTO.TAKEOFF and nothing
//! else (`Commander.cpp`, `VEHICLE_CMD_NAV_TAKEOFF` → `_user_mode_intention.change(AUTO_TAKEOFF)`),
//! accepted while disarmed too (`UserModeIntention::change`: "Always allow mode change while
//! disarmed"); the climb starts once armed, and when the navigator reports the takeoff item
//! reached the commander switches to AUTO.LOITER (`Commander::checkForMissionUpdate`, COM_TAKEOFF_ACT
//! = 0). "Takeoff detected" / "Landing detected" are sent on the land detector's transitions while
//! armed (`Commander::landDetectorUpdate`).
//!
//! Offboard follows PX4 v1.15's commander (`HealthAndArmingChecks/checks/offboardCheck.cpp`): the
//! offboard signal is present while `now < t_last_setpoint + COM_OF_LOSS_T`, so a single valid
//! setpoint makes OFFBOARD available for COM_OF_LOSS_T; there is no minimum stream length.
//!
//! Pure and free of MAVLink types: requests come in as method calls with the current time, and
//! each answer is a [`Verdict`] — a MAV_RESULT value plus, on refusal, the STATUSTEXT PX4 would
//! send. Time-driven changes come out of [`Commander::update`] as [`Notice`]s.

use std::borrow::Cow;

/// MAV_RESULT values this state machine answers with.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CmdResult {
    Accepted = 0,
    TemporarilyRejected = 1,
    Denied = 2,
    Unsupported = 3,
    Failed = 4,
}

/// MAV_SEVERITY of a notice.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Severity {
    Critical = 2,
    Warning = 4,
    Info = 6,
}

/// A text for the operator (a STATUSTEXT on the wire).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Notice {
    pub severity: Severity,
    pub text: Cow<'static, str>,
}

impl Notice {
    fn critical(text: impl Into<Cow<'static, str>>) -> Self {
        Self {
            severity: Severity::Critical,
            text: text.into(),
        }
    }
    fn info(text: impl Into<Cow<'static, str>>) -> Self {
        Self {
            severity: Severity::Info,
            text: text.into(),
        }
    }
}

/// The answer to a request.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Verdict {
    pub result: CmdResult,
    pub notice: Option<Notice>,
}

impl Verdict {
    fn accepted() -> Self {
        Self {
            result: CmdResult::Accepted,
            notice: None,
        }
    }
    fn rejected(text: impl Into<Cow<'static, str>>) -> Self {
        Self {
            result: CmdResult::TemporarilyRejected,
            notice: Some(Notice::critical(text)),
        }
    }
}

/// PX4 main modes (HEARTBEAT custom_mode bits 16-23).
pub mod px4_main {
    pub const MANUAL: u8 = 1;
    pub const ALTCTL: u8 = 2;
    pub const POSCTL: u8 = 3;
    pub const AUTO: u8 = 4;
    pub const ACRO: u8 = 5;
    pub const OFFBOARD: u8 = 6;
    pub const STABILIZED: u8 = 7;
}

/// PX4 AUTO sub modes (HEARTBEAT custom_mode bits 24-31).
pub mod px4_auto_sub {
    pub const READY: u8 = 1;
    pub const TAKEOFF: u8 = 2;
    pub const LOITER: u8 = 3;
    pub const MISSION: u8 = 4;
    pub const RTL: u8 = 5;
    pub const LAND: u8 = 6;
}

/// The flight modes this simulator flies.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FlightMode {
    /// AUTO.LOITER: level hover at the position held on entry.
    Hold,
    /// AUTO.TAKEOFF: climb over the takeoff position to the takeoff altitude, then Hold.
    Takeoff,
    /// AUTO.LAND: descend at MPC_LAND_SPEED over the position held on entry.
    Land,
    /// OFFBOARD: fly the SET_ATTITUDE_TARGET setpoints.
    Offboard,
}

impl FlightMode {
    /// (main, sub) as PX4 encodes them.
    pub fn px4_modes(self) -> (u8, u8) {
        match self {
            FlightMode::Hold => (px4_main::AUTO, px4_auto_sub::LOITER),
            FlightMode::Takeoff => (px4_main::AUTO, px4_auto_sub::TAKEOFF),
            FlightMode::Land => (px4_main::AUTO, px4_auto_sub::LAND),
            FlightMode::Offboard => (px4_main::OFFBOARD, 0),
        }
    }

    /// HEARTBEAT custom_mode: main mode in bits 16-23, sub mode in bits 24-31.
    pub fn custom_mode(self) -> u32 {
        let (main, sub) = self.px4_modes();
        (u32::from(main) << 16) | (u32::from(sub) << 24)
    }

    pub fn name(self) -> &'static str {
        match self {
            FlightMode::Hold => "Hold",
            FlightMode::Takeoff => "Takeoff",
            FlightMode::Land => "Land",
            FlightMode::Offboard => "Offboard",
        }
    }
}

/// PX4's name for a (main, sub) pair, for refusal texts.
fn px4_mode_name(main: u8, sub: u8) -> &'static str {
    match (main, sub) {
        (px4_main::MANUAL, _) => "Manual",
        (px4_main::ALTCTL, _) => "Altitude",
        (px4_main::POSCTL, _) => "Position",
        (px4_main::ACRO, _) => "Acro",
        (px4_main::STABILIZED, _) => "Stabilized",
        (px4_main::AUTO, px4_auto_sub::RTL) => "Return",
        (px4_main::AUTO, 0) | (px4_main::AUTO, px4_auto_sub::MISSION) => "Mission",
        (px4_main::AUTO, 7) => "Follow Me",
        (px4_main::AUTO, 8) => "Precision Land",
        _ => "this mode",
    }
}

/// Timing parameters the commander uses (PX4 names).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CommanderParams {
    /// COM_OF_LOSS_T: setpoint silence that counts as offboard loss, s.
    pub of_loss_t_s: f64,
    /// SIM_OBL_HOLD_T: hold time after offboard loss before landing, s; negative = hold forever.
    pub obl_hold_t_s: f64,
    /// COM_DISARM_LAND: landed time before auto-disarm after a flight, s; ≤ 0 = never.
    pub disarm_land_s: f64,
    /// COM_DISARM_PRFLT: armed-on-the-ground time before auto-disarm without takeoff, s; ≤ 0 = never.
    pub disarm_preflight_s: f64,
}

impl Default for CommanderParams {
    fn default() -> Self {
        Self {
            of_loss_t_s: 1.0,
            obl_hold_t_s: 5.0,
            disarm_land_s: 2.0,
            disarm_preflight_s: 10.0,
        }
    }
}

/// The state machine of one vehicle.
#[derive(Debug, Clone)]
pub struct Commander {
    pub params: CommanderParams,
    armed: bool,
    mode: FlightMode,
    ready: bool,
    last_setpoint_s: Option<f64>,
    /// Set while the offboard-loss failsafe is in its hold stage.
    failsafe_since_s: Option<f64>,
    took_off: bool,
    landed_since_s: Option<f64>,
    /// The land detector's verdict at the last update (PX4's `was_landed`).
    was_landed: bool,
}

impl Commander {
    pub fn new(params: CommanderParams, mode: FlightMode, armed: bool) -> Self {
        Self {
            params,
            armed,
            mode,
            ready: false,
            last_setpoint_s: None,
            failsafe_since_s: None,
            took_off: armed,
            landed_since_s: None,
            was_landed: !armed,
        }
    }

    pub fn armed(&self) -> bool {
        self.armed
    }

    pub fn mode(&self) -> FlightMode {
        self.mode
    }

    pub fn ready(&self) -> bool {
        self.ready
    }

    /// True while the offboard-loss failsafe owns the mode.
    pub fn in_failsafe(&self) -> bool {
        self.failsafe_since_s.is_some()
    }

    /// The estimator has aligned: arming and mode changes are allowed from now on.
    pub fn set_ready(&mut self) {
        self.ready = true;
    }

    /// A valid offboard setpoint arrived at `t_s`.
    pub fn on_setpoint(&mut self, t_s: f64) {
        self.last_setpoint_s = Some(t_s);
    }

    /// PX4's offboard signal: a valid setpoint arrived less than COM_OF_LOSS_T ago.
    pub fn offboard_available(&self, t_s: f64) -> bool {
        self.last_setpoint_s
            .is_some_and(|last| t_s < last + self.params.of_loss_t_s)
    }

    /// Armed in OFFBOARD at once, as if an arm and an offboard switch had just been accepted
    /// (for in-process tests that skip the command handshake). Readiness is not checked; the
    /// offboard signal is: without a setpoint within COM_OF_LOSS_T the vehicle would fail safe
    /// at its next update, so that is refused.
    pub fn force_arm_offboard(&mut self, t_s: f64) -> Result<(), &'static str> {
        if !self.offboard_available(t_s) {
            return Err("no offboard setpoint within COM_OF_LOSS_T");
        }
        if !self.armed {
            self.armed = true;
            self.took_off = false;
            self.landed_since_s = None;
        }
        self.mode = FlightMode::Offboard;
        self.failsafe_since_s = None;
        Ok(())
    }

    /// Whether an arm request would pass the checks now (PX4's `can_arm` for the current mode,
    /// which its SYS_STATUS reports as MAV_SYS_STATUS_PREARM_CHECK health).
    pub fn can_arm(&self, t_s: f64) -> bool {
        self.ready && (self.mode != FlightMode::Offboard || self.offboard_available(t_s))
    }

    /// MAV_CMD_COMPONENT_ARM_DISARM with param1 = 1.
    pub fn request_arm(&mut self, t_s: f64) -> Verdict {
        if self.armed {
            return Verdict::accepted();
        }
        if !self.ready {
            return Verdict::rejected("Arming denied: estimator not ready");
        }
        if self.mode == FlightMode::Offboard && !self.offboard_available(t_s) {
            return Verdict::rejected("Arming denied: no offboard signal");
        }
        self.armed = true;
        self.took_off = false;
        self.landed_since_s = None;
        Verdict::accepted()
    }

    /// MAV_CMD_COMPONENT_ARM_DISARM with param1 = 0; `forced` is param2 = 21196.
    pub fn request_disarm(&mut self, in_air: bool, forced: bool) -> Verdict {
        if !self.armed {
            return Verdict::accepted();
        }
        if in_air && !forced {
            return Verdict::rejected("Disarming denied: not landed");
        }
        self.disarm();
        Verdict::accepted()
    }

    /// MAV_CMD_DO_SET_MODE with custom (main, sub) modes.
    pub fn request_px4_mode(&mut self, main: u8, sub: u8, t_s: f64) -> Verdict {
        let mode = match (main, sub) {
            (px4_main::OFFBOARD, _) => FlightMode::Offboard,
            (px4_main::AUTO, px4_auto_sub::LOITER) => FlightMode::Hold,
            (px4_main::AUTO, px4_auto_sub::LAND) => FlightMode::Land,
            (px4_main::AUTO, px4_auto_sub::TAKEOFF) => FlightMode::Takeoff,
            (px4_main::AUTO, s) if !matches!(s, 0 | 4 | 5 | 7 | 8) => {
                return Verdict::rejected("Unsupported auto mode");
            }
            _ => {
                return Verdict::rejected(format!(
                    "Switching to {} is currently not available",
                    px4_mode_name(main, sub)
                ));
            }
        };
        self.request_mode(mode, t_s)
    }

    /// A switch to one of the flown modes (also NAV_LAND and NAV_TAKEOFF, which PX4's commander
    /// handles as nothing but a mode change). Allowed armed or disarmed, as in PX4 v1.15.
    pub fn request_mode(&mut self, mode: FlightMode, t_s: f64) -> Verdict {
        if !self.ready || (mode == FlightMode::Offboard && !self.offboard_available(t_s)) {
            return Verdict::rejected(format!(
                "Switching to {} is currently not available",
                mode.name()
            ));
        }
        self.mode = mode;
        self.failsafe_since_s = None;
        Verdict::accepted()
    }

    /// The navigator reports the takeoff item reached: PX4's commander switches AUTO.TAKEOFF to
    /// AUTO.LOITER when armed and not landed (`checkForMissionUpdate`, COM_TAKEOFF_ACT = 0).
    /// Returns whether it switched.
    pub fn on_takeoff_complete(&mut self, landed: bool) -> bool {
        if self.armed && !landed && self.mode == FlightMode::Takeoff {
            self.mode = FlightMode::Hold;
            self.failsafe_since_s = None;
            return true;
        }
        false
    }

    /// Time-driven transitions: offboard loss, failsafe hold → land, takeoff and landing
    /// detection, disarm after landing or without takeoff. `landed` is the land detector's
    /// verdict at `t_s`; `taking_off` says a takeoff climb has been commanded (the takeoff ramp
    /// is running), which holds the auto-disarm off while the motors spin up.
    pub fn update(&mut self, t_s: f64, landed: bool, taking_off: bool, notices: &mut Vec<Notice>) {
        if self.mode == FlightMode::Offboard && !self.offboard_available(t_s) {
            self.mode = FlightMode::Hold;
            if self.armed {
                self.failsafe_since_s = Some(t_s);
                notices.push(Notice::critical("Failsafe: offboard control lost, holding"));
            } else {
                notices.push(Notice::info("Offboard control lost"));
            }
        }
        if let Some(since) = self.failsafe_since_s {
            let hold = self.params.obl_hold_t_s;
            if self.mode == FlightMode::Hold && hold >= 0.0 && t_s - since >= hold {
                self.mode = FlightMode::Land;
                self.failsafe_since_s = None;
                notices.push(Notice::critical("Failsafe: landing"));
            }
        }

        let was_landed = std::mem::replace(&mut self.was_landed, landed);
        if !self.armed {
            self.landed_since_s = None;
            return;
        }
        if was_landed && !landed {
            notices.push(Notice::info("Takeoff detected"));
        } else if !was_landed && landed {
            notices.push(Notice::info("Landing detected"));
        }
        if !landed {
            self.took_off = true;
            self.landed_since_s = None;
            return;
        }
        if taking_off {
            // Deliberately stricter than PX4 v1.15, whose COM_DISARM_PRFLT timer runs from
            // arming until "Takeoff detected": a takeoff that has started never auto-disarms.
            self.landed_since_s = None;
            return;
        }
        let since = *self.landed_since_s.get_or_insert(t_s);
        let limit = if self.took_off {
            self.params.disarm_land_s
        } else {
            self.params.disarm_preflight_s
        };
        if limit > 0.0 && t_s - since >= limit {
            self.disarm();
            notices.push(Notice::info(if self.took_off {
                "Disarmed after landing"
            } else {
                "Disarmed: no takeoff"
            }));
        }
    }

    fn disarm(&mut self) {
        self.armed = false;
        self.failsafe_since_s = None;
        self.landed_since_s = None;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ready_commander() -> Commander {
        let mut c = Commander::new(CommanderParams::default(), FlightMode::Hold, false);
        c.set_ready();
        c
    }

    fn stream(c: &mut Commander, from_s: f64, to_s: f64) {
        let mut t = from_s;
        while t <= to_s + 1e-9 {
            c.on_setpoint(t);
            t += 0.05;
        }
    }

    #[test]
    fn custom_mode_encoding_matches_px4() {
        assert_eq!(FlightMode::Offboard.custom_mode(), 0x0006_0000);
        assert_eq!(FlightMode::Hold.custom_mode(), 0x0304_0000);
        assert_eq!(FlightMode::Land.custom_mode(), 0x0604_0000);
        assert_eq!(FlightMode::Takeoff.custom_mode(), 0x0204_0000);
    }

    #[test]
    fn takeoff_is_a_mode_change_accepted_disarmed_as_in_px4_v1_15() {
        // Before the estimator is ready no mode change is (this simulator's readiness rule).
        let mut c = Commander::new(CommanderParams::default(), FlightMode::Hold, false);
        let v = c.request_mode(FlightMode::Takeoff, 0.0);
        assert_eq!(v.result, CmdResult::TemporarilyRejected);
        assert_eq!(
            v.notice.unwrap().text,
            "Switching to Takeoff is currently not available"
        );
        c.set_ready();
        // Disarmed: accepted (UserModeIntention: "Always allow mode change while disarmed");
        // the vehicle waits in Takeoff until armed.
        assert_eq!(
            c.request_mode(FlightMode::Takeoff, 0.0).result,
            CmdResult::Accepted
        );
        assert!(!c.armed() && c.mode() == FlightMode::Takeoff);
        assert!(c.can_arm(0.0), "Takeoff does not prevent arming");
        assert_eq!(c.request_arm(0.1).result, CmdResult::Accepted);
        // DO_SET_MODE AUTO.TAKEOFF is the same mode.
        let mut d = ready_commander();
        assert_eq!(d.request_px4_mode(4, 2, 0.0).result, CmdResult::Accepted);
        assert_eq!(d.mode(), FlightMode::Takeoff);
    }

    #[test]
    fn a_finished_takeoff_switches_to_hold_only_armed_and_in_the_air() {
        let mut c = ready_commander();
        c.request_mode(FlightMode::Takeoff, 0.0);
        assert!(!c.on_takeoff_complete(false), "disarmed");
        c.request_arm(0.0);
        assert!(!c.on_takeoff_complete(true), "landed");
        assert_eq!(c.mode(), FlightMode::Takeoff);
        assert!(c.on_takeoff_complete(false));
        assert_eq!(c.mode(), FlightMode::Hold);
        assert!(!c.on_takeoff_complete(false), "only from Takeoff");
    }

    #[test]
    fn takeoff_and_landing_detection_are_reported_while_armed() {
        let mut c = ready_commander();
        let mut n = Vec::new();
        c.update(0.0, true, false, &mut n);
        c.update(0.1, false, false, &mut n);
        assert!(n.is_empty(), "disarmed: no texts");
        c.update(0.2, true, false, &mut n);
        c.request_arm(0.3);
        c.update(0.4, true, false, &mut n);
        c.update(0.5, false, false, &mut n);
        c.update(0.6, false, false, &mut n);
        c.update(5.0, true, false, &mut n);
        let texts: Vec<&str> = n.iter().map(|n| n.text.as_ref()).collect();
        assert_eq!(texts, ["Takeoff detected", "Landing detected"]);
        assert!(n.iter().all(|n| n.severity == Severity::Info));
    }

    #[test]
    fn a_started_takeoff_holds_com_disarm_prflt_off() {
        let mut c = ready_commander();
        c.request_arm(0.0);
        c.request_mode(FlightMode::Takeoff, 9.5);
        let mut n = Vec::new();
        c.update(0.0, true, false, &mut n);
        c.update(9.5, true, false, &mut n);
        // The takeoff ramp runs (taking_off) but the throttle is still below the land
        // detector's minimum: still landed, and not disarmed.
        c.update(10.0, true, true, &mut n);
        c.update(10.5, true, true, &mut n);
        assert!(c.armed(), "{n:?}");
        c.update(10.6, false, true, &mut n);
        assert!(c.armed());
        // The ramp stopping on the ground (the vehicle never left): COM_DISARM_LAND after that.
        c.update(11.0, true, false, &mut n);
        c.update(12.9, true, false, &mut n);
        assert!(c.armed());
        c.update(13.0, true, false, &mut n);
        assert!(!c.armed());
    }

    #[test]
    fn arming_waits_for_readiness() {
        let mut c = Commander::new(CommanderParams::default(), FlightMode::Hold, false);
        let v = c.request_arm(0.0);
        assert_eq!(v.result, CmdResult::TemporarilyRejected);
        assert!(v.notice.unwrap().text.contains("Arming denied"));
        c.set_ready();
        assert_eq!(c.request_arm(0.0).result, CmdResult::Accepted);
        assert!(c.armed());
    }

    #[test]
    fn one_setpoint_makes_offboard_available_for_com_of_loss_t_as_in_px4() {
        let mut c = ready_commander();
        let v = c.request_px4_mode(6, 0, 0.0);
        assert_eq!(v.result, CmdResult::TemporarilyRejected);
        assert!(v.notice.unwrap().text.contains("Offboard"));
        c.on_setpoint(0.30);
        assert!(c.offboard_available(0.30), "at once, no stream needed");
        assert!(c.offboard_available(1.29));
        assert!(
            !c.offboard_available(1.30),
            "now < t_sp + COM_OF_LOSS_T, strictly"
        );
        assert_eq!(c.request_px4_mode(6, 0, 0.31).result, CmdResult::Accepted);
        assert_eq!(c.mode(), FlightMode::Offboard);
    }

    #[test]
    fn a_setpoint_older_than_com_of_loss_t_is_no_offboard_signal() {
        let mut c = ready_commander();
        c.params.of_loss_t_s = 0.5;
        stream(&mut c, 0.0, 1.5);
        assert!(c.offboard_available(1.99));
        assert!(!c.offboard_available(2.01));
        assert_eq!(
            c.request_px4_mode(6, 0, 2.2).result,
            CmdResult::TemporarilyRejected
        );
        c.on_setpoint(2.3);
        assert_eq!(c.request_px4_mode(6, 0, 2.3).result, CmdResult::Accepted);
    }

    #[test]
    fn can_arm_follows_readiness_and_in_offboard_the_offboard_signal() {
        let mut c = Commander::new(CommanderParams::default(), FlightMode::Hold, false);
        assert!(!c.can_arm(0.0), "estimator not ready");
        c.set_ready();
        assert!(c.can_arm(0.0));
        c.on_setpoint(1.0);
        assert_eq!(c.request_px4_mode(6, 0, 1.0).result, CmdResult::Accepted);
        assert!(c.can_arm(1.5));
        assert!(!c.can_arm(2.5), "offboard without a signal cannot arm");
        assert_eq!(c.request_arm(2.5).result, CmdResult::TemporarilyRejected);
    }

    #[test]
    fn forced_offboard_arming_needs_a_recent_setpoint() {
        let mut c = Commander::new(CommanderParams::default(), FlightMode::Hold, false);
        assert!(c.force_arm_offboard(0.0).is_err());
        c.on_setpoint(0.0);
        c.force_arm_offboard(0.1).unwrap();
        assert!(c.armed() && c.mode() == FlightMode::Offboard);
        let mut notices = Vec::new();
        c.update(0.5, false, false, &mut notices);
        assert_eq!(c.mode(), FlightMode::Offboard);
        c.update(1.0, false, false, &mut notices);
        assert_eq!(c.mode(), FlightMode::Hold, "loss after COM_OF_LOSS_T");
    }

    #[test]
    fn disarm_in_air_needs_force() {
        let mut c = ready_commander();
        c.request_arm(0.0);
        let v = c.request_disarm(true, false);
        assert_eq!(v.result, CmdResult::TemporarilyRejected);
        assert!(c.armed());
        assert_eq!(c.request_disarm(true, true).result, CmdResult::Accepted);
        assert!(!c.armed());
    }

    #[test]
    fn offboard_loss_holds_then_lands_then_disarms() {
        let mut c = ready_commander();
        stream(&mut c, 0.0, 1.2);
        c.request_px4_mode(6, 0, 1.2);
        c.request_arm(1.2);
        let mut notices = Vec::new();
        c.update(1.5, false, false, &mut notices);
        assert_eq!(c.mode(), FlightMode::Offboard);
        c.update(2.3, false, false, &mut notices);
        assert_eq!(c.mode(), FlightMode::Hold);
        assert!(c.in_failsafe());
        c.update(2.3 + 4.9, false, false, &mut notices);
        assert_eq!(c.mode(), FlightMode::Hold);
        c.update(2.3 + 5.0, false, false, &mut notices);
        assert_eq!(c.mode(), FlightMode::Land);
        c.update(10.0, true, false, &mut notices);
        assert!(c.armed());
        c.update(12.0, true, false, &mut notices);
        assert!(!c.armed());
        let texts: Vec<&str> = notices.iter().map(|n| n.text.as_ref()).collect();
        assert_eq!(
            texts,
            [
                "Takeoff detected",
                "Failsafe: offboard control lost, holding",
                "Failsafe: landing",
                "Landing detected",
                "Disarmed after landing"
            ]
        );
    }

    #[test]
    fn a_user_mode_change_ends_the_failsafe() {
        let mut c = ready_commander();
        stream(&mut c, 0.0, 1.2);
        c.request_px4_mode(6, 0, 1.2);
        c.request_arm(1.2);
        c.update(3.0, false, false, &mut Vec::new());
        assert!(c.in_failsafe());
        assert_eq!(c.request_px4_mode(4, 3, 3.1).result, CmdResult::Accepted);
        assert!(!c.in_failsafe());
        c.update(20.0, false, false, &mut Vec::new());
        assert_eq!(c.mode(), FlightMode::Hold);
    }

    #[test]
    fn unflown_modes_are_refused_with_px4_texts() {
        let mut c = ready_commander();
        let v = c.request_px4_mode(3, 0, 0.0);
        assert_eq!(v.result, CmdResult::TemporarilyRejected);
        assert_eq!(
            v.notice.unwrap().text,
            "Switching to Position is currently not available"
        );
        assert_eq!(
            c.request_px4_mode(4, 9, 0.0).notice.unwrap().text,
            "Unsupported auto mode"
        );
    }

    #[test]
    fn armed_on_the_ground_without_takeoff_disarms_after_preflight_time() {
        let mut c = ready_commander();
        c.request_arm(0.0);
        c.update(0.1, true, false, &mut Vec::new());
        c.update(9.0, true, false, &mut Vec::new());
        assert!(c.armed());
        c.update(10.2, true, false, &mut Vec::new());
        assert!(!c.armed());
    }
}
