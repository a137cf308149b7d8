//! A trained checkpoint as an [`EvalPolicy`]: features from the same builder and distribution from the same
//! [`Policy::distribution_raw`] the server uses, then a draw (a greedy head yields one-hot rows, so CQL acts
//! greedily). A history-conditioned checkpoint (TrajGAIL), which the server refuses, runs through
//! [`HistoryPolicy`], fed each episode's states and the actions drawn.
use std::path::Path;

use rand::Rng;
use rand_chacha::ChaCha8Rng;

use crate::sim::data_env::EvalPolicy;
use cac_core::action::{Action, NUM_ACTIONS};
use cac_core::checkpoint::{CheckpointError, Manifest, PolicyHead};
use cac_core::city::{Cell, TimeSlot};
use cac_core::crowding::{self, Claims};
use cac_core::features::{Schema, TrafficLookup};
use cac_core::live::{LiveLookup, NoFeed};
use cac_core::policy::{sample_index, HistoryPolicy, Policy};

/// A loaded checkpoint: stateless (what the server serves) or history-conditioned.
// One per evaluated checkpoint: the size difference between variants does not matter.
#[allow(clippy::large_enum_variant)]
pub enum Model {
    Stateless(Policy),
    History(HistoryPolicy),
}

impl Model {
    /// Loads either kind, as its manifest's policy head says.
    pub fn load(path: &Path, device: tch::Device) -> Result<Model, CheckpointError> {
        let dir = cac_core::checkpoint::resolve(path)?;
        let manifest = cac_core::checkpoint::read_verified(&dir)?;
        Ok(match manifest.policy_head {
            PolicyHead::HistorySoftmax { .. } => Model::History(HistoryPolicy::load(&dir, device)?),
            _ => Model::Stateless(Policy::load(&dir, device)?),
        })
    }

    pub fn manifest(&self) -> &Manifest {
        match self {
            Model::Stateless(p) => &p.manifest,
            Model::History(p) => &p.manifest,
        }
    }

    pub fn version(&self) -> String {
        let m = self.manifest();
        m.label()
    }
}

/// The raw features of `states` in `schema` (from `traffic`, and `live` as of `now[i]`, by the builder the
/// server uses) and, when `mask`, their allowed moves as the server masks them: a policy's inputs, row by row.
pub fn inputs(
    city: &cac_core::city::City,
    schema: Schema,
    traffic: &dyn TrafficLookup,
    (live, now): (&dyn LiveLookup, &[i64]),
    states: &[(Cell, TimeSlot)],
    mask: bool,
) -> (Vec<f32>, Option<Vec<bool>>) {
    let len = schema.len();
    let mut feats = vec![0f32; states.len() * len];
    let mut allowed = vec![true; states.len() * NUM_ACTIONS];
    for (i, (cell, t)) in states.iter().enumerate() {
        let row = &mut feats[i * len..(i + 1) * len];
        schema.build_raw_live(city, traffic, live, now[i], *cell, *t, row);
        if mask {
            allowed[i * NUM_ACTIONS..(i + 1) * NUM_ACTIONS]
                .copy_from_slice(&cac_core::mdp::allowed_actions(city, *cell));
        }
    }
    (feats, mask.then_some(allowed))
}

/// How a move is drawn from its distribution.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub enum Draw {
    /// With a uniform from the world's generator (every evaluation table).
    #[default]
    World,
    /// As a server asked with a seed draws (`cac_core::policy::seeded_uniform`), each seed taken from the
    /// world's generator: the draws of a served twin handed the same seeds (`cac-loop`).
    Seeded,
}

impl Draw {
    fn uniform(self, rng: &mut ChaCha8Rng) -> f32 {
        match self {
            Draw::World => rng.random::<f32>(),
            Draw::Seeded => cac_core::policy::seeded_uniform(rng.random::<u64>()),
        }
    }
}

pub struct CheckpointPolicy<'a> {
    pub label: String,
    pub model: Model,
    pub traffic: &'a dyn TrafficLookup,
    /// Mask moves into inaccessible cells as the server does (off for the paper's protocol).
    pub mask: bool,
    /// The vehicles asking together are one fleet sharing the streets: each draw follows
    /// `cac_core::crowding` (only for the multi-vehicle worlds, never the DataEnv's independent episodes).
    pub crowding: bool,
    /// Feed the world's live events to a live schema (off: its live windows read as unknown, as a server
    /// without ingestion serves it).
    pub live: bool,
    pub draw: Draw,
}

impl EvalPolicy for CheckpointPolicy<'_> {
    fn name(&self) -> String {
        self.label.clone()
    }

    fn start(&mut self, episodes: usize) {
        if let Model::History(p) = &mut self.model {
            p.start(episodes);
        }
    }

    fn act(
        &mut self,
        episodes: &[usize],
        states: &[(Cell, TimeSlot)],
        rng: &mut ChaCha8Rng,
    ) -> Vec<Action> {
        let now = vec![0; states.len()];
        self.act_live(episodes, states, &NoFeed, &now, rng)
    }

    fn act_live(
        &mut self,
        episodes: &[usize],
        states: &[(Cell, TimeSlot)],
        live: &dyn LiveLookup,
        now: &[i64],
        rng: &mut ChaCha8Rng,
    ) -> Vec<Action> {
        let manifest = self.model.manifest();
        let schema = manifest.network.features;
        let live = if self.live { live } else { &NoFeed };
        let (feats, mask) = inputs(
            &manifest.city,
            schema,
            self.traffic,
            (live, now),
            states,
            self.mask,
        );
        let mask = mask.as_deref();
        let mut probs = match &mut self.model {
            Model::Stateless(p) => p.distribution_raw(&feats, mask),
            Model::History(p) => p.distribution_raw(episodes, &feats, mask),
        };
        let chosen: Vec<usize> = if self.crowding {
            let city = &self.model.manifest().city;
            let mut claims = Claims::of(states.iter().map(|s| s.0));
            probs
                .chunks_mut(NUM_ACTIONS)
                .zip(states)
                .map(|(p, &(cell, _))| {
                    claims.release(cell);
                    let targets = crowding::targets(city, cell);
                    crowding::discount(p, &targets, &claims);
                    let a = sample_index(p, self.draw.uniform(rng));
                    claims.claim(targets[a].unwrap_or(cell));
                    a
                })
                .collect()
        } else {
            probs
                .chunks(NUM_ACTIONS)
                .map(|p| sample_index(p, self.draw.uniform(rng)))
                .collect()
        };
        if let Model::History(p) = &mut self.model {
            p.took(&chosen);
        }
        chosen.into_iter().map(|a| Action::ALL[a]).collect()
    }
}
