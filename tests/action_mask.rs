//! One action rule (`cac_core::mdp::allowed_actions`) for the server's mask and both environments: checked
//! across the crates, in every cell of a city with corners, edges, coast and blocked cells.
use cac_serve::action::Action;
use cac_serve::city::{Cell, TimeSlot};
use cac_serve::mdp::allowed_actions;

/// Does `first` on its first step, then STAY.
struct Once(Action, bool);
impl cac_serve::sim::data_env::EvalPolicy for Once {
    fn name(&self) -> String {
        "once".into()
    }
    fn act(
        &mut self,
        _: &[usize],
        states: &[(Cell, TimeSlot)],
        _: &mut rand_chacha::ChaCha8Rng,
    ) -> Vec<Action> {
        let a = if self.1 { Action::Stay } else { self.0 };
        self.1 = true;
        vec![a; states.len()]
    }
}

struct NoGoals;
impl cac_serve::sim::data_env::GoalLookup for NoGoals {
    fn fare(&self, _: Cell, _: TimeSlot) -> Option<f64> {
        None
    }
}

/// The server's mask, the rule here, the DataEnv and the WorldEnv agree on every action in every cell of
/// a city with corners, edges, coast and blocked cells (an action is allowed exactly when neither
/// environment fails on it).
#[test]
fn server_mask_and_environments_agree_everywhere() {
    use cac_serve::sim::metrics::Failure;
    let (preset, world) = cac_serve::sim::testing::tiny_world(10);
    let city = &preset.city;
    assert!(city.accessible_cells().count() < city.num_cells() as usize);
    let world_env = cac_serve::sim::world_env::WorldEnv::new(city, &world, 0.5);
    let data_env = cac_serve::sim::data_env::DataEnv {
        city,
        goals: &NoGoals,
    };
    let t = TimeSlot { slot: 100, day: 2 };
    let mut kinds = std::collections::BTreeSet::new();
    for id in 0..city.num_cells() {
        let cell = city.cell_of_id(id);
        let allowed = allowed_actions(city, cell);
        kinds.insert(allowed);
        assert_eq!(
            cac_serve::serve::serving::core::action_mask(city, cell).0,
            allowed
        );
        for a in Action::ALL {
            let ok = allowed[a.index()];
            let d = data_env.run(&mut Once(a, false), &[(cell, t)], 0, false)[0].outcome;
            let w = world_env.run(&mut Once(a, false), &[cell], t, 0)[0];
            for (env, o) in [("DataEnv", d), ("WorldEnv", w)] {
                assert_eq!(
                    o.failure == Some(Failure::Inaccessible),
                    !ok,
                    "{env}: {a:?} from {cell:?} (allowed: {ok})"
                );
            }
        }
    }
    // Corners, edges, coast, inland and blocked cells give many different masks.
    assert!(kinds.len() >= 8, "{} kinds of cells", kinds.len());
}
