//! The flight history on PostgreSQL (Debian's, `deploy/setup.sh --system` installs it): a
//! throwaway cluster of the test's own (initdb and pg_ctl in a temporary folder, run as the
//! `postgres` user when the test runs as root, on a free loopback port; stopped and removed
//! at the end). Two telemetry shards, each subscribed to half the drones, write to it; one
//! `skylane fleet report` is the union of what each drone flew (read from the database, and
//! through Zenoh with every shard asked: each shard's flights in progress too, and a shard
//! that did not answer named); a shard killed with SIGKILL and started again loses nothing
//! ended. PostgreSQL stopped mid-run: the service stays up,
//! says the database is away (naming it), keeps the ended flights waiting in memory, and
//! writes every one once PostgreSQL is back.

mod fleet_common;

use fleet_common::*;
use skylane_e2e::{bin, skylane};
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

/// Where Debian puts PostgreSQL's server programs.
fn pg_bin(name: &str) -> PathBuf {
    let mut found: Vec<PathBuf> = std::fs::read_dir("/usr/lib/postgresql")
        .map(|d| {
            d.filter_map(Result::ok)
                .map(|e| e.path().join("bin").join(name))
                .filter(|p| p.is_file())
                .collect()
        })
        .unwrap_or_default();
    found.sort();
    found.pop().unwrap_or_else(|| {
        panic!("this test needs PostgreSQL's {name} (Debian's postgresql package): run deploy/setup.sh --system (apt-get install postgresql)")
    })
}

/// A throwaway PostgreSQL cluster, stopped and removed when dropped.
struct Cluster {
    dir: tempfile::TempDir,
    port: u16,
    user: Option<&'static str>,
}

impl Cluster {
    fn cmd(&self, program: PathBuf) -> Command {
        match self.user {
            Some(u) => {
                let mut c = Command::new("runuser");
                c.args(["-u", u, "--"]).arg(program);
                c
            }
            None => Command::new(program),
        }
    }

    fn start() -> Self {
        let dir = tempfile::tempdir().expect("tmp");
        // /proc/self belongs to this process's user.
        let root = std::os::unix::fs::MetadataExt::uid(
            &std::fs::metadata("/proc/self").expect("/proc/self"),
        ) == 0;
        let user = root.then_some("postgres");
        if root {
            let ok = Command::new("chown")
                .args(["-R", "postgres:postgres"])
                .arg(dir.path())
                .status()
                .is_ok_and(|s| s.success());
            assert!(
                ok,
                "chown to the postgres user (Debian's postgresql package creates it)"
            );
        }
        let l = std::net::TcpListener::bind("127.0.0.1:0").expect("port");
        let port = l.local_addr().expect("addr").port();
        drop(l);
        let me = Self { dir, port, user };
        let data = me.dir.path().join("data");
        let out = me
            .cmd(pg_bin("initdb"))
            .args(["-U", "postgres", "--auth=trust", "-D"])
            .arg(&data)
            .output()
            .expect("initdb");
        assert!(
            out.status.success(),
            "initdb: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        me.pg_start();
        me
    }

    /// `pg_ctl start` of the cluster's data folder, on its port.
    fn pg_start(&self) {
        let out = self
            .cmd(pg_bin("pg_ctl"))
            .arg("-D")
            .arg(self.dir.path().join("data"))
            .arg("-l")
            .arg(self.dir.path().join("log"))
            .arg("-o")
            .arg(format!(
                "-p {} -k {} -c listen_addresses=127.0.0.1",
                self.port,
                self.dir.path().display()
            ))
            .args(["-w", "start"])
            .output()
            .expect("pg_ctl start");
        assert!(
            out.status.success(),
            "pg_ctl start: {}",
            String::from_utf8_lossy(&out.stderr)
        );
    }

    /// `pg_ctl stop -m fast`: the server goes, every connection is cut.
    fn pg_stop(&self) {
        let out = self
            .cmd(pg_bin("pg_ctl"))
            .arg("-D")
            .arg(self.dir.path().join("data"))
            .args(["-m", "fast", "-w", "stop"])
            .output()
            .expect("pg_ctl stop");
        assert!(
            out.status.success(),
            "pg_ctl stop: {}",
            String::from_utf8_lossy(&out.stderr)
        );
    }

    fn url(&self) -> String {
        format!("postgres://postgres@127.0.0.1:{}/postgres", self.port)
    }
}

impl Drop for Cluster {
    fn drop(&mut self) {
        let _ = self
            .cmd(pg_bin("pg_ctl"))
            .arg("-D")
            .arg(self.dir.path().join("data"))
            .args(["-m", "immediate", "-w", "stop"])
            .output();
    }
}

fn shard(routes: &Path, state: &Path, ep: &str, name: &str, drones: &str, db: &str) -> Proc {
    let mut c = Command::new(bin("skylane-telemetry"));
    c.arg("serve")
        .args(["--listen", ep])
        .args([
            "--checkpoint-ms",
            "100",
            "--ended-linger-ms",
            "200",
            "--http",
            "off",
            "--foxglove",
            "off",
        ])
        .args(["--shard", name, "--drones", drones, "--db", db])
        .args(["--flights-per-hour", "10000000", "--flight-burst", "100000"])
        .args([
            "--sample-rate",
            "100000",
            "--sample-burst",
            "100000",
            "--routes-dir",
        ])
        .arg(routes)
        .arg("--state-dir")
        .arg(state);
    Proc::start(c, false)
}

fn fly(routes: &Path, eps: &[&str], ids: &[&str], flight: &str, flights: u64) {
    fly_with(routes, eps, ids, flight, flights, true)
}

/// `finish`: the last sample says the flight is over; without, the flights stay in
/// progress (in the memory of the shard that takes the drone).
fn fly_with(routes: &Path, eps: &[&str], ids: &[&str], flight: &str, flights: u64, finish: bool) {
    let mut c = Command::new(bin("skylane-telemetry"));
    c.args(["simulate", "--route", "t1", "--flight", flight, "--flights"])
        .arg(flights.to_string())
        .args(["--end-seq", "10", "--rate-hz", "200"]);
    if finish {
        c.arg("--finish");
    }
    c.args(["--wait-subscriber-ms", "10000", "--routes-dir"])
        .arg(routes);
    for ep in eps {
        c.args(["--connect", ep]);
    }
    for id in ids {
        c.args(["--id", id]);
    }
    let out = c.output().expect("simulate");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
}

/// (drone, flight) of every flight `skylane fleet report --db URL --json` reports.
fn reported(db: &str, tmp: &Path) -> Vec<(String, String, u64)> {
    let out = skylane()
        .args(["fleet", "report", "--db", db, "--json"])
        .env("SKYLANE_FLEET_CONFIG", tmp.join("none.toml"))
        .output()
        .expect("report");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let rep: serde_json::Value = serde_json::from_slice(&out.stdout).expect("json");
    let mut v: Vec<(String, String, u64)> = rep["flights"]
        .as_array()
        .expect("flights")
        .iter()
        // The ended flights (the stand-in's short flights end by the drone's final state).
        .filter(|f| f["ended_unix_ms"].is_u64())
        .map(|f| {
            (
                f["drone_id"].as_str().unwrap_or_default().to_string(),
                f["flight_id"].as_str().unwrap_or_default().to_string(),
                f["samples"].as_u64().unwrap_or(0),
            )
        })
        .collect();
    v.sort();
    v
}

/// What one `skylane fleet report --connect E1 --connect E2 --json` says, every running
/// shard asked: the ended flights (drone, flight, samples), the flights in progress
/// (drone, flight) and the report's shard coverage.
struct Live {
    ended: Vec<(String, String, u64)>,
    in_progress: Vec<(String, String)>,
    shards: serde_json::Value,
}

fn live_report(eps: &[&str], tmp: &Path) -> Option<Live> {
    let mut c = skylane();
    c.args(["fleet", "report", "--json"]);
    for ep in eps {
        c.args(["--connect", ep]);
    }
    let out = c
        .env("SKYLANE_FLEET_CONFIG", tmp.join("none.toml"))
        .output()
        .expect("report");
    if !out.status.success() {
        eprintln!("report: {}", String::from_utf8_lossy(&out.stderr));
        return None;
    }
    let rep: serde_json::Value = serde_json::from_slice(&out.stdout).ok()?;
    let (mut ended, mut in_progress) = (Vec::new(), Vec::new());
    for f in rep["flights"].as_array()? {
        let (d, id) = (
            f["drone_id"].as_str().unwrap_or_default().to_string(),
            f["flight_id"].as_str().unwrap_or_default().to_string(),
        );
        if f["ended_unix_ms"].is_u64() {
            ended.push((d, id, f["samples"].as_u64().unwrap_or(0)));
        } else {
            in_progress.push((d, id));
        }
    }
    ended.sort();
    in_progress.sort();
    Some(Live {
        ended,
        in_progress,
        shards: rep["shards"].clone(),
    })
}

/// [`live_report`] polled until `pred` holds or 30 s pass (the last one then).
fn live_until(eps: &[&str], tmp: &Path, pred: impl Fn(&Live) -> bool) -> Live {
    let deadline = Instant::now() + Duration::from_secs(30);
    loop {
        let r = live_report(eps, tmp);
        if r.as_ref().is_some_and(&pred) || Instant::now() > deadline {
            return r.expect("a report from the running shards");
        }
        std::thread::sleep(Duration::from_millis(300));
    }
}

fn wait_for(db: &str, tmp: &Path, n: usize) -> Vec<(String, String, u64)> {
    let deadline = Instant::now() + Duration::from_secs(30);
    loop {
        let r = reported(db, tmp);
        if r.len() >= n || Instant::now() > deadline {
            return r;
        }
        std::thread::sleep(Duration::from_millis(200));
    }
}

#[test]
fn two_shards_write_one_postgres_and_the_report_is_the_union() {
    let pg = Cluster::start();
    let db = pg.url();
    let tmp = tempfile::tempdir().expect("tmp");
    let routes = write_route(tmp.path(), "t1");
    let (e1, e2) = (free_endpoint(), free_endpoint());
    // Shard east takes the east-$* drones, west the west-$* drones; the stand-in fleet
    // connects to both.
    let _east = shard(
        &routes,
        &tmp.path().join("east"),
        &e1,
        "east",
        "east-$*",
        &db,
    );
    let mut west = shard(
        &routes,
        &tmp.path().join("west"),
        &e2,
        "west",
        "west-$*",
        &db,
    );
    std::thread::sleep(Duration::from_millis(500));
    fly(
        &routes,
        &[&e1, &e2],
        &["east-1", "east-2", "west-1", "west-2"],
        "a",
        5,
    );
    let first = wait_for(&db, tmp.path(), 20);
    let expect: Vec<(String, String, u64)> = ["east-1", "east-2", "west-1", "west-2"]
        .iter()
        .flat_map(|d| (1..=5).map(move |i| (d.to_string(), format!("a-{i}"), 10)))
        .collect::<std::collections::BTreeSet<_>>()
        .into_iter()
        .collect();
    assert_eq!(
        first, expect,
        "the union of what each drone flew, each flight once"
    );
    // One report through Zenoh, both shards asked: the same ended flights, and each
    // shard's own flights in progress (east-1's only east has, west-1's only west).
    let eps = [e1.as_str(), e2.as_str()];
    fly_with(&routes, &eps, &["east-1", "west-1"], "p", 1, false);
    let both = |l: &Live| {
        l.in_progress.iter().any(|(d, _)| d == "east-1")
            && l.in_progress.iter().any(|(d, _)| d == "west-1")
    };
    let live = live_until(&eps, tmp.path(), both);
    assert!(
        both(&live),
        "both shards' flights in progress: {:?}",
        live.in_progress
    );
    assert_eq!(live.in_progress.len(), 2, "{:?}", live.in_progress);
    assert_eq!(live.ended, expect, "the union, each flight once");
    assert_eq!(
        live.shards,
        serde_json::json!({"answered": ["east", "west"], "not_answered": []})
    );
    // The west shard crashes: the report names it, every ended flight is still there
    // (from the database), and east's flight in progress.
    west.kill();
    let live = live_until(&eps, tmp.path(), |l| {
        l.shards["not_answered"] == serde_json::json!(["west"])
    });
    assert_eq!(
        live.shards,
        serde_json::json!({"answered": ["east"], "not_answered": ["west"]})
    );
    assert_eq!(live.ended, expect, "nothing ended lost with west away");
    assert_eq!(
        live.in_progress
            .iter()
            .map(|(d, _)| d.as_str())
            .collect::<Vec<_>>(),
        ["east-1"]
    );
    // It comes back: nothing ended is lost, nothing doubled.
    west = shard(
        &routes,
        &tmp.path().join("west"),
        &e2,
        "west",
        "west-$*",
        &db,
    );
    std::thread::sleep(Duration::from_millis(500));
    fly(&routes, &[&e1, &e2], &["east-1", "west-1"], "b", 3);
    let second = wait_for(&db, tmp.path(), 26);
    assert_eq!(second.len(), 26, "{second:?}");
    for f in &first {
        assert!(second.contains(f), "{f:?} kept");
    }
    // Through Zenoh again, both shards up: the same 26, each once, both flights in
    // progress (west's resumed from its checkpoint).
    let live = live_until(&eps, tmp.path(), |l| l.ended.len() >= 26 && both(l));
    assert_eq!(
        live.ended, second,
        "the union through Zenoh equals the database"
    );
    assert!(both(&live), "{:?}", live.in_progress);
    assert_eq!(
        live.shards,
        serde_json::json!({"answered": ["east", "west"], "not_answered": []})
    );
    drop(west);
}

/// The running service's view of its database (its report's `history`), polled until
/// `pred` holds or 30 s pass.
fn history_until(
    ep: &str,
    tmp: &Path,
    pred: impl Fn(&serde_json::Value) -> bool,
) -> serde_json::Value {
    let deadline = Instant::now() + Duration::from_secs(30);
    loop {
        let h = skylane()
            .args([
                "fleet",
                "report",
                "--connect",
                ep,
                "--drone",
                "nobody",
                "--json",
            ])
            .env("SKYLANE_FLEET_CONFIG", tmp.join("none.toml"))
            .output()
            .ok()
            .filter(|o| o.status.success())
            .and_then(|o| serde_json::from_slice::<serde_json::Value>(&o.stdout).ok())
            .map(|r| r["history"].clone())
            .unwrap_or_default();
        if pred(&h) || Instant::now() > deadline {
            return h;
        }
        std::thread::sleep(Duration::from_millis(300));
    }
}

#[test]
fn postgres_lost_mid_run_the_ended_flights_wait_and_are_written_when_it_returns() {
    let pg = Cluster::start();
    let db = pg.url();
    let tmp = tempfile::tempdir().expect("tmp");
    let routes = write_route(tmp.path(), "t1");
    let ep = free_endpoint();
    let mut tel = shard(&routes, &tmp.path().join("main"), &ep, "main", "*", &db);
    std::thread::sleep(Duration::from_millis(500));
    fly(&routes, &[&ep], &["drone-1"], "a", 3);
    assert_eq!(wait_for(&db, tmp.path(), 3).len(), 3);
    // PostgreSQL goes away mid-run.
    pg.pg_stop();
    fly(&routes, &[&ep], &["drone-1"], "b", 3);
    let h = history_until(&ep, tmp.path(), |h| h["up"] == false && h["waiting"] == 3);
    assert!(h["up"] == false && h["waiting"] == 3, "{h:#}");
    let named = format!("127.0.0.1:{}", pg.port);
    assert!(
        h["last_error"]
            .as_str()
            .unwrap_or_default()
            .contains(&named),
        "the error names the database: {h:#}"
    );
    eprintln!("postgres away: {h}");
    assert!(
        tel.child.try_wait().expect("wait").is_none(),
        "the service died"
    );
    // Back: every flight written once, the ones that waited too.
    pg.pg_start();
    let all = wait_for(&db, tmp.path(), 6);
    let expect: Vec<(String, String, u64)> = ["a", "b"]
        .iter()
        .flat_map(|p| (1..=3).map(move |i| ("drone-1".to_string(), format!("{p}-{i}"), 10)))
        .collect();
    assert_eq!(all, expect);
    let h = history_until(&ep, tmp.path(), |h| h["up"] == true && h["waiting"] == 0);
    assert!(h["up"] == true && h["waiting"] == 0, "{h:#}");
    tel.terminate();
}

/// A checkpoint is a few multi-row statements for every flight in progress, not a round
/// trip per flight: on PostgreSQL, checkpoints of more flights than one statement carries
/// (one flight named twice in a write) come back whole, as on SQLite (the same check runs
/// in the telemetry unit tests).
#[test]
fn postgres_checkpoints_of_many_flights_in_one_write_come_back() {
    let pg = Cluster::start();
    let spec = skylane_telemetry::store::DbSpec::parse(&pg.url());
    let n = skylane_telemetry::defaults::CHECKPOINT_ROWS_PER_STATEMENT * 2 + 7;
    let t = Instant::now();
    skylane_telemetry::store::checkpoint_batch_round_trip(&spec, n).expect("round trip");
    eprintln!(
        "{n} flights checkpointed twice and read back on PostgreSQL in {:.2} s",
        t.elapsed().as_secs_f64()
    );
}
