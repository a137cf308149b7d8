//! The serving request path, piece by piece, on the bundled model (`models/default`, schema v3) with a live
//! traffic value and an hour of live events in every cell: building one state's features (locate, snapshot
//! lookup, the feature tensor, mask; beside a v1 model's), and
//! the builder alone in each feature schema (and v3 over an hour of live events); the
//! actor's batched forward pass at batch 1, 8, 64 and 256; and the whole core path (features + queue +
//! batching thread + inference + decision) for one state and for 64 states in one call; the operator console's
//! map of the whole city (one forward pass over every accessible cell); and the public HTTP
//! router in process for `/v1/action` against `/healthz`.
use std::time::Duration;

use axum::body::Body;
use axum::http::Request;
use chrono::Utc;
use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};
use http_body_util::BodyExt;
use tch::Device;
use tower::ServiceExt;

use cac_serve::city::{Cell, City};
use cac_serve::features::Schema;
use cac_serve::policy::Policy;
use cac_serve::serve::control::map::{policy_map, MapTime};
use cac_serve::serve::serving::core::{ObservationInput, PolicyCore, StateQuery};
use cac_serve::serve::{ServeConfig, Server};

const MODEL: &str = "models/default";
const INGEST_TOKEN: &str = "bench-ingest-token-0123456789";

/// Queries spread over the city's accessible cells, at one time.
fn queries(city: &City, n: usize) -> Vec<StateQuery> {
    let cells: Vec<Cell> = city.accessible_cells().collect();
    (0..n)
        .map(|i| {
            let (lat, lng) = city.cell_center(cells[(i * 7919) % cells.len()]);
            StateQuery::unsampled(lat, lng, Utc::now())
        })
        .collect()
}

/// Live observations for every cell, so features come from the live map as in production.
async fn fill_live_traffic(core: &PolicyCore, city: &City) {
    let now = Utc::now();
    let obs: Vec<ObservationInput> = (0..city.rows as i64)
        .flat_map(|row| (0..city.cols as i64).map(move |col| (row, col)))
        .map(|(row, col)| ObservationInput {
            row,
            col,
            event_time: now,
            values: [Some(3.0), Some(40.0), Some(25.0), Some(6.0)],
        })
        .collect();
    let authorization = format!("Bearer {INGEST_TOKEN}");
    for chunk in obs.chunks(ServeConfig::default().max_observations_per_request) {
        let permit = core
            .authenticate_ingest(Some(&authorization))
            .expect("the bench's token");
        core.ingest(permit, chunk, &[]).await.expect("ingest");
    }
    let want = obs.len();
    for _ in 0..200 {
        if core.traffic().snapshot().live_len() >= want {
            return;
        }
        core.traffic().poke();
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    panic!("the snapshot never picked up the live traffic");
}

/// An hour of live events in every cell (a pickup, a drop-off and a vacant vehicle per cell and slot), written
/// to the store directly (the ingest API's rate limit would only slow the set-up), until the snapshot holds it.
async fn fill_live_events(core: &PolicyCore, city: &City) {
    use cac_serve::live::{EventKind, MAX_WINDOW_SLOTS};
    use cac_serve::serve::store::events::EventRow;
    let now = Utc::now();
    let slot = city.absolute_slot(now);
    let mut rows = Vec::new();
    for (i, c) in city.accessible_cells().enumerate() {
        for back in 1..=MAX_WINDOW_SLOTS {
            let at = city.slot_start(slot - back).timestamp_millis() + i as i64;
            for kind in [EventKind::Pickup, EventKind::Dropoff, EventKind::Vacant] {
                rows.push(EventRow {
                    kind,
                    row: c.row,
                    col: c.col,
                    event_time_ms: at,
                    vehicle_id: format!("v{i}"),
                    slot: slot - back,
                });
            }
        }
    }
    let store = core.traffic().store();
    store
        .insert_events(&rows, now.timestamp_millis())
        .await
        .expect("events");
    for _ in 0..200 {
        if core.traffic().snapshot().events_len() > 0 {
            return;
        }
        core.traffic().poke();
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    panic!("the snapshot never picked up the live events");
}

fn bench(c: &mut Criterion) {
    let rt = tokio::runtime::Runtime::new().unwrap();
    let dir = tempfile::tempdir().unwrap();
    let db = format!("sqlite://{}", dir.path().join("traffic.sqlite").display());
    let mut config = ServeConfig::ephemeral(MODEL, db);
    config.device = "cpu".into();
    config.ingest_token = Some(INGEST_TOKEN.parse().unwrap());
    let handle = rt.block_on(Server::start(config)).expect("server starts");
    let core = handle.core.clone();
    let city = core.active_model().city.clone();
    rt.block_on(fill_live_traffic(&core, &city));
    rt.block_on(fill_live_events(&core, &city));
    let qs = queries(&city, 4096);

    let mut g = c.benchmark_group("serve/features");
    g.throughput(Throughput::Elements(1));
    let mut i = 0;
    g.bench_function("prepare_one_state", |b| {
        b.iter(|| {
            i = (i + 1) % qs.len();
            core.prepare(&qs[i]).unwrap()
        })
    });
    // The builder alone over the live snapshot, per schema: v2 reads 625 cells where v1 reads 25.
    let cells: Vec<Cell> = city.accessible_cells().collect();
    let t = city.time_slot(Utc::now());
    for schema in Schema::ALL {
        let mut out = vec![0f32; schema.len()];
        let mut k = 0;
        g.bench_function(format!("build_{schema:?}_one_state").to_lowercase(), |b| {
            b.iter(|| {
                k = (k + 1) % cells.len();
                let snapshot = core.traffic().snapshot();
                let view = snapshot.view(Utc::now().timestamp_millis());
                schema.build_raw(&city, &view, cells[k], t, &mut out)
            })
        });
    }
    // The bundled model is v3 (its profile planes kept per time, the live planes over the hour of events
    // above): `prepare_one_state` beside the same request path for a v1 model of the same city and store.
    assert_eq!(core.active_model().schema, Schema::V3);
    let v1_dir = tempfile::tempdir().unwrap();
    let v1_model = v1_dir.path().join("m1");
    cac_serve::policy::write_initialised_for(&v1_model, "v1", city.clone(), 1, Schema::V1).unwrap();
    // The same store (the bundled model's profile, the live traffic and events) behind a second server.
    let db3 = format!("sqlite://{}", dir.path().join("traffic.sqlite").display());
    let mut config3 = ServeConfig::ephemeral(v1_model, db3);
    config3.device = "cpu".into();
    config3.ingest_token = Some(INGEST_TOKEN.parse().unwrap());
    let handle3 = rt
        .block_on(Server::start(config3))
        .expect("the v3 server starts");
    let core3 = handle3.core.clone();
    rt.block_on(async {
        while core3.traffic().snapshot().events_len() == 0
            || core3.traffic().snapshot().live_len() == 0
        {
            core3.traffic().poke();
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
    });
    assert_eq!(
        core3.traffic().snapshot().len(),
        core.traffic().snapshot().len()
    );
    let mut i = 0;
    g.bench_function("prepare_one_state_v1_model", |b| {
        b.iter(|| {
            i = (i + 1) % qs.len();
            core3.prepare(&qs[i]).unwrap()
        })
    });
    // v3 built whole for every request (no kept profile planes): what the cache saves.
    let mut out = vec![0f32; Schema::V3.len()];
    let mut k = 0;
    g.bench_function("build_v3_one_state_with_live_events", |b| {
        b.iter(|| {
            k = (k + 1) % cells.len();
            let snapshot = core.traffic().snapshot();
            let now_ms = Utc::now().timestamp_millis();
            let (view, events) = (snapshot.profile_view(now_ms), snapshot.events(now_ms));
            let slot = city.absolute_slot(Utc::now());
            Schema::V3.build_raw_live(&city, &view, &events, slot, cells[k], t, &mut out)
        })
    });
    g.finish();

    tch::set_num_threads(1);
    let policy = Policy::load(std::path::Path::new(MODEL), Device::Cpu).unwrap();
    let (mut raw, mut mask) = (Vec::new(), Vec::new());
    for q in &qs[..256] {
        let p = core.prepare(q).unwrap();
        raw.extend_from_slice(&p.features);
        mask.extend_from_slice(&p.mask);
    }
    let mut g = c.benchmark_group("serve/actor_forward");
    for batch in [1usize, 8, 32, 64, 256] {
        g.throughput(Throughput::Elements(batch as u64));
        g.bench_with_input(BenchmarkId::from_parameter(batch), &batch, |b, &n| {
            b.iter(|| {
                policy.distribution_raw(&raw[..n * policy.schema().len()], Some(&mask[..n * 10]))
            })
        });
    }
    // Serving sees a different batch size almost every pass.
    g.throughput(Throughput::Elements(1));
    let mut n = 0;
    g.bench_function("cycling_batch_1_to_8_per_state", |b| {
        b.iter(|| {
            n = n % 8 + 1;
            policy.distribution_raw(&raw[..n * policy.schema().len()], Some(&mask[..n * 10]))
        })
    });
    g.finish();

    let mut g = c.benchmark_group("serve/core_path");
    g.throughput(Throughput::Elements(1));
    let mut i = 0;
    g.bench_function("decide_one_state", |b| {
        b.iter(|| {
            i = (i + 1) % qs.len();
            rt.block_on(core.decide(&qs[i], "bench")).unwrap()
        })
    });
    // The same request path serving a v1 model of the same city and store (features, host-form forward,
    // masking, draw, decision): what a live (v3) request costs beyond it.
    let mut i = 0;
    g.bench_function("decide_one_state_v1_model", |b| {
        b.iter(|| {
            i = (i + 1) % qs.len();
            rt.block_on(core3.decide(&qs[i], "bench")).unwrap()
        })
    });
    g.throughput(Throughput::Elements(64));
    let mut i = 0;
    g.bench_function("decide_64_states", |b| {
        b.iter(|| {
            i = (i + 64) % (qs.len() - 64);
            rt.block_on(core.decide_many(&qs[i..i + 64], "bench"))
                .unwrap()
        })
    });
    g.finish();

    // The operator console's map of the whole city (2,000 cells of the default model's city, 1,449 of them
    // accessible): features and masks of every accessible cell, one forward pass, the per-cell summary.
    let mut g = c.benchmark_group("serve/console_map");
    g.throughput(Throughput::Elements(city.num_cells() as u64));
    g.bench_function("whole_city_one_pass", |b| {
        let at = MapTime {
            slot: Some(96),
            day: Some(2),
        };
        b.iter(|| rt.block_on(policy_map(&core, at)).unwrap())
    });
    g.finish();

    // The public router in process (no socket): what the HTTP adapter adds around the core path, against the
    // static reply the load script uses as its ceiling.
    let router = cac_serve::serve::server::public_router(core.clone(), 64 * 1024);
    let bodies: Vec<String> = qs
        .iter()
        .map(|q| {
            format!(
                r#"{{"lat":{},"lng":{},"timestamp":{}}}"#,
                q.lat,
                q.lng,
                q.time.timestamp()
            )
        })
        .collect();
    let call = |req: Request<Body>| {
        let resp = rt.block_on(router.clone().oneshot(req)).unwrap();
        assert!(resp.status().is_success(), "{}", resp.status());
        rt.block_on(resp.into_body().collect()).unwrap().to_bytes()
    };
    let mut g = c.benchmark_group("serve/http_router");
    g.throughput(Throughput::Elements(1));
    g.bench_function("healthz", |b| {
        b.iter(|| call(Request::get("/healthz").body(Body::empty()).unwrap()))
    });
    let mut i = 0;
    g.bench_function("action_one_state", |b| {
        b.iter(|| {
            i = (i + 1) % bodies.len();
            let req = Request::post("/v1/action")
                .header("content-type", "application/json")
                .body(Body::from(bodies[i].clone()))
                .unwrap();
            call(req)
        })
    });
    g.finish();
    rt.block_on(handle.shutdown()).unwrap();
}

criterion_group! {
    name = benches;
    config = Criterion::default().sample_size(30).measurement_time(Duration::from_secs(3));
    targets = bench
}
criterion_main!(benches);
