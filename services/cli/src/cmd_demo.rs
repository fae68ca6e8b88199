//! `skylane demo`: the whole system on built-in defaults, in a few minutes on a laptop's CPU.
//!
//! 1. makes the fleet's keys — an offline root key and a signing key it lists (in the
//!    work folder, never inside a repository);
//! 2. collects a small dataset on a short route of the Blocks world (the first corner of
//!    blocks-1: 20 m north, then 12 m east) — the optimal path and a few envelope paths;
//! 3. trains an FCNN head on frozen VGG-16 features (`skylane_models::pipeline`);
//! 4. publishes it to a registry store, signed;
//! 5. starts the registry and telemetry services and three simulated drones as real
//!    processes on loopback (each drone's inference follows the route's model in the
//!    registry and verifies it; its controller flies the simulator and reports telemetry);
//! 6. prints the fleet report and where the JSON, Markdown and route plot are.
//!
//! Before the drones take off it prints the operator's dashboard (`http://`) and the
//! Foxglove feed (`ws://`); both stay up to the end of the flights, and with
//! `--keep-running S` for S seconds after the report.
//!
//! Everything is written under the work folder (default: a fresh folder in the system's
//! temporary directory); backbone features are cached in the model store as usual.

use crate::cmd_fleet::{drone_command, sibling_bin, start_ground, Children};
use anyhow::{bail, Context, Result};
use clap::Args;
use indicatif::{MultiProgress, ProgressBar, ProgressStyle};
use skylane_core::wire::HeadKind;
use skylane_core::Route;
use skylane_models::{pipeline, BackboneConfig, Store as ModelStore};
use skylane_registry::fleet::FleetConfig;
use skylane_registry::net::{peer_config, wait_for_peers, Endpoints};
use skylane_telemetry::report::FleetReport;
use std::path::{Path, PathBuf};
use std::process::Stdio;
use std::time::{Duration, Instant};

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
    /// Simulated drones to fly.
    #[arg(long, default_value_t = 3)]
    pub drones: usize,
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
    /// Keep the ground services (the dashboard and the Foxglove feed) up this many seconds
    /// after the report (Ctrl-C ends the wait).
    #[arg(long, default_value_t = 0)]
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

fn free_endpoint() -> Result<String> {
    let l = std::net::TcpListener::bind("127.0.0.1:0").context("finding a free port")?;
    Ok(format!("tcp/127.0.0.1:{}", l.local_addr()?.port()))
}

fn spinner(msg: &str) -> ProgressBar {
    let b = ProgressBar::new_spinner();
    b.set_style(
        ProgressStyle::with_template("{spinner} {msg} ({elapsed})")
            .unwrap_or_else(|_| ProgressStyle::default_spinner()),
    );
    b.set_message(msg.to_string());
    b.enable_steady_tick(Duration::from_millis(120));
    b
}

fn step(n: usize, what: &str) {
    eprintln!("\n[{n}/6] {what}");
}

/// The service binaries the demo starts must sit beside this executable. Under `cargo run`
/// (a source tree) the missing ones are built once with the same profile; otherwise the
/// demo says what to build.
fn ensure_service_binaries() -> Result<()> {
    const BINS: [&str; 4] = [
        "skylane-registry",
        "skylane-telemetry",
        "skylane-inference",
        "skylane-controller",
    ];
    let missing: Vec<&str> = BINS
        .iter()
        .copied()
        .filter(|b| !sibling_bin(b).is_file())
        .collect();
    if missing.is_empty() {
        return Ok(());
    }
    let Some(cargo) = std::env::var_os("CARGO") else {
        bail!(
            "{} not found beside this executable: build them with `cargo build --release --workspace`",
            missing.join(", ")
        );
    };
    let release = std::env::current_exe()
        .ok()
        .and_then(|p| p.parent().map(|d| d.ends_with("release")))
        .unwrap_or(false);
    let manifest = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../Cargo.toml");
    let bar = spinner(&format!(
        "building the service binaries the demo starts (once): {}",
        missing.join(", ")
    ));
    let mut c = std::process::Command::new(cargo);
    c.arg("build").arg("--manifest-path").arg(&manifest);
    if release {
        c.arg("--release");
    }
    for b in &missing {
        c.args(["-p", b]);
    }
    let out = c
        .stdin(Stdio::null())
        .output()
        .context("running cargo build")?;
    bar.finish_and_clear();
    if !out.status.success() {
        bail!(
            "building {} failed:\n{}",
            missing.join(", "),
            String::from_utf8_lossy(&out.stderr)
        );
    }
    Ok(())
}

/// Writes the demo's fleet.toml: keys, free loopback endpoints, store and state in `work`.
fn write_fleet(
    work: &Path,
    keys: &Path,
    routes: &Path,
    drones: usize,
    live: (std::net::SocketAddr, std::net::SocketAddr),
) -> Result<(PathBuf, FleetConfig)> {
    let q = |p: &Path| serde_json::to_string(&p.display().to_string()).unwrap_or_default();
    let mut text = format!(
        "# Written by `skylane demo`.\n[keys]\ndir = {}\n\n[zenoh]\nregistry = \"{}\"\ntelemetry = \"{}\"\n\n[registry]\nstore = {}\n\n[telemetry]\nstate_dir = {}\nroutes_dir = {}\nhttp = \"{}\"\nfoxglove = \"{}\"\n",
        q(keys),
        free_endpoint()?,
        free_endpoint()?,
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

/// Runs `skylane demo`.
pub fn run(a: DemoArgs) -> Result<()> {
    if a.drones == 0 {
        bail!("--drones must be at least 1");
    }
    let models = ModelStore::from_env();
    let backbone = models.default_backbone().context(
        "no backbone in the model store: run `bash deploy/setup.sh` first (it imports VGG-16)",
    )?;
    models
        .ort_library()
        .context("ONNX Runtime not found: run `bash deploy/setup.sh` first")?;
    let build = Instant::now();
    ensure_service_binaries()?;
    let build_s = build.elapsed().as_secs_f64();
    // The demo's own time starts once the binaries are there.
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
    let keys = if skylane_registry::signing::enclosing_repository(&work).is_some() {
        std::env::temp_dir().join(format!("skylane-demo-keys-{}", unix_s()))
    } else {
        work.join("keys")
    };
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
    let (fleet_file, fleet) = write_fleet(&work, &keys, &routes, a.drones, live)?;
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

    // 5. Fly.
    step(
        5,
        &format!(
            "flying {} simulated drones: registry, telemetry and drones as processes on loopback",
            a.drones
        ),
    );
    let t = Instant::now();
    let mut ground = Children(Vec::new());
    let drone_logs = work.join("logs");
    std::fs::create_dir_all(&drone_logs)?;
    start_ground(&fleet, &mut ground, Some(&drone_logs))?;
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
    let logs = work.join("flights");
    std::fs::create_dir_all(&logs)?;
    let mut drones = Children(Vec::new());
    for (i, d) in fleet.drones.iter().enumerate() {
        let mut c = drone_command(
            &fleet_file,
            &d.id,
            &d.route,
            (a.width, a.height),
            &logs.join(format!("{}.mcap", d.id)),
        );
        // Lock-step: each frame waits for its answer however busy the CPU is (three VGG-16
        // runs share it); the failsafe is for answers that do not come at all.
        c.args([
            "--command-timeout-ms",
            &LOCK_STEP_COMMAND_TIMEOUT_MS.to_string(),
        ]);
        // The first drone starts on the route; the others from random displacements.
        if i > 0 {
            c.args(["--start-seed", &i.to_string()]);
        }
        let err = std::fs::File::create(drone_logs.join(format!("{}.log", d.id)))?;
        c.stdout(Stdio::null()).stderr(err);
        drones
            .0
            .push((d.id.clone(), c.spawn().context("starting a drone")?));
    }
    eprintln!(
        "  registry {}, telemetry {}; logs in {}",
        fleet.zenoh.registry,
        fleet.zenoh.telemetry,
        drone_logs.display()
    );
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(1)
        .enable_all()
        .build()
        .context("tokio runtime")?;
    let session = rt.block_on(async {
        let cfg = peer_config(
            None,
            &Endpoints {
                listen: vec![],
                connect: vec![fleet.zenoh.telemetry.clone()],
            },
        )?;
        let s = zenoh::open(cfg)
            .await
            .map_err(|e| anyhow::anyhow!("zenoh: {e}"))?;
        wait_for_peers(&s, 1, Duration::from_secs(10)).await;
        anyhow::Ok(s)
    })?;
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
    let mut exits: Vec<Option<std::process::ExitStatus>> = vec![None; drones.0.len()];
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
    loop {
        for (i, (_, c)) in drones.0.iter_mut().enumerate() {
            if exits[i].is_none() {
                exits[i] = c.try_wait().ok().flatten();
            }
        }
        if let Some(rep) = query(&rt, &session) {
            update(&rep);
        }
        if exits.iter().all(Option::is_some) {
            break;
        }
        if t.elapsed() > FLIGHT_LIMIT {
            stopped_early = true;
            multi.println("  the flights ran out of time: stopping the drones")?;
            drones.stop(Duration::from_secs(10));
            break;
        }
        std::thread::sleep(Duration::from_millis(500));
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
    for ((id, _), st) in drones.0.iter().zip(&exits) {
        match st {
            Some(s) if s.success() => {}
            Some(s) => eprintln!(
                "  drone {id} exited with {s}: see {}",
                drone_logs.join(format!("{id}.log")).display()
            ),
            None => eprintln!("  drone {id} was stopped"),
        }
    }
    let _ = rt.block_on(async { session.close().await });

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
        "time: {:.0} s in all (collect {:.0} s, train {:.0} s, fly {:.0} s){}",
        started.elapsed().as_secs_f64(),
        collect_s,
        train_s,
        fly_s,
        if build_s >= 1.0 {
            format!("; building the service binaries first took {build_s:.0} s")
        } else {
            String::new()
        }
    );
    if a.keep_running > 0 {
        println!(
            "dashboard http://{}/ and Foxglove feed ws://{} stay up for {} s (Ctrl-C to stop)",
            live.0, live.1, a.keep_running
        );
        rt.block_on(async {
            tokio::select! {
                _ = tokio::time::sleep(Duration::from_secs(a.keep_running)) => {}
                _ = tokio::signal::ctrl_c() => {}
            }
        });
    }
    ground.stop(Duration::from_secs(5));
    Ok(())
}
