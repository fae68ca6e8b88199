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
//!
//! `skylane demo --flywheel` ([`run_flywheel`]) flies the same machinery with one candidate:
//! model A' (A retrained on the states it flew, one turn of the flywheel) as a canary on half
//! the drones, promoted or rolled back by the gate.

use crate::ground::{query, Ground};
use crate::prepare::{self, Published, Trained};
use crate::{Progress, Settings, ROUTE_NAME};
use anyhow::{bail, Context, Result};
use nix::sys::signal::Signal;
use serde::Serialize;
use skylane_core::rollout::{DecisionKind, DecisionState, RolloutState};
use skylane_fleet::{Event, ProcId};
use skylane_registry::rollout::{self, CanarySpec};
use skylane_telemetry::report::{FleetReport, FlightReport};
use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

/// How long the whole rollout may take before the drones are stopped.
pub const ROLLOUT_LIMIT: Duration = Duration::from_secs(1500);
/// Interval between two looks at the telemetry report and the registry's store.
const POLL: Duration = Duration::from_millis(250);
/// How long a rescan request to the registry waits.
const RESCAN_WAIT: Duration = Duration::from_secs(3);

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
    /// The good candidate (model C, or the flywheel's A') is a canary.
    Good { version: u64 },
    /// The good candidate promoted as `version`: every drone flies it once more.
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

/// Runs `skylane demo --rollout`: steps 1 to 4 (models A, B and C), then the rollout, then
/// the report and `rollout.json`.
pub fn run(s: &Settings, progress: &dyn Progress) -> Result<()> {
    let started = Instant::now();
    let drones = s.drones()?;
    let t = prepare::train(s, progress)?;
    let (poor, good) = prepare::train_rollout_models(s, &t, progress)?;
    prepare::note_trained(&t, progress);
    let p = prepare::publish(s, &t, drones, progress)?;
    progress.step(
        5,
        &format!(
            "a canary rollout on {} drones: model A stable; B (poor) then C (good) as canaries, gated on live flights",
            p.fleet.drones.len()
        ),
    );
    let candidates = Candidates {
        poor: Some(&poor),
        good: &good,
        good_what: "model C (trained like A, a fifth more epochs)",
    };
    fly_and_report(s, &t, &p, candidates, started, progress)
}

/// Runs `skylane demo --flywheel`: steps 1 to 3 (model A), one turn of the flywheel (model
/// A', A retrained on its own flights), step 4, then A' as a canary on half the drones, the
/// gate's decision, the report and `rollout.json`. Either decision is the scenario's result:
/// the gate, not the demo, says whether the flywheel's model is better.
pub fn run_flywheel(s: &Settings, progress: &dyn Progress) -> Result<()> {
    let started = Instant::now();
    let drones = s.drones()?;
    let t = prepare::train(s, progress)?;
    prepare::note_trained(&t, progress);
    let turned = prepare::turn_flywheel(&t, progress)?;
    let p = prepare::publish(s, &t, drones, progress)?;
    progress.step(
        5,
        &format!(
            "the flywheel's model on {} drones: model A stable; A' (A retrained on its own flights) as a canary, gated on live flights",
            p.fleet.drones.len()
        ),
    );
    let candidates = Candidates {
        poor: None,
        good: &turned,
        good_what: "model A' (A retrained on the states it flew, the flywheel's turn)",
    };
    fly_and_report(s, &t, &p, candidates, started, progress)
}

/// Step 5 on the ground `p` describes, then step 6: the report and `rollout.json`.
fn fly_and_report(
    s: &Settings,
    t: &Trained,
    p: &Published,
    candidates: Candidates,
    started: Instant,
    progress: &dyn Progress,
) -> Result<()> {
    let mut ground = Ground::start(&p.fleet, &t.dirs.certs, &t.dirs.work, p.live, progress)?;
    let flights_dir = t.dirs.work.join("flights");
    std::fs::create_dir_all(&flights_dir)?;
    let plan = Plan {
        s,
        p,
        flights_dir: &flights_dir,
        candidates,
    };
    let (report, summary) = Flying::new(&plan).fly(&mut ground)?;
    let summary_file = write_summary(&t.dirs.work, &summary)?;
    progress.step(6, "the fleet report");
    ground.stop();
    let Some(report) = report else {
        bail!(
            "the telemetry service did not answer; its saved state is in {}",
            p.fleet.telemetry.state_dir.display()
        );
    };
    print_outcome(&report, t, &summary, &summary_file, started)
}

/// Prints the fleet report, the decisions, the rollback's timing and where the files are.
fn print_outcome(
    report: &FleetReport,
    t: &Trained,
    summary: &RolloutSummary,
    summary_file: &Path,
    started: Instant,
) -> Result<()> {
    print!("{}", report.to_text());
    let w = skylane_telemetry::report::write_report(
        report,
        &t.dirs.work.join("report"),
        &t.dirs.routes,
    )?;
    println!();
    for d in &summary.decisions {
        println!("decision: {}", skylane_telemetry::report::decision_line(d));
    }
    let r = &summary.rollback;
    if let (Some(f), Some(d)) = (&r.flight, r.end_to_decision_s) {
        println!(
            "rollback: the failing canary flight {f} ended → decision {d:.2} s → its drone flying the stable model {} (polled every {:.2} s)",
            r.end_to_drone_s
                .map_or("not seen".into(), |s| format!("{s:.2} s")),
            r.resolution_s
        );
    }
    match &summary.stopped_because {
        None if summary.finished => println!(
            "the rollout ran to its end in {:.0} s ({:.0} s in all)",
            summary.fly_s,
            started.elapsed().as_secs_f64()
        ),
        why => println!(
            "the rollout did not run to its end: {}",
            why.as_deref().unwrap_or("stopped")
        ),
    }
    println!(
        "rollout: {}; report: {} and {}",
        summary_file.display(),
        w.json.display(),
        w.markdown.display()
    );
    if !summary.finished {
        bail!(
            "the rollout scenario did not finish (see {})",
            summary_file.display()
        );
    }
    Ok(())
}

/// What the rollout flies with.
struct Plan<'a> {
    s: &'a Settings,
    p: &'a Published,
    flights_dir: &'a Path,
    candidates: Candidates<'a>,
}

/// The canaries, in the order they go out.
struct Candidates<'a> {
    /// Model B (poor), rolled back on its first failed flight; `None` (the flywheel's
    /// scenario): only the one candidate below.
    poor: Option<&'a Path>,
    /// The candidate that goes out on half the drones: model C, or the flywheel's A'.
    good: &'a Path,
    /// What that candidate is, for the lines printed.
    good_what: &'a str,
}

/// Publishes `model` as a canary of the demo's route on the drones `spec` chooses, and
/// asks the registry to rescan; returns its version and its drones.
fn publish_canary(
    p: &Published,
    model: &Path,
    spec: CanarySpec,
    ground: &Ground,
) -> Result<(u64, Vec<String>)> {
    let (_, chosen) = rollout::choose_fleet_drones(&p.fleet, ROUTE_NAME, model, spec)?;
    let b = p.store.publish_canary(
        ROUTE_NAME,
        model,
        &p.signer,
        p.fleet.registry.chunk_size,
        skylane_registry::defaults::MANIFEST_EXPIRY,
        &chosen,
    )?;
    let _ = ground
        .rt
        .block_on(skylane_registry::service::request_rescan(
            &ground.session,
            RESCAN_WAIT,
        ));
    Ok((b.version, chosen))
}

/// The rollout as it flies: each drone flies its route again and again (its processes per
/// flight) while the phases move on as the report and the registry's store tell.
struct Flying<'a> {
    plan: &'a Plan<'a>,
    t0: Instant,
    drones: Vec<String>,
    flights_of: Vec<usize>,
    running: Vec<Option<ProcId>>,
    /// Drones done flying (their flight on the promoted version ended): not started again.
    retired: Vec<bool>,
    phase: Phase,
    summary: RolloutSummary,
    printed_decisions: BTreeSet<u64>,
    seen_ended: BTreeSet<(String, String)>,
    /// When the first failing canary flight was seen ended, its drone and flight.
    failing_end: Option<(f64, String, String)>,
    rolled_back_to: Option<u64>,
    stopping: bool,
}

impl<'a> Flying<'a> {
    fn new(plan: &'a Plan<'a>) -> Self {
        let drones: Vec<String> = plan.p.fleet.drones.iter().map(|d| d.id.clone()).collect();
        let n = drones.len();
        Flying {
            plan,
            t0: Instant::now(),
            drones,
            flights_of: vec![0; n],
            running: vec![None; n],
            retired: vec![false; n],
            phase: Phase::Stable,
            summary: RolloutSummary {
                route: ROUTE_NAME.into(),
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
            },
            printed_decisions: BTreeSet::new(),
            seen_ended: BTreeSet::new(),
            failing_end: None,
            rolled_back_to: None,
            stopping: false,
        }
    }

    fn secs(&self) -> f64 {
        self.t0.elapsed().as_secs_f64()
    }

    /// Starts drone `i`'s next flight (each drone keeps its own start).
    fn start(&mut self, ground: &mut Ground, i: usize) -> Result<()> {
        self.flights_of[i] += 1;
        let log = self
            .plan
            .flights_dir
            .join(format!("{}-{:02}.mcap", self.drones[i], self.flights_of[i]));
        let size = (self.plan.s.width, self.plan.s.height);
        let p = self.plan.p;
        self.running[i] = Some(ground.start_drone(&p.fleet_file, &p.fleet, i, size, &log)?);
        Ok(())
    }

    /// The registry's rollout state of the route, as far as its decisions are carried out.
    fn rollout_state(&self) -> Option<RolloutState> {
        let p = self.plan.p;
        let verifier = skylane_registry::verify::Verifier::of(&p.signer);
        rollout::state(&p.store, ROUTE_NAME, "", &verifier).ok()
    }

    /// Flies the scenario; returns the last report and the summary.
    fn fly(mut self, ground: &mut Ground) -> Result<(Option<FleetReport>, RolloutSummary)> {
        for i in 0..self.drones.len() {
            self.start(ground, i)?;
        }
        let mut report: Option<FleetReport> = None;
        let mut last_poll = Instant::now() - POLL;
        loop {
            self.restart_ended(ground)?;
            if self.stopping {
                if self.running.iter().all(Option::is_none) {
                    break;
                }
                continue;
            }
            if last_poll.elapsed() < POLL {
                continue;
            }
            last_poll = Instant::now();
            let rep = self.poll(ground)?;
            if rep.is_some() {
                report = rep;
            }
        }
        self.summary.fly_s = self.secs();
        self.summary.decisions = self
            .rollout_state()
            .map(|s| s.decisions)
            .unwrap_or_default();
        // The last samples are on their way: a last report.
        std::thread::sleep(Duration::from_secs(1));
        if let Some(r) = query(&ground.rt, &ground.session) {
            report = Some(r);
        }
        Ok((report, self.summary))
    }

    /// Starts the next flight of every drone whose flight ended (unless retired or stopping).
    fn restart_ended(&mut self, ground: &mut Ground) -> Result<()> {
        for e in ground.sup.wait_events(Duration::from_millis(50)) {
            if let Event::Exited { id, .. } = e {
                if let Some(i) = self.running.iter().position(|r| *r == Some(id)) {
                    self.running[i] = None;
                    if !self.stopping && !self.retired[i] {
                        self.start(ground, i)?;
                    }
                }
            }
        }
        Ok(())
    }

    /// One look at the report and the store: canary flights, decisions, the next phase.
    fn poll(&mut self, ground: &mut Ground) -> Result<Option<FleetReport>> {
        if self.t0.elapsed() > ROLLOUT_LIMIT {
            self.summary.stopped_because = Some(format!(
                "the time limit ({} s) ran out in phase {:?}",
                ROLLOUT_LIMIT.as_secs(),
                self.phase
            ));
            println!("  the rollout ran out of time: stopping the drones");
            self.stopping = true;
        }
        let rep = ground
            .rt
            .block_on(skylane_telemetry::service::query_report(
                &ground.session,
                Duration::from_secs(2),
            ))
            .ok()
            .flatten();
        // A decision counts once it is carried out (its record is written first, then the
        // version that carries it out).
        let state = self.rollout_state().map(|mut st| {
            st.decisions.retain(|d| d.applied_version.is_some());
            st
        });
        if let Some(rep) = &rep {
            self.note_canary_flights(rep);
            self.note_rollback_reached(rep);
        }
        if let Some(st) = &state {
            self.note_decisions(st);
        }
        self.advance(ground, rep.as_ref(), state.as_ref())?;
        if self.stopping {
            let ids: Vec<ProcId> = self.running.iter().flatten().copied().collect();
            ground
                .sup
                .stop_ids_blocking(&ids, Signal::SIGTERM, Duration::from_secs(10));
            self.running.fill(None);
        }
        Ok(rep)
    }

    /// Canary flights, as they end.
    fn note_canary_flights(&mut self, rep: &FleetReport) {
        for f in rep.flights.iter().filter(|f| ended(f)) {
            let key = (f.drone_id.clone(), f.flight_id.clone());
            if !self.seen_ended.insert(key) {
                continue;
            }
            let Some(v) = version_of(f) else { continue };
            if !self.summary.canary_drones.contains_key(&v) {
                continue;
            }
            let outcome = f.outcome.clone().unwrap_or_default();
            println!(
                "  canary flight {}/{} on v{v}: {outcome}, MCTD {}",
                f.drone_id,
                f.flight_id,
                f.mctd_m.map_or("-".into(), |m| format!("{m:.3} m"))
            );
            if outcome != "completed" && self.failing_end.is_none() {
                self.failing_end = Some((self.secs(), f.drone_id.clone(), f.flight_id.clone()));
                self.summary.rollback.flight = Some(format!("{}/{}", f.drone_id, f.flight_id));
            }
            let seen_ended_s = self.secs();
            self.summary.canary_flights.push(CanaryFlight {
                drone_id: f.drone_id.clone(),
                flight_id: f.flight_id.clone(),
                version: v,
                outcome,
                mctd_m: f.mctd_m,
                seen_ended_s,
            });
        }
    }

    /// The rollback reaching the failing canary's drone.
    fn note_rollback_reached(&mut self, rep: &FleetReport) {
        if let (Some((t_end, drone, _)), Some(to), None) = (
            &self.failing_end,
            self.rolled_back_to,
            self.summary.rollback.end_to_drone_s,
        ) {
            let reached = rep
                .flights
                .iter()
                .any(|f| &f.drone_id == drone && f.models.iter().any(|m| m.version == Some(to)));
            if reached {
                self.summary.rollback.end_to_drone_s = Some(self.secs() - t_end);
            }
        }
    }

    /// Prints each decision once, as it is carried out.
    fn note_decisions(&mut self, st: &RolloutState) {
        for d in &st.decisions {
            if !self.printed_decisions.insert(d.candidate_version) {
                continue;
            }
            print_decision(d);
            if d.decision == DecisionKind::RolledBack {
                self.rolled_back_to = d.applied_version;
                if let Some((t_end, _, _)) = &self.failing_end {
                    self.summary.rollback.end_to_decision_s = Some(self.secs() - t_end);
                }
            }
        }
    }

    /// Moves the scenario to its next phase when the report and the store say so.
    fn advance(
        &mut self,
        ground: &Ground,
        rep: Option<&FleetReport>,
        state: Option<&RolloutState>,
    ) -> Result<()> {
        match (self.phase, rep, state) {
            (Phase::Stable, Some(rep), Some(st)) => self.after_stable(ground, rep, st),
            (Phase::Poor { version }, Some(rep), Some(st)) => {
                self.after_poor(ground, rep, st, version)
            }
            (Phase::Good { version }, _, Some(st)) => {
                self.after_good(st, version);
                Ok(())
            }
            (Phase::Promoted { version }, Some(rep), _) => {
                self.after_promoted(rep, version);
                Ok(())
            }
            _ => Ok(()),
        }
    }

    /// Every drone flew the stable version: model B goes out as a canary on one drone.
    fn after_stable(
        &mut self,
        ground: &Ground,
        rep: &FleetReport,
        st: &RolloutState,
    ) -> Result<()> {
        let stable = st.stable_version.unwrap_or(0);
        let done = self.drones.iter().all(|d| {
            rep.flights.iter().any(|f| {
                &f.drone_id == d
                    && ended(f)
                    && f.outcome.as_deref() == Some("completed")
                    && version_of(f) == Some(stable)
            })
        });
        if !done {
            return Ok(());
        }
        match self.plan.candidates.poor {
            Some(poor) => {
                let (v, chosen) = publish_canary(self.plan.p, poor, CanarySpec::Count(1), ground)?;
                println!(
                    "  every drone flew v{stable}; publishing model B (poor: one epoch on two envelope paths) as canary v{v} on {}",
                    chosen.join(", ")
                );
                self.summary.canary_drones.insert(v, chosen);
                self.phase = Phase::Poor { version: v };
            }
            None => self.publish_good(ground, &format!("every drone flew v{stable}; "))?,
        }
        Ok(())
    }

    /// The good candidate goes out as a canary on half the drones; the line printed starts
    /// with `lead`.
    fn publish_good(&mut self, ground: &Ground, lead: &str) -> Result<()> {
        let c = &self.plan.candidates;
        let (v, chosen) = publish_canary(self.plan.p, c.good, CanarySpec::Percent(50.0), ground)?;
        println!(
            "  {lead}publishing {} as canary v{v} on 50% of the drones: {}",
            c.good_what,
            chosen.join(", ")
        );
        self.summary.canary_drones.insert(v, chosen);
        self.phase = Phase::Good { version: v };
        Ok(())
    }

    /// B was decided: once its drones are back on stable, model C goes out on half of them.
    fn after_poor(
        &mut self,
        ground: &Ground,
        rep: &FleetReport,
        st: &RolloutState,
        version: u64,
    ) -> Result<()> {
        let Some(d) = st.decisions.iter().find(|d| d.candidate_version == version) else {
            return Ok(());
        };
        if d.decision == DecisionKind::Promoted {
            self.summary.stopped_because =
                Some(format!("the poor model B (v{version}) was promoted"));
        }
        // After a rollback, B's canary drones first complete a flight on the version it
        // published: the next canary must not overtake it.
        let back_on_stable = d.decision != DecisionKind::RolledBack
            || self.summary.canary_drones.get(&version).is_none_or(|ds| {
                ds.iter()
                    .all(|drone| completed_a_flight_from(rep, drone, d.applied_version))
            });
        if back_on_stable {
            self.publish_good(ground, "")?;
        }
        Ok(())
    }

    /// The good candidate was decided: promoted, every drone flies it once more; rolled
    /// back, the end (for model C a failure of the scenario; for the flywheel's A' the
    /// gate's answer).
    fn after_good(&mut self, st: &RolloutState, version: u64) {
        let Some(d) = st.decisions.iter().find(|d| d.candidate_version == version) else {
            return;
        };
        let what = self.plan.candidates.good_what;
        match (d.decision, d.applied_version) {
            (DecisionKind::Promoted, Some(v)) => {
                println!("  every drone now flies v{v} ({what}): one more flight each");
                self.phase = Phase::Promoted { version: v };
            }
            _ if self.plan.candidates.poor.is_none() => {
                println!("  the gate rolled back {what}: every drone stays on the stable model");
                self.summary.finished = true;
                self.stopping = true;
            }
            _ => {
                self.summary.stopped_because =
                    Some(format!("the good model C (v{version}) was rolled back"));
                self.stopping = true;
            }
        }
    }

    /// Each drone retires once a flight on the promoted version ended; then the end.
    fn after_promoted(&mut self, rep: &FleetReport, version: u64) {
        for (i, d) in self.drones.iter().enumerate() {
            self.retired[i] |= rep
                .flights
                .iter()
                .any(|f| &f.drone_id == d && ended(f) && version_of(f) == Some(version));
        }
        if self.retired.iter().all(|r| *r) && self.running.iter().all(Option::is_none) {
            self.summary.finished = self.summary.stopped_because.is_none();
            self.stopping = true;
        }
    }
}

/// Writes `rollout.json` into `work`.
pub fn write_summary(work: &Path, s: &RolloutSummary) -> Result<PathBuf> {
    let p = work.join("rollout.json");
    std::fs::write(&p, serde_json::to_vec_pretty(s)?)
        .with_context(|| format!("writing {}", p.display()))?;
    Ok(p)
}
