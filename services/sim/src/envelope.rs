//! The navigation envelope (paper 3.3): the optimal path plus K auxiliary paths.
//!
//! Path 0 is the optimal path: the true waypoints, flown from the first waypoint facing the
//! second, without noise. Each auxiliary path `1..=K` gets
//! - its own waypoints: every true waypoint jittered by U[-1, 1] m per axis
//!   ([`params::ENVELOPE_POSITION_JITTER_M`]);
//! - heading jitter U[-0.1, 0.1] rad ([`params::ENVELOPE_HEADING_JITTER_RAD`]), applied
//!   twice: once to the initial heading, and again as a fresh perturbation added to the
//!   steering command of every step, so the frames' headings (and labels) spread over the
//!   whole jitter range along the path rather than only at its start.
//!
//! Every path is flown with the same [`SimMotion`] stepping API as closed-loop flights:
//! pure pursuit steers towards the path's own (jittered) next waypoint, and every frame is
//! labelled by a [`WaypointTracker`] against the route's TRUE waypoints. A path ends when
//! either tracker has passed its last waypoint, or at the route's time limit
//! ([`CompletionParams::for_route`]), so no path runs forever. Everything derives from one
//! seed through [`ChaCha8Rng`]: the same seed plans and flies the same envelope everywhere.

use crate::error::Result;
use crate::flight::{FlightConfig, Motion, SimMotion};
use nalgebra::Point2;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use skylane_core::{bearing, params, relative_yaw, CompletionParams, Pose, Route, WaypointTracker};

/// The jitter of the envelope paths.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EnvelopeJitter {
    /// Waypoint jitter, metres per axis, U[-j, j].
    pub position_m: f64,
    /// Heading jitter, radians, U[-j, j] (initial heading and every step).
    pub heading_rad: f64,
}

impl Default for EnvelopeJitter {
    fn default() -> Self {
        Self {
            position_m: params::ENVELOPE_POSITION_JITTER_M,
            heading_rad: params::ENVELOPE_HEADING_JITTER_RAD,
        }
    }
}

/// One planned path of the envelope.
#[derive(Debug, Clone, PartialEq)]
pub struct EnvelopePath {
    /// 0 = the optimal path, 1..=K auxiliary paths.
    pub index: u32,
    /// The waypoints this path steers towards (the true ones for path 0).
    pub waypoints: Vec<Point2<f64>>,
    /// Offset added to the initial heading, radians.
    pub initial_heading_offset_rad: f64,
    /// Bound of the per-step heading perturbation, radians (0 for path 0).
    pub step_heading_jitter_rad: f64,
    /// Seed of the per-step perturbations.
    pub noise_seed: u64,
}

impl EnvelopePath {
    /// The starting pose (x, y, yaw): the path's first waypoint, facing its second, plus the
    /// initial heading offset.
    pub fn start(&self) -> (f64, f64, f64) {
        let w = &self.waypoints;
        let yaw = bearing(&w[0], &w[1]) + self.initial_heading_offset_rad;
        (w[0].x, w[0].y, yaw)
    }
}

/// Plans the optimal path and `k` auxiliary paths with the paper's jitter.
pub fn plan(route: &Route, k: usize, seed: u64) -> Vec<EnvelopePath> {
    plan_with(route, k, seed, EnvelopeJitter::default())
}

/// Plans the optimal path and `k` auxiliary paths with explicit jitter.
pub fn plan_with(route: &Route, k: usize, seed: u64, jitter: EnvelopeJitter) -> Vec<EnvelopePath> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut out = Vec::with_capacity(k + 1);
    out.push(EnvelopePath {
        index: 0,
        waypoints: route.waypoints.clone(),
        initial_heading_offset_rad: 0.0,
        step_heading_jitter_rad: 0.0,
        noise_seed: 0,
    });
    let u = |rng: &mut ChaCha8Rng, a: f64| {
        if a > 0.0 {
            rng.random_range(-a..=a)
        } else {
            0.0
        }
    };
    for i in 1..=k {
        let waypoints = route
            .waypoints
            .iter()
            .map(|w| {
                let dx = u(&mut rng, jitter.position_m);
                let dy = u(&mut rng, jitter.position_m);
                Point2::new(w.x + dx, w.y + dy)
            })
            .collect();
        let initial = u(&mut rng, jitter.heading_rad);
        out.push(EnvelopePath {
            index: i as u32,
            waypoints,
            initial_heading_offset_rad: initial,
            step_heading_jitter_rad: jitter.heading_rad,
            noise_seed: rng.random(),
        });
    }
    out
}

/// One frame of a flown path: where the camera was and its label.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PathFrame {
    /// Index of the frame within its path.
    pub step: u32,
    /// Time since the path's start, seconds.
    pub time_s: f64,
    /// The camera's pose.
    pub pose: Pose,
    /// Relative yaw to the route's true next waypoint, radians.
    pub label_yaw_rad: f64,
    /// Index of that waypoint.
    pub next_waypoint: u32,
}

/// The most steps a path may take: the route's time limit over the time step.
pub fn max_steps(route: &Route, flight: &FlightConfig) -> u64 {
    (CompletionParams::for_route(route).time_limit_s / flight.time_step_s).ceil() as u64
}

/// Flies one envelope path; returns its frames, each labelled against the true waypoints.
pub fn fly(route: &Route, path: &EnvelopePath, flight: &FlightConfig) -> Result<Vec<PathFrame>> {
    let (x, y, yaw) = path.start();
    let mut drone = SimMotion::new(flight.clone(), x, y, yaw)?;
    let mut rng = ChaCha8Rng::seed_from_u64(path.noise_seed);
    let mut steer = WaypointTracker::default();
    let mut truth = WaypointTracker::default();
    let limit = max_steps(route, flight);
    let mut frames = Vec::new();
    let mut pose = drone.pose();
    loop {
        let label = truth.label(&route.waypoints, &pose);
        let target = steer.update(&path.waypoints, &pose.xy());
        if truth.finished() || steer.finished() || drone.steps() >= limit {
            break;
        }
        frames.push(PathFrame {
            step: frames.len() as u32,
            time_s: drone.time_s(),
            pose,
            label_yaw_rad: label,
            next_waypoint: truth.next() as u32,
        });
        let j = path.step_heading_jitter_rad;
        let noise = if j > 0.0 {
            rng.random_range(-j..=j)
        } else {
            0.0
        };
        let cmd = relative_yaw(&pose.xy(), pose.yaw, &path.waypoints[target]) + noise;
        pose = drone.step(cmd);
    }
    Ok(frames)
}

#[cfg(test)]
mod tests {
    use super::*;
    use skylane_core::{WorldKind, WorldSpec};

    fn route() -> Route {
        Route::new(
            "e",
            WorldSpec {
                kind: WorldKind::Blocks,
                seed: 1,
            },
            vec![
                Point2::new(0.0, 0.0),
                Point2::new(0.0, 12.0),
                Point2::new(10.0, 12.0),
                Point2::new(10.0, 0.0),
            ],
        )
        .expect("route")
    }

    #[test]
    fn plan_is_deterministic_and_within_jitter() {
        let r = route();
        let a = plan(&r, 16, 5);
        assert_eq!(a.len(), 17);
        assert_eq!(a, plan(&r, 16, 5));
        assert_ne!(a, plan(&r, 16, 6));
        assert_eq!(a[0].waypoints, r.waypoints);
        for p in &a[1..] {
            assert!(p.initial_heading_offset_rad.abs() <= params::ENVELOPE_HEADING_JITTER_RAD);
            for (w, t) in p.waypoints.iter().zip(&r.waypoints) {
                assert!((w.x - t.x).abs() <= 1.0 && (w.y - t.y).abs() <= 1.0);
            }
        }
    }

    #[test]
    fn flown_labels_agree_with_pose_geometry() {
        let r = route();
        let flight = FlightConfig::for_route(&r);
        for p in plan(&r, 4, 1) {
            let frames = fly(&r, &p, &flight).expect("fly");
            // About the route's length at 0.25 m per frame.
            assert!(frames.len() > 100 && frames.len() < 200, "{}", frames.len());
            assert!((frames.len() as u64) < max_steps(&r, &flight));
            for f in &frames {
                let w = r.waypoints[f.next_waypoint as usize];
                let expect = relative_yaw(&f.pose.xy(), f.pose.yaw, &w);
                assert!((f.label_yaw_rad - expect).abs() < 1e-12);
                // The envelope stays close to the route.
                let ct = skylane_core::nearest_leg_distance(&r.waypoints, &f.pose.xy());
                assert!(ct < 3.0, "path {} strays {ct} m", p.index);
            }
            // Waypoint indices only move forward.
            assert!(frames
                .windows(2)
                .all(|w| w[0].next_waypoint <= w[1].next_waypoint));
            assert_eq!(frames.last().map(|f| f.next_waypoint), Some(3));
        }
        let again = fly(&r, &plan(&r, 4, 1)[3], &flight).expect("fly");
        assert_eq!(again, fly(&r, &plan(&r, 4, 1)[3], &flight).expect("fly"));
    }

    #[test]
    fn optimal_path_labels_are_near_zero_on_straight_legs() {
        let r = route();
        let frames = fly(&r, &plan(&r, 0, 1)[0], &FlightConfig::for_route(&r)).expect("fly");
        assert!(frames[..30].iter().all(|f| f.label_yaw_rad.abs() < 1e-9));
    }
}
