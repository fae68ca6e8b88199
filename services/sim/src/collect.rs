//! Dataset collection: fly the navigation envelope of a route, render every frame, label it,
//! and write it to an MCAP dataset with `skylane-dataset`.
//!
//! Order of work: generate the world, plan and fly every path (cheap, no rendering), check
//! every pose lies in the world, then open a [`RendererPool`] and the [`DatasetWriter`] and
//! stream frames path by path. The writer writes `<out>.partial` and renames it when
//! finished, so an error (or a full disk) never leaves a file that looks like a dataset.

use crate::envelope::{self, EnvelopeJitter, PathFrame};
use crate::error::{Result, SimError};
use crate::flight::FlightConfig;
use crate::pool::{RendererPool, DEFAULT_POOL_RENDERERS};
use crate::render::validate_size;
use crate::world::World;
use skylane_core::{params, Route};
use skylane_dataset::{CameraInfo, DatasetMeta, DatasetWriter, Frame, FrameLabel};
use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc;
use std::time::Instant;

/// Rendered frames that may wait for the dataset writer (each is one image in memory).
const WRITE_QUEUE_FRAMES: usize = 4;

/// What to collect.
#[derive(Debug, Clone, PartialEq)]
pub struct CollectConfig {
    /// Envelope paths besides the optimal one.
    pub aux_paths: usize,
    /// Image width, pixels.
    pub width: u32,
    /// Image height, pixels.
    pub height: u32,
    /// Seed of the envelope.
    pub seed: u64,
    /// Jitter of the auxiliary paths (default: the paper's, U[-1, 1] m and U[-0.1, 0.1] rad).
    pub jitter: EnvelopeJitter,
    /// The dataset file to write.
    pub out: PathBuf,
    /// Renderers working side by side (see [`RendererPool`]); the frames do not depend on it.
    pub renderers: usize,
}

impl CollectConfig {
    /// The paper's settings (16 aux paths, 512x288, seed 0) writing to `out`.
    pub fn new(out: impl Into<PathBuf>) -> Self {
        Self {
            aux_paths: params::ENVELOPE_AUX_PATHS,
            width: params::IMAGE_WIDTH,
            height: params::IMAGE_HEIGHT,
            seed: 0,
            jitter: EnvelopeJitter::default(),
            out: out.into(),
            renderers: DEFAULT_POOL_RENDERERS,
        }
    }
}

/// The largest envelope waypoint jitter accepted, metres (beyond it paths cross blocks).
pub const MAX_POSITION_JITTER_M: f64 = 5.0;
/// The largest envelope heading jitter accepted, radians.
pub const MAX_HEADING_JITTER_RAD: f64 = 1.0;

/// Refuses envelope jitter outside [0, [`MAX_POSITION_JITTER_M`]] m and
/// [0, [`MAX_HEADING_JITTER_RAD`]] rad (NaN included).
pub fn validate_jitter(j: &EnvelopeJitter) -> Result<()> {
    // A range excludes NaN as well as negative and too-large values.
    if !(0.0..=MAX_POSITION_JITTER_M).contains(&j.position_m)
        || !(0.0..=MAX_HEADING_JITTER_RAD).contains(&j.heading_rad)
    {
        return Err(SimError::Config(format!(
            "envelope jitter {} m / {} rad is outside [0, {MAX_POSITION_JITTER_M}] m and [0, {MAX_HEADING_JITTER_RAD}] rad",
            j.position_m, j.heading_rad
        )));
    }
    Ok(())
}

/// Progress of a collection, reported after each frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Progress {
    /// Frames written so far.
    pub frames_done: u64,
    /// Frames in the whole dataset.
    pub frames_total: u64,
    /// The path being rendered.
    pub path: u32,
    /// Paths in the dataset.
    pub paths: u32,
}

/// What a collection wrote (Table 1's columns and the file).
#[derive(Debug, Clone, PartialEq)]
pub struct Summary {
    /// The route.
    pub route: String,
    /// Images written.
    pub images: u64,
    /// Paths flown (optimal included).
    pub paths: u32,
    /// The route's length, metres.
    pub route_length_m: f64,
    /// Distance flown over all paths, metres.
    pub flown_m: f64,
    /// The route's Sum of Angle Change, radians.
    pub sac_rad: f64,
    /// The dataset file.
    pub out: PathBuf,
    /// Its size, bytes.
    pub bytes: u64,
    /// Its sha256, hex.
    pub sha256: String,
    /// Wall time of the whole collection, seconds.
    pub wall_s: f64,
    /// Of which rendering (the pipelined render loop less the hand-off to the writer
    /// thread), seconds.
    pub render_s: f64,
    /// The graphics adapter used.
    pub adapter: String,
}

impl std::fmt::Display for Summary {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{}: {} images over {} paths, route {:.1} m (flown {:.1} m in all), SAC {:.2} rad; \
             {} in {:.1} s ({:.1} MB, sha256 {})",
            self.route,
            self.images,
            self.paths,
            self.route_length_m,
            self.flown_m,
            self.sac_rad,
            self.out.display(),
            self.wall_s,
            self.bytes as f64 / 1e6,
            &self.sha256[..self.sha256.len().min(12)]
        )
    }
}

/// Plans and flies every path of the envelope; checks every pose lies in the world.
pub fn fly_envelope(
    route: &Route,
    world: &World,
    aux_paths: usize,
    seed: u64,
    jitter: EnvelopeJitter,
) -> Result<Vec<(u32, Vec<PathFrame>)>> {
    let flight = FlightConfig::for_route(route);
    let mut out = Vec::with_capacity(aux_paths + 1);
    for p in envelope::plan_with(route, aux_paths, seed, jitter) {
        let frames = envelope::fly(route, &p, &flight)?;
        for f in &frames {
            world.check_inside(f.pose.x, f.pose.y)?;
        }
        out.push((p.index, frames));
    }
    Ok(out)
}

/// Collects the dataset of `route`; `progress` is called after every frame.
pub fn collect(
    route: &Route,
    cfg: &CollectConfig,
    mut progress: impl FnMut(&Progress),
) -> Result<Summary> {
    let start = Instant::now();
    validate_size(cfg.width, cfg.height)?;
    if cfg.aux_paths > 10_000 {
        return Err(SimError::Config(format!(
            "{} auxiliary paths is absurd (at most 10000)",
            cfg.aux_paths
        )));
    }
    validate_jitter(&cfg.jitter)?;
    if let Some(dir) = cfg.out.parent().filter(|d| !d.as_os_str().is_empty()) {
        if !dir.is_dir() {
            return Err(SimError::Io {
                path: cfg.out.clone(),
                source: std::io::Error::new(
                    std::io::ErrorKind::NotFound,
                    format!("the folder {} does not exist", dir.display()),
                ),
            });
        }
    }
    let world = World::generate(route)?;
    let paths = fly_envelope(route, &world, cfg.aux_paths, cfg.seed, cfg.jitter)?;
    let total: u64 = paths.iter().map(|(_, f)| f.len() as u64).sum();
    let flown_m: f64 = paths
        .iter()
        .map(|(_, f)| {
            f.windows(2)
                .map(|w| (w[1].pose.xy() - w[0].pose.xy()).norm())
                .sum::<f64>()
        })
        .sum();
    let mut pool = RendererPool::new(&world, cfg.width, cfg.height, cfg.renderers)?;
    let adapter = pool.first().adapter_name().to_string();
    let render_config = pool.first().config().clone();
    let mut extra = BTreeMap::new();
    extra.insert("world_kind".into(), world.spec.kind.to_string());
    extra.insert("world_seed".into(), world.spec.seed.to_string());
    extra.insert(
        "world_fingerprint".into(),
        format!("{:016x}", world.fingerprint()),
    );
    extra.insert("renderer".into(), adapter.clone());
    extra.insert(
        "msaa_samples".into(),
        render_config.msaa_samples.to_string(),
    );
    extra.insert(
        "envelope".into(),
        format!(
            "position jitter U[-{p},{p}] m per axis; heading jitter U[-{h},{h}] rad on the initial heading and every step",
            p = cfg.jitter.position_m,
            h = cfg.jitter.heading_rad
        ),
    );
    let meta = DatasetMeta {
        format_version: skylane_dataset::DATASET_FORMAT_VERSION,
        route_toml: route.to_toml(),
        route_name: route.name.clone(),
        camera: CameraInfo {
            width: cfg.width,
            height: cfg.height,
            hfov_deg: render_config.hfov_deg,
        },
        aux_paths: cfg.aux_paths as u32,
        seed: cfg.seed,
        time_step_s: params::TIME_STEP_S,
        sim_version: format!("skylane-sim {} (wgpu, {})", crate::SIM_VERSION, adapter),
        extra,
    };
    let ds = |e: skylane_dataset::DatasetError| SimError::Dataset(e.to_string());
    let writer = DatasetWriter::create(&cfg.out, &meta).map_err(ds)?;
    // Every frame in order; rendered pipelined (the next frame renders while this one is
    // handed on) and written by a writer thread (MCAP's zstd compression overlaps
    // rendering), with a short queue so memory stays bounded.
    let order: Vec<(u32, &PathFrame)> = paths
        .iter()
        .flat_map(|(index, frames)| frames.iter().map(move |f| (*index, f)))
        .collect();
    let poses: Vec<_> = order.iter().map(|(_, f)| f.pose).collect();
    let n_paths = paths.len() as u32;
    let render_start = Instant::now();
    let mut handoff_s = 0.0;
    let mut writer_stopped = false;
    let complete = AtomicBool::new(false);
    let (s, rendered) = std::thread::scope(|scope| {
        let (tx, rx) = mpsc::sync_channel::<Frame>(WRITE_QUEUE_FRAMES);
        let complete = &complete;
        let writer_thread = scope.spawn(move || -> Result<skylane_dataset::DatasetSummary> {
            let mut writer = writer;
            for frame in rx {
                writer.write(&frame).map_err(ds)?;
            }
            if !complete.load(Ordering::SeqCst) {
                // Rendering failed: dropping the writer removes the partial file.
                return Err(SimError::Render("collection stopped before the end".into()));
            }
            writer.finish().map_err(ds)
        });
        let mut done = 0u64;
        let rendered = pool.render_sequence(&poses, |k, image| {
            let t = Instant::now();
            let (index, f) = order[k];
            let sent = tx.send(Frame {
                path: index,
                step: f.step,
                time_s: f.time_s,
                pose: f.pose,
                label: FrameLabel {
                    yaw_rad: f.label_yaw_rad,
                    next_waypoint: f.next_waypoint,
                },
                image,
            });
            handoff_s += t.elapsed().as_secs_f64();
            if sent.is_err() {
                // The writer stopped; its error is reported below.
                writer_stopped = true;
                return Err(SimError::Dataset("the dataset writer stopped".into()));
            }
            done += 1;
            progress(&Progress {
                frames_done: done,
                frames_total: total,
                path: index,
                paths: n_paths,
            });
            Ok(())
        });
        complete.store(rendered.is_ok(), Ordering::SeqCst);
        drop(tx);
        let written = writer_thread
            .join()
            .unwrap_or_else(|_| Err(SimError::Dataset("the dataset writer panicked".into())));
        (written, rendered)
    });
    let render_s = render_start.elapsed().as_secs_f64() - handoff_s;
    // When the writer stopped (e.g. a full disk), its error is the cause.
    let s = match (s, rendered) {
        (Err(e), _) if writer_stopped => return Err(e),
        (_, Err(e)) => return Err(e),
        (s, Ok(())) => s?,
    };
    Ok(Summary {
        route: route.name.clone(),
        images: s.frames,
        paths: s.paths,
        route_length_m: route.length_m(),
        flown_m,
        sac_rad: route.sac_rad(),
        out: cfg.out.clone(),
        bytes: s.bytes,
        sha256: s.sha256,
        wall_s: start.elapsed().as_secs_f64(),
        render_s,
        adapter,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Point2;
    use skylane_core::{WorldKind, WorldSpec};

    fn route() -> Route {
        Route::new(
            "c",
            WorldSpec {
                kind: WorldKind::Blocks,
                seed: 2,
            },
            vec![
                Point2::new(0.0, 0.0),
                Point2::new(0.0, 4.0),
                Point2::new(3.0, 6.0),
            ],
        )
        .expect("route")
    }

    #[test]
    fn collected_dataset_rereads_with_as_many_frames_and_labels() {
        let dir = tempfile::tempdir().expect("tmp");
        let mut cfg = CollectConfig::new(dir.path().join("d.mcap"));
        cfg.aux_paths = 2;
        cfg.width = 64;
        cfg.height = 36;
        let mut last = None;
        let s = collect(&route(), &cfg, |p| last = Some(*p)).expect("collect");
        assert_eq!(s.paths, 3);
        let last = last.expect("progress reported");
        assert_eq!(last.frames_done, s.images);
        assert_eq!(last.frames_total, s.images);
        let r = skylane_dataset::DatasetReader::open(&cfg.out).expect("open");
        assert_eq!(r.len() as u64, s.images);
        let labels = r.labels().expect("labels");
        assert_eq!(labels.len() as u64, s.images);
        let mut n = 0;
        for f in r.frames() {
            let f = f.expect("frame");
            assert_eq!(f.image.dimensions(), (64, 36));
            n += 1;
        }
        assert_eq!(n, s.images);
        assert!(!dir.path().join("d.mcap.partial").exists());
    }

    #[test]
    fn bad_inputs_fail_cleanly_without_files() {
        let dir = tempfile::tempdir().expect("tmp");
        let mut cfg = CollectConfig::new(dir.path().join("x.mcap"));
        cfg.width = 100_000;
        cfg.height = 1;
        let e = collect(&route(), &cfg, |_| {})
            .expect_err("absurd camera")
            .to_string();
        assert!(e.contains("100000x1"), "{e}");
        cfg.width = 0;
        assert!(collect(&route(), &cfg, |_| {}).is_err());
        let mut cfg = CollectConfig::new(dir.path().join("no/such/dir/x.mcap"));
        cfg.width = 64;
        cfg.height = 36;
        let e = collect(&route(), &cfg, |_| {})
            .expect_err("bad dir")
            .to_string();
        assert!(e.contains("does not exist"), "{e}");
        let mut cfg = CollectConfig::new(dir.path().join("y.mcap"));
        cfg.width = 64;
        cfg.height = 36;
        for (p, h) in [(-1.0, 0.1), (1.0, f64::NAN), (50.0, 0.1), (1.0, 3.0)] {
            cfg.jitter = EnvelopeJitter {
                position_m: p,
                heading_rad: h,
            };
            let e = collect(&route(), &cfg, |_| {})
                .expect_err("bad jitter")
                .to_string();
            assert!(e.contains("envelope jitter"), "{e}");
        }
        assert_eq!(std::fs::read_dir(dir.path()).expect("ls").count(), 0);
    }
}
