//! `skylane collect`, `skylane render`: the built-in simulator (`skylane bench sim` is in
//! `skylane-bench`).

use anyhow::{bail, Context, Result};
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};
use skylane_bench::sim::parse_renderers;
use skylane_core::{default_routes_dir, params, Pose, Route};
use skylane_sim::collect::{collect, CollectConfig};
use skylane_sim::{Renderer, World};
use std::path::{Path, PathBuf};

/// Arguments of `skylane collect`.
#[derive(Debug, Args)]
pub struct CollectArgs {
    /// Route name (in fleet-config/routes) or route file.
    #[arg(long)]
    route: String,
    /// Envelope paths besides the optimal one.
    #[arg(long, default_value_t = params::ENVELOPE_AUX_PATHS)]
    aux_paths: usize,
    /// Image width, pixels.
    #[arg(long, default_value_t = params::IMAGE_WIDTH)]
    width: u32,
    /// Image height, pixels.
    #[arg(long, default_value_t = params::IMAGE_HEIGHT)]
    height: u32,
    /// Seed of the envelope's jitter.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Waypoint jitter of the auxiliary paths, metres per axis, U[-j, j] (paper: 1).
    #[arg(long, default_value_t = params::ENVELOPE_POSITION_JITTER_M)]
    position_jitter_m: f64,
    /// Heading jitter of the auxiliary paths, radians, U[-j, j] on the initial heading and
    /// every step (paper: 0.1).
    #[arg(long, default_value_t = params::ENVELOPE_HEADING_JITTER_RAD)]
    heading_jitter_rad: f64,
    /// The dataset to write (MCAP).
    #[arg(long)]
    out: PathBuf,
    /// Renderers working side by side, each with its own device and thread (faster on
    /// CPU drivers; the frames are the same for any number).
    #[arg(long, default_value_t = skylane_sim::DEFAULT_POOL_RENDERERS, value_parser = parse_renderers)]
    renderers: usize,
}

/// Arguments of `skylane render`.
#[derive(Debug, Args)]
pub struct RenderArgs {
    /// Route name (in fleet-config/routes) or route file.
    #[arg(long)]
    route: String,
    /// Camera position and heading: `X,Y,YAW` (metres east, metres north, radians from
    /// north, clockwise). Defaults to the route's start, facing the second waypoint.
    #[arg(long, allow_hyphen_values = true)]
    at: Option<String>,
    /// Image width, pixels.
    #[arg(long, default_value_t = params::IMAGE_WIDTH)]
    width: u32,
    /// Image height, pixels.
    #[arg(long, default_value_t = params::IMAGE_HEIGHT)]
    height: u32,
    /// The image to write (PNG or JPEG, by extension).
    #[arg(long)]
    out: PathBuf,
}

fn load_route(name: &str) -> Result<Route> {
    Route::resolve(name, &default_routes_dir()).with_context(|| format!("loading route `{name}`"))
}

/// Writes via a temporary name in the same folder, renamed into place when complete.
fn atomic_save(img: &image::RgbImage, out: &Path) -> Result<()> {
    let ext = out
        .extension()
        .and_then(|e| e.to_str())
        .map(|e| e.to_ascii_lowercase())
        .unwrap_or_default();
    let format = match ext.as_str() {
        "png" => image::ImageFormat::Png,
        "jpg" | "jpeg" => image::ImageFormat::Jpeg,
        _ => bail!(
            "{}: the image must end in .png, .jpg or .jpeg",
            out.display()
        ),
    };
    let mut tmp = out.as_os_str().to_owned();
    tmp.push(".partial");
    let tmp = PathBuf::from(tmp);
    let r = img
        .save_with_format(&tmp, format)
        .with_context(|| format!("writing {}", out.display()))
        .and_then(|()| {
            std::fs::rename(&tmp, out).with_context(|| format!("writing {}", out.display()))
        });
    if r.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    r
}

fn parse_at(s: &str) -> Result<(f64, f64, f64)> {
    let v: Vec<&str> = s.split(',').map(str::trim).collect();
    if v.len() != 3 {
        bail!("--at wants X,Y,YAW (three numbers), got `{s}`");
    }
    let mut n = [0.0; 3];
    for (i, p) in v.iter().enumerate() {
        n[i] = p
            .parse::<f64>()
            .ok()
            .filter(|x| x.is_finite())
            .with_context(|| format!("--at: `{p}` is not a finite number"))?;
    }
    Ok((n[0], n[1], n[2]))
}

/// `skylane collect`.
pub fn run_collect(a: CollectArgs) -> Result<()> {
    let route = load_route(&a.route)?;
    let cfg = CollectConfig {
        aux_paths: a.aux_paths,
        width: a.width,
        height: a.height,
        seed: a.seed,
        jitter: skylane_sim::EnvelopeJitter {
            position_m: a.position_jitter_m,
            heading_rad: a.heading_jitter_rad,
        },
        out: a.out,
        renderers: a.renderers,
    };
    let bar = ProgressBar::new(0);
    bar.set_style(
        ProgressStyle::with_template("{msg} [{bar:40}] {pos}/{len} frames ({per_sec}, eta {eta})")
            .unwrap_or_else(|_| ProgressStyle::default_bar())
            .progress_chars("=> "),
    );
    let summary = collect(&route, &cfg, |p| {
        if bar.length() != Some(p.frames_total) {
            bar.set_length(p.frames_total);
        }
        bar.set_position(p.frames_done);
        bar.set_message(format!("path {}/{}", p.path + 1, p.paths));
    })
    .with_context(|| {
        format!(
            "collecting route `{}` into {}",
            route.name,
            cfg.out.display()
        )
    });
    bar.finish_and_clear();
    let s = summary?;
    println!("{s}");
    println!(
        "| route | length (m) | SAC (rad) | images |\n| {} | {:.1} | {:.2} | {} |",
        s.route, s.route_length_m, s.sac_rad, s.images
    );
    Ok(())
}

/// `skylane render`.
pub fn run_render(a: RenderArgs) -> Result<()> {
    let route = load_route(&a.route)?;
    let (x, y, yaw) = match &a.at {
        Some(s) => parse_at(s)?,
        None => {
            let w = &route.waypoints;
            (w[0].x, w[0].y, skylane_core::bearing(&w[0], &w[1]))
        }
    };
    let world = World::generate(&route)?;
    world.check_inside(x, y)?;
    let mut r = Renderer::new(&world, a.width, a.height)?;
    let img = r.render(&Pose::new(x, y, route.altitude_m, yaw))?;
    atomic_save(&img, &a.out)?;
    println!(
        "{}: {}x{} frame of {} world (seed {}) at ({x:.2}, {y:.2}), yaw {yaw:.3} rad, via {}",
        a.out.display(),
        a.width,
        a.height,
        world.spec.kind,
        world.spec.seed,
        r.adapter_name()
    );
    Ok(())
}

/// `skylane sim …`.
#[derive(Debug, clap::Subcommand)]
pub enum SimCmd {
    /// The route's world and the simulator's flight model behind MAVLink (ArduCopter's
    /// GUIDED rules: HEARTBEAT, SYS_STATUS, LOCAL_POSITION_NED, ATTITUDE,
    /// GLOBAL_POSITION_INT, COMMAND_ACK; SET_MODE, arming, NAV_TAKEOFF, NAV_LAND,
    /// SET_POSITION_TARGET_LOCAL_NED), its camera as RTP/UDP with `--rtp`.
    Vehicle(skylane_vehicle::cli::Args),
}

/// Runs `skylane sim …`.
pub fn run_sim(cmd: SimCmd) -> Result<()> {
    match cmd {
        SimCmd::Vehicle(a) => skylane_vehicle::cli::run(a),
    }
}
