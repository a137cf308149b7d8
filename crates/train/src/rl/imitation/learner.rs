//! One imitation learner: policy, value and discriminator networks with their optimisers, and the
//! iteration (rollouts, discriminator steps, PPO epochs) the trainer loop calls as a step.
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use tch::{nn, Device, Kind, Reduction, Tensor};

use super::conditioned::{CondNet, Conditioning};
use super::episodes::{floats, Episodes, Seq};
use super::experts::Demonstrations;
use super::ppo;
use super::rollout;
use crate::dataset::Split;
use crate::dataset::{decode_state, Dataset};
use crate::rl::adam::Adam;
use crate::rl::algos::NamedTensors;
use crate::rl::config::HyperParams;
use crate::rl::learner::Learner;
use crate::rl::losses;
use crate::rl::trainer::RunSpec;
use crate::sim::data_env::{DataEnv, MAX_STEPS};
use crate::sim::eval_set::SplitGoals;
use crate::sim::metrics::Failure;
use cac_core::action::NUM_ACTIONS;
use cac_core::checkpoint::PolicyHead;
use cac_core::city::{Cell, TimeSlot};

pub struct Imitation<'a> {
    ds: &'a Dataset,
    demos: Demonstrations,
    expert: Episodes,
    /// First state of every demonstration: where rollouts start, with the demo's condition.
    starts: Vec<((Cell, TimeSlot), i64)>,
    kind: Conditioning,
    hp: HyperParams,
    seed: u64,
    device: Device,
    policy_vs: nn::VarStore,
    policy: CondNet,
    value_vs: nn::VarStore,
    value: CondNet,
    disc_vs: nn::VarStore,
    disc: CondNet,
    opt_policy: Adam,
    opt_value: Adam,
    opt_disc: Adam,
}

const NAMES: [&str; 6] = [
    "disc_loss",
    "policy_loss",
    "value_loss",
    "entropy",
    "reward",
    "rollout_seek_min",
];

impl<'a> Imitation<'a> {
    pub fn new(
        ds: &'a Dataset,
        demos: Demonstrations,
        spec: &RunSpec,
        device: Device,
    ) -> Imitation<'a> {
        let hp = spec.hp.clone();
        let kind = Conditioning::of(spec.algo);
        let conditions = demos.plates.len() as i64;
        let net = hp.net();
        let build = |vs: &nn::VarStore, path: &str, outputs: i64| {
            let p = vs.root() / path;
            CondNet::new(
                &p,
                kind,
                &net,
                outputs,
                conditions,
                hp.imitation.history_hidden,
            )
        };
        let policy_vs = nn::VarStore::new(device);
        let policy = build(&policy_vs, cac_core::policy::ACTOR_PATH, NUM_ACTIONS as i64);
        let value_vs = nn::VarStore::new(device);
        let value = build(&value_vs, "value", 1);
        let disc_vs = nn::VarStore::new(device);
        let disc = build(&disc_vs, "discriminator", NUM_ACTIONS as i64);
        let expert = demo_episodes(ds, &demos, device);
        let starts = demos
            .demos
            .iter()
            .map(|d| (decode_state(&ds.city, d.states[0]), d.condition))
            .collect();
        Imitation {
            opt_policy: Adam::new(&policy_vs, hp.imitation.ppo_lr, hp.common.adam_eps),
            opt_value: Adam::new(&value_vs, hp.imitation.ppo_lr, hp.common.adam_eps),
            opt_disc: Adam::new(&disc_vs, hp.imitation.disc_lr, hp.common.adam_eps),
            ds,
            demos,
            expert,
            starts,
            kind,
            hp,
            seed: spec.seed,
            device,
            policy_vs,
            policy,
            value_vs,
            value,
            disc_vs,
            disc,
        }
    }

    /// The discriminator's logit of each step's own action.
    fn disc_logits(&self, s: &Seq, grad: bool) -> Tensor {
        losses::q_of(&self.disc.forward(s, grad), &s.a)
    }

    /// Advantages and value targets of every rollout step, from the discriminator's rewards.
    fn advantages(&self, roll: &rollout::Rollouts, all: &Seq) -> (Tensor, Tensor, f64) {
        let (r, v) = tch::no_grad(|| {
            let r = ppo::reward(&self.disc_logits(all, false), self.hp.imitation.reward_clip);
            let v = self.value.forward(all, false).squeeze_dim(1);
            (r, v)
        });
        let mean_reward = r.mean(Kind::Float).double_value(&[]);
        let host = |t: Tensor| Vec::<f32>::try_from(t.to_device(Device::Cpu)).expect("floats");
        let (r, v) = (host(r), host(v));
        let (gamma, clip) = (
            self.hp.common.gamma as f32,
            self.hp.imitation.reward_clip as f32,
        );
        let (mut adv, mut ret) = (Vec::with_capacity(r.len()), Vec::with_capacity(r.len()));
        for (e, outcome) in roll.outcomes.iter().enumerate() {
            let (a, n) = (roll.episodes.episode_start(e), roll.episodes.episode_len(e));
            let (re, ve) = (&r[a..a + n], &v[a..a + n]);
            let after = match outcome.failure {
                // A pickup ends the episode as the experts' do.
                None => 0.0,
                // Ran out of steps: bootstrap from the last state's value.
                Some(Failure::Timeout) => ve[n - 1],
                // An absorbing state no expert reaches: the reward floor for every step left.
                Some(_) => {
                    let left = MAX_STEPS.saturating_sub(n) as i32;
                    -clip * (1.0 - gamma.powi(left)) / (1.0 - gamma).max(1e-6)
                }
            };
            let (ea, er) = ppo::gae(re, ve, after, gamma, self.hp.imitation.gae_lambda as f32);
            adv.extend(ea);
            ret.extend(er);
        }
        let adv = floats(&adv, self.device);
        let adv = (&adv - adv.mean(Kind::Float)) / (adv.std(false) + 1e-8);
        (adv, floats(&ret, self.device), mean_reward)
    }
}

/// The demonstrations as normalised episodes.
pub(super) fn demo_episodes(ds: &Dataset, demos: &Demonstrations, device: Device) -> Episodes {
    let states: Vec<u32> = demos
        .demos
        .iter()
        .flat_map(|d| d.states.iter().copied())
        .collect();
    let mut feats = crate::rl::from_dataset::feature_rows(ds, demos.schema, &states);
    for row in feats.chunks_mut(demos.schema.len()) {
        demos.normalization.apply(row);
    }
    let actions: Vec<i64> = demos
        .demos
        .iter()
        .flat_map(|d| d.actions.iter().copied())
        .collect();
    let lens: Vec<usize> = demos.demos.iter().map(|d| d.actions.len()).collect();
    let conditions = demos.demos.iter().map(|d| d.condition).collect();
    Episodes::new(demos.schema, &feats, &actions, &lens, conditions, device)
}

impl Learner for Imitation<'_> {
    fn stat_names(&self) -> &'static [&'static str] {
        &NAMES
    }

    fn step(&mut self, step: u64) -> Vec<Tensor> {
        let mut rng = ChaCha8Rng::seed_from_u64(self.seed);
        rng.set_stream(step);
        let n = self.hp.imitation.rollout_episodes;
        let picks: Vec<usize> = (0..n)
            .map(|_| rng.random_range(0..self.starts.len()))
            .collect();
        let starts: Vec<(Cell, TimeSlot)> = picks.iter().map(|&i| self.starts[i].0).collect();
        let conditions: Vec<i64> = picks.iter().map(|&i| self.starts[i].1).collect();
        let goals = SplitGoals::new(self.ds, Split::Train);
        let env = DataEnv {
            city: &self.ds.city,
            goals: &goals,
        };
        let roll = rollout::collect(
            &env,
            &self.policy,
            self.ds.profile(),
            &self.demos.normalization,
            &starts,
            &conditions,
            rng.random(),
            self.device,
        );
        let seek = roll.outcomes.iter().map(|o| o.seek_minutes).sum::<f64>() / n as f64;
        let all = roll.episodes.all();

        let mut disc_loss = Tensor::from(0.0f32);
        for _ in 0..self.hp.imitation.disc_steps {
            let ids: Vec<usize> = (0..n)
                .map(|_| rng.random_range(0..self.expert.len()))
                .collect();
            let expert = self.expert.batch(&ids);
            let loss = ppo::discriminator_loss(
                &self.disc_logits(&expert, true),
                &self.disc_logits(&all, true),
            );
            self.opt_disc.backward_step(&loss);
            disc_loss = loss.detach();
        }

        let (adv, ret, mean_reward) = self.advantages(&roll, &all);
        let old_logp = tch::no_grad(|| {
            losses::q_of(
                &self
                    .policy
                    .forward(&all, false)
                    .log_softmax(-1, Kind::Float),
                &all.a,
            )
        });
        let (mut policy_loss, mut value_loss) = (Tensor::from(0.0f32), Tensor::from(0.0f32));
        let mut entropies = Vec::new();
        let mut order: Vec<usize> = (0..roll.episodes.len()).collect();
        for _ in 0..self.hp.imitation.ppo_epochs {
            order.shuffle(&mut rng);
            for chunk in order.chunks(self.hp.imitation.ppo_batch) {
                let s = roll.episodes.batch(chunk);
                let logits = self.policy.forward(&s, true);
                let logp = losses::q_of(&logits.log_softmax(-1, Kind::Float), &s.a);
                let entropy = losses::entropy(&logits);
                let surrogate = ppo::clipped_surrogate(
                    &logp,
                    &old_logp.index_select(0, &s.idx),
                    &adv.index_select(0, &s.idx),
                    self.hp.imitation.ppo_clip,
                );
                let loss = &surrogate - self.hp.imitation.entropy_coef * &entropy;
                self.opt_policy.backward_step(&loss);
                let v = self.value.forward(&s, true).squeeze_dim(1);
                let vl = v.mse_loss(&ret.index_select(0, &s.idx), Reduction::Mean);
                self.opt_value
                    .backward_step(&(self.hp.imitation.value_coef * &vl));
                policy_loss = surrogate.detach();
                value_loss = vl.detach();
                entropies.push(entropy.detach());
            }
        }
        vec![
            disc_loss,
            policy_loss,
            value_loss,
            Tensor::stack(&entropies, 0).mean(Kind::Float),
            Tensor::from(mean_reward),
            Tensor::from(seek),
        ]
    }

    fn served(&self) -> NamedTensors {
        self.policy
            .served(&self.policy_vs, cac_core::policy::ACTOR_PATH)
    }

    fn policy_head(&self) -> PolicyHead {
        match self.kind {
            Conditioning::History => PolicyHead::HistorySoftmax {
                history_hidden: self.hp.imitation.history_hidden,
            },
            _ => PolicyHead::Softmax,
        }
    }

    fn stores(&mut self) -> Vec<(&'static str, &mut nn::VarStore)> {
        vec![
            ("policy", &mut self.policy_vs),
            ("value", &mut self.value_vs),
            ("discriminator", &mut self.disc_vs),
        ]
    }

    fn optimizers(&mut self) -> Vec<(&'static str, &mut Adam)> {
        vec![
            ("policy", &mut self.opt_policy),
            ("value", &mut self.opt_value),
            ("discriminator", &mut self.opt_disc),
        ]
    }

    fn samples(&self) -> i64 {
        self.expert.steps() as i64
    }

    fn notes(&self) -> serde_json::Value {
        serde_json::json!({
            "conditioning": self.kind.describe(),
            "serving_condition": match self.kind {
                Conditioning::Driver => "mean of the expert drivers' embeddings, folded into the served bias",
                Conditioning::History => "the episode's own trajectory (evaluator only; the server refuses it)",
                Conditioning::State => "none",
            },
            "experts": self.demos.plates,
            "expert_earnings_per_hour": self.demos.earnings_per_hour,
            "demonstrations": self.demos.demos.len(),
            "expert_steps": self.demos.steps(),
            "normalization": "fitted on the demonstrations' states",
        })
    }
}
