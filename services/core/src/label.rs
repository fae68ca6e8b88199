//! The training label: the relative yaw from the drone's heading to the route's *true* next
//! waypoint, and the rule that decides which waypoint is "next".
//!
//! ## The "next waypoint" rule
//! A [`WaypointTracker`] starts with waypoint 1 as "next" (waypoint 0 is the start) and
//! moves on from waypoint `k` to `k + 1` as soon as either holds:
//! 1. the drone is within [`params::WAYPOINT_ADVANCE_RADIUS_M`] of waypoint `k`, or
//! 2. the drone has crossed the *switching line* of waypoint `k`: the line through `w_k`
//!    that bisects the turn there. Its normal is `n = normalize(u_in + u_out)` with `u_in`,
//!    `u_out` the unit directions of the legs into and out of `w_k` (for a U-turn, and for
//!    the last waypoint, `n = u_in`); the line is crossed when `(p - w_k) · n >= 0`.
//!
//! The rule depends only on where the drone has been, never on where it meant to go, so it
//! is well defined anywhere: on the optimal path, on a jittered envelope path (which passes
//! near, not through, the true waypoints), and in a closed-loop flight that drifts. Several
//! waypoints may be passed in one update. After the last waypoint is passed the tracker is
//! [`finished`](WaypointTracker::finished) and keeps pointing at the last waypoint.

use crate::geometry::{bearing, wrap_angle, Pose};
use crate::params;
use nalgebra::{Point2, Vector2};

/// The signed angle from the heading `yaw` to the direction from `position` to `target`,
/// wrapped to (-π, π]. Positive means the target lies clockwise (to the right).
pub fn relative_yaw(position: &Point2<f64>, yaw: f64, target: &Point2<f64>) -> f64 {
    wrap_angle(bearing(position, target) - yaw)
}

/// Decides which waypoint is "next" as a drone moves (see the module doc for the rule).
#[derive(Debug, Clone, PartialEq)]
pub struct WaypointTracker {
    next: usize,
    finished: bool,
    advance_radius_m: f64,
}

impl Default for WaypointTracker {
    fn default() -> Self {
        Self::new(params::WAYPOINT_ADVANCE_RADIUS_M)
    }
}

impl WaypointTracker {
    /// A tracker at the start of a route, with the given advance radius (metres).
    pub fn new(advance_radius_m: f64) -> Self {
        Self {
            next: 1,
            finished: false,
            advance_radius_m,
        }
    }

    /// The index of the next waypoint.
    pub fn next(&self) -> usize {
        self.next
    }

    /// Whether the drone has passed the last waypoint.
    pub fn finished(&self) -> bool {
        self.finished
    }

    /// Moves the tracker on for a new drone position; returns the next waypoint's index.
    pub fn update(&mut self, waypoints: &[Point2<f64>], p: &Point2<f64>) -> usize {
        let n = waypoints.len();
        if n < 2 {
            return 0;
        }
        self.next = self.next.min(n - 1);
        while !self.finished {
            let k = self.next;
            let wk = waypoints[k];
            let near = (p - wk).norm() <= self.advance_radius_m;
            let crossed = (p - wk).dot(&switching_normal(waypoints, k)) >= 0.0;
            if !(near || crossed) {
                break;
            }
            if k + 1 == n {
                self.finished = true;
            } else {
                self.next = k + 1;
            }
        }
        self.next
    }

    /// Moves the tracker on for `pose` and returns the label: the relative yaw to the next
    /// waypoint.
    pub fn label(&mut self, waypoints: &[Point2<f64>], pose: &Pose) -> f64 {
        let p = pose.xy();
        let k = self.update(waypoints, &p);
        relative_yaw(
            &p,
            pose.yaw,
            &waypoints[k.min(waypoints.len().saturating_sub(1))],
        )
    }
}

/// The normal of waypoint `k`'s switching line (k >= 1).
fn switching_normal(w: &[Point2<f64>], k: usize) -> Vector2<f64> {
    let u_in = unit(w[k] - w[k - 1]);
    if k + 1 >= w.len() {
        return u_in;
    }
    let u_out = unit(w[k + 1] - w[k]);
    let s = u_in + u_out;
    if s.norm() < 1e-9 {
        u_in
    } else {
        s / s.norm()
    }
}

fn unit(v: Vector2<f64>) -> Vector2<f64> {
    let n = v.norm();
    if n > 0.0 {
        v / n
    } else {
        v
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;
    use proptest::prelude::*;
    use std::f64::consts::{FRAC_PI_2, PI};

    fn l_route() -> Vec<Point2<f64>> {
        vec![
            Point2::new(0.0, 0.0),
            Point2::new(0.0, 10.0),
            Point2::new(10.0, 10.0),
        ]
    }

    #[test]
    fn label_geometry() {
        let w = l_route();
        let mut t = WaypointTracker::default();
        // At the start facing north: the next waypoint is straight ahead.
        assert_relative_eq!(t.label(&w, &Pose::new(0.0, 0.0, 5.0, 0.0)), 0.0);
        // Facing east at the start: the waypoint is 90° to the left.
        let mut t = WaypointTracker::default();
        assert_relative_eq!(
            t.label(&w, &Pose::new(0.0, 0.0, 5.0, FRAC_PI_2)),
            -FRAC_PI_2
        );
        // Offset 1 m east, 5 m north, facing north: target is up-left.
        let mut t = WaypointTracker::default();
        let y = t.label(&w, &Pose::new(1.0, 5.0, 5.0, 0.0));
        assert_relative_eq!(y, (-1.0f64).atan2(5.0), epsilon = 1e-12);
    }

    #[test]
    fn advances_at_corner_and_finishes() {
        let w = l_route();
        let mut t = WaypointTracker::default();
        assert_eq!(t.update(&w, &Point2::new(0.0, 5.0)), 1);
        // Within the advance radius of waypoint 1.
        assert_eq!(t.update(&w, &Point2::new(0.0, 9.5)), 2);
        assert!(!t.finished());
        // Crossing the last waypoint's line.
        t.update(&w, &Point2::new(10.5, 12.0));
        assert!(t.finished());
        assert_eq!(t.next(), 2);
    }

    #[test]
    fn advances_by_crossing_bisector_off_path() {
        let w = l_route();
        let mut t = WaypointTracker::default();
        // 2 m outside the corner, past the bisector (x - 0) + (y - 10) >= 0.
        assert_eq!(t.update(&w, &Point2::new(-2.0, 11.0)), 1);
        assert_eq!(t.update(&w, &Point2::new(-1.0, 11.5)), 2);
    }

    #[test]
    fn label_behind_is_pi() {
        let w = l_route();
        let mut t = WaypointTracker::default();
        let y = t.label(&w, &Pose::new(0.0, -5.0, 5.0, PI));
        assert_relative_eq!(y, PI);
    }

    proptest! {
        #[test]
        fn labels_lie_in_half_open_interval(
            x in -200.0f64..200.0, y in -200.0f64..200.0, yaw in -50.0f64..50.0
        ) {
            let w = l_route();
            let mut t = WaypointTracker::default();
            let l = t.label(&w, &Pose { x, y, z: 5.0, yaw });
            prop_assert!(l > -PI && l <= PI, "label {l}");
        }
    }
}
