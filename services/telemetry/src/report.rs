//! The fleet report: per flight, per drone, per route and for the whole fleet; what the
//! telemetry service saves and answers, and what `skylane fleet report` prints and writes
//! (JSON, Markdown, one PNG per route with every flown path over the waypoints).

use serde::{Deserialize, Serialize};
use skylane_core::metrics::Completion;
use skylane_core::rollout::{
    GateFlight, GateFlightsReply, GateQuery, RolloutState, VersionFigures, GATE_QUERY_VERSION,
    MAX_GATE_FLIGHTS,
};
use skylane_core::wire::FlightState;
use std::collections::BTreeMap;
use std::fmt::Write as _;

mod files;
mod shards;
pub use files::{plot_route, write_report, ReportError, WrittenReport};
pub use shards::merge_shard_reports;
use std::path::PathBuf;

/// Format version of [`FleetReport`] (2: the strict judge's outcomes, the paper's MCTD,
/// means over all and over completed flights).
pub const REPORT_VERSION: u32 = 2;
/// Size of each route plot, pixels.
pub const PLOT_SIZE: (u32, u32) = (900, 900);

/// Missing sequence numbers `[start, end)`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct SeqRange {
    /// First missing.
    pub start: u64,
    /// One past the last missing.
    pub end: u64,
}

/// A model a flight reported running, from the first sample that named it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ModelSeen {
    /// Artifact sha256.
    pub sha256: String,
    /// Registry version.
    pub version: Option<u64>,
    /// First sequence number with it.
    pub first_seq: u64,
    /// Flight time of that sample, seconds.
    pub first_time_s: f64,
}

/// One flight.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FlightReport {
    /// Drone.
    pub drone_id: String,
    /// Flight.
    pub flight_id: String,
    /// Route flown.
    pub route: String,
    /// Whether the route file was found (else no metrics).
    pub route_known: bool,
    /// Samples received (duplicates not counted).
    pub samples: u64,
    /// One past the highest sequence number received.
    pub next_seq: u64,
    /// Highest sequence number received.
    pub last_seq: Option<u64>,
    /// Sequence numbers never received, as ranges.
    pub missing: Vec<SeqRange>,
    /// How many sequence numbers are missing.
    pub missing_count: u64,
    /// Duplicates ignored.
    pub duplicates: u64,
    /// Samples that arrived after later ones (filled a gap).
    pub late: u64,
    /// Last state reported.
    pub state: FlightState,
    /// Flight time of the latest sample, seconds.
    pub last_time_s: f64,
    /// MWMD so far, metres.
    pub mwmd_m: Option<f64>,
    /// MCTD so far (the paper's definition), metres.
    pub mctd_m: Option<f64>,
    /// Mean cross-track distance to the nearest leg so far, metres (not the paper's MCTD).
    #[serde(default)]
    pub xtd_m: Option<f64>,
    /// Largest distance to the nearest leg, metres.
    pub max_cross_track_m: Option<f64>,
    /// Waypoints passed in order so far.
    #[serde(default)]
    pub waypoints_passed: Option<usize>,
    /// The outcome's name (`in_progress` while flying), see [`Completion::OUTCOMES`].
    #[serde(default)]
    pub outcome: Option<String>,
    /// Completion against the route's limits.
    pub completion: Option<Completion>,
    /// The outcome the drone reported on its last sample (a collision only the drone sees).
    #[serde(default)]
    pub drone_outcome: Option<Completion>,
    /// The model status of the latest sample (stale manifest, last refusal).
    #[serde(default)]
    pub model_status: skylane_core::wire::ModelStatus,
    /// Models run, in order.
    pub models: Vec<ModelSeen>,
    /// The drone's liveliness token is present.
    pub alive: bool,
    /// Flown path: [x, y, time_s] per sample, in arrival order.
    pub path: Vec<[f64; 3]>,
    /// When the ground closed the flight (the drone's final sample, a failure judged, or
    /// [`crate::defaults::FLIGHT_CLOSE_GRACE`] after it judged it completed), milliseconds
    /// since the Unix epoch; none while it flies or waits for its final sample.
    #[serde(default)]
    pub ended_unix_ms: Option<u64>,
    /// When the ground saw the flight's first sample, milliseconds since the Unix epoch.
    #[serde(default)]
    pub started_unix_ms: Option<u64>,
    /// The flight log the drone uploaded (`skylane flights upload`), verified and kept
    /// beside the flight's row; none until one is.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub log: Option<UploadedLog>,
}

/// A flight's uploaded log, as the flight history records it (table `flight_logs`).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct UploadedLog {
    /// The file, relative to the telemetry state folder
    /// (`flight-logs/<drone_id>/<flight_id>.mcap`).
    pub file: String,
    /// Its size, bytes.
    pub bytes: u64,
    /// Its sha256, hex (verified whole and per chunk on arrival).
    pub sha256: String,
    /// When the upload completed, milliseconds since the Unix epoch.
    pub uploaded_unix_ms: u64,
}

impl FlightReport {
    /// The model version the flight counts for in the live figures, with its model: the
    /// model it ended on, when that model flew it from within its first
    /// [`crate::defaults::VERSION_TAKEOVER_SHARE`] of samples (see [`version_figures`]).
    pub fn counted_model(&self) -> Option<(u64, &ModelSeen)> {
        let last = self.models.last()?;
        let took_over = last.first_seq as f64
            <= crate::defaults::VERSION_TAKEOVER_SHARE * self.next_seq.max(1) as f64;
        Some((last.version?, last)).filter(|_| took_over)
    }

    /// Whether the flight has ended as the ground judged it (an outcome other than
    /// `in_progress`).
    pub fn has_ended(&self) -> bool {
        self.outcome.as_deref().is_some_and(|o| o != "in_progress")
    }

    /// The flight as the rollout gate sees it: none while it flies or when it counts for
    /// no model version ([`FlightReport::counted_model`]).
    pub fn gate_flight(&self) -> Option<GateFlight> {
        if !self.has_ended() {
            return None;
        }
        let (version, model) = self.counted_model()?;
        Some(GateFlight {
            drone_id: self.drone_id.clone(),
            flight_id: self.flight_id.clone(),
            route: self.route.clone(),
            version,
            sha256: model.sha256.clone(),
            outcome: self.outcome.clone().unwrap_or_default(),
            drone_outcome: self.drone_outcome.as_ref().map(|c| c.outcome().to_string()),
            mwmd_m: self.mwmd_m,
            mctd_m: self.mctd_m,
            max_cross_track_m: self.max_cross_track_m,
            samples: self.samples,
            ended_unix_s: self.ended_unix_ms.unwrap_or(0) / 1000,
        })
    }
}

/// Whether `f` answers the gate's query `q` (its route, one of its models, one of its drones
/// or any, ended at or after its time).
pub fn gate_matches(q: &GateQuery, f: &GateFlight) -> bool {
    f.route == q.route
        && q.sha256s.iter().any(|s| s == &f.sha256)
        && (q.drones.is_empty() || q.drones.iter().any(|d| d == &f.drone_id))
        && f.ended_unix_s >= q.since_unix_s
}

/// The gate's answer from matching flights: oldest end first, at most
/// [`MAX_GATE_FLIGHTS`] (then `truncated`).
pub fn gate_reply(mut flights: Vec<GateFlight>) -> GateFlightsReply {
    flights.sort_by(|a, b| {
        (a.ended_unix_s, &a.drone_id, &a.flight_id).cmp(&(
            b.ended_unix_s,
            &b.drone_id,
            &b.flight_id,
        ))
    });
    let truncated = flights.len() > MAX_GATE_FLIGHTS;
    flights.truncate(MAX_GATE_FLIGHTS);
    GateFlightsReply {
        format_version: GATE_QUERY_VERSION,
        generated_unix_s: std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_secs())
            .unwrap_or(0),
        flights,
        truncated,
    }
}

/// Mean of the `Some` values.
fn mean(v: impl Iterator<Item = Option<f64>>) -> Option<f64> {
    let (mut s, mut n) = (0.0, 0usize);
    for x in v.flatten() {
        s += x;
        n += 1;
    }
    (n > 0).then(|| s / n as f64)
}

/// Aggregates of a set of flights.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Aggregate {
    /// Flights.
    pub flights: usize,
    /// Flights that have ended (any outcome but `in_progress`).
    pub ended: usize,
    /// Flights that completed the route.
    pub completed: usize,
    /// `completed / ended` (none before a flight ends).
    pub completion_rate: Option<f64>,
    /// Flights per outcome name (`in_progress` for those still flying).
    pub outcomes: BTreeMap<String, usize>,
    /// Samples received.
    pub samples: u64,
    /// Sequence numbers missing.
    pub missing: u64,
    /// Mean over all flights of MWMD, metres.
    pub mean_mwmd_m: Option<f64>,
    /// Mean over all flights of MCTD (the paper's), metres.
    pub mean_mctd_m: Option<f64>,
    /// Mean over completed flights of MWMD, metres.
    pub mean_mwmd_completed_m: Option<f64>,
    /// Mean over completed flights of MCTD, metres.
    pub mean_mctd_completed_m: Option<f64>,
    /// Mean over all flights of the cross-track to the nearest leg, metres.
    pub mean_xtd_m: Option<f64>,
}

impl Aggregate {
    /// The aggregate of `fl` (what every level of the report holds: the fleet, a route, a
    /// drone).
    pub fn of<'a>(fl: impl Iterator<Item = &'a FlightReport> + Clone) -> Self {
        let done = fl
            .clone()
            .filter(|f| f.completion.as_ref().is_some_and(|c| c.is_completed()));
        let mut outcomes: BTreeMap<String, usize> = BTreeMap::new();
        for f in fl.clone() {
            *outcomes
                .entry(f.outcome.clone().unwrap_or_else(|| "unknown".into()))
                .or_default() += 1;
        }
        let flights = fl.clone().count();
        let ended = flights - outcomes.get("in_progress").copied().unwrap_or(0);
        let completed = done.clone().count();
        Self {
            flights,
            ended,
            completed,
            completion_rate: (ended > 0).then(|| completed as f64 / ended as f64),
            outcomes,
            samples: fl.clone().fold(0u64, |n, f| n.saturating_add(f.samples)),
            missing: fl
                .clone()
                .fold(0u64, |n, f| n.saturating_add(f.missing_count)),
            mean_mwmd_m: mean(fl.clone().map(|f| f.mwmd_m)),
            mean_mctd_m: mean(fl.clone().map(|f| f.mctd_m)),
            mean_mwmd_completed_m: mean(done.clone().map(|f| f.mwmd_m)),
            mean_mctd_completed_m: mean(done.map(|f| f.mctd_m)),
            mean_xtd_m: mean(fl.map(|f| f.xtd_m)),
        }
    }

    /// Outcome counts other than `completed`, as `crashed 1, drifted 2` (empty when none).
    pub fn failures(&self) -> String {
        self.outcomes
            .iter()
            .filter(|(k, v)| **v > 0 && k.as_str() != "completed")
            .map(|(k, v)| format!("{k} {v}"))
            .collect::<Vec<_>>()
            .join(", ")
    }
}

/// One drone.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DroneReport {
    /// Drone.
    pub drone_id: String,
    /// Liveliness token present.
    pub alive: bool,
    /// Its flights.
    pub totals: Aggregate,
    /// The last model it reported.
    pub model_sha256: Option<String>,
    /// That model's registry version.
    pub model_version: Option<u64>,
}

/// One route.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RouteReport {
    /// Route.
    pub route: String,
    /// Its flights.
    pub totals: Aggregate,
}

/// Samples the telemetry service dropped on purpose, by reason (see
/// `crate::defaults`): what a sender could not make it keep.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Dropped {
    /// Bigger than `skylane_core::wire::MAX_TELEMETRY_SAMPLE_BYTES`.
    pub oversized: u64,
    /// From a drone id beyond the number of drones tracked.
    pub unknown_drones: u64,
    /// From a flight beyond the flights tracked per drone.
    pub unknown_flights: u64,
    /// Beyond a drone's sample budget.
    pub over_budget: u64,
    /// With a sequence number implausibly far past the flight's next one.
    pub implausible_seq: u64,
    /// With a position or time that is not a finite number.
    pub not_finite: u64,
    /// The ingest queue was full (the service fell behind).
    pub overload: u64,
    /// Over the drone's sample or flight rate (`crate::fair`): throttled, not cut off.
    #[serde(default)]
    pub throttled: u64,
    /// Of a flight that had ended and was written already.
    #[serde(default)]
    pub after_end: u64,
    /// New flights while too many ended ones wait for the database
    /// (`crate::defaults::WRITE_QUEUE`).
    #[serde(default)]
    pub db_backlog: u64,
}

impl Dropped {
    /// All of them.
    pub fn total(&self) -> u64 {
        [
            self.oversized,
            self.unknown_drones,
            self.unknown_flights,
            self.over_budget,
            self.implausible_seq,
            self.not_finite,
            self.overload,
            self.throttled,
            self.after_end,
            self.db_backlog,
        ]
        .iter()
        .fold(0u64, |n, v| n.saturating_add(*v))
    }

    /// The non-zero counts as `oversized 3, overload 1` (empty when none).
    pub fn describe(&self) -> String {
        [
            ("oversized", self.oversized),
            ("unknown drones", self.unknown_drones),
            ("unknown flights", self.unknown_flights),
            ("over budget", self.over_budget),
            ("implausible seq", self.implausible_seq),
            ("not finite", self.not_finite),
            ("overload", self.overload),
            ("throttled", self.throttled),
            ("after end", self.after_end),
            ("database backlog", self.db_backlog),
        ]
        .iter()
        .filter(|(_, v)| *v > 0)
        .map(|(k, v)| format!("{k} {v}"))
        .collect::<Vec<_>>()
        .join(", ")
    }
}

/// The whole report.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FleetReport {
    /// Always [`REPORT_VERSION`].
    pub format_version: u32,
    /// When it was made, seconds since the Unix epoch.
    pub generated_unix_s: u64,
    /// Samples refused (unparsable, wrong version, on another drone's key).
    pub rejected_samples: u64,
    /// Samples dropped past the service's limits, by reason.
    #[serde(default)]
    pub dropped: Dropped,
    /// Every flight.
    pub flights: Vec<FlightReport>,
    /// Every drone seen (telemetry or liveliness).
    pub drones: Vec<DroneReport>,
    /// Every route flown.
    pub routes: Vec<RouteReport>,
    /// The fleet.
    pub fleet: Aggregate,
    /// Drones whose liveliness token is present.
    pub drones_alive: usize,
    /// Live figures per route and model version (the flights that flew only that version):
    /// what the registry's rollout controller gates canary candidates on.
    #[serde(default)]
    pub versions: Vec<VersionFigures>,
    /// Each route's rollout as the registry last announced it (stable version, candidate
    /// and its drones, decisions).
    #[serde(default)]
    pub rollouts: Vec<RolloutState>,
    /// Samples throttled per drone (over its rate; see `crate::fair`).
    #[serde(default)]
    pub throttled: BTreeMap<String, u64>,
    /// More flights matched than one report carries (the newest were kept).
    #[serde(default)]
    pub truncated: bool,
    /// The flight history database, as the service sees it.
    #[serde(default)]
    pub history: Option<HistoryStatus>,
    /// What the database holds, when asked (`skylane fleet report --storage`).
    #[serde(default)]
    pub storage: Option<crate::store::StorageStats>,
    /// Which telemetry shards the report covers (none: a service without a database, or a
    /// report read from the database alone).
    #[serde(default)]
    pub shards: Option<ShardCoverage>,
}

/// Which telemetry shards a report covers: every shard shares the ended flights (one
/// database), but the flights in progress are in the memory of the shard that takes the
/// drone, so a shard that did not answer leaves its flights in progress out.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct ShardCoverage {
    /// The shards whose reports are in this one (their flights in progress included).
    pub answered: Vec<String>,
    /// The shards known (fleet.toml's `[[telemetry.shard]]`, or a shard that saved its
    /// counters in the database) that did not answer: their ended flights are counted (from
    /// the database), their flights in progress and their counters are not.
    pub not_answered: Vec<String>,
}

/// The flight history database, as the service sees it (in the report).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct HistoryStatus {
    /// The database.
    pub db: String,
    /// Whether the last write succeeded.
    pub up: bool,
    /// The last error, if the database is away.
    pub last_error: Option<String>,
    /// Ended flights waiting in memory for the database.
    pub waiting: usize,
    /// Ended flights written since the service started.
    pub written: u64,
    /// Writes that failed since the service started (each retried).
    pub failed_writes: u64,
    /// Flights in memory (in progress, or ended and lingering for late samples).
    pub in_memory: usize,
}

impl HistoryStatus {
    /// One line (two when it is away: the error): the database, up or away, what waits.
    pub fn to_text(&self) -> String {
        let mut s = format!(
            "flight history: {} {}; {} written, {} ended waiting in memory, {} in memory, {} failed writes\n",
            self.db,
            if self.up { "up" } else { "AWAY (kept in memory, retried)" },
            self.written,
            self.waiting,
            self.in_memory,
            self.failed_writes
        );
        if let Some(e) = self.last_error.as_ref().filter(|_| !self.up) {
            s.push_str(&format!("  last error: {e}\n"));
        }
        s
    }
}

/// Percentile `p` (0–1) of sorted values, by linear interpolation.
fn percentile(sorted: &[f64], p: f64) -> Option<f64> {
    if sorted.is_empty() {
        return None;
    }
    let x = p.clamp(0.0, 1.0) * (sorted.len() - 1) as f64;
    let (lo, hi) = (x.floor() as usize, x.ceil() as usize);
    Some(sorted[lo] + (sorted[hi] - sorted[lo]) * (x - lo as f64))
}

/// The live figures per (route, version) of `flights`. A flight counts for the model it
/// ended on when that model flew it from within its first
/// [`crate::defaults::VERSION_TAKEOVER_SHARE`] of samples (a canary drone boots its cached
/// model and takes the candidate a moment later); one that swapped models later, as a
/// drone does when a candidate is rolled back mid-flight, counts for none, and so does one
/// that reported no model. Means and percentiles are over the ended flights.
pub fn version_figures(flights: &[FlightReport]) -> Vec<VersionFigures> {
    let mut by: BTreeMap<(String, u64), (String, Vec<&FlightReport>)> = BTreeMap::new();
    for f in flights {
        let Some((v, last)) = f.counted_model() else {
            continue;
        };
        by.entry((f.route.clone(), v))
            .or_insert_with(|| (last.sha256.clone(), Vec::new()))
            .1
            .push(f);
    }
    by.into_iter()
        .map(|((route, version), (sha256, fl))| {
            let ended: Vec<&&FlightReport> = fl
                .iter()
                .filter(|f| f.outcome.as_deref().is_some_and(|o| o != "in_progress"))
                .collect();
            let mut outcomes: BTreeMap<String, usize> = BTreeMap::new();
            for f in &fl {
                *outcomes
                    .entry(f.outcome.clone().unwrap_or_else(|| "in_progress".into()))
                    .or_default() += 1;
            }
            let mut mctd: Vec<f64> = ended.iter().filter_map(|f| f.mctd_m).collect();
            mctd.sort_by(f64::total_cmp);
            let mut drones: Vec<String> = fl.iter().map(|f| f.drone_id.clone()).collect();
            drones.sort();
            drones.dedup();
            VersionFigures {
                route,
                version,
                sha256,
                flights: fl.len(),
                ended: ended.len(),
                completed: outcomes.get("completed").copied().unwrap_or(0),
                mean_mwmd_m: mean(ended.iter().map(|f| f.mwmd_m)),
                mean_mctd_m: mean(ended.iter().map(|f| f.mctd_m)),
                mctd_p50_m: percentile(&mctd, 0.5),
                mctd_p90_m: percentile(&mctd, 0.9),
                max_cross_track_m: fl
                    .iter()
                    .filter_map(|f| f.max_cross_track_m)
                    .fold(None, |m: Option<f64>, x| Some(m.map_or(x, |m| m.max(x)))),
                outcomes,
                drones,
                ended_flights: ended
                    .iter()
                    .map(|f| format!("{}/{}", f.drone_id, f.flight_id))
                    .collect(),
            }
        })
        .collect()
}

impl FleetReport {
    /// Builds the aggregates from flights and liveliness.
    pub fn build(
        flights: Vec<FlightReport>,
        alive: &BTreeMap<String, bool>,
        rejected_samples: u64,
    ) -> Self {
        let mut ids: BTreeMap<String, bool> = alive.clone();
        for f in &flights {
            ids.entry(f.drone_id.clone()).or_insert(false);
        }
        let drones = ids
            .iter()
            .map(|(id, &al)| {
                let mine = flights.iter().filter(|f| &f.drone_id == id);
                let last_model = mine.clone().filter_map(|f| f.models.last()).next_back();
                DroneReport {
                    drone_id: id.clone(),
                    alive: al,
                    totals: Aggregate::of(mine),
                    model_sha256: last_model.map(|m| m.sha256.clone()),
                    model_version: last_model.and_then(|m| m.version),
                }
            })
            .collect();
        let mut route_names: Vec<&str> = flights.iter().map(|f| f.route.as_str()).collect();
        route_names.sort_unstable();
        route_names.dedup();
        let routes = route_names
            .iter()
            .map(|r| RouteReport {
                route: r.to_string(),
                totals: Aggregate::of(flights.iter().filter(|f| f.route == *r)),
            })
            .collect();
        Self {
            format_version: REPORT_VERSION,
            generated_unix_s: std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .map(|d| d.as_secs())
                .unwrap_or(0),
            rejected_samples,
            dropped: Dropped::default(),
            fleet: Aggregate::of(flights.iter()),
            drones_alive: ids.values().filter(|a| **a).count(),
            drones,
            routes,
            versions: version_figures(&flights),
            rollouts: Vec::new(),
            throttled: BTreeMap::new(),
            truncated: false,
            history: None,
            storage: None,
            shards: None,
            flights,
        }
    }

    /// The report with the registry's rollout states.
    pub fn with_rollouts(mut self, rollouts: Vec<RolloutState>) -> Self {
        self.rollouts = rollouts;
        self
    }

    /// The report with its drop counts.
    pub fn with_dropped(mut self, dropped: Dropped) -> Self {
        self.dropped = dropped;
        self
    }

    /// The report as text tables (what `skylane fleet report` prints).
    pub fn to_text(&self) -> String {
        let f = |v: Option<f64>| v.map_or("-".to_string(), |x| format!("{x:.3}"));
        let mut s = String::new();
        let _ = writeln!(s, "flights ({}):", self.flights.len());
        let _ = writeln!(
            s,
            "  {:<12} {:<22} {:<12} {:>7} {:>7} {:>8} {:>8} {:<15} {:<15} model",
            "drone",
            "flight",
            "route",
            "samples",
            "missing",
            "MWMD m",
            "MCTD m",
            "state",
            "outcome"
        );
        for fl in &self.flights {
            let comp = fl.outcome.clone().unwrap_or_else(|| "-".to_string());
            let model = fl.models.last().map_or("-".to_string(), |m| {
                format!(
                    "v{} {}",
                    m.version.map_or("?".into(), |v| v.to_string()),
                    short(&m.sha256)
                )
            });
            let _ = writeln!(
                s,
                "  {:<12} {:<22} {:<12} {:>7} {:>7} {:>8} {:>8} {:<15} {:<15} {}",
                fl.drone_id,
                fl.flight_id,
                fl.route,
                fl.samples,
                fl.missing_count,
                f(fl.mwmd_m),
                f(fl.mctd_m),
                state_word(fl.state),
                comp,
                model
            );
        }
        let _ = writeln!(
            s,
            "drones ({}, {} alive):",
            self.drones.len(),
            self.drones_alive
        );
        for d in &self.drones {
            let _ = writeln!(s, "  {:<12} alive={:<5} flights={} completed={} samples={} missing={} MWMD={} MCTD={} model={}", d.drone_id, d.alive, d.totals.flights, d.totals.completed, d.totals.samples, d.totals.missing, f(d.totals.mean_mwmd_m), f(d.totals.mean_mctd_m), d.model_sha256.as_deref().map_or("-".into(), short));
        }
        let _ = writeln!(s, "routes ({}):", self.routes.len());
        for r in &self.routes {
            let t = &r.totals;
            let _ = writeln!(
                s,
                "  {:<12} flights={} completed={}{} MWMD={} MCTD={} (completed flights: {} / {}) missing={}",
                r.route,
                t.flights,
                t.completed,
                paren(&t.failures()),
                f(t.mean_mwmd_m),
                f(t.mean_mctd_m),
                f(t.mean_mwmd_completed_m),
                f(t.mean_mctd_completed_m),
                t.missing
            );
        }
        let t = &self.fleet;
        let _ = writeln!(
            s,
            "fleet: flights={} completed={}{} samples={} missing={} MWMD={} MCTD={} (completed flights: {} / {}) rejected={}",
            t.flights,
            t.completed,
            paren(&t.failures()),
            t.samples,
            t.missing,
            f(t.mean_mwmd_m),
            f(t.mean_mctd_m),
            f(t.mean_mwmd_completed_m),
            f(t.mean_mctd_completed_m),
            self.rejected_samples
        );
        if self.dropped.total() > 0 {
            let _ = writeln!(s, "dropped by the service: {}", self.dropped.describe());
        }
        if let Some(h) = &self.history {
            s.push_str(&h.to_text());
        }
        if let Some(c) = &self.shards {
            let _ = write!(s, "telemetry shards answered: {}", c.answered.join(", "));
            if c.not_answered.is_empty() {
                s.push('\n');
            } else {
                let _ = writeln!(
                    s,
                    "; NOT answered: {} (their ended flights are counted from the database, their flights in progress and counters are not)",
                    c.not_answered.join(", ")
                );
            }
        }
        if !self.versions.is_empty() {
            let _ = writeln!(s, "model versions ({}):", self.versions.len());
            for v in &self.versions {
                let _ = writeln!(
                    s,
                    "  {:<12} v{:<4} {} flights={} ended={} completed={}{} MWMD={} MCTD={} (p50 {} p90 {}) drones={}",
                    v.route,
                    v.version,
                    short(&v.sha256),
                    v.flights,
                    v.ended,
                    v.completed,
                    paren(&v.failures()),
                    f(v.mean_mwmd_m),
                    f(v.mean_mctd_m),
                    f(v.mctd_p50_m),
                    f(v.mctd_p90_m),
                    v.drones.join(",")
                );
            }
        }
        for r in self.rollouts_to_show() {
            s.push_str(&rollout_text(r));
        }
        s
    }

    /// The routes whose rollout has something to say (a candidate or a decision).
    fn rollouts_to_show(&self) -> impl Iterator<Item = &RolloutState> {
        self.rollouts
            .iter()
            .filter(|r| r.candidate.is_some() || !r.decisions.is_empty())
    }

    /// The report as Markdown.
    pub fn to_markdown(&self, plots: &[(String, PathBuf)]) -> String {
        let f = |v: Option<f64>| v.map_or("–".to_string(), |x| format!("{x:.3}"));
        let mut s = String::from("# Fleet accuracy report\n\n");
        let t = &self.fleet;
        let _ = writeln!(s, "Fleet: {} flights, {} completed{}, mean over all flights MWMD {} m and MCTD {} m (completed flights: {} m / {} m), {} samples, {} missing sequence numbers, {} samples rejected. MCTD is the paper's (the segment between the two waypoints closest to each position).\n", t.flights, t.completed, paren(&t.failures()), f(t.mean_mwmd_m), f(t.mean_mctd_m), f(t.mean_mwmd_completed_m), f(t.mean_mctd_completed_m), t.samples, t.missing, self.rejected_samples);
        s.push_str("## Routes\n\n| route | flights | completed | other outcomes | MWMD all (m) | MCTD all (m) | MWMD completed (m) | MCTD completed (m) | missing |\n|---|---:|---:|---|---:|---:|---:|---:|---:|\n");
        for r in &self.routes {
            let t = &r.totals;
            let _ = writeln!(
                s,
                "| {} | {} | {} | {} | {} | {} | {} | {} | {} |",
                r.route,
                t.flights,
                t.completed,
                if t.failures().is_empty() {
                    "–".into()
                } else {
                    t.failures()
                },
                f(t.mean_mwmd_m),
                f(t.mean_mctd_m),
                f(t.mean_mwmd_completed_m),
                f(t.mean_mctd_completed_m),
                t.missing
            );
        }
        s.push_str("\n## Drones\n\n| drone | alive | flights | completed | MWMD (m) | MCTD (m) | missing | model |\n|---|---|---:|---:|---:|---:|---:|---|\n");
        for d in &self.drones {
            let _ = writeln!(
                s,
                "| {} | {} | {} | {} | {} | {} | {} | {} |",
                d.drone_id,
                d.alive,
                d.totals.flights,
                d.totals.completed,
                f(d.totals.mean_mwmd_m),
                f(d.totals.mean_mctd_m),
                d.totals.missing,
                d.model_sha256.as_deref().map_or("–".into(), short)
            );
        }
        s.push_str("\n## Flights\n\n| drone | flight | route | samples | missing | MWMD (m) | MCTD (m) | state | outcome | models (version sha256 from seq) |\n|---|---|---|---:|---:|---:|---:|---|---|---|\n");
        for fl in &self.flights {
            let models: Vec<String> = fl
                .models
                .iter()
                .map(|m| {
                    format!(
                        "v{} {} @{}",
                        m.version.map_or("?".into(), |v| v.to_string()),
                        short(&m.sha256),
                        m.first_seq
                    )
                })
                .collect();
            let gaps = if fl.missing.is_empty() {
                String::new()
            } else {
                format!(
                    " ({})",
                    fl.missing
                        .iter()
                        .map(|r| format!("{}..{}", r.start, r.end))
                        .collect::<Vec<_>>()
                        .join(", ")
                )
            };
            let _ = writeln!(
                s,
                "| {} | {} | {} | {} | {}{} | {} | {} | {} | {} | {} |",
                fl.drone_id,
                fl.flight_id,
                fl.route,
                fl.samples,
                fl.missing_count,
                gaps,
                f(fl.mwmd_m),
                f(fl.mctd_m),
                state_word(fl.state),
                fl.completion
                    .as_ref()
                    .map_or("–".to_string(), |c| c.describe()),
                models.join(", ")
            );
        }
        if !self.versions.is_empty() {
            s.push_str("\n## Model versions\n\nFlights that flew only that version (a flight that swapped models mid-flight counts for none); means and percentiles over ended flights.\n\n| route | version | sha256 | flights | ended | completed | other outcomes | MWMD (m) | MCTD (m) | MCTD p50 (m) | MCTD p90 (m) | drones |\n|---|---:|---|---:|---:|---:|---|---:|---:|---:|---:|---|\n");
            for v in &self.versions {
                let fl = v.failures();
                let _ = writeln!(
                    s,
                    "| {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} |",
                    v.route,
                    v.version,
                    short(&v.sha256),
                    v.flights,
                    v.ended,
                    v.completed,
                    if fl.is_empty() { "–".into() } else { fl },
                    f(v.mean_mwmd_m),
                    f(v.mean_mctd_m),
                    f(v.mctd_p50_m),
                    f(v.mctd_p90_m),
                    v.drones.join(", ")
                );
            }
        }
        if self.rollouts_to_show().next().is_some() {
            s.push_str("\n## Rollouts\n\n");
            for r in self.rollouts_to_show() {
                for line in rollout_text(r).lines() {
                    let _ = writeln!(s, "- {}", line.trim());
                }
            }
        }
        if !plots.is_empty() {
            s.push_str("\n## Plots\n\n");
            for (route, p) in plots {
                let name = p
                    .file_name()
                    .map(|n| n.to_string_lossy().into_owned())
                    .unwrap_or_default();
                let _ = writeln!(s, "![{route}]({name})");
            }
        }
        s
    }
}

/// A route's rollout in lines of text: the stable version, the candidate, each decision.
pub fn rollout_text(r: &RolloutState) -> String {
    let mut s = String::new();
    let _ = writeln!(
        s,
        "rollout of {}: stable v{}",
        r.route,
        r.stable_version.map_or("-".into(), |v| v.to_string())
    );
    if let Some(c) = &r.candidate {
        let _ = writeln!(
            s,
            "  candidate v{} {} on {} (compared with v{}){}",
            c.version,
            short(&c.sha256),
            c.drones.join(", "),
            c.stable_version,
            if c.waiting_for.is_empty() {
                String::new()
            } else {
                format!(": waiting, {}", c.waiting_for)
            }
        );
    }
    for d in &r.decisions {
        let _ = writeln!(s, "  {}", decision_line(d));
    }
    s
}

/// One decision in a line: `v2 rolled back by the gate (reason) → v3`.
pub fn decision_line(d: &skylane_core::rollout::DecisionState) -> String {
    format!(
        "v{} {} {} by the {}: {}{}",
        d.candidate_version,
        short(&d.candidate_sha256),
        d.decision,
        d.by,
        d.reason,
        d.applied_version
            .map_or(String::new(), |v| format!(" → v{v} for every drone"))
    )
}

fn short(sha: &str) -> String {
    sha.chars().take(12).collect()
}

fn paren(s: &str) -> String {
    if s.is_empty() {
        String::new()
    } else {
        format!(" ({s})")
    }
}

/// The state's name as on the wire (`flying`, `failsafe`, `landing`, `landed_failsafe`,
/// `crashed`, `done`).
pub fn state_word(s: FlightState) -> &'static str {
    match s {
        FlightState::Flying => "flying",
        FlightState::Failsafe => "failsafe",
        FlightState::Landing => "landing",
        FlightState::LandedFailsafe => "landed_failsafe",
        FlightState::Crashed => "crashed",
        FlightState::Done => "done",
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::flight::FlightTracker;
    use nalgebra::Point2;
    use skylane_core::wire::{TelemetrySample, TELEMETRY_VERSION};
    use skylane_core::Route;
    use skylane_core::{Pose, WorldKind, WorldSpec};

    #[test]
    fn aggregates_and_files() {
        let tmp = tempfile::tempdir().expect("tmp");
        let route = Route::new(
            "sq",
            WorldSpec {
                kind: WorldKind::Blocks,
                seed: 1,
            },
            vec![Point2::new(0.0, 0.0), Point2::new(0.0, 10.0)],
        )
        .expect("route");
        std::fs::write(tmp.path().join("sq.toml"), route.to_toml()).expect("route file");
        let mut flights = Vec::new();
        for (d, off) in [("a", 1.0), ("b", 3.0)] {
            let mut t = FlightTracker::new(d, "f", "sq", Some(&route));
            for seq in 0..=10u64 {
                t.push(&TelemetrySample {
                    format_version: TELEMETRY_VERSION,
                    drone_id: d.into(),
                    flight_id: "f".into(),
                    route: "sq".into(),
                    seq,
                    time_s: seq as f64,
                    pose: Pose::new(off, seq as f64, 5.0, 0.0),
                    last_command_rad: None,
                    model_sha256: Some("ab".repeat(32)),
                    model_version: Some(2),
                    model_status: Default::default(),
                    state: FlightState::Flying,
                    outcome: None,
                });
            }
            flights.push(t.report(true));
        }
        let r = FleetReport::build(flights, &BTreeMap::new(), 0);
        // MCTD is the lateral offset; the route mean is their mean.
        assert!((r.routes[0].totals.mean_mctd_m.expect("m") - 2.0).abs() < 1e-12);
        assert_eq!(r.fleet.samples, 22);
        assert_eq!(r.drones[0].model_version, Some(2));
        let w = write_report(&r, &tmp.path().join("out"), tmp.path()).expect("write");
        assert!(std::fs::metadata(&w.plots[0].1).expect("png").len() > 1000);
        let md = std::fs::read_to_string(&w.markdown).expect("md");
        assert!(md.contains("| sq | 2 |") && md.contains("sq.png"));
        let back: FleetReport =
            serde_json::from_slice(&std::fs::read(&w.json).expect("json")).expect("parse");
        assert_eq!(back, r);
        assert!(r.to_text().contains("fleet: flights=2"));
    }

    fn flight(
        drone: &str,
        id: &str,
        models: &[(u64, u64)],
        outcome: &str,
        mctd: f64,
    ) -> FlightReport {
        FlightReport {
            drone_id: drone.into(),
            flight_id: id.into(),
            route: "r".into(),
            route_known: true,
            samples: 100,
            next_seq: 100,
            last_seq: Some(99),
            missing: Vec::new(),
            missing_count: 0,
            duplicates: 0,
            late: 0,
            state: FlightState::Done,
            last_time_s: 25.0,
            mwmd_m: Some(mctd),
            mctd_m: Some(mctd),
            xtd_m: Some(mctd),
            max_cross_track_m: Some(mctd * 2.0),
            waypoints_passed: Some(3),
            outcome: Some(outcome.into()),
            completion: None,
            drone_outcome: None,
            model_status: Default::default(),
            models: models
                .iter()
                .map(|(v, seq)| ModelSeen {
                    sha256: format!("{v:064}"),
                    version: Some(*v),
                    first_seq: *seq,
                    first_time_s: *seq as f64 * 0.25,
                })
                .collect(),
            alive: true,
            path: Vec::new(),
            ended_unix_ms: (outcome != "in_progress").then_some(1_000_000),
            started_unix_ms: Some(900_000),
            log: None,
        }
    }

    #[test]
    fn the_gate_gets_the_ended_flights_of_its_route_models_and_drones() {
        let fl = [
            flight("d1", "a", &[(1, 0)], "completed", 0.4),
            flight("d2", "a", &[(2, 0)], "drifted", 3.0),
            // Still flying: not the gate's.
            flight("d3", "a", &[(2, 0)], "in_progress", 0.1),
            // Rolled back mid-flight: counts for no version.
            flight("d3", "b", &[(2, 0), (3, 50)], "completed", 1.0),
        ];
        let q = GateQuery {
            format_version: GATE_QUERY_VERSION,
            route: "r".into(),
            sha256s: vec![format!("{:064}", 2)],
            drones: Vec::new(),
            since_unix_s: 0,
        };
        let got: Vec<GateFlight> = fl
            .iter()
            .filter_map(FlightReport::gate_flight)
            .filter(|g| gate_matches(&q, g))
            .collect();
        assert_eq!(got.len(), 1);
        assert_eq!((got[0].drone_id.as_str(), got[0].version), ("d2", 2));
        assert_eq!(got[0].outcome, "drifted");
        assert_eq!(got[0].ended_unix_s, 1000);
        // Another drone asked for, a later start, another route: nothing.
        for q2 in [
            GateQuery {
                drones: vec!["d1".into()],
                ..q.clone()
            },
            GateQuery {
                since_unix_s: 1001,
                ..q.clone()
            },
            GateQuery {
                route: "x".into(),
                ..q.clone()
            },
        ] {
            assert!(fl
                .iter()
                .filter_map(FlightReport::gate_flight)
                .all(|g| !gate_matches(&q2, &g)));
        }
        let r = gate_reply(got);
        assert!(!r.truncated && r.format_version == GATE_QUERY_VERSION);
    }

    #[test]
    fn a_flight_counts_for_the_model_that_flew_it_from_the_start() {
        let fl = vec![
            flight("d1", "a", &[(1, 0)], "completed", 0.4),
            flight("d2", "a", &[(1, 0)], "completed", 0.6),
            // Booted its cached model, took the candidate at sample 3: the candidate's.
            flight("d3", "a", &[(1, 0), (2, 3)], "drifted", 3.0),
            // Rolled back mid-flight: neither's.
            flight("d3", "b", &[(2, 0), (3, 50)], "completed", 1.0),
            flight("d4", "a", &[(2, 0)], "in_progress", 0.1),
            // No model at all: none.
            flight("d4", "b", &[], "completed", 0.1),
        ];
        let v = version_figures(&fl);
        assert_eq!(v.len(), 2);
        let (v1, v2) = (&v[0], &v[1]);
        assert_eq!(
            (v1.version, v1.flights, v1.ended, v1.completed),
            (1, 2, 2, 2)
        );
        assert!((v1.mean_mctd_m.unwrap_or(0.0) - 0.5).abs() < 1e-12);
        assert!((v1.mctd_p50_m.unwrap_or(0.0) - 0.5).abs() < 1e-12);
        assert!((v1.mctd_p90_m.unwrap_or(0.0) - 0.58).abs() < 1e-12);
        assert_eq!(v1.drones, vec!["d1".to_string(), "d2".to_string()]);
        // v2: one drifted flight ended, one in progress (not in the means).
        assert_eq!(
            (v2.version, v2.flights, v2.ended, v2.completed, v2.failed()),
            (2, 2, 1, 0, 1)
        );
        assert_eq!(v2.outcomes.get("drifted"), Some(&1));
        assert_eq!(v2.mean_mctd_m, Some(3.0));
        assert_eq!(v2.ended_flights, vec!["d3/a".to_string()]);
        assert_eq!(v2.max_cross_track_m, Some(6.0));
    }

    #[test]
    fn the_text_report_says_where_the_history_is_and_whether_it_is_away() {
        let mut r = FleetReport::build(Vec::new(), &BTreeMap::new(), 0);
        r.history = Some(HistoryStatus {
            db: "/state/flights.sqlite".into(),
            up: true,
            written: 12,
            waiting: 0,
            in_memory: 3,
            ..Default::default()
        });
        let t = r.to_text();
        assert!(
            t.contains("flight history: /state/flights.sqlite up; 12 written"),
            "{t}"
        );
        assert!(!t.contains("last error"), "{t}");
        r.history = Some(HistoryStatus {
            up: false,
            waiting: 7,
            failed_writes: 2,
            last_error: Some("database or disk is full".into()),
            ..r.history.clone().expect("status")
        });
        let t = r.to_text();
        assert!(
            t.contains("AWAY") && t.contains("7 ended waiting in memory"),
            "{t}"
        );
        assert!(t.contains("last error: database or disk is full"), "{t}");
    }
}
