//! The inference thread: it owns the models (libtorch tensors are not `Sync`), gathers queued requests into
//! a batch (dynamic batching: up to `max_batch` states, waiting at most `max_wait` for more), runs one forward
//! pass per model in the batch and answers each request. A bounded queue turns overload into an error the
//! adapters map to 429 / RESOURCE_EXHAUSTED. On CPU, requests of a few states skip the thread and run on
//! their worker through the model's host form ([`InferenceHandle::infer`] decides, `--inline-states`).
//!
//! Hot swap: a request is admitted under an [`ActiveModel`] (it holds an `Arc` of it) and is answered by
//! exactly that model. A new model is installed on the thread before the core starts admitting requests for
//! it; a model is dropped from the thread once no request and not the core references its [`ActiveModel`].
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::mpsc::{self, Receiver, Sender};
use std::sync::{Arc, Weak};
use std::thread;
use std::time::{Duration, Instant};

use tokio::sync::{oneshot, Semaphore};

use crate::ops::metrics;
use crate::serving::memo::ForwardMemo;
use cac_core::action::NUM_ACTIONS;
use cac_core::city::City;
use cac_core::features::Schema;
use cac_core::policy::{HostPolicy, Policy};

#[derive(Debug, Clone)]
pub struct BatchConfig {
    /// Most states in one forward pass (1 disables batching).
    pub max_batch: usize,
    /// How long to wait for more requests to fill a batch (zero: run what is queued).
    pub max_wait: Duration,
    /// States that may wait in the queue before new requests are refused (a request is refused whole).
    pub queue_capacity: usize,
    /// libtorch intra-op threads for the inference thread (docs/performance.md: leave a core to the async runtime).
    pub torch_threads: i32,
    /// Requests of at most this many states run inline on their worker when their model has a host form
    /// (CPU); larger ones, and every one when 0, are batched on the thread.
    pub inline_states: usize,
    /// States admitted and not yet answered, inline or queued, beyond which a request is refused at once
    /// (429): the one admission limit in front of both paths.
    pub max_in_flight_states: usize,
    /// One-state inline passes remembered by their exact input ([`ForwardMemo`]; 0: none).
    pub forward_memo_entries: usize,
}

impl Default for BatchConfig {
    fn default() -> Self {
        BatchConfig {
            max_batch: 64,
            max_wait: Duration::ZERO,
            queue_capacity: 4096,
            torch_threads: 1,
            inline_states: 8,
            max_in_flight_states: 1024,
            forward_memo_entries: 8192,
        }
    }
}

/// Hooks that make inference misbehave on purpose, for the chaos tests; inert unless a test sets them.
#[derive(Debug, Default)]
pub struct Faults {
    /// Every admitted request waits this long (microseconds) holding its admission: a slow model.
    pub delay_us: AtomicU64,
    /// The next forward pass (inline or on the thread) panics.
    pub panic_next: AtomicBool,
}

impl Faults {
    fn maybe_panic(&self) {
        if self.panic_next.swap(false, Ordering::AcqRel) {
            panic!("injected inference fault");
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
    /// The feature schema its rows are built in.
    pub schema: Schema,
    /// The evaluation summary its manifest carries (`cac-train export --evaluation`), if any.
    pub evaluation: Option<serde_json::Value>,
    /// The policy's host form (CPU), which small requests run on their own worker.
    pub host: Option<Arc<HostPolicy>>,
}

impl ActiveModel {
    /// The request path's view of a loaded `policy` (from `dir`) under `generation`.
    pub fn of(policy: &Policy, generation: u64, dir: std::path::PathBuf) -> ActiveModel {
        let m = &policy.manifest;
        ActiveModel {
            generation,
            name: m.name.clone(),
            version: m.version.clone(),
            algorithm: m.algorithm.clone(),
            created_at: m.created_at.to_rfc3339(),
            path: dir,
            city: m.city.clone(),
            schema: policy.schema(),
            evaluation: m.evaluation.clone(),
            host: policy.host_form(),
        }
    }

    /// `name/version`, as every response reports it.
    pub fn label(&self) -> String {
        cac_core::checkpoint::label(&self.name, &self.version)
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

impl Inferred {
    /// One answer per row of a forward pass's `n * NUM_ACTIONS` probabilities.
    fn rows<'a>(
        probs: &'a [f32],
        model_version: &'a str,
        generation: u64,
    ) -> impl Iterator<Item = Inferred> + 'a {
        let batch_size = probs.len() / NUM_ACTIONS;
        probs.chunks_exact(NUM_ACTIONS).map(move |row| Inferred {
            probs: row.try_into().expect("rows of NUM_ACTIONS"),
            model_version: model_version.to_string(),
            generation,
            batch_size,
        })
    }
}

struct Job {
    model: Arc<ActiveModel>,
    features: Vec<f32>,
    mask: Option<[bool; NUM_ACTIONS]>,
    enqueued: Instant,
    reply: oneshot::Sender<Inferred>,
}

enum Msg {
    /// One request's states, queued together so that they share a forward pass.
    Jobs(Vec<Job>),
    /// Many states in one forward pass whatever `max_batch` says (the operator console's map).
    Pass {
        model: Arc<ActiveModel>,
        features: Vec<f32>,
        masks: Option<Vec<bool>>,
        reply: oneshot::Sender<Vec<f32>>,
    },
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
    #[error("inference failed (a fault in the forward pass); retry")]
    Failed,
    #[error("inference did not finish within the request deadline")]
    Timeout,
}

/// One state to infer: the model it was admitted under, its raw features and its optional action mask.
pub type StateInput = (Arc<ActiveModel>, Vec<f32>, Option<[bool; NUM_ACTIONS]>);

#[derive(Clone)]
pub struct InferenceHandle {
    tx: Sender<Msg>,
    /// States sent and not yet taken by the thread, bounded by the queue capacity.
    queued: Arc<AtomicUsize>,
    capacity: usize,
    inline_states: usize,
    /// One permit per state admitted and not yet answered, on either path.
    admission: Arc<Semaphore>,
    /// False once the inference thread has exited (readiness reports it).
    alive: Arc<AtomicBool>,
    faults: Arc<Faults>,
    memo: Arc<ForwardMemo>,
}

/// Clears `alive` when the inference thread ends, however it ends.
struct AliveGuard(Arc<AtomicBool>);

impl Drop for AliveGuard {
    fn drop(&mut self) {
        self.0.store(false, Ordering::Release);
    }
}

impl InferenceHandle {
    /// Starts the thread (with no model; [`InferenceHandle::install`] the first one).
    pub fn start(config: BatchConfig) -> InferenceHandle {
        let (tx, rx) = mpsc::channel();
        let queued = Arc::new(AtomicUsize::new(0));
        let capacity = config.queue_capacity.max(1);
        let inline_states = config.inline_states;
        let admission = Arc::new(Semaphore::new(config.max_in_flight_states.max(1)));
        let alive = Arc::new(AtomicBool::new(true));
        let faults = Arc::new(Faults::default());
        let memo = Arc::new(ForwardMemo::new(config.forward_memo_entries));
        let (taken, guard, thread_faults) =
            (queued.clone(), AliveGuard(alive.clone()), faults.clone());
        thread::Builder::new()
            .name("cac-inference".into())
            .spawn(move || {
                let _guard = guard;
                run(rx, &taken, config, &thread_faults)
            })
            .expect("spawn inference thread");
        InferenceHandle {
            tx,
            queued,
            capacity,
            inline_states,
            admission,
            alive,
            faults,
            memo,
        }
    }

    /// Whether the inference thread is running (it survives a panicking batch; this turns false only if
    /// the thread itself is gone).
    pub fn is_alive(&self) -> bool {
        self.alive.load(Ordering::Acquire)
    }

    /// The fault hooks (chaos tests).
    pub fn faults(&self) -> &Arc<Faults> {
        &self.faults
    }

    /// The distributions of one request's states, in order, within `deadline`: the one place that decides
    /// where they run. A small request (at most `inline_states`, all under one model with a host form) runs on
    /// the calling worker: no queue and none of the two thread hand-offs, for lower latency (at saturation
    /// the thread's batches serve more states per second: BENCHMARKS.md). Every other request is queued as
    /// one message and joins the thread's batches.
    ///
    /// Admission comes first, for both paths: a request whose states would take those in flight past
    /// `max_in_flight_states` is refused at once (429) instead of waiting behind the others.
    pub async fn infer(
        &self,
        states: Vec<StateInput>,
        deadline: Duration,
    ) -> Result<Vec<Inferred>, InferenceError> {
        let until = tokio::time::Instant::now() + deadline;
        let _admitted = u32::try_from(states.len())
            .ok()
            .and_then(|n| self.admission.try_acquire_many(n).ok())
            .ok_or_else(|| {
                metrics::rejected("admission");
                InferenceError::Overloaded
            })?;
        let delay = self.faults.delay_us.load(Ordering::Relaxed);
        if delay > 0
            && tokio::time::timeout_at(until, tokio::time::sleep(Duration::from_micros(delay)))
                .await
                .is_err()
        {
            metrics::rejected("deadline");
            return Err(InferenceError::Timeout);
        }
        match catch_unwind(AssertUnwindSafe(|| self.infer_inline(&states))) {
            Ok(Some(done)) => return Ok(done),
            Ok(None) => {}
            Err(_) => {
                metrics::inference_panicked("inline");
                return Err(InferenceError::Failed);
            }
        }
        let pending = self.submit_many(states).inspect_err(|e| {
            if matches!(e, InferenceError::Overloaded) {
                metrics::rejected("queue_full");
            }
        })?;
        let mut out = Vec::with_capacity(pending.len());
        for p in pending {
            match tokio::time::timeout_at(until, p.wait()).await {
                Ok(r) => out.push(r?),
                Err(_) => {
                    metrics::rejected("deadline");
                    return Err(InferenceError::Timeout);
                }
            }
        }
        Ok(out)
    }

    /// `states` through their model's host form on this thread, or `None` when they must be queued.
    fn infer_inline(&self, states: &[StateInput]) -> Option<Vec<Inferred>> {
        let model = &states.first()?.0;
        let host = model.host.as_ref()?;
        // A swap between two states' preparation leaves them under different models: the thread sorts that out.
        if states.len() > self.inline_states
            || !host.serves(states.len())
            || states.iter().any(|s| s.0.generation != model.generation)
        {
            return None;
        }
        if let [(_, features, mask)] = states {
            // One state (the common request): by its exact input, from the memo or the pass.
            let started = Instant::now();
            self.faults.maybe_panic();
            let probs = self
                .memo
                .get_or_compute(model.generation, features, mask.as_ref(), || {
                    let p = host.distribution_raw(features, mask.as_ref().map(|m| &m[..]));
                    p[..].try_into().expect("one row of NUM_ACTIONS")
                });
            metrics::inference_batch(1, started.elapsed());
            return Some(Inferred::rows(&probs, &model.label(), model.generation).collect());
        }
        let masked = states.iter().all(|s| s.2.is_some());
        let mut feats = Vec::with_capacity(states.len() * model.schema.len());
        let mut masks = Vec::with_capacity(states.len() * NUM_ACTIONS);
        for (_, features, mask) in states {
            feats.extend_from_slice(features);
            if let (true, Some(m)) = (masked, mask) {
                masks.extend_from_slice(m);
            }
        }
        let started = Instant::now();
        self.faults.maybe_panic();
        let probs = host.distribution_raw(&feats, masked.then_some(&masks[..]));
        metrics::inference_batch(states.len(), started.elapsed());
        Some(Inferred::rows(&probs, &model.label(), model.generation).collect())
    }

    /// Hands a validated policy to the thread under `model`'s generation; resolves once it is installed, so
    /// requests admitted under `model` afterwards find it. A full queue does not refuse it (only states count).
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
        self.tx.send(msg).map_err(|_| InferenceError::Stopped)?;
        rx.await.map_err(|_| InferenceError::Stopped)
    }

    /// The distributions of the states of `model` whose rows `features` holds in one forward pass on the
    /// inference thread (not split by `max_batch`, not counted by admission: the admin console's map of
    /// every cell, which the caller bounds). Returns `n * NUM_ACTIONS` probabilities.
    pub async fn forward_pass(
        &self,
        model: Arc<ActiveModel>,
        features: Vec<f32>,
        masks: Option<Vec<bool>>,
    ) -> Result<Vec<f32>, InferenceError> {
        assert_eq!(features.len() % model.schema.len(), 0, "whole feature rows");
        let (reply, rx) = oneshot::channel();
        let msg = Msg::Pass {
            model,
            features,
            masks,
            reply,
        };
        self.tx.send(msg).map_err(|_| InferenceError::Stopped)?;
        // A dropped reply is a panic in the pass (the thread goes on).
        rx.await.map_err(|_| InferenceError::Failed)
    }

    /// Queues the states of one request as one message, so the thread takes them into the same batch;
    /// refused as a whole when they would take the queue past its capacity (counted in states).
    fn submit_many(&self, states: Vec<StateInput>) -> Result<Vec<Pending>, InferenceError> {
        let enqueued = Instant::now();
        let (jobs, pending): (Vec<Job>, Vec<Pending>) = states
            .into_iter()
            .map(|(model, features, mask)| {
                debug_assert_eq!(features.len(), model.schema.len());
                let (reply, rx) = oneshot::channel();
                let job = Job {
                    model,
                    features,
                    mask,
                    enqueued,
                    reply,
                };
                (job, Pending(rx))
            })
            .unzip();
        let n = jobs.len();
        if self.queued.fetch_add(n, Ordering::AcqRel) + n > self.capacity {
            self.queued.fetch_sub(n, Ordering::AcqRel);
            return Err(InferenceError::Overloaded);
        }
        if self.tx.send(Msg::Jobs(jobs)).is_err() {
            self.queued.fetch_sub(n, Ordering::AcqRel);
            return Err(InferenceError::Stopped);
        }
        Ok(pending)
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

fn accept(msg: Msg, jobs: &mut Vec<Job>, models: &mut Vec<Loaded>, queued: &AtomicUsize) {
    match msg {
        Msg::Jobs(js) => {
            queued.fetch_sub(js.len(), Ordering::AcqRel);
            jobs.extend(js);
        }
        Msg::Pass {
            model,
            features,
            masks,
            reply,
        } => {
            let Some(loaded) = models.iter().find(|m| m.generation == model.generation) else {
                tracing::error!(
                    generation = model.generation,
                    "no model installed for a forward pass"
                );
                return;
            };
            // Not in the serving metrics: these are no vehicles' states.
            let _ = reply.send(loaded.policy.distribution_raw(&features, masks.as_deref()));
        }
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

/// The thread's loop. A panic in one batch (a bug, or the fault hook) drops that batch's replies (its
/// requests get 503), is counted, and the loop goes on with the models it holds: a restart that loses
/// nothing but the failed batch.
fn run(rx: Receiver<Msg>, queued: &AtomicUsize, config: BatchConfig, faults: &Faults) {
    tch::set_num_threads(config.torch_threads.max(1));
    let max_batch = config.max_batch.max(1);
    let mut models: Vec<Loaded> = Vec::new();
    let mut jobs: Vec<Job> = Vec::with_capacity(max_batch);
    while let Ok(first) = rx.recv() {
        let turn = catch_unwind(AssertUnwindSafe(|| {
            step(first, &rx, queued, &config, faults, &mut jobs, &mut models)
        }));
        if turn.is_err() {
            jobs.clear();
            metrics::inference_panicked("thread");
            tracing::error!(
                "inference batch panicked; its requests were answered 503 and the thread goes on"
            );
        }
    }
}

/// One turn of the loop: take `first` and what else is queued, run the batch, drop unused models.
fn step(
    first: Msg,
    rx: &Receiver<Msg>,
    queued: &AtomicUsize,
    config: &BatchConfig,
    faults: &Faults,
    jobs: &mut Vec<Job>,
    models: &mut Vec<Loaded>,
) {
    let max_batch = config.max_batch.max(1);
    accept(first, jobs, models, queued);
    if jobs.is_empty() {
        return;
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
            Some(m) => accept(m, jobs, models, queued),
            None => break,
        }
    }
    faults.maybe_panic();
    run_batch(jobs, models, max_batch);
    // Drop models nothing refers to any more (the core swapped them out and their requests are done).
    models.retain(|m| m.model.strong_count() > 0);
}

/// Answers every queued job: one forward pass per model and per `max_batch` states (a multi-state request
/// can take a batch past `max_batch`).
fn run_batch(jobs: &mut Vec<Job>, models: &[Loaded], max_batch: usize) {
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
        let (mut mine, rest): (Vec<Job>, Vec<Job>) = jobs
            .drain(..)
            .partition(|j| j.model.generation == generation);
        *jobs = rest;
        if mine.len() > max_batch {
            // The rest of this model's jobs go round again.
            jobs.extend(mine.drain(max_batch..));
        }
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
        for (job, inferred) in mine
            .into_iter()
            .zip(Inferred::rows(&probs, &version, generation))
        {
            let _ = job.reply.send(inferred);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    async fn handle(config: BatchConfig) -> (InferenceHandle, Arc<ActiveModel>) {
        let (policy, model) = crate::serving::models::load_checkpoint(
            concat!(env!("CARGO_MANIFEST_DIR"), "/../../models/default").into(),
            1,
            tch::Device::Cpu,
        )
        .await
        .unwrap();
        let h = InferenceHandle::start(config);
        h.install(&model, policy).await.unwrap();
        (h, model)
    }

    fn states(model: &Arc<ActiveModel>, n: usize) -> Vec<StateInput> {
        (0..n)
            .map(|i| {
                (
                    model.clone(),
                    vec![i as f32 * 0.01; model.schema.len()],
                    None,
                )
            })
            .collect()
    }

    #[tokio::test]
    async fn one_request_s_states_share_a_forward_pass_and_the_queue_counts_states() {
        let (h, model) = handle(BatchConfig {
            queue_capacity: 40,
            ..Default::default()
        })
        .await;
        let pending = h.submit_many(states(&model, 40)).unwrap();
        for p in pending {
            let r = p.wait().await.unwrap();
            assert_eq!(r.batch_size, 40);
            assert!((r.probs.iter().sum::<f32>() - 1.0).abs() < 1e-5);
        }
        // 41 states never fit a queue of 40, whatever the thread has taken meanwhile.
        assert!(matches!(
            h.submit_many(states(&model, 41)),
            Err(InferenceError::Overloaded)
        ));
        // Past max_batch (64), a request's states are split over passes of at most 64.
        let (h, model) = handle(BatchConfig::default()).await;
        let sizes: Vec<usize> = {
            let pending = h.submit_many(states(&model, 100)).unwrap();
            let mut out = Vec::new();
            for p in pending {
                out.push(p.wait().await.unwrap().batch_size);
            }
            out
        };
        assert_eq!(sizes.iter().filter(|&&n| n == 64).count(), 64);
        assert_eq!(sizes.iter().filter(|&&n| n == 36).count(), 36);
    }
}
