//! # skylane-controller
//!
//! The drone's controller process. It owns the airframe — a [`Camera`] and a [`Motion`],
//! implemented by the built-in simulator ([`skylane_flight::sim`]), or an autopilot over
//! MAVLink ([`skylane_autopilot`]) and a camera from GStreamer ([`skylane_camera`]) — and flies a route in the one flight loop of [`skylane_flight`], with the yaw
//! commands the inference process computes from its frames:
//!
//! ```text
//!   Camera::capture ──▶ iceoryx2 frames (zero-copy loan) ──▶ inference process
//!                                                                │
//!   Motion::step(yaw) ◀── iceoryx2 commands ◀── YawCommand ◀─────┘
//!        │                (ShmPilot: lock-step or real-time clock, failsafe, landing)
//!        ├──▶ FlightLogWriter  (MCAP: /flight/info, /drone/pose, /drone/command, /drone/telemetry, /camera/image)
//!        ├──▶ TelemetryLink    (Zenoh: skylane/telemetry/<id>, liveliness skylane/alive/drone/<id>)
//!        └──▶ Thumbnails       (1 Hz: frame → thumbnail thread → JPEG → skylane/thumbnail/<id>)
//! ```
//!
//! [`control`] is the pilot and [`fly`]; [`telemetry`] the Zenoh side with its bounded
//! in-order buffer; [`thumbnail`] the camera thumbnails for the operator's dashboard; [`cli`]
//! the `skylane-controller` command line (also run by `skylane service controller`).

// The command line names this crate as its binaries do.
extern crate self as skylane_controller;

pub mod airframe;
pub mod cli;
pub mod control;
pub mod telemetry;
pub mod thumbnail;

pub use control::{
    fly, fly_guarded, wait_ready, Channels, ClockMode, ControlError, ControllerConfig,
    FailsafeConfig, FlightSummary, NotReady, PlatformGuard, Ready, ShmPilot, Sinks,
};
pub use skylane_flight::{Camera, Motion, PlatformError};
pub use telemetry::{TelemetryConfig, TelemetryLink, TelemetryStats, ThumbnailSlot};
pub use thumbnail::{ThumbnailConfig, Thumbnails};
