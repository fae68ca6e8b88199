//! Every number and name that defines how skylane's processes use Zenoh, in one place.

use std::time::Duration;

/// How often a session retries a `connect` endpoint that is down, at first (then doubling
/// up to [`CONNECT_RETRY_MAX`]); short, so a restarted router is found again within seconds.
pub const CONNECT_RETRY_INIT: Duration = Duration::from_millis(250);
/// Longest wait between two connection attempts.
pub const CONNECT_RETRY_MAX: Duration = Duration::from_millis(2000);

/// Certificate the router presents unless told otherwise (its common name).
pub const ROUTER_ID: &str = "skylane-router";
/// Certificate the registry service presents unless told otherwise.
pub const REGISTRY_ID: &str = "skylane-registry";
/// Certificate the telemetry service presents unless told otherwise.
pub const TELEMETRY_ID: &str = "skylane-telemetry";
/// Certificate the command line's Zenoh clients (`fleet report`, `registry publish`'s
/// announcement) present unless told otherwise.
pub const OPERATOR_ID: &str = "skylane-operator";

/// Where the router of a deployed fleet finds its certificates (`/etc/skylane/tls`, the
/// layout of `skylane certs init`): what `deploy/zenohd/router.json5` names.
pub const DEPLOY_CERTS_DIR: &str = "/etc/skylane/tls";
/// Where the router of a deployed fleet listens: TLS on every interface, Zenoh's port.
pub const DEPLOY_LISTEN: &str = "tls/0.0.0.0:7447";

/// Validity of the fleet's CA certificate, days.
pub const CA_VALIDITY_DAYS: i64 = 3650;
/// Validity of a router, service, operator or drone certificate, days (re-issue with
/// `skylane certs init --renew NAME`).
pub const CERT_VALIDITY_DAYS: i64 = 825;
/// Certificates start this long before they are made (clocks of a fleet disagree).
pub const CERT_BACKDATE: Duration = Duration::from_secs(3600);

/// Largest message the router accepts, bytes (Zenoh's default is 1 GiB): an artifact chunk
/// is 64 KiB by default, a telemetry sample under 1 KiB; a peer cannot make the router
/// reassemble more than this.
pub const ROUTER_MAX_MESSAGE_BYTES: u64 = 16 * 1024 * 1024;

/// How often a running `skylane router` looks at its configuration file: when the file's
/// text changed (`skylane certs init`, `certs revoke` regenerate it) and still makes a valid
/// configuration, the router closes and opens again with it; a file that does not parse is
/// logged and the running configuration kept.
pub const ROUTER_RELOAD_CHECK: Duration = Duration::from_secs(1);
/// A reloading router retries opening its listeners (the old ones are being released) for
/// up to this.
pub const ROUTER_REOPEN_WITHIN: Duration = Duration::from_secs(5);
/// A certificate revoked (`skylane certs revoke ID`, `certs init --renew ID`) is refused by a
/// running `skylane router` within this of the command: one [`ROUTER_RELOAD_CHECK`], the
/// reopening ([`ROUTER_REOPEN_WITHIN`] at most) and the revoked session's messages being
/// dropped from then on (its link is cut by the reload; reconnecting, it is admitted to
/// nothing). `zenohd` does not reload its file: restart it (deploy/systemd's path unit).
pub const REVOCATION_WITHIN: Duration = Duration::from_secs(10);

/// Largest flight log a drone uploads and the ground takes, bytes. A drone's MCAP flight
/// log with every 8th frame kept as JPEG at the backbone's input size is a few MB for a
/// flight of minutes; 64 MiB leaves room for long flights while bounding what one upload
/// may make the ground store.
pub const MAX_FLIGHT_LOG_BYTES: u64 = 64 * 1024 * 1024;
/// Chunk size of a flight-log upload unless told otherwise, bytes: the registry's artifact
/// chunk size, small enough to be one Zenoh message and resent cheaply after a cut.
pub const UPLOAD_CHUNK_BYTES: u64 = 64 * 1024;
/// Smallest chunk the ground accepts in an upload offer, bytes: with
/// [`MAX_FLIGHT_LOG_BYTES`] it bounds the chunk count (and the offer's list of hashes).
pub const MIN_UPLOAD_CHUNK_BYTES: u64 = 16 * 1024;
/// Largest chunk the ground accepts, bytes (well under [`ROUTER_MAX_MESSAGE_BYTES`]).
pub const MAX_UPLOAD_CHUNK_BYTES: u64 = 1024 * 1024;
/// Most chunks of one upload: [`MAX_FLIGHT_LOG_BYTES`] in [`MIN_UPLOAD_CHUNK_BYTES`] chunks.
pub const MAX_UPLOAD_CHUNKS: u64 = MAX_FLIGHT_LOG_BYTES / MIN_UPLOAD_CHUNK_BYTES;
/// Largest upload offer, bytes of JSON: [`MAX_UPLOAD_CHUNKS`] hashes of 64 hex digits with
/// their quotes and commas, and the rest of the offer.
pub const MAX_UPLOAD_OFFER_BYTES: usize = 512 * 1024;
/// Largest upload status the drone reads, bytes of JSON (at most half of
/// [`MAX_UPLOAD_CHUNKS`] missing ranges).
pub const MAX_UPLOAD_STATUS_BYTES: usize = 256 * 1024;
/// Default rate of a flight-log upload, bytes a second: a quarter of a 64 Mbit/s link, so a
/// drone uploading after landing leaves room for the fleet's telemetry on a shared link.
pub const UPLOAD_RATE_BYTES_PER_S: u64 = 2 * 1024 * 1024;
/// Longest the uploader waits for the ground's answer to one offer or chunk; no answer
/// (link cut, router restarting, ground busy) is tried again.
pub const UPLOAD_REPLY_TIMEOUT: Duration = Duration::from_secs(3);
/// Pause before asking again after an unanswered offer or chunk.
pub const UPLOAD_RETRY_PAUSE: Duration = Duration::from_millis(500);
/// An upload that has not completed within this gives up (a re-run resumes it).
pub const UPLOAD_GIVE_UP_AFTER: Duration = Duration::from_secs(300);
/// How long `skylane drone`'s upload after landing offers a log the ground has no ended
/// flight for yet (refused with [`crate::upload::NOT_AN_ENDED_FLIGHT`]) before it gives up:
/// the ground closes a flight and writes its row a few seconds after its last sample (the
/// telemetry service's close grace of 10 s and flush quiet of 3 s, with room).
pub const UPLOAD_FLIGHT_END_WAIT: Duration = Duration::from_secs(60);
/// Most times the ground may refuse one chunk (its sha256 or length wrong) before the
/// uploader gives up: a chunk corrupted on the way is sent again, a log changing under the
/// uploader is not sent for ever.
pub const MAX_CHUNK_REFUSALS: u32 = 5;
