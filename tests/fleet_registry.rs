//! The registry and its followers as real processes on loopback: publish reaches every
//! follower, rollback brings back the old sha256, tampered or unfitting models are refused
//! with the last good one kept, and a registry killed and restarted loses nothing.

mod fleet_common;

use fleet_common::*;
use skylane_e2e::{bin, skylane};
use skylane_registry::manifest::{ManifestBody, SignedManifest};
use skylane_registry::Store;
use std::path::Path;
use std::process::Command;
use std::time::Duration;

const WAIT: Duration = Duration::from_secs(20);

fn registry(store: &Path, ep: &str) -> Proc {
    let mut c = Command::new(bin("skylane-registry"));
    c.args(["serve", "--store"])
        .arg(store)
        .args(["--listen", ep, "--poll-ms", "200"]);
    Proc::start(c, false)
}

fn follower(keys: &Path, cache: &Path, route: &str, ep: &str) -> Proc {
    let mut c = Command::new(bin("skylane-registry"));
    c.args([
        "follow",
        "--route",
        route,
        "--backbone-sha256",
        BACKBONE,
        "--requery-ms",
        "500",
        "--public-key",
    ])
    .arg(keys)
    .arg("--cache")
    .arg(cache)
    .args(["--connect", ep]);
    Proc::start(c, true)
}

fn publish(store: &Path, keys: &Path, ep: &str, route: &str, dir: &Path) -> String {
    let out = skylane()
        .args(["registry", "publish", "--route", route, "--store"])
        .arg(store)
        .arg("--keys")
        .arg(keys)
        .args(["--connect", ep])
        .arg(dir)
        .output()
        .expect("publish");
    let text = String::from_utf8_lossy(&out.stdout).to_string();
    assert!(
        out.status.success(),
        "publish failed: {text} {}",
        String::from_utf8_lossy(&out.stderr)
    );
    text
}

fn init_keys(dir: &Path) {
    let out = skylane()
        .args(["keys", "init"])
        .arg(dir)
        .output()
        .expect("keys");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
}

fn installed(p: &Proc, version: u64) -> serde_json::Value {
    p.next_json(WAIT, |v| {
        v["event"] == "installed" && v["version"] == version
    })
}

#[test]
fn keys_init_refuses_the_repository() {
    let out = skylane()
        .args(["keys", "init", "services/keys-test"])
        .output()
        .expect("keys");
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("repository"));
    assert!(!skylane_e2e::repo_root().join("services/keys-test").exists());
}

#[test]
fn publish_reaches_followers_rollback_and_restart() {
    let tmp = tempfile::tempdir().expect("tmp");
    let (keys, store) = (tmp.path().join("keys"), tmp.path().join("store"));
    init_keys(&keys);
    let ep = free_endpoint();
    let mut reg = registry(&store, &ep);
    let f1 = follower(&keys, &tmp.path().join("c1"), "r1", &ep);
    let f2 = follower(&keys, &tmp.path().join("c2"), "r1", &ep);
    let (m1, m2) = (tmp.path().join("m1"), tmp.path().join("m2"));
    write_model(&m1, "r1", BACKBONE, &[1u8; 200_000]);
    write_model(&m2, "r1", BACKBONE, &[2u8; 150_000]);

    let out = publish(&store, &keys, &ep, "r1", &m1);
    assert!(out.contains("version 1"), "{out}");
    let a = installed(&f1, 1);
    let b = installed(&f2, 1);
    assert_eq!(a["sha256"], b["sha256"]);
    let sha1 = a["sha256"].as_str().expect("sha").to_string();
    // The installed folder packs back to the signed sha256.
    let dir = a["dir"].as_str().expect("dir");
    assert_eq!(
        skylane_registry::archive::sha256_hex(
            &skylane_registry::archive::pack_dir(Path::new(dir)).expect("pack")
        ),
        sha1
    );

    publish(&store, &keys, &ep, "r1", &m2);
    let a2 = installed(&f1, 2);
    installed(&f2, 2);
    assert_ne!(a2["sha256"], sha1.as_str());

    let out = skylane()
        .args([
            "registry", "rollback", "--route", "r1", "--to", "1", "--store",
        ])
        .arg(&store)
        .arg("--keys")
        .arg(&keys)
        .args(["--connect", &ep])
        .output()
        .expect("rollback");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert_eq!(installed(&f1, 3)["sha256"], sha1.as_str());
    assert_eq!(installed(&f2, 3)["sha256"], sha1.as_str());

    // Kill the registry hard and restart it: a new follower (empty cache) gets version 3.
    reg.kill();
    let _reg2 = registry(&store, &ep);
    let f3 = follower(&keys, &tmp.path().join("c3"), "r1", &ep);
    assert_eq!(installed(&f3, 3)["sha256"], sha1.as_str());
    let list = skylane()
        .args(["registry", "list", "--store"])
        .arg(&store)
        .output()
        .expect("list");
    let text = String::from_utf8_lossy(&list.stdout);
    assert!(
        text.contains("v1")
            && text.contains("v2")
            && text.contains("v3")
            && text.contains("rollback to v1"),
        "{text}"
    );
}

#[test]
fn bad_models_are_refused_and_last_good_kept() {
    let tmp = tempfile::tempdir().expect("tmp");
    let (keys, store_dir) = (tmp.path().join("keys"), tmp.path().join("store"));
    init_keys(&keys);
    let sk = skylane_registry::signing::load_signing_key(&keys).expect("sk");
    let ep = free_endpoint();
    let _reg = registry(&store_dir, &ep);
    let cache = tmp.path().join("cache");
    let mut f = follower(&keys, &cache, "r1", &ep);
    let store = Store::open(&store_dir).expect("store");
    let model = |name: &str, route: &str, backbone: &str, byte: u8| {
        let d = tmp.path().join(name);
        write_model(&d, route, backbone, &vec![byte; 100_000]);
        d
    };
    let good = store
        .publish("r1", &model("good", "r1", BACKBONE, 1), &sk, 16 * 1024)
        .expect("v1");
    installed(&f, 1);
    let refused = |f: &Proc, version: u64, what: &str| {
        let v = f.next_json(WAIT, |v| v["event"] == "refused" && v["version"] == version);
        let reason = v["reason"].as_str().expect("reason").to_string();
        assert!(
            reason.contains(what),
            "version {version}: expected {what:?}, got {reason:?}"
        );
    };

    // 2: signed with another key.
    let other = ed25519_dalek::SigningKey::from_bytes(&[42u8; 32]);
    store
        .publish("r1", &model("m2", "r1", BACKBONE, 2), &other, 16 * 1024)
        .expect("v2");
    refused(&f, 2, "bad signature");
    // 3: a good model again: installed (the new last good).
    let b3 = store
        .publish("r1", &model("m3", "r1", BACKBONE, 3), &sk, 16 * 1024)
        .expect("v3");
    installed(&f, 3);
    // 4: the object's bytes corrupted on the registry's disk (same length): sha256 mismatch.
    let b4_dir = model("m4", "r1", BACKBONE, 4);
    let archive = skylane_registry::archive::pack_dir(&b4_dir).expect("pack");
    let sha4 = skylane_registry::archive::sha256_hex(&archive);
    let mut corrupt = archive.clone();
    let last = corrupt.len() - 1;
    corrupt[last] ^= 0xff;
    std::fs::write(store.object_path(&sha4), &corrupt).expect("corrupt object");
    write_manifest(
        &store,
        &sk,
        ManifestBody {
            version: 4,
            artifact_sha256: sha4,
            artifact_size: archive.len() as u64,
            ..b3.clone()
        },
    );
    refused(&f, 4, "sha256");
    // 5: a truncated object.
    let b5_dir = model("m5", "r1", BACKBONE, 5);
    let archive = skylane_registry::archive::pack_dir(&b5_dir).expect("pack");
    let sha5 = skylane_registry::archive::sha256_hex(&archive);
    std::fs::write(store.object_path(&sha5), &archive[..archive.len() - 1000]).expect("truncated");
    write_manifest(
        &store,
        &sk,
        ManifestBody {
            version: 5,
            artifact_sha256: sha5,
            artifact_size: archive.len() as u64,
            ..b3.clone()
        },
    );
    refused(&f, 5, "truncated");
    // 6: another route's model announced on this route.
    let b6 = Store::open(tmp.path().join("other-store"))
        .expect("s")
        .publish("r2", &model("m6", "r2", BACKBONE, 6), &sk, 16 * 1024)
        .expect("r2");
    store
        .put_object(
            &std::fs::read(
                Store::open(tmp.path().join("other-store"))
                    .expect("s")
                    .object_path(&b6.artifact_sha256),
            )
            .expect("obj"),
        )
        .expect("put");
    write_manifest(&store, &sk, ManifestBody { version: 6, ..b6 });
    refused(&f, 6, "route");
    // 7: another backbone.
    store
        .publish(
            "r1",
            &model("m7", "r1", &"99".repeat(32), 7),
            &sk,
            16 * 1024,
        )
        .expect("v7");
    refused(&f, 7, "backbone");

    // The last good model is still the one in use, also after a restart with the registry down.
    f.terminate();
    drop(_reg);
    let f2 = follower(&keys, &cache, "r1", &free_endpoint());
    let v = f2.next_json(WAIT, |v| v["event"] == "installed");
    assert_eq!(v["from_cache"], true);
    assert_eq!(v["version"], 3);
    assert_eq!(v["sha256"], b3.artifact_sha256.as_str());
    assert_ne!(good.artifact_sha256, b3.artifact_sha256);
}

fn write_manifest(store: &Store, sk: &ed25519_dalek::SigningKey, body: ManifestBody) {
    let signed = SignedManifest::sign(&body, sk).expect("sign");
    let p = store
        .root()
        .join("manifests")
        .join("r1")
        .join(format!("{:020}.json", body.version));
    skylane_registry::fsutil::write_atomic(&p, signed.to_json().expect("json").as_bytes())
        .expect("write manifest");
}
