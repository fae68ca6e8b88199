//! `skylane drone`'s flags and the command lines of a drone's two processes (`skylane
//! service inference` and `skylane service controller`), filled in from fleet.toml where a
//! flag is not given: the drone's half of the launching whose ground half is [`crate::local`].
//! Its supervision is [`crate::drone`].

use crate::supervisor::ProcessSpec;
use skylane_registry::fleet::{DroneEntry, FleetConfig, FleetError, Role};
use skylane_zenoh::ZenohArgs;
use std::ffi::OsString;
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// Errors assembling a drone's command lines.
#[derive(Debug, thiserror::Error)]
pub enum DroneArgsError {
    /// No `--route` and the drone is not in fleet.toml.
    #[error("no --route, and drone {id} is not in {fleet}")]
    NoRoute {
        /// The drone.
        id: String,
        /// The fleet file.
        fleet: PathBuf,
    },
    /// The route does not resolve.
    #[error("route {route}: {source}")]
    Route {
        /// The route asked for.
        route: String,
        /// Why.
        source: skylane_core::RouteError,
    },
    /// A flag was not given and fleet.toml does not say it.
    #[error("no {what} given and none in {fleet}")]
    NotInFleet {
        /// The flag.
        what: &'static str,
        /// The fleet file.
        fleet: PathBuf,
    },
    /// A flag was not given and fleet.toml does not load.
    #[error("no {what} given and no fleet config: {source}")]
    NoFleet {
        /// The flag.
        what: &'static str,
        /// Why fleet.toml did not load.
        source: Arc<FleetError>,
    },
    /// The flight log is to be uploaded but the drone has no link to the ground.
    #[error("--upload (or fleet.toml's upload_after_landing) needs the telemetry link to the ground; not with --no-telemetry")]
    UploadWithoutLink,
    /// The flight log's folder cannot be made.
    #[error("creating {}: {source}", dir.display())]
    LogDir {
        /// The folder.
        dir: PathBuf,
        /// Why.
        source: std::io::Error,
    },
}

/// Pacing of the simulation.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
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
#[derive(Debug, Clone, clap::Args)]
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
    /// After a flight that ends well, upload its flight log to the ground's telemetry
    /// service through the telemetry's Zenoh link, as `skylane flights upload` does
    /// (default: fleet.toml's `upload_after_landing` for this drone).
    #[arg(long)]
    pub upload: bool,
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

/// Where a following drone's model comes from, after flags and fleet.toml.
#[derive(Debug, Clone, PartialEq)]
pub struct Follow {
    /// The route the registry files its models under (the route's own name).
    pub route: String,
    /// The fleet's public key.
    pub public_key: PathBuf,
    /// The folder of its last good model.
    pub cache: PathBuf,
}

/// A drone's two processes, ready to start under [`crate::drone::fly`].
#[derive(Debug, Clone)]
pub struct DroneLaunch {
    /// `skylane service inference ...`.
    pub inference: ProcessSpec,
    /// `skylane service controller ...`.
    pub controller: ProcessSpec,
    /// The flight log the controller writes.
    pub log: PathBuf,
    /// Where the flight log goes after a flight that ends well (the telemetry's Zenoh
    /// link), when it is uploaded (`--upload`, fleet.toml's `upload_after_landing`).
    pub upload: Option<ZenohArgs>,
    /// One line saying where the model and the telemetry go (for the operator).
    pub summary: String,
}

/// The Zenoh flags of one of the drone's processes: the explicit ones (`endpoints` and the
/// shared `--zenoh-config` / `--certs`) when any is given, else the fleet's drone role.
fn zenoh_for(
    a: &DroneArgs,
    endpoints: &[String],
    fleet: Option<&FleetConfig>,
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

/// fleet.toml as `skylane drone` reads it: loaded if it can be; a flag it would fill in
/// and cannot is an error naming both.
struct FleetFile {
    path: PathBuf,
    config: Result<FleetConfig, Arc<FleetError>>,
}

impl FleetFile {
    fn ok(&self) -> Option<&FleetConfig> {
        self.config.as_ref().ok()
    }

    fn missing(&self, what: &'static str) -> DroneArgsError {
        match &self.config {
            Ok(_) => DroneArgsError::NotInFleet {
                what,
                fleet: self.path.clone(),
            },
            Err(e) => DroneArgsError::NoFleet {
                what,
                source: Arc::clone(e),
            },
        }
    }
}

/// The following drone's model source (`None` with `--model`).
fn follow(
    a: &DroneArgs,
    route: &str,
    fleet: &FleetFile,
    entry: Option<&DroneEntry>,
) -> Result<Option<Follow>, DroneArgsError> {
    if a.model.is_some() {
        return Ok(None);
    }
    let public_key = match (&a.public_key, fleet.ok()) {
        (Some(k), _) => k.clone(),
        (None, Some(f)) => f.keys.dir.join(skylane_registry::signing::PUBLIC_KEY_FILE),
        (None, None) => return Err(fleet.missing("--public-key")),
    };
    let cache = match (&a.cache, fleet.ok()) {
        (Some(c), _) => c.clone(),
        (None, Some(f)) => match entry {
            Some(e) => f.drone_cache_dir(e),
            None => f.telemetry.state_dir.join("..").join("drones").join(&a.id),
        },
        (None, None) => return Err(fleet.missing("--cache")),
    };
    Ok(Some(Follow {
        route: route.to_string(),
        public_key,
        cache,
    }))
}

/// The inference's command line: the fixed model, or the followed one through `zenoh`.
fn inference(
    a: &DroneArgs,
    exe: &Path,
    follow: Option<&Follow>,
    zenoh: Option<&ZenohArgs>,
) -> ProcessSpec {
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
    match (&a.model, follow) {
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
            inf.extend(zenoh.iter().flat_map(|z| z.to_args()));
        }
        (None, None) => {}
    }
    ProcessSpec::new("inference", exe).args(inf)
}

/// The controller's command line.
fn controller(
    a: &DroneArgs,
    exe: &Path,
    route_arg: &str,
    routes_dir: &Path,
    log: &Path,
    zenoh: Option<&ZenohArgs>,
    entry: Option<&DroneEntry>,
) -> ProcessSpec {
    let mut c = ProcessSpec::new("controller", exe)
        .args(["service", "controller"])
        .arg("--id")
        .arg(&a.id)
        .arg("--route")
        .arg(route_arg)
        .arg("--routes-dir")
        .arg(routes_dir)
        .arg("--log")
        .arg(log)
        .arg("--width")
        .arg(a.width.to_string())
        .arg("--height")
        .arg(a.height.to_string())
        .arg("--clock")
        .arg(match a.clock {
            Clock::LockStep => "lock-step",
            Clock::RealTime => "real-time",
        });
    match zenoh {
        Some(z) => c = c.args(z.to_args()),
        None if a.no_telemetry => c = c.arg("--no-telemetry"),
        None => {}
    }
    let num = |v: Option<u64>| v.map(|n| n.to_string());
    let from_entry = |flag: &Option<String>, of: fn(&DroneEntry) -> &Option<String>| {
        flag.clone().or_else(|| entry.and_then(|e| of(e).clone()))
    };
    let optional = [
        ("--command-timeout-ms", num(a.command_timeout_ms)),
        ("--startup-timeout-s", num(a.startup_timeout_s)),
        ("--max-steps", num(a.max_steps)),
        ("--start-seed", num(a.start_seed)),
        ("--image-every", num(a.image_every)),
        ("--autopilot", from_entry(&a.autopilot, |e| &e.autopilot)),
        ("--camera", from_entry(&a.camera, |e| &e.camera)),
        ("--origin", a.origin.clone()),
        ("--camera-settle-ms", num(a.camera_settle_ms)),
        ("--camera-stall-ms", num(a.camera_stall_ms)),
        ("--land-after-s", a.land_after_s.map(|n| n.to_string())),
    ];
    for (flag, v) in optional {
        if let Some(v) = v {
            c = c.arg(flag).arg(v);
        }
    }
    c
}

/// Where a process's Zenoh traffic goes, for the operator's line.
fn via(z: Option<&ZenohArgs>, id: &str) -> String {
    z.map_or("nowhere".to_string(), |z| {
        let mut s = z.connect.join(", ");
        if let Some(c) = &z.certs {
            s.push_str(&format!(
                " (mutual TLS, certificate {})",
                c.join(id).display()
            ));
        }
        s
    })
}

/// `skylane drone`'s two processes (both `exe`): the flags, else `fleet.toml` (`--fleet`,
/// else [`skylane_registry::fleet::default_fleet_file`]) for the route, the routes folder,
/// the key, the cache, the Zenoh endpoints and the airframe. Makes the flight log's folder.
pub fn launch(a: &DroneArgs, exe: &Path) -> Result<DroneLaunch, DroneArgsError> {
    let path = a
        .fleet
        .clone()
        .unwrap_or_else(skylane_registry::fleet::default_fleet_file);
    let fleet = FleetFile {
        config: FleetConfig::load(&path).map_err(Arc::new),
        path,
    };
    let entry = fleet
        .ok()
        .and_then(|f| f.drones.iter().find(|d| d.id == a.id).cloned());
    let route_arg = match (&a.route, &entry) {
        (Some(r), _) => r.clone(),
        (None, Some(e)) => e.route.clone(),
        (None, None) => {
            return Err(DroneArgsError::NoRoute {
                id: a.id.clone(),
                fleet: fleet.path.clone(),
            })
        }
    };
    let routes_dir = a
        .routes_dir
        .clone()
        .or_else(|| fleet.ok().map(|f| f.telemetry.routes_dir.clone()))
        .unwrap_or_else(skylane_core::default_routes_dir);
    // The route's own name is what the registry files models under.
    let route = skylane_core::Route::resolve(&route_arg, &routes_dir).map_err(|source| {
        DroneArgsError::Route {
            route: route_arg.clone(),
            source,
        }
    })?;
    let follow = follow(a, &route.name, &fleet, entry.as_ref())?;
    let inf_zenoh = match (&follow, zenoh_for(a, &a.registry, fleet.ok())) {
        (None, _) => None,
        (Some(_), Some(z)) => Some(z),
        (Some(_), None) => return Err(fleet.missing("--registry")),
    };
    let ctl_zenoh = if a.no_telemetry {
        None
    } else {
        zenoh_for(a, &a.connect, fleet.ok())
    };
    let upload = match (
        a.upload || entry.as_ref().is_some_and(|e| e.upload_after_landing),
        &ctl_zenoh,
    ) {
        (false, _) => None,
        (true, Some(z)) => Some(z.clone()),
        (true, None) => return Err(DroneArgsError::UploadWithoutLink),
    };
    let log = a.log.clone().unwrap_or_else(|| {
        let at = skylane_registry::now_unix_s();
        PathBuf::from("flights").join(format!("{}-{at}.mcap", a.id))
    });
    if let Some(dir) = log.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(|source| DroneArgsError::LogDir {
            dir: dir.to_path_buf(),
            source,
        })?;
    }
    let summary = match &follow {
        Some(f) => format!(
            "drone {}: route {}, model followed from the registry through {} (cache {}); telemetry through {}",
            a.id,
            route.name,
            via(inf_zenoh.as_ref(), &a.id),
            f.cache.display(),
            via(ctl_zenoh.as_ref(), &a.id)
        ),
        None => format!(
            "drone {}: route {}, fixed model; telemetry through {}",
            a.id,
            route.name,
            via(ctl_zenoh.as_ref(), &a.id)
        ),
    };
    Ok(DroneLaunch {
        inference: inference(a, exe, follow.as_ref(), inf_zenoh.as_ref()),
        controller: controller(
            a,
            exe,
            &route_arg,
            &routes_dir,
            &log,
            ctl_zenoh.as_ref(),
            entry.as_ref(),
        ),
        log,
        upload,
        summary,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    #[derive(Parser)]
    struct Cli {
        #[command(flatten)]
        drone: DroneArgs,
    }

    fn args(flags: &[&str]) -> DroneArgs {
        Cli::parse_from(std::iter::once("drone").chain(flags.iter().copied())).drone
    }

    fn strings(s: &ProcessSpec) -> Vec<String> {
        s.args
            .iter()
            .map(|a| a.to_string_lossy().into_owned())
            .collect()
    }

    fn has(a: &[String], k: &str, v: &str) -> bool {
        a.windows(2).any(|w| w[0] == k && w[1].ends_with(v))
    }

    #[test]
    fn a_fleet_drone_follows_its_route_through_the_router_with_its_certificate() {
        let tmp = tempfile::tempdir().expect("tmp");
        let fleet = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../fleet-config/fleet.toml");
        let log = tmp.path().join("logs/d.mcap");
        let f = FleetConfig::load(&fleet).expect("fleet.toml");
        let d = &f.drones[0];
        let a = args(&[
            "--fleet",
            fleet.to_str().expect("utf-8"),
            "--id",
            &d.id,
            "--log",
            log.to_str().expect("utf-8"),
            "--max-steps",
            "7",
            "--clock",
            "real-time",
        ]);
        let exe = PathBuf::from("/opt/skylane");
        let l = launch(&a, &exe).expect("launch");
        assert!(
            log.parent().expect("folder").is_dir(),
            "the log's folder is made"
        );
        let inf = strings(&l.inference);
        assert_eq!(&inf[..4], ["service", "inference", "--id", d.id.as_str()]);
        assert!(has(&inf, "--route", &d.route), "{inf:?}");
        assert!(has(
            &inf,
            "--public-key",
            skylane_registry::signing::PUBLIC_KEY_FILE
        ));
        assert!(has(&inf, "--cache", &d.id), "{inf:?}");
        assert!(has(&inf, "--connect", &f.zenoh.router), "{inf:?}");
        assert!(has(&inf, "--identity", &d.id), "{inf:?}");
        let ctl = strings(&l.controller);
        assert_eq!(&ctl[..2], ["service", "controller"]);
        assert!(has(&ctl, "--route", &d.route) && has(&ctl, "--log", "d.mcap"));
        assert!(has(&ctl, "--clock", "real-time") && has(&ctl, "--max-steps", "7"));
        assert!(has(&ctl, "--identity", &d.id), "{ctl:?}");
        assert!(!ctl
            .iter()
            .any(|x| x == "--autopilot" || x == "--no-telemetry"));
        assert!(l.inference.program == exe && l.controller.program == exe);
        assert!(
            l.summary.contains("model followed from the registry"),
            "{}",
            l.summary
        );
        assert!(l.upload.is_none(), "no upload unless asked");
        // fleet.toml's switch, or the flag: the log goes up the telemetry's link.
        let mut on = f.clone();
        on.drones[0].upload_after_landing = true;
        let on_file = tmp.path().join("fleet.toml");
        std::fs::write(&on_file, on.to_toml_string().expect("toml")).expect("write");
        let mut flags = vec!["--fleet", on_file.to_str().expect("utf-8"), "--id", &d.id];
        flags.extend(["--log", log.to_str().expect("utf-8")]);
        let up = launch(&args(&flags), &exe).expect("launch").upload;
        let up = up.expect("fleet.toml's upload_after_landing");
        assert_eq!(up.identity.as_deref(), Some(d.id.as_str()), "{up:?}");
        let mut flags = vec!["--fleet", fleet.to_str().expect("utf-8"), "--id", &d.id];
        flags.extend(["--log", log.to_str().expect("utf-8"), "--upload"]);
        assert!(launch(&args(&flags), &exe)
            .expect("launch")
            .upload
            .is_some());
    }

    #[test]
    fn a_fixed_model_needs_no_fleet_and_flags_win() {
        let tmp = tempfile::tempdir().expect("tmp");
        let missing = tmp.path().join("no-fleet.toml");
        let routes = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../fleet-config/routes");
        let log = tmp.path().join("d.mcap");
        let base = [
            "--fleet",
            missing.to_str().expect("utf-8"),
            "--routes-dir",
            routes.to_str().expect("utf-8"),
            "--route",
            "blocks-1",
            "--log",
            log.to_str().expect("utf-8"),
        ];
        let mut flags = base.to_vec();
        flags.extend([
            "--model",
            "/m",
            "--no-telemetry",
            "--autopilot",
            "tcp:1.2.3.4:5",
        ]);
        let l = launch(&args(&flags), Path::new("/opt/skylane")).expect("launch");
        let inf = strings(&l.inference);
        assert!(has(&inf, "--model", "/m") && !inf.iter().any(|x| x == "--public-key"));
        let ctl = strings(&l.controller);
        assert!(ctl.iter().any(|x| x == "--no-telemetry"), "{ctl:?}");
        assert!(has(&ctl, "--autopilot", "tcp:1.2.3.4:5"));
        assert!(l.summary.contains("fixed model; telemetry through nowhere"));
        // Following a model without fleet.toml needs the key: the error names both.
        let e = launch(&args(&base), Path::new("/opt/skylane")).expect_err("no key");
        assert!(
            matches!(
                e,
                DroneArgsError::NoFleet {
                    what: "--public-key",
                    ..
                }
            ),
            "{e}"
        );
        // An upload needs the link to the ground.
        let mut no_link = flags.clone();
        no_link.push("--upload");
        let e = launch(&args(&no_link), Path::new("/opt/skylane")).expect_err("no link");
        assert!(matches!(e, DroneArgsError::UploadWithoutLink), "{e}");
        // No route and a drone fleet.toml does not know.
        let e = launch(&args(&base[..2]), Path::new("/opt/skylane")).expect_err("no route");
        assert!(matches!(e, DroneArgsError::NoRoute { .. }), "{e}");
    }
}
