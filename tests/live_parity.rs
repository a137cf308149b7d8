//! One live event stream, three builders (`cac_core::live`, schema v3): the trainer's (a data set's own
//! events, `live_events::DayEvents`), the mixed world's (a `LiveTally` fed event by event, in another order,
//! read through `sim::policies::inputs`) and a real server's (the events posted to `POST /v1/traffic` over
//! HTTP, read back through its SQLite store and snapshot). The live planes of all three are bit-identical,
//! and so are the whole v3 tensors of the mixed world and the server (bit-exact by promise: integer counts,
//! one builder; the profile planes' trainer-server parity is `tests/traffic_store.rs`).
mod common;

use std::collections::HashMap;

use cac_serve::city::{Cell, SLOTS_PER_DAY};
use cac_serve::dataset::{Dataset, Split};
use cac_serve::features::{Schema, PLANE};
use cac_serve::live::{EventKind, LiveTally, MAX_WINDOW_SLOTS};
use cac_serve::live_events::DayEvents;
use cac_serve::serve::serving::core::StateQuery;
use chrono::{Duration, Utc};
use serde_json::json;

/// Where v3's live planes begin.
const LIVE: usize = 8 * PLANE;

#[tokio::test]
async fn one_event_stream_gives_the_same_live_features_to_trainer_mixed_world_and_server() {
    let root = tempfile::tempdir().unwrap();
    let data = cac_serve::sim::testing::tiny_data_set(root.path(), 3, 40, 2, 1);
    let ds = Dataset::load(&data).unwrap();
    let city = ds.city.clone();
    let day = DayEvents::of(&ds, Split::Train);
    let stream = day.events();
    assert!(!stream.is_empty());

    // The state's time on the data set's clock: the slot with the most pickups and drop-offs in the hour
    // before it, at least an hour after its day's midnight (so every window is covered in all three).
    let mut busy: HashMap<i64, u32> = HashMap::new();
    for e in stream.iter().filter(|e| e.kind != EventKind::Vacant) {
        for ahead in 1..=MAX_WINDOW_SLOTS {
            *busy.entry(e.slot + ahead).or_default() += 1;
        }
    }
    let (&n, _) = busy
        .iter()
        .filter(|(&s, _)| s.rem_euclid(SLOTS_PER_DAY as i64) >= MAX_WINDOW_SLOTS)
        .max_by_key(|(&s, &c)| (c, -s))
        .expect("a busy slot");

    // A server serving a v3 actor for the data set's city, with the train profile imported.
    let s = common::start_server(|dir, c| {
        let m = dir.join("models").join("m3");
        cac_serve::policy::write_initialised_for(&m, "v3", city.clone(), 5, Schema::V3).unwrap();
        c.model = m;
    })
    .await;
    common::import_profile(&s, &data).await;

    // The state at the start of the server's current slot (so its whole hour of events lies within the
    // 65 minutes the server keeps, with a minute to spare); the stream shifted so that the data set's slot
    // `n` is the server's slot `now`.
    let mut wall = Utc::now();
    while wall - city.slot_start(city.absolute_slot(wall)) > Duration::seconds(240) {
        tokio::time::sleep(std::time::Duration::from_secs(2)).await;
        wall = Utc::now();
    }
    let now = city.absolute_slot(wall);
    let t = city.slot_start(now) + Duration::seconds(1);
    let shift = now - n;
    let mut window: Vec<_> = stream
        .iter()
        .filter(|e| (n - MAX_WINDOW_SLOTS..n).contains(&e.slot))
        .copied()
        .collect();
    window.sort_by_key(|e| (e.slot, e.time));
    let mut reports = Vec::new();
    let mut rank: HashMap<i64, i64> = HashMap::new();
    for e in &window {
        // Within a slot, event times keep the stream's order (a driver's latest report wins).
        let k = rank.entry(e.slot).or_default();
        *k += 1;
        let at = city.slot_start(e.slot + shift) + Duration::milliseconds(*k);
        let cell = city.cell_of_id(e.cell);
        reports.push(json!({
            "kind": e.kind.name(), "row": cell.row, "col": cell.col,
            "event_time": at.to_rfc3339(), "vehicle_id": format!("driver-{}", e.vehicle),
        }));
    }
    // The feed began an hour before the state, as in the other two.
    let first = now - MAX_WINDOW_SLOTS;
    reports.push(json!({
        "kind": "vacant", "row": 0, "col": 0,
        "event_time": city.slot_start(first).to_rfc3339(), "vehicle_id": "sentinel",
    }));
    let client = common::ingest_client();
    // A live observation in every cell: a v1 / v2 model reads it in place of the profile, a v3 model never
    // does (its profile planes are the profile's, as trained).
    let observations: Vec<_> = city
        .accessible_cells()
        .map(|c| json!({ "row": c.row, "col": c.col, "event_time": t.to_rfc3339(), "demand": 0.5 }))
        .collect();
    let r = client
        .post(format!("{}/v1/traffic", s.http))
        .json(&json!({ "observations": observations }))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200, "{}", r.text().await.unwrap());
    let mut accepted = 0;
    for chunk in reports.chunks(500) {
        let r = client
            .post(format!("{}/v1/traffic", s.http))
            .json(&json!({ "events": chunk }))
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), 200, "{}", r.text().await.unwrap());
        let body: serde_json::Value = r.json().await.unwrap();
        accepted += body["events_accepted"].as_u64().unwrap();
    }
    assert_eq!(accepted as usize, reports.len());

    let states: Vec<Cell> = city.accessible_cells().collect();
    let time = city.time_slot(t);
    let query = |c: Cell| {
        let (lat, lng) = city.cell_center(c);
        StateQuery::unsampled(lat, lng, t)
    };
    // The server, once its snapshot holds the events and the profile.
    let served: Vec<Vec<f32>> = common::eventually(|| async {
        let rows: Vec<Vec<f32>> = states
            .iter()
            .map(|&c| s.core().raw_features(&query(c)).unwrap().0)
            .collect();
        let covered = rows[0][13 * PLANE..13 * PLANE + 2] == [1.0, 1.0];
        let snapshot = s.core().traffic().snapshot();
        let profiled = !snapshot.profile().is_empty() && snapshot.live_len() > 0;
        (covered && profiled).then_some(rows)
    })
    .await;

    // The mixed world's path: a tally fed the same (shifted) events in reverse order.
    let mut tally = LiveTally::new(Some(first));
    for e in window.iter().rev() {
        let mut e = *e;
        e.slot += shift;
        tally.record(&e);
    }
    let pairs: Vec<_> = states.iter().map(|&c| (c, time)).collect();
    let (mixed, _) = cac_serve::sim::policies::inputs(
        &city,
        Schema::V3,
        ds.profile(),
        (&tally.view(&city), &vec![now; states.len()]),
        &pairs,
        false,
    );

    // The trainer's path: the data set's own events at its own clock.
    let mut busy_cells = 0;
    let per_day = SLOTS_PER_DAY as i64;
    let t_n = cac_serve::city::TimeSlot {
        slot: n.rem_euclid(per_day) as u32,
        // 1970-01-01 was a Thursday (day 3 from Monday).
        day: (n.div_euclid(per_day) + 3).rem_euclid(7) as u32,
    };
    for (i, &c) in states.iter().enumerate() {
        let mut trained = vec![0f32; Schema::V3.len()];
        Schema::V3.build_raw_live(&city, ds.profile(), &day, n, c, t_n, &mut trained);
        let m = &mixed[i * Schema::V3.len()..(i + 1) * Schema::V3.len()];
        assert_eq!(served[i], m, "server vs mixed world at {c:?}");
        assert_eq!(
            served[i][LIVE..],
            trained[LIVE..],
            "server vs trainer at {c:?}"
        );
        busy_cells += usize::from(served[i][LIVE..12 * PLANE].iter().any(|&v| v > 0.0));
    }
    assert!(
        busy_cells > states.len() / 4,
        "{busy_cells} of {}",
        states.len()
    );

    // The console's map of the present goes through the same builder: each cell's distribution is the one
    // served for it (within the tolerance of a batch row against a single one).
    let map = cac_serve::serve::control::map::policy_map(s.core(), Default::default())
        .await
        .unwrap();
    assert!(map.now);
    for &c in states.iter().step_by(7) {
        let served = s.core().decide(&query(c), "parity").await.unwrap();
        let served: Vec<f32> = served.actions.iter().map(|a| a.prob).collect();
        let mapped = map.cells[city.cell_id(c) as usize].probs.clone().unwrap();
        cac_core::testing::assert_close(&mapped, &served, "map vs served");
    }
}
