//! # skylane-sim
//!
//! The built-in simulator: headless, deterministic and fast. It generates the paper's two
//! kinds of world from a route, renders a forward camera with `wgpu`, flies a drone one time
//! step at a time, and collects navigation-envelope datasets.
//!
//! Data flow:
//! ```text
//! Route ──▶ World::generate (seeded: boxes / terrain, lakes, trees)
//!             │
//!             ├─▶ Renderer::new(&world, w, h) ──render(&pose)──▶ RgbImage   (Camera: SimCamera)
//!             │
//! Route ──▶ envelope::plan (optimal + K jittered paths)
//!             └─▶ envelope::fly: SimMotion::step(yaw) per time step (Motion) + true-waypoint labels
//!                    └─▶ collect::collect: render every frame ──▶ dataset (MCAP)
//!                          (RendererPool: several renderers side by side, frames in order)
//! ```
//! Camera ([`Camera`]) and motion ([`Motion`]) are separate traits, so the controller can
//! front a real airframe with the same code.

pub mod camera;
pub mod collect;
pub mod collision;
pub mod envelope;
pub mod error;
pub mod flight;
pub mod mesh;
mod noise;
pub mod pool;
pub mod render;
pub mod route_gen;
pub mod world;

pub use camera::{Camera, CameraIntrinsics, SimCamera};
pub use collect::{collect, CollectConfig, Progress, Summary};
pub use collision::{Collider, Collision, ObjectKind};
pub use envelope::{EnvelopeJitter, EnvelopePath, PathFrame};
pub use error::{Result, SimError};
pub use flight::{start_pose, Drone, FlightConfig, Motion, SimMotion};
pub use pool::{RendererPool, DEFAULT_POOL_RENDERERS};
pub use render::{FrameStats, PassStats, RenderConfig, Renderer};
pub use world::{BlockKind, World, WorldParams};

/// Prepares the process for headless rendering; call it first thing in `main`, before any
/// thread starts. Without a display (no `WAYLAND_DISPLAY` and no `DISPLAY`), Mesa's Vulkan
/// device-select layer still probes for one when the first renderer starts and prints
/// `error: XDG_RUNTIME_DIR is invalid or not set in the environment.` for each renderer;
/// skylane picks its adapter itself, so the layer is disabled (`NODEVICE_SELECT=1`, the
/// switch its manifest declares) unless the user set it.
pub fn prepare_headless_process() {
    let has_display =
        std::env::var_os("WAYLAND_DISPLAY").is_some() || std::env::var_os("DISPLAY").is_some();
    if !has_display && std::env::var_os("NODEVICE_SELECT").is_none() {
        // Safe here: called before any other thread exists (see above).
        std::env::set_var("NODEVICE_SELECT", "1");
    }
}

/// The simulator's version, recorded in datasets.
pub const SIM_VERSION: &str = env!("CARGO_PKG_VERSION");
