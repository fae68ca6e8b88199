//! skylane's demo scenarios: the whole system on built-in defaults, in a few minutes on a
//! laptop's CPU (`skylane demo`), the canary rollout (`skylane demo --rollout`) and one turn
//! of the flywheel gated by the canary (`skylane demo --flywheel`).
//!
//! The scenarios share their first four steps ([`prepare`]):
//!
//! 1. the fleet's keys — an offline root key and a signing key it lists (in the work
//!    folder, never inside a repository);
//! 2. a small dataset on a short route of the Blocks world (the first corner of blocks-1:
//!    20 m north, then 12 m east) — the optimal path and a few envelope paths;
//! 3. an FCNN head trained on frozen VGG-16 features (`skylane_models::pipeline`);
//! 4. the model published to a registry store, signed.
//!
//! Then [`flights::run`] issues the fleet's certificates (a CA, one per identity),
//! generates the router's access control from the demo's fleet.toml, starts the router,
//! the registry and telemetry services and three simulated drones as real processes, every
//! link over mutual TLS through the router, and prints the fleet report and where the JSON,
//! Markdown and route plot are; [`rollout::run`] flies a canary rollout on the same ground
//! instead, and [`rollout::run_flywheel`] a canary of model A retrained on its own flights
//! ([`prepare::turn_flywheel`], crate `skylane-flywheel`). Before the drones take off the operator's dashboard (`http://`) and the
//! Foxglove feed (`ws://`) are printed; both stay up to the end of the flights, and with
//! `--keep-running S` for S seconds after the report.
//!
//! Everything is written under the work folder (default: a fresh folder in the system's
//! temporary directory); backbone features are cached in the model store as usual. Every
//! process is the calling executable (`skylane router`, `skylane service …`, `skylane
//! drone`): nothing else is built. The steps announce themselves through a [`Progress`];
//! the figures and the report go to standard output.

pub mod flights;
mod ground;
pub mod prepare;
pub mod rollout;

use anyhow::Result;
use std::path::PathBuf;
use std::time::Duration;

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
/// The drones' failsafe timeout, milliseconds: generous, the clock is lock-step.
pub const LOCK_STEP_COMMAND_TIMEOUT_MS: u64 = 10_000;
/// How long a query to a ground service waits.
const QUERY_WAIT: Duration = Duration::from_secs(3);
/// The steps of either scenario.
pub const STEPS: usize = 6;

/// `skylane demo`: what either scenario runs with.
#[derive(Debug, Clone, clap::Args)]
pub struct Settings {
    /// Work folder (default: a new `skylane-demo-<time>` folder in the temporary directory).
    /// Keys are made elsewhere (a temporary folder) when it is inside a git repository.
    #[arg(long)]
    pub work: Option<PathBuf>,
    /// Simulated drones to fly (default 3; 4 with --rollout or --flywheel).
    #[arg(long)]
    pub drones: Option<usize>,
    /// Fly a canary rollout instead of one flight per drone: model A stable on every
    /// drone, a poor model B as a canary on one drone (rolled back on its first failed
    /// flight), a good model C as a canary on half the drones (promoted after the gate's
    /// completed flights); prints each decision and writes rollout.json.
    #[arg(long, conflicts_with = "flywheel")]
    pub rollout: bool,
    /// One turn of the flywheel instead: model A flies the demo route from random starts in
    /// the simulator, the states it visited are labelled from their poses and A is retrained
    /// on them beside its envelope (model A'), then A' goes out as a canary on half the
    /// drones and the gate promotes it or rolls it back on its live flights; prints the
    /// iteration's figures and each decision, writes flywheel/flywheel.json and rollout.json.
    #[arg(long)]
    pub flywheel: bool,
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

impl Settings {
    /// Drones to fly: `--drones`, else 3 (4 with `--rollout` or `--flywheel`); checked for
    /// the scenario.
    pub fn drones(&self) -> Result<usize> {
        let canary = self.rollout || self.flywheel;
        let n = self.drones.unwrap_or(if canary { 4 } else { 3 });
        if n == 0 {
            anyhow::bail!("--drones must be at least 1");
        }
        if canary && n < 2 {
            anyhow::bail!(
                "--{} needs at least 2 drones (a canary and the others)",
                if self.rollout { "rollout" } else { "flywheel" }
            );
        }
        Ok(n)
    }
}

/// Where a scenario tells what it is doing.
pub trait Progress {
    /// Step `n` of [`STEPS`] begins.
    fn step(&self, n: usize, what: &str);
    /// A line about the current step.
    fn note(&self, line: &str);
}

/// [`Progress`] on standard error, as `skylane demo` prints it.
#[derive(Debug, Clone, Copy, Default)]
pub struct Stderr;

impl Progress for Stderr {
    fn step(&self, n: usize, what: &str) {
        eprintln!("\n[{n}/{STEPS}] {what}");
    }
    fn note(&self, line: &str) {
        eprintln!("{line}");
    }
}

/// Runs the scenario `s` asks for: the rollout with `--rollout`, the flywheel with
/// `--flywheel`, else the flights.
pub fn run(s: &Settings, progress: &dyn Progress) -> Result<()> {
    if s.rollout {
        rollout::run(s, progress)
    } else if s.flywheel {
        rollout::run_flywheel(s, progress)
    } else {
        flights::run(s, progress)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    #[derive(Parser)]
    struct Cli {
        #[command(flatten)]
        s: Settings,
    }

    #[test]
    fn drones_default_per_scenario_and_are_checked() {
        let s =
            |args: &[&str]| Cli::parse_from(std::iter::once("demo").chain(args.iter().copied())).s;
        assert_eq!(s(&[]).drones().expect("3"), 3);
        assert_eq!(s(&["--rollout"]).drones().expect("4"), 4);
        assert!(s(&["--drones", "0"]).drones().is_err());
        assert!(s(&["--rollout", "--drones", "1"]).drones().is_err());
        assert_eq!(s(&["--drones", "2", "--rollout"]).drones().expect("2"), 2);
        assert_eq!(s(&["--flywheel"]).drones().expect("4"), 4);
        let e = s(&["--flywheel", "--drones", "1"]).drones().expect_err("1");
        assert!(e.to_string().contains("--flywheel"), "{e}");
        let both = Cli::try_parse_from(["demo", "--rollout", "--flywheel"]);
        assert!(both.is_err(), "one scenario at a time");
    }

    #[test]
    fn the_demo_route_is_a_route() {
        let r = skylane_core::Route::from_toml_str(ROUTE_TOML, std::path::Path::new("demo.toml"))
            .expect("the demo route parses");
        assert_eq!(r.name, ROUTE_NAME);
    }
}
