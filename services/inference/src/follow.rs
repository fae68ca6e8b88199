//! Model following: the drone's inference service takes its model from the ground registry.
//!
//! ```text
//! registry ──zenoh──▶ Follower (skylane-registry: key list, signature, route, backbone,
//!                     size, version, expiry, sha256) ──FollowEvent::Verified──▶ loader thread
//! loader: Model::load_with_backbone (the backbone session is reused when the new head was
//!         trained on the same backbone shape) ──Candidate──▶ InferenceService: between two
//!         frames, on its serving thread, one probe frame; only a model that answered it is
//!         committed (current.json: the last good model a restart boots) and swapped in
//! ```
//!
//! The drone's own backbone is the one it is started with (`--backbone`: fp32, int8, an id
//! or a sha256), by default the default backbone of its model store (`$SKYLANE_HOME`); a
//! model trained on another (an fp32 model on an INT8 drone, or the reverse) is refused
//! before a byte of it is fetched. At start the last
//! good model comes from the cache folder, so a drone flies with the registry down. The
//! model answers under the registry's identity ([`ArtifactModel::with_registry_identity`]):
//! every yaw command, and so every telemetry sample, carries the artifact sha256 and the
//! registry version it was computed with — the proof that an update took.
//!
//! A model that passes the registry's checks but does not load here, or does not answer a
//! probe frame with a finite yaw (a corrupt head file in the right archive, a head whose
//! shape is not its manifest's), is rejected: the follower remembers it as refused
//! (`load_failed`), the model in use stays, and the cache keeps the last good model.
//! [`ModelFeed::status`] says where the model in use stands (stale, last refusal) for
//! telemetry.

use crate::model::ArtifactModel;
use crate::Candidate;
use ed25519_dalek::VerifyingKey;
use skylane_models::{Backbone, Model};
use skylane_registry::follower::{
    FollowEvent, FollowStatus, Follower, FollowerConfig, StatusHandle, VerifiedModel,
};
use std::path::PathBuf;
use std::sync::mpsc;
use std::sync::Arc;
use std::time::Duration;
use zenoh::Wait;

/// Settings of model following.
#[derive(Debug, Clone)]
pub struct FollowConfig {
    /// The drone (for logs, and the canary candidates it is named in).
    pub drone_id: String,
    /// The route assigned to the drone.
    pub route: String,
    /// The fleet's root public key.
    pub public_key: VerifyingKey,
    /// Folder of the last good model (per drone).
    pub cache_dir: PathBuf,
    /// The drone's backbone: a sha256 or another selector of
    /// [`skylane_models::Store::resolve_backbone`] (`int8`, `fp32`, an id); `None`: the
    /// model store's default backbone. Models trained on another are refused.
    pub backbone_sha256: Option<String>,
    /// Camera frame size (width, height) the models answer.
    pub frame_size: (u32, u32),
    /// Interval between manifest queries (catches missed announcements); `None`: the
    /// follower's default.
    pub requery_interval: Option<Duration>,
}

/// Errors starting model following.
#[derive(Debug, thiserror::Error)]
pub enum FollowError {
    /// The model store has no backbone to check models against.
    #[error("the drone's backbone: {0}")]
    Backbone(#[from] skylane_models::ModelError),
    /// The Zenoh session did not open.
    #[error("zenoh: {0}")]
    Zenoh(String),
    /// The follower did not start.
    #[error(transparent)]
    Follower(#[from] skylane_registry::follower::FollowerError),
    /// A thread did not start.
    #[error("cannot start a thread: {0}")]
    Thread(String),
}

/// Loads verified models, reusing the backbone session when the shape is the same.
struct Loader {
    store: skylane_models::Store,
    frame_size: (u32, u32),
    backbone: Option<Arc<Backbone>>,
}

impl Loader {
    /// Loads `v` (the probe frame comes later, where it will fly).
    fn load(&mut self, v: &VerifiedModel) -> Result<ArtifactModel, String> {
        let model = match &self.backbone {
            Some(b) if b.spec() == &v.model().backbone => {
                Model::load_with_backbone(&v.dir, b.clone())
            }
            _ => Model::load_with_store(&v.dir, &self.store),
        }
        .map_err(|e| e.to_string())?;
        self.backbone = Some(model.backbone().clone());
        Ok(ArtifactModel::new(Arc::new(model), self.frame_size)
            .with_registry_identity(v.sha256.clone(), v.version))
    }
}

/// The follower's verdict on `pending` once its model answered (or failed) the probe
/// frame: commit it as the last good model, or reject it. `flying` tracks what flies.
fn verdict(
    drone: String,
    pending: Box<skylane_registry::PendingModel>,
    flying: Arc<std::sync::Mutex<Option<(u64, String)>>>,
    load_ms: f64,
) -> crate::Verdict {
    Box::new(move |outcome| {
        let (version, sha256, from_cache) = (
            pending.model().version,
            pending.model().sha256.clone(),
            pending.from_cache(),
        );
        let keeping = flying.lock().unwrap_or_else(|p| p.into_inner()).clone();
        match outcome {
            Ok(()) => {
                match pending.commit() {
                    Ok(true) => {}
                    Ok(false) => return false, // a newer one is in use
                    Err(e) => tracing::error!(
                        drone = %drone,
                        version,
                        "model flies but is not the cached last good one: {e}"
                    ),
                }
                tracing::info!(
                    drone = %drone,
                    version,
                    sha256 = %sha256,
                    from_cache,
                    load_ms,
                    "model ready (loaded, probe frame answered): flying it from the next frame"
                );
                *flying.lock().unwrap_or_else(|p| p.into_inner()) = Some((version, sha256));
                true
            }
            Err(e) => {
                let reason = pending.reject(e);
                tracing::warn!(
                    drone = %drone,
                    version,
                    sha256 = %sha256,
                    from_cache,
                    kind = reason.kind(),
                    keeping = ?keeping,
                    "model refused: it does not load: {reason}"
                );
                false
            }
        }
    })
}

/// A running model feed: the registry follower and the loader behind it. Dropping it stops
/// following (the model in use stays in the service).
pub struct ModelFeed {
    models: Option<mpsc::Receiver<Candidate>>,
    backbone_sha256: String,
    // Declared last: dropped after the receiver, so the loader's sends fail and it ends.
    follower: Option<Follower>,
    threads: Vec<std::thread::JoinHandle<()>>,
}

impl std::fmt::Debug for ModelFeed {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ModelFeed")
            .field("backbone_sha256", &self.backbone_sha256)
            .field(
                "current",
                &self.follower.as_ref().and_then(Follower::current),
            )
            .finish_non_exhaustive()
    }
}

impl ModelFeed {
    /// Opens a Zenoh session with `zenoh` and follows `cfg.route` on it, with backbones
    /// and the drone's own backbone from `store`.
    pub fn start(
        cfg: FollowConfig,
        zenoh: zenoh::Config,
        store: skylane_models::Store,
    ) -> Result<Self, FollowError> {
        let backbone_sha256 = match &cfg.backbone_sha256 {
            Some(s) => store.resolve_backbone(s)?.sha256,
            None => store.default_backbone()?.sha256,
        };
        let session = zenoh::open(zenoh)
            .wait()
            .map_err(|e| FollowError::Zenoh(e.to_string()))?;
        let mut fcfg = FollowerConfig::new(
            cfg.route.clone(),
            cfg.public_key,
            backbone_sha256.clone(),
            cfg.cache_dir.clone(),
        );
        fcfg.drone_id = Some(cfg.drone_id.clone());
        if let Some(i) = cfg.requery_interval {
            fcfg.requery_interval = i;
        }
        let (events_tx, events_rx) = mpsc::channel::<FollowEvent>();
        let (models_tx, models_rx) = mpsc::channel::<Candidate>();
        let mut loader = Loader {
            store,
            frame_size: cfg.frame_size,
            backbone: None,
        };
        let drone = cfg.drone_id.clone();
        let loader_thread = std::thread::Builder::new()
            .name("model-loader".into())
            .spawn(move || {
                let flying = Arc::new(std::sync::Mutex::new(None::<(u64, String)>));
                for ev in events_rx {
                    match ev {
                        FollowEvent::Verified(pending) => {
                            let t0 = std::time::Instant::now();
                            match loader.load(pending.model()) {
                                Ok(m) => {
                                    let load_ms = t0.elapsed().as_secs_f64() * 1e3;
                                    let v = verdict(drone.clone(), pending, flying.clone(), load_ms);
                                    if models_tx.send(Candidate::new(Box::new(m), Some(v))).is_err() {
                                        return;
                                    }
                                }
                                Err(e) => {
                                    let (version, sha256, from_cache) = (
                                        pending.model().version,
                                        pending.model().sha256.clone(),
                                        pending.from_cache(),
                                    );
                                    let reason = pending.reject(e);
                                    tracing::warn!(
                                        drone = %drone,
                                        version,
                                        sha256 = %sha256,
                                        from_cache,
                                        kind = reason.kind(),
                                        keeping = ?flying.lock().unwrap_or_else(|p| p.into_inner()),
                                        "model refused: it does not load: {reason}"
                                    );
                                }
                            }
                        }
                        FollowEvent::Refused {
                            version,
                            sha256,
                            reason,
                        } => tracing::warn!(
                            drone = %drone,
                            ?version,
                            ?sha256,
                            kind = reason.kind(),
                            keeping = ?flying.lock().unwrap_or_else(|p| p.into_inner()),
                            "model refused: {reason}"
                        ),
                        FollowEvent::Stale {
                            version,
                            valid_until_unix_s,
                        } => tracing::warn!(
                            drone = %drone,
                            version,
                            valid_until_unix_s,
                            "model_stale: the model in use is past its manifest's (or key list's) expiry; flying on"
                        ),
                    }
                }
            })
            .map_err(|e| FollowError::Thread(e.to_string()))?;
        let follower = Follower::start(session, fcfg, move |ev| {
            let _ = events_tx.send(ev);
        })?;
        tracing::info!(
            drone = %cfg.drone_id,
            route = %cfg.route,
            backbone = %backbone_sha256,
            cache = %cfg.cache_dir.display(),
            "following the route's model"
        );
        Ok(Self {
            models: Some(models_rx),
            backbone_sha256,
            follower: Some(follower),
            threads: vec![loader_thread],
        })
    }

    /// The backbone sha256 models are checked against.
    pub fn backbone_sha256(&self) -> &str {
        &self.backbone_sha256
    }

    /// The last good model: the last one that loaded and answered its probe frame.
    pub fn installed(&self) -> Option<VerifiedModel> {
        self.follower.as_ref().and_then(Follower::current)
    }

    /// Where the model in use stands (stale, last refusal).
    pub fn status(&self) -> FollowStatus {
        self.follower
            .as_ref()
            .map(Follower::status)
            .unwrap_or_default()
    }

    /// A handle that reads [`Self::status`] from another thread (the service's).
    pub fn status_handle(&self) -> Option<StatusHandle> {
        self.follower.as_ref().map(Follower::status_handle)
    }

    /// Waits up to `timeout` for the next loaded model (fly it with
    /// [`Candidate::try_fly`]). `None` on timeout, or when the feed has stopped or was
    /// handed to [`Self::forward_to`].
    pub fn next_model(&self, timeout: Duration) -> Option<Candidate> {
        self.models.as_ref()?.recv_timeout(timeout).ok()
    }

    /// From now on hands every new model to `swap` (a running service swaps it in between
    /// two frames).
    pub fn forward_to(&mut self, swap: crate::SwapHandle) -> Result<(), FollowError> {
        let Some(rx) = self.models.take() else {
            return Ok(());
        };
        let t = std::thread::Builder::new()
            .name("model-forward".into())
            .spawn(move || {
                for m in rx {
                    if swap.swap(m).is_err() {
                        return;
                    }
                }
            })
            .map_err(|e| FollowError::Thread(e.to_string()))?;
        self.threads.push(t);
        Ok(())
    }
}

impl Drop for ModelFeed {
    fn drop(&mut self) {
        self.models = None;
        // Stops the follower thread; its callback (holding the loader's sender) drops, the
        // loader and the forwarder end.
        self.follower = None;
        for t in self.threads.drain(..) {
            let _ = t.join();
        }
    }
}
