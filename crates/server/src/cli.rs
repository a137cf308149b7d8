//! The `cac-server` command line: `serve` (the default with no subcommand) and `import`.
//!
//! `cac-server [serve] --model models/default --database-url sqlite://PATH|postgres://... --http-addr ...`
//! serves; `cac-server import --data DATA --database-url ...` loads a data set's train-days traffic table
//! into the store's historical profile. The binary parses and calls [`run`]; tests call it in-process.
use std::io::IsTerminal;
use std::path::PathBuf;

use anyhow::Context;
use clap::{Parser, Subcommand};

use crate::store::{import, redact, Store};
use crate::{ServeConfig, Server};

#[derive(Parser, Debug)]
#[command(
    name = "cac-server",
    version,
    about = "Serves a passenger-seeking policy",
    args_conflicts_with_subcommands = true
)]
pub struct Cli {
    #[command(subcommand)]
    command: Option<Command>,
    #[command(flatten)]
    serve: ServeConfig,
}

#[derive(Subcommand, Debug)]
pub enum Command {
    /// Serve the policy (the default).
    Serve(Box<ServeConfig>),
    /// Import a prepared data set's traffic table (`DATA/traffic.safetensors`) as the historical profile.
    Import(ImportArgs),
}

#[derive(clap::Args, Debug)]
pub struct ImportArgs {
    /// A prepared data set folder with city.json and traffic.safetensors.
    #[arg(long, env = "CAC_DATA")]
    data: PathBuf,
    /// `sqlite://PATH` or `postgres://...`.
    #[arg(long, env = "CAC_DATABASE_URL")]
    database_url: String,
    #[arg(long, env = "CAC_LOG_JSON")]
    log_json: bool,
}

impl Cli {
    /// Whether the command asked for JSON logs.
    pub fn log_json(&self) -> bool {
        match &self.command {
            Some(Command::Import(args)) => args.log_json,
            Some(Command::Serve(config)) => config.log_json,
            None => self.serve.log_json,
        }
    }
}

/// The process's log subscriber (the binary installs it; a test that runs [`run`] keeps its own).
pub fn init_logging(json: bool) {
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
            .try_init()
    } else {
        builder.try_init()
    }
    .ok();
}

/// Runs one parsed command line to its end (a server: until a signal).
pub async fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Some(Command::Import(args)) => {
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
    let handle = Server::start(config).await?;
    handle.run_until_signal().await
}
