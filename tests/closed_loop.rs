//! The closed loop on the tiny city (`cac_loop`): the mixed world's robotaxis ask a real server over gRPC
//! `StreamActions`, the world's live events reach it over `IngestTraffic`, and the simulation drives the
//! server's clock. The served runs are scored beside their in-process twin (the same seeded draws):
//! they must agree, which they can only do if the served path built the same features from the ingested
//! events as the in-process world did from its own feed.
mod common;

use cac_serve::closed_loop::compare::{compare, LoopArgs};
use cac_serve::closed_loop::served::Endpoints;
use cac_serve::dataset::{Dataset, Split};
use cac_serve::features::Schema;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_mixed_world_driven_through_a_real_server_scores_as_its_in_process_twin() {
    let root = tempfile::tempdir().unwrap();
    let data = cac_serve::sim::testing::tiny_data_set(root.path(), 3, 40, 2, 1);
    let city = Dataset::load(&data).unwrap().city;
    let model = std::sync::Mutex::new(None);
    let mut s = common::start_server(|dir, c| {
        let m = dir.join("models").join("live");
        let v = cac_serve::policy::write_initialised_for(&m, "v3", city.clone(), 5, Schema::V3)
            .unwrap();
        *model.lock().unwrap() = Some(v);
        c.model = m;
        c.driven_clock = true;
        c.stream_message_rate = 0;
    })
    .await;
    common::import_profile(&s, &data).await;
    let args = LoopArgs {
        data,
        world: root.path().join("synth/world.json"),
        model: model.lock().unwrap().clone().unwrap(),
        split: Split::Test,
        shares: vec![0.5],
        seeds: 2,
        hail: true,
        fleet_aware: false,
        report_outcomes: true,
        server: Endpoints {
            grpc: s.grpc.clone(),
            admin: s.admin.clone().unwrap(),
            admin_token: common::ADMIN_TOKEN.into(),
            ingest_token: common::INGEST_TOKEN.into(),
        },
    };
    let rt = tokio::runtime::Handle::current();
    let report = tokio::task::spawn_blocking(move || compare(&args, rt))
        .await
        .unwrap()
        .unwrap();
    let stats = &report.stats;
    assert!(stats.errors.is_empty(), "{:?}", stats.errors);
    assert!(stats.decisions > 100, "{stats:?}");
    assert!(stats.events_accepted > 100, "{stats:?}");
    assert_eq!(stats.events_duplicate, 0, "every event is reported once");
    let row = &report.rows[0];
    assert!(row.served.robotaxi_seeks > 10, "{row:?}");
    // Run for run: the same seeks with the same outcomes. A last-bit difference between libtorch's and the
    // host form's probabilities could move one draw across a boundary; on a tiny city that is a chance
    // of about one in a million per decision, and the check allows one such seed.
    assert!(
        row.seeds_identical_to_twin + 1 >= row.served.robotaxis.len(),
        "served {:?}\ntwin {:?}",
        row.served.robotaxis,
        row.twin.robotaxis
    );
    // The server's clock is where the simulation left it, ahead of the wall clock.
    let (status, clock) = common::admin_get(&s, "/admin/v1/clock").await;
    assert_eq!(status, 200);
    assert_eq!(clock["driven"], true);
    assert!(
        clock["now_unix_millis"].as_i64().unwrap() > chrono::Utc::now().timestamp_millis(),
        "the simulation moved the server's clock forward: {clock}"
    );
    s.shutdown().await;

    // The served seeks' ends went in over ReportOutcomes: the server's decision log (all of it written once
    // the server has stopped) exports with its
    // outcomes joined, and reads back as the seeks off-policy evaluation takes (`cac-train ope --log`).
    assert!(stats.outcomes_accepted > 10, "{stats:?}");
    let (decisions, outcomes) = (root.path().join("d.jsonl"), root.path().join("o.jsonl"));
    use clap::Parser as _;
    let argv = [
        "cac-server",
        "decisions",
        "export",
        "--database-url",
        &s.db_url,
        "--since",
        "1970-01-01T00:00:00Z",
        "--until",
        "2200-01-01T00:00:00Z",
        "--out",
        decisions.to_str().unwrap(),
        "--outcomes",
        outcomes.to_str().unwrap(),
    ];
    cac_serve::serve::cli::run(cac_serve::serve::cli::Cli::try_parse_from(argv).unwrap())
        .await
        .unwrap();
    let (logged, reported) =
        cac_serve::prepare::from_log::read_log(&decisions, Some(&outcomes)).unwrap();
    assert_eq!(
        logged.len() as u64,
        stats.decisions,
        "every served decision is in the log"
    );
    let (seeks, counts) =
        cac_serve::prepare::from_log::logged_seeks(&city, &logged, &reported).unwrap();
    assert!(counts.outcomes > 10, "{counts:?}");
    // Each outcome joins the decision before it, each pickup is in that decision's cell, and each decision
    // is followed by the vehicle's next one in the cell its move entered: the log is the world's.
    assert_eq!(
        (
            counts.unjoined_outcomes,
            counts.pickups_elsewhere,
            counts.not_followed
        ),
        (0, 0, 0),
        "{counts:?}"
    );
    let ids: std::collections::HashSet<_> = logged.iter().map(|d| &d.request_id).collect();
    assert_eq!(
        ids.len(),
        logged.len(),
        "each question has its own request id"
    );
    let in_seeks: usize = seeks.iter().map(|k| k.decisions.len()).sum();
    assert!(
        in_seeks as f64 > 1.5 * seeks.len() as f64,
        "seeks of several decisions: {in_seeks} decisions in {} seeks",
        seeks.len()
    );
    assert!(
        seeks.len() > 10 && in_seeks * 2 > logged.len(),
        "{} seeks of {in_seeks} decisions",
        seeks.len()
    );
}

/// `PUT /admin/v1/clock` as the admin listener answers it on each kind of clock.
async fn put_clock(s: &common::TestServer, ms: i64) -> (u16, serde_json::Value) {
    let resp = reqwest::Client::new()
        .put(format!("{}/admin/v1/clock", s.admin.as_ref().unwrap()))
        .bearer_auth(common::ADMIN_TOKEN)
        .json(&serde_json::json!({ "now_unix_millis": ms }))
        .send()
        .await
        .unwrap();
    (resp.status().as_u16(), resp.json().await.unwrap())
}

#[tokio::test]
async fn only_a_driven_clock_can_be_set_and_only_forward() {
    let ahead = chrono::Utc::now().timestamp_millis() + 86_400_000;
    let mut wall = common::start_server(|_, _| {}).await;
    let (status, body) = put_clock(&wall, ahead).await;
    assert_eq!(status, 409, "{body}");
    assert!(body["error"].as_str().unwrap().contains("--driven-clock"));
    assert_eq!(
        common::admin_get(&wall, "/admin/v1/clock").await.1["driven"],
        false
    );
    wall.shutdown().await;

    let mut driven = common::start_server(|_, c| c.driven_clock = true).await;
    let (status, body) = put_clock(&driven, ahead).await;
    assert_eq!(
        (status, body["now_unix_millis"].as_i64()),
        (200, Some(ahead))
    );
    let (status, body) = put_clock(&driven, ahead - 1).await;
    assert_eq!(
        (status, body["field"].as_str()),
        (409, Some("now_unix_millis"))
    );
    // Ingestion judges event times by the driven clock: an event a day ahead of the wall clock is current.
    let (row, col) = (1, 2);
    let event = serde_json::json!({ "kind": "pickup", "row": row, "col": col,
        "event_time": (ahead - 1_000) / 1_000 });
    let resp = common::ingest_client()
        .post(format!("{}/v1/traffic", driven.http))
        .json(&serde_json::json!({ "events": [event] }))
        .send()
        .await
        .unwrap();
    let answer: serde_json::Value = resp.json().await.unwrap();
    assert_eq!(answer["events_accepted"], 1, "{answer}");
    driven.shutdown().await;
}
