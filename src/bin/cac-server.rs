//! `cac-server`: serves a trained policy over HTTP and gRPC (DESIGN.md §6, §8).
//!
//! `cac-server [serve] --model models/default --database-url sqlite://PATH|postgres://... --http-addr ...`
//! serves (the default with no subcommand); `cac-server import --data DATA --database-url ...` loads a data
//! set's traffic table into the store's historical profile.
use std::io::IsTerminal;
use std::path::PathBuf;

use anyhow::Context;
use clap::{Parser, Subcommand};

use cac_serve::serve::store::{import, redact, Store};
use cac_serve::serve::{ServeConfig, Server};

#[derive(Parser, Debug)]
#[command(
    name = "cac-server",
    version,
    about = "Serves a passenger-seeking policy",
    args_conflicts_with_subcommands = true
)]
struct Cli {
    #[command(subcommand)]
    command: Option<Command>,
    #[command(flatten)]
    serve: ServeConfig,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Serve the policy (the default).
    Serve(Box<ServeConfig>),
    /// Import a prepared data set's traffic table (`DATA/traffic.safetensors`) as the historical profile.
    Import(ImportArgs),
}

#[derive(clap::Args, Debug)]
struct ImportArgs {
    /// A prepared data set folder with city.json and traffic.safetensors.
    #[arg(long, env = "CAC_DATA")]
    data: PathBuf,
    /// `sqlite://PATH` or `postgres://...`.
    #[arg(long, env = "CAC_DATABASE_URL")]
    database_url: String,
    #[arg(long, env = "CAC_LOG_JSON")]
    log_json: bool,
}

fn init_logging(json: bool) {
    let filter =
        tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into());
    // Colours only on a terminal: a log redirected to a file (or a collector) gets no escape codes.
    let builder = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_ansi(std::io::stdout().is_terminal());
    if json {
        builder
            .json()
            .flatten_event(true)
            .with_current_span(true)
            .init();
    } else {
        builder.init();
    }
}

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    let cli = Cli::parse();
    match cli.command {
        Some(Command::Import(args)) => {
            init_logging(args.log_json);
            let store = Store::connect(&args.database_url).await?;
            let report = import::import_profile(&store, &args.data)
                .await
                .with_context(|| format!("importing {}", args.data.display()))?;
            tracing::info!(
                city = %report.city,
                rows = report.rows,
                profile_version = report.profile_version,
                store = %redact(&args.database_url),
                "traffic profile imported"
            );
            store.close().await;
            Ok(())
        }
        Some(Command::Serve(config)) => serve(*config).await,
        None => serve(cli.serve).await,
    }
}

async fn serve(config: ServeConfig) -> anyhow::Result<()> {
    init_logging(config.log_json);
    let handle = Server::start(config).await?;
    handle.run_until_signal().await
}
