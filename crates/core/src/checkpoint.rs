//! Versioned checkpoints (docs/design.md §5): `models/<name>/<version>/` with safetensors weights and a
//! `manifest.json` that records the sha256 of every weight file. A version is written into a temporary folder
//! and renamed into place, and `models/<name>/latest` names the newest one.
use std::collections::BTreeMap;
use std::fs;
use std::io::Write;
use std::path::{Component, Path, PathBuf};

use chrono::{DateTime, Utc};
use serde::{Deserialize, Serialize};

use crate::city::City;
use crate::features::{FeatureSchema, Normalization, Schema};
use crate::nn::NetConfig;

pub const FORMAT_VERSION: u32 = 1;

/// `name/version`: how a model version is named in responses, logs, tables and metrics.
pub fn label(name: &str, version: &str) -> String {
    format!("{name}/{version}")
}
pub const MANIFEST: &str = "manifest.json";
pub const LATEST: &str = "latest";
pub const ACTOR_FILE: &str = "actor.safetensors";
/// The traffic profile the model was trained with (its data set's train-days traffic table, gzip), bundled
/// beside the weights and hashed in the manifest like them, so a server with an empty store can answer with
/// the features the model knows ([`read_profile`]).
pub const PROFILE_FILE: &str = "profile.safetensors.gz";
/// The model's evaluation report (`cac-train eval`'s one page), bundled beside the weights and hashed in the
/// manifest, which the operator console opens for the active model.
pub const REPORT_FILE: &str = "report.html";

/// What a serving export bundles beside the actor; a file not given is kept from the source when it
/// bundles one.
#[derive(Debug, Clone, Copy, Default)]
pub struct Bundle<'a> {
    /// A data set's train-days traffic table file, matched to the checkpoint's data set by the caller:
    /// gzipped into [`PROFILE_FILE`].
    pub profile_table: Option<&'a Path>,
    /// An evaluation page to ship as [`REPORT_FILE`].
    pub report: Option<&'a Path>,
}

#[derive(Debug, thiserror::Error)]
pub enum CheckpointError {
    #[error("{path}: {source}")]
    Io {
        path: String,
        source: std::io::Error,
    },
    #[error("{path}: invalid manifest: {reason}")]
    Manifest { path: String, reason: String },
    #[error("{path}: sha256 mismatch for {file}: manifest says {expected}, file has {actual}")]
    Tampered {
        path: String,
        file: String,
        expected: String,
        actual: String,
    },
    #[error(
        "{path}: feature schema hash {found} is none this build knows ({expected}); \
         retrain the model with this build (`cac-train fit --features v2`)"
    )]
    SchemaMismatch {
        path: String,
        found: String,
        expected: String,
    },
    #[error(
        "{path}: {algorithm} is history-conditioned: its actions depend on the vehicle's trajectory so far, \
         which a request (position and time) does not carry; evaluate it with `cac-train eval` and serve a \
         state-conditioned model (e.g. gail, cgail, cac)"
    )]
    HistoryConditioned { path: String, algorithm: String },
    #[error("{path}: weights do not match the manifest's network: {reason}")]
    Weights { path: String, reason: String },
    #[error("{0}")]
    Invalid(String),
}

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> CheckpointError + '_ {
    move |source| CheckpointError::Io {
        path: path.display().to_string(),
        source,
    }
}

/// How a served distribution is made from the network's 10 outputs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PolicyHead {
    /// Softmax of logits (CAC, SAC, BC).
    Softmax,
    /// One-hot on the largest Q value (CQL).
    Greedy,
    /// Softmax of logits conditioned on the vehicle's trajectory so far through a GRU of width
    /// `history_hidden` (TrajGAIL): a stateless request cannot supply that, so [`crate::policy::Policy`]
    /// refuses it and [`crate::policy::HistoryPolicy`] (the evaluator's) loads it.
    HistorySoftmax { history_hidden: i64 },
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    pub format_version: u32,
    pub name: String,
    pub version: String,
    pub algorithm: String,
    pub created_at: DateTime<Utc>,
    pub feature_schema: FeatureSchema,
    pub normalization: Normalization,
    pub network: NetConfig,
    pub policy_head: PolicyHead,
    pub actions: Vec<String>,
    /// The effective training configuration (every hyper-parameter), step count and data set hash.
    #[serde(default)]
    pub training: serde_json::Value,
    #[serde(default)]
    pub dataset_hash: Option<String>,
    #[serde(default)]
    pub evaluation: Option<serde_json::Value>,
    /// sha256 (hex) of every weight file in the folder.
    pub files: BTreeMap<String, String>,
    pub city: City,
}

impl Manifest {
    /// This version's [`label`].
    pub fn label(&self) -> String {
        label(&self.name, &self.version)
    }

    fn check(&self, path: &Path) -> Result<(), CheckpointError> {
        let bad = |reason: String| CheckpointError::Manifest {
            path: path.display().to_string(),
            reason,
        };
        if self.format_version != FORMAT_VERSION {
            return Err(bad(format!(
                "format_version {} (this build reads {FORMAT_VERSION})",
                self.format_version
            )));
        }
        if self.actions != crate::action::Action::names() {
            return Err(bad(format!(
                "action list {:?} differs from this build's",
                self.actions
            )));
        }
        let schema = Schema::of_manifest(&self.feature_schema).ok_or_else(|| {
            CheckpointError::SchemaMismatch {
                path: path.display().to_string(),
                found: self.feature_schema.hash.clone(),
                expected: Schema::ALL
                    .map(|s| format!("v{}: {}", s.version(), s.hash()))
                    .join(", "),
            }
        })?;
        if schema != self.network.features {
            return Err(bad(format!(
                "the network reads {:?} features but the feature schema is {schema:?}",
                self.network.features
            )));
        }
        self.normalization.validate(schema).map_err(bad)?;
        self.network
            .validate()
            .map_err(|e| bad(format!("network: {e}")))?;
        if !self.files.contains_key(ACTOR_FILE) {
            return Err(bad(format!("no {ACTOR_FILE} listed")));
        }
        for name in self.files.keys() {
            if !is_plain_file_name(name) {
                return Err(bad(format!("file name {name:?} is not a plain file name")));
            }
        }
        Ok(())
    }
}

/// A single path component without separators or dots: the only names allowed for files, models and versions.
pub fn is_plain_file_name(name: &str) -> bool {
    let mut comps = Path::new(name).components();
    matches!(comps.next(), Some(Component::Normal(_)))
        && comps.next().is_none()
        && !name.starts_with('.')
}

pub fn sha256_file(path: &Path) -> Result<String, CheckpointError> {
    crate::files::sha256_file(path).map_err(io_err(path))
}

/// Fault injection for the crash test (`tests/checkpoint.rs`): with `CAC_FAULT_CRASH_AT` naming this point,
/// the process aborts here, as a power cut or `kill -9` would stop it (no destructors, no cleanup).
fn crash_point(point: &str) {
    if std::env::var_os("CAC_FAULT_CRASH_AT").is_some_and(|p| p == point) {
        eprintln!("CAC_FAULT_CRASH_AT={point}: aborting");
        std::process::abort();
    }
}

fn write_synced(path: &Path, bytes: &[u8]) -> Result<(), CheckpointError> {
    let mut f = fs::File::create(path).map_err(io_err(path))?;
    f.write_all(bytes).map_err(io_err(path))?;
    f.sync_all().map_err(io_err(path))
}

/// Writes one checkpoint version. `save` puts the weight files into the (temporary) folder it is given and
/// returns their names; their sha256 go into the manifest. The folder appears under `model_dir/<version>`
/// only when complete, and `latest` is then pointed at it.
pub fn write_version(
    model_dir: &Path,
    manifest: &mut Manifest,
    save: impl FnOnce(&Path) -> Result<Vec<String>, String>,
) -> Result<PathBuf, CheckpointError> {
    if !is_plain_file_name(&manifest.version) {
        return Err(CheckpointError::Invalid(format!(
            "version {:?} is not a plain name",
            manifest.version
        )));
    }
    fs::create_dir_all(model_dir).map_err(io_err(model_dir))?;
    let final_dir = model_dir.join(&manifest.version);
    if final_dir.exists() {
        return Err(CheckpointError::Invalid(format!(
            "{} already exists; versions are immutable",
            final_dir.display()
        )));
    }
    let tmp = tempfile::Builder::new()
        .prefix(&format!(".tmp-{}-", manifest.version))
        .tempdir_in(model_dir)
        .map_err(io_err(model_dir))?;
    let names = save(tmp.path()).map_err(CheckpointError::Invalid)?;
    crash_point("weights-written");
    manifest.files.clear();
    for name in names {
        if !is_plain_file_name(&name) {
            return Err(CheckpointError::Invalid(format!(
                "weight file name {name:?} is not plain"
            )));
        }
        let path = tmp.path().join(&name);
        let digest = sha256_file(&path)?;
        crate::files::sync_file(&path).map_err(io_err(&path))?;
        manifest.files.insert(name, digest);
    }
    manifest.check(tmp.path())?;
    let text = serde_json::to_vec_pretty(manifest).expect("manifest serialises");
    write_synced(&tmp.path().join(MANIFEST), &text)?;
    crate::files::sync_dir(tmp.path()).map_err(io_err(tmp.path()))?;
    crash_point("manifest-written");
    let tmp_path = tmp.keep();
    fs::rename(&tmp_path, &final_dir).map_err(io_err(&final_dir))?;
    // The rename is durable only once the parent folder is: before `latest` may name the version.
    crate::files::sync_dir(model_dir).map_err(io_err(model_dir))?;
    crash_point("version-renamed");
    set_latest(model_dir, &manifest.version)?;
    Ok(final_dir)
}

/// Points `model_dir/latest` at `version` atomically (write a temporary file, then rename over).
pub fn set_latest(model_dir: &Path, version: &str) -> Result<(), CheckpointError> {
    let tmp = model_dir.join(format!(".{LATEST}.tmp"));
    write_synced(&tmp, format!("{version}\n").as_bytes())?;
    crash_point("latest-written");
    fs::rename(&tmp, model_dir.join(LATEST)).map_err(io_err(model_dir))?;
    crate::files::sync_dir(model_dir).map_err(io_err(model_dir))
}

/// A version folder from either a version folder itself or a model folder with a `latest` pointer.
pub fn resolve(path: &Path) -> Result<PathBuf, CheckpointError> {
    if path.join(MANIFEST).is_file() {
        return Ok(path.to_path_buf());
    }
    let latest = path.join(LATEST);
    let version = fs::read_to_string(&latest).map_err(|_| {
        CheckpointError::Invalid(format!(
            "{} holds neither {MANIFEST} nor a {LATEST} pointer",
            path.display()
        ))
    })?;
    let version = version.trim();
    if !is_plain_file_name(version) {
        return Err(CheckpointError::Invalid(format!(
            "{}: {LATEST} names {version:?}, not a plain name",
            latest.display()
        )));
    }
    let dir = path.join(version);
    if !dir.join(MANIFEST).is_file() {
        return Err(CheckpointError::Invalid(format!(
            "{}: {LATEST} names {version}, which has no {MANIFEST}",
            path.display()
        )));
    }
    Ok(dir)
}

/// Reads and checks a manifest, and verifies the sha256 of every weight file it lists.
pub fn read_verified(version_dir: &Path) -> Result<Manifest, CheckpointError> {
    read_verified_files(version_dir).map(|(manifest, _)| manifest)
}

/// The bytes of a version's weight files as they were hashed: whoever builds a network from these parses
/// exactly what was verified, however the files change on disk meanwhile.
#[derive(Debug, Clone, Default)]
pub struct VerifiedFiles(std::collections::BTreeMap<String, Vec<u8>>);

impl VerifiedFiles {
    pub fn get(&self, name: &str) -> Option<&[u8]> {
        self.0.get(name).map(Vec::as_slice)
    }
}

/// [`read_verified`], keeping each weight file's bytes: every file is read once, hashed, and handed over.
/// A weight file that is a symbolic link is refused (it could point anywhere).
pub fn read_verified_files(
    version_dir: &Path,
) -> Result<(Manifest, VerifiedFiles), CheckpointError> {
    let path = version_dir.join(MANIFEST);
    let manifest = read_manifest(version_dir)?;
    let city = manifest
        .city
        .clone()
        .validated()
        .map_err(|e| CheckpointError::Manifest {
            path: path.display().to_string(),
            reason: e.to_string(),
        })?;
    let manifest = Manifest { city, ..manifest };
    manifest.check(version_dir)?;
    let mut files = VerifiedFiles::default();
    for (file, expected) in &manifest.files {
        files
            .0
            .insert(file.clone(), read_hashed(version_dir, file, expected)?);
    }
    Ok((manifest, files))
}

/// Versions in a model folder (folders with a manifest), oldest name first.
pub fn list_versions(model_dir: &Path) -> Result<Vec<String>, CheckpointError> {
    let mut out = Vec::new();
    for entry in fs::read_dir(model_dir).map_err(io_err(model_dir))? {
        let entry = entry.map_err(io_err(model_dir))?;
        let name = entry.file_name().to_string_lossy().into_owned();
        if is_plain_file_name(&name) && entry.path().join(MANIFEST).is_file() {
            out.push(name);
        }
    }
    out.sort();
    Ok(out)
}

/// Copies the served network of a checkpoint into a new serving-only version (no critics or optimiser state)
/// under `to_model_dir`, keeping the manifest's training record and adding `evaluation` when given, with the
/// files of `bundle` (or the source's own bundled profile and report).
pub fn export_serving(
    from: &Path,
    to_model_dir: &Path,
    version: &str,
    evaluation: Option<serde_json::Value>,
    bundle: Bundle,
) -> Result<PathBuf, CheckpointError> {
    let src = resolve(from)?;
    let mut manifest = read_verified(&src)?;
    manifest.name = to_model_dir
        .file_name()
        .and_then(|n| n.to_str())
        .unwrap_or("model")
        .to_string();
    manifest.version = version.to_string();
    manifest.created_at = Utc::now();
    if evaluation.is_some() {
        manifest.evaluation = evaluation;
    }
    if let serde_json::Value::Object(t) = &mut manifest.training {
        t.insert(
            "exported_from".into(),
            serde_json::Value::String(src.display().to_string()),
        );
    }
    let bundled = |name: &str| manifest.files.contains_key(name);
    let (keep_profile, keep_report) = (bundled(PROFILE_FILE), bundled(REPORT_FILE));
    write_version(to_model_dir, &mut manifest, |dir| {
        let copy = |from: &Path, name: &str| {
            fs::copy(from, dir.join(name))
                .map(|_| ())
                .map_err(|e| format!("{}: {e}", from.display()))
        };
        copy(&src.join(ACTOR_FILE), ACTOR_FILE)?;
        let mut names = vec![ACTOR_FILE.to_string()];
        if let Some(table) = bundle.profile_table {
            write_profile(table, &dir.join(PROFILE_FILE)).map_err(|e| e.to_string())?;
            names.push(PROFILE_FILE.to_string());
        } else if keep_profile {
            copy(&src.join(PROFILE_FILE), PROFILE_FILE)?;
            names.push(PROFILE_FILE.to_string());
        }
        match bundle.report {
            Some(page) => copy(page, REPORT_FILE)?,
            None if keep_report => copy(&src.join(REPORT_FILE), REPORT_FILE)?,
            None => return Ok(names),
        }
        names.push(REPORT_FILE.to_string());
        Ok(names)
    })
}

/// One file a version bundles (its profile, its report), checked against the manifest's sha256; None when
/// the version bundles no such file. Reads only that file, not the weights.
pub fn read_bundled(version_dir: &Path, name: &str) -> Result<Option<Vec<u8>>, CheckpointError> {
    let manifest = read_manifest(version_dir)?;
    match manifest.files.get(name) {
        Some(expected) => read_hashed(version_dir, name, expected).map(Some),
        None => Ok(None),
    }
}

/// A version's `manifest.json`, parsed (not yet checked against this build or its files).
fn read_manifest(version_dir: &Path) -> Result<Manifest, CheckpointError> {
    let path = version_dir.join(MANIFEST);
    let text = fs::read_to_string(&path).map_err(io_err(&path))?;
    serde_json::from_str(&text).map_err(|e| CheckpointError::Manifest {
        path: path.display().to_string(),
        reason: e.to_string(),
    })
}

/// The bytes of one of a version's files, refused when it is not a plain file (a link could point anywhere)
/// or its sha256 is not `expected`.
fn read_hashed(version_dir: &Path, file: &str, expected: &str) -> Result<Vec<u8>, CheckpointError> {
    let path = version_dir.join(file);
    let meta = fs::symlink_metadata(&path).map_err(io_err(&path))?;
    if !meta.file_type().is_file() {
        return Err(CheckpointError::Invalid(format!(
            "{}: weight file {file} is not a plain file (a link or a folder)",
            version_dir.display()
        )));
    }
    let bytes = fs::read(&path).map_err(io_err(&path))?;
    let actual = crate::files::sha256_bytes(&bytes);
    if actual != expected {
        return Err(CheckpointError::Tampered {
            path: version_dir.display().to_string(),
            file: file.to_string(),
            expected: expected.to_string(),
            actual,
        });
    }
    Ok(bytes)
}

/// Gzips a traffic table file into a checkpoint's [`PROFILE_FILE`] (best compression: it is written once
/// and shipped in the repository).
fn write_profile(table: &Path, to: &Path) -> std::io::Result<()> {
    let bytes = fs::read(table)?;
    let mut gz = flate2::write::GzEncoder::new(fs::File::create(to)?, flate2::Compression::best());
    gz.write_all(&bytes)?;
    gz.finish()?.sync_all()
}

/// The traffic profile bundled with a checkpoint version, verified against its manifest's sha256 and parsed
/// for the manifest's city; `None` when the version bundles none.
pub fn read_profile(
    version_dir: &Path,
) -> Result<Option<(Manifest, crate::tables::TrafficTable)>, CheckpointError> {
    let (manifest, files) = read_verified_files(version_dir)?;
    let Some(gz) = files.get(PROFILE_FILE) else {
        return Ok(None);
    };
    let mut bytes = Vec::new();
    std::io::Read::read_to_end(&mut flate2::read::GzDecoder::new(gz), &mut bytes)
        .map_err(io_err(&version_dir.join(PROFILE_FILE)))?;
    let table = crate::tables::TrafficTable::from_bytes(&bytes, &manifest.city, PROFILE_FILE)
        .map_err(|e| CheckpointError::Invalid(format!("{}: {e:#}", version_dir.display())))?;
    Ok(Some((manifest, table)))
}
