//! The airframe the controller flies: the built-in simulator, or an autopilot over MAVLink
//! and a camera (the simulator's or GStreamer's), behind one [`Camera`] and one [`Motion`].

use skylane_autopilot::MavlinkFlight;
use skylane_camera::GstCamera;
use skylane_core::Pose;
use skylane_flight::{Camera, Motion, Moved, PlatformError, SimCamera, SimFlight};

/// The motion: the simulator's, or the autopilot's.
// One value per flight, held for the whole flight: its size costs nothing, and the
// simulator's variant, the one every lock-step step calls, stays unboxed.
#[allow(clippy::large_enum_variant)]
#[derive(Debug)]
pub enum AnyMotion {
    /// The built-in simulator.
    Sim(SimFlight),
    /// An autopilot over MAVLink.
    Mavlink(Box<MavlinkFlight>),
}

impl Motion for AnyMotion {
    fn pose(&self) -> Pose {
        match self {
            AnyMotion::Sim(m) => m.pose(),
            AnyMotion::Mavlink(m) => m.pose(),
        }
    }
    fn step(&mut self, yaw_rad: f64, dt_s: f64) -> Result<Moved, PlatformError> {
        match self {
            AnyMotion::Sim(m) => m.step(yaw_rad, dt_s),
            AnyMotion::Mavlink(m) => m.step(yaw_rad, dt_s),
        }
    }
    fn hover(&mut self, dt_s: f64) -> Result<Moved, PlatformError> {
        match self {
            AnyMotion::Sim(m) => m.hover(dt_s),
            AnyMotion::Mavlink(m) => m.hover(dt_s),
        }
    }
    fn descend(&mut self, dt_s: f64) -> Result<Moved, PlatformError> {
        match self {
            AnyMotion::Sim(m) => m.descend(dt_s),
            AnyMotion::Mavlink(m) => m.descend(dt_s),
        }
    }
}

/// The camera: the simulator's renderer, or a GStreamer pipeline.
// As for [`AnyMotion`]: one per flight, the simulator's variant unboxed.
#[allow(clippy::large_enum_variant)]
#[derive(Debug)]
pub enum AnyCamera {
    /// The simulator renders the world at the pose.
    Sim(SimCamera),
    /// A GStreamer pipeline ending in an appsink.
    Gst(Box<GstCamera>),
}

impl Camera for AnyCamera {
    fn width(&self) -> u32 {
        match self {
            AnyCamera::Sim(c) => c.width(),
            AnyCamera::Gst(c) => c.width(),
        }
    }
    fn height(&self) -> u32 {
        match self {
            AnyCamera::Sim(c) => c.height(),
            AnyCamera::Gst(c) => c.height(),
        }
    }
    fn capture(&mut self, pose: &Pose, out: &mut [u8]) -> Result<(), PlatformError> {
        match self {
            AnyCamera::Sim(c) => c.capture(pose, out),
            AnyCamera::Gst(c) => c.capture(pose, out),
        }
    }
}
