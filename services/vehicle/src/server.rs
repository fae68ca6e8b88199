//! The vehicle's MAVLink server: TCP clients (any number, each its own reader thread), the
//! rules of [`crate::rules::Copter`] advanced in real time, telemetry at its rate, and the
//! camera streamed as RTP/UDP.

use crate::defaults;
use crate::rules::{AckFor, Copter, Reply, Setpoint};
use anyhow::{Context, Result};
use mavlink::dialects::ardupilotmega as ap;
use mavlink::{MavHeader, MavlinkReader, MavlinkVersion};
use skylane_autopilot::GeoOrigin;
use skylane_core::Pose;
use std::io::Write;
use std::net::{SocketAddr, TcpListener, TcpStream};

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// The camera stream's settings.
#[derive(Debug, Clone, Copy)]
pub struct CameraStream {
    /// Where the RTP packets go.
    pub dest: SocketAddr,
    /// Frame width, pixels.
    pub width: u32,
    /// Frame height, pixels.
    pub height: u32,
    /// Frames per second.
    pub hz: f64,
}

/// What the server serves.
#[derive(Debug)]
pub struct ServerConfig {
    /// The geodetic origin of the route's frame (GLOBAL_POSITION_INT).
    pub origin: GeoOrigin,
    /// Telemetry rate, Hz.
    pub telemetry_hz: f64,
    /// MAVLink 2 signing key: only signed messages are taken, ours are signed.
    pub signing_key: Option<[u8; 32]>,
    /// The camera stream, if any.
    pub camera: Option<CameraStream>,
    /// Stop after this long (none: until the stop flag).
    pub max_duration: Option<Duration>,
}

/// What the server did.
#[derive(Debug, Clone, Default)]
pub struct ServerSummary {
    /// Clients that connected.
    pub clients: u64,
    /// Messages taken in.
    pub messages_in: u64,
    /// Messages sent (all clients together).
    pub messages_out: u64,
    /// Setpoints taken and dropped.
    pub setpoints: (u64, u64),
    /// Camera frames streamed.
    pub frames: u64,
}

/// The vehicle's simulated time: wall time, except that a gap in the vehicle's own loop
/// longer than [`defaults::MAX_LOOP_GAP`] (the process was stopped, or starved) does not
/// pass: the simulated world stood still with it, as a real vehicle's physics would not,
/// but as a simulator's must (a frozen simulator cannot have flown on).
struct SimClock {
    last: Instant,
    t: f64,
}

impl SimClock {
    fn new() -> Self {
        Self {
            last: Instant::now(),
            t: 0.0,
        }
    }

    /// Seconds of simulated time since boot.
    fn now(&mut self) -> f64 {
        let now = Instant::now();
        let gap = now.duration_since(self.last);
        self.last = now;
        if gap > defaults::MAX_LOOP_GAP {
            tracing::warn!(
                gap_s = gap.as_secs_f64(),
                "the vehicle was stopped: its world stood still"
            );
        } else {
            self.t += gap.as_secs_f64();
        }
        self.t
    }
}

enum Event {
    Connected(u64, TcpStream),
    Message(u64, MavHeader, Box<ap::MavMessage>),
    Gone(u64),
}

struct Client {
    id: u64,
    stream: TcpStream,
    sequence: u8,
    signing: Option<mavlink::SigningData>,
}

fn signing(key: Option<[u8; 32]>) -> Option<mavlink::SigningData> {
    key.map(|k| mavlink::SigningData::from_config(mavlink::SigningConfig::new(k, 0, true, false)))
}

impl Client {
    fn send(&mut self, msg: &ap::MavMessage) -> bool {
        let header = MavHeader {
            system_id: u32::from(defaults::SYSTEM_ID),
            component_id: defaults::COMPONENT_ID,
            sequence: self.sequence,
        };
        self.sequence = self.sequence.wrapping_add(1);
        let mut buf = Vec::with_capacity(300);
        if mavlink::write_versioned_msg_signed(
            &mut buf,
            MavlinkVersion::V2,
            header,
            msg,
            self.signing.as_ref(),
        )
        .is_err()
        {
            return false;
        }
        self.stream.write_all(&buf).is_ok()
    }

    /// ArduPilot answers SET_MODE with a COMMAND_ACK whose `command` is 11, SET_MODE's
    /// message id, which is no MAV_CMD (the `mavlink` crate's enum cannot hold it): the
    /// frame is built from [`SetModeAck`]'s bytes.
    fn send_set_mode_ack(&mut self, result: ap::MavResult, to: &MavHeader) -> bool {
        let header = MavHeader {
            system_id: u32::from(defaults::SYSTEM_ID),
            component_id: defaults::COMPONENT_ID,
            sequence: self.sequence,
        };
        self.sequence = self.sequence.wrapping_add(1);
        let mut raw = mavlink::MAVLinkV2MessageRaw::new();
        let data = SetModeAck {
            result: result as u8,
            target_system: to.system_id.min(255) as u8,
            target_component: to.component_id,
        };
        match &self.signing {
            Some(s) => {
                *raw.incompatibility_flags_mut() = SIGNED_FLAG;
                raw.serialize_message_data(header, &data);
                s.sign_message(&mut raw);
            }
            None => raw.serialize_message_data(header, &data),
        }
        self.stream.write_all(raw.raw_bytes()).is_ok()
    }
}

/// MAVLink 2's "signed" incompatibility flag.
const SIGNED_FLAG: u8 = 0x01;

/// COMMAND_ACK (id 77) with `command` = 11, as ArduPilot sends for SET_MODE.
struct SetModeAck {
    result: u8,
    target_system: u8,
    target_component: u8,
}

impl mavlink::MessageData for SetModeAck {
    type Message = ap::MavMessage;
    const ID: u32 = 77;
    const NAME: &'static str = "COMMAND_ACK";
    /// COMMAND_ACK's CRC extra (common.xml).
    const EXTRA_CRC: u8 = 143;
    const ENCODED_LEN: usize = 10;

    fn ser(&self, _version: MavlinkVersion, payload: &mut [u8]) -> usize {
        // command u16, result u8; extensions: progress u8, result_param2 i32,
        // target_system u8, target_component u8.
        let bytes = [
            11,
            0,
            self.result,
            0,
            0,
            0,
            0,
            0,
            self.target_system,
            self.target_component,
        ];
        payload[..bytes.len()].copy_from_slice(&bytes);
        // MAVLink 2 drops trailing zero bytes of the payload.
        bytes.iter().rposition(|b| *b != 0).map_or(1, |i| i + 1)
    }

    fn deser(
        _version: MavlinkVersion,
        _payload: &[u8],
    ) -> Result<Self, mavlink::error::ParserError> {
        Err(mavlink::error::ParserError::UnknownMessage { id: 77 })
    }
}

/// The text of a STATUSTEXT (at most 50 bytes).
fn statustext(severity: ap::MavSeverity, text: &str) -> ap::MavMessage {
    let mut t = [0u8; 50];
    let b = text.as_bytes();
    let n = b.len().min(50);
    t[..n].copy_from_slice(&b[..n]);
    ap::MavMessage::STATUSTEXT(ap::STATUSTEXT_DATA {
        severity,
        text: t.into(),
    })
}

/// The telemetry of one tick.
fn telemetry(c: &Copter, origin: &GeoOrigin, boot_ms: u32) -> Vec<ap::MavMessage> {
    let p = c.position();
    let v = c.velocity();
    let (lat, lon, alt) = origin.from_enu(p.x, p.y, p.z);
    let hdg = c.yaw().to_degrees().rem_euclid(360.0);
    vec![
        ap::MavMessage::LOCAL_POSITION_NED(ap::LOCAL_POSITION_NED_DATA {
            time_boot_ms: boot_ms,
            x: p.y as f32,
            y: p.x as f32,
            z: -p.z as f32,
            vx: v.y as f32,
            vy: v.x as f32,
            vz: -v.z as f32,
        }),
        ap::MavMessage::ATTITUDE(ap::ATTITUDE_DATA {
            time_boot_ms: boot_ms,
            roll: 0.0,
            pitch: 0.0,
            yaw: c.yaw() as f32,
            ..Default::default()
        }),
        ap::MavMessage::GLOBAL_POSITION_INT(ap::GLOBAL_POSITION_INT_DATA {
            time_boot_ms: boot_ms,
            lat: (lat * 1e7).round() as i32,
            lon: (lon * 1e7).round() as i32,
            alt: (alt * 1e3).round() as i32,
            relative_alt: (c.relative_alt() * 1e3).round() as i32,
            vx: (v.y * 100.0).round() as i16,
            vy: (v.x * 100.0).round() as i16,
            vz: (-v.z * 100.0).round() as i16,
            hdg: ((hdg * 100.0).round() as u16) % 36000,
        }),
    ]
}

fn heartbeat(c: &Copter) -> ap::MavMessage {
    let mut base = ap::MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        | ap::MavModeFlag::MAV_MODE_FLAG_STABILIZE_ENABLED
        | ap::MavModeFlag::MAV_MODE_FLAG_MANUAL_INPUT_ENABLED;
    if c.mode() == crate::rules::Mode::Guided {
        base |= ap::MavModeFlag::MAV_MODE_FLAG_GUIDED_ENABLED;
    }
    if c.armed() {
        base |= ap::MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED;
    }
    ap::MavMessage::HEARTBEAT(ap::HEARTBEAT_DATA {
        custom_mode: c.mode().custom(),
        mavtype: ap::MavType::MAV_TYPE_QUADROTOR,
        autopilot: ap::MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA,
        base_mode: base,
        system_status: if c.crashed().is_some() {
            ap::MavState::MAV_STATE_CRITICAL
        } else if c.on_ground() {
            ap::MavState::MAV_STATE_STANDBY
        } else {
            ap::MavState::MAV_STATE_ACTIVE
        },
        mavlink_version: 3,
    })
}

fn sys_status() -> ap::MavMessage {
    let sensors = ap::MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_3D_GYRO
        | ap::MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_3D_ACCEL
        | ap::MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_3D_MAG
        | ap::MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
        | ap::MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_GPS;
    ap::MavMessage::SYS_STATUS(ap::SYS_STATUS_DATA {
        onboard_control_sensors_present: sensors,
        onboard_control_sensors_enabled: sensors,
        onboard_control_sensors_health: sensors,
        load: 100,
        voltage_battery: 12_600,
        current_battery: -1,
        battery_remaining: 100,
        ..Default::default()
    })
}

fn accept_loop(
    listener: TcpListener,
    events: mpsc::Sender<Event>,
    stop: Arc<AtomicBool>,
    key: Option<[u8; 32]>,
) {
    let mut next_id = 0u64;
    while !stop.load(Ordering::Relaxed) {
        match listener.accept() {
            Ok((stream, peer)) => {
                next_id += 1;
                let id = next_id;
                tracing::info!(client = id, %peer, "MAVLink client connected");
                let _ = stream.set_nodelay(true);
                let _ = stream.set_nonblocking(false);
                let _ = stream.set_write_timeout(Some(defaults::WRITE_TIMEOUT));
                let Ok(reader) = stream.try_clone() else {
                    continue;
                };
                if events.send(Event::Connected(id, stream)).is_err() {
                    return;
                }
                let ev = events.clone();
                let st = stop.clone();
                let _ = std::thread::Builder::new()
                    .name(format!("mavlink-client-{id}"))
                    .spawn(move || {
                        let sign = signing(key);
                        let mut r = MavlinkReader::new(reader);
                        while !st.load(Ordering::Relaxed) {
                            match r.read_any_message_signed::<ap::MavMessage>(sign.as_ref()) {
                                Ok((h, m)) => {
                                    if ev.send(Event::Message(id, h, Box::new(m))).is_err() {
                                        return;
                                    }
                                }
                                Err(mavlink::error::MessageReadError::Io(e)) => {
                                    tracing::info!(client = id, error = %e, "MAVLink client gone");
                                    let _ = ev.send(Event::Gone(id));
                                    return;
                                }
                                // Unknown ids, bad CRCs, unsigned messages with signing on.
                                Err(e) => {
                                    tracing::debug!(client = id, error = %e, "message rejected")
                                }
                            }
                        }
                    });
            }
            Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => {
                std::thread::sleep(Duration::from_millis(50));
            }
            Err(e) => {
                tracing::warn!(error = %e, "accept failed");
                std::thread::sleep(Duration::from_millis(200));
            }
        }
    }
}

fn for_us(target_system: u8) -> bool {
    target_system == 0 || target_system == defaults::SYSTEM_ID
}

/// What the vehicle does with a message addressed to it (commands, mode changes, setpoints)
/// and what it answers; anything else is ignored.
fn dispatch(copter: &mut Copter, t: f64, m: &ap::MavMessage) -> Vec<Reply> {
    match m {
        ap::MavMessage::COMMAND_LONG(c) if for_us(c.target_system) => copter.command(
            t,
            c.command,
            [
                c.param1, c.param2, c.param3, c.param4, c.param5, c.param6, c.param7,
            ],
        ),
        ap::MavMessage::COMMAND_INT(c) if for_us(c.target_system) => copter.command(
            t,
            c.command,
            [
                c.param1, c.param2, c.param3, c.param4, c.x as f32, c.y as f32, c.z,
            ],
        ),
        // SET_MODE is deprecated but pymavlink and MAVProxy still send it, and
        // ArduPilot still takes it.
        #[allow(deprecated)]
        ap::MavMessage::SET_MODE(s) if for_us(s.target_system) => {
            copter.advance(t);
            let r = copter.set_mode(s.base_mode.bits() & 1 != 0, s.custom_mode);
            vec![Reply::Ack {
                command: AckFor::SetMode,
                result: r,
            }]
        }
        ap::MavMessage::SET_POSITION_TARGET_LOCAL_NED(s) if for_us(s.target_system) => {
            copter.setpoint(
                t,
                &Setpoint {
                    frame: s.coordinate_frame as u8,
                    type_mask: s.type_mask.bits(),
                    pos: [s.x, s.y, s.z],
                    vel: [s.vx, s.vy, s.vz],
                    yaw: s.yaw,
                    yaw_rate: s.yaw_rate,
                },
            );
            Vec::new()
        }
        _ => Vec::new(),
    }
}

/// Serves `copter` to the clients of `listener` until `stop` (or the configured duration);
/// `pose` is updated for the camera thread after every message and tick.
pub fn serve(
    mut copter: Copter,
    cfg: &ServerConfig,
    listener: TcpListener,
    stop: Arc<AtomicBool>,
    pose: Arc<Mutex<Pose>>,
) -> Result<ServerSummary> {
    listener.set_nonblocking(true).context("listener")?;
    let (tx, rx) = mpsc::channel();
    let st = stop.clone();
    let key = cfg.signing_key;
    let accept = std::thread::Builder::new()
        .name("mavlink-accept".into())
        .spawn(move || accept_loop(listener, tx, st, key))
        .context("accept thread")?;
    let boot = Instant::now();
    let mut clock = SimClock::new();
    let boot_ms = || boot.elapsed().as_millis() as u32;
    let period = Duration::from_secs_f64(1.0 / cfg.telemetry_hz.max(0.1));
    let mut next_tel = Instant::now();
    let mut next_hb = Instant::now();
    let mut clients: Vec<Client> = Vec::new();
    let mut sum = ServerSummary::default();
    let mut crash_said = false;
    let mut last_mode = copter.mode();
    while !stop.load(Ordering::Relaxed) && cfg.max_duration.is_none_or(|d| boot.elapsed() < d) {
        let wait = next_tel.saturating_duration_since(Instant::now());
        let mut out_to: Vec<(Option<u64>, ap::MavMessage)> = Vec::new();
        let mut set_mode_acks: Vec<(u64, ap::MavResult, MavHeader)> = Vec::new();
        match rx.recv_timeout(wait) {
            Ok(Event::Connected(id, stream)) => {
                sum.clients += 1;
                clients.push(Client {
                    id,
                    stream,
                    sequence: 0,
                    signing: signing(cfg.signing_key),
                });
                // A new client hears the vehicle at once.
                out_to.push((Some(id), heartbeat(&copter)));
            }
            Ok(Event::Gone(id)) => clients.retain(|c| c.id != id),
            Ok(Event::Message(id, h, m)) => {
                sum.messages_in += 1;
                let t = clock.now();
                let replies = dispatch(&mut copter, t, &m);
                for r in replies {
                    match r {
                        Reply::Ack { command, result } => {
                            tracing::info!(client = id, ?command, ?result, "COMMAND_ACK");
                            match command {
                                AckFor::Command(command) => out_to.push((
                                    Some(id),
                                    ap::MavMessage::COMMAND_ACK(ap::COMMAND_ACK_DATA {
                                        command,
                                        result,
                                    }),
                                )),
                                AckFor::SetMode => set_mode_acks.push((id, result, h)),
                            }
                        }
                        Reply::Text { severity, text } => {
                            tracing::warn!("{text}");
                            out_to.push((None, statustext(severity, &text)));
                        }
                    }
                }
                if copter.mode() != last_mode {
                    last_mode = copter.mode();
                    out_to.push((None, heartbeat(&copter)));
                }
            }
            Err(mpsc::RecvTimeoutError::Timeout) => {}
            Err(mpsc::RecvTimeoutError::Disconnected) => break,
        }
        let now = Instant::now();
        copter.advance(clock.now());
        if let Ok(mut p) = pose.lock() {
            let q = copter.position();
            *p = Pose::new(q.x, q.y, q.z, copter.yaw());
        }
        if now >= next_tel {
            out_to.extend(
                telemetry(&copter, &cfg.origin, boot_ms())
                    .into_iter()
                    .map(|m| (None, m)),
            );
            next_tel += period;
            if next_tel < now {
                next_tel = now + period;
            }
            if copter.crashed().is_some() && !crash_said {
                crash_said = true;
                let text = format!("Crash: Disarming ({})", copter.crashed().unwrap_or(""));
                tracing::warn!("{text}");
                out_to.push((
                    None,
                    statustext(ap::MavSeverity::MAV_SEVERITY_EMERGENCY, &text),
                ));
            }
        }
        if now >= next_hb {
            out_to.push((None, heartbeat(&copter)));
            out_to.push((None, sys_status()));
            next_hb += defaults::HEARTBEAT_PERIOD;
        }
        for (id, result, h) in set_mode_acks {
            if let Some(c) = clients.iter_mut().find(|c| c.id == id) {
                sum.messages_out += 1;
                c.send_set_mode_ack(result, &h);
            }
        }
        for (to, m) in &out_to {
            clients.retain_mut(|c| {
                if to.is_some_and(|id| id != c.id) {
                    return true;
                }
                sum.messages_out += 1;
                let ok = c.send(m);
                if !ok {
                    tracing::info!(client = c.id, "MAVLink client dropped (write failed)");
                }
                ok
            });
        }
    }
    stop.store(true, Ordering::Relaxed);
    let _ = accept.join();
    sum.setpoints = (copter.setpoints_taken, copter.setpoints_dropped);
    Ok(sum)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rules::CopterConfig;
    use skylane_autopilot::{
        Endpoint, FlightSettings, Link, LinkConfig, MavlinkFlight, Pacing, PoseSource,
    };
    use skylane_flight::Motion;

    /// skylane's own MAVLink platform against the vehicle, in one process over loopback TCP:
    /// take-off in GUIDED, stop-and-go steps of exactly speed x step, LAND.
    #[test]
    fn the_platform_takes_off_flies_steps_and_lands() {
        fly_steps_and_land(|port| format!("tcp:127.0.0.1:{port}"));
    }

    /// The same flight over a serial link: the platform opens `serial:` on one side of a
    /// pseudo-terminal pair whose other side the test bridges to the vehicle's TCP port (as
    /// a telemetry radio or a UART to the flight controller would carry it).
    #[test]
    fn the_platform_flies_over_a_serial_link() {
        fly_steps_and_land(|port| {
            let tty = pty_bridge(port);
            format!("serial:{tty}:921600")
        });
    }

    /// A pseudo-terminal pair in raw mode whose master side is copied both ways to the
    /// vehicle on `port`; the slave side's path. The bridge's threads end with the test.
    #[allow(unsafe_code)] // openpty and termios have no safe wrapper in the workspace's crates
    fn pty_bridge(port: u16) -> String {
        use std::io::{Read, Write};
        use std::os::fd::FromRawFd;
        let (mut master, mut slave) = (-1, -1);
        // SAFETY: openpty writes two descriptors; null name, termios and winsize are allowed.
        let rc = unsafe {
            libc::openpty(
                &mut master,
                &mut slave,
                std::ptr::null_mut(),
                std::ptr::null(),
                std::ptr::null(),
            )
        };
        assert_eq!(rc, 0, "openpty: {}", std::io::Error::last_os_error());
        // SAFETY: `slave` is an open terminal; raw mode (no echo, no line editing) as a
        // serial port to an autopilot is, before anyone writes to it.
        unsafe {
            let mut t: libc::termios = std::mem::zeroed();
            assert_eq!(libc::tcgetattr(slave, &mut t), 0);
            libc::cfmakeraw(&mut t);
            assert_eq!(libc::tcsetattr(slave, libc::TCSANOW, &t), 0);
        }
        let path = std::fs::read_link(format!("/proc/self/fd/{slave}")).expect("pty name");
        // The slave stays open (leaked) for the test's life: without it the master reads
        // EIO until the platform opens its side.
        // SAFETY: `master` is an open descriptor this function owns from here.
        let mut m_in = unsafe { std::fs::File::from_raw_fd(master) };
        let mut m_out = m_in.try_clone().expect("dup master");
        let mut tcp_in = std::net::TcpStream::connect(("127.0.0.1", port)).expect("connect");
        let mut tcp_out = tcp_in.try_clone().expect("dup tcp");
        std::thread::spawn(move || {
            let mut buf = [0u8; 4096];
            while let Ok(n @ 1..) = m_in.read(&mut buf) {
                if tcp_out.write_all(&buf[..n]).is_err() {
                    break;
                }
            }
        });
        std::thread::spawn(move || {
            let mut buf = [0u8; 4096];
            while let Ok(n @ 1..) = tcp_in.read(&mut buf) {
                if m_out.write_all(&buf[..n]).is_err() {
                    break;
                }
            }
        });
        path.to_string_lossy().into_owned()
    }

    /// A vehicle served on a loopback port (3, -2 on the ground), signing with `key` if
    /// given: its port, its stop flag and its thread.
    fn start_vehicle(
        key: Option<[u8; 32]>,
    ) -> (
        u16,
        Arc<AtomicBool>,
        std::thread::JoinHandle<Result<ServerSummary>>,
    ) {
        let listener = TcpListener::bind("127.0.0.1:0").expect("bind");
        let port = listener.local_addr().expect("addr").port();
        let copter = Copter::new(
            CopterConfig {
                x: 3.0,
                y: -2.0,
                ground_z: 0.0,
                yaw: 0.0,
                max_yaw_rate_rad_s: skylane_core::params::MAX_YAW_RATE_RAD_S,
                refuse_arming: None,
            },
            None,
        );
        let cfg = ServerConfig {
            origin: defaults::DEFAULT_ORIGIN.parse().expect("origin"),
            telemetry_hz: 50.0,
            signing_key: key,
            camera: None,
            max_duration: Some(Duration::from_secs(120)),
        };
        let stop = Arc::new(AtomicBool::new(false));
        let pose = Arc::new(Mutex::new(Pose::new(0.0, 0.0, 0.0, 0.0)));
        let (st, p2) = (stop.clone(), pose.clone());
        let server = std::thread::spawn(move || serve(copter, &cfg, listener, st, p2));
        (port, stop, server)
    }

    /// Both ends signing with one key: the same flight, every message signed.
    #[test]
    fn the_platform_flies_over_a_signed_link() {
        fly(|port| format!("tcp:127.0.0.1:{port}"), Some([7u8; 32]));
    }

    /// A link with another key (or none) hears nothing the vehicle sends as the autopilot's,
    /// and the vehicle takes none of its commands.
    #[test]
    fn a_link_with_the_wrong_signing_key_hears_no_autopilot() {
        let (port, stop, server) = start_vehicle(Some([7u8; 32]));
        let ep: Endpoint = format!("tcp:127.0.0.1:{port}").parse().expect("endpoint");
        let wrong = LinkConfig {
            signing_key: Some([8u8; 32]),
        };
        let link = Link::open(&ep, &wrong).expect("link");
        assert!(link.wait_heartbeat(Duration::from_secs(3)).is_err());
        drop(link);
        stop.store(true, Ordering::Relaxed);
        let sum = server.join().expect("server").expect("serve");
        // It connected and sent its (wrongly signed) HEARTBEATs: the vehicle took none.
        assert!(sum.clients >= 1, "{sum:?}");
        assert_eq!(sum.messages_in, 0, "{sum:?}");
    }

    /// Take-off, four steps north, a clamped turn and LAND against a vehicle served on a
    /// loopback port, over the endpoint `endpoint(port)` gives.
    fn fly_steps_and_land(endpoint: impl FnOnce(u16) -> String) {
        fly(endpoint, None);
    }

    /// [`fly_steps_and_land`] with both ends signing with `key` if given.
    fn fly(endpoint: impl FnOnce(u16) -> String, key: Option<[u8; 32]>) {
        let (port, stop, server) = start_vehicle(key);
        let ep: Endpoint = endpoint(port).parse().expect("endpoint");
        let link = Link::open(&ep, &LinkConfig { signing_key: key }).expect("link");
        let settings = FlightSettings {
            altitude_m: 4.0,
            speed_mps: 2.0,
            max_yaw_rate_rad_s: skylane_core::params::MAX_YAW_RATE_RAD_S,
            pose: PoseSource::LocalNed,
            pacing: Pacing::StopAndGo,
        };
        let mut f = MavlinkFlight::take_off(link, settings).expect("take-off");
        let p0 = f.pose();
        assert!(
            (p0.x - 3.0).abs() < 1e-4 && (p0.y + 2.0).abs() < 1e-4,
            "{p0:?}"
        );
        assert!((p0.z - 4.0).abs() < 0.11, "{p0:?}");
        let dt = 0.25;
        for _ in 0..4 {
            f.step(0.0, dt).expect("step");
        }
        let p1 = f.pose();
        // Four steps north at 2 m/s: 2 m, each step a position target of its length.
        assert!((p1.y - p0.y - 2.0).abs() < 0.02, "{p0:?} -> {p1:?}");
        assert!((p1.x - p0.x).abs() < 1e-3, "{p1:?}");
        // A turn: clamped to the yaw rate limit, then flown along the new heading.
        f.step(1.0, dt).expect("turn");
        let max = skylane_core::params::MAX_YAW_RATE_RAD_S * dt;
        assert!((f.heading() - max).abs() < 1e-9);
        let p2 = f.pose();
        assert!((p2.yaw - max).abs() < 1e-3, "{p2:?}");
        f.land().expect("land");
        assert!(!f.link().state().armed);
        stop.store(true, Ordering::Relaxed);
        let sum = server.join().expect("server").expect("serve");
        // One position target per step (four steps and the turn).
        assert!(sum.setpoints.0 >= 5, "{sum:?}");
    }
}
