//! Every number that bounds what the telemetry service keeps, in one place. A sender the
//! ground does not trust (a drone with a bug, or a stolen certificate) can use at most
//! its own share: samples past a limit are dropped and counted in the report
//! ([`crate::report::Dropped`]), never silently.

use std::time::Duration;

/// Default interval between two state saves.
pub const SNAPSHOT_INTERVAL: Duration = Duration::from_secs(1);
/// Drones tracked (by telemetry or liveliness); samples of further drone ids are dropped.
/// The router's access control admits only the fleet's drones; this bounds a router
/// without it.
pub const MAX_DRONES: usize = 4096;
/// Flights tracked per drone; samples of a drone's further flights are dropped.
pub const MAX_FLIGHTS_PER_DRONE: usize = 256;
/// Samples kept per drone over all its flights (its flown paths): 2,000,000 is about 140 h
/// of flight at 4 steps/s, 48 MB of path.
pub const MAX_SAMPLES_PER_DRONE: u64 = 2_000_000;
/// Gaps (missing sequence ranges) tracked per flight; beyond, a new gap merges into the
/// last one (the loss is still counted, never less than it was).
pub const MAX_GAP_RANGES: usize = 4096;
/// Largest jump of a flight's sequence number past the next expected one. A drone's buffer
/// holds 8,000 samples; a jump of ten million is not a gap but a broken sender, refused
/// before it turns the missing count into nonsense.
pub const MAX_SEQ_JUMP: u64 = 10_000_000;
/// Route names remembered as unknown (each new one costs a file lookup once).
pub const MAX_UNKNOWN_ROUTES: usize = 1024;
/// Samples and liveliness changes waiting for the ingest thread; beyond, they are dropped
/// and counted (`overload`), so Zenoh's threads never wait on the aggregator.
pub const INGEST_QUEUE: usize = 65_536;
