//! End to end: tiny synth -> prepare -> load, and prepare on hand-made GPS files with known answers.
use std::io::Write;
use std::path::{Path, PathBuf};

use cac_serve::action::Action;
use cac_serve::city::{BBox, Cell, City, FareRule, Poi, PoiKind, TimeSlot};
use cac_serve::dataset::{decode_state, state_index, Dataset, Split};
use cac_serve::prepare::{prepare, PrepareArgs};
use cac_serve::synth::{generate, SynthArgs};

/// 2016-07-04 08:00 Asia/Shanghai (Monday, slot 96).
const T0: i64 = 1_467_590_400;

/// An 8 x 10 grid of ~1 km cells with cell (0, 9) blocked.
fn grid_city() -> City {
    City::new(
        "handmade",
        BBox {
            min_lat: 22.5,
            min_lng: 114.0,
            max_lat: 22.5 + 8.0 * 0.009,
            max_lng: 114.0 + 10.0 * 0.0097,
        },
        1000.0,
        8,
        10,
        "Asia/Shanghai",
        vec![Poi {
            name: "Station".into(),
            kind: PoiKind::TrainStation,
            lat: 22.52,
            lng: 114.02,
        }],
        FareRule::shenzhen(),
        vec![9],
    )
    .unwrap()
}

fn centre(city: &City, row: u32, col: u32) -> (f64, f64) {
    city.cell_center(Cell { row, col })
}

fn row(plate: &str, t: i64, p: (f64, f64), occ: u8) -> String {
    format!("{plate},{},{:.6},{:.6},{occ}\n", T0 + t, p.1, p.0)
}

struct Case {
    _dir: tempfile::TempDir,
    root: PathBuf,
}

impl Case {
    fn new() -> Case {
        let dir = tempfile::tempdir().unwrap();
        Case {
            root: dir.path().to_path_buf(),
            _dir: dir,
        }
    }
    fn city(&self, city: &City) -> PathBuf {
        let p = self.root.join("city.json");
        std::fs::write(&p, city.to_json()).unwrap();
        p
    }
    fn file(&self, name: &str, bytes: &[u8]) -> PathBuf {
        let p = self.root.join(name);
        std::fs::write(&p, bytes).unwrap();
        p
    }
    /// Every day trains: these logs span one or two days.
    fn args(&self, gps: &Path, city: &Path, out: &str) -> PrepareArgs {
        PrepareArgs {
            gps: Some(gps.to_path_buf()),
            city: Some(city.to_path_buf()),
            out: self.root.join(out),
            alpha: 0.8,
            validation_days: Some(0),
            test_days: Some(0),
            max_speed_kmh: 150.0,
            max_gap_min: 10.0,
            log: Default::default(),
        }
    }
}

fn gzip(text: &str) -> Vec<u8> {
    let mut e = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::default());
    e.write_all(text.as_bytes()).unwrap();
    e.finish().unwrap()
}

/// One seek of 21 minutes: STAY, E, NE, then a two-cell jump north (N, N), PICKUP; then a 6-cell trip east.
fn known_trajectory(city: &City) -> (String, f64) {
    let mut s = String::from("plate_id,timestamp,lng,lat,occupied\n");
    let path: &[(i64, u32, u32)] = &[
        (0, 1, 1),
        (60, 1, 1),
        (120, 1, 1),
        (180, 1, 1),
        (240, 1, 1),
        (300, 1, 1),
        (360, 1, 2),
        (420, 1, 2),
        (480, 1, 2),
        (540, 1, 2),
        (600, 1, 2),
        (660, 2, 3),
        (720, 2, 3),
        (780, 2, 3),
        (840, 2, 3),
        (900, 2, 3),
        (960, 3, 3),
        (1020, 3, 3),
        (1080, 4, 3),
        (1140, 4, 3),
        (1200, 4, 3),
    ];
    for &(t, r, c) in path {
        s += &row("T1", t, centre(city, r, c), 0);
    }
    let mut km = 0.0;
    for k in 0..=6u32 {
        s += &row("T1", 1260 + 60 * k as i64, centre(city, 4, 3 + k), 1);
        if k > 0 {
            km += City::distance_km(centre(city, 4, 2 + k), centre(city, 4, 3 + k));
        }
    }
    s += &row("T1", 1260 + 7 * 60, centre(city, 4, 9), 0);
    (s, city.fare.fare(km, 8))
}

#[test]
fn known_actions_and_fare() {
    let case = Case::new();
    let city = grid_city();
    let (text, fare) = known_trajectory(&city);
    let gps = case.file("gps.csv.gz", &gzip(&text));
    let s = prepare(&case.args(&gps, &case.city(&city), "data")).unwrap();
    let d = Dataset::load(&case.root.join("data")).unwrap();
    assert_eq!(s.meta.counts.trajectories, 1);
    assert_eq!(d.trajectories.success, vec![1]);
    let actions: Vec<Action> = d
        .transitions
        .action
        .iter()
        .map(|&a| Action::from_index(a as usize).unwrap())
        .collect();
    use Action::*;
    assert_eq!(actions, vec![Stay, E, NE, N, N, Pickup]);
    let cells: Vec<(u32, u32, u32)> = d
        .transitions
        .state
        .iter()
        .map(|&s| {
            let (c, t) = decode_state(&city, s as u32);
            (c.row, c.col, t.slot)
        })
        .collect();
    assert_eq!(
        cells,
        vec![
            (1, 1, 96),
            (1, 1, 97),
            (1, 2, 98),
            (2, 3, 99),
            (3, 3, 100),
            (4, 3, 101)
        ]
    );
    assert_eq!(&d.transitions.next_state[..5], &d.transitions.state[1..]);
    assert_eq!(d.transitions.next_state[5], d.transitions.state[5]);
    assert_eq!(d.transitions.done, vec![0.0, 0.0, 0.0, 0.0, 0.0, 1.0]);
    assert!(
        (d.trajectories.fare[0] as f64 - fare).abs() < 1e-3,
        "{} vs {fare}",
        d.trajectories.fare[0]
    );
    assert!((fare - (10.0 + (6.0 * 0.9965 - 2.0) * 2.6)).abs() < 0.1);
    assert!((d.transitions.reward[5] as f64 - 1.2 * fare).abs() < 1e-3);
    assert!(d.transitions.reward[..5]
        .iter()
        .all(|&r| (r + 0.8).abs() < 1e-6));
    assert!((d.trajectories.seek_minutes[0] - 21.0).abs() < 1e-6);
    // The goal is the real pickup (cell, slot), where the demand feature counts it too; the MDP clock of the
    // final PICKUP step ran one slot ahead of it.
    let goal = state_index(
        &city,
        &Cell { row: 4, col: 3 },
        TimeSlot { slot: 100, day: 0 },
    );
    let goals = &d.tables(Split::Train).goals;
    assert_eq!(goals.state, vec![goal as i64]);
    assert!((goals.fare_at(goal as i64).unwrap() as f64 - fare).abs() < 1e-3);
    let pickup = cac_serve::features::TrafficLookup::traffic(
        d.profile(),
        Cell { row: 4, col: 3 },
        TimeSlot { slot: 100, day: 0 },
    )
    .unwrap();
    assert_eq!(pickup[0], 1.0, "one pickup on the one observed Monday");
    assert!(
        (pickup[3] - 3.0).abs() < 1e-6,
        "waited 3 minutes in the pickup cell"
    );
    assert!((d.meta.human.mean_seek_minutes - 21.0).abs() < 1e-6);
    assert_eq!(
        d.meta.splits[&Split::Train].driver_earnings_per_hour.len(),
        1
    );
}

#[test]
fn each_defect_kind_is_counted() {
    let case = Case::new();
    let city = grid_city();
    let (clean, _) = known_trajectory(&city);
    let mut text = clean.clone();
    let p = centre(&city, 2, 2);
    text += "D1,1467590400,,22.5,0\n"; // missing field
    text += &format!("D1,1467590400,{:.6},{:.6}\n", p.1, p.0); // missing column -> missing field
    text += &format!("D1,yesterday,{:.6},{:.6},0\n", p.1, p.0); // unparsable
    text += &format!("D1,1467590400,NaN,{:.6},0\n", p.0); // NaN
    text += &format!("D1,1467590400,{:.6},23.9,0\n", p.1); // outside bbox
    let blocked = centre(&city, 0, 9);
    text += &format!("D1,1467590400,{:.6},{:.6},0\n", blocked.1, blocked.0); // inaccessible
                                                                             // A clean plate with a duplicate, a swapped pair and a teleport.
    text += &row("D2", 0, p, 0);
    text += &row("D2", 60, p, 0);
    text += &row("D2", 60, p, 0);
    text += &row("D2", 180, p, 0);
    text += &row("D2", 120, p, 0);
    text += &row("D2", 240, centre(&city, 7, 8), 0);
    text += &row("D2", 300, p, 0);
    text += &row("D2", 360, p, 1);
    text += &row("D2", 420, centre(&city, 2, 3), 1);
    let gps = case.file("gps.csv", text.as_bytes());
    let s = prepare(&case.args(&gps, &case.city(&city), "data")).unwrap();
    let c = &s.meta.counts;
    let got = |k: &str| c.rows_dropped[k];
    assert_eq!(got("missing_field"), 2);
    assert_eq!(got("unparsable"), 1);
    assert_eq!(got("nan"), 1);
    assert_eq!(got("outside_bbox"), 1);
    assert_eq!(got("inaccessible"), 1);
    assert_eq!(got("duplicate_timestamp"), 1);
    assert_eq!(got("teleport"), 1);
    assert_eq!(c.rows_reordered, 1);
    assert_eq!(c.rows_read as usize, text.lines().count() - 1);
    assert_eq!(c.plates, 2);
    assert_eq!(c.successful_trajectories, 2);
}

#[test]
fn local_time_stamps_match_unix_ones() {
    let case = Case::new();
    let city = grid_city();
    let (unix, _) = known_trajectory(&city);
    let local: String = unix
        .lines()
        .enumerate()
        .map(|(i, l)| {
            if i == 0 {
                return format!("{l}\n");
            }
            let f: Vec<&str> = l.split(',').collect();
            let t = chrono::DateTime::from_timestamp(f[1].parse().unwrap(), 0).unwrap();
            let shanghai = t.with_timezone(&chrono_tz::Asia::Shanghai);
            format!(
                "{},{},{},{},{}\n",
                f[0],
                shanghai.format("%Y-%m-%d %H:%M:%S"),
                f[2],
                f[3],
                f[4]
            )
        })
        .collect();
    let cj = case.city(&city);
    let a = prepare(&case.args(&case.file("a.csv", unix.as_bytes()), &cj, "a")).unwrap();
    let b = prepare(&case.args(&case.file("b.csv", local.as_bytes()), &cj, "b")).unwrap();
    assert_eq!(
        a.meta.files["transitions.safetensors"],
        b.meta.files["transitions.safetensors"]
    );
}

fn leftovers(root: &Path) -> Vec<String> {
    std::fs::read_dir(root)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.starts_with('.') || n == "data")
        .collect()
}

#[test]
fn bad_inputs_fail_cleanly_without_output() {
    let case = Case::new();
    let city = grid_city();
    let cj = case.city(&city);
    let unknown = case.file(
        "u.csv",
        b"plate_id,timestamp,lng,lat,occupied,speed\nA,1,2,3,0,5\n",
    );
    let e = format!(
        "{:#}",
        prepare(&case.args(&unknown, &cj, "data")).unwrap_err()
    );
    assert!(e.contains("unknown column(s): speed"), "{e}");
    let missing = case.file("m.csv", b"plate_id,timestamp,lat,occupied\n");
    let e = format!(
        "{:#}",
        prepare(&case.args(&missing, &cj, "data")).unwrap_err()
    );
    assert!(e.contains("missing column(s): lng"), "{e}");

    let mut garbage = vec![0x1f, 0x8b, 8, 0, 0, 0, 0, 0, 0, 3];
    garbage.extend((0..5000u32).map(|i| (i * 7919 % 251) as u8));
    let corrupt = case.file("c.csv.gz", &garbage);
    assert!(prepare(&case.args(&corrupt, &cj, "data")).is_err());

    // A valid gzip cut short, past the header: fails while streaming, after work has started.
    let (text, _) = known_trajectory(&city);
    let big: String = std::iter::once("plate_id,timestamp,lng,lat,occupied\n".to_string())
        .chain((0..200).map(|k| {
            text.lines()
                .skip(1)
                .map(|l| format!("{}{l}\n", k))
                .collect::<String>()
        }))
        .collect();
    let gz = gzip(&big);
    let truncated = case.file("t.csv.gz", &gz[..gz.len() * 2 / 3]);
    let e = format!(
        "{:#}",
        prepare(&case.args(&truncated, &cj, "data")).unwrap_err()
    );
    assert!(e.contains("corrupt") || e.contains("GPS"), "{e}");
    assert!(
        leftovers(&case.root).is_empty(),
        "{:?}",
        leftovers(&case.root)
    );
}

/// `scripts/outside-world.py` writes a world the simulator accepts: checked, completed and simulated on the
/// tiny grid, with passengers found (docs/results/outside-city.md runs it on the Shenzhen grid).
#[test]
fn a_world_written_by_the_outside_script_is_simulated() {
    let case = Case::new();
    let grid = generate(&SynthArgs {
        preset: "tiny".into(),
        world: None,
        seed: 1,
        out: case.root.join("grid"),
        drivers: Some(5),
        days: Some(1),
        sample_secs: 30,
        defect_rate: 0.0,
        passengers_per_driver_day: 24.0,
    });
    grid.unwrap();
    let world = case.root.join("outside.json");
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/scripts/outside-world.py");
    let status = std::process::Command::new("python3")
        .args([
            script,
            "--preset",
            "tiny",
            "--drivers",
            "60",
            "--days",
            "2",
            "--seed",
            "3",
        ])
        .arg("--city")
        .arg(case.root.join("grid/city.json"))
        .arg("--out")
        .arg(&world)
        .status()
        .expect("python3 runs");
    assert!(status.success());
    let s = generate(&SynthArgs {
        preset: "tiny".into(),
        world: Some(world),
        seed: 1,
        out: case.root.join("outside"),
        drivers: None,
        days: None,
        sample_secs: 30,
        defect_rate: 0.0,
        passengers_per_driver_day: 24.0,
    })
    .unwrap();
    assert_eq!((s.drivers, s.days), (60, 2));
    assert!(s.pickups > 50, "{}", s.pickups);
}

#[test]
fn synth_then_prepare_then_load() {
    let case = Case::new();
    let synth = |seed: u64, rate: f64, out: &str| {
        generate(&SynthArgs {
            preset: "tiny".into(),
            world: None,
            seed,
            out: case.root.join(out),
            drivers: Some(40),
            days: Some(1),
            sample_secs: 30,
            defect_rate: rate,
            passengers_per_driver_day: 24.0,
        })
        .unwrap()
    };
    let s = synth(3, 0.05, "w1");
    // Determinism for a seed, and a different log for another seed.
    synth(3, 0.05, "w2");
    synth(4, 0.05, "w3");
    let bytes = |w: &str, f: &str| std::fs::read(case.root.join(w).join(f)).unwrap();
    assert_eq!(bytes("w1", "gps.csv.gz"), bytes("w2", "gps.csv.gz"));
    assert_eq!(bytes("w1", "world.json"), bytes("w2", "world.json"));
    assert_ne!(bytes("w1", "gps.csv.gz"), bytes("w3", "gps.csv.gz"));
    for f in ["city.json", "world.json", "demand.png", "summary.json"] {
        assert!(case.root.join("w1").join(f).exists(), "{f}");
    }
    assert!(s.pickups > 100, "{}", s.pickups);
    assert!((0.04..0.06).contains(&s.defect_rate), "{}", s.defect_rate);

    let cj = case.root.join("w1/city.json");
    let gps = case.root.join("w1/gps.csv.gz");
    let p = prepare(&case.args(&gps, &cj, "data")).unwrap();
    let d = Dataset::load(&case.root.join("data")).unwrap();
    let c = &d.meta.counts;
    assert_eq!(c.rows_read, s.rows);
    assert!((20..=40).contains(&c.plates), "plates {}", c.plates);
    // Injected defects are found again, kind by kind (a teleport or swap may touch a row another defect hit).
    let injected = |k: &str| s.defects.by_kind.get(k).copied().unwrap_or(0) as i64;
    let dropped = |k: &str| c.rows_dropped[k] as i64;
    assert_eq!(dropped("missing_field"), injected("missing_field"));
    assert_eq!(dropped("nan"), injected("nan"));
    assert_eq!(dropped("outside_bbox"), injected("outside_bbox"));
    assert_eq!(
        dropped("duplicate_timestamp"),
        injected("duplicate_timestamp")
    );
    assert_eq!(dropped("inaccessible"), 0);
    assert!((dropped("teleport") - injected("teleport")).abs() <= injected("teleport") / 10 + 2);
    assert!(
        (c.rows_reordered as i64 - injected("out_of_order")).abs()
            <= injected("out_of_order") / 10 + 2
    );
    // The humans found again from GPS match the simulator's ground truth.
    let h = &d.meta.human;
    assert!(
        (h.mean_seek_minutes - s.mean_seek_minutes).abs() < 0.15 * s.mean_seek_minutes,
        "{} vs {}",
        h.mean_seek_minutes,
        s.mean_seek_minutes
    );
    assert!(
        (h.mean_fare - s.mean_fare).abs() < 0.1 * s.mean_fare,
        "{} vs {}",
        h.mean_fare,
        s.mean_fare
    );
    // Structure: contiguous trajectories, PICKUP last exactly when successful, only single-cell moves.
    let tj = &d.trajectories;
    let tr = &d.transitions;
    let mut next = 0;
    for i in 0..tj.len() {
        assert_eq!(tj.start[i], next);
        next += tj.len[i];
        let last = (tj.start[i] + tj.len[i] - 1) as usize;
        assert_eq!(
            tr.action[last] == Action::Pickup.index() as i64,
            tj.success[i] == 1
        );
        assert!(tr.traj[tj.start[i] as usize..=last]
            .iter()
            .all(|&t| t == i as i64));
    }
    assert_eq!(next as usize, tr.len());
    for k in 0..tr.len() {
        let (a, ta) = decode_state(&d.city, tr.state[k] as u32);
        let (b, tb) = decode_state(&d.city, tr.next_state[k] as u32);
        let act = Action::from_index(tr.action[k] as usize).unwrap();
        if act == Action::Pickup {
            assert_eq!((a, ta), (b, tb));
        } else {
            assert_eq!(d.city.step(a, act), Some(b));
            assert_eq!(ta.next(), tb);
        }
    }
    // Deterministic.
    let again = prepare(&case.args(&gps, &cj, "data2")).unwrap();
    assert_eq!(
        again.meta.files["trajectories.safetensors"],
        p.meta.files["trajectories.safetensors"]
    );
    assert_eq!(
        again.meta.files["transitions.safetensors"],
        p.meta.files["transitions.safetensors"]
    );
}

/// The temporal split proven by removal: preparing the same log without its test days gives byte-identical
/// train and validation tables (traffic profile, goals) and the same train transitions, so no test day
/// contributes to anything that training, model selection or the policy's features read.
#[test]
fn no_test_day_reaches_a_train_or_validation_table() {
    let case = Case::new();
    generate(&SynthArgs {
        preset: "tiny".into(),
        world: None,
        seed: 9,
        out: case.root.join("w"),
        drivers: Some(30),
        days: Some(5),
        sample_secs: 60,
        defect_rate: 0.0,
        passengers_per_driver_day: 24.0,
    })
    .unwrap();
    let cj = case.root.join("w/city.json");
    let gps = case.root.join("w/gps.csv.gz");
    let split_args = |gps: &Path, out: &str| PrepareArgs {
        validation_days: Some(1),
        test_days: Some(2),
        ..case.args(gps, &cj, out)
    };
    let full = prepare(&split_args(&gps, "full")).unwrap().meta;
    let days = |s: Split| full.splits[&s].days.clone();
    assert_eq!(
        (
            days(Split::Train).len(),
            days(Split::Validation).len(),
            days(Split::Test).len()
        ),
        (2, 1, 2),
        "{:?}",
        full.splits
    );
    assert!(days(Split::Train).last() < days(Split::Validation).first());
    assert!(days(Split::Validation).last() < days(Split::Test).first());
    assert!(full.splits[&Split::Test].goals > 0);

    // The same log without the rows of the test days (local dates, Asia/Shanghai).
    let first_test = days(Split::Test)[0].clone();
    let mut text = String::new();
    std::io::Read::read_to_string(
        &mut flate2::read::MultiGzDecoder::new(std::fs::File::open(&gps).unwrap()),
        &mut text,
    )
    .unwrap();
    let mut kept = String::new();
    let mut dropped = 0;
    for (i, line) in text.lines().enumerate() {
        let t: i64 = match line.split(',').nth(1).and_then(|v| v.parse().ok()) {
            Some(t) if i > 0 => t,
            _ => {
                kept += line;
                kept.push('\n');
                continue;
            }
        };
        let local = chrono::DateTime::from_timestamp(t, 0)
            .unwrap()
            .with_timezone(&chrono_tz::Asia::Shanghai)
            .date_naive()
            .to_string();
        if local < first_test {
            kept += line;
            kept.push('\n');
        } else {
            dropped += 1;
        }
    }
    assert!(dropped > 1000, "{dropped} test-day rows");
    let cut = case.file("cut.csv", kept.as_bytes());
    // Without test days the last day is a validation day: name the same split by its days.
    let without = prepare(&PrepareArgs {
        validation_days: Some(0),
        test_days: Some(1),
        ..case.args(&cut, &cj, "cut")
    })
    .unwrap()
    .meta;
    assert_eq!(without.splits[&Split::Train].days, days(Split::Train));
    assert_eq!(without.splits[&Split::Test].days, days(Split::Validation));
    for file in ["traffic-train.safetensors", "goals-train.safetensors"] {
        assert_eq!(full.files[file], without.files[file], "{file}");
    }
    assert_eq!(
        full.files["traffic-validation.safetensors"],
        without.files["traffic-test.safetensors"]
    );
    assert_eq!(
        full.files["goals-validation.safetensors"],
        without.files["goals-test.safetensors"]
    );
    // The train transitions, in order, are the same.
    let train_steps = |dir: &str| {
        let d = Dataset::load(&case.root.join(dir)).unwrap();
        let mut out = Vec::new();
        for j in d.trajectories.of(Split::Train) {
            let (a, n) = (
                d.trajectories.start[j] as usize,
                d.trajectories.len[j] as usize,
            );
            for k in a..a + n {
                let t = &d.transitions;
                out.push((
                    t.state[k],
                    t.action[k],
                    t.reward[k].to_bits(),
                    t.next_state[k],
                ));
            }
        }
        out
    };
    let steps = train_steps("full");
    assert!(steps.len() > 1000, "{} train steps", steps.len());
    assert_eq!(steps, train_steps("cut"));
    // Trajectories are labelled by their days; one that crosses from one split into the next is in none.
    let d = Dataset::load(&case.root.join("full")).unwrap();
    let tj = &d.trajectories;
    for split in Split::ALL {
        let names = days(split);
        for j in tj.of(split) {
            let date = cac_serve::prepare::split::date_string(tj.date[j]);
            assert!(names.contains(&date), "{date} not in {split:?} {names:?}");
        }
    }
}

/// `cac-train synth` then `cac-train prepare`, each with its command line's defaults (only the output
/// folders, and fewer drivers to keep the test small, given): the preset's default week splits by the span.
#[test]
fn synth_and_prepare_defaults_compose() {
    use clap::Parser;
    #[derive(Parser)]
    struct Synth {
        #[command(flatten)]
        args: SynthArgs,
    }
    #[derive(Parser)]
    struct Prepare {
        #[command(flatten)]
        args: PrepareArgs,
    }
    let case = Case::new();
    let world = case.root.join("w");
    let synth = Synth::parse_from(["synth", "--out", world.to_str().unwrap(), "--drivers", "12"]);
    let summary = generate(&synth.args).unwrap();
    assert_eq!(summary.days, 7, "the default preset's week");
    let (gps, city, out) = (
        world.join("gps.csv.gz"),
        world.join("city.json"),
        case.root.join("d"),
    );
    let prepare_args = Prepare::parse_from([
        "prepare",
        "--gps",
        gps.to_str().unwrap(),
        "--city",
        city.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    let meta = prepare(&prepare_args.args).unwrap().meta;
    let days = |s: Split| meta.splits[&s].days.len();
    assert_eq!(
        (
            days(Split::Train),
            days(Split::Validation),
            days(Split::Test)
        ),
        (5, 1, 1)
    );
    assert!(Dataset::load(&out).is_ok());
}
