//! What the three learners differ by: the conditioning of their networks (policy, value, discriminator).
//! Each network is the shared [`PolicyNet`] encoder whose last linear layer is shifted by a conditioning
//! vector: none (GAIL), a learned embedding of the expert driver (cGAIL's condition latent, a one-hot driver
//! id each network embeds), or a GRU summary of the trajectory so far (TrajGAIL's variable-length MDP).
use tch::{nn, nn::Module, Device, Kind, Tensor};

use super::episodes::Seq;
use crate::nn::{HistoryEncoder, NetConfig, PolicyNet};
use crate::rl::config::Algo;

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

    /// The served constant shift of a driver-conditioned network: the mean expert embedding, so the
    /// served policy acts as the average of the experts it learned.
    pub fn mean_condition(&self) -> Option<Tensor> {
        match &self.cond {
            Condition::Driver(e) => Some(e.ws.mean_dim(0, false, Kind::Float).detach()),
            _ => None,
        }
    }
}
