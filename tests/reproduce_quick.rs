//! The quick reproduction, in process: tiny synth -> prepare -> fit BC, CQL, SAC, CAC and a few iterations of
//! GAIL, cGAIL, TrajGAIL -> eval -> Table I, then export of the CAC checkpoint with its evaluation, which a
//! server loads; the report page opens in a real browser (tests/common/browser.rs).
mod common;

use cac_serve::checkpoint;
use cac_serve::policy::Policy;
use cac_serve::prepare::{prepare, PrepareArgs};
use cac_serve::rl::config::{Algo, HyperArgs};
use cac_serve::rl::fit::{run as fit, FitArgs};
use cac_serve::rl::sweep::{run as sweep, SweepArgs};
use cac_serve::sim::eval::{row_for, run as eval, EvalArgs, EvalSplit};
use cac_serve::synth::{generate, SynthArgs};

#[test]
fn synth_prepare_fit_eval_export() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path();
    generate(&SynthArgs {
        preset: "tiny".into(),
        world: None,
        seed: 2,
        out: root.join("synth"),
        drivers: Some(30),
        days: Some(3),
        sample_secs: 30,
        defect_rate: 0.01,
        passengers_per_driver_day: 24.0,
    })
    .unwrap();
    prepare(&PrepareArgs {
        gps: Some(root.join("synth/gps.csv.gz")),
        city: Some(root.join("synth/city.json")),
        out: root.join("data"),
        alpha: 0.8,
        validation_days: Some(1),
        test_days: Some(1),
        max_speed_kmh: 150.0,
        max_gap_min: 10.0,
        log: Default::default(),
    })
    .unwrap();
    // Offline learners take gradient steps; the imitation learners take iterations of rollouts and PPO.
    let offline = HyperArgs {
        steps: Some(60),
        save_every: Some(0),
        log_every: Some(20),
        threads: Some(1),
        ..Default::default()
    };
    let imitation = HyperArgs {
        steps: Some(1),
        save_every: Some(0),
        log_every: Some(1),
        rollout_episodes: Some(8),
        ppo_epochs: Some(1),
        experts: Some(10),
        threads: Some(1),
        ..Default::default()
    };
    let runs = [
        // Each learner plots only the scalars it has (BC has no critic).
        (Algo::Bc, &offline, "actor_loss"),
        (Algo::Cql, &offline, "critic_loss"),
        (Algo::Sac, &offline, "critic_loss"),
        (Algo::Cac, &offline, "critic_loss"),
        (Algo::Gail, &imitation, "disc_loss"),
        (Algo::Cgail, &imitation, "disc_loss"),
        (Algo::Trajgail, &imitation, "disc_loss"),
    ];
    let mut models = Vec::new();
    for (algo, hyper, curve) in runs {
        let out = root.join("models").join(algo.name());
        fit(FitArgs {
            data: root.join("data"),
            algo,
            seed: 2,
            out: out.clone(),
            name: None,
            resume: false,
            config: None,
            device: "cpu".into(),
            no_progress: true,
            hyper: hyper.clone(),
        })
        .unwrap();
        assert!(out.join("training.csv").is_file());
        assert!(out.join(format!("training-{curve}.png")).is_file());
        models.push(out);
    }
    // Selection in the world that counts: the CAC and SAC checkpoints' mixed-world ratios on validation.
    let ds = cac_serve::dataset::Dataset::load(&root.join("data")).unwrap();
    let ratios = cac_serve::sim::fleet::mixed_ratios(
        &ds,
        &root.join("synth/world.json"),
        cac_serve::dataset::Split::Validation,
        &models[2..4],
        0.5,
        1,
    )
    .unwrap();
    assert!(
        ratios.iter().all(|r| r.is_finite() && *r > 0.0),
        "{ratios:?}"
    );
    // The sweep over two training seeds: each seed's checkpoints apart, a checkpoint's score their mean.
    let sweep_out = root.join("sweep");
    sweep(SweepArgs {
        data: root.join("data"),
        out: sweep_out.clone(),
        candidates: vec!["cac-t=--algo cac --threads 1 --log-every 20".into()],
        common: String::new(),
        steps: 40,
        save_every: 20,
        seeds: vec![1, 2],
        eval_seeds: 1,
        episodes: 50,
        world: Some(root.join("synth/world.json")),
        share: vec![0.5],
        stable_within: 0.05,
    })
    .unwrap();
    for seed in [1, 2] {
        let dir = sweep_out.join(format!("models/cac-t/seed-{seed}"));
        assert!(dir.join("step-00000040").is_dir(), "{}", dir.display());
    }
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(sweep_out.join("sweep.json")).unwrap())
            .unwrap();
    assert_eq!(json["seeds"], serde_json::json!([1, 2]));
    let scored = json["scored"].as_array().unwrap();
    assert_eq!(scored.len(), 2, "steps 20 and 40, each over both seeds");
    for point in scored {
        let per_seed: Vec<f64> = point["seed_ratios"]
            .as_array()
            .unwrap()
            .iter()
            .map(|r| r[0].as_f64().unwrap())
            .collect();
        assert_eq!(per_seed.len(), 2);
        let mean = point["mixed_ratios"][0].as_f64().unwrap();
        assert!((mean - (per_seed[0] + per_seed[1]) / 2.0).abs() < 1e-12);
    }
    assert!(sweep_out.join("chosen/cac.args").is_file());
    let report = root.join("report");
    eval(EvalArgs {
        data: root.join("data"),
        model: models.clone(),
        split: EvalSplit::Test,
        seeds: 2,
        episodes: 200,
        out: report.clone(),
        world: Some(root.join("synth/world.json")),
        fleet: vec![1, 10, 50],
        human_share: None,
        no_hail: false,
        planner_demand_scale: cac_serve::sim::chance::DEFAULT_DEMAND_SCALE,
        planner_pickup_model: Default::default(),
        fleet_aware: false,
        no_live: false,
    })
    .unwrap();
    let table = std::fs::read_to_string(report.join("table1.md")).unwrap();
    for name in [
        "Humans (GPS clock)",
        "Humans (step clock)",
        "Random",
        "Heuristic",
        "Planner",
        "Oracle",
        "BC",
        "CQL",
        "SAC",
        "CAC",
        "GAIL",
        "cGAIL",
        "TrajGAIL",
    ] {
        assert!(
            table.contains(&format!("| {name} |")),
            "{name} missing from\n{table}"
        );
    }
    let fleet = std::fs::read_to_string(report.join("fleet.md")).unwrap();
    assert_eq!(
        fleet.lines().count(),
        2 + 10 * 3,
        "the heuristic, the fleet heuristic, the planner and 7 learners x 3 fleet sizes\n{fleet}"
    );
    let mixed = std::fs::read_to_string(report.join("mixed.md")).unwrap();
    assert_eq!(
        mixed.lines().count(),
        2 + 10 * 3,
        "the heuristic, the fleet heuristic, the planner and 7 learners x 3 robotaxi shares\n{mixed}"
    );
    for png in [
        "fleet.png",
        "fig4-log-seek-time.png",
        "fig4-fare.png",
        "fig4-joint-cac.png",
        "fig5-trajectories.png",
    ] {
        assert!(
            std::fs::metadata(report.join(png)).unwrap().len() > 1000,
            "{png}"
        );
    }
    the_report_page_reads_in_a_browser(&report.join(cac_serve::sim::page::PAGE_FILE));
    let evaluation = row_for(&report.join("table1.json"), &models[3]).unwrap();
    let data = root.join("data");
    let table = cac_serve::dataset::profile_table_for(&data, &models[3]).unwrap();
    let page = report.join(cac_serve::sim::page::PAGE_FILE);
    let bundle = checkpoint::Bundle {
        profile_table: Some(&table),
        report: Some(&page),
    };
    let exported = checkpoint::export_serving(
        &models[3],
        &root.join("default"),
        "v1",
        Some(evaluation),
        bundle,
    )
    .unwrap();
    let policy = Policy::load(&exported, tch::Device::Cpu).unwrap();
    assert_eq!(policy.manifest.algorithm, "cac");
    assert_eq!(
        policy.manifest.files.keys().collect::<Vec<_>>(),
        [
            checkpoint::ACTOR_FILE,
            checkpoint::PROFILE_FILE,
            checkpoint::REPORT_FILE
        ],
        "a serving export carries the actor, its training profile and its report, no critics"
    );
    assert_eq!(
        checkpoint::read_bundled(&exported, checkpoint::REPORT_FILE).unwrap(),
        Some(std::fs::read(&page).unwrap())
    );
    let (_, bundled) = checkpoint::read_profile(&exported).unwrap().unwrap();
    let trained_on = cac_serve::dataset::Dataset::load(&data).unwrap();
    assert_eq!(
        bundled,
        trained_on.tables(cac_serve::dataset::Split::Train).traffic,
        "the bundled profile is the train days' traffic table"
    );
    // Exporting again from the serving version keeps the profile and the report.
    let again = checkpoint::export_serving(
        &exported,
        &root.join("default"),
        "v2",
        None,
        checkpoint::Bundle::default(),
    )
    .unwrap();
    assert!(checkpoint::read_profile(&again).unwrap().is_some());
    assert!(checkpoint::read_bundled(&again, checkpoint::REPORT_FILE)
        .unwrap()
        .is_some());
    let ev = policy.manifest.evaluation.as_ref().unwrap();
    assert!(
        ev["policy"]["metrics"]["mean"]["success_rate"].is_number(),
        "{ev}"
    );
    // The mixed world's rows (hails, the default) travel with the evaluation: the model's and the references'.
    assert_eq!(ev["mixed"]["hail"], true, "{ev}");
    let names: Vec<&str> = ev["mixed"]["rows"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| r["name"].as_str().unwrap())
        .collect();
    assert_eq!(names.len(), 9, "{names:?}");
    assert!(names.contains(&"Planner") && names.contains(&ev["policy"]["name"].as_str().unwrap()));
}

/// The one-page report in headless Chromium: the headline table has its rows, every chart is loaded, every
/// figure has a legend, and the policy maps are drawn. Skipped without a browser unless one is required.
fn the_report_page_reads_in_a_browser(page: &std::path::Path) {
    use common::browser::{browser, driver, wait_for};
    let html = std::fs::read_to_string(page).unwrap();
    for outside in ["src=\"http", "href=\"http", "<link", "<script"] {
        assert!(
            !html.contains(outside),
            "the page fetches nothing ({outside})"
        );
    }
    tokio::runtime::Runtime::new().unwrap().block_on(async {
        let Some(d) = driver().await else { return };
        let c = browser(&d).await;
        c.goto(&format!("file://{}", page.display())).await.unwrap();
        let rows = wait_for(&c, "document.querySelectorAll('#headline-table tr').length", |v| {
            v.as_u64().is_some_and(|n| n > 1)
        })
        .await;
        assert_eq!(rows.as_u64(), Some(1 + 10 * 3), "a header and 10 policies x 3 shares");
        let images = c
            .execute(
                "return [...document.images].map(i => [i.closest('figure').dataset.file, \
                 i.complete && i.naturalWidth > 0])",
                vec![],
            )
            .await
            .unwrap();
        let images = images.as_array().unwrap();
        let files: Vec<&str> = images.iter().map(|i| i[0].as_str().unwrap()).collect();
        for want in ["mixed.png", "fig4-log-seek-time.png", "fig4-fare.png", "fig4-joint-cac.png",
                     "fig5-trajectories.png", "fleet.png", "per-seed-seek-time.png"] {
            assert!(files.contains(&want), "{want} not in the page: {files:?}");
        }
        assert!(files.iter().any(|f| f.starts_with("training-")), "no training curve: {files:?}");
        for i in images {
            assert_eq!(i[1], true, "{} did not load", i[0]);
        }
        let legends = c
            .execute(
                "return [...document.querySelectorAll('figure')].map(f => \
                 [f.querySelector('figcaption').textContent, f.querySelectorAll('ul.legend li').length])",
                vec![],
            )
            .await
            .unwrap();
        for f in legends.as_array().unwrap() {
            assert!(f[1].as_u64().unwrap() > 0, "no legend for {}", f[0]);
        }
        let maps = c
            .execute("return document.querySelectorAll('.maps svg line, .maps svg circle, .maps svg rect.stay').length", vec![])
            .await
            .unwrap();
        assert!(maps.as_u64().unwrap() > 0, "the policy maps draw no move");
        let dir = std::path::PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("report");
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::write(dir.join("page.png"), c.screenshot().await.unwrap()).unwrap();
        c.close().await.unwrap();
    });
}
