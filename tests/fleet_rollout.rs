//! A canary rollout flown end to end by real processes: `skylane demo --rollout` (router,
//! registry with its rollout controller, telemetry, four simulated drones whose inference
//! follows the registry, every link over mutual TLS), with the real VGG-16.
//!
//! - model A stable on four drones; model B (valid, signed, poor) as a canary on one drone →
//!   rolled back by the gate after its first failed flight, and the other three drones
//!   never flew it (their telemetry says so); the canary drone flies the stable model again;
//! - model C (good) as a canary on two drones → promoted after three completed canary
//!   flights, and all four drones fly it;
//! - while C is a candidate, the telemetry service and then the registry are restarted
//!   (SIGTERM; the demo's supervisor starts them again): no decision is lost or taken twice,
//!   and the canary flight that ended before the restarts is among those the promotion
//!   counted;
//! - `skylane demo --flywheel`: model A retrained on its own flights goes out as a canary on
//!   one of two drones, and the gate takes one decision on it.

mod follow_common;

use serde_json::Value;
use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::{Command, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

/// The whole scenario's limit (it takes about three minutes on two cores).
const SCENARIO_LIMIT: Duration = Duration::from_secs(1200);

/// Pids of the processes whose command line holds every one of `parts`.
fn pids_with(parts: &[&str]) -> Vec<u32> {
    let mut out = Vec::new();
    let Ok(rd) = std::fs::read_dir("/proc") else {
        return out;
    };
    for e in rd.flatten() {
        let Some(pid) = e.file_name().to_str().and_then(|s| s.parse::<u32>().ok()) else {
            continue;
        };
        let Ok(cmd) = std::fs::read(e.path().join("cmdline")) else {
            continue;
        };
        let cmd = String::from_utf8_lossy(&cmd).replace('\0', " ");
        if parts.iter().all(|p| cmd.contains(p)) {
            out.push(pid);
        }
    }
    out
}

/// SIGTERMs the ground service `name` of the demo in `work` and waits until the demo's
/// supervisor has started a new one; returns (old pid, new pid).
fn restart(work: &Path, name: &str, arg: &str) -> (u32, u32) {
    let w = work.display().to_string();
    let parts = ["service", name, "serve", arg, &w];
    let old = pids_with(&parts);
    assert_eq!(old.len(), 1, "one {name} service of the demo: {old:?}");
    let _ = Command::new("kill").arg(old[0].to_string()).status();
    let t = Instant::now();
    loop {
        let now = pids_with(&parts);
        if let Some(p) = now.iter().find(|p| **p != old[0]) {
            return (old[0], *p);
        }
        assert!(
            t.elapsed() < Duration::from_secs(30),
            "the {name} service was not started again"
        );
        std::thread::sleep(Duration::from_millis(100));
    }
}

fn read_json(p: &Path) -> Value {
    serde_json::from_slice(&std::fs::read(p).unwrap_or_else(|e| panic!("{}: {e}", p.display())))
        .unwrap_or_else(|e| panic!("{}: {e}", p.display()))
}

/// The registry versions a flight of the report ran, in order.
fn versions(f: &Value) -> Vec<u64> {
    f["models"]
        .as_array()
        .map(|m| m.iter().filter_map(|m| m["version"].as_u64()).collect())
        .unwrap_or_default()
}

#[test]
fn a_poor_canary_is_rolled_back_a_good_one_promoted_and_restarts_lose_nothing() {
    let tmp = tempfile::tempdir().expect("tmp");
    let home = tmp.path().join("home");
    follow_common::vgg16_store(&home);
    let work = tmp.path().join("work");
    let mut child = Command::new(skylane_e2e::bin("skylane"))
        .current_dir(tmp.path())
        .args(["demo", "--rollout", "--work"])
        .arg(&work)
        .env("SKYLANE_HOME", &home)
        .env("ORT_DYLIB_PATH", follow_common::ort_library())
        .stdout(Stdio::piped())
        .stderr(std::fs::File::create(tmp.path().join("demo.err")).expect("stderr file"))
        .spawn()
        .expect("skylane demo --rollout");
    let stdout = child.stdout.take().expect("stdout");
    let (tx, rx) = mpsc::channel::<String>();
    std::thread::spawn(move || {
        for line in BufReader::new(stdout).lines().map_while(Result::ok) {
            if tx.send(line).is_err() {
                break;
            }
        }
    });
    let t0 = Instant::now();
    let mut lines: Vec<String> = Vec::new();
    let mut before_restart: Option<String> = None;
    let mut restarted = None;
    let mut c_version: Option<String> = None;
    loop {
        let line = match rx.recv_timeout(Duration::from_secs(1)) {
            Ok(l) => l,
            Err(mpsc::RecvTimeoutError::Timeout) => {
                assert!(
                    t0.elapsed() < SCENARIO_LIMIT,
                    "the scenario took too long: {lines:#?}"
                );
                continue;
            }
            Err(mpsc::RecvTimeoutError::Disconnected) => break,
        };
        // "publishing model C ... as canary v4 on 50% of the drones: ..."
        if line.contains("publishing model C") {
            c_version = line
                .split("canary v")
                .nth(1)
                .and_then(|r| r.split_whitespace().next())
                .map(str::to_string);
        }
        // The first completed canary flight of C: restart the ground services now.
        if let (Some(v), None) = (&c_version, &restarted) {
            if line.contains(&format!(" on v{v}: completed")) {
                before_restart = line.split_whitespace().nth(2).map(str::to_string);
                let tel = restart(&work, "telemetry", "--state-dir");
                std::thread::sleep(Duration::from_secs(1));
                let reg = restart(&work, "registry", "--store");
                restarted = Some((tel, reg));
            }
        }
        lines.push(line);
    }
    let status = child.wait().expect("wait");
    let out = lines.join("\n");
    let err = std::fs::read_to_string(tmp.path().join("demo.err")).unwrap_or_default();
    let err_tail: String = err
        .lines()
        .rev()
        .take(15)
        .collect::<Vec<_>>()
        .into_iter()
        .rev()
        .collect::<Vec<_>>()
        .join("\n");
    assert!(
        status.success(),
        "demo --rollout failed:\n{out}\n--- stderr (end) ---\n{err_tail}"
    );
    assert!(
        restarted.is_some(),
        "the ground services were not restarted mid-rollout:\n{out}"
    );
    let before = before_restart.expect("the canary flight before the restarts");

    let summary = read_json(&work.join("rollout.json"));
    let report = read_json(&work.join("report/report.json"));
    assert_eq!(summary["finished"], Value::Bool(true), "{out}");
    let decisions = summary["decisions"].as_array().expect("decisions");
    assert_eq!(decisions.len(), 2, "{out}");
    let (b, c) = (&decisions[0], &decisions[1]);
    let (bv, cv) = (
        b["candidate_version"].as_u64().expect("B"),
        c["candidate_version"].as_u64().expect("C"),
    );
    // B: rolled back by the gate on a failed flight, to model A's artifact.
    assert_eq!(b["decision"], "rolled_back", "{out}");
    assert_eq!(b["by"], "gate");
    assert!(b["reason"].as_str().unwrap_or("").contains("failed"), "{b}");
    assert!(b["candidate"]["completed"].as_u64() == Some(0));
    let rolled_back_to = b["applied_version"].as_u64().expect("applied");
    // C: promoted by the gate with K completed flights and no failure.
    assert_eq!(c["decision"], "promoted", "{out}");
    assert!(
        c["candidate"]["completed"].as_u64().unwrap_or(0) >= 3,
        "{c}"
    );
    assert_eq!(c["candidate"]["ended"], c["candidate"]["completed"]);
    let promoted = c["applied_version"].as_u64().expect("applied");
    // The canary flight that ended before the restarts was counted by the promotion.
    let counted: Vec<&str> = c["candidate"]["ended_flights"]
        .as_array()
        .expect("ended flights")
        .iter()
        .filter_map(Value::as_str)
        .collect();
    assert!(
        counted.contains(&before.as_str()),
        "{before} not in {counted:?}"
    );
    // One record per decision and one version per decision in the store (nothing twice).
    let records = std::fs::read_dir(work.join("registry/rollouts/demo"))
        .expect("records")
        .count();
    assert_eq!(records, 2);
    let manifests = std::fs::read_dir(work.join("registry/manifests/demo"))
        .expect("manifests")
        .count() as u64;
    assert_eq!(manifests, promoted, "versions 1..={promoted}, none more");

    let canary_b: Vec<String> = summary["canary_drones"][bv.to_string()]
        .as_array()
        .expect("B's drones")
        .iter()
        .filter_map(|v| v.as_str().map(str::to_string))
        .collect();
    assert_eq!(canary_b.len(), 1);
    let flights = report["flights"].as_array().expect("flights");
    for f in flights {
        let d = f["drone_id"].as_str().unwrap_or("");
        let vs = versions(f);
        // Only B's canary drone ever flew B.
        if !canary_b.iter().any(|c| c == d) {
            assert!(!vs.contains(&bv), "{d} flew the poor candidate: {f}");
        }
        // Only C's canary drones flew C before its promotion.
        if vs.contains(&cv) {
            let cd = summary["canary_drones"][cv.to_string()].to_string();
            assert!(
                cd.contains(d),
                "{d} flew candidate {cv} without being its canary"
            );
        }
    }
    // B's drone flew the rolled-back-to version after the rollback.
    assert!(
        flights.iter().any(|f| f["drone_id"] == canary_b[0].as_str()
            && versions(f).first() == Some(&rolled_back_to)
            && f["outcome"] == "completed"),
        "{} did not fly v{rolled_back_to} after the rollback:\n{out}",
        canary_b[0]
    );
    // Every drone flew the promoted version to the end.
    for d in ["drone-1", "drone-2", "drone-3", "drone-4"] {
        assert!(
            flights.iter().any(|f| f["drone_id"] == d
                && versions(f).last() == Some(&promoted)
                && f["outcome"] == "completed"),
            "{d} did not complete a flight on v{promoted}:\n{out}"
        );
    }
    // The report carries the rollout, and the timing was measured.
    assert!(report["rollouts"].to_string().contains("promoted"));
    assert!(
        summary["rollback"]["end_to_decision_s"].as_f64().is_some(),
        "{summary}"
    );
    assert!(out.contains("DECISION"), "{out}");
}

/// `skylane demo --flywheel`: model A's own flights are labelled, A is retrained on them (A'),
/// and A' goes out as a canary on half the drones; the gate, not the test, says whether A' is
/// better, so either decision passes, but exactly one is taken, by the gate, on A''s canary
/// flights, and A' is the flywheel's model byte for byte.
#[test]
fn the_flywheels_model_goes_out_as_a_canary_and_the_gate_decides_it() {
    let tmp = tempfile::tempdir().expect("tmp");
    let home = tmp.path().join("home");
    follow_common::vgg16_store(&home);
    let work = tmp.path().join("work");
    // Bounded: the demo stops its drones after `ROLLOUT_LIMIT` and exits.
    let run = Command::new(skylane_e2e::bin("skylane"))
        .current_dir(tmp.path())
        .args(["demo", "--flywheel", "--drones", "2", "--work"])
        .arg(&work)
        .env("SKYLANE_HOME", &home)
        .env("ORT_DYLIB_PATH", follow_common::ort_library())
        .output()
        .expect("skylane demo --flywheel");
    let out = String::from_utf8_lossy(&run.stdout);
    let err = String::from_utf8_lossy(&run.stderr);
    assert!(
        run.status.success(),
        "demo --flywheel failed:\n{out}\n--- stderr ---\n{err}"
    );
    // The flywheel's turn: model A judged, its flights labelled, A' trained and judged.
    let fw = read_json(&work.join("flywheel/flywheel.json"));
    let its = fw["iterations"].as_array().expect("iterations");
    assert_eq!(its.len(), 2, "{fw}");
    let frames = its[1]["retraining"]["dataset_frames"].as_u64().unwrap_or(0);
    assert!(frames > 0, "A' learnt from no frame: {fw}");
    for f in its[1]["train_flights"].as_array().expect("train flights") {
        let log = f["log"].as_str().expect("a flight log");
        assert!(Path::new(log).is_file(), "{log}");
    }
    assert!(err.contains("flywheel: iteration 1:"), "{err}");
    // A' is version 2, published as a canary on one of the two drones.
    let summary = read_json(&work.join("rollout.json"));
    assert_eq!(summary["finished"], Value::Bool(true), "{out}");
    let canary: Vec<&str> = summary["canary_drones"]["2"]
        .as_array()
        .unwrap_or_else(|| panic!("A' was not a canary: {summary}"))
        .iter()
        .filter_map(Value::as_str)
        .collect();
    assert_eq!(canary.len(), 1, "{summary}");
    // The signed manifest's body is JSON in a string; the model it carries is A''s.
    let manifest = read_json(&work.join("registry/manifests/demo/00000000000000000002.json"));
    let body: Value =
        serde_json::from_str(manifest["body"].as_str().expect("body")).expect("body JSON");
    let a1 = Path::new(its[1]["model"].as_str().expect("A' folder"));
    assert_eq!(
        body["model"],
        read_json(&a1.join("manifest.json")),
        "the canary is not the flywheel's model"
    );
    // One decision, by the gate, on A''s canary flights.
    let decisions = summary["decisions"].as_array().expect("decisions");
    assert_eq!(decisions.len(), 1, "{summary}");
    let d = &decisions[0];
    assert_eq!(d["candidate_version"], 2);
    assert_eq!(d["by"], "gate", "{d}");
    let kind = d["decision"].as_str().unwrap_or("");
    assert!(kind == "promoted" || kind == "rolled_back", "{d}");
    assert!(d["candidate"]["ended"].as_u64().unwrap_or(0) >= 1, "{d}");
    // Only the canary flew A' unless it was promoted.
    let report = read_json(&work.join("report/report.json"));
    for f in report["flights"].as_array().expect("flights") {
        let drone = f["drone_id"].as_str().unwrap_or("");
        if kind == "rolled_back" && versions(f).contains(&2) {
            assert!(
                canary.contains(&drone),
                "{drone} flew A' without being its canary"
            );
        }
    }
    assert!(out.contains("decision: "), "{out}");
}
