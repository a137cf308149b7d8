//! The estimators of `sim::ope`: the log's end model, model rollouts, and IS, WIS, PDIS, WPDIS, DM, DR and
//! WDR with their bootstrap intervals.
use std::collections::HashMap;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::{Episode, Probabilities};
use crate::sim::data_env::MAX_STEPS;
use cac_core::action::{Action, NUM_ACTIONS};
use cac_core::city::{Cell, City, TimeSlot, SLOT_MINUTES};
use cac_core::mdp;
use cac_core::policy::sample_index;

/// The log's model of the world: the chance that a decision ends its seek, by (cell, hour, PICKUP or not),
/// smoothed (a prior worth [`PRIOR_VISITS`] visits) toward the train days' pickup hazard of the state when one
/// is given, else toward the log's own rate of that kind. The log only visits where the behaviour drives, so
/// its own rate is that of the behaviour's favourite cells: an optimistic prior for anywhere else.
pub struct EndModel {
    counts: HashMap<(u32, u32, bool), (f64, f64)>,
    prior: [f64; 2],
    hazard: Option<crate::sim::chance::PickupChance>,
    /// The hazard's scale: a chance `p` is used as `1 - (1 - p)^scale` (1 until [`EndModel::calibrate`]).
    scale: f64,
}

const PRIOR_VISITS: f64 = 2.0;

impl EndModel {
    pub fn fit(
        city: &City,
        episodes: &[Episode],
        hazard: Option<crate::sim::chance::PickupChance>,
    ) -> EndModel {
        let mut counts: HashMap<(u32, u32, bool), (f64, f64)> = HashMap::new();
        let mut kind = [(0f64, 0f64); 2];
        for e in episodes {
            // Every decision but the last went on; the last ended the seek unless it timed out (a full
            // horizon of decisions costing the whole horizon's minutes).
            let timed_out =
                e.steps.len() == MAX_STEPS && e.seek_minutes == MAX_STEPS as f64 * SLOT_MINUTES;
            let ended_last = !timed_out;
            for (k, s) in e.steps.iter().enumerate() {
                let end = (k + 1 == e.steps.len() && ended_last) as u8 as f64;
                let pickup = s.action == Action::Pickup;
                let c = counts
                    .entry((city.cell_id(s.cell), s.t.hour(), pickup))
                    .or_default();
                c.0 += end;
                c.1 += 1.0;
                let g = &mut kind[pickup as usize];
                g.0 += end;
                g.1 += 1.0;
            }
        }
        let prior = kind.map(|(e, n)| if n > 0.0 { e / n } else { 0.0 });
        EndModel {
            counts,
            prior,
            hazard,
            scale: 1.0,
        }
    }

    /// Scales the model's end chances so that the behaviour, rolled out in the model from the log's seek
    /// starts, costs what its seeks cost in the log: the one policy whose value the log shows directly.
    /// A model that is off by a common factor (the world ends seeks faster than the train days' hazard
    /// says, as hails do) is then off by less for every candidate; one that is off in some cells only is
    /// not repaired. Bisection on the scale (log-spaced in 1/16 .. 16, common random numbers, so the
    /// value falls with it); returns the scale.
    pub fn calibrate(
        &mut self,
        city: &City,
        episodes: &[Episode],
        behaviour: &mut dyn Probabilities,
        rollouts: usize,
        seed: u64,
    ) -> f64 {
        let starts: Vec<(Cell, TimeSlot, usize)> = episodes
            .iter()
            .filter_map(|e| e.steps.first().map(|s| (s.cell, s.t, MAX_STEPS)))
            .collect();
        if starts.is_empty() {
            return self.scale;
        }
        let target = episodes.iter().map(|e| e.seek_minutes).sum::<f64>() / episodes.len() as f64;
        let (mut lo, mut hi) = ((1.0f64 / 16.0).ln(), 16f64.ln());
        for _ in 0..14 {
            let mid = 0.5 * (lo + hi);
            self.scale = mid.exp();
            let v = model_values(city, self, behaviour, &starts, rollouts, seed ^ 0xCA11);
            let mean = v.iter().sum::<f64>() / v.len() as f64;
            // A larger scale ends seeks sooner: too long a mean wants a larger scale.
            if mean > target {
                lo = mid;
            } else {
                hi = mid;
            }
        }
        self.scale = (0.5 * (lo + hi)).exp();
        self.scale
    }

    pub fn scale(&self) -> f64 {
        self.scale
    }

    pub fn end_chance(&self, city: &City, cell: Cell, t: TimeSlot, a: Action) -> f64 {
        let pickup = a == Action::Pickup;
        let p0 = match &self.hazard {
            Some(h) => h.at(cell, t) as f64,
            None => self.prior[pickup as usize],
        };
        let (e, n) = self
            .counts
            .get(&(city.cell_id(cell), t.hour(), pickup))
            .copied()
            .unwrap_or_default();
        let p = (e + PRIOR_VISITS * p0) / (n + PRIOR_VISITS);
        if self.scale == 1.0 {
            p
        } else {
            1.0 - (1.0 - p).powf(self.scale)
        }
    }
}

/// Mean remaining seek minutes of the candidate from each `(cell, t, decisions left)`, over `rollouts`
/// rollouts each in the fitted model (all rollouts advance together, one batch of states per step).
pub fn model_values(
    city: &City,
    model: &EndModel,
    candidate: &mut dyn Probabilities,
    starts: &[(Cell, TimeSlot, usize)],
    rollouts: usize,
    seed: u64,
) -> Vec<f64> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let n = starts.len() * rollouts;
    let mut state: Vec<(Cell, TimeSlot)> = (0..n)
        .map(|i| (starts[i / rollouts].0, starts[i / rollouts].1))
        .collect();
    let mut left: Vec<usize> = (0..n).map(|i| starts[i / rollouts].2).collect();
    let mut cost = vec![0f64; n];
    let mut alive: Vec<usize> = (0..n).filter(|&i| left[i] > 0).collect();
    while !alive.is_empty() {
        let states: Vec<(Cell, TimeSlot)> = alive.iter().map(|&i| state[i]).collect();
        let probs = candidate.probs(&states);
        let mut next = Vec::with_capacity(alive.len());
        for (k, &i) in alive.iter().enumerate() {
            let a = Action::ALL[sample_index(
                &probs[k * NUM_ACTIONS..(k + 1) * NUM_ACTIONS],
                rng.random::<f32>(),
            )];
            let (cell, t) = state[i];
            if rng.random::<f64>() < model.end_chance(city, cell, t, a) {
                continue;
            }
            cost[i] += SLOT_MINUTES;
            left[i] -= 1;
            state[i] = mdp::transition(city, cell, t, a).unwrap_or((cell, t.next()));
            if left[i] > 0 {
                next.push(i);
            }
        }
        alive = next;
    }
    cost.chunks(rollouts.max(1))
        .map(|c| c.iter().sum::<f64>() / c.len() as f64)
        .collect()
}

/// What each estimator needs of one seek: its costs, cumulative weights and the model's values.
struct Terms {
    cost: Vec<f64>,
    rho: Vec<f64>,
    /// `Q(s_t, a_t)` and `V(s_t)` of the fitted model under the candidate.
    q: Vec<f64>,
    v: Vec<f64>,
}

/// An estimate with its bootstrap interval.
#[derive(Debug, Clone, Copy, serde::Serialize)]
pub struct Interval {
    pub estimate: f64,
    pub low: f64,
    pub high: f64,
}

#[derive(Debug, Clone, serde::Serialize)]
pub struct Estimates {
    pub candidate: String,
    pub seeks: usize,
    pub decisions: usize,
    pub by: Vec<(String, Interval)>,
    /// `(sum w)^2 / sum w^2` of the seek weights.
    pub effective_seeks: f64,
    /// The mean seek weight: 1 in expectation; far below 1, the log has not seen the weights' heavy tail (or
    /// the candidate makes moves the behaviour does not).
    pub mean_weight: f64,
    /// The candidate's mean probability on moves the behaviour gives under 1e-3.
    pub mass_outside_support: f64,
}

pub(super) const ESTIMATORS: [&str; 7] = ["IS", "WIS", "PDIS", "WPDIS", "DM", "DR", "WDR"];

/// The seven estimates of the episodes in `pick` (indices into `terms`, repeats allowed).
fn estimate(terms: &[Terms], pick: &[usize]) -> [f64; 7] {
    let n = pick.len().max(1) as f64;
    let horizon = pick.iter().map(|&i| terms[i].cost.len()).max().unwrap_or(0);
    // Mean weight at each decision, an ended seek keeping its final weight.
    let mut mean_rho = vec![0f64; horizon];
    for &i in pick {
        let r = &terms[i].rho;
        for (t, m) in mean_rho.iter_mut().enumerate() {
            *m += r[t.min(r.len() - 1)] / n;
        }
    }
    let (mut is, mut w, mut pdis, mut wpdis, mut dm, mut dr, mut wdr) =
        (0f64, 0f64, 0f64, 0f64, 0f64, 0f64, 0f64);
    for &i in pick {
        let x = &terms[i];
        let last = *x.rho.last().unwrap_or(&1.0);
        // The seek's minutes: its costs add up to them.
        is += last * x.cost.iter().sum::<f64>();
        w += last;
        dm += x.v.first().copied().unwrap_or(0.0);
        let (mut prev, mut prev_n) = (1.0, 1.0);
        let steps = x
            .rho
            .iter()
            .zip(&mean_rho)
            .zip(&x.cost)
            .zip(x.q.iter().zip(&x.v));
        for (((&r, &m), &c), (&q, &v)) in steps {
            let rn = r / m.max(1e-300);
            pdis += r * c;
            wpdis += rn * c;
            dr += r * (c - q) + prev * v;
            wdr += rn * (c - q) + prev_n * v;
            (prev, prev_n) = (r, rn);
        }
    }
    [
        is / n,
        is / w.max(1e-300),
        pdis / n,
        wpdis / n,
        dm / n,
        dr / n,
        wdr / n,
    ]
}

/// How much work an estimate gets: model rollouts per state, bootstrap resamples, and the seed of both.
#[derive(Debug, Clone, Copy)]
pub struct Budget {
    pub rollouts: usize,
    pub bootstrap: usize,
    pub seed: u64,
}

/// Estimates `candidate`'s mean seek from `episodes` driven by `behaviour`, with `model` (the log's
/// [`EndModel`], fitted once per log) for DM, DR and WDR.
pub fn evaluate(
    city: &City,
    episodes: &[Episode],
    behaviour: &mut dyn Probabilities,
    candidate: &mut dyn Probabilities,
    model: &EndModel,
    budget: Budget,
) -> Estimates {
    let Budget {
        rollouts,
        bootstrap,
        seed,
    } = budget;
    let states: Vec<(Cell, TimeSlot)> = episodes
        .iter()
        .flat_map(|e| e.steps.iter().map(|s| (s.cell, s.t)))
        .collect();
    let (b, c) = (behaviour.probs(&states), candidate.probs(&states));
    // V at each decision, and V at the state each logged move leads to (for Q).
    let mut at = Vec::with_capacity(states.len());
    let mut after = Vec::with_capacity(states.len());
    for e in episodes {
        for (k, s) in e.steps.iter().enumerate() {
            let left = MAX_STEPS - k;
            at.push((s.cell, s.t, left));
            let (nc, nt) =
                mdp::transition(city, s.cell, s.t, s.action).unwrap_or((s.cell, s.t.next()));
            after.push((nc, nt, left - 1));
        }
    }
    let v_at = model_values(city, model, candidate, &at, rollouts, seed);
    let v_after = model_values(city, model, candidate, &after, rollouts, seed ^ 0x5EED);
    let mut terms = Vec::with_capacity(episodes.len());
    let mut k = 0;
    let mut outside = 0f64;
    for e in episodes {
        let (mut rho, mut q, mut v) = (Vec::new(), Vec::new(), Vec::new());
        let mut r = 1.0;
        for s in &e.steps {
            let row = k * NUM_ACTIONS;
            let a = s.action.index();
            r *= c[row + a] as f64 / (b[row + a] as f64).max(1e-12);
            rho.push(r);
            let end = model.end_chance(city, s.cell, s.t, s.action);
            q.push((1.0 - end) * (SLOT_MINUTES + v_after[k]));
            v.push(v_at[k]);
            outside += (0..NUM_ACTIONS)
                .filter(|&x| b[row + x] < 1e-3)
                .map(|x| c[row + x] as f64)
                .sum::<f64>();
            k += 1;
        }
        terms.push(Terms {
            cost: e.costs(),
            rho,
            q,
            v,
        });
    }
    let all: Vec<usize> = (0..terms.len()).collect();
    let point = estimate(&terms, &all);
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0xB007);
    let mut samples: Vec<[f64; 7]> = (0..bootstrap)
        .map(|_| {
            let pick: Vec<usize> = (0..terms.len())
                .map(|_| rng.random_range(0..terms.len()))
                .collect();
            estimate(&terms, &pick)
        })
        .collect();
    let by = (0..ESTIMATORS.len())
        .map(|j| {
            samples.sort_by(|x, y| x[j].total_cmp(&y[j]));
            let q = |f: f64| {
                samples
                    .get(((samples.len() as f64 - 1.0) * f).round() as usize)
                    .map_or(f64::NAN, |s| s[j])
            };
            (
                ESTIMATORS[j].to_string(),
                Interval {
                    estimate: point[j],
                    low: q(0.025),
                    high: q(0.975),
                },
            )
        })
        .collect();
    let w: Vec<f64> = terms
        .iter()
        .map(|t| *t.rho.last().unwrap_or(&1.0))
        .collect();
    let (s1, s2) = (w.iter().sum::<f64>(), w.iter().map(|x| x * x).sum::<f64>());
    Estimates {
        candidate: candidate.name(),
        seeks: episodes.len(),
        decisions: states.len(),
        by,
        effective_seeks: if s2 > 0.0 { s1 * s1 / s2 } else { 0.0 },
        mean_weight: s1 / w.len().max(1) as f64,
        mass_outside_support: outside / states.len().max(1) as f64,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::ope::Step;
    use cac_core::city::fixtures::tiny_city;

    /// A policy that draws from fixed probabilities everywhere.
    struct Fixed(Vec<f32>);
    impl Probabilities for Fixed {
        fn name(&self) -> String {
            "fixed".into()
        }
        fn probs(&mut self, states: &[(Cell, TimeSlot)]) -> Vec<f32> {
            self.0
                .iter()
                .copied()
                .cycle()
                .take(states.len() * NUM_ACTIONS)
                .collect()
        }
    }

    fn row(stay: f32, pickup: f32) -> Vec<f32> {
        let mut p = vec![0f32; NUM_ACTIONS];
        p[Action::Stay.index()] = stay;
        p[Action::Pickup.index()] = pickup;
        p
    }

    #[test]
    fn the_behaviour_estimated_on_its_own_log_is_its_mean_and_weights_move_the_estimate() {
        let city = tiny_city();
        let here = Cell { row: 0, col: 0 };
        let t = TimeSlot { slot: 100, day: 0 };
        let step = |a| Step {
            cell: here,
            t,
            action: a,
        };
        // PICKUP ends a seek at once; STAY never does: seeks of STAYs then a PICKUP.
        let episodes: Vec<Episode> = (0..40)
            .map(|i| {
                let stays = i % 4;
                let mut steps = vec![step(Action::Stay); stays];
                steps.push(step(Action::Pickup));
                Episode {
                    steps,
                    seek_minutes: SLOT_MINUTES * stays as f64,
                }
            })
            .collect();
        let mean = episodes.iter().map(|e| e.seek_minutes).sum::<f64>() / 40.0;
        for e in &episodes {
            assert!((e.costs().iter().sum::<f64>() - e.seek_minutes).abs() < 1e-9);
        }
        let mut b = Fixed(row(0.5, 0.5));
        let model = EndModel::fit(&city, &episodes, None);
        let same = evaluate(
            &city,
            &episodes,
            &mut b,
            &mut Fixed(row(0.5, 0.5)),
            &model,
            Budget {
                rollouts: 4,
                bootstrap: 50,
                seed: 1,
            },
        );
        for (name, i) in &same.by {
            if name != "DM" && name != "DR" && name != "WDR" {
                assert!((i.estimate - mean).abs() < 1e-9, "{name}: {i:?} vs {mean}");
            }
            assert!(i.low <= i.high, "{name}");
        }
        assert!((same.effective_seeks - 40.0).abs() < 1e-9);
        // A candidate that presses PICKUP more often seeks less, and every estimator says so.
        let eager = evaluate(
            &city,
            &episodes,
            &mut b,
            &mut Fixed(row(0.2, 0.8)),
            &model,
            Budget {
                rollouts: 4,
                bootstrap: 50,
                seed: 1,
            },
        );
        for ((name, e), (_, s)) in eager.by.iter().zip(&same.by) {
            assert!(
                e.estimate < s.estimate,
                "{name}: {} vs {}",
                e.estimate,
                s.estimate
            );
        }
        assert!(eager.effective_seeks < 40.0);
        assert_eq!(eager.mass_outside_support, 0.0);
    }

    #[test]
    fn calibration_makes_the_model_give_the_behaviour_its_own_mean_seek() {
        let city = tiny_city();
        let here = Cell { row: 0, col: 0 };
        let t = TimeSlot { slot: 100, day: 0 };
        // Seeks of STAYs ended by the world (a hail) after 2-6 decisions: a model whose prior says a STAY
        // seldom ends a seek (a tenth of the world's rate) puts the behaviour far above its logged mean.
        let episodes: Vec<Episode> = (0..60)
            .map(|i| {
                let n = 2 + i % 5;
                Episode {
                    steps: vec![
                        Step {
                            cell: here,
                            t,
                            action: Action::Stay,
                        };
                        n
                    ],
                    seek_minutes: SLOT_MINUTES * (n - 1) as f64,
                }
            })
            .collect();
        let mean = episodes.iter().map(|e| e.seek_minutes).sum::<f64>() / episodes.len() as f64;
        let weak = crate::sim::chance::PickupChance::from_vec(
            &city,
            vec![0.02; cac_core::tables::num_states(&city) as usize],
        );
        let mut model = EndModel::fit(&city, &[], Some(weak));
        let starts = [(here, t, MAX_STEPS)];
        let mut stay = Fixed(row(1.0, 0.0));
        let before = model_values(&city, &model, &mut stay, &starts, 400, 3)[0];
        assert!(before > 3.0 * mean, "{before} vs {mean}");
        let scale = model.calibrate(&city, &episodes, &mut stay, 400, 3);
        assert!(scale > 1.0);
        let after = model_values(&city, &model, &mut stay, &starts, 4000, 9)[0];
        assert!((after - mean).abs() < 0.15 * mean, "{after} vs {mean}");
    }
}
