//! Training hyper-parameters. Each is a command-line flag and may come from a JSON config file; the effective
//! set is saved in the checkpoint manifest. Defaults are the authors' run where the paper is silent.
use serde::{Deserialize, Serialize};

use cac_core::nn::EncoderKind;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum Algo {
    /// Conservative Actor-Critic: discrete SAC with twin critics plus the CQL regulariser.
    Cac,
    /// Discrete CQL: double DQN with the conservative regulariser; greedy policy.
    Cql,
    /// Discrete SAC: CAC without the regulariser.
    Sac,
    /// Behaviour cloning of the data's actions.
    Bc,
    /// GAIL: a policy trained by PPO on DataEnv rollouts against a discriminator of expert (state, action).
    Gail,
    /// cGAIL: GAIL with one condition embedding per expert driver, shared networks conditioned on it.
    Cgail,
    /// TrajGAIL: GAIL whose policy and discriminator see the trajectory so far (a GRU over it).
    Trajgail,
}

impl Algo {
    pub fn name(self) -> &'static str {
        match self {
            Algo::Cac => "cac",
            Algo::Cql => "cql",
            Algo::Sac => "sac",
            Algo::Bc => "bc",
            Algo::Gail => "gail",
            Algo::Cgail => "cgail",
            Algo::Trajgail => "trajgail",
        }
    }

    /// The adversarial imitation learners, which learn from the experts' demonstrations by interacting
    /// with the DataEnv instead of from the offline buffer.
    pub fn is_imitation(self) -> bool {
        self.offline().is_none()
    }

    /// The offline algorithm this is, if it learns from the static buffer.
    pub fn offline(self) -> Option<OfflineAlgo> {
        match self {
            Algo::Cac => Some(OfflineAlgo::Cac),
            Algo::Cql => Some(OfflineAlgo::Cql),
            Algo::Sac => Some(OfflineAlgo::Sac),
            Algo::Bc => Some(OfflineAlgo::Bc),
            Algo::Gail | Algo::Cgail | Algo::Trajgail => None,
        }
    }
}

/// The algorithms that learn from the static buffer (what `rl::algos::build` builds, so it has no case to
/// refuse).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum OfflineAlgo {
    Cac,
    Cql,
    Sac,
    Bc,
}

/// Declares the hyper-parameters once, in their groups: a struct per group (serde, with defaults), the
/// grouped [`HyperParams`] (flat in JSON: config files and manifests name each parameter alone, and an unknown
/// name is refused), and the flat clap flags (all optional, so that an unset flag falls back to the config
/// file and then to the default).
macro_rules! hyper_params {
    ($($(#[doc = $gdoc:literal])* $group:ident : $gty:ident {
        $($(#[doc = $doc:literal])* $name:ident : $ty:ty = $default:expr;)*
    })*) => {
        $(
            $(#[doc = $gdoc])*
            #[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
            #[serde(default)]
            pub struct $gty { $($(#[doc = $doc])* pub $name: $ty,)* }

            impl Default for $gty {
                fn default() -> Self { $gty { $($name: $default,)* } }
            }
        )*

        /// Every hyper-parameter, in its group.
        #[derive(Debug, Clone, Default, PartialEq, Serialize)]
        pub struct HyperParams { $($(#[doc = $gdoc])* #[serde(flatten)] pub $group: $gty,)* }

        impl HyperParams {
            /// Every parameter's (flat) name.
            pub const NAMES: &'static [&'static str] = &[$($(stringify!($name),)*)*];
        }

        impl<'de> Deserialize<'de> for HyperParams {
            fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
                use serde::de::Error;
                let map = serde_json::Map::<String, serde_json::Value>::deserialize(d)?;
                if let Some(k) = map.keys().find(|k| !Self::NAMES.contains(&k.as_str())) {
                    return Err(D::Error::unknown_field(k, Self::NAMES));
                }
                let all = serde_json::Value::Object(map);
                Ok(HyperParams { $($group: $gty::deserialize(&all).map_err(D::Error::custom)?,)* })
            }
        }

        #[derive(Debug, Clone, Default, clap::Args)]
        pub struct HyperArgs { $($($(#[doc = $doc])* #[arg(long)] pub $name: Option<$ty>,)*)* }

        impl HyperArgs {
            /// Flags over `base` (a config file's values or the defaults).
            pub fn over(&self, mut base: HyperParams) -> HyperParams {
                $($(if let Some(v) = self.$name.clone() { base.$group.$name = v; })*)*
                base
            }
        }
    };
}

hyper_params! {
    /// What every learner shares: the network and the discount.
    common: CommonParams {
        /// Network encoder.
        encoder: EncoderKind = EncoderKind::Conv;
        /// Width of the encoder's last layer.
        hidden: i64 = 64;
        /// Feature schema of the networks' input (`cac_core::features::Schema`: v2 adds known cells and
        /// coarse demand around the vehicle).
        features: cac_core::features::Schema = cac_core::features::Schema::V1;
        /// Discount factor.
        gamma: f64 = 0.99;
        /// Adam epsilon.
        adam_eps: f64 = 1e-4;
    }
    /// The offline learners (CAC, SAC, CQL, BC): minibatches, learning rates, temperature, regulariser, targets.
    offline: OfflineParams {
        /// Transitions per minibatch.
        batch: i64 = 64;
        /// Critic (and CQL Q-network) learning rate.
        critic_lr: f64 = 6.25e-5;
        /// Actor (and BC) learning rate.
        actor_lr: f64 = 1e-4;
        /// Entropy temperature zeta (initial value when auto-tuned). The authors' 1.0 makes the entropy bonus
        /// (up to zeta * ln 10 = 2.3 per step) outweigh the step penalty alpha = 0.8, so the soft-optimal policy
        /// wanders instead of picking up; 0.1 keeps the bonus below the penalty.
        zeta: f64 = 0.1;
        /// Tune zeta toward a target entropy instead of keeping it fixed.
        auto_entropy: bool = false;
        /// Target entropy as a fraction of the uniform policy's entropy ln(10), when auto-tuned.
        target_entropy_ratio: f64 = 0.5;
        /// Learning rate of the temperature, when auto-tuned.
        temperature_lr: f64 = 3e-4;
        /// Weight beta of the conservative regulariser (CAC, CQL).
        beta: f64 = 0.1;
        /// Hard target copy every this many steps.
        target_update_every: u64 = 8000;
        /// Polyak averaging factor per step instead of hard copies (0 = hard copies).
        polyak_tau: f64 = 0.0;
        /// Add each logged seeking state's PICKUP outcome (fare in a goal state, a STAY elsewhere) to the buffer
        /// (value-based algorithms; BC always imitates the logged actions only).
        pickup_outcomes: bool = true;
        /// PICKUP outcomes from the train profile's pickup model (`sim::chance`: a chance per state, smoothed,
        /// unseen weekdays borrowed from their kind) as expected backups, at every logged seeking state,
        /// instead of the goal table's sure fare in any state that once had a pickup.
        pickup_chance: bool = false;
        /// With `pickup_chance`: every logged step, not only PICKUP, ends with a passenger met in its cell with
        /// the model's chance (the product's hail rule, as the mixed world scores).
        hail: bool = false;
        /// With `pickup_chance`: the fare a PICKUP outcome pays in a state is the train days' mean fare there
        /// shrunk toward the mean fare of all pickups, as if this many pickups at that mean had been seen there
        /// too (0 = the state's own mean). A state seen once with a long trip otherwise promises that fare
        /// every week, and a critic trained long enough drives to it; a large value pays one fare everywhere,
        /// so that the value is the time to a passenger, which the mixed world scores.
        fare_prior: f64 = 0.0;
        /// The pickup model's demand scale (`sim::chance`, the profile model only).
        demand_scale: f64 = 1.0;
        /// With `pickup_chance`: which pickup model (`sim::chance`): the profile's pickups per day, or the
        /// hazard vacant drivers met on the train days' seeks.
        pickup_model: crate::sim::chance::PickupModel = crate::sim::chance::PickupModel::Profile;
        /// With `pickup_chance`: every distinct logged seeking state also gets each move (and STAY) that no
        /// human took there, with the MDP's known next state and the model's outcome.
        model_moves: bool = false;
        /// With `pickup_chance`: a logged step's chance is its own day's hazard in its (cell, slot): the
        /// pickups there that day over the vacant vehicles there then (the supply a live schema sees), not
        /// the train days' mean, so that a critic can learn what competition costs.
        daily_hazard: bool = false;
        /// With a live feature schema (v3): this share of the train transitions, state and next state, is
        /// built as if the feed were down (every live window unknown), so that the policy also learns what to
        /// do when a server's feed stops.
        live_dropout: f64 = 0.0;
    }
    /// The imitation learners (GAIL, cGAIL, TrajGAIL): experts, rollouts, PPO and the discriminator.
    imitation: ImitationParams {
        /// Imitation learners (gail, cgail, trajgail; one `step` is one iteration of rollouts, discriminator
        /// and PPO epochs): the demonstrations are the train-split trajectories of this many top earners
        /// (earnings per hour), as in the paper's setting.
        experts: usize = 50;
        /// Imitation: DataEnv episodes per iteration, started from expert trajectories' first states.
        rollout_episodes: usize = 256;
        /// Imitation: PPO epochs over each iteration's rollouts.
        ppo_epochs: u64 = 4;
        /// Imitation: episodes per PPO minibatch.
        ppo_batch: usize = 64;
        /// Imitation: PPO's clip range of the probability ratio.
        ppo_clip: f64 = 0.2;
        /// Imitation: learning rate of the policy and the value network.
        ppo_lr: f64 = 3e-4;
        /// Imitation: lambda of the generalised advantage estimate.
        gae_lambda: f64 = 0.95;
        /// Imitation: weight of the value loss.
        value_coef: f64 = 0.5;
        /// Imitation: weight of the entropy bonus.
        entropy_coef: f64 = 0.01;
        /// Imitation: discriminator learning rate.
        disc_lr: f64 = 3e-4;
        /// Imitation: discriminator steps per iteration (each on all rollout steps against as many expert
        /// episodes).
        disc_steps: u64 = 1;
        /// Imitation: floor of the per-step reward log D; a move into an inaccessible cell also charges the floor
        /// for each step left (the experts never reach that absorbing state).
        reward_clip: f64 = 5.0;
        /// TrajGAIL: width of the GRU over the trajectory so far.
        history_hidden: i64 = 64;
    }
    /// How a run goes, whatever it learns: its length, its checkpoints and logs, its threads.
    runtime: RuntimeParams {
        /// Gradient steps (offline algorithms) or iterations (imitation learners).
        steps: u64 = 90_000;
        /// Write a checkpoint every this many steps (0 = only the final one).
        save_every: u64 = 10_000;
        /// Log losses to the CSV every this many steps.
        log_every: u64 = 100;
        /// CPU threads of a training step (libtorch's intra-op threads, or see `split_step`).
        threads: i32 = 2;
        /// CAC and SAC on the CPU with `threads >= 2`: run the critics' half and the actor's half of each step on
        /// two threads at once, with `threads / 2` intra-op threads each. The small kernels of these networks
        /// scale poorly within an op, so this is faster; the arithmetic is the same.
        split_step: bool = true;
    }
}

impl HyperParams {
    pub fn validate(&self) -> Result<(), String> {
        let checks = [
            (self.runtime.steps > 0, "steps must be positive"),
            (self.offline.batch > 0, "batch must be positive"),
            (
                self.offline.critic_lr > 0.0
                    && self.offline.actor_lr > 0.0
                    && self.offline.temperature_lr > 0.0,
                "learning rates must be positive",
            ),
            (self.common.adam_eps > 0.0, "adam_eps must be positive"),
            (
                (0.0..=1.0).contains(&self.common.gamma),
                "gamma must lie in [0, 1]",
            ),
            (self.offline.zeta > 0.0, "zeta must be positive"),
            (self.offline.beta >= 0.0, "beta must be non-negative"),
            (
                (0.0..1.0).contains(&self.offline.target_entropy_ratio),
                "target_entropy_ratio must lie in [0, 1)",
            ),
            (
                self.offline.target_update_every > 0,
                "target_update_every must be positive",
            ),
            (
                (0.0..=1.0).contains(&self.offline.polyak_tau),
                "polyak_tau must lie in [0, 1]",
            ),
            (
                (1..=cac_core::nn::MAX_HIDDEN).contains(&self.common.hidden),
                "hidden must lie in 1..=4096 (what a checkpoint may hold)",
            ),
            (self.runtime.log_every > 0, "log_every must be positive"),
            (self.runtime.threads > 0, "threads must be positive"),
            (
                self.imitation.experts > 0
                    && self.imitation.rollout_episodes > 0
                    && self.imitation.ppo_batch > 0,
                "experts, rollout_episodes and ppo_batch must be positive",
            ),
            (
                self.imitation.ppo_lr > 0.0 && self.imitation.disc_lr > 0.0,
                "imitation learning rates must be positive",
            ),
            (
                self.imitation.ppo_clip > 0.0 && (0.0..=1.0).contains(&self.imitation.gae_lambda),
                "ppo_clip must be positive and gae_lambda lie in [0, 1]",
            ),
            (
                self.imitation.reward_clip > 0.0 && self.imitation.history_hidden > 0,
                "reward_clip and history_hidden must be positive",
            ),
        ];
        match checks.iter().find(|(ok, _)| !ok) {
            Some((_, msg)) => Err(msg.to_string()),
            None => Ok(()),
        }
    }

    /// Whether an actor-critic step on `device` runs its two halves on two threads (see `split_step`).
    pub fn splits_step(&self, algo: Algo, device: tch::Device) -> bool {
        self.runtime.split_step
            && self.runtime.threads >= 2
            && device == tch::Device::Cpu
            && matches!(algo, Algo::Cac | Algo::Sac)
    }

    /// libtorch's intra-op thread count for training `algo` on `device`.
    pub fn intra_op_threads(&self, algo: Algo, device: tch::Device) -> i32 {
        if self.splits_step(algo, device) {
            self.runtime.threads / 2
        } else {
            self.runtime.threads
        }
    }

    pub fn net(&self) -> cac_core::nn::NetConfig {
        cac_core::nn::NetConfig {
            encoder: self.common.encoder,
            hidden: self.common.hidden,
            leaky_slope: 0.2,
            features: self.common.features,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn flags_override_file_which_overrides_defaults() {
        let file: HyperParams = serde_json::from_str(r#"{"batch": 256, "gamma": 0.9}"#).unwrap();
        let args = HyperArgs {
            gamma: Some(0.5),
            ..Default::default()
        };
        let p = args.over(file);
        assert_eq!(
            (p.offline.batch, p.common.gamma, p.offline.critic_lr),
            (256, 0.5, 6.25e-5)
        );
        assert!(serde_json::from_str::<HyperParams>(r#"{"bogus": 1}"#).is_err());
        let mut bad = HyperParams::default();
        bad.common.gamma = 2.0;
        assert!(bad.validate().is_err());
    }

    #[test]
    fn json_is_flat_and_round_trips() {
        let mut hp = HyperParams::default();
        hp.imitation.experts = 7;
        let v = serde_json::to_value(&hp).unwrap();
        assert_eq!(v["experts"], 7);
        assert_eq!(v.as_object().unwrap().len(), HyperParams::NAMES.len());
        assert_eq!(serde_json::from_value::<HyperParams>(v).unwrap(), hp);
    }
}
