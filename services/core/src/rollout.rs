//! Canary rollouts: the live gate that promotes a candidate model version to every drone of
//! its route or rolls it back, and the wire types the registry and the telemetry service
//! exchange about it.
//!
//! ```text
//! drones ──telemetry──▶ telemetry service: one row per ended flight, as the ground judged it
//!                          │ keys::TELEMETRY_ROLLOUT: GateQuery ─▶ GateFlightsReply
//!                          ▼
//!                       registry's rollout controller: Gate::figures (the candidate's
//!                       canary drones only, capped per drone) ─▶ Gate::evaluate
//!                          │ signed decision record + a new manifest version
//!                          ▼
//!                       keys::rollout(route) (RolloutState) ──▶ telemetry (report, dashboard)
//! ```
//!
//! The gate ([`Gate::figures`], [`Gate::evaluate`]) is pure: the same flights give the same
//! verdict, so a restarted controller decides what the one before it would have. No single
//! drone can steer it: only the canary drones signed into the candidate's manifest count,
//! each for at most [`Gate::per_drone_cap`] completed flights, a promotion needs
//! [`Gate::drones_needed`] distinct ones, and a drone's own claim of a crash can fail a
//! flight but never complete one.

use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

/// Format version of [`VersionFiguresReply`] and [`RolloutState`].
pub const ROLLOUT_VERSION: u32 = 1;

/// Completed canary flights needed before a candidate can be promoted (K).
pub const DEFAULT_MIN_COMPLETED: usize = 3;
/// Completed flights of the stable version needed to compare against: the MCTD gate has
/// nothing to compare with before them.
pub const DEFAULT_MIN_STABLE_COMPLETED: usize = 3;
/// The candidate's mean MCTD may be at most the stable version's times this...
pub const DEFAULT_MCTD_FACTOR: f64 = 1.25;
/// ... plus this margin, metres.
pub const DEFAULT_MCTD_MARGIN_M: f64 = 0.1;

/// Live figures of one model version on one route, over the flights that flew only it.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct VersionFigures {
    /// Route.
    pub route: String,
    /// Registry version the drones reported.
    pub version: u64,
    /// Artifact sha256 the drones reported.
    pub sha256: String,
    /// Flights started.
    pub flights: usize,
    /// Flights ended (any outcome but `in_progress`).
    pub ended: usize,
    /// Flights that completed the route.
    pub completed: usize,
    /// Flights per outcome name (see `Completion::OUTCOMES`; `in_progress` while flying).
    pub outcomes: BTreeMap<String, usize>,
    /// Mean MWMD over the ended flights, metres.
    pub mean_mwmd_m: Option<f64>,
    /// Mean MCTD (the paper's) over the ended flights, metres.
    pub mean_mctd_m: Option<f64>,
    /// Median of the ended flights' MCTD, metres.
    pub mctd_p50_m: Option<f64>,
    /// 90th percentile of the ended flights' MCTD, metres.
    pub mctd_p90_m: Option<f64>,
    /// Largest cross-track distance to the nearest leg of any flight, metres.
    pub max_cross_track_m: Option<f64>,
    /// Drones that flew it.
    pub drones: Vec<String>,
    /// Flight ids that ended, as `drone/flight` (what a decision counted).
    pub ended_flights: Vec<String>,
}

impl VersionFigures {
    /// Ended flights that did not complete.
    pub fn failed(&self) -> usize {
        self.ended - self.completed
    }

    /// The outcomes other than `completed` and `in_progress`, as `crashed 1, drifted 2`
    /// (empty when none).
    pub fn failures(&self) -> String {
        failures_of(&self.outcomes)
    }

    /// Adds `other` (another version number of the same artifact) into `self`: counts and
    /// flight lists add; means are weighted by ended flights; percentiles are not kept.
    pub fn merge(&mut self, other: &VersionFigures) {
        let w = |a: Option<f64>, na: usize, b: Option<f64>, nb: usize| match (a, b) {
            (Some(a), Some(b)) if na + nb > 0 => {
                Some((a * na as f64 + b * nb as f64) / (na + nb) as f64)
            }
            (a, None) => a,
            (None, b) => b,
            (a, _) => a,
        };
        self.mean_mwmd_m = w(self.mean_mwmd_m, self.ended, other.mean_mwmd_m, other.ended);
        self.mean_mctd_m = w(self.mean_mctd_m, self.ended, other.mean_mctd_m, other.ended);
        self.mctd_p50_m = None;
        self.mctd_p90_m = None;
        self.max_cross_track_m = match (self.max_cross_track_m, other.max_cross_track_m) {
            (Some(a), Some(b)) => Some(a.max(b)),
            (a, b) => a.or(b),
        };
        self.flights += other.flights;
        self.ended += other.ended;
        self.completed += other.completed;
        for (k, v) in &other.outcomes {
            *self.outcomes.entry(k.clone()).or_default() += v;
        }
        for d in &other.drones {
            if !self.drones.contains(d) {
                self.drones.push(d.clone());
            }
        }
        self.ended_flights
            .extend(other.ended_flights.iter().cloned());
    }
}

/// Outcome counts other than `completed` and `in_progress`, as `crashed 1, drifted 2`.
pub fn failures_of(outcomes: &BTreeMap<String, usize>) -> String {
    outcomes
        .iter()
        .filter(|(k, v)| **v > 0 && k.as_str() != "completed" && k.as_str() != "in_progress")
        .map(|(k, v)| format!("{k} {v}"))
        .collect::<Vec<_>>()
        .join(", ")
}

/// What the telemetry service answers on `keys::TELEMETRY_ROLLOUT`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct VersionFiguresReply {
    /// Always [`ROLLOUT_VERSION`].
    pub format_version: u32,
    /// When it was made, seconds since the Unix epoch.
    pub generated_unix_s: u64,
    /// Every (route, version) flown.
    pub versions: Vec<VersionFigures>,
}

/// Format version of [`GateQuery`] and [`GateFlightsReply`].
pub const GATE_QUERY_VERSION: u32 = 1;
/// Most flights one [`GateFlightsReply`] carries; a reply that had more says so
/// (`truncated`), and the gate then decides nothing on it.
pub const MAX_GATE_FLIGHTS: usize = 10_000;

/// What the registry's rollout controller asks the telemetry service (JSON, as the query's
/// payload on `keys::TELEMETRY_ROLLOUT`): the ended flights of one route that flew one of
/// `sha256s`, by any of `drones` (empty: every drone), that ended at or after
/// `since_unix_s`. The gate decides on these rows alone; which of them count (the
/// candidate's canary drones, distinct drones) is the registry's rule, not the telemetry's.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct GateQuery {
    /// Always [`GATE_QUERY_VERSION`].
    pub format_version: u32,
    /// Route.
    pub route: String,
    /// Artifact sha256s asked for (the candidate's and the stable version's).
    pub sha256s: Vec<String>,
    /// Drones asked for (empty: every drone).
    pub drones: Vec<String>,
    /// Only flights that ended at or after this, seconds since the Unix epoch.
    pub since_unix_s: u64,
}

/// One ended flight as the ground judged it, for the gate.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct GateFlight {
    /// Drone (the telemetry key it arrived on, which the router's ACL ties to the drone's
    /// certificate; never a name inside the payload).
    pub drone_id: String,
    /// Flight id the drone gave.
    pub flight_id: String,
    /// Route flown.
    pub route: String,
    /// Registry version the flight counts for.
    pub version: u64,
    /// Artifact sha256 the drone reported running for the whole counted flight.
    pub sha256: String,
    /// The outcome the ground judged from the positions (`completed`, `drifted`,
    /// `missed_waypoint`, `timed_out`, ...; see `Completion::OUTCOMES`).
    pub outcome: String,
    /// The outcome the drone itself reported on its last sample, if any (a crash or a
    /// failsafe landing only the drone sees): it can roll a candidate back, never promote it.
    pub drone_outcome: Option<String>,
    /// MWMD, metres.
    pub mwmd_m: Option<f64>,
    /// MCTD (the paper's), metres.
    pub mctd_m: Option<f64>,
    /// Largest distance to the nearest leg, metres.
    pub max_cross_track_m: Option<f64>,
    /// Samples received.
    pub samples: u64,
    /// Wall-clock end (when the ground saw the flight end), seconds since the Unix epoch.
    pub ended_unix_s: u64,
}

/// What the telemetry service answers to a [`GateQuery`].
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct GateFlightsReply {
    /// Always [`GATE_QUERY_VERSION`].
    pub format_version: u32,
    /// When it was made, seconds since the Unix epoch.
    pub generated_unix_s: u64,
    /// The flights asked for, oldest end first, at most [`MAX_GATE_FLIGHTS`].
    pub flights: Vec<GateFlight>,
    /// More flights matched than [`MAX_GATE_FLIGHTS`] (the newest were left out).
    pub truncated: bool,
}

/// Most recent ended flights of the stable version counted per drone: one drone flying (or
/// claiming) many stable flights moves the comparison by at most its share of them.
pub const MAX_STABLE_FLIGHTS_PER_DRONE: usize = 5;
/// Flights left out of a count that a [`GateCount`] names one by one (the rest only count).
pub const MAX_LEFT_OUT_LISTED: usize = 32;

/// Why a flight of a [`GateFlightsReply`] was left out of the gate's figures.
pub mod left_out {
    /// Flown by a drone the candidate's manifest does not name as a canary.
    pub const NOT_A_CANARY: &str = "not a canary drone";
    /// On another route than the candidate's.
    pub const OTHER_ROUTE: &str = "another route";
    /// Running neither the candidate's artifact nor the stable version's.
    pub const OTHER_ARTIFACT: &str = "another artifact";
    /// Ended before the candidate was published (an older canary of the same artifact).
    pub const BEFORE_PUBLICATION: &str = "ended before the candidate was published";
    /// A completed flight beyond the per-drone cap ([`super::Gate::per_drone_cap`]).
    pub const OVER_DRONE_CAP: &str = "over the per-drone cap";
    /// A stable flight beyond [`super::MAX_STABLE_FLIGHTS_PER_DRONE`] of its drone.
    pub const OVER_STABLE_CAP: &str = "over the per-drone stable cap";
    /// The same drone and flight id twice in one reply.
    pub const DUPLICATE: &str = "the same flight twice";
    /// Not ended (the telemetry service sends only ended flights; trusted nowhere).
    pub const NOT_ENDED: &str = "not ended";
}

/// The candidate the gate judges, as signed into its manifest.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct GateCandidate {
    /// Route.
    pub route: String,
    /// Registry version.
    pub version: u64,
    /// Artifact sha256.
    pub sha256: String,
    /// The canary drones its manifest names (its signed `canary.drones`).
    pub canary_drones: Vec<String>,
    /// Published, seconds since the Unix epoch: only flights that ended at or after it count.
    pub published_unix_s: u64,
    /// The stable version it is compared with.
    pub stable_version: u64,
    /// The stable version's artifact sha256.
    pub stable_sha256: String,
}

impl GateCandidate {
    /// The query that asks the telemetry service for every flight the gate may count:
    /// the route's flights of both artifacts, by any drone (the registry picks the canary
    /// drones' itself), since [`STABLE_LOOKBACK_S`] before the publication.
    pub fn query(&self) -> GateQuery {
        GateQuery {
            format_version: GATE_QUERY_VERSION,
            route: self.route.clone(),
            sha256s: vec![self.sha256.clone(), self.stable_sha256.clone()],
            drones: Vec::new(),
            since_unix_s: self.published_unix_s.saturating_sub(STABLE_LOOKBACK_S),
        }
    }
}

/// How far before a candidate's publication the stable version's flights count, seconds
/// (a week: the fleet's recent behaviour on the stable model, not its whole history).
pub const STABLE_LOOKBACK_S: u64 = 7 * 24 * 3600;

/// What the gate counted and what it left out; carried in the signed decision.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct GateCount {
    /// The canary drones signed into the candidate's manifest.
    pub canary_drones: Vec<String>,
    /// Distinct canary drones with a counted completed flight needed: min(K, canaries).
    pub drones_needed: usize,
    /// Completed flights counted per canary drone at most: ceil(K / drones needed).
    pub per_drone_cap: usize,
    /// Canary drones with at least one counted completed flight.
    pub drones_counted: Vec<String>,
    /// Flights left out, per reason (see [`left_out`]).
    pub left_out: BTreeMap<String, usize>,
    /// The first [`MAX_LEFT_OUT_LISTED`] of them, as `drone/flight: reason`.
    pub left_out_flights: Vec<String>,
}

/// The candidate's and the stable version's figures as the gate counted them from the
/// flights the telemetry service answered ([`Gate::figures`]).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct GateFigures {
    /// The candidate's: the counted flights of its canary drones only.
    pub candidate: VersionFigures,
    /// The stable version's.
    pub stable: VersionFigures,
    /// What was counted and left out.
    pub count: GateCount,
}

/// The gate's settings.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Gate {
    /// Completed canary flights needed (K).
    pub min_completed: usize,
    /// Completed stable flights needed to compare with.
    pub min_stable_completed: usize,
    /// MCTD factor over the stable version.
    pub mctd_factor: f64,
    /// MCTD margin, metres.
    pub mctd_margin_m: f64,
}

impl Default for Gate {
    fn default() -> Self {
        Self {
            min_completed: DEFAULT_MIN_COMPLETED,
            min_stable_completed: DEFAULT_MIN_STABLE_COMPLETED,
            mctd_factor: DEFAULT_MCTD_FACTOR,
            mctd_margin_m: DEFAULT_MCTD_MARGIN_M,
        }
    }
}

/// A decision's kind.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum DecisionKind {
    /// The candidate goes to every drone of the route.
    Promoted,
    /// Every drone of the route goes back to the stable version.
    RolledBack,
}

impl std::fmt::Display for DecisionKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            DecisionKind::Promoted => "promoted",
            DecisionKind::RolledBack => "rolled back",
        })
    }
}

/// What the gate says about a candidate.
#[derive(Debug, Clone, PartialEq)]
pub enum Verdict {
    /// Not enough flights yet: why.
    Wait(String),
    /// Decided, with the reason.
    Decide(DecisionKind, String),
}

/// True when a flight completed: the ground judged `completed` from the positions and the
/// drone claimed no failure of its own (a drone's claim can fail a flight, never pass it).
fn completed(f: &GateFlight) -> bool {
    f.outcome == "completed"
        && f.drone_outcome
            .as_deref()
            .is_none_or(|o| o == "completed" || o == "in_progress")
}

/// The outcome a flight counts with: the drone's own claim of a failure over the ground's
/// `completed`, else the ground's.
fn counted_outcome(f: &GateFlight) -> String {
    match f.drone_outcome.as_deref() {
        Some(o) if f.outcome == "completed" && !completed(f) => o.to_string(),
        _ => f.outcome.clone(),
    }
}

fn mean(v: &[f64]) -> Option<f64> {
    (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64)
}

fn percentile(sorted: &[f64], q: f64) -> Option<f64> {
    if sorted.is_empty() {
        return None;
    }
    let i = ((sorted.len() - 1) as f64 * q).round() as usize;
    sorted.get(i.min(sorted.len() - 1)).copied()
}

/// Figures of counted flights.
fn figures_of(route: &str, version: u64, sha256: &str, flights: &[&GateFlight]) -> VersionFigures {
    let mut outcomes: BTreeMap<String, usize> = BTreeMap::new();
    for f in flights {
        *outcomes.entry(counted_outcome(f)).or_default() += 1;
    }
    let mut mctd: Vec<f64> = flights.iter().filter_map(|f| f.mctd_m).collect();
    let mwmd: Vec<f64> = flights.iter().filter_map(|f| f.mwmd_m).collect();
    let mean_mctd_m = mean(&mctd);
    mctd.sort_by(f64::total_cmp);
    let mut drones: Vec<String> = flights.iter().map(|f| f.drone_id.clone()).collect();
    drones.sort();
    drones.dedup();
    VersionFigures {
        route: route.into(),
        version,
        sha256: sha256.into(),
        flights: flights.len(),
        ended: flights.len(),
        completed: flights.iter().filter(|f| completed(f)).count(),
        outcomes,
        mean_mwmd_m: mean(&mwmd),
        mean_mctd_m,
        mctd_p50_m: percentile(&mctd, 0.5),
        mctd_p90_m: percentile(&mctd, 0.9),
        max_cross_track_m: flights
            .iter()
            .filter_map(|f| f.max_cross_track_m)
            .fold(None, |m: Option<f64>, x| Some(m.map_or(x, |m| m.max(x)))),
        drones,
        ended_flights: flights
            .iter()
            .map(|f| format!("{}/{}", f.drone_id, f.flight_id))
            .collect(),
    }
}

impl Gate {
    /// The MCTD bound for a stable mean MCTD, metres.
    pub fn mctd_bound_m(&self, stable_mctd_m: f64) -> f64 {
        stable_mctd_m * self.mctd_factor + self.mctd_margin_m
    }

    /// Distinct canary drones a promotion needs: min(K, canaries), at least one.
    pub fn drones_needed(&self, canaries: usize) -> usize {
        self.min_completed.min(canaries).max(1)
    }

    /// Completed flights counted per canary drone at most: ceil(K / drones needed). With as
    /// many canaries as K, one each: a drone re-reporting one flight under many flight ids
    /// counts once. With fewer, K still needs every one of the drones needed, none counting
    /// more than its share (a lone canary drone must fly all K itself).
    pub fn per_drone_cap(&self, canaries: usize) -> usize {
        self.min_completed
            .div_ceil(self.drones_needed(canaries))
            .max(1)
    }

    /// Counts the flights of a [`GateFlightsReply`] for `cand` (a pure function of its
    /// inputs). The candidate's figures count only flights on its route, by its canary
    /// drones, whose reported sha256 is its own, that ended at or after its publication:
    /// every failed one (a failure is never capped), and per drone at most
    /// [`Self::per_drone_cap`] completed ones, oldest end first. A flight completed when the
    /// ground judged it so and the drone claimed no failure. The stable version's count
    /// its artifact's flights on the route by any drone, the most recent
    /// [`MAX_STABLE_FLIGHTS_PER_DRONE`] per drone. Everything left out is counted by reason.
    pub fn figures(&self, cand: &GateCandidate, flights: &[GateFlight]) -> GateFigures {
        let mut rows: Vec<&GateFlight> = flights.iter().collect();
        rows.sort_by(|a, b| {
            (a.ended_unix_s, &a.drone_id, &a.flight_id).cmp(&(
                b.ended_unix_s,
                &b.drone_id,
                &b.flight_id,
            ))
        });
        let mut count = GateCount {
            canary_drones: cand.canary_drones.clone(),
            drones_needed: self.drones_needed(cand.canary_drones.len()),
            per_drone_cap: self.per_drone_cap(cand.canary_drones.len()),
            ..GateCount::default()
        };
        let leave = |f: &GateFlight, why: &str, count: &mut GateCount| {
            *count.left_out.entry(why.to_string()).or_default() += 1;
            if count.left_out_flights.len() < MAX_LEFT_OUT_LISTED {
                count
                    .left_out_flights
                    .push(format!("{}/{}: {why}", f.drone_id, f.flight_id));
            }
        };
        let mut seen = std::collections::BTreeSet::new();
        let mut per_drone: BTreeMap<&str, usize> = BTreeMap::new();
        let (mut counted, mut stable_rows) = (Vec::new(), Vec::new());
        for f in rows {
            if !seen.insert((f.drone_id.as_str(), f.flight_id.as_str())) {
                leave(f, left_out::DUPLICATE, &mut count);
            } else if f.route != cand.route {
                leave(f, left_out::OTHER_ROUTE, &mut count);
            } else if f.outcome == "in_progress" || f.outcome.is_empty() {
                leave(f, left_out::NOT_ENDED, &mut count);
            } else if f.sha256 == cand.sha256 && f.sha256 != cand.stable_sha256 {
                if !cand.canary_drones.contains(&f.drone_id) {
                    leave(f, left_out::NOT_A_CANARY, &mut count);
                } else if f.ended_unix_s < cand.published_unix_s {
                    leave(f, left_out::BEFORE_PUBLICATION, &mut count);
                } else if !completed(f) {
                    counted.push(f);
                } else {
                    let n = per_drone.entry(f.drone_id.as_str()).or_default();
                    if *n < count.per_drone_cap {
                        *n += 1;
                        counted.push(f);
                    } else {
                        leave(f, left_out::OVER_DRONE_CAP, &mut count);
                    }
                }
            } else if f.sha256 == cand.stable_sha256 {
                stable_rows.push(f);
            } else {
                leave(f, left_out::OTHER_ARTIFACT, &mut count);
            }
        }
        // The stable version's: the most recent per drone.
        let mut per_stable: BTreeMap<&str, usize> = BTreeMap::new();
        let mut stable_counted = Vec::new();
        for f in stable_rows.into_iter().rev() {
            let n = per_stable.entry(f.drone_id.as_str()).or_default();
            if *n < MAX_STABLE_FLIGHTS_PER_DRONE {
                *n += 1;
                stable_counted.push(f);
            } else {
                leave(f, left_out::OVER_STABLE_CAP, &mut count);
            }
        }
        stable_counted.reverse();
        count.drones_counted = per_drone
            .iter()
            .filter(|(_, n)| **n > 0)
            .map(|(d, _)| d.to_string())
            .collect();
        GateFigures {
            candidate: figures_of(&cand.route, cand.version, &cand.sha256, &counted),
            stable: figures_of(
                &cand.route,
                cand.stable_version,
                &cand.stable_sha256,
                &stable_counted,
            ),
            count,
        }
    }

    /// Judges the candidate by the gate's figures ([`Self::figures`]). Rolls back at once
    /// on any counted canary flight that did not complete (a crash, a failsafe landing, a
    /// missed waypoint, a drift, a time-out); promotes only once `min_completed` canary
    /// flights completed, from [`GateCount::drones_needed`] distinct canary drones, the
    /// stable version has `min_stable_completed`, and the candidate's mean MCTD is within
    /// the bound (else rolls back).
    pub fn evaluate(&self, f: &GateFigures) -> Verdict {
        let (candidate, stable, count) = (&f.candidate, &f.stable, &f.count);
        if candidate.failed() > 0 {
            return Verdict::Decide(
                DecisionKind::RolledBack,
                format!("a canary flight failed ({})", candidate.failures()),
            );
        }
        let progress = format!(
            "{} of {} canary flights completed, from {} of {} canary drones (at most {} counted per drone)",
            candidate.completed,
            self.min_completed,
            count.drones_counted.len(),
            count.drones_needed,
            count.per_drone_cap
        );
        if candidate.completed < self.min_completed
            || count.drones_counted.len() < count.drones_needed
        {
            return Verdict::Wait(progress);
        }
        let Some(stable_mctd) = stable
            .mean_mctd_m
            .filter(|_| stable.completed >= self.min_stable_completed)
        else {
            return Verdict::Wait(format!(
                "{} of {} stable flights completed to compare with",
                stable.completed, self.min_stable_completed
            ));
        };
        let Some(mctd) = candidate.mean_mctd_m else {
            return Verdict::Wait("no MCTD for the canary flights yet".into());
        };
        let bound = self.mctd_bound_m(stable_mctd);
        if mctd <= bound {
            Verdict::Decide(
                DecisionKind::Promoted,
                format!(
                    "{} canary flights completed from {} canary drones; mean MCTD {mctd:.3} m ≤ {bound:.3} m (stable {stable_mctd:.3} m × {} + {} m)",
                    candidate.completed, count.drones_counted.len(), self.mctd_factor, self.mctd_margin_m
                ),
            )
        } else {
            Verdict::Decide(
                DecisionKind::RolledBack,
                format!(
                    "mean MCTD {mctd:.3} m over {} canary flights > {bound:.3} m (stable {stable_mctd:.3} m × {} + {} m)",
                    candidate.completed, self.mctd_factor, self.mctd_margin_m
                ),
            )
        }
    }
}

/// A pending candidate, as the registry announces it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CandidateState {
    /// Its registry version.
    pub version: u64,
    /// Its artifact sha256.
    pub sha256: String,
    /// The drones that fly it.
    pub drones: Vec<String>,
    /// The stable version it is compared with.
    pub stable_version: u64,
    /// Published, seconds since the Unix epoch.
    pub published_unix_s: u64,
    /// The gate's last word while waiting (empty before the controller looked).
    #[serde(default)]
    pub waiting_for: String,
}

/// A decision, as the registry announces it (the signed record is in its store).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DecisionState {
    /// The candidate's version.
    pub candidate_version: u64,
    /// Its artifact sha256.
    pub candidate_sha256: String,
    /// The stable version it was compared with.
    pub stable_version: u64,
    /// Promoted or rolled back.
    pub decision: DecisionKind,
    /// Why, in words.
    pub reason: String,
    /// Who decided: `gate` or `operator`.
    pub by: String,
    /// The candidate's figures the decision used.
    pub candidate: Option<VersionFigures>,
    /// The stable version's figures it used.
    pub stable: Option<VersionFigures>,
    /// What the gate counted and left out of the telemetry's flights (gate decisions).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub count: Option<GateCount>,
    /// The gate's settings.
    pub gate: Gate,
    /// Decided, seconds since the Unix epoch.
    pub decided_unix_s: u64,
    /// The manifest version that carries it out (once written).
    pub applied_version: Option<u64>,
}

/// One route's rollout, as the registry announces it on `keys::rollout(route)`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RolloutState {
    /// Always [`ROLLOUT_VERSION`].
    pub format_version: u32,
    /// Route.
    pub route: String,
    /// The version every drone not flying a candidate flies.
    pub stable_version: Option<u64>,
    /// The candidate pending, if any.
    pub candidate: Option<CandidateState>,
    /// Every decision taken on the route, oldest first.
    pub decisions: Vec<DecisionState>,
    /// Records in the registry's store that did not verify against the key list and were
    /// refused, never acted on (decision records, manifests, key lists; counted since the
    /// registry started, each file once).
    #[serde(default)]
    pub refused_records: u64,
}

#[cfg(test)]
mod tests {
    use super::*;

    fn figs(completed: usize, failed: &[(&str, usize)], mctd: Option<f64>) -> VersionFigures {
        let mut outcomes = BTreeMap::new();
        if completed > 0 {
            outcomes.insert("completed".to_string(), completed);
        }
        let mut ended = completed;
        for (k, n) in failed {
            outcomes.insert(k.to_string(), *n);
            ended += n;
        }
        VersionFigures {
            route: "r".into(),
            version: 2,
            flights: ended,
            ended,
            completed,
            outcomes,
            mean_mctd_m: mctd,
            ..Default::default()
        }
    }

    /// Gate figures with `drones` distinct counted canary drones of `canaries`.
    fn gf(
        cand: VersionFigures,
        stable: VersionFigures,
        drones: usize,
        canaries: usize,
    ) -> GateFigures {
        let g = Gate::default();
        GateFigures {
            candidate: cand,
            stable,
            count: GateCount {
                drones_needed: g.drones_needed(canaries),
                per_drone_cap: g.per_drone_cap(canaries),
                drones_counted: (0..drones).map(|i| format!("d{i}")).collect(),
                ..Default::default()
            },
        }
    }

    #[test]
    fn a_failed_flight_rolls_back_at_once() {
        let g = Gate::default();
        let stable = figs(5, &[], Some(0.4));
        for kind in [
            "crashed",
            "landed_failsafe",
            "missed_waypoint",
            "drifted",
            "timed_out",
        ] {
            match g.evaluate(&gf(figs(0, &[(kind, 1)], Some(3.0)), stable.clone(), 0, 3)) {
                Verdict::Decide(DecisionKind::RolledBack, why) => {
                    assert!(why.contains(kind), "{why}")
                }
                v => panic!("{kind}: {v:?}"),
            }
        }
        // Even after K completed ones.
        assert!(matches!(
            g.evaluate(&gf(figs(3, &[("crashed", 1)], Some(0.3)), stable, 3, 3)),
            Verdict::Decide(DecisionKind::RolledBack, _)
        ));
    }

    #[test]
    fn promotion_waits_for_k_flights_from_enough_drones_and_the_stable_figures_then_applies_the_bound(
    ) {
        let g = Gate::default();
        let stable = figs(3, &[], Some(0.4));
        assert!(matches!(
            g.evaluate(&gf(figs(2, &[], Some(0.3)), stable.clone(), 2, 3)),
            Verdict::Wait(_)
        ));
        // K flights, but from too few distinct drones.
        match g.evaluate(&gf(figs(3, &[], Some(0.3)), stable.clone(), 2, 3)) {
            Verdict::Wait(why) => assert!(why.contains("2 of 3 canary drones"), "{why}"),
            v => panic!("{v:?}"),
        }
        // Too few stable flights to compare with.
        assert!(matches!(
            g.evaluate(&gf(figs(3, &[], Some(0.3)), figs(2, &[], Some(0.4)), 3, 3)),
            Verdict::Wait(_)
        ));
        // Bound: 0.4 × 1.25 + 0.1 = 0.6 m.
        assert!((g.mctd_bound_m(0.4) - 0.6).abs() < 1e-12);
        assert!(matches!(
            g.evaluate(&gf(figs(3, &[], Some(0.6)), stable.clone(), 3, 3)),
            Verdict::Decide(DecisionKind::Promoted, _)
        ));
        match g.evaluate(&gf(figs(3, &[], Some(0.61)), stable, 3, 3)) {
            Verdict::Decide(DecisionKind::RolledBack, why) => {
                assert!(why.contains("0.600"), "{why}")
            }
            v => panic!("{v:?}"),
        }
    }

    #[test]
    fn drones_needed_and_the_per_drone_cap_follow_k_and_the_canary_count() {
        let g = Gate::default(); // K = 3
        assert_eq!((g.drones_needed(1), g.per_drone_cap(1)), (1, 3));
        assert_eq!((g.drones_needed(2), g.per_drone_cap(2)), (2, 2));
        assert_eq!((g.drones_needed(3), g.per_drone_cap(3)), (3, 1));
        assert_eq!((g.drones_needed(10), g.per_drone_cap(10)), (3, 1));
        assert_eq!((g.drones_needed(0), g.per_drone_cap(0)), (1, 3));
    }

    fn flight(drone: &str, id: &str, sha: &str, outcome: &str, end: u64) -> GateFlight {
        GateFlight {
            drone_id: drone.into(),
            flight_id: id.into(),
            route: "r".into(),
            version: 2,
            sha256: sha.into(),
            outcome: outcome.into(),
            drone_outcome: None,
            mwmd_m: Some(0.1),
            mctd_m: Some(0.2),
            max_cross_track_m: Some(0.5),
            samples: 100,
            ended_unix_s: end,
        }
    }

    fn candidate(canaries: &[&str]) -> GateCandidate {
        GateCandidate {
            route: "r".into(),
            version: 2,
            sha256: "cc".into(),
            canary_drones: canaries.iter().map(|d| d.to_string()).collect(),
            published_unix_s: 100,
            stable_version: 1,
            stable_sha256: "ss".into(),
        }
    }

    #[test]
    fn only_the_canary_drones_flights_count_each_capped_and_a_drones_claim_never_completes() {
        let g = Gate {
            min_completed: 2,
            min_stable_completed: 1,
            ..Gate::default()
        };
        let cand = candidate(&["d2", "d3"]);
        let stable = flight("d1", "s1", "ss", "completed", 50);
        let mut rows = vec![stable.clone(), flight("d2", "f1", "cc", "completed", 110)];
        let base = g.figures(&cand, &rows);
        assert_eq!((base.candidate.completed, base.stable.completed), (1, 1));
        let Verdict::Wait(before) = g.evaluate(&base) else {
            panic!("one flight decided")
        };
        assert!(
            before.contains("1 of 2 canary flights completed, from 1 of 2"),
            "{before}"
        );
        // A non-canary drone's K perfect flights as the candidate, one canary drone's flight
        // re-reported K times under other ids, a duplicate, another route, another artifact,
        // one that ended before the publication: nothing moves.
        for i in 0..3 {
            rows.push(flight("d1", &format!("n{i}"), "cc", "completed", 120 + i));
            rows.push(flight(
                "d2",
                &format!("again{i}"),
                "cc",
                "completed",
                130 + i,
            ));
        }
        rows.push(flight("d2", "f1", "cc", "completed", 110));
        rows.push(GateFlight {
            route: "other".into(),
            ..flight("d3", "o1", "cc", "completed", 140)
        });
        rows.push(flight("d3", "x1", "xx", "completed", 141));
        rows.push(flight("d3", "old", "cc", "completed", 99));
        let after = g.figures(&cand, &rows);
        assert_eq!(g.evaluate(&after), Verdict::Wait(before.clone()));
        assert_eq!(after.candidate.completed, 1);
        assert_eq!(after.candidate.ended_flights, vec!["d2/f1".to_string()]);
        let lo = &after.count.left_out;
        assert_eq!(lo.get(left_out::NOT_A_CANARY), Some(&3));
        assert_eq!(lo.get(left_out::OVER_DRONE_CAP), Some(&3));
        assert_eq!(lo.get(left_out::DUPLICATE), Some(&1));
        assert_eq!(lo.get(left_out::OTHER_ROUTE), Some(&1));
        assert_eq!(lo.get(left_out::OTHER_ARTIFACT), Some(&1));
        assert_eq!(lo.get(left_out::BEFORE_PUBLICATION), Some(&1));
        // A non-canary drone's crash on the candidate rolls nothing back.
        rows.push(flight("d1", "crash", "cc", "crashed", 150));
        assert_eq!(g.evaluate(&g.figures(&cand, &rows)), Verdict::Wait(before));
        // The drone's own claim of a crash over the ground's `completed` fails the flight.
        let mut claim = flight("d3", "f2", "cc", "completed", 160);
        claim.drone_outcome = Some("crashed".into());
        rows.push(claim);
        let f = g.figures(&cand, &rows);
        assert_eq!(f.candidate.outcomes.get("crashed"), Some(&1));
        match g.evaluate(&f) {
            Verdict::Decide(DecisionKind::RolledBack, why) => {
                assert!(why.contains("crashed 1"), "{why}")
            }
            v => panic!("{v:?}"),
        }
        // The second canary drone's genuine flight instead promotes.
        rows.pop();
        rows.push(flight("d3", "f2", "cc", "completed", 160));
        let f = g.figures(&cand, &rows);
        assert_eq!(
            f.count.drones_counted,
            vec!["d2".to_string(), "d3".to_string()]
        );
        assert!(matches!(
            g.evaluate(&f),
            Verdict::Decide(DecisionKind::Promoted, _)
        ));
        // A drone's claim of `completed` over the ground's drift never completes it.
        let mut drift = flight("d3", "f3", "cc", "drifted", 170);
        drift.drone_outcome = Some("completed".into());
        rows.push(drift);
        assert!(matches!(
            g.evaluate(&g.figures(&cand, &rows)),
            Verdict::Decide(DecisionKind::RolledBack, _)
        ));
    }

    #[test]
    fn stable_flights_count_the_most_recent_per_drone() {
        let g = Gate::default();
        let cand = candidate(&["d2"]);
        let mut rows: Vec<GateFlight> = (0..20)
            .map(|i| GateFlight {
                mctd_m: Some(if i < 15 { 9.0 } else { 0.4 }),
                ..flight("d1", &format!("s{i}"), "ss", "completed", i)
            })
            .collect();
        rows.push(flight("d4", "t1", "ss", "completed", 5));
        let f = g.figures(&cand, &rows);
        assert_eq!(f.stable.completed, MAX_STABLE_FLIGHTS_PER_DRONE + 1);
        assert_eq!(
            f.count.left_out.get(left_out::OVER_STABLE_CAP),
            Some(&(20 - MAX_STABLE_FLIGHTS_PER_DRONE))
        );
        // The flooding drone's old flights are not in the mean.
        assert!(f.stable.mean_mctd_m.unwrap_or(9.0) < 1.0, "{:?}", f.stable);
        let q = cand.query();
        assert_eq!(q.sha256s, vec!["cc".to_string(), "ss".to_string()]);
        assert!(q.drones.is_empty());
    }

    #[test]
    fn merging_weights_means_by_ended_flights() {
        let mut a = figs(1, &[], Some(1.0));
        a.drones = vec!["d1".into()];
        let mut b = figs(3, &[], Some(2.0));
        b.drones = vec!["d1".into(), "d2".into()];
        a.merge(&b);
        assert_eq!((a.completed, a.ended), (4, 4));
        assert!((a.mean_mctd_m.unwrap_or(0.0) - 1.75).abs() < 1e-12);
        assert_eq!(a.drones, vec!["d1".to_string(), "d2".to_string()]);
    }
}
