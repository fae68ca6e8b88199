//! `skylane train` end to end: dataset → cached backbone features → trained head → model
//! artifact folder with the loss curve (CSV and PNG).

use crate::artifact::{self, MANIFEST_FILE};
use crate::backbone::{Backbone, BackboneConfig};
use crate::error::ModelError;
use crate::features::cached_features;
use crate::heads::HeadSpec;
use crate::store::Store;
use crate::train::{train, write_curve_csv, write_curve_png, TrainConfig};
use skylane_core::wire::{HeadKind, ModelManifest, MODEL_MANIFEST_VERSION};
use skylane_dataset::DatasetReader;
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
    let reader =
        DatasetReader::open(&req.dataset).map_err(|e| ModelError::Dataset(e.to_string()))?;
    let stored = match &req.backbone_sha256 {
        Some(s) => store.resolve_backbone(s)?,
        None => store.default_backbone()?,
    };
    let backbone = Backbone::from_store(store, &stored, req.backbone)?;
    let t0 = Instant::now();
    let (set, cached, cache_path) = cached_features(
        store,
        &reader,
        &backbone,
        req.frame_stride,
        req.train.progress,
    )?;
    let features_s = t0.elapsed().as_secs_f64();
    tracing::info!(cache = %cache_path.display(), cached, frames = set.samples.len(), "features");
    let mut spec = HeadSpec::default_for(req.head, backbone.feature_dim());
    if let Some(h) = &req.hidden {
        spec.hidden = h.clone();
    }
    if let Some(d) = req.dropout {
        spec.dropout = d;
    }
    let t1 = Instant::now();
    let trained = train(&set, &spec, &req.train)?;
    let train_s = t1.elapsed().as_secs_f64();
    let last = *trained
        .last()
        .ok_or_else(|| ModelError::Dataset("no epoch trained".into()))?;
    let manifest = ModelManifest {
        format_version: MODEL_MANIFEST_VERSION,
        route: reader.meta().route_name.clone(),
        head: spec.kind,
        hidden: spec.hidden.clone(),
        dropout: spec.dropout,
        backbone: backbone.spec().clone(),
        dataset_sha256: reader.sha256().to_string(),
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
