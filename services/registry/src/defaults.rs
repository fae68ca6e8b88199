//! Every number that defines how the registry and its followers behave, in one place.
//!
//! Expiry periods follow The Update Framework's practice: the online-signed manifests
//! expire soon (a frozen registry shows within weeks), the offline-root-signed key list
//! rarely (the root key comes out of its safe about once a year).

use std::time::Duration;

/// Chunk size artifacts are served in, bytes: small enough for slow radio links, large
/// enough that a few-MB head moves in tens of requests.
pub const CHUNK_SIZE: u64 = 64 * 1024;
/// Interval between two store rescans of the registry service.
pub const POLL_INTERVAL: Duration = Duration::from_millis(500);

/// How long a published manifest stays valid (`skylane registry publish --expires-in`).
/// A drone flying a model past its manifest's expiry keeps flying and reports
/// `model_stale`; re-sign before then (`skylane registry resign`).
pub const MANIFEST_EXPIRY: Duration = Duration::from_secs(30 * 24 * 3600);
/// How long a root-signed key list stays valid (`skylane keys init/rotate
/// --list-expires-in`); rotate (or re-issue) before then.
pub const KEY_LIST_EXPIRY: Duration = Duration::from_secs(365 * 24 * 3600);

/// Wait for one chunk reply (each chunk is its own query with its own timeout: there is no
/// deadline for a whole artifact, which a slow link fetches slowly).
pub const CHUNK_TIMEOUT: Duration = Duration::from_secs(5);
/// Times a chunk without a reply is asked for again before the fetch gives up for this
/// manifest query (the chunks that came back are kept: the next query asks only for the
/// rest). Four more tries of [`CHUNK_TIMEOUT`] ride out a link down for about 20 s.
pub const CHUNK_RETRIES: u32 = 4;
/// Pause before chunks without a reply are asked for again (an error reply comes back at
/// once: without it the tries would be spent in a burst).
pub const CHUNK_RETRY_WAIT: Duration = Duration::from_millis(250);
/// Wait for the answer to a manifest query.
pub const QUERY_TIMEOUT: Duration = Duration::from_secs(2);
/// Interval between two manifest queries of a follower.
pub const REQUERY_INTERVAL: Duration = Duration::from_secs(5);
/// Chunk requests in flight at once.
pub const CHUNK_WINDOW: usize = 8;
/// Largest artifact a follower accepts, bytes (a signed size above it is refused before a
/// byte is fetched).
pub const MAX_ARTIFACT_BYTES: u64 = 1 << 30;
/// Most chunks a follower requests for one artifact (a signed chunk size so small that the
/// artifact would need more is refused before a byte is fetched).
pub const MAX_CHUNK_COUNT: u64 = 1 << 16;
/// Refusals of verified manifests a follower remembers (so it does not fetch or load the
/// same refused content again); beyond this the oldest is forgotten first.
pub const REFUSALS_REMEMBERED: usize = 256;
/// Longest wait before a follower fetches an artifact again that came wrong (bytes that do
/// not hash to the signed sha256, too few or too many bytes): the wait doubles from the
/// requery interval up to this. A wrong artifact is never remembered for good, since its
/// bytes did not verify: a rogue answer cannot block the genuine one.
pub const ARTIFACT_RETRY_MAX: Duration = Duration::from_secs(300);
