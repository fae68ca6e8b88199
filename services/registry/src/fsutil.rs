//! Crash-safe file writes: a temp file in the same folder, fsync, rename, fsync the folder.
//! A crash leaves either the old file or the new one, never a half-written file under the
//! final name.

use crate::error::IoError;
use std::io::Write;
use std::path::{Path, PathBuf};

fn temp_name(path: &Path) -> PathBuf {
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let nonce: u64 = rand::random();
    path.with_file_name(format!(".{name}.tmp-{}-{nonce:016x}", std::process::id()))
}

/// Writes `bytes` to a fresh temp file beside `path` and fsyncs it; returns the temp path.
pub fn write_temp(path: &Path, bytes: &[u8]) -> Result<PathBuf, IoError> {
    let tmp = temp_name(path);
    let mut f = std::fs::File::create(&tmp).map_err(|e| IoError::new("create", &tmp, e))?;
    f.write_all(bytes)
        .and_then(|_| f.sync_all())
        .map_err(|e| IoError::new("write", &tmp, e))?;
    Ok(tmp)
}

/// Fsyncs a folder so a rename or link in it survives a power cut.
pub fn sync_dir(dir: &Path) -> Result<(), IoError> {
    #[cfg(unix)]
    {
        std::fs::File::open(dir)
            .and_then(|d| d.sync_all())
            .map_err(|e| IoError::new("fsync dir", dir, e))?;
    }
    #[cfg(not(unix))]
    let _ = dir;
    Ok(())
}

/// Atomically replaces `path` with `bytes`.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), IoError> {
    let tmp = write_temp(path, bytes)?;
    std::fs::rename(&tmp, path).map_err(|e| {
        let _ = std::fs::remove_file(&tmp);
        IoError::new("rename", path, e)
    })?;
    sync_dir(path.parent().unwrap_or(Path::new(".")))
}

/// Atomically creates `path` with `bytes`; fails with `AlreadyExists` (as an [`IoError`]
/// whose source has that kind) when `path` exists. Uses a hard link, which never replaces.
pub fn create_atomic(path: &Path, bytes: &[u8]) -> Result<(), IoError> {
    let tmp = write_temp(path, bytes)?;
    let r = std::fs::hard_link(&tmp, path);
    let _ = std::fs::remove_file(&tmp);
    r.map_err(|e| IoError::new("link", path, e))?;
    sync_dir(path.parent().unwrap_or(Path::new(".")))
}
