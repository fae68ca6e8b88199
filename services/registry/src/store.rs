//! The registry's directory store.
//!
//! ```text
//! STORE/objects/<sha256>                       artifact archives, immutable
//! STORE/manifests/<route>/<version:020>.json   signed manifests, immutable
//! ```
//! Every file appears atomically (temp file, fsync, rename or hard link, fsync the folder),
//! so a crash never leaves a half artifact or manifest that looks whole. An object is
//! written before the manifest that names it. A route's current version is its highest
//! manifest; a version number is claimed with a hard link, which fails when it exists, so
//! two publishers never get the same number and versions only grow.
//!
//! One unreadable manifest never makes the store unusable: listings skip it and say which
//! file and why ([`Listing::skipped`]).

use crate::archive::{is_sha256_hex, pack_dir, sha256_hex};
use crate::error::{IoError, StoreError};
use crate::fsutil::{create_atomic, sync_dir, write_temp};
use crate::manifest::{Canary, ManifestBody, SignedManifest, SIGNED_MANIFEST_VERSION};
use crate::now_unix_s;
use crate::signing::Signer;
use skylane_core::wire::ModelManifest;
use std::io::{Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};
use std::time::Duration;

/// File name of the model's own manifest inside a model directory.
pub const MODEL_MANIFEST_FILE: &str = "manifest.json";

/// True for a route name `[a-z0-9_-]+` (what core's `Route` allows; safe in keys and paths).
pub fn valid_route_name(s: &str) -> bool {
    !s.is_empty()
        && s.bytes()
            .all(|b| b.is_ascii_lowercase() || b.is_ascii_digit() || b == b'_' || b == b'-')
}

/// Reads and checks the model manifest of a model directory: `manifest.json` must parse as
/// a core `ModelManifest`, and one file in the directory must have its `weights_sha256`.
pub fn read_model_dir(dir: &Path) -> Result<ModelManifest, StoreError> {
    let mpath = dir.join(MODEL_MANIFEST_FILE);
    let text = std::fs::read(&mpath).map_err(|_| StoreError::NoModelManifest(dir.to_path_buf()))?;
    let model: ModelManifest = serde_json::from_slice(&text)
        .map_err(|_| StoreError::NoModelManifest(dir.to_path_buf()))?;
    let archive = pack_dir(dir)?;
    let entries = crate::archive::parse(&archive)?;
    if !entries
        .iter()
        .any(|e| sha256_hex(e.bytes) == model.weights_sha256)
    {
        return Err(StoreError::WeightsMissing {
            dir: dir.to_path_buf(),
            sha256: model.weights_sha256,
        });
    }
    Ok(model)
}

/// One route's versions, for listings.
#[derive(Debug, Clone, PartialEq)]
pub struct RouteVersions {
    /// The route.
    pub route: String,
    /// Every readable version's body, oldest first (the last is current).
    pub versions: Vec<ManifestBody>,
}

/// A file of the store that was skipped, and why.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Skipped {
    /// The file (or folder).
    pub path: PathBuf,
    /// Why it was skipped.
    pub why: String,
}

/// Every route's readable versions, and what could not be read.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Listing {
    /// Routes with at least one readable version, sorted.
    pub routes: Vec<RouteVersions>,
    /// Files and folders skipped.
    pub skipped: Vec<Skipped>,
}

/// One manifest file of the store (found by name; not read yet).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ManifestFile {
    /// Its route.
    pub route: String,
    /// Its version (from the file name).
    pub version: u64,
    /// The file.
    pub path: PathBuf,
}

/// The directory store.
#[derive(Debug, Clone)]
pub struct Store {
    root: PathBuf,
}

impl Store {
    /// Opens (creating if needed) a store at `root`.
    pub fn open(root: impl Into<PathBuf>) -> Result<Self, StoreError> {
        let root = root.into();
        for sub in ["objects", "manifests"] {
            let d = root.join(sub);
            std::fs::create_dir_all(&d).map_err(|e| IoError::new("create dir", &d, e))?;
        }
        Ok(Self { root })
    }

    /// The store's root folder.
    pub fn root(&self) -> &Path {
        &self.root
    }

    /// Path of an object.
    pub fn object_path(&self, sha256: &str) -> PathBuf {
        self.root.join("objects").join(sha256)
    }

    fn route_dir(&self, route: &str) -> Result<PathBuf, StoreError> {
        if !valid_route_name(route) {
            return Err(StoreError::BadRoute(route.into()));
        }
        Ok(self.root.join("manifests").join(route))
    }

    /// Stores artifact bytes under their sha256 (idempotent); returns the sha256.
    pub fn put_object(&self, bytes: &[u8]) -> Result<String, StoreError> {
        let sha = sha256_hex(bytes);
        let path = self.object_path(&sha);
        if path.is_file() && self.verify_object(&sha)? {
            return Ok(sha);
        }
        let tmp = write_temp(&path, bytes)?;
        std::fs::rename(&tmp, &path).map_err(|e| {
            let _ = std::fs::remove_file(&tmp);
            IoError::new("rename", &path, e)
        })?;
        sync_dir(&self.root.join("objects"))?;
        Ok(sha)
    }

    /// Re-hashes an object: true when its bytes hash to its name.
    pub fn verify_object(&self, sha256: &str) -> Result<bool, StoreError> {
        let p = self.object_path(sha256);
        let bytes = std::fs::read(&p).map_err(|e| IoError::new("read", &p, e))?;
        Ok(sha256_hex(&bytes) == sha256)
    }

    /// Reads chunk `index` (of `chunk_size` bytes) of an object; `None` past its end or
    /// when the object is absent.
    pub fn read_chunk(
        &self,
        sha256: &str,
        index: u64,
        chunk_size: u64,
    ) -> Result<Option<Vec<u8>>, StoreError> {
        if !is_sha256_hex(sha256) || chunk_size == 0 {
            return Ok(None);
        }
        let p = self.object_path(sha256);
        let mut f = match std::fs::File::open(&p) {
            Ok(f) => f,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
            Err(e) => return Err(IoError::new("open", &p, e).into()),
        };
        let len = f.metadata().map_err(|e| IoError::new("stat", &p, e))?.len();
        let Some(start) = index.checked_mul(chunk_size).filter(|s| *s < len) else {
            return Ok(None);
        };
        let n = chunk_size.min(len - start);
        let mut buf = vec![0u8; n as usize];
        f.seek(SeekFrom::Start(start))
            .and_then(|_| f.read_exact(&mut buf))
            .map_err(|e| IoError::new("read", &p, e))?;
        Ok(Some(buf))
    }

    /// Every version number of a route, ascending.
    pub fn versions(&self, route: &str) -> Result<Vec<u64>, StoreError> {
        let dir = self.route_dir(route)?;
        let rd = match std::fs::read_dir(&dir) {
            Ok(rd) => rd,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Vec::new()),
            Err(e) => return Err(IoError::new("read dir", &dir, e).into()),
        };
        let mut v: Vec<u64> = rd
            .filter_map(|e| e.ok())
            .filter_map(|e| version_of_name(&e.file_name().into_string().ok()?))
            .collect();
        v.sort_unstable();
        Ok(v)
    }

    /// Every manifest file of every route (by name, not read), sorted by route and
    /// version; folders that cannot be listed are skipped and reported.
    pub fn manifest_files(&self) -> Result<(Vec<ManifestFile>, Vec<Skipped>), StoreError> {
        let mut files = Vec::new();
        let mut skipped = Vec::new();
        let dir = self.root.join("manifests");
        let rd = std::fs::read_dir(&dir).map_err(|e| IoError::new("read dir", &dir, e))?;
        let mut routes: Vec<String> = rd
            .filter_map(|e| e.ok())
            .filter_map(|e| e.file_name().into_string().ok())
            .filter(|n| valid_route_name(n))
            .collect();
        routes.sort();
        for route in routes {
            let rdir = dir.join(&route);
            let rd = match std::fs::read_dir(&rdir) {
                Ok(rd) => rd,
                Err(e) if e.kind() == std::io::ErrorKind::NotADirectory => continue,
                Err(e) => {
                    skipped.push(Skipped {
                        path: rdir,
                        why: format!("cannot list: {e}"),
                    });
                    continue;
                }
            };
            let mut vs: Vec<(u64, PathBuf)> = rd
                .filter_map(|e| e.ok())
                .filter_map(|e| {
                    Some((
                        version_of_name(&e.file_name().into_string().ok()?)?,
                        e.path(),
                    ))
                })
                .collect();
            vs.sort();
            files.extend(vs.into_iter().map(|(version, path)| ManifestFile {
                route: route.clone(),
                version,
                path,
            }));
        }
        Ok((files, skipped))
    }

    /// The manifest of `version` of `route`, verified with `v` (refused — logged and
    /// counted — when it does not verify or contradicts its file name).
    pub fn verified(
        &self,
        v: &crate::verify::Verifier,
        route: &str,
        version: u64,
    ) -> Result<ManifestBody, StoreError> {
        let path = self.manifest_path(route, version)?;
        let m = match self.manifest(route, version) {
            Ok(m) => m,
            Err(StoreError::BadManifest { path, why }) => {
                let why = why.to_string();
                v.refuse("manifest", &path, &crate::rollout::file_digest(&path), &why);
                return Err(StoreError::Unverified { path, why });
            }
            Err(e) => return Err(e),
        };
        let checked = v.manifest(&m).and_then(|b| {
            if b.route == route && b.version == version {
                Ok(b)
            } else {
                Err(format!(
                    "holds route {:?} version {}, its file name says {route:?} version {version}",
                    b.route, b.version
                ))
            }
        });
        checked.map_err(|why| {
            v.refuse("manifest", &path, &m.body_digest(), &why);
            StoreError::Unverified { path, why }
        })
    }

    /// The highest version of `route` that verifies with `v` (the ones above it are
    /// refused and counted), if any.
    pub fn highest_verified(
        &self,
        v: &crate::verify::Verifier,
        route: &str,
    ) -> Result<Option<ManifestBody>, StoreError> {
        for version in self.versions(route)?.into_iter().rev() {
            match self.verified(v, route, version) {
                Ok(b) => return Ok(Some(b)),
                Err(StoreError::Unverified { .. }) => continue,
                Err(e) => return Err(e),
            }
        }
        Ok(None)
    }

    /// The route's pending candidate as `v` sees it: its highest verified version, when
    /// that is a candidate.
    pub fn pending_verified(
        &self,
        v: &crate::verify::Verifier,
        route: &str,
    ) -> Result<Option<ManifestBody>, StoreError> {
        Ok(self
            .highest_verified(v, route)?
            .filter(|b| b.canary.is_some()))
    }

    fn manifest_path(&self, route: &str, version: u64) -> Result<PathBuf, StoreError> {
        Ok(self.route_dir(route)?.join(format!("{version:020}.json")))
    }

    /// The signed manifest of one version.
    pub fn manifest(&self, route: &str, version: u64) -> Result<SignedManifest, StoreError> {
        let p = self.manifest_path(route, version)?;
        read_manifest_file(&p).map_err(|e| match e {
            StoreError::Io(io) if io.source.kind() == std::io::ErrorKind::NotFound => {
                StoreError::NoSuchVersion {
                    route: route.into(),
                    version,
                }
            }
            other => other,
        })
    }

    /// The current (highest) version's signed manifest of a route.
    pub fn current(&self, route: &str) -> Result<Option<SignedManifest>, StoreError> {
        match self.versions(route)?.last() {
            Some(&v) => Ok(Some(self.manifest(route, v)?)),
            None => Ok(None),
        }
    }

    /// Every route's readable versions (bodies read without verifying signatures); an
    /// unreadable manifest is skipped and named in [`Listing::skipped`].
    pub fn list(&self) -> Result<Listing, StoreError> {
        let (files, mut skipped) = self.manifest_files()?;
        let mut routes: Vec<RouteVersions> = Vec::new();
        for f in files {
            let body = read_manifest_file(&f.path).and_then(|m| {
                m.body_unverified().map_err(|why| StoreError::BadManifest {
                    path: f.path.clone(),
                    why,
                })
            });
            match body {
                Ok(b) if b.version == f.version && b.route == f.route => match routes.last_mut() {
                    Some(r) if r.route == f.route => r.versions.push(b),
                    _ => routes.push(RouteVersions {
                        route: f.route.clone(),
                        versions: vec![b],
                    }),
                },
                Ok(b) => skipped.push(Skipped {
                    path: f.path,
                    why: format!(
                        "holds route {:?} version {}, its name says {:?} version {}",
                        b.route, b.version, f.route, f.version
                    ),
                }),
                Err(StoreError::BadManifest { why, .. }) => skipped.push(Skipped {
                    path: f.path,
                    why: why.to_string(),
                }),
                Err(e) => skipped.push(Skipped {
                    path: f.path,
                    why: e.to_string(),
                }),
            }
        }
        Ok(Listing { routes, skipped })
    }

    /// Signs `body_for(version)` and claims the next version of `route` atomically.
    fn claim_next(
        &self,
        route: &str,
        signer: &Signer,
        body_for: impl Fn(u64) -> ManifestBody,
    ) -> Result<SignedManifest, StoreError> {
        let dir = self.route_dir(route)?;
        std::fs::create_dir_all(&dir).map_err(|e| IoError::new("create dir", &dir, e))?;
        loop {
            let next = self.versions(route)?.last().copied().unwrap_or(0) + 1;
            let signed = SignedManifest::sign(&body_for(next), signer)?;
            let path = self.manifest_path(route, next)?;
            match create_atomic(&path, signed.to_json()?.as_bytes()) {
                Ok(()) => return Ok(signed),
                Err(e) if e.source.kind() == std::io::ErrorKind::AlreadyExists => continue,
                Err(e) => return Err(e.into()),
            }
        }
    }

    /// Publishes the model in `model_dir` as the next version of `route`, valid for
    /// `expires_in`, for every drone of the route: checks that the model was trained for
    /// `route`, stores its artifact, signs and stores the manifest. Refused while a canary
    /// candidate of the route awaits its decision.
    pub fn publish(
        &self,
        route: &str,
        model_dir: &Path,
        signer: &Signer,
        chunk_size: u64,
        expires_in: Duration,
    ) -> Result<ManifestBody, StoreError> {
        self.publish_with(route, model_dir, signer, chunk_size, expires_in, None)
    }

    /// Publishes the model in `model_dir` as a canary candidate of `route`: only `drones`
    /// install it, the others keep the current version (the candidate's stable version).
    /// Refused when the route has no version yet or a candidate already pending.
    pub fn publish_canary(
        &self,
        route: &str,
        model_dir: &Path,
        signer: &Signer,
        chunk_size: u64,
        expires_in: Duration,
        drones: &[String],
    ) -> Result<ManifestBody, StoreError> {
        if drones.is_empty() {
            return Err(StoreError::EmptyCanary);
        }
        // (A bad route name is refused by the look-up.) The stable version is the highest
        // that verifies: a file dropped into the store never becomes one.
        let stable = self
            .highest_verified(&crate::verify::Verifier::of(signer), route)?
            .ok_or_else(|| StoreError::NoStable(route.into()))?;
        let mut drones = drones.to_vec();
        drones.sort();
        drones.dedup();
        let canary = Canary {
            stable_version: stable.version,
            drones,
        };
        self.publish_with(
            route,
            model_dir,
            signer,
            chunk_size,
            expires_in,
            Some(canary),
        )
    }

    fn publish_with(
        &self,
        route: &str,
        model_dir: &Path,
        signer: &Signer,
        chunk_size: u64,
        expires_in: Duration,
        canary: Option<Canary>,
    ) -> Result<ManifestBody, StoreError> {
        if !valid_route_name(route) {
            return Err(StoreError::BadRoute(route.into()));
        }
        self.refuse_if_pending(route, signer)?;
        let expires = crate::signing::expiry_from_now(expires_in)?;
        let model = read_model_dir(model_dir)?;
        if model.route != route {
            return Err(StoreError::WrongRoute {
                dir: model_dir.to_path_buf(),
                expected: route.into(),
                found: model.route,
            });
        }
        let archive = pack_dir(model_dir)?;
        let sha = self.put_object(&archive)?;
        let size = archive.len() as u64;
        let chunk_size = chunk_size.max(1);
        let published = now_unix_s();
        let signed = self.claim_next(route, signer, |version| ManifestBody {
            format_version: SIGNED_MANIFEST_VERSION,
            route: route.into(),
            version,
            artifact_sha256: sha.clone(),
            artifact_size: size,
            chunk_size,
            published_unix_s: published,
            expires_unix_s: expires,
            rollback_of: None,
            promoted_from: None,
            canary: canary.clone(),
            model: model.clone(),
        })?;
        Ok(signed.body_unverified()?)
    }

    /// The highest readable version of `route` (a corrupt file with a higher number is
    /// skipped), if any.
    pub fn highest(&self, route: &str) -> Result<Option<ManifestBody>, StoreError> {
        for v in self.versions(route)?.into_iter().rev() {
            match self
                .manifest(route, v)
                .and_then(|m| Ok(m.body_unverified()?))
            {
                Ok(b) if b.version == v && b.route == route => return Ok(Some(b)),
                _ => continue,
            }
        }
        Ok(None)
    }

    /// The canary candidate of `route` awaiting its decision: the highest version, when it
    /// is a candidate.
    pub fn pending_candidate(&self, route: &str) -> Result<Option<ManifestBody>, StoreError> {
        Ok(self.highest(route)?.filter(|b| b.canary.is_some()))
    }

    fn refuse_if_pending(&self, route: &str, signer: &Signer) -> Result<(), StoreError> {
        match self.pending_verified(&crate::verify::Verifier::of(signer), route)? {
            Some(c) => Err(StoreError::CandidatePending {
                route: route.into(),
                version: c.version,
                drones: c.canary.map(|c| c.drones.join(", ")).unwrap_or_default(),
            }),
            None => Ok(()),
        }
    }

    /// Writes the next version of `route` as `body_for(version)` (signed, with a fresh
    /// expiry), whatever is pending: how a rollout decision is carried out.
    pub(crate) fn write_next(
        &self,
        route: &str,
        signer: &Signer,
        expires_in: Duration,
        body_for: impl Fn(u64, u64, u64) -> ManifestBody,
    ) -> Result<ManifestBody, StoreError> {
        let expires = crate::signing::expiry_from_now(expires_in)?;
        let published = now_unix_s();
        let signed = self.claim_next(route, signer, |v| body_for(v, published, expires))?;
        Ok(signed.body_unverified()?)
    }

    /// Makes the artifact of `to_version` current again, as a new version valid for
    /// `expires_in` (versions only grow, so drones refuse replayed old manifests).
    pub fn rollback(
        &self,
        route: &str,
        to_version: u64,
        signer: &Signer,
        expires_in: Duration,
    ) -> Result<ManifestBody, StoreError> {
        // The version named must verify against the root and its own key list (an older
        // version was often signed by a key retired since: the operator names it).
        let v = crate::verify::Verifier::new(signer.root, None);
        self.refuse_if_pending(route, signer)?;
        let old = self.verified(&v, route, to_version)?;
        if !self.verify_object(&old.artifact_sha256)? {
            return Err(StoreError::CorruptObject(old.artifact_sha256));
        }
        let expires = crate::signing::expiry_from_now(expires_in)?;
        let published = now_unix_s();
        let signed = self.claim_next(route, signer, |version| ManifestBody {
            format_version: SIGNED_MANIFEST_VERSION,
            version,
            published_unix_s: published,
            expires_unix_s: expires,
            rollback_of: Some(to_version),
            promoted_from: None,
            canary: None,
            ..old.clone()
        })?;
        Ok(signed.body_unverified()?)
    }

    /// Re-signs the current version of `route` as a new version (same artifact) with a
    /// fresh expiry and the signer's key: before manifests expire, and after a key
    /// rotation. The new version names the old one in `rollback_of`.
    pub fn resign(
        &self,
        route: &str,
        signer: &Signer,
        expires_in: Duration,
    ) -> Result<ManifestBody, StoreError> {
        // The highest version that verifies (a corrupt or forged file with a higher number
        // is skipped). After a signing-key rotation the current version was signed by the
        // retired key: verified against its own list, which the new one supersedes.
        let v = crate::verify::Verifier::new(signer.root, None);
        let current = self
            .highest_verified(&v, route)?
            .map(|b| b.version)
            .ok_or_else(|| StoreError::NoVersions(route.into()))?;
        self.rollback(route, current, signer, expires_in)
    }
}

/// The version a manifest file name stands for (`<version:020>.json`).
fn version_of_name(name: &str) -> Option<u64> {
    let stem = name.strip_suffix(".json")?;
    if stem.len() == 20 && stem.bytes().all(|b| b.is_ascii_digit()) {
        stem.parse().ok()
    } else {
        None
    }
}

/// Reads and parses one manifest file (not verified); errors name the file.
pub fn read_manifest_file(path: &Path) -> Result<SignedManifest, StoreError> {
    let bytes = std::fs::read(path).map_err(|e| IoError::new("read", path, e))?;
    SignedManifest::from_json(&bytes).map_err(|why| StoreError::BadManifest {
        path: path.to_path_buf(),
        why,
    })
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::manifest::tests::model_manifest;

    /// Writes a model directory for `route` with `weights` as its head weights.
    pub fn write_model_dir(dir: &Path, route: &str, backbone_sha: &str, weights: &[u8]) {
        std::fs::create_dir_all(dir).expect("mk");
        std::fs::write(dir.join("head.safetensors"), weights).expect("w");
        let m = model_manifest(route, backbone_sha, &sha256_hex(weights));
        std::fs::write(
            dir.join(MODEL_MANIFEST_FILE),
            serde_json::to_vec_pretty(&m).expect("j"),
        )
        .expect("w");
    }

    const DAY: Duration = Duration::from_secs(24 * 3600);

    /// A signer listed by a fixed test root.
    pub fn test_signer() -> Signer {
        let root = ed25519_dalek::SigningKey::from_bytes(&[8u8; 32]);
        crate::manifest::tests::signer(&root, 9, 1, u64::MAX)
    }

    #[test]
    fn publish_versions_rollback_and_checks() {
        let tmp = tempfile::tempdir().expect("tmp");
        let store = Store::open(tmp.path().join("store")).expect("open");
        let key = test_signer();
        let m1 = tmp.path().join("m1");
        let m2 = tmp.path().join("m2");
        write_model_dir(&m1, "r1", &"aa".repeat(32), &[1u8; 5000]);
        write_model_dir(&m2, "r1", &"aa".repeat(32), &[2u8; 5000]);
        let v1 = store.publish("r1", &m1, &key, 1024, DAY).expect("v1");
        let v2 = store.publish("r1", &m2, &key, 1024, 2 * DAY).expect("v2");
        assert_eq!((v1.version, v2.version), (1, 2));
        assert_ne!(v1.artifact_sha256, v2.artifact_sha256);
        // The signed expiry is the one asked for.
        let now = now_unix_s();
        assert!((v1.expires_unix_s as i64 - (now + DAY.as_secs()) as i64).abs() <= 2);
        assert!(v2.expires_unix_s > v1.expires_unix_s + DAY.as_secs() - 2);
        let rb = store.rollback("r1", 1, &key, DAY).expect("rollback");
        assert_eq!((rb.version, rb.rollback_of), (3, Some(1)));
        assert_eq!(rb.artifact_sha256, v1.artifact_sha256);
        let cur = store.current("r1").expect("cur").expect("some");
        assert_eq!(
            cur.verify_signature(&key.key.verifying_key())
                .expect("verify"),
            rb
        );
        assert_eq!(cur.key_list, key.key_list);
        // Re-signing: a new version with the same artifact.
        let rs = store.resign("r1", &key, 3 * DAY).expect("resign");
        assert_eq!((rs.version, rs.rollback_of), (4, Some(3)));
        assert_eq!(rs.artifact_sha256, v1.artifact_sha256);
        // Chunks reassemble the artifact.
        let mut all = Vec::new();
        for i in 0..rb.chunk_count() {
            all.extend(
                store
                    .read_chunk(&rb.artifact_sha256, i, rb.chunk_size)
                    .expect("c")
                    .expect("some"),
            );
        }
        assert_eq!(sha256_hex(&all), rb.artifact_sha256);
        assert!(store
            .read_chunk(&rb.artifact_sha256, rb.chunk_count(), rb.chunk_size)
            .expect("c")
            .is_none());
        // A model of another route is refused, a missing version too.
        let m3 = tmp.path().join("m3");
        write_model_dir(&m3, "r2", &"aa".repeat(32), &[3u8; 10]);
        assert!(matches!(
            store.publish("r1", &m3, &key, 1024, DAY),
            Err(StoreError::WrongRoute { .. })
        ));
        assert!(matches!(
            store.rollback("r1", 9, &key, DAY),
            Err(StoreError::NoSuchVersion { .. })
        ));
        assert!(matches!(
            store.publish("../x", &m1, &key, 1024, DAY),
            Err(StoreError::BadRoute(_))
        ));
        assert!(matches!(
            store.publish("r1", &m1, &key, 1024, Duration::ZERO),
            Err(StoreError::Key(_))
        ));
        assert!(matches!(
            store.resign("r9", &key, DAY),
            Err(StoreError::NoVersions(_))
        ));
        // Reopen: nothing lost.
        let again = Store::open(tmp.path().join("store")).expect("reopen");
        assert_eq!(again.versions("r1").expect("v"), vec![1, 2, 3, 4]);
        assert_eq!(again.list().expect("list").routes[0].versions.len(), 4);
        // A stray temp file (a crash mid-write) is not a version.
        std::fs::write(
            again
                .root()
                .join("manifests/r1/.00000000000000000005.json.tmp-1-0"),
            b"{",
        )
        .expect("w");
        assert_eq!(again.versions("r1").expect("v"), vec![1, 2, 3, 4]);
    }

    #[test]
    fn a_corrupt_manifest_is_skipped_and_named() {
        let tmp = tempfile::tempdir().expect("tmp");
        let store = Store::open(tmp.path().join("store")).expect("open");
        let key = test_signer();
        let m1 = tmp.path().join("m1");
        write_model_dir(&m1, "r1", &"aa".repeat(32), &[1u8; 100]);
        store.publish("r1", &m1, &key, 1024, DAY).expect("v1");
        store
            .publish(
                "r2",
                &{
                    let m = tmp.path().join("m2");
                    write_model_dir(&m, "r2", &"aa".repeat(32), &[2u8; 100]);
                    m
                },
                &key,
                1024,
                DAY,
            )
            .expect("r2 v1");
        let bad = store.root().join("manifests/r1/00000000000000000002.json");
        std::fs::write(&bad, b"{ half a manif").expect("w");
        // A manifest filed under the wrong version.
        let wrong = store.root().join("manifests/r1/00000000000000000003.json");
        std::fs::copy(
            store.root().join("manifests/r1/00000000000000000001.json"),
            &wrong,
        )
        .expect("cp");
        let l = store.list().expect("list");
        assert_eq!(l.routes.len(), 2);
        assert_eq!(l.routes[0].versions.len(), 1);
        assert_eq!(l.skipped.len(), 2, "{:?}", l.skipped);
        assert_eq!(l.skipped[0].path, bad);
        assert!(
            l.skipped[0].why.contains("does not parse"),
            "{}",
            l.skipped[0].why
        );
        assert!(
            l.skipped[1].why.contains("version 1"),
            "{}",
            l.skipped[1].why
        );
        // Naming the file in the error of a direct read too.
        let e = store.manifest("r1", 2).expect_err("corrupt");
        assert!(e.to_string().contains("00000000000000000002.json"), "{e}");
    }

    #[test]
    fn weights_must_be_present() {
        let tmp = tempfile::tempdir().expect("tmp");
        let m = tmp.path().join("m");
        write_model_dir(&m, "r1", &"aa".repeat(32), &[1u8; 10]);
        std::fs::write(m.join("head.safetensors"), b"other").expect("w");
        assert!(matches!(
            read_model_dir(&m),
            Err(StoreError::WeightsMissing { .. })
        ));
    }
}
