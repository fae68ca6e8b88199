//! Secret files, written and checked in one place: private keys (the registry's signing and
//! root keys, the fleet's certificate keys) live in folders only their owner may enter
//! (0700) and files only their owner may read (0600), and a key others can read is refused
//! before it is used. Used by `skylane-registry`'s keys and by [`crate::certs`] and
//! [`crate::config`] for the certificates.

use std::path::{Path, PathBuf};

/// Mode of a folder holding secrets: its owner only.
pub const PRIVATE_DIR_MODE: u32 = 0o700;
/// Mode of a secret file: read and write by its owner only.
pub const PRIVATE_FILE_MODE: u32 = 0o600;
/// Permission bits that open a file or folder to its group or others.
const OPEN_TO_OTHERS: u32 = 0o077;

/// Errors writing or checking a secret file.
#[derive(Debug, thiserror::Error)]
pub enum SecretError {
    /// A file or folder operation failed.
    #[error("{op} {}: {source}", path.display())]
    Io {
        /// What was being done ("create dir", "chmod", "write", "stat", ...).
        op: &'static str,
        /// The file or folder.
        path: PathBuf,
        /// Why.
        source: std::io::Error,
    },
    /// The secret is not a regular file.
    #[error("{}: not a file", path.display())]
    NotAFile {
        /// The path.
        path: PathBuf,
    },
    /// The secret file can be read or written by its group or others.
    #[error("{} has mode {mode:03o}: a secret must be readable by its owner only", path.display())]
    OpenFile {
        /// The file.
        path: PathBuf,
        /// Its permission bits.
        mode: u32,
    },
    /// The folder holding the secret can be entered by its group or others.
    #[error("{} has mode {mode:03o}: a folder of secrets must be its owner's only", path.display())]
    OpenFolder {
        /// The folder.
        path: PathBuf,
        /// Its permission bits.
        mode: u32,
    },
}

fn io<'a>(op: &'static str, path: &'a Path) -> impl FnOnce(std::io::Error) -> SecretError + 'a {
    move |source| SecretError::Io {
        op,
        path: path.to_path_buf(),
        source,
    }
}

/// Creates `dir` (and its parents) as a folder only its owner may enter (0700); an existing
/// folder (made by hand, or under a loose umask) is closed too.
pub fn private_dir(dir: &Path) -> Result<(), SecretError> {
    let mut b = std::fs::DirBuilder::new();
    b.recursive(true);
    #[cfg(unix)]
    std::os::unix::fs::DirBuilderExt::mode(&mut b, PRIVATE_DIR_MODE);
    b.create(dir).map_err(io("create dir", dir))?;
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        std::fs::set_permissions(dir, std::fs::Permissions::from_mode(PRIVATE_DIR_MODE))
            .map_err(io("chmod", dir))?;
    }
    Ok(())
}

/// Writes `bytes` to `path` atomically as a secret: a fresh 0600 file beside it (created
/// new, never an existing one others could have opened), fsync, rename over `path`, fsync
/// the folder. A failed write leaves `path` as it was.
pub fn write_private(path: &Path, bytes: &[u8]) -> Result<(), SecretError> {
    use std::io::Write;
    let dir = path
        .parent()
        .filter(|d| !d.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    // Unique per process and call; created new, so a name taken by anyone is an error.
    static SEQ: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
    let seq = SEQ.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.subsec_nanos());
    let tmp = dir.join(format!(
        ".secret.tmp-{}-{seq}-{nanos:08x}",
        std::process::id()
    ));
    let mut opts = std::fs::OpenOptions::new();
    opts.write(true).create_new(true);
    #[cfg(unix)]
    std::os::unix::fs::OpenOptionsExt::mode(&mut opts, PRIVATE_FILE_MODE);
    let mut f = opts.open(&tmp).map_err(io("create", &tmp))?;
    let written = f.write_all(bytes).and_then(|_| f.sync_all());
    drop(f);
    if let Err(e) = written.and_then(|_| std::fs::rename(&tmp, path)) {
        let _ = std::fs::remove_file(&tmp);
        return Err(io("write", path)(e));
    }
    #[cfg(unix)]
    std::fs::File::open(dir)
        .and_then(|d| d.sync_all())
        .map_err(io("fsync dir", dir))?;
    Ok(())
}

/// Refuses a secret file that is not a regular file, or that it or its folder is open to
/// the group or others (any of the 0077 bits).
pub fn check_private(path: &Path) -> Result<(), SecretError> {
    let meta = std::fs::metadata(path).map_err(io("stat", path))?;
    if !meta.is_file() {
        return Err(SecretError::NotAFile {
            path: path.to_path_buf(),
        });
    }
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        let mode = meta.permissions().mode() & 0o777;
        if mode & OPEN_TO_OTHERS != 0 {
            return Err(SecretError::OpenFile {
                path: path.to_path_buf(),
                mode,
            });
        }
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            let mode = std::fs::metadata(dir)
                .map_err(io("stat", dir))?
                .permissions()
                .mode()
                & 0o777;
            if mode & OPEN_TO_OTHERS != 0 {
                return Err(SecretError::OpenFolder {
                    path: dir.to_path_buf(),
                    mode,
                });
            }
        }
    }
    Ok(())
}

#[cfg(all(test, unix))]
mod tests {
    use super::*;
    use std::os::unix::fs::PermissionsExt;

    fn mode(p: &Path) -> u32 {
        std::fs::metadata(p).expect("stat").permissions().mode() & 0o777
    }

    #[test]
    fn secrets_are_written_owner_only_and_open_ones_are_refused() {
        let tmp = tempfile::tempdir().expect("tmp");
        let dir = tmp.path().join("a/b");
        private_dir(&dir).expect("dir");
        assert_eq!(mode(&dir), 0o700);
        let key = dir.join("key.pem");
        write_private(&key, b"one").expect("write");
        write_private(&key, b"two").expect("replace");
        assert_eq!(std::fs::read(&key).expect("read"), b"two");
        assert_eq!(mode(&key), 0o600);
        assert_eq!(
            std::fs::read_dir(&dir).expect("ls").count(),
            1,
            "no temp left"
        );
        check_private(&key).expect("private");
        // A folder opened by hand is closed again by private_dir.
        std::fs::set_permissions(&dir, std::fs::Permissions::from_mode(0o755)).expect("chmod");
        let e = check_private(&key).expect_err("open folder");
        assert!(
            matches!(e, SecretError::OpenFolder { mode: 0o755, .. }),
            "{e}"
        );
        private_dir(&dir).expect("dir");
        assert_eq!(mode(&dir), 0o700);
        std::fs::set_permissions(&key, std::fs::Permissions::from_mode(0o640)).expect("chmod");
        let e = check_private(&key).expect_err("open file");
        assert!(
            matches!(e, SecretError::OpenFile { mode: 0o640, .. }),
            "{e}"
        );
        assert!(matches!(
            check_private(&dir).expect_err("a folder"),
            SecretError::NotAFile { .. }
        ));
        assert!(matches!(
            check_private(&dir.join("none")).expect_err("missing"),
            SecretError::Io { op: "stat", .. }
        ));
    }
}
