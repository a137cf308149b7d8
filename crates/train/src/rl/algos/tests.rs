//! The conservative regulariser's effect on a batch where the data only ever takes one action.
use tch::{Device, Kind, Tensor};

use super::{ActorCritic, DiscreteCql};
use crate::rl::buffer::{Batch, Minibatches, OfflineBuffer, TransitionRows};
use crate::rl::config::{Algo, HyperParams};
use crate::rl::learner::Learner;
use cac_core::features::{Normalization, Schema};
use cac_core::nn::EncoderKind;

/// A one-transition buffer: these tests feed their own batches to `update`, a learner needs some data.
fn data() -> Minibatches {
    let schema = Schema::V1;
    let features = vec![0.5f32; 2 * schema.len()];
    let norm = Normalization::fit(schema, features.chunks(schema.len()));
    let mut rows = TransitionRows::default();
    rows.push(0, 2, 1.0, 1, true);
    OfflineBuffer::new(schema, &features, &norm, &rows, Device::Cpu)
        .unwrap()
        .minibatches(32, 1)
}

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

/// CQL's mean Q of the actions absent from the data minus the data action's, after 200 updates.
fn absent_minus_data(beta: f64) -> f64 {
    tch::manual_seed(0);
    let mut hp = HyperParams::default();
    hp.offline.beta = beta;
    hp.offline.critic_lr = 1e-3;
    hp.common.encoder = EncoderKind::Mlp;
    hp.runtime.threads = 1;
    let mut a = DiscreteCql::new(&hp, data());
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
    let plain = absent_minus_data(0.0);
    let conservative = absent_minus_data(1.0);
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
    let hp = |split_step| {
        let mut hp = HyperParams::default();
        hp.runtime.threads = 2;
        hp.runtime.split_step = split_step;
        hp.offline.auto_entropy = auto_entropy;
        hp.offline.critic_lr = 1e-3;
        hp.offline.actor_lr = 1e-3;
        hp.offline.target_update_every = 5;
        hp
    };
    assert!(hp(true).splits_step(Algo::Cac, Device::Cpu));
    let mut split = ActorCritic::new(&hp(true), Algo::Cac, data());
    let mut single = ActorCritic::new(&hp(false), Algo::Cac, data());
    // Start from the same weights whatever other tests do to libtorch's global generator meanwhile.
    for ((_, dst), (_, src)) in single.stores().into_iter().zip(split.stores()) {
        dst.copy(src).unwrap();
    }
    let before: Vec<Tensor> = split.served().iter().map(|(_, t)| t.copy()).collect();
    for step in 1..=12 {
        let mut b = batch();
        b.a = Tensor::full([32], (step % 10) as i64, (Kind::Int64, Device::Cpu));
        let (x, y) = (split.update(&b, step), single.update(&b, step));
        for (u, v) in x.iter().zip(y) {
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
