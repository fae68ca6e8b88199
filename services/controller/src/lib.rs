//! # skylane-controller
//!
//! The drone's controller process. It owns the airframe — a [`Camera`] and a [`Motion`],
//! implemented by the built-in simulator and, later, by a real airframe — and flies a route
//! with the yaw commands the inference process computes from its frames:
//!
//! ```text
//!   Camera::capture ──▶ iceoryx2 frames (zero-copy loan) ──▶ inference process
//!                                                                │
//!   Motion::step(yaw) ◀── iceoryx2 commands ◀── YawCommand ◀─────┘
//!        │
//!        ├──▶ FlightLogWriter  (MCAP: /drone/pose, /drone/command, /drone/telemetry, /camera/image)
//!        └──▶ TelemetryLink    (Zenoh: skylane/telemetry/<id>, liveliness skylane/alive/drone/<id>)
//! ```
//!
//! [`control::fly`] is the loop (lock-step or real-time clock, failsafe); [`telemetry`] the
//! Zenoh side with its bounded in-order buffer; [`flight_log`] the crash-tolerant MCAP log;
//! [`sim_platform`] the simulator behind the airframe interfaces.

pub mod control;
pub mod flight_log;
pub mod platform;
pub mod sim_platform;
pub mod telemetry;

pub use control::{
    fly, Channels, ClockMode, ControlError, ControllerConfig, FailsafeConfig, FlightSummary,
    Outcome, Sinks,
};
pub use flight_log::{read_flight_log, FlightInfo, FlightLog, FlightLogConfig, FlightLogWriter};
pub use platform::{Camera, Motion, PlatformError};
pub use skylane_shm::unix_ns;
pub use telemetry::{zenoh_config, TelemetryConfig, TelemetryLink, TelemetryStats};
