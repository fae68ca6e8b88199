//! The camera interface and the simulator's camera.

use crate::error::Result;
use crate::render::Renderer;
use crate::world::World;
use image::RgbImage;
use skylane_core::{params, Pose};

/// A pinhole camera's intrinsics.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CameraIntrinsics {
    /// Image width, pixels.
    pub width: u32,
    /// Image height, pixels.
    pub height: u32,
    /// Horizontal field of view, degrees.
    pub hfov_deg: f64,
}

impl CameraIntrinsics {
    /// Focal length in pixels (same for x and y: square pixels).
    pub fn focal_px(&self) -> f64 {
        self.width as f64 * 0.5 / (self.hfov_deg.to_radians() * 0.5).tan()
    }

    /// Vertical field of view, degrees.
    pub fn vfov_deg(&self) -> f64 {
        2.0 * (self.height as f64 * 0.5 / self.focal_px())
            .atan()
            .to_degrees()
    }
}

impl Default for CameraIntrinsics {
    fn default() -> Self {
        Self {
            width: params::IMAGE_WIDTH,
            height: params::IMAGE_HEIGHT,
            hfov_deg: params::CAMERA_HFOV_DEG,
        }
    }
}

/// Something that captures a forward camera frame at a pose: the simulator's renderer,
/// or later a real camera (which ignores the pose).
pub trait Camera {
    /// The intrinsics of the frames.
    fn intrinsics(&self) -> CameraIntrinsics;
    /// Captures the frame seen from `pose`.
    fn capture(&mut self, pose: &Pose) -> Result<RgbImage>;
}

/// The simulator's camera: a [`Renderer`] of one world.
pub struct SimCamera {
    renderer: Renderer,
}

impl SimCamera {
    /// A camera of `world` with the given image size.
    pub fn new(world: &World, width: u32, height: u32) -> Result<Self> {
        Ok(Self {
            renderer: Renderer::new(world, width, height)?,
        })
    }

    /// Wraps an existing renderer.
    pub fn from_renderer(renderer: Renderer) -> Self {
        Self { renderer }
    }

    /// The renderer.
    pub fn renderer(&mut self) -> &mut Renderer {
        &mut self.renderer
    }
}

impl Camera for SimCamera {
    fn intrinsics(&self) -> CameraIntrinsics {
        CameraIntrinsics {
            width: self.renderer.width(),
            height: self.renderer.height(),
            hfov_deg: self.renderer.config().hfov_deg,
        }
    }

    fn capture(&mut self, pose: &Pose) -> Result<RgbImage> {
        self.renderer.render(pose)
    }
}
