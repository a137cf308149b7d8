//! A loaded, validated policy: the one place that turns feature rows into action distributions, shared by the
//! evaluator and the server so that what is served is exactly what was evaluated.
use std::collections::HashMap;
use std::path::Path;
use std::sync::Arc;

use tch::{nn, Device, Tensor};

use crate::checkpoint::{self, CheckpointError, Manifest, PolicyHead, VerifiedFiles, ACTOR_FILE};
use crate::features::{Normalization, Schema};
use crate::nn::{FoldedNet, HistoryEncoder, HostNet, PolicyNet};

mod heads;

pub use heads::non_finite_rows;

/// Variable-store path of the actor (or, for Q-value policies, the Q network that is served).
pub const ACTOR_PATH: &str = "actor";

/// Largest batch the host forward takes on CPU. libtorch's per-op dispatch (~30 us a pass) dominates small
/// batches; from about 32-64 rows its kernels win (BENCHMARKS.md, `serve_path`).
const HOST_BATCH_MAX: usize = 32;

/// Which forward pass of the actor serves a batch. The forms themselves are chosen once, when the policy
/// loads: libtorch's folded form always, and on CPU the host form too when it matches libtorch on a probe
/// batch. [`Policy::form_for`] is then the one rule that picks between them by batch size.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ActorForm {
    /// The actor on plain slices (`nn::HostNet`): no per-op dispatch, for small CPU batches.
    Host,
    /// libtorch with the normalisation folded into the weights (`nn::FoldedNet`): large batches, any device.
    Folded,
}

pub struct Policy {
    pub manifest: Manifest,
    /// The loaded actor in its inference form (the same outputs, a fraction of the per-call cost).
    net: FoldedNet,
    /// On CPU, the same actor on plain slices for batches up to [`HOST_BATCH_MAX`].
    host: Option<Arc<HostPolicy>>,
    device: Device,
}

/// A policy's host form (CPU only): the actor on plain slices, normalisation and head, and no libtorch
/// state, so it is `Sync` and any thread may run it (the server runs small requests on their own worker).
pub struct HostPolicy {
    net: HostNet,
    normalization: Normalization,
    greedy: bool,
}

impl HostPolicy {
    /// Whether a batch of `rows` runs faster here than through libtorch.
    pub fn serves(&self, rows: usize) -> bool {
        rows <= HOST_BATCH_MAX
    }

    /// As [`Policy::distribution_raw`].
    pub fn distribution_raw(&self, raw: &[f32], mask: Option<&[bool]>) -> Vec<f32> {
        let mut out = self.net.forward(&normalised(raw, &self.normalization));
        heads::distributions(&mut out, mask, self.greedy);
        out
    }
}

impl std::fmt::Debug for HostPolicy {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("HostPolicy")
            .field("greedy", &self.greedy)
            .finish_non_exhaustive()
    }
}

impl Policy {
    /// Loads a version folder (or a model folder's `latest`): manifest, sha256 of every file, schema hash,
    /// tensor names and shapes, and a finite forward pass on a sanity batch. A history-conditioned
    /// checkpoint (TrajGAIL) is refused: it cannot answer a request that carries no trajectory.
    pub fn load(path: &Path, device: Device) -> Result<Policy, CheckpointError> {
        let (dir, manifest, files) = read_dir(path)?;
        if let PolicyHead::HistorySoftmax { .. } = manifest.policy_head {
            return Err(CheckpointError::HistoryConditioned {
                path: dir.display().to_string(),
                algorithm: manifest.algorithm,
            });
        }
        let mut vs = nn::VarStore::new(device);
        let net = PolicyNet::new(&(vs.root() / ACTOR_PATH), &manifest.network);
        load_weights(&dir, &files, &mut vs)?;
        let mut policy = Policy {
            manifest,
            net: FoldedNet::new(&net),
            host: None,
            device,
        };
        let probe = probe_rows(policy.schema(), 4);
        let want = policy.distribution_raw(&probe, None);
        sane(&dir, &want)?;
        if device == Device::Cpu {
            let host = policy.host_policy_of(&net);
            policy.adopt_host_form(host, &probe, &want, &dir);
        }
        Ok(policy)
    }

    /// `net` in the host form, with this policy's normalisation and head.
    fn host_policy_of(&self, net: &PolicyNet) -> HostPolicy {
        HostPolicy {
            net: HostNet::new(net),
            normalization: self.manifest.normalization.clone(),
            greedy: self.manifest.policy_head == PolicyHead::Greedy,
        }
    }

    /// Serves small batches through `host` if it gives libtorch's distribution (`want`) on the probe batch.
    /// A disagreement would be a bug in the host forward, not in the checkpoint: it is logged, and libtorch
    /// keeps serving every batch.
    fn adopt_host_form(
        &mut self,
        host: HostPolicy,
        probe: &[f32],
        want: &[f32],
        dir: &Path,
    ) -> bool {
        let got = host.distribution_raw(probe, None);
        if let Some((i, g, w)) = first_apart(&got, want, 1e-4) {
            tracing::warn!(path = %dir.display(), i, got = g, want = w,
                "host forward disagrees with libtorch on the probe batch; serving through libtorch");
            return false;
        }
        self.host = Some(Arc::new(host));
        true
    }

    pub fn version(&self) -> String {
        self.manifest.label()
    }

    pub fn device(&self) -> Device {
        self.device
    }

    /// The form that serves a batch of `rows`: the host form when there is one and it serves that size.
    pub fn form_for(&self, rows: usize) -> ActorForm {
        match &self.host {
            Some(host) if host.serves(rows) => ActorForm::Host,
            _ => ActorForm::Folded,
        }
    }

    /// The host form, on CPU (shared: the inference thread keeps using it too).
    pub fn host_form(&self) -> Option<Arc<HostPolicy>> {
        self.host.clone()
    }

    /// The feature schema of the rows this policy reads.
    pub fn schema(&self) -> Schema {
        self.manifest.network.features
    }

    /// Distributions for `n` raw (un-normalised) feature rows (`n *` [`Schema::len`] floats of
    /// [`Policy::schema`]), with an optional `n * 10` mask of allowed actions; returns `n * 10` probabilities.
    pub fn distribution_raw(&self, raw: &[f32], mask: Option<&[bool]>) -> Vec<f32> {
        let len = self.schema().len();
        assert_eq!(raw.len() % len, 0, "feature rows must be {len} floats each");
        match (self.form_for(raw.len() / len), &self.host) {
            (ActorForm::Host, Some(host)) => host.distribution_raw(raw, mask),
            _ => {
                // `FoldedNet::forward` runs without gradients itself.
                let x = inputs(raw, &self.manifest.normalization, self.device);
                let mut out = to_host(&self.net.forward(&x));
                let greedy = self.manifest.policy_head == PolicyHead::Greedy;
                heads::distributions(&mut out, mask, greedy);
                out
            }
        }
    }
}

/// Raw feature rows normalised on the host: per element the same f32 subtraction and division as the
/// training buffer's tensor ops, without two libtorch calls.
fn normalised(raw: &[f32], norm: &Normalization) -> Vec<f32> {
    let mut x = raw.to_vec();
    x.chunks_exact_mut(norm.mean.len())
        .for_each(|row| norm.apply(row));
    x
}

/// Normalised inputs `[n, len]` of raw feature rows (`len` values each, as the normalisation has), on `device`.
fn inputs(raw: &[f32], norm: &Normalization, device: Device) -> Tensor {
    let len = norm.mean.len() as i64;
    let n = raw.len() as i64 / len;
    let x = Tensor::from_slice(&normalised(raw, norm)).view([n, len]);
    match device {
        Device::Cpu => x,
        device => x.to_device(device),
    }
}

/// `n` deterministic rows of varied raw features for the load-time checks (zeros would leave the
/// convolutions' weights untested).
fn probe_rows(schema: Schema, n: usize) -> Vec<f32> {
    (0..n * schema.len())
        .map(|i| ((i * 7919) % 23) as f32 / 11.0 - 1.0)
        .collect()
}

/// The first index where `a` and `b` differ by more than `tol`, with both values.
fn first_apart(a: &[f32], b: &[f32], tol: f32) -> Option<(usize, f32, f32)> {
    a.iter()
        .zip(b)
        .enumerate()
        .find(|(_, (x, y))| (*x - *y).abs() > tol)
        .map(|(i, (x, y))| (i, *x, *y))
}

fn read_dir(path: &Path) -> Result<(std::path::PathBuf, Manifest, VerifiedFiles), CheckpointError> {
    let dir = checkpoint::resolve(path)?;
    let (manifest, files) = checkpoint::read_verified_files(&dir)?;
    Ok((dir, manifest, files))
}

/// The f32 tensors of a safetensors file's bytes.
fn parse_safetensors(bytes: &[u8]) -> Result<HashMap<String, Tensor>, String> {
    let st = safetensors::SafeTensors::deserialize(bytes).map_err(|e| e.to_string())?;
    st.tensors()
        .into_iter()
        .map(|(name, view)| {
            if view.dtype() != safetensors::Dtype::F32 {
                return Err(format!("tensor {name} is {:?}, not F32", view.dtype()));
            }
            let shape: Vec<i64> = view.shape().iter().map(|&d| d as i64).collect();
            Ok((
                name,
                Tensor::from_data_size(view.data(), &shape, tch::Kind::Float),
            ))
        })
        .collect()
}

/// Loads `actor.safetensors` (its verified bytes, never the file again) into `vs`, whose variables must
/// match its tensors exactly in names and shapes.
fn load_weights(
    dir: &Path,
    files: &VerifiedFiles,
    vs: &mut nn::VarStore,
) -> Result<(), CheckpointError> {
    let weights_err = |reason: String| CheckpointError::Weights {
        path: dir.display().to_string(),
        reason,
    };
    let bytes = files
        .get(ACTOR_FILE)
        .ok_or_else(|| weights_err(format!("the manifest lists no {ACTOR_FILE}")))?;
    let stored = parse_safetensors(bytes).map_err(weights_err)?;
    // VarStore::load copies with broadcasting, so a wrongly shaped tensor could slip through: check first.
    let vars = vs.variables();
    for (name, var) in &vars {
        let t = stored
            .get(name)
            .ok_or_else(|| weights_err(format!("tensor {name} missing")))?;
        if t.size() != var.size() {
            return Err(weights_err(format!(
                "tensor {name} has shape {:?}, the network needs {:?}",
                t.size(),
                var.size()
            )));
        }
    }
    if let Some(extra) = stored.keys().find(|k| !vars.contains_key(*k)) {
        return Err(weights_err(format!("unexpected tensor {extra}")));
    }
    tch::no_grad(|| {
        for (name, var) in &vars {
            let mut var = var.shallow_clone();
            var.copy_(&stored[name]);
        }
    });
    vs.freeze();
    Ok(())
}

fn sane(dir: &Path, probe: &[f32]) -> Result<(), CheckpointError> {
    if probe.iter().any(|v| !v.is_finite()) {
        return Err(CheckpointError::Weights {
            path: dir.display().to_string(),
            reason: "sanity forward pass produced non-finite values".into(),
        });
    }
    Ok(())
}

fn to_host(p: &Tensor) -> Vec<f32> {
    // Each conversion is a libtorch call even when it has nothing to do: skip those.
    let p = if p.device() == Device::Cpu {
        p.shallow_clone()
    } else {
        p.to_device(Device::Cpu)
    };
    Vec::<f32>::try_from(&p.reshape([-1])).expect("float tensor converts")
}

/// A history-conditioned checkpoint (TrajGAIL) for the evaluator: it keeps each episode's GRU state, fed
/// with the states it was shown and the actions it was told were taken.
pub struct HistoryPolicy {
    pub manifest: Manifest,
    net: PolicyNet,
    history: HistoryEncoder,
    _vs: nn::VarStore,
    device: Device,
    /// GRU states `[1, episodes, hidden]`.
    h: Tensor,
    /// The last call's episodes and state encodings, for [`HistoryPolicy::took`].
    pending: Option<(Tensor, Tensor)>,
}

impl HistoryPolicy {
    pub fn load(path: &Path, device: Device) -> Result<HistoryPolicy, CheckpointError> {
        let (dir, manifest, files) = read_dir(path)?;
        let PolicyHead::HistorySoftmax { history_hidden } = manifest.policy_head else {
            return Err(CheckpointError::Invalid(format!(
                "{}: not a history-conditioned checkpoint; load it with Policy::load",
                dir.display()
            )));
        };
        let mut vs = nn::VarStore::new(device);
        let p = vs.root() / ACTOR_PATH;
        let net = PolicyNet::new(&p, &manifest.network);
        let history =
            HistoryEncoder::new(&(&p / "history"), manifest.network.hidden, history_hidden);
        load_weights(&dir, &files, &mut vs)?;
        let mut policy = HistoryPolicy {
            h: history.start(0),
            device,
            manifest,
            net,
            history,
            _vs: vs,
            pending: None,
        };
        policy.start(4);
        let rows = vec![0.0; 4 * policy.manifest.network.features.len()];
        let probe = policy.distribution_raw(&[0, 1, 2, 3], &rows, None);
        sane(&dir, &probe)?;
        Ok(policy)
    }

    pub fn version(&self) -> String {
        self.manifest.label()
    }

    /// Forgets every trajectory and starts `episodes` empty ones.
    pub fn start(&mut self, episodes: usize) {
        self.h = self.history.start(episodes as i64);
        self.pending = None;
    }

    /// Distributions for the current states of `episodes` (raw feature rows, optional mask), as
    /// [`Policy::distribution_raw`]; then [`HistoryPolicy::took`] must report the actions taken.
    pub fn distribution_raw(
        &mut self,
        episodes: &[usize],
        raw: &[f32],
        mask: Option<&[bool]>,
    ) -> Vec<f32> {
        let mut out = tch::no_grad(|| {
            let x = inputs(raw, &self.manifest.normalization, self.device);
            let ids = Tensor::from_slice(&episodes.iter().map(|&i| i as i64).collect::<Vec<_>>())
                .to_device(x.device());
            let shift = self.history.shift(&self.h.index_select(1, &ids));
            let out = self.net.forward_shifted(&x, Some(&shift), false);
            self.pending = Some((ids, self.net.encode(&x, None, false)));
            to_host(&out)
        });
        heads::distributions(&mut out, mask, false);
        out
    }

    /// Appends the actions taken in the states of the last [`HistoryPolicy::distribution_raw`] call.
    pub fn took(&mut self, actions: &[usize]) {
        let (ids, z) = self
            .pending
            .take()
            .expect("took() follows distribution_raw()");
        let a = Tensor::from_slice(&actions.iter().map(|&a| a as i64).collect::<Vec<_>>())
            .to_device(z.device());
        tch::no_grad(|| {
            let h = self.history.advance(&self.h.index_select(1, &ids), &z, &a);
            let _ = self.h.index_copy_(1, &ids, &h);
        });
    }
}

/// What a new checkpoint version says about itself (the rest of the manifest is filled in here).
pub struct NewVersion<'a> {
    pub name: &'a str,
    pub version: &'a str,
    pub algorithm: &'a str,
    pub policy_head: PolicyHead,
    pub network: crate::nn::NetConfig,
    pub normalization: crate::features::Normalization,
    pub city: crate::city::City,
    pub training: serde_json::Value,
    pub dataset_hash: Option<String>,
    pub evaluation: Option<serde_json::Value>,
}

/// Writes the served network (tensors named `actor.*`) plus any extra named tensor groups (critics, targets,
/// optimiser state for resuming), one safetensors file each, as one checkpoint version under `model_dir`.
pub fn write_checkpoint(
    model_dir: &Path,
    meta: NewVersion<'_>,
    served: &[(String, Tensor)],
    extra: &[(String, Vec<(String, Tensor)>)],
) -> Result<std::path::PathBuf, CheckpointError> {
    let mut manifest = Manifest {
        format_version: checkpoint::FORMAT_VERSION,
        name: meta.name.to_string(),
        version: meta.version.to_string(),
        algorithm: meta.algorithm.to_string(),
        created_at: chrono::Utc::now(),
        feature_schema: meta.network.features.manifest(),
        normalization: meta.normalization,
        network: meta.network,
        policy_head: meta.policy_head,
        actions: crate::action::Action::names(),
        training: meta.training,
        dataset_hash: meta.dataset_hash,
        evaluation: meta.evaluation,
        files: Default::default(),
        city: meta.city,
    };
    if served.is_empty()
        || served
            .iter()
            .any(|(k, _)| !k.starts_with(&format!("{ACTOR_PATH}.")))
    {
        return Err(CheckpointError::Invalid(format!(
            "served tensors must be named {ACTOR_PATH}.*"
        )));
    }
    checkpoint::write_version(model_dir, &mut manifest, |dir| {
        save_named(served, &dir.join(ACTOR_FILE))?;
        let mut names = vec![ACTOR_FILE.to_string()];
        for (file, tensors) in extra {
            save_named(tensors, &dir.join(file))?;
            names.push(file.clone());
        }
        Ok(names)
    })
}

/// Named tensors of a variable store, for [`write_checkpoint`].
pub fn named(vs: &nn::VarStore) -> Vec<(String, Tensor)> {
    let mut v: Vec<(String, Tensor)> = vs.variables().into_iter().collect();
    v.sort_by(|a, b| a.0.cmp(&b.0));
    v
}

fn save_named(tensors: &[(String, Tensor)], path: &Path) -> Result<(), String> {
    let cpu: Vec<(&str, Tensor)> = tensors
        .iter()
        .map(|(k, t)| (k.as_str(), t.to_device(Device::Cpu)))
        .collect();
    Tensor::write_safetensors(&cpu, path).map_err(|e| e.to_string())
}

/// Writes a randomly initialised actor (algorithm `init`): a checkpoint to wire up and smoke-test a server
/// before any training, never a policy to serve vehicles with.
pub fn write_initialised(
    model_dir: &Path,
    version: &str,
    city: crate::city::City,
    seed: i64,
) -> Result<std::path::PathBuf, CheckpointError> {
    write_initialised_for(model_dir, version, city, seed, Schema::V1)
}

/// [`write_initialised`] for a network that reads `features`.
pub fn write_initialised_for(
    model_dir: &Path,
    version: &str,
    city: crate::city::City,
    seed: i64,
    features: Schema,
) -> Result<std::path::PathBuf, CheckpointError> {
    tch::manual_seed(seed);
    let vs = nn::VarStore::new(Device::Cpu);
    let network = crate::nn::NetConfig {
        features,
        ..Default::default()
    };
    let _net = PolicyNet::new(&(vs.root() / ACTOR_PATH), &network);
    let name = model_dir
        .file_name()
        .and_then(|n| n.to_str())
        .unwrap_or("model")
        .to_string();
    write_checkpoint(
        model_dir,
        NewVersion {
            name: &name,
            version,
            algorithm: "init",
            policy_head: PolicyHead::Softmax,
            network,
            normalization: crate::features::Normalization::identity(features),
            city,
            training: serde_json::json!({ "note": "random initialisation, not trained", "seed": seed }),
            dataset_hash: None,
            evaluation: None,
        },
        &named(&vs),
        &[],
    )
}

/// The most likely action (the first of equals): the greedy move a vehicle is told when it does not ask for a
/// draw.
pub fn argmax(probs: &[f32]) -> usize {
    let mut best = 0;
    for (i, &p) in probs.iter().enumerate() {
        if p > probs[best] {
            best = i;
        }
    }
    best
}

/// The uniform in [0, 1) that a draw asked for with `seed` uses (the server's `seed` field): one rule, so
/// that a simulation that hands a server its seeds can make the same draws in process.
pub fn seeded_uniform(seed: u64) -> f32 {
    use rand::{Rng, SeedableRng};
    rand_chacha::ChaCha8Rng::seed_from_u64(seed).random::<f32>()
}

/// Inverse-CDF draw from a distribution with a uniform `u` in [0, 1); never picks a zero-probability action.
pub fn sample_index(probs: &[f32], u: f32) -> usize {
    let total: f32 = probs.iter().sum();
    let mut acc = 0.0;
    let mut last = 0;
    for (i, &p) in probs.iter().enumerate() {
        if p > 0.0 {
            acc += p / total;
            last = i;
            if u < acc {
                return i;
            }
        }
    }
    last
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_network_is_built_from_the_verified_bytes_not_the_file_read_again() {
        let dir = tempfile::tempdir().unwrap();
        let city = crate::city::fixtures::tiny_city();
        let path = write_initialised(&dir.path().join("m"), "v1", city.clone(), 3).unwrap();
        let other = write_initialised(&dir.path().join("o"), "v1", city, 4).unwrap();
        let probe = probe_rows(Schema::V1, 3);
        let want = Policy::load(&path, Device::Cpu)
            .unwrap()
            .distribution_raw(&probe, None);
        let (vdir, manifest, files) = read_dir(&path).unwrap();
        // The weights are swapped on disk after they were verified.
        std::fs::copy(other.join(ACTOR_FILE), path.join(ACTOR_FILE)).unwrap();
        let mut vs = nn::VarStore::new(Device::Cpu);
        let net = PolicyNet::new(&(vs.root() / ACTOR_PATH), &manifest.network);
        load_weights(&vdir, &files, &mut vs).unwrap();
        let policy = Policy {
            manifest,
            net: FoldedNet::new(&net),
            host: None,
            device: Device::Cpu,
        };
        // (`want` came through the host form: equal up to float rounding.)
        let got = policy.distribution_raw(&probe, None);
        assert_eq!(first_apart(&got, &want, 1e-5), None, "{got:?} vs {want:?}");
        // Loading afresh sees the swapped file and refuses it.
        let Err(err) = Policy::load(&path, Device::Cpu) else {
            panic!("a swapped weight file was accepted");
        };
        assert!(matches!(err, CheckpointError::Tampered { .. }), "{err}");
    }

    #[test]
    fn a_host_form_that_disagrees_with_libtorch_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        let city = crate::city::fixtures::tiny_city();
        let path = write_initialised(&dir.path().join("m"), "v1", city, 3).unwrap();
        let mut policy = Policy::load(&path, Device::Cpu).unwrap();
        assert!(
            policy.host_form().is_some(),
            "a CPU policy serves small batches on the host"
        );
        policy.host = None;
        let probe = probe_rows(Schema::V1, 4);
        let want = policy.distribution_raw(&probe, None);
        // The host form of another network: what a bug in the host forward would look like.
        tch::manual_seed(4);
        let vs = nn::VarStore::new(Device::Cpu);
        let other = PolicyNet::new(&(vs.root() / ACTOR_PATH), &policy.manifest.network);
        let wrong = policy.host_policy_of(&other);
        assert!(!policy.adopt_host_form(wrong, &probe, &want, &path));
        assert!(policy.host_form().is_none());
        // Bit-exact by promise: the same batch through the same (libtorch) form gives the same numbers.
        assert_eq!(
            policy.distribution_raw(&probe, None),
            want,
            "libtorch keeps serving"
        );
    }

    #[test]
    fn sampling_respects_zero_mass() {
        let p = [0.0, 0.5, 0.0, 0.5];
        assert_eq!(sample_index(&p, 0.0), 1);
        assert_eq!(sample_index(&p, 0.49), 1);
        assert_eq!(sample_index(&p, 0.51), 3);
        assert_eq!(sample_index(&p, 0.9999999), 3);
    }
}
