//! Outcomes of served decisions: reported over HTTP and gRPC under the ingest credential, refused when wrong
//! (and when the server keeps no decision log), stored, and exported joined to the decisions they follow:
//! by the named request, else by the vehicle's newest decision before the outcome. On SQLite always, on
//! PostgreSQL when `CAC_TEST_POSTGRES_URL` is set.
mod common;

use cac_serve::proto::policy_service_client::PolicyServiceClient;
use cac_serve::proto::{ActionRequest, Outcome, OutcomeKind, ReportOutcomesRequest};
use serde_json::{json, Value};

async fn ask(s: &common::TestServer, vehicle: &str) -> String {
    let (lat, lng) = common::center(2, 3);
    let resp = reqwest::Client::new()
        .post(format!("{}/v1/action", s.http))
        .json(&json!({ "lat": lat, "lng": lng, "timestamp": 1_467_590_400, "vehicle_id": vehicle }))
        .send()
        .await
        .unwrap();
    assert_eq!(resp.status(), 200);
    resp.headers()["x-request-id"].to_str().unwrap().to_string()
}

async fn report(s: &common::TestServer, client: &reqwest::Client, body: Value) -> (u16, Value) {
    let resp = client
        .post(format!("{}/v1/outcomes", s.http))
        .json(&body)
        .send()
        .await
        .unwrap();
    (resp.status().as_u16(), resp.json().await.unwrap())
}

async fn export(url: &str, dir: &std::path::Path) -> Vec<Value> {
    let (decisions, outcomes) = (dir.join("decisions.jsonl"), dir.join("outcomes.jsonl"));
    common::export_log(url, &decisions, Some(&outcomes)).await;
    std::fs::read_to_string(&outcomes)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect()
}

async fn check_outcomes(s: &common::TestServer, url: &str) {
    let named = ask(s, "taxi-1").await;
    ask(s, "taxi-2").await;
    let client = common::ingest_client();
    let now = || chrono::Utc::now().to_rfc3339();

    // Refused as a whole: no token, a fare on a seek abandoned, a pickup without its cell.
    let (status, _) = report(
        s,
        &reqwest::Client::new(),
        json!({ "outcomes": [{ "vehicle_id": "taxi-1", "kind": "abandoned", "occurred_at": now() }] }),
    )
    .await;
    assert_eq!(status, 401);
    for (bad, field) in [
        (
            json!({ "vehicle_id": "taxi-1", "kind": "abandoned", "occurred_at": now(), "fare": 3.0 }),
            "outcomes[0].fare",
        ),
        (
            json!({ "vehicle_id": "taxi-1", "kind": "pickup", "occurred_at": now() }),
            "outcomes[0].row",
        ),
    ] {
        let (status, body) = report(s, &client, json!({ "outcomes": [bad] })).await;
        assert_eq!(
            (status, body["field"].as_str()),
            (422, Some(field)),
            "{body}"
        );
    }

    // Accepted: a pickup naming its decision, a seek abandoned without a name (joined by vehicle and time),
    // one of a vehicle the log never saw, and one older than the retention (dropped, counted).
    let (status, body) = report(
        s,
        &client,
        json!({ "outcomes": [
            { "vehicle_id": "taxi-1", "kind": "pickup", "occurred_at": now(), "row": 2, "col": 3,
              "fare": 27.5, "request_id": named },
            { "vehicle_id": "taxi-2", "kind": "abandoned", "occurred_at": now() },
            { "vehicle_id": "taxi-9", "kind": "shift_ended", "occurred_at": now() },
            { "vehicle_id": "taxi-2", "kind": "abandoned", "occurred_at": 1_000_000_000 },
        ] }),
    )
    .await;
    assert_eq!(status, 200, "{body}");
    assert_eq!(body, json!({ "accepted": 3, "ignored_expired": 1 }));

    // gRPC: a vehicle streaming its states reports its shift's end; an unset kind is refused.
    let mut grpc = PolicyServiceClient::connect(s.grpc.clone()).await.unwrap();
    let (lat, lng) = common::center(1, 1);
    grpc.get_action(ActionRequest {
        request_id: "grpc-1".into(),
        vehicle_id: "bus-1".into(),
        lat,
        lng,
        unix_seconds: 1_467_590_400,
        ..Default::default()
    })
    .await
    .unwrap();
    // Whole unix seconds: past the next second, the decision just made lies before the outcome.
    tokio::time::sleep(std::time::Duration::from_millis(1100)).await;
    let outcome = |kind: OutcomeKind| Outcome {
        vehicle_id: "bus-1".into(),
        kind: kind as i32,
        occurred_unix_seconds: chrono::Utc::now().timestamp(),
        ..Default::default()
    };
    let unset = grpc
        .report_outcomes(common::with_ingest_token(ReportOutcomesRequest {
            outcomes: vec![outcome(OutcomeKind::Unspecified)],
        }))
        .await
        .unwrap_err();
    assert_eq!(unset.code(), tonic::Code::InvalidArgument);
    let done = grpc
        .report_outcomes(common::with_ingest_token(ReportOutcomesRequest {
            outcomes: vec![outcome(OutcomeKind::ShiftEnded)],
        }))
        .await
        .unwrap()
        .into_inner();
    assert_eq!((done.accepted, done.ignored_expired), (1, 0));

    let rows = export(url, s.dir.path()).await;
    let by_vehicle = |v: &str| rows.iter().find(|r| r["vehicle_id"] == v).unwrap();
    assert_eq!(rows.len(), 4);
    let pickup = by_vehicle("taxi-1");
    assert_eq!(
        (
            &pickup["joined_by"],
            &pickup["decision_request_id"],
            &pickup["fare"],
            &pickup["cell"]
        ),
        (
            &json!("request_id"),
            &json!(named),
            &json!(27.5),
            &json!(2 * 8 + 3)
        )
    );
    assert_eq!(by_vehicle("taxi-2")["joined_by"], "vehicle_time");
    assert_eq!(by_vehicle("taxi-9")["joined_by"], "none");
    let bus = by_vehicle("bus-1");
    assert_eq!(
        (&bus["joined_by"], &bus["decision_request_id"]),
        (&json!("vehicle_time"), &json!("grpc-1"))
    );
    assert!(bus["minutes_after_decision"].as_f64().unwrap() >= 0.0);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn outcomes_are_reported_over_both_transports_and_exported_joined_on_sqlite() {
    let s = common::start_server(|_, _| {}).await;
    let url = s.db_url.clone();
    check_outcomes(&s, &url).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn outcomes_are_reported_and_exported_joined_on_postgres() {
    let Ok(url) = std::env::var("CAC_TEST_POSTGRES_URL") else {
        eprintln!("note: CAC_TEST_POSTGRES_URL is not set; skipping the PostgreSQL outcomes test");
        return;
    };
    let u = url.clone();
    let s = common::start_server(move |_, c| {
        c.database_url = Some(u);
        c.no_snapshot_file = true;
    })
    .await;
    // After the start, whose migrations create the outcomes table on a fresh database; before any request.
    common::truncate_postgres(&url, "decisions, outcomes").await;
    check_outcomes(&s, &url).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_server_without_a_decision_log_refuses_outcomes() {
    let s = common::start_server(|_, c| c.no_decision_log = true).await;
    let (status, body) = report(
        &s,
        &common::ingest_client(),
        json!({ "outcomes": [{ "vehicle_id": "taxi-1", "kind": "abandoned", "occurred_at": 1_467_590_400 }] }),
    )
    .await;
    assert_eq!(status, 403, "{body}");
    assert!(
        body["error"].as_str().unwrap().contains("decision log"),
        "{body}"
    );
}
