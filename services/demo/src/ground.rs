//! The demo's ground: its fleet.toml, the certificates and the router's access control,
//! the router, registry and telemetry processes, the operator's session, and the one way
//! the demo starts a drone.

use crate::prepare::Folders;
use crate::{LOCK_STEP_COMMAND_TIMEOUT_MS, QUERY_WAIT, ROUTE_NAME};
use anyhow::{Context, Result};
use skylane_fleet::local::{self, Logs};
use skylane_fleet::{Output, ProcId, Supervisor};
use skylane_registry::fleet::{
    DroneEntry, FleetConfig, IdentitiesSection, KeysSection, RegistrySection, TelemetrySection,
    ZenohSection,
};
use skylane_telemetry::report::FleetReport;
use skylane_zenoh::acl::RouterPlacement;
use skylane_zenoh::defaults::OPERATOR_ID;
use skylane_zenoh::wait_for_peers;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

/// The Zenoh configs per role the demo writes into its work folder (those of the
/// repository's fleet-config/zenoh/, built in).
const ROLE_CONFIGS: [(&str, &str); 4] = [
    (
        "registry.json5",
        include_str!("../../../fleet-config/zenoh/registry.json5"),
    ),
    (
        "telemetry.json5",
        include_str!("../../../fleet-config/zenoh/telemetry.json5"),
    ),
    (
        "drone.json5",
        include_str!("../../../fleet-config/zenoh/drone.json5"),
    ),
    (
        "operator.json5",
        include_str!("../../../fleet-config/zenoh/operator.json5"),
    ),
];

/// How long the demo waits for the dashboard to listen.
const DASHBOARD_WAIT: Duration = Duration::from_secs(15);
/// How long the operator's session waits for the router.
const ROUTER_WAIT: Duration = Duration::from_secs(10);

/// `want` if it can be listened on now, else a free port on the same host.
pub(crate) fn listen_addr(want: &str) -> Result<SocketAddr> {
    let a: SocketAddr = want
        .parse()
        .with_context(|| format!("{want:?}: expected HOST:PORT"))?;
    if std::net::TcpListener::bind(a).is_ok() {
        return Ok(a);
    }
    let l = std::net::TcpListener::bind((a.ip(), 0))
        .with_context(|| format!("finding a free port on {}", a.ip()))?;
    Ok(l.local_addr()?)
}

/// Waits up to `limit` until something listens on `a`.
fn wait_listening(a: SocketAddr, limit: Duration) -> bool {
    let t = Instant::now();
    while t.elapsed() < limit {
        if std::net::TcpStream::connect_timeout(&a, Duration::from_millis(200)).is_ok() {
            return true;
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    false
}

fn free_port() -> Result<u16> {
    let l = std::net::TcpListener::bind("127.0.0.1:0").context("finding a free port")?;
    Ok(l.local_addr()?.port())
}

/// Writes the demo's fleet.toml (keys, a router on a free loopback port, certificates,
/// the role configs, store and state in the work folder) and the role configs.
pub(crate) fn write_fleet(
    dirs: &Folders,
    drones: usize,
    live: (SocketAddr, SocketAddr),
) -> Result<(PathBuf, FleetConfig)> {
    let work = &dirs.work;
    let zdir = work.join("zenoh");
    std::fs::create_dir_all(&zdir).with_context(|| format!("creating {}", zdir.display()))?;
    for (name, text) in ROLE_CONFIGS {
        std::fs::write(zdir.join(name), text)
            .with_context(|| format!("writing {}", zdir.join(name).display()))?;
    }
    let fleet = FleetConfig {
        keys: KeysSection {
            dir: dirs.keys.clone(),
        },
        zenoh: ZenohSection {
            router: format!("tls/127.0.0.1:{}", free_port()?),
            certs: dirs.certs.clone(),
            router_config: zdir.join("router.json5"),
            registry_config: Some(zdir.join("registry.json5")),
            telemetry_config: Some(zdir.join("telemetry.json5")),
            drone_config: Some(zdir.join("drone.json5")),
            operator_config: Some(zdir.join("operator.json5")),
        },
        registry: RegistrySection {
            store: work.join("registry"),
            chunk_size: skylane_registry::defaults::CHUNK_SIZE,
        },
        telemetry: TelemetrySection {
            state_dir: work.join("telemetry"),
            routes_dir: dirs.routes.clone(),
            http: Some(live.0.to_string()),
            http_token_file: None,
            http_tls: None,
            foxglove: Some(live.1.to_string()),
            foxglove_token_file: None,
            db: None,
            shards: Vec::new(),
        },
        identities: IdentitiesSection::default(),
        drones: (1..=drones)
            .map(|i| DroneEntry {
                id: format!("drone-{i}"),
                route: ROUTE_NAME.into(),
                cache_dir: Some(work.join("drones").join(format!("drone-{i}"))),
                autopilot: None,
                camera: None,
                upload_after_landing: false,
            })
            .collect(),
    };
    let text = format!("# Written by `skylane demo`.\n{}", fleet.to_toml_string()?);
    let path = work.join("fleet.toml");
    std::fs::write(&path, text).with_context(|| format!("writing {}", path.display()))?;
    let f = FleetConfig::load(&path)?;
    Ok((path, f))
}

/// Asks the telemetry service for its report (`None` when it does not answer).
pub(crate) fn query(rt: &tokio::runtime::Runtime, session: &zenoh::Session) -> Option<FleetReport> {
    rt.block_on(skylane_telemetry::service::query_report(
        session, QUERY_WAIT,
    ))
    .ok()
    .flatten()
}

/// The demo's running ground: its supervisor, the process logs folder and the operator's
/// session through the router.
pub struct Ground {
    /// Every process the demo started.
    pub sup: Supervisor,
    /// The process logs folder.
    pub logs: PathBuf,
    /// This executable (every process runs it).
    pub exe: PathBuf,
    /// The operator's runtime.
    pub rt: tokio::runtime::Runtime,
    /// The operator's session.
    pub session: zenoh::Session,
}

impl Ground {
    /// Issues the certificates, writes the router's access control, starts the router, the
    /// registry and the telemetry service, prints where the live view is, and opens the
    /// operator's session.
    pub fn start(
        fleet: &FleetConfig,
        certs: &Path,
        work: &Path,
        live: (SocketAddr, SocketAddr),
        progress: &dyn crate::Progress,
    ) -> Result<Ground> {
        issue_certs(fleet, certs, progress)?;
        let exe = local::exe()?;
        let logs = work.join("logs");
        std::fs::create_dir_all(&logs)?;
        let mut sup = Supervisor::new();
        for spec in local::ground(fleet, &exe, &Logs::Folder(logs.clone())) {
            sup.start(spec)?;
        }
        // Where to watch, before the drones take off.
        if wait_listening(live.0, DASHBOARD_WAIT) {
            progress.note(&format!(
                "  dashboard:     http://{}/  (open it in a browser)",
                live.0
            ));
            progress.note(&format!(
                "  Foxglove feed: ws://{}  (Foxglove: Open connection → Foxglove WebSocket)",
                live.1
            ));
        } else {
            progress.note(&format!(
                "  the dashboard did not come up on {}: see {}",
                live.0,
                logs.join("telemetry.log").display()
            ));
        }
        let (rt, session) = operator_session(fleet)?;
        Ok(Ground {
            sup,
            logs,
            exe,
            rt,
            session,
        })
    }

    /// Starts drone `index` (0-based) of `fleet`, its flight log `flight_log`: lock-step,
    /// each frame waiting for its answer however busy the CPU is (several VGG-16 runs share
    /// it; the failsafe is for answers that do not come at all); the first drone starts on
    /// the route, the others from random displacements of their own.
    pub fn start_drone(
        &mut self,
        fleet_file: &Path,
        fleet: &FleetConfig,
        index: usize,
        size: (u32, u32),
        flight_log: &Path,
    ) -> Result<ProcId> {
        let d = fleet
            .drones
            .get(index)
            .with_context(|| format!("the fleet has no drone {}", index + 1))?;
        let mut spec = local::drone(fleet_file, &d.id, &d.route, size, flight_log, &self.exe)
            .args([
                "--command-timeout-ms",
                &LOCK_STEP_COMMAND_TIMEOUT_MS.to_string(),
            ])
            .stdout(Output::Null)
            .stderr(Output::Append(self.logs.join(format!("{}.log", d.id))));
        if index > 0 {
            spec = spec.args(["--start-seed", &index.to_string()]);
        }
        self.sup.start(spec).context("starting a drone")
    }

    /// Closes the operator's session and stops every process.
    pub fn stop(mut self) {
        let _ = self.rt.block_on(async { self.session.close().await });
        self.sup
            .stop_all_blocking(nix::sys::signal::Signal::SIGTERM, Duration::from_secs(5));
    }
}

/// The certificates and the router's access control of the demo's fleet.
fn issue_certs(fleet: &FleetConfig, certs: &Path, progress: &dyn crate::Progress) -> Result<()> {
    let issued = skylane_fleet::certs::init_certs(fleet, certs, &[], &[])?;
    skylane_fleet::certs::write_router_config(
        fleet,
        &RouterPlacement {
            listen: vec![local::router_listen(fleet)],
            certs_dir: certs.display().to_string(),
        },
        &fleet.zenoh.router_config,
    )?;
    progress.note(&format!(
        "  certificates in {} (CA {}, {} identities); router config with access control {}",
        certs.display(),
        issued.ca.display(),
        issued.issued.len(),
        fleet.zenoh.router_config.display()
    ));
    skylane_fleet::certs::check_certs(fleet)?;
    Ok(())
}

/// A Tokio runtime and the demo's operator session, through the router.
fn operator_session(fleet: &FleetConfig) -> Result<(tokio::runtime::Runtime, zenoh::Session)> {
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(1)
        .enable_all()
        .build()
        .context("tokio runtime")?;
    // The demo asks for the report as an operator, through the router.
    let operator = fleet.operator_args().settings(OPERATOR_ID);
    let session = rt.block_on(async {
        let cfg = operator.build()?;
        let s = zenoh::open(cfg)
            .await
            .map_err(|e| anyhow::anyhow!("zenoh: {e}"))?;
        wait_for_peers(&s, 1, ROUTER_WAIT).await;
        anyhow::Ok(s)
    })?;
    Ok((rt, session))
}
