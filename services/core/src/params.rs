//! Every number that defines skylane's behaviour, named, in one place, with the paper's
//! value as the default (Amer et al., sections 3.1–3.3 and 4). Crates read these constants
//! or the config structs built from them; nothing else hard-codes a height, a speed, a noise
//! range or a learning rate.

/// Flight height above the ground, metres (paper 3.2: "a fixed drone height of 5 meters").
pub const ALTITUDE_M: f64 = 5.0;
/// Forward speed, metres per second (paper 3.2: "velocity of 1 m/s").
pub const SPEED_MPS: f64 = 1.0;
/// Simulation time step, seconds. 0.25 s at 1 m/s gives about Table 1's image density.
pub const TIME_STEP_S: f64 = 0.25;
/// Largest yaw rate the airframe applies, radians per second (a step's command is clamped
/// to `MAX_YAW_RATE_RAD_S * TIME_STEP_S`).
pub const MAX_YAW_RATE_RAD_S: f64 = 1.0;

/// Radius of the sphere the simulator tests against the world's objects and ground each
/// step, metres (a small quadcopter's body and propellers).
pub const DRONE_BODY_RADIUS_M: f64 = 0.3;

/// A failsafe (no usable command) that lasts longer than this lands the drone, seconds.
pub const FAILSAFE_LAND_AFTER_S: f64 = 10.0;
/// Descent rate of a failsafe landing, metres per second.
pub const LANDING_DESCENT_MPS: f64 = 1.0;

/// Envelope paths per route besides the optimal one (paper 4 / Table 1: "16 jittered paths").
pub const ENVELOPE_AUX_PATHS: usize = 16;
/// Envelope waypoint jitter, metres, per axis: U[-1, 1] (paper 3.3).
pub const ENVELOPE_POSITION_JITTER_M: f64 = 1.0;
/// Envelope heading jitter, radians: U[-0.1, 0.1] (paper 3.3).
pub const ENVELOPE_HEADING_JITTER_RAD: f64 = 0.1;
/// Random-start displacement for closed-loop evaluation, metres per axis (paper 5).
pub const RANDOM_START_POSITION_M: f64 = 1.0;
/// Random-start heading perturbation for closed-loop evaluation, radians (paper 5).
pub const RANDOM_START_HEADING_RAD: f64 = 0.1;

/// Camera image width, pixels (paper 4: "512x288 pixels").
pub const IMAGE_WIDTH: u32 = 512;
/// Camera image height, pixels (paper 4).
pub const IMAGE_HEIGHT: u32 = 288;
/// Camera horizontal field of view, degrees (AirSim's default).
pub const CAMERA_HFOV_DEG: f64 = 90.0;

/// Adam learning rate (paper 3.1).
pub const LEARNING_RATE: f64 = 1e-4;
/// Mini-batch size (paper 3.1).
pub const BATCH_SIZE: usize = 64;
/// Training epochs (paper 3.1).
pub const EPOCHS: usize = 100;
/// The learning rate is halved every this many epochs (paper 3.1).
pub const LR_HALVE_EVERY_EPOCHS: usize = 25;

/// A waypoint counts as reached (the label moves on to the next one) when the drone comes
/// this close to it, metres. See [`crate::label::WaypointTracker`] for the whole rule.
pub const WAYPOINT_ADVANCE_RADIUS_M: f64 = 1.0;
/// Completion: the flight must come this close to the last waypoint, metres; it is judged
/// complete at its closest approach inside this radius.
pub const GOAL_RADIUS_M: f64 = 2.0;
/// Completion: the flight must pass every other waypoint, in order, this close, metres.
pub const WAYPOINT_PASS_RADIUS_M: f64 = 2.0;
/// Completion: the flight fails when its distance to the nearest leg exceeds this, metres.
pub const MAX_CROSS_TRACK_M: f64 = 10.0;
/// Completion: the time limit is this factor times the nominal flight time
/// (route length / speed) ...
pub const TIME_LIMIT_FACTOR: f64 = 2.0;
/// ... plus this slack, seconds.
pub const TIME_LIMIT_SLACK_S: f64 = 30.0;

/// The simulator's Blocks world extends this far beyond the route's bounding box, metres
/// (its outline on the operator's map: [`crate::Route::world_bounds`]).
pub const BLOCKS_WORLD_MARGIN_M: f64 = 200.0;
/// The simulator's Landscape world extends this far beyond the route's bounding box, metres.
pub const LANDSCAPE_WORLD_MARGIN_M: f64 = 450.0;
