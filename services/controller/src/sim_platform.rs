//! The built-in simulator behind the airframe interfaces: [`SimCamera`] renders the world
//! straight into the shared-memory loan; [`SimFlight`] flies the simulator's kinematic drone.

use crate::platform::{Camera, Motion, PlatformError};
use skylane_core::{Pose, Route};
use skylane_sim::Motion as _;

/// The simulator's camera.
pub struct SimCamera {
    renderer: skylane_sim::Renderer,
}

impl std::fmt::Debug for SimCamera {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SimCamera")
            .field("width", &self.renderer.width())
            .field("height", &self.renderer.height())
            .finish()
    }
}

impl SimCamera {
    /// A camera of the route's world (generated from the route's world seed).
    pub fn for_route(route: &Route, width: u32, height: u32) -> Result<Self, PlatformError> {
        let world = skylane_sim::World::generate(route)
            .map_err(|e| PlatformError::Camera(e.to_string()))?;
        let renderer = skylane_sim::Renderer::new(&world, width, height)
            .map_err(|e| PlatformError::Camera(e.to_string()))?;
        tracing::info!(adapter = renderer.adapter_name(), "simulated camera ready");
        Ok(Self { renderer })
    }
}

impl Camera for SimCamera {
    fn width(&self) -> u32 {
        self.renderer.width()
    }
    fn height(&self) -> u32 {
        self.renderer.height()
    }
    fn capture(&mut self, pose: &Pose, out: &mut [u8]) -> Result<(), PlatformError> {
        if out.len() != self.frame_len() {
            return Err(PlatformError::BufferSize {
                got: out.len(),
                want: self.frame_len(),
            });
        }
        self.renderer
            .render_into(pose, out)
            .map_err(|e| PlatformError::Camera(e.to_string()))
    }
}

/// Where a simulated flight starts.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Start {
    /// At the first waypoint, facing the second.
    Nominal,
    /// The nominal start displaced by U[-1, 1] m per axis and U[-0.1, 0.1] rad of heading
    /// ([`skylane_core::params::RANDOM_START_POSITION_M`],
    /// [`skylane_core::params::RANDOM_START_HEADING_RAD`]), drawn
    /// from ChaCha8 seeded with this seed (x, then y, then heading).
    Random(u64),
}

/// The start pose of a route (the simulator's rule, shared with `eval`).
pub fn start_pose(route: &Route, start: Start) -> Pose {
    skylane_sim::start_pose(
        route,
        match start {
            Start::Nominal => None,
            Start::Random(seed) => Some(seed),
        },
    )
}

/// The simulator's kinematic drone.
#[derive(Debug, Clone)]
pub struct SimFlight {
    motion: skylane_sim::SimMotion,
}

impl SimFlight {
    /// The paper's flight of `route` from `start`.
    pub fn new(route: &Route, start: Start) -> Result<Self, PlatformError> {
        let p = start_pose(route, start);
        let motion = skylane_sim::SimMotion::new(
            skylane_sim::FlightConfig::for_route(route),
            p.x,
            p.y,
            p.yaw,
        )
        .map_err(|e| PlatformError::Motion(e.to_string()))?;
        Ok(Self { motion })
    }

    /// The simulator's time step, seconds.
    pub fn time_step_s(&self) -> f64 {
        self.motion.config().time_step_s
    }
}

impl Motion for SimFlight {
    fn pose(&self) -> Pose {
        self.motion.pose()
    }
    fn step(&mut self, yaw_rad: f64, dt_s: f64) -> Result<Pose, PlatformError> {
        let own = self.motion.config().time_step_s;
        if (dt_s - own).abs() > 1e-12 {
            return Err(PlatformError::Motion(format!(
                "step of {dt_s} s asked, the simulator steps {own} s"
            )));
        }
        Ok(self.motion.step(yaw_rad))
    }
    fn hover(&mut self, _dt_s: f64) -> Result<Pose, PlatformError> {
        // Hovering: heading and position held.
        Ok(self.motion.pose())
    }
}
