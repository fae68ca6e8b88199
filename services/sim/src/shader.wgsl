// skylane-sim renderer: lit, shadowed, fogged pipelines for the objects, a sky pass and a
// depth-only shadow pass. Materials are procedural (see mesh.rs `material`).
//
// `MATERIAL` is set per pipeline: CPU drivers (llvmpipe) run every branch of a shader for
// every pixel, so one pipeline per material, where the switch below folds to one case, runs
// only that material's code.
override MATERIAL: u32 = 0u;

struct Globals {
    view_proj: mat4x4<f32>,
    inv_view_proj: mat4x4<f32>,
    light_view_proj: mat4x4<f32>,
    cam_pos: vec4<f32>,
    sun_dir: vec4<f32>,    // w: fog density
    sun_color: vec4<f32>,
    ambient: vec4<f32>,
    zenith: vec4<f32>,
    horizon: vec4<f32>,
    misc: vec4<f32>,       // x: texture seed (small integer), y: shadow texel, z: world kind
    sky_cam: vec4<f32>,    // x: camera yaw, y/z: tan of the half fields of view, w: panorama's top elevation
};

@group(0) @binding(0) var<uniform> g: Globals;
@group(0) @binding(1) var shadow_map: texture_depth_2d;
@group(0) @binding(2) var shadow_sampler: sampler_comparison;
// The sky, drawn once per renderer as a panorama (azimuth x elevation): the sky is at
// infinity and the camera level, so a frame's sky depends on its yaw alone.
@group(0) @binding(3) var sky_pano: texture_2d<f32>;
@group(0) @binding(4) var sky_sampler: sampler;

const TAU: f32 = 6.28318530718;
// The sky grid's cells across and down the screen (render.rs SKY_GRID_*): panorama
// coordinates are exact at the grid's vertices and interpolated between them.
const SKY_GRID_COLS: u32 = 16u;
const SKY_GRID_ROWS: u32 = 9u;

struct VsIn {
    @location(0) pos: vec3<f32>,
    @location(1) normal: vec3<f32>,
    @location(2) color: vec4<f32>,
    @location(3) i_pos_cos: vec4<f32>,
    @location(4) i_scale_sin: vec4<f32>,
    @location(5) i_ca: vec4<f32>,
    @location(6) i_cb: vec4<f32>,
};

struct VsOut {
    @builtin(position) clip: vec4<f32>,
    @location(0) world: vec3<f32>,
    @location(1) normal: vec3<f32>,
    @location(2) albedo: vec3<f32>,
    @location(3) local: vec3<f32>,
    @location(5) cb: vec3<f32>,
    @location(6) lnormal: vec3<f32>,
    // Shadow-map coordinates (light clip space), affine in the world position so they
    // interpolate exactly: computed per vertex, not per pixel.
    @location(7) shadow: vec3<f32>,
    // Distance fog per vertex (rgb: fog colour, a: how much of the surface shows): smooth
    // over the (small, or tessellated) triangles, and far cheaper than per pixel.
    @location(8) fog: vec4<f32>,
};

// Instances carry the cosine and sine of their rotation about z in the w components.
fn to_world(v: VsIn) -> vec3<f32> {
    let c = v.i_pos_cos.w;
    let s = v.i_scale_sin.w;
    let l = v.pos * v.i_scale_sin.xyz;
    return vec3<f32>(c * l.x - s * l.y, s * l.x + c * l.y, l.z) + v.i_pos_cos.xyz;
}

@vertex
fn vs_main(v: VsIn) -> VsOut {
    var o: VsOut;
    let w = to_world(v);
    o.clip = g.view_proj * vec4<f32>(w, 1.0);
    o.world = w;
    let c = v.i_pos_cos.w;
    let s = v.i_scale_sin.w;
    let ln = normalize(v.normal / v.i_scale_sin.xyz);
    o.normal = vec3<f32>(c * ln.x - s * ln.y, s * ln.x + c * ln.y, ln.z);
    o.lnormal = v.normal;
    o.albedo = mix(v.color.rgb, v.i_ca.rgb * v.color.rgb, v.color.a);
    o.local = v.pos * v.i_scale_sin.xyz;
    o.cb = v.i_cb.rgb;
    o.shadow = (g.light_view_proj * vec4<f32>(w + o.normal * SHADOW_NORMAL_OFFSET, 1.0)).xyz;
    let to_cam = g.cam_pos.xyz - w;
    let dist = length(to_cam);
    o.fog = vec4<f32>(fog_color(-to_cam / max(dist, 1e-3)), exp(-g.sun_dir.w * dist));
    return o;
}

@vertex
fn vs_shadow(v: VsIn) -> @builtin(position) vec4<f32> {
    return g.light_view_proj * vec4<f32>(to_world(v), 1.0);
}

fn hash2(p: vec2<i32>) -> f32 {
    var h = u32(p.x) * 374761393u + u32(p.y) * 668265263u + u32(g.misc.x) * 2246822519u;
    h = (h ^ (h >> 13u)) * 1274126177u;
    h = h ^ (h >> 16u);
    return f32(h & 0xffffu) / 65535.0;
}

fn vnoise(p: vec2<f32>) -> f32 {
    let i = vec2<i32>(floor(p));
    let f = fract(p);
    let u = f * f * (3.0 - 2.0 * f);
    let a = hash2(i);
    let b = hash2(i + vec2<i32>(1, 0));
    let c = hash2(i + vec2<i32>(0, 1));
    let d = hash2(i + vec2<i32>(1, 1));
    return mix(mix(a, b, u.x), mix(c, d, u.x), u.y);
}

// Anti-aliased square wave in [0, 1]: 1 inside `[0, duty)` of each period.
fn aa_pulse(x: f32, duty: f32) -> f32 {
    let w = max(fwidth(x), 1e-4);
    let f = fract(x);
    let a = clamp((f) / w + 0.5, 0.0, 1.0) - clamp((f - duty) / w + 0.5, 0.0, 1.0);
    // Fade to the average where the pattern would alias.
    return mix(a, duty, clamp(w * 1.5 - 0.25, 0.0, 1.0));
}

fn hsv2rgb(h: f32, s: f32, v: f32) -> vec3<f32> {
    let k = vec3<f32>(1.0, 2.0 / 3.0, 1.0 / 3.0);
    let p = abs(fract(vec3<f32>(h) + k) * 6.0 - 3.0);
    return v * mix(vec3<f32>(1.0), clamp(p - 1.0, vec3<f32>(0.0), vec3<f32>(1.0)), s);
}

// Costly transcendental functions are avoided where a cheaper form looks the same:
// CPU drivers evaluate `pow` as `exp2(y * log2(x))` for every pixel.
fn sky_color(dir: vec3<f32>) -> vec3<f32> {
    let up = clamp(dir.z, 0.0, 1.0);
    // About up^0.6.
    var c = mix(g.horizon.rgb, g.zenith.rgb, sqrt(up) * (0.8 + 0.2 * up));
    c = select(c, g.horizon.rgb * 0.92, dir.z < 0.0);
    let sd = max(dot(dir, g.sun_dir.xyz), 0.0);
    // Sun disc and glow: sd^300 and sd^12, as exp(k (sd - 1)) (ln sd ~ sd - 1 near the sun).
    c += g.sun_color.rgb * (exp(300.0 * (sd - 1.0)) * 2.0 + exp(12.0 * (sd - 1.0)) * 0.18);
    return c;
}

fn fog_color(dir: vec3<f32>) -> vec3<f32> {
    let sd = max(dot(dir, g.sun_dir.xyz), 0.0);
    let sd2 = sd * sd;
    let sd4 = sd2 * sd2;
    return g.horizon.rgb + g.sun_color.rgb * (sd4 * sd4) * 0.15;
}

// Surfaces are pushed this far along their normal before the shadow-map lookup (metres).
const SHADOW_NORMAL_OFFSET: f32 = 0.05;

fn shadow_factor(lp: vec3<f32>) -> f32 {
    let uv = vec2<f32>(lp.x * 0.5 + 0.5, 0.5 - lp.y * 0.5);
    if (uv.x <= 0.0 || uv.x >= 1.0 || uv.y <= 0.0 || uv.y >= 1.0 || lp.z >= 1.0) {
        return 1.0;
    }
    // One bilinear comparison sample: 2x2 percentage-closer filtering.
    return textureSampleCompareLevel(shadow_map, shadow_sampler, uv, lp.z);
}

@fragment
fn fs_main(i: VsOut) -> @location(0) vec4<f32> {
    var n = normalize(i.normal);
    var albedo = i.albedo;
    var spec = 0.0;
    let to_cam = g.cam_pos.xyz - i.world;
    let dist = length(to_cam);
    let view = to_cam / dist;
    switch MATERIAL {
        case 1u: {
            // Blocks floor: 2 m tiles whose colours drift across 24 m districts.
            let p = i.world.xy;
            let tile = vec2<i32>(floor(p / 2.0));
            let district = vnoise(p / 24.0);
            let hue = fract(district * 1.7 + hash2(vec2<i32>(floor(p / 48.0))) * 0.5);
            let base = hsv2rgb(hue, 0.35 + 0.25 * vnoise(p / 11.0), 0.45 + 0.2 * vnoise(p / 7.0));
            let tint = 0.8 + 0.4 * hash2(tile);
            let grout_x = aa_pulse(p.x / 2.0 + 0.03, 0.06);
            let grout_y = aa_pulse(p.y / 2.0 + 0.03, 0.06);
            let grout = max(grout_x, grout_y);
            albedo = mix(base * tint, vec3<f32>(0.18, 0.18, 0.2), grout * 0.8);
            // Large painted markings every 16 m.
            let mark = aa_pulse(p.x / 16.0, 0.03) * aa_pulse(p.y / 16.0 + 0.5, 0.5);
            albedo = mix(albedo, vec3<f32>(0.9, 0.85, 0.3), mark);
        }
        case 2u: {
            // Terrain: vertex colour with fine detail that fades with distance.
            let d1 = vnoise(i.world.xy * 1.3);
            let d2 = vnoise(i.world.xy * 0.25);
            let fade = clamp(1.0 - dist / 90.0, 0.0, 1.0);
            albedo = albedo * (1.0 + ((d1 - 0.5) * 0.35 * fade + (d2 - 0.5) * 0.25));
        }
        case 3u: {
            // Ice: pale, with cracks and a reflection of the sky.
            let p = i.world.xy;
            let crack = 1.0 - smoothstep(0.0, 0.04 + fwidth(p.x) , abs(vnoise(p / 3.0) - 0.5));
            albedo = albedo * (0.9 + 0.15 * vnoise(p * 0.7)) - vec3<f32>(0.25, 0.2, 0.12) * crack * 0.6;
            let refl = reflect(-view, vec3<f32>(0.0, 0.0, 1.0));
            let fres = 0.08 + 0.6 * pow(1.0 - max(view.z, 0.0), 5.0);
            albedo = mix(albedo, sky_color(refl), fres);
            spec = 0.6;
        }
        case 4u: {
            let b = aa_pulse(i.local.z / 0.9, 0.45);
            albedo = mix(albedo, i.cb, b);
        }
        case 5u: {
            let q = i.local / 1.0;
            let cx = aa_pulse(q.x * 0.5, 0.5);
            let cy = aa_pulse(q.y * 0.5, 0.5);
            let cz = aa_pulse(q.z * 0.5, 0.5);
            let c = abs(abs(cx - cy) - cz);
            albedo = mix(albedo, i.cb, c);
        }
        case 6u: {
            if (abs(i.lnormal.z) < 0.5) {
                let h = select(i.local.y, i.local.x, abs(i.lnormal.x) < 0.5);
                let wx = aa_pulse(h / 1.4 + 0.2, 0.55);
                let wz = aa_pulse(i.local.z / 1.6 - 0.25, 0.5);
                albedo = mix(albedo, i.cb, wx * wz);
                spec = 0.3 * wx * wz;
            }
        }
        case 7u: {
            let h = i.local.x + i.local.y;
            albedo = mix(albedo, i.cb, aa_pulse(h / 0.8, 0.4));
        }
        default: {}
    }
    let sun = g.sun_dir.xyz;
    let ndl = max(dot(n, sun), 0.0);
    var sh = 1.0;
    if (ndl > 0.0) {
        sh = shadow_factor(i.shadow);
    }
    let hemi = 0.65 + 0.35 * n.z;
    var color = albedo * (g.ambient.rgb * hemi + g.sun_color.rgb * ndl * sh);
    if (spec > 0.0) {
        let hv = normalize(sun + view);
        color += g.sun_color.rgb * spec * pow(max(dot(n, hv), 0.0), 60.0) * sh;
    }
    color = mix(i.fog.rgb, color, i.fog.a);
    return vec4<f32>(color, 1.0);
}

struct SkyOut {
    @builtin(position) clip: vec4<f32>,
    @location(0) uv: vec2<f32>,
};

// The sky's colour in a direction: gradient, sun, and clouds on a plane 400 m up.
fn sky_radiance(dir: vec3<f32>) -> vec3<f32> {
    var c = sky_color(dir);
    if (dir.z > 0.01) {
        let p = dir.xy / dir.z * 0.4 + vec2<f32>(g.misc.x * 0.37, 0.0);
        let cl = smoothstep(0.5, 0.8, vnoise(p * 2.0) * 0.65 + vnoise(p * 5.3) * 0.35);
        c = mix(c, vec3<f32>(0.96, 0.96, 0.98), cl * clamp(dir.z * 4.0, 0.0, 0.85));
    }
    return c;
}

// A full-screen triangle with texture coordinates (v down).
@vertex
fn vs_fullscreen(@builtin(vertex_index) vi: u32) -> SkyOut {
    var o: SkyOut;
    let x = f32((vi << 1u) & 2u) * 2.0 - 1.0;
    let y = f32(vi & 2u) * 2.0 - 1.0;
    o.clip = vec4<f32>(x, y, 0.0, 1.0);
    o.uv = vec2<f32>(x * 0.5 + 0.5, 0.5 - y * 0.5);
    return o;
}

// The panorama: u is the azimuth (clockwise from north, a full turn), v the elevation from
// +sky_cam.w (top) to -sky_cam.w.
@fragment
fn fs_pano(i: SkyOut) -> @location(0) vec4<f32> {
    let az = i.uv.x * TAU;
    let el = g.sky_cam.w * (1.0 - 2.0 * i.uv.y);
    let ce = cos(el);
    return vec4<f32>(sky_radiance(vec3<f32>(sin(az) * ce, cos(az) * ce, sin(el))), 1.0);
}

// The sky behind everything: a grid at the far plane whose vertices look up the panorama.
@vertex
fn vs_sky(@builtin(vertex_index) vi: u32) -> SkyOut {
    var o: SkyOut;
    let cell = vi / 6u;
    let k = vi % 6u;
    // Two triangles per cell: corners (0,0) (1,0) (1,1) and (0,0) (1,1) (0,1).
    let cx = select(0u, 1u, k == 1u || k == 2u || k == 4u);
    let cy = select(0u, 1u, k == 2u || k == 4u || k == 5u);
    let col = cell % SKY_GRID_COLS + cx;
    let row = cell / SKY_GRID_COLS + cy;
    let x = -1.0 + 2.0 * f32(col) / f32(SKY_GRID_COLS);
    let y = -1.0 + 2.0 * f32(row) / f32(SKY_GRID_ROWS);
    o.clip = vec4<f32>(x, y, 1.0, 1.0);
    // Camera ray (right, up, forward = 1): azimuth yaw + atan(right), elevation from level.
    let xr = x * g.sky_cam.y;
    let yu = y * g.sky_cam.z;
    let az = g.sky_cam.x + atan(xr);
    let el = atan(yu / sqrt(1.0 + xr * xr));
    // u is not wrapped (the sampler repeats), so it never jumps inside a cell.
    o.uv = vec2<f32>(az / TAU, 0.5 - 0.5 * el / g.sky_cam.w);
    return o;
}

@fragment
fn fs_sky(i: SkyOut) -> @location(0) vec4<f32> {
    return vec4<f32>(textureSampleLevel(sky_pano, sky_sampler, i.uv, 0.0).rgb, 1.0);
}
