//! The demonstrations, as in the paper's setting (after cGAIL and TrajGAIL): the successful train-split
//! trajectories of the top earners by earnings per hour, each tagged with its driver's condition index.
use std::collections::{BTreeSet, HashMap};

use crate::dataset::Dataset;
use crate::dataset::Split;
use crate::rl::from_dataset::feature_rows;
use crate::sim::data_env::MAX_STEPS;
use cac_core::features::{Normalization, Schema};

/// One expert trajectory, cut to the evaluation horizon.
pub struct Demo {
    pub states: Vec<u32>,
    pub actions: Vec<i64>,
    /// Index of the driver in [`Demonstrations::plates`].
    pub condition: i64,
}

pub struct Demonstrations {
    /// The experts' plates, best earner first.
    pub plates: Vec<String>,
    pub earnings_per_hour: Vec<f64>,
    pub demos: Vec<Demo>,
    /// The feature schema of the networks' inputs.
    pub schema: Schema,
    /// Fitted on the demonstrations' states: the networks' inputs, here and when served.
    pub normalization: Normalization,
}

impl Demonstrations {
    pub fn steps(&self) -> usize {
        self.demos.iter().map(|d| d.actions.len()).sum()
    }
}

/// The `experts` best earners among the drivers with a successful train-split trajectory, and those
/// trajectories.
pub fn select(ds: &Dataset, experts: usize, schema: Schema) -> Result<Demonstrations, String> {
    let tj = &ds.trajectories;
    let usable = |j: usize| tj.split[j] == Split::Train.id() && tj.success[j] == 1 && tj.len[j] > 0;
    let drivers: BTreeSet<usize> = (0..tj.len())
        .filter(|&j| usable(j))
        .map(|j| tj.driver[j] as usize)
        .collect();
    // Ranked by what they earned on the train days only.
    let train = ds.meta.splits.get(&Split::Train);
    let earnings = |d: usize| {
        train
            .and_then(|m| m.driver_earnings_per_hour.get(d))
            .copied()
            .unwrap_or(0.0)
    };
    let mut ranked: Vec<usize> = drivers.into_iter().collect();
    ranked.sort_by(|&a, &b| earnings(b).total_cmp(&earnings(a)).then(a.cmp(&b)));
    ranked.truncate(experts);
    if ranked.is_empty() {
        return Err("no driver has a successful trajectory in the train split".into());
    }
    let rank: HashMap<usize, i64> = ranked
        .iter()
        .enumerate()
        .map(|(r, &d)| (d, r as i64))
        .collect();
    let tr = &ds.transitions;
    let demos: Vec<Demo> = (0..tj.len())
        .filter(|&j| usable(j))
        .filter_map(|j| {
            let condition = *rank.get(&(tj.driver[j] as usize))?;
            let a = tj.start[j] as usize;
            let n = (tj.len[j] as usize).min(MAX_STEPS);
            Some(Demo {
                states: tr.state[a..a + n].iter().map(|&s| s as u32).collect(),
                actions: tr.action[a..a + n].to_vec(),
                condition,
            })
        })
        .collect();
    let states: Vec<u32> = demos
        .iter()
        .flat_map(|d| d.states.iter().copied())
        .collect::<BTreeSet<u32>>()
        .into_iter()
        .collect();
    let feats = feature_rows(ds, schema, &states);
    Ok(Demonstrations {
        plates: ranked
            .iter()
            .map(|&d| ds.meta.plates.get(d).cloned().unwrap_or_default())
            .collect(),
        earnings_per_hour: ranked.iter().map(|&d| earnings(d)).collect(),
        demos,
        schema,
        normalization: Normalization::fit(schema, feats.chunks(schema.len())),
    })
}
