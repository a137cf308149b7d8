//! The inference thread: it owns the models (libtorch tensors are not `Sync`), gathers queued requests into
//! a batch (dynamic batching: up to `max_batch` states, waiting at most `max_wait` for more), runs one forward
//! pass per model in the batch and answers each request. A bounded queue turns overload into an error the
//! adapters map to 429 / RESOURCE_EXHAUSTED.
//!
//! Hot swap: a request is admitted under an [`ActiveModel`] (it holds an `Arc` of it) and is answered by
//! exactly that model. A new model is installed on the thread before the core starts admitting requests for
//! it; a model is dropped from the thread once no request and not the core references its [`ActiveModel`].
use std::sync::mpsc::{self, Receiver, SyncSender, TrySendError};
use std::sync::{Arc, Weak};
use std::thread;
use std::time::{Duration, Instant};

use tokio::sync::oneshot;

use crate::action::NUM_ACTIONS;
use crate::city::City;
use crate::features::FEATURE_LEN;
use crate::policy::Policy;
use crate::serve::metrics;

#[derive(Debug, Clone)]
pub struct BatchConfig {
    /// Most states in one forward pass (1 disables batching).
    pub max_batch: usize,
    /// How long to wait for more requests to fill a batch (zero: run what is queued).
    pub max_wait: Duration,
    /// Requests that may wait in the queue before new ones are refused.
    pub queue_capacity: usize,
    /// libtorch intra-op threads for the inference thread (PERF-NOTES: leave a core to the async runtime).
    pub torch_threads: i32,
}

impl Default for BatchConfig {
    fn default() -> Self {
        BatchConfig {
            max_batch: 64,
            max_wait: Duration::ZERO,
            queue_capacity: 4096,
            torch_threads: 1,
        }
    }
}

/// A model as the request path sees it: identity and the city its features and mask are built with. The
/// weights live on the inference thread under the same `generation`.
#[derive(Debug)]
pub struct ActiveModel {
    pub generation: u64,
    pub name: String,
    pub version: String,
    pub algorithm: String,
    pub created_at: String,
    pub path: std::path::PathBuf,
    pub city: City,
}

impl ActiveModel {
    /// `name/version`, as every response reports it.
    pub fn label(&self) -> String {
        format!("{}/{}", self.name, self.version)
    }
}

/// Probabilities of one state and the model that computed them.
#[derive(Debug, Clone)]
pub struct Inferred {
    pub probs: [f32; NUM_ACTIONS],
    pub model_version: String,
    pub generation: u64,
    pub batch_size: usize,
}

struct Job {
    model: Arc<ActiveModel>,
    features: Vec<f32>,
    mask: Option<[bool; NUM_ACTIONS]>,
    enqueued: Instant,
    reply: oneshot::Sender<Inferred>,
}

enum Msg {
    Job(Job),
    Install {
        model: Weak<ActiveModel>,
        generation: u64,
        policy: Box<Policy>,
        done: oneshot::Sender<()>,
    },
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
    tx: SyncSender<Msg>,
}

impl InferenceHandle {
    /// Starts the thread (with no model; [`InferenceHandle::install`] the first one).
    pub fn start(config: BatchConfig) -> InferenceHandle {
        let (tx, rx) = mpsc::sync_channel(config.queue_capacity.max(1));
        thread::Builder::new()
            .name("cac-inference".into())
            .spawn(move || run(rx, config))
            .expect("spawn inference thread");
        InferenceHandle { tx }
    }

    /// Hands a validated policy to the thread under `model`'s generation; resolves once it is installed, so
    /// requests admitted under `model` afterwards find it. Waits for queue space rather than failing.
    pub async fn install(
        &self,
        model: &Arc<ActiveModel>,
        policy: Policy,
    ) -> Result<(), InferenceError> {
        let (done, rx) = oneshot::channel();
        let msg = Msg::Install {
            model: Arc::downgrade(model),
            generation: model.generation,
            policy: Box::new(policy),
            done,
        };
        let tx = self.tx.clone();
        tokio::task::spawn_blocking(move || tx.send(msg).map_err(|_| InferenceError::Stopped))
            .await
            .map_err(|_| InferenceError::Stopped)??;
        rx.await.map_err(|_| InferenceError::Stopped)
    }

    /// Queues one state's raw features (and mask) for `model` without waiting; refused when the queue is full.
    pub fn submit(
        &self,
        model: Arc<ActiveModel>,
        features: Vec<f32>,
        mask: Option<[bool; NUM_ACTIONS]>,
    ) -> Result<Pending, InferenceError> {
        debug_assert_eq!(features.len(), FEATURE_LEN);
        let (reply, rx) = oneshot::channel();
        self.tx
            .try_send(Msg::Job(Job {
                model,
                features,
                mask,
                enqueued: Instant::now(),
                reply,
            }))
            .map_err(|e| match e {
                TrySendError::Full(_) => InferenceError::Overloaded,
                TrySendError::Disconnected(_) => InferenceError::Stopped,
            })?;
        Ok(Pending(rx))
    }

    /// Queues one state and waits for its batch to run.
    pub async fn infer(
        &self,
        model: Arc<ActiveModel>,
        features: Vec<f32>,
        mask: Option<[bool; NUM_ACTIONS]>,
    ) -> Result<Inferred, InferenceError> {
        self.submit(model, features, mask)?.wait().await
    }
}

/// A queued state; dropping it withdraws the request (the thread skips it).
pub struct Pending(oneshot::Receiver<Inferred>);

impl Pending {
    pub async fn wait(self) -> Result<Inferred, InferenceError> {
        self.0.await.map_err(|_| InferenceError::Stopped)
    }
}

struct Loaded {
    generation: u64,
    model: Weak<ActiveModel>,
    policy: Policy,
}

fn accept(msg: Msg, jobs: &mut Vec<Job>, models: &mut Vec<Loaded>) {
    match msg {
        Msg::Job(j) => jobs.push(j),
        Msg::Install {
            model,
            generation,
            policy,
            done,
        } => {
            models.push(Loaded {
                generation,
                model,
                policy: *policy,
            });
            let _ = done.send(());
        }
    }
}

fn run(rx: Receiver<Msg>, config: BatchConfig) {
    tch::set_num_threads(config.torch_threads.max(1));
    let max_batch = config.max_batch.max(1);
    let mut models: Vec<Loaded> = Vec::new();
    let mut jobs: Vec<Job> = Vec::with_capacity(max_batch);
    while let Ok(first) = rx.recv() {
        accept(first, &mut jobs, &mut models);
        if jobs.is_empty() {
            continue;
        }
        // Drain what is queued, then (if configured) wait up to max_wait for the batch to fill.
        let deadline = Instant::now() + config.max_wait;
        while jobs.len() < max_batch {
            let next = match rx.try_recv() {
                Ok(m) => Some(m),
                Err(_) if config.max_wait.is_zero() => None,
                Err(_) => {
                    let left = deadline.saturating_duration_since(Instant::now());
                    if left.is_zero() {
                        None
                    } else {
                        rx.recv_timeout(left).ok()
                    }
                }
            };
            match next {
                Some(m) => accept(m, &mut jobs, &mut models),
                None => break,
            }
        }
        run_batch(&mut jobs, &models);
        // Drop models nothing refers to any more (the core swapped them out and their requests are done).
        models.retain(|m| m.model.strong_count() > 0);
    }
}

fn run_batch(jobs: &mut Vec<Job>, models: &[Loaded]) {
    let now = Instant::now();
    // Requests whose caller gave up (timeout, disconnect) are skipped.
    jobs.retain(|j| !j.reply.is_closed());
    for j in jobs.iter() {
        metrics::queue_time(now.duration_since(j.enqueued));
    }
    let mut feats = Vec::new();
    let mut masks = Vec::new();
    while !jobs.is_empty() {
        let generation = jobs[0].model.generation;
        let (mine, rest): (Vec<Job>, Vec<Job>) = jobs
            .drain(..)
            .partition(|j| j.model.generation == generation);
        *jobs = rest;
        let Some(loaded) = models.iter().find(|m| m.generation == generation) else {
            // Cannot happen: a generation is installed before any request is admitted under it. Dropping
            // the replies answers these requests with "stopped" rather than a wrong model.
            tracing::error!(generation, "no model installed for a queued request");
            continue;
        };
        feats.clear();
        masks.clear();
        let masked = mine.iter().all(|j| j.mask.is_some());
        for j in &mine {
            feats.extend_from_slice(&j.features);
            if masked {
                masks.extend_from_slice(&j.mask.unwrap());
            }
        }
        let started = Instant::now();
        let probs = loaded
            .policy
            .distribution_raw(&feats, masked.then_some(masks.as_slice()));
        metrics::inference_batch(mine.len(), started.elapsed());
        let version = loaded.policy.version();
        let n = mine.len();
        for (i, job) in mine.into_iter().enumerate() {
            let mut p = [0f32; NUM_ACTIONS];
            p.copy_from_slice(&probs[i * NUM_ACTIONS..(i + 1) * NUM_ACTIONS]);
            let _ = job.reply.send(Inferred {
                probs: p,
                model_version: version.clone(),
                generation,
                batch_size: n,
            });
        }
    }
}
