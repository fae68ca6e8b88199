//! The built-in simulator behind the airframe interfaces: [`SimCamera`] renders the world
//! straight into the caller's buffer (on a drone, the shared-memory loan); [`SimFlight`] flies
//! the simulator's kinematic drone and tests its body against the world each step
//! ([`skylane_sim::Collider`]).

use crate::platform::{Camera, Contact, Motion, Moved, PlatformError};
use nalgebra::Point3;
use skylane_core::{params, Pose, Route};
use skylane_sim::{Collider, Motion as _, World};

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
    /// A camera of `world`.
    pub fn new(world: &World, width: u32, height: u32) -> Result<Self, PlatformError> {
        let renderer = skylane_sim::Renderer::new(world, width, height)
            .map_err(|e| PlatformError::Camera(e.to_string()))?;
        tracing::debug!(adapter = renderer.adapter_name(), "simulated camera ready");
        Ok(Self { renderer })
    }

    /// A camera of the route's world (generated from the route's world seed).
    pub fn for_route(route: &Route, width: u32, height: u32) -> Result<Self, PlatformError> {
        let world = World::generate(route).map_err(|e| PlatformError::Camera(e.to_string()))?;
        Self::new(&world, width, height)
    }

    /// The renderer's adapter, e.g. `llvmpipe (Vulkan, Cpu)`.
    pub fn adapter_name(&self) -> &str {
        self.renderer.adapter_name()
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
    /// ([`params::RANDOM_START_POSITION_M`], [`params::RANDOM_START_HEADING_RAD`]), drawn
    /// from ChaCha8 seeded with this seed (x, then y, then heading).
    Random(u64),
}

impl Start {
    /// `Random(seed)` for `Some(seed)`, else `Nominal`.
    pub fn from_seed(seed: Option<u64>) -> Self {
        seed.map_or(Start::Nominal, Start::Random)
    }

    /// The start pose of `route` (the simulator's rule: `eval` and drones start alike).
    pub fn pose(self, route: &Route) -> Pose {
        skylane_sim::start_pose(
            route,
            match self {
                Start::Nominal => None,
                Start::Random(seed) => Some(seed),
            },
        )
    }
}

/// The simulator's kinematic drone in its world: each step is swept against every object
/// and the ground.
#[derive(Debug, Clone)]
pub struct SimFlight {
    motion: skylane_sim::SimMotion,
    collider: Collider,
    /// Steps are tested against the world (off only to compare with the old, lenient judge).
    collisions: bool,
    /// Height while landing (the kinematic drone keeps its configured altitude otherwise).
    z: f64,
}

impl SimFlight {
    /// The paper's flight of `route` from `start`, in `world`.
    pub fn new(route: &Route, world: &World, start: Start) -> Result<Self, PlatformError> {
        Self::with_config(
            skylane_sim::FlightConfig::for_route(route),
            world,
            start.pose(route),
        )
    }

    /// A flight with an explicit motion configuration, from `start`.
    pub fn with_config(
        config: skylane_sim::FlightConfig,
        world: &World,
        start: Pose,
    ) -> Result<Self, PlatformError> {
        let z = config.altitude_m;
        let motion = skylane_sim::SimMotion::new(config, start.x, start.y, start.yaw)
            .map_err(|e| PlatformError::Motion(e.to_string()))?;
        Ok(Self {
            motion,
            collider: Collider::new(world),
            collisions: true,
            z,
        })
    }

    /// The same flight with collisions off: the drone flies through objects. Only for
    /// comparing with the judge skylane had before collisions were detected.
    pub fn without_collisions(mut self) -> Self {
        self.collisions = false;
        self
    }

    /// The simulator's time step, seconds.
    pub fn time_step_s(&self) -> f64 {
        self.motion.config().time_step_s
    }

    fn check_dt(&self, dt_s: f64) -> Result<(), PlatformError> {
        let own = self.time_step_s();
        if (dt_s - own).abs() > 1e-12 {
            return Err(PlatformError::Motion(format!(
                "step of {dt_s} s asked, the simulator steps {own} s"
            )));
        }
        Ok(())
    }

    fn at(&self, pose: &Pose) -> Point3<f64> {
        Point3::new(pose.x, pose.y, self.z)
    }
}

fn contact(c: &skylane_sim::Collision) -> Contact {
    Contact {
        object: c.object(),
        position: c.position,
        fraction: c.fraction,
    }
}

impl Motion for SimFlight {
    fn pose(&self) -> Pose {
        let p = self.motion.pose();
        Pose::new(p.x, p.y, self.z, p.yaw)
    }

    fn step(&mut self, yaw_rad: f64, dt_s: f64) -> Result<Moved, PlatformError> {
        self.check_dt(dt_s)?;
        let from = self.pose();
        let to = self.motion.step(yaw_rad);
        let to = Pose::new(to.x, to.y, self.z, to.yaw);
        if !self.collisions {
            return Ok(Moved::clear(to));
        }
        match self.collider.sweep(&self.at(&from), &self.at(&to)) {
            None => Ok(Moved::clear(to)),
            Some(c) => {
                // The drone stops where it hit.
                let pose = Pose::new(c.position.x, c.position.y, c.position.z, to.yaw);
                self.motion.reset(pose.x, pose.y, pose.yaw);
                Ok(Moved {
                    pose,
                    contact: Some(contact(&c)),
                    landed: false,
                })
            }
        }
    }

    fn hover(&mut self, dt_s: f64) -> Result<Moved, PlatformError> {
        self.check_dt(dt_s)?;
        // Heading and position held: nothing new can be touched.
        Ok(Moved::clear(self.pose()))
    }

    fn descend(&mut self, dt_s: f64) -> Result<Moved, PlatformError> {
        self.check_dt(dt_s)?;
        let from = self.pose();
        let drop = params::LANDING_DESCENT_MPS * dt_s;
        let to = Point3::new(from.x, from.y, self.z - drop);
        match self.collider.sweep(&self.at(&from), &to) {
            Some(c) => {
                self.z = c.position.z;
                Ok(Moved {
                    pose: self.pose(),
                    contact: None,
                    landed: true,
                })
            }
            None => {
                self.z = to.z;
                Ok(Moved::clear(self.pose()))
            }
        }
    }
}
