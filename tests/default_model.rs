//! The bundled model (`models/default`) is a trained CAC checkpoint that loads, carries its evaluation and
//! its training profile, and gives a valid distribution for a state of its city.
use cac_serve::city::{Cell, TimeSlot};
use cac_serve::features::{Schema, Traffic, TrafficLookup};
use cac_serve::policy::Policy;

struct NoTraffic;
impl TrafficLookup for NoTraffic {
    fn traffic(&self, _: Cell, _: TimeSlot) -> Option<Traffic> {
        None
    }
}

#[test]
fn bundled_default_model_is_a_trained_cac_actor() {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("models/default");
    let policy = Policy::load(&dir, tch::Device::Cpu).expect("models/default loads");
    let m = &policy.manifest;
    assert_eq!(m.algorithm, "cac");
    assert_eq!(
        m.files.keys().collect::<Vec<_>>(),
        [
            cac_serve::checkpoint::ACTOR_FILE,
            cac_serve::checkpoint::PROFILE_FILE,
            cac_serve::checkpoint::REPORT_FILE
        ],
        "the bundled model is serving-only: the actor, its training profile and its report"
    );
    let eval = m
        .evaluation
        .as_ref()
        .expect("the bundled model records its evaluation");
    // The DataEnv's rows travel with it (the paper's table), but they do not decide: the published model was
    // chosen in the mixed world and trained for hails, which the DataEnv lacks.
    assert!(
        eval["policy"]["metrics"]["mean"]["avg_seek_minutes"]
            .as_f64()
            .unwrap()
            > 0.0
    );
    assert!(
        eval["humans"]["metrics"]["mean"]["avg_seek_minutes"]
            .as_f64()
            .unwrap()
            > 0.0
    );
    // The measure that counts, with the product's hail rule: the mixed world's rows of the model and of
    // the reference policies at each robotaxi share.
    let mixed = &eval["mixed"];
    assert_eq!(mixed["hail"], true, "{mixed}");
    let rows = mixed["rows"].as_array().unwrap();
    for name in [
        eval["policy"]["name"].as_str().unwrap(),
        "Heuristic",
        "Planner",
    ] {
        let shares: Vec<f64> = rows
            .iter()
            .filter(|r| r["name"] == name)
            .map(|r| r["robotaxi_share"].as_f64().unwrap())
            .collect();
        assert_eq!(shares, [0.01, 0.1, 0.5], "{name}");
    }
    assert!(rows.iter().all(|r| r["ratio"].as_f64().unwrap() > 0.0));
    // Its robotaxis find passengers faster than the humans beside them at a 10 % share.
    let model_at_10 = rows
        .iter()
        .find(|r| r["name"] == eval["policy"]["name"] && r["robotaxi_share"] == 0.1)
        .unwrap();
    assert!(
        model_at_10["ratio"].as_f64().unwrap() < 1.0,
        "{model_at_10}"
    );
    assert!(m.training["step"].as_u64().unwrap() > 0 && m.dataset_hash.is_some());
    let (lat, lng) = (22.60, 114.05);
    let cell = m.city.cell_at(lat, lng).unwrap();
    // The bundled model's own schema (v3 since 2026-12-22: its live windows unknown here, as on a server whose
    // feed has not begun).
    let schema = policy.schema();
    assert_eq!(schema, Schema::V3);
    let mut f = vec![0f32; schema.len()];
    schema.build_raw(
        &m.city,
        &NoTraffic,
        cell,
        TimeSlot { slot: 102, day: 0 },
        &mut f,
    );
    let p = policy.distribution_raw(&f, None);
    assert_eq!(p.len(), 10);
    // The README's first request (Monday 08:30, slot 102) finds its neighbourhood in the bundled profile.
    let version = cac_serve::checkpoint::resolve(&dir).unwrap();
    let (_, profile) = cac_serve::checkpoint::read_profile(&version)
        .unwrap()
        .unwrap();
    let gaps = schema.build_raw(
        &m.city,
        &profile,
        cell,
        TimeSlot { slot: 102, day: 0 },
        &mut f,
    );
    assert!(gaps.missing < 25, "{} of 25 cells missing", gaps.missing);
    assert!(
        (p.iter().sum::<f32>() - 1.0).abs() < 1e-5 && p.iter().all(|v| v.is_finite() && *v >= 0.0)
    );
}
