//! One process supervisor for everything skylane starts: a drone's inference and controller,
//! the local fleet's router and ground services, the demo's drones.
//!
//! Each child has a [`Restart`] policy. [`Restart::Never`]: its exit is an event for the
//! caller (a controller whose flight is over). [`Restart::Always`]: whenever it exits while
//! the supervisor still wants it, it is started again after a [`Backoff`] — the first wait
//! short, doubling up to a limit, back to the first after a long enough run — so a process
//! that dies at once does not spin, and one that died after hours is back at once. The
//! supervisor polls its children every [`crate::defaults::POLL_PERIOD`] (no threads, no
//! signal handlers of its own) and reports what happened as [`Event`]s; [`Supervisor::stop`]
//! and [`Supervisor::stop_all`] send a signal, wait a grace period, then kill. Dropping the
//! supervisor stops every child, and a supervisor killed outright takes its children with it:
//! each gets `SIGTERM` from the kernel when the process that started it dies.

use crate::defaults::{POLL_PERIOD, RESTART_INITIAL, RESTART_MAX, RESTART_RESET_AFTER};
use nix::sys::signal::Signal;
use std::ffi::OsString;
use std::path::PathBuf;
use std::process::{Child, Command, ExitStatus, Stdio};
use std::time::{Duration, Instant};

/// Errors of the supervisor.
#[derive(Debug, thiserror::Error)]
pub enum SupervisorError {
    /// A process did not start.
    #[error("starting {name} ({program}): {source}")]
    Spawn {
        /// The process's name.
        name: String,
        /// Its program.
        program: PathBuf,
        /// The error.
        source: std::io::Error,
    },
    /// A log file could not be opened.
    #[error("log file {path}: {source}")]
    Log {
        /// The file.
        path: PathBuf,
        /// The error.
        source: std::io::Error,
    },
}

/// Waits before restarts.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Backoff {
    /// The first wait.
    pub initial: Duration,
    /// The longest wait.
    pub max: Duration,
    /// A run at least this long resets the wait to `initial`.
    pub reset_after: Duration,
}

impl Default for Backoff {
    fn default() -> Self {
        Self {
            initial: RESTART_INITIAL,
            max: RESTART_MAX,
            reset_after: RESTART_RESET_AFTER,
        }
    }
}

impl Backoff {
    /// The wait before restart number `n` (0 = the first restart after a reset).
    pub fn delay(&self, n: u32) -> Duration {
        let f = 1u32.checked_shl(n.min(30)).unwrap_or(u32::MAX);
        self.initial.saturating_mul(f).min(self.max)
    }
}

/// What happens when a child exits.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Restart {
    /// Nothing: its exit is reported.
    Never,
    /// It is started again after the backoff, until stopped.
    Always(Backoff),
}

/// Where a child's output goes.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Output {
    /// The supervisor's own.
    Inherit,
    /// Nowhere.
    Null,
    /// Appended to a file (a restarted child goes on in the same file).
    Append(PathBuf),
    /// A pipe the caller reads ([`Supervisor::take_stdout`]; standard output only).
    Pipe,
}

impl Output {
    fn stdio(&self) -> Result<Stdio, SupervisorError> {
        Ok(match self {
            Output::Inherit => Stdio::inherit(),
            Output::Null => Stdio::null(),
            Output::Pipe => Stdio::piped(),
            Output::Append(p) => Stdio::from(
                std::fs::OpenOptions::new()
                    .create(true)
                    .append(true)
                    .open(p)
                    .map_err(|source| SupervisorError::Log {
                        path: p.clone(),
                        source,
                    })?,
            ),
        })
    }
}

/// A process to run.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ProcessSpec {
    /// Its name in logs and events.
    pub name: String,
    /// The program.
    pub program: PathBuf,
    /// Its arguments.
    pub args: Vec<OsString>,
    /// Environment variables to set.
    pub env: Vec<(OsString, OsString)>,
    /// Its standard output.
    pub stdout: Output,
    /// Its standard error.
    pub stderr: Output,
    /// The restart policy.
    pub restart: Restart,
}

impl ProcessSpec {
    /// `program` with no arguments, output inherited, never restarted.
    pub fn new(name: &str, program: impl Into<PathBuf>) -> Self {
        Self {
            name: name.to_string(),
            program: program.into(),
            args: Vec::new(),
            env: Vec::new(),
            stdout: Output::Inherit,
            stderr: Output::Inherit,
            restart: Restart::Never,
        }
    }

    /// Adds an argument.
    pub fn arg(mut self, a: impl Into<OsString>) -> Self {
        self.args.push(a.into());
        self
    }

    /// Adds arguments.
    pub fn args<I, S>(mut self, a: I) -> Self
    where
        I: IntoIterator<Item = S>,
        S: Into<OsString>,
    {
        self.args.extend(a.into_iter().map(Into::into));
        self
    }

    /// Sets an environment variable.
    pub fn env(mut self, k: impl Into<OsString>, v: impl Into<OsString>) -> Self {
        self.env.push((k.into(), v.into()));
        self
    }

    /// Sets where standard output goes.
    pub fn stdout(mut self, o: Output) -> Self {
        self.stdout = o;
        self
    }

    /// Sets where standard error goes.
    pub fn stderr(mut self, o: Output) -> Self {
        self.stderr = o;
        self
    }

    /// Sets the restart policy.
    pub fn restart(mut self, r: Restart) -> Self {
        self.restart = r;
        self
    }

    fn spawn(&self) -> Result<Child, SupervisorError> {
        let mut c = Command::new(&self.program);
        c.args(&self.args)
            .envs(self.env.iter().map(|(k, v)| (k, v)))
            .stdin(Stdio::null())
            .stdout(self.stdout.stdio()?)
            .stderr(self.stderr.stdio()?);
        die_with_parent(&mut c);
        c.spawn().map_err(|source| SupervisorError::Spawn {
            name: self.name.clone(),
            program: self.program.clone(),
            source,
        })
    }
}

/// A child of a [`Supervisor`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct ProcId(usize);

/// What the supervisor saw.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Event {
    /// A child exited.
    Exited {
        /// Which.
        id: ProcId,
        /// Its name.
        name: String,
        /// How.
        status: ExitStatus,
        /// When it will be started again (restarted children).
        restart_in: Option<Duration>,
    },
    /// A child was started again.
    Restarted {
        /// Which.
        id: ProcId,
        /// Its name.
        name: String,
        /// Its new process id.
        pid: u32,
        /// Restarts so far.
        restarts: u32,
    },
    /// A restart failed; it is tried again.
    RestartFailed {
        /// Which.
        id: ProcId,
        /// Its name.
        name: String,
        /// Why.
        error: String,
        /// When it is tried again.
        retry_in: Duration,
    },
}

#[derive(Debug)]
struct Supervised {
    spec: ProcessSpec,
    child: Option<Child>,
    started: Instant,
    /// Restarts in a row (reset by a long run), for the backoff.
    streak: u32,
    /// Restarts in all.
    restarts: u32,
    next_start: Option<Instant>,
    last_status: Option<ExitStatus>,
    wanted: bool,
}

/// Makes the child get `SIGTERM` when the process starting it dies, however it dies: a
/// drone killed with `SIGKILL` cannot stop its inference, so the kernel does.
///
/// The signal follows the thread that forked the child; the supervisor's threads are the
/// main thread or a runtime's workers, which live as long as the process. A parent that
/// died before the child asked for the signal is caught by the parent-pid check.
#[allow(unsafe_code)]
fn die_with_parent(c: &mut Command) {
    use std::os::unix::process::CommandExt;
    let parent = nix::unistd::getpid();
    // SAFETY: the closure runs in the forked child before exec and calls only prctl(2) and
    // getppid(2), both async-signal-safe; it allocates nothing and takes no lock.
    unsafe {
        c.pre_exec(move || {
            nix::sys::prctl::set_pdeathsig(Signal::SIGTERM)?;
            if nix::unistd::getppid() != parent {
                // The supervisor died while starting this child: do not run orphaned.
                return Err(nix::errno::Errno::ESRCH.into());
            }
            Ok(())
        });
    }
}

fn kill(child: &Child, sig: Signal) {
    if let Ok(pid) = i32::try_from(child.id()) {
        let _ = nix::sys::signal::kill(nix::unistd::Pid::from_raw(pid), sig);
    }
}

/// Supervises child processes (see the module docs).
#[derive(Debug, Default)]
pub struct Supervisor {
    procs: Vec<Supervised>,
}

impl Supervisor {
    /// A supervisor with no children.
    pub fn new() -> Self {
        Self::default()
    }

    /// Starts `spec` now.
    pub fn start(&mut self, spec: ProcessSpec) -> Result<ProcId, SupervisorError> {
        let child = spec.spawn()?;
        tracing::info!(name = %spec.name, pid = child.id(), "started");
        self.procs.push(Supervised {
            spec,
            child: Some(child),
            started: Instant::now(),
            streak: 0,
            restarts: 0,
            next_start: None,
            last_status: None,
            wanted: true,
        });
        Ok(ProcId(self.procs.len() - 1))
    }

    /// The child's name.
    pub fn name(&self, id: ProcId) -> &str {
        self.procs.get(id.0).map_or("", |p| p.spec.name.as_str())
    }

    /// The child's process id while it runs.
    pub fn pid(&self, id: ProcId) -> Option<u32> {
        self.procs
            .get(id.0)
            .and_then(|p| p.child.as_ref())
            .map(Child::id)
    }

    /// How the child last exited.
    pub fn status(&self, id: ProcId) -> Option<ExitStatus> {
        self.procs.get(id.0).and_then(|p| p.last_status)
    }

    /// The read end of the child's standard output when it is [`Output::Pipe`] (once).
    pub fn take_stdout(&mut self, id: ProcId) -> Option<std::process::ChildStdout> {
        self.procs
            .get_mut(id.0)
            .and_then(|p| p.child.as_mut())
            .and_then(|c| c.stdout.take())
    }

    /// Times the child was restarted.
    pub fn restarts(&self, id: ProcId) -> u32 {
        self.procs.get(id.0).map_or(0, |p| p.restarts)
    }

    /// Looks at every child once: reaps exits, restarts what is due. Never blocks.
    pub fn poll(&mut self) -> Vec<Event> {
        let now = Instant::now();
        let mut events = Vec::new();
        for (i, p) in self.procs.iter_mut().enumerate() {
            let id = ProcId(i);
            if let Some(c) = p.child.as_mut() {
                match c.try_wait() {
                    Ok(Some(status)) => {
                        p.child = None;
                        p.last_status = Some(status);
                        let restart_in = match (p.spec.restart, p.wanted) {
                            (Restart::Always(b), true) => {
                                if now.duration_since(p.started) >= b.reset_after {
                                    p.streak = 0;
                                }
                                let d = b.delay(p.streak);
                                p.next_start = Some(now + d);
                                Some(d)
                            }
                            _ => None,
                        };
                        match restart_in {
                            Some(d) => {
                                tracing::warn!(name = %p.spec.name, %status, restart_in_ms = d.as_millis() as u64, "exited; restarting")
                            }
                            None => tracing::info!(name = %p.spec.name, %status, "exited"),
                        }
                        events.push(Event::Exited {
                            id,
                            name: p.spec.name.clone(),
                            status,
                            restart_in,
                        });
                    }
                    Ok(None) => {}
                    Err(e) => tracing::warn!(name = %p.spec.name, error = %e, "cannot wait for it"),
                }
            }
            if p.child.is_none() && p.wanted && p.next_start.is_some_and(|t| t <= now) {
                let Restart::Always(b) = p.spec.restart else {
                    p.next_start = None;
                    continue;
                };
                match p.spec.spawn() {
                    Ok(c) => {
                        p.streak = p.streak.saturating_add(1);
                        p.restarts = p.restarts.saturating_add(1);
                        p.started = now;
                        p.next_start = None;
                        tracing::info!(name = %p.spec.name, pid = c.id(), restarts = p.restarts, "restarted");
                        events.push(Event::Restarted {
                            id,
                            name: p.spec.name.clone(),
                            pid: c.id(),
                            restarts: p.restarts,
                        });
                        p.child = Some(c);
                    }
                    Err(e) => {
                        p.streak = p.streak.saturating_add(1);
                        let d = b.delay(p.streak);
                        p.next_start = Some(now + d);
                        tracing::warn!(name = %p.spec.name, error = %e, "restart failed");
                        events.push(Event::RestartFailed {
                            id,
                            name: p.spec.name.clone(),
                            error: e.to_string(),
                            retry_in: d,
                        });
                    }
                }
            }
        }
        events
    }

    /// Waits until something happens (polling every [`POLL_PERIOD`]).
    pub async fn next_events(&mut self) -> Vec<Event> {
        loop {
            let ev = self.poll();
            if !ev.is_empty() {
                return ev;
            }
            tokio::time::sleep(POLL_PERIOD).await;
        }
    }

    /// [`Self::next_events`] for callers without an async runtime: waits at most `timeout`.
    pub fn wait_events(&mut self, timeout: Duration) -> Vec<Event> {
        let until = Instant::now() + timeout;
        loop {
            let ev = self.poll();
            if !ev.is_empty() || Instant::now() >= until {
                return ev;
            }
            std::thread::sleep(POLL_PERIOD.min(until.saturating_duration_since(Instant::now())));
        }
    }

    /// Stops one child (no more restarts): `sig`, then a kill after `grace`.
    pub async fn stop(&mut self, id: ProcId, sig: Signal, grace: Duration) -> Option<ExitStatus> {
        self.stop_ids(&[id], sig, grace).await;
        self.status(id)
    }

    /// Stops every child, the last started first in the signal order, all in `grace`.
    pub async fn stop_all(&mut self, sig: Signal, grace: Duration) {
        let ids: Vec<ProcId> = (0..self.procs.len()).rev().map(ProcId).collect();
        self.stop_ids(&ids, sig, grace).await;
    }

    async fn stop_ids(&mut self, ids: &[ProcId], sig: Signal, grace: Duration) {
        let until = self.signal_ids(ids, sig);
        let until = until + grace;
        while self.reap(ids) && Instant::now() < until {
            tokio::time::sleep(POLL_PERIOD).await;
        }
        self.kill_ids(ids);
    }

    /// [`Self::stop_all`] without an async runtime.
    pub fn stop_all_blocking(&mut self, sig: Signal, grace: Duration) {
        let ids: Vec<ProcId> = (0..self.procs.len()).rev().map(ProcId).collect();
        self.stop_ids_blocking(&ids, sig, grace);
    }

    /// Stops `ids` (no more restarts) without an async runtime: `sig`, then a kill after
    /// `grace`.
    pub fn stop_ids_blocking(&mut self, ids: &[ProcId], sig: Signal, grace: Duration) {
        let until = self.signal_ids(ids, sig) + grace;
        while self.reap(ids) && Instant::now() < until {
            std::thread::sleep(POLL_PERIOD);
        }
        self.kill_ids(ids);
    }

    /// Marks `ids` unwanted and signals those running; returns now.
    fn signal_ids(&mut self, ids: &[ProcId], sig: Signal) -> Instant {
        for id in ids {
            if let Some(p) = self.procs.get_mut(id.0) {
                p.wanted = false;
                p.next_start = None;
                if let Some(c) = &p.child {
                    kill(c, sig);
                }
            }
        }
        Instant::now()
    }

    /// Reaps exited children among `ids`; true while some still run.
    fn reap(&mut self, ids: &[ProcId]) -> bool {
        let mut running = false;
        for id in ids {
            if let Some(p) = self.procs.get_mut(id.0) {
                if let Some(c) = p.child.as_mut() {
                    match c.try_wait() {
                        Ok(Some(st)) => {
                            p.last_status = Some(st);
                            p.child = None;
                        }
                        Ok(None) => running = true,
                        Err(_) => p.child = None,
                    }
                }
            }
        }
        running
    }

    fn kill_ids(&mut self, ids: &[ProcId]) {
        for id in ids {
            if let Some(p) = self.procs.get_mut(id.0) {
                if let Some(mut c) = p.child.take() {
                    tracing::warn!(name = %p.spec.name, "did not stop in time: killing it");
                    let _ = c.kill();
                    p.last_status = c.wait().ok();
                }
            }
        }
    }
}

impl Drop for Supervisor {
    fn drop(&mut self) {
        if self.procs.iter().any(|p| p.child.is_some()) {
            self.stop_all_blocking(Signal::SIGTERM, crate::defaults::STOP_GRACE);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sh(name: &str, script: &str) -> ProcessSpec {
        ProcessSpec::new(name, "/bin/sh").args(["-c", script])
    }

    #[test]
    fn backoff_doubles_up_to_its_limit() {
        let b = Backoff {
            initial: Duration::from_millis(100),
            max: Duration::from_millis(700),
            reset_after: Duration::from_secs(1),
        };
        let d: Vec<u64> = (0..5).map(|n| b.delay(n).as_millis() as u64).collect();
        assert_eq!(d, [100, 200, 400, 700, 700]);
        assert_eq!(b.delay(u32::MAX), Duration::from_millis(700));
    }

    #[test]
    fn a_dying_child_is_restarted_and_a_finished_one_reported() {
        let mut s = Supervisor::new();
        let quick = Backoff {
            initial: Duration::from_millis(20),
            max: Duration::from_millis(40),
            reset_after: Duration::from_secs(60),
        };
        let dies = s
            .start(sh("dies", "exit 3").restart(Restart::Always(quick)))
            .expect("start");
        let once = s.start(sh("once", "sleep 0.3")).expect("start");
        let t0 = Instant::now();
        let mut restarted = 0;
        let mut once_done = None;
        while t0.elapsed() < Duration::from_secs(10) && (restarted < 3 || once_done.is_none()) {
            for e in s.wait_events(Duration::from_millis(200)) {
                match e {
                    Event::Restarted { id, .. } if id == dies => restarted += 1,
                    Event::Exited {
                        id,
                        status,
                        restart_in,
                        ..
                    } if id == once => {
                        assert!(restart_in.is_none());
                        once_done = Some(status);
                    }
                    Event::Exited {
                        id,
                        status,
                        restart_in,
                        ..
                    } if id == dies => {
                        assert_eq!(status.code(), Some(3));
                        assert!(restart_in.is_some());
                    }
                    _ => {}
                }
            }
        }
        assert!(restarted >= 3, "restarted {restarted} times");
        assert!(once_done.is_some_and(|s| s.success()));
        assert!(s.restarts(dies) >= 3);
        assert_eq!(s.restarts(once), 0);
    }

    #[test]
    fn stop_signals_then_kills_and_ends_restarts() {
        let mut s = Supervisor::new();
        // Ignores SIGTERM: killed after the grace.
        let stubborn = s
            .start(
                sh("stubborn", "trap '' TERM; sleep 30")
                    .restart(Restart::Always(Backoff::default())),
            )
            .expect("start");
        std::thread::sleep(Duration::from_millis(200));
        let t0 = Instant::now();
        s.stop_all_blocking(Signal::SIGTERM, Duration::from_millis(300));
        assert!(t0.elapsed() < Duration::from_secs(5));
        assert!(s.pid(stubborn).is_none());
        assert!(s.poll().is_empty(), "no restart after a stop");
    }
}
