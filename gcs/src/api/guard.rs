//! The checks every request passes before it reaches a route (docs/api.md §2), in this order:
//!
//! 1. `Host` must name this service: the bound address, `localhost` on a loopback or wildcard
//!    bind, any IP literal on a wildcard bind, or a name given in `ApiOptions::allowed_hosts`.
//!    A page that rebinds its own DNS name to this machine sends its own name: refused (403), on
//!    every request, so it can neither act nor read.
//! 2. On a mutating request (anything but GET, HEAD, OPTIONS) and on the WebSocket upgrade, the
//!    browser's word on where the request comes from: `Origin` absent (a non-browser client) or
//!    one of ours (`http(s)://` + an allowed host, or `ApiOptions::cors_origin`), and no
//!    `Sec-Fetch-Site: cross-site`. A foreign page's "simple" request (no preflight) is refused
//!    (403) before it does anything.
//! 3. The per-client rate limit, on mutating requests, WebSocket upgrades and requests with a
//!    wrong token (429 with `Retry-After`).
//! 4. The token, when one is configured: every `/api/` route but `/api/health` needs
//!    `Authorization: Bearer TOKEN` (the WebSocket also `?token=`, percent-decoded like any
//!    query parameter); the dashboard's own files do not (they hold no secret).
//! 5. A mutating request that carries a body must say `Content-Type: application/json` (415):
//!    `text/plain` and form bodies are what a browser sends cross-site without asking.

use std::collections::HashMap;
use std::net::{IpAddr, SocketAddr};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use axum::extract::{ConnectInfo, Query, Request, State};
use axum::http::{header, HeaderMap, HeaderValue, Method, StatusCode};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};
use serde::Deserialize;

use super::error::ApiError;

/// A token bucket per client: `per_s` requests a second on average, `burst` at once.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RateLimit {
    pub per_s: f64,
    pub burst: u32,
}

impl Default for RateLimit {
    fn default() -> Self {
        Self {
            per_s: 20.0,
            burst: 40,
        }
    }
}

impl RateLimit {
    /// A limit that cannot work (no refill, no burst) is an error naming the field.
    pub fn check(&self) -> anyhow::Result<()> {
        anyhow::ensure!(
            self.per_s.is_finite() && self.per_s > 0.0,
            "api rate limit per_s: {} is not a positive number of requests a second",
            self.per_s
        );
        anyhow::ensure!(self.burst >= 1, "api rate limit burst: must be at least 1");
        Ok(())
    }
}

/// Which `Host` (and `Origin` authority) names this service.
#[derive(Debug, Clone)]
pub struct Hosts {
    bound: SocketAddr,
    /// Lower-case, without a trailing dot; `None` port: any.
    names: Vec<(String, Option<u16>)>,
}

impl Hosts {
    /// `allowed`: names (`gcs.lan`, any port) or `name:port` (that port only) beyond the bound
    /// address.
    pub fn new(bound: SocketAddr, allowed: &[String]) -> anyhow::Result<Self> {
        let mut names = Vec::new();
        for a in allowed {
            let (host, port) = split_authority(a.trim())
                .filter(|(h, _)| !h.is_empty())
                .ok_or_else(|| {
                    anyhow::anyhow!("api allowed host '{a}': not a host name or host:port")
                })?;
            names.push((host, port));
        }
        Ok(Self { bound, names })
    }

    /// Whether `authority` (`host`, `host:port`, `[v6]:port`) is this service; a missing port
    /// is `default_port` (80 in a `Host` header, the scheme's in an `Origin`).
    pub fn allows(&self, authority: &str, default_port: u16) -> bool {
        let Some((host, port)) = split_authority(authority) else {
            return false;
        };
        let port_or_default = port.unwrap_or(default_port);
        if self
            .names
            .iter()
            .any(|(n, p)| *n == host && p.is_none_or(|p| p == port_or_default))
        {
            return true;
        }
        if port_or_default != self.bound.port() {
            return false;
        }
        let bound_ip = self.bound.ip();
        let ip = host
            .strip_prefix('[')
            .and_then(|h| h.strip_suffix(']'))
            .unwrap_or(&host)
            .parse::<IpAddr>();
        match ip {
            // An IP literal cannot be a rebound DNS name: on a wildcard bind any of this
            // machine's addresses may be the one the client used.
            Ok(ip) => {
                ip == bound_ip
                    || bound_ip.is_unspecified()
                    || (bound_ip.is_loopback() && ip.is_loopback())
            }
            Err(_) => host == "localhost" && (bound_ip.is_loopback() || bound_ip.is_unspecified()),
        }
    }

    /// The names accepted, for error messages.
    fn describe(&self) -> String {
        let port = self.bound.port();
        let ip = self.bound.ip();
        let mut out = Vec::new();
        if ip.is_unspecified() {
            out.push(format!("any IP address of this machine with port {port}"));
        } else {
            out.push(self.bound.to_string());
        }
        if ip.is_loopback() || ip.is_unspecified() {
            out.push(format!("localhost:{port}"));
        }
        for (n, p) in &self.names {
            out.push(match p {
                Some(p) => format!("{n}:{p}"),
                None => n.clone(),
            });
        }
        out.join(", ")
    }
}

/// `host[:port]` to the lower-case host (IPv6 kept in brackets, a trailing dot dropped) and the
/// port; `None` when it is not an authority (a path, user info, an empty or bad port).
fn split_authority(a: &str) -> Option<(String, Option<u16>)> {
    if a.is_empty() || a.contains(['/', '@', '?', '#', ' ']) {
        return None;
    }
    let (host, port) = if a.starts_with('[') {
        let end = a.find(']')?;
        let rest = &a[end + 1..];
        let port = match rest.strip_prefix(':') {
            Some(p) => Some(p),
            None if rest.is_empty() => None,
            None => return None,
        };
        (&a[..=end], port)
    } else {
        match a.rsplit_once(':') {
            Some((h, p)) if !h.contains(':') => (h, Some(p)),
            Some(_) => return None,
            None => (a, None),
        }
    };
    let port = match port {
        Some(p) => Some(p.parse::<u16>().ok()?),
        None => None,
    };
    let host = host.strip_suffix('.').unwrap_or(host).to_ascii_lowercase();
    Some((host, port))
}

/// Buckets kept before full ones (which carry no information) are forgotten; past twice this,
/// new clients share one bucket rather than grow the map further.
const BUCKETS_KEPT: usize = 4096;

#[derive(Debug)]
struct Bucket {
    tokens: f64,
    at: Instant,
}

/// Per-client token buckets. IPv6 clients are counted per /64, the block one host usually
/// holds, so that a client cannot escape its bucket by changing its address within it.
#[derive(Debug)]
pub struct Limiter {
    limit: RateLimit,
    buckets: Mutex<HashMap<IpAddr, Bucket>>,
}

impl Limiter {
    pub fn new(limit: RateLimit) -> Self {
        Self {
            limit,
            buckets: Mutex::new(HashMap::new()),
        }
    }

    fn key(ip: IpAddr) -> IpAddr {
        match ip {
            IpAddr::V6(v6) => match v6.to_ipv4_mapped() {
                Some(v4) => IpAddr::V4(v4),
                None => IpAddr::V6((u128::from(v6) & !((1u128 << 64) - 1)).into()),
            },
            v4 => v4,
        }
    }

    /// Takes one request from `ip`'s bucket, or says how long until there is one.
    pub fn take(&self, ip: IpAddr, now: Instant) -> Result<(), Duration> {
        let burst = f64::from(self.limit.burst);
        let per_s = self.limit.per_s;
        let mut map = self.buckets.lock().unwrap_or_else(|p| p.into_inner());
        if map.len() >= BUCKETS_KEPT {
            map.retain(|_, b| b.tokens + now.duration_since(b.at).as_secs_f64() * per_s < burst);
        }
        let key = if map.len() >= 2 * BUCKETS_KEPT {
            IpAddr::V6(std::net::Ipv6Addr::UNSPECIFIED)
        } else {
            Self::key(ip)
        };
        let b = map.entry(key).or_insert(Bucket {
            tokens: burst,
            at: now,
        });
        b.tokens = (b.tokens + now.duration_since(b.at).as_secs_f64() * per_s).min(burst);
        b.at = now;
        if b.tokens >= 1.0 {
            b.tokens -= 1.0;
            Ok(())
        } else {
            Err(Duration::from_secs_f64((1.0 - b.tokens) / per_s))
        }
    }
}

/// Everything the checks need, built once when the API binds.
pub struct Guard {
    hosts: Hosts,
    cors_origin: Option<String>,
    token: Option<Arc<[u8]>>,
    limiter: Option<Limiter>,
}

impl Guard {
    pub fn new(
        hosts: Hosts,
        cors_origin: Option<String>,
        token: Option<&str>,
        limit: Option<RateLimit>,
    ) -> Self {
        Self {
            hosts,
            cors_origin: cors_origin.map(|o| o.trim_end_matches('/').to_string()),
            token: token.map(|t| Arc::from(t.as_bytes())),
            limiter: limit.map(Limiter::new),
        }
    }

    /// `Origin` is absent, ours, or the configured CORS origin.
    fn origin_allowed(&self, origin: &str) -> bool {
        if self.cors_origin.as_deref() == Some(origin.trim_end_matches('/')) {
            return true;
        }
        let (default_port, authority) = if let Some(a) = origin.strip_prefix("http://") {
            (80, a)
        } else if let Some(a) = origin.strip_prefix("https://") {
            (443, a)
        } else {
            // Including "null": a sandboxed frame, a file, a redirect across origins.
            return false;
        };
        self.hosts.allows(authority, default_port)
    }

    fn token_ok(&self, token: &[u8], req: &Request, ws: bool) -> bool {
        let bearer = req
            .headers()
            .get(header::AUTHORIZATION)
            .and_then(|v| v.to_str().ok())
            .and_then(|v| v.strip_prefix("Bearer "))
            .map(str::as_bytes);
        if bearer.is_some_and(|g| constant_time_eq(g, token)) {
            return true;
        }
        // Browsers cannot set headers on a WebSocket: the token may come as ?token=, decoded
        // as the dashboard's URLSearchParams encoded it.
        ws && Query::<TokenQuery>::try_from_uri(req.uri())
            .ok()
            .and_then(|Query(q)| q.token)
            .is_some_and(|g| constant_time_eq(g.as_bytes(), token))
    }
}

#[derive(Deserialize)]
struct TokenQuery {
    token: Option<String>,
}

/// Equal without an early exit, so the time taken says nothing about how much of the token was
/// right (the length of the token is not a secret worth hiding).
fn constant_time_eq(a: &[u8], b: &[u8]) -> bool {
    if a.len() != b.len() {
        return false;
    }
    let mut diff = 0u8;
    for (x, y) in a.iter().zip(b) {
        diff |= x ^ y;
    }
    std::hint::black_box(diff) == 0
}

fn header_str(headers: &HeaderMap, name: header::HeaderName) -> Option<&str> {
    headers.get(name).map(|v| v.to_str().unwrap_or("\u{fffd}"))
}

fn forbidden(field: &str, reason: String) -> Response {
    ApiError::new(StatusCode::FORBIDDEN, field, reason).into_response()
}

fn too_many(wait: Duration) -> Response {
    let secs = wait.as_secs_f64().ceil().max(1.0) as u64;
    let mut r = ApiError::new(
        StatusCode::TOO_MANY_REQUESTS,
        "rate",
        format!("too many requests from this address: try again in {secs} s"),
    )
    .into_response();
    r.headers_mut()
        .insert(header::RETRY_AFTER, HeaderValue::from(secs));
    r
}

/// Whether the request carries a body (a length above 0, or chunked).
fn has_body(headers: &HeaderMap) -> bool {
    headers.contains_key(header::TRANSFER_ENCODING)
        || header_str(headers, header::CONTENT_LENGTH)
            .is_some_and(|l| l.trim().parse::<u64>().map_or(true, |n| n > 0))
}

fn is_json(headers: &HeaderMap) -> bool {
    header_str(headers, header::CONTENT_TYPE).is_some_and(|ct| {
        ct.split(';')
            .next()
            .is_some_and(|m| m.trim().eq_ignore_ascii_case("application/json"))
    })
}

/// The middleware: the checks of this module's header, then the route.
pub async fn check(State(g): State<Arc<Guard>>, req: Request, next: Next) -> Response {
    let headers = req.headers();
    let host = header_str(headers, header::HOST)
        .map(str::to_string)
        .or_else(|| req.uri().authority().map(|a| a.to_string()));
    match &host {
        Some(h) if g.hosts.allows(h, 80) => {}
        Some(h) => {
            return forbidden(
                "host",
                format!(
                    "Host '{h}' is not this service's address ({}); another name for it must \
                     be allowed with --api-allow-host",
                    g.hosts.describe()
                ),
            )
        }
        None => return forbidden("host", "the request has no Host".into()),
    }

    let path = req.uri().path();
    let ws = path == "/api/ws";
    let mutating = !matches!(*req.method(), Method::GET | Method::HEAD | Method::OPTIONS);
    if mutating || ws {
        let origin = header_str(headers, header::ORIGIN);
        let cors =
            origin.is_some_and(|o| g.cors_origin.as_deref() == Some(o.trim_end_matches('/')));
        if !cors {
            if header_str(headers, header::HeaderName::from_static("sec-fetch-site"))
                .is_some_and(|s| s.eq_ignore_ascii_case("cross-site"))
            {
                return forbidden(
                    "sec-fetch-site",
                    "the browser says this request comes from another site".into(),
                );
            }
            if let Some(o) = origin.filter(|o| !g.origin_allowed(o)) {
                return forbidden(
                    "origin",
                    format!(
                        "Origin '{o}' is not this service ({}) nor service.api_cors_origin",
                        g.hosts.describe()
                    ),
                );
            }
        }
    }

    let client = req
        .extensions()
        .get::<ConnectInfo<SocketAddr>>()
        .map(|c| c.0.ip());
    let take = |g: &Guard| match (&g.limiter, client) {
        (Some(l), Some(ip)) => l.take(ip, Instant::now()),
        // Without the peer's address (a router served without connect info) there is no
        // client to count.
        _ => Ok(()),
    };
    if mutating || ws {
        if let Err(wait) = take(&g) {
            return too_many(wait);
        }
    }

    if let Some(token) = &g.token {
        let open = !path.starts_with("/api/") || path == "/api/health";
        if !open && !g.token_ok(token, &req, ws) {
            // A wrong guess costs a request from the bucket too (a mutation already paid).
            if !(mutating || ws) {
                if let Err(wait) = take(&g) {
                    return too_many(wait);
                }
            }
            return ApiError::new(
                StatusCode::UNAUTHORIZED,
                "authorization",
                "this request needs Authorization: Bearer TOKEN",
            )
            .into_response();
        }
    }

    if mutating && has_body(req.headers()) && !is_json(req.headers()) {
        return ApiError::new(
            StatusCode::UNSUPPORTED_MEDIA_TYPE,
            "content-type",
            "send the body as JSON (Content-Type: application/json)",
        )
        .into_response();
    }
    next.run(req).await
}

#[cfg(test)]
mod tests {
    use super::*;

    fn hosts(bound: &str, allowed: &[&str]) -> Hosts {
        let allowed: Vec<String> = allowed.iter().map(|s| s.to_string()).collect();
        Hosts::new(bound.parse().unwrap(), &allowed).unwrap()
    }

    #[test]
    fn a_loopback_bind_accepts_its_own_names_on_its_port_only() {
        let h = hosts("127.0.0.1:18123", &[]);
        for ok in [
            "127.0.0.1:18123",
            "localhost:18123",
            "LOCALHOST:18123",
            "localhost.:18123",
            "[::1]:18123",
        ] {
            assert!(h.allows(ok, 80), "{ok}");
        }
        for bad in [
            "evil.example:18123",
            "127.0.0.1:18124",
            "localhost",
            "127.0.0.1",
            "localhost.evil.example:18123",
            "192.168.1.5:18123",
            "127.0.0.1:18123/x",
            "user@127.0.0.1:18123",
            "127.0.0.1:",
            "127.0.0.1:99999",
            "",
        ] {
            assert!(!h.allows(bad, 80), "{bad}");
        }
        // Port 80 may go unsaid.
        assert!(hosts("127.0.0.1:80", &[]).allows("localhost", 80));
    }

    #[test]
    fn configured_names_match_any_port_or_the_one_given() {
        let h = hosts("127.0.0.1:8080", &["gcs.lan", "Proxy.Example:8443"]);
        assert!(h.allows("gcs.lan", 80));
        assert!(h.allows("GCS.lan:9999", 80));
        assert!(h.allows("proxy.example:8443", 80));
        assert!(!h.allows("proxy.example:8444", 80));
        assert!(!h.allows("proxy.example", 80));
        assert!(!h.allows("evil.gcs.lan", 80));
        assert!(Hosts::new("127.0.0.1:1".parse().unwrap(), &["a:b".into()]).is_err());
        assert!(Hosts::new("127.0.0.1:1".parse().unwrap(), &["http://x".into()]).is_err());
    }

    #[test]
    fn a_wildcard_bind_accepts_ip_literals_and_localhost_but_no_other_name() {
        let h = hosts("0.0.0.0:8080", &[]);
        assert!(h.allows("192.168.1.5:8080", 80));
        assert!(h.allows("10.0.0.7:8080", 80));
        assert!(h.allows("localhost:8080", 80));
        assert!(!h.allows("192.168.1.5:8081", 80));
        assert!(!h.allows("mybox.local:8080", 80));
        let h = hosts("192.168.1.5:8080", &[]);
        assert!(h.allows("192.168.1.5:8080", 80));
        assert!(!h.allows("10.0.0.7:8080", 80));
        assert!(!h.allows("localhost:8080", 80));
    }

    #[test]
    fn origins_are_ours_the_cors_one_or_refused() {
        let g = Guard::new(
            hosts("127.0.0.1:8080", &["gcs.lan"]),
            Some("http://ui.example/".into()),
            None,
            None,
        );
        for ok in [
            "http://127.0.0.1:8080",
            "http://localhost:8080",
            "https://gcs.lan",
            "http://gcs.lan:3000",
            "http://ui.example",
        ] {
            assert!(g.origin_allowed(ok), "{ok}");
        }
        for bad in [
            "null",
            "http://evil.example",
            "http://127.0.0.1:8081",
            "http://localhost",
            "https://localhost:8080.evil.example",
            "file://",
            "ws://127.0.0.1:8080",
        ] {
            assert!(!g.origin_allowed(bad), "{bad}");
        }
    }

    #[test]
    fn the_bucket_allows_its_burst_then_its_rate() {
        let l = Limiter::new(RateLimit {
            per_s: 10.0,
            burst: 3,
        });
        let ip: IpAddr = "127.0.0.1".parse().unwrap();
        let other: IpAddr = "127.0.0.2".parse().unwrap();
        let t0 = Instant::now();
        for _ in 0..3 {
            assert!(l.take(ip, t0).is_ok());
        }
        let wait = l.take(ip, t0).unwrap_err();
        assert!((wait.as_secs_f64() - 0.1).abs() < 1e-9, "{wait:?}");
        assert!(
            l.take(other, t0).is_ok(),
            "another client has its own bucket"
        );
        assert!(l.take(ip, t0 + Duration::from_millis(100)).is_ok());
        assert!(l.take(ip, t0 + Duration::from_millis(100)).is_err());
        // One /64 is one client.
        let a: IpAddr = "2001:db8::1".parse().unwrap();
        let b: IpAddr = "2001:db8::ffff:2".parse().unwrap();
        for _ in 0..3 {
            assert!(l.take(a, t0).is_ok());
        }
        assert!(l.take(b, t0).is_err());
        assert!(l.take("2001:db8:0:1::1".parse().unwrap(), t0).is_ok());
        assert!(RateLimit {
            per_s: 0.0,
            burst: 1
        }
        .check()
        .is_err());
        assert!(RateLimit {
            per_s: 1.0,
            burst: 0
        }
        .check()
        .is_err());
        assert!(RateLimit::default().check().is_ok());
    }

    #[test]
    fn a_full_map_forgets_full_buckets_and_stays_bounded() {
        let l = Limiter::new(RateLimit {
            per_s: 1.0,
            burst: 2,
        });
        let t0 = Instant::now();
        for i in 0..(3 * BUCKETS_KEPT as u32) {
            let _ = l.take(IpAddr::V4(std::net::Ipv4Addr::from(0x0a00_0000 + i)), t0);
        }
        let n = l.buckets.lock().unwrap().len();
        assert!(n <= 2 * BUCKETS_KEPT + 1, "{n} buckets");
        // Two seconds on every bucket is full again and forgotten at the next insertion.
        let _ = l.take("192.0.2.1".parse().unwrap(), t0 + Duration::from_secs(2));
        let n = l.buckets.lock().unwrap().len();
        assert!(n <= 2, "{n} buckets after they refilled");
    }

    #[test]
    fn tokens_compare_in_full() {
        assert!(constant_time_eq(b"secret", b"secret"));
        assert!(!constant_time_eq(b"secret", b"secreT"));
        assert!(!constant_time_eq(b"secret", b"secret2"));
    }
}
