//! Frame-rate profile of the renderer that stays readable on a loaded machine: renders
//! batches of frames along a test route and reports the best and the median batch, plus the
//! renderer's per-stage timings of the best batch.
//! `cargo run --release -p skylane-sim --example profile -- [blocks|landscape|both] [W H] [BATCHES] [FRAMES]`

use nalgebra::Point2;
use skylane_core::{Route, WorldKind, WorldSpec};
use skylane_sim::{envelope, FlightConfig, RenderConfig, Renderer, World};
use std::time::Instant;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().collect();
    let which = args.get(1).map(String::as_str).unwrap_or("both");
    let w: u32 = args.get(2).map(|s| s.parse()).transpose()?.unwrap_or(512);
    let h: u32 = args.get(3).map(|s| s.parse()).transpose()?.unwrap_or(288);
    let batches: usize = args.get(4).map(|s| s.parse()).transpose()?.unwrap_or(8);
    let per: usize = args.get(5).map(|s| s.parse()).transpose()?.unwrap_or(20);
    let kinds: Vec<WorldKind> = match which {
        "blocks" => vec![WorldKind::Blocks],
        "landscape" => vec![WorldKind::Landscape],
        _ => vec![WorldKind::Blocks, WorldKind::Landscape],
    };
    for kind in kinds {
        let route = Route::new(
            format!("bench-{kind}"),
            WorldSpec { kind, seed: 1 },
            vec![
                Point2::new(0.0, 0.0),
                Point2::new(0.0, 40.0),
                Point2::new(30.0, 60.0),
                Point2::new(60.0, 20.0),
            ],
        )?;
        let world = World::generate(&route)?;
        let mut cfg = RenderConfig::default();
        if let Ok(v) = std::env::var("SHADOW") {
            cfg.shadow_map_size = v.parse()?;
        }
        if let Ok(v) = std::env::var("MSAA") {
            cfg.msaa_samples = v.parse()?;
        }
        let mut r = Renderer::with_config(&world, w, h, cfg)?;
        let frames = envelope::fly(
            &route,
            &envelope::plan(&route, 0, 0)[0],
            &FlightConfig::for_route(&route),
        )?;
        let mut img = vec![0u8; (w * h * 3) as usize];
        r.render_into(&frames[0].pose, &mut img)?;
        let mut fps = Vec::with_capacity(batches);
        let mut k = 0usize;
        let cpu0 = cpu_seconds();
        for _ in 0..batches {
            let t = Instant::now();
            for _ in 0..per {
                r.render_into(&frames[k % frames.len()].pose, &mut img)?;
                k += 1;
            }
            fps.push(per as f64 / t.elapsed().as_secs_f64());
        }
        let cpu_ms = 1e3 * (cpu_seconds() - cpu0) / (batches * per) as f64;
        fps.sort_by(f64::total_cmp);
        println!(
            "{kind:>9} {w}x{h}: best {:6.1} fps, median {:6.1} fps ({batches} x {per} frames); \
             {cpu_ms:.2} CPU ms/frame (all threads)",
            fps[fps.len() - 1],
            fps[fps.len() / 2],
        );
        println!("          last frame: {:?}", r.last_stats());
        // Pipelined: the next frame renders while this one is read back.
        let poses: Vec<_> = (0..batches * per)
            .map(|i| frames[i % frames.len()].pose)
            .collect();
        let t = Instant::now();
        let cpu0 = cpu_seconds();
        r.render_sequence(&poses, |_, _| Ok(()))?;
        println!(
            "          sequence: {:6.1} fps, {:.2} CPU ms/frame",
            poses.len() as f64 / t.elapsed().as_secs_f64(),
            1e3 * (cpu_seconds() - cpu0) / poses.len() as f64
        );
    }
    Ok(())
}

/// User + system CPU time of this process (all threads), seconds.
fn cpu_seconds() -> f64 {
    let s = std::fs::read_to_string("/proc/self/stat").unwrap_or_default();
    let rest = s.rsplit_once(')').map(|(_, r)| r).unwrap_or("");
    let f: Vec<&str> = rest.split_whitespace().collect();
    let tick = |i: usize| f.get(i).and_then(|v| v.parse::<f64>().ok()).unwrap_or(0.0);
    // Fields after the command: state is 0, utime 11, stime 12 (clock ticks of 10 ms).
    (tick(11) + tick(12)) / 100.0
}
