//! Signed manifests: what the registry announces for each version of a route's model.
//!
//! The signed bytes are [`SIGNING_CONTEXT`] followed by the body's JSON exactly as the
//! registry wrote it (serde_json, fields in declaration order); the body travels as that
//! string, so a verifier checks the very bytes that were signed and never depends on
//! re-serialising JSON the same way. A signed manifest carries the root-signed key list
//! that names its signing key ([`crate::keylist`]); [`crate::trust`] verifies the chain.
//!
//! Format 2 (this build) added the signed expiry and the key list; format 1 (one fleet key,
//! no expiry) is refused with a message saying so.

use crate::error::ManifestError;
use crate::keylist::SignedKeyList;
use crate::signing::Signer;
use ed25519_dalek::{Signature, Signer as _, VerifyingKey};
use serde::{Deserialize, Serialize};
use skylane_core::wire::{check_version, ModelManifest, VersionError, MODEL_MANIFEST_VERSION};

/// Format version of [`SignedManifest`] and [`ManifestBody`].
pub const SIGNED_MANIFEST_VERSION: u32 = 2;
/// Domain-separation prefix of every signature.
pub const SIGNING_CONTEXT: &[u8] = b"skylane signed model manifest v2\n";

/// What a registry version says about its artifact.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ManifestBody {
    /// Always [`SIGNED_MANIFEST_VERSION`].
    pub format_version: u32,
    /// The route this version is for.
    pub route: String,
    /// Registry version, from 1, strictly increasing per route (a rollback is a new version
    /// pointing at an older artifact).
    pub version: u64,
    /// sha256 of the artifact archive (see [`crate::archive`]), lowercase hex.
    pub artifact_sha256: String,
    /// Artifact size in bytes.
    pub artifact_size: u64,
    /// Chunk size the registry serves the artifact in, bytes.
    pub chunk_size: u64,
    /// Publication time, seconds since the Unix epoch.
    pub published_unix_s: u64,
    /// After this (seconds since the Unix epoch) the manifest is stale: a drone flying it
    /// keeps flying and reports `model_stale`; a drone that has not installed it refuses it.
    pub expires_unix_s: u64,
    /// When this version re-publishes an older one: that version.
    pub rollback_of: Option<u64>,
    /// When this version promotes a canary candidate to every drone of the route: the
    /// candidate's version.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub promoted_from: Option<u64>,
    /// A canary candidate: only the drones named install it; the others keep flying
    /// `stable_version` (see [`crate::rollout`]).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub canary: Option<Canary>,
    /// The model's own manifest (head, backbone, training record).
    pub model: ModelManifest,
}

impl ManifestBody {
    /// Number of chunks the artifact is served in.
    pub fn chunk_count(&self) -> u64 {
        if self.chunk_size == 0 {
            return 0;
        }
        self.artifact_size.div_ceil(self.chunk_size)
    }

    /// True once `now_unix_s` has reached the expiry.
    pub fn is_expired(&self, now_unix_s: u64) -> bool {
        now_unix_s >= self.expires_unix_s
    }
}

/// Who flies a canary candidate, signed with it.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Canary {
    /// The version the other drones of the route keep (and the candidate is compared with).
    pub stable_version: u64,
    /// The drones that install the candidate (ids of the fleet file), sorted.
    pub drones: Vec<String>,
}

impl ManifestBody {
    /// True when `drone_id` is to install this version: every drone for a release, only the
    /// named ones for a canary candidate.
    pub fn is_for(&self, drone_id: Option<&str>) -> bool {
        match (&self.canary, drone_id) {
            (None, _) => true,
            (Some(c), Some(id)) => c.drones.iter().any(|d| d == id),
            (Some(_), None) => false,
        }
    }
}

/// A body with its ed25519 signature.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SignedManifest {
    /// Always [`SIGNED_MANIFEST_VERSION`].
    pub format_version: u32,
    /// [`key_id`] of the key that signed it (informative; the signature decides).
    pub key_id: String,
    /// The body, as the exact JSON text that was signed.
    pub body: String,
    /// ed25519 signature over `SIGNING_CONTEXT || body`, hex.
    pub signature: String,
    /// The root-signed key list that authorises `key_id` (not covered by `signature`: it
    /// carries the root's own).
    pub key_list: SignedKeyList,
    /// Signatures of further listed keys over the same bytes, when the key list asks for
    /// more than one (its `threshold`, k of n).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub cosignatures: Vec<Cosignature>,
}

/// One more listed key's signature over a manifest's signed bytes.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Cosignature {
    /// [`key_id`] of the key.
    pub key_id: String,
    /// ed25519 signature over `SIGNING_CONTEXT || body`, hex.
    pub signature: String,
}

/// Just the format version, read first so an old or future layout gets a clear message.
#[derive(Deserialize)]
struct VersionPeek {
    format_version: u32,
}

fn signed_bytes(body: &str) -> Vec<u8> {
    let mut m = SIGNING_CONTEXT.to_vec();
    m.extend_from_slice(body.as_bytes());
    m
}

impl SignedManifest {
    /// Signs `body` with the signer's key and embeds its key list.
    pub fn sign(body: &ManifestBody, signer: &Signer) -> Result<Self, ManifestError> {
        let text =
            serde_json::to_string(body).map_err(|e| ManifestError::Serialise(e.to_string()))?;
        let sig = signer.key.sign(&signed_bytes(&text));
        Ok(Self {
            format_version: SIGNED_MANIFEST_VERSION,
            key_id: signer.key_id.clone(),
            body: text,
            signature: hex::encode(sig.to_bytes()),
            key_list: signer.key_list.clone(),
            cosignatures: Vec::new(),
        })
    }

    /// Adds `signer`'s signature over the same bytes (for a key list whose threshold asks
    /// for more than one key); a key that signed already is not added twice.
    pub fn cosign(&mut self, signer: &Signer) {
        if signer.key_id == self.key_id
            || self.cosignatures.iter().any(|c| c.key_id == signer.key_id)
        {
            return;
        }
        let sig = signer.key.sign(&signed_bytes(&self.body));
        self.cosignatures.push(Cosignature {
            key_id: signer.key_id.clone(),
            signature: hex::encode(sig.to_bytes()),
        });
    }

    /// Checks the signatures against `list` (verified by the caller): the primary signer
    /// must be listed, and at least `list.threshold` distinct listed keys must have signed
    /// these bytes. Returns the body.
    pub fn verify_with_list(
        &self,
        list: &crate::keylist::KeyListBody,
    ) -> Result<ManifestBody, ManifestError> {
        let key = list.key(&self.key_id).ok_or_else(|| {
            ManifestError::BadSignature(format!(
                "signed by key {}, which key list version {} does not hold",
                self.key_id, list.version
            ))
        })?;
        let body = self.verify_signature(&key)?;
        let need = list.threshold.max(1) as usize;
        if need > 1 {
            let m = signed_bytes(&self.body);
            let mut signed: Vec<&str> = vec![self.key_id.as_str()];
            for c in &self.cosignatures {
                if signed.contains(&c.key_id.as_str()) {
                    continue;
                }
                let Some(k) = list.key(&c.key_id) else {
                    continue;
                };
                let ok = hex::decode(&c.signature)
                    .ok()
                    .and_then(|b| <[u8; 64]>::try_from(b).ok())
                    .is_some_and(|b| k.verify_strict(&m, &Signature::from_bytes(&b)).is_ok());
                if ok {
                    signed.push(c.key_id.as_str());
                }
            }
            if signed.len() < need {
                return Err(ManifestError::BadSignature(format!(
                    "{} of the {need} signatures key list version {} asks for (signed by {})",
                    signed.len(),
                    list.version,
                    signed.join(", ")
                )));
            }
        }
        Ok(body)
    }

    /// Checks the format versions and the signature against `key` (the signing key the
    /// key list names; see [`crate::trust`] for the whole chain); returns the body.
    pub fn verify_signature(&self, key: &VerifyingKey) -> Result<ManifestBody, ManifestError> {
        check_version(
            "signed manifest",
            self.format_version,
            SIGNED_MANIFEST_VERSION,
        )?;
        let sig_bytes: [u8; 64] = hex::decode(&self.signature)
            .ok()
            .and_then(|b| b.try_into().ok())
            .ok_or_else(|| ManifestError::BadSignature("not 64 hex bytes".into()))?;
        key.verify_strict(
            &signed_bytes(&self.body),
            &Signature::from_bytes(&sig_bytes),
        )
        .map_err(|e| ManifestError::BadSignature(e.to_string()))?;
        let body = self.body_unverified()?;
        check_version(
            "manifest body",
            body.format_version,
            SIGNED_MANIFEST_VERSION,
        )?;
        check_version(
            "model manifest",
            body.model.format_version,
            MODEL_MANIFEST_VERSION,
        )?;
        Ok(body)
    }

    /// Parses the body without checking the signature (for listings and routing only).
    pub fn body_unverified(&self) -> Result<ManifestBody, ManifestError> {
        serde_json::from_str(&self.body).map_err(|e| ManifestError::Parse(e.to_string()))
    }

    /// sha256 (hex) of the signed body text: the identity of exactly what was signed.
    pub fn body_digest(&self) -> String {
        crate::archive::sha256_hex(self.body.as_bytes())
    }

    /// JSON text of the whole signed manifest.
    pub fn to_json(&self) -> Result<String, ManifestError> {
        serde_json::to_string_pretty(self).map_err(|e| ManifestError::Serialise(e.to_string()))
    }

    /// Parses a signed manifest from JSON bytes; a format version other than
    /// [`SIGNED_MANIFEST_VERSION`] is refused by name before its layout is read.
    pub fn from_json(bytes: &[u8]) -> Result<Self, ManifestError> {
        let peek: VersionPeek =
            serde_json::from_slice(bytes).map_err(|e| ManifestError::Parse(e.to_string()))?;
        if peek.format_version != SIGNED_MANIFEST_VERSION {
            return Err(ManifestError::Version(VersionError {
                what: if peek.format_version == 1 {
                    "signed manifest (format 1: one fleet key, no expiry; re-publish it with \
                     this build's two-level keys)"
                } else {
                    "signed manifest"
                },
                found: peek.format_version,
                supported: SIGNED_MANIFEST_VERSION,
            }));
        }
        serde_json::from_slice(bytes).map_err(|e| ManifestError::Parse(e.to_string()))
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use ed25519_dalek::SigningKey;
    use skylane_core::wire::{BackboneSpec, HeadKind, Normalisation};

    /// A plausible model manifest for tests.
    pub fn model_manifest(route: &str, backbone_sha: &str, weights_sha: &str) -> ModelManifest {
        ModelManifest {
            format_version: MODEL_MANIFEST_VERSION,
            route: route.into(),
            head: HeadKind::Fcnn,
            hidden: vec![256, 64],
            dropout: 0.1,
            backbone: BackboneSpec {
                id: "vgg16-imagenet".into(),
                sha256: backbone_sha.into(),
                input_width: 224,
                input_height: 224,
                feature_grid: [1, 1],
                feature_dim: 512,
                normalisation: Normalisation {
                    channel_order: "rgb".into(),
                    scale: 255.0,
                    mean: [0.485, 0.456, 0.406],
                    std: [0.229, 0.224, 0.225],
                },
            },
            dataset_sha256: "00".repeat(32),
            weights_sha256: weights_sha.into(),
            train_loss: 0.01,
            val_loss: 0.02,
            epochs: 3,
            frame_stride: 1,
            sample_stride: 1,
            created_unix_s: 1_700_000_000,
        }
    }

    /// A manifest body for route `r1`, version 3.
    pub fn body() -> ManifestBody {
        ManifestBody {
            format_version: SIGNED_MANIFEST_VERSION,
            route: "r1".into(),
            version: 3,
            artifact_sha256: "ab".repeat(32),
            artifact_size: 1000,
            chunk_size: 300,
            published_unix_s: 1,
            expires_unix_s: u64::MAX,
            rollback_of: None,
            promoted_from: None,
            canary: None,
            model: model_manifest("r1", &"cd".repeat(32), &"ef".repeat(32)),
        }
    }

    /// A signer whose key `seed` is listed (list `version`, valid until `expires`) by `root`.
    pub fn signer(root: &SigningKey, seed: u8, version: u64, expires: u64) -> Signer {
        let key = SigningKey::from_bytes(&[seed; 32]);
        let list = crate::keylist::tests::list_of(root, version, expires, &[&key]);
        Signer::new(key, list, &root.verifying_key()).expect("signer")
    }

    #[test]
    fn sign_verify_and_tamper() {
        let root = SigningKey::from_bytes(&[7u8; 32]);
        let s1 = signer(&root, 1, 1, u64::MAX);
        let other = SigningKey::from_bytes(&[2u8; 32]);
        let b = body();
        assert_eq!(b.chunk_count(), 4);
        assert!(!b.is_expired(u64::MAX - 1));
        let s = SignedManifest::sign(&b, &s1).expect("sign");
        assert_eq!(s.key_id, s1.key_id);
        let back = SignedManifest::from_json(s.to_json().expect("json").as_bytes()).expect("parse");
        let vk = s1.key.verifying_key();
        assert_eq!(back.verify_signature(&vk).expect("verify"), b);
        assert!(matches!(
            back.verify_signature(&other.verifying_key()),
            Err(ManifestError::BadSignature(_))
        ));
        let mut t = back.clone();
        t.body = t.body.replace("\"version\":3", "\"version\":4");
        assert_ne!(t.body_digest(), back.body_digest());
        assert!(matches!(
            t.verify_signature(&vk),
            Err(ManifestError::BadSignature(_))
        ));
        let mut t = back;
        t.signature = "00".into();
        assert!(matches!(
            t.verify_signature(&vk),
            Err(ManifestError::BadSignature(_))
        ));
    }

    #[test]
    fn format_1_is_refused_by_name() {
        let v1 = br#"{"format_version":1,"key_id":"ab","body":"{}","signature":"00"}"#;
        let e = SignedManifest::from_json(v1).expect_err("v1");
        assert!(
            e.to_string().contains("format 1") && e.to_string().contains("version 2"),
            "{e}"
        );
    }
}
