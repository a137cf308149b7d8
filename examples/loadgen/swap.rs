//! HTTP load while the admin API hot-swaps the model back and forth.
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use serde_json::{json, Value};

use crate::stats::Latencies;
use crate::swap_log::{verify, Observed, Swap};

#[derive(clap::Args)]
pub struct Args {
    #[arg(long, default_value = "http://127.0.0.1:8080")]
    http: String,
    #[arg(long, default_value = "http://127.0.0.1:9090")]
    admin: String,
    #[arg(long, env = "CAC_ADMIN_TOKEN", hide_env_values = true)]
    token: String,
    /// The served model folder (its city gives valid coordinates).
    #[arg(long, default_value = "models/default")]
    model: PathBuf,
    /// Model name under the server's model dir whose versions are swapped.
    #[arg(long)]
    name: String,
    /// Versions to alternate between; the first must be the one served at the start.
    #[arg(long, value_delimiter = ',', required = true)]
    versions: Vec<String>,
    #[arg(long, default_value_t = 50)]
    swaps: usize,
    #[arg(long, default_value_t = 32)]
    connections: usize,
    /// Pause between swaps.
    #[arg(long, default_value_t = 100)]
    interval_ms: u64,
}

pub async fn run(args: Args) -> anyhow::Result<()> {
    anyhow::ensure!(args.versions.len() >= 2, "give at least two versions");
    let centres = Arc::new(crate::cell_centres(&args.model)?);
    let started = Instant::now();
    let now_us = move || started.elapsed().as_micros() as u64;
    let stop = Arc::new(AtomicBool::new(false));
    let client = reqwest::Client::new();
    let mut workers = Vec::new();
    for w in 0..args.connections {
        let (client, stop, centres) = (client.clone(), stop.clone(), centres.clone());
        let url = format!("{}/v1/action", args.http);
        workers.push(tokio::spawn(async move {
            let (mut seen, mut failed) = (Vec::new(), 0usize);
            let mut i = w;
            while !stop.load(Ordering::Relaxed) {
                i += 1;
                let (lat, lng) = centres[(i * 7919) % centres.len()];
                let body =
                    json!({ "lat": lat, "lng": lng, "timestamp": chrono::Utc::now().timestamp() });
                let sent_us = now_us();
                let resp = client.post(&url).json(&body).send().await;
                let version = match resp {
                    Ok(r) if r.status().is_success() => r
                        .json::<Value>()
                        .await
                        .ok()
                        .and_then(|v| v["model_version"].as_str().map(String::from)),
                    _ => None,
                };
                match version {
                    Some(version) => seen.push(Observed {
                        sent_us,
                        received_us: now_us(),
                        version,
                    }),
                    None => failed += 1,
                }
            }
            (seen, failed)
        }));
    }
    let mut swaps = Vec::new();
    for k in 0..args.swaps {
        tokio::time::sleep(Duration::from_millis(args.interval_ms)).await;
        let version = args.versions[(k + 1) % args.versions.len()].clone();
        let sent_us = now_us();
        let resp = client
            .post(format!("{}/admin/v1/models/load", args.admin))
            .bearer_auth(&args.token)
            .json(&json!({ "name": args.name, "version": version }))
            .send()
            .await?;
        let done_us = now_us();
        anyhow::ensure!(
            resp.status().is_success(),
            "swap {k} to {version} failed: {} {}",
            resp.status(),
            resp.text().await.unwrap_or_default()
        );
        swaps.push(Swap {
            version: format!("{}/{version}", args.name),
            sent_us,
            done_us,
        });
    }
    tokio::time::sleep(Duration::from_millis(args.interval_ms)).await;
    stop.store(true, Ordering::Relaxed);
    let (mut seen, mut failed) = (Vec::new(), 0);
    for w in workers {
        let (s, f) = w.await?;
        seen.extend(s);
        failed += f;
    }
    let secs = started.elapsed().as_secs_f64();
    let swap_ms = Latencies::new(
        swaps
            .iter()
            .map(|s| (s.done_us - s.sent_us) as u32)
            .collect(),
    );
    let initial = format!("{}/{}", args.name, args.versions[0]);
    let check = verify(&initial, &swaps, &seen);
    println!(
        "swap: {} swaps in {secs:.1} s under {} connections: {} requests ok, {failed} failed ({:.0} req/s); model versions consistent: {}; swap call {}",
        swaps.len(),
        args.connections,
        seen.len(),
        seen.len() as f64 / secs,
        check.is_ok(),
        swap_ms.summary()
    );
    check.map_err(anyhow::Error::msg)?;
    anyhow::ensure!(failed == 0, "{failed} requests failed during the swaps");
    Ok(())
}
