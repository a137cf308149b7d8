//! Fifty hot swaps under concurrent HTTP load on the real server: no request fails, and every response
//! names a model that was active at some moment while it was in flight (the check `loadgen swap` runs
//! against the release server in `scripts/load.sh`).
mod common;
#[path = "../examples/loadgen/swap_log.rs"]
mod swap_log;

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use serde_json::json;
use swap_log::{verify, Observed, Swap};

const SWAPS: usize = 50;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn fifty_swaps_under_load_fail_no_request_and_never_mix_versions() {
    let s = common::start_server(|_, c| c.max_wait_us = 100).await;
    common::write_random_actor(&s.models(), "m", "v2", 12);
    let started = Instant::now();
    let now_us = move || started.elapsed().as_micros() as u64;
    let stop = Arc::new(AtomicBool::new(false));
    let mut workers = Vec::new();
    for w in 0..4u32 {
        let (http, stop) = (s.http.clone(), stop.clone());
        workers.push(tokio::spawn(async move {
            common::post_actions_until(&http, w, stop, 0, started).await
        }));
    }
    let admin = reqwest::Client::new();
    let mut swaps = Vec::new();
    for k in 0..SWAPS {
        tokio::time::sleep(Duration::from_millis(10)).await;
        let version = if k % 2 == 0 { "v2" } else { "v1" };
        let sent_us = now_us();
        let resp = admin
            .post(format!(
                "{}/admin/v1/models/load",
                s.admin.as_ref().unwrap()
            ))
            .bearer_auth(common::ADMIN_TOKEN)
            .json(&json!({ "name": "m", "version": version }))
            .send()
            .await
            .unwrap();
        assert_eq!(
            resp.status(),
            200,
            "swap {k}: {}",
            resp.text().await.unwrap()
        );
        swaps.push(Swap {
            version: format!("m/{version}"),
            sent_us,
            done_us: now_us(),
        });
    }
    tokio::time::sleep(Duration::from_millis(20)).await;
    stop.store(true, Ordering::Relaxed);
    let mut seen = Vec::new();
    for w in workers {
        seen.extend(w.await.unwrap().into_iter().map(|a| Observed {
            sent_us: a.sent_us,
            received_us: a.received_us,
            version: a.body["model_version"].as_str().unwrap().to_string(),
        }));
    }
    verify("m/v1", &swaps, &seen).unwrap();
    let distinct = |v: &str| seen.iter().filter(|o| o.version == v).count();
    assert!(distinct("m/v1") > 0 && distinct("m/v2") > 0);
    assert!(seen.len() > 200, "only {} requests ran", seen.len());
}
