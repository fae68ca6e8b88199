//! # skylane-flight
//!
//! The one flight loop of skylane, and everything every flight shares: the airframe
//! interfaces, the simulator behind them, and the MCAP flight log.
//!
//! ```text
//!   Pilot::decide ──capture──▶ Camera          (eval: a model/oracle/dead reckoning in-process;
//!        │                                       drone: frame → iceoryx2 → inference → command)
//!        ▼ Action (fly yaw | hover | land | stop)
//!   Motion::step/hover/descend ──▶ Moved { pose, contact, landed }   (sim: swept collisions)
//!        ▼
//!   OnlineMetrics (MWMD, MCTD, XTD, waypoints in order, drift, time) ──▶ outcome
//!        ▼
//!   FlightLogWriter (/flight/info, /drone/pose, /drone/command, /drone/telemetry, /camera/image)
//!   Observer::on_step (the drone publishes the step's TelemetrySample over Zenoh)
//! ```
//!
//! [`fly()`] is the loop; [`platform`] the [`Camera`]/[`Motion`] traits a real airframe
//! implements; [`sim`] the built-in simulator behind them; [`log`] the crash-tolerant flight
//! log, one layout for `skylane eval` and for drones.

pub mod fly;
pub mod log;
pub mod platform;
pub mod sim;

pub use fly::{
    fly, Action, Decision, Ended, FlightError, FlightPlan, FlightSummary, NoObserver, Observer,
    Pilot, PilotError, Received, StepContext, StepRecord,
};
pub use log::{
    read_flight_log, unix_ns, FlightInfo, FlightLog, FlightLogConfig, FlightLogError,
    FlightLogWriter,
};
pub use platform::{Camera, Contact, Motion, Moved, PlatformError};
pub use sim::{SimCamera, SimFlight, Start};
