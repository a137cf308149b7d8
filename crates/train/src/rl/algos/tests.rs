//! The conservative regulariser's effect on a batch where the data only ever takes one action.
use tch::{Device, Kind, Tensor};

use super::{build, Algorithm};
use crate::rl::buffer::Batch;
use crate::rl::config::{Algo, HyperParams};
use cac_core::nn::EncoderKind;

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
    let net = cac_core::nn::PolicyNet::new(&(vs.root() / "actor"), &hp.net());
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

/// Two copies of one CAC, one running each step's halves on two threads: after the same steps on the same
/// minibatches they hold the same networks (up to the rounding of kernels run with other thread counts), with
/// a fixed and with a learned temperature.
#[test]
fn a_split_step_computes_the_one_thread_step() {
    for auto_entropy in [false, true] {
        split_matches_unsplit(auto_entropy);
    }
}

fn split_matches_unsplit(auto_entropy: bool) {
    let hp = |split_step| HyperParams {
        threads: 2,
        split_step,
        auto_entropy,
        critic_lr: 1e-3,
        actor_lr: 1e-3,
        target_update_every: 5,
        ..Default::default()
    };
    assert!(hp(true).splits_step(Algo::Cac, Device::Cpu));
    let mut split = build(Algo::Cac, &hp(true), Device::Cpu);
    let mut single = build(Algo::Cac, &hp(false), Device::Cpu);
    // Start from the same weights whatever other tests do to libtorch's global generator meanwhile.
    for ((_, dst), (_, src)) in single.stores().into_iter().zip(split.stores()) {
        dst.copy(src).unwrap();
    }
    let before: Vec<Tensor> = split.served().iter().map(|(_, t)| t.copy()).collect();
    for step in 1..=12 {
        let mut b = batch();
        b.a = Tensor::full([32], (step % 10) as i64, (Kind::Int64, Device::Cpu));
        let (x, y) = (split.update(&b, step), single.update(&b, step));
        for (u, v) in x.into_vec().iter().zip(y.into_vec()) {
            let (u, v) = (u.double_value(&[]), v.double_value(&[]));
            assert!(
                (u - v).abs() <= 1e-4 * (1.0 + v.abs()),
                "step {step}: {u} vs {v}"
            );
        }
        for ((name, t), (_, t2)) in split.served().iter().zip(single.served()) {
            let diff = (t - &t2).abs().max().double_value(&[]);
            assert!(diff < 1e-5, "step {step}: {name} differs by {diff}");
        }
    }
    let moved: f64 = split
        .served()
        .iter()
        .zip(&before)
        .map(|((_, t), b)| (t - b).abs().max().double_value(&[]))
        .sum();
    assert!(moved > 1e-3, "the actor barely moved ({moved})");
}
