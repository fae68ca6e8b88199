//! `skylane dataset from-flights`: a dataset of the states a route's flights visited, each
//! kept frame labelled by the label rule from its logged pose (crate `skylane-flywheel`).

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
