//! One closed-loop flight in the one flight loop ([`skylane_flight::fly`]), with a pilot in
//! this process, and the start poses of a series of flights.

use crate::pilots::{Observation, Pilot};
use crate::EvalError;
use image::RgbImage;
use skylane_core::wire::{YawCommand, YAW_COMMAND_VERSION};
use skylane_core::{CompletionParams, Pose, Route};
use skylane_flight::{
    Action, Camera, Decision, FlightInfo, FlightLogConfig, FlightLogWriter, FlightPlan,
    FlightSummary, NoObserver, PilotError, Received, SimFlight, StepContext,
};
use skylane_sim::{FlightConfig, World};
use std::path::{Path, PathBuf};
use std::time::Instant;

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
    /// How the flight logs are written (the drone's defaults: images every 8th frame).
    pub log: FlightLogConfig,
    /// The judge: [`Judge::Strict`] unless comparing with the old one.
    pub judge: Judge,
    /// Fly every failed model flight again under [`Judge::Lenient`] and record what the old
    /// judge would have called it ([`crate::report::RunReport::lenient`]).
    pub compare_lenient: bool,
}

/// How flights are judged.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Judge {
    /// Every waypoint in order, collisions end the flight, drift, time limit.
    #[default]
    Strict,
    /// The judge skylane had before: no collisions, only the last waypoint, drift and time.
    /// For comparison only.
    Lenient,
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
            log: FlightLogConfig::default(),
            judge: Judge::Strict,
            compare_lenient: false,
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

/// What one flight did.
#[derive(Debug, Clone)]
pub struct FlightOutcome {
    /// The flight loop's summary: metrics, outcome, every recorded position.
    pub flight: FlightSummary,
    /// The flight log, if one was written.
    pub log: Option<PathBuf>,
}

/// An in-process pilot in the flight loop: renders the frame when the pilot needs one, asks
/// it for a yaw, and hands back the command as a drone's inference would (a non-finite yaw
/// holds the failsafe: hover, as on a drone).
struct InProcess<'a> {
    pilot: &'a mut dyn Pilot,
    frame: RgbImage,
    model_sha256: String,
    step_m: f64,
    max_turn_rad: f64,
}

impl skylane_flight::Pilot for InProcess<'_> {
    fn decide(
        &mut self,
        ctx: &StepContext<'_>,
        camera: &mut dyn Camera,
    ) -> Result<Decision, PilotError> {
        let t0 = Instant::now();
        let frame = if self.pilot.needs_frame() {
            camera.capture(ctx.pose, &mut self.frame)?;
            Some(&self.frame)
        } else {
            None
        };
        let obs = Observation {
            frame,
            true_pose: ctx.pose,
            dt_s: ctx.dt_s,
            step_m: self.step_m,
            max_turn_rad: self.max_turn_rad,
        };
        let yaw = self.pilot.command(&obs)?;
        let command = YawCommand {
            format_version: YAW_COMMAND_VERSION,
            frame_seq: ctx.seq,
            yaw_rad: yaw,
            model_sha256: self.model_sha256.clone(),
            compute_us: t0.elapsed().as_micros() as u64,
        };
        Ok(Decision {
            action: if yaw.is_finite() {
                Action::Fly(yaw)
            } else {
                Action::Hover
            },
            received: Some(Received {
                command,
                model_version: None,
                model_status: Default::default(),
            }),
        })
    }
}

/// Flies one closed-loop flight of `pilot` from `start` in `world` until the completion rule
/// ends it, writing the flight log to `log_path` (the drones' layout). `model_sha256` names
/// the model in the log's commands (empty for baselines).
#[allow(clippy::too_many_arguments)]
pub fn fly(
    route: &Route,
    world: &World,
    camera: &mut dyn Camera,
    pilot: &mut dyn Pilot,
    model_sha256: &str,
    cfg: &EvalConfig,
    start: Pose,
    flight_seed: u64,
    log_path: Option<&Path>,
) -> Result<FlightOutcome, EvalError> {
    let mut motion = SimFlight::with_config(cfg.flight.clone(), world, start)?;
    let mut completion = cfg.completion;
    if cfg.judge == Judge::Lenient {
        motion = motion.without_collisions();
        // Every intermediate waypoint counts as passed at once: only the last one is judged.
        completion.waypoint_radius_m = f64::INFINITY;
    }
    pilot.reset(&nominal_start(route), flight_seed);
    let flight_id = log_path
        .and_then(|p| p.file_stem())
        .map_or_else(|| "eval".to_string(), |s| s.to_string_lossy().into_owned());
    let plan = FlightPlan {
        drone_id: pilot.name().to_string(),
        flight_id: flight_id.clone(),
        route: route.clone(),
        time_step_s: cfg.flight.time_step_s,
        completion,
        // The time limit ends every flight; this only bounds a pilot that hovers for ever.
        max_steps: Some((cfg.completion.time_limit_s / cfg.flight.time_step_s).ceil() as u64 + 1),
    };
    let mut log = match log_path {
        Some(p) => Some(FlightLogWriter::create(
            p,
            &FlightInfo {
                log_version: skylane_flight::log::FLIGHT_LOG_VERSION,
                drone_id: plan.drone_id.clone(),
                flight_id,
                route_toml: route.to_toml(),
                clock: "eval".into(),
                time_step_s: plan.time_step_s,
                start,
                start_unix_ns: skylane_flight::unix_ns(),
            },
            cfg.log,
        )?),
        None => None,
    };
    let mut in_process = InProcess {
        pilot,
        frame: RgbImage::new(camera.width(), camera.height()),
        model_sha256: model_sha256.to_string(),
        step_m: cfg.flight.speed_mps * cfg.flight.time_step_s,
        max_turn_rad: cfg.flight.max_turn_per_step(),
    };
    let mut flight = skylane_flight::fly(
        &plan,
        camera,
        &mut motion,
        &mut in_process,
        log.as_mut(),
        &mut NoObserver,
    )?;
    // A flight the step bound stopped is judged as out of time.
    if !flight.metrics.completion.is_final() {
        let t = flight.steps as f64 * plan.time_step_s;
        flight.metrics.completion = skylane_core::Completion::TimedOut { time_s: t };
    }
    let log = match log {
        Some(l) => Some(l.finish()?),
        None => None,
    };
    Ok(FlightOutcome { flight, log })
}

/// Reads the positions of `/drone/pose` back from a flight log, in order.
pub fn read_log_positions(path: &Path) -> Result<Vec<nalgebra::Point2<f64>>, EvalError> {
    Ok(skylane_flight::read_flight_log(path)?.positions())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pilots::OraclePilot;
    use nalgebra::Point2;
    use skylane_core::{bearing, wrap_angle, Completion, WorldKind, WorldSpec};
    use skylane_flight::SimCamera;

    fn route() -> Route {
        Route::new(
            "outcomes",
            WorldSpec {
                kind: WorldKind::Blocks,
                seed: 5,
            },
            vec![
                Point2::new(0.0, 0.0),
                Point2::new(0.0, 15.0),
                Point2::new(12.0, 15.0),
                Point2::new(12.0, 30.0),
            ],
        )
        .expect("route")
    }

    /// Steers straight at one point, whatever the route.
    struct Towards(Point2<f64>);
    impl Pilot for Towards {
        fn name(&self) -> &str {
            "towards"
        }
        fn needs_frame(&self) -> bool {
            false
        }
        fn reset(&mut self, _: &Pose, _: u64) {}
        fn command(&mut self, o: &Observation<'_>) -> Result<f64, EvalError> {
            Ok(wrap_angle(
                bearing(&o.true_pose.xy(), &self.0) - o.true_pose.yaw,
            ))
        }
    }

    /// Answers NaN: the flight holds the failsafe (hovers).
    struct Silent;
    impl Pilot for Silent {
        fn name(&self) -> &str {
            "silent"
        }
        fn needs_frame(&self) -> bool {
            false
        }
        fn reset(&mut self, _: &Pose, _: u64) {}
        fn command(&mut self, _: &Observation<'_>) -> Result<f64, EvalError> {
            Ok(f64::NAN)
        }
    }

    fn fly_with(world: &World, pilot: &mut dyn Pilot, judge: Judge) -> FlightOutcome {
        let r = route();
        let mut cam = SimCamera::new(world, 64, 36).expect("camera (needs mesa-vulkan-drivers)");
        let mut cfg = EvalConfig::for_route(&r);
        cfg.judge = judge;
        fly(
            &r,
            world,
            &mut cam,
            pilot,
            "",
            &cfg,
            nominal_start(&r),
            0,
            None,
        )
        .expect("flight")
    }

    fn clear_world() -> World {
        let mut w = World::generate(&route()).expect("world");
        w.blocks.clear();
        w
    }

    #[test]
    fn every_outcome_of_the_strict_judge() {
        let w = clear_world();
        let r = route();
        // Completed: the oracle passes every waypoint.
        let o = fly_with(&w, &mut OraclePilot::new(&r), Judge::Strict);
        assert_eq!(o.flight.metrics.completion.outcome(), "completed");
        assert_eq!(o.flight.metrics.waypoints_passed, 4);
        // Crashed: a box across the first leg.
        let mut walled = w.clone();
        walled.blocks.push(skylane_sim::world::Block {
            base: [0.0, 8.0, 0.0],
            size: [4.0, 0.5, 10.0],
            rotation: 0.0,
            color_a: [0.5; 3],
            color_b: [0.5; 3],
            pattern: skylane_sim::world::Pattern::Solid,
            kind: skylane_sim::BlockKind::Building,
        });
        let o = fly_with(&walled, &mut OraclePilot::new(&r), Judge::Strict);
        match &o.flight.metrics.completion {
            Completion::Crashed {
                object, position, ..
            } => {
                assert_eq!(object, &format!("block {}", walled.blocks.len() - 1));
                assert!(
                    (position[1] - (8.0 - 0.25 - 0.3)).abs() < 1e-6,
                    "{position:?}"
                );
            }
            other => panic!("expected a crash, got {other:?}"),
        }
        // The old judge flew through it.
        let lenient = fly_with(&walled, &mut OraclePilot::new(&r), Judge::Lenient);
        assert_eq!(lenient.flight.metrics.completion.outcome(), "completed");
        // Missed waypoint: straight at the last waypoint, cutting out (0, 15) and (12, 15).
        let o = fly_with(&w, &mut Towards(Point2::new(12.0, 30.0)), Judge::Strict);
        assert_eq!(
            o.flight.metrics.completion,
            match o.flight.metrics.completion {
                Completion::MissedWaypoint { time_s, .. } =>
                    Completion::MissedWaypoint { time_s, index: 1 },
                ref other => panic!("expected a missed waypoint, got {other:?}"),
            }
        );
        // ... which the old judge called completed.
        let lenient = fly_with(&w, &mut Towards(Point2::new(12.0, 30.0)), Judge::Lenient);
        assert_eq!(lenient.flight.metrics.completion.outcome(), "completed");
        // Drifted: due west, away from every leg.
        let o = fly_with(&w, &mut Towards(Point2::new(-100.0, 0.0)), Judge::Strict);
        assert_eq!(o.flight.metrics.completion.outcome(), "drifted");
        // Timed out: a pilot that never answers hovers until the time limit.
        let o = fly_with(&w, &mut Silent, Judge::Strict);
        assert_eq!(o.flight.metrics.completion.outcome(), "timed_out");
    }
}
