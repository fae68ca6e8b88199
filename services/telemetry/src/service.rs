//! The telemetry service: subscribes to every drone's telemetry (`keys::TELEMETRY_ALL`),
//! liveliness (`keys::DRONE_ALIVE_ALL`) and camera thumbnails (`keys::THUMBNAIL_ALL`),
//! feeds an [`Aggregator`], answers the fleet report on `keys::TELEMETRY_REPORT`, saves it
//! to `STATE/fleet-state.json` (atomic write) every snapshot interval, from which a
//! restarted service resumes, and serves the live view ([`crate::live`]: the dashboard and
//! the Foxglove feed) from the same aggregator.

use crate::flight::FlightTracker;
use crate::foxfeed::FoxgloveFeed;
use crate::http::{Dashboard, HttpServer};
use crate::live::LiveModel;
use crate::report::FleetReport;
use crate::thumbs::Thumbnails;
use skylane_core::keys;
use skylane_core::wire::{check_version, TelemetrySample, TELEMETRY_VERSION};
use skylane_core::Route;
use std::collections::{BTreeMap, HashMap};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};
use std::time::Duration;

/// File name of the saved state in the state folder.
pub const STATE_FILE: &str = "fleet-state.json";
/// Default interval between two state saves.
pub const DEFAULT_SNAPSHOT_INTERVAL: Duration = Duration::from_secs(1);

/// Errors of the service.
#[derive(Debug, thiserror::Error)]
pub enum TelemetryError {
    /// Zenoh failed.
    #[error("zenoh: {0}")]
    Zenoh(String),
    /// The dashboard could not start.
    #[error(transparent)]
    Http(#[from] crate::http::HttpError),
    /// The Foxglove feed could not start.
    #[error(transparent)]
    Foxglove(#[from] crate::foxfeed::FeedError),
    /// The state file could not be read or written.
    #[error("state {path}: {message}")]
    State {
        /// The file.
        path: PathBuf,
        /// What failed.
        message: String,
    },
}

fn zerr(e: impl std::fmt::Display) -> TelemetryError {
    TelemetryError::Zenoh(e.to_string())
}

/// Why a sample was refused.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum SampleError {
    /// Not a telemetry sample.
    #[error("unparsable sample: {0}")]
    Parse(String),
    /// Unknown format version.
    #[error(transparent)]
    Version(#[from] skylane_core::wire::VersionError),
    /// The sample's drone id differs from the key it came on.
    #[error("sample of drone {sample:?} published on the key of {key:?}")]
    WrongKey {
        /// Drone id in the key.
        key: String,
        /// Drone id in the sample.
        sample: String,
    },
}

/// Every flight's tracker, liveliness, and the route files.
#[derive(Debug)]
pub struct Aggregator {
    routes_dir: PathBuf,
    routes: HashMap<String, Option<Route>>,
    flights: BTreeMap<(String, String), FlightTracker>,
    alive: BTreeMap<String, bool>,
    rejected: u64,
    changes: u64,
    /// When each flight's latest sample arrived, milliseconds since the Unix epoch.
    arrivals: HashMap<(String, String), u64>,
}

/// Milliseconds since the Unix epoch, now (0 before 1970).
pub fn unix_ms() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_millis() as u64)
        .unwrap_or(0)
}

impl Aggregator {
    /// An empty aggregator reading route files from `routes_dir`.
    pub fn new(routes_dir: impl Into<PathBuf>) -> Self {
        Self {
            routes_dir: routes_dir.into(),
            routes: HashMap::new(),
            flights: BTreeMap::new(),
            alive: BTreeMap::new(),
            rejected: 0,
            changes: 0,
            arrivals: HashMap::new(),
        }
    }

    fn route(&mut self, name: &str) -> Option<Route> {
        if let Some(r) = self.routes.get(name) {
            return r.clone();
        }
        let r = match Route::resolve(name, &self.routes_dir) {
            Ok(r) => Some(r),
            Err(e) => {
                tracing::warn!(
                    route = name,
                    "route unknown, flights on it get no metrics: {e}"
                );
                None
            }
        };
        self.routes.insert(name.into(), r.clone());
        r
    }

    /// Takes one parsed sample.
    pub fn ingest(&mut self, s: &TelemetrySample) {
        let k = (s.drone_id.clone(), s.flight_id.clone());
        if !self.flights.contains_key(&k) {
            let route = self.route(&s.route);
            self.flights.insert(
                k.clone(),
                FlightTracker::new(&s.drone_id, &s.flight_id, &s.route, route.as_ref()),
            );
        }
        if let Some(t) = self.flights.get_mut(&k) {
            t.push(s);
        }
        self.arrivals.insert(k, unix_ms());
        self.alive.entry(s.drone_id.clone()).or_insert(false);
        self.changes += 1;
    }

    /// Takes one sample as it came on `key` (JSON); refused samples are counted.
    pub fn ingest_bytes(&mut self, key: &str, payload: &[u8]) -> Result<(), SampleError> {
        let r = parse_sample(key, payload);
        match &r {
            Ok(s) => self.ingest(s),
            Err(e) => {
                self.rejected += 1;
                self.changes += 1;
                tracing::warn!(key, "telemetry refused: {e}");
            }
        }
        r.map(|_| ())
    }

    /// Records a drone's liveliness.
    pub fn set_alive(&mut self, drone_id: &str, alive: bool) {
        self.alive.insert(drone_id.into(), alive);
        self.changes += 1;
    }

    /// A counter that grows with every change (to skip saving an unchanged state).
    pub fn changes(&self) -> u64 {
        self.changes
    }

    /// The fleet report now.
    pub fn report(&self) -> FleetReport {
        let flights = self
            .flights
            .values()
            .map(|t| {
                let r = t.report(false);
                let alive = self.alive.get(&r.drone_id).copied().unwrap_or(false);
                crate::report::FlightReport { alive, ..r }
            })
            .collect();
        FleetReport::build(flights, &self.alive, self.rejected)
    }

    /// Every flight's tracker, by (drone, flight).
    pub fn flights(&self) -> impl Iterator<Item = (&(String, String), &FlightTracker)> {
        self.flights.iter()
    }

    /// One flight's tracker.
    pub fn flight(&self, drone_id: &str, flight_id: &str) -> Option<&FlightTracker> {
        self.flights
            .get(&(drone_id.to_string(), flight_id.to_string()))
    }

    /// Whether the drone's liveliness token is present.
    pub fn is_alive(&self, drone_id: &str) -> bool {
        self.alive.get(drone_id).copied().unwrap_or(false)
    }

    /// Every drone seen and whether its liveliness token is present.
    pub fn liveliness(&self) -> &BTreeMap<String, bool> {
        &self.alive
    }

    /// When the latest sample of a flight arrived (ms since the Unix epoch); none for a
    /// flight restored from the saved state and not heard since.
    pub fn last_arrival_ms(&self, key: &(String, String)) -> Option<u64> {
        self.arrivals.get(key).copied()
    }

    /// The route of that name, if its file was found.
    pub fn known_route(&self, name: &str) -> Option<&Route> {
        self.routes.get(name).and_then(Option::as_ref)
    }

    /// Samples refused so far.
    pub fn rejected(&self) -> u64 {
        self.rejected
    }

    /// Resumes from a saved report (liveliness starts unknown = not alive).
    pub fn restore(&mut self, saved: &FleetReport) {
        for f in &saved.flights {
            let route = self.route(&f.route);
            self.flights.insert(
                (f.drone_id.clone(), f.flight_id.clone()),
                FlightTracker::restore(f, route.as_ref()),
            );
            self.alive.entry(f.drone_id.clone()).or_insert(false);
        }
        for d in &saved.drones {
            self.alive.entry(d.drone_id.clone()).or_insert(false);
        }
        self.rejected = saved.rejected_samples;
    }
}

/// Parses a sample and checks it came on its own drone's key.
pub fn parse_sample(key: &str, payload: &[u8]) -> Result<TelemetrySample, SampleError> {
    let s: TelemetrySample =
        serde_json::from_slice(payload).map_err(|e| SampleError::Parse(e.to_string()))?;
    check_version("telemetry sample", s.format_version, TELEMETRY_VERSION)?;
    let key_id = key.rsplit('/').next().unwrap_or_default();
    if key_id != s.drone_id {
        return Err(SampleError::WrongKey {
            key: key_id.into(),
            sample: s.drone_id,
        });
    }
    Ok(s)
}

/// Reads a saved state (a [`FleetReport`] JSON).
pub fn load_state(path: &Path) -> Result<Option<FleetReport>, TelemetryError> {
    match std::fs::read(path) {
        Ok(b) => serde_json::from_slice(&b)
            .map(Some)
            .map_err(|e| TelemetryError::State {
                path: path.into(),
                message: e.to_string(),
            }),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
        Err(e) => Err(TelemetryError::State {
            path: path.into(),
            message: e.to_string(),
        }),
    }
}

/// Saves a state atomically (temp file, fsync, rename).
pub fn save_state(path: &Path, report: &FleetReport) -> Result<(), TelemetryError> {
    let err = |m: String| TelemetryError::State {
        path: path.into(),
        message: m,
    };
    let bytes = serde_json::to_vec(report).map_err(|e| err(e.to_string()))?;
    let tmp = path.with_extension(format!("tmp-{}", std::process::id()));
    let mut f = std::fs::File::create(&tmp).map_err(|e| err(e.to_string()))?;
    f.write_all(&bytes)
        .and_then(|_| f.sync_all())
        .map_err(|e| err(e.to_string()))?;
    std::fs::rename(&tmp, path).map_err(|e| err(e.to_string()))?;
    Ok(())
}

/// Settings of the service.
#[derive(Debug)]
pub struct TelemetryConfig {
    /// Zenoh session settings.
    pub zenoh: zenoh::Config,
    /// Route files folder.
    pub routes_dir: PathBuf,
    /// Where to save the state (and resume from); none: memory only.
    pub state_dir: Option<PathBuf>,
    /// Interval between state saves.
    pub snapshot_interval: Duration,
    /// The dashboard and the Foxglove feed.
    pub live: LiveConfig,
}

/// The live view's settings: where the dashboard and the Foxglove feed listen (none: off)
/// and the alert thresholds.
#[derive(Debug, Clone, Default)]
pub struct LiveConfig {
    /// The dashboard.
    pub http: Option<crate::http::HttpConfig>,
    /// The Foxglove WebSocket feed's address.
    pub foxglove: Option<std::net::SocketAddr>,
    /// Alert thresholds.
    pub alerts: crate::live::AlertSettings,
}

/// Where the live view ended up listening (printed on stdout as one JSON line).
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize)]
pub struct LiveAddresses {
    /// `http://HOST:PORT/`, if the dashboard is on.
    pub dashboard: Option<String>,
    /// `ws://HOST:PORT`, if the Foxglove feed is on.
    pub foxglove: Option<String>,
}

fn lock(a: &Mutex<Aggregator>) -> std::sync::MutexGuard<'_, Aggregator> {
    a.lock().unwrap_or_else(|p| p.into_inner())
}

/// Runs the service until `shutdown` resolves; saves the state a last time on the way out.
pub async fn run(
    cfg: TelemetryConfig,
    shutdown: impl std::future::Future<Output = ()>,
) -> Result<(), TelemetryError> {
    let mut agg = Aggregator::new(&cfg.routes_dir);
    let state_file = cfg.state_dir.as_ref().map(|d| d.join(STATE_FILE));
    if let Some(d) = &cfg.state_dir {
        std::fs::create_dir_all(d).map_err(|e| TelemetryError::State {
            path: d.clone(),
            message: e.to_string(),
        })?;
    }
    if let Some(p) = &state_file {
        if let Some(saved) = load_state(p)? {
            tracing::info!(
                flights = saved.flights.len(),
                "resuming from {}",
                p.display()
            );
            agg.restore(&saved);
        }
    }
    let agg = Arc::new(Mutex::new(agg));
    let session = zenoh::open(cfg.zenoh).await.map_err(zerr)?;

    let a = agg.clone();
    let _telemetry = session
        .declare_subscriber(keys::TELEMETRY_ALL)
        .callback(move |s| {
            let payload = s.payload().to_bytes();
            let _ = lock(&a).ingest_bytes(s.key_expr().as_str(), &payload);
        })
        .await
        .map_err(zerr)?;
    let a = agg.clone();
    let _alive = session
        .liveliness()
        .declare_subscriber(keys::DRONE_ALIVE_ALL)
        .history(true)
        .callback(move |s| {
            let id = s
                .key_expr()
                .as_str()
                .rsplit('/')
                .next()
                .unwrap_or_default()
                .to_string();
            let up = s.kind() == zenoh::sample::SampleKind::Put;
            tracing::info!(drone = %id, alive = up, "liveliness");
            lock(&a).set_alive(&id, up);
        })
        .await
        .map_err(zerr)?;
    let a = agg.clone();
    let _report = session
        .declare_queryable(keys::TELEMETRY_REPORT)
        .callback(move |q| {
            let json = serde_json::to_string(&lock(&a).report()).unwrap_or_else(|_| "{}".into());
            if let Err(e) = zenoh::Wait::wait(q.reply(keys::TELEMETRY_REPORT, json)) {
                tracing::warn!("report reply failed: {e}");
            }
        })
        .await
        .map_err(zerr)?;
    let thumbs = Arc::new(Thumbnails::default());
    let th = thumbs.clone();
    let _thumbnails = session
        .declare_subscriber(keys::THUMBNAIL_ALL)
        .callback(move |s| {
            let key = s.key_expr().as_str();
            let id = key.rsplit('/').next().unwrap_or_default();
            let payload = s.payload().to_bytes();
            if let Err(e) = th.insert(id, &payload, unix_ms()) {
                tracing::debug!(key, "thumbnail refused: {e}");
            }
        })
        .await
        .map_err(zerr)?;
    let live = LiveView::start(&cfg.live, agg.clone(), thumbs).await?;
    tracing::info!(routes = %cfg.routes_dir.display(), "telemetry listening");

    let save = |agg: &Arc<Mutex<Aggregator>>, last: &mut u64| {
        let Some(p) = &state_file else { return };
        let (report, changes) = {
            let g = lock(agg);
            if g.changes() == *last {
                return;
            }
            (g.report(), g.changes())
        };
        match save_state(p, &report) {
            Ok(()) => *last = changes,
            Err(e) => tracing::error!("{e}"),
        }
    };
    let mut last = u64::MAX;
    let mut tick = tokio::time::interval(cfg.snapshot_interval);
    tokio::pin!(shutdown);
    loop {
        tokio::select! {
            _ = &mut shutdown => break,
            _ = tick.tick() => save(&agg, &mut last),
        }
    }
    live.stop().await;
    save(&agg, &mut last);
    session.close().await.map_err(zerr)?;
    Ok(())
}

/// The running live view: the tick thread, the dashboard and the Foxglove feed.
struct LiveView {
    stop: Arc<std::sync::atomic::AtomicBool>,
    ticker: Option<std::thread::JoinHandle<()>>,
    http_stop: Option<tokio::sync::oneshot::Sender<()>>,
    http_task: Option<tokio::task::JoinHandle<()>>,
    feed: Option<Arc<FoxgloveFeed>>,
}

impl LiveView {
    /// Starts what `cfg` asks for (nothing when both are off) and prints where it listens.
    async fn start(
        cfg: &LiveConfig,
        agg: Arc<Mutex<Aggregator>>,
        thumbs: Arc<Thumbnails>,
    ) -> Result<Self, TelemetryError> {
        let mut me = Self {
            stop: Arc::new(std::sync::atomic::AtomicBool::new(false)),
            ticker: None,
            http_stop: None,
            http_task: None,
            feed: None,
        };
        if cfg.http.is_none() && cfg.foxglove.is_none() {
            return Ok(me);
        }
        let model = Arc::new(std::sync::RwLock::new(LiveModel::new(cfg.alerts)));
        let (events, _) = tokio::sync::broadcast::channel(crate::defaults::EVENT_BACKLOG);
        let mut addrs = LiveAddresses {
            dashboard: None,
            foxglove: None,
        };
        if let Some(a) = cfg.foxglove {
            let feed = FoxgloveFeed::start(a).await?;
            addrs.foxglove = Some(feed.url());
            me.feed = Some(Arc::new(feed));
        }
        if let Some(h) = &cfg.http {
            let server = HttpServer::bind(
                h,
                Dashboard {
                    model: model.clone(),
                    events: events.clone(),
                    agg: agg.clone(),
                    thumbs: thumbs.clone(),
                },
            )
            .await?;
            addrs.dashboard = Some(server.url());
            let (tx, rx) = tokio::sync::oneshot::channel::<()>();
            me.http_stop = Some(tx);
            me.http_task = Some(tokio::spawn(async move {
                let stop = async {
                    let _ = rx.await;
                };
                if let Err(e) = server.serve(stop).await {
                    tracing::error!("dashboard: {e}");
                }
            }));
        }
        if let Some(d) = &addrs.dashboard {
            tracing::info!("dashboard at {d}");
        }
        if let Some(f) = &addrs.foxglove {
            tracing::info!("Foxglove feed at {f}");
        }
        println!(
            "{}",
            serde_json::to_string(&addrs).unwrap_or_else(|_| "{}".into())
        );
        let stop = me.stop.clone();
        let feed = me.feed.clone();
        me.ticker = std::thread::Builder::new()
            .name("live-view".into())
            .spawn(move || tick_loop(&stop, &agg, &model, &events, &thumbs, feed.as_deref()))
            .map_err(|e| tracing::error!("live view thread did not start: {e}"))
            .ok();
        Ok(me)
    }

    async fn stop(mut self) {
        self.stop.store(true, std::sync::atomic::Ordering::Relaxed);
        if let Some(t) = self.ticker.take() {
            let _ = tokio::task::spawn_blocking(move || t.join()).await;
        }
        if let Some(tx) = self.http_stop.take() {
            let _ = tx.send(());
        }
        if let Some(t) = self.http_task.take() {
            // Open event streams end when the tick thread's sender is gone; bound the wait.
            let _ = tokio::time::timeout(Duration::from_secs(2), t).await;
        }
        if let Some(f) = self.feed.take() {
            if let Ok(f) = Arc::try_unwrap(f) {
                f.stop();
            }
        }
    }
}

/// Every tick: read the aggregator (one short lock), update the live model, send the
/// delta to the pages and the Foxglove feed.
fn tick_loop(
    stop: &std::sync::atomic::AtomicBool,
    agg: &Mutex<Aggregator>,
    model: &std::sync::RwLock<LiveModel>,
    events: &tokio::sync::broadcast::Sender<crate::http::EventMsg>,
    thumbs: &Thumbnails,
    feed: Option<&FoxgloveFeed>,
) {
    let tick = crate::defaults::TICK;
    let mut cursor = HashMap::new();
    let mut seen_changes = u64::MAX;
    let mut next = std::time::Instant::now();
    while !stop.load(std::sync::atomic::Ordering::Relaxed) {
        next += tick;
        let now = std::time::Instant::now();
        if next > now {
            std::thread::sleep(next - now);
        } else {
            next = now;
        }
        let reading = {
            let g = lock(agg);
            (g.changes() != seen_changes).then(|| crate::live::read(&g, &mut cursor))
        };
        let versions = thumbs.versions();
        let now_ms = unix_ms();
        let delta = {
            let mut m = model.write().unwrap_or_else(|p| p.into_inner());
            match reading {
                Some(r) => {
                    seen_changes = r.changes;
                    m.apply(r, &versions, now_ms)
                }
                None => m.apply_idle(&versions, now_ms),
            }
        };
        if events.receiver_count() > 0 {
            match serde_json::to_string(&delta) {
                Ok(j) => {
                    let _ = events.send(Arc::new((delta.tick, j)));
                }
                Err(e) => tracing::error!("live delta: {e}"),
            }
        }
        if let Some(f) = feed {
            let m = model.read().unwrap_or_else(|p| p.into_inner());
            f.publish(&delta, &m, thumbs);
        }
    }
}

/// Asks a running telemetry service for its report; `None` when none answered in `timeout`.
pub async fn query_report(
    session: &zenoh::Session,
    timeout: Duration,
) -> Result<Option<FleetReport>, TelemetryError> {
    let replies = session
        .get(keys::TELEMETRY_REPORT)
        .timeout(timeout)
        .await
        .map_err(zerr)?;
    while let Ok(r) = replies.recv_async().await {
        if let Ok(s) = r.into_result() {
            let rep: FleetReport = serde_json::from_slice(&s.payload().to_bytes()).map_err(zerr)?;
            return Ok(Some(rep));
        }
    }
    Ok(None)
}

#[cfg(test)]
mod tests {
    use super::*;
    use skylane_core::wire::FlightState;
    use skylane_core::Pose;

    fn bytes(drone: &str, seq: u64, version: u32) -> Vec<u8> {
        serde_json::to_vec(&TelemetrySample {
            format_version: version,
            drone_id: drone.into(),
            flight_id: "f".into(),
            route: "nowhere".into(),
            seq,
            time_s: seq as f64,
            pose: Pose::new(0.0, seq as f64, 5.0, 0.0),
            last_command_rad: None,
            model_sha256: None,
            model_version: None,
            model_status: Default::default(),
            state: FlightState::Flying,
            outcome: None,
        })
        .expect("json")
    }

    #[test]
    fn refuses_foreign_keys_bad_versions_and_garbage() {
        let tmp = tempfile::tempdir().expect("tmp");
        let mut a = Aggregator::new(tmp.path());
        assert!(a
            .ingest_bytes("skylane/telemetry/d1", &bytes("d1", 0, TELEMETRY_VERSION))
            .is_ok());
        assert!(matches!(
            a.ingest_bytes("skylane/telemetry/d2", &bytes("d1", 1, TELEMETRY_VERSION)),
            Err(SampleError::WrongKey { .. })
        ));
        assert!(matches!(
            a.ingest_bytes("skylane/telemetry/d1", &bytes("d1", 1, 99)),
            Err(SampleError::Version(_))
        ));
        assert!(matches!(
            a.ingest_bytes("skylane/telemetry/d1", b"{"),
            Err(SampleError::Parse(_))
        ));
        a.set_alive("d3", true);
        let r = a.report();
        assert_eq!(
            (
                r.rejected_samples,
                r.flights.len(),
                r.drones.len(),
                r.drones_alive
            ),
            (3, 1, 2, 1)
        );
        // Unknown route: tracked, no metrics.
        assert!(!r.flights[0].route_known && r.flights[0].mctd_m.is_none());
        // Save and resume.
        let p = tmp.path().join(STATE_FILE);
        save_state(&p, &r).expect("save");
        let mut b = Aggregator::new(tmp.path());
        b.restore(&load_state(&p).expect("load").expect("some"));
        assert_eq!(b.report().flights, r.flights);
    }
}
