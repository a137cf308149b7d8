//! The snapshot's hot refresh path against a real store: the profile-version check and the read of the live
//! rows written since a moment (here, all 2,000 of them: the periodic full reload, the largest read). SQLite in
//! a temporary file always; PostgreSQL too when `CAC_TEST_POSTGRES_URL` names one.
use criterion::{criterion_group, criterion_main, Criterion};

use cac_serve::serve::store::{LiveRow, Store};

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

fn bench_store(c: &mut Criterion, name: &str, url: &str, rt: &tokio::runtime::Runtime) {
    let store = rt.block_on(async {
        let store = Store::connect(url).await.unwrap();
        store.upsert_live(&rows()).await.unwrap();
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
    g.finish();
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
