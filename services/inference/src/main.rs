//! `skylane-inference`: the drone's inference process. Loads a model artifact directory,
//! answers every camera frame from the controller (iceoryx2 shared memory) with a yaw
//! command, until SIGINT/SIGTERM.

use anyhow::{Context, Result};
use clap::Parser;
use skylane_shm::ChannelConfig;
use std::path::PathBuf;
use tracing_subscriber::EnvFilter;

/// Answer camera frames with yaw commands.
#[derive(Debug, Parser)]
#[command(name = "skylane-inference", version, about)]
struct Args {
    /// Drone id (names the iceoryx2 services).
    #[arg(long)]
    id: String,
    /// Model artifact directory.
    #[arg(long)]
    model: PathBuf,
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
        .init();
    match run(Args::parse()) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}

fn run(a: Args) -> Result<()> {
    let model = skylane_inference::load_model(&a.model, (a.frame_width, a.frame_height))
        .context("loading the model")?;
    let (w, h) = model.input_size();
    let channels = ChannelConfig {
        max_frame_bytes: w as usize * h as usize * 3,
        ..ChannelConfig::default()
    };
    tracing::info!(
        sha256 = model.sha256(),
        width = w,
        height = h,
        "model loaded"
    );
    let mut svc = skylane_inference::InferenceService::new(&a.id, model, &channels)
        .context("opening the iceoryx2 services")?;
    let stats = svc.run().context("serving")?;
    tracing::info!(
        answered = stats.answered,
        refused = stats.refused,
        swaps = stats.swaps,
        "inference stopped"
    );
    Ok(())
}
