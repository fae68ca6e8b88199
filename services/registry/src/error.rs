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
    /// A key file does not hold a 32-byte hex key.
    #[error("{0}: not a 32-byte hex ed25519 key")]
    Malformed(PathBuf),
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
    /// The signature is malformed or does not verify against the fleet key.
    #[error("bad signature: {0}")]
    BadSignature(String),
    /// Serialising failed (never expected for these types).
    #[error("manifest does not serialise: {0}")]
    Serialise(String),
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
}
