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

use crate::archive::{pack_dir, sha256_hex, unpack};
use crate::error::{ArchiveError, IoError};
use crate::fsutil::write_atomic;
use crate::manifest::{ManifestBody, SignedManifest};
pub use crate::refusal::{Refusal, Retention};
use crate::store::MODEL_MANIFEST_FILE;
use crate::trust::{KeyRing, Loaded, TrustState};
use ed25519_dalek::VerifyingKey;
use indexmap::IndexMap;
use skylane_core::keys;
use skylane_core::wire::{ModelManifest, ModelRefusal, RefusalKind};
use std::collections::HashSet;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant};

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

struct CachePaths {
    current: PathBuf,
    models: PathBuf,
    tmp: PathBuf,
}

fn cache_paths(cache: &Path) -> CachePaths {
    CachePaths {
        current: cache.join("current.json"),
        models: cache.join("models"),
        tmp: cache.join("tmp"),
    }
}

/// Checks a verified body against the follower's settings: route, backbone, the signed
/// size and chunk count against the limits.
pub fn check_body(cfg: &FollowerConfig, body: &ManifestBody) -> Result<(), Refusal> {
    for found in [&body.route, &body.model.route] {
        if *found != cfg.route {
            return Err(Refusal::WrongRoute {
                expected: cfg.route.clone(),
                found: found.clone(),
            });
        }
    }
    if body.model.backbone.sha256 != cfg.backbone_sha256 {
        return Err(Refusal::WrongBackbone {
            expected: cfg.backbone_sha256.clone(),
            found: body.model.backbone.sha256.clone(),
        });
    }
    if body.artifact_size > cfg.max_artifact_bytes {
        return Err(Refusal::TooLarge(body.artifact_size));
    }
    if body.chunk_size == 0 {
        return Err(Refusal::Malformed("chunk size 0".into()));
    }
    if body.chunk_count() > cfg.max_chunk_count {
        return Err(Refusal::TooManyChunks {
            chunks: body.chunk_count(),
            limit: cfg.max_chunk_count,
        });
    }
    Ok(())
}

/// Checks an unpacked model directory against a verified body: it packs back to the signed
/// sha256 and its model manifest equals the signed one.
fn check_dir(dir: &Path, body: &ManifestBody) -> Result<(), Refusal> {
    let archive = pack_dir(dir).map_err(|e| Refusal::BadContent(e.to_string()))?;
    let sha = sha256_hex(&archive);
    if sha != body.artifact_sha256 {
        return Err(Refusal::Sha256Mismatch {
            expected: body.artifact_sha256.clone(),
            found: sha,
        });
    }
    let m = std::fs::read(dir.join(MODEL_MANIFEST_FILE))
        .map_err(|e| Refusal::BadContent(format!("{MODEL_MANIFEST_FILE}: {e}")))?;
    let model: ModelManifest = serde_json::from_slice(&m)
        .map_err(|e| Refusal::BadContent(format!("{MODEL_MANIFEST_FILE}: {e}")))?;
    if model != body.model {
        return Err(Refusal::BadContent(
            "model manifest differs from the signed one".into(),
        ));
    }
    Ok(())
}

/// Remembered refusals of verified manifests, by [`SignedManifest::body_digest`], oldest
/// first. (An `IndexMap` keeps insertion order, so the oldest is forgotten first; the
/// `lru` crate would reorder on every look-up, which is not what is wanted.)
#[derive(Debug)]
struct Refusals {
    cap: usize,
    map: IndexMap<String, Remembered>,
}

#[derive(Debug, Clone, Copy)]
struct Remembered {
    /// `None`: for good; else not before this instant.
    retry_at: Option<Instant>,
    /// The wait that set `retry_at` (doubled at the next failure).
    wait: Duration,
}

impl Refusals {
    fn new(cap: usize) -> Self {
        Self {
            cap: cap.max(1),
            map: IndexMap::new(),
        }
    }

    /// True when `digest` is refused now.
    fn blocks(&self, digest: &str, now: Instant) -> bool {
        self.map
            .get(digest)
            .is_some_and(|r| r.retry_at.is_none_or(|t| now < t))
    }

    fn remember(&mut self, digest: &str, r: &Refusal, first_wait: Duration, max_wait: Duration) {
        let entry = match r.retention() {
            Retention::Never => return,
            Retention::Final => Remembered {
                retry_at: None,
                wait: Duration::ZERO,
            },
            Retention::Backoff => {
                let wait = match self.map.get(digest) {
                    Some(prev) if !prev.wait.is_zero() => (prev.wait * 2).min(max_wait),
                    _ => first_wait.min(max_wait),
                };
                Remembered {
                    retry_at: Some(Instant::now() + wait),
                    wait,
                }
            }
        };
        self.map.insert(digest.to_string(), entry);
        while self.map.len() > self.cap {
            self.map.shift_remove_index(0);
        }
    }

    fn forget(&mut self, digest: &str) {
        self.map.shift_remove(digest);
    }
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

/// The last good model in the cache, re-verified: its manifest's chain against the root and
/// the key list held in the trust state (a key that list retired is refused, as is a list
/// older than it that holds a key it does not; expiry is not checked — a stale model still
/// flies), the route's floor (a version below it boots only when it is exactly the manifest
/// this drone committed last: a newer one verified and then did not load), the route, the
/// backbone, and the unpacked files' sha256. `None` when there is none or it no longer
/// passes (it is then not used, and says why).
fn load_last_good(
    cfg: &FollowerConfig,
    ring: &KeyRing,
    trust: &TrustState,
) -> Option<(VerifiedModel, SignedManifest)> {
    let paths = cache_paths(&cfg.cache_dir);
    let bytes = match std::fs::read(&paths.current) {
        Ok(b) => b,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return None,
        Err(e) => {
            tracing::warn!(file = %paths.current.display(), "cached model not used: {e}");
            return None;
        }
    };
    let checked = SignedManifest::from_json(&bytes)
        .map_err(|e| Refusal::Malformed(e.to_string()))
        .and_then(|signed| {
            let v = ring.clone().verify(&signed, None).1?;
            if let Err(r) = trust.check_floor(&signed, &v) {
                if !trust.is_committed(&signed, &v.body.route) {
                    return Err(r);
                }
            }
            check_body(cfg, &v.body)?;
            let dir = paths.models.join(&v.body.artifact_sha256);
            check_dir(&dir, &v.body)?;
            Ok((v, dir, signed))
        });
    match checked {
        Ok((v, dir, signed)) => Some((
            VerifiedModel {
                version: v.body.version,
                sha256: v.body.artifact_sha256.clone(),
                dir,
                key_id: v.key_id,
                valid_until_unix_s: v.body.expires_unix_s.min(v.list_expires_unix_s),
                body: v.body,
            },
            signed,
        )),
        Err(e) => {
            tracing::warn!(file = %paths.current.display(), "cached model not used: {e}");
            None
        }
    }
}

/// Fetches the artifact chunk by chunk; every chunk is cut off at the length the signed
/// size and chunk size allow (a longer reply ends the fetch before its bytes are copied).
async fn fetch_artifact(
    session: &zenoh::Session,
    cfg: &FollowerConfig,
    body: &ManifestBody,
) -> Result<Vec<u8>, Refusal> {
    let n = body.chunk_count();
    // Never trust the size for an allocation beyond the limit (check_body enforced it).
    let mut out = Vec::with_capacity(body.artifact_size.min(cfg.max_artifact_bytes) as usize);
    let mut next = 0u64;
    let window = cfg.chunk_window.max(1) as u64;
    while next < n {
        let end = (next + window).min(n);
        // Send every query of the window first (resolving `get` only sends it), then
        // collect the replies in order.
        let mut pending = Vec::new();
        for i in next..end {
            let key = keys::artifact_chunk(&body.artifact_sha256, i);
            pending.push(
                session
                    .get(key)
                    .timeout(cfg.chunk_timeout)
                    .await
                    .map_err(|e| Refusal::Fetch(e.to_string()))?,
            );
        }
        for (k, replies) in pending.into_iter().enumerate() {
            let i = next + k as u64;
            let expected = body
                .chunk_size
                .min(body.artifact_size - i * body.chunk_size);
            let reply = replies
                .recv_async()
                .await
                .map_err(|_| Refusal::Fetch(format!("no reply for chunk {i}")))?;
            let Ok(sample) = reply.into_result() else {
                return Err(Refusal::Truncated {
                    expected: body.artifact_size,
                    got: out.len() as u64,
                });
            };
            let payload = sample.payload();
            let len = payload.len() as u64;
            if len > expected {
                return Err(Refusal::Oversized {
                    chunk: i,
                    got: len,
                    expected,
                });
            }
            if len < expected {
                return Err(Refusal::Truncated {
                    expected: body.artifact_size,
                    got: out.len() as u64 + len,
                });
            }
            out.extend_from_slice(&payload.to_bytes());
        }
        next = end;
    }
    Ok(out)
}

/// Unpacks verified artifact bytes into the cache (unpack to tmp, check, rename into
/// models/).
fn unpack_into_cache(
    cfg: &FollowerConfig,
    body: &ManifestBody,
    bytes: &[u8],
) -> Result<PathBuf, Refusal> {
    let paths = cache_paths(&cfg.cache_dir);
    let final_dir = paths.models.join(&body.artifact_sha256);
    let cache_err = |e: &dyn std::fmt::Display| Refusal::Cache(e.to_string());
    std::fs::create_dir_all(&paths.tmp).map_err(|e| cache_err(&e))?;
    std::fs::create_dir_all(&paths.models).map_err(|e| cache_err(&e))?;
    let nonce: u64 = rand::random();
    let work = paths
        .tmp
        .join(format!("{}-{nonce:016x}", body.artifact_sha256));
    if let Err(e) = unpack(bytes, &work) {
        let _ = std::fs::remove_dir_all(&work);
        return Err(Refusal::BadContent(ArchiveError::to_string(&e)));
    }
    if let Err(e) = check_dir(&work, body) {
        let _ = std::fs::remove_dir_all(&work);
        return Err(e);
    }
    if final_dir.exists() {
        let _ = std::fs::remove_dir_all(&final_dir);
    }
    std::fs::rename(&work, &final_dir).map_err(|e| cache_err(&e))?;
    crate::fsutil::sync_dir(&paths.models).map_err(|e| cache_err(&e))?;
    Ok(final_dir)
}

struct Worker<F> {
    session: zenoh::Session,
    cfg: FollowerConfig,
    inner: Arc<Inner>,
    on_event: F,
    /// The stable version beside the canary candidate offered last, if it was one.
    beside: Option<u64>,
}

impl<F: FnMut(FollowEvent)> Worker<F> {
    /// Reports a refusal; remembers it by `digest` when the manifest verified.
    fn refuse(
        &mut self,
        version: Option<u64>,
        sha256: Option<String>,
        digest: Option<&str>,
        reason: Refusal,
    ) {
        tracing::warn!(route = %self.cfg.route, ?version, kind = reason.kind(), "refused: {reason}");
        {
            let mut s = self.inner.lock();
            if let Some(d) = digest {
                s.refusals.remember(
                    d,
                    &reason,
                    self.cfg.requery_interval,
                    self.cfg.artifact_retry_max,
                );
            }
            if !reason.is_transient() {
                s.last_refusal = Some(record(version, &reason));
            }
        }
        (self.on_event)(FollowEvent::Refused {
            version,
            sha256,
            reason,
        });
    }

    fn save_trust(&self, s: &mut Shared) {
        let Shared { trust, ring, .. } = s;
        if let Err(e) = trust.save(&self.cfg.cache_dir, ring) {
            // Kept in memory; the next verified manifest tries again.
            tracing::error!(route = %self.cfg.route, "cannot persist the trust state: {e}");
        }
    }

    fn offer(
        &mut self,
        model: VerifiedModel,
        signed: SignedManifest,
        digest: String,
        from_cache: bool,
    ) {
        if let Some(c) = &model.body.canary {
            self.beside = Some(c.stable_version);
        }
        self.inner.lock().staged.insert(digest.clone());
        (self.on_event)(FollowEvent::Verified(Box::new(PendingModel {
            model,
            signed,
            digest,
            from_cache,
            inner: self.inner.clone(),
            decided: false,
        })));
    }

    async fn handle(&mut self, payload: &[u8]) {
        let signed = match SignedManifest::from_json(payload) {
            Ok(s) => s,
            Err(e) => return self.refuse(None, None, None, Refusal::Malformed(e.to_string())),
        };
        let peek = signed.body_unverified().ok();
        let (pv, ps) = (
            peek.as_ref().map(|b| b.version),
            peek.as_ref().map(|b| b.artifact_sha256.clone()),
        );
        let now = now_unix_s();
        // The chain first: nothing unverified is remembered or acted on.
        let verified = {
            let mut s = self.inner.lock();
            let (adopted, verified) = s.ring.verify(&signed, Some(now));
            if let Some(a) = adopted {
                let dropped = s.trust.apply(&a);
                tracing::info!(
                    route = %self.cfg.route,
                    version = a.version,
                    previous = ?a.previous,
                    retired = ?a.retired,
                    "key list adopted"
                );
                for r in dropped {
                    tracing::warn!(route = %r, "rollback floor dropped: its version was signed by a retired key");
                }
                self.save_trust(&mut s);
            }
            verified
        };
        let v = match verified {
            Ok(v) => v,
            Err(r) => return self.refuse(pv, ps, None, r),
        };
        let digest = signed.body_digest();
        let (version, sha) = (v.body.version, v.body.artifact_sha256.clone());
        {
            let s = self.inner.lock();
            if s.refusals.blocks(&digest, Instant::now())
                || s.staged.contains(&digest)
                || s.current.as_ref().is_some_and(|(_, d)| *d == digest)
            {
                return; // refused before, being loaded, or in use: an echo
            }
        }
        // The stable version the registry serves beside the candidate this drone flies (or
        // is about to): expected, not a replay.
        if self.beside == Some(version) {
            return;
        }
        if !v.body.is_for(self.cfg.drone_id.as_deref()) {
            // A canary candidate for other drones of the route: this one keeps its model.
            tracing::debug!(route = %self.cfg.route, version, "a canary candidate for other drones: not installed");
            return;
        }
        if let Err(r) = check_body(&self.cfg, &v.body) {
            return self.refuse(Some(version), Some(sha), Some(&digest), r);
        }
        let floor = self.inner.lock().trust.check_floor(&signed, &v);
        let raise = match floor {
            Ok(raise) => raise,
            Err(r) => return self.refuse(Some(version), Some(sha), Some(&digest), r),
        };
        if v.body.is_expired(now) {
            let r = Refusal::Expired {
                version,
                expired_unix_s: v.body.expires_unix_s,
            };
            return self.refuse(Some(version), Some(sha), Some(&digest), r);
        }
        if raise {
            // Persisted before a byte is fetched: a replay of anything older is refused
            // from now on, also after a restart.
            let mut s = self.inner.lock();
            s.trust.raise(&signed, &v);
            self.save_trust(&mut s);
        }
        let paths = cache_paths(&self.cfg.cache_dir);
        let cached = paths.models.join(&v.body.artifact_sha256);
        let dir = if cached.is_dir() && check_dir(&cached, &v.body).is_ok() {
            // Already have these bytes (a rollback to a model flown before, a re-signing).
            Ok(cached)
        } else {
            match fetch_artifact(&self.session, &self.cfg, &v.body).await {
                Ok(bytes) => {
                    let found = sha256_hex(&bytes);
                    if bytes.len() as u64 != v.body.artifact_size {
                        Err(Refusal::Truncated {
                            expected: v.body.artifact_size,
                            got: bytes.len() as u64,
                        })
                    } else if found != v.body.artifact_sha256 {
                        Err(Refusal::Sha256Mismatch {
                            expected: v.body.artifact_sha256.clone(),
                            found,
                        })
                    } else {
                        unpack_into_cache(&self.cfg, &v.body, &bytes)
                    }
                }
                Err(e) => Err(e),
            }
        };
        match dir {
            Ok(dir) => {
                tracing::info!(route = %self.cfg.route, version, sha256 = %sha, "model verified: offered for loading");
                self.inner.lock().refusals.forget(&digest);
                let model = VerifiedModel {
                    version,
                    sha256: sha,
                    dir,
                    key_id: v.key_id.clone(),
                    valid_until_unix_s: v.body.expires_unix_s.min(v.list_expires_unix_s),
                    body: v.body,
                };
                self.offer(model, signed, digest, false);
            }
            Err(r) => self.refuse(Some(version), Some(sha), Some(&digest), r),
        }
    }

    async fn query(&mut self) {
        let replies = match self
            .session
            .get(keys::manifest(&self.cfg.route))
            // Beside a canary candidate the registry answers two manifests on the same
            // key: keep both (Zenoh would keep only the latest).
            .consolidation(zenoh::query::ConsolidationMode::None)
            .timeout(self.cfg.query_timeout)
            .await
        {
            Ok(r) => r,
            Err(e) => return tracing::debug!("manifest query failed: {e}"),
        };
        let mut payloads = Vec::new();
        while let Ok(r) = replies.recv_async().await {
            if let Ok(s) = r.into_result() {
                payloads.push(s.payload().to_bytes().into_owned());
            }
        }
        for p in payloads {
            self.handle(&p).await;
        }
    }

    /// Reports the model in use once when it goes stale.
    fn check_stale(&mut self) {
        let status = self.inner.status();
        let (Some(version), Some(until)) = (status.version, status.valid_until_unix_s) else {
            return;
        };
        if !status.stale(now_unix_s()) {
            return;
        }
        {
            let mut s = self.inner.lock();
            if s.stale_reported == Some(version) {
                return;
            }
            s.stale_reported = Some(version);
        }
        tracing::warn!(route = %self.cfg.route, version, valid_until_unix_s = until, signer_retired = status.signer_retired, "model in use is stale: flying on, waiting for a fresh manifest");
        (self.on_event)(FollowEvent::Stale {
            version,
            valid_until_unix_s: until,
        });
    }

    async fn run(mut self, mut stop: tokio::sync::oneshot::Receiver<()>) {
        let cached = {
            let s = self.inner.lock();
            load_last_good(&self.cfg, &s.ring, &s.trust)
        };
        self.beside = cached
            .as_ref()
            .and_then(|(m, _)| m.body.canary.as_ref().map(|c| c.stable_version));
        if let Some((m, signed)) = &cached {
            // The cached model verified when it was installed: its version is a floor
            // (also when trust.json was lost).
            let mut s = self.inner.lock();
            // Its key list verified too (never lowers the one held).
            if let Err(e) = s.ring.restore(&signed.key_list) {
                tracing::warn!("cached model's key list: {e}");
            }
            let v = crate::trust::Verified {
                body: m.body.clone(),
                key_id: m.key_id.clone(),
                list_version: 0,
                list_expires_unix_s: m.valid_until_unix_s,
            };
            if s.trust.check_floor(signed, &v) == Ok(true) {
                s.trust.raise(signed, &v);
                self.save_trust(&mut s);
            }
        }
        let sub = match self
            .session
            .declare_subscriber(keys::manifest(&self.cfg.route))
            .await
        {
            Ok(s) => s,
            Err(e) => return tracing::error!("cannot subscribe to manifests: {e}"),
        };
        // The registry first: a drone that starts flies what the registry serves now when
        // it answers (a canary candidate rolled back while the drone was down is not flown
        // again), and its cached model when it does not. The cached model is offered after
        // a newer one, as the fall-back should the newer one not load.
        self.query().await;
        if let Some((m, signed)) = cached {
            let digest = signed.body_digest();
            let offered = {
                let s = self.inner.lock();
                s.staged.contains(&digest) || s.current.as_ref().is_some_and(|(_, d)| *d == digest)
            };
            if !offered {
                self.offer(m, signed, digest, true);
            }
        }
        let mut tick = tokio::time::interval(self.cfg.requery_interval);
        tick.tick().await;
        loop {
            tokio::select! {
                _ = &mut stop => break,
                s = sub.recv_async() => match s {
                    Ok(s) => { let p = s.payload().to_bytes().into_owned(); self.handle(&p).await }
                    Err(_) => break,
                },
                _ = tick.tick() => {
                    self.check_stale();
                    self.query().await;
                }
            }
        }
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
    fn refusal_memory_is_bounded_verified_only_and_backs_off() {
        let mut r = Refusals::new(3);
        let now = Instant::now();
        let final_ = Refusal::WrongBackbone {
            expected: "a".into(),
            found: "b".into(),
        };
        for d in ["d1", "d2", "d3", "d4"] {
            r.remember(d, &final_, Duration::ZERO, Duration::ZERO);
        }
        // The oldest is forgotten first.
        assert!(!r.blocks("d1", now));
        assert!(r.blocks("d2", now) && r.blocks("d4", now));
        assert_eq!(r.map.len(), 3);
        // Unverified refusals are never remembered.
        r.remember(
            "forged",
            &Refusal::BadSignature("x".into()),
            Duration::ZERO,
            Duration::ZERO,
        );
        assert!(!r.blocks("forged", now));
        // Wrong bytes back off, doubling up to the cap, and are retried after the wait.
        let bad = Refusal::Sha256Mismatch {
            expected: "a".into(),
            found: "b".into(),
        };
        let (first, max) = (Duration::from_millis(40), Duration::from_millis(100));
        r.remember("art", &bad, first, max);
        assert!(r.blocks("art", Instant::now()));
        assert_eq!(r.map["art"].wait, first);
        r.remember("art", &bad, first, max);
        assert_eq!(r.map["art"].wait, Duration::from_millis(80));
        r.remember("art", &bad, first, max);
        assert_eq!(r.map["art"].wait, max);
        assert!(!r.blocks("art", Instant::now() + max + Duration::from_millis(1)));
        r.forget("art");
        assert!(!r.map.contains_key("art"));
    }

    #[test]
    fn the_last_good_model_honours_floors_and_retired_keys() {
        use crate::manifest::tests::signer;
        use ed25519_dalek::SigningKey;
        let tmp = tempfile::tempdir().expect("tmp");
        let model = tmp.path().join("m");
        crate::store::tests::write_model_dir(&model, "r1", &"aa".repeat(32), &[5u8; 300]);
        let archive = pack_dir(&model).expect("pack");
        let sha = sha256_hex(&archive);
        let cache = tmp.path().join("cache");
        let models = cache.join("models").join(&sha);
        std::fs::create_dir_all(&models).expect("mk");
        for f in ["head.safetensors", MODEL_MANIFEST_FILE] {
            std::fs::copy(model.join(f), models.join(f)).expect("cp");
        }
        let root = SigningKey::from_bytes(&[70u8; 32]);
        let k1 = signer(&root, 71, 1, u64::MAX);
        let body = |version: u64| ManifestBody {
            version,
            artifact_sha256: sha.clone(),
            artifact_size: archive.len() as u64,
            model: serde_json::from_slice(
                &std::fs::read(model.join(MODEL_MANIFEST_FILE)).expect("m"),
            )
            .expect("model"),
            ..crate::manifest::tests::body()
        };
        let v3 = SignedManifest::sign(&body(3), &k1).expect("sign");
        std::fs::write(cache.join("current.json"), v3.to_json().expect("json")).expect("w");
        let cfg = FollowerConfig::new("r1", root.verifying_key(), "aa".repeat(32), &cache);
        let ring = KeyRing::new(root.verifying_key());
        // No floor: it boots.
        let fresh = TrustState::default();
        assert_eq!(
            load_last_good(&cfg, &ring, &fresh).map(|(m, _)| m.version),
            Some(3)
        );
        // A floor above it (version 5 verified since): a rollback, not booted...
        let mut ring5 = ring.clone();
        let v5 = SignedManifest::sign(&body(5), &k1).expect("sign");
        let verified5 = ring5.verify(&v5, None).1.expect("v5");
        let mut floored = TrustState::default();
        floored.raise(&v5, &verified5);
        assert!(load_last_good(&cfg, &ring5, &floored).is_none());
        // ... unless it is exactly what this drone committed last (5 then did not load).
        let verified3 = ring5.clone().verify(&v3, None).1.expect("v3");
        floored.commit(&v3, &verified3.body, &verified3.key_id);
        assert_eq!(
            load_last_good(&cfg, &ring5, &floored).map(|(m, _)| m.version),
            Some(3)
        );
        // Another manifest of version 3 (other bytes) is not the committed one.
        let other3 = SignedManifest::sign(
            &ManifestBody {
                chunk_size: 301,
                ..body(3)
            },
            &k1,
        )
        .expect("sign");
        std::fs::write(cache.join("current.json"), other3.to_json().expect("json")).expect("w");
        assert!(load_last_good(&cfg, &ring5, &floored).is_none());
        std::fs::write(cache.join("current.json"), v3.to_json().expect("json")).expect("w");
        // The trust state holds a newer list that retired its key: not booted.
        let k2 = signer(&root, 72, 2, u64::MAX);
        let mut rotated = ring.clone();
        assert!(rotated
            .verify(&SignedManifest::sign(&body(1), &k2).expect("sign"), None)
            .1
            .is_ok());
        assert!(load_last_good(&cfg, &rotated, &fresh).is_none());
        assert!(load_last_good(&cfg, &ring, &fresh).is_some());
    }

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
