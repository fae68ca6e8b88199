//! Records written into the registry's store by someone without the signing key, against
//! the running registry service (its rollout controller on) and two drones' followers,
//! real processes on loopback:
//! - decision records promoting the canary candidate — a zero signature, another fleet's
//!   key, a genuine signature over other bytes — are refused (logged with a count, moved
//!   aside), and no version is made from them;
//! - manifests of an attacker's model above the candidate — the same three forgeries — are
//!   neither served nor acted on: the genuine candidate stays the candidate, and an
//!   operator's `skylane rollout promote` of a forged version is refused;
//! - the genuine decision then goes through; neither drone ever sees the attacker's model
//!   or a version made from a forged record.

mod fleet_common;
mod follow_common;

use fleet_common::{free_endpoint, write_model, Proc, BACKBONE};
use skylane_e2e::{bin, skylane};
use skylane_registry::manifest::{Canary, SignedManifest};
use skylane_registry::rollout::SignedDecision;
use std::path::Path;
use std::process::Command;
use std::time::{Duration, Instant};

const WAIT: Duration = Duration::from_secs(30);
/// Many looks of the controller (every 0.5 s) and rescans of the store (every 0.2 s).
const SETTLE: Duration = Duration::from_secs(3);

fn follower(id: &str, keys: &Path, cache: &Path, ep: &str) -> Proc {
    let mut c = Command::new(bin("skylane-registry"));
    c.args(["follow", "--drone-id", id, "--route", "r1"])
        .args(["--backbone-sha256", BACKBONE, "--requery-ms", "300"])
        .arg("--public-key")
        .arg(keys)
        .arg("--cache")
        .arg(cache)
        .args(["--connect", ep]);
    Proc::start(c, true)
}

/// Every JSON line the follower printed so far (and within `wait`).
fn drain(p: &Proc, wait: Duration) -> Vec<serde_json::Value> {
    let rx = p.lines.as_ref().expect("stdout");
    let deadline = Instant::now() + wait;
    let mut out = Vec::new();
    while let Ok(l) = rx.recv_timeout(deadline.saturating_duration_since(Instant::now())) {
        if let Ok(v) = serde_json::from_str(&l) {
            out.push(v);
        }
    }
    out
}

fn count_lines(path: &Path, what: &str) -> usize {
    skylane_e2e::lines_with(path, what).len()
}

#[test]
fn forged_decisions_and_manifests_in_the_store_are_refused_and_never_reach_a_drone() {
    let tmp = tempfile::tempdir().expect("tmp");
    let t = tmp.path();
    let (keys, other_keys) = (t.join("keys"), t.join("other-keys"));
    follow_common::init_keys(&keys);
    follow_common::init_keys(&other_keys);
    let store_dir = t.join("store");
    let (m1, m2, evil) = (t.join("m1"), t.join("m2"), t.join("evil"));
    write_model(&m1, "r1", BACKBONE, &vec![1u8; 20_000]);
    write_model(&m2, "r1", BACKBONE, &vec![2u8; 20_000]);
    write_model(&evil, "r1", BACKBONE, &vec![66u8; 20_000]);
    let ep = free_endpoint();
    follow_common::publish(&store_dir, &keys, &ep, "r1", &m1);
    let store = skylane_registry::Store::open(&store_dir).expect("store");
    let signer = skylane_registry::signing::load_signer(&keys).expect("signer");
    let stranger = skylane_registry::signing::load_signer(&other_keys).expect("stranger");
    let v2 = store
        .publish_canary(
            "r1",
            &m2,
            &signer,
            65_536,
            skylane_registry::defaults::MANIFEST_EXPIRY,
            &["drone-2".to_string()],
        )
        .expect("canary v2");
    // The attacker's model bytes in the store's objects (a file anyone with write access
    // can drop there).
    let evil_archive = skylane_registry::archive::pack_dir(&evil).expect("pack");
    let evil_sha = store.put_object(&evil_archive).expect("object");

    let log = t.join("registry.err");
    let mut reg = Command::new(bin("skylane-registry"));
    reg.args(["serve", "--store"])
        .arg(&store_dir)
        .arg("--public-key")
        .arg(&keys)
        .arg("--keys")
        .arg(&keys)
        .args(["--listen", &ep, "--poll-ms", "200"])
        .env("SKYLANE_LOG", "warn")
        .stderr(std::fs::File::create(&log).expect("log"));
    let _reg = Proc::start(reg, false);
    let d1 = follower("drone-1", &keys, &t.join("cache-1"), &ep);
    let d2 = follower("drone-2", &keys, &t.join("cache-2"), &ep);
    d1.next_json(WAIT, |v| v["event"] == "installed" && v["version"] == 1);
    d2.next_json(WAIT, |v| v["event"] == "installed" && v["version"] == 2);

    // 1. Decision records promoting candidate 2, none signed by the fleet's key.
    let genuine = skylane_core::rollout::DecisionState {
        candidate_version: 2,
        candidate_sha256: v2.artifact_sha256.clone(),
        stable_version: 1,
        decision: skylane_core::rollout::DecisionKind::Promoted,
        reason: "forged".into(),
        by: "gate".into(),
        candidate: None,
        stable: None,
        count: None,
        gate: Default::default(),
        decided_unix_s: 1,
        applied_version: None,
    };
    let by_fleet = SignedDecision::sign(&genuine, &signer).expect("sign");
    let other_bytes = SignedDecision::sign(
        &skylane_core::rollout::DecisionState {
            reason: "something else".into(),
            ..genuine.clone()
        },
        &signer,
    )
    .expect("sign");
    let forged_decisions = [
        SignedDecision {
            signature: "00".repeat(64),
            ..by_fleet.clone()
        },
        SignedDecision::sign(&genuine, &stranger).expect("another fleet's key"),
        SignedDecision {
            signature: other_bytes.signature.clone(),
            ..by_fleet.clone()
        },
    ];
    let dir = store_dir.join("rollouts/r1");
    std::fs::create_dir_all(&dir).expect("mkdir");
    let record = dir.join(format!("{:020}.json", 2));
    for (i, f) in forged_decisions.iter().enumerate() {
        std::fs::write(&record, serde_json::to_vec_pretty(f).expect("json")).expect("write");
        let deadline = Instant::now() + WAIT;
        while record.exists() {
            assert!(
                Instant::now() < deadline,
                "forged decision {i} was not refused"
            );
            std::thread::sleep(Duration::from_millis(100));
        }
        std::thread::sleep(SETTLE);
        assert_eq!(
            store.versions("r1").expect("versions"),
            vec![1, 2],
            "decision {i}"
        );
        assert_eq!(
            count_lines(&log, &format!("refused_total={}", i + 1)),
            1,
            "decision {i}: {}",
            std::fs::read_to_string(&log).unwrap_or_default()
        );
    }
    let aside = std::fs::read_dir(&dir)
        .expect("dir")
        .flatten()
        .filter(|e| e.file_name().to_string_lossy().contains(".refused-"))
        .count();
    assert!(
        aside >= 1,
        "refused records are kept aside for the operator"
    );

    // 2. Manifests of the attacker's model above the candidate.
    let genuine_m = store.manifest("r1", 2).expect("v2");
    let mut body3 = v2.clone();
    body3.version = 3;
    body3.artifact_sha256 = evil_sha.clone();
    body3.artifact_size = evil_archive.len() as u64;
    body3.model =
        serde_json::from_slice(&std::fs::read(evil.join("manifest.json")).expect("m")).expect("m");
    body3.canary = Some(Canary {
        stable_version: 1,
        drones: vec!["drone-1".into(), "drone-2".into()],
    });
    let text3 = serde_json::to_string(&body3).expect("json");
    let forged_manifests = [
        SignedManifest {
            body: text3.clone(),
            signature: "00".repeat(64),
            ..genuine_m.clone()
        },
        SignedManifest::sign(&body3, &stranger).expect("another fleet's key"),
        SignedManifest {
            body: text3,
            ..genuine_m.clone()
        },
    ];
    let path3 = store_dir.join("manifests/r1/00000000000000000003.json");
    let refused_before = count_lines(&log, "refused_total=");
    for (i, m) in forged_manifests.iter().enumerate() {
        std::fs::write(&path3, m.to_json().expect("json")).expect("write");
        std::thread::sleep(SETTLE);
        // Not acted on: an operator's promotion of it is refused (it is not the candidate),
        // and nothing new is signed.
        let o = skylane()
            .args([
                "rollout",
                "promote",
                "--route",
                "r1",
                "--version",
                "3",
                "--store",
            ])
            .arg(&store_dir)
            .arg("--keys")
            .arg(&keys)
            .env("SKYLANE_FLEET_CONFIG", "/nonexistent/fleet.toml")
            .output()
            .expect("promote");
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success(), "manifest {i}: promoted a forgery");
        assert!(
            err.contains("the candidate is version 2"),
            "manifest {i}: {err}"
        );
        assert_eq!(store.versions("r1").expect("versions"), vec![1, 2, 3]);
    }
    assert!(
        count_lines(&log, "refused_total=") > refused_before,
        "the forged manifests were not counted: {}",
        std::fs::read_to_string(&log).unwrap_or_default()
    );

    // 3. The genuine decision goes through (version 4: the forgery holds 3's file name).
    let o = skylane()
        .args([
            "rollout",
            "promote",
            "--route",
            "r1",
            "--version",
            "2",
            "--store",
        ])
        .arg(&store_dir)
        .arg("--keys")
        .arg(&keys)
        .args(["--connect", &ep])
        .env("SKYLANE_FLEET_CONFIG", "/nonexistent/fleet.toml")
        .output()
        .expect("promote");
    assert!(
        o.status.success(),
        "{}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    let v4 = d1.next_json(WAIT, |v| v["event"] == "installed" && v["version"] == 4);
    assert_eq!(v4["sha256"], v2.artifact_sha256.as_str());
    // Neither drone ever saw the attacker's model, or a version from a forged record.
    for (name, d) in [("drone-1", &d1), ("drone-2", &d2)] {
        for e in drain(d, Duration::from_secs(2)) {
            assert_ne!(
                e["sha256"],
                evil_sha.as_str(),
                "{name} saw the attacker's model: {e}"
            );
            assert_ne!(e["version"], 3, "{name} saw the forged version: {e}");
        }
    }
}
