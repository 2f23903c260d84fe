//! One vehicle's flight sequence as a state machine: the only place where a vehicle's phase
//! changes. Everything else (the control tick's telemetry, the operator's commands, the
//! command acknowledgements, the membership decision, the law's errors, the safety guard)
//! submits an input; the machine answers with the actions to carry out (commands to send,
//! events, the answer to the operator's pending order). The table of every transition is in
//! docs/design.md §13.4, and each row has a unit test below named after it.
//!
//! Pure, in the manner of PX4's commander failsafe framework: no I/O, no clock (the tick passes
//! `now_s`), no MAVLink or tokio types. Who may bring a held vehicle back is part of its state
//! ([`HoldCause`]): a vehicle that left OFFBOARD for a reason the service did not command (a
//! pilot, another ground station, the vehicle's own failsafe) is never switched back to
//! OFFBOARD or re-armed until the operator resumes it (docs/design.md §13.6).

use serde::Serialize;

use super::events::EventKind;
use super::handle::VehicleAction;

/// A vehicle's phase, as the API and the logs show it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, utoipa::ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum Phase {
    /// Waiting for the vehicle's first HEARTBEAT.
    Connecting,
    /// Streams requested; waiting for position and attitude (PX4 sends attitude only once its
    /// estimator has aligned).
    WaitingReady,
    /// Ready, waiting for `fleet/start` (`service.autostart = false`).
    Idle,
    /// On the ground: armed and climbing in PX4's Takeoff mode before the offboard switch.
    TakingOff,
    /// Hover setpoints streaming before the offboard switch.
    Warmup,
    /// Switching to offboard and arming (setpoints still streaming).
    Arming,
    /// Armed in offboard, hover setpoints, waiting to be engaged with its neighbours.
    Ready,
    /// In the law.
    Flying,
    /// Telemetry stale: out of the law, no setpoints (the vehicle's own failsafe acts).
    Lost,
    /// Out of the law, holding position on the vehicle; [`HoldCause`] says why.
    Holding,
    Landing,
    Landed,
    /// Gave up; the reason is in the events.
    Failed,
}

impl Phase {
    /// Phases in which the tick streams hover setpoints.
    pub fn streams_hover(self) -> bool {
        matches!(self, Phase::Warmup | Phase::Arming | Phase::Ready)
    }

    /// Phases in which the vehicle may be in the air under our control or its own.
    pub fn airborne_possible(self) -> bool {
        !matches!(
            self,
            Phase::Connecting | Phase::WaitingReady | Phase::Idle | Phase::Landed | Phase::Failed
        )
    }

    /// On its way into the law: the membership waits a little for these before it engages the
    /// ones that are ready, so that a fleet that comes back together flies together.
    pub fn returning(self) -> bool {
        matches!(self, Phase::Warmup | Phase::Arming | Phase::TakingOff)
    }

    /// PX4-style name for logs and the API.
    pub fn name(self) -> &'static str {
        match self {
            Phase::Connecting => "connecting",
            Phase::WaitingReady => "waiting_ready",
            Phase::Idle => "idle",
            Phase::TakingOff => "taking_off",
            Phase::Warmup => "warmup",
            Phase::Arming => "arming",
            Phase::Ready => "ready",
            Phase::Flying => "flying",
            Phase::Lost => "lost",
            Phase::Holding => "holding",
            Phase::Landing => "landing",
            Phase::Landed => "landed",
            Phase::Failed => "failed",
        }
    }
}

/// Why a vehicle holds, which decides who may bring it back.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, utoipa::ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum HoldCause {
    /// The operator asked: back only when resumed.
    Operator,
    /// It left OFFBOARD by a decision not ours (RC, another ground station, its own failsafe):
    /// back only when the operator resumes it.
    Pilot,
    /// No neighbour in the law: back by itself once a neighbour flies or is on its way.
    Lone,
    /// The law failed for it: back by itself after an exponential back-off.
    LawError,
    /// The safety guard took it out: back only when the operator resumes it.
    Safety,
}

impl HoldCause {
    pub fn name(self) -> &'static str {
        match self {
            HoldCause::Operator => "operator",
            HoldCause::Pilot => "pilot",
            HoldCause::Lone => "lone",
            HoldCause::LawError => "law_error",
            HoldCause::Safety => "safety",
        }
    }

    /// Whether the service brings the vehicle back without the operator.
    pub fn rejoins_by_itself(self) -> bool {
        matches!(self, HoldCause::Lone | HoldCause::LawError)
    }
}

/// The PX4 modes the service commands or recognises.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Mode {
    Offboard,
    /// AUTO.LOITER ("Hold").
    Hold,
    /// AUTO.LAND.
    Land,
    /// AUTO.TAKEOFF.
    Takeoff,
}

impl Mode {
    /// PX4's (main, sub) mode.
    pub fn px4(self) -> (u8, u8) {
        match self {
            Mode::Offboard => (PX4_MAIN_OFFBOARD, 0),
            Mode::Hold => (PX4_MAIN_AUTO, PX4_SUB_LOITER),
            Mode::Land => (PX4_MAIN_AUTO, PX4_SUB_LAND),
            Mode::Takeoff => (PX4_MAIN_AUTO, PX4_SUB_TAKEOFF),
        }
    }

    /// Whether a heartbeat's (main, sub) mode is this one.
    pub fn is(self, main: u8, sub: u8) -> bool {
        let (m, s) = self.px4();
        main == m && (m != PX4_MAIN_AUTO || sub == s)
    }
}

pub const PX4_MAIN_AUTO: u8 = 4;
pub const PX4_MAIN_OFFBOARD: u8 = 6;
pub const PX4_SUB_TAKEOFF: u8 = 2;
pub const PX4_SUB_LOITER: u8 = 3;
pub const PX4_SUB_LAND: u8 = 6;

/// The streams the service asks for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Stream {
    Attitude,
    Position,
    ExtendedSysState,
}

/// A command of the sequence, before it is a COMMAND_LONG.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Command {
    /// SET_MESSAGE_INTERVAL.
    Interval {
        stream: Stream,
        hz: f64,
    },
    /// DO_SET_MODE.
    SetMode(Mode),
    Arm,
    Disarm,
    /// NAV_TAKEOFF with every parameter NaN (PX4 climbs to MIS_TAKEOFF_ALT where it is).
    Takeoff,
    /// NAV_LAND, where the Land mode switch is refused.
    NavLand,
}

impl Command {
    /// The MAVLink name, for events and answers.
    pub fn name(self) -> &'static str {
        match self {
            Command::Interval { .. } => "MAV_CMD_SET_MESSAGE_INTERVAL",
            Command::SetMode(_) => "MAV_CMD_DO_SET_MODE",
            Command::Arm | Command::Disarm => "MAV_CMD_COMPONENT_ARM_DISARM",
            Command::Takeoff => "MAV_CMD_NAV_TAKEOFF",
            Command::NavLand => "MAV_CMD_NAV_LAND",
        }
    }
}

/// How a command ended.
#[derive(Debug, Clone, PartialEq)]
pub enum Outcome {
    Accepted,
    /// A final MAV_RESULT other than ACCEPTED (its name).
    Refused(String),
    /// No final COMMAND_ACK after every attempt.
    Timeout {
        attempts: u32,
    },
    /// Nothing heard from the vehicle yet: no address to send to.
    NoPeer,
}

impl Outcome {
    /// The result as an answer lists it.
    pub fn text(&self) -> String {
        match self {
            Outcome::Accepted => "MAV_RESULT_ACCEPTED".into(),
            Outcome::Refused(r) => r.clone(),
            Outcome::Timeout { attempts } => format!("no COMMAND_ACK after {attempts} attempts"),
            Outcome::NoPeer => "no peer yet".into(),
        }
    }
}

/// MAV_LANDED_STATE as far as the sequence cares.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Landed {
    OnGround,
    InAir,
    /// Taking off, landing, or undefined.
    Other,
}

impl Landed {
    pub fn from_mav(state: u8) -> Self {
        match state {
            1 => Landed::OnGround,
            2 => Landed::InAir,
            _ => Landed::Other,
        }
    }
}

/// The vehicle's last heartbeat as the tick saw it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Heartbeat {
    pub main_mode: u8,
    pub sub_mode: u8,
    pub armed: bool,
    /// Since it arrived, s.
    pub age_s: f64,
    /// PX4's name of the mode.
    pub mode_name: &'static str,
}

impl Heartbeat {
    pub fn in_mode(&self, m: Mode) -> bool {
        m.is(self.main_mode, self.sub_mode)
    }
}

/// What the tick saw of the vehicle at `now_s`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Seen {
    pub now_s: f64,
    pub heartbeat: Option<Heartbeat>,
    /// Age of the older of position and attitude, s (infinite when one was never seen).
    pub telemetry_age_s: f64,
    pub position_seen: bool,
    pub attitude_seen: bool,
    pub landed: Option<Landed>,
    /// Height above its local origin (−z of LOCAL_POSITION_NED), m.
    pub altitude_m: Option<f64>,
}

/// The timing of the sequence (from the configuration).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Timing {
    pub telemetry_rate_hz: f64,
    pub warmup_s: f64,
    pub ready_timeout_s: f64,
    pub stale_after_s: f64,
    pub land_timeout_s: f64,
    /// Fly as soon as ready; otherwise wait in `Idle` for a start order.
    pub autostart: bool,
    /// Take a vehicle that stands on the ground off with PX4's Takeoff mode first.
    pub takeoff: bool,
}

/// What the machine asks its caller to do, in order.
#[derive(Debug, Clone, PartialEq)]
pub enum Action {
    Send(Command),
    Emit(EventKind),
    /// Answer the operator's pending order (the caller adds the commands' results).
    Answer {
        ok: bool,
        reason: Option<String>,
    },
}

/// Heartbeat silence after which the mode it showed is no longer believed, s.
pub const HEARTBEAT_TRUSTED_S: f64 = 3.0;
/// Longest a takeoff to PX4's MIS_TAKEOFF_ALT may take, arming included, s.
pub const TAKEOFF_TIMEOUT_S: f64 = 40.0;
/// How long a vehicle about to take off waits for its first EXTENDED_SYS_STATE, s.
const LANDED_STATE_WAIT_S: f64 = 3.0;
/// The climb counts as over when the altitude moved less than this over [`SETTLE_S`].
const SETTLED_M: f64 = 0.03;
const SETTLE_S: f64 = 0.5;
/// How long a mode or arming change may take to show in the heartbeat, s.
pub const CONFIRM_S: f64 = 3.0;
/// A heartbeat that arrived this long after a mode switch's acceptance was sent after it, s.
const AFTER_ACK_S: f64 = 0.3;
/// Failed offboard switches or takeoffs before the sequence gives up.
const ATTEMPTS: u32 = 3;
/// PX4 disarms by itself after landing; the service asks only after this long, s.
const AUTO_DISARM_WAIT_S: f64 = 3.0;
/// The first retry after a law error, s; doubled at each further error, up to the maximum.
pub const BACKOFF_FIRST_S: f64 = 1.0;
pub const BACKOFF_MAX_S: f64 = 60.0;
/// Flying this long without a law error resets the back-off, s.
const BACKOFF_RESET_S: f64 = 30.0;

#[derive(Debug, Clone, Copy, PartialEq)]
enum TakeoffStep {
    /// ARM sent.
    Arm,
    /// Waiting for the heartbeat to show it armed.
    ConfirmArm { until_s: f64 },
    /// NAV_TAKEOFF sent.
    Command,
    /// Waiting for Hold in the air.
    Climb,
    /// Waiting for the climb to stop.
    Settle { last_m: f64, at_s: f64 },
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum ArmStep {
    /// DO_SET_MODE OFFBOARD sent.
    SetMode,
    ConfirmMode {
        until_s: f64,
    },
    /// ARM sent.
    Arm,
    ConfirmArm {
        until_s: f64,
    },
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum HoldStep {
    /// DO_SET_MODE HOLD sent.
    SetMode,
    ConfirmMode {
        until_s: f64,
    },
    /// Holding (the vehicle is in Hold, or out of OFFBOARD by itself).
    Held,
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum LandStep {
    /// DO_SET_MODE LAND sent.
    SetMode,
    ConfirmMode {
        until_s: f64,
    },
    /// NAV_LAND sent.
    NavLand,
    Descending {
        until_s: f64,
    },
    WaitDisarm {
        until_s: f64,
    },
    /// DISARM sent.
    Disarm {
        until_s: f64,
    },
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum State {
    Connecting,
    WaitingReady {
        until_s: f64,
        asked_again: bool,
    },
    Idle,
    Warmup {
        since_s: f64,
    },
    TakingOff {
        step: TakeoffStep,
        until_s: f64,
    },
    Arming {
        step: ArmStep,
    },
    Ready,
    Flying {
        since_s: f64,
    },
    Lost,
    Holding {
        cause: HoldCause,
        step: HoldStep,
        retry_at_s: Option<f64>,
    },
    Landing {
        step: LandStep,
    },
    Landed,
    Failed,
}

impl State {
    fn phase(&self) -> Phase {
        match self {
            State::Connecting => Phase::Connecting,
            State::WaitingReady { .. } => Phase::WaitingReady,
            State::Idle => Phase::Idle,
            State::Warmup { .. } => Phase::Warmup,
            State::TakingOff { .. } => Phase::TakingOff,
            State::Arming { .. } => Phase::Arming,
            State::Ready => Phase::Ready,
            State::Flying { .. } => Phase::Flying,
            State::Lost => Phase::Lost,
            State::Holding { .. } => Phase::Holding,
            State::Landing { .. } => Phase::Landing,
            State::Landed => Phase::Landed,
            State::Failed => Phase::Failed,
        }
    }
}

/// One vehicle's sequence.
#[derive(Debug, Clone)]
pub struct Machine {
    state: State,
    timing: Timing,
    /// Failed offboard switches or takeoffs in a row.
    attempts: u32,
    /// Law errors since the back-off last reset.
    law_errors: u32,
    /// An operator's order waits for its answer.
    order: Option<VehicleAction>,
    /// Reached Flying at least once.
    flown: bool,
    /// Was lost or failed at least once.
    troubled: bool,
    /// When the phase last changed, s.
    since_s: f64,
    /// The PX4 (main, sub) mode the vehicle was in when the service began taking it into
    /// OFFBOARD (warm-up and arming), or OFFBOARD once shown: any other mode then is a pilot's.
    handover_mode: Option<(u8, u8)>,
    /// The mode this machine last commanded, and when: its late arrival in a heartbeat is ours.
    own_mode: Option<(Mode, f64)>,
}

/// The membership's word on a vehicle.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Membership {
    /// Into the law with its neighbours.
    Engage,
    /// No neighbour in the law: hold until one is.
    Lone,
    /// Held alone, and a neighbour flies or is on its way: come back.
    Rejoin,
}

impl Machine {
    pub fn new(timing: Timing) -> Self {
        Self {
            state: State::Connecting,
            timing,
            attempts: 0,
            law_errors: 0,
            order: None,
            flown: false,
            troubled: false,
            since_s: 0.0,
            handover_mode: None,
            own_mode: None,
        }
    }

    pub fn phase(&self) -> Phase {
        self.state.phase()
    }

    /// Why it holds (`None` unless holding).
    pub fn hold_cause(&self) -> Option<HoldCause> {
        match self.state {
            State::Holding { cause, .. } => Some(cause),
            _ => None,
        }
    }

    pub fn in_law(&self) -> bool {
        matches!(self.state, State::Flying { .. })
    }

    pub fn flown(&self) -> bool {
        self.flown
    }

    pub fn troubled(&self) -> bool {
        self.troubled
    }

    /// When the phase last changed, s.
    pub fn since_s(&self) -> f64 {
        self.since_s
    }

    /// A landing was asked for and is under way or done.
    pub fn landing(&self) -> bool {
        matches!(self.state, State::Landing { .. } | State::Landed)
    }

    fn go(&mut self, now_s: f64, to: State) {
        if to.phase() != self.state.phase() {
            self.since_s = now_s;
        }
        if to.phase() == Phase::Warmup && !self.in_handover() {
            self.handover_mode = None;
        }
        self.flown |= to.phase() == Phase::Flying;
        self.troubled |= matches!(to.phase(), Phase::Lost | Phase::Failed);
        self.state = to;
    }

    fn answer(&mut self, out: &mut Vec<Action>, ok: bool, reason: Option<String>) {
        if self.order.take().is_some() {
            out.push(Action::Answer { ok, reason });
        }
    }

    fn in_handover(&self) -> bool {
        matches!(self.state, State::Warmup { .. } | State::Arming { .. })
    }

    fn set_mode(&mut self, now_s: f64, mode: Mode, out: &mut Vec<Action>) {
        self.own_mode = Some((mode, now_s));
        out.push(Action::Send(Command::SetMode(mode)));
    }

    /// R28: while the service takes a vehicle into OFFBOARD (warm-up and arming), a mode that is
    /// neither the one it started from, nor OFFBOARD, nor one this machine asked for within
    /// [`CONFIRM_S`] is a pilot's (or the vehicle's failsafe's) decision: held for the pilot, and
    /// the switch is not retried over it. Returns whether it took the vehicle out.
    fn pilot_took_handover(&mut self, now_s: f64, hb: &Heartbeat, out: &mut Vec<Action>) -> bool {
        let mode = (hb.main_mode, hb.sub_mode);
        if self.handover_mode.is_none() || hb.in_mode(Mode::Offboard) || self.ours(now_s, hb) {
            self.handover_mode = Some(mode);
            return false;
        }
        if self.handover_mode == Some(mode) {
            return false;
        }
        let name = hb.mode_name;
        self.held_for_pilot(
            now_s,
            format!(
                "its mode was changed to {name} while the service was taking it into OFFBOARD: \
                 held until the operator resumes it"
            ),
            Some(format!(
                "the vehicle's mode was changed to {name} by a pilot or its failsafe"
            )),
            out,
        );
        true
    }

    /// Held for the pilot, with the event's reason and, to an order waiting, `answer`.
    fn held_for_pilot(
        &mut self,
        now_s: f64,
        reason: String,
        answer: Option<String>,
        out: &mut Vec<Action>,
    ) {
        out.push(Action::Emit(EventKind::Holding {
            reason,
            cause: HoldCause::Pilot,
        }));
        if answer.is_some() {
            self.answer(out, false, answer);
        }
        self.hold(now_s, HoldCause::Pilot, false, out);
    }

    /// The switch out of OFFBOARD this machine asked for within [`CONFIRM_S`], if any.
    fn own_switch(&self, now_s: f64) -> Option<Mode> {
        self.own_mode
            .filter(|&(m, at_s)| m != Mode::Offboard && now_s - at_s < CONFIRM_S)
            .map(|(m, _)| m)
    }

    /// The heartbeat shows that switch.
    fn ours(&self, now_s: f64, hb: &Heartbeat) -> bool {
        self.own_switch(now_s).is_some_and(|m| hb.in_mode(m))
    }

    /// That switch is not shown yet.
    fn own_switch_pending(&self, now_s: f64, hb: &Heartbeat) -> bool {
        self.own_switch(now_s).is_some_and(|m| !hb.in_mode(m))
    }

    fn hold(&mut self, now_s: f64, cause: HoldCause, seen_offboard: bool, out: &mut Vec<Action>) {
        let step = if seen_offboard {
            self.set_mode(now_s, Mode::Hold, out);
            HoldStep::SetMode
        } else {
            HoldStep::Held
        };
        let retry_at_s = (cause == HoldCause::LawError).then(|| now_s + self.backoff_s());
        self.go(
            now_s,
            State::Holding {
                cause,
                step,
                retry_at_s,
            },
        );
    }

    /// The wait before the next retry after a law error, s.
    pub fn backoff_s(&self) -> f64 {
        let n = self.law_errors.saturating_sub(1).min(16);
        (BACKOFF_FIRST_S * f64::from(1u32 << n)).min(BACKOFF_MAX_S)
    }

    fn fail_attempt(&mut self, now_s: f64, what: &str, reason: String, out: &mut Vec<Action>) {
        self.attempts += 1;
        out.push(Action::Emit(EventKind::CommandFailed {
            command: what.into(),
            reason: if self.attempts >= ATTEMPTS {
                format!("giving up after {} attempts: {reason}", self.attempts)
            } else {
                reason.clone()
            },
        }));
        if self.attempts >= ATTEMPTS {
            self.go(now_s, State::Failed);
            self.answer(out, false, Some(reason));
        } else {
            self.go(now_s, State::Warmup { since_s: now_s });
        }
    }

    fn stream_requests(&self, out: &mut Vec<Action>) {
        let hz = self.timing.telemetry_rate_hz;
        for (stream, hz) in [
            (Stream::Attitude, hz),
            (Stream::Position, hz),
            (Stream::ExtendedSysState, 1.0),
        ] {
            out.push(Action::Send(Command::Interval { stream, hz }));
        }
    }

    /// The time-driven part of every state, once per tick, on what the tick saw.
    pub fn on_tick(&mut self, seen: &Seen, out: &mut Vec<Action>) {
        let now = seen.now_s;
        let t = self.timing;
        let fresh = seen.telemetry_age_s <= t.stale_after_s;
        let hb = seen.heartbeat.filter(|h| h.age_s < HEARTBEAT_TRUSTED_S);
        let offboard = hb.is_some_and(|h| h.in_mode(Mode::Offboard));
        let offboard_armed = hb.is_some_and(|h| h.in_mode(Mode::Offboard) && h.armed);
        let armed = hb.is_some_and(|h| h.armed);
        if self.in_handover() {
            if let Some(h) = hb {
                if self.pilot_took_handover(now, &h, out) {
                    return;
                }
            }
        }
        match self.state {
            // R1: the first heartbeat: ask for the streams.
            State::Connecting if seen.heartbeat.is_some() => {
                self.stream_requests(out);
                self.go(
                    now,
                    State::WaitingReady {
                        until_s: now + t.ready_timeout_s,
                        asked_again: false,
                    },
                );
            }
            State::Connecting => {}
            // R2: fresh position and attitude: ready.
            State::WaitingReady { .. } if fresh => {
                out.push(Action::Emit(EventKind::Ready));
                let next = if t.autostart {
                    State::Warmup { since_s: now }
                } else {
                    State::Idle
                };
                self.go(now, next);
            }
            // R3: no telemetry by the readiness timeout: give up, saying what was missing.
            State::WaitingReady { until_s, .. } if now >= until_s => {
                let seen_or = |b: bool| if b { "seen" } else { "never seen" };
                out.push(Action::Emit(EventKind::CommandFailed {
                    command: "wait for readiness".into(),
                    reason: format!(
                        "no fresh position and attitude after {} s (position {}, attitude {})",
                        t.ready_timeout_s,
                        seen_or(seen.position_seen),
                        seen_or(seen.attitude_seen)
                    ),
                }));
                self.go(now, State::Failed);
            }
            // R4: half-way through the wait, ask for the streams once more.
            State::WaitingReady {
                until_s,
                asked_again: false,
            } if until_s - now < t.ready_timeout_s / 2.0 => {
                self.stream_requests(out);
                self.state = State::WaitingReady {
                    until_s,
                    asked_again: true,
                };
            }
            State::WaitingReady { .. } | State::Idle => {}
            // R5: already armed in OFFBOARD (a vehicle brought back, or armed by hand): ready;
            // unless its own switch out of OFFBOARD (a landing taken back at once) is still on
            // its way, when the OFFBOARD shown is the past.
            State::Warmup { .. }
                if offboard_armed && !hb.is_some_and(|h| self.own_switch_pending(now, &h)) =>
            {
                self.attempts = 0;
                self.go(now, State::Ready);
                self.answer(out, true, None);
            }
            // R6: on the ground with takeoff on: PX4's own takeoff first.
            State::Warmup { .. } if t.takeoff && seen.landed == Some(Landed::OnGround) => {
                let step = if armed {
                    out.push(Action::Send(Command::Takeoff));
                    TakeoffStep::Command
                } else {
                    out.push(Action::Send(Command::Arm));
                    TakeoffStep::Arm
                };
                self.go(
                    now,
                    State::TakingOff {
                        step,
                        until_s: now + TAKEOFF_TIMEOUT_S,
                    },
                );
            }
            // R7: whether it stands on the ground decides the takeoff: wait for
            // EXTENDED_SYS_STATE a little rather than take "not heard" for "in the air".
            State::Warmup { since_s }
                if t.takeoff && seen.landed.is_none() && now - since_s < LANDED_STATE_WAIT_S => {}
            // R8: setpoints streamed long enough: switch to OFFBOARD.
            State::Warmup { since_s } if now - since_s >= t.warmup_s => {
                self.set_mode(now, Mode::Offboard, out);
                self.go(
                    now,
                    State::Arming {
                        step: ArmStep::SetMode,
                    },
                );
            }
            State::Warmup { .. } => {}
            State::TakingOff { until_s, .. } if now >= until_s => {
                let mode = hb.map_or("-", |h| h.mode_name);
                self.fail_takeoff(
                    now,
                    format!(
                        "takeoff did not end in Hold in the air within {TAKEOFF_TIMEOUT_S} s (mode {mode})"
                    ),
                    armed && seen.landed == Some(Landed::OnGround),
                    out,
                );
            }
            State::TakingOff {
                step: TakeoffStep::ConfirmArm { until_s: c },
                until_s,
            } => {
                if armed {
                    out.push(Action::Send(Command::Takeoff));
                    self.state = State::TakingOff {
                        step: TakeoffStep::Command,
                        until_s,
                    };
                } else if now >= c {
                    self.fail_takeoff(
                        now,
                        "arming accepted but not shown in the heartbeat".into(),
                        false,
                        out,
                    );
                }
            }
            // R9: in the air and in Hold: wait for the climb to settle.
            State::TakingOff {
                step: TakeoffStep::Climb,
                until_s,
            } if seen.landed == Some(Landed::InAir)
                && hb.is_some_and(|h| h.in_mode(Mode::Hold)) =>
            {
                if let Some(a) = seen.altitude_m {
                    self.state = State::TakingOff {
                        step: TakeoffStep::Settle {
                            last_m: a,
                            at_s: now,
                        },
                        until_s,
                    };
                }
            }
            // R10: the climb stopped: stream setpoints, then OFFBOARD.
            State::TakingOff {
                step: TakeoffStep::Settle { last_m, at_s },
                until_s,
            } if now - at_s >= SETTLE_S => match seen.altitude_m {
                Some(a) if (a - last_m).abs() < SETTLED_M => {
                    out.push(Action::Emit(EventKind::Info {
                        text: format!("took off: holding {a:.1} m above its local origin"),
                    }));
                    self.attempts = 0;
                    self.go(now, State::Warmup { since_s: now });
                }
                Some(a) => {
                    self.state = State::TakingOff {
                        step: TakeoffStep::Settle {
                            last_m: a,
                            at_s: now,
                        },
                        until_s,
                    }
                }
                None => {}
            },
            State::TakingOff { .. } => {}
            State::Arming {
                step: ArmStep::ConfirmMode { until_s },
            } => {
                if offboard {
                    out.push(Action::Emit(EventKind::ModeChanged {
                        mode: "OFFBOARD".into(),
                    }));
                    if armed {
                        self.ready(now, out);
                    } else {
                        out.push(Action::Send(Command::Arm));
                        self.state = State::Arming { step: ArmStep::Arm };
                    }
                } else if let Some(h) =
                    hb.filter(|h| now - h.age_s > until_s - CONFIRM_S + AFTER_ACK_S)
                {
                    // R28 too: PX4 switches before it acknowledges, so a heartbeat sent well
                    // after the acceptance that shows another mode (the one it was in, say) is a
                    // pilot's or its failsafe's switch back, not a slow one of ours.
                    let name = h.mode_name;
                    self.held_for_pilot(
                        now,
                        format!(
                            "OFFBOARD was accepted, then the vehicle showed {name}: a pilot or its \
                             failsafe took it; held until the operator resumes it"
                        ),
                        Some(format!(
                            "the vehicle was switched to {name} by a pilot or its failsafe"
                        )),
                        out,
                    );
                } else if now >= until_s {
                    self.fail_attempt(
                        now,
                        "offboard and arm",
                        format!("mode OFFBOARD accepted but not shown in the heartbeat within {CONFIRM_S} s"),
                        out,
                    );
                }
            }
            State::Arming {
                step: ArmStep::ConfirmArm { until_s },
            } => {
                if offboard_armed {
                    self.ready(now, out);
                } else if now >= until_s {
                    self.fail_attempt(
                        now,
                        "offboard and arm",
                        "arming accepted but not shown in the heartbeat".into(),
                        out,
                    );
                }
            }
            State::Arming { .. } => {}
            // R11: telemetry stale while ready or flying: out of the law, no setpoints.
            State::Ready | State::Flying { .. } if !fresh => {
                out.push(Action::Emit(EventKind::Stale {
                    age_s: seen.telemetry_age_s,
                }));
                self.go(now, State::Lost);
            }
            // R12: out of OFFBOARD by a decision not ours: held for the pilot. Its own earlier
            // switch shown late (a hold, then a rejoin at once) is switched back instead, with
            // no event of its own: the rejoin's already says why it flies again.
            State::Ready | State::Flying { .. }
                if hb.is_some_and(|h| !offboard && self.ours(now, &h)) =>
            {
                self.go(now, State::Warmup { since_s: now });
            }
            State::Ready | State::Flying { .. } if hb.is_some() && !offboard => {
                let mode = hb.map_or("-", |h| h.mode_name);
                self.held_for_pilot(
                    now,
                    format!(
                        "left OFFBOARD: the vehicle is in {mode}; held until the operator resumes it"
                    ),
                    Some(format!("the vehicle left OFFBOARD ({mode})")),
                    out,
                );
            }
            State::Flying { since_s } => {
                if self.law_errors > 0 && now - since_s >= BACKOFF_RESET_S {
                    self.law_errors = 0;
                }
            }
            State::Ready => {}
            // R13: back from a loss still in OFFBOARD and armed: rejoins by itself.
            State::Lost if fresh && offboard_armed => {
                out.push(Action::Emit(EventKind::Back));
                self.go(now, State::Ready);
            }
            // R14: back from a loss out of OFFBOARD (its failsafe or a pilot took it): held.
            State::Lost if fresh && hb.is_some() => {
                let mode = hb.map_or("-", |h| h.mode_name);
                out.push(Action::Emit(EventKind::Back));
                self.held_for_pilot(
                    now,
                    format!(
                        "came back out of OFFBOARD (in {mode}: its failsafe or a pilot took it); \
                         held until the operator resumes it"
                    ),
                    None,
                    out,
                );
            }
            State::Lost => {}
            State::Holding {
                cause,
                step: HoldStep::ConfirmMode { until_s },
                retry_at_s,
            } => {
                if hb.is_some_and(|h| h.in_mode(Mode::Hold)) {
                    self.state = State::Holding {
                        cause,
                        step: HoldStep::Held,
                        retry_at_s,
                    };
                    out.push(Action::Emit(EventKind::ModeChanged {
                        mode: "HOLD".into(),
                    }));
                    self.answer(out, true, None);
                } else if now >= until_s {
                    let reason = format!(
                        "mode HOLD accepted but not shown in the heartbeat within {CONFIRM_S} s"
                    );
                    out.push(Action::Emit(EventKind::CommandFailed {
                        command: "MAV_CMD_DO_SET_MODE".into(),
                        reason: reason.clone(),
                    }));
                    self.state = State::Holding {
                        cause,
                        step: HoldStep::Held,
                        retry_at_s,
                    };
                    self.answer(out, false, Some(reason));
                }
            }
            // R15: a vehicle held for a reason of ours whose mode is changed by someone else:
            // from now on held for the pilot (the service will not take it back by itself).
            State::Holding {
                cause,
                step: HoldStep::Held,
                ..
            } if cause.rejoins_by_itself()
                && hb.is_some_and(|h| !h.in_mode(Mode::Hold) && !h.in_mode(Mode::Offboard)) =>
            {
                let mode = hb.map_or("-", |h| h.mode_name);
                out.push(Action::Emit(EventKind::Holding {
                    reason: format!(
                        "its mode was changed to {mode} while it held: held until the operator resumes it"
                    ),
                    cause: HoldCause::Pilot,
                }));
                self.state = State::Holding {
                    cause: HoldCause::Pilot,
                    step: HoldStep::Held,
                    retry_at_s: None,
                };
            }
            // R16: after a law error, the back-off has passed: try again.
            State::Holding {
                cause: HoldCause::LawError,
                step: HoldStep::Held,
                retry_at_s: Some(at),
            } if now >= at && fresh => {
                out.push(Action::Emit(EventKind::Info {
                    text: format!(
                        "rejoining the formation after a law error (attempt {}, next wait {:.0} s)",
                        self.law_errors + 1,
                        (self.backoff_s() * 2.0).min(BACKOFF_MAX_S)
                    ),
                }));
                self.go(now, State::Warmup { since_s: now });
            }
            State::Holding { .. } => {}
            State::Landing { step } => self.landing_tick(seen, step, out),
            State::Landed | State::Failed => {}
        }
    }

    fn ready(&mut self, now_s: f64, out: &mut Vec<Action>) {
        self.attempts = 0;
        self.go(now_s, State::Ready);
        self.answer(out, true, None);
    }

    fn fail_takeoff(&mut self, now_s: f64, reason: String, disarm: bool, out: &mut Vec<Action>) {
        if disarm && self.attempts + 1 < ATTEMPTS {
            out.push(Action::Send(Command::Disarm));
        }
        self.fail_attempt(now_s, "takeoff", reason, out);
    }

    fn landing_tick(&mut self, seen: &Seen, step: LandStep, out: &mut Vec<Action>) {
        let now = seen.now_s;
        let hb = seen.heartbeat.filter(|h| h.age_s < HEARTBEAT_TRUSTED_S);
        let disarmed = hb.is_some_and(|h| !h.armed);
        match step {
            LandStep::ConfirmMode { until_s } => {
                if hb.is_some_and(|h| h.in_mode(Mode::Land)) {
                    out.push(Action::Emit(EventKind::ModeChanged {
                        mode: "LAND".into(),
                    }));
                    self.answer(out, true, None);
                    self.descend(now);
                } else if now >= until_s {
                    out.push(Action::Send(Command::NavLand));
                    self.state = State::Landing {
                        step: LandStep::NavLand,
                    };
                }
            }
            // R17: on the ground (or disarmed): landed; PX4 disarms by itself.
            LandStep::Descending { until_s } => {
                if seen.landed == Some(Landed::OnGround) || disarmed {
                    out.push(Action::Emit(EventKind::Landed));
                    if disarmed {
                        out.push(Action::Emit(EventKind::Disarmed));
                        self.go(now, State::Landed);
                    } else {
                        self.state = State::Landing {
                            step: LandStep::WaitDisarm {
                                until_s: now + AUTO_DISARM_WAIT_S,
                            },
                        };
                    }
                } else if now >= until_s {
                    out.push(Action::Emit(EventKind::CommandFailed {
                        command: "land".into(),
                        reason: format!("not on the ground after {} s", self.timing.land_timeout_s),
                    }));
                    self.go(now, State::Failed);
                }
            }
            LandStep::WaitDisarm { until_s } => {
                if disarmed {
                    out.push(Action::Emit(EventKind::Disarmed));
                    self.go(now, State::Landed);
                } else if now >= until_s {
                    out.push(Action::Send(Command::Disarm));
                    self.state = State::Landing {
                        step: LandStep::Disarm {
                            until_s: now + CONFIRM_S + AUTO_DISARM_WAIT_S,
                        },
                    };
                }
            }
            LandStep::Disarm { until_s } => {
                if disarmed {
                    out.push(Action::Emit(EventKind::Disarmed));
                    self.go(now, State::Landed);
                } else if now >= until_s {
                    // On the ground but still armed: nothing more to ask of it.
                    self.go(now, State::Landed);
                }
            }
            LandStep::SetMode | LandStep::NavLand => {}
        }
    }

    fn descend(&mut self, now_s: f64) {
        self.state = State::Landing {
            step: LandStep::Descending {
                until_s: now_s + self.timing.land_timeout_s,
            },
        };
    }

    /// A command of this machine's ended.
    pub fn on_done(&mut self, now_s: f64, cmd: Command, outcome: &Outcome, out: &mut Vec<Action>) {
        let ok = *outcome == Outcome::Accepted;
        let why = || format!("{}: {}", cmd.name(), outcome.text());
        match (self.state, cmd) {
            // R18: the offboard switch accepted: wait for the heartbeat to show it.
            (
                State::Arming {
                    step: ArmStep::SetMode,
                },
                Command::SetMode(Mode::Offboard),
            ) => {
                if ok {
                    self.state = State::Arming {
                        step: ArmStep::ConfirmMode {
                            until_s: now_s + CONFIRM_S,
                        },
                    };
                } else {
                    self.fail_attempt(now_s, "offboard and arm", why(), out);
                }
            }
            (State::Arming { step: ArmStep::Arm }, Command::Arm) => {
                if ok {
                    self.state = State::Arming {
                        step: ArmStep::ConfirmArm {
                            until_s: now_s + CONFIRM_S,
                        },
                    };
                } else {
                    self.fail_attempt(now_s, "offboard and arm", why(), out);
                }
            }
            (
                State::TakingOff {
                    step: TakeoffStep::Arm,
                    until_s,
                },
                Command::Arm,
            ) => {
                if ok {
                    self.state = State::TakingOff {
                        step: TakeoffStep::ConfirmArm {
                            until_s: now_s + CONFIRM_S,
                        },
                        until_s,
                    };
                } else {
                    self.fail_takeoff(now_s, why(), false, out);
                }
            }
            (
                State::TakingOff {
                    step: TakeoffStep::Command,
                    until_s,
                },
                Command::Takeoff,
            ) => {
                if ok {
                    self.state = State::TakingOff {
                        step: TakeoffStep::Climb,
                        until_s,
                    };
                } else {
                    self.fail_takeoff(now_s, why(), true, out);
                }
            }
            (
                State::Holding {
                    cause,
                    step: HoldStep::SetMode,
                    retry_at_s,
                },
                Command::SetMode(Mode::Hold),
            ) => {
                let step = if ok {
                    HoldStep::ConfirmMode {
                        until_s: now_s + CONFIRM_S,
                    }
                } else {
                    // Still held: out of the law and without setpoints, the vehicle's own
                    // offboard-loss failsafe holds it.
                    self.answer(out, false, Some(why()));
                    HoldStep::Held
                };
                self.state = State::Holding {
                    cause,
                    step,
                    retry_at_s,
                };
            }
            (
                State::Landing {
                    step: LandStep::SetMode,
                },
                Command::SetMode(Mode::Land),
            ) => {
                if ok {
                    self.state = State::Landing {
                        step: LandStep::ConfirmMode {
                            until_s: now_s + CONFIRM_S,
                        },
                    };
                } else {
                    // NAV_LAND is the generic way when the mode switch is refused.
                    out.push(Action::Send(Command::NavLand));
                    self.state = State::Landing {
                        step: LandStep::NavLand,
                    };
                }
            }
            (
                State::Landing {
                    step: LandStep::NavLand,
                },
                Command::NavLand,
            ) => {
                if ok {
                    self.answer(out, true, None);
                } else {
                    self.answer(
                        out,
                        false,
                        Some("the vehicle accepted neither Land mode nor NAV_LAND".into()),
                    );
                }
                self.descend(now_s);
            }
            // Anything else is a command of an earlier state (or a stream request): its
            // result is in the events; the sequence has moved on.
            _ => {}
        }
    }

    /// The membership decided about this vehicle.
    pub fn on_membership(
        &mut self,
        now_s: f64,
        m: Membership,
        offboard: bool,
        out: &mut Vec<Action>,
    ) {
        match (self.state, m) {
            // R19: engaged with its neighbours.
            (State::Ready, Membership::Engage) => {
                out.push(Action::Emit(EventKind::Engaged));
                self.go(now_s, State::Flying { since_s: now_s });
            }
            // R20: no neighbour in the law: hold until one flies.
            (State::Ready | State::Flying { .. }, Membership::Lone) => {
                out.push(Action::Emit(EventKind::Holding {
                    reason: "no neighbour in the formation: holding until one flies".into(),
                    cause: HoldCause::Lone,
                }));
                self.hold(now_s, HoldCause::Lone, offboard, out);
            }
            // R21: held alone and a neighbour is back: come back too.
            (
                State::Holding {
                    cause: HoldCause::Lone,
                    ..
                },
                Membership::Rejoin,
            ) => {
                out.push(Action::Emit(EventKind::Info {
                    text: "rejoining the formation: a neighbour flies".into(),
                }));
                self.go(now_s, State::Warmup { since_s: now_s });
            }
            _ => {}
        }
    }

    /// The law failed for this vehicle (condition (8), a non-finite state or setpoint).
    pub fn on_law_error(
        &mut self,
        now_s: f64,
        reason: String,
        offboard: bool,
        out: &mut Vec<Action>,
    ) {
        // R22: out of the law and held; back after an exponential back-off.
        if let State::Flying { .. } | State::Ready = self.state {
            self.law_errors += 1;
            out.push(Action::Emit(EventKind::LawError {
                reason: format!(
                    "{reason}; held, retrying in {:.0} s",
                    self.backoff_for(self.law_errors)
                ),
            }));
            self.hold(now_s, HoldCause::LawError, offboard, out);
        }
    }

    fn backoff_for(&self, errors: u32) -> f64 {
        let n = errors.saturating_sub(1).min(16);
        (BACKOFF_FIRST_S * f64::from(1u32 << n)).min(BACKOFF_MAX_S)
    }

    /// The safety guard found a breach: held (or landed), and only the operator brings it back.
    pub fn on_breach(
        &mut self,
        now_s: f64,
        rule: &str,
        detail: String,
        land: bool,
        offboard: bool,
        out: &mut Vec<Action>,
    ) {
        // R23: a breach of the safety guard: held (or landed, `[safety] action`) with the rule
        // and the values; only the operator brings it back.
        if !matches!(self.state, State::Flying { .. } | State::Ready) {
            return;
        }
        out.push(Action::Emit(EventKind::SafetyBreach {
            rule: rule.into(),
            detail,
            action: if land { "land" } else { "hold" }.into(),
        }));
        if land {
            self.start_landing(now_s, out);
        } else {
            self.hold(now_s, HoldCause::Safety, offboard, out);
        }
    }

    fn start_landing(&mut self, now_s: f64, out: &mut Vec<Action>) {
        out.push(Action::Emit(EventKind::Landing));
        self.set_mode(now_s, Mode::Land, out);
        self.go(
            now_s,
            State::Landing {
                step: LandStep::SetMode,
            },
        );
    }

    /// An operator's command. Refused (with the reason) when it does not apply to this phase;
    /// otherwise the order waits for its [`Action::Answer`]. A newer order supersedes one still
    /// waiting.
    pub fn on_operator(
        &mut self,
        now_s: f64,
        action: VehicleAction,
        offboard: bool,
        out: &mut Vec<Action>,
    ) -> Result<(), String> {
        let phase = self.phase();
        let refuse = |why: String| Err(why);
        match (action, self.state) {
            // R24: hold a vehicle in (or about to be in) the formation.
            (VehicleAction::Hold, State::Flying { .. } | State::Ready) => {
                self.supersede(out);
                self.order = Some(action);
                out.push(Action::Emit(EventKind::Holding {
                    reason: "asked to hold".into(),
                    cause: HoldCause::Operator,
                }));
                self.hold(now_s, HoldCause::Operator, offboard, out);
                if !offboard {
                    self.answer(out, true, None);
                }
                Ok(())
            }
            (VehicleAction::Hold, State::Warmup { .. } | State::Arming { .. }) if self.flown => {
                self.supersede(out);
                self.order = Some(action);
                out.push(Action::Emit(EventKind::Holding {
                    reason: "asked to hold".into(),
                    cause: HoldCause::Operator,
                }));
                self.hold(now_s, HoldCause::Operator, offboard, out);
                if !offboard {
                    self.answer(out, true, None);
                }
                Ok(())
            }
            // A vehicle the service holds for a reason of its own becomes the operator's: it
            // will not rejoin by itself.
            (
                VehicleAction::Hold,
                State::Holding {
                    cause: cause @ (HoldCause::Lone | HoldCause::LawError),
                    step,
                    ..
                },
            ) => {
                self.supersede(out);
                self.state = State::Holding {
                    cause: HoldCause::Operator,
                    step,
                    retry_at_s: None,
                };
                out.push(Action::Answer {
                    ok: true,
                    reason: Some(format!(
                        "was holding ({}); now held until resumed",
                        cause.name()
                    )),
                });
                Ok(())
            }
            (VehicleAction::Hold, _) => refuse(match self.hold_cause() {
                Some(c) => format!("is holding ({}), not flying in the formation", c.name()),
                None => format!("is {}, not flying in the formation", phase.name()),
            }),
            // R25: resume a held vehicle, whoever held it, or one still landing (the operator
            // takes the landing back): warm up, OFFBOARD, arm, engage.
            (VehicleAction::Resume, State::Holding { .. } | State::Landing { .. }) => {
                self.supersede(out);
                self.order = Some(action);
                self.attempts = 0;
                self.go(now_s, State::Warmup { since_s: now_s });
                Ok(())
            }
            (VehicleAction::Resume, _) => refuse(format!("is {}, not holding", phase.name())),
            // R26: land whatever it is doing in the air.
            (VehicleAction::Land, State::Idle | State::WaitingReady { .. }) => {
                self.supersede(out);
                self.go(now_s, State::Landed);
                out.push(Action::Answer {
                    ok: true,
                    reason: Some("was not flying".into()),
                });
                Ok(())
            }
            (VehicleAction::Land, State::Landing { .. }) => refuse(format!("is {}", phase.name())),
            (VehicleAction::Land, _) if phase.airborne_possible() => {
                self.supersede(out);
                self.order = Some(action);
                self.start_landing(now_s, out);
                Ok(())
            }
            (VehicleAction::Land, _) => refuse(format!("is {}", phase.name())),
            // R27: start from idle.
            (VehicleAction::Start, State::Idle) => {
                self.supersede(out);
                self.order = Some(action);
                self.go(now_s, State::Warmup { since_s: now_s });
                Ok(())
            }
            (VehicleAction::Start, _) => refuse(format!(
                "is {}, not idle (start applies with service.autostart = false)",
                phase.name()
            )),
        }
    }

    fn supersede(&mut self, out: &mut Vec<Action>) {
        if self.order.take().is_some() {
            out.push(Action::Answer {
                ok: false,
                reason: Some("superseded by a newer command".into()),
            });
        }
    }

    /// The service's task serving this vehicle is gone: nothing will move it any more.
    pub fn on_task_failed(&mut self, now_s: f64, out: &mut Vec<Action>) {
        self.go(now_s, State::Failed);
        self.answer(out, false, Some("the vehicle's task failed".into()));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const T: Timing = Timing {
        telemetry_rate_hz: 50.0,
        warmup_s: 1.5,
        ready_timeout_s: 120.0,
        stale_after_s: 0.5,
        land_timeout_s: 180.0,
        autostart: true,
        takeoff: true,
    };

    fn hb(mode: Mode, armed: bool) -> Heartbeat {
        let (main_mode, sub_mode) = mode.px4();
        Heartbeat {
            main_mode,
            sub_mode,
            armed,
            age_s: 0.1,
            mode_name: super::super::telemetry::px4_mode_name(main_mode, sub_mode),
        }
    }

    fn seen(now_s: f64, hb: Option<Heartbeat>) -> Seen {
        Seen {
            now_s,
            heartbeat: hb,
            telemetry_age_s: 0.01,
            position_seen: true,
            attitude_seen: true,
            landed: Some(Landed::InAir),
            altitude_m: Some(10.0),
        }
    }

    fn at(state: State) -> Machine {
        let mut m = Machine::new(T);
        m.state = state;
        m
    }

    fn flying() -> Machine {
        let mut m = at(State::Flying { since_s: 0.0 });
        m.flown = true;
        m
    }

    fn held(cause: HoldCause) -> Machine {
        let mut m = at(State::Holding {
            cause,
            step: HoldStep::Held,
            retry_at_s: None,
        });
        m.flown = true;
        m
    }

    fn sent(out: &[Action]) -> Vec<Command> {
        out.iter()
            .filter_map(|a| match a {
                Action::Send(c) => Some(*c),
                _ => None,
            })
            .collect()
    }

    fn answers(out: &[Action]) -> Vec<bool> {
        out.iter()
            .filter_map(|a| match a {
                Action::Answer { ok, .. } => Some(*ok),
                _ => None,
            })
            .collect()
    }

    #[test]
    fn r1_the_first_heartbeat_asks_for_the_streams() {
        let mut m = Machine::new(T);
        let mut out = Vec::new();
        m.on_tick(&seen(1.0, None), &mut out);
        assert_eq!(m.phase(), Phase::Connecting);
        m.on_tick(&seen(1.0, Some(hb(Mode::Hold, false))), &mut out);
        assert_eq!(m.phase(), Phase::WaitingReady);
        assert_eq!(sent(&out).len(), 3);
    }

    #[test]
    fn r2_fresh_telemetry_makes_it_ready_and_warms_up_or_idles() {
        let mut m = at(State::WaitingReady {
            until_s: 100.0,
            asked_again: false,
        });
        let mut out = Vec::new();
        m.on_tick(&seen(1.0, Some(hb(Mode::Hold, false))), &mut out);
        assert_eq!(m.phase(), Phase::Warmup);
        assert!(out.contains(&Action::Emit(EventKind::Ready)));
        let mut m = at(State::WaitingReady {
            until_s: 100.0,
            asked_again: false,
        });
        m.timing.autostart = false;
        m.on_tick(&seen(1.0, Some(hb(Mode::Hold, false))), &mut out);
        assert_eq!(m.phase(), Phase::Idle);
    }

    #[test]
    fn r3_no_telemetry_by_the_timeout_fails_naming_what_was_missing() {
        let mut m = at(State::WaitingReady {
            until_s: 10.0,
            asked_again: true,
        });
        let mut s = seen(10.0, Some(hb(Mode::Hold, false)));
        s.telemetry_age_s = f64::INFINITY;
        s.attitude_seen = false;
        let mut out = Vec::new();
        m.on_tick(&s, &mut out);
        assert_eq!(m.phase(), Phase::Failed);
        assert!(
            matches!(&out[0], Action::Emit(EventKind::CommandFailed { reason, .. }) if reason.contains("attitude never seen")),
            "{out:?}"
        );
    }

    #[test]
    fn r4_half_way_through_the_wait_the_streams_are_asked_for_once_more() {
        let mut m = at(State::WaitingReady {
            until_s: 120.0,
            asked_again: false,
        });
        let mut s = seen(61.0, Some(hb(Mode::Hold, false)));
        s.telemetry_age_s = f64::INFINITY;
        let mut out = Vec::new();
        m.on_tick(&s, &mut out);
        m.on_tick(&s, &mut out);
        assert_eq!(sent(&out).len(), 3, "asked again once only");
        assert_eq!(m.phase(), Phase::WaitingReady);
    }

    #[test]
    fn r5_a_vehicle_already_armed_in_offboard_is_ready_at_once() {
        let mut m = at(State::Warmup { since_s: 0.0 });
        m.order = Some(VehicleAction::Resume);
        let mut out = Vec::new();
        m.on_tick(&seen(0.1, Some(hb(Mode::Offboard, true))), &mut out);
        assert_eq!(m.phase(), Phase::Ready);
        assert_eq!(answers(&out), [true]);
    }

    #[test]
    fn r6_on_the_ground_it_takes_off_with_px4s_takeoff_first() {
        let mut m = at(State::Warmup { since_s: 0.0 });
        let mut s = seen(0.1, Some(hb(Mode::Hold, false)));
        s.landed = Some(Landed::OnGround);
        let mut out = Vec::new();
        m.on_tick(&s, &mut out);
        assert_eq!(m.phase(), Phase::TakingOff);
        assert_eq!(sent(&out), [Command::Arm]);
        m.on_done(0.2, Command::Arm, &Outcome::Accepted, &mut out);
        let mut s = seen(0.3, Some(hb(Mode::Hold, true)));
        s.landed = Some(Landed::OnGround);
        out.clear();
        m.on_tick(&s, &mut out);
        assert_eq!(sent(&out), [Command::Takeoff]);
    }

    #[test]
    fn r7_with_takeoff_on_it_waits_for_the_landed_state_before_deciding() {
        let mut m = at(State::Warmup { since_s: 0.0 });
        let mut s = seen(2.0, Some(hb(Mode::Hold, false)));
        s.landed = None;
        let mut out = Vec::new();
        m.on_tick(&s, &mut out);
        assert_eq!(
            m.phase(),
            Phase::Warmup,
            "2 s < the 3 s wait, past warmup_s"
        );
        s.now_s = 3.1;
        m.on_tick(&s, &mut out);
        assert_eq!(m.phase(), Phase::Arming);
    }

    #[test]
    fn r8_after_the_warmup_it_switches_to_offboard_and_arms_then_is_ready() {
        let mut m = at(State::Warmup { since_s: 0.0 });
        let mut out = Vec::new();
        m.on_tick(&seen(1.0, Some(hb(Mode::Hold, true))), &mut out);
        assert_eq!(m.phase(), Phase::Warmup);
        m.on_tick(&seen(1.5, Some(hb(Mode::Hold, true))), &mut out);
        assert_eq!(m.phase(), Phase::Arming);
        assert_eq!(sent(&out), [Command::SetMode(Mode::Offboard)]);
        m.on_done(
            1.6,
            Command::SetMode(Mode::Offboard),
            &Outcome::Accepted,
            &mut out,
        );
        out.clear();
        m.on_tick(&seen(1.7, Some(hb(Mode::Offboard, false))), &mut out);
        assert_eq!(sent(&out), [Command::Arm], "not armed yet");
        m.on_done(1.8, Command::Arm, &Outcome::Accepted, &mut out);
        m.on_tick(&seen(1.9, Some(hb(Mode::Offboard, true))), &mut out);
        assert_eq!(m.phase(), Phase::Ready);
    }

    #[test]
    fn r8_a_refused_offboard_switch_is_retried_from_the_warmup_and_fails_at_the_third() {
        let mut m = at(State::Arming {
            step: ArmStep::SetMode,
        });
        m.order = Some(VehicleAction::Resume);
        let mut out = Vec::new();
        for k in 0..ATTEMPTS {
            m.state = State::Arming {
                step: ArmStep::SetMode,
            };
            m.on_done(
                k as f64,
                Command::SetMode(Mode::Offboard),
                &Outcome::Refused("MAV_RESULT_DENIED".into()),
                &mut out,
            );
        }
        assert_eq!(m.phase(), Phase::Failed);
        assert_eq!(answers(&out), [false]);
    }

    #[test]
    fn r9_r10_the_takeoff_ends_when_the_climb_in_hold_has_settled() {
        let mut m = at(State::TakingOff {
            step: TakeoffStep::Climb,
            until_s: 40.0,
        });
        let mut out = Vec::new();
        let mut s = seen(5.0, Some(hb(Mode::Hold, true)));
        s.altitude_m = Some(2.3);
        m.on_tick(&s, &mut out);
        s.now_s = 5.5;
        s.altitude_m = Some(2.45);
        m.on_tick(&s, &mut out);
        assert_eq!(m.phase(), Phase::TakingOff, "still climbing");
        s.now_s = 6.0;
        s.altitude_m = Some(2.46);
        m.on_tick(&s, &mut out);
        assert_eq!(m.phase(), Phase::Warmup);
    }

    #[test]
    fn r11_stale_telemetry_takes_a_flying_vehicle_out_as_lost() {
        let mut m = flying();
        let mut s = seen(1.0, Some(hb(Mode::Offboard, true)));
        s.telemetry_age_s = 0.8;
        let mut out = Vec::new();
        m.on_tick(&s, &mut out);
        assert_eq!(m.phase(), Phase::Lost);
        assert!(
            sent(&out).is_empty(),
            "no command to a vehicle we cannot hear"
        );
    }

    #[test]
    fn r12_leaving_offboard_unbidden_is_held_for_the_pilot_with_no_command() {
        let mut m = flying();
        let mut out = Vec::new();
        m.on_tick(&seen(1.0, Some(hb(Mode::Hold, true))), &mut out);
        assert_eq!(m.hold_cause(), Some(HoldCause::Pilot));
        assert!(sent(&out).is_empty());
        // Nothing brings it back but the operator: not a neighbour, not time.
        m.on_membership(2.0, Membership::Rejoin, false, &mut out);
        m.on_tick(&seen(500.0, Some(hb(Mode::Hold, true))), &mut out);
        assert_eq!(m.hold_cause(), Some(HoldCause::Pilot));
        m.on_operator(501.0, VehicleAction::Resume, false, &mut out)
            .unwrap();
        assert_eq!(m.phase(), Phase::Warmup);
    }

    #[test]
    fn r13_back_from_a_loss_in_offboard_it_is_ready_again() {
        let mut m = at(State::Lost);
        let mut out = Vec::new();
        m.on_tick(&seen(1.0, Some(hb(Mode::Offboard, true))), &mut out);
        assert_eq!(m.phase(), Phase::Ready);
        assert!(sent(&out).is_empty());
    }

    #[test]
    fn r14_back_from_a_loss_out_of_offboard_it_stays_out() {
        let mut m = at(State::Lost);
        let mut out = Vec::new();
        m.on_tick(&seen(1.0, Some(hb(Mode::Hold, true))), &mut out);
        assert_eq!(m.hold_cause(), Some(HoldCause::Pilot));
        assert!(
            sent(&out).is_empty(),
            "never switched back to OFFBOARD by itself"
        );
        let mut stale = seen(1.0, Some(hb(Mode::Hold, true)));
        stale.telemetry_age_s = 5.0;
        let mut m = at(State::Lost);
        m.on_tick(&stale, &mut out);
        assert_eq!(m.phase(), Phase::Lost, "waits for telemetry");
    }

    #[test]
    fn r15_a_lone_hold_whose_mode_is_changed_by_someone_else_becomes_the_pilots() {
        let mut m = held(HoldCause::Lone);
        let mut out = Vec::new();
        let mut pos = hb(Mode::Hold, true);
        pos.main_mode = 3;
        pos.mode_name = "POSCTL";
        m.on_tick(&seen(1.0, Some(pos)), &mut out);
        assert_eq!(m.hold_cause(), Some(HoldCause::Pilot));
        m.on_membership(2.0, Membership::Rejoin, false, &mut out);
        assert_eq!(m.phase(), Phase::Holding, "no longer rejoins by itself");
    }

    #[test]
    fn r16_r22_a_law_error_holds_and_retries_with_a_doubling_back_off() {
        let mut m = flying();
        let mut out = Vec::new();
        let mut retries = Vec::new();
        let mut now = 0.0;
        for _ in 0..4 {
            m.on_law_error(now, "condition (8) fails".into(), true, &mut out);
            assert_eq!(m.hold_cause(), Some(HoldCause::LawError));
            m.on_done(
                now,
                Command::SetMode(Mode::Hold),
                &Outcome::Accepted,
                &mut out,
            );
            let start = now;
            while m.phase() == Phase::Holding {
                now += 0.02;
                m.on_tick(&seen(now, Some(hb(Mode::Hold, true))), &mut out);
            }
            retries.push(now - start);
            assert_eq!(m.phase(), Phase::Warmup);
            m.state = State::Flying { since_s: now };
        }
        for (k, r) in retries.iter().enumerate() {
            let want = BACKOFF_FIRST_S * f64::from(1u32 << k);
            assert!(
                (r - want).abs() < 0.05,
                "retry {k} after {r} s, want {want}"
            );
        }
        let errors = out
            .iter()
            .filter(|a| matches!(a, Action::Emit(EventKind::LawError { .. })))
            .count();
        assert_eq!(errors, 4, "one event per error, none per tick");
    }

    #[test]
    fn r17_landing_waits_for_the_ground_then_for_px4s_own_disarm() {
        let mut m = flying();
        m.on_operator(0.0, VehicleAction::Land, true, &mut Vec::new())
            .unwrap();
        let mut out = Vec::new();
        m.on_done(
            0.1,
            Command::SetMode(Mode::Land),
            &Outcome::Accepted,
            &mut out,
        );
        m.on_tick(&seen(0.2, Some(hb(Mode::Land, true))), &mut out);
        assert_eq!(answers(&out), [true]);
        let mut s = seen(5.0, Some(hb(Mode::Land, true)));
        s.landed = Some(Landed::OnGround);
        m.on_tick(&s, &mut out);
        assert_eq!(m.phase(), Phase::Landing);
        s.now_s = 6.0;
        s.heartbeat = Some(hb(Mode::Land, false));
        m.on_tick(&s, &mut out);
        assert_eq!(m.phase(), Phase::Landed);
        assert!(!sent(&out).contains(&Command::Disarm));
    }

    #[test]
    fn r17_a_refused_land_mode_falls_back_to_nav_land() {
        let mut m = flying();
        let mut out = Vec::new();
        m.on_operator(0.0, VehicleAction::Land, true, &mut out)
            .unwrap();
        m.on_done(
            0.1,
            Command::SetMode(Mode::Land),
            &Outcome::Refused("MAV_RESULT_DENIED".into()),
            &mut out,
        );
        assert!(sent(&out).contains(&Command::NavLand));
        m.on_done(0.2, Command::NavLand, &Outcome::Accepted, &mut out);
        assert_eq!(answers(&out), [true]);
    }

    #[test]
    fn r18_a_hold_is_answered_when_the_heartbeat_shows_hold() {
        let mut m = flying();
        let mut out = Vec::new();
        m.on_operator(0.0, VehicleAction::Hold, true, &mut out)
            .unwrap();
        assert_eq!(sent(&out), [Command::SetMode(Mode::Hold)]);
        assert!(answers(&out).is_empty());
        m.on_done(
            0.1,
            Command::SetMode(Mode::Hold),
            &Outcome::Accepted,
            &mut out,
        );
        m.on_tick(&seen(0.5, Some(hb(Mode::Hold, true))), &mut out);
        assert_eq!(answers(&out), [true]);
        // The hold it asked for is not mistaken for a pilot's.
        m.on_tick(&seen(0.6, Some(hb(Mode::Hold, true))), &mut out);
        assert_eq!(m.hold_cause(), Some(HoldCause::Operator));
    }

    #[test]
    fn r19_r20_r21_membership_engages_holds_alone_and_brings_back() {
        let mut m = at(State::Ready);
        let mut out = Vec::new();
        m.on_membership(0.0, Membership::Engage, true, &mut out);
        assert!(m.in_law());
        m.on_membership(1.0, Membership::Lone, true, &mut out);
        assert_eq!(m.hold_cause(), Some(HoldCause::Lone));
        assert_eq!(sent(&out), [Command::SetMode(Mode::Hold)]);
        m.on_membership(2.0, Membership::Rejoin, false, &mut out);
        assert_eq!(m.phase(), Phase::Warmup);
        // An operator's hold does not come back with a neighbour.
        let mut m = held(HoldCause::Operator);
        m.on_membership(2.0, Membership::Rejoin, false, &mut out);
        assert_eq!(m.phase(), Phase::Holding);
    }

    #[test]
    fn r23_a_breach_holds_or_lands_and_only_the_operator_brings_it_back() {
        let mut m = flying();
        let mut out = Vec::new();
        m.on_breach(0.0, "tilt", "tilt 70° > 60°".into(), false, true, &mut out);
        assert_eq!(m.hold_cause(), Some(HoldCause::Safety));
        m.on_membership(1.0, Membership::Rejoin, false, &mut out);
        m.on_tick(&seen(100.0, Some(hb(Mode::Hold, true))), &mut out);
        assert_eq!(m.hold_cause(), Some(HoldCause::Safety));
        let mut m = flying();
        m.on_breach(0.0, "geofence", "x".into(), true, true, &mut out);
        assert_eq!(m.phase(), Phase::Landing);
        assert!(out.iter().any(|a| matches!(a, Action::Emit(EventKind::SafetyBreach { rule, .. }) if rule == "geofence")));
    }

    #[test]
    fn r24_to_r27_operator_commands_apply_only_where_they_mean_something() {
        let mut out = Vec::new();
        assert!(at(State::Connecting)
            .on_operator(0.0, VehicleAction::Hold, false, &mut out)
            .is_err());
        assert!(flying()
            .on_operator(0.0, VehicleAction::Resume, true, &mut out)
            .is_err());
        assert!(at(State::Landed)
            .on_operator(0.0, VehicleAction::Land, false, &mut out)
            .is_err());
        assert!(flying()
            .on_operator(0.0, VehicleAction::Start, true, &mut out)
            .is_err());
        let mut idle = at(State::Idle);
        idle.on_operator(0.0, VehicleAction::Start, false, &mut out)
            .unwrap();
        assert_eq!(idle.phase(), Phase::Warmup);
        let mut idle = at(State::Idle);
        idle.on_operator(0.0, VehicleAction::Land, false, &mut out)
            .unwrap();
        assert_eq!(idle.phase(), Phase::Landed, "never armed: nothing to land");
        // A lone hold becomes the operator's; an operator's or a pilot's is refused again.
        let mut m = held(HoldCause::Lone);
        m.on_operator(0.0, VehicleAction::Hold, false, &mut out)
            .unwrap();
        assert_eq!(m.hold_cause(), Some(HoldCause::Operator));
        assert!(m
            .on_operator(0.0, VehicleAction::Hold, false, &mut out)
            .unwrap_err()
            .contains("holding (operator)"));
        assert!(held(HoldCause::Pilot)
            .on_operator(0.0, VehicleAction::Hold, false, &mut out)
            .is_err());
        // A newer order answers the older one as superseded.
        let mut m = held(HoldCause::Operator);
        out.clear();
        m.on_operator(0.0, VehicleAction::Resume, false, &mut out)
            .unwrap();
        m.on_operator(0.1, VehicleAction::Land, false, &mut out)
            .unwrap();
        assert_eq!(answers(&out), [false]);
        assert_eq!(m.phase(), Phase::Landing);
        // R25 takes a landing back: the operator's resume warms it up for OFFBOARD again.
        m.on_operator(0.2, VehicleAction::Resume, false, &mut out)
            .unwrap();
        assert_eq!(m.phase(), Phase::Warmup);
    }

    #[test]
    fn r28_a_pilots_mode_change_during_the_handover_is_held_for_the_pilot_and_not_retried() {
        let posctl = Heartbeat {
            main_mode: 3,
            sub_mode: 0,
            armed: true,
            age_s: 0.1,
            mode_name: "POSCTL",
        };
        // The operator takes a landing back; a pilot switches to Hold after the OFFBOARD switch
        // was accepted and before the heartbeat showed it.
        let mut m = flying();
        let mut out = Vec::new();
        m.on_operator(0.0, VehicleAction::Land, true, &mut out)
            .unwrap();
        m.on_tick(&seen(0.5, Some(hb(Mode::Land, true))), &mut out);
        m.on_operator(1.0, VehicleAction::Resume, false, &mut out)
            .unwrap();
        m.on_tick(&seen(1.1, Some(hb(Mode::Land, true))), &mut out);
        m.on_tick(&seen(2.5, Some(hb(Mode::Land, true))), &mut out);
        assert_eq!(m.phase(), Phase::Arming);
        m.on_done(
            2.6,
            Command::SetMode(Mode::Offboard),
            &Outcome::Accepted,
            &mut out,
        );
        out.clear();
        m.on_tick(&seen(2.7, Some(hb(Mode::Land, true))), &mut out);
        assert_eq!(
            m.phase(),
            Phase::Arming,
            "its mode before the switch is no one's change"
        );
        m.on_tick(&seen(2.8, Some(hb(Mode::Hold, true))), &mut out);
        assert_eq!(m.hold_cause(), Some(HoldCause::Pilot));
        assert_eq!(
            answers(&out),
            [false],
            "the resume is answered: the pilot has it"
        );
        for k in 0..100 {
            m.on_tick(
                &seen(3.0 + 0.1 * k as f64, Some(hb(Mode::Hold, true))),
                &mut out,
            );
        }
        assert!(
            sent(&out).is_empty(),
            "nothing switched back over the pilot: {out:?}"
        );
        assert_eq!(m.hold_cause(), Some(HoldCause::Pilot));

        // Once OFFBOARD was shown, leaving it while arming is the pilot's too.
        let mut m = at(State::Warmup { since_s: 0.0 });
        out.clear();
        m.on_tick(&seen(1.5, Some(hb(Mode::Hold, false))), &mut out);
        m.on_done(
            1.6,
            Command::SetMode(Mode::Offboard),
            &Outcome::Accepted,
            &mut out,
        );
        m.on_tick(&seen(1.7, Some(hb(Mode::Offboard, false))), &mut out);
        assert_eq!(sent(&out).last(), Some(&Command::Arm));
        m.on_tick(&seen(1.8, Some(hb(Mode::Hold, false))), &mut out);
        assert_eq!(m.hold_cause(), Some(HoldCause::Pilot));

        // During the warm-up, before any switch: the pilot's as well.
        let mut m = at(State::Warmup { since_s: 0.0 });
        out.clear();
        m.on_tick(&seen(0.1, Some(hb(Mode::Hold, true))), &mut out);
        m.on_tick(&seen(0.2, Some(posctl)), &mut out);
        assert_eq!(m.hold_cause(), Some(HoldCause::Pilot));
        assert!(sent(&out).is_empty());
    }

    #[test]
    fn r28_the_late_arrival_of_its_own_hold_is_not_a_pilots_change() {
        let mut m = flying();
        let mut out = Vec::new();
        m.on_membership(0.0, Membership::Lone, true, &mut out);
        assert_eq!(sent(&out), [Command::SetMode(Mode::Hold)]);
        m.on_membership(0.1, Membership::Rejoin, true, &mut out);
        assert_eq!(m.phase(), Phase::Warmup);
        m.on_tick(&seen(0.2, Some(hb(Mode::Offboard, true))), &mut out);
        assert_eq!(
            m.phase(),
            Phase::Warmup,
            "R5 does not take the OFFBOARD shown for ready while its own Hold is on its way"
        );
        m.on_tick(&seen(0.6, Some(hb(Mode::Hold, true))), &mut out);
        assert_eq!(m.phase(), Phase::Warmup, "its own Hold, shown late");
        assert_eq!(m.hold_cause(), None);
        out.clear();
        m.on_tick(&seen(1.6, Some(hb(Mode::Hold, true))), &mut out);
        assert_eq!(m.phase(), Phase::Arming);
        assert_eq!(sent(&out), [Command::SetMode(Mode::Offboard)]);

        // Ready (the OFFBOARD shown was current), then its own earlier Hold shows: back to the
        // warm-up, not held for a pilot.
        let mut m = flying();
        out.clear();
        m.on_membership(0.0, Membership::Lone, true, &mut out);
        m.on_membership(0.1, Membership::Rejoin, true, &mut out);
        m.state = State::Ready;
        m.on_tick(&seen(0.5, Some(hb(Mode::Hold, true))), &mut out);
        assert_eq!(m.phase(), Phase::Warmup);
        assert_eq!(m.hold_cause(), None);
    }
}
