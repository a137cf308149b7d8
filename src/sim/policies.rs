//! A trained checkpoint as an [`EvalPolicy`]: features from the same builder and distribution from the same
//! [`Policy::distribution_raw`] the server uses, then a draw (a greedy head yields one-hot rows, so CQL acts
//! greedily).
use rand::Rng;
use rand_chacha::ChaCha8Rng;

use crate::action::{Action, NUM_ACTIONS};
use crate::city::{Cell, TimeSlot};
use crate::features::{build_raw, TrafficLookup, FEATURE_LEN};
use crate::policy::{sample_index, Policy};
use crate::sim::data_env::EvalPolicy;

pub struct CheckpointPolicy<'a> {
    pub label: String,
    pub policy: Policy,
    pub traffic: &'a dyn TrafficLookup,
    /// Mask moves into inaccessible cells as the server does (off for the paper's protocol).
    pub mask: bool,
}

impl EvalPolicy for CheckpointPolicy<'_> {
    fn name(&self) -> String {
        self.label.clone()
    }

    fn act(&mut self, states: &[(Cell, TimeSlot)], rng: &mut ChaCha8Rng) -> Vec<Action> {
        let city = &self.policy.manifest.city;
        let mut feats = vec![0f32; states.len() * FEATURE_LEN];
        let mut mask = vec![true; states.len() * NUM_ACTIONS];
        for (i, (cell, t)) in states.iter().enumerate() {
            build_raw(
                city,
                self.traffic,
                *cell,
                *t,
                &mut feats[i * FEATURE_LEN..(i + 1) * FEATURE_LEN],
            );
            if self.mask {
                for a in Action::ALL {
                    mask[i * NUM_ACTIONS + a.index()] =
                        city.step(*cell, a).is_some_and(|c| city.is_accessible(c));
                }
            }
        }
        let probs = self
            .policy
            .distribution_raw(&feats, self.mask.then_some(mask.as_slice()));
        probs
            .chunks(NUM_ACTIONS)
            .map(|p| Action::ALL[sample_index(p, rng.random::<f32>())])
            .collect()
    }
}
