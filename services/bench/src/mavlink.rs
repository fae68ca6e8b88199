//! `skylane bench drone --autopilot …`: the command latency over MAVLink, frame → (iceoryx2
//! echo as the model) → command → SET_POSITION_TARGET_LOCAL_NED on the wire, and setpoint →
//! the vehicle's LOCAL_POSITION_NED showing it applied. Against an autopilot at an endpoint,
//! or ([`OWN_VEHICLE`]) a `skylane sim vehicle` the bench starts itself on loopback and
//! stops at the end.

use crate::drone::{say, DroneBench};
use crate::Spread;
use anyhow::{bail, Context, Result};
use std::collections::VecDeque;
use std::io::BufRead;
use std::process::{Child, Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// `--autopilot` values that make the bench start its own `skylane sim vehicle` on
/// 127.0.0.1 (a port the kernel picks) instead of connecting to one.
pub const OWN_VEHICLE: [&str; 2] = ["sim", "mavlink:sim"];
/// How long the bench's own vehicle may take to listen: it generates the route's world and
/// sweeps for the ground first (a second or two; a debug build on a loaded machine, more).
pub const VEHICLE_LISTEN_WAIT: Duration = Duration::from_secs(60);
/// The own vehicle's `--max-seconds` is this plus [`VEHICLE_SECONDS_PER_COMMAND`] per
/// command: above the first heartbeat (30 s), the take-off (60 s) and the landing (90 s)
/// the autopilot crate waits for at most, so the vehicle outlives a bench that works and
/// stops by itself after one that was killed.
pub const VEHICLE_BASE_SECONDS: f64 = 300.0;
/// See [`VEHICLE_BASE_SECONDS`]: a command waits at most 1 s for the vehicle to show it.
pub const VEHICLE_SECONDS_PER_COMMAND: f64 = 2.0;
/// How long the own vehicle gets to stop after SIGTERM before it is killed.
pub const VEHICLE_STOP_WAIT: Duration = Duration::from_secs(5);
/// Lines of the own vehicle's stderr kept for an error message.
pub const VEHICLE_LOG_KEPT: usize = 20;
/// How long a command waits for the vehicle's LOCAL_POSITION_NED to show it applied.
pub const APPLIED_WAIT: Duration = Duration::from_secs(1);
/// How long the bench waits for a frame or a command over iceoryx2.
const SHM_WAIT: Duration = Duration::from_secs(10);
/// The line of `skylane sim vehicle`'s stderr that names its port.
const LISTEN_LINE: &str = "vehicle: MAVLink on tcp:";

/// A `skylane sim vehicle` started by the bench: SIGTERM (then SIGKILL) when dropped.
struct OwnVehicle {
    child: Child,
    port: u16,
    log: Arc<Mutex<VecDeque<String>>>,
}

impl OwnVehicle {
    /// Starts `skylane sim vehicle` (this executable) on 127.0.0.1 for `route`, stopping by
    /// itself after `max_s`, and waits until it listens.
    fn start(route: &str, max_s: f64) -> Result<Self> {
        let exe = std::env::current_exe()
            .context("finding the skylane executable to start `skylane sim vehicle`")?;
        let mut child = Command::new(&exe)
            .args([
                "sim",
                "vehicle",
                "--mavlink",
                "tcpin:127.0.0.1:0",
                "--route",
            ])
            .arg(route)
            .arg("--max-seconds")
            .arg(format!("{max_s:.0}"))
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .with_context(|| format!("starting `{} sim vehicle`", exe.display()))?;
        let log = Arc::new(Mutex::new(VecDeque::with_capacity(VEHICLE_LOG_KEPT)));
        let (tx, rx) = std::sync::mpsc::channel::<u16>();
        let Some(stderr) = child.stderr.take() else {
            let _ = child.kill();
            let _ = child.wait();
            bail!("`skylane sim vehicle`: no stderr pipe");
        };
        let log2 = log.clone();
        // Drains the vehicle's stderr for its whole life (a full pipe would stall it),
        // keeping the last lines and passing on the port it listens on.
        std::thread::spawn(move || {
            for line in std::io::BufReader::new(stderr).lines() {
                let Ok(line) = line else { break };
                if let Some(port) = line
                    .strip_prefix(LISTEN_LINE)
                    .and_then(|a| a.rsplit(':').next())
                    .and_then(|p| p.trim().parse().ok())
                {
                    let _ = tx.send(port);
                }
                if let Ok(mut l) = log2.lock() {
                    if l.len() == VEHICLE_LOG_KEPT {
                        l.pop_front();
                    }
                    l.push_back(line);
                }
            }
        });
        let mut v = Self {
            child,
            port: 0,
            log,
        };
        let t0 = Instant::now();
        loop {
            match rx.recv_timeout(Duration::from_millis(100)) {
                Ok(port) => {
                    v.port = port;
                    return Ok(v);
                }
                Err(std::sync::mpsc::RecvTimeoutError::Timeout) => {}
                // stderr closed: the vehicle is ending; its status below.
                Err(std::sync::mpsc::RecvTimeoutError::Disconnected) => {
                    std::thread::sleep(Duration::from_millis(100))
                }
            }
            if let Some(st) = v.child.try_wait().context("`skylane sim vehicle`")? {
                bail!(
                    "`skylane sim vehicle --route {route}` exited ({st}) before it listened; its log:\n{}",
                    v.tail()
                );
            }
            if t0.elapsed() > VEHICLE_LISTEN_WAIT {
                bail!(
                    "`skylane sim vehicle --route {route}` did not listen within {VEHICLE_LISTEN_WAIT:?}; its log:\n{}",
                    v.tail()
                );
            }
        }
    }

    /// The vehicle's MAVLink endpoint.
    fn endpoint(&self) -> String {
        format!("tcp:127.0.0.1:{}", self.port)
    }

    /// The last lines of its stderr.
    fn tail(&self) -> String {
        self.log
            .lock()
            .map(|l| l.iter().cloned().collect::<Vec<_>>().join("\n"))
            .unwrap_or_default()
    }
}

impl Drop for OwnVehicle {
    fn drop(&mut self) {
        use nix::sys::signal::{kill, Signal};
        let pid = nix::unistd::Pid::from_raw(self.child.id() as i32);
        if matches!(self.child.try_wait(), Ok(None)) {
            let _ = kill(pid, Signal::SIGTERM);
            let t0 = Instant::now();
            while t0.elapsed() < VEHICLE_STOP_WAIT {
                if !matches!(self.child.try_wait(), Ok(None)) {
                    return;
                }
                std::thread::sleep(Duration::from_millis(50));
            }
            let _ = self.child.kill();
        }
        let _ = self.child.wait();
    }
}

/// `skylane bench drone --autopilot ENDPOINT`: the command latency over MAVLink; with
/// [`OWN_VEHICLE`], against a `skylane sim vehicle` the bench starts and stops.
pub fn bench(a: &DroneBench, ep: &str) -> Result<serde_json::Value> {
    if !OWN_VEHICLE.contains(&ep) {
        let endpoint: skylane_autopilot::Endpoint = ep.parse()?;
        let mut out = measure(a, &endpoint)?;
        out["vehicle"] = serde_json::json!("external");
        return Ok(out);
    }
    let total = a.autopilot_iterations + a.autopilot_iterations / 10;
    let max_s = VEHICLE_BASE_SECONDS + VEHICLE_SECONDS_PER_COMMAND * total as f64;
    let vehicle = OwnVehicle::start(&a.route, max_s).context("the bench's own vehicle")?;
    say(
        a,
        format!(
            "started `skylane sim vehicle --route {}` on {} (stops by itself after {max_s:.0} s)",
            a.route,
            vehicle.endpoint()
        ),
    );
    let endpoint: skylane_autopilot::Endpoint = vehicle.endpoint().parse()?;
    match measure(a, &endpoint) {
        Ok(mut out) => {
            out["vehicle"] = serde_json::json!("skylane sim vehicle, started by the bench");
            Ok(out)
        }
        Err(e) => Err(e.context(format!(
            "against the bench's own `skylane sim vehicle` on {endpoint}; its log:\n{}",
            vehicle.tail()
        ))),
    }
}

/// Takes off on `endpoint`, times the commands, lands.
fn measure(a: &DroneBench, endpoint: &skylane_autopilot::Endpoint) -> Result<serde_json::Value> {
    use skylane_flight::Motion;
    use skylane_shm::{ChannelConfig, CommandReceiver, FrameHeader, FrameSender};
    let route = skylane_core::Route::resolve(&a.route, &skylane_core::default_routes_dir())
        .with_context(|| format!("route {}", a.route))?;
    let link = skylane_autopilot::Link::open(endpoint, &Default::default())?;
    let settings = skylane_autopilot::FlightSettings::for_route(
        &route,
        skylane_autopilot::PoseSource::LocalNed,
        skylane_autopilot::Pacing::RealTime,
    );
    let mut flight = skylane_autopilot::MavlinkFlight::take_off(link, settings)
        .with_context(|| format!("take-off on {endpoint}"))?;
    let id = format!("bench-mav-{}", std::process::id());
    let len = a.width as usize * a.height as usize * 3;
    let cfg = ChannelConfig {
        max_frame_bytes: len,
        ..ChannelConfig::default()
    };
    let total = a.autopilot_iterations + a.autopilot_iterations / 10;
    let warm = total - a.autopilot_iterations;
    let ready = Arc::new(std::sync::Barrier::new(2));
    let echo = spawn_echo(id.clone(), cfg, total, ready.clone());
    let (node, _) = skylane_shm::open_node("bench-mav-controller")?;
    let frames = FrameSender::for_drone(&node, &id, &cfg)?;
    let cmds = CommandReceiver::for_drone(&node, &id, &cfg)?;
    ready.wait();
    std::thread::sleep(Duration::from_millis(100));
    let (mut to_wire, mut to_applied) = (Vec::new(), Vec::new());
    let mut unconfirmed = 0usize;
    let step_s = skylane_core::params::TIME_STEP_S;
    for i in 0..total {
        let mut t0 = Instant::now();
        frames.send_with(
            FrameHeader::rgb8(i as u64, 0.0, a.width, a.height),
            len,
            |buf| {
                buf[0] = i as u8;
                t0 = Instant::now();
                Ok::<(), std::convert::Infallible>(())
            },
        )??;
        let c = cmds
            .wait(&node, SHM_WAIT)?
            .context("no command within 10 s")?;
        let yaw = c.to_command()?.yaw_rad;
        flight.step(yaw, step_s)?;
        let sent = flight.last_setpoint_at().context("no setpoint sent")?;
        let heading = flight.heading();
        // The vehicle shows the setpoint applied: a position report after it whose
        // velocity points along the new heading.
        let applied = flight.link().wait_for(APPLIED_WAIT, |st| {
            st.local.filter(|l| l.at > sent).and_then(|l| {
                let dir = l.vel[1].atan2(l.vel[0]);
                let off = skylane_core::wrap_angle(dir - heading).abs();
                (l.vel[0].hypot(l.vel[1]) > 0.5 && off < 0.01).then_some(l.at)
            })
        });
        if i >= warm {
            to_wire.push(sent.duration_since(t0).as_secs_f64() * 1e6);
            match applied {
                Some(t) => to_applied.push(t.duration_since(sent).as_secs_f64() * 1e6),
                None => unconfirmed += 1,
            }
        }
    }
    echo.join()
        .map_err(|_| anyhow::anyhow!("echo thread panicked"))??;
    flight.land().context("landing after the bench")?;
    let (w, ap) = (Spread::of(&to_wire), Spread::of(&to_applied));
    let ap_ms = ap.scaled(1e-3);
    say(a, format!(
        "MAVLink command latency on {endpoint} ({} commands, iceoryx2 echo as the model): frame -> SET_POSITION_TARGET_LOCAL_NED on the wire p50 {:.0} µs, p99 {:.0} µs, max {:.0} µs; setpoint -> the vehicle's LOCAL_POSITION_NED showing it applied p50 {:.1} ms, p99 {:.1} ms, max {:.1} ms ({} not seen within {APPLIED_WAIT:?})",
        a.autopilot_iterations, w.p50, w.p99, w.max, ap_ms.p50, ap_ms.p99, ap_ms.max, unconfirmed
    ));
    let mut out = serde_json::json!({
        "autopilot": endpoint.to_string(),
        "commands": a.autopilot_iterations,
        "unconfirmed": unconfirmed,
    });
    w.put(&mut out, "frame_to_setpoint", "us");
    ap.put(&mut out, "setpoint_to_applied", "us");
    Ok(out)
}

/// The "inference": answers each of `total` frames with a small turn, alternating left and
/// right so that every setpoint changes the velocity's direction.
fn spawn_echo(
    id: String,
    cfg: skylane_shm::ChannelConfig,
    total: usize,
    ready: Arc<std::sync::Barrier>,
) -> std::thread::JoinHandle<Result<()>> {
    use skylane_shm::{CommandMsg, CommandSender, FrameReceiver};
    std::thread::spawn(move || -> Result<()> {
        let (node, _) = skylane_shm::open_node("bench-mav-echo")?;
        let frames = FrameReceiver::for_drone(&node, &id, &cfg)?;
        let cmds = CommandSender::for_drone(&node, &id, &cfg)?;
        ready.wait();
        for _ in 0..total {
            let f = frames
                .wait(&node, SHM_WAIT)?
                .context("echo: no frame within 10 s")?;
            let h = *f.user_header();
            drop(f);
            let yaw = if h.seq % 2 == 0 { 0.05 } else { -0.05 };
            cmds.send(CommandMsg::from_command(
                &skylane_core::wire::YawCommand {
                    format_version: skylane_core::wire::YAW_COMMAND_VERSION,
                    frame_seq: h.seq,
                    yaw_rad: yaw,
                    model_sha256: String::new(),
                    compute_us: 0,
                },
                None,
            ))?;
        }
        Ok(())
    })
}
