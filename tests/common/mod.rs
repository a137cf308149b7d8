//! Shared fixtures for the integration tests: a tiny city and a freshly initialised checkpoint.
#![allow(dead_code)]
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

/// Writes a randomly initialised actor as `<dir>/<name>/<version>`; returns the folder, store and network.
pub fn write_random_actor(
    dir: &Path,
    name: &str,
    version: &str,
    seed: i64,
) -> (PathBuf, nn::VarStore, PolicyNet) {
    tch::manual_seed(seed);
    let vs = nn::VarStore::new(Device::Cpu);
    let config = NetConfig::default();
    let net = PolicyNet::new(&(vs.root() / ACTOR_PATH), &config);
    let path = write_checkpoint(
        &dir.join(name),
        NewVersion {
            name,
            version,
            algorithm: "init",
            policy_head: PolicyHead::Softmax,
            network: config,
            normalization: Normalization::identity(),
            city: tiny_city(),
            training: serde_json::json!({ "note": "random initialisation for tests" }),
            dataset_hash: None,
            evaluation: None,
        },
        &named(&vs),
        &[],
    )
    .unwrap();
    (path, vs, net)
}
