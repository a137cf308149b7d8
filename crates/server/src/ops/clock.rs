//! The server's clock: what "now" is for every time rule of the request path (the live age limit, the
//! feed's silence, event and observation expiry, ingest skew, decision and outcome times, retention).
//!
//! It is the wall clock, except in a server started with `--driven-clock`: there a simulation sets it
//! (`PUT /admin/v1/clock`), so that a week of simulated city runs through the real server in minutes with
//! every time rule applied as it would be live (`cac-loop`, the mixed world driven through the server).
//! A driven clock only moves forward: the store's expiry has already acted on the times it passed.
use std::sync::atomic::{AtomicI64, Ordering};
use std::sync::Arc;

use chrono::{DateTime, TimeZone, Utc};

#[derive(Debug, Clone, Default)]
pub struct Clock {
    /// Unix milliseconds of a driven clock; `None` for the wall clock.
    driven: Option<Arc<AtomicI64>>,
}

#[derive(Debug, thiserror::Error, PartialEq, Eq)]
pub enum ClockError {
    #[error("this server runs on the wall clock; start it with --driven-clock to set its time")]
    Wall,
    #[error("a driven clock only moves forward: it reads {now} ms, {asked} ms was asked")]
    Backwards { now: i64, asked: i64 },
}

impl Clock {
    pub fn wall() -> Clock {
        Clock::default()
    }

    /// A clock that reads `start_ms` until it is set.
    pub fn driven(start_ms: i64) -> Clock {
        Clock {
            driven: Some(Arc::new(AtomicI64::new(start_ms))),
        }
    }

    pub fn is_driven(&self) -> bool {
        self.driven.is_some()
    }

    pub fn now_ms(&self) -> i64 {
        match &self.driven {
            Some(ms) => ms.load(Ordering::Acquire),
            None => Utc::now().timestamp_millis(),
        }
    }

    pub fn now(&self) -> DateTime<Utc> {
        match &self.driven {
            Some(ms) => Utc
                .timestamp_millis_opt(ms.load(Ordering::Acquire))
                .single()
                .unwrap_or_default(),
            None => Utc::now(),
        }
    }

    /// Sets a driven clock to `ms` (the same time again is accepted: a retried request).
    pub fn set_ms(&self, ms: i64) -> Result<(), ClockError> {
        let driven = self.driven.as_ref().ok_or(ClockError::Wall)?;
        driven
            .fetch_update(Ordering::AcqRel, Ordering::Acquire, |now| {
                (ms >= now).then_some(ms)
            })
            .map(|_| ())
            .map_err(|now| ClockError::Backwards { now, asked: ms })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_driven_clock_reads_what_it_was_set_to_and_only_moves_forward() {
        let c = Clock::driven(1_000);
        let same = c.clone();
        assert_eq!(c.now_ms(), 1_000);
        c.set_ms(5_000).unwrap();
        assert_eq!(same.now_ms(), 5_000, "clones share the time");
        assert_eq!(same.now().timestamp_millis(), 5_000);
        c.set_ms(5_000).unwrap();
        assert_eq!(
            c.set_ms(4_999),
            Err(ClockError::Backwards {
                now: 5_000,
                asked: 4_999
            })
        );
        assert_eq!(c.now_ms(), 5_000);
    }

    #[test]
    fn the_wall_clock_cannot_be_set() {
        let c = Clock::wall();
        assert!(!c.is_driven());
        assert_eq!(c.set_ms(0), Err(ClockError::Wall));
        assert!((c.now_ms() - Utc::now().timestamp_millis()).abs() < 60_000);
    }
}
