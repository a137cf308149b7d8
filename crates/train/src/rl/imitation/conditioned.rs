//! What the three learners differ by: the conditioning of their networks (policy, value, discriminator).
//! Each network is the shared [`PolicyNet`] encoder whose last linear layer is shifted by a conditioning
//! vector: none (GAIL), a learned embedding of the expert driver (cGAIL's condition latent, a one-hot driver
//! id each network embeds), or a GRU summary of the trajectory so far (TrajGAIL's variable-length MDP).
use tch::{nn, nn::Module, Device, Kind, Tensor};

use super::episodes::Seq;
use crate::rl::algos::{renamed, NamedTensors};
use crate::rl::config::Algo;
use cac_core::nn::{HistoryEncoder, NetConfig, PolicyNet};

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Conditioning {
    State,
    Driver,
    History,
}

impl Conditioning {
    pub fn of(algo: Algo) -> Conditioning {
        match algo {
            Algo::Cgail => Conditioning::Driver,
            Algo::Trajgail => Conditioning::History,
            _ => Conditioning::State,
        }
    }

    pub fn describe(self) -> &'static str {
        match self {
            Conditioning::State => "state",
            Conditioning::Driver => "expert driver embedding",
            Conditioning::History => "GRU over the trajectory so far",
        }
    }
}

enum Condition {
    State,
    Driver(nn::Embedding),
    History(HistoryEncoder),
}

pub struct CondNet {
    pub net: PolicyNet,
    cond: Condition,
}

/// Per-episode conditioning while acting one step at a time.
pub struct StepState {
    condition: Tensor,
    /// GRU states `[1, episodes, hidden]` (history conditioning).
    h: Option<Tensor>,
}

impl CondNet {
    /// A network of `outputs` values under `p`; `conditions` is the number of expert drivers.
    pub fn new(
        p: &nn::Path,
        kind: Conditioning,
        net: &NetConfig,
        outputs: i64,
        conditions: i64,
        history_hidden: i64,
    ) -> CondNet {
        let cond = match kind {
            Conditioning::State => Condition::State,
            Conditioning::Driver => Condition::Driver(nn::embedding(
                p / "condition",
                conditions,
                net.hidden,
                Default::default(),
            )),
            Conditioning::History => Condition::History(HistoryEncoder::new(
                &(p / "history"),
                net.hidden,
                history_hidden,
            )),
        };
        CondNet {
            net: PolicyNet::with_outputs(p, net, outputs),
            cond,
        }
    }

    /// Outputs `[steps, outputs]` for every step of `s`.
    pub fn forward(&self, s: &Seq, grad: bool) -> Tensor {
        let shift = match &self.cond {
            Condition::State => None,
            Condition::Driver(e) => Some(e.forward(&s.condition)),
            Condition::History(h) => {
                let z = s.padded(&self.net.encode(&s.x, None, grad));
                let a = s.padded(&s.a.unsqueeze(1)).squeeze_dim(2);
                Some(s.unpadded(&h.shifts(&z, &a)))
            }
        };
        self.net.forward_shifted(&s.x, shift.as_ref(), grad)
    }

    /// Conditioning state for `conditions.len()` episodes about to start.
    pub fn start(&self, conditions: &[i64], device: Device) -> StepState {
        StepState {
            condition: Tensor::from_slice(conditions).to_device(device),
            h: match &self.cond {
                Condition::History(h) => Some(h.start(conditions.len() as i64).to_device(device)),
                _ => None,
            },
        }
    }

    /// Outputs for the current states `x` of episodes `ids`; [`CondNet::advance`] records the actions.
    pub fn step(&self, x: &Tensor, ids: &Tensor, st: &StepState) -> Tensor {
        let shift = match &self.cond {
            Condition::State => None,
            Condition::Driver(e) => Some(e.forward(&st.condition.index_select(0, ids))),
            Condition::History(h) => {
                Some(h.shift(&st.h.as_ref().expect("history").index_select(1, ids)))
            }
        };
        self.net.forward_shifted(x, shift.as_ref(), false)
    }

    /// Appends the actions `a` taken in states `x` to the histories of episodes `ids`.
    pub fn advance(&self, x: &Tensor, ids: &Tensor, a: &Tensor, st: &mut StepState) {
        if let (Condition::History(h), Some(hs)) = (&self.cond, st.h.as_mut()) {
            let z = self.net.encode(x, None, false);
            let next = h.advance(&hs.index_select(1, ids), &z, a);
            let _ = hs.index_copy_(1, ids, &next);
        }
    }

    /// The variables to serve from `vs`, in which this network lives under `path`, named `actor.*`. A
    /// driver-conditioned network is served on the mean expert embedding (the average of the experts it
    /// learned), folded into the bias it shifts, so that it loads as a plain [`PolicyNet`].
    pub fn served(&self, vs: &nn::VarStore, path: &str) -> NamedTensors {
        let mut vars = renamed(vs, path, cac_core::policy::ACTOR_PATH);
        if let Condition::Driver(e) = &self.cond {
            let shift = e.ws.mean_dim(0, false, Kind::Float).detach();
            vars.retain(|(k, _)| !k.starts_with("actor.condition."));
            let bias = format!("actor.{}", self.net.shift_bias());
            for (k, t) in vars.iter_mut() {
                if *k == bias {
                    *t = (&*t + &shift).detach();
                }
            }
        }
        vars
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use cac_core::nn::EncoderKind;

    #[test]
    fn a_served_driver_network_equals_the_mean_condition() {
        tch::manual_seed(2);
        for encoder in [EncoderKind::Conv, EncoderKind::Mlp] {
            let config = NetConfig {
                encoder,
                hidden: 16,
                ..Default::default()
            };
            let vs = nn::VarStore::new(Device::Cpu);
            let net = CondNet::new(
                &(vs.root() / "actor"),
                Conditioning::Driver,
                &config,
                10,
                5,
                8,
            );
            let x = Tensor::randn([7, 125], (Kind::Float, Device::Cpu));
            let Condition::Driver(e) = &net.cond else {
                unreachable!()
            };
            let mean = e.ws.mean_dim(0, true, Kind::Float).expand([7, 16], false);
            let conditioned = tch::no_grad(|| net.net.forward_shifted(&x, Some(&mean), false));
            let mut served_vs = nn::VarStore::new(Device::Cpu);
            let plain = PolicyNet::new(&(served_vs.root() / "actor"), &config);
            tch::no_grad(|| {
                for (name, t) in net.served(&vs, "actor") {
                    served_vs.variables()[&name].shallow_clone().copy_(&t);
                }
            });
            served_vs.freeze();
            assert_eq!(served_vs.variables().len(), net.served(&vs, "actor").len());
            let served = tch::no_grad(|| plain.forward(&x, false));
            let diff = (served - conditioned).abs().max().double_value(&[]);
            assert!(diff < 1e-5, "{encoder:?}: {diff}");
        }
    }
}
