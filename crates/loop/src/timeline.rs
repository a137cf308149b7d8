//! Where one simulated run lies on the server's clock. The mixed world counts its steps from 0 (one step,
//! one 5-minute slot); the server counts time in the city's absolute slots (`City::absolute_slot`: local
//! date x 288 + slot). A run is placed at the first absolute slot, after a given time, whose slot of the day
//! and weekday are the run's, so the profile planes (keyed by slot and weekday) read the same rows.
use cac_core::city::{City, TimeSlot, SLOTS_PER_DAY};

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Timeline {
    /// The absolute slot of the run's step 0.
    first: i64,
}

impl Timeline {
    /// The earliest placement, starting no sooner than `after_ms` (unix ms), at which step `step` falls on
    /// `t`.
    pub fn place(city: &City, after_ms: i64, step: i64, t: TimeSlot) -> Timeline {
        let after = chrono::DateTime::from_timestamp_millis(after_ms).expect("a time in range");
        // The slot in progress at `after_ms` may have begun before it: start at the next one.
        let earliest = city.absolute_slot(after) + 1 + step;
        let week = 7 * SLOTS_PER_DAY as i64;
        let at = (earliest..earliest + week)
            .find(|&s| city.time_slot(city.slot_start(s)) == t)
            .expect("every slot and weekday recurs within a week");
        Timeline { first: at - step }
    }

    /// The absolute slot of step `step`.
    pub fn slot(&self, step: i64) -> i64 {
        self.first + step
    }

    /// When step `step` begins, unix ms.
    pub fn start_ms(&self, city: &City, step: i64) -> i64 {
        city.slot_start(self.slot(step)).timestamp_millis()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use cac_core::city::fixtures::tiny_city;

    #[test]
    fn a_run_is_placed_after_the_given_time_on_its_own_slot_and_weekday() {
        let city = tiny_city();
        let after = 1_800_000_000_000; // 2027-01-15
        let t = TimeSlot { slot: 100, day: 3 };
        let line = Timeline::place(&city, after, 12, t);
        assert_eq!(city.time_slot(city.slot_start(line.slot(12))), t);
        assert!(line.start_ms(&city, 0) > after);
        assert!(line.start_ms(&city, 0) - after <= 7 * 86_400_000);
        // Steps are consecutive slots, 5 minutes apart.
        assert_eq!(line.start_ms(&city, 13) - line.start_ms(&city, 12), 300_000);
        assert_eq!(city.time_slot(city.slot_start(line.slot(13))), t.next());
    }
}
