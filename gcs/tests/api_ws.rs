//! The WebSocket `/api/ws` (docs/api.md §8) against an in-process service flying the paper
//! scenario with `vehicle-sim` over UDP loopback: the hello, the snapshot rate, events of
//! changes made over HTTP, and clients that never read (no effect on the control tick; dropped
//! once a send stays blocked for more than 2 s).

#[path = "support/api.rs"]
mod api_support;
mod support;

use std::time::{Duration, Instant};

use api_support::*;
use futures::StreamExt;
use gcs::service::stats::StatsSummary;
use gcs::service::Service;
use reqwest::StatusCode;
use serde_json::{json, Value};
use support::{demo_config_ephemeral, start};
use tokio_tungstenite::tungstenite::Message;

type Ws =
    tokio_tungstenite::WebSocketStream<tokio_tungstenite::MaybeTlsStream<tokio::net::TcpStream>>;

const NAMES: [&str; 4] = ["uav1", "uav2", "uav3", "uav4"];

/// The tick-jitter test measures the control tick against a baseline of itself, so it flies
/// alone: the other flights of this file (one with stuck clients of its own at 100 Hz) take
/// this shared, the jitter test exclusively. Run beside them, their load during its window B
/// and not during A or A' moved its p99 from about 1 ms to 4.6 ms in CI.
static QUIET: tokio::sync::RwLock<()> = tokio::sync::RwLock::const_new(());

async fn connect(api: &Api) -> Ws {
    let (ws, resp) = tokio_tungstenite::connect_async(format!("ws://{}/api/ws", api.addr))
        .await
        .expect("the WebSocket upgrades");
    assert_eq!(resp.status().as_u16(), 101);
    ws
}

/// The next text message as `(type, data)`, or panics after `timeout`.
async fn next_msg(ws: &mut Ws, timeout: Duration) -> (String, Value) {
    let until = Instant::now() + timeout;
    loop {
        let left = until.saturating_duration_since(Instant::now());
        let m = tokio::time::timeout(left, ws.next())
            .await
            .unwrap_or_else(|_| panic!("no message within {timeout:?}"))
            .expect("the WebSocket stays open")
            .expect("a WebSocket message");
        match m {
            Message::Text(t) => {
                let v: Value = serde_json::from_str(t.as_str()).expect("messages are JSON");
                assert_eq!(keys(&v), set(&["type", "data"]), "envelope: {v}");
                return (v["type"].as_str().unwrap().to_string(), v["data"].clone());
            }
            Message::Ping(_) | Message::Pong(_) => continue,
            other => panic!("unexpected message {other:?}"),
        }
    }
}

/// Reads messages until an event of `kind` (checking every event's id goes up), or panics.
async fn until_event(ws: &mut Ws, kind: &str, timeout: Duration, last_id: &mut u64) -> Value {
    let until = Instant::now() + timeout;
    loop {
        let left = until.saturating_duration_since(Instant::now());
        assert!(!left.is_zero(), "no {kind} event within {timeout:?}");
        let (t, d) = next_msg(ws, left).await;
        if t == "event" {
            let id = d["id"].as_u64().unwrap();
            assert!(id > *last_id, "event ids go up: {id} after {last_id}");
            *last_id = id;
            if d["kind"] == kind {
                return d;
            }
        }
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_websocket_says_hello_then_streams_snapshots_at_ws_rate_hz() {
    let _machine = QUIET.read().await;
    let mut cfg = demo_config_ephemeral();
    cfg.ws_rate_hz = 20.0;
    let f = start(cfg, |_| {}).await;
    let api = serve_api(f.handle.clone(), None).await;
    api.until_all_flying().await;
    let mut ws = connect(&api).await;
    let (t, hello) = next_msg(&mut ws, Duration::from_secs(5)).await;
    assert_eq!(t, "hello", "the first message is the hello: {hello}");
    assert_eq!(keys(&hello), set(&["version", "vehicles", "ws_rate_hz"]));
    assert_eq!(hello["vehicles"], json!(NAMES));
    assert_eq!(hello["ws_rate_hz"], 20.0);
    assert_eq!(hello["version"], env!("CARGO_PKG_VERSION"));

    // Snapshots over 6 s of arrivals (events may come in between).
    let mut arrivals: Vec<Instant> = Vec::new();
    let mut times: Vec<f64> = Vec::new();
    let mut first: Option<Instant> = None;
    loop {
        let (t, d) = next_msg(&mut ws, Duration::from_secs(2)).await;
        let now = Instant::now();
        if t != "snapshot" {
            assert_eq!(t, "event", "{t}: {d}");
            continue;
        }
        if times.is_empty() {
            assert_flying_snapshot(&d, &NAMES);
        }
        let start = *first.get_or_insert(now);
        times.push(number(&d["t_s"], "t_s"));
        arrivals.push(now);
        if now - start >= Duration::from_secs(6) {
            assert_flying_snapshot(&d, &NAMES);
            break;
        }
    }
    let span = (*arrivals.last().unwrap() - arrivals[0]).as_secs_f64();
    let rate = (arrivals.len() - 1) as f64 / span;
    let gaps: Vec<f64> = arrivals
        .windows(2)
        .map(|w| (w[1] - w[0]).as_secs_f64())
        .collect();
    let max_gap = gaps.iter().copied().fold(0.0, f64::max);
    eprintln!(
        "WebSocket: {} snapshots in {span:.2} s = {rate:.2} Hz (configured 20 Hz), largest gap {:.1} ms",
        arrivals.len(),
        max_gap * 1e3
    );
    assert!(
        (16.0..=24.0).contains(&rate),
        "snapshot rate {rate:.2} Hz, configured 20 Hz ± 20 %"
    );
    // Each is a later tick's (the tick runs at 50 Hz, faster than the WebSocket): the tick's
    // own time goes up from one to the next. (`seq` does not count ticks: see
    // `the_snapshot_seq_counts_control_ticks` in tests/api.rs.)
    assert!(
        times.windows(2).all(|w| w[0] < w[1]),
        "t_s goes up: {times:?}"
    );

    // A client that connects after a while with nobody connected gets the current snapshot
    // first, not the last one serialised while someone listened (2 s old here, 52 s in a
    // dashboard opened late: the README's review).
    drop(ws);
    tokio::time::sleep(Duration::from_secs(2)).await;
    let before_s = number(&api.get_ok("/api/state").await["t_s"], "t_s");
    let mut ws = connect(&api).await;
    assert_eq!(next_msg(&mut ws, Duration::from_secs(5)).await.0, "hello");
    let first_s = loop {
        let (t, d) = next_msg(&mut ws, Duration::from_secs(2)).await;
        if t == "snapshot" {
            break number(&d["t_s"], "t_s");
        }
    };
    assert!(
        first_s >= before_s,
        "the first snapshot is from t = {first_s:.2} s, older than the state at {before_s:.2} s"
    );
    f.service.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn changes_made_over_http_arrive_on_the_websocket_as_events() {
    let _machine = QUIET.read().await;
    let mut cfg = demo_config_ephemeral();
    cfg.ws_rate_hz = 10.0;
    let f = start(cfg, |_| {}).await;
    let api = serve_api(f.handle.clone(), None).await;
    let mut ws = connect(&api).await;
    let (t, hello) = next_msg(&mut ws, Duration::from_secs(5)).await;
    assert_eq!(t, "hello");
    assert_eq!(hello["ws_rate_hz"], 10.0);
    let mut last_id = 0;

    // A formation change: `formation_changed` with the answer's duration and offsets.
    let r = api
        .put(
            "/api/formation",
            &json!({"preset": "square", "spacing_m": 5.0, "transition_s": 3.0}),
        )
        .await;
    assert_eq!(r.status, StatusCode::OK, "{:?}", r.body);
    let changed = until_event(
        &mut ws,
        "formation_changed",
        Duration::from_secs(5),
        &mut last_id,
    )
    .await;
    assert_eq!(
        keys(&changed),
        set(&["id", "t_s", "vehicle", "kind", "duration_s", "offsets_m"])
    );
    assert!(changed["vehicle"].is_null(), "{changed}");
    assert_eq!(changed["duration_s"], 3.0);
    assert_eq!(changed["offsets_m"], r.body["offsets_m"]);
    // The snapshots show the blend under way, then `transition_done` once it ends.
    let mut progress = Vec::new();
    let mut done = None;
    let until = Instant::now() + Duration::from_secs(10);
    while done.is_none() {
        assert!(Instant::now() < until, "no transition_done within 10 s");
        let (t, d) = next_msg(&mut ws, Duration::from_secs(5)).await;
        match t.as_str() {
            "snapshot" => {
                if let Some(p) = d["formation_transition"]["progress"].as_f64() {
                    assert_eq!(d["formation_transition"]["duration_s"], 3.0);
                    progress.push(p);
                }
            }
            "event" => {
                let id = d["id"].as_u64().unwrap();
                assert!(id > last_id);
                last_id = id;
                if d["kind"] == "transition_done" {
                    done = Some(d);
                }
            }
            other => panic!("{other}"),
        }
    }
    let done = done.unwrap();
    assert_eq!(done["what"], "formation", "{done}");
    assert!(done["vehicle"].is_null());
    assert!(
        progress.len() >= 10 && progress.windows(2).all(|w| w[0] <= w[1]),
        "the blend's progress in the snapshots: {progress:?}"
    );
    let dt = number(&done["t_s"], "t_s") - number(&changed["t_s"], "t_s");
    assert!(
        (2.9..4.0).contains(&dt),
        "the 3 s blend ended after {dt:.2} s"
    );
    let (_, s) = loop {
        let m = next_msg(&mut ws, Duration::from_secs(2)).await;
        if m.0 == "snapshot" {
            break m;
        }
    };
    assert!(
        s["formation_transition"].is_null(),
        "after transition_done: {}",
        s["formation_transition"]
    );

    // A reference change and a gains change.
    let new_ref = json!({"kind": "hold"});
    let r = api
        .put("/api/reference", &json!({"reference": new_ref}))
        .await;
    assert_eq!(r.status, StatusCode::OK, "{:?}", r.body);
    let ev = until_event(
        &mut ws,
        "reference_changed",
        Duration::from_secs(5),
        &mut last_id,
    )
    .await;
    assert_eq!(ev["reference"], new_ref);
    assert_eq!(ev["duration_s"], r.body["transition_s"]);
    let ev = until_event(
        &mut ws,
        "transition_done",
        Duration::from_secs_f64(r.body["transition_s"].as_f64().unwrap() + 5.0),
        &mut last_id,
    )
    .await;
    assert_eq!(ev["what"], "reference");
    let r = api.put("/api/gains", &json!({"k_d": 4.5})).await;
    assert_eq!(r.status, StatusCode::OK, "{:?}", r.body);
    until_event(
        &mut ws,
        "gains_changed",
        Duration::from_secs(5),
        &mut last_id,
    )
    .await;
    // The events on the WebSocket are those of GET /api/events.
    let page = api
        .get_ok(&format!("/api/events?since={}", last_id - 1))
        .await;
    assert_eq!(page["events"][0]["id"].as_u64(), Some(last_id));
    assert_eq!(page["events"][0]["kind"], "gains_changed");
    f.service.stop().await;
}

/// Waits until the service's recent stats window rotates and returns it then: the window just
/// completed ([`gcs::service::stats::WINDOW_S`] of ticks) plus the tick or two of the new one.
/// (A rotation shows as a drop of the recent tick count, from two windows' worth to one: so
/// the first rotation after the service starts, when the previous window is still empty, is
/// not seen.)
async fn completed_window(svc: &Service) -> StatsSummary {
    let mut last = svc.shared.stats.recent().ticks;
    loop {
        tokio::time::sleep(Duration::from_millis(10)).await;
        let r = svc.shared.stats.recent();
        if r.ticks < last {
            return r;
        }
        last = r.ticks;
    }
}

/// `n` stuck clients, each with a tiny receive buffer and never reading after the upgrade.
async fn stuck_clients(api: &Api, n: usize) -> Vec<StuckClient> {
    let mut v = Vec::new();
    for _ in 0..n {
        v.push(StuckClient::connect(api.addr, "/api/ws").await);
    }
    v
}

/// Per stuck client, sampled from `/proc/net/tcp`: when the server's send queue last grew
/// (after that, its sends to the client are blocked), its peak, and when the server's side of
/// the connection left ESTABLISHED (the server closed it).
#[derive(Debug, Clone, Default)]
struct Watch {
    queue: u64,
    grew_at_s: f64,
    closed_at_s: Option<f64>,
}

impl Watch {
    fn update(&mut self, e: Option<TcpEntry>, t_s: f64) {
        match e {
            Some(e) if e.state == TCP_ESTABLISHED => {
                if e.tx_queue > self.queue {
                    self.queue = e.tx_queue;
                    self.grew_at_s = t_s;
                }
            }
            _ => {
                self.closed_at_s.get_or_insert(t_s);
            }
        }
    }

    fn sample(&mut self, c: &StuckClient, t_s: f64) {
        self.update(c.server_side(), t_s);
    }

    /// Blocked (queue full and not moving) for `for_s` at `t_s`, or closed.
    fn blocked_or_closed(&self, t_s: f64, for_s: f64) -> bool {
        self.closed_at_s.is_some() || (self.queue > 0 && t_s - self.grew_at_s >= for_s)
    }
}

/// Samples `/proc/net/tcp` every 100 ms on its own OS thread, in every window alike (its reads
/// take a millisecond or two and must not run on the runtime's workers, where they would delay
/// the tick in the windows with clients only), following the server's side of the connections
/// it is given.
struct Sampler {
    state: std::sync::Arc<
        std::sync::Mutex<(
            Vec<(std::net::SocketAddr, std::net::SocketAddr)>,
            Vec<Watch>,
        )>,
    >,
    stop: std::sync::Arc<std::sync::atomic::AtomicBool>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl Sampler {
    fn start(t0: Instant) -> Sampler {
        let state = std::sync::Arc::new(std::sync::Mutex::new((Vec::new(), Vec::new())));
        let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
        let thread = {
            let (state, stop) = (state.clone(), stop.clone());
            std::thread::spawn(move || {
                while !stop.load(std::sync::atomic::Ordering::Relaxed) {
                    let table = tcp_table();
                    let t = t0.elapsed().as_secs_f64();
                    let mut g = state.lock().unwrap();
                    let (conns, watch): &mut (
                        Vec<(std::net::SocketAddr, std::net::SocketAddr)>,
                        Vec<Watch>,
                    ) = &mut g;
                    for ((server, client), w) in conns.iter().zip(watch.iter_mut()) {
                        let e = table
                            .iter()
                            .find(|(l, r, _)| l == server && r == client)
                            .map(|(_, _, e)| *e);
                        w.update(e, t);
                    }
                    drop(g);
                    std::thread::sleep(Duration::from_millis(100));
                }
            })
        };
        Sampler {
            state,
            stop,
            thread: Some(thread),
        }
    }

    fn follow(&self, clients: &[StuckClient]) {
        let mut g = self.state.lock().unwrap();
        g.0 = clients.iter().map(|c| (c.server, c.local)).collect();
        g.1 = vec![Watch::default(); clients.len()];
    }

    fn watches(&self) -> Vec<Watch> {
        self.state.lock().unwrap().1.clone()
    }

    fn forget(&self) {
        let mut g = self.state.lock().unwrap();
        g.0.clear();
    }
}

impl Drop for Sampler {
    fn drop(&mut self) {
        self.stop.store(true, std::sync::atomic::Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn clients_that_never_read_do_not_delay_the_control_tick() {
    let _alone = QUIET.write().await;
    let mut cfg = demo_config_ephemeral();
    // The fastest accepted: the stuck clients' queues fill (about 1.6 MB of kernel buffers on
    // loopback) within the window, so the window covers their sends blocking, not just queueing.
    cfg.ws_rate_hz = 100.0;
    let f = start(cfg, |_| {}).await;
    let api = serve_api(f.handle.clone(), None).await;
    // Three windows of the same length, back to back: A without WebSocket clients, B with four
    // that never read, A' without them again (a baseline on each side of B, so that a burst
    // of load from elsewhere on the machine during one baseline does not decide the outcome).
    // The stats rotate every WINDOW_S of ticks from the service's start; the first rotation
    // `completed_window` can see is the second (before it the previous window is empty), which
    // completes [10 s, 20 s]: clean of the take-off when the formation engaged before 10 s.
    let t0 = Instant::now();
    let sampler = Sampler::start(t0);
    if f.handle.snapshot().t_s >= gcs::service::stats::WINDOW_S - 0.5 {
        completed_window(&f.service).await;
    }
    let a = completed_window(&f.service).await;
    let clients = stuck_clients(&api, 4).await;
    let connected_s = t0.elapsed().as_secs_f64();
    for c in &clients {
        // Seen in /proc/net/tcp, or the sampling would be blind.
        assert_eq!(c.server_side().map(|e| e.state), Some(TCP_ESTABLISHED));
    }
    sampler.follow(&clients);
    let b = completed_window(&f.service).await;
    let t_b = t0.elapsed().as_secs_f64();
    let watch = sampler.watches();
    sampler.forget();
    // Let go of the clients (the server's writes to them then fail at once) and take A'.
    drop(clients);
    let a2 = completed_window(&f.service).await;
    drop(sampler);
    let ms = |x: f64| x * 1e3;
    for (w, name) in [
        (&a, "A, without clients"),
        (&b, "B, with 4 never-reading clients"),
        (&a2, "A', without clients"),
    ] {
        eprintln!(
            "tick jitter {name}: {} ticks, p50 {:.3} ms, p99 {:.3} ms, max {:.3} ms; compute p99 {:.3} ms",
            w.ticks,
            ms(w.jitter_s.p50),
            ms(w.jitter_s.p99),
            ms(w.jitter_s.max),
            ms(w.compute_s.p99)
        );
    }
    eprintln!(
        "stuck clients over window B (connected at {connected_s:.1} s, window ended at {t_b:.1} s): {watch:?}"
    );
    // The clients' sends really backed up and blocked during B (or they were dropped).
    for (j, w) in watch.iter().enumerate() {
        assert!(
            w.blocked_or_closed(t_b, 2.0),
            "client {j} was not blocked for 2 s within window B: {w:?}"
        );
    }
    // Every window is WINDOW_S of ticks at 50 Hz.
    for (w, name) in [(&a, "A"), (&b, "B"), (&a2, "A'")] {
        assert!(
            (480..=530).contains(&w.ticks),
            "window {name}: {} ticks",
            w.ticks
        );
    }
    // The bound. A client's task only ever waits on its own socket, so a stuck client costs
    // the tick nothing and the two p99 differ by the machine's noise only: on a shared 2-core
    // box that moves p99 by well under a factor of two plus a millisecond between windows
    // (the tick's timer has 1 ms granularity, and p99 of 500 ticks is their 5th worst).
    // A tick that waited on a client would instead be late by the send that blocks (up to the
    // 2 s send timeout) or by a serialisation per client per tick, far beyond this bound, and
    // its worst tick beyond a second.
    let base = a.jitter_s.p99.max(a2.jitter_s.p99);
    let bound = 2.0 * base + 1e-3;
    assert!(
        b.jitter_s.p99 <= bound,
        "jitter p99 {:.3} ms with stuck clients vs {:.3} / {:.3} ms without (bound {:.3} ms)",
        ms(b.jitter_s.p99),
        ms(a.jitter_s.p99),
        ms(a2.jitter_s.p99),
        ms(bound)
    );
    assert!(
        b.jitter_s.max < 1.0,
        "a tick was held {:.3} s",
        b.jitter_s.max
    );
    f.service.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_client_whose_send_stays_blocked_over_2_s_is_disconnected() {
    let _machine = QUIET.read().await;
    const RATE_HZ: f64 = 100.0;
    let mut cfg = demo_config_ephemeral();
    // At 100 Hz a stuck client's kernel buffers (about 1.6 MB on loopback) fill in seconds.
    cfg.ws_rate_hz = RATE_HZ;
    let f = start(cfg, |_| {}).await;
    let api = serve_api(f.handle.clone(), None).await;
    // A client that reads, to show that only the stuck ones are dropped.
    let mut reader = connect(&api).await;
    let mut clients = stuck_clients(&api, 3).await;
    let t0 = Instant::now();
    for c in &clients {
        assert_eq!(c.server_side().map(|e| e.state), Some(TCP_ESTABLISHED));
    }
    // The server's side of each stuck connection must leave ESTABLISHED (the server closed it)
    // about 2 s after its send queue stops moving; the reader keeps reading meanwhile.
    let mut watch = vec![Watch::default(); clients.len()];
    let mut snapshots = 0;
    // Blocked for the 2 s timeout, plus 3 s for sampling and a loaded machine.
    const LATE_S: f64 = 5.0;
    loop {
        let t = t0.elapsed().as_secs_f64();
        for (w, c) in watch.iter_mut().zip(&clients) {
            w.sample(c, t);
        }
        if watch.iter().all(|w| w.closed_at_s.is_some()) {
            break;
        }
        if let Some(j) = (0..watch.len()).find(|&j| {
            let w = &watch[j];
            w.closed_at_s.is_none() && w.queue > 0 && t - w.grew_at_s >= LATE_S
        }) {
            // Not dropped. What the client then finds when it reads says where the server is:
            // a Close frame last means the client's loop had ended (the send timed out) and
            // its final Close was waiting on the blocked socket all along.
            let w = watch[j].clone();
            let side = clients[j].server_side();
            let drained = clients[j].drain(Duration::from_secs(10)).await;
            panic!(
                "stuck client {j} still connected {:.1} s after the server's send queue to it \
                 stopped at {} bytes (at {:.1} s); server side {side:?}; once read: {drained:?}",
                t - w.grew_at_s,
                w.queue,
                w.grew_at_s,
            );
        }
        assert!(
            t < 40.0,
            "the stuck clients' queues never filled: {watch:?}"
        );
        let until = Instant::now() + Duration::from_millis(100);
        while let Ok(m) = tokio::time::timeout_at(until.into(), reader.next()).await {
            let m = m.expect("the reading client stays connected").unwrap();
            if m.to_text().unwrap().starts_with(r#"{"type":"snapshot""#) {
                snapshots += 1;
            }
        }
    }
    eprintln!("stuck clients: {watch:?}; the reading client got {snapshots} snapshots meanwhile");
    for w in &watch {
        let after = w.closed_at_s.unwrap() - w.grew_at_s;
        assert!(
            after >= 1.5,
            "dropped {after:.2} s after blocking, before the 2 s timeout"
        );
    }
    let elapsed = t0.elapsed().as_secs_f64();
    assert!(
        snapshots as f64 >= 0.8 * RATE_HZ * (elapsed - 1.0),
        "the reading client was held up: {snapshots} snapshots in {elapsed:.1} s"
    );
    // Reading now drains what was queued and then finds the end of the stream.
    for c in &mut clients {
        let d = c.drain(Duration::from_secs(10)).await;
        assert!(d.ended, "no end of stream: {d:?}");
        assert!(d.bytes < 16 << 20, "{d:?}");
    }
    // The reader is still served.
    let (t, _) = loop {
        let m = next_msg(&mut reader, Duration::from_secs(2)).await;
        if m.0 == "snapshot" {
            break m;
        }
    };
    assert_eq!(t, "snapshot");
    f.service.stop().await;
}
