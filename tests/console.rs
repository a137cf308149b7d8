//! The operator console's routes over real HTTP on the admin listener of a real server (SQLite store):
//! the policy map is what a vehicle in each cell would be told, with each cell's traffic origin; the
//! serving statistics count what was served; the models view names the rollback target; every data
//! route needs the token while the page's files do not, and neither is on the public listener.
mod common;

use chrono::Utc;
use serde_json::json;

use cac_serve::city::Cell;

/// Live traffic for cells (2, 2) and (2, 3) at `at`, until the snapshot holds it.
async fn ingest_two_cells(s: &common::TestServer, at: chrono::DateTime<Utc>) {
    let obs = json!({ "observations": [
        { "row": 2, "col": 2, "event_time": at, "demand": 5.0, "volume": 30.0, "speed_kmh": 25.0, "wait_minutes": 4.0 },
        { "row": 2, "col": 3, "event_time": at, "demand": 1.0, "volume": 10.0, "speed_kmh": 40.0, "wait_minutes": 9.0 },
    ]});
    let resp = common::ingest_client()
        .post(format!("{}/v1/traffic", s.http))
        .json(&obs)
        .send()
        .await
        .unwrap();
    assert_eq!(resp.status(), 200, "{:?}", resp.text().await);
    let core = s.core().clone();
    common::eventually(|| {
        let core = core.clone();
        async move { (core.traffic().snapshot().live_len() >= 2).then_some(()) }
    })
    .await;
}

#[tokio::test]
async fn the_map_is_what_a_vehicle_in_each_cell_would_be_told() {
    let s = common::start_server(|_, _| {}).await;
    let city = common::tiny_city();
    let now = Utc::now();
    ingest_two_cells(&s, now).await;
    let t = city.time_slot(now);
    let (status, map) = common::admin_get(
        &s,
        &format!("/admin/v1/console/map?slot={}&day={}", t.slot, t.day),
    )
    .await;
    assert_eq!(status, 200, "{map}");
    assert_eq!(map["model_version"], "m/v1");
    assert_eq!(
        (map["rows"].as_u64(), map["cols"].as_u64()),
        (Some(6), Some(8))
    );
    assert_eq!(map["now"], false);
    let cells = map["cells"].as_array().unwrap();
    assert_eq!(cells.len(), 48, "one entry per grid cell");
    assert_eq!(map["pois"].as_array().unwrap().len(), 2);

    // The inaccessible cell has no distribution; every other one has a full, masked distribution.
    assert_eq!(cells[9]["accessible"], false);
    assert!(cells[9]["probs"].is_null() && cells[9]["entropy"].is_null());
    for c in cells.iter().filter(|c| c["accessible"] == true) {
        let p: Vec<f64> = serde_json::from_value(c["probs"].clone()).unwrap();
        assert_eq!(p.len(), 10);
        assert!((p.iter().sum::<f64>() - 1.0).abs() < 1e-4, "{c}");
        let e = c["entropy"].as_f64().unwrap();
        assert!((0.0..=10f64.ln() + 1e-6).contains(&e), "{c}");
    }
    // Cell 0 is the south-west corner: S, SW and W leave the grid, so they are masked to zero.
    let corner: Vec<f64> = serde_json::from_value(cells[0]["probs"].clone()).unwrap();
    for a in [4, 5, 6] {
        // Bit-exact by promise: a masked move gets exactly zero mass, not a rounded one.
        assert_eq!(corner[a], 0.0, "{corner:?}");
    }

    // Each cell's distribution is the one /v1/action serves for a vehicle at its centre at that time.
    for (row, col) in [(0, 0), (2, 2), (4, 6), (5, 7)] {
        let id = (row * 8 + col) as usize;
        let (lat, lng) = city.cell_center(Cell { row, col });
        let served = common::post_json(
            &format!("{}/v1/action", s.http),
            &json!({ "lat": lat, "lng": lng, "timestamp": now.timestamp() }),
        )
        .await;
        let want: Vec<f64> = served["actions"]
            .as_array()
            .unwrap()
            .iter()
            .map(|a| a["prob"].as_f64().unwrap())
            .collect();
        let got: Vec<f64> = serde_json::from_value(cells[id]["probs"].clone()).unwrap();
        for (g, w) in got.iter().zip(&want) {
            assert!(
                (g - w).abs() < 1e-4,
                "cell {id}: map {got:?} vs served {want:?}"
            );
        }
    }

    // The two live cells say so and carry their values; a cell without data says missing.
    assert_eq!(cells[18]["origin"], "live");
    assert_eq!(cells[18]["traffic"], json!([5.0, 30.0, 25.0, 4.0]));
    assert_eq!(cells[19]["origin"], "live");
    assert_eq!(cells[40]["origin"], "missing");
    assert!(cells[40]["traffic"].is_null());
    assert!(map["inference_ms"].as_f64().unwrap() >= 0.0);

    // Now (no time asked for), and times out of range.
    let (status, now_map) = common::admin_get(&s, "/admin/v1/console/map").await;
    assert_eq!((status, &now_map["now"]), (200, &json!(true)));
    assert_eq!(
        common::admin_get(&s, "/admin/v1/console/map?slot=288")
            .await
            .0,
        422
    );
    assert_eq!(
        common::admin_get(&s, "/admin/v1/console/map?day=7").await.0,
        422
    );
    assert_eq!(
        common::admin_get(&s, "/admin/v1/console/map?slot=-1")
            .await
            .0,
        400
    );
    assert_eq!(
        common::admin_get(&s, "/admin/v1/console/map?hour=3")
            .await
            .0,
        400
    );
}

#[tokio::test]
async fn the_stats_count_what_was_served() {
    let s = common::start_server(|_, _| {}).await;
    let (lat, lng) = common::center(2, 2);
    for _ in 0..25 {
        common::post_json(
            &format!("{}/v1/action", s.http),
            &json!({ "lat": lat, "lng": lng, "timestamp": 0 }),
        )
        .await;
    }
    let (status, stats) = common::admin_get(&s, "/admin/v1/console/stats").await;
    assert_eq!(status, 200, "{stats}");
    let serving = &stats["serving"];
    // The process-wide recorder is shared by every server of this test binary: at least ours.
    assert!(serving["requests_total"].as_u64().unwrap() >= 25, "{stats}");
    assert!(serving["requests_per_second"].as_f64().unwrap() > 0.0);
    assert!(serving["decisions_dropped_total"].is_u64(), "{stats}");
    let p = &serving["latency_ms"];
    assert!(
        p["p50"].as_f64().unwrap() <= p["p99"].as_f64().unwrap(),
        "{p}"
    );
    assert_eq!(stats["readiness"]["status"], "ready");
    assert!(stats["readiness"]["snapshot_age_seconds"]
        .as_f64()
        .is_some());
}

#[tokio::test]
async fn the_models_view_names_the_rollback_target() {
    let s = common::start_server(|_, _| {}).await;
    common::write_random_actor(&s.models(), "m", "v2", 12);
    let (_, first) = common::admin_get(&s, "/admin/v1/console/models").await;
    assert_eq!(first["active"]["version"], "v1");
    assert!(first["previous"].is_null() && first["candidate"].is_null());
    let load = json!({ "name": "m", "version": "v2" });
    assert_eq!(
        common::admin_post(&s, "/admin/v1/models/load", &load).await,
        200
    );
    let (_, after) = common::admin_get(&s, "/admin/v1/console/models").await;
    assert_eq!(after["active"]["version"], "v2");
    assert_eq!(after["previous"]["version"], "v1");
    assert_eq!(after["previous"]["active"], false);
}

#[tokio::test]
async fn data_routes_need_the_token_and_the_page_does_not() {
    let s = common::start_server(|_, _| {}).await;
    let admin = s.admin.clone().unwrap();
    let client = reqwest::Client::new();
    for path in [
        "/admin/v1/console/map",
        "/admin/v1/console/stats",
        "/admin/v1/console/models",
        "/admin/v1/console/report",
    ] {
        let resp = client.get(format!("{admin}{path}")).send().await.unwrap();
        assert_eq!(resp.status(), 401, "{path}");
        let wrong = client
            .get(format!("{admin}{path}"))
            .bearer_auth("not-the-admin-token-at-all")
            .send()
            .await
            .unwrap();
        assert_eq!(wrong.status(), 401, "{path}");
    }
    let page = client.get(format!("{admin}/admin/")).send().await.unwrap();
    assert_eq!(page.status(), 200);
    assert!(page.headers()["content-type"]
        .to_str()
        .unwrap()
        .starts_with("text/html"));
    assert!(page.text().await.unwrap().contains("console.js"));
    // The public listener serves neither the page nor its data.
    for path in ["/admin/", "/admin/v1/console/map"] {
        let resp = client
            .get(format!("{}{path}", s.http))
            .send()
            .await
            .unwrap();
        assert_eq!(resp.status(), 404, "{path}");
    }
    // The document lists the console's routes.
    let doc = common::get_json(&format!("{}/openapi.json", s.http)).await;
    for path in [
        "/admin/v1/console/map",
        "/admin/v1/console/stats",
        "/admin/v1/console/models",
        "/admin/v1/console/report",
    ] {
        assert!(doc["paths"][path]["get"].is_object(), "{path}");
    }
}

/// The console opens the active model's bundled report: served as the bundled bytes when they match the
/// manifest, 404 for a model without one, refused when the file was changed after the export.
#[tokio::test]
async fn the_active_models_report_is_served_as_bundled() {
    use cac_serve::checkpoint::{export_serving, Bundle, REPORT_FILE};
    let page = "<!DOCTYPE html><html><body><h1>report</h1></body></html>";
    let s = common::start_server(|dir, c| {
        let file = dir.join("index.html");
        std::fs::write(&file, page).unwrap();
        let bundle = Bundle {
            profile_table: None,
            report: Some(&file),
        };
        let with_report = dir.join("models/reported");
        export_serving(&c.model, &with_report, "v1", None, bundle).unwrap();
        c.model = with_report;
    })
    .await;
    let (_, models) = common::admin_get(&s, "/admin/v1/console/models").await;
    assert_eq!(models["report"], true, "{models}");
    let admin = s.admin.clone().unwrap();
    let get = || {
        reqwest::Client::new()
            .get(format!("{admin}/admin/v1/console/report"))
            .bearer_auth(common::ADMIN_TOKEN)
            .send()
    };
    let resp = get().await.unwrap();
    assert_eq!(resp.status(), 200);
    assert!(resp.headers()["content-type"]
        .to_str()
        .unwrap()
        .starts_with("text/html"));
    assert!(resp.headers()["content-security-policy"]
        .to_str()
        .unwrap()
        .contains("default-src 'none'"));
    assert_eq!(resp.text().await.unwrap(), page);
    // Changed after the export: refused, not served.
    let version = s.dir.path().join("models/reported/v1");
    std::fs::write(version.join(REPORT_FILE), "<h1>something else</h1>").unwrap();
    assert_eq!(get().await.unwrap().status(), 500);
    // A model without a report: 404, and the console's button says so.
    let plain = common::start_server(|_, _| {}).await;
    let (status, body) = common::admin_get(&plain, "/admin/v1/console/report").await;
    assert_eq!(status, 404, "{body}");
    let (_, models) = common::admin_get(&plain, "/admin/v1/console/models").await;
    assert_eq!(models["report"], false);
}
