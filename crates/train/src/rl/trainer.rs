//! The training loop shared by every learner: progress bar, CSV training curves, periodic atomic checkpoints
//! with a `latest` pointer, exact resume, and a stop on non-finite losses. A [`Learner`] step is an offline
//! algorithm's gradient step on a seeded minibatch ([`train`]) or an imitation learner's iteration of rollouts,
//! discriminator and PPO epochs ([`crate::rl::imitation`]).
use std::collections::HashMap;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

use indicatif::{ProgressBar, ProgressStyle};
use tch::{Device, Tensor};

use crate::rl::algos;
use crate::rl::buffer::OfflineBuffer;
use crate::rl::config::{Algo, HyperParams};
pub use crate::rl::learner::Learner;
use cac_core::checkpoint::{self, CheckpointError};
use cac_core::city::City;
use cac_core::features::Normalization;
use cac_core::policy::{write_checkpoint, NewVersion};

pub const OPTIM_FILE: &str = "optim.safetensors";
pub const CURVES_FILE: &str = "training.csv";

#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    #[error("invalid hyper-parameters: {0}")]
    Config(String),
    #[error("non-finite loss at step {step} ({detail}); the last good checkpoint is {last_good}")]
    NonFinite {
        step: u64,
        detail: String,
        last_good: String,
    },
    #[error(transparent)]
    Checkpoint(#[from] CheckpointError),
    #[error("cannot resume from {path}: {reason}")]
    Resume { path: String, reason: String },
    #[error("{path}: {source}")]
    Io {
        path: String,
        source: std::io::Error,
    },
}

/// Everything a run needs besides the buffer.
pub struct RunSpec {
    pub algo: Algo,
    pub hp: HyperParams,
    pub seed: u64,
    /// Model folder (`models/NAME`); versions `step-NNNNNNNN` are written beneath it.
    pub out: PathBuf,
    /// The manifest's model name; default the model folder's name. Training seeds of one configuration share
    /// a name (e.g. `models/cac/seed-1` .. `seed-5`, all named `cac`), so `eval` shows them as one row.
    pub name: Option<String>,
    pub resume: bool,
    pub city: City,
    pub normalization: Normalization,
    pub dataset_hash: Option<String>,
    pub progress: bool,
}

pub struct RunOutcome {
    pub final_dir: PathBuf,
    pub steps: u64,
    /// The learner's scalars at the last logged step, named by `names`.
    pub names: &'static [&'static str],
    pub last: Vec<f64>,
    pub steps_per_sec: f64,
}

impl RunOutcome {
    /// `name value` pairs of the last logged scalars.
    pub fn summary(&self) -> String {
        self.names
            .iter()
            .zip(&self.last)
            .map(|(n, v)| format!("{n} {v:.4}"))
            .collect::<Vec<_>>()
            .join(", ")
    }
}

pub fn version_name(step: u64) -> String {
    format!("step-{step:08}")
}

/// Trains an offline algorithm on `buffer`.
pub fn train(buffer: &OfflineBuffer, spec: &RunSpec) -> Result<RunOutcome, TrainError> {
    let Some(algo) = spec.algo.offline() else {
        return Err(TrainError::Config(format!(
            "{} learns online from demonstrations: use rl::imitation::train",
            spec.algo.name()
        )));
    };
    seed_run(spec, buffer.device)?;
    let data = buffer.minibatches(spec.hp.offline.batch, spec.seed);
    let mut learner = algos::build(algo, &spec.hp, data);
    run(learner.as_mut(), spec)
}

/// Validates the hyper-parameters, sets libtorch's threads and seeds it; call before building a learner's
/// networks.
pub fn seed_run(spec: &RunSpec, device: tch::Device) -> Result<(), TrainError> {
    spec.hp.validate().map_err(TrainError::Config)?;
    tch::set_num_threads(spec.hp.intra_op_threads(spec.algo, device));
    tch::manual_seed(spec.seed as i64);
    Ok(())
}

/// The loop: `spec.hp.runtime.steps` steps of `learner` (continuing the latest checkpoint when resuming).
pub fn run(learner: &mut dyn Learner, spec: &RunSpec) -> Result<RunOutcome, TrainError> {
    let names = learner.stat_names();
    let mut step = 0;
    let mut last_good = String::from("none");
    if spec.resume {
        let dir = checkpoint::resolve(&spec.out)?;
        step = restore(learner, &dir, spec)?;
        last_good = dir.display().to_string();
    }
    let curves_path = spec.out.join(CURVES_FILE);
    std::fs::create_dir_all(&spec.out).map_err(|source| TrainError::Io {
        path: spec.out.display().to_string(),
        source,
    })?;
    let mut curves = open_curves(&curves_path, names, step)?;
    let bar = progress_bar(spec, step);
    let started = Instant::now();
    let first_step = step;
    let mut last = vec![0.0; names.len()];
    let mut final_dir = PathBuf::from(&last_good);
    while step < spec.hp.runtime.steps {
        step += 1;
        let stats = learner.step(step);
        check_finite(names, &stats, step, &last_good)?;
        if step % spec.hp.runtime.log_every == 0 || step == spec.hp.runtime.steps {
            last = stats.iter().map(|t| t.double_value(&[])).collect();
            let rate = (step - first_step) as f64 / started.elapsed().as_secs_f64().max(1e-9);
            let row: Vec<String> = std::iter::once(step.to_string())
                .chain(last.iter().map(|v| format!("{v:.6}")))
                .chain(std::iter::once(format!("{rate:.1}")))
                .collect();
            writeln!(curves, "{}", row.join(",")).map_err(|source| TrainError::Io {
                path: curves_path.display().to_string(),
                source,
            })?;
            let shown: Vec<String> = names
                .iter()
                .zip(&last)
                .take(4)
                .map(|(n, v)| format!("{n} {v:.3}"))
                .collect();
            bar.set_message(format!("{} {rate:.1} steps/s", shown.join(" ")));
        }
        bar.set_position(step);
        let periodic = spec.hp.runtime.save_every > 0 && step % spec.hp.runtime.save_every == 0;
        if periodic || step == spec.hp.runtime.steps {
            let rate = (step - first_step) as f64 / started.elapsed().as_secs_f64().max(1e-9);
            final_dir = save(learner, spec, step, rate)?;
            last_good = final_dir.display().to_string();
        }
    }
    curves.flush().map_err(|source| TrainError::Io {
        path: curves_path.display().to_string(),
        source,
    })?;
    bar.finish_and_clear();
    let steps_per_sec = (step - first_step) as f64 / started.elapsed().as_secs_f64().max(1e-9);
    Ok(RunOutcome {
        final_dir,
        steps: step,
        names,
        last,
        steps_per_sec,
    })
}

fn check_finite(
    names: &[&str],
    stats: &[Tensor],
    step: u64,
    last_good: &str,
) -> Result<(), TrainError> {
    let watched: Vec<f64> = stats.iter().map(|t| t.double_value(&[])).collect();
    if watched.iter().all(|v| v.is_finite()) {
        return Ok(());
    }
    let detail: Vec<String> = names
        .iter()
        .zip(&watched)
        .map(|(n, v)| format!("{n} {v}"))
        .collect();
    Err(TrainError::NonFinite {
        step,
        detail: detail.join(", "),
        last_good: last_good.to_string(),
    })
}

fn progress_bar(spec: &RunSpec, start: u64) -> ProgressBar {
    if !spec.progress {
        return ProgressBar::hidden();
    }
    let bar = ProgressBar::new(spec.hp.runtime.steps);
    bar.set_style(
        ProgressStyle::with_template(
            "{prefix} [{elapsed_precise}] {wide_bar} {pos}/{len} ({eta}) {msg}",
        )
        .expect("valid template"),
    );
    bar.set_prefix(spec.algo.name());
    bar.set_position(start);
    bar
}

/// Appends to the curves CSV of a resumed run (dropping rows past the resumed step), or starts a new one.
fn open_curves(path: &Path, names: &[&str], resumed_at: u64) -> Result<std::fs::File, TrainError> {
    let io = |source| TrainError::Io {
        path: path.display().to_string(),
        source,
    };
    let header = format!("step,{},steps_per_sec", names.join(","));
    let mut kept = vec![header];
    if resumed_at > 0 {
        if let Ok(text) = std::fs::read_to_string(path) {
            kept.extend(
                text.lines()
                    .skip(1)
                    .filter(|l| {
                        l.split(',')
                            .next()
                            .and_then(|s| s.parse::<u64>().ok())
                            .is_some_and(|s| s <= resumed_at)
                    })
                    .map(str::to_string),
            );
        }
    }
    let mut f = std::fs::File::create(path).map_err(io)?;
    writeln!(f, "{}", kept.join("\n")).map_err(io)?;
    Ok(f)
}

fn save(
    algo: &mut dyn Learner,
    spec: &RunSpec,
    step: u64,
    rate: f64,
) -> Result<PathBuf, TrainError> {
    let served = algo.served();
    let head = algo.policy_head();
    // A store saved as actor.safetensors is exactly the served file already written.
    let mut extra: Vec<(String, algos::NamedTensors)> = algo
        .stores()
        .into_iter()
        .map(|(stem, vs)| (format!("{stem}.safetensors"), cac_core::policy::named(vs)))
        .filter(|(file, _)| file != cac_core::checkpoint::ACTOR_FILE)
        .collect();
    extra.push((
        OPTIM_FILE.to_string(),
        algos::optimizer_state(algo.optimizers()),
    ));
    let name = spec.name.clone().unwrap_or_else(|| {
        spec.out
            .file_name()
            .and_then(|n| n.to_str())
            .unwrap_or("model")
            .to_string()
    });
    let mut training = serde_json::json!({
        "algo": spec.algo.name(),
        "seed": spec.seed,
        "step": step,
        "hyper_params": spec.hp,
        "steps_per_sec": rate,
        "transitions": algo.samples(),
        // The device the learner's tensors are on, not the one this machine could offer.
        "device": cac_core::device::name(algo_device(algo)),
    });
    let notes = algo.notes();
    if !notes.is_null() {
        training["imitation"] = notes;
    }
    let version = version_name(step);
    let meta = NewVersion {
        name: &name,
        version: &version,
        algorithm: spec.algo.name(),
        policy_head: head,
        network: spec.hp.net(),
        normalization: spec.normalization.clone(),
        city: spec.city.clone(),
        training,
        dataset_hash: spec.dataset_hash.clone(),
        evaluation: None,
    };
    Ok(write_checkpoint(&spec.out, meta, &served, &extra)?)
}

/// Loads every store and the optimiser state of a checkpoint; returns the step it was written at.
fn restore(algo: &mut dyn Learner, dir: &Path, spec: &RunSpec) -> Result<u64, TrainError> {
    let err = |reason: String| TrainError::Resume {
        path: dir.display().to_string(),
        reason,
    };
    let manifest = checkpoint::read_verified(dir)?;
    if manifest.algorithm != spec.algo.name() {
        return Err(err(format!(
            "checkpoint was trained with {}, not {}",
            manifest.algorithm,
            spec.algo.name()
        )));
    }
    if manifest.network != spec.hp.net() {
        return Err(err(
            "network configuration differs from the checkpoint's".into()
        ));
    }
    let step = manifest
        .training
        .get("step")
        .and_then(|s| s.as_u64())
        .ok_or_else(|| err("manifest has no training.step".into()))?;
    for (stem, vs) in algo.stores() {
        vs.load(dir.join(format!("{stem}.safetensors")))
            .map_err(|e| err(format!("{stem}: {e}")))?;
    }
    let stored: HashMap<String, Tensor> = Tensor::read_safetensors(dir.join(OPTIM_FILE))
        .map_err(|e| err(e.to_string()))?
        .into_iter()
        .map(|(k, t)| (k, t.to_device(Device::Cpu)))
        .collect();
    let stored: HashMap<String, Tensor> = stored
        .into_iter()
        .map(|(k, t)| (k, t.to_device(algo_device(algo))))
        .collect();
    algos::load_optimizer_state(algo.optimizers(), &stored).map_err(err)?;
    Ok(step)
}

fn algo_device(algo: &mut dyn Learner) -> Device {
    algo.stores()
        .first()
        .map(|(_, vs)| vs.device())
        .unwrap_or(Device::Cpu)
}
