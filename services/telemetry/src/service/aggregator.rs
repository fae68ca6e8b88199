//! The aggregator: every flight in memory (its tracker), the drones' rates and liveliness,
//! the route files, the counters of refused and dropped samples, and what is due for the
//! database (rows, checkpoints, the service state).

use crate::defaults::MAX_DRONES;
use crate::defaults::MAX_LIVE_FLIGHTS_PER_DRONE;
use crate::defaults::MAX_RESEND_ASKS;
use crate::defaults::MAX_UNKNOWN_ROUTES;
use crate::defaults::RESEND_FRESH;
use crate::defaults::RESEND_RETRY;
use crate::defaults::STALE_FLIGHT;
use crate::defaults::WRITE_QUEUE;
use crate::fair::Bucket;
use crate::fair::RateLimits;
use crate::flight::FlightTracker;
use crate::flight::Pushed;
use crate::report::Dropped;
use crate::report::FleetReport;
use crate::report::FlightReport;
use crate::store::Checkpoint;
use crate::store::FlightFilter;
use skylane_core::keys;
use skylane_core::rollout::GateFlight;
use skylane_core::rollout::GateFlightsReply;
use skylane_core::rollout::GateQuery;
use skylane_core::rollout::RolloutState;
use skylane_core::rollout::VersionFiguresReply;
use skylane_core::rollout::ROLLOUT_VERSION;
use skylane_core::wire::check_version;
use skylane_core::wire::ResendRequest;
use skylane_core::wire::TelemetrySample;
use skylane_core::wire::MAX_RESEND_RANGES;
use skylane_core::wire::MAX_TELEMETRY_SAMPLE_BYTES;
use skylane_core::wire::RESEND_VERSION;
use skylane_core::wire::TELEMETRY_VERSION;
use skylane_core::Route;
use skylane_core::RouteError;
use std::collections::BTreeMap;
use std::collections::HashMap;
use std::collections::HashSet;
use std::collections::VecDeque;
use std::path::PathBuf;

/// Flights that left memory remembered (so a late sample of one is not a new flight).
pub const RECENT_ENDED: usize = 65_536;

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
pub(super) struct DroneUse {
    live_flights: usize,
    new_flights: Bucket,
}

/// Asks the database whether a flight ended and was written already (drone, flight).
pub type HistoryProbe = Box<dyn FnMut(&str, &str) -> bool + Send>;

/// A [`HistoryProbe`], for `Debug`.
pub(super) struct Probe(Option<HistoryProbe>);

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
    pub(super) flights: BTreeMap<(String, String), FlightTracker>,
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
pub(super) fn worth_logging(count: u64) -> bool {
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
    pub(super) fn route(&mut self, name: &str) -> Option<Route> {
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
    pub(super) fn admit_drone(&mut self, id: &str) -> bool {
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

    pub(super) fn drop_sample(&mut self, e: SampleError) -> SampleError {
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
    pub(super) fn already_ended(&mut self, k: &(String, String)) -> bool {
        if self.recent_set.contains(k) {
            return true;
        }
        let found = self.probe.0.as_mut().is_some_and(|p| p(&k.0, &k.1));
        if found {
            self.remember_ended(k.clone());
        }
        found
    }

    pub(super) fn remember_ended(&mut self, k: (String, String)) {
        if self.recent_set.insert(k.clone()) {
            self.recent_ended.push_back(k);
            while self.recent_ended.len() > RECENT_ENDED {
                if let Some(old) = self.recent_ended.pop_front() {
                    self.recent_set.remove(&old);
                }
            }
        }
    }

    /// Closes the flights the ground judged completed whose drone sent no final sample within
    /// [`crate::defaults::FLIGHT_CLOSE_GRACE`] (see [`FlightTracker::note_end`]); how many.
    pub fn close_waiting(&mut self, now_ms: u64) -> usize {
        let mut closed = 0;
        for t in self.flights.values_mut().filter(|t| t.awaits_close()) {
            t.note_end(now_ms);
            if t.ended_unix_ms().is_some() {
                closed += 1;
            }
        }
        if closed > 0 {
            self.changes += 1;
        }
        closed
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
    pub(super) fn parts(&self) -> ReportParts {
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
    pub(super) fn parts_matching(&self, filter: &FlightFilter) -> ReportParts {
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
pub(super) struct ReportParts {
    pub(super) in_memory: usize,
    pub(super) unwritten: usize,
    pub(super) throttled: BTreeMap<String, u64>,
    pub(super) flights: Vec<crate::report::FlightReport>,
    pub(super) alive: BTreeMap<String, bool>,
    pub(super) rejected: u64,
    pub(super) dropped: Dropped,
    pub(super) rollouts: Vec<RolloutState>,
}

impl ReportParts {
    pub(super) fn build(self) -> FleetReport {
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
