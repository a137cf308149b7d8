//! Chaos: the server under hostile input and faults, each on the default configuration unless a test says
//! otherwise, spoken to with real HTTP and gRPC clients over loopback. Every test is bounded in requests and
//! time. What each shows: the server keeps answering, every 200 carries a valid distribution (finite, sums
//! to 1, zero on masked moves, a sampled move never masked), and what it acknowledged is not lost.
//!
//! Covered here: poisoned traffic (through the API and written around it), an ingestion flood, slow
//! sockets, overload, a panicking forward pass, a store that breaks mid-run, one that is down at start, and a
//! PostgreSQL outage and recovery.
mod common;

use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

use cac_serve::action::{Action, NUM_ACTIONS};
use cac_serve::city::Cell;
use cac_serve::proto::policy_service_client::PolicyServiceClient;
use cac_serve::proto::ActionRequest;
use cac_serve::serve::serving::core::action_mask;
use cac_serve::serve::store::{LiveRow, Store};
use proptest::prelude::*;
use proptest::strategy::ValueTree;
use serde_json::{json, Value};
use tokio::io::{AsyncReadExt, AsyncWriteExt};

/// The invariants of one served distribution at `cell`: `probs` in action order, `sampled` the drawn move.
fn check_distribution(cell: Cell, probs: &[f32], sampled: Option<usize>, what: &str) {
    let city = common::tiny_city();
    let (allowed, _) = action_mask(&city, cell);
    assert_eq!(probs.len(), NUM_ACTIONS, "{what}");
    assert!(
        probs.iter().all(|p| p.is_finite() && *p >= 0.0),
        "{what}: {probs:?}"
    );
    let sum: f32 = probs.iter().sum();
    assert!((sum - 1.0).abs() < 1e-4, "{what}: sums to {sum}: {probs:?}");
    for a in Action::ALL {
        if !allowed[a.index()] {
            // Bit-exact by promise: a masked move gets exactly zero mass, not a rounded one.
            assert_eq!(
                probs[a.index()],
                0.0,
                "{what}: masked {} has mass",
                a.name()
            );
        }
    }
    if let Some(s) = sampled {
        assert!(
            allowed[s] && probs[s] > 0.0,
            "{what}: sampled a masked move {s}"
        );
    }
}

/// A decision's JSON as (probabilities, sampled index).
fn parse_http(v: &Value) -> (Vec<f32>, Option<usize>) {
    let probs = v["actions"]
        .as_array()
        .unwrap_or_else(|| panic!("no actions: {v}"))
        .iter()
        .map(|a| a["prob"].as_f64().unwrap_or(f64::NAN) as f32)
        .collect();
    let sampled = v["sampled_action"]
        .as_str()
        .map(|n| Action::ALL.iter().position(|a| a.name() == n).unwrap());
    (probs, sampled)
}

fn hostile_value() -> impl Strategy<Value = Option<f32>> {
    prop_oneof![
        Just(None),
        Just(Some(f32::MAX)),
        Just(Some(3e38)),
        Just(Some(f32::INFINITY)),
        Just(Some(-f32::MAX)),
        Just(Some(f32::MIN_POSITIVE)),
        Just(Some(0.0)),
        (0.0..100.0f32).prop_map(Some),
        (1e20..1e38f32).prop_map(Some),
    ]
}

/// Traffic rows written straight into the store (around the server's validation) for the slot of `now`.
fn hostile_rows(now_ms: i64) -> impl Strategy<Value = Vec<LiveRow>> {
    let city = common::tiny_city();
    let t = city.time_slot(chrono::DateTime::from_timestamp_millis(now_ms).unwrap());
    let row = (
        0..city.rows,
        0..city.cols,
        prop::array::uniform4(hostile_value()),
    );
    prop::collection::vec(row, 1..40).prop_map(move |rows| {
        rows.into_iter()
            .map(|(row, col, values)| LiveRow {
                row,
                col,
                slot: t.slot,
                day: t.day,
                event_time_ms: now_ms,
                values,
            })
            .collect()
    })
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn poisoned_traffic_never_yields_an_invalid_distribution_on_either_transport() {
    let s = common::start_server(|_, _| {}).await;
    let client = common::ingest_client();
    let now = chrono::Utc::now();
    // Through the API: a demand of 3e38 is refused, naming the field.
    let resp = client
        .post(format!("{}/v1/traffic", s.http))
        .json(&json!({ "observations": [{ "row": 2, "col": 3, "event_time": now.timestamp(), "demand": 3e38 }] }))
        .send()
        .await
        .unwrap();
    assert_eq!(resp.status(), 422);
    assert_eq!(
        resp.json::<Value>().await.unwrap()["field"],
        "observations[0].demand"
    );

    // Around the API: random hostile rows in the store, then random states on both transports.
    let store = Store::connect(&s.db_url).await.unwrap();
    let mut grpc = PolicyServiceClient::connect(s.grpc.clone()).await.unwrap();
    let mut runner = proptest::test_runner::TestRunner::deterministic();
    let city = common::tiny_city();
    for round in 0..6 {
        let rows = hostile_rows(now.timestamp_millis())
            .new_tree(&mut runner)
            .unwrap()
            .current();
        store.upsert_live(&rows).await.unwrap();
        s.core().traffic().refresh().await.unwrap();
        for i in 0..24 {
            let cell = Cell {
                row: (round * 7 + i * 3) as u32 % city.rows,
                col: (round * 5 + i) as u32 % city.cols,
            };
            let (lat, lng) = common::center(cell.row, cell.col);
            let what = format!("round {round} state {i} {cell:?}");
            let body = json!({ "lat": lat, "lng": lng, "timestamp": now.timestamp(), "sample": true, "seed": i });
            let v = common::post_json(&format!("{}/v1/action", s.http), &body).await;
            let (probs, sampled) = parse_http(&v);
            check_distribution(cell, &probs, sampled, &format!("HTTP {what}"));
            let r = grpc
                .get_action(ActionRequest {
                    lat,
                    lng,
                    unix_seconds: now.timestamp(),
                    sample: true,
                    seed: Some(i as u64),
                    ..Default::default()
                })
                .await
                .unwrap()
                .into_inner();
            let probs: Vec<f32> = r.actions.iter().map(|a| a.prob).collect();
            check_distribution(
                cell,
                &probs,
                r.sampled_action.map(|a| a as usize),
                &format!("gRPC {what}"),
            );
        }
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_ingestion_flood_expires_from_the_store_and_the_snapshot() {
    // A 1 s live age: rows are kept for 2 s, then deleted.
    let s = common::start_server(|_, c| {
        c.max_live_age_secs = 1;
        c.ingest_rate = 1_000_000;
    })
    .await;
    let client = common::ingest_client();
    let city = common::tiny_city();
    let mut acknowledged = 0;
    for batch in 0..20 {
        let now = chrono::Utc::now().timestamp();
        let observations: Vec<Value> = (0..500)
            .map(|i| {
                let cell = (batch * 500 + i) % city.num_cells() as usize;
                json!({ "row": cell / city.cols as usize, "col": cell % city.cols as usize,
                        "event_time": now - (i % 2) as i64, "demand": 1.0 + i as f64 })
            })
            .collect();
        let v: Value = client
            .post(format!("{}/v1/traffic", s.http))
            .json(&json!({ "observations": observations }))
            .send()
            .await
            .unwrap()
            .json()
            .await
            .unwrap();
        acknowledged += ["accepted", "ignored_older", "ignored_expired"]
            .iter()
            .map(|k| v[k].as_u64().unwrap())
            .sum::<u64>();
    }
    assert_eq!(acknowledged, 10_000);
    let store = Store::connect(&s.db_url).await.unwrap();
    assert!(store.count_live().await.unwrap() > 0);
    assert!(s.core().traffic().snapshot().live_len() > 0);
    // Past the retention both are empty again: memory and refresh time stay bounded.
    let emptied = common::eventually(|| async {
        let store_rows = store.count_live().await.unwrap();
        let snapshot_rows = s.core().traffic().snapshot().live_len();
        (store_rows == 0 && snapshot_rows == 0).then_some(())
    });
    tokio::time::sleep(Duration::from_secs(2)).await;
    emptied.await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn slow_sockets_are_cut_off_and_do_not_block_others() {
    let s = common::start_server(|_, c| c.header_timeout_secs = 1).await;
    let addr = s.handle().http_addr;
    let mut slow = Vec::new();
    for _ in 0..32 {
        let mut sock = tokio::net::TcpStream::connect(addr).await.unwrap();
        // Half a request line, and then nothing: slowloris.
        sock.write_all(b"POST /v1/action HTTP/1.1\r\nHost: x\r\n")
            .await
            .unwrap();
        slow.push(sock);
    }
    let health = reqwest::get(format!("{}/healthz", s.http)).await.unwrap();
    assert_eq!(health.status(), 200);
    // Every slow socket is closed by the server within the header timeout (plus slack).
    let started = Instant::now();
    for mut sock in slow {
        let mut buf = [0u8; 512];
        let closed = tokio::time::timeout(Duration::from_secs(5), async {
            loop {
                match sock.read(&mut buf).await {
                    Ok(0) | Err(_) => return,
                    Ok(_) => {} // a 408 reply may come first
                }
            }
        })
        .await;
        assert!(closed.is_ok(), "a slow socket was still open after 5 s");
    }
    assert!(started.elapsed() < Duration::from_secs(5));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn overload_on_the_default_path_is_refused_fast_and_admitted_requests_are_answered() {
    // The default (inline) path; a slow model holds each request for 500 ms; room for 4 states in flight.
    let s = common::start_server(|_, c| {
        c.max_in_flight_states = 4;
        c.max_states_per_request = 4;
    })
    .await;
    s.core()
        .models()
        .inference()
        .faults()
        .delay_us
        .store(500_000, Ordering::Relaxed);
    let client = reqwest::Client::new();
    let (lat, lng) = common::center(2, 3);
    let mut tasks = Vec::new();
    for _ in 0..16 {
        let (client, url) = (client.clone(), format!("{}/v1/action", s.http));
        tasks.push(tokio::spawn(async move {
            let started = Instant::now();
            let resp = client
                .post(url)
                .json(&json!({ "lat": lat, "lng": lng, "timestamp": 1_467_590_400 }))
                .send()
                .await
                .unwrap();
            (
                resp.status().as_u16(),
                started.elapsed(),
                resp.headers().contains_key("retry-after"),
            )
        }));
    }
    let mut ok = 0;
    let mut refused = 0;
    for t in tasks {
        let (status, took, retry_after) = t.await.unwrap();
        match status {
            200 => ok += 1,
            429 => {
                refused += 1;
                assert!(retry_after);
                // Refused at admission, not after waiting behind the admitted ones.
                assert!(took < Duration::from_millis(500), "a 429 took {took:?}");
            }
            other => panic!("status {other}"),
        }
    }
    assert!(ok >= 4 && refused >= 1, "{ok} answered, {refused} refused");
    assert_eq!(ok + refused, 16);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_panicking_forward_pass_answers_503_and_the_server_keeps_serving() {
    let s = common::start_server(|_, _| {}).await;
    let faults = s.core().models().inference().faults().clone();
    let client = reqwest::Client::new();
    let (lat, lng) = common::center(2, 3);
    let one = json!({ "lat": lat, "lng": lng, "timestamp": 1_467_590_400 });
    // 12 states: more than --inline-states (8), so they go to the inference thread.
    let many = json!({ "states": vec![one.clone(); 12] });
    for (path, body) in [("/v1/action", &one), ("/v1/actions", &many)] {
        faults.panic_next.store(true, Ordering::Release);
        let url = format!("{}{path}", s.http);
        let resp = client.post(&url).json(body).send().await.unwrap();
        assert_eq!(resp.status(), 503, "{path}");
        let resp = client.post(&url).json(body).send().await.unwrap();
        assert_eq!(resp.status(), 200, "{path} after the panic");
    }
    let ready = reqwest::get(format!("{}/readyz", s.http)).await.unwrap();
    assert_eq!(ready.status(), 200);
    let metrics = reqwest::get(format!("{}/metrics", s.http))
        .await
        .unwrap()
        .text()
        .await
        .unwrap();
    assert!(
        metrics.contains("cac_inference_panics_total{path=\"inline\"}"),
        "{metrics}"
    );
    assert!(
        metrics.contains("cac_inference_panics_total{path=\"thread\"}"),
        "{metrics}"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_store_that_breaks_mid_run_leaves_the_server_degraded_but_serving() {
    let s = common::start_server(|_, _| {}).await;
    let ready: Value = reqwest::get(format!("{}/readyz", s.http))
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    assert_eq!(ready["status"], "ready");
    // Break the store under the open pool: its live table goes away, so every refresh fails. (Junk
    // written over the file is not reliable: open connections keep reading the pages of their WAL.)
    let store = Store::connect(&s.db_url).await.unwrap();
    let Store::Sqlite(pool) = &store else {
        panic!("the test server runs on SQLite")
    };
    sqlx::query("DROP TABLE traffic_live")
        .execute(pool)
        .await
        .unwrap();
    store.close().await;
    let degraded = common::eventually(|| async {
        let r = reqwest::get(format!("{}/readyz", s.http)).await.unwrap();
        let status = r.status();
        let v: Value = r.json().await.unwrap();
        (v["status"] == "degraded").then_some((status, v))
    })
    .await;
    assert_eq!(
        degraded.0, 200,
        "a degraded server stays in rotation: {}",
        degraded.1
    );
    assert!(degraded.1["store_error"].is_string());
    // gRPC health says the same: still SERVING.
    let channel = tonic::transport::Endpoint::from_shared(s.grpc.clone())
        .unwrap()
        .connect()
        .await
        .unwrap();
    let mut health = tonic_health::pb::health_client::HealthClient::new(channel);
    let h = health
        .check(tonic_health::pb::HealthCheckRequest {
            service: String::new(),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(
        h.status,
        tonic_health::pb::health_check_response::ServingStatus::Serving as i32
    );
    // Requests are still answered from the last snapshot.
    let (lat, lng) = common::center(2, 3);
    let body = json!({ "lat": lat, "lng": lng, "timestamp": 1_467_590_400 });
    let v = common::post_json(&format!("{}/v1/action", s.http), &body).await;
    let (probs, _) = parse_http(&v);
    check_distribution(Cell { row: 2, col: 3 }, &probs, None, "degraded");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn shutdown_drains_reporting_not_ready_while_still_answering() {
    let mut s = common::start_server(|_, c| c.shutdown_drain_secs = 2).await;
    let http = s.http.clone();
    let handle = s.handle.take().unwrap();
    let stopping = tokio::spawn(handle.shutdown());
    let ready = common::eventually(|| async {
        let r = reqwest::get(format!("{http}/readyz")).await.ok()?;
        (r.status() == 503).then_some(())
    });
    ready.await;
    let (lat, lng) = common::center(2, 3);
    let resp = reqwest::Client::new()
        .post(format!("{http}/v1/action"))
        .json(&json!({ "lat": lat, "lng": lng, "timestamp": 1_467_590_400 }))
        .send()
        .await
        .unwrap();
    assert_eq!(resp.status(), 200, "requests are answered during the drain");
    stopping.await.unwrap().unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn ingestion_needs_its_own_token_and_is_off_without_one() {
    let s = common::start_server(|_, _| {}).await;
    let now = chrono::Utc::now().timestamp();
    let body =
        json!({ "observations": [{ "row": 1, "col": 1, "event_time": now, "demand": 2.0 }] });
    let url = format!("{}/v1/traffic", s.http);
    let plain = reqwest::Client::new();
    for auth in [
        None,
        Some("Bearer wrong-token-0123456789"),
        Some(format!("Bearer {}", common::ADMIN_TOKEN).as_str()),
    ] {
        let mut req = plain.post(&url).json(&body);
        if let Some(a) = auth {
            req = req.header("authorization", a);
        }
        let resp = req.send().await.unwrap();
        assert_eq!(resp.status(), 401, "{auth:?}");
        assert_eq!(resp.headers()["www-authenticate"], "Bearer");
    }
    // Malformed bodies are refused for want of a token before they are parsed.
    let resp = plain
        .post(&url)
        .header("content-type", "application/json")
        .body("{")
        .send()
        .await
        .unwrap();
    assert_eq!(resp.status(), 401);
    let ok = plain
        .post(&url)
        .header(
            "authorization",
            format!("bearer   {}  ", common::INGEST_TOKEN),
        )
        .json(&body)
        .send()
        .await
        .unwrap();
    assert_eq!(ok.status(), 200);
    let mut grpc = PolicyServiceClient::connect(s.grpc.clone()).await.unwrap();
    let req = cac_serve::proto::IngestTrafficRequest {
        observations: vec![cac_serve::proto::TrafficObservation {
            row: 1,
            col: 1,
            event_unix_seconds: now,
            demand: Some(2.0),
            ..Default::default()
        }],
        events: vec![],
    };
    let err = grpc.ingest_traffic(req.clone()).await.unwrap_err();
    assert_eq!(err.code(), tonic::Code::Unauthenticated);
    assert!(grpc
        .ingest_traffic(common::with_ingest_token(req.clone()))
        .await
        .is_ok());

    let off = common::start_server(|_, c| c.ingest_token = None).await;
    let resp = common::ingest_client()
        .post(format!("{}/v1/traffic", off.http))
        .json(&body)
        .send()
        .await
        .unwrap();
    assert_eq!(resp.status(), 403);
    let mut grpc = PolicyServiceClient::connect(off.grpc.clone())
        .await
        .unwrap();
    let err = grpc
        .ingest_traffic(common::with_ingest_token(req))
        .await
        .unwrap_err();
    assert_eq!(err.code(), tonic::Code::PermissionDenied);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_ingest_rate_past_the_limit_is_refused_with_429() {
    let s = common::start_server(|_, c| {
        c.ingest_rate = 1;
        c.max_observations_per_request = 5;
    })
    .await;
    let now = chrono::Utc::now().timestamp();
    let obs: Vec<Value> = (0..5)
        .map(|i| json!({ "row": 1, "col": i, "event_time": now, "demand": 1.0 }))
        .collect();
    let body = json!({ "observations": obs });
    let client = common::ingest_client();
    let url = format!("{}/v1/traffic", s.http);
    assert_eq!(
        client.post(&url).json(&body).send().await.unwrap().status(),
        200
    );
    let resp = client.post(&url).json(&body).send().await.unwrap();
    assert_eq!(resp.status(), 429);
    assert_eq!(resp.headers()["retry-after"], "1");
}

/// A store down at start: the server starts degraded on the snapshot it kept on disk, profile, live
/// observations and schema v3's live events alike, and answers with the features it had.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_store_down_at_start_starts_degraded_from_the_snapshot_kept_on_disk() {
    use cac_serve::serve::serving::core::StateQuery;
    let kept = tempfile::tempdir().unwrap();
    let snapshot = kept.path().join("traffic-snapshot.json");
    let wall = chrono::Utc::now();
    let now = wall.timestamp();
    let (lat, lng) = common::center(2, 3);
    let action = json!({ "lat": lat, "lng": lng, "timestamp": now });
    let file = snapshot.clone();
    let mut s = common::start_server(move |dir, c| {
        let m = dir.join("models").join("m3");
        let city = common::tiny_city();
        cac_serve::policy::write_initialised_for(
            &m,
            "v3",
            city,
            5,
            cac_serve::features::Schema::V3,
        )
        .unwrap();
        c.model = m;
        c.snapshot_file = Some(file);
    })
    .await;
    let ingest = |body: Value| {
        let url = format!("{}/v1/traffic", s.http);
        async move {
            let resp = common::ingest_client()
                .post(url)
                .json(&body)
                .send()
                .await
                .unwrap();
            assert_eq!(resp.status(), 200, "{}", resp.text().await.unwrap());
        }
    };
    ingest(json!({ "observations": [{ "row": 2, "col": 3, "event_time": now, "demand": 4.0 }] }))
        .await;
    // Half an hour of events around the state's cell: pickups and drop-offs, and vacant vehicles.
    let events: Vec<Value> = (1..=30)
        .map(|m| {
            let kind = ["pickup", "dropoff", "vacant"][m % 3];
            let at = (wall - chrono::Duration::minutes(m as i64)).to_rfc3339();
            json!({ "kind": kind, "row": 2, "col": 2 + (m % 3) as u32, "event_time": at,
                    "vehicle_id": format!("car-{}", m % 4) })
        })
        .collect();
    ingest(json!({ "events": events })).await;
    let query = StateQuery::unsampled(lat, lng, wall);
    let live_planes = 8 * cac_serve::features::PLANE..cac_serve::features::Schema::V3.len();
    let features_before = common::eventually(|| async {
        let (f, _) = s.core().raw_features(&query).unwrap();
        let live = f[live_planes.clone()].iter().any(|&v| v > 0.0);
        (live && s.core().traffic().snapshot().live_len() > 0).then_some(f)
    })
    .await;
    let before = common::post_json(&format!("{}/v1/action", s.http), &action).await;
    let models = s.models();
    s.shutdown().await;
    assert!(
        snapshot.is_file(),
        "shutdown keeps the last snapshot on disk"
    );

    // The store cannot be opened now (its folder would have to be made under a plain file): the server
    // starts degraded from the file.
    std::fs::write(kept.path().join("blocker"), b"not a folder").unwrap();
    let unreachable = format!("sqlite://{}/blocker/t.sqlite", kept.path().display());
    let mut cfg = cac_serve::serve::ServeConfig::ephemeral(models.join("m3"), unreachable);
    cfg.snapshot_file = Some(snapshot.clone());
    cfg.device = "cpu".into();
    let handle = cac_serve::serve::Server::start(cfg)
        .await
        .expect("starts degraded");
    let http = format!("http://{}", handle.http_addr);
    let r = reqwest::get(format!("{http}/readyz")).await.unwrap();
    assert_eq!(r.status(), 200);
    let ready: Value = r.json().await.unwrap();
    assert_eq!(ready["status"], "degraded", "{ready}");
    // The same features, live windows included, hence the same distribution, as before the restart.
    // Bit-exact by promise: the same inputs through the same code path on the same machine.
    let (features_after, _) = handle.core.raw_features(&query).unwrap();
    assert_eq!(
        features_after[live_planes.clone()],
        features_before[live_planes]
    );
    assert_eq!(features_after, features_before);
    let after = common::post_json(&format!("{http}/v1/action"), &action).await;
    assert_eq!(after["features"], before["features"]);
    assert_eq!(after["actions"], before["actions"]);
    handle.shutdown().await.unwrap();
}

/// PostgreSQL going away mid-run (every connection closed, new ones refused, as a stopped server or a
/// partition would) and coming back: degraded and serving while it is away, ingestion refused with 503 and
/// nothing claimed as stored, then ready again and ingestion landing once it is back. Runs when
/// `CAC_TEST_POSTGRES_URL` is set (`scripts/test.sh` starts a throw-away server).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_postgres_outage_degrades_then_recovers() {
    let Ok(url) = std::env::var("CAC_TEST_POSTGRES_URL") else {
        eprintln!("note: CAC_TEST_POSTGRES_URL is not set; skipping the PostgreSQL outage test");
        return;
    };
    let mut via_proxy = reqwest::Url::parse(&url).unwrap();
    let target = tokio::net::lookup_host(format!(
        "{}:{}",
        via_proxy.host_str().unwrap(),
        via_proxy.port().unwrap_or(5432)
    ))
    .await
    .unwrap()
    .next()
    .unwrap();
    let proxy = common::proxy::CutProxy::start(target).await;
    via_proxy.set_port(Some(proxy.addr.port())).unwrap();
    let u = via_proxy.to_string();
    let s = common::start_server(move |_, c| {
        c.database_url = Some(u);
        c.no_snapshot_file = true;
    })
    .await;
    let readyz = format!("{}/readyz", s.http);
    let status = || common::get_json(&readyz);
    assert_eq!(status().await["status"], "ready");
    let ingest = |demand: f64| {
        let now = chrono::Utc::now().timestamp();
        reqwest::Client::new()
            .post(format!("{}/v1/traffic", s.http))
            .bearer_auth(common::INGEST_TOKEN)
            .json(&json!({ "observations": [
                { "row": 3, "col": 4, "event_time": now, "demand": demand }
            ] }))
            .send()
    };
    let (lat, lng) = common::center(3, 4);
    let body = json!({ "lat": lat, "lng": lng, "timestamp": chrono::Utc::now().timestamp() });

    proxy.cut();
    let degraded = common::eventually(|| async {
        let v = status().await;
        (v["status"] == "degraded").then_some(v)
    })
    .await;
    assert!(degraded["store_error"].is_string(), "{degraded}");
    for _ in 0..20 {
        let v = common::post_json(&format!("{}/v1/action", s.http), &body).await;
        let (probs, _) = parse_http(&v);
        check_distribution(Cell { row: 3, col: 4 }, &probs, None, "postgres away");
    }
    let refused = ingest(2.0).await.unwrap();
    assert_eq!(refused.status(), 503, "{:?}", refused.text().await);

    proxy.restore();
    common::eventually(|| async { (status().await["status"] == "ready").then_some(()) }).await;
    let landed = common::eventually(|| async {
        let r = ingest(3.0).await.unwrap();
        (r.status() == 200).then_some(r.json::<Value>().await.unwrap())
    })
    .await;
    assert_eq!(landed["accepted"], 1, "{landed}");
    // What landed is served: the live row reaches the features within the refresh interval.
    common::eventually(|| async {
        let v = common::post_json(&format!("{}/v1/action", s.http), &body).await;
        matches!(v["features"]["source"].as_str(), Some("live" | "mixed")).then_some(())
    })
    .await;
}
