//! # skylane-core
//!
//! The shared vocabulary of skylane. Every other crate reads routes, poses, labels and
//! metrics from here, so that the simulator that makes the training labels, the evaluator
//! that scores a closed-loop flight, and the fleet's telemetry service that scores flights
//! online all agree to the last bit.
//!
//! Data flow:
//! ```text
//! fleet-config/routes/*.toml ──▶ Route (validated) ──▶ sim: label every frame (label.rs)
//!                                       │
//!                                       └──▶ metrics: length, SAC (route difficulty)
//! flown positions ──▶ metrics::OnlineMetrics (one position at a time) ──▶ MWMD, MCTD, completion
//! ```
//!
//! Conventions (kept in [`geometry`]): the world frame has x east, y north, z up, in metres.
//! A heading (yaw) is measured as in the paper, from the y-axis: 0 faces +y, and it grows
//! clockwise, so π/2 faces +x. All angles are radians and wrapped to (-π, π].

pub mod error;
pub mod geometry;
pub mod keys;
pub mod label;
pub mod metrics;
pub mod params;
pub mod process;
pub mod rollout;
pub mod route;
pub mod wire;

pub use error::RouteError;
pub use geometry::{bearing, heading_vector, wrap_angle, Pose};
pub use label::{relative_yaw, WaypointTracker};
pub use metrics::{
    mctd, mean_xtd, mwmd, nearest_leg_distance, paper_cross_track, route_length,
    sum_of_angle_change, Completion, CompletionParams, FlightMetrics, OnlineMetrics,
};
pub use route::{default_routes_dir, valid_name as valid_route_name, Route, WorldKind, WorldSpec};
