//! The traffic-feature store behind a running server: profile import (the `cac-server import` command),
//! live ingest with event times, staleness fallback, and no train/serve skew. SQLite always; PostgreSQL
//! when `CAC_TEST_POSTGRES_URL` is set.
mod common;

use std::time::Duration;

use cac_core::testing::assert_close;
use cac_serve::city::{Cell, TimeSlot};
use cac_serve::dataset::{Split, TrafficTable};
use cac_serve::features::Schema;
use cac_serve::policy::Policy;
use cac_serve::serve::serving::core::{action_mask, StateQuery};
use cac_serve::serve::store::{LiveRow, ProfileRow, Store};
use chrono::{DateTime, TimeZone, Utc};
use serde_json::{json, Value};

/// Channel 1 (demand) at the centre of the 5 x 5 window.
const CENTER_DEMAND: usize = 25 + 2 * 5 + 2;
const CENTER_VOLUME: usize = 50 + 2 * 5 + 2;

fn query_at(row: u32, col: u32, time: DateTime<Utc>) -> StateQuery {
    let (lat, lng) = common::center(row, col);
    StateQuery::unsampled(lat, lng, time)
}

/// The start of the current 5-minute slot, at least 5 s in the past (so T..T+3 s are all in the past and in
/// one slot).
async fn slot_start() -> DateTime<Utc> {
    loop {
        let now = Utc::now().timestamp();
        let start = now - now.rem_euclid(300);
        if now - start >= 5 && now - start < 290 {
            return Utc.timestamp_opt(start, 0).unwrap();
        }
        tokio::time::sleep(Duration::from_secs(1)).await;
    }
}

/// The no-skew check: after importing a data set's profile, the server's features for a state equal
/// `build_raw` (in the served model's schema) over the data set's table, and the served distribution equals
/// `Policy::distribution_raw`.
async fn no_skew(s: &common::TestServer, data: &std::path::Path) {
    let city = common::tiny_city();
    let table = TrafficTable::load(data, &city, Split::Train).unwrap();
    let policy = Policy::load(&s.core().active_model().path, tch::Device::Cpu).unwrap();
    let schema = policy.schema();
    let client = reqwest::Client::new();
    // Monday 2016-07-04 08:00 +08:00 = slot 96, day 0; 08:20 = slot 100. Corner, edge and inner cells.
    for (row, col, time) in [
        (2, 3, "2016-07-04T08:00:00+08:00"),
        (0, 0, "2016-07-04T08:20:00+08:00"),
        (5, 7, "2016-07-04T07:31:00+08:00"),
        (1, 2, "2016-07-04T07:30:00+08:00"),
    ] {
        let t = DateTime::parse_from_rfc3339(time)
            .unwrap()
            .with_timezone(&Utc);
        let q = query_at(row, col, t);
        let slot = city.time_slot(t);
        let cell = Cell { row, col };
        let mut expected = vec![0f32; schema.len()];
        let gaps = schema.build_raw(&city, &table, cell, slot, &mut expected);
        let (served, report) = eventually_profile(s, &q).await;
        // Bit-exact by promise: no train/serve skew, one `build_raw` (pure Rust) over the same values.
        assert_eq!(served, expected, "features of ({row}, {col}) at {time}");
        assert_eq!(report.missing, gaps.missing);
        assert_eq!(report.stale, 0);
        let (mask, _) = action_mask(&city, cell);
        let want = policy.distribution_raw(&expected, Some(&mask));
        let (lat, lng) = common::center(row, col);
        let v: Value = client
            .post(format!("{}/v1/action", s.http))
            .json(&json!({ "lat": lat, "lng": lng, "timestamp": time }))
            .send()
            .await
            .unwrap()
            .json()
            .await
            .unwrap();
        let got: Vec<f32> = v["actions"]
            .as_array()
            .unwrap()
            .iter()
            .map(|a| a["prob"].as_f64().unwrap() as f32)
            .collect();
        assert_close(&got, &want, "served vs evaluated distribution");
        assert_eq!(v["features"]["missing"].as_u64(), Some(gaps.missing as u64));
    }
    // A slot without any data: everything missing, source none.
    let q = query_at(
        2,
        3,
        DateTime::parse_from_rfc3339("2016-07-05T12:00:00+08:00")
            .unwrap()
            .with_timezone(&Utc),
    );
    let (_, report) = s.core().raw_features(&q).unwrap();
    assert_eq!((report.missing, report.source.as_str()), (25, "none"));
}

/// Waits until the snapshot has picked up the imported profile, then returns the features of `q`.
async fn eventually_profile(
    s: &common::TestServer,
    q: &StateQuery,
) -> (Vec<f32>, cac_serve::serve::serving::core::FeatureReport) {
    common::eventually(|| async {
        let (f, r) = s.core().raw_features(q).unwrap();
        (s.core().traffic().snapshot().profile().version > 0).then_some((f, r))
    })
    .await
}

/// The real `cac-server` command line, run in-process: `cac-server ARGS...`.
async fn cli(args: &[&str]) -> anyhow::Result<()> {
    use clap::Parser;
    let argv = std::iter::once("cac-server").chain(args.iter().copied());
    cac_serve::serve::cli::run(cac_serve::serve::cli::Cli::try_parse_from(argv)?).await
}

#[tokio::test]
async fn imported_profile_is_served_without_skew() {
    let s = common::start_server(|_, _| {}).await;
    let data = common::write_dataset(&s.dir.path().join("data"));
    // The real command line, against the running server's store.
    let out = cli(&[
        "import",
        "--data",
        data.to_str().unwrap(),
        "--database-url",
        &s.db_url,
    ])
    .await;
    out.expect("import failed");
    no_skew(&s, &data).await;
    // Importing again is idempotent: same rows, a new profile version, same features.
    let out = cli(&[
        "import",
        "--data",
        data.to_str().unwrap(),
        "--database-url",
        &s.db_url,
    ])
    .await;
    out.unwrap();
    let store = Store::connect(&s.db_url).await.unwrap();
    assert_eq!(store.profile_version().await.unwrap(), 2);
    assert_eq!(s.core().active_model().schema, Schema::V1);
    let rows = store.load_profile().await.unwrap();
    let expected = 48 * 11 - (0..48 * 11).filter(|i| (90 * 48 + i) % 5 == 0).count();
    assert_eq!(rows.len(), expected);
}

/// A v2 checkpoint (known cells and coarse demand, `cac_core::features`) is served by the same builder the
/// trainer uses: its 200 features per state and its distribution match the evaluator's, bit for bit.
#[tokio::test]
async fn a_v2_checkpoint_is_served_without_skew() {
    let s = common::start_server(|dir, c| {
        let m2 = dir.join("models").join("m2");
        cac_serve::policy::write_initialised_for(&m2, "v2", common::tiny_city(), 12, Schema::V2)
            .unwrap();
        c.model = m2;
    })
    .await;
    assert_eq!(s.core().active_model().schema, Schema::V2);
    let data = common::write_dataset(&s.dir.path().join("data"));
    let store = Store::connect(&s.db_url).await.unwrap();
    cac_serve::serve::store::import::import_profile(&store, &data)
        .await
        .unwrap();
    no_skew(&s, &data).await;
    let (f, _) = s.core().raw_features(&query_at(2, 3, Utc::now())).unwrap();
    assert_eq!(f.len(), Schema::V2.len());
}

#[tokio::test]
async fn import_refuses_a_mismatched_table() {
    let dir = tempfile::tempdir().unwrap();
    let data = common::write_dataset(&dir.path().join("data"));
    // A city with another grid no longer matches the table's shape.
    let mut city: Value =
        serde_json::from_str(&std::fs::read_to_string(data.join("city.json")).unwrap()).unwrap();
    city["rows"] = json!(7);
    std::fs::write(data.join("city.json"), city.to_string()).unwrap();
    let url = format!("sqlite://{}", dir.path().join("t.sqlite").display());
    let out = cli(&[
        "import",
        "--data",
        data.to_str().unwrap(),
        "--database-url",
        &url,
    ])
    .await;
    let err = format!("{:#}", out.unwrap_err());
    assert!(err.contains("expected [112896, 4]"), "{err}");
}

/// Live values win while fresh, fall back to the profile when stale, and older events never overwrite
/// newer ones.
async fn live_then_stale(s: &common::TestServer, store: &Store) {
    let city = common::tiny_city();
    let t0 = slot_start().await;
    let slot: TimeSlot = city.time_slot(t0);
    let rows: Vec<ProfileRow> = (0..6)
        .flat_map(|row| (0..8).map(move |col| (row, col)))
        .map(|(row, col)| ProfileRow {
            row,
            col,
            slot: slot.slot,
            day: slot.day,
            traffic: [1.0, 2.0, 3.0, 4.0],
        })
        .collect();
    store.import_profile(&rows, "tiny", "test").await.unwrap();
    let q = query_at(2, 3, t0);
    let (f, r) = common::eventually(|| async {
        let (f, r) = s.core().raw_features(&q).unwrap();
        (f[CENTER_DEMAND] == 1.0).then_some((f, r))
    })
    .await;
    assert_eq!(
        (f[CENTER_VOLUME], r.source.as_str(), r.missing, r.stale),
        (2.0, "profile", 0, 0)
    );

    let client = common::ingest_client();
    let post = |body: Value| {
        let client = client.clone();
        let url = format!("{}/v1/traffic", s.http);
        async move {
            let resp = client.post(url).json(&body).send().await.unwrap();
            assert_eq!(resp.status(), 200);
            resp.json::<Value>().await.unwrap()
        }
    };
    // Last week's value for the same (cell, slot, day) is older than the live retention: not written.
    let week_ago = (t0 - chrono::Duration::days(7)).timestamp();
    let v = post(
        json!({ "observations": [{ "row": 2, "col": 3, "event_time": week_ago, "demand": 9.0 }] }),
    )
    .await;
    assert_eq!(
        (
            v["accepted"].as_u64(),
            v["ignored_older"].as_u64(),
            v["ignored_expired"].as_u64()
        ),
        (Some(0), Some(0), Some(1))
    );
    // A value that aged past the live age limit (600 s) but not the retention (1200 s) is stale: the
    // profile is used and it is reported.
    let aged = LiveRow {
        row: 2,
        col: 3,
        slot: slot.slot,
        day: slot.day,
        event_time_ms: (t0 - chrono::Duration::seconds(700)).timestamp_millis(),
        values: [Some(99.0), None, None, None],
    };
    assert_eq!(store.upsert_live(&[aged]).await.unwrap().accepted, 1);
    let (lat, lng) = common::center(2, 3);
    let decision = common::eventually(|| async {
        let v: Value = client
            .post(format!("{}/v1/action", s.http))
            .json(&json!({ "lat": lat, "lng": lng, "timestamp": t0.timestamp() }))
            .send()
            .await
            .unwrap()
            .json()
            .await
            .unwrap();
        (v["features"]["stale"].as_u64() == Some(1)).then_some(v)
    })
    .await;
    assert_eq!(decision["features"]["source"], "profile");
    assert_eq!(s.core().raw_features(&q).unwrap().0[CENTER_DEMAND], 1.0);

    // A fresh value wins; unobserved channels still come from the profile.
    let v = post(json!({ "observations": [{ "row": 2, "col": 3, "event_time": t0.timestamp() + 2, "demand": 42.0 }] })).await;
    assert_eq!(v["accepted"].as_u64(), Some(1));
    let (f, r) = common::eventually(|| async {
        let (f, r) = s.core().raw_features(&q).unwrap();
        (f[CENTER_DEMAND] == 42.0).then_some((f, r))
    })
    .await;
    assert_eq!(
        (f[CENTER_VOLUME], r.source.as_str(), r.stale),
        (2.0, "mixed", 0)
    );
    // Older (out of order) and repeated writes are ignored.
    let v = post(json!({ "observations": [
        { "row": 2, "col": 3, "event_time": t0.timestamp() + 1, "demand": 7.0 },
        { "row": 2, "col": 3, "event_time": t0.timestamp() + 2, "demand": 42.0 },
        { "row": 2, "col": 4, "event_time": t0.timestamp() + 3, "demand": 5.0, "volume": 6.0, "speed_kmh": 7.0, "wait_minutes": 8.0 }
    ] }))
    .await;
    assert_eq!(
        (v["accepted"].as_u64(), v["ignored_older"].as_u64()),
        (Some(1), Some(2))
    );
    let f = common::eventually(|| async {
        let (f, _) = s.core().raw_features(&q).unwrap();
        (f[CENTER_DEMAND + 1] == 5.0).then_some(f)
    })
    .await;
    assert_eq!(f[CENTER_DEMAND], 42.0);
    assert_eq!(f[CENTER_VOLUME + 1], 6.0);
    let metrics = client
        .get(format!("{}/metrics", s.http))
        .send()
        .await
        .unwrap()
        .text()
        .await
        .unwrap();
    assert!(metrics.contains("cac_features_stale_total"), "{metrics}");
    assert!(
        metrics.contains("cac_traffic_observations_total"),
        "{metrics}"
    );
}

#[tokio::test]
async fn features_follow_ingested_traffic_and_fall_back_when_stale() {
    let s = common::start_server(|_, c| c.max_live_age_secs = 600).await;
    let store = Store::connect(&s.db_url).await.unwrap();
    live_then_stale(&s, &store).await;
}

#[tokio::test]
async fn grpc_ingest_writes_the_same_store() {
    use cac_serve::proto::{
        policy_service_client::PolicyServiceClient, IngestTrafficRequest, LiveEvent, LiveEventKind,
        TrafficObservation,
    };
    let s = common::start_server(|_, c| c.max_live_age_secs = 600).await;
    let mut client = PolicyServiceClient::connect(s.grpc.clone()).await.unwrap();
    let t0 = slot_start().await;
    let obs = |demand: f32, dt: i64| TrafficObservation {
        row: 4,
        col: 4,
        event_unix_seconds: t0.timestamp() + dt,
        demand: Some(demand),
        volume: None,
        speed_kmh: Some(30.0),
        wait_minutes: None,
    };
    let r = client
        .ingest_traffic(common::with_ingest_token(IngestTrafficRequest {
            observations: vec![obs(3.0, 2), obs(1.0, 1)],
            events: vec![],
        }))
        .await
        .unwrap()
        .into_inner();
    assert_eq!((r.accepted, r.ignored_older), (1, 1));
    let q = query_at(4, 4, t0);
    let f = common::eventually(|| async {
        let (f, _) = s.core().raw_features(&q).unwrap();
        (f[CENTER_DEMAND] == 3.0).then_some(f)
    })
    .await;
    assert_eq!(f[75 + 12], 30.0);
    let bad = client
        .ingest_traffic(common::with_ingest_token(IngestTrafficRequest {
            observations: vec![TrafficObservation {
                row: 99,
                ..obs(1.0, 0)
            }],
            events: vec![],
        }))
        .await
        .unwrap_err();
    assert_eq!(bad.code(), tonic::Code::InvalidArgument);
    assert!(
        bad.message().contains("observations[0].row"),
        "{}",
        bad.message()
    );
    // Live events over gRPC: a retried report counts once, a vacancy without its vehicle is refused.
    let event = |kind: LiveEventKind, vehicle: &str| LiveEvent {
        kind: kind as i32,
        row: 4,
        col: 4,
        event_unix_millis: t0.timestamp_millis() - 60_000,
        vehicle_id: vehicle.into(),
    };
    let events = vec![
        event(LiveEventKind::Pickup, ""),
        event(LiveEventKind::Vacant, "taxi-1"),
    ];
    for (accepted, duplicate) in [(2, 0), (0, 2)] {
        let r = client
            .ingest_traffic(common::with_ingest_token(IngestTrafficRequest {
                observations: vec![],
                events: events.clone(),
            }))
            .await
            .unwrap()
            .into_inner();
        assert_eq!(
            (r.events_accepted, r.events_ignored_duplicate),
            (accepted, duplicate)
        );
    }
    let bad = client
        .ingest_traffic(common::with_ingest_token(IngestTrafficRequest {
            observations: vec![],
            events: vec![event(LiveEventKind::Vacant, "")],
        }))
        .await
        .unwrap_err();
    assert!(
        bad.message().contains("events[0].vehicle_id"),
        "{}",
        bad.message()
    );
}

#[tokio::test]
async fn start_up_fails_fast_on_an_unreachable_store_or_missing_model() {
    let dir = tempfile::tempdir().unwrap();
    common::write_random_actor(&dir.path().join("models"), "m", "v1", 3);
    // A store whose folder cannot be made (a plain file is in the way); a merely missing folder is created.
    std::fs::write(dir.path().join("blocker"), b"a file").unwrap();
    let blocked = format!("sqlite://{}/blocker/t.sqlite", dir.path().display());
    let cfg = cac_serve::serve::ServeConfig::ephemeral(dir.path().join("models/m"), blocked);
    let err = cac_serve::serve::Server::start(cfg).await.err().unwrap();
    assert!(
        format!("{err:#}").contains("cannot open the traffic store"),
        "{err:#}"
    );
    // Nothing listens on port 1: a PostgreSQL URL there fails at start, naming the store without its password.
    let cfg = cac_serve::serve::ServeConfig::ephemeral(
        dir.path().join("models/m"),
        "postgres://cac:secret@127.0.0.1:1/cac",
    );
    let err = format!(
        "{:#}",
        cac_serve::serve::Server::start(cfg).await.err().unwrap()
    );
    assert!(
        err.contains("cannot open the traffic store postgres://cac:***@127.0.0.1:1/cac"),
        "{err}"
    );
    assert!(!err.contains("secret"));
    let url = format!("sqlite://{}/t.sqlite", dir.path().display());
    let cfg = cac_serve::serve::ServeConfig::ephemeral(dir.path().join("models/none"), url.clone());
    let err = format!(
        "{:#}",
        cac_serve::serve::Server::start(cfg).await.err().unwrap()
    );
    assert!(err.contains("cannot serve model"), "{err}");
    let cfg = cac_serve::serve::ServeConfig {
        max_batch: 0,
        ..cac_serve::serve::ServeConfig::ephemeral(dir.path().join("models/m"), url)
    };
    let err = format!(
        "{:#}",
        cac_serve::serve::Server::start(cfg).await.err().unwrap()
    );
    assert!(err.contains("--max-batch"), "{err}");
}

/// Everything above against PostgreSQL, when `CAC_TEST_POSTGRES_URL` names a database this test may empty.
#[tokio::test]
async fn postgres_backend_end_to_end() {
    let Ok(url) = std::env::var("CAC_TEST_POSTGRES_URL") else {
        eprintln!("note: CAC_TEST_POSTGRES_URL is not set; skipping the PostgreSQL test (scripts/start-postgres.sh starts one)");
        return;
    };
    common::truncate_postgres(&url, "traffic_profile, traffic_live, store_meta").await;
    let u = url.clone();
    let s = common::start_server(move |_, c| {
        c.database_url = Some(u);
        c.max_live_age_secs = 600;
    })
    .await;
    let data = common::write_dataset(&s.dir.path().join("data"));
    let store = Store::connect(&url).await.unwrap();
    assert_eq!(store.backend(), "postgres");
    cac_serve::serve::store::import::import_profile(&store, &data)
        .await
        .unwrap();
    no_skew(&s, &data).await;
    live_then_stale(&s, &store).await;
    let ready: Value = reqwest::get(format!("{}/readyz", s.http))
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    assert_eq!(ready["store"], "postgres");
}

/// A fresh server on an empty store answers from the profile its model was trained with: the checkpoint
/// bundles it (`cac-train export --profile`) and the server seeds the empty store at start. A store that has
/// a profile already is left alone.
#[tokio::test]
async fn an_empty_store_is_seeded_with_the_models_bundled_profile() {
    use cac_serve::checkpoint;
    let s = common::start_server(|dir, c| {
        let data = common::write_dataset(&dir.join("data"));
        let table = data.join(cac_serve::dataset::traffic_file(Split::Train));
        let bundled = dir.join("models/bundled");
        let bundle = checkpoint::Bundle {
            profile_table: Some(&table),
            report: None,
        };
        checkpoint::export_serving(&c.model, &bundled, "v1", None, bundle).unwrap();
        c.model = bundled;
    })
    .await;
    // Monday 08:00 local (slot 96), observed in the bundled profile.
    let t = Utc.with_ymd_and_hms(2016, 7, 4, 0, 0, 0).unwrap();
    let (lat, lng) = common::center(2, 2);
    let v = common::post_json(
        &format!("{}/v1/action", s.http),
        &json!({"lat": lat, "lng": lng, "timestamp": t.to_rfc3339()}),
    )
    .await;
    assert_eq!(v["features"]["source"], "profile", "{v}");
    assert!(v["features"]["missing"].as_u64().unwrap() < 25, "{v}");

    let store = Store::connect(&s.db_url).await.unwrap();
    let version = store.profile_version().await.unwrap();
    assert_eq!(version, 1);
    let source = store.meta("profile_source").await.unwrap().unwrap();
    assert!(source.ends_with(checkpoint::PROFILE_FILE), "{source}");
    let again = cac_serve::serve::store::import::seed_from_model(
        &store,
        &s.dir.path().join("models/bundled"),
    )
    .await
    .unwrap();
    assert!(again.is_none(), "a store with a profile is left alone");
    assert_eq!(store.profile_version().await.unwrap(), version);
}

/// The live events table (migration 0006) on one backend: a retried event is not written twice, the load by
/// write time returns what was written, expiry deletes by event time. Times are recent: other tests' servers
/// on the same PostgreSQL expire events older than the longest window.
async fn events_round_trip(store: &Store) {
    use cac_serve::live::EventKind;
    use cac_serve::serve::store::events::EventRow;
    let now = Utc::now().timestamp_millis();
    let row = |kind, ms, vehicle: &str| EventRow {
        kind,
        row: 2,
        col: 3,
        event_time_ms: ms,
        vehicle_id: vehicle.into(),
        slot: ms / 300_000,
    };
    let (old, recent) = (now - 20 * 60_000, now - 5 * 60_000);
    let rows = vec![
        row(EventKind::Pickup, old, ""),
        row(EventKind::Dropoff, old, ""),
        row(EventKind::Vacant, recent, "taxi-9"),
    ];
    let received = now + 7; // this call's own write time, later than anything written before it
    assert_eq!(store.insert_events(&rows, received).await.unwrap(), 3);
    assert_eq!(
        store.insert_events(&rows, received + 1).await.unwrap(),
        0,
        "a retry is not written twice"
    );
    let mut back = store.load_events_received_since(received).await.unwrap();
    back.sort_by_key(|(r, _)| (r.event_time_ms, r.kind.name()));
    let mut want = rows.clone();
    want.sort_by_key(|r| (r.event_time_ms, r.kind.name()));
    assert_eq!(
        back.iter().map(|(r, _)| r.clone()).collect::<Vec<_>>(),
        want
    );
    assert!(back.iter().all(|(_, r)| *r == received));
    assert!(store
        .load_events_received_since(received + 1)
        .await
        .unwrap()
        .is_empty());
    assert_eq!(store.expire_events(now - 10 * 60_000).await.unwrap(), 2);
    assert_eq!(
        store
            .load_events_received_since(received)
            .await
            .unwrap()
            .len(),
        1
    );
}

#[tokio::test]
async fn live_events_round_trip_on_sqlite_and_postgres() {
    let dir = tempfile::tempdir().unwrap();
    let sqlite = format!("sqlite://{}", dir.path().join("events.sqlite").display());
    let store = Store::connect(&sqlite).await.unwrap();
    events_round_trip(&store).await;
    let Ok(url) = std::env::var("CAC_TEST_POSTGRES_URL") else {
        eprintln!("note: CAC_TEST_POSTGRES_URL is not set; skipping the PostgreSQL half");
        return;
    };
    Store::connect(&url).await.unwrap();
    common::truncate_postgres(&url, "live_events").await;
    events_round_trip(&Store::connect(&url).await.unwrap()).await;
}
