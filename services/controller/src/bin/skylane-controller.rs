//! `skylane-controller`: the drone's controller process (`skylane service controller` runs
//! the same command line). See [`skylane_controller::cli`].

use clap::Parser;
use tracing_subscriber::EnvFilter;

fn main() -> std::process::ExitCode {
    skylane_sim::prepare_headless_process();
    tracing_subscriber::fmt()
        .with_env_filter(
            EnvFilter::try_from_env("SKYLANE_LOG").unwrap_or_else(|_| EnvFilter::new("info")),
        )
        .with_writer(std::io::stderr)
        // Colours only on a terminal: logs redirected to files stay plain text.
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .init();
    match skylane_controller::cli::run(skylane_controller::cli::Args::parse()) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}
