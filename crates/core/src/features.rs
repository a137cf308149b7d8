//! Feature schema v1 (docs/design.md §3): the `[5, 5, 5]` tensor of a state, built identically by the trainer, the
//! evaluator and the server from one traffic lookup.
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use crate::city::{Cell, City, TimeSlot, DAYS_PER_WEEK};

pub const SCHEMA_VERSION: u32 = 1;
pub const CHANNELS: usize = 5;
pub const SIDE: usize = 5;
pub const FEATURE_LEN: usize = CHANNELS * SIDE * SIDE;
pub const TRAFFIC_CHANNELS: usize = 4;
pub const TRAFFIC_NAMES: [&str; TRAFFIC_CHANNELS] =
    ["demand", "volume", "speed_kmh", "wait_minutes"];

/// Traffic values of one (cell, slot, day): demand, volume, speed (km/h), waiting time (minutes).
pub type Traffic = [f32; TRAFFIC_CHANNELS];

/// Anything that knows the traffic of a (cell, slot, day): the data set's table, or the server's snapshot.
pub trait TrafficLookup {
    fn traffic(&self, cell: Cell, t: TimeSlot) -> Option<Traffic>;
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

/// The canonical description that the schema hash covers; change it and every checkpoint is refused.
fn schema_description() -> String {
    format!(
        "cac-features v{SCHEMA_VERSION}; shape {CHANNELS}x{SIDE}x{SIDE} row-major; \
         ch0 = [row, col, slot, day, manhattan_cells(poi_1..poi_21)] padded with 0; \
         ch1..4 = {} over the 5x5 neighbourhood, i -> dr = 2 - i (north on top), j -> dc = j - 2; \
         missing or outside cells = 0; normalised per element with manifest mean/std",
        TRAFFIC_NAMES.join(",")
    )
}

pub fn schema_hash() -> String {
    hex::encode(Sha256::digest(schema_description().as_bytes()))
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FeatureSchema {
    pub version: u32,
    pub hash: String,
    pub shape: [usize; 3],
}

impl FeatureSchema {
    pub fn current() -> FeatureSchema {
        FeatureSchema {
            version: SCHEMA_VERSION,
            hash: schema_hash(),
            shape: [CHANNELS, SIDE, SIDE],
        }
    }
}

/// Per-element mean and standard deviation (125 each), computed on the training set.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Normalization {
    pub mean: Vec<f32>,
    pub std: Vec<f32>,
}

impl Normalization {
    pub fn identity() -> Normalization {
        Normalization {
            mean: vec![0.0; FEATURE_LEN],
            std: vec![1.0; FEATURE_LEN],
        }
    }

    /// Mean and std of raw feature rows; a constant element gets std 1 so it normalises to 0.
    pub fn fit<'a>(rows: impl Iterator<Item = &'a [f32]>) -> Normalization {
        let mut n = 0f64;
        let mut sum = vec![0f64; FEATURE_LEN];
        let mut sq = vec![0f64; FEATURE_LEN];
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

    pub fn validate(&self) -> Result<(), String> {
        if self.mean.len() != FEATURE_LEN || self.std.len() != FEATURE_LEN {
            return Err(format!("normalisation needs {FEATURE_LEN} means and stds"));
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

/// Writes the raw (un-normalised) feature vector of a state into `out` (125 floats).
pub fn build_raw(
    city: &City,
    traffic: &(impl TrafficLookup + ?Sized),
    cell: Cell,
    t: TimeSlot,
    out: &mut [f32],
) -> FeatureGaps {
    assert_eq!(out.len(), FEATURE_LEN);
    out.fill(0.0);
    let plane = SIDE * SIDE;
    let ctx = &mut out[..plane];
    ctx[0] = cell.row as f32;
    ctx[1] = cell.col as f32;
    ctx[2] = t.slot as f32;
    ctx[3] = t.day as f32;
    for (i, d) in city
        .poi_distances(cell)
        .into_iter()
        .take(plane - 4)
        .enumerate()
    {
        ctx[4 + i] = d as f32;
    }
    let mut gaps = FeatureGaps::default();
    for i in 0..SIDE {
        for j in 0..SIDE {
            let dr = 2 - i as i32;
            let dc = j as i32 - 2;
            // A non-finite value (a broken or hostile store row) is never fed to the network: the cell
            // counts as missing, as one without data does.
            let value = city
                .offset(cell, dr, dc)
                .and_then(|n| traffic.traffic(n, t))
                .filter(|tr| tr.iter().all(|v| v.is_finite()));
            match value {
                Some(tr) => {
                    for (ch, v) in tr.iter().enumerate() {
                        out[(ch + 1) * plane + i * SIDE + j] = *v;
                    }
                }
                None => gaps.missing += 1,
            }
        }
    }
    gaps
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
        let mut f = vec![0.0; FEATURE_LEN];
        let gaps = build_raw(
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
        let mut f = vec![0.0; FEATURE_LEN];
        let gaps = build_raw(
            &city,
            &Poisoned,
            Cell { row: 0, col: 0 },
            TimeSlot { slot: 10, day: 3 },
            &mut f,
        );
        assert_eq!(gaps.missing, 25);
        assert!(f.iter().all(|v| v.is_finite()));
        assert!(f[25..].iter().all(|&v| v == 0.0));
    }

    #[test]
    fn normalisation_fits_and_applies() {
        let rows = [vec![1.0f32; FEATURE_LEN], vec![3.0f32; FEATURE_LEN]];
        let n = Normalization::fit(rows.iter().map(|r| r.as_slice()));
        assert!((n.mean[0] - 2.0).abs() < 1e-6 && (n.std[0] - 1.0).abs() < 1e-6);
        let mut x = vec![3.0f32; FEATURE_LEN];
        n.apply(&mut x);
        assert!((x[5] - 1.0).abs() < 1e-6);
        assert!(n.validate().is_ok());
        assert_eq!(schema_hash().len(), 64);
    }
}
