//! The HTTP/WebSocket API of an in-process service, for `tests/api.rs` and `tests/api_ws.rs`:
//! served on 127.0.0.1 with an OS-chosen port, and a small JSON client around `reqwest`.
//!
//! Declared from the test files with `#[path = "support/api.rs"] mod api_support;` next to
//! `mod support;`, so that the other test targets do not compile it.

#![allow(dead_code)]

use std::collections::BTreeSet;
use std::net::SocketAddr;
use std::time::{Duration, Instant};

use gcs::api::{serve, ApiOptions};
use gcs::service::ServiceHandle;
use reqwest::header::{AUTHORIZATION, CONTENT_TYPE};
use reqwest::{Method, StatusCode};
use serde_json::{json, Value};

/// A served API and a client for it.
pub struct Api {
    pub addr: SocketAddr,
    pub base: String,
    pub client: reqwest::Client,
    /// Sent as `Authorization: Bearer` by [`Api::get`], [`Api::put`] and [`Api::post`] when
    /// set.
    pub token: Option<String>,
}

/// A response: status, content type and the body (JSON, or the text as a JSON string).
#[derive(Debug, Clone)]
pub struct Resp {
    pub status: StatusCode,
    pub content_type: String,
    pub body: Value,
}

/// Serves the API of `handle` on 127.0.0.1:0, without the rate limit.
pub async fn serve_api(handle: ServiceHandle, token: Option<&str>) -> Api {
    serve_api_with(handle, token, None).await
}

pub async fn serve_api_with(
    handle: ServiceHandle,
    token: Option<&str>,
    cors_origin: Option<&str>,
) -> Api {
    serve_api_opts(
        handle,
        ApiOptions {
            addr: "127.0.0.1:0".parse().unwrap(),
            token: token.map(str::to_string),
            cors_origin: cors_origin.map(str::to_string),
            // These suites send hundreds of requests in seconds on purpose; the limit has its
            // own tests in tests/api_security.rs.
            rate_limit: None,
            ..ApiOptions::default()
        },
    )
    .await
}

/// Serves the API of `handle` with `opts` (their `addr` should be on loopback, port 0).
pub async fn serve_api_opts(handle: ServiceHandle, opts: ApiOptions) -> Api {
    let token = opts.token.clone();
    let addr = serve(handle, opts)
        .await
        .expect("the API starts on loopback");
    assert_ne!(addr.port(), 0, "serve returns the bound port");
    Api {
        addr,
        base: format!("http://{addr}"),
        client: reqwest::Client::builder()
            .timeout(Duration::from_secs(60))
            .build()
            .unwrap(),
        token,
    }
}

impl Api {
    pub fn url(&self, path: &str) -> String {
        format!("{}{path}", self.base)
    }

    /// Any request: `body` sent as is with `content_type`, `bearer` as the token.
    pub async fn raw(
        &self,
        method: Method,
        path: &str,
        body: Option<(Vec<u8>, &str)>,
        bearer: Option<&str>,
    ) -> Resp {
        let mut rb = self.client.request(method.clone(), self.url(path));
        if let Some((bytes, ct)) = body {
            rb = rb.header(CONTENT_TYPE, ct).body(bytes);
        }
        if let Some(t) = bearer {
            rb = rb.header(AUTHORIZATION, format!("Bearer {t}"));
        }
        let r = rb
            .send()
            .await
            .unwrap_or_else(|e| panic!("{method} {path}: {e}"));
        let status = r.status();
        let content_type = r
            .headers()
            .get(CONTENT_TYPE)
            .and_then(|v| v.to_str().ok())
            .unwrap_or("")
            .to_string();
        let text = r.text().await.unwrap();
        let body = serde_json::from_str(&text).unwrap_or(Value::String(text));
        Resp {
            status,
            content_type,
            body,
        }
    }

    /// GET, with the token when [`Api::token`] is set.
    pub async fn get(&self, path: &str) -> Resp {
        self.raw(Method::GET, path, None, self.token.as_deref())
            .await
    }

    /// GET that must answer 200 with JSON.
    pub async fn get_ok(&self, path: &str) -> Value {
        let r = self.get(path).await;
        assert_eq!(r.status, StatusCode::OK, "GET {path}: {:?}", r.body);
        assert!(
            r.content_type.starts_with("application/json"),
            "GET {path}: content type {}",
            r.content_type
        );
        r.body
    }

    pub async fn put(&self, path: &str, body: &Value) -> Resp {
        self.put_as(path, body, self.token.as_deref()).await
    }

    pub async fn put_as(&self, path: &str, body: &Value, bearer: Option<&str>) -> Resp {
        let bytes = serde_json::to_vec(body).unwrap();
        self.raw(Method::PUT, path, Some((bytes, "application/json")), bearer)
            .await
    }

    /// PUT with a body that is sent byte for byte (malformed JSON and the like).
    pub async fn put_text(&self, path: &str, text: &str) -> Resp {
        self.raw(
            Method::PUT,
            path,
            Some((text.as_bytes().to_vec(), "application/json")),
            self.token.as_deref(),
        )
        .await
    }

    pub async fn post(&self, path: &str) -> Resp {
        self.post_as(path, self.token.as_deref()).await
    }

    pub async fn post_as(&self, path: &str, bearer: Option<&str>) -> Resp {
        self.raw(Method::POST, path, None, bearer).await
    }

    /// Waits until the snapshot shows every vehicle flying and stepped once: the tick that
    /// engages a vehicle only evaluates the law at the engagement state, so its velocity
    /// estimate comes with the next one (docs/api.md §3).
    pub async fn until_all_flying(&self) {
        eventually(
            Duration::from_secs(2),
            "the snapshot shows every vehicle flying",
            || async {
                let s = self.get_ok("/api/state").await;
                s["vehicles"]
                    .as_array()?
                    .iter()
                    .all(|v| v["phase"] == "flying" && v["v_est_mps"].is_array())
                    .then_some(())
            },
        )
        .await
    }

    /// What a refused request must leave unchanged: the formation (targets, edges, the
    /// transition's window), the reference (target, blend window), the gains, and the
    /// vehicles' phases. Time-varying figures (current offsets, `v_d`, progress) are left out.
    pub async fn settings(&self) -> Settings {
        let f = self.get_ok("/api/formation").await;
        let r = self.get_ok("/api/reference").await;
        let g = self.get_ok("/api/gains").await;
        let v = self.get_ok("/api/vehicles").await;
        let window = |t: &Value| {
            if t.is_null() {
                Value::Null
            } else {
                json!({"start_law_s": t["start_law_s"], "duration_s": t["duration_s"]})
            }
        };
        Settings {
            formation: json!({
                "offsets_m": f["offsets_m"],
                "edges": f["edges"],
                "transition": window(&f["transition"]),
                "min_separation_m": f["min_separation_m"],
            }),
            reference: json!({
                "reference": r["reference"],
                "transition": window(&r["transition"]),
                "limit_mps2": r["limit_mps2"],
            }),
            gains: g["gains"].clone(),
            phases: v
                .as_array()
                .unwrap()
                .iter()
                .map(|x| {
                    format!(
                        "{}={}",
                        x["name"].as_str().unwrap(),
                        x["phase"].as_str().unwrap()
                    )
                })
                .collect(),
            last_event_id: self.last_event_id().await,
        }
    }

    /// The newest event's id now: what `events_since` is given to see only what follows.
    pub async fn last_event_id(&self) -> u64 {
        self.get_ok("/api/events?tail=1").await["last_id"]
            .as_u64()
            .unwrap()
    }

    /// Events with an id above `since` (all of them, paging).
    pub async fn events_since(&self, since: u64) -> Vec<Value> {
        let mut out = Vec::new();
        let mut since = since;
        loop {
            let page = self
                .get_ok(&format!("/api/events?since={since}&limit=500"))
                .await;
            let evs = page["events"].as_array().unwrap().clone();
            if evs.is_empty() {
                return out;
            }
            since = page["last_id"].as_u64().unwrap();
            out.extend(evs);
        }
    }

    /// Asserts that what a refused request may not change is as in `before`, and that no
    /// event says something was changed.
    pub async fn assert_unchanged(&self, before: &Settings, what: &str) {
        let after = self.settings().await;
        assert_eq!(
            before.formation, after.formation,
            "{what}: the formation changed"
        );
        assert_eq!(
            before.reference, after.reference,
            "{what}: the reference changed"
        );
        assert_eq!(before.gains, after.gains, "{what}: the gains changed");
        assert_eq!(before.phases, after.phases, "{what}: a phase changed");
        for e in self.events_since(before.last_event_id).await {
            let kind = e["kind"].as_str().unwrap_or("");
            assert!(
                !matches!(
                    kind,
                    "formation_changed"
                        | "reference_changed"
                        | "gains_changed"
                        | "holding"
                        | "landing"
                ),
                "{what}: a refused request emitted {e}"
            );
        }
    }
}

/// See [`Api::settings`].
#[derive(Debug, Clone, PartialEq)]
pub struct Settings {
    pub formation: Value,
    pub reference: Value,
    pub gains: Value,
    pub phases: Vec<String>,
    pub last_event_id: u64,
}

/// Asserts that `r` is the error `status` with the documented body
/// `{"error": {"status", "field", "reason"}}` (exactly these keys, `status` equal to the HTTP
/// status, `field` and `reason` non-empty strings); returns `(field, reason)`.
#[track_caller]
pub fn assert_error(r: &Resp, status: u16, what: &str) -> (String, String) {
    assert_eq!(
        r.status.as_u16(),
        status,
        "{what}: expected {status}, got {} {:?}",
        r.status,
        r.body
    );
    assert!(
        r.content_type.starts_with("application/json"),
        "{what}: the error body is not JSON ({}): {:?}",
        r.content_type,
        r.body
    );
    let top: BTreeSet<&str> = r
        .body
        .as_object()
        .unwrap_or_else(|| panic!("{what}: error body is not an object: {:?}", r.body))
        .keys()
        .map(String::as_str)
        .collect();
    assert_eq!(top, BTreeSet::from(["error"]), "{what}: {:?}", r.body);
    let e = &r.body["error"];
    let keys: BTreeSet<&str> = e.as_object().unwrap().keys().map(String::as_str).collect();
    assert_eq!(
        keys,
        BTreeSet::from(["status", "field", "reason"]),
        "{what}: {:?}",
        r.body
    );
    assert_eq!(
        e["status"].as_u64(),
        Some(status as u64),
        "{what}: error.status differs from the HTTP status: {:?}",
        r.body
    );
    let field = e["field"].as_str().unwrap_or_default().to_string();
    let reason = e["reason"].as_str().unwrap_or_default().to_string();
    assert!(!field.is_empty(), "{what}: empty field: {:?}", r.body);
    assert!(!reason.is_empty(), "{what}: empty reason: {:?}", r.body);
    (field, reason)
}

/// The keys of a JSON object.
pub fn keys(v: &Value) -> BTreeSet<String> {
    v.as_object()
        .unwrap_or_else(|| panic!("not an object: {v}"))
        .keys()
        .cloned()
        .collect()
}

pub fn set(xs: &[&str]) -> BTreeSet<String> {
    xs.iter().map(|s| s.to_string()).collect()
}

/// A JSON array of `n` finite numbers.
#[track_caller]
pub fn numbers(v: &Value, n: usize, what: &str) -> Vec<f64> {
    let a = v
        .as_array()
        .unwrap_or_else(|| panic!("{what}: not an array: {v}"));
    assert_eq!(a.len(), n, "{what}: {v}");
    a.iter()
        .map(|x| {
            x.as_f64()
                .filter(|x| x.is_finite())
                .unwrap_or_else(|| panic!("{what}: not a number: {v}"))
        })
        .collect()
}

#[track_caller]
pub fn number(v: &Value, what: &str) -> f64 {
    v.as_f64()
        .filter(|x| x.is_finite())
        .unwrap_or_else(|| panic!("{what}: not a finite number: {v}"))
}

/// The documented top-level keys of the snapshot (docs/api.md §3).
pub const SNAPSHOT_KEYS: &[&str] = &[
    "seq",
    "t_s",
    "t_law_s",
    "rate_hz",
    "v_d_mps",
    "reference",
    "reference_transition",
    "formation_transition",
    "formation_error_m",
    "centroid_m",
    "edges",
    "stats",
    "vehicles",
];

/// The documented keys of a vehicle in the snapshot (docs/api.md §3).
pub const VEHICLE_KEYS: &[&str] = &[
    "name",
    "phase",
    "hold",
    "mode",
    "armed",
    "link",
    "telemetry_age_s",
    "in_law",
    "p_m",
    "q_wxyz",
    "omega_radps",
    "offset_m",
    "v_est_mps",
    "v_ref_mps",
    "v_err_mps",
    "rate_sp_radps",
    "thrust_n",
    "thrust_norm",
    "clamped",
    "thrust_clamps",
    "omega_err_radps",
    "disturbance_mps2",
    "disturbance_fraction",
    "saturated",
    "speed_mps",
    "frames_received",
    "dropped",
];

pub const DROPPED_KEYS: &[&str] = &[
    "undecodable",
    "unknown_message",
    "unknown_value",
    "wrong_system",
    "other_source",
    "non_finite",
    "non_unit",
    "out_of_order",
    "unsigned",
    "bad_signature",
    "replayed",
];

/// Asserts that `v` is one vehicle of a flying formation, shaped as docs/api.md §3 says.
#[track_caller]
pub fn assert_flying_vehicle(v: &Value, name: &str) {
    assert_eq!(keys(v), set(VEHICLE_KEYS), "vehicle keys: {v}");
    assert_eq!(v["name"], name);
    assert_eq!(v["phase"], "flying", "{v}");
    assert!(
        v["hold"].is_null(),
        "a flying vehicle has no hold cause: {v}"
    );
    assert!(
        v["speed_mps"].is_null() || number(&v["speed_mps"], "speed_mps") >= 0.0,
        "{v}"
    );
    assert_eq!(v["mode"], "OFFBOARD", "{v}");
    assert_eq!(v["armed"], true, "{v}");
    assert_eq!(v["link"], "ok", "{v}");
    assert_eq!(v["in_law"], true, "{v}");
    let age = number(&v["telemetry_age_s"], "telemetry_age_s");
    assert!((0.0..0.5).contains(&age), "telemetry age {age}");
    numbers(&v["p_m"], 3, "p_m");
    let q = numbers(&v["q_wxyz"], 4, "q_wxyz");
    let qn = q.iter().map(|x| x * x).sum::<f64>().sqrt();
    assert!((qn - 1.0).abs() < 1e-3, "|q| = {qn}");
    for k in [
        "omega_radps",
        "offset_m",
        "v_est_mps",
        "v_ref_mps",
        "rate_sp_radps",
        "omega_err_radps",
    ] {
        numbers(&v[k], 3, k);
    }
    let v_est = numbers(&v["v_est_mps"], 3, "v_est");
    let v_ref = numbers(&v["v_ref_mps"], 3, "v_ref");
    let err = number(&v["v_err_mps"], "v_err_mps");
    let norm = v_est
        .iter()
        .zip(&v_ref)
        .map(|(a, b)| (a - b) * (a - b))
        .sum::<f64>()
        .sqrt();
    // Fields of one tick: v_err = ‖v_est − v_ref‖ (to the printed precision).
    assert!(
        (err - norm).abs() < 1e-6,
        "v_err {err} vs ‖v_est − v_ref‖ {norm}"
    );
    assert!(number(&v["thrust_n"], "thrust_n") > 0.0);
    let tn = number(&v["thrust_norm"], "thrust_norm");
    assert!((0.0..=1.0).contains(&tn), "thrust_norm {tn}");
    assert!(v["clamped"].is_boolean());
    assert!(v["thrust_clamps"].is_u64());
    // No [disturbance] in the demo configuration.
    assert!(v["disturbance_mps2"].is_null(), "{v}");
    assert!(v["disturbance_fraction"].is_null(), "{v}");
    assert!(v["saturated"].is_null(), "{v}");
    assert!(v["frames_received"].as_u64().unwrap() > 0);
    assert_eq!(keys(&v["dropped"]), set(DROPPED_KEYS));
    for k in DROPPED_KEYS {
        assert!(v["dropped"][k].is_u64(), "dropped.{k}");
    }
}

/// Asserts that `s` is the snapshot of a flying formation of `names`, shaped as docs/api.md §3.
#[track_caller]
pub fn assert_flying_snapshot(s: &Value, names: &[&str]) {
    assert_eq!(keys(s), set(SNAPSHOT_KEYS), "snapshot keys");
    assert!(s["seq"].as_u64().unwrap() > 0);
    let t_s = number(&s["t_s"], "t_s");
    let t_law = number(&s["t_law_s"], "t_law_s");
    // 0 at the engagement tick (the first tick of the formation only evaluates).
    assert!(t_law >= 0.0 && t_law < t_s, "t_law_s {t_law}, t_s {t_s}");
    assert_eq!(number(&s["rate_hz"], "rate_hz"), 50.0);
    numbers(&s["v_d_mps"], 3, "v_d_mps");
    assert!(s["reference"]["kind"].is_string(), "{}", s["reference"]);
    for k in ["reference_transition", "formation_transition"] {
        let t = &s[k];
        if !t.is_null() {
            assert_eq!(
                keys(t),
                set(&["start_law_s", "duration_s", "progress"]),
                "{k}"
            );
            let p = number(&t["progress"], "progress");
            assert!((0.0..=1.0).contains(&p));
        }
    }
    let fe = number(&s["formation_error_m"], "formation_error_m");
    assert!(fe >= 0.0);
    numbers(&s["centroid_m"], 3, "centroid_m");
    let edges = s["edges"].as_array().unwrap();
    assert!(!edges.is_empty());
    for e in edges {
        assert_eq!(keys(e), set(&["a", "b", "k"]), "{e}");
    }
    assert_eq!(
        keys(&s["stats"]),
        set(&["ticks", "compute_p99_ms", "jitter_p99_ms"])
    );
    assert!(s["stats"]["ticks"].as_u64().unwrap() > 0);
    number(&s["stats"]["compute_p99_ms"], "compute_p99_ms");
    number(&s["stats"]["jitter_p99_ms"], "jitter_p99_ms");
    let vs = s["vehicles"].as_array().unwrap();
    assert_eq!(vs.len(), names.len());
    for (v, n) in vs.iter().zip(names) {
        assert_flying_vehicle(v, n);
    }
}

/// Polls `f` every 20 ms until it returns `Some`, or panics with `what` after `timeout`.
pub async fn eventually<T, F, Fut>(timeout: Duration, what: &str, mut f: F) -> T
where
    F: FnMut() -> Fut,
    Fut: std::future::Future<Output = Option<T>>,
{
    let until = Instant::now() + timeout;
    loop {
        if let Some(x) = f().await {
            return x;
        }
        assert!(
            Instant::now() < until,
            "timed out after {timeout:?}: {what}"
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}

/// Every IPv4 TCP connection of this network namespace, from `/proc/net/tcp`:
/// `(local, remote, entry)`. (A read takes a millisecond or two: keep it off the runtime's
/// workers where tick timing is measured.)
pub fn tcp_table() -> Vec<(SocketAddr, SocketAddr, TcpEntry)> {
    let Ok(text) = std::fs::read_to_string("/proc/net/tcp") else {
        return Vec::new();
    };
    let addr = |hex: &str| -> Option<SocketAddr> {
        let (ip, port) = hex.split_once(':')?;
        let ip = u32::from_str_radix(ip, 16).ok()?;
        let port = u16::from_str_radix(port, 16).ok()?;
        Some(SocketAddr::from((ip.to_le_bytes(), port)))
    };
    let mut out = Vec::new();
    for line in text.lines().skip(1) {
        let f: Vec<&str> = line.split_whitespace().collect();
        if f.len() <= 4 {
            continue;
        }
        let (Some(l), Some(r), Some((tx, rx))) = (addr(f[1]), addr(f[2]), f[4].split_once(':'))
        else {
            continue;
        };
        let (Ok(state), Ok(tx_queue), Ok(rx_queue)) = (
            u8::from_str_radix(f[3], 16),
            u64::from_str_radix(tx, 16),
            u64::from_str_radix(rx, 16),
        ) else {
            continue;
        };
        out.push((
            l,
            r,
            TcpEntry {
                state,
                tx_queue,
                rx_queue,
            },
        ));
    }
    out
}

/// The state of the TCP connection between `local` and `remote` (`None` when the kernel no
/// longer has it), with its send and receive queue lengths.
pub fn tcp_state(local: SocketAddr, remote: SocketAddr) -> Option<TcpEntry> {
    tcp_table()
        .into_iter()
        .find(|(l, r, _)| *l == local && *r == remote)
        .map(|(_, _, e)| e)
}

/// One line of `/proc/net/tcp`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TcpEntry {
    /// 1 ESTABLISHED, 4 FIN_WAIT1, 5 FIN_WAIT2, 6 TIME_WAIT, 7 CLOSE, 8 CLOSE_WAIT, ...
    pub state: u8,
    pub tx_queue: u64,
    pub rx_queue: u64,
}

pub const TCP_ESTABLISHED: u8 = 1;

/// A WebSocket client that completes the upgrade over a raw TCP socket with a tiny receive
/// buffer and then never reads again: its window closes after a few KiB, so the server's sends
/// to it block.
pub struct StuckClient {
    pub stream: tokio::net::TcpStream,
    pub local: SocketAddr,
    pub server: SocketAddr,
}

impl StuckClient {
    pub async fn connect(server: SocketAddr, path: &str) -> StuckClient {
        use tokio::io::{AsyncReadExt, AsyncWriteExt};
        let sock = tokio::net::TcpSocket::new_v4().unwrap();
        // Before connect, so that the window advertised in the handshake is small too.
        sock.set_recv_buffer_size(1024).unwrap();
        let mut stream = sock.connect(server).await.unwrap();
        let req = format!(
            "GET {path} HTTP/1.1\r\nHost: {server}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n\
             Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n\r\n"
        );
        stream.write_all(req.as_bytes()).await.unwrap();
        // Read the response head only, byte by byte, so that nothing after it is consumed.
        let mut head = Vec::new();
        let mut b = [0u8; 1];
        while !head.ends_with(b"\r\n\r\n") {
            let n = tokio::time::timeout(Duration::from_secs(10), stream.read(&mut b))
                .await
                .expect("the upgrade answers")
                .unwrap();
            assert_eq!(n, 1, "connection closed during the upgrade: {head:?}");
            head.push(b[0]);
        }
        let head = String::from_utf8_lossy(&head);
        assert!(
            head.starts_with("HTTP/1.1 101"),
            "the upgrade was refused: {head}"
        );
        StuckClient {
            local: stream.local_addr().unwrap(),
            server,
            stream,
        }
    }

    /// The server's side of this connection, as the kernel sees it.
    pub fn server_side(&self) -> Option<TcpEntry> {
        tcp_state(self.server, self.local)
    }

    /// This client's side.
    pub fn client_side(&self) -> Option<TcpEntry> {
        tcp_state(self.local, self.server)
    }
}

/// What a stuck client finds once it reads again.
#[derive(Debug, Clone, Default)]
pub struct Drained {
    pub bytes: usize,
    /// Complete WebSocket frames by opcode (1 text, 8 close, ...).
    pub frames: usize,
    pub text_frames: usize,
    /// The opcode of the last complete frame.
    pub last_opcode: Option<u8>,
    /// The stream ended (EOF or reset) within the time given.
    pub ended: bool,
}

impl StuckClient {
    /// Reads everything until the stream ends or `timeout` passes, parsing the server's
    /// (unmasked) WebSocket frames from the first byte after the upgrade.
    pub async fn drain(&mut self, timeout: Duration) -> Drained {
        use tokio::io::AsyncReadExt;
        let mut d = Drained::default();
        let mut pending: Vec<u8> = Vec::new();
        let mut buf = vec![0u8; 64 * 1024];
        let until = Instant::now() + timeout;
        loop {
            let left = until.saturating_duration_since(Instant::now());
            match tokio::time::timeout(left, self.stream.read(&mut buf)).await {
                Ok(Ok(0)) | Ok(Err(_)) => {
                    d.ended = true;
                    return d;
                }
                Ok(Ok(n)) => {
                    d.bytes += n;
                    pending.extend_from_slice(&buf[..n]);
                    // Whole frames off the front.
                    loop {
                        if pending.len() < 2 {
                            break;
                        }
                        let opcode = pending[0] & 0x0f;
                        let (len, head) = match pending[1] & 0x7f {
                            126 if pending.len() >= 4 => {
                                (u16::from_be_bytes([pending[2], pending[3]]) as usize, 4)
                            }
                            127 if pending.len() >= 10 => (
                                u64::from_be_bytes(pending[2..10].try_into().unwrap()) as usize,
                                10,
                            ),
                            126 | 127 => break,
                            l => (l as usize, 2),
                        };
                        if pending.len() < head + len {
                            break;
                        }
                        pending.drain(..head + len);
                        d.frames += 1;
                        if opcode == 1 {
                            d.text_frames += 1;
                        }
                        d.last_opcode = Some(opcode);
                    }
                }
                Err(_) => return d,
            }
        }
    }
}
