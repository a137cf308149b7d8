//! The admin listener: bearer-token auth, validated hot swaps under load, refusals that keep the old model
//! serving, rollback and listing, over HTTP and gRPC.
mod common;

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

use cac_serve::city::City;
use cac_serve::proto::admin_service_client::AdminServiceClient;
use cac_serve::proto::{ListModelsRequest, LoadModelRequest, RollbackRequest};
use serde_json::{json, Value};
use tonic::metadata::MetadataValue;

type BearerFn = fn(tonic::Request<()>) -> Result<tonic::Request<()>, tonic::Status>;

/// Adds the test admin token to every gRPC request.
fn bearer(mut req: tonic::Request<()>) -> Result<tonic::Request<()>, tonic::Status> {
    req.metadata_mut().insert(
        "authorization",
        MetadataValue::try_from(format!("Bearer {}", common::ADMIN_TOKEN)).unwrap(),
    );
    Ok(req)
}

/// A gRPC admin client on the server's admin listener that sends the right token.
async fn admin_grpc(
    s: &common::TestServer,
) -> AdminServiceClient<
    tonic::service::interceptor::InterceptedService<tonic::transport::Channel, BearerFn>,
> {
    let channel = tonic::transport::Endpoint::from_shared(s.admin.clone().unwrap())
        .unwrap()
        .connect()
        .await
        .unwrap();
    AdminServiceClient::with_interceptor(channel, bearer as BearerFn)
}

fn auth(req: reqwest::RequestBuilder) -> reqwest::RequestBuilder {
    req.bearer_auth(common::ADMIN_TOKEN)
}

async fn load(s: &common::TestServer, name: &str, version: &str) -> (u16, Value) {
    let resp = auth(reqwest::Client::new().post(format!(
        "{}/admin/v1/models/load",
        s.admin.as_ref().unwrap()
    )))
    .json(&json!({ "name": name, "version": version }))
    .send()
    .await
    .unwrap();
    (resp.status().as_u16(), resp.json().await.unwrap())
}

async fn served_version(s: &common::TestServer) -> String {
    let (lat, lng) = common::center(2, 2);
    let v: Value = reqwest::Client::new()
        .post(format!("{}/v1/action", s.http))
        .json(&json!({ "lat": lat, "lng": lng, "timestamp": 0 }))
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    v["model_version"].as_str().unwrap().to_string()
}

#[tokio::test]
async fn admin_requires_the_bearer_token() {
    let s = common::start_server(|_, _| {}).await;
    let admin = s.admin.clone().unwrap();
    let client = reqwest::Client::new();
    let resp = client
        .get(format!("{admin}/admin/v1/models"))
        .send()
        .await
        .unwrap();
    assert_eq!(resp.status(), 401);
    assert_eq!(resp.headers()["www-authenticate"], "Bearer");
    let resp = client
        .get(format!("{admin}/admin/v1/models"))
        .bearer_auth("wrong-token-wrong-token")
        .send()
        .await
        .unwrap();
    assert_eq!(resp.status(), 401);
    let resp = client
        .get(format!("{admin}/admin/v1/models"))
        .header("authorization", common::ADMIN_TOKEN)
        .send()
        .await
        .unwrap();
    assert_eq!(resp.status(), 401, "the Bearer scheme is required");
    let resp = auth(client.get(format!("{admin}/admin/v1/models")))
        .send()
        .await
        .unwrap();
    assert_eq!(resp.status(), 200);
    let v: Value = resp.json().await.unwrap();
    assert_eq!(v["models"][0]["version"], "v1");
    assert_eq!(v["models"][0]["active"], true);
    // Admin routes are not on the public port.
    let resp = auth(client.get(format!("{}/admin/v1/models", s.http)))
        .send()
        .await
        .unwrap();
    assert_eq!(resp.status(), 404);

    let mut grpc = AdminServiceClient::connect(admin.clone()).await.unwrap();
    let err = grpc.list_models(ListModelsRequest {}).await.unwrap_err();
    assert_eq!(err.code(), tonic::Code::Unauthenticated);
    let mut req = tonic::Request::new(ListModelsRequest {});
    req.metadata_mut().insert(
        "authorization",
        MetadataValue::try_from("Bearer nope-nope-nope-nope").unwrap(),
    );
    assert_eq!(
        grpc.list_models(req).await.unwrap_err().code(),
        tonic::Code::Unauthenticated
    );
    let mut req = tonic::Request::new(ListModelsRequest {});
    req.metadata_mut().insert(
        "authorization",
        MetadataValue::try_from(format!("Bearer {}", common::ADMIN_TOKEN)).unwrap(),
    );
    let list = grpc.list_models(req).await.unwrap().into_inner();
    assert_eq!(list.models.len(), 1);
}

#[tokio::test]
async fn admin_is_off_without_a_token() {
    let s = common::start_server(|_, c| c.admin_token = None).await;
    assert!(s.admin.is_none());
    assert_eq!(served_version(&s).await, "m/v1");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn hot_swap_under_concurrent_load_loses_no_request() {
    // Every request through the inference thread's queue; tests/hot_swap_load.rs covers the inline path.
    let s = common::start_server(|_, c| {
        c.max_wait_us = 200;
        c.inline_states = 0;
    })
    .await;
    common::write_random_actor(&s.models(), "m", "v2", 12);
    let stop = Arc::new(AtomicBool::new(false));
    let mut workers = Vec::new();
    let started = std::time::Instant::now();
    for w in 0..6 {
        let (http, stop) = (s.http.clone(), stop.clone());
        workers.push(tokio::spawn(async move {
            let answers = common::post_actions_until(&http, w, stop, 20, started).await;
            answers
                .into_iter()
                .map(|a| {
                    let total: f64 = a.body["actions"]
                        .as_array()
                        .unwrap()
                        .iter()
                        .map(|p| p["prob"].as_f64().unwrap())
                        .sum();
                    assert!((total - 1.0).abs() < 1e-5);
                    a.body["model_version"].as_str().unwrap().to_string()
                })
                .collect::<Vec<_>>()
        }));
    }
    tokio::time::sleep(std::time::Duration::from_millis(150)).await;
    let (status, info) = load(&s, "m", "v2").await;
    assert_eq!(status, 200, "{info}");
    assert_eq!(
        (info["version"].as_str(), info["active"].as_bool()),
        (Some("v2"), Some(true))
    );
    tokio::time::sleep(std::time::Duration::from_millis(150)).await;
    stop.store(true, Ordering::Relaxed);
    let mut total = 0;
    for w in workers {
        let seen = w.await.unwrap();
        total += seen.len();
        // Each worker sees v1 and then only v2: the swap is atomic and never goes back.
        let first_v2 = seen
            .iter()
            .position(|v| v == "m/v2")
            .expect("every worker reached v2");
        assert!(seen[..first_v2].iter().all(|v| v == "m/v1"));
        assert!(seen[first_v2..].iter().all(|v| v == "m/v2"), "{seen:?}");
    }
    assert!(total > 100, "only {total} requests ran");
    assert_eq!(served_version(&s).await, "m/v2");
    let text = reqwest::get(format!("{}/metrics", s.http))
        .await
        .unwrap()
        .text()
        .await
        .unwrap();
    assert!(
        text.contains("cac_model_info{name=\"m\",version=\"v2\""),
        "{text}"
    );
}

#[tokio::test]
async fn bad_checkpoints_are_refused_and_the_old_model_keeps_serving() {
    let s = common::start_server(|_, _| {}).await;
    let models = s.models();
    // Tampered weights: the sha256 no longer matches the manifest.
    let (v2, _, _) = common::write_random_actor(&models, "m", "v2", 12);
    let mut bytes = std::fs::read(v2.join("actor.safetensors")).unwrap();
    let n = bytes.len();
    bytes[n - 3] ^= 0x55;
    std::fs::write(v2.join("actor.safetensors"), bytes).unwrap();
    let (status, err) = load(&s, "m", "v2").await;
    assert_eq!(status, 422, "{err}");
    assert!(
        err["error"].as_str().unwrap().contains("sha256 mismatch"),
        "{err}"
    );
    // A feature schema this build does not produce.
    let (v3, _, _) = common::write_random_actor(&models, "m", "v3", 13);
    let mut manifest: Value =
        serde_json::from_str(&std::fs::read_to_string(v3.join("manifest.json")).unwrap()).unwrap();
    manifest["feature_schema"]["hash"] = json!("0".repeat(64));
    std::fs::write(v3.join("manifest.json"), manifest.to_string()).unwrap();
    let (status, err) = load(&s, "m", "v3").await;
    assert_eq!(status, 422);
    assert!(
        err["error"]
            .as_str()
            .unwrap()
            .contains("feature schema hash"),
        "{err}"
    );
    // Names that try to leave --model-dir, and names that do not exist.
    for (name, version, status, field) in [
        ("..", "latest", 422, Some("name")),
        ("m", "../m/v1", 422, Some("version")),
        ("/etc", "latest", 422, Some("name")),
        ("m", ".hidden", 422, Some("version")),
        ("nope", "latest", 404, None),
        ("m", "v9", 404, None),
    ] {
        let (st, err) = load(&s, name, version).await;
        assert_eq!(st, status, "{name}/{version}: {err}");
        assert_eq!(err["field"].as_str(), field, "{err}");
    }
    assert_eq!(served_version(&s).await, "m/v1", "refusals change nothing");
    let mut grpc = admin_grpc(&s).await;
    let err = grpc
        .load_model(LoadModelRequest {
            name: "m".into(),
            version: "v2".into(),
        })
        .await
        .unwrap_err();
    assert_eq!(err.code(), tonic::Code::FailedPrecondition);
    let err = grpc
        .load_model(LoadModelRequest {
            name: "..".into(),
            version: "latest".into(),
        })
        .await
        .unwrap_err();
    assert_eq!(err.code(), tonic::Code::InvalidArgument);
    assert_eq!(
        grpc.rollback(RollbackRequest {}).await.unwrap_err().code(),
        tonic::Code::FailedPrecondition
    );
    assert_eq!(served_version(&s).await, "m/v1");
}

/// A city 1 degree north of the test city, with another grid too.
fn north_city() -> City {
    let mut city: Value = serde_json::from_str(&common::tiny_city().to_json()).unwrap();
    city["name"] = json!("north");
    city["bbox"]["min_lat"] = json!(23.5);
    city["bbox"]["max_lat"] = json!(23.5 + 6.0 * 0.009);
    City::from_json(&city.to_string()).unwrap()
}

#[tokio::test]
async fn a_model_for_another_city_is_refused_by_default_naming_what_differs() {
    let s = common::start_server(|_, _| {}).await;
    common::write_random_actor_for(&s.models(), "north", "n1", 5, north_city());
    let (status, body) = load(&s, "north", "n1").await;
    assert_eq!(status, 422, "{body}");
    let error = body["error"].as_str().unwrap();
    assert!(
        error.contains("bounding box") && error.contains("--allow-other-city"),
        "{error}"
    );
    let mut grpc = admin_grpc(&s).await;
    let err = grpc
        .load_model(LoadModelRequest {
            name: "north".into(),
            version: "n1".into(),
        })
        .await
        .unwrap_err();
    assert_eq!(err.code(), tonic::Code::FailedPrecondition);
    assert_eq!(served_version(&s).await, "m/v1");
}

#[tokio::test]
async fn a_model_folder_linked_from_outside_the_model_dir_is_refused() {
    let s = common::start_server(|_, _| {}).await;
    let outside = tempfile::tempdir().unwrap();
    common::write_random_actor(outside.path(), "evil", "v1", 9);
    std::os::unix::fs::symlink(outside.path().join("evil"), s.models().join("evil")).unwrap();
    for version in ["v1", "latest"] {
        let (status, body) = load(&s, "evil", version).await;
        assert_eq!(status, 422, "{body}");
        assert!(
            body["error"]
                .as_str()
                .unwrap()
                .contains("outside --model-dir"),
            "{body}"
        );
    }
    assert_eq!(served_version(&s).await, "m/v1");
}

#[tokio::test]
async fn load_latest_rollback_and_a_model_for_another_city() {
    // A server told it serves several cities.
    let s = common::start_server(|_, c| c.allow_other_city = true).await;
    let models = s.models();
    let north = north_city();
    common::write_random_actor_for(&models, "north", "n1", 5, north.clone());
    let mut grpc = admin_grpc(&s).await;
    let info = grpc
        .load_model(LoadModelRequest {
            name: "north".into(),
            version: "latest".into(),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(
        (info.name.as_str(), info.version.as_str(), info.active),
        ("north", "n1", true)
    );
    // Features and masks now use the new model's city: the old city's coordinates are outside it.
    let client = reqwest::Client::new();
    let (lat, lng) = common::center(2, 2);
    let resp = client
        .post(format!("{}/v1/action", s.http))
        .json(&json!({ "lat": lat, "lng": lng, "timestamp": 0 }))
        .send()
        .await
        .unwrap();
    assert_eq!(resp.status(), 422);
    let (lat, lng) = north.cell_center(cac_serve::city::Cell { row: 2, col: 2 });
    let v: Value = client
        .post(format!("{}/v1/action", s.http))
        .json(&json!({ "lat": lat, "lng": lng, "timestamp": 0 }))
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    assert_eq!(
        (v["model_version"].as_str(), v["row"].as_u64()),
        (Some("north/n1"), Some(2))
    );
    let list = grpc
        .list_models(ListModelsRequest {})
        .await
        .unwrap()
        .into_inner();
    let active: Vec<String> = list
        .models
        .iter()
        .filter(|m| m.active)
        .map(|m| format!("{}/{}", m.name, m.version))
        .collect();
    assert_eq!(active, ["north/n1"]);
    assert_eq!(list.models.len(), 2);
    let back = grpc
        .rollback(RollbackRequest {})
        .await
        .unwrap()
        .into_inner();
    assert_eq!((back.name.as_str(), back.version.as_str()), ("m", "v1"));
    assert_eq!(served_version(&s).await, "m/v1");
    // Over HTTP: nothing earlier to roll back to now.
    let resp = auth(client.post(format!(
        "{}/admin/v1/models/rollback",
        s.admin.as_ref().unwrap()
    )))
    .send()
    .await
    .unwrap();
    assert_eq!(resp.status(), 409);
}

#[tokio::test]
async fn the_model_an_admin_loaded_is_served_after_a_restart_and_rollback_survives_it() {
    let shared = tempfile::tempdir().unwrap();
    let models = shared.path().join("models");
    common::write_random_actor(&models, "m", "v1", 11);
    common::write_random_actor(&models, "m", "v2", 12);
    let point = |c: &mut cac_serve::serve::ServeConfig| {
        c.model = models.join("m").join("v1");
        c.model_dir = models.clone();
    };
    let mut s = common::start_server(|_, c| point(c)).await;
    assert_eq!(load(&s, "m", "v2").await.0, 200);
    assert_eq!(served_version(&s).await, "m/v2");
    s.shutdown().await;
    // A restart serves what the admin loaded, not --model ...
    let s = common::start_server(|_, c| point(c)).await;
    assert_eq!(served_version(&s).await, "m/v2");
    // ... and can still roll back to what served before it.
    let resp = auth(reqwest::Client::new().post(format!(
        "{}/admin/v1/models/rollback",
        s.admin.as_ref().unwrap()
    )))
    .send()
    .await
    .unwrap();
    assert_eq!(resp.status(), 200);
    assert_eq!(served_version(&s).await, "m/v1");
}
