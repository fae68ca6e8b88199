//! The fleet's ed25519 key pair: created once with `skylane keys init DIR` (never inside a
//! repository), the secret half used only by whoever publishes, the public half given to
//! every drone. Files hold the 32 key bytes as hex.

use crate::error::{IoError, KeyError};
use ed25519_dalek::{SigningKey, VerifyingKey};
use sha2::{Digest, Sha256};
use std::path::{Path, PathBuf};

/// File name of the secret key in a key directory.
pub const SECRET_KEY_FILE: &str = "fleet.key";
/// File name of the public key in a key directory.
pub const PUBLIC_KEY_FILE: &str = "fleet.pub";

/// The git repository (the folder holding `.git`) that contains `dir`, if any. Looks from
/// the nearest existing ancestor of `dir` upwards.
pub fn enclosing_repository(dir: &Path) -> Option<PathBuf> {
    let abs = if dir.is_absolute() {
        dir.to_path_buf()
    } else {
        std::env::current_dir().ok()?.join(dir)
    };
    let existing = abs.ancestors().find(|a| a.exists())?;
    let canon = existing.canonicalize().ok()?;
    canon
        .ancestors()
        .find(|a| a.join(".git").exists())
        .map(Path::to_path_buf)
}

/// Paths of the two key files written by [`init_keys`].
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct KeyPaths {
    /// The secret key (mode 0600).
    pub secret: PathBuf,
    /// The public key.
    pub public: PathBuf,
}

/// Creates a fresh key pair in `dir`. Refuses a `dir` inside a git repository and never
/// overwrites an existing key.
pub fn init_keys(dir: &Path) -> Result<(KeyPaths, VerifyingKey), KeyError> {
    if let Some(repo) = enclosing_repository(dir) {
        return Err(KeyError::InsideRepository {
            dir: dir.to_path_buf(),
            repo,
        });
    }
    let paths = KeyPaths {
        secret: dir.join(SECRET_KEY_FILE),
        public: dir.join(PUBLIC_KEY_FILE),
    };
    for p in [&paths.secret, &paths.public] {
        if p.exists() {
            return Err(KeyError::Exists(p.clone()));
        }
    }
    std::fs::create_dir_all(dir).map_err(|e| IoError::new("create dir", dir, e))?;
    let seed: [u8; 32] = rand::random();
    let sk = SigningKey::from_bytes(&seed);
    let vk = sk.verifying_key();
    write_private(&paths.secret, hex::encode(sk.to_bytes()).as_bytes())?;
    crate::fsutil::write_atomic(
        &paths.public,
        format!("{}\n", hex::encode(vk.to_bytes())).as_bytes(),
    )?;
    Ok((paths, vk))
}

fn write_private(path: &Path, bytes: &[u8]) -> Result<(), IoError> {
    use std::io::Write;
    let mut opts = std::fs::OpenOptions::new();
    opts.write(true).create_new(true);
    #[cfg(unix)]
    {
        use std::os::unix::fs::OpenOptionsExt;
        opts.mode(0o600);
    }
    let mut f = opts
        .open(path)
        .map_err(|e| IoError::new("create", path, e))?;
    f.write_all(bytes)
        .and_then(|_| f.write_all(b"\n"))
        .and_then(|_| f.sync_all())
        .map_err(|e| IoError::new("write", path, e))
}

fn read_key_bytes(path: &Path) -> Result<[u8; 32], KeyError> {
    let text = std::fs::read_to_string(path).map_err(|e| IoError::new("read", path, e))?;
    let bytes = hex::decode(text.trim()).map_err(|_| KeyError::Malformed(path.to_path_buf()))?;
    bytes
        .try_into()
        .map_err(|_| KeyError::Malformed(path.to_path_buf()))
}

/// Loads a secret key file (or a key directory holding [`SECRET_KEY_FILE`]).
pub fn load_signing_key(path: &Path) -> Result<SigningKey, KeyError> {
    let p = if path.is_dir() {
        path.join(SECRET_KEY_FILE)
    } else {
        path.to_path_buf()
    };
    Ok(SigningKey::from_bytes(&read_key_bytes(&p)?))
}

/// Loads a public key file (or a key directory holding [`PUBLIC_KEY_FILE`]).
pub fn load_verifying_key(path: &Path) -> Result<VerifyingKey, KeyError> {
    let p = if path.is_dir() {
        path.join(PUBLIC_KEY_FILE)
    } else {
        path.to_path_buf()
    };
    VerifyingKey::from_bytes(&read_key_bytes(&p)?).map_err(|_| KeyError::Malformed(p))
}

/// Short id of a public key: the first 16 hex digits of its sha256.
pub fn key_id(vk: &VerifyingKey) -> String {
    hex::encode(Sha256::digest(vk.to_bytes()))[..16].to_string()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn init_refuses_repo_and_overwrite() {
        let d = tempfile::tempdir().expect("tmp");
        let (paths, vk) = init_keys(&d.path().join("keys")).expect("init");
        assert_eq!(load_verifying_key(&paths.public).expect("pub"), vk);
        assert_eq!(
            load_signing_key(&d.path().join("keys"))
                .expect("sk")
                .verifying_key(),
            vk
        );
        assert!(matches!(
            init_keys(&d.path().join("keys")),
            Err(KeyError::Exists(_))
        ));
        // This source tree is a git repository.
        let inside = Path::new(env!("CARGO_MANIFEST_DIR")).join("target-keys-test");
        assert!(matches!(
            init_keys(&inside),
            Err(KeyError::InsideRepository { .. })
        ));
        assert!(!inside.exists());
        #[cfg(unix)]
        {
            use std::os::unix::fs::PermissionsExt;
            let mode = std::fs::metadata(&paths.secret)
                .expect("m")
                .permissions()
                .mode();
            assert_eq!(mode & 0o777, 0o600);
        }
    }
}
