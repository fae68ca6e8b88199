//! skylane's ground-side fleet telemetry.
//!
//! Data flow: every drone publishes a [`skylane_core::wire::TelemetrySample`] per step on
//! `skylane/telemetry/<drone>`, a camera thumbnail about once a second on
//! `skylane/thumbnail/<drone>`, and holds a liveliness token. The [`service`] subscribes to
//! all of them; its [`service::Aggregator`] keeps a [`flight::FlightTracker`] per flight
//! (online MCTD/MWMD against the route via core's `OnlineMetrics`, sequence gaps,
//! duplicates and late arrivals, the flown path, the models run) and builds the
//! [`report::FleetReport`] (per flight, drone, route and fleet), which the service saves to
//! its state folder and answers on `keys::TELEMETRY_REPORT`. `skylane fleet report` fetches
//! it and writes JSON, Markdown and a PNG per route ([`report::write_report`]).
//!
//! The live view reads the same aggregator ten times a second ([`live`]: each flight's
//! figures as in the report, trails, alerts, the report's totals) and serves it to
//! operators as a web page ([`http`], `--http`, default `127.0.0.1:8080`) and to Foxglove
//! over its WebSocket protocol ([`foxfeed`], `--foxglove`, default `127.0.0.1:8765`), with
//! the latest camera thumbnails ([`thumbs`]). Its numbers are in [`defaults`].
//! [`simulate`] is a stand-in fleet publishing the same samples, for tests and benchmarks.
//! [`cli`] is the `skylane-telemetry` command line (also run by `skylane service telemetry`).

// The command line names this crate as its binaries do.
extern crate self as skylane_telemetry;

pub mod cli;
pub mod defaults;
pub mod fair;
pub mod flight;
pub mod foxfeed;
pub mod http;
pub mod live;
pub mod query;
pub mod report;
pub mod service;
pub mod simulate;
pub mod store;
pub mod thumbs;
pub mod upload;

pub use report::FleetReport;
pub use service::{Aggregator, LiveConfig, TelemetryConfig};
