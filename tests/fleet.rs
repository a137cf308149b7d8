//! Fleet deployment: replicas sharing one store follow the deployment row (published bytes, validated as
//! a local load), report themselves in the fleet view, and share ingested traffic. On SQLite for one
//! process (always runs) and on PostgreSQL for three replicas plus a late one (when
//! `CAC_TEST_POSTGRES_URL` is set: `scripts/test.sh` starts a throw-away server).
mod common;

use std::path::Path;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use serde_json::{json, Value};

/// Checkpoints `m/v1`, `m/v2` and `m/v3` (three different networks) in one folder that replicas copy, so
/// every replica has byte-identical versions.
fn versions() -> tempfile::TempDir {
    let src = tempfile::tempdir().unwrap();
    for (v, seed) in [("v1", 11), ("v2", 12), ("v3", 13)] {
        common::write_random_actor(src.path(), "m", v, seed);
    }
    src
}

/// A replica serving `m/v1` from its own model folder (holding the `versions` listed) on `db_url`.
async fn replica(src: &Path, db_url: &str, id: &str, versions: &[&str]) -> common::TestServer {
    let (src, db_url, id) = (src.to_path_buf(), db_url.to_string(), id.to_string());
    let versions: Vec<String> = versions.iter().map(|v| v.to_string()).collect();
    common::start_server(move |dir, c| {
        let models = dir.join("fleet-models");
        for v in &versions {
            common::copy_tree(&src.join("m").join(v), &models.join("m").join(v));
        }
        c.model = models.join("m").join("v1");
        c.model_dir = models;
        c.database_url = Some(db_url);
        c.replica_id = Some(id);
        c.fleet_poll_ms = 200;
        c.no_snapshot_file = true;
    })
    .await
}

fn admin(s: &common::TestServer) -> (reqwest::Client, String) {
    (reqwest::Client::new(), s.admin.clone().unwrap())
}

async fn admin_json(
    s: &common::TestServer,
    method: reqwest::Method,
    path: &str,
    body: Option<Value>,
) -> (u16, Value) {
    let (client, base) = admin(s);
    let mut req = client
        .request(method, format!("{base}{path}"))
        .bearer_auth(common::ADMIN_TOKEN);
    if let Some(b) = body {
        req = req.json(&b);
    }
    let resp = req.send().await.unwrap();
    let status = resp.status().as_u16();
    (status, resp.json().await.unwrap())
}

async fn serving(s: &common::TestServer) -> String {
    let v = common::get_json(&format!("{}/readyz", s.http)).await;
    v["model_version"].as_str().unwrap().to_string()
}

async fn fleet(s: &common::TestServer) -> Value {
    admin_json(s, reqwest::Method::GET, "/admin/v1/fleet", None)
        .await
        .1
}

/// Flips one byte of every published weight file of `m/<version>`, as a bad disk or a bad writer would.
async fn corrupt_published(store: &cac_serve::serve::store::Store, version: &str) {
    use cac_serve::serve::store::Store;
    let sql = match store {
        Store::Postgres(_) => {
            "UPDATE model_files SET bytes = overlay(bytes placing '\\x00'::bytea from 200 for 1) \
             WHERE name = 'm' AND version = $1"
        }
        Store::Sqlite(_) => {
            "UPDATE model_files SET bytes = substr(bytes, 1, 199) || x'00' || substr(bytes, 201) \
             WHERE name = 'm' AND version = ?"
        }
    };
    let changed = match store {
        Store::Postgres(p) => sqlx::query(sql)
            .bind(version)
            .execute(p)
            .await
            .unwrap()
            .rows_affected(),
        Store::Sqlite(p) => sqlx::query(sql)
            .bind(version)
            .execute(p)
            .await
            .unwrap()
            .rows_affected(),
    };
    assert!(changed > 0);
}

/// One process on SQLite: publish and deploy by admin call, the follower swaps; a corrupt published
/// version is refused, the old one keeps serving, and the fleet view says why.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn one_process_on_sqlite_follows_its_deployment_and_refuses_a_corrupt_version() {
    let src = versions();
    let db = tempfile::tempdir().unwrap();
    // The store's folder does not exist yet: the server creates it (the image's data volume case).
    let url = format!(
        "sqlite://{}",
        db.path().join("new/sub/fleet.sqlite").display()
    );
    let s = replica(src.path(), &url, "solo", &["v1", "v2", "v3"]).await;
    assert_eq!(serving(&s).await, "m/v1");
    use reqwest::Method;
    let (st, v) = admin_json(
        &s,
        Method::PUT,
        "/admin/v1/deployments/m",
        Some(json!({ "version": "v2" })),
    )
    .await;
    assert_eq!(st, 404, "v2 is not published yet: {v}");
    for v in ["v2", "v3"] {
        let (st, body) = admin_json(
            &s,
            Method::POST,
            "/admin/v1/models/publish",
            Some(json!({ "name": "m", "version": v })),
        )
        .await;
        assert_eq!(st, 200, "{body}");
    }
    let (st, d) = admin_json(
        &s,
        Method::PUT,
        "/admin/v1/deployments/m",
        Some(json!({ "version": "v2", "by": "test" })),
    )
    .await;
    assert_eq!(st, 200, "{d}");
    assert_eq!(
        (
            d["version"].as_str(),
            d["revision"].as_i64(),
            d["updated_by"].as_str()
        ),
        (Some("v2"), Some(1), Some("test"))
    );
    common::eventually(|| async { (serving(&s).await == "m/v2").then_some(()) }).await;

    // A canary in the deployment: every replica lets v3 answer half of the vehicles; taken away again.
    let canary = json!({ "version": "v2", "canary_version": "v3", "canary_share": 0.5 });
    let (st, d) = admin_json(&s, Method::PUT, "/admin/v1/deployments/m", Some(canary)).await;
    assert_eq!(st, 200, "{d}");
    let c = common::eventually(|| async {
        let (st, c) = admin_json(&s, Method::GET, "/admin/v1/models/candidate", None).await;
        (st == 200).then_some(c)
    })
    .await;
    assert_eq!(
        (
            c["role"].as_str(),
            c["model"]["version"].as_str(),
            c["share"].as_f64()
        ),
        (Some("canary"), Some("v3"), Some(0.5))
    );
    let (st, _) = admin_json(
        &s,
        Method::PUT,
        "/admin/v1/deployments/m",
        Some(json!({ "version": "v2" })),
    )
    .await;
    assert_eq!(st, 200);
    common::eventually(|| async {
        let (st, _) = admin_json(&s, Method::GET, "/admin/v1/models/candidate", None).await;
        (st == 404).then_some(())
    })
    .await;

    let store = cac_serve::serve::store::Store::connect(&url).await.unwrap();
    corrupt_published(&store, "v3").await;
    // Deleting the local v3 makes the replica take the published (corrupt) bytes.
    std::fs::remove_dir_all(s.dir.path().join("fleet-models/m/v3")).unwrap();
    let (st, _) = admin_json(
        &s,
        Method::PUT,
        "/admin/v1/deployments/m",
        Some(json!({ "version": "v3" })),
    )
    .await;
    assert_eq!(st, 200);
    let view = common::eventually(|| async {
        let v = fleet(&s).await;
        let r = &v["replicas"][0];
        (r["revision"] == 4 && r["error"].is_string()).then_some(v)
    })
    .await;
    let r = &view["replicas"][0];
    assert_eq!(r["replica_id"], "solo");
    assert_eq!(
        r["model_version"], "v2",
        "the old model keeps serving: {view}"
    );
    assert!(r["error"].as_str().unwrap().contains("sha256"), "{view}");
    assert_eq!(serving(&s).await, "m/v2");
    assert!(
        !s.dir.path().join("fleet-models/m/v3").exists(),
        "the refused bytes are not left on disk"
    );
    assert_eq!(view["published"].as_array().unwrap().len(), 2);
}

/// Three replicas on one PostgreSQL: a rollout by an admin call on replica 1 reaches all three within a
/// few seconds while they answer load, with no failed request and every answer from a version active at
/// the time; a replica started later comes up on the deployed version; a corrupt published version is
/// refused everywhere while the old one keeps serving; traffic ingested at replica 2 is served by replica 3.
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn three_replicas_on_postgres_roll_out_together() {
    let Ok(url) = std::env::var("CAC_TEST_POSTGRES_URL") else {
        eprintln!("note: CAC_TEST_POSTGRES_URL is not set; skipping the three-replica fleet test");
        return;
    };
    common::truncate_postgres(
        &url,
        "model_files, model_versions, deployments, replicas, traffic_live",
    )
    .await;
    let src = versions();
    let r1 = replica(src.path(), &url, "r1", &["v1", "v2"]).await;
    let r2 = replica(src.path(), &url, "r2", &["v1"]).await;
    let r3 = replica(src.path(), &url, "r3", &["v1"]).await;
    let all = [&r1, &r2, &r3];
    for r in all {
        assert_eq!(serving(r).await, "m/v1");
    }
    let view = common::eventually(|| async {
        let v = fleet(&r2).await;
        (v["replicas"].as_array().unwrap().len() == 3).then_some(v)
    })
    .await;
    assert_eq!(view["replicas"][0]["replica_id"], "r1");

    // Load on every replica while replica 1 publishes v2 and deploys it.
    let started = Instant::now();
    let stop = Arc::new(AtomicBool::new(false));
    let loaders: Vec<_> = all
        .iter()
        .enumerate()
        .map(|(i, r)| {
            let http = r.http.clone();
            let stop = stop.clone();
            tokio::spawn(async move {
                common::post_actions_until(&http, i as u32, stop, 50, started).await
            })
        })
        .collect();
    tokio::time::sleep(Duration::from_millis(300)).await;
    use reqwest::Method;
    let (st, body) = admin_json(
        &r1,
        Method::POST,
        "/admin/v1/models/publish",
        Some(json!({ "name": "m", "version": "v2" })),
    )
    .await;
    assert_eq!(st, 200, "{body}");
    let deployed_at = Instant::now();
    let (st, d) = admin_json(
        &r1,
        Method::PUT,
        "/admin/v1/deployments/m",
        Some(json!({ "version": "v2" })),
    )
    .await;
    assert_eq!(st, 200, "{d}");
    let revision = d["revision"].as_i64().unwrap();
    for r in all {
        common::eventually(|| async { (serving(r).await == "m/v2").then_some(()) }).await;
    }
    let rollout = deployed_at.elapsed();
    assert!(rollout < Duration::from_secs(3), "rollout took {rollout:?}");
    tokio::time::sleep(Duration::from_millis(300)).await;
    stop.store(true, Ordering::Relaxed);
    for (i, l) in loaders.into_iter().enumerate() {
        let answers = l.await.unwrap();
        // Versions only move forward: nothing sent after a replica's first v2 answer arrived is v1.
        let first_v2 = answers
            .iter()
            .filter(|a| a.body["model_version"] == "m/v2")
            .map(|a| a.received_us)
            .min()
            .unwrap_or_else(|| panic!("replica {} never answered with v2", i + 1));
        for a in &answers {
            let v = a.body["model_version"].as_str().unwrap();
            assert!(v == "m/v1" || v == "m/v2", "{v}");
            assert!(
                !(v == "m/v1" && a.sent_us > first_v2),
                "replica {} answered v1 after it served v2",
                i + 1
            );
        }
    }
    let view = common::eventually(|| async {
        let v = fleet(&r3).await;
        let followed = v["replicas"].as_array().unwrap().iter().all(|r| {
            r["model_version"] == "v2" && r["revision"] == revision && r["error"].is_null()
        });
        followed.then_some(v)
    })
    .await;
    assert_eq!(view["deployments"][0]["version"], "v2");

    // A replica started later comes up on the deployed version, before its first answer.
    let late = replica(src.path(), &url, "r4", &["v1"]).await;
    assert_eq!(serving(&late).await, "m/v2");

    // A corrupt published version is refused everywhere; v2 keeps serving.
    let store = cac_serve::serve::store::Store::connect(&url).await.unwrap();
    let v3 = cac_serve::serve::control::fleet::read_for_publish(&src.path().join("m/v3"), "test")
        .unwrap();
    store.publish(&v3).await.unwrap();
    corrupt_published(&store, "v3").await;
    let (st, d) = admin_json(
        &r2,
        Method::PUT,
        "/admin/v1/deployments/m",
        Some(json!({ "version": "v3" })),
    )
    .await;
    assert_eq!(st, 200, "{d}");
    let bad_revision = d["revision"].as_i64().unwrap();
    let view = common::eventually(|| async {
        let v = fleet(&r1).await;
        let refused = v["replicas"].as_array().unwrap().iter().all(|r| {
            r["revision"] == bad_revision && r["error"].is_string() && r["model_version"] == "v2"
        });
        refused.then_some(v)
    })
    .await;
    assert_eq!(view["replicas"].as_array().unwrap().len(), 4, "{view}");
    for r in [&r1, &r2, &r3, &late] {
        assert_eq!(serving(r).await, "m/v2");
    }

    // Traffic ingested at replica 2 is served by replica 3 within its refresh interval.
    let (lat, lng) = common::center(4, 6);
    let now = chrono::Utc::now().timestamp();
    let resp = common::ingest_client()
        .post(format!("{}/v1/traffic", r2.http))
        .json(
            &json!({ "observations": [{ "row": 4, "col": 6, "event_time": now, "demand": 7.0 }] }),
        )
        .send()
        .await
        .unwrap();
    assert_eq!(resp.status(), 200);
    common::eventually(|| async {
        let state = json!({ "lat": lat, "lng": lng, "timestamp": now });
        let v = common::post_json(&format!("{}/v1/action", r3.http), &state).await;
        matches!(v["features"]["source"].as_str(), Some("live" | "mixed")).then_some(())
    })
    .await;
    store.close().await;
}
