//! Model artifacts: a folder with the head's weights and a manifest.
//!
//! ```text
//! <dir>/head.safetensors   the head's tensors (float32; names in crate::heads)
//! <dir>/manifest.json      skylane_core::wire::ModelManifest (pretty JSON)
//! ```
//! The artifact is identified by the sha256 of `manifest.json`, which records the sha256 of
//! the weights file and of the backbone, so one hash pins everything. Loading checks the
//! format version, the weights' sha256, every tensor's presence, dtype and shape, and the
//! head's sizes against the backbone's feature size.

use crate::error::ModelError;
use crate::heads::{from_tensors, HeadNet, HeadSpec};
use crate::store::write_atomic;
use crate::weights::{f32_bytes, f32_tensor, sha256_hex};
use candle_core::{Device, Tensor};
use safetensors::tensor::Dtype;
use safetensors::SafeTensors;
use skylane_core::wire::{check_version, ModelManifest, MODEL_MANIFEST_VERSION};
use std::collections::HashMap;
use std::path::{Path, PathBuf};

/// File name of the head's weights inside an artifact folder.
pub const WEIGHTS_FILE: &str = "head.safetensors";
/// File name of the manifest inside an artifact folder.
pub const MANIFEST_FILE: &str = "manifest.json";

/// A loaded, checked artifact: manifest, its sha256, and the head network.
#[derive(Debug, Clone)]
pub struct Artifact {
    /// The manifest.
    pub manifest: ModelManifest,
    /// sha256 of `manifest.json` (the artifact's identity).
    pub sha256: String,
    /// The head's spec (from the manifest).
    pub spec: HeadSpec,
    /// The head network.
    pub head: HeadNet,
}

/// The head spec a manifest describes.
pub fn spec_of(m: &ModelManifest) -> HeadSpec {
    HeadSpec {
        kind: m.head,
        hidden: m.hidden.clone(),
        dropout: m.dropout,
        feature_dim: m.backbone.feature_dim,
    }
}

/// Serialises named float32 tensors as safetensors (deterministic bytes).
pub fn tensors_to_safetensors(
    ts: &[(String, Vec<usize>, Vec<f32>)],
) -> Result<Vec<u8>, ModelError> {
    let raw: Vec<crate::tensorfile::RawTensor> = ts
        .iter()
        .map(|(n, s, d)| (n.clone(), Dtype::F32, s.clone(), f32_bytes(d)))
        .collect();
    crate::tensorfile::to_safetensors(&raw)
}

/// Writes an artifact: the head's tensors (every tensor of the manifest's spec, by name)
/// and the manifest, whose `weights_sha256` is filled in. Returns the artifact's sha256.
pub fn save(
    dir: &Path,
    manifest: &ModelManifest,
    tensors: &HashMap<String, Tensor>,
) -> Result<(ModelManifest, String), ModelError> {
    let spec = spec_of(manifest);
    spec.validate()?;
    let mut list = Vec::new();
    for (name, shape, _) in spec.tensors() {
        let t = tensors
            .get(&name)
            .ok_or_else(|| ModelError::MissingTensor(name.clone()))?;
        if t.dims() != shape.as_slice() {
            return Err(ModelError::Shape {
                name,
                found: t.dims().to_vec(),
                expected: format!("{shape:?}"),
            });
        }
        let v = t.flatten_all()?.to_vec1::<f32>()?;
        list.push((name, shape, v));
    }
    let bytes = tensors_to_safetensors(&list)?;
    std::fs::create_dir_all(dir).map_err(|e| ModelError::io(dir, e))?;
    write_atomic(&dir.join(WEIGHTS_FILE), &bytes)?;
    let mut m = manifest.clone();
    m.format_version = MODEL_MANIFEST_VERSION;
    m.weights_sha256 = sha256_hex(&bytes);
    let json = serde_json::to_vec_pretty(&m).map_err(|e| ModelError::Manifest {
        path: dir.join(MANIFEST_FILE),
        message: e.to_string(),
    })?;
    write_atomic(&dir.join(MANIFEST_FILE), &json)?;
    Ok((m, sha256_hex(&json)))
}

/// Reads and checks a manifest file; returns it and its sha256.
pub fn read_manifest(dir: &Path) -> Result<(ModelManifest, String), ModelError> {
    let path = dir.join(MANIFEST_FILE);
    let bytes = std::fs::read(&path).map_err(|e| ModelError::io(&path, e))?;
    let bad = |message: String| ModelError::Manifest {
        path: path.clone(),
        message,
    };
    // Check the version before the schema, so a future manifest says "version", not "field".
    let v: serde_json::Value =
        serde_json::from_slice(&bytes).map_err(|e| bad(format!("not JSON: {e}")))?;
    let version = v
        .get("format_version")
        .and_then(serde_json::Value::as_u64)
        .ok_or_else(|| bad("no format_version".into()))?;
    check_version(
        "model manifest",
        u32::try_from(version).unwrap_or(u32::MAX),
        MODEL_MANIFEST_VERSION,
    )?;
    let m: ModelManifest = serde_json::from_value(v).map_err(|e| bad(e.to_string()))?;
    if m.route.trim().is_empty() {
        return Err(bad("empty route".into()));
    }
    let b = &m.backbone;
    let [r, c] = b.feature_grid;
    if r == 0 || c == 0 || b.feature_dim == 0 || !b.feature_dim.is_multiple_of((r * c) as usize) {
        return Err(bad(format!(
            "feature_dim {} does not fit grid {r}x{c}",
            b.feature_dim
        )));
    }
    spec_of(&m)
        .validate()
        .map_err(|e| bad(format!("head: {e}")))?;
    Ok((m, sha256_hex(&bytes)))
}

/// Loads and checks an artifact folder (the backbone is checked by the caller, see
/// [`crate::Model::load`]).
pub fn load(dir: &Path) -> Result<Artifact, ModelError> {
    let (manifest, sha256, ts) = load_tensors(dir)?;
    let spec = spec_of(&manifest);
    let head = from_tensors(&spec, ts)?;
    Ok(Artifact {
        manifest,
        sha256,
        spec,
        head,
    })
}

/// Reads and checks an artifact folder's manifest and every tensor of its head, by name
/// (what a warm start begins from; [`load`] builds the network from them).
pub fn load_tensors(
    dir: &Path,
) -> Result<(ModelManifest, String, HashMap<String, Tensor>), ModelError> {
    let (manifest, sha256) = read_manifest(dir)?;
    let wpath: PathBuf = dir.join(WEIGHTS_FILE);
    let bytes = std::fs::read(&wpath).map_err(|e| ModelError::io(&wpath, e))?;
    let found = sha256_hex(&bytes);
    if found != manifest.weights_sha256 {
        return Err(ModelError::Checksum {
            path: wpath,
            expected: manifest.weights_sha256.clone(),
            found,
        });
    }
    let st = SafeTensors::deserialize(&bytes).map_err(|e| ModelError::Safetensors {
        path: wpath.clone(),
        message: e.to_string(),
    })?;
    let spec = spec_of(&manifest);
    let expected = spec.tensors();
    if st.len() != expected.len() {
        let names: Vec<String> = st.names().into_iter().map(String::from).collect();
        let extra: Vec<&String> = names
            .iter()
            .filter(|n| !expected.iter().any(|(e, _, _)| e == *n))
            .collect();
        if !extra.is_empty() {
            return Err(ModelError::Invalid {
                what: "head weights",
                message: format!("{}: unexpected tensors {extra:?}", wpath.display()),
            });
        }
    }
    let mut ts = HashMap::new();
    for (name, shape, _) in expected {
        let (s, v) = f32_tensor(&st, &name)?;
        if s != shape {
            return Err(ModelError::Shape {
                name,
                found: s,
                expected: format!("{shape:?}"),
            });
        }
        if v.iter().any(|x| !x.is_finite()) {
            return Err(ModelError::Invalid {
                what: "head weights",
                message: format!("tensor `{name}` holds non-finite values"),
            });
        }
        ts.insert(name, Tensor::from_vec(v, s, &Device::Cpu)?);
    }
    Ok((manifest, sha256, ts))
}
