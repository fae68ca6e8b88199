//! skylane's ground-side model registry, and the client a drone uses to follow it.
//!
//! Data flow: `skylane registry publish --route R MODEL_DIR` packs the model directory
//! into a deterministic [`archive`] (its sha256 is the model's identity), stores it in the
//! content-addressed [`store`] and writes the route's next version as a [`manifest`] with a
//! signed expiry, signed by the fleet's online signing key ([`signing`]) and carrying the
//! [`keylist`] — signed by the fleet's offline root key — that authorises that key. The
//! registry [`service`] serves the store over Zenoh: it announces each route's new current
//! manifest, answers queries for it (late joiners) and serves artifact bytes by sha256 in
//! chunks; it rescans only the files that changed, and skips (and reports) a manifest it
//! cannot read. On the drone a [`follower::Follower`] follows its route's manifest,
//! verifies the chain root → key list → signature ([`trust`]), the route, backbone, size,
//! version (no rollback below what it verified, persisted in its cache) and expiry, fetches
//! the artifact cut off at the signed size, checks its sha256, unpacks it and offers it to
//! the inference service, which commits it as the last good model only once it loaded and
//! answered a probe frame. [`fleet`] reads `fleet-config/fleet.toml`; Zenoh sessions are
//! configured by `skylane-zenoh`; [`cli`] is the `skylane-registry` command line (also run
//! by `skylane service registry`). Every number that shapes this behaviour is in [`defaults`].
//! The registry acts only on what verifies ([`verify`]): the candidate and stable manifests
//! and the decision records its [`rollout`] controller reads from the store.

// The command line names this crate as its binaries do.
extern crate self as skylane_registry;

pub mod archive;
pub mod cli;
pub mod defaults;
pub mod error;
pub mod fleet;
pub mod follower;
pub mod fsutil;
pub mod keylist;
pub mod manifest;
pub mod refusal;
pub mod rollout;
pub mod service;
pub mod signing;
pub mod store;
pub mod trust;
pub mod verify;

/// Seconds since the Unix epoch (0 on a clock set before it): the time every expiry and
/// record of the registry is stamped with.
pub fn now_unix_s() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_secs())
        .unwrap_or(0)
}

pub use error::{ArchiveError, KeyError, KeyListError, ManifestError, StoreError};
pub use follower::{
    FollowEvent, FollowStatus, Follower, FollowerConfig, PendingModel, RefusalRecord, StatusHandle,
    VerifiedModel,
};
pub use manifest::{ManifestBody, SignedManifest};
pub use refusal::Refusal;
pub use signing::Signer;
pub use store::Store;
