//! Episode outcomes and the paper's metrics (docs/design.md §7): average seeking time, earning efficiency
//! (total fare / total seeking hours), success rate, mean fare and failures by cause.
use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Failure {
    /// Moved into an inaccessible or out-of-grid cell (+300 minutes).
    Inaccessible,
    /// 60 steps without a pickup.
    Timeout,
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Outcome {
    pub seek_minutes: f64,
    pub fare: f64,
    pub failure: Option<Failure>,
}

impl Outcome {
    pub fn success(&self) -> bool {
        self.failure.is_none()
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Metrics {
    pub episodes: usize,
    pub avg_seek_minutes: f64,
    pub earning_efficiency: f64,
    pub success_rate: f64,
    pub mean_fare: f64,
    pub failed_inaccessible: f64,
    pub failed_timeout: f64,
}

impl Metrics {
    pub fn of(outcomes: &[Outcome]) -> Metrics {
        let n = outcomes.len().max(1) as f64;
        let minutes: f64 = outcomes.iter().map(|o| o.seek_minutes).sum();
        let fares: f64 = outcomes.iter().map(|o| o.fare).sum();
        let successes = outcomes.iter().filter(|o| o.success()).count() as f64;
        let share =
            |f: Failure| outcomes.iter().filter(|o| o.failure == Some(f)).count() as f64 / n;
        Metrics {
            episodes: outcomes.len(),
            avg_seek_minutes: minutes / n,
            earning_efficiency: if minutes > 0.0 {
                fares / (minutes / 60.0)
            } else {
                0.0
            },
            success_rate: successes / n,
            mean_fare: if successes > 0.0 {
                fares / successes
            } else {
                0.0
            },
            failed_inaccessible: share(Failure::Inaccessible),
            failed_timeout: share(Failure::Timeout),
        }
    }

    fn fields(&self) -> [f64; 6] {
        [
            self.avg_seek_minutes,
            self.earning_efficiency,
            self.success_rate,
            self.mean_fare,
            self.failed_inaccessible,
            self.failed_timeout,
        ]
    }
}

/// Mean and standard deviation of each metric over seeds.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MetricSpread {
    pub seeds: usize,
    pub mean: Metrics,
    pub std: Metrics,
}

impl MetricSpread {
    pub fn of(per_seed: &[Metrics]) -> MetricSpread {
        let n = per_seed.len().max(1) as f64;
        let mut mean = [0.0; 6];
        let mut sq = [0.0; 6];
        for m in per_seed {
            for (i, v) in m.fields().iter().enumerate() {
                mean[i] += v / n;
                sq[i] += v * v / n;
            }
        }
        let std: Vec<f64> = (0..6)
            .map(|i| (sq[i] - mean[i] * mean[i]).max(0.0).sqrt())
            .collect();
        let episodes = per_seed.first().map_or(0, |m| m.episodes);
        let build = |v: &[f64]| Metrics {
            episodes,
            avg_seek_minutes: v[0],
            earning_efficiency: v[1],
            success_rate: v[2],
            mean_fare: v[3],
            failed_inaccessible: v[4],
            failed_timeout: v[5],
        };
        MetricSpread {
            seeds: per_seed.len(),
            mean: build(&mean),
            std: build(&std),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn formulas_on_hand_made_outcomes() {
        let o = [
            Outcome {
                seek_minutes: 10.0,
                fare: 20.0,
                failure: None,
            },
            Outcome {
                seek_minutes: 20.0,
                fare: 40.0,
                failure: None,
            },
            Outcome {
                seek_minutes: 310.0,
                fare: 0.0,
                failure: Some(Failure::Inaccessible),
            },
            Outcome {
                seek_minutes: 300.0,
                fare: 0.0,
                failure: Some(Failure::Timeout),
            },
        ];
        let m = Metrics::of(&o);
        assert_eq!(m.avg_seek_minutes, 160.0);
        assert!((m.earning_efficiency - 60.0 / (640.0 / 60.0)).abs() < 1e-9);
        assert_eq!(
            (
                m.success_rate,
                m.mean_fare,
                m.failed_inaccessible,
                m.failed_timeout
            ),
            (0.5, 30.0, 0.25, 0.25)
        );
        let s = MetricSpread::of(&[
            m,
            Metrics {
                avg_seek_minutes: 170.0,
                ..m
            },
        ]);
        assert_eq!(s.mean.avg_seek_minutes, 165.0);
        assert!((s.std.avg_seek_minutes - 5.0).abs() < 1e-9);
        assert_eq!(s.std.success_rate, 0.0);
    }
}
