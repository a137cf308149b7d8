//! `cac-server import --data DATA`: loads a prepared data set's traffic table into the store's profile.
//!
//! TODO(dataset): [`DatasetTraffic`] is a small stand-in reader of `DATA/traffic.safetensors`; replace it with
//! `dataset::TrafficTable` once `src/dataset.rs` is on main (both implement [`TrafficLookup`] over the same file).
use std::path::Path;

use safetensors::{Dtype, SafeTensors};

use super::{ProfileRow, Store, StoreError};
use crate::city::{Cell, City, TimeSlot, DAYS_PER_WEEK, SLOTS_PER_DAY};
use crate::features::{Traffic, TrafficLookup, TRAFFIC_CHANNELS};

pub const TRAFFIC_FILE: &str = "traffic.safetensors";
pub const CITY_FILE: &str = "city.json";

/// A data set's traffic table: `traffic` F32 `[num_cells * 2016, 4]` indexed by state index
/// `(day * 288 + slot) * num_cells + row * cols + col`, and `observed` U8 `[num_cells * 2016]`.
pub struct DatasetTraffic {
    num_cells: usize,
    cols: u32,
    values: Vec<Traffic>,
    observed: Vec<bool>,
}

impl DatasetTraffic {
    pub fn load(data_dir: &Path, city: &City) -> Result<DatasetTraffic, StoreError> {
        let path = data_dir.join(TRAFFIC_FILE);
        let bad = |m: String| StoreError::Invalid(format!("{}: {m}", path.display()));
        let bytes = std::fs::read(&path).map_err(|e| bad(e.to_string()))?;
        let st = SafeTensors::deserialize(&bytes).map_err(|e| bad(e.to_string()))?;
        let num_cells = city.num_cells() as usize;
        let states = num_cells * (SLOTS_PER_DAY * DAYS_PER_WEEK) as usize;
        let traffic = st.tensor("traffic").map_err(|e| bad(e.to_string()))?;
        if traffic.dtype() != Dtype::F32 || traffic.shape() != [states, TRAFFIC_CHANNELS] {
            return Err(bad(format!(
                "tensor traffic is {:?} {:?}, expected F32 [{states}, {TRAFFIC_CHANNELS}] for the {}x{} grid",
                traffic.dtype(),
                traffic.shape(),
                city.rows,
                city.cols
            )));
        }
        let observed = st.tensor("observed").map_err(|e| bad(e.to_string()))?;
        if observed.dtype() != Dtype::U8 || observed.shape() != [states] {
            return Err(bad(format!(
                "tensor observed is {:?} {:?}, expected U8 [{states}]",
                observed.dtype(),
                observed.shape()
            )));
        }
        let values: Vec<Traffic> = traffic
            .data()
            .chunks_exact(4 * TRAFFIC_CHANNELS)
            .map(|c| {
                std::array::from_fn(|i| f32::from_le_bytes(c[4 * i..4 * i + 4].try_into().unwrap()))
            })
            .collect();
        if let Some(i) = values
            .iter()
            .position(|v| v.iter().any(|x| !x.is_finite() || *x < 0.0))
        {
            return Err(bad(format!(
                "state {i} has a non-finite or negative traffic value"
            )));
        }
        Ok(DatasetTraffic {
            num_cells,
            cols: city.cols,
            values,
            observed: observed.data().iter().map(|&b| b != 0).collect(),
        })
    }

    pub fn state_index(&self, cell: Cell, t: TimeSlot) -> usize {
        t.index() * self.num_cells + (cell.row * self.cols + cell.col) as usize
    }

    /// Every observed state as a profile row.
    pub fn profile_rows(&self) -> Vec<ProfileRow> {
        let mut out = Vec::new();
        for (i, v) in self.values.iter().enumerate() {
            if !self.observed[i] {
                continue;
            }
            let (st, cell) = (i / self.num_cells, (i % self.num_cells) as u32);
            out.push(ProfileRow {
                row: cell / self.cols,
                col: cell % self.cols,
                slot: st as u32 % SLOTS_PER_DAY,
                day: st as u32 / SLOTS_PER_DAY,
                traffic: *v,
            });
        }
        out
    }
}

impl TrafficLookup for DatasetTraffic {
    fn traffic(&self, cell: Cell, t: TimeSlot) -> Option<Traffic> {
        let i = self.state_index(cell, t);
        self.observed
            .get(i)
            .copied()
            .unwrap_or(false)
            .then(|| self.values[i])
    }
}

/// What an import wrote.
#[derive(Debug, Clone)]
pub struct ImportReport {
    pub city: String,
    pub rows: usize,
    pub profile_version: i64,
}

/// Reads `DATA/city.json` and `DATA/traffic.safetensors` and writes every observed state into the profile.
pub async fn import_profile(store: &Store, data_dir: &Path) -> Result<ImportReport, StoreError> {
    let city =
        City::load(&data_dir.join(CITY_FILE)).map_err(|e| StoreError::Invalid(e.to_string()))?;
    let table = DatasetTraffic::load(data_dir, &city)?;
    let rows = table.profile_rows();
    let version = store
        .import_profile(&rows, &city.name, &data_dir.display().to_string())
        .await?;
    Ok(ImportReport {
        city: city.name,
        rows: rows.len(),
        profile_version: version,
    })
}
