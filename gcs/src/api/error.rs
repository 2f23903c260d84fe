//! Errors as the API sends them: a status and `{"error": {"status", "field", "reason"}}`
//! (docs/api.md §1), from a [`ServiceError`] or from a body that did not parse.

use axum::body::{Body, Bytes};
use axum::extract::rejection::JsonRejection;
use axum::extract::{FromRequest, Request};
use axum::http::StatusCode;
use axum::response::{IntoResponse, Response};
use serde::de::DeserializeOwned;
use serde::Serialize;

use crate::service::handle::{ErrorKind, ServiceError};

/// The error body.
#[derive(Debug, Clone, PartialEq, Serialize, utoipa::ToSchema)]
pub struct ErrorBody {
    pub error: ErrorDetail,
}

#[derive(Debug, Clone, PartialEq, Serialize, utoipa::ToSchema)]
pub struct ErrorDetail {
    pub status: u16,
    pub field: String,
    pub reason: String,
}

/// An error response.
#[derive(Debug)]
pub struct ApiError {
    pub status: StatusCode,
    pub field: String,
    pub reason: String,
}

impl ApiError {
    pub fn new(status: StatusCode, field: impl Into<String>, reason: impl Into<String>) -> Self {
        Self {
            status,
            field: field.into(),
            reason: reason.into(),
        }
    }
}

impl From<ServiceError> for ApiError {
    fn from(e: ServiceError) -> Self {
        let status = match e.kind {
            ErrorKind::BadRequest => StatusCode::BAD_REQUEST,
            ErrorKind::NotFound => StatusCode::NOT_FOUND,
            ErrorKind::Conflict => StatusCode::CONFLICT,
            ErrorKind::Unprocessable => StatusCode::UNPROCESSABLE_ENTITY,
            ErrorKind::Vehicle => StatusCode::BAD_GATEWAY,
            ErrorKind::Unavailable => StatusCode::SERVICE_UNAVAILABLE,
        };
        Self::new(status, e.field, e.reason)
    }
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        let body = ErrorBody {
            error: ErrorDetail {
                status: self.status.as_u16(),
                field: self.field,
                reason: self.reason,
            },
        };
        (self.status, axum::Json(body)).into_response()
    }
}

/// A JSON body whose rejections are [`ApiError`]s: 413 over the size limit, 415 without a JSON
/// content type, 400 for anything that does not parse into the request's shape (with serde's
/// words, and the field its path leads to).
pub struct ApiJson<T>(pub T);

impl<T, S> FromRequest<S> for ApiJson<T>
where
    T: DeserializeOwned,
    S: Send + Sync,
{
    type Rejection = ApiError;

    async fn from_request(req: Request, state: &S) -> Result<Self, Self::Rejection> {
        // axum's content-type check, on the headers alone: the body is kept for the field.
        let mut headers_only = Request::new(Body::empty());
        *headers_only.headers_mut() = req.headers().clone();
        if let Err(r @ JsonRejection::MissingJsonContentType(_)) =
            axum::Json::<serde::de::IgnoredAny>::from_request(headers_only, state).await
        {
            return Err(json_rejection(r, None));
        }
        let bytes = Bytes::from_request(req, state)
            .await
            .map_err(|r| json_rejection(r.into(), None))?;
        match axum::Json::<T>::from_bytes(&bytes) {
            Ok(axum::Json(v)) => Ok(Self(v)),
            Err(r) => Err(json_rejection(r, Some(field_of::<T>(&bytes)))),
        }
    }
}

fn json_rejection(r: JsonRejection, field: Option<String>) -> ApiError {
    let text = r.body_text();
    match r.status() {
        StatusCode::PAYLOAD_TOO_LARGE => ApiError::new(StatusCode::PAYLOAD_TOO_LARGE, "body", text),
        StatusCode::UNSUPPORTED_MEDIA_TYPE => ApiError::new(
            StatusCode::UNSUPPORTED_MEDIA_TYPE,
            "content-type",
            "send the body as JSON (Content-Type: application/json)",
        ),
        _ => ApiError::new(
            StatusCode::BAD_REQUEST,
            field.unwrap_or_else(|| "body".into()),
            text,
        ),
    }
}

/// The field a body that does not parse as `T` is wrong in: serde's path to the value (for an
/// unknown key, the key itself), the missing key inside the object the path leads to, or
/// `body` for the body as a whole (not JSON, not an object, or a blank key). Never a value and
/// never blank: reading it off axum's message text named the value of an unknown variant and,
/// for `{"preset": ""}` or `{" ": 1}`, nothing at all (found by fuzzing, fuzz/README.md).
fn field_of<T: DeserializeOwned>(bytes: &[u8]) -> String {
    let mut de = serde_json::Deserializer::from_slice(bytes);
    let Err(e) = serde_path_to_error::deserialize::<_, T>(&mut de) else {
        return "body".into();
    };
    if e.inner().classify() != serde_json::error::Category::Data {
        return "body".into();
    }
    let path = e.path().to_string();
    let inside = (path != ".").then_some(path);
    let message = e.inner().to_string();
    // The key serde names: a missing one is inside the path's object; an unknown one is the
    // path's last segment, except inside an internally tagged enum (`reference`), whose
    // content serde buffers without a path.
    let named = ["missing field `", "unknown field `"].iter().find_map(|m| {
        let k = message.strip_prefix(m)?.split('`').next()?;
        Some(k)
    });
    let field = match (inside, named) {
        (Some(p), Some(k)) if p == k || p.ends_with(&format!(".{k}")) => p,
        (Some(p), Some(k)) => format!("{p}.{k}"),
        (None, Some(k)) => k.to_string(),
        (Some(p), None) => p,
        (None, None) => "body".into(),
    };
    if field.trim().is_empty() || field.split('.').any(|s| s.trim().is_empty()) {
        "body".into()
    } else {
        field
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::service::handle::{FormationRequest, GainsPatch, ReferenceRequest};

    #[test]
    fn the_field_is_the_path_or_the_key_never_a_value_and_never_blank() {
        let formation = |b: &str| field_of::<FormationRequest>(b.as_bytes());
        let gains = |b: &str| field_of::<GainsPatch>(b.as_bytes());
        let reference = |b: &str| field_of::<ReferenceRequest>(b.as_bytes());
        assert_eq!(formation(r#"{"preset": "hexagon"}"#), "preset");
        assert_eq!(formation(r#"{"preset": ""}"#), "preset");
        assert_eq!(
            formation(r#"{"edges": [{"a": "uav1", "b": "uav2", "k": null}]}"#),
            "edges[0].k"
        );
        assert_eq!(
            formation(r#"{"edges": [{"a": "uav1", "k": 1}]}"#),
            "edges[0].b"
        );
        assert_eq!(gains(r#"{"k_dd": 4.0}"#), "k_dd");
        assert_eq!(gains(r#"{"k_d": "fast"}"#), "k_d");
        assert_eq!(gains(r#"{" ": 1}"#), "body");
        assert_eq!(gains(r#"{"": 1}"#), "body");
        assert_eq!(gains("[4.5]"), "body");
        assert_eq!(gains("k_d = 4.5"), "body");
        assert_eq!(reference(r#"{"transition_s": 3.0}"#), "reference");
        assert_eq!(
            reference(r#"{"reference": {"kind": "warp"}}"#),
            "reference.kind"
        );
        assert_eq!(
            reference(
                r#"{"reference": {"kind": "constant", "velocity_mps": [1, 0, 0], "gust": 1}}"#
            ),
            "reference.gust"
        );
    }
}
