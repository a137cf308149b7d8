//! A city (docs/design.md §2): bounding box, grid, time zone, points of interest, fare rule and inaccessible cells.
//! Every mapping from (lat, lng, time) to a state goes through here.
use std::collections::HashSet;
use std::path::Path;

use chrono::{DateTime, Datelike, TimeZone, Timelike, Utc};
use serde::{Deserialize, Serialize};

use crate::action::Action;

pub const SLOTS_PER_DAY: u32 = 288;
pub const DAYS_PER_WEEK: u32 = 7;
pub const SLOT_MINUTES: f64 = 5.0;
/// 1970-01-01 in chrono's days from the common era.
const UNIX_EPOCH_DAYS_FROM_CE: i64 = 719_163;

#[derive(Debug, thiserror::Error)]
pub enum CityError {
    #[error("cannot read city file {path}: {source}")]
    Io {
        path: String,
        source: std::io::Error,
    },
    #[error("invalid city description: {0}")]
    Invalid(String),
    #[error("unknown time zone {0:?}")]
    TimeZone(String),
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct BBox {
    pub min_lat: f64,
    pub min_lng: f64,
    pub max_lat: f64,
    pub max_lng: f64,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PoiKind {
    Airport,
    TrainStation,
    ShoppingMall,
    Port,
    Hospital,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Poi {
    pub name: String,
    pub kind: PoiKind,
    pub lat: f64,
    pub lng: f64,
}

/// Metered fare: base fare covers `base_km`, then `per_km`; night and long-distance surcharges are fractions.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FareRule {
    pub currency: String,
    pub base_fare: f64,
    pub base_km: f64,
    pub per_km: f64,
    #[serde(default)]
    pub night_surcharge: f64,
    #[serde(default = "default_night_start")]
    pub night_start_hour: u32,
    #[serde(default = "default_night_end")]
    pub night_end_hour: u32,
    /// Past this distance the per-km price rises by `long_distance_surcharge` (0 = none).
    #[serde(default)]
    pub long_distance_km: f64,
    #[serde(default)]
    pub long_distance_surcharge: f64,
}

fn default_night_start() -> u32 {
    23
}
fn default_night_end() -> u32 {
    6
}

impl FareRule {
    /// Shenzhen 2016 red taxi: 10 Yuan for 2 km, 2.6 Yuan/km after, +30 % from 23:00 to 06:00.
    pub fn shenzhen() -> FareRule {
        FareRule {
            currency: "CNY".into(),
            base_fare: 10.0,
            base_km: 2.0,
            per_km: 2.6,
            night_surcharge: 0.3,
            night_start_hour: 23,
            night_end_hour: 6,
            long_distance_km: 25.0,
            long_distance_surcharge: 0.3,
        }
    }

    /// The fare of a trip of `km` kilometres that starts at local hour `hour`.
    pub fn fare(&self, km: f64, hour: u32) -> f64 {
        let km = km.max(0.0);
        let mut fare = self.base_fare + (km - self.base_km).max(0.0) * self.per_km;
        if self.long_distance_km > 0.0 && km > self.long_distance_km {
            fare += (km - self.long_distance_km) * self.per_km * self.long_distance_surcharge;
        }
        if self.is_night(hour) {
            fare *= 1.0 + self.night_surcharge;
        }
        fare
    }

    pub fn is_night(&self, hour: u32) -> bool {
        if self.night_start_hour > self.night_end_hour {
            hour >= self.night_start_hour || hour < self.night_end_hour
        } else {
            hour >= self.night_start_hour && hour < self.night_end_hour
        }
    }
}

/// A grid cell; row grows to the north, col to the east.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
pub struct Cell {
    pub row: u32,
    pub col: u32,
}

/// Local time of day and week: slot 0..288 (5 minutes each), day 0 = Monday .. 6 = Sunday.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct TimeSlot {
    pub slot: u32,
    pub day: u32,
}

impl TimeSlot {
    /// The slot after this one (wrapping to the next day of the week after midnight).
    pub fn next(self) -> TimeSlot {
        if self.slot + 1 < SLOTS_PER_DAY {
            TimeSlot {
                slot: self.slot + 1,
                day: self.day,
            }
        } else {
            TimeSlot {
                slot: 0,
                day: (self.day + 1) % DAYS_PER_WEEK,
            }
        }
    }
    /// The slot before this one (wrapping to the previous day of the week before midnight).
    pub fn prev(self) -> TimeSlot {
        if self.slot > 0 {
            TimeSlot {
                slot: self.slot - 1,
                day: self.day,
            }
        } else {
            TimeSlot {
                slot: SLOTS_PER_DAY - 1,
                day: (self.day + DAYS_PER_WEEK - 1) % DAYS_PER_WEEK,
            }
        }
    }
    pub fn hour(self) -> u32 {
        self.slot / 12
    }
    /// Index into a per-(slot, day) table.
    pub fn index(self) -> usize {
        (self.day * SLOTS_PER_DAY + self.slot) as usize
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct City {
    pub name: String,
    pub bbox: BBox,
    /// Nominal cell side; the grid itself is the bbox split into rows x cols.
    pub cell_m: f64,
    pub rows: u32,
    pub cols: u32,
    /// IANA time zone used for slot-of-day and day-of-week.
    pub timezone: String,
    pub pois: Vec<Poi>,
    pub fare: FareRule,
    /// Inaccessible cells as `row * cols + col`.
    pub inaccessible: Vec<u32>,
    #[serde(skip)]
    blocked: HashSet<u32>,
    #[serde(skip)]
    tz: Option<chrono_tz::Tz>,
}

impl City {
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        name: impl Into<String>,
        bbox: BBox,
        cell_m: f64,
        rows: u32,
        cols: u32,
        timezone: impl Into<String>,
        pois: Vec<Poi>,
        fare: FareRule,
        inaccessible: Vec<u32>,
    ) -> Result<City, CityError> {
        let mut c = City {
            name: name.into(),
            bbox,
            cell_m,
            rows,
            cols,
            timezone: timezone.into(),
            pois,
            fare,
            inaccessible,
            blocked: HashSet::new(),
            tz: None,
        };
        c.finish()?;
        Ok(c)
    }

    /// Validates and builds the lookup tables; called after deserialising.
    fn finish(&mut self) -> Result<(), CityError> {
        let b = self.bbox;
        let finite = [b.min_lat, b.max_lat, b.min_lng, b.max_lng]
            .iter()
            .all(|v| v.is_finite());
        if !finite || b.min_lat >= b.max_lat || b.min_lng >= b.max_lng {
            return Err(CityError::Invalid(format!(
                "bbox must have min < max and finite values: {b:?}"
            )));
        }
        if self.rows == 0 || self.cols == 0 || self.rows > 10_000 || self.cols > 10_000 {
            return Err(CityError::Invalid(format!(
                "grid {}x{} out of range",
                self.rows, self.cols
            )));
        }
        let n = self.rows * self.cols;
        if let Some(bad) = self.inaccessible.iter().find(|&&c| c >= n) {
            return Err(CityError::Invalid(format!(
                "inaccessible cell {bad} outside the {n}-cell grid"
            )));
        }
        self.inaccessible.sort_unstable();
        self.inaccessible.dedup();
        self.blocked = self.inaccessible.iter().copied().collect();
        self.tz = Some(
            self.timezone
                .parse()
                .map_err(|_| CityError::TimeZone(self.timezone.clone()))?,
        );
        Ok(())
    }

    pub fn from_json(text: &str) -> Result<City, CityError> {
        let c: City = serde_json::from_str(text).map_err(|e| CityError::Invalid(e.to_string()))?;
        c.validated()
    }

    /// Checks a deserialised city (e.g. one embedded in a manifest) and builds its lookup tables.
    pub fn validated(mut self) -> Result<City, CityError> {
        self.finish()?;
        Ok(self)
    }

    pub fn load(path: &Path) -> Result<City, CityError> {
        let text = std::fs::read_to_string(path).map_err(|source| CityError::Io {
            path: path.display().to_string(),
            source,
        })?;
        City::from_json(&text)
    }

    pub fn to_json(&self) -> String {
        serde_json::to_string_pretty(self).expect("city serialises")
    }

    pub fn num_cells(&self) -> u32 {
        self.rows * self.cols
    }

    pub fn cell_id(&self, c: Cell) -> u32 {
        c.row * self.cols + c.col
    }

    pub fn cell_of_id(&self, id: u32) -> Cell {
        Cell {
            row: id / self.cols,
            col: id % self.cols,
        }
    }

    fn lat_step(&self) -> f64 {
        (self.bbox.max_lat - self.bbox.min_lat) / self.rows as f64
    }
    fn lng_step(&self) -> f64 {
        (self.bbox.max_lng - self.bbox.min_lng) / self.cols as f64
    }

    /// The cell containing (lat, lng): the bounding box is half open, `min <= lat < max` (and so for lng),
    /// which is what the OpenAPI document states; None outside it or for non-finite input.
    pub fn cell_at(&self, lat: f64, lng: f64) -> Option<Cell> {
        let b = &self.bbox;
        if !(b.min_lat..b.max_lat).contains(&lat) || !(b.min_lng..b.max_lng).contains(&lng) {
            return None;
        }
        // Just below `max` the division can round up to `rows`: that point is still in the last row.
        let r = ((lat - b.min_lat) / self.lat_step()).floor() as u32;
        let c = ((lng - b.min_lng) / self.lng_step()).floor() as u32;
        Some(Cell {
            row: r.min(self.rows - 1),
            col: c.min(self.cols - 1),
        })
    }

    /// Centre of a cell as (lat, lng).
    pub fn cell_center(&self, c: Cell) -> (f64, f64) {
        (
            self.bbox.min_lat + (c.row as f64 + 0.5) * self.lat_step(),
            self.bbox.min_lng + (c.col as f64 + 0.5) * self.lng_step(),
        )
    }

    /// The signed neighbour of a cell; None when it leaves the grid.
    pub fn offset(&self, c: Cell, dr: i32, dc: i32) -> Option<Cell> {
        let r = c.row as i64 + dr as i64;
        let col = c.col as i64 + dc as i64;
        (r >= 0 && col >= 0 && r < self.rows as i64 && col < self.cols as i64).then_some(Cell {
            row: r as u32,
            col: col as u32,
        })
    }

    /// Where an action leads: None when the move leaves the grid (inaccessibility is checked separately).
    pub fn step(&self, c: Cell, a: Action) -> Option<Cell> {
        let (dr, dc) = a.delta();
        self.offset(c, dr, dc)
    }

    pub fn is_accessible(&self, c: Cell) -> bool {
        !self.blocked.contains(&self.cell_id(c))
    }

    /// The cell an action enters when it stays on the grid and that cell is accessible (STAY and PICKUP
    /// enter the cell they are in); None for a move that would fail.
    pub fn enter(&self, c: Cell, a: Action) -> Option<Cell> {
        self.step(c, a).filter(|n| self.is_accessible(*n))
    }

    /// Every accessible cell, row by row.
    pub fn accessible_cells(&self) -> impl Iterator<Item = Cell> + '_ {
        (0..self.rows)
            .flat_map(move |row| (0..self.cols).map(move |col| Cell { row, col }))
            .filter(|c| self.is_accessible(*c))
    }

    /// Local (slot, day) of a UTC instant in the city's time zone.
    pub fn time_slot(&self, t: DateTime<Utc>) -> TimeSlot {
        let tz = self.tz.expect("city validated");
        let local = tz.from_utc_datetime(&t.naive_utc());
        TimeSlot {
            slot: (local.hour() * 60 + local.minute()) / 5,
            day: local.weekday().num_days_from_monday(),
        }
    }

    /// The absolute slot of a UTC instant (`crate::live`): local date (days since 1970-01-01) times
    /// [`SLOTS_PER_DAY`] plus the local slot of the day, so its slot of the day is [`City::time_slot`]'s.
    pub fn absolute_slot(&self, t: DateTime<Utc>) -> i64 {
        let tz = self.tz.expect("city validated");
        let local = tz.from_utc_datetime(&t.naive_utc());
        let days = local.date_naive().num_days_from_ce() as i64 - UNIX_EPOCH_DAYS_FROM_CE;
        days * SLOTS_PER_DAY as i64 + ((local.hour() * 60 + local.minute()) / 5) as i64
    }

    /// The UTC instant where absolute slot `slot` begins (the inverse of [`City::absolute_slot`]; in a
    /// daylight-saving gap, the slot's first instant that exists).
    pub fn slot_start(&self, slot: i64) -> DateTime<Utc> {
        let tz = self.tz.expect("city validated");
        let per_day = SLOTS_PER_DAY as i64;
        let date = chrono::NaiveDate::from_num_days_from_ce_opt(
            (slot.div_euclid(per_day) + UNIX_EPOCH_DAYS_FROM_CE) as i32,
        )
        .expect("a date chrono represents");
        let minutes = slot.rem_euclid(per_day) * 5;
        let mut local = date
            .and_hms_opt((minutes / 60) as u32, (minutes % 60) as u32, 0)
            .unwrap();
        loop {
            if let Some(t) = tz.from_local_datetime(&local).earliest() {
                return t.with_timezone(&Utc);
            }
            local += chrono::Duration::minutes(1);
        }
    }

    pub fn time_slot_unix(&self, secs: i64) -> Option<TimeSlot> {
        DateTime::<Utc>::from_timestamp(secs, 0).map(|t| self.time_slot(t))
    }

    /// Manhattan distance in cells from `c` to each POI, in `pois` order.
    pub fn poi_distances(&self, c: Cell) -> Vec<u32> {
        self.pois
            .iter()
            .map(|p| match self.cell_at(p.lat, p.lng) {
                Some(pc) => pc.row.abs_diff(c.row) + pc.col.abs_diff(c.col),
                None => self.rows + self.cols,
            })
            .collect()
    }

    /// Approximate great-circle distance in km between two points (equirectangular; fine at city scale).
    pub fn distance_km(a: (f64, f64), b: (f64, f64)) -> f64 {
        let lat = ((a.0 + b.0) / 2.0).to_radians();
        let dy = (a.0 - b.0) * 111.195;
        let dx = (a.1 - b.1) * 111.195 * lat.cos();
        (dx * dx + dy * dy).sqrt()
    }
}

/// Small cities for the tests of every crate (`features = ["fixtures"]` in a dev-dependency).
#[cfg(any(test, feature = "fixtures"))]
pub mod fixtures {
    use super::*;

    /// A 4 x 5 test city around Shenzhen with one blocked cell and two POIs.
    pub fn tiny_city() -> City {
        tiny_city_blocking(vec![7])
    }

    /// The same 4 x 5 city with the given cells (ids) inaccessible.
    pub fn tiny_city_blocking(inaccessible: Vec<u32>) -> City {
        City::new(
            "tiny",
            BBox {
                min_lat: 22.5,
                min_lng: 114.0,
                max_lat: 22.5 + 4.0 * 0.009,
                max_lng: 114.0 + 5.0 * 0.0097,
            },
            1000.0,
            4,
            5,
            "Asia/Shanghai",
            vec![
                Poi {
                    name: "A".into(),
                    kind: PoiKind::Airport,
                    lat: 22.5045,
                    lng: 114.005,
                },
                Poi {
                    name: "M".into(),
                    kind: PoiKind::ShoppingMall,
                    lat: 22.531,
                    lng: 114.044,
                },
            ],
            FareRule::shenzhen(),
            inaccessible,
        )
        .unwrap()
    }
}

#[cfg(test)]
mod tests {
    use super::fixtures::tiny_city;
    use super::*;

    #[test]
    fn cells_round_trip_and_bounds() {
        let c = tiny_city();
        let cell = Cell { row: 2, col: 3 };
        let (lat, lng) = c.cell_center(cell);
        assert_eq!(c.cell_at(lat, lng), Some(cell));
        assert_eq!(c.cell_at(22.4, 114.01), None);
        assert_eq!(c.cell_at(f64::NAN, 114.01), None);
        // Half open: min is in, max is out, and everything just below max is in the last row / column.
        let b = c.bbox;
        let last = Cell {
            row: c.rows - 1,
            col: c.cols - 1,
        };
        let below = |x: f64| f64::from_bits(x.to_bits() - 1);
        assert_eq!(c.cell_at(below(b.max_lat), below(b.max_lng)), Some(last));
        assert_eq!(
            c.cell_at(b.min_lat, b.min_lng),
            Some(Cell { row: 0, col: 0 })
        );
        assert_eq!(c.cell_at(b.max_lat, b.min_lng), None);
        assert_eq!(c.cell_at(b.min_lat, b.max_lng), None);
        assert!(!c.is_accessible(c.cell_of_id(7)));
        assert_eq!(c.step(Cell { row: 3, col: 0 }, Action::N), None);
        assert_eq!(
            c.step(Cell { row: 0, col: 0 }, Action::NE),
            Some(Cell { row: 1, col: 1 })
        );
        assert_eq!(c.poi_distances(Cell { row: 0, col: 0 }), vec![0, 7]);
    }

    #[test]
    fn absolute_slots_agree_with_time_slots_and_invert() {
        let city = fixtures::tiny_city();
        for secs in [1_467_590_400i64, 1_467_633_599, 1_798_761_600] {
            let t = DateTime::<Utc>::from_timestamp(secs, 0).unwrap();
            let abs = city.absolute_slot(t);
            let slot = city.time_slot(t);
            assert_eq!(abs.rem_euclid(SLOTS_PER_DAY as i64), slot.slot as i64);
            // 1970-01-01 was a Thursday (day 3 from Monday).
            assert_eq!(
                (abs.div_euclid(SLOTS_PER_DAY as i64) + 3).rem_euclid(7),
                slot.day as i64
            );
            let start = city.slot_start(abs);
            assert!(start <= t && t - start < chrono::Duration::minutes(5));
            assert_eq!(city.absolute_slot(start), abs);
        }
    }

    #[test]
    fn time_slots_use_local_time() {
        let c = tiny_city();
        // 2016-07-04 00:00 UTC is Monday 08:00 in Shenzhen.
        let t = c.time_slot_unix(1_467_590_400).unwrap();
        assert_eq!(t, TimeSlot { slot: 96, day: 0 });
        assert_eq!(
            TimeSlot { slot: 287, day: 6 }.next(),
            TimeSlot { slot: 0, day: 0 }
        );
    }

    #[test]
    fn shenzhen_fare_rule() {
        let f = FareRule::shenzhen();
        assert_eq!(f.fare(1.5, 12), 10.0);
        assert!((f.fare(10.0, 12) - (10.0 + 8.0 * 2.6)).abs() < 1e-9);
        assert!((f.fare(10.0, 23) - (10.0 + 8.0 * 2.6) * 1.3).abs() < 1e-9);
        assert!(f.is_night(2) && !f.is_night(6));
    }

    #[test]
    fn json_round_trip_and_validation() {
        let c = tiny_city();
        let back = City::from_json(&c.to_json()).unwrap();
        assert_eq!(back, c);
        let mut bad = c.clone();
        bad.inaccessible.push(99);
        assert!(City::from_json(&bad.to_json()).is_err());
    }
}
