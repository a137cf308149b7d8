//! `cac-server deploy --require-ope`: a published version is deployed only when the off-policy report bounds
//! its mean seek below the live model's on every log; a refusal writes no deployment.
mod common;

use clap::Parser as _;
use serde_json::json;

async fn cli(argv: &[&str]) -> anyhow::Result<()> {
    cac_serve::serve::cli::run(cac_serve::serve::cli::Cli::try_parse_from(argv).unwrap()).await
}

#[tokio::test]
async fn a_deployment_waits_for_an_off_policy_report_that_bounds_the_candidate_below_the_live_model(
) {
    let dir = tempfile::tempdir().unwrap();
    let models = dir.path().join("models");
    let (version, _, _) =
        common::write_random_actor_for(&models, "cac", "v2", 5, common::tiny_city());
    let url = format!("sqlite://{}", dir.path().join("fleet.sqlite").display());
    cli(&[
        "cac-server",
        "publish",
        "--from",
        version.to_str().unwrap(),
        "--database-url",
        &url,
    ])
    .await
    .unwrap();
    let report = |high: f64| {
        let path = dir.path().join(format!("ope-{high}.json"));
        let est = json!({ "candidate": "cac/v2", "by": [["DR", { "estimate": high - 1.0, "low": high - 2.0, "high": high }]] });
        let doc = json!({ "rows": [
            { "log_seed": 0, "name": "cac/v2", "estimates": est },
            { "log_seed": 0, "name": "behaviour (the log's own mean)", "seek_minutes": 12.0, "seeks": 300 },
        ] });
        std::fs::write(&path, doc.to_string()).unwrap();
        path
    };
    let deploy = |path: std::path::PathBuf| {
        let url = url.clone();
        async move {
            cli(&[
                "cac-server",
                "deploy",
                "--name",
                "cac",
                "--version",
                "v2",
                "--database-url",
                &url,
                "--require-ope",
                path.to_str().unwrap(),
            ])
            .await
        }
    };
    let refused = deploy(report(12.5)).await.unwrap_err().to_string();
    assert!(
        refused.contains("refused by the off-policy gate"),
        "{refused}"
    );
    let store = cac_serve::serve::store::Store::connect(&url).await.unwrap();
    assert!(
        store.deployment("cac").await.unwrap().is_none(),
        "a refusal deploys nothing"
    );
    deploy(report(11.0)).await.unwrap();
    assert_eq!(
        store.deployment("cac").await.unwrap().unwrap().version,
        "v2"
    );
    store.close().await;
}

/// An off-policy report on `m/v2` whose DR interval reaches `high` on each of two logs, the live model's
/// mean seek on them 12.0 and 12.5 minutes.
fn report_on_v2(high: f64) -> serde_json::Value {
    let est = |h: f64| json!({ "candidate": "m/v2", "by": [["DR", { "estimate": h - 1.0, "low": h - 2.0, "high": h }]] });
    json!({ "rows": [
        { "log_seed": 0, "name": "m/v2", "estimates": est(high) },
        { "log_seed": 0, "name": "behaviour (the log's own mean)", "seek_minutes": 12.0, "seeks": 300 },
        { "log_seed": 1, "name": "m/v2", "estimates": est(high - 0.5) },
        { "log_seed": 1, "name": "behaviour (the log's own mean)", "seek_minutes": 12.5, "seeks": 310 },
    ] })
}

/// The admin API's deployment with an `ope_report` on a running server: a refusal deploys nothing and
/// says why, and the fleet view keeps the verdict with the candidate's estimate beside the live model's
/// mean; a report that bounds the candidate below it deploys, and the replica serves it.
async fn the_admin_api_gates_a_deployment(database_url: Option<String>) {
    let s = common::start_server(move |_, c| {
        if let Some(url) = database_url {
            c.database_url = Some(url);
            c.no_snapshot_file = true;
        }
        c.fleet_poll_ms = 200;
    })
    .await;
    common::write_random_actor(&s.models(), "m", "v2", 12);
    let publish = json!({ "name": "m", "version": "v2" });
    assert_eq!(
        common::admin_post(&s, "/admin/v1/models/publish", &publish).await,
        200
    );
    let deploy = |high: f64| {
        let (admin, body) = (
            s.admin.clone().unwrap(),
            json!({ "version": "v2", "ope_report": report_on_v2(high), "by": "ci" }),
        );
        async move {
            let resp = reqwest::Client::new()
                .put(format!("{admin}/admin/v1/deployments/m"))
                .bearer_auth(common::ADMIN_TOKEN)
                .json(&body)
                .send()
                .await
                .unwrap();
            (
                resp.status().as_u16(),
                resp.json::<serde_json::Value>().await.unwrap(),
            )
        }
    };
    let (status, refused) = deploy(12.2).await;
    assert_eq!(status, 409, "{refused}");
    let why = refused["error"].as_str().unwrap();
    assert!(
        why.contains("off-policy gate") && why.contains("log 0"),
        "{why}"
    );
    let (_, fleet) = common::admin_get(&s, "/admin/v1/fleet").await;
    assert!(
        fleet["deployments"].as_array().unwrap().is_empty(),
        "a refusal deploys nothing: {fleet}"
    );
    let v = &fleet["ope_verdicts"][0];
    assert_eq!(
        (v["name"].as_str(), v["version"].as_str()),
        (Some("m"), Some("v2"))
    );
    assert_eq!(
        (v["passed"].as_bool(), v["logs"].as_i64()),
        (Some(false), Some(2))
    );
    assert_eq!(v["estimator"], "DR");
    assert_eq!(v["checked_by"], "ci");
    assert_eq!(v["candidate_high"].as_f64(), Some(12.2));
    assert_eq!(v["live_mean"].as_f64(), Some(12.25));
    assert!(
        (v["candidate_estimate"].as_f64().unwrap() - 10.95).abs() < 1e-9,
        "{v}"
    );

    let (status, d) = deploy(11.0).await;
    assert_eq!(status, 200, "{d}");
    assert_eq!(d["version"], "v2");
    let (_, fleet) = common::admin_get(&s, "/admin/v1/fleet").await;
    let verdicts = fleet["ope_verdicts"].as_array().unwrap();
    assert_eq!(
        verdicts.len(),
        1,
        "the newest check replaces the old: {fleet}"
    );
    assert_eq!(verdicts[0]["passed"], true);
    common::eventually(|| async {
        let r = common::get_json(&format!("{}/readyz", s.http)).await;
        (r["model_version"] == "m/v2").then_some(())
    })
    .await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_admin_api_gates_a_deployment_on_sqlite() {
    the_admin_api_gates_a_deployment(None).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_admin_api_gates_a_deployment_on_postgres() {
    let Ok(url) = std::env::var("CAC_TEST_POSTGRES_URL") else {
        eprintln!("note: CAC_TEST_POSTGRES_URL is not set; skipping the gate test on PostgreSQL");
        return;
    };
    common::truncate_postgres(
        &url,
        "model_files, model_versions, deployments, replicas, ope_verdicts",
    )
    .await;
    the_admin_api_gates_a_deployment(Some(url)).await;
}

/// `POST path` with `body` on `s`'s admin listener: the status and the JSON reply.
async fn admin_call(
    s: &common::TestServer,
    path: &str,
    body: serde_json::Value,
) -> (u16, serde_json::Value) {
    let resp = reqwest::Client::new()
        .post(format!("{}{path}", s.admin.as_ref().unwrap()))
        .bearer_auth(common::ADMIN_TOKEN)
        .json(&body)
        .send()
        .await
        .unwrap();
    let status = resp.status().as_u16();
    (status, resp.json().await.unwrap_or_default())
}

/// `--require-ope-gate`: no route lets a version answer vehicles without a passing verdict (a load, a
/// canary, a promotion; HTTP and gRPC), a report sent with a local canary or load is gated as a deployment's,
/// and a shadow, which answers nobody, needs none.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_server_that_requires_the_gate_lets_no_route_around_it() {
    let s = common::start_server(|_, c| c.require_ope_gate = true).await;
    common::write_random_actor(&s.models(), "m", "v2", 12);
    let why = |v: &serde_json::Value| v["error"].as_str().unwrap_or_default().to_string();

    let (status, r) = admin_call(
        &s,
        "/admin/v1/models/load",
        json!({ "name": "m", "version": "v2" }),
    )
    .await;
    assert_eq!(status, 409, "{r}");
    assert!(why(&r).contains("m/v2 has no verdict"), "{r}");
    let mut grpc = cac_serve::proto::admin_service_client::AdminServiceClient::connect(
        s.admin.clone().unwrap(),
    )
    .await
    .unwrap();
    let mut request = tonic::Request::new(cac_serve::proto::LoadModelRequest {
        name: "m".into(),
        version: "latest".into(),
    });
    let bearer = format!("Bearer {}", common::ADMIN_TOKEN).parse().unwrap();
    request.metadata_mut().insert("authorization", bearer);
    let refused = grpc.load_model(request).await.unwrap_err();
    assert_eq!(refused.code(), tonic::Code::FailedPrecondition, "{refused}");

    let (status, r) = admin_call(
        &s,
        "/admin/v1/models/shadow",
        json!({ "name": "m", "version": "v2" }),
    )
    .await;
    assert_eq!(status, 200, "a shadow answers nobody: {r}");
    let (status, r) = admin_call(&s, "/admin/v1/models/candidate/promote", json!({})).await;
    assert_eq!(status, 409, "a shadow is promoted only past the gate: {r}");

    let canary = |high: f64| json!({ "name": "m", "version": "v2", "share": 0.5, "ope_report": report_on_v2(high), "by": "ci" });
    let (status, r) = admin_call(&s, "/admin/v1/models/canary", canary(12.2)).await;
    assert_eq!(status, 409, "{r}");
    assert!(why(&r).contains("log 0"), "{r}");
    let (_, fleet) = common::admin_get(&s, "/admin/v1/fleet").await;
    assert_eq!(fleet["ope_verdicts"][0]["passed"], false, "{fleet}");
    let (status, r) = admin_call(
        &s,
        "/admin/v1/models/canary",
        json!({ "name": "m", "version": "v2", "share": 0.5 }),
    )
    .await;
    assert_eq!(status, 409, "the kept refusal still refuses: {r}");
    assert!(why(&r).contains("log 0"), "{r}");

    let (status, r) = admin_call(&s, "/admin/v1/models/canary", canary(11.0)).await;
    assert_eq!(status, 200, "{r}");
    let (status, r) = admin_call(&s, "/admin/v1/models/candidate/promote", json!({})).await;
    assert_eq!(status, 200, "{r}");
    assert_eq!(r["version"], "v2");
    let ready = common::get_json(&format!("{}/readyz", s.http)).await;
    assert_eq!(ready["model_version"], "m/v2", "{ready}");
}
