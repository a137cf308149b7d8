//! `cac-train ope`: the logs a behaviour drives in the mixed world (or a served fleet's export), each
//! candidate's estimates and truth, and the report (`ope.json`, `ope.md`).
use std::path::PathBuf;

use anyhow::{Context, Result};

use super::estimators::Streamed;
use super::estimators::ESTIMATORS;
use super::{
    evaluate, Budget, CheckpointProbs, Deterministic, EndModel, Episode, EpisodeLog, Exploring,
    Probabilities, Replayed, Step, UniformAllowed,
};
use crate::dataset::{Dataset, Split};
use crate::prepare::from_log::LoggedSeek;
use crate::sim::data_env::EvalPolicy;
use crate::sim::eval_set::EvalSet;
use crate::sim::metrics::MetricSpread;
use crate::sim::mixed_world::MixedWorld;
use crate::sim::policies::{CheckpointPolicy, Model};
use crate::sim::reference::Heuristic;
use cac_core::action::Action;
use cac_core::city::TimeSlot;
use cac_core::features::TrafficLookup;

#[derive(clap::Args, Debug, Clone)]
pub struct OpeArgs {
    /// The data set: its profile feeds the policies' features, its `--split` days the windows' start times.
    #[arg(long)]
    pub data: PathBuf,
    /// The ground-truth world (`synth`'s world.json) the log is driven in, and the truth measured in.
    #[arg(long, required_unless_present = "log")]
    pub world: Option<PathBuf>,
    /// Instead of a world: a served fleet's decision log (`cac-server decisions export`: JSON lines, or
    /// Parquet, a file or a folder of days), read as it streams, its served distributions the behaviour; no
    /// truth.
    #[arg(long, conflicts_with_all = ["world", "behaviour"])]
    pub log: Option<PathBuf>,
    /// The export's outcomes (`decisions export --outcomes`), which end its seeks.
    #[arg(long, requires = "log")]
    pub outcomes: Option<PathBuf>,
    /// With `--log`: estimate from a uniform sample of at most this many of its seeks (seeded), so a log of
    /// any length is estimated in bounded memory; the counts say how many seeks the log has.
    #[arg(long, requires = "log")]
    pub sample_seeks: Option<usize>,
    #[arg(long, value_enum, default_value_t = crate::sim::eval_args::EvalSplit::Validation)]
    pub split: crate::sim::eval_args::EvalSplit,
    /// The logging policy (a checkpoint, sampled as served).
    #[arg(long, required_unless_present = "log")]
    pub behaviour: Option<PathBuf>,
    /// The behaviour's exploration: the chance of a uniformly drawn allowed move instead of its own draw.
    #[arg(long, default_value_t = 0.0)]
    pub explore: f32,
    /// Candidates: checkpoints, or the references `heuristic`, `planner` (the profile model's plan, with
    /// hails) and `uniform` (every allowed move alike): references differ from a learner by more than
    /// learners differ from each other, which a ranking needs.
    #[arg(long, num_args = 1.., required = true)]
    pub candidate: Vec<String>,
    /// Robotaxi share of the drivers.
    #[arg(long, default_value_t = 0.01)]
    pub share: f64,
    /// Logs, each of its own evaluation seeds (runs of the world), estimated separately.
    #[arg(long, default_value_t = 4)]
    pub logs: u64,
    /// Evaluation seeds (each two windows) pooled into one log.
    #[arg(long, default_value_t = 1)]
    pub seeds_per_log: u64,
    /// Evaluation seeds of the truth (each candidate driving the same windows).
    #[arg(long, default_value_t = 8)]
    pub truth_seeds: u64,
    #[arg(long, default_value_t = 8)]
    pub rollouts: usize,
    #[arg(long, default_value_t = 400)]
    pub bootstrap: usize,
    /// Scale the direct method's end model so that the behaviour's rollouts in it cost the log's own mean
    /// seek (`EndModel::calibrate`), before DM, DR and WDR use it. Needs the behaviour's checkpoint (its
    /// probabilities off the logged states), so not with `--log`.
    #[arg(long, conflicts_with = "log")]
    pub calibrate: bool,
    /// Where ope.json and ope.md go.
    #[arg(long)]
    pub out: PathBuf,
}

fn load<'a>(ds: &'a Dataset, path: &str) -> Result<CheckpointPolicy<'a>> {
    let model = Model::load(std::path::Path::new(path), tch::Device::Cpu)
        .with_context(|| format!("loading {path}"))?;
    anyhow::ensure!(
        matches!(model, Model::Stateless(_)),
        "{path}: a history-conditioned checkpoint has no per-state probabilities"
    );
    Ok(CheckpointPolicy {
        label: model.version(),
        model,
        traffic: ds.profile() as &dyn TrafficLookup,
        mask: true,
        crowding: false,
        // The log records no live windows yet, so a live schema is estimated and scored without its feed.
        live: false,
        draw: Default::default(),
    })
}

/// The mean seek over every seek of `runs` (the estimand: a seek's expected minutes), not a mean of per-run
/// means.
fn pooled_seek(runs: &[crate::sim::metrics::Metrics]) -> f64 {
    let n: usize = runs.iter().map(|m| m.episodes).sum();
    runs.iter()
        .map(|m| m.avg_seek_minutes * m.episodes as f64)
        .sum::<f64>()
        / n.max(1) as f64
}

/// The reference candidates by name (`heuristic`, `planner`, `uniform`), each both as it drives and as the
/// probabilities the estimators read; the planner is solved once, however often it is asked for.
struct References<'a> {
    ds: &'a Dataset,
    planner: std::cell::OnceCell<crate::sim::planner::Planner>,
}

type Reference<'a> = (Box<dyn EvalPolicy + 'a>, Box<dyn Probabilities + 'a>);

impl<'a> References<'a> {
    fn new(ds: &'a Dataset) -> References<'a> {
        References {
            ds,
            planner: std::cell::OnceCell::new(),
        }
    }

    /// `None` for a checkpoint's path.
    fn get(&'a self, name: &str) -> Option<Reference<'a>> {
        let ds = self.ds;
        let heuristic = || Heuristic {
            city: &ds.city,
            profile: ds.profile(),
        };
        match name {
            "heuristic" => Some((Box::new(heuristic()), Box::new(Deterministic(heuristic())))),
            "planner" => {
                let plan = self.planner.get_or_init(|| {
                    let chance = crate::sim::chance::PickupChance::of(
                        ds,
                        crate::sim::chance::PickupModel::Profile,
                        crate::sim::chance::DEFAULT_DEMAND_SCALE,
                    );
                    crate::sim::planner::Planner::solve(&ds.city, &chance, true)
                });
                Some((Box::new(plan), Box::new(Deterministic(plan))))
            }
            "uniform" => Some((
                Box::new(UniformAllowed(&ds.city)),
                Box::new(UniformAllowed(&ds.city)),
            )),
            _ => None,
        }
    }

    /// A candidate's probabilities by name: a reference, or a checkpoint's path.
    fn candidate(&'a self, name: &str) -> Result<Box<dyn Probabilities + 'a>> {
        Ok(match self.get(name) {
            Some((_, probs)) => probs,
            None => Box::new(CheckpointProbs {
                policy: load(self.ds, name)?,
            }),
        })
    }
}

/// A logged seek as the estimators read it, and the distributions served at its decisions.
fn episode_of(
    city: &cac_core::city::City,
    k: u64,
    seek: &LoggedSeek,
) -> Result<(Episode, Vec<f32>)> {
    let mut steps = Vec::with_capacity(seek.decisions.len());
    let mut served = Vec::with_capacity(seek.decisions.len() * cac_core::action::NUM_ACTIONS);
    for d in &seek.decisions {
        let probs = d.probs.with_context(|| {
            format!(
                "a decision of seek {k} carries no served distribution (an export without probs)"
            )
        })?;
        served.extend(probs);
        steps.push(Step {
            cell: city.cell_of_id(d.cell),
            t: TimeSlot {
                slot: d.slot,
                day: d.day,
            },
            action: Action::ALL[d.action as usize],
        });
    }
    let episode = Episode {
        steps,
        seek_minutes: seek.step_minutes,
    };
    Ok((episode, served))
}

/// Seeks per chunk of a streamed estimate: one batch of forward passes and model rollouts.
const CHUNK_SEEKS: usize = 4096;

type Streams<'a> = Vec<(String, Box<dyn Probabilities + 'a>, Streamed)>;

/// `ope --log`: the candidates estimated from a served fleet's export, whose served distributions are the
/// behaviour. There is no truth to check against; the candidates' features are rebuilt from the data set's
/// profile, which is what the server served from only where no live traffic was ingested. The export is read
/// twice as it streams (the end model, then every candidate's estimates a chunk of seeks at a time), so its
/// length does not bound memory; `--sample-seeks` estimates from a sample held in memory instead.
fn run_on_export(args: &OpeArgs, ds: &Dataset, log: &std::path::Path) -> Result<()> {
    use crate::prepare::from_log::{each_logged_seek, logged_seeks_of};
    let city = &ds.city;
    let references = References::new(ds);
    let paths = (log, args.outcomes.as_deref());
    let sample = args
        .sample_seeks
        .map(|n| logged_seeks_of(city, paths, Some(n)))
        .transpose()?;
    let each = |f: &mut dyn FnMut(LoggedSeek) -> Result<()>| match &sample {
        Some((seeks, counts)) => {
            seeks.iter().try_for_each(|s| f(s.clone()))?;
            Ok(counts.clone())
        }
        None => each_logged_seek(city, paths, &mut *f),
    };
    let hazard =
        crate::sim::chance::PickupChance::of(ds, crate::sim::chance::PickupModel::Hazard, 1.0);
    // (Not calibrated: a served log has the behaviour's distributions only where it decided.)
    let mut model = EndModel::new(Some(hazard));
    let (mut total, mut seeks) = (0.0, 0u64);
    let counts = each(&mut |seek| {
        let (e, _) = episode_of(city, seeks, &seek)?;
        model.add(city, &e);
        total += e.seek_minutes;
        seeks += 1;
        Ok(())
    })?;
    anyhow::ensure!(seeks > 0, "the log has no seeks ({counts:?})");
    let budget = Budget {
        rollouts: args.rollouts,
        bootstrap: args.bootstrap,
        seed: 0,
    };
    let mut streams: Streams<'_> = args
        .candidate
        .iter()
        .map(|name| {
            let c = references.candidate(name)?;
            Ok((name.clone(), c, Streamed::new(budget)))
        })
        .collect::<Result<_>>()?;
    let flush = |chunk: &mut Vec<Episode>, served: &mut Vec<f32>, streams: &mut Streams<'_>| {
        for (_, c, s) in streams.iter_mut() {
            s.add(
                city,
                chunk,
                &mut Replayed(served.clone()),
                c.as_mut(),
                &model,
            );
        }
        chunk.clear();
        served.clear();
    };
    let (mut chunk, mut served, mut k) = (Vec::new(), Vec::new(), 0u64);
    each(&mut |seek| {
        let (e, p) = episode_of(city, k, &seek)?;
        k += 1;
        chunk.push(e);
        served.extend(p);
        if chunk.len() == CHUNK_SEEKS {
            flush(&mut chunk, &mut served, &mut streams);
        }
        Ok(())
    })?;
    flush(&mut chunk, &mut served, &mut streams);
    let mut rows: Vec<serde_json::Value> = streams
        .into_iter()
        .map(|(name, _, s)| {
            serde_json::json!({ "log_seed": 0, "name": name, "estimates": s.finish(name.clone()) })
        })
        .collect();
    rows.push(
        serde_json::json!({ "log_seed": 0, "name": "behaviour (the log's own mean)",
        "seek_minutes": total / seeks as f64, "seeks": seeks }),
    );
    write_report(
        &args.out,
        serde_json::json!({ "log": log.display().to_string(), "counts": counts, "share": 0.0,
            "explore": 0.0, "logs": 1, "seeds_per_log": 0, "truth_seeds": 0, "truth": [], "rows": rows }),
    )
}

fn write_report(out: &std::path::Path, doc: serde_json::Value) -> Result<()> {
    std::fs::create_dir_all(out)?;
    std::fs::write(out.join("ope.json"), serde_json::to_string_pretty(&doc)?)?;
    let table = summary(&doc);
    std::fs::write(out.join("ope.md"), &table)?;
    println!("{table}");
    Ok(())
}

pub fn run(args: OpeArgs) -> Result<()> {
    let ds = Dataset::load(&args.data)?;
    if let Some(log) = &args.log {
        return run_on_export(&args, &ds, log);
    }
    let world_path = args
        .world
        .as_ref()
        .context("--world is required without --log")?;
    let world = crate::sim::fleet::load_world(world_path)?;
    let env = MixedWorld::new(&ds.city, &world).with_hail(true);
    let split: Split = args.split.split();
    let starts = EvalSet::new(&ds, split, usize::MAX, 0).starts;
    anyhow::ensure!(!starts.is_empty(), "the data set has no start states");
    let references = References::new(&ds);
    let candidate = |name: &str| references.candidate(name);
    let mut rows = Vec::new();
    // Drives the world with `name` on `seeds`: its per-seek mean, the spread over seeds, and the seeks.
    let behaviour_name = args
        .behaviour
        .as_ref()
        .context("--behaviour is required without --log")?
        .display()
        .to_string();
    // The direct method's prior: pickups per vacant step of the train days' seeks (`sim::chance`).
    let hazard =
        crate::sim::chance::PickupChance::of(&ds, crate::sim::chance::PickupModel::Hazard, 1.0);
    let behaviour = || -> Result<Exploring<'_>> {
        Ok(Exploring {
            inner: CheckpointProbs {
                policy: load(&ds, &behaviour_name)?,
            },
            epsilon: args.explore,
        })
    };
    let drive = |name: &str, seeds: &[u64]| -> Result<(f64, f64, usize)> {
        let mut policy: Box<dyn EvalPolicy + '_> = if name == behaviour_name {
            Box::new(behaviour()?)
        } else if let Some((driving, _)) = references.get(name) {
            driving
        } else {
            Box::new(load(&ds, name)?)
        };
        let mut none = crate::sim::mixed_world::Unrecorded;
        let (robot, _, n, _) = crate::sim::fleet::run_share_recorded(
            &env,
            &starts,
            policy.as_mut(),
            args.share,
            seeds,
            &mut none,
        );
        let spread = MetricSpread::of(&robot);
        Ok((pooled_seek(&robot), spread.std.avg_seek_minutes, n))
    };
    // The truth: each candidate (and the behaviour) driving the world on seeds no log uses.
    let truth_seeds: Vec<u64> = (1000..1000 + args.truth_seeds).collect();
    let mut truths = Vec::new();
    for name in std::iter::once(behaviour_name.clone()).chain(args.candidate.iter().cloned()) {
        let (mean, std, n) = drive(&name, &truth_seeds)?;
        truths.push(serde_json::json!({ "policy": name, "seek_minutes": mean,
            "std_over_seeds": std, "seeks": n }));
    }
    for log_seed in 0..args.logs {
        let mut behaviour = behaviour()?;
        let k = args.seeds_per_log.max(1);
        let log_seeds: Vec<u64> = (log_seed * k..(log_seed + 1) * k).collect();
        let mut log = EpisodeLog::default();
        let (robot, _, n, _) = crate::sim::fleet::run_share_recorded(
            &env,
            &starts,
            &mut behaviour,
            args.share,
            &log_seeds,
            &mut log,
        );
        // The log holds exactly the seeks the world scored, with the same minutes.
        let world_mean = pooled_seek(&robot);
        let log_mean = log.episodes.iter().map(|e| e.seek_minutes).sum::<f64>()
            / log.episodes.len().max(1) as f64;
        anyhow::ensure!(
            log.episodes.len() == n && (log_mean - world_mean).abs() < 1e-6,
            "log {log_seed}: {} seeks logged ({log_mean} min), {n} scored ({world_mean} min)",
            log.episodes.len()
        );
        let mut model = EndModel::fit(&ds.city, &log.episodes, Some(hazard.clone()));
        let scale = if args.calibrate {
            model.calibrate(
                &ds.city,
                &log.episodes,
                &mut behaviour,
                args.rollouts,
                log_seed,
            )
        } else {
            1.0
        };
        for name in &args.candidate {
            let mut c = candidate(name)?;
            let e = evaluate(
                &ds.city,
                &log.episodes,
                &mut behaviour,
                c.as_mut(),
                &model,
                Budget {
                    rollouts: args.rollouts,
                    bootstrap: args.bootstrap,
                    seed: log_seed,
                },
            );
            eprintln!(
                "ope: log {log_seed} {name}: {} seeks, ESS {:.1}",
                e.seeks, e.effective_seeks
            );
            // The truth of this log: the candidate driving the log's own seeds (the same windows and
            // passengers' draws as far as the candidate's moves leave them).
            let (same, _, same_n) = drive(name, &log_seeds)?;
            rows.push(
                serde_json::json!({ "log_seed": log_seed, "name": name, "estimates": e,
                "truth_same_seeds": same, "truth_same_seeds_seeks": same_n }),
            );
        }
        rows.push(
            serde_json::json!({ "log_seed": log_seed, "name": "behaviour (the log's own mean)",
            "seek_minutes": log_mean, "seeks": n, "model_scale": scale }),
        );
    }
    let doc = serde_json::json!({ "share": args.share, "split": split.name(), "logs": args.logs,
        "explore": args.explore, "calibrate": args.calibrate,
        "seeds_per_log": args.seeds_per_log,
        "truth_seeds": args.truth_seeds, "rollouts": args.rollouts, "bootstrap": args.bootstrap,
        "truth": truths, "rows": rows });
    write_report(&args.out, doc)
}

/// The report a person reads (`ope.md`): per candidate, its truths, the effective seeks and mean weight, and
/// per estimator the mean estimate over the logs with its mean error against the truth of the logs' own seeds
/// and the number of logs whose interval covers that truth.
pub fn summary(doc: &serde_json::Value) -> String {
    use std::fmt::Write;
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len().max(1) as f64;
    let truth_of = |name: &str| {
        doc["truth"]
            .as_array()
            .into_iter()
            .flatten()
            .find(|t| t["policy"] == name)
            .and_then(|t| t["seek_minutes"].as_f64())
            .unwrap_or(f64::NAN)
    };
    let rows: Vec<&serde_json::Value> = doc["rows"].as_array().into_iter().flatten().collect();
    let mut names: Vec<&str> = Vec::new();
    for r in rows.iter().filter(|r| r["estimates"].is_object()) {
        let n = r["name"].as_str().unwrap_or_default();
        if !names.contains(&n) {
            names.push(n);
        }
    }
    let mut out = String::new();
    let _ = writeln!(
        out,
        "Robotaxi share {} %, behaviour exploring {}, {} logs of {} evaluation seed(s); truth on {} other seeds.\n",
        doc["share"].as_f64().unwrap_or(0.0) * 100.0,
        // Stored from an f32: rounded back to the value given.
        (doc["explore"].as_f64().unwrap_or(0.0) * 1e4).round() / 1e4,
        doc["logs"],
        doc["seeds_per_log"],
        doc["truth_seeds"]
    );
    let _ = writeln!(
        out,
        "| Candidate | truth, other seeds (min) | truth, the logs' seeds | effective seeks | mean weight | {} |",
        ESTIMATORS.join(" | ")
    );
    let _ = writeln!(
        out,
        "|---|---|---|---|---|{}",
        "---|".repeat(ESTIMATORS.len())
    );
    for name in names {
        let mine: Vec<&&serde_json::Value> = rows
            .iter()
            .filter(|r| r["name"] == name && r["estimates"].is_object())
            .collect();
        let same: Vec<f64> = mine
            .iter()
            .map(|r| r["truth_same_seeds"].as_f64().unwrap_or(f64::NAN))
            .collect();
        let field = |f: &str| {
            mean(
                &mine
                    .iter()
                    .map(|r| r["estimates"][f].as_f64().unwrap_or(f64::NAN))
                    .collect::<Vec<_>>(),
            )
        };
        let cells: Vec<String> = (0..ESTIMATORS.len())
            .map(|j| {
                let at = |r: &serde_json::Value, k: &str| {
                    r["estimates"]["by"][j][1][k].as_f64().unwrap_or(f64::NAN)
                };
                let est: Vec<f64> = mine.iter().map(|r| at(r, "estimate")).collect();
                let err: Vec<f64> = est
                    .iter()
                    .zip(&same)
                    .map(|(e, t)| (e - t).abs() / t)
                    .collect();
                let covered = mine
                    .iter()
                    .zip(&same)
                    .filter(|(r, &t)| at(r, "low") <= t && t <= at(r, "high"))
                    .count();
                format!(
                    "{:.1} ({:.0} %, {covered}/{})",
                    mean(&est),
                    100.0 * mean(&err),
                    mine.len()
                )
            })
            .collect();
        let _ = writeln!(
            out,
            "| {name} | {:.2} | {:.2} | {:.1} | {:.2} | {} |",
            truth_of(name),
            mean(&same),
            field("effective_seeks"),
            field("mean_weight"),
            cells.join(" | ")
        );
    }
    out
}
