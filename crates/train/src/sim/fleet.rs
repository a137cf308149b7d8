//! The world tables of `cac-train eval --world`, every policy as served (masked), in worlds that start at
//! times drawn from the evaluated split's start states:
//! - the mixed world (primary): the synthetic humans themselves as agents, a share of them replaced by
//!   robotaxis, both scored in the same run;
//! - the WorldEnv: a robotaxi fleet of each size among humans modelled as a hazard.
use anyhow::Context;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::dataset::Dataset;
use crate::sim::chance::PickupChance;
use crate::sim::data_env::EvalPolicy;
use crate::sim::eval_args::EvalArgs;
use crate::sim::eval_set::EvalSet;
use crate::sim::metrics::{MetricSpread, Metrics};
use crate::sim::planner::Planner;
use crate::sim::policies::{CheckpointPolicy, Model};
use crate::sim::reference::{FleetHeuristic, Heuristic};
use crate::sim::table::row_name;
pub use crate::sim::table::{FleetRow, MixedRow};
use crate::sim::world_env::WorldEnv;
use cac_core::city::{Cell, TimeSlot};

/// Vehicle-episodes per seed and fleet size in the WorldEnv (a fleet of n runs in ceil(200 / n) worlds).
const FLEET_EPISODES: usize = 200;

/// The share of passengers the synthetic humans served: pickups / passengers of the synth run's summary.
fn human_share(args: &EvalArgs, world_path: &std::path::Path) -> anyhow::Result<f64> {
    if let Some(v) = args.human_share {
        return Ok(v);
    }
    let summary = world_path.with_file_name("summary.json");
    let text = std::fs::read_to_string(&summary)
        .with_context(|| format!("reading {} (or pass --human-share)", summary.display()))?;
    let v: serde_json::Value = serde_json::from_str(&text)?;
    let (p, n) = (v["pickups"].as_f64(), v["passengers"].as_f64());
    p.zip(n)
        .filter(|(_, n)| *n > 0.0)
        .map(|(p, n)| p / n)
        .with_context(|| format!("{} lacks pickups/passengers", summary.display()))
}

pub fn load_world(path: &std::path::Path) -> anyhow::Result<crate::synth::world::World> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    serde_json::from_str(&text).with_context(|| format!("parsing {}", path.display()))
}

/// A row's policies: the heuristic, the planner (solved with hails or without) and, per model name, its
/// checkpoints (training seeds of one configuration) as served; `all_seeds` false keeps each name's first (the
/// WorldEnv, a secondary table, scores one).
type Rows<'a> = Vec<(String, Vec<Box<dyn EvalPolicy + 'a>>)>;

fn policies<'a>(
    ds: &'a Dataset,
    args: &EvalArgs,
    hail: bool,
    all_seeds: bool,
) -> anyhow::Result<Rows<'a>> {
    let chance = PickupChance::of(ds, args.planner_pickup_model, args.planner_demand_scale);
    let mut rows: Rows<'a> = vec![
        (
            "Heuristic".into(),
            vec![Box::new(Heuristic {
                city: &ds.city,
                profile: ds.profile(),
            })],
        ),
        (
            "Fleet heuristic".into(),
            vec![Box::new(FleetHeuristic(Heuristic {
                city: &ds.city,
                profile: ds.profile(),
            }))],
        ),
        (
            "Planner".into(),
            vec![Box::new(Planner::solve(&ds.city, &chance, hail))],
        ),
    ];
    let forms: &[bool] = if args.fleet_aware {
        &[false, true]
    } else {
        &[false]
    };
    for path in &args.model {
        for &crowding in forms {
            let model = Model::load(path, tch::Device::Cpu)
                .with_context(|| format!("loading {}", path.display()))?;
            let mut name = row_name(model.manifest());
            if crowding {
                name.push_str(", fleet-aware");
            }
            let policy: Box<dyn EvalPolicy + 'a> = Box::new(CheckpointPolicy {
                label: model.version(),
                model,
                traffic: ds.profile(),
                mask: true,
                crowding,
                live: !args.no_live,
                draw: Default::default(),
            });
            match rows.iter_mut().find(|(n, _)| *n == name) {
                Some((_, members)) if all_seeds => members.push(policy),
                Some(_) => {}
                None => rows.push((name, vec![policy])),
            }
        }
    }
    Ok(rows)
}

/// Runs every policy on the WorldEnv at each fleet size, `seeds` times each.
pub fn evaluate_fleet(
    ds: &Dataset,
    args: &EvalArgs,
    world_path: &std::path::Path,
) -> anyhow::Result<Vec<FleetRow>> {
    let world = load_world(world_path)?;
    let share = human_share(args, world_path)?;
    eprintln!(
        "WorldEnv: human drivers take {:.1}% of passengers",
        100.0 * share
    );
    let env = WorldEnv::new(&ds.city, &world, share);
    let split = args.split.split();
    let starts = EvalSet::new(ds, split, usize::MAX, 0).starts;
    anyhow::ensure!(
        !starts.is_empty(),
        "the data set has no {} trajectories",
        split.name()
    );
    let mut policies = policies(ds, args, false, false)?;
    let mut rows = Vec::new();
    for (name, members) in policies.iter_mut() {
        let policy = &mut members[0];
        for &n in &args.fleet {
            // Each world starts at the time of a randomly drawn start state, its vehicles in the cells of
            // others drawn at that time of week, so small and large fleets differ only in crowding.
            let replicas = FLEET_EPISODES.div_ceil(n.max(1));
            let per_seed: Vec<Metrics> = (0..args.seeds.max(1))
                .map(|seed| {
                    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0xF1EE7);
                    let mut outcomes = Vec::with_capacity(replicas * n);
                    for r in 0..replicas {
                        let t0: TimeSlot = starts[rng.random_range(0..starts.len())].1;
                        let cells: Vec<Cell> = (0..n)
                            .map(|_| starts[rng.random_range(0..starts.len())].0)
                            .collect();
                        outcomes.extend(env.run(
                            policy.as_mut(),
                            &cells,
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

/// Shares of the drivers replaced by robotaxis.
pub const MIXED_SHARES: [f64; 3] = [0.01, 0.1, 0.5];
/// Runs (two-hour windows at start times drawn from the split's starts) per seed.
const MIXED_WINDOWS: usize = 2;

/// One policy at one robotaxi share: `seeds` x `MIXED_WINDOWS` runs at start times drawn from `starts`;
/// per seed the robotaxis' and the humans' metrics (each seed pooling its windows) and the seeks scored.
fn run_share(
    env: &crate::sim::mixed_world::MixedWorld,
    starts: &[(Cell, TimeSlot)],
    policy: &mut dyn EvalPolicy,
    share: f64,
    seeds: u64,
) -> (Vec<Metrics>, Vec<Metrics>, usize, usize) {
    let seeds: Vec<u64> = (0..seeds.max(1)).collect();
    let mut unrecorded = crate::sim::mixed_world::Unrecorded;
    run_share_recorded(env, starts, policy, share, &seeds, &mut unrecorded)
}

/// [`run_share`] on the evaluation seeds `seeds`, each robotaxi decision and seek end shown to `sink`.
pub fn run_share_recorded(
    env: &crate::sim::mixed_world::MixedWorld,
    starts: &[(Cell, TimeSlot)],
    policy: &mut dyn EvalPolicy,
    share: f64,
    seeds: &[u64],
    sink: &mut dyn crate::sim::mixed_world::SeekSink,
) -> (Vec<Metrics>, Vec<Metrics>, usize, usize) {
    let (mut robot, mut human) = (Vec::new(), Vec::new());
    let (mut n_robot, mut n_human) = (0, 0);
    for &seed in seeds {
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x313D);
        let (mut r, mut h) = (Vec::new(), Vec::new());
        for w in 0..MIXED_WINDOWS {
            let start = starts[rng.random_range(0..starts.len())].1;
            let run = env.run_recorded(policy, share, start, seed * 7_919 + w as u64, sink);
            r.extend(run.robotaxis);
            h.extend(run.humans);
        }
        n_robot += r.len();
        n_human += h.len();
        robot.push(Metrics::of(&r));
        human.push(Metrics::of(&h));
    }
    (robot, human, n_robot, n_human)
}

/// The spread of a row's runs (per checkpoint, its metrics per evaluation seed): over training seeds, each
/// seed's value its mean over the evaluation seeds, when the row has several checkpoints; else over the
/// evaluation seeds.
fn seed_spread(runs: &[Vec<Metrics>]) -> MetricSpread {
    match runs {
        [one] => MetricSpread::of(one),
        _ => {
            let means: Vec<Metrics> = runs.iter().map(|r| MetricSpread::of(r).mean).collect();
            MetricSpread::of(&means)
        }
    }
}

/// Runs every policy in the mixed world at each robotaxi share: `seeds` x `MIXED_WINDOWS` runs per checkpoint,
/// every training seed of a row; the spread is over training seeds where a row has several (each seed's value
/// its mean over the evaluation seeds), else over the evaluation seeds (each pooling its windows).
pub fn evaluate_mixed(
    ds: &Dataset,
    args: &EvalArgs,
    world_path: &std::path::Path,
) -> anyhow::Result<Vec<MixedRow>> {
    let world = load_world(world_path)?;
    let env = crate::sim::mixed_world::MixedWorld::new(&ds.city, &world).with_hail(args.hail());
    let starts = EvalSet::new(ds, args.split.split(), usize::MAX, 0).starts;
    anyhow::ensure!(!starts.is_empty(), "the data set has no start states");
    let mut rows = Vec::new();
    for (name, members) in policies(ds, args, args.hail(), true)?.iter_mut() {
        for &share in &MIXED_SHARES {
            let (mut robots, mut humans) = (Vec::new(), Vec::new());
            let (mut n_robot, mut n_human) = (0, 0);
            for policy in members.iter_mut() {
                let (robot, human, r, h) =
                    run_share(&env, &starts, policy.as_mut(), share, args.seeds);
                robots.push(robot);
                humans.push(human);
                n_robot += r;
                n_human += h;
            }
            rows.push(MixedRow {
                name: name.clone(),
                robotaxi_share: share,
                robotaxis: seed_spread(&robots),
                humans: seed_spread(&humans),
                training_seeds: members.len(),
                robotaxi_seeks: n_robot,
                human_seeks: n_human,
            });
        }
    }
    Ok(rows)
}

/// Model selection in the world that counts: each checkpoint's robotaxi seek over the seek of the humans
/// of the same runs (pooled over `seeds` seeds), in the mixed world with hails at one robotaxi share, on
/// `split`'s start times, as served.
pub fn mixed_ratios(
    ds: &Dataset,
    world_path: &std::path::Path,
    split: crate::dataset::Split,
    models: &[std::path::PathBuf],
    share: f64,
    seeds: u64,
) -> anyhow::Result<Vec<f64>> {
    let world = load_world(world_path)?;
    let env = crate::sim::mixed_world::MixedWorld::new(&ds.city, &world).with_hail(true);
    let starts = EvalSet::new(ds, split, usize::MAX, 0).starts;
    anyhow::ensure!(!starts.is_empty(), "the data set has no start states");
    models
        .iter()
        .map(|path| {
            let model = Model::load(path, tch::Device::Cpu)
                .with_context(|| format!("loading {}", path.display()))?;
            let mut policy = CheckpointPolicy {
                label: model.version(),
                model,
                traffic: ds.profile(),
                mask: true,
                crowding: false,
                live: true,
                draw: Default::default(),
            };
            let (robot, human, n_robot, _) = run_share(&env, &starts, &mut policy, share, seeds);
            Ok(seek_ratio(&robot, &human, n_robot))
        })
        .collect()
}

/// Robotaxi seek over the humans' in the same runs; infinite where no robotaxi seek was scored (a small city
/// at a small share may draw no robotaxi), so that a run without evidence is never the best.
fn seek_ratio(robot: &[Metrics], human: &[Metrics], robot_seeks: usize) -> f64 {
    if robot_seeks == 0 {
        return f64::INFINITY;
    }
    let mean = |m: &[Metrics]| MetricSpread::of(m).mean.avg_seek_minutes;
    mean(robot) / mean(human).max(1e-9)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn seeking(minutes: f64) -> Metrics {
        Metrics {
            episodes: 1,
            avg_seek_minutes: minutes,
            earning_efficiency: 0.0,
            success_rate: 1.0,
            mean_fare: 0.0,
            failed_inaccessible: 0.0,
            failed_timeout: 0.0,
        }
    }

    #[test]
    fn a_run_without_robotaxi_seeks_is_never_the_best_ratio() {
        let human = [seeking(20.0)];
        // No robotaxi drawn: its empty metrics read 0 minutes, which must not look like a perfect policy.
        assert_eq!(seek_ratio(&[seeking(0.0)], &human, 0), f64::INFINITY);
        assert!((seek_ratio(&[seeking(10.0)], &human, 3) - 0.5).abs() < 1e-12);
    }
}
