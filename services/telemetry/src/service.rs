//! The telemetry service: subscribes to every drone's telemetry (`keys::TELEMETRY_ALL`),
//! liveliness (`keys::DRONE_ALIVE_ALL`) and camera thumbnails (`keys::THUMBNAIL_ALL`),
//! feeds an [`Aggregator`], answers the fleet report on `keys::TELEMETRY_REPORT`, saves it
//! to `STATE/fleet-state.json` (atomic write) every snapshot interval, from which a
//! restarted service resumes, and serves the live view ([`crate::live`]: the dashboard and
//! the Foxglove feed) from the same aggregator.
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
//! - new drones, a drone's flights and its samples are capped ([`crate::defaults`]); what is
//!   over a cap is dropped;
//! - sequence numbers cannot overflow, and an absurd jump is refused, not counted as loss;
//! - every refusal and drop is counted in the report ([`FleetReport::rejected_samples`],
//!   [`Dropped`]) and logged at 1, 2, 4, 8, ... of a kind (a flood does not flood the log);
//! - a state file that does not parse is moved aside (`fleet-state.json.corrupt-<time>`)
//!   with the reason logged, and the service starts empty.
//!
//! ## Nothing slow on the runtime's workers
//! Zenoh's callbacks only check a sample's size and queue it ([`INGEST_QUEUE`]); one ingest
//! thread parses and aggregates (reading a route file the first time a route is named).
//! Report queries and state saves (building the whole report, JSON, the write and its fsync)
//! run on Tokio's blocking pool, holding the aggregator's lock only while the flights are
//! copied out.

use crate::defaults::{
    INGEST_QUEUE, MAX_DRONES, MAX_FLIGHTS_PER_DRONE, MAX_RESEND_ASKS, MAX_SAMPLES_PER_DRONE,
    MAX_UNKNOWN_ROUTES, RESEND_CHECK, RESEND_FRESH, RESEND_RETRY,
};
use crate::flight::{FlightTracker, Pushed};
use crate::foxfeed::FoxgloveFeed;
use crate::http::{Dashboard, HttpServer};
use crate::live::LiveModel;
use crate::report::{Dropped, FleetReport};
use crate::thumbs::Thumbnails;
use skylane_core::keys;
use skylane_core::rollout::{RolloutState, VersionFiguresReply, ROLLOUT_VERSION};
use skylane_core::wire::{
    check_version, ReceiptQuery, ResendRequest, TelemetrySample, MAX_RESEND_RANGES,
    MAX_RESEND_REQUEST_BYTES, MAX_TELEMETRY_SAMPLE_BYTES, RESEND_VERSION, TELEMETRY_VERSION,
};
use skylane_core::{Route, RouteError};
use std::collections::{BTreeMap, HashMap};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::mpsc::{sync_channel, Receiver, SyncSender, TrySendError};
use std::sync::{Arc, Mutex};
use std::time::Duration;
use zenoh::Wait as _;

/// File name of the saved state in the state folder.
pub const STATE_FILE: &str = "fleet-state.json";
/// Default interval between two state saves.
pub const DEFAULT_SNAPSHOT_INTERVAL: Duration = crate::defaults::SNAPSHOT_INTERVAL;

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

/// What the aggregator knows of one drone: its flights and samples so far.
#[derive(Debug, Clone, Copy, Default)]
struct DroneUse {
    flights: usize,
    samples: u64,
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
        }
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
        self.drones.insert(id.to_string(), DroneUse::default());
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
        if worth_logging(count) {
            tracing::warn!(count, "telemetry refused: {e}");
        }
        e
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
        let usage = self.drones.get(&s.drone_id).copied().unwrap_or_default();
        if usage.samples >= MAX_SAMPLES_PER_DRONE {
            return Err(self.drop_sample(SampleError::OverLimit("samples of the drone")));
        }
        let k = (s.drone_id.clone(), s.flight_id.clone());
        if !self.flights.contains_key(&k) {
            if usage.flights >= MAX_FLIGHTS_PER_DRONE {
                return Err(self.drop_sample(SampleError::OverLimit("flights")));
            }
            let route = self.route(&s.route);
            self.flights.insert(
                k.clone(),
                FlightTracker::new(&s.drone_id, &s.flight_id, &s.route, route.as_ref()),
            );
            if let Some(u) = self.drones.get_mut(&s.drone_id) {
                u.flights += 1;
            }
        }
        let pushed = self.flights.get_mut(&k).map(|t| (t.push(s), t.next_seq()));
        match pushed {
            Some((Pushed::Implausible, next)) => {
                return Err(self.drop_sample(SampleError::ImplausibleSeq { seq: s.seq, next }))
            }
            Some((Pushed::Taken, _)) => {
                if let Some(u) = self.drones.get_mut(&s.drone_id) {
                    u.samples += 1;
                }
            }
            _ => {}
        }
        self.arrivals.insert(k, unix_ms());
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

    /// A counter that grows with every change (to skip saving an unchanged state).
    pub fn changes(&self) -> u64 {
        self.changes
    }

    /// What [`FleetReport::build`] needs, copied out (the heavy part of a report that must
    /// hold the aggregator: the flights' paths).
    fn parts(&self) -> ReportParts {
        ReportParts {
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

    /// The fleet report now.
    pub fn report(&self) -> FleetReport {
        self.parts().build()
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

    /// Resumes from a saved report (liveliness starts unknown = not alive), within the
    /// service's limits.
    pub fn restore(&mut self, saved: &FleetReport) {
        for f in &saved.flights {
            if !self.admit_drone(&f.drone_id) {
                continue;
            }
            let usage = self.drones.get(&f.drone_id).copied().unwrap_or_default();
            if usage.flights >= MAX_FLIGHTS_PER_DRONE {
                continue;
            }
            let route = self.route(&f.route);
            let t = FlightTracker::restore(f, route.as_ref());
            if let Some(u) = self.drones.get_mut(&f.drone_id) {
                u.flights += 1;
                u.samples = u.samples.saturating_add(t.samples());
            }
            self.flights
                .insert((f.drone_id.clone(), f.flight_id.clone()), t);
            self.alive.entry(f.drone_id.clone()).or_insert(false);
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
    }
}

/// A report's parts, copied out of the aggregator.
struct ReportParts {
    flights: Vec<crate::report::FlightReport>,
    alive: BTreeMap<String, bool>,
    rejected: u64,
    dropped: Dropped,
    rollouts: Vec<RolloutState>,
}

impl ReportParts {
    fn build(self) -> FleetReport {
        FleetReport::build(self.flights, &self.alive, self.rejected)
            .with_dropped(self.dropped)
            .with_rollouts(self.rollouts)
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

/// Saves a state atomically (temp file, fsync, rename).
pub fn save_state(path: &Path, report: &FleetReport) -> Result<(), TelemetryError> {
    let err = |m: String| TelemetryError::State {
        path: path.into(),
        message: m,
    };
    let bytes = serde_json::to_vec(report).map_err(|e| err(e.to_string()))?;
    let tmp = path.with_extension(format!("tmp-{}", std::process::id()));
    let mut f = std::fs::File::create(&tmp).map_err(|e| err(e.to_string()))?;
    f.write_all(&bytes)
        .and_then(|_| f.sync_all())
        .map_err(|e| err(e.to_string()))?;
    std::fs::rename(&tmp, path).map_err(|e| err(e.to_string()))?;
    Ok(())
}

/// Settings of the service.
#[derive(Debug)]
pub struct TelemetryConfig {
    /// Zenoh session settings.
    pub zenoh: zenoh::Config,
    /// Route files folder.
    pub routes_dir: PathBuf,
    /// Where to save the state (and resume from); none: memory only.
    pub state_dir: Option<PathBuf>,
    /// Interval between state saves.
    pub snapshot_interval: Duration,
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
) {
    for input in rx {
        let mut g = lock(&agg);
        let lost = overflow.swap(0, std::sync::atomic::Ordering::Relaxed);
        if lost > 0 {
            g.count_overload(lost);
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
                answer_receipt(&q, answer);
            }
        }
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

/// The report as JSON, built on the blocking pool.
async fn report_json(agg: &Arc<Mutex<Aggregator>>) -> Result<String, TelemetryError> {
    let a = agg.clone();
    tokio::task::spawn_blocking(move || {
        let parts = lock(&a).parts();
        serde_json::to_string(&parts.build()).unwrap_or_else(|_| "{}".into())
    })
    .await
    .map_err(|e| TelemetryError::Task(e.to_string()))
}

/// Saves the state if it changed since `last` (on the blocking pool); returns the change
/// counter saved.
async fn save_changed(agg: &Arc<Mutex<Aggregator>>, path: &Path, last: u64) -> u64 {
    let a = agg.clone();
    let p = path.to_path_buf();
    tokio::task::spawn_blocking(move || {
        let (parts, changes) = {
            let g = lock(&a);
            if g.changes() == last {
                return last;
            }
            (g.parts(), g.changes())
        };
        match save_state(&p, &parts.build()) {
            Ok(()) => changes,
            Err(e) => {
                tracing::error!("{e}");
                last
            }
        }
    })
    .await
    .unwrap_or(last)
}

/// Runs the service until `shutdown` resolves; saves the state a last time on the way out.
pub async fn run(
    cfg: TelemetryConfig,
    shutdown: impl std::future::Future<Output = ()>,
) -> Result<(), TelemetryError> {
    let state_file = cfg.state_dir.as_ref().map(|d| d.join(STATE_FILE));
    let routes_dir = cfg.routes_dir.clone();
    let (state_dir, sf) = (cfg.state_dir.clone(), state_file.clone());
    // Reading (and maybe moving aside) the saved state and the routes: file work, off the
    // runtime's workers.
    let agg = tokio::task::spawn_blocking(move || -> Result<Aggregator, TelemetryError> {
        let mut agg = Aggregator::new(&routes_dir);
        if let Some(d) = &state_dir {
            std::fs::create_dir_all(d).map_err(|e| TelemetryError::State {
                path: d.clone(),
                message: e.to_string(),
            })?;
        }
        if let Some(p) = &sf {
            if let (Some(saved), _) = load_state_or_set_aside(p) {
                tracing::info!(
                    flights = saved.flights.len(),
                    "resuming from {}",
                    p.display()
                );
                agg.restore(&saved);
            }
        }
        Ok(agg)
    })
    .await
    .map_err(|e| TelemetryError::Task(e.to_string()))??;
    let agg = Arc::new(Mutex::new(agg));
    let (tx, rx) = sync_channel::<Input>(INGEST_QUEUE);
    let overflow = Arc::new(std::sync::atomic::AtomicU64::new(0));
    let ingest = {
        let (a, o) = (agg.clone(), overflow.clone());
        std::thread::Builder::new()
            .name("telemetry-ingest".into())
            .spawn(move || ingest_loop(rx, a, o))
            .map_err(|e| TelemetryError::Task(e.to_string()))?
    };
    let session = zenoh::open(cfg.zenoh).await.map_err(zerr)?;

    let (t, o) = (tx.clone(), overflow.clone());
    let telemetry = session
        .declare_subscriber(keys::TELEMETRY_ALL)
        .callback(move |s| {
            // Only the size is looked at here; a too-big payload is not even copied.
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
        .declare_subscriber(keys::DRONE_ALIVE_ALL)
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
        .declare_queryable(keys::TELEMETRY_RECEIPT_ALL)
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

    let mut last = u64::MAX;
    let mut tick = tokio::time::interval(cfg.snapshot_interval);
    let mut resend_tick = tokio::time::interval(RESEND_CHECK);
    tokio::pin!(shutdown);
    loop {
        tokio::select! {
            _ = &mut shutdown => break,
            _ = tick.tick() => {
                if let Some(p) = &state_file {
                    last = save_changed(&agg, p, last).await;
                }
            }
            _ = resend_tick.tick() => ask_for_missing(&session, &agg).await,
            q = report_q.recv_async() => {
                let Ok(q) = q else { break };
                let json = report_json(&agg).await?;
                if let Err(e) = q.reply(keys::TELEMETRY_REPORT, json).await {
                    tracing::warn!("report reply failed: {e}");
                }
            }
            q = figures_q.recv_async() => {
                let Ok(q) = q else { break };
                let a = agg.clone();
                let json = tokio::task::spawn_blocking(move || {
                    serde_json::to_string(&lock(&a).version_figures()).unwrap_or_else(|_| "{}".into())
                })
                .await
                .map_err(|e| TelemetryError::Task(e.to_string()))?;
                if let Err(e) = q.reply(keys::TELEMETRY_ROLLOUT, json).await {
                    tracing::warn!("figures reply failed: {e}");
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
    if let Some(p) = &state_file {
        save_changed(&agg, p, last).await;
    }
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
        // Save and resume.
        let p = tmp.path().join(STATE_FILE);
        save_state(&p, &r).expect("save");
        let mut b = Aggregator::new(tmp.path());
        b.restore(&load_state(&p).expect("load").expect("some"));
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
        // Flights per drone.
        for i in 0..MAX_FLIGHTS_PER_DRONE + 3 {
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
