//! The HTTP server on an ephemeral loopback port, spoken to with a real HTTP client.
mod common;

use cac_core::testing::assert_close;
use serde_json::{json, Value};

/// The body limit of the original `/v1/action` contract.
const BODY_LIMIT_BYTES: usize = 64 * 1024;

/// Posts each body and checks its status and the `{error, field}` body's field.
async fn expect_errors<'a>(
    client: &reqwest::Client,
    url: &str,
    cases: impl IntoIterator<Item = (Value, u16, &'a str)>,
) {
    for (body, status, field) in cases {
        let resp = client.post(url).json(&body).send().await.unwrap();
        assert_eq!(resp.status().as_u16(), status, "{body}");
        let v: Value = resp.json().await.unwrap();
        assert_eq!(v["field"], field, "{body}: {v}");
        assert!(v["error"].as_str().is_some_and(|e| !e.is_empty()), "{v}");
    }
}

async fn start() -> common::TestServer {
    common::start_server(|_, c| c.body_limit_bytes = BODY_LIMIT_BYTES).await
}

#[tokio::test]
async fn health_ready_and_a_valid_distribution() {
    let s = start().await;
    let base = &s.http;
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
    let ready = client.get(format!("{base}/readyz")).send().await.unwrap();
    assert_eq!(ready.status(), 200);
    let ready: Value = ready.json().await.unwrap();
    assert_eq!(
        (ready["ready"].as_bool(), ready["store"].as_str()),
        (Some(true), Some("sqlite"))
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
    assert!(resp.headers().contains_key("x-request-id"));
    assert_eq!(resp.headers()["content-type"], "application/json");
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
    // Bit-exact by promise: a masked move gets exactly zero mass, not a rounded one.
    assert_eq!(
        (
            south["action"].as_str(),
            south["masked"].as_bool(),
            south["prob"].as_f64()
        ),
        (Some("S"), Some(true), Some(0.0))
    );
    // No traffic imported: every neighbourhood cell is missing.
    assert_eq!(
        (
            v["features"]["missing"].as_u64(),
            v["features"]["source"].as_str()
        ),
        (Some(25), Some("none"))
    );
    let sampled = v["sampled_action"].as_str().unwrap().to_string();
    for _ in 0..3 {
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
        // Bit-exact by promise: the same request through the same code path gives the same answer.
        assert_eq!(
            again["actions"], v["actions"],
            "same state, same distribution"
        );
    }
    // Different seeds eventually draw different actions (the distribution is not one-hot).
    let mut draws = std::collections::HashSet::new();
    for seed in 0..40u64 {
        let b = json!({ "lat": 22.5 + 2.5 * 0.009, "lng": 114.0 + 1.5 * 0.0097, "timestamp": 1467590400, "sample": true, "seed": seed });
        let r: Value = client
            .post(format!("{base}/v1/action"))
            .json(&b)
            .send()
            .await
            .unwrap()
            .json()
            .await
            .unwrap();
        draws.insert(r["sampled_action"].as_str().unwrap().to_string());
    }
    assert!(draws.len() > 1 && !draws.contains("S"), "draws {draws:?}");
}

#[tokio::test]
async fn batch_of_states_and_its_limits() {
    let s = common::start_server(|_, c| c.max_states_per_request = 4).await;
    let client = reqwest::Client::new();
    let state = |row: u32, col: u32| {
        let (lat, lng) = common::center(row, col);
        json!({ "lat": lat, "lng": lng, "timestamp": 1467590400 })
    };
    let resp = client
        .post(format!("{}/v1/actions", s.http))
        .json(&json!({ "states": [state(0, 0), state(3, 4), state(5, 7)] }))
        .send()
        .await
        .unwrap();
    assert_eq!(resp.status(), 200);
    assert_eq!(resp.headers()["content-type"], "application/json");
    let v: Value = resp.json().await.unwrap();
    let ds = v["decisions"].as_array().unwrap();
    assert_eq!(ds.len(), 3);
    assert_eq!(
        (ds[1]["row"].as_u64(), ds[1]["col"].as_u64()),
        (Some(3), Some(4))
    );
    for d in ds {
        let total: f64 = d["actions"]
            .as_array()
            .unwrap()
            .iter()
            .map(|a| a["prob"].as_f64().unwrap())
            .sum();
        assert!((total - 1.0).abs() < 1e-5);
    }
    // Corner (0, 0): SE, S, SW, W, NW leave the grid, NE enters the inaccessible cell (1, 1).
    let masked: Vec<&str> = ds[0]["actions"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|a| a["masked"] == true)
        .map(|a| a["action"].as_str().unwrap())
        .collect();
    assert_eq!(masked, ["NE", "SE", "S", "SW", "W", "NW"]);
    let five =
        json!({ "states": [state(0, 0), state(0, 0), state(0, 0), state(0, 0), state(0, 0)] });
    let resp = client
        .post(format!("{}/v1/actions", s.http))
        .json(&five)
        .send()
        .await
        .unwrap();
    assert_eq!(resp.status(), 413);
    assert_eq!(resp.json::<Value>().await.unwrap()["field"], "states");
    let bad =
        json!({ "states": [state(0, 0), { "lat": 22.5, "lng": 114.0, "timestamp": "noon" }] });
    let resp = client
        .post(format!("{}/v1/actions", s.http))
        .json(&bad)
        .send()
        .await
        .unwrap();
    assert_eq!(resp.status(), 422);
    assert_eq!(
        resp.json::<Value>().await.unwrap()["field"],
        "states[1].timestamp"
    );
    let bad = json!({ "states": [state(0, 0), { "lng": 114.0, "timestamp": 0 }] });
    let resp = client
        .post(format!("{}/v1/actions", s.http))
        .json(&bad)
        .send()
        .await
        .unwrap();
    assert_eq!(resp.status(), 422);
    assert_eq!(
        resp.json::<Value>().await.unwrap()["field"],
        "states[1].lat"
    );
}

#[tokio::test]
async fn bad_input_gets_a_json_error_naming_the_field() {
    let s = start().await;
    let base = &s.http;
    let client = common::ingest_client();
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
        (
            json!({ "lat": 22.52, "lng": 200.0, "timestamp": 0 }),
            422,
            "lng",
        ),
        (json!({ "lng": 114.01, "timestamp": 0 }), 422, "lat"),
        (
            json!({ "lat": "north", "lng": 114.01, "timestamp": 0 }),
            422,
            "lat",
        ),
        (
            json!({ "lat": 22.52, "lng": 114.01, "timestamp": 0, "speed": 3 }),
            422,
            "speed",
        ),
    ];
    expect_errors(&client, &format!("{base}/v1/action"), cases).await;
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
    // Traffic ingest validation.
    let now = chrono::Utc::now().timestamp();
    let cases = [
        (
            json!({ "observations": [{ "row": 6, "col": 0, "event_time": now, "demand": 1.0 }] }),
            422,
            "observations[0].row",
        ),
        (
            json!({ "observations": [{ "row": 0, "col": -1, "event_time": now, "demand": 1.0 }] }),
            422,
            "observations[0].col",
        ),
        (
            json!({ "observations": [{ "row": 0, "col": 0, "event_time": now, "demand": -1.0 }] }),
            422,
            "observations[0].demand",
        ),
        (
            json!({ "observations": [{ "row": 0, "col": 0, "event_time": "soon", "demand": 1.0 }] }),
            422,
            "observations[0].event_time",
        ),
        (
            json!({ "observations": [{ "row": 0, "col": 0, "event_time": now + 86_400, "demand": 1.0 }] }),
            422,
            "observations[0].event_time",
        ),
        (
            json!({ "observations": [{ "row": 0, "col": 0, "event_time": now }] }),
            422,
            "observations[0].demand",
        ),
        (json!({ "observations": [] }), 422, "observations"),
        (
            json!({ "observations": [{ "row": 0, "col": 0, "event_time": now, "wait": 1.0 }] }),
            422,
            "observations[0].wait",
        ),
    ];
    expect_errors(&client, &format!("{base}/v1/traffic"), cases).await;
    // NaN cannot be written in JSON; a huge value overflowing f32 is refused too.
    let body =
        json!({ "observations": [{ "row": 0, "col": 0, "event_time": now, "speed_kmh": 1e300 }] });
    let resp = client
        .post(format!("{base}/v1/traffic"))
        .json(&body)
        .send()
        .await
        .unwrap();
    assert_eq!(resp.status(), 422);
    assert_eq!(
        client
            .get(format!("{base}/v1/action"))
            .send()
            .await
            .unwrap()
            .status(),
        405
    );
    assert_eq!(
        client
            .get(format!("{base}/nope"))
            .send()
            .await
            .unwrap()
            .status(),
        404
    );
}

#[tokio::test]
async fn metrics_and_openapi_describe_the_server() {
    let s = start().await;
    let client = reqwest::Client::new();
    let (lat, lng) = common::center(2, 2);
    let ok = client
        .post(format!("{}/v1/action", s.http))
        .json(&json!({ "lat": lat, "lng": lng, "timestamp": 1467590400 }))
        .send()
        .await
        .unwrap();
    assert_eq!(ok.status(), 200);
    let text = client
        .get(format!("{}/metrics", s.http))
        .send()
        .await
        .unwrap()
        .text()
        .await
        .unwrap();
    for name in [
        "cac_http_requests_total",
        "cac_http_request_duration_seconds_bucket",
        "cac_inference_queue_seconds_bucket",
        "cac_inference_batch_size_bucket",
        "cac_features_missing_total",
        "cac_features_stale_total",
        "cac_model_info",
    ] {
        assert!(text.contains(name), "{name} missing from /metrics:\n{text}");
    }
    assert!(text.contains("route=\"/v1/action\""), "{text}");
    let spec: Value = client
        .get(format!("{}/openapi.json", s.http))
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    let mut documented: Vec<(String, String)> = spec["paths"]
        .as_object()
        .unwrap()
        .iter()
        .flat_map(|(p, item)| {
            item.as_object()
                .unwrap()
                .keys()
                .map(move |m| (m.clone(), p.clone()))
        })
        .collect();
    documented.sort();
    assert_eq!(documented, cac_serve::serve::openapi::served_routes());
    assert!(spec["components"]["schemas"]["Decision"].is_object());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn inline_and_batched_requests_get_the_same_distribution() {
    // Single requests run inline on their worker by default; `inline_states = 0` queues every one. Both
    // take the host forward (a batch of one); what differs is the path around it: queue, batch, reply.
    let inline = start().await;
    let queued = common::start_server(|_, c| c.inline_states = 0).await;
    let client = reqwest::Client::new();
    let probs = |v: &Value| -> Vec<f32> {
        v["actions"]
            .as_array()
            .unwrap()
            .iter()
            .map(|a| a["prob"].as_f64().unwrap() as f32)
            .collect()
    };
    for (row, col) in [(2, 1), (0, 0), (3, 5)] {
        let (lat, lng) = common::center(row, col);
        let body = json!({ "lat": lat, "lng": lng, "timestamp": "2016-07-04T08:00:00+08:00" });
        let mut answers = Vec::new();
        for s in [&inline, &queued] {
            let resp = client
                .post(format!("{}/v1/action", s.http))
                .json(&body)
                .send()
                .await
                .unwrap();
            assert_eq!(resp.status(), 200);
            answers.push(resp.json::<Value>().await.unwrap());
        }
        assert_close(
            &probs(&answers[0]),
            &probs(&answers[1]),
            &format!("cell ({row}, {col}): inline vs queued"),
        );
        assert_eq!(answers[0]["model_version"], answers[1]["model_version"]);
    }
}

/// `--fleet-aware`: a vehicle's distribution is discounted by the cells the fleet's other vehicles were just
/// sent to (`cac_core::crowding`); alone, or without a vehicle id, it is the model's own.
#[tokio::test]
async fn fleet_aware_serving_steers_a_second_vehicle_off_the_first_one_s_move() {
    let s = common::start_server(|_, c| c.fleet_aware = true).await;
    let url = format!("{}/v1/action", s.http);
    let ask = |vehicle: Option<&str>| {
        let mut body = json!({ "lat": 22.5 + 2.5 * 0.009, "lng": 114.0 + 3.5 * 0.0097,
            "timestamp": "2016-07-04T08:00:00+08:00" });
        if let Some(v) = vehicle {
            body["vehicle_id"] = json!(v);
        }
        let url = url.clone();
        async move {
            let v = common::post_json(&url, &body).await;
            v["actions"]
                .as_array()
                .unwrap()
                .iter()
                .map(|a| a["prob"].as_f64().unwrap() as f32)
                .collect::<Vec<f32>>()
        }
    };
    let anonymous = ask(None).await;
    let first = ask(Some("taxi-1")).await;
    // Bit-exact by promise: with nobody else around the row is returned as the model gave it.
    assert_eq!(first, anonymous);
    // taxi-1 was told its most likely move (no draw asked for): taxi-2, in the same cell, finds that
    // move's weight shared (`crowding::share` of one claim) against every other move that enters a cell
    // nobody claimed.
    let told = (0..10)
        .max_by(|&a, &b| first[a].total_cmp(&first[b]))
        .unwrap();
    let second = ask(Some("taxi-2")).await;
    let stay = 8;
    assert_ne!(told, stay, "the untrained tiny model's favourite is a move");
    let ratio = |p: &[f32]| p[told] / p[stay];
    let shared = cac_serve::crowding::share(1);
    assert_close(&[ratio(&second)], &[ratio(&first) * shared], "shared");
    // Anonymous requests are neither discounted by the fleet's claims nor counted in them.
    assert_eq!(ask(None).await, anonymous);
}

/// The forward memo answers a repeated state (the vehicles of one cell in one slot) without the pass, with
/// the distribution the pass gives: a server without it, serving the same checkpoint, answers every cell the
/// same, bit for bit, and after a swap the new model is not answered from the old one's entries.
#[tokio::test]
async fn a_repeated_state_is_answered_from_the_memo_as_the_pass_answers_it() {
    let with = start().await;
    let without = common::start_server(|_, c| c.forward_memo_entries = 0).await;
    // The same bytes on both (tests running beside this one share libtorch's generator).
    let (with, without) = (&with, &without);
    let serve_on_both = |version: &'static str, seed: i64| async move {
        common::write_random_actor(&with.models(), "m", version, seed);
        let from = with.models().join("m").join(version);
        common::copy_tree(&from, &without.models().join("m").join(version));
        let load = json!({ "name": "m", "version": version });
        for s in [with, without] {
            assert_eq!(
                common::admin_post(s, "/admin/v1/models/load", &load).await,
                200
            );
        }
    };
    let probs = |base: String, row: u32, col: u32| async move {
        let (lat, lng) = common::center(row, col);
        let body = json!({ "lat": lat, "lng": lng, "timestamp": "2016-07-04T08:00:00+08:00" });
        let d = common::post_json(&format!("{base}/v1/action"), &body).await;
        let actions = d["actions"].as_array().unwrap().iter();
        actions
            .map(|a| a["prob"].as_f64().unwrap())
            .collect::<Vec<_>>()
    };
    let hits = || {
        common::metric_sum(
            &with.http,
            "cac_inference_forward_memo_total{result=\"hit\"}",
        )
    };
    serve_on_both("v2", 98).await;
    let before = hits().await;
    let mut v2 = Vec::new();
    for (row, col) in [(2, 1), (4, 5), (0, 7)] {
        let first = probs(with.http.clone(), row, col).await;
        assert_eq!(probs(with.http.clone(), row, col).await, first);
        assert_eq!(
            probs(without.http.clone(), row, col).await,
            first,
            "cell ({row}, {col})"
        );
        v2.push(first);
    }
    assert!(hits().await >= before + 3.0, "every repeat is a hit");
    serve_on_both("v3", 99).await;
    let (a, b) = (
        probs(with.http.clone(), 2, 1).await,
        probs(without.http.clone(), 2, 1).await,
    );
    assert_eq!(a, b, "the new model's own answer");
    assert_ne!(a, v2[0], "not the old model's entry");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_request_read_past_its_deadline_is_refused_at_once_and_one_in_time_is_answered() {
    let s = common::start_server(|_, _| {}).await;
    let client = reqwest::Client::new();
    let body =
        json!({ "lat": 22.5 + 2.5 * 0.009, "lng": 114.0 + 1.5 * 0.0097, "timestamp": 1467590400 });
    let now_ms = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap()
        .as_millis() as u64;
    let send = |path: &'static str, deadline: String| {
        let payload = if path == "/v1/actions" {
            json!({ "states": [body.clone()] })
        } else {
            body.clone()
        };
        client
            .post(format!("{}{path}", s.http))
            .header("x-request-deadline", deadline)
            .json(&payload)
            .send()
    };
    for path in ["/v1/action", "/v1/actions"] {
        let late = send(path, (now_ms - 5).to_string()).await.unwrap();
        assert_eq!(late.status(), 429, "{path}");
        assert_eq!(late.headers()["retry-after"], "1");
        let why: Value = late.json().await.unwrap();
        assert_eq!(why["field"], "x-request-deadline", "{why}");
        assert!(
            why["error"].as_str().unwrap().contains("deadline passed"),
            "{why}"
        );
        let in_time = send(path, (now_ms + 60_000).to_string()).await.unwrap();
        assert_eq!(in_time.status(), 200, "{path}");
        let bad = send(path, "soon".into()).await.unwrap();
        assert_eq!(bad.status(), 400, "{path}");
    }
    assert_eq!(
        common::metric_sum(&s.http, "cac_requests_rejected_total{reason=\"deadline\"}").await,
        2.0
    );
}
