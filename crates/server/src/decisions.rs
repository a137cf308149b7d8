//! The decision log: every served state is handed, on the request path, to a bounded queue (a `try_send`,
//! never a wait), and one background task appends what has queued to the store's `decisions` table in
//! batches (COPY on PostgreSQL). A full queue drops the record and counts it
//! (`cac_decisions_dropped_total`) instead of slowing the answer; rows older than the retention are deleted.
use std::time::Duration;

use tokio::sync::{mpsc, watch};

use crate::metrics;
use crate::shutdown;
use crate::store::decisions::DecisionRow;
use crate::store::Store;

/// Most rows one append writes.
const BATCH: usize = 4096;
/// How often the writer takes what has queued. The request path never wakes it (a woken writer per
/// decision cost a cross-thread wake-up per request, and small appends cost more per row than large ones):
/// it sleeps, then drains the queue into appends of up to [`BATCH`] rows.
const FLUSH_EVERY: Duration = Duration::from_millis(100);
/// How often rows past the retention are deleted.
const EXPIRE_EVERY: Duration = Duration::from_secs(60);

/// The request path's handle: cheap to clone, never blocks.
#[derive(Clone)]
pub struct DecisionLog {
    tx: mpsc::Sender<DecisionRow>,
}

impl DecisionLog {
    /// A log of at most `capacity` queued records, written to `store` by a task that stops (after writing
    /// what is queued) when `stop` flips; rows older than `retention` are deleted every minute.
    pub fn start(
        store: Store,
        capacity: usize,
        retention: Duration,
        stop: watch::Receiver<bool>,
    ) -> (DecisionLog, tokio::task::JoinHandle<()>) {
        let (tx, rx) = mpsc::channel(capacity.max(1));
        let task = tokio::spawn(write_batches(store, rx, retention, stop));
        (DecisionLog { tx }, task)
    }

    /// Queues one record, or drops and counts it when the queue is full.
    pub fn record(&self, row: DecisionRow) {
        if self.tx.try_send(row).is_err() {
            metrics::decisions_dropped(1);
        }
    }
}

async fn write_batches(
    store: Store,
    mut rx: mpsc::Receiver<DecisionRow>,
    retention: Duration,
    mut stop: watch::Receiver<bool>,
) {
    let mut batch = Vec::with_capacity(BATCH);
    let mut flush = tokio::time::interval(FLUSH_EVERY);
    flush.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    let mut expire = tokio::time::interval(EXPIRE_EVERY);
    loop {
        tokio::select! {
            _ = flush.tick() => {
                if !drain(&store, &mut rx, &mut batch).await {
                    return; // every sender is gone and the queue is empty
                }
            }
            _ = expire.tick() => {
                let before = chrono::Utc::now().timestamp_millis() - retention.as_millis() as i64;
                match store.expire_decisions(before).await {
                    Ok(n) if n > 0 => tracing::debug!(deleted = n, "decisions past the retention deleted"),
                    Ok(_) => {}
                    Err(e) => tracing::warn!(error = %e, "cannot delete old decisions"),
                }
            }
            _ = shutdown::wait(&mut stop) => {
                // What was queued before the stop is still written; later records are dropped (counted).
                rx.close();
                drain(&store, &mut rx, &mut batch).await;
                return;
            }
        }
    }
}

/// Appends everything queued now, [`BATCH`] rows at a time, without waiting for more; false once the
/// queue is closed and empty.
async fn drain(
    store: &Store,
    rx: &mut mpsc::Receiver<DecisionRow>,
    batch: &mut Vec<DecisionRow>,
) -> bool {
    loop {
        while batch.len() < BATCH {
            match rx.try_recv() {
                Ok(row) => batch.push(row),
                Err(mpsc::error::TryRecvError::Empty) => break,
                Err(mpsc::error::TryRecvError::Disconnected) => {
                    write(store, batch).await;
                    return false;
                }
            }
        }
        if batch.is_empty() {
            return true;
        }
        let full = batch.len() == BATCH;
        write(store, batch).await;
        if !full {
            return true;
        }
    }
}

/// Appends `batch` and empties it; a failed append is dropped and counted (the log never holds up serving).
async fn write(store: &Store, batch: &mut Vec<DecisionRow>) {
    match store.append_decisions(batch).await {
        Ok(()) => metrics::decisions_logged(batch.len()),
        Err(e) => {
            tracing::warn!(error = %e, rows = batch.len(), "cannot append decisions; dropped");
            metrics::decisions_dropped(batch.len());
        }
    }
    batch.clear();
}

/// What `cac-server decisions export` writes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum ExportFormat {
    /// One JSON object per line, the fields of [`DecisionRow`] (`probs` an array in action order).
    Jsonl,
    /// A header row, then one row per decision, `probs` as columns `p0` .. `p9` (a shadow's as `s0` .. `s9`).
    Csv,
}

/// The CSV header: [`DecisionRow`]'s fields with `probs` spread over `p0` .. `p9`.
pub fn csv_header() -> Vec<String> {
    let mut h: Vec<String> = [
        "decided_at_ms",
        "request_id",
        "state_index",
        "vehicle_id",
        "cell",
        "slot",
        "day",
        "feature_source",
        "features_missing",
        "features_stale",
        "model_name",
        "model_version",
    ]
    .map(String::from)
    .to_vec();
    h.extend((0..cac_core::action::NUM_ACTIONS).map(|i| format!("p{i}")));
    h.extend(["action", "sampled", "propensity", "shadow_model_version"].map(String::from));
    h.extend((0..cac_core::action::NUM_ACTIONS).map(|i| format!("s{i}")));
    h
}

/// Writes `rows` in `format`; returns how many.
pub fn export(
    rows: &[DecisionRow],
    format: ExportFormat,
    out: impl std::io::Write,
) -> anyhow::Result<usize> {
    match format {
        ExportFormat::Jsonl => {
            let mut out = std::io::BufWriter::new(out);
            for r in rows {
                serde_json::to_writer(&mut out, r)?;
                std::io::Write::write_all(&mut out, b"\n")?;
            }
            std::io::Write::flush(&mut out)?;
        }
        ExportFormat::Csv => {
            let mut w = csv::Writer::from_writer(out);
            w.write_record(csv_header())?;
            for r in rows {
                let mut rec = vec![
                    r.decided_at_ms.to_string(),
                    r.request_id.clone(),
                    r.state_index.to_string(),
                    r.vehicle_id.clone().unwrap_or_default(),
                    r.cell.to_string(),
                    r.slot.to_string(),
                    r.day.to_string(),
                    r.feature_source.clone(),
                    r.features_missing.to_string(),
                    r.features_stale.to_string(),
                    r.model_name.clone(),
                    r.model_version.clone(),
                ];
                rec.extend(r.probs.iter().map(|p| format!("{p:?}")));
                rec.extend([
                    r.action.to_string(),
                    r.sampled.to_string(),
                    format!("{:?}", r.propensity),
                ]);
                match &r.shadow {
                    Some(s) => {
                        rec.push(s.model_version.clone());
                        rec.extend(s.probs.iter().map(|p| format!("{p:?}")));
                    }
                    None => rec.extend(std::iter::repeat_n(
                        String::new(),
                        1 + cac_core::action::NUM_ACTIONS,
                    )),
                }
                w.write_record(rec)?;
            }
            w.flush()?;
        }
    }
    Ok(rows.len())
}
