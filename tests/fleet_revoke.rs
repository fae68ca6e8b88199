//! Revoking a drone's certificate while it flies, across network namespaces (issue 30): a
//! ground namespace runs `skylane fleet up` (the router from the fleet's generated config,
//! the registry, the telemetry service); drone-1 and drone-2 each fly a stand-in flight
//! (`skylane-telemetry simulate`, real telemetry over mutual TLS with its own certificate
//! copied to its own folder, as on its own machine) from their own namespaces.
//! - `skylane certs revoke drone-2` while both fly: the running router reloads its
//!   regenerated configuration, and from then on nothing of drone-2's old certificate
//!   reaches the ground — within `skylane_zenoh::defaults::REVOCATION_WITHIN` of the command
//!   its telemetry stops for good, while drone-1's goes on;
//! - `skylane certs init` issues drone-2 a certificate of the next generation (common name
//!   `drone-2.g1`): with it, drone-2's next flight reaches the ground again.
//!
//! Needs root and iproute2; elsewhere it says why and skips.

mod fleet_common;
mod netns_common;
mod secure_common;

use fleet_common::{write_route, Proc};
use netns_common::{cannot_run, Net, GROUND_IP};
use secure_common::*;
use skylane_e2e::{bin, skylane};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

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

/// Samples the ground has of `drone`'s flight `flight` (0 when it has none).
fn samples(r: &serde_json::Value, drone: &str, flight: &str) -> u64 {
    r["flights"]
        .as_array()
        .and_then(|a| {
            a.iter()
                .find(|f| f["drone_id"] == drone && f["flight_id"] == flight)
        })
        .and_then(|f| f["samples"].as_u64())
        .unwrap_or(0)
}

/// `id`'s own machine: the CA certificate and its identity's folder, copied (0700/0600).
fn machine(certs: &Path, at: &Path, id: &str) -> PathBuf {
    use std::os::unix::fs::PermissionsExt;
    let dir = at.join(format!("machine-{id}"));
    std::fs::create_dir_all(dir.join(id)).expect("mkdir");
    std::fs::copy(certs.join("ca.pem"), dir.join("ca.pem")).expect("ca");
    for f in ["cert.pem", "key.pem"] {
        std::fs::copy(certs.join(id).join(f), dir.join(id).join(f)).expect("copy");
    }
    for (p, m) in [
        (dir.clone(), 0o700),
        (dir.join(id), 0o700),
        (dir.join(id).join("key.pem"), 0o600),
    ] {
        std::fs::set_permissions(&p, std::fs::Permissions::from_mode(m)).expect("chmod");
    }
    dir
}

/// A stand-in flight of `id` (flight `flight`, 10 samples a second for up to 300 s) with the
/// certificates of `machine`, in namespace `ns`.
fn fly(
    net: &Net,
    ns: &str,
    routes: &Path,
    machine: &Path,
    id: &str,
    flight: &str,
    log: &Path,
) -> Proc {
    let router = format!("tls/{GROUND_IP}:7447");
    let mut c = Command::new(bin("skylane-telemetry"));
    c.args(["simulate", "--route", "rv", "--routes-dir"])
        .arg(routes)
        .args([
            "--id",
            id,
            "--flight",
            flight,
            "--rate-hz",
            "10",
            "--end-seq",
            "3000",
        ])
        .args(["--wait-subscriber-ms", "30000"])
        .args(zenoh_flags("drone", &router, machine, id))
        .env("SKYLANE_LOG", "warn");
    let mut c = net.exec(ns, &c);
    c.stdout(Stdio::null())
        .stderr(std::fs::File::create(log).expect("log"));
    Proc::start(c, false)
}

#[test]
fn a_revoked_drone_certificate_is_refused_while_it_flies_and_a_renewed_one_connects() {
    if let Some(why) = cannot_run() {
        eprintln!("SKIPPED: {why}; this test runs in CI, as root");
        return;
    }
    let tmp = tempfile::tempdir().expect("tmp");
    let t = tmp.path();
    let routes = write_route(t, "rv");
    let router = format!("tls/{GROUND_IP}:7447");
    let certs = t.join("certs");
    let router_config = t.join("router.json5");
    let fleet = SecureFleet {
        router: &router,
        certs: &certs,
        router_config: &router_config,
        keys: &t.join("keys"),
        store: &t.join("store"),
        state: &t.join("state"),
        routes: &routes,
        drones: ["drone-1", "drone-2"]
            .iter()
            .map(|d| {
                (
                    d.to_string(),
                    "rv".to_string(),
                    t.join(format!("cache-{d}")),
                )
            })
            .collect(),
    }
    .write(&t.join("fleet.toml"));
    certs_init(&fleet, &[GROUND_IP]);
    let m1 = machine(&certs, t, "drone-1");
    let m2 = machine(&certs, t, "drone-2");

    let net = Net::build(&["drone1", "drone2"]).unwrap_or_else(|e| panic!("network: {e}"));
    let mut up = skylane();
    up.args(["fleet", "up", "--drones", "0", "--fleet"])
        .arg(&fleet)
        .env("SKYLANE_LOG", "info");
    // (`Net::exec` copies the program, arguments and environment: the output is set here.)
    let mut up = net.exec("ground", &up);
    up.stdout(Stdio::null())
        .stderr(std::fs::File::create(t.join("ground.log")).expect("log"));
    let ground = Proc::start(up, false);
    let ground_log = || std::fs::read_to_string(t.join("ground.log")).unwrap_or_default();
    let deadline = Instant::now() + Duration::from_secs(60);
    while report(&net, &fleet, &t.join("r0")).is_none() {
        assert!(
            Instant::now() < deadline,
            "the ground did not come up:\n{}",
            ground_log()
        );
        std::thread::sleep(Duration::from_millis(500));
    }

    let d1 = fly(
        &net,
        "drone1",
        &routes,
        &m1,
        "drone-1",
        "f1",
        &t.join("d1.log"),
    );
    let d2 = fly(
        &net,
        "drone2",
        &routes,
        &m2,
        "drone-2",
        "f1",
        &t.join("d2.log"),
    );
    let deadline = Instant::now() + Duration::from_secs(60);
    loop {
        if let Some(r) = report(&net, &fleet, &t.join("r1")) {
            if samples(&r, "drone-1", "f1") >= 20 && samples(&r, "drone-2", "f1") >= 20 {
                break;
            }
        }
        assert!(
            Instant::now() < deadline,
            "the drones do not fly:\n{}\n{}",
            std::fs::read_to_string(t.join("d2.log")).unwrap_or_default(),
            ground_log()
        );
        std::thread::sleep(Duration::from_millis(300));
    }

    // Revoke drone-2 while it flies.
    let limit = skylane_zenoh::defaults::REVOCATION_WITHIN;
    let before = std::fs::read_to_string(&router_config).expect("config");
    let t0 = Instant::now();
    let o = skylane()
        .args(["certs", "revoke", "drone-2", "--fleet"])
        .arg(&fleet)
        .output()
        .expect("revoke");
    assert!(
        o.status.success(),
        "{}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    let after = std::fs::read_to_string(&router_config).expect("config");
    assert_ne!(before, after, "the router's configuration is regenerated");
    assert!(after.contains("\"drone-2.g1\"") && !after.contains("[\"drone-2\"]"));
    assert!(!certs.join("drone-2").join("key.pem").exists());

    // Watch both flights until well past the named time.
    let (mut last2, mut last2_at) = (0u64, Duration::ZERO);
    let mut at_limit: Option<(u64, u64)> = None;
    let mut end = (0u64, 0u64);
    while t0.elapsed() < limit + Duration::from_secs(5) {
        if let Some(r) = report(&net, &fleet, &t.join("r2")) {
            let (n1, n2) = (samples(&r, "drone-1", "f1"), samples(&r, "drone-2", "f1"));
            if n2 > last2 {
                (last2, last2_at) = (n2, t0.elapsed());
            }
            if at_limit.is_none() && t0.elapsed() >= limit {
                at_limit = Some((n1, n2));
            }
            end = (n1, n2);
        }
        std::thread::sleep(Duration::from_millis(250));
    }
    let (n1_limit, n2_limit) = at_limit.expect("a report after the named time");
    println!(
        "drone-2's last sample reached the ground {:.1} s after `certs revoke` (named limit {} s); samples then {last2}, at the limit {n2_limit}, {:.1} s later {}",
        last2_at.as_secs_f64(),
        limit.as_secs(),
        (t0.elapsed() - limit).as_secs_f64(),
        end.1
    );
    assert!(
        last2_at < limit,
        "drone-2's telemetry still arrived {last2_at:?} after the revocation:\n{}",
        ground_log()
    );
    assert_eq!(
        end.1, n2_limit,
        "nothing of the old certificate after the limit"
    );
    assert!(
        end.0 > n1_limit,
        "drone-1 (not revoked) flies on through the reload: {n1_limit} -> {}",
        end.0
    );
    assert!(
        ground_log().contains("reloading"),
        "the router reloaded:\n{}",
        ground_log()
    );
    drop(d2);

    // A renewed certificate: the next generation's, on drone-2's machine.
    certs_init(&fleet, &[GROUND_IP]);
    assert_eq!(
        skylane_zenoh::certs::common_name(&certs.join("drone-2").join("cert.pem")).expect("cn"),
        "drone-2.g1"
    );
    let m2 = machine(&certs, t, "drone-2");
    let d2 = fly(
        &net,
        "drone2",
        &routes,
        &m2,
        "drone-2",
        "f2",
        &t.join("d2b.log"),
    );
    let deadline = Instant::now() + Duration::from_secs(60);
    loop {
        if let Some(r) = report(&net, &fleet, &t.join("r3")) {
            if samples(&r, "drone-2", "f2") >= 10 {
                break;
            }
        }
        assert!(
            Instant::now() < deadline,
            "drone-2's renewed certificate does not connect:\n{}",
            std::fs::read_to_string(t.join("d2b.log")).unwrap_or_default()
        );
        std::thread::sleep(Duration::from_millis(300));
    }
    drop(d2);
    drop(d1);
    drop(ground);
    drop(net);
}
