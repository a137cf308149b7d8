//! Property-based fuzzing (proptest) of every parser that takes outside input: the JSON request bodies (also
//! through the real HTTP server), the GPS CSV rows, the checkpoint manifest loader and the protobuf request
//! conversion. Each must answer malformed input with an error, never a panic or a 5xx, and what it accepts
//! must be valid. CI runs proptest's default 256 cases per property; a longer run:
//!   PROPTEST_CASES=20000 cargo test --release --test fuzz
//! Every input that once crashed is pinned below as a plain regression test.
mod common;

use std::sync::OnceLock;

use cac_serve::city::{Cell, City};
use cac_serve::prepare::reader::{parse_chunk, Columns, ParseCtx};
use cac_serve::serve::serving::core::locate;
use cac_serve::serve::transport::grpc::{events_of, observations_of, query_of};
use cac_serve::serve::transport::http::{ActionRequest, ActionsRequest, TrafficBatch};
use cac_serve::{checkpoint, policy::Policy, proto as pb};
use proptest::prelude::*;
use proptest::strategy::ValueTree;
use prost::Message;
use serde_json::{json, Value};

/// What `locate` accepted lies on the grid.
fn check_located(city: &City, q: &cac_serve::serve::serving::core::StateQuery) {
    if let Ok((cell, _)) = locate(city, q) {
        assert!(cell.row < city.rows && cell.col < city.cols, "{cell:?}");
    }
}

/// Any JSON value, biased toward the shapes the API uses (numbers at the edges, timestamp-like text).
fn json_value() -> impl Strategy<Value = Value> {
    let leaf = prop_oneof![
        Just(Value::Null),
        any::<bool>().prop_map(Value::from),
        any::<i64>().prop_map(Value::from),
        any::<u64>().prop_map(Value::from),
        any::<f64>().prop_map(|f| json!(f)),
        (-100.0..200.0f64).prop_map(|f| json!(f)),
        "[0-9T:+Z.-]{0,30}".prop_map(Value::from),
        ".{0,20}".prop_map(Value::from),
    ];
    leaf.prop_recursive(3, 24, 4, |inner| {
        prop_oneof![
            prop::collection::vec(inner.clone(), 0..4).prop_map(Value::from),
            prop::collection::btree_map(field_name(), inner, 0..4)
                .prop_map(|m| Value::Object(m.into_iter().collect())),
        ]
    })
}

fn field_name() -> impl Strategy<Value = String> {
    prop_oneof![
        prop::sample::select(vec![
            "lat",
            "lng",
            "timestamp",
            "sample",
            "seed",
            "vehicle_id",
            "states",
            "observations",
            "row",
            "col",
            "event_time",
            "demand",
            "speed_kmh",
        ])
        .prop_map(String::from),
        "[a-z_]{1,8}",
    ]
}

/// A mostly well-formed state with one or more fields replaced by arbitrary values.
fn action_body() -> impl Strategy<Value = Value> {
    (
        22.45..22.6f64,
        113.95..114.1f64,
        prop::collection::btree_map(field_name(), json_value(), 0..3),
    )
        .prop_map(|(lat, lng, replaced)| {
            let mut v = json!({ "lat": lat, "lng": lng, "timestamp": 1_467_590_400 });
            for (k, x) in replaced {
                v[k] = x;
            }
            v
        })
}

proptest! {
    #[test]
    fn json_bodies_parse_or_fail_cleanly(bytes in prop::collection::vec(any::<u8>(), 0..200)) {
        let city = common::tiny_city();
        if let Ok(r) = serde_json::from_slice::<ActionRequest>(&bytes) {
            if let Ok(q) = r.to_query() { check_located(&city, &q); }
        }
        if let Ok(r) = serde_json::from_slice::<ActionsRequest>(&bytes) {
            for s in &r.states { let _ = s.to_query(); }
        }
        if let Ok(b) = serde_json::from_slice::<TrafficBatch>(&bytes) { let _ = b.to_inputs(); }
    }

    #[test]
    fn json_states_parse_or_fail_cleanly(body in action_body()) {
        let city = common::tiny_city();
        if let Ok(r) = serde_json::from_value::<ActionRequest>(body.clone()) {
            if let Ok(q) = r.to_query() { check_located(&city, &q); }
        }
        let batch = json!({ "observations": [body] });
        if let Ok(b) = serde_json::from_value::<TrafficBatch>(batch) { let _ = b.to_inputs(); }
    }

    #[test]
    fn proto_bytes_decode_or_fail_cleanly(bytes in prop::collection::vec(any::<u8>(), 0..200)) {
        let city = common::tiny_city();
        if let Ok(m) = pb::ActionRequest::decode(bytes.as_slice()) {
            if let Ok(q) = query_of(&m) { check_located(&city, &q); }
        }
        if let Ok(m) = pb::IngestTrafficRequest::decode(bytes.as_slice()) { let _ = observations_of(&m); }
    }

    #[test]
    fn proto_requests_convert_or_fail_cleanly(
        lat in any::<f64>(), lng in any::<f64>(), unix in any::<i64>(),
        text in prop_oneof![".{0,30}", "[0-9T:+Z.-]{0,30}"], sample in any::<bool>(),
        seed in any::<Option<u64>>(), row in any::<u32>(), col in any::<u32>(), demand in any::<Option<f32>>(),
    ) {
        let city = common::tiny_city();
        let m = pb::ActionRequest { lat, lng, unix_seconds: unix, timestamp_rfc3339: text, sample, seed, ..Default::default() };
        if let Ok(q) = query_of(&m) { check_located(&city, &q); }
        let obs = pb::TrafficObservation { row, col, event_unix_seconds: unix, demand, ..Default::default() };
        let event = pb::LiveEvent { kind: row as i32 % 5 - 1, row, col, event_unix_millis: unix, vehicle_id: String::new() };
        let req = pb::IngestTrafficRequest { observations: vec![obs], events: vec![event] };
        let _ = observations_of(&req);
        let _ = events_of(&req);
    }
}

fn gps_ctx(city: &City) -> ParseCtx<'_> {
    ParseCtx {
        cols: Columns::from_header(b"plate_id,timestamp,lng,lat,occupied").unwrap(),
        city,
        tz: chrono_tz::Asia::Shanghai,
    }
}

/// One CSV field: valid-looking values of each column, edge cases and noise.
fn gps_field() -> impl Strategy<Value = String> {
    prop_oneof![
        "[A-Z0-9]{1,8}",
        "2016-07-0[1-9] [0-2][0-9]:[0-5][0-9]:[0-5][0-9]",
        "1467[0-9]{6}",
        (113.9..114.2f64).prop_map(|f| f.to_string()),
        (22.4..22.7f64).prop_map(|f| f.to_string()),
        prop::sample::select(vec![
            "0", "1", "true", "false", "NaN", "inf", "-0", "", " ", "\"x\"", "1e309"
        ])
        .prop_map(String::from),
        any::<f64>().prop_map(|f| f.to_string()),
        ".{0,12}",
    ]
}

proptest! {
    #[test]
    fn gps_rows_parse_or_are_counted_as_dropped(
        rows in prop::collection::vec(prop::collection::vec(gps_field(), 0..7), 0..20),
    ) {
        let city = common::tiny_city();
        let text: String = rows.iter().map(|r| r.join(",") + "\n").collect();
        let out = parse_chunk(text.as_bytes(), &gps_ctx(&city));
        prop_assert_eq!(out.recs.len() as u64 + out.drops.total(), out.rows);
        for (plate, rec) in &out.recs {
            prop_assert!((*plate as usize) < out.plates.len());
            prop_assert!(rec.cell() < city.rows * city.cols);
            let cell = Cell { row: rec.cell() / city.cols, col: rec.cell() % city.cols };
            prop_assert!(city.is_accessible(cell));
        }
    }

    #[test]
    fn gps_bytes_never_panic(bytes in prop::collection::vec(any::<u8>(), 0..400)) {
        let city = common::tiny_city();
        let out = parse_chunk(&bytes, &gps_ctx(&city));
        prop_assert_eq!(out.recs.len() as u64 + out.drops.total(), out.rows);
    }
}

/// A valid manifest (of a random tiny actor) to mutate; written once per test binary.
fn valid_checkpoint() -> &'static (tempfile::TempDir, std::path::PathBuf, Value) {
    static CELL: OnceLock<(tempfile::TempDir, std::path::PathBuf, Value)> = OnceLock::new();
    CELL.get_or_init(|| {
        let dir = tempfile::tempdir().unwrap();
        let (version, _, _) = common::write_random_actor(dir.path(), "m", "v1", 3);
        let text = std::fs::read_to_string(version.join(checkpoint::MANIFEST)).unwrap();
        (dir, version, serde_json::from_str(&text).unwrap())
    })
}

/// Every (path, value) leaf of a JSON tree, so a mutation can target any field of the manifest.
fn leaf_paths(v: &Value, prefix: &mut Vec<String>, out: &mut Vec<Vec<String>>) {
    match v {
        Value::Object(m) => m.iter().for_each(|(k, x)| {
            prefix.push(k.clone());
            leaf_paths(x, prefix, out);
            prefix.pop();
        }),
        Value::Array(a) if !a.is_empty() && a.len() <= 16 => {
            a.iter().enumerate().for_each(|(i, x)| {
                prefix.push(i.to_string());
                leaf_paths(x, prefix, out);
                prefix.pop();
            })
        }
        _ => out.push(prefix.clone()),
    }
}

fn set_path(v: &mut Value, path: &[String], x: Value) {
    let target = path.iter().fold(v, |node, k| match node {
        Value::Array(a) => &mut a[k.parse::<usize>().unwrap()],
        other => &mut other[k.as_str()],
    });
    *target = x;
}

/// Loads a manifest written into a copy of the valid checkpoint; a model that loads must serve distributions.
fn load_with_manifest(manifest: &[u8]) {
    let (_, version, _) = valid_checkpoint();
    let dir = tempfile::tempdir().unwrap();
    let copy = dir.path().join("v1");
    std::fs::create_dir(&copy).unwrap();
    for entry in std::fs::read_dir(version).unwrap() {
        let entry = entry.unwrap();
        std::fs::copy(entry.path(), copy.join(entry.file_name())).unwrap();
    }
    std::fs::write(copy.join(checkpoint::MANIFEST), manifest).unwrap();
    let read = checkpoint::read_verified(&copy);
    let loaded = Policy::load(&copy, tch::Device::Cpu);
    if let Ok(p) = loaded {
        assert!(
            read.is_ok(),
            "Policy::load accepted what read_verified refused"
        );
        let probs = p.distribution_raw(&[0.0; cac_serve::features::Schema::V1.len()], None);
        let total: f32 = probs.iter().sum();
        assert!(
            probs.iter().all(|v| v.is_finite()) && (total - 1.0).abs() < 1e-4,
            "{probs:?}"
        );
    }
}

proptest! {
    #[test]
    fn mutated_manifests_load_or_are_refused(pick in any::<prop::sample::Index>(), value in json_value()) {
        let (_, _, manifest) = valid_checkpoint();
        let mut paths = Vec::new();
        leaf_paths(manifest, &mut Vec::new(), &mut paths);
        let mut m = manifest.clone();
        set_path(&mut m, &paths[pick.index(paths.len())], value);
        load_with_manifest(serde_json::to_string(&m).unwrap().as_bytes());
    }

    /// Numbers of the manifest (network sizes, city dimensions, normalisation, ...) set to edge values.
    #[test]
    fn manifest_numbers_at_edges_load_or_are_refused(
        pick in any::<prop::sample::Index>(),
        value in prop_oneof![
            prop::sample::select(vec![0i64, -1, 1, 2, 3, 7, 1 << 20, 1 << 40, i64::MAX, i64::MIN]).prop_map(Value::from),
            prop::sample::select(vec![0.0f64, -0.5, 0.5, 1.0, 1.5, 1e-30, 1e30, -1e30]).prop_map(|f| json!(f)),
        ],
    ) {
        let (_, _, manifest) = valid_checkpoint();
        let mut paths = Vec::new();
        leaf_paths(manifest, &mut Vec::new(), &mut paths);
        let mut numeric: Vec<&Vec<String>> = paths.iter().filter(|p| {
            p.iter().try_fold(manifest, |node, k| match node {
                Value::Array(a) => a.get(k.parse::<usize>().ok()?),
                other => other.get(k.as_str()),
            }).is_some_and(Value::is_number)
        }).collect();
        numeric.sort();
        let mut m = manifest.clone();
        set_path(&mut m, numeric[pick.index(numeric.len())], value);
        load_with_manifest(serde_json::to_string(&m).unwrap().as_bytes());
    }

    #[test]
    fn manifest_bytes_load_or_are_refused(bytes in prop::collection::vec(any::<u8>(), 0..200)) {
        load_with_manifest(&bytes);
    }
}

/// Bodies posted to the real server: every answer is a 2xx or a 4xx with the `{error, field}` body.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn http_server_answers_every_fuzzed_body_without_a_5xx() {
    let server = common::start_server(|_, _| {}).await;
    let client = common::ingest_client();
    let mut runner = proptest::test_runner::TestRunner::default();
    let bodies = prop_oneof![
        action_body().prop_map(|v| ("/v1/action", v.to_string().into_bytes())),
        prop::collection::vec(action_body(), 0..4).prop_map(|s| (
            "/v1/actions",
            json!({ "states": s }).to_string().into_bytes()
        )),
        prop::collection::vec(any::<u8>(), 0..120).prop_map(|b| ("/v1/action", b)),
        json_value().prop_map(|v| (
            "/v1/traffic",
            json!({ "observations": [v] }).to_string().into_bytes()
        )),
    ];
    let mut cases = Vec::new();
    for _ in 0..runner.config().cases {
        cases.push(bodies.new_tree(&mut runner).unwrap().current());
    }
    for (path, body) in cases {
        let resp = client
            .post(format!("{}{path}", server.http))
            .header("content-type", "application/json")
            .body(body.clone())
            .send()
            .await
            .unwrap();
        let status = resp.status();
        let text = resp.text().await.unwrap();
        assert!(
            status.is_success() || status.is_client_error(),
            "{path} {:?} -> {status} {text}",
            String::from_utf8_lossy(&body)
        );
        if status.is_client_error() {
            let v: Value =
                serde_json::from_str(&text).unwrap_or_else(|_| panic!("not JSON: {text}"));
            assert!(v["error"].is_string(), "{text}");
        }
    }
}

/// Found by `manifest_numbers_at_edges_load_or_are_refused`: `network.hidden = 0` made libtorch's weight
/// initialisation panic inside `Policy::load` (and so inside an admin load). Now the manifest is refused.
#[test]
fn regression_zero_or_huge_hidden_width_is_refused_not_a_panic() {
    let (_, _, manifest) = valid_checkpoint();
    for hidden in [0i64, -3, 1 << 40] {
        let mut m = manifest.clone();
        m["network"]["hidden"] = json!(hidden);
        load_with_manifest(m.to_string().as_bytes());
        let dir = tempfile::tempdir().unwrap();
        let (version, _, _) = common::write_random_actor(dir.path(), "m", "v1", 3);
        std::fs::write(version.join(checkpoint::MANIFEST), m.to_string()).unwrap();
        let err = Policy::load(&version, tch::Device::Cpu)
            .err()
            .expect("refused");
        assert!(err.to_string().contains("hidden width"), "{err}");
    }
}
