//! A drone's flight log (MCAP, kept frames included) sent to the ground over Zenoh: in
//! chunks, each verified, resumable, bounded in size and in rate.
//!
//! The drone queries; the telemetry service (which keeps the flight history) answers:
//! 1. an **offer** on [`offer_key`] `skylane/upload/flight/<drone_id>/<flight_id>`: an
//!    [`UploadOffer`] naming the log's size, chunk size, sha256 and every chunk's sha256.
//!    The ground checks it (sizes within [`MAX_FLIGHT_LOG_BYTES`], chunk size within
//!    [`MIN_UPLOAD_CHUNK_BYTES`]..[`MAX_UPLOAD_CHUNK_BYTES`], ids that are key chunks and
//!    not paths, the key's drone and flight equal to the offer's, a flight it knows) and
//!    answers an [`UploadStatus`]: the chunks it still lacks. A re-run or a reconnect offers
//!    again and learns what the ground already holds, so only the rest is sent.
//! 2. each missing **chunk** on [`chunk_key`] `…/<flight_id>/<index>`, the bytes as the
//!    query's payload. The ground checks the length and the sha256 against the offer; a
//!    chunk that does not match is refused (`refused` in the status) and stays missing, so
//!    the drone sends it again (at most [`MAX_CHUNK_REFUSALS`] times).
//! 3. once it holds every chunk, the ground checks the whole log's sha256 (and that the log
//!    names the same drone and flight), stores it and answers `complete`.
//!
//! The router's access control lets a drone query only its own `skylane/upload/flight/
//! <drone_id>/**` (`crate::acl`), so the drone id in the key is the peer's certificate's.
//! The uploader paces itself at a rate ([`UPLOAD_RATE_BYTES_PER_S`] by default) and gives
//! up after [`UPLOAD_GIVE_UP_AFTER`]; an unanswered query is asked again after
//! [`UPLOAD_RETRY_PAUSE`].

use crate::defaults::{
    MAX_CHUNK_REFUSALS, MAX_FLIGHT_LOG_BYTES, MAX_UPLOAD_CHUNKS, MAX_UPLOAD_CHUNK_BYTES,
    MAX_UPLOAD_OFFER_BYTES, MAX_UPLOAD_STATUS_BYTES, MIN_UPLOAD_CHUNK_BYTES, UPLOAD_CHUNK_BYTES,
    UPLOAD_GIVE_UP_AFTER, UPLOAD_RATE_BYTES_PER_S, UPLOAD_REPLY_TIMEOUT, UPLOAD_RETRY_PAUSE,
};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use std::time::{Duration, Instant};
use zenoh::Wait;

/// Version of [`UploadOffer`] and [`UploadStatus`].
pub const UPLOAD_VERSION: u32 = 1;
/// Root of the upload keys.
pub const UPLOAD_ROOT: &str = "skylane/upload/flight";
/// Longest flight id an upload takes (a key chunk and a file name).
pub const MAX_FLIGHT_ID_LEN: usize = 128;

/// The offer key of one flight log: `skylane/upload/flight/<drone_id>/<flight_id>`.
pub fn offer_key(drone_id: &str, flight_id: &str) -> String {
    format!("{UPLOAD_ROOT}/{drone_id}/{flight_id}")
}
/// The key of one chunk: `skylane/upload/flight/<drone_id>/<flight_id>/<index>`.
pub fn chunk_key(drone_id: &str, flight_id: &str, index: u64) -> String {
    format!("{UPLOAD_ROOT}/{drone_id}/{flight_id}/{index}")
}
/// Every upload key of one drone (what the access control grants it):
/// `skylane/upload/flight/<drone_id>/**`.
pub fn drone_uploads(drone_id: &str) -> String {
    format!("{UPLOAD_ROOT}/{drone_id}/**")
}
/// Every upload key of the drones a key-expression chunk names (`*`: all), what the ground
/// answers: `skylane/upload/flight/<drones>/**`.
pub fn uploads_of(drones: &str) -> String {
    format!("{UPLOAD_ROOT}/{drones}/**")
}
/// Every drone's uploads.
pub const UPLOADS_ALL: &str = "skylane/upload/flight/**";

/// A flight id an upload takes: 1 to [`MAX_FLIGHT_ID_LEN`] of `[A-Za-z0-9_.-]`, not
/// starting with a dot. It is a key chunk (no wildcard, no `/`) and a plain file name (no
/// `..`, no hidden file, no path).
pub fn valid_flight_id(id: &str) -> bool {
    !id.is_empty()
        && id.len() <= MAX_FLIGHT_ID_LEN
        && !id.starts_with('.')
        && id
            .bytes()
            .all(|b| b.is_ascii_alphanumeric() || matches!(b, b'_' | b'-' | b'.'))
}

/// Errors of an upload, on either side.
#[derive(Debug, thiserror::Error)]
pub enum UploadError {
    /// The log is larger than [`MAX_FLIGHT_LOG_BYTES`] (or an offer says so).
    #[error("flight log of {bytes} bytes: the limit is {max} bytes")]
    TooLarge {
        /// Its size.
        bytes: u64,
        /// The limit.
        max: u64,
    },
    /// The log is empty.
    #[error("the flight log is empty")]
    Empty,
    /// A chunk size out of bounds.
    #[error("chunk size {0} bytes: use {MIN_UPLOAD_CHUNK_BYTES} to {MAX_UPLOAD_CHUNK_BYTES}")]
    ChunkSize(u64),
    /// An id that cannot be a key chunk and a file name, or one that is not the key's.
    #[error("{0}")]
    BadId(String),
    /// An offer or status that does not read or does not add up.
    #[error("malformed {what}: {why}")]
    Malformed {
        /// Offer or status.
        what: &'static str,
        /// What is wrong.
        why: String,
    },
    /// The ground refused (its reason).
    #[error("the ground refused: {0}")]
    Refused(String),
    /// The ground refused one chunk too often.
    #[error("chunk {index} refused {times} times (last: {reason})")]
    ChunkRefused {
        /// The chunk.
        index: u64,
        /// How often.
        times: u32,
        /// The ground's last reason.
        reason: String,
    },
    /// No answer within the time given.
    #[error("no answer from the ground within {waited_s:.0} s ({what}): no telemetry service, the link is down, or the router's access control dropped the query (a drone may upload only under its own id)")]
    NoAnswer {
        /// What was asked.
        what: String,
        /// How long it tried, seconds.
        waited_s: f64,
    },
    /// Zenoh failed.
    #[error("zenoh: {0}")]
    Zenoh(String),
}

/// sha256 of `bytes`, hex.
pub fn sha256_hex(bytes: &[u8]) -> String {
    hex::encode(Sha256::digest(bytes))
}

fn is_sha256_hex(s: &str) -> bool {
    s.len() == 64 && s.bytes().all(|b| matches!(b, b'0'..=b'9' | b'a'..=b'f'))
}

/// What a drone offers to upload: the log's size and hashes (JSON on [`offer_key`]).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct UploadOffer {
    /// [`UPLOAD_VERSION`].
    pub format_version: u32,
    /// The drone (must be the key's).
    pub drone_id: String,
    /// The flight (must be the key's).
    pub flight_id: String,
    /// The log's size, bytes.
    pub bytes: u64,
    /// Chunk size, bytes (the last chunk shorter).
    pub chunk_bytes: u64,
    /// sha256 of the whole log, hex.
    pub sha256: String,
    /// sha256 of every chunk, hex, in order.
    pub chunk_sha256: Vec<String>,
}

impl UploadOffer {
    /// The offer of `data` as flight `flight_id` of `drone_id`, in chunks of `chunk_bytes`.
    pub fn of(
        drone_id: &str,
        flight_id: &str,
        data: &[u8],
        chunk_bytes: u64,
    ) -> Result<Self, UploadError> {
        let o = Self {
            format_version: UPLOAD_VERSION,
            drone_id: drone_id.to_string(),
            flight_id: flight_id.to_string(),
            bytes: data.len() as u64,
            chunk_bytes,
            sha256: sha256_hex(data),
            chunk_sha256: if (MIN_UPLOAD_CHUNK_BYTES..=MAX_UPLOAD_CHUNK_BYTES)
                .contains(&chunk_bytes)
            {
                data.chunks(chunk_bytes as usize).map(sha256_hex).collect()
            } else {
                Vec::new()
            },
        };
        o.check()?;
        Ok(o)
    }

    /// How many chunks: `ceil(bytes / chunk_bytes)`.
    pub fn chunks(&self) -> u64 {
        if self.chunk_bytes == 0 {
            return 0;
        }
        self.bytes.div_ceil(self.chunk_bytes)
    }

    /// Where chunk `index` starts in the log and how long it is; none past the end.
    pub fn chunk_span(&self, index: u64) -> Option<(u64, u64)> {
        if index >= self.chunks() {
            return None;
        }
        let start = index * self.chunk_bytes;
        Some((start, self.chunk_bytes.min(self.bytes - start)))
    }

    /// Checks everything a peer could get wrong: the version, the ids, the sizes, the chunk
    /// count and the hashes' form.
    pub fn check(&self) -> Result<(), UploadError> {
        let bad = |why: String| UploadError::Malformed {
            what: "upload offer",
            why,
        };
        if self.format_version != UPLOAD_VERSION {
            return Err(bad(format!(
                "format_version {} (this build reads {UPLOAD_VERSION})",
                self.format_version
            )));
        }
        if !crate::certs::valid_name(&self.drone_id) {
            return Err(UploadError::BadId(format!(
                "drone id {:?}: use [a-z0-9_-]+",
                self.drone_id
            )));
        }
        if !valid_flight_id(&self.flight_id) {
            return Err(UploadError::BadId(format!(
                "flight id {:?}: use 1 to {MAX_FLIGHT_ID_LEN} of [A-Za-z0-9_.-], not starting with a dot",
                self.flight_id
            )));
        }
        if self.bytes == 0 {
            return Err(UploadError::Empty);
        }
        if self.bytes > MAX_FLIGHT_LOG_BYTES {
            return Err(UploadError::TooLarge {
                bytes: self.bytes,
                max: MAX_FLIGHT_LOG_BYTES,
            });
        }
        if !(MIN_UPLOAD_CHUNK_BYTES..=MAX_UPLOAD_CHUNK_BYTES).contains(&self.chunk_bytes) {
            return Err(UploadError::ChunkSize(self.chunk_bytes));
        }
        let n = self.chunks();
        if n > MAX_UPLOAD_CHUNKS || self.chunk_sha256.len() as u64 != n {
            return Err(bad(format!(
                "{} chunk hashes for {} bytes in chunks of {} ({n} chunks)",
                self.chunk_sha256.len(),
                self.bytes,
                self.chunk_bytes
            )));
        }
        if !is_sha256_hex(&self.sha256) || !self.chunk_sha256.iter().all(|h| is_sha256_hex(h)) {
            return Err(bad("a sha256 that is not 64 lowercase hex digits".into()));
        }
        Ok(())
    }

    /// Reads and checks an offer (refusing one over [`MAX_UPLOAD_OFFER_BYTES`] unread).
    pub fn parse(bytes: &[u8]) -> Result<Self, UploadError> {
        if bytes.len() > MAX_UPLOAD_OFFER_BYTES {
            return Err(UploadError::Malformed {
                what: "upload offer",
                why: format!(
                    "{} bytes (the limit is {MAX_UPLOAD_OFFER_BYTES})",
                    bytes.len()
                ),
            });
        }
        let o: Self = serde_json::from_slice(bytes).map_err(|e| UploadError::Malformed {
            what: "upload offer",
            why: e.to_string(),
        })?;
        o.check()?;
        Ok(o)
    }

    /// Checks chunk `index`'s bytes against the offer: `Err` names what is wrong.
    pub fn check_chunk(&self, index: u64, bytes: &[u8]) -> Result<(), String> {
        let Some((_, len)) = self.chunk_span(index) else {
            return Err(format!(
                "chunk {index}: the log has {} chunks",
                self.chunks()
            ));
        };
        if bytes.len() as u64 != len {
            return Err(format!(
                "chunk {index}: {} bytes, the offer says {len}",
                bytes.len()
            ));
        }
        let got = sha256_hex(bytes);
        // `check` made the list as long as the chunk count.
        let want = self
            .chunk_sha256
            .get(index as usize)
            .map(String::as_str)
            .unwrap_or("");
        if got != want {
            return Err(format!(
                "chunk {index}: sha256 {got}, the offer says {want}"
            ));
        }
        Ok(())
    }
}

/// The ground's answer to an offer or a chunk (JSON).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct UploadStatus {
    /// [`UPLOAD_VERSION`].
    pub format_version: u32,
    /// The flight.
    pub flight_id: String,
    /// The log's chunk count.
    pub chunks: u64,
    /// Chunks the ground still lacks, as ranges `[start, end)`.
    pub missing: Vec<[u64; 2]>,
    /// The ground holds the whole log, verified, and stored it.
    pub complete: bool,
    /// Why the chunk just sent was refused (it stays in `missing`).
    #[serde(default)]
    pub refused: Option<String>,
}

impl UploadStatus {
    /// The status of a log of `have.len()` chunks, `have[i]` when chunk i is held.
    pub fn of(flight_id: &str, have: &[bool], complete: bool) -> Self {
        Self {
            format_version: UPLOAD_VERSION,
            flight_id: flight_id.to_string(),
            chunks: have.len() as u64,
            missing: missing_ranges(have),
            complete,
            refused: None,
        }
    }

    /// Reads a status (refusing one over [`MAX_UPLOAD_STATUS_BYTES`] unread).
    pub fn parse(bytes: &[u8]) -> Result<Self, UploadError> {
        let bad = |why: String| UploadError::Malformed {
            what: "upload status",
            why,
        };
        if bytes.len() > MAX_UPLOAD_STATUS_BYTES {
            return Err(bad(format!("{} bytes", bytes.len())));
        }
        let s: Self = serde_json::from_slice(bytes).map_err(|e| bad(e.to_string()))?;
        if s.format_version != UPLOAD_VERSION {
            return Err(bad(format!("format_version {}", s.format_version)));
        }
        Ok(s)
    }

    /// The missing chunks' indices, those below `chunks` only (the peer's ranges are not
    /// trusted to be in bounds, ordered or disjoint).
    pub fn missing_indices(&self, chunks: u64) -> Vec<u64> {
        let mut v: Vec<u64> = self
            .missing
            .iter()
            .flat_map(|[s, e]| *s.min(&chunks)..*e.min(&chunks))
            .collect();
        v.sort_unstable();
        v.dedup();
        v
    }
}

/// The ranges `[start, end)` of the chunks not held.
pub fn missing_ranges(have: &[bool]) -> Vec<[u64; 2]> {
    let mut out: Vec<[u64; 2]> = Vec::new();
    for (i, h) in have.iter().enumerate() {
        let i = i as u64;
        if *h {
            continue;
        }
        match out.last_mut() {
            Some(r) if r[1] == i => r[1] = i + 1,
            _ => out.push([i, i + 1]),
        }
    }
    out
}

/// How the ground's refusal of an offer begins when its flight history has no ended flight
/// of that id (yet: the ground writes a flight's row a few seconds after its last sample).
pub const NOT_AN_ENDED_FLIGHT: &str = "the flight history has no ended flight";

/// How an upload runs.
#[derive(Debug, Clone, Copy)]
pub struct UploadOptions {
    /// Chunk size, bytes.
    pub chunk_bytes: u64,
    /// Most bytes a second.
    pub rate_bytes_per_s: u64,
    /// Longest wait for one answer.
    pub reply_timeout: Duration,
    /// Give up after this.
    pub give_up_after: Duration,
    /// Offer again for this long while the ground answers that it has no ended flight of
    /// that id ([`NOT_AN_ENDED_FLIGHT`]): an upload right after landing (zero: refused at
    /// once).
    pub flight_end_wait: Duration,
}

impl Default for UploadOptions {
    /// [`UPLOAD_CHUNK_BYTES`], [`UPLOAD_RATE_BYTES_PER_S`], [`UPLOAD_REPLY_TIMEOUT`],
    /// [`UPLOAD_GIVE_UP_AFTER`]; no wait for the flight to end.
    fn default() -> Self {
        Self {
            chunk_bytes: UPLOAD_CHUNK_BYTES,
            rate_bytes_per_s: UPLOAD_RATE_BYTES_PER_S,
            reply_timeout: UPLOAD_REPLY_TIMEOUT,
            give_up_after: UPLOAD_GIVE_UP_AFTER,
            flight_end_wait: Duration::ZERO,
        }
    }
}

/// What an upload did.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct UploadSummary {
    /// The drone.
    pub drone_id: String,
    /// The flight.
    pub flight_id: String,
    /// The log's size, bytes.
    pub bytes: u64,
    /// sha256 of the log.
    pub sha256: String,
    /// Chunks of the log.
    pub chunks: u64,
    /// Chunks the ground already held when this run first asked (a resumed upload).
    pub held_before: u64,
    /// Distinct chunks this run sent.
    pub sent: u64,
    /// Chunks sent again (refused by the ground, or their answer lost).
    pub resent: u64,
    /// Chunk refusals the ground answered.
    pub refused: u64,
    /// Offers made (the first, and one after each unanswered query).
    pub offers: u64,
    /// Bytes of chunks sent.
    pub bytes_sent: u64,
    /// Seconds the upload took.
    pub elapsed_s: f64,
}

/// One query and its first reply: `Ok(Some(bytes))` an answer, `Ok(None)` none in time,
/// `Err(Refused)` the ground's error reply.
fn ask(
    session: &zenoh::Session,
    key: &str,
    payload: Vec<u8>,
    timeout: Duration,
) -> Result<Option<Vec<u8>>, UploadError> {
    let replies = session
        .get(key)
        .payload(payload)
        .timeout(timeout)
        .wait()
        .map_err(|e| UploadError::Zenoh(e.to_string()))?;
    let Ok(r) = replies.recv() else {
        return Ok(None);
    };
    match r.into_result() {
        Ok(s) => {
            let p = s.payload();
            if p.len() > MAX_UPLOAD_STATUS_BYTES {
                return Err(UploadError::Malformed {
                    what: "upload status",
                    why: format!("{} bytes", p.len()),
                });
            }
            Ok(Some(p.to_bytes().into_owned()))
        }
        Err(e) => {
            let p = e.payload().to_bytes();
            let n = p.len().min(1024);
            Err(UploadError::Refused(
                String::from_utf8_lossy(&p[..n]).into_owned(),
            ))
        }
    }
}

/// Sends `offer` once; the ground's status, or `None` without an answer in `timeout`.
pub fn send_offer(
    session: &zenoh::Session,
    offer: &UploadOffer,
    timeout: Duration,
) -> Result<Option<UploadStatus>, UploadError> {
    let body = serde_json::to_vec(offer).map_err(|e| UploadError::Malformed {
        what: "upload offer",
        why: e.to_string(),
    })?;
    ask(
        session,
        &offer_key(&offer.drone_id, &offer.flight_id),
        body,
        timeout,
    )?
    .map(|b| UploadStatus::parse(&b))
    .transpose()
}

/// Sends chunk `index` of `offer`'s log once (its bytes as they are: a test may send wrong
/// ones); the ground's status, or `None` without an answer in `timeout`.
pub fn send_chunk(
    session: &zenoh::Session,
    offer: &UploadOffer,
    index: u64,
    bytes: &[u8],
    timeout: Duration,
) -> Result<Option<UploadStatus>, UploadError> {
    ask(
        session,
        &chunk_key(&offer.drone_id, &offer.flight_id, index),
        bytes.to_vec(),
        timeout,
    )?
    .map(|b| UploadStatus::parse(&b))
    .transpose()
}

/// Offers until the ground answers or the deadline passes.
fn offer_until_answered(
    session: &zenoh::Session,
    offer: &UploadOffer,
    opts: &UploadOptions,
    started: Instant,
    offers: &mut u64,
) -> Result<UploadStatus, UploadError> {
    loop {
        *offers += 1;
        let answer = match send_offer(session, offer, opts.reply_timeout) {
            // The ground has not written the flight's row yet: offer again while allowed.
            Err(UploadError::Refused(why))
                if why.starts_with(NOT_AN_ENDED_FLIGHT)
                    && started.elapsed() + UPLOAD_RETRY_PAUSE < opts.flight_end_wait
                    && started.elapsed() + UPLOAD_RETRY_PAUSE < opts.give_up_after =>
            {
                tracing::info!(flight = %offer.flight_id, "the ground has not ended the flight yet; offering again");
                std::thread::sleep(UPLOAD_RETRY_PAUSE);
                continue;
            }
            other => other?,
        };
        if let Some(s) = answer {
            if s.flight_id != offer.flight_id || s.chunks != offer.chunks() {
                return Err(UploadError::Malformed {
                    what: "upload status",
                    why: format!(
                        "it is about flight {:?} of {} chunks, the offer {:?} of {}",
                        s.flight_id,
                        s.chunks,
                        offer.flight_id,
                        offer.chunks()
                    ),
                });
            }
            return Ok(s);
        }
        if started.elapsed() + UPLOAD_RETRY_PAUSE >= opts.give_up_after {
            return Err(UploadError::NoAnswer {
                what: format!("offer of flight {}", offer.flight_id),
                waited_s: started.elapsed().as_secs_f64(),
            });
        }
        tracing::info!(flight = %offer.flight_id, "no answer to the upload offer; asking again");
        std::thread::sleep(UPLOAD_RETRY_PAUSE);
    }
}

/// Uploads `data`, flight `flight_id`'s log, as `drone_id` (the session's own identity)
/// and returns what it did once the ground holds the whole log verified: offers it, sends
/// the chunks the ground lacks (paced at `opts.rate_bytes_per_s`), sends a refused chunk
/// again, and after an unanswered query offers again (the ground says what it already
/// holds, so a cut link costs only the chunks not yet acknowledged). Blocks the calling
/// thread (use `spawn_blocking` from async code).
pub fn upload(
    session: &zenoh::Session,
    drone_id: &str,
    flight_id: &str,
    data: &[u8],
    opts: &UploadOptions,
) -> Result<UploadSummary, UploadError> {
    if data.len() as u64 > MAX_FLIGHT_LOG_BYTES {
        return Err(UploadError::TooLarge {
            bytes: data.len() as u64,
            max: MAX_FLIGHT_LOG_BYTES,
        });
    }
    let offer = UploadOffer::of(drone_id, flight_id, data, opts.chunk_bytes)?;
    let started = Instant::now();
    let mut sum = UploadSummary {
        drone_id: drone_id.to_string(),
        flight_id: flight_id.to_string(),
        bytes: offer.bytes,
        sha256: offer.sha256.clone(),
        chunks: offer.chunks(),
        held_before: 0,
        sent: 0,
        resent: 0,
        refused: 0,
        offers: 0,
        bytes_sent: 0,
        elapsed_s: 0.0,
    };
    let mut status = offer_until_answered(session, &offer, opts, started, &mut sum.offers)?;
    sum.held_before = offer.chunks() - status.missing_indices(offer.chunks()).len() as u64;
    let mut sent_once = vec![false; offer.chunks() as usize];
    let mut refusals = vec![0u32; offer.chunks() as usize];
    let rate = opts.rate_bytes_per_s.max(1) as f64;
    let mut empty_rounds = 0u32;
    'rounds: while !status.complete {
        let missing = status.missing_indices(offer.chunks());
        if missing.is_empty() {
            // The ground holds every chunk but has not stored the log: ask once more, then
            // take its word that it will not.
            empty_rounds += 1;
            if empty_rounds > 1 {
                return Err(UploadError::Refused(format!(
                    "the ground holds every chunk of flight {flight_id} but did not store the log"
                )));
            }
            status = offer_until_answered(session, &offer, opts, started, &mut sum.offers)?;
            continue;
        }
        for i in missing {
            if started.elapsed() >= opts.give_up_after {
                return Err(UploadError::NoAnswer {
                    what: format!("chunk {i} of flight {flight_id}"),
                    waited_s: started.elapsed().as_secs_f64(),
                });
            }
            let Some((start, len)) = offer.chunk_span(i) else {
                continue;
            };
            // Pace: the bytes sent so far may not have taken less than `rate` allows.
            let due = Duration::from_secs_f64(sum.bytes_sent as f64 / rate);
            if let Some(wait) = due.checked_sub(started.elapsed()) {
                std::thread::sleep(wait);
            }
            let bytes = &data[start as usize..(start + len) as usize];
            let answer = send_chunk(session, &offer, i, bytes, opts.reply_timeout)?;
            let slot = i as usize;
            if sent_once[slot] {
                sum.resent += 1;
            } else {
                sent_once[slot] = true;
                sum.sent += 1;
            }
            sum.bytes_sent += len;
            let Some(s) = answer else {
                // Link cut, router restarting: ask what the ground holds, go on from there.
                tracing::info!(flight = %flight_id, chunk = i, "no answer to a chunk; offering again");
                std::thread::sleep(UPLOAD_RETRY_PAUSE);
                status = offer_until_answered(session, &offer, opts, started, &mut sum.offers)?;
                continue 'rounds;
            };
            if s.chunks != offer.chunks() {
                return Err(UploadError::Malformed {
                    what: "upload status",
                    why: format!("{} chunks, the offer has {}", s.chunks, offer.chunks()),
                });
            }
            if let Some(reason) = &s.refused {
                sum.refused += 1;
                refusals[slot] += 1;
                tracing::warn!(flight = %flight_id, chunk = i, "the ground refused a chunk: {reason}");
                if refusals[slot] >= MAX_CHUNK_REFUSALS {
                    return Err(UploadError::ChunkRefused {
                        index: i,
                        times: refusals[slot],
                        reason: reason.clone(),
                    });
                }
            }
            status = s;
            if status.complete {
                break;
            }
        }
    }
    sum.elapsed_s = started.elapsed().as_secs_f64();
    Ok(sum)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn data(n: usize) -> Vec<u8> {
        (0..n).map(|i| (i * 31 % 251) as u8).collect()
    }

    #[test]
    fn an_offer_cuts_the_log_in_chunks_and_hashes_each() {
        let d = data(40_000);
        let o = UploadOffer::of("drone-1", "f1", &d, MIN_UPLOAD_CHUNK_BYTES).expect("offer");
        assert_eq!(o.chunks(), 3);
        assert_eq!(o.chunk_span(2), Some((32_768, 40_000 - 32_768)));
        assert_eq!(o.chunk_span(3), None);
        assert_eq!(o.sha256, sha256_hex(&d));
        for i in 0..3 {
            let (s, l) = o.chunk_span(i).expect("span");
            o.check_chunk(i, &d[s as usize..(s + l) as usize])
                .expect("its own chunk passes");
        }
        // A flipped byte, a short chunk, an index past the end: refused, each by name.
        let mut bad = d[..16_384].to_vec();
        bad[7] ^= 1;
        assert!(o.check_chunk(0, &bad).expect_err("flip").contains("sha256"));
        assert!(o
            .check_chunk(0, &d[..100])
            .expect_err("short")
            .contains("100 bytes"));
        assert!(o
            .check_chunk(3, &d[..10])
            .expect_err("past")
            .contains("3 chunks"));
        // It reads back as it was written.
        let back = UploadOffer::parse(&serde_json::to_vec(&o).expect("json")).expect("parse");
        assert_eq!(back, o);
    }

    #[test]
    fn offers_a_peer_could_forge_are_refused() {
        let d = data(40_000);
        let good = UploadOffer::of("drone-1", "f1", &d, MIN_UPLOAD_CHUNK_BYTES).expect("offer");
        let refused = |f: &dyn Fn(&mut UploadOffer)| {
            let mut o = good.clone();
            f(&mut o);
            UploadOffer::parse(&serde_json::to_vec(&o).expect("json")).expect_err("refused")
        };
        assert!(matches!(
            refused(&|o| o.flight_id = "../../etc/passwd".into()),
            UploadError::BadId(_)
        ));
        assert!(matches!(
            refused(&|o| o.flight_id = ".hidden".into()),
            UploadError::BadId(_)
        ));
        assert!(matches!(
            refused(&|o| o.flight_id = "a/b".into()),
            UploadError::BadId(_)
        ));
        assert!(matches!(
            refused(&|o| o.drone_id = "drone-*".into()),
            UploadError::BadId(_)
        ));
        assert!(matches!(
            refused(&|o| o.bytes = MAX_FLIGHT_LOG_BYTES + 1),
            UploadError::TooLarge { .. }
        ));
        assert!(matches!(
            refused(&|o| o.chunk_bytes = 1),
            UploadError::ChunkSize(1)
        ));
        // More bytes than the hashes cover, or a hash that is not one.
        assert!(matches!(
            refused(&|o| o.bytes = 60_000),
            UploadError::Malformed { .. }
        ));
        assert!(matches!(
            refused(&|o| o.chunk_sha256[1] = "zz".into()),
            UploadError::Malformed { .. }
        ));
        assert!(matches!(
            refused(&|o| o.format_version = 9),
            UploadError::Malformed { .. }
        ));
        assert!(UploadOffer::parse(&vec![b' '; MAX_UPLOAD_OFFER_BYTES + 1]).is_err());
        assert!(matches!(
            UploadOffer::of("drone-1", "f1", &[], UPLOAD_CHUNK_BYTES),
            Err(UploadError::Empty)
        ));
    }

    #[test]
    fn the_status_names_only_what_is_missing_and_in_bounds() {
        let have = [true, false, false, true, false];
        let s = UploadStatus::of("f1", &have, false);
        assert_eq!(s.missing, vec![[1, 3], [4, 5]]);
        assert_eq!(s.missing_indices(5), vec![1, 2, 4]);
        // A peer's ranges out of bounds, overlapping or reversed cannot make the uploader
        // send what is not there.
        let forged = UploadStatus {
            missing: vec![[3, 1_000_000], [2, 4], [9, 1]],
            ..s.clone()
        };
        assert_eq!(forged.missing_indices(5), vec![2, 3, 4]);
        let back = UploadStatus::parse(&serde_json::to_vec(&s).expect("json")).expect("parse");
        assert_eq!(back, s);
        assert!(missing_ranges(&[true, true]).is_empty());
    }

    #[test]
    fn flight_ids_are_key_chunks_and_file_names() {
        for ok in ["f1", "drone-1-1766384000", "a.b_c-D"] {
            assert!(valid_flight_id(ok), "{ok}");
        }
        for bad in ["", ".", "..", "../x", "a/b", "a*", "a$b", "a b", "x?y"] {
            assert!(!valid_flight_id(bad), "{bad}");
        }
        assert!(!valid_flight_id(&"a".repeat(MAX_FLIGHT_ID_LEN + 1)));
        assert_eq!(
            chunk_key("drone-1", "f1", 7),
            "skylane/upload/flight/drone-1/f1/7"
        );
    }
}
