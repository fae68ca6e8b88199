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

use crate::error::KeyListError;
use crate::signing::key_id;
use ed25519_dalek::{Signature, Signer, SigningKey, VerifyingKey};
use serde::{Deserialize, Serialize};
use skylane_core::wire::check_version;

/// Format version of [`SignedKeyList`] and [`KeyListBody`].
pub const KEY_LIST_FORMAT_VERSION: u32 = 1;
/// Domain-separation prefix of every key-list signature (never valid as a manifest's).
pub const KEY_LIST_CONTEXT: &[u8] = b"skylane signed key list v1\n";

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
        })
    }

    /// Checks the format version and the root's signature; returns the body. Expiry and
    /// version order are the caller's (see [`crate::trust`]).
    pub fn verify(&self, root: &VerifyingKey) -> Result<KeyListBody, KeyListError> {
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
