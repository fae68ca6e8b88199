//! The telemetry service: subscribes to its drones' telemetry (`skylane/telemetry/<drones>`,
//! every drone by default, one key expression per shard), liveliness and camera thumbnails,
//! feeds an [`Aggregator`] with the flights in progress, and keeps the history in a
//! database ([`crate::store`]): a writer thread ([`history_loop`]) commits every ended flight
//! as a row (with its path) and checkpoints the flights in progress every checkpoint
//! interval, from which a restarted service resumes. It answers the fleet report on
//! `keys::TELEMETRY_REPORT` ([`ReportQuery`]: the flights in memory and the database's) and
//! the rollout gate on `keys::TELEMETRY_ROLLOUT` ([`GateQuery`]), and serves the live view
//! ([`crate::live`]: the dashboard and the Foxglove feed) from the same aggregator.
//!
//! ## Memory is bounded by the flights in progress
//! An ended flight stays in memory only until it is written and quiet for the linger time
//! (late samples, the live view); while the database is away the ended flights wait in
//! memory, at most [`WRITE_QUEUE`] of them (further new flights are then dropped and
//! counted, `db_backlog`), and are written when it returns. There is no lifetime cap:
//! a drone's rates are ([`crate::fair`]).
//!
//! ## It asks for what it missed
//! Zenoh delivers reliably hop by hop only; once a second the service asks each drone whose
//! flight misses samples (and still sends) to put them again ([`Aggregator::resend_due`],
//! `skylane_core::wire::ResendRequest` on `keys::telemetry_resend`, bounded by the
//! `RESEND_*` numbers of [`crate::defaults`]); they come back as late samples. A drone
//! closing its link asks in turn what the ground lacks of its flight (a query on
//! `keys::telemetry_receipt`): the answer ([`Aggregator::receipt`]) names the gaps and
//! everything past the newest sample the ground has, so the flight's last samples, which
//! no later sample shows missing, are put again too. The query goes through the ingest
//! queue behind the samples that came before it, so it is answered from all of them.
//!
//! ## It trusts nothing it receives
//! - a sample names its route by name only: the route is the file of that name in the
//!   routes folder ([`Route::by_name`]), never a path the sender chose;
//! - a sample bigger than [`MAX_TELEMETRY_SAMPLE_BYTES`] is dropped unread; one on another
//!   drone's key, of an unknown version, unparsable or with a non-finite number is refused;
//! - new drones are capped ([`MAX_DRONES`]); a drone's samples and new flights are rated
//!   per drone ([`crate::fair`]): over its rate it is throttled and counted, never cut off;
//! - sequence numbers cannot overflow, and an absurd jump is refused, not counted as loss;
//! - every refusal and drop is counted in the report ([`FleetReport::rejected_samples`],
//!   [`Dropped`]) and logged at 1, 2, 4, 8, ... of a kind (a flood does not flood the log);
//! - an older version's state file that does not parse is moved aside
//!   (`fleet-state.json.corrupt-<time>`) with the reason logged; a database file that is
//!   not one stops the start, naming it, and is never replaced.
//!
//! ## Nothing slow on the runtime's workers
//! Zenoh's callbacks only check a sample's size and queue it ([`INGEST_QUEUE`]); one ingest
//! thread parses and aggregates (reading a route file the first time a route is named).
//! Report and gate queries run on Tokio's blocking pool, holding the aggregator's lock only
//! while the flights in memory are copied out (the database is read without it); the
//! writer thread holds it only to take what is due and to mark it written.

use crate::defaults::{
    INGEST_QUEUE, MAX_DRONES, MAX_LIVE_FLIGHTS_PER_DRONE, MAX_RESEND_ASKS, MAX_UNKNOWN_ROUTES,
    RESEND_CHECK, RESEND_FRESH, RESEND_RETRY, STALE_FLIGHT, WRITE_QUEUE,
};
use crate::fair::{Bucket, RateLimits, SampleGate};
use crate::flight::{FlightTracker, Pushed};
use crate::foxfeed::FoxgloveFeed;
use crate::http::{Dashboard, HttpServer};
use crate::live::LiveModel;
use crate::report::{Dropped, FleetReport, FlightReport};
use crate::store::{Checkpoint, DbSpec, FlightFilter, Store};
use crate::thumbs::Thumbnails;
use skylane_core::keys;
use skylane_core::rollout::{
    GateFlight, GateFlightsReply, GateQuery, RolloutState, VersionFiguresReply, GATE_QUERY_VERSION,
    ROLLOUT_VERSION,
};
use skylane_core::wire::{
    check_version, ReceiptQuery, ResendRequest, TelemetrySample, MAX_RESEND_RANGES,
    MAX_RESEND_REQUEST_BYTES, MAX_TELEMETRY_SAMPLE_BYTES, RESEND_VERSION, TELEMETRY_VERSION,
};
use skylane_core::{Route, RouteError};
use std::collections::{BTreeMap, HashMap, HashSet, VecDeque};
use std::path::{Path, PathBuf};
use std::sync::mpsc::{sync_channel, Receiver, SyncSender, TrySendError};
use std::sync::{Arc, Mutex};
use std::time::Duration;
use zenoh::Wait as _;

/// File name of the JSON state older versions saved in the state folder: imported into the
/// database once on first start, then renamed `fleet-state.json.imported-<time>`.
pub const STATE_FILE: &str = "fleet-state.json";
/// Default interval between two checkpoints.
pub const DEFAULT_CHECKPOINT_INTERVAL: Duration = crate::defaults::CHECKPOINT_INTERVAL;
/// Flights that left memory remembered (so a late sample of one is not a new flight).
pub const RECENT_ENDED: usize = 65_536;

/// Errors of the service.
#[derive(Debug, thiserror::Error)]
pub enum TelemetryError {
    /// Zenoh failed.
    #[error("zenoh: {0}")]
    Zenoh(String),
    /// The dashboard could not start.
    #[error(transparent)]
    Http(#[from] crate::http::HttpError),
    /// The Foxglove feed could not start.
    #[error(transparent)]
    Foxglove(#[from] crate::foxfeed::FeedError),
    /// The flight history database failed.
    #[error(transparent)]
    Store(#[from] crate::store::StoreError),
    /// The state file could not be read or written.
    #[error("state {path}: {message}")]
    State {
        /// The file.
        path: PathBuf,
        /// What failed.
        message: String,
    },
    /// A thread or blocking task failed.
    #[error("telemetry task: {0}")]
    Task(String),
}

fn zerr(e: impl std::fmt::Display) -> TelemetryError {
    TelemetryError::Zenoh(e.to_string())
}

/// Why a sample was refused or dropped.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum SampleError {
    /// Not a telemetry sample.
    #[error("unparsable sample: {0}")]
    Parse(String),
    /// Unknown format version.
    #[error(transparent)]
    Version(#[from] skylane_core::wire::VersionError),
    /// The sample's drone id differs from the key it came on.
    #[error("sample of drone {sample:?} published on the key of {key:?}")]
    WrongKey {
        /// Drone id in the key.
        key: String,
        /// Drone id in the sample.
        sample: String,
    },
    /// Bigger than [`MAX_TELEMETRY_SAMPLE_BYTES`].
    #[error("sample of {bytes} bytes (the limit is {MAX_TELEMETRY_SAMPLE_BYTES})")]
    TooLarge {
        /// Its size.
        bytes: usize,
    },
    /// A position or time that is not a finite number.
    #[error("sample {seq} has a position or time that is not a finite number")]
    NotFinite {
        /// Its sequence number.
        seq: u64,
    },
    /// Over one of the service's limits.
    #[error("dropped: {0}")]
    OverLimit(&'static str),
    /// A sequence number too far past the flight's next one.
    #[error("sequence number {seq} is implausibly far past {next}")]
    ImplausibleSeq {
        /// The sample's.
        seq: u64,
        /// The flight's next expected.
        next: u64,
    },
}

/// What the aggregator knows of one drone: its flights in memory and its new-flight rate.
#[derive(Debug, Clone, Copy)]
struct DroneUse {
    live_flights: usize,
    new_flights: Bucket,
}

/// Asks the database whether a flight ended and was written already (drone, flight).
pub type HistoryProbe = Box<dyn FnMut(&str, &str) -> bool + Send>;

/// A [`HistoryProbe`], for `Debug`.
struct Probe(Option<HistoryProbe>);

impl std::fmt::Debug for Probe {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(if self.0.is_some() {
            "Probe(db)"
        } else {
            "Probe(none)"
        })
    }
}

/// What is due for the database now ([`Aggregator::due`]).
#[derive(Debug, Default)]
pub struct Due {
    /// Ended flights (with their paths) to write as rows, each with its change counter.
    pub rows: Vec<(FlightReport, u64)>,
    /// Flights in progress to checkpoint, each with its change counter.
    pub checkpoints: Vec<(Checkpoint, u64)>,
    /// The counters changed (save the service state).
    pub state: Option<ServiceState>,
}

/// The service's own counters and the registry's rollout states, saved per shard.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ServiceState {
    /// Samples refused.
    pub rejected: u64,
    /// Samples dropped, by reason.
    pub dropped: Dropped,
    /// Samples throttled per drone.
    #[serde(default)]
    pub throttled: BTreeMap<String, u64>,
    /// Rollout states.
    #[serde(default)]
    pub rollouts: Vec<RolloutState>,
    /// Drones seen.
    #[serde(default)]
    pub drones: Vec<String>,
}

/// Every flight's tracker, liveliness, and the route files.
#[derive(Debug)]
pub struct Aggregator {
    routes_dir: PathBuf,
    routes: HashMap<String, Option<Route>>,
    unknown_routes: usize,
    flights: BTreeMap<(String, String), FlightTracker>,
    drones: HashMap<String, DroneUse>,
    alive: BTreeMap<String, bool>,
    rejected: u64,
    dropped: Dropped,
    changes: u64,
    /// When each flight's latest sample arrived, milliseconds since the Unix epoch.
    arrivals: HashMap<(String, String), u64>,
    /// Each route's rollout as the registry last announced it.
    rollouts: BTreeMap<String, RolloutState>,
    /// Resend requests made per flight: how many, and when the last was (Unix ms).
    resends: HashMap<(String, String), (u32, u64)>,
    /// The per-drone rates.
    limits: RateLimits,
    /// Samples throttled per drone (over its sample or flight rate).
    throttled: BTreeMap<String, u64>,
    /// Flights that left memory for the database, newest last (bounded by
    /// [`RECENT_ENDED`]).
    recent_ended: VecDeque<(String, String)>,
    recent_set: HashSet<(String, String)>,
    /// Asks the database about a flight not in memory.
    probe: Probe,
    /// Each flight's change counter when its row was last written.
    written: HashMap<(String, String), u64>,
    /// Counter changes when the service state was last saved.
    state_saved: u64,
    state_changes: u64,
}

/// Largest rollout state accepted from the registry, bytes (its decisions grow with the
/// route's history; beyond this it is dropped and logged).
pub const MAX_ROLLOUT_STATE_BYTES: usize = 256 * 1024;

/// Milliseconds since the Unix epoch, now (0 before 1970).
pub fn unix_ms() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_millis() as u64)
        .unwrap_or(0)
}

/// Logs at the 1st, 2nd, 4th, 8th, ... occurrence of a kind.
fn worth_logging(count: u64) -> bool {
    count.is_power_of_two()
}

impl Aggregator {
    /// An empty aggregator reading route files from `routes_dir`.
    pub fn new(routes_dir: impl Into<PathBuf>) -> Self {
        Self {
            routes_dir: routes_dir.into(),
            routes: HashMap::new(),
            unknown_routes: 0,
            flights: BTreeMap::new(),
            drones: HashMap::new(),
            alive: BTreeMap::new(),
            rejected: 0,
            dropped: Dropped::default(),
            changes: 0,
            arrivals: HashMap::new(),
            rollouts: BTreeMap::new(),
            resends: HashMap::new(),
            limits: RateLimits::default(),
            throttled: BTreeMap::new(),
            recent_ended: VecDeque::new(),
            recent_set: HashSet::new(),
            probe: Probe(None),
            written: HashMap::new(),
            state_saved: 0,
            state_changes: 1,
        }
    }

    /// The aggregator with these per-drone rates.
    pub fn with_limits(mut self, limits: RateLimits) -> Self {
        self.limits = limits;
        self
    }

    /// Asks `probe` whether a flight not in memory already ended and was written (its late
    /// samples are then dropped, counted `after_end`, rather than starting it again).
    pub fn set_history_probe(&mut self, probe: HistoryProbe) {
        self.probe = Probe(Some(probe));
    }

    /// Counts `n` samples of `drone` throttled before they reached the queue.
    pub fn count_throttled(&mut self, drone: &str, n: u64) {
        self.dropped.throttled = self.dropped.throttled.saturating_add(n);
        if self.drones.contains_key(drone) || self.throttled.len() < MAX_DRONES {
            *self.throttled.entry(drone.to_string()).or_default() += n;
        }
        self.changes += 1;
        self.state_changes += 1;
    }

    /// The route `name` of the routes folder, or none (a bad name, no such file).
    fn route(&mut self, name: &str) -> Option<Route> {
        if let Some(r) = self.routes.get(name) {
            return r.clone();
        }
        match Route::by_name(name, &self.routes_dir) {
            Ok(r) => {
                self.routes.insert(name.into(), Some(r.clone()));
                Some(r)
            }
            Err(RouteError::BadName { .. }) => {
                // Not a name at all: never looked up, never remembered.
                tracing::warn!(route = %name.chars().take(64).collect::<String>(), "not a route name: the flight gets no metrics");
                None
            }
            Err(e) => {
                tracing::warn!(
                    route = name,
                    "route unknown, flights on it get no metrics: {e}"
                );
                if self.unknown_routes < MAX_UNKNOWN_ROUTES {
                    self.unknown_routes += 1;
                    self.routes.insert(name.into(), None);
                }
                None
            }
        }
    }

    /// Admits drone `id` (within [`MAX_DRONES`]); false when it is new and there is no room.
    fn admit_drone(&mut self, id: &str) -> bool {
        if self.drones.contains_key(id) {
            return true;
        }
        if self.drones.len() >= MAX_DRONES {
            return false;
        }
        let l = self.limits;
        self.drones.insert(
            id.to_string(),
            DroneUse {
                live_flights: 0,
                new_flights: Bucket::new(l.flights_per_hour / 3600.0, l.flight_burst, unix_ms()),
            },
        );
        self.state_changes += 1;
        true
    }

    fn drop_sample(&mut self, e: SampleError) -> SampleError {
        let count = match &e {
            SampleError::OverLimit("drones") => {
                self.dropped.unknown_drones += 1;
                self.dropped.unknown_drones
            }
            SampleError::OverLimit("flights") => {
                self.dropped.unknown_flights += 1;
                self.dropped.unknown_flights
            }
            SampleError::OverLimit("flight rate") => {
                self.dropped.throttled += 1;
                self.dropped.throttled
            }
            SampleError::OverLimit("ended") => {
                self.dropped.after_end += 1;
                self.dropped.after_end
            }
            SampleError::OverLimit("database backlog") => {
                self.dropped.db_backlog += 1;
                self.dropped.db_backlog
            }
            SampleError::OverLimit(_) => {
                self.dropped.over_budget += 1;
                self.dropped.over_budget
            }
            SampleError::ImplausibleSeq { .. } => {
                self.dropped.implausible_seq += 1;
                self.dropped.implausible_seq
            }
            SampleError::NotFinite { .. } => {
                self.dropped.not_finite += 1;
                self.dropped.not_finite
            }
            SampleError::TooLarge { .. } => {
                self.dropped.oversized += 1;
                self.dropped.oversized
            }
            _ => {
                self.rejected += 1;
                self.rejected
            }
        };
        self.changes += 1;
        self.state_changes += 1;
        if worth_logging(count) {
            tracing::warn!(count, "telemetry refused: {e}");
        }
        e
    }

    /// Whether flight `k` left memory already (ended and written): asks the database the
    /// first time.
    fn already_ended(&mut self, k: &(String, String)) -> bool {
        if self.recent_set.contains(k) {
            return true;
        }
        let found = self.probe.0.as_mut().is_some_and(|p| p(&k.0, &k.1));
        if found {
            self.remember_ended(k.clone());
        }
        found
    }

    fn remember_ended(&mut self, k: (String, String)) {
        if self.recent_set.insert(k.clone()) {
            self.recent_ended.push_back(k);
            while self.recent_ended.len() > RECENT_ENDED {
                if let Some(old) = self.recent_ended.pop_front() {
                    self.recent_set.remove(&old);
                }
            }
        }
    }

    /// Ended flights in memory not yet written to the database.
    pub fn unwritten(&self) -> usize {
        self.flights
            .iter()
            .filter(|(k, t)| {
                t.ended_unix_ms().is_some() && self.written.get(*k) != Some(&t.generation())
            })
            .count()
    }

    /// Takes one parsed sample (within the service's limits).
    pub fn ingest(&mut self, s: &TelemetrySample) -> Result<(), SampleError> {
        let finite = s.time_s.is_finite()
            && s.pose.x.is_finite()
            && s.pose.y.is_finite()
            && s.pose.z.is_finite()
            && s.pose.yaw.is_finite();
        if !finite {
            return Err(self.drop_sample(SampleError::NotFinite { seq: s.seq }));
        }
        if !self.admit_drone(&s.drone_id) {
            return Err(self.drop_sample(SampleError::OverLimit("drones")));
        }
        let k = (s.drone_id.clone(), s.flight_id.clone());
        let now = unix_ms();
        if !self.flights.contains_key(&k) {
            if self.already_ended(&k) {
                return Err(self.drop_sample(SampleError::OverLimit("ended")));
            }
            // Flights of the drone still in progress (ended ones lingering do not count).
            let live = self
                .flights
                .range((s.drone_id.clone(), String::new())..)
                .take_while(|((d, _), _)| d == &s.drone_id)
                .filter(|(_, t)| t.ended_unix_ms().is_none())
                .count();
            if live >= MAX_LIVE_FLIGHTS_PER_DRONE {
                return Err(self.drop_sample(SampleError::OverLimit("flights")));
            }
            if self.flights.len() >= WRITE_QUEUE && self.unwritten() >= WRITE_QUEUE {
                return Err(self.drop_sample(SampleError::OverLimit("database backlog")));
            }
            let allowed = self
                .drones
                .get_mut(&s.drone_id)
                .is_some_and(|u| u.new_flights.take(now));
            if !allowed {
                *self.throttled.entry(s.drone_id.clone()).or_default() += 1;
                let e = self.drop_sample(SampleError::OverLimit("flight rate"));
                if worth_logging(self.throttled.get(&s.drone_id).copied().unwrap_or(0)) {
                    tracing::warn!(drone = %s.drone_id, "drone over its flight rate: new flight throttled");
                }
                return Err(e);
            }
            let route = self.route(&s.route);
            let mut t = FlightTracker::new(&s.drone_id, &s.flight_id, &s.route, route.as_ref());
            t.note_start(now);
            self.flights.insert(k.clone(), t);
            if let Some(u) = self.drones.get_mut(&s.drone_id) {
                u.live_flights += 1;
            }
        }
        let pushed = self.flights.get_mut(&k).map(|t| (t.push(s), t.next_seq()));
        if let Some((Pushed::Implausible, next)) = pushed {
            return Err(self.drop_sample(SampleError::ImplausibleSeq { seq: s.seq, next }));
        }
        if let Some(t) = self.flights.get_mut(&k) {
            t.note_end(now);
        }
        self.arrivals.insert(k, now);
        self.alive.entry(s.drone_id.clone()).or_insert(false);
        self.changes += 1;
        Ok(())
    }

    /// The resend requests due at `now_ms`, each with the drone to ask: one per flight that
    /// misses samples, whose samples still arrive (within [`RESEND_FRESH`]), last asked at
    /// least [`RESEND_RETRY`] ago and fewer than [`MAX_RESEND_ASKS`] times. Each asks for
    /// the flight's first [`MAX_RESEND_RANGES`] missing ranges.
    pub fn resend_due(&mut self, now_ms: u64) -> Vec<(String, ResendRequest)> {
        let fresh = RESEND_FRESH.as_millis() as u64;
        let retry = RESEND_RETRY.as_millis() as u64;
        let mut due = Vec::new();
        for (k, arrived) in &self.arrivals {
            if now_ms.saturating_sub(*arrived) > fresh {
                continue;
            }
            let Some(t) = self.flights.get(k) else {
                continue;
            };
            if t.missing().is_empty() {
                continue;
            }
            let (asked, last) = self.resends.get(k).copied().unwrap_or((0, 0));
            if asked >= MAX_RESEND_ASKS || (asked > 0 && now_ms.saturating_sub(last) < retry) {
                continue;
            }
            self.resends.insert(k.clone(), (asked + 1, now_ms));
            let ranges = t
                .missing()
                .iter()
                .take(MAX_RESEND_RANGES)
                .map(|r| [r.start, r.end])
                .collect();
            due.push((
                k.0.clone(),
                ResendRequest {
                    format_version: RESEND_VERSION,
                    flight_id: k.1.clone(),
                    ranges,
                },
            ));
        }
        due
    }

    /// What the service lacks of `drone_id`'s flight `flight_id`: its missing ranges and
    /// everything past its newest sample (everything for a flight it never heard of). A
    /// drone asks only about its own flights (the router's access control), and is told
    /// only about them.
    pub fn receipt(&self, drone_id: &str, flight_id: &str) -> ResendRequest {
        let k = (drone_id.to_string(), flight_id.to_string());
        match self.flights.get(&k) {
            Some(t) => {
                let missing: Vec<[u64; 2]> = t.missing().iter().map(|r| [r.start, r.end]).collect();
                ResendRequest::receipt(flight_id, &missing, t.next_seq())
            }
            None => ResendRequest::receipt(flight_id, &[], 0),
        }
    }

    /// Takes one sample as it came on `key` (JSON); refused and dropped samples are counted.
    pub fn ingest_bytes(&mut self, key: &str, payload: &[u8]) -> Result<(), SampleError> {
        if payload.len() > MAX_TELEMETRY_SAMPLE_BYTES {
            return Err(self.drop_sample(SampleError::TooLarge {
                bytes: payload.len(),
            }));
        }
        match parse_sample(key, payload) {
            Ok(s) => self.ingest(&s),
            Err(e) => Err(self.drop_sample(e)),
        }
    }

    /// Counts a sample the service could not even queue (overload).
    pub fn count_overload(&mut self, n: u64) {
        self.dropped.overload += n;
        self.changes += 1;
        self.state_changes += 1;
    }

    /// What is due for the database at `now_ms`: the rows of ended flights (and of flights
    /// not heard from for [`STALE_FLIGHT`]) that changed since written, the checkpoints of
    /// the flights in progress that changed, and the service state when it changed.
    pub fn due(&self, now_ms: u64) -> Due {
        let stale = STALE_FLIGHT.as_millis() as u64;
        let mut due = Due::default();
        for (k, t) in &self.flights {
            let quiet = now_ms.saturating_sub(self.arrivals.get(k).copied().unwrap_or(0));
            let ended = t.ended_unix_ms().is_some() || t.is_final() || quiet >= stale;
            if ended {
                if self.written.get(k) != Some(&t.generation()) {
                    let mut r = t.report(false);
                    r.ended_unix_ms.get_or_insert(now_ms);
                    due.rows.push((r, t.generation()));
                }
            } else if let Some(c) = t.checkpoint() {
                due.checkpoints.push((c, t.generation()));
            }
        }
        if self.state_changes != self.state_saved {
            due.state = Some(self.service_state());
        }
        due
    }

    /// The service state to save.
    pub fn service_state(&self) -> ServiceState {
        ServiceState {
            rejected: self.rejected,
            dropped: self.dropped,
            throttled: self.throttled.clone(),
            rollouts: self.rollouts(),
            drones: self.alive.keys().cloned().collect(),
        }
    }

    /// Marks what [`Aggregator::due`] gave as written (the database committed it).
    pub fn mark_written(&mut self, due: &Due) {
        for (r, gen) in &due.rows {
            self.written
                .insert((r.drone_id.clone(), r.flight_id.clone()), *gen);
        }
        for (c, gen) in &due.checkpoints {
            let k = (c.report.drone_id.clone(), c.report.flight_id.clone());
            if let Some(t) = self.flights.get_mut(&k) {
                t.checkpointed(c.first + c.points.len(), *gen);
            }
        }
        if due.state.is_some() {
            // Changes made since the state was read are saved next time.
            self.state_saved = self.state_changes;
        }
    }

    /// Removes from memory the flights written and quiet for `linger_ms` (ended) or
    /// [`STALE_FLIGHT`] (never ended); how many.
    pub fn evict(&mut self, now_ms: u64, linger_ms: u64) -> usize {
        let stale = STALE_FLIGHT.as_millis() as u64;
        let gone: Vec<(String, String)> = self
            .flights
            .iter()
            .filter(|(k, t)| {
                let quiet = now_ms.saturating_sub(self.arrivals.get(*k).copied().unwrap_or(0));
                let ended = t.ended_unix_ms().is_some() || t.is_final();
                self.written.get(*k) == Some(&t.generation())
                    && ((ended && quiet >= linger_ms) || quiet >= stale)
            })
            .map(|(k, _)| k.clone())
            .collect();
        for k in &gone {
            self.flights.remove(k);
            self.arrivals.remove(k);
            self.resends.remove(k);
            self.written.remove(k);
            if let Some(u) = self.drones.get_mut(&k.0) {
                u.live_flights = u.live_flights.saturating_sub(1);
            }
            self.remember_ended(k.clone());
        }
        if !gone.is_empty() {
            self.changes += 1;
        }
        gone.len()
    }

    /// Records a drone's liveliness (a new drone within [`MAX_DRONES`]).
    pub fn set_alive(&mut self, drone_id: &str, alive: bool) {
        if !self.admit_drone(drone_id) {
            self.dropped.unknown_drones += 1;
            return;
        }
        self.alive.insert(drone_id.into(), alive);
        self.changes += 1;
    }

    /// Records a route's rollout state as the registry announced it on `key`: refused when it
    /// does not parse, is of another format version, or names another route than its key.
    pub fn set_rollout(&mut self, key: &str, payload: &[u8]) -> Result<(), String> {
        if payload.len() > MAX_ROLLOUT_STATE_BYTES {
            return Err(format!(
                "{} bytes, over {MAX_ROLLOUT_STATE_BYTES}",
                payload.len()
            ));
        }
        let st: RolloutState = serde_json::from_slice(payload).map_err(|e| e.to_string())?;
        check_version("rollout state", st.format_version, ROLLOUT_VERSION)
            .map_err(|e| e.to_string())?;
        if key != keys::rollout(&st.route) || !skylane_core::valid_route_name(&st.route) {
            return Err(format!("route {:?} on key {key}", st.route));
        }
        if self.rollouts.get(&st.route) != Some(&st) {
            self.rollouts.insert(st.route.clone(), st);
            self.changes += 1;
            self.state_changes += 1;
        }
        Ok(())
    }

    /// Each route's rollout as the registry last announced it.
    pub fn rollouts(&self) -> Vec<RolloutState> {
        self.rollouts.values().cloned().collect()
    }

    /// The live figures per route and model version, for the rollout controller.
    pub fn version_figures(&self) -> VersionFiguresReply {
        let flights: Vec<crate::report::FlightReport> =
            self.flights.values().map(|t| t.report(false)).collect();
        VersionFiguresReply {
            format_version: ROLLOUT_VERSION,
            generated_unix_s: unix_ms() / 1000,
            versions: crate::report::version_figures(&flights),
        }
    }

    /// The ended flights in memory that answer the rollout gate's query `q` (see
    /// [`crate::report::FlightReport::gate_flight`]); the database holds the others.
    pub fn gate_flights_in_memory(&self, q: &GateQuery) -> Vec<GateFlight> {
        self.flights
            .values()
            .filter(|t| t.route() == q.route && t.ended_unix_ms().is_some())
            .filter_map(|t| t.report_without_path(false).gate_flight())
            .filter(|g| crate::report::gate_matches(q, g))
            .collect()
    }

    /// The answer to the gate's query from memory alone (no database).
    pub fn gate_flights(&self, q: &GateQuery) -> GateFlightsReply {
        crate::report::gate_reply(self.gate_flights_in_memory(q))
    }

    /// The flights in memory that pass `filter`, with their paths when it asks.
    pub fn flights_matching(&self, filter: &FlightFilter) -> Vec<FlightReport> {
        self.flights
            .values()
            .map(|t| t.report_without_path(self.is_alive(t.drone_id())))
            .filter(|r| filter.matches(r))
            .map(
                |r| match (filter.paths, self.flight(&r.drone_id, &r.flight_id)) {
                    (true, Some(t)) => FlightReport {
                        path: t.path_from(0).to_vec(),
                        ..r
                    },
                    _ => r,
                },
            )
            .collect()
    }

    /// A counter that grows with every change (to skip saving an unchanged state).
    pub fn changes(&self) -> u64 {
        self.changes
    }

    /// What [`FleetReport::build`] needs, copied out (the heavy part of a report that must
    /// hold the aggregator: the flights' paths).
    fn parts(&self) -> ReportParts {
        ReportParts {
            in_memory: 0,
            unwritten: 0,
            throttled: self.throttled.clone(),
            flights: self
                .flights
                .values()
                .map(|t| {
                    let r = t.report(false);
                    let alive = self.alive.get(&r.drone_id).copied().unwrap_or(false);
                    crate::report::FlightReport { alive, ..r }
                })
                .collect(),
            alive: self.alive.clone(),
            rejected: self.rejected,
            dropped: self.dropped,
            rollouts: self.rollouts(),
        }
    }

    /// The fleet report now (of the flights in memory).
    pub fn report(&self) -> FleetReport {
        self.parts().build()
    }

    /// What a report of the flights in memory that pass `filter` needs.
    fn parts_matching(&self, filter: &FlightFilter) -> ReportParts {
        ReportParts {
            throttled: self.throttled.clone(),
            flights: self.flights_matching(filter),
            alive: self.alive.clone(),
            rejected: self.rejected,
            dropped: self.dropped,
            rollouts: self.rollouts(),
            in_memory: 0,
            unwritten: 0,
        }
    }

    /// Every flight's tracker, by (drone, flight).
    pub fn flights(&self) -> impl Iterator<Item = (&(String, String), &FlightTracker)> {
        self.flights.iter()
    }

    /// One flight's tracker.
    pub fn flight(&self, drone_id: &str, flight_id: &str) -> Option<&FlightTracker> {
        self.flights
            .get(&(drone_id.to_string(), flight_id.to_string()))
    }

    /// Whether the drone's liveliness token is present.
    pub fn is_alive(&self, drone_id: &str) -> bool {
        self.alive.get(drone_id).copied().unwrap_or(false)
    }

    /// Every drone seen and whether its liveliness token is present.
    pub fn liveliness(&self) -> &BTreeMap<String, bool> {
        &self.alive
    }

    /// When the latest sample of a flight arrived (ms since the Unix epoch); none for a
    /// flight restored from the saved state and not heard since.
    pub fn last_arrival_ms(&self, key: &(String, String)) -> Option<u64> {
        self.arrivals.get(key).copied()
    }

    /// The route of that name, if its file was found.
    pub fn known_route(&self, name: &str) -> Option<&Route> {
        self.routes.get(name).and_then(Option::as_ref)
    }

    /// Samples refused so far.
    pub fn rejected(&self) -> u64 {
        self.rejected
    }

    /// Resumes a flight in progress from its checkpoint (or an imported state), within the
    /// service's limits; its arrival clock starts now.
    pub fn restore_flight(&mut self, f: &FlightReport) {
        if !self.admit_drone(&f.drone_id) {
            return;
        }
        let k = (f.drone_id.clone(), f.flight_id.clone());
        if self.flights.contains_key(&k) {
            return;
        }
        let route = self.route(&f.route);
        let t = FlightTracker::restore(f, route.as_ref());
        if let Some(u) = self.drones.get_mut(&f.drone_id) {
            u.live_flights += 1;
        }
        self.flights.insert(k.clone(), t);
        self.arrivals.insert(k, unix_ms());
        self.alive.entry(f.drone_id.clone()).or_insert(false);
        self.changes += 1;
    }

    /// Resumes the service's counters and rollout states.
    pub fn restore_state(&mut self, st: &ServiceState) {
        self.rejected = st.rejected;
        self.dropped = st.dropped;
        self.throttled = st.throttled.clone();
        for d in &st.drones {
            if self.admit_drone(d) {
                self.alive.entry(d.clone()).or_insert(false);
            }
        }
        for r in &st.rollouts {
            if skylane_core::valid_route_name(&r.route) {
                self.rollouts.insert(r.route.clone(), r.clone());
            }
        }
        self.state_saved = self.state_changes;
    }

    /// Resumes from a saved report (the JSON state of older versions; liveliness starts
    /// unknown = not alive), within the service's limits: every flight in memory (the
    /// caller writes the ended ones to the database).
    pub fn restore(&mut self, saved: &FleetReport) {
        for f in &saved.flights {
            self.restore_flight(f);
        }
        for d in &saved.drones {
            if self.admit_drone(&d.drone_id) {
                self.alive.entry(d.drone_id.clone()).or_insert(false);
            }
        }
        self.rejected = saved.rejected_samples;
        self.dropped = saved.dropped;
        for r in &saved.rollouts {
            if skylane_core::valid_route_name(&r.route) {
                self.rollouts.insert(r.route.clone(), r.clone());
            }
        }
        self.state_changes += 1;
    }

    /// Samples throttled per drone.
    pub fn throttled(&self) -> &BTreeMap<String, u64> {
        &self.throttled
    }
}

/// A report's parts, copied out of the aggregator.
struct ReportParts {
    in_memory: usize,
    unwritten: usize,
    throttled: BTreeMap<String, u64>,
    flights: Vec<crate::report::FlightReport>,
    alive: BTreeMap<String, bool>,
    rejected: u64,
    dropped: Dropped,
    rollouts: Vec<RolloutState>,
}

impl ReportParts {
    fn build(self) -> FleetReport {
        let mut r = FleetReport::build(self.flights, &self.alive, self.rejected)
            .with_dropped(self.dropped)
            .with_rollouts(self.rollouts);
        r.throttled = self.throttled;
        r
    }
}

/// Parses a sample and checks it came on its own drone's key.
pub fn parse_sample(key: &str, payload: &[u8]) -> Result<TelemetrySample, SampleError> {
    let s: TelemetrySample =
        serde_json::from_slice(payload).map_err(|e| SampleError::Parse(e.to_string()))?;
    check_version("telemetry sample", s.format_version, TELEMETRY_VERSION)?;
    let key_id = key.rsplit('/').next().unwrap_or_default();
    if key_id != s.drone_id {
        return Err(SampleError::WrongKey {
            key: key_id.chars().take(64).collect(),
            sample: s.drone_id.chars().take(64).collect(),
        });
    }
    Ok(s)
}

/// Reads a saved state (a [`FleetReport`] JSON).
pub fn load_state(path: &Path) -> Result<Option<FleetReport>, TelemetryError> {
    match std::fs::read(path) {
        Ok(b) => serde_json::from_slice(&b)
            .map(Some)
            .map_err(|e| TelemetryError::State {
                path: path.into(),
                message: e.to_string(),
            }),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
        Err(e) => Err(TelemetryError::State {
            path: path.into(),
            message: e.to_string(),
        }),
    }
}

/// Reads the saved state to resume from; one that does not parse is moved aside (the reason
/// logged) and the service starts empty. Returns the state and where a corrupt one went.
pub fn load_state_or_set_aside(path: &Path) -> (Option<FleetReport>, Option<PathBuf>) {
    match load_state(path) {
        Ok(r) => (r, None),
        Err(e) => {
            let stamp = std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .map_or(0, |d| d.as_secs());
            let mut aside = path.as_os_str().to_owned();
            aside.push(format!(".corrupt-{stamp}"));
            let aside = PathBuf::from(aside);
            match std::fs::rename(path, &aside) {
                Ok(()) => {
                    tracing::error!(moved_to = %aside.display(), "the saved state does not load ({e}): moved aside, starting empty");
                    (None, Some(aside))
                }
                Err(re) => {
                    tracing::error!("the saved state does not load ({e}) and cannot be moved aside ({re}): starting empty");
                    (None, None)
                }
            }
        }
    }
}

/// Settings of the service.
#[derive(Debug)]
pub struct TelemetryConfig {
    /// Zenoh session settings.
    pub zenoh: zenoh::Config,
    /// Route files folder.
    pub routes_dir: PathBuf,
    /// The state folder (the embedded database's file, an older JSON state to import);
    /// none and no `db`: memory only.
    pub state_dir: Option<PathBuf>,
    /// The flight history database (none: `STATE/flights.sqlite`).
    pub db: Option<DbSpec>,
    /// Interval between checkpoints of the flights in progress.
    pub checkpoint_interval: Duration,
    /// How long an ended flight stays in memory after its last sample (for late samples and
    /// the live view) once written.
    pub ended_linger: Duration,
    /// The per-drone rates.
    pub limits: RateLimits,
    /// This service's shard name (its checkpoints and counters in a shared database).
    pub shard: String,
    /// The drone ids this shard takes: a key expression chunk such as `*` (all) or
    /// `east-$*`, appended to the telemetry, liveliness and receipt keys.
    pub drones: String,
    /// The dashboard and the Foxglove feed.
    pub live: LiveConfig,
}

/// The live view's settings: where the dashboard and the Foxglove feed listen (none: off)
/// and the alert thresholds.
#[derive(Debug, Clone, Default)]
pub struct LiveConfig {
    /// The dashboard.
    pub http: Option<crate::http::HttpConfig>,
    /// The Foxglove WebSocket feed's address and door.
    pub foxglove: Option<crate::foxfeed::FeedConfig>,
    /// Alert thresholds.
    pub alerts: crate::live::AlertSettings,
}

/// Where the live view ended up listening (printed on stdout as one JSON line).
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize)]
pub struct LiveAddresses {
    /// `http://HOST:PORT/`, if the dashboard is on.
    pub dashboard: Option<String>,
    /// `ws://HOST:PORT`, if the Foxglove feed is on.
    pub foxglove: Option<String>,
}

fn lock(a: &Mutex<Aggregator>) -> std::sync::MutexGuard<'_, Aggregator> {
    a.lock().unwrap_or_else(|p| p.into_inner())
}

/// What Zenoh's callbacks hand the ingest thread.
enum Input {
    Sample(String, Vec<u8>),
    /// A sample over the size limit (its size; the bytes are not copied).
    Oversized(usize),
    Alive(String, bool),
    /// A rollout state from the registry (key, payload).
    Rollout(String, Vec<u8>),
    /// A drone's receipt query (answered in order behind the samples before it).
    Receipt(zenoh::query::Query),
}

/// Queues `input`; counts it when the queue is full (Zenoh's threads never wait).
fn offer(tx: &SyncSender<Input>, overflow: &std::sync::atomic::AtomicU64, input: Input) {
    if let Err(TrySendError::Full(_)) = tx.try_send(input) {
        let n = overflow.fetch_add(1, std::sync::atomic::Ordering::Relaxed) + 1;
        if worth_logging(n) {
            tracing::warn!(dropped = n, "telemetry ingest queue full: samples dropped");
        }
    }
}

/// The ingest thread: drains the queue into the aggregator until every sender is gone.
fn ingest_loop(
    rx: Receiver<Input>,
    agg: Arc<Mutex<Aggregator>>,
    overflow: Arc<std::sync::atomic::AtomicU64>,
    gate: &SampleGate,
    receipts: Option<Arc<Receipts>>,
) {
    let mut last_throttle_check = std::time::Instant::now();
    for input in rx {
        let mut g = lock(&agg);
        let lost = overflow.swap(0, std::sync::atomic::Ordering::Relaxed);
        if lost > 0 {
            g.count_overload(lost);
        }
        if last_throttle_check.elapsed() >= Duration::from_millis(100) {
            last_throttle_check = std::time::Instant::now();
            for (drone, n) in gate.take_throttled() {
                g.count_throttled(&drone, n);
            }
        }
        match input {
            Input::Sample(key, payload) => {
                let _ = g.ingest_bytes(&key, &payload);
            }
            Input::Oversized(bytes) => {
                let _ = g.drop_sample(SampleError::TooLarge { bytes });
            }
            Input::Alive(id, up) => {
                tracing::info!(drone = %id, alive = up, "liveliness");
                g.set_alive(&id, up);
            }
            Input::Rollout(key, payload) => {
                if let Err(e) = g.set_rollout(&key, &payload) {
                    tracing::warn!(key, "rollout state refused: {e}");
                }
            }
            Input::Receipt(q) => {
                let answer = receipt_answer(&g, &q);
                drop(g);
                match &receipts {
                    // Answered once what it covers is committed: a drone told "nothing
                    // missing" never has its flight lost by a crash of the service.
                    Some(r) if r.defer(q.clone(), answer.clone()) => {}
                    _ => answer_receipt(&q, answer),
                }
            }
        }
    }
}

/// Most receipt answers waiting for a commit; beyond, one is answered at once.
pub const MAX_DEFERRED_RECEIPTS: usize = 4096;

/// Receipt answers waiting for the history writer's next commit, and the wake-up that makes
/// it commit at once.
/// A receipt query and the answer (or the refusal) it gets once the history has committed.
type DeferredReceipt = (zenoh::query::Query, Result<Vec<u8>, String>);

struct Receipts {
    waiting: Mutex<Vec<DeferredReceipt>>,
    wake: Mutex<SyncSender<()>>,
}

impl Receipts {
    /// Queues an answer for after the next commit and wakes the writer; false when the
    /// queue is full (answer it now).
    fn defer(&self, q: zenoh::query::Query, answer: Result<Vec<u8>, String>) -> bool {
        let mut w = self.waiting.lock().unwrap_or_else(|p| p.into_inner());
        if w.len() >= MAX_DEFERRED_RECEIPTS {
            return false;
        }
        w.push((q, answer));
        drop(w);
        let _ = self
            .wake
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .try_send(());
        true
    }

    /// The answers queued so far.
    fn take(&self) -> Vec<(zenoh::query::Query, Result<Vec<u8>, String>)> {
        std::mem::take(&mut *self.waiting.lock().unwrap_or_else(|p| p.into_inner()))
    }
}

/// The answer to a drone's receipt query, or why there is none. The drone is the one the
/// key names (the router lets each drone query only its own key).
fn receipt_answer(agg: &Aggregator, q: &zenoh::query::Query) -> Result<Vec<u8>, String> {
    let key = q.key_expr().as_str();
    let drone = key
        .strip_prefix(keys::TELEMETRY_RECEIPT_ALL.trim_end_matches('*'))
        .filter(|d| !d.is_empty() && !d.contains(['/', '*', '$']))
        .ok_or_else(|| format!("receipt query on {key:?}: not one drone's key"))?;
    let payload = q.payload().map(|p| p.to_bytes()).unwrap_or_default();
    let rq = ReceiptQuery::parse(&payload).map_err(|e| e.to_string())?;
    serde_json::to_vec(&agg.receipt(drone, &rq.flight_id)).map_err(|e| e.to_string())
}

/// Replies to a receipt query (from the ingest thread; a reply is one message, not a wait).
fn answer_receipt(q: &zenoh::query::Query, answer: Result<Vec<u8>, String>) {
    match answer {
        Ok(body) => {
            if let Err(e) = q.reply(q.key_expr().clone(), body).wait() {
                tracing::debug!("receipt reply failed: {e}");
            }
        }
        Err(e) => tracing::debug!("receipt query ignored: {e}"),
    }
}

/// Largest gate query accepted, bytes (a route, two sha256s and a canary's drones fit in a
/// few kB).
pub const MAX_GATE_QUERY_BYTES: usize = 64 * 1024;

/// The answer to a query on `keys::TELEMETRY_ROLLOUT`: without a payload, the live figures
/// per route and version ([`VersionFiguresReply`], as before); with one, a [`GateQuery`]
/// answered with the ended flights that match ([`GateFlightsReply`]). A payload that is not
/// a gate query of this format version is refused with the reason.
pub fn rollout_answer(agg: &Aggregator, payload: Option<&[u8]>) -> Result<String, String> {
    let payload = payload.filter(|p| !p.is_empty());
    let Some(p) = payload else {
        return serde_json::to_string(&agg.version_figures()).map_err(|e| e.to_string());
    };
    let q = parse_gate_query(p)?;
    serde_json::to_string(&agg.gate_flights(&q)).map_err(|e| e.to_string())
}

/// The history database as the service holds it: the writer's status, and a connection for
/// queries (reopened when it broke).
struct History {
    spec: DbSpec,
    reader: Mutex<Option<Store>>,
    status: Mutex<crate::report::HistoryStatus>,
}

impl History {
    /// Runs `f` on the query connection (opening it when needed).
    fn read<T>(
        &self,
        f: impl FnOnce(&mut Store) -> Result<T, crate::store::StoreError>,
    ) -> Result<T, crate::store::StoreError> {
        let mut g = self.reader.lock().unwrap_or_else(|p| p.into_inner());
        if g.as_ref().is_none_or(Store::is_broken) {
            *g = Some(Store::open(&self.spec, false)?);
        }
        let Some(st) = g.as_mut() else {
            return Err(crate::store::StoreError::Db {
                db: self.spec.describe(),
                message: "not open".into(),
            });
        };
        let r = f(st);
        if r.is_err() {
            // Reopen on the next query (the database may have gone and come back).
            *g = None;
        }
        r
    }
}

/// What `skylane fleet report` asks on `keys::TELEMETRY_REPORT` (JSON payload; none: every
/// flight, as before).
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ReportQuery {
    /// Which flights.
    #[serde(default)]
    pub filter: FlightFilter,
    /// Whether to add what the database holds.
    #[serde(default)]
    pub storage: bool,
}

/// Largest report query accepted, bytes.
pub const MAX_REPORT_QUERY_BYTES: usize = 16 * 1024;

/// The report for `q`: the flights in memory and those in the database that pass its
/// filter (each once), with the service's counters and the database's status.
fn build_report(agg: &Mutex<Aggregator>, hist: Option<&History>, q: &ReportQuery) -> FleetReport {
    let (mut parts, memory_keys) = {
        let g = lock(agg);
        let mut parts = g.parts_matching(&q.filter);
        let keys: HashSet<(String, String)> = parts
            .flights
            .iter()
            .map(|f| (f.drone_id.clone(), f.flight_id.clone()))
            .collect();
        parts.in_memory = g.flights.len();
        parts.unwritten = g.unwritten();
        (parts, keys)
    };
    let mut truncated = false;
    let mut storage = None;
    let mut status = None;
    if let Some(h) = hist {
        let limit = crate::defaults::MAX_REPORT_FLIGHTS.saturating_sub(parts.flights.len());
        match h.read(|st| st.flights(&q.filter, limit, crate::defaults::MAX_REPORT_PATHS)) {
            Ok((rows, cut)) => {
                truncated = cut;
                let mut rows: Vec<FlightReport> = rows
                    .into_iter()
                    .filter(|r| !memory_keys.contains(&(r.drone_id.clone(), r.flight_id.clone())))
                    .map(|r| FlightReport {
                        alive: parts.alive.get(&r.drone_id).copied().unwrap_or(false),
                        ..r
                    })
                    .collect();
                rows.append(&mut parts.flights);
                parts.flights = rows;
            }
            Err(e) => tracing::error!("report: {e}"),
        }
        if q.storage {
            match h.read(|st| st.storage()) {
                Ok(s) => storage = Some(s),
                Err(e) => tracing::error!("report storage: {e}"),
            }
        }
        let mut s = h.status.lock().unwrap_or_else(|p| p.into_inner()).clone();
        s.in_memory = parts.in_memory;
        s.waiting = parts.unwritten;
        status = Some(s);
    }
    let mut r = parts.build();
    r.truncated = truncated;
    r.history = status;
    r.storage = storage;
    r
}

/// The gate's answer: the ended flights in memory and in the database that match (each
/// once; memory's figures win, they may have grown since written).
fn gate_answer(
    agg: &Mutex<Aggregator>,
    hist: Option<&History>,
    q: &GateQuery,
) -> Result<GateFlightsReply, String> {
    let mut flights = lock(agg).gate_flights_in_memory(q);
    if let Some(h) = hist {
        let keys: HashSet<(String, String)> = flights
            .iter()
            .map(|f| (f.drone_id.clone(), f.flight_id.clone()))
            .collect();
        let rows = h.read(|st| st.gate(q)).map_err(|e| e.to_string())?;
        flights.extend(
            rows.into_iter()
                .filter(|f| !keys.contains(&(f.drone_id.clone(), f.flight_id.clone()))),
        );
    }
    Ok(crate::report::gate_reply(flights))
}

/// The answer on `keys::TELEMETRY_ROLLOUT` with the database (see [`rollout_answer`]).
fn rollout_answer_db(
    agg: &Mutex<Aggregator>,
    hist: Option<&History>,
    payload: Option<&[u8]>,
) -> Result<String, String> {
    let payload = payload.filter(|p| !p.is_empty());
    let Some(p) = payload else {
        let rep = build_report(agg, hist, &ReportQuery::default());
        return serde_json::to_string(&VersionFiguresReply {
            format_version: ROLLOUT_VERSION,
            generated_unix_s: unix_ms() / 1000,
            versions: rep.versions,
        })
        .map_err(|e| e.to_string());
    };
    let q = parse_gate_query(p)?;
    serde_json::to_string(&gate_answer(agg, hist, &q)?).map_err(|e| e.to_string())
}

/// A gate query's payload, checked.
fn parse_gate_query(p: &[u8]) -> Result<GateQuery, String> {
    if p.len() > MAX_GATE_QUERY_BYTES {
        return Err(format!(
            "gate query of {} bytes (the limit is {MAX_GATE_QUERY_BYTES})",
            p.len()
        ));
    }
    let q: GateQuery = serde_json::from_slice(p).map_err(|e| format!("not a gate query: {e}"))?;
    check_version("gate query", q.format_version, GATE_QUERY_VERSION).map_err(|e| e.to_string())?;
    Ok(q)
}

/// The fleet report read straight from the database, without a running service: every
/// shard's ended flights (and the flights in progress as last checkpointed) that pass
/// `filter`, and every shard's counters added up.
pub fn report_from_db(
    spec: &DbSpec,
    filter: &FlightFilter,
    storage: bool,
) -> Result<FleetReport, TelemetryError> {
    let mut st = Store::open(spec, false)?;
    let (mut flights, truncated) = st.flights(
        filter,
        crate::defaults::MAX_REPORT_FLIGHTS,
        crate::defaults::MAX_REPORT_PATHS,
    )?;
    let mut state = ServiceState::default();
    let mut rollouts: BTreeMap<String, RolloutState> = BTreeMap::new();
    let mut shards = Vec::new();
    for (shard, json) in st.service_states()? {
        match serde_json::from_str::<ServiceState>(&json) {
            Ok(s) => {
                state.rejected += s.rejected;
                state.dropped = add_dropped(state.dropped, s.dropped);
                for (d, n) in s.throttled {
                    *state.throttled.entry(d).or_default() += n;
                }
                for r in s.rollouts {
                    rollouts.insert(r.route.clone(), r);
                }
                state.drones.extend(s.drones);
                shards.push(shard);
            }
            Err(e) => tracing::warn!(
                shard,
                db = st.name(),
                "saved service state does not read: {e}"
            ),
        }
    }
    let keys: HashSet<(String, String)> = flights
        .iter()
        .map(|f| (f.drone_id.clone(), f.flight_id.clone()))
        .collect();
    for s in &shards {
        for f in st.in_progress(s)? {
            if !keys.contains(&(f.drone_id.clone(), f.flight_id.clone())) && filter.matches(&f) {
                let f = if filter.paths {
                    f
                } else {
                    FlightReport {
                        path: Vec::new(),
                        ..f
                    }
                };
                flights.push(f);
            }
        }
    }
    let alive: BTreeMap<String, bool> = state.drones.iter().map(|d| (d.clone(), false)).collect();
    let mut r = FleetReport::build(flights, &alive, state.rejected)
        .with_dropped(state.dropped)
        .with_rollouts(rollouts.into_values().collect());
    r.throttled = state.throttled;
    r.truncated = truncated;
    if storage {
        r.storage = Some(st.storage()?);
    }
    Ok(r)
}

fn add_dropped(a: Dropped, b: Dropped) -> Dropped {
    Dropped {
        oversized: a.oversized + b.oversized,
        unknown_drones: a.unknown_drones + b.unknown_drones,
        unknown_flights: a.unknown_flights + b.unknown_flights,
        over_budget: a.over_budget + b.over_budget,
        implausible_seq: a.implausible_seq + b.implausible_seq,
        not_finite: a.not_finite + b.not_finite,
        overload: a.overload + b.overload,
        throttled: a.throttled + b.throttled,
        after_end: a.after_end + b.after_end,
        db_backlog: a.db_backlog + b.db_backlog,
    }
}

/// Asks a running telemetry service for the report of the flights `q` selects; `None`
/// when none answered in `timeout`.
pub async fn query_report_with(
    session: &zenoh::Session,
    q: &ReportQuery,
    timeout: Duration,
) -> Result<Option<FleetReport>, TelemetryError> {
    let body = serde_json::to_vec(q).map_err(zerr)?;
    let replies = session
        .get(keys::TELEMETRY_REPORT)
        .payload(body)
        .timeout(timeout)
        .await
        .map_err(zerr)?;
    // The first reply decides: the report, or the service's refusal.
    let Ok(r) = replies.recv_async().await else {
        return Ok(None);
    };
    match r.into_result() {
        Ok(s) => {
            let rep: FleetReport = serde_json::from_slice(&s.payload().to_bytes()).map_err(zerr)?;
            Ok(Some(rep))
        }
        Err(e) => Err(TelemetryError::Zenoh(format!(
            "the telemetry service refused the report query: {}",
            String::from_utf8_lossy(&e.payload().to_bytes())
        ))),
    }
}

/// One round of the history writer: what is due goes to the database in one transaction;
/// once committed it is marked written, and ended flights quiet long enough leave memory.
/// A failed write leaves everything in memory for the next round (the bounded queue).
fn history_round(
    agg: &Mutex<Aggregator>,
    store: &mut Option<Store>,
    hist: &History,
    shard: &str,
    linger_ms: u64,
    receipts: &Receipts,
) {
    let now = unix_ms();
    // The receipts queued before `due` is read: what they answered is in it.
    let answers = receipts.take();
    let due = lock(agg).due(now);
    let nothing = due.rows.is_empty() && due.checkpoints.is_empty() && due.state.is_none();
    if nothing {
        lock(agg).evict(now, linger_ms);
        for (q, a) in answers {
            answer_receipt(&q, a);
        }
        return;
    }
    if store.as_ref().is_none_or(Store::is_broken) {
        match Store::open(&hist.spec, true) {
            Ok(s) => {
                tracing::info!(db = %hist.spec.describe(), "flight history database open");
                *store = Some(s);
            }
            Err(e) => {
                note_failure(hist, &e.to_string());
                // Not answered: the drone asks again (and keeps its samples meanwhile).
                return;
            }
        }
    }
    let Some(st) = store.as_mut() else { return };
    let rows: Vec<FlightReport> = due.rows.iter().map(|(r, _)| r.clone()).collect();
    let cps: Vec<Checkpoint> = due.checkpoints.iter().map(|(c, _)| c.clone()).collect();
    let res = st
        .write(shard, &rows, &cps)
        .and_then(|()| match &due.state {
            Some(state) => {
                let json = serde_json::to_string(state).unwrap_or_else(|_| "{}".into());
                st.set_service_state(shard, &json)
            }
            None => Ok(()),
        });
    match res {
        Ok(()) => {
            let mut g = lock(agg);
            g.mark_written(&due);
            g.evict(now, linger_ms);
            drop(g);
            let mut s = hist.status.lock().unwrap_or_else(|p| p.into_inner());
            if !s.up {
                tracing::info!(db = %hist.spec.describe(), "flight history database back: writing");
            }
            s.up = true;
            s.last_error = None;
            s.written += rows.len() as u64;
            drop(s);
            for (q, a) in answers {
                answer_receipt(&q, a);
            }
        }
        Err(e) => {
            note_failure(hist, &e.to_string());
            *store = None;
        }
    }
}

fn note_failure(hist: &History, e: &str) {
    let mut s = hist.status.lock().unwrap_or_else(|p| p.into_inner());
    s.failed_writes += 1;
    if s.up || s.last_error.is_none() || worth_logging(s.failed_writes) {
        tracing::error!("flight history not written (kept in memory, retried): {e}");
    }
    s.up = false;
    s.last_error = Some(e.to_string());
}

/// The history writer thread: a round every `interval` (waiting [`crate::defaults::DB_RETRY`]
/// after a failure), path pruning every [`crate::defaults::PRUNE_EVERY`], and a last round
/// when told to stop.
#[allow(clippy::too_many_arguments)]
fn history_loop(
    agg: Arc<Mutex<Aggregator>>,
    mut store: Option<Store>,
    hist: Arc<History>,
    shard: String,
    interval: Duration,
    linger: Duration,
    stop: Arc<std::sync::atomic::AtomicBool>,
    receipts: Arc<Receipts>,
    wake: Receiver<()>,
) {
    let linger_ms = linger.as_millis() as u64;
    let mut last_prune: Option<std::time::Instant> = None;
    loop {
        let stopping = stop.load(std::sync::atomic::Ordering::Relaxed);
        history_round(&agg, &mut store, &hist, &shard, linger_ms, &receipts);
        if stopping {
            break;
        }
        if last_prune.is_none_or(|t| t.elapsed() >= crate::defaults::PRUNE_EVERY) {
            if let Some(st) = store.as_mut() {
                let before =
                    unix_ms().saturating_sub(crate::defaults::PATH_RETENTION.as_millis() as u64);
                match st.prune_paths(before) {
                    Ok(n) if n > 0 => {
                        tracing::info!(paths = n, "pruned flown paths past their retention")
                    }
                    Ok(_) => {}
                    Err(e) => tracing::warn!("pruning paths: {e}"),
                }
                last_prune = Some(std::time::Instant::now());
            }
        }
        let up = hist.status.lock().map(|s| s.up).unwrap_or(true);
        let wait = if up {
            interval
        } else {
            crate::defaults::DB_RETRY.max(interval)
        };
        // Until the interval is over, a receipt wants a commit, or a stop (checked often).
        let until = std::time::Instant::now() + wait;
        while !stop.load(std::sync::atomic::Ordering::Relaxed) {
            let left = until.saturating_duration_since(std::time::Instant::now());
            if left.is_zero() {
                break;
            }
            match wake.recv_timeout(left.min(Duration::from_millis(50))) {
                Ok(()) if up => break,
                Ok(()) | Err(std::sync::mpsc::RecvTimeoutError::Timeout) => {}
                Err(std::sync::mpsc::RecvTimeoutError::Disconnected) => {
                    std::thread::sleep(left.min(Duration::from_millis(50)))
                }
            }
        }
    }
}

/// Opens the history at start: the database (creating the SQLite file), the older JSON
/// state imported once, the flights in progress and the counters resumed. A PostgreSQL that
/// does not answer is retried by the writer meanwhile; any other failure (a file that is not
/// a database, a newer schema, a read-only folder) stops the start, naming the database.
fn open_history(
    agg: &mut Aggregator,
    spec: &DbSpec,
    state_dir: Option<&Path>,
    shard: &str,
) -> Result<Option<Store>, TelemetryError> {
    let mut store = match Store::open(spec, true) {
        Ok(s) => s,
        Err(e @ crate::store::StoreError::Db { .. }) if matches!(spec, DbSpec::Postgres(_)) => {
            tracing::error!(
                "{e}: starting without it, retrying every {:?}",
                crate::defaults::DB_RETRY
            );
            return Ok(None);
        }
        Err(e) => return Err(e.into()),
    };
    if let Some(st) = store.service_state(shard)? {
        match serde_json::from_str::<ServiceState>(&st) {
            Ok(s) => agg.restore_state(&s),
            Err(e) => tracing::error!(
                db = store.name(),
                "saved service state does not read, counters start at 0: {e}"
            ),
        }
    }
    let resumed = store.in_progress(shard)?;
    if !resumed.is_empty() {
        tracing::info!(
            flights = resumed.len(),
            db = store.name(),
            "resuming flights in progress"
        );
    }
    for f in &resumed {
        agg.restore_flight(f);
    }
    if let Some(d) = state_dir {
        import_json_state(agg, &mut store, &d.join(STATE_FILE), shard)?;
    }
    Ok(Some(store))
}

/// Imports the JSON state of an older version once: its ended flights become rows, its
/// flights in progress resume in memory, its counters carry on; the file is then renamed
/// `fleet-state.json.imported-<time>` (kept, never deleted). One that does not parse is
/// moved aside as before.
fn import_json_state(
    agg: &mut Aggregator,
    store: &mut Store,
    path: &Path,
    shard: &str,
) -> Result<(), TelemetryError> {
    let (Some(saved), _) = load_state_or_set_aside(path) else {
        return Ok(());
    };
    let at = saved.generated_unix_s.saturating_mul(1000);
    let (ended, live): (Vec<FlightReport>, Vec<FlightReport>) = saved
        .flights
        .iter()
        .cloned()
        .map(|mut f| {
            if f.has_ended() || f.state.is_final() {
                f.ended_unix_ms.get_or_insert(at);
            }
            f
        })
        .partition(|f| f.ended_unix_ms.is_some());
    store.write(shard, &ended, &[])?;
    let rest = FleetReport {
        flights: live,
        ..saved.clone()
    };
    agg.restore(&rest);
    let stamp = unix_ms() / 1000;
    let mut to = path.as_os_str().to_owned();
    to.push(format!(".imported-{stamp}"));
    std::fs::rename(path, &to).map_err(|e| TelemetryError::State {
        path: path.into(),
        message: format!("imported into {}, but cannot be renamed: {e}", store.name()),
    })?;
    tracing::info!(
        ended = ended.len(),
        in_progress = rest.flights.len(),
        db = store.name(),
        renamed = %PathBuf::from(&to).display(),
        "imported the JSON state of an older version"
    );
    Ok(())
}

/// Runs the service until `shutdown` resolves; saves the state a last time on the way out.
pub async fn run(
    cfg: TelemetryConfig,
    shutdown: impl std::future::Future<Output = ()>,
) -> Result<(), TelemetryError> {
    let routes_dir = cfg.routes_dir.clone();
    let state_dir = cfg.state_dir.clone();
    let spec = cfg.db.clone().or_else(|| {
        cfg.state_dir
            .as_ref()
            .map(|d| DbSpec::Sqlite(d.join(crate::defaults::DB_FILE)))
    });
    let (limits, shard) = (cfg.limits, cfg.shard.clone());
    let sp = spec.clone();
    // Opening the database, importing an older state, resuming: file and network work,
    // off the runtime's workers.
    let (agg, store) = tokio::task::spawn_blocking(
        move || -> Result<(Aggregator, Option<Store>), TelemetryError> {
            let mut agg = Aggregator::new(&routes_dir).with_limits(limits);
            if let Some(d) = &state_dir {
                std::fs::create_dir_all(d).map_err(|e| TelemetryError::State {
                    path: d.clone(),
                    message: e.to_string(),
                })?;
            }
            let store = match &sp {
                Some(spec) => open_history(&mut agg, spec, state_dir.as_deref(), &shard)?,
                None => None,
            };
            Ok((agg, store))
        },
    )
    .await
    .map_err(|e| TelemetryError::Task(e.to_string()))??;
    let hist = spec.map(|spec| {
        Arc::new(History {
            status: Mutex::new(crate::report::HistoryStatus {
                db: spec.describe(),
                up: store.is_some(),
                ..Default::default()
            }),
            spec,
            reader: Mutex::new(None),
        })
    });
    let agg = Arc::new(Mutex::new(agg));
    if let Some(h) = &hist {
        let h = h.clone();
        lock(&agg).set_history_probe(Box::new(move |d: &str, f: &str| {
            h.read(|st| st.has_flight(d, f)).unwrap_or(false)
        }));
    }
    let history_stop = Arc::new(std::sync::atomic::AtomicBool::new(false));
    let mut receipts = None;
    let history = match &hist {
        Some(h) => {
            let (wake_tx, wake_rx) = sync_channel::<()>(1);
            let r = Arc::new(Receipts {
                waiting: Mutex::new(Vec::new()),
                wake: Mutex::new(wake_tx),
            });
            receipts = Some(r.clone());
            let (a, h, stop) = (agg.clone(), h.clone(), history_stop.clone());
            let (shard, every, linger) =
                (cfg.shard.clone(), cfg.checkpoint_interval, cfg.ended_linger);
            Some(
                std::thread::Builder::new()
                    .name("telemetry-history".into())
                    .spawn(move || {
                        history_loop(a, store, h, shard, every, linger, stop, r, wake_rx)
                    })
                    .map_err(|e| TelemetryError::Task(e.to_string()))?,
            )
        }
        None => None,
    };
    let gate = Arc::new(SampleGate::new(cfg.limits));
    let (tx, rx) = sync_channel::<Input>(INGEST_QUEUE);
    let overflow = Arc::new(std::sync::atomic::AtomicU64::new(0));
    let ingest = {
        let (a, o, g, r) = (
            agg.clone(),
            overflow.clone(),
            gate.clone(),
            receipts.clone(),
        );
        std::thread::Builder::new()
            .name("telemetry-ingest".into())
            .spawn(move || ingest_loop(rx, a, o, &g, r))
            .map_err(|e| TelemetryError::Task(e.to_string()))?
    };
    let session = zenoh::open(cfg.zenoh).await.map_err(zerr)?;

    let (t, o, g) = (tx.clone(), overflow.clone(), gate.clone());
    let telemetry = session
        .declare_subscriber(format!("skylane/telemetry/{}", cfg.drones))
        .callback(move |s| {
            // Only the key and the size are looked at here: a drone over its rate is
            // throttled before the shared queue, a too-big payload is not even copied.
            let drone = s.key_expr().as_str().rsplit('/').next().unwrap_or_default();
            if !g.admit(drone, unix_ms()) {
                return;
            }
            let input = if s.payload().len() > MAX_TELEMETRY_SAMPLE_BYTES {
                Input::Oversized(s.payload().len())
            } else {
                Input::Sample(
                    s.key_expr().as_str().to_string(),
                    s.payload().to_bytes().into_owned(),
                )
            };
            offer(&t, &o, input);
        })
        .await
        .map_err(zerr)?;
    let (t, o) = (tx.clone(), overflow.clone());
    let alive = session
        .liveliness()
        .declare_subscriber(format!("skylane/alive/drone/{}", cfg.drones))
        .history(true)
        .callback(move |s| {
            let id = s
                .key_expr()
                .as_str()
                .rsplit('/')
                .next()
                .unwrap_or_default()
                .to_string();
            let up = s.kind() == zenoh::sample::SampleKind::Put;
            offer(&t, &o, Input::Alive(id, up));
        })
        .await
        .map_err(zerr)?;
    let (t, o) = (tx.clone(), overflow.clone());
    let receipts = session
        .declare_queryable(format!("skylane/receipt/telemetry/{}", cfg.drones))
        .callback(move |q| {
            // Only the size is looked at here; the ingest thread reads it in turn.
            if q.payload()
                .is_none_or(|p| p.len() <= MAX_RESEND_REQUEST_BYTES)
            {
                offer(&t, &o, Input::Receipt(q));
            }
        })
        .await
        .map_err(zerr)?;
    let report_q = session
        .declare_queryable(keys::TELEMETRY_REPORT)
        .await
        .map_err(zerr)?;
    let figures_q = session
        .declare_queryable(keys::TELEMETRY_ROLLOUT)
        .await
        .map_err(zerr)?;
    let (t, o) = (tx.clone(), overflow.clone());
    let rollout_input = move |key: &str, payload: &zenoh::bytes::ZBytes| {
        if payload.len() <= MAX_ROLLOUT_STATE_BYTES {
            offer(
                &t,
                &o,
                Input::Rollout(key.to_string(), payload.to_bytes().into_owned()),
            );
        } else {
            tracing::warn!(key, bytes = payload.len(), "rollout state too big: dropped");
        }
    };
    let ri = rollout_input.clone();
    let _rollouts = session
        .declare_subscriber(keys::ROLLOUT_ALL)
        .callback(move |s| ri(s.key_expr().as_str(), s.payload()))
        .await
        .map_err(zerr)?;
    // The registry's states as they are now (it puts only changes).
    {
        let ri = rollout_input;
        let sess = session.clone();
        tokio::spawn(async move {
            if let Ok(replies) = sess
                .get(keys::ROLLOUT_ALL)
                .timeout(Duration::from_secs(3))
                .await
            {
                while let Ok(r) = replies.recv_async().await {
                    if let Ok(s) = r.into_result() {
                        ri(s.key_expr().as_str(), s.payload());
                    }
                }
            }
        });
    }
    let thumbs = Arc::new(Thumbnails::default());
    let th = thumbs.clone();
    let _thumbnails = session
        .declare_subscriber(keys::THUMBNAIL_ALL)
        .callback(move |s| {
            let key = s.key_expr().as_str();
            let id = key.rsplit('/').next().unwrap_or_default();
            let payload = s.payload().to_bytes();
            if let Err(e) = th.insert(id, &payload, unix_ms()) {
                tracing::debug!(key, "thumbnail refused: {e}");
            }
        })
        .await
        .map_err(zerr)?;
    let live = LiveView::start(&cfg.live, agg.clone(), thumbs).await?;
    tracing::info!(routes = %cfg.routes_dir.display(), "telemetry listening");

    let mut resend_tick = tokio::time::interval(RESEND_CHECK);
    tokio::pin!(shutdown);
    loop {
        tokio::select! {
            _ = &mut shutdown => break,
            _ = resend_tick.tick() => ask_for_missing(&session, &agg).await,
            q = report_q.recv_async() => {
                let Ok(q) = q else { break };
                let payload = q.payload().map(|p| p.to_bytes().into_owned()).filter(|p| !p.is_empty());
                let rq = match payload {
                    None => Ok(ReportQuery { filter: FlightFilter { paths: true, ..Default::default() }, storage: false }),
                    Some(p) if p.len() > MAX_REPORT_QUERY_BYTES => Err(format!("report query of {} bytes (the limit is {MAX_REPORT_QUERY_BYTES})", p.len())),
                    Some(p) => serde_json::from_slice::<ReportQuery>(&p).map_err(|e| format!("not a report query: {e}")),
                };
                match rq {
                    Ok(rq) => {
                        let (a, h) = (agg.clone(), hist.clone());
                        let json = tokio::task::spawn_blocking(move || {
                            serde_json::to_string(&build_report(&a, h.as_deref(), &rq)).unwrap_or_else(|_| "{}".into())
                        })
                        .await
                        .map_err(|e| TelemetryError::Task(e.to_string()))?;
                        if let Err(e) = q.reply(keys::TELEMETRY_REPORT, json).await {
                            tracing::warn!("report reply failed: {e}");
                        }
                    }
                    Err(e) => {
                        tracing::warn!("report query refused: {e}");
                        let _ = q.reply_err(e).await;
                    }
                }
            }
            q = figures_q.recv_async() => {
                let Ok(q) = q else { break };
                let (a, h) = (agg.clone(), hist.clone());
                let payload = q.payload().map(|p| p.to_bytes().into_owned());
                let answer = tokio::task::spawn_blocking(move || rollout_answer_db(&a, h.as_deref(), payload.as_deref()))
                .await
                .map_err(|e| TelemetryError::Task(e.to_string()))?;
                match answer {
                    Ok(json) => {
                        if let Err(e) = q.reply(keys::TELEMETRY_ROLLOUT, json).await {
                            tracing::warn!("figures reply failed: {e}");
                        }
                    }
                    Err(e) => {
                        tracing::warn!("rollout query refused: {e}");
                        if let Err(e) = q.reply_err(e).await {
                            tracing::debug!("rollout query error reply failed: {e}");
                        }
                    }
                }
            }
        }
    }
    live.stop().await;
    // Stop taking input, let the ingest thread drain, save a last time.
    drop(telemetry);
    drop(receipts);
    drop(alive);
    drop(report_q);
    drop(figures_q);
    drop(_rollouts);
    drop(tx);
    session.close().await.map_err(zerr)?;
    let _ = tokio::task::spawn_blocking(move || ingest.join()).await;
    // A last round of the writer: everything ended and every checkpoint.
    history_stop.store(true, std::sync::atomic::Ordering::Relaxed);
    if let Some(h) = history {
        let _ = tokio::task::spawn_blocking(move || h.join()).await;
    }
    // The database connections close off the runtime's threads (the PostgreSQL client
    // blocks on its own runtime when it closes).
    let _ = tokio::task::spawn_blocking(move || drop((agg, hist))).await;
    Ok(())
}

/// Asks each drone whose flight misses samples to put them again (see
/// [`Aggregator::resend_due`]); the samples come back on the telemetry key and fill the
/// gaps as late samples.
async fn ask_for_missing(session: &zenoh::Session, agg: &Arc<Mutex<Aggregator>>) {
    let a = agg.clone();
    let Ok(due) = tokio::task::spawn_blocking(move || lock(&a).resend_due(unix_ms())).await else {
        return;
    };
    for (drone, req) in due {
        let missing: u64 = req.ranges.iter().map(|[s, e]| e - s).sum();
        tracing::info!(%drone, flight = %req.flight_id, missing, "asking the drone for missing telemetry");
        let Ok(body) = serde_json::to_vec(&req) else {
            continue;
        };
        // Default congestion control (drop when the link is full): the service's loop never
        // waits on a drone, and a lost request is asked again after RESEND_RETRY.
        if let Err(e) = session
            .put(keys::telemetry_resend(&drone), body)
            .encoding(zenoh::bytes::Encoding::APPLICATION_JSON)
            .await
        {
            tracing::warn!(%drone, "resend request not sent: {e}");
        }
    }
}

/// The running live view: the tick thread, the dashboard and the Foxglove feed.
struct LiveView {
    stop: Arc<std::sync::atomic::AtomicBool>,
    ticker: Option<std::thread::JoinHandle<()>>,
    http_stop: Option<tokio::sync::oneshot::Sender<()>>,
    http_task: Option<tokio::task::JoinHandle<()>>,
    feed: Option<Arc<FoxgloveFeed>>,
}

impl LiveView {
    /// Starts what `cfg` asks for (nothing when both are off) and prints where it listens.
    async fn start(
        cfg: &LiveConfig,
        agg: Arc<Mutex<Aggregator>>,
        thumbs: Arc<Thumbnails>,
    ) -> Result<Self, TelemetryError> {
        let mut me = Self {
            stop: Arc::new(std::sync::atomic::AtomicBool::new(false)),
            ticker: None,
            http_stop: None,
            http_task: None,
            feed: None,
        };
        if cfg.http.is_none() && cfg.foxglove.is_none() {
            return Ok(me);
        }
        let model = Arc::new(std::sync::RwLock::new(LiveModel::new(cfg.alerts)));
        let (events, _) = tokio::sync::broadcast::channel(crate::defaults::EVENT_BACKLOG);
        let mut addrs = LiveAddresses {
            dashboard: None,
            foxglove: None,
        };
        if let Some(a) = &cfg.foxglove {
            let feed = FoxgloveFeed::start(a).await?;
            addrs.foxglove = Some(feed.url());
            me.feed = Some(Arc::new(feed));
        }
        if let Some(h) = &cfg.http {
            let server = HttpServer::bind(
                h,
                Dashboard {
                    model: model.clone(),
                    events: events.clone(),
                    agg: agg.clone(),
                    thumbs: thumbs.clone(),
                },
            )
            .await?;
            addrs.dashboard = Some(server.url());
            let (tx, rx) = tokio::sync::oneshot::channel::<()>();
            me.http_stop = Some(tx);
            me.http_task = Some(tokio::spawn(async move {
                let stop = async {
                    let _ = rx.await;
                };
                if let Err(e) = server.serve(stop).await {
                    tracing::error!("dashboard: {e}");
                }
            }));
        }
        if let Some(d) = &addrs.dashboard {
            tracing::info!("dashboard at {d}");
        }
        if let Some(f) = &addrs.foxglove {
            tracing::info!("Foxglove feed at {f}");
        }
        println!(
            "{}",
            serde_json::to_string(&addrs).unwrap_or_else(|_| "{}".into())
        );
        let stop = me.stop.clone();
        let feed = me.feed.clone();
        me.ticker = std::thread::Builder::new()
            .name("live-view".into())
            .spawn(move || tick_loop(&stop, &agg, &model, &events, &thumbs, feed.as_deref()))
            .map_err(|e| tracing::error!("live view thread did not start: {e}"))
            .ok();
        Ok(me)
    }

    async fn stop(mut self) {
        self.stop.store(true, std::sync::atomic::Ordering::Relaxed);
        if let Some(t) = self.ticker.take() {
            let _ = tokio::task::spawn_blocking(move || t.join()).await;
        }
        if let Some(tx) = self.http_stop.take() {
            let _ = tx.send(());
        }
        if let Some(t) = self.http_task.take() {
            // Open event streams end when the tick thread's sender is gone; bound the wait.
            let _ = tokio::time::timeout(Duration::from_secs(2), t).await;
        }
        if let Some(f) = self.feed.take() {
            if let Ok(f) = Arc::try_unwrap(f) {
                f.stop();
            }
        }
    }
}

/// Every tick: read the aggregator (one short lock), update the live model, send the
/// delta to the pages and the Foxglove feed.
fn tick_loop(
    stop: &std::sync::atomic::AtomicBool,
    agg: &Mutex<Aggregator>,
    model: &std::sync::RwLock<LiveModel>,
    events: &tokio::sync::broadcast::Sender<crate::http::EventMsg>,
    thumbs: &Thumbnails,
    feed: Option<&FoxgloveFeed>,
) {
    let tick = crate::defaults::TICK;
    let mut cursor = HashMap::new();
    let mut seen_changes = u64::MAX;
    let mut next = std::time::Instant::now();
    while !stop.load(std::sync::atomic::Ordering::Relaxed) {
        next += tick;
        let now = std::time::Instant::now();
        if next > now {
            std::thread::sleep(next - now);
        } else {
            next = now;
        }
        let reading = {
            let g = lock(agg);
            (g.changes() != seen_changes).then(|| crate::live::read(&g, &mut cursor))
        };
        let versions = thumbs.versions();
        let now_ms = unix_ms();
        let delta = {
            let mut m = model.write().unwrap_or_else(|p| p.into_inner());
            match reading {
                Some(r) => {
                    seen_changes = r.changes;
                    m.apply(r, &versions, now_ms)
                }
                None => m.apply_idle(&versions, now_ms),
            }
        };
        if events.receiver_count() > 0 {
            match serde_json::to_string(&delta) {
                Ok(j) => {
                    let _ = events.send(Arc::new((delta.tick, j)));
                }
                Err(e) => tracing::error!("live delta: {e}"),
            }
        }
        if let Some(f) = feed {
            let m = model.read().unwrap_or_else(|p| p.into_inner());
            f.publish(&delta, &m, thumbs);
        }
    }
}

/// Asks a running telemetry service for its report; `None` when none answered in `timeout`.
pub async fn query_report(
    session: &zenoh::Session,
    timeout: Duration,
) -> Result<Option<FleetReport>, TelemetryError> {
    let replies = session
        .get(keys::TELEMETRY_REPORT)
        .timeout(timeout)
        .await
        .map_err(zerr)?;
    while let Ok(r) = replies.recv_async().await {
        if let Ok(s) = r.into_result() {
            let rep: FleetReport = serde_json::from_slice(&s.payload().to_bytes()).map_err(zerr)?;
            return Ok(Some(rep));
        }
    }
    Ok(None)
}

#[cfg(test)]
mod tests {
    use super::*;
    use skylane_core::wire::FlightState;
    use skylane_core::Pose;

    fn sample(drone: &str, flight: &str, seq: u64, version: u32) -> TelemetrySample {
        TelemetrySample {
            format_version: version,
            drone_id: drone.into(),
            flight_id: flight.into(),
            route: "nowhere".into(),
            seq,
            time_s: seq as f64,
            pose: Pose::new(0.0, seq as f64, 5.0, 0.0),
            last_command_rad: None,
            model_sha256: None,
            model_version: None,
            model_status: Default::default(),
            state: FlightState::Flying,
            outcome: None,
        }
    }

    fn bytes(drone: &str, seq: u64, version: u32) -> Vec<u8> {
        serde_json::to_vec(&sample(drone, "f", seq, version)).expect("json")
    }

    #[test]
    fn the_rollout_queryable_answers_gate_queries_and_payloadless_ones_as_before() {
        let tmp = tempfile::tempdir().expect("tmp");
        let mut a = Aggregator::new(tmp.path());
        for (drone, flight, crash) in [("d1", "f1", true), ("d2", "f1", false)] {
            for seq in 0..3 {
                let mut s = sample(drone, flight, seq, TELEMETRY_VERSION);
                s.model_sha256 = Some("ab".repeat(32));
                s.model_version = Some(2);
                if crash && seq == 2 {
                    s.state = FlightState::Crashed;
                    s.outcome = Some(skylane_core::Completion::Crashed {
                        time_s: 2.0,
                        position: [0.0, 2.0, 5.0],
                        object: "ground".into(),
                    });
                }
                a.ingest(&s).expect("ingest");
            }
        }
        let q = GateQuery {
            format_version: GATE_QUERY_VERSION,
            route: "nowhere".into(),
            sha256s: vec!["ab".repeat(32)],
            drones: Vec::new(),
            since_unix_s: 0,
        };
        let json =
            rollout_answer(&a, Some(&serde_json::to_vec(&q).expect("json"))).expect("answer");
        let r: GateFlightsReply = serde_json::from_str(&json).expect("reply");
        // Only the ended flight (d2's still flies); the drone's own claim is kept apart.
        assert_eq!(r.flights.len(), 1, "{r:?}");
        let f = &r.flights[0];
        assert_eq!((f.drone_id.as_str(), f.version, f.samples), ("d1", 2, 3));
        assert_eq!(f.drone_outcome.as_deref(), Some("crashed"));
        assert!(f.ended_unix_s > 0);
        // No payload: the figures as before.
        let old: VersionFiguresReply =
            serde_json::from_str(&rollout_answer(&a, None).expect("figures")).expect("figures");
        assert_eq!(old.format_version, ROLLOUT_VERSION);
        // Garbage and other versions are refused.
        assert!(rollout_answer(&a, Some(b"{")).is_err());
        let q9 = GateQuery {
            format_version: 9,
            ..q
        };
        assert!(rollout_answer(&a, Some(&serde_json::to_vec(&q9).expect("json"))).is_err());
    }

    #[test]
    fn a_receipt_names_the_gaps_and_everything_past_the_newest_sample() {
        let tmp = tempfile::tempdir().expect("tmp");
        let mut a = Aggregator::new(tmp.path());
        for seq in [0, 1, 4, 5] {
            a.ingest(&sample("d1", "f", seq, TELEMETRY_VERSION))
                .expect("ingest");
        }
        let r = a.receipt("d1", "f");
        assert_eq!(r.flight_id, "f");
        assert_eq!(r.ranges, [[2, 4], [6, u64::MAX]]);
        // Another drone asking about the same flight id is told about its own (none).
        assert_eq!(a.receipt("d2", "f").ranges, [[0, u64::MAX]]);
        assert_eq!(a.receipt("d1", "g").ranges, [[0, u64::MAX]]);
        // The samples put again fill it.
        for seq in [2, 3, 6] {
            a.ingest(&sample("d1", "f", seq, TELEMETRY_VERSION))
                .expect("ingest");
        }
        assert_eq!(a.receipt("d1", "f").ranges, [[7, u64::MAX]]);
    }

    #[test]
    fn a_flight_missing_samples_is_asked_for_boundedly_and_the_answer_fills_it() {
        let tmp = tempfile::tempdir().expect("tmp");
        let mut a = Aggregator::new(tmp.path());
        let now = unix_ms();
        for seq in [0, 1, 4, 5, 7] {
            a.ingest(&sample("d1", "f", seq, TELEMETRY_VERSION))
                .expect("ingest");
        }
        // A whole flight asks for nothing.
        a.ingest(&sample("d2", "g", 0, TELEMETRY_VERSION))
            .expect("ingest");
        let due = a.resend_due(now);
        assert_eq!(due.len(), 1, "{due:?}");
        assert_eq!(due[0].0, "d1");
        assert_eq!(due[0].1.flight_id, "f");
        assert_eq!(due[0].1.ranges, vec![[2, 4], [6, 7]]);
        // Not again before the retry interval...
        assert!(a.resend_due(now + 10).is_empty());
        // ... then again for what is still missing, once a sample came back.
        a.ingest(&sample("d1", "f", 2, TELEMETRY_VERSION))
            .expect("late");
        let retry = RESEND_RETRY.as_millis() as u64;
        let due = a.resend_due(now + retry);
        assert_eq!(due[0].1.ranges, vec![[3, 4], [6, 7]]);
        // At most MAX_RESEND_ASKS times in all.
        let mut asks = 2;
        let mut t = now + retry;
        loop {
            t += retry;
            if a.resend_due(t).is_empty() {
                break;
            }
            asks += 1;
            assert!(asks <= MAX_RESEND_ASKS, "asked {asks} times");
        }
        assert_eq!(asks, MAX_RESEND_ASKS);
        // A flight whose samples stopped coming long ago is not asked for.
        let mut b = Aggregator::new(tmp.path());
        for seq in [0, 2] {
            b.ingest(&sample("d1", "f", seq, TELEMETRY_VERSION))
                .expect("ingest");
        }
        assert!(b
            .resend_due(unix_ms() + RESEND_FRESH.as_millis() as u64 + 1000)
            .is_empty());
        // Once the gaps are filled nothing is asked.
        b.ingest(&sample("d1", "f", 1, TELEMETRY_VERSION))
            .expect("late");
        assert!(b.resend_due(unix_ms()).is_empty());
        let rep = b.report();
        assert_eq!((rep.flights[0].missing_count, rep.flights[0].late), (0, 1));
    }

    #[test]
    fn rollout_states_are_kept_only_when_they_read_and_match_their_key() {
        let tmp = tempfile::tempdir().expect("tmp");
        let mut a = Aggregator::new(tmp.path());
        let st = RolloutState {
            format_version: ROLLOUT_VERSION,
            route: "r1".into(),
            stable_version: Some(1),
            candidate: None,
            decisions: Vec::new(),
        };
        let json = serde_json::to_vec(&st).expect("json");
        assert!(a.set_rollout(&keys::rollout("r1"), &json).is_ok());
        // On another route's key, of another version, garbage, too big: refused.
        assert!(a.set_rollout(&keys::rollout("r2"), &json).is_err());
        let v9 = serde_json::to_vec(&RolloutState {
            format_version: 9,
            ..st.clone()
        })
        .expect("json");
        assert!(a.set_rollout(&keys::rollout("r1"), &v9).is_err());
        assert!(a.set_rollout(&keys::rollout("r1"), b"{").is_err());
        assert!(a
            .set_rollout(
                &keys::rollout("r1"),
                &vec![b' '; MAX_ROLLOUT_STATE_BYTES + 1]
            )
            .is_err());
        assert_eq!(a.rollouts(), vec![st.clone()]);
        // Kept in the report, and back after a restart.
        let rep = a.report();
        assert_eq!(rep.rollouts, vec![st.clone()]);
        let mut b = Aggregator::new(tmp.path());
        b.restore(&rep);
        assert_eq!(b.rollouts(), vec![st]);
    }

    #[test]
    fn refuses_foreign_keys_bad_versions_and_garbage() {
        let tmp = tempfile::tempdir().expect("tmp");
        let mut a = Aggregator::new(tmp.path());
        assert!(a
            .ingest_bytes("skylane/telemetry/d1", &bytes("d1", 0, TELEMETRY_VERSION))
            .is_ok());
        assert!(matches!(
            a.ingest_bytes("skylane/telemetry/d2", &bytes("d1", 1, TELEMETRY_VERSION)),
            Err(SampleError::WrongKey { .. })
        ));
        assert!(matches!(
            a.ingest_bytes("skylane/telemetry/d1", &bytes("d1", 1, 99)),
            Err(SampleError::Version(_))
        ));
        assert!(matches!(
            a.ingest_bytes("skylane/telemetry/d1", b"{"),
            Err(SampleError::Parse(_))
        ));
        a.set_alive("d3", true);
        let r = a.report();
        assert_eq!(
            (
                r.rejected_samples,
                r.flights.len(),
                r.drones.len(),
                r.drones_alive
            ),
            (3, 1, 2, 1)
        );
        // Unknown route: tracked, no metrics.
        assert!(!r.flights[0].route_known && r.flights[0].mctd_m.is_none());
        // Resume from a report (an older version's JSON state).
        let mut b = Aggregator::new(tmp.path());
        b.restore(&r);
        assert_eq!(b.report().flights, r.flights);
    }

    #[test]
    fn a_route_is_a_name_of_the_routes_folder_never_a_path() {
        let tmp = tempfile::tempdir().expect("tmp");
        let routes = tmp.path().join("routes");
        std::fs::create_dir_all(&routes).expect("routes");
        let text = |n: &str| {
            format!("name = \"{n}\"\nworld = {{ kind = \"blocks\", seed = 1 }}\nwaypoints = [[0.0,0.0],[0.0,10.0]]\n")
        };
        std::fs::write(routes.join("r1.toml"), text("r1")).expect("r1");
        // A valid route file outside the folder, named by path.
        let outside = tmp.path().join("outside.toml");
        std::fs::write(&outside, text("outside")).expect("outside");
        let mut a = Aggregator::new(&routes);
        let mut s = sample("d1", "f1", 0, TELEMETRY_VERSION);
        s.route = "r1".into();
        a.ingest(&s).expect("r1");
        let mut s = sample("d1", "f2", 0, TELEMETRY_VERSION);
        s.route = outside.display().to_string();
        a.ingest(&s).expect("tracked, without metrics");
        let mut s = sample("d1", "f3", 0, TELEMETRY_VERSION);
        s.route = "../outside".into();
        a.ingest(&s).expect("tracked, without metrics");
        let r = a.report();
        let known: Vec<(String, bool)> = r
            .flights
            .iter()
            .map(|f| (f.flight_id.clone(), f.route_known))
            .collect();
        assert_eq!(
            known,
            [
                ("f1".to_string(), true),
                ("f2".to_string(), false),
                ("f3".to_string(), false)
            ]
        );
    }

    #[test]
    fn drones_flights_and_sizes_are_capped_and_counted() {
        let tmp = tempfile::tempdir().expect("tmp");
        let mut a = Aggregator::new(tmp.path());
        // Flights in progress per drone.
        for i in 0..MAX_LIVE_FLIGHTS_PER_DRONE + 3 {
            let _ = a.ingest(&sample("d1", &format!("f{i}"), 0, TELEMETRY_VERSION));
        }
        // Drones.
        for i in 0..MAX_DRONES + 2 {
            let _ = a.ingest(&sample(&format!("x{i}"), "f", 0, TELEMETRY_VERSION));
        }
        // Size.
        let big = vec![b' '; MAX_TELEMETRY_SAMPLE_BYTES + 1];
        assert!(matches!(
            a.ingest_bytes("skylane/telemetry/d1", &big),
            Err(SampleError::TooLarge { .. })
        ));
        // Sequence: an absurd jump.
        let mut s = sample("d1", "f0", u64::MAX, TELEMETRY_VERSION);
        assert!(matches!(
            a.ingest(&s),
            Err(SampleError::ImplausibleSeq { .. })
        ));
        s.seq = 1;
        s.pose.x = f64::INFINITY;
        assert!(matches!(a.ingest(&s), Err(SampleError::NotFinite { .. })));
        let r = a.report();
        assert_eq!(r.dropped.unknown_flights, 3);
        // d1 is one of the drones; the x-drones fill the rest.
        assert_eq!(r.dropped.unknown_drones, 3);
        assert_eq!(r.dropped.oversized, 1);
        assert_eq!(r.dropped.implausible_seq, 1);
        assert_eq!(r.dropped.not_finite, 1);
        assert_eq!(r.drones.len(), MAX_DRONES);
        assert!(r.to_text().contains("dropped by the service"));
    }

    #[test]
    fn no_lifetime_cap_ended_flights_leave_memory_and_the_flight_rate_throttles_not_cuts_off() {
        let tmp = tempfile::tempdir().expect("tmp");
        let limits = RateLimits {
            flights_per_hour: 3600.0 * 1000.0,
            flight_burst: 1000.0,
            ..Default::default()
        };
        let mut a = Aggregator::new(tmp.path()).with_limits(limits);
        // 300 flights, more than the old lifetime cap of 256, each ended and written.
        for i in 0..300 {
            let f = format!("f{i}");
            let mut s = sample("d1", &f, 0, TELEMETRY_VERSION);
            s.state = FlightState::Done;
            a.ingest(&s).expect("ingest");
            let due = a.due(unix_ms());
            assert_eq!(due.rows.len(), 1, "flight {i} due");
            a.mark_written(&due);
            assert_eq!(a.evict(unix_ms() + 1, 0), 1);
        }
        assert_eq!(a.flights().count(), 0);
        assert_eq!(a.report().dropped.total(), 0);
        // A late sample of an evicted flight is not a new flight.
        assert!(a.ingest(&sample("d1", "f7", 1, TELEMETRY_VERSION)).is_err());
        assert_eq!(a.report().dropped.after_end, 1);
        // At the default rate: the burst, then throttled and counted, never cut off for good.
        let mut b = Aggregator::new(tmp.path());
        let mut ok = 0;
        for i in 0..30 {
            let mut s = sample("d2", &format!("g{i}"), 0, TELEMETRY_VERSION);
            s.state = FlightState::Done;
            if b.ingest(&s).is_ok() {
                ok += 1;
            }
            let due = b.due(unix_ms());
            b.mark_written(&due);
            b.evict(unix_ms() + 1, 0);
        }
        assert_eq!(ok, crate::defaults::FLIGHT_BURST_PER_DRONE as usize);
        let r = b.report();
        assert_eq!(r.dropped.throttled, 30 - ok as u64);
        assert_eq!(r.throttled.get("d2").copied(), Some(30 - ok as u64));
    }

    #[test]
    fn a_corrupt_state_file_is_set_aside() {
        let tmp = tempfile::tempdir().expect("tmp");
        let p = tmp.path().join(STATE_FILE);
        std::fs::write(&p, b"{\"format_version\": 2, \"flights\": [tru").expect("write");
        let (state, aside) = load_state_or_set_aside(&p);
        assert!(state.is_none());
        let aside = aside.expect("moved aside");
        assert!(aside.is_file() && !p.exists());
        assert!(aside
            .file_name()
            .is_some_and(|n| n.to_string_lossy().starts_with("fleet-state.json.corrupt-")));
        // No file at all is no error.
        assert_eq!(load_state_or_set_aside(&p), (None, None));
    }
}
