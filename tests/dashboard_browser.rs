//! The operator's dashboard in a real browser: registry, telemetry (dashboard on, with a
//! token) and three simulated drones whose inference follows a model from the registry (the
//! real VGG-16 at 64x36 and a trained FCNN), all real processes on loopback; headless
//! Chromium opens the dashboard over the DevTools protocol and the test reads the live DOM:
//! - a wrong token is refused, a missing one asked for, the right one lets the page in;
//! - every drone is listed with its route, its state and the model from the registry;
//! - positions change between two reads; a camera thumbnail arrives;
//! - killing one drone's inference raises its failsafe alert; once it has landed (the
//!   failsafe outlasted its limit) its flight is listed as finished and replays over the
//!   route;
//! - a sample reaches the page within a second (the page's own figure).
//!
//! It saves a screenshot in the target folder (`dashboard.png`).

mod browser_common;
mod drone_common;
mod fleet_common;
mod follow_common;

use browser_common::Browser;
use drone_common::unique_id;
use fleet_common::Proc;
use follow_common::*;
use skylane_e2e::bin;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

/// The token the test's dashboard requires.
const TOKEN: &str = "dashboard-e2e-token-0123456789";
/// Length of the straight route, metres (seconds of flight at 1 m/s).
const ROUTE_M: f64 = 30.0;

fn free_addr() -> String {
    let l = std::net::TcpListener::bind("127.0.0.1:0").expect("bind");
    l.local_addr().expect("addr").to_string()
}

/// The rows of the drone table: drone, route, state, position, model.
const ROWS: &str = "[...document.querySelectorAll('#drones tbody tr')].map(r => ({drone: r.dataset.drone, route: r.querySelector('.route').textContent, state: r.dataset.state, x: r.dataset.x, y: r.dataset.y, model: r.querySelector('.model').textContent}))";

#[test]
fn the_dashboard_shows_the_live_fleet_in_a_real_browser() {
    let tmp = tempfile::tempdir().expect("tmp");
    let t = tmp.path();
    let home = t.join("home");
    vgg16_store(&home);
    let routes = t.join("routes");
    let route_file = straight_route(&routes, "dash", ROUTE_M);
    collect(&route_file, 2, &t.join("ds.mcap"));
    train(&home, &t.join("ds.mcap"), &t.join("m1"), 1);
    let keys = t.join("keys");
    init_keys(&keys);
    let [reg_ep, tel_ep] = free_endpoints();
    let (http, foxglove) = (free_addr(), free_addr());
    let token_file = t.join("token");
    std::fs::write(&token_file, format!("{TOKEN}\n")).expect("token");
    let store = t.join("store");
    let _reg = Proc::start(registry(&store, &reg_ep), false);
    let mut tel = Command::new(bin("skylane-telemetry"));
    tel.args([
        "serve",
        "--listen",
        &tel_ep,
        "--snapshot-ms",
        "100",
        "--routes-dir",
    ])
    .arg(&routes)
    .arg("--state-dir")
    .arg(t.join("state"))
    .args([
        "--http",
        &http,
        "--foxglove",
        &foxglove,
        "--http-token-file",
    ])
    .arg(&token_file)
    .env("SKYLANE_LOG", "warn");
    let _tel = Proc::start(tel, false);
    let out = publish(&store, &keys, &reg_ep, "dash", &t.join("m1"));
    assert!(out.contains("version 1"), "{out}");

    let ids = [unique_id("d1"), unique_id("d2"), unique_id("d3")];
    // Two whole drones (`skylane drone`, its two processes), on the real-time clock.
    let mut drones: Vec<Proc> = ids[..2]
        .iter()
        .enumerate()
        .map(|(i, id)| {
            let mut c = drone(
                &home,
                id,
                &t.join(format!("{id}.mcap")),
                &t.join(format!("{id}.log")),
            );
            // Straight to the test's registry and telemetry service (the router, TLS and
            // access control are the transport tests' subject: fleet_acl, fleet_netns).
            c.args(["--route", "dash", "--routes-dir"])
                .arg(&routes)
                .arg("--public-key")
                .arg(&keys)
                .arg("--cache")
                .arg(t.join(format!("cache-{id}")))
                .args(["--registry", &reg_ep, "--connect", &tel_ep])
                .env("SKYLANE_FLEET_CONFIG", "/nonexistent/fleet.toml")
                .args(["--clock", "real-time", "--start-seed", &(i + 1).to_string()]);
            Proc::start(c, false)
        })
        .collect();
    // The third as its two processes, so that its inference can be killed while its
    // controller flies on (into the failsafe; it lands once that outlasts its limit).
    let d3 = &ids[2];
    let mut inference = Command::new(bin("skylane-inference"));
    inference
        .args(["--id", d3, "--frame-width"])
        .arg(FRAME.0.to_string())
        .arg("--frame-height")
        .arg(FRAME.1.to_string())
        .args(["--route", "dash", "--public-key"])
        .arg(&keys)
        .arg("--cache")
        .arg(t.join("cache-d3"))
        .args(["--connect", &reg_ep, "--requery-ms", "500"])
        .env("SKYLANE_HOME", &home)
        .env("ORT_DYLIB_PATH", ort_library())
        .stdout(Stdio::null())
        .stderr(std::fs::File::create(t.join("d3-inference.log")).expect("log"));
    let mut inference = Proc::start(inference, false);
    let mut controller = Command::new(bin("skylane-controller"));
    controller
        .args(["--id", d3, "--route", "dash", "--routes-dir"])
        .arg(&routes)
        .arg("--log")
        .arg(t.join("d3.mcap"))
        .args([
            "--width",
            &FRAME.0.to_string(),
            "--height",
            &FRAME.1.to_string(),
        ])
        .args(["--clock", "real-time", "--command-timeout-ms", "500"])
        .args(["--image-every", "0", "--connect", &tel_ep])
        .stdout(Stdio::null())
        .stderr(std::fs::File::create(t.join("d3-controller.log")).expect("log"));
    drones.push(Proc::start(controller, false));

    let base = format!("http://{http}/");
    let mut b = Browser::start(1400, 1100);
    // The token: wrong, missing, right.
    b.goto(&format!("{base}?token=not-the-token-at-all"));
    let body = b.eval("document.body.innerText");
    assert!(
        body.as_str().is_some_and(|s| s.contains("token refused")),
        "{body}"
    );
    b.goto(&base);
    let body = b.eval("document.body.innerText");
    assert!(
        body.as_str().is_some_and(|s| s.contains("token required")),
        "{body}"
    );
    b.goto(&format!("{base}?token={TOKEN}"));
    // Redirected to the page itself, the token now in a cookie (not in the address).
    assert_eq!(b.eval("location.href"), serde_json::json!(base));

    // Every drone, its route and state, and the registry's model.
    let want: Vec<&str> = ids.iter().map(String::as_str).collect();
    let expr = format!(
        "(() => {{ const r = {ROWS}; const want = {want:?}; return want.every(d => r.some(x => x.drone === d && x.route === 'dash' && x.state === 'flying' && x.model.startsWith('v1 '))) ? r : null }})()"
    );
    let first = b.wait_for(
        "every drone flying on its route",
        &expr,
        Duration::from_secs(120),
    );
    std::thread::sleep(Duration::from_millis(1500));
    let second = b.eval(ROWS);
    for id in &ids {
        let pos = |v: &serde_json::Value| {
            v.as_array()
                .and_then(|a| a.iter().find(|r| r["drone"] == id.as_str()))
                .map(|r| (r["x"].clone(), r["y"].clone()))
                .unwrap_or_else(|| panic!("{id} not listed: {v}"))
        };
        assert_ne!(
            pos(&first),
            pos(&second),
            "{id}: the position did not change"
        );
    }
    // The route's map and figures; a thumbnail from a drone's camera.
    assert_eq!(
        b.eval("document.querySelectorAll('#maps canvas').length"),
        1
    );
    b.wait_for(
        "a camera thumbnail",
        "[...document.querySelectorAll('#cameras img')].filter(i => i.complete && i.naturalWidth > 0).length",
        Duration::from_secs(15),
    );

    // The inference of the third drone dies: its failsafe alert appears.
    let killed = Instant::now();
    inference.kill();
    let alert = b.wait_for(
        "the failsafe alert",
        &format!("document.querySelector('#alerts li[data-kind=\"failsafe\"][data-drone=\"{d3}\"][data-active=\"true\"]')?.innerText"),
        Duration::from_secs(10),
    );
    eprintln!(
        "failsafe alert on the page {:.1} s after the kill: {alert}",
        killed.elapsed().as_secs_f64()
    );
    b.screenshot(&std::path::PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("dashboard.png"));

    // It lands once the failsafe outlasts its limit: a finished flight that replays over
    // the route.
    b.wait_for(
        "the landed drone among the finished flights",
        &format!("document.querySelector('#finished button[data-drone=\"{d3}\"]')"),
        Duration::from_secs(40),
    );
    b.eval(&format!(
        "document.querySelector('#finished button[data-drone=\"{d3}\"]').click()"
    ));
    let info = b.wait_for(
        "the replay",
        "document.querySelector('.replay.on .replay-info')?.textContent",
        Duration::from_secs(10),
    );
    assert!(
        info.as_str()
            .is_some_and(|s| s.contains(d3.as_str()) && s.contains("landed")),
        "{info}"
    );
    let row_state = b.eval(&format!(
        "document.querySelector('#drones tr[data-drone=\"{d3}\"]').dataset.state"
    ));
    assert_eq!(row_state, "landed_failsafe");

    // The page's own figure: samples reach it within a second.
    let stats = b.eval("window.skylane.stats()");
    eprintln!("page figures: {stats}");
    let p95 = stats["latency_ms_p95"].as_f64().expect("latency measured");
    assert!(p95 < 1000.0, "sample → page p95 {p95} ms: {stats}");
    assert!(stats["snapshots"].as_u64() >= Some(1));
    drop(drones);
}

/// Not a test of its own: saves a screenshot of a running dashboard, for the README
/// (`SKYLANE_DASHBOARD_URL=http://127.0.0.1:8080/ SKYLANE_SCREENSHOT=docs/img/dashboard.png
/// cargo test -p skylane-e2e --test dashboard_browser -- --ignored`, while `skylane demo
/// --keep-running 600` runs).
#[test]
#[ignore = "needs a running dashboard: SKYLANE_DASHBOARD_URL"]
fn screenshot_of_a_running_dashboard() {
    let url = std::env::var("SKYLANE_DASHBOARD_URL").expect("SKYLANE_DASHBOARD_URL");
    let out = std::env::var("SKYLANE_SCREENSHOT").expect("SKYLANE_SCREENSHOT");
    let mut b = Browser::start(1400, 1000);
    b.goto(&url);
    b.wait_for(
        "the fleet on the page",
        "document.querySelectorAll('#drones tbody tr').length",
        Duration::from_secs(30),
    );
    // Let trails and thumbnails fill in.
    std::thread::sleep(Duration::from_secs(3));
    b.screenshot(std::path::Path::new(&out));
}
