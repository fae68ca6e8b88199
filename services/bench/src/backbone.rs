//! The backbone half of `skylane bench model`: fp32 and INT8 ms/frame per input size at
//! batch 1 and at the feature-extraction batch, each against Python's onnxruntime running
//! the same graph bytes in the same run, the machine's measured FLOP/s, and the INT8
//! features' cosine similarity to fp32 on held-out frames of another route than the
//! calibration's.

use anyhow::{Context, Result};
use serde_json::{json, Map, Value};
use skylane_core::Pose;
use skylane_models::backbone::{graph_of, Backbone, BackboneConfig, DEFAULT_FEATURE_GRID};
use skylane_models::int8::{read_manifest, verify_stored, Int8Manifest};
use skylane_models::store::{load_net, StoredBackbone, StoredNet};
use skylane_models::Store;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;

/// Held-out route of the cosine figure when the calibration was on another route.
pub const HELD_OUT_ROUTE: &str = "landscape-3";
/// Held-out route when the calibration was on [`HELD_OUT_ROUTE`] itself.
pub const HELD_OUT_FALLBACK: &str = "blocks-1";
/// Issue 18's targets: INT8 at least this much faster than fp32 at 512x288 ...
pub const TARGET_INT8_SPEEDUP: f64 = 2.0;
/// ... its features at least this similar to fp32's (cosine) ...
pub const TARGET_COSINE: f64 = 0.99;
/// ... and skylane at least this fraction of Python onnxruntime's speed on both graphs.
pub const TARGET_PYTHON_RATIO: f64 = 0.95;

/// What the backbone bench measures.
#[derive(Debug, Clone)]
pub struct BackboneBench {
    /// Timed runs per round and configuration.
    pub iters: usize,
    /// Rounds: each runs skylane fp32, Python fp32, skylane INT8 and Python INT8 in turn
    /// (after one warm-up run each), so that a busy spell of a shared machine hits all four.
    pub rounds: usize,
    /// Python interpreter with numpy and onnxruntime.
    pub python: String,
    /// The reference script.
    pub script: PathBuf,
    /// ONNX Runtime threads for both sides (0 = all cores).
    pub threads: usize,
    /// Input sizes.
    pub sizes: Vec<(u32, u32)>,
    /// The larger batch (the feature-extraction batch).
    pub batch: usize,
    /// The INT8 backbone: selector (`int8`, a sha256 or an id).
    pub int8: String,
    /// Held-out frames for the cosine figure: from this dataset (else rendered).
    pub cosine_dataset: Option<PathBuf>,
    /// Route to render held-out frames of (default: not the calibration's).
    pub cosine_route: Option<String>,
    /// Held-out frames per size.
    pub cosine_frames: usize,
    /// Print human-readable lines to stderr (JSON mode) instead of stdout.
    pub quiet_stdout: bool,
    /// Measure the cosine figure only (no timing, no Python): to compare calibrations.
    pub cosine_only: bool,
}

macro_rules! say {
    ($b:expr, $($t:tt)*) => {
        if $b.quiet_stdout { eprintln!($($t)*) } else { println!($($t)*) }
    };
}

/// Python's onnxruntime, when it can run.
struct PythonRef {
    exe: String,
    script: PathBuf,
    version: String,
}

impl PythonRef {
    /// Checks that `exe` imports onnxruntime and numpy; the reason when it does not.
    fn probe(exe: &str, script: &Path) -> std::result::Result<Self, String> {
        if !script.is_file() {
            return Err(format!("reference script {} not found", script.display()));
        }
        let o = Command::new(exe)
            .args([
                "-c",
                "import numpy, onnxruntime; print(onnxruntime.__version__)",
            ])
            .output()
            .map_err(|e| format!("cannot run {exe}: {e}"))?;
        if !o.status.success() {
            let err = String::from_utf8_lossy(&o.stderr);
            let last = err.lines().last().unwrap_or("failed").to_string();
            return Err(format!("{exe}: {last}"));
        }
        Ok(PythonRef {
            exe: exe.to_string(),
            script: script.to_path_buf(),
            version: String::from_utf8_lossy(&o.stdout).trim().to_string(),
        })
    }

    /// Runs the graph file at `batch` (one warm-up, then `iters` timed runs): ms per frame
    /// of each timed run, and the output's sum.
    fn run(
        &self,
        graph: &Path,
        batch: usize,
        iters: usize,
        threads: usize,
    ) -> std::result::Result<(Vec<f64>, f64), String> {
        let mut c = Command::new(&self.exe);
        c.arg(&self.script)
            .arg(graph)
            .args(["--batch", &batch.to_string()])
            .args(["--iters", &iters.max(1).to_string()])
            .args(["--threads", &threads.to_string()]);
        let o = c.output().map_err(|e| e.to_string())?;
        if !o.status.success() {
            return Err(String::from_utf8_lossy(&o.stderr).trim().to_string());
        }
        let j: Value = serde_json::from_slice(&o.stdout).map_err(|e| e.to_string())?;
        let runs: Vec<f64> = j["ms_per_frame_runs"]
            .as_array()
            .map(|a| a.iter().filter_map(Value::as_f64).collect())
            .unwrap_or_default();
        match (runs.is_empty(), j["output_sum"].as_f64()) {
            (false, Some(sum)) => Ok((runs, sum)),
            _ => Err(format!("unexpected output {j}")),
        }
    }
}

/// The default interpreter: the store's venv (`models/bench/setup-python.sh`), else
/// `python3` on PATH.
pub fn default_python(store: &Store) -> String {
    let venv = store.root().join("venv/bin/python3");
    if venv.is_file() {
        venv.display().to_string()
    } else {
        "python3".to_string()
    }
}

/// A deterministic batch (value i = (i · 7919) mod 256, as the reference script fills it).
fn pattern(n: usize) -> Vec<f32> {
    (0..n).map(|i| ((i as u64 * 7919) % 256) as f32).collect()
}

/// Runs `bb` on `x` (`batch` frames) once to warm up, then `iters` times: ms per frame of
/// each timed run, and the last output's sum.
fn time_runs(bb: &Backbone, x: &[f32], batch: usize, iters: usize) -> Result<(Vec<f64>, f64)> {
    let mut out = bb.run_raw(x, batch)?;
    let mut times = Vec::new();
    for _ in 0..iters.max(1) {
        let t0 = Instant::now();
        out = bb.run_raw(x, batch)?;
        times.push(t0.elapsed().as_secs_f64() * 1e3 / batch as f64);
    }
    Ok((times, out.iter().map(|&v| f64::from(v)).sum()))
}

/// The timed runs of one side of the comparison, pooled over rounds.
#[derive(Default)]
struct Runs {
    ms: Vec<f64>,
    sum: Option<f64>,
    failed: bool,
}

impl Runs {
    fn add(&mut self, r: Option<(Vec<f64>, f64)>) {
        match r {
            Some((ms, sum)) => {
                self.ms.extend(ms);
                self.sum = Some(sum);
            }
            None => self.failed = true,
        }
    }

    /// The fastest run: the least disturbed on a shared machine (`None` if a round failed).
    fn best(&self) -> Option<f64> {
        (!self.failed && !self.ms.is_empty())
            .then(|| self.ms.iter().copied().fold(f64::INFINITY, f64::min))
    }

    fn median(&self) -> Option<f64> {
        (!self.failed && !self.ms.is_empty()).then(|| crate::median(&self.ms))
    }
}

/// Cosine similarity of two vectors.
pub fn cosine(a: &[f32], b: &[f32]) -> f64 {
    let (mut ab, mut aa, mut bb) = (0.0f64, 0.0f64, 0.0f64);
    for (&x, &y) in a.iter().zip(b) {
        let (x, y) = (f64::from(x), f64::from(y));
        ab += x * y;
        aa += x * x;
        bb += y * y;
    }
    if aa == 0.0 || bb == 0.0 {
        return if aa == bb { 1.0 } else { 0.0 };
    }
    ab / (aa.sqrt() * bb.sqrt())
}

/// Held-out frames: where they come from, in words, and a source per size.
enum HeldOut {
    Dataset(Vec<image::RgbImage>),
    Render {
        world: Box<skylane_sim::World>,
        poses: Vec<Pose>,
    },
}

impl HeldOut {
    fn frames(&self, w: u32, h: u32) -> Result<Vec<image::RgbImage>> {
        match self {
            HeldOut::Dataset(f) => Ok(f.clone()),
            HeldOut::Render { world, poses } => {
                let mut r = skylane_sim::Renderer::new(world, w, h)?;
                poses
                    .iter()
                    .map(|p| r.render(p).map_err(anyhow::Error::from))
                    .collect()
            }
        }
    }
}

fn held_out(
    b: &BackboneBench,
    calibration: Option<&Int8Manifest>,
) -> Result<(HeldOut, String, Value)> {
    let n = b.cosine_frames.max(1);
    if let Some(ds) = &b.cosine_dataset {
        let reader = skylane_dataset::DatasetReader::open(ds)?;
        let total = reader.len();
        anyhow::ensure!(total > 0, "{}: no frames", ds.display());
        let n = n.min(total);
        let mut frames = Vec::with_capacity(n);
        for (i, f) in reader.frames().enumerate() {
            if frames.len() < n && i == frames.len() * total / n {
                frames.push(f?.image);
            }
        }
        let route = reader.meta().route_name.clone();
        let same = calibration.is_some_and(|m| m.calibration.dataset_sha256 == reader.sha256());
        let words = format!(
            "{n} frames of dataset {} (route {route}{}), resized to each size",
            ds.display(),
            if same {
                "; THE CALIBRATION DATASET ITSELF, not held out"
            } else {
                ""
            }
        );
        let j = json!({"source": "dataset", "dataset": ds.display().to_string(),
            "route": route, "frames": n, "calibration_dataset": same});
        return Ok((HeldOut::Dataset(frames), words, j));
    }
    let cal_route = calibration.map(|m| m.calibration.route.clone());
    let route_name = match (&b.cosine_route, &cal_route) {
        (Some(r), _) => r.clone(),
        (None, Some(c)) if c == HELD_OUT_ROUTE => HELD_OUT_FALLBACK.to_string(),
        _ => HELD_OUT_ROUTE.to_string(),
    };
    let route = skylane_core::Route::resolve(&route_name, &skylane_core::default_routes_dir())
        .with_context(|| format!("held-out route {route_name}"))?;
    let world = skylane_sim::World::generate(&route)?;
    let flight = skylane_sim::FlightConfig::for_route(&route);
    let path = &skylane_sim::envelope::plan(&route, 0, 0)[0];
    let flown = skylane_sim::envelope::fly(&route, path, &flight)?;
    let poses: Vec<Pose> = (0..n).map(|i| flown[i * flown.len() / n].pose).collect();
    let same = cal_route.as_deref() == Some(route.name.as_str());
    let words = format!(
        "{n} frames rendered along {}'s optimal path at each size{}",
        route.name,
        if same {
            " (THE CALIBRATION ROUTE: not held out)".to_string()
        } else {
            match &cal_route {
                Some(c) => format!(" (calibrated on {c})"),
                None => String::new(),
            }
        }
    );
    let j = json!({"source": "rendered", "route": route.name, "frames": n,
        "calibration_route": cal_route, "same_route": same});
    Ok((
        HeldOut::Render {
            world: Box::new(world),
            poses,
        },
        words,
        j,
    ))
}

/// Per-frame cosines of the INT8 backbone's features to fp32's on `frames`.
fn cosines(
    fp: &Backbone,
    q: &Backbone,
    frames: &[image::RgbImage],
    batch: usize,
) -> Result<Vec<f64>> {
    let refs: Vec<&image::RgbImage> = frames.iter().collect();
    let mut cs = Vec::new();
    for chunk in refs.chunks(batch.max(1)) {
        let a = fp.features_batch(chunk)?;
        let b = q.features_batch(chunk)?;
        cs.extend(a.iter().zip(&b).map(|(x, y)| cosine(x, y)));
    }
    Ok(cs)
}

fn mean_min(cs: &[f64]) -> (f64, f64) {
    (
        cs.iter().sum::<f64>() / cs.len().max(1) as f64,
        cs.iter().copied().fold(f64::INFINITY, f64::min),
    )
}

/// `--cosine-only`: the INT8 features' cosine to fp32 per size, nothing timed.
fn cosine_only(
    b: &BackboneBench,
    store: &Store,
    fp32: &StoredBackbone,
    int8: Option<&(StoredBackbone, StoredNet, Int8Manifest)>,
) -> Result<Value> {
    let Some((s, StoredNet::Int8(q), m)) = int8 else {
        anyhow::bail!("--cosine-only needs an INT8 backbone (--int8)");
    };
    let (held, words, held_json) = held_out(b, Some(m))?;
    say!(b, "cosine frames: {words}");
    let mut out = Map::new();
    for &(wd, ht) in &b.sizes {
        let cfg = BackboneConfig {
            input_width: wd,
            input_height: ht,
            grid: DEFAULT_FEATURE_GRID,
            threads: b.threads,
        };
        let fp = Backbone::from_store(store, fp32, cfg)?;
        let qb = Backbone::new_int8(store, q, &s.sha256, cfg)?;
        let (mean, min) = mean_min(&cosines(&fp, &qb, &held.frames(wd, ht)?, b.batch)?);
        say!(
            b,
            "{:>8}: INT8 cosine to fp32 mean {mean:.4}, min {min:.4}",
            format!("{wd}x{ht}")
        );
        out.insert(
            format!("{wd}x{ht}"),
            json!({"int8_cosine": mean, "int8_cosine_min": min}),
        );
    }
    out.insert("cosine_frames".into(), held_json);
    out.insert(
        "int8_backbone".into(),
        json!({"sha256": s.sha256, "id": m.id, "activations": m.activations, "calibration": m.calibration}),
    );
    Ok(Value::Object(out))
}

fn opt(v: Option<f64>) -> Value {
    v.filter(|x| x.is_finite()).map_or(Value::Null, Value::from)
}

fn cell(v: Option<f64>, prec: usize) -> String {
    v.filter(|x| x.is_finite())
        .map_or_else(|| "-".to_string(), |x| format!("{x:.prec$}"))
}

/// The INT8 backbone `b.int8` names, verified, with its manifest; `None` (said) when the
/// store has none.
fn load_int8(
    b: &BackboneBench,
    store: &Store,
) -> Result<Option<(StoredBackbone, StoredNet, Int8Manifest)>> {
    match store.resolve_backbone(&b.int8) {
        Ok(s) => {
            let net = load_net(&s)?;
            let StoredNet::Int8(q) = &net else {
                anyhow::bail!("--int8 {}: {} is not an INT8 backbone", b.int8, s.sha256);
            };
            verify_stored(store, &s, q)?;
            let m = read_manifest(&s)?;
            say!(
                    b,
                    "INT8 backbone {} sha256 {} ({} activations; calibrated on {} frames of {} at {}x{}, {})",
                    q.meta.id,
                    s.sha256,
                    q.meta.activations,
                    m.calibration.frames,
                    m.calibration.route,
                    m.calibration.input_size[0],
                    m.calibration.input_size[1],
                    m.calibration.method
                );
            Ok(Some((s, net, m)))
        }
        Err(e) => {
            say!(b, "INT8 backbone: none ({e}); INT8 figures are null");
            Ok(None)
        }
    }
}

/// The operators ONNX Runtime makes of the INT8 graph file `g`, counted per type (said,
/// and as the JSON's `int8_graph_ops`).
fn int8_graph_ops(b: &BackboneBench, store: &Store, g: &Path, tmp: &Path) -> Result<Value> {
    let bytes = std::fs::read(g)?;
    let ops = skylane_models::backbone::optimized_ops(store, &bytes, tmp)?;
    let mut counts: Vec<(String, usize)> = Vec::new();
    for o in &ops {
        match counts.iter_mut().find(|(n, _)| *n == o.op_type) {
            Some((_, c)) => *c += 1,
            None => counts.push((o.op_type.clone(), 1)),
        }
    }
    say!(
        b,
        "INT8 graph as ONNX Runtime runs it: {}",
        counts
            .iter()
            .map(|(n, c)| format!("{c} {n}"))
            .collect::<Vec<_>>()
            .join(", ")
    );
    Ok(Value::Object(
        counts.into_iter().map(|(n, c)| (n, json!(c))).collect(),
    ))
}

/// The table's header line.
fn say_header(b: &BackboneBench) {
    say!(
        b,
        "{:>8} {:>5} {:>9} {:>7} {:>9} {:>7} | {:>9} {:>7} {:>9} {:>7} | {:>7} {:>8} {:>8}",
        "input",
        "batch",
        "fp32 ms",
        "GFLOP/s",
        "py ms",
        "ratio",
        "int8 ms",
        "GOP/s",
        "py ms",
        "ratio",
        "speedup",
        "cos mean",
        "cos min"
    );
}

/// One input size as [`measure_batch`] times it: both backbones and their graph files.
struct Sides<'a> {
    wd: u32,
    ht: u32,
    fp: &'a Backbone,
    fp_graph: &'a Path,
    q: Option<&'a (Backbone, PathBuf)>,
    held: &'a HeldOut,
    python: &'a std::result::Result<PythonRef, String>,
    macs: f64,
}

/// Times one batch size of one input size, all four sides in rounds; its figures into
/// `size` (keys with `suffix`: "" for batch 1, "_batch" for the larger one; the cosine on
/// the batch-1 pass only) and its line of the table.
fn measure_batch(
    b: &BackboneBench,
    s: &Sides<'_>,
    batch: usize,
    suffix: &str,
    size: &mut Map<String, Value>,
) -> Result<()> {
    let (wd, ht, macs) = (s.wd, s.ht, s.macs);
    let first = suffix.is_empty();
    let x = pattern(batch * (wd * ht * 3) as usize);
    let py = |g: &Path| -> Option<(Vec<f64>, f64)> {
        let p = s.python.as_ref().ok()?;
        match p.run(g, batch, b.iters, b.threads) {
            Ok(r) => Some(r),
            Err(e) => {
                eprintln!("python reference failed on {}: {e}", g.display());
                None
            }
        }
    };
    let (mut fp, mut py_fp, mut q, mut py_q) = (
        Runs::default(),
        Runs::default(),
        Runs::default(),
        Runs::default(),
    );
    for _ in 0..b.rounds.max(1) {
        fp.add(Some(time_runs(s.fp, &x, batch, b.iters)?));
        py_fp.add(py(s.fp_graph));
        if let Some((bb, g)) = s.q {
            q.add(Some(time_runs(bb, &x, batch, b.iters)?));
            py_q.add(py(g));
        }
    }
    let fp_ms = fp.best().unwrap_or(f64::NAN);
    let q_ms = q.best();
    let rel = |py: &Runs, mine: &Runs| -> Option<f64> {
        let (ps, s) = (py.sum?, mine.sum?);
        Some((ps - s).abs() / s.abs().max(1e-12))
    };
    let fp_ratio = py_fp.best().map(|pm| pm / fp_ms);
    let q_ratio = match (py_q.best(), q_ms) {
        (Some(pm), Some(m)) => Some(pm / m),
        _ => None,
    };
    let speedup = q_ms.map(|m| fp_ms / m);
    for (key, runs) in [
        ("fp32_ms", &fp),
        ("int8_ms", &q),
        ("python_fp32_ms", &py_fp),
        ("python_int8_ms", &py_q),
    ] {
        size.insert(format!("{key}{suffix}"), opt(runs.best()));
        size.insert(format!("{key}{suffix}_median"), opt(runs.median()));
    }
    size.insert(format!("fp32_ratio_python{suffix}"), opt(fp_ratio));
    size.insert(format!("int8_ratio_python{suffix}"), opt(q_ratio));
    size.insert(format!("int8_speedup{suffix}"), opt(speedup));
    size.insert(
        format!("fp32_gflops{suffix}"),
        opt(Some(2.0 * macs / (fp_ms / 1e3) / 1e9)),
    );
    size.insert(
        format!("int8_gops{suffix}"),
        opt(q_ms.map(|m| 2.0 * macs / (m / 1e3) / 1e9)),
    );
    size.insert(
        format!("fp32_output_rel_diff_python{suffix}"),
        opt(rel(&py_fp, &fp)),
    );
    size.insert(
        format!("int8_output_rel_diff_python{suffix}"),
        opt(rel(&py_q, &q)),
    );
    let (py_fp, py_q) = (py_fp.best(), py_q.best());
    let (cos_mean, cos_min) = match (first, s.q) {
        (true, Some((qbb, _))) => {
            let (mean, min) = mean_min(&cosines(s.fp, qbb, &s.held.frames(wd, ht)?, b.batch)?);
            (Some(mean), Some(min))
        }
        _ => (None, None),
    };
    if first {
        size.insert("int8_cosine".into(), opt(cos_mean));
        size.insert("int8_cosine_min".into(), opt(cos_min));
    }
    say!(
        b,
        "{:>8} {batch:>5} {fp_ms:>9.1} {:>7.1} {:>9} {:>7} | {:>9} {:>7} {:>9} {:>7} | {:>7} {:>8} {:>8}",
        format!("{wd}x{ht}"),
        2.0 * macs / (fp_ms / 1e3) / 1e9,
        cell(py_fp, 1),
        cell(fp_ratio, 3),
        cell(q_ms, 1),
        cell(q_ms.map(|m| 2.0 * macs / (m / 1e3) / 1e9), 1),
        cell(py_q, 1),
        cell(q_ratio, 3),
        cell(speedup, 2),
        cell(cos_mean, 4),
        cell(cos_min, 4)
    );
    Ok(())
}

/// The closing lines of the table, and the run's settings into `out`.
fn say_method(b: &BackboneBench, out: &mut Map<String, Value>) {
    say!(
        b,
        "ratio = python ms / skylane ms (target ≥ {TARGET_PYTHON_RATIO}); speedup = fp32 ms / int8 ms (target ≥ {TARGET_INT8_SPEEDUP} at 512x288); cos = cosine of INT8 to fp32 features per held-out frame (target ≥ {TARGET_COSINE}); GOP/s counts the convolutions' 2·MACs"
    );
    say!(
        b,
        "batch {} is the feature-extraction batch (features::EXTRACT_BATCH); ms are per frame, the best of {} rounds x {} runs (rounds alternate skylane and Python, fp32 and INT8; medians in the JSON); threads {}",
        b.batch,
        b.rounds.max(1),
        b.iters.max(1),
        if b.threads == 0 {
            "all cores".to_string()
        } else {
            b.threads.to_string()
        }
    );
    out.insert("batch".into(), json!(b.batch));
    out.insert("threads".into(), json!(b.threads));
    out.insert("iters".into(), json!(b.iters.max(1)));
    out.insert("rounds".into(), json!(b.rounds.max(1)));
    out.insert(
        "statistic".into(),
        json!("best run per side (medians: *_median)"),
    );
}

/// Runs the backbone bench; returns the JSON object it measured.
pub fn run(b: &BackboneBench) -> Result<Value> {
    let store = Store::from_env();
    let fp32 = store
        .default_backbone()
        .context("bench model needs the real backbone: run models/setup-weights.sh")?;
    let StoredNet::Fp32(w) = load_net(&fp32)? else {
        anyhow::bail!("the default backbone {} is not fp32", fp32.sha256);
    };
    let lib = skylane_models::backbone::init_runtime(&store)?;
    say!(b, "onnxruntime library {}", lib.display());
    say!(b, "fp32 backbone {} sha256 {}", w.meta.id, fp32.sha256);
    let int8 = load_int8(b, &store)?;
    if b.cosine_only {
        return cosine_only(b, &store, &fp32, int8.as_ref());
    }
    let python = PythonRef::probe(&b.python, &b.script);
    match &python {
        Ok(p) => say!(b, "python reference: onnxruntime {} ({})", p.version, p.exe),
        Err(e) => say!(
            b,
            "python reference: UNAVAILABLE ({e}); python figures are null (install: bash models/bench/setup-python.sh)"
        ),
    }
    let peak = skylane_models::backbone::measured_peak_gflops(&store)?;
    say!(
        b,
        "measured peak: {peak:.1} GFLOP/s (f32 matmul 2048² in ONNX Runtime, all cores)"
    );
    let (held, held_words, held_json) = held_out(b, int8.as_ref().map(|(_, _, m)| m))?;
    say!(b, "cosine frames: {held_words}");
    let tmp = std::env::temp_dir().join(format!("skylane-bench-{}", std::process::id()));
    std::fs::create_dir_all(&tmp)?;
    let fp32_id = w.meta.id.clone();
    let fp32_net = StoredNet::Fp32(w);
    let mut out = Map::new();
    say_header(b);
    for &(wd, ht) in &b.sizes {
        let cfg = BackboneConfig {
            input_width: wd,
            input_height: ht,
            grid: DEFAULT_FEATURE_GRID,
            threads: b.threads,
        };
        let fp_bb = Backbone::from_store(&store, &fp32, cfg)?;
        let fp_graph = tmp.join(format!("fp32-{wd}x{ht}.onnx"));
        std::fs::write(&fp_graph, graph_of(&fp32_net, &cfg)?)?;
        let q_side = match &int8 {
            Some((s, net, _)) => {
                let StoredNet::Int8(q) = net else {
                    unreachable!("checked above")
                };
                let bb = Backbone::new_int8(&store, q, &s.sha256, cfg)?;
                let g = tmp.join(format!("int8-{wd}x{ht}.onnx"));
                std::fs::write(&g, graph_of(net, &cfg)?)?;
                Some((bb, g))
            }
            None => None,
        };
        if let (Some((_, g)), false) = (&q_side, out.contains_key("int8_graph_ops")) {
            let ops = int8_graph_ops(b, &store, g, &tmp)?;
            out.insert("int8_graph_ops".into(), ops);
        }
        let sides = Sides {
            wd,
            ht,
            fp: &fp_bb,
            fp_graph: &fp_graph,
            q: q_side.as_ref(),
            held: &held,
            python: &python,
            macs: fp_bb.macs_per_frame() as f64,
        };
        let mut size = Map::new();
        measure_batch(b, &sides, 1, "", &mut size)?;
        measure_batch(b, &sides, b.batch.max(1), "_batch", &mut size)?;
        out.insert(format!("{wd}x{ht}"), Value::Object(size));
    }
    let _ = std::fs::remove_dir_all(&tmp);
    say_method(b, &mut out);
    out.insert("peak_gflops".into(), json!(peak));
    out.insert(
        "python".into(),
        match &python {
            Ok(p) => json!({"available": true, "onnxruntime": p.version, "exe": p.exe}),
            Err(e) => json!({"available": false, "reason": e}),
        },
    );
    out.insert(
        "fp32_backbone".into(),
        json!({"sha256": fp32.sha256, "id": fp32_id}),
    );
    out.insert(
        "int8_backbone".into(),
        match &int8 {
            Some((s, _, m)) => json!({"sha256": s.sha256, "id": m.id, "activations": m.activations,
                "calibration": m.calibration}),
            None => Value::Null,
        },
    );
    out.insert("cosine_frames".into(), held_json);
    out.insert(
        "targets".into(),
        json!({"int8_speedup_512x288": TARGET_INT8_SPEEDUP, "int8_cosine": TARGET_COSINE,
            "ratio_python": TARGET_PYTHON_RATIO}),
    );
    Ok(Value::Object(out))
}
