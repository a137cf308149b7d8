//! The fleet's shared state in the store (migration 0002): published checkpoint versions with their bytes,
//! the desired deployment of each model name, and each replica's heartbeat. Written once for both
//! backends, like the traffic queries; on PostgreSQL a deployment change is also announced with NOTIFY on
//! [`DEPLOYMENTS_CHANNEL`] so replicas act at once (they poll too, so a missed notification heals).
use serde::Serialize;

use super::{Store, StoreError};

/// The LISTEN / NOTIFY channel of deployment changes (the payload is the model name).
pub const DEPLOYMENTS_CHANNEL: &str = "cac_deployments";

/// One weight file of a published version.
#[derive(Debug, Clone, PartialEq)]
pub struct PublishedFile {
    pub file: String,
    pub sha256: String,
    pub bytes: Vec<u8>,
}

/// A checkpoint version as published: its manifest.json text and weight files.
#[derive(Debug, Clone, PartialEq)]
pub struct PublishedVersion {
    pub name: String,
    pub version: String,
    pub manifest: String,
    pub files: Vec<PublishedFile>,
    pub published_by: String,
    pub published_at_ms: i64,
}

/// A published version without its bytes, for listings.
#[derive(Debug, Clone, PartialEq, Serialize, utoipa::ToSchema)]
pub struct PublishedInfo {
    pub name: String,
    pub version: String,
    pub published_by: String,
    pub published_at_ms: i64,
}

/// What every replica serving `name` should serve.
#[derive(Debug, Clone, PartialEq, Serialize, utoipa::ToSchema)]
pub struct Deployment {
    pub name: String,
    pub version: String,
    /// A candidate answering `canary_share` of the vehicles (sticky by vehicle id).
    pub canary_version: Option<String>,
    pub canary_share: f64,
    /// Grows by one with every change.
    pub revision: i64,
    pub updated_by: String,
    pub updated_at_ms: i64,
}

/// One replica's last heartbeat.
#[derive(Debug, Clone, PartialEq, Serialize, utoipa::ToSchema)]
pub struct ReplicaBeat {
    pub replica_id: String,
    pub started_at_ms: i64,
    pub heartbeat_at_ms: i64,
    pub model_name: String,
    pub model_version: String,
    /// The deployment revision it last acted on (0: none yet).
    pub revision: i64,
    /// Its readiness (`ready`, `degraded`, ...).
    pub status: String,
    pub snapshot_age_ms: Option<i64>,
    /// Why it could not follow the deployment, if it could not.
    pub error: Option<String>,
}

/// The fleet queries for one backend: `$db`, `$pool`, the Rust type of REAL columns, the SQL type of byte
/// columns' parameters, and the dialect's placeholders 1..=9.
macro_rules! fleet_queries {
    ($db:ty, $pool:ty, $real:ty, $p1:literal, $p2:literal, $p3:literal, $p4:literal, $p5:literal,
     $p6:literal, $p7:literal, $p8:literal, $p9:literal) => {
        use sqlx::Row;

        use super::{Deployment, PublishedFile, PublishedInfo, PublishedVersion, ReplicaBeat};
        use crate::store::StoreError;

        /// Inserts a version and its files in one transaction; `false` when the same manifest is already
        /// published (idempotent), an error when a different one is (versions are immutable). Each
        /// transaction writes first: on SQLite a transaction that reads and then writes fails at once
        /// (busy snapshot) when another connection wrote in between.
        pub(super) async fn publish(pool: &$pool, v: &PublishedVersion) -> Result<bool, StoreError> {
            let mut tx = pool.begin().await?;
            let inserted = sqlx::query(concat!(
                "INSERT INTO model_versions (name, version, manifest, published_by, published_at_ms) \
                 VALUES (", $p1, ", ", $p2, ", ", $p3, ", ", $p4, ", ", $p5, ") \
                 ON CONFLICT (name, version) DO NOTHING"
            ))
            .bind(&v.name)
            .bind(&v.version)
            .bind(&v.manifest)
            .bind(&v.published_by)
            .bind(v.published_at_ms)
            .execute(&mut *tx)
            .await?
            .rows_affected();
            if inserted == 0 {
                let existing: String = sqlx::query_scalar(concat!(
                    "SELECT manifest FROM model_versions WHERE name = ", $p1, " AND version = ", $p2
                ))
                .bind(&v.name)
                .bind(&v.version)
                .fetch_one(&mut *tx)
                .await?;
                return if existing == v.manifest {
                    Ok(false)
                } else {
                    Err(StoreError::Conflict(format!(
                        "{}/{} is already published with another manifest; versions are immutable",
                        v.name, v.version
                    )))
                };
            }
            for f in &v.files {
                sqlx::query(concat!(
                    "INSERT INTO model_files (name, version, file, sha256, bytes) VALUES (",
                    $p1, ", ", $p2, ", ", $p3, ", ", $p4, ", ", $p5, ")"
                ))
                .bind(&v.name)
                .bind(&v.version)
                .bind(&f.file)
                .bind(&f.sha256)
                .bind(&f.bytes)
                .execute(&mut *tx)
                .await?;
            }
            tx.commit().await?;
            Ok(true)
        }

        pub(super) async fn published(pool: &$pool, name: &str, version: &str) -> Result<Option<PublishedVersion>, StoreError> {
            let Some(row) = sqlx::query(concat!(
                "SELECT manifest, published_by, published_at_ms FROM model_versions WHERE name = ",
                $p1, " AND version = ", $p2
            ))
            .bind(name)
            .bind(version)
            .fetch_optional(pool)
            .await?
            else {
                return Ok(None);
            };
            let files = sqlx::query(concat!(
                "SELECT file, sha256, bytes FROM model_files WHERE name = ", $p1, " AND version = ", $p2,
                " ORDER BY file"
            ))
            .bind(name)
            .bind(version)
            .fetch_all(pool)
            .await?
            .iter()
            .map(|r| {
                Ok(PublishedFile {
                    file: r.try_get(0)?,
                    sha256: r.try_get(1)?,
                    bytes: r.try_get(2)?,
                })
            })
            .collect::<Result<Vec<_>, sqlx::Error>>()?;
            Ok(Some(PublishedVersion {
                name: name.to_string(),
                version: version.to_string(),
                manifest: row.try_get(0)?,
                files,
                published_by: row.try_get(1)?,
                published_at_ms: row.try_get(2)?,
            }))
        }

        pub(super) async fn list_published(pool: &$pool) -> Result<Vec<PublishedInfo>, StoreError> {
            let rows = sqlx::query(
                "SELECT name, version, published_by, published_at_ms FROM model_versions \
                 ORDER BY name, published_at_ms, version",
            )
            .fetch_all(pool)
            .await?;
            Ok(rows
                .iter()
                .map(|r| {
                    Ok(PublishedInfo {
                        name: r.try_get(0)?,
                        version: r.try_get(1)?,
                        published_by: r.try_get(2)?,
                        published_at_ms: r.try_get(3)?,
                    })
                })
                .collect::<Result<Vec<_>, sqlx::Error>>()?)
        }

        /// Sets the deployment of `d.name` (its `revision` is ignored: the stored one grows by one) and
        /// returns it as stored. The versions must be published.
        pub(super) async fn deploy(pool: &$pool, d: &Deployment, notify: Option<&str>) -> Result<Deployment, StoreError> {
            // Checked before the transaction (published versions are never deleted), which then writes first.
            for v in std::iter::once(&d.version).chain(d.canary_version.as_ref()) {
                let found: Option<String> = sqlx::query_scalar(concat!(
                    "SELECT version FROM model_versions WHERE name = ", $p1, " AND version = ", $p2
                ))
                .bind(&d.name)
                .bind(v)
                .fetch_optional(pool)
                .await?;
                if found.is_none() {
                    return Err(StoreError::NotFound(format!("{}/{v} is not published", d.name)));
                }
            }
            let mut tx = pool.begin().await?;
            sqlx::query(concat!(
                "INSERT INTO deployments AS d (name, version, canary_version, canary_share, revision, \
                 updated_by, updated_at_ms) VALUES (", $p1, ", ", $p2, ", ", $p3, ", ", $p4, ", 1, ", $p5,
                ", ", $p6, ") ON CONFLICT (name) DO UPDATE SET version = excluded.version, \
                 canary_version = excluded.canary_version, canary_share = excluded.canary_share, \
                 revision = d.revision + 1, updated_by = excluded.updated_by, \
                 updated_at_ms = excluded.updated_at_ms"
            ))
            .bind(&d.name)
            .bind(&d.version)
            .bind(&d.canary_version)
            .bind(d.canary_share as $real)
            .bind(&d.updated_by)
            .bind(d.updated_at_ms)
            .execute(&mut *tx)
            .await?;
            if let Some(sql) = notify {
                // Delivered at commit, so a listener that hears it reads the new row.
                sqlx::query(sql).bind(&d.name).execute(&mut *tx).await?;
            }
            let stored = deployment_in(&mut *tx, &d.name).await?.expect("just written");
            tx.commit().await?;
            Ok(stored)
        }

        async fn deployment_in<'e, E>(ex: E, name: &str) -> Result<Option<Deployment>, StoreError>
        where
            E: sqlx::Executor<'e, Database = $db>,
        {
            let row = sqlx::query(concat!(
                "SELECT name, version, canary_version, canary_share, revision, updated_by, updated_at_ms \
                 FROM deployments WHERE name = ", $p1
            ))
            .bind(name)
            .fetch_optional(ex)
            .await?;
            row.map(|r| {
                Ok(Deployment {
                    name: r.try_get(0)?,
                    version: r.try_get(1)?,
                    canary_version: r.try_get(2)?,
                    canary_share: r.try_get::<$real, _>(3)? as f64,
                    revision: r.try_get(4)?,
                    updated_by: r.try_get(5)?,
                    updated_at_ms: r.try_get(6)?,
                })
            })
            .transpose()
            .map_err(|e: sqlx::Error| e.into())
        }

        pub(super) async fn deployment(pool: &$pool, name: &str) -> Result<Option<Deployment>, StoreError> {
            deployment_in(pool, name).await
        }

        pub(super) async fn deployments(pool: &$pool) -> Result<Vec<Deployment>, StoreError> {
            let names: Vec<String> = sqlx::query_scalar("SELECT name FROM deployments ORDER BY name")
                .fetch_all(pool)
                .await?;
            let mut out = Vec::with_capacity(names.len());
            for n in names {
                out.extend(deployment_in(pool, &n).await?);
            }
            Ok(out)
        }

        pub(super) async fn heartbeat(pool: &$pool, b: &ReplicaBeat) -> Result<(), StoreError> {
            sqlx::query(concat!(
                "INSERT INTO replicas (replica_id, started_at_ms, heartbeat_at_ms, model_name, \
                 model_version, revision, status, snapshot_age_ms, error) VALUES (",
                $p1, ", ", $p2, ", ", $p3, ", ", $p4, ", ", $p5, ", ", $p6, ", ", $p7, ", ", $p8, ", ", $p9,
                ") ON CONFLICT (replica_id) DO UPDATE SET started_at_ms = excluded.started_at_ms, \
                 heartbeat_at_ms = excluded.heartbeat_at_ms, model_name = excluded.model_name, \
                 model_version = excluded.model_version, revision = excluded.revision, \
                 status = excluded.status, snapshot_age_ms = excluded.snapshot_age_ms, \
                 error = excluded.error"
            ))
            .bind(&b.replica_id)
            .bind(b.started_at_ms)
            .bind(b.heartbeat_at_ms)
            .bind(&b.model_name)
            .bind(&b.model_version)
            .bind(b.revision)
            .bind(&b.status)
            .bind(b.snapshot_age_ms)
            .bind(&b.error)
            .execute(pool)
            .await?;
            Ok(())
        }

        /// Replicas whose last heartbeat is at or after `min_heartbeat_ms`, by id.
        pub(super) async fn replicas(pool: &$pool, min_heartbeat_ms: i64) -> Result<Vec<ReplicaBeat>, StoreError> {
            let rows = sqlx::query(concat!(
                "SELECT replica_id, started_at_ms, heartbeat_at_ms, model_name, model_version, revision, \
                 status, snapshot_age_ms, error FROM replicas WHERE heartbeat_at_ms >= ", $p1,
                " ORDER BY replica_id"
            ))
            .bind(min_heartbeat_ms)
            .fetch_all(pool)
            .await?;
            Ok(rows
                .iter()
                .map(|r| {
                    Ok(ReplicaBeat {
                        replica_id: r.try_get(0)?,
                        started_at_ms: r.try_get(1)?,
                        heartbeat_at_ms: r.try_get(2)?,
                        model_name: r.try_get(3)?,
                        model_version: r.try_get(4)?,
                        revision: r.try_get(5)?,
                        status: r.try_get(6)?,
                        snapshot_age_ms: r.try_get(7)?,
                        error: r.try_get(8)?,
                    })
                })
                .collect::<Result<Vec<_>, sqlx::Error>>()?)
        }
    };
}

mod sqlite {
    fleet_queries!(
        sqlx::Sqlite,
        sqlx::SqlitePool,
        f64,
        "?",
        "?",
        "?",
        "?",
        "?",
        "?",
        "?",
        "?",
        "?"
    );
}

/// PostgreSQL: `canary_share` is a REAL (single precision).
mod pg {
    fleet_queries!(
        sqlx::Postgres,
        sqlx::PgPool,
        f32,
        "$1",
        "$2",
        "$3",
        "$4",
        "$5",
        "$6",
        "$7",
        "$8",
        "$9"
    );
}

/// Expands to the same call on either backend's pool.
macro_rules! on_backend {
    ($store:expr, $f:ident ( $($arg:expr),* )) => {
        match $store {
            Store::Sqlite(p) => sqlite::$f(p, $($arg),*).await,
            Store::Postgres(p) => pg::$f(p, $($arg),*).await,
        }
    };
}

impl Store {
    /// Publishes a checkpoint version (idempotent for the same manifest; `true` when newly written).
    pub async fn publish(&self, v: &PublishedVersion) -> Result<bool, StoreError> {
        on_backend!(self, publish(v))
    }

    /// A published version with its bytes.
    pub async fn published(
        &self,
        name: &str,
        version: &str,
    ) -> Result<Option<PublishedVersion>, StoreError> {
        on_backend!(self, published(name, version))
    }

    pub async fn list_published(&self) -> Result<Vec<PublishedInfo>, StoreError> {
        on_backend!(self, list_published())
    }

    /// Sets a deployment (the stored revision grows by one) and, on PostgreSQL, notifies every listener.
    pub async fn deploy(&self, d: &Deployment) -> Result<Deployment, StoreError> {
        match self {
            Store::Sqlite(p) => sqlite::deploy(p, d, None).await,
            Store::Postgres(p) => {
                pg::deploy(p, d, Some("SELECT pg_notify('cac_deployments', $1)")).await
            }
        }
    }

    pub async fn deployment(&self, name: &str) -> Result<Option<Deployment>, StoreError> {
        on_backend!(self, deployment(name))
    }

    pub async fn deployments(&self) -> Result<Vec<Deployment>, StoreError> {
        on_backend!(self, deployments())
    }

    pub async fn heartbeat(&self, b: &ReplicaBeat) -> Result<(), StoreError> {
        on_backend!(self, heartbeat(b))
    }

    /// Replicas heard from at or after `min_heartbeat_ms`.
    pub async fn replicas(&self, min_heartbeat_ms: i64) -> Result<Vec<ReplicaBeat>, StoreError> {
        on_backend!(self, replicas(min_heartbeat_ms))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn version(v: &str, manifest: &str) -> PublishedVersion {
        PublishedVersion {
            name: "m".into(),
            version: v.into(),
            manifest: manifest.into(),
            files: vec![PublishedFile {
                file: "actor.safetensors".into(),
                sha256: "ab".into(),
                bytes: vec![1, 2, 3],
            }],
            published_by: "test".into(),
            published_at_ms: 5,
        }
    }

    fn deployment(v: &str) -> Deployment {
        Deployment {
            name: "m".into(),
            version: v.into(),
            canary_version: None,
            canary_share: 0.0,
            revision: 0,
            updated_by: "test".into(),
            updated_at_ms: 7,
        }
    }

    #[tokio::test]
    async fn publish_deploy_and_heartbeat_round_trip_on_sqlite() {
        let dir = tempfile::tempdir().unwrap();
        let url = format!("sqlite://{}", dir.path().join("s.sqlite").display());
        let store = Store::connect(&url).await.unwrap();
        assert!(store.publish(&version("v1", "{1}")).await.unwrap());
        assert!(
            !store.publish(&version("v1", "{1}")).await.unwrap(),
            "idempotent"
        );
        assert!(
            store.publish(&version("v1", "{other}")).await.is_err(),
            "immutable"
        );
        assert_eq!(
            store.published("m", "v1").await.unwrap(),
            Some(version("v1", "{1}"))
        );
        assert!(
            store.deploy(&deployment("v2")).await.is_err(),
            "v2 is not published"
        );
        let d = store.deploy(&deployment("v1")).await.unwrap();
        assert_eq!(d.revision, 1);
        store.publish(&version("v2", "{2}")).await.unwrap();
        let d = store.deploy(&deployment("v2")).await.unwrap();
        assert_eq!((d.version.as_str(), d.revision), ("v2", 2));
        assert_eq!(store.deployments().await.unwrap(), vec![d]);
        let beat = ReplicaBeat {
            replica_id: "r1".into(),
            started_at_ms: 1,
            heartbeat_at_ms: 100,
            model_name: "m".into(),
            model_version: "v2".into(),
            revision: 2,
            status: "ready".into(),
            snapshot_age_ms: Some(3),
            error: None,
        };
        store.heartbeat(&beat).await.unwrap();
        store
            .heartbeat(&ReplicaBeat {
                heartbeat_at_ms: 200,
                ..beat.clone()
            })
            .await
            .unwrap();
        assert_eq!(store.replicas(150).await.unwrap().len(), 1);
        assert!(store.replicas(201).await.unwrap().is_empty());
    }

    /// Deploys and publishes while another connection writes heartbeats: on SQLite a transaction that
    /// read before writing failed at once (busy snapshot) when the other write landed in between.
    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn deploys_succeed_while_heartbeats_write() {
        let dir = tempfile::tempdir().unwrap();
        let url = format!("sqlite://{}", dir.path().join("s.sqlite").display());
        let store = Store::connect(&url).await.unwrap();
        store.publish(&version("v1", "{1}")).await.unwrap();
        let beats = store.clone();
        let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
        let stopped = stop.clone();
        let writer = tokio::spawn(async move {
            let mut n = 0;
            while !stopped.load(std::sync::atomic::Ordering::Relaxed) {
                let beat = ReplicaBeat {
                    replica_id: format!("r{}", n % 3),
                    started_at_ms: 0,
                    heartbeat_at_ms: n,
                    model_name: "m".into(),
                    model_version: "v1".into(),
                    revision: n,
                    status: "ready".into(),
                    snapshot_age_ms: None,
                    error: None,
                };
                beats.heartbeat(&beat).await.unwrap();
                n += 1;
            }
            n
        });
        for i in 0..100 {
            store.deploy(&deployment("v1")).await.unwrap();
            store
                .publish(&version(&format!("w{i}"), "{w}"))
                .await
                .unwrap();
        }
        stop.store(true, std::sync::atomic::Ordering::Relaxed);
        assert!(writer.await.unwrap() > 0);
        assert_eq!(store.deployment("m").await.unwrap().unwrap().revision, 100);
    }
}
