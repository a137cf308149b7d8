//! The policy map the operator console draws: every cell of the serving city at one time slot, with the
//! active model's distribution for each accessible cell (all of them in one forward pass), its entropy,
//! and the traffic the cell's own features come from. The features and masks are built exactly as the
//! request path builds them ([`crate::serving::core`]), so the map shows what a vehicle there would be told.
use std::time::Instant;

use serde::{Deserialize, Serialize};

use crate::features::snapshot::Origin;
use crate::serving::core::{action_mask, features_of, PolicyCore, ServeError};
use cac_core::action::{Action, NUM_ACTIONS};
use cac_core::city::{Cell, TimeSlot, SLOTS_PER_DAY};

/// The traffic channels of a cell, in the order of [`CellView::traffic`].
pub const CHANNELS: [&str; 4] = ["demand", "volume", "speed_kmh", "wait_minutes"];

/// Where a cell's own traffic values come from at the map's time.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum TrafficOrigin {
    /// A live observation within the live age limit.
    Live,
    /// The historical profile of that slot and weekday (no live value).
    Historical,
    /// A live value older than the limit: the profile is used when there is one (`traffic` then set).
    Stale,
    /// Neither live nor historical data.
    Missing,
}

impl From<Origin> for TrafficOrigin {
    fn from(o: Origin) -> TrafficOrigin {
        match o {
            Origin::Live => TrafficOrigin::Live,
            Origin::Profile => TrafficOrigin::Historical,
            Origin::StaleProfile | Origin::StaleMissing => TrafficOrigin::Stale,
            Origin::Missing => TrafficOrigin::Missing,
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
pub struct CellView {
    /// `row * cols + col`.
    pub cell: u32,
    pub row: u32,
    pub col: u32,
    pub accessible: bool,
    /// The served distribution in action order (`PolicyMap::actions`); absent for an inaccessible cell.
    pub probs: Option<Vec<f32>>,
    /// The most likely move and its probability.
    pub top_action: Option<String>,
    pub top_prob: Option<f32>,
    /// Entropy of `probs` in nats (at most ln 10 = 2.303): where the policy is unsure.
    pub entropy: Option<f32>,
    /// The cell's own traffic in the order of `PolicyMap::channels`, when there is any.
    pub traffic: Option<Vec<f32>>,
    pub origin: TrafficOrigin,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
pub struct PoiMark {
    pub name: String,
    pub kind: String,
    pub row: u32,
    pub col: u32,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
pub struct PolicyMap {
    /// `name/version` of the model that computed every distribution.
    pub model_version: String,
    pub city: String,
    pub rows: u32,
    pub cols: u32,
    /// The city's bounding box: `[min_lat, min_lng, max_lat, max_lng]`; row 0 is the southern edge.
    pub bbox: [f64; 4],
    pub slot: u32,
    pub day: u32,
    /// True when neither slot nor day was asked for (both are the city's clock now).
    pub now: bool,
    /// Action names in the order of `CellView::probs`.
    pub actions: Vec<String>,
    /// Channel names in the order of `CellView::traffic`.
    pub channels: Vec<String>,
    pub pois: Vec<PoiMark>,
    /// Every cell of the grid, in cell id order.
    pub cells: Vec<CellView>,
    /// Time of the one forward pass over every accessible cell on the inference thread and the hand-off, in milliseconds.
    pub inference_ms: f64,
}

/// The map's time: a slot (five minutes of the day, 0 ..= 287) and a weekday (0 = Monday), or now.
#[derive(Debug, Clone, Copy, Default, Deserialize, utoipa::IntoParams)]
#[serde(deny_unknown_fields)]
#[into_params(parameter_in = Query)]
pub struct MapTime {
    /// Five-minute slot of the day, 0 ..= 287 (absent: the city's slot now).
    #[param(minimum = 0, maximum = 287)]
    pub slot: Option<u32>,
    /// Day of the week, 0 (Monday) ..= 6 (absent: the city's weekday now).
    #[param(minimum = 0, maximum = 6)]
    pub day: Option<u32>,
}

/// One map at a time: each is a large pass on the inference thread, which serving shares.
static ONE_AT_A_TIME: tokio::sync::Mutex<()> = tokio::sync::Mutex::const_new(());

/// Entropy in nats of a distribution.
pub fn entropy(probs: &[f32]) -> f32 {
    probs
        .iter()
        .filter(|&&p| p > 0.0)
        .map(|&p| -p * p.ln())
        .sum()
}

/// The map of the active model at `at`.
pub async fn policy_map(core: &PolicyCore, at: MapTime) -> Result<PolicyMap, ServeError> {
    let model = core.active_model();
    let city = &model.city;
    // What is not asked for comes from the city's clock.
    let wall = core.clock().now();
    let clock = city.time_slot(wall);
    let time = TimeSlot {
        slot: at.slot.unwrap_or(clock.slot),
        day: at.day.unwrap_or(clock.day),
    };
    if time.slot >= SLOTS_PER_DAY {
        let why = format!("slot must lie in 0 ..= {}", SLOTS_PER_DAY - 1);
        return Err(ServeError::bad("slot", why));
    }
    if time.day >= 7 {
        return Err(ServeError::bad("day", "day must lie in 0 ..= 6"));
    }
    let now = at.slot.is_none() && at.day.is_none();
    let now_ms = wall.timestamp_millis();
    let snapshot = core.traffic().snapshot();
    // A live schema reads the events as of now; at another time asked for, its live windows are unknown.
    let live_now = now.then(|| city.absolute_slot(wall));
    let masking = core.options().mask_actions;
    let cells: Vec<Cell> = (0..city.num_cells())
        .map(|id| city.cell_of_id(id))
        .collect();
    let accessible: Vec<Cell> = city.accessible_cells().collect();
    let len = model.schema.len();
    let mut features = vec![0f32; accessible.len() * len];
    let mut masks = Vec::with_capacity(accessible.len() * NUM_ACTIONS);
    for (c, out) in accessible.iter().zip(features.chunks_exact_mut(len)) {
        features_of(&model, &snapshot, now_ms, (*c, time, live_now), out);
        masks.extend_from_slice(&action_mask(city, *c).0);
    }
    let started = Instant::now();
    let probs = {
        let _one = ONE_AT_A_TIME.lock().await;
        core.models()
            .inference()
            .forward_pass(model.clone(), features, masking.then_some(masks))
            .await?
    };
    let inference_ms = started.elapsed().as_secs_f64() * 1e3;
    let mut rows = accessible
        .iter()
        .zip(probs.chunks_exact(NUM_ACTIONS))
        .peekable();
    let mut out = Vec::with_capacity(cells.len());
    for c in cells {
        let (traffic, origin) = snapshot.lookup(c, time, now_ms);
        let mut v = CellView {
            cell: city.cell_id(c),
            row: c.row,
            col: c.col,
            accessible: false,
            probs: None,
            top_action: None,
            top_prob: None,
            entropy: None,
            traffic: traffic.map(|t| t.to_vec()),
            origin: origin.into(),
        };
        if rows.peek().is_some_and(|(a, _)| **a == c) {
            let (_, p) = rows.next().expect("peeked");
            let top = cac_core::policy::argmax(p);
            v.accessible = true;
            v.top_action = Some(Action::ALL[top].name().to_string());
            v.top_prob = Some(p[top]);
            v.entropy = Some(entropy(p));
            v.probs = Some(p.to_vec());
        }
        out.push(v);
    }
    Ok(PolicyMap {
        model_version: model.label(),
        city: city.name.clone(),
        rows: city.rows,
        cols: city.cols,
        bbox: [
            city.bbox.min_lat,
            city.bbox.min_lng,
            city.bbox.max_lat,
            city.bbox.max_lng,
        ],
        slot: time.slot,
        day: time.day,
        now,
        actions: Action::ALL.iter().map(|a| a.name().to_string()).collect(),
        channels: CHANNELS.map(String::from).to_vec(),
        pois: city
            .pois
            .iter()
            .filter_map(|p| {
                let c = city.cell_at(p.lat, p.lng)?;
                Some(PoiMark {
                    name: p.name.clone(),
                    kind: serde_json::to_value(p.kind).ok()?.as_str()?.to_string(),
                    row: c.row,
                    col: c.col,
                })
            })
            .collect(),
        cells: out,
        inference_ms,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn entropy_is_zero_for_a_sure_move_and_ln_n_for_a_uniform_one() {
        assert_eq!(entropy(&[0.0, 1.0, 0.0]), 0.0);
        let u = [0.1f32; 10];
        assert!((entropy(&u) - 10f32.ln()).abs() < 1e-5);
    }

    #[test]
    fn every_origin_has_a_console_name() {
        assert_eq!(
            TrafficOrigin::from(Origin::Profile),
            TrafficOrigin::Historical
        );
        assert_eq!(
            TrafficOrigin::from(Origin::StaleMissing),
            TrafficOrigin::Stale
        );
        assert_eq!(
            serde_json::to_value(TrafficOrigin::Historical).unwrap(),
            "historical"
        );
    }
}
