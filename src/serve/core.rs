//! The one request path behind every adapter: validate a vehicle's state, map it to (cell, slot, day), build
//! its features from the traffic snapshot, mask impossible moves, infer, and optionally sample.
use std::sync::Arc;

use chrono::{DateTime, Utc};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::action::{Action, NUM_ACTIONS};
use crate::city::{Cell, City, TimeSlot};
use crate::features::{build_raw, FEATURE_LEN};
use crate::serve::inference::{InferenceError, InferenceHandle};
use crate::serve::snapshot::TrafficSnapshot;

/// A vehicle's state as the adapters hand it over (already decoded from JSON or protobuf).
#[derive(Debug, Clone)]
pub struct StateQuery {
    pub lat: f64,
    pub lng: f64,
    pub time: DateTime<Utc>,
    pub sample: bool,
    pub seed: Option<u64>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
pub struct ActionProb {
    pub action: String,
    pub prob: f32,
    /// Target cell id (`row * cols + col`), absent when the move leaves the grid.
    pub target_cell: Option<u32>,
    /// True when the move was masked because it leads into an inaccessible or out-of-grid cell.
    pub masked: bool,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
pub struct FeatureReport {
    /// Neighbourhood cells (of 25) without traffic data.
    pub missing: u32,
    /// Neighbourhood cells whose live values were too old and fell back to the profile.
    pub stale: u32,
    pub source: String,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
pub struct Decision {
    pub model_version: String,
    pub cell: u32,
    pub row: u32,
    pub col: u32,
    pub slot: u32,
    pub day: u32,
    pub actions: Vec<ActionProb>,
    pub sampled_action: Option<String>,
    pub features: FeatureReport,
}

#[derive(Debug, thiserror::Error)]
pub enum ServeError {
    #[error("{message}")]
    BadInput {
        field: &'static str,
        message: String,
    },
    #[error("the server is overloaded; retry later")]
    Overloaded,
    #[error("{0}")]
    Unavailable(String),
}

pub struct PolicyCore {
    pub city: City,
    pub traffic: Arc<TrafficSnapshot>,
    pub inference: InferenceHandle,
}

impl PolicyCore {
    /// Maps a query to its cell and slot, or says which field is wrong.
    pub fn locate(&self, q: &StateQuery) -> Result<(Cell, TimeSlot), ServeError> {
        for (field, v) in [("lat", q.lat), ("lng", q.lng)] {
            if !v.is_finite() {
                return Err(ServeError::BadInput {
                    field,
                    message: format!("{field} must be a finite number"),
                });
            }
        }
        if !(-90.0..=90.0).contains(&q.lat) || !(-180.0..=180.0).contains(&q.lng) {
            return Err(ServeError::BadInput {
                field: "lat",
                message: "lat/lng out of range".into(),
            });
        }
        let cell = self
            .city
            .cell_at(q.lat, q.lng)
            .ok_or_else(|| ServeError::BadInput {
                field: "lat",
                message: format!(
                    "({}, {}) lies outside the city {} that the model was trained for",
                    q.lat, q.lng, self.city.name
                ),
            })?;
        Ok((cell, self.city.time_slot(q.time)))
    }

    /// Allowed actions from `cell`: moves that stay on the grid and avoid inaccessible cells, plus STAY/PICKUP.
    pub fn action_mask(&self, cell: Cell) -> ([bool; NUM_ACTIONS], [Option<u32>; NUM_ACTIONS]) {
        let mut mask = [true; NUM_ACTIONS];
        let mut target = [None; NUM_ACTIONS];
        for a in Action::ALL {
            let to = self.city.step(cell, a);
            target[a.index()] = to.map(|c| self.city.cell_id(c));
            mask[a.index()] = to.is_some_and(|c| self.city.is_accessible(c));
        }
        (mask, target)
    }

    pub async fn decide(&self, q: &StateQuery) -> Result<Decision, ServeError> {
        let (cell, t) = self.locate(q)?;
        let mut features = vec![0f32; FEATURE_LEN];
        let gaps = build_raw(&self.city, self.traffic.as_ref(), cell, t, &mut features);
        let (mask, target) = self.action_mask(cell);
        let inferred = self
            .inference
            .infer(features, mask)
            .await
            .map_err(|e| match e {
                InferenceError::Overloaded => ServeError::Overloaded,
                InferenceError::Stopped => ServeError::Unavailable(e.to_string()),
            })?;
        let sampled_action = q.sample.then(|| {
            let mut rng = match q.seed {
                Some(s) => ChaCha8Rng::seed_from_u64(s),
                None => ChaCha8Rng::from_os_rng(),
            };
            Action::ALL[crate::policy::sample_index(&inferred.probs, rng.random::<f32>())]
                .name()
                .to_string()
        });
        Ok(Decision {
            model_version: inferred.model_version,
            cell: self.city.cell_id(cell),
            row: cell.row,
            col: cell.col,
            slot: t.slot,
            day: t.day,
            actions: Action::ALL
                .iter()
                .map(|a| ActionProb {
                    action: a.name().into(),
                    prob: inferred.probs[a.index()],
                    target_cell: target[a.index()],
                    masked: !mask[a.index()],
                })
                .collect(),
            sampled_action,
            features: FeatureReport {
                missing: gaps.missing,
                stale: 0,
                source: self.traffic.source.to_string(),
            },
        })
    }
}
