//! Verifying the chain root key → key list → manifest, and what a drone persists of it.
//!
//! A [`KeyRing`] holds the fleet's root public key and the highest key list verified so
//! far. For each signed manifest it
//! 1. verifies the key list the manifest carries against the root; a list newer than the
//!    one held (and not expired) is adopted, an equal version must be the same list, an
//!    older one is ignored;
//! 2. looks up the manifest's signing key in the list in force (a key only an older list
//!    holds is a rollback of the list; one no list holds is unknown) and verifies the
//!    manifest's signature with it.
//!
//! [`TrustState`] is what a drone keeps in its cache folder (`trust.json`, written
//! atomically): the highest key list it verified (with the root rotations it carries, see
//! [`crate::keylist`]) and, per route, the highest manifest version it verified and the one
//! it last committed. A `trust.json` that exists but cannot be used is an error
//! ([`TrustFileError`]): the follower does not start afresh, which would drop the floors.
//! A manifest below the highest verified version is a rollback and refused — the
//! registry's own rollback is a new, higher version. When an adopted list retires the key
//! that signed a route's highest version, that route's floor is dropped: a version number
//! signed by a retired (maybe stolen) key must not block the new key's versions forever.

use crate::error::{IoError, KeyListError};
use crate::keylist::{KeyListBody, SignedKeyList, TrustedRoot};
use crate::manifest::{ManifestBody, SignedManifest};
use crate::refusal::Refusal;
use ed25519_dalek::VerifyingKey;
use serde::{Deserialize, Serialize};
use skylane_core::wire::check_version;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// A verified key list and its signed form.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct HeldList {
    /// As signed (what is persisted and compared).
    pub signed: SignedKeyList,
    /// Its body.
    pub body: KeyListBody,
}

/// A newer key list was adopted.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Adopted {
    /// The version adopted.
    pub version: u64,
    /// The version held before, if any.
    pub previous: Option<u64>,
    /// Keys of the previous list that the new one no longer holds.
    pub retired: Vec<String>,
}

/// A manifest whose chain verified.
#[derive(Debug, Clone, PartialEq)]
pub struct Verified {
    /// The signed body.
    pub body: ManifestBody,
    /// The key that signed it.
    pub key_id: String,
    /// The version of the key list that authorised it.
    pub list_version: u64,
    /// The key list's expiry.
    pub list_expires_unix_s: u64,
}

/// The root key (the one reached through the root rotations followed so far) and the
/// highest key list verified so far.
#[derive(Debug, Clone)]
pub struct KeyRing {
    root: TrustedRoot,
    held: Option<HeldList>,
}

fn bad_list(e: KeyListError) -> Refusal {
    Refusal::BadKeyList(e.to_string())
}

impl KeyRing {
    /// A ring holding only the root key (the trust anchor, `root.pub`).
    pub fn new(root: VerifyingKey) -> Self {
        Self {
            root: TrustedRoot::anchor(root),
            held: None,
        }
    }

    /// The root key in force (the anchor, or the last root rotated to).
    pub fn root(&self) -> &VerifyingKey {
        &self.root.key
    }

    /// The root in force with its version (known once a list verified).
    pub fn trusted_root(&self) -> TrustedRoot {
        self.root
    }

    /// The key list in force, if any.
    pub fn held(&self) -> Option<&HeldList> {
        self.held.as_ref()
    }

    /// Verifies `list` against the root and holds it if it is newer than the one held
    /// (without expiry check: for restoring persisted state).
    pub fn restore(&mut self, list: &SignedKeyList) -> Result<(), KeyListError> {
        let (body, root) = list.verify_from(self.root)?;
        if self
            .held
            .as_ref()
            .is_none_or(|h| body.version > h.body.version)
        {
            self.root = root;
            self.held = Some(HeldList {
                signed: list.clone(),
                body,
            });
        }
        Ok(())
    }

    /// Verifies the chain of `m` (see the module doc). With `now` (Unix seconds), an
    /// expired list is refused; without, expiry is not checked (the registry serves what
    /// it has and lets drones decide). Returns whether a newer list was adopted (also when
    /// the manifest itself is then refused: the list verified on its own) and the outcome.
    pub fn verify(
        &mut self,
        m: &SignedManifest,
        now: Option<u64>,
    ) -> (Option<Adopted>, Result<Verified, Refusal>) {
        let (offered, offered_root) = match m.key_list.verify_from(self.root) {
            Ok(b) => b,
            Err(e) => return (None, Err(bad_list(e))),
        };
        let expired = |b: &KeyListBody| now.is_some_and(|n| b.is_expired(n));
        let mut adopted = None;
        let mut older: Option<KeyListBody> = None;
        match &self.held {
            Some(h) if offered.version == h.body.version => {
                if m.key_list.body != h.signed.body {
                    return (
                        None,
                        Err(Refusal::BadKeyList(format!(
                            "two different key lists both claim version {}",
                            offered.version
                        ))),
                    );
                }
            }
            Some(h) if offered.version < h.body.version => older = Some(offered),
            _ => {
                if expired(&offered) {
                    return (
                        None,
                        Err(Refusal::ExpiredKeyList {
                            version: offered.version,
                            expired_unix_s: offered.expires_unix_s,
                        }),
                    );
                }
                let previous = self.held.as_ref().map(|h| h.body.version);
                let retired = self
                    .held
                    .as_ref()
                    .map(|h| {
                        h.body
                            .keys
                            .iter()
                            .filter(|k| !offered.holds(&k.key_id))
                            .map(|k| k.key_id.clone())
                            .collect()
                    })
                    .unwrap_or_default();
                adopted = Some(Adopted {
                    version: offered.version,
                    previous,
                    retired,
                });
                // A newer list signed through a root rotation: from now on only the new root.
                self.root = offered_root;
                self.held = Some(HeldList {
                    signed: m.key_list.clone(),
                    body: offered,
                });
            }
        }
        let Some(list) = self.held.as_ref().map(|h| &h.body) else {
            // Unreachable: a list is held after the match above.
            return (adopted, Err(Refusal::BadKeyList("no key list".into())));
        };
        if expired(list) {
            return (
                adopted,
                Err(Refusal::ExpiredKeyList {
                    version: list.version,
                    expired_unix_s: list.expires_unix_s,
                }),
            );
        }
        if list.key(&m.key_id).is_none() {
            let refusal = match &older {
                Some(o) if o.holds(&m.key_id) => Refusal::KeyListRollback {
                    offered: o.version,
                    held: list.version,
                },
                _ => Refusal::UnknownKey {
                    key_id: m.key_id.clone(),
                    list_version: list.version,
                },
            };
            return (adopted, Err(refusal));
        }
        let result = m
            .verify_with_list(list)
            .map(|body| Verified {
                body,
                key_id: m.key_id.clone(),
                list_version: list.version,
                list_expires_unix_s: list.expires_unix_s,
            })
            .map_err(|e| match e {
                crate::error::ManifestError::BadSignature(s) => Refusal::BadSignature(s),
                other => Refusal::Malformed(other.to_string()),
            });
        (adopted, result)
    }
}

/// Format version of [`TrustState`]'s file.
pub const TRUST_STATE_VERSION: u32 = 1;
/// File name of the persisted trust state in a drone's cache folder.
pub const TRUST_FILE: &str = "trust.json";

/// The highest version of a route verified so far.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Floor {
    /// The version.
    pub version: u64,
    /// [`SignedManifest::body_digest`] of that version's manifest.
    pub body_sha256: String,
    /// The key that signed it.
    pub key_id: String,
}

/// What a drone persists: the highest key list and, per route, the highest version
/// verified and the version it last committed (installed).
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrustState {
    /// Always [`TRUST_STATE_VERSION`] in a written file.
    pub format_version: u32,
    /// The highest key list verified (with the root rotations it carries).
    pub key_list: Option<SignedKeyList>,
    /// Route → its floor.
    pub routes: BTreeMap<String, Floor>,
    /// Route → the manifest the drone last committed as its last good model: the one
    /// version below the floor a restart may still boot (a newer one verified, raised the
    /// floor, and then did not load).
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub committed: BTreeMap<String, Floor>,
}

/// How the persisted trust state was found at start.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Loaded {
    /// Read and verified.
    Ok,
    /// No file yet.
    Missing,
}

/// A trust state file that exists but cannot be used: the follower stops rather than
/// start afresh, which would silently drop its rollback floors.
#[derive(Debug, thiserror::Error)]
#[error("{path}: {why}; the follower will not start on it, as starting afresh would drop its rollback floors (a damaged disk, or a drone re-provisioned for another fleet: inspect it, then move it away to start afresh)")]
pub struct TrustFileError {
    /// The file.
    pub path: PathBuf,
    /// What is wrong with it.
    pub why: String,
}

impl TrustState {
    /// Loads `dir/trust.json` into a ring for `root`. No file: an empty state. A file that
    /// cannot be read, does not parse or whose key list does not verify against `root` is
    /// an error naming it (never a silent fresh start).
    pub fn load(dir: &Path, root: VerifyingKey) -> Result<(Self, KeyRing, Loaded), TrustFileError> {
        let path = dir.join(TRUST_FILE);
        let mut ring = KeyRing::new(root);
        let err = |why: String| TrustFileError {
            path: path.clone(),
            why,
        };
        let bytes = match std::fs::read(&path) {
            Ok(b) => b,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
                return Ok((Self::default(), ring, Loaded::Missing))
            }
            Err(e) => return Err(err(format!("unreadable: {e}"))),
        };
        let state: TrustState =
            serde_json::from_slice(&bytes).map_err(|e| err(format!("does not parse: {e}")))?;
        check_version("trust state", state.format_version, TRUST_STATE_VERSION)
            .map_err(|e| err(e.to_string()))?;
        if let Some(l) = &state.key_list {
            ring.restore(l).map_err(|e| {
                err(format!(
                    "its key list does not verify against this drone's root key: {e}"
                ))
            })?;
        }
        Ok((state, ring, Loaded::Ok))
    }

    /// Records `m` (route, version, digest, key) as the manifest committed last.
    pub fn commit(&mut self, m: &SignedManifest, body: &ManifestBody, key_id: &str) {
        self.committed.insert(
            body.route.clone(),
            Floor {
                version: body.version,
                body_sha256: m.body_digest(),
                key_id: key_id.to_string(),
            },
        );
    }

    /// True when `m` is exactly the manifest last committed for its route.
    pub fn is_committed(&self, m: &SignedManifest, route: &str) -> bool {
        self.committed
            .get(route)
            .is_some_and(|f| f.body_sha256 == m.body_digest())
    }

    /// Writes the state to `dir/trust.json` atomically, with `ring`'s list.
    pub fn save(&mut self, dir: &Path, ring: &KeyRing) -> Result<(), IoError> {
        self.format_version = TRUST_STATE_VERSION;
        self.key_list = ring.held().map(|h| h.signed.clone());
        let json = serde_json::to_vec_pretty(self)
            .map_err(|e| IoError::new("serialise", dir.join(TRUST_FILE), e.into()))?;
        crate::fsutil::write_atomic(&dir.join(TRUST_FILE), &json)
    }

    /// Applies an adopted list: drops the floors of routes whose highest version was signed
    /// by a key the list retired. Returns those routes.
    pub fn apply(&mut self, adopted: &Adopted) -> Vec<String> {
        let dropped: Vec<String> = self
            .routes
            .iter()
            .filter(|(_, f)| adopted.retired.contains(&f.key_id))
            .map(|(r, _)| r.clone())
            .collect();
        for r in &dropped {
            self.routes.remove(r);
        }
        dropped
    }

    /// Checks `v` (its chain verified) against the route's floor: `Ok(true)` when it is
    /// above (raise the floor), `Ok(false)` when it is the floor itself, a refusal when
    /// below or when the same version came with other content.
    pub fn check_floor(&self, m: &SignedManifest, v: &Verified) -> Result<bool, Refusal> {
        match self.routes.get(&v.body.route) {
            None => Ok(true),
            Some(f) if v.body.version > f.version => Ok(true),
            Some(f) if v.body.version < f.version => Err(Refusal::Rollback {
                offered: v.body.version,
                held: f.version,
            }),
            Some(f) if f.body_sha256 == m.body_digest() => Ok(false),
            Some(f) => Err(Refusal::VersionConflict(f.version)),
        }
    }

    /// Raises the route's floor to `v`.
    pub fn raise(&mut self, m: &SignedManifest, v: &Verified) {
        self.routes.insert(
            v.body.route.clone(),
            Floor {
                version: v.body.version,
                body_sha256: m.body_digest(),
                key_id: v.key_id.clone(),
            },
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::keylist::tests::list_of;
    use crate::manifest::tests::{body, signer};
    use crate::signing::Signer;
    use ed25519_dalek::SigningKey;

    fn manifest(s: &Signer, version: u64) -> SignedManifest {
        SignedManifest::sign(&ManifestBody { version, ..body() }, s).expect("sign")
    }

    #[test]
    fn rotation_retirement_other_root_expiry_and_list_rollback() {
        // Times from now on (a signer refuses a list that expired in real time).
        let t0 = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .expect("clock")
            .as_secs();
        let root = SigningKey::from_bytes(&[10u8; 32]);
        let k1 = signer(&root, 1, 1, t0 + 1000);
        let mut ring = KeyRing::new(root.verifying_key());
        let (a, r) = ring.verify(&manifest(&k1, 1), Some(t0 + 10));
        assert_eq!(a.expect("adopted").version, 1);
        assert_eq!(r.expect("k1 v1").key_id, k1.key_id);
        // Rotated: list 2 holds only k2. Its manifests are accepted, and list 2 adopted.
        let k2 = signer(&root, 2, 2, t0 + 1000);
        let (a, r) = ring.verify(&manifest(&k2, 2), Some(t0 + 10));
        let a = a.expect("adopted 2");
        assert_eq!((a.version, a.previous), (2, Some(1)));
        assert_eq!(a.retired, vec![k1.key_id.clone()]);
        assert_eq!(r.expect("k2").list_version, 2);
        // The retired key, carrying list 1: a rollback of the list.
        let (a, r) = ring.verify(&manifest(&k1, 3), Some(t0 + 10));
        assert!(a.is_none());
        assert!(
            matches!(
                r,
                Err(Refusal::KeyListRollback {
                    offered: 1,
                    held: 2
                })
            ),
            "{r:?}"
        );
        // The retired key, carrying the current list: unknown.
        let mut forged = manifest(&k1, 3);
        forged.key_list = k2.key_list.clone();
        let (_, r) = ring.verify(&forged, Some(t0 + 10));
        assert_eq!(r.expect_err("retired").kind(), "unknown_key");
        // A list signed by another root.
        let other_root = SigningKey::from_bytes(&[11u8; 32]);
        let stranger = signer(&other_root, 5, 9, t0 + 1000);
        let (_, r) = ring.verify(&manifest(&stranger, 4), Some(t0 + 10));
        assert_eq!(r.expect_err("other root").kind(), "bad_key_list");
        // A newer list that has expired is not adopted; the held one stays.
        let k3 = signer(&root, 3, 3, t0 + 5);
        let (a, r) = ring.verify(&manifest(&k3, 4), Some(t0 + 10));
        assert!(a.is_none());
        assert_eq!(r.expect_err("expired").kind(), "expired_key_list");
        assert_eq!(ring.held().expect("held").body.version, 2);
        // Two different lists claiming the same version.
        let mut conflict = manifest(&k2, 5);
        conflict.key_list = list_of(&root, 2, t0 + 999, &[&k2.key]);
        let (_, r) = ring.verify(&conflict, Some(t0 + 10));
        assert_eq!(r.expect_err("conflict").kind(), "bad_key_list");
        // The held list expires: nothing new verifies, but without a clock it does.
        let (_, r) = ring.verify(&manifest(&k2, 6), Some(t0 + 1000));
        assert_eq!(r.expect_err("held expired").kind(), "expired_key_list");
        assert!(ring.verify(&manifest(&k2, 6), None).1.is_ok());
        // A forged signature with a genuine list.
        let mut bad = manifest(&k2, 7);
        bad.signature = manifest(&k2, 8).signature;
        assert_eq!(
            ring.verify(&bad, Some(t0 + 10)).1.expect_err("sig").kind(),
            "bad_signature"
        );
    }

    #[test]
    fn floors_persist_and_reset_when_their_key_retires() {
        let d = tempfile::tempdir().expect("tmp");
        let root = SigningKey::from_bytes(&[20u8; 32]);
        let k1 = signer(&root, 1, 1, u64::MAX);
        let (mut st, mut ring, loaded) =
            TrustState::load(d.path(), root.verifying_key()).expect("load");
        assert_eq!(loaded, Loaded::Missing);
        let m5 = manifest(&k1, 5);
        let v5 = ring.verify(&m5, Some(1)).1.expect("v5");
        assert_eq!(st.check_floor(&m5, &v5), Ok(true));
        st.raise(&m5, &v5);
        assert_eq!(st.check_floor(&m5, &v5), Ok(false));
        st.save(d.path(), &ring).expect("save");
        // Survives a restart.
        let (st, mut ring, loaded) =
            TrustState::load(d.path(), root.verifying_key()).expect("load");
        assert_eq!(loaded, Loaded::Ok);
        assert_eq!(ring.held().expect("list").body.version, 1);
        let m4 = manifest(&k1, 4);
        let v4 = ring.verify(&m4, Some(1)).1.expect("v4");
        assert_eq!(
            st.check_floor(&m4, &v4),
            Err(Refusal::Rollback {
                offered: 4,
                held: 5
            })
        );
        let mut other5 = manifest(&k1, 5);
        other5.body = other5
            .body
            .replace("\"chunk_size\":300", "\"chunk_size\":301");
        let other5 = SignedManifest::sign(&other5.body_unverified().expect("b"), &k1).expect("s");
        let vo = ring.verify(&other5, Some(1)).1.expect("other 5");
        assert_eq!(
            st.check_floor(&other5, &vo),
            Err(Refusal::VersionConflict(5))
        );
        // Rotation retires k1: the floor it signed is dropped.
        let mut st = st;
        let k2 = signer(&root, 2, 2, u64::MAX);
        let (a, _) = ring.verify(&manifest(&k2, 1), Some(1));
        assert_eq!(st.apply(&a.expect("adopted")), vec!["r1".to_string()]);
        assert!(st.routes.is_empty());
        // Another root's file: an error naming it, the file left as it is.
        st.save(d.path(), &ring).expect("save");
        let kept = std::fs::read(d.path().join(TRUST_FILE)).expect("read");
        let e = TrustState::load(
            d.path(),
            SigningKey::from_bytes(&[21u8; 32]).verifying_key(),
        )
        .expect_err("another root");
        assert!(
            e.to_string().contains("trust.json") && e.to_string().contains("root"),
            "{e}"
        );
        assert_eq!(
            std::fs::read(d.path().join(TRUST_FILE)).expect("read"),
            kept
        );
    }

    #[test]
    fn a_corrupt_trust_file_stops_the_follower_and_keeps_its_floors() {
        let d = tempfile::tempdir().expect("tmp");
        let root = SigningKey::from_bytes(&[22u8; 32]);
        let k1 = signer(&root, 1, 1, u64::MAX);
        let (mut st, mut ring, _) = TrustState::load(d.path(), root.verifying_key()).expect("load");
        let m = manifest(&k1, 9);
        let v = ring.verify(&m, Some(1)).1.expect("v9");
        st.raise(&m, &v);
        st.save(d.path(), &ring).expect("save");
        let good = std::fs::read(d.path().join(TRUST_FILE)).expect("read");
        for (bad, what) in [
            (good[..good.len() / 2].to_vec(), "parse"),
            (b"{ not json".to_vec(), "parse"),
            (
                String::from_utf8_lossy(&good)
                    .replace("\"format_version\": 1", "\"format_version\": 7")
                    .into_bytes(),
                "version",
            ),
        ] {
            std::fs::write(d.path().join(TRUST_FILE), &bad).expect("w");
            let e = TrustState::load(d.path(), root.verifying_key()).expect_err(what);
            let text = e.to_string();
            assert!(
                text.contains(what) && text.contains("floors"),
                "{what}: {text}"
            );
            // Nothing moved, nothing reset: the file is still there as it was.
            assert_eq!(std::fs::read(d.path().join(TRUST_FILE)).expect("read"), bad);
        }
        // Repaired: the floor is still there.
        std::fs::write(d.path().join(TRUST_FILE), &good).expect("w");
        let (st, _, _) = TrustState::load(d.path(), root.verifying_key()).expect("load");
        assert_eq!(st.routes["r1"].version, 9);
    }

    #[test]
    fn drones_follow_two_root_rotations_and_refuse_a_chain_with_a_gap() {
        use crate::keylist::{SignedRoot, TrustedRoot};
        let root1 = SigningKey::from_bytes(&[50u8; 32]);
        let root2 = SigningKey::from_bytes(&[51u8; 32]);
        let root3 = SigningKey::from_bytes(&[52u8; 32]);
        let l12 = SignedRoot::sign(2, &root1, &root2, 1).expect("1→2");
        let l23 = SignedRoot::sign(3, &root2, &root3, 2).expect("2→3");
        // Lists signed by each root, carrying the chain so far.
        let k1 = signer(&root1, 1, 1, u64::MAX);
        let with_chain = |root: &SigningKey, version: u64, seed: u8, chain: &[&SignedRoot]| {
            let key = SigningKey::from_bytes(&[seed; 32]);
            let mut list = crate::keylist::tests::list_of(root, version, u64::MAX, &[&key]);
            list.root_chain = chain.iter().map(|l| (*l).clone()).collect();
            Signer::new(key, list, &root1.verifying_key()).expect("signer through the chain")
        };
        let k2 = with_chain(&root2, 2, 2, &[&l12]);
        let k3 = with_chain(&root3, 3, 3, &[&l12, &l23]);
        let mut ring = KeyRing::new(root1.verifying_key());
        assert!(ring.verify(&manifest(&k1, 1), Some(1)).1.is_ok());
        // First rotation, then the second: followed.
        assert!(ring.verify(&manifest(&k2, 2), Some(1)).1.is_ok());
        assert_eq!(ring.root(), &root2.verifying_key());
        assert!(ring.verify(&manifest(&k3, 3), Some(1)).1.is_ok());
        assert_eq!(ring.root(), &root3.verifying_key());
        assert_eq!(ring.trusted_root().version, Some(3));
        // Once moved on, a list signed by an older root is refused.
        let k1b = signer(&root1, 4, 4, u64::MAX);
        assert_eq!(
            ring.verify(&manifest(&k1b, 4), Some(1))
                .1
                .expect_err("old root")
                .kind(),
            "bad_key_list"
        );
        // A drone that held only root 1 and is offered list 3 with the chain 1→3 missing
        // its middle link: refused, and it keeps root 1.
        let gap = with_chain_unchecked(&root3, 3, 3, &[&l23]);
        let mut fresh = KeyRing::new(root1.verifying_key());
        let (_, r) = fresh.verify(&manifest(&gap, 3), Some(1));
        let why = r.expect_err("gap").to_string();
        assert!(
            why.contains("gap") && why.contains("version 1") && why.contains("version 3"),
            "{why}"
        );
        assert_eq!(fresh.root(), &root1.verifying_key());
        // A link not signed by the root it replaces.
        let forged = SignedRoot::sign(2, &root3, &root2, 1).expect("forged");
        assert!(crate::keylist::follow_chain(
            TrustedRoot::anchor(root1.verifying_key()),
            &[forged]
        )
        .expect_err("forged link")
        .to_string()
        .contains("not signed by the root it replaces"));
        // A drone given root 2 as its anchor finds its place in the chain.
        let at2 = crate::keylist::follow_chain(
            TrustedRoot::anchor(root2.verifying_key()),
            &[l12.clone(), l23.clone()],
        )
        .expect("from root 2");
        assert_eq!((at2.key, at2.version), (root3.verifying_key(), Some(3)));
        // The rotations survive a restart (the held list carries its chain).
        let d = tempfile::tempdir().expect("tmp");
        let mut st = TrustState::default();
        st.save(d.path(), &ring).expect("save");
        let (_, again, _) = TrustState::load(d.path(), root1.verifying_key()).expect("load");
        assert_eq!(again.root(), &root3.verifying_key());
    }

    /// A signer whose list (signed by `root`) carries `chain`, not checked against an anchor.
    fn with_chain_unchecked(
        root: &SigningKey,
        version: u64,
        seed: u8,
        chain: &[&crate::keylist::SignedRoot],
    ) -> Signer {
        let key = SigningKey::from_bytes(&[seed; 32]);
        let mut list = crate::keylist::tests::list_of(root, version, u64::MAX, &[&key]);
        list.root_chain = chain.iter().map(|l| (*l).clone()).collect();
        Signer::new(key, list, &root.verifying_key()).expect("signer")
    }

    #[test]
    fn a_threshold_list_needs_k_distinct_listed_signatures() {
        let root = SigningKey::from_bytes(&[60u8; 32]);
        let (a, b, c) = (
            SigningKey::from_bytes(&[61u8; 32]),
            SigningKey::from_bytes(&[62u8; 32]),
            SigningKey::from_bytes(&[63u8; 32]),
        );
        let mut list = crate::keylist::tests::list_of(&root, 1, u64::MAX, &[&a, &b]);
        let mut body: KeyListBody = serde_json::from_str(&list.body).expect("body");
        body.threshold = 2;
        list = SignedKeyList::sign(&body, &root).expect("sign");
        let sa = Signer::new(a, list.clone(), &root.verifying_key()).expect("a");
        let sb = Signer::new(b, list.clone(), &root.verifying_key()).expect("b");
        // One signature of two: refused.
        let mut m = manifest(&sa, 1);
        let mut ring = KeyRing::new(root.verifying_key());
        let why = ring.verify(&m, Some(1)).1.expect_err("1 of 2").to_string();
        assert!(why.contains("1 of the 2"), "{why}");
        // The same key twice, or a key the list does not hold, does not count.
        m.cosign(&sa);
        let stranger_list = crate::keylist::tests::list_of(&root, 1, u64::MAX, &[&c]);
        let sc = Signer::new(c, stranger_list, &root.verifying_key()).expect("c");
        m.cosign(&sc);
        assert!(ring.verify(&m, Some(1)).1.is_err());
        // A cosignature over other bytes does not count.
        let mut other = manifest(&sb, 2);
        let mut forged = m.clone();
        other.cosign(&sa);
        forged.cosignatures.push(crate::manifest::Cosignature {
            key_id: sb.key_id.clone(),
            signature: other.signature.clone(),
        });
        assert!(ring.verify(&forged, Some(1)).1.is_err());
        // Two distinct listed keys: accepted.
        m.cosign(&sb);
        assert!(
            ring.verify(&m, Some(1)).1.is_ok(),
            "{:?}",
            ring.verify(&m, Some(1)).1
        );
        // A list asking for more signatures than it holds keys is itself refused.
        body.threshold = 3;
        let bad = SignedKeyList::sign(&body, &root).expect("sign");
        assert!(bad
            .verify(&root.verifying_key())
            .expect_err("3 of 2")
            .to_string()
            .contains("3 signatures"));
    }
}
