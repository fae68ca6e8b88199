//! # skylane-fleet
//!
//! How skylane runs its processes: one [`supervisor::Supervisor`] (children restarted with
//! backoff, stopped with a signal then a kill) behind `skylane drone` ([`drone`]: the
//! inference restarted while the controller flies on; [`drone_args`]: its flags and its two
//! processes' command lines), `skylane fleet up` and `skylane
//! demo` ([`local`]: router, registry, telemetry, drones), and the certificates and the
//! router configuration such a fleet needs ([`certs`]); and the one headless Chromium
//! launch ([`browser`]).
//!
//! ```text
//!  skylane fleet up / demo ──▶ Supervisor ─┬─▶ skylane router --config router.json5 (restarted)
//!                                          ├─▶ skylane service registry serve  (restarted)
//!                                          ├─▶ skylane service telemetry serve (restarted)
//!                                          └─▶ skylane drone --id … (once each)
//!  skylane drone ──────────▶ Supervisor ─┬─▶ skylane service inference … (restarted)
//!                                        └─▶ skylane service controller … (the flight)
//! ```
//!
//! Every child is the `skylane` executable itself (`std::env::current_exe`) running a
//! subcommand that calls the same library entry points as the stand-alone service binaries
//! (kept for systemd), so a machine that built `skylane` has everything. [`defaults`] holds
//! the supervisor's numbers.

pub mod browser;
pub mod certs;
pub mod defaults;
pub mod drone;
pub mod drone_args;
pub mod local;
pub mod supervisor;

pub use supervisor::{Backoff, Event, Output, ProcId, ProcessSpec, Restart, Supervisor};
