//! `cac-train eval`: scores checkpoints, the human drivers of the test set and a uniform-random policy on the
//! DataEnv over several seeds, and writes Table I (markdown and JSON), the Fig. 4 distributions and a map of
//! example trajectories.
use std::path::PathBuf;

use anyhow::Context;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

use crate::city::{Cell, TimeSlot};
use crate::dataset::{decode_state, Dataset};
use crate::sim::data_env::{DataEnv, Episode, EvalPolicy, GoalLookup, UniformPolicy};
use crate::sim::metrics::{Failure, MetricSpread, Metrics, Outcome};
use crate::sim::policies::{CheckpointPolicy, Model};
use crate::sim::report;

pub const TEST_SPLIT: u8 = 2;
/// Vehicle-episodes per seed and fleet size in the WorldEnv (a fleet of n runs in ceil(200 / n) worlds).
const FLEET_EPISODES: usize = 200;

#[derive(Debug, Clone, clap::Args)]
pub struct EvalArgs {
    #[arg(long)]
    pub data: PathBuf,
    /// Checkpoints to score (version folders or model folders with a `latest`).
    #[arg(long, num_args = 1.., required = true)]
    pub model: Vec<PathBuf>,
    #[arg(long, default_value_t = 10)]
    pub seeds: u64,
    /// Most start states (first states of test trajectories), as in the paper.
    #[arg(long, default_value_t = 10_000)]
    pub episodes: usize,
    /// Mask moves into inaccessible cells, as the server does (the paper's protocol does not).
    #[arg(long)]
    pub mask: bool,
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
    /// Local start (slot of day, weekday 0 = Monday) of every WorldEnv episode; default Monday 08:00.
    #[arg(long, default_value_t = 96)]
    pub world_slot: u32,
    #[arg(long, default_value_t = 0)]
    pub world_day: u32,
}

/// WorldEnv metrics of one policy at one fleet size.
#[derive(Debug, Clone, Serialize)]
pub struct FleetRow {
    pub name: String,
    pub fleet: usize,
    pub metrics: MetricSpread,
}

/// Runs every policy on the WorldEnv at each fleet size, `seeds` times each.
pub fn evaluate_fleet(
    ds: &Dataset,
    args: &EvalArgs,
    world_path: &std::path::Path,
) -> anyhow::Result<Vec<FleetRow>> {
    let text = std::fs::read_to_string(world_path)
        .with_context(|| format!("reading {}", world_path.display()))?;
    let world: crate::synth::world::World =
        serde_json::from_str(&text).with_context(|| format!("parsing {}", world_path.display()))?;
    anyhow::ensure!(
        args.world_slot < crate::city::SLOTS_PER_DAY && args.world_day < 7,
        "--world-slot must be < 288 and --world-day < 7"
    );
    let human_share = match args.human_share {
        Some(v) => v,
        None => {
            let summary = world_path.with_file_name("summary.json");
            let text = std::fs::read_to_string(&summary).with_context(|| {
                format!("reading {} (or pass --human-share)", summary.display())
            })?;
            let v: serde_json::Value = serde_json::from_str(&text)?;
            let (p, n) = (v["pickups"].as_f64(), v["passengers"].as_f64());
            p.zip(n)
                .filter(|(_, n)| *n > 0.0)
                .map(|(p, n)| p / n)
                .with_context(|| format!("{} lacks pickups/passengers", summary.display()))?
        }
    };
    eprintln!(
        "WorldEnv: human drivers take {:.1}% of passengers",
        100.0 * human_share
    );
    let env = crate::sim::world_env::WorldEnv::new(&ds.city, &world, human_share);
    let cells: Vec<Cell> = test_starts(ds, usize::MAX)
        .starts
        .into_iter()
        .map(|s| s.0)
        .collect();
    anyhow::ensure!(!cells.is_empty(), "the data set has no test trajectories");
    let t0 = TimeSlot {
        slot: args.world_slot,
        day: args.world_day,
    };
    let mut policies: Vec<(String, Box<dyn EvalPolicy + '_>)> =
        vec![("Random".into(), Box::new(UniformPolicy))];
    for path in &args.model {
        let model = Model::load(path, tch::Device::Cpu)
            .with_context(|| format!("loading {}", path.display()))?;
        let name = row_name(model.manifest());
        policies.push((
            name,
            Box::new(CheckpointPolicy {
                label: model.version(),
                model,
                traffic: &ds.traffic,
                mask: args.mask,
            }),
        ));
    }
    let mut rows = Vec::new();
    for (name, policy) in policies.iter_mut() {
        for &n in &args.fleet {
            // Start cells drawn at random from the test set's first states, and enough independent worlds per
            // seed for FLEET_EPISODES vehicle-episodes, so small and large fleets differ only in crowding.
            let replicas = FLEET_EPISODES.div_ceil(n.max(1));
            let per_seed: Vec<Metrics> = (0..args.seeds.max(1))
                .map(|seed| {
                    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0xF1EE7);
                    let mut outcomes = Vec::with_capacity(replicas * n);
                    for r in 0..replicas {
                        let starts: Vec<Cell> = (0..n)
                            .map(|_| cells[rng.random_range(0..cells.len())])
                            .collect();
                        outcomes.extend(env.run(
                            policy.as_mut(),
                            &starts,
                            t0,
                            seed * 1_000_003 + r as u64,
                        ));
                    }
                    Metrics::of(&outcomes)
                })
                .collect();
            rows.push(FleetRow {
                name: name.clone(),
                fleet: n,
                metrics: MetricSpread::of(&per_seed),
            });
        }
    }
    Ok(rows)
}

/// One row of Table I.
#[derive(Debug, Clone, Serialize)]
pub struct Row {
    pub name: String,
    /// `name/version` of a checkpoint, or the row's kind.
    pub label: String,
    pub algorithm: String,
    pub metrics: MetricSpread,
    #[serde(skip)]
    pub outcomes: Vec<Outcome>,
    #[serde(skip)]
    pub paths: Vec<Vec<Cell>>,
}

/// The data set's goal states (where passengers wait in the DataEnv).
pub struct DatasetGoals<'a>(pub &'a Dataset);
impl GoalLookup for DatasetGoals<'_> {
    fn fare(&self, cell: Cell, t: TimeSlot) -> Option<f64> {
        let s = crate::dataset::state_index(&self.0.city, &cell, t) as i64;
        self.0.goals.fare_at(s).map(f64::from)
    }
}

/// First states of the test trajectories, the humans' own outcomes from them, and a few human paths.
pub struct TestSet {
    pub starts: Vec<(Cell, TimeSlot)>,
    pub human: Vec<Outcome>,
    pub human_paths: Vec<Vec<Cell>>,
}

/// The test set's first states (at most `limit`) with the humans' outcomes.
pub fn test_starts(ds: &Dataset, limit: usize) -> TestSet {
    let tj = &ds.trajectories;
    let mut starts = Vec::new();
    let mut human = Vec::new();
    let mut paths = Vec::new();
    for j in 0..tj.len() {
        if tj.split[j] != TEST_SPLIT || tj.len[j] == 0 {
            continue;
        }
        let first = ds.transitions.state[tj.start[j] as usize] as u32;
        starts.push(decode_state(&ds.city, first));
        if paths.len() < report::MAP_PATHS {
            let (a, n) = (tj.start[j] as usize, tj.len[j] as usize);
            let tr = &ds.transitions;
            let mut cells: Vec<Cell> = tr.state[a..a + n]
                .iter()
                .map(|&s| decode_state(&ds.city, s as u32).0)
                .collect();
            cells.push(decode_state(&ds.city, tr.next_state[a + n - 1] as u32).0);
            paths.push(cells);
        }
        let success = tj.success[j] == 1;
        human.push(Outcome {
            seek_minutes: tj.seek_minutes[j] as f64,
            fare: if success { tj.fare[j] as f64 } else { 0.0 },
            failure: (!success).then_some(Failure::Timeout),
        });
        if starts.len() == limit {
            break;
        }
    }
    TestSet {
        starts,
        human,
        human_paths: paths,
    }
}

/// Scores one policy over `seeds` seeds; keeps the first seed's outcomes and a few paths for the plots.
pub fn score(
    env: &DataEnv,
    policy: &mut dyn EvalPolicy,
    starts: &[(Cell, TimeSlot)],
    seeds: u64,
) -> (MetricSpread, Vec<Outcome>, Vec<Vec<Cell>>) {
    let mut per_seed = Vec::new();
    let mut first: Vec<Episode> = Vec::new();
    for seed in 0..seeds.max(1) {
        let episodes = env.run(policy, starts, seed, seed == 0);
        per_seed.push(Metrics::of(
            &episodes.iter().map(|e| e.outcome).collect::<Vec<_>>(),
        ));
        if seed == 0 {
            first = episodes;
        }
    }
    let outcomes = first.iter().map(|e| e.outcome).collect();
    let paths = first
        .into_iter()
        .take(report::MAP_PATHS)
        .map(|e| e.path)
        .collect();
    (MetricSpread::of(&per_seed), outcomes, paths)
}

pub fn evaluate(
    ds: &Dataset,
    models: &[PathBuf],
    seeds: u64,
    episodes: usize,
    mask: bool,
) -> anyhow::Result<Vec<Row>> {
    let TestSet {
        starts,
        human,
        human_paths,
    } = test_starts(ds, episodes);
    anyhow::ensure!(!starts.is_empty(), "the data set has no test trajectories");
    let goals = DatasetGoals(ds);
    let env = DataEnv {
        city: &ds.city,
        goals: &goals,
    };
    let mut rows = vec![Row {
        name: "Humans".into(),
        label: "human".into(),
        algorithm: "human".into(),
        metrics: MetricSpread::of(&[Metrics::of(&human)]),
        outcomes: human,
        paths: human_paths,
    }];
    let (metrics, outcomes, paths) = score(&env, &mut UniformPolicy, &starts, seeds);
    rows.push(Row {
        name: "Random".into(),
        label: "random".into(),
        algorithm: "random".into(),
        metrics,
        outcomes,
        paths,
    });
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
        let algorithm = model.manifest().algorithm.clone();
        let label = model.version();
        let mut p = CheckpointPolicy {
            label: label.clone(),
            model,
            traffic: &ds.traffic,
            mask,
        };
        let (metrics, outcomes, paths) = score(&env, &mut p, &starts, seeds);
        rows.push(Row {
            name: row_name(p.model.manifest()),
            label,
            algorithm,
            metrics,
            outcomes,
            paths,
        });
    }
    Ok(rows)
}

pub fn run(args: EvalArgs) -> anyhow::Result<()> {
    let ds = Dataset::load(&args.data)
        .with_context(|| format!("loading data set {}", args.data.display()))?;
    let rows = evaluate(&ds, &args.model, args.seeds, args.episodes, args.mask)?;
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    let table = report::write_all(&args.out, &ds, &rows)?;
    println!("{table}");
    if let Some(world) = &args.world {
        let fleet = evaluate_fleet(&ds, &args, world)?;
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
    let rows: Vec<serde_json::Value> = serde_json::from_str(&text)?;
    let human = rows.iter().find(|r| r["algorithm"] == "human").cloned();
    let row = rows
        .into_iter()
        .find(|r| r["label"] == label.as_str())
        .with_context(|| format!("{} has no row for {label}", table_json.display()))?;
    Ok(
        serde_json::json!({ "protocol": "DataEnv, test start states, 60 steps", "policy": row, "humans": human }),
    )
}

/// A checkpoint's row name: its algorithm, plus its model name when that says more (e.g. `CAC (cac-beta1)`).
fn row_name(m: &crate::checkpoint::Manifest) -> String {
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
