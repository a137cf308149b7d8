//! Turns a prepared data set into the trainer's buffer: one raw feature row per distinct state of the train
//! split (built by [`cac_core::features::build_raw`] from the train days' traffic profile, as the server builds
//! them from its imported profile), normalisation fitted on those rows, and the train transitions as indices
//! into them. Nothing here reads a validation or test day's table.
use std::collections::HashMap;

use tch::Device;

use crate::dataset::{decode_state, Dataset, Split};
use crate::rl::buffer::{OfflineBuffer, TransitionRows};
use cac_core::action::Action;
use cac_core::features::{build_raw, Normalization, FEATURE_LEN};
use cac_core::mdp;

const PICKUP: i64 = Action::Pickup as i64;

pub struct Prepared {
    pub buffer: OfflineBuffer,
    pub normalization: Normalization,
    pub states: usize,
}

/// Raw feature rows of the given data-set state indices, in order, from the train days' profile.
pub fn feature_rows(ds: &Dataset, states: &[u32]) -> Vec<f32> {
    let mut feats = vec![0f32; states.len() * FEATURE_LEN];
    for (row, &s) in feats.chunks_mut(FEATURE_LEN).zip(states) {
        let (cell, t) = decode_state(&ds.city, s);
        build_raw(&ds.city, ds.profile(), cell, t, row);
    }
    feats
}

/// `pickup_outcomes` adds, for every logged seeking state, the transition its PICKUP would have had on the
/// train days: in a train goal state the fare and the end of the episode, elsewhere a STAY with the step
/// penalty (docs/design.md). The logs only ever show successful pickups, so without these a learner cannot
/// tell where PICKUP fails.
pub fn train_buffer(
    ds: &Dataset,
    pickup_outcomes: bool,
    device: Device,
) -> Result<Prepared, String> {
    let split = Split::Train;
    let tr = &ds.transitions;
    let alpha = ds.meta.alpha;
    let goals = &ds.tables(split).goals;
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
        if ds.trajectories.split.get(traj) != Some(&split.id()) {
            continue;
        }
        let (s, s2) = (row(tr.state[i]), row(tr.next_state[i]));
        rows.push(s, tr.action[i], tr.reward[i], s2, tr.done[i] > 0.5);
        if pickup_outcomes && tr.action[i] != PICKUP {
            let state = tr.state[i];
            let fare = goals.fare_at(state).map(f64::from);
            let reward = mdp::reward(fare, alpha);
            if fare.is_some() {
                rows.push(s, PICKUP, reward, s, true);
            } else {
                let (cell, t) = decode_state(&ds.city, state as u32);
                // An interpolated step may cross a blocked cell; PICKUP there has no outcome to label.
                if let Some((cell, t)) = mdp::transition(&ds.city, cell, t, Action::Pickup) {
                    let stay = crate::dataset::state_index(&ds.city, &cell, t) as i64;
                    rows.push(s, PICKUP, reward, row(stay), false);
                }
            }
        }
    }
    if rows.is_empty() {
        return Err("the data set has no transitions in the train split".into());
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
