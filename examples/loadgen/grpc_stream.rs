//! Many vehicles' `StreamActions` streams at once, each keeping a window of states in flight.
use std::sync::Arc;
use std::time::{Duration, Instant};

use cac_serve::proto::policy_service_client::PolicyServiceClient;
use cac_serve::proto::ActionRequest;
use tokio::sync::{mpsc, Semaphore};
use tokio_stream::wrappers::ReceiverStream;
use tokio_stream::StreamExt;

use crate::stats::{Latencies, Tally};

#[derive(clap::Args)]
pub struct Args {
    #[command(flatten)]
    target: crate::GrpcTarget,
    #[arg(long, default_value_t = 64)]
    streams: usize,
    /// HTTP/2 connections the streams are spread over.
    #[arg(long, default_value_t = 4)]
    connections: usize,
    #[arg(long, default_value_t = 2000)]
    states_per_stream: usize,
    /// States a stream sends ahead of its replies.
    #[arg(long, default_value_t = 8)]
    window: usize,
    /// Hard stop: streams still open then are cut.
    #[arg(long, default_value_t = 60)]
    max_seconds: u64,
}

pub async fn run(args: Args) -> anyhow::Result<()> {
    let centres = Arc::new(crate::cell_centres(&args.target.model)?);
    let mut channels = Vec::new();
    for _ in 0..args.connections.max(1) {
        channels.push(
            tonic::transport::Endpoint::from_shared(args.target.grpc.clone())?
                .connect()
                .await?,
        );
    }
    let started = Instant::now();
    let deadline = started + Duration::from_secs(args.max_seconds);
    let mut tasks = Vec::new();
    for s in 0..args.streams {
        let client = PolicyServiceClient::new(channels[s % channels.len()].clone());
        let centres = centres.clone();
        let (n, window) = (args.states_per_stream, args.window.max(1));
        tasks.push(tokio::spawn(async move {
            one_stream(client, centres, s, n, window, started, deadline).await
        }));
    }
    let mut all = Tally::default();
    for t in tasks {
        all.add(t.await?);
    }
    let Tally {
        ok,
        errors,
        latencies_us: lat,
    } = all;
    let secs = started.elapsed().as_secs_f64();
    println!(
        "grpc-stream: {} streams x {} states over {} connections (window {}): {ok} ok, {errors} failed in {secs:.2} s = {:.0} states/s; {}",
        args.streams,
        args.states_per_stream,
        args.connections,
        args.window,
        ok as f64 / secs,
        Latencies::new(lat).summary()
    );
    anyhow::ensure!(errors == 0, "{errors} states failed");
    Ok(())
}

async fn one_stream(
    mut client: PolicyServiceClient<tonic::transport::Channel>,
    centres: Arc<Vec<(f64, f64)>>,
    stream: usize,
    n: usize,
    window: usize,
    started: Instant,
    deadline: Instant,
) -> Tally {
    let (tx, rx) = mpsc::channel(window);
    let permits = Arc::new(Semaphore::new(window));
    let sender_permits = permits.clone();
    // The send time rides in the request id, which every reply echoes.
    tokio::spawn(async move {
        for i in 0..n {
            let Ok(p) = sender_permits.acquire().await else {
                return;
            };
            p.forget();
            let (lat, lng) = centres[(stream * 7919 + i * 31) % centres.len()];
            let sent = started.elapsed().as_micros();
            let req = ActionRequest {
                request_id: sent.to_string(),
                vehicle_id: format!("v{stream}"),
                lat,
                lng,
                unix_seconds: chrono::Utc::now().timestamp(),
                ..Default::default()
            };
            if tx.send(req).await.is_err() {
                return;
            }
        }
    });
    let mut out = Tally {
        latencies_us: Vec::with_capacity(n),
        ..Tally::default()
    };
    let mut replies = match client.stream_actions(ReceiverStream::new(rx)).await {
        Ok(r) => r.into_inner(),
        Err(_) => {
            out.errors = n;
            return out;
        }
    };
    while out.ok + out.errors < n {
        let next = match tokio::time::timeout_at(deadline.into(), replies.next()).await {
            Ok(Some(Ok(m))) => m,
            _ => break,
        };
        permits.add_permits(1);
        out.record(next.reply, started);
    }
    out.errors = n - out.ok;
    out
}
