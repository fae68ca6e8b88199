//! `skylane demo --rollout`: a canary rollout on the demo's route, flown by real processes.
//!
//! Model A (the demo's FCNN) is the stable version on every drone; each drone flies its
//! route again and again. Once every drone has flown A, model B — valid, signed, but poor
//! (one epoch on two envelope paths) — goes out as a canary on one drone: the registry's
//! rollout controller rolls it back on its first failed flight, and the other drones never
//! load it. Then model C — trained like A, a fifth more epochs — goes out as a canary on half the
//! drones and, after the gate's completed flights, is promoted: every drone flies it. Each
//! decision is printed as it is taken (the version, promoted or rolled back, the reason,
//! the figures it used); the run ends with the fleet report (which version every flight
//! flew) and `rollout.json` in the work folder (the decisions, the canary flights, the
//! time from the failing canary flight's end to the rollback reaching its drone).

use anyhow::{Context, Result};
use nix::sys::signal::Signal;
use serde::Serialize;
use skylane_core::rollout::{DecisionKind, DecisionState, RolloutState};
use skylane_fleet::local;
use skylane_fleet::{Event, Output, ProcId, Supervisor};
use skylane_registry::fleet::FleetConfig;
use skylane_registry::rollout::{self, CanarySpec};
use skylane_registry::signing::Signer;
use skylane_registry::Store;
use skylane_telemetry::report::{FleetReport, FlightReport};
use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

/// How long the whole rollout may take before the drones are stopped.
pub const ROLLOUT_LIMIT: Duration = Duration::from_secs(1500);
/// Interval between two looks at the telemetry report and the registry's store.
const POLL: Duration = Duration::from_millis(250);

/// What the rollout flies with.
pub struct RolloutPlan<'a> {
    /// The demo's fleet.
    pub fleet: &'a FleetConfig,
    /// Its file.
    pub fleet_file: &'a Path,
    /// The route.
    pub route: &'a str,
    /// Camera size.
    pub size: (u32, u32),
    /// The skylane executable.
    pub exe: &'a Path,
    /// Flight logs folder (one MCAP per flight).
    pub flights_dir: &'a Path,
    /// Process logs folder.
    pub logs_dir: &'a Path,
    /// The registry's store.
    pub store: &'a Store,
    /// The fleet's signer.
    pub signer: &'a Signer,
    /// Model B (poor) and model C (good).
    pub poor: &'a Path,
    /// Model C.
    pub good: &'a Path,
    /// The lock-step failsafe timeout, milliseconds.
    pub command_timeout_ms: u64,
}

/// A canary flight, as the demo saw it end.
#[derive(Debug, Clone, Serialize)]
pub struct CanaryFlight {
    /// Drone.
    pub drone_id: String,
    /// Flight.
    pub flight_id: String,
    /// Registry version it flew.
    pub version: u64,
    /// Outcome.
    pub outcome: String,
    /// MCTD, metres.
    pub mctd_m: Option<f64>,
    /// Seconds since the rollout started when the demo saw it end.
    pub seen_ended_s: f64,
}

/// The time from the failing canary flight's end to the rollback reaching its drone, as
/// seen from the ground (polled every [`POLL`]).
#[derive(Debug, Clone, Default, Serialize)]
pub struct RollbackTiming {
    /// The failing canary flight.
    pub flight: Option<String>,
    /// Its end seen in telemetry → the decision in the registry's store, seconds.
    pub end_to_decision_s: Option<f64>,
    /// Its end seen in telemetry → the canary drone reporting the rolled-back-to version, seconds
    /// (includes the drone's next take-off: a simulated drone runs its processes per flight).
    pub end_to_drone_s: Option<f64>,
    /// The poll interval, seconds (the resolution of both).
    pub resolution_s: f64,
}

/// What `rollout.json` holds.
#[derive(Debug, Clone, Serialize)]
pub struct RolloutSummary {
    /// The route.
    pub route: String,
    /// Every decision (from the registry's store).
    pub decisions: Vec<DecisionState>,
    /// Canary flights as they ended.
    pub canary_flights: Vec<CanaryFlight>,
    /// Per candidate version, its drones.
    pub canary_drones: BTreeMap<u64, Vec<String>>,
    /// The rollback's timing.
    pub rollback: RollbackTiming,
    /// Whether the scenario ran to its end (else: the time limit or a failure stopped it).
    pub finished: bool,
    /// Why it stopped early, if it did.
    pub stopped_because: Option<String>,
    /// Seconds the flying took.
    pub fly_s: f64,
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum Phase {
    /// Every drone flies model A.
    Stable,
    /// Model B is a canary.
    Poor { version: u64 },
    /// Model C is a canary.
    Good { version: u64 },
    /// Model C promoted as `version`: every drone flies it once more.
    Promoted { version: u64 },
}

fn ended(f: &FlightReport) -> bool {
    f.outcome.as_deref().is_some_and(|o| o != "in_progress")
}

/// Whether `drone` has completed a flight that started on version `v`.
fn completed_a_flight_from(rep: &FleetReport, drone: &str, v: Option<u64>) -> bool {
    rep.flights.iter().any(|f| {
        f.drone_id == drone
            && ended(f)
            && f.outcome.as_deref() == Some("completed")
            && f.models.first().and_then(|m| m.version) == v
    })
}

/// The version a flight counts for, as the telemetry service counts it.
fn version_of(f: &FlightReport) -> Option<u64> {
    f.counted_model().map(|(v, _)| v)
}

fn publish_canary(
    p: &RolloutPlan,
    model: &Path,
    spec: CanarySpec,
    rt: &tokio::runtime::Runtime,
    session: &zenoh::Session,
) -> Result<(u64, Vec<String>)> {
    let drones: Vec<String> = p
        .fleet
        .drones
        .iter()
        .filter(|d| d.route == p.route)
        .map(|d| d.id.clone())
        .collect();
    let m = skylane_registry::store::read_model_dir(model)?;
    let chosen = rollout::choose_drones(p.route, &drones, spec, &m.weights_sha256)?;
    let b = p.store.publish_canary(
        p.route,
        model,
        p.signer,
        p.fleet.registry.chunk_size,
        skylane_registry::defaults::MANIFEST_EXPIRY,
        &chosen,
    )?;
    let _ = rt.block_on(skylane_registry::service::request_rescan(
        session,
        Duration::from_secs(3),
    ));
    Ok((b.version, chosen))
}

fn print_decision(d: &DecisionState) {
    println!("  DECISION {}", skylane_telemetry::report::decision_line(d));
    let line = |what: &str, f: &Option<skylane_core::rollout::VersionFigures>| {
        if let Some(f) = f {
            println!(
                "    {what} v{}: {} ended, {} completed{}, mean MCTD {}, flights {}",
                f.version,
                f.ended,
                f.completed,
                if f.failed() > 0 {
                    format!(", {} failed", f.failed())
                } else {
                    String::new()
                },
                f.mean_mctd_m.map_or("-".into(), |v| format!("{v:.3} m")),
                f.ended_flights.join(" ")
            );
        }
    };
    line("candidate", &d.candidate);
    line("stable", &d.stable);
    println!(
        "    gate: {} completed canary flights, MCTD ≤ stable × {} + {} m",
        d.gate.min_completed, d.gate.mctd_factor, d.gate.mctd_margin_m
    );
}

/// Flies the scenario; returns the last report and the summary.
pub fn fly(
    p: &RolloutPlan,
    sup: &mut Supervisor,
    rt: &tokio::runtime::Runtime,
    session: &zenoh::Session,
) -> Result<(Option<FleetReport>, RolloutSummary)> {
    let t0 = Instant::now();
    let secs = || t0.elapsed().as_secs_f64();
    let drones: Vec<String> = p.fleet.drones.iter().map(|d| d.id.clone()).collect();
    let mut flights_of: Vec<usize> = vec![0; drones.len()];
    let mut running: Vec<Option<ProcId>> = vec![None; drones.len()];
    // Drones done flying (their flight on the promoted version ended): not started again.
    let mut retired: Vec<bool> = vec![false; drones.len()];
    let start = |sup: &mut Supervisor, i: usize, n: usize| -> Result<ProcId> {
        let id = &drones[i];
        let mut spec = local::drone(
            p.fleet_file,
            id,
            p.route,
            p.size,
            &p.flights_dir.join(format!("{id}-{n:02}.mcap")),
            p.exe,
        )
        .args(["--command-timeout-ms", &p.command_timeout_ms.to_string()])
        .stdout(Output::Null)
        .stderr(Output::Append(p.logs_dir.join(format!("{id}.log"))));
        // Each drone keeps its own start: the first on the route, the others displaced.
        if i > 0 {
            spec = spec.args(["--start-seed", &i.to_string()]);
        }
        sup.start(spec).context("starting a drone")
    };
    for i in 0..drones.len() {
        flights_of[i] += 1;
        running[i] = Some(start(sup, i, flights_of[i])?);
    }
    let mut phase = Phase::Stable;
    let mut summary = RolloutSummary {
        route: p.route.into(),
        decisions: Vec::new(),
        canary_flights: Vec::new(),
        canary_drones: BTreeMap::new(),
        rollback: RollbackTiming {
            resolution_s: POLL.as_secs_f64(),
            ..Default::default()
        },
        finished: false,
        stopped_because: None,
        fly_s: 0.0,
    };
    let mut printed_decisions: BTreeSet<u64> = BTreeSet::new();
    let mut seen_ended: BTreeSet<(String, String)> = BTreeSet::new();
    let mut failing_end: Option<(f64, String, String)> = None;
    let mut rolled_back_to: Option<u64> = None;
    let mut report: Option<FleetReport> = None;
    let mut last_poll = Instant::now() - POLL;
    let mut stopping = false;
    loop {
        for e in sup.wait_events(Duration::from_millis(50)) {
            if let Event::Exited { id, .. } = e {
                if let Some(i) = running.iter().position(|r| *r == Some(id)) {
                    running[i] = None;
                    if !stopping && !retired[i] {
                        flights_of[i] += 1;
                        running[i] = Some(start(sup, i, flights_of[i])?);
                    }
                }
            }
        }
        if stopping {
            if running.iter().all(Option::is_none) {
                break;
            }
            continue;
        }
        if last_poll.elapsed() < POLL {
            continue;
        }
        last_poll = Instant::now();
        if t0.elapsed() > ROLLOUT_LIMIT {
            summary.stopped_because = Some(format!(
                "the time limit ({} s) ran out in phase {phase:?}",
                ROLLOUT_LIMIT.as_secs()
            ));
            println!("  the rollout ran out of time: stopping the drones");
            stopping = true;
        }
        let rep = rt
            .block_on(skylane_telemetry::service::query_report(
                session,
                Duration::from_secs(2),
            ))
            .ok()
            .flatten();
        let state: Option<RolloutState> = rollout::state(
            p.store,
            p.route,
            "",
            &skylane_registry::verify::Verifier::of(p.signer),
        )
        .ok();
        if let Some(rep) = &rep {
            // Canary flights, as they end.
            for f in rep.flights.iter().filter(|f| ended(f)) {
                let key = (f.drone_id.clone(), f.flight_id.clone());
                if seen_ended.contains(&key) {
                    continue;
                }
                seen_ended.insert(key);
                let Some(v) = version_of(f) else { continue };
                if !summary.canary_drones.contains_key(&v) {
                    continue;
                }
                let outcome = f.outcome.clone().unwrap_or_default();
                println!(
                    "  canary flight {}/{} on v{v}: {outcome}, MCTD {}",
                    f.drone_id,
                    f.flight_id,
                    f.mctd_m.map_or("-".into(), |m| format!("{m:.3} m"))
                );
                if outcome != "completed" && failing_end.is_none() {
                    failing_end = Some((secs(), f.drone_id.clone(), f.flight_id.clone()));
                    summary.rollback.flight = Some(format!("{}/{}", f.drone_id, f.flight_id));
                }
                summary.canary_flights.push(CanaryFlight {
                    drone_id: f.drone_id.clone(),
                    flight_id: f.flight_id.clone(),
                    version: v,
                    outcome,
                    mctd_m: f.mctd_m,
                    seen_ended_s: secs(),
                });
            }
            // The rollback reaching the failing canary's drone.
            if let (Some((t_end, drone, _)), Some(to), None) = (
                &failing_end,
                rolled_back_to,
                summary.rollback.end_to_drone_s,
            ) {
                let reached = rep.flights.iter().any(|f| {
                    &f.drone_id == drone && f.models.iter().any(|m| m.version == Some(to))
                });
                if reached {
                    summary.rollback.end_to_drone_s = Some(secs() - t_end);
                }
            }
        }
        // A decision counts once it is carried out (its record is written first, then the
        // version that carries it out).
        let state = state.map(|mut st| {
            st.decisions.retain(|d| d.applied_version.is_some());
            st
        });
        if let Some(st) = &state {
            for d in &st.decisions {
                if printed_decisions.insert(d.candidate_version) {
                    print_decision(d);
                    if d.decision == DecisionKind::RolledBack {
                        rolled_back_to = d.applied_version;
                        if let Some((t_end, _, _)) = &failing_end {
                            summary.rollback.end_to_decision_s = Some(secs() - t_end);
                        }
                    }
                }
            }
        }
        match (phase, &rep, &state) {
            (Phase::Stable, Some(rep), Some(st)) => {
                let stable = st.stable_version.unwrap_or(0);
                let done = drones.iter().all(|d| {
                    rep.flights.iter().any(|f| {
                        &f.drone_id == d
                            && ended(f)
                            && f.outcome.as_deref() == Some("completed")
                            && version_of(f) == Some(stable)
                    })
                });
                if done {
                    let (v, chosen) = publish_canary(p, p.poor, CanarySpec::Count(1), rt, session)?;
                    println!(
                        "  every drone flew v{stable}; publishing model B (poor: one epoch on two envelope paths) as canary v{v} on {}",
                        chosen.join(", ")
                    );
                    summary.canary_drones.insert(v, chosen);
                    phase = Phase::Poor { version: v };
                }
            }
            (Phase::Poor { version }, Some(rep), Some(st)) => {
                if let Some(d) = st.decisions.iter().find(|d| d.candidate_version == version) {
                    if d.decision == DecisionKind::Promoted {
                        summary.stopped_because =
                            Some(format!("the poor model B (v{version}) was promoted"));
                    }
                    // After a rollback, B's canary drones first complete a flight on the
                    // version it published: the next canary must not overtake it.
                    let back_on_stable = d.decision != DecisionKind::RolledBack
                        || summary.canary_drones.get(&version).is_none_or(|ds| {
                            ds.iter()
                                .all(|drone| completed_a_flight_from(rep, drone, d.applied_version))
                        });
                    if back_on_stable {
                        let (v, chosen) =
                            publish_canary(p, p.good, CanarySpec::Percent(50.0), rt, session)?;
                        println!(
                            "  publishing model C (trained like A, a fifth more epochs) as canary v{v} on 50% of the drones: {}",
                            chosen.join(", ")
                        );
                        summary.canary_drones.insert(v, chosen);
                        phase = Phase::Good { version: v };
                    }
                }
            }
            (Phase::Good { version }, _, Some(st)) => {
                if let Some(d) = st.decisions.iter().find(|d| d.candidate_version == version) {
                    match (d.decision, d.applied_version) {
                        (DecisionKind::Promoted, Some(v)) => {
                            println!(
                                "  every drone now flies v{v} (model C): one more flight each"
                            );
                            phase = Phase::Promoted { version: v };
                        }
                        _ => {
                            summary.stopped_because =
                                Some(format!("the good model C (v{version}) was rolled back"));
                            stopping = true;
                        }
                    }
                }
            }
            (Phase::Promoted { version }, Some(rep), _) => {
                for (i, d) in drones.iter().enumerate() {
                    retired[i] |= rep
                        .flights
                        .iter()
                        .any(|f| &f.drone_id == d && ended(f) && version_of(f) == Some(version));
                }
                if retired.iter().all(|r| *r) && running.iter().all(Option::is_none) {
                    summary.finished = summary.stopped_because.is_none();
                    stopping = true;
                }
            }
            _ => {}
        }
        if stopping {
            let ids: Vec<ProcId> = running.iter().flatten().copied().collect();
            sup.stop_ids_blocking(&ids, Signal::SIGTERM, Duration::from_secs(10));
            running.fill(None);
        }
        if rep.is_some() {
            report = rep;
        }
    }
    summary.fly_s = secs();
    summary.decisions = rollout::state(
        p.store,
        p.route,
        "",
        &skylane_registry::verify::Verifier::of(p.signer),
    )
    .map(|s| s.decisions)
    .unwrap_or_default();
    // The last samples are on their way: a last report.
    std::thread::sleep(Duration::from_secs(1));
    if let Some(r) = rt
        .block_on(skylane_telemetry::service::query_report(
            session,
            Duration::from_secs(3),
        ))
        .ok()
        .flatten()
    {
        report = Some(r);
    }
    Ok((report, summary))
}

/// Writes `rollout.json` into `work`.
pub fn write_summary(work: &Path, s: &RolloutSummary) -> Result<PathBuf> {
    let p = work.join("rollout.json");
    std::fs::write(&p, serde_json::to_vec_pretty(s)?)
        .with_context(|| format!("writing {}", p.display()))?;
    Ok(p)
}
