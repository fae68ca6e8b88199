//! `skylane-registry`: the registry service binary (systemd runs it; `skylane service
//! registry` runs the same command line). See [`skylane_registry::cli`].

use clap::Parser;

fn main() -> std::process::ExitCode {
    skylane_core::process::service_main(|| {
        skylane_registry::cli::run(skylane_registry::cli::Cli::parse())
    })
}
