//! Rollouts: the current policy acts on the DataEnv (the evaluator's world), and every step's normalised
//! features and action are recorded, so the learner trains on exactly what it did there.
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use tch::{Device, Kind, Tensor};

use super::conditioned::{CondNet, StepState};
use super::episodes::Episodes;
use crate::sim::data_env::{DataEnv, EvalPolicy};
use crate::sim::metrics::Outcome;
use cac_core::action::{Action, NUM_ACTIONS};
use cac_core::city::{Cell, City, TimeSlot};
use cac_core::features::{Normalization, TrafficLookup};
use cac_core::policy::sample_index;

pub struct Rollouts {
    pub episodes: Episodes,
    pub outcomes: Vec<Outcome>,
}

struct Recorder<'a> {
    policy: &'a CondNet,
    state: StepState,
    city: &'a City,
    traffic: &'a dyn TrafficLookup,
    norm: &'a Normalization,
    feats: Vec<Vec<f32>>,
    actions: Vec<Vec<i64>>,
    device: Device,
}

impl EvalPolicy for Recorder<'_> {
    fn name(&self) -> String {
        "rollout".into()
    }

    fn act(
        &mut self,
        episodes: &[usize],
        states: &[(Cell, TimeSlot)],
        rng: &mut ChaCha8Rng,
    ) -> Vec<Action> {
        let schema = self.policy.net.config.features;
        let mut rows = vec![0f32; states.len() * schema.len()];
        for (row, (cell, t)) in rows.chunks_mut(schema.len()).zip(states) {
            schema.build_raw(self.city, self.traffic, *cell, *t, row);
            self.norm.apply(row);
        }
        let n = states.len() as i64;
        let x = Tensor::from_slice(&rows)
            .reshape([n, schema.len() as i64])
            .to_device(self.device);
        let ids: Vec<i64> = episodes.iter().map(|&e| e as i64).collect();
        let ids = Tensor::from_slice(&ids).to_device(self.device);
        let probs = tch::no_grad(|| {
            self.policy
                .step(&x, &ids, &self.state)
                .softmax(-1, Kind::Float)
                .to_device(Device::Cpu)
        });
        let probs = Vec::<f32>::try_from(probs.reshape([-1])).expect("float probabilities");
        let chosen: Vec<i64> = probs
            .chunks(NUM_ACTIONS)
            .map(|p| sample_index(p, rng.random::<f32>()) as i64)
            .collect();
        let a = Tensor::from_slice(&chosen).to_device(self.device);
        tch::no_grad(|| self.policy.advance(&x, &ids, &a, &mut self.state));
        for ((&e, row), &c) in episodes.iter().zip(rows.chunks(schema.len())).zip(&chosen) {
            self.feats[e].extend_from_slice(row);
            self.actions[e].push(c);
        }
        chosen.iter().map(|&c| Action::ALL[c as usize]).collect()
    }
}

/// One episode per start (with its expert condition), acting by sampling the policy; deterministic in `seed`.
#[allow(clippy::too_many_arguments)]
pub fn collect(
    env: &DataEnv,
    policy: &CondNet,
    traffic: &dyn TrafficLookup,
    norm: &Normalization,
    starts: &[(Cell, TimeSlot)],
    conditions: &[i64],
    seed: u64,
    device: Device,
) -> Rollouts {
    let mut rec = Recorder {
        policy,
        state: policy.start(conditions, device),
        city: env.city,
        traffic,
        norm,
        feats: vec![Vec::new(); starts.len()],
        actions: vec![Vec::new(); starts.len()],
        device,
    };
    let outcomes: Vec<Outcome> = env
        .run(&mut rec, starts, seed, false)
        .into_iter()
        .map(|e| e.outcome)
        .collect();
    let lens: Vec<usize> = rec.actions.iter().map(Vec::len).collect();
    let episodes = Episodes::new(
        policy.net.config.features,
        &rec.feats.concat(),
        &rec.actions.concat(),
        &lens,
        conditions.to_vec(),
        device,
    );
    Rollouts { episodes, outcomes }
}
