//! `skylane train` end to end: dataset → cached backbone features → trained head → model
//! artifact folder with the loss curve (CSV and PNG).

use crate::artifact::{self, MANIFEST_FILE};
use crate::backbone::{Backbone, BackboneConfig};
use crate::error::ModelError;
use crate::features::cached_features;
use crate::heads::HeadSpec;
use crate::store::Store;
use crate::train::{train_warm, write_curve_csv, write_curve_png, FeatureSet, TrainConfig};
use skylane_core::wire::{HeadKind, ModelManifest, MODEL_MANIFEST_VERSION};
use skylane_dataset::DatasetReader;
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// File name of the loss curve CSV inside an artifact folder.
pub const CURVE_CSV: &str = "loss.csv";
/// File name of the loss curve plot inside an artifact folder.
pub const CURVE_PNG: &str = "loss.png";

/// What to train.
#[derive(Debug, Clone)]
pub struct TrainRequest {
    /// The MCAP dataset.
    pub dataset: PathBuf,
    /// The head.
    pub head: HeadKind,
    /// Hidden sizes (default: [`HeadSpec::default_for`]).
    pub hidden: Option<Vec<usize>>,
    /// Dropout (default: [`crate::heads::DEFAULT_DROPOUT`]).
    pub dropout: Option<f32>,
    /// Output folder of the artifact.
    pub out: PathBuf,
    /// Backbone input size and grid.
    pub backbone: BackboneConfig,
    /// Backbone: sha256, or any selector of [`Store::resolve_backbone`] (`int8`, `fp32`, an
    /// id); default: the store's default backbone.
    pub backbone_sha256: Option<String>,
    /// Train on every this many steps of each envelope path (1 = every frame; the
    /// features of the others are never computed).
    pub frame_stride: u32,
    /// Training settings.
    pub train: TrainConfig,
}

/// What a training run produced.
#[derive(Debug, Clone)]
pub struct TrainReport {
    /// The manifest written.
    pub manifest: ModelManifest,
    /// sha256 of the artifact (its manifest).
    pub sha256: String,
    /// The artifact folder.
    pub dir: PathBuf,
    /// Whether the features came from the cache.
    pub features_cached: bool,
    /// Frames in the dataset.
    pub frames: usize,
    /// Seconds spent getting features.
    pub features_s: f64,
    /// Seconds spent training.
    pub train_s: f64,
    /// Envelope paths held out for validation.
    pub val_paths: Vec<u32>,
}

/// Trains a head on a dataset and writes the artifact to `req.out`.
pub fn train_dataset(store: &Store, req: &TrainRequest) -> Result<TrainReport, ModelError> {
    train_datasets(store, req, &[], None)
}

/// File name, inside an artifact folder, of the [`TrainingRecord`] of a model trained on
/// several datasets or warm-started from another model.
pub const TRAINING_RECORD_FILE: &str = "training.json";
/// Format version of [`TrainingRecord`].
pub const TRAINING_RECORD_VERSION: u32 = 1;
/// Path indices of the `i`-th extra dataset (`i` from 1) are shifted by `i` times this when
/// the datasets' frames are trained on together, so paths of different datasets never
/// merge into one (an envelope dataset has at most a few dozen paths, a flights dataset one
/// per flight).
pub const DATASET_PATH_STRIDE: u32 = 1 << 20;
/// Most datasets one training run takes (so shifted path indices stay within `u32`).
pub const MAX_DATASETS: usize = 1024;

/// One dataset a model learnt from.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct TrainedOn {
    /// The dataset file as given.
    pub file: String,
    /// Its sha256 (hex).
    pub sha256: String,
    /// Frames it gave (at the model's frame stride).
    pub frames: usize,
    /// Added to its path indices in training.
    pub path_offset: u32,
    /// The flights its frames came from (empty for an envelope dataset).
    pub flights: Vec<skylane_dataset::provenance::FlightSource>,
}

/// What a model learnt from, written as [`TRAINING_RECORD_FILE`] beside its manifest when it
/// was trained on more than one dataset or warm-started. The manifest's `dataset_sha256` is
/// then [`TrainingRecord::digest`] of it, so the manifest's own sha256 pins every dataset
/// and flight it learnt from (the manifest's layout is the flight code's and stays as it is).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct TrainingRecord {
    /// [`TRAINING_RECORD_VERSION`].
    pub format_version: u32,
    /// The datasets, the first one first.
    pub datasets: Vec<TrainedOn>,
    /// The model it was warm-started from: its artifact sha256, if any.
    pub init_model_sha256: Option<String>,
}

impl TrainingRecord {
    /// sha256 (hex) of the record's compact JSON: what the manifest's `dataset_sha256` holds.
    pub fn digest(&self) -> Result<String, ModelError> {
        let json = serde_json::to_vec(self).map_err(|e| ModelError::Invalid {
            what: "training record",
            message: e.to_string(),
        })?;
        Ok(crate::weights::sha256_hex(&json))
    }

    /// Reads an artifact folder's record, if it has one.
    pub fn read(dir: &Path) -> Result<Option<Self>, ModelError> {
        let path = dir.join(TRAINING_RECORD_FILE);
        if !path.exists() {
            return Ok(None);
        }
        let bytes = std::fs::read(&path).map_err(|e| ModelError::io(&path, e))?;
        let r: Self = serde_json::from_slice(&bytes).map_err(|e| ModelError::Manifest {
            path: path.clone(),
            message: e.to_string(),
        })?;
        skylane_core::wire::check_version(
            "training record",
            r.format_version,
            TRAINING_RECORD_VERSION,
        )?;
        Ok(Some(r))
    }
}

/// Trains a head on `req.dataset` and the `extra` datasets together (same route; each
/// dataset's paths kept apart, see [`DATASET_PATH_STRIDE`]), warm-started from the model
/// artifact `init` when given (same head, sizes and backbone: `req.head`, `req.hidden` and
/// `req.dropout` must agree with it or be left out), and writes the artifact to `req.out`.
/// With extra datasets or a warm start, the artifact holds a [`TrainingRecord`].
pub fn train_datasets(
    store: &Store,
    req: &TrainRequest,
    extra: &[PathBuf],
    init: Option<&Path>,
) -> Result<TrainReport, ModelError> {
    if extra.len() + 1 > MAX_DATASETS {
        return Err(ModelError::Dataset(format!(
            "{} datasets: at most {MAX_DATASETS} train one model",
            extra.len() + 1
        )));
    }
    let (reader, others) = open_datasets(req, extra)?;
    let stored = match &req.backbone_sha256 {
        Some(s) => store.resolve_backbone(s)?,
        None => store.default_backbone()?,
    };
    let backbone = Backbone::from_store(store, &stored, req.backbone)?;
    let warm = match init {
        Some(dir) => Some(warm_start_from(dir, req, &backbone, &reader)?),
        None => None,
    };
    let t0 = Instant::now();
    let (mut set, mut cached, cache_path) = cached_features(
        store,
        &reader,
        &backbone,
        req.frame_stride,
        req.train.progress,
    )?;
    tracing::info!(cache = %cache_path.display(), cached, frames = set.samples.len(), "features");
    let mut trained_on = vec![TrainedOn {
        file: req.dataset.display().to_string(),
        sha256: reader.sha256().to_string(),
        frames: set.samples.len(),
        path_offset: 0,
        flights: skylane_dataset::provenance::flight_sources(reader.meta())
            .map_err(|e| ModelError::Dataset(format!("{}: {e}", req.dataset.display())))?,
    }];
    for (i, (r, p)) in others.iter().zip(extra).enumerate() {
        let (s, c, one) = dataset_features(store, r, p, i + 1, &backbone, req)?;
        if s.dim != set.dim {
            return Err(ModelError::Dataset(format!(
                "{}: {} features per frame, {} has {}",
                p.display(),
                s.dim,
                req.dataset.display(),
                set.dim
            )));
        }
        cached &= c;
        trained_on.push(one);
        set.features.extend_from_slice(&s.features);
        set.samples.extend(s.samples);
    }
    let features_s = t0.elapsed().as_secs_f64();
    let (spec, init_tensors, init_sha) = match warm {
        Some((spec, t, sha)) => (spec, Some(t), Some(sha)),
        None => {
            let mut spec = HeadSpec::default_for(req.head, backbone.feature_dim());
            if let Some(h) = &req.hidden {
                spec.hidden = h.clone();
            }
            if let Some(d) = req.dropout {
                spec.dropout = d;
            }
            (spec, None, None)
        }
    };
    let t1 = Instant::now();
    let trained = train_warm(&set, &spec, &req.train, init_tensors.as_ref())?;
    let train_s = t1.elapsed().as_secs_f64();
    let last = *trained
        .last()
        .ok_or_else(|| ModelError::Dataset("no epoch trained".into()))?;
    let record = (trained_on.len() > 1 || init_sha.is_some()).then_some(TrainingRecord {
        format_version: TRAINING_RECORD_VERSION,
        datasets: trained_on,
        init_model_sha256: init_sha,
    });
    let dataset_sha256 = match &record {
        Some(r) => r.digest()?,
        None => reader.sha256().to_string(),
    };
    let manifest = ModelManifest {
        format_version: MODEL_MANIFEST_VERSION,
        route: reader.meta().route_name.clone(),
        head: spec.kind,
        hidden: spec.hidden.clone(),
        dropout: spec.dropout,
        backbone: backbone.spec().clone(),
        dataset_sha256,
        weights_sha256: String::new(),
        train_loss: last.train,
        val_loss: last.val,
        epochs: trained.curve.len(),
        frame_stride: req.frame_stride.max(1),
        sample_stride: req.train.sample_stride.max(1),
        created_unix_s: std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_secs()),
    };
    std::fs::create_dir_all(&req.out).map_err(|e| ModelError::io(&req.out, e))?;
    write_training_record(&req.out, record.as_ref())?;
    let (manifest, sha256) = artifact::save(&req.out, &manifest, &trained.tensors())?;
    write_curve_csv(&req.out.join(CURVE_CSV), &trained.curve)?;
    if let Err(e) = write_curve_png(&req.out.join(CURVE_PNG), &trained.curve) {
        tracing::warn!(error = %e, "loss curve plot not written");
    }
    tracing::info!(dir = %req.out.display(), manifest = MANIFEST_FILE, %sha256, "model written");
    Ok(TrainReport {
        manifest,
        sha256,
        dir: req.out.clone(),
        features_cached: cached,
        frames: set.samples.len(),
        features_s,
        train_s,
        val_paths: trained.val_paths.clone(),
    })
}

/// Opens `req.dataset` and the `extra` datasets, all of one route.
fn open_datasets(
    req: &TrainRequest,
    extra: &[PathBuf],
) -> Result<(DatasetReader, Vec<DatasetReader>), ModelError> {
    let reader =
        DatasetReader::open(&req.dataset).map_err(|e| ModelError::Dataset(e.to_string()))?;
    let mut others = Vec::with_capacity(extra.len());
    for p in extra {
        let r = DatasetReader::open(p).map_err(|e| ModelError::Dataset(e.to_string()))?;
        if r.meta().route_name != reader.meta().route_name {
            return Err(ModelError::Dataset(format!(
                "{} is a dataset of route `{}`, {} of route `{}`: one model learns one route",
                p.display(),
                r.meta().route_name,
                req.dataset.display(),
                reader.meta().route_name
            )));
        }
        others.push(r);
    }
    Ok((reader, others))
}

/// The features of the `n`th extra dataset `r` (file `p`), its paths moved to their own
/// range ([`DATASET_PATH_STRIDE`]), whether they came from the cache, and what it adds to
/// the training record.
fn dataset_features(
    store: &Store,
    r: &DatasetReader,
    p: &Path,
    n: usize,
    backbone: &Backbone,
    req: &TrainRequest,
) -> Result<(FeatureSet, bool, TrainedOn), ModelError> {
    let (mut s, c, cache) =
        cached_features(store, r, backbone, req.frame_stride, req.train.progress)?;
    tracing::info!(cache = %cache.display(), cached = c, frames = s.samples.len(), "features");
    let offset = n as u32 * DATASET_PATH_STRIDE;
    if let Some(bad) = s.samples.iter().find(|x| x.path >= DATASET_PATH_STRIDE) {
        return Err(ModelError::Dataset(format!(
            "{}: path index {} (at most {} per dataset)",
            p.display(),
            bad.path,
            DATASET_PATH_STRIDE - 1
        )));
    }
    for x in &mut s.samples {
        x.path += offset;
    }
    let one = TrainedOn {
        file: p.display().to_string(),
        sha256: r.sha256().to_string(),
        frames: s.samples.len(),
        path_offset: offset,
        flights: skylane_dataset::provenance::flight_sources(r.meta())
            .map_err(|e| ModelError::Dataset(format!("{}: {e}", p.display())))?,
    };
    Ok((s, c, one))
}

/// Writes the training record into the artifact folder `out`, or, trained on one dataset
/// from scratch, removes a stale one of an earlier run.
fn write_training_record(out: &Path, record: Option<&TrainingRecord>) -> Result<(), ModelError> {
    let record_path = out.join(TRAINING_RECORD_FILE);
    match record {
        Some(r) => {
            let json = serde_json::to_vec_pretty(r).map_err(|e| ModelError::Invalid {
                what: "training record",
                message: e.to_string(),
            })?;
            crate::store::write_atomic(&record_path, &json)?;
        }
        None if record_path.exists() => {
            std::fs::remove_file(&record_path).map_err(|e| ModelError::io(&record_path, e))?
        }
        None => {}
    }
    Ok(())
}

/// The head spec, tensors and artifact sha256 of the model a warm start begins from,
/// checked against what is asked for and the backbone it will train on.
fn warm_start_from(
    dir: &Path,
    req: &TrainRequest,
    backbone: &Backbone,
    reader: &DatasetReader,
) -> Result<(HeadSpec, HashMap<String, candle_core::Tensor>, String), ModelError> {
    let (m, sha, tensors) = artifact::load_tensors(dir)?;
    let bad = |message: String| ModelError::Invalid {
        what: "warm start",
        message: format!("{}: {message}", dir.display()),
    };
    if m.route != reader.meta().route_name {
        return Err(bad(format!(
            "the model was trained for route `{}`, the datasets are of `{}`",
            m.route,
            reader.meta().route_name
        )));
    }
    if m.backbone != *backbone.spec() {
        return Err(bad(format!(
            "the model's backbone is {} at {}x{} grid {:?}, this training's is {} at {}x{} grid {:?}",
            m.backbone.sha256,
            m.backbone.input_width,
            m.backbone.input_height,
            m.backbone.feature_grid,
            backbone.spec().sha256,
            backbone.spec().input_width,
            backbone.spec().input_height,
            backbone.spec().feature_grid
        )));
    }
    let spec = artifact::spec_of(&m);
    if spec.kind != req.head {
        return Err(bad(format!(
            "the model is a {} head, {} was asked for",
            spec.kind, req.head
        )));
    }
    if req.hidden.as_ref().is_some_and(|h| *h != spec.hidden) {
        return Err(bad(format!(
            "the model's hidden sizes are {:?}, {:?} were asked for",
            spec.hidden, req.hidden
        )));
    }
    if req.dropout.is_some_and(|d| d != spec.dropout) {
        return Err(bad(format!(
            "the model's dropout is {}, {:?} was asked for",
            spec.dropout, req.dropout
        )));
    }
    if m.frame_stride.max(1) != req.frame_stride.max(1) {
        return Err(bad(format!(
            "the model flies frames {} apart, this training takes every {}",
            m.frame_stride, req.frame_stride
        )));
    }
    Ok((spec, tensors, sha))
}

/// Whether `dir` looks like a model artifact folder.
pub fn is_artifact(dir: &Path) -> bool {
    dir.join(MANIFEST_FILE).is_file()
}

/// Frames whose label is at least this large (radians) count as turning in [`score_dataset`].
pub const TURN_LABEL_RAD: f32 = 0.3;

/// Squared error of a model's yaw over a group of frames.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct GroupError {
    /// Frames in the group.
    pub frames: usize,
    /// Mean squared error, rad².
    pub mse: f64,
    /// Mean of |label|, radians.
    pub mean_abs_label: f64,
    /// Mean of |prediction|, radians.
    pub mean_abs_pred: f64,
}

/// A model's open-loop errors on a dataset, split by path and by turning.
#[derive(Debug, Clone, PartialEq)]
pub struct ScoreReport {
    /// Frames scored (every `frame_stride`-th of each path, as trained).
    pub all: GroupError,
    /// Frames with |label| below [`TURN_LABEL_RAD`] (legs).
    pub legs: GroupError,
    /// Frames with |label| at least [`TURN_LABEL_RAD`] (corners).
    pub turns: GroupError,
    /// The optimal path (path 0) only.
    pub optimal_path: GroupError,
    /// The frame stride used (the model's).
    pub frame_stride: u32,
}

/// Scores a model open-loop on a dataset's frames with the model's own window and frame
/// stride (features from the cache, computed once otherwise): where its yaw errors are.
pub fn score_dataset(
    store: &Store,
    model_dir: &Path,
    dataset: &Path,
) -> Result<ScoreReport, ModelError> {
    let model = crate::Model::load_with_store(model_dir, store)?;
    let reader = DatasetReader::open(dataset).map_err(|e| ModelError::Dataset(e.to_string()))?;
    let stride = model.manifest().frame_stride.max(1);
    let (set, _, _) = cached_features(store, &reader, model.backbone(), stride, false)?;
    set.validate()?;
    let d = set.dim;
    let windows = set.windows(model.window());
    let mut preds = Vec::with_capacity(set.samples.len());
    for chunk in windows.chunks(256) {
        let w: Vec<Vec<&[f32]>> = chunk
            .iter()
            .map(|rows| {
                rows.iter()
                    .map(|&r| &set.features[r as usize * d..(r as usize + 1) * d])
                    .collect()
            })
            .collect();
        preds.extend(model.head_batch(&w)?);
    }
    let group = |keep: &dyn Fn(&crate::train::Sample) -> bool| {
        let mut g = GroupError::default();
        for (s, &p) in set.samples.iter().zip(&preds) {
            if keep(s) {
                let y = f64::from(s.yaw);
                g.frames += 1;
                g.mse += (p - y).powi(2);
                g.mean_abs_label += y.abs();
                g.mean_abs_pred += p.abs();
            }
        }
        let n = g.frames.max(1) as f64;
        g.mse /= n;
        g.mean_abs_label /= n;
        g.mean_abs_pred /= n;
        g
    };
    Ok(ScoreReport {
        all: group(&|_| true),
        legs: group(&|s| s.yaw.abs() < TURN_LABEL_RAD),
        turns: group(&|s| s.yaw.abs() >= TURN_LABEL_RAD),
        optimal_path: group(&|s| s.path == 0),
        frame_stride: stride,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::backbone::tests::test_store;
    use crate::model::{Model, Policy};
    use crate::weights::tests::tiny_weights;
    use skylane_core::Pose;
    use skylane_dataset::{CameraInfo, DatasetMeta, DatasetWriter, Frame, FrameLabel};
    use std::sync::Arc;

    fn meta(w: u32, h: u32) -> DatasetMeta {
        DatasetMeta {
            format_version: skylane_dataset::DATASET_FORMAT_VERSION,
            route_toml: String::new(),
            route_name: "synthetic".into(),
            camera: CameraInfo {
                width: w,
                height: h,
                hfov_deg: 90.0,
            },
            aux_paths: 3,
            seed: 1,
            time_step_s: 0.25,
            sim_version: "test".into(),
            extra: Default::default(),
        }
    }

    /// Frames whose left/right brightness encodes the yaw.
    fn write_dataset(path: &Path, paths: u32, steps: u32) {
        let mut w = DatasetWriter::create(path, &meta(64, 32)).expect("create");
        for p in 0..paths {
            for s in 0..steps {
                let yaw = ((p * 7 + s * 3) % 11) as f64 / 10.0 - 0.5;
                let left = (128.0 + yaw * 200.0) as u8;
                let img = image::RgbImage::from_fn(64, 32, |x, _| {
                    if x < 32 {
                        image::Rgb([left, left, left])
                    } else {
                        image::Rgb([128, 90, 60])
                    }
                });
                w.write(&Frame {
                    path: p,
                    step: s,
                    time_s: f64::from(s) * 0.25,
                    pose: Pose::new(0.0, f64::from(s), 5.0, 0.0),
                    label: FrameLabel {
                        yaw_rad: yaw,
                        next_waypoint: 1,
                    },
                    image: img,
                })
                .expect("write");
            }
        }
        w.finish().expect("finish");
    }

    #[test]
    fn several_datasets_and_a_warm_start_are_recorded_beside_the_manifest() {
        let (dir, store) = test_store();
        let wf = dir.path().join("tiny.safetensors");
        std::fs::write(
            &wf,
            tiny_weights([3, 4, 4, 6, 6], 17)
                .to_safetensors()
                .expect("st"),
        )
        .expect("w");
        store.import_backbone(&wf, true).expect("import");
        let a = dir.path().join("a.mcap");
        write_dataset(&a, 3, 10);
        // A second dataset of the same route whose metadata names the flight it came from.
        let b = dir.path().join("b.mcap");
        {
            let mut m = meta(64, 32);
            let src = skylane_dataset::provenance::FlightSource {
                path: 1,
                drone_id: "d".into(),
                flight_id: "f1".into(),
                log_file: "f1.mcap".into(),
                log_sha256: "ab".repeat(32),
                model_sha256: "cd".repeat(32),
                frames: 8,
                pose_source: skylane_dataset::provenance::PoseSource::SimulatorTruth,
                truncated: false,
            };
            m.extra.insert(
                skylane_dataset::provenance::META_EXTRA_FLIGHTS.into(),
                serde_json::to_string(&vec![src]).expect("json"),
            );
            let mut w = DatasetWriter::create(&b, &m).expect("create");
            for s in 0..8u32 {
                w.write(&Frame {
                    path: 1,
                    step: s * 2,
                    time_s: f64::from(s) * 0.5,
                    pose: Pose::new(1.0, f64::from(s), 5.0, 0.3),
                    label: FrameLabel {
                        yaw_rad: -0.2,
                        next_waypoint: 1,
                    },
                    image: image::RgbImage::from_pixel(64, 32, image::Rgb([40, 90, 200])),
                })
                .expect("write");
            }
            w.finish().expect("finish");
        }
        let req = TrainRequest {
            dataset: a.clone(),
            head: HeadKind::Fcnn,
            hidden: Some(vec![8]),
            dropout: None,
            out: dir.path().join("m0"),
            backbone: BackboneConfig {
                input_width: 64,
                input_height: 32,
                grid: [1, 2],
                threads: 1,
            },
            backbone_sha256: None,
            frame_stride: 1,
            train: TrainConfig {
                epochs: 2,
                progress: false,
                ..TrainConfig::default()
            },
        };
        let r0 = train_dataset(&store, &req).expect("train on one");
        assert!(TrainingRecord::read(&req.out).expect("read").is_none());
        assert_eq!(r0.manifest.dataset_sha256, sha256_file(&a));
        // Both datasets, warm-started from the first model.
        let req1 = TrainRequest {
            out: dir.path().join("m1"),
            hidden: None,
            ..req.clone()
        };
        let r1 = train_datasets(&store, &req1, std::slice::from_ref(&b), Some(&req.out))
            .expect("train on two");
        assert_eq!(r1.frames, 30 + 8);
        let rec = TrainingRecord::read(&req1.out)
            .expect("read")
            .expect("a record");
        assert_eq!(rec.datasets.len(), 2);
        assert_eq!(rec.datasets[1].path_offset, DATASET_PATH_STRIDE);
        assert_eq!(rec.datasets[1].frames, 8);
        assert_eq!(rec.datasets[1].flights[0].flight_id, "f1");
        assert_eq!(rec.init_model_sha256.as_deref(), Some(r0.sha256.as_str()));
        assert_eq!(r1.manifest.dataset_sha256, rec.digest().expect("digest"));
        assert_eq!(r1.manifest.hidden, vec![8], "the initial model's sizes");
        // The artifact loads and flies.
        let model = Model::load_with_store(&req1.out, &store).expect("load");
        assert_eq!(model.sha256(), r1.sha256);
        // A warm start of another head, or of other sizes, is refused by name.
        let e = train_datasets(
            &store,
            &TrainRequest {
                head: HeadKind::Gru { steps: 2 },
                out: dir.path().join("m2"),
                ..req.clone()
            },
            &[],
            Some(&req.out),
        )
        .expect_err("other head");
        assert!(e.to_string().contains("head"), "{e}");
        let e = train_datasets(
            &store,
            &TrainRequest {
                hidden: Some(vec![4]),
                out: dir.path().join("m2"),
                ..req.clone()
            },
            &[],
            Some(&req.out),
        )
        .expect_err("other sizes");
        assert!(e.to_string().contains("hidden"), "{e}");
        // A dataset of another route is refused by name.
        let c = dir.path().join("c.mcap");
        {
            let mut m = meta(64, 32);
            m.route_name = "elsewhere".into();
            let mut w = DatasetWriter::create(&c, &m).expect("create");
            w.write(&Frame {
                path: 0,
                step: 0,
                time_s: 0.0,
                pose: Pose::new(0.0, 0.0, 5.0, 0.0),
                label: FrameLabel {
                    yaw_rad: 0.0,
                    next_waypoint: 1,
                },
                image: image::RgbImage::new(64, 32),
            })
            .expect("write");
            w.finish().expect("finish");
        }
        let e = train_datasets(&store, &req1, &[c], None).expect_err("other route");
        assert!(e.to_string().contains("elsewhere"), "{e}");
        // Trained again on one dataset, the folder keeps no stale record.
        train_dataset(&store, &req1).expect("again");
        assert!(TrainingRecord::read(&req1.out).expect("read").is_none());
    }

    fn sha256_file(p: &Path) -> String {
        skylane_dataset::sha256_file(p).expect("sha")
    }

    #[test]
    fn stride_one_reuses_a_coarser_cache_and_equals_a_fresh_extraction() {
        let (dir, store) = test_store();
        let wf = dir.path().join("tiny.safetensors");
        std::fs::write(
            &wf,
            tiny_weights([3, 4, 4, 6, 6], 5)
                .to_safetensors()
                .expect("st"),
        )
        .expect("w");
        let stored = store.import_backbone(&wf, true).expect("import").stored;
        let ds = dir.path().join("d.mcap");
        write_dataset(&ds, 3, 10);
        let reader = DatasetReader::open(&ds).expect("open");
        let bb = Backbone::from_store(
            &store,
            &stored,
            BackboneConfig {
                input_width: 64,
                input_height: 32,
                grid: [1, 2],
                threads: 1,
            },
        )
        .expect("backbone");
        let (s3, cached3, _) = cached_features(&store, &reader, &bb, 3, false).expect("stride 3");
        assert!(!cached3);
        assert_eq!(s3.samples.len(), 3 * 4, "steps 0, 3, 6, 9 of 3 paths");
        // Stride 1 with the stride-3 cache present: reuses its rows, runs the rest.
        let (s1, cached1, _) = cached_features(&store, &reader, &bb, 1, false).expect("stride 1");
        assert!(!cached1);
        let fresh = crate::features::extract(&reader, &bb, 1, false).expect("fresh");
        assert_eq!(s1.samples, fresh.samples, "same rows in dataset order");
        assert_eq!(s1.samples.len(), 30);
        for (a, b) in s1.features.iter().zip(&fresh.features) {
            assert!((a - b).abs() <= 1e-5 * b.abs().max(1.0), "{a} vs {b}");
        }
        // And the reused rows are the stride-3 cache's own.
        for (i, s) in s1.samples.iter().enumerate() {
            if let Some(j) = s3.samples.iter().position(|t| t == s) {
                assert_eq!(
                    s1.features[i * s1.dim..(i + 1) * s1.dim],
                    s3.features[j * s3.dim..(j + 1) * s3.dim]
                );
            }
        }
    }

    #[test]
    fn train_from_dataset_caches_features_and_loads() {
        let (dir, store) = test_store();
        let wf = dir.path().join("tiny.safetensors");
        std::fs::write(
            &wf,
            tiny_weights([3, 4, 4, 6, 6], 31)
                .to_safetensors()
                .expect("st"),
        )
        .expect("w");
        store.import_backbone(&wf, true).expect("import");
        let ds = dir.path().join("d.mcap");
        write_dataset(&ds, 4, 12);
        let req = TrainRequest {
            dataset: ds.clone(),
            head: HeadKind::Gru { steps: 2 },
            hidden: Some(vec![8]),
            dropout: None,
            out: dir.path().join("model"),
            backbone: BackboneConfig {
                input_width: 64,
                input_height: 32,
                grid: [1, 2],
                threads: 1,
            },
            backbone_sha256: None,
            frame_stride: 1,
            train: TrainConfig {
                epochs: 3,
                progress: false,
                ..TrainConfig::default()
            },
        };
        let r = train_dataset(&store, &req).expect("train");
        assert!(!r.features_cached);
        assert_eq!(r.frames, 48);
        assert_eq!(r.manifest.route, "synthetic");
        assert!(r.manifest.val_loss.is_finite());
        assert!(req.out.join(CURVE_CSV).is_file() && req.out.join(CURVE_PNG).is_file());
        let r2 = train_dataset(
            &store,
            &TrainRequest {
                head: HeadKind::Fcnn,
                hidden: None,
                ..req.clone()
            },
        )
        .expect("train again");
        assert!(r2.features_cached, "second head reuses the cached features");
        let model = Arc::new(Model::load_with_store(&req.out, &store).expect("load"));
        assert_eq!(model.sha256(), r2.sha256);
        let mut p = Policy::new(model.clone());
        let y = p.step(&image::RgbImage::new(64, 32)).expect("step");
        assert!(y.is_finite());

        // Scoring the model on its dataset: the groups partition the frames, and the MSE
        // is the mean over frames of (head output - label)².
        let sc = score_dataset(&store, &req.out, &ds).expect("score");
        assert_eq!(sc.all.frames, 48);
        assert_eq!(sc.legs.frames + sc.turns.frames, 48);
        assert_eq!(sc.optimal_path.frames, 12);
        assert!(sc.all.mse.is_finite() && sc.all.mse >= 0.0);
        let n = sc.all.frames as f64;
        let recombined =
            (sc.legs.mse * sc.legs.frames as f64 + sc.turns.mse * sc.turns.frames as f64) / n;
        assert!((recombined - sc.all.mse).abs() < 1e-9, "{sc:?}");

        // A dataset whose frames have no labels (images only) is refused by name.
        let empty = dir.path().join("unlabelled.mcap");
        {
            let f = std::fs::File::create(&empty).expect("create");
            let mut log =
                skylane_dataset::LogWriter::new(std::io::BufWriter::new(f), &empty, 1 << 20)
                    .expect("log");
            let ch = log
                .add_topic(
                    skylane_dataset::TOPIC_IMAGE,
                    skylane_dataset::TopicKind::RawImage,
                )
                .expect("topic");
            log.write_image(ch, 0, 0, &image::RgbImage::new(64, 32))
                .expect("image");
            let json = serde_json::to_string(&meta(64, 32)).expect("json");
            log.write_metadata(
                skylane_dataset::META_RECORD,
                [("json".to_string(), json)].into(),
            )
            .expect("meta");
            log.finish().expect("finish");
        }
        let e = train_dataset(
            &store,
            &TrainRequest {
                dataset: empty,
                ..req.clone()
            },
        )
        .expect_err("empty");
        assert!(e.to_string().contains("no labelled frames"), "{e}");
    }
}
