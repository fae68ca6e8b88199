//! # skylane-autopilot
//!
//! The airframe over MAVLink: a companion computer's link to an autopilot (ArduPilot in
//! GUIDED, PX4 in offboard) behind the flight crate's [`skylane_flight::Motion`] trait.
//!
//! ```text
//!   Endpoint (udpin:… | tcp:HOST:PORT | serial:/dev/ttyACM0:921600)
//!     └─▶ Link: reader thread (HEARTBEAT, LOCAL_POSITION_NED, ATTITUDE, GLOBAL_POSITION_INT,
//!         │     COMMAND_ACK, STATUSTEXT → LinkState), heartbeat thread (1 Hz, ours), signing
//!         └─▶ MavlinkFlight::take_off: GUIDED, arm, NAV_TAKEOFF, wait for the altitude
//!               Motion::step(yaw) ─▶ SET_POSITION_TARGET_LOCAL_NED (velocity along the heading
//!                                    at the route's speed + yaw; type mask VELOCITY_YAW_MASK)
//!               Motion::hover      ─▶ the same with velocity zero (the failsafe's hold)
//!               Motion::descend    ─▶ MAV_CMD_NAV_LAND, landed once the vehicle disarms
//!               LinkMonitor        ─▶ "autopilot link lost" (no HEARTBEAT within the limit)
//! ```
//!
//! [`link`] is the connection and its state; [`flight`] the take-off, the steps and the
//! landing; [`geo`] the pose from the autopilot's estimate in the route's frame;
//! [`defaults`] every number that defines behaviour.

pub mod defaults;
pub mod flight;
pub mod geo;
pub mod link;

pub use flight::{FlightSettings, MavlinkFlight, Pacing};
pub use geo::{GeoOrigin, PoseSource};
pub use link::{Endpoint, Link, LinkConfig, LinkMonitor};

/// Errors of the MAVLink platform.
#[derive(Debug, thiserror::Error)]
pub enum AutopilotError {
    /// The endpoint string is not one skylane knows.
    #[error("autopilot endpoint {0:?}: expected udpin:HOST:PORT, udpout:HOST:PORT, tcp:HOST:PORT (or tcpout:), tcpin:HOST:PORT or serial:DEVICE:BAUD")]
    Endpoint(String),
    /// The signing key is not 32 bytes of hex.
    #[error("MAVLink signing key: {0}")]
    SigningKey(String),
    /// The link could not be opened.
    #[error("opening {endpoint}: {source}")]
    Open {
        /// The endpoint.
        endpoint: String,
        /// Why.
        source: std::io::Error,
    },
    /// A message could not be sent.
    #[error("sending {what}: {message}")]
    Send {
        /// The message.
        what: &'static str,
        /// Why.
        message: String,
    },
    /// Nothing heard from the autopilot in time.
    #[error("no HEARTBEAT from an autopilot on {endpoint} within {seconds} s")]
    NoHeartbeat {
        /// The endpoint.
        endpoint: String,
        /// The wait.
        seconds: f64,
    },
    /// The autopilot refused or did not answer a command.
    #[error("the autopilot refused {what}: {why}")]
    Refused {
        /// The command.
        what: String,
        /// MAV_RESULT or "no COMMAND_ACK", with the autopilot's last STATUSTEXT.
        why: String,
    },
    /// A wait for the vehicle's state timed out.
    #[error("{0}")]
    Timeout(String),
}
