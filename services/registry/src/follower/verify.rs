//! The follower's checks of a verified manifest's body and of an unpacked model, and its
//! bounded memory of refusals.

use super::FollowerConfig;
use crate::archive::{pack_dir, sha256_hex};
use crate::manifest::ManifestBody;
use crate::refusal::{Refusal, Retention};
use crate::store::MODEL_MANIFEST_FILE;
use indexmap::IndexMap;
use skylane_core::wire::ModelManifest;
use std::path::Path;
use std::time::{Duration, Instant};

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
pub(super) fn check_dir(dir: &Path, body: &ManifestBody) -> Result<(), Refusal> {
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
pub(super) struct Refusals {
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
    pub(super) fn new(cap: usize) -> Self {
        Self {
            cap: cap.max(1),
            map: IndexMap::new(),
        }
    }

    /// True when `digest` is refused now.
    pub(super) fn blocks(&self, digest: &str, now: Instant) -> bool {
        self.map
            .get(digest)
            .is_some_and(|r| r.retry_at.is_none_or(|t| now < t))
    }

    pub(super) fn remember(
        &mut self,
        digest: &str,
        r: &Refusal,
        first_wait: Duration,
        max_wait: Duration,
    ) {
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

    pub(super) fn forget(&mut self, digest: &str) {
        self.map.shift_remove(digest);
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
}
