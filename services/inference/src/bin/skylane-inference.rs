//! `skylane-inference`: the drone's inference process (`skylane service inference` runs the
//! same command line). See [`skylane_inference::cli`].

use clap::Parser;

fn main() -> std::process::ExitCode {
    skylane_core::process::service_main(|| {
        skylane_inference::cli::run(skylane_inference::cli::Args::parse())
    })
}
