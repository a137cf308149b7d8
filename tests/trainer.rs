//! The offline trainer on tiny hand-made problems: the regulariser's effect, learning a known best path,
//! and exact resume.
mod common;

use cac_serve::action::Action;
use cac_serve::city::{Cell, City, TimeSlot};
use cac_serve::features::{Normalization, Schema, Traffic, TrafficLookup};
use cac_serve::nn::EncoderKind;
use cac_serve::policy::Policy;
use cac_serve::rl::buffer::{OfflineBuffer, TransitionRows};
use cac_serve::rl::config::{Algo, HyperParams};
use cac_serve::rl::trainer::{train, RunSpec};
use tch::Device;

struct NoTraffic;
impl TrafficLookup for NoTraffic {
    fn traffic(&self, _: Cell, _: TimeSlot) -> Option<Traffic> {
        None
    }
}

const T: TimeSlot = TimeSlot { slot: 100, day: 2 };
const ALPHA: f32 = 0.8;
const FARE: f32 = 20.0;

/// A corridor world on the tiny city's row 3 (8 cells, all accessible): the passenger waits at col 6.
/// Every action is tried from every cell, so the data covers the whole MDP; the best path is to go east
/// (or west from col 7) and pick up at col 6.
fn corridor() -> (City, Vec<f32>, TransitionRows) {
    let city = common::tiny_city();
    let cols = city.cols as i64;
    let mut feats = vec![0f32; cols as usize * Schema::V1.len()];
    for c in 0..cols {
        Schema::V1.build_raw(
            &city,
            &NoTraffic,
            Cell {
                row: 3,
                col: c as u32,
            },
            T,
            &mut feats[c as usize * Schema::V1.len()..(c as usize + 1) * Schema::V1.len()],
        );
    }
    let mut rows = TransitionRows::default();
    for c in 0..cols {
        for a in [Action::E, Action::W, Action::Stay, Action::Pickup] {
            let (next, r, done) = match a {
                Action::Pickup if c == 6 => (c, (2.0 - ALPHA) * FARE, true),
                Action::E if c + 1 < cols => (c + 1, -ALPHA, false),
                Action::W if c > 0 => (c - 1, -ALPHA, false),
                _ => (c, -ALPHA, false),
            };
            rows.push(c, a.index() as i64, r, next, done);
        }
    }
    (city, feats, rows)
}

fn quick_params(steps: u64, save_every: u64) -> HyperParams {
    let mut hp = HyperParams::default();
    hp.runtime.steps = steps;
    hp.offline.batch = 32;
    hp.offline.critic_lr = 3e-3;
    hp.offline.actor_lr = 1e-3;
    hp.common.gamma = 0.9;
    hp.offline.zeta = 0.5;
    hp.offline.target_update_every = 50;
    hp.common.encoder = EncoderKind::Mlp;
    hp.common.hidden = 64;
    hp.runtime.save_every = save_every;
    hp.runtime.log_every = 50;
    hp.runtime.threads = 1;
    hp
}

/// libtorch's generator (network initialisation) is process-wide: runs in parallel test threads would
/// interleave their draws, so training runs take turns.
static TORCH_RNG: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn run(algo: Algo, hp: HyperParams, out: &std::path::Path, resume: bool) -> std::path::PathBuf {
    let _turn = TORCH_RNG.lock().unwrap_or_else(|e| e.into_inner());
    let (city, feats, rows) = corridor();
    let norm = Normalization::fit(Schema::V1, feats.chunks(Schema::V1.len()));
    let buffer = OfflineBuffer::new(Schema::V1, &feats, &norm, &rows, Device::Cpu).unwrap();
    let spec = RunSpec {
        algo,
        hp,
        seed: 5,
        out: out.to_path_buf(),
        name: None,
        resume,
        city,
        normalization: norm,
        dataset_hash: None,
        progress: false,
    };
    train(&buffer, &spec).unwrap().final_dir
}

fn best_actions(model: &std::path::Path) -> Vec<Action> {
    let (_, feats, _) = corridor();
    let policy = Policy::load(model, Device::Cpu).unwrap();
    let probs = policy.distribution_raw(&feats, None);
    probs
        .chunks(10)
        .map(|p| {
            let best = (0..10).max_by(|&a, &b| p[a].total_cmp(&p[b])).unwrap();
            Action::from_index(best).unwrap()
        })
        .collect()
}

#[test]
fn cac_cql_and_sac_learn_the_best_path() {
    let dir = tempfile::tempdir().unwrap();
    for algo in [Algo::Cac, Algo::Cql, Algo::Sac] {
        let model = run(
            algo,
            quick_params(1500, 0),
            &dir.path().join(algo.name()),
            false,
        );
        // The manifest records the device the learner ran on (this test's buffer is on the CPU), not the
        // device the machine could offer.
        let policy = Policy::load(&model, Device::Cpu).unwrap();
        assert_eq!(policy.manifest.training["device"], "cpu");
        let acts = best_actions(&model);
        let want: Vec<Action> = (0..8)
            .map(|c| {
                if c < 6 {
                    Action::E
                } else if c == 6 {
                    Action::Pickup
                } else {
                    Action::W
                }
            })
            .collect();
        assert_eq!(acts, want, "{} did not learn the corridor", algo.name());
    }
}

#[test]
fn resuming_equals_uninterrupted_training() {
    let dir = tempfile::tempdir().unwrap();
    let straight = run(
        Algo::Cac,
        quick_params(80, 40),
        &dir.path().join("a"),
        false,
    );
    run(
        Algo::Cac,
        quick_params(40, 40),
        &dir.path().join("b"),
        false,
    );
    let resumed = run(Algo::Cac, quick_params(80, 40), &dir.path().join("b"), true);
    for file in [
        "actor.safetensors",
        "critics.safetensors",
        "targets.safetensors",
        "optim.safetensors",
    ] {
        let a = std::fs::read(straight.join(file)).unwrap();
        let b = std::fs::read(resumed.join(file)).unwrap();
        // Bit-exact by promise: resuming on the same machine reproduces the uninterrupted run's bytes.
        assert!(
            a == b,
            "{file} differs between uninterrupted and resumed training"
        );
    }
    // Step for step: the logged losses agree on every row (all but the timing column).
    let curve = |d: &str| -> Vec<String> {
        let text = std::fs::read_to_string(dir.path().join(d).join("training.csv")).unwrap();
        text.lines()
            .map(|l| l.rsplit_once(',').unwrap().0.to_string())
            .collect()
    };
    let (a, b) = (curve("a"), curve("b"));
    assert_eq!(a.len(), 3, "header, step 50 and the final step: {a:?}");
    // Bit-exact by promise: the same losses, printed alike (as above, resuming repeats the run exactly).
    assert!(a.iter().all(|row| b.contains(row)), "{a:?} vs {b:?}");
    assert!(
        b.iter()
            .all(|row| a.contains(row) || row.starts_with("40,")),
        "{b:?}"
    );
}
