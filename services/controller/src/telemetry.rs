//! Telemetry from the drone over Zenoh: one [`TelemetrySample`] per step on
//! [`keys::telemetry`], and a liveliness token on [`keys::drone_alive`].
//!
//! ## Never block the controller, never lose a sample silently
//! The control loop only pushes a sample into a bounded in-order buffer
//! ([`TelemetryConfig::buffer_capacity`]) and goes on; a sender thread owns the Zenoh
//! session and drains the buffer in order. A sample leaves the buffer only once it was put
//! while a subscriber matched the key (the publisher's *matching status*). While Zenoh is
//! unreachable (no ground peer, link down, telemetry service restarting) nothing matches,
//! so samples wait in the buffer and go out in order when a subscriber appears again. When
//! the buffer is full the oldest sample is dropped and counted; the ground sees the gap in
//! `seq` (sequence numbers have no gaps at the sender), never a silent absence.
//!
//! ## What the ground missed, put again
//! Zenoh is reliable hop by hop only: a sample the router took and then lost (its routes
//! being recomputed while other sessions come and go) is lost although the drone saw it
//! put. So a sample that was sent is kept a while longer ([`RESEND_WINDOW`] samples), and
//! the sender subscribes to its own `keys::telemetry_resend`: when the telemetry service
//! sees a gap in a flight's sequence numbers it asks for the missing ones
//! ([`ResendRequest`]), and the sender queues again what it still holds, behind the
//! samples waiting (at most [`MAX_RESEND_SAMPLES`] per request, and never past the
//! buffer's capacity: fresh samples come first). Only the telemetry service may put on
//! that key (the router's access control); a request that does not parse is logged and
//! ignored.
//!
//! ## The flight's last samples
//! A gap shows only when a later sample arrives, so a sample lost after the newest one the
//! ground has (the flight's last ones) would never be asked for. So when the link closes and
//! the buffer has drained, the sender asks the telemetry service what it lacks of the
//! flight (`skylane_zenoh::receipt::ask`); the answer is a
//! [`ResendRequest`] ending in the open range past the ground's newest sample, and the
//! sender puts again what it holds of it, then asks again, at most [`MAX_RECEIPT_ROUNDS`]
//! times, each waiting at most [`RECEIPT_TIMEOUT`], and within the linger. An answer asking for nothing the sender holds confirms the
//! flight ([`TelemetryStats::confirmed`]); no answer (no telemetry service, or the router
//! refuses) ends the link as before.
//!
//! ## QoS
//! Zenoh's default congestion control for data is `Drop`: when the transmission queue of a
//! slow link is full, Zenoh drops the message (large ones first). Telemetry uses
//! `CongestionControl::Block` instead (put waits for queue space) with reliability
//! `Reliable` (Zenoh's default for publishers, carried over TCP). Blocking is safe here
//! because only the sender thread blocks, never the control loop, and the bounded buffer
//! absorbs the back-pressure. Priority is `Data` (the default), below control traffic.
//!
//! ## Never wait on the network holding the buffer
//! The sender takes the buffer's lock only to look at its front and to pop what was sent;
//! the matching status, the put and the session's start all happen with the lock released,
//! so the control loop's `publish` never waits behind the network.
//!
//! ## Closing
//! [`TelemetryLink::close`] waits up to its linger for the buffer to drain (the flight's
//! last sample included) and reports what was left undelivered; the controller closes the
//! link that way whether the flight ended well or in an error. A sender stuck in Zenoh
//! (a client waiting for its router) does not hold the process past the linger.
//!
//! ## Zenoh configuration
//! Whatever the process's settings say (`skylane_zenoh::ZenohSettings`): on a drone, a peer
//! with no listener connected to the fleet's router over mutual TLS, retrying in the
//! background for ever (`fleet-config/zenoh/drone.json5`).

use skylane_core::keys;
use skylane_core::wire::{ResendRequest, TelemetrySample, MAX_RESEND_SAMPLES};
use skylane_zenoh::receipt::{MAX_RECEIPT_ROUNDS, RECEIPT_TIMEOUT};
use std::collections::VecDeque;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};
use zenoh::Wait;

/// Default capacity of the telemetry buffer, samples: 2,000 s of flight at 4 steps/s.
pub const DEFAULT_BUFFER_CAPACITY: usize = 8_000;
/// Samples kept after they were sent, for the ground's resend requests: 600 s of flight at
/// 4 steps/s (a sample is well under 1 KiB).
pub const RESEND_WINDOW: usize = 2_400;
/// Default ground endpoint the drone connects to (no config file, no endpoint given).
pub const DEFAULT_CONNECT: &str = "tcp/127.0.0.1:7447";
/// Wait between two attempts to open the Zenoh session.
pub const SESSION_RETRY: Duration = Duration::from_millis(500);
/// Longest the sender sleeps before re-checking the matching status on its own (a matching
/// listener wakes it at once; this only bounds a missed wake-up).
pub const MATCH_RECHECK: Duration = Duration::from_millis(500);
/// Default time [`TelemetryLink::close`] waits for the buffer to drain and the receipt.
pub const DEFAULT_CLOSE_LINGER: Duration = Duration::from_secs(3);
/// How long [`TelemetryLink::close`] waits beyond its linger for the sender to finish (a
/// put under way, the session closing) before it leaves it behind.
pub const CLOSE_GRACE: Duration = Duration::from_secs(2);

/// Where and how telemetry goes.
#[derive(Debug, Clone)]
pub struct TelemetryConfig {
    /// The Zenoh session's configuration.
    pub zenoh: zenoh::Config,
    /// Samples buffered while they cannot be sent; the oldest is dropped beyond this.
    pub buffer_capacity: usize,
}

impl TelemetryConfig {
    /// Telemetry over `zenoh` with the default buffer.
    pub fn new(zenoh: zenoh::Config) -> Self {
        Self {
            zenoh,
            buffer_capacity: DEFAULT_BUFFER_CAPACITY,
        }
    }
}

/// Counters of the telemetry link.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct TelemetryStats {
    /// Samples handed to Zenoh while a subscriber matched.
    pub sent: u64,
    /// Samples dropped because the buffer was full (the oldest go first).
    pub dropped: u64,
    /// Samples still buffered.
    pub queued: u64,
    /// Whether a subscriber matched at the last check.
    pub matched: bool,
    /// Camera thumbnails handed to Zenoh.
    pub thumbnails_sent: u64,
    /// Samples queued again because the ground asked for them (not counted in `sent`).
    pub resent: u64,
    /// Whether, at close, the telemetry service answered that it has every sample of the
    /// flight this link sent (see the module's "The flight's last samples").
    pub confirmed: bool,
}

/// One sample waiting to be put.
#[derive(Debug, Clone)]
struct Queued {
    /// The link's own number, to recognise the buffer's front after a put.
    id: u64,
    /// Its flight and sequence number; `None` for a sample put again on request (already
    /// kept in the sent window).
    origin: Option<(String, u64)>,
    body: Vec<u8>,
}

#[derive(Debug)]
struct Inner {
    queue: VecDeque<Queued>,
    /// Samples sent, newest last, at most [`RESEND_WINDOW`]: (flight, seq, body).
    sent: VecDeque<(String, u64, Vec<u8>)>,
    next_id: u64,
    capacity: usize,
    stats: TelemetryStats,
    closing: Option<Instant>,
    /// Receipt queries made at close; `None` once they are over (answered, unanswered or
    /// out of rounds).
    receipt_rounds: Option<u32>,
    /// The newest camera thumbnail not yet sent (only the newest matters).
    thumbnail: Option<Vec<u8>>,
}

impl Inner {
    /// A sample was put: out of the buffer (if still at its front), into the sent window.
    fn sent_front(&mut self, id: u64) {
        // The sample may have been dropped (buffer full) while it was being put.
        if self.queue.front().is_none_or(|q| q.id != id) {
            return;
        }
        let Some(q) = self.queue.pop_front() else {
            return;
        };
        if let Some((flight, seq)) = q.origin {
            self.stats.sent += 1;
            if self.sent.len() >= RESEND_WINDOW {
                self.sent.pop_front();
            }
            self.sent.push_back((flight, seq, q.body));
        }
    }

    /// Queues again the sent samples `req` asks for (within [`MAX_RESEND_SAMPLES`] and the
    /// buffer's free room); returns how many.
    fn resend(&mut self, req: &ResendRequest) -> u64 {
        let room = self.capacity.saturating_sub(self.queue.len()) as u64;
        let limit = room.min(MAX_RESEND_SAMPLES);
        let again: Vec<Vec<u8>> = self
            .sent
            .iter()
            .filter(|(f, seq, _)| *f == req.flight_id && req.wants(*seq))
            .take(limit as usize)
            .map(|(_, _, b)| b.clone())
            .collect();
        let n = again.len() as u64;
        for body in again {
            let id = self.next_id;
            self.next_id += 1;
            self.queue.push_back(Queued {
                id,
                origin: None,
                body,
            });
        }
        self.stats.resent += n;
        n
    }
}

#[derive(Debug)]
struct Shared {
    inner: Mutex<Inner>,
    wake: Condvar,
    matched: AtomicBool,
    /// Set by the sender when it has finished (under `inner`'s lock).
    finished: Mutex<bool>,
    finished_cv: Condvar,
}

impl Shared {
    fn lock(&self) -> MutexGuard<'_, Inner> {
        self.inner.lock().unwrap_or_else(|p| p.into_inner())
    }
    /// Wakes the sender. Taking the lock first means a wake-up cannot fall between the
    /// sender's last look and its wait.
    fn notify(&self) {
        drop(self.lock());
        self.wake.notify_all();
    }
    fn set_finished(&self) {
        *self.finished.lock().unwrap_or_else(|p| p.into_inner()) = true;
        self.finished_cv.notify_all();
    }
    /// Waits until the sender finished or `until`; true when it did.
    fn wait_finished(&self, until: Instant) -> bool {
        let mut g = self.finished.lock().unwrap_or_else(|p| p.into_inner());
        while !*g {
            let left = until.saturating_duration_since(Instant::now());
            if left.is_zero() {
                return false;
            }
            g = self
                .finished_cv
                .wait_timeout(g, left)
                .map(|(g, _)| g)
                .unwrap_or_else(|p| p.into_inner().0);
        }
        true
    }
}

/// The drone's telemetry link: a bounded in-order buffer and a sender thread.
#[derive(Debug)]
pub struct TelemetryLink {
    shared: Arc<Shared>,
    thread: Option<JoinHandle<()>>,
}

impl TelemetryLink {
    /// Starts the link for drone `drone_id`. Never fails: Zenoh errors are logged and
    /// retried by the sender thread while samples wait in the buffer.
    pub fn start(drone_id: &str, cfg: TelemetryConfig) -> Self {
        let shared = Arc::new(Shared {
            inner: Mutex::new(Inner {
                queue: VecDeque::new(),
                sent: VecDeque::new(),
                next_id: 0,
                capacity: cfg.buffer_capacity.max(1),
                stats: TelemetryStats::default(),
                closing: None,
                receipt_rounds: Some(0),
                thumbnail: None,
            }),
            wake: Condvar::new(),
            matched: AtomicBool::new(false),
            finished: Mutex::new(false),
            finished_cv: Condvar::new(),
        });
        let s = shared.clone();
        let id = drone_id.to_string();
        let thread = std::thread::Builder::new()
            .name("telemetry".into())
            .spawn(move || {
                sender(&s, &id, &cfg);
                s.set_finished();
            })
            .map_err(|e| tracing::error!(error = %e, "telemetry thread did not start"))
            .ok();
        Self { shared, thread }
    }

    /// Queues a sample; never blocks on the network.
    pub fn publish(&self, sample: &TelemetrySample) {
        let body = match serde_json::to_vec(sample) {
            Ok(b) => b,
            Err(e) => {
                tracing::error!(error = %e, "telemetry sample not serialisable");
                return;
            }
        };
        let mut g = self.shared.lock();
        if g.queue.len() >= g.capacity {
            // A sample put again on request was already delivered once: not a loss.
            if g.queue.pop_front().is_some_and(|q| q.origin.is_some()) {
                g.stats.dropped += 1;
            }
        }
        let id = g.next_id;
        g.next_id += 1;
        g.queue.push_back(Queued {
            id,
            origin: Some((sample.flight_id.clone(), sample.seq)),
            body,
        });
        drop(g);
        self.shared.notify();
    }

    /// A handle that hands camera thumbnails (JPEG) to this link, from any thread.
    pub fn thumbnail_slot(&self) -> ThumbnailSlot {
        ThumbnailSlot(self.shared.clone())
    }

    /// The counters now.
    pub fn stats(&self) -> TelemetryStats {
        let g = self.shared.lock();
        TelemetryStats {
            queued: g.queue.len() as u64,
            matched: self.shared.matched.load(Ordering::Relaxed),
            ..g.stats
        }
    }

    /// Waits up to `linger` for the buffer to drain, then stops the sender (undeclaring the
    /// liveliness token). Returns the final counters; `queued` is what was left undelivered.
    pub fn close(mut self, linger: Duration) -> TelemetryStats {
        self.stop(linger);
        let st = self.stats();
        if st.queued > 0 {
            tracing::warn!(
                undelivered = st.queued,
                sent = st.sent,
                "telemetry: samples left undelivered at close (the ground sees them missing)"
            );
        }
        st
    }

    fn stop(&mut self, linger: Duration) {
        let until = Instant::now() + linger;
        self.shared.lock().closing = Some(until);
        self.shared.notify();
        if let Some(t) = self.thread.take() {
            if self.shared.wait_finished(until + CLOSE_GRACE) {
                let _ = t.join();
            } else {
                tracing::warn!("telemetry sender still busy in Zenoh at close: leaving it");
            }
        }
    }
}

impl Drop for TelemetryLink {
    fn drop(&mut self) {
        if self.thread.is_some() {
            self.stop(Duration::ZERO);
        }
    }
}

/// Hands camera thumbnails to a [`TelemetryLink`]: the newest replaces one not yet sent.
/// Thumbnails go out on `keys::thumbnail(id)` with congestion control `Drop` (a slow link
/// loses thumbnails, never telemetry) and are not buffered while nobody listens.
#[derive(Debug, Clone)]
pub struct ThumbnailSlot(Arc<Shared>);

impl ThumbnailSlot {
    /// Queues a JPEG; never blocks on the network.
    pub fn publish(&self, jpeg: Vec<u8>) {
        self.0.lock().thumbnail = Some(jpeg);
        self.0.notify();
    }
}

/// Whether the sender should stop: closing, and either drained with the receipt queries
/// over, or past the linger.
fn should_stop(g: &Inner) -> bool {
    g.closing.is_some_and(|until| {
        (g.queue.is_empty() && g.receipt_rounds.is_none()) || Instant::now() >= until
    })
}

/// Whether it is time for a receipt query: closing, drained, rounds left, before the
/// linger. Returns the flight to ask about (the newest sent) and how long to wait.
fn receipt_due(g: &mut Inner) -> Option<(String, Duration)> {
    let until = g.closing?;
    if !g.queue.is_empty() {
        return None;
    }
    let rounds = g.receipt_rounds?;
    let left = until.saturating_duration_since(Instant::now());
    let flight = g.sent.back().map(|(f, _, _)| f.clone());
    match flight {
        Some(f) if rounds < MAX_RECEIPT_ROUNDS && !left.is_zero() => {
            g.receipt_rounds = Some(rounds + 1);
            Some((f, left.min(RECEIPT_TIMEOUT)))
        }
        _ => {
            g.receipt_rounds = None;
            None
        }
    }
}

/// Asks the telemetry service what it lacks of `flight` and queues again what this link
/// holds of it; ends the receipt queries when the answer asks for nothing held, or when
/// there is no answer.
fn ask_receipt(
    session: &zenoh::Session,
    shared: &Shared,
    drone_id: &str,
    flight: &str,
    wait: Duration,
) {
    let answer = skylane_zenoh::receipt::ask(session, drone_id, flight, wait);
    let mut g = shared.lock();
    match answer {
        Some(req) => {
            let n = g.resend(&req);
            if n == 0 {
                g.stats.confirmed = true;
                g.receipt_rounds = None;
            } else {
                tracing::info!(
                    flight,
                    samples = n,
                    "telemetry: the ground lacked the flight's last samples; putting them again"
                );
            }
        }
        None => {
            tracing::debug!(flight, "telemetry: no receipt from the ground");
            g.receipt_rounds = None;
        }
    }
}

fn sender(shared: &Arc<Shared>, drone_id: &str, cfg: &TelemetryConfig) {
    let key = keys::telemetry(drone_id);
    // Open the session, retrying; samples keep buffering meanwhile.
    let session = loop {
        match zenoh::open(cfg.zenoh.clone()).wait() {
            Ok(s) => break s,
            Err(e) => {
                tracing::warn!(error = %e, "Zenoh session did not open; retrying");
                let g = shared.lock();
                if should_stop(&g) {
                    return;
                }
                let _ = shared.wake.wait_timeout(g, SESSION_RETRY);
            }
        }
    };
    let publisher = match session
        .declare_publisher(key.clone())
        .congestion_control(zenoh::qos::CongestionControl::Block)
        .priority(zenoh::qos::Priority::Data)
        .encoding(zenoh::bytes::Encoding::APPLICATION_JSON)
        .wait()
    {
        Ok(p) => p,
        Err(e) => {
            tracing::error!(error = %e, "telemetry publisher not declared");
            return;
        }
    };
    let thumbnails = session
        .declare_publisher(keys::thumbnail(drone_id))
        .congestion_control(zenoh::qos::CongestionControl::Drop)
        .priority(zenoh::qos::Priority::DataLow)
        .encoding(zenoh::bytes::Encoding::IMAGE_JPEG)
        .wait()
        .map_err(|e| tracing::warn!(error = %e, "thumbnail publisher not declared"))
        .ok();
    let _token = session
        .liveliness()
        .declare_token(keys::drone_alive(drone_id))
        .wait()
        .map_err(|e| tracing::warn!(error = %e, "liveliness token not declared"))
        .ok();
    let s2 = shared.clone();
    let _listener = publisher
        .matching_listener()
        .callback(move |st| {
            s2.matched.store(st.matching(), Ordering::Relaxed);
            s2.notify();
        })
        .wait()
        .map_err(|e| tracing::warn!(error = %e, "matching listener not declared"))
        .ok();
    let s3 = shared.clone();
    let _resend = session
        .declare_subscriber(keys::telemetry_resend(drone_id))
        .callback(move |sample| {
            // Refuse a flood before copying it out of the transport.
            let parsed = ResendRequest::check_size(sample.payload().len())
                .and_then(|()| ResendRequest::parse(&sample.payload().to_bytes()));
            match parsed {
                Ok(req) => {
                    let n = s3.lock().resend(&req);
                    tracing::info!(flight = %req.flight_id, samples = n, "telemetry: the ground asked for missing samples");
                    if n > 0 {
                        s3.notify();
                    }
                }
                Err(e) => tracing::warn!("telemetry: resend request ignored: {e}"),
            }
        })
        .wait()
        .map_err(|e| tracing::warn!(error = %e, "resend subscriber not declared"))
        .ok();
    tracing::info!(%key, "telemetry link up");
    loop {
        // Look at the buffer under the lock; do everything else without it.
        let (front, thumb, receipt) = {
            let mut g = shared.lock();
            let receipt = receipt_due(&mut g);
            if receipt.is_none() && should_stop(&g) {
                break;
            }
            let thumb = if receipt.is_none() {
                g.thumbnail.take()
            } else {
                None
            };
            (g.queue.front().cloned(), thumb, receipt)
        };
        if let Some((flight, wait)) = receipt {
            ask_receipt(&session, shared, drone_id, &flight, wait);
            continue;
        }
        if let Some(jpeg) = thumb {
            if let Some(p) = &thumbnails {
                match p.put(jpeg).wait() {
                    Ok(()) => shared.lock().stats.thumbnails_sent += 1,
                    Err(e) => tracing::debug!(error = %e, "thumbnail put failed"),
                }
            }
            continue;
        }
        let matched = shared.matched.load(Ordering::Relaxed);
        match front {
            Some(q) if matched => match publisher.put(q.body).wait() {
                Ok(()) => shared.lock().sent_front(q.id),
                Err(e) => {
                    tracing::warn!(error = %e, "telemetry put failed; keeping the sample");
                    let g = shared.lock();
                    let _ = shared.wake.wait_timeout(g, SESSION_RETRY);
                }
            },
            _ => {
                if front.is_some() {
                    // Samples wait and nobody listens: ask Zenoh (a listener's wake-up may
                    // have been missed), without the lock.
                    let m = publisher
                        .matching_status()
                        .wait()
                        .map(|m| m.matching())
                        .unwrap_or(false);
                    shared.matched.store(m, Ordering::Relaxed);
                    if m {
                        continue;
                    }
                }
                // Sleep until a sample, a match or close.
                let g = shared.lock();
                if should_stop(&g) {
                    break;
                }
                let idle = g.thumbnail.is_none()
                    && (g.queue.is_empty() || !shared.matched.load(Ordering::Relaxed));
                if idle {
                    let _ = shared.wake.wait_timeout(g, MATCH_RECHECK);
                }
            }
        }
    }
    let _ = session.close().wait();
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample(seq: u64) -> TelemetrySample {
        TelemetrySample {
            format_version: skylane_core::wire::TELEMETRY_VERSION,
            drone_id: "d".into(),
            flight_id: "f".into(),
            route: "r".into(),
            seq,
            time_s: 0.0,
            pose: skylane_core::Pose::new(0.0, 0.0, 5.0, 0.0),
            last_command_rad: None,
            model_sha256: None,
            model_version: None,
            model_status: Default::default(),
            state: skylane_core::wire::FlightState::Flying,
            outcome: None,
        }
    }

    #[test]
    fn the_window_keeps_what_was_sent_and_resends_only_what_is_asked() {
        let mut g = Inner {
            queue: VecDeque::new(),
            sent: VecDeque::new(),
            next_id: 0,
            capacity: 4,
            stats: TelemetryStats::default(),
            closing: None,
            receipt_rounds: Some(0),
            thumbnail: None,
        };
        for seq in 0..(RESEND_WINDOW as u64 + 3) {
            g.queue.push_back(Queued {
                id: seq,
                origin: Some(("f".into(), seq)),
                body: seq.to_string().into_bytes(),
            });
            g.sent_front(seq);
        }
        g.next_id = RESEND_WINDOW as u64 + 3;
        assert_eq!(g.sent.len(), RESEND_WINDOW, "the window is bounded");
        assert_eq!(g.stats.sent, RESEND_WINDOW as u64 + 3);
        let ask = |flight: &str, ranges: Vec<[u64; 2]>| ResendRequest {
            format_version: skylane_core::wire::RESEND_VERSION,
            flight_id: flight.into(),
            ranges,
        };
        // The oldest left the window; another flight's numbers are not this one's.
        assert_eq!(g.resend(&ask("f", vec![[0, 3]])), 0);
        assert_eq!(g.resend(&ask("g", vec![[10, 20]])), 0);
        assert_eq!(g.resend(&ask("f", vec![[10, 12], [20, 21]])), 3);
        let again: Vec<&[u8]> = g.queue.iter().map(|q| q.body.as_slice()).collect();
        assert_eq!(again, [b"10".as_slice(), b"11", b"20"]);
        // Never past the buffer's room; resent samples sent are not counted as sent again,
        // nor kept twice.
        assert_eq!(g.resend(&ask("f", vec![[30, 40]])), 1);
        assert_eq!(g.stats.resent, 4);
        while let Some(id) = g.queue.front().map(|q| q.id) {
            g.sent_front(id);
        }
        assert_eq!(g.stats.sent, RESEND_WINDOW as u64 + 3);
        assert_eq!(g.sent.len(), RESEND_WINDOW);
    }

    /// A ground session listening on a free loopback port, and that endpoint.
    fn ground_session() -> (zenoh::Session, String) {
        let port = std::net::TcpListener::bind("127.0.0.1:0")
            .and_then(|l| l.local_addr())
            .expect("free port")
            .port();
        let endpoint = format!("tcp/127.0.0.1:{port}");
        let ground = zenoh::open(
            skylane_zenoh::ZenohSettings {
                listen: vec![endpoint.clone()],
                ..Default::default()
            }
            .build()
            .expect("config"),
        )
        .wait()
        .expect("ground session");
        (ground, endpoint)
    }

    /// A link for drone "d" connecting to `endpoint`.
    fn link_to(endpoint: String) -> TelemetryLink {
        TelemetryLink::start(
            "d",
            TelemetryConfig::new(
                skylane_zenoh::ZenohSettings::connecting_to(&[endpoint])
                    .build()
                    .expect("config"),
            ),
        )
    }

    #[test]
    fn a_resend_request_over_zenoh_brings_the_samples_again() {
        let (ground, endpoint) = ground_session();
        let (tx, rx) = std::sync::mpsc::channel::<u64>();
        let _sub = ground
            .declare_subscriber(keys::telemetry("d"))
            .callback(move |s| {
                let v: serde_json::Value =
                    serde_json::from_slice(&s.payload().to_bytes()).expect("json");
                let _ = tx.send(v["seq"].as_u64().expect("seq"));
            })
            .wait()
            .expect("subscriber");
        let link = link_to(endpoint);
        for seq in 0..6 {
            link.publish(&sample(seq));
        }
        let first: Vec<u64> = (0..6)
            .map(|_| rx.recv_timeout(Duration::from_secs(20)).expect("sample"))
            .collect();
        assert_eq!(first, [0, 1, 2, 3, 4, 5]);
        // Garbage and another flight's request bring nothing; the ground's request for 1, 2
        // and 5 brings those. The drone's subscriber may not have reached the ground yet:
        // ask again until the answer comes (bounded).
        let resend = keys::telemetry_resend("d");
        ground.put(resend.as_str(), "not json").wait().expect("put");
        let other = ResendRequest {
            format_version: skylane_core::wire::RESEND_VERSION,
            flight_id: "another".into(),
            ranges: vec![[0, 6]],
        };
        let req = ResendRequest {
            flight_id: "f".into(),
            ranges: vec![[1, 3], [5, 6]],
            ..other.clone()
        };
        let mut again = Vec::new();
        for _ in 0..20 {
            ground
                .put(resend.as_str(), serde_json::to_vec(&other).expect("json"))
                .wait()
                .expect("put");
            ground
                .put(resend.as_str(), serde_json::to_vec(&req).expect("json"))
                .wait()
                .expect("put");
            if let Ok(seq) = rx.recv_timeout(Duration::from_millis(500)) {
                again.push(seq);
                break;
            }
        }
        while let Ok(seq) = rx.recv_timeout(Duration::from_millis(500)) {
            again.push(seq);
        }
        assert!(!again.is_empty(), "no sample came again");
        assert_eq!(again.len() % 3, 0, "{again:?}");
        for (i, seq) in again.iter().enumerate() {
            assert_eq!(*seq, [1, 2, 5][i % 3], "{again:?}");
        }
        let st = link.close(Duration::from_secs(2));
        assert_eq!((st.sent, st.resent, st.queued), (6, again.len() as u64, 0));
        // Nobody answers receipts here: the link ends unconfirmed.
        assert!(!st.confirmed);
    }

    #[test]
    fn the_flights_last_samples_the_ground_lacks_come_again_at_close() {
        let (ground, endpoint) = ground_session();
        // The ground "loses" the first arrival of seqs 4 and 5 (the flight's last two) and
        // keeps what it takes; its receipt answers from what it kept.
        let kept = Arc::new(Mutex::new(Vec::<u64>::new()));
        let arrivals = Arc::new(Mutex::new(Vec::<u64>::new()));
        let (k, a) = (kept.clone(), arrivals.clone());
        let _sub = ground
            .declare_subscriber(keys::telemetry("d"))
            .callback(move |s| {
                let v: serde_json::Value =
                    serde_json::from_slice(&s.payload().to_bytes()).expect("json");
                let seq = v["seq"].as_u64().expect("seq");
                let mut a = a.lock().expect("arrivals");
                a.push(seq);
                if seq < 4 || a.iter().filter(|x| **x == seq).count() > 1 {
                    k.lock().expect("kept").push(seq);
                }
            })
            .wait()
            .expect("subscriber");
        let k = kept.clone();
        let asked = Arc::new(std::sync::atomic::AtomicU32::new(0));
        let n = asked.clone();
        let _receipts = ground
            .declare_queryable(keys::telemetry_receipt("d"))
            .callback(move |q| {
                let body = q
                    .payload()
                    .map(|p| p.to_bytes().into_owned())
                    .unwrap_or_default();
                let Ok(rq) = skylane_core::wire::ReceiptQuery::parse(&body) else {
                    return;
                };
                n.fetch_add(1, Ordering::Relaxed);
                let next = k.lock().expect("kept").iter().max().map_or(0, |m| m + 1);
                let answer = ResendRequest::receipt(&rq.flight_id, &[], next);
                let _ = q
                    .reply(
                        q.key_expr().clone(),
                        serde_json::to_vec(&answer).expect("json"),
                    )
                    .wait();
            })
            .wait()
            .expect("queryable");
        let link = link_to(endpoint);
        for seq in 0..6 {
            link.publish(&sample(seq));
        }
        let st = link.close(Duration::from_secs(10));
        assert!(st.confirmed, "{st:?}");
        assert_eq!((st.sent, st.resent, st.queued), (6, 2, 0));
        // Two receipts: one answered by putting 4 and 5 again, one confirming.
        assert_eq!(asked.load(Ordering::Relaxed), 2);
        let mut got = kept.lock().expect("kept").clone();
        got.sort_unstable();
        assert_eq!(got, [0, 1, 2, 3, 4, 5]);
    }

    #[test]
    fn publish_never_waits_and_close_reports_what_was_left() {
        // A peer that connects nowhere: nobody ever matches.
        let zenoh = skylane_zenoh::ZenohSettings::default()
            .build()
            .expect("config");
        let link = TelemetryLink::start(
            "d",
            TelemetryConfig {
                zenoh,
                buffer_capacity: 5,
            },
        );
        let t0 = Instant::now();
        for seq in 0..8 {
            link.publish(&sample(seq));
        }
        assert!(
            t0.elapsed() < Duration::from_millis(200),
            "publish is a push"
        );
        let st = link.close(Duration::from_millis(300));
        assert_eq!((st.sent, st.dropped, st.queued), (0, 3, 5), "{st:?}");
    }
}
