//! Prometheus metrics: one process-wide recorder (the `metrics` facade is global), rendered by `/metrics`.
//! Every metric the server records is named here.
use std::sync::OnceLock;
use std::time::Duration;

use axum::http::{Method, StatusCode};
use metrics::{counter, gauge, histogram, Counter, Histogram, SharedString};
use metrics_exporter_prometheus::{Matcher, PrometheusBuilder, PrometheusHandle};

use crate::ops::types::FeatureSource;

static HANDLE: OnceLock<Option<PrometheusHandle>> = OnceLock::new();

const LATENCY_BUCKETS: &[f64] = &[
    0.0001, 0.00025, 0.0005, 0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0,
];
const BATCH_BUCKETS: &[f64] = &[1.0, 2.0, 4.0, 8.0, 16.0, 32.0, 64.0, 128.0, 256.0, 512.0];

/// Installs the recorder once per process (later calls reuse it). None when another recorder was installed
/// first by the embedding program; `/metrics` then says so.
pub fn install() -> Option<PrometheusHandle> {
    HANDLE
        .get_or_init(|| {
            let builder = PrometheusBuilder::new()
                .set_buckets(LATENCY_BUCKETS)
                .and_then(|b| {
                    b.set_buckets_for_metric(
                        Matcher::Full("cac_inference_batch_size".into()),
                        BATCH_BUCKETS,
                    )
                })
                .expect("static bucket lists are non-empty");
            match builder.install_recorder() {
                Ok(h) => {
                    spawn_upkeep(h.clone());
                    Some(h)
                }
                Err(e) => {
                    tracing::warn!(error = %e, "metrics recorder not installed");
                    None
                }
            }
        })
        .clone()
}

/// How often histogram samples are folded into their buckets when nobody scrapes `/metrics`.
pub const UPKEEP_PERIOD: Duration = Duration::from_secs(5);

/// The exporter keeps every histogram sample until upkeep drains it, and upkeep otherwise runs only when
/// `/metrics` is scraped: an unscraped server grew by about 37 MB per million requests. One thread per
/// process (like the recorder) drains them on a timer.
fn spawn_upkeep(handle: PrometheusHandle) {
    let spawned = std::thread::Builder::new()
        .name("cac-metrics-upkeep".into())
        .spawn(move || loop {
            std::thread::sleep(UPKEEP_PERIOD);
            handle.run_upkeep();
        });
    if let Err(e) = spawned {
        tracing::warn!(error = %e, "metrics upkeep thread not started; histograms drain only on scrape");
    }
}

/// The Prometheus text exposition of everything recorded so far.
pub fn render() -> String {
    match install() {
        Some(h) => {
            // Counted in cac-core's policy head, which records no metrics itself.
            counter!("cac_policy_non_finite_rows_total")
                .absolute(cac_core::policy::non_finite_rows());
            h.run_upkeep();
            h.render()
        }
        None => "# metrics recorder unavailable\n".into(),
    }
}

/// `route` is the route table's pattern (`/v1/action`), `unmatched` for anything else.
pub fn http_request(route: &'static str, method: &Method, status: StatusCode, elapsed: Duration) {
    let (method, status) = (method_label(method), status_label(status));
    counter!("cac_http_requests_total", "route" => route, "method" => method, "status" => status)
        .increment(1);
    histogram!("cac_http_request_duration_seconds", "route" => route).record(elapsed.as_secs_f64());
}

// Static label values where the set is known, so that labelling a request allocates nothing.
fn method_label(m: &Method) -> SharedString {
    match *m {
        Method::GET => "GET".into(),
        Method::POST => "POST".into(),
        Method::PUT => "PUT".into(),
        Method::DELETE => "DELETE".into(),
        Method::HEAD => "HEAD".into(),
        Method::OPTIONS => "OPTIONS".into(),
        _ => m.as_str().to_string().into(),
    }
}

fn status_label(s: StatusCode) -> SharedString {
    const KNOWN: [&str; 14] = [
        "200", "400", "401", "403", "404", "405", "408", "413", "415", "422", "429", "500", "503",
        "504",
    ];
    let code = s.as_str();
    match KNOWN.iter().find(|k| **k == code) {
        Some(k) => (*k).into(),
        None => code.to_string().into(),
    }
}

/// One finished gRPC call (`grpc_metrics` records it): `method` is the method name (`GetAction`).
pub fn grpc_request(method: &'static str, code: tonic::Code, elapsed: Duration) {
    counter!("cac_grpc_requests_total", "method" => method, "code" => grpc_code_name(code))
        .increment(1);
    histogram!("cac_grpc_request_duration_seconds", "method" => method)
        .record(elapsed.as_secs_f64());
}

/// One message of a `StreamActions` stream answered (the stream itself is one call of `grpc_request`).
pub fn stream_message(code: tonic::Code, elapsed: Duration) {
    counter!("cac_grpc_stream_messages_total", "code" => grpc_code_name(code)).increment(1);
    histogram!("cac_grpc_stream_message_duration_seconds").record(elapsed.as_secs_f64());
}

/// A status code's name as gRPC spells it (`RESOURCE_EXHAUSTED`).
pub fn grpc_code_name(code: tonic::Code) -> &'static str {
    use tonic::Code::*;
    match code {
        Ok => "OK",
        Cancelled => "CANCELLED",
        Unknown => "UNKNOWN",
        InvalidArgument => "INVALID_ARGUMENT",
        DeadlineExceeded => "DEADLINE_EXCEEDED",
        NotFound => "NOT_FOUND",
        AlreadyExists => "ALREADY_EXISTS",
        PermissionDenied => "PERMISSION_DENIED",
        ResourceExhausted => "RESOURCE_EXHAUSTED",
        FailedPrecondition => "FAILED_PRECONDITION",
        Aborted => "ABORTED",
        OutOfRange => "OUT_OF_RANGE",
        Unimplemented => "UNIMPLEMENTED",
        Internal => "INTERNAL",
        Unavailable => "UNAVAILABLE",
        DataLoss => "DATA_LOSS",
        Unauthenticated => "UNAUTHENTICATED",
    }
}

/// Handles of the metrics recorded for every state and batch, registered once: a `counter!` call builds its
/// key and looks it up in the registry each time. They bind to the recorder installed at first use, so
/// that use installs ours first (as the server does at start).
struct PerState {
    missing: Counter,
    stale: Counter,
    sources: [Counter; FeatureSource::ALL.len()],
    queue: Histogram,
    batch_size: Histogram,
    forward: Histogram,
}

fn per_state() -> &'static PerState {
    static HANDLES: OnceLock<PerState> = OnceLock::new();
    HANDLES.get_or_init(|| {
        install();
        PerState {
            missing: counter!("cac_features_missing_total"),
            stale: counter!("cac_features_stale_total"),
            sources: FeatureSource::ALL
                .map(|s| counter!("cac_features_source_total", "source" => s.as_str())),
            queue: histogram!("cac_inference_queue_seconds"),
            batch_size: histogram!("cac_inference_batch_size"),
            forward: histogram!("cac_inference_forward_seconds"),
        }
    })
}

pub fn inference_batch(size: usize, forward: Duration) {
    let h = per_state();
    h.batch_size.record(size as f64);
    h.forward.record(forward.as_secs_f64());
}

pub fn queue_time(waited: Duration) {
    per_state().queue.record(waited.as_secs_f64());
}

pub fn rejected(reason: &'static str) {
    counter!("cac_requests_rejected_total", "reason" => reason).increment(1);
}

/// Per served state: neighbourhood cells without data, cells whose live value was stale, and the source.
pub fn features(missing: u32, stale: u32, source: FeatureSource) {
    let h = per_state();
    h.missing.increment(missing as u64);
    h.stale.increment(stale as u64);
    h.sources[source as usize].increment(1);
}

pub fn traffic_ingested(accepted: u32, ignored: u32) {
    counter!("cac_traffic_observations_total", "result" => "accepted").increment(accepted as u64);
    counter!("cac_traffic_observations_total", "result" => "ignored_older")
        .increment(ignored as u64);
}

pub fn events_ingested(accepted: u32, ignored: u32) {
    counter!("cac_live_events_total", "result" => "accepted").increment(accepted as u64);
    counter!("cac_live_events_total", "result" => "ignored").increment(ignored as u64);
}

pub fn outcomes_reported(accepted: usize, expired: u32) {
    counter!("cac_outcomes_total", "result" => "accepted").increment(accepted as u64);
    counter!("cac_outcomes_total", "result" => "ignored_expired").increment(expired as u64);
}

pub fn snapshot_refreshed(profile_entries: usize, live_entries: usize) {
    gauge!("cac_traffic_snapshot_profile_entries").set(profile_entries as f64);
    gauge!("cac_traffic_snapshot_live_entries").set(live_entries as f64);
    gauge!("cac_traffic_snapshot_refreshed_unix_seconds")
        .set(chrono::Utc::now().timestamp() as f64);
}

/// Live event rows a snapshot refresh read from the store (new ones, and an overlap read again when a row
/// came late).
pub fn event_rows_read(n: usize) {
    counter!("cac_traffic_snapshot_event_rows_read_total").increment(n as u64);
}

/// A one-state forward pass answered from the memo (`hit`) or run.
pub fn forward_memo(hit: bool) {
    counter!("cac_inference_forward_memo_total", "result" => if hit { "hit" } else { "miss" })
        .increment(1);
}

/// Live rows older than the retention, deleted from the store.
pub fn live_rows_expired(n: u64) {
    counter!("cac_traffic_live_expired_total").increment(n);
}

/// A forward pass panicked (`where`: `inline` on a request's worker, or `thread`, whose loop then goes on);
/// its requests were answered 503.
pub fn inference_panicked(place: &'static str) {
    counter!("cac_inference_panics_total", "path" => place).increment(1);
}

/// 1 while the server serves a snapshot it could not refresh from the store (degraded, still ready).
/// One state scored by both the live model and the shadow: whether their greedy moves agree, the KL
/// divergence of the shadow's distribution from the live one, and each one's greedy move.
pub fn shadow_compared(agree: bool, kl: f64, live: &'static str, shadow: &'static str) {
    counter!("cac_shadow_compared_total", "agree" => if agree { "true" } else { "false" })
        .increment(1);
    histogram!("cac_shadow_kl").record(kl);
    counter!("cac_shadow_action_total", "model" => "live", "action" => live).increment(1);
    counter!("cac_shadow_action_total", "model" => "shadow", "action" => shadow).increment(1);
}

/// A state the shadow could not score (its inference was refused or failed).
pub fn shadow_skipped() {
    counter!("cac_shadow_skipped_total").increment(1);
}

/// Decisions appended to the log.
pub fn decisions_logged(n: usize) {
    counter!("cac_decisions_logged_total").increment(n as u64);
}

/// Decisions the log could not keep (its queue was full, or the store refused every attempt to append).
pub fn decisions_dropped(n: usize) {
    counter!("cac_decisions_dropped_total").increment(n as u64);
}

/// A `StreamActions` message that waited for its stream's message budget to refill.
pub fn stream_paced() {
    counter!("cac_grpc_stream_paced_total").increment(1);
}

/// A failed decision append that the log's writer tries again after a wait.
pub fn decisions_append_retried() {
    counter!("cac_decisions_append_retries_total").increment(1);
}

pub fn degraded(on: bool) {
    gauge!("cac_degraded").set(on as u8 as f64);
}

pub fn snapshot_refresh_failed() {
    counter!("cac_traffic_snapshot_refresh_failures_total").increment(1);
}

/// `cac_model_info{name, version, algorithm} 1` for the serving model; the previous one is set to 0.
pub fn model_active(
    name: &str,
    version: &str,
    algorithm: &str,
    previous: Option<(&str, &str, &str)>,
) {
    if let Some((n, v, a)) = previous {
        gauge!("cac_model_info", "name" => n.to_string(), "version" => v.to_string(), "algorithm" => a.to_string()).set(0.0);
    }
    gauge!("cac_model_info", "name" => name.to_string(), "version" => version.to_string(), "algorithm" => algorithm.to_string()).set(1.0);
}

pub fn model_load(result: &'static str) {
    counter!("cac_model_loads_total", "result" => result).increment(1);
}

#[cfg(test)]
mod tests {
    /// Histogram samples pile up until upkeep; the soak in scripts/load.sh found RSS growing without a
    /// scraper. The recorder must come with its upkeep thread.
    #[cfg(target_os = "linux")]
    #[test]
    fn installing_the_recorder_starts_its_upkeep_thread() {
        assert!(super::install().is_some());
        let names = || -> Vec<String> {
            std::fs::read_dir("/proc/self/task")
                .unwrap()
                .filter_map(|t| std::fs::read_to_string(t.ok()?.path().join("comm")).ok())
                .map(|n| n.trim().to_string())
                .collect()
        };
        // A thread names itself once it runs; until then it shows its parent's name.
        let started = std::time::Instant::now();
        while !names().iter().any(|n| n.starts_with("cac-metrics-up")) {
            assert!(
                started.elapsed() < std::time::Duration::from_secs(5),
                "threads: {:?}",
                names()
            );
            std::thread::sleep(std::time::Duration::from_millis(10));
        }
    }
}
