//! The registry and its followers as real processes on loopback: publish reaches every
//! follower, rollback brings back the old sha256, tampered or unfitting models are refused
//! with the last good one kept, and a registry killed and restarted loses nothing.
//!
//! The update-security attacks (The Update Framework's threat list), each against a real
//! follower process, with the test process as the rogue peer where one is needed: a forged
//! manifest carrying a genuine (version, sha256) does not block the genuine one; a rotated
//! key is accepted, the retired key refused (also with the new list attached), a key list
//! signed by another root refused, an expired list refused, a rollback of the list refused
//! also after a restart; a version below the persisted floor is refused after a restart
//! while the registry's signed rollback (a higher version) installs; chunks longer than
//! signed are cut off and the genuine artifact still installs afterwards; an expired
//! manifest is refused when new and reported stale when in use; a corrupt manifest in the
//! store is skipped and named without stopping the registry.

mod fleet_common;

use fleet_common::*;
use skylane_e2e::{bin, skylane};
use skylane_registry::manifest::{ManifestBody, SignedManifest};
use skylane_registry::{Signer, Store};
use std::path::Path;
use std::process::Command;
use std::time::Duration;

const WAIT: Duration = Duration::from_secs(20);
/// Validity of the manifests the tests sign.
const DAYS: Duration = Duration::from_secs(30 * 24 * 3600);

fn registry(store: &Path, ep: &str) -> Proc {
    let mut c = Command::new(bin("skylane-registry"));
    c.args(["serve", "--store"])
        .arg(store)
        .args(["--listen", ep, "--poll-ms", "200"]);
    Proc::start(c, false)
}

fn follower(keys: &Path, cache: &Path, route: &str, ep: &str) -> Proc {
    follower_at(keys, cache, route, &[ep])
}

/// A follower connecting to every endpoint of `eps`.
fn follower_at(keys: &Path, cache: &Path, route: &str, eps: &[&str]) -> Proc {
    follower_as(None, keys, cache, route, eps)
}

/// A follower following as drone `id` (the canary candidates that name it).
fn follower_as(id: Option<&str>, keys: &Path, cache: &Path, route: &str, eps: &[&str]) -> Proc {
    let mut c = Command::new(bin("skylane-registry"));
    if let Some(id) = id {
        c.args(["follow", "--drone-id", id]);
    } else {
        c.arg("follow");
    }
    c.args([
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
    .arg(cache);
    for ep in eps {
        c.args(["--connect", ep]);
    }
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
    let sk = skylane_registry::signing::load_signer(&keys).expect("signer");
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
        .publish(
            "r1",
            &model("good", "r1", BACKBONE, 1),
            &sk,
            16 * 1024,
            DAYS,
        )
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

    // 2: signed with a key the fleet's key list does not hold (the genuine list attached).
    let other = Signer {
        key: ed25519_dalek::SigningKey::from_bytes(&[42u8; 32]),
        key_id: skylane_registry::signing::key_id(
            &ed25519_dalek::SigningKey::from_bytes(&[42u8; 32]).verifying_key(),
        ),
        ..sk.clone()
    };
    store
        .publish(
            "r1",
            &model("m2", "r1", BACKBONE, 2),
            &other,
            16 * 1024,
            DAYS,
        )
        .expect("v2");
    refused(&f, 2, "does not hold");
    // 3: a good model again: installed (the new last good).
    let b3 = store
        .publish("r1", &model("m3", "r1", BACKBONE, 3), &sk, 16 * 1024, DAYS)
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
        .publish("r2", &model("m6", "r2", BACKBONE, 6), &sk, 16 * 1024, DAYS)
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
    write_manifest(
        &store,
        &sk,
        ManifestBody {
            version: 6,
            route: "r1".into(),
            ..b6
        },
    );
    refused(&f, 6, "route");
    // 7: another backbone.
    store
        .publish(
            "r1",
            &model("m7", "r1", &"99".repeat(32), 7),
            &sk,
            16 * 1024,
            DAYS,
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

fn write_manifest(store: &Store, sk: &Signer, body: ManifestBody) {
    let signed = SignedManifest::sign(&body, sk).expect("sign");
    let p = store
        .root()
        .join("manifests")
        .join("r1")
        .join(format!("{:020}.json", body.version));
    skylane_registry::fsutil::write_atomic(&p, signed.to_json().expect("json").as_bytes())
        .expect("write manifest");
}

// ---------------------------------------------------------------------------------------
// Update security.

/// The fleet's root public key, signer and root secret of a `keys init` folder.
struct Keys {
    dir: std::path::PathBuf,
    root_dir: std::path::PathBuf,
    signer: Signer,
}

fn keys_in(tmp: &Path, name: &str) -> Keys {
    let dir = tmp.join(name);
    init_keys(&dir);
    Keys {
        root_dir: skylane_registry::signing::default_root_dir(&dir),
        signer: skylane_registry::signing::load_signer(&dir).expect("signer"),
        dir,
    }
}

fn unix_now() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .expect("clock")
        .as_secs()
}

/// The next refusal of `version` by `f`: its JSON (kind and reason).
fn refusal(f: &Proc, version: u64, kind: &str) -> serde_json::Value {
    f.next_json(WAIT, |v| {
        v["event"] == "refused" && v["version"] == version && v["kind"] == kind
    })
}

/// A Zenoh peer of the test process listening on `ep` (the rogue, or the test's own eyes).
fn peer(ep: &str) -> zenoh::Session {
    use zenoh::Wait;
    let cfg = skylane_zenoh::ZenohSettings {
        listen: vec![ep.to_string()],
        ..Default::default()
    }
    .build()
    .expect("zenoh config");
    zenoh::open(cfg).wait().expect("zenoh session")
}

/// Waits until `s` has a peer.
fn wait_peer(s: &zenoh::Session) {
    use zenoh::Wait;
    let deadline = std::time::Instant::now() + WAIT;
    while s.info().peers_zid().wait().count() == 0 {
        assert!(std::time::Instant::now() < deadline, "no peer connected");
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// Puts `m` on the route's manifest key once a subscriber (the follower) matches it.
fn put_manifest(s: &zenoh::Session, route: &str, m: &SignedManifest) {
    use zenoh::Wait;
    let p = s
        .declare_publisher(skylane_core::keys::manifest(route))
        .wait()
        .expect("publisher");
    let deadline = std::time::Instant::now() + WAIT;
    while !p.matching_status().wait().expect("matching").matching() {
        assert!(std::time::Instant::now() < deadline, "no subscriber");
        std::thread::sleep(Duration::from_millis(20));
    }
    p.put(m.to_json().expect("json")).wait().expect("put");
}

fn model_dir(tmp: &Path, name: &str, byte: u8) -> std::path::PathBuf {
    let d = tmp.join(name);
    write_model(&d, "r1", BACKBONE, &vec![byte; 50_000]);
    d
}

#[test]
fn a_forged_manifest_with_a_genuine_pair_does_not_block_the_genuine() {
    let tmp = tempfile::tempdir().expect("tmp");
    let t = tmp.path();
    let k = keys_in(t, "keys");
    let store = Store::open(t.join("store")).expect("store");
    let genuine = store
        .publish("r1", &model_dir(t, "m1", 1), &k.signer, 16 * 1024, DAYS)
        .expect("v1");
    let signed = store.current("r1").expect("current").expect("v1");
    let (reg_ep, rogue_ep) = (free_endpoint(), free_endpoint());
    let f = follower_at(&k.dir, &t.join("cache"), "r1", &[&reg_ep, &rogue_ep]);
    let rogue = peer(&rogue_ep);
    wait_peer(&rogue);
    // The genuine body under a stranger's signature, and a changed body with the genuine
    // (version, sha256) and the genuine key id and list.
    let stranger = ed25519_dalek::SigningKey::from_bytes(&[66u8; 32]);
    let sign_as_stranger = |body: &str| {
        use ed25519_dalek::Signer as _;
        let mut m = skylane_registry::manifest::SIGNING_CONTEXT.to_vec();
        m.extend_from_slice(body.as_bytes());
        hex::encode(stranger.sign(&m).to_bytes())
    };
    let forged1 = SignedManifest {
        signature: sign_as_stranger(&signed.body),
        ..signed.clone()
    };
    let changed = ManifestBody {
        chunk_size: 1,
        ..genuine.clone()
    };
    let text = serde_json::to_string(&changed).expect("json");
    let forged2 = SignedManifest {
        signature: sign_as_stranger(&text),
        body: text,
        ..signed.clone()
    };
    for forged in [&forged1, &forged2] {
        put_manifest(&rogue, "r1", forged);
        let r = refusal(&f, 1, "bad_signature");
        assert_eq!(r["sha256"], genuine.artifact_sha256.as_str());
    }
    // Now the registry: its genuine manifest, same (version, sha256), installs.
    let _reg = registry(store.root(), &reg_ep);
    let v = installed(&f, 1);
    assert_eq!(v["sha256"], genuine.artifact_sha256.as_str());
    assert_eq!(v["key_id"], k.signer.key_id.as_str());
}

/// Signs `body` as `signer` and writes it as that version into the store.
fn sign_into(store: &Store, signer: &Signer, body: &ManifestBody) -> SignedManifest {
    let signed = SignedManifest::sign(body, signer).expect("sign");
    let p = store
        .root()
        .join("manifests")
        .join(&body.route)
        .join(format!("{:020}.json", body.version));
    skylane_registry::fsutil::write_atomic(&p, signed.to_json().expect("json").as_bytes())
        .expect("write manifest");
    signed
}

#[test]
fn rotated_key_accepted_retired_key_other_root_expired_and_rolled_back_lists_refused() {
    let tmp = tempfile::tempdir().expect("tmp");
    let t = tmp.path();
    let k = keys_in(t, "keys");
    let store_dir = t.join("store");
    let ep = free_endpoint();
    let _reg = registry(&store_dir, &ep);
    let cache = t.join("cache");
    let mut f = follower(&k.dir, &cache, "r1", &ep);
    publish(&store_dir, &k.dir, &ep, "r1", &model_dir(t, "m1", 1));
    let v1 = installed(&f, 1);
    let store = Store::open(&store_dir).expect("store");
    let old = k.signer.clone(); // its secret is about to be removed from the key folder

    // Rotation: a new key and list version 2; --store re-signs r1 as version 2.
    let out = skylane()
        .args(["keys", "rotate"])
        .arg(&k.dir)
        .arg("--store")
        .arg(&store_dir)
        .output()
        .expect("rotate");
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{text}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(
        text.contains("key list version 2") && text.contains(&old.key_id),
        "{text}"
    );
    let new = skylane_registry::signing::load_signer(&k.dir).expect("new signer");
    assert!(new.key_id != old.key_id && new.list.version == 2);
    assert!(!new.list.holds(&old.key_id));
    // Rotated key accepted (the same model, no fetch).
    let v2 = installed(&f, 2);
    assert_eq!(v2["sha256"], v1["sha256"]);
    assert_eq!(v2["key_id"], new.key_id.as_str());
    let body = |version| ManifestBody {
        version,
        ..store
            .current("r1")
            .expect("c")
            .expect("v")
            .body_unverified()
            .expect("b")
    };
    // The retired key with the list it came with: a rollback of the list.
    sign_into(&store, &old, &body(3));
    let r = refusal(&f, 3, "key_list_rollback");
    assert!(
        r["reason"].as_str().expect("reason").contains("version 1"),
        "{r}"
    );
    // The retired key with the new list attached: not held by the list in force.
    sign_into(
        &store,
        &Signer {
            key_list: new.key_list.clone(),
            list: new.list.clone(),
            ..old.clone()
        },
        &body(4),
    );
    refusal(&f, 4, "unknown_key");
    // A key list signed by another root.
    let stranger = keys_in(t, "stranger-keys");
    sign_into(&store, &stranger.signer, &body(5));
    let r = refusal(&f, 5, "bad_key_list");
    assert!(
        r["reason"].as_str().expect("reason").contains("root"),
        "{r}"
    );
    // A newer list, signed by the genuine root, that has expired.
    let root = skylane_registry::signing::load_root_secret(&k.root_dir).expect("root secret");
    let expired_list = skylane_registry::keylist::SignedKeyList::sign(
        &skylane_registry::keylist::KeyListBody {
            format_version: skylane_registry::keylist::KEY_LIST_FORMAT_VERSION,
            version: 3,
            issued_unix_s: unix_now() - 100,
            expires_unix_s: unix_now() - 10,
            keys: vec![skylane_registry::keylist::listed(&new.key.verifying_key())],
            threshold: 1,
        },
        &root,
    )
    .expect("sign list");
    let body3 = expired_list.verify(&root.verifying_key()).expect("verify");
    sign_into(
        &store,
        &Signer {
            key_list: expired_list,
            list: body3,
            ..new.clone()
        },
        &body(6),
    );
    refusal(&f, 6, "expired_key_list");

    // Restarted, the follower still holds list 2 (persisted): the old key's manifest with
    // list 1 stays refused, and the current key's re-signing installs.
    f.terminate();
    let f = follower(&k.dir, &cache, "r1", &ep);
    let boot = installed(&f, 2);
    assert_eq!(boot["from_cache"], true);
    sign_into(&store, &old, &body(7));
    refusal(&f, 7, "key_list_rollback");
    let out = skylane()
        .args(["registry", "resign", "--route", "r1", "--store"])
        .arg(&store_dir)
        .arg("--keys")
        .arg(&k.dir)
        .args(["--connect", &ep])
        .output()
        .expect("resign");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert_eq!(installed(&f, 8)["sha256"], v1["sha256"]);
}

#[test]
fn a_canary_candidate_reaches_only_its_drones_and_its_rollback_reaches_them_after_a_restart() {
    use skylane_core::rollout::DecisionKind;
    let tmp = tempfile::tempdir().expect("tmp");
    let t = tmp.path();
    let k = keys_in(t, "keys");
    let store_dir = t.join("store");
    let store = Store::open(&store_dir).expect("store");
    let v1 = store
        .publish("r1", &model_dir(t, "m1", 1), &k.signer, 16 * 1024, DAYS)
        .expect("v1");
    let ep = free_endpoint();
    let mut reg = registry(&store_dir, &ep);
    let canary = follower_as(Some("d2"), &k.dir, &t.join("c2"), "r1", &[&ep]);
    let other = follower_as(Some("d1"), &k.dir, &t.join("c1"), "r1", &[&ep]);
    installed(&canary, 1);
    installed(&other, 1);
    let v2 = store
        .publish_canary(
            "r1",
            &model_dir(t, "m2", 2),
            &k.signer,
            16 * 1024,
            DAYS,
            &["d2".to_string()],
        )
        .expect("v2");
    assert_eq!(installed(&canary, 2)["sha256"], v2.artifact_sha256.as_str());
    // The canary drone restarted while the candidate is pending: it boots the candidate and
    // does not take the stable version served beside it for a replay.
    drop(canary);
    let canary = follower_as(Some("d2"), &k.dir, &t.join("c2"), "r1", &[&ep]);
    assert_eq!(installed(&canary, 2)["sha256"], v2.artifact_sha256.as_str());
    // An operator's rollback while the registry is down: carried out as version 3 for every
    // drone once it is back.
    reg.terminate();
    let d = skylane_registry::rollout::decide_by_operator(
        &store,
        &k.signer,
        "r1",
        2,
        DecisionKind::RolledBack,
        "test",
    )
    .expect("rollback");
    assert_eq!(d.applied_version, Some(3));
    let _reg = registry(&store_dir, &ep);
    assert_eq!(installed(&canary, 3)["sha256"], v1.artifact_sha256.as_str());
    assert_eq!(installed(&other, 3)["sha256"], v1.artifact_sha256.as_str());
    // The other drone never fetched the candidate (a follower unpacks into its cache
    // before it offers a model).
    assert!(t.join("c2/models").join(&v2.artifact_sha256).is_dir());
    assert!(!t.join("c1/models").join(&v2.artifact_sha256).exists());
}

#[test]
fn a_version_below_the_persisted_floor_is_refused_the_signed_rollback_installs() {
    let tmp = tempfile::tempdir().expect("tmp");
    let t = tmp.path();
    let k = keys_in(t, "keys");
    let store_dir = t.join("store");
    let store = Store::open(&store_dir).expect("store");
    let v1 = store
        .publish("r1", &model_dir(t, "m1", 1), &k.signer, 16 * 1024, DAYS)
        .expect("v1");
    let (a_ep, b_ep) = (free_endpoint(), free_endpoint());
    let cache = t.join("cache");
    let mut reg_a = registry(&store_dir, &a_ep);
    let mut f = follower_at(&k.dir, &cache, "r1", &[&a_ep, &b_ep]);
    installed(&f, 1);
    let v2 = store
        .publish("r1", &model_dir(t, "m2", 2), &k.signer, 16 * 1024, DAYS)
        .expect("v2");
    installed(&f, 2);
    f.terminate();
    reg_a.terminate();
    // A replaying registry: the genuine store as it was at version 1.
    let old_dir = t.join("old-store");
    let old = Store::open(&old_dir).expect("old store");
    old.put_object(&std::fs::read(store.object_path(&v1.artifact_sha256)).expect("object"))
        .expect("put");
    std::fs::create_dir_all(old_dir.join("manifests/r1")).expect("mk");
    std::fs::copy(
        store_dir.join("manifests/r1/00000000000000000001.json"),
        old_dir.join("manifests/r1/00000000000000000001.json"),
    )
    .expect("copy v1");
    let _reg_b = registry(&old_dir, &b_ep);
    let f = follower_at(&k.dir, &cache, "r1", &[&a_ep, &b_ep]);
    // The follower asks the registry before it offers its cached model, so the replay's
    // refusal may come before or after the boot from the cache.
    let (mut boot, mut r) = (None, None);
    while boot.is_none() || r.is_none() {
        let v = f.next_json(WAIT, |v| {
            (v["event"] == "installed" && v["version"] == 2)
                || (v["event"] == "refused" && v["version"] == 1 && v["kind"] == "rollback")
        });
        if v["event"] == "installed" {
            boot = Some(v);
        } else {
            r = Some(v);
        }
    }
    let (boot, r) = (boot.unwrap_or_default(), r.unwrap_or_default());
    assert_eq!(
        (boot["from_cache"].clone(), boot["sha256"].clone()),
        (true.into(), v2.artifact_sha256.as_str().into())
    );
    assert!(
        r["reason"]
            .as_str()
            .expect("reason")
            .contains("older than version 2"),
        "{r}"
    );
    // The registry's own rollback: a new, higher version with v1's model.
    let out = skylane()
        .args([
            "registry", "rollback", "--route", "r1", "--to", "1", "--store",
        ])
        .arg(&store_dir)
        .arg("--keys")
        .arg(&k.dir)
        .output()
        .expect("rollback");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let _reg_a = registry(&store_dir, &a_ep);
    assert_eq!(installed(&f, 3)["sha256"], v1.artifact_sha256.as_str());
    let trust: serde_json::Value =
        serde_json::from_slice(&std::fs::read(cache.join("trust.json")).expect("trust.json"))
            .expect("trust JSON");
    assert_eq!(trust["routes"]["r1"]["version"], 3);
}

#[test]
fn chunks_longer_than_signed_are_cut_off_and_the_genuine_artifact_installs_after() {
    use zenoh::Wait;
    let tmp = tempfile::tempdir().expect("tmp");
    let t = tmp.path();
    let k = keys_in(t, "keys");
    let store = Store::open(t.join("store")).expect("store");
    let v1 = store
        .publish("r1", &model_dir(t, "m1", 1), &k.signer, 16 * 1024, DAYS)
        .expect("v1");
    let signed = store.current("r1").expect("c").expect("v1");
    let (reg_ep, rogue_ep) = (free_endpoint(), free_endpoint());
    let rogue = peer(&rogue_ep);
    // The rogue answers the manifest query with the genuine manifest and every chunk with
    // the genuine bytes plus a megabyte more.
    let json = signed.to_json().expect("json");
    let _mq = rogue
        .declare_queryable(skylane_core::keys::manifest("r1"))
        .callback(move |q| {
            let _ = q.reply(q.key_expr().clone(), json.clone()).wait();
        })
        .wait()
        .expect("manifest queryable");
    let object = std::fs::read(store.object_path(&v1.artifact_sha256)).expect("object");
    let chunk = v1.chunk_size as usize;
    let served = std::sync::Arc::new(std::sync::atomic::AtomicUsize::new(0));
    let n = served.clone();
    let _aq = rogue
        .declare_queryable(format!("{}/registry/artifact/**", skylane_core::keys::ROOT))
        .callback(move |q| {
            let i: usize = q
                .key_expr()
                .as_str()
                .rsplit('/')
                .next()
                .and_then(|s| s.parse().ok())
                .unwrap_or(0);
            let mut bytes = object
                .get(i * chunk..((i + 1) * chunk).min(object.len()))
                .unwrap_or_default()
                .to_vec();
            bytes.extend(std::iter::repeat_n(0u8, 1 << 20));
            n.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
            let _ = q.reply(q.key_expr().clone(), bytes).wait();
        })
        .wait()
        .expect("artifact queryable");
    let f = follower_at(&k.dir, &t.join("cache"), "r1", &[&reg_ep, &rogue_ep]);
    let r = refusal(&f, 1, "too_large");
    assert!(
        r["reason"].as_str().expect("reason").contains("cut off"),
        "{r}"
    );
    // Cut off at the first oversized chunk: the rest of the window was asked for, no more.
    assert!(served.load(std::sync::atomic::Ordering::SeqCst) <= 8);
    // The rogue leaves, the registry comes: after the retry wait, the genuine bytes install.
    drop(_aq);
    drop(_mq);
    let _ = rogue.close().wait();
    let _reg = registry(store.root(), &reg_ep);
    assert_eq!(installed(&f, 1)["sha256"], v1.artifact_sha256.as_str());
}

#[test]
fn an_expired_manifest_is_refused_when_new_and_reported_stale_when_in_use() {
    let tmp = tempfile::tempdir().expect("tmp");
    let t = tmp.path();
    let k = keys_in(t, "keys");
    let store_dir = t.join("store");
    let ep = free_endpoint();
    let _reg = registry(&store_dir, &ep);
    let f = follower(&k.dir, &t.join("cache"), "r1", &ep);
    let out = skylane()
        .args([
            "registry",
            "publish",
            "--route",
            "r1",
            "--expires-in",
            "3s",
            "--store",
        ])
        .arg(&store_dir)
        .arg("--keys")
        .arg(&k.dir)
        .args(["--connect", &ep])
        .arg(model_dir(t, "m1", 1))
        .output()
        .expect("publish");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v = installed(&f, 1);
    assert_eq!(v["stale"], false);
    let until = v["valid_until_unix_s"].as_u64().expect("valid until");
    assert!(until <= unix_now() + 4, "{v}");
    // In use past its expiry: kept, reported stale.
    let s = f.next_json(WAIT, |v| v["event"] == "stale");
    assert_eq!(
        (s["version"].clone(), s["valid_until_unix_s"].clone()),
        (1.into(), until.into())
    );
    assert!(unix_now() >= until);
    // A new version that has already expired is refused.
    let store = Store::open(&store_dir).expect("store");
    let b1 = store
        .current("r1")
        .expect("c")
        .expect("v1")
        .body_unverified()
        .expect("b");
    sign_into(
        &store,
        &k.signer,
        &ManifestBody {
            version: 2,
            published_unix_s: unix_now() - 20,
            expires_unix_s: unix_now() - 10,
            ..b1
        },
    );
    refusal(&f, 2, "expired");
    // A fresh signature brings it back to valid.
    let out = skylane()
        .args(["registry", "resign", "--route", "r1", "--store"])
        .arg(&store_dir)
        .arg("--keys")
        .arg(&k.dir)
        .args(["--connect", &ep])
        .output()
        .expect("resign");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v = installed(&f, 3);
    assert_eq!(v["stale"], false);
}

#[test]
fn a_corrupt_manifest_in_the_store_is_skipped_and_named_the_registry_serves_on() {
    let tmp = tempfile::tempdir().expect("tmp");
    let t = tmp.path();
    let k = keys_in(t, "keys");
    let store_dir = t.join("store");
    let store = Store::open(&store_dir).expect("store");
    store
        .publish("r1", &model_dir(t, "m1", 1), &k.signer, 16 * 1024, DAYS)
        .expect("v1");
    let bad = store_dir.join("manifests/r1/00000000000000000002.json");
    std::fs::write(&bad, b"{\"format_version\": 2, \"key_id\": ").expect("corrupt");
    let ep = free_endpoint();
    let log = t.join("registry.log");
    let mut c = Command::new(bin("skylane-registry"));
    c.args(["serve", "--store"])
        .arg(&store_dir)
        .arg("--public-key")
        .arg(&k.dir)
        .args(["--listen", &ep, "--poll-ms", "200"])
        .stderr(std::fs::File::create(&log).expect("log"));
    let _reg = Proc::start(c, false);
    let f = follower(&k.dir, &t.join("cache"), "r1", &ep);
    installed(&f, 1);
    let lines = skylane_e2e::lines_with(&log, "manifest skipped");
    assert_eq!(lines.len(), 1, "logged once: {lines:#?}");
    assert!(
        lines[0].contains("00000000000000000002.json"),
        "{}",
        lines[0]
    );
    // The rescans go on: a new version is served, the corrupt file still not re-read.
    store
        .publish("r1", &model_dir(t, "m3", 3), &k.signer, 16 * 1024, DAYS)
        .expect("v3");
    installed(&f, 3);
    assert_eq!(skylane_e2e::lines_with(&log, "manifest skipped").len(), 1);
    // `registry list` names it too, and lists the rest.
    let out = skylane()
        .args(["registry", "list", "--store"])
        .arg(&store_dir)
        .output()
        .expect("list");
    assert!(out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("skipped") && err.contains("00000000000000000002.json"),
        "{err}"
    );
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(text.contains("v1") && text.contains("v3"), "{text}");
}
