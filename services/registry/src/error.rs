//! Typed errors of the registry library.

use std::path::PathBuf;

/// An I/O error with the path it happened on.
#[derive(Debug, thiserror::Error)]
#[error("{op} {path}: {source}")]
pub struct IoError {
    /// What was being done ("read", "write", "rename", ...).
    pub op: &'static str,
    /// The path involved.
    pub path: PathBuf,
    /// The underlying error.
    #[source]
    pub source: std::io::Error,
}

impl IoError {
    /// Wraps `source` with the operation and path.
    pub fn new(op: &'static str, path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Self {
            op,
            path: path.into(),
            source,
        }
    }
}

/// Errors of the deterministic model archive.
#[derive(Debug, thiserror::Error)]
pub enum ArchiveError {
    /// Reading or writing a file failed.
    #[error(transparent)]
    Io(#[from] IoError),
    /// The model directory holds something other than plain files and folders.
    #[error(
        "{0}: only plain files and folders can be archived (symlinks and devices are refused)"
    )]
    NotPlain(PathBuf),
    /// A file name is not valid UTF-8 or not a plain relative component.
    #[error("bad entry name {0:?} in archive")]
    BadName(String),
    /// The same path appears twice.
    #[error("duplicate entry {0:?} in archive")]
    Duplicate(String),
    /// The archive does not start with the magic bytes.
    #[error("not a skylane model archive (bad magic)")]
    BadMagic,
    /// The archive ends in the middle of an entry.
    #[error("archive truncated at byte {0}")]
    Truncated(usize),
    /// The directory is empty.
    #[error("model directory {0} holds no files")]
    Empty(PathBuf),
}

/// Errors of key handling.
#[derive(Debug, thiserror::Error)]
pub enum KeyError {
    /// Reading or writing a key file failed.
    #[error(transparent)]
    Io(#[from] IoError),
    /// Keys must never live in a source repository.
    #[error(
        "{dir} is inside the git repository at {repo}: keep fleet keys outside any repository"
    )]
    InsideRepository {
        /// The directory asked for.
        dir: PathBuf,
        /// The repository found above it.
        repo: PathBuf,
    },
    /// A key file already exists; it is never overwritten.
    #[error("{0} already exists: refusing to overwrite a fleet key")]
    Exists(PathBuf),
    /// A key file does not hold a 32-byte hex ed25519 key.
    #[error("{0}: not a 32-byte hex ed25519 key")]
    Malformed(PathBuf),
    /// The folder holds the single-level key pair of earlier builds.
    #[error(
        "{0} holds a single fleet key (fleet.key / fleet.pub) of an earlier skylane: keys now \
         come in two levels (an offline root key signing a list of registry signing keys); \
         run `skylane keys init` into a new folder and re-publish the models"
    )]
    LegacyLayout(PathBuf),
    /// The root key folder and the signing key folder must be apart.
    #[error(
        "the root key folder {root} and the signing key folder {dir} overlap: keep the \
         root's secret apart from the online keys (ideally offline)"
    )]
    RootWithSigningKeys {
        /// The signing key folder.
        dir: PathBuf,
        /// The root key folder.
        root: PathBuf,
    },
    /// A secret key file or its folder can be read by others.
    #[error("{path} has mode {mode:o}: a secret key must be readable by its owner only (chmod {want:o})")]
    OpenPermissions {
        /// The file or folder.
        path: PathBuf,
        /// Its mode bits.
        mode: u32,
        /// The mode it should have.
        want: u32,
    },
    /// The key list does not verify or does not parse.
    #[error("{path}: {why}")]
    KeyList {
        /// The key list file.
        path: PathBuf,
        /// Why.
        why: KeyListError,
    },
    /// The signing key is not in the key list.
    #[error(
        "signing key {key_id} is not in the key list {list} (version {version}): a rotation \
         that did not finish? run `skylane keys rotate` again"
    )]
    NotListed {
        /// The signing key's id.
        key_id: String,
        /// The key list file.
        list: PathBuf,
        /// Its version.
        version: u64,
    },
    /// The key list has expired.
    #[error(
        "the key list {list} (version {version}) expired at unix time {expired_unix_s}: drones \
         refuse manifests it authorises; issue a new one with `skylane keys rotate`"
    )]
    ListExpired {
        /// The key list file.
        list: PathBuf,
        /// Its version.
        version: u64,
        /// Its expiry.
        expired_unix_s: u64,
    },
    /// A duration given for an expiry is zero or too large.
    #[error("expiry of {0:?} is out of range")]
    BadExpiry(std::time::Duration),
}

/// Errors of a signed key list.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum KeyListError {
    /// The JSON does not parse.
    #[error("key list does not parse: {0}")]
    Parse(String),
    /// A format version this build does not read.
    #[error(transparent)]
    Version(#[from] skylane_core::wire::VersionError),
    /// A root rotation record does not verify (its signatures, its format).
    #[error("root rotation: {0}")]
    BadRoot(String),
    /// The chain of root rotations skips a version.
    #[error("root rotation chain has a gap: the root held is version {held}, the chain's next link is version {next} (a chain must hold every rotation since)")]
    RootChainGap {
        /// The root version held.
        held: u64,
        /// The next link's version.
        next: u64,
    },
    /// Two different root keys both claim the same root version.
    #[error("two different root keys both claim root version {0}")]
    RootConflict(u64),
    /// The list asks for more signatures than it holds keys (or for none).
    #[error("key list version {version} asks for {threshold} signatures of its {keys} key(s)")]
    BadThreshold {
        /// The list's version.
        version: u64,
        /// Signatures asked for.
        threshold: u32,
        /// Keys listed.
        keys: usize,
    },
    /// The signature is malformed or not the root's.
    #[error("bad key list signature: {0}")]
    BadSignature(String),
    /// Serialising failed (never expected for these types).
    #[error("key list does not serialise: {0}")]
    Serialise(String),
}

/// Errors of signed manifests.
#[derive(Debug, thiserror::Error)]
pub enum ManifestError {
    /// The JSON does not parse.
    #[error("manifest does not parse: {0}")]
    Parse(String),
    /// A format version this build does not read.
    #[error(transparent)]
    Version(#[from] skylane_core::wire::VersionError),
    /// The signature is malformed or does not verify against the signing key.
    #[error("bad signature: {0}")]
    BadSignature(String),
    /// Serialising failed (never expected for these types).
    #[error("manifest does not serialise: {0}")]
    Serialise(String),
    /// The embedded key list failed.
    #[error(transparent)]
    KeyList(#[from] KeyListError),
}

/// Errors of the artifact store.
#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    /// A file operation failed.
    #[error(transparent)]
    Io(#[from] IoError),
    /// Packing the model directory failed.
    #[error(transparent)]
    Archive(#[from] ArchiveError),
    /// A manifest in the store is unreadable.
    #[error(transparent)]
    Manifest(#[from] ManifestError),
    /// A manifest file in the store is unreadable (named).
    #[error("{path}: {why}")]
    BadManifest {
        /// The manifest file.
        path: PathBuf,
        /// Why.
        why: ManifestError,
    },
    /// The signing keys cannot sign (see [`KeyError`]).
    #[error(transparent)]
    Key(#[from] KeyError),
    /// The route name is not `[a-z0-9_-]+`.
    #[error("bad route name {0:?}: use [a-z0-9_-]+")]
    BadRoute(String),
    /// The model directory has no model manifest.
    #[error("{0}: no model manifest (manifest.json holding a skylane ModelManifest)")]
    NoModelManifest(PathBuf),
    /// The model was trained for another route.
    #[error("the model in {dir} was trained for route {found:?}, not {expected:?}")]
    WrongRoute {
        /// The model directory.
        dir: PathBuf,
        /// The route asked for.
        expected: String,
        /// The route in its manifest.
        found: String,
    },
    /// No file in the model directory has the manifest's weights sha256.
    #[error("no file in {dir} has the manifest's weights_sha256 {sha256}")]
    WeightsMissing {
        /// The model directory.
        dir: PathBuf,
        /// The sha256 named by the manifest.
        sha256: String,
    },
    /// The version asked for does not exist.
    #[error("route {route:?} has no version {version}")]
    NoSuchVersion {
        /// The route.
        route: String,
        /// The version asked for.
        version: u64,
    },
    /// The object file does not hash to its name (corruption on disk).
    #[error("object {0} is corrupt: its bytes do not hash to its name")]
    CorruptObject(String),
    /// The route has no version yet.
    #[error("route {0:?} has no published version")]
    NoVersions(String),
    /// A canary candidate of the route awaits its decision: nothing else may be published,
    /// rolled back or re-signed on the route until then.
    #[error("route {route:?} has a candidate pending, version {version} (canary on {drones}): wait for its decision (`skylane rollout status`) or decide it (`skylane rollout promote|rollback --route {route} --version {version}`)")]
    CandidatePending {
        /// The route.
        route: String,
        /// The candidate's version.
        version: u64,
        /// Its drones, comma-separated.
        drones: String,
    },
    /// A canary needs a stable version to keep on the other drones and compare with.
    #[error("route {0:?} has no published version to keep on the other drones: publish its first version without --canary")]
    NoStable(String),
    /// A canary with no drones.
    #[error("a canary needs at least one drone")]
    EmptyCanary,
    /// A record the registry would act on does not verify: refused, not acted on.
    #[error("{path}: refused, not acted on: {why}")]
    Unverified {
        /// The file.
        path: PathBuf,
        /// Why.
        why: String,
    },
}
