//! The store's queries, written once for both backends: `queries!` expands them per dialect (`sqlite`,
//! `pg`) with that dialect's column types and placeholders (`?` or `$n`).
//! Each expansion is plain monomorphic sqlx code, as a hand-written copy per backend would be.

/// The columns of `traffic_live`, in the order the queries bind and read them.
macro_rules! live_columns {
    () => {
        "cell_row, cell_col, slot, day, event_time_ms, demand, volume, speed_kmh, wait_minutes, received_ms"
    };
}

/// The store's queries for one backend: `$db` (the sqlx database), `$pool`, the Rust types of its grid
/// (`$int`) and traffic (`$real`) columns, the SQL type `store_meta.value` is cast to for a version, and the
/// dialect's placeholders for one, two and ten parameters (the fixed queries are static strings, so each is
/// prepared once per connection and found in sqlx's statement cache by its text).
macro_rules! queries {
    ($db:ty, $pool:ty, $int:ty, $real:ty, $bigint:literal, $p1:literal, $p2:literal, $p10:literal) => {
        use futures::TryStreamExt;
        use sqlx::{QueryBuilder, Row};

        use crate::store::{to_u32, IngestOutcome, LiveRow, ProfileRow, StoreError};

        /// Rows per multi-row INSERT (8 parameters each, far below either backend's parameter limit).
        const CHUNK: usize = 500;

        pub(in crate::store) async fn import_profile(
            pool: &$pool,
            rows: &[ProfileRow],
            city: &str,
            source: &str,
        ) -> Result<i64, StoreError> {
            let mut tx = pool.begin().await?;
            for chunk in rows.chunks(CHUNK) {
                let mut q: QueryBuilder<$db> = QueryBuilder::new(
                    "INSERT INTO traffic_profile (cell_row, cell_col, slot, day, demand, volume, speed_kmh, \
                     wait_minutes) ",
                );
                q.push_values(chunk, |mut b, r| {
                    b.push_bind(r.row as $int)
                        .push_bind(r.col as $int)
                        .push_bind(r.slot as $int)
                        .push_bind(r.day as $int)
                        .push_bind(r.traffic[0] as $real)
                        .push_bind(r.traffic[1] as $real)
                        .push_bind(r.traffic[2] as $real)
                        .push_bind(r.traffic[3] as $real);
                });
                q.push(
                    " ON CONFLICT (cell_row, cell_col, slot, day) DO UPDATE SET demand = excluded.demand, \
                     volume = excluded.volume, speed_kmh = excluded.speed_kmh, \
                     wait_minutes = excluded.wait_minutes",
                );
                q.build().execute(&mut *tx).await?;
            }
            let version: i64 = sqlx::query_scalar(concat!(
                "SELECT CAST(value AS ",
                $bigint,
                ") FROM store_meta WHERE key = 'profile_version'"
            ))
            .fetch_optional(&mut *tx)
            .await?
            .unwrap_or(0)
                + 1;
            for (k, v) in [
                ("profile_version", version.to_string()),
                ("profile_city", city.to_string()),
                ("profile_source", source.to_string()),
            ] {
                sqlx::query(concat!(
                    "INSERT INTO store_meta (key, value) VALUES (",
                    $p2,
                    ") ON CONFLICT (key) DO UPDATE SET value = excluded.value"
                ))
                .bind(k)
                .bind(v)
                .execute(&mut *tx)
                .await?;
            }
            tx.commit().await?;
            Ok(version)
        }

        pub(in crate::store) async fn upsert_live(
            pool: &$pool,
            rows: &[LiveRow],
            received_ms: i64,
        ) -> Result<IngestOutcome, StoreError> {
            let mut out = IngestOutcome::default();
            let mut tx = pool.begin().await?;
            for r in rows {
                let done = sqlx::query(concat!(
                    "INSERT INTO traffic_live AS t (",
                    live_columns!(),
                    ") VALUES (",
                    $p10,
                    ") ON CONFLICT (cell_row, cell_col, slot, day) DO UPDATE SET \
                     event_time_ms = excluded.event_time_ms, demand = excluded.demand, \
                     volume = excluded.volume, speed_kmh = excluded.speed_kmh, \
                     wait_minutes = excluded.wait_minutes, received_ms = excluded.received_ms \
                     WHERE excluded.event_time_ms > t.event_time_ms"
                ))
                .bind(r.row as $int)
                .bind(r.col as $int)
                .bind(r.slot as $int)
                .bind(r.day as $int)
                .bind(r.event_time_ms)
                .bind(r.values[0].map(|x| x as $real))
                .bind(r.values[1].map(|x| x as $real))
                .bind(r.values[2].map(|x| x as $real))
                .bind(r.values[3].map(|x| x as $real))
                .bind(received_ms)
                .execute(&mut *tx)
                .await?;
                if done.rows_affected() > 0 {
                    out.accepted += 1;
                } else {
                    out.ignored_older += 1;
                }
            }
            tx.commit().await?;
            Ok(out)
        }

        pub(in crate::store) async fn expire_live(pool: &$pool, min_event_ms: i64) -> Result<u64, StoreError> {
            let done = sqlx::query(concat!("DELETE FROM traffic_live WHERE event_time_ms < ", $p1))
                .bind(min_event_ms)
                .execute(pool)
                .await?;
            Ok(done.rows_affected())
        }

        pub(in crate::store) async fn count_live(pool: &$pool) -> Result<i64, StoreError> {
            Ok(sqlx::query_scalar("SELECT COUNT(*) FROM traffic_live").fetch_one(pool).await?)
        }

        pub(in crate::store) async fn meta(pool: &$pool, key: &str) -> Result<Option<String>, StoreError> {
            Ok(
                sqlx::query_scalar(concat!("SELECT value FROM store_meta WHERE key = ", $p1))
                    .bind(key)
                    .fetch_optional(pool)
                    .await?,
            )
        }

        pub(in crate::store) async fn load_profile(pool: &$pool) -> Result<Vec<ProfileRow>, StoreError> {
            // Streamed row by row: collecting every database row first cost a transient 150-200 MB for a
            // 240k-row profile, which the allocator then kept.
            let mut rows = sqlx::query(
                "SELECT cell_row, cell_col, slot, day, demand, volume, speed_kmh, wait_minutes \
                 FROM traffic_profile",
            )
            .fetch(pool);
            let mut out = Vec::new();
            while let Some(r) = rows.try_next().await? {
                let int = |i: usize, what| to_u32(r.try_get::<$int, _>(i)? as i64, what);
                let real = |i: usize| r.try_get::<$real, _>(i).map(|x| x as f32);
                out.push(ProfileRow {
                    row: int(0, "row")?,
                    col: int(1, "col")?,
                    slot: int(2, "slot")?,
                    day: int(3, "day")?,
                    traffic: [real(4)?, real(5)?, real(6)?, real(7)?],
                });
            }
            Ok(out)
        }

        pub(in crate::store) async fn load_live_received_since(
            pool: &$pool,
            min_received_ms: i64,
        ) -> Result<Vec<(LiveRow, i64)>, StoreError> {
            let rows = sqlx::query(concat!(
                "SELECT ",
                live_columns!(),
                " FROM traffic_live WHERE received_ms >= ",
                $p1
            ))
            .bind(min_received_ms)
            .fetch_all(pool)
            .await?;
            rows.iter()
                .map(|r| {
                    let int = |i: usize, what| to_u32(r.try_get::<$int, _>(i)? as i64, what);
                    let real = |i: usize| r.try_get::<Option<$real>, _>(i).map(|x| x.map(|x| x as f32));
                    Ok((
                        LiveRow {
                            row: int(0, "row")?,
                            col: int(1, "col")?,
                            slot: int(2, "slot")?,
                            day: int(3, "day")?,
                            event_time_ms: r.try_get(4)?,
                            values: [real(5)?, real(6)?, real(7)?, real(8)?],
                        },
                        r.try_get::<i64, _>(9)?,
                    ))
                })
                .collect()
        }
    };
}

/// SQLite: 64-bit INTEGER and double-precision REAL columns.
pub(super) mod sqlite {
    queries!(
        sqlx::Sqlite,
        sqlx::SqlitePool,
        i64,
        f64,
        "INTEGER",
        "?",
        "?, ?",
        "?, ?, ?, ?, ?, ?, ?, ?, ?, ?"
    );
}

/// PostgreSQL: INTEGER (32-bit) and REAL (single-precision) columns.
pub(super) mod pg {
    queries!(
        sqlx::Postgres,
        sqlx::PgPool,
        i32,
        f32,
        "BIGINT",
        "$1",
        "$1, $2",
        "$1, $2, $3, $4, $5, $6, $7, $8, $9, $10"
    );
}
