//! Flight: the drone's motion, one fixed time step at a time.
//!
//! The drone flies at a fixed height and speed and moves only along its heading (paper 3.2).
//! Each [`Motion::step`] takes a yaw command (the relative yaw to turn by, radians, as the
//! inference service answers), clamps it to the maximum yaw rate times the time step, turns,
//! then moves forward one step. An optional constant wind drifts the drone, and optional
//! heading noise perturbs each turn (both off by default; seeded, so deterministic).
//!
//! [`Motion`] is the interface; [`SimMotion`] is the simulator's implementation. A real
//! airframe (MAVLink) implements the same trait later.

use crate::error::{Result, SimError};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use skylane_core::{heading_vector, params, wrap_angle, Pose, Route};

/// How the drone moves.
#[derive(Debug, Clone, PartialEq)]
pub struct FlightConfig {
    /// Flight height, metres (the route's).
    pub altitude_m: f64,
    /// Forward speed, m/s (the route's).
    pub speed_mps: f64,
    /// Time step, seconds.
    pub time_step_s: f64,
    /// Largest yaw rate, rad/s; a step's command is clamped to this times the time step.
    pub max_yaw_rate_rad_s: f64,
    /// Constant wind velocity `[east, north]`, m/s, added to each step's motion.
    pub wind_mps: [f64; 2],
    /// Each step's heading is perturbed by U[-n, n] radians (0 = off).
    pub heading_noise_rad: f64,
    /// Seed of the heading noise.
    pub noise_seed: u64,
}

impl FlightConfig {
    /// The paper's flight for a route: its height and speed, [`params::TIME_STEP_S`],
    /// [`params::MAX_YAW_RATE_RAD_S`], no wind, no noise.
    pub fn for_route(route: &Route) -> Self {
        Self {
            altitude_m: route.altitude_m,
            speed_mps: route.speed_mps,
            time_step_s: params::TIME_STEP_S,
            max_yaw_rate_rad_s: params::MAX_YAW_RATE_RAD_S,
            wind_mps: [0.0, 0.0],
            heading_noise_rad: 0.0,
            noise_seed: 0,
        }
    }

    /// The largest turn of one step, radians.
    pub fn max_turn_per_step(&self) -> f64 {
        self.max_yaw_rate_rad_s * self.time_step_s
    }

    /// Checks every number is finite and in range.
    pub fn validate(&self) -> Result<()> {
        let pos = |v: f64| v.is_finite() && v > 0.0;
        if !pos(self.altitude_m) || !pos(self.speed_mps) || !pos(self.time_step_s) {
            return Err(SimError::Config(format!(
                "altitude ({}), speed ({}) and time step ({}) must be positive",
                self.altitude_m, self.speed_mps, self.time_step_s
            )));
        }
        if !pos(self.max_yaw_rate_rad_s) {
            return Err(SimError::Config(format!(
                "max yaw rate must be positive, got {}",
                self.max_yaw_rate_rad_s
            )));
        }
        if !(self.wind_mps.iter().all(|w| w.is_finite())
            && self.heading_noise_rad.is_finite()
            && self.heading_noise_rad >= 0.0)
        {
            return Err(SimError::Config(
                "wind must be finite and heading noise a non-negative number".into(),
            ));
        }
        Ok(())
    }
}

/// Something that moves a drone: the simulator, or later a real airframe.
pub trait Motion {
    /// The current pose.
    fn pose(&self) -> Pose;
    /// Time since the start, seconds.
    fn time_s(&self) -> f64;
    /// Applies a yaw command (relative yaw to turn by, radians) for one time step and
    /// returns the new pose. A non-finite command is treated as "hold heading".
    fn step(&mut self, yaw_cmd_rad: f64) -> Pose;
}

/// The simulator's drone: a kinematic point at fixed height and speed.
#[derive(Debug, Clone)]
pub struct SimMotion {
    config: FlightConfig,
    pose: Pose,
    time_s: f64,
    steps: u64,
    rng: ChaCha8Rng,
}

/// The simulator's drone (another name for [`SimMotion`]).
pub type Drone = SimMotion;

impl SimMotion {
    /// A drone at `(x, y)` with heading `yaw`, at the configured height.
    pub fn new(config: FlightConfig, x: f64, y: f64, yaw: f64) -> Result<Self> {
        config.validate()?;
        let pose = Pose::new(x, y, config.altitude_m, yaw);
        if !pose.is_finite() {
            return Err(SimError::NonFinitePose(pose));
        }
        let rng = ChaCha8Rng::seed_from_u64(config.noise_seed);
        Ok(Self {
            config,
            pose,
            time_s: 0.0,
            steps: 0,
            rng,
        })
    }

    /// A drone at the route's first waypoint, facing the second.
    pub fn at_route_start(route: &Route) -> Result<Self> {
        let w = &route.waypoints;
        let yaw = skylane_core::bearing(&w[0], &w[1]);
        Self::new(FlightConfig::for_route(route), w[0].x, w[0].y, yaw)
    }

    /// The configuration.
    pub fn config(&self) -> &FlightConfig {
        &self.config
    }

    /// Steps taken so far.
    pub fn steps(&self) -> u64 {
        self.steps
    }

    /// Puts the drone at a pose (the height is kept at the configured altitude).
    pub fn reset(&mut self, x: f64, y: f64, yaw: f64) {
        self.pose = Pose::new(x, y, self.config.altitude_m, yaw);
        self.time_s = 0.0;
        self.steps = 0;
    }
}

impl Motion for SimMotion {
    fn pose(&self) -> Pose {
        self.pose
    }

    fn time_s(&self) -> f64 {
        self.time_s
    }

    fn step(&mut self, yaw_cmd_rad: f64) -> Pose {
        let c = &self.config;
        let max = c.max_turn_per_step();
        let cmd = if yaw_cmd_rad.is_finite() {
            wrap_angle(yaw_cmd_rad).clamp(-max, max)
        } else {
            tracing::warn!("non-finite yaw command {yaw_cmd_rad}: holding heading");
            0.0
        };
        let noise = if c.heading_noise_rad > 0.0 {
            self.rng
                .random_range(-c.heading_noise_rad..=c.heading_noise_rad)
        } else {
            0.0
        };
        let yaw = wrap_angle(self.pose.yaw + cmd + noise);
        let v = heading_vector(yaw) * (c.speed_mps * c.time_step_s);
        self.pose = Pose::new(
            self.pose.x + v.x + c.wind_mps[0] * c.time_step_s,
            self.pose.y + v.y + c.wind_mps[1] * c.time_step_s,
            c.altitude_m,
            yaw,
        );
        self.time_s += c.time_step_s;
        self.steps += 1;
        self.pose
    }
}

/// The start of a flight of `route`: the first waypoint at the route's altitude, facing the
/// second; with a seed, displaced by U[-1, 1] m per axis and U[-0.1, 0.1] rad of heading
/// ([`params::RANDOM_START_POSITION_M`], [`params::RANDOM_START_HEADING_RAD`], the paper's
/// section 5), drawn from ChaCha8 seeded with it (x, then y, then heading). `eval` and the
/// drone's controller both start here, so the same seed starts both at the same pose.
pub fn start_pose(route: &Route, random_seed: Option<u64>) -> Pose {
    let w = &route.waypoints;
    let yaw = skylane_core::bearing(&w[0], &w[1]);
    let p = Pose::new(w[0].x, w[0].y, route.altitude_m, yaw);
    let Some(seed) = random_seed else {
        return p;
    };
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let d = params::RANDOM_START_POSITION_M;
    let h = params::RANDOM_START_HEADING_RAD;
    let dx = rng.random_range(-d..=d);
    let dy = rng.random_range(-d..=d);
    let dh = rng.random_range(-h..=h);
    Pose::new(p.x + dx, p.y + dy, p.z, p.yaw + dh)
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;
    use nalgebra::Point2;
    use skylane_core::{WorldKind, WorldSpec};

    fn route() -> Route {
        Route::new(
            "f",
            WorldSpec {
                kind: WorldKind::Blocks,
                seed: 1,
            },
            vec![Point2::new(0.0, 0.0), Point2::new(10.0, 0.0)],
        )
        .expect("route")
    }

    #[test]
    fn moves_along_heading_at_speed() {
        let mut d = SimMotion::at_route_start(&route()).expect("drone");
        assert_relative_eq!(d.pose().yaw, std::f64::consts::FRAC_PI_2);
        let p = d.step(0.0);
        assert_relative_eq!(
            p.x,
            params::SPEED_MPS * params::TIME_STEP_S,
            epsilon = 1e-12
        );
        assert_relative_eq!(p.y, 0.0, epsilon = 1e-12);
        assert_relative_eq!(p.z, params::ALTITUDE_M);
        assert_relative_eq!(d.time_s(), params::TIME_STEP_S);
    }

    #[test]
    fn yaw_is_clamped_and_nan_holds() {
        let mut d = SimMotion::new(FlightConfig::for_route(&route()), 0.0, 0.0, 0.0).expect("d");
        let max = params::MAX_YAW_RATE_RAD_S * params::TIME_STEP_S;
        assert_relative_eq!(d.step(3.0).yaw, max, epsilon = 1e-12);
        assert_relative_eq!(d.step(-0.01).yaw, max - 0.01, epsilon = 1e-12);
        let before = d.pose().yaw;
        assert_relative_eq!(d.step(f64::NAN).yaw, before, epsilon = 1e-12);
        assert!(d.pose().is_finite());
    }

    #[test]
    fn wind_and_noise_are_seeded() {
        let mut c = FlightConfig::for_route(&route());
        c.wind_mps = [0.0, 0.4];
        c.heading_noise_rad = 0.05;
        c.noise_seed = 9;
        let run = |c: &FlightConfig| {
            let mut d = SimMotion::new(c.clone(), 0.0, 0.0, 0.0).expect("d");
            (0..20).map(|_| d.step(0.0)).last().expect("poses")
        };
        let a = run(&c);
        assert_eq!(a, run(&c));
        c.noise_seed = 10;
        assert_ne!(a, run(&c));
        assert!(a.y > 20.0 * 0.25 * 1.2, "wind pushes north: {a:?}");
        c.time_step_s = 0.0;
        assert!(SimMotion::new(c, 0.0, 0.0, 0.0).is_err());
    }
}
