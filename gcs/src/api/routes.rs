//! The JSON endpoints (docs/api.md §4): each handler is a thin translation between HTTP and a
//! [`ServiceHandle`] call; every rule lives behind the handle.

use axum::extract::{Path, Query, State};
use axum::http::StatusCode;
use axum::Json;
use serde::{Deserialize, Serialize};

use super::error::{ApiError, ApiJson, ErrorBody};
use crate::service::events::Event;
use crate::service::handle::{
    CancelAnswer, CancelRequest, CommandOutcome, FleetOutcome, FormationAnswer, FormationRequest,
    FormationState, GainsPatch, GainsState, Health, ReferenceAnswer, ReferenceRequest,
    ReferenceState, ServiceHandle, VehicleAction,
};
use crate::service::history::HistoryPage;
use crate::service::snapshot::{Snapshot, VehicleView};

type ApiResult<T> = Result<Json<T>, ApiError>;

#[utoipa::path(get, path = "/api/health", responses((status = 200, body = Health)))]
pub async fn health(State(h): State<ServiceHandle>) -> Json<Health> {
    Json(h.health())
}

#[utoipa::path(get, path = "/api/state", responses((status = 200, body = Snapshot)))]
pub async fn state(State(h): State<ServiceHandle>) -> Json<Snapshot> {
    Json((*h.snapshot()).clone())
}

#[utoipa::path(get, path = "/api/vehicles", responses((status = 200, body = [VehicleView])))]
pub async fn vehicles(State(h): State<ServiceHandle>) -> Json<Vec<VehicleView>> {
    Json(h.snapshot().vehicles.clone())
}

#[utoipa::path(
    get,
    path = "/api/vehicles/{name}",
    params(("name" = String, Path, description = "vehicle name")),
    responses((status = 200, body = VehicleView), (status = 404, body = ErrorBody))
)]
pub async fn vehicle(
    State(h): State<ServiceHandle>,
    Path(name): Path<String>,
) -> ApiResult<VehicleView> {
    let j = h.vehicle_index(&name)?;
    Ok(Json(h.snapshot().vehicles[j].clone()))
}

#[utoipa::path(get, path = "/api/formation", responses((status = 200, body = FormationState)))]
pub async fn formation(State(h): State<ServiceHandle>) -> ApiResult<FormationState> {
    Ok(Json(h.formation().await?))
}

#[utoipa::path(
    put,
    path = "/api/formation",
    request_body = FormationRequest,
    responses(
        (status = 200, body = FormationAnswer),
        (status = 400, body = ErrorBody),
        (status = 409, body = ErrorBody),
        (status = 422, body = ErrorBody)
    )
)]
pub async fn set_formation(
    State(h): State<ServiceHandle>,
    ApiJson(req): ApiJson<FormationRequest>,
) -> ApiResult<FormationAnswer> {
    Ok(Json(h.set_formation(req).await?))
}

#[utoipa::path(get, path = "/api/reference", responses((status = 200, body = ReferenceState)))]
pub async fn reference(State(h): State<ServiceHandle>) -> ApiResult<ReferenceState> {
    Ok(Json(h.reference().await?))
}

#[utoipa::path(
    put,
    path = "/api/reference",
    request_body = ReferenceRequest,
    responses(
        (status = 200, body = ReferenceAnswer),
        (status = 400, body = ErrorBody),
        (status = 409, body = ErrorBody),
        (status = 422, body = ErrorBody)
    )
)]
pub async fn set_reference(
    State(h): State<ServiceHandle>,
    ApiJson(req): ApiJson<ReferenceRequest>,
) -> ApiResult<ReferenceAnswer> {
    Ok(Json(h.set_reference(req).await?))
}

#[utoipa::path(get, path = "/api/gains", responses((status = 200, body = GainsState)))]
pub async fn gains(State(h): State<ServiceHandle>) -> ApiResult<GainsState> {
    Ok(Json(h.gains().await?))
}

#[utoipa::path(
    put,
    path = "/api/gains",
    request_body = GainsPatch,
    responses(
        (status = 200, body = GainsState),
        (status = 400, body = ErrorBody),
        (status = 409, body = ErrorBody),
        (status = 422, body = ErrorBody)
    )
)]
pub async fn set_gains(
    State(h): State<ServiceHandle>,
    ApiJson(patch): ApiJson<GainsPatch>,
) -> ApiResult<GainsState> {
    Ok(Json(h.set_gains(patch).await?))
}

#[utoipa::path(
    post,
    path = "/api/transition/cancel",
    request_body = CancelRequest,
    responses(
        (status = 200, body = CancelAnswer),
        (status = 400, body = ErrorBody),
        (status = 409, body = ErrorBody),
        (status = 422, body = ErrorBody)
    )
)]
pub async fn cancel_transition(
    State(h): State<ServiceHandle>,
    ApiJson(req): ApiJson<CancelRequest>,
) -> ApiResult<CancelAnswer> {
    Ok(Json(h.cancel_transition(req).await?))
}

fn action(s: &str, allowed: &[VehicleAction]) -> Result<VehicleAction, ApiError> {
    let a: VehicleAction = s
        .parse()
        .map_err(|e: String| ApiError::new(StatusCode::NOT_FOUND, "action", e))?;
    if allowed.contains(&a) {
        Ok(a)
    } else {
        Err(ApiError::new(
            StatusCode::NOT_FOUND,
            "action",
            format!("'{s}' is not an action here"),
        ))
    }
}

#[utoipa::path(
    post,
    path = "/api/vehicles/{name}/{action}",
    params(
        ("name" = String, Path, description = "vehicle name"),
        ("action" = String, Path, description = "hold, resume or land")
    ),
    responses(
        (status = 200, body = CommandOutcome),
        (status = 404, body = ErrorBody),
        (status = 409, body = ErrorBody),
        (status = 502, body = ErrorBody)
    )
)]
pub async fn vehicle_command(
    State(h): State<ServiceHandle>,
    Path((name, act)): Path<(String, String)>,
) -> ApiResult<CommandOutcome> {
    let a = action(
        &act,
        &[
            VehicleAction::Hold,
            VehicleAction::Resume,
            VehicleAction::Land,
        ],
    )?;
    Ok(Json(h.vehicle_command(&name, a).await?))
}

#[utoipa::path(
    post,
    path = "/api/fleet/{action}",
    params(("action" = String, Path, description = "start, hold, resume or land")),
    responses((status = 200, body = FleetOutcome), (status = 404, body = ErrorBody))
)]
pub async fn fleet_command(
    State(h): State<ServiceHandle>,
    Path(act): Path<String>,
) -> ApiResult<FleetOutcome> {
    let a = action(
        &act,
        &[
            VehicleAction::Start,
            VehicleAction::Hold,
            VehicleAction::Resume,
            VehicleAction::Land,
        ],
    )?;
    Ok(Json(h.fleet_command(a).await?))
}

/// `GET /api/events` query.
#[derive(Debug, Deserialize, utoipa::IntoParams)]
#[serde(deny_unknown_fields)]
pub struct EventsQuery {
    /// Only events with a larger id.
    #[serde(default)]
    pub since: u64,
    /// At most this many (default and maximum 2000).
    pub limit: Option<usize>,
    /// Only the newest N (instead of the oldest after `since`).
    pub tail: Option<usize>,
}

/// Events with their ids.
#[derive(Debug, Serialize, utoipa::ToSchema)]
pub struct EventsPage {
    pub events: Vec<Event>,
    /// The id of the last event in this page (the newest event's id when the page is empty):
    /// pass it as `since` to get what follows.
    pub last_id: u64,
}

#[utoipa::path(
    get,
    path = "/api/events",
    params(EventsQuery),
    responses((status = 200, body = EventsPage), (status = 400, body = ErrorBody))
)]
pub async fn events(
    State(h): State<ServiceHandle>,
    q: Result<Query<EventsQuery>, axum::extract::rejection::QueryRejection>,
) -> ApiResult<EventsPage> {
    let Query(q) = q.map_err(|e| ApiError::new(StatusCode::BAD_REQUEST, "query", e.body_text()))?;
    let limit = q
        .limit
        .unwrap_or(crate::service::events::HISTORY)
        .min(crate::service::events::HISTORY);
    let (events, last_id) = match q.tail {
        Some(n) => {
            let events = h.events().tail(n.min(limit));
            let last = events.last().map_or(h.events().last_id(), |e| e.id);
            (events, last)
        }
        None => h.events().page(q.since, limit),
    };
    Ok(Json(EventsPage { events, last_id }))
}

/// `GET /api/history` query.
#[derive(Debug, Deserialize, utoipa::IntoParams)]
#[serde(deny_unknown_fields)]
pub struct HistoryQuery {
    /// Only samples with a later `t_s` (seconds since the service started); all kept when
    /// left out.
    pub since_s: Option<f64>,
}

#[utoipa::path(
    get,
    path = "/api/history",
    params(HistoryQuery),
    responses((status = 200, body = HistoryPage), (status = 400, body = ErrorBody))
)]
pub async fn history(
    State(h): State<ServiceHandle>,
    q: Result<Query<HistoryQuery>, axum::extract::rejection::QueryRejection>,
) -> ApiResult<HistoryPage> {
    let Query(q) = q.map_err(|e| ApiError::new(StatusCode::BAD_REQUEST, "query", e.body_text()))?;
    if let Some(s) = q.since_s {
        if !s.is_finite() {
            return Err(ApiError::new(
                StatusCode::BAD_REQUEST,
                "since_s",
                format!("must be a finite number of seconds, got {s}"),
            ));
        }
    }
    // Copying and laying out up to 3000 samples takes a few milliseconds: off the runtime's
    // worker that serves the WebSocket.
    let page = tokio::task::spawn_blocking(move || h.history(q.since_s))
        .await
        .map_err(|e| ApiError::new(StatusCode::SERVICE_UNAVAILABLE, "history", e.to_string()))?;
    Ok(Json(page))
}

#[utoipa::path(
    get,
    path = "/api/replay",
    responses(
        (status = 200, body = crate::replay::ReplayState),
        (status = 404, description = "a live service: no replay", body = ErrorBody)
    )
)]
pub async fn replay(State(h): State<ServiceHandle>) -> ApiResult<crate::replay::ReplayState> {
    Ok(Json(h.replay_state()?))
}

#[utoipa::path(
    put,
    path = "/api/replay",
    request_body = crate::replay::player::ReplayPatch,
    responses(
        (status = 200, body = crate::replay::ReplayState),
        (status = 400, body = ErrorBody),
        (status = 404, description = "a live service: no replay", body = ErrorBody),
        (status = 422, body = ErrorBody)
    )
)]
pub async fn set_replay(
    State(h): State<ServiceHandle>,
    ApiJson(patch): ApiJson<crate::replay::player::ReplayPatch>,
) -> ApiResult<crate::replay::ReplayState> {
    // A seek makes the history again: a few milliseconds, off the runtime's worker.
    let state = tokio::task::spawn_blocking(move || h.set_replay(&patch))
        .await
        .map_err(|e| ApiError::new(StatusCode::SERVICE_UNAVAILABLE, "replay", e.to_string()))??;
    Ok(Json(state))
}
