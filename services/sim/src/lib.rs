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
pub mod envelope;
pub mod error;
pub mod flight;
pub mod mesh;
mod noise;
pub mod pool;
pub mod render;
pub mod world;

pub use camera::{Camera, CameraIntrinsics, SimCamera};
pub use collect::{collect, CollectConfig, Progress, Summary};
pub use envelope::{EnvelopeJitter, EnvelopePath, PathFrame};
pub use error::{Result, SimError};
pub use flight::{start_pose, Drone, FlightConfig, Motion, SimMotion};
pub use pool::{RendererPool, DEFAULT_POOL_RENDERERS};
pub use render::{FrameStats, PassStats, RenderConfig, Renderer};
pub use world::{World, WorldParams};

/// The simulator's version, recorded in datasets.
pub const SIM_VERSION: &str = env!("CARGO_PKG_VERSION");
