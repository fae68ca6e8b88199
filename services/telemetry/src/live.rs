//! The live view of the fleet: what the operator's dashboard ([`crate::http`]) and the
//! Foxglove feed ([`crate::foxfeed`]) show, built from the same state as the fleet report.
//!
//! ```text
//!   Aggregator (flight trackers, liveliness) ──read()──▶ Reading (every flight, no paths,
//!        │                                              + path points since the last tick)
//!        │ every TICK, one short lock                         │
//!        ▼                                                    ▼
//!   FleetReport (unchanged)                    LiveModel::apply ──▶ Delta (what changed)
//!                                               │ trails, alerts, totals    │
//!                                               ▼                           ├─▶ pages (SSE)
//!                                          Snapshot (a page's first view)   └─▶ Foxglove
//! ```
//!
//! [`read`] is the only place that looks inside the [`Aggregator`] for the live view: each
//! flight's figures come from [`FlightTracker::report_without_path`] (the report's own
//! numbers, without cloning the flown path), and the per-route and fleet totals from
//! [`Aggregate::of`] over them, so the dashboard and `skylane fleet report` never disagree.
//! The cost of a tick grows with the number of flights, not with their length.

use crate::defaults;
use crate::flight::FlightTracker;
use crate::report::{state_word, Aggregate, FlightReport, RouteReport};
use crate::service::Aggregator;
use serde::Serialize;
use skylane_core::metrics::nearest_leg_distance;
use skylane_core::wire::ModelRefusal;
use skylane_core::{Route, WorldKind};
use std::collections::{BTreeMap, HashMap};

/// A flight's key: (drone, flight).
pub type FlightKey = (String, String);

/// The state names a page colours by: the wire's six and `lost` (a flight in progress whose
/// drone's liveliness token is gone).
pub const STATES: [&str; 7] = [
    "flying",
    "failsafe",
    "landing",
    "landed_failsafe",
    "crashed",
    "done",
    "lost",
];

fn state_code(word: &str) -> u8 {
    STATES.iter().position(|s| *s == word).unwrap_or(0) as u8
}

/// One flight as the live view shows it.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct LiveFlight {
    /// Drone.
    pub drone_id: String,
    /// Flight.
    pub flight_id: String,
    /// Route flown.
    pub route: String,
    /// One of [`STATES`]: the state last reported, or `lost`.
    pub state: &'static str,
    /// The state the drone last reported (one of the wire's six), even when it is lost.
    pub reported_state: &'static str,
    /// The flight is over (crashed, landed, done).
    pub ended: bool,
    /// The drone's liveliness token is present.
    pub alive: bool,
    /// Highest sequence number received.
    pub seq: Option<u64>,
    /// Samples received.
    pub samples: u64,
    /// Sequence numbers missing.
    pub missing: u64,
    /// Flight time of the latest sample, seconds.
    pub time_s: f64,
    /// The latest pose: x, y, z (metres), yaw (radians from +y, clockwise).
    pub pose: Option<[f64; 4]>,
    /// Distance from the latest position to the nearest leg, metres.
    pub cross_track_m: Option<f64>,
    /// MWMD so far, metres.
    pub mwmd_m: Option<f64>,
    /// MCTD (the paper's) so far, metres.
    pub mctd_m: Option<f64>,
    /// Mean distance to the nearest leg so far, metres.
    pub xtd_m: Option<f64>,
    /// Largest distance to the nearest leg so far, metres.
    pub max_cross_track_m: Option<f64>,
    /// Waypoints passed in order.
    pub waypoints_passed: Option<usize>,
    /// The route's waypoints.
    pub waypoints: Option<usize>,
    /// The outcome's name (`in_progress` while flying).
    pub outcome: Option<String>,
    /// The outcome in words.
    pub outcome_text: Option<String>,
    /// Registry version of the model flying.
    pub model_version: Option<u64>,
    /// Its sha256.
    pub model_sha256: Option<String>,
    /// Its signed manifest has expired.
    pub model_stale: bool,
    /// The last model the drone refused since this one was installed.
    pub model_refused: Option<ModelRefusal>,
    /// When the latest sample arrived, milliseconds since the Unix epoch.
    pub last_sample_ms: Option<u64>,
}

impl LiveFlight {
    /// The live view of a flight from its report (without path), the tracker and the route.
    pub fn new(
        r: &FlightReport,
        t: &FlightTracker,
        route: Option<&Route>,
        last_sample_ms: Option<u64>,
    ) -> Self {
        let ended = r.state.is_final();
        let lost = !ended && !r.alive;
        let last_xy = t.last_pose().map(|p| p.xy()).or_else(|| {
            t.path_from(t.path_len().saturating_sub(1))
                .first()
                .map(|p| nalgebra::Point2::new(p[0], p[1]))
        });
        let model = r.models.last();
        Self {
            drone_id: r.drone_id.clone(),
            flight_id: r.flight_id.clone(),
            route: r.route.clone(),
            state: if lost { "lost" } else { state_word(r.state) },
            reported_state: state_word(r.state),
            ended,
            alive: r.alive,
            seq: r.last_seq,
            samples: r.samples,
            missing: r.missing_count,
            time_s: r.last_time_s,
            pose: t.last_pose().map(|p| [p.x, p.y, p.z, p.yaw]).or_else(|| {
                last_xy.map(|p| [p.x, p.y, skylane_core::params::ALTITUDE_M, f64::NAN])
            }),
            cross_track_m: route
                .zip(last_xy)
                .map(|(rt, p)| nearest_leg_distance(&rt.waypoints, &p))
                .filter(|v| v.is_finite()),
            mwmd_m: r.mwmd_m,
            mctd_m: r.mctd_m,
            xtd_m: r.xtd_m,
            max_cross_track_m: r.max_cross_track_m,
            waypoints_passed: r.waypoints_passed,
            waypoints: route.map(|rt| rt.waypoints.len()),
            outcome: r.outcome.clone(),
            outcome_text: r
                .completion
                .as_ref()
                .or(r.drone_outcome.as_ref())
                .filter(|c| c.is_final())
                .map(|c| c.describe()),
            model_version: model.and_then(|m| m.version),
            model_sha256: model.map(|m| m.sha256.clone()),
            model_stale: r.model_status.stale,
            model_refused: r.model_status.refused,
            last_sample_ms,
        }
        .finite()
    }

    /// NaN/inf never reach a page (JSON has no NaN): an unknown yaw is `None` pose-wise.
    fn finite(mut self) -> Self {
        if let Some(p) = self.pose {
            if !(p[0].is_finite() && p[1].is_finite()) {
                self.pose = None;
            } else if !p[3].is_finite() || !p[2].is_finite() {
                // Position known, heading not (a restored flight): drawn without an arrow.
                self.pose = Some([p[0], p[1], 0.0, 0.0]);
            }
        }
        if !self.time_s.is_finite() {
            self.time_s = 0.0;
        }
        self
    }

    /// Its key.
    pub fn key(&self) -> FlightKey {
        (self.drone_id.clone(), self.flight_id.clone())
    }
}

/// A route as a map draws it.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RouteShape {
    /// Name.
    pub name: String,
    /// World kind (`blocks`, `landscape`).
    pub world: String,
    /// World seed.
    pub seed: u64,
    /// Waypoints, x east and y north, metres.
    pub waypoints: Vec<[f64; 2]>,
    /// The world's outline: [[min x, min y], [max x, max y]].
    pub world_bounds: [[f64; 2]; 2],
    /// Route length, metres.
    pub length_m: f64,
    /// Whether the route file was found (else only its flights are drawn).
    pub known: bool,
}

impl RouteShape {
    fn of(name: &str, route: Option<&Route>) -> Self {
        match route {
            Some(r) => {
                let (lo, hi) = r.world_bounds();
                Self {
                    name: name.to_string(),
                    world: match r.world.kind {
                        WorldKind::Blocks => "blocks",
                        WorldKind::Landscape => "landscape",
                    }
                    .to_string(),
                    seed: r.world.seed,
                    waypoints: r.waypoints.iter().map(|w| [w.x, w.y]).collect(),
                    world_bounds: [[lo.x, lo.y], [hi.x, hi.y]],
                    length_m: r.length_m(),
                    known: true,
                }
            }
            None => Self {
                name: name.to_string(),
                world: String::new(),
                seed: 0,
                waypoints: Vec::new(),
                world_bounds: [[0.0; 2]; 2],
                length_m: 0.0,
                known: false,
            },
        }
    }
}

/// The report's figures per route and for the fleet.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Totals {
    /// Per route.
    pub routes: Vec<RouteReport>,
    /// The fleet.
    pub fleet: Aggregate,
    /// Drones seen.
    pub drones: usize,
    /// Drones whose liveliness token is present.
    pub drones_alive: usize,
    /// Samples refused.
    pub rejected_samples: u64,
}

/// What one tick read from the service's state.
#[derive(Debug, Clone)]
pub struct Reading {
    /// The aggregator's change counter.
    pub changes: u64,
    /// Every flight.
    pub flights: Vec<LiveFlight>,
    /// Path points `[x, y, time_s]` received since the previous reading, per flight (same
    /// order as `flights`; empty where none).
    pub new_points: Vec<Vec<[f64; 3]>>,
    /// Every route flown.
    pub routes: Vec<RouteShape>,
    /// The report's totals.
    pub totals: Totals,
}

/// Reads everything the live view needs from the aggregator; `cursor` remembers how much
/// of each flight's path was read before.
pub fn read(agg: &Aggregator, cursor: &mut HashMap<FlightKey, usize>) -> Reading {
    let mut flights = Vec::new();
    let mut reports = Vec::new();
    let mut new_points = Vec::new();
    let mut route_names: Vec<&str> = Vec::new();
    for (key, t) in agg.flights() {
        let route = agg.known_route(t.route());
        let r = t.report_without_path(agg.is_alive(&key.0));
        flights.push(LiveFlight::new(&r, t, route, agg.last_arrival_ms(key)));
        let from = cursor.get(key).copied().unwrap_or(0);
        new_points.push(t.path_from(from).to_vec());
        cursor.insert(key.clone(), t.path_len());
        route_names.push(t.route());
        reports.push(r);
    }
    route_names.sort_unstable();
    route_names.dedup();
    let routes = route_names
        .iter()
        .map(|n| RouteShape::of(n, agg.known_route(n)))
        .collect();
    let totals = Totals {
        routes: route_names
            .iter()
            .map(|n| RouteReport {
                route: n.to_string(),
                totals: Aggregate::of(reports.iter().filter(|f| f.route == *n)),
            })
            .collect(),
        fleet: Aggregate::of(reports.iter()),
        drones: agg.liveliness().len().max(
            reports
                .iter()
                .map(|r| r.drone_id.as_str())
                .collect::<std::collections::BTreeSet<_>>()
                .len(),
        ),
        drones_alive: agg.liveliness().values().filter(|a| **a).count(),
        rejected_samples: agg.rejected(),
    };
    Reading {
        changes: agg.changes(),
        flights,
        new_points,
        routes,
        totals,
    }
}

/// What raises an alert.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum AlertKind {
    /// The drone crashed.
    Crashed,
    /// The drone is in failsafe (no usable command), landing, or landed after one.
    Failsafe,
    /// No telemetry for longer than the gap threshold (or the drone's liveliness is gone).
    TelemetryGap,
    /// Farther from the route than the cross-track threshold.
    CrossTrack,
    /// The drone refused a model the registry offered.
    ModelRefused,
    /// The model flying has an expired signed manifest.
    ModelStale,
}

impl AlertKind {
    /// `critical` or `warning`.
    pub fn severity(self) -> &'static str {
        match self {
            AlertKind::Crashed | AlertKind::Failsafe | AlertKind::TelemetryGap => "critical",
            _ => "warning",
        }
    }
}

/// Alert thresholds.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct AlertSettings {
    /// Cross-track alert above this, metres.
    pub cross_track_m: f64,
    /// Telemetry-gap alert after this, seconds.
    pub gap_s: f64,
}

impl Default for AlertSettings {
    fn default() -> Self {
        Self {
            cross_track_m: defaults::ALERT_CROSS_TRACK_M,
            gap_s: defaults::ALERT_GAP_S,
        }
    }
}

/// One alert, raised when its condition started and cleared when it ended.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Alert {
    /// Unique within the service's run.
    pub id: u64,
    /// What.
    pub kind: AlertKind,
    /// `critical` or `warning`.
    pub severity: &'static str,
    /// Drone.
    pub drone_id: String,
    /// Flight.
    pub flight_id: String,
    /// Route.
    pub route: String,
    /// In words, as of when it was raised.
    pub message: String,
    /// Raised, milliseconds since the Unix epoch.
    pub raised_ms: u64,
    /// Cleared, if it is over.
    pub cleared_ms: Option<u64>,
}

/// The conditions of a flight now, each with its message.
pub fn conditions(f: &LiveFlight, s: &AlertSettings, now_ms: u64) -> Vec<(AlertKind, String)> {
    let mut out = Vec::new();
    match f.reported_state {
        "crashed" => out.push((
            AlertKind::Crashed,
            f.outcome_text.clone().unwrap_or_else(|| "crashed".into()),
        )),
        "failsafe" => out.push((
            AlertKind::Failsafe,
            "failsafe: no usable command, holding heading and hovering".into(),
        )),
        "landing" => out.push((
            AlertKind::Failsafe,
            "failsafe outlasted its limit: landing".into(),
        )),
        "landed_failsafe" => out.push((AlertKind::Failsafe, "landed after a failsafe".into())),
        _ => {}
    }
    if !f.ended {
        let age_s = f
            .last_sample_ms
            .map(|t| now_ms.saturating_sub(t) as f64 / 1000.0);
        let gap = age_s.is_none_or(|a| a > s.gap_s);
        if gap || !f.alive {
            let mut m = match age_s {
                Some(a) if gap => format!("no telemetry for {a:.1} s (over {:.1} s)", s.gap_s),
                Some(_) => "telemetry still arriving".to_string(),
                None => "no telemetry since the service started".to_string(),
            };
            if !f.alive {
                m.push_str("; the drone's liveliness token is gone (lost)");
            }
            out.push((AlertKind::TelemetryGap, m));
        }
        if let Some(x) = f.cross_track_m.filter(|x| *x > s.cross_track_m) {
            out.push((
                AlertKind::CrossTrack,
                format!("{x:.1} m from the route (over {:.1} m)", s.cross_track_m),
            ));
        }
    }
    if let Some(r) = f.model_refused {
        out.push((
            AlertKind::ModelRefused,
            format!(
                "refused model{}: {}",
                r.version.map_or(String::new(), |v| format!(" v{v}")),
                serde_json::to_value(r.kind)
                    .ok()
                    .and_then(|v| v.as_str().map(str::to_string))
                    .unwrap_or_else(|| "refused".into())
            ),
        ));
    }
    if f.model_stale {
        out.push((
            AlertKind::ModelStale,
            format!(
                "model{} is stale: its signed manifest has expired",
                f.model_version.map_or(String::new(), |v| format!(" v{v}"))
            ),
        ));
    }
    out
}

/// Every alert raised so far: the active ones and the latest cleared ones.
#[derive(Debug, Default)]
pub struct AlertBook {
    next_id: u64,
    active: BTreeMap<(String, String, AlertKind), Alert>,
    cleared: std::collections::VecDeque<Alert>,
}

impl AlertBook {
    /// Raises and clears alerts for the flights as they are now; returns the alerts that
    /// were raised or cleared.
    pub fn update(&mut self, flights: &[LiveFlight], s: &AlertSettings, now_ms: u64) -> Vec<Alert> {
        let mut changed = Vec::new();
        let mut now_on = std::collections::BTreeSet::new();
        for f in flights {
            for (kind, message) in conditions(f, s, now_ms) {
                let k = (f.drone_id.clone(), f.flight_id.clone(), kind);
                now_on.insert(k.clone());
                if !self.active.contains_key(&k) {
                    self.next_id += 1;
                    let a = Alert {
                        id: self.next_id,
                        kind,
                        severity: kind.severity(),
                        drone_id: f.drone_id.clone(),
                        flight_id: f.flight_id.clone(),
                        route: f.route.clone(),
                        message,
                        raised_ms: now_ms,
                        cleared_ms: None,
                    };
                    changed.push(a.clone());
                    self.active.insert(k, a);
                }
            }
        }
        let over: Vec<_> = self
            .active
            .keys()
            .filter(|k| !now_on.contains(*k))
            .cloned()
            .collect();
        for k in over {
            if let Some(mut a) = self.active.remove(&k) {
                a.cleared_ms = Some(now_ms);
                changed.push(a.clone());
                self.cleared.push_front(a);
                self.cleared.truncate(defaults::ALERT_HISTORY);
            }
        }
        changed
    }

    /// Active alerts first (newest first), then the cleared ones (newest first).
    pub fn all(&self) -> Vec<Alert> {
        let mut v: Vec<Alert> = self.active.values().cloned().collect();
        v.sort_by_key(|a| std::cmp::Reverse(a.id));
        v.extend(self.cleared.iter().cloned());
        v
    }

    /// Alerts active now.
    pub fn active(&self) -> impl Iterator<Item = &Alert> {
        self.active.values()
    }
}

/// A trail point: x, y (metres, centimetre precision), flight time (s), state code (index
/// into [`STATES`]).
pub type TrailPoint = (f32, f32, f32, u8);

fn round2(v: f64) -> f32 {
    ((v * 100.0).round() / 100.0) as f32
}

/// One flight's trail, thinned for drawing.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Trail {
    points: Vec<TrailPoint>,
}

impl Trail {
    /// Appends path points flown in `state`; returns the points kept.
    pub fn extend(&mut self, pts: &[[f64; 3]], state: u8) -> Vec<TrailPoint> {
        let mut kept = Vec::new();
        for p in pts {
            if !(p[0].is_finite() && p[1].is_finite() && p[2].is_finite()) {
                continue;
            }
            let q = (round2(p[0]), round2(p[1]), round2(p[2]), state);
            let far = self.points.last().is_none_or(|l| {
                let (dx, dy) = (f64::from(l.0 - q.0), f64::from(l.1 - q.1));
                // (A tenth of a millimetre of slack: the points are f32, rounded to cm.)
                (dx * dx + dy * dy).sqrt() >= defaults::TRAIL_MIN_STEP_M - 1e-4 || l.3 != state
            });
            if far {
                self.points.push(q);
                kept.push(q);
            }
        }
        while self.points.len() > defaults::TRAIL_MAX_POINTS {
            // Keep the last point: it is where the drone is.
            let last = self.points.last().copied();
            let mut i = 0;
            self.points.retain(|_| {
                i += 1;
                i % 2 == 1
            });
            if let (Some(l), Some(end)) = (last, self.points.last()) {
                if *end != l {
                    self.points.push(l);
                }
            }
        }
        kept
    }

    /// At most `n` points, evenly thinned (first and last kept).
    pub fn thinned(&self, n: usize) -> Vec<TrailPoint> {
        let len = self.points.len();
        if len <= n || n < 2 {
            return self.points.clone();
        }
        let step = (len - 1) as f64 / (n - 1) as f64;
        (0..n)
            .filter_map(|i| self.points.get((i as f64 * step).round() as usize).copied())
            .collect()
    }

    /// Points kept.
    pub fn len(&self) -> usize {
        self.points.len()
    }

    /// No point kept.
    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }
}

/// Trail points of one flight in a message.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TrailPart {
    /// Drone.
    pub drone_id: String,
    /// Flight.
    pub flight_id: String,
    /// Points, oldest first.
    pub points: Vec<TrailPoint>,
}

/// What a page gets first: everything.
#[derive(Debug, Clone, Serialize)]
pub struct Snapshot {
    /// Always `snapshot`.
    #[serde(rename = "type")]
    pub kind: &'static str,
    /// The tick it reflects.
    pub tick: u64,
    /// The service's clock, milliseconds since the Unix epoch.
    pub now_ms: u64,
    /// Alert thresholds and the tick.
    pub settings: Settings,
    /// Every route flown.
    pub routes: Vec<RouteShape>,
    /// Every flight.
    pub flights: Vec<LiveFlight>,
    /// Every flight's trail (thinned to the snapshot's budget).
    pub trails: Vec<TrailPart>,
    /// Active alerts, then the latest cleared ones.
    pub alerts: Vec<Alert>,
    /// The report's figures.
    pub totals: Option<Totals>,
    /// Thumbnail version per drone.
    pub thumbnails: BTreeMap<String, u64>,
}

/// What changed in one tick.
#[derive(Debug, Clone, Serialize)]
pub struct Delta {
    /// Always `delta`.
    #[serde(rename = "type")]
    pub kind: &'static str,
    /// The tick.
    pub tick: u64,
    /// The service's clock, milliseconds since the Unix epoch.
    pub now_ms: u64,
    /// Arrival time of the newest sample in this delta (for the page's latency figure).
    pub newest_sample_ms: Option<u64>,
    /// Routes seen for the first time.
    pub routes: Vec<RouteShape>,
    /// Flights that changed (or appeared).
    pub flights: Vec<LiveFlight>,
    /// Trail points added.
    pub trails: Vec<TrailPart>,
    /// Alerts raised or cleared.
    pub alerts: Vec<Alert>,
    /// The report's figures, when they changed.
    pub totals: Option<Totals>,
    /// New thumbnail versions.
    pub thumbnails: BTreeMap<String, u64>,
}

/// Settings a page needs.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Settings {
    /// Alert thresholds.
    pub alerts: AlertSettings,
    /// The tick, milliseconds.
    pub tick_ms: u64,
}

/// The live view's own state: the flights as last seen, trails, alerts, totals.
#[derive(Debug)]
pub struct LiveModel {
    settings: Settings,
    tick: u64,
    now_ms: u64,
    flights: BTreeMap<FlightKey, LiveFlight>,
    trails: HashMap<FlightKey, Trail>,
    routes: BTreeMap<String, RouteShape>,
    totals: Option<Totals>,
    alerts: AlertBook,
    thumbnails: BTreeMap<String, u64>,
}

impl LiveModel {
    /// An empty model.
    pub fn new(alerts: AlertSettings) -> Self {
        Self {
            settings: Settings {
                alerts,
                tick_ms: defaults::TICK.as_millis() as u64,
            },
            tick: 0,
            now_ms: 0,
            flights: BTreeMap::new(),
            trails: HashMap::new(),
            routes: BTreeMap::new(),
            totals: None,
            alerts: AlertBook::default(),
            thumbnails: BTreeMap::new(),
        }
    }

    /// Takes one reading (and the thumbnails' versions) at `now_ms`; returns what changed.
    pub fn apply(&mut self, r: Reading, thumbnails: &[(String, u64)], now_ms: u64) -> Delta {
        self.tick += 1;
        self.now_ms = now_ms;
        let mut d = Delta {
            kind: "delta",
            tick: self.tick,
            now_ms,
            newest_sample_ms: None,
            routes: Vec::new(),
            flights: Vec::new(),
            trails: Vec::new(),
            alerts: Vec::new(),
            totals: None,
            thumbnails: BTreeMap::new(),
        };
        for shape in r.routes {
            if self.routes.get(&shape.name) != Some(&shape) {
                d.routes.push(shape.clone());
                self.routes.insert(shape.name.clone(), shape);
            }
        }
        for (f, pts) in r.flights.iter().zip(&r.new_points) {
            let key = f.key();
            if !pts.is_empty() {
                let kept = self
                    .trails
                    .entry(key.clone())
                    .or_default()
                    .extend(pts, state_code(f.state));
                if !kept.is_empty() {
                    d.trails.push(TrailPart {
                        drone_id: f.drone_id.clone(),
                        flight_id: f.flight_id.clone(),
                        points: kept,
                    });
                }
            }
            if self.flights.get(&key) != Some(f) {
                if self
                    .flights
                    .get(&key)
                    .is_none_or(|o| o.samples != f.samples)
                {
                    d.newest_sample_ms = d.newest_sample_ms.max(f.last_sample_ms);
                }
                d.flights.push(f.clone());
                self.flights.insert(key, f.clone());
            }
        }
        if self.totals.as_ref() != Some(&r.totals) {
            d.totals = Some(r.totals.clone());
            self.totals = Some(r.totals);
        }
        d.alerts = self
            .alerts
            .update(&r.flights, &self.settings.alerts, now_ms);
        for (drone, v) in thumbnails {
            if self.thumbnails.get(drone) != Some(v) {
                d.thumbnails.insert(drone.clone(), *v);
                self.thumbnails.insert(drone.clone(), *v);
            }
        }
        d
    }

    /// A tick in which the service's state did not change: only the clock moves (alerts
    /// that depend on time, such as telemetry gaps) and thumbnails.
    pub fn apply_idle(&mut self, thumbnails: &[(String, u64)], now_ms: u64) -> Delta {
        self.tick += 1;
        self.now_ms = now_ms;
        let flights: Vec<LiveFlight> = self.flights.values().cloned().collect();
        let mut d = Delta {
            kind: "delta",
            tick: self.tick,
            now_ms,
            newest_sample_ms: None,
            routes: Vec::new(),
            flights: Vec::new(),
            trails: Vec::new(),
            alerts: self.alerts.update(&flights, &self.settings.alerts, now_ms),
            totals: None,
            thumbnails: BTreeMap::new(),
        };
        for (drone, v) in thumbnails {
            if self.thumbnails.get(drone) != Some(v) {
                d.thumbnails.insert(drone.clone(), *v);
                self.thumbnails.insert(drone.clone(), *v);
            }
        }
        d
    }

    /// Everything, for a page that just connected.
    pub fn snapshot(&self) -> Snapshot {
        let share = (defaults::SNAPSHOT_TRAIL_BUDGET / self.trails.len().max(1)).max(2);
        Snapshot {
            kind: "snapshot",
            tick: self.tick,
            now_ms: self.now_ms,
            settings: self.settings,
            routes: self.routes.values().cloned().collect(),
            flights: self.flights.values().cloned().collect(),
            trails: self
                .flights
                .keys()
                .filter_map(|k| {
                    self.trails.get(k).map(|t| TrailPart {
                        drone_id: k.0.clone(),
                        flight_id: k.1.clone(),
                        points: t.thinned(share),
                    })
                })
                .collect(),
            alerts: self.alerts.all(),
            totals: self.totals.clone(),
            thumbnails: self.thumbnails.clone(),
        }
    }

    /// The flights as last seen.
    pub fn flights(&self) -> impl Iterator<Item = &LiveFlight> {
        self.flights.values()
    }

    /// The routes seen.
    pub fn routes(&self) -> impl Iterator<Item = &RouteShape> {
        self.routes.values()
    }

    /// Alerts active now.
    pub fn active_alerts(&self) -> impl Iterator<Item = &Alert> {
        self.alerts.active()
    }

    /// Ticks applied.
    pub fn tick(&self) -> u64 {
        self.tick
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use skylane_core::wire::{
        FlightState, ModelStatus, RefusalKind, TelemetrySample, TELEMETRY_VERSION,
    };
    use skylane_core::Pose;

    fn routes_dir() -> tempfile::TempDir {
        let tmp = tempfile::tempdir().expect("tmp");
        std::fs::write(
            tmp.path().join("r.toml"),
            "name = \"r\"\nworld = { kind = \"blocks\", seed = 1 }\nwaypoints = [[0.0, 0.0], [0.0, 10.0]]\n",
        )
        .expect("route");
        tmp
    }

    fn sample(drone: &str, seq: u64, x: f64, state: FlightState) -> TelemetrySample {
        TelemetrySample {
            format_version: TELEMETRY_VERSION,
            drone_id: drone.into(),
            flight_id: "f".into(),
            route: "r".into(),
            seq,
            time_s: seq as f64 * 0.25,
            pose: Pose::new(x, seq as f64 * 0.25, 5.0, 0.1),
            last_command_rad: Some(0.0),
            model_sha256: Some("ab".repeat(32)),
            model_version: Some(3),
            model_status: ModelStatus::default(),
            state,
            outcome: None,
        }
    }

    #[test]
    fn the_live_figures_are_the_reports_and_the_deltas_carry_only_changes() {
        let dir = routes_dir();
        let mut agg = Aggregator::new(dir.path());
        for seq in 0..8 {
            agg.ingest(&sample("d1", seq, 0.5, FlightState::Flying))
                .expect("ingest");
            agg.ingest(&sample("d2", seq, 3.0, FlightState::Flying))
                .expect("ingest");
        }
        agg.set_alive("d1", true);
        agg.set_alive("d2", true);
        let mut cursor = HashMap::new();
        let mut model = LiveModel::new(AlertSettings::default());
        let now = crate::service::unix_ms();
        let d = model.apply(read(&agg, &mut cursor), &[], now);
        let report = agg.report();
        assert_eq!(d.flights.len(), 2);
        for f in &d.flights {
            let r = report
                .flights
                .iter()
                .find(|r| r.drone_id == f.drone_id)
                .expect("in the report");
            assert_eq!(
                (f.mwmd_m, f.mctd_m, f.samples),
                (r.mwmd_m, r.mctd_m, r.samples)
            );
            assert_eq!(f.state, "flying");
        }
        let totals = d.totals.as_ref().expect("totals");
        assert_eq!(totals.fleet, report.fleet);
        assert_eq!(totals.routes, report.routes);
        assert_eq!(d.routes.len(), 1);
        assert_eq!(d.routes[0].waypoints, vec![[0.0, 0.0], [0.0, 10.0]]);
        // d2 is 3 m off the route: a cross-track alert; d1 (0.5 m) none.
        assert_eq!(d.alerts.len(), 1, "{:?}", d.alerts);
        assert_eq!(
            (d.alerts[0].kind, d.alerts[0].drone_id.as_str()),
            (AlertKind::CrossTrack, "d2")
        );
        // 8 samples 0.25 m apart: every one kept (over TRAIL_MIN_STEP_M).
        assert_eq!(d.trails.iter().map(|t| t.points.len()).sum::<usize>(), 16);
        // Nothing new: an empty delta.
        let d = model.apply(read(&agg, &mut cursor), &[], now + 50);
        assert!(d.flights.is_empty() && d.trails.is_empty() && d.alerts.is_empty());
        assert!(d.totals.is_none() && d.routes.is_empty());
        // d2 comes back to the route: its alert clears; one new point.
        agg.ingest(&sample("d2", 8, 0.1, FlightState::Flying))
            .expect("ingest");
        let d = model.apply(read(&agg, &mut cursor), &[("d2".into(), 1)], now + 100);
        assert_eq!(d.flights.len(), 1);
        assert_eq!(d.trails.len(), 1);
        assert_eq!(d.alerts.len(), 1);
        assert!(d.alerts[0].cleared_ms.is_some());
        assert_eq!(d.thumbnails.get("d2"), Some(&1));
        assert!(d.newest_sample_ms.is_some());
        let snap = model.snapshot();
        assert_eq!(snap.flights.len(), 2);
        assert_eq!(snap.alerts.len(), 1);
        assert_eq!(
            snap.trails.iter().map(|t| t.points.len()).sum::<usize>(),
            17
        );
    }

    #[test]
    fn every_alert_kind_is_raised_and_cleared() {
        let dir = routes_dir();
        let mut agg = Aggregator::new(dir.path());
        let mut s = sample("d1", 0, 0.0, FlightState::Failsafe);
        s.model_status = ModelStatus {
            stale: true,
            refused: Some(ModelRefusal {
                version: Some(4),
                kind: RefusalKind::BadSignature,
            }),
        };
        agg.ingest(&s).expect("ingest");
        agg.set_alive("d1", true);
        let mut book = AlertBook::default();
        let set = AlertSettings::default();
        let mut cursor = HashMap::new();
        let now = crate::service::unix_ms();
        let fl = read(&agg, &mut cursor).flights;
        let raised = book.update(&fl, &set, now);
        let kinds: Vec<AlertKind> = raised.iter().map(|a| a.kind).collect();
        assert_eq!(
            kinds,
            [
                AlertKind::Failsafe,
                AlertKind::ModelRefused,
                AlertKind::ModelStale
            ]
        );
        assert!(raised[1].message.contains("v4") && raised[1].message.contains("bad_signature"));
        // 3 s later, no new sample: a telemetry gap; the drone's token goes: lost.
        agg.set_alive("d1", false);
        let fl = read(&agg, &mut cursor).flights;
        assert_eq!((fl[0].state, fl[0].reported_state), ("lost", "failsafe"));
        let raised = book.update(&fl, &set, now + 3_000);
        assert_eq!(raised.len(), 1);
        assert_eq!(raised[0].kind, AlertKind::TelemetryGap);
        assert!(raised[0].message.contains("lost"), "{}", raised[0].message);
        // A crash ends the flight: failsafe and gap clear, the crash stays.
        let mut c = sample("d1", 1, 0.0, FlightState::Crashed);
        c.model_status = s.model_status;
        c.outcome = Some(skylane_core::Completion::Crashed {
            time_s: 0.25,
            position: [0.0, 0.25, 5.0],
            object: "block 3".into(),
        });
        agg.ingest(&c).expect("ingest");
        let fl = read(&agg, &mut cursor).flights;
        assert!(fl[0].ended);
        let changed = book.update(&fl, &set, now + 3_100);
        let raised: Vec<_> = changed.iter().filter(|a| a.cleared_ms.is_none()).collect();
        let cleared: Vec<_> = changed.iter().filter(|a| a.cleared_ms.is_some()).collect();
        assert_eq!(raised.len(), 1);
        assert_eq!(raised[0].kind, AlertKind::Crashed);
        assert!(
            raised[0].message.contains("block 3"),
            "{}",
            raised[0].message
        );
        let mut ck: Vec<AlertKind> = cleared.iter().map(|a| a.kind).collect();
        ck.sort();
        assert_eq!(ck, [AlertKind::Failsafe, AlertKind::TelemetryGap]);
        assert_eq!(book.active().count(), 3);
    }

    #[test]
    fn trails_are_thinned_and_bounded() {
        let mut t = Trail::default();
        // 0.05 m steps: one kept in four.
        let pts: Vec<[f64; 3]> = (0..400).map(|i| [0.0, i as f64 * 0.05, i as f64]).collect();
        let kept = t.extend(&pts, 0);
        assert_eq!(kept.len(), 100);
        // A state change keeps the point even when it is close.
        assert_eq!(t.extend(&[[0.0, 19.96, 401.0]], 1).len(), 1);
        let far: Vec<[f64; 3]> = (0..5000).map(|i| [i as f64, 0.0, 0.0]).collect();
        t.extend(&far, 0);
        assert!(t.len() <= defaults::TRAIL_MAX_POINTS, "{}", t.len());
        let th = t.thinned(10);
        assert_eq!(th.len(), 10);
        assert_eq!(th.last().map(|p| p.0), Some(4999.0));
    }
}
