//! `skylane demo`: the whole system on built-in defaults, in a few minutes on a laptop's CPU.
//!
//! 1. makes the fleet's keys — an offline root key and a signing key it lists (in the
//!    work folder, never inside a repository);
//! 2. collects a small dataset on a short route of the Blocks world (the first corner of
//!    blocks-1: 20 m north, then 12 m east) — the optimal path and a few envelope paths;
//! 3. trains an FCNN head on frozen VGG-16 features (`skylane_models::pipeline`);
//! 4. publishes it to a registry store, signed;
//! 5. issues the fleet's certificates (a CA, one per identity) and generates the router's
//!    access control from the demo's fleet.toml, starts the router, the registry and
//!    telemetry services and three simulated drones as real processes, every link over
//!    mutual TLS through the router (each drone's inference follows the route's model in
//!    the registry and verifies it; its controller flies the simulator and reports
//!    telemetry);
//! 6. prints the fleet report and where the JSON, Markdown and route plot are, and the
//!    router's endpoint and the certificate folder; with `--keep-running S` the fleet stays
//!    up S seconds more, for an outside client to try.
//!
//! Before the drones take off it prints the operator's dashboard (`http://`) and the
//! Foxglove feed (`ws://`); both stay up to the end of the flights, and with
//! `--keep-running S` for S seconds after the report.
//!
//! Everything is written under the work folder (default: a fresh folder in the system's
//! temporary directory); backbone features are cached in the model store as usual. Every
//! process is this executable (`skylane router`, `skylane service …`, `skylane drone`):
//! nothing else is built.

use anyhow::{bail, Context, Result};
use clap::Args;
use indicatif::{MultiProgress, ProgressBar, ProgressStyle};
use nix::sys::signal::Signal;
use skylane_core::wire::HeadKind;
use skylane_core::Route;
use skylane_fleet::local::{self, Logs};
use skylane_fleet::{Event, Output, ProcId, Supervisor};
use skylane_models::{pipeline, BackboneConfig, Store as ModelStore};
use skylane_registry::fleet::FleetConfig;
use skylane_telemetry::report::FleetReport;
use skylane_zenoh::acl::RouterPlacement;
use skylane_zenoh::defaults::OPERATOR_ID;
use skylane_zenoh::wait_for_peers;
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

/// The demo's route name.
pub const ROUTE_NAME: &str = "demo";
/// The demo's route: the first corner of blocks-1 (Blocks world, seed 1).
pub const ROUTE_TOML: &str =
    "# skylane demo: the first corner of blocks-1 (20 m north, then 12 m east).
name = \"demo\"
world = { kind = \"blocks\", seed = 1 }
altitude_m = 5.0
speed_mps = 1.0
waypoints = [
    [-18.49, -42.72],
    [-18.49, -22.72],
    [-6.49, -22.72],
]
";
/// How long the demo waits for the flights before stopping them.
const FLIGHT_LIMIT: Duration = Duration::from_secs(480);
/// The drones' failsafe timeout, milliseconds: generous, the clock is lock-step.
const LOCK_STEP_COMMAND_TIMEOUT_MS: u64 = 10_000;
/// How long a query to a ground service waits.
const QUERY_WAIT: Duration = Duration::from_secs(3);

/// `skylane demo`.
#[derive(Debug, Args)]
pub struct DemoArgs {
    /// Work folder (default: a new `skylane-demo-<time>` folder in the temporary directory).
    /// Keys are made elsewhere (a temporary folder) when it is inside a git repository.
    #[arg(long)]
    pub work: Option<PathBuf>,
    /// Simulated drones to fly (default 3; 4 with --rollout).
    #[arg(long)]
    pub drones: Option<usize>,
    /// Fly a canary rollout instead of one flight per drone: model A stable on every
    /// drone, a poor model B as a canary on one drone (rolled back on its first failed
    /// flight), a good model C as a canary on half the drones (promoted after the gate's
    /// completed flights); prints each decision and writes rollout.json.
    #[arg(long)]
    pub rollout: bool,
    /// Envelope paths collected besides the optimal one (the paper: 16).
    #[arg(long, default_value_t = 4)]
    pub aux_paths: usize,
    /// Training epochs (the paper: 100).
    #[arg(long, default_value_t = 20)]
    pub epochs: usize,
    /// Camera and backbone input width, pixels (the paper: 512).
    #[arg(long, default_value_t = 128)]
    pub width: u32,
    /// Camera and backbone input height, pixels (the paper: 288).
    #[arg(long, default_value_t = 72)]
    pub height: u32,
    /// The operator's dashboard address (a free port instead when this one is taken).
    #[arg(long, default_value = skylane_telemetry::defaults::HTTP_ADDR)]
    pub http: String,
    /// The Foxglove feed's address (a free port instead when this one is taken).
    #[arg(long, default_value = skylane_telemetry::defaults::FOXGLOVE_ADDR)]
    pub foxglove: String,
    /// Keep the router and the ground services (the dashboard and the Foxglove feed
    /// included) up this many seconds after the report, so that an outside client (with a
    /// certificate of the printed folder) can try them.
    #[arg(long, value_name = "S", default_value_t = 0)]
    pub keep_running: u64,
}

/// `want` if it can be listened on now, else a free port on the same host.
fn listen_addr(want: &str) -> Result<std::net::SocketAddr> {
    let a: std::net::SocketAddr = want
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
fn wait_listening(a: std::net::SocketAddr, limit: Duration) -> bool {
    let t = Instant::now();
    while t.elapsed() < limit {
        if std::net::TcpStream::connect_timeout(&a, Duration::from_millis(200)).is_ok() {
            return true;
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    false
}

fn unix_s() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_secs())
}

fn free_port() -> Result<u16> {
    let l = std::net::TcpListener::bind("127.0.0.1:0").context("finding a free port")?;
    Ok(l.local_addr()?.port())
}

fn step(n: usize, what: &str) {
    eprintln!("\n[{n}/6] {what}");
}

/// Writes the demo's fleet.toml (keys, a router on a free loopback port, certificates,
/// the role configs, store and state in `work`) and the role configs.
fn write_fleet(
    work: &Path,
    keys: &Path,
    certs: &Path,
    routes: &Path,
    drones: usize,
    live: (std::net::SocketAddr, std::net::SocketAddr),
) -> Result<(PathBuf, FleetConfig)> {
    let q = |p: &Path| serde_json::to_string(&p.display().to_string()).unwrap_or_default();
    let zdir = work.join("zenoh");
    std::fs::create_dir_all(&zdir).with_context(|| format!("creating {}", zdir.display()))?;
    for (name, text) in ROLE_CONFIGS {
        std::fs::write(zdir.join(name), text)
            .with_context(|| format!("writing {}", zdir.join(name).display()))?;
    }
    let mut text = format!(
        "# Written by `skylane demo`.\n[keys]\ndir = {}\n\n[zenoh]\nrouter = \"tls/127.0.0.1:{}\"\ncerts = {}\nrouter_config = {}\nregistry_config = {}\ntelemetry_config = {}\ndrone_config = {}\noperator_config = {}\n\n[registry]\nstore = {}\n\n[telemetry]\nstate_dir = {}\nroutes_dir = {}\nhttp = \"{}\"\nfoxglove = \"{}\"\n",
        q(keys),
        free_port()?,
        q(certs),
        q(&zdir.join("router.json5")),
        q(&zdir.join("registry.json5")),
        q(&zdir.join("telemetry.json5")),
        q(&zdir.join("drone.json5")),
        q(&zdir.join("operator.json5")),
        q(&work.join("registry")),
        q(&work.join("telemetry")),
        q(routes),
        live.0,
        live.1,
    );
    for i in 1..=drones {
        text.push_str(&format!(
            "\n[[drone]]\nid = \"drone-{i}\"\nroute = \"{ROUTE_NAME}\"\ncache_dir = {}\n",
            q(&work.join("drones").join(format!("drone-{i}")))
        ));
    }
    let path = work.join("fleet.toml");
    std::fs::write(&path, text).with_context(|| format!("writing {}", path.display()))?;
    let f = FleetConfig::load(&path)?;
    Ok((path, f))
}

/// Asks the telemetry service at `ep` for its report.
fn query(rt: &tokio::runtime::Runtime, session: &zenoh::Session) -> Option<FleetReport> {
    rt.block_on(skylane_telemetry::service::query_report(
        session, QUERY_WAIT,
    ))
    .ok()
    .flatten()
}

fn fmt_m(v: Option<f64>) -> String {
    v.map_or("-".into(), |v| format!("{v:.2} m"))
}

/// Issues the certificates, writes the router's access control, starts the router, the
/// registry and the telemetry service, and prints where the live view is; returns the
/// supervisor and the process logs folder.
fn start_ground(
    fleet: &FleetConfig,
    certs: &Path,
    work: &Path,
    live: (std::net::SocketAddr, std::net::SocketAddr),
) -> Result<(Supervisor, PathBuf)> {
    let issued = crate::cmd_certs::init_certs(fleet, certs, &[], &[])?;
    crate::cmd_certs::write_router_config(
        fleet,
        &RouterPlacement {
            listen: vec![local::router_listen(fleet)],
            certs_dir: certs.display().to_string(),
        },
        &fleet.zenoh.router_config,
    )?;
    eprintln!(
        "  certificates in {} (CA {}, {} identities); router config with access control {}",
        certs.display(),
        issued.ca.display(),
        issued.issued.len(),
        fleet.zenoh.router_config.display()
    );
    crate::cmd_fleet::check_certs(fleet)?;
    let exe = local::exe()?;
    let drone_logs = work.join("logs");
    std::fs::create_dir_all(&drone_logs)?;
    let mut sup = Supervisor::new();
    for spec in local::ground(fleet, &exe, &Logs::Folder(drone_logs.clone())) {
        sup.start(spec)?;
    }
    // Where to watch, before the drones take off.
    if wait_listening(live.0, Duration::from_secs(15)) {
        eprintln!(
            "  dashboard:     http://{}/  (open it in a browser)",
            live.0
        );
        eprintln!(
            "  Foxglove feed: ws://{}  (Foxglove: Open connection → Foxglove WebSocket)",
            live.1
        );
    } else {
        eprintln!(
            "  the dashboard did not come up on {}: see {}",
            live.0,
            drone_logs.join("telemetry.log").display()
        );
    }
    Ok((sup, drone_logs))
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
        let s = crate::cmd_fleet::open_client(&operator).await?;
        wait_for_peers(&s, 1, Duration::from_secs(10)).await;
        anyhow::Ok(s)
    })?;
    Ok((rt, session))
}

/// What `skylane demo --rollout` flies with, once the models are trained.
struct RolloutRun<'a> {
    a: &'a DemoArgs,
    work: &'a Path,
    fleet: &'a FleetConfig,
    fleet_file: &'a Path,
    certs: &'a Path,
    routes: &'a Path,
    store: &'a skylane_registry::Store,
    signer: &'a skylane_registry::Signer,
    poor: &'a Path,
    good: &'a Path,
    live: (std::net::SocketAddr, std::net::SocketAddr),
    started: Instant,
}

/// Steps 5 and 6 of `skylane demo --rollout`.
fn fly_rollout(r: RolloutRun) -> Result<()> {
    step(
        5,
        &format!(
            "a canary rollout on {} drones: model A stable; B (poor) then C (good) as canaries, gated on live flights",
            r.fleet.drones.len()
        ),
    );
    let (mut sup, logs_dir) = start_ground(r.fleet, r.certs, r.work, r.live)?;
    let exe = local::exe()?;
    let flights_dir = r.work.join("flights");
    std::fs::create_dir_all(&flights_dir)?;
    let (rt, session) = operator_session(r.fleet)?;
    let plan = crate::cmd_demo_rollout::RolloutPlan {
        fleet: r.fleet,
        fleet_file: r.fleet_file,
        route: ROUTE_NAME,
        size: (r.a.width, r.a.height),
        exe: &exe,
        flights_dir: &flights_dir,
        logs_dir: &logs_dir,
        store: r.store,
        signer: r.signer,
        poor: r.poor,
        good: r.good,
        command_timeout_ms: LOCK_STEP_COMMAND_TIMEOUT_MS,
    };
    let (report, summary) = crate::cmd_demo_rollout::fly(&plan, &mut sup, &rt, &session)?;
    let summary_file = crate::cmd_demo_rollout::write_summary(r.work, &summary)?;

    step(6, "the fleet report");
    let _ = rt.block_on(async { session.close().await });
    sup.stop_all_blocking(Signal::SIGTERM, Duration::from_secs(5));
    let Some(report) = report else {
        bail!(
            "the telemetry service did not answer; its saved state is in {}",
            r.fleet.telemetry.state_dir.display()
        );
    };
    print!("{}", report.to_text());
    let w = skylane_telemetry::report::write_report(&report, &r.work.join("report"), r.routes)?;
    println!();
    for d in &summary.decisions {
        println!("decision: {}", skylane_telemetry::report::decision_line(d));
    }
    let t = &summary.rollback;
    if let (Some(f), Some(d)) = (&t.flight, t.end_to_decision_s) {
        println!(
            "rollback: the failing canary flight {f} ended → decision {d:.2} s → its drone flying the stable model {} (polled every {:.2} s)",
            t.end_to_drone_s
                .map_or("not seen".into(), |s| format!("{s:.2} s")),
            t.resolution_s
        );
    }
    match &summary.stopped_because {
        None if summary.finished => println!(
            "the rollout ran to its end in {:.0} s ({:.0} s in all)",
            summary.fly_s,
            r.started.elapsed().as_secs_f64()
        ),
        why => println!(
            "the rollout did not run to its end: {}",
            why.as_deref().unwrap_or("stopped")
        ),
    }
    println!(
        "rollout: {}; report: {} and {}",
        summary_file.display(),
        w.json.display(),
        w.markdown.display()
    );
    if !summary.finished {
        bail!(
            "the rollout scenario did not finish (see {})",
            summary_file.display()
        );
    }
    Ok(())
}

/// Runs `skylane demo`.
pub fn run(a: DemoArgs) -> Result<()> {
    let n_drones = a.drones.unwrap_or(if a.rollout { 4 } else { 3 });
    if n_drones == 0 {
        bail!("--drones must be at least 1");
    }
    if a.rollout && n_drones < 2 {
        bail!("--rollout needs at least 2 drones (a canary and the others)");
    }
    let models = ModelStore::from_env();
    let backbone = models.default_backbone().context(
        "no backbone in the model store: run `bash deploy/setup.sh` first (it imports VGG-16)",
    )?;
    models
        .ort_library()
        .context("ONNX Runtime not found: run `bash deploy/setup.sh` first")?;
    let started = Instant::now();

    let work = a
        .work
        .clone()
        .unwrap_or_else(|| std::env::temp_dir().join(format!("skylane-demo-{}", unix_s())));
    std::fs::create_dir_all(&work).with_context(|| format!("creating {}", work.display()))?;
    let work = work.canonicalize().unwrap_or(work);
    eprintln!("skylane demo: work folder {}", work.display());

    // 1. Keys.
    step(
        1,
        "the fleet's keys: an offline root key and a signing key it lists",
    );
    // Secrets (signing key, certificates' keys) never go inside a git repository.
    let secrets = if skylane_registry::signing::enclosing_repository(&work).is_some() {
        std::env::temp_dir().join(format!("skylane-demo-secrets-{}", unix_s()))
    } else {
        work.clone()
    };
    let keys = secrets.join("keys");
    let certs = secrets.join("certs");
    let root_dir = skylane_registry::signing::default_root_dir(&keys);
    let k = skylane_registry::signing::init_keys(
        &keys,
        &root_dir,
        skylane_registry::defaults::KEY_LIST_EXPIRY,
    )
    .with_context(|| format!("making keys in {}", keys.display()))?;
    eprintln!(
        "  root key in {} (key id {}), signing key and key list in {} (key id {})",
        root_dir.display(),
        k.root_key_id,
        keys.display(),
        k.signing_key_id
    );
    let routes = work.join("routes");
    std::fs::create_dir_all(&routes)?;
    std::fs::write(routes.join(format!("{ROUTE_NAME}.toml")), ROUTE_TOML)?;
    let route = Route::resolve(ROUTE_NAME, &routes).context("the demo route")?;

    // 2. Dataset.
    step(
        2,
        &format!(
            "collecting route {} ({:.0} m, {} world): optimal path + {} envelope paths at {}x{}",
            route.name,
            route.length_m(),
            route.world.kind,
            a.aux_paths,
            a.width,
            a.height
        ),
    );
    let t = Instant::now();
    let dataset = work.join("dataset.mcap");
    let mut cfg = skylane_sim::collect::CollectConfig::new(&dataset);
    cfg.aux_paths = a.aux_paths;
    cfg.width = a.width;
    cfg.height = a.height;
    let bar = ProgressBar::new(0);
    bar.set_style(
        ProgressStyle::with_template("  collect [{bar:40}] {pos}/{len} frames, {msg} ({eta})")
            .unwrap_or_else(|_| ProgressStyle::default_bar())
            .progress_chars("=> "),
    );
    let summary = skylane_sim::collect::collect(&route, &cfg, |p| {
        if bar.length() != Some(p.frames_total) {
            bar.set_length(p.frames_total);
        }
        bar.set_position(p.frames_done);
        bar.set_message(format!("path {}/{}", p.path + 1, p.paths));
    })
    .context("collecting the dataset")?;
    bar.finish_and_clear();
    eprintln!("  {summary}");
    let collect_s = t.elapsed().as_secs_f64();

    // 3. Training.
    step(
        3,
        &format!(
            "training an FCNN head on frozen VGG-16 features ({} epochs)",
            a.epochs
        ),
    );
    let t = Instant::now();
    let model_dir = work.join("model");
    let req = pipeline::TrainRequest {
        dataset: dataset.clone(),
        head: HeadKind::Fcnn,
        hidden: None,
        dropout: None,
        out: model_dir.clone(),
        backbone: BackboneConfig {
            input_width: a.width,
            input_height: a.height,
            ..BackboneConfig::default()
        },
        backbone_sha256: Some(backbone.sha256.clone()),
        frame_stride: 1,
        train: skylane_models::train::TrainConfig {
            epochs: a.epochs,
            progress: true,
            ..Default::default()
        },
    };
    let trained = pipeline::train_dataset(&models, &req).context("training")?;
    // The rollout's other two models: B, poor (one epoch on two envelope paths), and C,
    // good: trained like A, on A's data from A's seed, for a fifth more epochs. Not another
    // seed: how good a model of another seed flies is a draw (on one machine such a C
    // crashed on a canary start that A flies), and the demo shows the gate, not the draw.
    let rollout_models = if a.rollout {
        let mut poor_cfg = skylane_sim::collect::CollectConfig::new(work.join("dataset-poor.mcap"));
        poor_cfg.aux_paths = 1;
        poor_cfg.width = a.width;
        poor_cfg.height = a.height;
        skylane_sim::collect::collect(&route, &poor_cfg, |_| {})
            .context("collecting model B's dataset")?;
        let poor = pipeline::TrainRequest {
            dataset: work.join("dataset-poor.mcap"),
            out: work.join("model-b-poor"),
            train: skylane_models::train::TrainConfig {
                epochs: 1,
                progress: false,
                ..Default::default()
            },
            ..req.clone()
        };
        let b = pipeline::train_dataset(&models, &poor).context("training model B")?;
        let good = pipeline::TrainRequest {
            out: work.join("model-c-good"),
            train: skylane_models::train::TrainConfig {
                epochs: good_model_epochs(a.epochs),
                progress: false,
                ..Default::default()
            },
            ..req.clone()
        };
        let c = pipeline::train_dataset(&models, &good).context("training model C")?;
        eprintln!(
            "  rollout models: B (poor) {} frames, 1 epoch, validation loss {:.4} rad²; C (good) validation loss {:.4} rad²",
            b.frames, b.manifest.val_loss, c.manifest.val_loss
        );
        Some((poor.out, good.out))
    } else {
        None
    };
    eprintln!(
        "  {} frames; train loss {:.4}, validation loss {:.4} rad²; features {:.0} s{}, training {:.0} s",
        trained.frames,
        trained.manifest.train_loss,
        trained.manifest.val_loss,
        trained.features_s,
        if trained.features_cached {
            " (cached)"
        } else {
            ""
        },
        trained.train_s
    );
    let train_s = t.elapsed().as_secs_f64();

    // 4. Publish.
    step(4, "publishing the model to the registry, signed");
    let live = (listen_addr(&a.http)?, listen_addr(&a.foxglove)?);
    let (fleet_file, fleet) = write_fleet(&work, &keys, &certs, &routes, n_drones, live)?;
    let store = skylane_registry::Store::open(&fleet.registry.store)?;
    let signer = skylane_registry::signing::load_signer(&keys)?;
    let body = store.publish(
        ROUTE_NAME,
        &model_dir,
        &signer,
        fleet.registry.chunk_size,
        skylane_registry::defaults::MANIFEST_EXPIRY,
    )?;
    eprintln!(
        "  route {} version {}: sha256 {} ({} bytes) in {}",
        body.route,
        body.version,
        body.artifact_sha256,
        body.artifact_size,
        store.root().display()
    );
    if let Some((poor, good)) = &rollout_models {
        return fly_rollout(RolloutRun {
            a: &a,
            work: &work,
            fleet: &fleet,
            fleet_file: &fleet_file,
            certs: &certs,
            routes: &routes,
            store: &store,
            signer: &signer,
            poor,
            good,
            live,
            started,
        });
    }

    // 5. Fly.
    step(
        5,
        &format!(
            "flying {} simulated drones: router, registry, telemetry and drones as processes, every link over mutual TLS through the router",
            n_drones
        ),
    );
    let t = Instant::now();
    let (mut sup, drone_logs) = start_ground(&fleet, &certs, &work, live)?;
    let exe = local::exe()?;
    let logs = work.join("flights");
    std::fs::create_dir_all(&logs)?;
    let mut drones: Vec<(String, ProcId)> = Vec::new();
    for (i, d) in fleet.drones.iter().enumerate() {
        let mut spec = local::drone(
            &fleet_file,
            &d.id,
            &d.route,
            (a.width, a.height),
            &logs.join(format!("{}.mcap", d.id)),
            &exe,
        )
        // Lock-step: each frame waits for its answer however busy the CPU is (three VGG-16
        // runs share it); the failsafe is for answers that do not come at all.
        .args([
            "--command-timeout-ms",
            &LOCK_STEP_COMMAND_TIMEOUT_MS.to_string(),
        ])
        .stdout(Output::Null)
        .stderr(Output::Append(drone_logs.join(format!("{}.log", d.id))));
        // The first drone starts on the route; the others from random displacements.
        if i > 0 {
            spec = spec.args(["--start-seed", &i.to_string()]);
        }
        drones.push((d.id.clone(), sup.start(spec).context("starting a drone")?));
    }
    eprintln!(
        "  router {} (mutual TLS, access control), registry and telemetry behind it; logs in {}",
        fleet.zenoh.router,
        drone_logs.display()
    );
    let (rt, session) = operator_session(&fleet)?;
    let multi = MultiProgress::new();
    let nominal_steps = (route.nominal_time_s() / skylane_core::params::TIME_STEP_S).ceil() as u64;
    let style = ProgressStyle::with_template("  {prefix:<8} [{bar:30}] {pos:>3}/{len} steps {msg}")
        .unwrap_or_else(|_| ProgressStyle::default_bar())
        .progress_chars("=> ");
    let bars: Vec<(String, ProgressBar)> = fleet
        .drones
        .iter()
        .map(|d| {
            let b = multi.add(ProgressBar::new(nominal_steps));
            b.set_style(style.clone());
            b.set_prefix(d.id.clone());
            b.set_message("waiting for its model");
            (d.id.clone(), b)
        })
        .collect();
    let mut exits: Vec<Option<std::process::ExitStatus>> = vec![None; drones.len()];
    let update = |rep: &FleetReport| {
        for (id, b) in &bars {
            if let Some(f) = rep.flights.iter().rev().find(|f| &f.drone_id == id) {
                if f.samples > b.length().unwrap_or(0) {
                    b.set_length(f.samples);
                }
                b.set_position(f.samples);
                let model = f
                    .models
                    .last()
                    .map(|m| format!("model v{}", m.version.unwrap_or(0)))
                    .unwrap_or_default();
                let state = match (f.state, &f.completion) {
                    (s, Some(c)) if s.is_final() && c.is_final() => c.describe(),
                    (s, _) => skylane_telemetry::report::state_word(s).to_string(),
                };
                b.set_message(format!("{state}, {model}, MCTD {}", fmt_m(f.mctd_m)));
            }
        }
    };
    let mut stopped_early = false;
    let mut last_query = Instant::now() - Duration::from_secs(1);
    loop {
        for e in sup.wait_events(Duration::from_millis(100)) {
            if let Event::Exited { id, status, .. } = e {
                if let Some(i) = drones.iter().position(|(_, d)| *d == id) {
                    exits[i] = Some(status);
                }
            }
        }
        if last_query.elapsed() >= Duration::from_millis(500) {
            last_query = Instant::now();
            if let Some(rep) = query(&rt, &session) {
                update(&rep);
            }
        }
        if exits.iter().all(Option::is_some) {
            break;
        }
        if t.elapsed() > FLIGHT_LIMIT {
            stopped_early = true;
            multi.println("  the flights ran out of time: stopping the drones")?;
            let ids: Vec<ProcId> = drones.iter().map(|(_, d)| *d).collect();
            sup.stop_ids_blocking(&ids, Signal::SIGTERM, Duration::from_secs(10));
            break;
        }
    }
    // The last samples are on their way: wait until every flight is done (or a moment).
    let settle = Instant::now();
    let mut report = None;
    while settle.elapsed() < Duration::from_secs(5) {
        if let Some(rep) = query(&rt, &session) {
            update(&rep);
            let done = rep.flights.len() >= fleet.drones.len()
                && rep.flights.iter().all(|f| f.state.is_final());
            report = Some(rep);
            if done {
                break;
            }
        }
        std::thread::sleep(Duration::from_millis(300));
    }
    for (_, b) in &bars {
        b.finish();
    }
    let fly_s = t.elapsed().as_secs_f64();
    for ((id, _), st) in drones.iter().zip(&exits) {
        match st {
            Some(s) if s.success() => {}
            Some(s) => eprintln!(
                "  drone {id} exited with {s}: see {}",
                drone_logs.join(format!("{id}.log")).display()
            ),
            None => eprintln!("  drone {id} was stopped"),
        }
    }

    // 6. Report.
    step(6, "the fleet report");
    let Some(report) = report else {
        bail!(
            "the telemetry service did not answer; its saved state is in {}",
            fleet.telemetry.state_dir.display()
        );
    };
    print!("{}", report.to_text());
    let out = work.join("report");
    let w = skylane_telemetry::report::write_report(&report, &out, &routes)?;
    let completed = report.fleet.completed;
    // Counted against the drones started: one that never reported is a flight that failed.
    let silent: Vec<&str> = fleet
        .drones
        .iter()
        .map(|d| d.id.as_str())
        .filter(|id| !report.flights.iter().any(|f| f.drone_id == *id))
        .collect();
    println!();
    println!(
        "{completed} of {} flights completed the route{}{}.",
        fleet.drones.len(),
        if report.fleet.failures().is_empty() {
            String::new()
        } else {
            format!(" ({})", report.fleet.failures())
        },
        if stopped_early {
            " (stopped at the time limit)"
        } else {
            ""
        }
    );
    if !silent.is_empty() {
        println!(
            "no telemetry at all from: {} (see the drone logs in {})",
            silent.join(", "),
            drone_logs.display()
        );
    }
    println!(
        "model: {} (registry version {}), trained on {} frames, validation loss {:.4} rad²",
        &body.artifact_sha256[..16],
        body.version,
        trained.frames,
        trained.manifest.val_loss
    );
    println!("report: {} and {}", w.json.display(), w.markdown.display());
    for (r, p) in &w.plots {
        println!(
            "plot of route {r} (waypoints red, flown paths blue): {}",
            p.display()
        );
    }
    println!(
        "flight logs (MCAP, open in Foxglove Studio): {}",
        logs.display()
    );
    println!(
        "time: {:.0} s in all (collect {:.0} s, train {:.0} s, fly {:.0} s)",
        started.elapsed().as_secs_f64(),
        collect_s,
        train_s,
        fly_s,
    );
    let operator_dir = fleet
        .identities
        .operators
        .first()
        .map_or_else(|| certs.join(OPERATOR_ID), |o| certs.join(o));
    println!(
        "router: {} (mutual TLS; access control {}); certificates: {} (an operator's: {})",
        fleet.zenoh.router,
        fleet.zenoh.router_config.display(),
        certs.display(),
        operator_dir.display()
    );
    if a.keep_running > 0 {
        println!(
            "dashboard http://{}/ and Foxglove feed ws://{} stay up too",
            live.0, live.1
        );
        println!(
            "keeping the router and the ground services up {} s; try:\n  skylane fleet report --fleet {}\n  (or any Zenoh client over tls/ with a certificate of {}: the access control decides)",
            a.keep_running,
            fleet_file.display(),
            certs.display()
        );
        let until = Instant::now() + Duration::from_secs(a.keep_running);
        while Instant::now() < until {
            let _ = sup.wait_events(
                until
                    .saturating_duration_since(Instant::now())
                    .min(Duration::from_secs(1)),
            );
        }
    }
    let _ = rt.block_on(async { session.close().await });
    sup.stop_all_blocking(Signal::SIGTERM, Duration::from_secs(5));
    Ok(())
}

/// Epochs of the rollout's good model C: a fifth more than model A's (at least one more), so
/// that it is another model that flies like A.
fn good_model_epochs(a: usize) -> usize {
    a + (a / 5).max(1)
}
