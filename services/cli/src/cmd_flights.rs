//! `skylane dataset from-flights`: a dataset of the states a route's flights visited, each
//! kept frame labelled by the label rule from its logged pose (crate `skylane-flywheel`);
//! `skylane flights upload`: a drone's flight log to the ground over Zenoh
//! (`skylane_zenoh::upload`; the ground's side is the telemetry service's).

use anyhow::{Context, Result};
use clap::{Args, Subcommand};
use skylane_core::{default_routes_dir, Route};
use std::path::PathBuf;

/// Datasets made from something other than the envelope.
#[derive(Debug, Subcommand)]
pub enum DatasetCmd {
    /// Label every frame kept in flight logs (MCAP) with the label rule from the pose it was
    /// captured at, and write an MCAP dataset like `collect`'s: flight i is path i, each
    /// frame's step the flight step; the metadata names every flight (drone, flight id, log
    /// sha256, model).
    FromFlights(FromFlightsArgs),
}

/// Arguments of `skylane dataset from-flights`.
#[derive(Debug, Args)]
pub struct FromFlightsArgs {
    /// Route name under fleet-config/routes, or a route file; every flight must be of it.
    #[arg(long)]
    route: String,
    /// Flight logs (from `skylane eval`, a drone's controller, `skylane flywheel`).
    #[arg(long, required = true, num_args = 1..)]
    flights: Vec<PathBuf>,
    /// The dataset to write (MCAP).
    #[arg(long)]
    out: PathBuf,
}

/// Runs a `skylane dataset` subcommand.
pub fn run(cmd: DatasetCmd) -> Result<()> {
    match cmd {
        DatasetCmd::FromFlights(a) => {
            let route = Route::resolve(&a.route, &default_routes_dir())?;
            let built = skylane_flywheel::dataset_from_flights(&route, &a.flights, &a.out)
                .with_context(|| format!("building {} from flight logs", a.out.display()))?;
            for f in &built.flights {
                println!(
                    "path {:>3}: {} frames of flight {} (drone {}, {}, model {}){}",
                    f.path,
                    f.frames,
                    f.flight_id,
                    f.drone_id,
                    f.log_file,
                    if f.model_sha256.is_empty() {
                        "-"
                    } else {
                        &f.model_sha256
                    },
                    if f.truncated { ", log cut short" } else { "" }
                );
            }
            for s in &built.skipped {
                println!("skipped {}: it kept no frame", s.display());
            }
            println!(
                "dataset {}: {} frames, {} bytes, sha256 {}",
                a.out.display(),
                built.summary.frames,
                built.summary.bytes,
                built.summary.sha256
            );
            Ok(())
        }
    }
}

/// A drone's flight logs.
#[derive(Debug, Subcommand)]
pub enum FlightsCmd {
    /// Send a flight log (MCAP, kept frames included) to the ground's telemetry service in
    /// verified chunks: resumable (a re-run sends only what the ground lacks), paced, at
    /// most `skylane_zenoh::defaults::MAX_FLIGHT_LOG_BYTES`. Prints one JSON line.
    Upload(UploadArgs),
}

/// Arguments of `skylane flights upload`.
#[derive(Debug, Args)]
pub struct UploadArgs {
    /// The flight log (what the controller wrote).
    #[arg(long)]
    flight_log: PathBuf,
    /// The drone (default: the one the log names); the Zenoh identity unless --identity.
    #[arg(long)]
    drone: Option<String>,
    /// The flight (default: the one the log names).
    #[arg(long)]
    flight: Option<String>,
    /// Chunk size, bytes.
    #[arg(long, default_value_t = skylane_zenoh::defaults::UPLOAD_CHUNK_BYTES)]
    chunk_bytes: u64,
    /// Most bytes a second.
    #[arg(long, default_value_t = skylane_zenoh::defaults::UPLOAD_RATE_BYTES_PER_S)]
    rate_bytes_per_s: u64,
    /// Give up after this many seconds (a re-run resumes).
    #[arg(long, default_value_t = skylane_zenoh::defaults::UPLOAD_GIVE_UP_AFTER.as_secs())]
    give_up_s: u64,
    /// Zenoh (as the drone: its certificate).
    #[command(flatten)]
    net: skylane_zenoh::ZenohArgs,
}

/// Runs a `skylane flights` subcommand.
pub fn run_flights(cmd: FlightsCmd) -> Result<()> {
    match cmd {
        FlightsCmd::Upload(a) => {
            let opts = skylane_zenoh::upload::UploadOptions {
                chunk_bytes: a.chunk_bytes,
                rate_bytes_per_s: a.rate_bytes_per_s,
                give_up_after: std::time::Duration::from_secs(a.give_up_s),
                ..Default::default()
            };
            let summary = upload_log(&a.flight_log, a.drone, a.flight, &opts, &a.net)?;
            println!("{}", serde_json::to_string(&summary)?);
            Ok(())
        }
    }
}

/// Uploads the flight log at `path` over Zenoh (`net`, as the drone): as drone `drone` and
/// flight `flight`, each by default the one the log names. `skylane flights upload`, and
/// `skylane drone` after a flight when its upload is on.
pub(crate) fn upload_log(
    path: &std::path::Path,
    drone: Option<String>,
    flight: Option<String>,
    opts: &skylane_zenoh::upload::UploadOptions,
    net: &skylane_zenoh::ZenohArgs,
) -> Result<skylane_zenoh::upload::UploadSummary> {
    let size = std::fs::metadata(path)
        .with_context(|| format!("flight log {}", path.display()))?
        .len();
    let max = skylane_zenoh::defaults::MAX_FLIGHT_LOG_BYTES;
    if size > max {
        anyhow::bail!(
            "flight log {}: {size} bytes, the limit is {max}",
            path.display()
        );
    }
    let data = std::fs::read(path).with_context(|| format!("flight log {}", path.display()))?;
    let (log_drone, log_flight) = skylane_telemetry::upload::log_names(&data)
        .map_err(|e| anyhow::anyhow!("flight log {}: {e}", path.display()))?;
    let drone = drone.unwrap_or(log_drone);
    let flight = flight.unwrap_or(log_flight);
    let settings = net.settings(&drone);
    let opts = *opts;
    crate::cmd_client::runtime()?.block_on(async {
        let session = crate::cmd_client::open_client(&settings).await?;
        let (s, d, f) = (session.clone(), drone.clone(), flight.clone());
        let r = tokio::task::spawn_blocking(move || {
            skylane_zenoh::upload::upload(&s, &d, &f, &data, &opts)
        })
        .await
        .context("upload task")?;
        let _ = session.close().await;
        r.with_context(|| {
            format!(
                "uploading {} (flight {flight} of drone {drone})",
                path.display()
            )
        })
    })
}
