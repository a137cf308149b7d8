//! `cac-train eval`: scores checkpoints on one split's days (the test week by default; the validation week for
//! model selection) in the DataEnv, beside the humans of those days, a uniform-random policy, a heuristic and
//! an oracle (`reference`), and writes Table I (markdown and JSON), the Fig. 4 distributions, a map of example
//! trajectories (Fig. 5) and the per-training-seed seeking times.
//!
//! The protocol: the DataEnv's goals are the evaluated days' pickups only; the policies' features come from the
//! train days' profile (what a server would have imported), never from the evaluated days; the starts are
//! sampled uniformly from the evaluated days' trajectories. Checkpoints are scored as served (impossible moves
//! masked) and, in a second column, unmasked (the paper's protocol). Checkpoints that share a model name are
//! training seeds of one configuration: their row is the mean and std over those seeds.
use std::path::PathBuf;

use anyhow::Context;
use serde::Serialize;

use crate::city::Cell;
use crate::dataset::{Dataset, Split};
use crate::sim::data_env::{DataEnv, Episode, EvalPolicy, UniformPolicy};
use crate::sim::eval_set::{EvalSet, SplitGoals};
use crate::sim::metrics::{MetricSpread, Metrics, Outcome};
use crate::sim::policies::{CheckpointPolicy, Model};
use crate::sim::reference::{Heuristic, Oracle};
use crate::sim::report;

#[derive(Debug, Clone, clap::Args)]
pub struct EvalArgs {
    #[arg(long)]
    pub data: PathBuf,
    /// Checkpoints to score (version folders or model folders with a `latest`); several with one model name
    /// are training seeds of one configuration.
    #[arg(long, num_args = 1.., required = true)]
    pub model: Vec<PathBuf>,
    /// The days to score on: test (the final score, once) or validation (model selection).
    #[arg(long, value_enum, default_value_t = EvalSplit::Test)]
    pub split: EvalSplit,
    /// Evaluation seeds (the policies' draws) per checkpoint.
    #[arg(long, default_value_t = 10)]
    pub seeds: u64,
    /// Start states, sampled uniformly (seeded) from the split's trajectories.
    #[arg(long, default_value_t = 10_000)]
    pub episodes: usize,
    #[arg(long)]
    pub out: PathBuf,
    /// The synthetic world's ground truth (`synth`'s world.json): also run the multi-vehicle WorldEnv.
    #[arg(long)]
    pub world: Option<PathBuf>,
    /// Fleet sizes for the WorldEnv.
    #[arg(long, value_delimiter = ',', default_values_t = [1, 10, 100, 1000])]
    pub fleet: Vec<usize>,
    /// Share of passengers the world's human drivers take; default: pickups / passengers from the synth run's
    /// summary.json beside world.json.
    #[arg(long)]
    pub human_share: Option<f64>,
    /// In the mixed world, robotaxis also take a passenger they notice in their cell, as humans do.
    #[arg(long)]
    pub hail: bool,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum EvalSplit {
    Validation,
    Test,
}

impl EvalSplit {
    pub fn split(self) -> Split {
        match self {
            EvalSplit::Validation => Split::Validation,
            EvalSplit::Test => Split::Test,
        }
    }
}

/// One row of Table I.
#[derive(Debug, Clone, Serialize)]
pub struct Row {
    pub name: String,
    /// `name/version` of each checkpoint of the row (one per training seed), or the row's kind.
    pub labels: Vec<String>,
    pub algorithm: String,
    /// As served: over training seeds for checkpoints (each seed's mean over evaluation seeds), over
    /// evaluation seeds for the random policy, one value for the deterministic rows.
    pub metrics: MetricSpread,
    /// The paper's protocol (no mask), checkpoints only.
    pub unmasked: Option<MetricSpread>,
    /// Each training seed's average seeking time as served.
    pub per_seed_seek_minutes: Vec<f64>,
    #[serde(skip)]
    pub outcomes: Vec<Outcome>,
    #[serde(skip)]
    pub paths: Vec<Vec<Cell>>,
}

impl Row {
    fn reference(name: &str, kind: &str, metrics: MetricSpread, first: Vec<Episode>) -> Row {
        let outcomes = first.iter().map(|e| e.outcome).collect();
        Row {
            name: name.into(),
            labels: vec![kind.into()],
            algorithm: kind.into(),
            metrics,
            unmasked: None,
            per_seed_seek_minutes: Vec::new(),
            outcomes,
            paths: first
                .into_iter()
                .take(report::MAP_PATHS)
                .map(|e| e.path)
                .collect(),
        }
    }
}

/// Scores one policy over `seeds` seeds; returns the spread over seeds and the first seed's episodes.
pub fn score(
    env: &DataEnv,
    policy: &mut dyn EvalPolicy,
    starts: &[(Cell, crate::city::TimeSlot)],
    seeds: u64,
) -> (MetricSpread, Vec<Episode>) {
    let mut per_seed = Vec::new();
    let mut first = Vec::new();
    for seed in 0..seeds.max(1) {
        let episodes = env.run(policy, starts, seed, seed == 0);
        per_seed.push(Metrics::of(
            &episodes.iter().map(|e| e.outcome).collect::<Vec<_>>(),
        ));
        if seed == 0 {
            first = episodes;
        }
    }
    (MetricSpread::of(&per_seed), first)
}

/// The checkpoints of one row: training seeds of one configuration.
struct Group {
    name: String,
    algorithm: String,
    members: Vec<Scored>,
}

/// A checkpoint scored as served and unmasked.
struct Scored {
    label: String,
    masked: MetricSpread,
    unmasked: MetricSpread,
    first: Vec<Episode>,
}

fn score_checkpoint(
    ds: &Dataset,
    env: &DataEnv,
    set: &EvalSet,
    model: Model,
    seeds: u64,
) -> Scored {
    let label = model.version();
    let mut p = CheckpointPolicy {
        label: label.clone(),
        model,
        traffic: ds.profile(),
        mask: true,
    };
    let (masked, first) = score(env, &mut p, &set.starts, seeds);
    p.mask = false;
    let (unmasked, _) = score(env, &mut p, &set.starts, seeds);
    Scored {
        label,
        masked,
        unmasked,
        first,
    }
}

pub fn evaluate(
    ds: &Dataset,
    models: &[PathBuf],
    split: Split,
    seeds: u64,
    episodes: usize,
) -> anyhow::Result<(EvalSet, Vec<Row>)> {
    let set = EvalSet::new(ds, split, episodes, report::MAP_PATHS);
    anyhow::ensure!(
        !set.starts.is_empty(),
        "the data set has no {} trajectories",
        split.name()
    );
    let goals = SplitGoals::new(ds, split);
    let env = DataEnv {
        city: &ds.city,
        goals: &goals,
    };
    let one = |outcomes: &[Outcome]| MetricSpread::of(&[Metrics::of(outcomes)]);
    let human = |name: &str, outcomes: &[Outcome], paths: &[Vec<Cell>]| Row {
        name: name.into(),
        labels: vec!["human".into()],
        algorithm: "human".into(),
        metrics: one(outcomes),
        unmasked: None,
        per_seed_seek_minutes: Vec::new(),
        outcomes: outcomes.to_vec(),
        paths: paths.to_vec(),
    };
    let mut rows = vec![
        human("Humans (GPS clock)", &set.human, &set.human_paths),
        human("Humans (step clock)", &set.human_steps, &set.human_paths),
    ];
    let (m, first) = score(&env, &mut UniformPolicy, &set.starts, seeds);
    rows.push(Row::reference("Random", "random", m, first));
    let mut heuristic = Heuristic {
        city: &ds.city,
        profile: ds.profile(),
    };
    let (m, first) = score(&env, &mut heuristic, &set.starts, 1);
    rows.push(Row::reference("Heuristic", "heuristic", m, first));
    let mut oracle = Oracle::new(&ds.city, &goals);
    let (m, first) = score(&env, &mut oracle, &set.starts, 1);
    rows.push(Row::reference("Oracle", "oracle", m, first));

    // Checkpoints grouped by row name (algorithm and model name), in the order first given.
    let mut groups: Vec<Group> = Vec::new();
    for path in models {
        let model = Model::load(path, tch::Device::Cpu)
            .with_context(|| format!("loading {}", path.display()))?;
        anyhow::ensure!(
            model.manifest().city == ds.city,
            "{} was trained for city {}, the data set is {}",
            path.display(),
            model.manifest().city.name,
            ds.city.name
        );
        let name = row_name(model.manifest());
        let algorithm = model.manifest().algorithm.clone();
        let scored = score_checkpoint(ds, &env, &set, model, seeds);
        match groups.iter_mut().find(|g| g.name == name) {
            Some(g) => g.members.push(scored),
            None => groups.push(Group {
                name,
                algorithm,
                members: vec![scored],
            }),
        }
    }
    for Group {
        name,
        algorithm,
        members,
    } in groups
    {
        let masked: Vec<Metrics> = members.iter().map(|s| s.masked.mean).collect();
        let unmasked: Vec<Metrics> = members.iter().map(|s| s.unmasked.mean).collect();
        // With one training seed, the spread shown is over evaluation seeds.
        let (metrics, unmasked) = if members.len() == 1 {
            (members[0].masked.clone(), members[0].unmasked.clone())
        } else {
            (MetricSpread::of(&masked), MetricSpread::of(&unmasked))
        };
        let mut members = members.into_iter();
        let head = members.next().expect("a group has a member");
        let mut labels = vec![head.label.clone()];
        labels.extend(members.map(|s| s.label));
        rows.push(Row {
            labels,
            per_seed_seek_minutes: masked.iter().map(|m| m.avg_seek_minutes).collect(),
            unmasked: Some(unmasked),
            ..Row::reference(&name, &algorithm, metrics, head.first)
        });
    }
    Ok((set, rows))
}

/// Each checkpoint on its own (no grouping), as served: the validation score of a sweep's candidates.
pub fn score_each(
    ds: &Dataset,
    models: &[PathBuf],
    split: Split,
    seeds: u64,
    episodes: usize,
) -> anyhow::Result<Vec<MetricSpread>> {
    let set = EvalSet::new(ds, split, episodes, 0);
    let goals = SplitGoals::new(ds, split);
    let env = DataEnv {
        city: &ds.city,
        goals: &goals,
    };
    models
        .iter()
        .map(|path| {
            let model = Model::load(path, tch::Device::Cpu)
                .with_context(|| format!("loading {}", path.display()))?;
            Ok(score_checkpoint(ds, &env, &set, model, seeds).masked)
        })
        .collect()
}

pub fn run(args: EvalArgs) -> anyhow::Result<()> {
    let ds = Dataset::load(&args.data)
        .with_context(|| format!("loading data set {}", args.data.display()))?;
    let split = args.split.split();
    let (set, rows) = evaluate(&ds, &args.model, split, args.seeds, args.episodes)?;
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    let table = report::write_all(&args.out, &ds, &set, args.seeds, &rows)?;
    println!("{table}");
    if let Some(world) = &args.world {
        let mixed = crate::sim::fleet::evaluate_mixed(&ds, &args, world)?;
        println!("{}", report::write_mixed(&args.out, &mixed)?);
        let fleet = crate::sim::fleet::evaluate_fleet(&ds, &args, world)?;
        println!("{}", report::write_fleet(&args.out, &fleet)?);
    }
    println!("report written to {}", args.out.display());
    Ok(())
}

/// The Table I JSON row of the checkpoint at `model` (matched by its `name/version`), with the table's
/// protocol, for a manifest's `evaluation` field.
pub fn row_for(
    table_json: &std::path::Path,
    model: &std::path::Path,
) -> anyhow::Result<serde_json::Value> {
    let version = crate::checkpoint::read_verified(&crate::checkpoint::resolve(model)?)?;
    let label = format!("{}/{}", version.name, version.version);
    let text = std::fs::read_to_string(table_json)
        .with_context(|| format!("reading {}", table_json.display()))?;
    let table: serde_json::Value = serde_json::from_str(&text)?;
    let rows = table["rows"].as_array().cloned().unwrap_or_default();
    let human = rows
        .iter()
        .find(|r| r["name"] == "Humans (step clock)")
        .cloned();
    let row = rows
        .into_iter()
        .find(|r| {
            r["labels"]
                .as_array()
                .is_some_and(|l| l.iter().any(|v| v == label.as_str()))
        })
        .with_context(|| format!("{} has no row for {label}", table_json.display()))?;
    Ok(serde_json::json!({
        "protocol": table["protocol"],
        "policy": row,
        "humans": human,
    }))
}

/// A checkpoint's row name: its algorithm, plus its model name when that says more (e.g. `CAC (cac-beta1)`).
pub fn row_name(m: &crate::checkpoint::Manifest) -> String {
    // The paper's spelling of the imitation baselines; the others are acronyms.
    let algo = match m.algorithm.as_str() {
        "cgail" => "cGAIL".to_string(),
        "trajgail" => "TrajGAIL".to_string(),
        other => other.to_uppercase(),
    };
    if m.name == m.algorithm {
        algo
    } else {
        format!("{algo} ({})", m.name)
    }
}
