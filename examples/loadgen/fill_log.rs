//! `fill-log`: a synthetic decision log of a fleet in a store, for `scripts/log-scale.sh` (the export and the
//! trainer's readers at 10 M decisions). Each vehicle asks once per 5-minute step, drives the move it was
//! told (so its decisions chain into seeks as `prepare --decisions` reads them), and ends a seek after a
//! geometric number of steps with an outcome: a pickup where its last move led (9 in 10) or an abandonment.
use std::path::PathBuf;

use anyhow::Result;
use rand::{Rng, SeedableRng};

use cac_serve::action::{Action, NUM_ACTIONS};
use cac_serve::city::{Cell, City, TimeSlot};
use cac_serve::decision_log::DecisionRow;
use cac_serve::serve::store::outcomes::OutcomeRow;
use cac_serve::serve::store::Store;

#[derive(clap::Args)]
pub struct Args {
    /// The city (a data set's `city.json`), whose accessible cells the vehicles drive.
    #[arg(long)]
    city: PathBuf,
    /// `sqlite://PATH` or `postgres://...`.
    #[arg(long)]
    database_url: String,
    #[arg(long, default_value_t = 10_000_000)]
    decisions: u64,
    #[arg(long, default_value_t = 10_000)]
    vehicles: u32,
    /// Mean decisions per seek.
    #[arg(long, default_value_t = 6.0)]
    seek_steps: f64,
    /// The first decision's time (ms since the epoch, UTC; default 2026-12-23 00:00).
    #[arg(long, default_value_t = 1_797_984_000_000)]
    start_ms: i64,
    #[arg(long, default_value_t = 1)]
    seed: u64,
}

const STEP_MS: i64 = 300_000;
const BATCH: usize = 4096;

/// A told move that stays on the grid, drawn from a fixed spread over the moves.
fn told(city: &City, cell: Cell, rng: &mut impl Rng) -> (usize, [f32; NUM_ACTIONS]) {
    let mut probs = [0f32; NUM_ACTIONS];
    for (i, a) in Action::ALL.iter().enumerate() {
        let open = matches!(a, Action::Stay | Action::Pickup) || city.enter(cell, *a).is_some();
        probs[i] = if open { 1.0 + i as f32 } else { 0.0 };
    }
    let total: f32 = probs.iter().sum();
    probs.iter_mut().for_each(|p| *p /= total);
    let mut u: f32 = rng.random();
    let mut pick = NUM_ACTIONS - 1;
    for (i, p) in probs.iter().enumerate() {
        if u < *p {
            pick = i;
            break;
        }
        u -= p;
    }
    (pick, probs)
}

pub async fn run(a: Args) -> Result<()> {
    let city = City::load(&a.city)?;
    let cells: Vec<Cell> = city.accessible_cells().collect();
    let store = Store::connect(&a.database_url).await?;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(a.seed);
    let mut at: Vec<Cell> = (0..a.vehicles)
        .map(|_| cells[rng.random_range(0..cells.len())])
        .collect();
    let (mut batch, mut outcomes) = (Vec::with_capacity(BATCH), Vec::new());
    let (mut written, mut seeks) = (0u64, 0u64);
    let started = std::time::Instant::now();
    'steps: for step in 0.. {
        let t_ms = a.start_ms + step * STEP_MS;
        let local = chrono::DateTime::from_timestamp_millis(t_ms).expect("a time");
        let slot = TimeSlot {
            slot: (local.timestamp().rem_euclid(86_400) / 300) as u32,
            day: chrono::Datelike::weekday(&local).num_days_from_monday(),
        };
        for (v, place) in at.iter_mut().enumerate() {
            if written == a.decisions {
                break 'steps;
            }
            let cell = *place;
            let (action, probs) = told(&city, cell, &mut rng);
            let request_id = format!("{:016x}-{v}", step);
            let to = city.enter(cell, Action::ALL[action]).unwrap_or(cell);
            batch.push(DecisionRow {
                // Spread within the step so the log is in time order across vehicles.
                decided_at_ms: t_ms + v as i64 * (STEP_MS / 2) / a.vehicles as i64,
                request_id: request_id.clone(),
                state_index: 0,
                vehicle_id: Some(format!("taxi-{v}")),
                cell: city.cell_id(cell),
                slot: slot.slot,
                day: slot.day,
                feature_source: "mixed".into(),
                features_missing: 0,
                features_stale: 0,
                model_name: "default".into(),
                model_version: "v-scale".into(),
                probs,
                action: action as u32,
                sampled: true,
                propensity: probs[action],
                shadow: None,
            });
            written += 1;
            if rng.random::<f64>() < 1.0 / a.seek_steps {
                let pickup = rng.random::<f64>() < 0.9;
                outcomes.push(OutcomeRow {
                    reported_at_ms: t_ms + STEP_MS / 2,
                    occurred_at_ms: t_ms + STEP_MS / 2,
                    vehicle_id: format!("taxi-{v}"),
                    kind: if pickup { "pickup" } else { "abandoned" }.into(),
                    request_id: Some(request_id),
                    cell: pickup.then(|| city.cell_id(to)),
                    fare: pickup.then(|| rng.random_range(10.0..60.0)),
                });
                seeks += 1;
                // The ride takes it somewhere else.
                *place = cells[rng.random_range(0..cells.len())];
            } else {
                *place = to;
            }
            if batch.len() == BATCH {
                store.append_decisions(&batch).await?;
                batch.clear();
            }
        }
    }
    store.append_decisions(&batch).await?;
    outcomes.sort_by_key(|o| o.occurred_at_ms);
    for chunk in outcomes.chunks(100_000) {
        store.insert_outcomes(chunk).await?;
    }
    store.close().await;
    println!(
        "{}",
        serde_json::json!({ "decisions": written, "outcomes": outcomes.len(), "seeks_ended": seeks,
            "vehicles": a.vehicles, "seconds": started.elapsed().as_secs_f64() })
    );
    Ok(())
}
