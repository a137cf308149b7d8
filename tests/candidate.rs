//! Shadow and canary: a shadow scores every state beside the live model off the response path (metrics and
//! the decision log show the comparison), a canary answers a sticky share of vehicles, and an admin
//! promotes or drops either.
mod common;

use cac_core::testing::{assert_close, assert_not_close};
use reqwest::Method;
use serde_json::{json, Value};

/// The shadow metrics are process-wide (one recorder for every server of this test binary), so the tests
/// that read them run one at a time.
static ONE_AT_A_TIME: tokio::sync::Mutex<()> = tokio::sync::Mutex::const_new(());

/// Two versions of `m` with different weights (v1 is the one served at start).
async fn server() -> common::TestServer {
    common::start_server(|dir, c| {
        common::write_random_actor(&dir.join("models"), "m", "v2", 99);
        c.model = dir.join("models/m/v1"); // v2 is `latest` now
    })
    .await
}

async fn admin(
    s: &common::TestServer,
    method: Method,
    path: &str,
    body: Option<Value>,
) -> (u16, Value) {
    let mut req = reqwest::Client::new()
        .request(method, format!("{}{path}", s.admin.as_ref().unwrap()))
        .bearer_auth(common::ADMIN_TOKEN);
    if let Some(b) = body {
        req = req.json(&b);
    }
    let resp = req.send().await.unwrap();
    let status = resp.status().as_u16();
    (status, resp.json().await.unwrap_or(Value::Null))
}

async fn ask(s: &common::TestServer, i: u32, vehicle: Option<&str>) -> Value {
    let (lat, lng) = common::center(i % 6, (i * 3) % 8);
    let mut state = json!({ "lat": lat, "lng": lng, "timestamp": 1_467_590_400 + i as i64 * 300 });
    if let Some(v) = vehicle {
        state["vehicle_id"] = json!(v);
    }
    common::post_json(&format!("{}/v1/action", s.http), &state).await
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_shadow_is_compared_off_the_response_path_and_logged() {
    let _one = ONE_AT_A_TIME.lock().await;
    let s = server().await;
    let compared = "cac_shadow_compared_total";
    let (before, kl_before) = (
        common::metric_sum(&s.http, compared).await,
        common::metric_sum(&s.http, "cac_shadow_kl_sum").await,
    );
    let (st, body) = admin(
        &s,
        Method::POST,
        "/admin/v1/models/shadow",
        Some(json!({ "name": "m", "version": "v2" })),
    )
    .await;
    assert_eq!(st, 200, "{body}");
    let (_, c) = admin(&s, Method::GET, "/admin/v1/models/candidate", None).await;
    assert_eq!(
        (c["role"].as_str(), c["model"]["version"].as_str()),
        (Some("shadow"), Some("v2"))
    );
    for i in 0..60 {
        let v = ask(&s, i, Some("taxi-1")).await;
        assert_eq!(v["model_version"], "m/v1", "a shadow never answers");
    }
    common::eventually(|| async {
        (common::metric_sum(&s.http, compared).await - before >= 60.0).then_some(())
    })
    .await;
    let agree = common::metric_sum(&s.http, "cac_shadow_compared_total{agree=\"true\"}").await;
    let shares_live = common::metric_sum(&s.http, "cac_shadow_action_total{model=\"live\"").await;
    let shares_shadow =
        common::metric_sum(&s.http, "cac_shadow_action_total{model=\"shadow\"").await;
    assert!(shares_live >= 60.0 && shares_shadow >= 60.0);
    assert!(
        common::metric_sum(&s.http, "cac_shadow_kl_sum").await > kl_before,
        "two different networks differ"
    );
    assert!(agree <= common::metric_sum(&s.http, compared).await);
    // The decision log has both distributions.
    let rows = common::eventually(|| async {
        let store = cac_serve::serve::store::Store::connect(&s.db_url)
            .await
            .unwrap();
        let rows = store.decisions_between(0, i64::MAX).await.unwrap();
        (rows.len() >= 60 && rows.iter().all(|r| r.shadow.is_some())).then_some(rows)
    })
    .await;
    let shadow = rows[0].shadow.as_ref().unwrap();
    assert_eq!(shadow.model_version, "v2");
    assert!((shadow.probs.iter().sum::<f32>() - 1.0).abs() < 1e-4);
    assert_not_close(
        &shadow.probs,
        &rows[0].probs,
        "the shadow's and the live model's distributions",
    );

    // Promote: v2 answers from now on and is what /admin/v1/models calls active; the candidate is gone.
    let (st, _) = admin(&s, Method::POST, "/admin/v1/models/candidate/promote", None).await;
    assert_eq!(st, 200);
    assert_eq!(ask(&s, 1, None).await["model_version"], "m/v2");
    let (st, _) = admin(&s, Method::GET, "/admin/v1/models/candidate", None).await;
    assert_eq!(st, 404);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_shadow_of_the_live_model_agrees_everywhere() {
    let _one = ONE_AT_A_TIME.lock().await;
    let s = server().await;
    let before = common::metric_sum(&s.http, "cac_shadow_compared_total{agree=\"false\"}").await;
    let (st, _) = admin(
        &s,
        Method::POST,
        "/admin/v1/models/shadow",
        Some(json!({ "name": "m", "version": "v1" })),
    )
    .await;
    assert_eq!(st, 200);
    for i in 0..30 {
        ask(&s, i, None).await;
    }
    let rows = common::eventually(|| async {
        let store = cac_serve::serve::store::Store::connect(&s.db_url)
            .await
            .unwrap();
        let rows = store.decisions_between(0, i64::MAX).await.unwrap();
        (rows.len() >= 30).then_some(rows)
    })
    .await;
    // A second load of the same files, scored off the response path (in whatever batch the inference thread
    // makes): the same answer up to the rounding of its batch row.
    for r in &rows {
        assert_close(
            &r.shadow.as_ref().unwrap().probs,
            &r.probs,
            "the same network, the same answer",
        );
    }
    assert_eq!(
        common::metric_sum(&s.http, "cac_shadow_compared_total{agree=\"false\"}").await,
        before
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_canary_answers_a_sticky_share_of_vehicles() {
    let _one = ONE_AT_A_TIME.lock().await;
    let s = server().await;
    let (st, body) = admin(
        &s,
        Method::POST,
        "/admin/v1/models/canary",
        Some(json!({ "name": "m", "version": "v2", "share": 0.3 })),
    )
    .await;
    assert_eq!(st, 200, "{body}");
    let (st, _) = admin(
        &s,
        Method::POST,
        "/admin/v1/models/canary",
        Some(json!({ "name": "m", "version": "v2", "share": 1.5 })),
    )
    .await;
    assert_eq!(st, 422, "a share outside [0, 1]");
    let mut on_canary = 0;
    for v in 0..200 {
        let id = format!("taxi-{v}");
        let first = ask(&s, v, Some(&id)).await["model_version"].clone();
        let again = ask(&s, v + 7, Some(&id)).await["model_version"].clone();
        assert_eq!(first, again, "{id} is sticky");
        assert_eq!(
            first == "m/v2",
            cac_serve::serve::serving::candidate::bucket(&id) < 0.3,
            "{id}: the share is the hash's"
        );
        on_canary += (first == "m/v2") as u32;
    }
    assert!(
        (40..80).contains(&on_canary),
        "{on_canary} of 200 vehicles on a 0.3 canary"
    );
    assert_eq!(
        ask(&s, 3, None).await["model_version"],
        "m/v1",
        "no vehicle id: the live model"
    );
    // The decision log says which model answered each vehicle.
    let rows = common::eventually(|| async {
        let store = cac_serve::serve::store::Store::connect(&s.db_url)
            .await
            .unwrap();
        let rows = store.decisions_between(0, i64::MAX).await.unwrap();
        (rows.len() >= 401).then_some(rows)
    })
    .await;
    let logged_canary = rows.iter().filter(|r| r.model_version == "v2").count();
    assert_eq!(logged_canary, 2 * on_canary as usize);
    // Dropped: everyone is on the live model again.
    let (st, _) = admin(&s, Method::DELETE, "/admin/v1/models/candidate", None).await;
    assert_eq!(st, 200);
    for v in 0..50 {
        assert_eq!(
            ask(&s, v, Some(&format!("taxi-{v}"))).await["model_version"],
            "m/v1"
        );
    }
}

/// A candidate set through the admin API is set again after a restart (as the live model an admin loaded
/// is), until it is dropped.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_candidate_survives_a_restart_until_dropped() {
    let _one = ONE_AT_A_TIME.lock().await;
    let shared = tempfile::tempdir().unwrap();
    let models = shared.path().join("models");
    common::write_random_actor(&models, "m", "v1", 11);
    common::write_random_actor(&models, "m", "v2", 99);
    let start = || {
        let models = models.clone();
        common::start_server(move |_, c| {
            c.model = models.join("m/v1");
            c.model_dir = models;
        })
    };
    let mut s = start().await;
    let (st, body) = admin(
        &s,
        Method::POST,
        "/admin/v1/models/canary",
        Some(json!({ "name": "m", "version": "v2", "share": 0.25 })),
    )
    .await;
    assert_eq!(st, 200, "{body}");
    s.shutdown().await;

    let mut s = start().await;
    let (st, body) = admin(&s, Method::GET, "/admin/v1/models/candidate", None).await;
    assert_eq!(st, 200, "{body}");
    assert_eq!(
        (&body["model"]["version"], &body["role"], &body["share"]),
        (&json!("v2"), &json!("canary"), &json!(0.25)),
        "{body}"
    );
    let (st, _) = admin(&s, Method::DELETE, "/admin/v1/models/candidate", None).await;
    assert_eq!(st, 200);
    s.shutdown().await;

    let s = start().await;
    let (st, _) = admin(&s, Method::GET, "/admin/v1/models/candidate", None).await;
    assert_eq!(st, 404, "a dropped candidate stays dropped");
}
