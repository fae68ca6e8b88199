//! The registry service: serves a [`Store`] over Zenoh.
//!
//! - puts each route's new current signed manifest on `keys::manifest(route)` (JSON);
//! - a queryable on `keys::MANIFEST_ALL` answers the current manifest of the routes a query
//!   names (drones that join late);
//! - a queryable on `skylane/registry/artifact/<sha256>/<chunk>` answers artifact bytes in
//!   the chunk size the manifest names (only artifacts some manifest references);
//! - a queryable on `keys::REGISTRY_CONTROL` rescans the store at once (publish sends it);
//!   the store is also rescanned every [`ServiceConfig::poll_interval`], so a version
//!   written while no notification got through is still announced.
//!
//! All state is on disk; a restarted service announces every route's current version.

use crate::error::StoreError;
use crate::manifest::SignedManifest;
use crate::store::Store;
use ed25519_dalek::VerifyingKey;
use skylane_core::keys;
use std::collections::{BTreeMap, HashMap};
use std::sync::{Arc, Mutex};
use std::time::Duration;
use zenoh::key_expr::KeyExpr;
use zenoh::qos::CongestionControl;

/// Default interval between two store rescans.
pub const DEFAULT_POLL_INTERVAL: Duration = Duration::from_millis(500);

/// Errors of the service.
#[derive(Debug, thiserror::Error)]
pub enum ServiceError {
    /// The store failed.
    #[error(transparent)]
    Store(#[from] StoreError),
    /// Zenoh failed.
    #[error("zenoh: {0}")]
    Zenoh(String),
}

fn zerr(e: impl std::fmt::Display) -> ServiceError {
    ServiceError::Zenoh(e.to_string())
}

/// Settings of the service.
#[derive(Debug)]
pub struct ServiceConfig {
    /// The store folder.
    pub store: std::path::PathBuf,
    /// The Zenoh session settings.
    pub zenoh: zenoh::Config,
    /// Interval between store rescans.
    pub poll_interval: Duration,
    /// When given, manifests that do not verify against it are not served (and logged).
    pub public_key: Option<VerifyingKey>,
}

/// What the service serves now.
#[derive(Debug, Default)]
struct State {
    /// Route → its current signed manifest and version.
    current: BTreeMap<String, (u64, SignedManifest)>,
    /// Artifact sha256 → (size, chunk size), for every version of every route.
    objects: HashMap<String, (u64, u64)>,
}

type Shared = Arc<Mutex<State>>;

fn lock(s: &Shared) -> std::sync::MutexGuard<'_, State> {
    s.lock().unwrap_or_else(|p| p.into_inner())
}

/// Rescans the store; returns the routes whose current version changed.
fn rescan(
    store: &Store,
    state: &Shared,
    key: Option<&VerifyingKey>,
) -> Result<Vec<(String, SignedManifest)>, StoreError> {
    let mut current = BTreeMap::new();
    let mut objects = HashMap::new();
    for rv in store.list()? {
        for b in &rv.versions {
            objects.insert(b.artifact_sha256.clone(), (b.artifact_size, b.chunk_size));
        }
        // The highest version that verifies (all of them without a key).
        for b in rv.versions.iter().rev() {
            let signed = store.manifest(&rv.route, b.version)?;
            if let Some(k) = key {
                if let Err(e) = signed.verify(k) {
                    tracing::error!(route = %rv.route, version = b.version, "not serving manifest: {e}");
                    continue;
                }
            }
            current.insert(rv.route.clone(), (b.version, signed));
            break;
        }
    }
    let mut st = lock(state);
    let changed = current
        .iter()
        .filter(|(r, (v, _))| st.current.get(*r).map(|(old, _)| old) != Some(v))
        .map(|(r, (_, m))| (r.clone(), m.clone()))
        .collect();
    st.current = current;
    st.objects = objects;
    Ok(changed)
}

async fn announce(session: &zenoh::Session, changed: Vec<(String, SignedManifest)>) {
    for (route, m) in changed {
        let json = match m.to_json() {
            Ok(j) => j,
            Err(e) => {
                tracing::error!(%route, "{e}");
                continue;
            }
        };
        match session
            .put(keys::manifest(&route), json)
            .congestion_control(CongestionControl::Block)
            .await
        {
            Ok(()) => tracing::info!(%route, "announced new current version"),
            Err(e) => tracing::error!(%route, "announce failed: {e}"),
        }
    }
}

fn current_json(state: &Shared) -> String {
    let st = lock(state);
    let v: Vec<&SignedManifest> = st.current.values().map(|(_, m)| m).collect();
    serde_json::to_string(&v).unwrap_or_else(|_| "[]".into())
}

/// Runs the service until `shutdown` resolves.
pub async fn run(
    cfg: ServiceConfig,
    shutdown: impl std::future::Future<Output = ()>,
) -> Result<(), ServiceError> {
    let store = Store::open(&cfg.store)?;
    let session = zenoh::open(cfg.zenoh).await.map_err(zerr)?;
    let state: Shared = Arc::default();
    let key = cfg.public_key;

    let manifest_q = session
        .declare_queryable(keys::MANIFEST_ALL)
        .await
        .map_err(zerr)?;
    let artifact_q = session
        .declare_queryable(format!("{}/registry/artifact/**", keys::ROOT))
        .await
        .map_err(zerr)?;
    let control_q = session
        .declare_queryable(keys::REGISTRY_CONTROL)
        .await
        .map_err(zerr)?;

    let changed = rescan(&store, &state, key.as_ref())?;
    tracing::info!(routes = changed.len(), store = %cfg.store.display(), "registry serving");
    announce(&session, changed).await;

    let st = state.clone();
    let manifests = tokio::spawn(async move {
        while let Ok(q) = manifest_q.recv_async().await {
            let replies: Vec<(String, String)> = {
                let s = lock(&st);
                s.current
                    .iter()
                    .filter_map(|(route, (_, m))| {
                        let k = keys::manifest(route);
                        let ke = KeyExpr::try_from(k.clone()).ok()?;
                        if q.key_expr().intersects(&ke) {
                            Some((k, m.to_json().ok()?))
                        } else {
                            None
                        }
                    })
                    .collect()
            };
            for (k, j) in replies {
                if let Err(e) = q.reply(k, j).await {
                    tracing::warn!("manifest reply failed: {e}");
                }
            }
        }
    });

    let st = state.clone();
    let store2 = store.clone();
    let artifacts = tokio::spawn(async move {
        while let Ok(q) = artifact_q.recv_async().await {
            let ke = q.key_expr().as_str().to_string();
            let mut parts = ke.rsplit('/');
            let (idx, sha) = (
                parts.next().and_then(|i| i.parse::<u64>().ok()),
                parts.next(),
            );
            let chunk_size = sha.and_then(|s| lock(&st).objects.get(s).map(|o| o.1));
            let result = match (idx, sha, chunk_size) {
                (Some(i), Some(sha), Some(cs)) => {
                    store2.read_chunk(sha, i, cs).map_err(|e| e.to_string())
                }
                _ => Ok(None),
            };
            let r = match result {
                Ok(Some(bytes)) => q.reply(q.key_expr().clone(), bytes).await,
                Ok(None) => q.reply_err("no such artifact chunk").await,
                Err(e) => {
                    tracing::error!("reading {ke}: {e}");
                    q.reply_err("registry store error").await
                }
            };
            if let Err(e) = r {
                tracing::warn!("artifact reply failed: {e}");
            }
        }
    });

    let st = state.clone();
    let store3 = store.clone();
    let sess = session.clone();
    let rescanner = tokio::spawn(async move {
        let mut tick = tokio::time::interval(cfg.poll_interval);
        loop {
            tick.tick().await;
            match rescan(&store3, &st, key.as_ref()) {
                Ok(changed) => announce(&sess, changed).await,
                Err(e) => tracing::error!("store rescan failed: {e}"),
            }
        }
    });

    let st = state.clone();
    let sess = session.clone();
    let control = tokio::spawn(async move {
        while let Ok(q) = control_q.recv_async().await {
            // Rescan now, announce what changed, answer with what is current.
            let json = match rescan(&store, &st, key.as_ref()) {
                Ok(changed) => {
                    announce(&sess, changed).await;
                    current_json(&st)
                }
                Err(e) => serde_json::json!({ "error": e.to_string() }).to_string(),
            };
            if let Err(e) = q.reply(keys::REGISTRY_CONTROL, json).await {
                tracing::warn!("control reply failed: {e}");
            }
        }
    });

    shutdown.await;
    tracing::info!("registry shutting down");
    for t in [manifests, artifacts, rescanner, control] {
        t.abort();
    }
    session.close().await.map_err(zerr)?;
    Ok(())
}

/// Asks a running registry to rescan its store now (what `skylane registry publish` does
/// after writing a version); returns the current manifests it answered with, or `None`
/// when no registry answered within `timeout`.
pub async fn request_rescan(
    session: &zenoh::Session,
    timeout: Duration,
) -> Result<Option<Vec<SignedManifest>>, ServiceError> {
    let replies = session
        .get(keys::REGISTRY_CONTROL)
        .timeout(timeout)
        .await
        .map_err(zerr)?;
    while let Ok(r) = replies.recv_async().await {
        if let Ok(s) = r.into_result() {
            let list: Vec<SignedManifest> =
                serde_json::from_slice(&s.payload().to_bytes()).map_err(zerr)?;
            return Ok(Some(list));
        }
    }
    Ok(None)
}
