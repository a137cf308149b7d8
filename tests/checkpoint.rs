//! Checkpoint round trip and refusal of tampered or mismatched checkpoints (docs/design.md §5).
mod common;

use cac_core::testing::{assert_close, assert_not_close};
use cac_serve::checkpoint::{self, CheckpointError};
use cac_serve::features::Schema;
use cac_serve::policy::Policy;
use tch::{Device, Kind, Tensor};

#[test]
fn round_trip_gives_the_saved_network_s_outputs() {
    let dir = tempfile::tempdir().unwrap();
    let (path, _vs, net) = common::write_random_actor(dir.path(), "m", "v1", 7);
    // 16 rows take the host forward on CPU, 100 take libtorch's: both must give the saved network's outputs.
    for rows in [16, 100] {
        check_round_trip(dir.path(), &path, &net, rows);
    }
    assert_eq!(
        checkpoint::list_versions(&dir.path().join("m")).unwrap(),
        vec!["v1"]
    );
}

fn check_round_trip(
    dir: &std::path::Path,
    path: &std::path::Path,
    net: &cac_serve::nn::PolicyNet,
    rows: i64,
) {
    let x = Tensor::randn([rows, Schema::V1.len() as i64], (Kind::Float, Device::Cpu));
    let raw: Vec<f32> = Vec::try_from(&x.reshape([-1])).unwrap();
    let served = Policy::load(path, Device::Cpu)
        .unwrap()
        .distribution_raw(&raw, None);
    let via_latest = Policy::load(&dir.join("m"), Device::Cpu)
        .unwrap()
        .distribution_raw(&raw, None);
    // Bit-exact by promise: the same files through the same form on the same batch give the same numbers.
    assert_eq!(
        served, via_latest,
        "the version folder and the latest pointer load different weights"
    );
    // The server runs the network in an inference form and its head on the host: the saved
    // network's own distribution up to float rounding.
    let direct = tch::no_grad(|| net.forward(&x, false).softmax(-1, Kind::Float));
    let direct: Vec<f32> = Vec::try_from(&direct.reshape([-1])).unwrap();
    assert_close(
        &served,
        &direct,
        &format!("{rows} rows: served vs the saved network's distribution"),
    );
    for row in served.chunks(10) {
        assert!((row.iter().sum::<f32>() - 1.0).abs() < 1e-5);
    }
}

#[test]
fn tampered_weights_are_refused_with_a_clear_error() {
    let dir = tempfile::tempdir().unwrap();
    let (path, _, _) = common::write_random_actor(dir.path(), "m", "v1", 1);
    let file = path.join(checkpoint::ACTOR_FILE);
    let mut bytes = std::fs::read(&file).unwrap();
    let last = bytes.len() - 1;
    bytes[last] ^= 0x55;
    std::fs::write(&file, bytes).unwrap();
    let err = Policy::load(&path, Device::Cpu)
        .err()
        .expect("tampered checkpoint must be refused");
    assert!(matches!(err, CheckpointError::Tampered { .. }), "{err}");
    assert!(
        err.to_string()
            .contains("sha256 mismatch for actor.safetensors"),
        "{err}"
    );
}

#[test]
fn schema_mismatch_and_missing_pointer_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let (path, _, _) = common::write_random_actor(dir.path(), "m", "v1", 2);
    let mpath = path.join(checkpoint::MANIFEST);
    let text = std::fs::read_to_string(&mpath)
        .unwrap()
        .replace(&cac_serve::features::Schema::V1.hash(), &"0".repeat(64));
    std::fs::write(&mpath, text).unwrap();
    let err = Policy::load(&path, Device::Cpu).err().unwrap();
    assert!(
        matches!(err, CheckpointError::SchemaMismatch { .. }),
        "{err}"
    );
    assert!(
        err.to_string().contains("--features v2"),
        "says how to retrain: {err}"
    );
    // A v2 checkpoint loads as v2; one whose network claims another schema than its manifest is refused.
    let v2 = cac_serve::policy::write_initialised_for(
        &dir.path().join("m2"),
        "v2",
        common::tiny_city(),
        3,
        cac_serve::features::Schema::V2,
    )
    .unwrap();
    let policy = Policy::load(&v2, Device::Cpu).unwrap();
    assert_eq!(policy.schema(), cac_serve::features::Schema::V2);
    let mpath = v2.join(checkpoint::MANIFEST);
    let text = std::fs::read_to_string(&mpath)
        .unwrap()
        .replace("\"features\": \"v2\"", "\"features\": \"v1\"");
    std::fs::write(&mpath, text).unwrap();
    let err = Policy::load(&v2, Device::Cpu).err().unwrap();
    assert!(err.to_string().contains("reads V1 features"), "{err}");
    let err = Policy::load(dir.path(), Device::Cpu).err().unwrap();
    assert!(
        err.to_string()
            .contains("neither manifest.json nor a latest pointer"),
        "{err}"
    );
}

#[test]
fn versions_are_immutable_and_no_temporary_folder_remains() {
    let dir = tempfile::tempdir().unwrap();
    common::write_random_actor(dir.path(), "m", "v1", 3);
    let result = std::panic::catch_unwind(|| common::write_random_actor(dir.path(), "m", "v1", 4));
    assert!(result.is_err(), "rewriting an existing version must fail");
    let leftovers: Vec<_> = std::fs::read_dir(dir.path().join("m"))
        .unwrap()
        .filter_map(|e| e.ok())
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|n| n.starts_with(".tmp"))
        .collect();
    assert!(leftovers.is_empty(), "{leftovers:?}");
}

/// A history-conditioned (TrajGAIL) checkpoint: refused by the serving loader, and so by the server's admin
/// load, with an error that says why; loaded by the evaluator's HistoryPolicy, whose distributions follow
/// each episode's history.
#[tokio::test]
async fn history_conditioned_checkpoints_are_refused_for_serving() {
    use cac_serve::checkpoint::PolicyHead;
    use cac_serve::nn::{HistoryEncoder, NetConfig, PolicyNet};
    use cac_serve::policy::{HistoryPolicy, ACTOR_PATH};

    let dir = tempfile::tempdir().unwrap();
    let config = NetConfig::default();
    let vs = common::seeded(3, || {
        let vs = tch::nn::VarStore::new(Device::Cpu);
        let p = vs.root() / ACTOR_PATH;
        let _net = PolicyNet::new(&p, &config);
        let _history = HistoryEncoder::new(&(&p / "history"), config.hidden, 16);
        vs
    });
    let path = common::write_test_checkpoint(
        &dir.path().join("traj"),
        common::TestVersion {
            name: "traj",
            version: "v1",
            algorithm: "trajgail",
            policy_head: PolicyHead::HistorySoftmax { history_hidden: 16 },
            network: config,
            city: common::tiny_city(),
        },
        &vs,
    );
    let err = Policy::load(&path, Device::Cpu).err().unwrap();
    assert!(
        matches!(err, CheckpointError::HistoryConditioned { .. }),
        "{err}"
    );
    let err = cac_serve::serve::serving::models::load_checkpoint(path.clone(), 2, Device::Cpu)
        .await
        .err()
        .unwrap();
    assert!(
        err.to_string().contains("trajgail is history-conditioned"),
        "{err}"
    );
    let mut policy = HistoryPolicy::load(&path, Device::Cpu).unwrap();
    policy.start(2);
    let raw = vec![0.5f32; 2 * Schema::V1.len()];
    // Two rows of one libtorch batch: equal up to the rounding of the row they sit in.
    let first = policy.distribution_raw(&[0, 1], &raw, None);
    assert_close(&first[..10], &first[10..], "empty histories act alike");
    policy.took(&[0, 4]);
    let second = policy.distribution_raw(&[0, 1], &raw, None);
    assert_not_close(
        &second[..10],
        &second[10..],
        "different histories act differently",
    );
}

/// The child half of [`a_crash_at_any_point_of_a_write_leaves_latest_servable`]: writes version `v2` and is
/// killed inside the write by `CAC_FAULT_CRASH_AT`. Run on its own (no `CAC_CRASH_CHILD_DIR`), it does nothing.
#[test]
fn crash_child_writes_a_version() {
    let Some(dir) = std::env::var_os("CAC_CRASH_CHILD_DIR") else {
        return;
    };
    common::write_random_actor(std::path::Path::new(&dir), "m", "v2", 8);
}

/// A writer killed at each point of `write_version` (before the manifest, before the folder's rename, before
/// `latest` is renamed over): what `latest` names still loads and verifies, and the next write succeeds.
#[test]
fn a_crash_at_any_point_of_a_write_leaves_latest_servable() {
    let me = std::env::current_exe().unwrap();
    for (point, latest_after) in [
        ("weights-written", "v1"),
        ("manifest-written", "v1"),
        ("version-renamed", "v1"),
        ("latest-written", "v1"),
    ] {
        let dir = tempfile::tempdir().unwrap();
        common::write_random_actor(dir.path(), "m", "v1", 7);
        let out = std::process::Command::new(&me)
            .args(["--exact", "crash_child_writes_a_version", "--nocapture"])
            .env("CAC_CRASH_CHILD_DIR", dir.path())
            .env("CAC_FAULT_CRASH_AT", point)
            .output()
            .unwrap();
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(
            !out.status.success() && stderr.contains(&format!("CAC_FAULT_CRASH_AT={point}")),
            "{point}: the child did not die there: {:?}\n{stderr}",
            out.status
        );
        let model = dir.path().join("m");
        let served = checkpoint::resolve(&model).unwrap();
        assert_eq!(served, model.join(latest_after), "{point}");
        checkpoint::read_verified(&served).unwrap();
        Policy::load(&model, Device::Cpu).unwrap();
        // Leftover temporary folders are not versions, and do not block writing v2 again.
        let listed = checkpoint::list_versions(&model).unwrap();
        if point == "version-renamed" || point == "latest-written" {
            // v2 is complete on disk (renamed, synced) but was never made latest: an admin may load it.
            assert_eq!(listed, ["v1", "v2"], "{point}");
            checkpoint::read_verified(&model.join("v2")).unwrap();
        } else {
            assert_eq!(listed, ["v1"], "{point}");
            common::write_random_actor(dir.path(), "m", "v2", 8);
            assert_eq!(checkpoint::resolve(&model).unwrap(), model.join("v2"));
        }
    }
}
