//! `skylane drone`: one simulated drone as two processes (inference + controller) under
//! the supervisor of `skylane-fleet` (an inference that dies is restarted while the
//! controller holds its failsafe). `skylane bench drone` is in `skylane-bench`.

use anyhow::{bail, Context, Result};
use clap::{Args, ValueEnum};
use skylane_fleet::drone::DroneEnd;
use skylane_fleet::ProcessSpec;
use skylane_registry::fleet::Role;
use skylane_zenoh::ZenohArgs;
use std::ffi::OsString;
use std::path::PathBuf;

/// Pacing of the simulation.
#[derive(Debug, Clone, Copy, ValueEnum)]
pub enum Clock {
    /// Wait for the command answering each frame (deterministic).
    LockStep,
    /// One step per time step of wall time.
    RealTime,
}

/// `skylane drone`.
///
/// With `--model` the drone flies that model. Without it the drone's inference follows its
/// route's model in the ground registry: signature checked against the fleet's public key,
/// sha256, route and backbone; the last good model is kept in the cache folder (a drone
/// starts with the registry down); new versions are swapped in between two frames. Where
/// the registry, the key, the cache, the telemetry endpoint and the route come from:
/// the flags, else `fleet.toml` (`--fleet`, `$SKYLANE_FLEET_CONFIG`, or the repository's):
/// by default both processes reach the fleet's router over mutual TLS with the drone's
/// certificate (`skylane certs init`).
///
/// Both processes are this executable (`skylane service inference|controller`); when the
/// inference dies it is restarted with backoff while the controller holds its failsafe.
#[derive(Debug, Args)]
pub struct DroneArgs {
    /// Route name under the routes folder, or a path to a route `.toml` (default: the
    /// drone's route in fleet.toml).
    #[arg(long)]
    pub route: Option<String>,
    /// Model artifact directory (default: follow the route's model in the registry).
    #[arg(long)]
    pub model: Option<PathBuf>,
    /// Drone id.
    #[arg(long, default_value = "drone-1")]
    pub id: String,
    /// fleet.toml (default: $SKYLANE_FLEET_CONFIG or fleet-config/fleet.toml).
    #[arg(long)]
    pub fleet: Option<PathBuf>,
    /// Zenoh endpoint the inference follows the model through (repeatable; default:
    /// fleet.toml's router).
    #[arg(long)]
    pub registry: Vec<String>,
    /// The fleet's public key (fleet.pub or its folder; default: fleet.toml's keys.dir).
    #[arg(long)]
    pub public_key: Option<PathBuf>,
    /// Folder of the drone's last good model (default: fleet.toml's for this drone).
    #[arg(long)]
    pub cache: Option<PathBuf>,
    /// Manifest re-query interval of the model follower, milliseconds.
    #[arg(long)]
    pub requery_ms: Option<u64>,
    /// The routes folder (default: $SKYLANE_ROUTES_DIR, else fleet.toml's, else the
    /// repository's).
    #[arg(long, env = "SKYLANE_ROUTES_DIR")]
    pub routes_dir: Option<PathBuf>,
    /// Pacing.
    #[arg(long, value_enum, default_value = "lock-step")]
    pub clock: Clock,
    /// MCAP flight log (default: flights/<id>-<unix seconds>.mcap).
    #[arg(long)]
    pub log: Option<PathBuf>,
    /// Zenoh endpoint the controller sends telemetry to (repeatable; default: fleet.toml's
    /// router).
    #[arg(long)]
    pub connect: Vec<String>,
    /// Zenoh config of both processes (default: fleet.toml's drone config, unless
    /// --registry / --connect are given).
    #[arg(long, value_name = "FILE")]
    pub zenoh_config: Option<PathBuf>,
    /// Certificate folder: both processes present the drone's certificate from it
    /// (default: fleet.toml's, unless --registry / --connect are given).
    #[arg(long, value_name = "DIR")]
    pub certs: Option<PathBuf>,
    /// Do not publish telemetry.
    #[arg(long)]
    pub no_telemetry: bool,
    /// Failsafe timeout, milliseconds.
    #[arg(long)]
    pub command_timeout_ms: Option<u64>,
    /// Wait before take-off for the inference to answer a probe frame (its model fetched,
    /// verified and loaded), seconds; none by then: the drone does not take off.
    #[arg(long, visible_alias = "ready-timeout-s")]
    pub startup_timeout_s: Option<u64>,
    /// Stop after this many steps.
    #[arg(long)]
    pub max_steps: Option<u64>,
    /// Random start drawn with this seed (default: nominal start).
    #[arg(long)]
    pub start_seed: Option<u64>,
    /// Camera width, pixels (the model's backbone input is cheapest: no resize).
    #[arg(long, default_value_t = skylane_core::params::IMAGE_WIDTH)]
    pub width: u32,
    /// Camera height, pixels.
    #[arg(long, default_value_t = skylane_core::params::IMAGE_HEIGHT)]
    pub height: u32,
    /// Log one camera frame in this many to the flight log (0: none).
    #[arg(long)]
    pub image_every: Option<u64>,
    /// The drone's backbone: fp32, int8, an id or a sha256 (default: the model store's
    /// default, fp32). Its inference refuses models trained on another.
    #[arg(long)]
    pub backbone: Option<String>,
    /// Fly an autopilot over MAVLink: `mavlink:udpin:0.0.0.0:14550`, `tcp:HOST:PORT`,
    /// `serial:/dev/ttyACM0:921600` (default: fleet.toml's `autopilot` for this drone, else
    /// the built-in simulator).
    #[arg(long, value_name = "ENDPOINT")]
    pub autopilot: Option<String>,
    /// The camera: a GStreamer pipeline ending in an appsink (default: fleet.toml's
    /// `camera` for this drone, else the simulator's).
    #[arg(long, value_name = "PIPELINE")]
    pub camera: Option<String>,
    /// Pose from GLOBAL_POSITION_INT converted from this origin of the route frame
    /// (LAT,LON,ALT) instead of LOCAL_POSITION_NED.
    #[arg(long, value_name = "LAT,LON,ALT")]
    pub origin: Option<String>,
    /// A camera frame counts only if it arrived this long after the capture began,
    /// milliseconds (lock-step over a live stream).
    #[arg(long)]
    pub camera_settle_ms: Option<u64>,
    /// No new camera frame for this long: the camera has stalled, milliseconds.
    #[arg(long)]
    pub camera_stall_ms: Option<u64>,
    /// A failsafe longer than this lands the drone, seconds.
    #[arg(long)]
    pub land_after_s: Option<f64>,
}

/// Where a following drone's pieces come from, after flags and fleet.toml.
#[derive(Debug, Clone, PartialEq)]
struct Follow {
    route: String,
    public_key: PathBuf,
    cache: PathBuf,
}

/// The Zenoh flags of one of the drone's processes: the explicit ones (`endpoints` and the
/// shared `--zenoh-config` / `--certs`) when any is given, else the fleet's drone role.
fn zenoh_for(
    a: &DroneArgs,
    endpoints: &[String],
    fleet: Option<&skylane_registry::fleet::FleetConfig>,
) -> Option<ZenohArgs> {
    let explicit = !a.registry.is_empty()
        || !a.connect.is_empty()
        || a.zenoh_config.is_some()
        || a.certs.is_some();
    if explicit {
        return Some(ZenohArgs {
            zenoh_config: a.zenoh_config.clone(),
            connect: endpoints.to_vec(),
            certs: a.certs.clone(),
            ..Default::default()
        });
    }
    fleet.map(|f| f.zenoh_args(Role::Drone, &a.id))
}

/// Runs `skylane drone`.
pub fn run(a: DroneArgs) -> Result<()> {
    let exe = skylane_fleet::local::exe()?;
    let fleet_path = a
        .fleet
        .clone()
        .unwrap_or_else(skylane_registry::fleet::default_fleet_file);
    let fleet = skylane_registry::fleet::FleetConfig::load(&fleet_path);
    let entry = fleet
        .as_ref()
        .ok()
        .and_then(|f| f.drones.iter().find(|d| d.id == a.id).cloned());
    let route_arg = match (&a.route, &entry) {
        (Some(r), _) => r.clone(),
        (None, Some(e)) => e.route.clone(),
        (None, None) => bail!(
            "no --route, and drone {} is not in {}",
            a.id,
            fleet_path.display()
        ),
    };
    let routes_dir = a
        .routes_dir
        .clone()
        .or_else(|| fleet.as_ref().ok().map(|f| f.telemetry.routes_dir.clone()))
        .unwrap_or_else(skylane_core::default_routes_dir);
    // The route's own name is what the registry files models under.
    let route = skylane_core::Route::resolve(&route_arg, &routes_dir)
        .with_context(|| format!("route {route_arg}"))?;
    let fleet_err = |what: &str| match &fleet {
        Ok(_) => anyhow::anyhow!("no {what} given and none in {}", fleet_path.display()),
        Err(e) => anyhow::anyhow!("no {what} given and no fleet config: {e}"),
    };
    let follow = match &a.model {
        Some(_) => None,
        None => Some(Follow {
            route: route.name.clone(),
            public_key: match (&a.public_key, &fleet) {
                (Some(k), _) => k.clone(),
                (None, Ok(f)) => f.keys.dir.join(skylane_registry::signing::PUBLIC_KEY_FILE),
                (None, Err(_)) => return Err(fleet_err("--public-key")),
            },
            cache: match (&a.cache, &fleet) {
                (Some(c), _) => c.clone(),
                (None, Ok(f)) => match &entry {
                    Some(e) => f.drone_cache_dir(e),
                    None => f.telemetry.state_dir.join("..").join("drones").join(&a.id),
                },
                (None, Err(_)) => return Err(fleet_err("--cache")),
            },
        }),
    };
    let fleet_ok = fleet.as_ref().ok();
    let inf_zenoh = match (&follow, zenoh_for(&a, &a.registry, fleet_ok)) {
        (None, _) => None,
        (Some(_), Some(z)) => Some(z),
        (Some(_), None) => return Err(fleet_err("--registry")),
    };
    let ctl_zenoh = if a.no_telemetry {
        None
    } else {
        zenoh_for(&a, &a.connect, fleet_ok)
    };
    let log = a.log.clone().unwrap_or_else(|| {
        let at = skylane_registry::now_unix_s();
        PathBuf::from("flights").join(format!("{}-{at}.mcap", a.id))
    });
    if let Some(dir) = log.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    let mut inf: Vec<OsString> = vec![
        "service".into(),
        "inference".into(),
        "--id".into(),
        a.id.clone().into(),
        "--frame-width".into(),
        a.width.to_string().into(),
        "--frame-height".into(),
        a.height.to_string().into(),
    ];
    if let Some(b) = &a.backbone {
        inf.push("--backbone".into());
        inf.push(b.into());
    }
    match (&a.model, &follow) {
        (Some(m), _) => {
            inf.push("--model".into());
            inf.push(m.into());
        }
        (None, Some(f)) => {
            for (k, v) in [
                ("--route", OsString::from(&f.route)),
                ("--public-key", f.public_key.clone().into()),
                ("--cache", f.cache.clone().into()),
            ] {
                inf.push(k.into());
                inf.push(v);
            }
            if let Some(ms) = a.requery_ms {
                inf.push("--requery-ms".into());
                inf.push(ms.to_string().into());
            }
            inf.extend(inf_zenoh.iter().flat_map(ZenohArgs::to_args));
        }
        (None, None) => bail!("no model and nothing to follow"),
    }
    let mut ctl_cmd = ProcessSpec::new("controller", &exe).args(["service", "controller"]);
    ctl_cmd = ctl_cmd
        .arg("--id")
        .arg(&a.id)
        .arg("--route")
        .arg(&route_arg)
        .arg("--routes-dir")
        .arg(&routes_dir)
        .arg("--log")
        .arg(&log)
        .arg("--width")
        .arg(a.width.to_string())
        .arg("--height")
        .arg(a.height.to_string())
        .arg("--clock")
        .arg(match a.clock {
            Clock::LockStep => "lock-step",
            Clock::RealTime => "real-time",
        });
    match &ctl_zenoh {
        Some(z) => ctl_cmd = ctl_cmd.args(z.to_args()),
        None if a.no_telemetry => ctl_cmd = ctl_cmd.arg("--no-telemetry"),
        None => {}
    }
    let opt = |flag: &str, v: Option<String>| -> Vec<String> {
        v.map(|v| vec![flag.to_string(), v]).unwrap_or_default()
    };
    ctl_cmd = ctl_cmd
        .args(opt(
            "--command-timeout-ms",
            a.command_timeout_ms.map(|t| t.to_string()),
        ))
        .args(opt(
            "--startup-timeout-s",
            a.startup_timeout_s.map(|t| t.to_string()),
        ))
        .args(opt("--max-steps", a.max_steps.map(|n| n.to_string())))
        .args(opt("--start-seed", a.start_seed.map(|s| s.to_string())))
        .args(opt("--image-every", a.image_every.map(|n| n.to_string())))
        .args(opt(
            "--autopilot",
            a.autopilot
                .clone()
                .or_else(|| entry.as_ref().and_then(|e| e.autopilot.clone())),
        ))
        .args(opt(
            "--camera",
            a.camera
                .clone()
                .or_else(|| entry.as_ref().and_then(|e| e.camera.clone())),
        ))
        .args(opt("--origin", a.origin.clone()))
        .args(opt(
            "--camera-settle-ms",
            a.camera_settle_ms.map(|n| n.to_string()),
        ))
        .args(opt(
            "--camera-stall-ms",
            a.camera_stall_ms.map(|n| n.to_string()),
        ))
        .args(opt("--land-after-s", a.land_after_s.map(|n| n.to_string())));
    let via = |z: &Option<ZenohArgs>| {
        z.as_ref().map_or("nowhere".to_string(), |z| {
            let mut s = z.connect.join(", ");
            if let Some(c) = &z.certs {
                s.push_str(&format!(
                    " (mutual TLS, certificate {})",
                    c.join(&a.id).display()
                ));
            }
            s
        })
    };
    match &follow {
        Some(f) => eprintln!(
            "drone {}: route {}, model followed from the registry through {} (cache {}); telemetry through {}",
            a.id,
            route.name,
            via(&inf_zenoh),
            f.cache.display(),
            via(&ctl_zenoh)
        ),
        None => eprintln!(
            "drone {}: route {}, fixed model; telemetry through {}",
            a.id,
            route.name,
            via(&ctl_zenoh)
        ),
    }
    let inf_cmd = ProcessSpec::new("inference", &exe).args(inf);
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .context("tokio runtime")?;
    let run = rt.block_on(skylane_fleet::drone::fly(inf_cmd, ctl_cmd, |i, c| {
        eprintln!(
            "drone: inference pid {}, controller pid {}, log {}",
            i.map_or("-".into(), |p| p.to_string()),
            c.map_or("-".into(), |p| p.to_string()),
            log.display()
        )
    }))?;
    let restarts = if run.inference_restarts > 0 {
        format!(" (inference restarted {} time(s))", run.inference_restarts)
    } else {
        String::new()
    };
    match run.end {
        DroneEnd::Flown(st) if st.success() => {
            eprintln!("drone: flight done{restarts}, log {}", log.display());
            Ok(())
        }
        DroneEnd::Flown(st) => bail!("controller failed ({st}){restarts}"),
        DroneEnd::Interrupted { signal } => {
            eprintln!("drone: {signal}: both processes stopped{restarts}");
            Ok(())
        }
        DroneEnd::InferenceFailing { status } => bail!(
            "the inference cannot start: it exited ({status}) {} times in a row as it started (its error is above){restarts}; both processes stopped",
            skylane_fleet::defaults::INFERENCE_CRASH_LOOP
        ),
    }
}
