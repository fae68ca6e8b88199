//! `skylane sim vehicle`: the route's world and the simulator's flight model behind
//! MAVLink, with its camera as an RTP/UDP stream.

use crate::defaults;
use crate::rules::{Copter, CopterConfig};
use crate::server::{serve, CameraStream, ServerConfig};
use anyhow::{bail, Context, Result};
use clap::Parser;
use skylane_autopilot::GeoOrigin;
use skylane_core::{default_routes_dir, params, Pose, Route};
use skylane_flight::Start;
use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// Run the simulator as a MAVLink vehicle (ArduCopter's GUIDED rules).
#[derive(Debug, Parser)]
pub struct Args {
    /// Where MAVLink clients connect: `tcpin:HOST:PORT` (any number of clients).
    #[arg(long, default_value = "tcpin:127.0.0.1:5760")]
    pub mavlink: String,
    /// Route name under the routes folder, or a path to a route `.toml`: its world, and the
    /// vehicle stands at its start.
    #[arg(long, default_value = "blocks-1")]
    pub route: String,
    /// The routes folder.
    #[arg(long, env = "SKYLANE_ROUTES_DIR")]
    pub routes_dir: Option<PathBuf>,
    /// Start displaced from the first waypoint with this seed (as `skylane drone
    /// --start-seed`); default the nominal start.
    #[arg(long)]
    pub start_seed: Option<u64>,
    /// Stream the camera as RTP/UDP to this address (e.g. 127.0.0.1:5600).
    #[arg(long)]
    pub rtp: Option<SocketAddr>,
    /// Camera width, pixels.
    #[arg(long, default_value_t = params::IMAGE_WIDTH)]
    pub width: u32,
    /// Camera height, pixels.
    #[arg(long, default_value_t = params::IMAGE_HEIGHT)]
    pub height: u32,
    /// Camera frames per second.
    #[arg(long, default_value_t = defaults::CAMERA_HZ)]
    pub camera_hz: f64,
    /// Telemetry rate (positions, attitude), Hz.
    #[arg(long, default_value_t = defaults::TELEMETRY_HZ)]
    pub telemetry_hz: f64,
    /// The geodetic point of the route frame's origin: LAT,LON,ALT.
    #[arg(long, default_value = defaults::DEFAULT_ORIGIN)]
    pub origin: GeoOrigin,
    /// A pre-arm check that fails: every arming is refused with "PreArm: <this>".
    #[arg(long)]
    pub refuse_arming: Option<String>,
    /// MAVLink 2 signing key, 64 hex digits: unsigned messages are refused.
    #[arg(long, env = "SKYLANE_MAVLINK_KEY", hide_env_values = true)]
    pub signing_key: Option<String>,
    /// Stop after this many seconds (default: until SIGINT/SIGTERM).
    #[arg(long)]
    pub max_seconds: Option<f64>,
}

fn listen_addr(s: &str) -> Result<SocketAddr> {
    let addr = s
        .strip_prefix("tcpin:")
        .with_context(|| format!("--mavlink {s:?}: the vehicle listens on tcpin:HOST:PORT"))?;
    addr.parse()
        .with_context(|| format!("--mavlink {s:?}: {addr:?} is not HOST:PORT"))
}

/// Runs the vehicle until SIGINT/SIGTERM or `--max-seconds`.
pub fn run(a: Args) -> Result<()> {
    let listen = listen_addr(&a.mavlink)?;
    let dir = a.routes_dir.clone().unwrap_or_else(default_routes_dir);
    let route = Route::resolve(&a.route, &dir).with_context(|| format!("route {}", a.route))?;
    let world = skylane_sim::World::generate(&route).context("world")?;
    let collider = skylane_sim::Collider::new(&world);
    let start = Start::from_seed(a.start_seed).pose(&route);
    // The ground under the start: sweep down from the flight height.
    let from = nalgebra::Point3::new(start.x, start.y, route.altitude_m);
    let to = nalgebra::Point3::new(
        start.x,
        start.y,
        route.altitude_m - defaults::GROUND_PROBE_M,
    );
    let ground_z = collider
        .sweep(&from, &to)
        .map(|c| c.position.z)
        .with_context(|| format!("no ground under the start of {}", route.name))?;
    let copter = Copter::new(
        CopterConfig {
            x: start.x,
            y: start.y,
            ground_z,
            yaw: start.yaw,
            max_yaw_rate_rad_s: params::MAX_YAW_RATE_RAD_S,
            refuse_arming: a.refuse_arming.clone(),
        },
        Some(collider),
    );
    let signing_key = a
        .signing_key
        .as_deref()
        .map(skylane_autopilot::link::parse_signing_key)
        .transpose()?;
    if !(a.camera_hz.is_finite() && a.camera_hz > 0.0) {
        bail!("--camera-hz must be a positive number");
    }
    let cfg = ServerConfig {
        origin: a.origin,
        telemetry_hz: a.telemetry_hz,
        signing_key,
        camera: a.rtp.map(|dest| CameraStream {
            dest,
            width: a.width,
            height: a.height,
            hz: a.camera_hz,
        }),
        max_duration: a.max_seconds.map(Duration::from_secs_f64),
    };
    let stop = Arc::new(AtomicBool::new(false));
    stop_on_signals(stop.clone())?;
    let pose = Arc::new(Mutex::new(Pose::new(start.x, start.y, ground_z, start.yaw)));
    eprintln!(
        "vehicle: route {} ({} world), at ({:.2}, {:.2}) on the ground at {:.2} m, heading {:.3} rad; ArduCopter GUIDED rules{}",
        route.name,
        route.world.kind,
        start.x,
        start.y,
        ground_z,
        start.yaw,
        if signing_key.is_some() { "; MAVLink 2 signing required" } else { "" }
    );
    let camera = match cfg.camera {
        Some(c) => Some(camera_thread(world, c, pose.clone(), stop.clone())?),
        None => None,
    };
    let listener =
        std::net::TcpListener::bind(listen).with_context(|| format!("listening on {listen}"))?;
    eprintln!(
        "vehicle: MAVLink on tcp:{}",
        listener.local_addr().unwrap_or(listen)
    );
    let summary = serve(copter, &cfg, listener, stop.clone(), pose);
    stop.store(true, Ordering::Relaxed);
    let frames = match camera {
        Some(t) => t
            .join()
            .map_err(|_| anyhow::anyhow!("camera thread panicked"))??,
        None => 0,
    };
    let mut s = summary?;
    s.frames = frames;
    eprintln!(
        "vehicle: done: {} client(s), {} messages in, {} out, setpoints {} taken / {} dropped, {} camera frames",
        s.clients, s.messages_in, s.messages_out, s.setpoints.0, s.setpoints.1, s.frames
    );
    Ok(())
}

/// Renders the world at the vehicle's pose `hz` times a second and streams it.
fn camera_thread(
    world: skylane_sim::World,
    c: CameraStream,
    pose: Arc<Mutex<Pose>>,
    stop: Arc<AtomicBool>,
) -> Result<std::thread::JoinHandle<Result<u64>>> {
    let (ready_tx, ready_rx) = std::sync::mpsc::channel::<Result<()>>();
    let t = std::thread::Builder::new()
        .name("vehicle-camera".into())
        .spawn(move || -> Result<u64> {
            let setup = (|| -> Result<_> {
                let r =
                    skylane_sim::Renderer::new(&world, c.width, c.height).context("renderer")?;
                let p = skylane_camera::RtpPublisher::new(c.dest, c.width, c.height)
                    .context("RTP publisher")?;
                Ok((r, p))
            })();
            let (mut renderer, mut publisher) = match setup {
                Ok(v) => {
                    let _ = ready_tx.send(Ok(()));
                    v
                }
                Err(e) => {
                    let msg = format!("{e:#}");
                    let _ = ready_tx.send(Err(e));
                    bail!("{msg}");
                }
            };
            let period = Duration::from_secs_f64(1.0 / c.hz);
            let mut buf = vec![0u8; c.width as usize * c.height as usize * 3];
            let mut next = Instant::now();
            while !stop.load(Ordering::Relaxed) {
                let p = *pose
                    .lock()
                    .map_err(|_| anyhow::anyhow!("pose lock poisoned"))?;
                renderer.render_into(&p, &mut buf).context("render")?;
                if let Err(e) = publisher.push(&buf) {
                    tracing::warn!(error = %e, "frame not streamed");
                }
                next += period;
                let now = Instant::now();
                if next > now {
                    std::thread::sleep(next - now);
                } else {
                    next = now;
                }
            }
            Ok(publisher.pushed())
        })
        .context("camera thread")?;
    match ready_rx.recv() {
        Ok(Ok(())) => Ok(t),
        Ok(Err(e)) => Err(e.context("the vehicle's camera")),
        Err(_) => Err(anyhow::anyhow!(
            "the vehicle's camera thread ended at start"
        )),
    }
}

/// Sets `stop` on SIGINT or SIGTERM (a thread with a small tokio runtime for the signals).
fn stop_on_signals(stop: Arc<AtomicBool>) -> Result<()> {
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .context("signal runtime")?;
    std::thread::Builder::new()
        .name("vehicle-signals".into())
        .spawn(move || {
            rt.block_on(async {
                let Ok(mut term) =
                    tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate())
                else {
                    return;
                };
                tokio::select! {
                    _ = tokio::signal::ctrl_c() => {}
                    _ = term.recv() => {}
                }
            });
            stop.store(true, Ordering::Relaxed);
        })
        .context("signal thread")?;
    Ok(())
}
