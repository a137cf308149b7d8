//! Unix seconds to the city's local (slot, day) and date, fast: the time-zone offset is looked up once per
//! quarter hour (offsets only change on quarter-hour boundaries) instead of once per row.
use chrono::{DateTime, Offset, TimeZone};
use chrono_tz::Tz;

use cac_core::city::{TimeSlot, SLOTS_PER_DAY};

pub struct LocalClock {
    tz: Tz,
    bucket: i64,
    offset: i64,
}

/// Local time of one instant.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct LocalTime {
    pub slot: TimeSlot,
    /// Local calendar date as days since 1970-01-01.
    pub date: i64,
    /// Local hour 0..24.
    pub hour: u32,
}

impl LocalClock {
    pub fn new(tz: Tz) -> LocalClock {
        LocalClock {
            tz,
            bucket: i64::MIN,
            offset: 0,
        }
    }

    pub fn at(&mut self, unix: i64) -> LocalTime {
        let bucket = unix.div_euclid(900);
        if bucket != self.bucket {
            self.bucket = bucket;
            self.offset = DateTime::from_timestamp(unix, 0).map_or(0, |t| {
                self.tz
                    .offset_from_utc_datetime(&t.naive_utc())
                    .fix()
                    .local_minus_utc() as i64
            });
        }
        let local = unix + self.offset;
        let date = local.div_euclid(86_400);
        let secs = local.rem_euclid(86_400);
        // 1970-01-01 was a Thursday: Monday-based day 3.
        let day = (date + 3).rem_euclid(7) as u32;
        LocalTime {
            slot: TimeSlot {
                slot: (secs / 300) as u32 % SLOTS_PER_DAY,
                day,
            },
            date,
            hour: (secs / 3600) as u32,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use cac_core::city::fixtures::tiny_city;

    #[test]
    fn agrees_with_city_time_slots() {
        let city = tiny_city();
        let mut clock = LocalClock::new(city.timezone.parse().unwrap());
        for t in (1_467_590_400i64..1_467_590_400 + 9 * 86_400).step_by(3_571) {
            assert_eq!(clock.at(t).slot, city.time_slot_unix(t).unwrap(), "{t}");
        }
        let mut ny = LocalClock::new("America/New_York".parse().unwrap());
        // 2016-03-13 07:00 UTC = 03:00 EDT (after the spring-forward at 02:00 EST).
        assert_eq!(ny.at(1_457_852_400).hour, 3);
        assert_eq!(ny.at(1_457_852_399).hour, 1);
    }
}
