//! Open-loop HTTP load at a fixed rate, for latency at a given throughput: `POST`s of JSON bodies over
//! keep-alive HTTP/1.1 connections (hyper), on one thread.
//!
//! Why not only oha's `-q`: oha paces with a tokio timer per request, and tokio timers tick in whole
//! milliseconds, so its requests leave in bursts of rate/1000 each millisecond. Here a pacing thread sleeps
//! in ticks of `--tick-us` (100 us) and releases the sends then due, and every latency runs from the scheduled
//! time, not from when a connection got to send it: a send delayed by a busy generator or by no free
//! connection counts against the result (no coordinated omission).
use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::{Duration, Instant};

use http_body_util::{BodyExt, Full};
use hyper::body::Bytes;
use hyper::Request;
use hyper_util::rt::TokioIo;
use tokio::sync::{mpsc, Mutex};

use crate::stats::Latencies;

#[derive(clap::Args)]
pub struct Args {
    /// Server address (loopback), e.g. 127.0.0.1:8080.
    #[arg(long, default_value = "127.0.0.1:8080")]
    addr: SocketAddr,
    #[arg(long, default_value = "/v1/action")]
    path: String,
    /// JSON bodies, one per line (`loadgen bodies`), sent in turn.
    #[arg(long)]
    bodies: PathBuf,
    /// Requests per second, spread evenly.
    #[arg(long)]
    rate: f64,
    #[arg(long, default_value_t = 64)]
    connections: usize,
    #[arg(long, default_value_t = 10)]
    seconds: u64,
    /// Pacing tick: the sends due within one tick leave together.
    #[arg(long, default_value_t = 100)]
    tick_us: u64,
}

#[derive(Default)]
struct Tally {
    ok: usize,
    failed: usize,
    /// Scheduled time -> response, per completed request (microseconds).
    latency_us: Vec<u32>,
    /// Scheduled time -> handed to the connection, per request (microseconds).
    dispatch_us: Vec<u32>,
}

fn micros(d: Duration) -> u32 {
    d.as_micros().min(u32::MAX as u128) as u32
}

/// CPU time (user + system, all threads) this process has used so far, from `/proc/self/stat`: the
/// generator's share of the machine it shares with the server. Zero where that file cannot be read.
fn own_cpu() -> Duration {
    let stat = std::fs::read_to_string("/proc/self/stat").unwrap_or_default();
    // The fields after the parenthesised command name; utime and stime are the 14th and 15th overall.
    let after_name = stat.rsplit_once(')').map(|(_, rest)| rest).unwrap_or("");
    let ticks: u64 = after_name
        .split_whitespace()
        .skip(11)
        .take(2)
        .filter_map(|f| f.parse::<u64>().ok())
        .sum();
    Duration::from_secs_f64(ticks as f64 / rustix::param::clock_ticks_per_second() as f64)
}

/// Releases the scheduled send times of `total` requests at `rate` into `tx`: each tick, every send then
/// due. Ticks rather than one wake per send keep the pacer's and the runtime's wake-ups (syscalls on both
/// sides) to one per tick; a send leaves at most one tick late, and that lateness counts in its latency.
fn pace(tx: mpsc::UnboundedSender<Instant>, start: Instant, rate: f64, total: u64, tick: Duration) {
    let period = Duration::from_secs_f64(1.0 / rate);
    let mut i = 0u64;
    while i < total {
        let now = Instant::now();
        while i < total {
            let due = start + period.mul_f64(i as f64);
            if due > now {
                break;
            }
            if tx.send(due).is_err() {
                return;
            }
            i += 1;
        }
        std::thread::sleep(tick);
    }
}

async fn connection(
    args: Arc<Args>,
    bodies: Arc<Vec<Bytes>>,
    first: usize,
    schedule: Arc<Mutex<mpsc::UnboundedReceiver<Instant>>>,
) -> anyhow::Result<Tally> {
    let stream = tokio::net::TcpStream::connect(args.addr).await?;
    stream.set_nodelay(true)?;
    let (mut sender, conn) = hyper::client::conn::http1::handshake(TokioIo::new(stream)).await?;
    tokio::spawn(conn);
    let host = args.addr.to_string();
    let mut tally = Tally::default();
    for k in first.. {
        let Some(scheduled) = schedule.lock().await.recv().await else {
            break;
        };
        tally.dispatch_us.push(micros(scheduled.elapsed()));
        let req = Request::post(args.path.as_str())
            .header(hyper::header::HOST, host.as_str())
            .header(hyper::header::CONTENT_TYPE, "application/json")
            .body(Full::new(bodies[k % bodies.len()].clone()))?;
        let sent = async {
            sender.ready().await?;
            let resp = sender.send_request(req).await?;
            let status = resp.status();
            resp.into_body().collect().await?;
            anyhow::Ok(status)
        };
        match sent.await {
            Ok(status) if status.is_success() => tally.ok += 1,
            Ok(_) => tally.failed += 1,
            Err(e) => {
                // The connection is gone: its share of the schedule falls to the others.
                tally.failed += 1;
                eprintln!("connection closed: {e}");
                break;
            }
        }
        tally.latency_us.push(micros(scheduled.elapsed()));
    }
    Ok(tally)
}

pub fn run(args: Args) -> anyhow::Result<()> {
    anyhow::ensure!(
        args.addr.ip().is_loopback(),
        "load targets loopback only, not {}",
        args.addr
    );
    anyhow::ensure!(
        args.rate > 0.0 && args.connections > 0,
        "rate and connections must be positive"
    );
    let bodies: Vec<Bytes> = std::fs::read_to_string(&args.bodies)?
        .lines()
        .filter(|l| !l.trim().is_empty())
        .map(|l| Bytes::from(l.to_string()))
        .collect();
    anyhow::ensure!(!bodies.is_empty(), "{}: no bodies", args.bodies.display());
    let (args, bodies) = (Arc::new(args), Arc::new(bodies));
    let runtime = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()?;
    let total = (args.rate * args.seconds as f64).round() as u64;
    let (tx, rx) = mpsc::unbounded_channel();
    let schedule = Arc::new(Mutex::new(rx));
    let (tallies, wall, cpu) = runtime.block_on(async {
        let tasks: Vec<_> = (0..args.connections)
            .map(|c| {
                let first = c * 7919;
                tokio::spawn(connection(
                    args.clone(),
                    bodies.clone(),
                    first,
                    schedule.clone(),
                ))
            })
            .collect();
        // Connections open first; the schedule starts once they had time to.
        tokio::time::sleep(Duration::from_millis(50)).await;
        let cpu_before = own_cpu();
        let start = Instant::now();
        let (rate, tick) = (args.rate, Duration::from_micros(args.tick_us.max(1)));
        let pacer = std::thread::spawn(move || pace(tx, start, rate, total, tick));
        let mut tallies = Vec::new();
        for t in tasks {
            tallies.push(t.await?);
        }
        pacer.join().expect("pacing thread");
        anyhow::Ok((tallies, start.elapsed(), own_cpu() - cpu_before))
    })?;
    let mut all = Tally::default();
    for t in tallies {
        match t {
            Ok(t) => {
                all.ok += t.ok;
                all.failed += t.failed;
                all.latency_us.extend(t.latency_us);
                all.dispatch_us.extend(t.dispatch_us);
            }
            Err(e) => {
                eprintln!("connection failed: {e}");
                all.failed += 1;
            }
        }
    }
    let done = all.ok + all.failed;
    let latency = Latencies::new(all.latency_us);
    let dispatch = Latencies::new(all.dispatch_us);
    println!(
        "Paced {:.0} req/s ({} connections, {} s, loadgen http-rate): {} ok, {} failed of {} scheduled, \
         {:.0} req/s; latency from the scheduled time {}; dispatch lag p99 {:.3} ms; generator CPU {:.2} cores \
         ({:.1} us per request)",
        args.rate,
        args.connections,
        args.seconds,
        all.ok,
        all.failed,
        total,
        done as f64 / wall.as_secs_f64(),
        latency.summary(),
        dispatch.percentile(99.0).as_secs_f64() * 1e3,
        cpu.as_secs_f64() / wall.as_secs_f64(),
        cpu.as_secs_f64() * 1e6 / done.max(1) as f64,
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_pacer_releases_every_send_at_its_scheduled_time_in_order() {
        let (tx, mut rx) = mpsc::unbounded_channel();
        let start = Instant::now();
        pace(tx, start, 20_000.0, 100, Duration::from_micros(100));
        let mut released = Vec::new();
        while let Ok(t) = rx.try_recv() {
            released.push(t);
        }
        assert_eq!(released.len(), 100);
        for (i, t) in released.iter().enumerate() {
            let want = start + Duration::from_micros(50).mul_f64(i as f64);
            assert!(
                t.duration_since(want) < Duration::from_micros(1),
                "send {i}"
            );
        }
        // None leaves before it is due.
        assert!(Instant::now() >= *released.last().unwrap());
    }
}
