//! skylane's ground-side model registry, and the client a drone uses to follow it.
//!
//! Data flow: `skylane registry publish --route R MODEL_DIR` packs the model directory
//! into a deterministic [`archive`] (its sha256 is the model's identity), stores it in the
//! content-addressed [`store`] and writes the route's next version as a [`manifest`] signed
//! with the fleet's ed25519 key ([`signing`]). The registry [`service`] serves the store
//! over Zenoh: it announces each route's new current manifest, answers queries for it
//! (late joiners) and serves artifact bytes by sha256 in chunks. On the drone a
//! [`follower::Follower`] follows its route's manifest, verifies signature, route,
//! backbone, size and sha256, installs the model in its cache (keeping the last good one)
//! and hands the verified model directory to the inference service through a callback.
//! [`fleet`] reads `fleet-config/fleet.toml`; Zenoh sessions are configured by
//! `skylane-zenoh`. [`cli`] is the `skylane-registry` command line (also run by
//! `skylane service registry`).

// The command line names this crate as its binaries do.
extern crate self as skylane_registry;

pub mod archive;
pub mod cli;
pub mod error;
pub mod fleet;
pub mod follower;
pub mod fsutil;
pub mod manifest;
pub mod service;
pub mod signing;
pub mod store;

pub use error::{ArchiveError, KeyError, ManifestError, StoreError};
pub use follower::{FollowEvent, Follower, FollowerConfig, Refusal, VerifiedModel};
pub use manifest::{ManifestBody, SignedManifest};
pub use store::Store;
