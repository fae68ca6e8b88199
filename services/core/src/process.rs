//! What every skylane executable does around its command line: logs with `tracing` to
//! standard error (level from `$SKYLANE_LOG`, else the given default; colours only on a
//! terminal), turns the command's result into the exit code, printing the error chain, and
//! tells a long-running service when to stop ([`shutdown_signal`]).

use std::process::ExitCode;
use tracing_subscriber::EnvFilter;

/// Environment variable that sets the log filter (`tracing_subscriber` syntax).
pub const LOG_ENV: &str = "SKYLANE_LOG";

/// Installs the process's logger: `$SKYLANE_LOG`, else `default_level`, to standard error.
pub fn init_logging(default_level: &str) {
    tracing_subscriber::fmt()
        .with_env_filter(
            EnvFilter::try_from_env(LOG_ENV).unwrap_or_else(|_| EnvFilter::new(default_level)),
        )
        .with_writer(std::io::stderr)
        // Colours only on a terminal: logs redirected to files stay plain text.
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .init();
}

/// The exit code of a command's result; an error is printed with its whole chain
/// (`{:#}`, as `anyhow` writes it).
pub fn exit_code<E: std::fmt::Display>(result: Result<(), E>) -> ExitCode {
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

/// A service binary's `main`: logging at `info`, then `run`, then its exit code.
pub fn service_main<E: std::fmt::Display>(run: impl FnOnce() -> Result<(), E>) -> ExitCode {
    init_logging("info");
    exit_code(run())
}

/// Resolves on Ctrl-C (SIGINT) or SIGTERM, whichever comes first (Ctrl-C alone where
/// SIGTERM cannot be watched).
pub async fn shutdown_signal() {
    use tokio::signal::unix::{signal, SignalKind};
    if let Ok(mut term) = signal(SignalKind::terminate()) {
        tokio::select! {
            _ = tokio::signal::ctrl_c() => {}
            _ = term.recv() => {}
        }
        return;
    }
    let _ = tokio::signal::ctrl_c().await;
}
