//! The conservative regulariser's effect on a batch where the data only ever takes one action.
use tch::{Device, Kind, Tensor};

use super::{build, Algorithm};
use crate::nn::EncoderKind;
use crate::rl::buffer::Batch;
use crate::rl::config::{Algo, HyperParams};

fn batch() -> Batch {
    tch::manual_seed(3);
    let s = Tensor::randn([32, 5, 5, 5], (Kind::Float, Device::Cpu));
    Batch {
        s2: s.shallow_clone(),
        s,
        a: Tensor::full([32], 2, (Kind::Int64, Device::Cpu)),
        r: Tensor::full([32], 1.0, (Kind::Float, Device::Cpu)),
        done: Tensor::ones([32], (Kind::Float, Device::Cpu)),
    }
}

/// Mean Q of the actions absent from the data minus the data action's, after `steps` updates.
fn absent_minus_data(algo: Algo, beta: f64) -> f64 {
    tch::manual_seed(0);
    let hp = HyperParams {
        beta,
        critic_lr: 1e-3,
        encoder: EncoderKind::Mlp,
        threads: 1,
        ..Default::default()
    };
    let mut a: Box<dyn Algorithm> = build(algo, &hp, Device::Cpu);
    let b = batch();
    for step in 1..=200 {
        a.update(&b, step);
    }
    let served = a.served();
    // Evaluate the Q network (CQL serves it) on the batch.
    let vs = tch::nn::VarStore::new(Device::Cpu);
    let net = crate::nn::PolicyNet::new(&(vs.root() / "actor"), &hp.net());
    let mut vs = vs;
    for (name, t) in served {
        tch::no_grad(|| vs.variables()[&name].shallow_clone().copy_(&t));
    }
    vs.freeze();
    let q = tch::no_grad(|| net.forward(&b.s, false));
    let data = q.select(1, 2).mean(Kind::Float).double_value(&[]);
    let total = q
        .sum_dim_intlist(1, false, Kind::Float)
        .mean(Kind::Float)
        .double_value(&[]);
    (total - data) / 9.0 - data
}

#[test]
fn regulariser_lowers_q_of_actions_absent_from_the_data() {
    let plain = absent_minus_data(Algo::Cql, 0.0);
    let conservative = absent_minus_data(Algo::Cql, 1.0);
    assert!(
        conservative < plain - 0.1,
        "absent-action Q gap: beta=1 {conservative:.3}, beta=0 {plain:.3}"
    );
    assert!(
        conservative < 0.0,
        "absent actions should sit below the data action: {conservative:.3}"
    );
}
