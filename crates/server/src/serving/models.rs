//! The model registry behind the request path and the admin API: it owns the active model, loads a
//! checkpoint from `--model-dir` (validated off the request path), installs it on the inference thread, swaps
//! it in atomically, lists versions and rolls back. A failed load keeps the old model serving.
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};

use serde::{Deserialize, Serialize};

use arc_swap::{ArcSwap, ArcSwapOption};

use crate::ops::metrics;
use crate::serving::candidate::{Candidate, Role};
use crate::serving::inference::{ActiveModel, InferenceHandle};
use crate::store::Store;
use cac_core::checkpoint::{self, is_plain_file_name, Manifest, LATEST, MANIFEST};
use cac_core::city::City;
use cac_core::policy::Policy;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
pub struct ModelInfo {
    pub name: String,
    pub version: String,
    pub algorithm: String,
    pub created_at: String,
    /// True for the model new requests are served with.
    pub active: bool,
}

/// A shadow or canary as the admin API reports it: its model and its role (`role`, and a canary's `share`).
#[derive(Debug, Clone, Serialize, utoipa::ToSchema)]
pub struct CandidateInfo {
    pub model: ModelInfo,
    #[serde(flatten)]
    pub role: Role,
}

impl CandidateInfo {
    pub fn of(c: &Candidate) -> CandidateInfo {
        CandidateInfo {
            model: info_of(&c.model, false),
            role: c.role,
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum AdminError {
    #[error("{field}: {message}")]
    BadName {
        field: &'static str,
        message: String,
    },
    #[error("{0}")]
    NotFound(String),
    /// The checkpoint exists but failed validation (sha256, schema hash, shapes, sanity forward pass).
    #[error("checkpoint refused, the previous model keeps serving: {0}")]
    Rejected(String),
    #[error("{0}")]
    NothingToRollBack(String),
    /// A deployment the off-policy gate refused (`control::ope_gate`): the evidence, not the request, is
    /// wrong, so a well-formed request may meet it (409, not 422).
    #[error("refused by the off-policy gate: {0}")]
    Gated(String),
    /// A write that contradicts what is stored (a published version is immutable).
    #[error("{0}")]
    Conflict(String),
    #[error("{0}")]
    Internal(String),
}

/// The model registry: the active model, the loaded versions (newest last) and the generation counter. It
/// is the one owner of installs: a checkpoint is validated off the request path, installed on the inference
/// thread, then swapped in; loads are serialised. The core holds a handle to it and asks it which model new
/// requests are admitted under.
pub struct ModelRegistry {
    active: ArcSwap<ActiveModel>,
    inference: InferenceHandle,
    model_dir: PathBuf,
    device: tch::Device,
    history: Mutex<Vec<PathBuf>>,
    next_generation: AtomicU64,
    load_lock: tokio::sync::Mutex<()>,
    /// Accept a model whose city differs from the serving one (a server told it serves several cities).
    allow_other_city: bool,
    /// With `--require-ope-gate`: the store whose off-policy verdicts admit a version.
    ope_required: Option<Store>,
    /// A shadow or canary beside the live model ([`crate::serving::candidate`]).
    candidate: ArcSwapOption<Candidate>,
}

/// How `next`'s city differs from `serving`'s where it matters to the fleet: the grid its requests map to
/// and the traffic store's keys (rows, columns, bounding box) and the clock its slots use (time zone).
pub fn city_difference(serving: &City, next: &City) -> Option<String> {
    let mut diffs = Vec::new();
    if (serving.rows, serving.cols) != (next.rows, next.cols) {
        diffs.push(format!(
            "grid {} x {} instead of {} x {}",
            next.rows, next.cols, serving.rows, serving.cols
        ));
    }
    if serving.bbox != next.bbox {
        diffs.push(format!(
            "bounding box {:?} instead of {:?}",
            next.bbox, serving.bbox
        ));
    }
    if serving.timezone != next.timezone {
        diffs.push(format!(
            "time zone {} instead of {}",
            next.timezone, serving.timezone
        ));
    }
    (!diffs.is_empty()).then(|| {
        format!(
            "the checkpoint's city {:?} differs from the serving city {:?}: {} (start the server with \
             --allow-other-city if it serves several cities)",
            next.name,
            serving.name,
            diffs.join("; ")
        )
    })
}

/// Validates and loads a checkpoint on a blocking thread; returns the policy and its [`ActiveModel`].
pub async fn load_checkpoint(
    path: PathBuf,
    generation: u64,
    device: tch::Device,
) -> Result<(Policy, Arc<ActiveModel>), AdminError> {
    tokio::task::spawn_blocking(move || {
        let dir = checkpoint::resolve(&path).map_err(|e| AdminError::NotFound(e.to_string()))?;
        let policy = Policy::load(&dir, device).map_err(|e| AdminError::Rejected(e.to_string()))?;
        let active = Arc::new(ActiveModel::of(&policy, generation, dir));
        Ok((policy, active))
    })
    .await
    .map_err(|e| AdminError::Internal(format!("load task failed: {e}")))?
}

/// Refuses a model or version name that is not one plain folder name (`field` names it in the error).
pub fn plain_name(field: &'static str, name: &str) -> Result<(), AdminError> {
    if is_plain_file_name(name) {
        return Ok(());
    }
    Err(AdminError::BadName {
        field,
        message: format!("{name:?} is not a plain folder name"),
    })
}

pub fn info_of(m: &ActiveModel, active: bool) -> ModelInfo {
    ModelInfo {
        name: m.name.clone(),
        version: m.version.clone(),
        algorithm: m.algorithm.clone(),
        created_at: m.created_at.clone(),
        active,
    }
}

/// The manifest of a version folder without verifying weights (for listing only).
fn peek_manifest(dir: &Path) -> Option<Manifest> {
    let text = std::fs::read_to_string(dir.join(MANIFEST)).ok()?;
    serde_json::from_str(&text).ok()
}

/// The file in `--model-dir` that records what the registry serves (its load history, newest last), so a
/// restart serves what an admin last loaded and can still roll back, as TF Serving's model config does.
pub const SERVING_STATE: &str = ".cac-serving.json";
/// Load history entries kept in [`SERVING_STATE`].
const HISTORY_KEPT: usize = 16;

#[derive(Debug, Default, Serialize, Deserialize)]
struct ServingState {
    history: Vec<PathBuf>,
    /// The shadow or canary beside the live model (set by an admin or the fleet's deployment), set again at
    /// start when it still validates.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    candidate: Option<KeptCandidate>,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
struct KeptCandidate {
    path: PathBuf,
    role: Role,
}

fn read_state(model_dir: &Path) -> Option<ServingState> {
    let text = std::fs::read_to_string(model_dir.join(SERVING_STATE)).ok()?;
    serde_json::from_str(&text)
        .inspect_err(|e| tracing::warn!(error = %e, "ignoring an unreadable {SERVING_STATE}"))
        .ok()
}

/// Writes the state atomically (temporary file, fsync, rename, fsync of the folder). A read-only model
/// folder is not an error: the model serves, only a restart will not remember it.
fn write_state(model_dir: &Path, history: &[PathBuf], candidate: Option<KeptCandidate>) {
    let keep = &history[history.len().saturating_sub(HISTORY_KEPT)..];
    let text = serde_json::to_vec_pretty(&ServingState {
        history: keep.to_vec(),
        candidate,
    })
    .expect("state serialises");
    let tmp = model_dir.join(format!("{SERVING_STATE}.tmp"));
    let written = std::fs::write(&tmp, text)
        .and_then(|()| cac_core::files::sync_file(&tmp))
        .and_then(|()| std::fs::rename(&tmp, model_dir.join(SERVING_STATE)))
        .and_then(|()| cac_core::files::sync_dir(model_dir));
    if let Err(e) = written {
        tracing::warn!(error = %e, dir = %model_dir.display(),
            "cannot record the serving model; a restart will serve --model");
    }
}

impl ModelRegistry {
    /// Loads the first model (generation 0) and installs it on `inference`: the one an admin last loaded
    /// ([`SERVING_STATE`]) when it still validates, else `path` (`--model`).
    pub async fn start(
        path: PathBuf,
        model_dir: PathBuf,
        device: tch::Device,
        inference: InferenceHandle,
        allow_other_city: bool,
    ) -> Result<ModelRegistry, AdminError> {
        let state = read_state(&model_dir).unwrap_or_default();
        let mut history = state.history;
        let remembered = match history.last() {
            Some(last) => match load_checkpoint(last.clone(), 0, device).await {
                Ok(loaded) => {
                    tracing::info!(path = %last.display(), "serving the model an admin last loaded");
                    Some(loaded)
                }
                Err(e) => {
                    tracing::warn!(path = %last.display(), error = %e,
                        "the model an admin last loaded no longer validates; serving --model");
                    None
                }
            },
            None => None,
        };
        let (policy, first) = match remembered {
            Some(loaded) => loaded,
            None => {
                let loaded = load_checkpoint(path, 0, device).await?;
                history = vec![loaded.1.path.clone()];
                loaded
            }
        };
        inference
            .install(&first, policy)
            .await
            .map_err(|e| AdminError::Internal(e.to_string()))?;
        metrics::model_active(&first.name, &first.version, &first.algorithm, None);
        let registry = ModelRegistry {
            history: Mutex::new(history),
            next_generation: AtomicU64::new(first.generation + 1),
            active: ArcSwap::new(first),
            inference,
            model_dir,
            device,
            load_lock: tokio::sync::Mutex::new(()),
            allow_other_city,
            ope_required: None,
            candidate: ArcSwapOption::empty(),
        };
        if let Some(kept) = state.candidate {
            match registry.validate_and_install(kept.path.clone()).await {
                Ok(model) => {
                    tracing::info!(candidate = %model.label(), role = ?kept.role, "candidate set again");
                    registry.candidate.store(Some(Arc::new(Candidate {
                        model,
                        role: kept.role,
                    })));
                }
                Err(e) => {
                    tracing::warn!(path = %kept.path.display(), error = %e,
                        "the candidate set before the restart no longer validates; serving without it");
                    registry.remember();
                }
            }
        }
        Ok(registry)
    }

    /// With `store`, a version answers vehicles (load, canary, promotion) only when the off-policy gate passed
    /// it: the verdict `store` keeps (`--require-ope-gate`).
    pub fn requiring_ope(mut self, store: Option<Store>) -> ModelRegistry {
        self.ope_required = store;
        self
    }

    /// The version `version` names (`latest` resolved to its folder, as [`ModelRegistry::version_dir`] does).
    pub fn resolve_version(&self, name: &str, version: &str) -> Result<String, AdminError> {
        if version != LATEST {
            return Ok(version.to_string());
        }
        let dir = self.version_dir(name, version)?;
        Ok(dir
            .file_name()
            .and_then(|n| n.to_str())
            .unwrap_or_default()
            .to_string())
    }

    /// Refuses `name`/`version` unless the off-policy gate passed it, when the gate is required.
    async fn admitted(&self, name: &str, version: &str) -> Result<(), AdminError> {
        let Some(store) = &self.ope_required else {
            return Ok(());
        };
        let version = self.resolve_version(name, version)?;
        let verdicts = store
            .ope_verdicts()
            .await
            .map_err(|e| AdminError::Internal(format!("reading the off-policy verdicts: {e}")))?;
        let label = checkpoint::label(name, &version);
        match verdicts
            .iter()
            .find(|v| v.name == name && v.version == version)
        {
            Some(v) if v.passed => Ok(()),
            Some(v) => Err(AdminError::Gated(format!("{label}: {}", v.reason))),
            None => Err(AdminError::Gated(format!(
                "{label} has no verdict, and this server requires one (--require-ope-gate): send an \
                 ope_report with the request, or deploy it with cac-server deploy --require-ope"
            ))),
        }
    }

    /// Records the load history and the candidate for the next start ([`SERVING_STATE`]).
    fn remember(&self) {
        let history = self.history.lock().unwrap();
        let candidate = self.candidate().map(|c| KeptCandidate {
            path: c.model.path.clone(),
            role: c.role,
        });
        write_state(&self.model_dir, &history, candidate);
    }

    /// The model new requests are admitted under.
    pub fn active(&self) -> Arc<ActiveModel> {
        self.active.load_full()
    }

    /// The inference thread the models are installed on.
    pub fn inference(&self) -> &InferenceHandle {
        &self.inference
    }

    /// `<model-dir>/<name>/<version>` (`version` may be `latest`), refused when a name is not a plain folder
    /// name, is missing, or leads outside `--model-dir`.
    pub fn version_dir(&self, name: &str, version: &str) -> Result<PathBuf, AdminError> {
        plain_name("name", name)?;
        plain_name("version", version)?;
        let model_dir = self.model_dir.join(name);
        if !model_dir.is_dir() {
            return Err(AdminError::NotFound(format!(
                "no model {name:?} in {}",
                self.model_dir.display()
            )));
        }
        let dir = if version == LATEST {
            checkpoint::resolve(&model_dir).map_err(|e| AdminError::NotFound(e.to_string()))?
        } else {
            let dir = model_dir.join(version);
            if !dir.is_dir() {
                return Err(AdminError::NotFound(format!(
                    "model {name:?} has no version {version:?}"
                )));
            }
            dir
        };
        self.inside_model_dir(&dir)
    }

    /// `dir` with every link resolved, refused when it lies outside `--model-dir` (a link that leaves it
    /// would let an admin call load whatever the process can read).
    fn inside_model_dir(&self, dir: &Path) -> Result<PathBuf, AdminError> {
        let canonical = |p: &Path| {
            p.canonicalize()
                .map_err(|e| AdminError::NotFound(format!("{}: {e}", p.display())))
        };
        let root = canonical(&self.model_dir)?;
        let real = canonical(dir)?;
        if !real.starts_with(&root) {
            return Err(AdminError::Rejected(format!(
                "{} resolves to {}, outside --model-dir {}",
                dir.display(),
                real.display(),
                root.display()
            )));
        }
        Ok(real)
    }

    /// Validates `path` off the request path and installs it on the inference thread (as the live model or
    /// a candidate: the checks are the same, the city included).
    async fn validate_and_install(&self, path: PathBuf) -> Result<Arc<ActiveModel>, AdminError> {
        let generation = self.next_generation.fetch_add(1, Ordering::Relaxed);
        let loaded = load_checkpoint(path, generation, self.device).await;
        let serving = self.active();
        let loaded =
            loaded.and_then(
                |(policy, model)| match city_difference(&serving.city, &model.city) {
                    Some(diff) if !self.allow_other_city => Err(AdminError::Rejected(diff)),
                    _ => Ok((policy, model)),
                },
            );
        let (policy, model) = match loaded {
            Ok(x) => x,
            Err(e) => {
                metrics::model_load("rejected");
                tracing::warn!(error = %e, "model load refused; the previous model keeps serving");
                return Err(e);
            }
        };
        self.inference
            .install(&model, policy)
            .await
            .map_err(|e| AdminError::Internal(e.to_string()))?;
        Ok(model)
    }

    /// Validates and installs `path`, then swaps it in. Requests admitted before the swap finish on the
    /// model they started with.
    async fn activate(&self, path: PathBuf) -> Result<Arc<ActiveModel>, AdminError> {
        let model = self.validate_and_install(path).await?;
        let previous = self.active.swap(model.clone());
        metrics::model_load("ok");
        metrics::model_active(
            &model.name,
            &model.version,
            &model.algorithm,
            Some((&previous.name, &previous.version, &previous.algorithm)),
        );
        tracing::info!(
            from = %previous.label(),
            to = %model.label(),
            generation = model.generation,
            "model swapped in"
        );
        Ok(model)
    }

    /// Loads `<model-dir>/<name>/<version>` (`version` may be `latest`) and serves it.
    pub async fn load(&self, name: &str, version: &str) -> Result<ModelInfo, AdminError> {
        let path = self.version_dir(name, version)?;
        self.admitted(name, version).await?;
        let _guard = self.load_lock.lock().await;
        let model = self.activate(path).await?;
        self.history.lock().unwrap().push(model.path.clone());
        self.remember();
        Ok(info_of(&model, true))
    }

    /// Validates `<model-dir>/<name>/<version>` as a load would and sets it as the candidate (a shadow or a
    /// canary, replacing any earlier one); the live model is unchanged. Remembered across a restart.
    pub async fn set_candidate(
        &self,
        name: &str,
        version: &str,
        role: Role,
    ) -> Result<ModelInfo, AdminError> {
        if let Role::Canary { share } = role {
            if !(0.0..=1.0).contains(&share) {
                return Err(AdminError::BadName {
                    field: "share",
                    message: format!("{share} is not in [0, 1]"),
                });
            }
        }
        let path = self.version_dir(name, version)?;
        if matches!(role, Role::Canary { .. }) {
            self.admitted(name, version).await?;
        }
        let _guard = self.load_lock.lock().await;
        let model = self.validate_and_install(path).await?;
        tracing::info!(candidate = %model.label(), ?role, "candidate set");
        let info = info_of(&model, false);
        self.candidate
            .store(Some(Arc::new(Candidate { model, role })));
        self.remember();
        Ok(info)
    }

    /// The shadow or canary beside the live model, if any.
    pub fn candidate(&self) -> Option<Arc<Candidate>> {
        self.candidate.load_full()
    }

    /// Drops the candidate; the live model is unchanged.
    pub fn drop_candidate(&self) -> Result<ModelInfo, AdminError> {
        let c = self
            .candidate
            .swap(None)
            .ok_or_else(|| AdminError::NotFound("no shadow or canary is set".into()))?;
        tracing::info!(candidate = %c.model.label(), "candidate dropped");
        self.remember();
        Ok(info_of(&c.model, false))
    }

    /// Makes the candidate the live model (a load of its folder, re-validated, so the history and the
    /// persisted serving state record it), then drops it.
    pub async fn promote_candidate(&self) -> Result<ModelInfo, AdminError> {
        let c = self
            .candidate()
            .ok_or_else(|| AdminError::NotFound("no shadow or canary is set".into()))?;
        let info = self.load(&c.model.name, &c.model.version).await?;
        self.candidate.swap(None);
        self.remember();
        Ok(info)
    }

    /// Serves the model loaded before the current one again (re-validated from disk).
    pub async fn rollback(&self) -> Result<ModelInfo, AdminError> {
        let _guard = self.load_lock.lock().await;
        let previous = {
            let h = self.history.lock().unwrap();
            if h.len() < 2 {
                return Err(AdminError::NothingToRollBack(
                    "no earlier model was served by this process".into(),
                ));
            }
            h[h.len() - 2].clone()
        };
        let model = self.activate(previous).await?;
        self.history.lock().unwrap().pop();
        self.remember();
        Ok(info_of(&model, true))
    }

    /// The model a rollback would serve again (read from its folder's manifest), if there is one.
    pub fn previous(&self) -> Option<ModelInfo> {
        let dir = {
            let h = self.history.lock().unwrap();
            h.len().checked_sub(2).map(|i| h[i].clone())?
        };
        let m = peek_manifest(&dir)?;
        Some(ModelInfo {
            name: m.name,
            version: m.version,
            algorithm: m.algorithm,
            created_at: m.created_at.to_rfc3339(),
            active: false,
        })
    }

    /// Every version under `--model-dir` (and the serving model, wherever it came from).
    pub fn list(&self) -> Result<Vec<ModelInfo>, AdminError> {
        let active = self.active();
        let mut out = Vec::new();
        let root = &self.model_dir;
        let mut names: Vec<String> = match std::fs::read_dir(root) {
            Ok(rd) => rd
                .filter_map(|e| e.ok())
                .filter(|e| e.path().is_dir())
                .map(|e| e.file_name().to_string_lossy().into_owned())
                .filter(|n| is_plain_file_name(n))
                .collect(),
            Err(e) => return Err(AdminError::Internal(format!("{}: {e}", root.display()))),
        };
        names.sort();
        let mut seen_active = false;
        for name in names {
            let dir = root.join(&name);
            let Ok(versions) = checkpoint::list_versions(&dir) else {
                continue;
            };
            for v in versions {
                let vdir = dir.join(&v);
                let Some(m) = peek_manifest(&vdir) else {
                    continue;
                };
                let is_active = m.name == active.name && m.version == active.version;
                seen_active |= is_active;
                out.push(ModelInfo {
                    name: m.name,
                    version: m.version,
                    algorithm: m.algorithm,
                    created_at: m.created_at.to_rfc3339(),
                    active: is_active,
                });
            }
        }
        if !seen_active {
            out.push(info_of(&active, true));
        }
        Ok(out)
    }
}
