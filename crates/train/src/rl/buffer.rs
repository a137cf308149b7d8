//! The static offline buffer, resident on the training device: one normalised feature row per distinct state
//! and the transitions as index tensors into it. A minibatch is a gather by index — no per-step host copies.
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use tch::{Device, Kind, Tensor};

use cac_core::features::{Normalization, Schema, SIDE};

/// Transitions as host vectors, with states already mapped to rows of a feature table.
#[derive(Debug, Clone, Default)]
pub struct TransitionRows {
    pub state: Vec<i64>,
    pub action: Vec<i64>,
    pub reward: Vec<f32>,
    pub next_state: Vec<i64>,
    pub done: Vec<f32>,
}

impl TransitionRows {
    pub fn len(&self) -> usize {
        self.state.len()
    }
    pub fn is_empty(&self) -> bool {
        self.state.is_empty()
    }
    pub fn push(&mut self, s: i64, a: i64, r: f32, s2: i64, done: bool) {
        self.state.push(s);
        self.action.push(a);
        self.reward.push(r);
        self.next_state.push(s2);
        self.done.push(if done { 1.0 } else { 0.0 });
    }
    /// A transition as its expected backup: the mean reward and the chance `end` that the episode ends
    /// (`r + gamma (1 - end) v(s')` is then the expected Bellman target).
    pub fn push_expected(&mut self, s: i64, a: i64, r: f32, s2: i64, end: f32) {
        self.state.push(s);
        self.action.push(a);
        self.reward.push(r);
        self.next_state.push(s2);
        self.done.push(end.clamp(0.0, 1.0));
    }
}

/// One minibatch: states `[B, 5, 5, 5]` (channels-last), actions `[B]`, rewards, next states, done flags.
pub struct Batch {
    pub s: Tensor,
    pub a: Tensor,
    pub r: Tensor,
    pub s2: Tensor,
    pub done: Tensor,
}

/// An offline learner's data: step `k`'s minibatch is [`OfflineBuffer::sample`]`(batch, seed, k)`.
pub struct Minibatches {
    buffer: OfflineBuffer,
    batch: i64,
    seed: u64,
}

impl Minibatches {
    pub fn sample(&self, step: u64) -> Batch {
        self.buffer.sample(self.batch, self.seed, step)
    }

    /// Transitions in the buffer.
    pub fn transitions(&self) -> i64 {
        self.buffer.len
    }

    pub fn device(&self) -> Device {
        self.buffer.device
    }
}

pub struct OfflineBuffer {
    features: Tensor,
    state: Tensor,
    action: Tensor,
    reward: Tensor,
    next_state: Tensor,
    done: Tensor,
    len: i64,
    pub device: Device,
}

impl OfflineBuffer {
    /// `raw_features` holds one un-normalised row of `schema` per table row; `norm` is applied once here.
    pub fn new(
        schema: Schema,
        raw_features: &[f32],
        norm: &Normalization,
        rows: &TransitionRows,
        device: Device,
    ) -> Result<OfflineBuffer, String> {
        let len = schema.len();
        if raw_features.is_empty() || raw_features.len() % len != 0 {
            return Err(format!(
                "feature table must be a non-empty multiple of {len} floats"
            ));
        }
        norm.validate(schema)?;
        if rows.is_empty() {
            return Err("no transitions to train on".into());
        }
        let n_rows = (raw_features.len() / len) as i64;
        if let Some(bad) = rows
            .state
            .iter()
            .chain(&rows.next_state)
            .find(|&&i| i < 0 || i >= n_rows)
        {
            return Err(format!(
                "transition references feature row {bad}, table has {n_rows}"
            ));
        }
        if let Some(bad) = rows.action.iter().find(|&&a| !(0..10).contains(&a)) {
            return Err(format!("action {bad} outside 0..10"));
        }
        let len = len as i64;
        let mean = Tensor::from_slice(&norm.mean).reshape([1, len]);
        let std = Tensor::from_slice(&norm.std).reshape([1, len]);
        let features = ((Tensor::from_slice(raw_features).reshape([n_rows, len]) - mean) / std)
            .reshape([n_rows, schema.channels() as i64, SIDE as i64, SIDE as i64])
            .to_device(device);
        Ok(OfflineBuffer {
            features,
            state: Tensor::from_slice(&rows.state).to_device(device),
            action: Tensor::from_slice(&rows.action).to_device(device),
            reward: Tensor::from_slice(&rows.reward).to_device(device),
            next_state: Tensor::from_slice(&rows.next_state).to_device(device),
            done: Tensor::from_slice(&rows.done).to_device(device),
            len: rows.len() as i64,
            device,
        })
    }

    pub fn len(&self) -> i64 {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// The seeded minibatches of `batch` transitions a learner draws, one per step (handles of this
    /// buffer's tensors: nothing is copied).
    pub fn minibatches(&self, batch: i64, seed: u64) -> Minibatches {
        Minibatches {
            buffer: OfflineBuffer {
                features: self.features.shallow_clone(),
                state: self.state.shallow_clone(),
                action: self.action.shallow_clone(),
                reward: self.reward.shallow_clone(),
                next_state: self.next_state.shallow_clone(),
                done: self.done.shallow_clone(),
                len: self.len,
                device: self.device,
            },
            batch,
            seed,
        }
    }

    /// The minibatch of step `step`, drawn from a generator seeded by (seed, step) alone, so a resumed run
    /// draws exactly the batches an uninterrupted one would, whatever else uses libtorch's global generator.
    /// Only the `batch` indices cross from the host; the rows are gathered on the device.
    pub fn sample(&self, batch: i64, seed: u64, step: u64) -> Batch {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        rng.set_stream(step);
        let idx: Vec<i64> = (0..batch).map(|_| rng.random_range(0..self.len)).collect();
        self.gather(&Tensor::from_slice(&idx).to_device(self.device))
    }

    /// The transitions at `idx`, with their states gathered from the feature table.
    pub fn gather(&self, idx: &Tensor) -> Batch {
        let rows =
            |t: &Tensor| channels_last(&self.features.index_select(0, &t.index_select(0, idx)));
        Batch {
            s: rows(&self.state),
            a: self.action.index_select(0, idx),
            r: self.reward.index_select(0, idx),
            s2: rows(&self.next_state),
            done: self.done.index_select(0, idx),
        }
    }

    /// Every transition in order (for evaluation of losses on a whole small buffer).
    pub fn all(&self) -> Batch {
        self.gather(&Tensor::arange(self.len, (Kind::Int64, self.device)))
    }
}

/// The same values with channels-last strides (NHWC in memory), which speeds up conv backward and pooling
/// (docs/performance.md); tch has no memory-format argument, so permute, copy, permute back.
fn channels_last(x: &Tensor) -> Tensor {
    x.permute([0, 2, 3, 1]).contiguous().permute([0, 3, 1, 2])
}
