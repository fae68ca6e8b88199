//! Calibration of the INT8 backbone's activation scales, and `skylane backbone quantize`
//! end to end.
//!
//! ```text
//! dataset frames (N, evenly spaced over every path) ─▶ backbone preprocessing (resize to
//!   the input size, f32 HWC 0–255: crate::backbone::push_frame)
//!   ─▶ fp32 graph with taps (crate::backbone::calibration_graph: each ReLU output)
//!   ─▶ one histogram per tensor (bins over [0, max), the range doubling as values grow)
//!   ─▶ threshold per tensor: percentile, or entropy (the KL divergence of TensorRT)
//!   ─▶ activation scales (crate::int8::ActivationType::relu); the normalised input is
//!      quantized over its whole possible range (crate::backbone::input_range)
//!   ─▶ Int8Weights::from_parent ─▶ store (file + manifest; `int8` selects it)
//! ```
//!
//! Percentile counts every value of a tensor, the ReLU's exact zeros included (as ONNX
//! Runtime's own calibrator does). Entropy leaves the zeros out: zero is exact at any
//! scale (it is the zero point), so only the positive values' distribution decides how much
//! of the tail to clip.

use crate::backbone::{
    calibration_graph, input_range, push_frame, session, tap_name, BackboneConfig, INPUT_NAME,
};
use crate::error::ModelError;
use crate::int8::{
    store_int8, ActQuant, ActivationType, CalibrationRecord, Int8Manifest, Int8Weights,
    INT8_MANIFEST_VERSION, WEIGHT_SCHEME,
};
use crate::store::{load_stored, Store, StoredBackbone};
use crate::weights::BackboneWeights;
use image::RgbImage;
use indicatif::{ProgressBar, ProgressStyle};
use ort::session::Session;
use ort::value::TensorRef;
use serde::{Deserialize, Serialize};
use skylane_dataset::DatasetReader;
use std::path::PathBuf;
use std::time::Instant;

/// Feature grid of the calibration graph (unused by calibration, which reads the
/// convolutions' outputs; 1x1 fits every input size).
pub const CALIBRATION_GRID: [u32; 2] = [1, 1];
/// Frames calibrated on when none is said.
pub const DEFAULT_CALIBRATION_FRAMES: usize = 256;
/// Bins of each activation's histogram.
pub const DEFAULT_HISTOGRAM_BINS: usize = 4096;
/// Percentile of the percentile method when none is said. Chosen by measured fidelity
/// (real VGG-16 calibrated on 256 blocks-1 frames at 128x72, cosine of INT8 to fp32
/// features on 16 held-out landscape-3 frames, mean at 128x72 / 256x144 / 512x288):
/// 99.99 → 0.9969 / 0.9971 / 0.9967, 99.999 → 0.9994 / 0.9991 / 0.9988, 99.9999 → 0.9995 /
/// 0.9994 / 0.9992, the maximum → 0.9994 / 0.9993 / 0.9992, entropy → 0.9988 / 0.9986 /
/// 0.9982. Clipping costs more than resolution here: the features are averages over the
/// grid, so the largest activations weigh most, and another route's frames reach further
/// than the calibration route's. 99.9999 matches the maximum while ignoring the top
/// millionth of the values (one outlier frame does not set a scale).
pub const DEFAULT_PERCENTILE: f64 = 99.9999;
/// Probability mass moved onto empty bins before the KL divergence (ONNX Runtime's and
/// MXNet's `smooth_distribution`).
pub const ENTROPY_SMOOTHING: f64 = 1e-4;

/// How a tensor's clipping threshold is chosen from its histogram.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "lowercase")]
pub enum CalibrationMethod {
    /// The value below which `percentile` % of the tensor's values lie.
    Percentile {
        /// In percent, e.g. 99.999.
        percentile: f64,
    },
    /// The threshold whose quantized distribution is closest to the measured one in
    /// Kullback–Leibler divergence (TensorRT's calibration).
    Entropy,
}

impl Default for CalibrationMethod {
    /// [`CalibrationMethod::Percentile`] at [`DEFAULT_PERCENTILE`].
    fn default() -> Self {
        CalibrationMethod::Percentile {
            percentile: DEFAULT_PERCENTILE,
        }
    }
}

impl std::fmt::Display for CalibrationMethod {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            CalibrationMethod::Percentile { percentile } => write!(f, "percentile {percentile}"),
            CalibrationMethod::Entropy => write!(f, "entropy (KL divergence)"),
        }
    }
}

/// A histogram of a non-negative tensor's values over `[0, bins · width)`; values of 0 or
/// less are counted apart. When a value beyond the range arrives, the range doubles (pairs
/// of bins merge), so no value is ever clipped and no second pass is needed.
#[derive(Debug, Clone, PartialEq)]
pub struct Histogram {
    bins: Vec<u64>,
    width: f64,
    zeros: u64,
    total: u64,
    max: f32,
}

impl Histogram {
    /// An empty histogram of `bins` bins (at least 2).
    pub fn new(bins: usize) -> Self {
        Histogram {
            bins: vec![0; bins.max(2)],
            width: 0.0,
            zeros: 0,
            total: 0,
            max: 0.0,
        }
    }

    /// Counts `values`; a non-finite value is an error naming `what`.
    pub fn add(&mut self, values: &[f32], what: &str) -> Result<(), ModelError> {
        let mut m = 0.0f32;
        for &v in values {
            if !v.is_finite() {
                return Err(ModelError::Invalid {
                    what: "calibration",
                    message: format!("{what} holds {v}"),
                });
            }
            m = m.max(v);
        }
        let n = self.bins.len();
        if m > 0.0 {
            if self.width == 0.0 {
                self.width = f64::from(m) / n as f64;
            }
            while f64::from(m) > self.width * n as f64 {
                for i in 0..n / 2 {
                    self.bins[i] = self.bins[2 * i] + self.bins[2 * i + 1];
                }
                if n % 2 == 1 {
                    self.bins[n / 2] = self.bins[n - 1];
                    self.bins[n / 2 + 1..].iter_mut().for_each(|b| *b = 0);
                } else {
                    self.bins[n / 2..].iter_mut().for_each(|b| *b = 0);
                }
                self.width *= 2.0;
            }
        }
        self.max = self.max.max(m);
        let inv = if self.width > 0.0 {
            1.0 / self.width
        } else {
            0.0
        };
        for &v in values {
            if v > 0.0 {
                let i = ((f64::from(v) * inv) as usize).min(n - 1);
                self.bins[i] += 1;
            } else {
                self.zeros += 1;
            }
        }
        self.total += values.len() as u64;
        Ok(())
    }

    /// The largest value seen.
    pub fn max(&self) -> f32 {
        self.max
    }

    /// Values counted.
    pub fn total(&self) -> u64 {
        self.total
    }

    /// The value below which `p` percent of all values (zeros included) lie: the upper edge
    /// of the bin where the cumulative count reaches it, at most the largest value.
    pub fn percentile(&self, p: f64) -> f32 {
        let target = ((p / 100.0).clamp(0.0, 1.0) * self.total as f64).ceil() as u64;
        let mut cum = self.zeros;
        if cum >= target {
            return (self.width as f32).min(self.max);
        }
        for (i, &b) in self.bins.iter().enumerate() {
            cum += b;
            if cum >= target {
                return (((i + 1) as f64 * self.width) as f32).min(self.max);
            }
        }
        self.max
    }

    /// The threshold minimising the KL divergence between the positive values'
    /// distribution clipped at it and that distribution quantized to `levels` steps.
    pub fn entropy_threshold(&self, levels: usize) -> f32 {
        let levels = levels.max(1);
        let last = match self.bins.iter().rposition(|&b| b > 0) {
            Some(l) => l,
            None => return self.max,
        };
        if last < levels {
            // No more bins than codes: nothing to gain by clipping.
            return self.max;
        }
        let h: Vec<f64> = self.bins[..=last].iter().map(|&b| b as f64).collect();
        let mut tail: Vec<f64> = vec![0.0; h.len() + 1];
        for i in (0..h.len()).rev() {
            tail[i] = tail[i + 1] + h[i];
        }
        let (mut best, mut best_i) = (f64::INFINITY, h.len());
        let mut p = Vec::with_capacity(h.len());
        let mut q = Vec::with_capacity(h.len());
        for i in levels..=h.len() {
            p.clear();
            p.extend_from_slice(&h[..i]);
            p[i - 1] += tail[i];
            // Merge the first i bins into `levels` groups (the remainder into the last),
            // then spread each group's count evenly over its non-empty bins.
            q.clear();
            q.resize(i, 0.0);
            let m = i / levels;
            for g in 0..levels {
                let start = g * m;
                let end = if g + 1 == levels { i } else { start + m };
                let total: f64 = h[start..end].iter().sum();
                let nz = p[start..end].iter().filter(|&&v| v > 0.0).count();
                if nz > 0 {
                    let each = total / nz as f64;
                    for j in start..end {
                        if p[j] > 0.0 {
                            q[j] = each;
                        }
                    }
                }
            }
            if let Some(kl) = kl_divergence(&p, &q) {
                if kl < best {
                    best = kl;
                    best_i = i;
                }
            }
        }
        ((best_i as f64 * self.width) as f32).min(self.max)
    }
}

/// Normalises and smooths a count vector ([`ENTROPY_SMOOTHING`] onto empty bins, taken
/// evenly from the others); `None` when it has no mass.
fn smooth(v: &[f64]) -> Option<Vec<f64>> {
    let sum: f64 = v.iter().sum();
    if sum <= 0.0 {
        return None;
    }
    let zeros = v.iter().filter(|&&x| x == 0.0).count();
    let nonzeros = v.len() - zeros;
    if nonzeros == 0 {
        return None;
    }
    let eps1 = ENTROPY_SMOOTHING * zeros as f64 / nonzeros as f64;
    Some(
        v.iter()
            .map(|&x| {
                let x = x / sum;
                if x == 0.0 {
                    ENTROPY_SMOOTHING
                } else {
                    (x - eps1).max(f64::MIN_POSITIVE)
                }
            })
            .collect(),
    )
}

/// KL(p ‖ q) of two count vectors after [`smooth`].
fn kl_divergence(p: &[f64], q: &[f64]) -> Option<f64> {
    let (p, q) = (smooth(p)?, smooth(q)?);
    Some(
        p.iter()
            .zip(&q)
            .map(|(&a, &b)| if a > 0.0 { a * (a / b).ln() } else { 0.0 })
            .sum(),
    )
}

/// Collects the activation histograms of an fp32 backbone over frames, then turns them
/// into the INT8 graph's activation quantization.
pub struct Calibrator {
    session: Session,
    cfg: BackboneConfig,
    normalisation: skylane_core::wire::Normalisation,
    histograms: Vec<Histogram>,
    frames: usize,
    input: Vec<f32>,
}

impl std::fmt::Debug for Calibrator {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Calibrator")
            .field("cfg", &self.cfg)
            .field("frames", &self.frames)
            .finish_non_exhaustive()
    }
}

impl Calibrator {
    /// A calibrator of weights `w` at `cfg`'s input size, with `bins` bins per histogram.
    pub fn new(
        store: &Store,
        w: &BackboneWeights,
        cfg: BackboneConfig,
        bins: usize,
    ) -> Result<Self, ModelError> {
        let graph = calibration_graph(w, &cfg)?;
        Ok(Calibrator {
            session: session(store, &graph, cfg.threads)?,
            cfg,
            normalisation: w.meta.normalisation.clone(),
            histograms: (0..w.convs.len()).map(|_| Histogram::new(bins)).collect(),
            frames: 0,
            input: Vec::new(),
        })
    }

    /// Runs one frame (preprocessed as the backbone's input) and counts its activations.
    pub fn add_frame(&mut self, img: &RgbImage) -> Result<(), ModelError> {
        self.input.clear();
        push_frame(&self.cfg, img, &mut self.input);
        let (w, h) = (
            self.cfg.input_width as usize,
            self.cfg.input_height as usize,
        );
        let t = TensorRef::from_array_view(([1usize, h, w, 3], self.input.as_slice()))?;
        let out = self.session.run(ort::inputs![INPUT_NAME => t])?;
        for (i, hist) in self.histograms.iter_mut().enumerate() {
            let name = tap_name(i + 1);
            let (_, data) = out[name.as_str()].try_extract_tensor::<f32>()?;
            hist.add(data, &name)?;
        }
        self.frames += 1;
        Ok(())
    }

    /// Frames counted so far.
    pub fn frames(&self) -> usize {
        self.frames
    }

    /// The histograms, one per convolution's ReLU output.
    pub fn histograms(&self) -> &[Histogram] {
        &self.histograms
    }

    /// The activation quantization: the input over its whole range, each ReLU output
    /// clipped at `method`'s threshold.
    pub fn finish(
        &self,
        method: CalibrationMethod,
        ty: ActivationType,
    ) -> Result<Vec<ActQuant>, ModelError> {
        if self.frames == 0 {
            return Err(ModelError::Invalid {
                what: "calibration",
                message: "no frames were calibrated on".into(),
            });
        }
        let levels = (ty.qmax() - ty.qmin()) as usize;
        let (lo, hi) = input_range(&self.normalisation);
        let mut out = vec![ty.range(lo, hi)];
        for h in &self.histograms {
            let t = match method {
                CalibrationMethod::Percentile { percentile } => h.percentile(percentile),
                CalibrationMethod::Entropy => h.entropy_threshold(levels),
            };
            out.push(ty.relu(t));
        }
        Ok(out)
    }
}

/// What `skylane backbone quantize` is asked.
#[derive(Debug, Clone)]
pub struct QuantizeRequest {
    /// The calibration dataset (MCAP, from `skylane collect`).
    pub dataset: PathBuf,
    /// Frames to calibrate on, evenly spaced over the dataset.
    pub frames: usize,
    /// How thresholds are chosen.
    pub method: CalibrationMethod,
    /// Bins per histogram.
    pub bins: usize,
    /// 8-bit type of the activations.
    pub activations: ActivationType,
    /// Backbone input size of the calibration runs, [width, height] (default: the
    /// dataset's frame size).
    pub input: Option<[u32; 2]>,
    /// ONNX Runtime threads (0 = all cores).
    pub threads: usize,
    /// The command line, for the manifest.
    pub command: String,
    /// Show a progress bar.
    pub progress: bool,
}

/// What [`quantize`] stored.
#[derive(Debug, Clone)]
pub struct QuantizeReport {
    /// The stored INT8 backbone.
    pub stored: StoredBackbone,
    /// Its manifest.
    pub manifest: Int8Manifest,
    /// Its weights and scales.
    pub weights: Int8Weights,
    /// Whether `int8` now selects it (its parent is the store's default backbone).
    pub selected_as_int8: bool,
}

/// Quantizes the fp32 backbone `parent` with activation scales calibrated on a dataset,
/// and stores the INT8 backbone beside it with its manifest.
pub fn quantize(
    store: &Store,
    parent: &StoredBackbone,
    req: &QuantizeRequest,
) -> Result<QuantizeReport, ModelError> {
    let w = load_stored(parent)?;
    let reader =
        DatasetReader::open(&req.dataset).map_err(|e| ModelError::Dataset(e.to_string()))?;
    let name = req.dataset.display().to_string();
    let total = reader.len();
    if total == 0 {
        return Err(ModelError::Dataset(format!("{name}: no frames")));
    }
    if req.frames == 0 {
        return Err(ModelError::Invalid {
            what: "calibration frames",
            message: "at least 1".into(),
        });
    }
    let n = req.frames.min(total);
    let cam = reader.meta().camera;
    let [iw, ih] = req.input.unwrap_or([cam.width, cam.height]);
    // The grid does not matter (the taps are the convolutions' outputs); 1x1 fits any size.
    let cfg = BackboneConfig {
        input_width: iw,
        input_height: ih,
        grid: CALIBRATION_GRID,
        threads: req.threads,
    };
    cfg.validate()?;
    let t0 = Instant::now();
    let mut cal = Calibrator::new(store, &w, cfg, req.bins)?;
    let bar = if req.progress {
        ProgressBar::new(n as u64)
    } else {
        ProgressBar::hidden()
    };
    if let Ok(s) = ProgressStyle::with_template(
        "calibrate [{bar:30}] {pos}/{len} frames {per_sec} ({elapsed}, eta {eta})",
    ) {
        bar.set_style(s.progress_chars("=> "));
    }
    // Frame j*total/n for j in 0..n: evenly over every path of the dataset.
    let mut next = 0usize;
    for (idx, frame) in reader.frames().enumerate() {
        if next >= n {
            break;
        }
        if idx != next * total / n {
            continue;
        }
        let frame = frame.map_err(|e| ModelError::Dataset(e.to_string()))?;
        if frame.image.width() == 0 || frame.image.height() == 0 {
            return Err(ModelError::Dataset(format!(
                "{name}: frame {} of path {} has no image",
                frame.step, frame.path
            )));
        }
        cal.add_frame(&frame.image)?;
        bar.inc(1);
        next += 1;
    }
    bar.finish_and_clear();
    let acts = cal.finish(req.method, req.activations)?;
    let q = Int8Weights::from_parent(&w, &parent.sha256, acts, req.activations)?;
    let bytes = q.to_safetensors()?;
    let manifest = Int8Manifest {
        format_version: INT8_MANIFEST_VERSION,
        sha256: crate::weights::sha256_hex(&bytes),
        id: q.meta.id.clone(),
        parent_sha256: parent.sha256.clone(),
        parent_id: w.meta.id.clone(),
        activations: req.activations,
        weights: WEIGHT_SCHEME.to_string(),
        calibration: CalibrationRecord {
            dataset: name,
            dataset_sha256: reader.sha256().to_string(),
            route: reader.meta().route_name.clone(),
            frames: cal.frames(),
            frames_in_dataset: total,
            input_size: [iw, ih],
            method: req.method,
            histogram_bins: req.bins,
            seconds: t0.elapsed().as_secs_f64(),
        },
        activation_scales: q.activations.iter().map(|a| a.scale).collect(),
        activation_zero_points: q.activations.iter().map(|a| a.zero_point).collect(),
        scales_sha256: q.scales_digest(),
        command: req.command.clone(),
        created_unix_s: std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_secs()),
    };
    let (stored, selected_as_int8) = store_int8(store, &bytes, &manifest)?;
    tracing::info!(sha256 = %stored.sha256, id = %q.meta.id, parent = %parent.sha256,
        frames = cal.frames(), method = %req.method, "INT8 backbone stored");
    Ok(QuantizeReport {
        stored,
        manifest,
        weights: q,
        selected_as_int8,
    })
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use skylane_dataset::{CameraInfo, DatasetMeta, DatasetWriter, Frame, FrameLabel};

    /// A synthetic scene: sky and ground gradients with random boxes in front, `w` x `h`.
    pub(crate) fn scene(seed: u64, w: u32, h: u32) -> RgbImage {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let horizon = rng.random_range(h / 3..h * 2 / 3);
        let mut img = RgbImage::from_fn(w, h, |_, y| {
            if y < horizon {
                let t = (y * 255 / horizon.max(1)) as u8;
                image::Rgb([120 + t / 4, 160 + t / 5, 230])
            } else {
                let t = ((y - horizon) * 255 / (h - horizon).max(1)) as u8;
                image::Rgb([70 + t / 3, 110 + t / 4, 60])
            }
        });
        for _ in 0..rng.random_range(2..7) {
            let (bw, bh) = (
                rng.random_range(w / 10..w / 3),
                rng.random_range(h / 6..h / 2),
            );
            let (x0, y0) = (rng.random_range(0..w - bw), rng.random_range(0..h - bh));
            let c: [u8; 3] = [rng.random(), rng.random(), rng.random()];
            for y in y0..y0 + bh {
                for x in x0..x0 + bw {
                    let shade = ((x - x0) * 60 / bw) as u8;
                    img.put_pixel(x, y, image::Rgb(c.map(|v| v.saturating_sub(shade))));
                }
            }
        }
        img
    }

    /// A real MCAP dataset (route `synthetic-{seed}`) of `n` scenes over 3 paths.
    pub(crate) fn scene_dataset(path: &std::path::Path, n: u32, w: u32, h: u32, seed: u64) {
        let meta = DatasetMeta {
            format_version: skylane_dataset::DATASET_FORMAT_VERSION,
            route_toml: String::new(),
            route_name: format!("synthetic-{seed}"),
            camera: CameraInfo {
                width: w,
                height: h,
                hfov_deg: 90.0,
            },
            aux_paths: 2,
            seed,
            time_step_s: 0.25,
            sim_version: "test".into(),
            extra: Default::default(),
        };
        let mut wr = DatasetWriter::create(path, &meta).expect("create");
        for s in 0..n {
            wr.write(&Frame {
                path: s / n.div_ceil(3),
                step: s % n.div_ceil(3),
                time_s: f64::from(s) * 0.25,
                pose: skylane_core::Pose::new(0.0, f64::from(s), 5.0, 0.0),
                label: FrameLabel {
                    yaw_rad: (f64::from(s % 7) - 3.0) * 0.1,
                    next_waypoint: 1,
                },
                image: scene(seed * 1000 + u64::from(s), w, h),
            })
            .expect("write");
        }
        wr.finish().expect("finish");
    }

    #[test]
    fn histogram_grows_without_losing_counts() {
        let mut h = Histogram::new(64);
        h.add(&[0.0, 0.5, 1.0], "t").expect("add");
        // 1000 larger values force several doublings of the range.
        let big: Vec<f32> = (0..1000).map(|i| i as f32 * 0.1).collect();
        h.add(&big, "t").expect("add");
        assert_eq!(h.total(), 1003);
        assert_eq!(h.zeros + h.bins.iter().sum::<u64>(), 1003);
        assert_eq!(h.max(), 99.9);
        assert!(
            h.width * 64.0 >= 99.9 && h.width * 32.0 < 99.9,
            "{}",
            h.width
        );
        // Percentiles come within a bin of the truth, never above the max.
        let p50 = h.percentile(50.0);
        assert!((p50 - 50.0).abs() <= h.width as f32 + 0.2, "{p50}");
        assert_eq!(h.percentile(100.0), 99.9);
        // Zeros count towards percentiles: with most values 0, the median is 0's bin.
        let mut z = Histogram::new(64);
        z.add(&[0.0; 900], "z").expect("add");
        z.add(&big[..100], "z").expect("add");
        assert!(z.percentile(50.0) <= z.width as f32 + 1e-6);
        let e = z.add(&[1.0, f32::NAN], "act3").expect_err("nan");
        assert!(e.to_string().contains("act3"), "{e}");
    }

    #[test]
    fn entropy_clips_a_thin_tail_but_keeps_the_bulk() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        // Exponential bulk (mean 1) and a few outliers out to 100.
        let mut v: Vec<f32> = (0..200_000)
            .map(|_| -(1.0 - rng.random::<f32>()).ln())
            .collect();
        v.extend((0..20).map(|i| 20.0 + i as f32 * 4.0));
        let mut h = Histogram::new(4096);
        h.add(&v, "t").expect("add");
        let t = h.entropy_threshold(255);
        assert!(t > 5.0, "clips the bulk: {t}");
        assert!(t < 50.0, "keeps the outliers: {t}");
        // A uniform distribution has no tail worth clipping.
        let u: Vec<f32> = (0..100_000).map(|_| rng.random::<f32>()).collect();
        let mut uh = Histogram::new(4096);
        uh.add(&u, "u").expect("add");
        assert!(
            uh.entropy_threshold(255) > 0.9 * uh.max(),
            "{}",
            uh.entropy_threshold(255)
        );
        // No more occupied bins than codes: nothing to clip.
        let mut few = Histogram::new(256);
        few.add(&[1.0, 2.0, 3.0], "f").expect("add");
        assert_eq!(few.entropy_threshold(255), 3.0);
    }
}
