//! The drone's two processes with a trained model (the real VGG-16 at 64x36, an FCNN head
//! trained by `skylane train` on a `skylane collect` dataset):
//!
//! - a lock-step flight through `skylane drone` (controller and inference over iceoryx2)
//!   flies exactly the flight of `skylane eval` with the same model, route and random start:
//!   every logged position within 1e-6, and MWMD/MCTD recomputed from the drone's MCAP log
//!   equal to eval's report within 1e-6;
//! - the faults with real processes: the inference killed mid-flight (the controller hovers
//!   in failsafe within its timeout and flies on when a new inference process starts; under
//!   `skylane drone` its supervisor starts that new process, and the flight completes), the
//!   controller killed (the inference waits without spinning a core and serves the next
//!   controller), `skylane drone` itself killed with SIGKILL (its inference and controller
//!   end too, not left running orphaned), frames of the wrong size or pixel format (refused,
//!   the service goes on), a model that fails to load (a clear error naming the file).

mod drone_common;

use drone_common::*;
use skylane_core::wire::FlightState;
use skylane_core::{mctd, mwmd, Route};
use skylane_e2e::{bin, collect_and_train, lines_with, run_ok, skylane};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::{Mutex, MutexGuard, OnceLock};
use std::time::{Duration, Instant};

/// Two legs (20 m north, 12 m east) in the Blocks world of blocks-1.
const ROUTE: &str = r#"
name = "drone-e2e"
world = { kind = "blocks", seed = 1 }
waypoints = [[-18.49, -52.72], [-18.49, -32.72], [-6.49, -32.72]]
"#;

/// Camera and backbone input: small, so a step costs milliseconds.
const W: u32 = 64;
const H: u32 = 36;

/// A route file and a model trained for it, shared by the tests of this file.
struct Fixture {
    dir: PathBuf,
    route: PathBuf,
    model: PathBuf,
}

fn fixture() -> &'static Fixture {
    static F: OnceLock<Fixture> = OnceLock::new();
    F.get_or_init(|| {
        let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR"))
            .join(format!("drone-inference-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).expect("fixture dir");
        let route = dir.join("drone-e2e.toml");
        std::fs::write(&route, ROUTE).expect("route");
        let model = collect_and_train(&dir, &route, W, H);
        Fixture { dir, route, model }
    })
}

/// The machine's cores for one test at a time. The tests of this file run a drone's two
/// processes each, three of them on the real-time clock, whose flights slip (and, late on
/// a turn, drift off the route) when other tests' flights share 2 cores with them: every
/// test that flies holds this for its whole length.
fn own_the_cores() -> MutexGuard<'static, ()> {
    static CORES: Mutex<()> = Mutex::new(());
    CORES
        .lock()
        .unwrap_or_else(|poisoned| poisoned.into_inner())
}

/// A fresh folder for one test's files.
fn test_dir(tag: &str) -> PathBuf {
    let d = fixture().dir.join(tag);
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).expect("test dir");
    d
}

/// `skylane-inference` for drone `id` with the fixture's model; stderr to `log`.
fn inference(id: &str, model: &Path, log: &Path) -> Child {
    Command::new(bin("skylane-inference"))
        .args(["--id", id, "--frame-width"])
        .arg(W.to_string())
        .arg("--frame-height")
        .arg(H.to_string())
        .arg("--model")
        .arg(model)
        .env("SKYLANE_LOG", "info")
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(std::fs::File::create(log).expect("stderr file"))
        .spawn()
        .expect("inference")
}

/// Waits until `path` contains `what`; panics with the file after `timeout`.
fn wait_for_line(path: &Path, what: &str, timeout: Duration) {
    let t0 = Instant::now();
    while t0.elapsed() < timeout {
        if std::fs::read_to_string(path).is_ok_and(|s| s.contains(what)) {
            return;
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    panic!(
        "{what:?} not in {} within {timeout:?}:\n{}",
        path.display(),
        std::fs::read_to_string(path).unwrap_or_default()
    );
}

/// Sends SIGTERM to a child and waits for it; returns whether it exited successfully.
fn terminate(mut child: Child, timeout: Duration) -> bool {
    let pid = nix::unistd::Pid::from_raw(child.id() as i32);
    let _ = nix::sys::signal::kill(pid, nix::sys::signal::Signal::SIGTERM);
    let t0 = Instant::now();
    while t0.elapsed() < timeout {
        if let Some(st) = child.try_wait().expect("try_wait") {
            return st.success();
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    let _ = child.kill();
    panic!("process did not stop within {timeout:?} of SIGTERM");
}

#[test]
fn lock_step_drone_flies_exactly_the_eval_flight() {
    let _cores = own_the_cores();
    let f = fixture();
    let d = test_dir("equal");
    let eval_out = d.join("eval");
    run_ok(
        skylane()
            .args(["eval", "--random-start", "--seed", "7", "--route"])
            .arg(&f.route)
            .arg("--model")
            .arg(&f.model)
            .arg("--out")
            .arg(&eval_out),
    );
    let report: serde_json::Value =
        serde_json::from_slice(&std::fs::read(eval_out.join("report.json")).expect("report"))
            .expect("report JSON");
    let run = &report["per_run"][0];
    let eval_pos = skylane_eval::run::read_log_positions(Path::new(
        run["log"].as_str().expect("eval log path"),
    ))
    .expect("eval flight log");

    let log = d.join("drone.mcap");
    let out = run_ok(
        skylane()
            .args([
                "drone",
                "--no-telemetry",
                "--start-seed",
                "7",
                "--image-every",
                "0",
            ])
            .args(["--id", &unique_id("eq"), "--width"])
            .arg(W.to_string())
            .arg("--height")
            .arg(H.to_string())
            .arg("--route")
            .arg(&f.route)
            .arg("--model")
            .arg(&f.model)
            .arg("--log")
            .arg(&log)
            .env("SKYLANE_LOG", "warn"),
    );
    let flight = skylane_flight::read_flight_log(&log).expect("drone flight log");
    assert!(!flight.truncated);
    let drone_pos = flight.positions();
    assert!(drone_pos.len() > 40, "{} poses: {out}", drone_pos.len());
    assert_eq!(
        drone_pos.len(),
        eval_pos.len(),
        "same number of steps (drone {out})"
    );
    for (i, (a, b)) in drone_pos.iter().zip(&eval_pos).enumerate() {
        assert!(
            (a - b).norm() < 1e-6,
            "step {i}: drone at {a:?}, eval at {b:?}"
        );
    }
    let route = Route::load(&f.route).expect("route");
    let (m, c) = (
        mwmd(&route.waypoints, &drone_pos).expect("mwmd"),
        mctd(&route.waypoints, &drone_pos).expect("mctd"),
    );
    let (rm, rc) = (
        run["mwmd_m"].as_f64().expect("mwmd_m"),
        run["mctd_m"].as_f64().expect("mctd_m"),
    );
    assert!((m - rm).abs() < 1e-6, "MWMD drone {m} vs eval {rm}");
    assert!((c - rc).abs() < 1e-6, "MCTD drone {c} vs eval {rc}");
}

#[test]
fn inference_killed_mid_flight_failsafe_then_flies_on_with_a_new_one() {
    let _cores = own_the_cores();
    let f = fixture();
    let d = test_dir("kill-inference");
    let id = unique_id("killinf");
    let log = d.join("flight.mcap");
    let timeout_ms = 500u64;
    // The inference first, so that the flight's steps are not spent waiting for its start-up.
    let inf_log = d.join("inference-1.log");
    let mut first = inference(&id, &f.model, &inf_log);
    wait_for_line(&inf_log, "inference serving", Duration::from_secs(120));
    let ctl = controller(&id, &f.route, &log)
        .args([
            "--no-telemetry",
            "--clock",
            "real-time",
            "--max-steps",
            "64",
        ])
        .args(["--command-timeout-ms", &timeout_ms.to_string()])
        .args(["--startup-timeout-s", "120"])
        .spawn()
        .expect("controller");
    std::thread::sleep(Duration::from_secs(3));
    first.kill().expect("SIGKILL the inference");
    let _ = first.wait();
    std::thread::sleep(Duration::from_secs(2));
    let second_log = d.join("inference-2.log");
    let second = inference(&id, &f.model, &second_log);
    let (st, out, err) = wait_output(ctl, Duration::from_secs(120));
    assert!(st.success(), "controller failed: {err}");
    assert!(
        terminate(second, Duration::from_secs(10)),
        "second inference stops cleanly"
    );

    let s = summary(&out);
    assert_eq!(s["steps"], 64, "{s}");
    assert!(s["failsafe_entries"].as_u64() >= Some(1), "{s}");
    assert!(err.contains("failsafe"), "failsafe reported: {err}");
    let flight = skylane_flight::read_flight_log(&log).expect("flight log");
    let states: Vec<FlightState> = flight.telemetry.iter().map(|t| t.state).collect();
    // The episode after the kill is the longest run of failsafe steps (a loaded machine may
    // add a one-step hover when a fresh process answers its first frame slowly).
    let mut episodes: Vec<(usize, usize)> = Vec::new();
    for (i, s) in states.iter().enumerate() {
        if *s == FlightState::Failsafe {
            match episodes.last_mut() {
                Some((_, end)) if *end == i => *end = i + 1,
                _ => episodes.push((i, i + 1)),
            }
        }
    }
    let (first_fs, back) = episodes
        .iter()
        .copied()
        .max_by_key(|(a, b)| b - a)
        .expect("a failsafe episode after the kill");
    assert!(first_fs > 0, "flying before the kill: {states:?}");
    // About 2 s without inference at 0.25 s a step, less the timeout.
    assert!(back - first_fs >= 4, "failsafe steps {first_fs}..{back}");
    let flying_after = states[back..]
        .iter()
        .filter(|s| **s == FlightState::Flying)
        .count();
    assert!(
        flying_after >= 8 && states.last() == Some(&FlightState::Flying),
        "flies on after the new inference: {states:?}"
    );
    // Hover: position held during the failsafe.
    let tel = &flight.telemetry;
    assert_eq!(tel[first_fs].pose, tel[back - 1].pose, "hovering");
    // Entered within the timeout: the last command before it is recent. Logged times are
    // step times (0.25 s apart), the timeout is checked at step boundaries, and a loaded
    // machine can make the real-time loop slip a step: allow three steps beyond it.
    let last_cmd_t = flight
        .commands
        .iter()
        .map(|(t, _)| *t)
        .filter(|t| *t <= tel[first_fs].time_s)
        .fold(f64::NAN, f64::max);
    let late = tel[first_fs].time_s - last_cmd_t;
    assert!(
        late <= timeout_ms as f64 / 1000.0 + 3.0 * 0.25 + 1e-9,
        "failsafe {late} s after the last command"
    );
    // The new inference answered the rest of the flight with the same model.
    let model_sha = flight
        .commands
        .last()
        .expect("commands")
        .1
        .model_sha256
        .clone();
    assert_eq!(tel.last().expect("telemetry").model_sha256, Some(model_sha));
}

#[test]
fn skylane_drone_restarts_a_killed_inference_and_the_flight_completes() {
    let _cores = own_the_cores();
    let f = fixture();
    let d = test_dir("drone-restart");
    let id = unique_id("restart");
    let log = d.join("flight.mcap");
    let err = d.join("drone.log");
    // Lock-step: whether the flight completes must not depend on the machine's load (on the
    // real-time clock a busy CPU answers late, and the fixture's small model then drifts:
    // once in ten rounds beside `stress-ng --cpu 2`). The kill, the failsafe and the restart
    // are the same on either clock.
    let drone = skylane_drone(f, &id, &log, &err, "lock-step");
    // Once it flies on its model: SIGKILL the inference (its pid from the drone's line).
    wait_for_line(&err, "inference serving", Duration::from_secs(120));
    std::thread::sleep(Duration::from_secs(2));
    let pid = named_pid(&err, "inference pid ");
    nix::sys::signal::kill(
        nix::unistd::Pid::from_raw(pid),
        nix::sys::signal::Signal::SIGKILL,
    )
    .expect("SIGKILL the inference");
    let (st, out, _) = wait_output(drone, Duration::from_secs(240));
    let text = std::fs::read_to_string(&err).unwrap_or_default();
    assert!(st.success(), "skylane drone failed:\n{text}");
    let s = summary(&out);
    assert_eq!(s["outcome"]["status"], "completed", "{s}\n{text}");
    assert!(s["failsafe_entries"].as_u64() >= Some(1), "{s}");
    assert!(text.contains("inference restarted"), "{text}");
    assert!(text.contains("inference restarted 1 time"), "{text}");
    // Flying, failsafe while the new process loads, flying again to the end.
    let flight = skylane_flight::read_flight_log(&log).expect("flight log");
    let states: Vec<FlightState> = flight.telemetry.iter().map(|t| t.state).collect();
    // (The first frames may go unanswered while the model loads.)
    let flying = states
        .iter()
        .position(|s| *s == FlightState::Flying)
        .expect("flies");
    let fs = flying
        + states[flying..]
            .iter()
            .position(|s| *s == FlightState::Failsafe)
            .expect("a failsafe after the kill");
    assert!(
        states[fs..].contains(&FlightState::Flying),
        "flies again after the restart: {states:?}"
    );
    assert!(
        !states.contains(&FlightState::Landing),
        "back before the failsafe landing: {states:?}"
    );
}

/// `skylane drone` on the fixture's route and model on `clock` (`real-time` or
/// `lock-step`), no telemetry, its stderr in `err` (at info, so it names its processes'
/// pids).
fn skylane_drone(f: &Fixture, id: &str, log: &Path, err: &Path, clock: &str) -> Child {
    skylane()
        .args(["drone", "--id", id, "--route"])
        .arg(&f.route)
        .arg("--model")
        .arg(&f.model)
        .args([
            "--clock",
            clock,
            "--no-telemetry",
            "--command-timeout-ms",
            "500",
        ])
        .args([
            "--width",
            &W.to_string(),
            "--height",
            &H.to_string(),
            "--image-every",
            "0",
        ])
        .arg("--log")
        .arg(log)
        .env("SKYLANE_FLEET_CONFIG", "/nonexistent/fleet.toml")
        .env("SKYLANE_LOG", "info")
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(std::fs::File::create(err).expect("stderr file"))
        .spawn()
        .expect("skylane drone")
}

/// The pid the drone's line `drone: inference pid I, controller pid C, ...` gives after
/// `what` (`"inference pid "` or `"controller pid "`).
fn named_pid(err: &Path, what: &str) -> i32 {
    std::fs::read_to_string(err)
        .unwrap_or_default()
        .lines()
        .find_map(|l| {
            l.split(what)
                .nth(1)
                .and_then(|r| r.split(',').next())
                .and_then(|p| p.trim().parse::<i32>().ok())
        })
        .unwrap_or_else(|| panic!("the drone names its {what}"))
}

/// Whether `pid` still runs (a zombie waiting for its reaper has ended).
fn running(pid: i32) -> bool {
    std::fs::read_to_string(format!("/proc/{pid}/stat"))
        .ok()
        .and_then(|s| {
            // `pid (comm) state ...`: the state follows the last ')'.
            s.rsplit_once(')')
                .and_then(|(_, rest)| rest.split_whitespace().next().map(str::to_string))
        })
        .is_some_and(|state| state != "Z" && state != "X")
}

#[test]
fn a_drone_killed_with_sigkill_takes_its_inference_and_controller_with_it() {
    let _cores = own_the_cores();
    let f = fixture();
    let d = test_dir("drone-sigkill");
    let id = unique_id("sigkill");
    let err = d.join("drone.log");
    let mut drone = skylane_drone(f, &id, &d.join("flight.mcap"), &err, "real-time");
    wait_for_line(&err, "inference serving", Duration::from_secs(120));
    let inf = named_pid(&err, "inference pid ");
    let ctl = named_pid(&err, "controller pid ");
    assert!(running(inf) && running(ctl), "both run before the kill");
    // SIGKILL: the drone cannot stop them itself.
    drone.kill().expect("SIGKILL the drone");
    let _ = drone.wait();
    let t0 = Instant::now();
    while (running(inf) || running(ctl)) && t0.elapsed() < Duration::from_secs(20) {
        std::thread::sleep(Duration::from_millis(100));
    }
    let left: Vec<i32> = [inf, ctl].into_iter().filter(|p| running(*p)).collect();
    for p in &left {
        let _ = nix::sys::signal::kill(
            nix::unistd::Pid::from_raw(*p),
            nix::sys::signal::Signal::SIGKILL,
        );
    }
    assert!(
        left.is_empty(),
        "still running 20 s after their drone was killed: {left:?} (inference {inf}, controller {ctl})"
    );
}

/// One test's setting: the fixture, a fresh folder, a drone id, and an inference process
/// for that id with the fixture's model (its stderr in `inference.log`).
struct WithInference {
    f: &'static Fixture,
    d: PathBuf,
    id: String,
    inf_log: PathBuf,
    inf: Child,
}

fn with_inference(tag: &str) -> WithInference {
    let f = fixture();
    let d = test_dir(tag);
    let id = unique_id(tag);
    let inf_log = d.join("inference.log");
    let inf = inference(&id, &f.model, &inf_log);
    WithInference {
        f,
        d,
        id,
        inf_log,
        inf,
    }
}

#[test]
fn controller_killed_inference_waits_idle_then_serves_the_next() {
    let _cores = own_the_cores();
    let WithInference {
        f,
        d,
        id,
        inf_log,
        inf,
    } = with_inference("killctl");
    let mut ctl = controller(&id, &f.route, &d.join("first.mcap"))
        .args([
            "--no-telemetry",
            "--clock",
            "real-time",
            "--startup-timeout-s",
            "120",
        ])
        .spawn()
        .expect("controller");
    wait_for_line(&inf_log, "model loaded", Duration::from_secs(120));
    std::thread::sleep(Duration::from_secs(2));
    ctl.kill().expect("SIGKILL the controller");
    let _ = ctl.wait();
    // No frames come: the inference sleeps on its iceoryx2 listener.
    std::thread::sleep(Duration::from_millis(500));
    let before = cpu_ticks(inf.id());
    std::thread::sleep(Duration::from_secs(3));
    let used = cpu_ticks(inf.id()) - before;
    // Clock ticks are 1/100 s: spinning would use about 300 over 3 s.
    assert!(
        used < 30,
        "inference used {used} ticks in 3 s without frames"
    );
    // A new controller (its predecessor's shared memory is stale) is served.
    let log = d.join("second.mcap");
    let next = controller(&id, &f.route, &log)
        .args(["--no-telemetry", "--max-steps", "20"])
        .spawn()
        .expect("second controller");
    let (st, out, err) = wait_output(next, Duration::from_secs(120));
    assert!(st.success(), "second controller: {err}");
    let s = summary(&out);
    assert_eq!(s["steps"], 20, "{s}");
    assert_eq!(s["failsafe_entries"], 0, "{s}");
    assert!(
        terminate(inf, Duration::from_secs(10)),
        "inference stops cleanly"
    );
}

#[test]
fn frames_of_wrong_size_or_format_are_refused_and_service_goes_on() {
    let _cores = own_the_cores();
    let WithInference {
        f: _,
        d: _,
        id,
        inf_log,
        inf,
    } = with_inference("badframe");
    wait_for_line(&inf_log, "model loaded", Duration::from_secs(120));
    let cfg = skylane_shm::ChannelConfig {
        max_frame_bytes: (W * H * 3) as usize,
        ..skylane_shm::ChannelConfig::default()
    };
    let (node, _) = skylane_shm::open_node("test-camera").expect("node");
    let frames = skylane_shm::FrameSender::for_drone(&node, &id, &cfg).expect("frames");
    let commands = skylane_shm::CommandReceiver::for_drone(&node, &id, &cfg).expect("commands");
    let grey = vec![128u8; (W * H * 3) as usize];
    let good = |seq| skylane_shm::FrameHeader::rgb8(seq, seq as f64 * 0.25, W, H);
    let answer = |timeout| {
        commands
            .wait(&node, timeout)
            .expect("command wait")
            .map(|c| c.to_command().expect("command decodes"))
    };
    // The subscriber may connect a moment after the service opens: retry the first frame.
    let t0 = Instant::now();
    let c0 = loop {
        frames.send_copy(good(0), &grey).expect("send");
        if let Some(c) = answer(Duration::from_secs(2)) {
            break c;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(60),
            "no answer to a good frame"
        );
    };
    assert_eq!(c0.frame_seq, 0);
    assert!(c0.yaw_rad.is_finite());
    // One bad frame at a time (the service answers the latest frame and skips older ones).
    let small = skylane_shm::FrameHeader::rgb8(1, 0.25, W / 2, H);
    let mut bgra = good(2);
    bgra.pixel_format = 77;
    let bad: [(skylane_shm::FrameHeader, &[u8]); 3] = [
        (small, &grey[..(W / 2 * H * 3) as usize]),
        (bgra, &grey),
        // A header that claims more pixels than the payload holds.
        (good(3), &grey[..100]),
    ];
    // Late answers to the retried first frame (seq 0) may still arrive: only the bad
    // frame's own sequence number counts.
    let next_not_first = |timeout: Duration| {
        let t0 = Instant::now();
        loop {
            let left = timeout.saturating_sub(t0.elapsed());
            match answer(left) {
                Some(c) if c.frame_seq == 0 => continue,
                other => return other,
            }
        }
    };
    for (h, pixels) in bad {
        frames.send_copy(h, pixels).expect("send");
        let got = next_not_first(Duration::from_millis(700));
        assert!(got.is_none(), "bad frame {} was answered: {got:?}", h.seq);
    }
    frames.send_copy(good(4), &grey).expect("send");
    let c4 = next_not_first(Duration::from_secs(10)).expect("the good frame after the bad ones");
    assert_eq!(c4.frame_seq, 4);
    assert_eq!(c4.yaw_rad, c0.yaw_rad, "same frame, same model, same yaw");
    assert!(
        terminate(inf, Duration::from_secs(10)),
        "inference stops cleanly"
    );
    let refused = lines_with(&inf_log, "frame refused");
    assert_eq!(refused.len(), 3, "{refused:#?}");
    assert!(
        refused[0].contains("seq=1") && refused[0].contains("32"),
        "{}",
        refused[0]
    );
    assert!(
        refused[1].contains("seq=2") && refused[1].contains("77"),
        "{}",
        refused[1]
    );
    assert!(refused[2].contains("seq=3"), "{}", refused[2]);
}

#[test]
fn a_model_that_fails_to_load_is_a_clear_error() {
    let _cores = own_the_cores();
    let f = fixture();
    let d = test_dir("bad-model");
    // A copy of the model whose head weights are cut short.
    let bad = d.join("model");
    std::fs::create_dir_all(&bad).expect("dir");
    for e in std::fs::read_dir(&f.model).expect("model dir") {
        let e = e.expect("entry");
        std::fs::copy(e.path(), bad.join(e.file_name())).expect("copy");
    }
    let head = bad.join("head.safetensors");
    let bytes = std::fs::read(&head).expect("head");
    std::fs::write(&head, &bytes[..bytes.len() / 2]).expect("truncate");
    let out = Command::new(bin("skylane-inference"))
        .args(["--id", &unique_id("badmodel"), "--model"])
        .arg(&bad)
        .output()
        .expect("inference");
    assert!(!out.status.success(), "a truncated model must not load");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("loading the model") && err.contains("head.safetensors"),
        "error names the file: {err}"
    );
    assert!(!err.contains("panicked"), "{err}");
    // A folder without a model.
    let out = skylane()
        .args([
            "drone",
            "--no-telemetry",
            "--id",
            &unique_id("nomodel"),
            "--route",
        ])
        .arg(&f.route)
        .arg("--model")
        .arg(d.join("missing"))
        .arg("--log")
        .arg(d.join("f.mcap"))
        .args(["--startup-timeout-s", "20"])
        .output()
        .expect("drone");
    assert!(!out.status.success(), "a drone without a model must fail");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("missing"), "error names the folder: {err}");
    assert!(!err.contains("panicked"), "{err}");
}

/// The JSON figures of a command latency under `obj`: p50 ≤ p99 ≤ max, all finite and
/// positive; returns the sample count.
fn latency_of(obj: &serde_json::Value, what: &str) -> u64 {
    let f = |k: &str| {
        obj[format!("command_latency_{k}_ms")]
            .as_f64()
            .unwrap_or_else(|| panic!("{what}: command_latency_{k}_ms missing: {obj}"))
    };
    let (p50, p99, max) = (f("p50"), f("p99"), f("max"));
    assert!(
        p50.is_finite() && p50 > 0.0 && p50 <= p99 && p99 <= max && max.is_finite(),
        "{what}: p50 {p50} p99 {p99} max {max}"
    );
    obj["command_latency_samples"]
        .as_u64()
        .unwrap_or_else(|| panic!("{what}: command_latency_samples missing: {obj}"))
}

/// `skylane bench drone --model … --json`: the command latency (frame published → its
/// command received by the controller) beside the step figures, over the lock-step rounds
/// (every step answered once) and the real-time flight.
#[test]
fn bench_drone_reports_the_command_latency_beside_the_step() {
    let f = fixture();
    let _cores = own_the_cores();
    let port = 30000 + (std::process::id() % 10000) as u16 * 2;
    let out = run_ok(
        skylane()
            .args(["bench", "drone", "--json", "--width"])
            .arg(W.to_string())
            .arg("--height")
            .arg(H.to_string())
            .arg("--route")
            .arg(&f.route)
            .arg("--model")
            .arg(&f.model)
            .args(["--steps", "6", "--rounds", "2", "--real-time-steps", "8"])
            .args(["--iterations", "20", "--warmup", "5", "--zenoh-port"])
            .arg(port.to_string()),
    );
    let j: serde_json::Value = serde_json::from_str(out.lines().last().unwrap_or_default())
        .unwrap_or_else(|e| panic!("bench JSON: {e}: {out}"));
    let m = &j["models"][0];
    let lock = &m["lock_step"];
    let steps =
        lock["rounds"].as_u64().expect("rounds") * lock["steps_per_round"].as_u64().expect("steps");
    assert_eq!(steps, 6, "{lock}");
    assert_eq!(
        latency_of(lock, "lock_step"),
        steps,
        "one answer per lock-step step: {lock}"
    );
    // Lock-step: each latency is inside its step, which is bounded by the failsafe timeout.
    assert!(
        lock["command_latency_max_ms"].as_f64().unwrap_or(f64::MAX) < 10_000.0,
        "{lock}"
    );
    // Where the step goes: its rows add up to it, the backbone inside it, and the hand-offs
    // (the latency less the inference's answer) take some time, never less than none.
    let p = &lock["profile_ms"];
    let ms = |k: &str| {
        p[k].as_f64()
            .unwrap_or_else(|| panic!("profile_ms.{k} missing: {lock}"))
    };
    let rows = [
        "render",
        "hand_offs",
        "convert",
        "backbone",
        "head",
        "answer_rest",
        "controller_rest",
    ];
    let sum: f64 = rows.iter().map(|k| ms(k)).sum();
    assert!((sum - ms("step")).abs() < 1e-6 * ms("step").max(1.0), "{p}");
    assert!(
        (ms("step") - lock["step_ms"].as_f64().unwrap_or(0.0)).abs() < 1e-6,
        "{p}"
    );
    assert!(ms("backbone") > 0.0 && ms("backbone") < ms("step"), "{p}");
    assert!(ms("render") > 0.0 && ms("hand_offs") > 0.0, "{p}");
    let rt = &m["real_time"];
    let answered = latency_of(rt, "real_time");
    let steps = rt["steps"].as_u64().expect("steps");
    assert!((1..=steps).contains(&answered), "{rt}");
    assert_eq!(rt["failsafe_steps"], 0, "{rt}");
    // How the real-time flight ended: the step limit here, or the completion rule's word.
    assert!(rt["outcome"]["status"].is_string(), "{rt}");
}
