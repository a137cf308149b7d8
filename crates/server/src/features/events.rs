//! The live events the request path reads (schema v3's windows, `cac_core::live`): the store's recent events
//! in one [`LiveTally`], merged incrementally (an event read twice counts once: refreshes re-read an overlap),
//! dropped once no window can reach them, and the feed's coverage. The feed covers from the oldest slot it
//! has held since it last began, and only while events keep arriving: after a silence longer than the live age
//! limit its windows read as unknown, and it begins again with the next event. "No events in a covered
//! window" is then a quiet street, never a feed that is down.
use std::hash::{Hash, Hasher};

use rustc_hash::{FxHashMap as HashMap, FxHasher};

use crate::store::events::EventRow;
use cac_core::city::Cell;
use cac_core::live::{EventKind, LiveLookup, LiveTally, SlotCounts, MAX_WINDOW_SLOTS};

/// How long the store keeps an event: the longest window and the slot in progress.
pub const EVENT_RETENTION: std::time::Duration =
    std::time::Duration::from_secs((MAX_WINDOW_SLOTS as u64 + 1) * 300);

/// A cell as the tally keys it here: by row and column (the snapshot serves whichever model's city).
fn cell_key(row: u32, col: u32) -> u32 {
    (row << 16) | (col & 0xffff)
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
}

impl LiveEvents {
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
                    let key = hash_of((kind.name(), r.row, r.col, r.event_time_ms, &r.vehicle_id));
                    if self.seen.insert(key, r.slot).is_some() {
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

/// One request's reading of [`LiveEvents`].
pub struct EventsView<'a> {
    events: &'a LiveEvents,
    feed_since: Option<i64>,
}

impl LiveLookup for EventsView<'_> {
    fn counts(&self, cell: Cell, slot: i64) -> SlotCounts {
        self.events.tally.get(cell_key(cell.row, cell.col), slot)
    }
    fn feed_since(&self, _: i64) -> Option<i64> {
        self.feed_since
    }
}

#[cfg(test)]
mod tests {
    use super::*;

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
