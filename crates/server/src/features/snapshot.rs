//! The in-memory traffic snapshot the request path reads (never one database query per request), and the
//! background task that keeps it current from the store.
//!
//! A snapshot is the store's historical profile (reloaded only when an import bumps `profile_version`) plus
//! the newest live observation per (cell, slot, day) (read incrementally by write time). A lookup prefers a
//! live value younger than `max_live_age`, falls back to the profile when the live one is older (counted as
//! stale), and reports what it used. Beside them the snapshot holds the recent live events
//! ([`crate::features::events`]), which only a live schema (v3) reads, through planes of their own.
use std::cell::Cell as StdCell;
// Keys are packed integers of our own, so a fast non-keyed hash is safe; a request does 50 lookups.
use rustc_hash::FxHashMap as HashMap;
use std::sync::Arc;
use std::time::Duration;

use arc_swap::ArcSwap;
use tokio::sync::{watch, Notify};

use crate::features::bounds::TrafficBounds;
use crate::features::events::{store_key, EventsView, LiveEvents, EVENT_RETENTION};
use crate::features::persist::Kept;
use crate::features::static_rows::StaticRows;
use crate::ops::clock::Clock;
use crate::ops::metrics;
pub use crate::ops::types::FeatureSource;
use crate::store::{LiveRow, ProfileRow, Store, StoreError};
use cac_core::city::{Cell, TimeSlot, DAYS_PER_WEEK, SLOTS_PER_DAY};
use cac_core::features::{weekday_stand_ins, Traffic, TrafficLookup};

fn key(row: u32, col: u32, slot: u32, day: u32) -> u64 {
    ((row as u64) << 32) | ((col as u64) << 16) | ((slot as u64) << 3) | day as u64
}

/// (row, col, slot, day) of a key.
fn unkey(k: u64) -> (u32, u32, u32, u32) {
    (
        (k >> 32) as u32,
        ((k >> 16) & 0xffff) as u32,
        ((k >> 3) & 0x1fff) as u32,
        (k & 7) as u32,
    )
}

fn key_of(cell: Cell, t: TimeSlot) -> u64 {
    key(cell.row, cell.col, t.slot, t.day)
}

/// The most grid cells a profile is laid out for (a dense table of 16,384 cells is 0.5 GB); rows beyond
/// the grid they imply are dropped. The synthetic Shenzhen has 2,100.
const MAX_PROFILE_CELLS: usize = 16_384;
const TIMES_PER_WEEK: usize = (SLOTS_PER_DAY * DAYS_PER_WEEK) as usize;

/// The historical profile of one `profile_version`, and the ingestion bounds it implies. Dense, indexed by
/// (time of week, row, col) like the trainer's table: a v2 / v3 row reads 625 cells of it per request.
#[derive(Debug, Clone)]
pub struct Profile {
    /// Rows and columns of the grid the rows cover (the largest row and column seen, plus one).
    rows: usize,
    cols: usize,
    values: Vec<Traffic>,
    present: Vec<bool>,
    len: usize,
    bounds: TrafficBounds,
    /// The weekday whose rows answer for each weekday (`cac_core::features::weekday_stand_ins`): a profile
    /// of five weekdays still answers on a Sunday, as the trainer's and the evaluator's tables do.
    stand_in: [u32; DAYS_PER_WEEK as usize],
    pub version: i64,
    /// A live schema's profile planes, per time (`features::static_rows`).
    static_rows: StaticRows,
}

impl Default for Profile {
    fn default() -> Profile {
        Profile::from_rows(&[], 0)
    }
}

impl Profile {
    pub fn from_rows(rows: &[ProfileRow], version: i64) -> Profile {
        let mut seen = [false; DAYS_PER_WEEK as usize];
        let (mut n_rows, mut n_cols) = (0usize, 0usize);
        for r in rows {
            if let Some(s) = seen.get_mut(r.day as usize) {
                *s = true;
            }
            n_rows = n_rows.max(r.row as usize + 1);
            n_cols = n_cols.max(r.col as usize + 1);
        }
        if n_rows * n_cols > MAX_PROFILE_CELLS {
            tracing::warn!(
                rows = n_rows,
                cols = n_cols,
                "profile grid too large; keeping its first cells"
            );
            n_cols = n_cols.min(MAX_PROFILE_CELLS);
            n_rows = (MAX_PROFILE_CELLS / n_cols).min(n_rows);
        }
        let mut p = Profile {
            rows: n_rows,
            cols: n_cols,
            values: vec![[0.0; 4]; TIMES_PER_WEEK * n_rows * n_cols],
            present: vec![false; TIMES_PER_WEEK * n_rows * n_cols],
            len: 0,
            bounds: TrafficBounds::from_profile(rows),
            stand_in: weekday_stand_ins(seen),
            version,
            static_rows: StaticRows::default(),
        };
        for r in rows {
            if let Some(i) = p.index(r.row, r.col, r.slot, r.day) {
                p.len += usize::from(!p.present[i]);
                p.values[i] = r.traffic;
                p.present[i] = true;
            }
        }
        p
    }

    fn index(&self, row: u32, col: u32, slot: u32, day: u32) -> Option<usize> {
        let (row, col) = (row as usize, col as usize);
        (row < self.rows && col < self.cols && slot < SLOTS_PER_DAY && day < DAYS_PER_WEEK)
            .then(|| ((day * SLOTS_PER_DAY + slot) as usize * self.rows + row) * self.cols + col)
    }

    /// The profile's row for (cell, slot, day), read through the weekday stand-ins.
    fn get(&self, cell: Cell, t: TimeSlot) -> Option<Traffic> {
        let day = self.stand_in[t.day as usize % DAYS_PER_WEEK as usize];
        let i = self.index(cell.row, cell.col, t.slot, day)?;
        self.present[i].then_some(self.values[i])
    }

    /// The profile as rows again (for the copy on local disk).
    pub fn rows(&self) -> Vec<ProfileRow> {
        let cells = self.rows * self.cols;
        (0..self.values.len())
            .filter(|&i| self.present[i])
            .map(|i| {
                let (time, cell) = (i / cells.max(1), i % cells.max(1));
                ProfileRow {
                    row: (cell / self.cols) as u32,
                    col: (cell % self.cols) as u32,
                    slot: time as u32 % SLOTS_PER_DAY,
                    day: time as u32 / SLOTS_PER_DAY,
                    traffic: self.values[i],
                }
            })
            .collect()
    }

    /// What a live observation's channels may hold.
    pub fn bounds(&self) -> &TrafficBounds {
        &self.bounds
    }

    /// A live schema's profile planes of this profile, kept per time.
    pub fn static_rows(&self) -> &StaticRows {
        &self.static_rows
    }

    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }
}

#[derive(Debug, Clone, Copy)]
struct LiveEntry {
    event_time_ms: i64,
    values: [Option<f32>; 4],
}

/// The newest live observation per (cell, slot, day).
#[derive(Debug, Clone, Default)]
pub struct LiveMap(HashMap<u64, LiveEntry>);

impl LiveMap {
    pub fn from_rows<'a>(rows: impl IntoIterator<Item = &'a LiveRow>) -> LiveMap {
        let mut m = LiveMap::default();
        m.merge(rows);
        m
    }

    /// Keeps, per key, the row with the newest event time (merging the same rows twice changes nothing). A
    /// non-finite value (a row written around the server's validation) counts as not observed.
    pub fn merge<'a>(&mut self, rows: impl IntoIterator<Item = &'a LiveRow>) {
        for r in rows {
            let k = key(r.row, r.col, r.slot, r.day);
            let e = LiveEntry {
                event_time_ms: r.event_time_ms,
                values: r.values.map(|v| v.filter(|x| x.is_finite())),
            };
            match self.0.get(&k) {
                Some(old) if old.event_time_ms >= e.event_time_ms => {}
                _ => {
                    self.0.insert(k, e);
                }
            }
        }
    }

    /// The entries as rows again (for the copy on local disk).
    pub fn rows(&self) -> Vec<LiveRow> {
        self.0
            .iter()
            .map(|(&k, e)| {
                let (row, col, slot, day) = unkey(k);
                LiveRow {
                    row,
                    col,
                    slot,
                    day,
                    event_time_ms: e.event_time_ms,
                    values: e.values,
                }
            })
            .collect()
    }

    /// Drops entries whose event is older than `min_event_ms`.
    pub fn expire(&mut self, min_event_ms: i64) {
        self.0.retain(|_, e| e.event_time_ms >= min_event_ms);
    }

    /// The oldest event time held.
    fn oldest_event_ms(&self) -> Option<i64> {
        self.0.values().map(|e| e.event_time_ms).min()
    }

    pub fn len(&self) -> usize {
        self.0.len()
    }

    pub fn is_empty(&self) -> bool {
        self.0.is_empty()
    }
}

/// Where one neighbourhood cell's traffic came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Origin {
    Live,
    Profile,
    /// A live value existed but was older than the live age limit; the profile (if any) was used.
    StaleProfile,
    /// A live value existed but was too old and there was no profile either.
    StaleMissing,
    Missing,
}

/// Traffic per (cell, slot, day); cells without an entry count as missing.
#[derive(Debug, Clone)]
pub struct TrafficSnapshot {
    profile: Arc<Profile>,
    live: Arc<LiveMap>,
    events: Arc<LiveEvents>,
    max_live_age_ms: i64,
    pub source: &'static str,
}

impl Default for TrafficSnapshot {
    fn default() -> Self {
        TrafficSnapshot::empty()
    }
}

impl TrafficSnapshot {
    pub fn empty() -> TrafficSnapshot {
        TrafficSnapshot {
            profile: Arc::new(Profile::default()),
            live: Arc::new(LiveMap::default()),
            events: Arc::new(LiveEvents::default()),
            max_live_age_ms: 900_000,
            source: "none",
        }
    }

    pub fn new(
        profile: Arc<Profile>,
        live: Arc<LiveMap>,
        max_live_age: Duration,
        source: &'static str,
    ) -> Self {
        TrafficSnapshot {
            profile,
            live,
            events: Arc::new(LiveEvents::default()),
            max_live_age_ms: max_live_age.as_millis() as i64,
            source,
        }
    }

    /// The same snapshot with `events` as its live events.
    pub fn with_events(mut self, events: Arc<LiveEvents>) -> TrafficSnapshot {
        self.events = events;
        self
    }

    /// The live events as a request at server time `now_ms` reads them (a feed silent for longer than the
    /// live age limit reads as unknown).
    pub fn events(&self, now_ms: i64) -> EventsView<'_> {
        self.events.view(now_ms, self.max_live_age_ms)
    }

    pub fn events_len(&self) -> usize {
        self.events.len()
    }

    pub fn profile(&self) -> &Arc<Profile> {
        &self.profile
    }

    pub fn live(&self) -> &Arc<LiveMap> {
        &self.live
    }

    /// A snapshot of what was kept on local disk.
    pub fn from_kept(kept: &Kept, max_live_age: Duration, source: &'static str) -> TrafficSnapshot {
        TrafficSnapshot::new(
            Arc::new(Profile::from_rows(&kept.profile, kept.profile_version)),
            Arc::new(LiveMap::from_rows(&kept.live)),
            max_live_age,
            source,
        )
        .with_events(Arc::new(LiveEvents::from_kept(kept.events.clone())))
    }

    /// Profile entries.
    pub fn len(&self) -> usize {
        self.profile.len()
    }

    pub fn is_empty(&self) -> bool {
        self.profile.is_empty() && self.live.is_empty()
    }

    pub fn live_len(&self) -> usize {
        self.live.len()
    }

    /// The traffic of (cell, slot, day) as of `now_ms`, and where it came from.
    pub fn lookup(&self, cell: Cell, t: TimeSlot, now_ms: i64) -> (Option<Traffic>, Origin) {
        let k = key_of(cell, t);
        let profile = self.profile.get(cell, t);
        match self.live.0.get(&k) {
            Some(l) if now_ms - l.event_time_ms <= self.max_live_age_ms => {
                let base = profile.unwrap_or([0.0; 4]);
                let v = std::array::from_fn(|i| l.values[i].unwrap_or(base[i]));
                (Some(v), Origin::Live)
            }
            Some(_) => match profile {
                Some(p) => (Some(p), Origin::StaleProfile),
                None => (None, Origin::StaleMissing),
            },
            None => match profile {
                Some(p) => (Some(p), Origin::Profile),
                None => (None, Origin::Missing),
            },
        }
    }

    /// A lookup for one request at `now_ms` that tallies what it used.
    pub fn view(&self, now_ms: i64) -> SnapshotView<'_> {
        SnapshotView {
            snapshot: self,
            now_ms,
            profile_only: false,
            live: StdCell::new(0),
            profile: StdCell::new(0),
            stale: StdCell::new(0),
        }
    }

    /// [`TrafficSnapshot::view`] that reads the profile alone, never a live observation: what a live schema's
    /// profile planes hold (they were trained on the train days' means; live signals have planes of their own).
    pub fn profile_view(&self, now_ms: i64) -> SnapshotView<'_> {
        SnapshotView {
            profile_only: true,
            ..self.view(now_ms)
        }
    }
}

/// One request's view of a snapshot: a [`TrafficLookup`] that counts live, profile and stale cells.
pub struct SnapshotView<'a> {
    snapshot: &'a TrafficSnapshot,
    now_ms: i64,
    profile_only: bool,
    live: StdCell<u32>,
    profile: StdCell<u32>,
    stale: StdCell<u32>,
}

impl SnapshotView<'_> {
    pub fn stale(&self) -> u32 {
        self.stale.get()
    }

    /// Where the values looked up so far came from.
    pub fn source(&self) -> FeatureSource {
        match (self.live.get() > 0, self.profile.get() > 0) {
            (true, false) => FeatureSource::Live,
            (false, true) => FeatureSource::Profile,
            (true, true) => FeatureSource::Mixed,
            (false, false) => FeatureSource::None,
        }
    }
}

impl TrafficLookup for SnapshotView<'_> {
    fn traffic(&self, cell: Cell, t: TimeSlot) -> Option<Traffic> {
        let (v, origin) = if self.profile_only {
            let p = self.snapshot.profile.get(cell, t);
            (
                p,
                if p.is_some() {
                    Origin::Profile
                } else {
                    Origin::Missing
                },
            )
        } else {
            self.snapshot.lookup(cell, t, self.now_ms)
        };
        let bump = |c: &StdCell<u32>| c.set(c.get() + 1);
        match origin {
            Origin::Live => bump(&self.live),
            Origin::Profile => bump(&self.profile),
            Origin::StaleProfile => {
                bump(&self.stale);
                bump(&self.profile)
            }
            Origin::StaleMissing => bump(&self.stale),
            Origin::Missing => {}
        }
        v
    }
}

/// Re-read this much of the live table's write history on every refresh, so rows committed slightly out of
/// order (or by a server whose clock lags) are not missed. The events table is re-read only when the store
/// holds a row of that stretch the snapshot has not merged (a count says so: [`FeedCursor::recent_events`]).
const OVERLAP_MS: i64 = 30_000;
/// Every this many refreshes the live table is read in full (heals anything the overlap missed).
const FULL_RELOAD_EVERY: u64 = 300;
/// Every this many refreshes, live rows older than the retention are deleted from the store and the
/// snapshot, so that an ingestion flood cannot grow memory and refresh time without bound.
const EXPIRE_EVERY: u64 = 10;
/// Every this many successful refreshes the snapshot is written to local disk (when configured).
const PERSIST_EVERY: u64 = 30;

#[derive(Default)]
struct FeedCursor {
    /// Newest `received_ms` seen; None before the first (full) load.
    received_ms: Option<i64>,
    /// The same for the live events.
    events_received_ms: Option<i64>,
    /// The store key ([`crate::features::events::store_key`]) and write time of every event merged that was
    /// written within [`OVERLAP_MS`] of the newest: when the store counts as many rows in that stretch, none
    /// arrived late and the refresh reads only newer ones (an hour of events takes ~40 ms to read again on
    /// SQLite, the count well under one; BENCHMARKS.md).
    recent_events: HashMap<u64, i64>,
    /// Event rows read from the store, all refreshes together.
    event_rows_read: u64,
    refreshes: u64,
}

/// The current snapshot, refreshed from the store by [`TrafficFeed::run`]: the profile when its version
/// changes, and live rows written since the last refresh (merged, newest event time wins).
pub struct TrafficFeed {
    store: Store,
    current: ArcSwap<TrafficSnapshot>,
    max_live_age: Duration,
    wake: Notify,
    cursor: tokio::sync::Mutex<FeedCursor>,
    health: std::sync::Mutex<FeedHealth>,
    /// Where the snapshot is kept on local disk (started from when the store is down at start).
    persist_to: Option<std::path::PathBuf>,
    /// Set when the feed started from the disk copy: the store's migrations have not run yet.
    unmigrated: std::sync::atomic::AtomicBool,
    /// "Now" for expiry (and for everyone who asks the feed: the request path reads the same clock).
    clock: Clock,
}

/// How the last refreshes went: what readiness reports as *degraded* (serving a snapshot the store could
/// not refresh).
#[derive(Debug, Clone, Default)]
pub struct FeedHealth {
    /// When the snapshot last refreshed from the store.
    pub last_ok: Option<std::time::Instant>,
    /// The error of the last refresh, when it failed.
    pub last_error: Option<String>,
}

impl TrafficFeed {
    fn new(
        store: Store,
        max_live_age: Duration,
        persist_to: Option<std::path::PathBuf>,
        first: TrafficSnapshot,
        clock: Clock,
    ) -> TrafficFeed {
        TrafficFeed {
            store,
            current: ArcSwap::from_pointee(first),
            max_live_age,
            wake: Notify::new(),
            cursor: Default::default(),
            health: Default::default(),
            persist_to,
            unmigrated: Default::default(),
            clock,
        }
    }

    /// Builds the first snapshot from the store; fails when the store cannot be read. With `persist_to`,
    /// the snapshot is kept there on local disk ([`crate::features::persist`]).
    pub async fn start(
        store: Store,
        max_live_age: Duration,
        persist_to: Option<std::path::PathBuf>,
        clock: Clock,
    ) -> Result<Arc<TrafficFeed>, StoreError> {
        let feed = Arc::new(Self::new(
            store,
            max_live_age,
            persist_to,
            TrafficSnapshot::empty(),
            clock,
        ));
        feed.refresh().await?;
        feed.persist().await;
        Ok(feed)
    }

    /// Starts from `snapshot` (the copy on local disk) with a store that is down (`store` connects lazily):
    /// degraded, serving that snapshot, until a refresh reaches the store (which then migrates it first).
    pub fn start_degraded(
        store: Store,
        max_live_age: Duration,
        persist_to: Option<std::path::PathBuf>,
        snapshot: TrafficSnapshot,
        why: String,
        clock: Clock,
    ) -> Arc<TrafficFeed> {
        let feed = Self::new(store, max_live_age, persist_to, snapshot, clock);
        feed.unmigrated
            .store(true, std::sync::atomic::Ordering::Release);
        feed.health.lock().unwrap().last_error = Some(why);
        Arc::new(feed)
    }

    /// Writes the current snapshot to local disk (atomically, off the async runtime), when configured.
    pub async fn persist(&self) {
        let Some(path) = self.persist_to.clone() else {
            return;
        };
        let snap = self.snapshot();
        let written = tokio::task::spawn_blocking(move || {
            let kept = Kept {
                profile_version: snap.profile.version,
                profile: snap.profile.rows(),
                live: snap.live.rows(),
                events: snap.events.kept(),
            };
            crate::features::persist::write(&path, &kept)
        })
        .await;
        match written {
            Ok(Ok(())) => {}
            Ok(Err(e)) => {
                tracing::warn!(error = %e, "cannot keep the traffic snapshot on local disk")
            }
            Err(e) => tracing::warn!(error = %e, "snapshot persistence task failed"),
        }
    }

    /// How long live rows are kept: two live age limits, so that a value that aged past the limit is
    /// reported as stale for a while before it is deleted.
    pub fn retention(&self) -> Duration {
        self.max_live_age * 2
    }

    pub fn health(&self) -> FeedHealth {
        self.health.lock().unwrap().clone()
    }

    pub fn snapshot(&self) -> Arc<TrafficSnapshot> {
        self.current.load_full()
    }

    pub fn store(&self) -> &Store {
        &self.store
    }

    /// The server's clock ([`Clock`]).
    pub fn clock(&self) -> &Clock {
        &self.clock
    }

    /// Asks the refresh task to reload now (after an ingest, so this server sees its own writes at once).
    pub fn poke(&self) {
        self.wake.notify_one();
    }

    /// Reloads what changed and swaps the new snapshot in (and records how it went).
    pub async fn refresh(&self) -> Result<(), StoreError> {
        let res = self.reload().await;
        let mut health = self.health.lock().unwrap();
        match &res {
            Ok(()) => {
                health.last_ok = Some(std::time::Instant::now());
                health.last_error = None;
            }
            Err(e) => health.last_error = Some(e.to_string()),
        }
        res
    }

    async fn reload(&self) -> Result<(), StoreError> {
        let mut cursor = self.cursor.lock().await;
        if self.unmigrated.load(std::sync::atomic::Ordering::Acquire) {
            self.store.migrate().await?;
            self.unmigrated
                .store(false, std::sync::atomic::Ordering::Release);
            tracing::info!("traffic store reachable again; leaving the snapshot from local disk");
        }
        let old = self.current.load_full();
        let version = self.store.profile_version().await?;
        let profile = if version != old.profile.version {
            let rows = self.store.load_profile().await?;
            tracing::info!(version, rows = rows.len(), "traffic profile loaded");
            Arc::new(Profile::from_rows(&rows, version))
        } else {
            old.profile.clone()
        };
        let oldest_kept = self.clock.now_ms() - self.retention().as_millis() as i64;
        let expire = cursor.refreshes % EXPIRE_EVERY == 0;
        if expire {
            let gone = self.store.expire_live(oldest_kept).await?;
            metrics::live_rows_expired(gone);
        }
        let since = match cursor.received_ms {
            Some(r) if cursor.refreshes % FULL_RELOAD_EVERY != 0 => r - OVERLAP_MS,
            _ => i64::MIN,
        };
        let full = since == i64::MIN;
        let rows = self.store.load_live_received_since(since).await?;
        let newest = rows.iter().map(|(_, r)| *r).max();
        let outdated = |m: &LiveMap| expire && m.oldest_event_ms().is_some_and(|t| t < oldest_kept);
        let live = if full {
            let mut m = LiveMap::from_rows(rows.iter().map(|(r, _)| r));
            m.expire(oldest_kept);
            Arc::new(m)
        } else if rows.is_empty() && !outdated(&old.live) {
            old.live.clone()
        } else {
            let mut m = LiveMap::clone(&old.live);
            m.merge(rows.iter().map(|(r, _)| r));
            m.expire(oldest_kept);
            Arc::new(m)
        };
        cursor.received_ms = advance(cursor.received_ms, newest);
        let events = self.reload_events(&mut cursor, &old, expire).await?;
        cursor.refreshes += 1;
        let snap = TrafficSnapshot::new(profile, live, self.max_live_age, self.store.backend())
            .with_events(events);
        metrics::snapshot_refreshed(snap.len(), snap.live_len());
        self.current.store(Arc::new(snap));
        Ok(())
    }

    /// The live events after this refresh: those written since the last look (with the same overlap and
    /// periodic full reload as the observations), merged into the previous ones; with `expire`, the store's
    /// events past [`EVENT_RETENTION`] are deleted.
    async fn reload_events(
        &self,
        cursor: &mut FeedCursor,
        old: &TrafficSnapshot,
        expire: bool,
    ) -> Result<Arc<LiveEvents>, StoreError> {
        if expire {
            let oldest = self.clock.now_ms() - EVENT_RETENTION.as_millis() as i64;
            self.store.expire_events(oldest).await?;
        }
        let since = match cursor.events_received_ms {
            Some(r) if cursor.refreshes % FULL_RELOAD_EVERY != 0 => {
                let from = r - OVERLAP_MS;
                cursor.recent_events.retain(|_, received| *received >= from);
                let held = cursor.recent_events.len() as u64;
                let stored = self.store.count_events_received_between(from, r).await?;
                // Every held row lies in `from ..= r`; a different count means one came late (or was
                // deleted): read the whole stretch again, as a refresh without the count would.
                if stored == held {
                    r + 1
                } else {
                    from
                }
            }
            _ => {
                cursor.recent_events.clear();
                i64::MIN
            }
        };
        let mut rows = self.store.load_events_received_since(since).await?;
        cursor.event_rows_read += rows.len() as u64;
        metrics::event_rows_read(rows.len());
        cursor
            .recent_events
            .extend(rows.iter().map(|(r, received)| (store_key(r), *received)));
        // In write order: a gap longer than the live age limit between two writes restarts the feed.
        rows.sort_by_key(|(_, received)| *received);
        cursor.events_received_ms = advance(
            cursor.events_received_ms,
            rows.iter().map(|(_, r)| *r).max(),
        );
        let silence = self.max_live_age.as_millis() as i64;
        Ok(if since == i64::MIN {
            let mut e = LiveEvents::default();
            e.merge(&rows, silence);
            Arc::new(e)
        } else if rows.is_empty() {
            old.events.clone()
        } else {
            let mut e = LiveEvents::clone(&old.events);
            e.merge(&rows, silence);
            Arc::new(e)
        })
    }

    /// Refreshes every `interval` (or when poked) until `shutdown` turns true. A failed refresh keeps the old
    /// snapshot serving and is logged and counted.
    pub async fn run(self: Arc<Self>, interval: Duration, mut shutdown: watch::Receiver<bool>) {
        let mut persisted = 0u64;
        loop {
            tokio::select! {
                _ = tokio::time::sleep(interval) => {}
                _ = self.wake.notified() => {}
                _ = shutdown.changed() => {}
            }
            if *shutdown.borrow() {
                return;
            }
            match self.refresh().await {
                Ok(()) => {
                    persisted += 1;
                    if persisted % PERSIST_EVERY == 0 {
                        self.persist().await;
                    }
                }
                Err(e) => {
                    metrics::snapshot_refresh_failed();
                    tracing::warn!(error = %e, "traffic snapshot refresh failed; serving the previous snapshot");
                }
            }
        }
    }
}

/// A write-time cursor moved to the newest row read (0 once a first load found nothing).
fn advance(cursor: Option<i64>, newest: Option<i64>) -> Option<i64> {
    match (cursor, newest) {
        (Some(a), Some(b)) => Some(a.max(b)),
        (a, b) => a.or(b).or(Some(0)),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[tokio::test]
    async fn a_refresh_reads_the_events_overlap_again_only_when_a_row_came_late() {
        use crate::store::events::EventRow;
        use cac_core::live::EventKind;
        let dir = tempfile::tempdir().unwrap();
        let url = format!("sqlite://{}", dir.path().join("feed.sqlite").display());
        let store = Store::connect(&url).await.unwrap();
        let clock = Clock::wall();
        let now = clock.now_ms();
        let event = |col: u32, ms: i64| EventRow {
            kind: EventKind::Pickup,
            row: 1,
            col,
            event_time_ms: ms,
            vehicle_id: String::new(),
            slot: ms / 300_000,
        };
        let first: Vec<EventRow> = (0..20).map(|c| event(c, now - 60_000)).collect();
        store.insert_events(&first, now).await.unwrap();
        let feed = TrafficFeed::start(store.clone(), Duration::from_secs(900), None, clock)
            .await
            .unwrap();
        let read = || async { feed.cursor.lock().await.event_rows_read };
        assert_eq!(read().await, 20);
        assert_eq!(feed.snapshot().events_len(), 20);
        feed.refresh().await.unwrap();
        feed.refresh().await.unwrap();
        assert_eq!(
            read().await,
            20,
            "nothing new, nothing late: nothing read again"
        );
        store
            .insert_events(&[event(30, now - 30_000)], now + 5)
            .await
            .unwrap();
        feed.refresh().await.unwrap();
        assert_eq!(read().await, 21, "a newer row alone");
        // A row written earlier than the newest merged one (a replica whose clock lags): the count finds it
        // and the overlap is read again.
        store
            .insert_events(&[event(31, now - 30_000)], now - 10_000)
            .await
            .unwrap();
        feed.refresh().await.unwrap();
        assert_eq!(read().await, 21 + 22, "the whole overlap, once");
        assert_eq!(feed.snapshot().events_len(), 22);
        feed.refresh().await.unwrap();
        assert_eq!(read().await, 43);
        store.close().await;
    }

    fn live(row: u32, t_ms: i64, demand: f32) -> LiveRow {
        LiveRow {
            row,
            col: 0,
            slot: 1,
            day: 2,
            event_time_ms: t_ms,
            values: [Some(demand), None, None, None],
        }
    }

    #[test]
    fn fresh_live_wins_stale_falls_back_to_profile() {
        let profile = Profile::from_rows(
            &[ProfileRow {
                row: 0,
                col: 0,
                slot: 1,
                day: 2,
                traffic: [1.0, 2.0, 3.0, 4.0],
            }],
            1,
        );
        let snap = TrafficSnapshot::new(
            Arc::new(profile),
            Arc::new(LiveMap::from_rows(&[
                live(0, 10_000, 9.0),
                live(0, 5_000, 7.0),
                live(1, 10_000, 5.0),
            ])),
            Duration::from_secs(60),
            "test",
        );
        let t = TimeSlot { slot: 1, day: 2 };
        let c0 = Cell { row: 0, col: 0 };
        let c1 = Cell { row: 1, col: 0 };
        // Newest live value, unobserved channels from the profile.
        assert_eq!(
            snap.lookup(c0, t, 20_000),
            (Some([9.0, 2.0, 3.0, 4.0]), Origin::Live)
        );
        assert_eq!(
            snap.lookup(c0, t, 100_000),
            (Some([1.0, 2.0, 3.0, 4.0]), Origin::StaleProfile)
        );
        assert_eq!(
            snap.lookup(c1, t, 20_000),
            (Some([5.0, 0.0, 0.0, 0.0]), Origin::Live)
        );
        assert_eq!(snap.lookup(c1, t, 100_000), (None, Origin::StaleMissing));
        let view = snap.view(100_000);
        let _ = view.traffic(c0, t);
        let _ = view.traffic(c1, t);
        assert_eq!((view.stale(), view.source().as_str()), (2, "profile"));
    }

    #[test]
    fn the_dense_profile_answers_its_rows_and_nothing_else_and_round_trips() {
        let row = |row, col, slot, day, v| ProfileRow {
            row,
            col,
            slot,
            day,
            traffic: [v, 1.0, 2.0, 3.0],
        };
        let rows = vec![
            row(0, 0, 0, 0, 1.0),
            row(2, 5, 287, 6, 2.0),
            row(1, 3, 100, 3, 3.0),
        ];
        let p = Profile::from_rows(&rows, 4);
        assert_eq!(p.len(), 3);
        let at = |row, col, slot, day| p.get(Cell { row, col }, TimeSlot { slot, day });
        assert_eq!(at(2, 5, 287, 6).map(|t| t[0]), Some(2.0));
        assert_eq!(at(1, 3, 100, 3).map(|t| t[0]), Some(3.0));
        // Inside the grid but without a row, or outside it.
        assert_eq!(at(1, 3, 101, 3), None);
        assert_eq!(at(3, 0, 0, 0), None);
        assert_eq!(at(0, 6, 0, 0), None);
        let mut back = p.rows();
        back.sort_by_key(|r| (r.day, r.slot, r.row, r.col));
        let mut want = rows.clone();
        want.sort_by_key(|r| (r.day, r.slot, r.row, r.col));
        assert_eq!(back, want);
    }

    #[test]
    fn a_weekday_the_profile_never_saw_reads_its_stand_in_as_the_trainer_does() {
        let row = |day| ProfileRow {
            row: 0,
            col: 0,
            slot: 1,
            day,
            traffic: [day as f32, 2.0, 3.0, 4.0],
        };
        // Monday to Friday only, as a five-day data set's train days.
        let rows: Vec<ProfileRow> = (0..5).map(row).collect();
        let snap = TrafficSnapshot::new(
            Arc::new(Profile::from_rows(&rows, 1)),
            Arc::new(LiveMap::from_rows(&[])),
            Duration::from_secs(60),
            "test",
        );
        let c = Cell { row: 0, col: 0 };
        let at = |day| snap.lookup(c, TimeSlot { slot: 1, day }, 0);
        assert_eq!(at(2), (Some([2.0, 2.0, 3.0, 4.0]), Origin::Profile));
        // Saturday reads Friday, Sunday Monday: the rule of `cac_core::features::weekday_stand_ins`.
        assert_eq!(at(5), (Some([4.0, 2.0, 3.0, 4.0]), Origin::Profile));
        assert_eq!(at(6), (Some([0.0, 2.0, 3.0, 4.0]), Origin::Profile));
        // The same table in the trainer's form answers the same.
        let city = cac_core::city::fixtures::tiny_city_blocking(vec![]);
        let mut table = cac_core::tables::TrafficTable::zeros(&city);
        for r in &rows {
            let s = cac_core::tables::state_index(
                &city,
                &c,
                TimeSlot {
                    slot: 1,
                    day: r.day,
                },
            ) as usize;
            table.observed[s] = 1;
            table.traffic[s * 4..s * 4 + 4].copy_from_slice(&r.traffic);
        }
        let table = cac_core::tables::TrafficTable::new(
            table.num_cells,
            table.cols,
            table.traffic,
            table.observed,
        );
        for day in 0..7 {
            assert_eq!(
                table.traffic(c, TimeSlot { slot: 1, day }),
                at(day).0,
                "day {day}"
            );
        }
    }
}
