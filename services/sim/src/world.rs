//! Worlds generated from a route: `blocks` (coloured boxes on a tiled floor) and
//! `landscape` (terrain, mountains, frozen lakes, trees, snow, boulders and cabins).
//!
//! Generation is deterministic: a [`ChaCha8Rng`] seeded from the route's `world.seed`
//! places every object, and the terrain is seeded value noise built from integer hashing and
//! polynomials only, so the same route gives a bit-identical [`World`] on every machine.
//! Objects keep [`WorldParams::clearance_m`] away from the route's legs (measured from their
//! bounding circle), so that envelope paths never fly into one.

use crate::error::{Result, SimError};
use crate::noise::{fbm, ridged, smoothstep, value};
use nalgebra::Point2;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use skylane_core::metrics::point_segment_distance;
use skylane_core::{Route, WorldKind, WorldSpec};

/// Tunable numbers of the world generators, with the defaults used by [`World::generate`].
#[derive(Debug, Clone, PartialEq)]
pub struct WorldParams {
    /// No object's bounding circle comes closer than this to a route leg, metres.
    pub clearance_m: f64,
    /// The Blocks world extends this far beyond the route's bounding box, metres.
    pub blocks_margin_m: f64,
    /// The Landscape world extends this far beyond the route's bounding box, metres.
    pub landscape_margin_m: f64,
    /// The largest route extent (per axis) a world is generated for, metres.
    pub max_route_span_m: f64,
    /// Boxes in the Blocks world (about; placement may reject a few).
    pub blocks_count: usize,
    /// Boxes are placed within this distance of the route's bounding box, metres.
    pub blocks_scatter_m: f64,
    /// Tree density in forested parts of the Landscape, trees per square metre.
    pub tree_density_per_m2: f64,
    /// Trees grow within this distance of the route, metres.
    pub tree_range_m: f64,
    /// Frozen lakes per 100 m of route (at least two).
    pub lakes_per_100m: f64,
    /// Snow covers all terrain above this height, metres.
    pub snow_line_m: f64,
    /// Height amplitude of the ground directly under the route, metres.
    pub route_ground_amplitude_m: f64,
    /// Hills reach this height (beyond about 60 m from the route), metres.
    pub hill_height_m: f64,
    /// Mountains reach this height in the distance, metres.
    pub mountain_height_m: f64,
    /// Distance from the route where mountains start / reach full height, metres.
    pub mountain_start_m: f64,
    /// See `mountain_start_m`.
    pub mountain_full_m: f64,
}

impl Default for WorldParams {
    fn default() -> Self {
        Self {
            clearance_m: 4.0,
            blocks_margin_m: skylane_core::params::BLOCKS_WORLD_MARGIN_M,
            landscape_margin_m: skylane_core::params::LANDSCAPE_WORLD_MARGIN_M,
            max_route_span_m: 2000.0,
            blocks_count: 360,
            blocks_scatter_m: 70.0,
            tree_density_per_m2: 1.0 / 90.0,
            tree_range_m: 200.0,
            lakes_per_100m: 2.5,
            snow_line_m: 28.0,
            route_ground_amplitude_m: 0.5,
            hill_height_m: 14.0,
            mountain_height_m: 150.0,
            mountain_start_m: 110.0,
            mountain_full_m: 380.0,
        }
    }
}

/// Surface patterns of boxes (drawn procedurally by the renderer in the box's own frame).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Pattern {
    /// One colour.
    Solid,
    /// Horizontal bands of the two colours.
    Bands,
    /// A 3D checkerboard.
    Checker,
    /// A grid of windows of the second colour.
    Windows,
    /// Vertical stripes.
    Stripes,
}

impl Pattern {
    /// The renderer's material id.
    pub fn material(self) -> u32 {
        match self {
            Pattern::Solid => 0,
            Pattern::Bands => 4,
            Pattern::Checker => 5,
            Pattern::Windows => 6,
            Pattern::Stripes => 7,
        }
    }
}

/// What a box stands for.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum BlockKind {
    /// A building of the Blocks world.
    Building,
    /// A boulder of the Landscape.
    Boulder,
    /// A cabin of the Landscape.
    Cabin,
}

/// Elliptical "radius" ([`Lake::q`]) within which a lake is covered by ice.
pub const LAKE_ICE_EDGE_Q: f64 = 1.02;

/// An axis-aligned (in its own frame) box resting on the ground or on another box.
#[derive(Debug, Clone, PartialEq)]
pub struct Block {
    /// Centre of the base, world frame, metres (z = the base's height).
    pub base: [f64; 3],
    /// Size along its own x, y, z, metres.
    pub size: [f64; 3],
    /// Rotation about +z (counter-clockwise from +x), radians.
    pub rotation: f64,
    /// Main colour, linear RGB in [0, 1].
    pub color_a: [f32; 3],
    /// Pattern colour.
    pub color_b: [f32; 3],
    /// Surface pattern.
    pub pattern: Pattern,
    /// What it stands for.
    pub kind: BlockKind,
}

impl Block {
    /// Radius of the footprint's bounding circle, metres.
    pub fn footprint_radius(&self) -> f64 {
        0.5 * (self.size[0] * self.size[0] + self.size[1] * self.size[1]).sqrt()
    }
}

/// Kinds of tree.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum TreeKind {
    /// A stacked-cone conifer.
    Conifer,
    /// A round-crowned broadleaf.
    Broadleaf,
}

/// One tree.
#[derive(Debug, Clone, PartialEq)]
pub struct Tree {
    /// Foot of the trunk, world frame, metres.
    pub base: [f64; 3],
    /// Total height, metres.
    pub height: f64,
    /// Crown radius, metres.
    pub radius: f64,
    /// Rotation about +z, radians.
    pub rotation: f64,
    /// Foliage colour, linear RGB.
    pub color: [f32; 3],
    /// Kind.
    pub kind: TreeKind,
}

/// A frozen lake: an elliptical patch of flat ice.
#[derive(Debug, Clone, PartialEq)]
pub struct Lake {
    /// Centre, metres.
    pub center: [f64; 2],
    /// Semi-axes, metres.
    pub axes: [f64; 2],
    /// Unit direction of the first axis.
    pub dir: [f64; 2],
    /// Height of the ice surface, metres.
    pub level: f64,
    /// Ice tint, linear RGB.
    pub tint: [f32; 3],
}

impl Lake {
    /// Elliptical "radius" of a point: < 1 inside.
    pub fn q(&self, x: f64, y: f64) -> f64 {
        let (dx, dy) = (x - self.center[0], y - self.center[1]);
        let u = (dx * self.dir[0] + dy * self.dir[1]) / self.axes[0];
        let v = (-dx * self.dir[1] + dy * self.dir[0]) / self.axes[1];
        (u * u + v * v).sqrt()
    }
}

/// Lighting and atmosphere.
#[derive(Debug, Clone, PartialEq)]
pub struct Sky {
    /// Unit vector towards the sun (world frame).
    pub sun_dir: [f64; 3],
    /// Sun colour and intensity.
    pub sun_color: [f32; 3],
    /// Ambient light colour.
    pub ambient: [f32; 3],
    /// Sky colour at the zenith.
    pub zenith: [f32; 3],
    /// Sky (and fog) colour at the horizon.
    pub horizon: [f32; 3],
    /// Exponential fog density, per metre.
    pub fog_density: f32,
}

/// A generated world.
#[derive(Debug, Clone, PartialEq)]
pub struct World {
    /// Kind and seed it was generated from.
    pub spec: WorldSpec,
    /// Name of the route it was generated for.
    pub route_name: String,
    /// The route's waypoints (the world keeps clear of its legs).
    pub waypoints: Vec<Point2<f64>>,
    /// Lower-left corner of the world, metres.
    pub min: Point2<f64>,
    /// Upper-right corner of the world, metres.
    pub max: Point2<f64>,
    /// The generator's parameters.
    pub params: WorldParams,
    /// Boxes (buildings in Blocks; boulders and cabins in Landscape).
    pub blocks: Vec<Block>,
    /// Trees (Landscape only).
    pub trees: Vec<Tree>,
    /// Frozen lakes (Landscape only).
    pub lakes: Vec<Lake>,
    /// Lighting and atmosphere.
    pub sky: Sky,
    /// Seed of the terrain noise and the renderer's procedural textures.
    pub texture_seed: u32,
}

fn rng_color(rng: &mut ChaCha8Rng, sat_lo: f64, val_lo: f64) -> [f32; 3] {
    hsv(
        rng.random_range(0.0..1.0),
        rng.random_range(sat_lo..1.0),
        rng.random_range(val_lo..1.0),
    )
}

/// HSV (all in [0, 1]) to linear-ish RGB, polynomial only.
pub fn hsv(h: f64, s: f64, v: f64) -> [f32; 3] {
    let h6 = (h.rem_euclid(1.0)) * 6.0;
    let c = v * s;
    let x = c * (1.0 - ((h6 % 2.0) - 1.0).abs());
    let (r, g, b) = match h6 as u32 {
        0 => (c, x, 0.0),
        1 => (x, c, 0.0),
        2 => (0.0, c, x),
        3 => (0.0, x, c),
        4 => (x, 0.0, c),
        _ => (c, 0.0, x),
    };
    let m = v - c;
    [(r + m) as f32, (g + m) as f32, (b + m) as f32]
}

impl World {
    /// Generates the world of `route` with the default [`WorldParams`].
    pub fn generate(route: &Route) -> Result<World> {
        Self::generate_with(route, WorldParams::default())
    }

    /// Generates the world of `route` with explicit parameters.
    pub fn generate_with(route: &Route, params: WorldParams) -> Result<World> {
        let (lo, hi) = route.bounds();
        let span = (hi.x - lo.x).max(hi.y - lo.y);
        if span > params.max_route_span_m {
            return Err(SimError::RouteTooLarge {
                route: route.name.clone(),
                reason: format!(
                    "its waypoints span {span:.0} m; the world generator supports at most {:.0} m",
                    params.max_route_span_m
                ),
            });
        }
        let far = lo.x.abs().max(lo.y.abs()).max(hi.x.abs()).max(hi.y.abs());
        if far > 1.0e5 {
            return Err(SimError::RouteTooLarge {
                route: route.name.clone(),
                reason: format!("its waypoints lie {far:.0} m from the origin (at most 100000 m)"),
            });
        }
        let margin = match route.world.kind {
            WorldKind::Blocks => params.blocks_margin_m,
            WorldKind::Landscape => params.landscape_margin_m,
        };
        let mut rng = ChaCha8Rng::seed_from_u64(route.world.seed);
        let texture_seed: u32 = rng.random();
        let mut w = World {
            spec: route.world,
            route_name: route.name.clone(),
            waypoints: route.waypoints.clone(),
            min: Point2::new(lo.x - margin, lo.y - margin),
            max: Point2::new(hi.x + margin, hi.y + margin),
            params,
            blocks: Vec::new(),
            trees: Vec::new(),
            lakes: Vec::new(),
            sky: Sky {
                sun_dir: [0.0, 0.0, 1.0],
                sun_color: [1.0, 1.0, 1.0],
                ambient: [0.3, 0.3, 0.3],
                zenith: [0.2, 0.4, 0.8],
                horizon: [0.7, 0.8, 0.9],
                fog_density: 0.002,
            },
            texture_seed,
        };
        w.sky = make_sky(&mut rng, route.world.kind);
        match route.world.kind {
            WorldKind::Blocks => w.generate_blocks(&mut rng),
            WorldKind::Landscape => w.generate_landscape(&mut rng),
        }
        tracing::debug!(
            blocks = w.blocks.len(),
            trees = w.trees.len(),
            lakes = w.lakes.len(),
            "generated {} world for route {}",
            w.spec.kind,
            w.route_name
        );
        Ok(w)
    }

    /// Horizontal distance from `(x, y)` to the nearest route leg, metres.
    pub fn route_distance(&self, x: f64, y: f64) -> f64 {
        let p = Point2::new(x, y);
        self.waypoints
            .windows(2)
            .map(|l| point_segment_distance(&p, &l[0], &l[1]))
            .fold(f64::INFINITY, f64::min)
    }

    /// Whether `(x, y)` lies inside the world's bounds.
    pub fn contains(&self, x: f64, y: f64) -> bool {
        x >= self.min.x && x <= self.max.x && y >= self.min.y && y <= self.max.y
    }

    /// An error unless `(x, y)` lies inside the world.
    pub fn check_inside(&self, x: f64, y: f64) -> Result<()> {
        if self.contains(x, y) {
            Ok(())
        } else {
            Err(SimError::OutsideWorld {
                route: self.route_name.clone(),
                x,
                y,
                min_x: self.min.x,
                max_x: self.max.x,
                min_y: self.min.y,
                max_y: self.max.y,
            })
        }
    }

    /// The terrain height without lakes (zero in Blocks), metres.
    fn raw_height(&self, x: f64, y: f64) -> f64 {
        if self.spec.kind == WorldKind::Blocks {
            return 0.0;
        }
        let s = self.texture_seed as u64;
        let p = &self.params;
        let d = self.route_distance(x, y);
        let gentle = p.route_ground_amplitude_m * fbm(x / 23.0, y / 23.0, 3, s);
        let hill_t = smoothstep(12.0, 90.0, d);
        let hills = p.hill_height_m * (0.5 + 0.5 * fbm(x / 70.0, y / 70.0, 4, s ^ 0x51)) * hill_t;
        let m_t = smoothstep(p.mountain_start_m, p.mountain_full_m, d);
        let mountains = if m_t > 0.0 {
            p.mountain_height_m * m_t * (0.35 + 0.65 * ridged(x / 190.0, y / 190.0, 5, s ^ 0x77))
        } else {
            0.0
        };
        gentle + hills + mountains
    }

    /// The ground height at `(x, y)`, metres (zero everywhere in Blocks).
    pub fn ground_height(&self, x: f64, y: f64) -> f64 {
        let mut h = self.raw_height(x, y);
        for l in &self.lakes {
            let q = l.q(x, y);
            if q < 1.35 {
                let bed = l.level - 0.4;
                let t = smoothstep(1.35, 0.95, q);
                h += (bed - h) * t;
            }
        }
        h
    }

    /// Whether `(x, y)` lies on a frozen lake.
    pub fn on_lake(&self, x: f64, y: f64) -> bool {
        self.lakes.iter().any(|l| l.q(x, y) < LAKE_ICE_EDGE_Q)
    }

    fn clear_of_route(&self, x: f64, y: f64, radius: f64) -> bool {
        self.route_distance(x, y) - radius >= self.params.clearance_m
    }

    fn route_point(&self, rng: &mut ChaCha8Rng) -> Point2<f64> {
        let n = self.waypoints.len() - 1;
        let i = rng.random_range(0..n);
        let t: f64 = rng.random_range(0.0..1.0);
        self.waypoints[i] + (self.waypoints[i + 1] - self.waypoints[i]) * t
    }

    fn generate_blocks(&mut self, rng: &mut ChaCha8Rng) {
        let target = self.params.blocks_count;
        let (lo, hi) = (self.min, self.max);
        let scatter = self.params.blocks_scatter_m;
        let inner_lo = Point2::new(
            lo.x + self.params.blocks_margin_m - scatter,
            lo.y + self.params.blocks_margin_m - scatter,
        );
        let inner_hi = Point2::new(
            hi.x - self.params.blocks_margin_m + scatter,
            hi.y - self.params.blocks_margin_m + scatter,
        );
        let mut attempts = 0;
        while self.blocks.len() < target && attempts < target * 40 {
            attempts += 1;
            // Half of the groups start near the route so every view has mid-range landmarks.
            let c = if rng.random_bool(0.5) {
                let p = self.route_point(rng);
                Point2::new(
                    p.x + rng.random_range(-25.0..25.0),
                    p.y + rng.random_range(-25.0..25.0),
                )
            } else {
                Point2::new(
                    rng.random_range(inner_lo.x..inner_hi.x),
                    rng.random_range(inner_lo.y..inner_hi.y),
                )
            };
            let kind = rng.random_range(0..10);
            let base_color = rng_color(rng, 0.35, 0.35);
            let mut group: Vec<Block> = Vec::new();
            match kind {
                0..=2 => {
                    // A row along a random direction.
                    let n = rng.random_range(4..11);
                    let (dx, dy) = unit_dir(rng);
                    let spacing = rng.random_range(2.5..6.0);
                    let size = [
                        rng.random_range(1.0..3.0),
                        rng.random_range(1.0..3.0),
                        rng.random_range(1.0..6.0),
                    ];
                    let rot = rng.random_range(0.0..std::f64::consts::PI);
                    for i in 0..n {
                        let s = i as f64 * spacing;
                        let mut b = self.random_block(rng, c.x + dx * s, c.y + dy * s, base_color);
                        b.size = [size[0], size[1], size[2] * rng.random_range(0.6..1.4)];
                        b.rotation = rot;
                        group.push(b);
                    }
                }
                3..=5 => {
                    // A cluster.
                    let n = rng.random_range(3..9);
                    for _ in 0..n {
                        let x = c.x + rng.random_range(-6.0..6.0);
                        let y = c.y + rng.random_range(-6.0..6.0);
                        group.push(self.random_block(rng, x, y, base_color));
                    }
                }
                6 => {
                    // A tower, taller than the flight height, maybe stacked.
                    let levels = rng.random_range(1..4);
                    let mut z = 0.0;
                    let mut w = rng.random_range(2.5..6.0);
                    for _ in 0..levels {
                        let h = rng.random_range(4.0..12.0);
                        let mut b = self.random_block(rng, c.x, c.y, base_color);
                        b.base[2] = z;
                        b.size = [w, w * rng.random_range(0.7..1.3), h];
                        b.color_a = rng_color(rng, 0.4, 0.4);
                        group.push(b);
                        z += h;
                        w *= 0.7;
                    }
                }
                _ => group.push(self.random_block(rng, c.x, c.y, base_color)),
            }
            for b in group {
                if self.blocks.len() >= target {
                    break;
                }
                if self.clear_of_route(b.base[0], b.base[1], b.footprint_radius())
                    && self.contains(b.base[0], b.base[1])
                {
                    self.blocks.push(b);
                }
            }
        }
    }

    fn random_block(&self, rng: &mut ChaCha8Rng, x: f64, y: f64, family: [f32; 3]) -> Block {
        let pattern = match rng.random_range(0..6) {
            0 | 1 => Pattern::Solid,
            2 => Pattern::Bands,
            3 => Pattern::Checker,
            4 => Pattern::Windows,
            _ => Pattern::Stripes,
        };
        let jitter =
            |c: f32, rng: &mut ChaCha8Rng| (c + rng.random_range(-0.15..0.15)).clamp(0.02, 1.0);
        let color_a = [
            jitter(family[0], rng),
            jitter(family[1], rng),
            jitter(family[2], rng),
        ];
        Block {
            base: [x, y, 0.0],
            size: [
                rng.random_range(0.8..4.5),
                rng.random_range(0.8..4.5),
                rng.random_range(0.8..9.0),
            ],
            rotation: rng.random_range(0.0..std::f64::consts::PI),
            color_a,
            color_b: rng_color(rng, 0.2, 0.5),
            pattern,
            kind: BlockKind::Building,
        }
    }

    fn generate_landscape(&mut self, rng: &mut ChaCha8Rng) {
        // Lakes first: the terrain is flattened under them.
        let len = skylane_core::route_length(&self.waypoints);
        let n_lakes = ((len / 100.0) * self.params.lakes_per_100m).ceil().max(2.0) as usize;
        let mut tries = 0;
        while self.lakes.len() < n_lakes && tries < n_lakes * 30 {
            tries += 1;
            let p = self.route_point(rng);
            let (dx, dy) = unit_dir(rng);
            let dist = rng.random_range(0.0..70.0);
            let c = [p.x + dx * dist, p.y + dy * dist];
            let a = rng.random_range(7.0..26.0);
            let b = a * rng.random_range(0.45..1.0);
            if self.lakes.iter().any(|l| {
                ((l.center[0] - c[0]).powi(2) + (l.center[1] - c[1]).powi(2)).sqrt()
                    < l.axes[0] + a + 5.0
            }) {
                continue;
            }
            let (ux, uy) = unit_dir(rng);
            let level = self
                .raw_height(c[0], c[1])
                .min(self.route_ground_level(c[0], c[1]))
                - 0.3;
            let t = rng.random_range(0.0..1.0f32);
            self.lakes.push(Lake {
                center: c,
                axes: [a, b],
                dir: [ux, uy],
                level,
                tint: [0.72 + 0.1 * t, 0.85 + 0.05 * t, 0.95],
            });
        }
        // Trees on a jittered grid, in forest patches, clear of the route and lakes.
        let s = self.texture_seed as u64;
        let cell = (1.0 / self.params.tree_density_per_m2).sqrt();
        let range = self.params.tree_range_m;
        let (lo, hi) = self.route_box(range);
        let nx = ((hi.x - lo.x) / cell).ceil() as i64;
        let ny = ((hi.y - lo.y) / cell).ceil() as i64;
        for j in 0..ny {
            for i in 0..nx {
                let x = lo.x + (i as f64 + rng.random_range(0.0..1.0)) * cell;
                let y = lo.y + (j as f64 + rng.random_range(0.0..1.0)) * cell;
                let roll: f64 = rng.random_range(0.0..1.0);
                let forest = 0.5 + 0.5 * fbm(x / 45.0, y / 45.0, 3, s ^ 0x3);
                let d = self.route_distance(x, y);
                if d > range || roll > forest * forest * 1.6 {
                    continue;
                }
                let height = rng.random_range(4.0..13.0);
                let radius = height * rng.random_range(0.22..0.35);
                if !self.clear_of_route(x, y, radius) || self.lakes.iter().any(|l| l.q(x, y) < 1.25)
                {
                    continue;
                }
                let h = self.ground_height(x, y);
                if h > self.params.snow_line_m + 8.0 {
                    continue;
                }
                let region = value(x / 60.0, y / 60.0, s ^ 0x9);
                let kind = if region + rng.random_range(-0.5..0.5) > -0.1 {
                    TreeKind::Conifer
                } else {
                    TreeKind::Broadleaf
                };
                let color = match kind {
                    TreeKind::Conifer => hsv(
                        rng.random_range(0.28..0.45),
                        rng.random_range(0.45..0.8),
                        rng.random_range(0.18..0.45),
                    ),
                    // Autumn broadleaves: yellows, oranges, reds, some green.
                    TreeKind::Broadleaf => hsv(
                        (0.12 * (0.5 + 0.5 * value(x / 35.0, y / 35.0, s ^ 0x21))
                            + rng.random_range(-0.03..0.05))
                        .rem_euclid(1.0),
                        rng.random_range(0.6..0.95),
                        rng.random_range(0.5..0.9),
                    ),
                };
                self.trees.push(Tree {
                    base: [x, y, h - 0.2],
                    height,
                    radius,
                    rotation: rng.random_range(0.0..std::f64::consts::TAU),
                    color,
                    kind,
                });
            }
        }
        // Boulders and cabins: coloured mid-range landmarks.
        let n_marks = ((len / 100.0) * 30.0).ceil().max(20.0) as usize;
        for _ in 0..n_marks * 3 {
            if self.blocks.len() >= n_marks {
                break;
            }
            let p = self.route_point(rng);
            let x = p.x + rng.random_range(-60.0..60.0);
            let y = p.y + rng.random_range(-60.0..60.0);
            let cabin = rng.random_bool(0.4);
            let mut b = self.random_block(rng, x, y, [0.5, 0.5, 0.5]);
            if cabin {
                b.kind = BlockKind::Cabin;
                b.size = [
                    rng.random_range(3.0..6.0),
                    rng.random_range(3.0..8.0),
                    rng.random_range(2.5..4.5),
                ];
                b.color_a = hsv(
                    [0.0, 0.02, 0.08, 0.6, 0.13][rng.random_range(0..5)],
                    rng.random_range(0.5..0.9),
                    rng.random_range(0.4..0.8),
                );
                b.color_b = [0.95, 0.93, 0.85];
                b.pattern = if rng.random_bool(0.5) {
                    Pattern::Windows
                } else {
                    Pattern::Stripes
                };
            } else {
                b.kind = BlockKind::Boulder;
                let g = rng.random_range(0.3..0.6f32);
                b.color_a = [g, g * 0.97, g * 0.92];
                b.color_b = [g * 0.7, g * 0.7, g * 0.7];
                b.pattern = Pattern::Solid;
                b.size = [
                    rng.random_range(0.8..3.5),
                    rng.random_range(0.8..3.5),
                    rng.random_range(0.6..2.5),
                ];
            }
            if !self.clear_of_route(x, y, b.footprint_radius())
                || self.lakes.iter().any(|l| l.q(x, y) < 1.2)
                || self.trees.iter().any(|t| {
                    ((t.base[0] - x).powi(2) + (t.base[1] - y).powi(2))
                        < (t.radius + b.footprint_radius()).powi(2)
                })
            {
                continue;
            }
            b.base[2] = self.ground_height(x, y) - 0.3;
            self.blocks.push(b);
        }
    }

    fn route_ground_level(&self, x: f64, y: f64) -> f64 {
        // The ground level of the nearest route point, so a lake under the route lies
        // just below the terrain there.
        let s = self.texture_seed as u64;
        self.params.route_ground_amplitude_m * fbm(x / 23.0, y / 23.0, 3, s)
    }

    fn route_box(&self, pad: f64) -> (Point2<f64>, Point2<f64>) {
        let (mut lo, mut hi) = (self.waypoints[0], self.waypoints[0]);
        for w in &self.waypoints {
            lo.x = lo.x.min(w.x);
            lo.y = lo.y.min(w.y);
            hi.x = hi.x.max(w.x);
            hi.y = hi.y.max(w.y);
        }
        (
            Point2::new((lo.x - pad).max(self.min.x), (lo.y - pad).max(self.min.y)),
            Point2::new((hi.x + pad).min(self.max.x), (hi.y + pad).min(self.max.y)),
        )
    }

    /// A 64-bit fingerprint of everything generated (objects and a terrain sample grid);
    /// equal worlds have equal fingerprints on every machine.
    pub fn fingerprint(&self) -> u64 {
        let mut h = Fnv::default();
        h.f(self.min.x);
        h.f(self.min.y);
        h.f(self.max.x);
        h.f(self.max.y);
        for b in &self.blocks {
            b.base.iter().chain(&b.size).for_each(|v| h.f(*v));
            h.f(b.rotation);
            b.color_a
                .iter()
                .chain(&b.color_b)
                .for_each(|v| h.f(*v as f64));
            h.u(b.pattern.material() as u64);
        }
        for t in &self.trees {
            t.base.iter().for_each(|v| h.f(*v));
            h.f(t.height);
            h.f(t.radius);
            t.color.iter().for_each(|v| h.f(*v as f64));
        }
        for l in &self.lakes {
            l.center
                .iter()
                .chain(&l.axes)
                .chain(&l.dir)
                .for_each(|v| h.f(*v));
            h.f(l.level);
        }
        let n = 24;
        for j in 0..=n {
            for i in 0..=n {
                let x = self.min.x + (self.max.x - self.min.x) * i as f64 / n as f64;
                let y = self.min.y + (self.max.y - self.min.y) * j as f64 / n as f64;
                h.f(self.ground_height(x, y));
            }
        }
        h.0
    }
}

fn unit_dir(rng: &mut ChaCha8Rng) -> (f64, f64) {
    loop {
        let x: f64 = rng.random_range(-1.0..1.0);
        let y: f64 = rng.random_range(-1.0..1.0);
        let n = (x * x + y * y).sqrt();
        if n > 0.1 && n <= 1.0 {
            return (x / n, y / n);
        }
    }
}

fn make_sky(rng: &mut ChaCha8Rng, kind: WorldKind) -> Sky {
    // Sun from a random azimuth, 35-60 degrees high (unit vector built without trig).
    let (dx, dy) = unit_dir(rng);
    let elev_z: f64 = rng.random_range(0.57..0.87);
    let horiz = (1.0 - elev_z * elev_z).sqrt();
    let sun_dir = [dx * horiz, dy * horiz, elev_z];
    match kind {
        WorldKind::Blocks => Sky {
            sun_dir,
            sun_color: [1.0, 0.96, 0.88],
            ambient: [0.36, 0.38, 0.44],
            zenith: [0.16, 0.34, 0.72],
            horizon: [0.68, 0.78, 0.9],
            fog_density: 0.004,
        },
        WorldKind::Landscape => Sky {
            sun_dir,
            sun_color: [1.05, 0.98, 0.9],
            ambient: [0.34, 0.38, 0.46],
            zenith: [0.2, 0.38, 0.75],
            horizon: [0.76, 0.83, 0.92],
            fog_density: 0.0022,
        },
    }
}

#[derive(Default)]
struct Fnv(u64);
impl Fnv {
    fn u(&mut self, v: u64) {
        if self.0 == 0 {
            self.0 = 0xcbf2_9ce4_8422_2325;
        }
        for b in v.to_le_bytes() {
            self.0 ^= b as u64;
            self.0 = self.0.wrapping_mul(0x0100_0000_01b3);
        }
    }
    fn f(&mut self, v: f64) {
        self.u(v.to_bits());
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// A four-waypoint test route in a world of `kind`.
    pub(crate) fn route(kind: WorldKind, seed: u64) -> Route {
        Route::new(
            "t",
            WorldSpec { kind, seed },
            vec![
                Point2::new(0.0, 0.0),
                Point2::new(0.0, 30.0),
                Point2::new(20.0, 40.0),
                Point2::new(25.0, 10.0),
            ],
        )
        .expect("route")
    }

    #[test]
    fn same_seed_same_world_different_seed_differs() {
        for kind in [WorldKind::Blocks, WorldKind::Landscape] {
            let a = World::generate(&route(kind, 7)).expect("gen");
            let b = World::generate(&route(kind, 7)).expect("gen");
            let c = World::generate(&route(kind, 8)).expect("gen");
            assert_eq!(a, b);
            assert_eq!(a.fingerprint(), b.fingerprint());
            assert_ne!(a.fingerprint(), c.fingerprint());
            assert_ne!(a.blocks, c.blocks);
        }
    }

    #[test]
    fn nothing_inside_the_clearance() {
        for kind in [WorldKind::Blocks, WorldKind::Landscape] {
            for seed in 0..3 {
                let w = World::generate(&route(kind, seed)).expect("gen");
                let c = w.params.clearance_m;
                assert!(!w.blocks.is_empty());
                for b in &w.blocks {
                    let d = w.route_distance(b.base[0], b.base[1]) - b.footprint_radius();
                    assert!(d >= c, "box at {:?} only {d} m from the route", b.base);
                }
                for t in &w.trees {
                    let d = w.route_distance(t.base[0], t.base[1]) - t.radius;
                    assert!(d >= c, "tree at {:?} only {d} m from the route", t.base);
                }
            }
        }
    }

    #[test]
    fn blocks_world_has_hundreds_of_varied_boxes() {
        let w = World::generate(&route(WorldKind::Blocks, 1)).expect("gen");
        assert!(w.blocks.len() >= 200, "{}", w.blocks.len());
        assert!(w.blocks.iter().any(|b| b.base[2] + b.size[2] > 5.0));
        assert!(w.blocks.iter().any(|b| b.pattern == Pattern::Windows));
    }

    #[test]
    fn landscape_is_gentle_under_the_route_and_high_far_away() {
        let r = route(WorldKind::Landscape, 3);
        let w = World::generate(&r).expect("gen");
        for i in 0..=30 {
            let y = i as f64;
            assert!(
                w.ground_height(0.0, y).abs() < 1.5,
                "{}",
                w.ground_height(0.0, y)
            );
        }
        let far = w.ground_height(w.max.x - 5.0, w.max.y - 5.0);
        assert!(far > 40.0, "far ground only {far} m high");
        assert!(!w.trees.is_empty() && w.lakes.len() >= 2);
    }

    #[test]
    fn oversized_route_is_refused() {
        let r = Route::new(
            "big",
            WorldSpec {
                kind: WorldKind::Blocks,
                seed: 1,
            },
            vec![Point2::new(0.0, 0.0), Point2::new(0.0, 5000.0)],
        )
        .expect("route");
        let e = World::generate(&r).expect_err("too large").to_string();
        assert!(e.contains("5000"), "{e}");
    }
}
