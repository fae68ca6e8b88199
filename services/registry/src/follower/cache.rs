//! The follower's cache folder: the last good model a restart boots, and unpacking a
//! verified artifact into it.

use super::verify::{check_body, check_dir};
use super::{FollowerConfig, VerifiedModel};
use crate::archive::unpack;
use crate::error::ArchiveError;
use crate::manifest::{ManifestBody, SignedManifest};
use crate::refusal::Refusal;
use crate::trust::{KeyRing, TrustState};
use std::path::{Path, PathBuf};

pub(super) struct CachePaths {
    pub(super) current: PathBuf,
    pub(super) models: PathBuf,
    pub(super) tmp: PathBuf,
}

pub(super) fn cache_paths(cache: &Path) -> CachePaths {
    CachePaths {
        current: cache.join("current.json"),
        models: cache.join("models"),
        tmp: cache.join("tmp"),
    }
}

/// The last good model in the cache, re-verified: its manifest's chain against the root and
/// the key list held in the trust state (a key that list retired is refused, as is a list
/// older than it that holds a key it does not; expiry is not checked — a stale model still
/// flies), the route's floor (a version below it boots only when it is exactly the manifest
/// this drone committed last: a newer one verified and then did not load), the route, the
/// backbone, and the unpacked files' sha256. `None` when there is none or it no longer
/// passes (it is then not used, and says why).
pub(super) fn load_last_good(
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

/// Unpacks verified artifact bytes into the cache (unpack to tmp, check, rename into
/// models/).
pub(super) fn unpack_into_cache(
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::archive::{pack_dir, sha256_hex};
    use crate::store::MODEL_MANIFEST_FILE;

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
}
