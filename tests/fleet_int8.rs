//! The INT8 backbone through the fleet, all as real processes on loopback: a tiny
//! VGG-shaped backbone is quantized with `skylane backbone quantize` on a dataset from
//! `skylane collect`, heads are trained on each backbone with `skylane train --backbone`,
//! and under one registry
//! - a drone flying INT8 (`skylane drone --backbone int8`) refuses the fp32-trained model
//!   the registry serves, then flies the INT8-trained version once it is published;
//! - a drone flying fp32 refuses that INT8-trained version;
//! - the inference process given a fixed model trained on the other backbone refuses it.

mod drone_common;
mod fleet_common;
mod follow_common;

use drone_common::{summary, unique_id, wait_output};
use fleet_common::Proc;
use follow_common::*;
use skylane_e2e::{bin, skylane};
use std::path::Path;
use std::time::{Duration, Instant};

const FLIGHT_WAIT: Duration = Duration::from_secs(60);

/// `skylane train` of an FCNN at the test frame size on `backbone`; returns the manifest.
fn train_on(home: &Path, ds: &Path, out: &Path, backbone: &str) -> serde_json::Value {
    let o = skylane()
        .args(["train", "--head", "fcnn", "--epochs", "5", "--grid", "1x2"])
        .args(["--input", &format!("{}x{}", FRAME.0, FRAME.1)])
        .args(["--backbone", backbone, "--dataset"])
        .arg(ds)
        .arg("--out")
        .arg(out)
        .env("SKYLANE_HOME", home)
        .env("ORT_DYLIB_PATH", ort_library())
        .output()
        .expect("train");
    assert!(
        o.status.success(),
        "train on {backbone}: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    serde_json::from_slice(&std::fs::read(out.join("manifest.json")).expect("manifest"))
        .expect("manifest JSON")
}

/// Waits until `log` has a line with all of `what`.
fn wait_for_line(log: &Path, what: &[&str], timeout: Duration) -> String {
    let t0 = Instant::now();
    loop {
        let hit = lines_with(log, what[0])
            .into_iter()
            .find(|l| what.iter().all(|w| l.contains(w)));
        if let Some(l) = hit {
            return l;
        }
        assert!(
            t0.elapsed() < timeout,
            "no line with {what:?} in {} within {timeout:?}:\n{}",
            log.display(),
            std::fs::read_to_string(log).unwrap_or_default()
        );
        std::thread::sleep(Duration::from_millis(100));
    }
}

#[test]
fn drones_fly_only_models_of_their_own_backbone() {
    let tmp = tempfile::tempdir().expect("tmp");
    let t = tmp.path();
    let home = t.join("home");
    let fp32_sha = tiny_store(&home, 5);
    let routes = t.join("routes");
    let route_file = straight_route(&routes, "e2e-q", 6.0);
    let ds = t.join("ds.mcap");
    collect(&route_file, 2, &ds);

    let o = skylane()
        .args(["backbone", "quantize", "--frames", "16", "--calibrate"])
        .arg(&ds)
        .env("SKYLANE_HOME", &home)
        .env("ORT_DYLIB_PATH", ort_library())
        .output()
        .expect("quantize");
    let out = String::from_utf8_lossy(&o.stdout).to_string();
    assert!(
        o.status.success(),
        "quantize: {out}{}",
        String::from_utf8_lossy(&o.stderr)
    );
    let int8_sha = out
        .lines()
        .find_map(|l| l.strip_prefix("sha256  "))
        .expect("the INT8 sha256")
        .trim()
        .to_string();
    assert_ne!(int8_sha, fp32_sha);
    assert!(out.contains("vgg16-int8-unverified"), "{out}");
    let o = skylane()
        .args(["backbone", "list"])
        .env("SKYLANE_HOME", &home)
        .output()
        .expect("list");
    let list = String::from_utf8_lossy(&o.stdout).to_string();
    assert!(
        list.contains(&format!(
            "{int8_sha} int8 vgg16-int8-unverified parent {fp32_sha}"
        )),
        "{list}"
    );

    let m_fp32 = t.join("m-fp32");
    let m_int8 = t.join("m-int8");
    let mf = train_on(&home, &ds, &m_fp32, "fp32");
    let mq = train_on(&home, &ds, &m_int8, "int8");
    assert_eq!(mf["backbone"]["sha256"], fp32_sha.as_str());
    assert_eq!(mq["backbone"]["sha256"], int8_sha.as_str());

    // A fixed model of the other backbone: the inference process refuses it at once.
    let o = std::process::Command::new(bin("skylane-inference"))
        .args(["--id", &unique_id("q0"), "--backbone", "int8", "--model"])
        .arg(&m_fp32)
        .args(["--frame-width", &FRAME.0.to_string()])
        .args(["--frame-height", &FRAME.1.to_string()])
        .env("SKYLANE_HOME", &home)
        .env("ORT_DYLIB_PATH", ort_library())
        .output()
        .expect("inference");
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success());
    assert!(
        err.contains("trained on backbone") && err.contains(&fp32_sha) && err.contains(&int8_sha),
        "{err}"
    );

    // The registry serves the fp32-trained model as version 1.
    let keys = t.join("keys");
    init_keys(&keys);
    let store = t.join("store");
    let [reg_ep] = free_endpoints();
    let _reg = Proc::start(registry(&store, &reg_ep), false);
    publish(&store, &keys, &reg_ep, "e2e-q", &m_fp32);
    let follow = |c: &mut std::process::Command, id: &str| {
        c.env("SKYLANE_FLEET_CONFIG", "/nonexistent/fleet.toml")
            .args(["--route", "e2e-q", "--routes-dir"])
            .arg(&routes)
            .args(["--registry", &reg_ep, "--public-key"])
            .arg(&keys)
            .arg("--cache")
            .arg(t.join(format!("cache-{id}")))
            .arg("--no-telemetry");
    };

    // An INT8 drone refuses it, then flies version 2, trained on INT8.
    let id = unique_id("q1");
    let log = t.join("q1.log");
    let mut c = drone(&home, &id, &t.join("q1.mcap"), &log);
    follow(&mut c, &id);
    let child = c
        .args([
            "--backbone",
            "int8",
            "--max-steps",
            "6",
            "--startup-timeout-s",
            "60",
        ])
        .spawn()
        .expect("drone");
    let refused = wait_for_line(
        &log,
        &["model refused", "backbone"],
        Duration::from_secs(30),
    );
    assert!(
        refused.contains(&fp32_sha) && refused.contains(&int8_sha),
        "{refused}"
    );
    eprintln!("the INT8 drone: {refused}");
    let v2 = publish(&store, &keys, &reg_ep, "e2e-q", &m_int8);
    assert!(v2.contains("version 2"), "{v2}");
    let (st, stdout, _) = wait_output(child, FLIGHT_WAIT);
    assert!(
        st.success(),
        "INT8 drone: {}",
        std::fs::read_to_string(&log).unwrap_or_default()
    );
    assert_eq!(summary(&stdout)["steps"], 6);
    let flight = skylane_flight::read_flight_log(&t.join("q1.mcap")).expect("flight log");
    let v2_sha = skylane_registry::Store::open(&store)
        .expect("store")
        .current("e2e-q")
        .expect("current")
        .expect("a version")
        .body_unverified()
        .expect("body")
        .artifact_sha256;
    assert_eq!(flight.commands.len(), 6);
    assert!(
        flight
            .commands
            .iter()
            .all(|(_, c)| c.model_sha256 == v2_sha),
        "every command from the INT8-trained version"
    );

    // An fp32 drone refuses the INT8-trained version (and has nothing to fly).
    let id = unique_id("q2");
    let log = t.join("q2.log");
    let mut c = drone(&home, &id, &t.join("q2.mcap"), &log);
    follow(&mut c, &id);
    let mut child = c
        .args(["--max-steps", "2", "--startup-timeout-s", "30"])
        .spawn()
        .expect("drone");
    let refused = wait_for_line(
        &log,
        &["model refused", "backbone"],
        Duration::from_secs(30),
    );
    assert!(
        refused.contains(&int8_sha) && refused.contains(&fp32_sha),
        "{refused}"
    );
    eprintln!("the fp32 drone: {refused}");
    assert!(
        lines_with(&log, "model ready").is_empty(),
        "an fp32 drone loaded a model"
    );
    let _ = child.kill();
    let _ = child.wait();
}
