//! Public HTTP adapter (axum): decodes JSON into core calls and encodes the results. No policy logic here.
use std::sync::Arc;

use axum::extract::rejection::JsonRejection;
use axum::extract::State;
use axum::http::{header, HeaderMap, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::Json;
use chrono::{DateTime, Utc};
use serde::{Deserialize, Serialize};

use crate::ops::deadline::{self, Deadline};
use crate::ops::metrics;
use crate::serving::core::{
    Decision, ObservationInput, OutcomeInput, OutcomeReceipt, PolicyCore, Readiness, ServeError,
    StateQuery,
};
use crate::serving::ingest::EventInput;
use crate::serving::outcomes::OutcomeKind;
use crate::store::IngestOutcome;
use crate::transport::api::{ApiError, ErrorBody, RouteTable};

/// A timestamp as RFC 3339 text or unix seconds (from 1970 to the end of year 9999, as RFC 3339 allows).
#[derive(Debug, Clone, Deserialize)]
#[serde(untagged)]
pub enum Timestamp {
    Unix(i64),
    Text(String),
}

impl utoipa::PartialSchema for Timestamp {
    fn schema() -> utoipa::openapi::RefOr<utoipa::openapi::schema::Schema> {
        use utoipa::openapi::schema::{
            KnownFormat, ObjectBuilder, OneOfBuilder, SchemaFormat, Type,
        };
        let unix = ObjectBuilder::new()
            .schema_type(Type::Integer)
            .format(Some(SchemaFormat::KnownFormat(KnownFormat::Int64)))
            .minimum(Some(0))
            .maximum(Some(crate::serving::core::MAX_UNIX_SECONDS))
            .description(Some("unix seconds"));
        let text = ObjectBuilder::new()
            .schema_type(Type::String)
            .format(Some(SchemaFormat::KnownFormat(KnownFormat::DateTime)))
            .description(Some("RFC 3339 date-time, e.g. 2016-07-04T08:00:00+08:00"));
        OneOfBuilder::new().item(unix).item(text).into()
    }
}

impl utoipa::ToSchema for Timestamp {}

impl Timestamp {
    pub fn to_utc(&self, field: &str) -> Result<DateTime<Utc>, ServeError> {
        match self {
            Timestamp::Unix(s) => crate::serving::core::time_of_unix(field, *s),
            Timestamp::Text(t) => DateTime::parse_from_rfc3339(t)
                .map(|d| d.with_timezone(&Utc))
                .map_err(|e| ServeError::bad(field, format!("not RFC 3339 ({e}): {t:?}"))),
        }
    }
}

/// One vehicle state.
#[derive(Debug, Clone, Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct ActionRequest {
    pub vehicle_id: Option<String>,
    pub lat: f64,
    pub lng: f64,
    /// RFC 3339 text or unix seconds.
    pub timestamp: Timestamp,
    /// Draw one action from the distribution.
    #[serde(default)]
    pub sample: bool,
    /// Makes the draw reproducible.
    pub seed: Option<u64>,
}

impl ActionRequest {
    pub fn to_query(&self) -> Result<StateQuery, ServeError> {
        Ok(StateQuery {
            lat: self.lat,
            lng: self.lng,
            time: self.timestamp.to_utc("timestamp")?,
            sample: self.sample,
            seed: self.seed,
            vehicle_id: self.vehicle_id.clone(),
        })
    }
}

#[derive(Debug, Clone, Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct ActionsRequest {
    pub states: Vec<ActionRequest>,
}

#[derive(Debug, Clone, Serialize, utoipa::ToSchema)]
pub struct ActionsResponse {
    /// One decision per state, in request order.
    pub decisions: Vec<Decision>,
}

/// A live traffic observation of one cell at an event time.
#[derive(Debug, Clone, Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct TrafficObservation {
    pub row: i64,
    pub col: i64,
    /// Event time (RFC 3339 or unix seconds): fixes the (slot, day) and which write is newer.
    pub event_time: Timestamp,
    pub demand: Option<f64>,
    pub volume: Option<f64>,
    pub speed_kmh: Option<f64>,
    pub wait_minutes: Option<f64>,
}

/// A live event (`cac_core::live`): what schema v3's windows count. Event times fix the slot; only slots
/// before a state's own are read.
#[derive(Debug, Clone, Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct LiveEventReport {
    pub kind: LiveEventKind,
    pub row: i64,
    pub col: i64,
    /// Event time (RFC 3339 or unix seconds), at most 60 s ahead of the server clock, at most 65 minutes old.
    pub event_time: Timestamp,
    /// The vehicle (at most 128 bytes): required for `vacant`, optional otherwise. A report repeated with the
    /// same kind, cell, time and vehicle counts once.
    pub vehicle_id: Option<String>,
}

/// `pickup` and `dropoff` are counted per cell over the last 15 and 60 minutes; `vacant` is a seeking
/// vehicle in the cell (supply: each vehicle once per slot, at its latest report).
#[derive(Debug, Clone, Copy, Deserialize, utoipa::ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum LiveEventKind {
    Pickup,
    Dropoff,
    Vacant,
}

impl From<LiveEventKind> for cac_core::live::EventKind {
    fn from(k: LiveEventKind) -> Self {
        match k {
            LiveEventKind::Pickup => cac_core::live::EventKind::Pickup,
            LiveEventKind::Dropoff => cac_core::live::EventKind::Dropoff,
            LiveEventKind::Vacant => cac_core::live::EventKind::Vacant,
        }
    }
}

/// Observations (the traffic channels, which a v1 / v2 model reads in place of the profile) and live events
/// (which only a v3 model reads); at least one entry in all.
#[derive(Debug, Clone, Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct TrafficBatch {
    #[serde(default)]
    pub observations: Vec<TrafficObservation>,
    #[serde(default)]
    pub events: Vec<LiveEventReport>,
}

impl TrafficBatch {
    pub fn to_events(&self) -> Result<Vec<EventInput>, ServeError> {
        self.events
            .iter()
            .enumerate()
            .map(|(i, e)| {
                Ok(EventInput {
                    kind: e.kind.into(),
                    row: e.row,
                    col: e.col,
                    event_time: e.event_time.to_utc(&format!("events[{i}].event_time"))?,
                    vehicle_id: e.vehicle_id.clone(),
                })
            })
            .collect()
    }

    pub fn to_inputs(&self) -> Result<Vec<ObservationInput>, ServeError> {
        self.observations
            .iter()
            .enumerate()
            .map(|(i, o)| {
                Ok(ObservationInput {
                    row: o.row,
                    col: o.col,
                    event_time: o
                        .event_time
                        .to_utc(&format!("observations[{i}].event_time"))?,
                    values: [o.demand, o.volume, o.speed_kmh, o.wait_minutes],
                })
            })
            .collect()
    }
}

/// What followed a served decision.
#[derive(Debug, Clone, Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct OutcomeReport {
    pub vehicle_id: String,
    pub kind: OutcomeKind,
    /// When it happened (RFC 3339 or unix seconds).
    pub occurred_at: Timestamp,
    /// The grid cell where it happened (both or neither; a pickup needs it).
    pub row: Option<i64>,
    pub col: Option<i64>,
    /// A pickup's fare.
    pub fare: Option<f64>,
    /// The `x-request-id` of the decision it follows (`/v1/action` answers it), when kept; else the
    /// vehicle's newest decision before `occurred_at` is meant.
    pub request_id: Option<String>,
}

#[derive(Debug, Clone, Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct OutcomeBatch {
    pub outcomes: Vec<OutcomeReport>,
}

impl OutcomeBatch {
    pub fn to_inputs(&self) -> Result<Vec<OutcomeInput>, ServeError> {
        self.outcomes
            .iter()
            .enumerate()
            .map(|(i, o)| {
                Ok(OutcomeInput {
                    vehicle_id: o.vehicle_id.clone(),
                    kind: o.kind,
                    occurred_at: o
                        .occurred_at
                        .to_utc(&format!("outcomes[{i}].occurred_at"))?,
                    row: o.row,
                    col: o.col,
                    fare: o.fare,
                    request_id: o.request_id.clone(),
                })
            })
            .collect()
    }
}

#[derive(Debug, Serialize, utoipa::ToSchema)]
pub struct Health {
    pub status: String,
}

/// Liveness: the process answers.
#[utoipa::path(get, path = "/healthz", tag = "operations", responses((status = 200, body = Health)))]
pub async fn healthz() -> Json<Health> {
    Json(Health {
        status: "ok".into(),
    })
}

/// Readiness: a model is loaded and the traffic store is reachable.
#[utoipa::path(get, path = "/readyz", tag = "operations", responses(
    (status = 200, body = Readiness), (status = 503, body = Readiness)))]
pub async fn readyz(State(core): State<Arc<PolicyCore>>) -> (StatusCode, Json<Readiness>) {
    let r = core.readiness().await;
    let status = if r.ready {
        StatusCode::OK
    } else {
        StatusCode::SERVICE_UNAVAILABLE
    };
    (status, Json(r))
}

/// Prometheus metrics (text exposition format).
#[utoipa::path(get, path = "/metrics", tag = "operations", responses((status = 200, body = String, content_type = "text/plain")))]
pub async fn metrics_text() -> impl IntoResponse {
    (
        [(header::CONTENT_TYPE, "text/plain; version=0.0.4")],
        metrics::render(),
    )
}

/// The client's deadline, documented for both policy routes.
#[derive(utoipa::IntoParams)]
#[into_params(parameter_in = Header)]
#[allow(dead_code)] // read by the middleware from the raw headers; this only documents it
struct DeadlineHeader {
    /// The unix time in milliseconds (the client's clock) after which the answer is of no use: a request
    /// read with less than 1 ms left is refused with 429 and Retry-After (once the request is known valid).
    #[param(
        rename = "x-request-deadline",
        required = false,
        minimum = 0,
        maximum = 253_402_300_799_999_u64
    )]
    x_request_deadline: u64,
}

/// The action distribution for one vehicle state.
#[utoipa::path(post, path = "/v1/action", tag = "policy", request_body = ActionRequest, params(DeadlineHeader), responses(
    (status = 200, body = Decision),
    (status = 400, body = ErrorBody, description = "malformed JSON"),
    (status = 413, body = ErrorBody, description = "body too large"),
    (status = 415, body = ErrorBody, description = "not application/json"),
    (status = 422, body = ErrorBody, description = "invalid field"),
    (status = 429, body = ErrorBody, description = "queue full, or x-request-deadline passed; Retry-After"),
    (status = 503, body = ErrorBody),
    (status = 504, body = ErrorBody, description = "inference past the server's request timeout")))]
pub async fn action(
    State(core): State<Arc<PolicyCore>>,
    headers: HeaderMap,
    body: Result<Json<ActionRequest>, JsonRejection>,
) -> Result<Response, ApiError> {
    let Json(req) = body?;
    let query = req.to_query()?;
    refuse_if_late(&headers)?;
    let decision = core.decide(&query, request_id(&headers)).await?;
    json_sized(&decision, DECISION_JSON_BYTES)
}

/// The request's `x-request-id` (the request-id layer sets one on every request).
fn request_id(headers: &HeaderMap) -> &str {
    headers
        .get("x-request-id")
        .and_then(|v| v.to_str().ok())
        .unwrap_or("")
}

/// About what one decision's JSON takes (10 actions: 800-900 bytes), so its buffer is allocated once.
const DECISION_JSON_BYTES: usize = 1024;

/// A JSON response written into a buffer of `capacity` bytes: axum's `Json` starts at 128 and grows (a
/// decision's reply would be copied three times on the way).
fn json_sized<T: Serialize>(value: &T, capacity: usize) -> Result<Response, ApiError> {
    let mut buf = Vec::with_capacity(capacity);
    serde_json::to_writer(&mut buf, value).map_err(|e| {
        tracing::error!(error = %e, "response serialization failed");
        ApiError::new(
            StatusCode::INTERNAL_SERVER_ERROR,
            "response serialization failed",
            None,
        )
    })?;
    let json = HeaderValue::from_static("application/json");
    Ok(([(header::CONTENT_TYPE, json)], buf).into_response())
}

/// Distributions for a batch of states (at most `--max-states-per-request`), all or nothing.
#[utoipa::path(post, path = "/v1/actions", tag = "policy", request_body = ActionsRequest, params(DeadlineHeader), responses(
    (status = 200, body = ActionsResponse),
    (status = 400, body = ErrorBody), (status = 413, body = ErrorBody), (status = 415, body = ErrorBody),
    (status = 422, body = ErrorBody), (status = 429, body = ErrorBody), (status = 503, body = ErrorBody),
    (status = 504, body = ErrorBody)))]
pub async fn actions(
    State(core): State<Arc<PolicyCore>>,
    headers: HeaderMap,
    body: Result<Json<ActionsRequest>, JsonRejection>,
) -> Result<Response, ApiError> {
    let Json(req) = body?;
    let queries = req
        .states
        .iter()
        .enumerate()
        .map(|(i, s)| s.to_query().map_err(|e| e.within(&format!("states[{i}]"))))
        .collect::<Result<Vec<_>, _>>()?;
    refuse_if_late(&headers)?;
    let decisions = core.decide_many(&queries, request_id(&headers)).await?;
    let capacity = 16 + DECISION_JSON_BYTES * decisions.len();
    json_sized(&ActionsResponse { decisions }, capacity)
}

/// Live traffic observations (idempotent upserts; an older event never overwrites a newer one) and live
/// events (pickups, drop-offs, vacant vehicles: schema v3's windows; a repeated event counts once). Needs
/// `Authorization: Bearer $CAC_INGEST_TOKEN`; refused (403) when the server has no ingest token.
#[utoipa::path(post, path = "/v1/traffic", tag = "traffic", request_body = TrafficBatch,
    security(("ingest" = [])), responses(
    (status = 200, body = IngestOutcome),
    (status = 400, body = ErrorBody), (status = 401, body = ErrorBody, description = "missing or invalid token"),
    (status = 403, body = ErrorBody, description = "ingestion disabled"), (status = 413, body = ErrorBody),
    (status = 415, body = ErrorBody), (status = 422, body = ErrorBody, description = "invalid field or value out of its bounds"),
    (status = 429, body = ErrorBody, description = "ingest rate limit; Retry-After"), (status = 503, body = ErrorBody)))]
pub async fn traffic(
    State(core): State<Arc<PolicyCore>>,
    headers: HeaderMap,
    body: Result<Json<TrafficBatch>, JsonRejection>,
) -> Result<Json<IngestOutcome>, ApiError> {
    let permit = core.authenticate_ingest(bearer(&headers))?;
    let Json(req) = body?;
    let (inputs, events) = (req.to_inputs()?, req.to_events()?);
    Ok(Json(core.ingest(permit, &inputs, &events).await?))
}

/// Outcomes of served decisions: a pickup (cell, fare), a seek abandoned, a shift ended; kept with the
/// decision log's retention and joined to decisions by `cac-server decisions export --outcomes`. Needs
/// `Authorization: Bearer $CAC_INGEST_TOKEN`; refused (403) without an ingest token or a decision log.
#[utoipa::path(post, path = "/v1/outcomes", tag = "traffic", request_body = OutcomeBatch,
    security(("ingest" = [])), responses(
    (status = 200, body = OutcomeReceipt),
    (status = 400, body = ErrorBody), (status = 401, body = ErrorBody, description = "missing or invalid token"),
    (status = 403, body = ErrorBody, description = "ingestion or the decision log disabled"), (status = 413, body = ErrorBody),
    (status = 415, body = ErrorBody), (status = 422, body = ErrorBody, description = "invalid field or value out of its bounds"),
    (status = 429, body = ErrorBody, description = "outcome rate limit; Retry-After"), (status = 503, body = ErrorBody)))]
pub async fn outcomes(
    State(core): State<Arc<PolicyCore>>,
    headers: HeaderMap,
    body: Result<Json<OutcomeBatch>, JsonRejection>,
) -> Result<Json<OutcomeReceipt>, ApiError> {
    let permit = core.authenticate_ingest(bearer(&headers))?;
    let Json(req) = body?;
    let inputs = req.to_inputs()?;
    Ok(Json(core.report_outcomes(permit, &inputs).await?))
}

/// The `Authorization` header's value, when it is text.
fn bearer(headers: &HeaderMap) -> Option<&str> {
    headers
        .get(header::AUTHORIZATION)
        .and_then(|v| v.to_str().ok())
}

/// Refuses a valid policy request whose `x-request-deadline` leaves less than the margin (`ops::deadline`):
/// 429 with Retry-After, the server's overload answer, since it is behind what it is asked to do in time.
/// Checked once the request is known valid (a malformed one is the client's error whenever it arrives) and
/// before any feature, forward pass or log row is spent on it.
fn refuse_if_late(headers: &HeaderMap) -> Result<(), ApiError> {
    // Most requests carry none: they pay a header lookup, not a clock read.
    let Some(value) = headers.get(deadline::HEADER) else {
        return Ok(());
    };
    match deadline::read(Some(value.as_bytes()), std::time::SystemTime::now()) {
        Ok(Deadline::Unset | Deadline::Left(_)) => Ok(()),
        Ok(Deadline::Passed(late)) => {
            metrics::rejected("deadline");
            let why = format!(
                "the request's deadline passed {:.1} ms before it could be answered; retry with a later one",
                late.as_secs_f64() * 1e3
            );
            Err(ApiError::new(
                StatusCode::TOO_MANY_REQUESTS,
                why,
                Some(deadline::HEADER),
            ))
        }
        Err(why) => Err(ApiError::new(
            StatusCode::BAD_REQUEST,
            why,
            Some(deadline::HEADER),
        )),
    }
}

/// A router that remembers which (method, path) it serves, so the OpenAPI test can compare.
/// Every public route but `/openapi.json` (the server assembly adds that one: `openapi`).
pub fn routes() -> RouteTable<Arc<PolicyCore>> {
    RouteTable::new()
        .add("get", "/healthz", get(healthz))
        .add("get", "/readyz", get(readyz))
        .add("get", "/metrics", get(metrics_text))
        .add("post", "/v1/action", post(action))
        .add("post", "/v1/actions", post(actions))
        .add("post", "/v1/traffic", post(traffic))
        .add("post", "/v1/outcomes", post(outcomes))
}

#[cfg(test)]
mod tests {
    use super::json_sized;
    use crate::transport::api::ErrorBody;

    #[tokio::test]
    async fn a_sized_json_reply_is_the_value_as_serde_json_writes_it() {
        let value = ErrorBody {
            error: "x".repeat(300),
            field: Some("lat".into()),
        };
        // A buffer smaller than the reply still gets all of it.
        let resp = json_sized(&value, 16).unwrap_or_else(|_| panic!("serializes"));
        assert_eq!(resp.headers()["content-type"], "application/json");
        let body = axum::body::to_bytes(resp.into_body(), usize::MAX)
            .await
            .unwrap();
        assert_eq!(body, serde_json::to_vec(&value).unwrap());
    }
}
