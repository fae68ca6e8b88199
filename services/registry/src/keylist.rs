//! The fleet's list of registry signing keys, signed by the offline root key.
//!
//! Two levels of keys, as in The Update Framework: the **root** key (kept offline; it signs
//! only this list) and the online **signing** keys the list names (they sign manifests).
//! Drones hold only the root's public key. Every signed manifest carries the key list
//! that authorises its signer; a drone accepts a list only when the root signed it, it has
//! not expired and its version is not older than the highest it verified before (which it
//! persists). Rotating a signing key is issuing a new list (a higher version) without the
//! old key: from then on the old key's manifests are refused.
//!
//! The signed bytes are [`KEY_LIST_CONTEXT`] followed by the body's JSON exactly as it was
//! written; the body travels as that string (as manifests do, see [`crate::manifest`]).
//!
//! **Root rotation** (TUF's root chain): `skylane keys rotate-root` makes a new root key and
//! a [`SignedRoot`] link (root version N+1, its public key) signed by the old root *and* the
//! new one; the key list, re-signed by the new root, carries every link since the first root
//! ([`SignedKeyList::root_chain`]). A verifier holding root version N follows the links
//! N+1, N+2, ... in order, each verified by the root before it; a chain that skips a version
//! is refused ([`KeyListError::RootChainGap`]), and once a verifier has moved on, lists signed
//! by an older root no longer verify. **Threshold**: a list may ask that `threshold` of its
//! keys sign each manifest (k of n; default 1).

use crate::error::KeyListError;
use crate::signing::key_id;
use ed25519_dalek::{Signature, Signer, SigningKey, VerifyingKey};
use serde::{Deserialize, Serialize};
use skylane_core::wire::check_version;

/// Format version of [`SignedKeyList`] and [`KeyListBody`].
pub const KEY_LIST_FORMAT_VERSION: u32 = 1;
/// Domain-separation prefix of every key-list signature (never valid as a manifest's).
pub const KEY_LIST_CONTEXT: &[u8] = b"skylane signed key list v1\n";
/// Format version of [`SignedRoot`] and [`RootBody`].
pub const ROOT_FORMAT_VERSION: u32 = 1;
/// Domain-separation prefix of every root-rotation signature.
pub const ROOT_CONTEXT: &[u8] = b"skylane signed root rotation v1\n";
/// The version of the fleet's first root key (the one `keys init` made); links start above.
pub const FIRST_ROOT_VERSION: u64 = 1;

fn one() -> u32 {
    1
}

fn is_one(v: &u32) -> bool {
    *v == 1
}

/// One signing key of the list.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ListedKey {
    /// [`key_id`] of the key (what a manifest names its signer by).
    pub key_id: String,
    /// The ed25519 public key, 32 bytes as hex.
    pub public_key: String,
}

/// What the root says: which keys may sign manifests, until when.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct KeyListBody {
    /// Always [`KEY_LIST_FORMAT_VERSION`].
    pub format_version: u32,
    /// List version, from 1, one more at every rotation; drones refuse an older one.
    pub version: u64,
    /// When the root signed it, seconds since the Unix epoch.
    pub issued_unix_s: u64,
    /// After this (seconds since the Unix epoch) the list is void and so is every manifest
    /// it authorises: drones take no new model until a fresh list arrives.
    pub expires_unix_s: u64,
    /// The signing keys in force.
    pub keys: Vec<ListedKey>,
    /// How many of `keys` must sign each manifest (k of n; 1 when absent).
    #[serde(default = "one", skip_serializing_if = "is_one")]
    pub threshold: u32,
}

impl KeyListBody {
    /// The public key listed under `id`, if any (and well-formed).
    pub fn key(&self, id: &str) -> Option<VerifyingKey> {
        let k = self.keys.iter().find(|k| k.key_id == id)?;
        let bytes: [u8; 32] = hex::decode(&k.public_key).ok()?.try_into().ok()?;
        VerifyingKey::from_bytes(&bytes).ok()
    }

    /// True when it holds a key with this id.
    pub fn holds(&self, id: &str) -> bool {
        self.keys.iter().any(|k| k.key_id == id)
    }

    /// True once `now_unix_s` has reached the expiry.
    pub fn is_expired(&self, now_unix_s: u64) -> bool {
        now_unix_s >= self.expires_unix_s
    }
}

/// A key list with the root's signature.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SignedKeyList {
    /// Always [`KEY_LIST_FORMAT_VERSION`].
    pub format_version: u32,
    /// [`key_id`] of the root key that signed it (informative; the signature decides).
    pub root_key_id: String,
    /// The body, as the exact JSON text that was signed.
    pub body: String,
    /// ed25519 signature over `KEY_LIST_CONTEXT || body`, hex.
    pub signature: String,
    /// Every root rotation since the first root, oldest first (empty before the first
    /// rotation); not covered by `signature`: each link carries its own.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub root_chain: Vec<SignedRoot>,
}

/// What a root rotation says: from this version on, this key is the fleet's root.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RootBody {
    /// Always [`ROOT_FORMAT_VERSION`].
    pub format_version: u32,
    /// Root version, [`FIRST_ROOT_VERSION`] + 1 at the first rotation, one more at each.
    pub version: u64,
    /// The new root's ed25519 public key, hex.
    pub public_key: String,
    /// [`key_id`] of the root it replaces.
    pub previous_key_id: String,
    /// When it was signed, seconds since the Unix epoch.
    pub issued_unix_s: u64,
}

/// A root rotation, signed by the root it replaces and by the new root itself.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SignedRoot {
    /// The body, as the exact JSON text that was signed.
    pub body: String,
    /// The previous root's ed25519 signature over `ROOT_CONTEXT || body`, hex.
    pub by_previous: String,
    /// The new root's signature over the same bytes, hex (it holds its secret).
    pub by_new: String,
}

fn root_bytes(body: &str) -> Vec<u8> {
    let mut m = ROOT_CONTEXT.to_vec();
    m.extend_from_slice(body.as_bytes());
    m
}

fn sig_of(hex_sig: &str) -> Option<Signature> {
    let b: [u8; 64] = hex::decode(hex_sig).ok()?.try_into().ok()?;
    Some(Signature::from_bytes(&b))
}

impl SignedRoot {
    /// Signs a rotation to `new` (root version `version`) with the previous root and `new`.
    pub fn sign(
        version: u64,
        previous: &SigningKey,
        new: &SigningKey,
        issued_unix_s: u64,
    ) -> Result<Self, KeyListError> {
        let body = RootBody {
            format_version: ROOT_FORMAT_VERSION,
            version,
            public_key: hex::encode(new.verifying_key().to_bytes()),
            previous_key_id: key_id(&previous.verifying_key()),
            issued_unix_s,
        };
        let text =
            serde_json::to_string(&body).map_err(|e| KeyListError::Serialise(e.to_string()))?;
        let m = root_bytes(&text);
        Ok(Self {
            by_previous: hex::encode(previous.sign(&m).to_bytes()),
            by_new: hex::encode(new.sign(&m).to_bytes()),
            body: text,
        })
    }

    /// The body, without checking the signatures.
    pub fn body_unverified(&self) -> Result<RootBody, KeyListError> {
        let b: RootBody =
            serde_json::from_str(&self.body).map_err(|e| KeyListError::BadRoot(e.to_string()))?;
        check_version("root rotation", b.format_version, ROOT_FORMAT_VERSION)?;
        Ok(b)
    }

    /// Verifies it against the root it replaces; returns its body and the new root key.
    pub fn verify(
        &self,
        previous: &VerifyingKey,
    ) -> Result<(RootBody, VerifyingKey), KeyListError> {
        let b = self.body_unverified()?;
        let new: [u8; 32] = hex::decode(&b.public_key)
            .ok()
            .and_then(|k| k.try_into().ok())
            .ok_or_else(|| {
                KeyListError::BadRoot(format!(
                    "version {}: public key is not 32 hex bytes",
                    b.version
                ))
            })?;
        let new = VerifyingKey::from_bytes(&new).map_err(|_| {
            KeyListError::BadRoot(format!("version {}: not an ed25519 key", b.version))
        })?;
        let m = root_bytes(&self.body);
        let ok =
            |k: &VerifyingKey, s: &str| sig_of(s).is_some_and(|s| k.verify_strict(&m, &s).is_ok());
        if !ok(previous, &self.by_previous) {
            return Err(KeyListError::BadRoot(format!(
                "version {}: not signed by the root it replaces ({})",
                b.version,
                key_id(previous)
            )));
        }
        if !ok(&new, &self.by_new) {
            return Err(KeyListError::BadRoot(format!(
                "version {}: not signed by its own new key",
                b.version
            )));
        }
        Ok((b, new))
    }
}

/// A root key a verifier trusts, with its version in the chain once known (a verifier
/// that starts from `root.pub` alone learns it from the chain).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TrustedRoot {
    /// The root's public key.
    pub key: VerifyingKey,
    /// Its root version, when known.
    pub version: Option<u64>,
}

impl TrustedRoot {
    /// The trust anchor a drone was given (`root.pub`), version not known yet.
    pub fn anchor(key: VerifyingKey) -> Self {
        Self { key, version: None }
    }
}

/// Follows `chain` from `from`: each link above the root held must be the next version,
/// signed by the root before it. Returns the root reached. A root given without its version
/// is the chain's link holding that key, else the first root.
pub fn follow_chain(from: TrustedRoot, chain: &[SignedRoot]) -> Result<TrustedRoot, KeyListError> {
    let links: Vec<(RootBody, &SignedRoot)> = chain
        .iter()
        .map(|l| l.body_unverified().map(|b| (b, l)))
        .collect::<Result<_, KeyListError>>()?;
    let held_hex = hex::encode(from.key.to_bytes());
    let mut version = from.version.unwrap_or_else(|| {
        links
            .iter()
            .find(|(b, _)| b.public_key == held_hex)
            .map_or(FIRST_ROOT_VERSION, |(b, _)| b.version)
    });
    let mut key = from.key;
    let mut last = 0;
    for (b, link) in links {
        if b.version <= last {
            return Err(KeyListError::BadRoot(format!(
                "the chain is not in ascending order (version {} after {last})",
                b.version
            )));
        }
        last = b.version;
        if b.version <= version {
            if b.version == version && b.public_key != hex::encode(key.to_bytes()) {
                return Err(KeyListError::RootConflict(version));
            }
            continue;
        }
        if b.version != version + 1 {
            return Err(KeyListError::RootChainGap {
                held: version,
                next: b.version,
            });
        }
        let (_, next) = link.verify(&key)?;
        key = next;
        version = b.version;
    }
    Ok(TrustedRoot {
        key,
        version: Some(version),
    })
}

fn signed_bytes(body: &str) -> Vec<u8> {
    let mut m = KEY_LIST_CONTEXT.to_vec();
    m.extend_from_slice(body.as_bytes());
    m
}

impl SignedKeyList {
    /// Signs `body` with the root's secret key.
    pub fn sign(body: &KeyListBody, root: &SigningKey) -> Result<Self, KeyListError> {
        let text =
            serde_json::to_string(body).map_err(|e| KeyListError::Serialise(e.to_string()))?;
        Ok(Self {
            format_version: KEY_LIST_FORMAT_VERSION,
            root_key_id: key_id(&root.verifying_key()),
            signature: hex::encode(root.sign(&signed_bytes(&text)).to_bytes()),
            body: text,
            root_chain: Vec::new(),
        })
    }

    /// Checks the format version and the signature of the root reached from the trust
    /// anchor `root` through [`Self::root_chain`]; returns the body. Expiry and version
    /// order are the caller's (see [`crate::trust`]).
    pub fn verify(&self, root: &VerifyingKey) -> Result<KeyListBody, KeyListError> {
        self.verify_from(TrustedRoot::anchor(*root)).map(|(b, _)| b)
    }

    /// [`Self::verify`] from a root held (a verifier that followed rotations before):
    /// returns the body and the root that signed it.
    pub fn verify_from(
        &self,
        held: TrustedRoot,
    ) -> Result<(KeyListBody, TrustedRoot), KeyListError> {
        let reached = follow_chain(held, &self.root_chain)?;
        let body = self.verify_signed_by(&reached.key)?;
        Ok((body, reached))
    }

    fn verify_signed_by(&self, root: &VerifyingKey) -> Result<KeyListBody, KeyListError> {
        check_version("key list", self.format_version, KEY_LIST_FORMAT_VERSION)?;
        let sig: [u8; 64] = hex::decode(&self.signature)
            .ok()
            .and_then(|b| b.try_into().ok())
            .ok_or_else(|| KeyListError::BadSignature("not 64 hex bytes".into()))?;
        root.verify_strict(&signed_bytes(&self.body), &Signature::from_bytes(&sig))
            .map_err(|_| {
                KeyListError::BadSignature(format!(
                    "not signed by the fleet's root key {} (it names root {})",
                    key_id(root),
                    self.root_key_id
                ))
            })?;
        let body: KeyListBody =
            serde_json::from_str(&self.body).map_err(|e| KeyListError::Parse(e.to_string()))?;
        check_version(
            "key list body",
            body.format_version,
            KEY_LIST_FORMAT_VERSION,
        )?;
        if body.threshold == 0 || body.threshold as usize > body.keys.len() {
            return Err(KeyListError::BadThreshold {
                version: body.version,
                threshold: body.threshold,
                keys: body.keys.len(),
            });
        }
        Ok(body)
    }

    /// JSON text of the signed list.
    pub fn to_json(&self) -> Result<String, KeyListError> {
        serde_json::to_string_pretty(self).map_err(|e| KeyListError::Serialise(e.to_string()))
    }

    /// Parses a signed list from JSON bytes.
    pub fn from_json(bytes: &[u8]) -> Result<Self, KeyListError> {
        serde_json::from_slice(bytes).map_err(|e| KeyListError::Parse(e.to_string()))
    }
}

/// A list entry for `key`.
pub fn listed(key: &VerifyingKey) -> ListedKey {
    ListedKey {
        key_id: key_id(key),
        public_key: hex::encode(key.to_bytes()),
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// A list of `keys`, version `version`, valid until `expires`, signed by `root`.
    pub fn list_of(
        root: &SigningKey,
        version: u64,
        expires: u64,
        keys: &[&SigningKey],
    ) -> SignedKeyList {
        SignedKeyList::sign(
            &KeyListBody {
                format_version: KEY_LIST_FORMAT_VERSION,
                version,
                issued_unix_s: 1,
                expires_unix_s: expires,
                keys: keys.iter().map(|k| listed(&k.verifying_key())).collect(),
                threshold: 1,
            },
            root,
        )
        .expect("sign list")
    }

    #[test]
    fn root_signature_decides() {
        let root = SigningKey::from_bytes(&[1u8; 32]);
        let other_root = SigningKey::from_bytes(&[2u8; 32]);
        let k = SigningKey::from_bytes(&[3u8; 32]);
        let l = list_of(&root, 4, 100, &[&k]);
        let back = SignedKeyList::from_json(l.to_json().expect("json").as_bytes()).expect("parse");
        let body = back.verify(&root.verifying_key()).expect("verify");
        assert_eq!(body.version, 4);
        assert_eq!(
            body.key(&key_id(&k.verifying_key())),
            Some(k.verifying_key())
        );
        assert!(body.holds(&key_id(&k.verifying_key())));
        assert!(!body.is_expired(99) && body.is_expired(100));
        let e = back
            .verify(&other_root.verifying_key())
            .expect_err("other root");
        assert!(e.to_string().contains("root key"), "{e}");
        // A list cut from another root's signature and a changed body both fail.
        let forged = SignedKeyList {
            signature: list_of(&other_root, 4, 100, &[&k]).signature,
            ..back.clone()
        };
        assert!(forged.verify(&root.verifying_key()).is_err());
        let mut t = back;
        t.body = t.body.replace("\"version\":4", "\"version\":5");
        assert!(t.verify(&root.verifying_key()).is_err());
    }
}
