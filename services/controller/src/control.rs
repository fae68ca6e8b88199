//! The control loop: capture a frame into shared memory, wait for the yaw command that
//! answers it, apply it (or hover in failsafe), log, publish telemetry, check completion.
//!
//! ## Clocks
//! - **Lock-step** ([`ClockMode::LockStep`]): step N waits for the command answering frame N
//!   (`frame_seq == N`), so the flight is the same sequence of (image, yaw, pose) on any CPU:
//!   the same model, route and start give the same flight to the last bit. A frame that
//!   reached no inference process (it is still loading its model) is offered again every
//!   [`UNHEARD_RESEND_PERIOD`] until one subscribes, within the same timeout.
//! - **Real time** ([`ClockMode::RealTime`]): one step per `time_step_s` of wall time; the
//!   newest command that arrived during the step is applied; with none, the drone flies
//!   straight on (a relative yaw of 0) while the last finite command is younger than the
//!   timeout.
//!
//! ## Failsafe
//! When no finite command arrives within [`FailsafeConfig::command_timeout`] (the inference
//! process died, hangs, or answers NaN/inf), the drone holds its heading and hovers
//! ([`Motion::hover`]), reports [`FlightState::Failsafe`] in telemetry and the log, and keeps
//! publishing frames; as soon as a finite command answers a frame it flies on. Before the
//! first command the wait is [`FailsafeConfig::startup_timeout`] (the model loads).

use crate::flight_log::FlightLogWriter;
use crate::platform::{Camera, Motion, PlatformError};
use crate::telemetry::TelemetryLink;
use skylane_core::wire::{FlightState, TelemetrySample, YawCommand, TELEMETRY_VERSION};
use skylane_core::{Completion, FlightMetrics, OnlineMetrics, Pose, Route};
use skylane_shm::{CommandReceiver, FrameHeader, FrameSender, IpcNode, ShmError};
use std::time::{Duration, Instant};

/// Default failsafe timeout: no finite command for this long → hover. Two steps of the
/// paper's 0.25 s clock.
pub const DEFAULT_COMMAND_TIMEOUT: Duration = Duration::from_millis(500);
/// Default failsafe timeout under the lock-step clock. Simulated time stands still while the
/// controller waits, so the failsafe there is for a dead or stuck inference, not a slow one:
/// a 512x288 frame takes over a second on 2 CPU cores, and a loaded machine must not change
/// a lock-step flight.
pub const DEFAULT_LOCK_STEP_COMMAND_TIMEOUT: Duration = Duration::from_secs(10);
/// Default wait for the first command (model load, backbone warm-up on a cold CPU).
pub const DEFAULT_STARTUP_TIMEOUT: Duration = Duration::from_secs(120);
/// Lock-step: how often a frame that reached no inference process is offered again.
pub const UNHEARD_RESEND_PERIOD: Duration = Duration::from_millis(20);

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
}

impl Default for FailsafeConfig {
    fn default() -> Self {
        Self {
            command_timeout: DEFAULT_COMMAND_TIMEOUT,
            startup_timeout: DEFAULT_STARTUP_TIMEOUT,
        }
    }
}

/// Everything the loop needs besides the airframe and the channels.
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

/// Why the flight ended.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Outcome {
    /// The completion rule ended it (completed, drifted, timed out).
    Finished(Completion),
    /// SIGINT/SIGTERM.
    Stopped,
    /// `max_steps` reached.
    StepLimit,
}

/// What a flight did.
#[derive(Debug, Clone, PartialEq)]
pub struct FlightSummary {
    /// Why it ended.
    pub outcome: Outcome,
    /// Steps flown (including hover steps).
    pub steps: u64,
    /// MWMD, MCTD and completion over every logged position (the start and each step).
    pub metrics: FlightMetrics,
    /// Times the failsafe was entered.
    pub failsafe_entries: u64,
    /// Steps spent in failsafe.
    pub failsafe_steps: u64,
    /// Commands refused: non-finite yaw, bad version, or answering another frame.
    pub commands_refused: u64,
    /// Frames published while no inference process subscribed.
    pub frames_unheard: u64,
    /// The last pose.
    pub final_pose: Pose,
}

/// Errors of the control loop.
#[derive(Debug, thiserror::Error)]
pub enum ControlError {
    /// Shared memory.
    #[error(transparent)]
    Shm(#[from] ShmError),
    /// Camera or motion.
    #[error(transparent)]
    Platform(#[from] PlatformError),
    /// Flight log.
    #[error(transparent)]
    Log(#[from] crate::flight_log::FlightLogError),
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
}

/// A decoded command and the registry version of the model that computed it.
type Decoded = (YawCommand, Option<u64>);

enum Answer {
    Finite(Decoded),
    NonFinite(Decoded),
    None,
}

struct LoopState {
    seq: u64,
    time_s: f64,
    state: FlightState,
    last_command: Option<YawCommand>,
    last_model_version: Option<u64>,
    last_finite_at: Option<Instant>,
    any_command: bool,
    failsafe_entries: u64,
    failsafe_steps: u64,
    refused: u64,
    unheard: u64,
}

/// Runs one flight to its end. `camera` and `motion` are the airframe; the motion's pose at
/// call time is the start.
// `u64::is_multiple_of` needs Rust 1.87; the workspace's rust-version is 1.85.
#[allow(clippy::manual_is_multiple_of)]
pub fn fly<C: Camera, M: Motion>(
    cfg: &ControllerConfig,
    camera: &mut C,
    motion: &mut M,
    ch: &Channels<'_>,
    mut sinks: Sinks<'_>,
) -> Result<FlightSummary, ControlError> {
    let mut metrics = OnlineMetrics::for_route(&cfg.route);
    let mut st = LoopState {
        seq: 0,
        time_s: 0.0,
        state: FlightState::Flying,
        last_command: None,
        last_model_version: None,
        last_finite_at: None,
        any_command: false,
        failsafe_entries: 0,
        failsafe_steps: 0,
        refused: 0,
        unheard: 0,
    };
    let mut pose = motion.pose();
    let mut completion = metrics.push(0.0, pose.xy());
    if let Some(log) = sinks.log.as_deref_mut() {
        log.write_pose(0.0, &pose)?;
    }
    let (w, h) = (camera.width(), camera.height());
    let len = camera.frame_len();
    let image_every = sinks.log.as_ref().map_or(0, |l| l.config().image_every);
    let checkpoint_every = sinks
        .log
        .as_ref()
        .map_or(0, |l| l.config().checkpoint_every_steps);
    let mut next_tick = Instant::now();
    let outcome = 'flight: loop {
        if completion.is_final() {
            break Outcome::Finished(completion);
        }
        if cfg.max_steps.is_some_and(|m| st.seq >= m) {
            break Outcome::StepLimit;
        }
        if skylane_shm::check_termination(ch.node).is_err() {
            break Outcome::Stopped;
        }
        // 1. Frame N into shared memory: the camera renders into the loan.
        let header = FrameHeader::rgb8(st.seq, st.time_s, w, h);
        let keep_image = image_every > 0 && st.seq % image_every == 0;
        let mut kept: Option<Vec<u8>> = None;
        let mut send = |kept: &mut Option<Vec<u8>>| -> Result<usize, ControlError> {
            Ok(ch.frames.send_with(header, len, |buf| {
                camera.capture(&pose, buf)?;
                if keep_image {
                    *kept = Some(buf.to_vec());
                }
                Ok::<(), PlatformError>(())
            })??)
        };
        let mut reached = send(&mut kept)?;
        if reached == 0 {
            st.unheard += 1;
            if cfg.clock == ClockMode::LockStep {
                // Nobody listens yet (the inference process is still loading its model, or
                // restarting): offer the same frame again until it is heard or the wait for
                // its answer is over, so a start-up race does not cost a failsafe timeout.
                let deadline = Instant::now() + answer_timeout(cfg, &st);
                while reached == 0 && Instant::now() < deadline {
                    if skylane_shm::check_termination(ch.node).is_err() {
                        break 'flight Outcome::Stopped;
                    }
                    std::thread::sleep(UNHEARD_RESEND_PERIOD);
                    reached = send(&mut kept)?;
                }
            }
        }
        // 2. The answer.
        let answer = match cfg.clock {
            ClockMode::LockStep => wait_lock_step(cfg, ch, &mut st),
            ClockMode::RealTime => {
                next_tick += Duration::from_secs_f64(cfg.time_step_s);
                wait_real_time(ch, &mut st, next_tick)
            }
        };
        // SIGINT/SIGTERM seen while waiting (iceoryx2 reports a signal once).
        let answer = match answer {
            Err(ShmError::Terminated) => break Outcome::Stopped,
            other => other?,
        };
        // 3. Apply it, or hover.
        let now = Instant::now();
        let yaw = match &answer {
            Answer::Finite((c, _)) => {
                st.last_finite_at = Some(now);
                Some(c.yaw_rad)
            }
            Answer::NonFinite(_) => None,
            Answer::None => match (cfg.clock, st.last_finite_at) {
                // Real time: no new command this step but a recent one: fly straight on.
                (ClockMode::RealTime, Some(t))
                    if now.duration_since(t) < cfg.failsafe.command_timeout =>
                {
                    Some(0.0)
                }
                _ => None,
            },
        };
        if let Answer::Finite((c, v)) | Answer::NonFinite((c, v)) = &answer {
            if let Some(log) = sinks.log.as_deref_mut() {
                log.write_command(st.time_s, c)?;
            }
            st.last_command = Some(c.clone());
            st.last_model_version = *v;
        }
        pose = match yaw {
            Some(y) => {
                if st.state == FlightState::Failsafe {
                    tracing::info!(seq = st.seq, "commands are back: leaving failsafe");
                }
                st.state = FlightState::Flying;
                motion.step(y, cfg.time_step_s)?
            }
            None => {
                if st.state != FlightState::Failsafe {
                    st.failsafe_entries += 1;
                    let why = match answer {
                        Answer::NonFinite(_) => "non-finite yaw command",
                        _ => "no command within the timeout",
                    };
                    tracing::warn!(seq = st.seq, why, "failsafe: holding heading, hovering");
                }
                st.state = FlightState::Failsafe;
                st.failsafe_steps += 1;
                motion.hover(cfg.time_step_s)?
            }
        };
        st.time_s += cfg.time_step_s;
        st.seq += 1;
        completion = metrics.push(st.time_s, pose.xy());
        let state = if completion.is_final() {
            FlightState::Done
        } else {
            st.state
        };
        // 4. Report.
        let sample = TelemetrySample {
            format_version: TELEMETRY_VERSION,
            drone_id: cfg.drone_id.clone(),
            flight_id: cfg.flight_id.clone(),
            route: cfg.route.name.clone(),
            seq: st.seq - 1,
            time_s: st.time_s,
            pose,
            last_command_rad: st.last_command.as_ref().map(|c| c.yaw_rad),
            model_sha256: st.last_command.as_ref().map(|c| c.model_sha256.clone()),
            model_version: st.last_model_version,
            state,
        };
        if let Some(t) = sinks.telemetry {
            t.publish(&sample);
        }
        if let Some(log) = sinks.log.as_deref_mut() {
            log.write_pose(st.time_s, &pose)?;
            log.write_telemetry(&sample)?;
            if let Some(px) = kept {
                log.write_image(header.time_s, w, h, &px)?;
            }
            if checkpoint_every > 0 && st.seq % checkpoint_every == 0 {
                log.checkpoint()?;
            }
        }
    };
    if let Some(log) = sinks.log.as_deref_mut() {
        log.checkpoint()?;
    }
    Ok(FlightSummary {
        outcome,
        steps: st.seq,
        metrics: metrics.snapshot(),
        failsafe_entries: st.failsafe_entries,
        failsafe_steps: st.failsafe_steps,
        commands_refused: st.refused,
        frames_unheard: st.unheard,
        final_pose: pose,
    })
}

/// Decodes a received command (with its model's registry version); counts and drops
/// undecodable ones.
fn decode(msg: &skylane_shm::CommandMsg, st: &mut LoopState) -> Option<Decoded> {
    match msg.to_command() {
        Ok(c) => Some((c, msg.model_version())),
        Err(e) => {
            st.refused += 1;
            tracing::warn!(error = %e, "command refused");
            None
        }
    }
}

fn classify(d: Decoded, st: &mut LoopState) -> Answer {
    st.any_command = true;
    let c = &d.0;
    if c.yaw_rad.is_finite() {
        Answer::Finite(d)
    } else {
        st.refused += 1;
        tracing::warn!(
            frame = c.frame_seq,
            yaw = c.yaw_rad,
            "non-finite yaw refused"
        );
        Answer::NonFinite(d)
    }
}

/// How long a frame's answer is waited for: the start-up timeout until the first command,
/// then the command timeout.
fn answer_timeout(cfg: &ControllerConfig, st: &LoopState) -> Duration {
    if st.any_command {
        cfg.failsafe.command_timeout
    } else {
        cfg.failsafe.startup_timeout
    }
}

/// Lock-step: the command answering frame `st.seq`, or none within the timeout.
fn wait_lock_step(
    cfg: &ControllerConfig,
    ch: &Channels<'_>,
    st: &mut LoopState,
) -> Result<Answer, ShmError> {
    let deadline = Instant::now() + answer_timeout(cfg, st);
    loop {
        let left = deadline.saturating_duration_since(Instant::now());
        let Some(msg) = ch.commands.wait(ch.node, left)? else {
            return Ok(Answer::None);
        };
        let Some(d) = decode(&msg, st) else { continue };
        if d.0.frame_seq == st.seq {
            return Ok(classify(d, st));
        }
        // An answer to an earlier frame (e.g. one that came after its timeout): stale.
        tracing::debug!(want = st.seq, got = d.0.frame_seq, "stale command dropped");
    }
}

/// Real time: the newest command that arrives before `tick`.
fn wait_real_time(
    ch: &Channels<'_>,
    st: &mut LoopState,
    tick: Instant,
) -> Result<Answer, ShmError> {
    let mut newest: Option<Decoded> = None;
    loop {
        let left = tick.saturating_duration_since(Instant::now());
        if left.is_zero() {
            break;
        }
        match ch.commands.wait(ch.node, left)? {
            Some(msg) => {
                if let Some(d) = decode(&msg, st) {
                    if newest
                        .as_ref()
                        .is_none_or(|n| d.0.frame_seq >= n.0.frame_seq)
                    {
                        newest = Some(d);
                    }
                }
            }
            None => break,
        }
    }
    // Anything already buffered.
    while let Some(msg) = ch.commands.try_receive()? {
        if let Some(d) = decode(&msg, st) {
            if newest
                .as_ref()
                .is_none_or(|n| d.0.frame_seq >= n.0.frame_seq)
            {
                newest = Some(d);
            }
        }
    }
    Ok(match newest {
        Some(c) => classify(c, st),
        None => Answer::None,
    })
}
