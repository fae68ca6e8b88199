//! `skylane-controller`: the drone's controller process (`skylane service controller` runs
//! the same command line). See [`skylane_controller::cli`].

use clap::Parser;

fn main() -> std::process::ExitCode {
    skylane_sim::prepare_headless_process();
    skylane_core::process::service_main(|| {
        skylane_controller::cli::run(skylane_controller::cli::Args::parse())
    })
}
