//! The paper's metrics (section 3.4), exactly as `DESIGN.md` defines them, in two forms:
//! batch functions over a whole flight, and [`OnlineMetrics`], which takes one position at
//! a time (what the fleet's telemetry service runs) and gives the same figures.
//!
//! - **Route length**: the sum of Euclidean distances between consecutive waypoints.
//! - **SAC** (Sum of Angle Change): the sum over consecutive legs of |Δ angle| of the leg
//!   directions measured from the y-axis, each difference wrapped to (-π, π].
//! - **MWMD** (Mean Waypoints Minimum Distance): for each waypoint, the distance to the
//!   nearest position the drone reached; the mean over waypoints.
//! - **MCTD** (Mean Cross Track Distance): for each recorded position, the distance to the
//!   segment between the two waypoints closest to it; the mean over the flight. "The two
//!   waypoints" are read as a pair of *consecutive* waypoints — a leg of the route — so the
//!   cross-track distance is the distance to the nearest leg. (Read as the two individually
//!   nearest waypoints, a position exactly on a short leg next to a long one would measure
//!   metres off the route; the paper's "the next two closest waypoints" and the requirement
//!   that positions on the route score 0 both say leg.)
//!
//! Distances are horizontal (x, y): the flight height is fixed.

use crate::geometry::{bearing, wrap_angle};
use crate::params;
use crate::route::Route;
use nalgebra::Point2;
use serde::{Deserialize, Serialize};

/// Sum of the Euclidean distances between consecutive waypoints, metres.
pub fn route_length(waypoints: &[Point2<f64>]) -> f64 {
    waypoints.windows(2).map(|p| (p[1] - p[0]).norm()).sum()
}

/// Sum of Angle Change, radians: Σ |wrap(θ_{i+1} − θ_i)| over consecutive legs, with θ the
/// leg's direction from the y-axis.
pub fn sum_of_angle_change(waypoints: &[Point2<f64>]) -> f64 {
    let dirs: Vec<f64> = waypoints
        .windows(2)
        .map(|p| bearing(&p[0], &p[1]))
        .collect();
    dirs.windows(2).map(|d| wrap_angle(d[1] - d[0]).abs()).sum()
}

/// Distance from `p` to the segment `a`–`b`.
pub fn point_segment_distance(p: &Point2<f64>, a: &Point2<f64>, b: &Point2<f64>) -> f64 {
    let ab = b - a;
    let len2 = ab.norm_squared();
    if len2 == 0.0 {
        return (p - a).norm();
    }
    let t = ((p - a).dot(&ab) / len2).clamp(0.0, 1.0);
    (p - (a + ab * t)).norm()
}

/// Cross-track distance of one position: the distance to the nearest leg (the segment
/// between the two consecutive waypoints closest to it). With a single waypoint it is the
/// distance to it; with none it is infinite.
pub fn cross_track_distance(waypoints: &[Point2<f64>], p: &Point2<f64>) -> f64 {
    match waypoints.len() {
        0 => f64::INFINITY,
        1 => (p - waypoints[0]).norm(),
        _ => waypoints
            .windows(2)
            .map(|w| point_segment_distance(p, &w[0], &w[1]))
            .fold(f64::INFINITY, f64::min),
    }
}

/// Mean Waypoints Minimum Distance, metres; `None` for an empty flight.
pub fn mwmd(waypoints: &[Point2<f64>], positions: &[Point2<f64>]) -> Option<f64> {
    if positions.is_empty() || waypoints.is_empty() {
        return None;
    }
    let total: f64 = waypoints
        .iter()
        .map(|w| {
            positions
                .iter()
                .map(|p| (p - w).norm())
                .fold(f64::INFINITY, f64::min)
        })
        .sum();
    Some(total / waypoints.len() as f64)
}

/// Mean Cross Track Distance, metres; `None` for an empty flight.
pub fn mctd(waypoints: &[Point2<f64>], positions: &[Point2<f64>]) -> Option<f64> {
    if positions.is_empty() {
        return None;
    }
    let total: f64 = positions
        .iter()
        .map(|p| cross_track_distance(waypoints, p))
        .sum();
    Some(total / positions.len() as f64)
}

/// The limits that decide whether a flight completed the route.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct CompletionParams {
    /// The flight must come within this distance of the last waypoint, metres.
    pub goal_radius_m: f64,
    /// The flight fails once its cross-track distance exceeds this, metres.
    pub max_cross_track_m: f64,
    /// The flight fails when it has not completed after this many seconds.
    pub time_limit_s: f64,
}

impl CompletionParams {
    /// The defaults of [`params`] for a route: the time limit scales with its nominal time.
    pub fn for_route(route: &Route) -> Self {
        Self {
            goal_radius_m: params::GOAL_RADIUS_M,
            max_cross_track_m: params::MAX_CROSS_TRACK_M,
            time_limit_s: route.nominal_time_s() * params::TIME_LIMIT_FACTOR
                + params::TIME_LIMIT_SLACK_S,
        }
    }
}

/// Where a flight stands against the completion rule.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "status", rename_all = "snake_case")]
pub enum Completion {
    /// Still flying: neither completed nor failed.
    InProgress,
    /// Reached the last waypoint within the goal radius; `time_s` is the time of the
    /// closest approach (the flight is judged complete once it moves away again).
    Completed {
        /// Seconds since the start.
        time_s: f64,
    },
    /// Drifted further than the cross-track limit.
    Drifted {
        /// Seconds since the start.
        time_s: f64,
        /// The cross-track distance that broke the limit, metres.
        cross_track_m: f64,
    },
    /// Ran out of time.
    TimedOut {
        /// Seconds since the start.
        time_s: f64,
    },
}

impl Completion {
    /// The flight is over (completed or failed).
    pub fn is_final(&self) -> bool {
        !matches!(self, Completion::InProgress)
    }
    /// The flight completed the route.
    pub fn is_completed(&self) -> bool {
        matches!(self, Completion::Completed { .. })
    }
}

/// A flight's figures.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct FlightMetrics {
    /// Mean Waypoints Minimum Distance, metres (NaN before the first position).
    pub mwmd_m: f64,
    /// Mean Cross Track Distance, metres (NaN before the first position).
    pub mctd_m: f64,
    /// The largest cross-track distance seen, metres.
    pub max_cross_track_m: f64,
    /// Positions taken.
    pub samples: u64,
    /// Completion status.
    pub completion: Completion,
}

/// The metrics of one flight, computed one position at a time.
///
/// Memory is O(waypoints): it keeps the nearest distance to each waypoint, a running sum of
/// cross-track distances and the completion state.
#[derive(Debug, Clone)]
pub struct OnlineMetrics {
    waypoints: Vec<Point2<f64>>,
    min_dist: Vec<f64>,
    ctd_sum: f64,
    max_ctd: f64,
    samples: u64,
    params: CompletionParams,
    completion: Completion,
    /// Closest approach to the last waypoint since entering the goal radius: (distance, time).
    goal_best: Option<(f64, f64)>,
}

impl OnlineMetrics {
    /// Starts the metrics of a flight along `waypoints`.
    pub fn new(waypoints: Vec<Point2<f64>>, params: CompletionParams) -> Self {
        let n = waypoints.len();
        Self {
            waypoints,
            min_dist: vec![f64::INFINITY; n],
            ctd_sum: 0.0,
            max_ctd: 0.0,
            samples: 0,
            params,
            completion: Completion::InProgress,
            goal_best: None,
        }
    }

    /// Starts the metrics of a flight along `route` with its default completion limits.
    pub fn for_route(route: &Route) -> Self {
        Self::new(route.waypoints.clone(), CompletionParams::for_route(route))
    }

    /// Takes the position reached at `time_s` seconds after the start; returns the
    /// completion status. Positions after the flight became final still count in MWMD and
    /// MCTD, but do not change the status.
    pub fn push(&mut self, time_s: f64, p: Point2<f64>) -> Completion {
        for (m, w) in self.min_dist.iter_mut().zip(&self.waypoints) {
            *m = m.min((p - w).norm());
        }
        let ctd = cross_track_distance(&self.waypoints, &p);
        self.ctd_sum += ctd;
        self.max_ctd = self.max_ctd.max(ctd);
        self.samples += 1;
        if !self.completion.is_final() {
            let d_goal = self
                .waypoints
                .last()
                .map(|g| (p - g).norm())
                .unwrap_or(f64::INFINITY);
            self.completion = match self.goal_best {
                // Inside the goal radius: complete at the closest approach, once the
                // distance to the goal grows again (or time runs out).
                Some((best, t_best)) => {
                    if d_goal > best || time_s > self.params.time_limit_s {
                        Completion::Completed { time_s: t_best }
                    } else {
                        self.goal_best = Some((d_goal, time_s));
                        Completion::InProgress
                    }
                }
                None if d_goal <= self.params.goal_radius_m => {
                    self.goal_best = Some((d_goal, time_s));
                    Completion::InProgress
                }
                None if ctd > self.params.max_cross_track_m => Completion::Drifted {
                    time_s,
                    cross_track_m: ctd,
                },
                None if time_s > self.params.time_limit_s => Completion::TimedOut { time_s },
                None => Completion::InProgress,
            };
        }
        self.completion
    }

    /// The completion status so far.
    pub fn completion(&self) -> Completion {
        self.completion
    }

    /// MWMD so far, metres (NaN before the first position).
    pub fn mwmd(&self) -> f64 {
        if self.samples == 0 {
            return f64::NAN;
        }
        self.min_dist.iter().sum::<f64>() / self.min_dist.len() as f64
    }

    /// MCTD so far, metres (NaN before the first position).
    pub fn mctd(&self) -> f64 {
        if self.samples == 0 {
            return f64::NAN;
        }
        self.ctd_sum / self.samples as f64
    }

    /// All figures so far.
    pub fn snapshot(&self) -> FlightMetrics {
        FlightMetrics {
            mwmd_m: self.mwmd(),
            mctd_m: self.mctd(),
            max_cross_track_m: self.max_ctd,
            samples: self.samples,
            completion: self.completion,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;
    use nalgebra::{Isometry2, Vector2};
    use proptest::prelude::*;
    use std::f64::consts::{FRAC_PI_2, PI};

    fn pts(v: &[(f64, f64)]) -> Vec<Point2<f64>> {
        v.iter().map(|&(x, y)| Point2::new(x, y)).collect()
    }

    #[test]
    fn square_route() {
        // A closed 10 m square, clockwise: north, east, south, west.
        let w = pts(&[(0., 0.), (0., 10.), (10., 10.), (10., 0.), (0., 0.)]);
        assert_relative_eq!(route_length(&w), 40.0);
        // Three right turns of π/2.
        assert_relative_eq!(sum_of_angle_change(&w), 3.0 * FRAC_PI_2, epsilon = 1e-12);
    }

    #[test]
    fn l_route_and_turn_sign_does_not_matter() {
        let right = pts(&[(0., 0.), (0., 3.), (4., 3.)]);
        let left = pts(&[(0., 0.), (0., 3.), (-4., 3.)]);
        assert_relative_eq!(route_length(&right), 7.0);
        assert_relative_eq!(sum_of_angle_change(&right), FRAC_PI_2, epsilon = 1e-12);
        assert_relative_eq!(sum_of_angle_change(&left), FRAC_PI_2, epsilon = 1e-12);
        // A zigzag: +π/2 then -π/2 counts π, not 0.
        let zig = pts(&[(0., 0.), (0., 1.), (1., 1.), (1., 2.)]);
        assert_relative_eq!(sum_of_angle_change(&zig), PI, epsilon = 1e-12);
        // Heading wrap: legs at +170° and -170° differ by 20°, not 340°.
        let a = 170f64.to_radians();
        let wrap = pts(&[
            (0., 0.),
            (a.sin(), a.cos()),
            (a.sin() - a.sin(), 2.0 * a.cos()),
        ]);
        assert_relative_eq!(
            sum_of_angle_change(&wrap),
            20f64.to_radians(),
            epsilon = 1e-9
        );
    }

    #[test]
    fn flight_that_cuts_a_corner() {
        // L route; the flight goes straight from (0,0) towards (10,10) diagonally, never
        // touching the corner (0,10), and ends at (10,10).
        let w = pts(&[(0., 0.), (0., 10.), (10., 10.)]);
        let flight = pts(&[(0., 0.), (5., 5.), (10., 10.)]);
        // Waypoint distances: 0, nearest to (0,10) is (5,5) at √50, 0.
        assert_relative_eq!(
            mwmd(&w, &flight).expect("flight"),
            50f64.sqrt() / 3.0,
            epsilon = 1e-12
        );
        // Cross-track: (0,0) → 0; (5,5) is 5 m from both legs; (10,10) → 0.
        assert_relative_eq!(
            mctd(&w, &flight).expect("flight"),
            5.0 / 3.0,
            epsilon = 1e-12
        );
    }

    #[test]
    fn on_route_flight_is_zero() {
        let w = pts(&[(0., 0.), (0., 10.), (10., 10.)]);
        let flight: Vec<_> = (0..=20)
            .map(|i| {
                let s = i as f64;
                if s <= 10.0 {
                    Point2::new(0.0, s)
                } else {
                    Point2::new(s - 10.0, 10.0)
                }
            })
            .collect();
        assert_relative_eq!(mctd(&w, &flight).expect("f"), 0.0);
        assert_relative_eq!(mwmd(&w, &flight).expect("f"), 0.0);
    }

    #[test]
    fn completion_rules() {
        let w = pts(&[(0., 0.), (0., 10.)]);
        let params = CompletionParams {
            goal_radius_m: 1.0,
            max_cross_track_m: 3.0,
            time_limit_s: 100.0,
        };
        let mut m = OnlineMetrics::new(w.clone(), params);
        assert_eq!(m.push(0.0, Point2::new(0.0, 0.0)), Completion::InProgress);
        // Inside the goal radius, still closing in: not final yet.
        assert_eq!(m.push(9.5, Point2::new(0.0, 9.5)), Completion::InProgress);
        assert_eq!(m.push(9.8, Point2::new(0.1, 9.8)), Completion::InProgress);
        // Moving away again: completed at the closest approach.
        assert_eq!(
            m.push(10.5, Point2::new(0.2, 10.5)),
            Completion::Completed { time_s: 9.8 }
        );
        let mut m = OnlineMetrics::new(w.clone(), params);
        assert!(matches!(
            m.push(1.0, Point2::new(4.0, 5.0)),
            Completion::Drifted { .. }
        ));
        let mut m = OnlineMetrics::new(w, params);
        assert!(matches!(
            m.push(101.0, Point2::new(0.0, 5.0)),
            Completion::TimedOut { .. }
        ));
        // Final stays final.
        assert!(matches!(
            m.push(102.0, Point2::new(0.0, 10.0)),
            Completion::TimedOut { .. }
        ));
    }

    fn route_strategy() -> impl Strategy<Value = Vec<Point2<f64>>> {
        prop::collection::vec((-100.0f64..100.0, -100.0f64..100.0), 2..8)
            .prop_map(|v| pts(&v))
            .prop_filter("distinct consecutive", |w| {
                w.windows(2).all(|p| (p[1] - p[0]).norm() > 1e-3)
            })
    }

    proptest! {
        #[test]
        fn mctd_of_positions_on_the_route_is_zero(
            w in route_strategy(),
            at in prop::collection::vec((0usize..100, 0.0f64..=1.0), 1..40)
        ) {
            // Points anywhere on any leg, and the waypoints themselves.
            let mut on: Vec<_> = w.clone();
            for (leg, t) in at {
                let i = leg % (w.len() - 1);
                on.push(w[i] + (w[i + 1] - w[i]) * t);
            }
            prop_assert!(mctd(&w, &on).expect("non-empty") < 1e-9);
        }

        #[test]
        fn metrics_invariant_under_rigid_motion(
            w in route_strategy(),
            flight in prop::collection::vec((-120.0f64..120.0, -120.0f64..120.0), 1..40),
            angle in -PI..PI, tx in -500.0f64..500.0, ty in -500.0f64..500.0,
        ) {
            let f = pts(&flight);
            let iso = Isometry2::new(Vector2::new(tx, ty), angle);
            let w2: Vec<_> = w.iter().map(|p| iso * p).collect();
            let f2: Vec<_> = f.iter().map(|p| iso * p).collect();
            prop_assert!((route_length(&w) - route_length(&w2)).abs() < 1e-9);
            prop_assert!((sum_of_angle_change(&w) - sum_of_angle_change(&w2)).abs() < 1e-7);
            let (a, b) = (mwmd(&w, &f).expect("f"), mwmd(&w2, &f2).expect("f"));
            prop_assert!((a - b).abs() < 1e-7, "mwmd {a} vs {b}");
            let (a, b) = (mctd(&w, &f).expect("f"), mctd(&w2, &f2).expect("f"));
            prop_assert!((a - b).abs() < 1e-6, "mctd {a} vs {b}");
        }

        #[test]
        fn incremental_equals_batch(
            w in route_strategy(),
            flight in prop::collection::vec((-120.0f64..120.0, -120.0f64..120.0), 1..60),
        ) {
            let f = pts(&flight);
            let mut online = OnlineMetrics::new(w.clone(), CompletionParams {
                goal_radius_m: 1.0, max_cross_track_m: 1e9, time_limit_s: 1e9,
            });
            for (i, p) in f.iter().enumerate() {
                online.push(i as f64, *p);
            }
            let s = online.snapshot();
            prop_assert!((s.mwmd_m - mwmd(&w, &f).expect("f")).abs() < 1e-9);
            prop_assert!((s.mctd_m - mctd(&w, &f).expect("f")).abs() < 1e-9);
            prop_assert_eq!(s.samples as usize, f.len());
        }
    }
}
