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
