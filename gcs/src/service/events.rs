//! Flight events (a vehicle engaged, stale, back, thrust clamped, the graph split, commands
//! refused, STATUSTEXT from a vehicle): logged through `tracing`, kept in a bounded history and
//! broadcast to whoever listens (the API, tests).

use std::collections::VecDeque;
use std::sync::Mutex;
use std::time::Instant;

use serde::Serialize;
use tokio::sync::broadcast;

/// What happened.
#[derive(Debug, Clone, PartialEq, Serialize, utoipa::ToSchema)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum EventKind {
    Connected,
    Ready,
    ModeChanged {
        mode: String,
    },
    /// A command's COMMAND_ACK (or why none came).
    CommandResult {
        command: String,
        result: String,
    },
    CommandFailed {
        command: String,
        reason: String,
    },
    Engaged,
    Stale {
        age_s: f64,
    },
    Back,
    ThrustClamped {
        thrust_n: f64,
        thrust_max_n: f64,
    },
    GraphSplit {
        components: String,
    },
    GraphJoined,
    Holding {
        reason: String,
        /// Who took it out, and so who may bring it back.
        cause: super::machine::HoldCause,
    },
    /// A vehicle's disturbance estimate or thrust has sat at its limit for a second.
    Saturated {
        /// `disturbance` or `thrust`.
        what: String,
        /// m/s² for the estimate, N for the thrust asked for.
        value: f64,
        limit: f64,
        advice: String,
    },
    /// The safety guard found a vehicle beyond a limit and took it out.
    SafetyBreach {
        rule: String,
        detail: String,
        /// `hold` or `land`.
        action: String,
    },
    Landing,
    Landed,
    Disarmed,
    LawError {
        reason: String,
    },
    StatusText {
        severity: u8,
        text: String,
    },
    ReferenceChanged {
        #[schema(value_type = crate::api::schema::ReferenceKind)]
        reference: crate::law::ReferenceKind,
        duration_s: f64,
    },
    FormationChanged {
        duration_s: f64,
        offsets_m: std::collections::BTreeMap<String, [f64; 3]>,
    },
    GainsChanged,
    /// A blend of the reference or the offsets ended.
    TransitionDone {
        what: String,
    },
    /// The tick was held up: the interval since the last one was far beyond the period.
    Stall {
        interval_s: f64,
    },
    /// A task of the service panicked or ended; its vehicle is marked failed.
    TaskFailed {
        task: String,
        reason: String,
    },
    Info {
        text: String,
    },
}

/// One event.
#[derive(Debug, Clone, PartialEq, Serialize, utoipa::ToSchema)]
pub struct Event {
    /// Increasing from 1, for `GET /api/events?since=ID`.
    pub id: u64,
    /// Seconds since the service started.
    pub t_s: f64,
    /// The vehicle concerned, if one is.
    pub vehicle: Option<String>,
    #[serde(flatten)]
    pub kind: EventKind,
}

fn log(ev: &Event) {
    let who = ev.vehicle.as_deref().unwrap_or("formation");
    match &ev.kind {
        EventKind::CommandFailed { .. }
        | EventKind::Stale { .. }
        | EventKind::GraphSplit { .. }
        | EventKind::LawError { .. }
        | EventKind::Stall { .. }
        | EventKind::SafetyBreach { .. }
        | EventKind::Saturated { .. }
        | EventKind::ThrustClamped { .. } => {
            tracing::warn!(target: "gcs::events", "{who}: {:?}", ev.kind)
        }
        EventKind::TaskFailed { .. } => {
            tracing::error!(target: "gcs::events", "{who}: {:?}", ev.kind)
        }
        EventKind::StatusText { severity, text } if *severity <= 4 => {
            tracing::warn!(target: "gcs::events", "{who} says: {text}")
        }
        EventKind::StatusText { text, .. } => {
            tracing::info!(target: "gcs::events", "{who} says: {text}")
        }
        EventKind::CommandResult { .. } => {
            tracing::debug!(target: "gcs::events", "{who}: {:?}", ev.kind)
        }
        _ => tracing::info!(target: "gcs::events", "{who}: {:?}", ev.kind),
    }
}

/// Events kept for `GET /api/events`.
pub const HISTORY: usize = 2000;

/// Where events go.
#[derive(Debug)]
pub struct Events {
    start: Instant,
    history: Mutex<(u64, VecDeque<Event>)>,
    tx: broadcast::Sender<Event>,
}

impl Events {
    pub fn new(start: Instant) -> Self {
        let (tx, _) = broadcast::channel(1024);
        Self {
            start,
            history: Mutex::new((0, VecDeque::with_capacity(HISTORY))),
            tx,
        }
    }

    pub fn emit(&self, vehicle: Option<&str>, kind: EventKind) {
        self.emit_at(self.start.elapsed().as_secs_f64(), vehicle, kind)
    }

    /// [`Self::emit`] stamped at `at`, the instant the cause was seen (a datagram's arrival),
    /// on the same clock as the control tick's (simulated time in a lockstep test).
    pub fn emit_seen(&self, at: Instant, vehicle: Option<&str>, kind: EventKind) {
        self.emit_at(
            at.saturating_duration_since(self.start).as_secs_f64(),
            vehicle,
            kind,
        )
    }

    /// [`Self::emit`] stamped `t_s` after the start: the control tick's own clock, which a
    /// lockstep test runs on simulated time.
    pub fn emit_at(&self, t_s: f64, vehicle: Option<&str>, kind: EventKind) {
        let mut ev = Event {
            id: 0,
            t_s,
            vehicle: vehicle.map(str::to_string),
            kind,
        };
        let mut h = self.history.lock().unwrap_or_else(|p| p.into_inner());
        h.0 += 1;
        ev.id = h.0;
        if h.1.len() == HISTORY {
            h.1.pop_front();
        }
        h.1.push_back(ev.clone());
        // Sent under the lock so that subscribers see ids in order.
        let _ = self.tx.send(ev);
    }

    /// Prints every event through `tracing` as it comes, off the emitter's thread (the
    /// control tick must never wait for a terminal); a logger that falls behind says how many
    /// it skipped.
    pub async fn log_all(mut rx: broadcast::Receiver<Event>) {
        loop {
            match rx.recv().await {
                Ok(ev) => log(&ev),
                Err(broadcast::error::RecvError::Lagged(n)) => {
                    tracing::warn!(target: "gcs::events", "{n} events not printed (the log fell behind; GET /api/events has them)")
                }
                Err(broadcast::error::RecvError::Closed) => return,
            }
        }
    }

    pub fn subscribe(&self) -> broadcast::Receiver<Event> {
        self.tx.subscribe()
    }

    /// The most recent events, oldest first.
    pub fn history(&self) -> Vec<Event> {
        self.since(0, HISTORY)
    }

    /// The newest `n` events, oldest first.
    pub fn tail(&self, n: usize) -> Vec<Event> {
        let h = self.history.lock().unwrap_or_else(|p| p.into_inner());
        let skip = h.1.len().saturating_sub(n);
        h.1.iter().skip(skip).cloned().collect()
    }

    /// Up to `limit` events with an id above `since`, oldest first.
    pub fn since(&self, since: u64, limit: usize) -> Vec<Event> {
        self.page(since, limit).0
    }

    /// [`Self::since`] and the id to ask from next time, read under one lock so that no event
    /// can fall between them: the page's last id, or the newest id when the page is empty.
    pub fn page(&self, since: u64, limit: usize) -> (Vec<Event>, u64) {
        let h = self.history.lock().unwrap_or_else(|p| p.into_inner());
        let events: Vec<Event> =
            h.1.iter()
                .filter(|e| e.id > since)
                .take(limit)
                .cloned()
                .collect();
        let next = events.last().map_or(h.0.max(since), |e| e.id);
        (events, next)
    }

    /// The id of the newest event (0 before any).
    pub fn last_id(&self) -> u64 {
        self.history.lock().unwrap_or_else(|p| p.into_inner()).0
    }

    pub fn elapsed_s(&self) -> f64 {
        self.start.elapsed().as_secs_f64()
    }
}
