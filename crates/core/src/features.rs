//! The feature schemas (docs/design.md §3): the `[C, 5, 5]` tensor of a state, built identically by the
//! trainer, the evaluator and the server from one traffic lookup. A checkpoint records the schema it was
//! trained on (its hash); every builder dispatches on it, so a v1 checkpoint keeps serving beside v2 ones.
//! - **v1** (5 planes): context, then demand, volume, speed and waiting time over the 5 x 5 neighbourhood.
//! - **v2** (8 planes): v1's planes, then whether each neighbourhood cell has a profile row ("known": a
//!   missing cell and a quiet one were the same zeros in v1), then demand summed over coarse blocks around
//!   the vehicle: 3 x 3 cells per block (radius 7) and 5 x 5 cells per block (radius 12). The heuristic looks
//!   4 steps ahead and the planner over the whole city; v1 showed a learner 2 cells only.
//! - **v3** (14 planes): v2's planes, then the live windows of `crate::live` over the neighbourhood:
//!   pickups in the last 15 and 60 minutes, drop-offs in the last 15 and 60 minutes, vacant vehicles in the
//!   last full slot, and a plane whose first two values are the 15- and 60-minute windows' covered share (0
//!   where no feed: "unknown", not "quiet"). The profile planes stay the profile's (the train days' means),
//!   never a live value: the live signals have planes of their own.
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use crate::city::{Cell, City, TimeSlot, DAYS_PER_WEEK};
use crate::live::{self, LiveLookup, NoFeed};

pub const SIDE: usize = 5;
/// Values per plane of the tensor.
pub const PLANE: usize = SIDE * SIDE;
/// The most planes any schema has.
pub const MAX_CHANNELS: usize = 14;
pub const TRAFFIC_CHANNELS: usize = 4;
pub const TRAFFIC_NAMES: [&str; TRAFFIC_CHANNELS] =
    ["demand", "volume", "speed_kmh", "wait_minutes"];
/// Cells per side of v2's coarse blocks, nearest ring first; a block's centre is `block * (i - 2)` cells away.
const COARSE_BLOCKS: [i32; 2] = [3, 5];
/// Offsets the builder reads around the vehicle (the outer ring's reach: 5 * 2 + 2 = 12 cells).
const REACH: i32 = 12;
const REACH_SIDE: usize = 2 * REACH as usize + 1;

/// Traffic values of one (cell, slot, day): demand, volume, speed (km/h), waiting time (minutes).
pub type Traffic = [f32; TRAFFIC_CHANNELS];

/// Anything that knows the traffic of a (cell, slot, day): the data set's table, or the server's snapshot.
pub trait TrafficLookup {
    fn traffic(&self, cell: Cell, t: TimeSlot) -> Option<Traffic>;
}

/// A feature schema: what each plane of a state's tensor holds. The order is the versions'.
#[derive(
    Debug, Clone, Copy, Default, PartialEq, Eq, Hash, Serialize, Deserialize, clap::ValueEnum,
)]
#[serde(rename_all = "lowercase")]
pub enum Schema {
    #[default]
    V1,
    V2,
    V3,
}

impl Schema {
    pub const ALL: [Schema; 3] = [Schema::V1, Schema::V2, Schema::V3];

    pub const fn version(self) -> u32 {
        match self {
            Schema::V1 => 1,
            Schema::V2 => 2,
            Schema::V3 => 3,
        }
    }

    /// Planes of the tensor.
    pub const fn channels(self) -> usize {
        match self {
            Schema::V1 => 5,
            Schema::V2 => 8,
            Schema::V3 => 14,
        }
    }

    /// Whether the schema reads live events (`crate::live`), so its builders need the event feed.
    pub const fn is_live(self) -> bool {
        matches!(self, Schema::V3)
    }

    /// Floats per feature row. (A schema is never empty: no `is_empty`.)
    #[allow(clippy::len_without_is_empty)]
    pub const fn len(self) -> usize {
        self.channels() * PLANE
    }

    /// The canonical description that the schema hash covers; change it and every checkpoint of the
    /// schema is refused.
    fn description(self) -> String {
        let v1 = format!(
            "shape {}x{SIDE}x{SIDE} row-major; \
             ch0 = [row, col, slot, day, manhattan_cells(poi_1..poi_21)] padded with 0; \
             ch1..4 = {} over the 5x5 neighbourhood, i -> dr = 2 - i (north on top), j -> dc = j - 2; \
             missing or outside cells = 0; normalised per element with manifest mean/std",
            self.channels(),
            TRAFFIC_NAMES.join(",")
        );
        let v2 = format!(
            "{v1}; ch5 = 1 where the neighbourhood cell has a finite traffic row else 0; \
             ch6, ch7 = demand summed (f32, row-major, missing = 0) over the blocks of {:?} cells a side \
             centred block * (2 - i), block * (j - 2) cells away",
            COARSE_BLOCKS
        );
        match self {
            Schema::V1 => format!("cac-features v1; {v1}"),
            Schema::V2 => format!("cac-features v2; {v2}"),
            Schema::V3 => format!(
                "cac-features v3; {v2}; ch8, ch9 = pickups, ch10, ch11 = drop-offs over the {:?} slots \
                 before the state's absolute slot (only covered slots), ch12 = distinct vacant vehicles in \
                 the slot before, per neighbourhood cell (outside = 0); ch13[0], ch13[1] = covered share of \
                 each window, rest 0",
                live::WINDOW_SLOTS
            ),
        }
    }

    pub fn hash(self) -> String {
        hex::encode(Sha256::digest(self.description().as_bytes()))
    }

    /// What a checkpoint's manifest records.
    pub fn manifest(self) -> FeatureSchema {
        FeatureSchema {
            version: self.version(),
            hash: self.hash(),
            shape: [self.channels(), SIDE, SIDE],
        }
    }

    /// The schema a manifest names (by its hash), if this build knows it.
    pub fn of_manifest(m: &FeatureSchema) -> Option<Schema> {
        Schema::ALL.into_iter().find(|s| s.hash() == m.hash)
    }

    /// Writes the raw (un-normalised) feature row of a state into `out` ([`Schema::len`] floats), with no
    /// live feed (a v3 row's live windows then read as unknown).
    pub fn build_raw(
        self,
        city: &City,
        traffic: &(impl TrafficLookup + ?Sized),
        cell: Cell,
        t: TimeSlot,
        out: &mut [f32],
    ) -> FeatureGaps {
        self.build_raw_live(city, traffic, &NoFeed, 0, cell, t, out)
    }

    /// [`Schema::build_raw`] with the live events of `live` as of absolute slot `now` (`crate::live`); a
    /// schema without live planes ignores them.
    #[allow(clippy::too_many_arguments)]
    pub fn build_raw_live(
        self,
        city: &City,
        traffic: &(impl TrafficLookup + ?Sized),
        live: &(impl LiveLookup + ?Sized),
        now: i64,
        cell: Cell,
        t: TimeSlot,
        out: &mut [f32],
    ) -> FeatureGaps {
        assert_eq!(out.len(), self.len(), "a {self:?} row");
        out.fill(0.0);
        write_context(city, cell, t, &mut out[..PLANE]);
        let lookup = |dr, dc| finite_traffic(city, traffic, cell, t, dr, dc);
        if self == Schema::V1 {
            return write_neighbourhood(lookup, false, out);
        }
        // One lookup per cell within reach (on the stack: this runs per request); the neighbourhood's planes
        // and the coarse sums read it. North on top: row 0 is dr = +REACH.
        let mut reach = [None; REACH_SIDE * REACH_SIDE];
        for (i, v) in reach.iter_mut().enumerate() {
            let (row, col) = ((i / REACH_SIDE) as i32, (i % REACH_SIDE) as i32);
            *v = lookup(REACH - row, col - REACH);
        }
        let at =
            |dr: i32, dc: i32| reach[(REACH - dr) as usize * REACH_SIDE + (dc + REACH) as usize];
        let gaps = write_neighbourhood(at, true, out);
        for (ring, block) in COARSE_BLOCKS.into_iter().enumerate() {
            let half = block / 2;
            for (k, (dr, dc)) in window().enumerate() {
                let (cr, cc) = (dr * block, dc * block);
                let mut sum = 0f32;
                for r in (cr - half..=cr + half).rev() {
                    for c in cc - half..=cc + half {
                        if let Some(tr) = at(r, c) {
                            sum += tr[0];
                        }
                    }
                }
                out[(6 + ring) * PLANE + k] = sum;
            }
        }
        self.build_live_planes(city, live, cell, now, out);
        gaps
    }

    /// Writes a live schema's live planes of `out` (a row whose live planes are zero, as
    /// [`Schema::build_raw`] leaves them) from `live` as of absolute slot `now`; nothing for other schemas.
    /// `build_raw` then this is `build_raw_live`, bit for bit: a server may keep the first part.
    pub fn build_live_planes(
        self,
        city: &City,
        live: &(impl LiveLookup + ?Sized),
        cell: Cell,
        now: i64,
        out: &mut [f32],
    ) {
        if self.is_live() {
            write_live(city, live, cell, now, out);
        }
    }
}

/// Planes 8-13 of v3: the live windows of each neighbourhood cell and the windows' coverage.
fn write_live(
    city: &City,
    live: &(impl LiveLookup + ?Sized),
    cell: Cell,
    now: i64,
    out: &mut [f32],
) {
    for (k, (dr, dc)) in window().enumerate() {
        let Some(n) = city.offset(cell, dr, dc) else {
            continue;
        };
        let w = live.cell_windows(n, now);
        out[8 * PLANE + k] = w.pickups[0];
        out[9 * PLANE + k] = w.pickups[1];
        out[10 * PLANE + k] = w.dropoffs[0];
        out[11 * PLANE + k] = w.dropoffs[1];
        out[12 * PLANE + k] = w.supply;
    }
    let covered = live::coverage(live, now);
    out[13 * PLANE..13 * PLANE + 2].copy_from_slice(&covered);
}

/// The neighbourhood's offsets in tensor order: `k = i * 5 + j` holds `dr = 2 - i`, `dc = j - 2`.
fn window() -> impl Iterator<Item = (i32, i32)> {
    (0..SIDE as i32).flat_map(|i| (0..SIDE as i32).map(move |j| (2 - i, j - 2)))
}

/// Plane 0: where and when, and the distances to the points of interest.
fn write_context(city: &City, cell: Cell, t: TimeSlot, ctx: &mut [f32]) {
    ctx[0] = cell.row as f32;
    ctx[1] = cell.col as f32;
    ctx[2] = t.slot as f32;
    ctx[3] = t.day as f32;
    for (i, d) in city
        .poi_distances(cell)
        .into_iter()
        .take(PLANE - 4)
        .enumerate()
    {
        ctx[4 + i] = d as f32;
    }
}

/// The traffic of the cell `dr, dc` away, if it is on the grid and its row is finite. A non-finite value
/// (a broken or hostile store row) is never fed to the network: the cell counts as missing, as one without
/// data does.
fn finite_traffic(
    city: &City,
    traffic: &(impl TrafficLookup + ?Sized),
    cell: Cell,
    t: TimeSlot,
    dr: i32,
    dc: i32,
) -> Option<Traffic> {
    city.offset(cell, dr, dc)
        .and_then(|n| traffic.traffic(n, t))
        .filter(|tr| tr.iter().all(|v| v.is_finite()))
}

/// Planes 1-4 (the traffic of each neighbourhood cell `lookup(dr, dc)` finds) and, with `known`, plane 5
/// (1 where it found one); counts the cells it did not.
fn write_neighbourhood(
    lookup: impl Fn(i32, i32) -> Option<Traffic>,
    known: bool,
    out: &mut [f32],
) -> FeatureGaps {
    let mut gaps = FeatureGaps::default();
    for (k, (dr, dc)) in window().enumerate() {
        let Some(tr) = lookup(dr, dc) else {
            gaps.missing += 1;
            continue;
        };
        for (ch, v) in tr.iter().enumerate() {
            out[(ch + 1) * PLANE + k] = *v;
        }
        if known {
            out[5 * PLANE + k] = 1.0;
        }
    }
    gaps
}

/// Which weekday's profile answers for each weekday (`day[d]`): `d` itself when the profile holds any row of
/// it; else the nearest seen weekday of the same kind (Monday to Friday, or the weekend), the earlier one on
/// a tie; else the nearest seen weekday. A data set of five weekdays thus still has a profile on a Sunday
/// (Friday's), which an all-missing neighbourhood would not give. With no day seen every day stands for
/// itself. The trainer's and the evaluator's profile (`tables::TrafficTable`) and the server's snapshot both
/// read through this rule.
pub fn weekday_stand_ins(seen: [bool; DAYS_PER_WEEK as usize]) -> [u32; DAYS_PER_WEEK as usize] {
    let n = DAYS_PER_WEEK as usize;
    let weekend = |d: usize| d >= 5;
    std::array::from_fn(|d| {
        if seen[d] || !seen.iter().any(|&s| s) {
            return d as u32;
        }
        // Cyclic distance, the earlier day first on a tie.
        let by_distance = (1..n).flat_map(|k| [(d + n - k) % n, (d + k) % n]);
        let same_kind = by_distance
            .clone()
            .find(|&e| seen[e] && weekend(e) == weekend(d));
        same_kind
            .or_else(|| by_distance.clone().find(|&e| seen[e]))
            .expect("some day is seen") as u32
    })
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FeatureSchema {
    pub version: u32,
    pub hash: String,
    pub shape: [usize; 3],
}

/// Per-element mean and standard deviation (one per feature of the schema), computed on the training set.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Normalization {
    pub mean: Vec<f32>,
    pub std: Vec<f32>,
}

impl Normalization {
    pub fn identity(schema: Schema) -> Normalization {
        Normalization {
            mean: vec![0.0; schema.len()],
            std: vec![1.0; schema.len()],
        }
    }

    /// Mean and std of raw feature rows; a constant element gets std 1 so it normalises to 0.
    pub fn fit<'a>(schema: Schema, rows: impl Iterator<Item = &'a [f32]>) -> Normalization {
        let mut n = 0f64;
        let mut sum = vec![0f64; schema.len()];
        let mut sq = vec![0f64; schema.len()];
        for r in rows {
            n += 1.0;
            for (i, &v) in r.iter().enumerate() {
                sum[i] += v as f64;
                sq[i] += (v as f64) * (v as f64);
            }
        }
        let n = n.max(1.0);
        let mean: Vec<f32> = sum.iter().map(|s| (s / n) as f32).collect();
        let std = sq
            .iter()
            .zip(&sum)
            .map(|(q, s)| {
                let var = (q / n - (s / n).powi(2)).max(0.0);
                if var.sqrt() < 1e-6 {
                    1.0
                } else {
                    var.sqrt() as f32
                }
            })
            .collect();
        Normalization { mean, std }
    }

    pub fn validate(&self, schema: Schema) -> Result<(), String> {
        let len = schema.len();
        if self.mean.len() != len || self.std.len() != len {
            return Err(format!(
                "normalisation needs {len} means and stds ({schema:?})"
            ));
        }
        if self.mean.iter().chain(&self.std).any(|v| !v.is_finite())
            || self.std.iter().any(|&s| s <= 0.0)
        {
            return Err("normalisation has non-finite values or non-positive std".into());
        }
        Ok(())
    }

    pub fn apply(&self, raw: &mut [f32]) {
        for ((v, m), s) in raw.iter_mut().zip(&self.mean).zip(&self.std) {
            *v = (*v - m) / s;
        }
    }
}

/// What the builder could not fill: neighbourhood cells outside the grid or without traffic data.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct FeatureGaps {
    pub missing: u32,
}

#[cfg(test)]
mod tests {
    #[test]
    fn an_unseen_weekday_stands_in_for_the_nearest_of_its_kind() {
        use super::weekday_stand_ins;
        let all = [true; 7];
        assert_eq!(weekday_stand_ins(all), [0, 1, 2, 3, 4, 5, 6]);
        assert_eq!(weekday_stand_ins([false; 7]), [0, 1, 2, 3, 4, 5, 6]);
        // Monday to Friday only: no weekend day to borrow from, so the nearest day: Saturday reads Friday,
        // Sunday Monday.
        let weekdays = [true, true, true, true, true, false, false];
        assert_eq!(weekday_stand_ins(weekdays), [0, 1, 2, 3, 4, 4, 0]);
        // A missing Wednesday reads Tuesday (the earlier on a tie); a missing Sunday reads Saturday.
        let gaps = [true, true, false, true, true, true, false];
        assert_eq!(weekday_stand_ins(gaps), [0, 1, 1, 3, 4, 5, 5]);
    }

    use super::*;
    use crate::city::fixtures::tiny_city;

    struct Flat;
    impl TrafficLookup for Flat {
        fn traffic(&self, cell: Cell, _t: TimeSlot) -> Option<Traffic> {
            Some([cell.row as f32, cell.col as f32, 30.0, 2.0])
        }
    }

    #[test]
    fn layout_is_north_up_and_counts_outside_cells() {
        let city = tiny_city();
        let mut f = vec![0.0; Schema::V1.len()];
        let gaps = Schema::V1.build_raw(
            &city,
            &Flat,
            Cell { row: 0, col: 0 },
            TimeSlot { slot: 10, day: 3 },
            &mut f,
        );
        assert_eq!(&f[..4], &[0.0, 0.0, 10.0, 3.0]);
        assert_eq!(&f[4..6], &[0.0, 7.0]);
        // Channel 1 (demand = row here): top row of the window is dr = +2.
        assert_eq!(f[25 + 2], 2.0);
        assert_eq!(f[25 + 2 * 5 + 2], 0.0);
        // Bottom two rows and left two columns are outside the grid: 25 - 9 inside.
        assert_eq!(gaps.missing, 16);
    }

    #[test]
    fn a_non_finite_traffic_value_counts_as_missing_and_is_not_written() {
        struct Poisoned;
        impl TrafficLookup for Poisoned {
            fn traffic(&self, cell: Cell, _t: TimeSlot) -> Option<Traffic> {
                let bad = if cell.row == 1 {
                    f32::INFINITY
                } else {
                    f32::NAN
                };
                Some([bad, 1.0, 30.0, 2.0])
            }
        }
        let city = tiny_city();
        for schema in Schema::ALL {
            let mut f = vec![0.0; schema.len()];
            let gaps = schema.build_raw(
                &city,
                &Poisoned,
                Cell { row: 0, col: 0 },
                TimeSlot { slot: 10, day: 3 },
                &mut f,
            );
            assert_eq!(gaps.missing, 25);
            assert!(f.iter().all(|v| v.is_finite()));
            assert!(f[25..].iter().all(|&v| v == 0.0), "{schema:?}");
        }
    }

    #[test]
    fn v1_keeps_the_hash_its_checkpoints_record() {
        // models/default and every v1 checkpoint record this hash; a changed description would refuse them.
        assert_eq!(
            Schema::V1.hash(),
            "28e698d013175e2f3aa73a7762b8d56defa6d49eb2f094d8f2deacc752c267bc"
        );
        assert_ne!(Schema::V1.hash(), Schema::V2.hash());
        // models/default (since 2026-12-22) records v3's.
        assert_eq!(
            Schema::V3.hash(),
            "6672b0de851f4de649cda5ebe696766dbfc3795f974e88376077a05af415e8c0"
        );
        for s in Schema::ALL {
            assert_eq!(Schema::of_manifest(&s.manifest()), Some(s));
            assert!(s.channels() <= MAX_CHANNELS);
        }
    }

    #[test]
    fn v2_starts_with_v1_and_adds_known_cells_and_coarse_demand() {
        let city = tiny_city();
        let (cell, t) = (Cell { row: 1, col: 2 }, TimeSlot { slot: 10, day: 3 });
        let mut v1 = vec![0.0; Schema::V1.len()];
        let mut v2 = vec![0.0; Schema::V2.len()];
        let g1 = Schema::V1.build_raw(&city, &Flat, cell, t, &mut v1);
        let g2 = Schema::V2.build_raw(&city, &Flat, cell, t, &mut v2);
        assert_eq!(g1, g2);
        assert_eq!(&v2[..v1.len()], &v1[..]);
        // Known: 1 exactly where the neighbourhood cell is on the grid.
        for (k, (dr, dc)) in window().enumerate() {
            let on_grid = city.offset(cell, dr, dc).is_some();
            assert_eq!(
                v2[5 * PLANE + k],
                if on_grid { 1.0 } else { 0.0 },
                "{dr},{dc}"
            );
        }
        // Demand is the row here: the centre 3 x 3 block sums the rows around the vehicle's on the grid.
        let want: f32 = (-1..=1)
            .flat_map(|dr| (-1..=1).map(move |dc| (dr, dc)))
            .filter_map(|(dr, dc)| city.offset(cell, dr, dc))
            .map(|c| c.row as f32)
            .sum();
        assert_eq!(v2[6 * PLANE + 12], want);
        // The outer ring's centre block (5 x 5) covers the inner one's.
        assert!(v2[7 * PLANE + 12] >= want);
    }

    #[test]
    fn v3_starts_with_v2_and_adds_causal_live_windows_that_tell_quiet_from_unknown() {
        use crate::live::LiveTally;
        let city = tiny_city();
        let (cell, t) = (Cell { row: 1, col: 2 }, TimeSlot { slot: 10, day: 3 });
        let now = 1000;
        let mut v2 = vec![0.0; Schema::V2.len()];
        let mut unknown = vec![0.0; Schema::V3.len()];
        Schema::V2.build_raw(&city, &Flat, cell, t, &mut v2);
        Schema::V3.build_raw(&city, &Flat, cell, t, &mut unknown);
        assert_eq!(&unknown[..v2.len()], &v2[..]);
        assert!(unknown[v2.len()..].iter().all(|&v| v == 0.0));
        // A covered, quiet hour differs from no feed only in the coverage values.
        let quiet = LiveTally::new(Some(now - 100));
        let mut q = vec![0.0; Schema::V3.len()];
        Schema::V3.build_raw_live(&city, &Flat, &quiet.view(&city), now, cell, t, &mut q);
        assert_eq!(&q[13 * PLANE..13 * PLANE + 3], &[1.0, 1.0, 0.0]);
        assert_ne!(q, unknown);
        // Events of the vehicle's own cell land in the centre (k = 12); the state's own slot is not read.
        let mut busy = LiveTally::new(Some(now - 100));
        let id = city.cell_id(cell);
        busy.pickup(id, now - 1);
        busy.pickup(id, now - 10);
        busy.pickup(id, now);
        busy.dropoff(id, now - 2);
        busy.vacant(3, id, now - 1, 0);
        let mut b = vec![0.0; Schema::V3.len()];
        Schema::V3.build_raw_live(&city, &Flat, &busy.view(&city), now, cell, t, &mut b);
        let plane = |p: usize| b[p * PLANE + 12];
        assert_eq!(
            [plane(8), plane(9), plane(10), plane(11), plane(12)],
            [1.0, 2.0, 1.0, 1.0, 1.0]
        );
        assert_eq!(
            &b[..v2.len()],
            &v2[..],
            "live events never touch the profile planes"
        );
    }

    #[test]
    fn normalisation_fits_and_applies() {
        let len = Schema::V1.len();
        let rows = [vec![1.0f32; len], vec![3.0f32; len]];
        let n = Normalization::fit(Schema::V1, rows.iter().map(|r| r.as_slice()));
        assert!((n.mean[0] - 2.0).abs() < 1e-6 && (n.std[0] - 1.0).abs() < 1e-6);
        let mut x = vec![3.0f32; len];
        n.apply(&mut x);
        assert!((x[5] - 1.0).abs() < 1e-6);
        assert!(n.validate(Schema::V1).is_ok());
        assert!(n.validate(Schema::V2).is_err());
        assert_eq!(Schema::V1.hash().len(), 64);
    }
}
