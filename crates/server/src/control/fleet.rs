//! One replica's part in a fleet that shares a store: publishing a checkpoint folder into it, following
//! the deployment of the served model name (at start, on every PostgreSQL NOTIFY, and on a periodic check
//! that heals a missed one), and a heartbeat saying what this replica serves and whether it could follow.
//! A followed version is written from the store into `--model-dir` and loaded through the same
//! [`ModelRegistry::load`] as an admin load, so it is validated exactly as a local checkpoint is.
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;

use tokio::sync::{watch, Notify};

use crate::ops::shutdown;
use crate::serving::candidate::Role;
use crate::serving::core::PolicyCore;
use crate::serving::models::{plain_name, AdminError, ModelRegistry};
use crate::store::fleet::{
    Deployment, PublishedFile, PublishedVersion, ReplicaBeat, DEPLOYMENTS_CHANNEL,
};
use crate::store::{Store, StoreError};
use cac_core::checkpoint::{self, MANIFEST};

/// A replica not heard from for this long is left out of the fleet view.
pub const REPLICA_TIMEOUT: Duration = Duration::from_secs(30);

fn now_ms() -> i64 {
    chrono::Utc::now().timestamp_millis()
}

/// Reads a checkpoint version folder as it would be published: the manifest's text and every weight file,
/// after verifying them (sha256 against the manifest) as a load would.
pub fn read_for_publish(version_dir: &Path, by: &str) -> Result<PublishedVersion, AdminError> {
    let rejected = |e: checkpoint::CheckpointError| AdminError::Rejected(e.to_string());
    let (manifest, files) = checkpoint::read_verified_files(version_dir).map_err(rejected)?;
    let text = std::fs::read_to_string(version_dir.join(MANIFEST))
        .map_err(|e| AdminError::Internal(format!("reading {MANIFEST}: {e}")))?;
    let files = manifest
        .files
        .iter()
        .map(|(file, sha256)| PublishedFile {
            file: file.clone(),
            sha256: sha256.clone(),
            bytes: files
                .get(file)
                .expect("verified files hold every listed file")
                .to_vec(),
        })
        .collect();
    Ok(PublishedVersion {
        name: manifest.name.clone(),
        version: manifest.version.clone(),
        manifest: text,
        files,
        published_by: by.to_string(),
        published_at_ms: now_ms(),
    })
}

/// Writes a published version into `model_dir/<name>/<version>` (atomically: a temporary folder renamed
/// into place) unless it is there already; `Ok(true)` when written. A folder of that name with another
/// manifest is refused: versions are immutable, and the local one is not what the fleet deployed.
pub fn materialize(model_dir: &Path, v: &PublishedVersion) -> Result<bool, AdminError> {
    plain_name("name", &v.name)?;
    plain_name("version", &v.version)?;
    let dir = model_dir.join(&v.name).join(&v.version);
    if dir.exists() {
        let local = std::fs::read_to_string(dir.join(MANIFEST)).unwrap_or_default();
        return if local == v.manifest {
            Ok(false)
        } else {
            Err(AdminError::Rejected(format!(
                "{} exists with another manifest than the published {}/{}",
                dir.display(),
                v.name,
                v.version
            )))
        };
    }
    if let Some(f) = v
        .files
        .iter()
        .find(|f| !checkpoint::is_plain_file_name(&f.file) || f.file == MANIFEST)
    {
        return Err(AdminError::Rejected(format!(
            "published file name {:?} is not a plain weight file name",
            f.file
        )));
    }
    cac_core::files::write_dir_atomic(&dir, |tmp| {
        for f in &v.files {
            std::fs::write(tmp.join(&f.file), &f.bytes)?;
        }
        std::fs::write(tmp.join(MANIFEST), &v.manifest)?;
        Ok(())
    })
    .map_err(|e| AdminError::Internal(format!("writing {}: {e:#}", dir.display())))?;
    Ok(true)
}

/// What this replica last made of the deployment.
#[derive(Debug, Clone, Default)]
struct Followed {
    revision: i64,
    error: Option<String>,
}

/// This replica in the fleet.
pub struct Fleet {
    store: Store,
    models: Arc<ModelRegistry>,
    model_dir: PathBuf,
    replica_id: String,
    /// The model name whose deployment this replica follows.
    name: String,
    started_at_ms: i64,
    followed: std::sync::Mutex<Followed>,
    /// Serialises follows (the periodic check, a notification, an admin deploy).
    follow_lock: tokio::sync::Mutex<()>,
    wake: Notify,
}

impl Fleet {
    pub fn new(
        store: Store,
        models: Arc<ModelRegistry>,
        model_dir: PathBuf,
        replica_id: String,
        name: String,
    ) -> Fleet {
        Fleet {
            store,
            models,
            model_dir,
            replica_id,
            name,
            started_at_ms: now_ms(),
            followed: Default::default(),
            follow_lock: Default::default(),
            wake: Notify::new(),
        }
    }

    pub fn store(&self) -> &Store {
        &self.store
    }

    pub fn replica_id(&self) -> &str {
        &self.replica_id
    }

    /// Publishes `<model-dir>/<name>/<version>` into the store.
    pub async fn publish(
        &self,
        name: &str,
        version: &str,
        by: &str,
    ) -> Result<PublishedVersion, AdminError> {
        let dir = self.models.version_dir(name, version)?;
        let v = read_for_publish(&dir, by)?;
        self.store.publish(&v).await.map_err(store_err)?;
        Ok(v)
    }

    /// Sets the deployment (every replica follows it; this one at once).
    pub async fn deploy(&self, d: &Deployment) -> Result<Deployment, AdminError> {
        plain_name("name", &d.name)?;
        plain_name("version", &d.version)?;
        if let Some(v) = &d.canary_version {
            plain_name("canary_version", v)?;
        }
        let stored = self.store.deploy(d).await.map_err(store_err)?;
        self.wake.notify_one();
        Ok(stored)
    }

    /// Acts on the newest deployment of the served name if it has not yet: writes the version from the
    /// store and loads it. A version that does not validate is not retried until the deployment changes;
    /// the old model keeps serving and the heartbeat carries the reason. A store error is retried.
    pub async fn follow_once(&self) -> Result<(), StoreError> {
        let _one = self.follow_lock.lock().await;
        let Some(d) = self.store.deployment(&self.name).await? else {
            return Ok(());
        };
        if d.revision <= self.followed.lock().unwrap().revision {
            return Ok(());
        }
        let active = self.models.active();
        let outcome = if active.name == d.name && active.version == d.version {
            Ok(())
        } else {
            self.switch_to(&d).await?
        };
        let outcome = match outcome {
            Ok(()) => self.follow_canary(&d).await?,
            refused => refused,
        };
        let error = outcome.err().map(|e| e.to_string());
        match &error {
            Some(e) => {
                tracing::warn!(name = %d.name, version = %d.version, revision = d.revision, error = %e,
                "cannot follow the deployment; the old model keeps serving")
            }
            None => tracing::info!(name = %d.name, version = %d.version, revision = d.revision,
                "following the deployment"),
        }
        *self.followed.lock().unwrap() = Followed {
            revision: d.revision,
            error,
        };
        Ok(())
    }

    /// `Err` only for a store error (retried); `Ok(Err)` for a version this replica refuses.
    async fn switch_to(&self, d: &Deployment) -> Result<Result<(), AdminError>, StoreError> {
        let version = d.version.clone();
        self.with_published(&d.name, &d.version, || async move {
            self.models.load(&d.name, &version).await.map(|_| ())
        })
        .await
    }

    /// Sets, replaces or drops this replica's canary as the deployment says (a shadow set by an admin on
    /// this replica alone is left as it is).
    async fn follow_canary(&self, d: &Deployment) -> Result<Result<(), AdminError>, StoreError> {
        let current = self.models.candidate();
        let Some(version) = d.canary_version.clone() else {
            if current.is_some_and(|c| matches!(c.role, Role::Canary { .. })) {
                return Ok(self.models.drop_candidate().map(|_| ()));
            }
            return Ok(Ok(()));
        };
        let role = Role::Canary {
            share: d.canary_share,
        };
        if current.is_some_and(|c| c.model.version == version && c.role == role) {
            return Ok(Ok(()));
        }
        let v = version.clone();
        self.with_published(&d.name, &version, || async move {
            self.models
                .set_candidate(&d.name, &v, role)
                .await
                .map(|_| ())
        })
        .await
    }

    /// Writes published `name/version` into `--model-dir` and runs `load` on it; a folder this replica
    /// wrote and `load` refused is removed again, so no later load finds it.
    async fn with_published<F, Fut>(
        &self,
        name: &str,
        version: &str,
        load: F,
    ) -> Result<Result<(), AdminError>, StoreError>
    where
        F: FnOnce() -> Fut,
        Fut: std::future::Future<Output = Result<(), AdminError>>,
    {
        let Some(v) = self.store.published(name, version).await? else {
            return Ok(Err(AdminError::NotFound(format!(
                "{name}/{version} is deployed but not published"
            ))));
        };
        let written = match materialize(&self.model_dir, &v) {
            Ok(w) => w,
            Err(e) => return Ok(Err(e)),
        };
        let loaded = load().await;
        if loaded.is_err() && written {
            let _ = std::fs::remove_dir_all(self.model_dir.join(name).join(version));
        }
        Ok(loaded)
    }

    /// Writes this replica's heartbeat.
    pub async fn beat(&self, core: &PolicyCore) -> Result<(), StoreError> {
        let ready = core.readiness().await;
        let active = self.models.active();
        let followed = self.followed.lock().unwrap().clone();
        self.store
            .heartbeat(&ReplicaBeat {
                replica_id: self.replica_id.clone(),
                started_at_ms: self.started_at_ms,
                heartbeat_at_ms: now_ms(),
                model_name: active.name.clone(),
                model_version: active.version.clone(),
                revision: followed.revision,
                status: ready.status.as_str().to_string(),
                snapshot_age_ms: ready.snapshot_age_seconds.map(|s| (s * 1e3) as i64),
                error: followed.error,
            })
            .await
    }

    /// Follows and beats every `interval` and on every deployment notification, until shutdown.
    pub async fn run(
        self: Arc<Self>,
        core: Arc<PolicyCore>,
        interval: Duration,
        mut stop: watch::Receiver<bool>,
    ) {
        let listener = self.spawn_listener(stop.clone());
        let mut tick = tokio::time::interval(interval);
        tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        loop {
            tokio::select! {
                _ = tick.tick() => {}
                _ = self.wake.notified() => {}
                _ = shutdown::wait(&mut stop) => break,
            }
            if let Err(e) = self.follow_once().await {
                tracing::warn!(error = %e, "cannot read the deployment; will retry");
            }
            if let Err(e) = self.beat(&core).await {
                tracing::warn!(error = %e, "cannot write the fleet heartbeat; will retry");
            }
        }
        if let Some(l) = listener {
            l.abort();
        }
    }

    /// On PostgreSQL, a task that wakes the follower on every deployment NOTIFY (sqlx reconnects the
    /// listener when its connection drops; what is missed meanwhile the periodic check catches).
    fn spawn_listener(
        self: &Arc<Self>,
        mut stop: watch::Receiver<bool>,
    ) -> Option<tokio::task::JoinHandle<()>> {
        let Store::Postgres(pool) = &self.store else {
            return None;
        };
        let (pool, me) = (pool.clone(), Arc::downgrade(self));
        Some(tokio::spawn(async move {
            loop {
                let mut listener = match sqlx::postgres::PgListener::connect_with(&pool).await {
                    Ok(l) => l,
                    Err(e) => {
                        tracing::debug!(error = %e, "deployment listener cannot connect; retrying");
                        tokio::time::sleep(Duration::from_secs(1)).await;
                        continue;
                    }
                };
                if listener.listen(DEPLOYMENTS_CHANNEL).await.is_err() {
                    tokio::time::sleep(Duration::from_secs(1)).await;
                    continue;
                }
                loop {
                    tokio::select! {
                        n = listener.recv() => match (n, me.upgrade()) {
                            (Ok(_), Some(fleet)) => fleet.wake.notify_one(),
                            (Ok(_), None) => return,
                            (Err(e), _) => {
                                tracing::debug!(error = %e, "deployment listener lost its connection");
                                break;
                            }
                        },
                        _ = shutdown::wait(&mut stop) => return,
                    }
                }
            }
        }))
    }
}

/// A store error as the admin API reports it.
pub fn store_err(e: StoreError) -> AdminError {
    match e {
        StoreError::Invalid(m) => AdminError::Rejected(m),
        StoreError::NotFound(m) => AdminError::NotFound(m),
        StoreError::Conflict(m) => AdminError::Conflict(m),
        e => AdminError::Internal(e.to_string()),
    }
}
