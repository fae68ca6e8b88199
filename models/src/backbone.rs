//! The frozen backbone, run by ONNX Runtime: skylane writes the ONNX graph itself from
//! imported weights (normalisation inside the graph, 13 conv+ReLU, 5 max-pools, adaptive
//! average pooling of pool5 to a named grid, flatten) and runs it through `ort`.
//!
//! ```text
//! RgbImage (any size) ─resize─▶ f32 NHWC 0–255 ─▶ [ONNX Runtime: transpose, normalise,
//!     VGG-16 convolutions, pool5 ─▶ adaptive avg pool (rows x cols) ─▶ flatten] ─▶ features
//! ```
//! This is the frozen half of the network; the trainable half (the heads) lives in candle.
//! The same input and output serve both precisions: [`Backbone::from_store`] builds the
//! fp32 graph of imported weights or the INT8 QDQ graph of [`crate::int8`], by what the
//! stored file is ([`Precision`]).

use crate::error::ModelError;
use crate::onnx::{Attr, GraphBuilder};
use crate::store::{load_net, Store, StoredBackbone, StoredNet};
use crate::weights::{BackboneWeights, VGG16_BLOCKS};
use image::RgbImage;
use ort::session::builder::GraphOptimizationLevel;
use ort::session::Session;
use ort::value::TensorRef;
use skylane_core::params;
use skylane_core::wire::{BackboneSpec, Normalisation};
use std::path::PathBuf;
use std::sync::{Mutex, OnceLock};

/// Downsampling factor of VGG-16 at pool5 (five 2x2 max-pools).
pub const POOL5_STRIDE: u32 = 32;
/// Default feature grid (rows, cols) that pool5 is average-pooled to. Four columns keep
/// where the scene's structure lies left or right of the heading, which is what the yaw
/// depends on; 512 · 2 · 4 = 4096 features.
pub const DEFAULT_FEATURE_GRID: [u32; 2] = [2, 4];
/// Filter used to resize frames whose size differs from the backbone's input.
pub const RESIZE_FILTER: image::imageops::FilterType = image::imageops::FilterType::Triangle;
/// Name of the graph's input: float32 `[batch, height, width, 3]`, RGB, 0–255.
pub const INPUT_NAME: &str = "image";
/// Name of the graph's output: float32 `[batch, feature_dim]`.
pub const OUTPUT_NAME: &str = "features";

/// Shape of the backbone's computation: input size and feature grid.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct BackboneConfig {
    /// Input width, pixels (frames are resized to it).
    pub input_width: u32,
    /// Input height, pixels.
    pub input_height: u32,
    /// Adaptive-average-pool grid of pool5: [rows, cols].
    pub grid: [u32; 2],
    /// ONNX Runtime intra-op threads (0 = ONNX Runtime's default: all cores).
    pub threads: usize,
}

impl Default for BackboneConfig {
    /// The paper's 512x288 input and [`DEFAULT_FEATURE_GRID`].
    fn default() -> Self {
        BackboneConfig {
            input_width: params::IMAGE_WIDTH,
            input_height: params::IMAGE_HEIGHT,
            grid: DEFAULT_FEATURE_GRID,
            threads: 0,
        }
    }
}

impl BackboneConfig {
    /// pool5's spatial size (rows, cols) for this input.
    pub fn pool5(&self) -> (usize, usize) {
        (
            (self.input_height / POOL5_STRIDE) as usize,
            (self.input_width / POOL5_STRIDE) as usize,
        )
    }

    /// Checks that the grid fits pool5.
    pub fn validate(&self) -> Result<(), ModelError> {
        let (h, w) = self.pool5();
        let [r, c] = self.grid;
        if h == 0 || w == 0 {
            return Err(ModelError::Invalid {
                what: "input size",
                message: format!(
                    "{}x{} is smaller than {POOL5_STRIDE}x{POOL5_STRIDE}",
                    self.input_width, self.input_height
                ),
            });
        }
        if r == 0 || c == 0 || r as usize > h || c as usize > w {
            return Err(ModelError::Invalid {
                what: "feature grid",
                message: format!(
                    "{r}x{c} does not fit pool5 of {h}x{w} (input {}x{})",
                    self.input_width, self.input_height
                ),
            });
        }
        Ok(())
    }
}

/// The adaptive-average-pooling matrix `[h*w, rows*cols]` (PyTorch's bin rule: bin `i`
/// covers `floor(i*n/k) .. ceil((i+1)*n/k)`).
pub fn adaptive_pool_matrix(h: usize, w: usize, rows: usize, cols: usize) -> Vec<f32> {
    let bins = |n: usize, k: usize| -> Vec<(usize, usize)> {
        (0..k)
            .map(|i| ((i * n) / k, ((i + 1) * n).div_ceil(k)))
            .collect()
    };
    let (rb, cb) = (bins(h, rows), bins(w, cols));
    let mut m = vec![0.0f32; h * w * rows * cols];
    for (i, &(y0, y1)) in rb.iter().enumerate() {
        for (j, &(x0, x1)) in cb.iter().enumerate() {
            let v = 1.0 / ((y1 - y0) * (x1 - x0)) as f32;
            for y in y0..y1 {
                for x in x0..x1 {
                    m[(y * w + x) * rows * cols + i * cols + j] = v;
                }
            }
        }
    }
    m
}

/// Name of graph output `i` of [`calibration_graph`]: `0` is the normalised input, `1..=13`
/// the ReLU outputs of the 13 convolutions (the tensors an INT8 graph quantizes).
pub fn tap_name(i: usize) -> String {
    if i == 0 {
        "x0".to_string()
    } else {
        format!("act{}", i - 1)
    }
}

/// The range `[lo, hi]` of the normalised input over every possible pixel (0–255 in each
/// channel): what the INT8 graph's input quantization covers, so no frame is clipped.
pub fn input_range(n: &Normalisation) -> (f32, f32) {
    let (mut lo, mut hi) = (f32::INFINITY, f32::NEG_INFINITY);
    for c in 0..3 {
        let (a, b) = (n.scale / 255.0 / n.std[c], n.mean[c] / n.std[c]);
        for v in [-b, 255.0 * a - b] {
            lo = lo.min(v);
            hi = hi.max(v);
        }
    }
    (lo, hi)
}

/// Writes the graph's input and normalisation: [`INPUT_NAME`] NHWC 0–255 to NCHW
/// `(p/255·scale − mean)/std` = `p·a − b` per channel. Returns the normalised tensor's
/// name ([`tap_name`]`(0)`).
pub(crate) fn write_normalise(g: &mut GraphBuilder, n: &Normalisation) -> String {
    let a: Vec<f32> = (0..3).map(|c| n.scale / 255.0 / n.std[c]).collect();
    let b: Vec<f32> = (0..3).map(|c| n.mean[c] / n.std[c]).collect();
    g.init_f32("norm_scale", &[1, 3, 1, 1], &a);
    g.init_f32("norm_shift", &[1, 3, 1, 1], &b);
    g.node(
        "Transpose",
        &[INPUT_NAME],
        &["nchw"],
        &[("perm", Attr::Ints(vec![0, 3, 1, 2]))],
    );
    g.node("Mul", &["nchw", "norm_scale"], &["scaled"], &[]);
    let x0 = tap_name(0);
    g.node("Sub", &["scaled", "norm_shift"], &[&x0], &[]);
    x0
}

/// The attributes of VGG's 3x3 convolutions (padding 1, stride 1).
pub(crate) fn conv_attrs() -> [(&'static str, Attr); 3] {
    [
        ("kernel_shape", Attr::Ints(vec![3, 3])),
        ("pads", Attr::Ints(vec![1, 1, 1, 1])),
        ("strides", Attr::Ints(vec![1, 1])),
    ]
}

/// The attributes of VGG's 2x2 max-pools.
pub(crate) fn pool_attrs() -> [(&'static str, Attr); 2] {
    [
        ("kernel_shape", Attr::Ints(vec![2, 2])),
        ("strides", Attr::Ints(vec![2, 2])),
    ]
}

/// Writes the graph's tail from pool5 (`x`, float32 `[N, ch, h, w]`): the adaptive average
/// pool to the grid as one MatMul, flattened channel-major to [`OUTPUT_NAME`]; then encodes
/// the model with `taps` as extra outputs.
pub(crate) fn finish_graph(
    mut g: GraphBuilder,
    x: &str,
    ch: usize,
    cfg: &BackboneConfig,
    taps: &[String],
) -> Vec<u8> {
    let (h, wd) = cfg.pool5();
    let [rows, cols] = [cfg.grid[0] as usize, cfg.grid[1] as usize];
    g.init_i64("pool5_shape", &[3], &[0, ch as i64, (h * wd) as i64]);
    g.init_f32(
        "grid_pool",
        &[h * wd, rows * cols],
        &adaptive_pool_matrix(h, wd, rows, cols),
    );
    g.init_i64("flat_shape", &[2], &[0, (ch * rows * cols) as i64]);
    g.node("Reshape", &[x, "pool5_shape"], &["pool5_flat"], &[]);
    g.node("MatMul", &["pool5_flat", "grid_pool"], &["grid"], &[]);
    g.node("Reshape", &["grid", "flat_shape"], &[OUTPUT_NAME], &[]);
    let (hh, ww) = (cfg.input_height as usize, cfg.input_width as usize);
    let out_dims = [None, Some(ch * rows * cols)];
    let mut outputs: Vec<(&str, Option<&[Option<usize>]>)> = vec![(OUTPUT_NAME, Some(&out_dims))];
    outputs.extend(taps.iter().map(|t| (t.as_str(), None)));
    g.finish_outputs((INPUT_NAME, &[None, Some(hh), Some(ww), Some(3)]), &outputs)
}

fn fp32_graph(
    w: &BackboneWeights,
    cfg: &BackboneConfig,
    taps: bool,
) -> Result<Vec<u8>, ModelError> {
    w.validate()?;
    cfg.validate()?;
    let mut g = GraphBuilder::new();
    let mut x = write_normalise(&mut g, &w.meta.normalisation);
    let mut i = 0;
    for (blk, &convs) in VGG16_BLOCKS.iter().enumerate() {
        for _ in 0..convs {
            let c = &w.convs[i];
            let (wn, bn) = (format!("conv{i}.weight"), format!("conv{i}.bias"));
            g.init_f32(&wn, &[c.out_ch, c.in_ch, 3, 3], &c.weight);
            g.init_f32(&bn, &[c.out_ch], &c.bias);
            let y = g.fresh("conv");
            g.node("Conv", &[&x, &wn, &bn], &[&y], &conv_attrs());
            let r = tap_name(i + 1);
            g.node("Relu", &[&y], &[&r], &[]);
            x = r;
            i += 1;
        }
        let p = format!("pool{}", blk + 1);
        g.node("MaxPool", &[&x], &[&p], &pool_attrs());
        x = p;
    }
    let taps: Vec<String> = if taps {
        (1..=w.convs.len()).map(tap_name).collect()
    } else {
        Vec::new()
    };
    Ok(finish_graph(g, &x, w.out_channels(), cfg, &taps))
}

/// Writes the backbone's ONNX graph for these weights and this configuration.
/// Input [`INPUT_NAME`] float32 `[N, H, W, 3]` RGB 0–255; output [`OUTPUT_NAME`]
/// `[N, C·rows·cols]`, channel-major (as PyTorch's `flatten` of `[N, C, rows, cols]`).
pub fn backbone_graph(w: &BackboneWeights, cfg: &BackboneConfig) -> Result<Vec<u8>, ModelError> {
    fp32_graph(w, cfg, false)
}

/// The fp32 graph with the ReLU outputs of the 13 convolutions as extra outputs,
/// [`tap_name`]`(1..=13)`: what calibration measures (the normalised input's range is
/// known without measuring, [`input_range`]).
pub fn calibration_graph(w: &BackboneWeights, cfg: &BackboneConfig) -> Result<Vec<u8>, ModelError> {
    fp32_graph(w, cfg, true)
}

/// The graph of a stored network for this configuration: fp32 or INT8 QDQ.
pub fn graph_of(net: &StoredNet, cfg: &BackboneConfig) -> Result<Vec<u8>, ModelError> {
    match net {
        StoredNet::Fp32(w) => backbone_graph(w, cfg),
        StoredNet::Int8(q) => crate::int8::qdq_graph(q, cfg),
    }
}

/// Appends one frame, resized to `cfg`'s input size if needed, as f32 HWC 0–255: the
/// backbone's preprocessing (the rest happens inside the graph).
pub fn push_frame(cfg: &BackboneConfig, img: &RgbImage, out: &mut Vec<f32>) {
    let (w, h) = (cfg.input_width, cfg.input_height);
    if img.width() == w && img.height() == h {
        out.extend(img.as_raw().iter().map(|&p| f32::from(p)));
    } else {
        let r = image::imageops::resize(img, w, h, RESIZE_FILTER);
        out.extend(r.as_raw().iter().map(|&p| f32::from(p)));
    }
}

/// An ONNX Runtime session on `graph` with the backbone's settings: all graph
/// optimisations (level 3: QDQ fusion and the NHWC layout of the integer kernels included),
/// `threads` intra-op threads (0 = ONNX Runtime's default), nothing else, as Python's
/// `InferenceSession` with `ORT_ENABLE_ALL` gets.
pub(crate) fn session(store: &Store, graph: &[u8], threads: usize) -> Result<Session, ModelError> {
    let env = runtime_env(store)?;
    let mut b = Session::builder(env)?
        .with_optimization_level(GraphOptimizationLevel::Level3)
        .map_err(ort::Error::from)?;
    if threads > 0 {
        b = b.with_intra_threads(threads).map_err(ort::Error::from)?;
    }
    Ok(b.commit_from_memory(graph)?)
}

static ORT_ENV: OnceLock<Result<(PathBuf, ort::environment::Environment), String>> =
    OnceLock::new();

/// Loads libonnxruntime (once per process) from `$ORT_DYLIB_PATH` or the store, and
/// returns the library path.
pub fn init_runtime(store: &Store) -> Result<PathBuf, ModelError> {
    let r = ORT_ENV.get_or_init(|| {
        let lib = store.ort_library().map_err(|e| e.to_string())?;
        let builder =
            ort::init_from(&lib).map_err(|e| format!("cannot load {}: {e}", lib.display()))?;
        let env = builder
            .with_name("skylane")
            .build()
            .map_err(|e| format!("cannot create the environment: {e}"))?;
        tracing::info!(lib = %lib.display(), "ONNX Runtime loaded");
        Ok((lib, env))
    });
    match r {
        Ok((p, _)) => Ok(p.clone()),
        Err(e) => Err(ModelError::Runtime(e.clone())),
    }
}

fn runtime_env(store: &Store) -> Result<&'static ort::environment::Environment, ModelError> {
    init_runtime(store)?;
    match ORT_ENV.get() {
        Some(Ok((_, env))) => Ok(env),
        _ => Err(ModelError::Runtime("environment not initialised".into())),
    }
}

/// Numeric precision of a backbone's graph.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Precision {
    /// float32 convolutions (the imported weights as they are).
    Fp32,
    /// INT8 QDQ graph: per-channel int8 weights, calibrated 8-bit activations.
    Int8,
}

impl std::fmt::Display for Precision {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Precision::Fp32 => "fp32",
            Precision::Int8 => "int8",
        })
    }
}

/// The frozen backbone: an ONNX Runtime session on the graph written for one
/// configuration. Safe to share between threads (runs are serialised).
pub struct Backbone {
    session: Mutex<Session>,
    spec: BackboneSpec,
    cfg: BackboneConfig,
    precision: Precision,
    macs_per_frame: u64,
}

impl std::fmt::Debug for Backbone {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Backbone")
            .field("spec", &self.spec)
            .field("precision", &self.precision)
            .finish()
    }
}

impl Backbone {
    /// Loads the store's stored backbone `b` (fp32, or INT8 after [`crate::int8`]'s checks
    /// of its manifest and parent) and builds its session.
    pub fn from_store(
        store: &Store,
        b: &StoredBackbone,
        cfg: BackboneConfig,
    ) -> Result<Self, ModelError> {
        match load_net(b)? {
            StoredNet::Fp32(w) => Self::new(store, &w, &b.sha256, cfg),
            StoredNet::Int8(q) => {
                crate::int8::verify_stored(store, b, &q)?;
                Self::new_int8(store, &q, &b.sha256, cfg)
            }
        }
    }

    /// Builds the session for weights `w` (whose file sha256 is `sha256`).
    pub fn new(
        store: &Store,
        w: &BackboneWeights,
        sha256: &str,
        cfg: BackboneConfig,
    ) -> Result<Self, ModelError> {
        let graph = backbone_graph(w, &cfg)?;
        let session = session(store, &graph, cfg.threads)?;
        Ok(Self::from_parts(
            session,
            &w.meta.id,
            sha256,
            &w.meta.normalisation,
            w.out_channels(),
            cfg,
            Precision::Fp32,
            w.conv_macs(cfg.input_width, cfg.input_height),
        ))
    }

    /// Builds the session of an INT8 backbone `q` (whose file sha256 is `sha256`) without
    /// checking it against the store: [`Self::from_store`] does that.
    pub fn new_int8(
        store: &Store,
        q: &crate::int8::Int8Weights,
        sha256: &str,
        cfg: BackboneConfig,
    ) -> Result<Self, ModelError> {
        let graph = crate::int8::qdq_graph(q, &cfg)?;
        let session = session(store, &graph, cfg.threads)?;
        Ok(Self::from_parts(
            session,
            &q.meta.id,
            sha256,
            &q.meta.normalisation,
            q.out_channels(),
            cfg,
            Precision::Int8,
            q.conv_macs(cfg.input_width, cfg.input_height),
        ))
    }

    #[allow(clippy::too_many_arguments)]
    fn from_parts(
        session: Session,
        id: &str,
        sha256: &str,
        normalisation: &Normalisation,
        channels: usize,
        cfg: BackboneConfig,
        precision: Precision,
        macs_per_frame: u64,
    ) -> Self {
        let [rows, cols] = cfg.grid;
        let spec = BackboneSpec {
            id: id.to_string(),
            sha256: sha256.to_string(),
            input_width: cfg.input_width,
            input_height: cfg.input_height,
            feature_grid: cfg.grid,
            feature_dim: channels * (rows * cols) as usize,
            normalisation: normalisation.clone(),
        };
        Backbone {
            session: Mutex::new(session),
            spec,
            cfg,
            precision,
            macs_per_frame,
        }
    }

    /// Its precision (fp32 or INT8).
    pub fn precision(&self) -> Precision {
        self.precision
    }

    /// What this backbone is (recorded in each model's manifest).
    pub fn spec(&self) -> &BackboneSpec {
        &self.spec
    }

    /// Its configuration.
    pub fn config(&self) -> &BackboneConfig {
        &self.cfg
    }

    /// Length of one frame's feature vector.
    pub fn feature_dim(&self) -> usize {
        self.spec.feature_dim
    }

    /// Multiply-accumulates of the convolutions per frame (for FLOP/s figures).
    pub fn macs_per_frame(&self) -> u64 {
        self.macs_per_frame
    }

    /// Features of a batch of frames: `frames.len()` rows of [`Self::feature_dim`] values.
    pub fn features_batch(&self, frames: &[&RgbImage]) -> Result<Vec<Vec<f32>>, ModelError> {
        if frames.is_empty() {
            return Ok(Vec::new());
        }
        let (w, h) = (
            self.cfg.input_width as usize,
            self.cfg.input_height as usize,
        );
        let mut input = Vec::with_capacity(frames.len() * w * h * 3);
        for f in frames {
            push_frame(&self.cfg, f, &mut input);
        }
        let flat = self.run_raw(&input, frames.len())?;
        Ok(flat
            .chunks_exact(self.spec.feature_dim)
            .map(<[f32]>::to_vec)
            .collect())
    }

    /// Features of one frame.
    pub fn features(&self, frame: &RgbImage) -> Result<Vec<f32>, ModelError> {
        let mut v = self.features_batch(&[frame])?;
        v.pop()
            .ok_or_else(|| ModelError::Runtime("no output for the frame".into()))
    }

    /// Runs the graph on `n` frames already laid out as f32 NHWC 0–255; returns
    /// `n · feature_dim` values.
    pub fn run_raw(&self, nhwc: &[f32], n: usize) -> Result<Vec<f32>, ModelError> {
        let (w, h) = (
            self.cfg.input_width as usize,
            self.cfg.input_height as usize,
        );
        if nhwc.len() != n * h * w * 3 {
            return Err(ModelError::Invalid {
                what: "backbone input",
                message: format!("{} values for {n} frames of {w}x{h}x3", nhwc.len()),
            });
        }
        let t = TensorRef::from_array_view(([n, h, w, 3], nhwc))?;
        let mut s = self
            .session
            .lock()
            .map_err(|_| ModelError::Runtime("session lock poisoned".into()))?;
        let out = s.run(ort::inputs![INPUT_NAME => t])?;
        let (shape, data) = out[OUTPUT_NAME].try_extract_tensor::<f32>()?;
        let want = n * self.spec.feature_dim;
        if data.len() != want {
            return Err(ModelError::Runtime(format!(
                "backbone output has shape {shape:?}, expected [{n}, {}]",
                self.spec.feature_dim
            )));
        }
        Ok(data.to_vec())
    }
}

/// The nodes ONNX Runtime runs for `graph` after its optimisations (level 3, as the
/// backbone's sessions): how a QDQ graph was fused (`QLinearConv`, ...). `dir` holds the
/// optimized model file ONNX Runtime writes.
pub fn optimized_ops(
    store: &Store,
    graph: &[u8],
    dir: &std::path::Path,
) -> Result<Vec<crate::onnx::NodeOp>, ModelError> {
    let path = dir.join(format!("optimized-{}.onnx", std::process::id()));
    let env = runtime_env(store)?;
    let mut b = Session::builder(env)?
        .with_optimization_level(GraphOptimizationLevel::Level3)
        .map_err(ort::Error::from)?
        .with_optimized_model_path(&path)
        .map_err(ort::Error::from)?;
    drop(b.commit_from_memory(graph)?);
    let bytes = std::fs::read(&path).map_err(|e| ModelError::io(&path, e))?;
    let _ = std::fs::remove_file(&path);
    crate::onnx::read_node_ops(&bytes)
}

/// Side of the square matrices of [`measured_peak_gflops`].
pub const PEAK_MATMUL_N: usize = 2048;

/// The machine's measured peak: ONNX Runtime's (MLAS) f32 matmul of two
/// [`PEAK_MATMUL_N`]² matrices on all cores, GFLOP/s (median of 3 runs).
pub fn measured_peak_gflops(store: &Store) -> Result<f64, ModelError> {
    let n = PEAK_MATMUL_N;
    let mut g = GraphBuilder::new();
    let b: Vec<f32> = (0..n * n).map(|i| (i % 7) as f32 * 0.01).collect();
    g.init_f32("b", &[n, n], &b);
    g.node("MatMul", &["a", "b"], &["c"], &[]);
    let graph = g.finish(("a", &[Some(n), Some(n)]), ("c", &[Some(n), Some(n)]));
    let mut s = session(store, &graph, 0)?;
    let a: Vec<f32> = (0..n * n).map(|i| (i % 5) as f32 * 0.01).collect();
    let mut times = Vec::new();
    for i in 0..4 {
        let t = TensorRef::from_array_view(([n, n], a.as_slice()))?;
        let t0 = std::time::Instant::now();
        let out = s.run(ort::inputs!["a" => t])?;
        let el = t0.elapsed().as_secs_f64();
        drop(out);
        if i > 0 {
            times.push(el);
        }
    }
    times.sort_by(f64::total_cmp);
    Ok(2.0 * (n as f64).powi(3) / times[1] / 1e9)
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::weights::tests::{keras_onnx, tiny_weights};
    use rand::{Rng, SeedableRng};

    /// A store in a temporary folder; libonnxruntime from `ORT_DYLIB_PATH` (required).
    pub(crate) fn test_store() -> (tempfile::TempDir, Store) {
        let dir = tempfile::tempdir().expect("tmp");
        let store = Store::at(dir.path());
        if let Err(e) = init_runtime(&store) {
            panic!("this test needs ONNX Runtime: set ORT_DYLIB_PATH to libonnxruntime.so ({e})");
        }
        (dir, store)
    }

    /// Naive reference: normalise, 13 x (3x3 conv pad 1 + ReLU), 2x2 max-pools, adaptive
    /// average pool, flatten. `img` is HWC RGB 0–255.
    fn reference(
        w: &BackboneWeights,
        img: &[f32],
        h: usize,
        wd: usize,
        grid: [usize; 2],
    ) -> Vec<f32> {
        let n = &w.meta.normalisation;
        // CHW
        let mut x: Vec<f32> = vec![0.0; 3 * h * wd];
        for y in 0..h {
            for xx in 0..wd {
                for c in 0..3 {
                    let p = img[(y * wd + xx) * 3 + c];
                    x[c * h * wd + y * wd + xx] = (p / 255.0 * n.scale - n.mean[c]) / n.std[c];
                }
            }
        }
        let (mut hh, mut ww, mut ch) = (h, wd, 3);
        let mut i = 0;
        for &convs in &VGG16_BLOCKS {
            for _ in 0..convs {
                let c = &w.convs[i];
                let mut y = vec![0.0f32; c.out_ch * hh * ww];
                for o in 0..c.out_ch {
                    for py in 0..hh {
                        for px in 0..ww {
                            let mut acc = f64::from(c.bias[o]);
                            for ic in 0..ch {
                                for ky in 0..3 {
                                    for kx in 0..3 {
                                        let sy = py as isize + ky as isize - 1;
                                        let sx = px as isize + kx as isize - 1;
                                        if sy < 0
                                            || sx < 0
                                            || sy >= hh as isize
                                            || sx >= ww as isize
                                        {
                                            continue;
                                        }
                                        let v = x[ic * hh * ww + sy as usize * ww + sx as usize];
                                        let k = c.weight[((o * ch + ic) * 3 + ky) * 3 + kx];
                                        acc += f64::from(v) * f64::from(k);
                                    }
                                }
                            }
                            y[o * hh * ww + py * ww + px] = (acc as f32).max(0.0);
                        }
                    }
                }
                x = y;
                ch = c.out_ch;
                i += 1;
            }
            let (nh, nw) = (hh / 2, ww / 2);
            let mut y = vec![0.0f32; ch * nh * nw];
            for c in 0..ch {
                for py in 0..nh {
                    for px in 0..nw {
                        let mut m = f32::NEG_INFINITY;
                        for dy in 0..2 {
                            for dx in 0..2 {
                                m = m.max(x[c * hh * ww + (2 * py + dy) * ww + 2 * px + dx]);
                            }
                        }
                        y[c * nh * nw + py * nw + px] = m;
                    }
                }
            }
            x = y;
            hh = nh;
            ww = nw;
        }
        let [r, cc] = grid;
        let mut out = Vec::new();
        for c in 0..ch {
            for i in 0..r {
                for j in 0..cc {
                    let (y0, y1) = (i * hh / r, ((i + 1) * hh).div_ceil(r));
                    let (x0, x1) = (j * ww / cc, ((j + 1) * ww).div_ceil(cc));
                    let mut s = 0.0;
                    for y in y0..y1 {
                        for xx in x0..x1 {
                            s += x[c * hh * ww + y * ww + xx];
                        }
                    }
                    out.push(s / ((y1 - y0) * (x1 - x0)) as f32);
                }
            }
        }
        out
    }

    #[test]
    fn tiny_vgg_in_both_formats_matches_naive_reference() {
        let (dir, store) = test_store();
        let w = tiny_weights([3, 4, 4, 5, 6], 11);
        let onnx_path = dir.path().join("tiny.onnx");
        std::fs::write(&onnx_path, keras_onnx(&w)).expect("write");
        let st_path = dir.path().join("tiny.safetensors");
        std::fs::write(&st_path, w.to_safetensors().expect("st")).expect("write");
        let a = store
            .import_backbone(&onnx_path, true)
            .expect("import onnx")
            .stored;
        let b = store
            .import_backbone(&st_path, true)
            .expect("import st")
            .stored;
        // Both formats hold the same network and normalisation: the same stored backbone,
        // whatever the file's name or format.
        assert_eq!(a.sha256, b.sha256);
        let wa = crate::store::load_stored(&a).expect("load a");
        let wb = crate::store::load_stored(&b).expect("load b");
        assert_eq!(wa.convs, wb.convs);
        assert_eq!(wa.convs, w.convs);
        let cfg = BackboneConfig {
            input_width: 96,
            input_height: 64,
            grid: [2, 2],
            threads: 1,
        };
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        let imgs: Vec<RgbImage> = (0..3)
            .map(|_| {
                RgbImage::from_fn(96, 64, |_, _| {
                    image::Rgb([rng.random(), rng.random(), rng.random()])
                })
            })
            .collect();
        for stored in [&a, &b] {
            let bb = Backbone::from_store(&store, stored, cfg).expect("backbone");
            assert_eq!(bb.feature_dim(), 6 * 4);
            let refs: Vec<&RgbImage> = imgs.iter().collect();
            let batch = bb.features_batch(&refs).expect("batch");
            for (img, got) in imgs.iter().zip(&batch) {
                let raw: Vec<f32> = img.as_raw().iter().map(|&p| f32::from(p)).collect();
                let want = reference(&w, &raw, 64, 96, [2, 2]);
                assert!(
                    want.iter().filter(|v| **v > 0.0).count() > want.len() / 4,
                    "{want:?}"
                );
                let single = bb.features(img).expect("single");
                for ((g, s), r) in got.iter().zip(&single).zip(&want) {
                    assert!(
                        (g - r).abs() <= 1e-3 * (1.0 + r.abs()),
                        "batch {g} vs reference {r}"
                    );
                    assert!(
                        (s - r).abs() <= 1e-3 * (1.0 + r.abs()),
                        "single {s} vs reference {r}"
                    );
                }
            }
        }
    }

    #[test]
    fn pool_matrix_matches_pytorch_bins() {
        // 9 columns into 4 bins: [0,3) [2,5) [4,7) [6,9).
        let m = adaptive_pool_matrix(1, 9, 1, 4);
        let col = |j: usize| -> Vec<f32> { (0..9).map(|x| m[x * 4 + j]).collect() };
        let third = 1.0 / 3.0;
        assert_eq!(col(0), vec![third, third, third, 0., 0., 0., 0., 0., 0.]);
        assert_eq!(col(1), vec![0., 0., third, third, third, 0., 0., 0., 0.]);
        assert_eq!(col(3), vec![0., 0., 0., 0., 0., 0., third, third, third]);
    }

    #[test]
    fn config_checks_grid() {
        let mut c = BackboneConfig::default();
        assert_eq!(c.pool5(), (9, 16));
        assert!(c.validate().is_ok());
        c.grid = [10, 4];
        assert!(c
            .validate()
            .expect_err("grid")
            .to_string()
            .contains("pool5"));
        c.input_width = 20;
        assert!(c.validate().is_err());
    }
}
