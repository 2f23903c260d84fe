//! `gcs agent --config FILE --vehicle NAME`: one vehicle's law as a process next to its
//! autopilot (docs/design.md §17), as a companion computer would run it. One MAVLink link to its
//! own vehicle, the whole formation's law built from the same configuration as `gcs run`, its
//! neighbours' law states over a Zenoh peer session, law time from an epoch every agent of the
//! fleet shares.
//!
//! What it reuses of the service, for one vehicle: the link (`service::link`: socket, GCS
//! heartbeat, receive path, signing), the telemetry store, the flight sequence
//! (`service::machine`: ready, warm-up, offboard and arming, hold on stale telemetry, land),
//! the command queue with its acks and retries, the safety guard on its own vehicle, the event
//! log, and the setpoint's shaping and encoding. What is its own: the membership (it engages
//! when its vehicle is ready, with whichever neighbours it hears), law time from the epoch, and
//! the law stepped by `agent::step::Agent`, which only [`LawSide`] calls.

use std::path::PathBuf;
use std::sync::atomic::{AtomicU8, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use anyhow::Context;
use clap::Args;
use hdrhistogram::Histogram;
use mavlink::dialects::common::MavResult;
use nalgebra::Vector3;
use serde::Serialize;

use super::{check, Exit, DURATION, LAND_TIMEOUT};
use crate::agent::clock::{ClockRefused, ClockSync};
use crate::agent::plan::{AgentPlan, FleetMode, PlanDropped, Switch};
use crate::agent::state::{check_id, ClockEcho, LawState};
use crate::agent::step::{Agent, AgentError};
use crate::agent::transport::{
    StateTransport, TransportError, ZenohEndpoints, ZenohMode, ZenohTransport,
};
use crate::law::{FormationLaw, LawError, Measurement, Quat};
use crate::service::commands::{command_message, CommandQueue};
use crate::service::config::{check_session, is_tcp_endpoint, Range};
use crate::service::events::{EventKind, Events};
use crate::service::guard::{Breach, Guard, GuardInput};
use crate::service::handle::VehicleAction;
use crate::service::link::Link;
use crate::service::machine::{
    self, Action, Command, HoldCause, Machine, Membership, Mode, Outcome, Phase, Timing,
};
use crate::service::outbox::{setpoint_message, Setpoint};
use crate::service::telemetry::{Store, VehicleSnapshot};
use crate::service::tick::{airborne_phase, NEUTRAL_AFTER_LAW_S};
use crate::service::{process_cpu_s, Config};

type V3 = Vector3<f64>;

/// Options of `gcs agent`.
#[derive(Debug, Args)]
pub struct AgentArgs {
    /// The flight configuration (TOML) of the whole formation, the same file for every agent
    /// of the fleet: vehicles and links, graph, offsets, gains, rate, reference.
    #[arg(long)]
    pub config: PathBuf,
    /// The vehicle this agent flies: a `[[vehicle]] name` of the configuration. Its link is the
    /// one the configuration gives it; the others' links are not opened.
    #[arg(long, value_name = "NAME")]
    pub vehicle: String,
    /// Law time zero, s since the UNIX epoch (UTC). Every agent of a fleet must be given the
    /// same value: law time is this machine's clock less the epoch, so agents on one machine
    /// agree on it, and across machines their clocks must agree (NTP or PTP), to well under a
    /// tick. Before the epoch the vehicle waits, armed in OFFBOARD on hover setpoints.
    /// Default: the configuration's `decentralised.epoch_unix_s`.
    #[arg(long, value_name = "S")]
    pub epoch_unix_s: Option<f64>,
    /// How the Zenoh session joins: `peer` talks directly to the agents it listens for or
    /// connects to (no scouting: every connection is explicit); `client` talks only to the
    /// router it connects to (`gcs router --listen tcp/IP:PORT`, or `zenohd`), which forwards
    /// each state to the agents subscribed to it. A client listens on nothing.
    /// Default: peer, or the configuration's `[decentralised.agents.<vehicle>]` when none of
    /// `--zenoh-mode`, `--listen`, `--connect` is given (the three replace it as a whole).
    #[arg(long, value_enum, value_name = "MODE")]
    pub zenoh_mode: Option<ZenohMode>,
    /// A Zenoh endpoint this agent listens on, `tcp/IP:PORT` (repeatable; peer mode only).
    /// Without scouting every agent must listen or connect explicitly.
    #[arg(long, value_name = "ENDPOINT")]
    pub listen: Vec<String>,
    /// A Zenoh endpoint to connect to, `tcp/IP:PORT`: a neighbour's `--listen` in peer mode,
    /// the router's in client mode (repeatable). An agent hears only its neighbours' states
    /// and the plan, so in peer mode it needs a connection to each neighbour (either way) and
    /// to the station.
    #[arg(long, value_name = "ENDPOINT")]
    pub connect: Vec<String>,
    /// The fleet id of the keys, `formation/<fleet>/<vehicle>/state`: 1-32 of [A-Za-z0-9_-]
    /// (default: the configuration's `decentralised.fleet`, else "fleet").
    #[arg(long, value_name = "ID")]
    pub fleet: Option<String>,
    /// A neighbour whose newest state is older than this (law time) is left out of the law
    /// until it is heard again, s, in (0, 60] (default: five ticks of the configuration's rate).
    #[arg(long, value_name = "S")]
    pub neighbour_max_age_s: Option<f64>,
    /// Land and exit after this many seconds, in (0, 1e7] (default: fly until SIGINT or
    /// SIGTERM, which land too; a second one exits at once).
    #[arg(long, value_name = "S")]
    pub duration_s: Option<f64>,
    /// Land when law time reaches this, s, in (0, 1e7]: given to every agent of a fleet, the
    /// whole fleet leaves the law in the same tick (with `--duration-s` each agent counts from
    /// its own start).
    #[arg(long, value_name = "S")]
    pub land_at_law_s: Option<f64>,
    /// Longest the landing may take before the agent exits with status 4, s, in (0, 86400].
    #[arg(long, default_value_t = 60.0, value_name = "S")]
    pub land_timeout_s: f64,
    /// Adds S to this machine's clock as the agent reads it, in [-10, 10]: a test of the clock
    /// offset estimation (docs/design.md §17.2), which the agent's neighbours then measure and
    /// the fleet corrects; 0 in a real flight.
    #[arg(
        long,
        default_value_t = 0.0,
        value_name = "S",
        allow_hyphen_values = true
    )]
    pub clock_skew_s: f64,
    /// Write the run's figures (ticks, law step time, CPU, each neighbour's apparent clock
    /// offset plus latency and its missing spells) as JSON to FILE at the end.
    #[arg(long, value_name = "FILE")]
    pub stats_json: Option<PathBuf>,
}

/// Accepted `--epoch-unix-s`: after 1970, before about the year 5000.
const EPOCH: Range = crate::service::config::EPOCH_UNIX_S;
/// The fleet id without `--fleet` or a `[decentralised]` section.
const DEFAULT_FLEET: &str = "fleet";
/// Accepted `--neighbour-max-age-s`.
const MAX_AGE: Range = Range::above(0.0, 60.0);
/// Accepted `--clock-skew-s`: what a test needs, far less than any epoch.
const CLOCK_SKEW: Range = Range::closed(-10.0, 10.0);
/// Neighbour ages allowed by default, in ticks.
const DEFAULT_MAX_AGE_TICKS: f64 = 5.0;

impl AgentArgs {
    /// Range-checks every number and the endpoints before anything starts.
    pub fn validate(&self) -> anyhow::Result<()> {
        if let Some(e) = self.epoch_unix_s {
            check("--epoch-unix-s", e, EPOCH)?;
        }
        if let Some(a) = self.neighbour_max_age_s {
            check("--neighbour-max-age-s", a, MAX_AGE)?;
        }
        if let Some(d) = self.duration_s {
            check("--duration-s", d, DURATION)?;
        }
        if let Some(t) = self.land_at_law_s {
            check("--land-at-law-s", t, DURATION)?;
        }
        check("--land-timeout-s", self.land_timeout_s, LAND_TIMEOUT)?;
        check("--clock-skew-s", self.clock_skew_s, CLOCK_SKEW)?;
        if let Some(f) = &self.fleet {
            check_id(f).map_err(|e| anyhow::anyhow!("--fleet: {e}"))?;
        }
        for (option, list) in [("--listen", &self.listen), ("--connect", &self.connect)] {
            for e in list {
                if !is_tcp_endpoint(e) {
                    anyhow::bail!("{option} {e:?}: expected tcp/IP:PORT (this build has TCP only)");
                }
            }
        }
        if self.session_given() {
            let client = self.zenoh_mode == Some(ZenohMode::Client);
            check_session(client, &self.listen, &self.connect).map_err(|why| {
                if client {
                    anyhow::anyhow!("--zenoh-mode client: {why} (--connect, no --listen)")
                } else {
                    anyhow::anyhow!("--listen/--connect: {why}")
                }
            })?;
        }
        Ok(())
    }

    /// Whether the command line gives the Zenoh session (else the configuration does).
    fn session_given(&self) -> bool {
        self.zenoh_mode.is_some() || !self.listen.is_empty() || !self.connect.is_empty()
    }

    /// The Zenoh session: the command line's, else the configuration's
    /// `[decentralised.agents.<vehicle>]` (checked when it was loaded).
    pub fn session(&self, cfg: &Config) -> anyhow::Result<ZenohEndpoints> {
        if self.session_given() {
            return Ok(ZenohEndpoints {
                mode: self.zenoh_mode.unwrap_or_default(),
                listen: self.listen.clone(),
                connect: self.connect.clone(),
            });
        }
        let entry = cfg
            .decentralised
            .as_ref()
            .and_then(|d| d.agents.get(&self.vehicle));
        match entry {
            Some(a) => Ok(ZenohEndpoints {
                mode: if a.client {
                    ZenohMode::Client
                } else {
                    ZenohMode::Peer
                },
                listen: a.listen.clone(),
                connect: a.connect.clone(),
            }),
            None => anyhow::bail!(
                "no Zenoh endpoint: give --listen tcp/IP:PORT and/or --connect tcp/IP:PORT, or \
                 [decentralised.agents.{}] in the configuration (scouting is off, so an agent \
                 without either hears nobody)",
                self.vehicle
            ),
        }
    }

    /// The fleet id and the epoch: the flags, else the configuration's `[decentralised]`
    /// section (already checked when it was loaded).
    pub fn fleet_and_epoch(&self, cfg: &Config) -> anyhow::Result<(String, f64)> {
        let d = cfg.decentralised.as_ref();
        let fleet = self
            .fleet
            .clone()
            .or_else(|| d.map(|d| d.fleet.clone()))
            .unwrap_or_else(|| DEFAULT_FLEET.to_string());
        let epoch = self
            .epoch_unix_s
            .or_else(|| d.map(|d| d.epoch_unix_s))
            .ok_or_else(|| {
                anyhow::anyhow!(
                    "no epoch: give --epoch-unix-s S or decentralised.epoch_unix_s in the \
                     configuration (every agent of a fleet and its station need the same one)"
                )
            })?;
        Ok((fleet, epoch))
    }
}

/// The vehicle's index in the configuration, or an error listing the names there are.
pub fn vehicle_index(cfg: &Config, name: &str) -> anyhow::Result<usize> {
    cfg.vehicles
        .iter()
        .position(|v| v.name == name)
        .ok_or_else(|| {
            let names: Vec<&str> = cfg.vehicles.iter().map(|v| v.name.as_str()).collect();
            anyhow::anyhow!(
                "--vehicle {name:?} is not in the configuration; its vehicles are: {}",
                names.join(", ")
            )
        })
}

/// Seconds since the UNIX epoch now, by this machine's clock.
fn unix_now_s() -> f64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0.0, |d| d.as_secs_f64())
}

fn unix_now_ns() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as u64)
}

fn histogram() -> Histogram<u64> {
    // 1 µs to 1000 s at three significant digits.
    Histogram::new_with_bounds(1, 1_000_000_000, 3).expect("static bounds are valid")
}

/// What one neighbour's messages tell of the clocks: the receiver's clock at arrival less the
/// sender's at publication, which is the clock offset between the two machines plus the
/// one-way latency (on one machine the offset is zero and it is the latency).
#[derive(Debug, Clone)]
struct ClockSeen {
    apparent_us: Histogram<u64>,
    /// Arrivals that came before their publication by the receiver's clock (an offset larger
    /// than the latency, the other way), not in the histogram.
    negative: u64,
    /// The smallest value seen, µs, signed.
    min_us: i64,
}

impl ClockSeen {
    fn new() -> Self {
        Self {
            apparent_us: histogram(),
            negative: 0,
            min_us: i64::MAX,
        }
    }

    fn record(&mut self, recv_ns: u64, sent_ns: u64) {
        let d_us = (recv_ns as i128 - sent_ns as i128) / 1000;
        let d_us = d_us.clamp(i64::MIN as i128, i64::MAX as i128) as i64;
        self.min_us = self.min_us.min(d_us);
        if d_us < 0 {
            self.negative += 1;
        } else {
            self.apparent_us.saturating_record(d_us.max(1) as u64);
        }
    }
}

/// The agent's clock: this machine's, shifted by `--clock-skew-s`, corrected by the clock
/// offset estimation (`agent::clock`, docs/design.md §17.2). Law time and every timestamp the
/// agent sends or takes are read from it.
struct AgentClock {
    skew_ns: i64,
    sync: ClockSync,
    /// Per vehicle of the formation, for its neighbours only (a histogram is about 170 kB):
    /// what their messages showed of offset plus latency.
    seen: Vec<Option<ClockSeen>>,
}

impl AgentClock {
    /// Now, corrected, ns since the UNIX epoch.
    fn now_ns(&self) -> u64 {
        self.read(unix_now_ns())
    }

    /// This machine's clock reading `raw_ns` as the agent's clock reads it.
    fn read(&self, raw_ns: u64) -> u64 {
        let skewed = (raw_ns as i128 + self.skew_ns as i128).max(0) as u64;
        self.sync.corrected_ns(skewed)
    }
}

fn lock(clock: &Mutex<AgentClock>) -> std::sync::MutexGuard<'_, AgentClock> {
    clock.lock().unwrap_or_else(|p| p.into_inner())
}

/// The transport as the agent uses it: each outgoing state stamped by the agent's clock and
/// carrying one neighbour's message echoed back; each received state's round trip taken by the
/// clock offset estimation and its apparent offset plus latency noted per sender (the agent's
/// own table still does every check).
struct Measured<T> {
    inner: T,
    clock: Arc<Mutex<AgentClock>>,
}

impl<T: StateTransport> StateTransport for Measured<T> {
    fn publish(&mut self, msg: &LawState) -> Result<(), TransportError> {
        let mut m = msg.clone();
        {
            let mut c = lock(&self.clock);
            m.sent_unix_ns = c.now_ns();
            m.echo = c
                .sync
                .next_echo()
                .map(|(peer, peer_sent_ns, received_ns)| ClockEcho {
                    peer,
                    peer_sent_ns,
                    received_ns,
                });
        }
        self.inner.publish(&m)
    }

    fn publish_plan(&mut self, msg: &crate::agent::plan::PlanMsg) -> Result<(), TransportError> {
        self.inner.publish_plan(msg)
    }

    fn publish_ask(&mut self, ask: &crate::agent::plan::PlanAsk) -> Result<(), TransportError> {
        self.inner.publish_ask(ask)
    }

    fn poll(&mut self, sink: &mut dyn FnMut(&[u8])) {
        let clock = &self.clock;
        self.inner.poll_timed(&mut |b, arrived_ns| {
            if let Ok(m) = LawState::decode(b) {
                let mut c = lock(clock);
                // The state's age when this tick takes it in, per message: one reading for
                // the whole batch would come before the publication of a message that arrives
                // while the batch is drained.
                let picked_ns = c.now_ns();
                if let Some(Some(seen)) = c.seen.get_mut(m.vehicle as usize) {
                    seen.record(picked_ns, m.sent_unix_ns);
                }
                // The round trip from the arrival, not the pick-up up to a period later, which
                // would add a delay as large as the period and as asymmetric.
                let recv_ns = arrived_ns.map_or(picked_ns, |raw| c.read(raw));
                let echo = m.echo.map(|e| (e.peer, e.peer_sent_ns, e.received_ns));
                c.sync.receive(m.vehicle, m.sent_unix_ns, echo, recv_ns);
            }
            sink(b);
        });
    }
}

/// The law side of the agent: the only code that calls [`Agent`], so that its stepping can be
/// changed in one place. One exchange per tick (docs/design.md §16.4): the agent publishes its
/// new `ξ` once per step, and each neighbour's newest `ξ` is carried to the tick along the
/// plan's velocity, so nobody waits for anybody. The agent flies its own [`AgentPlan`]: the
/// configuration's plan, changed by the station's plan messages (received with the neighbours'
/// states), each at its switch law time (docs/design.md §19).
struct LawSide {
    agent: Agent<Measured<ZenohTransport>>,
    vehicle: usize,
}

impl LawSide {
    /// Engages at law time `t_s` from `m` with the vehicle's error from its place in the
    /// formation in `θ` (its place from its engaged neighbours' `ξ`, else from the positions
    /// they announced, §16.4), and evaluates the first setpoints with the neighbours heard.
    fn engage(&mut self, t_s: f64, m: Measurement) -> Result<(), AgentError> {
        self.agent.receive();
        self.agent.engage(t_s, m)?;
        self.agent.receive();
        self.agent.evaluate_engaged_planned(t_s)
    }

    /// One step from law time `t_s` by `dt_s` with the new measurement `m`, then the one
    /// publication of the tick (the new `ξ`); plan changes whose switch falls in the step are
    /// applied first, at exactly their switch time.
    fn step(&mut self, t_s: f64, dt_s: f64, m: Measurement) -> Result<(), AgentError> {
        // Drained before every publication: a Zenoh session delivers its own publications to
        // its own subscriber, whose FIFO (256 samples) is drained only here; a publication into
        // a FIFO filled by the fleet while this thread was held up would wait on this very
        // thread for ever (seen with 16 agents on 2 cores).
        self.agent.receive();
        self.agent.begin_planned_step(t_s, dt_s, m)?;
        self.agent.receive();
        self.agent.end_planned_step()
    }

    /// Takes in what arrived without stepping (while out of the law), so that the clock
    /// figures, the neighbours' freshness and the plan stay current (plans switching by the
    /// next tick, `t_s + dt_s`, are committed now to take over at their switch, as in the
    /// law's step), and announces the vehicle's position when its telemetry is fresh (`m`),
    /// so that a neighbour engaging before it can place itself in the formation.
    fn listen(&mut self, t_s: f64, dt_s: f64, m: Option<Measurement>) -> Result<(), AgentError> {
        self.agent.receive();
        if let Some(p) = self.agent.plan_mut() {
            p.advance(t_s, t_s + dt_s);
        }
        match m {
            Some(m) => self.agent.announce(t_s, m),
            None => Ok(()),
        }
    }

    /// The fleet's mode at law time `t_s` by the plans applied so far.
    fn mode_at(&self, t_s: f64) -> FleetMode {
        self.agent.plan().map_or(FleetMode::Fly, |p| p.mode_at(t_s))
    }

    /// The plans applied, in order, and those dropped or refused.
    fn plan_record(&self) -> (&[Switch], PlanDropped) {
        match self.agent.plan() {
            Some(p) => (p.switches(), p.dropped()),
            None => (&[], PlanDropped::default()),
        }
    }

    /// Plan messages received with no plan to apply them to (none: the agent always has one).
    fn plans_ignored(&self) -> u64 {
        self.agent.plans_ignored()
    }

    /// Answers an ask for the plan and asks a neighbour that has a newer plan for it
    /// (docs/design.md §19.4), after this tick's receive.
    fn exchange_plans(&mut self, t_s: f64) -> Result<(), AgentError> {
        self.agent.exchange_plans(t_s)
    }

    fn plan_asks(&self) -> crate::agent::step::PlanAsks {
        self.agent.plan_asks()
    }

    /// Thrust, N, and body rates, rad/s, of the last step or engagement.
    fn output(&self) -> (f64, V3) {
        let e = &self.agent.law().evals()[self.vehicle];
        (e.thrust_n, e.rate_sp)
    }

    /// The neighbours' graph indices, in the graph's order.
    fn neighbours(&self) -> Vec<usize> {
        self.agent.neighbours().indices().to_vec()
    }

    /// Whether the `slot`-th neighbour's newest state is fresh at law time `t_s` (used by the
    /// law) or missing (left out of it).
    fn fresh(&self, slot: usize, t_s: f64) -> bool {
        self.agent.neighbours().fresh(slot, t_s).is_some()
    }

    fn dropped(&self) -> crate::agent::neighbours::Dropped {
        self.agent.neighbours().dropped()
    }

    /// The vehicle's controller state (the guard's law-state rule reads it).
    fn state(&self) -> &crate::law::CtrlState {
        self.agent.state()
    }
}

/// One neighbour's figures at the end.
#[derive(Debug, Clone, Serialize)]
pub struct NeighbourSummary {
    pub name: String,
    /// Messages whose apparent offset + latency was measured.
    pub messages: u64,
    /// Receiver's clock at arrival less sender's at publication, ms: clock offset plus
    /// one-way latency (on one machine, the latency).
    pub apparent_offset_latency_p50_ms: f64,
    pub apparent_offset_latency_p99_ms: f64,
    pub apparent_offset_latency_max_ms: f64,
    pub apparent_offset_latency_min_ms: f64,
    /// Arrivals that came before their publication by this machine's clock.
    pub negative: u64,
    /// Its corrected clock less ours, from the least-delayed of the last round trips, ms
    /// (none: no round trip completed).
    pub clock_offset_ms: Option<f64>,
    /// That round trip's delay, ms.
    pub clock_round_trip_ms: Option<f64>,
    /// Times it went missing (no fresh state) while this vehicle was in the law.
    pub missing_spells: u64,
    /// Missing at this vehicle's last tick in the law.
    pub missing_when_last_in_law: bool,
    /// Ticks in the law during which it was missing.
    pub ticks_missing: u64,
}

/// What `gcs agent` reports when it stops (and writes with `--stats-json`).
#[derive(Debug, Clone, Serialize)]
pub struct AgentSummary {
    pub vehicle: String,
    pub fleet: String,
    pub rate_hz: f64,
    pub wall_s: f64,
    pub cpu_s: f64,
    pub ticks: u64,
    pub ticks_in_law: u64,
    /// The law's work per tick in the law (engagement or step with its exchanges), ms.
    pub law_p50_ms: f64,
    pub law_p99_ms: f64,
    /// How late the tick started after its instant on law time's grid, ms.
    pub tick_late_p99_ms: f64,
    pub flew: bool,
    pub phase: &'static str,
    pub law_errors: u64,
    /// Times it was held alone (no neighbour heard), coming back when one was.
    pub lone_holds: u64,
    pub dropped_states: DroppedSummary,
    pub neighbours: Vec<NeighbourSummary>,
    /// What the clock offset estimation added to this machine's clock (after
    /// `--clock-skew-s`), ms.
    pub clock_correction_ms: f64,
    /// Round trips measured, and refused by reason.
    pub clock_samples: u64,
    pub clock_refused: ClockRefusedSummary,
    /// The station's plans applied, in order (each at its switch law time).
    pub plans_applied: Vec<PlanSwitchSummary>,
    /// Plan messages not applied, by reason (`agent::plan::PlanDropped`).
    pub plans_dropped: PlansDroppedSummary,
    /// Bringing plans back when no station sends them (docs/design.md §19.4): asks this agent
    /// sent a neighbour for a newer plan, asks addressed to it that it answered, asks for
    /// another vehicle heard, asks that did not decode.
    pub plan_asks_sent: u64,
    pub plan_asks_answered: u64,
    pub plan_asks_for_others: u64,
    pub plan_asks_undecodable: u64,
}

/// Round trips the clock offset estimation refused (`agent::clock::ClockRefused`).
#[derive(Debug, Clone, Serialize)]
pub struct ClockRefusedSummary {
    pub not_neighbour: u64,
    pub delay: u64,
    pub after_change: u64,
}

impl From<ClockRefused> for ClockRefusedSummary {
    fn from(r: ClockRefused) -> Self {
        Self {
            not_neighbour: r.not_neighbour,
            delay: r.delay,
            after_change: r.after_change,
        }
    }
}

/// One plan applied (`agent::plan::Switch`).
#[derive(Debug, Clone, Serialize)]
pub struct PlanSwitchSummary {
    pub seq: u64,
    pub switch_at_s: f64,
    pub committed_at_s: f64,
    pub late: bool,
}

/// Plan messages dropped: undecodable, another fleet's, not newer, for another number of
/// vehicles, refused by the plan (a switch before the previous one, a change while the offsets
/// move, a reference the generator refuses); and received with no plan to apply them to.
#[derive(Debug, Clone, Serialize)]
pub struct PlansDroppedSummary {
    pub undecodable: u64,
    pub other_fleet: u64,
    pub old: u64,
    pub wrong_len: u64,
    pub refused: u64,
    pub ignored: u64,
}

/// The agent's drop counts of received law states (`agent::neighbours::Dropped`).
#[derive(Debug, Clone, Serialize)]
pub struct DroppedSummary {
    pub undecodable: u64,
    pub other_fleet: u64,
    pub own: u64,
    pub not_neighbour: u64,
    pub stale: u64,
}

/// When the flight ends: `--duration-s`, `--land-at-law-s`, `--land-timeout-s`.
struct Ends {
    duration_s: Option<f64>,
    land_at_law_s: Option<f64>,
    land_timeout_s: f64,
}

/// Asked of the control thread from outside: nothing, land, exit now.
const RUN: u8 = 0;
const LAND: u8 = 1;
const EXIT_NOW: u8 = 2;

/// Everything the control thread owns.
struct Flight {
    cfg: Config,
    fleet: String,
    j: usize,
    name: String,
    t0: Instant,
    epoch_unix_s: f64,
    link: Arc<Link>,
    store: Arc<Store>,
    events: Arc<Events>,
    machine: Machine,
    commands: CommandQueue,
    guard: Guard,
    law: LawSide,
    /// The fleet mode last carried out (the plan's, at its switch time).
    mode: FleetMode,
    /// Plans applied so far (reported as each applies).
    switches_seen: usize,
    /// In the law with no neighbour heard since then (`now_s`).
    alone_since_s: Option<f64>,
    /// Times it was held alone.
    lone_holds: u64,
    /// A plan said land: the run loop lands and exits as at `--land-at-law-s`.
    plan_land: bool,
    clock: Arc<Mutex<AgentClock>>,
    neighbour_idx: Vec<usize>,
    /// Per neighbour slot: missing now, spells, ticks missing in the law.
    missing: Vec<(bool, u64, u64)>,
    meas: Measurement,
    has_meas: bool,
    in_law: bool,
    /// Law time of the last step's end (the next step starts there).
    t_law_prev_s: f64,
    left_law_s: f64,
    snaps: Vec<VehicleSnapshot>,
    acks: Vec<(usize, u32, MavResult)>,
    actions: Vec<Action>,
    done: Vec<(Command, Outcome)>,
    breaches: Vec<Breach>,
    ticks: u64,
    ticks_in_law: u64,
    law_errors: u64,
    law_us: Histogram<u64>,
    late_us: Histogram<u64>,
    now_s: f64,
    /// A neighbour's state older than this (law time) is missing, s.
    law_max_age_s: f64,
}

impl Flight {
    fn emit(&self, kind: EventKind) {
        self.events.emit_at(self.now_s, Some(&self.name), kind);
    }

    fn info(&self, text: String) {
        self.emit(EventKind::Info { text });
    }

    fn law_time_s(&self) -> f64 {
        lock(&self.clock).now_ns() as f64 * 1e-9 - self.epoch_unix_s
    }

    /// As the service's tick: the heartbeat, believed, shows OFFBOARD.
    fn offboard(&self) -> bool {
        let s = &self.snaps[self.j];
        s.heartbeat_age_s < machine::HEARTBEAT_TRUSTED_S
            && s.heartbeat
                .is_some_and(|h| Mode::Offboard.is(h.px4_main_mode(), h.px4_sub_mode()))
    }

    fn apply(&mut self) {
        let mut actions = std::mem::take(&mut self.actions);
        for a in actions.drain(..) {
            match a {
                Action::Send(c) => self.commands.push(c),
                Action::Emit(kind) => self.emit(kind),
                // No operator orders wait here: the agent's only order is its own landing.
                Action::Answer { .. } => {}
            }
        }
        self.actions = actions;
    }

    fn finish_commands(&mut self) {
        let mut done = std::mem::take(&mut self.done);
        for (cmd, outcome) in done.drain(..) {
            let result = outcome.text();
            self.emit(EventKind::CommandResult {
                command: cmd.name().into(),
                result: result.clone(),
            });
            if outcome != Outcome::Accepted {
                self.emit(EventKind::CommandFailed {
                    command: cmd.name().into(),
                    reason: format!("{}: {result}", cmd.name()),
                });
            }
            self.machine
                .on_done(self.now_s, cmd, &outcome, &mut self.actions);
            self.apply();
        }
        self.done = done;
    }

    fn poll_commands(&mut self) {
        let v = &self.cfg.vehicles[self.j];
        let (sys, comp) = (v.system_id, v.component_id);
        let link = &self.link;
        self.commands.poll(
            self.now_s,
            |c, confirmation| link.send(&command_message(c, sys, comp, confirmation)),
            &mut self.done,
        );
        self.finish_commands();
    }

    /// The agent's own membership: in the law while the sequence says Flying. Engaged afresh
    /// (`θ = 0` today) whenever it enters.
    fn sync_law(&mut self, t_law_s: f64) {
        let flying = self.machine.in_law();
        if flying && !self.in_law {
            let started = Instant::now();
            match self.law.engage(t_law_s, self.meas) {
                Ok(()) => {
                    self.in_law = true;
                    self.t_law_prev_s = t_law_s;
                    self.info(format!("engaged at law time {t_law_s:.3} s"));
                }
                Err(e) => self.law_error(e.to_string()),
            }
            self.law_us
                .saturating_record(started.elapsed().as_micros().max(1) as u64);
        } else if !flying && self.in_law {
            self.in_law = false;
            self.left_law_s = self.now_s;
        }
    }

    fn law_error(&mut self, reason: String) {
        self.law_errors += 1;
        let offboard = self.offboard();
        self.machine
            .on_law_error(self.now_s, reason, offboard, &mut self.actions);
        self.apply();
        self.in_law = false;
        self.left_law_s = self.now_s;
    }

    fn check_guard(&mut self) {
        let s = &self.snaps[self.j];
        let fresh = s.age_s <= self.cfg.stale_after_s;
        let measured = self.has_meas && fresh;
        let input = GuardInput {
            in_law: self.in_law,
            airborne: self.machine.flown() && fresh && airborne_phase(self.machine.phase()),
            p_m: measured.then_some(&self.meas.p_m),
            q: measured.then_some(&self.meas.q),
            state: self.in_law.then(|| self.law.state()),
        };
        let mut breaches = std::mem::take(&mut self.breaches);
        self.guard.check(self.now_s, &[input], &mut breaches);
        let land = self.cfg.safety.land;
        for b in breaches.drain(..) {
            let offboard = self.offboard();
            self.machine.on_breach(
                self.now_s,
                b.rule,
                b.detail,
                land,
                offboard,
                &mut self.actions,
            );
            self.apply();
        }
        self.breaches = breaches;
    }

    /// Each neighbour's freshness at law time `t_s` while this vehicle is in the law (out of
    /// it, nobody here needs them, and the neighbours of a landed vehicle stop publishing
    /// too), reported when it changes.
    fn watch_neighbours(&mut self, t_s: f64) {
        if !self.in_law {
            return;
        }
        for slot in 0..self.neighbour_idx.len() {
            let missing = !self.law.fresh(slot, t_s);
            let name = self.cfg.vehicles[self.neighbour_idx[slot]].name.clone();
            let was = self.missing[slot].0;
            if missing {
                self.missing[slot].2 += 1;
            }
            if missing != was {
                self.missing[slot].0 = missing;
                if missing {
                    self.missing[slot].1 += 1;
                    self.info(format!(
                        "neighbour {name} missing: no state within {:.3} s of law time, left out of the law",
                        self.law_max_age_s
                    ));
                } else {
                    self.info(format!("neighbour {name} heard: back in the law"));
                }
            }
        }
    }

    /// The service's rule for a vehicle left without a neighbour (docs/design.md §17.4): in the
    /// law with no neighbour heard (in the law or on its way) for `stale_after_s`, as the
    /// service treats stale telemetry, the vehicle is held alone (PX4 Hold) rather than flown
    /// on its reference with nobody to keep formation with; held alone, it comes back by
    /// itself (warm-up, OFFBOARD, engaged again with its error in `θ`) once one is heard.
    fn watch_company(&mut self, t_law_s: f64) {
        if self.neighbour_idx.is_empty() {
            return;
        }
        let heard = (0..self.neighbour_idx.len()).any(|slot| self.law.fresh(slot, t_law_s));
        let lone_held = self.machine.hold_cause() == Some(HoldCause::Lone);
        if heard || !self.in_law {
            self.alone_since_s = None;
        } else if self.alone_since_s.is_none() {
            self.alone_since_s = Some(self.now_s);
        }
        let offboard = self.offboard();
        if self
            .alone_since_s
            .is_some_and(|t| self.now_s - t >= self.cfg.stale_after_s)
        {
            self.alone_since_s = None;
            self.lone_holds += 1;
            self.info(format!(
                "no neighbour heard for {} s: held alone until one is",
                self.cfg.stale_after_s
            ));
            self.machine
                .on_membership(self.now_s, Membership::Lone, offboard, &mut self.actions);
            self.apply();
            self.sync_law(t_law_s);
        } else if lone_held && heard {
            self.info("a neighbour heard again: coming back into the law".into());
            self.machine
                .on_membership(self.now_s, Membership::Rejoin, offboard, &mut self.actions);
            self.apply();
        }
    }

    /// One control tick.
    fn tick(&mut self) {
        self.ticks += 1;
        {
            // Stepped while out of the law, slewed in it: a law time that jumps mid-flight
            // would jump the reference and the neighbours' carried ξ.
            let mut c = lock(&self.clock);
            let now_ns = c.now_ns();
            c.sync.update(now_ns, self.in_law);
        }
        let now = Instant::now();
        self.now_s = now.saturating_duration_since(self.t0).as_secs_f64();
        let t_law_s = self.law_time_s();
        let mut snaps = std::mem::take(&mut self.snaps);
        self.store.snapshot_into(now, &mut snaps);
        self.snaps = snaps;
        let s = self.snaps[self.j];
        // Position and attitude only: nothing here reads a velocity field.
        if let (Some(p), Some(a)) = (s.position_local_m, s.attitude) {
            self.meas = Measurement {
                p_m: p + self.cfg.vehicles[self.j].origin_ned_m,
                q: a.q,
                omega_radps: a.omega_radps,
                position_age_s: Some(s.position_age_s),
            };
            self.has_meas = true;
        }
        let mut acks = std::mem::take(&mut self.acks);
        self.store.take_acks_into(&mut acks);
        for &(k, command, result) in &acks {
            if k == self.j {
                self.commands
                    .on_ack(self.now_s, command, result, &mut self.done);
                self.finish_commands();
            }
        }
        self.acks = acks;
        self.poll_commands();
        let seen = s.seen(self.now_s);
        self.machine.on_tick(&seen, &mut self.actions);
        self.apply();
        let fresh = s.age_s <= self.cfg.stale_after_s;
        // Engaged only while the fleet flies: a vehicle ready while the plan holds the fleet
        // waits in OFFBOARD on hover setpoints until the plan says fly again.
        if self.machine.phase() == Phase::Ready
            && fresh
            && t_law_s >= 0.0
            && self.law.mode_at(t_law_s) == FleetMode::Fly
        {
            let offboard = self.offboard();
            self.machine
                .on_membership(self.now_s, Membership::Engage, offboard, &mut self.actions);
            self.apply();
        }
        let was_in_law = self.in_law;
        self.sync_law(t_law_s);
        self.check_guard();
        self.sync_law(t_law_s);
        if self.in_law && was_in_law {
            self.step_law(t_law_s);
        } else if !self.in_law {
            let m = fresh.then_some(self.meas);
            if let Err(e) = self.law.listen(t_law_s, 1.0 / self.cfg.rate_hz, m) {
                tracing::debug!("not announced: {e}");
            }
        }
        if let Err(e) = self.law.exchange_plans(t_law_s) {
            tracing::warn!("plan ask or answer not sent: {e}");
        }
        self.follow_plan(t_law_s);
        self.watch_neighbours(t_law_s);
        self.watch_company(t_law_s);
        self.send_setpoint();
        self.poll_commands();
    }

    /// Reports each plan as it applies, and carries out the fleet mode of the plans applied
    /// by law time `t_law_s` (docs/design.md §19), in the tick at or after its switch, the
    /// same tick on every agent (they tick on law time's grid): `Hold` takes the vehicle out
    /// of the law into PX4's Hold, as the service's hold does; `Fly` after it resumes the
    /// vehicle (warm-up, OFFBOARD, engaged again with its error from its place in `θ`, as the
    /// service's resume); `Land` lands it and ends the agent, as `--land-at-law-s` does.
    fn follow_plan(&mut self, t_law_s: f64) {
        let (switches, _) = self.law.plan_record();
        let new: Vec<Switch> = switches[self.switches_seen.min(switches.len())..].to_vec();
        self.switches_seen = switches.len();
        for s in new {
            self.info(format!(
                "plan {} applied: switch at law time {:.3} s{}",
                s.seq,
                s.switch_at_s,
                if s.late {
                    format!(" (arrived late, committed at {:.3} s)", s.committed_at_s)
                } else {
                    String::new()
                }
            ));
        }
        let mode = self.law.mode_at(t_law_s);
        if mode == self.mode {
            return;
        }
        self.info(format!(
            "fleet mode {mode:?} from the plan at law time {t_law_s:.3} s"
        ));
        let offboard = self.offboard();
        let r = match mode {
            FleetMode::Hold => self.machine.on_operator(
                self.now_s,
                VehicleAction::Hold,
                offboard,
                &mut self.actions,
            ),
            // Only a vehicle the plan held comes back by itself: one held for a reason of its
            // own (the pilot, the safety guard) stays held.
            FleetMode::Fly if self.machine.hold_cause() == Some(HoldCause::Operator) => {
                self.machine.on_operator(
                    self.now_s,
                    VehicleAction::Resume,
                    offboard,
                    &mut self.actions,
                )
            }
            FleetMode::Fly => Ok(()),
            FleetMode::Land => {
                self.plan_land = true;
                Ok(())
            }
        };
        if let Err(why) = r {
            self.info(format!(
                "fleet mode {mode:?} not carried out: {} {why}",
                self.name
            ));
        }
        self.mode = mode;
        self.apply();
        self.sync_law(t_law_s);
    }

    fn step_law(&mut self, t_law_s: f64) {
        let dt_s = t_law_s - self.t_law_prev_s;
        let started = Instant::now();
        // A clock that stepped back, or a pause longer than telemetry may be old: the held
        // measurements say nothing about the interval, so re-engage from here (as the
        // service does after a stall).
        let r = if dt_s <= 0.0 || dt_s > self.cfg.stale_after_s {
            self.emit(EventKind::Stall { interval_s: dt_s });
            self.law.engage(t_law_s, self.meas)
        } else {
            self.law.step(self.t_law_prev_s, dt_s, self.meas)
        };
        self.law_us
            .saturating_record(started.elapsed().as_micros().max(1) as u64);
        match r {
            Ok(()) => {
                self.t_law_prev_s = t_law_s;
                self.ticks_in_law += 1;
            }
            Err(e @ AgentError::Law(LawError::Extraction { .. } | LawError::NonFinite { .. })) => {
                self.law_error(e.to_string());
            }
            Err(e) => self.law_error(format!("the agent's step failed: {e}")),
        }
    }

    /// The law's setpoint while in the law, hover while the sequence streams it and for a
    /// moment after leaving the law (the service's [`NEUTRAL_AFTER_LAW_S`]), else nothing.
    fn send_setpoint(&mut self) {
        let v = &self.cfg.vehicles[self.j];
        let (thrust_n, rates) = if self.in_law {
            self.law.output()
        } else if self.machine.phase().streams_hover()
            || self.now_s - self.left_law_s < NEUTRAL_AFTER_LAW_S
        {
            (v.mass_kg * self.cfg.gains.g_mps2, V3::zeros())
        } else {
            return;
        };
        if !(thrust_n.is_finite() && rates.iter().all(|x| x.is_finite())) {
            self.law_error(format!(
                "the setpoint is not finite (thrust {thrust_n} N, rates {:?} rad/s)",
                rates.as_slice()
            ));
            return;
        }
        let sp = Setpoint::shaped(
            thrust_n,
            rates,
            v.thrust_max_n,
            self.cfg.max_rate_radps,
            self.in_law,
        );
        let msg = setpoint_message(v, &sp, (self.now_s * 1e3) as u32);
        self.link.send(&msg);
    }

    fn status_line(&self) {
        let s = &self.snaps[self.j];
        let heard: Vec<String> = self
            .neighbour_idx
            .iter()
            .zip(&self.missing)
            .map(|(&k, m)| {
                format!(
                    "{}{}",
                    self.cfg.vehicles[k].name,
                    if m.0 { " missing" } else { "" }
                )
            })
            .collect();
        tracing::info!(
            "{} {} {} alt {} law t {:.1} s |θ| {:.3} m neighbours [{}]",
            self.name,
            self.machine.phase().name(),
            s.heartbeat.map_or("-", |h| h.mode_name()),
            s.position_local_m
                .map_or("-".to_string(), |p| format!("{:.1} m", -p.z)),
            self.law_time_s(),
            self.law.state().theta.norm(),
            heard.join(", ")
        );
    }

    /// Ticks at the configuration's rate until landed (after `stop` says land) or told to
    /// exit; returns how it ended.
    fn run(mut self, stop: Arc<AtomicU8>, ends: Ends) -> (Exit, AgentSummary) {
        let Ends {
            duration_s,
            land_at_law_s,
            land_timeout_s,
        } = ends;
        let period_s = 1.0 / self.cfg.rate_hz;
        let status_every = Duration::from_secs_f64(self.cfg.status_every_s);
        let mut next_status = Instant::now() + status_every;
        let mut landing_since: Option<Instant> = None;
        let exit = loop {
            // Ticks on law time's grid, k periods after the epoch: every agent of the fleet
            // ticks at the same instant (to its clock's agreement and its scheduling), so that
            // a neighbour's newest state is always the one of its previous tick rather than of
            // a tick phase that differs from pair to pair (docs/design.md §17.3). A tick that
            // is late skips to the next grid instant instead of running the missed ones.
            let t = self.law_time_s();
            let due = ((t / period_s).floor() + 1.0) * period_s;
            std::thread::sleep(Duration::from_secs_f64((due - t).max(0.0)));
            let late_s = self.law_time_s() - due;
            self.late_us
                .saturating_record((late_s * 1e6).max(1.0) as u64);
            self.tick();
            if Instant::now() >= next_status {
                self.status_line();
                next_status += status_every;
            }
            let asked = stop.load(Ordering::Relaxed);
            let timed_out = duration_s.is_some_and(|d| self.now_s >= d)
                || land_at_law_s.is_some_and(|t| self.law_time_s() >= t)
                || self.plan_land;
            if asked == EXIT_NOW {
                break Exit::LandingIncomplete;
            }
            if landing_since.is_none() && (asked == LAND || timed_out) {
                landing_since = Some(Instant::now());
                self.info(if self.plan_land {
                    "the fleet's plan says land: landing".into()
                } else if timed_out {
                    "duration or landing time reached: landing".into()
                } else {
                    "signal: landing (again to exit now)".into()
                });
                let offboard = self.offboard();
                if let Err(why) = self.machine.on_operator(
                    self.now_s,
                    VehicleAction::Land,
                    offboard,
                    &mut self.actions,
                ) {
                    self.info(format!("no landing: {} {why}", self.name));
                }
                self.apply();
                self.sync_law(self.law_time_s());
            }
            if let Some(since) = landing_since {
                if !self.machine.phase().airborne_possible() {
                    break if self.machine.troubled()
                        || !self.machine.flown()
                        || self.machine.phase() == Phase::Failed
                    {
                        Exit::VehicleTrouble
                    } else {
                        Exit::Ok
                    };
                }
                if since.elapsed().as_secs_f64() > land_timeout_s {
                    self.info(format!("landing not confirmed within {land_timeout_s} s"));
                    break Exit::LandingIncomplete;
                }
            }
        };
        let summary = self.summary();
        (exit, summary)
    }

    fn summary(&self) -> AgentSummary {
        let clock = lock(&self.clock);
        let estimates = clock.sync.estimates();
        let ms = |us: u64| us as f64 / 1e3;
        let neighbours = self
            .neighbour_idx
            .iter()
            .zip(&self.missing)
            .map(|(&k, m)| {
                let c = clock.seen[k].as_ref().expect("a neighbour's histogram");
                let h = &c.apparent_us;
                let best = estimates
                    .iter()
                    .find(|(v, _)| *v as usize == k)
                    .and_then(|(_, s)| *s);
                NeighbourSummary {
                    name: self.cfg.vehicles[k].name.clone(),
                    messages: h.len() + c.negative,
                    apparent_offset_latency_p50_ms: ms(h.value_at_quantile(0.5)),
                    apparent_offset_latency_p99_ms: ms(h.value_at_quantile(0.99)),
                    apparent_offset_latency_max_ms: ms(h.max()),
                    apparent_offset_latency_min_ms: if c.min_us == i64::MAX {
                        0.0
                    } else {
                        c.min_us as f64 / 1e3
                    },
                    negative: c.negative,
                    clock_offset_ms: best.map(|s| s.offset_ns as f64 * 1e-6),
                    clock_round_trip_ms: best.map(|s| s.delay_ns as f64 * 1e-6),
                    missing_spells: m.1,
                    missing_when_last_in_law: m.0,
                    ticks_missing: m.2,
                }
            })
            .collect();
        let d = self.law.dropped();
        let (switches, pd) = self.law.plan_record();
        let asks = self.law.plan_asks();
        AgentSummary {
            vehicle: self.name.clone(),
            fleet: self.fleet.clone(),
            rate_hz: self.cfg.rate_hz,
            wall_s: self.t0.elapsed().as_secs_f64(),
            cpu_s: process_cpu_s(),
            ticks: self.ticks,
            ticks_in_law: self.ticks_in_law,
            law_p50_ms: ms(self.law_us.value_at_quantile(0.5)),
            law_p99_ms: ms(self.law_us.value_at_quantile(0.99)),
            tick_late_p99_ms: ms(self.late_us.value_at_quantile(0.99)),
            flew: self.machine.flown(),
            phase: self.machine.phase().name(),
            law_errors: self.law_errors,
            lone_holds: self.lone_holds,
            dropped_states: DroppedSummary {
                undecodable: d.undecodable,
                other_fleet: d.other_fleet,
                own: d.own,
                not_neighbour: d.not_neighbour,
                stale: d.stale,
            },
            neighbours,
            plans_applied: switches
                .iter()
                .map(|s| PlanSwitchSummary {
                    seq: s.seq,
                    switch_at_s: s.switch_at_s,
                    committed_at_s: s.committed_at_s,
                    late: s.late,
                })
                .collect(),
            clock_correction_ms: clock.sync.correction_ns() * 1e-6,
            clock_samples: clock.sync.samples(),
            clock_refused: clock.sync.refused().into(),
            plans_dropped: PlansDroppedSummary {
                undecodable: pd.undecodable,
                other_fleet: pd.other_fleet,
                old: pd.old,
                wrong_len: pd.wrong_len,
                refused: pd.refused,
                ignored: self.law.plans_ignored(),
            },
            plan_asks_sent: asks.sent,
            plan_asks_answered: asks.answered,
            plan_asks_for_others: asks.others,
            plan_asks_undecodable: asks.undecodable,
        }
    }
}

pub fn main(args: AgentArgs) -> anyhow::Result<Exit> {
    super::init_tracing();
    args.validate()?;
    let cfg = Config::load(&args.config)
        .map_err(|e| anyhow::anyhow!("{}: {e}", args.config.display()))?;
    let j = vehicle_index(&cfg, &args.vehicle)?;
    let (fleet_id, epoch_unix_s) = args.fleet_and_epoch(&cfg)?;
    check_id(&args.vehicle).map_err(|e| anyhow::anyhow!("--vehicle (its state key): {e}"))?;
    let n = cfg.vehicles.len();
    let max_age_s = args
        .neighbour_max_age_s
        .unwrap_or(DEFAULT_MAX_AGE_TICKS / cfg.rate_hz);
    // The whole formation's law, as `gcs run` builds it (service::tick::Controller::new); the
    // agent steps only its own vehicle with it.
    let mut law = FormationLaw::new(cfg.graph.clone(), cfg.gains, cfg.models())?;
    law.set_observer(cfg.observer)?;
    // Every agent starts from the configuration's plan; the station's plan messages change it.
    let plan = AgentPlan::new(&fleet_id, cfg.flight_plan()?)?;
    let endpoints = args.session(&cfg)?;
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .context("starting the async runtime")?;
    rt.block_on(async move {
        let t0 = Instant::now();
        let events = Arc::new(Events::new(t0));
        tokio::spawn(Events::log_all(events.subscribe()));
        let v = &cfg.vehicles[j];
        let link = Link::open(j, v, cfg.gcs_system_id, cfg.gcs_component_id, None).await?;
        tracing::info!(
            "{}: link {} (system id {}), law time from epoch {} s (now {:.3} s)",
            v.name,
            v.address,
            v.system_id,
            epoch_unix_s,
            unix_now_s() - epoch_unix_s
        );
        let store = Arc::new(Store::new(n));
        let receive = tokio::spawn(link.clone().receive_loop(store.clone(), events.clone()));
        let heartbeat = tokio::spawn(link.clone().heartbeat_loop());
        let (fleet, name) = (fleet_id.clone(), args.vehicle.clone());
        let hears: Vec<String> = cfg
            .graph
            .neighbours(j)
            .iter()
            .map(|&(k, _)| cfg.vehicles[k].name.clone())
            .collect();
        let said = format!(
            "zenoh {}: listen {:?}, connect {:?}",
            endpoints.mode.name(),
            endpoints.listen,
            endpoints.connect
        );
        let transport = tokio::task::spawn_blocking(move || {
            ZenohTransport::open(&fleet, &name, &hears, &endpoints)
        })
        .await?
        .map_err(|e| anyhow::anyhow!("Zenoh session: {e}"))?;
        tracing::info!(
            "{said}, key formation/{}/{}/state, neighbours older than {max_age_s} s are left out",
            fleet_id,
            args.vehicle
        );
        let neighbour_ids: Vec<u16> = cfg
            .graph
            .neighbours(j)
            .iter()
            .map(|&(k, _)| k as u16)
            .collect();
        let clock = Arc::new(Mutex::new(AgentClock {
            skew_ns: (args.clock_skew_s * 1e9).round() as i64,
            sync: ClockSync::new(j as u16, &neighbour_ids),
            seen: (0..n)
                .map(|k| neighbour_ids.contains(&(k as u16)).then(ClockSeen::new))
                .collect(),
        }));
        let mut agent = Agent::new(
            &fleet_id,
            j,
            law,
            Measured {
                inner: transport,
                clock: clock.clone(),
            },
            max_age_s,
        )?;
        agent.set_plan(plan);
        let law = LawSide { agent, vehicle: j };
        let neighbour_idx = law.neighbours();
        let timing = Timing {
            telemetry_rate_hz: cfg.telemetry_rate_hz,
            warmup_s: cfg.setpoint_warmup_s,
            ready_timeout_s: cfg.ready_timeout_s,
            stale_after_s: cfg.stale_after_s,
            land_timeout_s: args.land_timeout_s,
            autostart: true,
            takeoff: cfg.takeoff,
        };
        let flight = Flight {
            fleet: fleet_id.clone(),
            j,
            name: args.vehicle.clone(),
            t0,
            epoch_unix_s,
            link,
            store,
            events: events.clone(),
            machine: Machine::new(timing),
            commands: CommandQueue::new(cfg.command_timeout_s, cfg.command_retries),
            guard: Guard::new(cfg.safety, 1),
            law,
            mode: FleetMode::Fly,
            switches_seen: 0,
            alone_since_s: None,
            lone_holds: 0,
            plan_land: false,
            clock,
            missing: vec![(false, 0, 0); neighbour_idx.len()],
            neighbour_idx,
            meas: Measurement {
                p_m: V3::zeros(),
                q: Quat::IDENTITY,
                omega_radps: V3::zeros(),
                position_age_s: None,
            },
            has_meas: false,
            in_law: false,
            t_law_prev_s: 0.0,
            left_law_s: f64::NEG_INFINITY,
            snaps: Vec::with_capacity(n),
            acks: Vec::new(),
            actions: Vec::new(),
            done: Vec::new(),
            breaches: Vec::new(),
            ticks: 0,
            ticks_in_law: 0,
            law_errors: 0,
            law_us: histogram(),
            late_us: histogram(),
            now_s: 0.0,
            cfg,
            law_max_age_s: max_age_s,
        };
        let stop = Arc::new(AtomicU8::new(RUN));
        let (done_tx, mut done_rx) = tokio::sync::oneshot::channel();
        let thread = {
            let stop = stop.clone();
            let ends = Ends {
                duration_s: args.duration_s,
                land_at_law_s: args.land_at_law_s,
                land_timeout_s: args.land_timeout_s,
            };
            std::thread::Builder::new()
                .name("agent".into())
                .spawn(move || {
                    let r = flight.run(stop, ends);
                    let _ = done_tx.send(());
                    r
                })
                .context("starting the control thread")?
        };
        let mut term = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate())
            .context("SIGTERM handler")?;
        loop {
            tokio::select! {
                _ = tokio::signal::ctrl_c() => {}
                _ = term.recv() => {}
                _ = &mut done_rx => break,
            }
            let was = stop.load(Ordering::Relaxed);
            stop.store(if was == RUN { LAND } else { EXIT_NOW }, Ordering::Relaxed);
        }
        let (exit, summary) = tokio::task::spawn_blocking(move || thread.join())
            .await?
            .map_err(|_| anyhow::anyhow!("the control thread panicked"))?;
        receive.abort();
        heartbeat.abort();
        let text = serde_json::to_string(&summary)?;
        println!("agent summary: {text}");
        if let Some(path) = &args.stats_json {
            std::fs::write(path, serde_json::to_string_pretty(&summary)?)
                .map_err(|e| anyhow::anyhow!("--stats-json {}: {e}", path.display()))?;
        }
        if exit != Exit::Ok {
            eprintln!(
                "exit {}: {} is {}",
                exit as u8, summary.vehicle, summary.phase
            );
        }
        Ok(exit)
    })
}
