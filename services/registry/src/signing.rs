//! The fleet's keys on disk, in two levels (The Update Framework's root and online keys).
//!
//! ```text
//! ROOT_DIR/ (0700; keep it offline, e.g. on removable media, and bring it out only for
//!            `skylane keys init` and `skylane keys rotate`)
//!   root.key      the root's secret (0600): signs nothing but the key list
//!   root.pub      its public half (a copy)
//! DIR/ (0700; on the machine that runs `skylane registry publish`)
//!   root.pub      the fleet's trust anchor: give it to every drone and to the registry
//!   signing.key   the current online signing key's secret (0600): signs manifests
//!   keylist.json  the root-signed list of signing keys in force, with its expiry
//! ```
//! `skylane keys init DIR --root ROOT_DIR` makes the root key, a first signing key and the
//! list (version 1) naming it. `skylane keys rotate DIR --root ROOT_DIR` makes a new
//! signing key and a new list (one version higher) naming only it: the old key is retired
//! and its secret removed. `skylane keys rotate-root DIR --root ROOT_DIR` replaces the root
//! itself (TUF's root rotation): a new root key, a link (root version N+1) signed by the old
//! root and the new, and the key list re-signed by the new root (one version higher, the
//! same signing keys) carrying every link; the old root's secret is replaced by the new
//! one's. `DIR/root.pub` stays the fleet's first root, the anchor drones were given: they
//! follow the chain from it. Neither folder may be inside a git repository, nor inside the
//! other. Key files hold the 32 key bytes as hex; secrets are written 0600 in 0700 folders
//! and refused on load when others can read them.

use crate::error::{IoError, KeyError};
use crate::keylist::{
    follow_chain, listed, KeyListBody, SignedKeyList, SignedRoot, TrustedRoot,
    KEY_LIST_FORMAT_VERSION,
};
use crate::now_unix_s;
use ed25519_dalek::{SigningKey, VerifyingKey};
use sha2::{Digest, Sha256};
use skylane_zenoh::secret::{self, SecretError};
use std::path::{Path, PathBuf};
use std::time::Duration;

/// File name of the root's secret key in the root key folder.
pub const ROOT_SECRET_FILE: &str = "root.key";
/// File name of the public key every drone and the registry hold: the root's.
pub const PUBLIC_KEY_FILE: &str = "root.pub";
/// File name of the online signing key's secret in the key folder.
pub const SIGNING_KEY_FILE: &str = "signing.key";
/// File name of the root-signed key list in the key folder.
pub const KEY_LIST_FILE: &str = "keylist.json";
/// The secret key file of earlier, single-level builds (refused with a clear message).
const LEGACY_SECRET_FILE: &str = "fleet.key";

/// The git repository (the folder holding `.git`) that contains `dir`, if any. Looks from
/// the nearest existing ancestor of `dir` upwards.
pub fn enclosing_repository(dir: &Path) -> Option<PathBuf> {
    let abs = absolute(dir)?;
    let existing = abs.ancestors().find(|a| a.exists())?;
    let canon = existing.canonicalize().ok()?;
    canon
        .ancestors()
        .find(|a| a.join(".git").exists())
        .map(Path::to_path_buf)
}

fn absolute(dir: &Path) -> Option<PathBuf> {
    if dir.is_absolute() {
        Some(dir.to_path_buf())
    } else {
        Some(std::env::current_dir().ok()?.join(dir))
    }
}

/// The root key folder used when none is given: `<DIR>-root`, beside the key folder (not
/// inside it). Move it offline after `keys init`.
pub fn default_root_dir(dir: &Path) -> PathBuf {
    let name = dir
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "keys".into());
    dir.with_file_name(format!("{name}-root"))
}

/// `now + d` in Unix seconds, refusing a zero or absurd duration.
pub fn expiry_from_now(d: Duration) -> Result<u64, KeyError> {
    if d.is_zero() || d.as_secs() > 100 * 365 * 24 * 3600 {
        return Err(KeyError::BadExpiry(d));
    }
    Ok(now_unix_s() + d.as_secs().max(1))
}

/// What `keys init` wrote.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct KeyInit {
    /// The root's secret key file (move its folder offline).
    pub root_secret: PathBuf,
    /// The root's public key in the key folder (give it to drones and the registry).
    pub root_public: PathBuf,
    /// The online signing key's secret.
    pub signing_secret: PathBuf,
    /// The root-signed key list.
    pub key_list: PathBuf,
    /// The root key's id.
    pub root_key_id: String,
    /// The signing key's id.
    pub signing_key_id: String,
    /// The list's expiry, Unix seconds.
    pub list_expires_unix_s: u64,
}

/// What `keys rotate` did.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Rotation {
    /// Ids of the keys the new list no longer holds.
    pub retired: Vec<String>,
    /// Id of the new signing key.
    pub new_key_id: String,
    /// Version of the new list.
    pub list_version: u64,
    /// The new list's expiry, Unix seconds.
    pub list_expires_unix_s: u64,
}

/// What `keys rotate-root` did.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RootRotation {
    /// The new root's version in the chain.
    pub root_version: u64,
    /// Id of the new root key.
    pub new_root_key_id: String,
    /// Id of the root it replaced.
    pub previous_root_key_id: String,
    /// Version of the re-signed key list.
    pub list_version: u64,
    /// The new list's expiry, Unix seconds.
    pub list_expires_unix_s: u64,
}

/// File the new root's secret is written to before it replaces `root.key` (a crash in
/// between leaves it there, named in the error of the next rotation).
const NEXT_ROOT_SECRET_FILE: &str = "root.key.next";

/// The key list of `dir` verified from its anchor, and the root it reached; refuses a root
/// secret that is not that root.
fn current_root(
    dir: &Path,
    root_dir: &Path,
    root: &SigningKey,
) -> Result<(SignedKeyList, KeyListBody, TrustedRoot), KeyError> {
    let anchor = load_verifying_key(&dir.join(PUBLIC_KEY_FILE))?;
    let (signed, body) = read_list(dir, &anchor)?;
    let reached = follow_chain(TrustedRoot::anchor(anchor), &signed.root_chain).map_err(|why| {
        KeyError::KeyList {
            path: dir.join(KEY_LIST_FILE),
            why,
        }
    })?;
    if reached.key != root.verifying_key() {
        return Err(KeyError::KeyList {
            path: root_dir.join(ROOT_SECRET_FILE),
            why: crate::error::KeyListError::BadSignature(format!(
                "this root secret (key id {}) is not the fleet's current root {} (root version {}, reached from {} through the key list's chain)",
                key_id(&root.verifying_key()),
                key_id(&reached.key),
                reached.version.unwrap_or(1),
                dir.join(PUBLIC_KEY_FILE).display()
            )),
        });
    }
    Ok((signed, body, reached))
}

/// Rotates the root key: a new root (version N+1) signed by the current one from
/// `root_dir` and by itself, the key list re-signed by it one version higher (the same
/// signing keys and threshold, expiring after `list_expiry`) with the whole chain, and the
/// new root's secret in place of the old one's. Drones that see the new list follow the
/// chain; re-sign the routes so that every manifest carries it.
pub fn rotate_root(
    dir: &Path,
    root_dir: &Path,
    list_expiry: Duration,
) -> Result<RootRotation, KeyError> {
    check_apart(dir, root_dir)?;
    refuse_legacy(dir)?;
    let expires = expiry_from_now(list_expiry)?;
    let next = root_dir.join(NEXT_ROOT_SECRET_FILE);
    if next.exists() {
        return Err(KeyError::Exists(next));
    }
    let old_root = load_root_secret(root_dir)?;
    let (signed, old, reached) = current_root(dir, root_dir, &old_root)?;
    let version = reached
        .version
        .unwrap_or(crate::keylist::FIRST_ROOT_VERSION)
        + 1;
    let new_root = new_key();
    let link = SignedRoot::sign(version, &old_root, &new_root, now_unix_s()).map_err(|why| {
        KeyError::KeyList {
            path: dir.join(KEY_LIST_FILE),
            why,
        }
    })?;
    let mut list = SignedKeyList::sign(
        &KeyListBody {
            format_version: KEY_LIST_FORMAT_VERSION,
            version: old.version + 1,
            issued_unix_s: now_unix_s(),
            expires_unix_s: expires,
            keys: old.keys.clone(),
            threshold: old.threshold,
        },
        &new_root,
    )
    .map_err(|why| KeyError::KeyList {
        path: dir.join(KEY_LIST_FILE),
        why,
    })?;
    list.root_chain = signed.root_chain.clone();
    list.root_chain.push(link);
    // The new secret first (beside the old), then the list, then the secret replaces the
    // old one: a crash leaves either the old list with the old root, or the new list with
    // the new root's secret in root.key.next (move it to root.key).
    write_private_atomic(&next, hex::encode(new_root.to_bytes()).as_bytes())?;
    write_list(dir, &list)?;
    let secret = root_dir.join(ROOT_SECRET_FILE);
    std::fs::rename(&next, &secret).map_err(|e| IoError::new("rename", &secret, e))?;
    crate::fsutil::sync_dir(root_dir)?;
    let root_pub = format!("{}\n", hex::encode(new_root.verifying_key().to_bytes()));
    crate::fsutil::write_atomic(&root_dir.join(PUBLIC_KEY_FILE), root_pub.as_bytes())?;
    Ok(RootRotation {
        root_version: version,
        new_root_key_id: key_id(&new_root.verifying_key()),
        previous_root_key_id: key_id(&old_root.verifying_key()),
        list_version: old.version + 1,
        list_expires_unix_s: expires,
    })
}

fn check_apart(dir: &Path, root: &Path) -> Result<(), KeyError> {
    let (Some(a), Some(b)) = (absolute(dir), absolute(root)) else {
        return Ok(());
    };
    let canon = |p: &Path| {
        // Resolve what exists (symlinks), keep the rest as given.
        let existing = p.ancestors().find(|x| x.exists()).unwrap_or(p);
        let rest = p.strip_prefix(existing).unwrap_or(Path::new(""));
        existing
            .canonicalize()
            .unwrap_or_else(|_| existing.to_path_buf())
            .join(rest)
    };
    let (a, b) = (canon(&a), canon(&b));
    if a.starts_with(&b) || b.starts_with(&a) {
        return Err(KeyError::RootWithSigningKeys {
            dir: dir.to_path_buf(),
            root: root.to_path_buf(),
        });
    }
    Ok(())
}

fn refuse_repository(dir: &Path) -> Result<(), KeyError> {
    match enclosing_repository(dir) {
        Some(repo) => Err(KeyError::InsideRepository {
            dir: dir.to_path_buf(),
            repo,
        }),
        None => Ok(()),
    }
}

fn refuse_legacy(dir: &Path) -> Result<(), KeyError> {
    if dir.join(LEGACY_SECRET_FILE).exists() && !dir.join(SIGNING_KEY_FILE).exists() {
        return Err(KeyError::LegacyLayout(dir.to_path_buf()));
    }
    Ok(())
}

/// A secret-file error as a key error (an open file or folder names the mode to set).
fn secret_error(e: SecretError) -> KeyError {
    match e {
        SecretError::Io { op, path, source } => KeyError::Io(IoError::new(op, path, source)),
        SecretError::OpenFile { path, mode } => KeyError::OpenPermissions {
            path,
            mode,
            want: secret::PRIVATE_FILE_MODE,
        },
        SecretError::OpenFolder { path, mode } => KeyError::OpenPermissions {
            path,
            mode,
            want: secret::PRIVATE_DIR_MODE,
        },
        SecretError::NotAFile { path } => KeyError::Io(IoError::new(
            "read",
            path,
            std::io::Error::new(std::io::ErrorKind::InvalidInput, "not a file"),
        )),
    }
}

fn private_dir(dir: &Path) -> Result<(), KeyError> {
    secret::private_dir(dir).map_err(secret_error)
}

/// Writes a secret key file (hex and a newline) atomically, 0600 ([`secret::write_private`]).
fn write_private_atomic(path: &Path, bytes: &[u8]) -> Result<(), KeyError> {
    let mut line = bytes.to_vec();
    line.push(b'\n');
    secret::write_private(path, &line).map_err(secret_error)
}

/// Refuses a secret key file (or its folder) that others can read or write.
fn check_private(path: &Path) -> Result<(), KeyError> {
    secret::check_private(path).map_err(secret_error)
}

fn new_key() -> SigningKey {
    SigningKey::from_bytes(&rand::random::<[u8; 32]>())
}

fn sign_list(
    root: &SigningKey,
    version: u64,
    keys: &[VerifyingKey],
    expires_unix_s: u64,
) -> Result<SignedKeyList, KeyError> {
    SignedKeyList::sign(
        &KeyListBody {
            format_version: KEY_LIST_FORMAT_VERSION,
            version,
            issued_unix_s: now_unix_s(),
            expires_unix_s,
            keys: keys.iter().map(listed).collect(),
            threshold: 1,
        },
        root,
    )
    .map_err(|why| KeyError::KeyList {
        path: PathBuf::from(KEY_LIST_FILE),
        why,
    })
}

fn write_list(dir: &Path, list: &SignedKeyList) -> Result<PathBuf, KeyError> {
    let path = dir.join(KEY_LIST_FILE);
    let json = list.to_json().map_err(|why| KeyError::KeyList {
        path: path.clone(),
        why,
    })?;
    crate::fsutil::write_atomic(&path, json.as_bytes())?;
    Ok(path)
}

/// Creates the root key in `root_dir` and a first signing key with its key list (version
/// 1, expiring after `list_expiry`) in `dir`. Refuses folders inside a git repository or
/// inside each other, and never overwrites an existing key.
pub fn init_keys(dir: &Path, root_dir: &Path, list_expiry: Duration) -> Result<KeyInit, KeyError> {
    refuse_repository(dir)?;
    refuse_repository(root_dir)?;
    check_apart(dir, root_dir)?;
    refuse_legacy(dir)?;
    let out = KeyInit {
        root_secret: root_dir.join(ROOT_SECRET_FILE),
        root_public: dir.join(PUBLIC_KEY_FILE),
        signing_secret: dir.join(SIGNING_KEY_FILE),
        key_list: dir.join(KEY_LIST_FILE),
        root_key_id: String::new(),
        signing_key_id: String::new(),
        list_expires_unix_s: expiry_from_now(list_expiry)?,
    };
    for p in [
        &out.root_secret,
        &root_dir.join(PUBLIC_KEY_FILE),
        &out.root_public,
        &out.signing_secret,
        &out.key_list,
    ] {
        if p.exists() {
            return Err(KeyError::Exists(p.clone()));
        }
    }
    private_dir(root_dir)?;
    private_dir(dir)?;
    let root = new_key();
    let signing = new_key();
    let list = sign_list(
        &root,
        1,
        &[signing.verifying_key()],
        out.list_expires_unix_s,
    )?;
    write_private_atomic(&out.root_secret, hex::encode(root.to_bytes()).as_bytes())?;
    let root_pub = format!("{}\n", hex::encode(root.verifying_key().to_bytes()));
    crate::fsutil::write_atomic(&root_dir.join(PUBLIC_KEY_FILE), root_pub.as_bytes())?;
    crate::fsutil::write_atomic(&out.root_public, root_pub.as_bytes())?;
    write_private_atomic(
        &out.signing_secret,
        hex::encode(signing.to_bytes()).as_bytes(),
    )?;
    write_list(dir, &list)?;
    Ok(KeyInit {
        root_key_id: key_id(&root.verifying_key()),
        signing_key_id: key_id(&signing.verifying_key()),
        ..out
    })
}

/// Retires the signing key(s) of `dir`'s key list: a new signing key, a new list one
/// version higher naming only it (signed with the root key from `root_dir`, expiring after
/// `list_expiry`), the old secret removed. Manifests signed before stay in the store; drones
/// that have seen the new list refuse them, so re-sign the routes' current versions with
/// the new key ([`crate::Store::resign`]).
pub fn rotate_keys(
    dir: &Path,
    root_dir: &Path,
    list_expiry: Duration,
) -> Result<Rotation, KeyError> {
    check_apart(dir, root_dir)?;
    refuse_legacy(dir)?;
    let expires = expiry_from_now(list_expiry)?;
    let root = load_root_secret(root_dir)?;
    let (signed, old, _) = current_root(dir, root_dir, &root)?;
    let signing = new_key();
    let mut list = sign_list(&root, old.version + 1, &[signing.verifying_key()], expires)?;
    list.root_chain = signed.root_chain;
    let new_id = key_id(&signing.verifying_key());
    // The list first: a crash before the secret's rename leaves a list naming a key that
    // is not there, which `load_signer` reports (and rotating again repairs).
    write_list(dir, &list)?;
    write_private_atomic(
        &dir.join(SIGNING_KEY_FILE),
        hex::encode(signing.to_bytes()).as_bytes(),
    )?;
    Ok(Rotation {
        retired: old
            .keys
            .iter()
            .map(|k| k.key_id.clone())
            .filter(|k| *k != new_id)
            .collect(),
        new_key_id: new_id,
        list_version: old.version + 1,
        list_expires_unix_s: expires,
    })
}

fn read_key_bytes(path: &Path) -> Result<[u8; 32], KeyError> {
    let text = std::fs::read_to_string(path).map_err(|e| IoError::new("read", path, e))?;
    let bytes = hex::decode(text.trim()).map_err(|_| KeyError::Malformed(path.to_path_buf()))?;
    bytes
        .try_into()
        .map_err(|_| KeyError::Malformed(path.to_path_buf()))
}

fn read_list(dir: &Path, root: &VerifyingKey) -> Result<(SignedKeyList, KeyListBody), KeyError> {
    let path = dir.join(KEY_LIST_FILE);
    let bytes = std::fs::read(&path).map_err(|e| IoError::new("read", &path, e))?;
    let err = |why| KeyError::KeyList {
        path: path.clone(),
        why,
    };
    let signed = SignedKeyList::from_json(&bytes).map_err(err)?;
    let body = signed.verify(root).map_err(err)?;
    Ok((signed, body))
}

/// Loads the root's secret key from its folder (or the file itself), refusing a file or
/// folder that others can read.
pub fn load_root_secret(path: &Path) -> Result<SigningKey, KeyError> {
    let p = if path.is_dir() {
        path.join(ROOT_SECRET_FILE)
    } else {
        path.to_path_buf()
    };
    check_private(&p)?;
    Ok(SigningKey::from_bytes(&read_key_bytes(&p)?))
}

/// Loads the public key drones trust: a key file, or a key folder holding
/// [`PUBLIC_KEY_FILE`] (the root's public key).
pub fn load_verifying_key(path: &Path) -> Result<VerifyingKey, KeyError> {
    let p = if path.is_dir() {
        refuse_legacy(path)?;
        path.join(PUBLIC_KEY_FILE)
    } else {
        path.to_path_buf()
    };
    VerifyingKey::from_bytes(&read_key_bytes(&p)?).map_err(|_| KeyError::Malformed(p))
}

/// What signs manifests: the online signing key and the root-signed list naming it.
#[derive(Debug, Clone)]
pub struct Signer {
    /// The signing key.
    pub key: SigningKey,
    /// Its id.
    pub key_id: String,
    /// The root-signed key list that authorises it (embedded in every manifest it signs).
    pub key_list: SignedKeyList,
    /// That list's body.
    pub list: KeyListBody,
    /// The fleet's root public key (the trust anchor) the list verified against: what the
    /// registry verifies the records it acts on with ([`crate::verify::Verifier`]).
    pub root: VerifyingKey,
}

impl Signer {
    /// A signer from its parts (checked: the key is in the list, the list is not expired).
    pub fn new(
        key: SigningKey,
        key_list: SignedKeyList,
        root: &VerifyingKey,
    ) -> Result<Self, KeyError> {
        let path = PathBuf::from(KEY_LIST_FILE);
        let list = key_list.verify(root).map_err(|why| KeyError::KeyList {
            path: path.clone(),
            why,
        })?;
        Self::checked(key, key_list, list, path, *root)
    }

    fn checked(
        key: SigningKey,
        key_list: SignedKeyList,
        list: KeyListBody,
        path: PathBuf,
        root: VerifyingKey,
    ) -> Result<Self, KeyError> {
        let id = key_id(&key.verifying_key());
        if list.key(&id) != Some(key.verifying_key()) {
            return Err(KeyError::NotListed {
                key_id: id,
                list: path,
                version: list.version,
            });
        }
        if list.is_expired(now_unix_s()) {
            return Err(KeyError::ListExpired {
                list: path,
                version: list.version,
                expired_unix_s: list.expires_unix_s,
            });
        }
        Ok(Self {
            key,
            key_id: id,
            key_list,
            list,
            root,
        })
    }
}

/// Loads the signer of key folder `dir`: its signing key and key list, the list checked
/// against the folder's root public key, the key against the list, the list's expiry, and
/// the secret's permissions.
pub fn load_signer(dir: &Path) -> Result<Signer, KeyError> {
    refuse_legacy(dir)?;
    let secret = dir.join(SIGNING_KEY_FILE);
    check_private(&secret)?;
    let key = SigningKey::from_bytes(&read_key_bytes(&secret)?);
    let root = load_verifying_key(&dir.join(PUBLIC_KEY_FILE))?;
    let (signed, body) = read_list(dir, &root)?;
    Signer::checked(key, signed, body, dir.join(KEY_LIST_FILE), root)
}

/// Short id of a public key: the first 16 hex digits of its sha256.
pub fn key_id(vk: &VerifyingKey) -> String {
    hex::encode(Sha256::digest(vk.to_bytes()))[..16].to_string()
}

#[cfg(test)]
mod tests {
    use super::*;

    const YEAR: Duration = Duration::from_secs(365 * 24 * 3600);

    #[test]
    fn init_rotate_and_refusals() {
        let d = tempfile::tempdir().expect("tmp");
        let (keys, root) = (d.path().join("keys"), d.path().join("root"));
        let init = init_keys(&keys, &root, YEAR).expect("init");
        let anchor = load_verifying_key(&keys).expect("root.pub");
        assert_eq!(key_id(&anchor), init.root_key_id);
        let s = load_signer(&keys).expect("signer");
        assert_eq!(s.key_id, init.signing_key_id);
        assert_eq!(s.list.version, 1);
        assert!(matches!(
            init_keys(&keys, &root, YEAR),
            Err(KeyError::Exists(_))
        ));
        // Rotation: a new key, list version 2, the old one retired.
        let r = rotate_keys(&keys, &root, YEAR).expect("rotate");
        assert_eq!(r.list_version, 2);
        assert_eq!(r.retired, vec![init.signing_key_id.clone()]);
        let s2 = load_signer(&keys).expect("signer 2");
        assert_eq!(s2.key_id, r.new_key_id);
        assert!(!s2.list.holds(&init.signing_key_id));
        // A root secret that is not the fleet's cannot rotate.
        let other = d.path().join("other");
        init_keys(&other, &d.path().join("other-root"), YEAR).expect("other");
        assert!(rotate_keys(&keys, &d.path().join("other-root"), YEAR).is_err());
        // Overlapping folders, repositories and legacy folders are refused.
        assert!(matches!(
            init_keys(&d.path().join("k2"), &d.path().join("k2/root"), YEAR),
            Err(KeyError::RootWithSigningKeys { .. })
        ));
        let inside = Path::new(env!("CARGO_MANIFEST_DIR")).join("target-keys-test");
        assert!(matches!(
            init_keys(&inside, &d.path().join("r3"), YEAR),
            Err(KeyError::InsideRepository { .. })
        ));
        assert!(!inside.exists());
        let legacy = d.path().join("legacy");
        std::fs::create_dir_all(&legacy).expect("mk");
        std::fs::write(legacy.join("fleet.key"), "00").expect("w");
        assert!(matches!(
            load_signer(&legacy),
            Err(KeyError::LegacyLayout(_))
        ));
        assert!(matches!(
            load_verifying_key(&legacy),
            Err(KeyError::LegacyLayout(_))
        ));
        #[cfg(unix)]
        {
            use std::os::unix::fs::PermissionsExt;
            let mode = |p: &Path| std::fs::metadata(p).expect("m").permissions().mode() & 0o777;
            assert_eq!(mode(&init.root_secret), 0o600);
            assert_eq!(mode(&root), 0o700);
            assert_eq!(mode(&keys.join(SIGNING_KEY_FILE)), 0o600);
            // A secret others can read is refused.
            std::fs::set_permissions(
                keys.join(SIGNING_KEY_FILE),
                std::fs::Permissions::from_mode(0o644),
            )
            .expect("chmod");
            assert!(matches!(
                load_signer(&keys),
                Err(KeyError::OpenPermissions { .. })
            ));
        }
    }

    #[test]
    fn root_rotations_chain_from_the_anchor_and_an_old_root_cannot_rotate() {
        let d = tempfile::tempdir().expect("tmp");
        let (keys, root) = (d.path().join("keys"), d.path().join("root"));
        let init = init_keys(&keys, &root, YEAR).expect("init");
        let old_root = load_root_secret(&root).expect("root 1");
        let r2 = rotate_root(&keys, &root, YEAR).expect("rotate-root 1");
        assert_eq!((r2.root_version, r2.list_version), (2, 2));
        assert_eq!(r2.previous_root_key_id, init.root_key_id);
        let r3 = rotate_root(&keys, &root, YEAR).expect("rotate-root 2");
        assert_eq!((r3.root_version, r3.list_version), (3, 3));
        // The anchor stays the first root; the signer verifies through both links and keeps
        // its signing key.
        assert_eq!(
            key_id(&load_verifying_key(&keys).expect("anchor")),
            init.root_key_id
        );
        let s = load_signer(&keys).expect("signer after two rotations");
        assert_eq!(s.key_id, init.signing_key_id);
        assert_eq!(s.key_list.root_chain.len(), 2);
        assert_eq!(s.key_list.root_key_id, r3.new_root_key_id);
        assert_eq!(
            key_id(&load_root_secret(&root).expect("root 3").verifying_key()),
            r3.new_root_key_id
        );
        // A signing-key rotation after them carries the chain on.
        let k = rotate_keys(&keys, &root, YEAR).expect("rotate signing key");
        assert_eq!(k.list_version, 4);
        assert_eq!(
            load_signer(&keys)
                .expect("signer")
                .key_list
                .root_chain
                .len(),
            2
        );
        // The retired root's secret can rotate nothing.
        let old_dir = d.path().join("old-root");
        std::fs::create_dir_all(&old_dir).expect("mk");
        #[cfg(unix)]
        {
            use std::os::unix::fs::PermissionsExt;
            std::fs::set_permissions(&old_dir, std::fs::Permissions::from_mode(0o700))
                .expect("chmod");
        }
        write_private_atomic(
            &old_dir.join(ROOT_SECRET_FILE),
            hex::encode(old_root.to_bytes()).as_bytes(),
        )
        .expect("write");
        let e = rotate_root(&keys, &old_dir, YEAR).expect_err("old root");
        assert!(
            e.to_string().contains("not the fleet's current root"),
            "{e}"
        );
        assert!(rotate_keys(&keys, &old_dir, YEAR).is_err());
    }

    #[test]
    fn expired_list_cannot_sign() {
        let d = tempfile::tempdir().expect("tmp");
        let (keys, root) = (d.path().join("keys"), d.path().join("root"));
        init_keys(&keys, &root, Duration::from_secs(1)).expect("init");
        std::thread::sleep(Duration::from_millis(2100));
        assert!(matches!(
            load_signer(&keys),
            Err(KeyError::ListExpired { .. })
        ));
        assert!(matches!(
            init_keys(&d.path().join("z"), &d.path().join("zr"), Duration::ZERO),
            Err(KeyError::BadExpiry(_))
        ));
    }
}
