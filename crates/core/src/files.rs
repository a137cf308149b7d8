//! Files written once and checked later: content hashes and atomic folder writes.
use std::io::Read;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use sha2::{Digest, Sha256};

/// The sha256 (hex) of a file's bytes, read in 64 KiB pieces.
pub fn sha256_file(path: &Path) -> std::io::Result<String> {
    let mut f = std::fs::File::open(path)?;
    let mut h = Sha256::new();
    let mut buf = vec![0u8; 1 << 16];
    loop {
        let n = f.read(&mut buf)?;
        if n == 0 {
            break;
        }
        h.update(&buf[..n]);
    }
    Ok(hex::encode(h.finalize()))
}

/// The sha256 (hex) of bytes in memory.
pub fn sha256_bytes(bytes: &[u8]) -> String {
    hex::encode(Sha256::digest(bytes))
}

/// Flushes a file's contents to disk.
pub fn sync_file(path: &Path) -> std::io::Result<()> {
    std::fs::File::open(path)?.sync_all()
}

/// Flushes a folder's entries (a rename into it, a new file) to disk: without it a crash can lose a rename
/// whose file contents were already synced.
pub fn sync_dir(path: &Path) -> std::io::Result<()> {
    std::fs::File::open(path)?.sync_all()
}

/// Every plain file directly in `dir`, then `dir` itself, flushed to disk.
pub fn sync_tree(dir: &Path) -> std::io::Result<()> {
    for entry in std::fs::read_dir(dir)? {
        let entry = entry?;
        if entry.file_type()?.is_file() {
            sync_file(&entry.path())?;
        }
    }
    sync_dir(dir)
}

/// Writes `dir` through a temporary sibling folder that is renamed into place, so a failure leaves no partial
/// folder; an existing `dir` is replaced only after the new one is complete.
pub fn write_dir_atomic(dir: &Path, fill: impl FnOnce(&Path) -> Result<()>) -> Result<()> {
    let staged = StagedDir::new(dir)?;
    fill(staged.path())?;
    staged.commit()
}

/// A folder being written beside its final place ([`write_dir_atomic`] for writers that cannot be one
/// closure, such as an async stream): dropped uncommitted, it is removed.
pub struct StagedDir {
    tmp: tempfile::TempDir,
    dir: PathBuf,
    parent: PathBuf,
}

impl StagedDir {
    pub fn new(dir: &Path) -> Result<StagedDir> {
        let parent = match dir.parent() {
            Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
            _ => PathBuf::from("."),
        };
        std::fs::create_dir_all(&parent)
            .with_context(|| format!("creating {}", parent.display()))?;
        let name = dir
            .file_name()
            .map(|n| n.to_string_lossy().to_string())
            .unwrap_or_else(|| "out".into());
        let tmp = tempfile::Builder::new()
            .prefix(&format!(".{name}.tmp-"))
            .tempdir_in(&parent)?;
        Ok(StagedDir {
            tmp,
            dir: dir.to_path_buf(),
            parent,
        })
    }

    /// Where to write.
    pub fn path(&self) -> &Path {
        self.tmp.path()
    }

    /// Syncs the folder and renames it into place (replacing an existing one).
    pub fn commit(self) -> Result<()> {
        let StagedDir { tmp, dir, parent } = self;
        sync_tree(tmp.path()).with_context(|| format!("syncing {}", tmp.path().display()))?;
        let tmp = tmp.keep();
        let name = dir
            .file_name()
            .map(|n| n.to_string_lossy().to_string())
            .unwrap_or_else(|| "out".into());
        if dir.exists() {
            let old = parent.join(format!(".{name}.old-{}", std::process::id()));
            std::fs::rename(&dir, &old)
                .with_context(|| format!("moving away old {}", dir.display()))?;
            std::fs::rename(&tmp, &dir)?;
            std::fs::remove_dir_all(&old).ok();
        } else {
            std::fs::rename(&tmp, &dir)
                .with_context(|| format!("renaming into {}", dir.display()))?;
        }
        sync_dir(&parent).with_context(|| format!("syncing {}", parent.display()))?;
        Ok(())
    }
}
