//! Fresh routes: a random route of a world kind from a seed, shaped like the paper's (a few
//! legs of tens of metres with turns of 30–120°), to check that a setting chosen on some
//! routes flies one it has never seen (`skylane route new`, `skylane reproduce`'s check route).
//!
//! The route is a random walk from the origin: each leg's length is drawn from
//! [`RouteGenParams::leg_m`], each turn from ±[`RouteGenParams::turn_deg`]; a leg is redrawn
//! when it would come closer than [`RouteGenParams::min_separation_m`] to a leg that is not
//! its neighbour (so the route never crosses or grazes itself, and objects fit between its
//! legs). Everything derives from the seed through ChaCha8: the same seed gives the same route
//! on every machine.

use crate::error::{Result, SimError};
use nalgebra::{Point2, Vector2};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use skylane_core::metrics::point_segment_distance;
use skylane_core::{Route, WorldSpec};

/// The shape of generated routes.
#[derive(Debug, Clone, PartialEq)]
pub struct RouteGenParams {
    /// Number of legs.
    pub legs: usize,
    /// Leg lengths are drawn from this range, metres.
    pub leg_m: (f64, f64),
    /// Turn magnitudes are drawn from this range, degrees (either side).
    pub turn_deg: (f64, f64),
    /// Smallest distance between two legs that are not consecutive, metres.
    pub min_separation_m: f64,
}

impl Default for RouteGenParams {
    /// Five legs of 20–45 m, turns of 30–120°: about the length and the Sum of Angle Change
    /// of the paper's first route (146 m, 5.0 rad).
    fn default() -> Self {
        Self {
            legs: 5,
            leg_m: (20.0, 45.0),
            turn_deg: (30.0, 120.0),
            min_separation_m: 15.0,
        }
    }
}

/// Segment–segment distance in the plane (0 when they cross).
fn segment_distance(a0: Point2<f64>, a1: Point2<f64>, b0: Point2<f64>, b1: Point2<f64>) -> f64 {
    let cross = |o: Point2<f64>, p: Point2<f64>, q: Point2<f64>| {
        (p.x - o.x) * (q.y - o.y) - (p.y - o.y) * (q.x - o.x)
    };
    let (d1, d2) = (cross(a0, a1, b0), cross(a0, a1, b1));
    let (d3, d4) = (cross(b0, b1, a0), cross(b0, b1, a1));
    if d1 * d2 < 0.0 && d3 * d4 < 0.0 {
        return 0.0;
    }
    [
        point_segment_distance(&a0, &b0, &b1),
        point_segment_distance(&a1, &b0, &b1),
        point_segment_distance(&b0, &a0, &a1),
        point_segment_distance(&b1, &a0, &a1),
    ]
    .into_iter()
    .fold(f64::INFINITY, f64::min)
}

/// A random route named `name` in the world `world`, from `seed`.
pub fn random_route(name: &str, world: WorldSpec, seed: u64, p: &RouteGenParams) -> Result<Route> {
    let bad = |reason: String| SimError::Config(format!("route generator: {reason}"));
    if p.legs == 0
        || !(p.leg_m.0 > 0.0 && p.leg_m.0 <= p.leg_m.1)
        || !(p.turn_deg.0 >= 0.0 && p.turn_deg.0 <= p.turn_deg.1 && p.turn_deg.1 <= 180.0)
    {
        return Err(bad(format!("invalid parameters {p:?}")));
    }
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    const TRIES_PER_LEG: usize = 200;
    let mut heading: f64 = rng.random_range(0.0..std::f64::consts::TAU);
    let mut w = vec![Point2::new(0.0, 0.0)];
    while w.len() <= p.legs {
        let mut placed = false;
        for _ in 0..TRIES_PER_LEG {
            let len = rng.random_range(p.leg_m.0..=p.leg_m.1);
            let turn = if w.len() == 1 {
                0.0
            } else {
                let t = rng.random_range(p.turn_deg.0..=p.turn_deg.1).to_radians();
                if rng.random_bool(0.5) {
                    t
                } else {
                    -t
                }
            };
            let h = heading + turn;
            let last = w[w.len() - 1];
            let next = last + Vector2::new(h.sin(), h.cos()) * len;
            // Far enough from every earlier leg but the one it continues.
            let n = w.len();
            let clear = (0..n.saturating_sub(2))
                .all(|i| segment_distance(w[i], w[i + 1], last, next) >= p.min_separation_m);
            if clear {
                heading = h;
                w.push(next);
                placed = true;
                break;
            }
        }
        if !placed {
            return Err(bad(format!(
                "no leg {} found clear of the others after {TRIES_PER_LEG} tries (seed {seed})",
                w.len()
            )));
        }
    }
    // Round to centimetres, as a route file would hold them.
    let w = w
        .into_iter()
        .map(|q| Point2::new((q.x * 100.0).round() / 100.0, (q.y * 100.0).round() / 100.0))
        .collect();
    Route::new(name, world, w).map_err(|e| bad(e.to_string()))
}

#[cfg(test)]
mod tests {
    use super::*;
    use skylane_core::WorldKind;

    #[test]
    fn seeded_shaped_and_self_clear() {
        let spec = WorldSpec {
            kind: WorldKind::Blocks,
            seed: 9,
        };
        let p = RouteGenParams::default();
        let a = random_route("fresh", spec, 4, &p).expect("route");
        assert_eq!(a, random_route("fresh", spec, 4, &p).expect("route"));
        assert_ne!(a, random_route("fresh", spec, 5, &p).expect("route"));
        assert_eq!(a.waypoints.len(), p.legs + 1);
        assert!(a.length_m() >= 5.0 * 20.0 - 0.1 && a.length_m() <= 5.0 * 45.0 + 0.1);
        assert!(a.sac_rad() >= 4.0 * 30f64.to_radians() - 1e-6);
        let w = &a.waypoints;
        for i in 0..w.len() - 1 {
            for j in i + 2..w.len() - 1 {
                assert!(segment_distance(w[i], w[i + 1], w[j], w[j + 1]) >= 14.99);
            }
        }
        // The world generator accepts it.
        crate::World::generate(&a).expect("world");
    }

    #[test]
    fn crossing_segments_are_at_distance_zero() {
        let d = segment_distance(
            Point2::new(0.0, 0.0),
            Point2::new(2.0, 2.0),
            Point2::new(0.0, 2.0),
            Point2::new(2.0, 0.0),
        );
        assert_eq!(d, 0.0);
        let d = segment_distance(
            Point2::new(0.0, 0.0),
            Point2::new(1.0, 0.0),
            Point2::new(0.0, 3.0),
            Point2::new(1.0, 3.0),
        );
        assert!((d - 3.0).abs() < 1e-12);
    }
}
