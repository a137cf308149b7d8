//! HTTP adapter (axum): decodes JSON into a [`StateQuery`], calls the core, encodes the decision. No policy
//! logic lives here.
use std::sync::Arc;

use axum::extract::rejection::JsonRejection;
use axum::extract::{DefaultBodyLimit, State};
use axum::http::{header, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::{Json, Router};
use chrono::{DateTime, Utc};
use serde::{Deserialize, Serialize};

use crate::serve::core::{Decision, PolicyCore, ServeError, StateQuery};

pub const BODY_LIMIT_BYTES: usize = 64 * 1024;

/// A timestamp as RFC 3339 text or unix seconds.
#[derive(Debug, Clone, Deserialize, utoipa::ToSchema)]
#[serde(untagged)]
pub enum Timestamp {
    Unix(i64),
    Text(String),
}

impl Timestamp {
    pub fn to_utc(&self) -> Result<DateTime<Utc>, ServeError> {
        let bad = |m: String| ServeError::BadInput {
            field: "timestamp",
            message: m,
        };
        match self {
            Timestamp::Unix(s) => DateTime::<Utc>::from_timestamp(*s, 0)
                .ok_or_else(|| bad(format!("unix seconds {s} out of range"))),
            Timestamp::Text(t) => DateTime::parse_from_rfc3339(t)
                .map(|d| d.with_timezone(&Utc))
                .map_err(|e| bad(format!("not RFC 3339 ({e}): {t:?}"))),
        }
    }
}

#[derive(Debug, Clone, Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct ActionRequest {
    pub vehicle_id: Option<String>,
    pub lat: f64,
    pub lng: f64,
    pub timestamp: Timestamp,
    #[serde(default)]
    pub sample: bool,
    pub seed: Option<u64>,
}

impl ActionRequest {
    pub fn to_query(&self) -> Result<StateQuery, ServeError> {
        Ok(StateQuery {
            lat: self.lat,
            lng: self.lng,
            time: self.timestamp.to_utc()?,
            sample: self.sample,
            seed: self.seed,
        })
    }
}

#[derive(Debug, Serialize, utoipa::ToSchema)]
pub struct ErrorBody {
    pub error: String,
    pub field: Option<String>,
}

/// An error as the HTTP status and `{error, field}` body the API promises.
pub struct ApiError {
    status: StatusCode,
    body: ErrorBody,
}

impl ApiError {
    fn new(status: StatusCode, error: impl Into<String>, field: Option<&str>) -> ApiError {
        ApiError {
            status,
            body: ErrorBody {
                error: error.into(),
                field: field.map(str::to_string),
            },
        }
    }
}

impl From<ServeError> for ApiError {
    fn from(e: ServeError) -> ApiError {
        match &e {
            ServeError::BadInput { field, .. } => {
                ApiError::new(StatusCode::UNPROCESSABLE_ENTITY, e.to_string(), Some(field))
            }
            ServeError::Overloaded => {
                ApiError::new(StatusCode::TOO_MANY_REQUESTS, e.to_string(), None)
            }
            ServeError::Unavailable(_) => {
                ApiError::new(StatusCode::SERVICE_UNAVAILABLE, e.to_string(), None)
            }
        }
    }
}

impl From<JsonRejection> for ApiError {
    fn from(r: JsonRejection) -> ApiError {
        let text = r.body_text();
        // serde names the offending field as "unknown field `x`" or "missing field `x`"; surface it.
        let field = text.split('`').nth(1).map(str::to_string);
        let status = match &r {
            JsonRejection::MissingJsonContentType(_) => StatusCode::UNSUPPORTED_MEDIA_TYPE,
            JsonRejection::JsonSyntaxError(_) => StatusCode::BAD_REQUEST,
            JsonRejection::JsonDataError(_) => StatusCode::UNPROCESSABLE_ENTITY,
            _ => r.status(),
        };
        ApiError {
            status,
            body: ErrorBody { error: text, field },
        }
    }
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        let mut resp = (self.status, Json(self.body)).into_response();
        if self.status == StatusCode::TOO_MANY_REQUESTS {
            resp.headers_mut()
                .insert(header::RETRY_AFTER, header::HeaderValue::from_static("1"));
        }
        resp
    }
}

async fn healthz() -> &'static str {
    "ok"
}

async fn readyz(State(core): State<Arc<PolicyCore>>) -> Json<serde_json::Value> {
    Json(serde_json::json!({ "ready": true, "city": core.city.name }))
}

async fn action(
    State(core): State<Arc<PolicyCore>>,
    body: Result<Json<ActionRequest>, JsonRejection>,
) -> Result<Json<Decision>, ApiError> {
    let Json(req) = body?;
    let query = req.to_query()?;
    Ok(Json(core.decide(&query).await?))
}

pub fn router(core: Arc<PolicyCore>) -> Router {
    Router::new()
        .route("/healthz", get(healthz))
        .route("/readyz", get(readyz))
        .route("/v1/action", post(action))
        .layer(DefaultBodyLimit::max(BODY_LIMIT_BYTES))
        .with_state(core)
}
