//! One closed-loop flight, and the start poses of a series of them.

use crate::pilots::{Observation, Pilot};
use crate::EvalError;
use nalgebra::Point2;
use serde::Serialize;
use skylane_core::{Completion, CompletionParams, FlightMetrics, OnlineMetrics, Pose, Route};
use skylane_dataset::{LogWriter, TopicKind};
use skylane_sim::{Camera, FlightConfig, Motion, SimMotion};
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

/// Topic of the commands in a flight log (JSON [`CommandRecord`]).
pub const TOPIC_COMMAND: &str = "/command";
/// Uncompressed bytes per chunk of an evaluation flight log.
pub const EVAL_LOG_CHUNK_BYTES: u64 = 256 << 10;

/// How a series of evaluation flights is flown.
#[derive(Debug, Clone)]
pub struct EvalConfig {
    /// Flights per pilot.
    pub runs: usize,
    /// Displace the start by U[-1, 1] m per axis and U[-0.1, 0.1] rad (paper 5).
    pub random_start: bool,
    /// Seed of the random starts (run `i` uses `seed + i`).
    pub seed: u64,
    /// The flight's motion.
    pub flight: FlightConfig,
    /// When a flight has completed or failed.
    pub completion: CompletionParams,
}

impl EvalConfig {
    /// The paper's settings for a route: one run, nominal start.
    pub fn for_route(route: &Route) -> Self {
        Self {
            runs: 1,
            random_start: false,
            seed: 0,
            flight: FlightConfig::for_route(route),
            completion: CompletionParams::for_route(route),
        }
    }
}

/// The nominal start: the first waypoint, facing the second.
pub fn nominal_start(route: &Route) -> Pose {
    skylane_sim::start_pose(route, None)
}

/// The start of run `run`: nominal, or displaced as in the paper's section 5 (seed
/// `seed + run`; the drone's `--start-seed` with that value starts at the same pose).
pub fn start_pose(route: &Route, random: bool, seed: u64, run: usize) -> Pose {
    skylane_sim::start_pose(route, random.then(|| seed.wrapping_add(run as u64)))
}

/// A command as logged.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct CommandRecord {
    /// Step index.
    pub step: u64,
    /// Seconds since the start.
    pub time_s: f64,
    /// The pilot's yaw command, radians.
    pub yaw_rad: f64,
}

/// What one flight did.
#[derive(Debug, Clone)]
pub struct FlightOutcome {
    /// Figures of the flight (MWMD, MCTD, completion).
    pub metrics: FlightMetrics,
    /// Every recorded position (the start, then one per step).
    pub positions: Vec<Point2<f64>>,
    /// Steps flown.
    pub steps: u64,
    /// The flight log, if one was written.
    pub log: Option<PathBuf>,
}

/// Flies one closed-loop flight from `start` until the completion rule ends it.
///
/// The recorded positions are the start and the pose after every step; exactly these go
/// into the metrics and into the flight log's `/drone/pose`, so the log recomputes the
/// report's figures.
pub fn fly(
    route: &Route,
    camera: &mut dyn Camera,
    pilot: &mut dyn Pilot,
    cfg: &EvalConfig,
    start: Pose,
    flight_seed: u64,
    log_path: Option<&Path>,
) -> Result<FlightOutcome, EvalError> {
    let mut motion = SimMotion::new(cfg.flight.clone(), start.x, start.y, start.yaw)?;
    let mut metrics = OnlineMetrics::new(route.waypoints.clone(), cfg.completion);
    pilot.reset(&nominal_start(route), flight_seed);
    let mut log = match log_path {
        Some(p) => Some(FlightLog::create(p)?),
        None => None,
    };
    let dt = cfg.flight.time_step_s;
    let mut pose = motion.pose();
    let mut positions = vec![pose.xy()];
    metrics.push(0.0, pose.xy());
    if let Some(l) = log.as_mut() {
        l.pose(0, 0.0, &pose)?;
    }
    let max_steps = (cfg.completion.time_limit_s / dt).ceil() as u64 + 1;
    let mut step = 0u64;
    while !metrics.completion().is_final() && step < max_steps {
        let frame = if pilot.needs_frame() {
            Some(camera.capture(&pose)?)
        } else {
            None
        };
        let obs = Observation {
            frame: frame.as_ref(),
            true_pose: &pose,
            dt_s: dt,
            step_m: cfg.flight.speed_mps * dt,
            max_turn_rad: cfg.flight.max_turn_per_step(),
        };
        let cmd = pilot.command(&obs)?;
        pose = motion.step(cmd);
        step += 1;
        let t = motion.time_s();
        positions.push(pose.xy());
        metrics.push(t, pose.xy());
        if let Some(l) = log.as_mut() {
            l.command(step, t, cmd)?;
            l.pose(step, t, &pose)?;
        }
    }
    let log = match log {
        Some(l) => Some(l.finish()?),
        None => None,
    };
    let mut m = metrics.snapshot();
    if !m.completion.is_final() {
        m.completion = Completion::TimedOut {
            time_s: motion.time_s(),
        };
    }
    Ok(FlightOutcome {
        metrics: m,
        positions,
        steps: step,
        log,
    })
}

/// An evaluation flight log: `/drone/pose` (Foxglove PoseInFrame) and `/command` (JSON).
struct FlightLog {
    writer: LogWriter<BufWriter<File>>,
    path: PathBuf,
    pose_ch: u16,
    cmd_ch: u16,
}

impl FlightLog {
    fn create(path: &Path) -> Result<Self, EvalError> {
        let file = File::create(path).map_err(|source| EvalError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        let mut writer = LogWriter::new(BufWriter::new(file), path, EVAL_LOG_CHUNK_BYTES)?;
        let pose_ch = writer.add_topic(skylane_dataset::TOPIC_POSE, TopicKind::PoseInFrame)?;
        let cmd_ch = writer.add_topic(TOPIC_COMMAND, TopicKind::Json("skylane.Command"))?;
        Ok(Self {
            writer,
            path: path.to_path_buf(),
            pose_ch,
            cmd_ch,
        })
    }

    fn t_ns(t: f64) -> u64 {
        (t * 1e9).round() as u64
    }

    fn pose(&mut self, step: u64, t: f64, pose: &Pose) -> Result<(), EvalError> {
        Ok(self
            .writer
            .write_pose(self.pose_ch, step as u32, Self::t_ns(t), pose)?)
    }

    fn command(&mut self, step: u64, t: f64, yaw: f64) -> Result<(), EvalError> {
        let rec = CommandRecord {
            step,
            time_s: t,
            yaw_rad: yaw,
        };
        Ok(self
            .writer
            .write_json(self.cmd_ch, step as u32, Self::t_ns(t), &rec)?)
    }

    fn finish(self) -> Result<PathBuf, EvalError> {
        self.writer.finish()?;
        Ok(self.path)
    }
}

/// Reads the positions of `/drone/pose` back from a flight log, in order.
pub fn read_log_positions(path: &Path) -> Result<Vec<Point2<f64>>, EvalError> {
    let bytes = std::fs::read(path).map_err(|source| EvalError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    let stream = mcap::MessageStream::new(&bytes)
        .map_err(|e| EvalError::Config(format!("{}: {e}", path.display())))?;
    let mut out = Vec::new();
    for m in stream {
        let m = m.map_err(|e| EvalError::Config(format!("{}: {e}", path.display())))?;
        if m.channel.topic == skylane_dataset::TOPIC_POSE {
            let p = skylane_dataset::msgs::decode_pose(&m.data)
                .map_err(|e| EvalError::Config(format!("{}: {e}", path.display())))?;
            out.push(p.xy());
        }
    }
    Ok(out)
}
