//! `skylane`: the command line of the skylane system.
//!
//! Each subcommand lives in its own module (`cmd_*.rs`) and calls into the library crate
//! that does the work; this file only parses arguments and dispatches.

mod cmd_fleet;
mod cmd_route;

use clap::{Parser, Subcommand};
use tracing_subscriber::EnvFilter;

/// GPS-free route following for drone fleets, from camera images alone.
#[derive(Debug, Parser)]
#[command(name = "skylane", version, about, long_about = None)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Inspect and validate route files.
    Route {
        #[command(subcommand)]
        cmd: cmd_route::RouteCmd,
    },
    /// The fleet's signing keys.
    Keys {
        #[command(subcommand)]
        cmd: cmd_fleet::KeysCmd,
    },
    /// Publish, roll back and list signed per-route models.
    Registry {
        #[command(subcommand)]
        cmd: cmd_fleet::RegistryCmd,
    },
    /// Fleet report, local fleet, fleet benchmarks.
    Fleet {
        #[command(subcommand)]
        cmd: cmd_fleet::FleetCmd,
    },
}

fn main() -> std::process::ExitCode {
    tracing_subscriber::fmt()
        .with_env_filter(
            EnvFilter::try_from_env("SKYLANE_LOG").unwrap_or_else(|_| EnvFilter::new("warn")),
        )
        .with_writer(std::io::stderr)
        .init();
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Route { cmd } => cmd_route::run(cmd),
        Command::Keys { cmd } => cmd_fleet::run_keys(cmd),
        Command::Registry { cmd } => cmd_fleet::run_registry(cmd),
        Command::Fleet { cmd } => cmd_fleet::run_fleet(cmd),
    };
    match result {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}
