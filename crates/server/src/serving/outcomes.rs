//! Outcomes: what followed a served decision, as a vehicle or its dispatcher reports it (a pickup, with where
//! and the fare; a seek abandoned; a shift ended). They come in under the ingest credential, its batch limit
//! and a rate bucket of their own ([`crate::serving::ingest::IngestGate`]), are kept beside the decision log
//! for its retention, and are joined to decisions when exported ([`join`]): to the decision whose request the
//! report names, else to the vehicle's newest decision at most [`JOIN_WINDOW`] before the outcome.
use std::collections::{HashMap, VecDeque};
use std::time::Duration;

use chrono::{DateTime, Utc};

use crate::serving::error::ServeError;
use crate::serving::ingest::not_ahead;
use crate::store::decisions::DecisionRow;
use crate::store::outcomes::OutcomeRow;
use cac_core::city::City;

/// The longest vehicle or request id accepted.
pub const MAX_ID_BYTES: usize = 128;
/// The highest fare accepted (a currency unit; far above any city's longest ride).
pub const MAX_FARE: f64 = 10_000.0;
/// How far back an outcome without a request id looks for its vehicle's decision: a vehicle that seeks asks
/// every step (5 minutes), so an older decision is not the one that led to it.
pub const JOIN_WINDOW: Duration =
    Duration::from_millis(cac_core::decision_log::JOIN_WINDOW_MS as u64);

/// What happened.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize, utoipa::ToSchema,
)]
#[serde(rename_all = "snake_case")]
pub enum OutcomeKind {
    /// A passenger boarded (at `row`, `col`; `fare` when known).
    Pickup,
    /// The vehicle stopped seeking without a passenger.
    Abandoned,
    /// The driver's shift ended while seeking.
    ShiftEnded,
}

impl OutcomeKind {
    pub fn as_str(self) -> &'static str {
        match self {
            OutcomeKind::Pickup => "pickup",
            OutcomeKind::Abandoned => "abandoned",
            OutcomeKind::ShiftEnded => "shift_ended",
        }
    }

    /// The kind a protobuf enum value names (`0` is unspecified and refused).
    pub fn of_proto(v: i32) -> Option<OutcomeKind> {
        match v {
            1 => Some(OutcomeKind::Pickup),
            2 => Some(OutcomeKind::Abandoned),
            3 => Some(OutcomeKind::ShiftEnded),
            _ => None,
        }
    }
}

/// One outcome as the adapters decode it (the time already parsed).
#[derive(Debug, Clone)]
pub struct OutcomeInput {
    pub vehicle_id: String,
    pub kind: OutcomeKind,
    pub occurred_at: DateTime<Utc>,
    /// The grid cell where it happened (both or neither): required for a pickup.
    pub row: Option<i64>,
    pub col: Option<i64>,
    pub fare: Option<f64>,
    /// The `request_id` of the decision it follows, when kept.
    pub request_id: Option<String>,
}

/// What a report of outcomes did.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize, utoipa::ToSchema)]
pub struct OutcomeReceipt {
    pub accepted: u32,
    /// Outcomes older than the decision log's retention: their decisions are gone.
    pub ignored_expired: u32,
}

/// The rows of a batch, or the first field that is wrong. Outcomes older than `retention` are dropped
/// (their decisions are gone) and counted in the second value.
pub fn validate(
    city: &City,
    outcomes: &[OutcomeInput],
    now: DateTime<Utc>,
    retention: Duration,
) -> Result<(Vec<OutcomeRow>, u32), ServeError> {
    let oldest_kept = now - retention;
    let mut rows = Vec::with_capacity(outcomes.len());
    let mut expired = 0;
    for (i, o) in outcomes.iter().enumerate() {
        let at = |f: &str| format!("outcomes[{i}].{f}");
        let id_ok = |v: &str| !v.is_empty() && v.len() <= MAX_ID_BYTES;
        if !id_ok(&o.vehicle_id) {
            return Err(ServeError::bad(
                at("vehicle_id"),
                format!("a vehicle id has 1 to {MAX_ID_BYTES} bytes"),
            ));
        }
        if o.request_id.as_deref().is_some_and(|r| !id_ok(r)) {
            return Err(ServeError::bad(
                at("request_id"),
                format!("a request id has 1 to {MAX_ID_BYTES} bytes"),
            ));
        }
        not_ahead(o.occurred_at, now, at("occurred_at"))?;
        let cell = match (o.row, o.col) {
            (None, Some(_)) => return Err(ServeError::bad(at("row"), "col without row")),
            (Some(_), None) => return Err(ServeError::bad(at("col"), "row without col")),
            (Some(row), Some(col)) => {
                if row < 0 || row >= city.rows as i64 || col < 0 || col >= city.cols as i64 {
                    return Err(ServeError::bad(
                        at("row"),
                        format!(
                            "cell ({row}, {col}) outside the {} x {} grid",
                            city.rows, city.cols
                        ),
                    ));
                }
                Some(row as u32 * city.cols + col as u32)
            }
            (None, None) if o.kind == OutcomeKind::Pickup => {
                return Err(ServeError::bad(
                    at("row"),
                    "a pickup names the cell where it happened (row and col)",
                ));
            }
            (None, None) => None,
        };
        if let Some(fare) = o.fare {
            if o.kind != OutcomeKind::Pickup {
                return Err(ServeError::bad(at("fare"), "only a pickup has a fare"));
            }
            if !(0.0..=MAX_FARE).contains(&fare) {
                return Err(ServeError::bad(
                    at("fare"),
                    format!("a fare lies in 0 ..= {MAX_FARE}"),
                ));
            }
        }
        if o.occurred_at < oldest_kept {
            expired += 1;
            continue;
        }
        rows.push(OutcomeRow {
            reported_at_ms: now.timestamp_millis(),
            occurred_at_ms: o.occurred_at.timestamp_millis(),
            vehicle_id: o.vehicle_id.clone(),
            kind: o.kind.as_str().into(),
            request_id: o.request_id.clone(),
            cell,
            fare: o.fare,
        });
    }
    Ok((rows, expired))
}

pub use cac_core::decision_log::JoinedOutcome;

/// Joins each outcome to the decision it follows (the outcomes' order kept). `decisions` must be in time
/// order (as [`crate::store::Store::decisions_between`] returns them) and reach [`JOIN_WINDOW`] before the
/// first outcome.
pub fn join(decisions: &[DecisionRow], outcomes: &[OutcomeRow]) -> Vec<JoinedOutcome> {
    let mut order: Vec<usize> = (0..outcomes.len()).collect();
    order.sort_by_key(|&i| outcomes[i].occurred_at_ms);
    let mut joiner = Joiner::default();
    joiner.push_outcomes(order.iter().map(|&i| outcomes[i].clone()));
    decisions.iter().for_each(|d| joiner.see(d));
    let mut joined: Vec<Option<JoinedOutcome>> = vec![None; outcomes.len()];
    for (j, &i) in joiner.finish().zip(&order) {
        joined[i] = Some(j);
    }
    joined
        .into_iter()
        .map(|j| j.expect("every outcome joined"))
        .collect()
}

/// A decision as the join keeps it.
#[derive(Debug, Clone)]
struct Found {
    request_id: String,
    state_index: u32,
    at_ms: i64,
}

impl Found {
    fn of(d: &DecisionRow) -> Found {
        Found {
            request_id: d.request_id.clone(),
            state_index: d.state_index,
            at_ms: d.decided_at_ms,
        }
    }
}

/// The join over decisions and outcomes that both come in time order: outcomes are pushed ahead of the
/// decisions that reach them ([`Joiner::push_outcomes`]), decisions are seen one by one ([`Joiner::see`]),
/// and an outcome is settled, in time order, once a later decision (or [`Joiner::finish`]) shows that every
/// decision at or before it has been seen ([`Joiner::settled`]). It keeps each vehicle's newest decision
/// and the decisions of the last [`JOIN_WINDOW`] by request: memory bounded by the fleet's size and rate,
/// not by the length of the log.
///
/// An outcome that names its request joins that request's state of the same vehicle (a request of one
/// state: that state); one without a name, the vehicle's newest decision. Either at or before the outcome
/// and at most [`JOIN_WINDOW`] older, else it joins none.
#[derive(Default)]
pub struct Joiner {
    pending: VecDeque<OutcomeRow>,
    settled: VecDeque<JoinedOutcome>,
    newest: HashMap<String, Found>,
    by_request: HashMap<String, Vec<(Option<String>, Found)>>,
    /// The requests of `by_request` in time order, for pruning.
    requests_in_order: VecDeque<(i64, String)>,
}

impl Joiner {
    /// Outcomes to join, in time order and not older than any decision seen so far.
    pub fn push_outcomes(&mut self, outcomes: impl IntoIterator<Item = OutcomeRow>) {
        self.pending.extend(outcomes);
    }

    /// The next decision of the log (time order).
    pub fn see(&mut self, d: &DecisionRow) {
        self.settle_before(Some(d.decided_at_ms));
        let found = Found::of(d);
        if let Some(v) = &d.vehicle_id {
            self.newest.insert(v.clone(), found.clone());
        }
        let states = self.by_request.entry(d.request_id.clone()).or_default();
        if states.is_empty() {
            self.requests_in_order
                .push_back((d.decided_at_ms, d.request_id.clone()));
        }
        states.push((d.vehicle_id.clone(), found));
        // A request older than the window can no longer be joined by an outcome still to come.
        let window = JOIN_WINDOW.as_millis() as i64;
        while let Some((at, r)) = self.requests_in_order.front() {
            if *at >= d.decided_at_ms - window {
                break;
            }
            self.by_request.remove(r);
            self.requests_in_order.pop_front();
        }
    }

    /// The outcomes settled so far, in time order (each taken once).
    pub fn settled(&mut self) -> impl Iterator<Item = JoinedOutcome> + '_ {
        self.settled.drain(..)
    }

    /// Settles the outcomes every decision of which has been seen: all of them once the log has ended.
    pub fn finish(mut self) -> impl Iterator<Item = JoinedOutcome> {
        self.settle_before(None);
        self.settled.into_iter()
    }

    fn settle_before(&mut self, before_ms: Option<i64>) {
        let window = JOIN_WINDOW.as_millis() as i64;
        while let Some(o) = self.pending.front() {
            if before_ms.is_some_and(|b| o.occurred_at_ms >= b) {
                break;
            }
            let o = self.pending.pop_front().expect("a front");
            let in_window =
                |d: &Found| d.at_ms <= o.occurred_at_ms && o.occurred_at_ms - d.at_ms <= window;
            let (joined_by, d) = match o.request_id.as_deref() {
                Some(r) => {
                    let states = self.by_request.get(r).map(Vec::as_slice).unwrap_or(&[]);
                    let own = states
                        .iter()
                        .find(|(v, _)| v.as_deref() == Some(o.vehicle_id.as_str()));
                    let single = (states.len() == 1).then(|| &states[0]);
                    match own.or(single).map(|(_, d)| d).filter(|d| in_window(d)) {
                        Some(d) => ("request_id", Some(d.clone())),
                        None => ("none", None),
                    }
                }
                None => match self.newest.get(&o.vehicle_id).filter(|d| in_window(d)) {
                    Some(d) => ("vehicle_time", Some(d.clone())),
                    None => ("none", None),
                },
            };
            self.settled.push_back(JoinedOutcome {
                occurred_at_ms: o.occurred_at_ms,
                reported_at_ms: o.reported_at_ms,
                minutes_after_decision: d
                    .as_ref()
                    .map(|d| (o.occurred_at_ms - d.at_ms) as f64 / 60_000.0),
                decision_at_ms: d.as_ref().map(|d| d.at_ms),
                decision_state_index: d.as_ref().map(|d| d.state_index),
                decision_request_id: d.map(|d| d.request_id),
                vehicle_id: o.vehicle_id,
                kind: o.kind,
                cell: o.cell,
                fare: o.fare,
                request_id: o.request_id,
                joined_by,
            });
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use cac_core::city::fixtures::tiny_city;

    fn input(kind: OutcomeKind, dt_secs: i64) -> OutcomeInput {
        OutcomeInput {
            vehicle_id: "v1".into(),
            kind,
            occurred_at: Utc::now() + chrono::Duration::seconds(dt_secs),
            row: Some(1),
            col: Some(2),
            fare: None,
            request_id: None,
        }
    }

    #[test]
    fn a_pickup_needs_its_cell_only_a_pickup_has_a_fare_and_old_outcomes_are_dropped() {
        let city = tiny_city();
        let week = Duration::from_secs(7 * 86_400);
        let check = |o: OutcomeInput| validate(&city, &[o], Utc::now(), week);
        let (rows, expired) = check(OutcomeInput {
            fare: Some(23.5),
            ..input(OutcomeKind::Pickup, -60)
        })
        .unwrap();
        assert_eq!((rows.len(), expired), (1, 0));
        assert_eq!(rows[0].cell, Some(city.cols + 2));
        assert_eq!(rows[0].kind, "pickup");
        let no_cell = OutcomeInput {
            row: None,
            col: None,
            ..input(OutcomeKind::Pickup, 0)
        };
        assert_eq!(check(no_cell).unwrap_err().field(), Some("outcomes[0].row"));
        let fare = OutcomeInput {
            fare: Some(3.0),
            ..input(OutcomeKind::Abandoned, 0)
        };
        assert_eq!(check(fare).unwrap_err().field(), Some("outcomes[0].fare"));
        let outside = OutcomeInput {
            row: Some(0),
            col: Some(city.cols as i64),
            ..input(OutcomeKind::ShiftEnded, 0)
        };
        assert_eq!(check(outside).unwrap_err().field(), Some("outcomes[0].row"));
        let half = OutcomeInput {
            row: None,
            ..input(OutcomeKind::Abandoned, 0)
        };
        assert_eq!(check(half).unwrap_err().field(), Some("outcomes[0].row"));
        let future = input(OutcomeKind::Abandoned, 120);
        assert_eq!(
            check(future).unwrap_err().field(),
            Some("outcomes[0].occurred_at")
        );
        let long_id = OutcomeInput {
            vehicle_id: "x".repeat(MAX_ID_BYTES + 1),
            ..input(OutcomeKind::Abandoned, 0)
        };
        assert_eq!(
            check(long_id).unwrap_err().field(),
            Some("outcomes[0].vehicle_id")
        );
        let (rows, expired) = check(input(OutcomeKind::Abandoned, -8 * 86_400)).unwrap();
        assert_eq!((rows.len(), expired), (0, 1));
    }

    fn decision(at: i64, request: &str, index: u32, vehicle: &str) -> DecisionRow {
        let mut d = crate::store::decisions::tests::row(at, request, Some(vehicle));
        d.state_index = index;
        d
    }

    fn outcome(at: i64, vehicle: &str, request: Option<&str>) -> OutcomeRow {
        OutcomeRow {
            reported_at_ms: at + 1000,
            occurred_at_ms: at,
            vehicle_id: vehicle.into(),
            kind: "pickup".into(),
            request_id: request.map(str::to_string),
            cell: Some(7),
            fare: Some(20.0),
        }
    }

    #[test]
    fn an_outcome_joins_its_named_request_else_the_vehicle_s_newest_decision_in_the_window() {
        let min = 60_000;
        let log = [
            decision(0, "r1", 0, "a"),
            decision(0, "r1", 1, "b"),
            decision(5 * min, "r2", 0, "a"),
            decision(10 * min, "r3", 0, "a"),
        ];
        let joined = join(
            &log,
            &[
                // Named: the state of the same vehicle in a batch of two.
                outcome(12 * min, "b", Some("r1")),
                // Unnamed: the newest of a's decisions at or before 7 minutes is r2.
                outcome(7 * min, "a", None),
                // Too long after b's only decision.
                outcome(45 * min, "b", None),
                // A named request the log does not hold is not guessed at.
                outcome(11 * min, "a", Some("gone")),
            ],
        );
        let got: Vec<_> = joined
            .iter()
            .map(|j| {
                (
                    j.joined_by,
                    j.decision_request_id.as_deref(),
                    j.decision_state_index,
                )
            })
            .collect();
        assert_eq!(
            got,
            [
                ("request_id", Some("r1"), Some(1)),
                ("vehicle_time", Some("r2"), Some(0)),
                ("none", None, None),
                ("none", None, None),
            ]
        );
        assert_eq!(joined[1].minutes_after_decision, Some(2.0));
    }
}
