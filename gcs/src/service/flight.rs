//! The flight sequence of one vehicle, as PX4 wants it: wait for its heartbeat, ask for the
//! position and attitude streams, wait until it is ready (PX4 SITL streams attitude only once its
//! estimator has aligned), stream setpoints for a while, switch to offboard, arm, and hand it to
//! the control tick; later, hold or land it and disarm it on the ground. Every command is
//! acknowledged or retried, every refusal reported (the vehicle's STATUSTEXT says why).
//!
//! The control task moves a vehicle's phase for an operator's command (hold, resume, land,
//! start) and hands this task an [`Order`]; the sequence answers it with the results of the
//! commands it sent for it, so the API can report each COMMAND_ACK.

use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use mavlink::dialects::common::MavCmd;
use tokio::sync::{mpsc, oneshot};

use super::events::{EventKind, Events};
use super::fleet::{Fleet, Phase};
use super::handle::{CommandOutcome, CommandResult, VehicleAction};
use super::link::{CommandError, Link};
use super::telemetry::{px4_mode_name, Store};

/// An operator's command, to be answered once its MAVLink commands were acknowledged.
#[derive(Debug)]
pub struct Order {
    pub action: VehicleAction,
    pub reply: oneshot::Sender<CommandOutcome>,
}

const ATTITUDE_QUATERNION_ID: f32 = 31.0;
const LOCAL_POSITION_NED_ID: f32 = 32.0;
const EXTENDED_SYS_STATE_ID: f32 = 245.0;
const PX4_MAIN_AUTO: u8 = 4;
const PX4_MAIN_OFFBOARD: u8 = 6;
const PX4_SUB_LOITER: u8 = 3;
const PX4_SUB_LAND: u8 = 6;
const MAV_LANDED_STATE_ON_GROUND: u8 = 1;
const MAV_LANDED_STATE_IN_AIR: u8 = 2;
/// Longest a takeoff to PX4's MIS_TAKEOFF_ALT may take, arming included.
pub const TAKEOFF_TIMEOUT: Duration = Duration::from_secs(40);
/// How long a vehicle about to take off waits for its first EXTENDED_SYS_STATE.
const LANDED_STATE_WAIT: Duration = Duration::from_secs(3);
/// The climb counts as over when the altitude moved less than this over [`SETTLE`].
const SETTLED_M: f64 = 0.03;
const SETTLE: Duration = Duration::from_millis(500);
/// How long a mode or arming change may take to show in the heartbeat.
const CONFIRM_TIMEOUT: Duration = Duration::from_secs(3);
const POLL: Duration = Duration::from_millis(50);
const ARMING_ATTEMPTS: u32 = 3;

/// The timing of the sequence.
#[derive(Debug, Clone)]
pub struct FlightParams {
    pub telemetry_rate_hz: f64,
    pub warmup_s: f64,
    pub command_timeout_s: f64,
    pub command_retries: u32,
    pub ready_timeout_s: f64,
    pub stale_after_s: f64,
    pub land_timeout_s: f64,
    /// Fly as soon as ready; otherwise wait in `Idle` for a start order.
    pub autostart: bool,
    /// Take a vehicle that is on the ground off with PX4's Takeoff mode before OFFBOARD.
    pub takeoff: bool,
}

/// What a flight task needs.
pub struct FlightCtx {
    pub link: Arc<Link>,
    pub store: Arc<Store>,
    pub fleet: Arc<Fleet>,
    pub events: Arc<Events>,
    pub params: FlightParams,
    /// The commands sent for the order being served, with their results.
    log: Mutex<Vec<CommandResult>>,
}

impl FlightCtx {
    pub fn new(
        link: Arc<Link>,
        store: Arc<Store>,
        fleet: Arc<Fleet>,
        events: Arc<Events>,
        params: FlightParams,
    ) -> Self {
        Self {
            link,
            store,
            fleet,
            events,
            params,
            log: Mutex::new(Vec::new()),
        }
    }

    fn j(&self) -> usize {
        self.link.index
    }

    fn name(&self) -> &str {
        &self.link.name
    }

    fn emit(&self, kind: EventKind) {
        self.events.emit(Some(self.name()), kind);
    }

    async fn command(&self, cmd: MavCmd, params: [f32; 7]) -> Result<(), CommandError> {
        let r = self
            .link
            .command(
                cmd,
                params,
                self.params.command_retries.max(1),
                Duration::from_secs_f64(self.params.command_timeout_s),
            )
            .await;
        let result = match &r {
            Ok(()) => "MAV_RESULT_ACCEPTED".to_string(),
            Err(CommandError::Refused { result, .. }) => result.clone(),
            Err(CommandError::Timeout { attempts, .. }) => {
                format!("no COMMAND_ACK after {attempts} attempts")
            }
            Err(CommandError::NoPeer { .. }) => "no peer yet".to_string(),
        };
        let entry = CommandResult {
            command: format!("{cmd:?}"),
            result: result.clone(),
        };
        self.log
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .push(entry);
        self.emit(EventKind::CommandResult {
            command: format!("{cmd:?}"),
            result,
        });
        if let Err(e) = &r {
            self.emit(EventKind::CommandFailed {
                command: format!("{cmd:?}"),
                reason: e.to_string(),
            });
        }
        r
    }

    /// Answers `order` (if one is pending) with the commands sent since it was taken.
    fn answer(&self, order: &mut Option<Order>, ok: bool, reason: Option<String>) {
        if let Some(o) = order.take() {
            let results = std::mem::take(&mut *self.log.lock().unwrap_or_else(|p| p.into_inner()));
            let _ = o.reply.send(CommandOutcome {
                vehicle: self.name().to_string(),
                action: o.action,
                ok,
                phase: self.fleet.phase(self.j()),
                results,
                reason,
            });
        }
    }

    /// Takes the newest order waiting; an older one still pending is answered as superseded.
    fn take_order(&self, orders: &mut mpsc::Receiver<Order>, pending: &mut Option<Order>) {
        while let Ok(o) = orders.try_recv() {
            if pending.is_some() {
                self.answer(pending, false, Some("superseded by a newer command".into()));
            }
            self.log.lock().unwrap_or_else(|p| p.into_inner()).clear();
            *pending = Some(o);
        }
    }

    async fn set_mode(&self, main: u8, sub: u8) -> Result<(), String> {
        self.command(
            MavCmd::MAV_CMD_DO_SET_MODE,
            [1.0, main as f32, sub as f32, 0.0, 0.0, 0.0, 0.0],
        )
        .await
        .map_err(|e| e.to_string())?;
        let want = px4_mode_name(main, sub);
        let ok = self
            .wait_for(CONFIRM_TIMEOUT, |s| {
                s.heartbeat.is_some_and(|h| {
                    h.value.px4_main_mode() == main
                        && (main != PX4_MAIN_AUTO || h.value.px4_sub_mode() == sub)
                })
            })
            .await;
        if ok {
            self.emit(EventKind::ModeChanged { mode: want.into() });
            Ok(())
        } else {
            let reason = format!(
                "mode {want} accepted but not shown in the heartbeat within {} s",
                CONFIRM_TIMEOUT.as_secs()
            );
            self.emit(EventKind::CommandFailed {
                command: "MAV_CMD_DO_SET_MODE".into(),
                reason: reason.clone(),
            });
            Err(reason)
        }
    }

    fn armed(&self) -> bool {
        self.store
            .get(self.j())
            .heartbeat
            .is_some_and(|h| h.value.armed())
    }

    async fn arm(&self, arm: bool) -> Result<(), String> {
        self.command(
            MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
            [if arm { 1.0 } else { 0.0 }, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
        )
        .await
        .map_err(|e| e.to_string())?;
        if self
            .wait_for(CONFIRM_TIMEOUT, |s| {
                s.heartbeat.is_some_and(|h| h.value.armed() == arm)
            })
            .await
        {
            Ok(())
        } else {
            Err(format!(
                "{} accepted but not shown in the heartbeat",
                if arm { "arming" } else { "disarming" }
            ))
        }
    }

    /// Polls the vehicle's telemetry until `pred` holds or `timeout` passes.
    async fn wait_for(
        &self,
        timeout: Duration,
        pred: impl Fn(&super::telemetry::VehicleTelemetry) -> bool,
    ) -> bool {
        let until = Instant::now() + timeout;
        loop {
            if pred(&self.store.get(self.j())) {
                return true;
            }
            if Instant::now() >= until {
                return false;
            }
            tokio::time::sleep(POLL).await;
        }
    }

    fn telemetry_fresh(&self) -> bool {
        let t = self.store.get(self.j());
        let now = Instant::now();
        let fresh = |at: Instant| {
            now.saturating_duration_since(at).as_secs_f64() < self.params.stale_after_s
        };
        t.position_local_m.is_some_and(|p| fresh(p.at)) && t.attitude.is_some_and(|a| fresh(a.at))
    }

    async fn request_streams(&self) {
        let interval_us = (1e6 / self.params.telemetry_rate_hz).round() as f32;
        for id in [ATTITUDE_QUATERNION_ID, LOCAL_POSITION_NED_ID] {
            // A refusal is reported and survivable: PX4 streams both by default.
            let _ = self
                .command(
                    MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL,
                    [id, interval_us, 0.0, 0.0, 0.0, 0.0, 0.0],
                )
                .await;
        }
        let _ = self
            .command(
                MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL,
                [EXTENDED_SYS_STATE_ID, 1e6, 0.0, 0.0, 0.0, 0.0, 0.0],
            )
            .await;
    }

    async fn land(&self, order: &mut Option<Order>) {
        self.emit(EventKind::Landing);
        let mut ok = self.set_mode(PX4_MAIN_AUTO, PX4_SUB_LAND).await.is_ok();
        if !ok {
            // NAV_LAND is the generic way when the mode switch is refused.
            ok = self
                .command(
                    MavCmd::MAV_CMD_NAV_LAND,
                    [0.0, 0.0, 0.0, f32::NAN, f32::NAN, f32::NAN, f32::NAN],
                )
                .await
                .is_ok();
        }
        self.answer(
            order,
            ok,
            (!ok).then(|| "the vehicle accepted neither Land mode nor NAV_LAND".into()),
        );
        let landed = self
            .wait_for(Duration::from_secs_f64(self.params.land_timeout_s), |t| {
                t.landed_state == Some(MAV_LANDED_STATE_ON_GROUND)
                    || t.heartbeat.is_some_and(|h| !h.value.armed())
            })
            .await;
        if !landed {
            self.emit(EventKind::CommandFailed {
                command: "land".into(),
                reason: format!("not on the ground after {} s", self.params.land_timeout_s),
            });
            self.fleet.set(self.j(), Phase::Failed);
            return;
        }
        self.emit(EventKind::Landed);
        // PX4 disarms by itself after landing; give it a moment before asking.
        if !self
            .wait_for(Duration::from_secs(3), |t| {
                t.heartbeat.is_some_and(|h| !h.value.armed())
            })
            .await
        {
            let _ = self.arm(false).await;
        }
        if !self.armed() {
            self.emit(EventKind::Disarmed);
        }
        self.fleet.set(self.j(), Phase::Landed);
    }

    fn in_offboard_armed(&self) -> bool {
        self.store
            .get(self.j())
            .heartbeat
            .is_some_and(|h| h.value.armed() && h.value.px4_main_mode() == PX4_MAIN_OFFBOARD)
    }

    fn on_ground(&self) -> bool {
        self.store.get(self.j()).landed_state == Some(MAV_LANDED_STATE_ON_GROUND)
    }

    /// PX4's own takeoff, as a ground station does it: arm, MAV_CMD_NAV_TAKEOFF with every
    /// parameter NaN (PX4 climbs to MIS_TAKEOFF_ALT above where it is, 2.5 m by default, and
    /// holds there), then wait for Hold in the air and for the climb to settle. Engaging the
    /// formation law on the ground instead leaves a vehicle stuck there: the ground holds its
    /// attitude while the law's rate setpoints saturate (seen on PX4 SIH).
    async fn take_off(&self) -> Result<(), String> {
        let until = Instant::now() + TAKEOFF_TIMEOUT;
        if !self.armed() {
            self.arm(true).await?;
        }
        self.command(MavCmd::MAV_CMD_NAV_TAKEOFF, [f32::NAN; 7])
            .await
            .map_err(|e| e.to_string())?;
        let left = || until.saturating_duration_since(Instant::now());
        let airborne_hold = self
            .wait_for(left(), |t| {
                t.landed_state == Some(MAV_LANDED_STATE_IN_AIR)
                    && t.heartbeat.is_some_and(|h| {
                        h.value.px4_main_mode() == PX4_MAIN_AUTO
                            && h.value.px4_sub_mode() == PX4_SUB_LOITER
                    })
            })
            .await;
        if !airborne_hold {
            let mode = self
                .store
                .get(self.j())
                .heartbeat
                .map_or("-", |h| h.value.mode_name());
            return Err(format!(
                "takeoff did not end in Hold in the air within {} s (mode {mode})",
                TAKEOFF_TIMEOUT.as_secs()
            ));
        }
        // PX4 enters Hold a little below the target and climbs on: wait until it stops.
        let mut last = self.altitude_m();
        loop {
            tokio::time::sleep(SETTLE).await;
            let now = self.altitude_m();
            if let (Some(a), Some(b)) = (last, now) {
                if (a - b).abs() < SETTLED_M {
                    self.emit(EventKind::Info {
                        text: format!("took off: holding {b:.1} m above its local origin"),
                    });
                    return Ok(());
                }
            }
            if left().is_zero() {
                return Err("the climb after takeoff did not settle".into());
            }
            last = now;
        }
    }

    /// Height above the local origin (−z of LOCAL_POSITION_NED), m.
    fn altitude_m(&self) -> Option<f64> {
        self.store
            .get(self.j())
            .position_local_m
            .map(|p| -p.value.z)
    }

    async fn offboard_and_arm(&self) -> Result<(), String> {
        self.set_mode(PX4_MAIN_OFFBOARD, 0).await?;
        if !self.armed() {
            self.arm(true).await?;
        }
        Ok(())
    }
}

/// Runs a vehicle's sequence until the service stops.
pub async fn run(ctx: FlightCtx, mut orders: mpsc::Receiver<Order>) {
    let j = ctx.j();
    let mut arming_failures = 0;
    let mut last_wait_note = Instant::now();
    let mut order: Option<Order> = None;
    loop {
        ctx.take_order(&mut orders, &mut order);
        let phase = ctx.fleet.phase(j);
        if ctx.fleet.land_requested(j) && phase == Phase::Idle {
            // Never armed: nothing to land.
            ctx.fleet.transition(j, Phase::Idle, Phase::Landed);
            ctx.answer(&mut order, true, Some("was not flying".into()));
            continue;
        }
        if ctx.fleet.land_requested(j) && phase.airborne_possible() && phase != Phase::Landing {
            ctx.fleet.set(j, Phase::Landing);
            continue;
        }
        match phase {
            Phase::Connecting => {
                if ctx.store.get(j).heartbeat.is_some() {
                    ctx.fleet
                        .transition(j, Phase::Connecting, Phase::WaitingReady);
                    ctx.request_streams().await;
                    continue;
                }
                if last_wait_note.elapsed() > Duration::from_secs(10) {
                    last_wait_note = Instant::now();
                    tracing::info!(
                        "{}: still waiting for a heartbeat on {}",
                        ctx.name(),
                        ctx.link.address
                    );
                }
                tokio::time::sleep(POLL).await;
            }
            Phase::WaitingReady => wait_ready(&ctx).await,
            Phase::Idle => tokio::time::sleep(POLL).await,
            Phase::Warmup if ctx.params.takeoff && ctx.on_ground() => {
                ctx.fleet.transition(j, Phase::Warmup, Phase::TakingOff);
            }
            // Whether it stands on the ground decides the takeoff: wait for EXTENDED_SYS_STATE
            // (asked for at 1 Hz) rather than take "not heard yet" for "in the air".
            Phase::Warmup
                if ctx.params.takeoff
                    && ctx.store.get(j).landed_state.is_none()
                    && ctx.fleet.get(j).since.elapsed() < LANDED_STATE_WAIT =>
            {
                tokio::time::sleep(POLL).await;
            }

            Phase::TakingOff => match ctx.take_off().await {
                Ok(()) => {
                    arming_failures = 0;
                    ctx.fleet.transition(j, Phase::TakingOff, Phase::Warmup);
                }
                Err(reason) => {
                    arming_failures += 1;
                    ctx.emit(EventKind::CommandFailed {
                        command: "takeoff".into(),
                        reason: reason.clone(),
                    });
                    if arming_failures >= ARMING_ATTEMPTS {
                        ctx.fleet.transition(j, Phase::TakingOff, Phase::Failed);
                        ctx.answer(&mut order, false, Some(reason));
                    } else {
                        // Try again from the start: disarm if it never left the ground.
                        if ctx.on_ground() && ctx.armed() {
                            let _ = ctx.arm(false).await;
                        }
                        ctx.fleet.transition(j, Phase::TakingOff, Phase::Warmup);
                    }
                }
            },
            Phase::Warmup => {
                let until = Instant::now() + Duration::from_secs_f64(ctx.params.warmup_s);
                while Instant::now() < until
                    && !ctx.in_offboard_armed()
                    && ctx.fleet.phase(j) == Phase::Warmup
                {
                    tokio::time::sleep(POLL).await;
                }
                if ctx.in_offboard_armed() {
                    // Back from Lost with PX4 in OFFBOARD again (v1.15 returns to it when
                    // setpoints resume): it is flying the hover setpoints open-loop, so
                    // straight back into the law.
                    if ctx.fleet.transition(j, Phase::Warmup, Phase::Ready) {
                        ctx.answer(&mut order, true, None);
                    }
                } else {
                    ctx.fleet.transition(j, Phase::Warmup, Phase::Arming);
                }
            }
            Phase::Arming => match ctx.offboard_and_arm().await {
                Ok(()) => {
                    arming_failures = 0;
                    ctx.fleet.transition(j, Phase::Arming, Phase::Ready);
                    ctx.answer(&mut order, true, None);
                }
                Err(reason) => {
                    arming_failures += 1;
                    if arming_failures >= ARMING_ATTEMPTS {
                        ctx.emit(EventKind::CommandFailed {
                            command: "offboard and arm".into(),
                            reason: format!("giving up after {arming_failures} attempts: {reason}"),
                        });
                        ctx.fleet.transition(j, Phase::Arming, Phase::Failed);
                        ctx.answer(&mut order, false, Some(reason));
                    } else {
                        ctx.fleet.transition(j, Phase::Arming, Phase::Warmup);
                    }
                }
            },
            Phase::Lost => {
                if ctx.telemetry_fresh() {
                    ctx.emit(EventKind::Back);
                    ctx.fleet.transition(j, Phase::Lost, Phase::Warmup);
                } else {
                    tokio::time::sleep(POLL).await;
                }
            }
            Phase::Holding => {
                let offboard = ctx
                    .store
                    .get(j)
                    .heartbeat
                    .is_some_and(|h| h.value.px4_main_mode() == PX4_MAIN_OFFBOARD);
                if offboard {
                    let r = ctx.set_mode(PX4_MAIN_AUTO, PX4_SUB_LOITER).await;
                    let failed = r.as_ref().err().cloned();
                    ctx.answer(&mut order, r.is_ok(), failed);
                } else {
                    ctx.answer(&mut order, true, None);
                }
                tokio::time::sleep(POLL * 4).await;
            }
            Phase::Landing => ctx.land(&mut order).await,
            Phase::Ready | Phase::Flying | Phase::Landed | Phase::Failed => {
                if matches!(phase, Phase::Landed | Phase::Failed) && order.is_some() {
                    ctx.answer(
                        &mut order,
                        false,
                        Some(format!("{} is {}", ctx.name(), phase.name())),
                    );
                }
                tokio::time::sleep(POLL).await
            }
        }
    }
}

/// Waits for fresh position and attitude, asking for the streams again half-way, and gives up
/// with the reason after the readiness timeout.
async fn wait_ready(ctx: &FlightCtx) {
    let j = ctx.j();
    let until = Instant::now() + Duration::from_secs_f64(ctx.params.ready_timeout_s);
    let mut asked_again = false;
    loop {
        if ctx.fleet.land_requested(j) {
            ctx.fleet.transition(j, Phase::WaitingReady, Phase::Landed);
            return;
        }
        if ctx.telemetry_fresh() {
            ctx.emit(EventKind::Ready);
            let next = if ctx.params.autostart {
                Phase::Warmup
            } else {
                Phase::Idle
            };
            ctx.fleet.transition(j, Phase::WaitingReady, next);
            return;
        }
        if !asked_again
            && until
                .saturating_duration_since(Instant::now())
                .as_secs_f64()
                < ctx.params.ready_timeout_s / 2.0
        {
            asked_again = true;
            ctx.request_streams().await;
        }
        if Instant::now() >= until {
            let t = ctx.store.get(j);
            ctx.emit(EventKind::CommandFailed {
                command: "wait for readiness".into(),
                reason: format!(
                    "no fresh position and attitude after {} s (position {}, attitude {})",
                    ctx.params.ready_timeout_s,
                    if t.position_local_m.is_some() {
                        "seen"
                    } else {
                        "never seen"
                    },
                    if t.attitude.is_some() {
                        "seen"
                    } else {
                        "never seen"
                    }
                ),
            });
            ctx.fleet.transition(j, Phase::WaitingReady, Phase::Failed);
            return;
        }
        tokio::time::sleep(POLL).await;
    }
}
