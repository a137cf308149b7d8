//! `cac-loop`: the mixed world driven through a running `cac-server` (see the crate's docs), beside the same
//! runs in process. The server must serve `--model`, with the data set's train profile imported, started
//! with `--driven-clock` (and, for a full-size city, no stream budget and a high ingest rate):
//! `scripts/closed-loop.sh` does all of it.
use std::path::PathBuf;

use anyhow::Context;
use clap::Parser;

use cac_loop::compare::{compare, LoopArgs};
use cac_loop::served::Endpoints;
use cac_train::sim::eval_args::EvalSplit;

#[global_allocator]
static ALLOCATOR: tikv_jemallocator::Jemalloc = tikv_jemallocator::Jemalloc;

#[derive(Parser)]
#[command(
    name = "cac-loop",
    version,
    about = "The mixed world's robotaxis driven by a real cac-server"
)]
struct Cli {
    /// The prepared data set (its city, train profile and the split's start times).
    #[arg(long)]
    data: PathBuf,
    /// The synthetic world (`world.json` of `cac-train synth`).
    #[arg(long)]
    world: PathBuf,
    /// The checkpoint the server serves, scored in process beside it.
    #[arg(long)]
    model: PathBuf,
    #[arg(long, value_enum, default_value = "test")]
    split: EvalSplit,
    /// Robotaxi shares, comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "0.01,0.1,0.5")]
    shares: Vec<f64>,
    /// Evaluation seeds (each two runs, as `cac-train eval --world`).
    #[arg(long, default_value_t = 3)]
    seeds: u64,
    /// Robotaxis do not take hails (the ablation; the product rule is that they do).
    #[arg(long)]
    no_hail: bool,
    /// The server was started with `--fleet-aware`: the in-process runs discount by the fleet's claims too.
    #[arg(long)]
    fleet_aware: bool,
    /// Do not report the served seeks' ends (pickups, abandoned seeks, shift ends) over `ReportOutcomes`.
    #[arg(long)]
    no_outcomes: bool,
    #[arg(long, default_value = "http://127.0.0.1:50051")]
    grpc: String,
    #[arg(long, default_value = "http://127.0.0.1:9091")]
    admin: String,
    #[arg(long, env = "CAC_ADMIN_TOKEN", hide_env_values = true)]
    admin_token: String,
    #[arg(long, env = "CAC_INGEST_TOKEN", hide_env_values = true)]
    ingest_token: String,
    /// Where the report (JSON) is written.
    #[arg(long)]
    out: PathBuf,
}

fn main() -> anyhow::Result<()> {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()),
        )
        .with_writer(std::io::stderr)
        .init();
    let cli = Cli::parse();
    let rt = tokio::runtime::Runtime::new()?;
    let args = LoopArgs {
        data: cli.data,
        world: cli.world,
        model: cli.model,
        split: cli.split.split(),
        shares: cli.shares,
        seeds: cli.seeds,
        hail: !cli.no_hail,
        fleet_aware: cli.fleet_aware,
        report_outcomes: !cli.no_outcomes,
        server: Endpoints {
            grpc: cli.grpc,
            admin: cli.admin,
            admin_token: cli.admin_token,
            ingest_token: cli.ingest_token,
        },
    };
    let report = compare(&args, rt.handle().clone())?;
    let text = serde_json::to_string_pretty(&report)?;
    std::fs::write(&cli.out, text).with_context(|| format!("writing {}", cli.out.display()))?;
    eprintln!(
        "{} decisions served in {:.1} s ({:.1} s waiting on the server), in process {:.1} s; report in {}",
        report.stats.decisions,
        report.served_secs,
        report.stats.server_secs,
        report.in_process_secs,
        cli.out.display()
    );
    anyhow::ensure!(
        report.stats.errors.is_empty(),
        "{} questions failed, the first: {}",
        report.stats.errors.len(),
        report.stats.errors[0]
    );
    Ok(())
}
