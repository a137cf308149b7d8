//! The data set's own live events (`cac_core::live`), one split at a time: what a fleet ingesting the city's
//! feed would have seen live on each of the split's days, recovered from the split's trajectories:
//! - a **pickup** where a successful seek ends (its PICKUP step);
//! - a **drop-off** where a seek begins right after the same driver's successful one (the trip between them
//!   ended there; a shift's first seek follows no trip);
//! - a **vacant** vehicle at every seeking step (the driver is the vehicle).
//!
//! Steps are on the trajectories' clock (one slot per step from the first fix, as the transitions are). A state
//! reads its own day only: a day's feed begins at its local midnight, so the windows of the day's first hour
//! are partly unknown, as `cac_core::live` defines. Nothing here reads another split's days.
use crate::dataset::{decode_state, Dataset, Split};
use cac_core::city::{Cell, SLOTS_PER_DAY};
use cac_core::live::EventKind::{Dropoff, Pickup, Vacant};
use cac_core::live::{Event, LiveLookup, LiveTally, SlotCounts};

/// One split's events, as a stream and counted by (cell, absolute slot).
pub struct DayEvents<'a> {
    ds: &'a Dataset,
    events: Vec<Event>,
    tally: LiveTally,
}

impl<'a> DayEvents<'a> {
    pub fn of(ds: &'a Dataset, split: Split) -> DayEvents<'a> {
        let mut events = Vec::new();
        let mut record = |kind, cell, slot, vehicle, time| {
            events.push(Event {
                kind,
                cell,
                slot,
                vehicle,
                time,
            })
        };
        let tj = &ds.trajectories;
        let tr = &ds.transitions;
        let mut previous_success: Option<(i64, bool)> = None; // (driver, success) of the last trajectory seen
        for j in 0..tj.len() {
            let follows_trip = previous_success == Some((tj.driver[j], true));
            previous_success = Some((tj.driver[j], tj.success[j] == 1));
            if tj.split[j] != split.id() || tj.len[j] == 0 {
                continue;
            }
            let first = tj.start[j] as usize;
            let last = first + tj.len[j] as usize - 1;
            let cell_of = |i: usize| {
                ds.city
                    .cell_id(decode_state(&ds.city, tr.state[i] as u32).0)
            };
            let driver = tj.driver[j] as u64;
            if follows_trip {
                record(
                    Dropoff,
                    cell_of(first),
                    clock(ds, first),
                    driver,
                    first as i64,
                );
            }
            for i in first..=last {
                record(Vacant, cell_of(i), clock(ds, i), driver, i as i64);
            }
            if tj.success[j] == 1 {
                record(Pickup, cell_of(last), clock(ds, last), driver, last as i64);
            }
        }
        let mut tally = LiveTally::new(None);
        for e in &events {
            tally.record(e);
        }
        DayEvents { ds, events, tally }
    }

    /// The events in data-set order (a vacancy's `time` is its transition's index, which orders a
    /// driver's reports; the vehicle is the driver's index).
    pub fn events(&self) -> &[Event] {
        &self.events
    }
}

/// A state sees its own day's events only: the feed of a day begins at its local midnight.
impl LiveLookup for DayEvents<'_> {
    fn counts(&self, cell: Cell, slot: i64) -> SlotCounts {
        self.tally.view(&self.ds.city).counts(cell, slot)
    }
    fn feed_since(&self, now: i64) -> Option<i64> {
        Some(now.div_euclid(SLOTS_PER_DAY as i64) * SLOTS_PER_DAY as i64)
    }
}

/// The absolute slot of transition `i`: its trajectory's first fix's local date and slot, one slot per step.
pub fn clock(ds: &Dataset, i: usize) -> i64 {
    let j = ds.transitions.traj[i] as usize;
    let first = ds.trajectories.start[j] as usize;
    let (_, t0) = decode_state(&ds.city, ds.transitions.state[first] as u32);
    ds.trajectories.date[j] * SLOTS_PER_DAY as i64 + t0.slot as i64 + (i - first) as i64
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_days_events_are_its_pickups_drop_offs_and_vacant_steps_on_the_trajectory_clock() {
        let dir = tempfile::tempdir().unwrap();
        let data = crate::sim::testing::tiny_data_set(dir.path(), 2, 20, 2, 1);
        let ds = Dataset::load(&data).unwrap();
        let events = DayEvents::of(&ds, Split::Train);
        let tj = &ds.trajectories;
        let train: Vec<usize> = tj.of(Split::Train).collect();
        assert!(!train.is_empty());
        let (mut pickups, mut vacant) = (0u32, 0u32);
        for &j in &train {
            let first = tj.start[j] as usize;
            // The clock agrees with the states' own slot of the day.
            for i in first..first + tj.len[j] as usize {
                let (_, t) = decode_state(&ds.city, ds.transitions.state[i] as u32);
                assert_eq!(
                    clock(&ds, i).rem_euclid(SLOTS_PER_DAY as i64),
                    t.slot as i64
                );
            }
            pickups += tj.success[j] as u32;
            vacant += tj.len[j] as u32;
        }
        let (mut seen_pickups, mut seen_vacant) = (0u32, 0u32);
        for (_, c) in events.tally_counts() {
            seen_pickups += c.pickups;
            seen_vacant += c.vacant;
        }
        assert_eq!(seen_pickups, pickups);
        // A driver is at one cell per slot: at most as many as steps, and nearly all of them.
        assert!(
            seen_vacant <= vacant && seen_vacant * 10 >= vacant * 9,
            "{seen_vacant} of {vacant}"
        );
        // The view of a day reads from that day's midnight.
        let now = clock(&ds, tj.start[train[0]] as usize);
        let day = now.div_euclid(SLOTS_PER_DAY as i64) * SLOTS_PER_DAY as i64;
        assert_eq!(events.feed_since(now), Some(day));
    }

    impl DayEvents<'_> {
        fn tally_counts(&self) -> Vec<((u32, i64), SlotCounts)> {
            self.tally.entries().collect()
        }
    }
}
