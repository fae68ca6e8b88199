//! The follower's worker: it runs on the follower's thread, takes every manifest (announced
//! or queried), checks it, fetches and unpacks its artifact, and offers the model.

use super::cache::{cache_paths, load_last_good, unpack_into_cache};
use super::fetch::{fetch_artifact, Partial};
use super::verify::{check_body, check_dir};
use super::{
    now_unix_s, record, FollowEvent, FollowerConfig, Inner, PendingModel, Shared, VerifiedModel,
};
use crate::archive::sha256_hex;
use crate::manifest::SignedManifest;
use crate::refusal::Refusal;
use skylane_core::keys;
use std::sync::Arc;
use std::time::Instant;

pub(super) struct Worker<F> {
    pub(super) session: zenoh::Session,
    pub(super) cfg: FollowerConfig,
    pub(super) inner: Arc<Inner>,
    pub(super) on_event: F,
    /// The stable version beside the canary candidate offered last, if it was one.
    pub(super) beside: Option<u64>,
    /// The chunks fetched so far of an artifact whose fetch did not finish.
    pub(super) partial: Option<Partial>,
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
            match fetch_artifact(&self.session, &self.cfg, &v.body, &mut self.partial).await {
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

    pub(super) async fn run(mut self, mut stop: tokio::sync::oneshot::Receiver<()>) {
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
