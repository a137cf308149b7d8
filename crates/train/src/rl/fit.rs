//! `cac-train fit`: load a data set, build the buffer (or, for the imitation learners, select the experts'
//! demonstrations), train one algorithm, plot its curves.
use std::path::PathBuf;

use anyhow::{bail, Context};

use crate::dataset::Dataset;
use crate::rl::config::{Algo, HyperArgs, HyperParams};
use crate::rl::from_dataset::train_buffer;
use crate::rl::imitation;
use crate::rl::trainer::{train, RunSpec, CURVES_FILE};

#[derive(Debug, Clone, clap::Args)]
pub struct FitArgs {
    /// Prepared data set folder (`cac-train prepare`).
    #[arg(long)]
    pub data: PathBuf,
    #[arg(long, value_enum)]
    pub algo: Algo,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Model folder, e.g. models/NAME; versions are written beneath it.
    #[arg(long)]
    pub out: PathBuf,
    /// The model name in the manifests (default: the model folder's name); training seeds of one
    /// configuration share it.
    #[arg(long)]
    pub name: Option<String>,
    /// Continue from the model folder's latest checkpoint (same step count and optimiser state).
    #[arg(long)]
    pub resume: bool,
    /// JSON file of hyper-parameters; flags given on the command line win.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// cpu, cuda, or auto (CUDA when available).
    #[arg(long, default_value = "auto")]
    pub device: String,
    #[arg(long)]
    pub no_progress: bool,
    #[command(flatten)]
    pub hyper: HyperArgs,
}

pub fn run(args: FitArgs) -> anyhow::Result<()> {
    let base = match &args.config {
        Some(path) => {
            let text = std::fs::read_to_string(path)
                .with_context(|| format!("reading {}", path.display()))?;
            serde_json::from_str::<HyperParams>(&text)
                .with_context(|| format!("parsing {}", path.display()))?
        }
        None => HyperParams::default(),
    };
    let mut hp = args.hyper.over(base);
    if args.algo == Algo::Bc && (hp.offline.pickup_outcomes || hp.offline.pickup_chance) {
        // Imitation learns the logged actions only; counterfactual pickups are for value learning.
        eprintln!("fit bc: pickup outcomes are not added to a behaviour-cloning buffer");
        hp.offline.pickup_outcomes = false;
        hp.offline.pickup_chance = false;
    }
    hp.validate()
        .map_err(|e| anyhow::anyhow!("invalid hyper-parameters: {e}"))?;
    if args.algo.is_imitation() && hp.runtime.steps == HyperParams::default().runtime.steps {
        // The default counts offline gradient steps; as many imitation iterations would take days.
        bail!(
            "fit {}: pass --steps (or steps in --config): a step is an iteration of rollouts, discriminator and PPO epochs (the reproduction uses 60)",
            args.algo.name()
        );
    }
    let device = cac_core::device::parse(&args.device).map_err(anyhow::Error::msg)?;
    let ds = Dataset::load(&args.data)
        .with_context(|| format!("loading data set {}", args.data.display()))?;
    let identity = cac_core::features::Normalization::identity(hp.common.features);
    let mut spec = RunSpec {
        algo: args.algo,
        hp,
        seed: args.seed,
        out: args.out.clone(),
        name: args.name.clone(),
        resume: args.resume,
        city: ds.city.clone(),
        normalization: identity,
        dataset_hash: Some(ds.meta.dataset_hash.clone()),
        progress: !args.no_progress,
    };
    let outcome = if args.algo.is_imitation() {
        // The imitation learners roll out in the DataEnv from profile features; their live windows would
        // be unknown in every rollout, so a live schema is refused rather than trained blind.
        anyhow::ensure!(
            !spec.hp.common.features.is_live(),
            "--features {:?} reads live events, which the imitation learners' rollouts do not produce: use v1 or v2",
            spec.hp.common.features
        );
        let demos =
            imitation::select_experts(&ds, spec.hp.imitation.experts, spec.hp.common.features)
                .map_err(anyhow::Error::msg)?;
        eprintln!(
            "fit {}: {} demonstrations ({} steps) of the top {} earners ({:.1} to {:.1} Yuan/h) on {:?}, {} iterations of {} rollouts",
            args.algo.name(),
            demos.demos.len(),
            demos.steps(),
            demos.plates.len(),
            demos.earnings_per_hour.last().copied().unwrap_or_default(),
            demos.earnings_per_hour.first().copied().unwrap_or_default(),
            device,
            spec.hp.runtime.steps,
            spec.hp.imitation.rollout_episodes
        );
        spec.normalization = demos.normalization.clone();
        imitation::train(&ds, demos, &spec, device)?
    } else {
        let prepared = train_buffer(&ds, spec.hp.common.features, &spec.hp.offline, device)
            .map_err(anyhow::Error::msg)?;
        eprintln!(
            "fit {}: {} transitions over {} distinct states on {:?}, {} steps at batch {}",
            args.algo.name(),
            prepared.buffer.len(),
            prepared.states,
            device,
            spec.hp.runtime.steps,
            spec.hp.offline.batch
        );
        spec.normalization = prepared.normalization;
        train(&prepared.buffer, &spec)?
    };
    plot_curves(&args.out)?;
    println!(
        "{}: {} steps, {:.1} steps/s, final {}; checkpoint {}",
        args.algo.name(),
        outcome.steps,
        outcome.steps_per_sec,
        outcome.summary(),
        outcome.final_dir.display()
    );
    Ok(())
}

/// `training.png` beside `training.csv`: each logged scalar over steps, one panel per series.
fn plot_curves(out: &std::path::Path) -> anyhow::Result<()> {
    let text = std::fs::read_to_string(out.join(CURVES_FILE))?;
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap_or_default().split(',').collect();
    let rows: Vec<Vec<f64>> = lines
        .map(|l| l.split(',').filter_map(|v| v.parse().ok()).collect())
        .filter(|r: &Vec<f64>| r.len() == header.len())
        .collect();
    for (col, name) in header.iter().enumerate().skip(1).take(4) {
        let series = crate::plot::Series::new(*name, rows.iter().map(|r| (r[0], r[col])).collect());
        let title = format!("{name} over gradient steps");
        let axes = crate::plot::Axes {
            title: &title,
            x: "gradient step",
            y: name,
        };
        crate::plot::line_chart(&out.join(format!("training-{name}.png")), &axes, &[series])?;
    }
    Ok(())
}
