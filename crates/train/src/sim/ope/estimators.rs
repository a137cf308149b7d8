//! The estimators of `sim::ope`: IS, WIS, PDIS, WPDIS, DM, DR and WDR of a log, with their bootstrap
//! intervals; the model the direct method rolls out in is `end_model`.
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

pub use super::end_model::{model_values, EndModel};
use super::{Episode, Probabilities};
use crate::sim::data_env::MAX_STEPS;
use cac_core::action::NUM_ACTIONS;
use cac_core::city::{Cell, City, TimeSlot, SLOT_MINUTES};
use cac_core::mdp;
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

/// Weighted sums over seeks from which the seven estimates follow (a seek counted `k` times adds `k`
/// times): the point estimate adds each seek once, a bootstrap replicate each by its draw count, so the
/// in-memory and the streaming paths share one rule.
#[derive(Debug, Clone, Default)]
struct Sums {
    n: f64,
    is: f64,
    dm: f64,
    pdis: f64,
    dr: f64,
    /// Per decision `t`: `rho_t` of the seeks still going (`m`), the final weights of those that ended at
    /// `t` (`tail`, summing to WIS's denominator), `rho_t c_t` (`a`), `rho_t (c_t - Q_t)` (`d`) and
    /// `rho_{t-1} V_t` (`e`).
    m: Vec<f64>,
    tail: Vec<f64>,
    a: Vec<f64>,
    d: Vec<f64>,
    e: Vec<f64>,
}

impl Sums {
    fn add(&mut self, x: &Terms, k: f64) {
        if k == 0.0 {
            return;
        }
        let len = x.cost.len();
        for v in [
            &mut self.m,
            &mut self.tail,
            &mut self.a,
            &mut self.d,
            &mut self.e,
        ] {
            if v.len() <= len {
                v.resize(len + 1, 0.0);
            }
        }
        let last = *x.rho.last().unwrap_or(&1.0);
        self.n += k;
        self.is += k * last * x.cost.iter().sum::<f64>();
        self.dm += k * x.v.first().copied().unwrap_or(0.0);
        let mut prev = 1.0;
        for t in 0..len {
            let (r, c, q, v) = (x.rho[t], x.cost[t], x.q[t], x.v[t]);
            self.m[t] += k * r;
            self.a[t] += k * r * c;
            self.d[t] += k * r * (c - q);
            self.e[t] += k * prev * v;
            self.pdis += k * r * c;
            self.dr += k * (r * (c - q) + prev * v);
            prev = r;
        }
        self.tail[len] += k * last;
    }

    /// IS, WIS, PDIS, WPDIS, DM, DR, WDR. The weighted forms divide each decision's weight by its mean over
    /// the seeks, an ended seek keeping its final weight.
    fn finish(&self) -> [f64; 7] {
        let n = self.n.max(1.0);
        let (mut ended, mut prev_m) = (0.0, 1.0);
        let (mut wpdis, mut wdr) = (0.0, 0.0);
        for t in 0..self.a.len() {
            ended += self.tail[t];
            let m = ((self.m[t] + ended) / n).max(1e-300);
            wpdis += self.a[t] / m;
            wdr += self.d[t] / m + self.e[t] / prev_m;
            prev_m = m;
        }
        [
            self.is / n,
            self.is / self.tail.iter().sum::<f64>().max(1e-300),
            self.pdis / n,
            wpdis / n,
            self.dm / n,
            self.dr / n,
            wdr / n,
        ]
    }
}

/// How much work an estimate gets: model rollouts per state, bootstrap resamples, and the seed of both.
#[derive(Debug, Clone, Copy)]
pub struct Budget {
    pub rollouts: usize,
    pub bootstrap: usize,
    pub seed: u64,
}

/// Each seek's [`Terms`] for `candidate` from `episodes` driven by `behaviour`, with `model`'s values, and
/// the candidate's probability summed over decisions on moves the behaviour gives under 1e-3.
fn terms_of(
    city: &City,
    episodes: &[Episode],
    behaviour: &mut dyn Probabilities,
    candidate: &mut dyn Probabilities,
    model: &EndModel,
    (rollouts, seed): (usize, u64),
) -> (Vec<Terms>, f64) {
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
            let left = MAX_STEPS.saturating_sub(k).max(1);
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
    (terms, outside)
}

/// The estimates with their 95 % intervals from the bootstrap replicates' estimates.
fn intervals(point: [f64; 7], mut samples: Vec<[f64; 7]>) -> Vec<(String, Interval)> {
    (0..ESTIMATORS.len())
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
        .collect()
}

/// A log's seeks estimated a chunk at a time ([`Streamed::add`]), so a log of any length is estimated in
/// the memory of one chunk: the point sums, and `bootstrap` replicates in which each seek counts a
/// Poisson(1) number of times (the streaming form of resampling seeks with replacement).
pub struct Streamed {
    point: Sums,
    replicates: Vec<Sums>,
    rng: ChaCha8Rng,
    weights: (f64, f64),
    outside: f64,
    seeks: usize,
    decisions: usize,
    chunks: u64,
    budget: Budget,
}

impl Streamed {
    pub fn new(budget: Budget) -> Streamed {
        Streamed {
            point: Sums::default(),
            replicates: vec![Sums::default(); budget.bootstrap],
            rng: ChaCha8Rng::seed_from_u64(budget.seed ^ 0xB007),
            weights: (0.0, 0.0),
            outside: 0.0,
            seeks: 0,
            decisions: 0,
            chunks: 0,
            budget,
        }
    }

    /// Adds a chunk of the log's seeks; `behaviour` answers for exactly these seeks' states.
    pub fn add(
        &mut self,
        city: &City,
        episodes: &[Episode],
        behaviour: &mut dyn Probabilities,
        candidate: &mut dyn Probabilities,
        model: &EndModel,
    ) {
        let seed = self.budget.seed ^ self.chunks.wrapping_mul(0x9E37_79B9_7F4A_7C15);
        self.chunks += 1;
        let (terms, outside) = terms_of(
            city,
            episodes,
            behaviour,
            candidate,
            model,
            (self.budget.rollouts, seed),
        );
        let one = rand_distr::Poisson::new(1.0).expect("a valid rate");
        for t in &terms {
            self.point.add(t, 1.0);
            for r in &mut self.replicates {
                r.add(t, rand_distr::Distribution::sample(&one, &mut self.rng));
            }
            let w = *t.rho.last().unwrap_or(&1.0);
            self.weights.0 += w;
            self.weights.1 += w * w;
        }
        self.outside += outside;
        self.seeks += episodes.len();
        self.decisions += episodes.iter().map(|e| e.steps.len()).sum::<usize>();
    }

    pub fn finish(self, candidate: String) -> Estimates {
        let samples = self.replicates.iter().map(Sums::finish).collect();
        summarise(
            candidate,
            (self.seeks, self.decisions),
            intervals(self.point.finish(), samples),
            self.weights,
            self.outside,
        )
    }
}

fn summarise(
    candidate: String,
    (seeks, decisions): (usize, usize),
    by: Vec<(String, Interval)>,
    (s1, s2): (f64, f64),
    outside: f64,
) -> Estimates {
    Estimates {
        candidate,
        seeks,
        decisions,
        by,
        effective_seeks: if s2 > 0.0 { s1 * s1 / s2 } else { 0.0 },
        mean_weight: s1 / seeks.max(1) as f64,
        mass_outside_support: outside / decisions.max(1) as f64,
    }
}

/// Estimates `candidate`'s mean seek from `episodes` driven by `behaviour`, with `model` (the log's
/// [`EndModel`], fitted once per log) for DM, DR and WDR; intervals by resampling the seeks.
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
    let (terms, outside) = terms_of(
        city,
        episodes,
        behaviour,
        candidate,
        model,
        (rollouts, seed),
    );
    let sums = |pick: &mut dyn Iterator<Item = usize>| {
        let mut s = Sums::default();
        pick.for_each(|i| s.add(&terms[i], 1.0));
        s.finish()
    };
    let point = sums(&mut (0..terms.len()));
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0xB007);
    let samples: Vec<[f64; 7]> = (0..bootstrap)
        .map(|_| {
            let pick: Vec<usize> = (0..terms.len())
                .map(|_| rng.random_range(0..terms.len()))
                .collect();
            sums(&mut pick.into_iter())
        })
        .collect();
    let w = terms.iter().map(|t| *t.rho.last().unwrap_or(&1.0));
    let weights = w.fold((0.0, 0.0), |(a, b), x| (a + x, b + x * x));
    let decisions = episodes.iter().map(|e| e.steps.len()).sum();
    summarise(
        candidate.name(),
        (episodes.len(), decisions),
        intervals(point, samples),
        weights,
        outside,
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::ope::Step;
    use cac_core::action::Action;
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

    /// `n` seeks in one cell: `i % cycle` STAYs, then a PICKUP that ends the seek.
    fn stays_then_pickup(n: usize, cycle: usize) -> Vec<Episode> {
        let step = |action| Step {
            cell: Cell { row: 0, col: 0 },
            t: TimeSlot { slot: 100, day: 0 },
            action,
        };
        (0..n)
            .map(|i| {
                let stays = i % cycle;
                let mut steps = vec![step(Action::Stay); stays];
                steps.push(step(Action::Pickup));
                Episode {
                    steps,
                    seek_minutes: SLOT_MINUTES * stays as f64,
                }
            })
            .collect()
    }

    #[test]
    fn the_behaviour_estimated_on_its_own_log_is_its_mean_and_weights_move_the_estimate() {
        let city = tiny_city();
        // PICKUP ends a seek at once; STAY never does: seeks of STAYs then a PICKUP.
        let episodes = stays_then_pickup(40, 4);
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

    #[test]
    fn a_log_streamed_in_chunks_estimates_what_the_whole_log_does() {
        let city = tiny_city();
        let episodes = stays_then_pickup(90, 5);
        let model = EndModel::fit(&city, &episodes, None);
        let budget = Budget {
            rollouts: 2000,
            bootstrap: 200,
            seed: 4,
        };
        let whole = evaluate(
            &city,
            &episodes,
            &mut Fixed(row(0.5, 0.5)),
            &mut Fixed(row(0.3, 0.7)),
            &model,
            budget,
        );
        let mut streamed = Streamed::new(budget);
        for chunk in episodes.chunks(17) {
            streamed.add(
                &city,
                chunk,
                &mut Fixed(row(0.5, 0.5)),
                &mut Fixed(row(0.3, 0.7)),
                &model,
            );
        }
        let streamed = streamed.finish("fixed".into());
        assert_eq!(
            (streamed.seeks, streamed.decisions),
            (whole.seeks, whole.decisions)
        );
        assert!((streamed.effective_seeks - whole.effective_seeks).abs() < 1e-9);
        for ((name, s), (_, w)) in streamed.by.iter().zip(&whole.by) {
            // The weighted estimators are the same sums; the model's are rollouts with other draws.
            let tolerance = if ["DM", "DR", "WDR"].contains(&name.as_str()) {
                0.05 * w.estimate.abs()
            } else {
                1e-9
            };
            assert!(
                (s.estimate - w.estimate).abs() <= tolerance,
                "{name}: {s:?} vs {w:?}"
            );
            assert!(s.low <= s.estimate && s.estimate <= s.high, "{name}: {s:?}");
            // Poisson and multinomial resampling give intervals of about the same width.
            let (ws, ww) = (s.high - s.low, w.high - w.low);
            assert!(
                ws < 2.0 * ww + 1e-9 && ww < 2.0 * ws + 1e-9,
                "{name}: {ws} vs {ww}"
            );
        }
    }
}
