//! Every number that defines how skylane supervises its processes, in one place.

use std::time::Duration;

/// How often the supervisor looks at its children (exits, restarts due).
pub const POLL_PERIOD: Duration = Duration::from_millis(50);
/// First wait before restarting a process that died.
pub const RESTART_INITIAL: Duration = Duration::from_millis(200);
/// Longest wait between two restarts (the wait doubles from [`RESTART_INITIAL`]). Well below
/// the failsafe's landing limit (`skylane_core::params::FAILSAFE_LAND_AFTER_S`, 10 s), so a
/// drone's inference that comes back is back before the drone lands.
pub const RESTART_MAX: Duration = Duration::from_secs(3);
/// A process that ran this long before it died is restarted after [`RESTART_INITIAL`] again.
pub const RESTART_RESET_AFTER: Duration = Duration::from_secs(30);
/// How long a process gets to stop after SIGINT/SIGTERM before it is killed.
pub const STOP_GRACE: Duration = Duration::from_secs(10);
/// A drone's inference that dies this many times in a row, each time before it ran
/// [`RESTART_RESET_AFTER`], is not restarted again: it cannot start (a model that does not
/// load, a missing folder), and the drone gives up instead of hovering in failsafe until it
/// lands.
pub const INFERENCE_CRASH_LOOP: u32 = 3;
