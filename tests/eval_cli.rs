//! End-to-end: `skylane collect` → `skylane train` → `skylane eval` on a short route with the
//! real VGG-16 backbone (imported by the set-up into `~/.skylane`, run by ONNX Runtime from
//! `ORT_DYLIB_PATH`). Checks that the metrics in `report.json` are those recomputed from the
//! flight logs' `/drone/pose`, that the oracle's are near zero, and that a model trained for
//! another route is refused by name.

use skylane_core::{mctd, mwmd, Route};
use skylane_e2e::{arg, skylane, skylane_ok};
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
    skylane_ok(&[
        "collect",
        "--route",
        arg(&route_a),
        "--aux-paths",
        "3",
        "--width",
        "128",
        "--height",
        "72",
        "--out",
        arg(&ds),
    ]);
    skylane_ok(&[
        "train",
        "--dataset",
        arg(&ds),
        "--head",
        "fcnn",
        "--input",
        "128x72",
        "--epochs",
        "5",
        "--out",
        arg(&model),
    ]);
    skylane_ok(&[
        "eval",
        "--route",
        arg(&route_a),
        "--model",
        arg(&model),
        "--random-start",
        "--out",
        arg(&out),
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
    // From a random start up to 1.4 m off a 35 m route, the first metres weigh in the
    // paper's MCTD (the segment between the two closest waypoints, not the nearest leg).
    assert!(om < 0.6 && oc < 0.6, "oracle MWMD {om} MCTD {oc}");

    // The model of route A flown on route B is refused, naming both routes.
    let refused = skylane()
        .args([
            "eval",
            "--route",
            arg(&route_b),
            "--model",
            arg(&model),
            "--out",
            arg(&dir.path().join("eval-b")),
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

/// `skylane reproduce` on a short route with a tiny plan: the page is written from the
/// records beside it, a second run reuses every evaluation, an evaluation recorded as flown by
/// other code is flown again, and with the work folder gone (a new machine) the records alone
/// stand: nothing is collected, trained or flown.
#[test]
fn reproduce_reuses_only_evaluations_of_this_code() {
    let dir = tempfile::tempdir().expect("tmp");
    let route = dir.path().join("a.toml");
    std::fs::write(&route, ROUTE_A).expect("route");
    let work = dir.path().join("work");
    let page = dir.path().join("docs/results.md");
    let args = [
        "reproduce",
        "--routes",
        arg(&route),
        "--fresh",
        "none",
        "--heads",
        "fcnn",
        "--aux-paths",
        "1",
        "--epochs",
        "2",
        "--width",
        "128",
        "--height",
        "72",
        "--runs",
        "1",
        "--work",
        arg(&work),
        "--results",
        arg(&page),
    ];
    let first = skylane().args(args).output().expect("run skylane");
    let err = String::from_utf8_lossy(&first.stderr);
    assert!(first.status.success(), "reproduce: {err}");
    assert!(
        !err.contains("XDG_RUNTIME_DIR"),
        "a headless run prints no display-probe errors: {err}"
    );
    let out = String::from_utf8_lossy(&first.stdout);
    assert!(out.contains("flew 2 evaluation(s)"), "{out}");
    let text = std::fs::read_to_string(&page).expect("page");
    assert!(text.contains("| eval-e2e-a | fcnn | nominal |"), "{text}");
    assert!(text.contains("| eval-e2e-a | fcnn | random |"), "{text}");
    assert!(text.contains("Command: `skylane reproduce"), "{text}");

    assert!(!text.contains("Not flown yet"), "{text}");

    let again = skylane_ok(&args);
    assert!(again.contains("flew 0 evaluation(s)"), "{again}");
    // The records sit beside the page; the page alone, from them: the same page.
    let records = dir.path().join("docs/results-records");
    assert!(records.join("runs").is_dir(), "records beside the page");
    let alone = dir.path().join("alone/results.md");
    skylane_ok(&[
        "reproduce",
        "--page-only",
        "--work",
        arg(&work),
        "--results",
        arg(&alone),
        "--records",
        arg(&records),
    ]);
    assert_eq!(
        std::fs::read_to_string(&alone).expect("page"),
        std::fs::read_to_string(&page).expect("page")
    );

    // Another code version flew the nominal evaluation: it is flown again, the other kept.
    let key = std::fs::read_dir(records.join("eval"))
        .expect("eval records")
        .flatten()
        .next()
        .expect("a configuration")
        .path();
    let report = key.join("eval-e2e-a-fcnn-nominal.json");
    assert!(
        key.join("eval-e2e-a-fcnn-nominal.png").is_file(),
        "the flights plot is recorded beside the report"
    );
    let mut r: serde_json::Value =
        serde_json::from_slice(&std::fs::read(&report).expect("report")).expect("json");
    r["code"]["flight_code_sha256"] = serde_json::json!("0".repeat(64));
    std::fs::write(&report, serde_json::to_vec(&r).expect("json")).expect("write");
    let third = skylane_ok(&args);
    assert!(third.contains("flew 1 evaluation(s)"), "{third}");
    let r: serde_json::Value =
        serde_json::from_slice(&std::fs::read(&report).expect("report")).expect("json");
    assert_ne!(r["code"]["flight_code_sha256"], "0".repeat(64));

    // A new machine: no work folder, the records only. Nothing is done again, and the page
    // still shows both evaluations with their flights.
    std::fs::remove_dir_all(&work).expect("remove the work folder");
    let fourth = skylane_ok(&args);
    assert!(
        fourth.contains("collected 0 dataset(s), trained 0 model(s), flew 0 evaluation(s)"),
        "{fourth}"
    );
    let text = std::fs::read_to_string(&page).expect("page");
    assert!(text.contains("| eval-e2e-a | fcnn | random |"), "{text}");
    assert!(text.contains("eval-e2e-a-fcnn-nominal.png"), "{text}");
    assert!(!work.join("datasets").exists(), "nothing collected");

    // Records flown on another backbone of the same id are refused, not mixed under this
    // backbone's sha256 (and the record is left as it was).
    let rec_file = std::fs::read_dir(records.join("runs"))
        .expect("runs")
        .flatten()
        .next()
        .expect("a record")
        .path();
    let mut rec: serde_json::Value =
        serde_json::from_slice(&std::fs::read(&rec_file).expect("record")).expect("json");
    rec["backbone_sha256"] = serde_json::json!("0".repeat(64));
    let before = serde_json::to_vec(&rec).expect("json");
    std::fs::write(&rec_file, &before).expect("write");
    let refused = skylane().args(args).output().expect("run skylane");
    let err = String::from_utf8_lossy(&refused.stderr);
    assert!(
        !refused.status.success(),
        "another backbone's records are refused"
    );
    assert!(
        err.contains(&"0".repeat(64)) && err.contains("--records"),
        "names the recorded backbone and a way out: {err}"
    );
    assert_eq!(std::fs::read(&rec_file).expect("record"), before);
}
