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

/// A PostgreSQL URL whose connections work in `schema` (the other tests of this binary truncate the shared
/// tables), after making it empty.
async fn own_schema(url: &str, schema: &str) -> String {
    let mut c = sqlx::PgConnection::connect(url).await.unwrap();
    for q in [
        format!("DROP SCHEMA IF EXISTS {schema} CASCADE"),
        format!("CREATE SCHEMA {schema}"),
    ] {
        sqlx::query(&q).execute(&mut c).await.unwrap();
    }
    c.close().await.unwrap();
    let sep = if url.contains('?') { '&' } else { '?' };
    format!("{url}{sep}options=-c%20search_path%3D{schema}")
}

async fn partitions(url: &str, table: &str) -> Vec<String> {
    let mut c = sqlx::PgConnection::connect(url).await.unwrap();
    let mut names: Vec<String> = sqlx::query_scalar(
        "SELECT c.relname::TEXT FROM pg_inherits i JOIN pg_class c ON c.oid = i.inhrelid \
         WHERE i.inhparent = $1::regclass",
    )
    .bind(table)
    .fetch_all(&mut c)
    .await
    .unwrap();
    names.sort();
    names
}

fn decision_at(at_ms: i64, request: &str) -> DecisionRow {
    DecisionRow {
        decided_at_ms: at_ms,
        request_id: request.into(),
        state_index: 0,
        vehicle_id: Some("taxi".into()),
        cell: 3,
        slot: 120,
        day: 0,
        feature_source: "profile".into(),
        features_missing: 0,
        features_stale: 0,
        model_name: "m".into(),
        model_version: "v1".into(),
        probs: [0.1; 10],
        action: 2,
        sampled: true,
        propensity: 0.1,
        shadow: None,
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn postgres_keeps_the_log_in_day_partitions_and_retention_drops_whole_days() {
    use cac_serve::serve::store::days::{Expired, DAY_MS};
    use cac_serve::serve::store::outcomes::OutcomeRow;
    let Ok(url) = std::env::var("CAC_TEST_POSTGRES_URL") else {
        eprintln!("note: CAC_TEST_POSTGRES_URL is not set; skipping the PostgreSQL partition test");
        return;
    };
    let hour = 3_600_000;
    let day0 = 11_323 * DAY_MS; // 2001-01-01

    // A store migrated before partitioning, with rows of two days: migration 0008 moves them into their days.
    let url_a = own_schema(&url, "cac_days_migrated").await;
    let mut c = sqlx::PgConnection::connect(&url_a).await.unwrap();
    let mut before = sqlx::migrate!("./migrations/postgres");
    before.migrations = std::borrow::Cow::Owned(
        before
            .migrations
            .iter()
            .filter(|m| m.version < 8)
            .cloned()
            .collect(),
    );
    before.run(&mut c).await.unwrap();
    for (at, r) in [(day0 + hour, "old-a"), (day0 + DAY_MS + hour, "old-b")] {
        sqlx::query(
            "INSERT INTO decisions (decided_at_ms, request_id, state_index, vehicle_id, cell, slot, day, \
             feature_source, features_missing, features_stale, model_name, model_version, \
             p0, p1, p2, p3, p4, p5, p6, p7, p8, p9, action, sampled, propensity) \
             VALUES ($1, $2, 0, 'taxi', 3, 120, 0, 'profile', 0, 0, 'm', 'v1', \
             0.1, 0.1, 0.1, 0.1, 0.1, 0.1, 0.1, 0.1, 0.1, 0.1, 2, TRUE, 0.1)",
        )
        .bind(at)
        .bind(r)
        .execute(&mut c)
        .await
        .unwrap();
    }
    c.close().await.unwrap();
    let store = Store::connect(&url_a).await.unwrap();
    assert_eq!(
        store
            .decisions_between(0, i64::MAX)
            .await
            .unwrap()
            .iter()
            .map(|d| d.request_id.as_str())
            .collect::<Vec<_>>(),
        ["old-a", "old-b"]
    );
    assert_eq!(
        partitions(&url_a, "decisions").await,
        ["decisions_20010101", "decisions_20010102"]
    );
    store.close().await;

    // A fresh store: appends create their days, replicas racing for one day all succeed, retention drops the
    // days wholly before the cut and deletes only inside the day it falls in.
    let url_b = own_schema(&url, "cac_days_fresh").await;
    let store = Store::connect(&url_b).await.unwrap();
    let rows = vec![
        decision_at(day0 + 10 * hour, "a"),
        decision_at(day0 + DAY_MS + 10 * hour, "b"),
        decision_at(day0 + 2 * DAY_MS + 10 * hour, "c"),
        decision_at(day0 + 2 * DAY_MS + 12 * hour, "d"),
    ];
    let racing = (0..4).map(|i| {
        let s = store.clone();
        let row = decision_at(day0 + 3 * DAY_MS + i, "race");
        tokio::spawn(async move { s.append_decisions(&[row]).await })
    });
    for r in futures::future::join_all(racing).await {
        r.unwrap().unwrap();
    }
    store.append_decisions(&rows).await.unwrap();
    let outcome = |at| OutcomeRow {
        reported_at_ms: at,
        occurred_at_ms: at,
        vehicle_id: "taxi".into(),
        kind: "abandoned".into(),
        request_id: None,
        cell: None,
        fare: None,
    };
    store
        .insert_outcomes(&[outcome(day0 + hour), outcome(day0 + 2 * DAY_MS + 12 * hour)])
        .await
        .unwrap();
    assert_eq!(
        partitions(&url_b, "decisions").await,
        [
            "decisions_20010101",
            "decisions_20010102",
            "decisions_20010103",
            "decisions_20010104"
        ]
    );
    assert_eq!(
        partitions(&url_b, "outcomes").await,
        ["outcomes_20010101", "outcomes_20010103"]
    );
    let cut = day0 + 2 * DAY_MS + 11 * hour;
    assert_eq!(
        store.expire_decisions(cut).await.unwrap(),
        Expired {
            rows_deleted: 1,
            days_dropped: 2
        }
    );
    assert_eq!(
        store.expire_outcomes(cut).await.unwrap(),
        Expired {
            rows_deleted: 0,
            days_dropped: 1
        }
    );
    let kept: Vec<String> = store
        .decisions_between(0, i64::MAX)
        .await
        .unwrap()
        .into_iter()
        .map(|d| d.request_id)
        .collect();
    assert_eq!(kept, ["d", "race", "race", "race", "race"]);
    assert_eq!(
        partitions(&url_b, "decisions").await,
        ["decisions_20010103", "decisions_20010104"]
    );
    assert_eq!(store.outcomes_between(0, i64::MAX).await.unwrap().len(), 1);
    store.close().await;
}
