//! Turns a prepared data set into the trainer's buffer: one raw feature row per distinct state of the chosen
//! split (built by [`crate::features::build_raw`], as the server builds them), normalisation fitted on those
//! rows, and the split's transitions as indices into them.
use std::collections::HashMap;

use tch::Device;

use crate::action::Action;
use crate::dataset::{decode_state, state_index, Dataset};
use crate::features::{build_raw, Normalization, FEATURE_LEN};
use crate::rl::buffer::{OfflineBuffer, TransitionRows};

pub const TRAIN_SPLIT: u8 = 0;
const PICKUP: i64 = Action::Pickup as i64;

pub struct Prepared {
    pub buffer: OfflineBuffer,
    pub normalization: Normalization,
    pub states: usize,
}

/// Raw feature rows of the given data-set state indices, in order.
pub fn feature_rows(ds: &Dataset, states: &[u32]) -> Vec<f32> {
    let mut feats = vec![0f32; states.len() * FEATURE_LEN];
    for (row, &s) in feats.chunks_mut(FEATURE_LEN).zip(states) {
        let (cell, t) = decode_state(&ds.city, s);
        build_raw(&ds.city, &ds.traffic, cell, t, row);
    }
    feats
}

/// `pickup_outcomes` adds, for every logged seeking state, the transition its PICKUP would have: in a goal
/// state the fare and the end of the episode, elsewhere a STAY with the step penalty (DESIGN.md §2). The logs
/// only ever show successful pickups, so without these a learner cannot tell where PICKUP fails.
pub fn buffer_for_split(
    ds: &Dataset,
    split: u8,
    pickup_outcomes: bool,
    device: Device,
) -> Result<Prepared, String> {
    let tr = &ds.transitions;
    let alpha = ds.meta.alpha as f32;
    let mut row_of: HashMap<u32, i64> = HashMap::new();
    let mut states: Vec<u32> = Vec::new();
    let mut row = |s: i64| -> i64 {
        *row_of.entry(s as u32).or_insert_with(|| {
            states.push(s as u32);
            states.len() as i64 - 1
        })
    };
    let mut rows = TransitionRows::default();
    for i in 0..tr.len() {
        let traj = tr.traj[i] as usize;
        if ds.trajectories.split.get(traj) != Some(&split) {
            continue;
        }
        let (s, s2) = (row(tr.state[i]), row(tr.next_state[i]));
        rows.push(s, tr.action[i], tr.reward[i], s2, tr.done[i] > 0.5);
        if pickup_outcomes && tr.action[i] != PICKUP {
            let state = tr.state[i];
            match ds.goals.fare_at(state) {
                Some(fare) => rows.push(s, PICKUP, (2.0 - alpha) * fare, s, true),
                None => {
                    let (cell, t) = decode_state(&ds.city, state as u32);
                    let stay = state_index(&ds.city, &cell, t.next()) as i64;
                    rows.push(s, PICKUP, -alpha, row(stay), false);
                }
            }
        }
    }
    if rows.is_empty() {
        return Err(format!("the data set has no transitions in split {split}"));
    }
    let feats = feature_rows(ds, &states);
    let normalization = Normalization::fit(feats.chunks(FEATURE_LEN));
    let buffer = OfflineBuffer::new(&feats, &normalization, &rows, device)?;
    Ok(Prepared {
        buffer,
        normalization,
        states: states.len(),
    })
}
