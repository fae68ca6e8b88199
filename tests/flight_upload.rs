//! A drone's flight log uploaded to the ground over Zenoh (`skylane flights upload`), with
//! real processes: the shipped router configuration run by `skylane router` with
//! certificates from `skylane certs init`, the telemetry service keeping the flight
//! history, a stand-in drone-1 flying flight f1 through it, and the uploader:
//! - a chunk corrupted on the way is refused and stays missing (the ground asks for it
//!   again);
//! - an uploader killed mid-upload and run again resumes: it sends only the chunks the
//!   ground does not hold;
//! - the ground keeps the log, verified, beside the flight's row, and `fleet report --json`
//!   shows it;
//! - drone-2 uploading drone-1's flight gets nowhere (the router's access control drops
//!   the query), and under its own id the ground refuses a flight it never flew.

mod fleet_common;
mod secure_common;

use fleet_common::{write_route, Proc};
use secure_common::*;
use skylane_e2e::{bin, skylane};
use skylane_zenoh::upload::{send_chunk, send_offer, UploadOffer};
use std::path::Path;
use std::process::Command;
use std::time::{Duration, Instant};
use zenoh::Wait;

const WAIT: Duration = Duration::from_secs(40);
/// Small chunks, so a small log has many.
const CHUNK: u64 = 16 * 1024;

/// A flight log as the flight loop writes it, of drone-1's flight f1, with `frames` kept
/// frames of noise (JPEG does not shrink noise: the log has many chunks).
fn write_log(path: &Path, route_toml: &str, frames: usize) {
    use skylane_flight::log::{FlightInfo, FlightLogConfig, FlightLogWriter, FLIGHT_LOG_VERSION};
    let info = FlightInfo {
        log_version: FLIGHT_LOG_VERSION,
        drone_id: "drone-1".into(),
        flight_id: "f1".into(),
        route_toml: route_toml.into(),
        clock: "lock-step".into(),
        time_step_s: 0.25,
        start: skylane_core::Pose::new(0.0, 0.0, 5.0, 0.0),
        start_unix_ns: 1_700_000_000_000_000_000,
    };
    let mut log = FlightLogWriter::create(path, &info, FlightLogConfig::default()).expect("log");
    let (w, h) = (128u32, 72u32);
    let mut x: u32 = 12345;
    for i in 0..frames {
        let t = i as f64 * 0.25;
        log.write_pose(t, &skylane_core::Pose::new(0.0, t, 5.0, 0.0))
            .expect("pose");
        let rgb: Vec<u8> = (0..w * h * 3)
            .map(|_| {
                x = x.wrapping_mul(1_103_515_245).wrapping_add(12_345);
                (x >> 16) as u8
            })
            .collect();
        log.write_image(t, w, h, &rgb).expect("image");
    }
    log.finish().expect("finish");
}

fn upload_cmd(log: &Path, router: &str, certs: &Path, identity: &str) -> Command {
    let mut c = skylane();
    c.args(["flights", "upload", "--flight-log"])
        .arg(log)
        .args(["--chunk-bytes", &CHUNK.to_string()])
        .args(zenoh_flags("drone", router, certs, identity))
        .env("SKYLANE_LOG", "info");
    c
}

fn report(fleet: &Path) -> serde_json::Value {
    let deadline = Instant::now() + WAIT;
    loop {
        let o = skylane()
            .args(["fleet", "report", "--json", "--fleet"])
            .arg(fleet)
            .output()
            .expect("report");
        if o.status.success() {
            if let Ok(v) = serde_json::from_slice::<serde_json::Value>(&o.stdout) {
                return v;
            }
        }
        assert!(
            Instant::now() < deadline,
            "no report: {}",
            String::from_utf8_lossy(&o.stderr)
        );
        std::thread::sleep(Duration::from_millis(300));
    }
}

#[test]
fn a_flight_log_uploads_in_verified_chunks_resumes_and_only_under_its_own_id() {
    let tmp = tempfile::tempdir().expect("tmp");
    let t = tmp.path();
    let routes = write_route(t, "r1");
    let route_toml = std::fs::read_to_string(routes.join("r1.toml")).expect("route");
    let router = free_tls_endpoint();
    let certs = t.join("certs");
    let state = t.join("state");
    let fleet = SecureFleet {
        router: &router,
        certs: &certs,
        router_config: &t.join("router-unused.json5"),
        keys: &t.join("keys"),
        store: &t.join("store"),
        state: &state,
        routes: &routes,
        drones: shipped_drones(t, "r1"),
    }
    .write(&t.join("fleet.toml"));
    certs_init(&fleet, &[]);
    // The shipped router configuration is what fleet.toml generates (upload rules included).
    assert_eq!(
        std::fs::read_to_string(t.join("router-unused.json5")).expect("generated"),
        std::fs::read_to_string(shipped_router_config()).expect("shipped")
    );
    let _router = Proc::start(router_command(None, &router, &certs), false);
    let mut tel = Command::new(bin("skylane-telemetry"));
    tel.args([
        "serve",
        "--snapshot-ms",
        "100",
        "--http",
        "off",
        "--foxglove",
        "off",
    ])
    .arg("--routes-dir")
    .arg(&routes)
    .arg("--state-dir")
    .arg(&state)
    .args(zenoh_flags(
        "telemetry",
        &router,
        &certs,
        "skylane-telemetry",
    ))
    .env("SKYLANE_LOG", "warn");
    let _tel = Proc::start(tel, false);

    // drone-1 flies flight f1 (a stand-in drone through the router).
    let mut fly = Command::new(bin("skylane-telemetry"));
    fly.args(["simulate", "--route", "r1", "--routes-dir"])
        .arg(&routes)
        .args([
            "--id",
            "drone-1",
            "--rate-hz",
            "50",
            "--end-seq",
            "40",
            "--finish",
        ])
        .args(["--wait-subscriber-ms", "15000"])
        .args(zenoh_flags("drone", &router, &certs, "drone-1"))
        .env("SKYLANE_LOG", "warn");
    assert!(fly.status().expect("fly").success(), "stand-in drone-1");

    let log = t.join("drone-1-f1.mcap");
    write_log(&log, &route_toml, 24);
    let data = std::fs::read(&log).expect("read log");
    let offer = UploadOffer::of("drone-1", "f1", &data, CHUNK).expect("offer");
    let chunks = offer.chunks();
    assert!(chunks >= 12, "{} bytes in {chunks} chunks", data.len());

    // drone-1's own session: offer until the flight's row is written.
    let cfg = skylane_zenoh::ZenohArgs {
        zenoh_config: Some(role_config("drone")),
        connect: vec![router.clone()],
        certs: Some(certs.clone()),
        identity: Some("drone-1".into()),
        ..Default::default()
    }
    .settings("drone-1")
    .build()
    .expect("zenoh config");
    let session = zenoh::open(cfg).wait().expect("session");
    let deadline = Instant::now() + WAIT;
    let first = loop {
        match send_offer(&session, &offer, Duration::from_secs(2)) {
            Ok(Some(s)) => break s,
            other => {
                assert!(Instant::now() < deadline, "offer never taken: {other:?}");
                std::thread::sleep(Duration::from_millis(300));
            }
        }
    };
    assert_eq!(first.missing, vec![[0, chunks]]);
    assert!(!first.complete);

    // (c) A corrupted chunk: refused, and still missing.
    let (s0, l0) = offer.chunk_span(0).expect("chunk 0");
    let mut bad = data[s0 as usize..(s0 + l0) as usize].to_vec();
    bad[1000] ^= 0x5a;
    let refused = send_chunk(&session, &offer, 0, &bad, Duration::from_secs(3))
        .expect("sent")
        .expect("answered");
    assert!(
        refused
            .refused
            .as_deref()
            .is_some_and(|r| r.contains("sha256")),
        "{refused:?}"
    );
    assert_eq!(refused.missing, vec![[0, chunks]], "asked again");

    // (b) The uploader killed mid-upload (paced at 2 chunks a second), then run again.
    let mut slow = upload_cmd(&log, &router, &certs, "drone-1");
    slow.args(["--rate-bytes-per-s", &(2 * CHUNK).to_string()]);
    let mut slow = Proc::start(slow, true);
    std::thread::sleep(Duration::from_secs(4));
    slow.kill();
    let mid = send_offer(&session, &offer, Duration::from_secs(3))
        .expect("sent")
        .expect("answered");
    let held = chunks - mid.missing_indices(chunks).len() as u64;
    assert!(
        held >= 2 && held < chunks && !mid.complete,
        "held {held} of {chunks} after the cut"
    );
    let o = upload_cmd(&log, &router, &certs, "drone-1")
        .output()
        .expect("upload");
    let out = String::from_utf8_lossy(&o.stdout);
    assert!(
        o.status.success(),
        "upload: {out}{}",
        String::from_utf8_lossy(&o.stderr)
    );
    let sum: serde_json::Value =
        serde_json::from_str(out.lines().last().unwrap_or("{}")).expect("summary json");
    println!("resumed upload: {sum}");
    assert_eq!(sum["chunks"], chunks);
    let before = sum["held_before"].as_u64().expect("held_before");
    assert!(before >= held, "{sum}");
    assert_eq!(
        sum["sent"].as_u64().expect("sent"),
        chunks - before,
        "only the missing chunks: {sum}"
    );
    assert_eq!(sum["sha256"], offer.sha256.as_str());

    // (a) Kept beside the flight's row, and the report shows it.
    let kept = state.join("flight-logs/drone-1/f1.mcap");
    assert_eq!(std::fs::read(&kept).expect("kept log"), data);
    let rep = report(&fleet);
    let flight = rep["flights"]
        .as_array()
        .expect("flights")
        .iter()
        .find(|f| f["drone_id"] == "drone-1" && f["flight_id"] == "f1")
        .cloned()
        .expect("drone-1's flight f1 in the report");
    assert_eq!(flight["log"]["sha256"], offer.sha256.as_str(), "{flight}");
    assert_eq!(flight["log"]["bytes"], data.len() as u64);
    assert_eq!(flight["log"]["file"], "flight-logs/drone-1/f1.mcap");
    // Uploading it again: the ground already holds it, nothing is sent.
    let again = json_of(upload_cmd(&log, &router, &certs, "drone-1"));
    assert_eq!(
        (&again["held_before"], &again["sent"]),
        (&chunks.into(), &0.into()),
        "{again}"
    );

    // (d) drone-2 uploading drone-1's flight: the router drops the query.
    let o = upload_cmd(&log, &router, &certs, "drone-2")
        .args(["--drone", "drone-1", "--give-up-s", "4"])
        .output()
        .expect("drone-2");
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success(), "drone-2 uploaded drone-1's flight");
    assert!(err.contains("no answer from the ground"), "{err}");
    // Under its own id, the ground has no such flight of drone-2's.
    let o = upload_cmd(&log, &router, &certs, "drone-2")
        .args(["--drone", "drone-2", "--give-up-s", "10"])
        .output()
        .expect("drone-2 own id");
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success());
    assert!(err.contains("no ended flight f1 of drone drone-2"), "{err}");
    assert!(!state.join("flight-logs/drone-2").exists());
    let _ = session.close().wait();
}
