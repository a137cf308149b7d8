//! The `cac-server` command line: `serve` (the default with no subcommand), `import`, `publish` and
//! `deploy`.
//!
//! `cac-server [serve] --model models/default --database-url sqlite://PATH|postgres://... --http-addr ...`
//! serves; `cac-server import --data DATA --database-url ...` loads a data set's train-days traffic table
//! into the store's historical profile; `cac-server publish --from models/NAME/VERSION --database-url ...`
//! writes a checkpoint version into the store and `cac-server deploy --name NAME --version VERSION
//! --database-url ...` makes every replica serve it. The binary parses and calls [`run`]; tests call it
//! in-process.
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
    /// Publish a checkpoint version folder into the store (manifest, weight files, sha256), verified first.
    Publish(PublishArgs),
    /// Set the fleet's deployment of a model name to a published version.
    Deploy(DeployArgs),
    /// The decision log.
    #[command(subcommand)]
    Decisions(DecisionsCommand),
}

#[derive(Subcommand, Debug)]
pub enum DecisionsCommand {
    /// Write the decisions made in a time range to a file (JSON lines or CSV), oldest first.
    Export(ExportArgs),
}

#[derive(clap::Args, Debug)]
pub struct ExportArgs {
    #[arg(long, env = "CAC_DATABASE_URL")]
    database_url: String,
    /// From this time on (RFC 3339, e.g. 2026-12-16T00:00:00Z).
    #[arg(long)]
    since: chrono::DateTime<chrono::FixedOffset>,
    /// Before this time (default: now).
    #[arg(long)]
    until: Option<chrono::DateTime<chrono::FixedOffset>>,
    #[arg(long)]
    out: PathBuf,
    /// Default: csv for a `.csv` file, a Parquet folder (one `day=YYYY-MM-DD/` per UTC day) for a path
    /// without an extension, JSON lines otherwise.
    #[arg(long, value_enum)]
    format: Option<crate::serving::export::ExportFormat>,
    /// Also write the outcomes that occurred in the same window here (same format), each joined to the
    /// decision it follows (`serving::outcomes::Joiner`).
    #[arg(long)]
    outcomes: Option<PathBuf>,
}

#[derive(clap::Args, Debug)]
pub struct PublishArgs {
    /// A checkpoint version folder (or a model folder, for its `latest`).
    #[arg(long)]
    from: PathBuf,
    /// `sqlite://PATH` or `postgres://...`.
    #[arg(long, env = "CAC_DATABASE_URL")]
    database_url: String,
    /// Who publishes (recorded with the version).
    #[arg(long, default_value = "cli")]
    by: String,
}

#[derive(clap::Args, Debug)]
pub struct DeployArgs {
    #[arg(long)]
    name: String,
    #[arg(long)]
    version: String,
    #[arg(long, env = "CAC_DATABASE_URL")]
    database_url: String,
    #[arg(long, default_value = "cli")]
    by: String,
    /// Deploy only if this off-policy report (`cac-train ope`'s ope.json) bounds the version's mean seek below
    /// the live model's on every log (`control::ope_gate`).
    #[arg(long)]
    require_ope: Option<PathBuf>,
    /// The estimator the gate reads.
    #[arg(long, default_value = "DR", requires = "require_ope")]
    ope_estimator: String,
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
            Some(Command::Publish(_) | Command::Deploy(_) | Command::Decisions(_)) => false,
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
        Some(Command::Publish(args)) => {
            let dir = cac_core::checkpoint::resolve(&args.from)?;
            let v = crate::control::fleet::read_for_publish(&dir, &args.by)?;
            let store = Store::connect(&args.database_url).await?;
            let new = store.publish(&v).await?;
            tracing::info!(name = %v.name, version = %v.version, files = v.files.len(), new,
                store = %redact(&args.database_url), "published");
            store.close().await;
            Ok(())
        }
        Some(Command::Deploy(args)) => {
            let store = Store::connect(&args.database_url).await?;
            if let Some(path) = &args.require_ope {
                let text = std::fs::read_to_string(path)
                    .with_context(|| format!("reading {}", path.display()))?;
                let report: serde_json::Value = serde_json::from_str(&text)
                    .with_context(|| format!("parsing {}", path.display()))?;
                let candidate = (args.name.as_str(), args.version.as_str());
                let v = crate::control::ope_gate::gate(
                    &store,
                    &report,
                    candidate,
                    &args.ope_estimator,
                    &args.by,
                )
                .await?;
                tracing::info!(candidate = %cac_core::checkpoint::label(&v.name, &v.version), logs = v.logs,
                    estimator = %v.estimator, "the off-policy gate passed");
            }
            let d = store
                .deploy(&crate::store::fleet::Deployment {
                    name: args.name,
                    version: args.version,
                    canary_version: None,
                    canary_share: 0.0,
                    revision: 0,
                    updated_by: args.by,
                    updated_at_ms: chrono::Utc::now().timestamp_millis(),
                })
                .await?;
            tracing::info!(name = %d.name, version = %d.version, revision = d.revision, "deployed");
            store.close().await;
            Ok(())
        }
        Some(Command::Decisions(DecisionsCommand::Export(args))) => {
            use crate::serving::export::{export, ExportFormat};
            let store = Store::connect(&args.database_url).await?;
            let until = args.until.map_or_else(
                || chrono::Utc::now().timestamp_millis(),
                |t| t.timestamp_millis(),
            );
            let format = args
                .format
                .unwrap_or_else(|| ExportFormat::of_path(&args.out));
            let window = (args.since.timestamp_millis(), until);
            let n = export(&store, window, &args.out, args.outcomes.as_deref(), format).await?;
            tracing::info!(decisions = n.decisions, outcomes = n.outcomes, unjoined = n.unjoined,
                out = %args.out.display(), ?format, "decision log exported");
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
