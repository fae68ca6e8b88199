//! The canary gate against drones that lie, flown by real processes over mutual TLS: the
//! shipped router config (`skylane router`), the registry with its rollout controller, the
//! telemetry service, and drones that are real Zenoh processes each with its own
//! certificate and telemetry key (`skylane-e2e-rogue fly`, publishing the stand-in drone's
//! samples of `skylane_telemetry::simulate`).
//!
//! Route r1, drones drone-1..3; version 1 stable; version 2 a canary candidate on drone-2
//! and drone-3; the gate needs K = 2 completed canary flights (so 2 distinct canary drones,
//! at most 1 counted each). After drone-2's one genuine perfect flight the gate waits at
//! "1 of 2". Then
//! - drone-1 (not a canary) reports K perfect flights as the candidate, and
//! - drone-2 re-reports its perfect flight K times under other flight ids:
//!   the candidate is neither promoted nor moved closer (the gate's word, the store and the
//!   decisions are exactly as before). Then drone-3, the other canary, flies the route out
//!   and claims a crash on its last sample, held back 3 s after the samples that made the
//!   ground judge the flight completed (the race a gate reading that judgement would lose:
//!   it would promote): the gate rolls the candidate back, and the signed decision carries
//!   the figures it used and what it left out.

mod fleet_common;
mod follow_common;
mod secure_common;

use fleet_common::{write_model, write_route, Proc, BACKBONE};
use secure_common::*;
use serde_json::Value;
use skylane_e2e::bin;
use std::path::Path;
use std::process::Command;
use std::time::{Duration, Instant};

/// Longest wait for any one step.
const WAIT: Duration = Duration::from_secs(60);
/// Completed canary flights the gate needs (K).
const K: usize = 2;
/// How long the controller is given to act on flights it must ignore (it looks every
/// 0.5 s; this is many looks).
const SETTLE: Duration = Duration::from_secs(4);

struct Net<'a> {
    router: &'a str,
    certs: &'a Path,
    routes: &'a Path,
}

impl Net<'_> {
    /// The first reply payload of a query as the fleet's operator, parsed.
    fn probe(&self, key: &str) -> Option<Value> {
        let mut c = rogue();
        c.args(["probe", "--key", key, "--timeout-ms", "3000"])
            .args(zenoh_flags(
                "operator",
                self.router,
                self.certs,
                skylane_zenoh::defaults::OPERATOR_ID,
            ));
        let out = json_of(c);
        out["replies"]
            .as_array()
            .and_then(|r| r.first())
            .and_then(|s| s.as_str())
            .and_then(|s| serde_json::from_str(s).ok())
    }

    /// The registry's rollout state of r1.
    fn rollout(&self) -> Value {
        let deadline = Instant::now() + WAIT;
        loop {
            if let Some(v) = self.probe(&skylane_core::keys::rollout("r1")) {
                return v;
            }
            assert!(Instant::now() < deadline, "no rollout state");
            std::thread::sleep(Duration::from_millis(300));
        }
    }

    /// Waits until the rollout state satisfies `pred`; returns it.
    fn rollout_until(&self, what: &str, pred: impl Fn(&Value) -> bool) -> Value {
        let deadline = Instant::now() + WAIT;
        loop {
            let v = self.rollout();
            if pred(&v) {
                return v;
            }
            assert!(Instant::now() < deadline, "{what}: {v:#}");
            std::thread::sleep(Duration::from_millis(300));
        }
    }

    /// Waits until the telemetry service's report holds `n` ended flights of `drone`
    /// whose ids start with `prefix`.
    fn ended(&self, drone: &str, prefix: &str, n: usize) {
        let deadline = Instant::now() + WAIT;
        loop {
            let got = self
                .probe(skylane_core::keys::TELEMETRY_REPORT)
                .and_then(|r| r["flights"].as_array().cloned())
                .map(|fs| {
                    fs.iter()
                        .filter(|f| {
                            f["drone_id"] == drone
                                && f["flight_id"]
                                    .as_str()
                                    .is_some_and(|id| id.starts_with(prefix))
                                && f["outcome"].as_str().is_some_and(|o| o != "in_progress")
                        })
                        .count()
                })
                .unwrap_or(0);
            if got >= n {
                return;
            }
            assert!(
                Instant::now() < deadline,
                "{drone}: {got} of {n} flights {prefix}-* ended"
            );
            std::thread::sleep(Duration::from_millis(300));
        }
    }

    /// `drone` reports `n` flights `prefix-0..` as model (`version`, `sha`).
    fn fly(&self, drone: &str, prefix: &str, n: usize, version: u64, sha: &str, crash: bool) {
        let mut c = rogue();
        c.args(["fly", "--drone", drone, "--route", "r1", "--routes-dir"])
            .arg(self.routes)
            .args(["--flight", prefix, "--flights", &n.to_string()])
            .args([
                "--model-version",
                &version.to_string(),
                "--model-sha256",
                sha,
            ])
            .args(zenoh_flags("drone", self.router, self.certs, drone));
        if crash {
            c.arg("--crash");
        }
        let out = json_of(c);
        assert_eq!(out["flights"], n, "{drone} {prefix}: {out}");
        assert!(out["samples"].as_u64().unwrap_or(0) > 0, "{out}");
    }
}

fn waiting_for(state: &Value) -> String {
    state["candidate"]["waiting_for"]
        .as_str()
        .unwrap_or_default()
        .to_string()
}

#[test]
fn no_single_drone_steers_the_gate_and_the_real_canarys_crash_rolls_it_back() {
    let tmp = tempfile::tempdir().expect("tmp");
    let t = tmp.path();
    let routes = write_route(t, "r1");
    let keys = t.join("keys");
    follow_common::init_keys(&keys);
    let store_dir = t.join("store");
    let (m1, m2) = (t.join("m1"), t.join("m2"));
    write_model(&m1, "r1", BACKBONE, &vec![1u8; 20_000]);
    write_model(&m2, "r1", BACKBONE, &vec![2u8; 20_000]);
    follow_common::publish(&store_dir, &keys, &fleet_common::free_endpoint(), "r1", &m1);
    let store = skylane_registry::Store::open(&store_dir).expect("store");
    let signer = skylane_registry::signing::load_signer(&keys).expect("signer");
    let canaries = ["drone-2".to_string(), "drone-3".to_string()];
    let v2 = store
        .publish_canary(
            "r1",
            &m2,
            &signer,
            65_536,
            skylane_registry::defaults::MANIFEST_EXPIRY,
            &canaries,
        )
        .expect("canary v2");
    let sha1 = store
        .manifest("r1", 1)
        .expect("v1")
        .body_unverified()
        .expect("body")
        .artifact_sha256;
    let sha2 = v2.artifact_sha256.clone();

    let router = free_tls_endpoint();
    let certs = t.join("certs");
    let fleet = SecureFleet {
        router: &router,
        certs: &certs,
        router_config: &t.join("router-unused.json5"),
        keys: &keys,
        store: &store_dir,
        state: &t.join("state"),
        routes: &routes,
        drones: shipped_drones(t, "r1"),
    }
    .write(&t.join("fleet.toml"));
    certs_init(&fleet, &[]);
    let _router = Proc::start(router_command(None, &router, &certs), false);
    let mut reg = Command::new(bin("skylane-registry"));
    reg.args(["serve", "--store"])
        .arg(&store_dir)
        .arg("--public-key")
        .arg(&keys)
        .arg("--keys")
        .arg(&keys)
        .args(["--poll-ms", "200"])
        .args(["--canary-flights", &K.to_string(), "--stable-flights", "1"])
        .args(zenoh_flags("registry", &router, &certs, "skylane-registry"))
        .env("SKYLANE_LOG", "warn")
        .stderr(std::fs::File::create(t.join("registry.err")).expect("registry log"));
    let _reg = Proc::start(reg, false);
    let mut tel = Command::new(bin("skylane-telemetry"));
    tel.args(["serve", "--snapshot-ms", "100", "--routes-dir"])
        .arg(&routes)
        .arg("--state-dir")
        .arg(t.join("state"))
        .args(["--http", "127.0.0.1:0", "--foxglove", "127.0.0.1:0"])
        .args(zenoh_flags(
            "telemetry",
            &router,
            &certs,
            "skylane-telemetry",
        ))
        .env("SKYLANE_LOG", "warn");
    let _tel = Proc::start(tel, false);
    let net = Net {
        router: &router,
        certs: &certs,
        routes: &routes,
    };

    // The candidate is pending; the stable version has a flight to compare with.
    net.rollout_until("candidate v2 pending", |s| s["candidate"]["version"] == 2);
    net.fly("drone-1", "stable", 1, 1, &sha1, false);
    net.ended("drone-1", "stable", 1);
    // One genuine perfect canary flight: the gate counts it.
    net.fly("drone-2", "canary", 1, 2, &sha2, false);
    net.ended("drone-2", "canary", 1);
    let before = net.rollout_until("one canary flight counted", |s| {
        waiting_for(s).contains("1 of 2 canary flights completed, from 1 of 2 canary drones")
    });
    let word = waiting_for(&before);

    // A non-canary drone's K perfect flights as the candidate; then the canary drone's one
    // flight re-reported K times under other flight ids.
    for (drone, prefix) in [("drone-1", "lie"), ("drone-2", "again")] {
        net.fly(drone, prefix, K, 2, &sha2, false);
        net.ended(drone, prefix, K);
        std::thread::sleep(SETTLE);
        let now = net.rollout();
        assert_eq!(
            waiting_for(&now),
            word,
            "{drone}'s {prefix} flights moved the gate: {now:#}"
        );
        assert_eq!(now["candidate"]["version"], 2, "{now:#}");
        assert_eq!(now["decisions"], serde_json::json!([]), "{now:#}");
        assert_eq!(store.versions("r1").expect("versions"), vec![1, 2]);
    }

    // The other canary drone's crash (its own claim, on the last sample of a route flown
    // out) rolls the candidate back; the flight is never read as completed meanwhile.
    net.fly("drone-3", "crash", 1, 2, &sha2, true);
    let after = net.rollout_until("rolled back", |s| {
        s["decisions"].as_array().is_some_and(|d| d.len() == 1)
    });
    let d = &after["decisions"][0];
    assert_eq!(d["decision"], "rolled_back", "{d:#}");
    assert_eq!(d["by"], "gate");
    assert!(
        d["reason"].as_str().unwrap_or("").contains("crashed"),
        "{d:#}"
    );
    assert!(after["candidate"].is_null(), "{after:#}");
    // The signed record carries the figures the gate used and what it left out.
    let rec = skylane_registry::rollout::read_decision(&store, "r1", 2)
        .expect("read")
        .expect("record");
    let signed = rec.verify(&signer.root).expect("the record verifies");
    let cand = signed.candidate.expect("candidate figures");
    assert_eq!((cand.completed, cand.failed()), (1, 1), "{cand:?}");
    let mut counted = cand.ended_flights.clone();
    counted.sort();
    assert_eq!(counted, vec!["drone-2/canary-0", "drone-3/crash-0"]);
    let count = signed.count.expect("count");
    assert_eq!(count.canary_drones, canaries.to_vec());
    assert_eq!((count.drones_needed, count.per_drone_cap), (2, 1));
    assert_eq!(
        count.left_out.get("not a canary drone"),
        Some(&K),
        "{count:?}"
    );
    assert_eq!(
        count.left_out.get("over the per-drone cap"),
        Some(&K),
        "{count:?}"
    );
    let stable = signed.stable.expect("stable figures");
    assert_eq!(stable.ended_flights, vec!["drone-1/stable-0"]);
    // Carried out: version 3 is the stable artifact again, for every drone.
    let v3 = store
        .manifest("r1", 3)
        .expect("v3")
        .body_unverified()
        .expect("body");
    assert_eq!(
        (
            v3.artifact_sha256.as_str(),
            v3.rollback_of,
            v3.canary.is_none()
        ),
        (sha1.as_str(), Some(1), true)
    );
    assert_eq!(store.versions("r1").expect("versions"), vec![1, 2, 3]);
}
