//! The live events table (migration 0006): the raw events schema v3's live windows count
//! (`cac_core::live`). Written per ingest request (one multi-row INSERT that skips an event the store already
//! holds, so a retried report counts once), read incrementally by write time into the snapshot, and deleted
//! once no window can reach them.
use futures::TryStreamExt;
use sqlx::Row;

use super::{Store, StoreError};
use cac_core::live::EventKind;

/// One live event as the store keeps it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct EventRow {
    pub kind: EventKind,
    pub row: u32,
    pub col: u32,
    pub event_time_ms: i64,
    /// '' when the reporter named no vehicle (a vacancy always names one).
    pub vehicle_id: String,
    /// The absolute slot of the event time (`cac_core::city::City::absolute_slot`).
    pub slot: i64,
}

/// The columns of `live_events`, in the order the insert binds them.
macro_rules! event_columns {
    () => {
        "kind, cell_row, cell_col, event_time_ms, vehicle_id, slot, received_ms"
    };
}

/// Rows per INSERT: 7 parameters a row, far below either backend's limit.
const CHUNK: usize = 1000;

macro_rules! insert_chunks {
    ($db:ty, $pool:expr, $rows:expr, $received:expr) => {{
        let mut tx = $pool.begin().await?;
        let mut written = 0u64;
        for chunk in $rows.chunks(CHUNK) {
            let mut q: sqlx::QueryBuilder<$db> = sqlx::QueryBuilder::new(concat!(
                "INSERT INTO live_events (",
                event_columns!(),
                ") "
            ));
            q.push_values(chunk, |mut b, r| {
                b.push_bind(r.kind.name())
                    .push_bind(r.row as i64)
                    .push_bind(r.col as i64)
                    .push_bind(r.event_time_ms)
                    .push_bind(r.vehicle_id.clone())
                    .push_bind(r.slot)
                    .push_bind($received);
            });
            q.push(" ON CONFLICT DO NOTHING");
            written += q.build().execute(&mut *tx).await?.rows_affected();
        }
        tx.commit().await?;
        written
    }};
}

macro_rules! event_of {
    ($r:expr) => {{
        let r = $r;
        let kind: String = r.try_get("kind")?;
        let clamp = |v: i64| v.clamp(0, u32::MAX as i64) as u32;
        let (row, col) = (clamp(r.try_get("cell_row")?), clamp(r.try_get("cell_col")?));
        let (event_time_ms, slot) = (r.try_get("event_time_ms")?, r.try_get("slot")?);
        let vehicle_id: String = r.try_get("vehicle_id")?;
        (
            EventKind::parse(&kind).map(|kind| EventRow {
                kind,
                row,
                col,
                event_time_ms,
                vehicle_id,
                slot,
            }),
            r.try_get::<i64, _>("received_ms")?,
        )
    }};
}

impl Store {
    /// Writes events received at `received_ms` in one transaction; returns how many were new (the rest the
    /// store already held).
    pub async fn insert_events(
        &self,
        rows: &[EventRow],
        received_ms: i64,
    ) -> Result<u64, StoreError> {
        Ok(match self {
            Store::Postgres(pool) => insert_chunks!(sqlx::Postgres, pool, rows, received_ms),
            Store::Sqlite(pool) => insert_chunks!(sqlx::Sqlite, pool, rows, received_ms),
        })
    }

    /// Events written at or after `since_ms`, with their write time. A row of a kind this build does not
    /// know (written by a newer server) is skipped.
    pub async fn load_events_received_since(
        &self,
        since_ms: i64,
    ) -> Result<Vec<(EventRow, i64)>, StoreError> {
        const SELECT: &str =
            "SELECT kind, CAST(cell_row AS BIGINT) AS cell_row, CAST(cell_col AS BIGINT) AS cell_col, \
             event_time_ms, vehicle_id, slot, received_ms FROM live_events WHERE received_ms >= ";
        let mut out = Vec::new();
        let mut keep = |(row, received): (Option<EventRow>, i64)| {
            if let Some(row) = row {
                out.push((row, received));
            }
        };
        match self {
            Store::Postgres(p) => {
                let sql = format!("{SELECT}$1");
                let mut rows = sqlx::query(&sql).bind(since_ms).fetch(p);
                while let Some(r) = rows.try_next().await? {
                    keep(event_of!(&r));
                }
            }
            Store::Sqlite(p) => {
                let sql = format!("{SELECT}?");
                let mut rows = sqlx::query(&sql).bind(since_ms).fetch(p);
                while let Some(r) = rows.try_next().await? {
                    keep(event_of!(&r));
                }
            }
        }
        Ok(out)
    }

    /// How many events were written at `from_ms ..= to_ms`: what a refresh compares with what it holds of
    /// that stretch before it reads it again (an index range count, far cheaper than the rows).
    pub async fn count_events_received_between(
        &self,
        from_ms: i64,
        to_ms: i64,
    ) -> Result<u64, StoreError> {
        const COUNT: &str = "SELECT COUNT(*) FROM live_events WHERE received_ms >= ";
        let n: i64 = match self {
            Store::Postgres(p) => {
                sqlx::query_scalar(&format!("{COUNT}$1 AND received_ms <= $2"))
                    .bind(from_ms)
                    .bind(to_ms)
                    .fetch_one(p)
                    .await?
            }
            Store::Sqlite(p) => {
                sqlx::query_scalar(&format!("{COUNT}? AND received_ms <= ?"))
                    .bind(from_ms)
                    .bind(to_ms)
                    .fetch_one(p)
                    .await?
            }
        };
        Ok(n as u64)
    }

    /// Deletes events older than `before_ms`; returns how many.
    pub async fn expire_events(&self, before_ms: i64) -> Result<u64, StoreError> {
        self.delete_before("live_events", "event_time_ms", before_ms)
            .await
    }
}
