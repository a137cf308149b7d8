//! The outcomes table (migration 0005): what followed a served decision. Low volume next to the decision log,
//! so a report is written on its request (one multi-row INSERT), read in time order for export and deleted
//! by age with the decision log's retention.
use futures::TryStreamExt;
use sqlx::Row;

use super::days::{self, Expired};
use super::{Store, StoreError};

/// One reported outcome as the store keeps it.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct OutcomeRow {
    /// Server clock when the report arrived.
    pub reported_at_ms: i64,
    /// When it happened (the reporter's event time).
    pub occurred_at_ms: i64,
    pub vehicle_id: String,
    /// `pickup`, `abandoned` or `shift_ended`.
    pub kind: String,
    /// The request of the decision it follows, when the reporter kept it.
    pub request_id: Option<String>,
    /// Where it happened, `row * cols + col`.
    pub cell: Option<u32>,
    /// A pickup's fare.
    pub fare: Option<f64>,
}

/// The columns of `outcomes`, in the order the insert binds them.
macro_rules! outcome_columns {
    () => {
        "reported_at_ms, occurred_at_ms, vehicle_id, kind, request_id, cell, fare"
    };
}

/// One multi-row INSERT per chunk through sqlx's `QueryBuilder` (its placeholders are the dialect's),
/// binding each row's values in `outcome_columns!` order: the one place that order is written.
macro_rules! insert_chunks {
    ($db:ty, $pool:expr, $rows:expr) => {{
        let mut tx = $pool.begin().await?;
        for chunk in $rows.chunks(CHUNK) {
            let mut q: sqlx::QueryBuilder<$db> = sqlx::QueryBuilder::new(concat!(
                "INSERT INTO outcomes (",
                outcome_columns!(),
                ") "
            ));
            q.push_values(chunk, |mut b, r| {
                b.push_bind(r.reported_at_ms)
                    .push_bind(r.occurred_at_ms)
                    .push_bind(r.vehicle_id.clone())
                    .push_bind(r.kind.clone())
                    .push_bind(r.request_id.clone())
                    .push_bind(r.cell.map(i64::from))
                    .push_bind(r.fare);
            });
            q.build().execute(&mut *tx).await?;
        }
        tx.commit().await?;
    }};
}

macro_rules! outcome_of {
    ($r:expr) => {{
        let r = $r;
        OutcomeRow {
            reported_at_ms: r.try_get("reported_at_ms")?,
            occurred_at_ms: r.try_get("occurred_at_ms")?,
            vehicle_id: r.try_get("vehicle_id")?,
            kind: r.try_get("kind")?,
            request_id: r.try_get("request_id")?,
            cell: r
                .try_get::<Option<i64>, _>("cell")?
                .map(|c| c.clamp(0, u32::MAX as i64) as u32),
            fare: r.try_get("fare")?,
        }
    }};
}

/// Rows per INSERT: far below either backend's parameter limit (SQLite 32,766, PostgreSQL 65,535).
const CHUNK: usize = 1000;

impl Store {
    /// Writes reported outcomes in one transaction.
    pub async fn insert_outcomes(&self, rows: &[OutcomeRow]) -> Result<(), StoreError> {
        match self {
            Store::Postgres(pool) => {
                days::ensure_days(pool, "outcomes", rows.iter().map(|r| r.occurred_at_ms)).await?;
                insert_chunks!(sqlx::Postgres, pool, rows)
            }
            Store::Sqlite(pool) => insert_chunks!(sqlx::Sqlite, pool, rows),
        }
        Ok(())
    }

    /// Outcomes that occurred at or after `since_ms` and before `until_ms`, oldest first.
    pub async fn outcomes_between(
        &self,
        since_ms: i64,
        until_ms: i64,
    ) -> Result<Vec<OutcomeRow>, StoreError> {
        const SELECT: &str =
            "SELECT reported_at_ms, occurred_at_ms, vehicle_id, kind, request_id, \
             CAST(cell AS BIGINT) AS cell, fare FROM outcomes WHERE occurred_at_ms >= {a} AND \
             occurred_at_ms < {b} ORDER BY occurred_at_ms, vehicle_id";
        let mut out = Vec::new();
        match self {
            Store::Postgres(p) => {
                let sql = SELECT.replace("{a}", "$1").replace("{b}", "$2");
                let mut rows = sqlx::query(&sql).bind(since_ms).bind(until_ms).fetch(p);
                while let Some(r) = rows.try_next().await? {
                    out.push(outcome_of!(&r));
                }
            }
            Store::Sqlite(p) => {
                let sql = SELECT.replace("{a}", "?").replace("{b}", "?");
                let mut rows = sqlx::query(&sql).bind(since_ms).bind(until_ms).fetch(p);
                while let Some(r) = rows.try_next().await? {
                    out.push(outcome_of!(&r));
                }
            }
        }
        Ok(out)
    }

    /// Removes outcomes that occurred before `before_ms` (on PostgreSQL whole days as partitions).
    pub async fn expire_outcomes(&self, before_ms: i64) -> Result<Expired, StoreError> {
        days::expire(self, "outcomes", "occurred_at_ms", before_ms).await
    }
}
