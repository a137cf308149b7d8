//! Load clients for `scripts/load.sh` (loopback only, bounded in requests and time):
//!   grpc-stream  many `StreamActions` streams, each with a window of states in flight: states/s, latency
//!   grpc-fair    100 paced streams alone, then beside one flooding stream: how much the flooder moves their p99
//!   http-rate    open-loop HTTP POSTs at a fixed, evenly paced rate: latency from each scheduled send time
//!   sweep        http-rate at a list of rates, GET /healthz then POST /v1/action at each: latency against load
//!   stalls       one thread per core spinning on the clock: how much CPU time the machine itself withholds
//!   fill-log     a synthetic decision log of a fleet in a store (scripts/log-scale.sh)
//!   bodies       JSON bodies of `POST /v1/action` over a model's accessible cells, one per line (for wrk/oha)
//!   swap         HTTP `POST /v1/action` load while the admin API swaps models N times: every response must
//!                succeed and name a model that was active while it was in flight
//! `cargo run --release --example loadgen -- grpc-stream --help`
mod fill_log;
mod grpc_fair;
mod grpc_stream;
mod http_rate;
mod stalls;
mod stats;
mod swap;
mod swap_log;
mod sweep;
#[cfg(test)]
mod test_server;

use std::path::PathBuf;

use clap::{Parser, Subcommand};

#[derive(Parser)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    FillLog(fill_log::Args),
    GrpcStream(grpc_stream::Args),
    GrpcFair(grpc_fair::Args),
    HttpRate(http_rate::Args),
    Swap(swap::Args),
    Stalls(stalls::Args),
    Sweep(sweep::Args),
    Bodies {
        #[arg(long, default_value = "models/default")]
        model: PathBuf,
        #[arg(long, default_value_t = 512)]
        count: usize,
    },
}

/// Where the gRPC load goes and which model it serves (whose city gives valid coordinates).
#[derive(clap::Args)]
pub struct GrpcTarget {
    /// gRPC endpoint, e.g. http://127.0.0.1:50051 (loopback).
    #[arg(long, default_value = "http://127.0.0.1:50051")]
    pub grpc: String,
    /// The served model (its city gives valid coordinates).
    #[arg(long, default_value = "models/default")]
    pub model: PathBuf,
}

/// (lat, lng) of the centres of a model's accessible cells, so every generated state is valid.
pub fn cell_centres(model: &std::path::Path) -> anyhow::Result<Vec<(f64, f64)>> {
    let dir = cac_serve::checkpoint::resolve(model)?;
    let city = cac_serve::checkpoint::read_verified(&dir)?.city;
    Ok(city
        .accessible_cells()
        .map(|c| city.cell_center(c))
        .collect())
}

fn main() -> anyhow::Result<()> {
    let runtime = || tokio::runtime::Runtime::new();
    match Cli::parse().command {
        Command::FillLog(args) => runtime()?.block_on(fill_log::run(args)),
        Command::GrpcStream(args) => runtime()?.block_on(grpc_stream::run(args)),
        Command::GrpcFair(args) => runtime()?.block_on(grpc_fair::run(args)),
        Command::Swap(args) => runtime()?.block_on(swap::run(args)),
        // Its own single-threaded runtime: the generator should take as little CPU as it can.
        Command::HttpRate(args) => http_rate::run(args),
        Command::Stalls(args) => stalls::run(args),
        Command::Sweep(args) => sweep::run(args),
        Command::Bodies { model, count } => {
            let centres = cell_centres(&model)?;
            let now = chrono::Utc::now().timestamp();
            for i in 0..count {
                let (lat, lng) = centres[(i * 7919) % centres.len()];
                let body = serde_json::json!({ "lat": lat, "lng": lng, "timestamp": now });
                println!("{body}");
            }
            Ok(())
        }
    }
}
