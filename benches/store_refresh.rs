//! The snapshot's hot refresh path against a real store: the profile-version check and the read of the live
//! rows written since a moment (here, all 2,000 of them: the periodic full reload, the largest read); the read
//! of an hour of live events (10,800: a pickup, a drop-off and a vacancy per slot in 300 cells, what
//! `scripts/load/live-cost.sh` posts) and their merge into the snapshot's events, which a refresh does for the
//! events of its overlap; and the
//! decision log's append of one flush (1,400 rows: 100 ms at 14k decisions/s) through the log writer's
//! [`Appender`] and through the pool's multi-row INSERT side by side. SQLite in a temporary file always;
//! PostgreSQL too when `CAC_TEST_POSTGRES_URL` names one.
use criterion::{criterion_group, criterion_main, BatchSize, Criterion, Throughput};

use cac_serve::live::EventKind;
use cac_serve::serve::features::events::LiveEvents;
use cac_serve::serve::store::decisions::{Appender, DecisionRow};
use cac_serve::serve::store::events::EventRow;
use cac_serve::serve::store::{LiveRow, Store};

const FLUSH_ROWS: usize = 1_400;

fn decision(i: usize) -> DecisionRow {
    DecisionRow {
        decided_at_ms: 1_700_000_000_000 + i as i64,
        request_id: format!("{i:032x}"),
        state_index: 0,
        vehicle_id: Some(format!("taxi-{}", i % 500)),
        cell: (i % 2_000) as u32,
        slot: 96,
        day: 2,
        feature_source: "live".into(),
        features_missing: 0,
        features_stale: 0,
        model_name: "default".into(),
        model_version: "v1".into(),
        probs: [0.1, 0.2, 0.0, 0.05, 0.05, 0.1, 0.1, 0.1, 0.2, 0.1],
        action: 1,
        sampled: true,
        propensity: 0.2,
        shadow: None,
    }
}

fn bench_decisions(c: &mut Criterion, name: &str, store: &Store, rt: &tokio::runtime::Runtime) {
    let rows: Vec<DecisionRow> = (0..FLUSH_ROWS).map(decision).collect();
    let mut appender = Appender::open(store, rt.handle().clone()).unwrap();
    // Each append goes into an emptied table (the delete is not timed): both ways write the same pages.
    let empty = || rt.block_on(store.expire_decisions(i64::MAX)).unwrap();
    let mut g = c.benchmark_group(format!("decision_log/{name}"));
    g.throughput(Throughput::Elements(FLUSH_ROWS as u64));
    g.bench_function("append_1400_rows/log_writer", |b| {
        b.iter_batched(
            empty,
            |_| appender.append(&rows).unwrap(),
            BatchSize::PerIteration,
        )
    });
    g.bench_function("append_1400_rows/pool", |b| {
        b.iter_batched(
            empty,
            |_| rt.block_on(store.append_decisions(&rows)).unwrap(),
            BatchSize::PerIteration,
        )
    });
    g.finish();
}

const ROWS: u32 = 2_000;

fn rows() -> Vec<LiveRow> {
    (0..ROWS)
        .map(|i| LiveRow {
            row: i / 50,
            col: i % 50,
            slot: 100,
            day: 2,
            event_time_ms: 1_700_000_000_000 + i as i64,
            values: [Some(1.0 + i as f32), None, Some(30.0), Some(2.5)],
        })
        .collect()
}

/// An hour of events in 300 cells (12 slots x 3 kinds), as `scripts/load/live-cost.sh` posts them.
fn events() -> Vec<EventRow> {
    let mut out = Vec::new();
    for back in 0..12i64 {
        for i in 0..300u32 {
            for (k, kind) in EventKind::ALL.into_iter().enumerate() {
                out.push(EventRow {
                    kind,
                    row: i / 50,
                    col: i % 50,
                    event_time_ms: 1_700_000_000_000 - back * 300_000,
                    vehicle_id: format!("{}{i}", ["p", "d", "v"][k]),
                    slot: 5_000_000 - back,
                });
            }
        }
    }
    out
}

fn bench_store(c: &mut Criterion, name: &str, url: &str, rt: &tokio::runtime::Runtime) {
    let store = rt.block_on(async {
        let store = Store::connect(url).await.unwrap();
        store.upsert_live(&rows()).await.unwrap();
        store
            .insert_events(&events(), 1_700_000_000_000)
            .await
            .unwrap();
        store
    });
    let mut g = c.benchmark_group(format!("store_refresh/{name}"));
    g.bench_function("profile_version", |b| {
        b.iter(|| rt.block_on(store.profile_version()).unwrap())
    });
    g.bench_function("live_rows_2000", |b| {
        b.iter(|| {
            let live = rt
                .block_on(store.load_live_received_since(i64::MIN))
                .unwrap();
            assert!(live.len() >= ROWS as usize);
            live
        })
    });
    g.throughput(Throughput::Elements(10_800));
    g.bench_function("events_10800_read", |b| {
        b.iter(|| {
            let rows = rt
                .block_on(store.load_events_received_since(i64::MIN))
                .unwrap();
            assert!(rows.len() >= 10_800);
            rows
        })
    });
    let rows = rt
        .block_on(store.load_events_received_since(i64::MIN))
        .unwrap();
    let mut merged = LiveEvents::default();
    merged.merge(&rows, 60_000);
    g.bench_function("events_10800_merge_again", |b| {
        b.iter(|| {
            let mut e = merged.clone();
            e.merge(&rows, 60_000);
            e
        })
    });
    g.finish();
    bench_decisions(c, name, &store, rt);
    rt.block_on(store.close());
}

fn bench(c: &mut Criterion) {
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(1)
        .enable_all()
        .build()
        .unwrap();
    let dir = tempfile::tempdir().unwrap();
    let sqlite = format!("sqlite://{}", dir.path().join("bench.sqlite").display());
    bench_store(c, "sqlite", &sqlite, &rt);
    if let Ok(url) = std::env::var("CAC_TEST_POSTGRES_URL") {
        bench_store(c, "postgres", &url, &rt);
    }
}

criterion_group! {
    name = benches;
    config = Criterion::default().sample_size(30).measurement_time(std::time::Duration::from_secs(3));
    targets = bench
}
criterion_main!(benches);
