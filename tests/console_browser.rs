//! The operator console in a real browser: headless Chromium (Debian's `chromium` and `chromium-driver`)
//! driven over WebDriver (fantoccini) against a real server on loopback. Skipped with a message when no
//! browser is installed, unless `CAC_REQUIRE_BROWSER=1` (scripts/test.sh sets it once it installed one).
//! Screenshots are written under `target/tmp/console/` as test artefacts.
mod common;

use std::path::PathBuf;

use chrono::Utc;
use common::browser::{browser, driver, wait_for};
use fantoccini::{Client, Locator};
use serde_json::{json, Value};

async fn select_layer(c: &Client, layer: &str) {
    let select = c.find(Locator::Css("#layer")).await.unwrap();
    select.select_by_value(layer).await.unwrap();
}

const FILLS: &str =
    "Array.from(document.querySelectorAll('#cells rect')).map(r => getComputedStyle(r).fill)";

async fn screenshot(c: &Client, name: &str) -> PathBuf {
    let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("console");
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join(name);
    std::fs::write(&path, c.screenshot().await.unwrap()).unwrap();
    eprintln!("screenshot: {}", path.display());
    path
}

/// Live observations for `cells` at `at` (values that differ per cell), until the snapshot holds them.
async fn ingest(s: &common::TestServer, cells: &[(u32, u32)], at: chrono::DateTime<Utc>) {
    let obs: Vec<Value> = cells
        .iter()
        .map(|&(row, col)| {
            let wave = ((row as f32 * 0.35).sin() + (col as f32 * 0.25).cos() + 2.0) * 3.0;
            json!({ "row": row, "col": col, "event_time": at, "demand": wave, "volume": 3.0 * wave,
                    "speed_kmh": 60.0 - 4.0 * wave, "wait_minutes": wave })
        })
        .collect();
    for chunk in obs.chunks(500) {
        let resp = common::ingest_client()
            .post(format!("{}/v1/traffic", s.http))
            .json(&json!({ "observations": chunk }))
            .send()
            .await
            .unwrap();
        assert_eq!(resp.status(), 200, "{:?}", resp.text().await);
    }
    let (core, want) = (s.core().clone(), cells.len());
    common::eventually(|| {
        let core = core.clone();
        async move { (core.traffic().snapshot().live_len() >= want).then_some(()) }
    })
    .await;
}

/// Publishes `m/v2` and asks the admin API to deploy it with an off-policy report that does not bound it
/// below the live model: refused (409), and the verdict is kept for the console.
async fn refuse_by_the_gate(s: &common::TestServer) {
    let publish = json!({ "name": "m", "version": "v2" });
    assert_eq!(
        common::admin_post(s, "/admin/v1/models/publish", &publish).await,
        200
    );
    let estimate = json!({ "candidate": "m/v2", "by": [["DR", { "estimate": 10.5, "low": 8.5, "high": 12.5 }]] });
    let report = json!({ "rows": [
        { "log_seed": 0, "name": "m/v2", "estimates": estimate },
        { "log_seed": 0, "name": "behaviour (the log's own mean)", "seek_minutes": 12.0, "seeks": 300 },
    ] });
    let status = reqwest::Client::new()
        .put(format!(
            "{}/admin/v1/deployments/m",
            s.admin.as_ref().unwrap()
        ))
        .bearer_auth(common::ADMIN_TOKEN)
        .json(&json!({ "version": "v2", "ope_report": report }))
        .send()
        .await
        .unwrap()
        .status();
    assert_eq!(status.as_u16(), 409);
}

async fn active_version(s: &common::TestServer) -> String {
    let (_, list) = common::admin_get(s, "/admin/v1/models").await;
    let active = list["models"]
        .as_array()
        .unwrap()
        .iter()
        .find(|m| m["active"] == true);
    active.unwrap()["version"].as_str().unwrap().to_string()
}

#[tokio::test]
async fn the_console_draws_the_grid_switches_layers_rolls_back_and_needs_the_token() {
    let Some(d) = driver().await else { return };
    let s = common::start_server(|_, _| {}).await;
    let admin = s.admin.clone().unwrap();
    common::write_random_actor(&s.models(), "m", "v2", 12);
    let load = json!({ "name": "m", "version": "v2" });
    assert_eq!(
        common::admin_post(&s, "/admin/v1/models/load", &load).await,
        200
    );
    ingest(&s, &[(2, 2), (2, 3), (3, 4), (4, 5)], Utc::now()).await;
    refuse_by_the_gate(&s).await;

    let c = browser(&d).await;
    c.goto(&format!("{admin}/admin/#token={}", common::ADMIN_TOKEN))
        .await
        .unwrap();
    // One element per cell of the 6 x 8 grid, and the token left the address bar.
    wait_for(&c, "document.querySelectorAll('#cells rect').length", |v| {
        v == 48
    })
    .await;
    assert!(!c.current_url().await.unwrap().as_str().contains("token"));
    // The inaccessible cell (row 1, col 1) is shaded and has no arrow.
    let blocked = wait_for(
        &c,
        "(() => { const r = document.querySelector('#cells rect[data-cell=\"9\"]'); \
         return [r.classList.contains('blocked'), getComputedStyle(r).fill]; })()",
        |v| v[0] == true,
    )
    .await;
    assert_eq!(blocked[1], "rgb(158, 158, 158)");
    let arrows = c
        .execute(
            "return document.querySelectorAll('#arrows > *').length;",
            vec![],
        )
        .await
        .unwrap();
    assert_eq!(arrows, 47, "one mark per accessible cell");

    // Switching the layer recolours the cells: to demand (live cells shaded, the rest white), to origin.
    let entropy: Value = c
        .execute(&format!("return {FILLS};"), vec![])
        .await
        .unwrap();
    select_layer(&c, "demand").await;
    let demand = wait_for(&c, FILLS, |v| *v != entropy).await;
    assert_eq!(demand[40], "rgb(255, 255, 255)", "no traffic in cell 40");
    assert_ne!(demand[18], "rgb(255, 255, 255)", "live demand in cell 18");
    select_layer(&c, "origin").await;
    let origin = wait_for(&c, FILLS, |v| *v != demand).await;
    assert_eq!(origin[18], "rgb(26, 152, 80)", "live");
    assert_eq!(origin[40], "rgb(215, 48, 39)", "missing");
    screenshot(&c, "console-tiny.png").await;

    // The off-policy gate's verdict on m/v2: the candidate's estimate beside the live model's, refused.
    let gate = wait_for(
        &c,
        "[...document.querySelectorAll('#ope tbody tr[data-candidate=\"m/v2\"] td')].map(t => t.textContent)",
        |v| v.as_array().is_some_and(|a| a.len() == 5),
    )
    .await;
    assert_eq!(gate[1], "10.50", "the candidate's estimate");
    assert_eq!(gate[2], "12.50", "its interval's upper end");
    assert_eq!(gate[3], "12.00", "the live model's mean seek");
    assert!(
        gate[4].as_str().unwrap().starts_with("refused: "),
        "{gate:?}"
    );

    // The rollback button serves the previous model again, as the admin API reports.
    assert_eq!(active_version(&s).await, "v2");
    wait_for(&c, "document.getElementById('rollback').disabled", |v| {
        v == false
    })
    .await;
    c.find(Locator::Css("#rollback"))
        .await
        .unwrap()
        .click()
        .await
        .unwrap();
    wait_for(
        &c,
        "document.getElementById('rollback-result').textContent",
        |v| v.as_str().is_some_and(|t| t.contains("m/v1")),
    )
    .await;
    assert_eq!(active_version(&s).await, "v1");

    // With a wrong token the page's calls are refused, and it says so.
    c.goto("about:blank").await.unwrap();
    c.goto(&format!("{admin}/admin/#token=not-the-admin-token"))
        .await
        .unwrap();
    wait_for(&c, "document.getElementById('status').textContent", |v| {
        v.as_str().is_some_and(|t| t.contains("refused (401)"))
    })
    .await;
    let cells = c
        .execute(
            "return document.querySelectorAll('#cells rect').length;",
            vec![],
        )
        .await
        .unwrap();
    assert_eq!(cells, 0, "no map without the token");
    c.close().await.unwrap();
}

#[tokio::test]
async fn the_console_draws_the_default_city_with_live_traffic() {
    let Some(d) = driver().await else { return };
    let default = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("models/default");
    let s = common::start_server(|_, c| {
        c.model = default;
    })
    .await;
    let city = s.core().active_model().city.clone();
    // Live traffic in two thirds of the accessible cells; the rest falls back to missing.
    let live: Vec<(u32, u32)> = city
        .accessible_cells()
        .filter(|c| (c.row + c.col) % 3 != 0)
        .map(|c| (c.row, c.col))
        .collect();
    ingest(&s, &live, Utc::now()).await;
    let c = browser(&d).await;
    c.goto(&format!(
        "{}/admin/#token={}",
        s.admin.as_ref().unwrap(),
        common::ADMIN_TOKEN
    ))
    .await
    .unwrap();
    let n = city.num_cells() as u64;
    wait_for(&c, "document.querySelectorAll('#cells rect').length", |v| {
        *v == n
    })
    .await;
    wait_for(&c, "document.getElementById('stats').textContent", |v| {
        v.as_str()
            .is_some_and(|t| t.contains("requests/s") && t.contains("decisions dropped"))
    })
    .await;
    let caption = c
        .find(Locator::Id("map-caption"))
        .await
        .unwrap()
        .text()
        .await
        .unwrap();
    assert!(caption.contains("one forward pass"), "{caption}");
    // The model panel leads with the mixed world (hails), the model's rows beside the references'.
    let mixed = wait_for(
        &c,
        "Array.from(document.querySelectorAll('#mixed-table tr')).map(r => r.textContent).join('|')",
        |v| v.as_str().is_some_and(|t| t.contains("Planner")),
    )
    .await;
    let mixed = mixed.as_str().unwrap();
    assert!(
        mixed.contains("CAC") && mixed.contains("Heuristic") && mixed.contains("10 %"),
        "{mixed}"
    );
    let order = c
        .execute(
            "return Array.from(document.querySelectorAll('#evaluation table')).map(t => t.id)",
            vec![],
        )
        .await
        .unwrap();
    assert_eq!(order, json!(["mixed-table", "evaluation-table"]));
    screenshot(&c, "console-default.png").await;
    c.close().await.unwrap();
}
