//! `skylane fleet`: the fleet accuracy report (`cmd_fleet_report`), starting a local
//! fleet, and the fleet benchmarks (`skylane-bench`).

use crate::cmd_client::{load_fleet, runtime};
use crate::cmd_fleet_report::{report, ReportArgs, ReportFormat};
use anyhow::{bail, Context, Result};
use clap::Subcommand;
use skylane_fleet::local::{self, Flyer, Logs};
use skylane_fleet::Supervisor;
use skylane_registry::fleet::default_fleet_file;
use skylane_zenoh::ZenohArgs;
use std::path::{Path, PathBuf};

/// `skylane fleet ...`
// Parsed once per run from the command line: the size of its largest variant costs nothing.
#[allow(clippy::large_enum_variant)]
#[derive(Debug, Subcommand)]
pub enum FleetCmd {
    /// Print the fleet accuracy report and write JSON, Markdown and a PNG per route.
    Report {
        /// fleet.toml.
        #[arg(long)]
        fleet: Option<PathBuf>,
        /// Zenoh, to ask the telemetry service (default: fleet.toml's operator, through its
        /// router).
        #[command(flatten)]
        zenoh: ZenohArgs,
        /// Read this saved state (an older version's JSON) instead of asking the running
        /// service.
        #[arg(long)]
        state: Option<PathBuf>,
        /// Read the flight history database itself instead of asking the running service:
        /// an SQLite file or `postgres://...` (without a service answering, fleet.toml's
        /// `[telemetry] db` or `<state_dir>/flights.sqlite` is read).
        #[arg(long)]
        db: Option<String>,
        /// Output folder (default: <telemetry state_dir>/report).
        #[arg(long)]
        out: Option<PathBuf>,
        /// Only flights that ended at or after this: a date (2026-12-01), a UTC time
        /// (2026-12-01T08:00Z) or a duration back from now (7d, 12h).
        #[arg(long)]
        since: Option<String>,
        /// Only flights that ended before this (same forms as --since).
        #[arg(long)]
        until: Option<String>,
        /// Only this route.
        #[arg(long)]
        route: Option<String>,
        /// Only this drone.
        #[arg(long)]
        drone: Option<String>,
        /// Only flights that count for this model version.
        #[arg(long)]
        model_version: Option<u64>,
        /// Only this outcome (completed, crashed, missed_waypoint, drifted, timed_out,
        /// landed_failsafe, in_progress).
        #[arg(long)]
        outcome: Option<String>,
        /// What to print: text (and write JSON, Markdown and the plots), or json,
        /// markdown, csv on stdout (files only with --out).
        #[arg(long, value_enum, default_value_t = ReportFormat::Text)]
        format: ReportFormat,
        /// Same as --format json.
        #[arg(long)]
        json: bool,
        /// Per route, model version and period: flights, completion rate, MWMD, MCTD
        /// p50/p90; writes a PNG of MCTD over time per route.
        #[arg(long, value_enum)]
        trend: Option<skylane_telemetry::query::Period>,
        /// Show what the database holds: rows, bytes, the oldest path kept.
        #[arg(long)]
        storage: bool,
    },
    /// Start the router, registry, telemetry and the fleet's drones on this machine, every
    /// link over mutual TLS through the router and its access control (certificates:
    /// `skylane certs init`); Ctrl-C stops all. Each simulated drone follows its route's
    /// model in the registry (publish one with `skylane registry publish`; a drone with a
    /// cached model flies it at once).
    Up {
        /// fleet.toml.
        #[arg(long)]
        fleet: Option<PathBuf>,
        /// Number of drones (default: every drone in fleet.toml).
        #[arg(long)]
        drones: Option<usize>,
        /// Fly stand-in drones that publish simulated telemetry (no camera, no model).
        #[arg(long)]
        stand_in: bool,
        /// Stand-in flight length, samples.
        #[arg(long, default_value_t = 400)]
        stand_in_samples: u64,
        /// Camera width of the simulated drones, pixels (use the model's backbone input).
        #[arg(long, default_value_t = skylane_core::params::IMAGE_WIDTH)]
        width: u32,
        /// Camera height of the simulated drones, pixels.
        #[arg(long, default_value_t = skylane_core::params::IMAGE_HEIGHT)]
        height: u32,
        /// The drones' backbone: fp32, int8, an id or a sha256 (default: the model
        /// store's default, fp32); each refuses models trained on another.
        #[arg(long)]
        backbone: Option<String>,
    },
    /// Benchmarks: telemetry aggregation rate and model rollout time.
    Bench {
        #[command(subcommand)]
        what: skylane_bench::fleet::BenchCmd,
    },
}

/// Runs `skylane fleet`.
pub fn run_fleet(cmd: FleetCmd) -> Result<()> {
    match cmd {
        FleetCmd::Report {
            fleet,
            zenoh,
            state,
            db,
            out,
            since,
            until,
            route,
            drone,
            model_version,
            outcome,
            format,
            json,
            trend,
            storage,
        } => {
            let now = skylane_telemetry::service::unix_ms();
            let time = |flag: &str, v: &Option<String>| {
                v.as_deref()
                    .map(|v| skylane_telemetry::query::parse_time(flag, v, now))
                    .transpose()
            };
            if let Some(o) = &outcome {
                let known =
                    skylane_core::Completion::OUTCOMES.contains(&o.as_str()) || o == "in_progress";
                if !known {
                    bail!(
                        "--outcome {o:?}: expected one of {}, in_progress",
                        skylane_core::Completion::OUTCOMES.join(", ")
                    );
                }
            }
            let filter = skylane_telemetry::store::FlightFilter {
                since_unix_ms: time("--since", &since)?,
                until_unix_ms: time("--until", &until)?,
                route,
                drone,
                model_version,
                outcome,
                paths: format == ReportFormat::Text && trend.is_none() && !storage,
            };
            let format = if json { ReportFormat::Json } else { format };
            report(
                fleet.as_deref(),
                &zenoh,
                ReportArgs {
                    state,
                    db,
                    out,
                    filter,
                    format,
                    trend,
                    storage,
                },
            )
        }
        FleetCmd::Up {
            fleet,
            drones,
            stand_in,
            stand_in_samples,
            width,
            height,
            backbone,
        } => up(
            fleet.as_deref(),
            drones,
            stand_in,
            stand_in_samples,
            (width, height),
            backbone.as_deref(),
        ),
        FleetCmd::Bench { what } => skylane_bench::fleet::run(what),
    }
}

fn up(
    fleet: Option<&Path>,
    drones: Option<usize>,
    stand_in: bool,
    stand_in_samples: u64,
    camera: (u32, u32),
    backbone: Option<&str>,
) -> Result<()> {
    let fleet_file = fleet
        .map(Path::to_path_buf)
        .unwrap_or_else(default_fleet_file);
    let f = load_fleet(Some(&fleet_file))?;
    skylane_fleet::certs::check_certs(&f)?;
    let exe = local::exe()?;
    let mut sup = Supervisor::new();
    for spec in local::ground(&f, &exe, &Logs::Inherit) {
        sup.start(spec)?;
    }
    let n = drones.unwrap_or(f.drones.len());
    let flyer = if stand_in {
        Flyer::StandIn {
            samples: stand_in_samples,
        }
    } else {
        Flyer::Drone {
            camera,
            backbone: backbone.map(str::to_string),
        }
    };
    let specs = local::drones(&f, &fleet_file, n, &flyer, &exe)?;
    let flights = local::flights_dir(&f);
    std::fs::create_dir_all(&flights).with_context(|| format!("creating {}", flights.display()))?;
    for spec in specs {
        sup.start(spec)
            .context("start a drone (use --stand-in to fly simulated telemetry instead)")?;
    }
    println!(
        "fleet up: router at {} (mutual TLS, access control from {}), certificates in {}, {} drone(s){}; Ctrl-C stops all",
        f.zenoh.router,
        f.zenoh.router_config.display(),
        f.zenoh.certs.display(),
        n,
        if stand_in { " (stand-ins)" } else { "" }
    );
    let at = |v: &Option<String>, default: &str| {
        let a = v.clone().unwrap_or_else(|| default.to_string());
        (!a.eq_ignore_ascii_case("off")).then_some(a)
    };
    if let Some(h) = at(&f.telemetry.http, skylane_telemetry::defaults::HTTP_ADDR) {
        println!("dashboard: http://{h}/");
    }
    if let Some(x) = at(
        &f.telemetry.foxglove,
        skylane_telemetry::defaults::FOXGLOVE_ADDR,
    ) {
        println!("Foxglove feed: ws://{x}");
    }
    let rt = runtime()?;
    rt.block_on(async {
        loop {
            tokio::select! {
                // Restarts are logged by the supervisor; drones end on their own.
                _ = sup.next_events() => {}
                _ = crate::shutdown_signal() => break,
            }
        }
        println!("stopping the fleet");
        sup.stop_all(
            nix::sys::signal::Signal::SIGTERM,
            skylane_fleet::defaults::STOP_GRACE,
        )
        .await;
        anyhow::Ok(())
    })
}
