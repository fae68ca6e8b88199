//! The fleet across machines, for real: Linux network namespaces joined by veth links on a
//! bridge — a ground namespace (the shipped router config run by `skylane router`, the
//! registry and the telemetry service, all started by `skylane fleet up`), two drone
//! namespaces (each a `skylane drone` following the route's model through the router),
//! and a rogue namespace. Everything goes over mutual TLS with certificates from `skylane
//! certs init`.
//! - both flights complete, with MWMD and MCTD in the fleet report;
//! - the rogue without a certificate, or over plain TCP, cannot connect; with drone-1's
//!   certificate its put on drone-2's telemetry key, its manifest announcement, its answers
//!   to artifact, manifest and report queries are dropped, and the report shows none of it;
//! - drone-1's link is cut mid-flight (`ip link set … down`, 4 s, then up): its telemetry
//!   is held and delivered, every sequence number accounted for (none missing, none left
//!   undelivered by the drone).
//!
//! The drones fly the real-time clock (the link cut must fall mid-flight) at 64x36, each
//! taking off only once its inference answered the pre-flight probe frame (its model fetched
//! over the namespace link, chunk by chunk with retries). The load this assumes: the CPU
//! answers a 64x36 frame within the 500 ms command timeout at least once every 10 s (the
//! failsafe's landing limit), which holds with `stress-ng --cpu 2` beside it on 2 cores.
//!
//! Needs root and iproute2 (CI has both: `deploy/setup.sh` installs iproute2); elsewhere it
//! says why and skips.

mod drone_common;
mod fleet_common;
mod follow_common;
mod netns_common;
mod secure_common;

use drone_common::{summary, wait_output};
use fleet_common::Proc;
use follow_common::*;
use netns_common::{cannot_run, Net, GROUND_IP};
use secure_common::*;
use skylane_e2e::skylane;
use std::path::Path;
use std::process::Stdio;
use std::time::{Duration, Instant};

const MARK: &str = "ROGUE-ANSWER";

/// The report as the fleet's operator sees it, from the ground namespace.
fn report(net: &Net, fleet: &Path, out: &Path) -> Option<serde_json::Value> {
    let mut c = skylane();
    c.args(["fleet", "report", "--fleet"])
        .arg(fleet)
        .arg("--out")
        .arg(out);
    let o = net.exec("ground", &c).output().ok()?;
    let err = String::from_utf8_lossy(&o.stderr);
    if !o.status.success() || err.contains("no telemetry service answered") {
        return None;
    }
    serde_json::from_slice(&std::fs::read(out.join("report.json")).ok()?).ok()
}

fn flight_of<'a>(r: &'a serde_json::Value, id: &str) -> Option<&'a serde_json::Value> {
    r["flights"]
        .as_array()?
        .iter()
        .find(|f| f["drone_id"] == id)
}

#[test]
fn a_fleet_across_namespaces_flies_and_lets_no_one_in() {
    if let Some(why) = cannot_run() {
        eprintln!("SKIPPED: {why}; this test runs in CI, as root");
        return;
    }
    let tmp = tempfile::tempdir().expect("tmp");
    let t = tmp.path();
    let home = t.join("home");
    vgg16_store(&home);
    let routes = t.join("routes");
    let route_file = straight_route(&routes, "e2e-ns", 12.0);
    collect(&route_file, 2, &t.join("ds.mcap"));
    train(&home, &t.join("ds.mcap"), &t.join("m1"), 1);
    let keys = t.join("keys");
    init_keys(&keys);
    let store = t.join("store");
    publish(
        &store,
        &keys,
        &fleet_common::free_endpoint(),
        "e2e-ns",
        &t.join("m1"),
    );

    let router = format!("tls/{GROUND_IP}:7447");
    let certs = t.join("certs");
    let drones = ["drone-1", "drone-2"];
    // The shipped fleet's identities; its router config, as shipped.
    let fleet = SecureFleet {
        router: &router,
        certs: &certs,
        router_config: &shipped_router_config(),
        keys: &keys,
        store: &store,
        state: &t.join("state"),
        routes: &routes,
        drones: drones
            .iter()
            .map(|d| {
                (
                    d.to_string(),
                    "e2e-ns".to_string(),
                    t.join(format!("cache-{d}")),
                )
            })
            .collect(),
    }
    .write(&t.join("fleet.toml"));
    certs_init_to(&fleet, &[GROUND_IP], Some(&t.join("router-unused.json5")));

    let net = match Net::build(&["drone1", "drone2", "rogue"]) {
        Ok(n) => n,
        Err(e) => panic!("building the network: {e}"),
    };
    let mut up = skylane();
    up.args(["fleet", "up", "--drones", "0", "--fleet"])
        .arg(&fleet)
        .env("SKYLANE_LOG", "warn")
        .stdout(Stdio::null())
        .stderr(std::fs::File::create(t.join("ground.log")).expect("log"));
    let ground = Proc::start(net.exec("ground", &up), false);
    let deadline = Instant::now() + Duration::from_secs(60);
    while report(&net, &fleet, &t.join("r0")).is_none() {
        assert!(
            Instant::now() < deadline,
            "the ground did not come up:\n{}",
            std::fs::read_to_string(t.join("ground.log")).unwrap_or_default()
        );
        std::thread::sleep(Duration::from_millis(500));
    }

    // The drones, each in its namespace.
    let flying: Vec<(String, std::process::Child)> = drones
        .iter()
        .enumerate()
        .map(|(i, id)| {
            let mut c = drone(
                &home,
                id,
                &t.join(format!("{id}.mcap")),
                &t.join(format!("{id}.log")),
            );
            c.arg("--fleet")
                .arg(&fleet)
                .args(["--clock", "real-time"])
                .env_remove("SKYLANE_ROUTES_DIR");
            let mut c = net.exec(&format!("drone{}", i + 1), &c);
            c.stdin(Stdio::null())
                .stdout(Stdio::piped())
                .stderr(std::fs::File::create(t.join(format!("{id}.log"))).expect("log"));
            (id.to_string(), c.spawn().expect("drone"))
        })
        .collect();

    // The rogue: no certificate, plain TCP.
    let ca_only = t.join("ca-only.json5");
    std::fs::write(
        &ca_only,
        format!(
            "{{ mode: 'client', connect: {{ endpoints: ['{router}'], timeout_ms: 2000 }}, scouting: {{ multicast: {{ enabled: false }} }}, transport: {{ link: {{ tls: {{ root_ca_certificate: {:?} }} }} }} }}",
            certs.join("ca.pem").display().to_string()
        ),
    )
    .expect("config");
    let mut c = rogue();
    c.args(["connect", "--zenoh-config"]).arg(&ca_only);
    let no_cert = json_of(net.exec("rogue", &c));
    assert_eq!(no_cert["connected"], false, "{no_cert}");
    let mut c = rogue();
    c.args([
        "connect",
        "--mode",
        "client",
        "--connect",
        &router.replace("tls/", "tcp/"),
    ]);
    let plain = json_of(net.exec("rogue", &c));
    assert_eq!(plain["connected"], false, "{plain}");

    // Drone-1's link cut once it flies.
    let t0 = Instant::now();
    loop {
        let r = report(&net, &fleet, &t.join("r1"));
        if r.as_ref()
            .and_then(|r| flight_of(r, "drone-1"))
            .and_then(|f| f["samples"].as_u64())
            .is_some_and(|n| n >= 8)
        {
            break;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(120),
            "drone-1 does not fly:\n{}",
            std::fs::read_to_string(t.join("drone-1.log")).unwrap_or_default()
        );
        std::thread::sleep(Duration::from_millis(300));
    }
    net.link("drone1", 0, false);
    // Meanwhile, from the rogue namespace with drone-1's certificate.
    let mut a = rogue();
    a.args([
        "attack",
        "--victim",
        "drone-2",
        "--route",
        "e2e-ns",
        "--hold-ms",
        "3500",
    ])
    .args(zenoh_flags("drone", &router, &certs, "drone-1"));
    let attack = net
        .exec("rogue", &a)
        .stdout(Stdio::piped())
        .spawn()
        .expect("attack");
    std::thread::sleep(Duration::from_millis(1500));
    let sha = skylane_registry::Store::open(&store)
        .expect("store")
        .current("e2e-ns")
        .expect("current")
        .expect("v1")
        .body_unverified()
        .expect("body")
        .artifact_sha256;
    let probe = |ns: &str, key: &str, id: &str| {
        let mut c = rogue();
        c.args(["probe", "--key", key])
            .args(zenoh_flags("drone", &router, &certs, id));
        json_of(net.exec(ns, &c))
    };
    let artifact = probe(
        "drone2",
        &skylane_core::keys::artifact_chunk(&sha, 0),
        "drone-2",
    );
    let manifest = probe("drone2", &skylane_core::keys::manifest("e2e-ns"), "drone-2");
    let rep = probe(
        "ground",
        skylane_core::keys::TELEMETRY_REPORT,
        "skylane-operator",
    );
    std::thread::sleep(Duration::from_millis(1000));
    net.link("drone1", 0, true);
    let attack = attack.wait_with_output().expect("attack");
    let attack: serde_json::Value = serde_json::from_str(
        String::from_utf8_lossy(&attack.stdout)
            .lines()
            .last()
            .unwrap_or("{}"),
    )
    .expect("attack json");
    assert_eq!(attack["connected"], true, "{attack}");
    assert_eq!(attack["eavesdropped"], 0, "{attack}");
    for (what, p) in [
        ("artifact", &artifact),
        ("manifest", &manifest),
        ("report", &rep),
    ] {
        let replies = p["replies"].as_array().expect("replies");
        assert!(!replies.is_empty(), "{what}: {p}");
        assert!(
            replies
                .iter()
                .all(|r| !r.as_str().unwrap_or("").contains(MARK)),
            "{what}: a forged answer got through: {p}"
        );
    }

    // Both flights complete; drone-1's telemetry arrived whole.
    let mut produced = std::collections::HashMap::new();
    for (id, c) in flying {
        let (st, out, _) = wait_output(c, Duration::from_secs(180));
        let log = std::fs::read_to_string(t.join(format!("{id}.log"))).unwrap_or_default();
        assert!(st.success(), "drone {id}:\n{log}");
        let s = summary(&out);
        assert_eq!(s["outcome"]["status"], "completed", "{id}: {s}\n{log}");
        assert_eq!(s["telemetry_dropped"], 0, "{id}: {s}");
        assert_eq!(s["telemetry_undelivered"], 0, "{id}: {s}");
        // At close the telemetry service, through the router, said it has every sample.
        assert_eq!(s["telemetry_confirmed"], true, "{id}: {s}");
        produced.insert(id, s["steps"].as_u64().expect("steps"));
    }
    std::thread::sleep(Duration::from_millis(800));
    let r = report(&net, &fleet, &t.join("report")).expect("final report");
    let flights = r["flights"].as_array().expect("flights");
    assert_eq!(flights.len(), 2, "only the two drones' flights: {r}");
    for id in drones {
        let f = flight_of(&r, id).unwrap_or_else(|| panic!("{id}: {r}"));
        assert_eq!(f["completion"]["status"], "completed", "{f}");
        assert!(
            f["mctd_m"].as_f64().is_some() && f["mwmd_m"].as_f64().is_some(),
            "{f}"
        );
        // Every step's sample arrived, the cut one's included: none missing.
        assert_eq!(
            f["samples"].as_u64(),
            produced.get(id).copied(),
            "{id}: {f}"
        );
        assert_eq!(f["missing_count"], 0, "{id}: {f}");
        assert!(!f["flight_id"].as_str().unwrap_or("").contains(MARK), "{f}");
        assert!(
            f["model_status"]["refused"].is_null(),
            "{id} saw a forged manifest: {f}"
        );
    }
    let drone_ids: Vec<&str> = r["drones"]
        .as_array()
        .expect("drones")
        .iter()
        .filter_map(|d| d["drone_id"].as_str())
        .collect();
    assert_eq!(drone_ids, drones, "{r}");
    assert_eq!(r["rejected_samples"], 0, "{r}");
    drop(ground);
    drop(net);
}
