//! The client a drone runs to follow its route's model.
//!
//! A [`Follower`] runs on its own thread (with its own small async runtime of one worker,
//! so the caller needs none) on a Zenoh session the caller opened. It
//! 1. loads the last good model from its cache folder (so a drone starts with the registry
//!    down) and reports it;
//! 2. subscribes to `keys::manifest(route)` and queries it once (late joiners), and queries
//!    again every [`FollowerConfig::requery_interval`] (a missed announcement or a
//!    restarted registry is caught up);
//! 3. for each manifest newer than the model it has: checks the signature against the
//!    fleet's public key, the route, the backbone sha256 and the size limit; fetches the
//!    artifact in chunks; checks its size and sha256; unpacks it, checks the model manifest
//!    inside equals the signed one; installs it in the cache (atomic rename, then
//!    `current.json`), and reports it through the callback.
//!
//! Anything refused is reported ([`FollowEvent::Refused`]) and the last good model stays.
//! Versions must grow: a replayed older manifest is ignored.
//!
//! Cache layout: `CACHE/current.json` (signed manifest of the model in use),
//! `CACHE/models/<sha256>/` (unpacked artifacts), `CACHE/tmp/` (work in progress).

use crate::archive::{pack_dir, sha256_hex, unpack};
use crate::error::{ArchiveError, IoError, ManifestError};
use crate::fsutil::write_atomic;
use crate::manifest::{ManifestBody, SignedManifest};
use crate::store::MODEL_MANIFEST_FILE;
use ed25519_dalek::VerifyingKey;
use skylane_core::keys;
use skylane_core::wire::ModelManifest;
use std::collections::HashSet;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};
use std::time::Duration;

/// Default limits and timings of a follower.
pub mod defaults {
    use std::time::Duration;
    /// Wait for one chunk reply.
    pub const CHUNK_TIMEOUT: Duration = Duration::from_secs(5);
    /// Wait for the answer to a manifest query.
    pub const QUERY_TIMEOUT: Duration = Duration::from_secs(2);
    /// Interval between two manifest queries.
    pub const REQUERY_INTERVAL: Duration = Duration::from_secs(5);
    /// Chunk requests in flight at once.
    pub const CHUNK_WINDOW: usize = 8;
    /// Largest artifact accepted, bytes.
    pub const MAX_ARTIFACT_BYTES: u64 = 1 << 30;
}

/// Settings of a follower.
#[derive(Debug, Clone)]
pub struct FollowerConfig {
    /// The route assigned to this drone.
    pub route: String,
    /// The fleet's public key.
    pub public_key: VerifyingKey,
    /// sha256 of this drone's backbone; a model trained on another is refused.
    pub backbone_sha256: String,
    /// Cache folder for the last good model (per drone).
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
}

impl FollowerConfig {
    /// A config with the [`defaults`].
    pub fn new(
        route: impl Into<String>,
        public_key: VerifyingKey,
        backbone_sha256: impl Into<String>,
        cache_dir: impl Into<PathBuf>,
    ) -> Self {
        Self {
            route: route.into(),
            public_key,
            backbone_sha256: backbone_sha256.into(),
            cache_dir: cache_dir.into(),
            chunk_timeout: defaults::CHUNK_TIMEOUT,
            query_timeout: defaults::QUERY_TIMEOUT,
            requery_interval: defaults::REQUERY_INTERVAL,
            chunk_window: defaults::CHUNK_WINDOW,
            max_artifact_bytes: defaults::MAX_ARTIFACT_BYTES,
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
}

impl VerifiedModel {
    /// The model's own manifest.
    pub fn model(&self) -> &ModelManifest {
        &self.body.model
    }
}

/// Why a manifest or artifact was refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum Refusal {
    /// The payload does not parse or has an unknown format version.
    #[error("malformed manifest: {0}")]
    Malformed(String),
    /// The signature does not verify against the fleet's key.
    #[error("bad signature: {0}")]
    BadSignature(String),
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
    /// The artifact is larger than allowed.
    #[error("artifact of {0} bytes exceeds the limit")]
    TooLarge(u64),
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
    /// Fetching failed (registry unreachable, timeout); retried on the next query.
    #[error("fetch failed: {0}")]
    Fetch(String),
    /// The cache could not be written.
    #[error("cache: {0}")]
    Cache(String),
}

impl Refusal {
    /// Transient refusals are retried; the others are final for that manifest.
    pub fn is_transient(&self) -> bool {
        matches!(self, Refusal::Fetch(_) | Refusal::Cache(_))
    }
}

/// What the follower reports.
#[derive(Debug, Clone, PartialEq)]
pub enum FollowEvent {
    /// A model is ready to swap in (`from_cache`: loaded from disk at start).
    Installed {
        /// The model.
        model: Box<VerifiedModel>,
        /// Loaded from the cache at start rather than fetched.
        from_cache: bool,
    },
    /// A manifest or artifact was refused; the current model stays.
    Refused {
        /// The manifest's version, when it could be read.
        version: Option<u64>,
        /// The manifest's artifact sha256, when it could be read.
        sha256: Option<String>,
        /// Why.
        reason: Refusal,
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
}

fn cache_paths(cache: &Path) -> (PathBuf, PathBuf, PathBuf) {
    (
        cache.join("current.json"),
        cache.join("models"),
        cache.join("tmp"),
    )
}

/// Checks a signed manifest against the follower's settings (no fetching).
pub fn check_manifest(
    cfg: &FollowerConfig,
    signed: &SignedManifest,
) -> Result<ManifestBody, Refusal> {
    let body = signed.verify(&cfg.public_key).map_err(|e| match e {
        ManifestError::BadSignature(m) => Refusal::BadSignature(m),
        other => Refusal::Malformed(other.to_string()),
    })?;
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
    Ok(body)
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

/// Loads and re-verifies the last good model in `cfg.cache_dir` (signature, route,
/// backbone, and the unpacked files' sha256). `Ok(None)` when there is none or it no
/// longer passes (it is then not used).
pub fn load_last_good(cfg: &FollowerConfig) -> Option<VerifiedModel> {
    let (current, models, _) = cache_paths(&cfg.cache_dir);
    let bytes = std::fs::read(&current).ok()?;
    let signed = SignedManifest::from_json(&bytes).ok()?;
    let body = match check_manifest(cfg, &signed) {
        Ok(b) => b,
        Err(e) => {
            tracing::warn!("cached model not used: {e}");
            return None;
        }
    };
    let dir = models.join(&body.artifact_sha256);
    if let Err(e) = check_dir(&dir, &body) {
        tracing::warn!("cached model not used: {e}");
        return None;
    }
    Some(VerifiedModel {
        version: body.version,
        sha256: body.artifact_sha256.clone(),
        dir,
        body,
    })
}

async fn fetch_artifact(
    session: &zenoh::Session,
    cfg: &FollowerConfig,
    body: &ManifestBody,
) -> Result<Vec<u8>, Refusal> {
    let n = body.chunk_count();
    let mut out = Vec::with_capacity(body.artifact_size as usize);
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
        let mut got = Vec::new();
        for (k, replies) in pending.into_iter().enumerate() {
            got.push(match replies.recv_async().await {
                Ok(r) => match r.into_result() {
                    Ok(s) => Ok(Some(s.payload().to_bytes().into_owned())),
                    Err(_) => Ok(None),
                },
                Err(_) => Err(Refusal::Fetch(format!(
                    "no reply for chunk {}",
                    next + k as u64
                ))),
            });
        }
        for (k, r) in got.into_iter().enumerate() {
            let i = next + k as u64;
            let expected = body
                .chunk_size
                .min(body.artifact_size - i * body.chunk_size);
            match r? {
                Some(bytes) if bytes.len() as u64 == expected => out.extend_from_slice(&bytes),
                Some(bytes) => {
                    return Err(Refusal::Truncated {
                        expected: body.artifact_size,
                        got: out.len() as u64 + bytes.len() as u64,
                    })
                }
                None => {
                    return Err(Refusal::Truncated {
                        expected: body.artifact_size,
                        got: out.len() as u64,
                    })
                }
            }
        }
        next = end;
    }
    Ok(out)
}

/// Installs a verified artifact: unpack to tmp, check, rename into models/, update
/// current.json.
fn install(
    cfg: &FollowerConfig,
    signed: &SignedManifest,
    body: &ManifestBody,
    bytes: Option<&[u8]>,
) -> Result<VerifiedModel, Refusal> {
    let (current, models, tmp) = cache_paths(&cfg.cache_dir);
    let final_dir = models.join(&body.artifact_sha256);
    let cache_err = |e: &dyn std::fmt::Display| Refusal::Cache(e.to_string());
    if let Some(bytes) = bytes {
        std::fs::create_dir_all(&tmp).map_err(|e| cache_err(&e))?;
        std::fs::create_dir_all(&models).map_err(|e| cache_err(&e))?;
        let nonce: u64 = rand::random();
        let work = tmp.join(format!("{}-{nonce:016x}", body.artifact_sha256));
        unpack(bytes, &work).map_err(|e: ArchiveError| Refusal::BadContent(e.to_string()))?;
        if let Err(e) = check_dir(&work, body) {
            let _ = std::fs::remove_dir_all(&work);
            return Err(e);
        }
        if final_dir.exists() {
            let _ = std::fs::remove_dir_all(&final_dir);
        }
        std::fs::rename(&work, &final_dir).map_err(|e| cache_err(&e))?;
        crate::fsutil::sync_dir(&models).map_err(|e| cache_err(&e))?;
    }
    let json = signed.to_json().map_err(|e| cache_err(&e))?;
    write_atomic(&current, json.as_bytes()).map_err(|e| cache_err(&e))?;
    Ok(VerifiedModel {
        version: body.version,
        sha256: body.artifact_sha256.clone(),
        dir: final_dir,
        body: body.clone(),
    })
}

struct Worker<F> {
    session: zenoh::Session,
    cfg: FollowerConfig,
    current: Arc<Mutex<Option<VerifiedModel>>>,
    refused: HashSet<(u64, String)>,
    on_event: F,
}

impl<F: FnMut(FollowEvent)> Worker<F> {
    fn current_version(&self) -> Option<u64> {
        self.current
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .as_ref()
            .map(|m| m.version)
    }

    fn refuse(&mut self, version: Option<u64>, sha256: Option<String>, reason: Refusal) {
        tracing::warn!(route = %self.cfg.route, ?version, "refused: {reason}");
        if let (Some(v), Some(s), false) = (version, sha256.as_ref(), reason.is_transient()) {
            self.refused.insert((v, s.clone()));
        }
        (self.on_event)(FollowEvent::Refused {
            version,
            sha256,
            reason,
        });
    }

    async fn handle(&mut self, payload: &[u8]) {
        let signed = match SignedManifest::from_json(payload) {
            Ok(s) => s,
            Err(e) => return self.refuse(None, None, Refusal::Malformed(e.to_string())),
        };
        let peek = signed.body_unverified().ok();
        let (pv, ps) = (
            peek.as_ref().map(|b| b.version),
            peek.as_ref().map(|b| b.artifact_sha256.clone()),
        );
        if let (Some(v), Some(s)) = (pv, ps.as_ref()) {
            if self.refused.contains(&(v, s.clone())) {
                return;
            }
        }
        let body = match check_manifest(&self.cfg, &signed) {
            Ok(b) => b,
            Err(r) => return self.refuse(pv, ps, r),
        };
        if self.current_version().is_some_and(|v| v >= body.version) {
            return; // not newer: an echo or a replay
        }
        let (_, models, _) = cache_paths(&self.cfg.cache_dir);
        let cached = models.join(&body.artifact_sha256);
        let result = if cached.is_dir() && check_dir(&cached, &body).is_ok() {
            // Already have these bytes (a rollback to a model flown before).
            install(&self.cfg, &signed, &body, None)
        } else {
            match fetch_artifact(&self.session, &self.cfg, &body).await {
                Ok(bytes) => {
                    let sha = sha256_hex(&bytes);
                    if bytes.len() as u64 != body.artifact_size {
                        Err(Refusal::Truncated {
                            expected: body.artifact_size,
                            got: bytes.len() as u64,
                        })
                    } else if sha != body.artifact_sha256 {
                        Err(Refusal::Sha256Mismatch {
                            expected: body.artifact_sha256.clone(),
                            found: sha,
                        })
                    } else {
                        install(&self.cfg, &signed, &body, Some(&bytes))
                    }
                }
                Err(e) => Err(e),
            }
        };
        match result {
            Ok(model) => {
                tracing::info!(route = %self.cfg.route, version = model.version, sha256 = %model.sha256, "model installed");
                *self.current.lock().unwrap_or_else(|p| p.into_inner()) = Some(model.clone());
                (self.on_event)(FollowEvent::Installed {
                    model: Box::new(model),
                    from_cache: false,
                });
            }
            Err(r) => self.refuse(Some(body.version), Some(body.artifact_sha256), r),
        }
    }

    async fn query(&mut self) {
        let replies = match self
            .session
            .get(keys::manifest(&self.cfg.route))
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

    async fn run(mut self, mut stop: tokio::sync::oneshot::Receiver<()>) {
        if let Some(m) = load_last_good(&self.cfg) {
            *self.current.lock().unwrap_or_else(|p| p.into_inner()) = Some(m.clone());
            (self.on_event)(FollowEvent::Installed {
                model: Box::new(m),
                from_cache: true,
            });
        }
        let sub = match self
            .session
            .declare_subscriber(keys::manifest(&self.cfg.route))
            .await
        {
            Ok(s) => s,
            Err(e) => return tracing::error!("cannot subscribe to manifests: {e}"),
        };
        self.query().await;
        let mut tick = tokio::time::interval(self.cfg.requery_interval);
        tick.tick().await;
        loop {
            tokio::select! {
                _ = &mut stop => break,
                s = sub.recv_async() => match s {
                    Ok(s) => { let p = s.payload().to_bytes().into_owned(); self.handle(&p).await }
                    Err(_) => break,
                },
                _ = tick.tick() => self.query().await,
            }
        }
    }
}

/// A running follower; dropping it stops it.
pub struct Follower {
    current: Arc<Mutex<Option<VerifiedModel>>>,
    stop: Option<tokio::sync::oneshot::Sender<()>>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl Follower {
    /// Starts following `cfg.route` on `session`; `on_event` is called on the follower's
    /// thread for every installed or refused model (send it into a channel to hand it to
    /// another thread).
    pub fn start(
        session: zenoh::Session,
        cfg: FollowerConfig,
        on_event: impl FnMut(FollowEvent) + Send + 'static,
    ) -> Result<Self, FollowerError> {
        std::fs::create_dir_all(&cfg.cache_dir)
            .map_err(|e| IoError::new("create dir", &cfg.cache_dir, e))?;
        let current = Arc::new(Mutex::new(None));
        let (tx, rx) = tokio::sync::oneshot::channel();
        let worker = Worker {
            session,
            cfg,
            current: current.clone(),
            refused: HashSet::new(),
            on_event,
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
            current,
            stop: Some(tx),
            thread: Some(thread),
        })
    }

    /// The model in use now (the last one installed), if any.
    pub fn current(&self) -> Option<VerifiedModel> {
        self.current
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .clone()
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
