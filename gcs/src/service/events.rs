//! Flight events (a vehicle engaged, stale, back, thrust clamped, the graph split, commands
//! refused, STATUSTEXT from a vehicle): logged through `tracing`, kept in a bounded history and
//! broadcast to whoever listens (the API, tests).

use std::collections::VecDeque;
use std::sync::Mutex;
use std::time::Instant;

use serde::Serialize;
use tokio::sync::broadcast;

/// What happened.
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum EventKind {
    Connected,
    Ready,
    ModeChanged { mode: String },
    CommandFailed { command: String, reason: String },
    Engaged,
    Stale { age_s: f64 },
    Back,
    ThrustClamped { thrust_n: f64, thrust_max_n: f64 },
    GraphSplit { components: String },
    GraphJoined,
    Holding { reason: String },
    Landing,
    Landed,
    Disarmed,
    LawError { reason: String },
    StatusText { severity: u8, text: String },
    ReferenceChanged { reference: String, duration_s: f64 },
    Info { text: String },
}

/// One event.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Event {
    /// Seconds since the service started.
    pub t_s: f64,
    /// The vehicle concerned, if one is.
    pub vehicle: Option<String>,
    #[serde(flatten)]
    pub kind: EventKind,
}

const HISTORY: usize = 2000;

/// Where events go.
#[derive(Debug)]
pub struct Events {
    start: Instant,
    history: Mutex<VecDeque<Event>>,
    tx: broadcast::Sender<Event>,
}

impl Events {
    pub fn new(start: Instant) -> Self {
        let (tx, _) = broadcast::channel(1024);
        Self {
            start,
            history: Mutex::new(VecDeque::with_capacity(HISTORY)),
            tx,
        }
    }

    pub fn emit(&self, vehicle: Option<&str>, kind: EventKind) {
        let ev = Event {
            t_s: self.start.elapsed().as_secs_f64(),
            vehicle: vehicle.map(str::to_string),
            kind,
        };
        let who = ev.vehicle.as_deref().unwrap_or("formation");
        match &ev.kind {
            EventKind::CommandFailed { .. }
            | EventKind::Stale { .. }
            | EventKind::GraphSplit { .. }
            | EventKind::LawError { .. }
            | EventKind::ThrustClamped { .. } => {
                tracing::warn!(target: "gcs::events", "{who}: {:?}", ev.kind)
            }
            EventKind::StatusText { severity, text } if *severity <= 4 => {
                tracing::warn!(target: "gcs::events", "{who} says: {text}")
            }
            EventKind::StatusText { text, .. } => {
                tracing::info!(target: "gcs::events", "{who} says: {text}")
            }
            _ => tracing::info!(target: "gcs::events", "{who}: {:?}", ev.kind),
        }
        let mut h = self.history.lock().unwrap_or_else(|p| p.into_inner());
        if h.len() == HISTORY {
            h.pop_front();
        }
        h.push_back(ev.clone());
        drop(h);
        let _ = self.tx.send(ev);
    }

    pub fn subscribe(&self) -> broadcast::Receiver<Event> {
        self.tx.subscribe()
    }

    /// The most recent events, oldest first.
    pub fn history(&self) -> Vec<Event> {
        self.history
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .iter()
            .cloned()
            .collect()
    }

    pub fn elapsed_s(&self) -> f64 {
        self.start.elapsed().as_secs_f64()
    }
}
