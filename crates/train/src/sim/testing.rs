//! Test helpers shared by the environments' and learners' tests: a policy that always does one thing, a tiny
//! world, and a tiny prepared data set.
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

/// The tiny preset's synthetic GPS of `drivers` drivers over `days` days, prepared into `root/data` with the
/// last `test_days` as test and no validation days; returns the data set's folder.
pub fn tiny_data_set(
    root: &std::path::Path,
    seed: u64,
    drivers: usize,
    days: u32,
    test_days: u32,
) -> std::path::PathBuf {
    crate::synth::generate(&crate::synth::SynthArgs {
        preset: "tiny".into(),
        world: None,
        seed,
        out: root.join("synth"),
        drivers: Some(drivers),
        days: Some(days),
        sample_secs: 30,
        defect_rate: 0.0,
        passengers_per_driver_day: 24.0,
    })
    .unwrap();
    crate::prepare::prepare(&crate::prepare::PrepareArgs {
        gps: Some(root.join("synth/gps.csv.gz")),
        city: Some(root.join("synth/city.json")),
        out: root.join("data"),
        alpha: 0.8,
        validation_days: Some(0),
        test_days: Some(test_days),
        max_speed_kmh: 150.0,
        max_gap_min: 10.0,
        log: Default::default(),
    })
    .unwrap();
    root.join("data")
}
