//! The flight loop: one step at a time, camera → pilot → motion → collision → metrics → log.
//!
//! [`fly`] is the only flight loop in skylane. `skylane eval` runs it with a pilot in the same
//! process (a model, the oracle, dead reckoning); the drone's controller runs it with a pilot
//! that hands the frame to the inference process over iceoryx2 and waits for its command (and
//! holds the failsafe). Both get the same metrics, the same judgement and the same flight log.
//!
//! Each step:
//! 1. the [`Pilot`] decides, capturing a frame from the [`Camera`] if it needs one;
//! 2. the [`Motion`] flies, hovers or descends as decided, and reports any contact;
//! 3. the metrics take the new position ([`OnlineMetrics`]: MWMD, MCTD, XTD, waypoints in
//!    order, drift, time limit); a contact ends the flight `crashed`, a landing
//!    `landed_failsafe`;
//! 4. the log gets the command, the pose, the step's [`TelemetrySample`] and (thinned) the
//!    frame; the [`Observer`] gets the sample (the drone publishes it over Zenoh).
//!
//! The flight ends when the metrics are final, the pilot says stop, or the step limit.

use crate::log::{FlightLogError, FlightLogWriter};
use crate::platform::{Camera, Motion, PlatformError};
use nalgebra::Point2;
use skylane_core::wire::{
    FlightState, ModelStatus, TelemetrySample, YawCommand, TELEMETRY_VERSION,
};
use skylane_core::{CompletionParams, FlightMetrics, OnlineMetrics, Pose, Route};

/// What is flown, by whom, and when it ends.
#[derive(Debug, Clone)]
pub struct FlightPlan {
    /// The drone (telemetry and log).
    pub drone_id: String,
    /// The flight (unique per take-off).
    pub flight_id: String,
    /// The route flown (the metrics and the completion rule).
    pub route: Route,
    /// Simulation step, seconds.
    pub time_step_s: f64,
    /// The completion rule's limits.
    pub completion: CompletionParams,
    /// Stop after this many steps even if the flight is not over.
    pub max_steps: Option<u64>,
}

impl FlightPlan {
    /// The paper's flight of `route`: [`skylane_core::params::TIME_STEP_S`] and the route's
    /// default completion limits, no step limit.
    pub fn for_route(drone_id: &str, flight_id: &str, route: &Route) -> Self {
        Self {
            drone_id: drone_id.to_string(),
            flight_id: flight_id.to_string(),
            route: route.clone(),
            time_step_s: skylane_core::params::TIME_STEP_S,
            completion: CompletionParams::for_route(route),
            max_steps: None,
        }
    }
}

/// What a pilot sees of a step.
#[derive(Debug, Clone, Copy)]
pub struct StepContext<'a> {
    /// Step index (the frame's sequence number), from 0.
    pub seq: u64,
    /// Flight time at the start of the step, seconds.
    pub time_s: f64,
    /// Step length, seconds.
    pub dt_s: f64,
    /// The true pose. Only baselines read it; a model pilot sees the frame alone.
    pub pose: &'a Pose,
}

/// A command the pilot received (or computed) this step, for the log and telemetry.
#[derive(Debug, Clone, PartialEq)]
pub struct Received {
    /// The command (a non-finite yaw is logged as refused).
    pub command: YawCommand,
    /// Registry version of the model that computed it, if known.
    pub model_version: Option<u64>,
    /// That model's status.
    pub model_status: ModelStatus,
}

/// What the airframe does this step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Action {
    /// Turn by this relative yaw (radians) and fly one step.
    Fly(f64),
    /// Failsafe: hold heading and hover.
    Hover,
    /// Failsafe outlasted its limit: descend.
    Land,
    /// End the flight now (a signal, a shutdown).
    Stop,
}

/// A pilot's decision for one step.
#[derive(Debug, Clone, PartialEq)]
pub struct Decision {
    /// What the airframe does.
    pub action: Action,
    /// The command behind it, if one arrived.
    pub received: Option<Received>,
}

/// Errors of a pilot, boxed so each pilot keeps its own error type.
pub type PilotError = Box<dyn std::error::Error + Send + Sync>;

/// Something that decides each step's action: a model or a baseline in-process, or the
/// drone's link to its inference process.
pub trait Pilot {
    /// Decides step `ctx.seq`; may capture the step's frame from `camera` (at `ctx.pose`).
    fn decide(
        &mut self,
        ctx: &StepContext<'_>,
        camera: &mut dyn Camera,
    ) -> Result<Decision, PilotError>;
}

/// One step as it was flown, for an [`Observer`].
#[derive(Debug, Clone, Copy)]
pub struct StepRecord<'a> {
    /// The step's telemetry sample (the drone publishes exactly this).
    pub sample: &'a TelemetrySample,
    /// The step's camera frame (RGB8), when the observer asked for it and the pilot captured
    /// one.
    pub frame: Option<&'a [u8]>,
    /// Frame width, pixels.
    pub width: u32,
    /// Frame height, pixels.
    pub height: u32,
}

/// Watches the flight step by step (telemetry, thumbnails, progress).
pub trait Observer {
    /// Whether step `seq`'s frame should be kept for [`Observer::on_step`].
    fn wants_frame(&self, _seq: u64) -> bool {
        false
    }
    /// Called after every step.
    fn on_step(&mut self, _step: &StepRecord<'_>) {}
}

/// An observer that watches nothing.
#[derive(Debug, Default, Clone, Copy)]
pub struct NoObserver;

impl Observer for NoObserver {}

/// Why the loop stopped.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Ended {
    /// The completion rule ended it (see [`FlightSummary::metrics`]).
    Judged,
    /// The pilot said stop.
    Stopped,
    /// `max_steps` reached.
    StepLimit,
}

/// What a flight did.
#[derive(Debug, Clone, PartialEq)]
pub struct FlightSummary {
    /// Why the loop stopped.
    pub ended: Ended,
    /// Steps flown (hover and landing steps included).
    pub steps: u64,
    /// MWMD, MCTD, XTD and the outcome over every recorded position (the start and each
    /// step).
    pub metrics: FlightMetrics,
    /// Every recorded position, in order (the start, then one per step).
    pub positions: Vec<Point2<f64>>,
    /// The last pose.
    pub final_pose: Pose,
}

/// Errors of the flight loop.
#[derive(Debug, thiserror::Error)]
pub enum FlightError {
    /// Camera or motion.
    #[error(transparent)]
    Platform(#[from] PlatformError),
    /// The flight log.
    #[error(transparent)]
    Log(#[from] FlightLogError),
    /// The pilot failed.
    #[error("pilot: {0}")]
    Pilot(PilotError),
}

/// The camera handed to the pilot: keeps a copy of the frame when asked (for the log's
/// image stream and the observer), in a buffer reused step after step.
struct Keeper<'a> {
    inner: &'a mut dyn Camera,
    keep: bool,
    kept: &'a mut Vec<u8>,
    captured: bool,
}

impl Camera for Keeper<'_> {
    fn width(&self) -> u32 {
        self.inner.width()
    }
    fn height(&self) -> u32 {
        self.inner.height()
    }
    fn capture(&mut self, pose: &Pose, out: &mut [u8]) -> Result<(), PlatformError> {
        self.inner.capture(pose, out)?;
        if self.keep {
            self.kept.clear();
            self.kept.extend_from_slice(out);
            self.captured = true;
        }
        Ok(())
    }
}

/// Flies one flight from the motion's current pose until the completion rule, the pilot or
/// the step limit ends it.
pub fn fly(
    plan: &FlightPlan,
    camera: &mut dyn Camera,
    motion: &mut dyn Motion,
    pilot: &mut dyn Pilot,
    mut log: Option<&mut FlightLogWriter>,
    observer: &mut dyn Observer,
) -> Result<FlightSummary, FlightError> {
    let dt = plan.time_step_s;
    let mut metrics = OnlineMetrics::new(plan.route.waypoints.clone(), plan.completion);
    let mut pose = motion.pose();
    let mut positions = vec![pose.xy()];
    metrics.push(0.0, pose.xy());
    if let Some(l) = log.as_deref_mut() {
        l.write_pose(0.0, &pose)?;
    }
    let (w, h) = (camera.width(), camera.height());
    let image_every = log.as_ref().map_or(0, |l| l.config().image_every);
    let checkpoint_every = log
        .as_ref()
        .map_or(0, |l| l.config().checkpoint_every_steps);
    let mut kept = Vec::new();
    let mut last: Option<Received> = None;
    let mut seq = 0u64;
    let mut time_s = 0.0f64;
    let ended = loop {
        if metrics.completion().is_final() {
            break Ended::Judged;
        }
        if plan.max_steps.is_some_and(|m| seq >= m) {
            break Ended::StepLimit;
        }
        let log_image = image_every > 0 && seq.is_multiple_of(image_every);
        let mut cam = Keeper {
            inner: &mut *camera,
            keep: log_image || observer.wants_frame(seq),
            kept: &mut kept,
            captured: false,
        };
        let ctx = StepContext {
            seq,
            time_s,
            dt_s: dt,
            pose: &pose,
        };
        let decision = pilot.decide(&ctx, &mut cam).map_err(FlightError::Pilot)?;
        let captured = cam.captured;
        if let Some(r) = decision.received {
            if let Some(l) = log.as_deref_mut() {
                l.write_command(time_s, &r.command)?;
            }
            last = Some(r);
        }
        let (moved, mut state) = match decision.action {
            Action::Fly(yaw) => (motion.step(yaw, dt)?, FlightState::Flying),
            Action::Hover => (motion.hover(dt)?, FlightState::Failsafe),
            Action::Land => (motion.descend(dt)?, FlightState::Landing),
            Action::Stop => break Ended::Stopped,
        };
        let frame_time = time_s;
        time_s += dt;
        seq += 1;
        pose = moved.pose;
        positions.push(pose.xy());
        metrics.push(time_s, pose.xy());
        if let Some(c) = &moved.contact {
            let at = c.position;
            metrics.crash(
                frame_time + c.fraction * dt,
                [at.x, at.y, at.z],
                c.object.clone(),
            );
            tracing::warn!(drone = %plan.drone_id, object = %c.object, "collision: the flight ends crashed");
        }
        if moved.landed {
            metrics.landed_failsafe(time_s);
        }
        let completion = metrics.completion();
        if completion.is_final() {
            state = match completion {
                skylane_core::Completion::Crashed { .. } => FlightState::Crashed,
                skylane_core::Completion::LandedFailsafe { .. } => FlightState::LandedFailsafe,
                _ => FlightState::Done,
            };
        }
        let sample = TelemetrySample {
            format_version: TELEMETRY_VERSION,
            drone_id: plan.drone_id.clone(),
            flight_id: plan.flight_id.clone(),
            route: plan.route.name.clone(),
            seq: seq - 1,
            time_s,
            pose,
            last_command_rad: last.as_ref().map(|r| r.command.yaw_rad),
            model_sha256: last
                .as_ref()
                .map(|r| r.command.model_sha256.clone())
                .filter(|s| !s.is_empty()),
            model_version: last.as_ref().and_then(|r| r.model_version),
            model_status: last.as_ref().map(|r| r.model_status).unwrap_or_default(),
            state,
            outcome: completion.is_final().then(|| completion.clone()),
        };
        if let Some(l) = log.as_deref_mut() {
            l.write_pose(time_s, &pose)?;
            l.write_telemetry(&sample)?;
            if log_image && captured {
                l.write_image(frame_time, w, h, &kept)?;
            }
            if checkpoint_every > 0 && seq.is_multiple_of(checkpoint_every) {
                l.checkpoint()?;
            }
        }
        observer.on_step(&StepRecord {
            sample: &sample,
            frame: captured.then_some(kept.as_slice()),
            width: w,
            height: h,
        });
    };
    if let Some(l) = log {
        l.checkpoint()?;
    }
    Ok(FlightSummary {
        ended,
        steps: seq,
        metrics: metrics.snapshot(),
        positions,
        final_pose: pose,
    })
}
