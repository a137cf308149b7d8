//! The plausible range of each traffic channel, which ingestion enforces: speed 0-150 km/h, waiting 0-120
//! minutes, and demand and volume at most [`COUNT_HEADROOM`] x the cell's historical p99 (the city's p99 for
//! a cell the profile does not cover). Computed once per profile version, from the profile's rows.
use rustc_hash::FxHashMap as HashMap;

use crate::store::ProfileRow;
use cac_core::features::{TRAFFIC_CHANNELS, TRAFFIC_NAMES};

pub const MAX_SPEED_KMH: f32 = 150.0;
pub const MAX_WAIT_MINUTES: f32 = 120.0;
/// How far above its historical p99 a cell's demand or volume may go (a surge, not a forged 3e38).
pub const COUNT_HEADROOM: f32 = 50.0;
/// The p99 a quiet cell is given at least (counts are per slot, so one event).
const MIN_P99: f32 = 1.0;
/// The demand / volume ceiling before any profile is imported.
pub const COUNT_CAP_WITHOUT_PROFILE: f32 = 1e5;

/// Demand and volume are channels 0 and 1 (`features::TRAFFIC_NAMES`).
const COUNTS: usize = 2;

#[derive(Debug, Clone)]
pub struct TrafficBounds {
    /// (row, col) -> demand and volume ceilings.
    per_cell: HashMap<(u32, u32), [f32; COUNTS]>,
    city: [f32; COUNTS],
}

impl Default for TrafficBounds {
    fn default() -> Self {
        TrafficBounds {
            per_cell: HashMap::default(),
            city: [COUNT_CAP_WITHOUT_PROFILE; COUNTS],
        }
    }
}

/// The 99th percentile (nearest rank) of `v`, sorted in place.
fn p99(v: &mut [f32]) -> f32 {
    if v.is_empty() {
        return 0.0;
    }
    v.sort_by(f32::total_cmp);
    v[((v.len() as f64 * 0.99).ceil() as usize).clamp(1, v.len()) - 1]
}

fn ceiling(p99: f32) -> f32 {
    COUNT_HEADROOM * p99.max(MIN_P99)
}

impl TrafficBounds {
    pub fn from_profile(rows: &[ProfileRow]) -> TrafficBounds {
        if rows.is_empty() {
            return TrafficBounds::default();
        }
        let finite = |v: f32| v.is_finite().then_some(v);
        let mut by_cell: HashMap<(u32, u32), [Vec<f32>; COUNTS]> = HashMap::default();
        let mut all: [Vec<f32>; COUNTS] = Default::default();
        for r in rows {
            let cell = by_cell.entry((r.row, r.col)).or_default();
            for ch in 0..COUNTS {
                if let Some(v) = finite(r.traffic[ch]) {
                    cell[ch].push(v);
                    all[ch].push(v);
                }
            }
        }
        let city = std::array::from_fn(|ch| ceiling(p99(&mut all[ch])));
        let per_cell = by_cell
            .into_iter()
            .map(|(cell, mut vs)| (cell, std::array::from_fn(|ch| ceiling(p99(&mut vs[ch])))))
            .collect();
        TrafficBounds { per_cell, city }
    }

    /// The largest value `channel` may take at (`row`, `col`).
    pub fn max(&self, row: u32, col: u32, channel: usize) -> f32 {
        match channel {
            0 | 1 => self.per_cell.get(&(row, col)).unwrap_or(&self.city)[channel],
            2 => MAX_SPEED_KMH,
            _ => MAX_WAIT_MINUTES,
        }
    }

    /// `v` as the stored f32, or why it is refused.
    pub fn check(&self, row: u32, col: u32, channel: usize, v: f64) -> Result<f32, String> {
        debug_assert!(channel < TRAFFIC_CHANNELS);
        let name = TRAFFIC_NAMES[channel];
        let max = self.max(row, col, channel);
        if !v.is_finite() || v < 0.0 || v > max as f64 {
            return Err(format!(
                "{name} must be a finite number in [0, {max}] for cell ({row}, {col}); got {v}"
            ));
        }
        Ok(v as f32)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn row(row: u32, demand: f32) -> ProfileRow {
        ProfileRow {
            row,
            col: 0,
            slot: 0,
            day: 0,
            traffic: [demand, 10.0, 30.0, 5.0],
        }
    }

    #[test]
    fn counts_are_bounded_by_the_cell_s_p99_and_physical_channels_by_fixed_ranges() {
        // Cell 0: demand 0..=99 (p99 = 98); cell 1: always 0 (a quiet cell gets p99 = 1).
        let mut rows: Vec<ProfileRow> = (0..100).map(|d| row(0, d as f32)).collect();
        rows.extend((0..100).map(|_| row(1, 0.0)));
        let b = TrafficBounds::from_profile(&rows);
        assert_eq!(b.max(0, 0, 0), 50.0 * 98.0);
        assert_eq!(b.max(1, 0, 0), 50.0);
        assert!(b.check(0, 0, 0, 4900.0).is_ok());
        assert!(b.check(0, 0, 0, 4900.5).unwrap_err().contains("demand"));
        assert!(b.check(0, 0, 0, 3e38).is_err());
        // A cell outside the profile gets the city's ceiling.
        assert_eq!(b.max(7, 7, 0), b.city[0]);
        assert!(b.check(0, 0, 2, 150.0).is_ok());
        assert!(b.check(0, 0, 2, 151.0).unwrap_err().contains("speed_kmh"));
        assert!(b.check(0, 0, 3, -1.0).unwrap_err().contains("wait_minutes"));
        assert!(b.check(0, 0, 3, f64::NAN).is_err());
        assert_eq!(
            TrafficBounds::default().max(0, 0, 1),
            COUNT_CAP_WITHOUT_PROFILE
        );
    }
}
