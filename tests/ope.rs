//! `cac-train ope` end to end on the tiny city: a logging checkpoint drives robotaxis in the mixed world, two
//! candidates are estimated from its log by every estimator, and each candidate's truth is measured by
//! driving the same world. The estimators' arithmetic is tested beside the code (`sim/ope/`).
mod common;

use clap::Parser as _;

#[test]
fn candidates_are_estimated_from_a_world_log_and_measured_in_the_same_world() {
    let root = tempfile::tempdir().unwrap();
    let data = cac_serve::sim::testing::tiny_data_set(root.path(), 6, 30, 2, 1);
    let city = cac_serve::city::City::load(&data.join("city.json")).unwrap();
    let models = root.path().join("models");
    for (name, seed) in [("behaviour", 3), ("candidate", 4)] {
        common::write_random_actor_for(&models, name, "v1", seed, city.clone());
    }
    #[derive(clap::Parser)]
    struct Ope {
        #[command(flatten)]
        args: cac_serve::sim::ope::OpeArgs,
    }
    let out = root.path().join("ope");
    let (m, w) = (
        models.display().to_string(),
        root.path().join("synth/world.json"),
    );
    let args = Ope::try_parse_from([
        "ope",
        "--data",
        data.to_str().unwrap(),
        "--world",
        w.to_str().unwrap(),
        "--split",
        "test",
        "--behaviour",
        &format!("{m}/behaviour"),
        "--candidate",
        &format!("{m}/candidate"),
        "heuristic",
        "--share",
        "0.5",
        "--logs",
        "2",
        "--truth-seeds",
        "1",
        "--rollouts",
        "2",
        "--bootstrap",
        "20",
        "--out",
        out.to_str().unwrap(),
    ])
    .unwrap();
    cac_serve::sim::ope::run(args.args).unwrap();
    let doc: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("ope.json")).unwrap()).unwrap();
    assert_eq!(
        doc["truth"].as_array().unwrap().len(),
        3,
        "behaviour and two candidates"
    );
    let rows = doc["rows"].as_array().unwrap();
    let estimated: Vec<&serde_json::Value> =
        rows.iter().filter(|r| r["estimates"].is_object()).collect();
    assert_eq!(estimated.len(), 2 * 2, "two candidates on each of two logs");
    for r in estimated {
        let by = r["estimates"]["by"].as_array().unwrap();
        let names: Vec<&str> = by.iter().map(|e| e[0].as_str().unwrap()).collect();
        assert_eq!(names, ["IS", "WIS", "PDIS", "WPDIS", "DM", "DR", "WDR"]);
        for e in by {
            let i = &e[1];
            // A finite estimate and an ordered interval (the bootstrap's quantiles).
            let (x, lo, hi) = (
                i["estimate"].as_f64(),
                i["low"].as_f64(),
                i["high"].as_f64(),
            );
            assert!(x.is_some_and(f64::is_finite), "{r}");
            assert!(lo.unwrap() <= hi.unwrap(), "{r}");
        }
    }
}
