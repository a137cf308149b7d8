//! The store's queries in PostgreSQL's dialect (`$n` placeholders, INTEGER/BIGINT, single-precision REAL).
use futures::TryStreamExt;
use sqlx::{PgPool, Postgres, QueryBuilder, Row};

use super::{to_u32, IngestOutcome, LiveRow, ProfileRow, StoreError};

/// Rows per multi-row INSERT (8 parameters each, far below PostgreSQL's 65535 parameter limit).
const CHUNK: usize = 500;

pub(super) async fn import_profile(
    pool: &PgPool,
    rows: &[ProfileRow],
    city: &str,
    source: &str,
) -> Result<i64, StoreError> {
    let mut tx = pool.begin().await?;
    for chunk in rows.chunks(CHUNK) {
        let mut q: QueryBuilder<Postgres> = QueryBuilder::new(
            "INSERT INTO traffic_profile (cell_row, cell_col, slot, day, demand, volume, speed_kmh, wait_minutes) ",
        );
        q.push_values(chunk, |mut b, r| {
            b.push_bind(r.row as i32)
                .push_bind(r.col as i32)
                .push_bind(r.slot as i32)
                .push_bind(r.day as i32)
                .push_bind(r.traffic[0])
                .push_bind(r.traffic[1])
                .push_bind(r.traffic[2])
                .push_bind(r.traffic[3]);
        });
        q.push(
            " ON CONFLICT (cell_row, cell_col, slot, day) DO UPDATE SET demand = excluded.demand, \
             volume = excluded.volume, speed_kmh = excluded.speed_kmh, wait_minutes = excluded.wait_minutes",
        );
        q.build().execute(&mut *tx).await?;
    }
    let version: i64 = sqlx::query_scalar(
        "SELECT CAST(value AS BIGINT) FROM store_meta WHERE key = 'profile_version'",
    )
    .fetch_optional(&mut *tx)
    .await?
    .unwrap_or(0)
        + 1;
    for (k, v) in [
        ("profile_version", version.to_string()),
        ("profile_city", city.to_string()),
        ("profile_source", source.to_string()),
    ] {
        sqlx::query(
            "INSERT INTO store_meta (key, value) VALUES ($1, $2) \
             ON CONFLICT (key) DO UPDATE SET value = excluded.value",
        )
        .bind(k)
        .bind(v)
        .execute(&mut *tx)
        .await?;
    }
    tx.commit().await?;
    Ok(version)
}

pub(super) async fn upsert_live(
    pool: &PgPool,
    rows: &[LiveRow],
    received_ms: i64,
) -> Result<IngestOutcome, StoreError> {
    let mut out = IngestOutcome::default();
    let mut tx = pool.begin().await?;
    for r in rows {
        let done = sqlx::query(
            "INSERT INTO traffic_live AS t (cell_row, cell_col, slot, day, event_time_ms, demand, volume, \
             speed_kmh, wait_minutes, received_ms) VALUES ($1, $2, $3, $4, $5, $6, $7, $8, $9, $10) \
             ON CONFLICT (cell_row, cell_col, slot, day) DO UPDATE SET event_time_ms = excluded.event_time_ms, \
             demand = excluded.demand, volume = excluded.volume, speed_kmh = excluded.speed_kmh, \
             wait_minutes = excluded.wait_minutes, received_ms = excluded.received_ms \
             WHERE excluded.event_time_ms > t.event_time_ms",
        )
        .bind(r.row as i32)
        .bind(r.col as i32)
        .bind(r.slot as i32)
        .bind(r.day as i32)
        .bind(r.event_time_ms)
        .bind(r.values[0])
        .bind(r.values[1])
        .bind(r.values[2])
        .bind(r.values[3])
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

pub(super) async fn meta(pool: &PgPool, key: &str) -> Result<Option<String>, StoreError> {
    Ok(
        sqlx::query_scalar("SELECT value FROM store_meta WHERE key = $1")
            .bind(key)
            .fetch_optional(pool)
            .await?,
    )
}

pub(super) async fn load_profile(pool: &PgPool) -> Result<Vec<ProfileRow>, StoreError> {
    // Streamed row by row: collecting every database row first cost a transient 150-200 MB for a 240k-row
    // profile, which the allocator then kept.
    let mut rows = sqlx::query(
        "SELECT cell_row, cell_col, slot, day, demand, volume, speed_kmh, wait_minutes FROM traffic_profile",
    )
    .fetch(pool);
    let mut out = Vec::new();
    while let Some(r) = rows.try_next().await? {
        out.push(ProfileRow {
            row: to_u32(r.try_get::<i32, _>(0)? as i64, "row")?,
            col: to_u32(r.try_get::<i32, _>(1)? as i64, "col")?,
            slot: to_u32(r.try_get::<i32, _>(2)? as i64, "slot")?,
            day: to_u32(r.try_get::<i32, _>(3)? as i64, "day")?,
            traffic: [
                r.try_get::<f32, _>(4)?,
                r.try_get::<f32, _>(5)?,
                r.try_get::<f32, _>(6)?,
                r.try_get::<f32, _>(7)?,
            ],
        });
    }
    Ok(out)
}

pub(super) async fn load_live_received_since(
    pool: &PgPool,
    min_received_ms: i64,
) -> Result<Vec<(LiveRow, i64)>, StoreError> {
    let rows = sqlx::query(
        "SELECT cell_row, cell_col, slot, day, event_time_ms, demand, volume, speed_kmh, wait_minutes, received_ms \
         FROM traffic_live WHERE received_ms >= $1",
    )
    .bind(min_received_ms)
    .fetch_all(pool)
    .await?;
    rows.iter()
        .map(|r| {
            let v =
                |i: usize| -> Result<Option<f32>, sqlx::Error> { r.try_get::<Option<f32>, _>(i) };
            Ok((
                LiveRow {
                    row: to_u32(r.try_get::<i32, _>(0)? as i64, "row")?,
                    col: to_u32(r.try_get::<i32, _>(1)? as i64, "col")?,
                    slot: to_u32(r.try_get::<i32, _>(2)? as i64, "slot")?,
                    day: to_u32(r.try_get::<i32, _>(3)? as i64, "day")?,
                    event_time_ms: r.try_get(4)?,
                    values: [v(5)?, v(6)?, v(7)?, v(8)?],
                },
                r.try_get::<i64, _>(9)?,
            ))
        })
        .collect()
}
