//! Pilots: what turns an observation into a yaw command.
//!
//! Only the baselines read the true pose; the [`ModelPilot`] sees the camera frame alone,
//! as the drone's inference service does.

use crate::EvalError;
use image::RgbImage;
use nalgebra::Point2;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use skylane_core::{heading_vector, Pose, Route, WaypointTracker};
use std::sync::Arc;

/// Gyro bias of the dead-reckoning baseline: each flight draws a constant bias from
/// U[-b, b] degrees per second (a consumer MEMS gyro after start-up calibration drifts by
/// a few degrees per minute).
pub const DEAD_RECKONING_GYRO_BIAS_DEG_S: f64 = 0.1;

/// What a pilot is given each step.
pub struct Observation<'a> {
    /// The camera frame (absent for pilots that do not need one).
    pub frame: Option<&'a RgbImage>,
    /// The true pose: ground truth, read only by the oracle.
    pub true_pose: &'a Pose,
    /// Time step, seconds.
    pub dt_s: f64,
    /// Distance flown per step, metres.
    pub step_m: f64,
    /// The largest turn the airframe makes in one step, radians.
    pub max_turn_rad: f64,
}

/// Something that flies the drone.
pub trait Pilot {
    /// Short name for reports ("model", "oracle", "dead-reckoning").
    fn name(&self) -> &str;
    /// Whether [`Observation::frame`] must be rendered.
    fn needs_frame(&self) -> bool;
    /// Starts a new flight; `believed_start` is where the flight is supposed to start (the
    /// route's nominal start, whatever the actual random start is).
    fn reset(&mut self, believed_start: &Pose, flight_seed: u64);
    /// The yaw command (relative yaw to turn by, radians) for this step.
    fn command(&mut self, obs: &Observation<'_>) -> Result<f64, EvalError>;
}

/// Steers with the true pose: relative yaw to the next waypoint by the core crate's rule.
pub struct OraclePilot {
    waypoints: Vec<Point2<f64>>,
    tracker: WaypointTracker,
}

impl OraclePilot {
    /// An oracle for a route.
    pub fn new(route: &Route) -> Self {
        Self {
            waypoints: route.waypoints.clone(),
            tracker: WaypointTracker::default(),
        }
    }
}

impl Pilot for OraclePilot {
    fn name(&self) -> &str {
        "oracle"
    }
    fn needs_frame(&self) -> bool {
        false
    }
    fn reset(&mut self, _believed_start: &Pose, _seed: u64) {
        self.tracker = WaypointTracker::default();
    }
    fn command(&mut self, obs: &Observation<'_>) -> Result<f64, EvalError> {
        Ok(self.tracker.label(&self.waypoints, obs.true_pose))
    }
}

/// Dead reckoning: believes it is where its commands and speed would have taken it from
/// the nominal start, while its heading drifts by an unsensed gyro bias.
pub struct DeadReckoningPilot {
    waypoints: Vec<Point2<f64>>,
    tracker: WaypointTracker,
    belief: Pose,
    bias_rad_s: f64,
    max_bias_deg_s: f64,
}

impl DeadReckoningPilot {
    /// A dead-reckoning pilot for a route with the default gyro bias bound.
    pub fn new(route: &Route) -> Self {
        Self::with_bias(route, DEAD_RECKONING_GYRO_BIAS_DEG_S)
    }

    /// ... with a gyro bias bound of `max_bias_deg_s` degrees per second.
    pub fn with_bias(route: &Route, max_bias_deg_s: f64) -> Self {
        Self {
            waypoints: route.waypoints.clone(),
            tracker: WaypointTracker::default(),
            belief: Pose::new(0.0, 0.0, 0.0, 0.0),
            bias_rad_s: 0.0,
            max_bias_deg_s,
        }
    }
}

impl Pilot for DeadReckoningPilot {
    fn name(&self) -> &str {
        "dead-reckoning"
    }
    fn needs_frame(&self) -> bool {
        false
    }
    fn reset(&mut self, believed_start: &Pose, seed: u64) {
        self.tracker = WaypointTracker::default();
        self.belief = *believed_start;
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0xD5AD_0000);
        let b = self.max_bias_deg_s.abs();
        self.bias_rad_s = if b > 0.0 {
            rng.random_range(-b..=b).to_radians()
        } else {
            0.0
        };
    }
    fn command(&mut self, obs: &Observation<'_>) -> Result<f64, EvalError> {
        let cmd = self.tracker.label(&self.waypoints, &self.belief);
        // The belief moves as commanded (the simulator's clamp included, so the belief is
        // as good as a perfect odometer)...
        let applied = cmd.clamp(-obs.max_turn_rad, obs.max_turn_rad);
        let yaw = self.belief.yaw + applied;
        let v = heading_vector(yaw) * obs.step_m;
        self.belief = Pose::new(self.belief.x + v.x, self.belief.y + v.y, self.belief.z, yaw);
        // ... while the real airframe also turns by the gyro's bias, unsensed.
        Ok(cmd + self.bias_rad_s * obs.dt_s)
    }
}

/// Steers from the camera frame alone with a trained model.
pub struct ModelPilot {
    policy: skylane_models::Policy,
}

impl ModelPilot {
    /// A pilot flying `model`.
    pub fn new(model: Arc<skylane_models::Model>) -> Self {
        Self {
            policy: skylane_models::Policy::new(model),
        }
    }
}

impl Pilot for ModelPilot {
    fn name(&self) -> &str {
        "model"
    }
    fn needs_frame(&self) -> bool {
        true
    }
    fn reset(&mut self, _believed_start: &Pose, _seed: u64) {
        self.policy.reset();
    }
    fn command(&mut self, obs: &Observation<'_>) -> Result<f64, EvalError> {
        let frame = obs
            .frame
            .ok_or_else(|| EvalError::Config("the model pilot needs a camera frame".into()))?;
        Ok(self.policy.step(frame)?)
    }
}
