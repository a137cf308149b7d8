//! The inference thread: it owns the model (libtorch tensors are not `Sync`), drains queued requests into one
//! batch, runs one forward pass and answers each request. A bounded queue turns overload into an error the
//! adapters map to 429 / RESOURCE_EXHAUSTED.
use std::sync::mpsc::{self, Receiver, SyncSender, TrySendError};
use std::thread;

use tokio::sync::oneshot;

use crate::action::NUM_ACTIONS;
use crate::features::FEATURE_LEN;
use crate::policy::Policy;

#[derive(Debug, Clone)]
pub struct BatchConfig {
    /// Most states in one forward pass (1 disables batching).
    pub max_batch: usize,
    /// Requests that may wait in the queue before new ones are refused.
    pub queue_capacity: usize,
    /// libtorch intra-op threads for the inference thread (PERF-NOTES: leave a core to the async runtime).
    pub torch_threads: i32,
}

impl Default for BatchConfig {
    fn default() -> Self {
        BatchConfig {
            max_batch: 64,
            queue_capacity: 4096,
            torch_threads: 1,
        }
    }
}

/// Probabilities of one state and the model version that computed them.
#[derive(Debug, Clone)]
pub struct Inferred {
    pub probs: [f32; NUM_ACTIONS],
    pub model_version: String,
}

struct Job {
    features: Vec<f32>,
    mask: [bool; NUM_ACTIONS],
    reply: oneshot::Sender<Inferred>,
}

#[derive(Debug, thiserror::Error)]
pub enum InferenceError {
    #[error("inference queue is full")]
    Overloaded,
    #[error("inference thread has stopped")]
    Stopped,
}

#[derive(Clone)]
pub struct InferenceHandle {
    tx: SyncSender<Job>,
}

impl InferenceHandle {
    /// Starts the thread that owns `policy`.
    pub fn start(policy: Policy, config: BatchConfig) -> InferenceHandle {
        let (tx, rx) = mpsc::sync_channel(config.queue_capacity.max(1));
        thread::Builder::new()
            .name("cac-inference".into())
            .spawn(move || run(policy, rx, config))
            .expect("spawn inference thread");
        InferenceHandle { tx }
    }

    /// Queues one state's raw features and mask; resolves when its batch has run.
    pub async fn infer(
        &self,
        features: Vec<f32>,
        mask: [bool; NUM_ACTIONS],
    ) -> Result<Inferred, InferenceError> {
        debug_assert_eq!(features.len(), FEATURE_LEN);
        let (reply, rx) = oneshot::channel();
        self.tx
            .try_send(Job {
                features,
                mask,
                reply,
            })
            .map_err(|e| match e {
                TrySendError::Full(_) => InferenceError::Overloaded,
                TrySendError::Disconnected(_) => InferenceError::Stopped,
            })?;
        rx.await.map_err(|_| InferenceError::Stopped)
    }
}

fn run(policy: Policy, rx: Receiver<Job>, config: BatchConfig) {
    tch::set_num_threads(config.torch_threads.max(1));
    let mut jobs = Vec::with_capacity(config.max_batch);
    let mut feats = Vec::new();
    let mut masks = Vec::new();
    while let Ok(first) = rx.recv() {
        jobs.push(first);
        while jobs.len() < config.max_batch.max(1) {
            match rx.try_recv() {
                Ok(j) => jobs.push(j),
                Err(_) => break,
            }
        }
        feats.clear();
        masks.clear();
        for j in &jobs {
            feats.extend_from_slice(&j.features);
            masks.extend_from_slice(&j.mask);
        }
        let probs = policy.distribution_raw(&feats, Some(&masks));
        let version = policy.version();
        for (i, job) in jobs.drain(..).enumerate() {
            let mut p = [0f32; NUM_ACTIONS];
            p.copy_from_slice(&probs[i * NUM_ACTIONS..(i + 1) * NUM_ACTIONS]);
            // A caller that gave up (timeout, disconnect) has dropped its receiver; nothing to do then.
            let _ = job.reply.send(Inferred {
                probs: p,
                model_version: version.clone(),
            });
        }
    }
}
