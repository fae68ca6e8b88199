//! The airframe behind interfaces: a [`Camera`] that fills a frame buffer, and a [`Motion`]
//! that applies a yaw command for one step and reports what it touched. The built-in
//! simulator implements both ([`crate::sim`]); a real airframe (MAVLink) or AirSim can
//! implement them later without touching the flight loop.

use nalgebra::Point3;
use skylane_core::Pose;

/// Errors of the camera or the motion.
#[derive(Debug, thiserror::Error)]
pub enum PlatformError {
    /// The camera could not produce a frame.
    #[error("camera: {0}")]
    Camera(String),
    /// The airframe could not apply a command.
    #[error("motion: {0}")]
    Motion(String),
    /// The frame buffer handed to the camera has the wrong size.
    #[error("frame buffer of {got} bytes, camera produces {want}")]
    BufferSize {
        /// Bytes handed in.
        got: usize,
        /// Bytes the camera writes.
        want: usize,
    },
}

/// A forward-looking camera producing 8-bit RGB frames.
pub trait Camera {
    /// Frame width, pixels.
    fn width(&self) -> u32;
    /// Frame height, pixels.
    fn height(&self) -> u32;
    /// Bytes of one frame (`width * height * 3`).
    fn frame_len(&self) -> usize {
        self.width() as usize * self.height() as usize * 3
    }
    /// Captures one frame into `out` (exactly [`Camera::frame_len`] bytes, rows top to
    /// bottom, RGB). `pose` is where the airframe is: a simulated camera renders the world
    /// from it, a real camera ignores it. On a drone `out` is the shared-memory loan, so the
    /// camera writes the frame where inference reads it.
    fn capture(&mut self, pose: &Pose, out: &mut [u8]) -> Result<(), PlatformError>;
}

/// Something the body touched during a step.
#[derive(Debug, Clone, PartialEq)]
pub struct Contact {
    /// What, e.g. `block 17`, `conifer 203`, `terrain`.
    pub object: String,
    /// Where the body's centre was at the contact, metres.
    pub position: Point3<f64>,
    /// Fraction of the step (0 its start, 1 its end) at the contact.
    pub fraction: f64,
}

/// The result of one step of motion.
#[derive(Debug, Clone, PartialEq)]
pub struct Moved {
    /// The pose after the step (at the contact, when there was one).
    pub pose: Pose,
    /// A collision during the step: the flight ends crashed. While landing, touching down is
    /// not a collision: see [`Moved::landed`].
    pub contact: Option<Contact>,
    /// Landing only: the body is down (on the ground or on an object).
    pub landed: bool,
}

impl Moved {
    /// A step that touched nothing.
    pub fn clear(pose: Pose) -> Self {
        Self {
            pose,
            contact: None,
            landed: false,
        }
    }
}

/// The airframe's motion: the drone flies at a fixed height and speed along its heading,
/// turning by a relative yaw per step.
pub trait Motion {
    /// The current pose (ground truth in simulation; the estimator's on a real airframe).
    fn pose(&self) -> Pose;
    /// Turns by `yaw_rad` (relative, radians; the airframe clamps to its rate limit) and flies
    /// one step of `dt_s` seconds.
    fn step(&mut self, yaw_rad: f64, dt_s: f64) -> Result<Moved, PlatformError>;
    /// Holds heading and position (hover) for `dt_s` seconds.
    fn hover(&mut self, dt_s: f64) -> Result<Moved, PlatformError>;
    /// Descends straight down for `dt_s` seconds (failsafe landing), holding heading;
    /// [`Moved::landed`] once the body is down.
    fn descend(&mut self, dt_s: f64) -> Result<Moved, PlatformError>;
}
