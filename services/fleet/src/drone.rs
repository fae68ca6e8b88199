//! A drone's two processes under one supervisor (`skylane drone`): the controller flies;
//! the inference, when it dies, is restarted with backoff while the controller holds its
//! failsafe (hovering, and landing only if the failsafe outlasts
//! `skylane_core::params::FAILSAFE_LAND_AFTER_S`), and the flight resumes on the new
//! process's first answer. The flight is over when the controller exits.

use crate::defaults::{INFERENCE_CRASH_LOOP, RESTART_RESET_AFTER, STOP_GRACE};
use crate::supervisor::{Backoff, Event, ProcessSpec, Restart, Supervisor, SupervisorError};
use nix::sys::signal::Signal;
use std::process::ExitStatus;
use std::time::Instant;

/// How a drone's flight ended.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum DroneEnd {
    /// The controller exited: its status (success: the flight was flown to its end).
    Flown(ExitStatus),
    /// SIGINT or SIGTERM: both processes were stopped.
    Interrupted {
        /// The signal.
        signal: &'static str,
    },
    /// The inference died [`INFERENCE_CRASH_LOOP`] times in a row soon after it started:
    /// both processes were stopped.
    InferenceFailing {
        /// Its last exit.
        status: ExitStatus,
    },
}

/// What happened to the drone's processes.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct DroneRun {
    /// How it ended.
    pub end: DroneEnd,
    /// Times the inference was restarted.
    pub inference_restarts: u32,
}

/// Errors of a drone's supervision.
#[derive(Debug, thiserror::Error)]
pub enum DroneError {
    /// A process did not start.
    #[error(transparent)]
    Supervisor(#[from] SupervisorError),
    /// The signal handlers could not be installed.
    #[error("signal handler: {0}")]
    Signal(std::io::Error),
}

/// Runs `inference` (restarted whenever it dies, unless it keeps dying as it starts) and
/// `controller` (once) until the controller exits or a signal arrives; `on_start` gets both
/// process ids first.
pub async fn fly(
    inference: ProcessSpec,
    controller: ProcessSpec,
    on_start: impl FnOnce(Option<u32>, Option<u32>),
) -> Result<DroneRun, DroneError> {
    use tokio::signal::unix::{signal, SignalKind};
    let mut sigint = signal(SignalKind::interrupt()).map_err(DroneError::Signal)?;
    let mut sigterm = signal(SignalKind::terminate()).map_err(DroneError::Signal)?;
    let mut sup = Supervisor::new();
    let inf = sup.start(inference.restart(Restart::Always(Backoff::default())))?;
    let ctl = sup.start(controller.restart(Restart::Never))?;
    on_start(sup.pid(inf), sup.pid(ctl));
    let mut started = Instant::now();
    let mut quick_deaths = 0u32;
    let end = loop {
        let events = tokio::select! {
            ev = sup.next_events() => ev,
            _ = sigint.recv() => {
                sup.stop_all(Signal::SIGINT, STOP_GRACE).await;
                break DroneEnd::Interrupted { signal: "SIGINT" };
            }
            _ = sigterm.recv() => {
                sup.stop_all(Signal::SIGTERM, STOP_GRACE).await;
                break DroneEnd::Interrupted { signal: "SIGTERM" };
            }
        };
        let mut done = None;
        let mut failing = None;
        for e in events {
            match e {
                Event::Exited { id, status, .. } if id == ctl => done = Some(status),
                Event::Exited {
                    id,
                    status,
                    restart_in,
                    ..
                } if id == inf => {
                    // Deaths soon after a start, in a row: a process that cannot start.
                    quick_deaths = if started.elapsed() < RESTART_RESET_AFTER {
                        quick_deaths + 1
                    } else {
                        0
                    };
                    if quick_deaths >= INFERENCE_CRASH_LOOP {
                        tracing::error!(%status, times = quick_deaths, "the inference died as it started, again: giving up");
                        failing = Some(status);
                    } else {
                        tracing::warn!(
                            %status,
                            restart_in_ms = restart_in.map(|d| d.as_millis() as u64),
                            "inference exited: restarting it; the controller holds its failsafe meanwhile"
                        );
                    }
                }
                Event::Restarted {
                    id, pid, restarts, ..
                } if id == inf => {
                    tracing::warn!(pid, restarts, "inference restarted");
                    started = Instant::now();
                }
                _ => {}
            }
        }
        if let Some(status) = failing {
            sup.stop_all(Signal::SIGTERM, STOP_GRACE).await;
            break DroneEnd::InferenceFailing { status };
        }
        if let Some(st) = done {
            sup.stop(inf, Signal::SIGTERM, STOP_GRACE).await;
            break DroneEnd::Flown(st);
        }
    };
    Ok(DroneRun {
        end,
        inference_restarts: sup.restarts(inf),
    })
}
