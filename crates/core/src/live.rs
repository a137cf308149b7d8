//! Live traffic signals, defined once for the trainer, both environments and the server: the events a fleet
//! sees as they happen (a pickup, a drop-off, a vacant vehicle in a cell), counted per (cell, absolute
//! 5-minute slot), and the causal windows that schema v3's live planes read (`features::Schema::V3`).
//!
//! - **Time**: an absolute slot is `local date (days since 1970-01-01) * SLOTS_PER_DAY + slot of the day`
//!   ([`crate::city::City::absolute_slot`]); the mixed world counts its own steps instead. Events carry slot
//!   resolution only (the data set's and the mixed world's have no finer clock).
//! - **Causality**: a state in slot `now` reads slots `now - w ..= now - 1` only, never its own slot: an event
//!   of the current slot may lie after the state's moment.
//! - **Units**: pickups and drop-offs are event counts per cell over the last 15 and 60 minutes; supply is the
//!   number of distinct vacant vehicles in the cell in the last full slot, each vehicle at the cell of its
//!   latest report in that slot (a vehicle reporting twice counts once).
//! - **Missing**: a slot before the feed began (`LiveLookup::feed_since`) is not covered. The builder writes
//!   each window's covered share, so "quiet" (covered, no events) and "unknown" (not covered) differ.
// Keys are our own integers (a request reads 300 of them): a fast non-keyed hash is safe.
use rustc_hash::FxHashMap as HashMap;

use crate::city::{Cell, City};

/// The windows, in slots: 15 and 60 minutes.
pub const WINDOW_SLOTS: [i64; 2] = [3, 12];
/// The longest window: how far back any builder reads (and what a tally must keep).
pub const MAX_WINDOW_SLOTS: i64 = 12;

/// What a live event says happened in a cell.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum EventKind {
    Pickup,
    Dropoff,
    /// A vehicle seeking passengers was in the cell (the supply signal); names its vehicle.
    Vacant,
}

impl EventKind {
    pub const ALL: [EventKind; 3] = [EventKind::Pickup, EventKind::Dropoff, EventKind::Vacant];

    /// The name the APIs and the store use.
    pub const fn name(self) -> &'static str {
        match self {
            EventKind::Pickup => "pickup",
            EventKind::Dropoff => "dropoff",
            EventKind::Vacant => "vacant",
        }
    }

    pub fn parse(name: &str) -> Option<EventKind> {
        EventKind::ALL.into_iter().find(|k| k.name() == name)
    }
}

/// One event as a builder records it: what, where (a cell id), when (an absolute slot, and a time that
/// orders a vehicle's reports within the slot) and which vehicle (for a vacancy).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Event {
    pub kind: EventKind,
    pub cell: u32,
    pub slot: i64,
    pub vehicle: u64,
    pub time: i64,
}

/// The events of one (cell, slot).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct SlotCounts {
    pub pickups: u32,
    pub dropoffs: u32,
    pub vacant: u32,
}

/// Anything that holds live events: the data set's days, the mixed world's run, the server's snapshot.
pub trait LiveLookup {
    /// The events of `cell` in absolute slot `slot`.
    fn counts(&self, cell: Cell, slot: i64) -> SlotCounts;
    /// The first absolute slot the feed covers for a state at `now` (a data set's feed of a day begins at its
    /// midnight); `None`: no feed at all (every window is unknown).
    fn feed_since(&self, now: i64) -> Option<i64>;
    /// The windows of `cell` at `now`: [`windows`] over this lookup's counts. A lookup that keeps them
    /// precomputed (the server's snapshot, per slot) may answer from its table, built with [`windows`], so
    /// the values are the same bit for bit.
    fn cell_windows(&self, cell: Cell, now: i64) -> CellWindows {
        windows(self, cell, now)
    }
}

/// No live feed: what a v1 / v2 builder and a server without ingestion see.
pub struct NoFeed;

impl LiveLookup for NoFeed {
    fn counts(&self, _: Cell, _: i64) -> SlotCounts {
        SlotCounts::default()
    }
    fn feed_since(&self, _: i64) -> Option<i64> {
        None
    }
}

/// The live windows of one neighbourhood cell, as the v3 planes hold them.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct CellWindows {
    /// Pickups over each of [`WINDOW_SLOTS`].
    pub pickups: [f32; 2],
    pub dropoffs: [f32; 2],
    /// Vacant vehicles in the last full slot.
    pub supply: f32,
}

/// Each window's covered share of its slots (0: unknown, 1: fully covered).
pub fn coverage(live: &(impl LiveLookup + ?Sized), now: i64) -> [f32; 2] {
    WINDOW_SLOTS.map(|w| match live.feed_since(now) {
        None => 0.0,
        Some(since) => ((now - since).clamp(0, w) as f32) / w as f32,
    })
}

/// The windows of `cell` at absolute slot `now` (only covered slots before `now` count).
pub fn windows(live: &(impl LiveLookup + ?Sized), cell: Cell, now: i64) -> CellWindows {
    let mut out = CellWindows::default();
    let Some(since) = live.feed_since(now) else {
        return out;
    };
    for back in 1..=MAX_WINDOW_SLOTS {
        let slot = now - back;
        if slot < since {
            break;
        }
        let c = live.counts(cell, slot);
        for (k, &w) in WINDOW_SLOTS.iter().enumerate() {
            if back <= w {
                out.pickups[k] += c.pickups as f32;
                out.dropoffs[k] += c.dropoffs as f32;
            }
        }
        if back == 1 {
            out.supply = c.vacant as f32;
        }
    }
    out
}

/// Events counted as they arrive, per (cell id, absolute slot); vacancy reports are kept per vehicle and slot
/// so that supply counts each vehicle once, where its latest report (by event time, then cell id) puts it.
/// Every builder that receives events one by one (the mixed world, the server's snapshot, the trainer's days)
/// fills one of these, so the same events give the same counts whatever their order.
#[derive(Debug, Clone, Default)]
pub struct LiveTally {
    counts: HashMap<(u32, i64), SlotCounts>,
    /// (vehicle, slot) -> (event time, cell id) of its latest vacancy report.
    vacant: HashMap<(u64, i64), (i64, u32)>,
    feed_since: Option<i64>,
}

impl LiveTally {
    /// An empty tally whose feed covers slots from `feed_since` on.
    pub fn new(feed_since: Option<i64>) -> LiveTally {
        LiveTally {
            feed_since,
            ..LiveTally::default()
        }
    }

    pub fn set_feed_since(&mut self, since: Option<i64>) {
        self.feed_since = since;
    }

    fn at(&mut self, cell: u32, slot: i64) -> &mut SlotCounts {
        self.counts.entry((cell, slot)).or_default()
    }

    pub fn pickup(&mut self, cell: u32, slot: i64) {
        self.at(cell, slot).pickups += 1;
    }

    pub fn dropoff(&mut self, cell: u32, slot: i64) {
        self.at(cell, slot).dropoffs += 1;
    }

    /// Counts one event.
    pub fn record(&mut self, e: &Event) {
        match e.kind {
            EventKind::Pickup => self.pickup(e.cell, e.slot),
            EventKind::Dropoff => self.dropoff(e.cell, e.slot),
            EventKind::Vacant => self.vacant(e.vehicle, e.cell, e.slot, e.time),
        }
    }

    /// Vehicle `vehicle` reported itself vacant in `cell` during `slot` at `time` (any clock the caller keeps,
    /// e.g. milliseconds; only the order within a slot matters).
    pub fn vacant(&mut self, vehicle: u64, cell: u32, slot: i64, time: i64) {
        match self.vacant.get(&(vehicle, slot)).copied() {
            Some(old) if old >= (time, cell) => {}
            old => {
                if let Some((_, before)) = old {
                    self.at(before, slot).vacant -= 1;
                }
                self.vacant.insert((vehicle, slot), (time, cell));
                self.at(cell, slot).vacant += 1;
            }
        }
    }

    /// Forgets every slot before `slot` (no window reaches back that far once the clock is `slot +
    /// MAX_WINDOW_SLOTS`).
    pub fn forget_before(&mut self, slot: i64) {
        self.counts.retain(|&(_, s), _| s >= slot);
        self.vacant.retain(|&(_, s), _| s >= slot);
    }

    /// The counts of (cell id, slot).
    pub fn get(&self, cell: u32, slot: i64) -> SlotCounts {
        self.counts.get(&(cell, slot)).copied().unwrap_or_default()
    }

    /// The feed's first covered slot.
    pub fn feed_start(&self) -> Option<i64> {
        self.feed_since
    }

    /// Every (cell id, slot) held, with its counts (in no particular order).
    pub fn entries(&self) -> impl Iterator<Item = ((u32, i64), SlotCounts)> + '_ {
        self.counts.iter().map(|(&k, &c)| (k, c))
    }

    /// The tally as plain lists, in a fixed order (the server keeps its snapshot on disk this way).
    pub fn to_parts(&self) -> TallyParts {
        let mut counts: Vec<_> = self
            .counts
            .iter()
            .map(|(&(cell, slot), c)| (cell, slot, c.pickups, c.dropoffs, c.vacant))
            .collect();
        counts.sort_unstable();
        let mut vacant: Vec<_> = self
            .vacant
            .iter()
            .map(|(&(vehicle, slot), &(time, cell))| (vehicle, slot, time, cell))
            .collect();
        vacant.sort_unstable();
        TallyParts {
            feed_since: self.feed_since,
            counts,
            vacant,
        }
    }

    /// The tally [`LiveTally::to_parts`] wrote.
    pub fn from_parts(parts: TallyParts) -> LiveTally {
        let counts = parts
            .counts
            .into_iter()
            .map(|(cell, slot, pickups, dropoffs, vacant)| {
                let c = SlotCounts {
                    pickups,
                    dropoffs,
                    vacant,
                };
                ((cell, slot), c)
            })
            .collect();
        let vacant = parts
            .vacant
            .into_iter()
            .map(|(vehicle, slot, time, cell)| ((vehicle, slot), (time, cell)))
            .collect();
        LiveTally {
            counts,
            vacant,
            feed_since: parts.feed_since,
        }
    }

    /// (cell, slot) entries held.
    pub fn len(&self) -> usize {
        self.counts.len()
    }

    pub fn is_empty(&self) -> bool {
        self.counts.is_empty()
    }

    /// A lookup over this tally for `city`'s cells.
    pub fn view<'a>(&'a self, city: &'a City) -> TallyView<'a> {
        TallyView { tally: self, city }
    }
}

/// A [`LiveTally`] as plain lists: what a file or a wire can hold (JSON has no tuple keys).
#[derive(Debug, Clone, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct TallyParts {
    pub feed_since: Option<i64>,
    /// (cell id, slot, pickups, drop-offs, vacant vehicles).
    pub counts: Vec<(u32, i64, u32, u32, u32)>,
    /// (vehicle, slot, event time, cell id) of each vehicle's latest vacancy report in a slot.
    pub vacant: Vec<(u64, i64, i64, u32)>,
}

/// A [`LiveTally`] read by cell (it keys by cell id).
pub struct TallyView<'a> {
    tally: &'a LiveTally,
    city: &'a City,
}

impl LiveLookup for TallyView<'_> {
    fn counts(&self, cell: Cell, slot: i64) -> SlotCounts {
        self.tally.get(self.city.cell_id(cell), slot)
    }
    fn feed_since(&self, _: i64) -> Option<i64> {
        self.tally.feed_since
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::city::fixtures::tiny_city;

    #[test]
    fn windows_read_only_covered_slots_before_now() {
        let city = tiny_city();
        let cell = Cell { row: 1, col: 1 };
        let id = city.cell_id(cell);
        let mut t = LiveTally::new(Some(100));
        t.pickup(id, 99); // before the feed: never read
        t.pickup(id, 100);
        t.pickup(id, 110);
        t.dropoff(id, 109);
        t.pickup(id, 112); // the state's own slot: not yet known
        t.vacant(7, id, 111, 0);
        let w = windows(&t.view(&city), cell, 112);
        assert_eq!(w.pickups, [1.0, 2.0]);
        assert_eq!(w.dropoffs, [1.0, 1.0]);
        assert_eq!(w.supply, 1.0);
        assert_eq!(coverage(&t.view(&city), 112), [1.0, 1.0]);
        assert_eq!(coverage(&t.view(&city), 103), [1.0, 0.25]);
        assert_eq!(coverage(&NoFeed, 103), [0.0, 0.0]);
        assert_eq!(windows(&NoFeed, cell, 112), CellWindows::default());
    }

    #[test]
    fn a_vehicle_counts_once_per_slot_at_its_latest_report_whatever_the_order() {
        let city = tiny_city();
        let (a, b) = (
            city.cell_id(Cell { row: 0, col: 0 }),
            city.cell_id(Cell { row: 0, col: 1 }),
        );
        let reports = [(1u64, a, 10i64), (1, b, 20), (2, a, 5), (1, a, 15)];
        let mut forward = LiveTally::new(Some(0));
        let mut backward = LiveTally::new(Some(0));
        for &(v, c, ms) in &reports {
            forward.vacant(v, c, 4, ms);
        }
        for &(v, c, ms) in reports.iter().rev() {
            backward.vacant(v, c, 4, ms);
        }
        for t in [&forward, &backward] {
            let view = t.view(&city);
            assert_eq!(view.counts(Cell { row: 0, col: 0 }, 4).vacant, 1);
            assert_eq!(view.counts(Cell { row: 0, col: 1 }, 4).vacant, 1);
        }
        forward.forget_before(5);
        assert!(forward.is_empty());
    }

    #[test]
    fn a_tally_written_as_parts_reads_back_the_same_and_keeps_counting() {
        let mut t = LiveTally::new(Some(3));
        t.pickup(4, 10);
        t.dropoff(5, 11);
        t.vacant(9, 4, 11, 100);
        let json = serde_json::to_string(&t.to_parts()).unwrap();
        let mut back = LiveTally::from_parts(serde_json::from_str(&json).unwrap());
        assert_eq!(back.to_parts(), t.to_parts());
        // The vacancy map came back too: a later report of the same vehicle and slot moves it.
        back.vacant(9, 5, 11, 200);
        assert_eq!((back.get(4, 11).vacant, back.get(5, 11).vacant), (0, 1));
        assert_eq!(back.get(5, 11).dropoffs, 1);
    }
}
