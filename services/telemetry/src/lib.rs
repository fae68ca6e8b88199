//! skylane's ground-side fleet telemetry.
//!
//! Data flow: every drone publishes a [`skylane_core::wire::TelemetrySample`] per step on
//! `skylane/telemetry/<drone>` and holds a liveliness token. The [`service`] subscribes to
//! all of them; its [`service::Aggregator`] keeps a [`flight::FlightTracker`] per flight
//! (online MCTD/MWMD against the route via core's `OnlineMetrics`, sequence gaps,
//! duplicates and late arrivals, the flown path, the models run) and builds the
//! [`report::FleetReport`] (per flight, drone, route and fleet), which the service saves to
//! its state folder and answers on `keys::TELEMETRY_REPORT`. `skylane fleet report` fetches
//! it and writes JSON, Markdown and a PNG per route ([`report::write_report`]).
//! [`simulate`] is a stand-in fleet publishing the same samples, for tests and benchmarks.
//! [`cli`] is the `skylane-telemetry` command line (also run by `skylane service telemetry`).

// The command line names this crate as its binaries do.
extern crate self as skylane_telemetry;

pub mod cli;
pub mod defaults;
pub mod flight;
pub mod report;
pub mod service;
pub mod simulate;

pub use report::FleetReport;
pub use service::{Aggregator, TelemetryConfig};
