//! The MAVLink link to the autopilot: the connection, a reader thread that keeps the
//! vehicle's latest state, our own 1 Hz HEARTBEAT, the command protocol (COMMAND_LONG
//! answered by COMMAND_ACK, resent with `confirmation` incremented) and the link's health.

use crate::defaults;
use crate::AutopilotError;
use mavlink::dialects::ardupilotmega as ap;
use mavlink::{MavConnection, MavHeader};
use std::collections::VecDeque;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Condvar, Mutex, MutexGuard, RwLock};
use std::time::{Duration, Instant};

/// A MAVLink endpoint in the `mavlink` crate's address syntax (`tcpout:`, `tcpin:`,
/// `udpin:`, `udpout:`, `serial:`), parsed from skylane's (`mavlink:` prefix optional,
/// `tcp:HOST:PORT` for `tcpout:`).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Endpoint(String);

impl Endpoint {
    /// The address as the `mavlink` crate takes it.
    pub fn address(&self) -> &str {
        &self.0
    }

    /// Whether the link is an outgoing TCP connection, the one kind that is opened again
    /// when the peer closes it (UDP has no connection; a serial device stays open; a
    /// `tcpin:` listener waits for its client).
    pub fn is_tcp_out(&self) -> bool {
        self.0.starts_with("tcpout:")
    }

    /// Whether the link can carry MAVLink 2 signing (every MAVLink 2 link can; a serial
    /// link to a MAVLink 1-only radio cannot, which the operator knows and says).
    pub fn is_serial(&self) -> bool {
        self.0.starts_with("serial:")
    }
}

impl std::fmt::Display for Endpoint {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::str::FromStr for Endpoint {
    type Err = AutopilotError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let bad = || AutopilotError::Endpoint(s.to_string());
        let rest = s.strip_prefix("mavlink:").unwrap_or(s);
        let (kind, addr) = rest.split_once(':').ok_or_else(bad)?;
        let kind = match kind {
            "tcp" | "tcpout" => "tcpout",
            "tcpin" | "udpin" | "udpout" | "serial" => kind,
            _ => return Err(bad()),
        };
        // HOST:PORT (or DEVICE:BAUD): the last field a number.
        let (host, num) = addr.rsplit_once(':').ok_or_else(bad)?;
        if host.is_empty() || num.parse::<u32>().is_err() {
            return Err(bad());
        }
        Ok(Self(format!("{kind}:{addr}")))
    }
}

/// How the link is opened.
#[derive(Debug, Clone, Default)]
pub struct LinkConfig {
    /// MAVLink 2 signing key (32 bytes): our messages are signed and the autopilot's must
    /// be; `None`: unsigned.
    pub signing_key: Option<[u8; 32]>,
}

/// Parses a 32-byte signing key from 64 hex digits.
pub fn parse_signing_key(hex_key: &str) -> Result<[u8; 32], AutopilotError> {
    let bytes = hex::decode(hex_key.trim())
        .map_err(|e| AutopilotError::SigningKey(format!("not hex: {e}")))?;
    bytes
        .try_into()
        .map_err(|b: Vec<u8>| AutopilotError::SigningKey(format!("{} bytes, want 32", b.len())))
}

/// A COMMAND_ACK as received.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Ack {
    /// The command it answers.
    pub command: ap::MavCmd,
    /// Its result.
    pub result: ap::MavResult,
    /// When it arrived.
    pub at: Instant,
}

/// A position estimate as received.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Local {
    /// North, east, down, metres.
    pub ned: [f64; 3],
    /// Velocity north, east, down, m/s.
    pub vel: [f64; 3],
    /// When it arrived.
    pub at: Instant,
}

/// GLOBAL_POSITION_INT as received.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Global {
    /// Latitude, 1e-7 degrees.
    pub lat_e7: i32,
    /// Longitude, 1e-7 degrees.
    pub lon_e7: i32,
    /// Altitude above sea level, millimetres.
    pub alt_mm: i32,
    /// Heading, centidegrees.
    pub hdg_cdeg: u16,
    /// When it arrived.
    pub at: Instant,
}

/// The vehicle as the link last heard it.
#[derive(Debug, Default, Clone)]
pub struct LinkState {
    /// The autopilot's system and component id (from its HEARTBEAT).
    pub target: Option<(u8, u8)>,
    /// Its last HEARTBEAT.
    pub last_heartbeat: Option<Instant>,
    /// Its custom mode (ArduCopter: 4 GUIDED, 9 LAND).
    pub custom_mode: u32,
    /// Armed (`MAV_MODE_FLAG_SAFETY_ARMED`).
    pub armed: bool,
    /// HEARTBEATs received.
    pub heartbeats: u64,
    /// The last LOCAL_POSITION_NED.
    pub local: Option<Local>,
    /// The last ATTITUDE's yaw, radians, and when it arrived.
    pub yaw: Option<(f64, Instant)>,
    /// The last GLOBAL_POSITION_INT.
    pub global: Option<Global>,
    /// COMMAND_ACKs not yet taken by a waiting command.
    pub acks: VecDeque<Ack>,
    /// The autopilot's recent STATUSTEXTs, oldest first.
    pub statustext: VecDeque<String>,
    /// Messages that could not be parsed (unknown ids, bad CRC, unsigned with signing on).
    pub rejected: u64,
    /// Times the connection was opened again after the peer closed it (TCP).
    pub reconnects: u64,
}

impl LinkState {
    /// The newest STATUSTEXT, or "".
    pub fn last_text(&self) -> &str {
        self.statustext.back().map_or("", String::as_str)
    }
}

struct Shared {
    /// The connection in use: replaced when a closed TCP connection is opened again.
    conn: RwLock<Arc<Conn>>,
    state: Mutex<LinkState>,
    changed: Condvar,
    stop: AtomicBool,
}

impl Shared {
    fn lock(&self) -> MutexGuard<'_, LinkState> {
        self.state.lock().unwrap_or_else(|p| p.into_inner())
    }

    fn conn(&self) -> Arc<Conn> {
        self.conn.read().unwrap_or_else(|p| p.into_inner()).clone()
    }
}

/// A cheap handle that says whether the link is healthy, for the controller's failsafe.
#[derive(Clone)]
pub struct LinkMonitor {
    shared: Arc<Shared>,
    lost_after: Duration,
}

impl std::fmt::Debug for LinkMonitor {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("LinkMonitor")
            .field("lost_after", &self.lost_after)
            .finish_non_exhaustive()
    }
}

impl LinkMonitor {
    /// `Some(why)` while the link is lost: no HEARTBEAT from the autopilot within the limit.
    pub fn fault(&self) -> Option<String> {
        let st = self.shared.lock();
        match st.last_heartbeat {
            None => Some("autopilot link lost: no HEARTBEAT yet".into()),
            Some(t) if t.elapsed() > self.lost_after => Some(format!(
                "autopilot link lost: no HEARTBEAT for {:.1} s",
                t.elapsed().as_secs_f64()
            )),
            Some(_) => None,
        }
    }
}

type Conn = mavlink::Connection<ap::MavMessage>;

/// The link: a connection, its reader and heartbeat threads, the vehicle's state.
pub struct Link {
    endpoint: Endpoint,
    shared: Arc<Shared>,
    threads: Vec<std::thread::JoinHandle<()>>,
    lost_after: Duration,
}

impl std::fmt::Debug for Link {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Link")
            .field("endpoint", &self.endpoint)
            .finish_non_exhaustive()
    }
}

fn header() -> MavHeader {
    MavHeader {
        system_id: u32::from(defaults::OUR_SYSTEM_ID),
        component_id: defaults::OUR_COMPONENT_ID,
        sequence: 0,
    }
}

fn our_heartbeat() -> ap::MavMessage {
    ap::MavMessage::HEARTBEAT(ap::HEARTBEAT_DATA {
        custom_mode: 0,
        mavtype: ap::MavType::MAV_TYPE_ONBOARD_CONTROLLER,
        autopilot: ap::MavAutopilot::MAV_AUTOPILOT_INVALID,
        base_mode: ap::MavModeFlag::empty(),
        system_status: ap::MavState::MAV_STATE_ACTIVE,
        mavlink_version: 3,
    })
}

/// Takes in one message from the autopilot.
fn absorb(st: &mut LinkState, h: &MavHeader, msg: &ap::MavMessage, now: Instant) {
    use ap::MavMessage as M;
    match msg {
        M::HEARTBEAT(hb) => {
            // Only an autopilot's heartbeat counts (not a ground station's, nor our own
            // echoed by a router).
            if hb.autopilot == ap::MavAutopilot::MAV_AUTOPILOT_INVALID
                || hb.mavtype == ap::MavType::MAV_TYPE_GCS
                || hb.mavtype == ap::MavType::MAV_TYPE_ONBOARD_CONTROLLER
            {
                return;
            }
            st.target = Some((h.system_id.min(255) as u8, h.component_id));
            st.last_heartbeat = Some(now);
            st.custom_mode = hb.custom_mode;
            st.armed = hb
                .base_mode
                .contains(ap::MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED);
            st.heartbeats += 1;
        }
        M::LOCAL_POSITION_NED(p) => {
            let v = [p.x, p.y, p.z, p.vx, p.vy, p.vz];
            if v.iter().all(|x| x.is_finite()) {
                st.local = Some(Local {
                    ned: [f64::from(p.x), f64::from(p.y), f64::from(p.z)],
                    vel: [f64::from(p.vx), f64::from(p.vy), f64::from(p.vz)],
                    at: now,
                });
            }
        }
        M::ATTITUDE(a) if a.yaw.is_finite() => st.yaw = Some((f64::from(a.yaw), now)),
        M::GLOBAL_POSITION_INT(g) => {
            st.global = Some(Global {
                lat_e7: g.lat,
                lon_e7: g.lon,
                alt_mm: g.alt,
                hdg_cdeg: g.hdg,
                at: now,
            })
        }
        M::COMMAND_ACK(a) => {
            st.acks.push_back(Ack {
                command: a.command,
                result: a.result,
                at: now,
            });
            while st.acks.len() > 32 {
                st.acks.pop_front();
            }
        }
        M::STATUSTEXT(t) => {
            let text = t
                .text
                .to_str()
                .unwrap_or("")
                .trim_end_matches('\0')
                .to_string();
            tracing::info!(severity = ?t.severity, "autopilot: {text}");
            st.statustext.push_back(text);
            while st.statustext.len() > defaults::STATUSTEXT_KEPT {
                st.statustext.pop_front();
            }
        }
        _ => {}
    }
}

/// Opens one connection to the endpoint: MAVLink 2 out, any version in, signing if asked.
fn connect(endpoint: &Endpoint, cfg: &LinkConfig) -> std::io::Result<Conn> {
    let mut conn: Conn = mavlink::connect(endpoint.address())?;
    conn.set_protocol_version(mavlink::MavlinkVersion::V2);
    conn.set_allow_recv_any_version(true);
    if let Some(key) = cfg.signing_key {
        conn.setup_signing(Some(mavlink::SigningConfig::new(
            key,
            defaults::SIGNING_LINK_ID,
            true,
            false,
        )));
    }
    Ok(conn)
}

/// Whether a read error means the peer closed the connection (as opposed to a read that
/// timed out, or one bad message).
fn is_closed(e: &std::io::Error) -> bool {
    use std::io::ErrorKind as K;
    matches!(
        e.kind(),
        K::UnexpectedEof
            | K::ConnectionReset
            | K::ConnectionAborted
            | K::BrokenPipe
            | K::NotConnected
    )
}

/// The reader thread: every message into the link's state until the link is dropped; a
/// closed outgoing TCP connection is opened again every [`defaults::RECONNECT_WAIT`] (the
/// link-lost failsafe acts meanwhile, from the missing HEARTBEATs).
fn receive(shared: &Shared, endpoint: &Endpoint, cfg: &LinkConfig) {
    let mut conn = shared.conn();
    while !shared.stop.load(Ordering::Relaxed) {
        match conn.recv() {
            Ok((h, msg)) => {
                let mut st = shared.lock();
                absorb(&mut st, &h, &msg, Instant::now());
                drop(st);
                shared.changed.notify_all();
            }
            Err(mavlink::error::MessageReadError::Io(e))
                if matches!(
                    e.kind(),
                    std::io::ErrorKind::WouldBlock
                        | std::io::ErrorKind::TimedOut
                        | std::io::ErrorKind::Interrupted
                ) => {}
            Err(mavlink::error::MessageReadError::Io(e))
                if is_closed(&e) && endpoint.is_tcp_out() =>
            {
                tracing::warn!(%endpoint, error = %e, "autopilot link closed; opening it again");
                match reconnect(shared, endpoint, cfg) {
                    Some(c) => conn = c,
                    None => return,
                }
            }
            Err(mavlink::error::MessageReadError::Io(e)) => {
                tracing::warn!(error = %e, "autopilot link read failed");
                std::thread::sleep(defaults::READ_POLL);
            }
            Err(e) => {
                shared.lock().rejected += 1;
                tracing::debug!(error = %e, "MAVLink message rejected");
            }
        }
    }
}

/// Opens the connection again until it opens (`Some`, now the link's) or the link is
/// dropped (`None`).
fn reconnect(shared: &Shared, endpoint: &Endpoint, cfg: &LinkConfig) -> Option<Arc<Conn>> {
    let mut tries = 0u64;
    while !shared.stop.load(Ordering::Relaxed) {
        std::thread::sleep(defaults::RECONNECT_WAIT);
        tries += 1;
        match connect(endpoint, cfg) {
            Ok(c) => {
                let c = Arc::new(c);
                *shared.conn.write().unwrap_or_else(|p| p.into_inner()) = c.clone();
                shared.lock().reconnects += 1;
                tracing::info!(%endpoint, tries, "autopilot link open again");
                return Some(c);
            }
            Err(e) => tracing::debug!(%endpoint, error = %e, tries, "autopilot link still closed"),
        }
    }
    None
}

impl Link {
    /// Opens the link and starts its threads. Does not wait for the autopilot: see
    /// [`Link::wait_heartbeat`].
    pub fn open(endpoint: &Endpoint, cfg: &LinkConfig) -> Result<Self, AutopilotError> {
        let conn = connect(endpoint, cfg).map_err(|source| AutopilotError::Open {
            endpoint: endpoint.to_string(),
            source,
        })?;
        let shared = Arc::new(Shared {
            conn: RwLock::new(Arc::new(conn)),
            state: Mutex::new(LinkState::default()),
            changed: Condvar::new(),
            stop: AtomicBool::new(false),
        });
        let mut threads = Vec::new();
        {
            let (shared, ep, cfg) = (shared.clone(), endpoint.clone(), cfg.clone());
            threads.push(
                std::thread::Builder::new()
                    .name("mavlink-rx".into())
                    .spawn(move || receive(&shared, &ep, &cfg))
                    .map_err(|e| AutopilotError::Open {
                        endpoint: endpoint.to_string(),
                        source: e,
                    })?,
            );
        }
        {
            let shared = shared.clone();
            threads.push(
                std::thread::Builder::new()
                    .name("mavlink-heartbeat".into())
                    .spawn(move || {
                        let mut next = Instant::now();
                        while !shared.stop.load(Ordering::Relaxed) {
                            if Instant::now() >= next {
                                if let Err(e) = shared.conn().send(&header(), &our_heartbeat()) {
                                    tracing::debug!(error = %e, "HEARTBEAT not sent");
                                }
                                next += defaults::HEARTBEAT_PERIOD;
                            }
                            std::thread::sleep(Duration::from_millis(50));
                        }
                    })
                    .map_err(|e| AutopilotError::Open {
                        endpoint: endpoint.to_string(),
                        source: e,
                    })?,
            );
        }
        Ok(Self {
            endpoint: endpoint.clone(),
            shared,
            threads,
            lost_after: defaults::LINK_LOST_AFTER,
        })
    }

    /// The endpoint.
    pub fn endpoint(&self) -> &Endpoint {
        &self.endpoint
    }

    /// A copy of the vehicle's state.
    pub fn state(&self) -> LinkState {
        self.shared.lock().clone()
    }

    /// The health handle.
    pub fn monitor(&self) -> LinkMonitor {
        LinkMonitor {
            shared: self.shared.clone(),
            lost_after: self.lost_after,
        }
    }

    /// Waits until `f` answers `Some`, or the timeout.
    pub fn wait_for<T>(
        &self,
        timeout: Duration,
        mut f: impl FnMut(&LinkState) -> Option<T>,
    ) -> Option<T> {
        let deadline = Instant::now() + timeout;
        let mut st = self.shared.lock();
        loop {
            if let Some(v) = f(&st) {
                return Some(v);
            }
            let left = deadline.saturating_duration_since(Instant::now());
            if left.is_zero() {
                return None;
            }
            st = self
                .shared
                .changed
                .wait_timeout(st, left)
                .unwrap_or_else(|p| p.into_inner())
                .0;
        }
    }

    /// Waits for the autopilot's first HEARTBEAT; its system and component id.
    pub fn wait_heartbeat(&self, timeout: Duration) -> Result<(u8, u8), AutopilotError> {
        self.wait_for(timeout, |st| st.target)
            .ok_or_else(|| AutopilotError::NoHeartbeat {
                endpoint: self.endpoint.to_string(),
                seconds: timeout.as_secs_f64(),
            })
    }

    /// Sends one message.
    pub fn send(&self, what: &'static str, msg: &ap::MavMessage) -> Result<(), AutopilotError> {
        self.shared
            .conn()
            .send(&header(), msg)
            .map(|_| ())
            .map_err(|e| AutopilotError::Send {
                what,
                message: e.to_string(),
            })
    }

    fn target(&self) -> (u8, u8) {
        self.shared.lock().target.unwrap_or((1, 1))
    }

    /// Sends a COMMAND_LONG and waits for its COMMAND_ACK (resending up to
    /// [`defaults::COMMAND_ATTEMPTS`] times); the result.
    pub fn command(
        &self,
        command: ap::MavCmd,
        params: [f32; 7],
    ) -> Result<ap::MavResult, AutopilotError> {
        let (sys, comp) = self.target();
        for confirmation in 0..defaults::COMMAND_ATTEMPTS {
            let sent = Instant::now();
            self.send(
                "COMMAND_LONG",
                &ap::MavMessage::COMMAND_LONG(ap::COMMAND_LONG_DATA {
                    param1: params[0],
                    param2: params[1],
                    param3: params[2],
                    param4: params[3],
                    param5: params[4],
                    param6: params[5],
                    param7: params[6],
                    command,
                    target_system: sys,
                    target_component: comp,
                    confirmation,
                }),
            )?;
            let got = self.wait_for(defaults::ACK_TIMEOUT, |st| {
                st.acks
                    .iter()
                    .find(|a| a.command == command && a.at >= sent)
                    .map(|a| a.result)
            });
            if let Some(r) = got {
                let mut st = self.shared.lock();
                st.acks.retain(|a| !(a.command == command && a.at >= sent));
                return Ok(r);
            }
        }
        Err(AutopilotError::Refused {
            what: format!("{command:?}"),
            why: format!(
                "no COMMAND_ACK after {} attempts",
                defaults::COMMAND_ATTEMPTS
            ),
        })
    }

    /// A command that must be accepted: `Err` naming the MAV_RESULT and the autopilot's
    /// last STATUSTEXT (e.g. its pre-arm failure) otherwise.
    pub fn command_accepted(
        &self,
        what: &str,
        command: ap::MavCmd,
        params: [f32; 7],
    ) -> Result<(), AutopilotError> {
        match self.command(command, params)? {
            ap::MavResult::MAV_RESULT_ACCEPTED => Ok(()),
            r => {
                // The STATUSTEXT that explains a refusal comes with or just before the ack.
                std::thread::sleep(Duration::from_millis(100));
                let text = self.shared.lock().last_text().to_string();
                Err(AutopilotError::Refused {
                    what: what.to_string(),
                    why: if text.is_empty() {
                        format!("{r:?}")
                    } else {
                        format!("{r:?} ({text})")
                    },
                })
            }
        }
    }

    /// Sets a custom mode with MAV_CMD_DO_SET_MODE (the SET_MODE message is deprecated
    /// since 2015; ArduPilot and PX4 take both) and waits until the HEARTBEAT shows it.
    pub fn set_mode(&self, custom_mode: u32, name: &str) -> Result<(), AutopilotError> {
        let sent = Instant::now();
        self.command_accepted(
            &format!("mode {name} (MAV_CMD_DO_SET_MODE)"),
            ap::MavCmd::MAV_CMD_DO_SET_MODE,
            [
                ap::MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED.bits() as f32,
                custom_mode as f32,
                0.0,
                0.0,
                0.0,
                0.0,
                0.0,
            ],
        )?;
        self.wait_for(defaults::STATE_TIMEOUT, |st| {
            (st.custom_mode == custom_mode && st.last_heartbeat.is_some_and(|t| t >= sent))
                .then_some(())
        })
        .ok_or_else(|| AutopilotError::Refused {
            what: format!("mode {name}"),
            why: format!(
                "accepted, but the HEARTBEAT still shows mode {}",
                self.shared.lock().custom_mode
            ),
        })
    }
}

impl Drop for Link {
    fn drop(&mut self) {
        self.shared.stop.store(true, Ordering::Relaxed);
        for t in self.threads.drain(..) {
            // The reader may sit in a blocking receive on a link that no longer answers
            // (UDP, serial): it ends at its next message or read timeout; do not wait.
            if t.is_finished() {
                let _ = t.join();
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn endpoints_in_skylanes_syntax() {
        for (given, want) in [
            ("mavlink:udpin:0.0.0.0:14550", "udpin:0.0.0.0:14550"),
            ("tcp:127.0.0.1:5760", "tcpout:127.0.0.1:5760"),
            ("mavlink:tcp:127.0.0.1:5760", "tcpout:127.0.0.1:5760"),
            ("serial:/dev/ttyACM0:921600", "serial:/dev/ttyACM0:921600"),
            ("udpout:10.0.0.2:14550", "udpout:10.0.0.2:14550"),
        ] {
            let e: Endpoint = given.parse().expect(given);
            assert_eq!(e.address(), want);
        }
        for bad in [
            "",
            "tcp",
            "tcp:host",
            "ftp:a:1",
            "udpin::1",
            "serial:/dev/x:fast",
        ] {
            assert!(bad.parse::<Endpoint>().is_err(), "{bad}");
        }
    }

    #[test]
    fn signing_keys_are_32_bytes_of_hex() {
        assert!(parse_signing_key(&"ab".repeat(32)).is_ok());
        assert!(parse_signing_key("abcd").is_err());
        assert!(parse_signing_key(&"zz".repeat(32)).is_err());
    }

    #[test]
    fn only_an_autopilots_heartbeat_counts() {
        let mut st = LinkState::default();
        let now = Instant::now();
        let mut hb = match our_heartbeat() {
            ap::MavMessage::HEARTBEAT(h) => h,
            _ => unreachable!(),
        };
        let h = MavHeader {
            system_id: 1,
            component_id: 1,
            sequence: 0,
        };
        absorb(&mut st, &h, &ap::MavMessage::HEARTBEAT(hb.clone()), now);
        assert!(st.last_heartbeat.is_none());
        hb.mavtype = ap::MavType::MAV_TYPE_QUADROTOR;
        hb.autopilot = ap::MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA;
        hb.base_mode = ap::MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED;
        hb.custom_mode = defaults::COPTER_MODE_GUIDED;
        absorb(&mut st, &h, &ap::MavMessage::HEARTBEAT(hb), now);
        assert_eq!(st.target, Some((1, 1)));
        assert!(st.armed);
        assert_eq!(st.custom_mode, 4);
    }

    fn autopilot_heartbeat() -> ap::MavMessage {
        ap::MavMessage::HEARTBEAT(ap::HEARTBEAT_DATA {
            custom_mode: defaults::COPTER_MODE_GUIDED,
            mavtype: ap::MavType::MAV_TYPE_QUADROTOR,
            autopilot: ap::MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA,
            base_mode: ap::MavModeFlag::empty(),
            system_status: ap::MavState::MAV_STATE_STANDBY,
            mavlink_version: 3,
        })
    }

    #[test]
    fn a_tcp_link_the_autopilot_closes_is_opened_again() {
        // The autopilot's side: a listener that serves two connections, five HEARTBEATs
        // each, and closes each one (as a restarted autopilot or MAVLink router does).
        let listener = std::net::TcpListener::bind("127.0.0.1:0").expect("bind");
        let port = listener.local_addr().expect("addr").port();
        let server = std::thread::spawn(move || {
            let h = MavHeader {
                system_id: 1,
                component_id: 1,
                sequence: 0,
            };
            for _ in 0..2 {
                let (mut s, _) = listener.accept().expect("accept");
                for _ in 0..5 {
                    mavlink::write_versioned_msg(
                        &mut s,
                        mavlink::MavlinkVersion::V2,
                        h,
                        &autopilot_heartbeat(),
                    )
                    .expect("write");
                    std::thread::sleep(Duration::from_millis(50));
                }
            }
        });
        let ep: Endpoint = format!("tcp:127.0.0.1:{port}").parse().expect("endpoint");
        let link = Link::open(&ep, &LinkConfig::default()).expect("open");
        let back = link.wait_for(Duration::from_secs(10), |st| {
            (st.reconnects >= 1 && st.heartbeats >= 6).then_some(())
        });
        let st = link.state();
        assert!(
            back.is_some(),
            "not heard again after the close: {} reconnects, {} heartbeats",
            st.reconnects,
            st.heartbeats
        );
        server.join().expect("server");
    }
}
