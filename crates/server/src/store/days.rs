//! Day partitions on PostgreSQL (migration 0008): the decision log and the outcomes are partitioned by UTC day
//! of their time column, each writer creates a day's partition before its first row ([`ensure_days`]), and
//! retention drops the partitions wholly past it and deletes only within the day it cuts ([`expire`]). SQLite
//! keeps one table and deletes by the time index.
use std::collections::BTreeSet;

use sqlx::postgres::PgPool;

use super::{Store, StoreError};

/// Milliseconds in a UTC day: a partition holds `[day * DAY_MS, (day + 1) * DAY_MS)`.
pub const DAY_MS: i64 = 86_400_000;

/// What retention removed.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Expired {
    /// Rows deleted one by one (SQLite; on PostgreSQL those of the day the cut falls in).
    pub rows_deleted: u64,
    /// Whole days dropped as partitions (PostgreSQL), their rows not counted.
    pub days_dropped: u64,
}

/// Creates the partitions of `table` for the days of `times_ms` that have none (one cheap catalog lookup per
/// distinct day when they exist).
pub(crate) async fn ensure_days(
    pool: &PgPool,
    table: &'static str,
    times_ms: impl Iterator<Item = i64>,
) -> Result<(), StoreError> {
    let days: BTreeSet<i64> = times_ms.map(|t| t.div_euclid(DAY_MS)).collect();
    for day in days {
        sqlx::query("SELECT cac_day_partition($1, $2)")
            .bind(table)
            .bind(day)
            .execute(pool)
            .await?;
    }
    Ok(())
}

/// The day a partition named `<table>_YYYYMMDD` holds.
fn day_of(table: &str, partition: &str) -> Option<i64> {
    let date = partition.strip_prefix(table)?.strip_prefix('_')?;
    let d = chrono::NaiveDate::parse_from_str(date, "%Y%m%d").ok()?;
    Some((d - chrono::NaiveDate::from_ymd_opt(1970, 1, 1)?).num_days())
}

/// Removes the rows of `table` whose `column` lies before `before_ms`. `table` and `column` are the store's
/// own names, never a caller's input.
pub(crate) async fn expire(
    store: &Store,
    table: &'static str,
    column: &'static str,
    before_ms: i64,
) -> Result<Expired, StoreError> {
    let mut done = Expired::default();
    if let Store::Postgres(pool) = store {
        let partitions: Vec<String> = sqlx::query_scalar(
            "SELECT c.relname::TEXT FROM pg_inherits i JOIN pg_class c ON c.oid = i.inhrelid \
             WHERE i.inhparent = $1::regclass",
        )
        .bind(table)
        .fetch_all(pool)
        .await?;
        for p in partitions {
            if day_of(table, &p).is_some_and(|day| (day + 1) * DAY_MS <= before_ms) {
                sqlx::query(&format!("DROP TABLE IF EXISTS \"{p}\""))
                    .execute(pool)
                    .await?;
                done.days_dropped += 1;
            }
        }
    }
    done.rows_deleted = store.delete_before(table, column, before_ms).await?;
    Ok(done)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_partition_name_gives_its_day_and_others_give_none() {
        assert_eq!(day_of("decisions", "decisions_19700102"), Some(1));
        assert_eq!(day_of("decisions", "decisions_19691231"), Some(-1));
        assert_eq!(
            day_of("decisions", "decisions_20261223").map(|d| d * DAY_MS),
            Some(1_797_984_000_000)
        );
        assert_eq!(day_of("decisions", "outcomes_20261223"), None);
        assert_eq!(day_of("decisions", "decisions_unpartitioned"), None);
    }
}
