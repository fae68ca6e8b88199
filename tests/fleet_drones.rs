//! Registry, telemetry and simulated drones whose inference follows the registry, all as
//! real processes on loopback, with real (tiny-backbone) models from the training pipeline:
//! - as `skylane fleet up` runs a fleet (its router, every process behind it over mutual
//!   TLS, certificates from `skylane certs init`), a published model reaches two drones,
//!   both flights complete, and the per-flight MCTD and MWMD in the fleet report equal
//!   those recomputed from the drones' MCAP logs; a drone restarted with the whole ground
//!   down flies its cached last good model;
//! - a version published mid-flight is flown within one second with no frame dropped,
//!   rollback brings the old sha256 back to every drone, and a bad signature, a wrong
//!   sha256, a truncated artifact, another route's model and another backbone's model are
//!   refused while the drones keep flying their last good model.

mod drone_common;
mod fleet_common;
mod follow_common;
mod secure_common;

use drone_common::{summary, unique_id, wait_output};
use fleet_common::Proc;
use follow_common::*;
use nalgebra::Point2;
use skylane_core::wire::{FlightState, TelemetrySample};
use skylane_registry::manifest::{ManifestBody, SignedManifest};
use skylane_registry::Store;
use std::collections::HashMap;
use std::sync::mpsc;
use std::time::{Duration, Instant};
use zenoh::Wait;

/// A flight, and the first drone's upload after it (the ground writes the flight's row a
/// few seconds after its last sample).
const FLIGHT_WAIT: Duration = Duration::from_secs(90);

#[test]
fn published_model_reaches_drones_flights_complete_report_matches_logs() {
    let tmp = tempfile::tempdir().expect("tmp");
    let t = tmp.path();
    let home = t.join("home");
    vgg16_store(&home);
    let routes = t.join("routes");
    let route_file = straight_route(&routes, "e2e-a", 10.0);
    collect(&route_file, 2, &t.join("ds.mcap"));
    train(&home, &t.join("ds.mcap"), &t.join("m1"), 1);

    let keys = t.join("keys");
    init_keys(&keys);
    let store = t.join("store");
    // The drones find everything in a fleet.toml, as `skylane fleet up` starts them.
    let ids = [unique_id("a1"), unique_id("a2")];
    let router = secure_common::free_tls_endpoint();
    let fleet_file = secure_common::SecureFleet {
        router: &router,
        certs: &t.join("certs"),
        router_config: &t.join("router.json5"),
        keys: &keys,
        store: &store,
        state: &t.join("state"),
        routes: &routes,
        drones: ids
            .iter()
            .map(|id| {
                (
                    id.clone(),
                    "e2e-a".to_string(),
                    t.join(format!("cache-{id}")),
                )
            })
            .collect(),
    }
    .write(&t.join("fleet.toml"));
    secure_common::certs_init(&fleet_file, &[]);
    let mut up = skylane_e2e::skylane();
    up.args(["fleet", "up", "--drones", "0", "--fleet"])
        .arg(&fleet_file)
        .env("SKYLANE_LOG", "warn");
    let mut ground = Proc::start(up, false);
    let o = skylane_e2e::skylane()
        .args(["registry", "publish", "--route", "e2e-a", "--fleet"])
        .arg(&fleet_file)
        .arg(t.join("m1"))
        .output()
        .expect("publish");
    let out = String::from_utf8_lossy(&o.stdout).to_string();
    assert!(
        o.status.success(),
        "{out}{}",
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(out.contains("version 1"), "{out}");
    let sha1 = Store::open(&store)
        .expect("store")
        .current("e2e-a")
        .expect("current")
        .expect("a version")
        .body_unverified()
        .expect("body")
        .artifact_sha256;

    // The first drone uploads its flight log after landing.
    let children: Vec<_> = ids
        .iter()
        .map(|id| {
            let mut c = drone(
                &home,
                id,
                &t.join(format!("{id}.mcap")),
                &t.join(format!("{id}.log")),
            );
            c.arg("--fleet")
                .arg(&fleet_file)
                .env_remove("SKYLANE_ROUTES_DIR");
            if id == &ids[0] {
                c.arg("--upload");
            }
            c.spawn().expect("drone")
        })
        .collect();
    for (id, c) in ids.iter().zip(children) {
        let (st, out, _) = wait_output(c, FLIGHT_WAIT);
        let log = std::fs::read_to_string(t.join(format!("{id}.log"))).unwrap_or_default();
        assert!(st.success(), "drone {id} failed:\n{log}");
        let s = summary(&out);
        let yaws: Vec<String> = skylane_flight::read_flight_log(&t.join(format!("{id}.mcap")))
            .map(|l| {
                l.commands
                    .iter()
                    .map(|(_, c)| format!("{:.3}", c.yaw_rad))
                    .collect()
            })
            .unwrap_or_default();
        assert_eq!(
            s["outcome"]["status"], "completed",
            "{id}: {s}\nyaw {yaws:?}"
        );
        assert_eq!(s["commands_refused"], 0, "{s}");
    }
    std::thread::sleep(Duration::from_millis(500));

    let o = skylane_e2e::skylane()
        .args(["fleet", "report", "--fleet"])
        .arg(&fleet_file)
        .arg("--out")
        .arg(t.join("report"))
        .output()
        .expect("report");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let rep: serde_json::Value =
        serde_json::from_slice(&std::fs::read(t.join("report/report.json")).expect("report"))
            .expect("report json");
    let route = skylane_core::Route::resolve("e2e-a", &routes).expect("route");
    let flights = rep["flights"].as_array().expect("flights");
    assert_eq!(flights.len(), 2, "{rep}");
    for id in &ids {
        let f = flights
            .iter()
            .find(|f| f["drone_id"] == id.as_str())
            .unwrap_or_else(|| panic!("no flight of {id}: {rep}"));
        assert_eq!(f["state"], "done");
        assert_eq!(f["completion"]["status"], "completed", "{f}");
        assert_eq!(f["missing_count"], 0);
        // The proof the model arrived: telemetry names its sha256 and registry version.
        let models = f["models"].as_array().expect("models");
        assert_eq!(models.len(), 1, "{f}");
        assert_eq!(models[0]["sha256"], sha1.as_str());
        assert_eq!(models[0]["version"], 1);
        // The report's metrics, recomputed from the drone's own MCAP log.
        let log = skylane_flight::read_flight_log(&t.join(format!("{id}.mcap"))).expect("log");
        assert!(!log.truncated);
        assert_eq!(f["samples"], log.telemetry.len() as u64);
        let pts: Vec<Point2<f64>> = log
            .telemetry
            .iter()
            .map(|s| Point2::new(s.pose.x, s.pose.y))
            .collect();
        let mctd = skylane_core::mctd(&route.waypoints, &pts).expect("mctd");
        let mwmd = skylane_core::mwmd(&route.waypoints, &pts).expect("mwmd");
        let got = |k: &str| f[k].as_f64().unwrap_or(f64::NAN);
        assert!(
            (got("mctd_m") - mctd).abs() < 1e-6,
            "{id}: {} vs {mctd}",
            got("mctd_m")
        );
        assert!(
            (got("mwmd_m") - mwmd).abs() < 1e-6,
            "{id}: {} vs {mwmd}",
            got("mwmd_m")
        );
        assert!(log.commands.iter().all(|(_, c)| c.model_sha256 == sha1));
        // The first drone's log went up after landing, verified; the second's did not.
        let bytes = std::fs::read(t.join(format!("{id}.mcap"))).expect("log bytes");
        if id == &ids[0] {
            assert_eq!(
                f["log"]["sha256"],
                skylane_zenoh::upload::sha256_hex(&bytes).as_str(),
                "{f}"
            );
            assert_eq!(f["log"]["bytes"], bytes.len() as u64, "{f}");
        } else {
            assert!(f.get("log").is_none(), "{f}");
        }
    }

    // The whole ground down (router, registry, telemetry): a drone restarts and flies its
    // cached last good model (its Zenoh peer keeps trying the router in the background).
    ground.terminate();
    let id = &ids[0];
    let again = t.join("again.mcap");
    let c = drone(&home, id, &again, &t.join("again.log"))
        .arg("--fleet")
        .arg(&fleet_file)
        .env_remove("SKYLANE_ROUTES_DIR")
        .args(["--max-steps", "8", "--no-telemetry"])
        .spawn()
        .expect("drone");
    let (st, out, _) = wait_output(c, FLIGHT_WAIT);
    assert!(
        st.success(),
        "{}",
        std::fs::read_to_string(t.join("again.log")).unwrap_or_default()
    );
    assert_eq!(summary(&out)["steps"], 8);
    let log = skylane_flight::read_flight_log(&again).expect("log");
    assert_eq!(log.commands.len(), 8);
    assert!(log
        .telemetry
        .iter()
        .all(|s| s.model_sha256.as_deref() == Some(sha1.as_str()) && s.model_version == Some(1)));
    assert!(
        !lines_with(&t.join("again.log"), "from_cache=true").is_empty(),
        "the model came from the cache"
    );
}

/// A telemetry sample and when it arrived.
type Arrival = (TelemetrySample, Instant);

/// Waits until every drone in `ids` sent a sample with `sha` (and `version`); returns the
/// first such sample's arrival per drone.
fn wait_for_model(
    rx: &mpsc::Receiver<Arrival>,
    seen: &mut Vec<Arrival>,
    ids: &[String],
    sha: &str,
    version: u64,
    timeout: Duration,
) -> HashMap<String, Instant> {
    let deadline = Instant::now() + timeout;
    let mut first: HashMap<String, Instant> = HashMap::new();
    while first.len() < ids.len() {
        let left = deadline.saturating_duration_since(Instant::now());
        let (s, at) = rx.recv_timeout(left).unwrap_or_else(|_| {
            panic!("not every drone flew v{version} {sha} within {timeout:?}: {first:?}")
        });
        if s.model_sha256.as_deref() == Some(sha) && s.model_version == Some(version) {
            first.entry(s.drone_id.clone()).or_insert(at);
        }
        seen.push((s, at));
    }
    first
}

/// Rescans the registry now (what `skylane registry publish` sends).
fn rescan(session: &zenoh::Session) {
    let replies = session
        .get(skylane_core::keys::REGISTRY_CONTROL)
        .timeout(Duration::from_secs(3))
        .wait()
        .expect("rescan query");
    assert!(
        replies
            .recv_timeout(Duration::from_secs(3))
            .ok()
            .flatten()
            .is_some(),
        "the registry answered the rescan"
    );
}

fn write_manifest(store: &Store, sk: &skylane_registry::Signer, body: &ManifestBody) {
    let signed = SignedManifest::sign(body, sk).expect("sign");
    let p = store
        .root()
        .join("manifests")
        .join(&body.route)
        .join(format!("{:020}.json", body.version));
    skylane_registry::fsutil::write_atomic(&p, signed.to_json().expect("json").as_bytes())
        .expect("write manifest");
}

#[test]
fn mid_flight_update_rollback_and_refusals_keep_flying() {
    let tmp = tempfile::tempdir().expect("tmp");
    let t = tmp.path();
    let home = t.join("home");
    vgg16_store(&home);
    let other_home = t.join("other-home");
    tiny_store(&other_home, 2);
    let routes = t.join("routes");
    let route_file = straight_route(&routes, "e2e-b", 14.0);
    let ds = t.join("ds.mcap");
    collect(&route_file, 2, &ds);
    let m1 = t.join("m1");
    let m2 = t.join("m2");
    train(&home, &ds, &m1, 1);
    train(&home, &ds, &m2, 2);
    let other_backbone = t.join("m-other-backbone");
    train(&other_home, &ds, &other_backbone, 3);
    let other_route = t.join("m-other-route");
    let ds2 = t.join("ds2.mcap");
    collect(
        &straight_route(&t.join("routes2"), "e2e-other", 6.0),
        1,
        &ds2,
    );
    train(&home, &ds2, &other_route, 4);

    let keys = t.join("keys");
    init_keys(&keys);
    let sk = skylane_registry::signing::load_signer(&keys).expect("signer");
    let days = skylane_registry::defaults::MANIFEST_EXPIRY;
    let store_dir = t.join("store");
    let store = Store::open(&store_dir).expect("store");
    let chunk = 16 * 1024;
    let v1 = store.publish("e2e-b", &m1, &sk, chunk, days).expect("v1");
    let [reg_ep, tel_ep, my_ep] = free_endpoints();
    let _reg = Proc::start(registry(&store_dir, &reg_ep), false);
    let _tel = Proc::start(telemetry(&routes, &t.join("state"), &tel_ep), false);

    // This test listens for telemetry itself (arrival times), and talks to the registry.
    let cfg = skylane_zenoh::ZenohSettings {
        connect: vec![reg_ep.clone()],
        listen: vec![my_ep.clone()],
        ..Default::default()
    }
    .build()
    .expect("zenoh config");
    let session = zenoh::open(cfg).wait().expect("zenoh");
    let (tx, rx) = mpsc::channel::<Arrival>();
    let _sub = session
        .declare_subscriber(skylane_core::keys::TELEMETRY_ALL)
        .callback(move |s| {
            if let Ok(t) = serde_json::from_slice::<TelemetrySample>(&s.payload().to_bytes()) {
                let _ = tx.send((t, Instant::now()));
            }
        })
        .wait()
        .expect("subscriber");

    let ids = [unique_id("b1"), unique_id("b2")];
    let children: Vec<_> = ids
        .iter()
        .map(|id| {
            drone(
                &home,
                id,
                &t.join(format!("{id}.mcap")),
                &t.join(format!("{id}.log")),
            )
            .env("SKYLANE_FLEET_CONFIG", "/nonexistent/fleet.toml")
            .args(["--route", "e2e-b", "--routes-dir"])
            .arg(&routes)
            .args(["--registry", &reg_ep, "--public-key"])
            .arg(&keys)
            .arg("--cache")
            .arg(t.join(format!("cache-{id}")))
            .args(["--connect", &tel_ep, "--connect", &my_ep])
            .args(["--clock", "real-time"])
            .spawn()
            .expect("drone")
        })
        .collect();
    let ids: Vec<String> = ids.to_vec();
    let mut seen = Vec::new();
    wait_for_model(
        &rx,
        &mut seen,
        &ids,
        &v1.artifact_sha256,
        1,
        Duration::from_secs(30),
    );

    // A new version mid-flight: flown by both within a second of the publish.
    let t0 = Instant::now();
    let v2 = store.publish("e2e-b", &m2, &sk, chunk, days).expect("v2");
    rescan(&session);
    let at = wait_for_model(
        &rx,
        &mut seen,
        &ids,
        &v2.artifact_sha256,
        2,
        Duration::from_secs(5),
    );
    for (id, a) in &at {
        let dt = a.duration_since(t0);
        eprintln!(
            "{id}: v2 flown {:.0} ms after publish",
            dt.as_secs_f64() * 1e3
        );
        assert!(dt < Duration::from_secs(1), "{id}: v2 after {dt:?}");
    }
    assert_ne!(v2.artifact_sha256, v1.artifact_sha256);

    // Rollback to v1: a new version 3 with v1's sha256, on every drone.
    let t1 = Instant::now();
    let v3 = store.rollback("e2e-b", 1, &sk, days).expect("rollback");
    rescan(&session);
    assert_eq!(v3.artifact_sha256, v1.artifact_sha256);
    let at = wait_for_model(
        &rx,
        &mut seen,
        &ids,
        &v1.artifact_sha256,
        3,
        Duration::from_secs(5),
    );
    for (id, a) in &at {
        let dt = a.duration_since(t1);
        eprintln!(
            "{id}: rollback flown {:.0} ms after publish",
            dt.as_secs_f64() * 1e3
        );
        assert!(dt < Duration::from_secs(1), "{id}: rollback after {dt:?}");
    }

    // Refused, one after another; the drones keep v3 (= v1's sha256).
    let refused = |what: &str| {
        rescan(&session);
        for id in &ids {
            let log = t.join(format!("{id}.log"));
            let deadline = Instant::now() + Duration::from_secs(10);
            while !lines_with(&log, "model refused")
                .iter()
                .any(|l| l.contains(what))
            {
                assert!(
                    Instant::now() < deadline,
                    "{id}: no refusal {what:?}:\n{}",
                    std::fs::read_to_string(&log).unwrap_or_default()
                );
                std::thread::sleep(Duration::from_millis(50));
            }
        }
    };
    // 4: signed with a key the fleet's key list does not hold (the genuine list attached).
    let stranger_key = ed25519_dalek::SigningKey::from_bytes(&[42u8; 32]);
    let stranger = skylane_registry::Signer {
        key_id: skylane_registry::signing::key_id(&stranger_key.verifying_key()),
        key: stranger_key,
        ..sk.clone()
    };
    store
        .publish("e2e-b", &m2, &stranger, chunk, days)
        .expect("v4");
    refused("does not hold");
    // 5: another backbone's model (trained on the other tiny backbone).
    store
        .publish("e2e-b", &other_backbone, &sk, chunk, days)
        .expect("v5");
    refused("model needs backbone");
    // 6: another route's model announced under this route.
    let other_store = Store::open(t.join("other-store")).expect("other store");
    let b6 = other_store
        .publish("e2e-other", &other_route, &sk, chunk, days)
        .expect("other");
    store
        .put_object(&std::fs::read(other_store.object_path(&b6.artifact_sha256)).expect("obj"))
        .expect("put");
    write_manifest(
        &store,
        &sk,
        &ManifestBody {
            version: 6,
            route: "e2e-b".into(),
            ..b6
        },
    );
    refused("manifest is for route");
    // 7: bytes that do not hash to the signed sha256 (same length).
    let archive = skylane_registry::archive::pack_dir(&m2).expect("pack");
    let mut corrupt = archive.clone();
    corrupt[archive.len() / 2] ^= 0xff;
    let sha7 = skylane_registry::archive::sha256_hex(&corrupt);
    std::fs::write(store.object_path(&sha7), &archive).expect("object");
    write_manifest(
        &store,
        &sk,
        &ManifestBody {
            version: 7,
            artifact_sha256: sha7,
            ..v2.clone()
        },
    );
    refused("does not match the signed");
    // 8: a truncated artifact.
    let mut longer = archive.clone();
    longer.extend_from_slice(&[7u8; 40_000]);
    let sha8 = skylane_registry::archive::sha256_hex(&longer);
    std::fs::write(store.object_path(&sha8), &longer[..archive.len()]).expect("truncated");
    write_manifest(
        &store,
        &sk,
        &ManifestBody {
            version: 8,
            artifact_sha256: sha8,
            artifact_size: longer.len() as u64,
            ..v2.clone()
        },
    );
    refused("truncated");
    let t2 = Instant::now();
    // Still flying the last good model after the refusals.
    let settle = Instant::now() + Duration::from_millis(600);
    while Instant::now() < settle {
        if let Ok(a) = rx.recv_timeout(Duration::from_millis(100)) {
            seen.push(a);
        }
    }
    for id in &ids {
        let last = seen
            .iter()
            .rev()
            .find(|(s, at)| &s.drone_id == id && *at > t2)
            .unwrap_or_else(|| panic!("{id}: no sample after the refusals"));
        assert_eq!(
            last.0.model_sha256.as_deref(),
            Some(v1.artifact_sha256.as_str())
        );
        assert_eq!(last.0.model_version, Some(3));
    }

    for (id, c) in ids.iter().zip(children) {
        let (st, out, _) = wait_output(c, FLIGHT_WAIT);
        let text = std::fs::read_to_string(t.join(format!("{id}.log"))).unwrap_or_default();
        assert!(st.success(), "drone {id}:\n{text}");
        let s = summary(&out);
        assert_eq!(s["commands_refused"], 0, "{s}");
        // No frame dropped: from the first command on, every frame has its command, and the
        // drone never fell back to the failsafe (a swap between two frames costs none).
        let log = skylane_flight::read_flight_log(&t.join(format!("{id}.mcap"))).expect("log");
        let seqs: Vec<u64> = log.commands.iter().map(|(_, c)| c.frame_seq).collect();
        let first = seqs[0];
        assert_eq!(
            seqs,
            (first..first + seqs.len() as u64).collect::<Vec<_>>(),
            "{id}: a command for every frame"
        );
        let steps = s["steps"].as_u64().expect("steps");
        assert_eq!(
            first + seqs.len() as u64,
            steps,
            "{id}: up to the last frame"
        );
        let after_first: Vec<FlightState> = log
            .telemetry
            .iter()
            .skip(first as usize)
            .map(|s| s.state)
            .collect();
        assert!(
            !after_first.contains(&FlightState::Failsafe),
            "{id}: failsafe after the first command: {after_first:?}"
        );
        // The swaps happened between two frames: each model answers a contiguous run.
        let mut runs: Vec<(String, u64)> = Vec::new();
        for (_, c) in &log.commands {
            if runs.last().is_none_or(|r| r.0 != c.model_sha256) {
                runs.push((c.model_sha256.clone(), c.frame_seq));
            }
        }
        let order: Vec<&str> = runs.iter().map(|r| r.0.as_str()).collect();
        assert_eq!(
            order,
            [
                v1.artifact_sha256.as_str(),
                v2.artifact_sha256.as_str(),
                v1.artifact_sha256.as_str()
            ],
            "{id}: models in order"
        );
    }
    let _ = session.close().wait();
}
