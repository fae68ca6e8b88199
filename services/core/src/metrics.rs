//! The paper's metrics (section 3.4), exactly as `DESIGN.md` defines them, and the rule that
//! judges a flight, in two forms: batch functions over a whole flight, and [`OnlineMetrics`],
//! which takes one position at a time (what eval, the drone and the fleet's telemetry service
//! run) and gives the same figures.
//!
//! - **Route length**: the sum of Euclidean distances between consecutive waypoints.
//! - **SAC** (Sum of Angle Change): the sum over consecutive legs of |Δ angle| of the leg
//!   directions measured from the y-axis, each difference wrapped to (-π, π].
//! - **MWMD** (Mean Waypoints Minimum Distance): for each waypoint, the distance to the
//!   nearest position the drone reached; the mean over waypoints.
//! - **MCTD** (Mean Cross Track Distance), the paper's: for each recorded position, the
//!   distance to the segment between **the two waypoints closest to it** ("the shortest
//!   distance between the drone position and the next two closest waypoints"); the mean over
//!   the flight ([`paper_cross_track`], [`mctd`]). The two waypoints need not be consecutive:
//!   near a corner, or where a route doubles back, the segment is not a leg, and the figure
//!   is usually larger than the distance to the nearest leg.
//! - **XTD** (mean cross-track to the nearest leg): the same mean with the distance to the
//!   nearest leg of the route ([`nearest_leg_distance`], [`mean_xtd`]). Reported beside MCTD
//!   where it helps, never in a column compared with the paper. The drift limit of the
//!   completion rule uses it (a drone on a leg is on the route).
//!
//! ## Judging a flight
//! A flight **completes** when it passes every waypoint in order — each within
//! [`params::WAYPOINT_PASS_RADIUS_M`], the last within [`params::GOAL_RADIUS_M`] — never
//! collides, never drifts more than [`params::MAX_CROSS_TRACK_M`] from the nearest leg, and
//! stays within the time limit. It ends at the first of ([`Completion`]):
//! `completed` (at the closest approach to the last waypoint), `crashed` (the simulator, or a
//! real airframe, reported a collision), `missed_waypoint { index }` (the drone came within
//! the radius of a later waypoint before passing `index`, while clear of every waypoint it had
//! passed — so a route that comes back to an earlier waypoint is not misjudged), `drifted`,
//! `timed_out`, or `landed_failsafe` (the drone landed after a failsafe that lasted too long).
//!
//! Distances are horizontal (x, y): the flight height is fixed.

use crate::geometry::{bearing, wrap_angle};
use crate::params;
use crate::route::Route;
use nalgebra::Point2;
use serde::{Deserialize, Serialize};

/// Sum of the Euclidean distances between consecutive waypoints, metres.
pub fn route_length(waypoints: &[Point2<f64>]) -> f64 {
    // A fold from +0.0: `Sum` of no floats is -0.0, which prints as "-0.00".
    waypoints
        .windows(2)
        .fold(0.0, |s, p| s + (p[1] - p[0]).norm())
}

/// Sum of Angle Change, radians: Σ |wrap(θ_{i+1} − θ_i)| over consecutive legs, with θ the
/// leg's direction from the y-axis.
pub fn sum_of_angle_change(waypoints: &[Point2<f64>]) -> f64 {
    let dirs: Vec<f64> = waypoints
        .windows(2)
        .map(|p| bearing(&p[0], &p[1]))
        .collect();
    dirs.windows(2)
        .fold(0.0, |s, d| s + wrap_angle(d[1] - d[0]).abs())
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

/// The paper's cross-track distance of one position: the distance to the segment between the
/// two waypoints closest to it (equal distances: the lower index first). With a single
/// waypoint it is the distance to it; with none it is infinite.
pub fn paper_cross_track(waypoints: &[Point2<f64>], p: &Point2<f64>) -> f64 {
    let mut best: [(f64, usize); 2] = [(f64::INFINITY, usize::MAX); 2];
    for (i, w) in waypoints.iter().enumerate() {
        let d = (p - w).norm_squared();
        if d < best[0].0 {
            best[1] = best[0];
            best[0] = (d, i);
        } else if d < best[1].0 {
            best[1] = (d, i);
        }
    }
    match (waypoints.get(best[0].1), waypoints.get(best[1].1)) {
        (Some(a), Some(b)) => point_segment_distance(p, a, b),
        (Some(a), None) => (p - a).norm(),
        _ => f64::INFINITY,
    }
}

/// Cross-track distance to the nearest leg of the route (XTD): the minimum over legs of the
/// distance to the leg. With a single waypoint it is the distance to it; with none it is
/// infinite.
pub fn nearest_leg_distance(waypoints: &[Point2<f64>], p: &Point2<f64>) -> f64 {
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

/// Mean Cross Track Distance as the paper defines it ([`paper_cross_track`]), metres; `None`
/// for an empty flight.
pub fn mctd(waypoints: &[Point2<f64>], positions: &[Point2<f64>]) -> Option<f64> {
    mean_of(positions, |p| paper_cross_track(waypoints, p))
}

/// Mean cross-track distance to the nearest leg ([`nearest_leg_distance`]), metres; `None`
/// for an empty flight.
pub fn mean_xtd(waypoints: &[Point2<f64>], positions: &[Point2<f64>]) -> Option<f64> {
    mean_of(positions, |p| nearest_leg_distance(waypoints, p))
}

fn mean_of(positions: &[Point2<f64>], f: impl Fn(&Point2<f64>) -> f64) -> Option<f64> {
    if positions.is_empty() {
        return None;
    }
    Some(positions.iter().map(f).sum::<f64>() / positions.len() as f64)
}

/// The limits that decide whether a flight completed the route.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct CompletionParams {
    /// The flight must come within this distance of the last waypoint, metres.
    pub goal_radius_m: f64,
    /// ... and within this distance of every other waypoint, in order, metres.
    pub waypoint_radius_m: f64,
    /// The flight fails once its distance to the nearest leg exceeds this, metres.
    pub max_cross_track_m: f64,
    /// The flight fails when it has not completed after this many seconds.
    pub time_limit_s: f64,
}

impl CompletionParams {
    /// The defaults of [`params`] for a route: the time limit scales with its nominal time.
    pub fn for_route(route: &Route) -> Self {
        Self {
            goal_radius_m: params::GOAL_RADIUS_M,
            waypoint_radius_m: params::WAYPOINT_PASS_RADIUS_M,
            max_cross_track_m: params::MAX_CROSS_TRACK_M,
            time_limit_s: route.nominal_time_s() * params::TIME_LIMIT_FACTOR
                + params::TIME_LIMIT_SLACK_S,
        }
    }
}

/// Where a flight stands against the completion rule; once final, its outcome.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "status", rename_all = "snake_case")]
pub enum Completion {
    /// Still flying: neither completed nor failed.
    InProgress,
    /// Passed every waypoint in order and reached the last within the goal radius; `time_s`
    /// is the time of the closest approach (the flight is judged complete once it moves
    /// away again).
    Completed {
        /// Seconds since the start.
        time_s: f64,
    },
    /// The body touched an object or the ground.
    Crashed {
        /// Seconds since the start.
        time_s: f64,
        /// Where the body's centre was at the contact, metres `[x, y, z]`.
        position: [f64; 3],
        /// What it hit, e.g. `block 17`, `conifer 203`, `terrain`.
        object: String,
    },
    /// Reached a later waypoint without passing waypoint `index` first.
    MissedWaypoint {
        /// Seconds since the start.
        time_s: f64,
        /// The waypoint skipped (0-based).
        index: usize,
    },
    /// Drifted further than the cross-track limit from the nearest leg.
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
    /// Landed after a failsafe that outlasted its limit.
    LandedFailsafe {
        /// Seconds since the start.
        time_s: f64,
    },
}

impl Completion {
    /// The outcome names used in reports, telemetry and the fleet report.
    pub const OUTCOMES: [&'static str; 6] = [
        "completed",
        "crashed",
        "missed_waypoint",
        "drifted",
        "timed_out",
        "landed_failsafe",
    ];

    /// The flight is over (completed or failed).
    pub fn is_final(&self) -> bool {
        !matches!(self, Completion::InProgress)
    }
    /// The flight completed the route.
    pub fn is_completed(&self) -> bool {
        matches!(self, Completion::Completed { .. })
    }
    /// The outcome's name: one of [`Completion::OUTCOMES`], or `in_progress`.
    pub fn outcome(&self) -> &'static str {
        match self {
            Completion::InProgress => "in_progress",
            Completion::Completed { .. } => "completed",
            Completion::Crashed { .. } => "crashed",
            Completion::MissedWaypoint { .. } => "missed_waypoint",
            Completion::Drifted { .. } => "drifted",
            Completion::TimedOut { .. } => "timed_out",
            Completion::LandedFailsafe { .. } => "landed_failsafe",
        }
    }
    /// The outcome with its particulars, for people: `crashed into block 17 at 41.0 s`.
    pub fn describe(&self) -> String {
        match self {
            Completion::InProgress => "in progress".into(),
            Completion::Completed { time_s } => format!("completed at {time_s:.1} s"),
            Completion::Crashed {
                time_s,
                object,
                position,
            } => format!(
                "crashed into {object} at {time_s:.1} s ({:.1}, {:.1}, {:.1})",
                position[0], position[1], position[2]
            ),
            Completion::MissedWaypoint { time_s, index } => {
                format!("missed waypoint {index} (seen at {time_s:.1} s)")
            }
            Completion::Drifted {
                time_s,
                cross_track_m,
            } => format!("drifted {cross_track_m:.1} m off the route at {time_s:.1} s"),
            Completion::TimedOut { time_s } => format!("timed out at {time_s:.1} s"),
            Completion::LandedFailsafe { time_s } => {
                format!("landed in failsafe at {time_s:.1} s")
            }
        }
    }
}

/// A flight's figures.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FlightMetrics {
    /// Mean Waypoints Minimum Distance, metres (NaN before the first position).
    pub mwmd_m: f64,
    /// Mean Cross Track Distance, the paper's definition, metres (NaN before the first
    /// position).
    pub mctd_m: f64,
    /// Mean cross-track distance to the nearest leg, metres (NaN before the first position).
    pub xtd_m: f64,
    /// The largest distance to the nearest leg seen, metres.
    pub max_cross_track_m: f64,
    /// Waypoints passed in order so far.
    pub waypoints_passed: usize,
    /// Positions taken.
    pub samples: u64,
    /// Completion status.
    pub completion: Completion,
}

/// The metrics of one flight, computed one position at a time.
///
/// Memory is O(waypoints): it keeps the nearest distance to each waypoint, running sums of
/// cross-track distances and the completion state.
#[derive(Debug, Clone)]
pub struct OnlineMetrics {
    waypoints: Vec<Point2<f64>>,
    min_dist: Vec<f64>,
    ctd_sum: f64,
    xtd_sum: f64,
    max_xtd: f64,
    samples: u64,
    params: CompletionParams,
    completion: Completion,
    /// Waypoints passed in order: the next one to pass.
    next: usize,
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
            xtd_sum: 0.0,
            max_xtd: 0.0,
            samples: 0,
            params,
            completion: Completion::InProgress,
            next: 0,
            goal_best: None,
        }
    }

    /// Starts the metrics of a flight along `route` with its default completion limits.
    pub fn for_route(route: &Route) -> Self {
        Self::new(route.waypoints.clone(), CompletionParams::for_route(route))
    }

    /// The completion limits.
    pub fn params(&self) -> &CompletionParams {
        &self.params
    }

    fn radius(&self, i: usize) -> f64 {
        if i + 1 == self.waypoints.len() {
            self.params.goal_radius_m
        } else {
            self.params.waypoint_radius_m
        }
    }

    /// Takes the position reached at `time_s` seconds after the start; returns the
    /// completion status. Positions after the flight became final still count in MWMD and
    /// MCTD, but do not change the status.
    pub fn push(&mut self, time_s: f64, p: Point2<f64>) -> &Completion {
        for (m, w) in self.min_dist.iter_mut().zip(&self.waypoints) {
            *m = m.min((p - w).norm());
        }
        let xtd = nearest_leg_distance(&self.waypoints, &p);
        self.ctd_sum += paper_cross_track(&self.waypoints, &p);
        self.xtd_sum += xtd;
        self.max_xtd = self.max_xtd.max(xtd);
        self.samples += 1;
        if !self.completion.is_final() {
            self.completion = self.judge(time_s, &p, xtd);
        }
        &self.completion
    }

    fn judge(&mut self, time_s: f64, p: &Point2<f64>, xtd: f64) -> Completion {
        let n = self.waypoints.len();
        let dist = |i: usize| (p - self.waypoints[i]).norm();
        // Pass waypoints in order (several in one step where they lie close together); the
        // last one is the goal, judged at the closest approach below.
        while self.next + 1 < n && dist(self.next) <= self.radius(self.next) {
            self.next += 1;
        }
        if let Some((best, t_best)) = self.goal_best {
            // Inside the goal radius: complete at the closest approach, once the distance to
            // the goal grows again (or time runs out).
            let d_goal = dist(n - 1);
            if d_goal > best || time_s > self.params.time_limit_s {
                return Completion::Completed { time_s: t_best };
            }
            self.goal_best = Some((d_goal, time_s));
            return Completion::InProgress;
        }
        if n > 0 && self.next == n - 1 && dist(n - 1) <= self.radius(n - 1) {
            self.goal_best = Some((dist(n - 1), time_s));
            return Completion::InProgress;
        }
        let clear_of_passed = (0..self.next).all(|i| dist(i) > self.radius(i));
        if clear_of_passed {
            if let Some(j) = (self.next + 1..n).find(|&j| dist(j) <= self.radius(j)) {
                let _reached = j;
                return Completion::MissedWaypoint {
                    time_s,
                    index: self.next,
                };
            }
        }
        if xtd > self.params.max_cross_track_m {
            return Completion::Drifted {
                time_s,
                cross_track_m: xtd,
            };
        }
        if time_s > self.params.time_limit_s {
            return Completion::TimedOut { time_s };
        }
        Completion::InProgress
    }

    /// Ends the flight as crashed into `object` at `position` (the simulator or the airframe
    /// detected it); no effect once final.
    pub fn crash(&mut self, time_s: f64, position: [f64; 3], object: String) -> &Completion {
        if !self.completion.is_final() {
            self.completion = Completion::Crashed {
                time_s,
                position,
                object,
            };
        }
        &self.completion
    }

    /// Ends the flight as landed after a failsafe; no effect once final.
    pub fn landed_failsafe(&mut self, time_s: f64) -> &Completion {
        if !self.completion.is_final() {
            self.completion = Completion::LandedFailsafe { time_s };
        }
        &self.completion
    }

    /// Ends a flight that is still in progress as timed out (its loop stopped at the limit).
    pub fn time_out(&mut self, time_s: f64) -> &Completion {
        if !self.completion.is_final() {
            self.completion = Completion::TimedOut { time_s };
        }
        &self.completion
    }

    /// The completion status so far.
    pub fn completion(&self) -> &Completion {
        &self.completion
    }

    /// MWMD so far, metres (NaN before the first position).
    pub fn mwmd(&self) -> f64 {
        if self.samples == 0 {
            return f64::NAN;
        }
        self.min_dist.iter().sum::<f64>() / self.min_dist.len() as f64
    }

    /// MCTD (the paper's) so far, metres (NaN before the first position).
    pub fn mctd(&self) -> f64 {
        if self.samples == 0 {
            return f64::NAN;
        }
        self.ctd_sum / self.samples as f64
    }

    /// Mean cross-track distance to the nearest leg so far, metres (NaN before the first
    /// position).
    pub fn xtd(&self) -> f64 {
        if self.samples == 0 {
            return f64::NAN;
        }
        self.xtd_sum / self.samples as f64
    }

    /// All figures so far.
    pub fn snapshot(&self) -> FlightMetrics {
        FlightMetrics {
            mwmd_m: self.mwmd(),
            mctd_m: self.mctd(),
            xtd_m: self.xtd(),
            max_cross_track_m: self.max_xtd,
            waypoints_passed: self.next
                + usize::from(matches!(self.completion, Completion::Completed { .. })),
            samples: self.samples,
            completion: self.completion.clone(),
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
    fn a_straight_route_has_a_sac_of_plus_zero() {
        // `route info` printed "-0.00 rad" for it.
        let sac = sum_of_angle_change(&pts(&[(0., 0.), (0., 10.)]));
        assert!(sac == 0.0 && sac.is_sign_positive());
        assert_eq!(format!("{sac:.2}"), "0.00");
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

    fn params() -> CompletionParams {
        CompletionParams {
            goal_radius_m: 1.0,
            waypoint_radius_m: 1.0,
            max_cross_track_m: 3.0,
            time_limit_s: 100.0,
        }
    }

    #[test]
    fn completion_rules() {
        let w = pts(&[(0., 0.), (0., 10.)]);
        let mut m = OnlineMetrics::new(w.clone(), params());
        assert_eq!(m.push(0.0, Point2::new(0.0, 0.0)), &Completion::InProgress);
        // Inside the goal radius, still closing in: not final yet.
        assert_eq!(m.push(9.5, Point2::new(0.0, 9.5)), &Completion::InProgress);
        assert_eq!(m.push(9.8, Point2::new(0.1, 9.8)), &Completion::InProgress);
        // Moving away again: completed at the closest approach.
        assert_eq!(
            m.push(10.5, Point2::new(0.2, 10.5)),
            &Completion::Completed { time_s: 9.8 }
        );
        assert_eq!(m.snapshot().waypoints_passed, 2);
        let mut m = OnlineMetrics::new(w.clone(), params());
        assert!(matches!(
            m.push(1.0, Point2::new(4.0, 5.0)),
            Completion::Drifted { .. }
        ));
        assert_eq!(m.completion().outcome(), "drifted");
        let mut m = OnlineMetrics::new(w.clone(), params());
        assert!(matches!(
            m.push(101.0, Point2::new(0.0, 5.0)),
            Completion::TimedOut { .. }
        ));
        // Final stays final.
        assert!(matches!(
            m.push(102.0, Point2::new(0.0, 10.0)),
            Completion::TimedOut { .. }
        ));
        // A crash ends the flight whatever comes next, and is named.
        let mut m = OnlineMetrics::new(w.clone(), params());
        m.push(0.0, Point2::new(0.0, 0.0));
        m.crash(2.0, [0.0, 2.0, 5.0], "block 3".into());
        assert_eq!(m.push(9.9, Point2::new(0.0, 9.9)).outcome(), "crashed");
        assert!(m.completion().describe().contains("block 3"));
        // A failsafe landing likewise.
        let mut m = OnlineMetrics::new(w, params());
        m.landed_failsafe(4.0);
        assert_eq!(m.completion().outcome(), "landed_failsafe");
    }

    #[test]
    fn every_waypoint_in_order() {
        // A square-ish route: the flight cuts the second corner 3 m inside it (radius 1).
        let w = pts(&[(0., 0.), (0., 10.), (10., 10.), (10., 0.)]);
        let mut m = OnlineMetrics::new(w.clone(), params());
        let cut = [
            (0., 0.),
            (0., 5.),
            (0., 9.5),
            (3., 10.),
            (7., 10.),
            (8., 7.),
            (10., 3.),
            (10., 0.5),
        ];
        let mut last = Completion::InProgress;
        for (i, &(x, y)) in cut.iter().enumerate() {
            last = m.push(i as f64, Point2::new(x, y)).clone();
        }
        // It passed 0 and 1, never came within 1 m of (10, 10), then reached (10, 0).
        assert_eq!(
            last,
            Completion::MissedWaypoint {
                time_s: 7.0,
                index: 2
            }
        );
        // Flying through every corner completes.
        let mut m = OnlineMetrics::new(w, params());
        for (i, &(x, y)) in [(0., 0.), (0., 10.), (10., 10.), (10., 0.2), (10., -0.5)]
            .iter()
            .enumerate()
        {
            m.push(i as f64, Point2::new(x, y));
        }
        assert_eq!(m.completion(), &Completion::Completed { time_s: 3.0 });
    }

    #[test]
    fn a_route_back_to_its_start_is_not_a_missed_waypoint() {
        // Out and back: waypoint 2 is where the flight starts (waypoint 0).
        let w = pts(&[(0., 0.), (0., 10.), (0.5, 0.)]);
        let mut m = OnlineMetrics::new(w, params());
        assert_eq!(m.push(0.0, Point2::new(0.0, 0.0)), &Completion::InProgress);
        assert_eq!(m.push(1.0, Point2::new(0.0, 5.0)), &Completion::InProgress);
        assert_eq!(m.push(2.0, Point2::new(0.0, 10.0)), &Completion::InProgress);
        m.push(3.0, Point2::new(0.4, 0.1));
        m.push(4.0, Point2::new(0.5, -1.0));
        assert_eq!(m.completion(), &Completion::Completed { time_s: 3.0 });
    }

    #[test]
    fn paper_mctd_differs_from_nearest_leg_near_a_corner() {
        // A jog: (0,0) → (0,10) → (1,10) → (1,20). At (0.8, 13) the two closest waypoints are
        // (1,10) at 3.007 m and (0,10) at 3.105 m: the segment between them is the short jog
        // at y = 10, 3 m away, while the nearest leg, x = 1, is 0.2 m away.
        let w = pts(&[(0., 0.), (0., 10.), (1., 10.), (1., 20.)]);
        let p = Point2::new(0.8, 13.0);
        assert_relative_eq!(paper_cross_track(&w, &p), 3.0, epsilon = 1e-12);
        assert_relative_eq!(nearest_leg_distance(&w, &p), 0.2, epsilon = 1e-12);
        let flight = pts(&[(0., 5.), (0.8, 13.)]);
        assert_relative_eq!(mctd(&w, &flight).expect("f"), 1.5, epsilon = 1e-12);
        assert_relative_eq!(mean_xtd(&w, &flight).expect("f"), 0.1, epsilon = 1e-12);
    }

    #[test]
    fn paper_mctd_differs_from_nearest_leg_where_a_route_doubles_back() {
        // (0,0) → (0,10) → (1,0): the route comes back down beside its first leg. At (0.2, 1)
        // the two closest waypoints are (0,0) (1.020 m) and (1,0) (1.281 m), which are not a
        // leg: the segment between them is 1 m away; the nearest leg (x = 0) is 0.2 m away.
        let w = pts(&[(0., 0.), (0., 10.), (1., 0.)]);
        let p = Point2::new(0.2, 1.0);
        assert_relative_eq!(paper_cross_track(&w, &p), 1.0, epsilon = 1e-12);
        assert_relative_eq!(nearest_leg_distance(&w, &p), 0.2, epsilon = 1e-12);
        let mut m = OnlineMetrics::new(
            w,
            CompletionParams {
                max_cross_track_m: 1e9,
                ..params()
            },
        );
        m.push(0.0, p);
        let s = m.snapshot();
        assert_relative_eq!(s.mctd_m, 1.0, epsilon = 1e-12);
        assert_relative_eq!(s.xtd_m, 0.2, epsilon = 1e-12);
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
        fn xtd_of_positions_on_the_route_is_zero(
            w in route_strategy(),
            at in prop::collection::vec((0usize..100, 0.0f64..=1.0), 1..40)
        ) {
            // Points anywhere on any leg, and the waypoints themselves.
            let mut on: Vec<_> = w.clone();
            for (leg, t) in at {
                let i = leg % (w.len() - 1);
                on.push(w[i] + (w[i + 1] - w[i]) * t);
            }
            prop_assert!(mean_xtd(&w, &on).expect("non-empty") < 1e-9);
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
                goal_radius_m: 1.0, waypoint_radius_m: 1.0, max_cross_track_m: 1e9, time_limit_s: 1e9,
            });
            for (i, p) in f.iter().enumerate() {
                online.push(i as f64, *p);
            }
            let s = online.snapshot();
            prop_assert!((s.mwmd_m - mwmd(&w, &f).expect("f")).abs() < 1e-9);
            prop_assert!((s.mctd_m - mctd(&w, &f).expect("f")).abs() < 1e-9);
            prop_assert!((s.xtd_m - mean_xtd(&w, &f).expect("f")).abs() < 1e-9);
            prop_assert_eq!(s.samples as usize, f.len());
        }
    }
}
