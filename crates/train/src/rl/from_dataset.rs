//! Turns a prepared data set into the trainer's buffer: one raw feature row per distinct state of the train
//! split (built by [`cac_core::features::Schema::build_raw`] from the train days' traffic profile, as the server builds
//! them from its imported profile), normalisation fitted on those rows, and the train transitions as indices
//! into them. A live schema (v3) has one row per distinct (state, absolute slot) instead, its live planes from
//! that train day's own events before the state's slot (`crate::live_events`). Nothing here reads a
//! validation or test day's table or events.
use std::collections::{HashMap, HashSet};

use tch::Device;

use crate::dataset::{decode_state, Dataset, Goals, Split};
use crate::live_events::{clock, DayEvents};
use crate::rl::buffer::{OfflineBuffer, TransitionRows};
use crate::rl::config::OfflineParams;
use crate::sim::chance::PickupChance;
use cac_core::action::Action;
use cac_core::features::{Normalization, Schema};
use cac_core::live::LiveLookup;
use cac_core::mdp;

const PICKUP: i64 = Action::Pickup as i64;
/// The slot of a row built as if the feed were down (`OfflineParams::live_dropout`).
const NO_FEED: i64 = i64::MIN;

/// Whether transition `i` is one of the `share` built without a feed: a fixed hash of its index, so the
/// same transitions drop out whatever the training seed.
fn drops_out(i: usize, share: f64) -> bool {
    let h = (i as u64 ^ 0x5EED_F00D).wrapping_mul(0x9E37_79B9_7F4A_7C15) >> 11;
    (h as f64) < share * (1u64 << 53) as f64
}

pub struct Prepared {
    pub buffer: OfflineBuffer,
    pub normalization: Normalization,
    pub states: usize,
}

/// Raw feature rows of `schema` for the given data-set state indices, in order, from the train days' profile
/// (no live feed).
pub fn feature_rows(ds: &Dataset, schema: Schema, states: &[u32]) -> Vec<f32> {
    let mut feats = vec![0f32; states.len() * schema.len()];
    for (row, &s) in feats.chunks_mut(schema.len()).zip(states) {
        let (cell, t) = decode_state(&ds.city, s);
        schema.build_raw(&ds.city, ds.profile(), cell, t, row);
    }
    feats
}

/// Raw feature rows of `schema` for (state, absolute slot) keys: the profile as [`feature_rows`], and for a
/// live schema the train days' events before each key's slot.
fn keyed_feature_rows(ds: &Dataset, schema: Schema, keys: &[(u32, i64)]) -> Vec<f32> {
    if !schema.is_live() {
        let states: Vec<u32> = keys.iter().map(|k| k.0).collect();
        return feature_rows(ds, schema, &states);
    }
    let events = DayEvents::of(ds, Split::Train);
    let mut feats = vec![0f32; keys.len() * schema.len()];
    for (row, &(s, now)) in feats.chunks_mut(schema.len()).zip(keys) {
        let (cell, t) = decode_state(&ds.city, s);
        if now == NO_FEED {
            schema.build_raw(&ds.city, ds.profile(), cell, t, row);
        } else {
            schema.build_raw_live(&ds.city, ds.profile(), &events, now, cell, t, row);
        }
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
    let (keys, rows) = transition_rows(ds, params, schema.is_live());
    if rows.is_empty() {
        return Err("the data set has no transitions in the train split".into());
    }
    let feats = keyed_feature_rows(ds, schema, &keys);
    let normalization = Normalization::fit(schema, feats.chunks(schema.len()));
    let buffer = OfflineBuffer::new(schema, &feats, &normalization, &rows, device)?;
    Ok(Prepared {
        buffer,
        normalization,
        states: keys.len(),
    })
}

/// What a PICKUP outcome pays under the pickup model (`OfflineParams::fare_prior`): a state's train mean
/// fare shrunk toward the mean fare per pickup with `prior` pseudo-pickups; with no prior, the state's own
/// mean, and where it had none the mean over goal states (the rule from before the prior).
struct FareModel<'a> {
    goals: &'a Goals,
    prior: f64,
    per_pickup: f64,
    per_goal_state: f64,
}

impl<'a> FareModel<'a> {
    fn new(goals: &'a Goals, prior: f64) -> Self {
        let fares = &goals.mean_fare;
        let per_goal_state = if fares.is_empty() {
            0.0
        } else {
            fares.iter().map(|&f| f as f64).sum::<f64>() / fares.len() as f64
        };
        FareModel {
            goals,
            prior,
            per_pickup: goals.fare_per_pickup(),
            per_goal_state,
        }
    }

    fn fare(&self, state: i64) -> f64 {
        let (n, own) = self.goals.pickups_at(state).unwrap_or((0.0, 0.0));
        if self.prior <= 0.0 {
            return if n > 0.0 {
                own as f64
            } else {
                self.per_goal_state
            };
        }
        (n as f64 * own as f64 + self.prior * self.per_pickup) / (n as f64 + self.prior)
    }
}

/// The buffer's transitions (see [`train_buffer`]) over the distinct rows they name, in first-seen order: a
/// row is a state and, when `live`, its absolute slot (else 0).
fn transition_rows(
    ds: &Dataset,
    params: &OfflineParams,
    live: bool,
) -> (Vec<(u32, i64)>, TransitionRows) {
    let split = Split::Train;
    let tr = &ds.transitions;
    let alpha = ds.meta.alpha;
    let goals = &ds.tables(split).goals;
    let chance = params
        .pickup_chance
        .then(|| PickupChance::of(ds, params.pickup_model, params.demand_scale as f32));
    let fares = FareModel::new(goals, params.fare_prior);
    let daily = (params.pickup_chance && params.daily_hazard).then(|| DayEvents::of(ds, split));
    let mut row_of: HashMap<(u32, i64), i64> = HashMap::new();
    let mut keys: Vec<(u32, i64)> = Vec::new();
    let mut row = |s: i64, now: i64| -> i64 {
        *row_of.entry((s as u32, now)).or_insert_with(|| {
            keys.push((s as u32, now));
            keys.len() as i64 - 1
        })
    };
    let mut rows = TransitionRows::default();
    let mut modelled: HashSet<(i64, i64)> = HashSet::new();
    for i in ds.transitions_of(split) {
        let state = tr.state[i];
        // The step's absolute slot: its row's key (live) and its day's hazard (daily) read it.
        let at = clock(ds, i);
        let (now, next) = if !live {
            (0, 0)
        } else if drops_out(i, params.live_dropout) {
            (NO_FEED, NO_FEED)
        } else {
            // Every next state (logged, PICKUP's stay or a modelled move) is one step later.
            (at, at + 1)
        };
        let (s, s2) = (row(state, now), row(tr.next_state[i], next));
        let (cell, t) = decode_state(&ds.city, state as u32);
        // An interpolated step may cross a blocked cell; PICKUP there has no outcome to label.
        let stay = mdp::transition(&ds.city, cell, t, Action::Pickup)
            .map(|(c, t)| crate::dataset::state_index(&ds.city, &c, t) as i64);
        if let Some(model) = &chance {
            let p = match &daily {
                // Pickups over vacant vehicles in this (cell, slot) that day (this vehicle among them).
                Some(events) => {
                    let c = events.counts(cell, at);
                    (c.pickups as f32 / c.vacant.max(1) as f32).min(1.0)
                }
                None => model.at_index(state as usize),
            };
            let fare = fares.fare(state);
            // The expected reward of a step that finds a passenger with chance p.
            let expected =
                |p: f32| p * mdp::reward(Some(fare), alpha) + (1.0 - p) * mdp::reward(None, alpha);
            if tr.action[i] != PICKUP {
                let met = if params.hail { p } else { 0.0 };
                rows.push_expected(s, tr.action[i], expected(met), s2, met);
            }
            if let Some(stay) = stay {
                rows.push_expected(s, PICKUP, expected(p), row(stay, next), p);
            }
            if params.model_moves && modelled.insert((state, now)) {
                // Every other move the cell allows, once per distinct state: the moves are known, so
                // the critic need not guess the value of a move no human made here.
                let met = if params.hail { p } else { 0.0 };
                for a in Action::ALL[..=Action::Stay.index()].iter().copied() {
                    if a.index() as i64 == tr.action[i] {
                        continue;
                    }
                    if let Some((c, t)) = mdp::transition(&ds.city, cell, t, a) {
                        let to = crate::dataset::state_index(&ds.city, &c, t) as i64;
                        rows.push_expected(s, a.index() as i64, expected(met), row(to, next), met);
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
                rows.push(s, PICKUP, reward, row(stay, next), false);
            }
        }
    }
    (keys, rows)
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
        let (_, logged) = transition_rows(&ds, &goals, false);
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
            let (states, rows) = transition_rows(&ds, &params, false);
            // One row per logged step, and a PICKUP row per logged seeking step (as the goal table's mode).
            assert!(
                rows.len().abs_diff(logged.len()) <= logged.len() / 50,
                "{} vs {}",
                rows.len(),
                logged.len()
            );
            let (mut pickups, mut moves, mut ending_moves) = (0, 0, 0);
            for i in 0..rows.len() {
                let state = states[rows.state[i] as usize].0 as usize;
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
        let (states, rows) = transition_rows(&ds, &params, false);
        let mut seen: HashMap<u32, Vec<bool>> = HashMap::new();
        for i in 0..rows.len() {
            let state = states[rows.state[i] as usize].0;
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
                assert_eq!(states[rows.next_state[i] as usize].0, next, "{action:?}");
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

    #[test]
    fn a_live_schema_keys_rows_by_state_and_slot_with_next_states_one_slot_later() {
        let (_dir, ds) = tiny_dataset();
        let params = OfflineParams {
            pickup_chance: true,
            hail: true,
            model_moves: true,
            ..OfflineParams::default()
        };
        let (plain, plain_rows) = transition_rows(&ds, &params, false);
        let (keys, rows) = transition_rows(&ds, &params, true);
        assert_eq!(rows.len(), plain_rows.len(), "the same transitions");
        assert!(
            keys.len() > plain.len(),
            "{} vs {}",
            keys.len(),
            plain.len()
        );
        let slots = cac_core::city::SLOTS_PER_DAY as i64;
        for i in 0..rows.len() {
            let (s, now) = keys[rows.state[i] as usize];
            let (s2, next) = keys[rows.next_state[i] as usize];
            assert_ne!(now, NO_FEED, "no dropout by default");
            let (_, t) = decode_state(&ds.city, s);
            let (_, t2) = decode_state(&ds.city, s2);
            assert_eq!(now.rem_euclid(slots), t.slot as i64);
            assert_eq!(next, now + 1);
            assert_eq!(next.rem_euclid(slots), t2.slot as i64);
        }
        // With dropout, about that share of the transitions reads no feed, state and next state alike.
        let dropped = OfflineParams {
            live_dropout: 0.25,
            ..params.clone()
        };
        let (dkeys, drows) = transition_rows(&ds, &dropped, true);
        let unknown = (0..drows.len())
            .filter(|&i| dkeys[drows.state[i] as usize].1 == NO_FEED)
            .inspect(|&i| assert_eq!(dkeys[drows.next_state[i] as usize].1, NO_FEED))
            .count();
        let share = unknown as f64 / drows.len() as f64;
        assert!((0.15..0.35).contains(&share), "{share}");
        // With the daily hazard a PICKUP ends with that day's pickups over vacant vehicles in its cell and slot.
        let daily = OfflineParams {
            daily_hazard: true,
            ..params.clone()
        };
        let (hkeys, hrows) = transition_rows(&ds, &daily, true);
        let events = DayEvents::of(&ds, Split::Train);
        for i in (0..hrows.len()).filter(|&i| hrows.action[i] == PICKUP) {
            let (s, now) = hkeys[hrows.state[i] as usize];
            let c = events.counts(decode_state(&ds.city, s).0, now);
            let want = (c.pickups as f32 / c.vacant.max(1) as f32).min(1.0);
            assert!((hrows.done[i] - want).abs() < 1e-6);
        }
        assert!(hrows.done.iter().any(|&d| d > 0.0));
        // Built end to end: the live planes hold the train days' events.
        let prepared = train_buffer(&ds, Schema::V3, &params, Device::Cpu).unwrap();
        assert_eq!(prepared.states, keys.len());
        let feats = keyed_feature_rows(&ds, Schema::V3, &keys);
        let plane = cac_core::features::PLANE;
        let live_sum: f32 = feats
            .chunks(Schema::V3.len())
            .map(|r| r[8 * plane..13 * plane].iter().sum::<f32>())
            .sum();
        assert!(live_sum > 0.0);
    }

    #[test]
    fn a_fare_prior_pulls_rarely_seen_states_toward_the_mean_fare_per_pickup() {
        // One state seen once with a long trip, one seen nine times with short ones.
        let goals = Goals {
            state: vec![3, 7],
            count: vec![1.0, 9.0],
            mean_fare: vec![90.0, 10.0],
        };
        assert!((goals.fare_per_pickup() - 18.0).abs() < 1e-9);
        let own = FareModel::new(&goals, 0.0);
        // A state without pickups pays the mean over goal states, (90 + 10) / 2.
        assert_eq!((own.fare(3), own.fare(7), own.fare(5)), (90.0, 10.0, 50.0));
        let shrunk = FareModel::new(&goals, 1.0);
        assert!((shrunk.fare(3) - 54.0).abs() < 1e-9, "(90 + 18) / 2");
        assert!((shrunk.fare(7) - 10.8).abs() < 1e-9, "(90 + 18) / 10");
        assert!(
            (shrunk.fare(5) - 18.0).abs() < 1e-9,
            "no pickups: the prior"
        );
        let flat = FareModel::new(&goals, 1e9);
        assert!((flat.fare(3) - 18.0).abs() < 1e-6 && (flat.fare(7) - 18.0).abs() < 1e-6);
        // The buffer's PICKUP rows pay the shrunk fare: with one fare everywhere every expected reward is
        // p * (2 - alpha) * fare - (1 - p) * alpha for that one fare.
        let (_dir, ds) = tiny_dataset();
        let params = OfflineParams {
            pickup_chance: true,
            fare_prior: 1e9,
            ..OfflineParams::default()
        };
        let (_, rows) = transition_rows(&ds, &params, false);
        let fare = ds.tables(Split::Train).goals.fare_per_pickup();
        let alpha = ds.meta.alpha;
        for i in (0..rows.len()).filter(|&i| rows.action[i] == PICKUP) {
            let p = rows.done[i] as f64;
            let want = p * (2.0 - alpha) * fare - (1.0 - p) * alpha;
            assert!(
                (rows.reward[i] as f64 - want).abs() < 1e-3,
                "{} vs {want}",
                rows.reward[i]
            );
        }
    }
}
