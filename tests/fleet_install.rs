//! Install only what loads, through the registry path (publish → follower → inference),
//! with real processes: a drone follows its route's model in the registry and flies v1;
//! v2 (a head weights file corrupted before signing) and v3 (a head whose shape is not its
//! manifest's) pass every signature and hash check but do not load: both are refused
//! (`load_failed`, in every telemetry sample from then on and in the fleet report), v1
//! keeps flying with no frame unanswered, the cache's last good model stays v1 while the
//! rollback floor rises to v3, and a restarted drone boots v1 from its cache, not the
//! broken model the registry still serves. By then v1's signed manifest has expired: the
//! drone flies it anyway and its telemetry and the report say `stale`.

mod drone_common;
mod fleet_common;
mod follow_common;

use drone_common::{summary, unique_id, wait_output};
use fleet_common::Proc;
use follow_common::*;
use skylane_core::wire::{FlightState, ModelRefusal, RefusalKind};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

const FLIGHT_WAIT: Duration = Duration::from_secs(120);

/// A copy of model folder `from` in `to`, changed by `edit(head bytes, manifest JSON)`.
fn broken_copy(
    from: &Path,
    to: &Path,
    edit: impl FnOnce(&mut Vec<u8>, &mut serde_json::Value),
) -> PathBuf {
    std::fs::create_dir_all(to).expect("mk");
    let mut head = std::fs::read(from.join("head.safetensors")).expect("head");
    let mut manifest: serde_json::Value =
        serde_json::from_slice(&std::fs::read(from.join("manifest.json")).expect("manifest"))
            .expect("manifest JSON");
    edit(&mut head, &mut manifest);
    std::fs::write(to.join("head.safetensors"), &head).expect("w");
    std::fs::write(
        to.join("manifest.json"),
        serde_json::to_vec_pretty(&manifest).expect("json"),
    )
    .expect("w");
    to.to_path_buf()
}

/// Waits until a line of `log` holds every one of `what`; returns it.
fn wait_line(log: &Path, what: &[&str], timeout: Duration) -> String {
    let deadline = Instant::now() + timeout;
    loop {
        if let Some(l) = lines_with(log, what[0])
            .into_iter()
            .find(|l| what.iter().all(|w| l.contains(w)))
        {
            return l;
        }
        assert!(
            Instant::now() < deadline,
            "no line with {what:?} in {}:\n{}",
            log.display(),
            std::fs::read_to_string(log).unwrap_or_default()
        );
        std::thread::sleep(Duration::from_millis(50));
    }
}

#[test]
fn a_signed_model_that_does_not_load_is_refused_the_last_good_one_flies_and_boots() {
    let tmp = tempfile::tempdir().expect("tmp");
    let t = tmp.path();
    let home = t.join("home");
    tiny_store(&home, 5);
    let routes = t.join("routes");
    let route_file = straight_route(&routes, "e2e-install", 12.0);
    let ds = t.join("ds.mcap");
    collect(&route_file, 1, &ds);
    let m1 = t.join("m1");
    train(&home, &ds, &m1, 1);
    // Corrupted before signing: the head cut in half (the manifest names the cut file's
    // sha256, so the registry, the signature and every hash agree).
    let m2 = broken_copy(&m1, &t.join("m2"), |head, m| {
        head.truncate(head.len() / 2);
        m["weights_sha256"] = skylane_registry::archive::sha256_hex(head).into();
    });
    // A head whose shape is not its manifest's.
    let m3 = broken_copy(&m1, &t.join("m3"), |_, m| {
        m["hidden"] = serde_json::json!([7]);
    });

    let keys = t.join("keys");
    init_keys(&keys);
    let [reg_ep, tel_ep] = free_endpoints();
    let store = t.join("store");
    let _reg = Proc::start(registry(&store, &reg_ep), false);
    let _tel = Proc::start(telemetry(&routes, &t.join("state"), &tel_ep), false);
    // v1 valid for a short while: the restarted drone below flies it past its expiry.
    let valid = Duration::from_secs(20);
    let o = skylane_e2e::skylane()
        .args([
            "registry",
            "publish",
            "--route",
            "e2e-install",
            "--expires-in",
            "20s",
        ])
        .arg("--store")
        .arg(&store)
        .arg("--keys")
        .arg(&keys)
        .args(["--connect", &reg_ep])
        .arg(&m1)
        .env("SKYLANE_FLEET_CONFIG", "/nonexistent/fleet.toml")
        .output()
        .expect("publish");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let expires = Instant::now() + valid;
    let sha1 = skylane_registry::Store::open(&store)
        .expect("store")
        .current("e2e-install")
        .expect("current")
        .expect("v1")
        .body_unverified()
        .expect("body")
        .artifact_sha256;

    let id = unique_id("install");
    let cache = t.join("cache");
    let fly = |log: &Path, stderr: &Path, extra: &[&str]| {
        drone(&home, &id, log, stderr)
            .env("SKYLANE_FLEET_CONFIG", "/nonexistent/fleet.toml")
            .args(["--route", "e2e-install", "--routes-dir"])
            .arg(&routes)
            .args(["--registry", &reg_ep, "--public-key"])
            .arg(&keys)
            .arg("--cache")
            .arg(&cache)
            .args(["--connect", &tel_ep])
            .args(extra)
            .spawn()
            .expect("drone")
    };
    let (log1, err1) = (t.join("flight-1.mcap"), t.join("drone-1.log"));
    let child = fly(&log1, &err1, &["--clock", "real-time", "--max-steps", "80"]);
    wait_line(&err1, &["model ready", "version=1"], FLIGHT_WAIT);
    // Mid-flight: v2 and v3, both refused as they fail to load.
    for (dir, v) in [(&m2, "version=2"), (&m3, "version=3")] {
        publish(&store, &keys, &reg_ep, "e2e-install", dir);
        let l = wait_line(
            &err1,
            &["model refused: it does not load", v],
            Duration::from_secs(20),
        );
        assert!(l.contains("load_failed"), "{l}");
    }
    let (st, out, _) = wait_output(child, FLIGHT_WAIT);
    let text = std::fs::read_to_string(&err1).unwrap_or_default();
    assert!(st.success(), "drone failed:\n{text}");
    let s = summary(&out);
    assert_eq!(s["commands_refused"], 0, "{s}");
    // v1 answered every frame from its first command on; no failsafe.
    let flight = skylane_flight::read_flight_log(&log1).expect("flight log");
    let id1 = flight.info.as_ref().expect("flight info").flight_id.clone();
    assert!(flight.commands.len() > 20, "{s}");
    assert!(
        flight.commands.iter().all(|(_, c)| c.model_sha256 == sha1),
        "only v1 flew"
    );
    let first = flight.commands[0].1.frame_seq as usize;
    let states: Vec<FlightState> = flight
        .telemetry
        .iter()
        .skip(first)
        .map(|s| s.state)
        .collect();
    assert!(!states.contains(&FlightState::Failsafe), "{states:?}");
    // Telemetry said so: no refusal, then v2's, then v3's, to the last sample (in that
    // order; the flight may take off after either refusal).
    let refused = |v| {
        Some(ModelRefusal {
            version: Some(v),
            kind: RefusalKind::LoadFailed,
        })
    };
    let seen: Vec<_> = flight
        .telemetry
        .iter()
        .map(|s| s.model_status.refused)
        .collect();
    let rank = |r: &Option<ModelRefusal>| match r {
        None => 0,
        r if *r == refused(2) => 1,
        r if *r == refused(3) => 2,
        other => panic!("unexpected refusal {other:?}"),
    };
    assert!(
        seen.windows(2).all(|w| rank(&w[0]) <= rank(&w[1])),
        "{seen:?}"
    );
    assert_eq!(seen.last().copied().flatten(), refused(3), "{seen:?}");
    assert!(
        lines_with(&err1, "model ready")
            .iter()
            .all(|l| !l.contains("version=2") && !l.contains("version=3")),
        "{text}"
    );
    // The cache: the last good model is v1; the floor is v3 (no replay of v1/v2 later).
    let current: serde_json::Value =
        serde_json::from_slice(&std::fs::read(cache.join("current.json")).expect("current.json"))
            .expect("json");
    let body: serde_json::Value =
        serde_json::from_str(current["body"].as_str().expect("body")).expect("body JSON");
    assert_eq!(body["version"], 1);
    let trust: serde_json::Value =
        serde_json::from_slice(&std::fs::read(cache.join("trust.json")).expect("trust.json"))
            .expect("json");
    assert_eq!(trust["routes"]["e2e-install"]["version"], 3);

    // Restarted with the registry still serving v3, once v1's manifest has expired: boots
    // v1 from the cache and flies it, stale.
    std::thread::sleep(expires.saturating_duration_since(Instant::now()) + Duration::from_secs(1));
    let (log2, err2) = (t.join("flight-2.mcap"), t.join("drone-2.log"));
    let child = fly(&log2, &err2, &["--max-steps", "8"]);
    let (st, out, _) = wait_output(child, FLIGHT_WAIT);
    let text = std::fs::read_to_string(&err2).unwrap_or_default();
    assert!(st.success(), "restarted drone failed:\n{text}");
    assert_eq!(summary(&out)["steps"], 8);
    let l = wait_line(&err2, &["model ready", "version=1"], Duration::from_secs(1));
    assert!(l.contains("from_cache=true"), "{l}");
    let flight = skylane_flight::read_flight_log(&log2).expect("flight log");
    let id2 = flight.info.as_ref().expect("flight info").flight_id.clone();
    assert_eq!(flight.commands.len(), 8);
    assert!(flight.commands.iter().all(|(_, c)| c.model_sha256 == sha1));
    let first = flight.commands[0].1.frame_seq as usize;
    let stale: Vec<bool> = flight
        .telemetry
        .iter()
        .skip(first)
        .map(|s| s.model_status.stale)
        .collect();
    assert!(
        !stale.is_empty() && stale.iter().all(|s| *s),
        "stale: {stale:?}"
    );
    // The fleet report: the first flight's last refusal, the second flight stale.
    std::thread::sleep(Duration::from_millis(500));
    let rep = report(&tel_ep, &routes, &t.join("report"));
    let flights = rep["flights"].as_array().expect("flights");
    assert_eq!(flights.len(), 2, "{rep}");
    let flight_of = |id: &str| {
        flights
            .iter()
            .find(|f| f["flight_id"] == id)
            .unwrap_or_else(|| panic!("no flight {id}: {rep}"))
    };
    let (first, second) = (flight_of(&id1), flight_of(&id2));
    assert_eq!(second["model_status"]["stale"], true, "{second}");
    assert_eq!(
        first["model_status"]["refused"],
        serde_json::json!({"version": 3, "kind": "load_failed"}),
        "{first}"
    );
}

/// A drone whose registry is unreachable (nothing listens on its endpoint) and whose cache
/// is empty has no model: it waits its named wait for the inference to answer the probe
/// frame, then refuses to take off, says why, and flies no step (no failsafe flight, no
/// flight log).
#[test]
fn a_drone_whose_registry_is_unreachable_refuses_to_take_off() {
    let tmp = tempfile::tempdir().expect("tmp");
    let t = tmp.path();
    let home = t.join("home");
    vgg16_store(&home);
    let routes = t.join("routes");
    straight_route(&routes, "e2e-unreachable", 12.0);
    let keys = t.join("keys");
    init_keys(&keys);
    let unreachable = fleet_common::free_endpoint();
    let (log, err) = (t.join("flight.mcap"), t.join("drone.log"));
    let started = Instant::now();
    let child = drone(&home, &unique_id("unreachable"), &log, &err)
        .env("SKYLANE_FLEET_CONFIG", "/nonexistent/fleet.toml")
        .args(["--route", "e2e-unreachable", "--routes-dir"])
        .arg(&routes)
        .args(["--registry", &unreachable, "--public-key"])
        .arg(&keys)
        .arg("--cache")
        .arg(t.join("cache"))
        .args(["--no-telemetry", "--clock", "real-time"])
        .args(["--startup-timeout-s", "4"])
        .spawn()
        .expect("drone");
    let (st, out, _) = wait_output(child, Duration::from_secs(90));
    let text = std::fs::read_to_string(&err).unwrap_or_default();
    assert!(
        !st.success(),
        "a drone without a model must not fly:\n{text}"
    );
    assert!(
        text.contains("refusing to take off")
            && text.contains("no inference process listened for frames within")
            && text.contains("is its registry reachable?"),
        "the reason, in words:\n{text}"
    );
    let s = summary(&out);
    assert_eq!(s["outcome"]["status"], "not_ready", "{s}");
    assert_eq!(s["outcome"]["kind"], "none_listening", "{s}");
    assert_eq!(s["steps"], 0, "{s}");
    assert!(!text.contains("failsafe"), "no failsafe flight:\n{text}");
    assert!(!log.exists(), "no flight log for a flight not flown");
    // The named wait, not the default two minutes (start-up of both processes included).
    assert!(
        started.elapsed() < Duration::from_secs(60),
        "{:?}",
        started.elapsed()
    );
}
