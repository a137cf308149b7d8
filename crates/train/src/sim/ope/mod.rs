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
pub mod command;
pub mod end_model;
pub mod estimators;

use std::collections::HashMap;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::sim::data_env::EvalPolicy;
use crate::sim::mixed_world::{SeekEnd, SeekSink};
use crate::sim::policies::{inputs, CheckpointPolicy, Model};
use cac_core::action::{Action, NUM_ACTIONS};
use cac_core::city::{Cell, TimeSlot, SLOT_MINUTES};
use cac_core::mdp;
use cac_core::policy::sample_index;

pub use command::{run, summary, OpeArgs};
pub use estimators::{evaluate, model_values, Budget, EndModel, Estimates, Interval};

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

    fn ended(&mut self, vehicle: usize, end: SeekEnd<'_>) {
        let steps = self.open.remove(&vehicle).unwrap_or_default();
        if let (Some(o), false) = (end.scored(), steps.is_empty()) {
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
            (&cac_core::live::NoFeed, &vec![0; states.len()]),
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
            let uniform = UniformAllowed(city).probs(states);
            for (x, u) in p.iter_mut().zip(uniform) {
                *x = (1.0 - self.epsilon) * *x + self.epsilon * u;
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
        draw(&self.probs(states), rng)
    }
}

/// One move drawn from each row of probabilities: how a stochastic [`Probabilities`] drives.
fn draw(probs: &[f32], rng: &mut ChaCha8Rng) -> Vec<Action> {
    probs
        .chunks(NUM_ACTIONS)
        .map(|p| Action::ALL[sample_index(p, rng.random::<f32>())])
        .collect()
}

/// Every move the cell allows alike: a candidate far from any learner, so that estimates can be checked
/// on candidates whose truths differ.
pub struct UniformAllowed<'a>(pub &'a cac_core::city::City);

impl Probabilities for UniformAllowed<'_> {
    fn name(&self) -> String {
        "uniform".into()
    }
    fn probs(&mut self, states: &[(Cell, TimeSlot)]) -> Vec<f32> {
        let mut out = vec![0f32; states.len() * NUM_ACTIONS];
        for (row, &(cell, _)) in out.chunks_mut(NUM_ACTIONS).zip(states) {
            let allowed = mdp::allowed_actions(self.0, cell);
            let n = allowed.iter().filter(|&&a| a).count().max(1) as f32;
            for (x, ok) in row.iter_mut().zip(allowed) {
                *x = if ok { 1.0 / n } else { 0.0 };
            }
        }
        out
    }
}

impl EvalPolicy for UniformAllowed<'_> {
    fn name(&self) -> String {
        Probabilities::name(self)
    }
    fn act(
        &mut self,
        _: &[usize],
        states: &[(Cell, TimeSlot)],
        rng: &mut ChaCha8Rng,
    ) -> Vec<Action> {
        draw(&self.probs(states), rng)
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

#[cfg(test)]
mod tests {
    use super::*;
    use cac_core::city::fixtures::tiny_city;

    #[test]
    fn the_uniform_reference_spreads_its_mass_over_the_allowed_moves_only() {
        let city = tiny_city();
        let t = TimeSlot { slot: 100, day: 0 };
        // A corner cell allows fewer moves than an inner one; both rows sum to one.
        let states = [(Cell { row: 0, col: 0 }, t), (Cell { row: 1, col: 1 }, t)];
        let p = UniformAllowed(&city).probs(&states);
        for (row, &(cell, _)) in p.chunks(NUM_ACTIONS).zip(&states) {
            let allowed = mdp::allowed_actions(&city, cell);
            let n = allowed.iter().filter(|&&a| a).count() as f32;
            assert!((row.iter().sum::<f32>() - 1.0).abs() < 1e-6);
            for (x, ok) in row.iter().zip(allowed) {
                assert_eq!(*x, if ok { 1.0 / n } else { 0.0 });
            }
        }
        // Its draws never leave the allowed moves.
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let corner = [(Cell { row: 0, col: 0 }, t); 200];
        let allowed = mdp::allowed_actions(&city, corner[0].0);
        let moves = UniformAllowed(&city).act(&[], &corner, &mut rng);
        assert!(moves.iter().all(|a| allowed[a.index()]));
    }
}
