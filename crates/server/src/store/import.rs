//! `cac-server import --data DATA`: loads a prepared data set's train-days traffic table into the store's
//! profile; at start, an empty store is seeded with the served checkpoint's bundled profile instead.
use std::path::Path;

use super::{ProfileRow, Store, StoreError};
use cac_core::city::{City, SLOTS_PER_DAY};
use cac_core::tables::{Split, TrafficTable};

pub const CITY_FILE: &str = "city.json";

/// Every observed state of a data set's traffic table as a profile row; refuses non-finite or negative values.
pub fn profile_rows(city: &City, table: &TrafficTable) -> Result<Vec<ProfileRow>, StoreError> {
    let n = city.num_cells();
    table
        .observed_states()
        .map(|(state, traffic)| {
            if traffic.iter().any(|x| !x.is_finite() || *x < 0.0) {
                return Err(StoreError::Invalid(format!(
                    "state {state} has a non-finite or negative traffic value"
                )));
            }
            let (slot_index, cell) = (state / n, state % n);
            Ok(ProfileRow {
                row: cell / city.cols,
                col: cell % city.cols,
                slot: slot_index % SLOTS_PER_DAY,
                day: slot_index / SLOTS_PER_DAY,
                traffic,
            })
        })
        .collect()
}

/// What an import wrote.
#[derive(Debug, Clone)]
pub struct ImportReport {
    pub city: String,
    pub rows: usize,
    pub profile_version: i64,
}

/// Reads `DATA/city.json` and the train days' traffic table (the profile the data set's models were trained
/// and evaluated with) and writes every observed state into the store's profile.
pub async fn import_profile(store: &Store, data_dir: &Path) -> Result<ImportReport, StoreError> {
    let city =
        City::load(&data_dir.join(CITY_FILE)).map_err(|e| StoreError::Invalid(e.to_string()))?;
    let table = TrafficTable::load(data_dir, &city, Split::Train)
        .map_err(|e| StoreError::Invalid(format!("{}: {e:#}", data_dir.display())))?;
    let rows = profile_rows(&city, &table)?;
    let version = store
        .import_profile(&rows, &city.name, &data_dir.display().to_string())
        .await?;
    Ok(ImportReport {
        city: city.name,
        rows: rows.len(),
        profile_version: version,
    })
}

/// Seeds an empty store with the traffic profile bundled beside the checkpoint `model` (a version folder, or a
/// model folder with `latest`; `cac_core::checkpoint::PROFILE_FILE`), so that a fresh server answers with the
/// features its model was trained on. A store that already has a profile is left alone (`Ok(None)`), and so is
/// a checkpoint that bundles none.
pub async fn seed_from_model(
    store: &Store,
    model: &Path,
) -> Result<Option<ImportReport>, StoreError> {
    if store.profile_version().await? > 0 {
        return Ok(None);
    }
    let invalid = |e: cac_core::checkpoint::CheckpointError| StoreError::Invalid(e.to_string());
    let version = cac_core::checkpoint::resolve(model).map_err(invalid)?;
    let Some((manifest, table)) = cac_core::checkpoint::read_profile(&version).map_err(invalid)?
    else {
        return Ok(None);
    };
    let rows = profile_rows(&manifest.city, &table)?;
    let source = version.join(cac_core::checkpoint::PROFILE_FILE);
    let version = store
        .import_profile(&rows, &manifest.city.name, &source.display().to_string())
        .await?;
    Ok(Some(ImportReport {
        city: manifest.city.name,
        rows: rows.len(),
        profile_version: version,
    }))
}
