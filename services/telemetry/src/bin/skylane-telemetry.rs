//! `skylane-telemetry`: the fleet telemetry service binary (systemd runs it; `skylane
//! service telemetry` runs the same command line). See [`skylane_telemetry::cli`].

use clap::Parser;

fn main() -> std::process::ExitCode {
    skylane_core::process::service_main(|| {
        skylane_telemetry::cli::run(skylane_telemetry::cli::Cli::parse())
    })
}
