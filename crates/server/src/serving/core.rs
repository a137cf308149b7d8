//! The one request path behind every adapter (HTTP and gRPC alike): validate a vehicle's state, map it to
//! (cell, slot, day) with the city of the model that will answer, build its features from the traffic
//! snapshot, mask impossible moves, infer (the inference module decides inline or batched), and optionally
//! sample. Traffic ingest and readiness live here too; the model registry ([`crate::serving::models`]) owns the model.
use std::borrow::Cow;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

use chrono::{DateTime, Utc};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::features::events::EVENT_RETENTION;
use crate::features::snapshot::{FeatureSource, TrafficFeed, TrafficSnapshot};
use crate::features::static_rows::Built;
use crate::ops::clock::Clock;
use crate::ops::metrics;
use crate::serving::candidate::{self, Candidate, Role};
use crate::serving::decisions::DecisionLog;
pub use crate::serving::error::ServeError;
use crate::serving::fleet_claims::FleetClaims;
use crate::serving::inference::{ActiveModel, Inferred, StateInput};
pub use crate::serving::ingest::ObservationInput;
use crate::serving::ingest::{self, EventInput, IngestGate, IngestPermit};
use crate::serving::models::ModelRegistry;
use crate::serving::outcomes;
pub use crate::serving::outcomes::{OutcomeInput, OutcomeReceipt};
use crate::store::decisions::{DecisionRow, ShadowRow};
use crate::store::IngestOutcome;
use cac_core::action::{Action, NUM_ACTIONS};
use cac_core::city::{Cell, City, TimeSlot};

/// A vehicle's state as the adapters hand it over (already decoded from JSON or protobuf).
#[derive(Debug, Clone)]
pub struct StateQuery {
    pub lat: f64,
    pub lng: f64,
    pub time: DateTime<Utc>,
    pub sample: bool,
    pub seed: Option<u64>,
    /// Who asks (kept in the decision log; a canary share will be sticky by it).
    pub vehicle_id: Option<String>,
}

/// The last second of year 9999 (as far as RFC 3339 goes): the latest unix time a request may name.
pub const MAX_UNIX_SECONDS: i64 = 253_402_300_799;

/// A request's unix seconds as a time, or a 422 naming `field` outside 1970 ..= [`MAX_UNIX_SECONDS`] (what
/// the OpenAPI document states, and the same on both transports).
pub fn time_of_unix(field: &str, secs: i64) -> Result<DateTime<Utc>, ServeError> {
    (0..=MAX_UNIX_SECONDS)
        .contains(&secs)
        .then(|| DateTime::<Utc>::from_timestamp(secs, 0))
        .flatten()
        .ok_or_else(|| {
            ServeError::bad(
                field,
                format!("unix seconds {secs} outside 0 ..= {MAX_UNIX_SECONDS}"),
            )
        })
}

impl StateQuery {
    /// The state at (`lat`, `lng`) and `time`, asking for the distribution only (no sampled action).
    pub fn unsampled(lat: f64, lng: f64, time: DateTime<Utc>) -> StateQuery {
        StateQuery {
            vehicle_id: None,
            lat,
            lng,
            time,
            sample: false,
            seed: None,
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
pub struct ActionProb {
    /// An action name (`Action::name`); borrowed, so a response allocates no names.
    #[schema(value_type = String)]
    pub action: Cow<'static, str>,
    pub prob: f32,
    /// Target cell id (`row * cols + col`), absent when the move leaves the grid.
    pub target_cell: Option<u32>,
    /// True when the move was masked because it leads into an inaccessible or out-of-grid cell.
    pub masked: bool,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
pub struct FeatureReport {
    /// Neighbourhood cells (of 25) without traffic data (outside the grid, or no live and no profile value).
    pub missing: u32,
    /// Neighbourhood cells whose live value was older than the live age limit and fell back to the profile.
    pub stale: u32,
    /// `live`, `profile`, `mixed` or `none`: what the neighbourhood's traffic values came from.
    pub source: FeatureSource,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
pub struct Decision {
    /// `name/version` of the model that computed this distribution.
    pub model_version: String,
    pub cell: u32,
    pub row: u32,
    pub col: u32,
    pub slot: u32,
    pub day: u32,
    pub actions: Vec<ActionProb>,
    /// The drawn move, when the request asked for one (its name in JSON, its index in protobuf).
    #[schema(value_type = Option<String>, example = "NE")]
    pub sampled_action: Option<Action>,
    pub features: FeatureReport,
}

/// A state ready for inference: the model that will answer it, its features (raw, before normalisation),
/// its action mask and what the features were built from.
#[derive(Debug, Clone)]
pub struct PreparedState {
    pub model: Arc<ActiveModel>,
    pub cell: Cell,
    pub time: TimeSlot,
    pub features: Vec<f32>,
    pub mask: [bool; NUM_ACTIONS],
    pub targets: [Option<u32>; NUM_ACTIONS],
    pub report: FeatureReport,
}

#[derive(Debug, Clone)]
pub struct CoreOptions {
    /// Mask moves that leave the grid or enter inaccessible cells (on by default).
    pub mask_actions: bool,
    pub request_timeout: Duration,
    pub max_states_per_request: usize,
    /// The vehicles answered are one fleet: distributions follow `cac_core::crowding` ([`FleetClaims`]).
    pub fleet_aware: bool,
}

/// What `/readyz` and gRPC health both report (one function decides: [`PolicyCore::readiness`]).
#[derive(Debug, Clone, Serialize, utoipa::ToSchema)]
pub struct Readiness {
    /// In rotation: a model serves and the inference thread runs, and the server is not draining.
    pub ready: bool,
    /// `ready`; `degraded` (still ready: serving on the last snapshot because the store cannot be read);
    /// `not_ready`; or `draining` (shutting down).
    pub status: ReadyStatus,
    pub model_version: String,
    pub city: String,
    pub store: String,
    pub store_error: Option<String>,
    /// Seconds since the traffic snapshot last refreshed from the store.
    pub snapshot_age_seconds: Option<f64>,
    /// Why the server is not ready or degraded (empty when ready).
    pub reasons: Vec<String>,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, utoipa::ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum ReadyStatus {
    Ready,
    Degraded,
    NotReady,
    Draining,
}

impl ReadyStatus {
    /// As it is written in JSON.
    pub fn as_str(self) -> &'static str {
        match self {
            ReadyStatus::Ready => "ready",
            ReadyStatus::Degraded => "degraded",
            ReadyStatus::NotReady => "not_ready",
            ReadyStatus::Draining => "draining",
        }
    }
}

pub struct PolicyCore {
    models: Arc<ModelRegistry>,
    traffic: Arc<TrafficFeed>,
    options: CoreOptions,
    ingest: IngestGate,
    /// Where served decisions go (`None`: `--no-decision-log`).
    decisions: Option<DecisionLog>,
    /// Set when shutdown begins: readiness turns false while requests are still served.
    draining: AtomicBool,
    /// The fleet's claims on cells, with `fleet_aware`.
    fleet: Option<FleetClaims>,
}

/// Maps a query to its cell and slot in `city`, or says which field is wrong.
/// The raw features of `cell` at `time` for `model` from `snapshot` (at server time `now_ms`), and what they
/// were built from: the one builder every request and the console's map go through. A live schema's profile
/// planes are the profile's alone (as trained), kept per time with the profile; its live planes read the
/// events before absolute slot `now` (`cac_core::live`), or read as unknown without one.
pub fn features_of(
    model: &ActiveModel,
    snapshot: &TrafficSnapshot,
    now_ms: i64,
    (cell, time, now): (Cell, TimeSlot, Option<i64>),
    features: &mut [f32],
) -> FeatureReport {
    let (schema, city) = (model.schema, &model.city);
    if !schema.is_live() {
        let view = snapshot.view(now_ms);
        let gaps = schema.build_raw(city, &view, cell, time, features);
        return FeatureReport {
            missing: gaps.missing,
            stale: view.stale(),
            source: view.source(),
        };
    }
    let rows = snapshot.profile().static_rows().at(city, schema, time);
    let built = rows.get(city, cell, || {
        let view = snapshot.profile_view(now_ms);
        let mut row = vec![0f32; schema.len()];
        let gaps = schema.build_raw(city, &view, cell, time, &mut row);
        Built {
            row: row.into(),
            gaps,
            source: view.source(),
        }
    });
    features.copy_from_slice(&built.row);
    if let Some(now) = now {
        schema.build_live_planes(city, &snapshot.events(now_ms), cell, now, features);
    }
    FeatureReport {
        missing: built.gaps.missing,
        stale: 0,
        source: built.source,
    }
}

pub fn locate(city: &City, q: &StateQuery) -> Result<(Cell, TimeSlot), ServeError> {
    for (field, v) in [("lat", q.lat), ("lng", q.lng)] {
        if !v.is_finite() {
            return Err(ServeError::bad(
                field,
                format!("{field} must be a finite number"),
            ));
        }
    }
    if !(-90.0..=90.0).contains(&q.lat) {
        return Err(ServeError::bad("lat", "lat must lie in [-90, 90]"));
    }
    if !(-180.0..=180.0).contains(&q.lng) {
        return Err(ServeError::bad("lng", "lng must lie in [-180, 180]"));
    }
    let cell = city.cell_at(q.lat, q.lng).ok_or_else(|| {
        ServeError::bad(
            "lat",
            format!(
                "({}, {}) lies outside the city {} that the model was trained for",
                q.lat, q.lng, city.name
            ),
        )
    })?;
    Ok((cell, city.time_slot(q.time)))
}

/// Allowed actions from `cell` (the MDP's rule, [`cac_core::mdp::allowed_actions`]) and each action's target
/// cell id.
pub fn action_mask(city: &City, cell: Cell) -> ([bool; NUM_ACTIONS], [Option<u32>; NUM_ACTIONS]) {
    let mut target = [None; NUM_ACTIONS];
    for a in Action::ALL {
        target[a.index()] = city.step(cell, a).map(|c| city.cell_id(c));
    }
    (cac_core::mdp::allowed_actions(city, cell), target)
}

/// A state in an inaccessible cell whose in-grid neighbours are all inaccessible (the middle of the sea) has
/// no allowed action: an error that says so, rather than a distribution over moves that are all masked.
fn some_action_allowed(
    q: &StateQuery,
    cell: Cell,
    mask: &[bool; NUM_ACTIONS],
) -> Result<(), ServeError> {
    if mask.iter().any(|&allowed| allowed) {
        return Ok(());
    }
    Err(ServeError::bad(
        "lat",
        format!(
            "({}, {}) lies in cell (row {}, col {}), which is inaccessible and has no accessible neighbour: \
             no action is allowed there",
            q.lat, q.lng, cell.row, cell.col
        ),
    ))
}

impl PolicyCore {
    pub fn new(
        models: Arc<ModelRegistry>,
        traffic: Arc<TrafficFeed>,
        options: CoreOptions,
        ingest: IngestGate,
        decisions: Option<DecisionLog>,
    ) -> PolicyCore {
        let fleet = options.fleet_aware.then(FleetClaims::default);
        PolicyCore {
            fleet,
            models,
            traffic,
            options,
            ingest,
            decisions,
            draining: AtomicBool::new(false),
        }
    }

    /// Reports not ready from now on (shutdown's drain window), while requests are still answered.
    pub fn start_draining(&self) {
        self.draining.store(true, Ordering::Release);
    }

    /// The model new requests are admitted under.
    pub fn active_model(&self) -> Arc<ActiveModel> {
        self.models.active()
    }

    /// The registry that owns the active model (the admin API's).
    pub fn models(&self) -> &Arc<ModelRegistry> {
        &self.models
    }

    pub fn options(&self) -> &CoreOptions {
        &self.options
    }

    /// The server's clock (`ops::clock`): the wall clock, or a simulation's.
    pub fn clock(&self) -> &Clock {
        self.traffic.clock()
    }

    pub fn traffic(&self) -> &Arc<TrafficFeed> {
        &self.traffic
    }

    /// Locates a query, builds its raw features from the current snapshot with the active model's city and
    /// computes its mask. What is built here is exactly what the model is fed.
    pub fn prepare(&self, q: &StateQuery) -> Result<PreparedState, ServeError> {
        self.prepare_with(q, self.models.candidate().as_deref())
    }

    /// [`PolicyCore::prepare`] under `candidate` (read once per request): the canary answers `q` when its
    /// vehicle falls in the canary's share, else the live model does.
    fn prepare_with(
        &self,
        q: &StateQuery,
        candidate: Option<&Candidate>,
    ) -> Result<PreparedState, ServeError> {
        let model = match candidate {
            Some(c) if c.answers(q.vehicle_id.as_deref()) => c.model.clone(),
            _ => self.active_model(),
        };
        let (cell, time) = locate(&model.city, q)?;
        let snapshot = self.traffic.snapshot();
        let now_ms = self.clock().now_ms();
        let city = &model.city;
        let mut features = vec![0f32; model.schema.len()];
        let now = Some(city.absolute_slot(q.time));
        let report = features_of(&model, &snapshot, now_ms, (cell, time, now), &mut features);
        let (mask, targets) = action_mask(city, cell);
        if self.options.mask_actions {
            some_action_allowed(q, cell, &mask)?;
        }
        metrics::features(report.missing, report.stale, report.source);
        Ok(PreparedState {
            model,
            cell,
            time,
            features,
            mask,
            targets,
            report,
        })
    }

    /// The raw (un-normalised) feature vector the server would feed the model for `q`, and its report.
    pub fn raw_features(&self, q: &StateQuery) -> Result<(Vec<f32>, FeatureReport), ServeError> {
        let p = self.prepare(q)?;
        Ok((p.features, p.report))
    }

    /// Infers the prepared states (their features move to the inference module; the decision needs the
    /// rest), inline or queued as the inference module decides.
    async fn infer(&self, prepared: &mut [PreparedState]) -> Result<Vec<Inferred>, ServeError> {
        let states = prepared
            .iter_mut()
            .map(|p| {
                let mask = self.options.mask_actions.then_some(p.mask);
                (p.model.clone(), std::mem::take(&mut p.features), mask)
            })
            .collect();
        let inference = self.models.inference();
        Ok(inference
            .infer(states, self.options.request_timeout)
            .await?)
    }

    fn decision(&self, q: &StateQuery, p: PreparedState, mut inferred: Inferred) -> Decision {
        let city = &p.model.city;
        // The move the vehicle is told: a draw when it asks for one, else the most likely.
        let tell = |probs: &[f32; NUM_ACTIONS]| {
            if !q.sample {
                return cac_core::policy::argmax(probs);
            }
            let u = match q.seed {
                Some(s) => cac_core::policy::seeded_uniform(s),
                None => ChaCha8Rng::from_os_rng().random::<f32>(),
            };
            cac_core::policy::sample_index(probs, u)
        };
        let told = match (&self.fleet, q.vehicle_id.as_deref()) {
            (Some(fleet), Some(vehicle)) => {
                let targets = cac_core::crowding::targets(city, p.cell);
                fleet.serve(
                    self.clock().now_ms(),
                    vehicle,
                    p.cell,
                    &targets,
                    &mut inferred.probs,
                    tell,
                )
            }
            _ => tell(&inferred.probs),
        };
        let sampled_action = q.sample.then(|| Action::ALL[told]);
        let masking = self.options.mask_actions;
        Decision {
            model_version: inferred.model_version,
            cell: city.cell_id(p.cell),
            row: p.cell.row,
            col: p.cell.col,
            slot: p.time.slot,
            day: p.time.day,
            actions: Action::ALL
                .iter()
                .map(|a| ActionProb {
                    action: Cow::Borrowed(a.name()),
                    prob: inferred.probs[a.index()],
                    target_cell: p.targets[a.index()],
                    masked: masking && !p.mask[a.index()],
                })
                .collect(),
            sampled_action,
            features: p.report,
        }
    }

    /// The decision for one state of request `request_id` (logged under that id).
    pub async fn decide(&self, q: &StateQuery, request_id: &str) -> Result<Decision, ServeError> {
        let candidate = self.models.candidate();
        let mut p = self.prepare_with(q, candidate.as_deref())?;
        let shadow = self.shadow_inputs(candidate.as_deref(), std::slice::from_ref(&p));
        let inferred = self.infer(std::slice::from_mut(&mut p)).await?;
        let one = inferred.into_iter().next().expect("one state inferred");
        let d = self.decision(q, p, one);
        if self.decisions.is_some() || shadow.is_some() {
            let row = self.log_row(request_id, 0, q, &d);
            self.after_answer(shadow, vec![row]);
        }
        Ok(d)
    }

    /// When `candidate` is a shadow, its inputs for `prepared` (the same features and masks; a shadow of
    /// another city is not compared), taken before inference consumes the features.
    fn shadow_inputs(
        &self,
        candidate: Option<&Candidate>,
        prepared: &[PreparedState],
    ) -> Option<Vec<StateInput>> {
        let c = candidate?;
        if c.role != Role::Shadow || prepared.iter().any(|p| p.model.city != c.model.city) {
            return None;
        }
        let masking = self.options.mask_actions;
        Some(
            prepared
                .iter()
                .map(|p| {
                    (
                        c.model.clone(),
                        p.features.clone(),
                        masking.then_some(p.mask),
                    )
                })
                .collect(),
        )
    }

    /// After the answer is built: with a shadow, a task scores the same states on it (off the response
    /// path), counts the comparison and logs the rows with both distributions; without one, the rows go
    /// to the log at once.
    fn after_answer(&self, shadow: Option<Vec<StateInput>>, rows: Vec<DecisionRow>) {
        let Some(inputs) = shadow else {
            if let Some(log) = &self.decisions {
                rows.into_iter().for_each(|r| log.record(r));
            }
            return;
        };
        let inference = self.models.inference().clone();
        let (log, timeout) = (self.decisions.clone(), self.options.request_timeout);
        let live: Vec<[f32; NUM_ACTIONS]> = rows.iter().map(|r| r.probs).collect();
        tokio::spawn(async move {
            let scored = inference.infer(inputs, timeout).await;
            let shadows = match scored {
                Ok(s) => s,
                Err(_) => {
                    (0..rows.len()).for_each(|_| metrics::shadow_skipped());
                    Vec::new()
                }
            };
            for (i, mut row) in rows.into_iter().enumerate() {
                if let Some(s) = shadows.get(i) {
                    candidate::record_comparison(&live[i], &s.probs);
                    let (_, version) = s
                        .model_version
                        .split_once('/')
                        .unwrap_or(("", &s.model_version));
                    row.shadow = Some(ShadowRow {
                        model_version: version.to_string(),
                        probs: s.probs,
                    });
                }
                if let Some(log) = &log {
                    log.record(row);
                }
            }
        });
    }

    /// A served decision as a decision-log row.
    fn log_row(&self, request_id: &str, index: usize, q: &StateQuery, d: &Decision) -> DecisionRow {
        let mut probs = [0f32; NUM_ACTIONS];
        for (p, a) in probs.iter_mut().zip(&d.actions) {
            *p = a.prob;
        }
        let action = d
            .sampled_action
            .map_or_else(|| cac_core::policy::argmax(&probs), |a| a.index());
        let (model_name, model_version) = d
            .model_version
            .split_once('/')
            .unwrap_or(("", &d.model_version));
        DecisionRow {
            decided_at_ms: self.clock().now_ms(),
            request_id: request_id.to_string(),
            state_index: index as u32,
            vehicle_id: q.vehicle_id.clone(),
            cell: d.cell,
            slot: d.slot,
            day: d.day,
            feature_source: d.features.source.as_str().to_string(),
            features_missing: d.features.missing,
            features_stale: d.features.stale,
            model_name: model_name.to_string(),
            model_version: model_version.to_string(),
            probs,
            action: action as u32,
            sampled: d.sampled_action.is_some(),
            propensity: probs[action],
            shadow: None,
        }
    }

    /// Several states at once (they join the same batches); all or nothing.
    pub async fn decide_many(
        &self,
        qs: &[StateQuery],
        request_id: &str,
    ) -> Result<Vec<Decision>, ServeError> {
        let limit = self.options.max_states_per_request;
        if qs.is_empty() {
            return Err(ServeError::bad("states", "at least one state is required"));
        }
        if qs.len() > limit {
            return Err(ServeError::TooLarge {
                field: "states".into(),
                message: format!("{} states in one request; the limit is {limit}", qs.len()),
            });
        }
        let candidate = self.models.candidate();
        let mut prepared = qs
            .iter()
            .enumerate()
            .map(|(i, q)| {
                self.prepare_with(q, candidate.as_deref())
                    .map_err(|e| e.within(&format!("states[{i}]")))
            })
            .collect::<Result<Vec<_>, _>>()?;
        let shadow = self.shadow_inputs(candidate.as_deref(), &prepared);
        let logged = self.decisions.is_some() || shadow.is_some();
        let inferred = self.infer(&mut prepared).await?;
        let mut rows = Vec::new();
        let decided = qs.iter().zip(prepared).zip(inferred).enumerate();
        let decisions = decided
            .map(|(k, ((q, p), i))| {
                let d = self.decision(q, p, i);
                if logged {
                    rows.push(self.log_row(request_id, k, q, &d));
                }
                d
            })
            .collect();
        if logged {
            self.after_answer(shadow, rows);
        }
        Ok(decisions)
    }

    /// The most states and observations one request may carry (the OpenAPI document states them).
    pub fn request_limits(&self) -> (usize, usize) {
        (self.options.max_states_per_request, self.ingest.max_batch())
    }

    /// Refuses an ingest request before its body is read when its credential is wrong.
    pub fn authenticate_ingest(
        &self,
        authorization: Option<&str>,
    ) -> Result<IngestPermit, ServeError> {
        self.ingest.authenticate(authorization)
    }

    /// Writes live observations of an authenticated request, after the gate ([`IngestGate::admit`]: batch
    /// size and rate) and validation against the active model's city and the profile's bounds
    /// ([`ingest::validate`]); idempotent, an older event never overwrites a newer one. Then asks the
    /// snapshot to refresh.
    pub async fn ingest(
        &self,
        permit: IngestPermit,
        obs: &[ObservationInput],
        events: &[EventInput],
    ) -> Result<IngestOutcome, ServeError> {
        self.ingest.admit(&permit, obs.len() + events.len())?;
        let model = self.active_model();
        let snapshot = self.traffic.snapshot();
        let now = self.clock().now();
        let (rows, expired) = ingest::validate(
            &model.city,
            snapshot.profile().bounds(),
            obs,
            now,
            self.traffic.retention(),
        )?;
        let (event_rows, events_expired) =
            ingest::validate_events(&model.city, events, now, EVENT_RETENTION)?;
        let unavailable = |e: crate::store::StoreError| ServeError::Unavailable(e.to_string());
        let mut outcome = if rows.is_empty() {
            IngestOutcome::default()
        } else {
            self.traffic
                .store()
                .upsert_live_received(&rows, now.timestamp_millis())
                .await
                .map_err(unavailable)?
        };
        outcome.ignored_expired = expired;
        if !event_rows.is_empty() {
            let written = self
                .traffic
                .store()
                .insert_events(&event_rows, now.timestamp_millis())
                .await
                .map_err(unavailable)? as u32;
            outcome.events_accepted = written;
            outcome.events_ignored_duplicate = event_rows.len() as u32 - written;
        }
        outcome.events_ignored_expired = events_expired;
        metrics::traffic_ingested(outcome.accepted, outcome.ignored_older + expired);
        metrics::events_ingested(
            outcome.events_accepted,
            outcome.events_ignored_duplicate + events_expired,
        );
        self.traffic.poke();
        Ok(outcome)
    }

    /// Stores outcomes of an authenticated request, after the gate ([`IngestGate::admit_outcomes`]) and
    /// validation against the active model's city ([`outcomes::validate`]). Refused while the decision log
    /// is off: an outcome is kept only to be joined to the decision it follows.
    pub async fn report_outcomes(
        &self,
        permit: IngestPermit,
        reported: &[OutcomeInput],
    ) -> Result<OutcomeReceipt, ServeError> {
        let log = self.decisions.as_ref().ok_or_else(|| {
            ServeError::Forbidden(
                "outcomes are joined to the decision log, which is off on this server (--no-decision-log)"
                    .into(),
            )
        })?;
        self.ingest.admit_outcomes(&permit, reported.len())?;
        let city = &self.active_model().city;
        let (rows, expired) =
            outcomes::validate(city, reported, self.clock().now(), log.retention())?;
        if !rows.is_empty() {
            self.traffic
                .store()
                .insert_outcomes(&rows)
                .await
                .map_err(|e| ServeError::Unavailable(e.to_string()))?;
        }
        metrics::outcomes_reported(rows.len(), expired);
        Ok(OutcomeReceipt {
            accepted: rows.len() as u32,
            ignored_expired: expired,
        })
    }

    /// Ready when a model serves, the inference thread runs and the server is not draining; degraded
    /// (and still ready) when the store does not answer within a second or the last refresh failed, so a
    /// store outage keeps every replica serving its last snapshot instead of taking them all out of rotation.
    pub async fn readiness(&self) -> Readiness {
        let model = self.active_model();
        let store = self.traffic.store();
        let ping = match tokio::time::timeout(Duration::from_secs(1), store.ping()).await {
            Ok(Ok(())) => None,
            Ok(Err(e)) => Some(e.to_string()),
            Err(_) => Some("store did not answer within 1 s".to_string()),
        };
        let feed = self.traffic.health();
        let store_error = ping.or(feed.last_error);
        let mut reasons = Vec::new();
        if !self.models.inference().is_alive() {
            reasons.push("the inference thread has stopped".to_string());
        }
        let draining = self.draining.load(Ordering::Acquire);
        if draining {
            reasons.push("shutting down".to_string());
        }
        let ready = reasons.is_empty();
        if let Some(e) = &store_error {
            reasons.push(format!("serving the last traffic snapshot: {e}"));
        }
        let status = match (ready, draining, store_error.is_some()) {
            (true, _, false) => ReadyStatus::Ready,
            (true, _, true) => ReadyStatus::Degraded,
            (false, true, _) => ReadyStatus::Draining,
            (false, false, _) => ReadyStatus::NotReady,
        };
        metrics::degraded(status == ReadyStatus::Degraded);
        Readiness {
            ready,
            status,
            model_version: model.label(),
            city: model.city.name.clone(),
            store: store.backend().into(),
            store_error,
            snapshot_age_seconds: feed.last_ok.map(|t| t.elapsed().as_secs_f64()),
            reasons,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use cac_core::city::fixtures::tiny_city_blocking;

    /// The 4 x 5 test city with the 3 x 3 block around (1, 1) inaccessible.
    fn city_with_a_lake() -> City {
        tiny_city_blocking(vec![0, 1, 2, 5, 6, 7, 10, 11, 12])
    }

    fn query_at(city: &City, cell: Cell) -> StateQuery {
        let (lat, lng) = city.cell_center(cell);
        StateQuery::unsampled(lat, lng, Utc::now())
    }

    #[test]
    fn a_cell_with_no_allowed_action_is_refused_and_its_shore_is_served() {
        let city = city_with_a_lake();
        let middle = Cell { row: 1, col: 1 };
        let (mask, _) = action_mask(&city, middle);
        assert!(mask.iter().all(|&allowed| !allowed));
        let err = some_action_allowed(&query_at(&city, middle), middle, &mask).unwrap_err();
        assert_eq!(err.field(), Some("lat"));
        assert!(err.to_string().contains("no accessible neighbour"), "{err}");
        // In the lake but at its shore: the moves onto land are allowed, STAY and PICKUP are not.
        let shore = Cell { row: 2, col: 2 };
        let (mask, _) = action_mask(&city, shore);
        let allowed: Vec<&str> = Action::ALL
            .iter()
            .filter(|a| mask[a.index()])
            .map(|a| a.name())
            .collect();
        assert_eq!(allowed, ["N", "NE", "E", "SE", "NW"]);
        assert!(some_action_allowed(&query_at(&city, shore), shore, &mask).is_ok());
    }
}
