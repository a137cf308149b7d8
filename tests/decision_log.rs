//! The decision log: one row per answered state, whichever transport asked, with the served distribution
//! and the propensity of the move the vehicle was told; export round-trips; a log that cannot keep up drops
//! and counts instead of slowing answers. On SQLite always, on PostgreSQL (COPY) when
//! `CAC_TEST_POSTGRES_URL` is set.
mod common;

use cac_serve::proto::policy_service_client::PolicyServiceClient;
use cac_serve::proto::ActionRequest;
use cac_serve::serve::store::decisions::DecisionRow;
use cac_serve::serve::store::Store;
use serde_json::{json, Value};
use tokio_stream::StreamExt;

/// Sends `singles` HTTP states (every third sampled, with a vehicle id), `batches` HTTP batches of 5 and a
/// gRPC stream of `streamed`; returns how many states were answered and one (request id, response) pair.
async fn drive(
    s: &common::TestServer,
    singles: u32,
    batches: u32,
    streamed: u32,
) -> (usize, String, Value) {
    let client = reqwest::Client::new();
    let state = |i: u32| {
        let (lat, lng) = common::center(i % 6, (i * 3) % 8);
        json!({ "lat": lat, "lng": lng, "timestamp": 1_467_590_400 + i as i64 * 60,
                "sample": i % 3 == 0, "seed": i, "vehicle_id": format!("taxi-{}", i % 7) })
    };
    let mut answered = 0;
    let mut probe = None;
    for i in 0..singles {
        let resp = client
            .post(format!("{}/v1/action", s.http))
            .json(&state(i))
            .send()
            .await
            .unwrap();
        if resp.status() == 200 {
            let id = resp.headers()["x-request-id"].to_str().unwrap().to_string();
            let body: Value = resp.json().await.unwrap();
            answered += 1;
            if i == 3 {
                probe = Some((id, body));
            }
        }
    }
    for b in 0..batches {
        let states: Vec<Value> = (0..5).map(|k| state(100 + b * 5 + k)).collect();
        let resp = client
            .post(format!("{}/v1/actions", s.http))
            .json(&json!({ "states": states }))
            .send()
            .await
            .unwrap();
        if resp.status() == 200 {
            answered += 5;
        }
    }
    let mut grpc = PolicyServiceClient::connect(s.grpc.clone()).await.unwrap();
    let msgs: Vec<ActionRequest> = (0..streamed)
        .map(|i| {
            let (lat, lng) = common::center(i % 6, (i * 5) % 8);
            ActionRequest {
                request_id: format!("stream-{i}"),
                vehicle_id: "bus-1".into(),
                lat,
                lng,
                unix_seconds: 1_467_590_400,
                timestamp_rfc3339: String::new(),
                sample: true,
                seed: Some(i as u64),
            }
        })
        .collect();
    let mut replies = grpc
        .stream_actions(tokio_stream::iter(msgs))
        .await
        .unwrap()
        .into_inner();
    while let Some(r) = replies.next().await {
        if matches!(
            r.unwrap().reply,
            Some(cac_serve::proto::stream_action_reply::Reply::Action(_))
        ) {
            answered += 1;
        }
    }
    let (id, body) = probe.expect("state 3 answered");
    (answered, id, body)
}

async fn logged(url: &str) -> Vec<DecisionRow> {
    let store = Store::connect(url).await.unwrap();
    let rows = store.decisions_between(0, i64::MAX).await.unwrap();
    store.close().await;
    rows
}

/// Every answered state is a row; the probe's row is its response; the export reads back as the rows.
async fn check_log(s: &common::TestServer, url: &str) {
    let (answered, id, body) = drive(s, 60, 4, 30).await;
    assert_eq!(answered, 60 + 20 + 30);
    let rows = common::eventually(|| async {
        let rows = logged(url).await;
        (rows.len() >= answered).then_some(rows)
    })
    .await;
    assert_eq!(rows.len(), answered, "one row per answered state");
    let row = rows
        .iter()
        .find(|r| r.request_id == id)
        .expect("the probe's row");
    let probs: Vec<f32> = body["actions"]
        .as_array()
        .unwrap()
        .iter()
        .map(|a| a["prob"].as_f64().unwrap() as f32)
        .collect();
    // Bit-exact by promise: the log keeps the very floats that were served, not a recomputation.
    assert_eq!(row.probs.to_vec(), probs);
    assert_eq!(row.vehicle_id.as_deref(), Some("taxi-3"));
    assert!(row.sampled, "state 3 asked for a draw");
    let told = cac_serve::action::Action::ALL[row.action as usize].name();
    assert_eq!(body["sampled_action"], told);
    // Bit-exact by promise: the propensity is the told move's served probability, copied.
    assert_eq!(row.propensity, probs[row.action as usize]);
    assert_eq!(
        format!("{}/{}", row.model_name, row.model_version),
        body["model_version"].as_str().unwrap()
    );
    assert_eq!(
        (row.cell as u64, row.slot as u64),
        (
            body["cell"].as_u64().unwrap(),
            body["slot"].as_u64().unwrap()
        )
    );
    let batch_rows = rows.iter().filter(|r| r.state_index > 0).count();
    assert_eq!(
        batch_rows,
        4 * 4,
        "states 1..4 of each batch carry their index"
    );
    assert_eq!(
        rows.iter()
            .filter(|r| r.request_id.starts_with("stream-"))
            .count(),
        30
    );
    let unsampled = rows.iter().find(|r| !r.sampled).unwrap();
    let best = unsampled.probs.iter().cloned().fold(f32::MIN, f32::max);
    // Bit-exact by promise: the told move's probability is one of the row's own floats, the largest.
    assert_eq!(
        unsampled.probs[unsampled.action as usize], best,
        "unsampled: the most likely move"
    );

    // Export and read back: JSON lines give the rows exactly; CSV has one line per row and the same columns.
    let out = s.dir.path().join("decisions.jsonl");
    let csv = s.dir.path().join("decisions.csv");
    for file in [&out, &csv] {
        common::export_log(url, file, None).await;
    }
    let back: Vec<DecisionRow> = std::fs::read_to_string(&out)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    // Bit-exact by promise: an export round-trips every stored float (JSON lines here, CSV below).
    assert_eq!(back, rows);
    let mut reader = csv::Reader::from_path(&csv).unwrap();
    assert_eq!(
        reader.headers().unwrap().iter().collect::<Vec<_>>(),
        cac_serve::decision_log::decision_columns()
    );
    let records: Vec<csv::StringRecord> = reader.records().map(Result::unwrap).collect();
    assert_eq!(records.len(), rows.len());
    assert_eq!(&records[0][1], rows[0].request_id);
    // Bit-exact by promise: the CSV's shortest round-trip decimal parses back to the stored f32.
    assert_eq!(records[0][12].parse::<f32>().unwrap(), rows[0].probs[0]);

    // A path without an extension is a Parquet folder, one file per UTC day, that gives the rows exactly.
    let parquet = s.dir.path().join("decisions");
    common::export_log(url, &parquet, None).await;
    let files = cac_serve::decision_log::parquet::files(&parquet).unwrap();
    let today = cac_serve::decision_log::parquet::day_folder(rows[0].decided_at_ms);
    assert!(
        files[0].ends_with(format!("{today}/decisions.parquet")),
        "{files:?}"
    );
    let mut back = Vec::new();
    cac_serve::decision_log::parquet::read::<DecisionRow>(&parquet, |r| {
        back.push(r);
        Ok(())
    })
    .unwrap();
    // Bit-exact by promise: Parquet keeps every stored f32 as written.
    assert_eq!(back, rows);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_answered_state_is_logged_on_sqlite_and_the_export_round_trips() {
    let s = common::start_server(|_, _| {}).await;
    let url = s.db_url.clone();
    check_log(&s, &url).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_answered_state_is_logged_on_postgres_with_copy() {
    let Ok(url) = std::env::var("CAC_TEST_POSTGRES_URL") else {
        eprintln!(
            "note: CAC_TEST_POSTGRES_URL is not set; skipping the PostgreSQL decision log test"
        );
        return;
    };
    common::truncate_postgres(&url, "decisions").await;
    let u = url.clone();
    let s = common::start_server(move |_, c| {
        c.database_url = Some(u);
        c.no_snapshot_file = true;
    })
    .await;
    check_log(&s, &url).await;
}

/// A store that cannot take the log's writes (held by another writer) fills the queue: decisions past it are
/// dropped and counted, every request is still answered at once, and rows + dropped = answered.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_log_that_cannot_keep_up_drops_and_counts_without_slowing_answers() {
    let s = common::start_server(|_, c| c.decision_buffer = 4).await;
    let dropped = || common::metric_sum(&s.http, "cac_decisions_dropped_total");
    let before = dropped().await;
    // Another connection holds SQLite's write lock: the log's appends wait on it.
    let path = s.db_url.trim_start_matches("sqlite://").to_string();
    let mut blocker = sqlx::SqliteConnection::connect_with(
        &sqlx::sqlite::SqliteConnectOptions::new().filename(&path),
    )
    .await
    .unwrap();
    sqlx::query("BEGIN IMMEDIATE")
        .execute(&mut blocker)
        .await
        .unwrap();
    let started = std::time::Instant::now();
    let (answered, _, _) = drive(&s, 40, 0, 0).await;
    assert_eq!(answered, 40);
    assert!(
        started.elapsed() < std::time::Duration::from_secs(4),
        "answers did not wait for the log: {:?}",
        started.elapsed()
    );
    sqlx::query("COMMIT").execute(&mut blocker).await.unwrap();
    let rows = common::eventually(|| async {
        let n = logged(&s.db_url).await.len();
        let d = dropped().await - before;
        (n as f64 + d == answered as f64).then_some((n, d))
    })
    .await;
    assert!(rows.1 > 0.0, "the full queue dropped some: {rows:?}");
}

use sqlx::Connection as _;
