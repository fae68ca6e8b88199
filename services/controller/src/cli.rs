//! `skylane-controller`: flies one simulated drone along a route with the yaw commands of
//! the inference process (iceoryx2), logs the flight to MCAP and publishes telemetry over
//! Zenoh. Prints a one-line JSON summary on stdout when the flight ends.
//!
//! The command line lives in the library so that two binaries run it:
//! `skylane-controller` and `skylane service controller` (what `skylane drone` starts: one
//! binary on the drone). Like a binary's front, it returns `anyhow` errors with context.

use anyhow::{Context, Result};
use clap::{Parser, ValueEnum};
use skylane_controller::airframe::{AnyCamera, AnyMotion};
use skylane_controller::{
    fly_guarded, wait_ready, Channels, ClockMode, ControllerConfig, FailsafeConfig, FlightSummary,
    NotReady, PlatformGuard, Sinks, TelemetryConfig, TelemetryLink, TelemetryStats,
    ThumbnailConfig, Thumbnails,
};
use skylane_core::{default_routes_dir, params, Route};
use skylane_flight::{
    unix_ns, Ended, FlightInfo, FlightLogConfig, FlightLogWriter, SimCamera, SimFlight, Start,
};
use skylane_shm::{ChannelConfig, CommandReceiver, FrameSender};
use skylane_zenoh::ZenohArgs;
use std::path::PathBuf;
use std::time::Duration;

/// Pacing of the simulation.
#[derive(Debug, Clone, Copy, ValueEnum)]
pub enum Clock {
    /// Wait for the command answering each frame (deterministic).
    LockStep,
    /// One step per time step of wall time.
    RealTime,
}

/// Fly one simulated drone: camera and motion here, yaw from the inference process.
#[derive(Debug, Parser)]
#[command(name = "skylane-controller", version, about)]
pub struct Args {
    /// Drone id (names the iceoryx2 services and Zenoh keys).
    #[arg(long)]
    id: String,
    /// Route name under the routes folder, or a path to a route `.toml`.
    #[arg(long)]
    route: String,
    /// The routes folder.
    #[arg(long, env = "SKYLANE_ROUTES_DIR")]
    routes_dir: Option<PathBuf>,
    /// Flight id (default: `<id>-<unix seconds>`).
    #[arg(long)]
    flight_id: Option<String>,
    /// Pacing of the simulation.
    #[arg(long, value_enum, default_value = "lock-step")]
    clock: Clock,
    /// MCAP flight log to write.
    #[arg(long)]
    log: Option<PathBuf>,
    /// Log one camera frame in this many (0: none).
    #[arg(long, default_value_t = skylane_flight::log::DEFAULT_IMAGE_EVERY)]
    image_every: u64,
    /// Zenoh, for telemetry (default: connect to tcp/127.0.0.1:7447; default identity with
    /// --certs: the drone id).
    #[command(flatten)]
    zenoh: ZenohArgs,
    /// Do not publish telemetry.
    #[arg(long)]
    no_telemetry: bool,
    /// Telemetry samples buffered while Zenoh is unreachable.
    #[arg(long, default_value_t = skylane_controller::telemetry::DEFAULT_BUFFER_CAPACITY)]
    telemetry_buffer: usize,
    /// Failsafe: no finite command for this long → hold heading and hover, milliseconds
    /// (default: 500 in real time, 10000 in lock-step, where simulated time waits).
    #[arg(long)]
    command_timeout_ms: Option<u64>,
    /// Wait before take-off for the inference to answer a probe frame (its model verified,
    /// loaded and answering), seconds; none by then: the drone does not take off (exit
    /// status 1, the reason on stderr and in the JSON line). Also the wait for the first
    /// command under the lock-step clock.
    #[arg(long, visible_alias = "ready-timeout-s", default_value_t = skylane_controller::control::DEFAULT_STARTUP_TIMEOUT.as_secs())]
    startup_timeout_s: u64,
    /// A failsafe longer than this lands the drone, seconds.
    #[arg(long, default_value_t = params::FAILSAFE_LAND_AFTER_S)]
    land_after_s: f64,
    /// Stop after this many steps.
    #[arg(long)]
    max_steps: Option<u64>,
    /// Start from a random displacement of the first waypoint drawn with this seed
    /// (default: the nominal start).
    #[arg(long)]
    start_seed: Option<u64>,
    /// Camera width, pixels.
    #[arg(long, default_value_t = params::IMAGE_WIDTH)]
    width: u32,
    /// Camera height, pixels.
    #[arg(long, default_value_t = params::IMAGE_HEIGHT)]
    height: u32,
    /// Camera thumbnails for the dashboard, per second (0: none).
    #[arg(long, default_value_t = skylane_controller::thumbnail::DEFAULT_THUMBNAIL_HZ)]
    thumbnail_hz: f64,
    /// Thumbnail width, pixels.
    #[arg(long, default_value_t = skylane_controller::thumbnail::DEFAULT_THUMBNAIL_WIDTH)]
    thumbnail_width: u32,
    /// Seconds to wait at the end for buffered telemetry to go out and for the telemetry
    /// service to confirm it has the whole flight (putting again what it lacks).
    #[arg(long, default_value_t = skylane_controller::telemetry::DEFAULT_CLOSE_LINGER.as_secs_f64())]
    telemetry_linger_s: f64,
    /// Fly an autopilot over MAVLink instead of the simulator: `mavlink:udpin:0.0.0.0:14550`,
    /// `tcp:HOST:PORT`, `serial:/dev/ttyACM0:921600` (take-off in GUIDED, velocity + yaw
    /// setpoints, LAND at the end).
    #[arg(long, value_name = "ENDPOINT")]
    autopilot: Option<String>,
    /// MAVLink 2 signing key for the autopilot link, 64 hex digits.
    #[arg(long, env = "SKYLANE_MAVLINK_KEY", hide_env_values = true)]
    mavlink_key: Option<String>,
    /// Take the pose from GLOBAL_POSITION_INT converted from this origin (LAT,LON,ALT of the
    /// route frame's 0,0,0) instead of LOCAL_POSITION_NED.
    #[arg(long, value_name = "LAT,LON,ALT")]
    origin: Option<skylane_autopilot::GeoOrigin>,
    /// The camera: a GStreamer pipeline ending in an appsink (default: the simulator's).
    #[arg(long, value_name = "PIPELINE")]
    camera: Option<String>,
    /// A camera frame counts only if it arrived this long after the capture began
    /// (lock-step over a live stream: the frame after the step), milliseconds.
    #[arg(long, default_value_t = 0)]
    camera_settle_ms: u64,
    /// No new camera frame for this long: the camera has stalled (failsafe), milliseconds.
    #[arg(long, default_value_t = skylane_camera::defaults::STALL_TIMEOUT.as_millis() as u64)]
    camera_stall_ms: u64,
}

/// Flies the flight; with telemetry, the link drains its buffer (up to the linger) however
/// the flight ends, the last sample included.
pub fn run(a: Args) -> Result<()> {
    let dir = a.routes_dir.clone().unwrap_or_else(default_routes_dir);
    let route = Route::resolve(&a.route, &dir).with_context(|| format!("route {}", a.route))?;
    let start = Start::from_seed(a.start_seed);
    let flight_id = a
        .flight_id
        .clone()
        .unwrap_or_else(|| format!("{}-{}", a.id, unix_ns() / 1_000_000_000));
    if !(a.land_after_s.is_finite() && a.land_after_s >= 0.0) {
        anyhow::bail!("--land-after-s must be a non-negative number of seconds");
    }
    let clock = match a.clock {
        Clock::LockStep => ClockMode::LockStep,
        Clock::RealTime => ClockMode::RealTime,
    };
    // The simulator's world only where the simulator flies or films.
    let world = if a.autopilot.is_none() || a.camera.is_none() {
        Some(skylane_sim::World::generate(&route).context("world")?)
    } else {
        None
    };
    let mut camera = open_camera(&a, world.as_ref())?;
    let channel_cfg = ChannelConfig {
        max_frame_bytes: a.width as usize * a.height as usize * 3,
        ..ChannelConfig::default()
    };
    let (node, cleaned) =
        skylane_shm::open_node(&format!("skylane-controller-{}", a.id)).context("iceoryx2 node")?;
    if cleaned > 0 {
        tracing::info!(cleaned, "cleaned up shared memory of dead processes");
    }
    let frames = FrameSender::for_drone(&node, &a.id, &channel_cfg).context("frames service")?;
    let commands =
        CommandReceiver::for_drone(&node, &a.id, &channel_cfg).context("commands service")?;
    // Ready before take-off: the inference answers a probe frame, or the drone stays down.
    let channels = Channels {
        node: &node,
        frames: &frames,
        commands: &commands,
    };
    if !wait_for_inference(&a, &channels, &flight_id, &route.name, clock)? {
        return Ok(());
    }
    let (mut motion, monitor) = open_motion(&a, &route, world.as_ref(), clock, start)?;
    let time_step_s = match &motion {
        AnyMotion::Sim(m) => m.time_step_s(),
        AnyMotion::Mavlink(_) => params::TIME_STEP_S,
    };
    let guard = PlatformGuard {
        link: monitor,
        camera_faults_failsafe: a.camera.is_some(),
    };
    let telemetry = start_telemetry(&a)?;
    let linger = Duration::from_secs_f64(a.telemetry_linger_s.max(0.0));
    if !(a.thumbnail_hz.is_finite() && a.thumbnail_hz >= 0.0) {
        anyhow::bail!("--thumbnail-hz must be a non-negative number");
    }
    let mut thumbnails = telemetry.as_ref().and_then(|t| {
        Thumbnails::start(
            ThumbnailConfig {
                rate_hz: a.thumbnail_hz,
                width: a.thumbnail_width,
            },
            t.thumbnail_slot(),
        )
    });
    let cfg = ControllerConfig {
        drone_id: a.id.clone(),
        flight_id: flight_id.clone(),
        route: route.clone(),
        clock,
        time_step_s,
        failsafe: FailsafeConfig {
            command_timeout: a
                .command_timeout_ms
                .map_or(clock.default_command_timeout(), Duration::from_millis),
            startup_timeout: Duration::from_secs(a.startup_timeout_s),
            land_after: Duration::from_secs_f64(a.land_after_s),
        },
        max_steps: a.max_steps,
    };
    let mut log = open_log(&a, &flight_id, &route, &cfg, &motion)?;
    tracing::info!(drone = %a.id, flight = %flight_id, route = %route.name, clock = clock.name(), "take-off");
    let flown = fly_guarded(
        &cfg,
        &mut camera,
        &mut motion,
        &channels,
        Sinks {
            telemetry: telemetry.as_ref(),
            log: log.as_mut(),
            thumbnails: thumbnails.as_mut(),
        },
        guard,
    );
    let landed = land(&mut motion);
    let summary = match flown {
        Ok(s) => s,
        Err(e) => {
            drop(thumbnails);
            // The samples already flown still go to the ground, the last one included, and
            // the log keeps what was written.
            if let Some(l) = log {
                if let Err(le) = l.finish() {
                    tracing::warn!(error = %le, "the flight log did not finish");
                }
            }
            if let Some(t) = telemetry {
                let st = t.close(linger);
                tracing::warn!(
                    sent = st.sent,
                    undelivered = st.queued,
                    dropped = st.dropped,
                    "flight failed; telemetry drained"
                );
            }
            return Err(anyhow::Error::new(e).context("flight"));
        }
    };
    // The last thumbnail is encoded and handed to the link before it closes.
    let thumbs_offered = thumbnails.as_ref().map_or(0, |t| t.offered);
    drop(thumbnails);
    let log_path = match log {
        Some(l) => Some(l.finish().context("finishing the flight log")?),
        None => None,
    };
    let tstats = telemetry.map(|t| t.close(linger));
    let out = summary_json(
        &a,
        &flight_id,
        &route.name,
        clock,
        &summary,
        &motion,
        SummaryExtras {
            landed,
            telemetry: tstats,
            thumbnails_offered: thumbs_offered,
            log: log_path,
        },
    )?;
    println!("{out}");
    tracing::info!(steps = summary.flight.steps, "flight over");
    Ok(())
}

/// The camera: the GStreamer pipeline of `--camera`, else the simulator's.
fn open_camera(a: &Args, world: Option<&skylane_sim::World>) -> Result<AnyCamera> {
    Ok(match (&a.camera, world) {
        (Some(p), _) => {
            let mut cc = skylane_camera::CameraConfig::new(a.width, a.height);
            cc.settle = Duration::from_millis(a.camera_settle_ms);
            cc.stall_timeout = Duration::from_millis(a.camera_stall_ms);
            AnyCamera::Gst(Box::new(
                skylane_camera::GstCamera::start(p, cc).context("--camera")?,
            ))
        }
        (None, Some(w)) => {
            AnyCamera::Sim(SimCamera::new(w, a.width, a.height).context("simulated camera")?)
        }
        (None, None) => anyhow::bail!("no camera"),
    })
}

/// Waits for the inference to answer a probe frame. `Ok(true)`: ready, take off;
/// `Ok(false)`: stopped before take-off; not ready in time: the JSON line on stdout and the
/// error.
fn wait_for_inference(
    a: &Args,
    channels: &Channels<'_>,
    flight_id: &str,
    route: &str,
    clock: ClockMode,
) -> Result<bool> {
    match wait_ready(
        channels,
        a.width,
        a.height,
        Duration::from_secs(a.startup_timeout_s),
    ) {
        Ok(r) => {
            tracing::info!(
                drone = %a.id,
                model = %r.model_sha256,
                version = ?r.model_version,
                waited_s = r.waited.as_secs_f64(),
                "inference ready: probe frame answered"
            );
            Ok(true)
        }
        Err(NotReady::Stopped) => {
            tracing::info!(drone = %a.id, "stopped before take-off");
            Ok(false)
        }
        Err(e) => {
            let out = serde_json::json!({
                "drone_id": a.id,
                "flight_id": flight_id,
                "route": route,
                "clock": clock.name(),
                "outcome": {"status": "not_ready", "kind": e.kind(), "reason": e.to_string()},
                "steps": 0,
            });
            println!("{out}");
            tracing::error!(drone = %a.id, "{e}");
            Err(anyhow::Error::new(e).context(format!("drone {}", a.id)))
        }
    }
}

/// The autopilot link's fault check, for the platform guard.
type LinkFault = std::sync::Arc<dyn Fn() -> Option<String> + Send + Sync>;

/// The motion: take-off over MAVLink with `--autopilot` (with the link's fault check), else
/// the simulated flight from `start`.
fn open_motion(
    a: &Args,
    route: &Route,
    world: Option<&skylane_sim::World>,
    clock: ClockMode,
    start: Start,
) -> Result<(AnyMotion, Option<LinkFault>)> {
    match (&a.autopilot, world) {
        (Some(ep), _) => {
            let endpoint: skylane_autopilot::Endpoint = ep.parse()?;
            let link_cfg = skylane_autopilot::LinkConfig {
                signing_key: a
                    .mavlink_key
                    .as_deref()
                    .map(skylane_autopilot::link::parse_signing_key)
                    .transpose()?,
            };
            let link = skylane_autopilot::Link::open(&endpoint, &link_cfg)
                .with_context(|| format!("--autopilot {ep}"))?;
            let settings = skylane_autopilot::FlightSettings::for_route(
                route,
                a.origin.map_or(
                    skylane_autopilot::PoseSource::LocalNed,
                    skylane_autopilot::PoseSource::Global,
                ),
                match clock {
                    ClockMode::LockStep => skylane_autopilot::Pacing::StopAndGo,
                    ClockMode::RealTime => skylane_autopilot::Pacing::RealTime,
                },
            );
            tracing::info!(autopilot = %endpoint, "taking off over MAVLink");
            let flight = skylane_autopilot::MavlinkFlight::take_off(link, settings)
                .with_context(|| format!("take-off over MAVLink ({endpoint})"))?;
            let m = flight.link().monitor();
            let fault: LinkFault = std::sync::Arc::new(move || m.fault());
            Ok((AnyMotion::Mavlink(Box::new(flight)), Some(fault)))
        }
        (None, Some(w)) => Ok((
            AnyMotion::Sim(SimFlight::new(route, w, start).context("simulated flight")?),
            None,
        )),
        (None, None) => anyhow::bail!("no motion"),
    }
}

/// The telemetry link (none with `--no-telemetry`); default connect: the local router.
fn start_telemetry(a: &Args) -> Result<Option<TelemetryLink>> {
    if a.no_telemetry {
        return Ok(None);
    }
    let mut z = a.zenoh.clone();
    if z.zenoh_config.is_none() && z.connect.is_empty() {
        z.connect = vec![skylane_controller::telemetry::DEFAULT_CONNECT.to_string()];
    }
    let zenoh = z
        .settings(&a.id)
        .build()
        .context("telemetry's Zenoh config")?;
    Ok(Some(TelemetryLink::start(
        &a.id,
        TelemetryConfig {
            zenoh,
            buffer_capacity: a.telemetry_buffer,
        },
    )))
}

/// The MCAP flight log of `--log`, its header from the flight about to start.
fn open_log(
    a: &Args,
    flight_id: &str,
    route: &Route,
    cfg: &ControllerConfig,
    motion: &AnyMotion,
) -> Result<Option<FlightLogWriter>> {
    let Some(p) = &a.log else {
        return Ok(None);
    };
    let info = FlightInfo {
        log_version: skylane_flight::log::FLIGHT_LOG_VERSION,
        drone_id: a.id.clone(),
        flight_id: flight_id.to_string(),
        route_toml: route.to_toml(),
        clock: cfg.clock.name().to_string(),
        time_step_s: cfg.time_step_s,
        start: skylane_flight::Motion::pose(motion),
        start_unix_ns: unix_ns(),
    };
    let config = FlightLogConfig {
        image_every: a.image_every,
        ..FlightLogConfig::default()
    };
    Ok(Some(
        FlightLogWriter::create(p, &info, config).context("flight log")?,
    ))
}

/// What the end of a flight adds to its summary line.
struct SummaryExtras {
    landed: Option<bool>,
    telemetry: Option<TelemetryStats>,
    thumbnails_offered: u64,
    log: Option<PathBuf>,
}

/// How a flight ended, as the summary's `outcome`: the completion rule's verdict
/// (`{"status": "completed" | "crashed" | ...}`), or `stopped` / `step_limit`.
pub fn outcome_json(summary: &FlightSummary) -> Result<serde_json::Value, serde_json::Error> {
    Ok(match summary.flight.ended {
        Ended::Judged => serde_json::to_value(&summary.flight.metrics.completion)?,
        Ended::Stopped => serde_json::json!({"status": "stopped"}),
        Ended::StepLimit => serde_json::json!({"status": "step_limit"}),
    })
}

/// The one-line JSON summary of a flown flight.
fn summary_json(
    a: &Args,
    flight_id: &str,
    route: &str,
    clock: ClockMode,
    summary: &FlightSummary,
    motion: &AnyMotion,
    x: SummaryExtras,
) -> Result<serde_json::Value> {
    let m = &summary.flight.metrics;
    let outcome = outcome_json(summary)?;
    let tstats = x.telemetry;
    Ok(serde_json::json!({
        "drone_id": a.id,
        "flight_id": flight_id,
        "route": route,
        "clock": clock.name(),
        "outcome": outcome,
        "steps": summary.flight.steps,
        "mwmd_m": m.mwmd_m,
        "mctd_m": m.mctd_m,
        "xtd_m": m.xtd_m,
        "waypoints_passed": m.waypoints_passed,
        "failsafe_entries": summary.failsafe_entries,
        "failsafe_steps": summary.failsafe_steps,
        "commands_refused": summary.commands_refused,
        "frames_unheard": summary.frames_unheard,
        "link_lost_steps": summary.link_lost_steps,
        "camera_fault_steps": summary.camera_fault_steps,
        "autopilot": a.autopilot,
        "landed": x.landed,
        "setpoints": match motion { AnyMotion::Mavlink(m) => Some(m.setpoints()), _ => None },
        "telemetry_sent": tstats.map(|t| t.sent),
        "telemetry_dropped": tstats.map(|t| t.dropped),
        "telemetry_undelivered": tstats.map(|t| t.queued),
        "telemetry_resent": tstats.map(|t| t.resent),
        "telemetry_confirmed": tstats.map(|t| t.confirmed),
        "thumbnails_offered": x.thumbnails_offered,
        "thumbnails_sent": tstats.map(|t| t.thumbnails_sent),
        "log": x.log,
    }))
}

/// The route's end over MAVLink: however the flight ended (completed, judged off the route,
/// stopped, failed), an airframe in the air lands; one already down (a failsafe landing)
/// just confirms it. `None` for the simulator.
fn land(motion: &mut AnyMotion) -> Option<bool> {
    match motion {
        AnyMotion::Mavlink(m) => {
            let r = m.land();
            if let Err(e) = &r {
                tracing::error!(error = %e, "landing at the route's end failed");
            }
            Some(r.is_ok())
        }
        AnyMotion::Sim(_) => None,
    }
}
