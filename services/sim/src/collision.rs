//! Collisions: the drone's body — a sphere of radius [`params::DRONE_BODY_RADIUS_M`] — against
//! every object of the world, swept between the two poses of a step.
//!
//! Each object is tested with the shape the renderer draws (or a shape that bounds it):
//!
//! | object | shape |
//! |---|---|
//! | box (building, boulder, cabin) | the exact oriented box |
//! | conifer | its trunk (a cylinder) and its three tiers (cones, bounding the drawn 8-sided ones) |
//! | broadleaf | its trunk (a cylinder) and its crown (the ellipsoid bounding the lumpy drawn one) |
//! | terrain, lake ice | the ground height under the body: altitude above it below the radius |
//!
//! A step from `a` to `b` collides when the distance from some point of the segment `a`–`b`
//! to an object is at most the body radius. Every shape is convex, so that distance is a
//! convex function of the position along the segment and a golden-section search finds its
//! minimum: a step that passes right through a thin object collides even when both of its
//! ends are clear. The ground is sampled along the step every quarter of the body radius.
//!
//! [`Collider::sweep`] returns the first contact along the step (smallest fraction), naming
//! the object ([`Collision::object`], e.g. `block 17`, `conifer 203`, `terrain`).

use crate::world::{BlockKind, TreeKind, World};
use nalgebra::{Point2, Point3, Vector3};
use skylane_core::params;
use std::fmt;

/// Golden-section iterations of the sweep (the bracket shrinks by 0.618 each: 1e-9 of a step).
const SWEEP_ITERATIONS: usize = 44;

/// What was hit.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum ObjectKind {
    /// A box of the Blocks world.
    Block,
    /// A boulder of the Landscape.
    Boulder,
    /// A cabin of the Landscape.
    Cabin,
    /// A conifer.
    Conifer,
    /// A broadleaf tree.
    Broadleaf,
    /// The ground.
    Terrain,
    /// A frozen lake's ice.
    Ice,
}

impl ObjectKind {
    /// Lower-case name used in reports.
    pub fn name(self) -> &'static str {
        match self {
            ObjectKind::Block => "block",
            ObjectKind::Boulder => "boulder",
            ObjectKind::Cabin => "cabin",
            ObjectKind::Conifer => "conifer",
            ObjectKind::Broadleaf => "broadleaf",
            ObjectKind::Terrain => "terrain",
            ObjectKind::Ice => "ice",
        }
    }
}

/// A contact of the body with an object during a step.
#[derive(Debug, Clone, PartialEq)]
pub struct Collision {
    /// Kind of object.
    pub kind: ObjectKind,
    /// Index in the world's `blocks` or `trees` (none for the ground).
    pub index: Option<usize>,
    /// Where the body's centre was at the contact, metres.
    pub position: Point3<f64>,
    /// Fraction of the step, 0 (its start) to 1 (its end), at the contact.
    pub fraction: f64,
}

impl Collision {
    /// The object's name, e.g. `block 17`, `conifer 203`, `terrain`.
    pub fn object(&self) -> String {
        self.to_string()
    }
}

impl fmt::Display for Collision {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self.index {
            Some(i) => write!(f, "{} {i}", self.kind.name()),
            None => f.write_str(self.kind.name()),
        }
    }
}

/// A convex region of the (radial distance, height) half-plane, revolved about a vertical axis.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Profile {
    /// A cylinder: radius, bottom, top.
    Cylinder { r: f64, z0: f64, z1: f64 },
    /// A cone standing on its base: base radius, base height, apex height.
    Cone { r: f64, z0: f64, z1: f64 },
    /// An ellipsoid of revolution: horizontal and vertical semi-axes, centre height.
    Ellipsoid { a: f64, c: f64, zc: f64 },
}

impl Profile {
    /// Distance from `(rho, z)` (rho ≥ 0) to the region; 0 inside.
    fn distance(&self, rho: f64, z: f64) -> f64 {
        match *self {
            Profile::Cylinder { r, z0, z1 } => {
                let dr = (rho - r).max(0.0);
                let dz = (z0 - z).max(z - z1).max(0.0);
                dr.hypot(dz)
            }
            Profile::Cone { r, z0, z1 } => triangle_distance(
                Point2::new(rho, z),
                [
                    Point2::new(0.0, z0),
                    Point2::new(r, z0),
                    Point2::new(0.0, z1),
                ],
            ),
            Profile::Ellipsoid { a, c, zc } => ellipse_distance(rho, z - zc, a, c),
        }
    }
}

/// Distance from `p` to a filled triangle (counter-clockwise or not); 0 inside.
fn triangle_distance(p: Point2<f64>, t: [Point2<f64>; 3]) -> f64 {
    let cross = |a: Point2<f64>, b: Point2<f64>, c: Point2<f64>| {
        (b.x - a.x) * (c.y - a.y) - (b.y - a.y) * (c.x - a.x)
    };
    let s = [
        cross(t[0], t[1], p),
        cross(t[1], t[2], p),
        cross(t[2], t[0], p),
    ];
    if s.iter().all(|&v| v >= 0.0) || s.iter().all(|&v| v <= 0.0) {
        return 0.0;
    }
    (0..3)
        .map(|i| skylane_core::metrics::point_segment_distance(&p, &t[i], &t[(i + 1) % 3]))
        .fold(f64::INFINITY, f64::min)
}

/// Distance from `(u, v)` to the filled ellipse `u²/a² + v²/c² ≤ 1`; 0 inside. By bisection
/// on the parameter of the closest boundary point (Eberly, "Distance from a point to an
/// ellipse"), exact to rounding.
fn ellipse_distance(u: f64, v: f64, a: f64, c: f64) -> f64 {
    let (u, v) = (u.abs(), v.abs());
    if (u / a).powi(2) + (v / c).powi(2) <= 1.0 {
        return 0.0;
    }
    // Work with the larger semi-axis first.
    let (e0, e1, y0, y1) = if a >= c { (a, c, u, v) } else { (c, a, v, u) };
    if y1 > 0.0 && y0 > 0.0 {
        let z0 = y0 / e0;
        let z1 = y1 / e1;
        let r0 = (e0 / e1).powi(2);
        // g(s) = (r0 z0 / (s + r0))² + (z1 / (s + 1))² − 1 decreases in s; its root > 0.
        let g = |s: f64| (r0 * z0 / (s + r0)).powi(2) + (z1 / (s + 1.0)).powi(2) - 1.0;
        let mut lo = z1 - 1.0;
        let mut hi = if g(0.0) < 0.0 {
            0.0
        } else {
            (r0 * z0).hypot(z1) - 1.0
        };
        lo = lo.min(hi);
        for _ in 0..120 {
            let mid = 0.5 * (lo + hi);
            if mid == lo || mid == hi {
                break;
            }
            if g(mid) > 0.0 {
                lo = mid;
            } else {
                hi = mid;
            }
        }
        let s = 0.5 * (lo + hi);
        let x0 = r0 * y0 / (s + r0);
        let x1 = y1 / (s + 1.0);
        return (y0 - x0).hypot(y1 - x1);
    }
    if y1 == 0.0 {
        // On the major axis, outside.
        let numer = e0 * y0;
        let denom = e0 * e0 - e1 * e1;
        if numer < denom {
            let x0 = e0 * numer / denom;
            let x1 = e1 * (1.0 - (x0 / e0).powi(2)).max(0.0).sqrt();
            return (x0 - y0).hypot(x1);
        }
        return y0 - e0;
    }
    // On the minor axis, outside.
    y1 - e1
}

/// One solid of the world with its broad-phase bounds.
#[derive(Debug, Clone, PartialEq)]
struct Solid {
    kind: ObjectKind,
    index: usize,
    shape: Shape,
    /// Horizontal centre and radius of a circle containing the solid's footprint.
    center: Point2<f64>,
    reach: f64,
    /// Height range of the solid.
    z: (f64, f64),
}

#[derive(Debug, Clone, PartialEq)]
enum Shape {
    /// A box: base centre, half sizes along its own x and y, bottom and top heights, and the
    /// cosine and sine of its rotation about +z (counter-clockwise from +x).
    Box {
        base: Point2<f64>,
        half: [f64; 2],
        z0: f64,
        z1: f64,
        cos: f64,
        sin: f64,
    },
    /// Profiles revolved about the vertical axis through `axis`.
    Revolved {
        axis: Point2<f64>,
        parts: Vec<Profile>,
    },
}

impl Shape {
    /// Distance from `p` to the solid; 0 inside.
    fn distance(&self, p: &Point3<f64>) -> f64 {
        match self {
            Shape::Box {
                base,
                half,
                z0,
                z1,
                cos,
                sin,
            } => {
                let (dx, dy) = (p.x - base.x, p.y - base.y);
                // Into the box's frame: rotate by −θ.
                let lx = cos * dx + sin * dy;
                let ly = -sin * dx + cos * dy;
                let ox = (lx.abs() - half[0]).max(0.0);
                let oy = (ly.abs() - half[1]).max(0.0);
                let oz = (z0 - p.z).max(p.z - z1).max(0.0);
                (ox * ox + oy * oy + oz * oz).sqrt()
            }
            Shape::Revolved { axis, parts } => {
                let rho = (p.x - axis.x).hypot(p.y - axis.y);
                parts
                    .iter()
                    .map(|s| s.distance(rho, p.z))
                    .fold(f64::INFINITY, f64::min)
            }
        }
    }
}

/// Tests the drone's body against a world's objects and ground.
#[derive(Debug, Clone)]
pub struct Collider {
    world: World,
    solids: Vec<Solid>,
    radius: f64,
}

impl Collider {
    /// A collider for `world` with the default body radius ([`params::DRONE_BODY_RADIUS_M`]).
    pub fn new(world: &World) -> Self {
        Self::with_radius(world, params::DRONE_BODY_RADIUS_M)
    }

    /// A collider for a body of radius `radius_m`.
    pub fn with_radius(world: &World, radius_m: f64) -> Self {
        let mut solids = Vec::with_capacity(world.blocks.len() + world.trees.len());
        for (i, b) in world.blocks.iter().enumerate() {
            let kind = match b.kind {
                BlockKind::Building => ObjectKind::Block,
                BlockKind::Boulder => ObjectKind::Boulder,
                BlockKind::Cabin => ObjectKind::Cabin,
            };
            solids.push(Solid {
                kind,
                index: i,
                shape: Shape::Box {
                    base: Point2::new(b.base[0], b.base[1]),
                    half: [0.5 * b.size[0], 0.5 * b.size[1]],
                    z0: b.base[2],
                    z1: b.base[2] + b.size[2],
                    cos: b.rotation.cos(),
                    sin: b.rotation.sin(),
                },
                center: Point2::new(b.base[0], b.base[1]),
                reach: b.footprint_radius(),
                z: (b.base[2], b.base[2] + b.size[2]),
            });
        }
        for (i, t) in world.trees.iter().enumerate() {
            let (r, h, z) = (t.radius, t.height, t.base[2]);
            // The meshes of `mesh.rs`, of unit height and crown radius, scaled by the tree's.
            let (kind, parts, reach) = match t.kind {
                TreeKind::Conifer => (
                    ObjectKind::Conifer,
                    vec![
                        Profile::Cylinder {
                            r: 0.1 * r,
                            z0: z,
                            z1: z + 0.35 * h,
                        },
                        Profile::Cone {
                            r,
                            z0: z + 0.18 * h,
                            z1: z + 0.62 * h,
                        },
                        Profile::Cone {
                            r: 0.78 * r,
                            z0: z + 0.42 * h,
                            z1: z + 0.84 * h,
                        },
                        Profile::Cone {
                            r: 0.52 * r,
                            z0: z + 0.66 * h,
                            z1: z + h,
                        },
                    ],
                    r,
                ),
                // The crown: a sphere squashed to 0.34 of the height, lumps of up to 12 %.
                TreeKind::Broadleaf => (
                    ObjectKind::Broadleaf,
                    vec![
                        Profile::Cylinder {
                            r: 0.09 * r,
                            z0: z,
                            z1: z + 0.5 * h,
                        },
                        Profile::Ellipsoid {
                            a: 1.12 * r,
                            c: 1.12 * 0.34 * h,
                            zc: z + 0.66 * h,
                        },
                    ],
                    1.12 * r,
                ),
            };
            solids.push(Solid {
                kind,
                index: i,
                shape: Shape::Revolved {
                    axis: Point2::new(t.base[0], t.base[1]),
                    parts,
                },
                center: Point2::new(t.base[0], t.base[1]),
                reach,
                z: (z, z + h * 1.05),
            });
        }
        Self {
            world: world.clone(),
            solids,
            radius: radius_m,
        }
    }

    /// The body radius, metres.
    pub fn radius_m(&self) -> f64 {
        self.radius
    }

    /// The surface under `(x, y)` (ground or ice) and its kind.
    fn surface(&self, x: f64, y: f64) -> (f64, ObjectKind) {
        let ground = self.world.ground_height(x, y);
        let ice = self
            .world
            .lakes
            .iter()
            .filter(|l| l.q(x, y) < crate::world::LAKE_ICE_EDGE_Q)
            .map(|l| l.level)
            .fold(f64::NEG_INFINITY, f64::max);
        if ice > ground {
            (ice, ObjectKind::Ice)
        } else {
            (ground, ObjectKind::Terrain)
        }
    }

    /// Altitude of the body's centre above the surface under it, metres.
    pub fn height_above_surface(&self, p: &Point3<f64>) -> f64 {
        p.z - self.surface(p.x, p.y).0
    }

    /// Whether the body at `p` touches anything.
    pub fn touches(&self, p: &Point3<f64>) -> Option<Collision> {
        self.sweep(p, p)
    }

    /// The first contact of the body moving straight from `a` to `b`, if any.
    pub fn sweep(&self, a: &Point3<f64>, b: &Point3<f64>) -> Option<Collision> {
        let d: Vector3<f64> = b - a;
        let at = |t: f64| a + d * t;
        let mut first: Option<Collision> = None;
        let mut consider = |c: Collision| {
            if first.as_ref().is_none_or(|f| c.fraction < f.fraction) {
                first = Some(c);
            }
        };
        // Broad phase: the segment's horizontal distance to the solid's footprint circle and
        // its height range against the solid's.
        let a2 = Point2::new(a.x, a.y);
        let b2 = Point2::new(b.x, b.y);
        let (zlo, zhi) = (a.z.min(b.z) - self.radius, a.z.max(b.z) + self.radius);
        for s in &self.solids {
            if s.z.0 > zhi || s.z.1 < zlo {
                continue;
            }
            let horiz = skylane_core::metrics::point_segment_distance(&s.center, &a2, &b2);
            if horiz > s.reach + self.radius {
                continue;
            }
            let f = |t: f64| s.shape.distance(&at(t));
            let (t, dist) = convex_min(f);
            if dist <= self.radius {
                // The first fraction at which the body touches: the distance decreases
                // monotonically up to the minimum, so bisect on [0, t].
                let t_hit = if f(0.0) <= self.radius {
                    0.0
                } else {
                    let (mut lo, mut hi) = (0.0, t);
                    for _ in 0..SWEEP_ITERATIONS {
                        let mid = 0.5 * (lo + hi);
                        if f(mid) <= self.radius {
                            hi = mid;
                        } else {
                            lo = mid;
                        }
                    }
                    hi
                };
                consider(Collision {
                    kind: s.kind,
                    index: Some(s.index),
                    position: at(t_hit),
                    fraction: t_hit,
                });
            }
        }
        // The ground, sampled along the step.
        let len = d.norm();
        let n = ((len / (0.25 * self.radius)).ceil() as usize).max(1);
        for i in 0..=n {
            let t = i as f64 / n as f64;
            let p = at(t);
            let (h, kind) = self.surface(p.x, p.y);
            if p.z - h < self.radius {
                consider(Collision {
                    kind,
                    index: None,
                    position: p,
                    fraction: t,
                });
                break;
            }
        }
        first
    }
}

/// The minimum of a convex function on [0, 1] by golden-section search: (argmin, min).
fn convex_min(f: impl Fn(f64) -> f64) -> (f64, f64) {
    const INV_PHI: f64 = 0.618_033_988_749_894_9;
    let (mut lo, mut hi) = (0.0f64, 1.0f64);
    let mut x1 = hi - INV_PHI * (hi - lo);
    let mut x2 = lo + INV_PHI * (hi - lo);
    let (mut f1, mut f2) = (f(x1), f(x2));
    for _ in 0..SWEEP_ITERATIONS {
        if f1 <= f2 {
            hi = x2;
            x2 = x1;
            f2 = f1;
            x1 = hi - INV_PHI * (hi - lo);
            f1 = f(x1);
        } else {
            lo = x1;
            x1 = x2;
            f1 = f2;
            x2 = lo + INV_PHI * (hi - lo);
            f2 = f(x2);
        }
    }
    // The ends too: the minimum of a monotone function lies there.
    [(0.0, f(0.0)), (1.0, f(1.0)), (x1, f1), (x2, f2)]
        .into_iter()
        .fold(
            (0.0, f64::INFINITY),
            |best, c| if c.1 < best.1 { c } else { best },
        )
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::world::{Block, Pattern, Tree};
    use skylane_core::{Route, WorldKind, WorldSpec};

    fn empty_world(kind: WorldKind) -> World {
        let r = Route::new(
            "c",
            WorldSpec { kind, seed: 5 },
            vec![Point2::new(0.0, 0.0), Point2::new(0.0, 40.0)],
        )
        .expect("route");
        let mut w = World::generate(&r).expect("world");
        w.blocks.clear();
        w.trees.clear();
        w.lakes.clear();
        w
    }

    fn block(kind: BlockKind, base: [f64; 3], size: [f64; 3], rotation: f64) -> Block {
        Block {
            base,
            size,
            rotation,
            color_a: [0.5; 3],
            color_b: [0.5; 3],
            pattern: Pattern::Solid,
            kind,
        }
    }

    fn tree(kind: TreeKind, base: [f64; 3], height: f64, radius: f64) -> Tree {
        Tree {
            base,
            height,
            radius,
            rotation: 0.3,
            color: [0.2, 0.5, 0.2],
            kind,
        }
    }

    fn p(x: f64, y: f64, z: f64) -> Point3<f64> {
        Point3::new(x, y, z)
    }

    #[test]
    fn boxes_exactly_oriented() {
        let mut w = empty_world(WorldKind::Blocks);
        // 4 m along its own x, 1 m along its own y, rotated 90°: 1 m east-west, 4 m north-south.
        w.blocks.push(block(
            BlockKind::Building,
            [10.0, 10.0, 0.0],
            [4.0, 1.0, 8.0],
            std::f64::consts::FRAC_PI_2,
        ));
        let c = Collider::with_radius(&w, 0.3);
        let inside = c.touches(&p(10.0, 11.5, 5.0)).expect("inside");
        assert_eq!(inside.kind, ObjectKind::Block);
        assert_eq!(inside.object(), "block 0");
        // Just outside its north face (2 m + radius), and just outside its east face.
        assert!(c.touches(&p(10.0, 12.0 + 0.31, 5.0)).is_none());
        assert!(c.touches(&p(10.0, 12.0 + 0.29, 5.0)).is_some());
        assert!(c.touches(&p(10.5 + 0.31, 10.0, 5.0)).is_none());
        assert!(c.touches(&p(10.5 + 0.29, 10.0, 5.0)).is_some());
        // Above the roof.
        assert!(c.touches(&p(10.0, 10.0, 8.31)).is_none());
        assert!(c.touches(&p(10.0, 10.0, 8.29)).is_some());
        // Corner: diagonal distance counts, not the per-axis one.
        let d = 0.3 / 2f64.sqrt();
        assert!(c
            .touches(&p(10.5 + d + 0.01, 12.0 + d + 0.01, 5.0))
            .is_none());
    }

    #[test]
    fn a_swept_step_through_a_thin_wall_collides() {
        let mut w = empty_world(WorldKind::Blocks);
        // A wall 5 cm thick across the line y = 20, both ends of a 2 m step well clear of it.
        w.blocks.push(block(
            BlockKind::Building,
            [0.0, 20.0, 0.0],
            [6.0, 0.05, 8.0],
            0.0,
        ));
        let c = Collider::with_radius(&w, 0.3);
        let (a, b) = (p(0.0, 19.0, 5.0), p(0.0, 21.0, 5.0));
        assert!(c.touches(&a).is_none() && c.touches(&b).is_none());
        let hit = c.sweep(&a, &b).expect("through the wall");
        // First contact when the body's front reaches the wall's south face.
        assert!(
            (hit.position.y - (20.0 - 0.025 - 0.3)).abs() < 1e-6,
            "{hit:?}"
        );
        assert!((hit.fraction - (1.0 - 0.025 - 0.3) / 2.0).abs() < 1e-6);
        // Passing beside it does not.
        assert!(c.sweep(&p(3.4, 19.0, 5.0), &p(3.4, 21.0, 5.0)).is_none());
    }

    #[test]
    fn conifers_trunk_and_tiers() {
        let mut w = empty_world(WorldKind::Landscape);
        let ground = w.ground_height(5.0, 5.0);
        w.trees
            .push(tree(TreeKind::Conifer, [5.0, 5.0, ground], 10.0, 2.0));
        let c = Collider::with_radius(&w, 0.3);
        let z = ground;
        // The lowest tier at 1/3 of its height (z0 + 0.44 h / 3): radius 2 · (1 − 1/3).
        let zt = z + 1.8 + 4.4 / 3.0;
        let rt = 2.0 * (1.0 - 1.0 / 3.0);
        let hit = c.touches(&p(5.0 + rt - 0.2, 5.0, zt)).expect("in the tier");
        assert_eq!(hit.kind, ObjectKind::Conifer);
        // The cone's slanted surface: the distance is along its normal, the horizontal gap
        // times the cosine of the slope (height 4.4 m over radius 2 m).
        let k = 4.4 / 2.0f64.hypot(4.4);
        assert!(c.touches(&p(5.0 + rt + 0.31 / k, 5.0, zt)).is_none());
        assert!(c.touches(&p(5.0 + rt + 0.29 / k, 5.0, zt)).is_some());
        // Below the tiers only the trunk (radius 0.2): clear at 0.2 + 0.31.
        assert!(c.touches(&p(5.0 + 0.51, 5.0, z + 1.0)).is_none());
        assert!(c.touches(&p(5.0 + 0.49, 5.0, z + 1.0)).is_some());
        // Above the top.
        assert!(c.touches(&p(5.0, 5.0, z + 10.31)).is_none());
        assert!(c.touches(&p(5.0, 5.0, z + 10.29)).is_some());
    }

    #[test]
    fn broadleaf_crown_is_its_bounding_ellipsoid() {
        let mut w = empty_world(WorldKind::Landscape);
        let ground = w.ground_height(-6.0, 8.0);
        w.trees
            .push(tree(TreeKind::Broadleaf, [-6.0, 8.0, ground], 8.0, 2.5));
        let c = Collider::with_radius(&w, 0.3);
        let zc = ground + 0.66 * 8.0;
        let a = 1.12 * 2.5;
        let top = zc + 1.12 * 0.34 * 8.0;
        assert_eq!(
            c.touches(&p(-6.0 + a - 0.1, 8.0, zc)).map(|h| h.kind),
            Some(ObjectKind::Broadleaf)
        );
        assert!(c.touches(&p(-6.0 + a + 0.31, 8.0, zc)).is_none());
        assert!(c.touches(&p(-6.0 + a + 0.29, 8.0, zc)).is_some());
        assert!(c.touches(&p(-6.0, 8.0, top + 0.31)).is_none());
        assert!(c.touches(&p(-6.0, 8.0, top + 0.29)).is_some());
    }

    #[test]
    fn boulders_cabins_and_the_ground() {
        let mut w = empty_world(WorldKind::Landscape);
        let g = w.ground_height(20.0, 0.0);
        w.blocks.push(block(
            BlockKind::Boulder,
            [20.0, 0.0, g - 0.3],
            [2.0, 2.0, 1.5],
            0.4,
        ));
        w.blocks.push(block(
            BlockKind::Cabin,
            [30.0, 0.0, g - 0.3],
            [4.0, 5.0, 6.0],
            1.1,
        ));
        let c = Collider::with_radius(&w, 0.3);
        assert_eq!(
            c.touches(&p(20.0, 0.0, g + 1.0)).map(|h| h.object()),
            Some("boulder 0".into())
        );
        assert_eq!(
            c.touches(&p(30.0, 0.0, g + 5.0)).map(|h| h.object()),
            Some("cabin 1".into())
        );
        // The ground: a body lower than its radius above it touches, higher does not.
        let g0 = w.ground_height(0.0, 30.0);
        assert!(c.touches(&p(0.0, 30.0, g0 + 0.31)).is_none());
        let hit = c.touches(&p(0.0, 30.0, g0 + 0.29)).expect("ground");
        assert_eq!(hit.object(), "terrain");
        // A step that descends into the ground touches it on the way.
        let hit = c
            .sweep(&p(0.0, 30.0, g0 + 1.0), &p(0.0, 31.0, g0 - 1.0))
            .expect("into the ground");
        assert!(hit.fraction > 0.0 && hit.fraction < 0.6, "{hit:?}");
    }

    #[test]
    fn generated_worlds_leave_the_route_clear() {
        // The routes' own legs at flight height touch nothing in either world.
        for kind in [WorldKind::Blocks, WorldKind::Landscape] {
            let r = crate::world::tests::route(kind, 2);
            let w = World::generate(&r).expect("world");
            let c = Collider::new(&w);
            for leg in r.waypoints.windows(2) {
                let a = p(leg[0].x, leg[0].y, r.altitude_m);
                let b = p(leg[1].x, leg[1].y, r.altitude_m);
                assert_eq!(c.sweep(&a, &b), None, "{kind:?} leg {leg:?}");
            }
        }
    }

    #[test]
    fn ellipse_distance_matches_circles_and_axes() {
        assert!((ellipse_distance(3.0, 4.0, 1.0, 1.0) - 4.0).abs() < 1e-9);
        assert!((ellipse_distance(5.0, 0.0, 2.0, 1.0) - 3.0).abs() < 1e-9);
        assert!((ellipse_distance(0.0, 5.0, 2.0, 1.0) - 4.0).abs() < 1e-9);
        assert_eq!(ellipse_distance(0.5, 0.2, 2.0, 1.0), 0.0);
        // A point near the flat side of a long ellipse: the distance is nearly vertical.
        let d = ellipse_distance(1.0, 1.5, 10.0, 1.0);
        assert!((d - 0.5).abs() < 0.01, "{d}");
    }
}
