//! The outcomes table (migration 0005): what followed a served decision. Low volume next to the decision log,
//! so a report is written on its request (one multi-row INSERT), read in time order for export and deleted
//! by age with the decision log's retention.
use futures::TryStreamExt;
use sqlx::Row;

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

const COLUMNS: &str = "reported_at_ms, occurred_at_ms, vehicle_id, kind, request_id, cell, fare";
const NUM_COLUMNS: usize = 7;

/// `INSERT ... VALUES (...), (...)` for `n` rows, placeholders written by `mark(i)` for parameter `i`.
fn insert_sql(n: usize, mark: impl Fn(usize) -> String) -> String {
    let rows: Vec<String> = (0..n)
        .map(|r| {
            let p: Vec<String> = (0..NUM_COLUMNS)
                .map(|c| mark(r * NUM_COLUMNS + c))
                .collect();
            format!("({})", p.join(", "))
        })
        .collect();
    format!(
        "INSERT INTO outcomes ({COLUMNS}) VALUES {}",
        rows.join(", ")
    )
}

/// Binds a row's values in [`COLUMNS`] order: the one place that order is written.
macro_rules! bind_outcome {
    ($q:expr, $r:expr) => {
        $q.bind($r.reported_at_ms)
            .bind($r.occurred_at_ms)
            .bind(&$r.vehicle_id)
            .bind(&$r.kind)
            .bind(&$r.request_id)
            .bind($r.cell.map(i64::from))
            .bind($r.fare)
    };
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
                let mut tx = pool.begin().await?;
                for chunk in rows.chunks(CHUNK) {
                    let sql = insert_sql(chunk.len(), |i| format!("${}", i + 1));
                    let mut q = sqlx::query(&sql);
                    for r in chunk {
                        q = bind_outcome!(q, r);
                    }
                    q.execute(&mut *tx).await?;
                }
                tx.commit().await?;
            }
            Store::Sqlite(pool) => {
                let mut tx = pool.begin().await?;
                for chunk in rows.chunks(CHUNK) {
                    let sql = insert_sql(chunk.len(), |_| "?".into());
                    let mut q = sqlx::query(&sql);
                    for r in chunk {
                        q = bind_outcome!(q, r);
                    }
                    q.execute(&mut *tx).await?;
                }
                tx.commit().await?;
            }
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

    /// Deletes outcomes that occurred before `before_ms`; returns how many.
    pub async fn expire_outcomes(&self, before_ms: i64) -> Result<u64, StoreError> {
        self.delete_before("outcomes", "occurred_at_ms", before_ms)
            .await
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_insert_has_one_placeholder_per_column_and_row() {
        let sql = insert_sql(2, |i| format!("${}", i + 1));
        assert!(sql.starts_with(&format!("INSERT INTO outcomes ({COLUMNS}) VALUES ($1, ")));
        assert!(sql.ends_with("$13, $14)"), "{sql}");
        assert_eq!(COLUMNS.split(',').count(), NUM_COLUMNS);
    }
}
