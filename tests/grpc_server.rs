//! The gRPC server (and the behaviours shared with HTTP under load: overload, deadlines, shutdown), spoken to
//! with real tonic and reqwest clients.
mod common;

use std::time::Duration;

use cac_serve::proto::policy_service_client::PolicyServiceClient;
use cac_serve::proto::{stream_action_reply::Reply, ActionRequest};
use serde_json::{json, Value};
use tokio_stream::StreamExt;

async fn channel(url: &str) -> tonic::transport::Channel {
    tonic::transport::Endpoint::from_shared(url.to_string())
        .unwrap()
        .connect()
        .await
        .unwrap()
}

fn request(id: &str, row: u32, col: u32) -> ActionRequest {
    let (lat, lng) = common::center(row, col);
    ActionRequest {
        request_id: id.into(),
        vehicle_id: "taxi-1".into(),
        lat,
        lng,
        unix_seconds: 1_467_590_400,
        timestamp_rfc3339: String::new(),
        sample: true,
        seed: Some(7),
    }
}

#[tokio::test]
async fn get_action_health_and_reflection() {
    let s = common::start_server(|_, _| {}).await;
    let mut client = PolicyServiceClient::connect(s.grpc.clone()).await.unwrap();
    let r = client
        .get_action(request("a", 2, 1))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(
        (
            r.request_id.as_str(),
            r.model_version.as_str(),
            r.row,
            r.col,
            r.slot,
            r.day
        ),
        ("a", "m/v1", 2, 1, 96, 0)
    );
    assert_eq!(r.actions.len(), 10);
    let total: f32 = r.actions.iter().map(|a| a.prob).sum();
    assert!((total - 1.0).abs() < 1e-5);
    // Bit-exact by promise: a masked move gets exactly zero mass, not a rounded one.
    assert!(
        r.actions[4].masked && r.actions[4].prob == 0.0,
        "S of (2, 1) enters the blocked cell"
    );
    assert_eq!(r.actions[8].target_cell, 2 * 8 + 1);
    let again = client
        .get_action(request("b", 2, 1))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(
        again.sampled_action, r.sampled_action,
        "seeded draws repeat"
    );
    assert!(r.sampled_action.is_some_and(|a| a != 4));
    // The HTTP adapter gives the same distribution for the same state: one core.
    let (lat, lng) = common::center(2, 1);
    let v: Value = reqwest::Client::new()
        .post(format!("{}/v1/action", s.http))
        .json(&json!({ "lat": lat, "lng": lng, "timestamp": 1_467_590_400 }))
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    for (a, h) in r.actions.iter().zip(v["actions"].as_array().unwrap()) {
        // Bit-exact by promise: both transports call the one core, which answers a single state the same way.
        assert_eq!(a.prob, h["prob"].as_f64().unwrap() as f32);
    }
    let bad = client
        .get_action(ActionRequest {
            lat: f64::NAN,
            ..request("c", 0, 0)
        })
        .await
        .unwrap_err();
    assert_eq!(bad.code(), tonic::Code::InvalidArgument);
    assert_eq!(bad.metadata().get("x-field").unwrap(), "lat");
    let bad = client
        .get_action(ActionRequest {
            unix_seconds: 0,
            ..request("d", 0, 0)
        })
        .await
        .unwrap_err();
    assert_eq!(bad.code(), tonic::Code::InvalidArgument);

    let mut health = tonic_health::pb::health_client::HealthClient::new(channel(&s.grpc).await);
    let h = health
        .check(tonic_health::pb::HealthCheckRequest {
            service: "cac.v1.PolicyService".into(),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(
        h.status(),
        tonic_health::pb::health_check_response::ServingStatus::Serving
    );

    use tonic_reflection::pb::v1::{
        server_reflection_client::ServerReflectionClient,
        server_reflection_request::MessageRequest, server_reflection_response::MessageResponse,
        ServerReflectionRequest,
    };
    let mut refl = ServerReflectionClient::new(channel(&s.grpc).await);
    let req = ServerReflectionRequest {
        host: String::new(),
        message_request: Some(MessageRequest::ListServices(String::new())),
    };
    let mut replies = refl
        .server_reflection_info(tokio_stream::iter(vec![req]))
        .await
        .unwrap()
        .into_inner();
    let Some(MessageResponse::ListServicesResponse(list)) =
        replies.next().await.unwrap().unwrap().message_response
    else {
        panic!("no service list")
    };
    let names: Vec<String> = list.service.into_iter().map(|s| s.name).collect();
    assert!(
        names.contains(&"cac.v1.PolicyService".to_string()),
        "{names:?}"
    );
    assert!(
        names.contains(&"grpc.health.v1.Health".to_string()),
        "{names:?}"
    );

    // The older v1alpha protocol, which many clients still speak, answers too.
    use tonic_reflection::pb::v1alpha::{
        server_reflection_client::ServerReflectionClient as AlphaClient,
        server_reflection_request::MessageRequest as AlphaRequest,
        server_reflection_response::MessageResponse as AlphaResponse,
        ServerReflectionRequest as AlphaReflectionRequest,
    };
    let mut alpha = AlphaClient::new(channel(&s.grpc).await);
    let req = AlphaReflectionRequest {
        host: String::new(),
        message_request: Some(AlphaRequest::ListServices(String::new())),
    };
    let mut replies = alpha
        .server_reflection_info(tokio_stream::iter(vec![req]))
        .await
        .unwrap()
        .into_inner();
    let Some(AlphaResponse::ListServicesResponse(list)) =
        replies.next().await.unwrap().unwrap().message_response
    else {
        panic!("no v1alpha service list")
    };
    assert!(list
        .service
        .iter()
        .any(|s| s.name == "cac.v1.PolicyService"));
}

#[tokio::test]
async fn a_stream_over_its_message_budget_is_paced_and_every_message_answered() {
    let s = common::start_server(|_, c| c.stream_message_rate = 10).await;
    let mut client = PolicyServiceClient::connect(s.grpc.clone()).await.unwrap();
    let (tx, rx) = tokio::sync::mpsc::channel(64);
    let mut replies = client
        .stream_actions(tokio_stream::wrappers::ReceiverStream::new(rx))
        .await
        .unwrap()
        .into_inner();
    let paced_before = common::metric_sum(&s.http, "cac_grpc_stream_paced_total").await;
    // 40 at once: the burst of 10 at once, the other 30 as the budget refills (10 a second), every one
    // answered in order and none refused.
    let started = std::time::Instant::now();
    for i in 0..40 {
        tx.send(request(&i.to_string(), 1, 1)).await.unwrap();
    }
    for i in 0..40 {
        match replies.next().await.unwrap().unwrap().reply.unwrap() {
            Reply::Action(a) => assert_eq!(a.request_id, i.to_string()),
            Reply::Error(e) => panic!("message {i} refused: {e:?}"),
        }
    }
    // The budget is the floor of the stream's time: 30 messages past the burst need about 3 s.
    assert!(
        started.elapsed() >= Duration::from_secs(2),
        "{:?} for 40 messages at 10 a second",
        started.elapsed()
    );
    let paced = common::metric_sum(&s.http, "cac_grpc_stream_paced_total").await - paced_before;
    assert!(paced >= 25.0, "{paced} paced waits");
    // Another stream has its own budget.
    let fresh: Vec<_> = (0..10).map(|i| request(&i.to_string(), 1, 1)).collect();
    let mut other = client
        .stream_actions(tokio_stream::iter(fresh))
        .await
        .unwrap()
        .into_inner();
    let mut n = 0;
    while let Some(r) = other.next().await {
        assert!(matches!(r.unwrap().reply, Some(Reply::Action(_))));
        n += 1;
    }
    assert_eq!(n, 10);
}

#[tokio::test]
async fn a_message_without_a_request_id_gets_one_of_its_own() {
    let s = common::start_server(|_, _| {}).await;
    let mut client = PolicyServiceClient::connect(s.grpc.clone()).await.unwrap();
    let unnamed: Vec<_> = (0..20).map(|_| request("", 1, 1)).collect();
    let mut replies = client
        .stream_actions(tokio_stream::iter(unnamed))
        .await
        .unwrap()
        .into_inner();
    let mut ids = std::collections::HashSet::new();
    while let Some(r) = replies.next().await {
        match r.unwrap().reply.unwrap() {
            Reply::Action(a) => {
                assert!(ids.insert(a.request_id.clone()) && a.request_id.len() == 36)
            }
            Reply::Error(e) => panic!("{e:?}"),
        }
    }
    assert_eq!(ids.len(), 20, "each decision its own id");
    let one = client
        .get_action(request("", 1, 1))
        .await
        .unwrap()
        .into_inner();
    assert!(!one.request_id.is_empty() && !ids.contains(&one.request_id));
    // A named message keeps its name.
    let named = client
        .get_action(request("mine", 1, 1))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(named.request_id, "mine");
}

/// A paced stream can hold only its own HTTP/2 window of the connection's: the server offers every stream a
/// small window and the connection one window per stream it may carry. With hyper's default (1 MiB for the
/// stream and for the connection alike) one stream the server stopped reading took the connection's whole
/// window and slowed every other stream on it (loadgen grpc-fair, BENCHMARKS.md "gRPC streaming").
#[tokio::test]
async fn a_stream_window_is_a_small_share_of_the_connection_window() {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let s = common::start_server(|_, _| {}).await;
    let addr = s.grpc.trim_start_matches("http://");
    let mut tcp = tokio::net::TcpStream::connect(addr).await.unwrap();
    // The client preface and an empty SETTINGS frame (RFC 9113 3.4, 6.5).
    tcp.write_all(b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n\0\0\0\x04\0\0\0\0\0")
        .await
        .unwrap();
    let (mut stream_window, mut connection_window, mut max_streams) = (65_535u64, 65_535u64, None);
    let mut saw_update = false;
    let read = async {
        while !saw_update {
            let mut head = [0u8; 9];
            tcp.read_exact(&mut head).await.unwrap();
            let len = u32::from_be_bytes([0, head[0], head[1], head[2]]) as usize;
            let (kind, flags) = (head[3], head[4]);
            let stream = u32::from_be_bytes([head[5], head[6], head[7], head[8]]) & 0x7fff_ffff;
            let mut body = vec![0u8; len];
            tcp.read_exact(&mut body).await.unwrap();
            match kind {
                // SETTINGS (not an ACK): 6-byte (id, value) pairs.
                0x4 if flags & 1 == 0 => {
                    for p in body.chunks(6) {
                        let value = u32::from_be_bytes([p[2], p[3], p[4], p[5]]) as u64;
                        match u16::from_be_bytes([p[0], p[1]]) {
                            0x3 => max_streams = Some(value),
                            0x4 => stream_window = value,
                            _ => {}
                        }
                    }
                }
                // WINDOW_UPDATE of the connection.
                0x8 if stream == 0 => {
                    connection_window +=
                        u32::from_be_bytes([body[0], body[1], body[2], body[3]]) as u64;
                    saw_update = true;
                }
                _ => {}
            }
        }
    };
    tokio::time::timeout(Duration::from_secs(10), read)
        .await
        .unwrap();
    let max_streams = max_streams.expect("the server limits streams per connection");
    assert!(
        stream_window <= 65_535,
        "a stream may send {stream_window} bytes unread"
    );
    assert!(
        connection_window >= stream_window * max_streams,
        "the connection's window ({connection_window}) is less than {max_streams} streams' ({stream_window} each)"
    );
}

#[tokio::test]
async fn stream_errors_do_not_end_the_stream() {
    let s = common::start_server(|_, _| {}).await;
    let mut client = PolicyServiceClient::connect(s.grpc.clone()).await.unwrap();
    let msgs = vec![
        request("1", 0, 0),
        ActionRequest {
            lat: 10.0,
            ..request("2", 0, 0)
        },
        request("3", 3, 3),
        ActionRequest {
            timestamp_rfc3339: "tomorrow".into(),
            ..request("4", 0, 0)
        },
        request("5", 5, 7),
    ];
    let mut replies = client
        .stream_actions(tokio_stream::iter(msgs))
        .await
        .unwrap()
        .into_inner();
    let mut got = Vec::new();
    while let Some(r) = replies.next().await {
        got.push(r.unwrap().reply.unwrap());
    }
    assert_eq!(got.len(), 5, "one reply per message");
    let ids: Vec<String> = got
        .iter()
        .map(|r| match r {
            Reply::Action(a) => format!("ok:{}", a.request_id),
            Reply::Error(e) => format!("err:{}:{}:{}", e.request_id, e.code, e.field),
        })
        .collect();
    assert_eq!(
        ids,
        [
            "ok:1",
            "err:2:INVALID_ARGUMENT:lat",
            "ok:3",
            "err:4:INVALID_ARGUMENT:timestamp_rfc3339",
            "ok:5"
        ]
    );
    // A long stream with a slow reader: the server waits for the reader (bounded channel) and loses nothing.
    let (tx, rx) = tokio::sync::mpsc::channel(4);
    let mut replies = client
        .stream_actions(tokio_stream::wrappers::ReceiverStream::new(rx))
        .await
        .unwrap()
        .into_inner();
    let sender = tokio::spawn(async move {
        for i in 0..300 {
            tx.send(request(&i.to_string(), i % 6, i % 8))
                .await
                .unwrap();
        }
    });
    let mut n = 0;
    while let Some(r) = replies.next().await {
        let Some(Reply::Action(a)) = r.unwrap().reply else {
            panic!("unexpected error reply")
        };
        assert_eq!(a.request_id, n.to_string(), "in order");
        n += 1;
        if n % 50 == 0 {
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
    }
    sender.await.unwrap();
    assert_eq!(n, 300);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn overload_gets_429_and_resource_exhausted() {
    let s = common::start_server(|_, c| {
        c.queue_capacity = 2;
        c.max_batch = 1;
        // Single requests too go through the queue (by default they run inline and are never refused).
        c.inline_states = 0;
    })
    .await;
    let (lat, lng) = common::center(2, 2);
    let state = json!({ "lat": lat, "lng": lng, "timestamp": 0 });
    let states: Vec<Value> = (0..100).map(|_| state.clone()).collect();
    let http = reqwest::Client::new();
    let resp = http
        .post(format!("{}/v1/actions", s.http))
        .json(&json!({ "states": states }))
        .send()
        .await
        .unwrap();
    assert_eq!(resp.status(), 429);
    assert_eq!(resp.headers()["retry-after"], "1");
    let v: Value = resp.json().await.unwrap();
    assert!(v["error"].as_str().unwrap().contains("overloaded"));
    // Many concurrent single requests: each is answered or refused, never anything else.
    let mut tasks = Vec::new();
    for i in 0..64 {
        let client = PolicyServiceClient::connect(s.grpc.clone()).await.unwrap();
        tasks.push(tokio::spawn(async move {
            let mut client = client;
            match client.get_action(request(&i.to_string(), 2, 2)).await {
                Ok(_) => tonic::Code::Ok,
                Err(e) => e.code(),
            }
        }));
    }
    for t in tasks {
        let code = t.await.unwrap();
        assert!(
            matches!(code, tonic::Code::Ok | tonic::Code::ResourceExhausted),
            "{code:?}"
        );
    }
    // The server still serves afterwards.
    let ok = http
        .post(format!("{}/v1/action", s.http))
        .json(&state)
        .send()
        .await
        .unwrap();
    assert_eq!(ok.status(), 200);
}

#[tokio::test]
async fn a_request_past_its_deadline_gets_504_and_deadline_exceeded() {
    // The inference thread waits 100 ms to fill a batch; requests (all queued) give up after 5 ms.
    let s = common::start_server(|_, c| {
        c.inline_states = 0;
        c.max_wait_us = 100_000;
        c.request_timeout_ms = 5;
    })
    .await;
    let (lat, lng) = common::center(2, 2);
    let resp = reqwest::Client::new()
        .post(format!("{}/v1/action", s.http))
        .json(&json!({ "lat": lat, "lng": lng, "timestamp": 0 }))
        .send()
        .await
        .unwrap();
    assert_eq!(resp.status(), 504);
    let mut client = PolicyServiceClient::connect(s.grpc.clone()).await.unwrap();
    let err = client.get_action(request("x", 2, 2)).await.unwrap_err();
    assert_eq!(err.code(), tonic::Code::DeadlineExceeded);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn shutdown_drains_in_flight_requests_and_streams() {
    // Batches wait 300 ms to fill, so requests (all queued) are still in flight when shutdown starts.
    let mut s = common::start_server(|_, c| {
        c.inline_states = 0;
        c.max_wait_us = 300_000;
        c.request_timeout_ms = 5_000;
    })
    .await;
    let http = reqwest::Client::new();
    let (lat, lng) = common::center(2, 2);
    let mut in_flight = Vec::new();
    for _ in 0..5 {
        let req = http
            .post(format!("{}/v1/action", s.http))
            .json(&json!({ "lat": lat, "lng": lng, "timestamp": 0 }));
        in_flight.push(tokio::spawn(async move {
            req.send().await.map(|r| r.status().as_u16())
        }));
    }
    let mut client = PolicyServiceClient::connect(s.grpc.clone()).await.unwrap();
    let (tx, rx) = tokio::sync::mpsc::channel(4);
    let mut replies = client
        .stream_actions(tokio_stream::wrappers::ReceiverStream::new(rx))
        .await
        .unwrap()
        .into_inner();
    tx.send(request("first", 1, 0)).await.unwrap();
    assert!(matches!(
        replies.next().await.unwrap().unwrap().reply,
        Some(Reply::Action(_))
    ));
    tx.send(request("during", 1, 0)).await.unwrap();
    tokio::time::sleep(Duration::from_millis(100)).await;
    let started = std::time::Instant::now();
    s.shutdown().await;
    assert!(
        started.elapsed() < Duration::from_secs(4),
        "drained well within the grace period"
    );
    for t in in_flight {
        assert_eq!(
            t.await.unwrap().unwrap(),
            200,
            "in-flight HTTP request finished"
        );
    }
    // The message being worked on is answered, then the stream ends cleanly.
    let r = replies.next().await.unwrap().unwrap();
    assert!(matches!(r.reply, Some(Reply::Action(a)) if a.request_id == "during"));
    assert!(replies.next().await.is_none_or(|r| r.is_ok()));
    // Nothing listens any more.
    assert!(http
        .get(format!("{}/healthz", s.http))
        .send()
        .await
        .is_err());
}

/// The value of the Prometheus sample `name` whose labels include every one of `labels` (0 when absent).
fn sample(text: &str, name: &str, labels: &[&str]) -> f64 {
    text.lines()
        .filter(|l| l.starts_with(&format!("{name}{{")))
        .filter(|l| labels.iter().all(|want| l.contains(want)))
        .filter_map(|l| l.rsplit(' ').next()?.parse::<f64>().ok())
        .sum()
}

/// The metrics layer counts every call once, by method and final code: a unary success, a unary failure,
/// and a whole stream (whose messages are counted apart, by their own codes).
#[tokio::test]
async fn every_grpc_call_is_counted_once_by_its_final_code() {
    let s = common::start_server(|_, _| {}).await;
    let scrape = || async {
        reqwest::get(format!("{}/metrics", s.http))
            .await
            .unwrap()
            .text()
            .await
            .unwrap()
    };
    let calls = "cac_grpc_requests_total";
    let before = scrape().await;
    let mut client = PolicyServiceClient::connect(s.grpc.clone()).await.unwrap();
    client.get_action(request("ok", 2, 1)).await.unwrap();
    let bad = ActionRequest {
        lat: 1000.0,
        ..request("bad", 2, 1)
    };
    let err = client.get_action(bad.clone()).await.unwrap_err();
    assert_eq!(err.code(), tonic::Code::InvalidArgument);
    let msgs = vec![request("1", 0, 0), bad];
    let mut replies = client
        .stream_actions(tokio_stream::iter(msgs))
        .await
        .unwrap()
        .into_inner();
    while let Some(r) = replies.next().await {
        r.unwrap();
    }
    // The stream's call ends with its trailers, which the client has read; the server records it then.
    let after = common::eventually(|| async {
        let t = scrape().await;
        (sample(&t, calls, &["StreamActions", "\"OK\""])
            > sample(&before, calls, &["StreamActions", "\"OK\""]))
        .then_some(t)
    })
    .await;
    let grew = |labels: &[&str]| sample(&after, calls, labels) - sample(&before, calls, labels);
    // Other tests of this binary share the process's recorder: at least this test's calls.
    assert!(grew(&["\"GetAction\"", "\"OK\""]) >= 1.0, "{after}");
    assert!(
        grew(&["\"GetAction\"", "\"INVALID_ARGUMENT\""]) >= 1.0,
        "{after}"
    );
    let messages = "cac_grpc_stream_messages_total";
    let bad_messages = sample(&after, messages, &["\"INVALID_ARGUMENT\""])
        - sample(&before, messages, &["\"INVALID_ARGUMENT\""]);
    assert!(bad_messages >= 1.0, "{after}");
    assert!(
        after.contains("cac_grpc_request_duration_seconds_bucket{method=\"GetAction\""),
        "{after}"
    );
}
