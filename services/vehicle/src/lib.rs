//! # skylane-vehicle
//!
//! The built-in simulator as a MAVLink vehicle: `skylane sim vehicle --mavlink
//! tcpin:127.0.0.1:5760` flies the route's world behind MAVLink the way ArduCopter's GUIDED
//! mode does, so a companion computer's code (skylane's own MAVLink platform, pymavlink,
//! MAVProxy) can be tested where no ArduPilot SITL can be installed.
//!
//! ```text
//!   TCP clients ──MAVLink──▶ server (one reader thread per client)
//!                               │ COMMAND_LONG / SET_MODE / SET_POSITION_TARGET_LOCAL_NED
//!                               ▼
//!                            Copter (the rules, rules.rs) ── advance(t): velocity, yaw slew,
//!                               │                            take-off climb, land descent,
//!                               │                            swept collisions (skylane_sim)
//!                               ├──▶ HEARTBEAT, SYS_STATUS (1 Hz), LOCAL_POSITION_NED,
//!                               │    ATTITUDE, GLOBAL_POSITION_INT (telemetry rate),
//!                               │    COMMAND_ACK, STATUSTEXT
//!                               └──▶ camera thread: render at the pose ──▶ RTP/UDP (GStreamer)
//! ```
//!
//! What follows ArduCopter, with the source it was checked against, is in [`rules`].

pub mod cli;
pub mod defaults;
pub mod rules;
pub mod server;

pub use rules::{Copter, CopterConfig, Mode, Reply};
