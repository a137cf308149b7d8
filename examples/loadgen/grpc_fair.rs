//! Fairness of paced streams: many well-behaved `StreamActions` streams, each sending at a steady rate, first
//! alone and then beside one stream that sends as fast as HTTP/2 lets it. The server paces the flooder on its
//! own budget (`--stream-message-rate`), so the others' tail should barely move: the p99 of the well-behaved
//! streams with the flooder over the p99 without it is the figure, with every message of both answered.
use std::sync::Arc;
use std::time::{Duration, Instant};

use cac_serve::proto::policy_service_client::PolicyServiceClient;
use cac_serve::proto::ActionRequest;
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tokio_stream::StreamExt;
use tonic::transport::Channel;

use crate::stats::{Latencies, Tally};

#[derive(clap::Args)]
pub struct Args {
    #[command(flatten)]
    target: crate::GrpcTarget,
    /// Well-behaved streams.
    #[arg(long, default_value_t = 100)]
    streams: usize,
    /// Messages per second each well-behaved stream sends, evenly spaced.
    #[arg(long, default_value_t = 10.0)]
    rate: f64,
    /// Seconds each phase lasts (bounded: the flooder stops then too).
    #[arg(long, default_value_t = 10)]
    seconds: u64,
    /// Messages the flooder keeps in flight (as many as its window allows, as fast as it can).
    #[arg(long, default_value_t = 1024)]
    flood_window: usize,
    /// Fail when the well-behaved streams' p99 with the flooder exceeds this multiple of the p99 without.
    #[arg(long)]
    max_p99_ratio: Option<f64>,
}

pub async fn run(args: Args) -> anyhow::Result<()> {
    let centres = Arc::new(crate::cell_centres(&args.target.model)?);
    let channel = tonic::transport::Endpoint::from_shared(args.target.grpc.clone())?
        .connect()
        .await?;
    let alone = phase(&args, &centres, &channel, false).await?;
    let beside = phase(&args, &centres, &channel, true).await?;
    let (a, b) = (
        Latencies::new(alone.0.latencies_us),
        Latencies::new(beside.0.latencies_us),
    );
    let ratio = b.ms(99.0) / a.ms(99.0).max(1e-9);
    let flood = beside.1.expect("the second phase floods");
    println!(
        "grpc-fair: {} streams at {}/s for {} s; alone {} ok / {} failed, {}; beside a flooder {} ok / {} failed, {}; \
         p99 ratio {ratio:.2}; the flooder: {} answered, {} failed",
        args.streams, args.rate, args.seconds, alone.0.ok, alone.0.errors, a.summary(), beside.0.ok,
        beside.0.errors, b.summary(), flood.ok, flood.errors
    );
    anyhow::ensure!(
        alone.0.errors + beside.0.errors + flood.errors == 0,
        "messages failed"
    );
    if let Some(max) = args.max_p99_ratio {
        anyhow::ensure!(
            ratio <= max,
            "p99 rose {ratio:.2} x beside the flooder (at most {max})"
        );
    }
    Ok(())
}

/// One phase: the well-behaved streams for `args.seconds`, with a flooder beside them when `flood`.
async fn phase(
    args: &Args,
    centres: &Arc<Vec<(f64, f64)>>,
    channel: &Channel,
    flood: bool,
) -> anyhow::Result<(Tally, Option<Tally>)> {
    let started = Instant::now();
    let until = started + Duration::from_secs(args.seconds);
    let flooder = flood.then(|| {
        let client = PolicyServiceClient::new(channel.clone());
        let (centres, window) = (centres.clone(), args.flood_window.max(1));
        tokio::spawn(async move {
            stream(client, centres, usize::MAX, None, window, started, until).await
        })
    });
    let mut tasks = Vec::new();
    for s in 0..args.streams {
        let client = PolicyServiceClient::new(channel.clone());
        let centres = centres.clone();
        let every = Duration::from_secs_f64(1.0 / args.rate.max(0.01));
        tasks.push(tokio::spawn(async move {
            stream(client, centres, s, Some(every), 1, started, until).await
        }));
    }
    let mut tally = Tally::default();
    for t in tasks {
        tally.add(t.await?);
    }
    let flood = match flooder {
        Some(f) => Some(f.await?),
        None => None,
    };
    Ok((tally, flood))
}

/// One stream until `until`: paced (a message every `every`, latency from its send) or, without `every`,
/// flooding (as many in flight as `window`). Messages still unanswered 10 s after `until` are failures.
async fn stream(
    mut client: PolicyServiceClient<Channel>,
    centres: Arc<Vec<(f64, f64)>>,
    id: usize,
    every: Option<Duration>,
    window: usize,
    started: Instant,
    until: Instant,
) -> Tally {
    let (tx, rx) = mpsc::channel(window);
    let sender = tokio::spawn(async move {
        let mut tick = every.map(|e| {
            // Streams start spread over one period, as independent vehicles would.
            let offset = e.mul_f64((id % 97) as f64 / 97.0);
            tokio::time::interval_at((Instant::now() + offset).into(), e)
        });
        let mut sent = 0usize;
        while Instant::now() < until {
            if let Some(t) = &mut tick {
                t.tick().await;
            }
            let (lat, lng) = centres[(id.wrapping_mul(7919) + sent * 31) % centres.len()];
            let req = ActionRequest {
                request_id: started.elapsed().as_micros().to_string(),
                vehicle_id: format!("v{id}"),
                lat,
                lng,
                unix_seconds: chrono::Utc::now().timestamp(),
                ..Default::default()
            };
            if tokio::time::timeout_at(until.into(), tx.send(req))
                .await
                .is_err()
            {
                break;
            }
            sent += 1;
        }
        sent
    });
    let mut out = Tally::default();
    if let Ok(replies) = client.stream_actions(ReceiverStream::new(rx)).await {
        let mut replies = replies.into_inner();
        let cut = until + Duration::from_secs(10);
        while let Ok(Some(Ok(m))) = tokio::time::timeout_at(cut.into(), replies.next()).await {
            out.record(m.reply, started);
        }
    }
    let sent = sender.await.unwrap_or(0);
    out.errors += sent.saturating_sub(out.ok + out.errors);
    out
}
