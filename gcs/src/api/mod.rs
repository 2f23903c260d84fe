//! The HTTP/WebSocket API and the dashboard (docs/api.md), served by `gcs run` and `gcs demo`.
//!
//! Layout:
//! - [`routes`]: the JSON endpoints, each a thin call on the [`ServiceHandle`].
//! - [`ws`]: the WebSocket (snapshots at `service.ws_rate_hz`, events as they happen).
//! - [`guard`]: the checks in front of every route (Host, Origin, rate limit, token, JSON).
//! - [`error`]: error bodies and the JSON extractor that produces them.
//! - [`assets`]: the dashboard's files, embedded from `web/`.
//! - [`schema`]: OpenAPI schemas of the law's types (the law has no HTTP dependency).
//!
//! `gcs replay` serves the same router over a recording: [`read_only`] refuses every change.
//!
//! Security (docs/api.md §2): loopback only unless a token is given ([`check_exposure`]); a
//! `Host` that is not this service and a foreign `Origin` are refused with or without a token;
//! with a token every `/api/` route but `/api/health` needs it; no CORS unless
//! `service.api_cors_origin` is set; bodies limited to [`BODY_LIMIT`] and JSON only.

pub mod assets;
pub mod error;
pub mod guard;
pub mod routes;
pub mod schema;
pub mod ws;

use std::net::SocketAddr;
use std::sync::Arc;

use axum::extract::DefaultBodyLimit;
use axum::http::{header, HeaderValue, Method, StatusCode};
use axum::middleware;
use axum::routing::{get, post};
use axum::{Extension, Json, Router};
use utoipa::OpenApi;

use crate::service::ServiceHandle;
use error::ApiError;
pub use guard::RateLimit;

/// Largest request body accepted, bytes.
pub const BODY_LIMIT: usize = 64 * 1024;

/// Where and how to serve.
#[derive(Debug, Clone)]
pub struct ApiOptions {
    pub addr: SocketAddr,
    pub token: Option<String>,
    pub cors_origin: Option<String>,
    /// Names (`gcs.lan`: any port; `gcs.lan:8443`: that port) accepted in `Host` and `Origin`
    /// beyond the bound address (and `localhost` on a loopback or wildcard bind).
    pub allowed_hosts: Vec<String>,
    /// WebSocket clients served at once; the next is refused with 503.
    pub ws_max_clients: usize,
    /// Per client address, on mutating requests, WebSocket upgrades and wrong tokens; `None`:
    /// no limit.
    pub rate_limit: Option<RateLimit>,
}

/// [`ApiOptions::ws_max_clients`] unless configured.
pub const WS_MAX_CLIENTS: usize = 32;

impl Default for ApiOptions {
    /// The documented defaults: 127.0.0.1:8080, no token, no CORS, no other host name, 32
    /// WebSocket clients, 20 mutating requests a second with bursts of 40 per client.
    fn default() -> Self {
        Self {
            addr: SocketAddr::from(([127, 0, 0, 1], 8080)),
            token: None,
            cors_origin: None,
            allowed_hosts: Vec::new(),
            ws_max_clients: WS_MAX_CLIENTS,
            rate_limit: Some(RateLimit::default()),
        }
    }
}

/// Refuses to expose the API beyond loopback without a token, before anything starts.
pub fn check_exposure(addr: Option<SocketAddr>, has_token: bool) -> anyhow::Result<()> {
    match addr {
        Some(a) if !a.ip().is_loopback() && !has_token => anyhow::bail!(
            "refusing to serve the API on {a}, which is not a loopback address, without a token: \
             give --api-token TOKEN (or service.api_token_file), or listen on 127.0.0.1"
        ),
        _ => Ok(()),
    }
}

#[derive(OpenApi)]
#[openapi(
    info(
        title = "gcs: velocity-free formation ground control",
        description = "Change the formation and the reference velocity of a flying formation and watch it (docs/api.md)."
    ),
    paths(
        routes::health,
        routes::state,
        routes::vehicles,
        routes::vehicle,
        routes::formation,
        routes::set_formation,
        routes::reference,
        routes::set_reference,
        routes::gains,
        routes::set_gains,
        routes::cancel_transition,
        routes::vehicle_command,
        routes::fleet_command,
        routes::events,
        routes::history,
        routes::replay,
        routes::set_replay,
        openapi_json,
        ws::upgrade,
    )
)]
pub struct ApiDoc;

#[utoipa::path(get, path = "/api/openapi.json", responses((status = 200, description = "this document")))]
async fn openapi_json() -> Json<utoipa::openapi::OpenApi> {
    Json(ApiDoc::openapi())
}

async fn api_not_found() -> ApiError {
    ApiError::new(StatusCode::NOT_FOUND, "path", "no such API route")
}

async fn method_not_allowed(method: Method) -> ApiError {
    ApiError::new(
        StatusCode::METHOD_NOT_ALLOWED,
        "method",
        format!("{method} is not allowed on this route (see GET /api/openapi.json)"),
    )
}

/// In a replay, every mutating request but the playback's (`PUT /api/replay`) is refused with
/// the handle's reason before its body is read, whatever the route or the body.
async fn read_only(
    axum::extract::State(h): axum::extract::State<ServiceHandle>,
    req: axum::extract::Request,
    next: middleware::Next,
) -> axum::response::Response {
    use axum::response::IntoResponse;
    let mutating = !matches!(*req.method(), Method::GET | Method::HEAD | Method::OPTIONS);
    if mutating && req.uri().path() != "/api/replay" {
        if let Err(e) = h.refuse_in_replay() {
            return ApiError::from(e).into_response();
        }
    }
    next.run(req).await
}

/// The whole application: API routes, the WebSocket, the dashboard, behind the guards, for
/// the API bound at `bound`.
pub fn router(
    handle: ServiceHandle,
    opts: &ApiOptions,
    bound: SocketAddr,
) -> anyhow::Result<Router> {
    let hosts = guard::Hosts::new(bound, &opts.allowed_hosts)?;
    let guard = Arc::new(guard::Guard::new(
        hosts,
        opts.cors_origin.clone(),
        opts.token.as_deref(),
        opts.rate_limit,
    ));
    let hub = Arc::new(ws::Hub::new(opts.ws_max_clients));
    let api = Router::new()
        .route("/api/health", get(routes::health))
        .route("/api/state", get(routes::state))
        .route("/api/vehicles", get(routes::vehicles))
        .route("/api/vehicles/{name}", get(routes::vehicle))
        .route(
            "/api/vehicles/{name}/{action}",
            post(routes::vehicle_command),
        )
        .route("/api/fleet/{action}", post(routes::fleet_command))
        .route(
            "/api/formation",
            get(routes::formation).put(routes::set_formation),
        )
        .route(
            "/api/reference",
            get(routes::reference).put(routes::set_reference),
        )
        .route("/api/gains", get(routes::gains).put(routes::set_gains))
        .route("/api/transition/cancel", post(routes::cancel_transition))
        .route("/api/events", get(routes::events))
        .route("/api/history", get(routes::history))
        .route("/api/replay", get(routes::replay).put(routes::set_replay))
        .route("/api/openapi.json", get(openapi_json))
        .route("/api/ws", get(ws::upgrade))
        .route("/api/{*rest}", axum::routing::any(api_not_found))
        .fallback(get(assets::serve))
        .method_not_allowed_fallback(method_not_allowed)
        .layer(middleware::from_fn_with_state(handle.clone(), read_only))
        .with_state(handle)
        .layer(Extension(hub))
        .layer(DefaultBodyLimit::max(BODY_LIMIT))
        .layer(middleware::from_fn_with_state(guard, guard::check));
    Ok(match &opts.cors_origin {
        Some(origin) => match HeaderValue::from_str(origin) {
            Ok(v) => api.layer(
                tower_http::cors::CorsLayer::new()
                    .allow_origin(v)
                    .allow_methods([Method::GET, Method::PUT, Method::POST])
                    .allow_headers([header::CONTENT_TYPE, header::AUTHORIZATION]),
            ),
            Err(_) => api,
        },
        None => api,
    })
}

/// Binds and serves until the service shuts down; returns the bound address (which differs
/// from `opts.addr` when it asked for port 0).
pub async fn serve(handle: ServiceHandle, opts: ApiOptions) -> anyhow::Result<SocketAddr> {
    check_exposure(Some(opts.addr), opts.token.is_some())?;
    if let Some(t) = &opts.token {
        anyhow::ensure!(!t.is_empty(), "the API token is empty");
    }
    anyhow::ensure!(
        opts.ws_max_clients >= 1,
        "api ws_max_clients: must be at least 1"
    );
    if let Some(l) = &opts.rate_limit {
        l.check()?;
    }
    // The names are checked before binding, like everything else that can be wrong.
    guard::Hosts::new(opts.addr, &opts.allowed_hosts)?;
    let listener = tokio::net::TcpListener::bind(opts.addr)
        .await
        .map_err(|e| anyhow::anyhow!("the API cannot listen on {}: {e}", opts.addr))?;
    let bound = listener.local_addr()?;
    handle
        .info()
        .auth_required
        .store(opts.token.is_some(), std::sync::atomic::Ordering::Relaxed);
    let app = router(handle.clone(), &opts, bound)?;
    tokio::spawn(async move {
        let stop = handle.clone();
        if let Err(e) = axum::serve(
            listener,
            app.into_make_service_with_connect_info::<SocketAddr>(),
        )
        .with_graceful_shutdown(async move { stop.shut_down().await })
        .await
        {
            tracing::error!("API server: {e}");
        }
    });
    Ok(bound)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exposure_beyond_loopback_needs_a_token() {
        assert!(check_exposure(Some("127.0.0.1:8080".parse().unwrap()), false).is_ok());
        assert!(check_exposure(Some("[::1]:8080".parse().unwrap()), false).is_ok());
        let e = check_exposure(Some("0.0.0.0:8080".parse().unwrap()), false).unwrap_err();
        assert!(e.to_string().contains("--api-token"), "{e}");
        assert!(check_exposure(Some("0.0.0.0:8080".parse().unwrap()), true).is_ok());
    }

    #[test]
    fn the_openapi_document_names_every_route() {
        let doc = serde_json::to_value(ApiDoc::openapi()).unwrap();
        let paths = doc["paths"].as_object().unwrap();
        for p in [
            "/api/health",
            "/api/state",
            "/api/vehicles",
            "/api/vehicles/{name}",
            "/api/vehicles/{name}/{action}",
            "/api/fleet/{action}",
            "/api/formation",
            "/api/reference",
            "/api/gains",
            "/api/transition/cancel",
            "/api/events",
            "/api/history",
            "/api/replay",
            "/api/openapi.json",
            "/api/ws",
        ] {
            assert!(
                paths.contains_key(p),
                "{p} missing from the OpenAPI document"
            );
        }
        assert!(paths["/api/formation"]["put"].is_object());
        assert!(doc["components"]["schemas"]["Snapshot"].is_object());
        // The gain report's design and table (docs/disturbance.md §7) are described, and every
        // reference in the document names a schema it carries.
        let schemas = doc["components"]["schemas"].as_object().unwrap();
        for s in [
            "GainReport",
            "TradeOff",
            "GainDesign",
            "KThetaRow",
            "GustRow",
        ] {
            assert!(
                schemas.contains_key(s),
                "{s} missing from the OpenAPI document"
            );
        }
        let trade_off = &schemas["GainReport"]["properties"]["trade_off"];
        assert!(
            trade_off
                .to_string()
                .contains("#/components/schemas/TradeOff"),
            "{trade_off}"
        );
        fn refs(v: &serde_json::Value, out: &mut Vec<String>) {
            match v {
                serde_json::Value::Object(m) => {
                    if let Some(serde_json::Value::String(r)) = m.get("$ref") {
                        out.push(r.clone());
                    }
                    m.values().for_each(|x| refs(x, out));
                }
                serde_json::Value::Array(a) => a.iter().for_each(|x| refs(x, out)),
                _ => {}
            }
        }
        let mut all = Vec::new();
        refs(&doc, &mut all);
        for r in all {
            let name = r.trim_start_matches("#/components/schemas/");
            assert!(schemas.contains_key(name), "{r} names no schema");
        }
    }
}
