//! Latency percentiles of one run, and the tally of one gRPC stream's replies.
use std::time::{Duration, Instant};

use cac_serve::proto::stream_action_reply::Reply;

/// One stream's replies: answered, failed, and each answered message's latency. The send time rides in the
/// request id (microseconds since `started`), which every reply echoes.
#[derive(Default)]
pub struct Tally {
    pub ok: usize,
    pub errors: usize,
    pub latencies_us: Vec<u32>,
}

impl Tally {
    pub fn record(&mut self, reply: Option<Reply>, started: Instant) {
        match reply {
            Some(Reply::Action(a)) => {
                let sent: u128 = a.request_id.parse().unwrap_or(0);
                self.latencies_us
                    .push((started.elapsed().as_micros() - sent) as u32);
                self.ok += 1;
            }
            _ => self.errors += 1,
        }
    }

    pub fn add(&mut self, other: Tally) {
        self.ok += other.ok;
        self.errors += other.errors;
        self.latencies_us.extend(other.latencies_us);
    }
}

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
