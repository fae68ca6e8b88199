//! Canary rollouts on the registry's side: candidates, decisions and the controller that
//! takes them.
//!
//! ```text
//! skylane registry publish --canary N|P%  ─▶ Store::publish_canary: version C, signed
//!                                            with the drones chosen ([`choose_drones`])
//! registry service, every ROLLOUT_POLL:
//!   telemetry's live figures (keys::TELEMETRY_ROLLOUT) ─▶ Gate::evaluate(candidate C,
//!   stable S) ─▶ Decide: the signed decision record STORE/rollouts/<route>/<C:020>.json
//!   (claimed once: a second decider finds it taken) ─▶ [`apply`]: version C+1, the
//!   stable artifact (rolled back) or the candidate's (promoted), for every drone
//! ```
//!
//! Everything is on disk and written in that order, so a restart in between loses
//! nothing: a decision recorded but not yet carried out is carried out by the next tick
//! ([`pending_work`]). A drone flying C when C+1 arrives swaps models between two frames.
//!
//! Nothing is acted on unverified ([`crate::verify`]): the candidate is the route's highest
//! manifest that verifies, its stable version must verify, and a decision record must
//! verify and name exactly that candidate, its artifact and its stable version. A record
//! that does not is refused (logged, counted); a decision record that does not verify is
//! moved aside (`<name>.refused-<unix s>`) so that it cannot block the genuine decision.
//!
//! The gate's figures come from the telemetry service's per-flight rows
//! (`GateQuery` → `GateFlightsReply`), counted by [`Gate::figures`]: only the candidate's
//! canary drones, at most [`Gate::per_drone_cap`] completed flights each.

use crate::error::{IoError, StoreError};
use crate::fsutil::{create_atomic, sync_dir};
use crate::keylist::SignedKeyList;
use crate::manifest::{ManifestBody, SIGNED_MANIFEST_VERSION};
use crate::now_unix_s;
use crate::signing::Signer;
use crate::store::Store;
use crate::verify::Verifier;
use ed25519_dalek::{Signature, Signer as _, VerifyingKey};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use skylane_core::rollout::{
    DecisionKind, DecisionState, Gate, GateCandidate, GateFlightsReply, RolloutState, Verdict,
    ROLLOUT_VERSION,
};
use std::path::PathBuf;
use std::time::Duration;

/// Format version of [`SignedDecision`].
pub const DECISION_VERSION: u32 = 1;
/// Domain-separation prefix of every decision signature.
pub const DECISION_CONTEXT: &[u8] = b"skylane signed rollout decision v1\n";

/// Errors of rollouts.
#[derive(Debug, thiserror::Error)]
pub enum RolloutError {
    /// The store failed.
    #[error(transparent)]
    Store(#[from] StoreError),
    /// `--canary` did not parse.
    #[error("--canary {0:?}: expected a number of drones (e.g. 1) or a percentage in (0, 100] (e.g. 25%)")]
    BadSpec(String),
    /// A percentage outside (0, 100].
    #[error("--canary {0}%: the percentage must be in (0, 100]")]
    BadPercent(f64),
    /// More canary drones asked for than the route has.
    #[error("--canary {asked}: route {route:?} has only {have} drone(s) in the fleet file")]
    TooMany {
        /// The route.
        route: String,
        /// Drones asked for.
        asked: usize,
        /// Drones the route has.
        have: usize,
    },
    /// No drone of the fleet file flies the route.
    #[error("no drone of the fleet file flies route {0:?}: a canary needs one")]
    NoDrones(String),
    /// A decision about a version that is not the route's pending candidate.
    #[error("version {version} of route {route:?} is not its pending candidate ({})", match .candidate { Some(c) => format!("the candidate is version {c}"), None => "the route has no candidate pending".to_string() })]
    NotCandidate {
        /// The route.
        route: String,
        /// The version named.
        version: u64,
        /// The candidate pending, if any.
        candidate: Option<u64>,
    },
    /// The candidate was decided already.
    #[error("candidate version {version} of route {route:?} was decided already: {decision}")]
    AlreadyDecided {
        /// The route.
        route: String,
        /// The candidate.
        version: u64,
        /// What was decided.
        decision: DecisionKind,
    },
    /// A decision record does not read or verify.
    #[error("{path}: {why}")]
    BadRecord {
        /// The file.
        path: PathBuf,
        /// Why.
        why: String,
    },
}

/// How many drones a canary goes to: `N` or `P%`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum CanarySpec {
    /// This many drones.
    Count(usize),
    /// This percentage of the route's drones (rounded up, at least one).
    Percent(f64),
}

impl std::str::FromStr for CanarySpec {
    type Err = RolloutError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let t = s.trim();
        if let Some(p) = t.strip_suffix('%') {
            let v: f64 = p
                .trim()
                .parse()
                .map_err(|_| RolloutError::BadSpec(s.into()))?;
            if !(v > 0.0 && v <= 100.0) {
                return Err(RolloutError::BadPercent(v));
            }
            return Ok(CanarySpec::Percent(v));
        }
        match t.parse::<usize>() {
            Ok(0) | Err(_) => Err(RolloutError::BadSpec(s.into())),
            Ok(n) => Ok(CanarySpec::Count(n)),
        }
    }
}

/// The drones of `route_drones` a canary of model `sha256` (its weights' sha256) goes to:
/// `spec` of them, ordered by sha256(model sha256 ‖ drone id) — spread over the fleet, the
/// same for the same candidate, different for the next.
pub fn choose_drones(
    route: &str,
    route_drones: &[String],
    spec: CanarySpec,
    sha256: &str,
) -> Result<Vec<String>, RolloutError> {
    if route_drones.is_empty() {
        return Err(RolloutError::NoDrones(route.into()));
    }
    let n = match spec {
        CanarySpec::Count(n) => n,
        CanarySpec::Percent(p) => ((route_drones.len() as f64 * p / 100.0).ceil() as usize).max(1),
    };
    if n > route_drones.len() {
        return Err(RolloutError::TooMany {
            route: route.into(),
            asked: n,
            have: route_drones.len(),
        });
    }
    let mut ranked: Vec<(String, &String)> = route_drones
        .iter()
        .map(|d| {
            let h = Sha256::digest(format!("{sha256}\n{d}").as_bytes());
            (hex::encode(h), d)
        })
        .collect();
    ranked.sort();
    let mut out: Vec<String> = ranked.into_iter().take(n).map(|(_, d)| d.clone()).collect();
    out.sort();
    Ok(out)
}

/// The canary of the model in `model_dir` on `route` of fleet `f`: the route's drones (in
/// fleet.toml's order) and those of them `spec` chooses ([`choose_drones`], on the model's
/// weights' sha256). What `skylane registry publish --canary` and the demo's rollout publish.
pub fn choose_fleet_drones(
    f: &crate::fleet::FleetConfig,
    route: &str,
    model_dir: &std::path::Path,
    spec: CanarySpec,
) -> Result<(Vec<String>, Vec<String>), RolloutError> {
    let drones: Vec<String> = f
        .drones
        .iter()
        .filter(|d| d.route == route)
        .map(|d| d.id.clone())
        .collect();
    let model = crate::store::read_model_dir(model_dir)?;
    let chosen = choose_drones(route, &drones, spec, &model.weights_sha256)?;
    Ok((drones, chosen))
}

/// A decision with its ed25519 signature, as stored.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SignedDecision {
    /// Always [`DECISION_VERSION`].
    pub format_version: u32,
    /// Key id of the signer.
    pub key_id: String,
    /// The decision ([`DecisionState`] JSON, `applied_version` empty), as signed.
    pub body: String,
    /// ed25519 signature over `DECISION_CONTEXT || body`, hex.
    pub signature: String,
    /// The root-signed key list that authorises the signer.
    pub key_list: SignedKeyList,
}

impl SignedDecision {
    /// Signs a decision.
    pub fn sign(d: &DecisionState, signer: &Signer) -> Result<Self, String> {
        let body = serde_json::to_string(d).map_err(|e| e.to_string())?;
        let mut m = DECISION_CONTEXT.to_vec();
        m.extend_from_slice(body.as_bytes());
        Ok(Self {
            format_version: DECISION_VERSION,
            key_id: signer.key_id.clone(),
            body,
            signature: hex::encode(signer.key.sign(&m).to_bytes()),
            key_list: signer.key_list.clone(),
        })
    }

    /// The decision without checking the signature.
    pub fn decision_unverified(&self) -> Result<DecisionState, String> {
        skylane_core::wire::check_version(
            "rollout decision",
            self.format_version,
            DECISION_VERSION,
        )
        .map_err(|e| e.to_string())?;
        serde_json::from_str(&self.body).map_err(|e| format!("decision body: {e}"))
    }

    /// Verifies the chain root → key list → signature; returns the decision.
    pub fn verify(&self, root: &VerifyingKey) -> Result<DecisionState, String> {
        self.verify_with(&Verifier::new(*root, None))
    }

    /// Verifies it with `v` (the key list in force must hold its signer); returns the
    /// decision.
    pub fn verify_with(&self, v: &Verifier) -> Result<DecisionState, String> {
        let (key, _) = v.key(&self.key_list, &self.key_id)?;
        let sig: [u8; 64] = hex::decode(&self.signature)
            .ok()
            .and_then(|b| b.try_into().ok())
            .ok_or("signature is not 64 hex bytes")?;
        let mut m = DECISION_CONTEXT.to_vec();
        m.extend_from_slice(self.body.as_bytes());
        key.verify_strict(&m, &Signature::from_bytes(&sig))
            .map_err(|_| "bad signature".to_string())?;
        self.decision_unverified()
    }
}

fn record_path(store: &Store, route: &str, candidate: u64) -> PathBuf {
    store
        .root()
        .join("rollouts")
        .join(route)
        .join(format!("{candidate:020}.json"))
}

/// Reads the decision record of `candidate`, if there is one.
pub fn read_decision(
    store: &Store,
    route: &str,
    candidate: u64,
) -> Result<Option<SignedDecision>, RolloutError> {
    let path = record_path(store, route, candidate);
    match std::fs::read(&path) {
        Ok(b) => serde_json::from_slice(&b)
            .map(Some)
            .map_err(|e| RolloutError::BadRecord {
                path,
                why: e.to_string(),
            }),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
        Err(e) => Err(StoreError::from(IoError::new("read", &path, e)).into()),
    }
}

/// Every decision record of `route` that verifies, oldest first; the others are skipped
/// (refused: logged and counted).
pub fn decisions(store: &Store, route: &str, v: &Verifier) -> Vec<DecisionState> {
    let dir = store.root().join("rollouts").join(route);
    let Ok(rd) = std::fs::read_dir(&dir) else {
        return Vec::new();
    };
    let mut names: Vec<String> = rd
        .flatten()
        .filter_map(|e| e.file_name().to_str().map(str::to_string))
        .filter(|n| n.len() == 25 && n.ends_with(".json"))
        .collect();
    names.sort();
    let mut out = Vec::new();
    for n in names {
        let Ok(c) = n[..20].parse::<u64>() else {
            continue;
        };
        match read_decision(store, route, c)
            .map_err(|e| e.to_string())
            .and_then(|d| d.ok_or_else(|| "gone".to_string()))
            .and_then(|d| d.verify_with(v))
        {
            Ok(d) if d.candidate_version == c => out.push(d),
            Ok(d) => v.refuse(
                "rollout decision",
                &dir.join(&n),
                &file_digest(&dir.join(&n)),
                &format!(
                    "it decides version {}, its file name says {c}",
                    d.candidate_version
                ),
            ),
            Err(e) => v.refuse(
                "rollout decision",
                &dir.join(&n),
                &file_digest(&dir.join(&n)),
                &e,
            ),
        }
    }
    out
}

/// sha256 of a file's bytes (empty when unreadable): what a refusal is remembered by.
pub(crate) fn file_digest(path: &std::path::Path) -> String {
    std::fs::read(path)
        .map(|b| hex::encode(Sha256::digest(&b)))
        .unwrap_or_default()
}

/// The pending candidate of `route` as the gate judges it (its stable version verified),
/// if there is one: what the controller asks the telemetry service about.
pub fn gate_candidate(
    store: &Store,
    v: &Verifier,
    route: &str,
) -> Result<Option<GateCandidate>, RolloutError> {
    let Some(cand) = store.pending_verified(v, route)? else {
        return Ok(None);
    };
    let Some(canary) = cand.canary.clone() else {
        return Ok(None);
    };
    let stable = store.verified(v, route, canary.stable_version)?;
    Ok(Some(GateCandidate {
        route: route.into(),
        version: cand.version,
        sha256: cand.artifact_sha256.clone(),
        canary_drones: canary.drones,
        published_unix_s: cand.published_unix_s,
        stable_version: stable.version,
        stable_sha256: stable.artifact_sha256,
    }))
}

/// Checks that a verified decision is about exactly `cand`: its version, its artifact and
/// its stable version.
fn matches_candidate(d: &DecisionState, cand: &ManifestBody) -> Result<(), String> {
    let stable = cand.canary.as_ref().map_or(0, |c| c.stable_version);
    if d.candidate_version != cand.version
        || d.candidate_sha256 != cand.artifact_sha256
        || d.stable_version != stable
    {
        return Err(format!(
            "it decides version {} (artifact {}, stable {}), not the pending candidate {} (artifact {}, stable {stable})",
            d.candidate_version, d.candidate_sha256, d.stable_version, cand.version, cand.artifact_sha256
        ));
    }
    Ok(())
}

/// Moves a refused decision record aside (`<name>.refused-<unix s>`), so that it blocks
/// no genuine decision; logs when it cannot.
fn quarantine(path: &std::path::Path) {
    let to = path.with_file_name(format!(
        "{}.refused-{}",
        path.file_name()
            .and_then(|n| n.to_str())
            .unwrap_or("record"),
        now_unix_s()
    ));
    if let Err(e) = std::fs::rename(path, &to) {
        tracing::error!(file = %path.display(), "cannot move a refused decision record aside: {e}");
    } else {
        tracing::warn!(file = %path.display(), to = %to.display(), "refused decision record moved aside");
    }
}

/// The decision record of the pending candidate `cand`, verified: `Ok(None)` when there
/// is none, or when there was one that does not verify or is not about `cand` (refused,
/// counted and moved aside).
fn verified_record(
    store: &Store,
    v: &Verifier,
    route: &str,
    cand: &ManifestBody,
) -> Result<Option<DecisionState>, RolloutError> {
    let path = record_path(store, route, cand.version);
    let rec = match read_decision(store, route, cand.version) {
        Ok(Some(r)) => r,
        Ok(None) => return Ok(None),
        Err(RolloutError::BadRecord { why, .. }) => {
            v.refuse("rollout decision", &path, &file_digest(&path), &why);
            quarantine(&path);
            return Ok(None);
        }
        Err(e) => return Err(e),
    };
    match rec
        .verify_with(v)
        .and_then(|d| matches_candidate(&d, cand).map(|()| d))
    {
        Ok(d) => Ok(Some(d)),
        Err(why) => {
            v.refuse("rollout decision", &path, &file_digest(&path), &why);
            quarantine(&path);
            Ok(None)
        }
    }
}

/// Records a decision about the pending candidate (once: a second record of the same
/// candidate is refused with [`RolloutError::AlreadyDecided`]), then carries it out.
/// Returns the decision with the version that carries it out.
pub fn decide(
    store: &Store,
    signer: &Signer,
    v: &Verifier,
    decision: DecisionState,
    route: &str,
) -> Result<DecisionState, RolloutError> {
    let pending = store.pending_verified(v, route)?;
    let pending_version = pending.as_ref().map(|c| c.version);
    let Some(cand) = pending.filter(|c| c.version == decision.candidate_version) else {
        if let Some(d) = read_decision(store, route, decision.candidate_version)? {
            if let Ok(d) = d.verify_with(v) {
                return Err(RolloutError::AlreadyDecided {
                    route: route.into(),
                    version: decision.candidate_version,
                    decision: d.decision,
                });
            }
        }
        return Err(RolloutError::NotCandidate {
            route: route.into(),
            version: decision.candidate_version,
            candidate: pending_version,
        });
    };
    matches_candidate(&decision, &cand).map_err(|why| RolloutError::BadRecord {
        path: record_path(store, route, cand.version),
        why,
    })?;
    let path = record_path(store, route, cand.version);
    let dir = path.parent().map(PathBuf::from).unwrap_or_default();
    std::fs::create_dir_all(&dir)
        .map_err(|e| StoreError::from(IoError::new("create dir", &dir, e)))?;
    let signed =
        SignedDecision::sign(&decision, signer).map_err(|why| RolloutError::BadRecord {
            path: path.clone(),
            why,
        })?;
    let json = serde_json::to_vec_pretty(&signed).map_err(|e| RolloutError::BadRecord {
        path: path.clone(),
        why: e.to_string(),
    })?;
    // A record there that does not verify is moved aside: one more try.
    for _ in 0..2 {
        match create_atomic(&path, &json) {
            Ok(()) => {
                sync_dir(&dir).map_err(StoreError::from)?;
                let applied = apply(store, signer, v, &cand, &decision)?;
                return Ok(DecisionState {
                    applied_version: Some(applied.version),
                    ..decision
                });
            }
            Err(e) if e.source.kind() == std::io::ErrorKind::AlreadyExists => {
                if let Some(had) = verified_record(store, v, route, &cand)? {
                    return Err(RolloutError::AlreadyDecided {
                        route: route.into(),
                        version: cand.version,
                        decision: had.decision,
                    });
                }
            }
            Err(e) => return Err(StoreError::from(e).into()),
        }
    }
    Err(RolloutError::BadRecord {
        path,
        why: "a record keeps appearing there that does not verify".into(),
    })
}

/// Carries out a recorded decision about candidate `cand` (verified): the next version of
/// the route, for every drone, with the stable artifact (rolled back, its manifest
/// verified) or the candidate's (promoted).
fn apply(
    store: &Store,
    signer: &Signer,
    v: &Verifier,
    cand: &ManifestBody,
    d: &DecisionState,
) -> Result<ManifestBody, RolloutError> {
    let base = match d.decision {
        DecisionKind::Promoted => ManifestBody {
            promoted_from: Some(cand.version),
            rollback_of: None,
            ..cand.clone()
        },
        DecisionKind::RolledBack => {
            let stable = store.verified(v, &cand.route, d.stable_version)?;
            if !store.verify_object(&stable.artifact_sha256)? {
                return Err(StoreError::CorruptObject(stable.artifact_sha256).into());
            }
            ManifestBody {
                rollback_of: Some(d.stable_version),
                promoted_from: None,
                ..stable
            }
        }
    };
    if !store.verify_object(&base.artifact_sha256)? {
        return Err(StoreError::CorruptObject(base.artifact_sha256).into());
    }
    let body = store.write_next(
        &cand.route,
        signer,
        crate::defaults::MANIFEST_EXPIRY,
        |version, published, expires| ManifestBody {
            format_version: SIGNED_MANIFEST_VERSION,
            version,
            published_unix_s: published,
            expires_unix_s: expires,
            canary: None,
            ..base.clone()
        },
    )?;
    tracing::info!(route = %cand.route, candidate = cand.version, decision = %d.decision, version = body.version, "rollout decision carried out");
    Ok(body)
}

/// Decisions recorded but not carried out yet (a restart between the two steps): carries
/// out the ones that verify and name the pending candidate exactly; the others are refused
/// (logged, counted, moved aside). Returns what it carried out.
pub fn pending_work(
    store: &Store,
    signer: &Signer,
    v: &Verifier,
    routes: &[String],
) -> Vec<DecisionState> {
    let mut out = Vec::new();
    for r in routes {
        let Ok(Some(cand)) = store.pending_verified(v, r) else {
            continue;
        };
        let d = match verified_record(store, v, r, &cand) {
            Ok(Some(d)) => d,
            Ok(None) => continue,
            Err(e) => {
                tracing::error!(route = %r, "reading the decision record failed: {e}");
                continue;
            }
        };
        match apply(store, signer, v, &cand, &d) {
            Ok(b) => out.push(DecisionState {
                applied_version: Some(b.version),
                ..d
            }),
            Err(e) => tracing::error!(route = %r, "carrying out a recorded decision failed: {e}"),
        }
    }
    out
}

/// One look of the controller at `route`'s pending candidate with the telemetry service's
/// per-flight `reply` to [`GateCandidate::query`]: `Ok(Some(decision))` once the gate
/// decided (recorded and carried out, with the figures and counts it used), `Ok(None)`
/// with the gate's wait reason stored in `waiting` while it waits.
pub fn tick(
    store: &Store,
    signer: &Signer,
    v: &Verifier,
    gate: &Gate,
    route: &str,
    reply: &GateFlightsReply,
    waiting: &mut String,
) -> Result<Option<DecisionState>, RolloutError> {
    let Some(cand) = gate_candidate(store, v, route)? else {
        return Ok(None);
    };
    if reply.truncated {
        *waiting = format!(
            "the telemetry service's answer was cut at {} flights: deciding nothing on it",
            reply.flights.len()
        );
        return Ok(None);
    }
    let figs = gate.figures(&cand, &reply.flights);
    match gate.evaluate(&figs) {
        Verdict::Wait(why) => {
            *waiting = why;
            Ok(None)
        }
        Verdict::Decide(kind, reason) => {
            let d = DecisionState {
                candidate_version: cand.version,
                candidate_sha256: cand.sha256.clone(),
                stable_version: cand.stable_version,
                decision: kind,
                reason,
                by: "gate".into(),
                candidate: Some(figs.candidate),
                stable: Some(figs.stable),
                count: Some(figs.count),
                gate: *gate,
                decided_unix_s: now_unix_s(),
                applied_version: None,
            };
            match decide(store, signer, v, d, route) {
                Ok(d) => Ok(Some(d)),
                // An operator (or another controller) decided first: nothing to do.
                Err(RolloutError::AlreadyDecided { .. })
                | Err(RolloutError::NotCandidate { .. }) => Ok(None),
                Err(e) => Err(e),
            }
        }
    }
}

/// An operator's decision (`skylane rollout promote|rollback`) about `version`, which must
/// be the route's pending candidate (verified).
pub fn decide_by_operator(
    store: &Store,
    signer: &Signer,
    route: &str,
    version: u64,
    kind: DecisionKind,
    reason: &str,
) -> Result<DecisionState, RolloutError> {
    let v = Verifier::of(signer);
    let pending = store.pending_verified(&v, route)?;
    let pending_version = pending.as_ref().map(|c| c.version);
    let Some(cand) = pending.filter(|c| c.version == version) else {
        return Err(RolloutError::NotCandidate {
            route: route.into(),
            version,
            candidate: pending_version,
        });
    };
    let stable_version = cand.canary.as_ref().map_or(0, |c| c.stable_version);
    let d = DecisionState {
        candidate_version: cand.version,
        candidate_sha256: cand.artifact_sha256.clone(),
        stable_version,
        decision: kind,
        reason: if reason.is_empty() {
            "by the operator".into()
        } else {
            reason.into()
        },
        by: "operator".into(),
        candidate: None,
        stable: None,
        count: None,
        gate: Gate::default(),
        decided_unix_s: now_unix_s(),
        applied_version: None,
    };
    decide(store, signer, &v, d, route)
}

/// The rollout state of `route` from the store (verified records only): its stable
/// version, the candidate pending and every decision (with the version that carried it
/// out).
pub fn state(
    store: &Store,
    route: &str,
    waiting: &str,
    v: &Verifier,
) -> Result<RolloutState, RolloutError> {
    let highest = store.highest_verified(v, route)?;
    let (stable_version, candidate) = match &highest {
        Some(b) => match &b.canary {
            Some(c) => (
                Some(c.stable_version),
                Some(skylane_core::rollout::CandidateState {
                    version: b.version,
                    sha256: b.artifact_sha256.clone(),
                    drones: c.drones.clone(),
                    stable_version: c.stable_version,
                    published_unix_s: b.published_unix_s,
                    waiting_for: waiting.to_string(),
                }),
            ),
            None => (Some(b.version), None),
        },
        None => (None, None),
    };
    let versions = store.versions(route)?;
    let decisions = decisions(store, route, v)
        .into_iter()
        .map(|d| {
            let applied = versions.iter().copied().find(|x| *x > d.candidate_version);
            DecisionState {
                applied_version: applied,
                ..d
            }
        })
        .collect();
    Ok(RolloutState {
        format_version: ROLLOUT_VERSION,
        route: route.into(),
        stable_version,
        candidate,
        decisions,
        refused_records: v.refused_total(),
    })
}

/// How often the registry service's controller looks at pending candidates.
pub const ROLLOUT_POLL: Duration = Duration::from_millis(500);

#[cfg(test)]
mod tests {
    use super::*;
    use crate::manifest::tests::signer;
    use crate::store::tests::write_model_dir;
    use ed25519_dalek::SigningKey;
    use skylane_core::rollout::GateFlight;

    const DAY: Duration = Duration::from_secs(24 * 3600);

    #[test]
    fn canary_specs_parse_and_bad_ones_are_refused() {
        assert_eq!("2".parse::<CanarySpec>().ok(), Some(CanarySpec::Count(2)));
        assert_eq!(
            "25%".parse::<CanarySpec>().ok(),
            Some(CanarySpec::Percent(25.0))
        );
        for bad in ["0", "-1", "x", "", "0%", "100.5%", "-5%", "nan%"] {
            let e = bad.parse::<CanarySpec>().expect_err(bad);
            assert!(e.to_string().contains("--canary"), "{bad}: {e}");
        }
        let drones: Vec<String> = (1..=4).map(|i| format!("drone-{i}")).collect();
        let sha = "ab".repeat(32);
        assert_eq!(
            choose_drones("r", &drones, CanarySpec::Percent(25.0), &sha)
                .expect("25%")
                .len(),
            1
        );
        assert_eq!(
            choose_drones("r", &drones, CanarySpec::Percent(30.0), &sha)
                .expect("30%")
                .len(),
            2
        );
        assert_eq!(
            choose_drones("r", &drones, CanarySpec::Percent(100.0), &sha).expect("100%"),
            drones
        );
        let e = choose_drones("r", &drones, CanarySpec::Count(5), &sha).expect_err("5 of 4");
        assert!(e.to_string().contains("only 4"), "{e}");
        assert!(choose_drones("r", &[], CanarySpec::Count(1), &sha).is_err());
        // The same candidate always gets the same drones.
        assert_eq!(
            choose_drones("r", &drones, CanarySpec::Count(2), &sha).expect("a"),
            choose_drones("r", &drones, CanarySpec::Count(2), &sha).expect("b")
        );
    }

    /// `n` ended flights of `sha` by `drone` on `route` with `outcome`, ending after now.
    fn rows(
        route: &str,
        drone: &str,
        sha: &str,
        outcome: &str,
        n: usize,
        mctd: f64,
    ) -> Vec<GateFlight> {
        (0..n)
            .map(|i| GateFlight {
                drone_id: drone.into(),
                flight_id: format!("{drone}-{outcome}-{i}-{sha:.6}"),
                route: route.into(),
                version: 0,
                sha256: sha.into(),
                outcome: outcome.into(),
                drone_outcome: None,
                mwmd_m: Some(mctd / 2.0),
                mctd_m: Some(mctd),
                max_cross_track_m: Some(mctd * 2.0),
                samples: 100,
                ended_unix_s: now_unix_s() + 10 + i as u64,
            })
            .collect()
    }

    #[test]
    fn a_canary_is_gated_decided_once_carried_out_and_refusals_change_nothing() {
        let tmp = tempfile::tempdir().expect("tmp");
        let store = Store::open(tmp.path().join("store")).expect("open");
        let root = SigningKey::from_bytes(&[40u8; 32]);
        let k = signer(&root, 41, 1, u64::MAX);
        let (m1, m2, m3) = (
            tmp.path().join("m1"),
            tmp.path().join("m2"),
            tmp.path().join("m3"),
        );
        write_model_dir(&m1, "r1", &"aa".repeat(32), &[1u8; 100]);
        write_model_dir(&m2, "r1", &"aa".repeat(32), &[2u8; 100]);
        write_model_dir(&m3, "r1", &"aa".repeat(32), &[3u8; 100]);
        let canary = vec!["d3".to_string()];
        // No stable version: refused.
        let e = store
            .publish_canary("r1", &m2, &k, 64, DAY, &canary)
            .expect_err("no stable");
        assert!(e.to_string().contains("without --canary"), "{e}");
        let v1 = store.publish("r1", &m1, &k, 64, DAY).expect("v1");
        let v2 = store
            .publish_canary("r1", &m2, &k, 64, DAY, &canary)
            .expect("v2");
        assert_eq!(v2.canary.as_ref().map(|c| c.stable_version), Some(1));
        assert!(v2.is_for(Some("d3")) && !v2.is_for(Some("d1")) && !v2.is_for(None));
        // While it is pending: another canary, a release, a rollback, a re-signing are refused.
        let before = store.versions("r1").expect("versions");
        for e in [
            store
                .publish_canary("r1", &m3, &k, 64, DAY, &canary)
                .expect_err("second canary"),
            store.publish("r1", &m3, &k, 64, DAY).expect_err("release"),
            store.rollback("r1", 1, &k, DAY).expect_err("rollback"),
            store.resign("r1", &k, DAY).expect_err("resign"),
        ] {
            assert!(
                e.to_string().contains("candidate pending, version 2"),
                "{e}"
            );
        }
        // Deciding a version that is not the candidate.
        let e =
            decide_by_operator(&store, &k, "r1", 1, DecisionKind::Promoted, "").expect_err("v1");
        assert!(e.to_string().contains("the candidate is version 2"), "{e}");
        assert_eq!(store.versions("r1").expect("versions"), before);

        // The gate waits, then a failed canary flight rolls it back.
        let v = Verifier::of(&k);
        let mut reply = GateFlightsReply {
            flights: rows("r1", "d1", &v1.artifact_sha256, "completed", 4, 0.4),
            ..Default::default()
        };
        let gate = Gate::default();
        let mut waiting = String::new();
        assert!(tick(&store, &k, &v, &gate, "r1", &reply, &mut waiting)
            .expect("tick")
            .is_none());
        assert!(waiting.contains("0 of 3"), "{waiting}");
        assert!(state(&store, "r1", &waiting, &v)
            .expect("state")
            .candidate
            .is_some());
        // A non-canary drone's failure changes nothing; the canary's rolls back.
        reply
            .flights
            .extend(rows("r1", "d1", &v2.artifact_sha256, "drifted", 1, 3.0));
        assert!(tick(&store, &k, &v, &gate, "r1", &reply, &mut waiting)
            .expect("tick")
            .is_none());
        reply
            .flights
            .extend(rows("r1", "d3", &v2.artifact_sha256, "drifted", 1, 3.0));
        let d = tick(&store, &k, &v, &gate, "r1", &reply, &mut waiting)
            .expect("tick")
            .expect("decided");
        assert_eq!(
            (d.decision, d.applied_version),
            (DecisionKind::RolledBack, Some(3))
        );
        let count = d.count.as_ref().expect("count");
        assert_eq!(count.left_out.get("not a canary drone"), Some(&1));
        let v3 = store
            .manifest("r1", 3)
            .expect("v3")
            .body_unverified()
            .expect("body");
        assert_eq!(
            (
                v3.artifact_sha256.as_str(),
                v3.rollback_of,
                v3.canary.is_none()
            ),
            (v1.artifact_sha256.as_str(), Some(1), true)
        );
        // Decided once: a second tick, an operator's decision, change nothing.
        assert!(tick(&store, &k, &v, &gate, "r1", &reply, &mut waiting)
            .expect("tick")
            .is_none());
        let e = decide_by_operator(&store, &k, "r1", 2, DecisionKind::Promoted, "")
            .expect_err("decided");
        assert!(e.to_string().contains("no candidate pending"), "{e}");
        // The record is signed, with the figures and counts it used: it verifies against
        // the root, not another.
        let rec = read_decision(&store, "r1", 2)
            .expect("read")
            .expect("record");
        let signed = rec.verify(&root.verifying_key()).expect("verify");
        assert_eq!(signed.decision, DecisionKind::RolledBack);
        assert_eq!(signed.count.as_ref().map(|c| c.per_drone_cap), Some(3));
        assert!(rec
            .verify(&SigningKey::from_bytes(&[9u8; 32]).verifying_key())
            .is_err());
        let st = state(&store, "r1", "", &v).expect("state");
        assert_eq!(
            (
                st.stable_version,
                st.candidate.is_none(),
                st.decisions.len()
            ),
            (Some(3), true, 1)
        );
        assert_eq!(st.decisions[0].applied_version, Some(3));

        // A good candidate on two canary drones, compared with the stable artifact's
        // flights (v1 and v3 alike): K = 3 completed flights from both drones.
        let two = vec!["d3".to_string(), "d4".to_string()];
        let v4 = store
            .publish_canary("r1", &m3, &k, 64, DAY, &two)
            .expect("v4");
        assert_eq!(v4.canary.as_ref().map(|c| c.stable_version), Some(3));
        // One drone's three flights: capped at two, and one drone of two.
        reply
            .flights
            .extend(rows("r1", "d3", &v4.artifact_sha256, "completed", 3, 0.45));
        assert!(tick(&store, &k, &v, &gate, "r1", &reply, &mut waiting)
            .expect("tick")
            .is_none());
        assert!(
            waiting.contains("2 of 3 canary flights completed, from 1 of 2"),
            "{waiting}"
        );
        reply
            .flights
            .extend(rows("r1", "d4", &v4.artifact_sha256, "completed", 1, 0.45));
        let d = tick(&store, &k, &v, &gate, "r1", &reply, &mut waiting)
            .expect("tick")
            .expect("decided");
        assert_eq!(
            (d.decision, d.applied_version),
            (DecisionKind::Promoted, Some(5))
        );
        assert_eq!(d.stable.as_ref().map(|s| s.completed), Some(4));
        assert_eq!(d.candidate.as_ref().map(|s| s.completed), Some(3));
        let v5 = store
            .manifest("r1", 5)
            .expect("v5")
            .body_unverified()
            .expect("body");
        assert_eq!(
            (v5.artifact_sha256, v5.promoted_from, v5.canary),
            (v4.artifact_sha256, Some(4), None)
        );
    }

    #[test]
    fn forged_records_in_the_store_are_refused_counted_and_never_acted_on() {
        let tmp = tempfile::tempdir().expect("tmp");
        let store = Store::open(tmp.path().join("store")).expect("open");
        let root = SigningKey::from_bytes(&[44u8; 32]);
        let k = signer(&root, 45, 1, u64::MAX);
        let (m1, m2) = (tmp.path().join("m1"), tmp.path().join("m2"));
        write_model_dir(&m1, "r1", &"aa".repeat(32), &[1u8; 100]);
        write_model_dir(&m2, "r1", &"aa".repeat(32), &[2u8; 100]);
        store.publish("r1", &m1, &k, 64, DAY).expect("v1");
        let v2 = store
            .publish_canary("r1", &m2, &k, 64, DAY, &["d1".to_string()])
            .expect("v2");
        let v = Verifier::of(&k);
        let d = DecisionState {
            candidate_version: 2,
            candidate_sha256: v2.artifact_sha256.clone(),
            stable_version: 1,
            decision: DecisionKind::Promoted,
            reason: "forged".into(),
            by: "gate".into(),
            candidate: None,
            stable: None,
            count: None,
            gate: Gate::default(),
            decided_unix_s: 1,
            applied_version: None,
        };
        let genuine = SignedDecision::sign(&d, &k).expect("sign");
        // Another key with a key list of another root; a valid signature over other bytes.
        let stranger = signer(&SigningKey::from_bytes(&[46u8; 32]), 47, 1, u64::MAX);
        let other_bytes = SignedDecision::sign(
            &DecisionState {
                reason: "other".into(),
                ..d.clone()
            },
            &k,
        )
        .expect("sign");
        let forgeries = [
            SignedDecision {
                signature: "00".repeat(64),
                ..genuine.clone()
            },
            SignedDecision::sign(&d, &stranger).expect("stranger"),
            SignedDecision {
                signature: other_bytes.signature.clone(),
                ..genuine.clone()
            },
            // The genuine list with a key it does not hold.
            SignedDecision {
                key_id: stranger.key_id.clone(),
                signature: SignedDecision::sign(&d, &stranger).expect("s").signature,
                ..genuine.clone()
            },
        ];
        let path = record_path(&store, "r1", 2);
        std::fs::create_dir_all(path.parent().expect("dir")).expect("mkdir");
        for (i, f) in forgeries.iter().enumerate() {
            std::fs::write(&path, serde_json::to_vec(f).expect("json")).expect("write");
            assert!(
                pending_work(&store, &k, &v, &["r1".to_string()]).is_empty(),
                "forgery {i}"
            );
            assert_eq!(
                store.versions("r1").expect("versions"),
                vec![1, 2],
                "forgery {i}"
            );
            assert!(!path.exists(), "forgery {i} not moved aside");
            assert_eq!(v.refused_total(), i as u64 + 1);
            // The announced state carries the count.
            assert_eq!(
                state(&store, "r1", "", &v).expect("state").refused_records,
                i as u64 + 1
            );
        }
        // A genuine record for another candidate, copied under this one's name.
        let for_other = SignedDecision::sign(
            &DecisionState {
                candidate_version: 7,
                ..d.clone()
            },
            &k,
        )
        .expect("sign");
        std::fs::write(&path, serde_json::to_vec(&for_other).expect("json")).expect("write");
        assert!(pending_work(&store, &k, &v, &["r1".to_string()]).is_empty());
        assert_eq!(store.versions("r1").expect("versions"), vec![1, 2]);

        // Forged manifests above the candidate: a zero signature, another root's key, a
        // genuine signature over other bytes. None becomes the candidate or a stable version.
        let genuine_m = store.manifest("r1", 2).expect("v2");
        let mut body3 = v2.clone();
        body3.version = 3;
        body3.canary = Some(crate::manifest::Canary {
            stable_version: 2,
            drones: vec!["d1".into()],
        });
        let text3 = serde_json::to_string(&body3).expect("json");
        let forged_ms = [
            crate::manifest::SignedManifest {
                body: text3.clone(),
                signature: "00".repeat(64),
                ..genuine_m.clone()
            },
            crate::manifest::SignedManifest::sign(&body3, &stranger).expect("stranger"),
            crate::manifest::SignedManifest {
                body: text3,
                ..genuine_m.clone()
            },
        ];
        let mpath = store.root().join("manifests/r1/00000000000000000003.json");
        for (i, m) in forged_ms.iter().enumerate() {
            std::fs::write(&mpath, m.to_json().expect("json")).expect("write");
            let c = store
                .pending_verified(&v, "r1")
                .expect("pending")
                .expect("candidate");
            assert_eq!(c.version, 2, "forged manifest {i}");
            assert!(matches!(
                store.verified(&v, "r1", 3),
                Err(StoreError::Unverified { .. })
            ));
            assert!(
                state(&store, "r1", "", &v)
                    .expect("state")
                    .candidate
                    .map(|c| c.version)
                    == Some(2)
            );
        }
        // The genuine decision is still taken and carried out (version 4: 3 is the forgery's).
        let done = decide_by_operator(&store, &k, "r1", 2, DecisionKind::RolledBack, "test")
            .expect("genuine decision");
        assert_eq!(done.applied_version, Some(4));
        let v4 = store.verified(&v, "r1", 4).expect("v4 verifies");
        assert_eq!(v4.rollback_of, Some(1));
    }

    #[test]
    fn a_decision_recorded_but_not_carried_out_is_carried_out_after_a_restart() {
        let tmp = tempfile::tempdir().expect("tmp");
        let store = Store::open(tmp.path().join("store")).expect("open");
        let root = SigningKey::from_bytes(&[42u8; 32]);
        let k = signer(&root, 43, 1, u64::MAX);
        let (m1, m2) = (tmp.path().join("m1"), tmp.path().join("m2"));
        write_model_dir(&m1, "r1", &"aa".repeat(32), &[1u8; 100]);
        write_model_dir(&m2, "r1", &"aa".repeat(32), &[2u8; 100]);
        store.publish("r1", &m1, &k, 64, DAY).expect("v1");
        let v2 = store
            .publish_canary("r1", &m2, &k, 64, DAY, &["d1".to_string()])
            .expect("v2");
        // A record written as `decide` writes it, then a crash before the manifest.
        let d = DecisionState {
            candidate_version: 2,
            candidate_sha256: v2.artifact_sha256.clone(),
            stable_version: 1,
            decision: DecisionKind::Promoted,
            reason: "test".into(),
            by: "gate".into(),
            candidate: None,
            stable: None,
            count: None,
            gate: Gate::default(),
            decided_unix_s: 1,
            applied_version: None,
        };
        let path = record_path(&store, "r1", 2);
        std::fs::create_dir_all(path.parent().expect("dir")).expect("mkdir");
        std::fs::write(
            &path,
            serde_json::to_vec(&SignedDecision::sign(&d, &k).expect("sign")).expect("json"),
        )
        .expect("write");
        assert_eq!(
            store
                .pending_candidate("r1")
                .expect("pending")
                .map(|c| c.version),
            Some(2)
        );
        let v = Verifier::of(&k);
        let done = pending_work(&store, &k, &v, &["r1".to_string()]);
        assert_eq!(done.len(), 1);
        assert_eq!(done[0].applied_version, Some(3));
        assert!(store.pending_candidate("r1").expect("pending").is_none());
        // Nothing more to do.
        assert!(pending_work(&store, &k, &v, &["r1".to_string()]).is_empty());
    }
}
