//! The decision log: every served state is handed, on the request path, to a bounded queue (a `try_send`,
//! never a wait), and one writer thread of its own appends what has queued to the store's `decisions` table
//! in batches (COPY on PostgreSQL, rusqlite on SQLite). A full queue drops the record and counts it
//! (`cac_decisions_dropped_total`) instead of slowing the answer; rows older than the retention are deleted.
//!
//! The writer runs at a lower CPU priority than the request workers ([`WRITER_NICE`]): below saturation it
//! uses the cores the workers leave idle, so its bursts no longer queue requests behind them; at
//! saturation the log, not serving, falls behind, and what no longer fits the queue is dropped and counted.
use std::time::{Duration, Instant};

use tokio::sync::{mpsc, oneshot, watch};

use crate::ops::clock::Clock;
use crate::ops::metrics;
use crate::store::decisions::{Appender, DecisionRow};
use crate::store::Store;

/// Most rows one append writes.
const BATCH: usize = 4096;
/// The longest a decision waits in the queue, by default (`--decision-log-flush-ms`). The request path never
/// wakes the writer (a woken writer per decision cost a cross-thread wake-up per request): it looks every
/// [`FLUSH_TICK`] and appends what has queued once [`FLUSH_ROWS`] rows have, or this long after its last
/// append. Small appends cost more per row (a transaction each), long ones hold a core for longer at once:
/// 1,500 rows at a time (100 ms at 15k decisions/s) made the paced tail (BENCHMARKS.md, "Decision log").
pub const FLUSH_EVERY: Duration = Duration::from_millis(100);
/// How often the writer looks at the queue.
const FLUSH_TICK: Duration = Duration::from_millis(10);
/// Rows queued that make an append worth it before [`FLUSH_EVERY`] has passed (about a millisecond of
/// the writer's CPU on SQLite).
const FLUSH_ROWS: usize = 256;
/// How often rows past the retention are deleted.
const EXPIRE_EVERY: Duration = Duration::from_secs(60);
/// The writer thread's nice value (Linux: per thread). 10 weighs it at ~1/9 of a request worker when all
/// want a core, enough for the log to keep up near the peak and little enough not to slow the answers.
pub const WRITER_NICE: i32 = 10;
/// The writer thread's name (`top -H`, /proc/PID/task/*/comm).
pub const WRITER_THREAD: &str = "cac-decisions";

/// The request path's handle: cheap to clone, never blocks.
#[derive(Clone)]
pub struct DecisionLog {
    tx: mpsc::Sender<DecisionRow>,
    retention: Duration,
}

impl DecisionLog {
    /// A log of at most `capacity` queued records, written to `store` by a thread that stops (after writing
    /// what is queued) when `stop` flips; rows older than `retention` are deleted every minute. The task
    /// returned ends when the thread has.
    pub fn start(
        store: Store,
        (capacity, retention, flush_every): (usize, Duration, Duration),
        stop: watch::Receiver<bool>,
        clock: Clock,
    ) -> (DecisionLog, tokio::task::JoinHandle<()>) {
        let (tx, rx) = mpsc::channel(capacity.max(1));
        let rt = tokio::runtime::Handle::current();
        let (done, finished) = oneshot::channel::<()>();
        std::thread::Builder::new()
            .name(WRITER_THREAD.into())
            .spawn(move || {
                lower_priority();
                write_batches(store, rx, (retention, flush_every), stop, rt, clock);
                let _ = done.send(());
            })
            .expect("cannot start the decision log's writer thread");
        let task = tokio::spawn(async move {
            let _ = finished.await;
        });
        (DecisionLog { tx, retention }, task)
    }

    /// How long decisions (and the outcomes that follow them) are kept.
    pub fn retention(&self) -> Duration {
        self.retention
    }

    /// Queues one record, or drops and counts it when the queue is full.
    pub fn record(&self, row: DecisionRow) {
        if self.tx.try_send(row).is_err() {
            metrics::decisions_dropped(1);
        }
    }
}

/// Lowers the calling thread's CPU priority to [`WRITER_NICE`] (Linux's nice is per thread; raising a
/// nice value needs no privilege). Elsewhere the writer keeps the process's priority.
fn lower_priority() {
    #[cfg(target_os = "linux")]
    {
        // SAFETY: setpriority reads no memory of ours; `who` 0 is the calling thread.
        let rc = unsafe { libc::setpriority(libc::PRIO_PROCESS, 0, WRITER_NICE) };
        if rc != 0 {
            tracing::warn!(error = %std::io::Error::last_os_error(),
                "cannot lower the decision log writer's priority");
        }
    }
}

fn write_batches(
    store: Store,
    mut rx: mpsc::Receiver<DecisionRow>,
    (retention, flush_every): (Duration, Duration),
    stop: watch::Receiver<bool>,
    rt: tokio::runtime::Handle,
    clock: Clock,
) {
    let mut appender = Appender::open(&store, rt.clone()).unwrap_or_else(|e| {
        tracing::warn!(error = %e, "decision log: own SQLite connection refused; appending through the pool");
        Appender::Store(store.clone(), rt.clone())
    });
    let mut batch = Vec::with_capacity(BATCH);
    let mut next_expire = Instant::now();
    loop {
        // A dropped sender counts as a stop, like `shutdown::wait`.
        if *stop.borrow() || stop.has_changed().is_err() {
            // What was queued before the stop is still written; later records are dropped (counted).
            rx.close();
            drain(&mut appender, &mut rx, &mut batch);
            return;
        }
        if Instant::now() >= next_expire {
            next_expire += EXPIRE_EVERY;
            let before = clock.now_ms() - retention.as_millis() as i64;
            match rt.block_on(store.expire_decisions(before)) {
                Ok(n) if n != Default::default() => {
                    tracing::debug!(
                        deleted = n.rows_deleted,
                        days_dropped = n.days_dropped,
                        "decisions past the retention removed"
                    )
                }
                Ok(_) => {}
                Err(e) => tracing::warn!(error = %e, "cannot delete old decisions"),
            }
            // Outcomes are kept exactly as long as the decisions they follow.
            if let Err(e) = rt.block_on(store.expire_outcomes(before)) {
                tracing::warn!(error = %e, "cannot delete old outcomes");
            }
        }
        if !drain(&mut appender, &mut rx, &mut batch) {
            return; // every sender is gone and the queue is empty
        }
        let appended = Instant::now();
        while rx.len() < FLUSH_ROWS && appended.elapsed() < flush_every && !*stop.borrow() {
            std::thread::sleep(FLUSH_TICK.min(flush_every));
        }
    }
}

/// Appends everything queued now, [`BATCH`] rows at a time, without waiting for more; false once the
/// queue is closed and empty.
fn drain(
    appender: &mut Appender,
    rx: &mut mpsc::Receiver<DecisionRow>,
    batch: &mut Vec<DecisionRow>,
) -> bool {
    loop {
        while batch.len() < BATCH {
            match rx.try_recv() {
                Ok(row) => batch.push(row),
                Err(mpsc::error::TryRecvError::Empty) => break,
                Err(mpsc::error::TryRecvError::Disconnected) => {
                    write(appender, batch);
                    return false;
                }
            }
        }
        if batch.is_empty() {
            return true;
        }
        let full = batch.len() == BATCH;
        write(appender, batch);
        if !full {
            return true;
        }
    }
}

/// The waits between the attempts of a failed append: a store that blips (a PostgreSQL failover, a busy
/// SQLite) keeps the rows; one that stays down costs this thread ~1 s per batch, never the request path
/// (meanwhile the bounded queue drops and counts what does not fit).
const RETRY_BACKOFF: [Duration; 3] = [
    Duration::from_millis(50),
    Duration::from_millis(200),
    Duration::from_millis(800),
];

/// Appends `batch` and empties it; a failed append is retried after each of [`RETRY_BACKOFF`]'s waits, then
/// dropped and counted (the log never holds up serving).
fn write(appender: &mut Appender, batch: &mut Vec<DecisionRow>) {
    if batch.is_empty() {
        return;
    }
    let appended = append_with_retry(
        |rows| appender.append(rows),
        batch,
        &RETRY_BACKOFF,
        std::thread::sleep,
    );
    match appended {
        Ok(()) => metrics::decisions_logged(batch.len()),
        Err(e) => {
            tracing::warn!(error = %e, rows = batch.len(), attempts = RETRY_BACKOFF.len() + 1,
                "cannot append decisions; dropped");
            metrics::decisions_dropped(batch.len());
        }
    }
    batch.clear();
}

/// `append(rows)`, tried again after each wait of `backoff` while it fails; the last error when every
/// attempt failed. Each retry is counted (`cac_decisions_append_retries_total`).
fn append_with_retry<E: std::fmt::Display>(
    mut append: impl FnMut(&[DecisionRow]) -> Result<(), E>,
    rows: &[DecisionRow],
    backoff: &[Duration],
    sleep: impl Fn(Duration),
) -> Result<(), E> {
    let mut waits = backoff.iter();
    loop {
        match append(rows) {
            Ok(()) => return Ok(()),
            Err(e) => match waits.next() {
                Some(&wait) => {
                    tracing::debug!(error = %e, ?wait, "decision append failed; retrying");
                    metrics::decisions_append_retried();
                    sleep(wait);
                }
                None => return Err(e),
            },
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn row(i: i64) -> DecisionRow {
        DecisionRow {
            decided_at_ms: 1_000 + i,
            request_id: format!("r{i}"),
            state_index: 0,
            vehicle_id: None,
            cell: 3,
            slot: 10,
            day: 1,
            feature_source: "live".into(),
            features_missing: 0,
            features_stale: 0,
            model_name: "m".into(),
            model_version: "v1".into(),
            probs: [0.1; cac_core::action::NUM_ACTIONS],
            action: 0,
            sampled: false,
            propensity: 0.1,
            shadow: None,
        }
    }

    /// The nice values of this process's threads called [`WRITER_THREAD`] (Linux's /proc).
    #[cfg(target_os = "linux")]
    fn writer_nice_values() -> Vec<i32> {
        std::fs::read_dir("/proc/self/task")
            .unwrap()
            .filter_map(|t| {
                let dir = t.ok()?.path();
                let comm = std::fs::read_to_string(dir.join("comm")).ok()?;
                (comm.trim() == WRITER_THREAD).then_some(())?;
                let stat = std::fs::read_to_string(dir.join("stat")).ok()?;
                // Fields after the parenthesised name: state is field 3, nice field 19.
                let after = stat.rsplit_once(')')?.1;
                after.split_whitespace().nth(16)?.parse().ok()
            })
            .collect()
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn the_writer_thread_yields_to_serving_and_writes_every_queued_row_before_it_stops() {
        let dir = tempfile::tempdir().unwrap();
        let url = format!("sqlite://{}", dir.path().join("d.sqlite").display());
        let store = Store::connect(&url).await.unwrap();
        let (stop, stop_rx) = watch::channel(false);
        let (log, task) = DecisionLog::start(
            store.clone(),
            (10_000, Duration::from_secs(3600), FLUSH_EVERY),
            stop_rx,
            Clock::wall(),
        );
        for i in 0..5_000 {
            log.record(row(i));
        }
        // The writer names itself and lowers its priority as it starts, which a loaded machine may not
        // have scheduled yet: wait for it (bounded) rather than race it.
        #[cfg(target_os = "linux")]
        {
            let deadline = std::time::Instant::now() + Duration::from_secs(10);
            while !writer_nice_values().contains(&WRITER_NICE)
                && std::time::Instant::now() < deadline
            {
                tokio::time::sleep(Duration::from_millis(10)).await;
            }
            assert!(
                writer_nice_values().contains(&WRITER_NICE),
                "{:?}",
                writer_nice_values()
            );
        }
        stop.send(true).unwrap();
        tokio::time::timeout(Duration::from_secs(10), task)
            .await
            .expect("the writer stops")
            .unwrap();
        let rows = store.decisions_between(0, i64::MAX).await.unwrap();
        assert_eq!(rows.len(), 5_000);
        // Bit-exact by promise: the log writes each row's floats as recorded.
        assert_eq!(rows[4_999], row(4_999));
    }

    #[test]
    fn a_failed_append_is_retried_with_backoff_before_it_is_dropped() {
        let rows = vec![row(1), row(2)];
        let waited = std::cell::RefCell::new(Vec::new());
        let sleep = |d| waited.borrow_mut().push(d);
        // Fails twice, then the store is back: nothing is lost.
        let mut calls = 0;
        let ok = append_with_retry(
            |r: &[DecisionRow]| {
                calls += 1;
                assert_eq!(r.len(), 2);
                if calls <= 2 {
                    Err("store busy")
                } else {
                    Ok(())
                }
            },
            &rows,
            &RETRY_BACKOFF,
            sleep,
        );
        assert!(ok.is_ok());
        assert_eq!(calls, 3);
        assert_eq!(*waited.borrow(), RETRY_BACKOFF[..2]);
        // Down for good: every wait is taken, then the last error comes back (the caller drops and counts).
        waited.borrow_mut().clear();
        let mut calls = 0;
        let err = append_with_retry(
            |_: &[DecisionRow]| {
                calls += 1;
                Err(format!("attempt {calls}"))
            },
            &rows,
            &RETRY_BACKOFF,
            sleep,
        );
        assert_eq!(err.unwrap_err(), "attempt 4");
        assert_eq!(*waited.borrow(), RETRY_BACKOFF);
    }
}
