//! End-to-end: `skylane collect` → `skylane train` → `skylane eval` on a short route with the
//! real VGG-16 backbone (imported by the set-up into `~/.skylane`, run by ONNX Runtime from
//! `ORT_DYLIB_PATH`). Checks that the metrics in `report.json` are those recomputed from the
//! flight logs' `/drone/pose`, that the oracle's are near zero, and that a model trained for
//! another route is refused by name.

use skylane_core::{mctd, mwmd, Route};
use skylane_e2e::skylane;
use std::path::Path;

/// Two legs (20 m north, 15 m east) in the blocks world.
const ROUTE_A: &str = r#"
name = "eval-e2e-a"
world = { kind = "blocks", seed = 1 }
waypoints = [[-18.49, -52.72], [-18.49, -32.72], [-3.49, -32.72]]
"#;

/// Another route (same world, other waypoints).
const ROUTE_B: &str = r#"
name = "eval-e2e-b"
world = { kind = "blocks", seed = 1 }
waypoints = [[-18.49, -52.72], [-18.49, -37.72]]
"#;

fn run_ok(args: &[&str]) -> String {
    let out = skylane().args(args).output().expect("run skylane");
    assert!(
        out.status.success(),
        "skylane {}: {}",
        args.join(" "),
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).into_owned()
}

fn s(p: &Path) -> &str {
    p.to_str().expect("utf-8 temp path")
}

#[test]
fn eval_report_matches_its_flight_logs_and_refuses_another_routes_model() {
    let dir = tempfile::tempdir().expect("tmp");
    let route_a = dir.path().join("a.toml");
    let route_b = dir.path().join("b.toml");
    std::fs::write(&route_a, ROUTE_A).expect("route a");
    std::fs::write(&route_b, ROUTE_B).expect("route b");
    let ds = dir.path().join("a.mcap");
    let model = dir.path().join("model-a");
    let out = dir.path().join("eval");
    run_ok(&[
        "collect",
        "--route",
        s(&route_a),
        "--aux-paths",
        "3",
        "--width",
        "128",
        "--height",
        "72",
        "--out",
        s(&ds),
    ]);
    run_ok(&[
        "train",
        "--dataset",
        s(&ds),
        "--head",
        "fcnn",
        "--input",
        "128x72",
        "--epochs",
        "5",
        "--out",
        s(&model),
    ]);
    run_ok(&[
        "eval",
        "--route",
        s(&route_a),
        "--model",
        s(&model),
        "--random-start",
        "--out",
        s(&out),
    ]);

    let report: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("report.json")).expect("report.json"))
            .expect("report is JSON");
    assert_eq!(report["route"], "eval-e2e-a");
    assert_eq!(report["runs"], 1);
    assert!(out.join("flights.png").is_file(), "Figure 3 style plot");
    let route = Route::load(&route_a).expect("route");
    let check_runs = |runs: &serde_json::Value, who: &str| {
        let runs = runs.as_array().expect("per_run");
        assert_eq!(runs.len(), 1, "{who}");
        for r in runs {
            let log = r["log"].as_str().expect("log path");
            let pos = skylane_eval::run::read_log_positions(Path::new(log)).expect("flight log");
            assert!(pos.len() > 10, "{who}: {} poses", pos.len());
            let a = mwmd(&route.waypoints, &pos).expect("mwmd");
            let b = mctd(&route.waypoints, &pos).expect("mctd");
            let (ra, rb) = (
                r["mwmd_m"].as_f64().expect("mwmd_m"),
                r["mctd_m"].as_f64().expect("mctd_m"),
            );
            assert!(
                (a - ra).abs() < 1e-6,
                "{who}: MWMD {a} from the log vs {ra}"
            );
            assert!(
                (b - rb).abs() < 1e-6,
                "{who}: MCTD {b} from the log vs {rb}"
            );
        }
    };
    check_runs(&report["per_run"], "model");
    let baselines = report["baselines"].as_array().expect("baselines");
    let oracle = baselines
        .iter()
        .find(|b| b["pilot"] == "oracle")
        .expect("oracle baseline");
    check_runs(&oracle["per_run"], "oracle");
    assert_eq!(oracle["completed"], 1);
    let (om, oc) = (
        oracle["mwmd_m"].as_f64().expect("oracle mwmd"),
        oracle["mctd_m"].as_f64().expect("oracle mctd"),
    );
    assert!(om < 0.6 && oc < 0.4, "oracle MWMD {om} MCTD {oc}");

    // The model of route A flown on route B is refused, naming both routes.
    let refused = skylane()
        .args([
            "eval",
            "--route",
            s(&route_b),
            "--model",
            s(&model),
            "--out",
            s(&dir.path().join("eval-b")),
        ])
        .output()
        .expect("run skylane");
    assert!(
        !refused.status.success(),
        "another route's model must be refused"
    );
    let err = String::from_utf8_lossy(&refused.stderr);
    assert!(
        err.contains("eval-e2e-a") && err.contains("eval-e2e-b"),
        "error names both routes: {err}"
    );
}
