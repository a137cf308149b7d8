//! The operator console: a page served at `/admin/` on the admin listener, and the JSON routes it reads.
//! The page's files are embedded in the binary (vanilla JavaScript and SVG: no build step, no network)
//! and are served without the token, since they hold no data; every route they call is an admin route
//! behind `Authorization: Bearer $CAC_ADMIN_TOKEN`, which the page sends (the operator types the token,
//! or opens `/admin/#token=...`; a fragment never reaches the server or its logs).
use std::sync::Arc;

use axum::extract::rejection::QueryRejection;
use axum::extract::{Query, State};
use axum::http::{header, StatusCode};
use axum::response::{IntoResponse, Redirect, Response};
use axum::routing::get;
use axum::{Json, Router};
use serde::Serialize;

use axum::extract::FromRef;

use crate::control::map::{self, MapTime, PolicyMap};
use crate::ops::stats::{ServingStats, StatsWindow};
use crate::serving::core::PolicyCore;
use crate::serving::models::{info_of, CandidateInfo, ModelInfo};
use crate::transport::api::{self, ApiError};
use cac_core::checkpoint::{read_bundled, REPORT_FILE};

/// The page and its two files, as `(path, content type, bytes)`.
const ASSETS: [(&str, &str, &str); 3] = [
    (
        "/admin/",
        "text/html; charset=utf-8",
        include_str!("../../console/index.html"),
    ),
    (
        "/admin/console.js",
        "text/javascript; charset=utf-8",
        include_str!("../../console/console.js"),
    ),
    (
        "/admin/console.css",
        "text/css; charset=utf-8",
        include_str!("../../console/console.css"),
    ),
];

/// The console's files (no token: they hold no data), and `/admin` sent on to `/admin/`.
pub fn asset_router() -> Router {
    let mut r = Router::new().route("/admin", get(|| async { Redirect::permanent("/admin/") }));
    for (path, kind, body) in ASSETS {
        r = r.route(
            path,
            get(move || async move {
                let headers = [
                    (header::CONTENT_TYPE, kind),
                    // The page changes with the binary; no cache keeps an old page against a new API.
                    (header::CACHE_CONTROL, "no-cache"),
                    (header::X_CONTENT_TYPE_OPTIONS, "nosniff"),
                    (
                        header::CONTENT_SECURITY_POLICY,
                        "default-src 'self'; img-src 'self' data:; frame-ancestors 'none'",
                    ),
                ];
                (headers, body).into_response()
            }),
        );
    }
    r
}

/// The policy of the active model over the whole city at one time: per cell its distribution, the most
/// likely move, the entropy and where the cell's traffic comes from (one forward pass for every cell).
#[utoipa::path(get, path = "/admin/v1/console/map", tag = "admin", security(("bearer" = [])), params(MapTime),
    responses((status = 200, body = PolicyMap), (status = 400, body = api::ErrorBody, description = "malformed query"),
    (status = 401, body = api::ErrorBody), (status = 422, body = api::ErrorBody, description = "slot or day out of range"),
    (status = 503, body = api::ErrorBody, description = "inference unavailable")))]
pub async fn policy_map(
    State(core): State<Arc<PolicyCore>>,
    at: Result<Query<MapTime>, QueryRejection>,
) -> Result<Json<PolicyMap>, ApiError> {
    let Query(at) = at.map_err(|r| ApiError::new(StatusCode::BAD_REQUEST, r.body_text(), None))?;
    Ok(Json(map::policy_map(&core, at).await?))
}

/// Request rate, latency percentiles, 429 and 5xx counts over the last minute (from this process's own
/// metrics), and its readiness with the traffic snapshot's age.
#[utoipa::path(get, path = "/admin/v1/console/stats", tag = "admin", security(("bearer" = [])), responses(
    (status = 200, body = ConsoleStats), (status = 401, body = api::ErrorBody)))]
pub async fn stats(
    State(core): State<Arc<PolicyCore>>,
    State(window): State<Arc<StatsWindow>>,
) -> Json<ConsoleStats> {
    Json(ConsoleStats {
        serving: window.observe(),
        readiness: core.readiness().await,
    })
}

#[derive(Debug, Clone, Serialize, utoipa::ToSchema)]
pub struct ConsoleStats {
    pub serving: ServingStats,
    pub readiness: crate::serving::core::Readiness,
}

#[derive(Debug, Clone, Serialize, utoipa::ToSchema)]
pub struct ConsoleModels {
    pub active: ModelInfo,
    /// The evaluation summary in the active model's manifest (as `cac-train export` wrote it), if any.
    #[schema(value_type = Option<Object>)]
    pub evaluation: Option<serde_json::Value>,
    /// The model a rollback would serve again.
    pub previous: Option<ModelInfo>,
    /// A shadow or canary beside the active model.
    pub candidate: Option<CandidateInfo>,
    /// Whether the active model bundles its evaluation report (`GET /admin/v1/console/report`).
    pub report: bool,
}

/// The active model with its evaluation summary, the one a rollback would restore, and any candidate.
#[utoipa::path(get, path = "/admin/v1/console/models", tag = "admin", security(("bearer" = [])), responses(
    (status = 200, body = ConsoleModels), (status = 401, body = api::ErrorBody)))]
pub async fn models(State(core): State<Arc<PolicyCore>>) -> Json<ConsoleModels> {
    let registry = core.models();
    let active = registry.active();
    Json(ConsoleModels {
        active: info_of(&active, true),
        evaluation: active.evaluation.clone(),
        previous: registry.previous(),
        candidate: registry.candidate().map(|c| CandidateInfo::of(&c)),
        report: active.path.join(REPORT_FILE).is_file(),
    })
}

/// The active model's evaluation report: the page `cac-train eval` wrote, bundled beside the weights by
/// `cac-train export --report` and checked against the manifest's sha256 here. The page is self-contained
/// (inline charts, no script), and its policy keeps it so.
#[utoipa::path(get, path = "/admin/v1/console/report", tag = "admin", security(("bearer" = [])), responses(
    (status = 200, content_type = "text/html", body = String, description = "the report page"),
    (status = 401, body = api::ErrorBody),
    (status = 404, body = api::ErrorBody, description = "the active model bundles no report"),
    (status = 500, body = api::ErrorBody, description = "the bundled report does not match its manifest")))]
pub async fn report(State(core): State<Arc<PolicyCore>>) -> Result<Response, ApiError> {
    let dir = core.models().active().path.clone();
    let read = tokio::task::spawn_blocking(move || read_bundled(&dir, REPORT_FILE))
        .await
        .map_err(|e| ApiError::new(StatusCode::INTERNAL_SERVER_ERROR, e.to_string(), None))?;
    match read {
        Ok(Some(page)) => {
            let headers = [
                (header::CONTENT_TYPE, "text/html; charset=utf-8"),
                (header::X_CONTENT_TYPE_OPTIONS, "nosniff"),
                (
                    header::CONTENT_SECURITY_POLICY,
                    "default-src 'none'; img-src data:; style-src 'unsafe-inline'; frame-ancestors 'none'",
                ),
            ];
            Ok((headers, page).into_response())
        }
        Ok(None) => Err(ApiError::new(
            StatusCode::NOT_FOUND,
            "the active model bundles no report (cac-train export --report)",
            None,
        )),
        Err(e) => Err(ApiError::new(
            StatusCode::INTERNAL_SERVER_ERROR,
            e.to_string(),
            None,
        )),
    }
}

/// The console's JSON routes, for a router whose state holds the core and the statistics window (the
/// admin router mounts them behind the token).
pub fn routes<S>() -> api::RouteTable<S>
where
    S: Clone + Send + Sync + 'static,
    Arc<PolicyCore>: FromRef<S>,
    Arc<StatsWindow>: FromRef<S>,
{
    api::RouteTable::new()
        .add("get", "/admin/v1/console/map", get(policy_map))
        .add("get", "/admin/v1/console/stats", get(stats))
        .add("get", "/admin/v1/console/models", get(models))
        .add("get", "/admin/v1/console/report", get(report))
}

#[cfg(test)]
mod tests {
    use super::*;
    use axum::body::Body;
    use axum::http::Request;
    use tower::ServiceExt;

    #[tokio::test]
    async fn the_page_and_its_files_are_served_with_their_types() {
        for (path, kind, body) in ASSETS {
            let resp = asset_router()
                .oneshot(Request::get(path).body(Body::empty()).unwrap())
                .await
                .unwrap();
            assert_eq!(resp.status(), StatusCode::OK, "{path}");
            assert_eq!(resp.headers()[header::CONTENT_TYPE], kind);
            let got = axum::body::to_bytes(resp.into_body(), usize::MAX)
                .await
                .unwrap();
            assert_eq!(got, body.as_bytes());
        }
        let resp = asset_router()
            .oneshot(Request::get("/admin").body(Body::empty()).unwrap())
            .await
            .unwrap();
        assert_eq!(resp.headers()[header::LOCATION], "/admin/");
    }

    #[test]
    fn the_page_loads_only_its_own_files() {
        let page = ASSETS[0].2;
        assert!(page.contains("console.js") && page.contains("console.css"));
        // Works offline: no address anywhere but the SVG namespace's name (an identifier, never fetched).
        for (path, _, body) in ASSETS {
            let other = body.replace("http://www.w3.org/2000/svg", "");
            assert!(!other.contains("://"), "{path} names an address");
        }
    }
}
