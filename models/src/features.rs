//! Features of a dataset: computed once by the frozen backbone and cached per (dataset
//! sha256, backbone sha256, input size, grid), then reused by every head and every epoch.
//!
//! Cache file (`<store>/features/<key>.bin`): the magic `SKYFEAT1`, a little-endian u32
//! header length, a JSON header ([`CacheHeader`]: the key, the feature length and every
//! frame's path, step and label), then the float32 features row by row. Written to a
//! temporary name and renamed, so a half-written cache is never read.

use crate::backbone::Backbone;
use crate::error::ModelError;
use crate::store::{write_atomic, Store};
use crate::train::{FeatureSet, Sample};
use crate::weights::sha256_hex;
use indicatif::{ProgressBar, ProgressStyle};
use serde::{Deserialize, Serialize};
use skylane_dataset::DatasetReader;
use std::collections::HashMap;
use std::path::{Path, PathBuf};

/// Frames per backbone batch when extracting a dataset's features.
pub const EXTRACT_BATCH: usize = 8;
/// Magic bytes of a feature cache file.
pub const CACHE_MAGIC: &[u8; 8] = b"SKYFEAT1";

/// What a cache holds the features of.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct CacheKey {
    /// sha256 of the dataset file.
    pub dataset_sha256: String,
    /// sha256 of the backbone weights.
    pub backbone_sha256: String,
    /// Backbone input size, pixels: [width, height].
    pub input_size: [u32; 2],
    /// Feature grid: [rows, cols].
    pub grid: [u32; 2],
    /// Every how many steps of each path a frame was kept (1 = all; caches written before
    /// the field existed hold every frame).
    #[serde(default = "one")]
    pub frame_stride: u32,
}

fn one() -> u32 {
    1
}

impl CacheKey {
    /// The key of `backbone`'s features of a dataset.
    pub fn new(dataset_sha256: &str, backbone: &Backbone) -> Self {
        let s = backbone.spec();
        CacheKey {
            dataset_sha256: dataset_sha256.to_string(),
            backbone_sha256: s.sha256.clone(),
            input_size: [s.input_width, s.input_height],
            grid: s.feature_grid,
            frame_stride: 1,
        }
    }

    /// The same key with another frame stride.
    pub fn with_stride(&self, frame_stride: u32) -> Self {
        CacheKey {
            frame_stride: frame_stride.max(1),
            ..self.clone()
        }
    }

    /// File name of this key's cache.
    pub fn file_name(&self) -> String {
        let id = format!(
            "{}|{}|{}x{}|{}x{}",
            self.dataset_sha256,
            self.backbone_sha256,
            self.input_size[0],
            self.input_size[1],
            self.grid[0],
            self.grid[1]
        );
        // Stride 1 keeps the name caches had before strides existed.
        let id = if self.frame_stride > 1 {
            format!("{id}|stride{}", self.frame_stride)
        } else {
            id
        };
        format!("{}.bin", &sha256_hex(id.as_bytes())[..32])
    }
}

/// Header of a cache file.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct CacheHeader {
    /// The key.
    pub key: CacheKey,
    /// Feature length.
    pub dim: usize,
    /// (path, step, yaw) per row.
    pub samples: Vec<(u32, u32, f32)>,
}

/// Writes a cache file.
pub fn write_cache(path: &Path, key: &CacheKey, set: &FeatureSet) -> Result<(), ModelError> {
    let header = CacheHeader {
        key: key.clone(),
        dim: set.dim,
        samples: set
            .samples
            .iter()
            .map(|s| (s.path, s.step, s.yaw))
            .collect(),
    };
    let json = serde_json::to_vec(&header).map_err(|e| ModelError::Invalid {
        what: "cache header",
        message: e.to_string(),
    })?;
    let mut out = Vec::with_capacity(12 + json.len() + set.features.len() * 4);
    out.extend_from_slice(CACHE_MAGIC);
    out.extend_from_slice(&(json.len() as u32).to_le_bytes());
    out.extend_from_slice(&json);
    for v in &set.features {
        out.extend_from_slice(&v.to_le_bytes());
    }
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).map_err(|e| ModelError::io(dir, e))?;
    }
    write_atomic(path, &out)
}

/// Reads a cache file, checking that it holds `key`'s features and is complete.
pub fn read_cache(path: &Path, key: &CacheKey) -> Result<FeatureSet, ModelError> {
    let bytes = std::fs::read(path).map_err(|e| ModelError::io(path, e))?;
    let bad = |m: &str| ModelError::Invalid {
        what: "feature cache",
        message: format!("{}: {m}", path.display()),
    };
    if bytes.len() < 12 || &bytes[..8] != CACHE_MAGIC {
        return Err(bad("not a feature cache"));
    }
    let hl = u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]) as usize;
    let body = bytes
        .get(12..12 + hl)
        .ok_or_else(|| bad("truncated header"))?;
    let h: CacheHeader = serde_json::from_slice(body).map_err(|e| bad(&format!("header: {e}")))?;
    if &h.key != key {
        return Err(bad("holds features of another dataset or backbone"));
    }
    let data = &bytes[12 + hl..];
    if data.len() != h.samples.len() * h.dim * 4 {
        return Err(bad("truncated features"));
    }
    let features = data
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect();
    Ok(FeatureSet {
        dim: h.dim,
        features,
        samples: h
            .samples
            .into_iter()
            .map(|(path, step, yaw)| Sample { path, step, yaw })
            .collect(),
    })
}

fn dataset_err(e: skylane_dataset::DatasetError) -> ModelError {
    ModelError::Dataset(e.to_string())
}

/// Runs the backbone over every `frame_stride`-th step of each path of a dataset (in
/// batches of [`EXTRACT_BATCH`]; stride 1 = every frame).
pub fn extract(
    reader: &DatasetReader,
    backbone: &Backbone,
    frame_stride: u32,
    progress: bool,
) -> Result<FeatureSet, ModelError> {
    extract_reusing(reader, backbone, frame_stride, None, progress)
}

/// [`extract`], taking the rows `known` already holds (same dataset and backbone, matched by
/// path and step) instead of running the backbone on those frames again. Rows come out in
/// the dataset's order whichever way they were obtained.
pub fn extract_reusing(
    reader: &DatasetReader,
    backbone: &Backbone,
    frame_stride: u32,
    known: Option<&FeatureSet>,
    progress: bool,
) -> Result<FeatureSet, ModelError> {
    let stride = frame_stride.max(1);
    let name = reader.path().display().to_string();
    if reader.is_empty() {
        return Err(ModelError::Dataset(format!("{name}: no labelled frames")));
    }
    let labels = reader.labels().map_err(dataset_err)?;
    if labels.len() != reader.len() {
        return Err(ModelError::Dataset(format!(
            "{name}: {} frames but {} labels",
            reader.len(),
            labels.len()
        )));
    }
    let dim = backbone.feature_dim();
    let known_rows: HashMap<(u32, u32), usize> = match known {
        Some(k) if k.dim == dim => k
            .samples
            .iter()
            .enumerate()
            .map(|(i, s)| ((s.path, s.step), i))
            .collect(),
        _ => HashMap::new(),
    };
    let to_run = labels
        .iter()
        .filter(|l| l.step % stride == 0 && !known_rows.contains_key(&(l.path, l.step)))
        .count();
    let bar = if progress {
        ProgressBar::new(to_run as u64)
    } else {
        ProgressBar::hidden()
    };
    if let Ok(s) = ProgressStyle::with_template(
        "features [{bar:30}] {pos}/{len} frames {per_sec} ({elapsed}, eta {eta})",
    ) {
        bar.set_style(s.progress_chars("=> "));
    }
    if !known_rows.is_empty() {
        tracing::info!(
            reused = labels.len().min(known_rows.len()),
            to_run,
            "features: reusing rows of a cached stride"
        );
    }
    let mut set = FeatureSet {
        dim,
        features: Vec::with_capacity(reader.len() * dim),
        samples: Vec::with_capacity(reader.len()),
    };
    // Rows are appended in dataset order; a frame to run reserves its row, which the
    // batch fills in when it is flushed.
    let mut pending: Vec<(usize, skylane_dataset::Frame)> = Vec::with_capacity(EXTRACT_BATCH);
    let flush = |pending: &mut Vec<(usize, skylane_dataset::Frame)>, set: &mut FeatureSet| {
        let imgs: Vec<&image::RgbImage> = pending.iter().map(|(_, f)| &f.image).collect();
        let feats = backbone.features_batch(&imgs)?;
        for ((row, _), v) in pending.iter().zip(feats) {
            set.features[row * dim..(row + 1) * dim].copy_from_slice(&v);
        }
        bar.inc(pending.len() as u64);
        pending.clear();
        Ok::<(), ModelError>(())
    };
    for frame in reader.frames() {
        let frame = frame.map_err(dataset_err)?;
        if frame.step % stride != 0 {
            continue;
        }
        let row = set.samples.len();
        set.samples.push(Sample {
            path: frame.path,
            step: frame.step,
            yaw: frame.label.yaw_rad as f32,
        });
        if let (Some(k), Some(&r)) = (known, known_rows.get(&(frame.path, frame.step))) {
            set.features
                .extend_from_slice(&k.features[r * dim..(r + 1) * dim]);
            continue;
        }
        if frame.image.width() == 0 || frame.image.height() == 0 {
            return Err(ModelError::Dataset(format!(
                "{name}: frame {} of path {} has no image",
                frame.step, frame.path
            )));
        }
        set.features.resize(set.features.len() + dim, 0.0);
        pending.push((row, frame));
        if pending.len() == EXTRACT_BATCH {
            flush(&mut pending, &mut set)?;
        }
    }
    if !pending.is_empty() {
        flush(&mut pending, &mut set)?;
    }
    bar.finish_and_clear();
    set.validate()?;
    Ok(set)
}

/// Largest stride whose cache [`cached_features`] looks for to reuse.
pub const MAX_REUSED_STRIDE: u32 = 8;

/// Features of every `frame_stride`-th step of a dataset: from the cache when there is one
/// for this key, else subsampled from the cache of every frame when that exists, else
/// extracted and cached — reusing the rows of a cache of a coarser stride (a multiple of
/// this one) when there is one, so going from stride 3 to stride 1 runs the backbone on
/// the two thirds it has not seen. Returns the set, whether it came from a cache, and the
/// cache file.
pub fn cached_features(
    store: &Store,
    reader: &DatasetReader,
    backbone: &Backbone,
    frame_stride: u32,
    progress: bool,
) -> Result<(FeatureSet, bool, PathBuf), ModelError> {
    let stride = frame_stride.max(1);
    let full = CacheKey::new(reader.sha256(), backbone);
    let key = full.with_stride(stride);
    let path = store.features_dir().join(key.file_name());
    if path.exists() {
        match read_cache(&path, &key) {
            Ok(set) => return Ok((set, true, path)),
            Err(e) => tracing::warn!(error = %e, "feature cache unusable; recomputing"),
        }
    }
    if stride > 1 {
        let full_path = store.features_dir().join(full.file_name());
        if let Ok(all) = read_cache(&full_path, &full) {
            return Ok((subsample(&all, stride), true, full_path));
        }
    }
    // The coarser stride with the most rows (the smallest multiple) that has a cache.
    let known = (2..=MAX_REUSED_STRIDE)
        .filter(|k| k % stride == 0 && *k > stride)
        .find_map(|k| {
            let kk = full.with_stride(k);
            read_cache(&store.features_dir().join(kk.file_name()), &kk).ok()
        });
    let set = extract_reusing(reader, backbone, stride, known.as_ref(), progress)?;
    write_cache(&path, &key, &set)?;
    Ok((set, false, path))
}

/// The rows of `set` whose step is a multiple of `stride`.
pub fn subsample(set: &FeatureSet, stride: u32) -> FeatureSet {
    let stride = stride.max(1);
    let mut out = FeatureSet {
        dim: set.dim,
        features: Vec::new(),
        samples: Vec::new(),
    };
    for (i, s) in set.samples.iter().enumerate() {
        if s.step % stride == 0 {
            out.samples.push(*s);
            out.features
                .extend_from_slice(&set.features[i * set.dim..(i + 1) * set.dim]);
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cache_round_trip_and_key_check() {
        let dir = tempfile::tempdir().expect("tmp");
        let key = CacheKey {
            dataset_sha256: "aa".into(),
            backbone_sha256: "bb".into(),
            input_size: [256, 144],
            grid: [2, 4],
            frame_stride: 1,
        };
        let set = FeatureSet {
            dim: 2,
            features: vec![1.0, 2.0, 3.0, 4.0],
            samples: vec![
                Sample {
                    path: 0,
                    step: 0,
                    yaw: 0.1,
                },
                Sample {
                    path: 1,
                    step: 0,
                    yaw: -0.2,
                },
            ],
        };
        let p = dir.path().join(key.file_name());
        write_cache(&p, &key, &set).expect("write");
        let back = read_cache(&p, &key).expect("read");
        assert_eq!(back.features, set.features);
        assert_eq!(back.samples, set.samples);
        let other = CacheKey {
            grid: [1, 4],
            ..key.clone()
        };
        assert_ne!(other.file_name(), key.file_name());
        assert_ne!(key.with_stride(2).file_name(), key.file_name());
        let half = subsample(&set, 2);
        assert_eq!(half.samples.len(), 2, "step 0 of both paths");
        let set3 = FeatureSet {
            dim: 1,
            features: vec![0.0, 1.0, 2.0, 3.0],
            samples: (0..4)
                .map(|step| Sample {
                    path: 0,
                    step,
                    yaw: 0.0,
                })
                .collect(),
        };
        assert_eq!(subsample(&set3, 2).features, vec![0.0, 2.0]);
        // A header written before strides existed reads as stride 1.
        let old: CacheKey = serde_json::from_str(
            r#"{"dataset_sha256":"aa","backbone_sha256":"bb","input_size":[256,144],"grid":[2,4]}"#,
        )
        .expect("old key");
        assert_eq!(old, key);
        assert!(read_cache(&p, &other).is_err());
        let bytes = std::fs::read(&p).expect("r");
        std::fs::write(&p, &bytes[..bytes.len() - 3]).expect("w");
        assert!(read_cache(&p, &key)
            .expect_err("cut")
            .to_string()
            .contains("truncated"));
    }
}
