//! The ground's side of a flight-log upload (`skylane_zenoh::upload` is the protocol and
//! the drone's side): it takes offers and chunks, verifies each, and keeps the log beside
//! the flight's row in the flight history.
//!
//! Files, in the state folder's [`LOGS_DIR`] (`flight-logs/`), named only by ids it checked
//! (a drone id of `[a-z0-9_-]`, a flight id of `[A-Za-z0-9_.-]` not starting with a dot:
//! no path a peer chose):
//! - `<drone>/<flight>.mcap`: a complete log, verified whole (sha256), recorded in the
//!   history's `flight_logs` table ([`UploadedLog`]);
//! - `<drone>/<flight>.mcap.part` and `<drone>/<flight>.offer.json`: an upload in progress,
//!   the chunks written in place. What it holds is not written down: it is found again by
//!   hashing the part file's chunks against the offer (after a restart, on the first
//!   question), so only verified bytes ever count as held.
//!
//! It trusts nothing the peer sends: the key's drone (the router lets a drone query only
//! under its own id) must be the offer's, the key's flight the offer's; the sizes are
//! bounded (`skylane_zenoh::defaults`); a chunk index past the end or a chunk of the wrong
//! length or sha256 is refused (and stays missing); the flight must be an ended flight of
//! the history; a drone has at most [`MAX_PENDING_UPLOADS_PER_DRONE`] uploads in progress;
//! the complete log must be an MCAP file whose `skylane.flight` metadata names the same
//! drone and flight; a flight keeps the first log it completed (the same log again is
//! answered complete, another one refused).

use crate::defaults::MAX_PENDING_UPLOADS_PER_DRONE;
use crate::report::UploadedLog;
use crate::store::{Store, StoreError};
use skylane_zenoh::upload::{sha256_hex, valid_flight_id, UploadOffer, UploadStatus, UPLOAD_ROOT};
use std::collections::HashMap;
use std::os::unix::fs::FileExt;
use std::path::{Path, PathBuf};

/// The folder of uploaded flight logs, in the telemetry state folder.
pub const LOGS_DIR: &str = "flight-logs";

/// What the uploads need of the flight history.
pub trait LogRows {
    /// Whether the history has flight `flight` of `drone` as ended.
    fn has_flight(&mut self, drone: &str, flight: &str) -> Result<bool, StoreError>;
    /// The flight's recorded log, if any.
    fn flight_log(&mut self, drone: &str, flight: &str) -> Result<Option<UploadedLog>, StoreError>;
    /// Records the flight's log.
    fn record_flight_log(
        &mut self,
        drone: &str,
        flight: &str,
        log: &UploadedLog,
    ) -> Result<(), StoreError>;
}

impl LogRows for Store {
    fn has_flight(&mut self, drone: &str, flight: &str) -> Result<bool, StoreError> {
        Store::has_flight(self, drone, flight)
    }
    fn flight_log(&mut self, drone: &str, flight: &str) -> Result<Option<UploadedLog>, StoreError> {
        Store::flight_log(self, drone, flight)
    }
    fn record_flight_log(
        &mut self,
        drone: &str,
        flight: &str,
        log: &UploadedLog,
    ) -> Result<(), StoreError> {
        Store::record_flight_log(self, drone, flight, log)
    }
}

/// What an upload key names: the drone, the flight, and a chunk index (none: the offer).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct UploadKey {
    /// The drone (the peer, as the router's access control admits it).
    pub drone_id: String,
    /// The flight.
    pub flight_id: String,
    /// The chunk, or none for the offer.
    pub chunk: Option<u64>,
}

impl UploadKey {
    /// Reads `skylane/upload/flight/<drone>/<flight>[/<index>]`, refusing ids that are not
    /// plain names and an index that is not a plain decimal number.
    pub fn parse(key: &str) -> Result<Self, String> {
        let rest = key
            .strip_prefix(UPLOAD_ROOT)
            .and_then(|r| r.strip_prefix('/'))
            .ok_or_else(|| format!("{key:?} is not an upload key"))?;
        let parts: Vec<&str> = rest.split('/').collect();
        let (drone, flight, chunk) = match parts.as_slice() {
            [d, f] => (*d, *f, None),
            [d, f, i] => {
                if i.is_empty() || i.len() > 19 || !i.bytes().all(|b| b.is_ascii_digit()) {
                    return Err(format!("chunk index {i:?} is not a number"));
                }
                let n: u64 = i.parse().map_err(|_| format!("chunk index {i:?}"))?;
                (*d, *f, Some(n))
            }
            _ => return Err(format!("{key:?}: expected drone, flight and chunk")),
        };
        if !skylane_zenoh::certs::valid_name(drone) {
            return Err(format!("drone id {drone:?} in the key"));
        }
        if !valid_flight_id(flight) {
            return Err(format!("flight id {flight:?} in the key"));
        }
        Ok(Self {
            drone_id: drone.to_string(),
            flight_id: flight.to_string(),
            chunk,
        })
    }
}

struct Pending {
    offer: UploadOffer,
    have: Vec<bool>,
}

/// The uploads a telemetry service takes (one thread uses it).
pub struct Uploads {
    state_dir: PathBuf,
    pending: HashMap<(String, String), Pending>,
}

/// Refusal text, or a status.
pub type Answer = Result<UploadStatus, String>;

fn io(path: &Path, e: std::io::Error) -> String {
    format!("{}: {e}", path.display())
}

impl Uploads {
    /// Uploads kept under `state_dir/`[`LOGS_DIR`].
    pub fn new(state_dir: &Path) -> Self {
        Self {
            state_dir: state_dir.to_path_buf(),
            pending: HashMap::new(),
        }
    }

    fn dir(&self, drone: &str) -> PathBuf {
        self.state_dir.join(LOGS_DIR).join(drone)
    }
    fn final_path(&self, drone: &str, flight: &str) -> PathBuf {
        self.dir(drone).join(format!("{flight}.mcap"))
    }
    fn part_path(&self, drone: &str, flight: &str) -> PathBuf {
        self.dir(drone).join(format!("{flight}.mcap.part"))
    }
    fn offer_path(&self, drone: &str, flight: &str) -> PathBuf {
        self.dir(drone).join(format!("{flight}.offer.json"))
    }

    /// Answers the query on `key` with `payload` (an offer or a chunk).
    pub fn answer(&mut self, key: &str, payload: &[u8], rows: &mut dyn LogRows) -> Answer {
        let k = UploadKey::parse(key)?;
        match k.chunk {
            None => self.offer(&k.drone_id, &k.flight_id, payload, rows),
            Some(i) => self.chunk(&k.drone_id, &k.flight_id, i, payload, rows),
        }
    }

    /// Takes an offer of flight `flight` from drone `drone` (the key's ids).
    pub fn offer(
        &mut self,
        drone: &str,
        flight: &str,
        payload: &[u8],
        rows: &mut dyn LogRows,
    ) -> Answer {
        let offer = UploadOffer::parse(payload).map_err(|e| e.to_string())?;
        if offer.drone_id != drone || offer.flight_id != flight {
            return Err(format!(
                "the offer names flight {} of drone {}, the key flight {flight} of drone {drone}",
                offer.flight_id, offer.drone_id
            ));
        }
        let all = vec![true; offer.chunks() as usize];
        if let Some(log) = rows.flight_log(drone, flight).map_err(|e| e.to_string())? {
            return if log.sha256 == offer.sha256 {
                Ok(UploadStatus::of(flight, &all, true))
            } else {
                Err(format!(
                    "flight {flight} of drone {drone} already has an uploaded log (sha256 {}); another one is refused",
                    log.sha256
                ))
            };
        }
        if !rows.has_flight(drone, flight).map_err(|e| e.to_string())? {
            return Err(format!(
                "{} {flight} of drone {drone}",
                skylane_zenoh::upload::NOT_AN_ENDED_FLIGHT
            ));
        }
        let id = (drone.to_string(), flight.to_string());
        if let Some(p) = self.pending.get(&id) {
            if p.offer == offer {
                return Ok(UploadStatus::of(flight, &p.have, false));
            }
        }
        // After a restart: the offer on disk, and the chunks of the part file that verify.
        if let Some(p) = self.load(drone, flight) {
            if p.offer == offer {
                let s = UploadStatus::of(flight, &p.have, false);
                self.pending.insert(id, p);
                return Ok(s);
            }
        }
        // A new upload (or the drone's log changed: start again).
        self.pending.remove(&id);
        let others = self.pending_of(drone, flight);
        if others >= MAX_PENDING_UPLOADS_PER_DRONE {
            return Err(format!(
                "drone {drone} has {others} uploads in progress (at most {MAX_PENDING_UPLOADS_PER_DRONE}); finish one first"
            ));
        }
        let dir = self.dir(drone);
        std::fs::create_dir_all(&dir).map_err(|e| io(&dir, e))?;
        let part = self.part_path(drone, flight);
        let f = std::fs::File::create(&part).map_err(|e| io(&part, e))?;
        f.set_len(offer.bytes).map_err(|e| io(&part, e))?;
        let op = self.offer_path(drone, flight);
        let json = serde_json::to_vec(&offer).map_err(|e| e.to_string())?;
        std::fs::write(&op, json).map_err(|e| io(&op, e))?;
        let have = vec![false; offer.chunks() as usize];
        let s = UploadStatus::of(flight, &have, false);
        tracing::info!(%drone, %flight, bytes = offer.bytes, chunks = offer.chunks(), "flight log upload offered");
        self.pending.insert(id, Pending { offer, have });
        Ok(s)
    }

    /// Uploads of `drone` in progress other than `flight` (their offers on disk).
    fn pending_of(&self, drone: &str, flight: &str) -> usize {
        let mine = format!("{flight}.offer.json");
        std::fs::read_dir(self.dir(drone))
            .map(|rd| {
                rd.filter_map(Result::ok)
                    .filter(|e| {
                        let n = e.file_name();
                        let n = n.to_string_lossy();
                        n.ends_with(".offer.json") && n != mine
                    })
                    .count()
            })
            .unwrap_or(0)
    }

    /// An upload in progress from its files: the offer, and which chunks of the part file
    /// verify against it.
    fn load(&self, drone: &str, flight: &str) -> Option<Pending> {
        let text = std::fs::read(self.offer_path(drone, flight)).ok()?;
        let offer = UploadOffer::parse(&text).ok()?;
        if offer.drone_id != drone || offer.flight_id != flight {
            return None;
        }
        let f = std::fs::File::open(self.part_path(drone, flight)).ok()?;
        let mut have = vec![false; offer.chunks() as usize];
        let mut buf = vec![0u8; offer.chunk_bytes as usize];
        for (i, h) in have.iter_mut().enumerate() {
            let Some((start, len)) = offer.chunk_span(i as u64) else {
                break;
            };
            let b = &mut buf[..len as usize];
            if f.read_exact_at(b, start).is_ok() {
                *h = offer.check_chunk(i as u64, b).is_ok();
            }
        }
        Some(Pending { offer, have })
    }

    /// Takes chunk `index` of flight `flight` from drone `drone`.
    pub fn chunk(
        &mut self,
        drone: &str,
        flight: &str,
        index: u64,
        bytes: &[u8],
        rows: &mut dyn LogRows,
    ) -> Answer {
        let id = (drone.to_string(), flight.to_string());
        if !self.pending.contains_key(&id) {
            match self.load(drone, flight) {
                Some(p) => {
                    self.pending.insert(id.clone(), p);
                }
                None => {
                    return Err(format!(
                        "no upload of flight {flight} of drone {drone} in progress: offer it first"
                    ))
                }
            }
        }
        let part = self.part_path(drone, flight);
        let Some(p) = self.pending.get_mut(&id) else {
            return Err("upload lost".into());
        };
        let Some((start, _)) = p.offer.chunk_span(index) else {
            return Err(format!(
                "chunk {index}: the log has {} chunks",
                p.offer.chunks()
            ));
        };
        if !p.have[index as usize] {
            if let Err(why) = p.offer.check_chunk(index, bytes) {
                tracing::warn!(%drone, %flight, "flight log chunk refused: {why}");
                let mut s = UploadStatus::of(flight, &p.have, false);
                s.refused = Some(why);
                return Ok(s);
            }
            let f = std::fs::OpenOptions::new()
                .write(true)
                .open(&part)
                .map_err(|e| io(&part, e))?;
            f.write_all_at(bytes, start).map_err(|e| io(&part, e))?;
            p.have[index as usize] = true;
        }
        if p.have.iter().all(|h| *h) {
            return self.finish(drone, flight, rows);
        }
        Ok(UploadStatus::of(flight, &p.have, false))
    }

    /// Every chunk is held: verify the whole log and its metadata, keep it, record it.
    fn finish(&mut self, drone: &str, flight: &str, rows: &mut dyn LogRows) -> Answer {
        let id = (drone.to_string(), flight.to_string());
        let Some(p) = self.pending.remove(&id) else {
            return Err("upload lost".into());
        };
        let part = self.part_path(drone, flight);
        let data = std::fs::read(&part).map_err(|e| io(&part, e))?;
        let discard = |me: &Self| {
            let _ = std::fs::remove_file(&part);
            let _ = std::fs::remove_file(me.offer_path(drone, flight));
        };
        if data.len() as u64 != p.offer.bytes || sha256_hex(&data) != p.offer.sha256 {
            // Every chunk verified, the whole does not: the offer's hashes disagree with
            // each other. Nothing of it can be trusted.
            discard(self);
            return Err(format!(
                "flight {flight}: the chunks verify but the whole log's sha256 is not the offer's; start again"
            ));
        }
        if let Err(why) = check_log_names(&data, drone, flight) {
            discard(self);
            return Err(format!("flight {flight} of drone {drone}: {why}"));
        }
        let f = std::fs::File::open(&part).map_err(|e| io(&part, e))?;
        f.sync_all().map_err(|e| io(&part, e))?;
        let fin = self.final_path(drone, flight);
        std::fs::rename(&part, &fin).map_err(|e| io(&fin, e))?;
        let log = UploadedLog {
            file: format!("{LOGS_DIR}/{drone}/{flight}.mcap"),
            bytes: p.offer.bytes,
            sha256: p.offer.sha256.clone(),
            uploaded_unix_ms: crate::service::unix_ms(),
        };
        if let Err(e) = rows.record_flight_log(drone, flight, &log) {
            // Keep the bytes as a part file: a re-offer finds every chunk and records it.
            let _ = std::fs::rename(&fin, &part);
            return Err(format!("flight history: {e}"));
        }
        let _ = std::fs::remove_file(self.offer_path(drone, flight));
        tracing::info!(%drone, %flight, bytes = log.bytes, sha256 = %log.sha256, "flight log uploaded");
        Ok(UploadStatus::of(
            flight,
            &vec![true; p.offer.chunks() as usize],
            true,
        ))
    }
}

/// The drone and flight ids a flight log's `skylane.flight` metadata names (read record by
/// record: a log cut short by a power cut still has it); `Err` when `data` is not an MCAP
/// flight log.
pub fn log_names(data: &[u8]) -> Result<(String, String), String> {
    let reader = mcap::read::LinearReader::new_with_options(
        data,
        mcap::read::Options::IgnoreEndMagic.into(),
    )
    .map_err(|e| format!("not an MCAP file: {e}"))?;
    for rec in reader {
        let rec = rec.map_err(|e| format!("MCAP record: {e}"))?;
        if let mcap::records::Record::Metadata(m) = rec {
            if m.name != "skylane.flight" {
                continue;
            }
            let get = |k: &str| m.metadata.get(k).cloned().unwrap_or_default();
            return Ok((get("drone_id"), get("flight_id")));
        }
    }
    Err("the log has no skylane.flight metadata (not a flight log)".into())
}

/// Checks that `data` is an MCAP flight log whose `skylane.flight` metadata names `drone`
/// and `flight`.
pub fn check_log_names(data: &[u8], drone: &str, flight: &str) -> Result<(), String> {
    let (d, f) = log_names(data)?;
    if d != drone || f != flight {
        return Err(format!("the log names flight {f:?} of drone {d:?}"));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use skylane_zenoh::defaults::MIN_UPLOAD_CHUNK_BYTES;
    use std::collections::{HashMap, HashSet};

    /// The flight history's answers, in memory (the SQL side is tested in `store`).
    #[derive(Default)]
    struct Rows {
        ended: HashSet<(String, String)>,
        logs: HashMap<(String, String), UploadedLog>,
    }
    impl LogRows for Rows {
        fn has_flight(&mut self, d: &str, f: &str) -> Result<bool, StoreError> {
            Ok(self.ended.contains(&(d.into(), f.into())))
        }
        fn flight_log(&mut self, d: &str, f: &str) -> Result<Option<UploadedLog>, StoreError> {
            Ok(self.logs.get(&(d.into(), f.into())).cloned())
        }
        fn record_flight_log(
            &mut self,
            d: &str,
            f: &str,
            log: &UploadedLog,
        ) -> Result<(), StoreError> {
            self.logs.insert((d.into(), f.into()), log.clone());
            Ok(())
        }
    }

    /// An MCAP flight log of about `pad` bytes naming `drone` and `flight`.
    fn log(drone: &str, flight: &str, pad: usize) -> Vec<u8> {
        let mut w = mcap::Writer::new(std::io::Cursor::new(Vec::new())).expect("writer");
        let mut m = std::collections::BTreeMap::new();
        m.insert("drone_id".to_string(), drone.to_string());
        m.insert("flight_id".to_string(), flight.to_string());
        m.insert("log_version".to_string(), "2".to_string());
        w.write_metadata(&mcap::records::Metadata {
            name: "skylane.flight".into(),
            metadata: m,
        })
        .expect("metadata");
        let mut p = std::collections::BTreeMap::new();
        let filler: String = (0..pad)
            .map(|i| (b'a' + (i * 7 % 26) as u8) as char)
            .collect();
        p.insert("frames".to_string(), filler);
        w.write_metadata(&mcap::records::Metadata {
            name: "pad".into(),
            metadata: p,
        })
        .expect("pad");
        w.finish().expect("finish");
        w.into_inner().into_inner()
    }

    fn setup() -> (tempfile::TempDir, Uploads, Rows, Vec<u8>, UploadOffer) {
        let tmp = tempfile::tempdir().expect("tmp");
        let up = Uploads::new(tmp.path());
        let mut rows = Rows::default();
        rows.ended.insert(("drone-1".into(), "f1".into()));
        let data = log("drone-1", "f1", 60_000);
        let offer = UploadOffer::of("drone-1", "f1", &data, MIN_UPLOAD_CHUNK_BYTES).expect("offer");
        (tmp, up, rows, data, offer)
    }

    fn chunk<'a>(o: &UploadOffer, data: &'a [u8], i: u64) -> &'a [u8] {
        let (s, l) = o.chunk_span(i).expect("span");
        &data[s as usize..(s + l) as usize]
    }

    const OFFER: &str = "skylane/upload/flight/drone-1/f1";

    #[test]
    fn a_log_arrives_in_verified_chunks_and_is_kept_beside_its_row() {
        let (tmp, mut up, mut rows, data, o) = setup();
        let body = serde_json::to_vec(&o).expect("json");
        let s = up.answer(OFFER, &body, &mut rows).expect("offer taken");
        assert_eq!(s.missing, vec![[0, o.chunks()]]);
        assert!(o.chunks() >= 4);
        // A corrupted chunk is refused and stays missing (the drone sends it again).
        let mut bad = chunk(&o, &data, 1).to_vec();
        bad[100] ^= 0xff;
        let s = up
            .answer(&format!("{OFFER}/1"), &bad, &mut rows)
            .expect("answered");
        assert!(
            s.refused.as_deref().is_some_and(|r| r.contains("sha256")),
            "{s:?}"
        );
        assert!(s.missing_indices(o.chunks()).contains(&1));
        // Then every chunk, in any order.
        let mut last = None;
        for i in (0..o.chunks()).rev() {
            last = Some(
                up.answer(&format!("{OFFER}/{i}"), chunk(&o, &data, i), &mut rows)
                    .expect("chunk"),
            );
        }
        let s = last.expect("status");
        assert!(s.complete && s.missing.is_empty(), "{s:?}");
        let kept = tmp.path().join("flight-logs/drone-1/f1.mcap");
        assert_eq!(std::fs::read(&kept).expect("kept"), data);
        assert!(!tmp.path().join("flight-logs/drone-1/f1.mcap.part").exists());
        let row = rows
            .logs
            .get(&("drone-1".into(), "f1".into()))
            .expect("row");
        assert_eq!(
            (row.bytes, row.sha256.as_str()),
            (data.len() as u64, o.sha256.as_str())
        );
        assert_eq!(row.file, "flight-logs/drone-1/f1.mcap");
        // The same log again: complete at once; another log for the flight: refused.
        let again = up.answer(OFFER, &body, &mut rows).expect("again");
        assert!(again.complete);
        let other = UploadOffer::of(
            "drone-1",
            "f1",
            &log("drone-1", "f1", 9_000),
            MIN_UPLOAD_CHUNK_BYTES,
        )
        .expect("other");
        let e = up
            .answer(OFFER, &serde_json::to_vec(&other).expect("json"), &mut rows)
            .expect_err("a second log");
        assert!(e.contains("already has an uploaded log"), "{e}");
    }

    #[test]
    fn a_restarted_ground_knows_what_it_holds_and_asks_only_the_rest() {
        let (tmp, mut up, mut rows, data, o) = setup();
        let body = serde_json::to_vec(&o).expect("json");
        up.answer(OFFER, &body, &mut rows).expect("offer");
        for i in [0, 2] {
            up.answer(&format!("{OFFER}/{i}"), chunk(&o, &data, i), &mut rows)
                .expect("chunk");
        }
        // A new service on the same state folder: the part file's verified chunks count.
        let mut up2 = Uploads::new(tmp.path());
        let s = up2.answer(OFFER, &body, &mut rows).expect("re-offer");
        let missing = s.missing_indices(o.chunks());
        assert!(
            !missing.contains(&0) && !missing.contains(&2),
            "{missing:?}"
        );
        assert_eq!(missing.len() as u64, o.chunks() - 2);
        // A chunk straight after a restart, without an offer first, is taken too.
        let mut up3 = Uploads::new(tmp.path());
        let s = up3
            .answer(&format!("{OFFER}/1"), chunk(&o, &data, 1), &mut rows)
            .expect("chunk after restart");
        assert_eq!(s.missing_indices(o.chunks()).len() as u64, o.chunks() - 3);
    }

    #[test]
    fn nothing_a_peer_sends_is_trusted() {
        let (tmp, mut up, mut rows, data, o) = setup();
        let body = serde_json::to_vec(&o).expect("json");
        // Keys: traversal, wildcards, bad indices.
        for key in [
            "skylane/upload/flight/drone-1/..",
            "skylane/upload/flight/drone-1/.f1",
            "skylane/upload/flight/Drone-1/f1",
            "skylane/upload/flight/drone-1/f1/-1",
            "skylane/upload/flight/drone-1/f1/+1",
            "skylane/upload/flight/drone-1/f1/1/2",
            "skylane/upload/flight/drone-1",
            "skylane/other/drone-1/f1",
        ] {
            assert!(up.answer(key, &body, &mut rows).is_err(), "{key}");
        }
        // An offer naming another drone or flight than its key.
        let e = up
            .answer("skylane/upload/flight/drone-2/f1", &body, &mut rows)
            .expect_err("another drone's key");
        assert!(e.contains("the key flight f1 of drone drone-2"), "{e}");
        // A flight the history does not have.
        rows.ended.clear();
        let e = up
            .answer(OFFER, &body, &mut rows)
            .expect_err("unknown flight");
        assert!(e.contains("no ended flight"), "{e}");
        rows.ended.insert(("drone-1".into(), "f1".into()));
        // A chunk before any offer; an index past the end; a short chunk.
        let e = up
            .answer(&format!("{OFFER}/0"), chunk(&o, &data, 0), &mut rows)
            .expect_err("no offer");
        assert!(e.contains("offer it first"), "{e}");
        up.answer(OFFER, &body, &mut rows).expect("offer");
        let e = up
            .answer(&format!("{OFFER}/{}", o.chunks()), b"x", &mut rows)
            .expect_err("past the end");
        assert!(e.contains("chunks"), "{e}");
        let s = up
            .answer(&format!("{OFFER}/0"), &chunk(&o, &data, 0)[..10], &mut rows)
            .expect("answered");
        assert!(s.refused.is_some());
        // Nothing was written outside the drone's folder.
        let names: Vec<String> = std::fs::read_dir(tmp.path().join("flight-logs"))
            .expect("dir")
            .map(|e| e.expect("entry").file_name().to_string_lossy().into_owned())
            .collect();
        assert_eq!(names, ["drone-1"]);
    }

    #[test]
    fn a_log_naming_another_drone_or_flight_is_refused_whole() {
        let (tmp, mut up, mut rows, _, _) = setup();
        // drone-1 uploads, under its own key, a log drone-2 flew.
        let theirs = log("drone-2", "f1", 30_000);
        let o = UploadOffer::of("drone-1", "f1", &theirs, MIN_UPLOAD_CHUNK_BYTES).expect("offer");
        up.answer(OFFER, &serde_json::to_vec(&o).expect("json"), &mut rows)
            .expect("offer");
        let mut last = Ok(UploadStatus::of("f1", &[], false));
        for i in 0..o.chunks() {
            last = up.answer(&format!("{OFFER}/{i}"), chunk(&o, &theirs, i), &mut rows);
        }
        let e = last.expect_err("refused at the end");
        assert!(e.contains("drone \"drone-2\""), "{e}");
        assert!(rows.logs.is_empty());
        assert!(!tmp.path().join("flight-logs/drone-1/f1.mcap").exists());
        assert!(!tmp.path().join("flight-logs/drone-1/f1.mcap.part").exists());
        assert!(check_log_names(b"not mcap", "drone-1", "f1").is_err());
    }

    #[test]
    fn a_drone_has_a_bounded_number_of_uploads_in_progress() {
        let (_tmp, mut up, mut rows, _, _) = setup();
        for n in 0..=MAX_PENDING_UPLOADS_PER_DRONE {
            let f = format!("g{n}");
            rows.ended.insert(("drone-1".into(), f.clone()));
            let d = log("drone-1", &f, 20_000);
            let o = UploadOffer::of("drone-1", &f, &d, MIN_UPLOAD_CHUNK_BYTES).expect("offer");
            let r = up.answer(
                &format!("skylane/upload/flight/drone-1/{f}"),
                &serde_json::to_vec(&o).expect("json"),
                &mut rows,
            );
            assert_eq!(r.is_ok(), n < MAX_PENDING_UPLOADS_PER_DRONE, "{n}: {r:?}");
        }
    }
}
