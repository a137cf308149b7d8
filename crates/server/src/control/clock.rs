//! `GET` / `PUT /admin/v1/clock`: the server's time ([`crate::ops::clock`]). A simulation driving a server
//! started with `--driven-clock` sets it, and the answer comes once the traffic snapshot has been refreshed
//! at the new time, so the next request sees every event ingested before the call.
use std::sync::Arc;

use axum::extract::rejection::JsonRejection;
use axum::extract::State;
use axum::http::StatusCode;
use axum::Json;
use serde::{Deserialize, Serialize};

use crate::ops::clock::ClockError;
use crate::serving::core::PolicyCore;
use crate::transport::api::{self, ApiError};

#[derive(Debug, Clone, Serialize, Deserialize, utoipa::ToSchema)]
pub struct ClockBody {
    /// The server's time, unix milliseconds (UTC).
    pub now_unix_millis: i64,
}

#[derive(Debug, Clone, Serialize, utoipa::ToSchema)]
pub struct ClockInfo {
    pub now_unix_millis: i64,
    /// True when `PUT /admin/v1/clock` sets the time (`--driven-clock`), false on the wall clock.
    pub driven: bool,
}

fn info(core: &PolicyCore) -> ClockInfo {
    ClockInfo {
        now_unix_millis: core.clock().now_ms(),
        driven: core.clock().is_driven(),
    }
}

/// The server's time and whether a simulation drives it.
#[utoipa::path(get, path = "/admin/v1/clock", tag = "admin", security(("bearer" = [])), responses(
    (status = 200, body = ClockInfo), (status = 401, body = api::ErrorBody)))]
pub async fn get_clock(State(core): State<Arc<PolicyCore>>) -> Json<ClockInfo> {
    Json(info(&core))
}

/// Sets a driven clock (forward only) and refreshes the traffic snapshot at the new time before answering.
#[utoipa::path(put, path = "/admin/v1/clock", tag = "admin", security(("bearer" = [])),
    request_body = ClockBody, responses(
    (status = 200, body = ClockInfo), (status = 400, body = api::ErrorBody, description = "malformed JSON"),
    (status = 401, body = api::ErrorBody),
    (status = 409, body = api::ErrorBody, description = "the wall clock, or a time before the clock's"),
    (status = 413, body = api::ErrorBody), (status = 415, body = api::ErrorBody, description = "not application/json"),
    (status = 422, body = api::ErrorBody, description = "not a time in unix milliseconds"),
    (status = 503, body = api::ErrorBody, description = "the traffic store did not answer the refresh")))]
pub async fn set_clock(
    State(core): State<Arc<PolicyCore>>,
    body: Result<Json<ClockBody>, JsonRejection>,
) -> Result<Json<ClockInfo>, ApiError> {
    let Json(b) = body?;
    core.clock().set_ms(b.now_unix_millis).map_err(|e| {
        let field = matches!(e, ClockError::Backwards { .. }).then_some("now_unix_millis");
        ApiError::new(StatusCode::CONFLICT, e.to_string(), field)
    })?;
    core.traffic()
        .refresh()
        .await
        .map_err(|e| ApiError::new(StatusCode::SERVICE_UNAVAILABLE, e.to_string(), None))?;
    Ok(Json(info(&core)))
}
