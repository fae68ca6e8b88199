//! `skylane bench sim`: the simulator's frame rates (both worlds, 512x288 and 256x144),
//! against the backbone's at the same sizes, and a whole collection.

use anyhow::{Context, Result};
use skylane_core::{default_routes_dir, Pose, Route, WorldKind};
use skylane_sim::collect::{collect, CollectConfig};
use skylane_sim::{Renderer, RendererPool, World};
use std::fmt::Write as _;
use std::path::Path;
use std::time::Instant;

/// Arguments of `skylane bench sim`.
#[derive(Debug, clap::Args)]
pub struct SimBench {
    /// Frames rendered per measurement.
    #[arg(long, default_value_t = 200)]
    frames: u32,
    /// Measurements per world and size; the best and the median are reported (the best is
    /// what the machine can do, the median what it did under its load).
    #[arg(long, default_value_t = 3)]
    repeat: u32,
    /// Route whose whole collection (16 aux paths) is timed; `none` skips it.
    #[arg(long, default_value = "blocks-1")]
    collect_route: String,
    /// Worlds to measure (default both).
    #[arg(long, value_delimiter = ',', default_value = "blocks,landscape", value_parser = parse_world)]
    worlds: Vec<WorldKind>,
    /// Renderers of the pool measured beside the single renderer (as `collect` uses them).
    #[arg(long, default_value_t = skylane_sim::DEFAULT_POOL_RENDERERS, value_parser = parse_renderers)]
    renderers: usize,
    /// Skip the backbone's frame rate (the baseline of the "ten times faster than the CNN"
    /// target; measured when the model store holds the backbone's weights).
    #[arg(long)]
    no_backbone: bool,
}

/// A world kind: `blocks` or `landscape`.
pub fn parse_world(s: &str) -> std::result::Result<WorldKind, String> {
    match s {
        "blocks" => Ok(WorldKind::Blocks),
        "landscape" => Ok(WorldKind::Landscape),
        other => Err(format!("unknown world `{other}` (blocks, landscape)")),
    }
}

/// The largest renderer pool the CLI accepts (each renderer holds the world's meshes).
const MAX_RENDERERS: usize = 16;

/// A renderer count from 1 to the largest pool the CLI accepts.
pub fn parse_renderers(s: &str) -> std::result::Result<usize, String> {
    match s.parse::<usize>() {
        Ok(n) if (1..=MAX_RENDERERS).contains(&n) => Ok(n),
        _ => Err(format!(
            "expected a whole number from 1 to {MAX_RENDERERS}, got `{s}`"
        )),
    }
}

fn bench_route(kind: WorldKind) -> Result<Route> {
    let text = format!(
        "name = \"bench-{kind}\"\nworld = {{ kind = \"{kind}\", seed = 1 }}\n\
         waypoints = [[0.0, 0.0], [0.0, 40.0], [30.0, 60.0], [60.0, 20.0]]\n"
    );
    Ok(Route::from_toml_str(&text, Path::new("<bench>"))?)
}

/// Frame-rate targets of issue 3 at 512x288 on 2 cores.
const TARGET_FPS_BLOCKS: f64 = 150.0;
const TARGET_FPS_LANDSCAPE: f64 = 60.0;
/// Issue 3: the simulator renders at least this many times the frames the backbone
/// consumes at the same size, so collection is bound by the CNN.
const BACKBONE_RATIO_TARGET: f64 = 10.0;

/// One measurement: frames per second and CPU milliseconds per frame.
struct Rate {
    fps: f64,
    cpu_ms: Option<f64>,
}

fn measure(frames: usize, run: &mut dyn FnMut() -> Result<()>) -> Result<Rate> {
    // This process, all threads: the renderer's driver threads included.
    let cpu0 = crate::procfs::cpu_seconds(None);
    let t = Instant::now();
    run()?;
    let dt = t.elapsed().as_secs_f64();
    let cpu_ms = cpu0
        .zip(crate::procfs::cpu_seconds(None))
        .map(|(a, b)| 1e3 * (b - a) / frames as f64);
    Ok(Rate {
        fps: frames as f64 / dt,
        cpu_ms,
    })
}

/// Best and median of repeated measurements, as text.
fn summarise(mut rates: Vec<Rate>) -> (f64, String) {
    rates.sort_by(|a, b| a.fps.total_cmp(&b.fps));
    let best = rates.last().map(|r| r.fps).unwrap_or(0.0);
    let median = &rates[rates.len() / 2];
    let cpu = median
        .cpu_ms
        .map(|c| format!(", {c:.1} CPU ms/frame"))
        .unwrap_or_default();
    (
        best,
        format!("best {best:6.1} fps, median {:6.1} fps{cpu}", median.fps),
    )
}

/// `skylane bench sim`.
pub fn run(a: SimBench) -> Result<()> {
    let cores = std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(1);
    let repeat = a.repeat.max(1);
    println!(
        "skylane bench sim: {} frames per measurement, {repeat} measurements, {cores} cores, \
         LP_NUM_THREADS={}, load average {}",
        a.frames,
        std::env::var("LP_NUM_THREADS").unwrap_or_else(|_| "unset".into()),
        crate::procfs::load_average()
    );
    // The baseline of the "ten times faster than the CNN" target, per image size.
    let sizes = [(512u32, 288u32), (256, 144)];
    let backbone: Vec<Option<f64>> = if a.no_backbone {
        println!("backbone: not measured: skipped (--no-backbone)");
        vec![None; sizes.len()]
    } else {
        match crate::model::backbone_frames_per_s(&sizes, 3) {
            Ok(rates) => {
                for (&(w, h), fps) in sizes.iter().zip(&rates) {
                    println!("backbone (VGG-16, batch 8) {w}x{h}: {fps:.2} frames/s");
                }
                rates.into_iter().map(Some).collect()
            }
            Err(e) => {
                println!("backbone: not measured: {e:#}");
                vec![None; sizes.len()]
            }
        }
    };
    for &kind in &a.worlds {
        let route = bench_route(kind)?;
        let t = Instant::now();
        let world = World::generate(&route)?;
        let gen_s = t.elapsed().as_secs_f64();
        // Poses along the route's optimal path, in flight order.
        let flight = skylane_sim::FlightConfig::for_route(&route);
        let path = &skylane_sim::envelope::plan(&route, 0, 0)[0];
        let frames = skylane_sim::envelope::fly(&route, path, &flight)?;
        let poses: Vec<Pose> = (0..a.frames as usize)
            .map(|i| frames[i % frames.len()].pose)
            .collect();
        for (&(w, h), backbone) in sizes.iter().zip(&backbone) {
            let t = Instant::now();
            let mut r = Renderer::new(&world, w, h)?;
            let setup_s = t.elapsed().as_secs_f64();
            r.render(&poses[0])?; // warm-up
            let mut pool = RendererPool::new(&world, w, h, a.renderers)?;
            pool.render_sequence(&poses[..a.renderers.min(poses.len())], |_, _| Ok(()))?;
            let mut single = Vec::new();
            let mut piped = Vec::new();
            let mut pooled = Vec::new();
            for _ in 0..repeat {
                // Closed loop: each frame rendered and read back before the next pose.
                let mut img = vec![0u8; w as usize * h as usize * 3];
                single.push(measure(poses.len(), &mut || {
                    for p in &poses {
                        r.render_into(p, &mut img)?;
                    }
                    Ok(())
                })?);
                // Collection: the next frame renders while this one is read back.
                piped.push(measure(poses.len(), &mut || {
                    r.render_sequence(&poses, |_, _| Ok(()))?;
                    Ok(())
                })?);
                // Collection as `collect` runs it: the pool's renderers side by side.
                pooled.push(measure(poses.len(), &mut || {
                    pool.render_sequence(&poses, |_, _| Ok(()))?;
                    Ok(())
                })?);
            }
            drop(pool);
            let stats = r.last_stats();
            let (best_single, single) = summarise(single);
            let (best_piped, piped) = summarise(piped);
            let (best_pooled, pooled) = summarise(pooled);
            let target = match kind {
                WorldKind::Blocks => TARGET_FPS_BLOCKS,
                WorldKind::Landscape => TARGET_FPS_LANDSCAPE,
            };
            let best = best_single.max(best_piped).max(best_pooled);
            let mut verdict = if (w, h) == (512, 288) {
                format!(
                    "; target {target:.0} fps: {}",
                    if best >= target { "met" } else { "NOT met" }
                )
            } else {
                String::new()
            };
            if let Some(b) = backbone {
                let ratio = best / b.max(1e-9);
                let _ =
                    write!(
                    verdict,
                    "; {ratio:.0}x the backbone's rate (target {BACKBONE_RATIO_TARGET:.0}x: {})",
                    if ratio >= BACKBONE_RATIO_TARGET { "met" } else { "NOT met" }
                );
            }
            println!(
                "{kind:>9} {w}x{h}: render() {single}; pipelined {piped}\n\
                 {:>9}          pool of {} renderers {pooled} ({:.2}x pipelined){verdict}\n\
                 {:>9}          {} + {} draws, {} + {} triangles (shadow + main, last frame); \
                 world generation {gen_s:.2} s, renderer setup {setup_s:.2} s, adapter {}",
                "",
                a.renderers,
                best_pooled / best_piped.max(1e-9),
                "",
                stats.shadow.draw_calls,
                stats.main.draw_calls,
                stats.shadow.triangles,
                stats.main.triangles,
                r.adapter_name()
            );
        }
    }
    println!(
        "load average after the frame rates: {}",
        crate::procfs::load_average()
    );
    if a.collect_route != "none" {
        let route = Route::resolve(&a.collect_route, &default_routes_dir())
            .with_context(|| format!("loading route `{}`", a.collect_route))?;
        let out = std::env::temp_dir().join(format!("skylane-bench-{}.mcap", std::process::id()));
        let cfg = CollectConfig::new(&out);
        let s = collect(&route, &cfg, |_| {}).context("benchmark collection");
        let _ = std::fs::remove_file(&out);
        let s = s?;
        println!(
            "collect {} ({} aux paths, {}x{}): {} images in {:.1} s wall ({:.1} s rendering, {:.0} frames/s overall), {:.1} MB, peak RSS of this process {}",
            s.route,
            cfg.aux_paths,
            cfg.width,
            cfg.height,
            s.images,
            s.wall_s,
            s.render_s,
            s.images as f64 / s.wall_s,
            s.bytes as f64 / 1e6,
            crate::procfs::peak_rss_mb().map(|m| format!("{m:.0} MB")).unwrap_or_else(|| "unknown".into())
        );
        println!(
            "load average after the collection: {}",
            crate::procfs::load_average()
        );
    }
    Ok(())
}
