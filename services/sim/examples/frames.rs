//! Renders a few frames of both worlds along a test route into a folder, and times them.
//! `cargo run -p skylane-sim --example frames -- OUT_DIR [WIDTH HEIGHT]`

use nalgebra::Point2;
use skylane_core::{Route, WorldKind, WorldSpec};
use skylane_sim::{envelope, FlightConfig, Renderer, World};
use std::time::Instant;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().collect();
    let out = std::path::PathBuf::from(args.get(1).map(String::as_str).unwrap_or("frames"));
    let w: u32 = args.get(2).map(|s| s.parse()).transpose()?.unwrap_or(512);
    let h: u32 = args.get(3).map(|s| s.parse()).transpose()?.unwrap_or(288);
    std::fs::create_dir_all(&out)?;
    for kind in [WorldKind::Blocks, WorldKind::Landscape] {
        let route = Route::new(
            format!("demo-{kind}"),
            WorldSpec { kind, seed: 1 },
            vec![
                Point2::new(0.0, 0.0),
                Point2::new(0.0, 40.0),
                Point2::new(30.0, 60.0),
                Point2::new(60.0, 20.0),
            ],
        )?;
        let t = Instant::now();
        let world = World::generate(&route)?;
        println!(
            "{kind}: generated in {:.2} s ({} blocks, {} trees, {} lakes)",
            t.elapsed().as_secs_f64(),
            world.blocks.len(),
            world.trees.len(),
            world.lakes.len()
        );
        let t = Instant::now();
        let mut cfg = skylane_sim::RenderConfig::default();
        if let Ok(v) = std::env::var("MSAA") {
            cfg.msaa_samples = v.parse()?;
        }
        if let Ok(v) = std::env::var("SHADOW") {
            cfg.shadow_map_size = v.parse()?;
        }
        if let Ok(v) = std::env::var("TREES") {
            cfg.tree_draw_distance_m = v.parse()?;
        }
        if let Ok(v) = std::env::var("LOD") {
            let k: f64 = v.parse()?;
            for d in cfg.lod_distances_m.iter_mut() {
                *d *= k;
            }
        }
        if let Ok(v) = std::env::var("FAR") {
            cfg.far_m = v.parse()?;
        }
        let mut r = Renderer::with_config(&world, w, h, cfg)?;
        println!(
            "{kind}: renderer in {:.2} s on {}",
            t.elapsed().as_secs_f64(),
            r.adapter_name()
        );
        let frames = envelope::fly(
            &route,
            &envelope::plan(&route, 0, 0)[0],
            &FlightConfig::for_route(&route),
        )?;
        for (i, f) in frames.iter().step_by(frames.len() / 5).enumerate() {
            r.render(&f.pose)?
                .save(out.join(format!("{kind}-{i}.png")))?;
        }
        let t = Instant::now();
        let n = 100;
        for i in 0..n {
            r.render(&frames[i * 3 % frames.len()].pose)?;
        }
        println!(
            "{kind}: {:.1} fps at {w}x{h}",
            n as f64 / t.elapsed().as_secs_f64()
        );
    }
    Ok(())
}
