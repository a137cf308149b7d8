//! `cac-train`: synthesise, prepare, fit, select on validation, evaluate and export.
use std::path::PathBuf;

use clap::{Parser, Subcommand};

/// jemalloc for Rust and, unprefixed, for libtorch, which allocates for every tensor op (glibc's malloc was a
/// fifth of the request path's CPU under load).
#[global_allocator]
static ALLOCATOR: tikv_jemallocator::Jemalloc = tikv_jemallocator::Jemalloc;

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
    /// Generate a synthetic city, its ground-truth world and a GPS log.
    Synth(cac_train::synth::SynthArgs),
    /// Turn a GPS CSV into the processed data set (trajectories, traffic table, goals, split).
    Prepare(cac_train::prepare::PrepareArgs),
    /// Train CAC or a baseline on a prepared data set: offline (CQL, SAC, BC) or, for the imitation learners
    /// (GAIL, cGAIL, TrajGAIL), from the top earners' demonstrations by acting on the DataEnv.
    Fit(Box<cac_train::rl::fit::FitArgs>),
    /// Score checkpoints on the test (or validation) days against the humans, a random policy, a heuristic and
    /// an oracle; writes Table I and the figures.
    Eval(cac_train::sim::eval::EvalArgs),
    /// Off-policy evaluation: a logging checkpoint drives robotaxis in the mixed world, each candidate's
    /// mean seek is estimated from that log (IS, WIS, PDIS, WPDIS, DM, DR, WDR with bootstrap intervals) and
    /// measured by driving the same world.
    Ope(cac_train::sim::ope::OpeArgs),
    /// Model selection on the validation days: train candidates, score every checkpoint, write the chosen
    /// flags per algorithm.
    Sweep(cac_train::rl::sweep::SweepArgs),
    /// Copy a checkpoint's served network into a serving-only version (e.g. models/default).
    Export {
        /// Source checkpoint (version folder, or model folder with `latest`).
        #[arg(long)]
        from: PathBuf,
        /// Destination model folder.
        #[arg(long)]
        to: PathBuf,
        #[arg(long)]
        version: String,
        /// A Table I JSON (`eval` output) whose row for this checkpoint goes into the manifest.
        #[arg(long)]
        evaluation: Option<PathBuf>,
        /// The data set the checkpoint was trained on: its train-days traffic table is bundled beside the
        /// weights (gzip, hashed in the manifest) and seeds an empty store when the server starts. Refused
        /// when its hash is not the checkpoint's `dataset_hash`. Without it a bundled profile is kept.
        #[arg(long)]
        profile: Option<PathBuf>,
        /// An evaluation page (`eval`'s index.html) to bundle as the model's report, which the operator
        /// console opens for the active model. Without it a bundled report is kept.
        #[arg(long)]
        report: Option<PathBuf>,
    },
    /// Write an untrained, randomly initialised actor for a city (wiring and smoke tests; not a policy).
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
        /// Feature schema the actor reads.
        #[arg(long, value_enum, default_value_t = cac_core::features::Schema::V1)]
        features: cac_core::features::Schema,
    },
    /// Print the feature schemas (version, hash, shape) this build produces and serves.
    Schema,
}

fn main() -> anyhow::Result<()> {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()),
        )
        .with_writer(std::io::stderr)
        .init();
    match Cli::parse().command {
        Command::Synth(args) => cac_train::synth::run(args)?,
        Command::Prepare(args) => cac_train::prepare::run(args)?,
        Command::Fit(args) => cac_train::rl::fit::run(*args)?,
        Command::Eval(args) => cac_train::sim::eval::run(args)?,
        Command::Sweep(args) => cac_train::rl::sweep::run(args)?,
        Command::Ope(args) => cac_train::sim::ope::run(args)?,
        Command::Export {
            from,
            to,
            version,
            evaluation,
            profile,
            report,
        } => {
            let evaluation = match evaluation {
                Some(path) => Some(cac_train::sim::eval::row_for(&path, &from)?),
                None => None,
            };
            let table = match &profile {
                Some(data) => Some(cac_train::dataset::profile_table_for(data, &from)?),
                None => None,
            };
            let bundle = cac_core::checkpoint::Bundle {
                profile_table: table.as_deref(),
                report: report.as_deref(),
            };
            let path =
                cac_core::checkpoint::export_serving(&from, &to, &version, evaluation, bundle)?;
            println!("exported {} to {}", from.display(), path.display());
        }
        Command::Init {
            city,
            out,
            version,
            seed,
            features,
        } => {
            let city = cac_core::city::City::load(&city)?;
            let path =
                cac_core::policy::write_initialised_for(&out, &version, city, seed, features)?;
            println!("wrote untrained actor to {}", path.display());
        }
        Command::Schema => {
            println!(
                "{}",
                serde_json::to_string_pretty(
                    &cac_core::features::Schema::ALL.map(|s| s.manifest())
                )?
            );
        }
    }
    Ok(())
}
