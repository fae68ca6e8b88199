//! Tests of the service's aggregator, answers and state file.

use super::*;
use crate::defaults::MAX_DRONES;
use crate::defaults::MAX_LIVE_FLIGHTS_PER_DRONE;
use crate::defaults::MAX_RESEND_ASKS;
use crate::defaults::RESEND_FRESH;
use crate::defaults::RESEND_RETRY;
use skylane_core::rollout::GateFlightsReply;
use skylane_core::rollout::GateQuery;
use skylane_core::rollout::RolloutState;
use skylane_core::rollout::VersionFiguresReply;
use skylane_core::rollout::GATE_QUERY_VERSION;
use skylane_core::rollout::ROLLOUT_VERSION;
use skylane_core::wire::FlightState;
use skylane_core::wire::TelemetrySample;
use skylane_core::wire::TELEMETRY_VERSION;
use skylane_core::Pose;
use skylane_core::Route;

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
fn the_rollout_queryable_answers_gate_queries_and_payloadless_ones_as_before() {
    let tmp = tempfile::tempdir().expect("tmp");
    let mut a = Aggregator::new(tmp.path());
    for (drone, flight, crash) in [("d1", "f1", true), ("d2", "f1", false)] {
        for seq in 0..3 {
            let mut s = sample(drone, flight, seq, TELEMETRY_VERSION);
            s.model_sha256 = Some("ab".repeat(32));
            s.model_version = Some(2);
            if crash && seq == 2 {
                s.state = FlightState::Crashed;
                s.outcome = Some(skylane_core::Completion::Crashed {
                    time_s: 2.0,
                    position: [0.0, 2.0, 5.0],
                    object: "ground".into(),
                });
            }
            a.ingest(&s).expect("ingest");
        }
    }
    let q = GateQuery {
        format_version: GATE_QUERY_VERSION,
        route: "nowhere".into(),
        sha256s: vec!["ab".repeat(32)],
        drones: Vec::new(),
        since_unix_s: 0,
    };
    let json = rollout_answer(&a, Some(&serde_json::to_vec(&q).expect("json"))).expect("answer");
    let r: GateFlightsReply = serde_json::from_str(&json).expect("reply");
    // Only the ended flight (d2's still flies); the drone's own claim is kept apart.
    assert_eq!(r.flights.len(), 1, "{r:?}");
    let f = &r.flights[0];
    assert_eq!((f.drone_id.as_str(), f.version, f.samples), ("d1", 2, 3));
    assert_eq!(f.drone_outcome.as_deref(), Some("crashed"));
    assert!(f.ended_unix_s > 0);
    // No payload: the figures as before.
    let old: VersionFiguresReply =
        serde_json::from_str(&rollout_answer(&a, None).expect("figures")).expect("figures");
    assert_eq!(old.format_version, ROLLOUT_VERSION);
    // Garbage and other versions are refused.
    assert!(rollout_answer(&a, Some(b"{")).is_err());
    let q9 = GateQuery {
        format_version: 9,
        ..q
    };
    assert!(rollout_answer(&a, Some(&serde_json::to_vec(&q9).expect("json"))).is_err());
}

#[test]
fn a_crash_claimed_on_the_last_sample_of_a_route_flown_out_never_counts_as_completed() {
    use skylane_core::{Completion, WorldKind, WorldSpec};
    let tmp = tempfile::tempdir().expect("tmp");
    let route = Route::new(
        "r",
        WorldSpec {
            kind: WorldKind::Blocks,
            seed: 1,
        },
        vec![
            nalgebra::Point2::new(0.0, 0.0),
            nalgebra::Point2::new(0.0, 10.0),
        ],
    )
    .expect("route");
    std::fs::write(tmp.path().join("r.toml"), route.to_toml()).expect("route file");
    let mut a = Aggregator::new(tmp.path());
    let sha = "cd".repeat(32);
    let at = |flight: &str, seq: u64| {
        let mut s = sample("d1", flight, seq, TELEMETRY_VERSION);
        s.route = "r".into();
        s.pose = Pose::new(0.0, seq as f64 * 0.5, 5.0, 0.0);
        s.time_s = seq as f64 * 0.1;
        s.model_sha256 = Some(sha.clone());
        s.model_version = Some(2);
        s
    };
    // Both fly the route out: the ground judges each completed from the positions.
    for flight in ["crashes", "silent"] {
        for seq in 0..24 {
            a.ingest(&at(flight, seq)).expect("ingest");
        }
    }
    let q = GateQuery {
        format_version: GATE_QUERY_VERSION,
        route: "r".into(),
        sha256s: vec![sha.clone()],
        drones: Vec::new(),
        since_unix_s: 0,
    };
    let judged = a.report();
    assert!(judged
        .flights
        .iter()
        .all(|f| f.outcome.as_deref() == Some("completed") && f.ended_unix_ms.is_none()));
    // Judged, not closed: the gate sees nothing ended, the database gets no row yet.
    assert!(a.gate_flights_in_memory(&q).is_empty());
    let due = a.due(unix_ms());
    assert!(due.rows.is_empty(), "{:?}", due.rows);
    assert_eq!(due.checkpoints.len(), 2);
    a.mark_written(&due);
    // The drone's last sample claims a crash: the flight closes with the claim on it.
    let mut last = at("crashes", 24);
    last.state = FlightState::Crashed;
    last.outcome = Some(Completion::Crashed {
        time_s: last.time_s,
        position: [0.0, 12.0, 5.0],
        object: "block 1".into(),
    });
    a.ingest(&last).expect("ingest");
    let g = a.gate_flights_in_memory(&q);
    assert_eq!(g.len(), 1, "{g:?}");
    assert_eq!(g[0].flight_id, "crashes");
    assert_eq!(g[0].drone_outcome.as_deref(), Some("crashed"));
    let due = a.due(unix_ms());
    assert_eq!(due.rows.len(), 1);
    assert_eq!(
        due.rows[0].0.drone_outcome.as_ref().map(|c| c.outcome()),
        Some("crashed")
    );
    a.mark_written(&due);
    // The silent one closes only once its grace is over (the service checks each second).
    let grace = crate::defaults::FLIGHT_CLOSE_GRACE.as_millis() as u64;
    assert_eq!(a.close_waiting(unix_ms()), 0);
    assert_eq!(a.close_waiting(unix_ms() + grace), 1);
    let g = a.gate_flights_in_memory(&q);
    assert_eq!(g.len(), 2);
    assert!(g
        .iter()
        .any(|f| f.flight_id == "silent" && f.drone_outcome.is_none()));
    assert_eq!(a.due(unix_ms()).rows.len(), 1);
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
        refused_records: 0,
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
    // Resume from a report (an older version's JSON state).
    let mut b = Aggregator::new(tmp.path());
    b.restore(&r);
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
    // Flights in progress per drone.
    for i in 0..MAX_LIVE_FLIGHTS_PER_DRONE + 3 {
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
fn no_lifetime_cap_ended_flights_leave_memory_and_the_flight_rate_throttles_not_cuts_off() {
    let tmp = tempfile::tempdir().expect("tmp");
    let limits = RateLimits {
        flights_per_hour: 3600.0 * 1000.0,
        flight_burst: 1000.0,
        ..Default::default()
    };
    let mut a = Aggregator::new(tmp.path()).with_limits(limits);
    // 300 flights, more than the old lifetime cap of 256, each ended and written.
    for i in 0..300 {
        let f = format!("f{i}");
        let mut s = sample("d1", &f, 0, TELEMETRY_VERSION);
        s.state = FlightState::Done;
        a.ingest(&s).expect("ingest");
        let due = a.due(unix_ms());
        assert_eq!(due.rows.len(), 1, "flight {i} due");
        a.mark_written(&due);
        assert_eq!(a.evict(unix_ms() + 1, 0), 1);
    }
    assert_eq!(a.flights().count(), 0);
    assert_eq!(a.report().dropped.total(), 0);
    // A late sample of an evicted flight is not a new flight.
    assert!(a.ingest(&sample("d1", "f7", 1, TELEMETRY_VERSION)).is_err());
    assert_eq!(a.report().dropped.after_end, 1);
    // At the default rate: the burst, then throttled and counted, never cut off for good.
    let mut b = Aggregator::new(tmp.path());
    let mut ok = 0;
    for i in 0..30 {
        let mut s = sample("d2", &format!("g{i}"), 0, TELEMETRY_VERSION);
        s.state = FlightState::Done;
        if b.ingest(&s).is_ok() {
            ok += 1;
        }
        let due = b.due(unix_ms());
        b.mark_written(&due);
        b.evict(unix_ms() + 1, 0);
    }
    assert_eq!(ok, crate::defaults::FLIGHT_BURST_PER_DRONE as usize);
    let r = b.report();
    assert_eq!(r.dropped.throttled, 30 - ok as u64);
    assert_eq!(r.throttled.get("d2").copied(), Some(30 - ok as u64));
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
