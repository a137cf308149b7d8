//! Serving statistics for the operator console, read from the server's own Prometheus exposition (the
//! same numbers `/metrics` shows, so the page and a scraper never disagree): policy requests per second,
//! latency percentiles of `/v1/action(s)`, 429 and 5xx counts and the decisions the log dropped, over the
//! last [`WINDOW`]. Each call takes
//! a sample; rates are the difference to the oldest sample kept inside the window (to the process start
//! for the first call).
use std::collections::VecDeque;
use std::sync::Mutex;
use std::time::{Duration, Instant};

use prometheus_parse::{Scrape, Value};
use serde::Serialize;

use crate::ops::metrics;

/// How far back the rates and percentiles reach.
pub const WINDOW: Duration = Duration::from_secs(60);

/// The closest two kept samples may be.
const MIN_SPACING: Duration = Duration::from_secs(1);

/// HTTP routes and gRPC methods that answer vehicles.
const POLICY_ROUTES: [&str; 2] = ["/v1/action", "/v1/actions"];
const POLICY_METHODS: [&str; 1] = ["GetAction"];
/// gRPC codes counted with HTTP 5xx (the codes the server's 5xx answers map to on gRPC).
const GRPC_5XX: [&str; 5] = [
    "INTERNAL",
    "UNAVAILABLE",
    "UNKNOWN",
    "DEADLINE_EXCEEDED",
    "DATA_LOSS",
];

/// Cumulative counts at one moment.
#[derive(Debug, Clone, Default, PartialEq)]
struct Counts {
    requests: f64,
    rejected_429: f64,
    errors_5xx: f64,
    decisions_dropped: f64,
    /// Latency buckets of the policy routes summed: (upper bound in seconds, cumulative count).
    latency: Vec<(f64, f64)>,
}

impl Counts {
    fn of(exposition: &str) -> Counts {
        let lines = exposition.lines().map(|l| Ok(l.to_string()));
        let Ok(scrape) = Scrape::parse(lines) else {
            return Counts::default();
        };
        let mut c = Counts::default();
        for s in &scrape.samples {
            let label = |k: &str| s.labels.get(k).unwrap_or("");
            match (s.metric.as_str(), &s.value) {
                ("cac_http_requests_total", Value::Counter(v)) => {
                    let status = label("status");
                    if POLICY_ROUTES.contains(&label("route")) {
                        c.requests += v;
                    }
                    if status == "429" {
                        c.rejected_429 += v;
                    } else if status.starts_with('5') {
                        c.errors_5xx += v;
                    }
                }
                ("cac_grpc_requests_total", Value::Counter(v)) => {
                    let policy = POLICY_METHODS.contains(&label("method"));
                    c.add_grpc(policy, label("code"), *v);
                }
                ("cac_grpc_stream_messages_total", Value::Counter(v)) => {
                    c.add_grpc(true, label("code"), *v);
                }
                ("cac_decisions_dropped_total", Value::Counter(v)) => c.decisions_dropped += v,
                ("cac_http_request_duration_seconds", Value::Histogram(buckets))
                    if POLICY_ROUTES.contains(&label("route")) =>
                {
                    for b in buckets {
                        match c.latency.iter_mut().find(|(le, _)| *le == b.less_than) {
                            Some((_, n)) => *n += b.count,
                            None => c.latency.push((b.less_than, b.count)),
                        }
                    }
                }
                _ => {}
            }
        }
        c.latency.sort_by(|a, b| a.0.total_cmp(&b.0));
        c
    }

    /// `n` gRPC answers with status `code` (policy answers count as requests).
    fn add_grpc(&mut self, policy: bool, code: &str, n: f64) {
        if policy {
            self.requests += n;
        }
        if code == "RESOURCE_EXHAUSTED" {
            self.rejected_429 += n;
        } else if GRPC_5XX.contains(&code) {
            self.errors_5xx += n;
        }
    }

    /// `self - base`, bucket by bucket.
    fn since(&self, base: &Counts) -> Counts {
        let before = |le: f64| {
            base.latency
                .iter()
                .find(|(l, _)| *l == le)
                .map_or(0.0, |(_, n)| *n)
        };
        Counts {
            requests: self.requests - base.requests,
            rejected_429: self.rejected_429 - base.rejected_429,
            errors_5xx: self.errors_5xx - base.errors_5xx,
            decisions_dropped: self.decisions_dropped - base.decisions_dropped,
            latency: self
                .latency
                .iter()
                .map(|&(le, n)| (le, n - before(le)))
                .collect(),
        }
    }
}

/// The `q` quantile of cumulative buckets, interpolated linearly inside its bucket (as Prometheus's
/// `histogram_quantile` does); None without observations. In the `+Inf` bucket, the largest finite bound.
fn quantile(buckets: &[(f64, f64)], q: f64) -> Option<f64> {
    let total = buckets.last()?.1;
    if total <= 0.0 {
        return None;
    }
    let rank = q * total;
    let (mut lower, mut below) = (0.0, 0.0);
    for &(le, n) in buckets {
        if n >= rank {
            if le.is_infinite() {
                return Some(lower);
            }
            let inside = n - below;
            let share = if inside > 0.0 {
                (rank - below) / inside
            } else {
                1.0
            };
            return Some(lower + (le - lower) * share);
        }
        (lower, below) = (le, n);
    }
    Some(lower)
}

#[derive(Debug, Clone, Serialize, utoipa::ToSchema)]
pub struct Percentiles {
    pub p50: f64,
    pub p90: f64,
    pub p99: f64,
}

#[derive(Debug, Clone, Serialize, utoipa::ToSchema)]
pub struct ServingStats {
    /// Seconds the window spans (up to 60; less shortly after start).
    pub window_seconds: f64,
    /// Policy requests (HTTP `/v1/action(s)`, gRPC `GetAction` and stream messages) per second.
    pub requests_per_second: f64,
    /// Latency of HTTP `/v1/action(s)` in the window, milliseconds (from the histogram's buckets);
    /// absent without requests.
    pub latency_ms: Option<Percentiles>,
    /// Answers 429 (HTTP) or RESOURCE_EXHAUSTED (gRPC) in the window, and since the start.
    pub rejected_429: u64,
    pub rejected_429_total: u64,
    /// Answers 5xx (HTTP) or INTERNAL / UNAVAILABLE / UNKNOWN / DEADLINE_EXCEEDED / DATA_LOSS (gRPC).
    pub errors_5xx: u64,
    pub errors_5xx_total: u64,
    pub requests_total: u64,
    /// Decisions the log dropped (its queue was full, or the store refused every retry) in the window, and
    /// since the start.
    pub decisions_dropped: u64,
    pub decisions_dropped_total: u64,
}

/// The samples of recent calls.
pub struct StatsWindow {
    started: Instant,
    samples: Mutex<VecDeque<(Instant, Counts)>>,
}

impl Default for StatsWindow {
    fn default() -> Self {
        StatsWindow {
            started: Instant::now(),
            samples: Mutex::new(VecDeque::new()),
        }
    }
}

impl StatsWindow {
    /// Samples the server's metrics now and reports the window up to now.
    pub fn observe(&self) -> ServingStats {
        self.observe_text(Instant::now(), &metrics::render())
    }

    fn observe_text(&self, now: Instant, exposition: &str) -> ServingStats {
        let counts = Counts::of(exposition);
        let mut samples = self.samples.lock().unwrap();
        // Keep one sample at or before the window's start as the base.
        while samples.len() > 1 && now.duration_since(samples[1].0) >= WINDOW {
            samples.pop_front();
        }
        let (base_at, base) = match samples.front() {
            Some((at, c)) => (*at, c.clone()),
            None => (self.started, Counts::default()),
        };
        // At most one sample a second is kept: a caller polling in a loop cannot grow the window's memory.
        if samples
            .back()
            .is_none_or(|(last, _)| now.duration_since(*last) >= MIN_SPACING)
        {
            samples.push_back((now, counts.clone()));
        }
        let d = counts.since(&base);
        let secs = now.duration_since(base_at).as_secs_f64().max(1e-3);
        let ms = |q| quantile(&d.latency, q).map(|s| s * 1e3);
        ServingStats {
            window_seconds: secs,
            requests_per_second: d.requests / secs,
            latency_ms: ms(0.5).map(|p50| Percentiles {
                p50,
                p90: ms(0.9).unwrap_or(p50),
                p99: ms(0.99).unwrap_or(p50),
            }),
            rejected_429: d.rejected_429.round() as u64,
            rejected_429_total: counts.rejected_429.round() as u64,
            errors_5xx: d.errors_5xx.round() as u64,
            errors_5xx_total: counts.errors_5xx.round() as u64,
            requests_total: counts.requests.round() as u64,
            decisions_dropped: d.decisions_dropped.round() as u64,
            decisions_dropped_total: counts.decisions_dropped.round() as u64,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn exposition(ok: u64, rejected: u64, fast: u64, slow: u64) -> String {
        format!(
            "# TYPE cac_http_requests_total counter\n\
             cac_http_requests_total{{route=\"/v1/action\",method=\"POST\",status=\"200\"}} {ok}\n\
             cac_http_requests_total{{route=\"/v1/action\",method=\"POST\",status=\"429\"}} {rejected}\n\
             cac_http_requests_total{{route=\"/healthz\",method=\"GET\",status=\"200\"}} 1000\n\
             cac_http_requests_total{{route=\"/admin/v1/models\",method=\"GET\",status=\"500\"}} 2\n\
             # TYPE cac_http_request_duration_seconds histogram\n\
             cac_http_request_duration_seconds_bucket{{route=\"/v1/action\",le=\"0.001\"}} {fast}\n\
             cac_http_request_duration_seconds_bucket{{route=\"/v1/action\",le=\"0.01\"}} {}\n\
             cac_http_request_duration_seconds_bucket{{route=\"/v1/action\",le=\"+Inf\"}} {}\n\
             cac_http_request_duration_seconds_sum{{route=\"/v1/action\"}} 1\n\
             cac_http_request_duration_seconds_count{{route=\"/v1/action\"}} {}\n\
             # TYPE cac_grpc_stream_messages_total counter\n\
             cac_grpc_stream_messages_total{{code=\"OK\"}} 10\n\
             # TYPE cac_decisions_dropped_total counter\n\
             cac_decisions_dropped_total {rejected}\n",
            fast + slow,
            fast + slow,
            fast + slow
        )
    }

    #[test]
    fn counts_take_policy_routes_and_every_429_and_5xx() {
        let c = Counts::of(&exposition(90, 10, 80, 20));
        assert_eq!(c.requests, 90.0 + 10.0 + 10.0);
        assert_eq!(c.rejected_429, 10.0);
        assert_eq!(c.errors_5xx, 2.0);
        assert_eq!(c.decisions_dropped, 10.0);
        assert_eq!(
            c.latency,
            vec![(0.001, 80.0), (0.01, 100.0), (f64::INFINITY, 100.0)]
        );
    }

    #[test]
    fn quantiles_interpolate_inside_their_bucket() {
        let b = [(0.001, 80.0), (0.01, 100.0), (f64::INFINITY, 100.0)];
        assert!((quantile(&b, 0.5).unwrap() - 0.000625).abs() < 1e-12);
        assert!((quantile(&b, 0.9).unwrap() - 0.0055).abs() < 1e-12);
        assert_eq!(quantile(&[(0.001, 0.0), (f64::INFINITY, 0.0)], 0.5), None);
        assert_eq!(
            quantile(&[(0.001, 0.0), (f64::INFINITY, 4.0)], 0.5),
            Some(0.001)
        );
    }

    #[test]
    fn polling_in_a_loop_keeps_at_most_one_sample_a_second() {
        let w = StatsWindow::default();
        for ms in (0..5_000).step_by(10) {
            w.observe_text(
                w.started + Duration::from_millis(ms),
                &exposition(1, 0, 1, 0),
            );
        }
        assert_eq!(w.samples.lock().unwrap().len(), 5);
    }

    #[test]
    fn the_window_reports_the_difference_to_its_oldest_sample() {
        let w = StatsWindow::default();
        let t0 = w.started + Duration::from_secs(10);
        let first = w.observe_text(t0, &exposition(100, 0, 100, 0));
        assert!((first.requests_per_second - 11.0).abs() < 1e-9, "{first:?}");
        let later = w.observe_text(t0 + Duration::from_secs(20), &exposition(300, 5, 250, 50));
        assert_eq!(later.window_seconds, 20.0);
        assert_eq!(later.requests_per_second, (205.0 - 0.0) / 20.0);
        assert_eq!((later.rejected_429, later.rejected_429_total), (5, 5));
        assert_eq!(
            (later.decisions_dropped, later.decisions_dropped_total),
            (5, 5)
        );
        let p = later.latency_ms.unwrap();
        assert!(p.p50 <= 1.0 && p.p99 > 1.0, "{p:?}");
        // Past the window the older samples are dropped: the base moves up.
        let much_later = w.observe_text(t0 + Duration::from_secs(90), &exposition(300, 5, 250, 50));
        assert_eq!(much_later.requests_per_second, 0.0);
        assert_eq!(much_later.rejected_429, 0);
        assert!(much_later.latency_ms.is_none());
    }
}
