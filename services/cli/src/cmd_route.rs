//! `skylane route info|check`.

use anyhow::{Context, Result};
use clap::Subcommand;
use skylane_core::{default_routes_dir, Route};
use std::path::PathBuf;

/// Route subcommands.
#[derive(Debug, Subcommand)]
pub enum RouteCmd {
    /// Print a route's waypoint count, length (m) and Sum of Angle Change (rad).
    Info {
        /// A route name under the routes folder (e.g. `blocks-1`) or a path to a `.toml`.
        route: String,
        /// Print one JSON object: name, waypoints, length_m, sac_rad.
        #[arg(long)]
        json: bool,
        /// The routes folder (default: fleet-config/routes of this repository).
        #[arg(long, env = "SKYLANE_ROUTES_DIR")]
        routes_dir: Option<PathBuf>,
    },
    /// Validate route files; exits non-zero at the first bad one, with the reason.
    Check {
        /// Route files to check.
        #[arg(required = true)]
        files: Vec<PathBuf>,
    },
}

/// Runs a route subcommand.
pub fn run(cmd: RouteCmd) -> Result<()> {
    match cmd {
        RouteCmd::Info {
            route,
            json,
            routes_dir,
        } => {
            let dir = routes_dir.unwrap_or_else(default_routes_dir);
            let r = Route::resolve(&route, &dir)?;
            if json {
                let v = serde_json::json!({
                    "name": r.name,
                    "world": r.world.kind.to_string(),
                    "seed": r.world.seed,
                    "waypoints": r.waypoints.len(),
                    "length_m": r.length_m(),
                    "sac_rad": r.sac_rad(),
                });
                println!("{v}");
            } else {
                println!(
                    "{}: {} world (seed {}), {} waypoints, length {:.2} m, SAC {:.2} rad",
                    r.name,
                    r.world.kind,
                    r.world.seed,
                    r.waypoints.len(),
                    r.length_m(),
                    r.sac_rad()
                );
            }
            Ok(())
        }
        RouteCmd::Check { files } => {
            for f in &files {
                let r = Route::load(f).context("route check failed")?;
                println!(
                    "{}: ok ({} waypoints, {:.2} m, {:.2} rad)",
                    f.display(),
                    r.waypoints.len(),
                    r.length_m(),
                    r.sac_rad()
                );
            }
            Ok(())
        }
    }
}
