//! The decision log as it leaves the server: the rows `cac-server decisions export` writes (JSON lines, CSV or
//! Parquet partitioned by day) and `cac-train prepare --decisions` / `cac-train ope --log` read back. One
//! definition of a row and of the Parquet schema, shared by the writer and the readers ([`parquet`]).
pub mod parquet;

use crate::action::NUM_ACTIONS;

/// One served state as the log keeps it (the server's store row, and what an export writes).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct DecisionRow {
    pub decided_at_ms: i64,
    pub request_id: String,
    /// The state's place in its request (0 for a single state).
    pub state_index: u32,
    pub vehicle_id: Option<String>,
    pub cell: u32,
    pub slot: u32,
    pub day: u32,
    pub feature_source: String,
    pub features_missing: u32,
    pub features_stale: u32,
    pub model_name: String,
    pub model_version: String,
    /// The served distribution, in action order.
    pub probs: [f32; NUM_ACTIONS],
    /// The move the vehicle was told: the sampled one when `sampled`, else the most likely.
    pub action: u32,
    pub sampled: bool,
    /// `probs[action]`.
    pub propensity: f32,
    /// The shadow's distribution of the same state, when a shadow scored it.
    pub shadow: Option<ShadowRow>,
}

/// A shadow model's answer to a logged state.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ShadowRow {
    pub model_version: String,
    pub probs: [f32; NUM_ACTIONS],
}

/// An outcome with the decision it follows, as `cac-server decisions export --outcomes` writes it.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct JoinedOutcome {
    pub occurred_at_ms: i64,
    pub reported_at_ms: i64,
    pub vehicle_id: String,
    pub kind: String,
    pub cell: Option<u32>,
    pub fare: Option<f64>,
    pub request_id: Option<String>,
    /// How the decision was found: `request_id`, `vehicle_time`, or `none` (no decision of the vehicle in
    /// the window, or the named request is not in the log).
    pub joined_by: &'static str,
    pub decision_request_id: Option<String>,
    pub decision_state_index: Option<u32>,
    pub decision_at_ms: Option<i64>,
    /// Minutes from the decision to the outcome.
    pub minutes_after_decision: Option<f64>,
}

/// How long before an outcome its decision may be: a vehicle that seeks asks every step (5 minutes), so an
/// older decision is not the one that led to it. The export's join and the trainer's readers both rely on it.
pub const JOIN_WINDOW_MS: i64 = 30 * 60 * 1000;

/// The ways an outcome is joined ([`JoinedOutcome::joined_by`]).
pub const JOINED_BY: [&str; 3] = ["request_id", "vehicle_time", "none"];

/// The columns of a decision in a flat export (CSV, Parquet): [`DecisionRow`]'s fields with `probs` spread
/// over `p0` .. `p9` and a shadow's over `shadow_model_version`, `s0` .. `s9`.
pub fn decision_columns() -> Vec<String> {
    let mut h: Vec<String> = [
        "decided_at_ms",
        "request_id",
        "state_index",
        "vehicle_id",
        "cell",
        "slot",
        "day",
        "feature_source",
        "features_missing",
        "features_stale",
        "model_name",
        "model_version",
    ]
    .map(String::from)
    .to_vec();
    h.extend((0..NUM_ACTIONS).map(|i| format!("p{i}")));
    h.extend(["action", "sampled", "propensity", "shadow_model_version"].map(String::from));
    h.extend((0..NUM_ACTIONS).map(|i| format!("s{i}")));
    h
}
