//! One fleet report from several telemetry shards' answers: each shard answers the ended
//! flights of the shared database and the flights in its own memory; the union counts
//! every flight once and names the shards that did not answer.

use super::{FleetReport, FlightReport, HistoryStatus, ShardCoverage};
use std::collections::{BTreeMap, BTreeSet};

/// Whether copy `b` of one flight is the better one to keep than `a`: an ended copy over
/// one in progress, then the copy that has seen more samples (a shard's memory may be ahead
/// of the database's row).
fn better(a: &FlightReport, b: &FlightReport) -> bool {
    (b.ended_unix_ms.is_some(), b.samples, b.next_seq)
        > (a.ended_unix_ms.is_some(), a.samples, a.next_seq)
}

/// The history status of several shards: up when every one is, the counts added up, the
/// first error.
fn merge_history(all: Vec<HistoryStatus>) -> Option<HistoryStatus> {
    let mut it = all.into_iter();
    let mut h = it.next()?;
    for o in it {
        h.up &= o.up;
        if h.last_error.is_none() {
            h.last_error = o.last_error;
        }
        h.waiting += o.waiting;
        h.written += o.written;
        h.failed_writes += o.failed_writes;
        h.in_memory += o.in_memory;
    }
    Some(h)
}

/// The union of the reports several telemetry shards answered to one query: every flight
/// once (two copies of one drone's flight: the ended one, else the one with more samples),
/// a drone alive when any shard sees its liveliness, each shard's own counters (rejected,
/// dropped, throttled) added up, each route's rollout once. `expected` names the shards the
/// fleet has (fleet.toml); with the shards each report says the database knows, those that
/// did not answer are listed in [`FleetReport::shards`]. `None` when there is no report.
pub fn merge_shard_reports(reports: Vec<FleetReport>, expected: &[String]) -> Option<FleetReport> {
    if reports.is_empty() {
        return None;
    }
    let mut known: BTreeSet<String> = expected.iter().cloned().collect();
    let mut answered: BTreeSet<String> = BTreeSet::new();
    let mut covered = !expected.is_empty();
    let mut alive: BTreeMap<String, bool> = BTreeMap::new();
    let mut by_key: BTreeMap<(String, String), FlightReport> = BTreeMap::new();
    let (mut rejected, mut dropped) = (0u64, super::Dropped::default());
    let mut throttled: BTreeMap<String, u64> = BTreeMap::new();
    let mut rollouts: BTreeMap<String, skylane_core::rollout::RolloutState> = BTreeMap::new();
    let mut truncated = false;
    let mut storage = None;
    let mut history = Vec::new();
    for r in reports {
        if let Some(c) = r.shards {
            covered = true;
            answered.extend(c.answered);
            known.extend(c.not_answered);
        }
        for d in &r.drones {
            *alive.entry(d.drone_id.clone()).or_insert(false) |= d.alive;
        }
        for f in r.flights {
            let key = (f.drone_id.clone(), f.flight_id.clone());
            match by_key.get(&key) {
                Some(old) if !better(old, &f) => {}
                _ => {
                    by_key.insert(key, f);
                }
            }
        }
        rejected += r.rejected_samples;
        dropped = crate::service::add_dropped(dropped, r.dropped);
        for (d, n) in r.throttled {
            *throttled.entry(d).or_default() += n;
        }
        for ro in r.rollouts {
            rollouts.entry(ro.route.clone()).or_insert(ro);
        }
        truncated |= r.truncated;
        if storage.is_none() {
            storage = r.storage;
        }
        history.extend(r.history);
    }
    let mut flights: Vec<FlightReport> = by_key.into_values().collect();
    for f in &mut flights {
        f.alive = alive.get(&f.drone_id).copied().unwrap_or(false);
    }
    // Ended flights oldest first, then the flights in progress.
    flights.sort_by(|a, b| {
        (
            a.ended_unix_ms.is_none(),
            a.ended_unix_ms,
            &a.drone_id,
            &a.flight_id,
        )
            .cmp(&(
                b.ended_unix_ms.is_none(),
                b.ended_unix_ms,
                &b.drone_id,
                &b.flight_id,
            ))
    });
    let mut out = FleetReport::build(flights, &alive, rejected)
        .with_dropped(dropped)
        .with_rollouts(rollouts.into_values().collect());
    out.throttled = throttled;
    out.truncated = truncated;
    out.storage = storage;
    out.history = merge_history(history);
    if covered {
        out.shards = Some(ShardCoverage {
            not_answered: known.difference(&answered).cloned().collect(),
            answered: answered.into_iter().collect(),
        });
    }
    Some(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn flight(drone: &str, id: &str, samples: u64, ended: Option<u64>) -> FlightReport {
        let mut f: FlightReport = serde_json::from_value(serde_json::json!({
            "drone_id": drone, "flight_id": id, "route": "r", "route_known": false,
            "samples": samples, "next_seq": samples, "last_seq": null, "missing": [],
            "missing_count": 0, "duplicates": 0, "late": 0, "state": "flying",
            "last_time_s": 0.0, "mwmd_m": null, "mctd_m": null, "xtd_m": null,
            "max_cross_track_m": null, "waypoints_passed": null, "outcome": null,
            "completion": null, "drone_outcome": null, "models": [], "alive": false,
            "path": [], "ended_unix_ms": null, "started_unix_ms": null
        }))
        .expect("a flight");
        f.ended_unix_ms = ended;
        if ended.is_some() {
            f.outcome = Some("completed".into());
        }
        f
    }

    fn shard_report(
        name: &str,
        others: &[&str],
        flights: Vec<FlightReport>,
        alive: &[&str],
    ) -> FleetReport {
        let alive: BTreeMap<String, bool> = alive.iter().map(|d| (d.to_string(), true)).collect();
        let mut r = FleetReport::build(flights, &alive, 1);
        r.dropped.oversized = 2;
        r.throttled.insert("east-1".into(), 3);
        r.shards = Some(ShardCoverage {
            answered: vec![name.into()],
            not_answered: others.iter().map(|s| s.to_string()).collect(),
        });
        r.history = Some(HistoryStatus {
            db: "pg".into(),
            up: true,
            written: 4,
            in_memory: 1,
            ..Default::default()
        });
        r
    }

    #[test]
    fn the_union_of_two_shards_counts_each_flight_once_and_names_who_did_not_answer() {
        // Both read the shared database's ended flights; each has its own drone's flight in
        // progress; east's memory holds a flight west read from the database earlier.
        let east = shard_report(
            "east",
            &["west"],
            vec![
                flight("east-1", "a", 10, Some(1_000)),
                flight("west-1", "b", 10, Some(2_000)),
                flight("east-1", "c", 4, None),
            ],
            &["east-1"],
        );
        let west = shard_report(
            "west",
            &["east"],
            vec![
                flight("east-1", "a", 10, Some(1_000)),
                flight("west-1", "b", 7, None),
                flight("west-1", "d", 5, None),
            ],
            &["west-1"],
        );
        let u = merge_shard_reports(vec![east.clone(), west], &[]).expect("union");
        let got: Vec<(&str, &str, u64, bool)> = u
            .flights
            .iter()
            .map(|f| {
                (
                    f.drone_id.as_str(),
                    f.flight_id.as_str(),
                    f.samples,
                    f.alive,
                )
            })
            .collect();
        assert_eq!(
            got,
            [
                ("east-1", "a", 10, true),
                ("west-1", "b", 10, true),
                ("east-1", "c", 4, true),
                ("west-1", "d", 5, true),
            ]
        );
        assert_eq!(u.fleet.flights, 4);
        assert_eq!(u.drones_alive, 2);
        assert_eq!((u.rejected_samples, u.dropped.oversized), (2, 4));
        assert_eq!(u.throttled.get("east-1"), Some(&6));
        let h = u.history.as_ref().expect("history");
        assert_eq!((h.written, h.in_memory, h.up), (8, 2, true));
        assert_eq!(
            u.shards,
            Some(ShardCoverage {
                answered: vec!["east".into(), "west".into()],
                not_answered: Vec::new(),
            })
        );
        // West gone (and a third shard named by fleet.toml): named, east's flights kept.
        let one = merge_shard_reports(vec![east], &["east".into(), "north".into()]).expect("one");
        assert_eq!(one.flights.len(), 3);
        let c = one.shards.as_ref().expect("coverage");
        assert_eq!(c.answered, ["east"]);
        assert_eq!(c.not_answered, ["north", "west"]);
        assert!(one.to_text().contains("NOT answered: north, west"));
        assert!(merge_shard_reports(Vec::new(), &[]).is_none());
    }
}
