//! CPU-side meshes of the worlds: a unit box, two tree models, terrain chunks at several
//! levels of detail (with skirts that hide the cracks between levels), lake ice and the
//! Blocks floor. Vertices are flat `f32` arrays so they upload with `bytemuck::cast_slice`.

use crate::noise::{fbm, smoothstep, value};
use crate::world::{Lake, World};

/// Floats per vertex: position (3), normal (3), colour (3) + tint weight (1).
pub const VERTEX_FLOATS: usize = 10;
/// Floats per instance: position + cosine of the rotation about z (4), scale + its sine (4),
/// colour A (4), colour B (4). The rotation's cosine and sine are computed once on the CPU,
/// not per vertex.
pub const INSTANCE_FLOATS: usize = 16;

/// Material ids shared with the shader.
pub mod material {
    /// Plain vertex/instance colour.
    pub const PLAIN: u32 = 0;
    /// The Blocks floor's tiles.
    pub const FLOOR: u32 = 1;
    /// Terrain with detail texture.
    pub const TERRAIN: u32 = 2;
    /// Lake ice.
    pub const ICE: u32 = 3;
    /// Number of material ids (boxes' patterns use 4 to 7, see `world::Pattern::material`):
    /// each gets its own render pipeline.
    pub const COUNT: u32 = 8;
}

/// Triangles with interleaved vertices.
#[derive(Debug, Default, Clone)]
pub struct MeshData {
    /// Interleaved vertex floats, [`VERTEX_FLOATS`] per vertex.
    pub vertices: Vec<f32>,
    /// Triangle indices (relative to this mesh).
    pub indices: Vec<u32>,
}

/// Where a mesh lies in a shared buffer.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct MeshRange {
    /// First index.
    pub first_index: u32,
    /// Number of indices.
    pub index_count: u32,
    /// Added to every index.
    pub base_vertex: i32,
}

impl MeshData {
    /// Number of vertices.
    pub fn vertex_count(&self) -> usize {
        self.vertices.len() / VERTEX_FLOATS
    }

    /// Adds a vertex; returns its index.
    pub fn push(&mut self, p: [f32; 3], n: [f32; 3], c: [f32; 3], tint: f32) -> u32 {
        let i = self.vertex_count() as u32;
        self.vertices
            .extend_from_slice(&[p[0], p[1], p[2], n[0], n[1], n[2], c[0], c[1], c[2], tint]);
        i
    }

    /// Appends `m` to this buffer and returns its range.
    pub fn append(&mut self, m: &MeshData) -> MeshRange {
        let r = MeshRange {
            first_index: self.indices.len() as u32,
            index_count: m.indices.len() as u32,
            base_vertex: self.vertex_count() as i32,
        };
        self.vertices.extend_from_slice(&m.vertices);
        self.indices.extend_from_slice(&m.indices);
        r
    }
}

fn normalize(v: [f32; 3]) -> [f32; 3] {
    let n = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt().max(1e-12);
    [v[0] / n, v[1] / n, v[2] / n]
}

/// A unit box: x, y in [-0.5, 0.5], z in [0, 1], flat normals, white, fully tinted.
pub fn unit_box() -> MeshData {
    let mut m = MeshData::default();
    let faces: [([f32; 3], [f32; 3], [f32; 3]); 6] = [
        ([1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]),
        ([-1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, 1.0]),
        ([0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]),
        ([0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]),
        ([0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]),
        ([0.0, 0.0, -1.0], [-1.0, 0.0, 0.0], [0.0, 1.0, 0.0]),
    ];
    for (n, u, v) in faces {
        let c = [0.5 * n[0], 0.5 * n[1], 0.5 + 0.5 * n[2]];
        let mut idx = [0u32; 4];
        for (k, (a, b)) in [(-1.0f32, -1.0f32), (1.0, -1.0), (1.0, 1.0), (-1.0, 1.0)]
            .iter()
            .enumerate()
        {
            let p = [
                c[0] + 0.5 * (a * u[0] + b * v[0]),
                c[1] + 0.5 * (a * u[1] + b * v[1]),
                c[2] + 0.5 * (a * u[2] + b * v[2]),
            ];
            idx[k] = m.push(p, n, [1.0, 1.0, 1.0], 1.0);
        }
        m.indices
            .extend_from_slice(&[idx[0], idx[1], idx[2], idx[0], idx[2], idx[3]]);
    }
    m
}

const TRUNK: [f32; 3] = [0.32, 0.22, 0.14];

fn prism(m: &mut MeshData, r: f32, z0: f32, z1: f32, seg: usize, color: [f32; 3], tint: f32) {
    for i in 0..seg {
        let a0 = i as f32 / seg as f32 * std::f32::consts::TAU;
        let a1 = (i + 1) as f32 / seg as f32 * std::f32::consts::TAU;
        let (c0, s0, c1, s1) = (a0.cos(), a0.sin(), a1.cos(), a1.sin());
        let n = normalize([(c0 + c1) * 0.5, (s0 + s1) * 0.5, 0.0]);
        let v0 = m.push([r * c0, r * s0, z0], n, color, tint);
        let v1 = m.push([r * c1, r * s1, z0], n, color, tint);
        let v2 = m.push([r * c1, r * s1, z1], n, color, tint);
        let v3 = m.push([r * c0, r * s0, z1], n, color, tint);
        m.indices.extend_from_slice(&[v0, v1, v2, v0, v2, v3]);
    }
}

fn cone(m: &mut MeshData, r: f32, z0: f32, z1: f32, seg: usize, shade: f32) {
    let slope = r / (z1 - z0);
    let apex = m.push([0.0, 0.0, z1], [0.0, 0.0, 1.0], [shade * 1.1; 3], 1.0);
    let centre = m.push([0.0, 0.0, z0], [0.0, 0.0, -1.0], [shade * 0.6; 3], 1.0);
    let mut ring = Vec::with_capacity(seg);
    let mut under = Vec::with_capacity(seg);
    for i in 0..seg {
        let a = i as f32 / seg as f32 * std::f32::consts::TAU;
        let (c, s) = (a.cos(), a.sin());
        ring.push(m.push(
            [r * c, r * s, z0],
            normalize([c, s, slope]),
            [shade; 3],
            1.0,
        ));
        under.push(m.push([r * c, r * s, z0], [0.0, 0.0, -1.0], [shade * 0.6; 3], 1.0));
    }
    for i in 0..seg {
        let j = (i + 1) % seg;
        m.indices
            .extend_from_slice(&[ring[i], ring[j], apex, under[j], under[i], centre]);
    }
}

/// A conifer of unit height and unit crown radius (scaled per instance).
pub fn conifer() -> MeshData {
    conifer_with(8, 5)
}

/// The conifer drawn far from the camera: the same tiers with fewer sides.
pub fn conifer_far() -> MeshData {
    conifer_with(5, 3)
}

fn conifer_with(sides: usize, trunk_sides: usize) -> MeshData {
    let mut m = MeshData::default();
    prism(&mut m, 0.1, 0.0, 0.35, trunk_sides, TRUNK, 0.0);
    cone(&mut m, 1.0, 0.18, 0.62, sides, 0.85);
    cone(&mut m, 0.78, 0.42, 0.84, sides, 1.0);
    cone(
        &mut m,
        0.52,
        0.66,
        1.0,
        sides.saturating_sub(1).max(3),
        1.15,
    );
    m
}

/// A broadleaf of unit height and unit crown radius: a trunk and a lumpy round crown.
pub fn broadleaf() -> MeshData {
    broadleaf_with(9, 5, 5)
}

/// The broadleaf drawn far from the camera: a coarser crown.
pub fn broadleaf_far() -> MeshData {
    broadleaf_with(6, 3, 3)
}

fn broadleaf_with(seg: usize, rings: usize, trunk_sides: usize) -> MeshData {
    let mut m = MeshData::default();
    prism(&mut m, 0.09, 0.0, 0.5, trunk_sides, TRUNK, 0.0);
    // A UV sphere, squashed and lumpy.
    let (cz, rz) = (0.66f32, 0.34f32);
    let mut idx = vec![vec![0u32; seg + 1]; rings + 1];
    for (j, row) in idx.iter_mut().enumerate() {
        let t = j as f32 / rings as f32 * std::f32::consts::PI;
        for (i, slot) in row.iter_mut().enumerate() {
            let a = i as f32 / seg as f32 * std::f32::consts::TAU;
            let lump = 1.0 + 0.12 * ((a * 3.0).sin() * (t * 2.0).cos());
            let n = [t.sin() * a.cos(), t.sin() * a.sin(), t.cos()];
            let p = [n[0] * lump, n[1] * lump, cz + n[2] * rz * lump];
            let shade = 0.8 + 0.35 * (0.5 + 0.5 * n[2]);
            *slot = m.push(p, normalize([n[0], n[1], n[2] * 2.0]), [shade; 3], 1.0);
        }
    }
    for j in 0..rings {
        for i in 0..seg {
            let (a, b, c, d) = (idx[j][i], idx[j][i + 1], idx[j + 1][i + 1], idx[j + 1][i]);
            // Counter-clockwise seen from outside (back faces are culled).
            m.indices.extend_from_slice(&[a, c, b, a, d, c]);
        }
    }
    m
}

/// The colour of the terrain at a point (linear RGB).
pub fn terrain_color(world: &World, x: f64, y: f64, h: f64, nz: f64) -> [f32; 3] {
    let s = world.texture_seed as u64;
    let mix = |a: [f64; 3], b: [f64; 3], t: f64| -> [f64; 3] {
        [
            a[0] + (b[0] - a[0]) * t,
            a[1] + (b[1] - a[1]) * t,
            a[2] + (b[2] - a[2]) * t,
        ]
    };
    // Meadow colours drift across regions: dry grass, green, heather, bare soil.
    let r1 = 0.5 + 0.5 * fbm(x / 55.0, y / 55.0, 3, s ^ 0x101);
    let r2 = 0.5 + 0.5 * fbm(x / 31.0, y / 31.0, 3, s ^ 0x202);
    let r3 = 0.5 + 0.5 * value(x / 120.0, y / 120.0, s ^ 0x303);
    let dry = [0.52, 0.46, 0.26];
    let green = [0.22, 0.36, 0.13];
    let heather = [0.38, 0.24, 0.30];
    let soil = [0.36, 0.27, 0.17];
    let mut c = mix(green, dry, smoothstep(0.3, 0.7, r1));
    c = mix(c, heather, smoothstep(0.6, 0.85, r3) * 0.8);
    c = mix(c, soil, smoothstep(0.65, 0.9, r2) * 0.7);
    // Snow patches in the lowlands, full snow above the snow line.
    let patch = 0.5 + 0.5 * fbm(x / 14.0, y / 14.0, 3, s ^ 0x404);
    let snow_line = world.params.snow_line_m + 6.0 * fbm(x / 40.0, y / 40.0, 2, s ^ 0x505);
    let snow_t = smoothstep(snow_line - 3.0, snow_line + 3.0, h).max(smoothstep(0.7, 0.78, patch));
    // Rock on steep slopes.
    let rock = [0.42, 0.40, 0.39];
    c = mix(c, rock, smoothstep(0.85, 0.7, nz));
    let snow = [0.9, 0.92, 0.96];
    c = mix(c, snow, snow_t * smoothstep(0.55, 0.75, nz));
    [c[0] as f32, c[1] as f32, c[2] as f32]
}

/// A terrain chunk `[x0, x0 + size] x [y0, y0 + size]` with grid spacing `cell`, with
/// skirts hanging below its edges.
pub fn terrain_chunk(world: &World, x0: f64, y0: f64, size: f64, cell: f64) -> MeshData {
    let n = (size / cell).round() as usize;
    let w = n + 3;
    let mut hs = vec![0.0f64; w * w];
    for j in 0..w {
        for i in 0..w {
            let x = x0 + (i as f64 - 1.0) * cell;
            let y = y0 + (j as f64 - 1.0) * cell;
            hs[j * w + i] = world.ground_height(x, y);
        }
    }
    let mut m = MeshData::default();
    let mut grid = vec![0u32; (n + 1) * (n + 1)];
    for j in 0..=n {
        for i in 0..=n {
            let (gi, gj) = (i + 1, j + 1);
            let h = hs[gj * w + gi];
            let dx = (hs[gj * w + gi + 1] - hs[gj * w + gi - 1]) / (2.0 * cell);
            let dy = (hs[(gj + 1) * w + gi] - hs[(gj - 1) * w + gi]) / (2.0 * cell);
            let nrm = normalize([-dx as f32, -dy as f32, 1.0]);
            let x = x0 + i as f64 * cell;
            let y = y0 + j as f64 * cell;
            let c = terrain_color(world, x, y, h, nrm[2] as f64);
            grid[j * (n + 1) + i] = m.push([x as f32, y as f32, h as f32], nrm, c, 0.0);
        }
    }
    for j in 0..n {
        for i in 0..n {
            let a = grid[j * (n + 1) + i];
            let b = grid[j * (n + 1) + i + 1];
            let c = grid[(j + 1) * (n + 1) + i + 1];
            let d = grid[(j + 1) * (n + 1) + i];
            m.indices.extend_from_slice(&[a, b, c, a, c, d]);
        }
    }
    // Skirts: each edge vertex gets a copy lowered well below any neighbour's error.
    let drop = (cell * 2.0 + 1.0) as f32;
    let edges: [Vec<usize>; 4] = [
        (0..=n).collect(),
        (0..=n).map(|i| n * (n + 1) + i).collect(),
        (0..=n).map(|j| j * (n + 1)).collect(),
        (0..=n).map(|j| j * (n + 1) + n).collect(),
    ];
    for e in edges {
        let mut prev: Option<(u32, u32)> = None;
        for gi in e {
            let v = grid[gi] as usize * VERTEX_FLOATS;
            let mut vert: Vec<f32> = m.vertices[v..v + VERTEX_FLOATS].to_vec();
            vert[2] -= drop;
            let low = m.push(
                [vert[0], vert[1], vert[2]],
                [vert[3], vert[4], vert[5]],
                [vert[6], vert[7], vert[8]],
                0.0,
            );
            if let Some((pt, pl)) = prev {
                m.indices
                    .extend_from_slice(&[pt, grid[gi], low, pt, low, pl]);
            }
            prev = Some((grid[gi], low));
        }
    }
    m
}

/// The ice of a lake: a flat elliptical disc at the lake's level.
pub fn ice_disc(lake: &Lake) -> MeshData {
    let mut m = MeshData::default();
    let seg = 40;
    let z = lake.level as f32;
    let c = m.push(
        [lake.center[0] as f32, lake.center[1] as f32, z],
        [0.0, 0.0, 1.0],
        lake.tint,
        0.0,
    );
    let (ux, uy) = (lake.dir[0], lake.dir[1]);
    for i in 0..seg {
        let a = i as f64 / seg as f64 * std::f64::consts::TAU;
        let (ca, sa) = (a.cos() * lake.axes[0] * 1.03, a.sin() * lake.axes[1] * 1.03);
        let x = lake.center[0] + ca * ux - sa * uy;
        let y = lake.center[1] + ca * uy + sa * ux;
        m.push([x as f32, y as f32, z], [0.0, 0.0, 1.0], lake.tint, 0.0);
    }
    for i in 0..seg {
        let a = 1 + i as u32;
        let b = 1 + ((i + 1) % seg) as u32;
        m.indices.extend_from_slice(&[c, a, b]);
    }
    m
}

/// Side of the Blocks floor's grid cells, metres: the floor is a grid rather than one quad
/// so that the per-vertex distance fog interpolates smoothly over it.
pub const FLOOR_CELL_M: f64 = 32.0;

/// The Blocks floor: a flat grid over the whole world (its texture is procedural).
pub fn floor_quad(world: &World) -> MeshData {
    let mut m = MeshData::default();
    let (lo, hi) = (world.min, world.max);
    let nx = ((hi.x - lo.x) / FLOOR_CELL_M).ceil().max(1.0) as usize;
    let ny = ((hi.y - lo.y) / FLOOR_CELL_M).ceil().max(1.0) as usize;
    let n = [0.0, 0.0, 1.0];
    let c = [1.0, 1.0, 1.0];
    for j in 0..=ny {
        for i in 0..=nx {
            let x = lo.x + (hi.x - lo.x) * i as f64 / nx as f64;
            let y = lo.y + (hi.y - lo.y) * j as f64 / ny as f64;
            m.push([x as f32, y as f32, 0.0], n, c, 0.0);
        }
    }
    let row = (nx + 1) as u32;
    for j in 0..ny as u32 {
        for i in 0..nx as u32 {
            let a = j * row + i;
            let (b, d, e) = (a + 1, a + row + 1, a + row);
            m.indices.extend_from_slice(&[a, b, d, a, d, e]);
        }
    }
    m
}
