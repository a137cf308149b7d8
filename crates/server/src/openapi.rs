//! The OpenAPI document of the public and admin HTTP routes, and the `/openapi.json` route that serves it.
//! It sits above both routers (it lists their handlers), so neither router imports it.
use axum::response::IntoResponse;
use axum::routing::get;
use axum::Json;
use utoipa::openapi::security::{HttpAuthScheme, HttpBuilder, SecurityScheme};
use utoipa::{Modify, OpenApi};

use crate::api::RouteTable;
use crate::{admin, http};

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
        admin::list,
        admin::load,
        admin::rollback,
    ),
    modifiers(&BearerAuth),
    tags(
        (name = "policy", description = "Action distributions for vehicle states"),
        (name = "traffic", description = "Live traffic ingest"),
        (name = "operations", description = "Health, readiness, metrics"),
        (name = "admin", description = "Model management (admin listener, bearer token)")
    )
)]
pub struct ApiDoc;

pub fn spec() -> utoipa::openapi::OpenApi {
    ApiDoc::openapi()
}

/// This document.
#[utoipa::path(get, path = "/openapi.json", tag = "operations", responses((status = 200, description = "OpenAPI 3.1 document")))]
pub async fn openapi_json() -> impl IntoResponse {
    Json(spec())
}

/// The route serving this document, for the public router.
pub fn routes<S: Clone + Send + Sync + 'static>() -> RouteTable<S> {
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
        .chain(routes::<()>().routes)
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
