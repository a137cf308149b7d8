//! On a tiny synthetic world: the discriminator tells the experts from a uniform random policy, and each
//! learner, trained through `cac-train fit` for a few iterations, seeks faster than that random policy on
//! the DataEnv.
use std::path::{Path, PathBuf};
use std::sync::{Mutex, OnceLock};

use tch::{nn, Device, Kind};

use super::conditioned::{CondNet, Conditioning};
use super::{ppo, rollout, select_experts};
use crate::dataset::Split;
use crate::dataset::{decode_state, Dataset};
use crate::rl::adam::Adam;
use crate::rl::config::{Algo, HyperArgs, HyperParams};
use crate::rl::fit::{run as fit, FitArgs};
use crate::rl::losses;
use crate::sim::data_env::DataEnv;
use crate::sim::eval::evaluate;
use crate::sim::eval_set::SplitGoals;
use cac_core::nn::EncoderKind;

/// libtorch's generator is process-wide: these tests take turns.
static TORCH: Mutex<()> = Mutex::new(());

/// A tiny city's synthetic month, prepared once for all tests (kept in a temporary folder).
fn world() -> &'static (tempfile::TempDir, PathBuf) {
    static WORLD: OnceLock<(tempfile::TempDir, PathBuf)> = OnceLock::new();
    WORLD.get_or_init(|| {
        let dir = tempfile::tempdir().unwrap();
        let data = crate::sim::testing::tiny_data_set(dir.path(), 4, 30, 2, 1);
        (dir, data)
    })
}

fn small_net(mut hp: HyperParams) -> HyperParams {
    hp.common.encoder = EncoderKind::Mlp;
    hp.common.hidden = 32;
    hp.imitation.history_hidden = 16;
    hp.runtime.threads = 1;
    hp.imitation.experts = 10;
    hp
}

#[test]
fn discriminator_separates_experts_from_a_random_policy() {
    let _turn = TORCH.lock().unwrap_or_else(|e| e.into_inner());
    tch::manual_seed(1);
    let ds = Dataset::load(&world().1).unwrap();
    let demos = select_experts(&ds, 10, cac_core::features::Schema::V1).unwrap();
    let hp = small_net(HyperParams::default());
    let expert = super::learner::demo_episodes(&ds, &demos, Device::Cpu);
    // A policy with all-zero weights has uniform logits: the uniform random policy.
    let uniform_vs = nn::VarStore::new(Device::Cpu);
    let uniform = CondNet::new(
        &uniform_vs.root(),
        Conditioning::State,
        &hp.net(),
        10,
        1,
        16,
    );
    tch::no_grad(|| {
        for mut v in uniform_vs.trainable_variables() {
            let _ = v.zero_();
        }
    });
    let goals = SplitGoals::new(&ds, Split::Train);
    let env = DataEnv {
        city: &ds.city,
        goals: &goals,
    };
    let starts: Vec<_> = demos
        .demos
        .iter()
        .take(200)
        .map(|d| decode_state(&ds.city, d.states[0]))
        .collect();
    let random = rollout::collect(
        &env,
        &uniform,
        ds.profile(),
        &demos.normalization,
        &starts,
        &vec![0; starts.len()],
        3,
        Device::Cpu,
    )
    .episodes;
    let vs = nn::VarStore::new(Device::Cpu);
    let disc = CondNet::new(&vs.root(), Conditioning::State, &hp.net(), 10, 1, 16);
    let mut opt = Adam::new(&vs, 3e-3, 1e-8);
    let (e, r) = (expert.all(), random.all());
    let logit = |s: &super::episodes::Seq, grad| losses::q_of(&disc.forward(s, grad), &s.a);
    for _ in 0..150 {
        opt.backward_step(&ppo::discriminator_loss(&logit(&e, true), &logit(&r, true)));
    }
    let mean_d = |s| {
        tch::no_grad(|| {
            logit(s, false)
                .sigmoid()
                .mean(Kind::Float)
                .double_value(&[])
        })
    };
    let (de, dr) = (mean_d(&e), mean_d(&r));
    assert!(
        de > 0.8 && dr < 0.2,
        "mean D: experts {de:.3}, random {dr:.3}"
    );
}

fn fit_args(algo: Algo, data: &Path, out: &Path, steps: u64, rollouts: usize) -> FitArgs {
    let hp = small_net(HyperParams::default());
    FitArgs {
        data: data.to_path_buf(),
        algo,
        seed: 3,
        out: out.to_path_buf(),
        name: None,
        resume: false,
        config: None,
        device: "cpu".into(),
        no_progress: true,
        hyper: HyperArgs {
            steps: Some(steps),
            save_every: Some(0),
            log_every: Some(5),
            rollout_episodes: Some(rollouts),
            ppo_batch: Some(16),
            ppo_lr: Some(1e-3),
            disc_lr: Some(1e-3),
            encoder: Some(hp.common.encoder),
            hidden: Some(hp.common.hidden),
            history_hidden: Some(hp.imitation.history_hidden),
            threads: Some(1),
            experts: Some(hp.imitation.experts),
            ..Default::default()
        },
    }
}

fn train(algo: Algo, data: &Path, out: &Path) {
    fit(fit_args(algo, data, out, 25, 64)).unwrap();
}

#[test]
fn resuming_equals_uninterrupted_training() {
    let _turn = TORCH.lock().unwrap_or_else(|e| e.into_inner());
    let data = &world().1;
    let dir = tempfile::tempdir().unwrap();
    let run = |name: &str, steps: u64, resume: bool| {
        let mut args = fit_args(Algo::Cgail, data, &dir.path().join(name), steps, 16);
        args.resume = resume;
        args.hyper.save_every = Some(2);
        fit(args).unwrap();
    };
    run("straight", 4, false);
    run("resumed", 2, false);
    run("resumed", 4, true);
    for file in [
        "actor.safetensors",
        "policy.safetensors",
        "value.safetensors",
        "discriminator.safetensors",
        "optim.safetensors",
    ] {
        let read =
            |name: &str| std::fs::read(dir.path().join(name).join("step-00000004").join(file));
        // Bit-exact by promise: resuming on the same machine reproduces the uninterrupted run's bytes.
        assert!(
            read("straight").unwrap() == read("resumed").unwrap(),
            "{file} differs between uninterrupted and resumed training"
        );
    }
}

#[test]
fn each_learner_beats_the_uniform_random_policy() {
    let _turn = TORCH.lock().unwrap_or_else(|e| e.into_inner());
    let data = &world().1;
    let dir = tempfile::tempdir().unwrap();
    let algos = [Algo::Gail, Algo::Cgail, Algo::Trajgail];
    let models: Vec<PathBuf> = algos.iter().map(|a| dir.path().join(a.name())).collect();
    for (algo, out) in algos.iter().zip(&models) {
        train(*algo, data, out);
    }
    let ds = Dataset::load(data).unwrap();
    // Scored on the days they learned from: this tests the learners, not how far they generalise.
    let (_, rows) = evaluate(
        &ds,
        &models,
        Split::Train,
        2,
        300,
        (
            crate::sim::chance::PickupModel::Profile,
            crate::sim::chance::DEFAULT_DEMAND_SCALE,
        ),
        true,
    )
    .unwrap();
    let seek = |name: &str| {
        rows.iter()
            .find(|r| r.name == name)
            .map(|r| r.metrics.mean.avg_seek_minutes)
            .unwrap()
    };
    let random = seek("Random");
    let learned: Vec<(&str, f64)> = ["GAIL", "cGAIL", "TrajGAIL"]
        .iter()
        .map(|n| (*n, seek(n)))
        .collect();
    eprintln!("DataEnv seek minutes: random {random:.1}, {learned:?}");
    for (name, minutes) in &learned {
        assert!(
            *minutes < random * 0.8,
            "{name} seeks {minutes:.1} min, random {random:.1} min ({learned:?})"
        );
    }
    // The history-conditioned TrajGAIL is evaluated with its history but refused by the serving loader.
    let err = cac_core::policy::Policy::load(&models[2], Device::Cpu)
        .err()
        .unwrap();
    assert!(
        matches!(
            err,
            cac_core::checkpoint::CheckpointError::HistoryConditioned { .. }
        ),
        "{err}"
    );
    assert!(err.to_string().contains("history-conditioned"), "{err}");
    // GAIL and cGAIL (its condition folded in) load as plain served policies.
    for m in &models[..2] {
        cac_core::policy::Policy::load(m, Device::Cpu).unwrap();
    }
}
