//! Public HTTP adapter (axum): decodes JSON into core calls and encodes the results. No policy logic here.
use std::sync::Arc;
use std::time::Instant;

use axum::extract::rejection::JsonRejection;
use axum::extract::{DefaultBodyLimit, MatchedPath, Request, State};
use axum::http::{header, HeaderValue, StatusCode};
use axum::middleware::{self, Next};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post, MethodRouter};
use axum::{Json, Router};
use chrono::{DateTime, Utc};
use serde::{Deserialize, Serialize};
use tower::ServiceBuilder;
use tower_http::request_id::{MakeRequestUuid, PropagateRequestIdLayer, SetRequestIdLayer};
use tower_http::trace::TraceLayer;

use crate::serve::core::{
    Decision, ObservationInput, PolicyCore, Readiness, ServeError, StateQuery,
};
use crate::serve::metrics;
use crate::serve::store::IngestOutcome;

/// The smallest body limit used by tests of the original `/v1/action` contract.
pub const BODY_LIMIT_BYTES: usize = 64 * 1024;

/// A timestamp as RFC 3339 text or unix seconds.
#[derive(Debug, Clone, Deserialize, utoipa::ToSchema)]
#[serde(untagged)]
pub enum Timestamp {
    Unix(i64),
    Text(String),
}

impl Timestamp {
    pub fn to_utc(&self, field: &str) -> Result<DateTime<Utc>, ServeError> {
        match self {
            Timestamp::Unix(s) => DateTime::<Utc>::from_timestamp(*s, 0)
                .ok_or_else(|| ServeError::bad(field, format!("unix seconds {s} out of range"))),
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

#[derive(Debug, Clone, Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct TrafficBatch {
    pub observations: Vec<TrafficObservation>,
}

impl TrafficBatch {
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

#[derive(Debug, Serialize, Deserialize, utoipa::ToSchema)]
pub struct ErrorBody {
    pub error: String,
    /// The offending request field, when one is to blame (`lat`, `states[2].timestamp`, ...).
    pub field: Option<String>,
}

/// An error as the HTTP status and `{error, field}` body the API promises.
pub struct ApiError {
    status: StatusCode,
    body: ErrorBody,
}

impl ApiError {
    pub fn new(status: StatusCode, error: impl Into<String>, field: Option<&str>) -> ApiError {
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
        let status = match &e {
            ServeError::BadInput { .. } => StatusCode::UNPROCESSABLE_ENTITY,
            ServeError::TooLarge { .. } => StatusCode::PAYLOAD_TOO_LARGE,
            ServeError::Overloaded => StatusCode::TOO_MANY_REQUESTS,
            ServeError::Timeout => StatusCode::GATEWAY_TIMEOUT,
            ServeError::Unavailable(_) => StatusCode::SERVICE_UNAVAILABLE,
        };
        ApiError::new(status, e.to_string(), e.field())
    }
}

/// The field a serde error blames: `path: message` from axum's path-tracking deserialiser, plus the name
/// in backticks of "missing field `x`" / "unknown field `x`".
fn rejected_field(text: &str) -> Option<String> {
    let detail = text
        .split_once("target type: ")
        .map(|(_, d)| d)
        .unwrap_or(text);
    let (path, message) = match detail.split_once(": ") {
        Some((p, m)) if !p.contains(' ') => (p, m),
        _ => (".", detail),
    };
    let named = (message.contains("missing field") || message.contains("unknown field"))
        .then(|| message.split('`').nth(1))
        .flatten();
    match (path, named) {
        (".", Some(n)) => Some(n.to_string()),
        (".", None) => None,
        // For an unknown field the path already ends with it.
        (p, Some(n)) if p == n || p.ends_with(&format!(".{n}")) => Some(p.to_string()),
        (p, Some(n)) => Some(format!("{p}.{n}")),
        (p, None) => Some(p.to_string()),
    }
}

impl From<JsonRejection> for ApiError {
    fn from(r: JsonRejection) -> ApiError {
        let text = r.body_text();
        let (status, field) = match &r {
            JsonRejection::MissingJsonContentType(_) => (StatusCode::UNSUPPORTED_MEDIA_TYPE, None),
            JsonRejection::JsonSyntaxError(_) => (StatusCode::BAD_REQUEST, None),
            JsonRejection::JsonDataError(_) => {
                (StatusCode::UNPROCESSABLE_ENTITY, rejected_field(&text))
            }
            _ => (r.status(), None),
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
        if matches!(
            self.status,
            StatusCode::TOO_MANY_REQUESTS | StatusCode::SERVICE_UNAVAILABLE
        ) {
            resp.headers_mut()
                .insert(header::RETRY_AFTER, HeaderValue::from_static("1"));
        }
        resp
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

/// This document.
#[utoipa::path(get, path = "/openapi.json", tag = "operations", responses((status = 200, description = "OpenAPI 3.1 document")))]
pub async fn openapi_json() -> impl IntoResponse {
    Json(crate::serve::openapi::spec())
}

/// The action distribution for one vehicle state.
#[utoipa::path(post, path = "/v1/action", tag = "policy", request_body = ActionRequest, responses(
    (status = 200, body = Decision),
    (status = 400, body = ErrorBody, description = "malformed JSON"),
    (status = 413, body = ErrorBody, description = "body too large"),
    (status = 415, body = ErrorBody, description = "not application/json"),
    (status = 422, body = ErrorBody, description = "invalid field"),
    (status = 429, body = ErrorBody, description = "queue full; Retry-After"),
    (status = 503, body = ErrorBody), (status = 504, body = ErrorBody, description = "deadline passed")))]
pub async fn action(
    State(core): State<Arc<PolicyCore>>,
    body: Result<Json<ActionRequest>, JsonRejection>,
) -> Result<Response, ApiError> {
    let Json(req) = body?;
    let query = req.to_query()?;
    json_sized(&core.decide(&query).await?, DECISION_JSON_BYTES)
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
#[utoipa::path(post, path = "/v1/actions", tag = "policy", request_body = ActionsRequest, responses(
    (status = 200, body = ActionsResponse),
    (status = 400, body = ErrorBody), (status = 413, body = ErrorBody), (status = 415, body = ErrorBody),
    (status = 422, body = ErrorBody), (status = 429, body = ErrorBody), (status = 503, body = ErrorBody),
    (status = 504, body = ErrorBody)))]
pub async fn actions(
    State(core): State<Arc<PolicyCore>>,
    body: Result<Json<ActionsRequest>, JsonRejection>,
) -> Result<Response, ApiError> {
    let Json(req) = body?;
    let queries = req
        .states
        .iter()
        .enumerate()
        .map(|(i, s)| s.to_query().map_err(|e| e.within(&format!("states[{i}]"))))
        .collect::<Result<Vec<_>, _>>()?;
    let decisions = core.decide_many(&queries).await?;
    let capacity = 16 + DECISION_JSON_BYTES * decisions.len();
    json_sized(&ActionsResponse { decisions }, capacity)
}

/// Live traffic observations (idempotent upserts; an older event never overwrites a newer one).
#[utoipa::path(post, path = "/v1/traffic", tag = "traffic", request_body = TrafficBatch, responses(
    (status = 200, body = IngestOutcome),
    (status = 400, body = ErrorBody), (status = 413, body = ErrorBody), (status = 415, body = ErrorBody),
    (status = 422, body = ErrorBody), (status = 503, body = ErrorBody)))]
pub async fn traffic(
    State(core): State<Arc<PolicyCore>>,
    body: Result<Json<TrafficBatch>, JsonRejection>,
) -> Result<Json<IngestOutcome>, ApiError> {
    let Json(req) = body?;
    let inputs = req.to_inputs()?;
    Ok(Json(core.ingest(&inputs).await?))
}

/// A router that remembers which (method, path) it serves, so the OpenAPI test can compare.
pub struct RouteTable<S> {
    pub router: Router<S>,
    pub routes: Vec<(&'static str, &'static str)>,
}

impl<S: Clone + Send + Sync + 'static> RouteTable<S> {
    pub fn new() -> Self {
        RouteTable {
            router: Router::new(),
            routes: Vec::new(),
        }
    }

    pub fn add(
        mut self,
        method: &'static str,
        path: &'static str,
        handler: MethodRouter<S>,
    ) -> Self {
        self.routes.push((method, path));
        self.router = self.router.route(path, handler);
        self
    }

    /// The router, each route counted and timed by [`track`].
    pub fn tracked(self) -> Router<S> {
        let paths: Arc<[&'static str]> = self.routes.iter().map(|(_, p)| *p).collect();
        self.router
            .route_layer(middleware::from_fn(move |req: Request, next: Next| {
                let paths = paths.clone();
                async move { track(&paths, req, next).await }
            }))
    }
}

impl<S: Clone + Send + Sync + 'static> Default for RouteTable<S> {
    fn default() -> Self {
        Self::new()
    }
}

fn public_routes() -> RouteTable<Arc<PolicyCore>> {
    RouteTable::new()
        .add("get", "/healthz", get(healthz))
        .add("get", "/readyz", get(readyz))
        .add("get", "/metrics", get(metrics_text))
        .add("get", "/openapi.json", get(openapi_json))
        .add("post", "/v1/action", post(action))
        .add("post", "/v1/actions", post(actions))
        .add("post", "/v1/traffic", post(traffic))
}

/// (method, path) of every public route.
pub fn route_table() -> Vec<(&'static str, &'static str)> {
    public_routes().routes
}

/// Counts requests by route and status and times them. `routes` are the router's own patterns, so that the
/// route label is a `&'static str` (nothing is allocated per request).
async fn track(routes: &[&'static str], req: Request, next: Next) -> Response {
    let started = Instant::now();
    let matched = req.extensions().get::<MatchedPath>().map(|p| p.as_str());
    let route = matched
        .and_then(|m| routes.iter().find(|r| **r == m).copied())
        .unwrap_or("unmatched");
    let method = req.method().clone();
    let resp = next.run(req).await;
    metrics::http_request(route, &method, resp.status(), started.elapsed());
    resp
}

/// Request ids (`x-request-id`, generated when absent, echoed back) and a tracing span per request.
pub fn with_common_layers(router: Router, body_limit: usize) -> Router {
    router.layer(DefaultBodyLimit::max(body_limit)).layer(
        ServiceBuilder::new()
            .layer(SetRequestIdLayer::x_request_id(MakeRequestUuid))
            .layer(
                TraceLayer::new_for_http().make_span_with(|req: &Request| {
                    let id = req
                        .headers()
                        .get("x-request-id")
                        .and_then(|v| v.to_str().ok())
                        .unwrap_or("-");
                    tracing::info_span!("http", method = %req.method(), uri = %req.uri(), request_id = %id)
                }),
            )
            .layer(PropagateRequestIdLayer::x_request_id()),
    )
}

pub fn router(core: Arc<PolicyCore>, body_limit: usize) -> Router {
    let r = public_routes().tracked().with_state(core);
    with_common_layers(r, body_limit)
}

#[cfg(test)]
mod tests {
    use super::{json_sized, rejected_field, ErrorBody};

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

    #[test]
    fn serde_errors_name_their_field() {
        let t = "Failed to deserialize the JSON body into the target type: missing field `lat` at line 1 column 5";
        assert_eq!(rejected_field(t).as_deref(), Some("lat"));
        let t = "Failed to deserialize the JSON body into the target type: states[1]: missing field `lat` at line 1";
        assert_eq!(rejected_field(t).as_deref(), Some("states[1].lat"));
        let t = "Failed to deserialize the JSON body into the target type: lat: invalid type: string \"x\", expected f64";
        assert_eq!(rejected_field(t).as_deref(), Some("lat"));
        let t = "Failed to deserialize the JSON body into the target type: unknown field `speed`, expected one of `a`";
        assert_eq!(rejected_field(t).as_deref(), Some("speed"));
        let t = "Failed to deserialize the JSON body into the target type: speed: unknown field `speed`, expected `a`";
        assert_eq!(rejected_field(t).as_deref(), Some("speed"));
        let t = "Failed to deserialize the JSON body into the target type: states[0].x: unknown field `x`, expected `a`";
        assert_eq!(rejected_field(t).as_deref(), Some("states[0].x"));
    }
}
