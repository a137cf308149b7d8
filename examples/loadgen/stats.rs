//! Latency percentiles of one run.
use std::time::Duration;

pub struct Latencies(Vec<u32>);

impl Latencies {
    /// From per-request latencies in microseconds.
    pub fn new(mut us: Vec<u32>) -> Latencies {
        us.sort_unstable();
        Latencies(us)
    }

    pub fn percentile(&self, p: f64) -> Duration {
        let i =
            ((self.0.len() as f64 * p / 100.0).ceil() as usize).clamp(1, self.0.len().max(1)) - 1;
        Duration::from_micros(self.0.get(i).copied().unwrap_or(0) as u64)
    }

    /// The `p`th percentile in milliseconds.
    pub fn ms(&self, p: f64) -> f64 {
        self.percentile(p).as_secs_f64() * 1e3
    }

    /// `p50 … p99 … p99.9 …` in milliseconds.
    pub fn summary(&self) -> String {
        format!(
            "p50 {:.3} ms, p99 {:.3} ms, p99.9 {:.3} ms",
            self.ms(50.0),
            self.ms(99.0),
            self.ms(99.9)
        )
    }
}

#[cfg(test)]
mod tests {
    use super::Latencies;

    #[test]
    fn percentiles_are_nearest_rank() {
        let l = Latencies::new((1..=1000).rev().collect());
        assert_eq!(l.percentile(50.0).as_micros(), 500);
        assert_eq!(l.percentile(99.9).as_micros(), 999);
        assert_eq!(l.percentile(100.0).as_micros(), 1000);
    }
}
