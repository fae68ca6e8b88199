//! Every number that defines the live view's behaviour (the dashboard, its alerts and the
//! Foxglove feed), named, in one place. The flight and model figures themselves come from
//! `skylane_core::params` and the fleet report.

use std::time::Duration;

/// Address the dashboard listens on unless told otherwise (loopback: no token needed).
pub const HTTP_ADDR: &str = "127.0.0.1:8080";
/// Address the Foxglove WebSocket feed listens on unless told otherwise (Foxglove's own
/// default port).
pub const FOXGLOVE_ADDR: &str = "127.0.0.1:8765";
/// The live view is rebuilt from the service's state this often; every page and the
/// Foxglove feed get one update per tick (so a sample reaches the page within about one
/// tick plus the page's frame).
pub const TICK: Duration = Duration::from_millis(100);
/// Alert: the drone is farther than this from the nearest leg of its route, metres.
pub const ALERT_CROSS_TRACK_M: f64 = 2.0;
/// Alert: no telemetry sample of a flight in progress for longer than this, seconds.
pub const ALERT_GAP_S: f64 = 2.0;
/// Cleared alerts kept for the page (the newest), besides every active one.
pub const ALERT_HISTORY: usize = 200;
/// A trail point closer than this to the trail's last point is not kept, metres (the page
/// draws trails; the full path stays in the fleet report and the replay).
pub const TRAIL_MIN_STEP_M: f64 = 0.2;
/// Most points kept in one flight's trail; beyond it every other point is dropped.
pub const TRAIL_MAX_POINTS: usize = 2_000;
/// Most trail points in a page's first snapshot, all flights together (each flight's trail
/// is thinned to its share).
pub const SNAPSHOT_TRAIL_BUDGET: usize = 200_000;
/// Deltas buffered for a slow page before it is sent a fresh snapshot instead.
pub const EVENT_BACKLOG: usize = 64;
/// Most pages (event streams) served at once; more get 503.
pub const MAX_EVENT_CLIENTS: usize = 32;
/// Shortest token accepted in `--http-token-file`, characters.
pub const MIN_TOKEN_LEN: usize = 16;
/// Most camera thumbnails kept (one per drone, the latest).
pub const MAX_THUMBNAIL_DRONES: usize = 10_000;
/// The routes' scene is sent again to Foxglove this often (a client that connects later
/// sees it without waiting for a change).
pub const FOXGLOVE_SCENE_EVERY: Duration = Duration::from_secs(2);
/// Outgoing messages buffered per Foxglove client before the oldest are dropped.
pub const FOXGLOVE_BACKLOG: usize = 4_096;
