//! Training a head on cached features, with the paper's defaults (section 3.1): Adam
//! ([`FusedAdam`], the same arithmetic as PyTorch's), lr 1e-4 halved every 25 epochs, batch 64, 100
//! epochs, MSE on the relative yaw. Validation uses held-out envelope *paths* (never frames
//! of a path that is also trained on). A seed fixes initialisation, path split, shuffling and
//! dropout, so a run is repeatable.

use crate::adam::{AdamConfig, FusedAdam};
use crate::error::ModelError;
use crate::heads::{init_varmap, trainable_vars, HeadNet, HeadSpec};
use candle_core::{DType, Device, Tensor};
use candle_nn::{Optimizer, VarBuilder, VarMap};
use indicatif::{ProgressBar, ProgressStyle};
use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use skylane_core::params;
use skylane_core::wire::HeadKind;
use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::path::Path;

/// Fraction of the envelope paths held out for validation (at least one path).
pub const DEFAULT_VAL_FRACTION: f64 = 0.2;
/// Default training seed.
pub const DEFAULT_SEED: u64 = 0;
/// Samples per forward pass when computing the validation loss.
pub const EVAL_BATCH: usize = 1024;
/// Size of the loss-curve plot, pixels.
pub const PLOT_SIZE: (u32, u32) = (800, 500);

/// Where each cached feature row comes from and its label.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Sample {
    /// Path index in the dataset (0 = optimal path, 1.. = envelope paths).
    pub path: u32,
    /// Frame index within the path.
    pub step: u32,
    /// Label: relative yaw, radians.
    pub yaw: f32,
}

/// Features of a dataset (one row per frame) with their samples.
#[derive(Debug, Clone)]
pub struct FeatureSet {
    /// Feature length.
    pub dim: usize,
    /// `samples.len() · dim` values, row-major.
    pub features: Vec<f32>,
    /// One per row.
    pub samples: Vec<Sample>,
}

impl FeatureSet {
    /// Checks sizes, finiteness and that there is something to train on.
    pub fn validate(&self) -> Result<(), ModelError> {
        if self.samples.is_empty() {
            return Err(ModelError::Dataset("no frames".into()));
        }
        if self.dim == 0 || self.features.len() != self.samples.len() * self.dim {
            return Err(ModelError::Dataset(format!(
                "{} feature values for {} frames of {} features",
                self.features.len(),
                self.samples.len(),
                self.dim
            )));
        }
        if let Some(s) = self.samples.iter().find(|s| !s.yaw.is_finite()) {
            return Err(ModelError::Dataset(format!(
                "label of path {} step {} is {}",
                s.path, s.step, s.yaw
            )));
        }
        if self.features.iter().any(|v| !v.is_finite()) {
            return Err(ModelError::Dataset("non-finite feature values".into()));
        }
        Ok(())
    }

    /// For each row, the rows of its window of `t` frames (same path, consecutive steps,
    /// oldest first; before the path's first frame the first frame repeats).
    pub fn windows(&self, t: usize) -> Vec<Vec<u32>> {
        let mut by_path: HashMap<u32, BTreeMap<u32, u32>> = HashMap::new();
        for (i, s) in self.samples.iter().enumerate() {
            by_path.entry(s.path).or_default().insert(s.step, i as u32);
        }
        self.samples
            .iter()
            .enumerate()
            .map(|(i, s)| {
                let steps = &by_path[&s.path];
                let ordered: Vec<u32> = steps
                    .range(..=s.step)
                    .rev()
                    .take(t)
                    .map(|(_, &r)| r)
                    .collect();
                let mut w: Vec<u32> = ordered.into_iter().rev().collect();
                while w.len() < t {
                    w.insert(0, w.first().copied().unwrap_or(i as u32));
                }
                w
            })
            .collect()
    }
}

/// Training settings; the defaults are the paper's.
#[derive(Debug, Clone)]
pub struct TrainConfig {
    /// Epochs.
    pub epochs: usize,
    /// Mini-batch size.
    pub batch_size: usize,
    /// Initial learning rate.
    pub learning_rate: f64,
    /// The learning rate halves every this many epochs.
    pub lr_halve_every: usize,
    /// Seed for initialisation, split, shuffling and dropout.
    pub seed: u64,
    /// Fraction of envelope paths held out for validation.
    pub val_fraction: f64,
    /// Train and validate on the samples at every this many steps of each path only (1:
    /// every frame of the feature set). A GRU's windows still take their frames from every
    /// row, so they stay as consecutive as the features; only the labels thin out.
    pub sample_stride: u32,
    /// Show a progress bar.
    pub progress: bool,
}

impl Default for TrainConfig {
    fn default() -> Self {
        TrainConfig {
            epochs: params::EPOCHS,
            batch_size: params::BATCH_SIZE,
            learning_rate: params::LEARNING_RATE,
            lr_halve_every: params::LR_HALVE_EVERY_EPOCHS,
            seed: DEFAULT_SEED,
            val_fraction: DEFAULT_VAL_FRACTION,
            sample_stride: 1,
            progress: true,
        }
    }
}

/// Losses after one epoch.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EpochLoss {
    /// Epoch, from 1.
    pub epoch: usize,
    /// Mean training MSE over the epoch's batches (with dropout), rad².
    pub train: f64,
    /// Validation MSE at the end of the epoch, rad².
    pub val: f64,
    /// Learning rate used.
    pub lr: f64,
    /// Wall time of the epoch, seconds.
    pub seconds: f64,
}

/// A trained head.
pub struct Trained {
    /// The head's spec.
    pub spec: HeadSpec,
    /// Its variables (all tensors, by name).
    pub vars: VarMap,
    /// The loss curve.
    pub curve: Vec<EpochLoss>,
    /// Paths trained on.
    pub train_paths: Vec<u32>,
    /// Paths validated on.
    pub val_paths: Vec<u32>,
}

impl std::fmt::Debug for Trained {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Trained")
            .field("spec", &self.spec)
            .field("epochs", &self.curve.len())
            .field("last", &self.curve.last())
            .finish()
    }
}

impl Trained {
    /// The final epoch's losses.
    pub fn last(&self) -> Option<&EpochLoss> {
        self.curve.last()
    }

    /// All tensors by name (for [`crate::artifact::save`]).
    pub fn tensors(&self) -> HashMap<String, Tensor> {
        match self.vars.data().lock() {
            Ok(d) => d
                .iter()
                .map(|(k, v)| (k.clone(), v.as_tensor().clone()))
                .collect(),
            Err(_) => HashMap::new(),
        }
    }
}

/// Splits paths: envelope paths (≠ 0) are held out for validation at `fraction`, at least
/// one; the optimal path 0 always trains.
pub fn split_paths(
    paths: &BTreeSet<u32>,
    fraction: f64,
    seed: u64,
) -> Result<(Vec<u32>, Vec<u32>), ModelError> {
    let mut envelope: Vec<u32> = paths.iter().copied().filter(|&p| p != 0).collect();
    if envelope.is_empty() || paths.len() < 2 {
        return Err(ModelError::Dataset(format!(
            "{} path(s), no envelope path to hold out for validation (need the optimal path and at least one envelope path)",
            paths.len()
        )));
    }
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5eed_5971);
    envelope.shuffle(&mut rng);
    let n_val = ((envelope.len() as f64 * fraction).round() as usize).clamp(1, envelope.len());
    let mut val: Vec<u32> = envelope[..n_val].to_vec();
    let mut train: Vec<u32> = paths.iter().copied().filter(|p| !val.contains(p)).collect();
    if train.is_empty() {
        return Err(ModelError::Dataset("no path left to train on".into()));
    }
    val.sort_unstable();
    train.sort_unstable();
    Ok((train, val))
}

fn gather(
    all: &Tensor,
    windows: &[Vec<u32>],
    rows: &[usize],
    kind: HeadKind,
) -> Result<Tensor, ModelError> {
    let t = windows.first().map_or(1, Vec::len);
    let idx: Vec<u32> = rows
        .iter()
        .flat_map(|&r| windows[r].iter().copied())
        .collect();
    let it = Tensor::from_vec(idx, rows.len() * t, &Device::Cpu)?;
    let x = all.index_select(&it, 0)?;
    Ok(match kind {
        HeadKind::Fcnn => x,
        HeadKind::Gru { .. } => x.reshape((rows.len(), t, all.dim(1)?))?,
    })
}

/// Mean squared error of the head on `rows` (no dropout); `all` is standardised.
fn eval_mse(
    net: &HeadNet,
    all: &Tensor,
    windows: &[Vec<u32>],
    labels: &[f32],
    rows: &[usize],
) -> Result<f64, ModelError> {
    let mut sum = 0.0;
    for chunk in rows.chunks(EVAL_BATCH) {
        let x = gather(all, windows, chunk, net.spec().kind)?;
        let y: Vec<f32> = chunk.iter().map(|&r| labels[r]).collect();
        let y = Tensor::from_vec(y, chunk.len(), &Device::Cpu)?;
        let d = (net.forward_standardized(&x, None)? - y)?;
        sum += f64::from(d.sqr()?.sum_all()?.to_scalar::<f32>()?);
    }
    Ok(sum / rows.len().max(1) as f64)
}

/// Trains a head of `spec` on `data`.
pub fn train(data: &FeatureSet, spec: &HeadSpec, cfg: &TrainConfig) -> Result<Trained, ModelError> {
    train_warm(data, spec, cfg, None)
}

/// Trains a head of `spec` on `data`, starting from `init`'s tensors (a trained head of the
/// same spec, by name: every tensor, its standardisation included, so the head starts out
/// computing exactly what it computed before) or, with `None`, from a fresh initialisation
/// and the training rows' standardisation ([`train`]).
pub fn train_warm(
    data: &FeatureSet,
    spec: &HeadSpec,
    cfg: &TrainConfig,
    init: Option<&HashMap<String, Tensor>>,
) -> Result<Trained, ModelError> {
    check_training(data, spec, cfg)?;
    let Split {
        train_paths,
        val_paths,
        train_rows,
        val_rows,
    } = split_rows(data, cfg)?;
    let (mean_f, std_f) = standardisation(data, &train_rows);

    let vars = init_varmap(spec, &mean_f, &std_f, cfg.seed)?;
    if let Some(init) = init {
        warm_start(&vars, spec, init)?;
    }
    let net = HeadNet::build(
        spec,
        &VarBuilder::from_varmap(&vars, DType::F32, &Device::Cpu),
    )?;
    let mut opt = FusedAdam::new(
        trainable_vars(&vars),
        AdamConfig {
            lr: cfg.learning_rate,
            ..AdamConfig::default()
        },
    )?;
    // Standardised once here, not in every batch's forward pass.
    let all = net.standardize(&Tensor::from_slice(
        &data.features,
        (data.samples.len(), data.dim),
        &Device::Cpu,
    )?)?;
    let windows = data.windows(spec.window());
    let labels: Vec<f32> = data.samples.iter().map(|s| s.yaw).collect();
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
    let bar = epoch_bar(cfg, spec);
    let mut order = train_rows.clone();
    let mut curve = Vec::with_capacity(cfg.epochs);
    for epoch in 1..=cfg.epochs {
        let t0 = std::time::Instant::now();
        let halvings = (epoch - 1) / cfg.lr_halve_every;
        let lr = cfg.learning_rate * 0.5f64.powi(halvings as i32);
        opt.set_learning_rate(lr);
        order.shuffle(&mut rng);
        let mut sum = 0.0;
        let mut count = 0usize;
        for batch in order.chunks(cfg.batch_size) {
            let x = gather(&all, &windows, batch, spec.kind)?;
            let y: Vec<f32> = batch.iter().map(|&r| labels[r]).collect();
            let y = Tensor::from_vec(y, batch.len(), &Device::Cpu)?;
            let pred = net.forward_standardized(&x, Some(&mut rng))?;
            let loss = (pred - y)?.sqr()?.mean_all()?;
            let l = f64::from(loss.to_scalar::<f32>()?);
            if !l.is_finite() {
                bar.abandon();
                return Err(ModelError::NonFinite {
                    what: "training",
                    value: l,
                    epoch,
                });
            }
            opt.backward_step(&loss)?;
            sum += l * batch.len() as f64;
            count += batch.len();
        }
        let train_loss = sum / count.max(1) as f64;
        let val_loss = eval_mse(&net, &all, &windows, &labels, &val_rows)?;
        if !val_loss.is_finite() {
            bar.abandon();
            return Err(ModelError::NonFinite {
                what: "validation",
                value: val_loss,
                epoch,
            });
        }
        let e = EpochLoss {
            epoch,
            train: train_loss,
            val: val_loss,
            lr,
            seconds: t0.elapsed().as_secs_f64(),
        };
        bar.set_message(format!("loss {train_loss:.5} val {val_loss:.5}"));
        bar.inc(1);
        tracing::debug!(?e, "epoch");
        curve.push(e);
    }
    bar.finish();
    Ok(Trained {
        spec: spec.clone(),
        vars,
        curve,
        train_paths,
        val_paths,
    })
}

/// Checks the data, the spec and the training settings fit together.
fn check_training(data: &FeatureSet, spec: &HeadSpec, cfg: &TrainConfig) -> Result<(), ModelError> {
    data.validate()?;
    spec.validate()?;
    if spec.feature_dim != data.dim {
        return Err(ModelError::Invalid {
            what: "head",
            message: format!(
                "takes {} features, the data have {}",
                spec.feature_dim, data.dim
            ),
        });
    }
    if cfg.epochs == 0 || cfg.batch_size == 0 || cfg.lr_halve_every == 0 {
        return Err(ModelError::Invalid {
            what: "training config",
            message: format!("{cfg:?}: epochs, batch size and lr period must be > 0"),
        });
    }
    Ok(())
}

/// The paths trained and validated on, and their rows at the sample stride.
struct Split {
    train_paths: Vec<u32>,
    val_paths: Vec<u32>,
    train_rows: Vec<usize>,
    val_rows: Vec<usize>,
}

/// Splits `data` by path ([`split_paths`]) and keeps the rows at `cfg`'s sample stride.
fn split_rows(data: &FeatureSet, cfg: &TrainConfig) -> Result<Split, ModelError> {
    let paths: BTreeSet<u32> = data.samples.iter().map(|s| s.path).collect();
    let (train_paths, val_paths) = split_paths(&paths, cfg.val_fraction, cfg.seed)?;
    let sample_stride = cfg.sample_stride.max(1);
    let sampled = |i: &usize| data.samples[*i].step.is_multiple_of(sample_stride);
    let train_rows: Vec<usize> = (0..data.samples.len())
        .filter(|&i| train_paths.contains(&data.samples[i].path))
        .filter(sampled)
        .collect();
    let val_rows: Vec<usize> = (0..data.samples.len())
        .filter(|&i| val_paths.contains(&data.samples[i].path))
        .filter(sampled)
        .collect();
    if train_rows.is_empty() {
        return Err(ModelError::Dataset(format!(
            "no training sample at sample stride {sample_stride}"
        )));
    }
    tracing::info!(
        train_frames = train_rows.len(),
        val_frames = val_rows.len(),
        ?val_paths,
        "path split"
    );
    Ok(Split {
        train_paths,
        val_paths,
        train_rows,
        val_rows,
    })
}

/// Per feature, the mean and standard deviation over the training rows.
fn standardisation(data: &FeatureSet, train_rows: &[usize]) -> (Vec<f32>, Vec<f32>) {
    let d = data.dim;
    let mut mean = vec![0f64; d];
    let mut sq = vec![0f64; d];
    for &r in train_rows {
        for (j, &v) in data.features[r * d..(r + 1) * d].iter().enumerate() {
            mean[j] += f64::from(v);
            sq[j] += f64::from(v) * f64::from(v);
        }
    }
    let n = train_rows.len() as f64;
    let mean_f: Vec<f32> = mean.iter().map(|m| (m / n) as f32).collect();
    let std_f: Vec<f32> = mean
        .iter()
        .zip(&sq)
        .map(|(m, s)| ((s / n - (m / n) * (m / n)).max(0.0)).sqrt() as f32)
        .collect();
    (mean_f, std_f)
}

/// The epochs' progress bar (hidden unless `cfg.progress`).
fn epoch_bar(cfg: &TrainConfig, spec: &HeadSpec) -> ProgressBar {
    let bar = if cfg.progress {
        ProgressBar::new(cfg.epochs as u64)
    } else {
        ProgressBar::hidden()
    };
    if let Ok(style) = ProgressStyle::with_template(
        "{prefix} [{bar:30}] epoch {pos}/{len} {msg} ({elapsed}, eta {eta})",
    ) {
        bar.set_style(style.progress_chars("=> "));
    }
    bar.set_prefix(format!("train {}", spec.kind));
    bar
}

/// Overwrites every variable of `vars` (a head of `spec`) with the tensor of the same name
/// in `init`, which must hold exactly the spec's tensors at their shapes.
fn warm_start(
    vars: &VarMap,
    spec: &HeadSpec,
    init: &HashMap<String, Tensor>,
) -> Result<(), ModelError> {
    let expected = spec.tensors();
    if init.len() != expected.len() {
        return Err(ModelError::Invalid {
            what: "warm start",
            message: format!(
                "the initial head has {} tensors, a {} head of this spec has {}",
                init.len(),
                spec.kind,
                expected.len()
            ),
        });
    }
    let data = vars.data().lock().map_err(|_| ModelError::Invalid {
        what: "varmap",
        message: "poisoned".into(),
    })?;
    for (name, shape, _) in expected {
        let t = init
            .get(&name)
            .ok_or_else(|| ModelError::MissingTensor(name.clone()))?;
        if t.dims() != shape.as_slice() {
            return Err(ModelError::Shape {
                name,
                found: t.dims().to_vec(),
                expected: format!("{shape:?}"),
            });
        }
        let var = data
            .get(&name)
            .ok_or_else(|| ModelError::MissingTensor(name.clone()))?;
        var.set(&t.to_dtype(DType::F32)?)?;
    }
    Ok(())
}

/// Writes the loss curve as CSV (`epoch,train_mse,val_mse,lr,seconds`).
pub fn write_curve_csv(path: &Path, curve: &[EpochLoss]) -> Result<(), ModelError> {
    let mut s = String::from("epoch,train_mse,val_mse,lr,seconds\n");
    for e in curve {
        s.push_str(&format!(
            "{},{},{},{},{:.3}\n",
            e.epoch, e.train, e.val, e.lr, e.seconds
        ));
    }
    std::fs::write(path, s).map_err(|e| ModelError::io(path, e))
}

/// Plots the loss curve (log scale) as PNG: training red, validation blue.
pub fn write_curve_png(path: &Path, curve: &[EpochLoss]) -> Result<(), ModelError> {
    use plotters::prelude::*;
    let err = |e: String| ModelError::Plot(format!("{}: {e}", path.display()));
    if curve.is_empty() {
        return Err(err("empty curve".into()));
    }
    let lo = curve
        .iter()
        .flat_map(|e| [e.train, e.val])
        .fold(f64::INFINITY, f64::min)
        .max(1e-9);
    let hi = curve
        .iter()
        .flat_map(|e| [e.train, e.val])
        .fold(0.0, f64::max)
        .max(lo * 1.01);
    let root = BitMapBackend::new(path, PLOT_SIZE).into_drawing_area();
    root.fill(&WHITE).map_err(|e| err(e.to_string()))?;
    let x_max = curve.len().max(2);
    let mut chart = ChartBuilder::on(&root)
        .caption(
            "loss (MSE, rad²): train red, validation blue",
            ("sans-serif", 20),
        )
        .margin(10)
        .x_label_area_size(30)
        .y_label_area_size(60)
        .build_cartesian_2d(1..x_max, (lo..hi).log_scale())
        .map_err(|e| err(e.to_string()))?;
    chart
        .configure_mesh()
        .x_desc("epoch")
        .draw()
        .map_err(|e| err(e.to_string()))?;
    chart
        .draw_series(LineSeries::new(
            curve.iter().map(|e| (e.epoch, e.train)),
            &RED,
        ))
        .map_err(|e| err(e.to_string()))?;
    chart
        .draw_series(LineSeries::new(
            curve.iter().map(|e| (e.epoch, e.val)),
            &BLUE,
        ))
        .map_err(|e| err(e.to_string()))?;
    root.present().map_err(|e| err(e.to_string()))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::Rng;

    /// A synthetic task: yaw is a fixed linear function of the features plus the previous
    /// frame's (so a GRU can learn it), on 5 paths.
    fn synthetic(n_per_path: u32, dim: usize, seed: u64) -> FeatureSet {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let w: Vec<f32> = (0..dim).map(|_| rng.random_range(-1.0..1.0)).collect();
        let mut features = Vec::new();
        let mut samples = Vec::new();
        for path in 0..5u32 {
            for step in 0..n_per_path {
                let f: Vec<f32> = (0..dim).map(|_| rng.random_range(0.0..4.0)).collect();
                let yaw = f.iter().zip(&w).map(|(a, b)| (a - 2.0) * b).sum::<f32>() * 0.1;
                features.extend_from_slice(&f);
                samples.push(Sample { path, step, yaw });
            }
        }
        FeatureSet {
            dim,
            features,
            samples,
        }
    }

    fn quick(epochs: usize) -> TrainConfig {
        TrainConfig {
            epochs,
            learning_rate: 3e-3,
            lr_halve_every: 25,
            progress: false,
            ..TrainConfig::default()
        }
    }

    #[test]
    fn training_drives_loss_down_and_is_repeatable() {
        let data = synthetic(120, 16, 1);
        for kind in [HeadKind::Fcnn, HeadKind::Gru { steps: 2 }] {
            let spec = HeadSpec {
                kind,
                hidden: if kind == HeadKind::Fcnn {
                    vec![32]
                } else {
                    vec![16]
                },
                dropout: 0.0,
                feature_dim: 16,
            };
            let t = train(&data, &spec, &quick(15)).expect("train");
            let first = t.curve[0];
            let last = *t.last().expect("last");
            assert!(last.val < first.val * 0.5, "{kind}: {first:?} -> {last:?}");
            assert!(
                last.train < first.train * 0.5,
                "{kind}: {first:?} -> {last:?}"
            );
            // Validation paths are never trained on.
            assert!(t.val_paths.iter().all(|p| !t.train_paths.contains(p)));
            assert!(!t.val_paths.contains(&0));
            let t2 = train(&data, &spec, &quick(15)).expect("train");
            assert_eq!(t2.last().expect("l").val, last.val, "same seed, same run");
        }
    }

    #[test]
    fn a_warm_start_begins_where_the_initial_head_ended() {
        let data = synthetic(120, 16, 1);
        let spec = HeadSpec {
            kind: HeadKind::Fcnn,
            hidden: vec![32],
            dropout: 0.0,
            feature_dim: 16,
        };
        let first = train(&data, &spec, &quick(15)).expect("train");
        let init = first.tensors();
        // Zero epochs are refused, so compare the first epoch's validation loss: a warm start
        // begins at the trained head's loss, far below a fresh start's first epoch.
        let warm = train_warm(&data, &spec, &quick(1), Some(&init)).expect("warm");
        let cold = train(&data, &spec, &quick(1)).expect("cold");
        let trained_val = first.last().expect("last").val;
        let warm_val = warm.curve[0].val;
        assert!(
            warm_val < cold.curve[0].val * 0.5,
            "warm {warm_val} vs cold {}",
            cold.curve[0].val
        );
        assert!(warm_val < trained_val * 2.0, "{warm_val} vs {trained_val}");
        // The standardisation is the initial head's, not recomputed.
        let t = warm.tensors();
        let same = |n: &str| {
            let a = t[n]
                .flatten_all()
                .and_then(|x| x.to_vec1::<f32>())
                .expect("a");
            let b = init[n]
                .flatten_all()
                .and_then(|x| x.to_vec1::<f32>())
                .expect("b");
            a == b
        };
        assert!(same("input.mean") && same("input.std"));
        // A head of another spec is refused by name.
        let other = HeadSpec {
            hidden: vec![8],
            ..spec.clone()
        };
        let e = train_warm(&data, &other, &quick(1), Some(&init)).expect_err("shape");
        assert!(matches!(e, ModelError::Shape { .. }), "{e}");
        let gru = HeadSpec {
            kind: HeadKind::Gru { steps: 2 },
            hidden: vec![16],
            ..spec
        };
        assert!(train_warm(&data, &gru, &quick(1), Some(&init)).is_err());
    }

    #[test]
    fn bad_data_are_refused() {
        let spec = HeadSpec::default_for(HeadKind::Fcnn, 4);
        let empty = FeatureSet {
            dim: 4,
            features: vec![],
            samples: vec![],
        };
        let e = train(&empty, &spec, &quick(1)).expect_err("empty");
        assert!(e.to_string().contains("no frames"), "{e}");
        let mut one_path = synthetic(10, 4, 2);
        for s in &mut one_path.samples {
            s.path = 0;
        }
        let e = train(&one_path, &spec, &quick(1)).expect_err("one path");
        assert!(e.to_string().contains("envelope"), "{e}");
        let mut nan_label = synthetic(10, 4, 2);
        nan_label.samples[3].yaw = f32::NAN;
        let e = train(&nan_label, &spec, &quick(1)).expect_err("nan label");
        assert!(e.to_string().contains("NaN"), "{e}");
        // A learning rate that blows up gives a clear NaN/inf error, not a model.
        let data = synthetic(50, 4, 3);
        let cfg = TrainConfig {
            learning_rate: 1e30,
            ..quick(3)
        };
        let e = train(&data, &spec, &cfg).expect_err("diverge");
        assert!(matches!(e, ModelError::NonFinite { .. }), "{e}");
    }

    #[test]
    fn a_sample_stride_thins_the_labels_but_not_the_windows() {
        // The label of step s is a function of step s-1's features alone: a GRU learns it
        // only if its window holds the frame before, which a sample stride of 3 never labels.
        let mut data = synthetic(150, 8, 3);
        let d = data.dim;
        for i in (1..data.samples.len()).rev() {
            if data.samples[i].step == 0 {
                continue;
            }
            let prev = &data.features[(i - 1) * d..i * d];
            data.samples[i].yaw = (prev[0] - 2.0) * 0.2 + (prev[1] - 2.0) * 0.1;
        }
        let spec = HeadSpec {
            kind: HeadKind::Gru { steps: 2 },
            hidden: vec![16],
            dropout: 0.0,
            feature_dim: d,
        };
        let cfg = TrainConfig {
            sample_stride: 3,
            ..quick(30)
        };
        let t = train(&data, &spec, &cfg).expect("train");
        let (first, last) = (t.curve[0], *t.last().expect("last"));
        assert!(last.val < first.val * 0.5, "{first:?} -> {last:?}");
        // A stride that labels only each path's first step still trains (on those).
        let one = TrainConfig {
            sample_stride: 10_000,
            ..quick(1)
        };
        assert!(train(&data, &spec, &one).is_ok());
    }

    #[test]
    fn windows_stay_in_their_path() {
        let mut d = synthetic(3, 2, 4);
        d.samples.swap(0, 2); // rows out of step order
        let w = d.windows(2);
        // Row 2 now holds path 0 step 0: its window repeats itself.
        assert_eq!(w[2], vec![2, 2]);
        // Row 1 is path 0 step 1, its predecessor (step 0) is row 2.
        assert_eq!(w[1], vec![2, 1]);
        // Path 1 starts fresh.
        assert_eq!(w[3], vec![3, 3]);
    }

    #[test]
    fn curve_files() {
        let dir = tempfile::tempdir().expect("tmp");
        let curve: Vec<EpochLoss> = (1..=5)
            .map(|e| EpochLoss {
                epoch: e,
                train: 1.0 / e as f64,
                val: 1.2 / e as f64,
                lr: 1e-4,
                seconds: 0.1,
            })
            .collect();
        write_curve_csv(&dir.path().join("c.csv"), &curve).expect("csv");
        let csv = std::fs::read_to_string(dir.path().join("c.csv")).expect("read");
        assert_eq!(csv.lines().count(), 6);
        write_curve_png(&dir.path().join("c.png"), &curve).expect("png");
        let img = image::open(dir.path().join("c.png")).expect("png");
        assert_eq!(img.width(), PLOT_SIZE.0);
    }
}
