//! `skylane`: the command line of the skylane system.
//!
//! Each subcommand lives in its own module (`cmd_*.rs`) and calls into the library crate
//! that does the work; this file only parses arguments and dispatches.

mod cmd_bench;
mod cmd_certs;
mod cmd_client;
mod cmd_demo;
mod cmd_drone;
mod cmd_eval;
mod cmd_fleet;
mod cmd_fleet_report;
mod cmd_flights;
mod cmd_flywheel;
mod cmd_keys;
mod cmd_model;
mod cmd_registry;
mod cmd_reproduce;
mod cmd_rollout;
mod cmd_route;
mod cmd_sim;

use clap::{Parser, Subcommand};

/// GPS-free route following for drone fleets, from camera images alone.
#[derive(Debug, Parser)]
#[command(name = "skylane", version, about, long_about = None)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// The whole system on built-in defaults, no arguments needed: keys, a small dataset,
    /// an FCNN, publish it, fly three simulated drones, the fleet report (a few minutes).
    Demo(skylane_demo::Settings),
    /// Inspect and validate route files.
    Route {
        #[command(subcommand)]
        cmd: cmd_route::RouteCmd,
    },
    /// The fleet's signing keys.
    Keys {
        #[command(subcommand)]
        cmd: cmd_keys::KeysCmd,
    },
    /// Publish, roll back and list signed per-route models.
    Registry {
        #[command(subcommand)]
        cmd: cmd_registry::RegistryCmd,
    },
    /// Canary rollouts: where each route's candidate stands, an operator's decision.
    Rollout {
        #[command(subcommand)]
        cmd: cmd_rollout::RolloutCmd,
    },
    /// Closed-loop evaluation of a model in the simulator (Table 2 metrics, baselines, plot).
    Eval(cmd_eval::EvalArgs),
    /// The paper's experiment end to end: collect, train, evaluate, write docs/results.md.
    Reproduce(cmd_reproduce::ReproduceArgs),
    /// Fly one simulated drone: inference and controller processes over iceoryx2.
    Drone(cmd_drone::DroneArgs),
    /// Fly a route's navigation envelope in the simulator and record an MCAP dataset.
    Collect(cmd_sim::CollectArgs),
    /// Render one simulator frame of a route's world to an image.
    Render(cmd_sim::RenderArgs),
    /// The simulator as something else: `skylane sim vehicle` (a MAVLink vehicle).
    Sim {
        /// What to run.
        #[command(subcommand)]
        cmd: cmd_sim::SimCmd,
    },
    /// Benchmarks (figures and ratios against a baseline of the same run).
    Bench {
        #[command(subcommand)]
        cmd: cmd_bench::BenchCmd,
    },
    /// Backbone weights in the local model store.
    Backbone {
        #[command(subcommand)]
        cmd: cmd_model::BackboneCmd,
    },
    /// Train a regressor head on a dataset's cached backbone features.
    Train(cmd_model::TrainArgs),
    /// Datasets from flight logs: `skylane dataset from-flights`.
    Dataset {
        #[command(subcommand)]
        cmd: cmd_flights::DatasetCmd,
    },
    /// A drone's flight logs: `skylane flights upload`.
    Flights {
        #[command(subcommand)]
        cmd: cmd_flights::FlightsCmd,
    },
    /// Teach a route's model from its own flights: fly, label, retrain, evaluate, repeat.
    Flywheel(cmd_flywheel::FlywheelArgs),
    /// Open-loop errors of a model on a dataset: legs against turns, the optimal path.
    Score(cmd_model::ScoreArgs),
    /// Fleet report, local fleet, fleet benchmarks.
    Fleet {
        #[command(subcommand)]
        cmd: cmd_fleet::FleetCmd,
    },
    /// The fleet's certificates (mutual TLS) and the router's access control, from fleet.toml.
    Certs {
        #[command(subcommand)]
        cmd: cmd_certs::CertsCmd,
    },
    /// The fleet's Zenoh router: a router-mode session from a router config file (what
    /// `zenohd -c FILE` runs), until Ctrl-C.
    Router(skylane_zenoh::router::RouterArgs),
    /// Runs one of skylane's services in this process: what `skylane drone`, `fleet up` and
    /// `demo` start (the same command lines as the stand-alone service binaries).
    #[command(hide = true)]
    Service {
        #[command(subcommand)]
        cmd: ServiceCmd,
    },
}

/// The services `skylane service` runs.
#[derive(Debug, Subcommand)]
enum ServiceCmd {
    /// `skylane-registry`.
    Registry {
        #[command(subcommand)]
        cmd: skylane_registry::cli::Cmd,
    },
    /// `skylane-telemetry`.
    Telemetry {
        #[command(subcommand)]
        cmd: skylane_telemetry::cli::Cmd,
    },
    /// `skylane-inference`.
    Inference(skylane_inference::cli::Args),
    /// `skylane-controller`.
    Controller(skylane_controller::cli::Args),
}

pub use skylane_core::process::shutdown_signal;

fn main() -> std::process::ExitCode {
    skylane_core::process::quiet_on_closed_stdout();
    skylane_sim::prepare_headless_process();
    let cli = Cli::parse();
    // Services log what they do, as their own binaries do; commands only what goes wrong.
    let level = match cli.command {
        Command::Service { .. } | Command::Router(_) => "info",
        _ => "warn",
    };
    skylane_core::process::init_logging(level);
    let result = match cli.command {
        Command::Demo(a) => cmd_demo::run(a),
        Command::Route { cmd } => cmd_route::run(cmd),
        Command::Backbone { cmd } => cmd_model::run_backbone(cmd),
        Command::Train(a) => cmd_model::run_train(a),
        Command::Dataset { cmd } => cmd_flights::run(cmd),
        Command::Flights { cmd } => cmd_flights::run_flights(cmd),
        Command::Flywheel(a) => cmd_flywheel::run(a),
        Command::Score(a) => cmd_model::run_score(a),
        Command::Keys { cmd } => cmd_keys::run_keys(cmd),
        Command::Registry { cmd } => cmd_registry::run_registry(cmd),
        Command::Rollout { cmd } => cmd_rollout::run(cmd),
        Command::Fleet { cmd } => cmd_fleet::run_fleet(cmd),
        Command::Drone(a) => cmd_drone::run(a),
        Command::Eval(a) => cmd_eval::run(a),
        Command::Reproduce(a) => cmd_reproduce::run(a),
        Command::Bench { cmd } => cmd_bench::run(cmd),
        Command::Collect(a) => cmd_sim::run_collect(a),
        Command::Render(a) => cmd_sim::run_render(a),
        Command::Sim { cmd } => cmd_sim::run_sim(cmd),
        Command::Certs { cmd } => cmd_certs::run(cmd),
        Command::Router(a) => cmd_certs::run_router(a),
        Command::Service { cmd } => match cmd {
            ServiceCmd::Registry { cmd } => {
                skylane_registry::cli::run(skylane_registry::cli::Cli { cmd })
            }
            ServiceCmd::Telemetry { cmd } => {
                skylane_telemetry::cli::run(skylane_telemetry::cli::Cli { cmd })
            }
            ServiceCmd::Inference(a) => skylane_inference::cli::run(a),
            ServiceCmd::Controller(a) => skylane_controller::cli::run(a),
        },
    };
    skylane_core::process::exit_code(result)
}
