//! Turns a prepared data set into the trainer's buffer: one raw feature row per distinct state of the train
//! split (built by [`cac_core::features::Schema::build_raw`] from the train days' traffic profile, as the server builds
//! them from its imported profile), normalisation fitted on those rows, and the train transitions as indices
//! into them. Nothing here reads a validation or test day's table.
use std::collections::{HashMap, HashSet};

use tch::Device;

use crate::dataset::{decode_state, Dataset, Split};
use crate::rl::buffer::{OfflineBuffer, TransitionRows};
use crate::rl::config::OfflineParams;
use crate::sim::chance::PickupChance;
use cac_core::action::Action;
use cac_core::features::{Normalization, Schema};
use cac_core::mdp;

const PICKUP: i64 = Action::Pickup as i64;

pub struct Prepared {
    pub buffer: OfflineBuffer,
    pub normalization: Normalization,
    pub states: usize,
}

/// Raw feature rows of `schema` for the given data-set state indices, in order, from the train days' profile.
pub fn feature_rows(ds: &Dataset, schema: Schema, states: &[u32]) -> Vec<f32> {
    let mut feats = vec![0f32; states.len() * schema.len()];
    for (row, &s) in feats.chunks_mut(schema.len()).zip(states) {
        let (cell, t) = decode_state(&ds.city, s);
        schema.build_raw(&ds.city, ds.profile(), cell, t, row);
    }
    feats
}

/// What the buffer adds to the logged transitions (`OfflineParams`):
/// - `pickup_outcomes`: for every logged seeking state, the transition its PICKUP would have had on the train
///   days: in a train goal state the fare and the end of the episode, elsewhere a STAY with the step penalty
///   (docs/design.md). The logs only ever show successful pickups, so without these a learner cannot tell
///   where PICKUP fails.
/// - `pickup_chance`: the same PICKUP rows from the profile's pickup model instead, as expected backups (the
///   fare with the state's chance, else a STAY), and the logged PICKUPs replaced by them; with `hail` every
///   logged move, too, ends with the chance of the cell it leaves (the mixed world's hail rule); with
///   `model_moves` every distinct seeking state also gets each other move (and STAY) its cell allows, with the
///   MDP's known next state and the model's outcome (a one-step, model-based augmentation).
pub fn train_buffer(
    ds: &Dataset,
    schema: Schema,
    params: &OfflineParams,
    device: Device,
) -> Result<Prepared, String> {
    let (states, rows) = transition_rows(ds, params);
    if rows.is_empty() {
        return Err("the data set has no transitions in the train split".into());
    }
    let feats = feature_rows(ds, schema, &states);
    let normalization = Normalization::fit(schema, feats.chunks(schema.len()));
    let buffer = OfflineBuffer::new(schema, &feats, &normalization, &rows, device)?;
    Ok(Prepared {
        buffer,
        normalization,
        states: states.len(),
    })
}

/// The buffer's transitions (see [`train_buffer`]) over the distinct states they name, in first-seen order.
fn transition_rows(ds: &Dataset, params: &OfflineParams) -> (Vec<u32>, TransitionRows) {
    let split = Split::Train;
    let tr = &ds.transitions;
    let alpha = ds.meta.alpha;
    let goals = &ds.tables(split).goals;
    let chance = params
        .pickup_chance
        .then(|| PickupChance::of(ds, params.pickup_model, params.demand_scale as f32));
    let mean_fare = if goals.mean_fare.is_empty() {
        0.0
    } else {
        goals.mean_fare.iter().map(|&f| f as f64).sum::<f64>() / goals.mean_fare.len() as f64
    };
    let mut row_of: HashMap<u32, i64> = HashMap::new();
    let mut states: Vec<u32> = Vec::new();
    let mut row = |s: i64| -> i64 {
        *row_of.entry(s as u32).or_insert_with(|| {
            states.push(s as u32);
            states.len() as i64 - 1
        })
    };
    let mut rows = TransitionRows::default();
    let mut modelled: HashSet<i64> = HashSet::new();
    for i in ds.transitions_of(split) {
        let state = tr.state[i];
        let (s, s2) = (row(state), row(tr.next_state[i]));
        let (cell, t) = decode_state(&ds.city, state as u32);
        // An interpolated step may cross a blocked cell; PICKUP there has no outcome to label.
        let stay = mdp::transition(&ds.city, cell, t, Action::Pickup)
            .map(|(c, t)| crate::dataset::state_index(&ds.city, &c, t) as i64);
        if let Some(model) = &chance {
            let p = model.at_index(state as usize);
            let fare = goals.fare_at(state).map_or(mean_fare, f64::from);
            // The expected reward of a step that finds a passenger with chance p.
            let expected =
                |p: f32| p * mdp::reward(Some(fare), alpha) + (1.0 - p) * mdp::reward(None, alpha);
            if tr.action[i] != PICKUP {
                let met = if params.hail { p } else { 0.0 };
                rows.push_expected(s, tr.action[i], expected(met), s2, met);
            }
            if let Some(stay) = stay {
                rows.push_expected(s, PICKUP, expected(p), row(stay), p);
            }
            if params.model_moves && modelled.insert(state) {
                // Every other move the cell allows, once per distinct state: the moves are known, so
                // the critic need not guess the value of a move no human made here.
                let met = if params.hail { p } else { 0.0 };
                for a in Action::ALL[..=Action::Stay.index()].iter().copied() {
                    if a.index() as i64 == tr.action[i] {
                        continue;
                    }
                    if let Some((c, t)) = mdp::transition(&ds.city, cell, t, a) {
                        let next = crate::dataset::state_index(&ds.city, &c, t) as i64;
                        rows.push_expected(s, a.index() as i64, expected(met), row(next), met);
                    }
                }
            }
            continue;
        }
        rows.push(s, tr.action[i], tr.reward[i], s2, tr.done[i] > 0.5);
        if params.pickup_outcomes && tr.action[i] != PICKUP {
            let fare = goals.fare_at(state).map(f64::from);
            let reward = mdp::reward(fare, alpha);
            if fare.is_some() {
                rows.push(s, PICKUP, reward, s, true);
            } else if let Some(stay) = stay {
                rows.push(s, PICKUP, reward, row(stay), false);
            }
        }
    }
    (states, rows)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A tiny city's synthetic days, prepared (train days only matter here).
    fn tiny_dataset() -> (tempfile::TempDir, Dataset) {
        let dir = tempfile::tempdir().unwrap();
        let data = crate::sim::testing::tiny_data_set(dir.path(), 2, 20, 2, 1);
        let ds = Dataset::load(&data).unwrap();
        (dir, ds)
    }

    #[test]
    fn chance_outcomes_are_expected_backups_hails_end_moves_and_model_moves_cover_every_action() {
        let (_dir, ds) = tiny_dataset();
        let goals = OfflineParams::default();
        let (_, logged) = transition_rows(&ds, &goals);
        let chance_params = OfflineParams {
            pickup_chance: true,
            ..OfflineParams::default()
        };
        let model = PickupChance::from_profile(&ds.city, ds.profile(), 1.0);
        let alpha = ds.meta.alpha as f32;
        for hail in [false, true] {
            let params = OfflineParams {
                hail,
                ..chance_params.clone()
            };
            let (states, rows) = transition_rows(&ds, &params);
            // One row per logged step, and a PICKUP row per logged seeking step (as the goal table's mode).
            assert!(
                rows.len().abs_diff(logged.len()) <= logged.len() / 50,
                "{} vs {}",
                rows.len(),
                logged.len()
            );
            let (mut pickups, mut moves, mut ending_moves) = (0, 0, 0);
            for i in 0..rows.len() {
                let state = states[rows.state[i] as usize] as usize;
                let p = model.at_index(state);
                let done = rows.done[i];
                if rows.action[i] == PICKUP {
                    pickups += 1;
                    assert!(
                        (done - p).abs() < 1e-6,
                        "PICKUP ends with the state's chance"
                    );
                    // The expected reward lies between the step penalty and the fare's reward.
                    assert!(rows.reward[i] >= -alpha - 1e-5);
                    assert!(p > 0.0 || (rows.reward[i] + alpha).abs() < 1e-5);
                } else {
                    moves += 1;
                    let met = if hail { p } else { 0.0 };
                    assert!(
                        (done - met).abs() < 1e-6,
                        "hail {hail}: a move ends with {met}"
                    );
                    ending_moves += usize::from(done > 0.0);
                }
            }
            assert!(pickups > 0 && moves > 0);
            assert_eq!(ending_moves > 0, hail, "moves end only with hails");
        }
        // With model moves every seeking state holds every action its cell allows, with the MDP's next state.
        let params = OfflineParams {
            model_moves: true,
            hail: true,
            ..chance_params
        };
        let (states, rows) = transition_rows(&ds, &params);
        let mut seen: HashMap<u32, Vec<bool>> = HashMap::new();
        for i in 0..rows.len() {
            let state = states[rows.state[i] as usize];
            let a = rows.action[i] as usize;
            seen.entry(state).or_insert_with(|| vec![false; 10])[a] = true;
            let (cell, t) = decode_state(&ds.city, state);
            let action = Action::from_index(a).unwrap();
            // (A logged step may have crossed a blocked cell, which the MDP would not allow.)
            if let (false, Some((c, t))) = (
                action == Action::Pickup,
                mdp::transition(&ds.city, cell, t, action),
            ) {
                let next = crate::dataset::state_index(&ds.city, &c, t);
                assert_eq!(states[rows.next_state[i] as usize], next, "{action:?}");
            }
        }
        for (state, actions) in seen {
            let (cell, _) = decode_state(&ds.city, state);
            let allowed = mdp::allowed_actions(&ds.city, cell);
            for a in Action::ALL {
                // A move no human made and that the cell allows is in the buffer all the same.
                if a != Action::Pickup && allowed[a.index()] {
                    assert!(actions[a.index()], "{a:?} in {cell:?}");
                }
            }
        }
    }
}
