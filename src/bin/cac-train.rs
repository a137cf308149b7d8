//! `cac-train`: synthesise, prepare, fit and evaluate (DESIGN.md §8).
use std::path::PathBuf;

use clap::{Parser, Subcommand};

#[derive(Parser)]
#[command(
    name = "cac-train",
    version,
    about = "Offline RL trainer for passenger-seeking policies"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Print the feature schema (version, hash, shape) this build produces.
    Schema,
    /// Write an untrained, randomly initialised actor for a city (smoke tests and wiring; not a policy).
    Init {
        #[arg(long)]
        city: PathBuf,
        /// Model folder; the version is written beneath it.
        #[arg(long)]
        out: PathBuf,
        #[arg(long, default_value = "init")]
        version: String,
        #[arg(long, default_value_t = 0)]
        seed: i64,
    },
}

fn main() -> anyhow::Result<()> {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()),
        )
        .with_writer(std::io::stderr)
        .init();
    match Cli::parse().command {
        Command::Schema => {
            println!(
                "{}",
                serde_json::to_string_pretty(&cac_serve::features::FeatureSchema::current())?
            );
        }
        Command::Init {
            city,
            out,
            version,
            seed,
        } => {
            let city = cac_serve::city::City::load(&city)?;
            let path = cac_serve::policy::write_initialised(&out, &version, city, seed)?;
            println!("wrote untrained actor to {}", path.display());
        }
    }
    Ok(())
}
