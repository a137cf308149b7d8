//! `cac-train`: synthesise, prepare, fit and evaluate (DESIGN.md §8).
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
    /// Print the feature schema hash this build produces.
    Schema,
    /// Generate a synthetic city, its ground-truth world and a GPS log.
    Synth(cac_serve::synth::SynthArgs),
    /// Turn a GPS CSV into the processed data set (trajectories, traffic table, goals, split).
    Prepare(cac_serve::prepare::PrepareArgs),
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
        Command::Synth(args) => cac_serve::synth::run(args)?,
        Command::Prepare(args) => cac_serve::prepare::run(args)?,
    }
    Ok(())
}
