//! The admin listener: HTTP admin routes and gRPC `cac.v1.AdminService` on one port (HTTP/1 and h2c), all
//! behind `Authorization: Bearer $CAC_ADMIN_TOKEN` ([`crate::ops::auth`]). Model routes act on this process;
//! fleet routes (publish, deploy, the fleet view) on the store every replica follows ([`crate::control::fleet`]).
use std::sync::Arc;

use axum::extract::rejection::JsonRejection;
use axum::extract::{FromRef, Path, State};
use axum::http::StatusCode;
use axum::middleware;
use axum::routing::{delete, get, post, put};
use axum::{Json, Router};
use serde::{Deserialize, Serialize};
use tonic::Status;

use crate::control::fleet::{Fleet, REPLICA_TIMEOUT};
use crate::control::{clock, console, ope_gate};
use crate::ops::auth::{Credential, Secret};
use crate::ops::stats::StatsWindow;
use crate::proto as pb;
use crate::serving::candidate::Role;
use crate::serving::core::PolicyCore;
use crate::serving::models::{AdminError, CandidateInfo, ModelInfo, ModelRegistry};
use crate::store::fleet::{Deployment, PublishedInfo, ReplicaBeat};
use crate::store::ope::OpeVerdict;
use crate::transport::api::{self, ApiError, RouteTable};
use crate::transport::grpc_metrics::GrpcMetricsLayer;

/// What the admin routes act on: this process's models and its part in the fleet, and what the
/// operator console reads (the request path's core, the window of serving statistics).
#[derive(Clone)]
pub struct AdminState {
    pub models: Arc<ModelRegistry>,
    pub fleet: Arc<Fleet>,
    pub core: Arc<PolicyCore>,
    pub stats: Arc<StatsWindow>,
}

impl FromRef<AdminState> for Arc<PolicyCore> {
    fn from_ref(s: &AdminState) -> Self {
        s.core.clone()
    }
}

impl FromRef<AdminState> for Arc<StatsWindow> {
    fn from_ref(s: &AdminState) -> Self {
        s.stats.clone()
    }
}

impl FromRef<AdminState> for Arc<ModelRegistry> {
    fn from_ref(s: &AdminState) -> Self {
        s.models.clone()
    }
}

impl FromRef<AdminState> for Arc<Fleet> {
    fn from_ref(s: &AdminState) -> Self {
        s.fleet.clone()
    }
}

#[derive(Debug, Clone, Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct LoadModelBody {
    /// A folder under `--model-dir`.
    pub name: String,
    /// A version folder of that model, or `latest`.
    pub version: String,
    /// An off-policy report (`cac-train ope`'s `ope.json`): the model answers vehicles only when it bounds
    /// this version below the live model's mean seek on every log (409 with the reason otherwise); the
    /// verdict is kept either way. Without one a server started with `--require-ope-gate` needs a passing
    /// verdict already kept for the version.
    #[serde(default)]
    #[schema(value_type = Option<Object>)]
    pub ope_report: Option<serde_json::Value>,
    /// The estimator the gate reads from `ope_report` (default `DR`).
    #[serde(default)]
    pub ope_estimator: Option<String>,
    /// Who asks (recorded with the verdict).
    #[serde(default)]
    pub by: Option<String>,
}

#[derive(Debug, Clone, Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct ModelRefBody {
    /// A folder under `--model-dir`.
    pub name: String,
    /// A version folder of that model, or `latest`.
    pub version: String,
}

/// The off-policy gate of a request that lets a model answer vehicles, when it carries a report: the
/// verdict is kept (for the fleet view, the console and `--require-ope-gate`) and a refusal is a 409.
async fn gate_on_report(
    (fleet, models): (&Fleet, &ModelRegistry),
    (name, version): (&str, &str),
    (report, estimator, by): (Option<&serde_json::Value>, Option<&str>, Option<&str>),
) -> Result<(), ApiError> {
    let Some(report) = report else {
        return Ok(());
    };
    let version = models.resolve_version(name, version)?;
    let estimator = estimator.unwrap_or("DR");
    ope_gate::gate(
        fleet.store(),
        report,
        (name, &version),
        estimator,
        by.unwrap_or("admin"),
    )
    .await?;
    Ok(())
}

#[derive(Debug, Clone, Serialize, utoipa::ToSchema)]
pub struct ModelList {
    pub models: Vec<ModelInfo>,
}

impl From<AdminError> for ApiError {
    fn from(e: AdminError) -> ApiError {
        match &e {
            AdminError::BadName { field, .. } => {
                ApiError::new(StatusCode::UNPROCESSABLE_ENTITY, e.to_string(), Some(field))
            }
            AdminError::NotFound(_) => ApiError::new(StatusCode::NOT_FOUND, e.to_string(), None),
            AdminError::Rejected(_) => {
                ApiError::new(StatusCode::UNPROCESSABLE_ENTITY, e.to_string(), None)
            }
            AdminError::NothingToRollBack(_) | AdminError::Conflict(_) | AdminError::Gated(_) => {
                ApiError::new(StatusCode::CONFLICT, e.to_string(), None)
            }
            AdminError::Internal(_) => {
                ApiError::new(StatusCode::INTERNAL_SERVER_ERROR, e.to_string(), None)
            }
        }
    }
}

fn status_of(e: &AdminError) -> Status {
    match e {
        AdminError::BadName { .. } => Status::invalid_argument(e.to_string()),
        AdminError::NotFound(_) => Status::not_found(e.to_string()),
        AdminError::Rejected(_)
        | AdminError::NothingToRollBack(_)
        | AdminError::Conflict(_)
        | AdminError::Gated(_) => Status::failed_precondition(e.to_string()),
        AdminError::Internal(_) => Status::internal(e.to_string()),
    }
}

/// Every model version under `--model-dir`, and which one is serving.
#[utoipa::path(get, path = "/admin/v1/models", tag = "admin", security(("bearer" = [])), responses(
    (status = 200, body = ModelList), (status = 401, body = api::ErrorBody)))]
pub async fn list(State(models): State<Arc<ModelRegistry>>) -> Result<Json<ModelList>, ApiError> {
    Ok(Json(ModelList {
        models: models.list()?,
    }))
}

/// Validates a checkpoint from `--model-dir` and swaps it in; a refused one leaves the old model serving.
#[utoipa::path(post, path = "/admin/v1/models/load", tag = "admin", security(("bearer" = [])),
    request_body = LoadModelBody, responses(
    (status = 200, body = ModelInfo), (status = 400, body = api::ErrorBody, description = "malformed JSON"),
    (status = 401, body = api::ErrorBody), (status = 404, body = api::ErrorBody),
    (status = 409, body = api::ErrorBody, description = "refused by the off-policy gate (ope_report, --require-ope-gate)"),
    (status = 413, body = api::ErrorBody), (status = 415, body = api::ErrorBody, description = "not application/json"),
    (status = 422, body = api::ErrorBody, description = "bad name, or checkpoint refused (sha256, schema, shapes)")))]
pub async fn load(
    State(models): State<Arc<ModelRegistry>>,
    State(fleet): State<Arc<Fleet>>,
    body: Result<Json<LoadModelBody>, JsonRejection>,
) -> Result<Json<ModelInfo>, ApiError> {
    let Json(b) = body?;
    let report = (
        b.ope_report.as_ref(),
        b.ope_estimator.as_deref(),
        b.by.as_deref(),
    );
    gate_on_report((&fleet, &models), (&b.name, &b.version), report).await?;
    Ok(Json(models.load(&b.name, &b.version).await?))
}

/// Serves the previously loaded model again.
#[utoipa::path(post, path = "/admin/v1/models/rollback", tag = "admin", security(("bearer" = [])), responses(
    (status = 200, body = ModelInfo), (status = 401, body = api::ErrorBody), (status = 409, body = api::ErrorBody),
    (status = 422, body = api::ErrorBody)))]
pub async fn rollback(
    State(models): State<Arc<ModelRegistry>>,
) -> Result<Json<ModelInfo>, ApiError> {
    Ok(Json(models.rollback().await?))
}

/// Publishes a version folder of `--model-dir` into the store, where every replica can deploy it from.
#[utoipa::path(post, path = "/admin/v1/models/publish", tag = "admin", security(("bearer" = [])),
    request_body = ModelRefBody, responses(
    (status = 200, body = PublishedInfo), (status = 400, body = api::ErrorBody, description = "malformed JSON"),
    (status = 401, body = api::ErrorBody), (status = 404, body = api::ErrorBody),
    (status = 409, body = api::ErrorBody, description = "published already with another manifest"),
    (status = 413, body = api::ErrorBody), (status = 415, body = api::ErrorBody, description = "not application/json"),
    (status = 422, body = api::ErrorBody, description = "bad name, or checkpoint refused")))]
pub async fn publish(
    State(fleet): State<Arc<Fleet>>,
    body: Result<Json<ModelRefBody>, JsonRejection>,
) -> Result<Json<PublishedInfo>, ApiError> {
    let Json(b) = body?;
    let v = fleet.publish(&b.name, &b.version, "admin").await?;
    Ok(Json(PublishedInfo {
        name: v.name,
        version: v.version,
        published_by: v.published_by,
        published_at_ms: v.published_at_ms,
    }))
}

#[derive(Debug, Clone, Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct DeployBody {
    /// A published version of the model.
    pub version: String,
    /// A published version that answers `canary_share` of the vehicles (sticky by vehicle id) on every
    /// replica; absent: no canary.
    #[serde(default)]
    pub canary_version: Option<String>,
    /// In [0, 1]; 0 when absent.
    #[serde(default)]
    pub canary_share: Option<f64>,
    /// Who asks (recorded in the deployment row).
    #[serde(default)]
    pub by: Option<String>,
    /// An off-policy report (`cac-train ope`'s `ope.json`): the deployment is made only when it bounds the
    /// candidate (`canary_version` when given, else `version`) below the live model's mean seek on every
    /// log, as `cac-server deploy --require-ope` does (409 with the reason when it does not, or when it is no
    /// report); the verdict is kept for the fleet view either way.
    #[serde(default)]
    #[schema(value_type = Option<Object>)]
    pub ope_report: Option<serde_json::Value>,
    /// The estimator the gate reads from `ope_report` (default `DR`).
    #[serde(default)]
    pub ope_estimator: Option<String>,
}

/// Sets what every replica serving model `name` serves; each follows within its poll interval (at once
/// on PostgreSQL), validating the published bytes as a local load does.
#[utoipa::path(put, path = "/admin/v1/deployments/{name}", tag = "admin", security(("bearer" = [])),
    params(("name" = String, Path, description = "model name")), request_body = DeployBody, responses(
    (status = 200, body = Deployment), (status = 400, body = api::ErrorBody, description = "malformed JSON"),
    (status = 401, body = api::ErrorBody), (status = 404, body = api::ErrorBody, description = "the version is not published"),
    (status = 409, body = api::ErrorBody, description = "refused by the off-policy gate (ope_report)"),
    (status = 413, body = api::ErrorBody), (status = 415, body = api::ErrorBody, description = "not application/json"),
    (status = 422, body = api::ErrorBody, description = "bad name")))]
pub async fn deploy(
    State(fleet): State<Arc<Fleet>>,
    State(models): State<Arc<ModelRegistry>>,
    Path(name): Path<String>,
    body: Result<Json<DeployBody>, JsonRejection>,
) -> Result<Json<Deployment>, ApiError> {
    let Json(b) = body?;
    let share = b.canary_share.unwrap_or(0.0);
    if !(0.0..=1.0).contains(&share) {
        return Err(AdminError::BadName {
            field: "canary_share",
            message: format!("{share} is not in [0, 1]"),
        }
        .into());
    }
    let candidate = b.canary_version.as_deref().unwrap_or(&b.version);
    let report = (
        b.ope_report.as_ref(),
        b.ope_estimator.as_deref(),
        b.by.as_deref(),
    );
    gate_on_report((&fleet, &models), (&name, candidate), report).await?;
    let by = b.by.unwrap_or_else(|| "admin".into());
    let d = Deployment {
        name,
        version: b.version,
        canary_version: b.canary_version,
        canary_share: share,
        revision: 0,
        updated_by: by,
        updated_at_ms: chrono::Utc::now().timestamp_millis(),
    };
    Ok(Json(fleet.deploy(&d).await?))
}

#[derive(Debug, Clone, Serialize, utoipa::ToSchema)]
pub struct FleetView {
    /// The replica that answered.
    pub replica_id: String,
    pub deployments: Vec<Deployment>,
    /// Every replica heard from within the last 30 s, by id.
    pub replicas: Vec<ReplicaBeat>,
    pub published: Vec<PublishedInfo>,
    /// The off-policy gate's newest verdict on each version it checked, newest first.
    pub ope_verdicts: Vec<OpeVerdict>,
}

/// Every live replica with its active version, deployment revision, readiness, snapshot age and last
/// heartbeat (a replica that could not follow the deployment says why), the deployments, and the
/// published versions.
#[utoipa::path(get, path = "/admin/v1/fleet", tag = "admin", security(("bearer" = [])), responses(
    (status = 200, body = FleetView), (status = 401, body = api::ErrorBody)))]
pub async fn fleet_view(State(fleet): State<Arc<Fleet>>) -> Result<Json<FleetView>, ApiError> {
    let store = fleet.store();
    let internal = |e| ApiError::from(crate::control::fleet::store_err(e));
    let since = chrono::Utc::now().timestamp_millis() - REPLICA_TIMEOUT.as_millis() as i64;
    Ok(Json(FleetView {
        replica_id: fleet.replica_id().to_string(),
        deployments: store.deployments().await.map_err(internal)?,
        replicas: store.replicas(since).await.map_err(internal)?,
        published: store.list_published().await.map_err(internal)?,
        ope_verdicts: store.ope_verdicts().await.map_err(internal)?,
    }))
}

#[derive(Debug, Clone, Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct CanaryBody {
    /// A folder under `--model-dir`.
    pub name: String,
    /// A version folder of that model, or `latest`.
    pub version: String,
    /// The share of vehicles (by a hash of their `vehicle_id`) the canary answers, in [0, 1].
    pub share: f64,
    /// An off-policy report, gated as a load's (`LoadModelBody.ope_report`).
    #[serde(default)]
    #[schema(value_type = Option<Object>)]
    pub ope_report: Option<serde_json::Value>,
    /// The estimator the gate reads from `ope_report` (default `DR`).
    #[serde(default)]
    pub ope_estimator: Option<String>,
    /// Who asks (recorded with the verdict).
    #[serde(default)]
    pub by: Option<String>,
}

/// Validates a checkpoint as a load does and scores every state on it beside the live model, off the
/// response path (`cac_shadow_*` in `/metrics`, its distribution in the decision log). Replaces any
/// candidate; the live model keeps answering.
#[utoipa::path(post, path = "/admin/v1/models/shadow", tag = "admin", security(("bearer" = [])),
    request_body = ModelRefBody, responses(
    (status = 200, body = ModelInfo), (status = 400, body = api::ErrorBody, description = "malformed JSON"),
    (status = 401, body = api::ErrorBody), (status = 404, body = api::ErrorBody), (status = 413, body = api::ErrorBody),
    (status = 415, body = api::ErrorBody, description = "not application/json"),
    (status = 422, body = api::ErrorBody, description = "bad name, or checkpoint refused")))]
pub async fn shadow(
    State(models): State<Arc<ModelRegistry>>,
    body: Result<Json<ModelRefBody>, JsonRejection>,
) -> Result<Json<ModelInfo>, ApiError> {
    let Json(b) = body?;
    Ok(Json(
        models
            .set_candidate(&b.name, &b.version, Role::Shadow)
            .await?,
    ))
}

/// Validates a checkpoint as a load does and lets it answer `share` of the vehicles (sticky by vehicle id;
/// the response's `model_version` and the decision log say which model answered). Replaces any candidate.
#[utoipa::path(post, path = "/admin/v1/models/canary", tag = "admin", security(("bearer" = [])),
    request_body = CanaryBody, responses(
    (status = 200, body = ModelInfo), (status = 400, body = api::ErrorBody, description = "malformed JSON"),
    (status = 401, body = api::ErrorBody), (status = 404, body = api::ErrorBody), (status = 409, body = api::ErrorBody, description = "refused by the off-policy gate (ope_report, --require-ope-gate)"),
    (status = 413, body = api::ErrorBody),
    (status = 415, body = api::ErrorBody, description = "not application/json"),
    (status = 422, body = api::ErrorBody, description = "bad name or share, or checkpoint refused")))]
pub async fn canary(
    State(models): State<Arc<ModelRegistry>>,
    State(fleet): State<Arc<Fleet>>,
    body: Result<Json<CanaryBody>, JsonRejection>,
) -> Result<Json<ModelInfo>, ApiError> {
    let Json(b) = body?;
    let report = (
        b.ope_report.as_ref(),
        b.ope_estimator.as_deref(),
        b.by.as_deref(),
    );
    gate_on_report((&fleet, &models), (&b.name, &b.version), report).await?;
    let role = Role::Canary { share: b.share };
    Ok(Json(models.set_candidate(&b.name, &b.version, role).await?))
}

/// The shadow or canary beside the live model.
#[utoipa::path(get, path = "/admin/v1/models/candidate", tag = "admin", security(("bearer" = [])), responses(
    (status = 200, body = CandidateInfo), (status = 401, body = api::ErrorBody),
    (status = 404, body = api::ErrorBody, description = "none is set")))]
pub async fn candidate(
    State(models): State<Arc<ModelRegistry>>,
) -> Result<Json<CandidateInfo>, ApiError> {
    let c = models
        .candidate()
        .ok_or_else(|| AdminError::NotFound("no shadow or canary is set".into()))?;
    Ok(Json(CandidateInfo::of(&c)))
}

/// Makes the candidate the live model (re-validated from its folder, recorded for restarts and rollback).
#[utoipa::path(post, path = "/admin/v1/models/candidate/promote", tag = "admin", security(("bearer" = [])), responses(
    (status = 200, body = ModelInfo), (status = 401, body = api::ErrorBody),
    (status = 404, body = api::ErrorBody, description = "none is set"),
    (status = 409, body = api::ErrorBody, description = "no passing off-policy verdict (--require-ope-gate)"),
    (status = 422, body = api::ErrorBody)))]
pub async fn promote(
    State(models): State<Arc<ModelRegistry>>,
) -> Result<Json<ModelInfo>, ApiError> {
    Ok(Json(models.promote_candidate().await?))
}

/// Drops the candidate; the live model keeps answering everyone.
#[utoipa::path(delete, path = "/admin/v1/models/candidate", tag = "admin", security(("bearer" = [])), responses(
    (status = 200, body = ModelInfo), (status = 401, body = api::ErrorBody),
    (status = 404, body = api::ErrorBody, description = "none is set")))]
pub async fn drop_candidate(
    State(models): State<Arc<ModelRegistry>>,
) -> Result<Json<ModelInfo>, ApiError> {
    Ok(Json(models.drop_candidate()?))
}

fn admin_routes() -> RouteTable<AdminState> {
    RouteTable::new()
        .add("get", "/admin/v1/models", get(list))
        .add("post", "/admin/v1/models/load", post(load))
        .add("post", "/admin/v1/models/rollback", post(rollback))
        .add("post", "/admin/v1/models/publish", post(publish))
        .add("put", "/admin/v1/deployments/{name}", put(deploy))
        .add("get", "/admin/v1/fleet", get(fleet_view))
        .add("post", "/admin/v1/models/shadow", post(shadow))
        .add("post", "/admin/v1/models/canary", post(canary))
        .add("get", "/admin/v1/models/candidate", get(candidate))
        .add(
            "delete",
            "/admin/v1/models/candidate",
            delete(drop_candidate),
        )
        .add("post", "/admin/v1/models/candidate/promote", post(promote))
        .add("get", "/admin/v1/clock", get(clock::get_clock))
        .add("put", "/admin/v1/clock", put(clock::set_clock))
        .merge(console::routes())
}

/// (method, path) of every admin HTTP route.
pub fn route_table() -> Vec<(&'static str, &'static str)> {
    admin_routes().routes
}

pub struct AdminGrpc {
    models: Arc<ModelRegistry>,
}

fn info_pb(m: ModelInfo) -> pb::ModelInfo {
    pb::ModelInfo {
        name: m.name,
        version: m.version,
        algorithm: m.algorithm,
        created_at: m.created_at,
        active: m.active,
    }
}

#[tonic::async_trait]
impl pb::admin_service_server::AdminService for AdminGrpc {
    async fn load_model(
        &self,
        request: tonic::Request<pb::LoadModelRequest>,
    ) -> Result<tonic::Response<pb::ModelInfo>, Status> {
        let r = request.into_inner();
        let version = if r.version.is_empty() {
            "latest"
        } else {
            &r.version
        };
        self.models
            .load(&r.name, version)
            .await
            .map(|m| tonic::Response::new(info_pb(m)))
            .map_err(|e| status_of(&e))
    }

    async fn list_models(
        &self,
        _request: tonic::Request<pb::ListModelsRequest>,
    ) -> Result<tonic::Response<pb::ListModelsResponse>, Status> {
        self.models
            .list()
            .map(|ms| {
                tonic::Response::new(pb::ListModelsResponse {
                    models: ms.into_iter().map(info_pb).collect(),
                })
            })
            .map_err(|e| status_of(&e))
    }

    async fn rollback(
        &self,
        _request: tonic::Request<pb::RollbackRequest>,
    ) -> Result<tonic::Response<pb::ModelInfo>, Status> {
        self.models
            .rollback()
            .await
            .map(|m| tonic::Response::new(info_pb(m)))
            .map_err(|e| status_of(&e))
    }
}

/// The admin router: HTTP admin routes plus the gRPC AdminService, all behind the token, and the operator
/// console's static files beside them (without it: they hold no data).
pub fn router(
    core: Arc<PolicyCore>,
    fleet: Arc<Fleet>,
    token: &Secret,
    body_limit: usize,
) -> Router {
    let models = core.models().clone();
    let grpc = tonic::service::Routes::new(pb::admin_service_server::AdminServiceServer::new(
        AdminGrpc {
            models: models.clone(),
        },
    ))
    .into_axum_router()
    .layer(GrpcMetricsLayer);
    let http = admin_routes().tracked().with_state(AdminState {
        models,
        fleet,
        core,
        stats: Arc::new(StatsWindow::default()),
    });
    let guarded = http.merge(grpc).layer(middleware::from_fn_with_state(
        Credential::new(token),
        api::require_credential,
    ));
    api::with_common_layers(guarded.merge(console::asset_router()), body_limit)
}
