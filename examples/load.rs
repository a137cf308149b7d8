//! A tiny closed-loop load generator for `POST /v1/action` (for quick req/s checks; not a benchmark suite).
//! `cargo run --release --example load -- http://127.0.0.1:8080 CONNECTIONS SECONDS`
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

#[tokio::main]
async fn main() {
    let args: Vec<String> = std::env::args().collect();
    let base = args
        .get(1)
        .cloned()
        .unwrap_or_else(|| "http://127.0.0.1:8080".into());
    let conns: usize = args.get(2).and_then(|s| s.parse().ok()).unwrap_or(64);
    let secs: u64 = args.get(3).and_then(|s| s.parse().ok()).unwrap_or(5);
    let ok = Arc::new(AtomicU64::new(0));
    let other = Arc::new(AtomicU64::new(0));
    let end = Instant::now() + Duration::from_secs(secs);
    let client = reqwest::Client::new();
    let mut tasks = Vec::new();
    for c in 0..conns {
        let (client, ok, other, url) = (
            client.clone(),
            ok.clone(),
            other.clone(),
            format!("{base}/v1/action"),
        );
        tasks.push(tokio::spawn(async move {
            let mut i = c as u64;
            let mut lat_us = Vec::new();
            while Instant::now() < end {
                i += 1;
                let body = serde_json::json!({
                    "lat": 22.5 + (i % 50) as f64 * 0.002, "lng": 114.0 + (i % 70) as f64 * 0.002,
                    "timestamp": 1_467_590_400 + (i % 1000) as i64 * 60
                });
                let t = Instant::now();
                match client.post(&url).json(&body).send().await {
                    Ok(r) if r.status().is_success() => {
                        let _ = r.bytes().await;
                        ok.fetch_add(1, Ordering::Relaxed);
                        lat_us.push(t.elapsed().as_micros() as u64);
                    }
                    _ => {
                        other.fetch_add(1, Ordering::Relaxed);
                    }
                }
            }
            lat_us
        }));
    }
    let mut lats = Vec::new();
    for t in tasks {
        lats.extend(t.await.unwrap());
    }
    lats.sort_unstable();
    let pct = |p: f64| {
        lats.get(((lats.len() as f64 * p) as usize).min(lats.len().saturating_sub(1)))
            .copied()
            .unwrap_or(0)
    };
    println!(
        "{} ok, {} not ok in {secs} s with {conns} connections: {:.0} req/s; latency p50 {} us, p99 {} us",
        ok.load(Ordering::Relaxed),
        other.load(Ordering::Relaxed),
        ok.load(Ordering::Relaxed) as f64 / secs as f64,
        pct(0.5),
        pct(0.99)
    );
}
