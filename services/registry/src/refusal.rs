//! Why a follower refuses a manifest or its artifact, and what it remembers of it.

use skylane_core::wire::RefusalKind;

/// Why a manifest or artifact was refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum Refusal {
    /// The payload does not parse or has an unknown format version.
    #[error("malformed manifest: {0}")]
    Malformed(String),
    /// The signature does not verify against the signing key its key list names.
    #[error("bad signature: {0}")]
    BadSignature(String),
    /// The key list it carries is not the fleet root's, or contradicts the one held.
    #[error("bad key list: {0}")]
    BadKeyList(String),
    /// Its signing key is not in the key list in force (retired, or never listed).
    #[error("signed by key {key_id}, which key list version {list_version} does not hold (retired or unknown)")]
    UnknownKey {
        /// The key the manifest names.
        key_id: String,
        /// The version of the key list in force.
        list_version: u64,
    },
    /// The key list in force (or the newer one offered) has expired.
    #[error("key list version {version} expired at unix time {expired_unix_s}: no new model until a fresh list arrives")]
    ExpiredKeyList {
        /// The list's version.
        version: u64,
        /// Its expiry.
        expired_unix_s: u64,
    },
    /// Its signer is only in a key list older than the one held (a rollback of the list).
    #[error("key list rollback: the manifest's signer is only in key list version {offered}, this drone holds version {held}")]
    KeyListRollback {
        /// The version of the list the manifest carries.
        offered: u64,
        /// The version held.
        held: u64,
    },
    /// The manifest expired before it was installed.
    #[error("manifest version {version} expired at unix time {expired_unix_s}")]
    Expired {
        /// The manifest's version.
        version: u64,
        /// Its expiry.
        expired_unix_s: u64,
    },
    /// A version lower than the highest verified for the route (a replay or a downgrade;
    /// the registry's rollback is a new, higher version).
    #[error("rollback refused: version {offered} is older than version {held} verified before")]
    Rollback {
        /// The version offered.
        offered: u64,
        /// The highest version verified for the route.
        held: u64,
    },
    /// The same version as the highest verified, with other content.
    #[error("version {0} was verified before with other content")]
    VersionConflict(u64),
    /// The manifest is for another route.
    #[error("manifest is for route {found:?}, this drone follows {expected:?}")]
    WrongRoute {
        /// This drone's route.
        expected: String,
        /// The manifest's (or its model's) route.
        found: String,
    },
    /// The model was trained on another backbone.
    #[error("model needs backbone {found}, this drone runs {expected}")]
    WrongBackbone {
        /// This drone's backbone sha256.
        expected: String,
        /// The model's backbone sha256.
        found: String,
    },
    /// The signed artifact size is larger than allowed.
    #[error("artifact of {0} bytes exceeds the limit")]
    TooLarge(u64),
    /// The signed chunk size would take more chunks than allowed.
    #[error("artifact in {chunks} chunks exceeds the limit of {limit}")]
    TooManyChunks {
        /// Chunks the manifest implies.
        chunks: u64,
        /// The limit.
        limit: u64,
    },
    /// A chunk came longer than the signed size allows: the fetch was cut off.
    #[error("chunk {chunk} of {got} bytes is longer than the {expected} signed: fetch cut off")]
    Oversized {
        /// The chunk index.
        chunk: u64,
        /// Its length.
        got: u64,
        /// The length the signed size and chunk size allow.
        expected: u64,
    },
    /// The artifact came short (a chunk shorter than announced, or missing bytes).
    #[error("artifact truncated: got {got} of {expected} bytes")]
    Truncated {
        /// Bytes announced.
        expected: u64,
        /// Bytes received.
        got: u64,
    },
    /// The artifact's bytes do not hash to the signed sha256.
    #[error("artifact sha256 {found} does not match the signed {expected}")]
    Sha256Mismatch {
        /// Signed sha256.
        expected: String,
        /// sha256 of the bytes received.
        found: String,
    },
    /// The artifact does not unpack, or its model manifest differs from the signed one.
    #[error("artifact content refused: {0}")]
    BadContent(String),
    /// The model passed every check but did not load, or did not answer a probe frame.
    #[error("model does not load: {0}")]
    LoadFailed(String),
    /// Fetching failed (registry unreachable, timeout); retried on the next query.
    #[error("fetch failed: {0}")]
    Fetch(String),
    /// The cache could not be written.
    #[error("cache: {0}")]
    Cache(String),
}

/// What a follower remembers of a refusal.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Retention {
    /// Nothing: the content did not verify (anyone can send it, so remembering it would let
    /// a forger block the genuine manifest), or the cause is passing (network, disk).
    Never,
    /// For good (in bounded memory): verified content that will not change.
    Final,
    /// Retried after a growing wait: the signed manifest verified but the artifact bytes
    /// that came did not.
    Backoff,
}

impl Refusal {
    /// The refusal's code, snake_case (what telemetry reports).
    pub fn kind(&self) -> &'static str {
        match self {
            Refusal::Malformed(_) => "malformed",
            Refusal::BadSignature(_) => "bad_signature",
            Refusal::BadKeyList(_) => "bad_key_list",
            Refusal::UnknownKey { .. } => "unknown_key",
            Refusal::ExpiredKeyList { .. } => "expired_key_list",
            Refusal::KeyListRollback { .. } => "key_list_rollback",
            Refusal::Expired { .. } => "expired",
            Refusal::Rollback { .. } | Refusal::VersionConflict(_) => "rollback",
            Refusal::WrongRoute { .. } => "wrong_route",
            Refusal::WrongBackbone { .. } => "wrong_backbone",
            Refusal::TooLarge(_) | Refusal::TooManyChunks { .. } | Refusal::Oversized { .. } => {
                "too_large"
            }
            Refusal::Truncated { .. } => "truncated",
            Refusal::Sha256Mismatch { .. } => "sha256_mismatch",
            Refusal::BadContent(_) => "bad_content",
            Refusal::LoadFailed(_) => "load_failed",
            Refusal::Fetch(_) => "fetch_failed",
            Refusal::Cache(_) => "cache_failed",
        }
    }

    /// The wire form telemetry carries ([`RefusalKind`]): the key-list refusals are all
    /// `bad_key_list`, a version conflict is a `rollback`, and passing causes `other`.
    pub fn wire_kind(&self) -> RefusalKind {
        match self {
            Refusal::Malformed(_) => RefusalKind::Malformed,
            Refusal::BadSignature(_) => RefusalKind::BadSignature,
            Refusal::BadKeyList(_)
            | Refusal::ExpiredKeyList { .. }
            | Refusal::KeyListRollback { .. } => RefusalKind::BadKeyList,
            Refusal::UnknownKey { .. } => RefusalKind::UnknownKey,
            Refusal::Expired { .. } => RefusalKind::Expired,
            Refusal::Rollback { .. } | Refusal::VersionConflict(_) => RefusalKind::Rollback,
            Refusal::WrongRoute { .. } => RefusalKind::WrongRoute,
            Refusal::WrongBackbone { .. } => RefusalKind::WrongBackbone,
            Refusal::TooLarge(_) | Refusal::TooManyChunks { .. } | Refusal::Oversized { .. } => {
                RefusalKind::TooLarge
            }
            Refusal::Truncated { .. } => RefusalKind::Truncated,
            Refusal::Sha256Mismatch { .. } => RefusalKind::Sha256Mismatch,
            Refusal::BadContent(_) => RefusalKind::BadContent,
            Refusal::LoadFailed(_) => RefusalKind::LoadFailed,
            Refusal::Fetch(_) | Refusal::Cache(_) => RefusalKind::Other,
        }
    }

    /// What a follower remembers of it.
    pub fn retention(&self) -> Retention {
        match self {
            Refusal::Malformed(_)
            | Refusal::BadSignature(_)
            | Refusal::BadKeyList(_)
            | Refusal::UnknownKey { .. }
            | Refusal::ExpiredKeyList { .. }
            | Refusal::KeyListRollback { .. }
            | Refusal::Fetch(_)
            | Refusal::Cache(_) => Retention::Never,
            Refusal::Oversized { .. }
            | Refusal::Truncated { .. }
            | Refusal::Sha256Mismatch { .. } => Retention::Backoff,
            Refusal::Expired { .. }
            | Refusal::Rollback { .. }
            | Refusal::VersionConflict(_)
            | Refusal::WrongRoute { .. }
            | Refusal::WrongBackbone { .. }
            | Refusal::TooLarge(_)
            | Refusal::TooManyChunks { .. }
            | Refusal::BadContent(_)
            | Refusal::LoadFailed(_) => Retention::Final,
        }
    }

    /// Transient refusals (network, disk) are retried at the next query.
    pub fn is_transient(&self) -> bool {
        matches!(self, Refusal::Fetch(_) | Refusal::Cache(_))
    }
}
