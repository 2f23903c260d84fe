//! `GET /api/ws`: the snapshot at `service.ws_rate_hz` and every event as it happens
//! (docs/api.md §8).
//!
//! Each client has its own task reading the snapshot `watch` (always the latest: a slow reader
//! skips snapshots) and the event `broadcast`; a send that stays blocked for [`SEND_TIMEOUT`]
//! drops the client. Nothing here can make the control tick wait.

use std::time::Duration;

use axum::extract::ws::{Message, Utf8Bytes, WebSocket, WebSocketUpgrade};
use axum::extract::State;
use axum::response::Response;
use serde::Serialize;
use tokio::sync::broadcast::error::RecvError;

use crate::service::ServiceHandle;

/// A client whose socket takes longer than this to accept one message is dropped.
pub const SEND_TIMEOUT: Duration = Duration::from_secs(2);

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

#[utoipa::path(
    get,
    path = "/api/ws",
    responses((status = 101, description = "WebSocket: hello, then snapshot and event messages"))
)]
pub async fn upgrade(State(h): State<ServiceHandle>, ws: WebSocketUpgrade) -> Response {
    ws.on_upgrade(move |socket| client(socket, h))
}

fn text<T: Serialize>(kind: &str, data: T) -> Option<Message> {
    serde_json::to_string(&Envelope { kind, data })
        .ok()
        .map(|s| Message::Text(Utf8Bytes::from(s)))
}

async fn send(socket: &mut WebSocket, msg: Option<Message>) -> bool {
    let Some(msg) = msg else { return true };
    matches!(
        tokio::time::timeout(SEND_TIMEOUT, socket.send(msg)).await,
        Ok(Ok(()))
    )
}

async fn client(mut socket: WebSocket, h: ServiceHandle) {
    let info = h.info();
    let hello = Hello {
        version: env!("CARGO_PKG_VERSION"),
        vehicles: &info.names,
        ws_rate_hz: info.ws_rate_hz,
    };
    if !send(&mut socket, text("hello", hello)).await {
        return;
    }
    let ws_rate_hz = info.ws_rate_hz;
    let mut events = h.subscribe_events();
    let snapshots = h.subscribe_snapshots();
    let mut every = tokio::time::interval(Duration::from_secs_f64(1.0 / ws_rate_hz));
    every.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
    loop {
        tokio::select! {
            _ = h.shut_down() => break,
            _ = every.tick() => {
                // The Arc is cloned and the channel let go of before serialising.
                let snap = snapshots.borrow().clone();
                if !send(&mut socket, text("snapshot", &*snap)).await {
                    break;
                }
            }
            ev = events.recv() => match ev {
                Ok(e) => {
                    if !send(&mut socket, text("event", &e)).await {
                        break;
                    }
                }
                // A client this far behind gets the history from GET /api/events.
                Err(RecvError::Lagged(_)) => {}
                Err(RecvError::Closed) => break,
            },
            incoming = socket.recv() => match incoming {
                Some(Ok(Message::Close(_))) | None | Some(Err(_)) => break,
                Some(Ok(_)) => {}
            },
        }
    }
    // A blocked client would block this last send too: bound it like every other one.
    let _ = tokio::time::timeout(SEND_TIMEOUT, socket.send(Message::Close(None))).await;
}
