//! The airframe path with real processes: `skylane sim vehicle` (the simulator behind
//! MAVLink, ArduCopter's GUIDED rules, its camera as RTP/UDP) flown by
//!
//! - pymavlink, the reference MAVLink implementation (`tests/mavlink/pymavlink_flight.py`):
//!   heartbeat and positions, GUIDED, arming (twice: ACCEPTED), take-off (again while
//!   flying: FAILED), SET_POSITION_TARGET_LOCAL_NED (dropped before GUIDED+armed), LAND;
//! - MAVProxy, a real ground station, non-interactive: its output shows the mode, the
//!   armed state and the position;
//! - `skylane drone --autopilot … --camera <RTP pipeline>`: the demo route flown over
//!   MAVLink with its frames through GStreamer, against the same model on the built-in
//!   platform (both lock-step);
//! - the faults: the vehicle stopped (SIGSTOP) mid-flight and resumed (SIGCONT), a vehicle
//!   that refuses arming, a camera pipeline that ends mid-flight.
//!
//! pymavlink and MAVProxy come from PyPI (deploy/setup.sh puts them in a venv under
//! $SKYLANE_HOME; `$SKYLANE_MAVLINK_PYTHON` names another python).

mod drone_common;
mod fleet_common;
mod follow_common;

use drone_common::unique_id;
use skylane_core::{mctd, mwmd, Route};
use skylane_e2e::{collect_and_train, repo_root, run_ok, skylane};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::{Mutex, MutexGuard, OnceLock};
use std::time::{Duration, Instant};

/// The demo route: the first corner of blocks-1 (20 m north, 12 m east).
const ROUTE: &str = r#"
name = "mavlink-demo"
world = { kind = "blocks", seed = 1 }
waypoints = [[-18.49, -52.72], [-18.49, -32.72], [-6.49, -32.72]]
"#;

/// Camera and backbone input: small, so a step costs milliseconds.
const W: u32 = 64;
const H: u32 = 36;

/// The vehicle's camera rate in these tests, Hz.
const CAMERA_HZ: f64 = 20.0;
/// Lock-step over the live stream: a frame counts once it arrived this long after the step
/// (two frame periods at 20 Hz: rendered after the vehicle stopped).
const SETTLE_MS: u64 = 110;

struct Fixture {
    route: PathBuf,
    model: PathBuf,
}

/// A route and a model trained for it (as `skylane demo` does), shared by the tests.
fn fixture() -> &'static Fixture {
    static F: OnceLock<Fixture> = OnceLock::new();
    F.get_or_init(|| {
        let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR"))
            .join(format!("mavlink-vehicle-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).expect("fixture dir");
        let routes = dir.join("routes");
        std::fs::create_dir_all(&routes).expect("routes dir");
        let route = routes.join("mavlink-demo.toml");
        std::fs::write(&route, ROUTE).expect("route");
        let model = collect_and_train(&dir, &route, W, H);
        Fixture { route, model }
    })
}

/// One flying test at a time: flights on the real-time vehicle share 2 cores.
fn own_the_cores() -> MutexGuard<'static, ()> {
    static CORES: Mutex<()> = Mutex::new(());
    CORES.lock().unwrap_or_else(|p| p.into_inner())
}

fn test_dir(tag: &str) -> PathBuf {
    let d = PathBuf::from(env!("CARGO_TARGET_TMPDIR"))
        .join(format!("mavlink-vehicle-{}", std::process::id()))
        .join(tag);
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).expect("test dir");
    d
}

/// The python with pymavlink and MAVProxy.
fn python() -> PathBuf {
    if let Some(p) = std::env::var_os("SKYLANE_MAVLINK_PYTHON") {
        return PathBuf::from(p);
    }
    let home = std::env::var_os("SKYLANE_HOME")
        .map(PathBuf::from)
        .or_else(|| std::env::var_os("HOME").map(|h| PathBuf::from(h).join(".skylane")))
        .expect("HOME");
    let p = home.join("mavlink-venv/bin/python3");
    assert!(
        p.exists(),
        "{} missing: run deploy/setup.sh (pymavlink and MAVProxy from PyPI)",
        p.display()
    );
    p
}

/// A running `skylane sim vehicle`, its MAVLink port and its stderr file.
struct Vehicle {
    child: Option<Child>,
    port: u16,
    err: PathBuf,
}

impl Vehicle {
    // The child moves into the returned Vehicle, whose Drop kills and waits for it.
    #[allow(clippy::zombie_processes)]
    fn start(dir: &Path, route: &Path, extra: &[&str]) -> Self {
        let err = dir.join("vehicle.err");
        let mut child = skylane()
            .args([
                "sim",
                "vehicle",
                "--mavlink",
                "tcpin:127.0.0.1:0",
                "--route",
            ])
            .arg(route)
            .args(["--width", &W.to_string(), "--height", &H.to_string()])
            .args([
                "--camera-hz",
                &CAMERA_HZ.to_string(),
                "--max-seconds",
                "600",
            ])
            .args(extra)
            .env("SKYLANE_LOG", "info")
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(std::fs::File::create(&err).expect("vehicle stderr"))
            .spawn()
            .expect("skylane sim vehicle");
        let t0 = Instant::now();
        loop {
            let s = std::fs::read_to_string(&err).unwrap_or_default();
            if let Some(port) = s
                .lines()
                .find_map(|l| l.strip_prefix("vehicle: MAVLink on tcp:"))
                .and_then(|a| a.rsplit(':').next())
                .and_then(|p| p.trim().parse().ok())
            {
                return Self {
                    child: Some(child),
                    port,
                    err,
                };
            }
            if t0.elapsed() >= Duration::from_secs(60) {
                let _ = child.kill();
                let _ = child.wait();
                panic!("the vehicle did not listen within 60 s:\n{s}");
            }
            std::thread::sleep(Duration::from_millis(50));
        }
    }

    fn pid(&self) -> nix::unistd::Pid {
        nix::unistd::Pid::from_raw(self.child.as_ref().expect("child").id() as i32)
    }

    fn url(&self) -> String {
        format!("tcp:127.0.0.1:{}", self.port)
    }

    fn log(&self) -> String {
        std::fs::read_to_string(&self.err).unwrap_or_default()
    }
}

impl Drop for Vehicle {
    fn drop(&mut self) {
        if let Some(mut c) = self.child.take() {
            let pid = nix::unistd::Pid::from_raw(c.id() as i32);
            let _ = nix::sys::signal::kill(pid, nix::sys::signal::Signal::SIGCONT);
            let _ = nix::sys::signal::kill(pid, nix::sys::signal::Signal::SIGTERM);
            let t0 = Instant::now();
            while t0.elapsed() < Duration::from_secs(5) {
                if c.try_wait().ok().flatten().is_some() {
                    return;
                }
                std::thread::sleep(Duration::from_millis(50));
            }
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

/// A free UDP port on loopback for an RTP stream.
fn free_udp_port() -> u16 {
    std::net::UdpSocket::bind("127.0.0.1:0")
        .and_then(|s| s.local_addr())
        .map(|a| a.port())
        .expect("free UDP port")
}

/// The receiving GStreamer pipeline of the vehicle's RTP stream on `port`.
fn rtp_pipeline(port: u16) -> String {
    skylane_camera::RtpPublisher::receiver_pipeline(port, W, H)
}

/// Runs a child to its end within `timeout` (killed and panicking after it); its status.
fn wait_child(mut c: Child, timeout: Duration, what: &str, err: &Path) -> std::process::ExitStatus {
    let t0 = Instant::now();
    loop {
        if let Some(st) = c.try_wait().expect("try_wait") {
            return st;
        }
        if t0.elapsed() > timeout {
            let _ = c.kill();
            let _ = c.wait();
            panic!(
                "{what} did not finish within {timeout:?}:\n{}",
                std::fs::read_to_string(err).unwrap_or_default()
            );
        }
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// `skylane drone` with the fixture's model, lock-step, no telemetry, small frames.
fn drone(f: &Fixture, id: &str, log: &Path, extra: &[String]) -> Command {
    drone_to(f, id, log, extra, None)
}

/// `skylane drone` with the fixture's model, lock-step, small frames, telemetry to the
/// telemetry service at `telemetry` (none: no telemetry).
fn drone_to(
    f: &Fixture,
    id: &str,
    log: &Path,
    extra: &[String],
    telemetry: Option<&str>,
) -> Command {
    let mut c = skylane();
    c.arg("drone");
    match telemetry {
        Some(ep) => c.args(["--connect", ep]),
        None => c.arg("--no-telemetry"),
    };
    c.args(["--image-every", "0", "--id", id])
        .args(["--width", &W.to_string(), "--height", &H.to_string()])
        .arg("--route")
        .arg(&f.route)
        .arg("--model")
        .arg(&f.model)
        .arg("--log")
        .arg(log)
        .args(extra)
        .env("SKYLANE_LOG", "info")
        .stdin(Stdio::null());
    c
}

/// Each waypoint's nearest approach in a flight log, metres, with the step index of that
/// approach and the number of poses: where two flights' MWMD part.
fn per_waypoint(route: &Path, log: &Path) -> (Vec<(f64, usize)>, usize) {
    let flight = skylane_flight::read_flight_log(log).expect("flight log");
    let pos = flight.positions();
    let r = Route::load(route).expect("route");
    let near = r
        .waypoints
        .iter()
        .map(|w| {
            pos.iter()
                .enumerate()
                .map(|(i, p)| ((p - w).norm(), i))
                .fold((f64::INFINITY, 0), |a, b| if b.0 < a.0 { b } else { a })
        })
        .collect();
    (near, pos.len())
}

/// MWMD and MCTD of a flight log, against the route.
fn metrics(route: &Path, log: &Path) -> (f64, f64, usize) {
    let flight = skylane_flight::read_flight_log(log).expect("flight log");
    let pos = flight.positions();
    let r = Route::load(route).expect("route");
    (
        mwmd(&r.waypoints, &pos).expect("mwmd"),
        mctd(&r.waypoints, &pos).expect("mctd"),
        pos.len(),
    )
}

/// The controller's JSON summary line, from the drone's stdout.
fn controller_summary(out: &str) -> serde_json::Value {
    drone_common::summary(out)
}

#[test]
fn pymavlink_flies_the_sim_vehicle() {
    let _cores = own_the_cores();
    let d = test_dir("pymavlink");
    let route = repo_root().join("fleet-config/routes/blocks-1.toml");
    let v = Vehicle::start(&d, &route, &[]);
    let script = repo_root().join("tests/mavlink/pymavlink_flight.py");
    let out = Command::new(python())
        .arg(&script)
        .arg(v.url())
        .env("MAVLINK20", "1")
        .output()
        .expect("python3");
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "pymavlink: {text}\n{}\nvehicle:\n{}",
        String::from_utf8_lossy(&out.stderr),
        v.log()
    );
    for want in [
        "ok heartbeat",
        "ok position",
        "ok setpoint before GUIDED+armed dropped",
        "ok mode GUIDED",
        "ok armed",
        "ok arming twice accepted",
        "ok took off",
        "ok take-off while flying FAILED",
        "ok moved",
        "ok landed and disarmed",
    ] {
        assert!(text.contains(want), "{want:?} missing:\n{text}");
    }
}

#[test]
fn mavproxy_shows_mode_armed_state_and_position() {
    let _cores = own_the_cores();
    let d = test_dir("mavproxy");
    let route = repo_root().join("fleet-config/routes/blocks-1.toml");
    let v = Vehicle::start(&d, &route, &[]);
    // MAVProxy as a ground station watching the vehicle (non-interactive, bounded), while
    // pymavlink, a second client, flies it: MAVProxy must show the mode changes, the armed
    // state and the positions, decoded from the vehicle's own messages.
    let log = d.join("mavproxy.out");
    let mut child = Command::new(python())
        .args(["-m", "MAVProxy.mavproxy", "--master"])
        .arg(v.url())
        .args(["--daemon", "--non-interactive", "--streamrate=-1"])
        .arg(format!("--state-basedir={}", d.display()))
        .arg("--cmd=watch LOCAL_POSITION_NED")
        .current_dir(&d)
        .stdin(Stdio::null())
        .stdout(std::fs::File::create(&log).expect("log"))
        .stderr(Stdio::null())
        .spawn()
        .expect("mavproxy");
    assert!(
        wait_for_text(&log, "Mode STABILIZE", Duration::from_secs(30)),
        "MAVProxy did not see the vehicle:\n{}",
        std::fs::read_to_string(&log).unwrap_or_default()
    );
    let out = Command::new(python())
        .arg(repo_root().join("tests/mavlink/pymavlink_flight.py"))
        .arg(v.url())
        .env("MAVLINK20", "1")
        .output()
        .expect("python3");
    std::thread::sleep(Duration::from_secs(1));
    let _ = child.kill();
    let _ = child.wait();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stdout)
    );
    let text = std::fs::read_to_string(&log).unwrap_or_default();
    for f in ["Mode GUIDED", "ARMED", "DISARMED", "Mode LAND"] {
        assert!(text.contains(f), "MAVProxy did not show {f:?}:\n{text}");
    }
    // Its position lines: LOCAL_POSITION_NED {… z : …}; one of them in the air.
    let up = text
        .lines()
        .filter(|l| l.contains("LOCAL_POSITION_NED {"))
        .filter_map(|l| l.split("z : ").nth(1))
        .filter_map(|z| z.split(',').next()?.trim().parse::<f64>().ok())
        .any(|z| z < -5.0);
    assert!(up, "no airborne position in MAVProxy's output:\n{text}");
}

#[test]
fn skylane_drone_flies_the_demo_route_over_mavlink_and_gstreamer() {
    let _cores = own_the_cores();
    let f = fixture();
    let d = test_dir("e2e");
    let routes = f.route.parent().expect("routes dir").to_path_buf();
    // The ground's telemetry service: the fleet report comes from it.
    let [ep] = follow_common::free_endpoints::<1>();
    let mut tel = fleet_common::Proc::start(
        follow_common::telemetry(&routes, &d.join("state"), &ep),
        false,
    );
    // The same model on the built-in platform, lock-step.
    let base_id = unique_id("builtin");
    let base_log = d.join("builtin.mcap");
    let base_err = d.join("builtin.err");
    let c = drone_to(f, &base_id, &base_log, &[], Some(&ep))
        .stdout(Stdio::null())
        .stderr(std::fs::File::create(&base_err).expect("err"))
        .spawn()
        .expect("drone");
    assert!(wait_child(c, Duration::from_secs(300), "built-in drone", &base_err).success());

    let rtp = free_udp_port();
    let v = Vehicle::start(&d, &f.route, &["--rtp", &format!("127.0.0.1:{rtp}")]);
    let mav_id = unique_id("mavlink");
    let log = d.join("mavlink.mcap");
    let err = d.join("mavlink.err");
    let out = d.join("mavlink.out");
    let c = drone_to(
        f,
        &mav_id,
        &log,
        &[
            "--autopilot".into(),
            format!("mavlink:{}", v.url()),
            "--camera".into(),
            rtp_pipeline(rtp),
            "--camera-settle-ms".into(),
            SETTLE_MS.to_string(),
        ],
        Some(&ep),
    )
    .stdout(std::fs::File::create(&out).expect("out"))
    .stderr(std::fs::File::create(&err).expect("err"))
    .spawn()
    .expect("drone");
    let st = wait_child(c, Duration::from_secs(420), "MAVLink drone", &err);
    let stderr = std::fs::read_to_string(&err).unwrap_or_default();
    assert!(
        st.success(),
        "MAVLink drone failed:\n{stderr}\nvehicle:\n{}",
        v.log()
    );
    let s = controller_summary(&std::fs::read_to_string(&out).unwrap_or_default());
    assert_eq!(s["outcome"]["status"], "completed", "{s}\n{stderr}");
    assert_eq!(s["landed"], true, "landed at the route's end: {s}");
    assert_eq!(s["failsafe_steps"], 0, "{s}");
    assert!(s["setpoints"].as_u64().unwrap_or(0) > 40, "{s}");
    assert!(v.log().contains("COMMAND_ACK"), "{}", v.log());

    // The fleet report shows both flights; the MAVLink one within 20 % of the built-in one.
    std::thread::sleep(Duration::from_millis(500));
    let rep = follow_common::report(&ep, &routes, &d.join("report"));
    tel.terminate();
    let flights = rep["flights"].as_array().expect("flights");
    let flight = |id: &str| {
        flights
            .iter()
            .find(|x| x["drone_id"] == id)
            .unwrap_or_else(|| panic!("no flight of {id} in the report: {rep}"))
            .clone()
    };
    let (b, m) = (flight(&base_id), flight(&mav_id));
    for x in [&b, &m] {
        assert_eq!(x["completion"]["status"], "completed", "{x}");
    }
    let num = |x: &serde_json::Value, k: &str| x[k].as_f64().unwrap_or(f64::NAN);
    let (bm, bc, mm, mc) = (
        num(&b, "mwmd_m"),
        num(&b, "mctd_m"),
        num(&m, "mwmd_m"),
        num(&m, "mctd_m"),
    );
    // The report agrees with the drone's own log.
    let (lm, lc, n) = metrics(&f.route, &log);
    eprintln!(
        "fleet report: built-in MWMD {bm:.3} m MCTD {bc:.3} m; MAVLink + GStreamer MWMD {mm:.3} m MCTD {mc:.3} m ({n} poses; its log: {lm:.3} / {lc:.3})"
    );
    let fmt = |(v, n): (Vec<(f64, usize)>, usize)| {
        let parts: Vec<String> = v
            .iter()
            .map(|(d, i)| format!("{d:.3} m at pose {i}"))
            .collect();
        format!("[{}] of {n} poses", parts.join(", "))
    };
    eprintln!(
        "nearest approach per waypoint: built-in {}; MAVLink {}",
        fmt(per_waypoint(&f.route, &base_log)),
        fmt(per_waypoint(&f.route, &log))
    );
    // MWMD and MCTD within 20 % of the built-in flight's. With stop-and-go steps as
    // position targets the two flights came out the same flight (2026-12-22, three runs:
    // MWMD 0.379 m and MCTD 0.902 m in the report for both); with timed velocity steps
    // they parted at the corners (MWMD 0.473 m against 0.379 m).
    let within = |a: f64, b: f64| (a - b).abs() <= 0.2 * b;
    assert!(within(mc, bc), "MCTD {mc} vs built-in {bc}");
    assert!(within(mm, bm), "MWMD {mm} vs built-in {bm}");
}

#[test]
fn a_vehicle_that_refuses_arming_is_a_clear_error() {
    let _cores = own_the_cores();
    let f = fixture();
    let d = test_dir("refuse");
    let v = Vehicle::start(&d, &f.route, &["--refuse-arming", "Compass not calibrated"]);
    let err = d.join("drone.err");
    let c = drone(
        f,
        &unique_id("mvr"),
        &d.join("x.mcap"),
        &["--autopilot".into(), v.url()],
    )
    .stdout(Stdio::null())
    .stderr(std::fs::File::create(&err).expect("err"))
    .spawn()
    .expect("drone");
    let st = wait_child(c, Duration::from_secs(120), "refused drone", &err);
    let text = std::fs::read_to_string(&err).unwrap_or_default();
    assert!(!st.success(), "{text}");
    assert!(
        text.contains("refused arming")
            && text.contains("MAV_RESULT_FAILED")
            && text.contains("PreArm: Compass not calibrated"),
        "not a clear error:\n{text}"
    );
}

/// Flies with the fixture's model over MAVLink and the RTP camera; returns the drone's
/// child, its stderr and stdout files, and the vehicle.
fn fly_over_mavlink(f: &Fixture, d: &Path, extra: &[String]) -> (Child, PathBuf, PathBuf, Vehicle) {
    let rtp = free_udp_port();
    let v = Vehicle::start(d, &f.route, &["--rtp", &format!("127.0.0.1:{rtp}")]);
    let err = d.join("drone.err");
    let out = d.join("drone.out");
    let mut args = vec![
        "--autopilot".to_string(),
        v.url(),
        "--camera".into(),
        rtp_pipeline(rtp),
        "--camera-settle-ms".into(),
        SETTLE_MS.to_string(),
    ];
    args.extend_from_slice(extra);
    let c = drone(f, &unique_id("mvf"), &d.join("drone.mcap"), &args)
        .stdout(std::fs::File::create(&out).expect("out"))
        .stderr(std::fs::File::create(&err).expect("err"))
        .spawn()
        .expect("drone");
    (c, err, out, v)
}

fn wait_for_text(path: &Path, what: &str, timeout: Duration) -> bool {
    let t0 = Instant::now();
    while t0.elapsed() < timeout {
        if std::fs::read_to_string(path).is_ok_and(|s| s.contains(what)) {
            return true;
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    false
}

#[test]
fn the_link_cut_mid_flight_is_a_failsafe_that_resumes_when_the_link_returns() {
    let _cores = own_the_cores();
    let f = fixture();
    let d = test_dir("cut-resume");
    // A long limit: the link comes back before it.
    let (c, err, out, v) = fly_over_mavlink(f, &d, &["--land-after-s".into(), "60".into()]);
    assert!(
        wait_for_text(&err, "airborne in GUIDED", Duration::from_secs(120)),
        "{}",
        std::fs::read_to_string(&err).unwrap_or_default()
    );
    std::thread::sleep(Duration::from_secs(4));
    nix::sys::signal::kill(v.pid(), nix::sys::signal::Signal::SIGSTOP).expect("SIGSTOP");
    let alerted = wait_for_text(&err, "ALERT: autopilot link lost", Duration::from_secs(15));
    nix::sys::signal::kill(v.pid(), nix::sys::signal::Signal::SIGCONT).expect("SIGCONT");
    assert!(
        alerted,
        "no alert:\n{}",
        std::fs::read_to_string(&err).unwrap_or_default()
    );
    assert!(wait_for_text(
        &err,
        "autopilot link back",
        Duration::from_secs(15)
    ));
    let st = wait_child(c, Duration::from_secs(420), "drone", &err);
    let text = std::fs::read_to_string(&err).unwrap_or_default();
    assert!(st.success(), "{text}");
    let s = controller_summary(&std::fs::read_to_string(&out).unwrap_or_default());
    assert!(s["link_lost_steps"].as_u64().unwrap_or(0) > 0, "{s}");
    assert!(s["failsafe_entries"].as_u64().unwrap_or(0) >= 1, "{s}");
    assert_eq!(
        s["outcome"]["status"], "completed",
        "resumed and completed: {s}\n{text}"
    );
    assert_eq!(s["landed"], true, "{s}");
}

#[test]
fn the_link_cut_past_the_limit_lands_the_drone() {
    let _cores = own_the_cores();
    let f = fixture();
    let d = test_dir("cut-land");
    let (c, err, out, v) = fly_over_mavlink(f, &d, &["--land-after-s".into(), "2".into()]);
    assert!(wait_for_text(
        &err,
        "airborne in GUIDED",
        Duration::from_secs(120)
    ));
    std::thread::sleep(Duration::from_secs(3));
    nix::sys::signal::kill(v.pid(), nix::sys::signal::Signal::SIGSTOP).expect("SIGSTOP");
    let alerted = wait_for_text(&err, "ALERT: autopilot link lost", Duration::from_secs(15));
    // Past the limit: the controller commands LAND, which the vehicle gets on return.
    let landing = wait_for_text(&err, "MAV_CMD_NAV_LAND sent", Duration::from_secs(15));
    nix::sys::signal::kill(v.pid(), nix::sys::signal::Signal::SIGCONT).expect("SIGCONT");
    let text = std::fs::read_to_string(&err).unwrap_or_default();
    assert!(alerted && landing, "{text}");
    let st = wait_child(c, Duration::from_secs(180), "drone", &err);
    let text = std::fs::read_to_string(&err).unwrap_or_default();
    assert!(st.success(), "{text}");
    let s = controller_summary(&std::fs::read_to_string(&out).unwrap_or_default());
    assert_eq!(s["outcome"]["status"], "landed_failsafe", "{s}\n{text}");
    assert!(v.log().contains("MAV_CMD_NAV_LAND"), "{}", v.log());
}

#[test]
fn a_camera_that_ends_mid_flight_is_a_failsafe_never_a_stale_frame() {
    let _cores = own_the_cores();
    let f = fixture();
    let d = test_dir("camera-ends");
    let v = Vehicle::start(&d, &f.route, &[]);
    let err = d.join("drone.err");
    let out = d.join("drone.out");
    // A live test source that ends after 100 frames (5 s from the camera's start, take-off
    // included: the stop-and-go flight of this garbage-seeing model drifts off the route
    // about 7 s after take-off, so the camera must end well before that; ending before
    // take-off is a camera fault on the first step, the same failsafe): the camera fails,
    // the drone holds, then lands after the limit.
    let pipeline = format!(
        "videotestsrc is-live=true num-buffers=100 ! video/x-raw,width={W},height={H},framerate=20/1 ! videoconvert ! video/x-raw,format=RGB ! appsink"
    );
    let c = drone(
        f,
        &unique_id("mvc"),
        &d.join("drone.mcap"),
        &[
            "--autopilot".into(),
            v.url(),
            "--camera".into(),
            pipeline,
            "--land-after-s".into(),
            "2".into(),
        ],
    )
    .stdout(std::fs::File::create(&out).expect("out"))
    .stderr(std::fs::File::create(&err).expect("err"))
    .spawn()
    .expect("drone");
    let st = wait_child(c, Duration::from_secs(240), "drone", &err);
    let text = std::fs::read_to_string(&err).unwrap_or_default();
    assert!(st.success(), "{text}");
    let s = controller_summary(&std::fs::read_to_string(&out).unwrap_or_default());
    assert!(
        s["camera_fault_steps"].as_u64().unwrap_or(0) > 0,
        "{s}\n{text}"
    );
    assert_eq!(s["outcome"]["status"], "landed_failsafe", "{s}\n{text}");
    assert!(text.contains("camera:"), "{text}");
}

/// `skylane bench drone --autopilot mavlink:sim`: the bench starts its own `skylane sim
/// vehicle` on loopback, times frame → setpoint on the wire and setpoint → applied over
/// MAVLink (p50 ≤ p99 ≤ max), lands, and stops the vehicle (its port refuses afterwards).
#[test]
fn bench_drone_times_commands_over_mavlink_against_its_own_vehicle() {
    let _cores = own_the_cores();
    let dir = test_dir("bench");
    let route = dir.join("mavlink-demo.toml");
    std::fs::write(&route, ROUTE).expect("route");
    let out = run_ok(
        skylane()
            .args(["bench", "drone", "--autopilot", "mavlink:sim"])
            .args(["--autopilot-iterations", "20", "--json", "--width"])
            .arg(W.to_string())
            .arg("--height")
            .arg(H.to_string())
            .arg("--route")
            .arg(&route),
    );
    let j: serde_json::Value = serde_json::from_str(out.lines().last().unwrap_or_default())
        .unwrap_or_else(|e| panic!("bench JSON: {e}: {out}"));
    assert_eq!(j["commands"], 20, "{j}");
    assert_eq!(
        j["vehicle"], "skylane sim vehicle, started by the bench",
        "{j}"
    );
    let f = |k: &str| j[k].as_f64().unwrap_or_else(|| panic!("{k} missing: {j}"));
    for what in ["frame_to_setpoint", "setpoint_to_applied"] {
        let (p50, p99, max) = (
            f(&format!("{what}_p50_us")),
            f(&format!("{what}_p99_us")),
            f(&format!("{what}_max_us")),
        );
        assert!(
            p50 > 0.0 && p50 <= p99 && p99 <= max && max.is_finite(),
            "{what}: {j}"
        );
    }
    assert_eq!(j["frame_to_setpoint_samples"], 20, "{j}");
    let applied = j["setpoint_to_applied_samples"].as_u64().expect("samples");
    assert_eq!(
        applied + j["unconfirmed"].as_u64().expect("unconfirmed"),
        20,
        "{j}"
    );
    // Shown applied within the bench's 1 s wait, so under a second.
    assert!(f("setpoint_to_applied_max_us") < 1e6, "{j}");
    let port: u16 = j["autopilot"]
        .as_str()
        .and_then(|a| a.rsplit(':').next())
        .and_then(|p| p.parse().ok())
        .unwrap_or_else(|| panic!("autopilot endpoint: {j}"));
    assert!(
        std::net::TcpStream::connect(("127.0.0.1", port)).is_err(),
        "the bench's vehicle still listens on {port}"
    );
}

/// The bench's own vehicle that cannot start (no such route): a clear error with its log,
/// not a wait.
#[test]
fn bench_drone_says_why_its_own_vehicle_did_not_start() {
    let dir = test_dir("bench-no-route");
    let missing = dir.join("no-such-route.toml");
    let t0 = Instant::now();
    let out = skylane()
        .args(["bench", "drone", "--autopilot", "mavlink:sim", "--route"])
        .arg(&missing)
        .output()
        .expect("skylane bench drone");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{err}");
    assert!(
        err.contains("the bench's own vehicle")
            && err.contains("exited")
            && err.contains("no-such-route"),
        "{err}"
    );
    assert!(t0.elapsed() < Duration::from_secs(60), "{err}");
}
