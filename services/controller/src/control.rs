//! The drone's pilot: each step the camera renders into a shared-memory loan, the frame goes
//! to the inference process, and the yaw command that answers it comes back — or the
//! failsafe holds. [`fly`] runs it in the one flight loop of [`skylane_flight`], with the
//! telemetry link as the loop's observer.
//!
//! ## Clocks
//! - **Lock-step** ([`ClockMode::LockStep`]): step N waits for the command answering frame N
//!   (`frame_seq == N`), so the flight is the same sequence of (image, yaw, pose) on any CPU:
//!   the same model, route and start give the same flight to the last bit. A frame that
//!   reached no inference process (it is still loading its model) is offered again every
//!   [`UNHEARD_RESEND_PERIOD`] until one subscribes, within the same timeout.
//! - **Real time** ([`ClockMode::RealTime`]): one step per `time_step_s` of wall time; the
//!   newest command that arrived during the step is applied; with none, the drone flies
//!   straight on (a relative yaw of 0) while the last finite command — before the first
//!   one, the flight's first frame — is younger than the timeout. (No answer can come back
//!   before the first tick, whatever the model: that step is not a failsafe.)
//!
//! ## Ready before take-off
//! [`wait_ready`] runs before the drone takes off: it sends one probe frame (mid grey,
//! [`PROBE_FRAME_SEQ`]) until a finite command answers it — the inference process listens
//! only once it has a verified model loaded and answering its own probe frame, and this
//! answer proves the whole path, shared memory both ways included. None within the wait
//! ([`FailsafeConfig::startup_timeout`], by default [`DEFAULT_STARTUP_TIMEOUT`]): the drone
//! does not take off, and says why ([`NotReady`]); it never flies a failsafe from its first
//! step.
//!
//! ## Failsafe
//! When no finite command arrives within [`FailsafeConfig::command_timeout`] (the inference
//! process died, hangs, or answers NaN/inf), the drone holds its heading and hovers, reports
//! [`FlightState::Failsafe`](skylane_core::wire::FlightState::Failsafe) in telemetry and the
//! log, and keeps publishing frames; as soon as a finite command answers a frame it flies on.
//! A failsafe that lasts longer than [`FailsafeConfig::land_after`] (wall-clock time since it
//! began; [`skylane_core::params::FAILSAFE_LAND_AFTER_S`]) lands the drone: it descends and
//! the flight ends `landed_failsafe`. Before the first command the wait is
//! [`FailsafeConfig::startup_timeout`] (the model loads).
//!
//! A real airframe adds two failsafes of its own ([`PlatformGuard`]): a lost autopilot link
//! (no frame goes out, the hold is sent each step; an alert is logged) and a camera that
//! fails or stalls (no frame goes out at all, so no old frame is ever answered as a new
//! one). Both hover and land after the same limit, and fly on when the link or the camera
//! is back.

use crate::telemetry::TelemetryLink;
use crate::thumbnail::Thumbnails;
use skylane_core::Route;
use skylane_flight::{
    Action, Camera, Decision, FlightLogWriter, FlightPlan, Motion, Observer, Pilot, PilotError,
    Received, StepContext, StepRecord,
};
use skylane_shm::{CommandReceiver, FrameHeader, FrameSender, IpcNode, ShmError, PROBE_FRAME_SEQ};
use std::time::{Duration, Instant};

/// Default failsafe timeout: no finite command for this long → hover. Two steps of the
/// paper's 0.25 s clock.
pub const DEFAULT_COMMAND_TIMEOUT: Duration = Duration::from_millis(500);
/// Default failsafe timeout under the lock-step clock. Simulated time stands still while the
/// controller waits, so the failsafe there is for a dead or stuck inference, not a slow one:
/// a 512x288 frame takes over a second on 2 CPU cores, and a loaded machine must not change
/// a lock-step flight.
pub const DEFAULT_LOCK_STEP_COMMAND_TIMEOUT: Duration = Duration::from_secs(10);
/// Default wait before take-off for the inference to answer the probe frame (its model
/// fetched from the registry, verified, loaded, warmed up on a cold CPU), and then for the
/// first command under the lock-step clock.
pub const DEFAULT_STARTUP_TIMEOUT: Duration = Duration::from_secs(120);
/// Value of every byte of the pre-flight probe frame (mid grey, as the inference's own probe
/// of a new model).
pub const PROBE_FRAME_GREY: u8 = 128;
/// Before take-off: how often a probe frame that an inference process heard but did not
/// answer is sent again (it may have been restarted, or dropped it for a newer model).
pub const PROBE_RESEND_PERIOD: Duration = Duration::from_secs(1);
/// Before take-off: how often the wait for the inference is reported in the log.
pub const READY_REPORT_PERIOD: Duration = Duration::from_secs(10);
/// Lock-step: how often a frame that reached no inference process is offered again.
pub const UNHEARD_RESEND_PERIOD: Duration = Duration::from_millis(20);
/// The command latency (frame published → its command received) is measured for answers to
/// the newest this many frames: in real time an answer older than that is long stale (16
/// steps of 0.25 s), and the kept publish times stay a fixed, small table.
pub const LATENCY_FRAMES_KEPT: usize = 16;

/// How the controller paces the flight.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ClockMode {
    /// Wait for the command answering each frame: deterministic, CPU-speed independent.
    LockStep,
    /// One step per time step of wall time.
    RealTime,
}

impl ClockMode {
    /// The failsafe timeout this clock uses unless told otherwise:
    /// [`DEFAULT_LOCK_STEP_COMMAND_TIMEOUT`] or [`DEFAULT_COMMAND_TIMEOUT`].
    pub fn default_command_timeout(self) -> Duration {
        match self {
            ClockMode::LockStep => DEFAULT_LOCK_STEP_COMMAND_TIMEOUT,
            ClockMode::RealTime => DEFAULT_COMMAND_TIMEOUT,
        }
    }

    /// The name used in logs and on the command line.
    pub fn name(&self) -> &'static str {
        match self {
            ClockMode::LockStep => "lock-step",
            ClockMode::RealTime => "real-time",
        }
    }
}

/// Failsafe timing.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FailsafeConfig {
    /// No finite command for this long → failsafe (hold heading, hover).
    pub command_timeout: Duration,
    /// Wait for the very first command.
    pub startup_timeout: Duration,
    /// A failsafe longer than this (wall clock) lands the drone.
    pub land_after: Duration,
}

impl Default for FailsafeConfig {
    fn default() -> Self {
        Self {
            command_timeout: DEFAULT_COMMAND_TIMEOUT,
            startup_timeout: DEFAULT_STARTUP_TIMEOUT,
            land_after: Duration::from_secs_f64(skylane_core::params::FAILSAFE_LAND_AFTER_S),
        }
    }
}

/// The airframe's own health, checked every step (see the module's documentation).
#[derive(Clone, Default)]
pub struct PlatformGuard {
    /// `Some(why)` while the airframe's link is lost (e.g. no HEARTBEAT from the autopilot).
    pub link: Option<std::sync::Arc<dyn Fn() -> Option<String> + Send + Sync>>,
    /// A camera error holds the failsafe instead of ending the flight (a live camera,
    /// whose stalls and pipeline errors are faults of the airframe, not of the code).
    pub camera_faults_failsafe: bool,
}

impl std::fmt::Debug for PlatformGuard {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("PlatformGuard")
            .field("link", &self.link.is_some())
            .field("camera_faults_failsafe", &self.camera_faults_failsafe)
            .finish()
    }
}

/// Everything the controller needs besides the airframe and the channels.
#[derive(Debug, Clone)]
pub struct ControllerConfig {
    /// The drone.
    pub drone_id: String,
    /// The flight (unique per take-off).
    pub flight_id: String,
    /// The route flown (for telemetry and the completion rule).
    pub route: Route,
    /// Pacing.
    pub clock: ClockMode,
    /// Simulation step, seconds.
    pub time_step_s: f64,
    /// Failsafe timing.
    pub failsafe: FailsafeConfig,
    /// Stop after this many steps even if the flight is not over.
    pub max_steps: Option<u64>,
}

/// What a flight did: the flight loop's summary and the failsafe's counts.
#[derive(Debug, Clone, PartialEq)]
pub struct FlightSummary {
    /// The flight loop's summary (how it ended, metrics, positions).
    pub flight: skylane_flight::FlightSummary,
    /// Times the failsafe was entered.
    pub failsafe_entries: u64,
    /// Steps spent in failsafe (hovering or landing).
    pub failsafe_steps: u64,
    /// Commands refused: non-finite yaw, bad version, or answering another frame.
    pub commands_refused: u64,
    /// Frames published while no inference process subscribed.
    pub frames_unheard: u64,
    /// Steps the airframe's link was lost.
    pub link_lost_steps: u64,
    /// Steps the camera failed or stalled.
    pub camera_fault_steps: u64,
    /// The command latency of each answered frame, in the order the answers came:
    /// microseconds from the frame complete in its loan, about to be sent (the last offer
    /// of an unheard frame) to its command received by the controller (first answer per
    /// frame; an undecodable one is not an answer; see [`LATENCY_FRAMES_KEPT`]).
    pub command_latency_us: Vec<f64>,
}

/// Errors of the controller's pilot and flight.
#[derive(Debug, thiserror::Error)]
pub enum ControlError {
    /// Shared memory.
    #[error(transparent)]
    Shm(#[from] ShmError),
    /// The flight loop (camera, motion, log).
    #[error(transparent)]
    Flight(#[from] skylane_flight::FlightError),
}

/// The inference answered the probe frame: the drone may take off.
#[derive(Debug, Clone, PartialEq)]
pub struct Ready {
    /// How long the wait took.
    pub waited: Duration,
    /// The model that answered (artifact or model sha256).
    pub model_sha256: String,
    /// Its registry version, for a model from the registry.
    pub model_version: Option<u64>,
}

/// Why the drone does not take off.
#[derive(Debug, thiserror::Error)]
pub enum NotReady {
    /// No inference process subscribed to the frames within the wait.
    #[error(
        "refusing to take off: no inference process listened for frames within {:.1} s (it \
         listens once it has a verified model loaded: none cached, and none fetched — is \
         its registry reachable?)",
        waited.as_secs_f64()
    )]
    NoneListening {
        /// The wait.
        waited: Duration,
    },
    /// An inference process listened but answered no probe frame with a finite yaw.
    #[error(
        "refusing to take off: the inference process answered no probe frame with a finite \
         yaw within {:.1} s ({why})",
        waited.as_secs_f64()
    )]
    NoAnswer {
        /// The wait.
        waited: Duration,
        /// What came back, if anything.
        why: String,
    },
    /// SIGINT/SIGTERM arrived during the wait.
    #[error("stopped before take-off")]
    Stopped,
    /// Shared memory.
    #[error(transparent)]
    Shm(#[from] ShmError),
}

impl NotReady {
    /// A short name for the summary (`none_listening`, `no_answer`, `stopped`, `shm`).
    pub fn kind(&self) -> &'static str {
        match self {
            NotReady::NoneListening { .. } => "none_listening",
            NotReady::NoAnswer { .. } => "no_answer",
            NotReady::Stopped => "stopped",
            NotReady::Shm(_) => "shm",
        }
    }
}

/// Before take-off: sends the probe frame ([`PROBE_FRAME_SEQ`], every byte
/// [`PROBE_FRAME_GREY`], `width` x `height`) until a finite command answers it, or `timeout`
/// passes (see the module's documentation). Commands answering other frames (of an earlier
/// flight) are dropped.
pub fn wait_ready(
    ch: &Channels<'_>,
    width: u32,
    height: u32,
    timeout: Duration,
) -> Result<Ready, NotReady> {
    let t0 = Instant::now();
    let deadline = t0 + timeout;
    let len = width as usize * height as usize * 3;
    let mut heard = false;
    let mut why = String::from("no command came back");
    let mut next_send = t0;
    let mut next_report = t0 + READY_REPORT_PERIOD;
    loop {
        if skylane_shm::check_termination(ch.node).is_err() {
            return Err(NotReady::Stopped);
        }
        let now = Instant::now();
        if now >= deadline {
            let waited = now.duration_since(t0);
            return Err(if heard {
                NotReady::NoAnswer { waited, why }
            } else {
                NotReady::NoneListening { waited }
            });
        }
        if now >= next_report {
            tracing::info!(
                waited_s = now.duration_since(t0).as_secs(),
                limit_s = timeout.as_secs(),
                inference_listening = heard,
                "waiting for the inference to answer the probe frame before take-off"
            );
            next_report = now + READY_REPORT_PERIOD;
        }
        if now >= next_send {
            let header = FrameHeader::rgb8(PROBE_FRAME_SEQ, 0.0, width, height);
            let reached = ch
                .frames
                .send_with(header, len, |buf| {
                    buf.fill(PROBE_FRAME_GREY);
                    Ok::<(), std::convert::Infallible>(())
                })?
                .unwrap_or(0);
            heard |= reached > 0;
            next_send = now
                + if reached > 0 {
                    PROBE_RESEND_PERIOD
                } else {
                    UNHEARD_RESEND_PERIOD
                };
        }
        let left = next_send
            .min(deadline)
            .saturating_duration_since(Instant::now());
        let msg = match ch.commands.wait(ch.node, left) {
            Ok(Some(m)) => m,
            Ok(None) => continue,
            Err(ShmError::Terminated) => return Err(NotReady::Stopped),
            Err(e) => return Err(e.into()),
        };
        let cmd = match msg.to_command() {
            Ok(c) => c,
            Err(e) => {
                why = format!("an undecodable command: {e}");
                continue;
            }
        };
        if cmd.frame_seq != PROBE_FRAME_SEQ {
            tracing::debug!(
                got = cmd.frame_seq,
                "a command of an earlier flight dropped"
            );
            continue;
        }
        if !cmd.yaw_rad.is_finite() {
            why = format!("it answered with a non-finite yaw ({})", cmd.yaw_rad);
            continue;
        }
        return Ok(Ready {
            waited: t0.elapsed(),
            model_sha256: cmd.model_sha256,
            model_version: msg.model_version(),
        });
    }
}

/// The iceoryx2 side of the controller.
#[derive(Debug)]
pub struct Channels<'a> {
    /// The iceoryx2 node (for termination checks and waits).
    pub node: &'a IpcNode,
    /// Frames out.
    pub frames: &'a FrameSender,
    /// Commands in.
    pub commands: &'a CommandReceiver,
}

/// Where the flight reports to.
#[derive(Debug, Default)]
pub struct Sinks<'a> {
    /// Zenoh telemetry.
    pub telemetry: Option<&'a TelemetryLink>,
    /// The MCAP flight log.
    pub log: Option<&'a mut FlightLogWriter>,
    /// Camera thumbnails for the dashboard (published by the telemetry link).
    pub thumbnails: Option<&'a mut Thumbnails>,
}

enum Answer {
    Finite(Received),
    NonFinite(Received),
    None,
}

/// The failsafe's state between steps.
#[derive(Debug, Default)]
struct Failsafe {
    since: Option<Instant>,
    landing: bool,
    entries: u64,
    steps: u64,
}

/// The pilot of a drone: frames to the inference process over iceoryx2, commands back,
/// failsafe and landing when they stop.
pub struct ShmPilot<'a> {
    cfg: &'a ControllerConfig,
    ch: &'a Channels<'a>,
    next_tick: Instant,
    last_finite_at: Option<Instant>,
    /// When the flight's first frame went out: the real-time failsafe's clock until the
    /// first finite command.
    first_frame_at: Option<Instant>,
    any_command: bool,
    failsafe: Failsafe,
    refused: u64,
    unheard: u64,
    guard: PlatformGuard,
    link_lost: Option<String>,
    link_lost_steps: u64,
    camera_fault_steps: u64,
    /// Publish times of the newest frames not yet answered, oldest first.
    published: std::collections::VecDeque<(u64, Instant)>,
    latency_us: Vec<f64>,
}

/// What publishing a frame came to.
enum Published {
    /// The frame went out.
    Sent,
    /// A signal arrived.
    Stop,
    /// The camera failed or stalled: no frame went out.
    CameraFault(String),
}

impl std::fmt::Debug for ShmPilot<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ShmPilot")
            .field("drone", &self.cfg.drone_id)
            .field("failsafe", &self.failsafe)
            .finish_non_exhaustive()
    }
}

impl<'a> ShmPilot<'a> {
    /// A pilot for one flight.
    pub fn new(cfg: &'a ControllerConfig, ch: &'a Channels<'a>) -> Self {
        Self {
            cfg,
            ch,
            next_tick: Instant::now(),
            last_finite_at: None,
            first_frame_at: None,
            any_command: false,
            failsafe: Failsafe::default(),
            refused: 0,
            unheard: 0,
            guard: PlatformGuard::default(),
            link_lost: None,
            link_lost_steps: 0,
            camera_fault_steps: 0,
            published: std::collections::VecDeque::with_capacity(LATENCY_FRAMES_KEPT),
            latency_us: Vec::new(),
        }
    }

    /// Frame `seq` was complete in its loan at `at`, and went out (again, for a re-offered
    /// frame: the latest offer counts).
    fn mark_published(&mut self, seq: u64, at: Instant) {
        if let Some(e) = self.published.iter_mut().find(|(s, _)| *s == seq) {
            e.1 = at;
            return;
        }
        if self.published.len() == LATENCY_FRAMES_KEPT {
            self.published.pop_front();
        }
        self.published.push_back((seq, at));
    }

    /// A command answering frame `seq` was received now: its latency, once per frame.
    fn mark_answered(&mut self, seq: u64) {
        if let Some(i) = self.published.iter().position(|(s, _)| *s == seq) {
            if let Some((_, at)) = self.published.remove(i) {
                self.latency_us.push(at.elapsed().as_secs_f64() * 1e6);
            }
        }
    }

    /// The same pilot watching the airframe's own health.
    pub fn with_guard(mut self, guard: PlatformGuard) -> Self {
        self.guard = guard;
        self
    }

    /// How long a frame's answer is waited for: the start-up timeout until the first
    /// command, then the command timeout.
    fn answer_timeout(&self) -> Duration {
        if self.any_command {
            self.cfg.failsafe.command_timeout
        } else {
            self.cfg.failsafe.startup_timeout
        }
    }

    /// Decodes a received command (with its model's registry version and status); counts
    /// and drops undecodable ones.
    fn decode(&mut self, msg: &skylane_shm::CommandMsg) -> Option<Received> {
        match msg.to_command() {
            // A late answer to the pre-flight probe (sent again while the first was being
            // answered): not a command for this flight.
            Ok(command) if command.frame_seq == PROBE_FRAME_SEQ => None,
            Ok(command) => {
                self.mark_answered(command.frame_seq);
                Some(Received {
                    command,
                    model_version: msg.model_version(),
                    model_status: msg.model_status(),
                })
            }
            Err(e) => {
                self.refused += 1;
                tracing::warn!(error = %e, "command refused");
                None
            }
        }
    }

    fn classify(&mut self, r: Received) -> Answer {
        self.any_command = true;
        if r.command.yaw_rad.is_finite() {
            Answer::Finite(r)
        } else {
            self.refused += 1;
            tracing::warn!(
                frame = r.command.frame_seq,
                yaw = r.command.yaw_rad,
                "non-finite yaw refused"
            );
            Answer::NonFinite(r)
        }
    }

    /// Lock-step: the command answering frame `seq`, or none within the timeout.
    fn wait_lock_step(&mut self, seq: u64) -> Result<Answer, ShmError> {
        let deadline = Instant::now() + self.answer_timeout();
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            let Some(msg) = self.ch.commands.wait(self.ch.node, left)? else {
                return Ok(Answer::None);
            };
            let Some(r) = self.decode(&msg) else { continue };
            if r.command.frame_seq == seq {
                return Ok(self.classify(r));
            }
            // An answer to an earlier frame (e.g. one that came after its timeout): stale.
            tracing::debug!(
                want = seq,
                got = r.command.frame_seq,
                "stale command dropped"
            );
        }
    }

    /// Real time: the newest command that arrives before the next tick.
    fn wait_real_time(&mut self) -> Result<Answer, ShmError> {
        self.next_tick += Duration::from_secs_f64(self.cfg.time_step_s);
        let tick = self.next_tick;
        let mut newest: Option<Received> = None;
        let take = |r: Received, newest: &mut Option<Received>| {
            if newest
                .as_ref()
                .is_none_or(|n| r.command.frame_seq >= n.command.frame_seq)
            {
                *newest = Some(r);
            }
        };
        loop {
            let left = tick.saturating_duration_since(Instant::now());
            if left.is_zero() {
                break;
            }
            match self.ch.commands.wait(self.ch.node, left)? {
                Some(msg) => {
                    if let Some(r) = self.decode(&msg) {
                        take(r, &mut newest);
                    }
                }
                None => break,
            }
        }
        // Anything already buffered.
        while let Some(msg) = self.ch.commands.try_receive()? {
            if let Some(r) = self.decode(&msg) {
                take(r, &mut newest);
            }
        }
        Ok(match newest {
            Some(r) => self.classify(r),
            None => Answer::None,
        })
    }

    /// Publishes frame `seq` (the camera renders into the loan); in lock-step, offers it
    /// again while no inference process hears it.
    fn publish(
        &mut self,
        ctx: &StepContext<'_>,
        camera: &mut dyn Camera,
    ) -> Result<Published, PilotError> {
        let (w, h) = (camera.width(), camera.height());
        let len = camera.frame_len();
        let header = FrameHeader::rgb8(ctx.seq, ctx.time_s, w, h);
        let live = self.guard.camera_faults_failsafe;
        // When the frame was complete in the loan: the command latency starts there (not
        // once the send returns, which a busy CPU can delay past the answer itself).
        let mut ready_at = Instant::now();
        // Ok(Err(why)): the camera failed (a live camera's fault, not the flight's end).
        let mut send = |camera: &mut dyn Camera| -> Result<Result<usize, String>, PilotError> {
            match self.ch.frames.send_with(header, len, |buf| {
                let r = camera.capture(ctx.pose, buf);
                ready_at = Instant::now();
                r
            })? {
                Ok(n) => Ok(Ok(n)),
                Err(skylane_flight::PlatformError::Camera(why)) if live => Ok(Err(why)),
                Err(e) => Err(e.into()),
            }
        };
        let mut reached = match send(camera)? {
            Ok(n) => n,
            Err(why) => return Ok(Published::CameraFault(why)),
        };
        if reached == 0 {
            self.unheard += 1;
            if self.cfg.clock == ClockMode::LockStep {
                // Nobody listens yet (the inference process is still loading its model, or
                // restarting): offer the same frame again until it is heard or the wait for
                // its answer is over, so a start-up race does not cost a failsafe timeout.
                let deadline = Instant::now() + self.answer_timeout();
                while reached == 0 && Instant::now() < deadline {
                    if skylane_shm::check_termination(self.ch.node).is_err() {
                        return Ok(Published::Stop);
                    }
                    std::thread::sleep(UNHEARD_RESEND_PERIOD);
                    reached = match send(camera)? {
                        Ok(n) => n,
                        Err(why) => return Ok(Published::CameraFault(why)),
                    };
                }
            }
        }
        self.mark_published(ctx.seq, ready_at);
        self.first_frame_at.get_or_insert(ready_at);
        Ok(Published::Sent)
    }

    fn counts(&self) -> (u64, u64, u64, u64) {
        (
            self.failsafe.entries,
            self.failsafe.steps,
            self.refused,
            self.unheard,
        )
    }
}

impl Pilot for ShmPilot<'_> {
    fn decide(
        &mut self,
        ctx: &StepContext<'_>,
        camera: &mut dyn Camera,
    ) -> Result<Decision, PilotError> {
        if skylane_shm::check_termination(self.ch.node).is_err() {
            return Ok(stop());
        }
        // The airframe's link first: with it lost, no frame goes out (its pose is unknown)
        // and the hold is sent each step.
        let link = self.guard.link.as_ref().and_then(|f| f());
        match (&link, &self.link_lost) {
            (Some(why), None) => {
                tracing::error!(
                    alert = "autopilot_link_lost",
                    seq = ctx.seq,
                    "ALERT: {why}: failsafe"
                )
            }
            (None, Some(was)) => {
                tracing::warn!(seq = ctx.seq, "autopilot link back (it was: {was})")
            }
            _ => {}
        }
        self.link_lost.clone_from(&link);
        let fault = match link {
            Some(why) => {
                self.link_lost_steps += 1;
                Some(why)
            }
            None => match self.publish(ctx, camera)? {
                Published::Stop => return Ok(stop()),
                Published::Sent => None,
                Published::CameraFault(why) => {
                    self.camera_fault_steps += 1;
                    tracing::warn!(seq = ctx.seq, "camera: {why}");
                    Some(why)
                }
            },
        };
        let answer = match (&fault, self.cfg.clock) {
            (None, ClockMode::LockStep) => self.wait_lock_step(ctx.seq),
            (None, ClockMode::RealTime) => self.wait_real_time(),
            // A fault in real time still keeps the clock (and drains what arrives: answers
            // to frames from before the fault do not fly).
            (Some(_), ClockMode::RealTime) => self.wait_real_time().map(|_| Answer::None),
            (Some(_), ClockMode::LockStep) => Ok(Answer::None),
        };
        // SIGINT/SIGTERM seen while waiting (iceoryx2 reports a signal once).
        let answer = match answer {
            Err(ShmError::Terminated) => return Ok(stop()),
            other => other?,
        };
        let now = Instant::now();
        let fault_why = fault.unwrap_or_default();
        let (yaw, received, why) = match answer {
            Answer::Finite(r) => {
                self.last_finite_at = Some(now);
                (Some(r.command.yaw_rad), Some(r), "")
            }
            Answer::NonFinite(r) => (None, Some(r), "non-finite yaw command"),
            Answer::None if !fault_why.is_empty() => (None, None, fault_why.as_str()),
            Answer::None => match (self.cfg.clock, self.last_finite_at.or(self.first_frame_at)) {
                // Real time: no new command this step but a recent one (or the flight's first
                // frame is recent): fly straight on.
                (ClockMode::RealTime, Some(t))
                    if now.duration_since(t) < self.cfg.failsafe.command_timeout =>
                {
                    (Some(0.0), None, "")
                }
                _ => (None, None, "no command within the timeout"),
            },
        };
        let fs = &mut self.failsafe;
        let action = match yaw {
            // Once landing, the drone lands: commands that come back do not take off again.
            Some(y) if !fs.landing => {
                if fs.since.take().is_some() {
                    tracing::info!(seq = ctx.seq, "commands are back: leaving failsafe");
                }
                Action::Fly(y)
            }
            _ => {
                let since = *fs.since.get_or_insert_with(|| {
                    fs.entries += 1;
                    tracing::warn!(seq = ctx.seq, why, "failsafe: holding heading, hovering");
                    now
                });
                fs.steps += 1;
                if !fs.landing && now.duration_since(since) > self.cfg.failsafe.land_after {
                    fs.landing = true;
                    tracing::warn!(
                        seq = ctx.seq,
                        after_s = now.duration_since(since).as_secs_f64(),
                        "failsafe outlasted its limit: landing"
                    );
                }
                if fs.landing {
                    Action::Land
                } else {
                    Action::Hover
                }
            }
        };
        Ok(Decision { action, received })
    }
}

fn stop() -> Decision {
    Decision {
        action: Action::Stop,
        received: None,
    }
}

/// Publishes every step's sample on the telemetry link, and a camera thumbnail when one
/// is due.
struct Publish<'a> {
    telemetry: Option<&'a TelemetryLink>,
    thumbnails: Option<&'a mut Thumbnails>,
}

impl Observer for Publish<'_> {
    fn wants_frame(&self, _seq: u64) -> bool {
        self.thumbnails.as_ref().is_some_and(|t| t.due())
    }

    fn on_step(&mut self, step: &StepRecord<'_>) {
        if let Some(t) = self.telemetry {
            t.publish(step.sample);
        }
        if let (Some(th), Some(frame)) = (self.thumbnails.as_deref_mut(), step.frame) {
            th.offer(frame, step.width, step.height);
        }
    }
}

/// Flies one flight to its end with the inference process as the pilot. `camera` and
/// `motion` are the airframe; the motion's pose at call time is the start.
pub fn fly<C: Camera, M: Motion>(
    cfg: &ControllerConfig,
    camera: &mut C,
    motion: &mut M,
    ch: &Channels<'_>,
    sinks: Sinks<'_>,
) -> Result<FlightSummary, ControlError> {
    fly_guarded(cfg, camera, motion, ch, sinks, PlatformGuard::default())
}

/// [`fly`] on an airframe with health of its own: a lost link or a faulty camera holds the
/// failsafe (see the module's documentation).
pub fn fly_guarded<C: Camera, M: Motion>(
    cfg: &ControllerConfig,
    camera: &mut C,
    motion: &mut M,
    ch: &Channels<'_>,
    sinks: Sinks<'_>,
    guard: PlatformGuard,
) -> Result<FlightSummary, ControlError> {
    let mut plan = FlightPlan::for_route(&cfg.drone_id, &cfg.flight_id, &cfg.route);
    plan.time_step_s = cfg.time_step_s;
    plan.max_steps = cfg.max_steps;
    let mut pilot = ShmPilot::new(cfg, ch).with_guard(guard);
    let flight = skylane_flight::fly(
        &plan,
        camera,
        motion,
        &mut pilot,
        sinks.log,
        &mut Publish {
            telemetry: sinks.telemetry,
            thumbnails: sinks.thumbnails,
        },
    )?;
    let (failsafe_entries, failsafe_steps, commands_refused, frames_unheard) = pilot.counts();
    Ok(FlightSummary {
        flight,
        failsafe_entries,
        failsafe_steps,
        commands_refused,
        frames_unheard,
        link_lost_steps: pilot.link_lost_steps,
        camera_fault_steps: pilot.camera_fault_steps,
        command_latency_us: pilot.latency_us,
    })
}
