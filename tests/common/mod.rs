//! Shared fixtures for the integration tests: a tiny city and a freshly initialised checkpoint.
#![allow(dead_code)]
pub mod browser;
pub mod proxy;

use std::path::{Path, PathBuf};

use cac_serve::checkpoint::PolicyHead;
use cac_serve::city::{BBox, City, FareRule, Poi, PoiKind};
use cac_serve::features::Normalization;
use cac_serve::nn::{NetConfig, PolicyNet};
use cac_serve::policy::{named, write_checkpoint, NewVersion, ACTOR_PATH};
use tch::{nn, Device};

/// 6 x 8 cells of about 1 km near Shenzhen; cell 9 (row 1, col 1) is inaccessible.
pub fn tiny_city() -> City {
    City::new(
        "tiny",
        BBox {
            min_lat: 22.5,
            min_lng: 114.0,
            max_lat: 22.5 + 6.0 * 0.009,
            max_lng: 114.0 + 8.0 * 0.0097,
        },
        1000.0,
        6,
        8,
        "Asia/Shanghai",
        vec![
            Poi {
                name: "Airport".into(),
                kind: PoiKind::Airport,
                lat: 22.505,
                lng: 114.005,
            },
            Poi {
                name: "Mall".into(),
                kind: PoiKind::ShoppingMall,
                lat: 22.54,
                lng: 114.06,
            },
        ],
        FareRule::shenzhen(),
        vec![9],
    )
    .unwrap()
}

/// What a test checkpoint says about itself (the rest is fixed: identity normalisation, no data set).
pub struct TestVersion<'a> {
    pub name: &'a str,
    pub version: &'a str,
    pub algorithm: &'a str,
    pub policy_head: PolicyHead,
    pub network: NetConfig,
    pub city: City,
}

/// Writes the networks in `vs` as a checkpoint version under the model folder `model_dir`; returns its folder.
pub fn write_test_checkpoint(model_dir: &Path, v: TestVersion, vs: &nn::VarStore) -> PathBuf {
    write_checkpoint(
        model_dir,
        NewVersion {
            name: v.name,
            version: v.version,
            algorithm: v.algorithm,
            policy_head: v.policy_head,
            normalization: Normalization::identity(v.network.features),
            network: v.network,
            city: v.city,
            training: serde_json::json!({ "note": "random initialisation for tests" }),
            dataset_hash: None,
            evaluation: None,
        },
        &named(vs),
        &[],
    )
    .unwrap()
}

/// Held while libtorch's generator is seeded and used ([`seeded`]).
static TORCH_SEED: std::sync::Mutex<()> = std::sync::Mutex::new(());

/// Runs `init` (random initialisations) right after seeding libtorch's generator with `seed`, with no other
/// test's seeding or initialisation in between. libtorch has one generator per process: a test initialising
/// beside another would draw from between its seed and its initialisation, and that test's actor would not be
/// the one its seed names (one that needs its favourite move then sees another).
pub fn seeded<T>(seed: i64, init: impl FnOnce() -> T) -> T {
    let _held = TORCH_SEED.lock().unwrap_or_else(|e| e.into_inner());
    tch::manual_seed(seed);
    init()
}

/// Writes a randomly initialised actor as `<dir>/<name>/<version>`; returns the folder, store and network.
pub fn write_random_actor(
    dir: &Path,
    name: &str,
    version: &str,
    seed: i64,
) -> (PathBuf, nn::VarStore, PolicyNet) {
    write_random_actor_for(dir, name, version, seed, tiny_city())
}

/// [`write_random_actor`] for another city.
pub fn write_random_actor_for(
    dir: &Path,
    name: &str,
    version: &str,
    seed: i64,
    city: City,
) -> (PathBuf, nn::VarStore, PolicyNet) {
    let config = NetConfig::default();
    let (vs, net) = seeded(seed, || {
        let vs = nn::VarStore::new(Device::Cpu);
        let net = PolicyNet::new(&(vs.root() / ACTOR_PATH), &config);
        (vs, net)
    });
    let path = write_test_checkpoint(
        &dir.join(name),
        TestVersion {
            name,
            version,
            algorithm: "init",
            policy_head: PolicyHead::Softmax,
            network: config,
            city,
        },
        &vs,
    );
    (path, vs, net)
}

pub const ADMIN_TOKEN: &str = "test-admin-token-0123456789";
pub const INGEST_TOKEN: &str = "test-ingest-token-0123456789";

/// A gRPC request carrying the test ingest token.
pub fn with_ingest_token<T>(message: T) -> tonic::Request<T> {
    let mut r = tonic::Request::new(message);
    let value = format!("Bearer {INGEST_TOKEN}").parse().unwrap();
    r.metadata_mut().insert("authorization", value);
    r
}

/// An HTTP client that presents the test ingest token on every request.
pub fn ingest_client() -> reqwest::Client {
    let mut headers = reqwest::header::HeaderMap::new();
    let value = format!("Bearer {INGEST_TOKEN}").parse().unwrap();
    headers.insert(reqwest::header::AUTHORIZATION, value);
    reqwest::Client::builder()
        .default_headers(headers)
        .build()
        .unwrap()
}

/// A server on ephemeral loopback ports over a fresh SQLite file, serving `<dir>/models/m/v1`.
pub struct TestServer {
    pub handle: Option<cac_serve::serve::ServerHandle>,
    pub dir: tempfile::TempDir,
    pub http: String,
    pub grpc: String,
    pub admin: Option<String>,
    pub db_url: String,
}

impl TestServer {
    pub fn handle(&self) -> &cac_serve::serve::ServerHandle {
        self.handle.as_ref().unwrap()
    }
    pub fn core(&self) -> &std::sync::Arc<cac_serve::serve::serving::core::PolicyCore> {
        &self.handle().core
    }
    pub fn models(&self) -> PathBuf {
        self.dir.path().join("models")
    }
    pub async fn shutdown(&mut self) {
        self.handle.take().unwrap().shutdown().await.unwrap();
    }
}

/// Starts a test server; `tweak` adjusts the configuration first (the model and data already exist then).
pub async fn start_server(
    tweak: impl FnOnce(&Path, &mut cac_serve::serve::ServeConfig),
) -> TestServer {
    let dir = tempfile::tempdir().unwrap();
    let models = dir.path().join("models");
    write_random_actor(&models, "m", "v1", 11);
    let db_url = format!("sqlite://{}", dir.path().join("traffic.sqlite").display());
    let mut config = cac_serve::serve::ServeConfig::ephemeral(models.join("m"), db_url.clone());
    config.model_dir = models;
    config.admin_token = Some(ADMIN_TOKEN.parse().unwrap());
    config.ingest_token = Some(INGEST_TOKEN.parse().unwrap());
    config.refresh_interval_ms = 50;
    config.device = "cpu".into();
    config.shutdown_grace_secs = 5;
    tweak(dir.path(), &mut config);
    let db_url = config.store_url();
    let handle = cac_serve::serve::Server::start(config).await.unwrap();
    TestServer {
        http: format!("http://{}", handle.http_addr),
        grpc: format!("http://{}", handle.grpc_addr),
        admin: handle.admin_addr.map(|a| format!("http://{a}")),
        handle: Some(handle),
        dir,
        db_url,
    }
}

/// Imports the prepared data set `data`'s train profile into `s`'s store (what `cac-server import` does).
pub async fn import_profile(s: &TestServer, data: &Path) {
    let store = cac_serve::serve::store::Store::connect(&s.db_url)
        .await
        .unwrap();
    cac_serve::serve::store::import::import_profile(&store, data)
        .await
        .unwrap();
}

/// (lat, lng) of the centre of cell (row, col) of [`tiny_city`].
pub fn center(row: u32, col: u32) -> (f64, f64) {
    tiny_city().cell_center(cac_serve::city::Cell { row, col })
}

/// Writes a prepared data set folder (`city.json`, the train days' `traffic-train.safetensors`, which is what
/// `cac-server import` reads) for [`tiny_city`]: Monday
/// (day 0) slots 90..=100 observed except every 5th state, with values that differ per state.
pub fn write_dataset(dir: &Path) -> PathBuf {
    let city = tiny_city();
    std::fs::create_dir_all(dir).unwrap();
    std::fs::write(dir.join("city.json"), city.to_json()).unwrap();
    let cells = city.num_cells() as usize;
    let states = cells * 2016;
    let mut traffic = vec![0f32; states * 4];
    let mut observed = vec![0u8; states];
    for slot in 90..=100usize {
        for cell in 0..cells {
            let i = slot * cells + cell;
            if i % 5 == 0 {
                continue;
            }
            observed[i] = 1;
            for ch in 0..4 {
                traffic[i * 4 + ch] = ((i * 7 + ch * 13) % 50) as f32 * 0.5 + ch as f32;
            }
        }
    }
    let t = tch::Tensor::from_slice(&traffic).reshape([states as i64, 4]);
    let o = tch::Tensor::from_slice(&observed).reshape([states as i64]);
    tch::Tensor::write_safetensors(
        &[("traffic", t), ("observed", o)],
        dir.join(cac_serve::dataset::traffic_file(
            cac_serve::dataset::Split::Train,
        )),
    )
    .unwrap();
    dir.to_path_buf()
}

/// Retries `f` every 20 ms for up to 5 s until it returns Some.
pub async fn eventually<T, F, Fut>(mut f: F) -> T
where
    F: FnMut() -> Fut,
    Fut: std::future::Future<Output = Option<T>>,
{
    for _ in 0..250 {
        if let Some(v) = f().await {
            return v;
        }
        tokio::time::sleep(std::time::Duration::from_millis(20)).await;
    }
    panic!("condition not reached within 5 s");
}

/// One answer of [`post_actions_until`]: when it was sent and received (microseconds since the caller's
/// start) and its JSON body.
pub struct Answered {
    pub sent_us: u64,
    pub received_us: u64,
    pub body: serde_json::Value,
}

/// A client posting states of [`tiny_city`] to `POST /v1/action` until `stop` is set and at least `min`
/// have been answered; every answer must be a 200.
pub async fn post_actions_until(
    http: &str,
    worker: u32,
    stop: std::sync::Arc<std::sync::atomic::AtomicBool>,
    min: usize,
    started: std::time::Instant,
) -> Vec<Answered> {
    let client = reqwest::Client::new();
    let url = format!("{http}/v1/action");
    let now_us = || started.elapsed().as_micros() as u64;
    let mut out = Vec::new();
    let mut i = 0u32;
    while !stop.load(std::sync::atomic::Ordering::Relaxed) || out.len() < min {
        let (lat, lng) = center((i + worker) % 6, (i * 3) % 8);
        let sent_us = now_us();
        let resp = client
            .post(&url)
            .json(&serde_json::json!({ "lat": lat, "lng": lng, "timestamp": 1_467_590_400 }))
            .send()
            .await
            .unwrap();
        assert_eq!(resp.status(), 200, "no request fails during a swap");
        let body = resp.json().await.unwrap();
        out.push(Answered {
            sent_us,
            received_us: now_us(),
            body,
        });
        i += 1;
    }
    out
}

/// Copies the folder `from` to `to` (created), files and sub-folders.
pub fn copy_tree(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        let target = to.join(e.file_name());
        if e.file_type().unwrap().is_dir() {
            copy_tree(&e.path(), &target);
        } else {
            std::fs::copy(e.path(), &target).unwrap();
        }
    }
}

/// `GET url`'s JSON reply (any status).
pub async fn get_json(url: &str) -> serde_json::Value {
    reqwest::get(url).await.unwrap().json().await.unwrap()
}

/// `GET path` on the admin listener with the test admin token: the status and the JSON reply (null if none).
pub async fn admin_get(s: &TestServer, path: &str) -> (u16, serde_json::Value) {
    let resp = reqwest::Client::new()
        .get(format!("{}{path}", s.admin.as_ref().unwrap()))
        .bearer_auth(ADMIN_TOKEN)
        .send()
        .await
        .unwrap();
    let status = resp.status().as_u16();
    (status, resp.json().await.unwrap_or(serde_json::Value::Null))
}

/// `POST path` with `body` on the admin listener with the test admin token: the status (the body is dropped).
pub async fn admin_post(s: &TestServer, path: &str, body: &serde_json::Value) -> u16 {
    let resp = reqwest::Client::new()
        .post(format!("{}{path}", s.admin.as_ref().unwrap()))
        .bearer_auth(ADMIN_TOKEN)
        .json(body)
        .send()
        .await
        .unwrap();
    resp.status().as_u16()
}

/// The JSON reply to `body` posted to `url` (any status).
pub async fn post_json(url: &str, body: &serde_json::Value) -> serde_json::Value {
    reqwest::Client::new()
        .post(url)
        .json(body)
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap()
}

/// Connects to the throw-away PostgreSQL at `url` (migrating it) and empties `tables` (comma-separated).
pub async fn truncate_postgres(url: &str, tables: &str) {
    let store = cac_serve::serve::store::Store::connect(url)
        .await
        .expect("connect to CAC_TEST_POSTGRES_URL");
    let cac_serve::serve::store::Store::Postgres(pool) = &store else {
        panic!("{url} is not a PostgreSQL store")
    };
    sqlx::query(&format!("TRUNCATE {tables}"))
        .execute(pool)
        .await
        .unwrap();
    store.close().await;
}

/// The sum of the Prometheus samples of `http`'s `/metrics` whose lines start with `prefix` (a metric name,
/// or a name with the start of its labels); 0 when there are none.
pub async fn metric_sum(http: &str, prefix: &str) -> f64 {
    let text = reqwest::get(format!("{http}/metrics"))
        .await
        .unwrap()
        .text()
        .await
        .unwrap();
    text.lines()
        .filter(|l| l.starts_with(prefix))
        .filter_map(|l| l.rsplit(' ').next()?.parse::<f64>().ok())
        .sum()
}

/// `cac-server decisions export` of everything in `url` to `decisions` (JSON lines, or CSV by its
/// extension), with the joined outcomes to `outcomes` when given.
pub async fn export_log(url: &str, decisions: &Path, outcomes: Option<&Path>) {
    use clap::Parser as _;
    let mut argv = vec![
        "cac-server",
        "decisions",
        "export",
        "--database-url",
        url,
        "--since",
        "1970-01-01T00:00:00Z",
        "--out",
        decisions.to_str().unwrap(),
    ];
    if let Some(o) = outcomes {
        argv.extend(["--outcomes", o.to_str().unwrap()]);
    }
    cac_serve::serve::cli::run(cac_serve::serve::cli::Cli::try_parse_from(argv).unwrap())
        .await
        .unwrap();
}
