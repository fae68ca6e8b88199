//! The controller as a real process: failsafe on non-finite commands, and telemetry that
//! survives Zenoh being unreachable. The inference side is played by the test over the real
//! iceoryx2 services (a real model never answers NaN, and these tests pace the flight).

mod drone_common;

use drone_common::*;
use skylane_core::wire::{FlightState, TelemetrySample};
use std::time::Duration;
use zenoh::Wait;

#[test]
fn non_finite_yaw_enters_failsafe_and_flies_on() {
    let dir = tempfile::tempdir().expect("tmp");
    let id = unique_id("nan");
    let route = write_route(dir.path(), "straight", 30.0);
    let log = dir.path().join("f.mcap");
    let pilot = Pilot::new(&id);
    let ctl = controller(&id, &route, &log)
        .args([
            "--no-telemetry",
            "--max-steps",
            "12",
            "--command-timeout-ms",
            "2000",
        ])
        .spawn()
        .expect("controller");
    for _ in 0..12 {
        let h = pilot.next_frame(Duration::from_secs(30)).expect("frame");
        let yaw = match h.seq {
            3 => f64::NAN,
            4 => f64::INFINITY,
            5 => f64::NEG_INFINITY,
            _ => 0.05,
        };
        pilot.answer(h.seq, yaw);
    }
    let (st, out, err) = wait_output(ctl, Duration::from_secs(60));
    assert!(st.success(), "controller failed: {err}");
    let s = summary(&out);
    assert_eq!(s["steps"], 12);
    assert_eq!(s["failsafe_entries"], 1, "{s}");
    assert_eq!(s["failsafe_steps"], 3, "{s}");
    assert_eq!(s["commands_refused"], 3, "{s}");
    assert!(err.contains("failsafe"), "failsafe reported: {err}");

    let f = skylane_flight::read_flight_log(&log).expect("log");
    assert!(!f.truncated);
    let states: Vec<FlightState> = f.telemetry.iter().map(|t| t.state).collect();
    assert_eq!(states.len(), 12);
    for (i, s) in states.iter().enumerate() {
        let want = if (3..6).contains(&i) {
            FlightState::Failsafe
        } else {
            FlightState::Flying
        };
        assert_eq!(*s, want, "step {i}");
    }
    // Hover: position and heading held during failsafe; moving again after.
    let p = |i: usize| f.telemetry[i].pose;
    assert_eq!(p(3), p(2));
    assert_eq!(p(5), p(2));
    assert!((p(6).y - p(5).y).abs() > 0.1, "flies on after failsafe");
    assert_eq!(f.poses.len(), 13, "start pose + one per step");
}

/// Real time: no answer can come back before the first tick, so the failsafe's clock starts
/// at the flight's first frame, not at the first tick. The first frame is answered 600 ms
/// late (two ticks without a command), every later frame at once; with a 1.5 s command
/// timeout the flight never enters the failsafe. The margin (900 ms) is what load may take
/// from the test's side; the old rule (a failsafe at every tick before the first command)
/// gave two failsafe steps here at any load.
#[test]
fn real_time_the_failsafe_clock_starts_at_the_first_frame() {
    let dir = tempfile::tempdir().expect("tmp");
    let id = unique_id("rt0");
    let route = write_route(dir.path(), "straight", 30.0);
    let log = dir.path().join("f.mcap");
    let pilot = Pilot::new(&id);
    let ctl = controller(&id, &route, &log)
        .args(["--no-telemetry", "--clock", "real-time", "--max-steps", "8"])
        .args(["--command-timeout-ms", "1500"])
        .spawn()
        .expect("controller");
    let mut answered = 0;
    while let Some(h) = pilot.next_frame(Duration::from_secs(if answered == 0 { 60 } else { 5 })) {
        if h.seq == 0 {
            std::thread::sleep(Duration::from_millis(600));
        }
        pilot.answer(h.seq, 0.0);
        answered += 1;
        if h.seq + 1 >= 8 {
            break;
        }
    }
    let (st, out, err) = wait_output(ctl, Duration::from_secs(60));
    assert!(st.success(), "controller failed: {err}");
    let s = summary(&out);
    assert_eq!(s["steps"], 8, "{s}");
    assert_eq!(s["failsafe_steps"], 0, "{s}: {err}");
    assert_eq!(s["failsafe_entries"], 0, "{s}");
    assert!(answered >= 2, "{answered} frames answered");
}

#[test]
fn zenoh_unreachable_buffers_telemetry_then_delivers_in_order() {
    let dir = tempfile::tempdir().expect("tmp");
    let id = unique_id("zen");
    let route = write_route(dir.path(), "straight", 30.0);
    let log = dir.path().join("f.mcap");
    // A port nobody listens on yet: the ground is unreachable.
    let port = 20000 + (std::process::id() % 20000) as u16;
    let ep = format!("tcp/127.0.0.1:{port}");
    let pilot = Pilot::new(&id);
    let ctl = controller(&id, &route, &log)
        .args([
            "--max-steps",
            "30",
            "--connect",
            &ep,
            "--telemetry-linger-s",
            "10",
        ])
        .spawn()
        .expect("controller");
    // First half of the flight with Zenoh unreachable: the flight goes on.
    for _ in 0..15 {
        let h = pilot.next_frame(Duration::from_secs(30)).expect("frame");
        pilot.answer(h.seq, 0.0);
    }
    // The ground comes up.
    let cfg = skylane_zenoh::ZenohSettings {
        listen: vec![ep.clone()],
        ..Default::default()
    }
    .build()
    .expect("cfg");
    let session = zenoh::open(cfg).wait().expect("zenoh");
    let sub = session
        .declare_subscriber(skylane_core::keys::telemetry(&id))
        .wait()
        .expect("subscriber");
    // The buffered samples arrive first, in order.
    let first = sub
        .recv_timeout(Duration::from_secs(20))
        .expect("recv")
        .expect("a sample");
    let s0: TelemetrySample = serde_json::from_slice(&first.payload().to_bytes()).expect("json");
    assert_eq!(s0.seq, 0, "oldest buffered sample first");
    let alive = session
        .liveliness()
        .get(skylane_core::keys::drone_alive(&id))
        .wait()
        .expect("liveliness get");
    assert!(
        alive
            .recv_timeout(Duration::from_secs(5))
            .ok()
            .flatten()
            .is_some(),
        "drone is alive"
    );
    for _ in 15..30 {
        let h = pilot.next_frame(Duration::from_secs(30)).expect("frame");
        pilot.answer(h.seq, 0.0);
    }
    let (st, out, err) = wait_output(ctl, Duration::from_secs(60));
    assert!(st.success(), "controller failed: {err}");
    let mut seqs = vec![s0.seq];
    while let Ok(Some(s)) = sub.recv_timeout(Duration::from_millis(500)) {
        let t: TelemetrySample = serde_json::from_slice(&s.payload().to_bytes()).expect("json");
        assert_eq!(t.drone_id, id);
        seqs.push(t.seq);
    }
    assert_eq!(
        seqs,
        (0..30).collect::<Vec<u64>>(),
        "every sample once, in order"
    );
    let s = summary(&out);
    assert_eq!(s["telemetry_sent"], 30, "{s}");
    assert_eq!(s["telemetry_dropped"], 0, "{s}");
    let _ = session.close().wait();
}

/// A drone's frame channel admits one publisher (issue 30): while its controller flies, a
/// second, stale controller of the same drone is refused at start with an error naming the
/// channel, and the first flies on; a second command publisher (a stale inference) is
/// refused the same way.
#[test]
fn a_second_frame_or_command_publisher_of_a_drone_is_refused() {
    let dir = tempfile::tempdir().expect("tmp");
    let id = unique_id("one");
    let route = write_route(dir.path(), "straight", 30.0);
    let pilot = Pilot::new(&id);
    let first = controller(&id, &route, &dir.path().join("a.mcap"))
        .args([
            "--no-telemetry",
            "--max-steps",
            "6",
            "--command-timeout-ms",
            "5000",
        ])
        .spawn()
        .expect("controller");
    let h = pilot
        .next_frame(Duration::from_secs(30))
        .expect("first frame");
    pilot.answer(h.seq, 0.0);
    // The stale second process.
    let second = controller(&id, &route, &dir.path().join("b.mcap"))
        .args(["--no-telemetry", "--max-steps", "6"])
        .spawn()
        .expect("second controller");
    let (st, _, err) = wait_output(second, Duration::from_secs(30));
    assert!(!st.success(), "a second controller must not start: {err}");
    assert!(
        err.contains("already has its publisher")
            && err.contains(&skylane_core::keys::frames_service(&id)),
        "{err}"
    );
    // A stale inference: a second command publisher.
    let cfg = skylane_shm::ChannelConfig::default();
    let (node, _) = skylane_shm::open_node("test-stale-inference").expect("node");
    let e = skylane_shm::CommandSender::for_drone(&node, &id, &cfg).expect_err("second");
    assert!(
        matches!(e, skylane_shm::ShmError::PublisherTaken { .. }),
        "{e}"
    );
    // The first flies its flight.
    for _ in 1..6 {
        let h = pilot.next_frame(Duration::from_secs(30)).expect("frame");
        pilot.answer(h.seq, 0.0);
    }
    let (st, out, err) = wait_output(first, Duration::from_secs(60));
    assert!(st.success(), "{err}");
    assert_eq!(summary(&out)["steps"], 6);
}
