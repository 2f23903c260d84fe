//! The API's guards (docs/api.md §2) against an in-process service: cross-site requests (a
//! foreign `Origin`, `Sec-Fetch-Site: cross-site`, a `text/plain` body) and a foreign `Host`
//! (DNS rebinding) refused on every mutating endpoint and on the WebSocket with no token
//! configured, while the dashboard's own address works; the token on every route but the
//! health and the dashboard's files, with `+ / =` in it; the per-client rate limit; and the
//! WebSocket's limits: an oversized inbound frame, client N+1, a client that lags.

#[path = "support/api.rs"]
mod api_support;
mod support;

use std::collections::BTreeSet;
use std::net::SocketAddr;
use std::time::{Duration, Instant};

use api_support::*;
use futures::{SinkExt, StreamExt};
use gcs::api::{ApiOptions, RateLimit};
use gcs::service::events::EventKind;
use gcs::service::{Service, ServiceOptions};
use reqwest::{Method, StatusCode};
use serde_json::{json, Value};
use support::{demo_config_ephemeral, start};
use tokio_tungstenite::tungstenite::client::IntoClientRequest;
use tokio_tungstenite::tungstenite::protocol::frame::coding::CloseCode;
use tokio_tungstenite::tungstenite::{Error as WsError, Message};

type Ws =
    tokio_tungstenite::WebSocketStream<tokio_tungstenite::MaybeTlsStream<tokio::net::TcpStream>>;

const EVIL: &str = "http://evil.example";

/// Every mutating request of docs/api.md §4, with a body that would change something.
fn mutations() -> Vec<(Method, String, Option<Value>)> {
    let mut v = vec![
        (
            Method::PUT,
            "/api/formation".to_string(),
            Some(json!({"preset": "line", "transition_s": 10.0})),
        ),
        (
            Method::PUT,
            "/api/reference".to_string(),
            Some(json!({"reference": {"kind": "constant", "velocity_mps": [1.0, 0.0, 0.0]}})),
        ),
        (
            Method::PUT,
            "/api/gains".to_string(),
            Some(json!({"k_d": 4.5})),
        ),
    ];
    for a in ["hold", "resume", "land"] {
        v.push((Method::POST, format!("/api/vehicles/uav4/{a}"), None));
    }
    for a in ["start", "hold", "resume", "land"] {
        v.push((Method::POST, format!("/api/fleet/{a}"), None));
    }
    v
}

/// A service with no simulator behind it: enough for what needs no vehicle.
async fn idle_service() -> Service {
    Service::start(
        demo_config_ephemeral(),
        ServiceOptions {
            status_lines: false,
            ..ServiceOptions::default()
        },
    )
    .await
    .expect("service starts")
}

fn opts() -> ApiOptions {
    ApiOptions {
        addr: "127.0.0.1:0".parse().unwrap(),
        ..ApiOptions::default()
    }
}

/// Any request with these headers (a `Host` among them replaces the one the client would
/// send) and body.
async fn send(
    api: &Api,
    method: Method,
    path: &str,
    headers: &[(&str, &str)],
    body: Option<(&str, Vec<u8>)>,
) -> Resp {
    let mut rb = api.client.request(method.clone(), api.url(path));
    for (k, v) in headers {
        rb = rb.header(*k, *v);
    }
    if let Some((ct, bytes)) = body {
        rb = rb.header("content-type", ct).body(bytes);
    }
    let r = rb
        .send()
        .await
        .unwrap_or_else(|e| panic!("{method} {path}: {e}"));
    let status = r.status();
    let content_type = r
        .headers()
        .get("content-type")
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

/// Opens `/api/ws` (with `query`) with these headers; the refusal's status and JSON body if
/// the upgrade is refused.
async fn ws_with(
    addr: SocketAddr,
    query: &str,
    headers: &[(&str, &str)],
) -> Result<Ws, (u16, Value)> {
    let mut req = format!("ws://{addr}/api/ws{query}")
        .into_client_request()
        .unwrap();
    for (k, v) in headers {
        req.headers_mut().insert(
            reqwest::header::HeaderName::from_bytes(k.as_bytes()).unwrap(),
            v.parse().unwrap(),
        );
    }
    match tokio_tungstenite::connect_async(req).await {
        Ok((ws, resp)) => {
            assert_eq!(resp.status().as_u16(), 101);
            Ok(ws)
        }
        Err(WsError::Http(resp)) => {
            let body = resp
                .body()
                .as_ref()
                .and_then(|b| serde_json::from_slice(b).ok())
                .unwrap_or(Value::Null);
            Err((resp.status().as_u16(), body))
        }
        Err(e) => panic!("ws{query} {headers:?}: neither served nor refused with HTTP: {e}"),
    }
}

/// The next text message as `(type, data)` within `timeout`.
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
                return (v["type"].as_str().unwrap().to_string(), v["data"].clone());
            }
            Message::Ping(_) | Message::Pong(_) => continue,
            other => panic!("unexpected message {other:?}"),
        }
    }
}

async fn hello(ws: &mut Ws) {
    let (t, d) = next_msg(ws, Duration::from_secs(5)).await;
    assert_eq!(t, "hello", "{d}");
}

/// Until a snapshot arrives (events may come first).
async fn a_snapshot(ws: &mut Ws) -> Value {
    loop {
        let (t, d) = next_msg(ws, Duration::from_secs(3)).await;
        if t == "snapshot" {
            return d;
        }
    }
}

#[track_caller]
fn assert_refused(r: &Resp, status: u16, field: &str, what: &str) {
    let (f, reason) = assert_error(r, status, what);
    assert_eq!(f, field, "{what}: {reason}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn cross_site_requests_and_foreign_hosts_are_refused_everywhere_without_a_token() {
    let f = start(demo_config_ephemeral(), |_| {}).await;
    let api = serve_api_opts(f.handle.clone(), opts()).await;
    api.until_all_flying().await;
    let port = api.addr.port();
    let own = format!("http://127.0.0.1:{port}");
    let evil_host = format!("evil.example:{port}");
    let evil_rebound = format!("http://evil.example:{port}");
    let other_port = format!("http://127.0.0.1:{}", port.wrapping_add(1).max(1));
    let before = api.settings().await;
    assert_eq!(api.get_ok("/api/health").await["auth_required"], false);

    for (method, path, body) in mutations() {
        let path = path.as_str();
        let json_body = body.as_ref().map(|b| serde_json::to_vec(b).unwrap());
        let what = |w: &str| format!("{method} {path} {w}");
        // What a form or fetch() on another site sends without a preflight: text/plain.
        let text = json_body.clone().unwrap_or_else(|| b"{}".to_vec());
        let r = send(
            &api,
            method.clone(),
            path,
            &[("origin", EVIL), ("sec-fetch-site", "cross-site")],
            Some(("text/plain", text.clone())),
        )
        .await;
        assert_refused(&r, 403, "sec-fetch-site", &what("from evil.example"));
        // The same without fetch metadata (an older browser): the Origin refuses it.
        let r = send(
            &api,
            method.clone(),
            path,
            &[("origin", EVIL)],
            Some(("text/plain", text.clone())),
        )
        .await;
        assert_refused(&r, 403, "origin", &what("Origin evil.example"));
        // A body-less POST (or JSON) from another origin, another port of this machine, or an
        // opaque one.
        for origin in [EVIL, other_port.as_str(), "null"] {
            let r = send(
                &api,
                method.clone(),
                path,
                &[("origin", origin)],
                json_body.clone().map(|b| ("application/json", b)),
            )
            .await;
            assert_refused(&r, 403, "origin", &what(&format!("Origin {origin}")));
        }
        // DNS rebinding: the page's own name, so its Origin is "same-origin" to the browser.
        for headers in [
            vec![("host", evil_host.as_str())],
            vec![
                ("host", evil_host.as_str()),
                ("origin", evil_rebound.as_str()),
                ("sec-fetch-site", "same-origin"),
            ],
        ] {
            let r = send(
                &api,
                method.clone(),
                path,
                &headers,
                json_body.clone().map(|b| ("application/json", b)),
            )
            .await;
            assert_refused(&r, 403, "host", &what(&format!("{headers:?}")));
        }
        // No Origin (curl), but not JSON: refused too, POSTs included.
        let r = send(
            &api,
            method.clone(),
            path,
            &[],
            Some(("text/plain", text.clone())),
        )
        .await;
        assert_refused(&r, 415, "content-type", &what("text/plain without Origin"));
    }
    api.assert_unchanged(&before, "cross-site and foreign-Host requests")
        .await;
    let v = api.get_ok("/api/vehicles").await;
    assert!(
        v.as_array().unwrap().iter().all(|v| v["phase"] == "flying"),
        "{v}"
    );

    // A rebound page cannot read either.
    for path in ["/api/state", "/api/events", "/", "/app.js", "/api/health"] {
        let r = send(&api, Method::GET, path, &[("host", &evil_host)], None).await;
        assert_refused(
            &r,
            403,
            "host",
            &format!("GET {path} with Host {evil_host}"),
        );
    }

    // The WebSocket: the same refusals at the upgrade.
    for headers in [
        vec![("origin", EVIL)],
        vec![("origin", "null")],
        vec![("origin", other_port.as_str())],
        vec![("sec-fetch-site", "cross-site")],
        vec![("host", evil_host.as_str())],
        vec![
            ("host", evil_host.as_str()),
            ("origin", evil_rebound.as_str()),
        ],
    ] {
        match ws_with(api.addr, "", &headers).await {
            Ok(_) => panic!("the WebSocket was served with {headers:?}"),
            Err((status, body)) => {
                assert_eq!(status, 403, "{headers:?}: {body}");
                let field = body["error"]["field"].as_str().unwrap_or("");
                assert!(
                    ["origin", "host", "sec-fetch-site"].contains(&field),
                    "{headers:?}: {body}"
                );
            }
        }
    }

    // The dashboard from its own address, as a browser sends it: served.
    for (host, origin) in [
        (format!("127.0.0.1:{port}"), own.clone()),
        (
            format!("localhost:{port}"),
            format!("http://localhost:{port}"),
        ),
    ] {
        let headers = [
            ("host", host.as_str()),
            ("origin", origin.as_str()),
            ("sec-fetch-site", "same-origin"),
        ];
        let r = send(&api, Method::GET, "/api/state", &headers, None).await;
        assert_eq!(r.status, StatusCode::OK, "GET from {origin}");
        let r = send(&api, Method::GET, "/", &headers, None).await;
        assert_eq!(r.status, StatusCode::OK, "the page from {origin}");
        let mut ws = ws_with(api.addr, "", &headers)
            .await
            .unwrap_or_else(|e| panic!("the WebSocket from {origin}: {e:?}"));
        hello(&mut ws).await;
        assert_flying_snapshot(
            &a_snapshot(&mut ws).await,
            &["uav1", "uav2", "uav3", "uav4"],
        );
    }
    let headers = [("origin", own.as_str()), ("sec-fetch-site", "same-origin")];
    let r = send(
        &api,
        Method::PUT,
        "/api/gains",
        &headers,
        Some(("application/json", br#"{"k_d": 4.5}"#.to_vec())),
    )
    .await;
    assert_eq!(r.status, StatusCode::OK, "PUT from {own}: {:?}", r.body);
    assert_eq!(api.get_ok("/api/gains").await["gains"]["k_d"], 4.5);
    // The dashboard's POSTs carry `{}` as JSON.
    let r = send(
        &api,
        Method::POST,
        "/api/vehicles/uav4/hold",
        &headers,
        Some(("application/json; charset=utf-8", b"{}".to_vec())),
    )
    .await;
    assert_eq!(r.status, StatusCode::OK, "hold from {own}: {:?}", r.body);
    assert_eq!(r.body["phase"], "holding");
    // Without a body and without an Origin (curl -X POST): served.
    let r = api.post("/api/vehicles/uav4/resume").await;
    assert_eq!(r.status, StatusCode::OK, "resume: {:?}", r.body);
    f.service.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn configured_host_names_and_the_cors_origin_are_accepted_and_nothing_else() {
    let service = idle_service().await;
    let api = serve_api_opts(
        service.handle(),
        ApiOptions {
            allowed_hosts: vec!["gcs.test".into(), "proxy.test:8443".into()],
            cors_origin: Some("http://ui.test:3000".into()),
            ..opts()
        },
    )
    .await;
    let port = api.addr.port();
    let body = || Some(("application/json", br#"{"k_d": 4.4}"#.to_vec()));
    for headers in [
        vec![("host", format!("gcs.test:{port}"))],
        vec![("host", "gcs.test".to_string())],
        vec![
            ("host", "proxy.test:8443".to_string()),
            ("origin", "https://proxy.test:8443".to_string()),
        ],
        vec![
            ("host", "gcs.test".to_string()),
            ("origin", "https://gcs.test".to_string()),
        ],
        // The CORS origin is another site: its fetch metadata says so.
        vec![
            ("origin", "http://ui.test:3000".to_string()),
            ("sec-fetch-site", "cross-site".to_string()),
        ],
    ] {
        let h: Vec<(&str, &str)> = headers.iter().map(|(k, v)| (*k, v.as_str())).collect();
        let r = send(&api, Method::PUT, "/api/gains", &h, body()).await;
        assert_eq!(r.status, StatusCode::OK, "{h:?}: {:?}", r.body);
    }
    for (headers, field) in [
        (vec![("host", "proxy.test:8444".to_string())], "host"),
        (vec![("host", "proxy.test".to_string())], "host"),
        (vec![("host", "sub.gcs.test".to_string())], "host"),
        (
            vec![("origin", "http://ui.test:3001".to_string())],
            "origin",
        ),
        (
            vec![("origin", "http://sub.gcs.test".to_string())],
            "origin",
        ),
    ] {
        let h: Vec<(&str, &str)> = headers.iter().map(|(k, v)| (*k, v.as_str())).collect();
        let r = send(&api, Method::PUT, "/api/gains", &h, body()).await;
        assert_refused(&r, 403, field, &format!("{h:?}"));
    }
    // Bad options are refused before anything binds, naming what is wrong.
    for (o, words) in [
        (
            ApiOptions {
                allowed_hosts: vec!["http://gcs.test/".into()],
                ..opts()
            },
            "allowed host",
        ),
        (
            ApiOptions {
                ws_max_clients: 0,
                ..opts()
            },
            "ws_max_clients",
        ),
        (
            ApiOptions {
                rate_limit: Some(RateLimit {
                    per_s: 0.0,
                    burst: 10,
                }),
                ..opts()
            },
            "per_s",
        ),
    ] {
        let e = gcs::api::serve(service.handle(), o)
            .await
            .expect_err("bad options");
        assert!(e.to_string().contains(words), "{e}");
    }
    service.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_token_guards_every_route_but_the_health_and_the_page_and_may_hold_plus_slash_equals() {
    const TOKEN: &str = "ab+c/d=";
    // As the dashboard's URLSearchParams writes it.
    const ENCODED: &str = "ab%2Bc%2Fd%3D";
    let service = idle_service().await;
    let mut api = serve_api_opts(
        service.handle(),
        ApiOptions {
            token: Some(TOKEN.into()),
            ..opts()
        },
    )
    .await;
    // Requests below choose their token explicitly.
    api.token = None;
    for p in ["/api/health", "/", "/index.html", "/app.js", "/api.js"] {
        assert_eq!(api.get(p).await.status, StatusCode::OK, "GET {p}");
    }
    for p in [
        "/api/state",
        "/api/vehicles",
        "/api/vehicles/uav1",
        "/api/formation",
        "/api/reference",
        "/api/gains",
        "/api/events",
        "/api/openapi.json",
        "/api/nosuch",
    ] {
        let r = api.get(p).await;
        assert_refused(&r, 401, "authorization", &format!("GET {p}"));
        let r = api.raw(Method::GET, p, None, Some(TOKEN)).await;
        assert!(
            r.status != StatusCode::UNAUTHORIZED && r.status.as_u16() < 500,
            "GET {p} with the token: {} {:?}",
            r.status,
            r.body
        );
        // ?token= is for the WebSocket only.
        let r = api.get(&format!("{p}?token={ENCODED}")).await;
        assert_eq!(r.status, StatusCode::UNAUTHORIZED, "GET {p}?token=");
    }
    let r = api
        .put_as("/api/gains", &json!({"k_d": 4.5}), Some(TOKEN))
        .await;
    assert_eq!(r.status, StatusCode::OK, "{:?}", r.body);

    // The live view: the encoded token decodes to the token; written raw, `+` is a space.
    let mut ws = ws_with(api.addr, &format!("?token={ENCODED}"), &[])
        .await
        .expect("?token= percent-encoded is accepted");
    hello(&mut ws).await;
    a_snapshot(&mut ws).await;
    let mut ws2 = ws_with(api.addr, "", &[("authorization", "Bearer ab+c/d=")])
        .await
        .expect("the header is accepted");
    hello(&mut ws2).await;
    for q in [
        "?token=ab+c/d=".to_string(),
        "?token=ab%2Bc%2Fd".to_string(),
        format!("?token={ENCODED}&token={ENCODED}"),
        "".to_string(),
    ] {
        match ws_with(api.addr, &q, &[]).await {
            Ok(_) => panic!("ws{q} was served"),
            Err((status, body)) => {
                assert_eq!(status, 401, "ws{q}: {body}");
                assert_eq!(body["error"]["field"], "authorization");
            }
        }
    }
    service.stop().await;
}

/// `n` mutating requests as fast as they go from `client`; the statuses and the time taken.
async fn burst(
    client: &reqwest::Client,
    url: &str,
    n: usize,
) -> (Vec<reqwest::Response>, Duration) {
    let t0 = Instant::now();
    let mut out = Vec::new();
    for _ in 0..n {
        out.push(client.post(url).send().await.unwrap());
    }
    (out, t0.elapsed())
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn mutations_are_rate_limited_per_client_with_retry_after() {
    let service = idle_service().await;
    // The documented default: 20 a second, bursts of 40.
    let api = serve_api_opts(service.handle(), opts()).await;
    // An unknown action: refused (404) by the route, after the limit counted it.
    let url = api.url("/api/fleet/nosuch");
    let (rs, took) = burst(&api.client, &url, 60).await;
    let served = rs
        .iter()
        .take_while(|r| r.status() != StatusCode::TOO_MANY_REQUESTS)
        .count();
    let refill = 20.0 * took.as_secs_f64();
    eprintln!("default limit: {served} of 60 in {took:?} before the first 429");
    assert!(
        served >= 40 && served as f64 <= 40.0 + refill + 1.0,
        "{served} served before a 429 in {took:?}"
    );
    for r in &rs[..served] {
        assert_eq!(r.status(), StatusCode::NOT_FOUND);
    }
    service.stop().await;

    let service = idle_service().await;
    let api = serve_api_opts(
        service.handle(),
        ApiOptions {
            rate_limit: Some(RateLimit {
                per_s: 2.0,
                burst: 5,
            }),
            ..opts()
        },
    )
    .await;
    let url = api.url("/api/fleet/nosuch");
    let (rs, took) = burst(&api.client, &url, 8).await;
    assert!(
        took < Duration::from_millis(400),
        "too slow to test: {took:?}"
    );
    let statuses: Vec<u16> = rs.iter().map(|r| r.status().as_u16()).collect();
    assert_eq!(
        statuses,
        [404, 404, 404, 404, 404, 429, 429, 429],
        "{took:?}"
    );
    let limited = rs.into_iter().nth(5).unwrap();
    let retry_after: u64 = limited
        .headers()
        .get("retry-after")
        .expect("a 429 says when to come back")
        .to_str()
        .unwrap()
        .parse()
        .unwrap();
    assert_eq!(retry_after, 1, "one request refills in 0.5 s, said as 1 s");
    let r = Resp {
        status: limited.status(),
        content_type: limited
            .headers()
            .get("content-type")
            .unwrap()
            .to_str()
            .unwrap()
            .to_string(),
        body: limited.json().await.unwrap(),
    };
    assert_refused(&r, 429, "rate", "the 429");
    // Reads are not limited; PUTs and the WebSocket upgrade are.
    api.get_ok("/api/state").await;
    let r = api.put("/api/gains", &json!({"k_d": 4.5})).await;
    assert_refused(&r, 429, "rate", "PUT while limited");
    match ws_with(api.addr, "", &[]).await {
        Err((429, body)) => assert_eq!(body["error"]["field"], "rate"),
        other => panic!("the WebSocket while limited: {:?}", other.map(|_| ())),
    }
    // Another client address has a bucket of its own.
    let other = reqwest::Client::builder()
        .local_address(std::net::IpAddr::from([127, 0, 0, 2]))
        .build()
        .unwrap();
    let r = other.post(&url).send().await.unwrap();
    assert_eq!(
        r.status(),
        StatusCode::NOT_FOUND,
        "127.0.0.2 is not limited"
    );
    // After Retry-After, served again.
    tokio::time::sleep(Duration::from_secs(retry_after)).await;
    let r = api.client.post(&url).send().await.unwrap();
    assert_eq!(r.status(), StatusCode::NOT_FOUND);
    service.stop().await;

    // With a token, wrong guesses are counted too, reads included.
    let service = idle_service().await;
    let api = serve_api_opts(
        service.handle(),
        ApiOptions {
            token: Some("s3cret".into()),
            rate_limit: Some(RateLimit {
                per_s: 2.0,
                burst: 5,
            }),
            ..opts()
        },
    )
    .await;
    let mut statuses = Vec::new();
    for i in 0..7 {
        statuses.push(
            api.raw(Method::GET, "/api/state", None, Some(&format!("guess{i}")))
                .await
                .status
                .as_u16(),
        );
    }
    assert_eq!(statuses, [401, 401, 401, 401, 401, 429, 429]);
    // The right token still reads (reads with it are not counted).
    for _ in 0..10 {
        let r = api
            .raw(Method::GET, "/api/state", None, Some("s3cret"))
            .await;
        assert_eq!(r.status, StatusCode::OK);
    }
    service.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_oversized_inbound_frame_closes_only_that_client() {
    let service = idle_service().await;
    let api = serve_api_opts(service.handle(), opts()).await;
    let mut a = ws_with(api.addr, "", &[]).await.unwrap();
    let mut b = ws_with(api.addr, "", &[]).await.unwrap();
    hello(&mut a).await;
    hello(&mut b).await;
    a_snapshot(&mut a).await;
    // Small messages are fine (and ignored).
    a.send(Message::Text("hi".into())).await.unwrap();
    a.send(Message::Ping(vec![1, 2, 3].into())).await.unwrap();
    a_snapshot(&mut a).await;

    a.send(Message::Text("x".repeat(64 * 1024).into()))
        .await
        .unwrap();
    let until = Instant::now() + Duration::from_secs(5);
    let close = loop {
        let left = until.saturating_duration_since(Instant::now());
        match tokio::time::timeout(left, a.next()).await {
            Err(_) => panic!("the oversized client is still open after 5 s"),
            Ok(Some(Ok(Message::Close(c)))) => break c,
            Ok(Some(Ok(_))) => continue,
            Ok(other) => panic!("ended without a close frame: {other:?}"),
        }
    };
    let close = close.expect("a close frame with a code");
    assert_eq!(close.code, CloseCode::Size, "{close:?}");
    assert!(close.reason.as_str().contains("4096"), "{close:?}");
    // The other client is unaffected, and a new one is served.
    for _ in 0..5 {
        a_snapshot(&mut b).await;
    }
    let mut c = ws_with(api.addr, "", &[]).await.unwrap();
    hello(&mut c).await;

    // A frame that claims 15 MiB: closed on its header, long before the payload could arrive
    // (this client sends only 1 KiB of it and waits).
    use tokio::io::AsyncWriteExt;
    let mut raw = StuckClient::connect(api.addr, "/api/ws").await;
    let mut frame = vec![0x81u8, 0x80 | 127];
    frame.extend_from_slice(&(15u64 << 20).to_be_bytes());
    frame.extend_from_slice(&[1, 2, 3, 4]);
    frame.extend_from_slice(&[b'x'; 1024]);
    raw.stream.write_all(&frame).await.unwrap();
    let t0 = Instant::now();
    let d = raw.drain(Duration::from_secs(5)).await;
    assert!(
        d.ended,
        "the 15 MiB claim did not end the connection: {d:?}"
    );
    assert_eq!(d.last_opcode, Some(8), "a close frame last: {d:?}");
    assert!(t0.elapsed() < Duration::from_secs(4), "{:?}", t0.elapsed());
    a_snapshot(&mut b).await;
    a_snapshot(&mut c).await;
    service.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn client_n_plus_1_is_refused_with_503_until_a_slot_frees() {
    let service = idle_service().await;
    let api = serve_api_opts(
        service.handle(),
        ApiOptions {
            ws_max_clients: 3,
            ..opts()
        },
    )
    .await;
    let mut clients = Vec::new();
    for _ in 0..3 {
        let mut ws = ws_with(api.addr, "", &[]).await.expect("within the limit");
        hello(&mut ws).await;
        clients.push(ws);
    }
    for _ in 0..2 {
        match ws_with(api.addr, "", &[]).await {
            Ok(_) => panic!("client 4 of 3 was served"),
            Err((status, body)) => {
                assert_eq!(status, 503, "{body}");
                assert_eq!(body["error"]["field"], "websocket", "{body}");
                assert!(
                    body["error"]["reason"].as_str().unwrap().contains('3'),
                    "{body}"
                );
            }
        }
    }
    // The ones connected are still served.
    for ws in &mut clients {
        a_snapshot(ws).await;
    }
    // One leaves: its place is given to the next.
    let mut gone = clients.pop().unwrap();
    gone.close(None).await.unwrap();
    drop(gone);
    let mut next = eventually(Duration::from_secs(3), "a freed slot", || async {
        ws_with(api.addr, "", &[]).await.ok()
    })
    .await;
    hello(&mut next).await;
    match ws_with(api.addr, "", &[]).await {
        Err((503, _)) => {}
        other => panic!("client 4 of 3 again: {:?}", other.map(|_| ())),
    }
    service.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_lagging_client_is_told_how_many_events_it_missed_and_gets_them_from_the_history() {
    // More events than the broadcast holds (1024) on top of what the stuck socket's buffers
    // take (a few MB at most, with this size), fewer than the history keeps (2000).
    const EVENTS: usize = 1900;
    const PAD_BYTES: usize = 8 * 1024;
    let service = idle_service().await;
    let api = serve_api_opts(service.handle(), opts()).await;
    let h = service.handle();
    let stuck = StuckClient::connect(api.addr, "/api/ws").await;
    // Until the hello and the first snapshot have left the server (its queue moved).
    eventually(Duration::from_secs(5), "the server sends", || async {
        stuck.server_side().filter(|e| e.tx_queue > 0).map(|_| ())
    })
    .await;
    let first_id = h.events().last_id() + 1;
    let pad = "p".repeat(PAD_BYTES);
    for i in 0..EVENTS {
        h.events().emit(
            None,
            EventKind::Info {
                text: format!("lag {i} {pad}"),
            },
        );
    }
    let last_id = h.events().last_id();
    // Read again, at once: the server's blocked send must not reach its 2 s timeout. With the
    // 1 KiB window of the stall the 15 MB would take minutes: open it to 64 KiB.
    {
        use std::os::fd::AsRawFd;
        let size: libc::c_int = 64 * 1024;
        // SAFETY: a valid socket and an int option of the size given.
        let rc = unsafe {
            libc::setsockopt(
                stuck.stream.as_raw_fd(),
                libc::SOL_SOCKET,
                libc::SO_RCVBUF,
                (&size as *const libc::c_int).cast(),
                std::mem::size_of::<libc::c_int>() as libc::socklen_t,
            )
        };
        assert_eq!(rc, 0, "SO_RCVBUF");
    }
    let mut ws = tokio_tungstenite::WebSocketStream::from_raw_socket(
        tokio_tungstenite::MaybeTlsStream::Plain(stuck.stream),
        tokio_tungstenite::tungstenite::protocol::Role::Client,
        None,
    )
    .await;
    let mut lagged = Vec::new();
    let mut ours = Vec::new();
    let mut ids = Vec::new();
    let until = Instant::now() + Duration::from_secs(30);
    while ids.last().is_none_or(|&id| id < last_id) {
        let left = until.saturating_duration_since(Instant::now());
        assert!(
            !left.is_zero(),
            "only {} of {EVENTS} events within 30 s (lagged: {lagged:?})",
            ours.len()
        );
        let (t, d) = next_msg(&mut ws, left).await;
        match t.as_str() {
            "lagged" => lagged.push(d),
            "event" => {
                ids.push(d["id"].as_u64().unwrap());
                if let Some(text) = d["text"].as_str().filter(|t| t.starts_with("lag ")) {
                    let i: usize = text.split(' ').nth(1).unwrap().parse().unwrap();
                    ours.push(i);
                }
            }
            _ => {}
        }
    }
    eprintln!(
        "lagged messages: {lagged:?}; {} events received",
        ours.len()
    );
    assert!(!lagged.is_empty(), "the client lagged and was not told");
    for l in &lagged {
        assert_eq!(keys(l), set(&["missed", "lost"]), "{l}");
        assert!(l["missed"].as_u64().unwrap() > 0, "{l}");
        assert_eq!(l["lost"], 0, "the history holds every event: {l}");
    }
    // Every event exactly once, in order: the missed ones came from the history.
    assert!(
        ids.windows(2).all(|w| w[0] < w[1]),
        "ids go up without repeats"
    );
    assert_eq!(ours, (0..EVENTS).collect::<Vec<_>>(), "every event once");
    let ours_ids: BTreeSet<u64> = ids.iter().copied().filter(|&i| i >= first_id).collect();
    assert_eq!(ours_ids.len(), EVENTS);
    // The live feed goes on after the backfill.
    h.events().emit(
        None,
        EventKind::Info {
            text: "after".into(),
        },
    );
    loop {
        let (t, d) = next_msg(&mut ws, Duration::from_secs(5)).await;
        if t == "event" && d["text"] == "after" {
            assert_eq!(d["id"].as_u64().unwrap(), last_id + 1);
            break;
        }
    }
    service.stop().await;
}
