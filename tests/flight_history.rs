//! The flight history as real processes on loopback: the telemetry service writing to its
//! database, fed by the `skylane-telemetry simulate` stand-in fleet.
//! - one drone flies 1,000 short flights (lock-step: each flight waits for the ground's
//!   receipt): 1,000 rows in the database and in `skylane fleet report --drone drone-1
//!   --json`; the service's RSS after 1,000 flights within 10 % of its RSS after 100;
//! - python3's sqlite3 module runs the documented 7-day query of docs/flight-history.md:
//!   the same counts as `skylane fleet report --since 7d --trend week`;
//! - SIGKILL of the service in the middle of a stream of flights; the supervisor
//!   (`skylane_fleet::Supervisor`) restarts it; every flight that ended before the kill is
//!   in the report with the same figures, none twice;
//! - a drone flooding its key at 20x the rate: the other drones lose 0 samples, the flood
//!   is throttled and counted.
//! - faults of the database: a full disk mid-run and a read-only one at start (a tmpfs the
//!   test mounts, so it needs root), and a database file another process holds locked: the service stays
//!   up, its report names the database and the error, ended flights wait in memory (never
//!   answered as written), and once the fault is gone every one is written, once.

mod fleet_common;

use fleet_common::*;
use skylane_e2e::{bin, skylane};
use skylane_telemetry::store::{DbSpec, FlightFilter, Store};
use std::path::Path;
use std::process::Command;
use std::time::{Duration, Instant};

/// A telemetry service on `ep` writing to `state/flights.sqlite`, with rates a test fleet
/// flying far faster than real drones fits in.
fn telemetry_cmd(routes: &Path, state: &Path, ep: &str, extra: &[&str]) -> Command {
    let mut c = Command::new(bin("skylane-telemetry"));
    c.args([
        "serve",
        "--listen",
        ep,
        "--checkpoint-ms",
        "100",
        "--ended-linger-ms",
        "200",
        "--http",
        "off",
        "--foxglove",
        "off",
        "--flights-per-hour",
        "10000000",
        "--flight-burst",
        "100000",
        "--sample-rate",
        "100000",
        "--sample-burst",
        "100000",
    ])
    .args(extra)
    .arg("--routes-dir")
    .arg(routes)
    .arg("--state-dir")
    .arg(state);
    c
}

/// `skylane-telemetry simulate` of `drones` flying `flights` flights of `samples` samples.
fn simulate(
    routes: &Path,
    ep: &str,
    ids: &[&str],
    flight: &str,
    flights: u64,
    samples: u64,
    rate_hz: f64,
) -> Command {
    let mut c = Command::new(bin("skylane-telemetry"));
    c.args(["simulate", "--route", "t1", "--flight", flight, "--flights"])
        .arg(flights.to_string())
        .args(["--end-seq", &samples.to_string(), "--finish", "--rate-hz"])
        .arg(rate_hz.to_string())
        .args(["--model-version", "3", "--model-sha256", &"cd".repeat(32)])
        .args([
            "--wait-subscriber-ms",
            "10000",
            "--connect",
            ep,
            "--routes-dir",
        ])
        .arg(routes);
    for id in ids {
        c.args(["--id", id]);
    }
    c
}

fn run_ok(mut c: Command) -> String {
    let out = c.output().expect("run");
    assert!(
        out.status.success(),
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).to_string()
}

/// Ended flights in the database.
fn rows(db: &Path) -> u64 {
    match Store::open(&DbSpec::Sqlite(db.to_path_buf()), false) {
        Ok(mut s) => s.storage().map(|s| s.flights).unwrap_or(0),
        Err(_) => 0,
    }
}

/// Waits until the database holds `n` ended flights.
fn wait_rows(db: &Path, n: u64, limit: Duration) -> u64 {
    let deadline = Instant::now() + limit;
    let mut got = rows(db);
    while got < n && Instant::now() < deadline {
        std::thread::sleep(Duration::from_millis(100));
        got = rows(db);
    }
    got
}

fn rss_kb(pid: u32) -> u64 {
    let s = std::fs::read_to_string(format!("/proc/{pid}/status")).expect("status");
    s.lines()
        .find_map(|l| l.strip_prefix("VmRSS:"))
        .and_then(|v| v.split_whitespace().next())
        .and_then(|v| v.parse().ok())
        .expect("VmRSS")
}

fn report_json(ep: &str, routes: &Path, tmp: &Path, args: &[&str]) -> serde_json::Value {
    let out = skylane()
        .args(["fleet", "report", "--connect", ep])
        .args(args)
        .env("SKYLANE_FLEET_CONFIG", tmp.join("none.toml"))
        .env("SKYLANE_ROUTES_DIR", routes)
        .output()
        .expect("report");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout)
        .unwrap_or_else(|e| panic!("{e}: {}", String::from_utf8_lossy(&out.stdout)))
}

fn python3() -> &'static str {
    let ok = Command::new("python3")
        .args(["-c", "import sqlite3"])
        .output()
        .is_ok_and(|o| o.status.success());
    assert!(ok, "this test needs python3 with its sqlite3 module: run deploy/setup.sh --system (apt-get install python3)");
    "python3"
}

#[test]
fn a_thousand_flights_are_a_thousand_rows_memory_stays_flat_and_sql_agrees_with_the_report() {
    let tmp = tempfile::tempdir().expect("tmp");
    let routes = write_route(tmp.path(), "t1");
    let state = tmp.path().join("state");
    let db = state.join("flights.sqlite");
    let ep = free_endpoint();
    let tel = Proc::start(telemetry_cmd(&routes, &state, &ep, &[]), false);
    let pid = tel.child.id();
    // 5 samples per flight at 500 Hz: 10 ms of flight, then the receipt.
    run_ok(simulate(&routes, &ep, &["drone-1"], "a", 100, 5, 500.0));
    assert_eq!(wait_rows(&db, 100, Duration::from_secs(20)), 100);
    // Every ended flight left memory (the linger is 200 ms).
    std::thread::sleep(Duration::from_millis(800));
    let rss_100 = rss_kb(pid);
    run_ok(simulate(&routes, &ep, &["drone-1"], "b", 900, 5, 500.0));
    assert_eq!(wait_rows(&db, 1000, Duration::from_secs(30)), 1000);
    std::thread::sleep(Duration::from_millis(800));
    let rss_1000 = rss_kb(pid);
    let growth = rss_1000 as f64 / rss_100 as f64 - 1.0;
    eprintln!(
        "RSS after 100 flights {rss_100} kB, after 1000 {rss_1000} kB ({:+.1} %)",
        growth * 100.0
    );
    assert!(growth.abs() <= 0.10, "RSS {rss_100} kB -> {rss_1000} kB");

    // The report: 1,000 flights of drone-1, each once.
    let rep = report_json(&ep, &routes, tmp.path(), &["--drone", "drone-1", "--json"]);
    let flights = rep["flights"].as_array().expect("flights");
    assert_eq!(flights.len(), 1000);
    let mut ids: Vec<&str> = flights
        .iter()
        .map(|f| f["flight_id"].as_str().expect("id"))
        .collect();
    ids.sort_unstable();
    ids.dedup();
    assert_eq!(ids.len(), 1000);
    assert!(flights
        .iter()
        .all(|f| f["samples"] == 5 && f["missing_count"] == 0));
    assert_eq!(rep["dropped"]["throttled"], 0);
    // Another drone's filter: none.
    let none = report_json(&ep, &routes, tmp.path(), &["--drone", "drone-2", "--json"]);
    assert_eq!(none["flights"].as_array().map(Vec::len), Some(0));

    // The documented 7-day query with python3's sqlite3, against the report's trend.
    let doc = std::fs::read_to_string(
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../docs/flight-history.md"),
    )
    .expect("docs/flight-history.md");
    let sql = doc
        .split("```sql")
        .nth(1)
        .and_then(|s| s.split("```").next())
        .expect("the first SQL block of docs/flight-history.md: the 7-day query");
    assert!(sql.contains("7*86400"), "{sql}");
    let script = format!(
        "import sqlite3, json, sys\ndb = sqlite3.connect('file:' + sys.argv[1] + '?mode=ro', uri=True)\nprint(json.dumps([list(r[:3]) for r in db.execute({sql:?})]))\n"
    );
    let out = Command::new(python3())
        .arg("-c")
        .arg(&script)
        .arg(&db)
        .output()
        .expect("python3");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let py: Vec<(String, Option<u64>, u64)> =
        serde_json::from_slice(&out.stdout).expect("python rows");
    assert_eq!(py, vec![("t1".to_string(), Some(3), 1000)]);
    let out_dir = tmp.path().join("trend");
    let od = out_dir.display().to_string();
    let trend = report_json(
        &ep,
        &routes,
        tmp.path(),
        &[
            "--since", "7d", "--trend", "week", "--format", "json", "--out", &od,
        ],
    );
    let mut by: std::collections::BTreeMap<(String, Option<u64>), u64> = Default::default();
    for r in trend.as_array().expect("trend rows") {
        *by.entry((
            r["route"].as_str().expect("route").to_string(),
            r["model_version"].as_u64(),
        ))
        .or_default() += r["flights"].as_u64().expect("flights");
    }
    let from_py: std::collections::BTreeMap<(String, Option<u64>), u64> =
        py.into_iter().map(|(r, v, n)| ((r, v), n)).collect();
    assert_eq!(by, from_py);
    assert!(
        std::fs::metadata(out_dir.join("trend-mctd.png"))
            .expect("trend plot")
            .len()
            > 1000
    );
    drop(tel);
}

/// The flights of the database, by flight id: (samples, missing, MCTD bits, MWMD bits).
fn db_flights(
    db: &Path,
) -> std::collections::BTreeMap<String, (u64, u64, Option<u64>, Option<u64>)> {
    let mut s = Store::open(&DbSpec::Sqlite(db.to_path_buf()), false).expect("open");
    s.flights(&FlightFilter::default(), 1_000_000, 0)
        .expect("flights")
        .0
        .into_iter()
        .map(|f| {
            (
                f.flight_id.clone(),
                (
                    f.samples,
                    f.missing_count,
                    f.mctd_m.map(f64::to_bits),
                    f.mwmd_m.map(f64::to_bits),
                ),
            )
        })
        .collect()
}

#[test]
fn sigkill_mid_stream_the_supervisor_restarts_it_and_nothing_ended_is_lost_or_doubled() {
    use skylane_fleet::supervisor::{Backoff, Restart};
    use skylane_fleet::{Output, ProcessSpec, Supervisor};
    let tmp = tempfile::tempdir().expect("tmp");
    let routes = write_route(tmp.path(), "t1");
    let state = tmp.path().join("state");
    let db = state.join("flights.sqlite");
    let ep = free_endpoint();
    let c = telemetry_cmd(&routes, &state, &ep, &[]);
    let mut spec = ProcessSpec::new("telemetry", bin("skylane-telemetry"))
        .stdout(Output::Null)
        .stderr(Output::Null)
        .restart(Restart::Always(Backoff {
            initial: Duration::from_millis(200),
            max: Duration::from_secs(1),
            reset_after: Duration::from_secs(5),
        }));
    for a in c.get_args() {
        spec = spec.arg(a);
    }
    let mut sup = Supervisor::new();
    let id = sup.start(spec).expect("start");
    // A stream of flights: 80 of 20 samples at 400 Hz (50 ms each, then the receipt).
    let mut sim = simulate(&routes, &ep, &["drone-1"], "s", 80, 20, 400.0)
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .expect("simulate");
    assert!(
        wait_rows(&db, 10, Duration::from_secs(20)) >= 10,
        "flights before the kill"
    );
    let pid = sup.pid(id).expect("pid");
    let before = db_flights(&db);
    nix::sys::signal::kill(
        nix::unistd::Pid::from_raw(pid as i32),
        nix::sys::signal::Signal::SIGKILL,
    )
    .expect("SIGKILL");
    // The supervisor sees the exit and starts it again.
    let deadline = Instant::now() + Duration::from_secs(20);
    let mut restarted = false;
    while !restarted && Instant::now() < deadline {
        restarted = sup
            .wait_events(Duration::from_millis(200))
            .iter()
            .any(|e| matches!(e, skylane_fleet::supervisor::Event::Restarted { .. }));
    }
    assert!(restarted, "the supervisor restarted the telemetry service");
    // The stream goes on to its end.
    let deadline = Instant::now() + Duration::from_secs(120);
    while sim.try_wait().expect("wait").is_none() && Instant::now() < deadline {
        let _ = sup.wait_events(Duration::from_millis(200));
    }
    assert!(
        sim.try_wait().expect("wait").is_some(),
        "the stand-in finished"
    );
    std::thread::sleep(Duration::from_millis(1500));
    let after = db_flights(&db);
    for (f, figs) in &before {
        assert_eq!(
            after.get(f),
            Some(figs),
            "flight {f} ended before the kill: the same after"
        );
    }
    assert!(
        after.len() > before.len(),
        "flights after the restart were written too"
    );
    // The report: each flight once.
    let rep = report_json(&ep, &routes, tmp.path(), &["--json"]);
    let ids: Vec<&str> = rep["flights"]
        .as_array()
        .expect("flights")
        .iter()
        .map(|f| f["flight_id"].as_str().expect("id"))
        .collect();
    let mut uniq = ids.clone();
    uniq.sort_unstable();
    uniq.dedup();
    assert_eq!(uniq.len(), ids.len(), "a flight counted twice");
    for f in before.keys() {
        assert!(ids.contains(&f.as_str()), "{f} in the report");
    }
    sup.stop_all_blocking(nix::sys::signal::Signal::SIGTERM, Duration::from_secs(5));
}

#[test]
fn a_drone_flooding_at_twenty_times_its_rate_costs_the_others_nothing() {
    let tmp = tempfile::tempdir().expect("tmp");
    let routes = write_route(tmp.path(), "t1");
    let state = tmp.path().join("state");
    let ep = free_endpoint();
    // A rate of 50 samples/s per drone, a burst of 50.
    let mut c = Command::new(bin("skylane-telemetry"));
    c.args([
        "serve",
        "--listen",
        &ep,
        "--http",
        "off",
        "--foxglove",
        "off",
    ])
    .args([
        "--sample-rate",
        "50",
        "--sample-burst",
        "50",
        "--routes-dir",
    ])
    .arg(&routes)
    .arg("--state-dir")
    .arg(&state);
    let _tel = Proc::start(c, false);
    // Two drones at their rate (25 Hz, 4 s) and one at 20x it (1,000 Hz), at once.
    let mut a = simulate(&routes, &ep, &["good-1", "good-2"], "g", 1, 100, 25.0)
        .spawn()
        .expect("good");
    let mut b = simulate(&routes, &ep, &["flood-1"], "x", 1, 4000, 1000.0)
        .spawn()
        .expect("flood");
    assert!(a.wait().expect("good").success());
    assert!(b.wait().expect("flood").success());
    std::thread::sleep(Duration::from_millis(500));
    let rep = report_json(&ep, &routes, tmp.path(), &["--json"]);
    for f in rep["flights"].as_array().expect("flights") {
        let d = f["drone_id"].as_str().expect("drone");
        if d.starts_with("good") {
            assert_eq!(
                (f["samples"].as_u64(), f["missing_count"].as_u64()),
                (Some(100), Some(0)),
                "{d} lost samples"
            );
        }
    }
    let throttled = rep["throttled"]["flood-1"].as_u64().unwrap_or(0);
    assert!(
        throttled > 2000,
        "the flood is throttled and counted: {throttled}"
    );
    assert!(rep["throttled"].get("good-1").is_none() && rep["throttled"].get("good-2").is_none());
    assert_eq!(rep["dropped"]["overload"], 0);
}

/// A tmpfs of `size` the test mounts at `dir` (it needs root), unmounted when dropped.
struct Tmpfs(std::path::PathBuf);

impl Tmpfs {
    fn mount(dir: &Path, size: &str) -> Self {
        std::fs::create_dir_all(dir).expect("mkdir");
        let out = Command::new("mount")
            .args(["-t", "tmpfs", "-o", &format!("size={size}"), "tmpfs"])
            .arg(dir)
            .output()
            .expect("mount");
        assert!(
            out.status.success(),
            "mounting a tmpfs at {} (this test needs root): {}",
            dir.display(),
            String::from_utf8_lossy(&out.stderr)
        );
        Self(dir.to_path_buf())
    }

    fn remount(&self, opts: &str) {
        let out = Command::new("mount")
            .args(["-o", &format!("remount,{opts}")])
            .arg(&self.0)
            .output()
            .expect("mount");
        assert!(
            out.status.success(),
            "remount {opts}: {}",
            String::from_utf8_lossy(&out.stderr)
        );
    }
}

impl Drop for Tmpfs {
    fn drop(&mut self) {
        let _ = Command::new("umount").arg("-l").arg(&self.0).status();
    }
}

/// Fills the file system of `path` with one file until it is full.
fn fill(path: &Path) {
    use std::io::Write as _;
    let mut f = std::fs::File::create(path).expect("filler");
    let chunk = vec![0u8; 16 * 1024];
    while f.write_all(&chunk).is_ok() {}
    let _ = f.sync_all();
}

/// The service's view of its database (the report's `history`), polled until `pred` holds
/// or `limit` passes; the last one seen.
fn wait_history(
    ep: &str,
    routes: &Path,
    tmp: &Path,
    limit: Duration,
    pred: impl Fn(&serde_json::Value) -> bool,
) -> serde_json::Value {
    let deadline = Instant::now() + limit;
    loop {
        let h = report_json(ep, routes, tmp, &["--drone", "nobody", "--json"])["history"].clone();
        if pred(&h) || Instant::now() >= deadline {
            return h;
        }
        std::thread::sleep(Duration::from_millis(300));
    }
}

/// Every flight in the database once, each with all `samples` of its samples.
fn all_written_once(db: &Path, flights: usize, samples: u64) {
    let got = db_flights(db);
    assert_eq!(got.len(), flights, "{:?}", got.keys().collect::<Vec<_>>());
    for (f, (n, missing, _, _)) in &got {
        assert_eq!((*n, *missing), (samples, 0), "flight {f}");
    }
}

#[test]
fn a_full_or_read_only_disk_keeps_ended_flights_waiting_names_the_database_and_catches_up() {
    const SAMPLES: u64 = 400;
    let tmp = tempfile::tempdir().expect("tmp");
    let routes = write_route(tmp.path(), "t1");
    let state = tmp.path().join("state");
    let disk = Tmpfs::mount(&state, "8m");
    let db = state.join("flights.sqlite");
    let dbs = db.display().to_string();
    let ep = free_endpoint();
    let mut tel = Proc::start(telemetry_cmd(&routes, &state, &ep, &[]), false);
    run_ok(simulate(
        &routes,
        &ep,
        &["drone-1"],
        "a",
        5,
        SAMPLES,
        4000.0,
    ));
    assert_eq!(wait_rows(&db, 5, Duration::from_secs(20)), 5);

    // The disk fills up. Flights go on, one at a time, until the database cannot grow (the
    // write-ahead log may hold a few first).
    let filler = state.join("filler");
    fill(&filler);
    let mut flown = 5;
    let mut away = serde_json::Value::Null;
    for i in 0..30 {
        run_ok(simulate(
            &routes,
            &ep,
            &["drone-1"],
            &format!("full{i}"),
            1,
            SAMPLES,
            4000.0,
        ));
        flown += 1;
        away = wait_history(&ep, &routes, tmp.path(), Duration::from_secs(3), |h| {
            h["up"] == false
        });
        if away["up"] == false {
            break;
        }
    }
    assert_eq!(
        away["up"], false,
        "the full disk was never noticed: {away:#}"
    );
    let err = away["last_error"].as_str().unwrap_or_default().to_string();
    assert!(err.contains(&dbs), "the error names the database: {err}");
    assert!(
        tel.child.try_wait().expect("wait").is_none(),
        "the service died"
    );
    // Two more while it is full: they wait in memory, counted.
    run_ok(simulate(
        &routes,
        &ep,
        &["drone-1"],
        "fullx",
        2,
        SAMPLES,
        4000.0,
    ));
    flown += 2;
    let h = wait_history(&ep, &routes, tmp.path(), Duration::from_secs(10), |h| {
        h["waiting"].as_u64() >= Some(2)
    });
    assert!(
        h["waiting"].as_u64() >= Some(2) && h["up"] == false,
        "{h:#}"
    );
    eprintln!("disk full: {h}");
    // Room again: everything is written, once.
    std::fs::remove_file(&filler).expect("rm filler");
    assert_eq!(wait_rows(&db, flown, Duration::from_secs(30)), flown);
    let h = wait_history(&ep, &routes, tmp.path(), Duration::from_secs(10), |h| {
        h["up"] == true && h["waiting"] == 0
    });
    assert!(h["up"] == true && h["waiting"] == 0, "{h:#}");

    assert!(
        tel.child.try_wait().expect("wait").is_none(),
        "the service died"
    );
    all_written_once(&db, flown as usize, SAMPLES);
    tel.terminate();

    // A read-only file system at start (Linux refuses to remount one read-only while a
    // file on it is open for writing): the service stops with an error naming the database.
    disk.remount("ro");
    let mut c = telemetry_cmd(&routes, &state, &ep, &[]);
    c.stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::piped());
    let mut ro = c.spawn().expect("spawn");
    let deadline = Instant::now() + Duration::from_secs(30);
    while ro.try_wait().expect("wait").is_none() && Instant::now() < deadline {
        std::thread::sleep(Duration::from_millis(100));
    }
    let status = ro.try_wait().expect("wait");
    if status.is_none() {
        let _ = ro.kill();
    }
    let out = ro.wait_with_output().expect("output");
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        status.is_some_and(|s| !s.success()),
        "the service started on a read-only database: {stderr}"
    );
    eprintln!("read-only: {}", stderr.trim());
    assert!(
        stderr.contains(&dbs),
        "the error names the database: {stderr}"
    );
    // Writable again: it starts, and the history is all there.
    disk.remount("rw");
    let _tel = Proc::start(telemetry_cmd(&routes, &state, &ep, &[]), false);
    let rep = wait_report(&ep, &routes, tmp.path(), flown as usize);
    assert_eq!(rep, flown as usize);
    drop(_tel);
    drop(disk);
}

/// Flights in the running service's report, polled until there are `n` (or 20 s pass).
fn wait_report(ep: &str, routes: &Path, tmp: &Path, n: usize) -> usize {
    let deadline = Instant::now() + Duration::from_secs(20);
    loop {
        let got = skylane()
            .args(["fleet", "report", "--connect", ep, "--json"])
            .env("SKYLANE_FLEET_CONFIG", tmp.join("none.toml"))
            .env("SKYLANE_ROUTES_DIR", routes)
            .output()
            .ok()
            .filter(|o| o.status.success())
            .and_then(|o| serde_json::from_slice::<serde_json::Value>(&o.stdout).ok())
            .and_then(|r| r["flights"].as_array().map(Vec::len))
            .unwrap_or(0);
        if got >= n || Instant::now() >= deadline {
            return got;
        }
        std::thread::sleep(Duration::from_millis(300));
    }
}

#[test]
fn a_database_file_another_process_holds_locked_delays_the_writes_and_loses_nothing() {
    use std::io::{BufRead as _, Write as _};
    let tmp = tempfile::tempdir().expect("tmp");
    let routes = write_route(tmp.path(), "t1");
    let state = tmp.path().join("state");
    let db = state.join("flights.sqlite");
    let ep = free_endpoint();
    let mut tel = Proc::start(telemetry_cmd(&routes, &state, &ep, &[]), false);
    run_ok(simulate(&routes, &ep, &["drone-1"], "a", 3, 20, 400.0));
    assert_eq!(wait_rows(&db, 3, Duration::from_secs(20)), 3);
    // Another process (python3's sqlite3) takes the write lock and keeps it.
    let mut locker = Command::new(python3())
        .arg("-c")
        .arg("import sqlite3, sys\ndb = sqlite3.connect(sys.argv[1], isolation_level=None)\ndb.execute('BEGIN EXCLUSIVE')\nprint('locked', flush=True)\nsys.stdin.read()\n")
        .arg(&db)
        .stdin(std::process::Stdio::piped())
        .stdout(std::process::Stdio::piped())
        .spawn()
        .expect("python3");
    let mut line = String::new();
    std::io::BufReader::new(locker.stdout.take().expect("stdout"))
        .read_line(&mut line)
        .expect("read");
    assert_eq!(line.trim(), "locked");
    run_ok(simulate(&routes, &ep, &["drone-1"], "b", 3, 20, 400.0));
    let h = wait_history(&ep, &routes, tmp.path(), Duration::from_secs(30), |h| {
        h["up"] == false && h["waiting"] == 3
    });
    assert!(h["up"] == false && h["waiting"] == 3, "{h:#}");
    let err = h["last_error"].as_str().unwrap_or_default();
    assert!(
        err.contains(&db.display().to_string()) && err.contains("locked"),
        "{h:#}"
    );
    eprintln!("locked: {h}");
    assert_eq!(rows(&db), 3);
    // The lock goes: the flights that waited are written.
    if let Some(mut i) = locker.stdin.take() {
        let _ = i.write_all(b"");
    }
    assert!(locker.wait().expect("python3").success());
    assert_eq!(wait_rows(&db, 6, Duration::from_secs(30)), 6);
    assert!(
        tel.child.try_wait().expect("wait").is_none(),
        "the service died"
    );
    all_written_once(&db, 6, 20);
    tel.terminate();
}

/// One HTTP/1.1 GET over a fresh loopback connection: (status, body).
fn http_get(addr: &str, path: &str) -> (u16, String) {
    use std::io::{Read as _, Write as _};
    let mut s = std::net::TcpStream::connect(addr).expect("connect");
    s.set_read_timeout(Some(Duration::from_secs(10)))
        .expect("timeout");
    let req = format!("GET {path} HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\n\r\n");
    s.write_all(req.as_bytes()).expect("write");
    let mut raw = String::new();
    let _ = s.read_to_string(&mut raw);
    let (head, body) = raw.split_once("\r\n\r\n").unwrap_or((&raw, ""));
    let status = head
        .split_whitespace()
        .nth(1)
        .and_then(|c| c.parse().ok())
        .unwrap_or(0);
    (status, body.to_string())
}

#[test]
fn the_dashboards_history_panel_shows_the_databases_trend_and_recent_flights() {
    let tmp = tempfile::tempdir().expect("tmp");
    let routes = write_route(tmp.path(), "t1");
    let state = tmp.path().join("state");
    let db = state.join("flights.sqlite");
    let ep = free_endpoint();
    let mut c = Command::new(bin("skylane-telemetry"));
    c.args(["serve", "--listen", &ep, "--http", "127.0.0.1:0"])
        .args(["--foxglove", "off", "--ended-linger-ms", "200"])
        .arg("--routes-dir")
        .arg(&routes)
        .arg("--state-dir")
        .arg(&state);
    let tel = Proc::start(c, true);
    let addrs = tel.next_json(Duration::from_secs(30), |v| v.get("dashboard").is_some());
    let url = addrs["dashboard"].as_str().expect("dashboard").to_string();
    let addr = url.trim_start_matches("http://").trim_end_matches('/');
    run_ok(simulate(&routes, &ep, &["drone-1"], "h", 4, 20, 400.0));
    assert_eq!(wait_rows(&db, 4, Duration::from_secs(20)), 4);
    let (st, body) = http_get(addr, "/api/history");
    assert_eq!(st, 200, "{body}");
    let h: serde_json::Value = serde_json::from_str(&body).expect("json");
    let trend = h["trend"].as_array().expect("trend");
    assert_eq!(trend.len(), 1, "{h:#}");
    assert_eq!(trend[0]["route"], "t1");
    assert_eq!(trend[0]["model_version"], 3);
    assert_eq!(trend[0]["flights"], 4);
    let recent = h["recent"].as_array().expect("recent");
    assert_eq!(recent.len(), 4, "{h:#}");
    assert!(recent
        .windows(2)
        .all(|w| w[0]["ended_unix_ms"].as_u64() >= w[1]["ended_unix_ms"].as_u64()));
    // The page has the panel.
    let (st, page) = http_get(addr, "/");
    assert_eq!(st, 200);
    assert!(page.contains("id=\"history-trend\""), "{page}");
    drop(tel);
}
