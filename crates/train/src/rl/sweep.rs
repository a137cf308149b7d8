//! `cac-train sweep`: model selection on the validation days only. Each candidate (an algorithm with its
//! flags) is trained with each `--seed`, every checkpoint it saves is scored on the validation split as
//! served, and the best candidate and checkpoint per algorithm (lowest validation seeking time, or with
//! `--world` the lowest robotaxi / human seek in the mixed world with hails, averaged over the `--share`s and
//! the training seeds) are written as the flags the reproduction trains every seed with. The test split is
//! never read here.
use std::collections::BTreeMap;
use std::path::PathBuf;

use anyhow::Context;
use clap::Parser;
use serde::Serialize;

use crate::dataset::{Dataset, Split};
use crate::rl::fit::FitArgs;
use crate::sim::metrics::MetricSpread;

#[derive(Debug, Clone, clap::Args)]
pub struct SweepArgs {
    #[arg(long)]
    pub data: PathBuf,
    /// Folder for the candidates' models, `sweep.md`, `sweep.json` and `chosen/ALGO.args`.
    #[arg(long)]
    pub out: PathBuf,
    /// `LABEL=FIT FLAGS`, e.g. `cac-b1=--algo cac --beta 1.0`; the flags are `cac-train fit`'s.
    #[arg(long = "candidate", required = true)]
    pub candidates: Vec<String>,
    /// Flags every candidate gets before its own (the shared training regime, e.g. `--target-update-every
    /// 2000`); they are part of the chosen flags.
    #[arg(long, default_value = "", allow_hyphen_values = true)]
    pub common: String,
    /// Gradient steps (iterations) of each candidate, and a checkpoint to score every this many.
    #[arg(long)]
    pub steps: u64,
    #[arg(long)]
    pub save_every: u64,
    /// Training seeds of every candidate (comma-separated): a checkpoint's score is its mean over them, so
    /// that one seed's luck does not choose a budget. With one seed a candidate's checkpoints are in
    /// `models/LABEL`, with several in `models/LABEL/seed-S`.
    #[arg(long = "seed", value_delimiter = ',', default_value = "1")]
    pub seeds: Vec<u64>,
    /// Evaluation seeds and validation start states per checkpoint.
    #[arg(long, default_value_t = 2)]
    pub eval_seeds: u64,
    #[arg(long, default_value_t = 5_000)]
    pub episodes: usize,
    /// The synthetic world's ground truth (`synth`'s world.json): choose on the mixed world with hails
    /// (robotaxi seek over the seek of the humans beside them, at `--share`) instead of the DataEnv's seek.
    #[arg(long)]
    pub world: Option<PathBuf>,
    /// With `--world`: the robotaxi shares the choice is made at (comma-separated); a checkpoint's score is
    /// the mean of its ratios at them, so a policy that wins at one share by crowding at another does not.
    #[arg(long, value_delimiter = ',', default_value = "0.1")]
    pub share: Vec<f64>,
    /// The stability rule budgets must pass: a checkpoint is chosen only when its candidate's score at twice
    /// its steps is within this share of the candidate's best (0.05: within 5 %), so `--steps` must reach
    /// twice a budget for it to be chosen. An algorithm none of whose checkpoints passes gets its best one,
    /// marked as not holding. 0 turns the rule off.
    #[arg(long, default_value_t = 0.05)]
    pub stable_within: f64,
}

/// `cac-train fit`'s flags as a command line, for parsing a candidate.
#[derive(Parser)]
struct FitLine {
    #[command(flatten)]
    fit: FitArgs,
}

/// One scored checkpoint of one candidate.
#[derive(Debug, Clone, Serialize)]
pub struct Scored {
    pub label: String,
    pub algo: String,
    pub flags: String,
    pub step: u64,
    /// The DataEnv's metrics: over evaluation seeds with one training seed, else over the training seeds
    /// (each one's mean over its evaluation seeds).
    pub validation: MetricSpread,
    /// With `--world`: robotaxi seek / human seek in the mixed world with hails on the validation days, at
    /// each share in `--share` order, the mean over the training seeds (empty without a world).
    pub mixed_ratios: Vec<f64>,
    /// Each training seed's ratios (in `--seed` order), of which `mixed_ratios` is the mean.
    pub seed_ratios: Vec<Vec<f64>>,
    /// Whether the curve holds at twice this checkpoint's steps (the stability rule); `None` when the run
    /// has no checkpoint there.
    pub holds: Option<bool>,
}

impl Scored {
    /// What the choice minimises: the mixed world's ratio when scored there, else the DataEnv's seek.
    fn score(&self) -> f64 {
        self.mixed_ratio()
            .unwrap_or(self.validation.mean.avg_seek_minutes)
    }

    /// The mixed world's ratio, averaged over the shares it was scored at.
    fn mixed_ratio(&self) -> Option<f64> {
        mean_ratio(&self.mixed_ratios)
    }
}

impl Scored {
    /// The flags that train this candidate to this checkpoint: the common ones, its own, its step count.
    pub fn fit_flags(&self, common: &str) -> String {
        format!("{common} {} --steps {}", self.flags, self.step)
            .trim()
            .to_string()
    }
}

fn parse_candidate(text: &str) -> anyhow::Result<(String, String)> {
    let (label, flags) = text
        .split_once('=')
        .with_context(|| format!("--candidate {text:?}: expected LABEL=FLAGS"))?;
    anyhow::ensure!(
        cac_core::checkpoint::is_plain_file_name(label.trim()),
        "--candidate label {label:?} must be a plain file name"
    );
    Ok((label.trim().to_string(), flags.trim().to_string()))
}

/// The step a version folder `step-NNNNNNNN` holds.
fn step_of(version: &str) -> Option<u64> {
    version.strip_prefix("step-")?.parse().ok()
}

pub fn run(args: SweepArgs) -> anyhow::Result<()> {
    let ds = Dataset::load(&args.data)
        .with_context(|| format!("loading data set {}", args.data.display()))?;
    anyhow::ensure!(!args.seeds.is_empty(), "--seed: at least one training seed");
    std::fs::create_dir_all(args.out.join("chosen"))?;
    let mut all: Vec<Scored> = Vec::new();
    for text in &args.candidates {
        let (label, flags) = parse_candidate(text)?;
        let mut algo = String::new();
        // Per training seed, its checkpoints' steps, DataEnv metrics and ratios at each share.
        let mut runs: Vec<Vec<Checkpoint>> = Vec::new();
        for &seed in &args.seeds {
            let mut out = args.out.join("models").join(&label);
            if args.seeds.len() > 1 {
                out = out.join(format!("seed-{seed}"));
            }
            eprintln!("sweep: {label} seed {seed}: {flags}");
            let (fit_algo, run) = fit_and_score(&ds, &args, &out, seed, &flags)
                .with_context(|| format!("candidate {label}, seed {seed}"))?;
            algo = fit_algo;
            runs.push(run);
        }
        anyhow::ensure!(
            runs.iter().all(|r| r.len() == runs[0].len()),
            "{label}: the seeds saved different checkpoints"
        );
        for (i, (step, _, _)) in runs[0].iter().enumerate() {
            let at: Vec<&Checkpoint> = runs.iter().map(|r| &r[i]).collect();
            anyhow::ensure!(
                at.iter().all(|(s, _, _)| s == step),
                "{label}: the seeds saved different checkpoints"
            );
            let seed_ratios: Vec<Vec<f64>> = at.iter().map(|(_, _, r)| r.clone()).collect();
            let validation = if at.len() == 1 {
                at[0].1.clone()
            } else {
                let means: Vec<_> = at.iter().map(|(_, v, _)| v.mean).collect();
                MetricSpread::of(&means)
            };
            let scored = Scored {
                label: label.clone(),
                algo: algo.clone(),
                flags: flags.clone(),
                step: *step,
                validation,
                mixed_ratios: mean_over_seeds(&seed_ratios),
                seed_ratios,
                holds: None,
            };
            eprintln!(
                "sweep: {label} step {step}: validation seek {:.2} min{}",
                scored.validation.mean.avg_seek_minutes,
                scored.mixed_ratio().map_or(String::new(), |r| format!(
                    ", mixed world {r:.3} x the humans"
                ))
            );
            all.push(scored);
        }
    }
    mark_holding(&mut all, args.stable_within);
    let chosen = choose(&all, args.stable_within > 0.0);
    for best in chosen.values() {
        std::fs::write(
            args.out.join("chosen").join(format!("{}.args", best.algo)),
            format!("{}\n", best.fit_flags(&args.common)),
        )?;
    }
    let table = markdown(&all, &chosen);
    std::fs::write(args.out.join("sweep.md"), &table)?;
    std::fs::write(
        args.out.join("sweep.json"),
        serde_json::to_string_pretty(&serde_json::json!({
            "split": "validation",
            "seeds": args.seeds,
            "common": args.common,
            "steps": args.steps,
            "save_every": args.save_every,
            "stable_within": args.stable_within,
            "shares": args.world.as_ref().map(|_| &args.share),
            "scored": all,
            "chosen": chosen,
        }))?,
    )?;
    println!("{table}");
    Ok(())
}

/// One scored checkpoint of one training seed: its step, the DataEnv's metrics over the evaluation seeds, and
/// its ratio at each share (empty without a world).
type Checkpoint = (u64, MetricSpread, Vec<f64>);

/// Trains one candidate with one seed into `out` and scores every checkpoint it saved: its step, the DataEnv's
/// metrics over the evaluation seeds, and with a world its ratio at each share. Returns the algorithm's name too.
fn fit_and_score(
    ds: &Dataset,
    args: &SweepArgs,
    out: &std::path::Path,
    seed: u64,
    flags: &str,
) -> anyhow::Result<(String, Vec<Checkpoint>)> {
    let line = format!(
        "fit --data {} --out {} --seed {seed} --no-progress --save-every {} {} {flags} --steps {}",
        args.data.display(),
        out.display(),
        args.save_every,
        args.common,
        args.steps
    );
    let fit = FitLine::try_parse_from(line.split_whitespace())
        .with_context(|| line.clone())?
        .fit;
    let algo = fit.algo.name().to_string();
    if out.exists() {
        std::fs::remove_dir_all(out)?;
    }
    crate::rl::fit::run(fit)?;
    let versions = cac_core::checkpoint::list_versions(out)?;
    let paths: Vec<PathBuf> = versions.iter().map(|v| out.join(v)).collect();
    let scores = crate::sim::eval::score_each(
        ds,
        &paths,
        Split::Validation,
        args.eval_seeds,
        args.episodes,
    )?;
    // Per checkpoint, its ratio at each share (none without a world).
    let mut ratios: Vec<Vec<f64>> = vec![Vec::new(); paths.len()];
    if let Some(world) = &args.world {
        for &share in &args.share {
            let at = crate::sim::fleet::mixed_ratios(
                ds,
                world,
                Split::Validation,
                &paths,
                share,
                args.eval_seeds,
            )?;
            for (r, x) in ratios.iter_mut().zip(at) {
                r.push(x);
            }
        }
    }
    let mut run = Vec::with_capacity(versions.len());
    for ((v, validation), mixed) in versions.iter().zip(scores).zip(ratios) {
        let step = step_of(v).with_context(|| format!("version {v}"))?;
        run.push((step, validation, mixed));
    }
    Ok((algo, run))
}

/// Per share, the mean of the training seeds' ratios (`seed_ratios[seed][share]`).
fn mean_over_seeds(seed_ratios: &[Vec<f64>]) -> Vec<f64> {
    let shares = seed_ratios.first().map_or(0, Vec::len);
    (0..shares)
        .map(|i| seed_ratios.iter().map(|r| r[i]).sum::<f64>() / seed_ratios.len() as f64)
        .collect()
}

/// The mean of a checkpoint's ratios over the shares (`None` when it was not scored in the mixed world; an
/// infinite ratio, a run without robotaxi seeks, stays infinite).
fn mean_ratio(ratios: &[f64]) -> Option<f64> {
    (!ratios.is_empty()).then(|| ratios.iter().sum::<f64>() / ratios.len() as f64)
}

/// Sets each checkpoint's [`Scored::holds`]: its candidate's score at twice its steps is within `within` of
/// the candidate's best (issue 29's rule: a budget counts when training on to twice it does not lose more).
fn mark_holding(all: &mut [Scored], within: f64) {
    let best = |label: &str, all: &[Scored]| {
        all.iter()
            .filter(|r| r.label == label)
            .map(Scored::score)
            .fold(f64::INFINITY, f64::min)
    };
    let holds: Vec<Option<bool>> = all
        .iter()
        .map(|r| {
            let twice = all
                .iter()
                .find(|o| o.label == r.label && o.step == 2 * r.step)?;
            Some(twice.score() <= best(&r.label, all) * (1.0 + within))
        })
        .collect();
    for (r, h) in all.iter_mut().zip(holds) {
        r.holds = h;
    }
}

/// Per algorithm, the candidate and checkpoint with the lowest validation score (as served): the mixed
/// world's ratio when the sweep scored there, else the DataEnv's seeking time. With `stable`, only among the
/// checkpoints whose curve holds ([`mark_holding`]), when the algorithm has any.
pub fn choose(all: &[Scored], stable: bool) -> BTreeMap<String, Scored> {
    let mut best: BTreeMap<String, Scored> = BTreeMap::new();
    let eligible = |s: &Scored| {
        !stable
            || s.holds == Some(true)
            || !all
                .iter()
                .any(|o| o.algo == s.algo && o.holds == Some(true))
    };
    for s in all.iter().filter(|s| eligible(s)) {
        let better = best.get(&s.algo).is_none_or(|b| s.score() < b.score());
        if better {
            best.insert(s.algo.clone(), s.clone());
        }
    }
    best
}

/// The table's mixed-world cell: the ratio, or with several shares each one and their mean; with several
/// training seeds, the standard deviation of the seeds' means beside it.
fn mixed_cell(r: &Scored) -> String {
    let cell = match (r.mixed_ratio(), r.mixed_ratios.as_slice()) {
        (None, _) => return "-".to_string(),
        (Some(x), [_]) => format!("{x:.3}"),
        (Some(x), each) => {
            let each: Vec<String> = each.iter().map(|v| format!("{v:.3}")).collect();
            format!("{} (mean {x:.3})", each.join(" / "))
        }
    };
    if r.seed_ratios.len() < 2 {
        return cell;
    }
    let means: Vec<f64> = r.seed_ratios.iter().filter_map(|s| mean_ratio(s)).collect();
    let n = means.len() as f64;
    let mean = means.iter().sum::<f64>() / n;
    let sd = (means.iter().map(|m| (m - mean).powi(2)).sum::<f64>() / n).sqrt();
    format!("{cell}, sd {sd:.3} over {} seeds", means.len())
}

fn markdown(all: &[Scored], chosen: &BTreeMap<String, Scored>) -> String {
    let mut s = String::from(
        "| Candidate | Flags | Step | Validation seek (min) | EE (Yuan/hour) | Success rate | Mixed world, robotaxi / human seek | Holds at twice the steps | Chosen |\n|---|---|---|---|---|---|---|---|---|\n",
    );
    for r in all {
        let m = &r.validation.mean;
        let is_chosen = chosen
            .get(&r.algo)
            .is_some_and(|c| c.label == r.label && c.step == r.step);
        let holds = match r.holds {
            Some(true) => "yes",
            Some(false) => "no",
            None => "-",
        };
        s += &format!(
            "| {} | `{}` | {} | {:.2} | {:.2} | {:.3} | {} | {holds} | {} |\n",
            r.label,
            r.flags,
            r.step,
            m.avg_seek_minutes,
            m.earning_efficiency,
            m.success_rate,
            mixed_cell(r),
            if is_chosen { "yes" } else { "" }
        );
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::metrics::Metrics;

    fn scored(label: &str, algo: &str, step: u64, seek: f64) -> Scored {
        let m = Metrics {
            episodes: 1,
            avg_seek_minutes: seek,
            earning_efficiency: 0.0,
            success_rate: 1.0,
            mean_fare: 0.0,
            failed_inaccessible: 0.0,
            failed_timeout: 0.0,
        };
        Scored {
            label: label.into(),
            algo: algo.into(),
            flags: format!("--algo {algo}"),
            step,
            validation: MetricSpread::of(&[m]),
            mixed_ratios: Vec::new(),
            seed_ratios: Vec::new(),
            holds: None,
        }
    }

    #[test]
    fn the_lowest_validation_seek_per_algorithm_wins() {
        let all = [
            scored("a", "cac", 5000, 12.0),
            scored("a", "cac", 10000, 11.0),
            scored("b", "cac", 5000, 11.5),
            scored("c", "cql", 5000, 20.0),
        ];
        let c = choose(&all, false);
        assert_eq!((c["cac"].label.as_str(), c["cac"].step), ("a", 10000));
        assert_eq!(c["cql"].label, "c");
        let table = markdown(&all, &c);
        assert_eq!(table.matches("| yes |").count(), 2, "{table}");
        assert_eq!(step_of("step-00020000"), Some(20_000));
        // The chosen flags carry the shared regime, so every seed trains as the candidate did.
        assert_eq!(
            c["cac"].fit_flags("--critic-lr 1e-3"),
            "--critic-lr 1e-3 --algo cac --steps 10000"
        );
        // Scored in the mixed world, the ratio decides, whatever the DataEnv says.
        let mut world = all.to_vec();
        world[0].mixed_ratios = vec![0.6];
        world[1].mixed_ratios = vec![0.9];
        world[2].mixed_ratios = vec![0.7];
        let c = choose(&world, false);
        assert_eq!((c["cac"].label.as_str(), c["cac"].step), ("a", 5000));
        assert!(parse_candidate("no-flags").is_err());
        assert!(parse_candidate("../x=--algo cac").is_err());
    }

    #[test]
    fn over_several_shares_the_mean_ratio_decides() {
        // A wins at the small share by crowding at the large one; B is steadier and has the lower mean.
        let mut a = scored("a", "cac", 5000, 12.0);
        a.mixed_ratios = vec![0.5, 1.4];
        let mut b = scored("b", "cac", 5000, 12.0);
        b.mixed_ratios = vec![0.7, 1.0];
        let c = choose(&[a.clone(), b], false);
        assert_eq!(c["cac"].label, "b");
        assert_eq!(mixed_cell(&a), "0.500 / 1.400 (mean 0.950)");
        // Over training seeds: each share's mean, and the spread of the seeds' own means.
        a.seed_ratios = vec![vec![0.4, 1.2], vec![0.6, 1.6]];
        a.mixed_ratios = mean_over_seeds(&a.seed_ratios);
        assert_eq!(a.mixed_ratios, vec![0.5, 1.4]);
        assert_eq!(
            mixed_cell(&a),
            "0.500 / 1.400 (mean 0.950), sd 0.150 over 2 seeds"
        );
        assert_eq!(mean_ratio(&[]), None);
        assert_eq!(mean_ratio(&[0.6, f64::INFINITY]), Some(f64::INFINITY));
    }

    #[test]
    fn a_budget_is_chosen_only_where_its_curve_holds_at_twice_the_steps() {
        // Candidate a peaks at 10k and falls off by 20k (the reproduction's CAC); b is a little worse at its
        // best but holds. c has no checkpoint at twice any of its steps.
        let curve = |label: &str, algo: &str, seeks: &[(u64, f64)]| -> Vec<Scored> {
            seeks
                .iter()
                .map(|&(step, seek)| scored(label, algo, step, seek))
                .collect()
        };
        let mut all = curve(
            "a",
            "cac",
            &[(5000, 0.93), (10000, 0.54), (15000, 0.59), (20000, 0.71)],
        );
        all.extend(curve(
            "b",
            "cac",
            &[(5000, 1.0), (10000, 0.61), (15000, 0.60), (20000, 0.62)],
        ));
        all.extend(curve("c", "sac", &[(15000, 0.7), (20000, 0.6)]));
        mark_holding(&mut all, 0.05);
        let holds: Vec<_> = all.iter().map(|r| r.holds).collect();
        assert_eq!(
            holds,
            [
                Some(true),
                Some(false),
                None,
                None,
                Some(true),
                Some(true),
                None,
                None,
                None,
                None
            ]
        );
        let c = choose(&all, true);
        assert_eq!((c["cac"].label.as_str(), c["cac"].step), ("b", 10000));
        // An algorithm without a holding checkpoint still gets its best, marked as not known to hold.
        assert_eq!((c["sac"].step, c["sac"].holds), (20000, None));
        assert_eq!((choose(&all, false)["cac"].label.as_str()), "a");
        let table = markdown(&all, &c);
        assert!(
            table.contains("| 10000 | 0.61 | 0.00 | 1.000 | - | yes | yes |"),
            "{table}"
        );
    }

    #[test]
    fn a_candidate_parses_as_fit_flags() {
        let line = "fit --data d --out o --algo cac --beta 1.0 --steps 10";
        let fit = FitLine::try_parse_from(line.split_whitespace())
            .unwrap()
            .fit;
        assert_eq!(fit.algo.name(), "cac");
        assert_eq!(fit.hyper.beta, Some(1.0));
    }
}
