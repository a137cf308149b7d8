//! A live schema's profile planes (v3's planes 0-7), per (cell, time of week), built on first use and kept
//! for the few times requests ask about. They depend only on the profile, the model's city and schema, and
//! the time (never on a live value), so a v3 request copies them and builds only its live planes
//! (`Schema::build_live_planes`): `Schema::build_raw` then that is `build_raw_live`, bit for bit. Held by the
//! profile, so a new profile version starts empty.
use std::sync::{Arc, Mutex, OnceLock};

use arc_swap::ArcSwap;

use crate::ops::types::FeatureSource;
use cac_core::city::{Cell, City, TimeSlot};
use cac_core::features::{FeatureGaps, Schema};

/// Times of week kept: requests arrive near the present (the current slot, the one before it around a slot
/// boundary, clocks that lag).
const KEPT_TIMES: usize = 4;

/// One cell's profile planes and what building them found.
#[derive(Debug)]
pub struct Built {
    pub row: Box<[f32]>,
    pub gaps: FeatureGaps,
    pub source: FeatureSource,
}

/// What the planes of one time depend on besides the profile.
#[derive(Debug, Clone, PartialEq)]
struct Key {
    schema: Schema,
    city: (String, u32, u32, usize),
    t: TimeSlot,
}

/// Every cell's planes at one time, each built once.
#[derive(Debug)]
pub struct TimeRows {
    rows: Vec<OnceLock<Built>>,
}

impl TimeRows {
    /// The planes of `cell` (of the city the rows were made for), built by `build` the first time.
    pub fn get(&self, city: &City, cell: Cell, build: impl FnOnce() -> Built) -> &Built {
        self.rows[city.cell_id(cell) as usize].get_or_init(build)
    }
}

#[derive(Debug, Default)]
pub struct StaticRows {
    kept: ArcSwap<Vec<(Key, Arc<TimeRows>)>>,
    insert: Mutex<()>,
}

impl Clone for StaticRows {
    /// An empty cache: what it holds is cheap to rebuild.
    fn clone(&self) -> StaticRows {
        StaticRows::default()
    }
}

impl StaticRows {
    /// The rows of `schema` in `city` at `t` (lock-free once the time is kept; a new time evicts the oldest).
    pub fn at(&self, city: &City, schema: Schema, t: TimeSlot) -> Arc<TimeRows> {
        let key = Key {
            schema,
            city: (city.name.clone(), city.rows, city.cols, city.pois.len()),
            t,
        };
        let find = |kept: &[(Key, Arc<TimeRows>)]| {
            kept.iter().find(|(k, _)| *k == key).map(|(_, r)| r.clone())
        };
        if let Some(r) = find(&self.kept.load()) {
            return r;
        }
        let _one_writer = self.insert.lock().unwrap();
        if let Some(r) = find(&self.kept.load()) {
            return r;
        }
        let rows = Arc::new(TimeRows {
            rows: (0..city.num_cells()).map(|_| OnceLock::new()).collect(),
        });
        let mut kept = Vec::clone(&self.kept.load());
        if kept.len() >= KEPT_TIMES {
            kept.remove(0);
        }
        kept.push((key, rows.clone()));
        self.kept.store(Arc::new(kept));
        rows
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use cac_core::city::fixtures::tiny_city;

    #[test]
    fn a_row_is_built_once_per_time_and_the_oldest_time_is_evicted() {
        let city = tiny_city();
        let cache = StaticRows::default();
        let cell = Cell { row: 1, col: 1 };
        let built = |v: f32| Built {
            row: vec![v; 3].into(),
            gaps: FeatureGaps::default(),
            source: FeatureSource::Profile,
        };
        let t = |slot| TimeSlot { slot, day: 0 };
        let first = cache.at(&city, Schema::V3, t(0));
        assert_eq!(first.get(&city, cell, || built(1.0)).row[0], 1.0);
        // The same time: kept, not rebuilt.
        assert_eq!(
            cache
                .at(&city, Schema::V3, t(0))
                .get(&city, cell, || built(2.0))
                .row[0],
            1.0
        );
        for slot in 1..=KEPT_TIMES as u32 {
            cache.at(&city, Schema::V3, t(slot));
        }
        assert_eq!(
            cache
                .at(&city, Schema::V3, t(0))
                .get(&city, cell, || built(3.0))
                .row[0],
            3.0
        );
    }
}
