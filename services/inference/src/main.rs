//! `skylane-inference`: the drone's inference process. Loads a model artifact directory
//! (`--model`), or follows its route's model in the ground registry (`--route`, with the
//! fleet's public key and a cache folder for the last good model), and answers every camera
//! frame from the controller (iceoryx2 shared memory) with a yaw command, until
//! SIGINT/SIGTERM. New registry versions are swapped in between two frames.

use anyhow::{bail, Context, Result};
use clap::Parser;
use skylane_inference::{FollowConfig, ModelFeed};
use skylane_registry::net::{peer_config, Endpoints};
use skylane_registry::signing::load_verifying_key;
use skylane_shm::ChannelConfig;
use std::path::PathBuf;
use std::time::{Duration, Instant};
use tracing_subscriber::EnvFilter;

/// Answer camera frames with yaw commands.
#[derive(Debug, Parser)]
#[command(name = "skylane-inference", version, about)]
struct Args {
    /// Drone id (names the iceoryx2 services).
    #[arg(long)]
    id: String,
    /// Model artifact directory (a fixed model; no registry).
    #[arg(long, required_unless_present = "route", conflicts_with = "route")]
    model: Option<PathBuf>,
    /// Follow this route's model in the registry (needs --public-key and --cache).
    #[arg(long, requires_all = ["public_key", "cache"])]
    route: Option<String>,
    /// The fleet's root public key (root.pub, or the key folder holding it).
    #[arg(long)]
    public_key: Option<PathBuf>,
    /// Folder of the last good model (per drone); the drone starts from it with the
    /// registry down.
    #[arg(long)]
    cache: Option<PathBuf>,
    /// Zenoh endpoint of the registry to connect to (repeatable).
    #[arg(long)]
    connect: Vec<String>,
    /// Zenoh endpoint to listen on (repeatable).
    #[arg(long)]
    listen: Vec<String>,
    /// A json5 Zenoh config to start from.
    #[arg(long)]
    zenoh_config: Option<PathBuf>,
    /// This drone's backbone: sha256, id, int8 (the INT8 backbone of the store's default)
    /// or fp32 (default: the model store's default backbone). A model trained on another
    /// is refused, from the registry and as --model.
    #[arg(long, visible_alias = "backbone-sha256")]
    backbone: Option<String>,
    /// Manifest re-query interval, milliseconds (catches missed announcements).
    #[arg(long)]
    requery_ms: Option<u64>,
    /// Camera frame width the drone sends; frames of another size are refused.
    #[arg(long, default_value_t = skylane_core::params::IMAGE_WIDTH)]
    frame_width: u32,
    /// Camera frame height.
    #[arg(long, default_value_t = skylane_core::params::IMAGE_HEIGHT)]
    frame_height: u32,
}

fn main() -> std::process::ExitCode {
    tracing_subscriber::fmt()
        .with_env_filter(
            EnvFilter::try_from_env("SKYLANE_LOG").unwrap_or_else(|_| EnvFilter::new("info")),
        )
        .with_writer(std::io::stderr)
        // Colours only on a terminal: logs redirected to files stay plain text.
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .init();
    match run(Args::parse()) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}

/// How often the wait for a first model is reported.
const WAITING_REPORT: Duration = Duration::from_secs(10);

fn run(a: Args) -> Result<()> {
    let frame = (a.frame_width, a.frame_height);
    // Keeps following (and swapping in new versions) while the service runs.
    let mut feed = None;
    let model = match (&a.model, &a.route) {
        (Some(dir), _) => skylane_inference::load_model_on(dir, frame, a.backbone.as_deref())
            .context("loading the model")?,
        (None, Some(route)) => {
            let (Some(pk), Some(cache)) = (&a.public_key, &a.cache) else {
                bail!("--route needs --public-key and --cache");
            };
            let public_key = load_verifying_key(pk)
                .with_context(|| format!("fleet public key {}", pk.display()))?;
            let zenoh = peer_config(
                a.zenoh_config.as_deref(),
                &Endpoints {
                    listen: a.listen.clone(),
                    connect: a.connect.clone(),
                },
            )?;
            let f = ModelFeed::start(
                FollowConfig {
                    drone_id: a.id.clone(),
                    route: route.clone(),
                    public_key,
                    cache_dir: cache.clone(),
                    backbone_sha256: a.backbone.clone(),
                    frame_size: frame,
                    requery_interval: a.requery_ms.map(Duration::from_millis),
                },
                zenoh,
                skylane_models::Store::from_env(),
            )
            .context("following the registry")?;
            let t0 = Instant::now();
            let first = loop {
                // The first model answers its probe frame here (nothing flies yet); one
                // that does not is refused and the wait goes on.
                match f
                    .next_model(WAITING_REPORT)
                    .map(skylane_inference::Candidate::try_fly)
                {
                    Some(Some(m)) => break m,
                    Some(None) => continue,
                    None => {}
                }
                tracing::info!(
                    route = %route,
                    waited_s = t0.elapsed().as_secs(),
                    registry = ?a.connect,
                    "no model yet (none cached, none fetched): waiting for the registry"
                );
            };
            feed = Some(f);
            first
        }
        (None, None) => bail!("give --model DIR or --route ROUTE"),
    };
    let (w, h) = model.input_size();
    let channels = ChannelConfig {
        max_frame_bytes: w as usize * h as usize * 3,
        ..ChannelConfig::default()
    };
    tracing::info!(
        sha256 = model.sha256(),
        version = ?model.version(),
        width = w,
        height = h,
        "model loaded"
    );
    let mut svc = skylane_inference::InferenceService::new(&a.id, model, &channels)
        .context("opening the iceoryx2 services")?;
    if let Some(f) = feed.as_mut() {
        f.forward_to(svc.swap_handle())
            .context("handing new models to the service")?;
        if let Some(status) = f.status_handle() {
            svc.report_status(status);
        }
    }
    let stats = svc.run().context("serving")?;
    tracing::info!(
        answered = stats.answered,
        refused = stats.refused,
        swaps = stats.swaps,
        model = svc.model_sha256(),
        "inference stopped"
    );
    drop(feed);
    Ok(())
}
