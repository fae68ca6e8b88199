//! The airframe behind interfaces: a [`Camera`] that fills a frame buffer, and a [`Motion`]
//! that applies a yaw command for one step. The built-in simulator implements both
//! ([`crate::sim_platform`]); a real airframe (MAVLink) or AirSim can implement them later
//! without touching the control loop.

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
    /// bottom, RGB). `pose` is where the airframe believes it is: a simulated camera renders
    /// the world from it, a real camera ignores it. `out` is the shared-memory loan, so the
    /// camera writes the frame where inference reads it.
    fn capture(&mut self, pose: &Pose, out: &mut [u8]) -> Result<(), PlatformError>;
}

/// The airframe's motion: the drone flies at a fixed height and speed along its heading,
/// turning by a relative yaw per step.
pub trait Motion {
    /// The current pose (ground truth in simulation; the estimator's on a real airframe).
    fn pose(&self) -> Pose;
    /// Turns by `yaw_rad` (relative, radians; the airframe clamps to its rate limit) and flies
    /// one step of `dt_s` seconds; returns the new pose.
    fn step(&mut self, yaw_rad: f64, dt_s: f64) -> Result<Pose, PlatformError>;
    /// Holds heading and position (hover) for `dt_s` seconds; returns the pose.
    fn hover(&mut self, dt_s: f64) -> Result<Pose, PlatformError>;
}
