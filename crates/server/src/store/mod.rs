//! The store (docs/design.md §6), in SQLite (embedded default, WAL) or PostgreSQL: traffic features (a historical
//! profile per (cell, slot, day), live observations with event times and live events ([`events`])) and the
//! fleet's shared state ([`fleet`]:
//! published checkpoints, deployments, heartbeats). Migrations run at connect. The request
//! path never queries it: [`crate::features::snapshot`] keeps an in-memory copy.
pub mod days;
pub mod decisions;
pub mod events;
pub mod fleet;
pub mod import;
pub mod ope;
pub mod outcomes;
mod queries;

use std::str::FromStr;
use std::time::Duration;

use sqlx::postgres::{PgConnectOptions, PgPool, PgPoolOptions};
use sqlx::sqlite::{
    SqliteConnectOptions, SqliteJournalMode, SqlitePool, SqlitePoolOptions, SqliteSynchronous,
};
use sqlx::{ConnectOptions, Connection};

use cac_core::features::{Traffic, TRAFFIC_CHANNELS};
use queries::{pg, sqlite};

/// One profile row: the traffic of (row, col) at (slot, day).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ProfileRow {
    pub row: u32,
    pub col: u32,
    pub slot: u32,
    pub day: u32,
    pub traffic: Traffic,
}

/// One live observation, already validated and mapped to its (slot, day). A `None` channel is not observed
/// and falls back to the profile at read time.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LiveRow {
    pub row: u32,
    pub col: u32,
    pub slot: u32,
    pub day: u32,
    pub event_time_ms: i64,
    pub values: [Option<f32>; TRAFFIC_CHANNELS],
}

/// What an ingest batch did: observations written, ignored because the store holds the same or a newer one,
/// or because they are older than the live retention; and the same for its live events (a duplicate is an
/// event the store already holds: a retried report).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize, utoipa::ToSchema)]
pub struct IngestOutcome {
    pub accepted: u32,
    pub ignored_older: u32,
    pub ignored_expired: u32,
    pub events_accepted: u32,
    pub events_ignored_duplicate: u32,
    pub events_ignored_expired: u32,
}

#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    #[error("cannot open the traffic store {url}: {source}")]
    Connect { url: String, source: sqlx::Error },
    #[error("migrating the traffic store {url}: {source}")]
    Migrate {
        url: String,
        source: sqlx::migrate::MigrateError,
    },
    #[error("traffic store query failed: {0}")]
    Query(#[from] sqlx::Error),
    /// The decision log's own SQLite connections (`decisions::Appender`, the export's reader).
    #[error("decision log on SQLite: {0}")]
    Sqlite(#[from] rusqlite::Error),
    #[error("{0}")]
    Invalid(String),
    /// A published version or deployment that is not there.
    #[error("{0}")]
    NotFound(String),
    /// A write that contradicts what is stored (a published version is immutable).
    #[error("{0}")]
    Conflict(String),
}

/// A connection pool to either backend; every query is written once (`queries.rs`) and expanded per dialect.
#[derive(Clone, Debug)]
pub enum Store {
    Sqlite(SqlitePool),
    Postgres(PgPool),
}

/// Parsed connection options of either backend.
enum Options {
    Sqlite(SqliteConnectOptions),
    Postgres(PgConnectOptions),
}

impl Options {
    fn parse(url: &str) -> Result<Options, StoreError> {
        let shown = redact(url);
        let connect_err = |source| StoreError::Connect {
            url: shown.clone(),
            source,
        };
        if url.starts_with("postgres://") || url.starts_with("postgresql://") {
            Ok(Options::Postgres(
                PgConnectOptions::from_str(url).map_err(connect_err)?,
            ))
        } else if url.starts_with("sqlite:") {
            let opts = SqliteConnectOptions::from_str(url)
                .map_err(connect_err)?
                .create_if_missing(true)
                .journal_mode(SqliteJournalMode::Wal)
                .synchronous(SqliteSynchronous::Normal)
                .busy_timeout(Duration::from_secs(5));
            Ok(Options::Sqlite(opts))
        } else {
            Err(StoreError::Invalid(format!(
                "database URL {shown} is neither sqlite:// nor postgres://"
            )))
        }
    }
}

fn pg_pool() -> PgPoolOptions {
    PgPoolOptions::new()
        .max_connections(8)
        .acquire_timeout(Duration::from_secs(5))
}

fn sqlite_pool() -> SqlitePoolOptions {
    SqlitePoolOptions::new()
        .max_connections(4)
        .acquire_timeout(Duration::from_secs(5))
}

static SQLITE_MIGRATIONS: sqlx::migrate::Migrator = sqlx::migrate!("../../migrations/sqlite");
static PG_MIGRATIONS: sqlx::migrate::Migrator = sqlx::migrate!("../../migrations/postgres");

/// A database URL with any password replaced, for logs and error messages.
pub fn redact(url: &str) -> String {
    let Some((scheme, rest)) = url.split_once("://") else {
        return url.to_string();
    };
    match rest.split_once('@') {
        Some((userinfo, host)) => {
            let user = userinfo.split(':').next().unwrap_or("");
            format!("{scheme}://{user}:***@{host}")
        }
        None => url.to_string(),
    }
}

impl Store {
    /// Opens (creating a SQLite file if needed) and migrates. Fails fast when the database is unreachable.
    pub async fn connect(url: &str) -> Result<Store, StoreError> {
        let shown = redact(url);
        let connect_err = |source| StoreError::Connect {
            url: shown.clone(),
            source,
        };
        let store = match Options::parse(url)? {
            Options::Postgres(opts) => {
                // One direct connection first: a pool would only report "timed out", not why.
                let probe = tokio::time::timeout(Duration::from_secs(5), opts.connect())
                    .await
                    .map_err(|_| connect_err(sqlx::Error::PoolTimedOut))?
                    .map_err(connect_err)?;
                let _ = probe.close().await;
                let pool = pg_pool().connect_with(opts).await.map_err(connect_err)?;
                Store::Postgres(pool)
            }
            Options::Sqlite(opts) => {
                // The file is created if missing, and so is its folder (an image's data volume, say).
                let parent = opts
                    .get_filename()
                    .parent()
                    .map(std::path::Path::to_path_buf);
                if let Some(dir) = parent.filter(|d| !d.as_os_str().is_empty()) {
                    std::fs::create_dir_all(&dir).map_err(|e| {
                        StoreError::Invalid(format!(
                            "cannot open the traffic store {shown}: cannot create its folder {}: {e}",
                            dir.display()
                        ))
                    })?;
                }
                Store::Sqlite(
                    sqlite_pool()
                        .connect_with(opts)
                        .await
                        .map_err(connect_err)?,
                )
            }
        };
        store.migrate().await?;
        Ok(store)
    }

    /// A pool that connects on first use, for a server starting while its database is down; run
    /// [`Store::migrate`] once it answers.
    pub fn connect_lazy(url: &str) -> Result<Store, StoreError> {
        Ok(match Options::parse(url)? {
            Options::Postgres(opts) => Store::Postgres(pg_pool().connect_lazy_with(opts)),
            Options::Sqlite(opts) => Store::Sqlite(sqlite_pool().connect_lazy_with(opts)),
        })
    }

    /// Runs the migrations (idempotent).
    pub async fn migrate(&self) -> Result<(), StoreError> {
        let migrate_err = |source| StoreError::Migrate {
            url: self.backend().to_string(),
            source,
        };
        match self {
            Store::Sqlite(p) => SQLITE_MIGRATIONS.run(p).await.map_err(migrate_err),
            Store::Postgres(p) => PG_MIGRATIONS.run(p).await.map_err(migrate_err),
        }
    }

    pub fn backend(&self) -> &'static str {
        match self {
            Store::Sqlite(_) => "sqlite",
            Store::Postgres(_) => "postgres",
        }
    }

    /// A trivial round trip: what `/readyz` calls "store reachable".
    pub async fn ping(&self) -> Result<(), StoreError> {
        match self {
            Store::Sqlite(p) => sqlx::query("SELECT 1").execute(p).await.map(|_| ())?,
            Store::Postgres(p) => sqlx::query("SELECT 1").execute(p).await.map(|_| ())?,
        }
        Ok(())
    }

    /// Writes profile rows (replacing existing values of the same key) and bumps `profile_version`, in one
    /// transaction; returns the new version.
    pub async fn import_profile(
        &self,
        rows: &[ProfileRow],
        city: &str,
        source: &str,
    ) -> Result<i64, StoreError> {
        match self {
            Store::Sqlite(p) => sqlite::import_profile(p, rows, city, source).await,
            Store::Postgres(p) => pg::import_profile(p, rows, city, source).await,
        }
    }

    /// Upserts live rows; an observation never overwrites one with the same or a newer event time.
    pub async fn upsert_live(&self, rows: &[LiveRow]) -> Result<IngestOutcome, StoreError> {
        self.upsert_live_received(rows, chrono::Utc::now().timestamp_millis())
            .await
    }

    /// [`Store::upsert_live`], written at `received_ms` on the server's clock.
    pub async fn upsert_live_received(
        &self,
        rows: &[LiveRow],
        received_ms: i64,
    ) -> Result<IngestOutcome, StoreError> {
        match self {
            Store::Sqlite(p) => sqlite::upsert_live(p, rows, received_ms).await,
            Store::Postgres(p) => pg::upsert_live(p, rows, received_ms).await,
        }
    }

    /// The profile's version (0 before any import); the snapshot reloads the profile when it changes.
    pub async fn profile_version(&self) -> Result<i64, StoreError> {
        let v = self.meta("profile_version").await?;
        Ok(v.and_then(|s| s.parse().ok()).unwrap_or(0))
    }

    pub async fn meta(&self, key: &str) -> Result<Option<String>, StoreError> {
        match self {
            Store::Sqlite(p) => sqlite::meta(p, key).await,
            Store::Postgres(p) => pg::meta(p, key).await,
        }
    }

    pub async fn load_profile(&self) -> Result<Vec<ProfileRow>, StoreError> {
        match self {
            Store::Sqlite(p) => sqlite::load_profile(p).await,
            Store::Postgres(p) => pg::load_profile(p).await,
        }
    }

    /// Live rows written (by any server) at or after `min_received_ms`, each with its `received_ms`.
    pub async fn load_live_received_since(
        &self,
        min_received_ms: i64,
    ) -> Result<Vec<(LiveRow, i64)>, StoreError> {
        match self {
            Store::Sqlite(p) => sqlite::load_live_received_since(p, min_received_ms).await,
            Store::Postgres(p) => pg::load_live_received_since(p, min_received_ms).await,
        }
    }

    /// Deletes live rows whose event is older than `min_event_ms` (they can no longer be served); returns
    /// how many.
    pub async fn expire_live(&self, min_event_ms: i64) -> Result<u64, StoreError> {
        match self {
            Store::Sqlite(p) => sqlite::expire_live(p, min_event_ms).await,
            Store::Postgres(p) => pg::expire_live(p, min_event_ms).await,
        }
    }

    /// Live rows in the store.
    pub async fn count_live(&self) -> Result<i64, StoreError> {
        match self {
            Store::Sqlite(p) => sqlite::count_live(p).await,
            Store::Postgres(p) => pg::count_live(p).await,
        }
    }

    /// Deletes the rows of `table` whose `column` (milliseconds) lies before `before_ms`; returns how many.
    /// `table` and `column` are the store's own names, never a caller's input.
    pub(crate) async fn delete_before(
        &self,
        table: &'static str,
        column: &'static str,
        before_ms: i64,
    ) -> Result<u64, StoreError> {
        let done = match self {
            Store::Postgres(p) => sqlx::query(&format!("DELETE FROM {table} WHERE {column} < $1"))
                .bind(before_ms)
                .execute(p)
                .await?
                .rows_affected(),
            Store::Sqlite(p) => sqlx::query(&format!("DELETE FROM {table} WHERE {column} < ?"))
                .bind(before_ms)
                .execute(p)
                .await?
                .rows_affected(),
        };
        Ok(done)
    }

    /// The smallest `column` (milliseconds) of `table` at or after `since_ms`, if any (an index seek).
    /// `table` and `column` are the store's own names, never a caller's input.
    pub(crate) async fn first_at_or_after(
        &self,
        table: &'static str,
        column: &'static str,
        since_ms: i64,
    ) -> Result<Option<i64>, StoreError> {
        let sql = format!("SELECT MIN({column}) FROM {table} WHERE {column} >= ");
        Ok(match self {
            Store::Postgres(p) => {
                sqlx::query_scalar(&(sql + "$1"))
                    .bind(since_ms)
                    .fetch_one(p)
                    .await?
            }
            Store::Sqlite(p) => {
                sqlx::query_scalar(&(sql + "?"))
                    .bind(since_ms)
                    .fetch_one(p)
                    .await?
            }
        })
    }

    pub async fn close(&self) {
        match self {
            Store::Sqlite(p) => p.close().await,
            Store::Postgres(p) => p.close().await,
        }
    }
}

/// Converts a stored integer column to `u32`, refusing negative values.
fn to_u32(v: i64, what: &str) -> Result<u32, StoreError> {
    u32::try_from(v).map_err(|_| StoreError::Invalid(format!("stored {what} {v} is out of range")))
}

#[cfg(test)]
mod tests {
    use super::redact;

    #[test]
    fn passwords_never_reach_logs() {
        assert_eq!(
            redact("postgres://cac:secret@127.0.0.1:5432/cac"),
            "postgres://cac:***@127.0.0.1:5432/cac"
        );
        assert_eq!(redact("sqlite://data/x.db"), "sqlite://data/x.db");
    }
}
