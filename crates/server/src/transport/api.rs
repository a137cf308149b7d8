//! What the public and the admin HTTP routers share: the `{error, field}` error body and its status codes,
//! the route table that both register their routes in (and that the OpenAPI check reads), per-route metrics,
//! and the request-id and tracing layers.
use std::sync::Arc;
use std::time::Instant;

use axum::extract::rejection::JsonRejection;
use axum::extract::{DefaultBodyLimit, MatchedPath, Request, State};
use axum::http::{header, HeaderValue, StatusCode};
use axum::middleware::{self, Next};
use axum::response::{IntoResponse, Response};
use axum::routing::MethodRouter;
use axum::{Json, Router};
use serde::{Deserialize, Serialize};
use tower::ServiceBuilder;
use tower_http::request_id::{MakeRequestUuid, PropagateRequestIdLayer, SetRequestIdLayer};
use tower_http::trace::TraceLayer;

use crate::ops::auth::{Credential, Refusal};
use crate::ops::metrics;
use crate::serving::error::ServeError;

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
            ServeError::Overloaded | ServeError::RateLimited(_) => StatusCode::TOO_MANY_REQUESTS,
            ServeError::Unauthenticated(_) => StatusCode::UNAUTHORIZED,
            ServeError::Forbidden(_) => StatusCode::FORBIDDEN,
            ServeError::Timeout => StatusCode::GATEWAY_TIMEOUT,
            ServeError::Unavailable(_) => StatusCode::SERVICE_UNAVAILABLE,
        };
        let field = match &e {
            ServeError::Unauthenticated(_) => Some("authorization"),
            _ => e.field(),
        };
        ApiError::new(status, e.to_string(), field)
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
        if self.status == StatusCode::UNAUTHORIZED {
            resp.headers_mut()
                .insert(header::WWW_AUTHENTICATE, HeaderValue::from_static("Bearer"));
        }
        resp
    }
}

/// A refused credential as the answer to a request: gRPC's UNAUTHENTICATED to a gRPC call, else a 401
/// JSON error with `WWW-Authenticate: Bearer`.
fn refusal_response(why: Refusal, headers: &axum::http::HeaderMap) -> Response {
    let is_grpc = headers
        .get(header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .is_some_and(|v| v.starts_with("application/grpc"));
    if is_grpc {
        return why.status().into_http::<axum::body::Body>();
    }
    ApiError::from(ServeError::Unauthenticated(why)).into_response()
}

/// Middleware: lets a request through only with `credential` (axum `from_fn_with_state`).
pub async fn require_credential(
    State(credential): State<Credential>,
    req: Request,
    next: Next,
) -> Response {
    match credential.check_headers(req.headers()) {
        Ok(()) => next.run(req).await,
        Err(why) => {
            tracing::warn!(uri = %req.uri(), why = why.as_str(), "request refused");
            refusal_response(why, req.headers())
        }
    }
}

/// A table of routes: the router, and the (method, path) of each route for the OpenAPI check.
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

    /// Both tables' routes in one.
    pub fn merge(mut self, other: RouteTable<S>) -> Self {
        self.routes.extend(other.routes);
        self.router = self.router.merge(other.router);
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

#[cfg(test)]
mod tests {
    use super::rejected_field;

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
