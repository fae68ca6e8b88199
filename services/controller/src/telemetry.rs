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
//! ## QoS
//! Zenoh's default congestion control for data is `Drop`: when the transmission queue of a
//! slow link is full, Zenoh drops the message (large ones first). Telemetry uses
//! `CongestionControl::Block` instead (put waits for queue space) with reliability
//! `Reliable` (Zenoh's default for publishers, carried over TCP). Blocking is safe here
//! because only the sender thread blocks, never the control loop, and the bounded buffer
//! absorbs the back-pressure. Priority is `Data` (the default), below control traffic.
//!
//! ## Zenoh configuration
//! Peer mode, multicast scouting off, explicit endpoints (`tcp/127.0.0.1:<port>` on one
//! machine): the drone connects to [`TelemetryConfig::connect`] (the ground: telemetry
//! service or a `zenohd` router) and retries in the background, and listens on
//! [`TelemetryConfig::listen`] if given.

use skylane_core::keys;
use skylane_core::wire::TelemetrySample;
use std::collections::VecDeque;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};
use zenoh::Wait;

/// Default capacity of the telemetry buffer, samples: 2,000 s of flight at 4 steps/s.
pub const DEFAULT_BUFFER_CAPACITY: usize = 8_000;
/// Default ground endpoint the drone connects to.
pub const DEFAULT_CONNECT: &str = "tcp/127.0.0.1:7447";
/// Wait between two attempts to open the Zenoh session.
pub const SESSION_RETRY: Duration = Duration::from_millis(500);
/// Longest the sender sleeps before re-checking the matching status on its own (a matching
/// listener wakes it at once; this only bounds a missed wake-up).
pub const MATCH_RECHECK: Duration = Duration::from_millis(500);
/// Default time [`TelemetryLink::close`] waits for the buffer to drain.
pub const DEFAULT_CLOSE_LINGER: Duration = Duration::from_secs(3);

/// Where and how telemetry goes.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TelemetryConfig {
    /// Zenoh endpoints to connect to, e.g. `tcp/127.0.0.1:7447`.
    pub connect: Vec<String>,
    /// Zenoh endpoints to listen on (empty: none).
    pub listen: Vec<String>,
    /// Samples buffered while they cannot be sent; the oldest is dropped beyond this.
    pub buffer_capacity: usize,
}

impl Default for TelemetryConfig {
    fn default() -> Self {
        Self {
            connect: vec![DEFAULT_CONNECT.to_string()],
            listen: vec![],
            buffer_capacity: DEFAULT_BUFFER_CAPACITY,
        }
    }
}

/// Errors building the Zenoh configuration.
#[derive(Debug, thiserror::Error)]
#[error("zenoh config: {0}")]
pub struct ZenohConfigError(pub String);

/// The Zenoh configuration of a skylane peer: peer mode, no multicast scouting, explicit
/// endpoints. Shared by the drone, the benchmark and the tests.
pub fn zenoh_config(
    connect: &[String],
    listen: &[String],
) -> Result<zenoh::Config, ZenohConfigError> {
    let mut c = zenoh::Config::default();
    let set = |c: &mut zenoh::Config, k: &str, v: String| {
        c.insert_json5(k, &v)
            .map_err(|e| ZenohConfigError(format!("{k}: {e}")))
    };
    let list = |v: &[String]| serde_json::to_string(v).unwrap_or_else(|_| "[]".to_string());
    set(&mut c, "mode", r#""peer""#.to_string())?;
    set(&mut c, "scouting/multicast/enabled", "false".to_string())?;
    set(&mut c, "connect/endpoints", list(connect))?;
    set(&mut c, "listen/endpoints", list(listen))?;
    // Retry the ground in the background for ever; never fail start-up because of it.
    set(&mut c, "connect/exit_on_failure", "false".to_string())?;
    set(&mut c, "connect/timeout_ms", "-1".to_string())?;
    Ok(c)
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
}

#[derive(Debug)]
struct Inner {
    queue: VecDeque<(u64, Vec<u8>)>,
    next_id: u64,
    capacity: usize,
    stats: TelemetryStats,
    closing: Option<Instant>,
    /// The newest camera thumbnail not yet sent (only the newest matters).
    thumbnail: Option<Vec<u8>>,
}

#[derive(Debug)]
struct Shared {
    inner: Mutex<Inner>,
    wake: Condvar,
    matched: AtomicBool,
}

impl Shared {
    fn lock(&self) -> MutexGuard<'_, Inner> {
        self.inner.lock().unwrap_or_else(|p| p.into_inner())
    }
    fn notify(&self) {
        self.wake.notify_all();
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
                next_id: 0,
                capacity: cfg.buffer_capacity.max(1),
                stats: TelemetryStats::default(),
                closing: None,
                thumbnail: None,
            }),
            wake: Condvar::new(),
            matched: AtomicBool::new(false),
        });
        let s = shared.clone();
        let id = drone_id.to_string();
        let thread = std::thread::Builder::new()
            .name("telemetry".into())
            .spawn(move || sender(&s, &id, &cfg))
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
            g.queue.pop_front();
            g.stats.dropped += 1;
        }
        let id = g.next_id;
        g.next_id += 1;
        g.queue.push_back((id, body));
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
    /// liveliness token). Returns the final counters.
    pub fn close(mut self, linger: Duration) -> TelemetryStats {
        self.shared.lock().closing = Some(Instant::now() + linger);
        self.shared.notify();
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
        self.stats()
    }
}

impl Drop for TelemetryLink {
    fn drop(&mut self) {
        if let Some(t) = self.thread.take() {
            self.shared.lock().closing = Some(Instant::now());
            self.shared.notify();
            let _ = t.join();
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

/// Whether the sender should stop: closing, and either drained or past the linger.
fn should_stop(g: &Inner) -> bool {
    g.closing
        .is_some_and(|until| g.queue.is_empty() || Instant::now() >= until)
}

fn sender(shared: &Arc<Shared>, drone_id: &str, cfg: &TelemetryConfig) {
    let key = keys::telemetry(drone_id);
    let zcfg = match zenoh_config(&cfg.connect, &cfg.listen) {
        Ok(c) => c,
        Err(e) => {
            tracing::error!(error = %e, "telemetry disabled: bad Zenoh configuration");
            return;
        }
    };
    // Open the session, retrying; samples keep buffering meanwhile.
    let session = loop {
        match zenoh::open(zcfg.clone()).wait() {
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
    tracing::info!(%key, "telemetry link up");
    loop {
        let mut g = shared.lock();
        if should_stop(&g) {
            break;
        }
        if let Some(jpeg) = g.thumbnail.take() {
            drop(g);
            if let Some(p) = &thumbnails {
                match p.put(jpeg).wait() {
                    Ok(()) => shared.lock().stats.thumbnails_sent += 1,
                    Err(e) => tracing::debug!(error = %e, "thumbnail put failed"),
                }
            }
            continue;
        }
        let matched = publisher
            .matching_status()
            .wait()
            .map(|m| m.matching())
            .unwrap_or(false);
        shared.matched.store(matched, Ordering::Relaxed);
        let Some((id, front)) = g.queue.front().cloned().filter(|_| matched) else {
            // Nothing to send, or nobody listening: sleep until a sample, a match or close.
            let _ = shared.wake.wait_timeout(g, MATCH_RECHECK);
            continue;
        };
        drop(g);
        match publisher.put(front).wait() {
            Ok(()) => {
                let mut g = shared.lock();
                // The sample may have been dropped (buffer full) while it was being put.
                if g.queue.front().is_some_and(|(f, _)| *f == id) {
                    g.queue.pop_front();
                }
                g.stats.sent += 1;
            }
            Err(e) => {
                tracing::warn!(error = %e, "telemetry put failed; keeping the sample");
                let g = shared.lock();
                let _ = shared.wake.wait_timeout(g, SESSION_RETRY);
            }
        }
    }
    let _ = session.close().wait();
}
