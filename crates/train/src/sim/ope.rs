//! Off-policy evaluation: a candidate's mean seek estimated from seeks another policy drove, before the
//! candidate drives, and checked against the truth in the same world (`cac-train ope`).
//!
//! A seek is an episode: the decisions `t = 0 .. T-1` of one robotaxi from the start of a seek to its end, each
//! with the behaviour's and the candidate's probability of the move it was told. Its cost is the seek's minutes
//! `G`, spread over its decisions as the world spends them: 5 minutes for each decision after which the seek
//! goes on, the rest (`G - 5 (T - 1)`: 0 after a pickup, the penalty of a failure) on the last. With
//! `rho_t` the product of the probability ratios up to `t`:
//! - **IS** `mean(rho_{T-1} G)`, **WIS** `sum(rho_{T-1} G) / sum(rho_{T-1})` (self-normalised, "SNIPS");
//! - **PDIS** `mean(sum_t rho_t c_t)`, and **WPDIS** with each `rho_t` over its mean over episodes;
//! - **DM**: a model fitted on the log (the chance that a decision ends the seek, per cell, hour and whether
//!   it was a PICKUP, smoothed toward the log's mean; the MDP's known moves) in which the candidate is rolled
//!   out from each logged seek's first state: an estimate without weights, as biased as its model;
//! - **DR** (per decision): `sum_t rho_t (c_t - Q(s_t, a_t)) + rho_{t-1} V(s_t)` with the model's `Q` and `V`
//!   (rollouts), and **WDR** with the normalised weights of WPDIS.
//!
//! Each comes with a bootstrap interval over seeks (95 %), and the effective sample size of the seek weights
//! with the candidate's mass on moves the behaviour (nearly) never takes. The mixed world is many vehicles:
//! a seek's value also depends on the other robotaxis, which the candidate would move too; at a small
//! robotaxi share that coupling is small, which is where these estimates are meant to be read.
use std::collections::HashMap;
use std::path::PathBuf;

use anyhow::{Context, Result};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::dataset::{Dataset, Split};
use crate::sim::data_env::{EvalPolicy, MAX_STEPS};
use crate::sim::eval_set::EvalSet;
use crate::sim::metrics::{MetricSpread, Outcome};
use crate::sim::mixed_world::{MixedWorld, SeekSink};
use crate::sim::policies::{inputs, CheckpointPolicy, Model};
use crate::sim::reference::Heuristic;
use cac_core::action::{Action, NUM_ACTIONS};
use cac_core::city::{Cell, City, TimeSlot, SLOT_MINUTES};
use cac_core::features::TrafficLookup;
use cac_core::mdp;
use cac_core::policy::sample_index;

/// One logged decision.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Step {
    pub cell: Cell,
    pub t: TimeSlot,
    pub action: Action,
}

/// One scored seek.
#[derive(Debug, Clone, PartialEq)]
pub struct Episode {
    pub steps: Vec<Step>,
    pub seek_minutes: f64,
}

impl Episode {
    /// The minutes each decision costs (see the module's convention); they sum to `seek_minutes`.
    pub fn costs(&self) -> Vec<f64> {
        let n = self.steps.len();
        let mut c = vec![SLOT_MINUTES; n];
        if let Some(last) = c.last_mut() {
            *last = self.seek_minutes - SLOT_MINUTES * (n as f64 - 1.0);
        }
        c
    }
}

/// The world's own decision log: the scored seeks of the robotaxis a run drove.
#[derive(Default)]
pub struct EpisodeLog {
    open: HashMap<usize, Vec<Step>>,
    pub episodes: Vec<Episode>,
}

impl SeekSink for EpisodeLog {
    fn decided(&mut self, vehicle: usize, cell: Cell, t: TimeSlot, action: Action) {
        self.open
            .entry(vehicle)
            .or_default()
            .push(Step { cell, t, action });
    }

    fn ended(&mut self, vehicle: usize, outcome: Option<&Outcome>) {
        let steps = self.open.remove(&vehicle).unwrap_or_default();
        if let (Some(o), false) = (outcome, steps.is_empty()) {
            self.episodes.push(Episode {
                steps,
                seek_minutes: o.seek_minutes,
            });
        }
    }
}

/// A policy whose probability of every move can be read at any state.
pub trait Probabilities {
    fn name(&self) -> String;
    /// Rows of `NUM_ACTIONS` probabilities, one per state.
    fn probs(&mut self, states: &[(Cell, TimeSlot)]) -> Vec<f32>;
}

/// A stateless checkpoint as served (masked): the features and distribution the server computes.
pub struct CheckpointProbs<'a> {
    pub policy: CheckpointPolicy<'a>,
}

impl Probabilities for CheckpointProbs<'_> {
    fn name(&self) -> String {
        self.policy.label.clone()
    }
    fn probs(&mut self, states: &[(Cell, TimeSlot)]) -> Vec<f32> {
        let manifest = self.policy.model.manifest();
        let (feats, mask) = inputs(
            &manifest.city,
            manifest.network.features,
            self.policy.traffic,
            states,
            true,
        );
        match &self.policy.model {
            Model::Stateless(p) => p.distribution_raw(&feats, mask.as_deref()),
            Model::History(_) => unreachable!("refused when loaded"),
        }
    }
}

/// A behaviour that explores: with chance `epsilon` a move drawn uniformly among the cell's allowed ones,
/// else the checkpoint's draw, i.e. `(1 - epsilon) p + epsilon / allowed`: every allowed move keeps support
/// in the log, which importance weights need of any candidate that may make it.
pub struct Exploring<'a> {
    pub inner: CheckpointProbs<'a>,
    pub epsilon: f32,
}

impl Probabilities for Exploring<'_> {
    fn name(&self) -> String {
        if self.epsilon > 0.0 {
            format!("{} (epsilon {})", self.inner.name(), self.epsilon)
        } else {
            self.inner.name()
        }
    }
    fn probs(&mut self, states: &[(Cell, TimeSlot)]) -> Vec<f32> {
        let mut p = self.inner.probs(states);
        if self.epsilon > 0.0 {
            let city = &self.inner.policy.model.manifest().city;
            for (row, &(cell, _)) in p.chunks_mut(NUM_ACTIONS).zip(states) {
                let allowed = mdp::allowed_actions(city, cell);
                let n = allowed.iter().filter(|&&a| a).count().max(1) as f32;
                for (x, ok) in row.iter_mut().zip(allowed) {
                    *x = (1.0 - self.epsilon) * *x + if ok { self.epsilon / n } else { 0.0 };
                }
            }
        }
        p
    }
}

impl EvalPolicy for Exploring<'_> {
    fn name(&self) -> String {
        Probabilities::name(self)
    }
    fn act(
        &mut self,
        _: &[usize],
        states: &[(Cell, TimeSlot)],
        rng: &mut ChaCha8Rng,
    ) -> Vec<Action> {
        self.probs(states)
            .chunks(NUM_ACTIONS)
            .map(|p| Action::ALL[sample_index(p, rng.random::<f32>())])
            .collect()
    }
}

/// The behaviour of a served log: the distributions that were served, in the log's order (what
/// [`evaluate`] asks of a behaviour: one call with every logged state, in episode order).
pub struct Replayed(pub Vec<f32>);

impl Probabilities for Replayed {
    fn name(&self) -> String {
        "the served distributions".into()
    }
    fn probs(&mut self, states: &[(Cell, TimeSlot)]) -> Vec<f32> {
        assert_eq!(
            self.0.len(),
            states.len() * NUM_ACTIONS,
            "one served row per logged state"
        );
        self.0.clone()
    }
}

/// A deterministic policy (the heuristic): probability 1 on the move it makes.
pub struct Deterministic<P: EvalPolicy>(pub P);

impl<P: EvalPolicy> Probabilities for Deterministic<P> {
    fn name(&self) -> String {
        self.0.name()
    }
    fn probs(&mut self, states: &[(Cell, TimeSlot)]) -> Vec<f32> {
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        let episodes: Vec<usize> = (0..states.len()).collect();
        let mut out = vec![0f32; states.len() * NUM_ACTIONS];
        for (i, a) in self.0.act(&episodes, states, &mut rng).iter().enumerate() {
            out[i * NUM_ACTIONS + a.index()] = 1.0;
        }
        out
    }
}

/// The log's model of the world: the chance that a decision ends its seek, by (cell, hour, PICKUP or not),
/// smoothed (a prior worth [`PRIOR_VISITS`] visits) toward the train days' pickup hazard of the state when one
/// is given, else toward the log's own rate of that kind. The log only visits where the behaviour drives, so
/// its own rate is that of the behaviour's favourite cells: an optimistic prior for anywhere else.
pub struct EndModel {
    counts: HashMap<(u32, u32, bool), (f64, f64)>,
    prior: [f64; 2],
    hazard: Option<crate::sim::chance::PickupChance>,
}

const PRIOR_VISITS: f64 = 2.0;

impl EndModel {
    pub fn fit(
        city: &City,
        episodes: &[Episode],
        hazard: Option<crate::sim::chance::PickupChance>,
    ) -> EndModel {
        let mut counts: HashMap<(u32, u32, bool), (f64, f64)> = HashMap::new();
        let mut kind = [(0f64, 0f64); 2];
        for e in episodes {
            // Every decision but the last went on; the last ended the seek unless it timed out (a full
            // horizon of decisions costing the whole horizon's minutes).
            let timed_out =
                e.steps.len() == MAX_STEPS && e.seek_minutes == MAX_STEPS as f64 * SLOT_MINUTES;
            let ended_last = !timed_out;
            for (k, s) in e.steps.iter().enumerate() {
                let end = (k + 1 == e.steps.len() && ended_last) as u8 as f64;
                let pickup = s.action == Action::Pickup;
                let c = counts
                    .entry((city.cell_id(s.cell), s.t.hour(), pickup))
                    .or_default();
                c.0 += end;
                c.1 += 1.0;
                let g = &mut kind[pickup as usize];
                g.0 += end;
                g.1 += 1.0;
            }
        }
        let prior = kind.map(|(e, n)| if n > 0.0 { e / n } else { 0.0 });
        EndModel {
            counts,
            prior,
            hazard,
        }
    }

    pub fn end_chance(&self, city: &City, cell: Cell, t: TimeSlot, a: Action) -> f64 {
        let pickup = a == Action::Pickup;
        let p0 = match &self.hazard {
            Some(h) => h.at(cell, t) as f64,
            None => self.prior[pickup as usize],
        };
        let (e, n) = self
            .counts
            .get(&(city.cell_id(cell), t.hour(), pickup))
            .copied()
            .unwrap_or_default();
        (e + PRIOR_VISITS * p0) / (n + PRIOR_VISITS)
    }
}

/// Mean remaining seek minutes of the candidate from each `(cell, t, decisions left)`, over `rollouts`
/// rollouts each in the fitted model (all rollouts advance together, one batch of states per step).
pub fn model_values(
    city: &City,
    model: &EndModel,
    candidate: &mut dyn Probabilities,
    starts: &[(Cell, TimeSlot, usize)],
    rollouts: usize,
    seed: u64,
) -> Vec<f64> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let n = starts.len() * rollouts;
    let mut state: Vec<(Cell, TimeSlot)> = (0..n)
        .map(|i| (starts[i / rollouts].0, starts[i / rollouts].1))
        .collect();
    let mut left: Vec<usize> = (0..n).map(|i| starts[i / rollouts].2).collect();
    let mut cost = vec![0f64; n];
    let mut alive: Vec<usize> = (0..n).filter(|&i| left[i] > 0).collect();
    while !alive.is_empty() {
        let states: Vec<(Cell, TimeSlot)> = alive.iter().map(|&i| state[i]).collect();
        let probs = candidate.probs(&states);
        let mut next = Vec::with_capacity(alive.len());
        for (k, &i) in alive.iter().enumerate() {
            let a = Action::ALL[sample_index(
                &probs[k * NUM_ACTIONS..(k + 1) * NUM_ACTIONS],
                rng.random::<f32>(),
            )];
            let (cell, t) = state[i];
            if rng.random::<f64>() < model.end_chance(city, cell, t, a) {
                continue;
            }
            cost[i] += SLOT_MINUTES;
            left[i] -= 1;
            state[i] = mdp::transition(city, cell, t, a).unwrap_or((cell, t.next()));
            if left[i] > 0 {
                next.push(i);
            }
        }
        alive = next;
    }
    cost.chunks(rollouts.max(1))
        .map(|c| c.iter().sum::<f64>() / c.len() as f64)
        .collect()
}

/// What each estimator needs of one seek: its costs, cumulative weights and the model's values.
struct Terms {
    cost: Vec<f64>,
    rho: Vec<f64>,
    /// `Q(s_t, a_t)` and `V(s_t)` of the fitted model under the candidate.
    q: Vec<f64>,
    v: Vec<f64>,
}

/// An estimate with its bootstrap interval.
#[derive(Debug, Clone, Copy, serde::Serialize)]
pub struct Interval {
    pub estimate: f64,
    pub low: f64,
    pub high: f64,
}

#[derive(Debug, Clone, serde::Serialize)]
pub struct Estimates {
    pub candidate: String,
    pub seeks: usize,
    pub decisions: usize,
    pub by: Vec<(String, Interval)>,
    /// `(sum w)^2 / sum w^2` of the seek weights.
    pub effective_seeks: f64,
    /// The mean seek weight: 1 in expectation; far below 1, the log has not seen the weights' heavy tail (or
    /// the candidate makes moves the behaviour does not).
    pub mean_weight: f64,
    /// The candidate's mean probability on moves the behaviour gives under 1e-3.
    pub mass_outside_support: f64,
}

const ESTIMATORS: [&str; 7] = ["IS", "WIS", "PDIS", "WPDIS", "DM", "DR", "WDR"];

/// The seven estimates of the episodes in `pick` (indices into `terms`, repeats allowed).
fn estimate(terms: &[Terms], pick: &[usize]) -> [f64; 7] {
    let n = pick.len().max(1) as f64;
    let horizon = pick.iter().map(|&i| terms[i].cost.len()).max().unwrap_or(0);
    // Mean weight at each decision, an ended seek keeping its final weight.
    let mut mean_rho = vec![0f64; horizon];
    for &i in pick {
        let r = &terms[i].rho;
        for (t, m) in mean_rho.iter_mut().enumerate() {
            *m += r[t.min(r.len() - 1)] / n;
        }
    }
    let (mut is, mut w, mut pdis, mut wpdis, mut dm, mut dr, mut wdr) =
        (0f64, 0f64, 0f64, 0f64, 0f64, 0f64, 0f64);
    for &i in pick {
        let x = &terms[i];
        let last = *x.rho.last().unwrap_or(&1.0);
        // The seek's minutes: its costs add up to them.
        is += last * x.cost.iter().sum::<f64>();
        w += last;
        dm += x.v.first().copied().unwrap_or(0.0);
        let (mut prev, mut prev_n) = (1.0, 1.0);
        let steps = x
            .rho
            .iter()
            .zip(&mean_rho)
            .zip(&x.cost)
            .zip(x.q.iter().zip(&x.v));
        for (((&r, &m), &c), (&q, &v)) in steps {
            let rn = r / m.max(1e-300);
            pdis += r * c;
            wpdis += rn * c;
            dr += r * (c - q) + prev * v;
            wdr += rn * (c - q) + prev_n * v;
            (prev, prev_n) = (r, rn);
        }
    }
    [
        is / n,
        is / w.max(1e-300),
        pdis / n,
        wpdis / n,
        dm / n,
        dr / n,
        wdr / n,
    ]
}

/// How much work an estimate gets: model rollouts per state, bootstrap resamples, and the seed of both.
#[derive(Debug, Clone, Copy)]
pub struct Budget {
    pub rollouts: usize,
    pub bootstrap: usize,
    pub seed: u64,
}

/// Estimates `candidate`'s mean seek from `episodes` driven by `behaviour`.
pub fn evaluate(
    city: &City,
    episodes: &[Episode],
    behaviour: &mut dyn Probabilities,
    candidate: &mut dyn Probabilities,
    hazard: Option<crate::sim::chance::PickupChance>,
    budget: Budget,
) -> Estimates {
    let Budget {
        rollouts,
        bootstrap,
        seed,
    } = budget;
    let model = EndModel::fit(city, episodes, hazard);
    let states: Vec<(Cell, TimeSlot)> = episodes
        .iter()
        .flat_map(|e| e.steps.iter().map(|s| (s.cell, s.t)))
        .collect();
    let (b, c) = (behaviour.probs(&states), candidate.probs(&states));
    // V at each decision, and V at the state each logged move leads to (for Q).
    let mut at = Vec::with_capacity(states.len());
    let mut after = Vec::with_capacity(states.len());
    for e in episodes {
        for (k, s) in e.steps.iter().enumerate() {
            let left = MAX_STEPS - k;
            at.push((s.cell, s.t, left));
            let (nc, nt) =
                mdp::transition(city, s.cell, s.t, s.action).unwrap_or((s.cell, s.t.next()));
            after.push((nc, nt, left - 1));
        }
    }
    let v_at = model_values(city, &model, candidate, &at, rollouts, seed);
    let v_after = model_values(city, &model, candidate, &after, rollouts, seed ^ 0x5EED);
    let mut terms = Vec::with_capacity(episodes.len());
    let mut k = 0;
    let mut outside = 0f64;
    for e in episodes {
        let (mut rho, mut q, mut v) = (Vec::new(), Vec::new(), Vec::new());
        let mut r = 1.0;
        for s in &e.steps {
            let row = k * NUM_ACTIONS;
            let a = s.action.index();
            r *= c[row + a] as f64 / (b[row + a] as f64).max(1e-12);
            rho.push(r);
            let end = model.end_chance(city, s.cell, s.t, s.action);
            q.push((1.0 - end) * (SLOT_MINUTES + v_after[k]));
            v.push(v_at[k]);
            outside += (0..NUM_ACTIONS)
                .filter(|&x| b[row + x] < 1e-3)
                .map(|x| c[row + x] as f64)
                .sum::<f64>();
            k += 1;
        }
        terms.push(Terms {
            cost: e.costs(),
            rho,
            q,
            v,
        });
    }
    let all: Vec<usize> = (0..terms.len()).collect();
    let point = estimate(&terms, &all);
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0xB007);
    let mut samples: Vec<[f64; 7]> = (0..bootstrap)
        .map(|_| {
            let pick: Vec<usize> = (0..terms.len())
                .map(|_| rng.random_range(0..terms.len()))
                .collect();
            estimate(&terms, &pick)
        })
        .collect();
    let by = (0..ESTIMATORS.len())
        .map(|j| {
            samples.sort_by(|x, y| x[j].total_cmp(&y[j]));
            let q = |f: f64| {
                samples
                    .get(((samples.len() as f64 - 1.0) * f).round() as usize)
                    .map_or(f64::NAN, |s| s[j])
            };
            (
                ESTIMATORS[j].to_string(),
                Interval {
                    estimate: point[j],
                    low: q(0.025),
                    high: q(0.975),
                },
            )
        })
        .collect();
    let w: Vec<f64> = terms
        .iter()
        .map(|t| *t.rho.last().unwrap_or(&1.0))
        .collect();
    let (s1, s2) = (w.iter().sum::<f64>(), w.iter().map(|x| x * x).sum::<f64>());
    Estimates {
        candidate: candidate.name(),
        seeks: episodes.len(),
        decisions: states.len(),
        by,
        effective_seeks: if s2 > 0.0 { s1 * s1 / s2 } else { 0.0 },
        mean_weight: s1 / w.len().max(1) as f64,
        mass_outside_support: outside / states.len().max(1) as f64,
    }
}

#[derive(clap::Args, Debug, Clone)]
pub struct OpeArgs {
    /// The data set: its profile feeds the policies' features, its `--split` days the windows' start times.
    #[arg(long)]
    pub data: PathBuf,
    /// The ground-truth world (`synth`'s world.json) the log is driven in, and the truth measured in.
    #[arg(long, required_unless_present = "log")]
    pub world: Option<PathBuf>,
    /// Instead of a world: a served fleet's decision log (`cac-server decisions export`, JSON lines), its served
    /// distributions the behaviour; no truth.
    #[arg(long, conflicts_with_all = ["world", "behaviour"])]
    pub log: Option<PathBuf>,
    /// The export's outcomes (`decisions export --outcomes`), which end its seeks.
    #[arg(long, requires = "log")]
    pub outcomes: Option<PathBuf>,
    #[arg(long, value_enum, default_value_t = crate::sim::eval_args::EvalSplit::Validation)]
    pub split: crate::sim::eval_args::EvalSplit,
    /// The logging policy (a checkpoint, sampled as served).
    #[arg(long, required_unless_present = "log")]
    pub behaviour: Option<PathBuf>,
    /// The behaviour's exploration: the chance of a uniformly drawn allowed move instead of its own draw.
    #[arg(long, default_value_t = 0.0)]
    pub explore: f32,
    /// Candidates: checkpoints, or `heuristic`.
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

/// `cac-train ope`: logs with the behaviour, estimates each candidate on each log, measures each candidate's
/// truth in the same world, and writes the table.
/// A candidate by name: `heuristic`, or a checkpoint's path.
fn candidate<'a>(ds: &'a Dataset, name: &str) -> Result<Box<dyn Probabilities + 'a>> {
    Ok(if name == "heuristic" {
        Box::new(Deterministic(Heuristic {
            city: &ds.city,
            profile: ds.profile(),
        }))
    } else {
        Box::new(CheckpointProbs {
            policy: load(ds, name)?,
        })
    })
}

/// `ope --log`: the candidates estimated from a served fleet's export, whose served distributions are the
/// behaviour. There is no truth to check against; the candidates' features are rebuilt from the data set's
/// profile, which is what the server served from only where no live traffic was ingested.
fn run_on_export(args: &OpeArgs, ds: &Dataset, log: &std::path::Path) -> Result<()> {
    let (decisions, outcomes) = crate::prepare::from_log::read_log(log, args.outcomes.as_ref())?;
    let (seeks, counts) = crate::prepare::from_log::logged_seeks(&ds.city, &decisions, &outcomes)?;
    let mut episodes = Vec::new();
    let mut served = Vec::new();
    for seek in &seeks {
        let mut steps = Vec::new();
        for d in &seek.decisions {
            let probs = d.probs.with_context(|| {
                format!(
                    "decision {}/{} carries no served distribution",
                    d.request_id, d.state_index
                )
            })?;
            served.extend(probs);
            steps.push(Step {
                cell: ds.city.cell_of_id(d.cell),
                t: TimeSlot {
                    slot: d.slot,
                    day: d.day,
                },
                action: Action::ALL[d.action as usize],
            });
        }
        episodes.push(Episode {
            steps,
            seek_minutes: seek.step_minutes,
        });
    }
    anyhow::ensure!(!episodes.is_empty(), "the log has no seeks ({counts:?})");
    let log_mean = episodes.iter().map(|e| e.seek_minutes).sum::<f64>() / episodes.len() as f64;
    let hazard =
        crate::sim::chance::PickupChance::of(ds, crate::sim::chance::PickupModel::Hazard, 1.0);
    let mut rows = Vec::new();
    for name in &args.candidate {
        let mut c = candidate(ds, name)?;
        let e = evaluate(
            &ds.city,
            &episodes,
            &mut Replayed(served.clone()),
            c.as_mut(),
            Some(hazard.clone()),
            Budget {
                rollouts: args.rollouts,
                bootstrap: args.bootstrap,
                seed: 0,
            },
        );
        rows.push(serde_json::json!({ "log_seed": 0, "name": name, "estimates": e }));
    }
    rows.push(
        serde_json::json!({ "log_seed": 0, "name": "behaviour (the log's own mean)",
        "seek_minutes": log_mean, "seeks": episodes.len() }),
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
    let candidate = |name: &str| candidate(&ds, name);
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
        } else if name == "heuristic" {
            Box::new(Heuristic {
                city: &ds.city,
                profile: ds.profile(),
            })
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
        for name in &args.candidate {
            let mut c = candidate(name)?;
            let e = evaluate(
                &ds.city,
                &log.episodes,
                &mut behaviour,
                c.as_mut(),
                Some(hazard.clone()),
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
            "seek_minutes": log_mean, "seeks": n }),
        );
    }
    let doc = serde_json::json!({ "share": args.share, "split": split.name(), "logs": args.logs,
        "explore": args.explore,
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

#[cfg(test)]
mod tests {
    use super::*;
    use cac_core::city::fixtures::tiny_city;

    /// A policy that draws from fixed probabilities everywhere.
    struct Fixed(Vec<f32>);
    impl Probabilities for Fixed {
        fn name(&self) -> String {
            "fixed".into()
        }
        fn probs(&mut self, states: &[(Cell, TimeSlot)]) -> Vec<f32> {
            self.0
                .iter()
                .copied()
                .cycle()
                .take(states.len() * NUM_ACTIONS)
                .collect()
        }
    }

    fn row(stay: f32, pickup: f32) -> Vec<f32> {
        let mut p = vec![0f32; NUM_ACTIONS];
        p[Action::Stay.index()] = stay;
        p[Action::Pickup.index()] = pickup;
        p
    }

    #[test]
    fn the_behaviour_estimated_on_its_own_log_is_its_mean_and_weights_move_the_estimate() {
        let city = tiny_city();
        let here = Cell { row: 0, col: 0 };
        let t = TimeSlot { slot: 100, day: 0 };
        let step = |a| Step {
            cell: here,
            t,
            action: a,
        };
        // PICKUP ends a seek at once; STAY never does: seeks of STAYs then a PICKUP.
        let episodes: Vec<Episode> = (0..40)
            .map(|i| {
                let stays = i % 4;
                let mut steps = vec![step(Action::Stay); stays];
                steps.push(step(Action::Pickup));
                Episode {
                    steps,
                    seek_minutes: SLOT_MINUTES * stays as f64,
                }
            })
            .collect();
        let mean = episodes.iter().map(|e| e.seek_minutes).sum::<f64>() / 40.0;
        for e in &episodes {
            assert!((e.costs().iter().sum::<f64>() - e.seek_minutes).abs() < 1e-9);
        }
        let mut b = Fixed(row(0.5, 0.5));
        let same = evaluate(
            &city,
            &episodes,
            &mut b,
            &mut Fixed(row(0.5, 0.5)),
            None,
            Budget {
                rollouts: 4,
                bootstrap: 50,
                seed: 1,
            },
        );
        for (name, i) in &same.by {
            if name != "DM" && name != "DR" && name != "WDR" {
                assert!((i.estimate - mean).abs() < 1e-9, "{name}: {i:?} vs {mean}");
            }
            assert!(i.low <= i.high, "{name}");
        }
        assert!((same.effective_seeks - 40.0).abs() < 1e-9);
        // A candidate that presses PICKUP more often seeks less, and every estimator says so.
        let eager = evaluate(
            &city,
            &episodes,
            &mut b,
            &mut Fixed(row(0.2, 0.8)),
            None,
            Budget {
                rollouts: 4,
                bootstrap: 50,
                seed: 1,
            },
        );
        for ((name, e), (_, s)) in eager.by.iter().zip(&same.by) {
            assert!(
                e.estimate < s.estimate,
                "{name}: {} vs {}",
                e.estimate,
                s.estimate
            );
        }
        assert!(eager.effective_seeks < 40.0);
        assert_eq!(eager.mass_outside_support, 0.0);
    }
}
