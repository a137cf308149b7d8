//! Live traffic ingestion, the server's one write path: who may write (the ingest credential; without one
//! configured ingestion is off), how much (a batch limit and a token bucket in observations and events per
//! second), and what (a cell of the grid, an event time at most [`MAX_FUTURE_SKEW`] ahead and within the
//! retention, every observation channel within its [`TrafficBounds`], a vehicle id on every vacancy).
use std::num::NonZeroU32;
use std::time::Duration;

use chrono::{DateTime, Utc};
use governor::{DefaultDirectRateLimiter, Quota, RateLimiter};

use crate::features::bounds::TrafficBounds;
use crate::ops::auth::{Credential, Secret};
use crate::serving::error::ServeError;
use crate::store::events::EventRow;
use crate::store::LiveRow;
use cac_core::city::City;
use cac_core::features::TRAFFIC_CHANNELS;
use cac_core::live::EventKind;

/// Event times further ahead of the server clock than this are refused: a forged future event would
/// otherwise shadow real data for its whole slot.
pub const MAX_FUTURE_SKEW: Duration = Duration::from_secs(60);

/// One live observation as the adapters decode it (the time already parsed).
#[derive(Debug, Clone)]
pub struct ObservationInput {
    pub row: i64,
    pub col: i64,
    pub event_time: DateTime<Utc>,
    /// demand, volume, speed_kmh, wait_minutes; `None` = not observed.
    pub values: [Option<f64>; TRAFFIC_CHANNELS],
}

/// The longest vehicle id an event may name (as the decision log's and the outcomes' ids).
pub const MAX_VEHICLE_ID_BYTES: usize = 128;

/// One live event as the adapters decode it (`cac_core::live`).
#[derive(Debug, Clone)]
pub struct EventInput {
    pub kind: EventKind,
    pub row: i64,
    pub col: i64,
    pub event_time: DateTime<Utc>,
    /// Required for a vacancy (supply counts each vehicle once per slot); optional otherwise.
    pub vehicle_id: Option<String>,
}

/// Proof that a request's ingest credential was checked: made only by [`IngestGate::authenticate`], and
/// what [`IngestGate::admit`] takes, so a credential is checked once per request and never skipped.
#[derive(Debug)]
pub struct IngestPermit(());

/// Who may ingest and how fast. Traffic observations and outcomes (`serving::outcomes`) share the
/// credential and the batch limit, each with a token bucket of its own, so one cannot starve the other.
pub struct IngestGate {
    credential: Option<Credential>,
    observations: DefaultDirectRateLimiter,
    outcomes: DefaultDirectRateLimiter,
    max_batch: usize,
}

impl IngestGate {
    /// `rate` observations (and as many outcomes) per second, in bursts of up to one full batch of
    /// `max_batch`.
    pub fn new(secret: Option<&Secret>, rate: u32, max_batch: usize) -> IngestGate {
        let per_second = NonZeroU32::new(rate.max(1)).unwrap();
        let burst = NonZeroU32::new(max_batch.clamp(1, u32::MAX as usize) as u32).unwrap();
        let bucket = || RateLimiter::direct(Quota::per_second(per_second).allow_burst(burst));
        IngestGate {
            credential: secret.map(Credential::new),
            observations: bucket(),
            outcomes: bucket(),
            max_batch,
        }
    }

    /// Whether `authorization` (an HTTP header or gRPC metadata value) may ingest: refused when ingestion is
    /// off or the credential is missing or wrong.
    pub fn authenticate(&self, authorization: Option<&str>) -> Result<IngestPermit, ServeError> {
        let credential = self.credential.as_ref().ok_or_else(|| {
            ServeError::Forbidden(
                "traffic ingestion is disabled on this server: set CAC_INGEST_TOKEN (or CAC_INGEST_TOKEN_FILE)"
                    .into(),
            )
        })?;
        credential
            .check(authorization)
            .map(|()| IngestPermit(()))
            .map_err(ServeError::Unauthenticated)
    }

    /// The most observations one request may carry.
    pub fn max_batch(&self) -> usize {
        self.max_batch
    }

    /// Admits a batch of `n` observations of an authenticated request, or says why not: empty, too large,
    /// or over the rate.
    pub fn admit(&self, _: &IngestPermit, n: usize) -> Result<(), ServeError> {
        self.admit_on(&self.observations, "observations", n)
    }

    /// [`IngestGate::admit`] for a batch of `n` outcomes, on the outcomes' own bucket.
    pub fn admit_outcomes(&self, _: &IngestPermit, n: usize) -> Result<(), ServeError> {
        self.admit_on(&self.outcomes, "outcomes", n)
    }

    fn admit_on(
        &self,
        bucket: &DefaultDirectRateLimiter,
        field: &str,
        n: usize,
    ) -> Result<(), ServeError> {
        if n == 0 {
            return Err(ServeError::bad(
                field,
                format!("at least one entry of {field} is required"),
            ));
        }
        if n > self.max_batch {
            return Err(ServeError::TooLarge {
                field: field.into(),
                message: format!(
                    "{n} {field} in one request; the limit is {}",
                    self.max_batch
                ),
            });
        }
        let cells = NonZeroU32::new(n as u32).expect("n > 0");
        match bucket.check_n(cells) {
            Ok(Ok(())) => Ok(()),
            _ => Err(ServeError::RateLimited("ingest")),
        }
    }
}

/// The rows of a batch, or the first observation field that is wrong. Events older than `retention` are
/// dropped (they could never be served) and counted in the second value.
pub fn validate(
    city: &City,
    bounds: &TrafficBounds,
    obs: &[ObservationInput],
    now: DateTime<Utc>,
    retention: Duration,
) -> Result<(Vec<LiveRow>, u32), ServeError> {
    let oldest_kept = now - retention;
    let mut rows = Vec::with_capacity(obs.len());
    let mut expired = 0;
    for (i, o) in obs.iter().enumerate() {
        let at = |f: &str| format!("observations[{i}].{f}");
        let (row, col) = grid_cell(city, o.row, o.col, &at)?;
        not_ahead(o.event_time, now, at("event_time"))?;
        let mut values = [None; TRAFFIC_CHANNELS];
        for (ch, v) in o.values.iter().enumerate() {
            if let Some(v) = *v {
                let name = cac_core::features::TRAFFIC_NAMES[ch];
                values[ch] = Some(
                    bounds
                        .check(row, col, ch, v)
                        .map_err(|m| ServeError::bad(at(name), m))?,
                );
            }
        }
        if values.iter().all(Option::is_none) {
            return Err(ServeError::bad(
                at("demand"),
                "an observation needs at least one of demand, volume, speed_kmh, wait_minutes",
            ));
        }
        if o.event_time < oldest_kept {
            expired += 1;
            continue;
        }
        let t = city.time_slot(o.event_time);
        rows.push(LiveRow {
            row,
            col,
            slot: t.slot,
            day: t.day,
            event_time_ms: o.event_time.timestamp_millis(),
            values,
        });
    }
    Ok((rows, expired))
}

/// Refuses a reported time (the field `field`) more than [`MAX_FUTURE_SKEW`] ahead of the server clock `now`:
/// the rule of observations, events and outcomes alike.
pub fn not_ahead(time: DateTime<Utc>, now: DateTime<Utc>, field: String) -> Result<(), ServeError> {
    if time <= now + MAX_FUTURE_SKEW {
        return Ok(());
    }
    Err(ServeError::bad(
        field,
        format!(
            "{} lies more than {} s ahead of the server clock",
            time.to_rfc3339(),
            MAX_FUTURE_SKEW.as_secs()
        ),
    ))
}

/// The grid cell of a report, or the field that is wrong (`at` names a field of the report).
fn grid_cell(
    city: &City,
    row: i64,
    col: i64,
    at: &dyn Fn(&str) -> String,
) -> Result<(u32, u32), ServeError> {
    if row < 0 || row >= city.rows as i64 {
        return Err(ServeError::bad(
            at("row"),
            format!("row {row} outside the {}-row grid", city.rows),
        ));
    }
    if col < 0 || col >= city.cols as i64 {
        return Err(ServeError::bad(
            at("col"),
            format!("col {col} outside the {}-column grid", city.cols),
        ));
    }
    Ok((row as u32, col as u32))
}

/// The store rows of a batch's events, or the first field that is wrong. Events older than `retention` (no
/// window reaches them) are dropped and counted in the second value.
pub fn validate_events(
    city: &City,
    events: &[EventInput],
    now: DateTime<Utc>,
    retention: Duration,
) -> Result<(Vec<EventRow>, u32), ServeError> {
    let oldest_kept = now - retention;
    let mut rows = Vec::with_capacity(events.len());
    let mut expired = 0;
    for (i, e) in events.iter().enumerate() {
        let at = |f: &str| format!("events[{i}].{f}");
        let (row, col) = grid_cell(city, e.row, e.col, &at)?;
        not_ahead(e.event_time, now, at("event_time"))?;
        let vehicle = e.vehicle_id.clone().unwrap_or_default();
        if vehicle.len() > MAX_VEHICLE_ID_BYTES {
            return Err(ServeError::bad(
                at("vehicle_id"),
                format!("a vehicle id is at most {MAX_VEHICLE_ID_BYTES} bytes"),
            ));
        }
        if e.kind == EventKind::Vacant && vehicle.is_empty() {
            return Err(ServeError::bad(
                at("vehicle_id"),
                "a vacant event names its vehicle: supply counts each vehicle once per slot",
            ));
        }
        if e.event_time < oldest_kept {
            expired += 1;
            continue;
        }
        rows.push(EventRow {
            kind: e.kind,
            row,
            col,
            event_time_ms: e.event_time.timestamp_millis(),
            vehicle_id: vehicle,
            slot: city.absolute_slot(e.event_time),
        });
    }
    Ok((rows, expired))
}

#[cfg(test)]
mod tests {
    use super::*;
    use cac_core::city::fixtures::tiny_city;

    #[test]
    fn events_need_a_grid_cell_a_past_time_and_a_vehicle_when_vacant() {
        let city = tiny_city();
        let hour = Duration::from_secs(3600);
        let ev = |kind, row, dt: i64, vehicle: Option<&str>| EventInput {
            kind,
            row,
            col: 1,
            event_time: Utc::now() + chrono::Duration::seconds(dt),
            vehicle_id: vehicle.map(String::from),
        };
        let check = |e: EventInput| validate_events(&city, &[e], Utc::now(), hour);
        let field = |e: EventInput| check(e).unwrap_err().field().map(String::from);
        assert_eq!(
            field(ev(EventKind::Pickup, -1, 0, None)).as_deref(),
            Some("events[0].row")
        );
        assert_eq!(
            field(ev(EventKind::Pickup, 1, 120, None)).as_deref(),
            Some("events[0].event_time")
        );
        assert_eq!(
            field(ev(EventKind::Vacant, 1, 0, None)).as_deref(),
            Some("events[0].vehicle_id")
        );
        let long = "v".repeat(MAX_VEHICLE_ID_BYTES + 1);
        assert_eq!(
            field(ev(EventKind::Dropoff, 1, 0, Some(&long))).as_deref(),
            Some("events[0].vehicle_id")
        );
        let (rows, expired) = check(ev(EventKind::Vacant, 1, -30, Some("taxi-7"))).unwrap();
        assert_eq!((rows.len(), expired), (1, 0));
        assert_eq!(
            rows[0].slot,
            city.absolute_slot(Utc::now() - chrono::Duration::seconds(30))
        );
        let (rows, expired) = check(ev(EventKind::Pickup, 1, -7200, None)).unwrap();
        assert_eq!((rows.len(), expired), (0, 1));
    }

    fn obs(dt_secs: i64, demand: f64) -> ObservationInput {
        ObservationInput {
            row: 1,
            col: 1,
            event_time: Utc::now() + chrono::Duration::seconds(dt_secs),
            values: [Some(demand), None, None, None],
        }
    }

    #[test]
    fn hostile_values_future_events_and_expired_events_are_handled() {
        let city = tiny_city();
        let b = TrafficBounds::default();
        let week = Duration::from_secs(7 * 86_400);
        let check = |o: ObservationInput| validate(&city, &b, &[o], Utc::now(), week);
        let e = check(obs(0, 3e38)).unwrap_err();
        assert_eq!(e.field(), Some("observations[0].demand"));
        let e = check(obs(120, 1.0)).unwrap_err();
        assert_eq!(e.field(), Some("observations[0].event_time"));
        assert!(check(obs(30, 1.0)).is_ok());
        let (rows, expired) = check(obs(-8 * 86_400, 1.0)).unwrap();
        assert_eq!((rows.len(), expired), (0, 1));
    }

    #[test]
    fn the_gate_is_off_without_a_token_and_rate_limits_with_one() {
        let off = IngestGate::new(None, 10, 5);
        assert!(matches!(
            off.authenticate(Some("Bearer anything-0123456789")),
            Err(ServeError::Forbidden(_))
        ));
        let secret = Secret::new("ingest-token-0123456789");
        let gate = IngestGate::new(Some(&secret), 10, 5);
        assert!(matches!(
            gate.authenticate(None),
            Err(ServeError::Unauthenticated(_))
        ));
        let permit = gate
            .authenticate(Some("Bearer ingest-token-0123456789"))
            .unwrap();
        assert!(matches!(
            gate.admit(&permit, 6),
            Err(ServeError::TooLarge { .. })
        ));
        // A burst of one full batch, then the bucket is empty.
        assert!(gate.admit(&permit, 5).is_ok());
        assert!(matches!(
            gate.admit(&permit, 5),
            Err(ServeError::RateLimited(_))
        ));
        // Outcomes have a bucket of their own: full observations leave them their burst.
        assert!(gate.admit_outcomes(&permit, 5).is_ok());
        assert!(matches!(
            gate.admit_outcomes(&permit, 1),
            Err(ServeError::RateLimited(_))
        ));
    }
}
