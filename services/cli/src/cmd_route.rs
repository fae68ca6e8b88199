//! `skylane route info|check|new`.

use anyhow::{Context, Result};
use clap::Subcommand;
use skylane_core::{default_routes_dir, Route, WorldKind, WorldSpec};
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
    /// Make a fresh random route (a few legs of tens of metres, turns of 30–120°, never
    /// crossing itself) from a seed, to check a setting on a route it was not chosen on.
    New {
        /// The route's name (default: `fresh-<world>-<seed>`).
        #[arg(long)]
        name: Option<String>,
        /// The world kind.
        #[arg(long, value_enum, default_value = "blocks")]
        world: WorldArg,
        /// Seed of the route and of its world.
        #[arg(long)]
        seed: u64,
        /// Number of legs.
        #[arg(long, default_value_t = skylane_sim::route_gen::RouteGenParams::default().legs)]
        legs: usize,
        /// The route file to write (refuses to overwrite one).
        #[arg(long)]
        out: PathBuf,
    },
}

/// World kinds on the command line.
#[derive(Debug, Clone, Copy, clap::ValueEnum)]
pub enum WorldArg {
    /// Abstract coloured boxes on a flat floor.
    Blocks,
    /// Terrain, lakes, trees, boulders and cabins.
    Landscape,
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
        RouteCmd::New {
            name,
            world,
            seed,
            legs,
            out,
        } => {
            let kind = match world {
                WorldArg::Blocks => WorldKind::Blocks,
                WorldArg::Landscape => WorldKind::Landscape,
            };
            let name = name.unwrap_or_else(|| format!("fresh-{kind}-{seed}"));
            let params = skylane_sim::route_gen::RouteGenParams {
                legs,
                ..Default::default()
            };
            let r = skylane_sim::route_gen::random_route(
                &name,
                WorldSpec { kind, seed },
                seed,
                &params,
            )?;
            if out.exists() {
                anyhow::bail!("{} exists: not overwriting it", out.display());
            }
            std::fs::write(
                &out,
                format!(
                    "# Made by `skylane route new --world {kind} --seed {seed} --legs {legs}`.\n{}",
                    r.to_toml()
                ),
            )
            .with_context(|| format!("writing {}", out.display()))?;
            println!(
                "{}: {} waypoints, length {:.2} m, SAC {:.2} rad -> {}",
                r.name,
                r.waypoints.len(),
                r.length_m(),
                r.sac_rad(),
                out.display()
            );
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
