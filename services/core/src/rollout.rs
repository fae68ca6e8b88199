//! Canary rollouts: the live gate that promotes a candidate model version to every drone of
//! its route or rolls it back, and the wire types the registry and the telemetry service
//! exchange about it.
//!
//! ```text
//! drones ──telemetry──▶ telemetry service: live figures per (route, version)
//!                          │ keys::TELEMETRY_ROLLOUT (VersionFiguresReply)
//!                          ▼
//!                       registry's rollout controller: gate::evaluate(candidate, stable)
//!                          │ signed decision record + a new manifest version
//!                          ▼
//!                       keys::rollout(route) (RolloutState) ──▶ telemetry (report, dashboard)
//! ```
//!
//! The gate ([`Gate::evaluate`]) is pure: the same figures give the same verdict, so a
//! restarted controller decides what the one before it would have.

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

impl Gate {
    /// The MCTD bound for a stable mean MCTD, metres.
    pub fn mctd_bound_m(&self, stable_mctd_m: f64) -> f64 {
        stable_mctd_m * self.mctd_factor + self.mctd_margin_m
    }

    /// Judges the candidate by its figures and the stable version's (of the same route).
    /// Rolls back at once on any ended canary flight that did not complete (a crash, a
    /// failsafe landing, a missed waypoint, a drift, a time-out); once `min_completed`
    /// canary flights completed and the stable version has `min_stable_completed`, promotes
    /// when the candidate's mean MCTD is within the bound, else rolls back.
    pub fn evaluate(&self, candidate: &VersionFigures, stable: &VersionFigures) -> Verdict {
        if candidate.failed() > 0 {
            return Verdict::Decide(
                DecisionKind::RolledBack,
                format!("a canary flight failed ({})", candidate.failures()),
            );
        }
        if candidate.completed < self.min_completed {
            return Verdict::Wait(format!(
                "{} of {} canary flights completed",
                candidate.completed, self.min_completed
            ));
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
                    "{} canary flights completed; mean MCTD {mctd:.3} m ≤ {bound:.3} m (stable {stable_mctd:.3} m × {} + {} m)",
                    candidate.completed, self.mctd_factor, self.mctd_margin_m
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
            match g.evaluate(&figs(0, &[(kind, 1)], Some(3.0)), &stable) {
                Verdict::Decide(DecisionKind::RolledBack, why) => {
                    assert!(why.contains(kind), "{why}")
                }
                v => panic!("{kind}: {v:?}"),
            }
        }
        // Even after K completed ones.
        assert!(matches!(
            g.evaluate(&figs(3, &[("crashed", 1)], Some(0.3)), &stable),
            Verdict::Decide(DecisionKind::RolledBack, _)
        ));
    }

    #[test]
    fn promotion_waits_for_k_flights_and_the_stable_figures_then_applies_the_bound() {
        let g = Gate::default();
        let stable = figs(3, &[], Some(0.4));
        assert!(matches!(
            g.evaluate(&figs(2, &[], Some(0.3)), &stable),
            Verdict::Wait(_)
        ));
        // Too few stable flights to compare with.
        assert!(matches!(
            g.evaluate(&figs(3, &[], Some(0.3)), &figs(2, &[], Some(0.4))),
            Verdict::Wait(_)
        ));
        // Bound: 0.4 × 1.25 + 0.1 = 0.6 m.
        assert!((g.mctd_bound_m(0.4) - 0.6).abs() < 1e-12);
        assert!(matches!(
            g.evaluate(&figs(3, &[], Some(0.6)), &stable),
            Verdict::Decide(DecisionKind::Promoted, _)
        ));
        match g.evaluate(&figs(3, &[], Some(0.61)), &stable) {
            Verdict::Decide(DecisionKind::RolledBack, why) => {
                assert!(why.contains("0.600"), "{why}")
            }
            v => panic!("{v:?}"),
        }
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
