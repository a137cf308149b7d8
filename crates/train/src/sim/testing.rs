//! Test helpers shared by the environments' tests: a policy that always does one thing, and a tiny world.
use rand_chacha::ChaCha8Rng;

use crate::sim::data_env::EvalPolicy;
use crate::synth::preset::Preset;
use crate::synth::world::World;
use cac_core::action::Action;
use cac_core::city::{Cell, TimeSlot};

/// The same action in every state.
pub struct Constant(pub Action);

impl EvalPolicy for Constant {
    fn name(&self) -> String {
        format!("always {}", self.0.name())
    }
    fn act(&mut self, _: &[usize], states: &[(Cell, TimeSlot)], _: &mut ChaCha8Rng) -> Vec<Action> {
        vec![self.0; states.len()]
    }
}

/// The tiny preset's city and a one-day world with `drivers` synthetic drivers.
pub fn tiny_world(drivers: usize) -> (Preset, World) {
    let preset = crate::synth::preset::tiny();
    let cfg = crate::synth::world::WorldConfig {
        preset: "tiny".into(),
        seed: 1,
        drivers,
        days: 1,
        sample_secs: 30,
        defect_rate: 0.0,
        passengers_per_driver_day: 24.0,
    };
    let world = crate::synth::world::build(&preset, &cfg);
    (preset, world)
}
