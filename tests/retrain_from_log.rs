//! The flywheel's first turn on the tiny city: vehicles drive by a real server's answers (each follows the
//! move it is told), report how their seeks ended, the decision log is exported with its outcomes, `prepare
//! --decisions` turns it into a data set, and `fit` trains a CAC model on the fleet's experience alone.
mod common;

use clap::Parser as _;
use serde_json::{json, Value};

use cac_serve::action::Action;
use cac_serve::city::{Cell, City};
use cac_serve::dataset::{Dataset, Split};
use cac_serve::prepare::from_log;

/// Drives `vehicle` for `steps` decisions from `start`, each step 5 minutes after the last, following every
/// told move; returns the last decision's request id and the cell its move enters.
async fn drive(
    s: &common::TestServer,
    city: &City,
    vehicle: &str,
    start: Cell,
    steps: u32,
) -> (String, u32) {
    let client = reqwest::Client::new();
    let mut cell = start;
    let mut last = (String::new(), 0);
    for k in 0..steps {
        let (lat, lng) = city.cell_center(cell);
        let resp = client
            .post(format!("{}/v1/action", s.http))
            .json(
                &json!({ "lat": lat, "lng": lng, "timestamp": 1_467_590_400 + 300 * k as i64,
                           "vehicle_id": vehicle }),
            )
            .send()
            .await
            .unwrap();
        assert_eq!(resp.status(), 200);
        let id = resp.headers()["x-request-id"].to_str().unwrap().to_string();
        let body: Value = resp.json().await.unwrap();
        // Unsampled: the vehicle is told the most likely allowed move, the first in action order among equals
        // (`cac_core::policy::argmax`, what the decision log records; `max_by` would take the last, and a
        // state whose distribution ties, e.g. before the store's profile is seeded, would then be logged as a
        // move the vehicle did not make).
        let told = body["actions"]
            .as_array()
            .unwrap()
            .iter()
            .filter(|a| !a["masked"].as_bool().unwrap())
            .fold(None::<&Value>, |best, a| match best {
                Some(b) if b["prob"].as_f64() >= a["prob"].as_f64() => Some(b),
                _ => Some(a),
            })
            .unwrap()
            .clone();
        let target = told["target_cell"].as_i64().unwrap() as u32;
        cell = city.cell_of_id(target);
        last = (id, target);
    }
    last
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_model_is_retrained_from_a_closed_loop_log_of_the_tiny_city() {
    let root = tempfile::tempdir().unwrap();
    let base = cac_serve::sim::testing::tiny_data_set(root.path(), 5, 20, 2, 1);
    let city = City::load(&base.join("city.json")).unwrap();
    let c = city.clone();
    let s = common::start_server(move |dir, config| {
        common::write_random_actor_for(&dir.join("models"), "tiny", "v1", 7, c);
        config.model = dir.join("models/tiny");
    })
    .await;
    // A cell every move of which stays on the grid: the middle of the tiny city.
    let start = Cell {
        row: city.rows / 2,
        col: city.cols / 2,
    };
    let (picked_up_after, pickup_cell) = drive(&s, &city, "robotaxi-1", start, 4).await;
    drive(&s, &city, "robotaxi-2", start, 3).await;
    let fare = 31.5;
    let now = chrono::Utc::now().to_rfc3339();
    let resp = common::ingest_client()
        .post(format!("{}/v1/outcomes", s.http))
        .json(&json!({ "outcomes": [
            { "vehicle_id": "robotaxi-1", "kind": "pickup", "occurred_at": now, "request_id": picked_up_after,
              "row": pickup_cell / city.cols, "col": pickup_cell % city.cols, "fare": fare },
            { "vehicle_id": "robotaxi-2", "kind": "abandoned", "occurred_at": now },
        ] }))
        .send()
        .await
        .unwrap();
    assert_eq!(resp.status(), 200);

    // Export (the log writer flushes every 100 ms: wait for all seven decisions).
    let (decisions, outcomes) = (root.path().join("d.jsonl"), root.path().join("o.jsonl"));
    common::eventually(|| async {
        common::export_log(&s.db_url, &decisions, Some(&outcomes)).await;
        (std::fs::read_to_string(&decisions).unwrap().lines().count() == 7).then_some(())
    })
    .await;

    // The same export estimates candidates off-policy: the served distributions are the behaviour.
    #[derive(clap::Parser)]
    struct Ope {
        #[command(flatten)]
        args: cac_serve::sim::ope::OpeArgs,
    }
    let (served, report) = (s.dir.path().join("models/tiny"), root.path().join("ope"));
    let ope = Ope::try_parse_from([
        "ope",
        "--data",
        base.to_str().unwrap(),
        "--log",
        decisions.to_str().unwrap(),
        "--outcomes",
        outcomes.to_str().unwrap(),
        "--candidate",
        served.to_str().unwrap(),
        "heuristic",
        "--rollouts",
        "2",
        "--bootstrap",
        "20",
        "--out",
        report.to_str().unwrap(),
    ])
    .unwrap();
    let ope_args = ope.args.clone();
    cac_serve::sim::ope::run(ope.args).unwrap();
    let doc: Value =
        serde_json::from_str(&std::fs::read_to_string(report.join("ope.json")).unwrap()).unwrap();
    let estimated: Vec<&Value> = doc["rows"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|r| r["estimates"].is_object())
        .collect();
    assert_eq!(estimated.len(), 2);
    for r in &estimated {
        assert_eq!(r["estimates"]["seeks"], 2, "{r}");
        assert_eq!(r["estimates"]["decisions"], 7, "{r}");
    }
    // Streamed from the export (the run above) or estimated from a sample held in memory (here every seek):
    // the same sums, so the weighted estimators agree.
    let sampled_report = root.path().join("ope-sampled");
    let mut sampled_args = ope_args.clone();
    sampled_args.sample_seeks = Some(100);
    sampled_args.out = sampled_report.clone();
    cac_serve::sim::ope::run(sampled_args).unwrap();
    let again: Value =
        serde_json::from_str(&std::fs::read_to_string(sampled_report.join("ope.json")).unwrap())
            .unwrap();
    for (a, b) in doc["rows"]
        .as_array()
        .unwrap()
        .iter()
        .zip(again["rows"].as_array().unwrap())
    {
        if !a["estimates"].is_object() {
            continue;
        }
        for j in 0..4 {
            let (x, y) = (
                a["estimates"]["by"][j][1]["estimate"].as_f64().unwrap(),
                b["estimates"]["by"][j][1]["estimate"].as_f64().unwrap(),
            );
            assert!(
                (x - y).abs() <= 1e-9 * x.abs().max(1.0),
                "{}: {x} vs {y}",
                a["estimates"]["by"][j][0]
            );
        }
    }

    let out = root.path().join("from-log");
    let counts = from_log::run(&decisions, Some(&outcomes), &base, &out, false).unwrap();
    assert_eq!(
        (counts.trajectories, counts.successful),
        (2, 1),
        "{counts:?}"
    );
    assert_eq!(
        (counts.not_followed, counts.unjoined_outcomes),
        (0, 0),
        "{counts:?}"
    );
    let ds = Dataset::load(&out).unwrap();

    // The same log exported as Parquet day folders (paths without an extension) prepares the same data set.
    let (days, outcome_days) = (root.path().join("d"), root.path().join("o"));
    common::export_log(&s.db_url, &days, Some(&outcome_days)).await;
    let from_parquet = root.path().join("from-parquet");
    let again = from_log::run(&days, Some(&outcome_days), &base, &from_parquet, false).unwrap();
    assert_eq!(again, counts);
    let twin = Dataset::load(&from_parquet).unwrap();
    assert_eq!(twin.transitions.state, ds.transitions.state);
    assert_eq!(twin.transitions.action, ds.transitions.action);
    assert_eq!(twin.transitions.next_state, ds.transitions.next_state);
    // Bit-exact by promise: the same rewards computed from the same fares.
    assert_eq!(twin.transitions.reward, ds.transitions.reward);

    let train: Vec<usize> = ds.trajectories.of(Split::Train).collect();
    assert_eq!(train.len(), 2, "the log's seeks alone train");
    let base_ds = Dataset::load(&base).unwrap();
    assert_eq!(
        ds.trajectories.of(Split::Test).count(),
        base_ds.trajectories.of(Split::Test).count(),
        "the base's test split is kept for evaluation"
    );
    let alpha = ds.meta.alpha;
    for &j in &train {
        let (a, n) = (
            ds.trajectories.start[j] as usize,
            ds.trajectories.len[j] as usize,
        );
        let steps = a..a + n;
        // One seek: each step's next state is the next step's state.
        for i in a..a + n - 1 {
            assert_eq!(ds.transitions.next_state[i], ds.transitions.state[i + 1]);
        }
        let last = a + n - 1;
        if ds.trajectories.success[j] == 1 {
            // robotaxi-1: three followed moves, the fourth move and the pickup where it led (or the
            // pickup in place when it was told PICKUP).
            assert!(n == 4 || n == 5, "{n} steps");
            assert_eq!(ds.transitions.action[last], Action::Pickup.index() as i64);
            assert_eq!(ds.transitions.done[last], 1.0);
            assert_eq!(
                ds.transitions.reward[last],
                cac_serve::mdp::reward(Some(fare), alpha)
            );
            assert_eq!(ds.trajectories.fare[j], fare as f32);
        } else {
            // robotaxi-2: two followed moves and the third, after which it gave up.
            assert_eq!(n, 3);
            assert!(steps.clone().all(|i| ds.transitions.done[i] == 0.0));
        }
        assert!(steps
            .filter(|&i| ds.transitions.done[i] == 0.0)
            .all(|i| ds.transitions.reward[i] == cac_serve::mdp::reward(None, alpha)));
    }

    // And CAC trains on it.
    #[derive(clap::Parser)]
    struct Fit {
        #[command(flatten)]
        args: cac_serve::rl::fit::FitArgs,
    }
    let model = root.path().join("retrained");
    let fit = Fit::try_parse_from([
        "fit",
        "--data",
        out.to_str().unwrap(),
        "--algo",
        "cac",
        "--steps",
        "20",
        "--save-every",
        "0",
        "--no-progress",
        "--name",
        "retrained",
        "--seed",
        "1",
        "--out",
        model.to_str().unwrap(),
    ])
    .unwrap();
    cac_serve::rl::fit::run(fit.args).unwrap();
    let manifest: Value = serde_json::from_str(
        &std::fs::read_to_string(
            cac_serve::checkpoint::resolve(&model)
                .unwrap()
                .join("manifest.json"),
        )
        .unwrap(),
    )
    .unwrap();
    assert_eq!(manifest["dataset_hash"], json!(ds.meta.dataset_hash));
}
