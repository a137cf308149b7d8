//! The HTTP server on an ephemeral loopback port, spoken to with a real HTTP client.
mod common;

use std::sync::Arc;

use cac_serve::policy::Policy;
use cac_serve::serve::core::PolicyCore;
use cac_serve::serve::inference::{BatchConfig, InferenceHandle};
use cac_serve::serve::snapshot::TrafficSnapshot;
use serde_json::{json, Value};

async fn start() -> (String, tempfile::TempDir) {
    let dir = tempfile::tempdir().unwrap();
    let (path, _, _) = common::write_random_actor(dir.path(), "m", "v1", 11);
    let policy = Policy::load(&path, tch::Device::Cpu).unwrap();
    let city = policy.manifest.city.clone();
    let inference = InferenceHandle::start(policy, BatchConfig::default());
    let core = Arc::new(PolicyCore {
        city,
        traffic: Arc::new(TrafficSnapshot::empty()),
        inference,
    });
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    tokio::spawn(async move {
        axum::serve(listener, cac_serve::serve::http::router(core))
            .await
            .unwrap()
    });
    (format!("http://{addr}"), dir)
}

#[tokio::test]
async fn health_ready_and_a_valid_distribution() {
    let (base, _dir) = start().await;
    let client = reqwest::Client::new();
    assert_eq!(
        client
            .get(format!("{base}/healthz"))
            .send()
            .await
            .unwrap()
            .status(),
        200
    );
    assert_eq!(
        client
            .get(format!("{base}/readyz"))
            .send()
            .await
            .unwrap()
            .status(),
        200
    );
    // Row 2, col 1 of the tiny city: its SW neighbour (row 1, col 0) is fine, its S neighbour (1, 1) is blocked.
    let body = json!({ "lat": 22.5 + 2.5 * 0.009, "lng": 114.0 + 1.5 * 0.0097, "timestamp": "2016-07-04T08:00:00+08:00", "sample": true, "seed": 42 });
    let resp = client
        .post(format!("{base}/v1/action"))
        .json(&body)
        .send()
        .await
        .unwrap();
    assert_eq!(resp.status(), 200);
    let v: Value = resp.json().await.unwrap();
    assert_eq!(v["model_version"], "m/v1");
    assert_eq!(
        (
            v["row"].as_u64(),
            v["col"].as_u64(),
            v["slot"].as_u64(),
            v["day"].as_u64()
        ),
        (Some(2), Some(1), Some(96), Some(0))
    );
    let actions = v["actions"].as_array().unwrap();
    assert_eq!(actions.len(), 10);
    let total: f64 = actions.iter().map(|a| a["prob"].as_f64().unwrap()).sum();
    assert!((total - 1.0).abs() < 1e-5, "probabilities sum to {total}");
    let south = &actions[4];
    assert_eq!(
        (
            south["action"].as_str(),
            south["masked"].as_bool(),
            south["prob"].as_f64()
        ),
        (Some("S"), Some(true), Some(0.0))
    );
    let sampled = v["sampled_action"].as_str().unwrap().to_string();
    let again: Value = client
        .post(format!("{base}/v1/action"))
        .json(&body)
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    assert_eq!(
        again["sampled_action"].as_str(),
        Some(sampled.as_str()),
        "same seed, same draw"
    );
}

#[tokio::test]
async fn bad_input_gets_a_json_error_naming_the_field() {
    let (base, _dir) = start().await;
    let client = reqwest::Client::new();
    let cases = [
        (
            json!({ "lat": 22.52, "lng": 114.01, "timestamp": "yesterday" }),
            422,
            "timestamp",
        ),
        (
            json!({ "lat": 10.0, "lng": 114.01, "timestamp": 0 }),
            422,
            "lat",
        ),
        (json!({ "lng": 114.01, "timestamp": 0 }), 422, "lat"),
        (
            json!({ "lat": 22.52, "lng": 114.01, "timestamp": 0, "speed": 3 }),
            422,
            "speed",
        ),
    ];
    for (body, status, field) in cases {
        let resp = client
            .post(format!("{base}/v1/action"))
            .json(&body)
            .send()
            .await
            .unwrap();
        assert_eq!(resp.status().as_u16(), status, "{body}");
        let v: Value = resp.json().await.unwrap();
        assert_eq!(v["field"], field, "{body}: {v}");
        assert!(v["error"].as_str().is_some_and(|e| !e.is_empty()));
    }
    let resp = client
        .post(format!("{base}/v1/action"))
        .header("content-type", "application/json")
        .body("{not json")
        .send()
        .await
        .unwrap();
    assert_eq!(resp.status(), 400);
    let resp = client
        .post(format!("{base}/v1/action"))
        .body("{}")
        .send()
        .await
        .unwrap();
    assert_eq!(resp.status(), 415);
    let big = format!(
        "{{\"lat\": 22.5, \"lng\": 114.0, \"timestamp\": 0, \"vehicle_id\": \"{}\"}}",
        "x".repeat(100_000)
    );
    let resp = client
        .post(format!("{base}/v1/action"))
        .header("content-type", "application/json")
        .body(big)
        .send()
        .await
        .unwrap();
    assert_eq!(resp.status(), 413);
}
