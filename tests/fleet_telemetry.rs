//! The telemetry service as a real process on loopback, fed by a stand-in fleet publishing
//! real `TelemetrySample`s: per-flight MCTD/MWMD equal the batch metrics of the samples
//! received; samples sent while the service was down are reported as missing sequence
//! numbers; the service resumes from its saved state; `skylane fleet report` writes JSON,
//! Markdown and a PNG per route.

mod fleet_common;

use fleet_common::*;
use nalgebra::Point2;
use skylane_e2e::{bin, skylane};
use skylane_telemetry::simulate::{sample, SimSpec};
use std::path::Path;
use std::process::Command;

fn telemetry(routes: &Path, state: &Path, ep: &str) -> Proc {
    let mut c = Command::new(bin("skylane-telemetry"));
    c.args([
        "serve",
        "--listen",
        ep,
        "--snapshot-ms",
        "100",
        // The live view on any free ports (the defaults may be taken, or by another test).
        "--http",
        "127.0.0.1:0",
        "--foxglove",
        "127.0.0.1:0",
        "--routes-dir",
    ])
    .arg(routes)
    .arg("--state-dir")
    .arg(state);
    Proc::start(c, false)
}

fn simulate(routes: &Path, ep: &str, first: u64, end: u64, wait: bool, finish: bool) {
    let mut c = Command::new(bin("skylane-telemetry"));
    c.args([
        "simulate",
        "--route",
        "t1",
        "--drones",
        "2",
        "--prefix",
        "sim",
        "--rate-hz",
        "100",
    ])
    .args([
        "--first-seq",
        &first.to_string(),
        "--end-seq",
        &end.to_string(),
        "--connect",
        ep,
        "--routes-dir",
    ])
    .arg(routes);
    if wait {
        c.args(["--wait-subscriber-ms", "10000"]);
    }
    if finish {
        c.arg("--finish");
    }
    let out = c.output().expect("simulate");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
}

#[test]
fn metrics_gaps_restart_and_report() {
    let tmp = tempfile::tempdir().expect("tmp");
    let routes = write_route(tmp.path(), "t1");
    let state = tmp.path().join("state");
    let ep = free_endpoint();
    let mut tel = telemetry(&routes, &state, &ep);
    simulate(&routes, &ep, 0, 40, true, false);
    std::thread::sleep(std::time::Duration::from_millis(300));
    tel.terminate();
    // Sent while the service is down: nobody receives these.
    simulate(&routes, &ep, 40, 60, false, false);
    let _tel = telemetry(&routes, &state, &ep);
    simulate(&routes, &ep, 60, 100, true, true);
    std::thread::sleep(std::time::Duration::from_millis(300));

    let out_dir = tmp.path().join("report");
    let out = skylane()
        .args(["fleet", "report", "--connect", &ep, "--out"])
        .arg(&out_dir)
        .env("SKYLANE_FLEET_CONFIG", tmp.path().join("none.toml"))
        .env("SKYLANE_ROUTES_DIR", &routes)
        .output()
        .expect("report");
    let text = String::from_utf8_lossy(&out.stdout).to_string();
    assert!(
        out.status.success(),
        "{text}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let rep: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out_dir.join("report.json")).expect("json"))
            .expect("parse");
    assert!(out_dir.join("report.md").is_file());
    assert!(
        std::fs::metadata(out_dir.join("t1.png"))
            .expect("png")
            .len()
            > 1000
    );

    let route = skylane_core::Route::resolve("t1", &routes).expect("route");
    let spec = SimSpec {
        drones: vec![],
        route: route.clone(),
        flight_id: "f1".into(),
        rate_hz: 100.0,
        first_seq: 0,
        end_seq: 100,
        finish: true,
        model: None,
        wait_for_subscriber: None,
        lose: Vec::new(),
    };
    let flights = rep["flights"].as_array().expect("flights");
    assert_eq!(flights.len(), 2, "{text}");
    for f in flights {
        let id = f["drone_id"].as_str().expect("id");
        assert_eq!(
            f["missing"],
            serde_json::json!([{"start": 40, "end": 60}]),
            "{id}: {text}"
        );
        assert_eq!(f["missing_count"], 20);
        assert_eq!(f["samples"], 80);
        assert_eq!(f["state"], "done");
        // Recompute from the samples that were received.
        let pts: Vec<Point2<f64>> = (0..40)
            .chain(60..100)
            .map(|s| {
                let x = sample(&spec, id, s);
                Point2::new(x.pose.x, x.pose.y)
            })
            .collect();
        let mctd = skylane_core::mctd(&route.waypoints, &pts).expect("mctd");
        let mwmd = skylane_core::mwmd(&route.waypoints, &pts).expect("mwmd");
        assert!(
            (f["mctd_m"].as_f64().expect("mctd") - mctd).abs() < 1e-6,
            "{id}"
        );
        assert!(
            (f["mwmd_m"].as_f64().expect("mwmd") - mwmd).abs() < 1e-6,
            "{id}"
        );
    }
    assert_eq!(rep["fleet"]["missing"], 40);
    assert_eq!(rep["routes"][0]["route"], "t1");
    assert!(text.contains("fleet:"), "{text}");
}
