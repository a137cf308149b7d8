//! The live events the request path reads (schema v3's windows, `cac_core::live`): the store's recent events
//! in one [`LiveTally`], merged incrementally (an event read twice counts once: refreshes re-read an overlap),
//! dropped once no window can reach them, and the feed's coverage. The feed covers from the oldest slot it
//! has held since it last began, and only while events keep arriving: after a silence longer than the live age
//! limit its windows read as unknown, and it begins again with the next event. "No events in a covered
//! window" is then a quiet street, never a feed that is down.
//!
//! A request reads 25 cells' windows, 300 slot counts; they change only when events do, so the snapshot
//! keeps them per slot ([`WindowTable`], built on the first request of a slot with `cac_core::live::windows`
//! itself: the values are the ones computed, bit for bit).
use std::hash::{Hash, Hasher};
use std::sync::Arc;

use arc_swap::ArcSwapOption;
use rustc_hash::{FxHashMap as HashMap, FxHashSet as HashSet, FxHasher};

use crate::store::events::EventRow;
use cac_core::city::Cell;
use cac_core::live::{
    self, CellWindows, EventKind, LiveLookup, LiveTally, SlotCounts, TallyParts, MAX_WINDOW_SLOTS,
};

/// How long the store keeps an event: the longest window and the slot in progress.
pub const EVENT_RETENTION: std::time::Duration =
    std::time::Duration::from_secs((MAX_WINDOW_SLOTS as u64 + 1) * 300);

/// A cell as the tally keys it here: by row and column (the snapshot serves whichever model's city).
fn cell_key(row: u32, col: u32) -> u32 {
    (row << 16) | (col & 0xffff)
}

fn cell_of_key(key: u32) -> Cell {
    Cell {
        row: key >> 16,
        col: key & 0xffff,
    }
}

/// The windows at absolute slot `now`, with the feed covering from `since`, of every cell that has events
/// they reach; any other cell's windows are all zero (covered, quiet).
#[derive(Debug)]
pub struct WindowTable {
    now: i64,
    since: i64,
    cells: HashMap<u32, CellWindows>,
}

/// The snapshot's newest [`WindowTable`]. Events are immutable once a snapshot holds them (a refresh that
/// merges new ones makes a new [`LiveEvents`]), so a clone starts empty.
#[derive(Debug, Default)]
struct WindowCache(ArcSwapOption<WindowTable>);

impl Clone for WindowCache {
    fn clone(&self) -> Self {
        WindowCache::default()
    }
}

/// A hash of an event's store key (kind, cell, event time, vehicle): the store holds one row per key.
pub fn store_key(r: &EventRow) -> u64 {
    hash_of((r.kind.name(), r.row, r.col, r.event_time_ms, &r.vehicle_id))
}

fn hash_of(v: impl Hash) -> u64 {
    let mut h = FxHasher::default();
    v.hash(&mut h);
    h.finish()
}

#[derive(Debug, Clone, Default)]
pub struct LiveEvents {
    tally: LiveTally,
    /// Each pickup and drop-off held (a hash of its store key) -> its slot.
    seen: HashMap<u64, i64>,
    newest_slot: Option<i64>,
    /// Write time of the newest event merged (the server clock).
    last_received_ms: Option<i64>,
    windows: WindowCache,
}

/// [`LiveEvents`] as a file holds them (the snapshot kept on local disk): the tally, what was merged, and
/// when, so that a server started from the file reads the same windows (or, its feed silent for too long,
/// none) and would merge the store's events into it as into the original.
#[derive(Debug, Clone, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct KeptEvents {
    tally: TallyParts,
    /// (store key hash, slot) of each pickup and drop-off held, sorted.
    seen: Vec<(u64, i64)>,
    newest_slot: Option<i64>,
    last_received_ms: Option<i64>,
}

impl LiveEvents {
    /// What a file keeps of these events.
    pub fn kept(&self) -> KeptEvents {
        let mut seen: Vec<_> = self.seen.iter().map(|(&k, &s)| (k, s)).collect();
        seen.sort_unstable();
        KeptEvents {
            tally: self.tally.to_parts(),
            seen,
            newest_slot: self.newest_slot,
            last_received_ms: self.last_received_ms,
        }
    }

    /// The events a file kept.
    pub fn from_kept(kept: KeptEvents) -> LiveEvents {
        LiveEvents {
            tally: LiveTally::from_parts(kept.tally),
            seen: kept.seen.into_iter().collect(),
            newest_slot: kept.newest_slot,
            last_received_ms: kept.last_received_ms,
            windows: WindowCache::default(),
        }
    }

    /// Merges events with their write times; `silence_ms` is the live age limit after which the feed counts
    /// as having stopped (and begins again with these events).
    pub fn merge<'a>(
        &mut self,
        rows: impl IntoIterator<Item = &'a (EventRow, i64)>,
        silence_ms: i64,
    ) {
        for (r, received) in rows {
            let restarted = self
                .last_received_ms
                .is_none_or(|last| received - last > silence_ms);
            // A late (backfilled) event extends a running feed back to its slot.
            let earlier = self.tally.feed_start().is_some_and(|s| r.slot < s);
            if restarted || earlier {
                self.tally.set_feed_since(Some(r.slot));
            }
            self.last_received_ms = Some(
                self.last_received_ms
                    .map_or(*received, |l| l.max(*received)),
            );
            self.newest_slot = Some(self.newest_slot.map_or(r.slot, |n| n.max(r.slot)));
            let cell = cell_key(r.row, r.col);
            match r.kind {
                EventKind::Vacant => {
                    self.tally
                        .vacant(hash_of(&r.vehicle_id), cell, r.slot, r.event_time_ms)
                }
                kind => {
                    if self.seen.insert(store_key(r), r.slot).is_some() {
                        continue;
                    }
                    if kind == EventKind::Pickup {
                        self.tally.pickup(cell, r.slot);
                    } else {
                        self.tally.dropoff(cell, r.slot);
                    }
                }
            }
        }
        self.expire();
        self.windows = WindowCache::default();
    }

    /// The windows at `now` of a feed covering from `since`: the kept table when it is for them, else a new
    /// one (kept for the next request).
    fn table(&self, now: i64, since: i64) -> Arc<WindowTable> {
        if let Some(t) = self.windows.0.load_full() {
            if t.now == now && t.since == since {
                return t;
            }
        }
        // `live::windows` reads the view's slot counts, never its kept windows.
        let counts = EventsView {
            events: self,
            feed_since: Some(since),
            table: Default::default(),
        };
        let reached = |slot: i64| slot >= since.max(now - MAX_WINDOW_SLOTS) && slot < now;
        let keys: HashSet<u32> = self
            .tally
            .entries()
            .filter(|&((_, slot), _)| reached(slot))
            .map(|((key, _), _)| key)
            .collect();
        let cells = keys
            .into_iter()
            .map(|key| (key, live::windows(&counts, cell_of_key(key), now)))
            .collect();
        let t = Arc::new(WindowTable { now, since, cells });
        self.windows.0.store(Some(t.clone()));
        t
    }

    /// Drops the slots no window of a state at the newest event's slot reaches.
    fn expire(&mut self) {
        let Some(newest) = self.newest_slot else {
            return;
        };
        let oldest = newest - MAX_WINDOW_SLOTS - 1;
        if self.seen.values().any(|&s| s < oldest) {
            self.seen.retain(|_, s| *s >= oldest);
        }
        self.tally.forget_before(oldest);
    }

    /// The events as a request at server time `now_ms` reads them (`silence_ms`: the live age limit).
    pub fn view(&self, now_ms: i64, silence_ms: i64) -> EventsView<'_> {
        let live = self
            .last_received_ms
            .is_some_and(|last| now_ms - last <= silence_ms);
        EventsView {
            events: self,
            feed_since: if live { self.tally.feed_start() } else { None },
            table: Default::default(),
        }
    }

    /// (cell, slot) entries held.
    pub fn len(&self) -> usize {
        self.tally.len()
    }

    pub fn is_empty(&self) -> bool {
        self.tally.is_empty()
    }
}

/// One request's reading of [`LiveEvents`]: its windows come from the kept table (fetched once).
pub struct EventsView<'a> {
    events: &'a LiveEvents,
    feed_since: Option<i64>,
    table: std::cell::OnceCell<Arc<WindowTable>>,
}

impl LiveLookup for EventsView<'_> {
    fn counts(&self, cell: Cell, slot: i64) -> SlotCounts {
        self.events.tally.get(cell_key(cell.row, cell.col), slot)
    }
    fn feed_since(&self, _: i64) -> Option<i64> {
        self.feed_since
    }
    fn cell_windows(&self, cell: Cell, now: i64) -> CellWindows {
        let Some(since) = self.feed_since else {
            return CellWindows::default();
        };
        let kept = self.table.get_or_init(|| self.events.table(now, since));
        let other;
        let table = if kept.now == now && kept.since == since {
            kept
        } else {
            other = self.events.table(now, since);
            &other
        };
        let key = cell_key(cell.row, cell.col);
        table.cells.get(&key).copied().unwrap_or_default()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Events in three cells over 14 slots, a few per slot, with vacancies.
    fn busy_feed() -> LiveEvents {
        let mut rows = Vec::new();
        for slot in 100..114i64 {
            for (i, (row, col)) in [(1u32, 2u32), (1, 3), (4, 0)].into_iter().enumerate() {
                for k in 0..(slot % 3 + i as i64) {
                    let kind =
                        [EventKind::Pickup, EventKind::Dropoff, EventKind::Vacant][k as usize % 3];
                    let ms = slot * 300_000 + k;
                    let r = EventRow {
                        kind,
                        row,
                        col,
                        event_time_ms: ms,
                        vehicle_id: format!("v{k}"),
                        slot,
                    };
                    rows.push((r, 1_000 + slot));
                }
            }
        }
        let mut e = LiveEvents::default();
        e.merge(&rows, 60_000);
        e
    }

    #[test]
    fn the_kept_windows_equal_the_computed_ones_at_any_slot() {
        let e = busy_feed();
        let cells = [(1, 2), (1, 3), (4, 0), (0, 0), (7, 9)].map(|(row, col)| Cell { row, col });
        for now in [100, 101, 105, 112, 113, 114, 120, 130] {
            let view = e.view(2_000, 60_000);
            for &cell in &cells {
                // The free function computes from the slot counts; the method reads the kept table.
                assert_eq!(
                    view.cell_windows(cell, now),
                    live::windows(&view, cell, now),
                    "{cell:?} at {now}"
                );
            }
        }
        // A feed gone silent has no windows, kept or not.
        let down = e.view(1_000_000, 60_000);
        assert_eq!(down.cell_windows(cells[0], 110), CellWindows::default());
        // A view reading two slots (a request never does) still gets each slot's own windows.
        let view = e.view(2_000, 60_000);
        for now in [110, 111, 110] {
            assert_eq!(
                view.cell_windows(cells[1], now),
                live::windows(&view, cells[1], now)
            );
        }
    }

    #[test]
    fn events_kept_in_a_file_read_the_same_windows_and_merge_a_re_read_once() {
        let e = busy_feed();
        let json = serde_json::to_vec(&e.kept()).unwrap();
        let back = LiveEvents::from_kept(serde_json::from_slice(&json).unwrap());
        assert_eq!(back.kept(), e.kept());
        let cells = [(1, 2), (1, 3), (4, 0)].map(|(row, col)| Cell { row, col });
        for now in [101, 110, 114] {
            let (a, b) = (e.view(2_000, 60_000), back.view(2_000, 60_000));
            for &cell in &cells {
                assert_eq!(b.cell_windows(cell, now), a.cell_windows(cell, now));
            }
        }
        // Silent for longer than the live age limit: unknown, as the original would be.
        assert_eq!(back.view(1_000_000, 60_000).feed_since, None);
        // A pickup it already holds, read again from the store, counts once.
        let mut merged = back;
        let again = EventRow {
            kind: EventKind::Pickup,
            row: 1,
            col: 2,
            event_time_ms: 113 * 300_000,
            vehicle_id: "v0".into(),
            slot: 113,
        };
        merged.merge(&[(again, 1_113)], 60_000);
        assert_eq!(merged.kept(), e.kept());
    }

    fn event(kind: EventKind, slot: i64, ms: i64, vehicle: &str) -> EventRow {
        EventRow {
            kind,
            row: 1,
            col: 2,
            event_time_ms: ms,
            vehicle_id: vehicle.into(),
            slot,
        }
    }

    #[test]
    fn re_read_events_count_once_and_a_silent_feed_reads_as_unknown() {
        let c = Cell { row: 1, col: 2 };
        let rows = vec![
            (event(EventKind::Pickup, 100, 1, ""), 1_000),
            (event(EventKind::Pickup, 100, 2, ""), 1_000),
            (event(EventKind::Dropoff, 101, 3, "a"), 1_000),
            (event(EventKind::Vacant, 101, 4, "a"), 1_000),
            (event(EventKind::Vacant, 101, 5, "b"), 1_000),
        ];
        let mut e = LiveEvents::default();
        e.merge(&rows, 60_000);
        e.merge(&rows, 60_000); // the overlap of the next refresh
        let v = e.view(2_000, 60_000);
        assert_eq!(v.feed_since(0), Some(100));
        assert_eq!(
            v.counts(c, 100),
            SlotCounts {
                pickups: 2,
                dropoffs: 0,
                vacant: 0
            }
        );
        assert_eq!(
            v.counts(c, 101),
            SlotCounts {
                pickups: 0,
                dropoffs: 1,
                vacant: 2
            }
        );
        // A minute past the last write with a 60 s limit: the feed is down, its windows unknown.
        assert_eq!(e.view(61_001, 60_000).feed_since(0), None);
        // It begins again with the next event, from that event's slot.
        e.merge(&[(event(EventKind::Pickup, 130, 9, ""), 200_000)], 60_000);
        assert_eq!(e.view(200_000, 60_000).feed_since(0), Some(130));
        // Slots no window reaches any more are gone.
        assert_eq!(
            e.view(200_000, 60_000).counts(c, 100),
            SlotCounts::default()
        );
    }
}
