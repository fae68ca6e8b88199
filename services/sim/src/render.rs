//! The headless `wgpu` renderer: created once per world and camera size, then asked for
//! frame after frame.
//!
//! Each [`Renderer::render`] updates one uniform buffer, culls terrain chunks and tree
//! batches against the view frustum (picking each chunk's level of detail by distance),
//! draws a depth-only shadow map from the sun around the camera, then instanced boxes and
//! trees, lake ice, the terrain or floor and last the sky (front to back, so hidden
//! fragments are rejected early) and reads the frame back as RGB. Procedural patterns are
//! filtered by their screen-space derivatives so they fade instead of aliasing; 4x MSAA is
//! available ([`RenderConfig::msaa_samples`]) but costs 2-6x on CPU drivers. On machines
//! without a GPU wgpu runs on Mesa's CPU Vulkan driver (lavapipe), or GL on llvmpipe.
//!
//! Speed on CPU drivers: llvmpipe runs every branch of a shader for every pixel, so each
//! material has its own pipeline with the material folded in as an override constant
//! (boxes are grouped by pattern, one instanced draw per group); per-pixel work is kept
//! small (no `pow`, shadow coordinates per vertex); rotations are precomputed per
//! instance; terrain levels of detail are coarse where the camera can only be far; the
//! sky is drawn once per renderer into a panorama and looked up by a coarse grid (the
//! camera is level and the sky at infinity, so a frame's sky depends on its yaw alone);
//! the shadow map is redrawn only when the camera enters another cell of an 8 m grid;
//! back faces of objects are culled, and far trees use coarser meshes.
//! [`Renderer::last_stats`] counts draw calls and triangles per pass.

use crate::error::{Result, SimError};
use crate::mesh::{self, material, MeshData, MeshRange, INSTANCE_FLOATS, VERTEX_FLOATS};
use crate::world::{TreeKind, World};
use image::RgbImage;
use nalgebra::{Matrix4, Point3, Vector3, Vector4};
use skylane_core::{params, Pose, WorldKind};
use std::collections::VecDeque;
use std::sync::mpsc;

/// Limits and quality settings of the renderer.
#[derive(Debug, Clone, PartialEq)]
pub struct RenderConfig {
    /// Horizontal field of view, degrees.
    pub hfov_deg: f64,
    /// Multisample anti-aliasing samples (1 or 4).
    pub msaa_samples: u32,
    /// Shadow-map resolution, texels per side.
    pub shadow_map_size: u32,
    /// Half-width of the square the shadow map covers around the camera, metres.
    pub shadow_radius_m: f32,
    /// The shadow map is centred on the camera's position snapped to a grid of this step
    /// (metres) and redrawn only when that grid point changes: the sun and the world are
    /// static, so the map depends on the grid point alone and frames on the pose alone.
    pub shadow_recentre_m: f32,
    /// Near clipping plane, metres.
    pub near_m: f32,
    /// Far clipping plane, metres.
    pub far_m: f32,
    /// Terrain chunk side, metres.
    pub chunk_m: f64,
    /// Terrain grid spacing of each level of detail, finest first, metres.
    pub lod_cells_m: [f64; 4],
    /// Camera distances where the terrain switches to its next coarser level, metres.
    pub lod_distances_m: [f64; 3],
    /// Trees farther than this are not drawn, metres.
    pub tree_draw_distance_m: f64,
    /// Trees farther than this are drawn with coarser meshes, metres.
    pub tree_detail_distance_m: f64,
    /// Trees are culled against the view in squares of this side, metres (a divisor of
    /// `chunk_m` keeps the squares inside chunks).
    pub tree_group_m: f64,
}

impl Default for RenderConfig {
    fn default() -> Self {
        Self {
            hfov_deg: params::CAMERA_HFOV_DEG,
            msaa_samples: 1,
            shadow_map_size: 1024,
            shadow_radius_m: 64.0,
            shadow_recentre_m: 8.0,
            near_m: 0.1,
            far_m: 1600.0,
            chunk_m: 64.0,
            lod_cells_m: [2.0, 4.0, 8.0, 16.0],
            lod_distances_m: [40.0, 100.0, 240.0],
            tree_draw_distance_m: 220.0,
            tree_detail_distance_m: 40.0,
            tree_group_m: 16.0,
        }
    }
}

/// Frames a [`Renderer::render_sequence`] keeps in flight: one being read back while the
/// next renders.
pub const PIPELINE_DEPTH: usize = 2;

/// A submitted frame waiting to be read back.
struct InFlight {
    readback: usize,
    submission: wgpu::SubmissionIndex,
    mapped: mpsc::Receiver<std::result::Result<(), wgpu::BufferAsyncError>>,
}

/// The largest image side the renderer accepts, pixels.
pub const MAX_IMAGE_SIDE: u32 = 4096;
/// The smallest image side, pixels.
pub const MIN_IMAGE_SIDE: u32 = 8;
/// The most elongated image accepted (longer side over shorter side).
pub const MAX_ASPECT: f64 = 8.0;

/// Checks a camera size: not zero, not huge, not absurdly elongated.
pub fn validate_size(width: u32, height: u32) -> Result<()> {
    let bad = |reason: String| SimError::InvalidCamera {
        width,
        height,
        reason,
    };
    if width < MIN_IMAGE_SIDE || height < MIN_IMAGE_SIDE {
        return Err(bad(format!(
            "each side must be at least {MIN_IMAGE_SIDE} pixels"
        )));
    }
    if width > MAX_IMAGE_SIDE || height > MAX_IMAGE_SIDE {
        return Err(bad(format!(
            "each side must be at most {MAX_IMAGE_SIDE} pixels"
        )));
    }
    let aspect = width.max(height) as f64 / width.min(height) as f64;
    if aspect > MAX_ASPECT {
        return Err(bad(format!(
            "aspect ratio {aspect:.1} exceeds {MAX_ASPECT} (longer over shorter side)"
        )));
    }
    Ok(())
}

const COLOR_FORMAT: wgpu::TextureFormat = wgpu::TextureFormat::Rgba8UnormSrgb;
const DEPTH_FORMAT: wgpu::TextureFormat = wgpu::TextureFormat::Depth32Float;
const GLOBALS_BYTES: u64 = 3 * 64 + 8 * 16;
/// The sky grid's cells across and down the screen (shader.wgsl `SKY_GRID_*`).
const SKY_GRID_COLS: u32 = 16;
const SKY_GRID_ROWS: u32 = 9;
/// The sky panorama's texels per image pixel across (it spans a full turn, the image the
/// field of view), and the elevation it covers beyond the top of the view, radians.
const SKY_PANO_TEXELS_PER_PIXEL: u32 = 4;
const SKY_PANO_MARGIN_RAD: f64 = 0.05;
/// The panorama's format: linear, bright enough that 8 bits do not band, and sampled by the
/// CPU drivers' fast path.
const SKY_PANO_FORMAT: wgpu::TextureFormat = wgpu::TextureFormat::Rgba8Unorm;

/// Draw calls and triangles of one render pass.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct PassStats {
    /// Draw calls issued.
    pub draw_calls: u32,
    /// Triangles submitted (instances included), before clipping and culling.
    pub triangles: u64,
}

/// What one frame drew, per pass.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct FrameStats {
    /// The depth-only shadow pass.
    pub shadow: PassStats,
    /// The lit main pass (sky included).
    pub main: PassStats,
}

struct Chunk {
    center: [f64; 3],
    radius: f64,
    /// Per level: the mesh, or `None` where it is never needed (far from the route).
    lods: Vec<Option<MeshRange>>,
    /// The chunk's trees in groups of [`RenderConfig::tree_group_m`] squares, each culled
    /// against the view on its own.
    trees: Vec<TreeGroup>,
}

/// Trees of one square of a chunk: a bounding sphere and two instance ranges.
#[derive(Debug, Clone)]
struct TreeGroup {
    center: [f64; 3],
    radius: f64,
    conifers: std::ops::Range<u32>,
    broadleaves: std::ops::Range<u32>,
}

/// A headless renderer of one world at one image size.
pub struct Renderer {
    device: wgpu::Device,
    queue: wgpu::Queue,
    adapter_name: String,
    width: u32,
    height: u32,
    config: RenderConfig,
    kind: WorldKind,
    globals: wgpu::Buffer,
    bind_group: wgpu::BindGroup,
    shadow_bind_group: wgpu::BindGroup,
    /// The lit pipeline of each material id (`None` where the world has no such surface).
    main_pipelines: Vec<Option<wgpu::RenderPipeline>>,
    sky_pipeline: wgpu::RenderPipeline,
    shadow_pipeline: wgpu::RenderPipeline,
    static_vb: wgpu::Buffer,
    static_ib: wgpu::Buffer,
    object_vb: wgpu::Buffer,
    object_ib: wgpu::Buffer,
    instances: wgpu::Buffer,
    color_msaa: Option<wgpu::TextureView>,
    color: wgpu::Texture,
    color_view: wgpu::TextureView,
    depth_view: wgpu::TextureView,
    shadow_view: wgpu::TextureView,
    /// Staging buffers, one per frame in flight ([`PIPELINE_DEPTH`]).
    readbacks: Vec<wgpu::Buffer>,
    /// Frames submitted and not yet read back, oldest first.
    in_flight: VecDeque<InFlight>,
    /// The staging buffer the next frame copies into.
    next_readback: usize,
    padded_row: u32,
    // What to draw.
    floor: Option<MeshRange>,
    ice: Vec<MeshRange>,
    chunks: Vec<Chunk>,
    box_mesh: MeshRange,
    conifer_mesh: MeshRange,
    broadleaf_mesh: MeshRange,
    conifer_far_mesh: MeshRange,
    broadleaf_far_mesh: MeshRange,
    /// Every box instance (the shadow pass draws them in one go).
    boxes: std::ops::Range<u32>,
    /// Box instances by material: (material, instances).
    box_groups: Vec<(u32, std::ops::Range<u32>)>,
    sky: crate::world::Sky,
    texture_seed: f32,
    /// Reused per frame: terrain draws (chunk, level, camera distance in metres), nearest first.
    draws: Vec<(usize, usize, f64)>,
    /// Reused per frame: tree groups in view (chunk, group), nearest chunks first.
    tree_draws: Vec<(usize, usize)>,
    frames: u64,
    stats: FrameStats,
    /// The shadow-map grid point the shadow map was last drawn for.
    shadow_key: Option<[i64; 2]>,
    /// Uniforms and the sky panorama, for the sky pass.
    sky_bind_group: wgpu::BindGroup,
    /// Tangents of the half fields of view (horizontal, vertical).
    tan_half_fov: [f32; 2],
    /// The panorama covers elevations of +-this, radians.
    pano_el: f32,
}

/// Instance slots of the identity instances used by static meshes.
const INST_FLOOR: u32 = 0;
const INST_TERRAIN: u32 = 1;
const INST_ICE: u32 = 2;

/// An instance with no offset, rotation or scale (the material is the pipeline's).
fn identity_instance(out: &mut Vec<f32>) {
    out.extend_from_slice(&[0.0, 0.0, 0.0, 1.0, 1.0, 1.0, 1.0, 0.0]);
    out.extend_from_slice(&[1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0]);
}

impl Renderer {
    /// A renderer of `world` producing `width` x `height` frames, with default settings.
    pub fn new(world: &World, width: u32, height: u32) -> Result<Self> {
        Self::with_config(world, width, height, RenderConfig::default())
    }

    /// A renderer with explicit settings.
    pub fn with_config(
        world: &World,
        width: u32,
        height: u32,
        config: RenderConfig,
    ) -> Result<Self> {
        validate_size(width, height)?;
        if !(config.msaa_samples == 1 || config.msaa_samples == 4) {
            return Err(SimError::Config(format!(
                "msaa_samples must be 1 or 4, got {}",
                config.msaa_samples
            )));
        }
        // Vulkan first (lavapipe on CPU machines); GL (llvmpipe through EGL) only as a
        // fallback, so a working Vulkan never triggers the noisy EGL probe.
        let request = |backends: wgpu::Backends| {
            let mut desc = wgpu::InstanceDescriptor::new_without_display_handle();
            desc.backends = backends;
            let instance = wgpu::Instance::new(desc);
            pollster::block_on(instance.request_adapter(&wgpu::RequestAdapterOptions {
                power_preference: wgpu::PowerPreference::HighPerformance,
                force_fallback_adapter: false,
                compatible_surface: None,
                apply_limit_buckets: false,
            }))
        };
        let adapter = match wgpu::Backends::from_env() {
            Some(b) => request(b),
            None => request(wgpu::Backends::VULKAN).or_else(|_| request(wgpu::Backends::GL)),
        }
        .map_err(|e| SimError::NoAdapter {
            detail: e.to_string(),
        })?;
        let info = adapter.get_info();
        let adapter_name = format!("{} ({:?}, {:?})", info.name, info.backend, info.device_type);
        tracing::info!("renderer adapter: {adapter_name}");
        let limits = adapter.limits();
        if width > limits.max_texture_dimension_2d || height > limits.max_texture_dimension_2d {
            return Err(SimError::InvalidCamera {
                width,
                height,
                reason: format!(
                    "the adapter supports at most {} pixels per side",
                    limits.max_texture_dimension_2d
                ),
            });
        }
        let (device, queue) = pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
            label: Some("skylane-sim"),
            required_features: wgpu::Features::empty(),
            required_limits: wgpu::Limits::downlevel_defaults().using_resolution(limits),
            experimental_features: wgpu::ExperimentalFeatures::disabled(),
            memory_hints: wgpu::MemoryHints::Performance,
            trace: wgpu::Trace::Off,
        }))
        .map_err(|e| SimError::Device {
            adapter: adapter_name.clone(),
            detail: e.to_string(),
        })?;

        // ---- geometry ----
        let mut statics = MeshData::default();
        let mut instances: Vec<f32> = Vec::new();
        identity_instance(&mut instances);
        identity_instance(&mut instances);
        identity_instance(&mut instances);
        let mut floor = None;
        let mut ice = Vec::new();
        let mut chunks = Vec::new();
        match world.spec.kind {
            WorldKind::Blocks => floor = Some(statics.append(&mesh::floor_quad(world))),
            WorldKind::Landscape => {
                for l in &world.lakes {
                    ice.push(statics.append(&mesh::ice_disc(l)));
                }
                chunks = build_chunks(world, &config, &mut statics);
            }
        }
        let mut objects = MeshData::default();
        let box_mesh = objects.append(&mesh::unit_box());
        let conifer_mesh = objects.append(&mesh::conifer());
        let broadleaf_mesh = objects.append(&mesh::broadleaf());
        let conifer_far_mesh = objects.append(&mesh::conifer_far());
        let broadleaf_far_mesh = objects.append(&mesh::broadleaf_far());

        let first_box = (instances.len() / INSTANCE_FLOATS) as u32;
        // Boxes grouped by material (stable, so the order is the world's within a group):
        // each group is one instanced draw with its material's pipeline.
        let mut blocks: Vec<&crate::world::Block> = world.blocks.iter().collect();
        blocks.sort_by_key(|b| b.pattern.material());
        let mut box_groups: Vec<(u32, std::ops::Range<u32>)> = Vec::new();
        for b in blocks {
            let at = (instances.len() / INSTANCE_FLOATS) as u32;
            match box_groups.last_mut() {
                Some((m, r)) if *m == b.pattern.material() => r.end = at + 1,
                _ => box_groups.push((b.pattern.material(), at..at + 1)),
            }
            instances.extend_from_slice(&[
                b.base[0] as f32,
                b.base[1] as f32,
                b.base[2] as f32,
                b.rotation.cos() as f32,
                b.size[0] as f32,
                b.size[1] as f32,
                b.size[2] as f32,
                b.rotation.sin() as f32,
                b.color_a[0],
                b.color_a[1],
                b.color_a[2],
                1.0,
                b.color_b[0],
                b.color_b[1],
                b.color_b[2],
                1.0,
            ]);
        }
        let boxes = first_box..(instances.len() / INSTANCE_FLOATS) as u32;
        // Trees sorted by chunk, group square and kind, so each group draws two contiguous
        // ranges.
        if !chunks.is_empty() {
            let nx = chunks_per_row(world, &config);
            let g = config.tree_group_m.max(1.0);
            let mut order: Vec<(usize, i64, i64, u8, usize)> = world
                .trees
                .iter()
                .enumerate()
                .map(|(i, t)| {
                    let ci = chunk_index(world, &config, nx, t.base[0], t.base[1]);
                    (
                        ci,
                        (t.base[0] / g).floor() as i64,
                        (t.base[1] / g).floor() as i64,
                        (t.kind == TreeKind::Broadleaf) as u8,
                        i,
                    )
                })
                .collect();
            order.sort();
            let mut k = 0;
            while k < order.len() {
                let (ci, gx, gy) = (order[k].0, order[k].1, order[k].2);
                let same = |o: &(usize, i64, i64, u8, usize)| (o.0, o.1, o.2) == (ci, gx, gy);
                let members: Vec<usize> = order[k..]
                    .iter()
                    .take_while(|o| same(o))
                    .map(|o| o.4)
                    .collect();
                // Bounding sphere: each tree as the sphere around its trunk-to-top box.
                let n = members.len() as f64;
                let spheres: Vec<([f64; 3], f64)> = members
                    .iter()
                    .map(|&i| {
                        let t = &world.trees[i];
                        (
                            [t.base[0], t.base[1], t.base[2] + t.height / 2.0],
                            (t.radius * t.radius + t.height * t.height / 4.0).sqrt(),
                        )
                    })
                    .collect();
                let mut center = [0.0; 3];
                for (c, _) in &spheres {
                    for a in 0..3 {
                        center[a] += c[a] / n;
                    }
                }
                let radius = spheres
                    .iter()
                    .map(|(c, r)| {
                        ((c[0] - center[0]).powi(2)
                            + (c[1] - center[1]).powi(2)
                            + (c[2] - center[2]).powi(2))
                        .sqrt()
                            + r
                    })
                    .fold(0.0, f64::max);
                let mut group = TreeGroup {
                    center,
                    radius,
                    conifers: 0..0,
                    broadleaves: 0..0,
                };
                for kind in 0..2u8 {
                    let start = (instances.len() / INSTANCE_FLOATS) as u32;
                    while k < order.len() && same(&order[k]) && order[k].3 == kind {
                        let t = &world.trees[order[k].4];
                        instances.extend_from_slice(&[
                            t.base[0] as f32,
                            t.base[1] as f32,
                            t.base[2] as f32,
                            t.rotation.cos() as f32,
                            t.radius as f32,
                            t.radius as f32,
                            t.height as f32,
                            t.rotation.sin() as f32,
                            t.color[0],
                            t.color[1],
                            t.color[2],
                            1.0,
                            0.0,
                            0.0,
                            0.0,
                            1.0,
                        ]);
                        k += 1;
                    }
                    let end = (instances.len() / INSTANCE_FLOATS) as u32;
                    if kind == 0 {
                        group.conifers = start..end;
                    } else {
                        group.broadleaves = start..end;
                    }
                }
                chunks[ci].trees.push(group);
            }
        }
        let buf = |label: &str, data: &[u8], usage: wgpu::BufferUsages| {
            let b = device.create_buffer(&wgpu::BufferDescriptor {
                label: Some(label),
                size: (data.len() as u64).max(16).next_multiple_of(4),
                usage: usage | wgpu::BufferUsages::COPY_DST,
                mapped_at_creation: false,
            });
            queue.write_buffer(&b, 0, data);
            b
        };
        let static_vb = buf(
            "static-vb",
            bytemuck::cast_slice(&statics.vertices),
            wgpu::BufferUsages::VERTEX,
        );
        let static_ib = buf(
            "static-ib",
            bytemuck::cast_slice(&statics.indices),
            wgpu::BufferUsages::INDEX,
        );
        let object_vb = buf(
            "object-vb",
            bytemuck::cast_slice(&objects.vertices),
            wgpu::BufferUsages::VERTEX,
        );
        let object_ib = buf(
            "object-ib",
            bytemuck::cast_slice(&objects.indices),
            wgpu::BufferUsages::INDEX,
        );
        let instance_buf = buf(
            "instances",
            bytemuck::cast_slice(&instances),
            wgpu::BufferUsages::VERTEX,
        );
        tracing::debug!(
            static_vertices = statics.vertex_count(),
            static_triangles = statics.indices.len() / 3,
            instances = instances.len() / INSTANCE_FLOATS,
            "renderer geometry uploaded"
        );

        // ---- targets ----
        let size3 = wgpu::Extent3d {
            width,
            height,
            depth_or_array_layers: 1,
        };
        let tex = |label: &str, size: wgpu::Extent3d, samples: u32, format, usage| {
            device.create_texture(&wgpu::TextureDescriptor {
                label: Some(label),
                size,
                mip_level_count: 1,
                sample_count: samples,
                dimension: wgpu::TextureDimension::D2,
                format,
                usage,
                view_formats: &[],
            })
        };
        let samples = config.msaa_samples;
        let color = tex(
            "color",
            size3,
            1,
            COLOR_FORMAT,
            wgpu::TextureUsages::RENDER_ATTACHMENT | wgpu::TextureUsages::COPY_SRC,
        );
        let color_view = color.create_view(&Default::default());
        let color_msaa = (samples > 1).then(|| {
            tex(
                "color-msaa",
                size3,
                samples,
                COLOR_FORMAT,
                wgpu::TextureUsages::RENDER_ATTACHMENT,
            )
            .create_view(&Default::default())
        });
        let depth_view = tex(
            "depth",
            size3,
            samples,
            DEPTH_FORMAT,
            wgpu::TextureUsages::RENDER_ATTACHMENT,
        )
        .create_view(&Default::default());
        let ss = config.shadow_map_size;
        let shadow_view = tex(
            "shadow",
            wgpu::Extent3d {
                width: ss,
                height: ss,
                depth_or_array_layers: 1,
            },
            1,
            DEPTH_FORMAT,
            wgpu::TextureUsages::RENDER_ATTACHMENT | wgpu::TextureUsages::TEXTURE_BINDING,
        )
        .create_view(&Default::default());
        let padded_row = (width * 4).next_multiple_of(wgpu::COPY_BYTES_PER_ROW_ALIGNMENT);
        let readbacks = (0..PIPELINE_DEPTH)
            .map(|_| {
                device.create_buffer(&wgpu::BufferDescriptor {
                    label: Some("readback"),
                    size: padded_row as u64 * height as u64,
                    usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
                    mapped_at_creation: false,
                })
            })
            .collect();

        // ---- pipelines ----
        let globals = device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("globals"),
            size: GLOBALS_BYTES,
            usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        let sampler = device.create_sampler(&wgpu::SamplerDescriptor {
            label: Some("shadow"),
            mag_filter: wgpu::FilterMode::Linear,
            min_filter: wgpu::FilterMode::Linear,
            compare: Some(wgpu::CompareFunction::LessEqual),
            ..Default::default()
        });
        let vis = wgpu::ShaderStages::VERTEX | wgpu::ShaderStages::FRAGMENT;
        let uniform_entry = wgpu::BindGroupLayoutEntry {
            binding: 0,
            visibility: vis,
            ty: wgpu::BindingType::Buffer {
                ty: wgpu::BufferBindingType::Uniform,
                has_dynamic_offset: false,
                min_binding_size: None,
            },
            count: None,
        };
        let layout = device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
            label: Some("main"),
            entries: &[
                uniform_entry,
                wgpu::BindGroupLayoutEntry {
                    binding: 1,
                    visibility: wgpu::ShaderStages::FRAGMENT,
                    ty: wgpu::BindingType::Texture {
                        sample_type: wgpu::TextureSampleType::Depth,
                        view_dimension: wgpu::TextureViewDimension::D2,
                        multisampled: false,
                    },
                    count: None,
                },
                wgpu::BindGroupLayoutEntry {
                    binding: 2,
                    visibility: wgpu::ShaderStages::FRAGMENT,
                    ty: wgpu::BindingType::Sampler(wgpu::SamplerBindingType::Comparison),
                    count: None,
                },
            ],
        });
        let shadow_layout = device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
            label: Some("shadow"),
            entries: &[uniform_entry],
        });
        let bind_group = device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some("main"),
            layout: &layout,
            entries: &[
                wgpu::BindGroupEntry {
                    binding: 0,
                    resource: globals.as_entire_binding(),
                },
                wgpu::BindGroupEntry {
                    binding: 1,
                    resource: wgpu::BindingResource::TextureView(&shadow_view),
                },
                wgpu::BindGroupEntry {
                    binding: 2,
                    resource: wgpu::BindingResource::Sampler(&sampler),
                },
            ],
        });
        let shadow_bind_group = device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some("shadow"),
            layout: &shadow_layout,
            entries: &[wgpu::BindGroupEntry {
                binding: 0,
                resource: globals.as_entire_binding(),
            }],
        });
        // The sky panorama (see shader.wgsl): a full turn across, +-pano_el down.
        let tan_hx = (config.hfov_deg.to_radians() * 0.5).tan();
        let tan_hy = tan_hx * height as f64 / width as f64;
        let pano_el = tan_hy.atan() + SKY_PANO_MARGIN_RAD;
        let max_side = device.limits().max_texture_dimension_2d;
        let pano_w = (width * SKY_PANO_TEXELS_PER_PIXEL).min(max_side);
        let pano_h = ((height as f64 * pano_el / tan_hy.atan()).ceil() as u32).min(max_side);
        let pano = tex(
            "sky-panorama",
            wgpu::Extent3d {
                width: pano_w,
                height: pano_h,
                depth_or_array_layers: 1,
            },
            1,
            SKY_PANO_FORMAT,
            wgpu::TextureUsages::RENDER_ATTACHMENT | wgpu::TextureUsages::TEXTURE_BINDING,
        );
        let pano_view = pano.create_view(&Default::default());
        let pano_sampler = device.create_sampler(&wgpu::SamplerDescriptor {
            label: Some("sky-panorama"),
            address_mode_u: wgpu::AddressMode::Repeat,
            address_mode_v: wgpu::AddressMode::ClampToEdge,
            mag_filter: wgpu::FilterMode::Linear,
            min_filter: wgpu::FilterMode::Linear,
            ..Default::default()
        });
        let sky_layout = device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
            label: Some("sky"),
            entries: &[
                uniform_entry,
                wgpu::BindGroupLayoutEntry {
                    binding: 3,
                    visibility: wgpu::ShaderStages::FRAGMENT,
                    ty: wgpu::BindingType::Texture {
                        sample_type: wgpu::TextureSampleType::Float { filterable: true },
                        view_dimension: wgpu::TextureViewDimension::D2,
                        multisampled: false,
                    },
                    count: None,
                },
                wgpu::BindGroupLayoutEntry {
                    binding: 4,
                    visibility: wgpu::ShaderStages::FRAGMENT,
                    ty: wgpu::BindingType::Sampler(wgpu::SamplerBindingType::Filtering),
                    count: None,
                },
            ],
        });
        let sky_bind_group = device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some("sky"),
            layout: &sky_layout,
            entries: &[
                wgpu::BindGroupEntry {
                    binding: 0,
                    resource: globals.as_entire_binding(),
                },
                wgpu::BindGroupEntry {
                    binding: 3,
                    resource: wgpu::BindingResource::TextureView(&pano_view),
                },
                wgpu::BindGroupEntry {
                    binding: 4,
                    resource: wgpu::BindingResource::Sampler(&pano_sampler),
                },
            ],
        });
        let sky_pl = device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
            label: Some("sky"),
            bind_group_layouts: &[Some(&sky_layout)],
            immediate_size: 0,
        });
        let shader = device.create_shader_module(wgpu::ShaderModuleDescriptor {
            label: Some("skylane-sim"),
            source: wgpu::ShaderSource::Wgsl(include_str!("shader.wgsl").into()),
        });
        let pl = device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
            label: Some("main"),
            bind_group_layouts: &[Some(&layout)],
            immediate_size: 0,
        });
        let shadow_pl = device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
            label: Some("shadow"),
            bind_group_layouts: &[Some(&shadow_layout)],
            immediate_size: 0,
        });
        let vertex_attrs = wgpu::vertex_attr_array![0 => Float32x3, 1 => Float32x3, 2 => Float32x4];
        let instance_attrs = wgpu::vertex_attr_array![3 => Float32x4, 4 => Float32x4, 5 => Float32x4, 6 => Float32x4];
        let vbufs = [
            Some(wgpu::VertexBufferLayout {
                array_stride: (VERTEX_FLOATS * 4) as u64,
                step_mode: wgpu::VertexStepMode::Vertex,
                attributes: &vertex_attrs,
            }),
            Some(wgpu::VertexBufferLayout {
                array_stride: (INSTANCE_FLOATS * 4) as u64,
                step_mode: wgpu::VertexStepMode::Instance,
                attributes: &instance_attrs,
            }),
        ];
        let depth_state = |write: bool, cmp: wgpu::CompareFunction, bias: wgpu::DepthBiasState| {
            Some(wgpu::DepthStencilState {
                format: DEPTH_FORMAT,
                depth_write_enabled: Some(write),
                depth_compare: Some(cmp),
                stencil: Default::default(),
                bias,
            })
        };
        let ms = wgpu::MultisampleState {
            count: samples,
            mask: !0,
            alpha_to_coverage_enabled: false,
        };
        let target = [Some(wgpu::ColorTargetState {
            format: COLOR_FORMAT,
            blend: None,
            write_mask: wgpu::ColorWrites::ALL,
        })];
        // One lit pipeline per material present, with the material folded into the shader.
        let mut used = vec![false; material::COUNT as usize];
        used[material::PLAIN as usize] = true;
        match world.spec.kind {
            WorldKind::Blocks => used[material::FLOOR as usize] = true,
            WorldKind::Landscape => {
                used[material::TERRAIN as usize] = true;
                used[material::ICE as usize] = !ice.is_empty();
            }
        }
        for (m, _) in &box_groups {
            used[*m as usize] = true;
        }
        let main_pipelines: Vec<Option<wgpu::RenderPipeline>> = used
            .iter()
            .enumerate()
            .map(|(m, &u)| {
                u.then(|| {
                    let constants = [("MATERIAL", m as f64)];
                    device.create_render_pipeline(&wgpu::RenderPipelineDescriptor {
                        label: Some("main"),
                        layout: Some(&pl),
                        vertex: wgpu::VertexState {
                            module: &shader,
                            entry_point: Some("vs_main"),
                            compilation_options: Default::default(),
                            buffers: &vbufs,
                        },
                        primitive: wgpu::PrimitiveState {
                            // Objects are closed meshes: their back faces are never seen.
                            // Ground and ice stay two-sided (skirts, seen from any side).
                            cull_mode: is_object_material(m as u32).then_some(wgpu::Face::Back),
                            ..Default::default()
                        },
                        depth_stencil: depth_state(
                            true,
                            wgpu::CompareFunction::Less,
                            Default::default(),
                        ),
                        multisample: ms,
                        fragment: Some(wgpu::FragmentState {
                            module: &shader,
                            entry_point: Some("fs_main"),
                            compilation_options: wgpu::PipelineCompilationOptions {
                                constants: &constants,
                                ..Default::default()
                            },
                            targets: &target,
                        }),
                        multiview_mask: None,
                        cache: None,
                    })
                })
            })
            .collect();
        let pano_pipeline = device.create_render_pipeline(&wgpu::RenderPipelineDescriptor {
            label: Some("sky-panorama"),
            layout: Some(&shadow_pl),
            vertex: wgpu::VertexState {
                module: &shader,
                entry_point: Some("vs_fullscreen"),
                compilation_options: Default::default(),
                buffers: &[],
            },
            primitive: wgpu::PrimitiveState::default(),
            depth_stencil: None,
            multisample: wgpu::MultisampleState::default(),
            fragment: Some(wgpu::FragmentState {
                module: &shader,
                entry_point: Some("fs_pano"),
                compilation_options: Default::default(),
                targets: &[Some(wgpu::ColorTargetState {
                    format: SKY_PANO_FORMAT,
                    blend: None,
                    write_mask: wgpu::ColorWrites::ALL,
                })],
            }),
            multiview_mask: None,
            cache: None,
        });
        let sky_pipeline = device.create_render_pipeline(&wgpu::RenderPipelineDescriptor {
            label: Some("sky"),
            layout: Some(&sky_pl),
            vertex: wgpu::VertexState {
                module: &shader,
                entry_point: Some("vs_sky"),
                compilation_options: Default::default(),
                buffers: &[],
            },
            primitive: wgpu::PrimitiveState::default(),
            depth_stencil: depth_state(false, wgpu::CompareFunction::LessEqual, Default::default()),
            multisample: ms,
            fragment: Some(wgpu::FragmentState {
                module: &shader,
                entry_point: Some("fs_sky"),
                compilation_options: Default::default(),
                targets: &target,
            }),
            multiview_mask: None,
            cache: None,
        });
        let shadow_pipeline = device.create_render_pipeline(&wgpu::RenderPipelineDescriptor {
            label: Some("shadow"),
            layout: Some(&shadow_pl),
            vertex: wgpu::VertexState {
                module: &shader,
                entry_point: Some("vs_shadow"),
                compilation_options: Default::default(),
                buffers: &vbufs,
            },
            primitive: wgpu::PrimitiveState::default(),
            depth_stencil: depth_state(
                true,
                wgpu::CompareFunction::Less,
                wgpu::DepthBiasState {
                    constant: 2,
                    slope_scale: 2.0,
                    clamp: 0.0,
                },
            ),
            multisample: wgpu::MultisampleState::default(),
            fragment: None,
            multiview_mask: None,
            cache: None,
        });

        let renderer = Self {
            device,
            queue,
            adapter_name,
            width,
            height,
            kind: world.spec.kind,
            globals,
            bind_group,
            shadow_bind_group,
            main_pipelines,
            sky_pipeline,
            shadow_pipeline,
            static_vb,
            static_ib,
            object_vb,
            object_ib,
            instances: instance_buf,
            color_msaa,
            color,
            color_view,
            depth_view,
            shadow_view,
            readbacks,
            in_flight: VecDeque::with_capacity(PIPELINE_DEPTH),
            next_readback: 0,
            padded_row,
            floor,
            ice,
            chunks,
            box_mesh,
            conifer_mesh,
            broadleaf_mesh,
            conifer_far_mesh,
            broadleaf_far_mesh,
            boxes,
            box_groups,
            sky: world.sky.clone(),
            texture_seed: (world.texture_seed % 4096) as f32,
            draws: Vec::new(),
            tree_draws: Vec::new(),
            frames: 0,
            stats: FrameStats::default(),
            shadow_key: None,
            sky_bind_group,
            tan_half_fov: [tan_hx as f32, tan_hy as f32],
            pano_el: pano_el as f32,
            config,
        };
        renderer.draw_panorama(&pano_pipeline, &pano_view);
        Ok(renderer)
    }

    /// Draws the sky panorama once (the sky does not change).
    fn draw_panorama(&self, pipeline: &wgpu::RenderPipeline, view: &wgpu::TextureView) {
        let cam = CameraMatrices::new(&Pose::new(0.0, 0.0, 0.0, 0.0), 8, 8, &self.config);
        self.write_globals(&cam, &Matrix4::identity(), 0.0);
        let mut enc = self
            .device
            .create_command_encoder(&wgpu::CommandEncoderDescriptor {
                label: Some("sky-panorama"),
            });
        {
            let mut pass = enc.begin_render_pass(&wgpu::RenderPassDescriptor {
                label: Some("sky-panorama"),
                color_attachments: &[Some(wgpu::RenderPassColorAttachment {
                    view,
                    depth_slice: None,
                    resolve_target: None,
                    ops: wgpu::Operations {
                        load: wgpu::LoadOp::Clear(wgpu::Color::BLACK),
                        store: wgpu::StoreOp::Store,
                    },
                })],
                depth_stencil_attachment: None,
                timestamp_writes: None,
                occlusion_query_set: None,
                multiview_mask: None,
            });
            pass.set_pipeline(pipeline);
            pass.set_bind_group(0, &self.shadow_bind_group, &[]);
            pass.draw(0..3, 0..1);
        }
        self.queue.submit(Some(enc.finish()));
    }

    /// Image width, pixels.
    pub fn width(&self) -> u32 {
        self.width
    }

    /// Image height, pixels.
    pub fn height(&self) -> u32 {
        self.height
    }

    /// The graphics adapter in use (name, backend, device type).
    pub fn adapter_name(&self) -> &str {
        &self.adapter_name
    }

    /// The renderer's settings.
    pub fn config(&self) -> &RenderConfig {
        &self.config
    }

    /// Frames rendered so far.
    pub fn frames(&self) -> u64 {
        self.frames
    }

    /// What the last frame drew.
    pub fn last_stats(&self) -> FrameStats {
        self.stats
    }

    /// Renders the view from `pose` (camera at the pose's height, looking along its heading,
    /// horizontal) as an RGB image.
    pub fn render(&mut self, pose: &Pose) -> Result<RgbImage> {
        let mut img = RgbImage::new(self.width, self.height);
        self.render_into(pose, &mut img)?;
        Ok(img)
    }

    /// Renders into an existing RGB buffer of this renderer's size (`width * height * 3`
    /// bytes, row-major), e.g. a shared-memory sample.
    pub fn render_into(&mut self, pose: &Pose, out: &mut [u8]) -> Result<()> {
        self.check_out(out)?;
        // Frames of an interrupted sequence are dropped: this frame is the pose's.
        self.drain()?;
        self.submit(pose)?;
        self.receive_into(out)
    }

    /// Renders the frames of `poses` in order, handing each to `sink` with its index as
    /// soon as it is read back. Up to [`PIPELINE_DEPTH`] frames are in flight, so the
    /// driver renders the next frame while `sink` works on this one (on CPU drivers the
    /// two overlap on different cores). Each frame is the same as [`Renderer::render`]
    /// gives for its pose.
    pub fn render_sequence<F>(&mut self, poses: &[Pose], mut sink: F) -> Result<()>
    where
        F: FnMut(usize, RgbImage) -> Result<()>,
    {
        self.drain()?;
        let mut next = 0;
        for i in 0..poses.len() {
            while next < poses.len() && next < i + PIPELINE_DEPTH {
                if let Err(e) = self.submit(&poses[next]) {
                    let _ = self.drain();
                    return Err(e);
                }
                next += 1;
            }
            let mut img = RgbImage::new(self.width, self.height);
            let r = self.receive_into(&mut img).and_then(|()| sink(i, img));
            if r.is_err() {
                let _ = self.drain();
                return r;
            }
        }
        Ok(())
    }

    fn check_out(&self, out: &[u8]) -> Result<()> {
        let need = self.width as usize * self.height as usize * 3;
        if out.len() != need {
            return Err(SimError::Render(format!(
                "output buffer holds {} bytes, a {}x{} RGB frame needs {need}",
                out.len(),
                self.width,
                self.height
            )));
        }
        Ok(())
    }

    /// Waits for every frame in flight and discards it.
    fn drain(&mut self) -> Result<()> {
        let mut first_err = Ok(());
        while let Some(f) = self.in_flight.pop_front() {
            let r = self.wait_mapped(&f);
            self.readbacks[f.readback].unmap();
            if first_err.is_ok() {
                first_err = r;
            }
        }
        first_err
    }

    /// Encodes and submits the frame of `pose`, copying it into the next staging buffer.
    fn submit(&mut self, pose: &Pose) -> Result<()> {
        if !pose.is_finite() {
            return Err(SimError::NonFinitePose(*pose));
        }
        if self.in_flight.len() >= PIPELINE_DEPTH {
            return Err(SimError::Render(format!(
                "more than {PIPELINE_DEPTH} frames in flight"
            )));
        }
        let cam = CameraMatrices::new(pose, self.width, self.height, &self.config);
        let step = self.config.shadow_recentre_m.max(1e-3) as f64;
        let shadow_key = [
            (pose.x / step).round() as i64,
            (pose.y / step).round() as i64,
        ];
        let shadow_centre = [shadow_key[0] as f64 * step, shadow_key[1] as f64 * step];
        let (light, texel) = self.light_matrix(shadow_centre);
        let redraw_shadow = self.shadow_key != Some(shadow_key);
        self.write_globals(&cam, &light, texel);
        self.select_terrain(&cam);

        let mut enc = self
            .device
            .create_command_encoder(&wgpu::CommandEncoderDescriptor {
                label: Some("frame"),
            });
        let cam_xy = [pose.x, pose.y];
        let mut stats = FrameStats::default();
        if redraw_shadow {
            let mut pass = enc.begin_render_pass(&wgpu::RenderPassDescriptor {
                label: Some("shadow"),
                color_attachments: &[],
                depth_stencil_attachment: Some(wgpu::RenderPassDepthStencilAttachment {
                    view: &self.shadow_view,
                    depth_ops: Some(wgpu::Operations {
                        load: wgpu::LoadOp::Clear(1.0),
                        store: wgpu::StoreOp::Store,
                    }),
                    stencil_ops: None,
                }),
                timestamp_writes: None,
                occlusion_query_set: None,
                multiview_mask: None,
            });
            pass.set_pipeline(&self.shadow_pipeline);
            pass.set_bind_group(0, &self.shadow_bind_group, &[]);
            pass.set_vertex_buffer(0, self.object_vb.slice(..));
            pass.set_vertex_buffer(1, self.instances.slice(..));
            pass.set_index_buffer(self.object_ib.slice(..), wgpu::IndexFormat::Uint32);
            draw_range(
                &mut pass,
                &mut stats.shadow,
                self.box_mesh,
                self.boxes.clone(),
            );
            let reach = self.config.shadow_radius_m as f64 * 1.5;
            for c in &self.chunks {
                let d = ((c.center[0] - shadow_centre[0]).powi(2)
                    + (c.center[1] - shadow_centre[1]).powi(2))
                .sqrt();
                if d - c.radius < reach {
                    for t in &c.trees {
                        draw_range(
                            &mut pass,
                            &mut stats.shadow,
                            self.conifer_mesh,
                            t.conifers.clone(),
                        );
                        draw_range(
                            &mut pass,
                            &mut stats.shadow,
                            self.broadleaf_mesh,
                            t.broadleaves.clone(),
                        );
                    }
                }
            }
        }
        {
            let (view, resolve) = match &self.color_msaa {
                Some(m) => (m, Some(&self.color_view)),
                None => (&self.color_view, None),
            };
            let mut pass = enc.begin_render_pass(&wgpu::RenderPassDescriptor {
                label: Some("main"),
                color_attachments: &[Some(wgpu::RenderPassColorAttachment {
                    view,
                    depth_slice: None,
                    resolve_target: resolve,
                    ops: wgpu::Operations {
                        load: wgpu::LoadOp::Clear(wgpu::Color::BLACK),
                        store: wgpu::StoreOp::Store,
                    },
                })],
                depth_stencil_attachment: Some(wgpu::RenderPassDepthStencilAttachment {
                    view: &self.depth_view,
                    depth_ops: Some(wgpu::Operations {
                        load: wgpu::LoadOp::Clear(1.0),
                        store: wgpu::StoreOp::Discard,
                    }),
                    stencil_ops: None,
                }),
                timestamp_writes: None,
                occlusion_query_set: None,
                multiview_mask: None,
            });
            pass.set_bind_group(0, &self.bind_group, &[]);
            self.draw_scene(&mut pass, &mut stats.main, cam_xy);
            pass.set_pipeline(&self.sky_pipeline);
            pass.set_bind_group(0, &self.sky_bind_group, &[]);
            pass.draw(0..SKY_GRID_COLS * SKY_GRID_ROWS * 6, 0..1);
            stats.main.draw_calls += 1;
            stats.main.triangles += (SKY_GRID_COLS * SKY_GRID_ROWS * 2) as u64;
        }
        enc.copy_texture_to_buffer(
            wgpu::TexelCopyTextureInfo {
                texture: &self.color,
                mip_level: 0,
                origin: wgpu::Origin3d::ZERO,
                aspect: wgpu::TextureAspect::All,
            },
            wgpu::TexelCopyBufferInfo {
                buffer: &self.readbacks[self.next_readback],
                layout: wgpu::TexelCopyBufferLayout {
                    offset: 0,
                    bytes_per_row: Some(self.padded_row),
                    rows_per_image: Some(self.height),
                },
            },
            wgpu::Extent3d {
                width: self.width,
                height: self.height,
                depth_or_array_layers: 1,
            },
        );
        let submission = self.queue.submit(Some(enc.finish()));
        self.shadow_key = Some(shadow_key);
        let readback = self.next_readback;
        self.next_readback = (readback + 1) % PIPELINE_DEPTH;
        let (tx, rx) = mpsc::channel();
        self.readbacks[readback]
            .slice(..)
            .map_async(wgpu::MapMode::Read, move |r| {
                let _ = tx.send(r);
            });
        self.in_flight.push_back(InFlight {
            readback,
            submission,
            mapped: rx,
        });
        self.frames += 1;
        self.stats = stats;
        Ok(())
    }

    /// Waits until frame `f` is rendered and its staging buffer mapped.
    fn wait_mapped(&self, f: &InFlight) -> Result<()> {
        self.device
            .poll(wgpu::PollType::Wait {
                submission_index: Some(f.submission.clone()),
                timeout: None,
            })
            .map_err(|e| SimError::Render(format!("waiting for the frame: {e}")))?;
        match f.mapped.recv() {
            Ok(Ok(())) => Ok(()),
            Ok(Err(e)) => Err(SimError::Render(format!("mapping the frame: {e}"))),
            Err(_) => Err(SimError::Render("the frame was never mapped".into())),
        }
    }

    /// Reads the oldest frame in flight back into `out` as RGB.
    fn receive_into(&mut self, out: &mut [u8]) -> Result<()> {
        self.check_out(out)?;
        let f = self
            .in_flight
            .pop_front()
            .ok_or_else(|| SimError::Render("no frame in flight".into()))?;
        let r = self.wait_mapped(&f).and_then(|()| {
            let buf = &self.readbacks[f.readback];
            let data = buf
                .slice(..)
                .get_mapped_range()
                .map_err(|e| SimError::Render(format!("reading the frame: {e}")))?;
            rgba_rows_to_rgb(&data, self.padded_row as usize, self.width as usize, out);
            Ok(())
        });
        self.readbacks[f.readback].unmap();
        r
    }

    /// Draws the world's geometry (not the sky), near occluders first.
    fn draw_scene(&self, pass: &mut wgpu::RenderPass<'_>, stats: &mut PassStats, cam_xy: [f64; 2]) {
        pass.set_vertex_buffer(1, self.instances.slice(..));
        // Near occluders first so the depth test rejects hidden fragments early:
        // instanced objects, then ice, ground, and the sky last (only where empty).
        pass.set_vertex_buffer(0, self.object_vb.slice(..));
        pass.set_index_buffer(self.object_ib.slice(..), wgpu::IndexFormat::Uint32);
        for (m, r) in &self.box_groups {
            if self.set_material(pass, *m) {
                draw_range(pass, stats, self.box_mesh, r.clone());
            }
        }
        self.set_material(pass, material::PLAIN);
        let tree_far = self.config.tree_draw_distance_m;
        for &(ci, gi) in &self.tree_draws {
            let c = &self.chunks[ci];
            // Level of detail by the chunk's distance (as before groups existed), so the
            // same tree is drawn with the same mesh whatever its group.
            let d = ((c.center[0] - cam_xy[0]).powi(2) + (c.center[1] - cam_xy[1]).powi(2)).sqrt();
            if d - c.radius < tree_far {
                let (conifer, broadleaf) = if d - c.radius < self.config.tree_detail_distance_m {
                    (self.conifer_mesh, self.broadleaf_mesh)
                } else {
                    (self.conifer_far_mesh, self.broadleaf_far_mesh)
                };
                let t = &c.trees[gi];
                draw_range(pass, stats, conifer, t.conifers.clone());
                draw_range(pass, stats, broadleaf, t.broadleaves.clone());
            }
        }
        pass.set_vertex_buffer(0, self.static_vb.slice(..));
        pass.set_index_buffer(self.static_ib.slice(..), wgpu::IndexFormat::Uint32);
        if !self.ice.is_empty() && self.set_material(pass, material::ICE) {
            for &r in &self.ice {
                draw_range(pass, stats, r, INST_ICE..INST_ICE + 1);
            }
        }
        if let Some(f) = self.floor {
            if self.set_material(pass, material::FLOOR) {
                draw_range(pass, stats, f, INST_FLOOR..INST_FLOOR + 1);
            }
        }
        self.set_material(pass, material::TERRAIN);
        for &(ci, lod, _) in &self.draws {
            if let Some(r) = self.chunks[ci].lods[lod] {
                draw_range(pass, stats, r, INST_TERRAIN..INST_TERRAIN + 1);
            }
        }
    }

    /// Binds the pipeline of material `m`; false where the world has none.
    fn set_material(&self, pass: &mut wgpu::RenderPass<'_>, m: u32) -> bool {
        match self.main_pipelines.get(m as usize) {
            Some(Some(p)) => {
                pass.set_pipeline(p);
                true
            }
            _ => false,
        }
    }

    /// The sun's view-projection of the shadow square centred on `centre` (metres), and
    /// the size of a shadow texel in texture coordinates.
    fn light_matrix(&self, centre: [f64; 2]) -> (Matrix4<f32>, f32) {
        let sun = Vector3::new(
            self.sky.sun_dir[0] as f32,
            self.sky.sun_dir[1] as f32,
            self.sky.sun_dir[2] as f32,
        );
        let r = self.config.shadow_radius_m;
        let c = Point3::new(centre[0] as f32, centre[1] as f32, 0.0);
        let eye = c + sun * 300.0;
        let up = if sun.z.abs() > 0.99 {
            Vector3::y()
        } else {
            Vector3::z()
        };
        let view = Matrix4::look_at_rh(&eye, &c, &up);
        let (near, far) = (1.0f32, 700.0f32);
        #[rustfmt::skip]
        let proj = Matrix4::new(
            1.0 / r, 0.0, 0.0, 0.0,
            0.0, 1.0 / r, 0.0, 0.0,
            0.0, 0.0, 1.0 / (near - far), near / (near - far),
            0.0, 0.0, 0.0, 1.0,
        );
        (proj * view, 1.0 / self.config.shadow_map_size as f32)
    }

    fn write_globals(&self, cam: &CameraMatrices, light: &Matrix4<f32>, texel: f32) {
        let mut g: Vec<f32> = Vec::with_capacity(GLOBALS_BYTES as usize / 4);
        g.extend_from_slice(cam.view_proj.as_slice());
        g.extend_from_slice(cam.inv_view_proj.as_slice());
        g.extend_from_slice(light.as_slice());
        let s = &self.sky;
        let v3 = |v: [f32; 3], w: f32| [v[0], v[1], v[2], w];
        g.extend_from_slice(&[cam.eye.x, cam.eye.y, cam.eye.z, 1.0]);
        g.extend_from_slice(&[
            s.sun_dir[0] as f32,
            s.sun_dir[1] as f32,
            s.sun_dir[2] as f32,
            s.fog_density,
        ]);
        g.extend_from_slice(&v3(s.sun_color, 1.0));
        g.extend_from_slice(&v3(s.ambient, 1.0));
        g.extend_from_slice(&v3(s.zenith, 1.0));
        g.extend_from_slice(&v3(s.horizon, 1.0));
        let kind = match self.kind {
            WorldKind::Blocks => 0.0,
            WorldKind::Landscape => 1.0,
        };
        g.extend_from_slice(&[self.texture_seed, texel, kind, 0.0]);
        g.extend_from_slice(&[
            cam.yaw,
            self.tan_half_fov[0],
            self.tan_half_fov[1],
            self.pano_el,
        ]);
        self.queue
            .write_buffer(&self.globals, 0, bytemuck::cast_slice(&g));
    }

    fn select_terrain(&mut self, cam: &CameraMatrices) {
        self.draws.clear();
        let l = self.config.lod_distances_m;
        for (i, c) in self.chunks.iter().enumerate() {
            if !cam.sphere_visible(c.center, c.radius) {
                continue;
            }
            let d = ((c.center[0] - cam.eye.x as f64).powi(2)
                + (c.center[1] - cam.eye.y as f64).powi(2))
            .sqrt()
                - c.radius * 0.5;
            let want = if d < l[0] {
                0
            } else if d < l[1] {
                1
            } else if d < l[2] {
                2
            } else {
                3
            };
            // The finest level at or above `want` that exists (levels near the route only).
            let lod = (want..c.lods.len())
                .find(|&k| c.lods[k].is_some())
                .or_else(|| (0..want).rev().find(|&k| c.lods[k].is_some()));
            if let Some(k) = lod {
                self.draws.push((i, k, d));
            }
        }
        // Front to back: near chunks (and their trees) fill the depth buffer first, so the
        // hills and trees they hide are rejected before shading.
        self.draws.sort_by(|a, b| a.2.total_cmp(&b.2));
        self.tree_draws.clear();
        for &(ci, _, _) in &self.draws {
            for (gi, t) in self.chunks[ci].trees.iter().enumerate() {
                if cam.sphere_visible(t.center, t.radius) {
                    self.tree_draws.push((ci, gi));
                }
            }
        }
    }
}

/// Copies padded RGBA rows into tightly packed RGB.
fn rgba_rows_to_rgb(data: &[u8], padded_row: usize, width: usize, out: &mut [u8]) {
    for (y, row) in out.chunks_exact_mut(width * 3).enumerate() {
        let src = &data[y * padded_row..][..width * 4];
        for (d, s) in row.chunks_exact_mut(3).zip(src.chunks_exact(4)) {
            d.copy_from_slice(&s[..3]);
        }
    }
}

/// Whether a material belongs to instanced objects (boxes, trees): closed meshes whose back
/// faces can be culled.
fn is_object_material(m: u32) -> bool {
    !matches!(m, material::FLOOR | material::TERRAIN | material::ICE)
}

fn draw_range(
    pass: &mut wgpu::RenderPass<'_>,
    stats: &mut PassStats,
    m: MeshRange,
    inst: std::ops::Range<u32>,
) {
    if inst.is_empty() || m.index_count == 0 {
        return;
    }
    stats.draw_calls += 1;
    stats.triangles += (m.index_count / 3) as u64 * inst.len() as u64;
    pass.draw_indexed(
        m.first_index..m.first_index + m.index_count,
        m.base_vertex,
        inst,
    );
}

fn chunks_per_row(world: &World, cfg: &RenderConfig) -> usize {
    ((world.max.x - world.min.x) / cfg.chunk_m).ceil() as usize
}

fn chunk_index(world: &World, cfg: &RenderConfig, nx: usize, x: f64, y: f64) -> usize {
    let ny = ((world.max.y - world.min.y) / cfg.chunk_m).ceil() as usize;
    let i = (((x - world.min.x) / cfg.chunk_m).floor().max(0.0) as usize).min(nx - 1);
    let j = (((y - world.min.y) / cfg.chunk_m).floor().max(0.0) as usize).min(ny - 1);
    j * nx + i
}

/// Terrain chunks at four levels ([`RenderConfig::lod_cells_m`]); fine levels only near the route,
/// where a camera can be close.
fn build_chunks(world: &World, cfg: &RenderConfig, statics: &mut MeshData) -> Vec<Chunk> {
    let nx = chunks_per_row(world, cfg);
    let ny = ((world.max.y - world.min.y) / cfg.chunk_m).ceil() as usize;
    let s = cfg.chunk_m;
    let mut chunks = Vec::with_capacity(nx * ny);
    let l = cfg.lod_distances_m;
    for j in 0..ny {
        for i in 0..nx {
            let x0 = world.min.x + i as f64 * s;
            let y0 = world.min.y + j as f64 * s;
            let (cx, cy) = (x0 + s * 0.5, y0 + s * 0.5);
            let dr = world.route_distance(cx, cy);
            // A camera within 30 m of the route needs this level here.
            let margin = 30.0 + s;
            let mut lods = Vec::with_capacity(4);
            let mut zmin = f64::INFINITY;
            let mut zmax = f64::NEG_INFINITY;
            for (k, cell) in cfg.lod_cells_m.into_iter().enumerate() {
                let needed = k == 3 || dr - margin < l[k];
                if needed {
                    let m = mesh::terrain_chunk(world, x0, y0, s, cell);
                    for v in m.vertices.chunks_exact(VERTEX_FLOATS) {
                        zmin = zmin.min(v[2] as f64);
                        zmax = zmax.max(v[2] as f64);
                    }
                    lods.push(Some(statics.append(&m)));
                } else {
                    lods.push(None);
                }
            }
            let cz = 0.5 * (zmin + zmax);
            let hz = 0.5 * (zmax - zmin);
            chunks.push(Chunk {
                center: [cx, cy, cz],
                radius: (2.0 * (s * 0.5) * (s * 0.5) + hz * hz).sqrt(),
                lods,
                trees: Vec::new(),
            });
        }
    }
    chunks
}

/// The camera of a pose: view and projection (wgpu's 0..1 depth), and frustum planes.
struct CameraMatrices {
    eye: Point3<f32>,
    /// Heading, radians clockwise from north.
    yaw: f32,
    view_proj: Matrix4<f32>,
    inv_view_proj: Matrix4<f32>,
    planes: [Vector4<f32>; 6],
}

impl CameraMatrices {
    fn new(pose: &Pose, width: u32, height: u32, cfg: &RenderConfig) -> Self {
        let eye = Point3::new(pose.x as f32, pose.y as f32, pose.z as f32);
        let f = pose.forward();
        let target = eye + Vector3::new(f.x as f32, f.y as f32, 0.0);
        let view = Matrix4::look_at_rh(&eye, &target, &Vector3::z());
        let sx = 1.0 / (cfg.hfov_deg.to_radians() * 0.5).tan() as f32;
        let sy = sx * width as f32 / height as f32;
        let (n, fa) = (cfg.near_m, cfg.far_m);
        #[rustfmt::skip]
        let proj = Matrix4::new(
            sx, 0.0, 0.0, 0.0,
            0.0, sy, 0.0, 0.0,
            0.0, 0.0, fa / (n - fa), n * fa / (n - fa),
            0.0, 0.0, -1.0, 0.0,
        );
        let view_proj = proj * view;
        let inv_view_proj = view_proj.try_inverse().unwrap_or_else(Matrix4::identity);
        let r = |i: usize| view_proj.row(i).transpose();
        let planes = [
            r(3) + r(0),
            r(3) - r(0),
            r(3) + r(1),
            r(3) - r(1),
            r(2),
            r(3) - r(2),
        ];
        Self {
            eye,
            yaw: pose.yaw as f32,
            view_proj,
            inv_view_proj,
            planes,
        }
    }

    fn sphere_visible(&self, c: [f64; 3], r: f64) -> bool {
        let c = Vector4::new(c[0] as f32, c[1] as f32, c[2] as f32, 1.0);
        self.planes.iter().all(|p| {
            let n = (p.x * p.x + p.y * p.y + p.z * p.z).sqrt();
            p.dot(&c) >= -(r as f32) * n
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Point2;
    use skylane_core::{Route, WorldSpec};

    fn route(kind: WorldKind, seed: u64) -> Route {
        Route::new(
            "r",
            WorldSpec { kind, seed },
            vec![
                Point2::new(0.0, 0.0),
                Point2::new(0.0, 30.0),
                Point2::new(20.0, 40.0),
            ],
        )
        .expect("route")
    }

    #[test]
    fn tree_groups_hold_every_tree_once_inside_their_bounding_spheres() {
        let route = route(WorldKind::Landscape, 3);
        let world = World::generate(&route).expect("world");
        assert!(world.trees.len() > 100, "a landscape has trees");
        let r = Renderer::new(&world, 64, 36).expect("renderer");
        let mut seen = 0usize;
        let mut ranges = Vec::new();
        // Every vertex of both tree meshes, in the unit tree's frame.
        let unit: Vec<[f64; 3]> = [mesh::conifer(), mesh::broadleaf()]
            .iter()
            .flat_map(|m| {
                m.vertices
                    .chunks_exact(mesh::VERTEX_FLOATS)
                    .map(|v| [f64::from(v[0]), f64::from(v[1]), f64::from(v[2])])
                    .collect::<Vec<_>>()
            })
            .collect();
        for c in &r.chunks {
            for g in &c.trees {
                for range in [g.conifers.clone(), g.broadleaves.clone()] {
                    seen += range.len();
                    ranges.push(range);
                }
            }
        }
        assert_eq!(seen, world.trees.len(), "each tree in one group");
        ranges.sort_by_key(|r| r.start);
        assert!(
            ranges.windows(2).all(|w| w[0].end <= w[1].start),
            "disjoint"
        );
        // Each tree's mesh, placed as the shader places it, lies inside its group's sphere.
        let mut checked = 0usize;
        for c in &r.chunks {
            for g in &c.trees {
                let members = world.trees.iter().filter(|t| {
                    let i = chunk_index(
                        &world,
                        &r.config,
                        chunks_per_row(&world, &r.config),
                        t.base[0],
                        t.base[1],
                    );
                    let gm = r.config.tree_group_m;
                    std::ptr::eq(&r.chunks[i], c)
                        && (t.base[0] / gm).floor() == (g.center[0] / gm).floor()
                        && (t.base[1] / gm).floor() == (g.center[1] / gm).floor()
                });
                for t in members {
                    checked += 1;
                    for v in &unit {
                        let (cs, sn) = (t.rotation.cos(), t.rotation.sin());
                        let l = [v[0] * t.radius, v[1] * t.radius, v[2] * t.height];
                        let w = [
                            cs * l[0] - sn * l[1] + t.base[0],
                            sn * l[0] + cs * l[1] + t.base[1],
                            l[2] + t.base[2],
                        ];
                        let d = ((w[0] - g.center[0]).powi(2)
                            + (w[1] - g.center[1]).powi(2)
                            + (w[2] - g.center[2]).powi(2))
                        .sqrt();
                        assert!(
                            d <= g.radius + 1e-6,
                            "vertex {d} m from a group of radius {}",
                            g.radius
                        );
                    }
                }
            }
        }
        assert_eq!(checked, world.trees.len());
    }

    #[test]
    fn same_seed_same_frames_different_seed_differs() {
        for kind in [WorldKind::Blocks, WorldKind::Landscape] {
            let w = World::generate(&route(kind, 4)).expect("world");
            let pose = Pose::new(0.0, 5.0, 5.0, 0.2);
            let mut r = Renderer::new(&w, 64, 36).expect("renderer");
            let a = r.render(&pose).expect("frame");
            assert_eq!(
                a,
                r.render(&pose).expect("frame"),
                "{kind}: same renderer differs"
            );
            let mut r2 =
                Renderer::new(&World::generate(&route(kind, 4)).expect("w"), 64, 36).expect("r");
            assert_eq!(
                a,
                r2.render(&pose).expect("frame"),
                "{kind}: same seed differs"
            );
            let w3 = World::generate(&route(kind, 5)).expect("world");
            let c = Renderer::new(&w3, 64, 36)
                .expect("r")
                .render(&pose)
                .expect("frame");
            assert_ne!(a, c, "{kind}: different seeds give the same frame");
            // Another heading sees something else, and the image is not flat.
            let d = r.render(&Pose::new(0.0, 5.0, 5.0, 2.0)).expect("frame");
            assert_ne!(a, d);
            let (mn, mx) = a
                .pixels()
                .fold((255u8, 0u8), |(mn, mx), p| (mn.min(p[1]), mx.max(p[1])));
            assert!(
                mx - mn > 40,
                "{kind}: frame has almost no contrast ({mn}..{mx})"
            );
        }
    }

    #[test]
    fn sequence_frames_equal_single_frames() {
        for kind in [WorldKind::Blocks, WorldKind::Landscape] {
            let w = World::generate(&route(kind, 3)).expect("world");
            let poses: Vec<Pose> = (0..5)
                .map(|i| Pose::new(0.3 * i as f64, 2.0 + 4.0 * i as f64, 5.0, 0.1 * i as f64))
                .collect();
            let mut r = Renderer::new(&w, 64, 36).expect("renderer");
            let mut seq = Vec::new();
            r.render_sequence(&poses, |i, img| {
                seq.push((i, img));
                Ok(())
            })
            .expect("sequence");
            assert_eq!(seq.len(), poses.len());
            // A fresh renderer, frame by frame in reverse order (other shadow-map history).
            let mut r2 = Renderer::new(&w, 64, 36).expect("renderer");
            for (i, img) in seq.iter().rev() {
                assert_eq!(
                    *img,
                    r2.render(&poses[*i]).expect("frame"),
                    "{kind}: frame {i}"
                );
            }
            // A failing sink stops the sequence and leaves the renderer usable.
            let e = r.render_sequence(&poses, |i, _| {
                if i == 1 {
                    Err(SimError::Render("stop".into()))
                } else {
                    Ok(())
                }
            });
            assert!(e.is_err());
            assert_eq!(r.render(&poses[2]).expect("frame"), seq[2].1);
        }
    }

    #[test]
    fn bad_sizes_and_poses_are_refused() {
        let w = World::generate(&route(WorldKind::Blocks, 1)).expect("world");
        for (x, y) in [(0, 36), (64, 0), (100_000, 1), (4097, 1000), (512, 8)] {
            let e = Renderer::new(&w, x, y).err().expect("refused").to_string();
            assert!(e.contains(&format!("{x}x{y}")), "{e}");
        }
        let mut r = Renderer::new(&w, 64, 36).expect("renderer");
        assert!(r.render(&Pose::new(f64::NAN, 0.0, 5.0, 0.0)).is_err());
        let mut small = vec![0u8; 10];
        assert!(r
            .render_into(&Pose::new(0.0, 0.0, 5.0, 0.0), &mut small)
            .is_err());
    }
}
