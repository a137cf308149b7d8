//! The OpenAPI document of the public and admin HTTP routes, and the `/openapi.json` route that serves it.
//! It sits above both routers (it lists their handlers), so neither router imports it. The served document
//! is exact for this server: it carries the serving city's bounding box and grid, the physical bounds of
//! traffic values and the request size limits, so a request valid by it is answered 200.
use std::sync::Arc;

use axum::extract::State;
use axum::response::IntoResponse;
use axum::routing::get;
use axum::Json;
use serde_json::{json, Value};
use utoipa::openapi::security::{HttpAuthScheme, HttpBuilder, SecurityScheme};
use utoipa::{Modify, OpenApi};

use crate::control::{admin, clock, console};
use crate::features::bounds::{MAX_SPEED_KMH, MAX_WAIT_MINUTES};
use crate::serving::core::PolicyCore;
use crate::serving::outcomes::{MAX_FARE, MAX_ID_BYTES};
use crate::transport::api::RouteTable;
use crate::transport::http;
use cac_core::city::City;

struct BearerAuth;

impl Modify for BearerAuth {
    fn modify(&self, openapi: &mut utoipa::openapi::OpenApi) {
        let components = openapi.components.get_or_insert_with(Default::default);
        let bearer = |what: &str| {
            SecurityScheme::Http(
                HttpBuilder::new()
                    .scheme(HttpAuthScheme::Bearer)
                    .description(Some(what))
                    .build(),
            )
        };
        components.add_security_scheme("bearer", bearer("CAC_ADMIN_TOKEN (admin listener)"));
        components.add_security_scheme("ingest", bearer("CAC_INGEST_TOKEN (traffic ingestion)"));
    }
}

#[derive(OpenApi)]
#[openapi(
    info(
        title = "cac-server",
        description = "Passenger-seeking policy service (Conservative Actor-Critic). Admin routes are served \
                       on the admin listener only."
    ),
    paths(
        http::healthz,
        http::readyz,
        http::metrics_text,
        openapi_json,
        http::action,
        http::actions,
        http::traffic,
        http::outcomes,
        admin::list,
        admin::load,
        admin::rollback,
        admin::publish,
        admin::deploy,
        admin::fleet_view,
        admin::shadow,
        admin::canary,
        admin::candidate,
        admin::promote,
        admin::drop_candidate,
        clock::get_clock,
        clock::set_clock,
        console::policy_map,
        console::stats,
        console::models,
        console::report,
    ),
    modifiers(&BearerAuth),
    tags(
        (name = "policy", description = "Action distributions for vehicle states"),
        (name = "traffic", description = "Live traffic ingest and the outcomes of served decisions"),
        (name = "operations", description = "Health, readiness, metrics"),
        (name = "admin", description = "Model management and the operator console's data (admin listener, bearer token)")
    )
)]
pub struct ApiDoc;

pub fn spec() -> utoipa::openapi::OpenApi {
    ApiDoc::openapi()
}

/// [`spec`] for a server serving `city` with at most `max_states` states and `max_observations`
/// observations per request. Admin operations carry `x-listener: admin` (they are served on the admin
/// listener only, not where this document is).
pub fn spec_for(city: &City, max_states: usize, max_observations: usize) -> Value {
    let mut doc = serde_json::to_value(spec()).expect("the document serialises");
    let b = city.bbox;
    let schemas = &mut doc["components"]["schemas"];
    let state = &mut schemas["ActionRequest"]["properties"];
    for (name, min, max) in [("lat", b.min_lat, b.max_lat), ("lng", b.min_lng, b.max_lng)] {
        let p = &mut state[name];
        p["minimum"] = json!(min);
        p["exclusiveMaximum"] = json!(max);
        p["description"] = json!(format!(
            "inside the city {}: {min} <= {name} < {max}",
            city.name
        ));
    }
    let obs = &mut schemas["TrafficObservation"]["properties"];
    for (name, max) in [("row", city.rows), ("col", city.cols)] {
        obs[name]["minimum"] = json!(0);
        obs[name]["maximum"] = json!(max - 1);
    }
    let bounded = |max: Option<f32>, what: &str| {
        let mut s = json!({ "type": ["number", "null"], "format": "double", "minimum": 0.0, "description": what });
        if let Some(m) = max {
            s["maximum"] = json!(m);
        }
        s
    };
    obs["speed_kmh"] = bounded(Some(MAX_SPEED_KMH), "km/h");
    obs["wait_minutes"] = bounded(Some(MAX_WAIT_MINUTES), "minutes");
    for name in ["demand", "volume"] {
        obs[name] = bounded(
            None,
            "per slot; at most 50 x the cell's historical p99 (422 above it)",
        );
    }
    let event = &mut schemas["LiveEventReport"]["properties"];
    for (name, max) in [("row", city.rows), ("col", city.cols)] {
        event[name]["minimum"] = json!(0);
        event[name]["maximum"] = json!(max - 1);
    }
    event["vehicle_id"]["maxLength"] = json!(crate::serving::ingest::MAX_VEHICLE_ID_BYTES);
    // Observations and events share the batch limit; either list may be empty, but not both (400).
    for field in ["observations", "events"] {
        schemas["TrafficBatch"]["properties"][field]["maxItems"] = json!(max_observations);
    }
    let outcome = &mut schemas["OutcomeReport"]["properties"];
    for (name, max) in [("row", city.rows), ("col", city.cols)] {
        outcome[name] = json!({ "type": ["integer", "null"], "format": "int64", "minimum": 0, "maximum": max - 1 });
    }
    outcome["fare"] = json!({ "type": ["number", "null"], "format": "double", "minimum": 0.0,
        "maximum": MAX_FARE, "description": "a pickup's fare (422 on another kind)" });
    for name in ["vehicle_id", "request_id"] {
        outcome[name]["minLength"] = json!(1);
        // The server counts bytes: a shorter id of wide characters may still be refused (422).
        outcome[name]["maxLength"] = json!(MAX_ID_BYTES);
    }
    for (schema, field, max) in [
        ("ActionsRequest", "states", max_states),
        ("OutcomeBatch", "outcomes", max_observations),
    ] {
        let p = &mut schemas[schema]["properties"][field];
        p["minItems"] = json!(1);
        p["maxItems"] = json!(max);
    }
    for (schema, field) in [
        ("LoadModelBody", "name"),
        ("LoadModelBody", "version"),
        ("ModelRefBody", "name"),
        ("ModelRefBody", "version"),
        ("DeployBody", "version"),
        ("DeployBody", "canary_version"),
        ("CanaryBody", "name"),
        ("CanaryBody", "version"),
    ] {
        schemas[schema]["properties"][field]["pattern"] = json!(PLAIN_NAME);
    }
    for (schema, field) in [("DeployBody", "canary_share"), ("CanaryBody", "share")] {
        let p = &mut schemas[schema]["properties"][field];
        p["minimum"] = json!(0.0);
        p["maximum"] = json!(1.0);
    }
    if let Some(paths) = doc["paths"].as_object_mut() {
        for (path, item) in paths.iter_mut() {
            let admin = path.starts_with("/admin/");
            let ops = item
                .as_object_mut()
                .into_iter()
                .flat_map(|o| o.values_mut());
            for op in ops.filter_map(Value::as_object_mut) {
                if admin {
                    op.insert("x-listener".into(), json!("admin"));
                }
                let params = op.get_mut("parameters").and_then(Value::as_array_mut);
                for p in params.into_iter().flatten() {
                    if p["in"] == "path" {
                        p["schema"]["pattern"] = json!(PLAIN_NAME);
                    }
                }
            }
        }
    }
    doc
}

/// A model or version name: one plain folder name (`checkpoint::is_plain_file_name`: no `/`, no NUL, not
/// starting with `.`) of at most 201 characters.
const PLAIN_NAME: &str = r"^[^./\x00][^/\x00]{0,200}$";

/// This document, for the city this server serves now.
#[utoipa::path(get, path = "/openapi.json", tag = "operations", responses((status = 200, description = "OpenAPI 3.1 document")))]
pub async fn openapi_json(State(core): State<Arc<PolicyCore>>) -> impl IntoResponse {
    let (states, observations) = core.request_limits();
    Json(spec_for(&core.active_model().city, states, observations))
}

/// The route serving this document, for the public router.
pub fn routes() -> RouteTable<Arc<PolicyCore>> {
    RouteTable::new().add("get", "/openapi.json", get(openapi_json))
}

/// (method, path) pairs the document describes, lower-case methods.
pub fn documented_routes() -> Vec<(String, String)> {
    let doc = spec();
    let mut out = Vec::new();
    for (path, item) in doc.paths.paths.iter() {
        let v = serde_json::to_value(item).expect("path item serialises");
        for m in ["get", "post", "put", "delete", "patch", "head", "options"] {
            if v.get(m).is_some() {
                out.push((m.to_string(), path.clone()));
            }
        }
    }
    out.sort();
    out
}

/// (method, path) pairs the routers serve.
pub fn served_routes() -> Vec<(String, String)> {
    let mut out: Vec<(String, String)> = http::routes()
        .routes
        .into_iter()
        .chain(routes().routes)
        .chain(admin::route_table())
        .map(|(m, p)| (m.to_string(), p.to_string()))
        .collect();
    out.sort();
    out
}

#[cfg(test)]
mod tests {
    #[test]
    fn every_route_is_documented_and_every_documented_route_is_served() {
        assert_eq!(super::documented_routes(), super::served_routes());
    }
}
