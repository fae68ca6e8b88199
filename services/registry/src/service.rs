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
//! A rescan lists the store's manifest files and reads only those that are new or changed
//! (by size, mtime and inode: manifests are immutable once written); a file that does not
//! parse, does not verify or contradicts its name is skipped and logged once with the file
//! and why — it never stops the rescan or the start-up. With the fleet's root key, a route's
//! current version is its highest manifest whose signing key the highest key list in the
//! store holds (what a drone would accept, expiry aside: an expired manifest is served and
//! logged, drones decide). File reads and signature checks run on Tokio's blocking pool,
//! never on the runtime's workers.
//!
//! All state is on disk; a restarted service announces every route's current version.

use crate::error::StoreError;
use crate::keylist::KeyListBody;
use crate::manifest::{ManifestBody, SignedManifest};
use crate::rollout;
use crate::signing::Signer;
use crate::store::{read_manifest_file, Skipped, Store};
use crate::verify::Verifier;
use ed25519_dalek::VerifyingKey;
use skylane_core::keys;
use skylane_core::rollout::{
    Gate, GateFlightsReply, GateQuery, RolloutState, GATE_QUERY_VERSION, MAX_GATE_FLIGHTS,
};
use std::collections::{BTreeMap, HashMap, HashSet};
use std::path::PathBuf;
use std::sync::{Arc, Mutex};
use std::time::{Duration, SystemTime};
use zenoh::key_expr::KeyExpr;
use zenoh::qos::CongestionControl;

/// Errors of the service.
#[derive(Debug, thiserror::Error)]
pub enum ServiceError {
    /// The store failed.
    #[error(transparent)]
    Store(#[from] StoreError),
    /// Zenoh failed.
    #[error("zenoh: {0}")]
    Zenoh(String),
    /// A blocking task failed.
    #[error("registry task: {0}")]
    Task(String),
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
    /// The fleet's root public key: when given, manifests whose chain does not verify
    /// against it are not served (and logged).
    pub public_key: Option<VerifyingKey>,
    /// The online signing key: when given, the rollout controller runs (it signs its
    /// decisions and the versions that carry them out).
    pub signer: Option<Signer>,
    /// The rollout gate.
    pub gate: Gate,
}

/// What the service serves now.
#[derive(Debug, Default)]
struct State {
    /// Route → its current signed manifest and version.
    current: BTreeMap<String, (u64, SignedManifest)>,
    /// Route → the stable manifest served beside a current canary candidate (the drones
    /// the candidate does not name keep it).
    stable: BTreeMap<String, SignedManifest>,
    /// Artifact sha256 → (size, chunk size), for every version of every route.
    objects: HashMap<String, (u64, u64)>,
}

type Shared = Arc<Mutex<State>>;

fn lock(s: &Shared) -> std::sync::MutexGuard<'_, State> {
    s.lock().unwrap_or_else(|p| p.into_inner())
}

/// What identifies a file's content for rescans: its size, mtime and inode.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Stamp {
    len: u64,
    mtime: Option<SystemTime>,
    ino: u64,
}

impl Stamp {
    fn of(m: &std::fs::Metadata) -> Self {
        #[cfg(unix)]
        let ino = std::os::unix::fs::MetadataExt::ino(m);
        #[cfg(not(unix))]
        let ino = 0;
        Self {
            len: m.len(),
            mtime: m.modified().ok(),
            ino,
        }
    }
}

/// A manifest file that read, parsed and (with a root key) verified.
#[derive(Debug, Clone)]
struct Readable {
    signed: SignedManifest,
    body: ManifestBody,
    /// The root-verified key list it carries and its signer's public key (hex), with a
    /// root key.
    chain: Option<(KeyListBody, String)>,
}

#[derive(Debug)]
struct Seen {
    stamp: Stamp,
    outcome: Result<Readable, String>,
}

/// One rescan's result.
#[derive(Debug, Default)]
pub struct Scan {
    /// Route → (version, manifest) to serve as current.
    current: BTreeMap<String, (u64, SignedManifest)>,
    /// Route → the stable manifest served beside a current canary candidate.
    stable: BTreeMap<String, SignedManifest>,
    /// Artifact sha256 → (size, chunk size).
    objects: HashMap<String, (u64, u64)>,
    /// Files skipped, and why.
    pub skipped: Vec<Skipped>,
    /// Manifest files read this time (the others were unchanged).
    pub files_read: usize,
}

/// Rescans a store, reading only what changed since the last scan.
#[derive(Debug)]
pub struct Scanner {
    store: Store,
    root: Option<VerifyingKey>,
    files: HashMap<PathBuf, Seen>,
    expired_reported: HashSet<(String, u64)>,
}

fn read_one(
    path: &std::path::Path,
    route: &str,
    version: u64,
    root: Option<&VerifyingKey>,
) -> Result<Readable, String> {
    let signed = read_manifest_file(path).map_err(|e| match e {
        StoreError::BadManifest { why, .. } => why.to_string(),
        other => other.to_string(),
    })?;
    let chain = match root {
        None => None,
        Some(root) => {
            let list = signed
                .key_list
                .verify(root)
                .map_err(|e| format!("its key list: {e}"))?;
            let key = list.key(&signed.key_id).ok_or_else(|| {
                format!(
                    "signed by key {}, which its own key list (version {}) does not hold",
                    signed.key_id, list.version
                )
            })?;
            signed.verify_with_list(&list).map_err(|e| e.to_string())?;
            Some((list, hex::encode(key.to_bytes())))
        }
    };
    let body = signed.body_unverified().map_err(|e| e.to_string())?;
    if body.version != version || body.route != route {
        return Err(format!(
            "holds route {:?} version {}, its file name says {route:?} version {version}",
            body.route, body.version
        ));
    }
    Ok(Readable {
        signed,
        body,
        chain,
    })
}

impl Scanner {
    /// A scanner of `store`; with `root`, only manifests whose chain verifies are served.
    pub fn new(store: Store, root: Option<VerifyingKey>) -> Self {
        Self {
            store,
            root,
            files: HashMap::new(),
            expired_reported: HashSet::new(),
        }
    }

    /// Lists the store, reads what changed, and picks each route's current version. Fails
    /// only when the store's manifest folder itself cannot be listed.
    pub fn scan(&mut self) -> Result<Scan, StoreError> {
        let (files, mut skipped) = self.store.manifest_files()?;
        let mut out = Scan::default();
        let mut present = HashSet::new();
        for f in &files {
            present.insert(f.path.clone());
            let stamp = match std::fs::symlink_metadata(&f.path) {
                Ok(m) if m.is_file() => Stamp::of(&m),
                Ok(_) => {
                    skipped.push(Skipped {
                        path: f.path.clone(),
                        why: "not a plain file".into(),
                    });
                    continue;
                }
                Err(e) => {
                    skipped.push(Skipped {
                        path: f.path.clone(),
                        why: format!("cannot stat: {e}"),
                    });
                    continue;
                }
            };
            if self.files.get(&f.path).is_some_and(|s| s.stamp == stamp) {
                continue;
            }
            out.files_read += 1;
            let outcome = read_one(&f.path, &f.route, f.version, self.root.as_ref());
            if let Err(why) = &outcome {
                tracing::error!(file = %f.path.display(), "manifest skipped: {why}");
            }
            self.files.insert(f.path.clone(), Seen { stamp, outcome });
        }
        self.files.retain(|p, _| present.contains(p));
        // The highest key list in the store decides which signing keys are in force.
        let top: Option<&KeyListBody> = files
            .iter()
            .filter_map(|f| {
                self.files
                    .get(&f.path)?
                    .outcome
                    .as_ref()
                    .ok()?
                    .chain
                    .as_ref()
            })
            .map(|(l, _)| l)
            .max_by_key(|l| l.version);
        for f in files.iter().rev() {
            let Some(seen) = self.files.get(&f.path) else {
                continue;
            };
            let r = match &seen.outcome {
                Ok(r) => r,
                Err(why) => {
                    skipped.push(Skipped {
                        path: f.path.clone(),
                        why: why.clone(),
                    });
                    continue;
                }
            };
            out.objects.insert(
                r.body.artifact_sha256.clone(),
                (r.body.artifact_size, r.body.chunk_size),
            );
            if out.current.contains_key(&f.route) {
                continue;
            }
            if let (Some(top), Some((_, key_hex))) = (top, &r.chain) {
                let in_force = top
                    .key(&r.signed.key_id)
                    .is_some_and(|k| hex::encode(k.to_bytes()) == *key_hex);
                if !in_force {
                    tracing::warn!(
                        file = %f.path.display(),
                        key_id = %r.signed.key_id,
                        key_list = top.version,
                        "not serving: its signing key is not in the store's newest key list (retired)"
                    );
                    continue;
                }
            }
            let now = SystemTime::now()
                .duration_since(SystemTime::UNIX_EPOCH)
                .map(|d| d.as_secs())
                .unwrap_or(0);
            if r.body.is_expired(now) && self.expired_reported.insert((f.route.clone(), f.version))
            {
                tracing::warn!(
                    route = %f.route,
                    version = f.version,
                    expired_unix_s = r.body.expires_unix_s,
                    "current manifest has expired: drones fly it as stale; re-sign it (skylane registry resign)"
                );
            }
            out.current
                .insert(f.route.clone(), (f.version, r.signed.clone()));
        }
        // Beside a canary candidate, the version it keeps on the other drones.
        for (route, (_, m)) in &out.current {
            let Some(stable) = m
                .body_unverified()
                .ok()
                .and_then(|b| b.canary.map(|c| c.stable_version))
            else {
                continue;
            };
            let found = files
                .iter()
                .find(|f| f.route == *route && f.version == stable)
                .and_then(|f| self.files.get(&f.path)?.outcome.as_ref().ok());
            match found {
                Some(r) => {
                    out.stable.insert(route.clone(), r.signed.clone());
                }
                None => {
                    tracing::error!(%route, stable, "the candidate's stable version is not readable: only the candidate is served")
                }
            }
        }
        out.skipped = skipped;
        Ok(out)
    }
}

/// Rescans on the blocking pool and updates what is served; returns the routes whose
/// current version changed.
async fn rescan(
    scanner: &Arc<Mutex<Scanner>>,
    state: &Shared,
) -> Result<Vec<(String, SignedManifest)>, ServiceError> {
    let sc = scanner.clone();
    let scan =
        tokio::task::spawn_blocking(move || sc.lock().unwrap_or_else(|p| p.into_inner()).scan())
            .await
            .map_err(|e| ServiceError::Task(e.to_string()))??;
    let mut st = lock(state);
    let changed = scan
        .current
        .iter()
        .filter(|(r, (v, _))| st.current.get(*r).map(|(old, _)| old) != Some(v))
        .map(|(r, (_, m))| (r.clone(), m.clone()))
        .collect();
    st.current = scan.current;
    st.stable = scan.stable;
    st.objects = scan.objects;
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
    let dir = cfg.store.clone();
    let store = tokio::task::spawn_blocking(move || Store::open(dir))
        .await
        .map_err(|e| ServiceError::Task(e.to_string()))??;
    let session = zenoh::open(cfg.zenoh).await.map_err(zerr)?;
    let state: Shared = Arc::default();
    // With a signer, its root: nothing unverified is served beside what the controller signs.
    let root = cfg.public_key.or(cfg.signer.as_ref().map(|s| s.root));
    let scanner = Arc::new(Mutex::new(Scanner::new(store.clone(), root)));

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

    let changed = rescan(&scanner, &state).await?;
    tracing::info!(routes = changed.len(), store = %cfg.store.display(), "registry serving");
    announce(&session, changed).await;

    let manifests = tokio::spawn(answer_manifests(manifest_q, state.clone()));
    let artifacts = tokio::spawn(answer_artifacts(artifact_q, state.clone(), store.clone()));
    let rescanner = tokio::spawn(rescan_every(
        cfg.poll_interval,
        scanner.clone(),
        state.clone(),
        session.clone(),
    ));
    let control = tokio::spawn(answer_control(
        control_q,
        scanner.clone(),
        state.clone(),
        session.clone(),
    ));
    let rollout_q = session
        .declare_queryable(keys::ROLLOUT_ALL)
        .await
        .map_err(zerr)?;
    let rollouts: Arc<Mutex<BTreeMap<String, RolloutState>>> = Arc::default();
    let rollout_answers = tokio::spawn(answer_rollouts(rollout_q, rollouts.clone()));
    let controller = tokio::spawn(run_rollouts(
        session.clone(),
        store.clone(),
        state.clone(),
        scanner,
        rollouts,
        ControllerKeys {
            signer: cfg.signer,
            root,
        },
        cfg.gate,
    ));

    shutdown.await;
    tracing::info!("registry shutting down");
    for t in [
        manifests,
        artifacts,
        rescanner,
        control,
        rollout_answers,
        controller,
    ] {
        t.abort();
    }
    session.close().await.map_err(zerr)?;
    Ok(())
}

/// A queryable with Zenoh's default (FIFO channel) handler.
type Queries = zenoh::query::Queryable<zenoh::handlers::FifoChannelHandler<zenoh::query::Query>>;

/// Answers manifest queries: per route the stable version first, then a candidate beside it.
async fn answer_manifests(manifest_q: Queries, st: Shared) {
    while let Ok(q) = manifest_q.recv_async().await {
        let replies: Vec<(String, String)> = {
            let s = lock(&st);
            s.current
                .iter()
                .flat_map(|(route, (_, m))| {
                    let k = keys::manifest(route);
                    let hit =
                        KeyExpr::try_from(k.clone()).is_ok_and(|ke| q.key_expr().intersects(&ke));
                    // The stable version first, then a candidate beside it.
                    let ms: Vec<&SignedManifest> = if hit {
                        s.stable.get(route).into_iter().chain([m]).collect()
                    } else {
                        Vec::new()
                    };
                    ms.into_iter()
                        .filter_map(|m| Some((k.clone(), m.to_json().ok()?)))
                        .collect::<Vec<_>>()
                })
                .collect()
        };
        for (k, j) in replies {
            if let Err(e) = q.reply(k, j).await {
                tracing::warn!("manifest reply failed: {e}");
            }
        }
    }
}

/// Answers artifact chunk queries (`…/artifact/<sha256>/<index>`) from the store, read on
/// the blocking pool; an object the registry does not serve is no such chunk.
async fn answer_artifacts(artifact_q: Queries, st: Shared, store2: Store) {
    while let Ok(q) = artifact_q.recv_async().await {
        let ke = q.key_expr().as_str().to_string();
        let mut parts = ke.rsplit('/');
        let (idx, sha) = (
            parts.next().and_then(|i| i.parse::<u64>().ok()),
            parts.next().map(str::to_string),
        );
        let chunk_size = sha
            .as_deref()
            .and_then(|s| lock(&st).objects.get(s).map(|o| o.1));
        let result = match (idx, sha, chunk_size) {
            (Some(i), Some(sha), Some(cs)) => {
                let s = store2.clone();
                tokio::task::spawn_blocking(move || s.read_chunk(&sha, i, cs))
                    .await
                    .map_err(|e| e.to_string())
                    .and_then(|r| r.map_err(|e| e.to_string()))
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
}

/// Rescans the store every `period` and announces what changed.
async fn rescan_every(period: Duration, sc: Arc<Mutex<Scanner>>, st: Shared, sess: zenoh::Session) {
    let mut tick = tokio::time::interval(period);
    loop {
        tick.tick().await;
        match rescan(&sc, &st).await {
            Ok(changed) => announce(&sess, changed).await,
            Err(e) => tracing::error!("store rescan failed: {e}"),
        }
    }
}

/// Answers the rescan control (`skylane registry publish`): rescan now, announce what
/// changed, answer with what is current.
async fn answer_control(
    control_q: Queries,
    scanner: Arc<Mutex<Scanner>>,
    st: Shared,
    sess: zenoh::Session,
) {
    while let Ok(q) = control_q.recv_async().await {
        // Rescan now, announce what changed, answer with what is current.
        let json = match rescan(&scanner, &st).await {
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
}

/// Answers rollout state queries from the controller's states.
async fn answer_rollouts(rollout_q: Queries, ro: Arc<Mutex<BTreeMap<String, RolloutState>>>) {
    while let Ok(q) = rollout_q.recv_async().await {
        let replies: Vec<(String, String)> = ro
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .iter()
            .filter_map(|(route, st)| {
                let k = keys::rollout(route);
                let ke = KeyExpr::try_from(k.clone()).ok()?;
                q.key_expr()
                    .intersects(&ke)
                    .then(|| Some((k, serde_json::to_string(st).ok()?)))?
            })
            .collect();
        for (k, j) in replies {
            if let Err(e) = q.reply(k, j).await {
                tracing::warn!("rollout reply failed: {e}");
            }
        }
    }
}

/// Asks every telemetry service (each shard of the fleet) for the flights a [`GateQuery`]
/// names (the query travels as the get's JSON payload) and gives the union of their
/// answers, each flight once ([`union_of_answers`]): the shards share the ended flights'
/// database, but each holds the flights it has not written yet. `None` when none answered
/// (or every answer was something this build does not read, or more rows than
/// [`MAX_GATE_FLIGHTS`] without saying so).
pub async fn query_flights(
    session: &zenoh::Session,
    query: &GateQuery,
    timeout: Duration,
) -> Option<GateFlightsReply> {
    let payload = serde_json::to_vec(query).ok()?;
    let replies = session
        .get(keys::TELEMETRY_ROLLOUT)
        .payload(payload)
        // Every shard's queryable, and every answer kept (all come on one key).
        .target(zenoh::query::QueryTarget::All)
        .consolidation(zenoh::query::ConsolidationMode::None)
        .timeout(timeout)
        .await
        .ok()?;
    let mut answers = Vec::new();
    while let Ok(r) = replies.recv_async().await {
        let Ok(s) = r.into_result() else { continue };
        match serde_json::from_slice::<GateFlightsReply>(&s.payload().to_bytes()) {
            Ok(f)
                if f.format_version == GATE_QUERY_VERSION
                    && f.flights.len() <= MAX_GATE_FLIGHTS =>
            {
                answers.push(f)
            }
            Ok(f) => tracing::warn!(
                format_version = f.format_version,
                flights = f.flights.len(),
                "telemetry's gate answer is of a format this build does not read, or too long"
            ),
            Err(e) => tracing::warn!("telemetry's gate answer does not parse: {e}"),
        }
    }
    union_of_answers(answers)
}

/// The union of several telemetry shards' answers to one [`GateQuery`]: every flight once
/// (a flight two shards report, one from its memory and one from the shared database,
/// counts once: the copy with more samples, whose figures are the newest), oldest end
/// first, at most [`MAX_GATE_FLIGHTS`] (truncated when any answer was, or the union is
/// longer). `None` when there is no answer.
pub fn union_of_answers(answers: Vec<GateFlightsReply>) -> Option<GateFlightsReply> {
    use std::collections::btree_map::Entry;
    let format_version = answers.first()?.format_version;
    let generated_unix_s = answers
        .iter()
        .map(|r| r.generated_unix_s)
        .max()
        .unwrap_or(0);
    let mut truncated = answers.iter().any(|r| r.truncated);
    let mut by_key: BTreeMap<(String, String), skylane_core::rollout::GateFlight> = BTreeMap::new();
    for f in answers.into_iter().flat_map(|r| r.flights) {
        match by_key.entry((f.drone_id.clone(), f.flight_id.clone())) {
            Entry::Vacant(v) => {
                v.insert(f);
            }
            Entry::Occupied(mut o) => {
                if f.samples > o.get().samples {
                    o.insert(f);
                }
            }
        }
    }
    let mut flights: Vec<_> = by_key.into_values().collect();
    flights.sort_by(|a, b| {
        (a.ended_unix_s, &a.drone_id, &a.flight_id).cmp(&(
            b.ended_unix_s,
            &b.drone_id,
            &b.flight_id,
        ))
    });
    truncated |= flights.len() > MAX_GATE_FLIGHTS;
    flights.truncate(MAX_GATE_FLIGHTS);
    Some(GateFlightsReply {
        format_version,
        generated_unix_s,
        flights,
        truncated,
    })
}

/// What the rollout controller signs with and verifies against.
struct ControllerKeys {
    /// The online signing key (without it the controller decides nothing).
    signer: Option<Signer>,
    /// The fleet's root key (without it no rollout state is announced).
    root: Option<VerifyingKey>,
}

/// The rollout controller: every [`rollout::ROLLOUT_POLL`], carries out recorded decisions,
/// gates each pending candidate on telemetry's live figures (with a signer), and puts each
/// route's rollout state on `keys::rollout(route)` when it changed.
async fn run_rollouts(
    session: zenoh::Session,
    store: Store,
    state: Shared,
    scanner: Arc<Mutex<Scanner>>,
    rollouts: Arc<Mutex<BTreeMap<String, RolloutState>>>,
    keys: ControllerKeys,
    gate: Gate,
) {
    let ControllerKeys { signer, root } = keys;
    let mut tick = tokio::time::interval(rollout::ROLLOUT_POLL);
    let mut waiting: BTreeMap<String, String> = BTreeMap::new();
    // One verifier for the service's life: each refused record is logged and counted once.
    let verifier = signer.as_ref().map(Verifier::of);
    let state_verifier = verifier
        .clone()
        .or_else(|| root.map(|r| Verifier::new(r, None)));
    loop {
        tick.tick().await;
        let (routes, pending): (Vec<String>, Vec<String>) = {
            let s = lock(&state);
            let routes = s.current.keys().cloned().collect();
            let pending = s
                .current
                .iter()
                .filter(|(_, (_, m))| m.body_unverified().is_ok_and(|b| b.canary.is_some()))
                .map(|(r, _)| r.clone())
                .collect();
            (routes, pending)
        };
        let mut decided = Vec::new();
        if let (Some(signer), Some(v), false) = (&signer, &verifier, pending.is_empty()) {
            let (st, sg, vf, p) = (store.clone(), signer.clone(), v.clone(), pending.clone());
            let carried =
                tokio::task::spawn_blocking(move || rollout::pending_work(&st, &sg, &vf, &p))
                    .await
                    .unwrap_or_default();
            decided.extend(carried);
            if decided.is_empty() {
                for route in &pending {
                    let (st, vf, r) = (store.clone(), v.clone(), route.clone());
                    let cand =
                        tokio::task::spawn_blocking(move || rollout::gate_candidate(&st, &vf, &r))
                            .await;
                    let cand = match cand {
                        Ok(Ok(Some(c))) => c,
                        Ok(Ok(None)) => continue,
                        Ok(Err(e)) => {
                            tracing::error!(%route, "rollout gate: {e}");
                            waiting.insert(
                                route.clone(),
                                format!("no verified candidate to judge: {e}"),
                            );
                            continue;
                        }
                        Err(e) => {
                            tracing::error!(%route, "rollout task: {e}");
                            continue;
                        }
                    };
                    let Some(flights) =
                        query_flights(&session, &cand.query(), crate::defaults::QUERY_TIMEOUT)
                            .await
                    else {
                        waiting.insert(
                            route.clone(),
                            "the telemetry service does not answer".into(),
                        );
                        continue;
                    };
                    let (st, sg, vf, r) = (store.clone(), signer.clone(), v.clone(), route.clone());
                    let mut w = waiting.get(route).cloned().unwrap_or_default();
                    let res = tokio::task::spawn_blocking(move || {
                        let d = rollout::tick(&st, &sg, &vf, &gate, &r, &flights, &mut w);
                        (d, w)
                    })
                    .await;
                    match res {
                        Ok((Ok(Some(d)), _)) => {
                            waiting.remove(route);
                            decided.push(d);
                        }
                        Ok((Ok(None), w)) => {
                            waiting.insert(route.clone(), w);
                        }
                        Ok((Err(e), _)) => tracing::error!(%route, "rollout gate failed: {e}"),
                        Err(e) => tracing::error!(%route, "rollout task: {e}"),
                    }
                }
            }
        }
        for d in &decided {
            tracing::info!(
                candidate = d.candidate_version,
                decision = %d.decision,
                version = ?d.applied_version,
                reason = %d.reason,
                "rollout decision"
            );
        }
        if !decided.is_empty() {
            match rescan(&scanner, &state).await {
                Ok(changed) => announce(&session, changed).await,
                Err(e) => tracing::error!("store rescan failed: {e}"),
            }
        }
        // Each route's state, put when it changed.
        let (st, rs, w) = (store.clone(), routes.clone(), waiting.clone());
        // Without a root key nothing can be verified: no state is announced.
        let Some(vf) = state_verifier.clone() else {
            continue;
        };
        let states = tokio::task::spawn_blocking(move || {
            rs.iter()
                .filter_map(|r| {
                    rollout::state(&st, r, w.get(r).map_or("", String::as_str), &vf)
                        .map_err(|e| tracing::error!(route = %r, "rollout state: {e}"))
                        .ok()
                })
                .collect::<Vec<_>>()
        })
        .await
        .unwrap_or_default();
        for s in states {
            let changed = {
                let mut m = rollouts.lock().unwrap_or_else(|p| p.into_inner());
                let changed = m.get(&s.route) != Some(&s);
                m.insert(s.route.clone(), s.clone());
                changed
            };
            if changed {
                if let Ok(json) = serde_json::to_string(&s) {
                    if let Err(e) = session.put(keys::rollout(&s.route), json).await {
                        tracing::warn!(route = %s.route, "rollout state put failed: {e}");
                    }
                }
            }
        }
    }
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_union_of_shard_gate_answers_counts_each_flight_once_oldest_first() {
        let f = |d: &str, id: &str, samples: u64, end: u64| skylane_core::rollout::GateFlight {
            drone_id: d.into(),
            flight_id: id.into(),
            route: "r".into(),
            version: 2,
            sha256: "ab".into(),
            outcome: "completed".into(),
            drone_outcome: None,
            mwmd_m: Some(0.1),
            mctd_m: Some(0.2),
            max_cross_track_m: Some(0.3),
            samples,
            ended_unix_s: end,
        };
        let reply = |flights| GateFlightsReply {
            format_version: GATE_QUERY_VERSION,
            generated_unix_s: 5,
            flights,
            truncated: false,
        };
        assert_eq!(union_of_answers(Vec::new()), None);
        // East answers its drone's flight from memory (more samples than the database's
        // copy west read), and both answer the shared database's flight.
        let east = reply(vec![f("e1", "a", 12, 20), f("w1", "b", 10, 10)]);
        let west = reply(vec![
            f("e1", "a", 10, 20),
            f("w1", "b", 10, 10),
            f("w1", "c", 8, 30),
        ]);
        let u = union_of_answers(vec![east, west]).expect("union");
        let got: Vec<(&str, &str, u64)> = u
            .flights
            .iter()
            .map(|x| (x.drone_id.as_str(), x.flight_id.as_str(), x.samples))
            .collect();
        assert_eq!(got, [("w1", "b", 10), ("e1", "a", 12), ("w1", "c", 8)]);
        assert!(!u.truncated);
        let mut cut = reply(Vec::new());
        cut.truncated = true;
        assert!(union_of_answers(vec![cut]).expect("one").truncated);
    }
    use crate::manifest::tests::signer;
    use crate::store::tests::write_model_dir;
    use ed25519_dalek::SigningKey;

    const DAY: Duration = Duration::from_secs(24 * 3600);

    #[test]
    fn rescans_read_only_what_changed_and_skip_what_is_corrupt() {
        let tmp = tempfile::tempdir().expect("tmp");
        let store = Store::open(tmp.path().join("store")).expect("open");
        let root = SigningKey::from_bytes(&[30u8; 32]);
        let k1 = signer(&root, 31, 1, u64::MAX);
        let m = tmp.path().join("m");
        write_model_dir(&m, "r1", &"aa".repeat(32), &[1u8; 100]);
        store.publish("r1", &m, &k1, 64, DAY).expect("v1");
        store.publish("r1", &m, &k1, 64, DAY).expect("v2");
        let mut sc = Scanner::new(store.clone(), Some(root.verifying_key()));
        let s = sc.scan().expect("scan");
        assert_eq!((s.files_read, s.current["r1"].0), (2, 2));
        // Nothing changed: nothing read.
        assert_eq!(sc.scan().expect("scan").files_read, 0);
        // A corrupt manifest with the highest version: skipped and named, v2 still served.
        let bad = store.root().join("manifests/r1/00000000000000000003.json");
        std::fs::write(&bad, b"{ not a manifest").expect("w");
        let s = sc.scan().expect("scan");
        assert_eq!((s.files_read, s.current["r1"].0), (1, 2));
        assert_eq!(s.skipped.len(), 1);
        assert_eq!(s.skipped[0].path, bad);
        // Still reported at the next scan, without reading it again.
        let s = sc.scan().expect("scan");
        assert_eq!((s.files_read, s.skipped.len()), (0, 1));
        // Repaired in place (another size): read again and served.
        std::fs::remove_file(&bad).expect("rm");
        let rs = store.resign("r1", &k1, DAY).expect("v3");
        assert_eq!(rs.version, 3);
        let s = sc.scan().expect("scan");
        assert_eq!((s.files_read, s.current["r1"].0), (1, 3));
        assert!(s.skipped.is_empty());
        // Signed by a stranger's root: not served, the rest is.
        let other = signer(&SigningKey::from_bytes(&[32u8; 32]), 33, 1, u64::MAX);
        store.publish("r1", &m, &other, 64, DAY).expect("v4");
        let s = sc.scan().expect("scan");
        assert_eq!(s.current["r1"].0, 3);
        assert!(s.skipped[0].why.contains("root"), "{:?}", s.skipped);
        // A rotation in the store: the retired key's later manifest is not served.
        let k2 = signer(&root, 34, 2, u64::MAX);
        store.resign("r1", &k2, DAY).expect("v5");
        store.publish("r1", &m, &k1, 64, DAY).expect("v6");
        let s = sc.scan().expect("scan");
        assert_eq!(s.current["r1"].0, 5);
        // Without a root key everything readable is served.
        let mut open = Scanner::new(store, None);
        assert_eq!(open.scan().expect("scan").current["r1"].0, 6);
    }
}
