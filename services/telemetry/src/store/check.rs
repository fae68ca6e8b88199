//! A check of the batched checkpoints that both engines run (the SQLite unit test, the
//! PostgreSQL e2e test `tests/flight_history_pg.rs`).

use super::{Checkpoint, DbSpec, Store, Val};
use crate::report::FlightReport;

/// Writes checkpoints of `n` flights in progress of one drone in one [`Store::write`] (the
/// first flight named twice, its second checkpoint a longer path), then a second chunk
/// for each, and checks that [`Store::in_progress`] gives back every flight once with its
/// whole path; removes what it wrote. A check both engines run (the SQLite unit test, the
/// PostgreSQL e2e test); an error says what differed.
pub fn checkpoint_batch_round_trip(spec: &DbSpec, n: usize) -> Result<(), String> {
    use skylane_core::wire::FlightState;
    let mut st = Store::open(spec, true).map_err(|e| e.to_string())?;
    let shard = "checkpoint-batch-check";
    let report = |i: usize| FlightReport {
        drone_id: "batch-drone".into(),
        flight_id: format!("f{i:06}"),
        route: "r".into(),
        route_known: false,
        samples: 2,
        next_seq: 2,
        last_seq: Some(1),
        missing: Vec::new(),
        missing_count: 0,
        duplicates: 0,
        late: 0,
        state: FlightState::Flying,
        last_time_s: 0.5,
        mwmd_m: None,
        mctd_m: None,
        xtd_m: None,
        max_cross_track_m: None,
        waypoints_passed: None,
        outcome: None,
        completion: None,
        drone_outcome: None,
        model_status: Default::default(),
        models: Vec::new(),
        alive: true,
        path: Vec::new(),
        ended_unix_ms: None,
        started_unix_ms: Some(1_000),
        log: None,
    };
    let point = |i: usize, k: usize| [i as f64, k as f64, 0.5];
    let mut first: Vec<Checkpoint> = (0..n)
        .map(|i| Checkpoint {
            report: report(i),
            first: 0,
            points: vec![point(i, 0)],
        })
        .collect();
    // Flight 0 again in the same write: its last checkpoint wins.
    first.push(Checkpoint {
        report: FlightReport {
            samples: 3,
            ..report(0)
        },
        first: 0,
        points: vec![point(0, 0), point(0, 1)],
    });
    st.write(shard, &[], &first).map_err(|e| e.to_string())?;
    let second: Vec<Checkpoint> = (0..n)
        .map(|i| {
            let at = if i == 0 { 2 } else { 1 };
            Checkpoint {
                report: FlightReport {
                    samples: at as u64 + 1,
                    ..report(i)
                },
                first: at,
                points: vec![point(i, at)],
            }
        })
        .collect();
    st.write(shard, &[], &second).map_err(|e| e.to_string())?;
    let back = st.in_progress(shard).map_err(|e| e.to_string())?;
    let cleanup = |st: &mut Store| {
        st.sql.exec(
            "DELETE FROM in_progress_paths WHERE drone_id = 'batch-drone'",
            &[],
        )?;
        st.sql.exec(
            "DELETE FROM in_progress WHERE shard = $1",
            &[Val::T(Some(shard.into()))],
        )
    };
    cleanup(&mut st)?;
    if back.len() != n {
        return Err(format!(
            "{} flights in progress back, {n} written",
            back.len()
        ));
    }
    for (i, f) in back.iter().enumerate() {
        let len = if i == 0 { 3 } else { 2 };
        let want: Vec<[f64; 3]> = (0..len).map(|k| point(i, k)).collect();
        if f.flight_id != format!("f{i:06}") || f.path != want || f.samples != len as u64 {
            return Err(format!(
                "flight {}: {} samples, path {:?}; expected f{i:06}, {len} samples, path {want:?}",
                f.flight_id, f.samples, f.path
            ));
        }
    }
    Ok(())
}
