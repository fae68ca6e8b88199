//! `skylane bench model`: the networks -- the backbone's ms/frame against Python's
//! onnxruntime (see [`crate::backbone`]), feature extraction fps, head training s/epoch.

use anyhow::{bail, Context, Result};
use skylane_core::wire::HeadKind;
use skylane_models::backbone::{Backbone, BackboneConfig, DEFAULT_FEATURE_GRID};
use skylane_models::heads::HeadSpec;
use skylane_models::store::load_stored;
use skylane_models::train::{train, FeatureSet, Sample, TrainConfig};
use skylane_models::Store;
use std::path::PathBuf;
use std::time::Instant;

/// A size `WxH` (or any pair `AxB`) of whole numbers.
pub fn parse_pair(s: &str) -> Result<[u32; 2], String> {
    let (a, b) = s
        .split_once('x')
        .ok_or_else(|| format!("`{s}`: expected AxB, e.g. 256x144"))?;
    let p = |v: &str| v.trim().parse::<u32>().map_err(|e| format!("`{s}`: {e}"));
    Ok([p(a)?, p(b)?])
}

/// `skylane bench model`.
#[derive(Debug, clap::Args)]
pub struct ModelBench {
    /// Timed runs per configuration (the median is reported; for the backbone, per round).
    #[arg(long, default_value_t = 3)]
    iters: usize,
    /// Backbone rounds: each times skylane fp32, Python fp32, skylane INT8 and Python INT8
    /// in turn; the best run of each side is reported (a shared machine's busy spells hit
    /// every side alike).
    #[arg(long, default_value_t = 3)]
    rounds: usize,
    /// Python interpreter with numpy and onnxruntime, for the reference runs (default: the
    /// store's venv from models/bench/setup-python.sh, else python3).
    #[arg(long)]
    python: Option<String>,
    /// The reference script.
    #[arg(long, default_value = "models/bench/ort_reference.py")]
    script: PathBuf,
    /// A dataset to measure whole-dataset feature extraction on (at 256x144).
    #[arg(long)]
    dataset: Option<PathBuf>,
    /// Cached samples for the head-training figure.
    #[arg(long, default_value_t = 30_000)]
    samples: usize,
    /// Measure head training only (no backbone, no Python reference, no extraction).
    #[arg(long)]
    heads_only: bool,
    /// Training epochs timed per head (the median epoch is reported).
    #[arg(long, default_value_t = 1)]
    epochs: usize,
    /// ONNX Runtime threads for both sides (0 = all cores).
    #[arg(long, default_value_t = 0)]
    threads: usize,
    /// Backbone input sizes WxH, comma-separated.
    #[arg(long, value_parser = parse_pair, value_delimiter = ',', default_value = "128x72,256x144,512x288")]
    sizes: Vec<[u32; 2]>,
    /// The INT8 backbone to compare with fp32: int8 (the default backbone's), a sha256 or
    /// an id.
    #[arg(long, default_value = "int8")]
    int8: String,
    /// Held-out frames for the INT8 cosine figure from this dataset (default: rendered
    /// along the optimal path of a route other than the calibration's).
    #[arg(long)]
    cosine_dataset: Option<PathBuf>,
    /// Route to render the held-out frames of (default: landscape-3, or blocks-1 when the
    /// calibration was on landscape-3).
    #[arg(long)]
    cosine_route: Option<String>,
    /// Held-out frames per size for the cosine figure.
    #[arg(long, default_value_t = 16)]
    cosine_frames: usize,
    /// Print the backbone figures as one JSON object on stdout (per size: fp32_ms, int8_ms,
    /// python_fp32_ms, python_int8_ms, int8_cosine, ...); the table goes to stderr, and
    /// extraction and head training are not measured.
    #[arg(long)]
    json: bool,
    /// Measure only the INT8 cosine figure (no timing, no Python): to compare calibrations.
    #[arg(long)]
    cosine_only: bool,
}

/// Runs the backbone once to warm up, then `iters` times (at least once) on `x`, a batch
/// of `batch` frames: the median seconds per run and the last run's output.
fn time_backbone(bb: &Backbone, x: &[f32], batch: usize, iters: usize) -> Result<(f64, Vec<f32>)> {
    let mut out = bb.run_raw(x, batch)?;
    let mut times = Vec::new();
    for _ in 0..iters.max(1) {
        let t0 = Instant::now();
        out = bb.run_raw(x, batch)?;
        times.push(t0.elapsed().as_secs_f64());
    }
    Ok((crate::median(&times), out))
}

/// The backbone's rate at each of `sizes` (width, height), in batches of 8, median of
/// `iters` runs, frames/s: the baseline the simulator's frame rate is compared with in
/// `skylane bench sim`.
pub fn backbone_frames_per_s(sizes: &[(u32, u32)], iters: usize) -> Result<Vec<f64>> {
    const BATCH: usize = 8;
    let store = Store::from_env();
    let stored = store
        .default_backbone()
        .context("no backbone weights in the model store (run models/setup-weights.sh)")?;
    let w = load_stored(&stored)?;
    skylane_models::backbone::init_runtime(&store)?;
    sizes
        .iter()
        .map(|&(width, height)| {
            let cfg = BackboneConfig {
                input_width: width,
                input_height: height,
                grid: DEFAULT_FEATURE_GRID,
                threads: 0,
            };
            let bb = Backbone::new(&store, &w, &stored.sha256, cfg)?;
            let x = vec![0.5f32; BATCH * (width * height * 3) as usize];
            let (s, _) = time_backbone(&bb, &x, BATCH, iters)?;
            Ok(BATCH as f64 / s)
        })
        .collect()
}

/// Runs `skylane bench model`.
pub fn run(a: ModelBench) -> Result<()> {
    let store = Store::from_env();
    let stored = store
        .default_backbone()
        .context("bench model needs the real backbone: run models/setup-weights.sh")?;
    let w = load_stored(&stored)?;
    if a.heads_only {
        return bench_heads(&a, w.out_channels());
    }
    let figures = crate::backbone::run(&crate::backbone::BackboneBench {
        iters: a.iters,
        rounds: a.rounds,
        python: a
            .python
            .clone()
            .unwrap_or_else(|| crate::backbone::default_python(&store)),
        script: a.script.clone(),
        threads: a.threads,
        sizes: a.sizes.iter().map(|s| (s[0], s[1])).collect(),
        batch: skylane_models::features::EXTRACT_BATCH,
        int8: a.int8.clone(),
        cosine_dataset: a.cosine_dataset.clone(),
        cosine_route: a.cosine_route.clone(),
        cosine_frames: a.cosine_frames,
        quiet_stdout: a.json,
        cosine_only: a.cosine_only,
    })?;
    if a.json {
        println!("{}", serde_json::to_string_pretty(&figures)?);
    }
    if a.json || a.cosine_only {
        return Ok(());
    }
    if let Some(ds) = &a.dataset {
        let reader = skylane_dataset::DatasetReader::open(ds)?;
        let cfg = BackboneConfig {
            input_width: 256,
            input_height: 144,
            grid: DEFAULT_FEATURE_GRID,
            threads: a.threads,
        };
        let bb = Backbone::new(&store, &w, &stored.sha256, cfg)?;
        let t0 = Instant::now();
        let set = skylane_models::features::extract(&reader, &bb, 1, true)?;
        let s = t0.elapsed().as_secs_f64();
        println!(
            "feature extraction of {} ({} frames, decode + resize + backbone at 256x144, batch {}): {:.1} frames/s",
            ds.display(),
            set.samples.len(),
            skylane_models::features::EXTRACT_BATCH,
            set.samples.len() as f64 / s
        );
    } else {
        println!("feature extraction: skipped (pass --dataset FILE.mcap)");
    }
    bench_heads(&a, w.out_channels())
}

/// Head training seconds per epoch on `a.samples` synthetic cached samples of the default
/// grid's feature length.
fn bench_heads(a: &ModelBench, channels: usize) -> Result<()> {
    let dim = channels * (DEFAULT_FEATURE_GRID[0] * DEFAULT_FEATURE_GRID[1]) as usize;
    if a.samples < 10 {
        bail!("--samples must be at least 10");
    }
    let paths = 17u32;
    let per = (a.samples as u32).div_ceil(paths);
    let mut features = Vec::with_capacity(a.samples * dim);
    let mut samples = Vec::with_capacity(a.samples);
    let mut k = 0u64;
    'outer: for p in 0..paths {
        for s in 0..per {
            if samples.len() == a.samples {
                break 'outer;
            }
            for j in 0..dim {
                k = k
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                features.push(((k >> 40) as f32 / (1u64 << 24) as f32) * ((j % 7) as f32));
            }
            samples.push(Sample {
                path: p,
                step: s,
                yaw: ((s % 13) as f32 - 6.0) * 0.05,
            });
        }
    }
    let set = FeatureSet {
        dim,
        features,
        samples,
    };
    for kind in [HeadKind::Fcnn, HeadKind::Gru { steps: 4 }] {
        let spec = HeadSpec::default_for(kind, dim);
        let cfg = TrainConfig {
            epochs: a.epochs.max(1),
            progress: false,
            ..TrainConfig::default()
        };
        let t = train(&set, &spec, &cfg)?;
        let e = crate::median(&t.curve.iter().map(|e| e.seconds).collect::<Vec<_>>());
        println!(
            "head training {kind} (hidden {:?}): {e:.2} s/epoch on {} cached samples of {dim} features ({} of {paths} paths trained, batch {})",
            spec.hidden,
            set.samples.len(),
            t.train_paths.len(),
            cfg.batch_size
        );
    }
    Ok(())
}
