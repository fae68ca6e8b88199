//! The client a drone runs to follow its route's model.
//!
//! A [`Follower`] runs on its own thread (with its own small async runtime of one worker,
//! so the caller needs none) on a Zenoh session the caller opened. It
//! 1. loads its trust state (`CACHE/trust.json`: the highest key list and per-route
//!    version it verified, see [`crate::trust`]) and the last good model from its cache
//!    folder (so a drone starts with the registry down), and offers that model;
//! 2. subscribes to `keys::manifest(route)` and queries it once (late joiners), and queries
//!    again every [`FollowerConfig::requery_interval`] (a missed announcement or a
//!    restarted registry is caught up);
//! 3. for each manifest: verifies the chain root key → key list → signature (a newer list
//!    is adopted and persisted), then the route, the backbone, the signed size and chunk
//!    count against its limits, the version against the highest verified for the route
//!    (lower is a rollback; the floor is persisted before anything is fetched) and the
//!    expiry; fetches the artifact in chunks, each cut off at the signed length; checks its
//!    sha256; unpacks it and checks the model manifest inside equals the signed one;
//! 4. offers the model ([`FollowEvent::Verified`]) as a [`PendingModel`]: the consumer loads
//!    it and [`PendingModel::commit`]s it — only then is it written to `current.json`, the
//!    last good model a restart boots — or [`PendingModel::reject`]s it (it did not load),
//!    and the last good model stays.
//!
//! Anything refused is reported ([`FollowEvent::Refused`]) and the last good model stays.
//! Refusals are remembered only for manifests whose signature chain verified (a forger
//! cannot make the follower ignore the genuine manifest), in bounded memory
//! ([`crate::defaults::REFUSALS_REMEMBERED`], oldest forgotten first); an artifact whose
//! bytes came wrong is fetched again after a growing wait. A model whose manifest (or key
//! list) expires keeps flying and is reported stale ([`FollowEvent::Stale`],
//! [`FollowStatus::stale`]): a frozen registry must not ground a fleet.
//!
//! Cache layout: `CACHE/current.json` (signed manifest of the last good model),
//! `CACHE/trust.json` (see [`crate::trust`]), `CACHE/models/<sha256>/` (unpacked
//! artifacts), `CACHE/tmp/` (work in progress).

mod cache;
mod fetch;
mod verify;
mod worker;

pub use verify::check_body;

use cache::cache_paths;
use verify::Refusals;
use worker::Worker;

use crate::error::IoError;
use crate::fsutil::write_atomic;
use crate::manifest::{ManifestBody, SignedManifest};
pub use crate::refusal::{Refusal, Retention};
use crate::trust::{KeyRing, Loaded, TrustState};
use ed25519_dalek::VerifyingKey;
use skylane_core::wire::{ModelManifest, ModelRefusal, RefusalKind};
use std::collections::HashSet;
use std::path::PathBuf;
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::Duration;

/// Settings of a follower.
#[derive(Debug, Clone)]
pub struct FollowerConfig {
    /// The route assigned to this drone.
    pub route: String,
    /// This drone's id: a canary candidate is installed only by the drones it names
    /// (`None`: by none).
    pub drone_id: Option<String>,
    /// The fleet's root public key (the trust anchor).
    pub public_key: VerifyingKey,
    /// sha256 of this drone's backbone; a model trained on another is refused.
    pub backbone_sha256: String,
    /// Cache folder for the last good model and the trust state (per drone).
    pub cache_dir: PathBuf,
    /// Wait for one chunk reply.
    pub chunk_timeout: Duration,
    /// Times a chunk without a reply is asked for again before the fetch gives up (the
    /// chunks fetched are kept for the next try).
    pub chunk_retries: u32,
    /// Pause before chunks without a reply are asked for again.
    pub chunk_retry_wait: Duration,
    /// Wait for a manifest query's answer.
    pub query_timeout: Duration,
    /// Interval between manifest queries.
    pub requery_interval: Duration,
    /// Chunk requests in flight at once.
    pub chunk_window: usize,
    /// Largest artifact accepted, bytes.
    pub max_artifact_bytes: u64,
    /// Most chunks fetched for one artifact.
    pub max_chunk_count: u64,
    /// Refusals of verified manifests remembered.
    pub refusals_remembered: usize,
    /// Longest wait before an artifact that came wrong is fetched again.
    pub artifact_retry_max: Duration,
}

impl FollowerConfig {
    /// A config with the [`crate::defaults`].
    pub fn new(
        route: impl Into<String>,
        public_key: VerifyingKey,
        backbone_sha256: impl Into<String>,
        cache_dir: impl Into<PathBuf>,
    ) -> Self {
        use crate::defaults as d;
        Self {
            route: route.into(),
            drone_id: None,
            public_key,
            backbone_sha256: backbone_sha256.into(),
            cache_dir: cache_dir.into(),
            chunk_timeout: d::CHUNK_TIMEOUT,
            chunk_retries: d::CHUNK_RETRIES,
            chunk_retry_wait: d::CHUNK_RETRY_WAIT,
            query_timeout: d::QUERY_TIMEOUT,
            requery_interval: d::REQUERY_INTERVAL,
            chunk_window: d::CHUNK_WINDOW,
            max_artifact_bytes: d::MAX_ARTIFACT_BYTES,
            max_chunk_count: d::MAX_CHUNK_COUNT,
            refusals_remembered: d::REFUSALS_REMEMBERED,
            artifact_retry_max: d::ARTIFACT_RETRY_MAX,
        }
    }
}

/// A model that passed every check, unpacked on disk.
#[derive(Debug, Clone, PartialEq)]
pub struct VerifiedModel {
    /// Registry version.
    pub version: u64,
    /// Artifact sha256 (the model's identity; report it in telemetry).
    pub sha256: String,
    /// The unpacked model directory (what the models crate loads).
    pub dir: PathBuf,
    /// The signed manifest body.
    pub body: ManifestBody,
    /// The key that signed the manifest.
    pub key_id: String,
    /// When the manifest or the key list that authorised it expires, whichever is first
    /// (Unix seconds): after it the model is stale.
    pub valid_until_unix_s: u64,
}

impl VerifiedModel {
    /// The model's own manifest.
    pub fn model(&self) -> &ModelManifest {
        &self.body.model
    }
}

/// The last refusal, for telemetry.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RefusalRecord {
    /// The refused manifest's version, when it could be read.
    pub version: Option<u64>,
    /// [`Refusal::kind`].
    pub kind: &'static str,
    /// [`Refusal::wire_kind`].
    pub wire_kind: RefusalKind,
    /// The refusal, in words.
    pub reason: String,
    /// When (Unix seconds).
    pub at_unix_s: u64,
}

/// Where the model in use stands (what telemetry reports).
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct FollowStatus {
    /// Registry version of the last good model, if any.
    pub version: Option<u64>,
    /// Its artifact sha256.
    pub sha256: Option<String>,
    /// When it goes stale (Unix seconds).
    pub valid_until_unix_s: Option<u64>,
    /// The key list held no longer holds the key that signed it (rotated since).
    pub signer_retired: bool,
    /// The last refusal since the model in use was installed (passing network or disk
    /// trouble is not a refusal here).
    pub last_refusal: Option<RefusalRecord>,
}

impl FollowStatus {
    /// True when the model in use flies on an expired manifest or key list, or on a
    /// retired key's signature: it keeps flying, and says so.
    pub fn stale(&self, now_unix_s: u64) -> bool {
        self.signer_retired || self.valid_until_unix_s.is_some_and(|t| now_unix_s >= t)
    }
}

/// What the follower reports.
#[derive(Debug)]
pub enum FollowEvent {
    /// A model passed every check: load it, then commit or reject it.
    Verified(Box<PendingModel>),
    /// A manifest or artifact was refused; the current model stays.
    Refused {
        /// The manifest's version, when it could be read.
        version: Option<u64>,
        /// The manifest's artifact sha256, when it could be read.
        sha256: Option<String>,
        /// Why.
        reason: Refusal,
    },
    /// The model in use went stale (its manifest or key list expired, or its key was
    /// retired); it keeps flying.
    Stale {
        /// Its version.
        version: u64,
        /// When it went stale (Unix seconds).
        valid_until_unix_s: u64,
    },
}

/// Errors starting a follower.
#[derive(Debug, thiserror::Error)]
pub enum FollowerError {
    /// The cache folder could not be created.
    #[error(transparent)]
    Io(#[from] IoError),
    /// The worker thread could not start.
    #[error("cannot start follower thread: {0}")]
    Thread(String),
    /// The persisted trust state exists but cannot be used.
    #[error(transparent)]
    Trust(#[from] crate::trust::TrustFileError),
}

fn now_unix_s() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_secs())
        .unwrap_or(0)
}

/// What the worker and the pending models share.
struct Shared {
    /// The last good model (committed): what flies.
    current: Option<(VerifiedModel, String)>,
    /// Digests of models offered and not yet committed or rejected.
    staged: HashSet<String>,
    refusals: Refusals,
    last_refusal: Option<RefusalRecord>,
    ring: KeyRing,
    trust: TrustState,
    /// Versions reported stale already.
    stale_reported: Option<u64>,
}

struct Inner {
    cache_dir: PathBuf,
    shared: Mutex<Shared>,
}

impl Inner {
    fn lock(&self) -> MutexGuard<'_, Shared> {
        self.shared.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// The wire form of the status, without allocating (read once per frame).
    fn wire_status(&self, now_unix_s: u64) -> skylane_core::wire::ModelStatus {
        let s = self.lock();
        let held = s.ring.held().map(|h| &h.body);
        let stale = s.current.as_ref().is_some_and(|(m, _)| {
            let (until, retired) = validity(m, held);
            retired || now_unix_s >= until
        });
        skylane_core::wire::ModelStatus {
            stale,
            refused: s.last_refusal.as_ref().map(|r| ModelRefusal {
                version: r.version,
                kind: r.wire_kind,
            }),
        }
    }

    fn status(&self) -> FollowStatus {
        let s = self.lock();
        let held = s.ring.held().map(|h| &h.body);
        match &s.current {
            Some((m, _)) => {
                let (until, retired) = validity(m, held);
                FollowStatus {
                    version: Some(m.version),
                    sha256: Some(m.sha256.clone()),
                    valid_until_unix_s: Some(until),
                    signer_retired: retired,
                    last_refusal: s.last_refusal.clone(),
                }
            }
            None => FollowStatus {
                last_refusal: s.last_refusal.clone(),
                ..FollowStatus::default()
            },
        }
    }
}

/// Until when the model in use is valid (its manifest's expiry, its key list's, and the
/// expiry of the list held now), and whether the list held now retired its signer.
fn validity(m: &VerifiedModel, held: Option<&crate::keylist::KeyListBody>) -> (u64, bool) {
    match held {
        Some(l) => (
            m.valid_until_unix_s.min(l.expires_unix_s),
            !l.holds(&m.key_id),
        ),
        None => (m.valid_until_unix_s, false),
    }
}

fn record(version: Option<u64>, reason: &Refusal) -> RefusalRecord {
    RefusalRecord {
        version,
        kind: reason.kind(),
        wire_kind: reason.wire_kind(),
        reason: reason.to_string(),
        at_unix_s: now_unix_s(),
    }
}

/// A verified model waiting for its consumer's verdict: [`Self::commit`] once it loaded
/// and answered a probe frame, [`Self::reject`] when it did not. Dropped undecided, it is
/// offered again at the next manifest that names it.
pub struct PendingModel {
    model: VerifiedModel,
    signed: SignedManifest,
    digest: String,
    from_cache: bool,
    inner: Arc<Inner>,
    decided: bool,
}

impl std::fmt::Debug for PendingModel {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("PendingModel")
            .field("model", &self.model)
            .field("from_cache", &self.from_cache)
            .finish_non_exhaustive()
    }
}

impl PendingModel {
    /// The model.
    pub fn model(&self) -> &VerifiedModel {
        &self.model
    }

    /// True for the last good model found in the cache at start.
    pub fn from_cache(&self) -> bool {
        self.from_cache
    }

    /// Makes it the last good model: reports it as the model in use and writes
    /// `current.json` (atomically), which a restart boots. `Ok(false)` when a newer model
    /// was committed meanwhile (this one is then not used). An error means it is in use
    /// but could not be persisted (a restart boots the previous last good model).
    pub fn commit(mut self) -> Result<bool, Refusal> {
        self.decided = true;
        let mut s = self.inner.lock();
        s.staged.remove(&self.digest);
        if s.current
            .as_ref()
            .is_some_and(|(c, _)| c.version >= self.model.version)
        {
            return Ok(false);
        }
        s.current = Some((self.model.clone(), self.digest.clone()));
        s.last_refusal = None;
        s.trust
            .commit(&self.signed, &self.model.body, &self.model.key_id);
        let Shared { trust, ring, .. } = &mut *s;
        if let Err(e) = trust.save(&self.inner.cache_dir, ring) {
            tracing::error!("cannot persist the trust state: {e}");
        }
        let current = cache_paths(&self.inner.cache_dir).current;
        let json = self
            .signed
            .to_json()
            .map_err(|e| Refusal::Cache(e.to_string()))?;
        write_atomic(&current, json.as_bytes()).map_err(|e| Refusal::Cache(e.to_string()))?;
        Ok(true)
    }

    /// Refuses it (it passed every check but did not load or answer the probe): it is
    /// remembered as refused and reported as the last refusal; the last good model stays.
    pub fn reject(mut self, why: impl Into<String>) -> Refusal {
        self.decided = true;
        let reason = Refusal::LoadFailed(why.into());
        let mut s = self.inner.lock();
        s.staged.remove(&self.digest);
        s.refusals
            .remember(&self.digest, &reason, Duration::ZERO, Duration::ZERO);
        s.last_refusal = Some(record(Some(self.model.version), &reason));
        reason
    }
}

impl Drop for PendingModel {
    fn drop(&mut self) {
        if !self.decided {
            self.inner.lock().staged.remove(&self.digest);
        }
    }
}

/// Reads the model status of a running follower (cheap: one lock, no I/O); clone it into
/// the thread that builds telemetry.
#[derive(Clone)]
pub struct StatusHandle(Arc<Inner>);

impl std::fmt::Debug for StatusHandle {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_tuple("StatusHandle").field(&self.status()).finish()
    }
}

impl StatusHandle {
    /// Where the model in use stands now.
    pub fn status(&self) -> FollowStatus {
        self.0.status()
    }

    /// The same in the wire form telemetry carries (cheap: one lock, no allocation).
    pub fn wire_status(&self) -> skylane_core::wire::ModelStatus {
        self.0.wire_status(now_unix_s())
    }
}

/// A running follower; dropping it stops it.
pub struct Follower {
    inner: Arc<Inner>,
    stop: Option<tokio::sync::oneshot::Sender<()>>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl Follower {
    /// Starts following `cfg.route` on `session`; `on_event` is called on the follower's
    /// thread for every verified, refused or stale model (send it into a channel to hand it
    /// to another thread; a [`PendingModel`] can be decided on any thread).
    pub fn start(
        session: zenoh::Session,
        cfg: FollowerConfig,
        on_event: impl FnMut(FollowEvent) + Send + 'static,
    ) -> Result<Self, FollowerError> {
        std::fs::create_dir_all(&cfg.cache_dir)
            .map_err(|e| IoError::new("create dir", &cfg.cache_dir, e))?;
        let (trust, ring, loaded) = TrustState::load(&cfg.cache_dir, cfg.public_key)?;
        match &loaded {
            Loaded::Ok => tracing::info!(
                route = %cfg.route,
                key_list = ?ring.held().map(|h| h.body.version),
                floor = ?trust.routes.get(&cfg.route).map(|f| f.version),
                "trust state loaded"
            ),
            Loaded::Missing => {}
        }
        let inner = Arc::new(Inner {
            cache_dir: cfg.cache_dir.clone(),
            shared: Mutex::new(Shared {
                current: None,
                staged: HashSet::new(),
                refusals: Refusals::new(cfg.refusals_remembered),
                last_refusal: None,
                ring,
                trust,
                stale_reported: None,
            }),
        });
        let (tx, rx) = tokio::sync::oneshot::channel();
        let worker = Worker {
            session,
            cfg,
            inner: inner.clone(),
            on_event,
            beside: None,
            partial: None,
        };
        // Zenoh's own runtime refuses a current-thread Tokio scheduler (dropping the session
        // at the end would panic): one worker thread.
        let rt = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(1)
            .thread_name("model-follower-rt")
            .enable_all()
            .build()
            .map_err(|e| FollowerError::Thread(e.to_string()))?;
        let thread = std::thread::Builder::new()
            .name("model-follower".into())
            .spawn(move || rt.block_on(worker.run(rx)))
            .map_err(|e| FollowerError::Thread(e.to_string()))?;
        Ok(Self {
            inner,
            stop: Some(tx),
            thread: Some(thread),
        })
    }

    /// The last good model (the last one committed), if any.
    pub fn current(&self) -> Option<VerifiedModel> {
        self.inner.lock().current.as_ref().map(|(m, _)| m.clone())
    }

    /// Where the model in use stands now.
    pub fn status(&self) -> FollowStatus {
        self.inner.status()
    }

    /// A handle that reads [`Self::status`] from another thread.
    pub fn status_handle(&self) -> StatusHandle {
        StatusHandle(self.inner.clone())
    }
}

impl Drop for Follower {
    fn drop(&mut self) {
        if let Some(s) = self.stop.take() {
            let _ = s.send(());
        }
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stale_when_expired_or_retired() {
        let s = FollowStatus {
            version: Some(1),
            valid_until_unix_s: Some(100),
            ..FollowStatus::default()
        };
        assert!(!s.stale(99) && s.stale(100));
        let r = FollowStatus {
            signer_retired: true,
            ..s.clone()
        };
        assert!(r.stale(0));
        assert!(!FollowStatus::default().stale(u64::MAX));
    }
}
