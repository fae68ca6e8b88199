//! One flight as the ground sees it: its samples' sequence numbers (gaps, duplicates, late
//! arrivals), its online MCTD/MWMD against the route, its flown path and the models it ran.

use crate::defaults::{FLIGHT_CLOSE_GRACE, MAX_GAP_RANGES, MAX_SEQ_JUMP};
use crate::report::{FlightReport, ModelSeen, SeqRange};
use nalgebra::Point2;
use skylane_core::wire::{FlightState, ModelStatus, TelemetrySample};
use skylane_core::{Completion, OnlineMetrics, Pose, Route};

/// What [`FlightTracker::push`] did with a sample.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Pushed {
    /// Taken (new, or late filling a gap).
    Taken,
    /// A sequence number already received: ignored.
    Duplicate,
    /// A sequence number more than [`MAX_SEQ_JUMP`] past the next expected one: refused.
    Implausible,
}

/// Only the drone sees a collision or its own landing: takes those from the outcome on its
/// last sample; every other outcome the ground judges from the positions itself.
fn apply_drone_outcome(m: &mut OnlineMetrics, outcome: Option<&Completion>) {
    match outcome {
        Some(Completion::Crashed {
            time_s,
            position,
            object,
        }) => {
            m.crash(*time_s, *position, object.clone());
        }
        Some(Completion::LandedFailsafe { time_s }) => {
            m.landed_failsafe(*time_s);
        }
        _ => {}
    }
}

/// Tracks one flight.
#[derive(Debug, Clone)]
pub struct FlightTracker {
    drone_id: String,
    flight_id: String,
    route: String,
    metrics: Option<OnlineMetrics>,
    /// Next sequence number expected (one past the highest seen).
    next_seq: u64,
    /// Missing sequence numbers below `next_seq`, as sorted disjoint half-open ranges.
    missing: Vec<SeqRange>,
    samples: u64,
    duplicates: u64,
    late: u64,
    path: Vec<[f64; 3]>,
    models: Vec<ModelSeen>,
    state: FlightState,
    last_time_s: f64,
    last_seq: Option<u64>,
    /// The outcome the drone reported on its last sample.
    drone_outcome: Option<Completion>,
    /// The model status of the latest sample.
    model_status: ModelStatus,
    /// The pose of the sample with the highest sequence number (none after a restore: the
    /// saved report keeps positions, not headings).
    last_pose: Option<Pose>,
    /// When the ground first judged the flight over from its positions (its judged outcome
    /// no longer `in_progress`), milliseconds since the Unix epoch.
    judged_unix_ms: Option<u64>,
    /// When the ground closed the flight ([`FlightTracker::note_end`]), milliseconds since
    /// the Unix epoch: from then on it is an ended flight (a row, the gate's figures).
    ended_unix_ms: Option<u64>,
    /// When the ground saw the first sample, ms since the Unix epoch.
    started_unix_ms: Option<u64>,
    /// Path points already checkpointed to the database.
    checkpointed: usize,
    /// Grows with every sample taken or counted (what the database has is compared by it).
    generation: u64,
    /// The generation last checkpointed.
    checkpointed_generation: Option<u64>,
}

impl FlightTracker {
    /// Starts tracking a flight; `route` is `None` when the route file is unknown here (the
    /// flight is still tracked, its metrics are NaN).
    pub fn new(drone_id: &str, flight_id: &str, route_name: &str, route: Option<&Route>) -> Self {
        Self {
            drone_id: drone_id.into(),
            flight_id: flight_id.into(),
            route: route_name.into(),
            metrics: route.map(OnlineMetrics::for_route),
            next_seq: 0,
            missing: Vec::new(),
            samples: 0,
            duplicates: 0,
            late: 0,
            path: Vec::new(),
            models: Vec::new(),
            state: FlightState::Flying,
            last_time_s: 0.0,
            last_seq: None,
            drone_outcome: None,
            model_status: ModelStatus::default(),
            last_pose: None,
            judged_unix_ms: None,
            ended_unix_ms: None,
            started_unix_ms: None,
            checkpointed: 0,
            generation: 0,
            checkpointed_generation: None,
        }
    }

    /// Notes `now_ms` as the flight's start when it has none yet.
    pub fn note_start(&mut self, now_ms: u64) {
        self.started_unix_ms.get_or_insert(now_ms);
    }

    /// The flight's figures (no path) and its path points not yet checkpointed, when
    /// anything changed since the last [`FlightTracker::checkpointed`].
    pub fn checkpoint(&self) -> Option<crate::store::Checkpoint> {
        if self.checkpointed_generation == Some(self.generation) {
            return None;
        }
        Some(crate::store::Checkpoint {
            report: self.report_without_path(false),
            first: self.checkpointed,
            points: self.path_from(self.checkpointed).to_vec(),
        })
    }

    /// Marks the flight checkpointed up to `points` path points, at `generation`.
    pub fn checkpointed(&mut self, points: usize, generation: u64) {
        self.checkpointed = self.checkpointed.max(points);
        self.checkpointed_generation = Some(generation);
    }

    /// The flight's change counter.
    pub fn generation(&self) -> u64 {
        self.generation
    }

    /// The drone.
    pub fn drone_id(&self) -> &str {
        &self.drone_id
    }

    /// Whether the flight has ended as the ground judges it: its route's judge says so, or
    /// (no route file here) the drone reported an outcome.
    pub fn has_ended(&self) -> bool {
        match &self.metrics {
            Some(m) => !matches!(m.completion(), Completion::InProgress),
            None => self.drone_outcome.is_some(),
        }
    }

    /// Closes the flight at `now_ms` when it is over (the first time only):
    /// - the drone's latest sample says so (its final state: the flight's last sample, with
    ///   the drone's own outcome on it), or
    /// - the ground judged a failure from the positions (a drone's claim cannot make a
    ///   failed flight complete, so there is nothing to wait for), or
    /// - the ground judged it completed at least [`FLIGHT_CLOSE_GRACE`] ago and the drone
    ///   never sent its final sample (it went silent, or it is not a skylane drone).
    ///
    /// A flight the ground judged completed stays open until then: a crash the drone claims
    /// on its last sample (a collision only it can see), which may come after the sample
    /// that made the ground judge it completed, is the flight's before anyone reads it as
    /// completed (the rollout gate, the database's row).
    pub fn note_end(&mut self, now_ms: u64) {
        if self.judged_unix_ms.is_none() && self.has_ended() {
            self.judged_unix_ms = Some(now_ms);
        }
        if self.ended_unix_ms.is_some() {
            return;
        }
        let failed = self.has_ended() && !self.judged_completed();
        let grace_over = self
            .judged_unix_ms
            .is_some_and(|j| now_ms.saturating_sub(j) >= FLIGHT_CLOSE_GRACE.as_millis() as u64);
        if self.is_final() || failed || grace_over {
            self.ended_unix_ms = Some(now_ms);
        }
    }

    /// Whether the ground judged the flight over but has not closed it yet (it waits for
    /// the drone's final sample, at most [`FLIGHT_CLOSE_GRACE`]).
    pub fn awaits_close(&self) -> bool {
        self.ended_unix_ms.is_none() && self.has_ended()
    }

    /// Whether the ground's judgement from the positions is `completed`.
    fn judged_completed(&self) -> bool {
        self.metrics
            .as_ref()
            .is_some_and(|m| matches!(m.completion(), Completion::Completed { .. }))
    }

    /// When the ground closed the flight ([`FlightTracker::note_end`]), ms since the Unix
    /// epoch; none while it flies or waits for its final sample.
    pub fn ended_unix_ms(&self) -> Option<u64> {
        self.ended_unix_ms
    }

    /// Whether the drone's latest sample says the flight is over.
    pub fn is_final(&self) -> bool {
        self.state.is_final()
    }

    fn take_from_missing(&mut self, seq: u64) -> bool {
        // Ranges are sorted and disjoint: the one that could hold `seq` is the last that
        // starts at or before it.
        let i = self.missing.partition_point(|r| r.start <= seq);
        let Some(i) = i.checked_sub(1) else {
            return false;
        };
        let r = self.missing[i];
        if seq >= r.end {
            return false;
        }
        let mut repl = Vec::new();
        if r.start < seq {
            repl.push(SeqRange {
                start: r.start,
                end: seq,
            });
        }
        // seq < r.end, so seq + 1 cannot overflow.
        if seq + 1 < r.end {
            repl.push(SeqRange {
                start: seq + 1,
                end: r.end,
            });
        }
        self.missing.splice(i..=i, repl);
        true
    }

    /// Records `[start, end)` as missing, merging into the last gap past [`MAX_GAP_RANGES`].
    fn add_gap(&mut self, start: u64, end: u64) {
        if self.missing.len() >= MAX_GAP_RANGES {
            if let Some(last) = self.missing.last_mut() {
                last.end = end;
                return;
            }
        }
        self.missing.push(SeqRange { start, end });
    }

    /// Takes one sample.
    pub fn push(&mut self, s: &TelemetrySample) -> Pushed {
        // `next_seq` saturates at the largest sequence number: that one, once taken, is a
        // duplicate like any other already seen.
        if s.seq >= self.next_seq && self.last_seq != Some(s.seq) {
            if s.seq - self.next_seq > MAX_SEQ_JUMP {
                return Pushed::Implausible;
            }
            if s.seq > self.next_seq {
                tracing::warn!(drone = %self.drone_id, flight = %self.flight_id, from = self.next_seq, to = s.seq, "telemetry gap");
                self.add_gap(self.next_seq, s.seq);
            }
            // The largest sequence number has no successor: it ends the flight's numbering.
            self.next_seq = s.seq.saturating_add(1);
            self.state = s.state;
            self.last_time_s = s.time_s;
            self.last_seq = Some(s.seq);
            self.last_pose = Some(s.pose);
        } else if self.take_from_missing(s.seq) {
            self.late = self.late.saturating_add(1);
        } else {
            self.duplicates = self.duplicates.saturating_add(1);
            self.generation += 1;
            return Pushed::Duplicate;
        }
        self.samples = self.samples.saturating_add(1);
        self.generation += 1;
        self.record(s);
        Pushed::Taken
    }

    /// The metrics, path and models of a taken sample.
    fn record(&mut self, s: &TelemetrySample) {
        self.path.push([s.pose.x, s.pose.y, s.time_s]);
        if let Some(m) = &mut self.metrics {
            m.push(s.time_s, Point2::new(s.pose.x, s.pose.y));
            apply_drone_outcome(m, s.outcome.as_ref());
        }
        if s.outcome.is_some() {
            self.drone_outcome = s.outcome.clone();
        }
        self.model_status = s.model_status;
        if let Some(sha) = &s.model_sha256 {
            let known = self
                .models
                .last()
                .is_some_and(|m| &m.sha256 == sha && m.version == s.model_version);
            if !known {
                self.models.push(ModelSeen {
                    sha256: sha.clone(),
                    version: s.model_version,
                    first_seq: s.seq,
                    first_time_s: s.time_s,
                });
            }
        }
    }

    /// The sequence numbers missing so far, sorted disjoint half-open ranges.
    pub fn missing(&self) -> &[SeqRange] {
        &self.missing
    }

    /// The next sequence number expected (one past the highest taken).
    pub fn next_seq(&self) -> u64 {
        self.next_seq
    }

    /// Samples taken so far.
    pub fn samples(&self) -> u64 {
        self.samples
    }

    /// The flight's report.
    pub fn report(&self, alive: bool) -> FlightReport {
        self.report_with(alive, true)
    }

    /// The flight's report without its flown path (`path` empty): every figure of
    /// [`FlightTracker::report`], at a cost that does not grow with the flight (the live
    /// view builds it for every flight several times a second).
    pub fn report_without_path(&self, alive: bool) -> FlightReport {
        self.report_with(alive, false)
    }

    fn report_with(&self, alive: bool, path: bool) -> FlightReport {
        let snap = self.metrics.as_ref().map(|m| m.snapshot());
        FlightReport {
            drone_id: self.drone_id.clone(),
            flight_id: self.flight_id.clone(),
            route: self.route.clone(),
            route_known: self.metrics.is_some(),
            samples: self.samples,
            next_seq: self.next_seq,
            last_seq: self.last_seq,
            missing: self.missing.clone(),
            missing_count: self
                .missing
                .iter()
                .fold(0u64, |n, r| n.saturating_add(r.end.saturating_sub(r.start))),
            duplicates: self.duplicates,
            late: self.late,
            state: self.state,
            last_time_s: self.last_time_s,
            mwmd_m: snap.as_ref().map(|s| s.mwmd_m).filter(|v| v.is_finite()),
            mctd_m: snap.as_ref().map(|s| s.mctd_m).filter(|v| v.is_finite()),
            xtd_m: snap.as_ref().map(|s| s.xtd_m).filter(|v| v.is_finite()),
            max_cross_track_m: snap
                .as_ref()
                .map(|s| s.max_cross_track_m)
                .filter(|v| v.is_finite()),
            waypoints_passed: snap.as_ref().map(|s| s.waypoints_passed),
            outcome: snap
                .as_ref()
                .map(|s| s.completion.outcome().to_string())
                .or_else(|| self.drone_outcome.as_ref().map(|c| c.outcome().to_string())),
            completion: snap.map(|s| s.completion),
            drone_outcome: self.drone_outcome.clone(),
            model_status: self.model_status,
            models: self.models.clone(),
            alive,
            path: if path { self.path.clone() } else { Vec::new() },
            ended_unix_ms: self.ended_unix_ms,
            started_unix_ms: self.started_unix_ms,
            log: None,
        }
    }

    /// The latest pose (of the highest sequence number received), if known.
    pub fn last_pose(&self) -> Option<&Pose> {
        self.last_pose.as_ref()
    }

    /// The flown path from index `from` on: `[x, y, time_s]` per sample, in arrival order.
    pub fn path_from(&self, from: usize) -> &[[f64; 3]] {
        self.path.get(from..).unwrap_or(&[])
    }

    /// Samples in the flown path.
    pub fn path_len(&self) -> usize {
        self.path.len()
    }

    /// Rebuilds a tracker from a saved report: the path is replayed in arrival order, so
    /// the metrics come out bit-for-bit as before.
    pub fn restore(r: &FlightReport, route: Option<&Route>) -> Self {
        let mut metrics = route.map(OnlineMetrics::for_route);
        if let Some(m) = &mut metrics {
            for p in &r.path {
                m.push(p[2], Point2::new(p[0], p[1]));
            }
            apply_drone_outcome(m, r.drone_outcome.as_ref());
        }
        Self {
            drone_id: r.drone_id.clone(),
            flight_id: r.flight_id.clone(),
            route: r.route.clone(),
            metrics,
            next_seq: r.next_seq,
            missing: r.missing.clone(),
            samples: r.samples,
            duplicates: r.duplicates,
            late: r.late,
            path: r.path.clone(),
            models: r.models.clone(),
            state: r.state,
            last_time_s: r.last_time_s,
            last_seq: r.last_seq,
            drone_outcome: r.drone_outcome.clone(),
            model_status: r.model_status,
            last_pose: None,
            // Judged again at the next `note_end`: the grace starts over after a restart.
            judged_unix_ms: r.ended_unix_ms,
            ended_unix_ms: r.ended_unix_ms,
            started_unix_ms: r.started_unix_ms,
            checkpointed: r.path.len(),
            generation: 1,
            checkpointed_generation: Some(1),
        }
    }

    /// The route's name.
    pub fn route(&self) -> &str {
        &self.route
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use skylane_core::wire::TELEMETRY_VERSION;
    use skylane_core::{Pose, WorldKind, WorldSpec};

    fn sample(seq: u64, x: f64, y: f64) -> TelemetrySample {
        TelemetrySample {
            format_version: TELEMETRY_VERSION,
            drone_id: "d1".into(),
            flight_id: "f1".into(),
            route: "r".into(),
            seq,
            time_s: seq as f64 * 0.25,
            pose: Pose::new(x, y, 5.0, 0.0),
            last_command_rad: None,
            model_sha256: Some("aa".into()),
            model_version: Some(1),
            model_status: Default::default(),
            state: FlightState::Flying,
            outcome: None,
        }
    }

    fn route() -> Route {
        Route::new(
            "r",
            WorldSpec {
                kind: WorldKind::Blocks,
                seed: 1,
            },
            vec![Point2::new(0.0, 0.0), Point2::new(0.0, 10.0)],
        )
        .expect("route")
    }

    #[test]
    fn gaps_duplicates_late_fill_and_metrics() {
        let r = route();
        let mut t = FlightTracker::new("d1", "f1", "r", Some(&r));
        for seq in [0, 1, 2, 6, 7, 2, 4] {
            t.push(&sample(seq, 1.0, seq as f64));
        }
        let rep = t.report(true);
        assert_eq!(
            rep.missing,
            vec![SeqRange { start: 3, end: 4 }, SeqRange { start: 5, end: 6 }]
        );
        assert_eq!(
            (rep.missing_count, rep.duplicates, rep.late, rep.samples),
            (2, 1, 1, 6)
        );
        // Every position is 1 m off the x=0 route: MCTD 1 (one leg: the paper's segment and
        // the nearest leg agree).
        assert!((rep.mctd_m.expect("mctd") - 1.0).abs() < 1e-12);
        assert!((rep.xtd_m.expect("xtd") - 1.0).abs() < 1e-12);
        let batch = skylane_core::mwmd(
            &r.waypoints,
            &rep.path
                .iter()
                .map(|p| Point2::new(p[0], p[1]))
                .collect::<Vec<_>>(),
        )
        .expect("m");
        assert!((rep.mwmd_m.expect("mwmd") - batch).abs() < 1e-12);
        // Restoring gives identical figures and gap state.
        let back = FlightTracker::restore(&rep, Some(&r)).report(true);
        assert_eq!(back.mctd_m.map(f64::to_bits), rep.mctd_m.map(f64::to_bits));
        assert_eq!(back.missing, rep.missing);
    }

    #[test]
    fn a_crash_reported_by_the_drone_is_the_flights_outcome_and_survives_a_restore() {
        let r = route();
        let mut t = FlightTracker::new("d1", "f1", "r", Some(&r));
        t.push(&sample(0, 0.0, 0.0));
        let mut last = sample(1, 0.0, 0.25);
        last.state = FlightState::Crashed;
        last.outcome = Some(Completion::Crashed {
            time_s: 0.2,
            position: [0.0, 0.2, 5.0],
            object: "block 9".into(),
        });
        t.push(&last);
        let rep = t.report(true);
        assert_eq!(rep.outcome.as_deref(), Some("crashed"));
        let back = FlightTracker::restore(&rep, Some(&r)).report(true);
        assert_eq!(back.completion, rep.completion);
        assert!(back
            .completion
            .as_ref()
            .is_some_and(|c| c.describe().contains("block 9")));
    }

    #[test]
    fn first_sample_late_is_a_gap_from_zero() {
        let mut t = FlightTracker::new("d1", "f1", "r", None);
        t.push(&sample(5, 0.0, 0.0));
        let rep = t.report(false);
        assert_eq!(rep.missing, vec![SeqRange { start: 0, end: 5 }]);
        assert!(rep.mctd_m.is_none() && !rep.route_known);
    }

    #[test]
    fn sequence_arithmetic_cannot_overflow_and_absurd_jumps_are_refused() {
        let mut t = FlightTracker::new("d1", "f1", "r", None);
        assert_eq!(t.push(&sample(0, 0.0, 0.0)), Pushed::Taken);
        assert_eq!(
            t.push(&sample(MAX_SEQ_JUMP + 2, 0.0, 0.0)),
            Pushed::Implausible
        );
        assert_eq!(t.push(&sample(MAX_SEQ_JUMP, 0.0, 0.0)), Pushed::Taken);
        let rep = t.report(true);
        assert_eq!(rep.missing_count, MAX_SEQ_JUMP - 1);
        // The very last sequence number: no overflow, and it stays the last.
        let mut u = FlightTracker::new("d1", "f2", "r", None);
        u.next_seq = u64::MAX - 5;
        assert_eq!(u.push(&sample(u64::MAX, 0.0, 0.0)), Pushed::Taken);
        assert_eq!(u.push(&sample(u64::MAX, 0.0, 0.0)), Pushed::Duplicate);
        assert_eq!(u.report(true).next_seq, u64::MAX);
        assert_eq!(u.report(true).missing_count, 5);
    }

    #[test]
    fn gaps_past_the_cap_merge_and_loss_is_never_undercounted() {
        let mut t = FlightTracker::new("d1", "f1", "r", None);
        // Every other sequence number: one gap each.
        for i in 0..(MAX_GAP_RANGES as u64 + 100) {
            t.push(&sample(2 * i, 0.0, 0.0));
        }
        let rep = t.report(true);
        assert_eq!(rep.missing.len(), MAX_GAP_RANGES);
        assert!(
            rep.missing_count >= MAX_GAP_RANGES as u64 + 99,
            "{}",
            rep.missing_count
        );
        // A late sample inside the merged gap fills it (counted late, not duplicate).
        let last = *rep.missing.last().expect("gap");
        assert_eq!(t.push(&sample(last.end - 2, 0.0, 0.0)), Pushed::Taken);
        assert_eq!(t.report(true).late, 1);
    }

    /// Flies the test route out along x = 0 at 0.5 m a sample, past its goal to y = 12 m:
    /// the ground judges it completed once the goal falls behind (y = 10.5 m).
    fn fly_out(t: &mut FlightTracker, now_ms: u64, until_seq: u64) {
        for seq in 0..until_seq {
            let mut s = sample(seq, 0.0, seq as f64 * 0.5);
            s.time_s = seq as f64 * 0.1;
            t.push(&s);
            t.note_end(now_ms);
        }
    }

    #[test]
    fn a_crash_claimed_after_the_ground_judged_completed_is_the_flights_before_it_closes() {
        let r = route();
        let now = 1_000_000;
        let mut t = FlightTracker::new("d1", "f1", "r", Some(&r));
        fly_out(&mut t, now, 24);
        // Judged completed from the positions, but not closed: the drone's final sample (and
        // any claim on it) has not come.
        assert_eq!(t.report(false).outcome.as_deref(), Some("completed"));
        assert!(t.awaits_close() && t.ended_unix_ms().is_none());
        // Its last sample: a crash only the drone saw.
        let mut last = sample(24, 0.0, 12.0);
        last.time_s = 2.4;
        last.state = FlightState::Crashed;
        last.outcome = Some(Completion::Crashed {
            time_s: 2.4,
            position: [0.0, 12.0, 5.0],
            object: "block 3".into(),
        });
        t.push(&last);
        t.note_end(now + 500);
        assert_eq!(t.ended_unix_ms(), Some(now + 500));
        let g = t.report(false).gate_flight().expect("gate flight");
        assert_eq!(g.drone_outcome.as_deref(), Some("crashed"));
        assert_eq!(g.ended_unix_s, (now + 500) / 1000);

        // A drone that goes silent after the judgement: closed once the grace is over.
        let grace = FLIGHT_CLOSE_GRACE.as_millis() as u64;
        let mut u = FlightTracker::new("d1", "f2", "r", Some(&r));
        fly_out(&mut u, now, 24);
        u.note_end(now + grace - 1);
        assert!(u.ended_unix_ms().is_none());
        u.note_end(now + grace);
        assert_eq!(u.ended_unix_ms(), Some(now + grace));
        assert!(!u.awaits_close());

        // A failure judged from the positions closes at once: a claim could not complete it.
        let mut d = FlightTracker::new("d1", "f3", "r", Some(&r));
        d.push(&sample(0, 0.0, 0.0));
        d.push(&sample(1, 100.0, 1.0));
        d.note_end(now);
        assert_eq!(d.report(false).outcome.as_deref(), Some("drifted"));
        assert_eq!(d.ended_unix_ms(), Some(now));
    }
}
