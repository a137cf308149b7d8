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
use anyhow::Context;
use std::path::PathBuf;

use crate::dataset::{Dataset, Split};
use crate::live_events::DayEvents;
use crate::sim::chance::{PickupChance, PickupModel};
use crate::sim::data_env::{DataEnv, Episode, EvalPolicy, UniformPolicy};
pub use crate::sim::eval_args::{EvalArgs, EvalSplit};
use crate::sim::eval_set::{EvalSet, SplitGoals};
use crate::sim::metrics::{MetricSpread, Metrics, Outcome};
use crate::sim::page;
use crate::sim::planner::Planner;
use crate::sim::policies::{CheckpointPolicy, Model};
use crate::sim::reference::{Heuristic, Oracle};
use crate::sim::report;
use crate::sim::table::MAP_PATHS;
pub use crate::sim::table::{row_name, Row};
use cac_core::city::Cell;
use cac_core::live::{LiveLookup, NoFeed};

fn reference_row(name: &str, kind: &str, metrics: MetricSpread, first: Vec<Episode>) -> Row {
    let outcomes = first.iter().map(|e| e.outcome).collect();
    Row {
        name: name.into(),
        labels: vec![kind.into()],
        algorithm: kind.into(),
        metrics,
        unmasked: None,
        per_seed_seek_minutes: Vec::new(),
        outcomes,
        paths: first.into_iter().take(MAP_PATHS).map(|e| e.path).collect(),
    }
}

/// Scores one policy from the set's starts over `seeds` seeds, with the evaluated days' live events `feed`
/// before each state's slot; returns the spread over seeds and the first seed's episodes.
pub fn score(
    env: &DataEnv,
    policy: &mut dyn EvalPolicy,
    set: &EvalSet,
    feed: &dyn LiveLookup,
    seeds: u64,
) -> (MetricSpread, Vec<Episode>) {
    let mut per_seed = Vec::new();
    let mut first = Vec::new();
    for seed in 0..seeds.max(1) {
        let episodes = env.run_live(policy, &set.starts, &set.clock, feed, seed, seed == 0);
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
    (set, feed): (&EvalSet, &dyn LiveLookup),
    model: Model,
    seeds: u64,
) -> Scored {
    let label = model.version();
    let mut p = CheckpointPolicy {
        label: label.clone(),
        model,
        traffic: ds.profile(),
        mask: true,
        crowding: false,
        live: true,
        draw: Default::default(),
    };
    let (masked, first) = score(env, &mut p, set, feed, seeds);
    p.mask = false;
    let (unmasked, _) = score(env, &mut p, set, feed, seeds);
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
    planner: (PickupModel, f32),
    live: bool,
) -> anyhow::Result<(EvalSet, Vec<Row>)> {
    let set = EvalSet::new(ds, split, episodes, MAP_PATHS);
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
    let events = live.then(|| DayEvents::of(ds, split));
    let feed: &dyn LiveLookup = match &events {
        Some(e) => e,
        None => &NoFeed,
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
    let (m, first) = score(&env, &mut UniformPolicy, &set, feed, seeds);
    rows.push(reference_row("Random", "random", m, first));
    let mut heuristic = Heuristic {
        city: &ds.city,
        profile: ds.profile(),
    };
    let (m, first) = score(&env, &mut heuristic, &set, feed, 1);
    rows.push(reference_row("Heuristic", "heuristic", m, first));
    let chance = PickupChance::of(ds, planner.0, planner.1);
    let mut planner = Planner::solve(&ds.city, &chance, false);
    let (m, first) = score(&env, &mut planner, &set, feed, 1);
    rows.push(reference_row("Planner", "planner", m, first));
    let mut oracle = Oracle::new(&ds.city, &goals);
    let (m, first) = score(&env, &mut oracle, &set, feed, 1);
    rows.push(reference_row("Oracle", "oracle", m, first));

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
        let scored = score_checkpoint(ds, &env, (&set, feed), model, seeds);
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
            ..reference_row(&name, &algorithm, metrics, head.first)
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
    let loaded = models
        .iter()
        .map(|path| {
            Model::load(path, tch::Device::Cpu)
                .with_context(|| format!("loading {}", path.display()))
        })
        .collect::<anyhow::Result<Vec<Model>>>()?;
    // The split's events only when a model reads them (the tally of a full week takes a few seconds).
    let live = loaded
        .iter()
        .any(|m| m.manifest().network.features.is_live());
    let events = live.then(|| DayEvents::of(ds, split));
    let feed: &dyn LiveLookup = match &events {
        Some(e) => e,
        None => &NoFeed,
    };
    Ok(loaded
        .into_iter()
        .map(|model| score_checkpoint(ds, &env, (&set, feed), model, seeds).masked)
        .collect())
}

pub fn run(args: EvalArgs) -> anyhow::Result<()> {
    let ds = Dataset::load(&args.data)
        .with_context(|| format!("loading data set {}", args.data.display()))?;
    let split = args.split.split();
    let (set, rows) = evaluate(
        &ds,
        &args.model,
        split,
        args.seeds,
        args.episodes,
        (args.planner_pickup_model, args.planner_demand_scale),
        !args.no_live,
    )?;
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    let mut figures = Vec::new();
    let table = report::write_all(&args.out, &ds, &set, args.seeds, &rows, &mut figures)?;
    println!("{table}");
    let (mut mixed, mut fleet) = (Vec::new(), Vec::new());
    if let Some(world) = &args.world {
        mixed = crate::sim::fleet::evaluate_mixed(&ds, &args, world)?;
        println!(
            "{}",
            report::write_mixed(&args.out, &mixed, args.hail(), &mut figures)?
        );
        fleet = crate::sim::fleet::evaluate_fleet(&ds, &args, world)?;
        println!("{}", report::write_fleet(&args.out, &fleet, &mut figures)?);
    }
    // The maps show the served product's planner: with hails unless they are off.
    let chance = PickupChance::of(&ds, args.planner_pickup_model, args.planner_demand_scale);
    let planner = Planner::solve(&ds.city, &chance, args.hail());
    let (maps, curves) = maps_and_curves(&args.model, &ds, &planner)?;
    let protocol = report::protocol(&ds, &set, args.seeds);
    let page = page::write(&page::Page {
        dir: &args.out,
        protocol: &protocol,
        table1: &rows,
        mixed: &mixed,
        fleet: &fleet,
        hail: args.hail(),
        figures: &figures,
        maps,
        curves,
    })?;
    println!(
        "report written to {}; open {}",
        args.out.display(),
        page.display()
    );
    Ok(())
}

/// For the page: the policy maps of the first CAC checkpoint (else the first servable one) at
/// [`page::MAP_HOURS`] beside the planner's, and the training curves found beside the first checkpoint of each row.
#[allow(clippy::type_complexity)]
fn maps_and_curves(
    models: &[PathBuf],
    ds: &Dataset,
    planner: &Planner,
) -> anyhow::Result<(Vec<(String, maud::Markup)>, Vec<(String, PathBuf)>)> {
    let mut curves = Vec::new();
    let mut seen: Vec<String> = Vec::new();
    let mut mapped: Option<(Model, String)> = None;
    for path in models {
        let model = Model::load(path, tch::Device::Cpu)
            .with_context(|| format!("loading {}", path.display()))?;
        let name = row_name(model.manifest());
        if !seen.contains(&name) {
            curves.extend(
                page::curves_beside(path)
                    .into_iter()
                    .map(|f| (name.clone(), f)),
            );
            seen.push(name.clone());
        }
        let better = match &mapped {
            None => matches!(model, Model::Stateless(_)),
            Some((m, _)) => m.manifest().algorithm != "cac" && model.manifest().algorithm == "cac",
        };
        if better && matches!(model, Model::Stateless(_)) {
            mapped = Some((model, name));
        }
    }
    let maps = match &mapped {
        Some((model, name)) => page::MAP_HOURS
            .iter()
            .filter_map(|&h| {
                let moves = page::policy_moves(model, ds.profile(), h)?;
                let plan = page::planner_moves(planner, &ds.city, h);
                let agree = 100.0 * page::agreement(&moves, &plan);
                Some([
                    (
                        format!(
                            "{name} ({}), Monday {h:02}:00: the planner's move in {agree:.0} % of cells",
                            model.version()
                        ),
                        page::moves_map(&ds.city, h, &moves),
                    ),
                    (
                        format!("Planner, Monday {h:02}:00"),
                        page::moves_map(&ds.city, h, &plan),
                    ),
                ])
            })
            .flatten()
            .collect(),
        None => Vec::new(),
    };
    Ok((maps, curves))
}

/// The Table I JSON row of the checkpoint at `model` (matched by its `name/version`), with the table's
/// protocol, for a manifest's `evaluation` field.
pub fn row_for(
    table_json: &std::path::Path,
    model: &std::path::Path,
) -> anyhow::Result<serde_json::Value> {
    let version = cac_core::checkpoint::read_verified(&cac_core::checkpoint::resolve(model)?)?;
    let label = version.label();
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
    let mixed = mixed_for(table_json, row["name"].as_str().unwrap_or_default())?;
    Ok(serde_json::json!({
        "protocol": table["protocol"],
        "policy": row,
        "humans": human,
        "mixed": mixed,
    }))
}

/// The mixed world's rows of the policy named `name` and of the reference rows, from the `mixed.json`
/// beside `table_json` (None when the evaluation ran no world): what the console shows first.
fn mixed_for(
    table_json: &std::path::Path,
    name: &str,
) -> anyhow::Result<Option<serde_json::Value>> {
    let path = table_json.with_file_name(report::MIXED_JSON);
    if !path.is_file() {
        return Ok(None);
    }
    let text =
        std::fs::read_to_string(&path).with_context(|| format!("reading {}", path.display()))?;
    let mixed: serde_json::Value = serde_json::from_str(&text)?;
    let rows: Vec<serde_json::Value> = mixed["rows"]
        .as_array()
        .cloned()
        .unwrap_or_default()
        .into_iter()
        .filter(|r| {
            [name, "Heuristic", "Planner"].contains(&r["name"].as_str().unwrap_or_default())
        })
        .map(|r| {
            let (robot, human) = (
                r["robotaxis"]["mean"]["avg_seek_minutes"]
                    .as_f64()
                    .unwrap_or(f64::NAN),
                r["humans"]["mean"]["avg_seek_minutes"]
                    .as_f64()
                    .unwrap_or(f64::NAN),
            );
            serde_json::json!({
                "name": r["name"],
                "robotaxi_share": r["robotaxi_share"],
                "robotaxi_seek_minutes": robot,
                "human_seek_minutes": human,
                "ratio": robot / human,
                "robotaxi_seeks": r["robotaxi_seeks"],
            })
        })
        .collect();
    Ok(Some(
        serde_json::json!({ "hail": mixed["hail"], "rows": rows }),
    ))
}
