//! What the registry itself acts on is verified first.
//!
//! The rollout controller reads candidate and stable manifests and decision records from
//! its store and signs new versions from them; a file dropped into the store by someone
//! without the signing key must never become a signed version. A [`Verifier`] checks each
//! such record against the fleet's root (following its root rotations) and the key list in
//! force — the higher of the registry's own signer's list and the record's — before it is
//! acted on: the record's key list verifies, its signing key is held by the list in force
//! (not retired), its signature covers exactly its bytes, and a manifest has as many
//! listed signatures as the list's threshold asks. A record that fails is refused: logged
//! (`tracing` warn, once per file content) and counted ([`Verifier::refused_total`], in the
//! registry's log with every refusal), never acted on.

use crate::keylist::{KeyListBody, SignedKeyList, TrustedRoot};
use crate::manifest::{ManifestBody, SignedManifest};
use crate::signing::Signer;
use ed25519_dalek::VerifyingKey;
use std::collections::HashSet;
use std::path::Path;
use std::sync::{Arc, Mutex};

/// Distinct refused records remembered (so each is logged and counted once); past it the
/// oldest are forgotten and may be logged again.
pub const REFUSED_REMEMBERED: usize = 4096;

#[derive(Debug, Default)]
struct Refused {
    total: u64,
    seen: HashSet<String>,
    order: std::collections::VecDeque<String>,
}

/// Verifies the records the registry acts on; clones share one refusal count.
#[derive(Debug, Clone)]
pub struct Verifier {
    root: VerifyingKey,
    in_force: Option<KeyListBody>,
    refused: Arc<Mutex<Refused>>,
}

impl Verifier {
    /// A verifier for the fleet's root `root` and, when known, the key list in force.
    pub fn new(root: VerifyingKey, in_force: Option<KeyListBody>) -> Self {
        Self {
            root,
            in_force,
            refused: Arc::default(),
        }
    }

    /// A verifier for what `signer` acts on: its root and its key list.
    pub fn of(signer: &Signer) -> Self {
        Self::new(signer.root, Some(signer.list.clone()))
    }

    /// The key list a record's `list` is checked against, with the record's signing key.
    pub fn key(
        &self,
        list: &SignedKeyList,
        key_id: &str,
    ) -> Result<(VerifyingKey, KeyListBody), String> {
        let (offered, _) = list
            .verify_from(TrustedRoot::anchor(self.root))
            .map_err(|e| format!("its key list: {e}"))?;
        let force = match &self.in_force {
            Some(f) if f.version > offered.version => f.clone(),
            Some(f) if f.version == offered.version && *f != offered => {
                return Err(format!(
                    "its key list version {} differs from the one in force of the same version",
                    offered.version
                ))
            }
            _ => offered,
        };
        let key = force.key(key_id).ok_or_else(|| {
            format!(
                "signed by key {key_id}, which the key list in force (version {}) does not hold",
                force.version
            )
        })?;
        Ok((key, force))
    }

    /// Verifies a manifest; returns its body.
    pub fn manifest(&self, m: &SignedManifest) -> Result<ManifestBody, String> {
        let (_, force) = self.key(&m.key_list, &m.key_id)?;
        m.verify_with_list(&force).map_err(|e| e.to_string())
    }

    /// Logs and counts a refused record (once per `path` and content `digest`).
    pub fn refuse(&self, what: &str, path: &Path, digest: &str, why: &str) {
        let id = format!("{}\n{digest}", path.display());
        let total = {
            let mut r = self.refused.lock().unwrap_or_else(|p| p.into_inner());
            if !r.seen.insert(id.clone()) {
                return;
            }
            r.order.push_back(id);
            while r.order.len() > REFUSED_REMEMBERED {
                if let Some(old) = r.order.pop_front() {
                    r.seen.remove(&old);
                }
            }
            r.total += 1;
            r.total
        };
        tracing::warn!(
            record = what,
            file = %path.display(),
            refused_total = total,
            "refused, not acted on: {why}"
        );
    }

    /// Records refused so far.
    pub fn refused_total(&self) -> u64 {
        self.refused.lock().unwrap_or_else(|p| p.into_inner()).total
    }
}
