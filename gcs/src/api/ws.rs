//! `GET /api/ws`: the snapshot at `service.ws_rate_hz` and every event as it happens
//! (docs/api.md §8).
//!
//! One [`Hub`] per served API serialises the latest snapshot once per WebSocket period into a
//! `watch` of text that every client shares (1500 clients cost one serialisation, not 1500);
//! each client has its own task reading that `watch` (always the latest: a slow reader skips
//! snapshots) and the event `broadcast`. A client that falls behind the broadcast is told how
//! many events it missed and gets them from the history. A send that stays blocked for
//! [`SEND_TIMEOUT`] drops the client; so does an inbound message over [`MAX_INBOUND_BYTES`]
//! (the API reads nothing from clients). Nothing here can make the control tick wait.

use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::Duration;

use axum::extract::ws::{close_code, CloseFrame, Message, Utf8Bytes, WebSocket, WebSocketUpgrade};
use axum::extract::State;
use axum::http::StatusCode;
use axum::response::{IntoResponse, Response};
use axum::Extension;
use serde::Serialize;
use tokio::sync::broadcast::error::RecvError;
use tokio::sync::watch;

use super::error::ApiError;
use crate::service::events::HISTORY;
use crate::service::ServiceHandle;

/// A client whose socket takes longer than this to accept one message is dropped.
pub const SEND_TIMEOUT: Duration = Duration::from_secs(2);

/// Largest message (and frame) a client may send. Clients have nothing to say beyond pings and
/// a close; tungstenite's defaults (16 MiB frames, 64 MiB messages) let 20 clients take 300 MB.
pub const MAX_INBOUND_BYTES: usize = 4096;

/// How long a socket closed for an oversized message stays open, unread, so that the client
/// gets the close frame before the connection resets.
const CLOSE_LINGER: Duration = Duration::from_millis(500);

/// tungstenite reads into a buffer of this size, allocated when the socket opens (128 KiB by
/// default: 190 MB for 1500 idle clients).
const READ_BUFFER_BYTES: usize = 4096;

#[derive(Serialize)]
struct Envelope<'a, T: Serialize> {
    #[serde(rename = "type")]
    kind: &'a str,
    data: T,
}

#[derive(Serialize)]
struct Hello<'a> {
    version: &'a str,
    vehicles: &'a [String],
    ws_rate_hz: f64,
}

#[derive(Serialize)]
struct Lagged {
    /// Events this client fell behind on.
    missed: u64,
    /// Of those, the ones the history no longer holds (not sent).
    lost: u64,
}

/// What the clients of one served API share: the slots and the serialised snapshot.
pub struct Hub {
    max_clients: usize,
    clients: AtomicUsize,
    text: watch::Sender<Utf8Bytes>,
    started: AtomicBool,
}

impl Hub {
    pub fn new(max_clients: usize) -> Self {
        Self {
            max_clients,
            clients: AtomicUsize::new(0),
            text: watch::Sender::new(Utf8Bytes::default()),
            started: AtomicBool::new(false),
        }
    }

    /// A place for one more client, given back when the [`Slot`] drops (also when the upgrade
    /// fails and the client task never runs).
    fn slot(self: &Arc<Self>) -> Option<Slot> {
        self.clients
            .fetch_update(Ordering::AcqRel, Ordering::Acquire, |n| {
                (n < self.max_clients).then_some(n + 1)
            })
            .ok()
            .map(|_| Slot(self.clone()))
    }

    /// Starts the serialising task with the first client (inside the runtime, where the
    /// router may not have been built).
    fn start(self: &Arc<Self>, h: &ServiceHandle) {
        if !self.started.swap(true, Ordering::AcqRel) {
            tokio::spawn(publish(self.clone(), h.clone()));
        }
    }
}

struct Slot(Arc<Hub>);

impl Drop for Slot {
    fn drop(&mut self) {
        self.0.clients.fetch_sub(1, Ordering::AcqRel);
    }
}

/// Every WebSocket period: the latest snapshot as the text every client sends, serialised only
/// when its `seq` (the tick) is new and someone listens.
async fn publish(hub: Arc<Hub>, h: ServiceHandle) {
    let snapshots = h.subscribe_snapshots();
    let mut every = tokio::time::interval(Duration::from_secs_f64(1.0 / h.info().ws_rate_hz));
    every.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
    let mut cached: Option<(u64, Utf8Bytes)> = None;
    loop {
        tokio::select! {
            _ = h.shut_down() => break,
            _ = every.tick() => {
                if hub.text.receiver_count() == 0 {
                    // Nobody to serialise for; and the last text would be stale for the next
                    // client to come (52 s old in a dashboard opened late).
                    if !hub.text.borrow().is_empty() {
                        hub.text.send_replace(Utf8Bytes::default());
                    }
                    continue;
                }
                // The Arc is cloned and the channel let go of before serialising.
                let snap = snapshots.borrow().clone();
                let text = match &cached {
                    Some((seq, t)) if *seq == snap.seq => t.clone(),
                    _ => {
                        let Some(t) = text("snapshot", &*snap) else { continue };
                        cached = Some((snap.seq, t.clone()));
                        t
                    }
                };
                drop(snap);
                hub.text.send_replace(text);
            }
        }
    }
}

#[utoipa::path(
    get,
    path = "/api/ws",
    responses(
        (status = 101, description = "WebSocket: hello, then snapshot, event and lagged messages"),
        (status = 503, description = "service.api_ws_max_clients clients are connected already", body = super::error::ErrorBody)
    )
)]
pub async fn upgrade(
    State(h): State<ServiceHandle>,
    Extension(hub): Extension<Arc<Hub>>,
    ws: WebSocketUpgrade,
) -> Response {
    let Some(slot) = hub.slot() else {
        return ApiError::new(
            StatusCode::SERVICE_UNAVAILABLE,
            "websocket",
            format!(
                "{} WebSocket clients are connected, the most this service serves \
                 (service.api_ws_max_clients); try again later",
                hub.max_clients
            ),
        )
        .into_response();
    };
    hub.start(&h);
    ws.max_message_size(MAX_INBOUND_BYTES)
        .max_frame_size(MAX_INBOUND_BYTES)
        .read_buffer_size(READ_BUFFER_BYTES)
        // Every message is flushed as it is sent: no buffer to fill first.
        .write_buffer_size(0)
        .on_upgrade(move |socket| client(socket, h, hub, slot))
}

fn text<T: Serialize>(kind: &str, data: T) -> Option<Utf8Bytes> {
    serde_json::to_string(&Envelope { kind, data })
        .ok()
        .map(Utf8Bytes::from)
}

async fn send(socket: &mut WebSocket, msg: Option<Utf8Bytes>) -> bool {
    let Some(msg) = msg else { return true };
    matches!(
        tokio::time::timeout(SEND_TIMEOUT, socket.send(Message::Text(msg))).await,
        Ok(Ok(()))
    )
}

async fn client(mut socket: WebSocket, h: ServiceHandle, hub: Arc<Hub>, _slot: Slot) {
    let info = h.info();
    let hello = Hello {
        version: env!("CARGO_PKG_VERSION"),
        vehicles: &info.names,
        ws_rate_hz: info.ws_rate_hz,
    };
    if !send(&mut socket, text("hello", hello)).await {
        return;
    }
    // Read before subscribing: every event after it is either in the broadcast or, should
    // this client lag, in the history from here on.
    let floor = h.events().last_id();
    let mut events = h.subscribe_events();
    let mut last_sent: Option<u64> = None;
    let mut snapshots = hub.text.subscribe();
    // The current text at once, rather than a period later (empty, and so skipped, when
    // nobody listened before: then the next period's).
    snapshots.mark_changed();
    let mut close = None;
    loop {
        tokio::select! {
            // A snapshot text ready together with an event was serialised before that event
            // was sent: it goes first, so that no client sees an event followed by a snapshot
            // from before it (transition_done, then a snapshot still in the transition).
            biased;
            _ = h.shut_down() => break,
            changed = snapshots.changed() => {
                if changed.is_err() {
                    break;
                }
                let t = snapshots.borrow_and_update().clone();
                if !t.is_empty() && !send(&mut socket, Some(t)).await {
                    break;
                }
            }
            ev = events.recv() => match ev {
                // Already sent from the history after a lag.
                Ok(e) if last_sent.is_some_and(|l| e.id <= l) => {}
                Ok(e) => {
                    last_sent = Some(e.id);
                    if !send(&mut socket, text("event", &e)).await {
                        break;
                    }
                }
                Err(RecvError::Lagged(missed)) => {
                    let from = last_sent.unwrap_or(floor);
                    let (backlog, _) = h.events().page(from, HISTORY);
                    let lost = backlog.first().map_or(0, |e| e.id.saturating_sub(from + 1));
                    if !send(&mut socket, text("lagged", Lagged { missed, lost })).await {
                        break;
                    }
                    let mut ok = true;
                    for e in &backlog {
                        last_sent = Some(e.id);
                        if !send(&mut socket, text("event", e)).await {
                            ok = false;
                            break;
                        }
                    }
                    if !ok {
                        break;
                    }
                }
                Err(RecvError::Closed) => break,
            },
            incoming = socket.recv() => match incoming {
                Some(Ok(Message::Close(_))) | None => break,
                Some(Err(e)) => {
                    close = Some(close_frame(&e.to_string()));
                    break;
                }
                Some(Ok(_)) => {}
            },
        }
    }
    // A blocked client would block this last send too: bound it like every other one.
    let refused = close.is_some();
    let _ = tokio::time::timeout(SEND_TIMEOUT, socket.send(Message::Close(close))).await;
    if refused {
        // The rest of the oversized message is still unread: closing now would reset the
        // connection and could discard the close frame before the client reads why. Nothing
        // more is read (that would buffer the message); the kernel's window bounds the rest.
        tokio::select! {
            _ = h.shut_down() => {}
            _ = tokio::time::sleep(CLOSE_LINGER) => {}
        }
    }
}

/// Why the socket is closed after a read error: over the size limit (the one error a client
/// causes on purpose) or malformed, in at most the 123 bytes a close frame's reason may hold.
fn close_frame(error: &str) -> CloseFrame {
    let too_long = error.contains("too long");
    let mut reason = if too_long {
        format!("inbound messages are limited to {MAX_INBOUND_BYTES} bytes")
    } else {
        format!("unreadable frame: {error}")
    };
    let mut cut = reason.len().min(123);
    while !reason.is_char_boundary(cut) {
        cut -= 1;
    }
    reason.truncate(cut);
    CloseFrame {
        code: if too_long {
            close_code::SIZE
        } else {
            close_code::PROTOCOL
        },
        reason: Utf8Bytes::from(reason),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn close_reasons_fit_a_close_frame() {
        let f = close_frame("Space limit exceeded: Message too long: 65536 > 4096");
        assert_eq!(f.code, close_code::SIZE);
        assert!(f.reason.as_str().contains("4096"), "{}", f.reason.as_str());
        let f = close_frame(&"é".repeat(200));
        assert_eq!(f.code, close_code::PROTOCOL);
        assert!(f.reason.len() <= 123);
    }
}
