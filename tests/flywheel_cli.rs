//! End-to-end: the flywheel's pieces on a short route with the real VGG-16 backbone.
//! `skylane collect` → `skylane train` → `skylane eval` (random starts: the model's own
//! flights) → `skylane dataset from-flights` (their kept frames, labelled from the logged
//! poses) → `skylane train` on the envelope and the flights, warm-started → `skylane eval`
//! of the new model; then one iteration of `skylane flywheel`, whose record must agree with
//! the flight logs it names.

use skylane_core::{mctd, Route};
use skylane_e2e::{arg, skylane_ok};
use std::path::{Path, PathBuf};

/// One corner (15 m north, 10 m east) in the blocks world.
const ROUTE: &str = r#"
name = "flywheel-e2e"
world = { kind = "blocks", seed = 1 }
waypoints = [[-18.49, -52.72], [-18.49, -37.72], [-8.49, -37.72]]
"#;

fn json(p: &Path) -> serde_json::Value {
    serde_json::from_slice(&std::fs::read(p).unwrap_or_else(|e| panic!("{}: {e}", p.display())))
        .expect("JSON")
}

#[test]
fn flights_become_a_dataset_a_warm_retraining_and_a_flywheel_iteration() {
    let dir = tempfile::tempdir().expect("tmp");
    let route_file = dir.path().join("r.toml");
    std::fs::write(&route_file, ROUTE).expect("route");
    let route = Route::load(&route_file).expect("route");
    let env = dir.path().join("env.mcap");
    let m0 = dir.path().join("m0");
    skylane_ok(&[
        "collect",
        "--route",
        arg(&route_file),
        "--aux-paths",
        "2",
        "--width",
        "128",
        "--height",
        "72",
        "--out",
        arg(&env),
    ]);
    skylane_ok(&[
        "train",
        "--dataset",
        arg(&env),
        "--head",
        "fcnn",
        "--input",
        "128x72",
        "--epochs",
        "5",
        "--out",
        arg(&m0),
    ]);
    assert!(
        !m0.join("training.json").exists(),
        "one dataset, no warm start: no record"
    );

    // The model's own flights from two random starts.
    let ev0 = dir.path().join("eval0");
    skylane_ok(&[
        "eval",
        "--route",
        arg(&route_file),
        "--model",
        arg(&m0),
        "--runs",
        "2",
        "--random-start",
        "--seed",
        "7",
        "--out",
        arg(&ev0),
    ]);
    let logs: Vec<PathBuf> = (0..2)
        .map(|i| ev0.join(format!("model-run{i}.mcap")))
        .collect();
    let kept: u64 = logs
        .iter()
        .map(|l| skylane_flight::read_flight_log(l).expect("log").images)
        .sum();
    assert!(kept >= 4, "the flights kept {kept} frames");

    // Their kept frames, labelled.
    let flights_ds = dir.path().join("flights.mcap");
    let out = skylane_ok(&[
        "dataset",
        "from-flights",
        "--route",
        arg(&route_file),
        "--flights",
        arg(&logs[0]),
        arg(&logs[1]),
        "--out",
        arg(&flights_ds),
    ]);
    assert!(out.contains(&format!("{kept} frames")), "{out}");
    let reader = skylane_dataset::DatasetReader::open(&flights_ds).expect("dataset");
    assert_eq!(reader.len() as u64, kept);
    let sources = skylane_dataset::provenance::flight_sources(reader.meta()).expect("sources");
    assert_eq!(sources.len(), 2);
    let m0_sha = skylane_models::artifact::read_manifest(&m0).expect("m0").1;
    for (i, src) in sources.iter().enumerate() {
        assert_eq!(src.path, i as u32 + 1);
        assert_eq!(
            src.model_sha256, m0_sha,
            "the flights name the model that flew them"
        );
        assert_eq!(
            src.log_sha256,
            skylane_dataset::sha256_file(&logs[i]).expect("sha")
        );
    }

    // Retrained on the envelope and the flights, warm-started from m0.
    let m1 = dir.path().join("m1");
    let out = skylane_ok(&[
        "train",
        "--dataset",
        arg(&env),
        "--dataset",
        arg(&flights_ds),
        "--init",
        arg(&m0),
        "--head",
        "fcnn",
        "--input",
        "128x72",
        "--epochs",
        "3",
        "--out",
        arg(&m1),
    ]);
    assert!(out.contains("warm-started from model"), "{out}");
    let rec = json(&m1.join("training.json"));
    assert_eq!(rec["init_model_sha256"], m0_sha.as_str());
    assert_eq!(rec["datasets"].as_array().expect("datasets").len(), 2);
    assert_eq!(
        rec["datasets"][1]["flights"]
            .as_array()
            .expect("flights")
            .len(),
        2
    );
    let (man, _) = skylane_models::artifact::read_manifest(&m1).expect("m1");
    let record: skylane_models::pipeline::TrainingRecord =
        serde_json::from_value(rec).expect("record");
    assert_eq!(man.dataset_sha256, record.digest().expect("digest"));
    let ev1 = dir.path().join("eval1");
    skylane_ok(&[
        "eval",
        "--route",
        arg(&route_file),
        "--model",
        arg(&m1),
        "--runs",
        "1",
        "--out",
        arg(&ev1),
    ]);
    assert!(
        json(&ev1.join("report.json"))["per_run"][0]["steps"]
            .as_u64()
            .expect("steps")
            > 10
    );

    // A fleet of two drones on the route, its keys, and a store whose current version is
    // m0: the flywheel publishes its model as a canary on one of them.
    let keys = dir.path().join("keys");
    skylane_ok(&["keys", "init", arg(&keys)]);
    let store = dir.path().join("store");
    let fleet = dir.path().join("fleet.toml");
    let d = dir.path().display();
    std::fs::write(
        &fleet,
        format!(
            "[keys]\ndir = \"{d}/keys\"\n[zenoh]\nrouter = \"tls/127.0.0.1:9\"\n\
             certs = \"{d}/certs\"\nrouter_config = \"{d}/router.json5\"\n\
             [registry]\nstore = \"{d}/store\"\n[telemetry]\nstate_dir = \"{d}/tel\"\n\
             routes_dir = \"{d}\"\n\
             [[drone]]\nid = \"fw-1\"\nroute = \"flywheel-e2e\"\n\
             [[drone]]\nid = \"fw-2\"\nroute = \"flywheel-e2e\"\n"
        ),
    )
    .expect("fleet.toml");
    let publish = ["--fleet", arg(&fleet)];
    skylane_ok(
        &[
            &["registry", "publish", "--route", "flywheel-e2e", arg(&m0)][..],
            &publish,
        ]
        .concat(),
    );
    // A typo in the publishing settings is refused before the first flight, not after hours.
    let refused = skylane_e2e::skylane()
        .args(["flywheel", "--route", arg(&route_file), "--model", arg(&m0)])
        .args([
            "--out",
            arg(&dir.path().join("never")),
            "--publish-canary",
            "1",
        ])
        .args(["--fleet", arg(&dir.path().join("no-such-fleet.toml"))])
        .output()
        .expect("run");
    assert!(!refused.status.success());
    let why = String::from_utf8_lossy(&refused.stderr);
    assert!(
        why.contains("--publish-canary") && why.contains("no-such-fleet.toml"),
        "{why}"
    );
    assert!(!dir.path().join("never").exists(), "nothing flown");

    // One flywheel iteration: its figures are those of the flight logs it names; its
    // model goes out as a canary on one drone of two.
    let fw = dir.path().join("fw");
    let out = skylane_ok(&[
        "flywheel",
        "--route",
        arg(&route_file),
        "--model",
        arg(&m0),
        "--envelope",
        arg(&env),
        "--iterations",
        "1",
        "--train-flights",
        "2",
        "--eval-flights",
        "1",
        "--epochs",
        "2",
        "--image-every",
        "2",
        "--out",
        arg(&fw),
        "--publish-canary",
        "1",
        "--fleet",
        arg(&fleet),
    ]);
    assert!(out.contains("iteration 1:"), "{out}");
    assert!(
        out.contains("canary: version 2 goes to 1 of the route's 2 drone(s)"),
        "{out}"
    );
    let fwr = json(&fw.join("flywheel.json"));
    let its = fwr["iterations"].as_array().expect("iterations");
    assert_eq!(its.len(), 2);
    assert_eq!(its[0]["model_sha256"], m0_sha.as_str());
    let it1 = &its[1];
    let retr = &it1["retraining"];
    assert_eq!(retr["trained_on"].as_array().expect("trained_on").len(), 2);
    let ds =
        skylane_dataset::DatasetReader::open(Path::new(retr["dataset"].as_str().expect("dataset")))
            .expect("flywheel dataset");
    assert_eq!(
        ds.len() as u64,
        retr["dataset_frames"].as_u64().expect("frames")
    );
    for f in it1["train_flights"].as_array().expect("train flights") {
        let log = skylane_flight::read_flight_log(Path::new(f["log"].as_str().expect("log")))
            .expect("log");
        // Every other step's frame is kept (--image-every 2).
        let steps = log.poses.len() as u64 - 1;
        assert_eq!(log.images, steps.div_ceil(2), "kept frames");
    }
    let e = &it1["evaluation"]["flights"][0];
    let pos = skylane_eval::run::read_log_positions(Path::new(e["log"].as_str().expect("log")))
        .expect("eval log");
    let m = mctd(&route.waypoints, &pos).expect("mctd");
    assert!((m - e["mctd_m"].as_f64().expect("mctd")).abs() < 1e-6);
    let model1 = PathBuf::from(it1["model"].as_str().expect("model"));
    let (m1m, m1sha) = skylane_models::artifact::read_manifest(&model1).expect("flywheel model");
    assert_eq!(m1sha, it1["model_sha256"].as_str().expect("sha"));
    assert_eq!(m1m.route, "flywheel-e2e");
    // The registry's version 2 is the flywheel's model, a canary beside the stable v1.
    let listing = skylane_registry::Store::open(&store)
        .expect("store")
        .list()
        .expect("list");
    let versions = &listing.routes[0].versions;
    assert_eq!(versions.len(), 2);
    let v2 = &versions[1];
    assert_eq!(v2.version, 2);
    assert_eq!(v2.model.weights_sha256, m1m.weights_sha256);
    assert_eq!(v2.model.dataset_sha256, m1m.dataset_sha256);
    let c = v2.canary.as_ref().expect("a canary candidate");
    assert_eq!((c.stable_version, c.drones.len()), (1, 1));
    assert!(it1["total_s"].as_f64().expect("time") > 0.0);
}
