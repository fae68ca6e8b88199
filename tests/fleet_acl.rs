//! The shipped router configuration (`deploy/zenohd/router.json5`, generated from
//! fleet-config/fleet.toml) run as it is — by `skylane router`, and by the real `zenohd`
//! where installed — with certificates from `skylane certs init`, and every service a real
//! process connecting through it over mutual TLS:
//! - each identity does its job: the registry serves, a drone's follower installs the
//!   model, stand-in drones' telemetry reaches the telemetry service (drone-2's over a link
//!   that loses three samples: two the telemetry service asks drone-2 for again and gets,
//!   and the flight's last, which drone-2 learns the ground lacks from its receipt query),
//!   an operator gets the report;
//! - nothing else goes: no certificate, a plain TCP link, or a certificate of another CA
//!   does not connect; with drone-1's certificate, a put on drone-2's telemetry key, a
//!   manifest announcement, answers to artifact, manifest and report queries, another
//!   drone's liveliness token, eavesdropping on telemetry and a registry rescan all get
//!   nowhere; a certificate of the fleet's CA for an identity the router does not know can
//!   do nothing at all. The report shows none of it.

mod fleet_common;
mod follow_common;
mod secure_common;

use fleet_common::{write_model, write_route, Proc, BACKBONE};
use secure_common::*;
use skylane_e2e::{bin, skylane};
use std::path::Path;
use std::process::Command;
use std::time::{Duration, Instant};

const WAIT: Duration = Duration::from_secs(30);
const MARK: &str = "ROGUE-ANSWER";

/// The fleet's operator asks for the report (retrying until the services are up).
fn report(fleet: &Path, out: &Path) -> serde_json::Value {
    let deadline = Instant::now() + WAIT;
    loop {
        let o = skylane()
            .args(["fleet", "report", "--fleet"])
            .arg(fleet)
            .arg("--out")
            .arg(out)
            .output()
            .expect("report");
        let text = String::from_utf8_lossy(&o.stderr).to_string();
        if o.status.success() && !text.contains("no telemetry service answered") {
            return serde_json::from_slice(&std::fs::read(out.join("report.json")).expect("json"))
                .expect("report json");
        }
        assert!(Instant::now() < deadline, "no report: {text}");
        std::thread::sleep(Duration::from_millis(300));
    }
}

fn stand_in(routes: &Path, router: &str, certs: &Path, id: &str) -> Command {
    let mut c = Command::new(bin("skylane-telemetry"));
    c.args(["simulate", "--route", "r1", "--routes-dir"])
        .arg(routes)
        .args(["--id", id, "--rate-hz", "50", "--end-seq", "40", "--finish"])
        .args(["--wait-subscriber-ms", "15000"])
        .args(zenoh_flags("drone", router, certs, id))
        .env("SKYLANE_LOG", "warn");
    c
}

fn scenario(zenohd: Option<&Path>) {
    let tmp = tempfile::tempdir().expect("tmp");
    let t = tmp.path();
    let routes = write_route(t, "r1");
    let keys = t.join("keys");
    follow_common::init_keys(&keys);
    let store = t.join("store");
    let model = t.join("m1");
    write_model(&model, "r1", BACKBONE, &vec![7u8; 40_000]);
    follow_common::publish(&store, &keys, &fleet_common::free_endpoint(), "r1", &model);
    let sha = skylane_registry::Store::open(&store)
        .expect("store")
        .current("r1")
        .expect("current")
        .expect("v1")
        .body_unverified()
        .expect("body")
        .artifact_sha256;

    // The shipped fleet's identities (drone-1..3), certificates for them.
    let router = free_tls_endpoint();
    let certs = t.join("certs");
    let fleet = SecureFleet {
        router: &router,
        certs: &certs,
        router_config: &t.join("router-unused.json5"),
        keys: &keys,
        store: &store,
        state: &t.join("state"),
        routes: &routes,
        drones: shipped_drones(t, "r1"),
    }
    .write(&t.join("fleet.toml"));
    certs_init(&fleet, &[]);
    // The generated config is the shipped one (the shipped fleet's identities).
    assert_eq!(
        std::fs::read_to_string(t.join("router-unused.json5")).expect("generated"),
        std::fs::read_to_string(shipped_router_config()).expect("shipped")
    );

    let _router = Proc::start(router_command(zenohd, &router, &certs), false);
    let mut reg = Command::new(bin("skylane-registry"));
    reg.args(["serve", "--store"])
        .arg(&store)
        .arg("--public-key")
        .arg(&keys)
        .args(["--poll-ms", "200"])
        .args(zenoh_flags("registry", &router, &certs, "skylane-registry"))
        .env("SKYLANE_LOG", "warn");
    let _reg = Proc::start(reg, false);
    let mut tel = Command::new(bin("skylane-telemetry"));
    tel.args(["serve", "--snapshot-ms", "100", "--routes-dir"])
        .arg(&routes)
        .arg("--state-dir")
        .arg(t.join("state"))
        .args(zenoh_flags(
            "telemetry",
            &router,
            &certs,
            "skylane-telemetry",
        ))
        .env("SKYLANE_LOG", "warn");
    let _tel = Proc::start(tel, false);
    let first = report(&fleet, &t.join("report0"));
    assert_eq!(first["flights"].as_array().map(Vec::len), Some(0));

    // A drone's follower installs the model through the router.
    let mut f = Command::new(bin("skylane-registry"));
    f.args(["follow", "--route", "r1", "--public-key"])
        .arg(&keys)
        .args([
            "--backbone-sha256",
            BACKBONE,
            "--requery-ms",
            "300",
            "--cache",
        ])
        .arg(t.join("cache-follower"))
        .args(zenoh_flags("drone", &router, &certs, "drone-2"))
        .env("SKYLANE_LOG", "warn");
    let follower = Proc::start(f, true);
    let v = follower.next_json(WAIT, |v| v["event"] == "installed");
    assert_eq!(v["sha256"], sha.as_str());

    // Stand-in drones' telemetry gets through; what drone-2's link lost the telemetry
    // service asks drone-2 for, through the router, and gets; the flight's last sample,
    // lost too, drone-2 puts again after asking for a receipt.
    let d1 = stand_in(&routes, &router, &certs, "drone-1")
        .stdout(std::process::Stdio::piped())
        .spawn()
        .expect("d1");
    let d2 = stand_in(&routes, &router, &certs, "drone-2")
        .args(["--lose", "5", "--lose", "17", "--lose", "39"])
        .stdout(std::process::Stdio::piped())
        .spawn()
        .expect("d2");
    let sim = |c: std::process::Child| {
        let o = c.wait_with_output().expect("stand-in");
        assert!(o.status.success(), "stand-in failed");
        let last = String::from_utf8_lossy(&o.stdout)
            .lines()
            .last()
            .unwrap_or("{}")
            .to_string();
        serde_json::from_str::<serde_json::Value>(&last).expect("stand-in json")
    };
    let (s1, s2) = (sim(d1), sim(d2));
    assert_eq!(
        (&s1["published"], &s1["resent"]),
        (&40.into(), &0.into()),
        "{s1}"
    );
    assert_eq!(
        (&s2["published"], &s2["resent"], &s2["resent_at_receipt"]),
        (&37.into(), &3.into(), &1.into()),
        "{s2}"
    );

    // No certificate, plain TCP, another CA: no link at all.
    let ca_only = t.join("ca-only.json5");
    std::fs::write(
        &ca_only,
        format!(
            "{{ mode: 'client', connect: {{ endpoints: ['{router}'], timeout_ms: 2000 }}, scouting: {{ multicast: {{ enabled: false }} }}, transport: {{ link: {{ tls: {{ root_ca_certificate: {:?} }} }} }} }}",
            certs.join("ca.pem").display().to_string()
        ),
    )
    .expect("ca-only config");
    let no_cert = json_of({
        let mut c = rogue();
        c.args(["connect", "--zenoh-config"]).arg(&ca_only);
        c
    });
    assert_eq!(
        no_cert["connected"], false,
        "no client certificate: {no_cert}"
    );
    let tcp = router.replace("tls/", "tcp/");
    let plain = json_of({
        let mut c = rogue();
        c.args(["connect", "--mode", "client", "--connect", &tcp]);
        c
    });
    assert_eq!(plain["connected"], false, "plain TCP: {plain}");
    let other = t.join("other-certs");
    let other_fleet = SecureFleet {
        router: &router,
        certs: &other,
        router_config: &t.join("other-router.json5"),
        keys: &keys,
        store: &store,
        state: &t.join("state"),
        routes: &routes,
        drones: vec![("drone-1".into(), "r1".into(), t.join("x"))],
    }
    .write(&t.join("other-fleet.toml"));
    certs_init(&other_fleet, &[]);
    // It trusts the fleet's CA (so the link would come up if the router took it) and
    // presents the other CA's drone-1.
    let forged_cfg = t.join("forged.json5");
    std::fs::write(
        &forged_cfg,
        format!(
            "{{ mode: 'client', connect: {{ endpoints: ['{router}'], timeout_ms: 2000 }}, scouting: {{ multicast: {{ enabled: false }} }}, transport: {{ link: {{ tls: {{ root_ca_certificate: {:?}, connect_certificate: {:?}, connect_private_key: {:?}, enable_mtls: true }} }} }} }}",
            certs.join("ca.pem").display().to_string(),
            other.join("drone-1/cert.pem").display().to_string(),
            other.join("drone-1/key.pem").display().to_string(),
        ),
    )
    .expect("forged config");
    let forged = json_of({
        let mut c = rogue();
        c.args(["connect", "--zenoh-config"]).arg(&forged_cfg);
        c
    });
    assert_eq!(forged["connected"], false, "another CA's drone-1: {forged}");

    // With drone-1's genuine certificate: the attack, and probes while it holds.
    let mut a = rogue();
    a.args([
        "attack",
        "--victim",
        "drone-2",
        "--route",
        "r1",
        "--hold-ms",
        "4000",
    ])
    .args(zenoh_flags("drone", &router, &certs, "drone-1"));
    let attack = a
        .stdout(std::process::Stdio::piped())
        .spawn()
        .expect("attack");
    std::thread::sleep(Duration::from_millis(1500));
    let probe = |key: &str, id: &str| {
        let mut c = rogue();
        c.args(["probe", "--key", key])
            .args(zenoh_flags("drone", &router, &certs, id));
        json_of(c)
    };
    let artifact = probe(&skylane_core::keys::artifact_chunk(&sha, 0), "drone-2");
    let manifest = probe(&skylane_core::keys::manifest("r1"), "drone-2");
    let rep = probe(skylane_core::keys::TELEMETRY_REPORT, "skylane-operator");
    let attack = attack.wait_with_output().expect("attack");
    let attack: serde_json::Value = serde_json::from_str(
        String::from_utf8_lossy(&attack.stdout)
            .lines()
            .last()
            .unwrap_or("{}"),
    )
    .expect("attack json");
    for (what, p) in [
        ("artifact", &artifact),
        ("manifest", &manifest),
        ("report", &rep),
    ] {
        let replies = p["replies"].as_array().expect("replies");
        assert!(
            !replies.is_empty(),
            "{what}: the genuine service answered: {p}"
        );
        assert!(
            replies
                .iter()
                .all(|r| !r.as_str().unwrap_or("").contains(MARK)),
            "{what}: a forged answer got through: {p}"
        );
    }
    assert_eq!(attack["connected"], true, "{attack}");
    assert!(attack["puts"].as_u64() > Some(10), "{attack}");
    assert_eq!(
        attack["eavesdropped"], 0,
        "drone-1 heard telemetry: {attack}"
    );
    assert_eq!(
        attack["rescan_replies"], 0,
        "drone-1 made the registry rescan: {attack}"
    );

    // A certificate of the fleet's CA for an identity the router does not know.
    let intruder = SecureFleet {
        router: &router,
        certs: &certs,
        router_config: &t.join("intruder-router.json5"),
        keys: &keys,
        store: &store,
        state: &t.join("state"),
        routes: &routes,
        drones: vec![("intruder-1".into(), "r1".into(), t.join("y"))],
    }
    .write(&t.join("intruder-fleet.toml"));
    certs_init(&intruder, &[]);
    let mut a = rogue();
    a.args([
        "attack",
        "--victim",
        "drone-3",
        "--route",
        "r1",
        "--hold-ms",
        "1500",
    ])
    .args(zenoh_flags("drone", &router, &certs, "intruder-1"));
    let unknown = json_of(a);
    assert_eq!(unknown["connected"], true, "{unknown}");
    assert_eq!(unknown["eavesdropped"], 0, "{unknown}");

    // The report shows none of it.
    std::thread::sleep(Duration::from_millis(500));
    let r = report(&fleet, &t.join("report"));
    let flights = r["flights"].as_array().expect("flights");
    let mut ids: Vec<(String, String)> = flights
        .iter()
        .map(|f| {
            (
                f["drone_id"].as_str().unwrap_or("").to_string(),
                f["flight_id"].as_str().unwrap_or("").to_string(),
            )
        })
        .collect();
    ids.sort();
    assert_eq!(
        ids,
        [
            ("drone-1".to_string(), "f1".to_string()),
            ("drone-2".to_string(), "f1".to_string())
        ],
        "{r}"
    );
    for f in flights {
        assert_eq!(f["samples"], 40, "{f}");
        assert_eq!(f["missing_count"], 0, "{f}");
        let late = if f["drone_id"] == "drone-2" { 2 } else { 0 };
        assert_eq!(f["late"], late, "{f}");
        // drone-2's last sample (the one that ends the flight) came after its receipt.
        assert_eq!(f["state"], "done", "{f}");
    }
    let drones: Vec<&str> = r["drones"]
        .as_array()
        .expect("drones")
        .iter()
        .filter_map(|d| d["drone_id"].as_str())
        .collect();
    assert!(
        !drones.contains(&"drone-99") && !drones.contains(&"intruder-1"),
        "{drones:?}"
    );
    assert_eq!(r["rejected_samples"], 0, "{r}");
    // The drone's follower never saw the forged announcements.
    let rx = follower.lines.as_ref().expect("lines");
    while let Ok(l) = rx.try_recv() {
        assert!(!l.contains("refused") && !l.contains("999"), "{l}");
    }
}

#[test]
fn the_shipped_router_config_lets_each_identity_do_its_job_and_nothing_else() {
    scenario(None);
}

#[test]
fn the_real_zenohd_enforces_the_same_file() {
    let Some(z) = zenohd() else {
        eprintln!(
            "SKIPPED: zenohd is not installed (deploy/README.md: `cargo install zenohd --version 1.10.2 --locked`, or set ZENOHD); the same checks ran against `skylane router` from the same file"
        );
        return;
    };
    scenario(Some(&z));
}

/// The router caps thumbnails as it caps telemetry (issue 30): through the shipped config,
/// a drone's thumbnail over `skylane_core::wire::THUMBNAIL_MAX_BYTES` on its own key is
/// dropped at the router — the telemetry service's identity, subscribed, never gets it —
/// while one at the limit and a small one arrive.
#[test]
fn the_router_drops_oversized_thumbnails() {
    use zenoh::Wait;
    let tmp = tempfile::tempdir().expect("tmp");
    let t = tmp.path();
    let router = free_tls_endpoint();
    let certs = t.join("certs");
    let fleet = SecureFleet {
        router: &router,
        certs: &certs,
        router_config: &t.join("router-unused.json5"),
        keys: &t.join("keys"),
        store: &t.join("store"),
        state: &t.join("state"),
        routes: &t.join("routes"),
        drones: shipped_drones(t, "r1"),
    }
    .write(&t.join("fleet.toml"));
    certs_init(&fleet, &[]);
    let _router = Proc::start(router_command(None, &router, &certs), false);
    let session = |role: &str, id: &str| {
        let s = skylane_zenoh::ZenohSettings {
            file: Some(role_config(role)),
            connect: vec![router.clone()],
            tls: Some(skylane_zenoh::TlsIdentity::in_folder(&certs, id)),
            ..Default::default()
        };
        zenoh::open(s.build().expect("config"))
            .wait()
            .expect("zenoh")
    };
    let ground = session("telemetry", "skylane-telemetry");
    let got = std::sync::Arc::new(std::sync::Mutex::new(Vec::<usize>::new()));
    let g = got.clone();
    let _sub = ground
        .declare_subscriber(skylane_core::keys::THUMBNAIL_ALL)
        .callback(move |s| g.lock().expect("lock").push(s.payload().len()))
        .wait()
        .expect("subscriber");
    let drone = session("drone", "drone-1");
    let key = skylane_core::keys::thumbnail("drone-1");
    let max = skylane_core::wire::THUMBNAIL_MAX_BYTES;
    // Wait for the route: small puts until one arrives.
    let deadline = Instant::now() + WAIT;
    while got.lock().expect("lock").is_empty() {
        assert!(Instant::now() < deadline, "no thumbnail through the router");
        drone.put(&key, vec![1u8; 100]).wait().expect("put");
        std::thread::sleep(Duration::from_millis(200));
    }
    got.lock().expect("lock").clear();
    for len in [max + 1, 4 * max, max, 100] {
        drone.put(&key, vec![7u8; len]).wait().expect("put");
        std::thread::sleep(Duration::from_millis(300));
    }
    std::thread::sleep(Duration::from_millis(700));
    assert_eq!(*got.lock().expect("lock"), vec![max, 100]);
    let _ = drone.close().wait();
    let _ = ground.close().wait();
}
