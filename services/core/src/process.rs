//! What every skylane executable does around its command line: logs with `tracing` to
//! standard error (level from `$SKYLANE_LOG`, else the given default; colours only on a
//! terminal), turns the command's result into the exit code, printing the error chain, and
//! tells a long-running service when to stop ([`shutdown_signal`]). A reader that goes away
//! (`skylane ... | head`) ends the command quietly ([`quiet_on_closed_stdout`]).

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

/// Exit status of a command whose standard output was closed under it: 128 + SIGPIPE, what a
/// shell reports for a Unix tool killed by the signal.
pub const CLOSED_STDOUT_EXIT: i32 = 141;

/// Makes `println!` on a closed standard output (the reader of a pipe gone, as after
/// `skylane ... | head`) end the process quietly with [`CLOSED_STDOUT_EXIT`] instead of a panic
/// message. The process keeps ignoring SIGPIPE (Rust's default), so a socket closed by a peer
/// stays an error a service handles, never a signal that kills it; every other panic reaches
/// the previous hook unchanged.
pub fn quiet_on_closed_stdout() {
    let previous = std::panic::take_hook();
    std::panic::set_hook(Box::new(move |info| {
        let payload = info.payload();
        let message = payload
            .downcast_ref::<String>()
            .map(String::as_str)
            .or_else(|| payload.downcast_ref::<&str>().copied())
            .unwrap_or("");
        if is_closed_stdout_panic(message) {
            std::process::exit(CLOSED_STDOUT_EXIT);
        }
        previous(info)
    }));
}

/// Whether a panic message is the standard library's for printing to a closed stdout.
fn is_closed_stdout_panic(message: &str) -> bool {
    // The standard library writes `failed printing to stdout: {io::Error}`; EPIPE's text is
    // "Broken pipe" (Rust does not localise strerror).
    message.starts_with("failed printing to stdout") && message.contains("Broken pipe")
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
    quiet_on_closed_stdout();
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_the_closed_stdout_panic_is_quiet() {
        // EPIPE as the standard library formats it on Linux.
        let broken = std::io::Error::from_raw_os_error(32);
        assert!(is_closed_stdout_panic(&format!(
            "failed printing to stdout: {broken}"
        )));
        assert!(!is_closed_stdout_panic(&format!(
            "failed printing to stderr: {broken}"
        )));
        assert!(!is_closed_stdout_panic(
            "failed printing to stdout: No space left on device (os error 28)"
        ));
        assert!(!is_closed_stdout_panic("index out of bounds"));
    }
}
