//! Every number that bounds what the telemetry service keeps in memory and how fast a drone
//! may send (rates, not lifetime caps: history goes to the database, [`crate::store`]), and every number that defines
//! the live view's behaviour (the dashboard, its alerts and the Foxglove feed), named, in one
//! place. A sender the ground does not trust (a drone with a bug, or a stolen certificate)
//! can use at most its own share: samples past a limit are dropped and counted in the report
//! ([`crate::report::Dropped`]), never silently. The flight and model figures themselves come
//! from `skylane_core::params` and the fleet report.

use std::time::Duration;

/// Default interval between two checkpoints of the flights in progress (their new samples
/// and figures go to the database): a SIGKILL loses at most this much of a flight in
/// progress, which the drone's resend then fills. Ended flights are written when they end.
pub const CHECKPOINT_INTERVAL: Duration = Duration::from_secs(1);
/// How long a flight the ground judged completed from its positions waits for the drone's
/// final sample before the ground closes it anyway (a drone that went silent, or one that
/// never marks its last sample). A skylane drone marks the sample on which it judges the
/// flight over (it judges with the same rules), so it normally closes at once; the wait
/// covers that sample lost and put again: the drone's closing receipt rounds
/// (`skylane_zenoh::receipt`, 3 x 1 s) and one resend round ([`RESEND_RETRY`]), with room.
/// Until then the flight is not an ended flight: no row, not in the rollout gate's figures,
/// so a crash the drone claims on its last sample is never read as completed.
pub const FLIGHT_CLOSE_GRACE: Duration = Duration::from_secs(10);
/// An ended flight (the ground closed it: see [`FLIGHT_CLOSE_GRACE`]) stays in memory
/// until no sample of it came for this long, then goes to the database: the drone's
/// closing receipt exchange and resends arrive meanwhile.
pub const FLUSH_QUIET: Duration = Duration::from_secs(3);
/// A flight not heard from for this long is written to the database as it stands (its
/// outcome as judged, `in_progress` when the judge never ended it) and leaves memory: a
/// drone keeps its samples for 600 s (`RESEND_WINDOW`), so nothing more can come.
pub const STALE_FLIGHT: Duration = Duration::from_secs(900);
/// Ended flights waiting for the database (it is away, or behind); beyond, further ended
/// flights stay in memory (counted, `db_backlog_full`) until there is room again.
pub const WRITE_QUEUE: usize = 100_000;
/// Ended flights written in one transaction (more per commit: fewer fsyncs).
pub const WRITE_BATCH: usize = 2_000;
/// Rows per multi-row statement of a checkpoint (the flights in progress are written in
/// one `INSERT ... VALUES (...), (...)` per this many, not one statement each): five
/// parameters a row, so 5,000 parameters a statement, well under SQLite's 32,766 and
/// PostgreSQL's 65,535 bind parameters.
pub const CHECKPOINT_ROWS_PER_STATEMENT: usize = 1_000;
/// Wait between two tries of a database that failed (reconnect, rewrite the batch).
pub const DB_RETRY: Duration = Duration::from_secs(2);
/// How long an SQLite statement waits for a lock another process holds before it fails.
pub const DB_BUSY_TIMEOUT: Duration = Duration::from_secs(5);
/// File name of the embedded database in the telemetry state folder.
pub const DB_FILE: &str = "flights.sqlite";
/// Flown paths are kept this long after their flight ended, then pruned (the flight's row,
/// its figures, is kept forever).
pub const PATH_RETENTION: Duration = Duration::from_secs(90 * 24 * 3600);
/// How often the service prunes paths past [`PATH_RETENTION`].
pub const PRUNE_EVERY: Duration = Duration::from_secs(3600);
/// Most flights (with their paths) one fleet report carries; a report asked for more says
/// so (`truncated`) and keeps the newest. Filters (`--since`, `--route`, ...) narrow it.
pub const MAX_REPORT_FLIGHTS: usize = 100_000;
/// Most flown paths one fleet report carries (the newest flights'); the others' rows come
/// without their path.
pub const MAX_REPORT_PATHS: usize = 5_000;

// Fair ingest: rates per drone, not lifetime caps.

/// Samples per second one drone may put, sustained: 40, ten times a drone's 4 Hz control
/// rate (`skylane_core::params` STEP_HZ), so a drone's resends after a dropout fit too.
pub const SAMPLE_RATE_PER_DRONE: f64 = 40.0;
/// Samples one drone may put at once above its rate (a whole resend of 2,000 samples, 500 s
/// of flight at 4 Hz, goes through at once).
pub const SAMPLE_BURST_PER_DRONE: f64 = 2_000.0;
/// New flights one drone may start per hour, sustained (one every 30 s).
pub const FLIGHTS_PER_HOUR_PER_DRONE: f64 = 120.0;
/// New flights one drone may start at once above its rate.
pub const FLIGHT_BURST_PER_DRONE: f64 = 20.0;
/// Samples waiting per drone ahead of the shared ingest queue are bounded by its bucket;
/// this many drones' buckets are kept (a new drone past it shares one bucket, the
/// router's ACL admits only the fleet's drones).
pub const MAX_RATE_BUCKETS: usize = 2 * MAX_DRONES;
/// Drones tracked (by telemetry or liveliness); samples of further drone ids are dropped.
/// The router's access control admits only the fleet's drones; this bounds a router
/// without it. 16,384: room for the 10,000-drone goal (4 Hz each) with margin. What a
/// tracked drone costs is small beside its flight in progress (a map entry, a flight-rate
/// bucket, and two sample-rate buckets' room in `MAX_RATE_BUCKETS`); the soak's RSS per
/// drone in flight is in services/telemetry/BENCHMARK.md.
pub const MAX_DRONES: usize = 16_384;
/// Flights in progress per drone (a drone flies one at a time; a few overlap while one
/// ends): samples of further concurrent flights are dropped (counted). Ended flights leave
/// memory for the database, so this bounds memory, never history.
pub const MAX_LIVE_FLIGHTS_PER_DRONE: usize = 16;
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

// Asking drones for what the ground missed (`skylane_core::wire::ResendRequest`).

/// How often the service looks for flights with missing samples to ask their drone for.
pub const RESEND_CHECK: Duration = Duration::from_secs(1);
/// A flight's drone is asked again for what is still missing at most this often (the
/// samples asked for are on their way meanwhile; asking sooner would make duplicates).
pub const RESEND_RETRY: Duration = Duration::from_secs(3);
/// Most resend requests per flight; what is still missing after them stays missing.
pub const MAX_RESEND_ASKS: u32 = 10;
/// A flight is asked for only while its samples keep coming: its newest arrived within
/// this. A drone keeps its sent samples for 600 s of flight
/// (`skylane_controller::telemetry::RESEND_WINDOW`); a flight long over is not asked for.
pub const RESEND_FRESH: Duration = Duration::from_secs(120);

// The live view.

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

/// A flight counts toward a model version's live figures (the rollout gate's) when the
/// model it ended on flew it from within this share of its samples.
pub const VERSION_TAKEOVER_SHARE: f64 = 0.1;

// Who may open the live view (issue 30): the Foxglove feed's door and the dashboard's
// sessions and connections.

/// Most Foxglove clients served at once; one more is answered 503 before the upgrade. An
/// operator opens a few panels' worth of connections; each client costs a copy of every
/// message it subscribes to (up to [`FOXGLOVE_BACKLOG`] queued).
pub const FOXGLOVE_MAX_CLIENTS: usize = 8;
/// Connections to the Foxglove feed still sending their upgrade request; more are closed at
/// once (a slow or idle opener cannot hold the door).
pub const FOXGLOVE_MAX_PENDING: usize = 32;
/// A Foxglove client must have sent its whole upgrade request within this; it is closed
/// otherwise.
pub const FOXGLOVE_HANDSHAKE_TIMEOUT: Duration = Duration::from_secs(5);
/// Longest upgrade request (request line and headers) the feed reads, bytes; a browser's is
/// under 2 KiB.
pub const FOXGLOVE_MAX_REQUEST_HEAD: usize = 8 * 1024;
/// The origins whose pages may open the Foxglove feed besides native clients (which send no
/// `Origin`): Foxglove's web app (`https://app.foxglove.dev`, the address the `foxglove`
/// SDK's own app links open) and its former address (`https://studio.foxglove.dev`). Any
/// other page's WebSocket — the browser always names the page's origin in the upgrade — is
/// refused with 403. Add more with `--foxglove-origin`.
pub const FOXGLOVE_ORIGINS: &[&str] = &["https://app.foxglove.dev", "https://studio.foxglove.dev"];

/// How long a dashboard session lasts: the token, presented once, exchanges for a random
/// session id in a cookie that expires after this (an operator's shift); then the token is
/// asked for again.
pub const HTTP_SESSION_TTL: Duration = Duration::from_secs(12 * 3600);
/// Dashboard sessions kept at once; past it the oldest is forgotten (its page asks for the
/// token again). Bounds what repeated logins can make the service hold.
pub const HTTP_MAX_SESSIONS: usize = 1024;
/// Random bytes of a session id (hex in the cookie): 256 bits, never guessed.
pub const HTTP_SESSION_ID_BYTES: usize = 32;
/// Most dashboard connections open at once (pages' event streams, their assets, API
/// clients); one more is closed at once. Above [`MAX_EVENT_CLIENTS`] so that pages at their
/// limit still load their assets.
pub const HTTP_MAX_CONNECTIONS: usize = 128;
/// A dashboard connection must have sent a request's headers within this (from its opening,
/// or from the end of its previous request); a slow sender is closed.
pub const HTTP_HEADER_TIMEOUT: Duration = Duration::from_secs(10);
/// A TLS handshake of the dashboard (`--http-tls`) must end within this.
pub const HTTP_TLS_HANDSHAKE_TIMEOUT: Duration = Duration::from_secs(10);
/// Days of daily trend the dashboard's history panel shows (per route and model version).
pub const HISTORY_PANEL_DAYS: u64 = 30;
/// Most ended flights the history panel reads for its trend (a month of a large fleet is
/// more: the panel then says it is cut, and `skylane fleet report --trend day` has them all).
pub const HISTORY_PANEL_FLIGHTS: usize = 20_000;
/// Recent ended flights the history panel lists.
pub const HISTORY_PANEL_RECENT: usize = 20;
/// How long one reading of the history panel serves every dashboard that asks: with many
/// viewers polling, the database is read once per this period, not once per viewer (the
/// dashboard polls every 10 s).
pub const HISTORY_PANEL_FRESH: std::time::Duration = std::time::Duration::from_secs(5);

/// Most flight-log uploads one drone may have in progress on the ground at once (each a
/// part file as large as its log): a drone cannot fill the ground's disk with offers it
/// never finishes.
pub const MAX_PENDING_UPLOADS_PER_DRONE: usize = 4;
/// Upload queries waiting for the upload thread; beyond, a query is dropped unanswered
/// and the drone asks again after its retry pause (`skylane_zenoh::defaults`).
pub const UPLOAD_QUEUE: usize = 64;
