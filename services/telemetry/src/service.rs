//! The telemetry service: subscribes to its drones' telemetry (`skylane/telemetry/<drones>`,
//! every drone by default, one key expression per shard), liveliness and camera thumbnails,
//! feeds an [`Aggregator`] with the flights in progress, and keeps the history in a
//! database ([`crate::store`]): a writer thread ([`history_loop`]) commits every ended flight
//! as a row (with its path) and checkpoints the flights in progress every checkpoint
//! interval, from which a restarted service resumes. It answers the fleet report on
//! `keys::TELEMETRY_REPORT` ([`ReportQuery`]: the flights in memory and the database's) and
//! the rollout gate on `keys::TELEMETRY_ROLLOUT` ([`GateQuery`]), and serves the live view
//! ([`crate::live`]: the dashboard and the Foxglove feed) from the same aggregator.
//!
//! ## Memory is bounded by the flights in progress
//! An ended flight stays in memory only until it is written and quiet for the linger time
//! (late samples, the live view); while the database is away the ended flights wait in
//! memory, at most [`WRITE_QUEUE`] of them (further new flights are then dropped and
//! counted, `db_backlog`), and are written when it returns. There is no lifetime cap:
//! a drone's rates are ([`crate::fair`]).
//!
//! ## It asks for what it missed
//! Zenoh delivers reliably hop by hop only; once a second the service asks each drone whose
//! flight misses samples (and still sends) to put them again ([`Aggregator::resend_due`],
//! `skylane_core::wire::ResendRequest` on `keys::telemetry_resend`, bounded by the
//! `RESEND_*` numbers of [`crate::defaults`]); they come back as late samples. A drone
//! closing its link asks in turn what the ground lacks of its flight (a query on
//! `keys::telemetry_receipt`): the answer ([`Aggregator::receipt`]) names the gaps and
//! everything past the newest sample the ground has, so the flight's last samples, which
//! no later sample shows missing, are put again too. The query goes through the ingest
//! queue behind the samples that came before it, so it is answered from all of them.
//!
//! ## It trusts nothing it receives
//! - a sample names its route by name only: the route is the file of that name in the
//!   routes folder ([`Route::by_name`]), never a path the sender chose;
//! - a sample bigger than [`MAX_TELEMETRY_SAMPLE_BYTES`] is dropped unread; one on another
//!   drone's key, of an unknown version, unparsable or with a non-finite number is refused;
//! - new drones are capped ([`MAX_DRONES`]); a drone's samples and new flights are rated
//!   per drone ([`crate::fair`]): over its rate it is throttled and counted, never cut off;
//! - sequence numbers cannot overflow, and an absurd jump is refused, not counted as loss;
//! - every refusal and drop is counted in the report ([`FleetReport::rejected_samples`],
//!   [`Dropped`]) and logged at 1, 2, 4, 8, ... of a kind (a flood does not flood the log);
//! - an older version's state file that does not parse is moved aside
//!   (`fleet-state.json.corrupt-<time>`) with the reason logged; a database file that is
//!   not one stops the start, naming it, and is never replaced.
//!
//! ## Nothing slow on the runtime's workers
//! Zenoh's callbacks only check a sample's size and queue it ([`INGEST_QUEUE`]); one ingest
//! thread parses and aggregates (reading a route file the first time a route is named).
//! Report and gate queries run on Tokio's blocking pool, holding the aggregator's lock only
//! while the flights in memory are copied out (the database is read without it); the
//! writer thread holds it only to take what is due and to mark it written.

mod aggregator;
mod answers;
mod history;
mod ingest;
mod live_view;
mod offline;
#[cfg(test)]
mod tests;
use crate::defaults::INGEST_QUEUE;
use crate::defaults::RESEND_CHECK;
use crate::fair::RateLimits;
use crate::fair::SampleGate;
use crate::store::DbSpec;
use crate::store::FlightFilter;
use crate::store::Store;
use crate::thumbs::Thumbnails;
pub use aggregator::parse_sample;
pub use aggregator::unix_ms;
pub use aggregator::Aggregator;
pub use aggregator::Due;
pub use aggregator::HistoryProbe;
pub use aggregator::SampleError;
pub use aggregator::ServiceState;
pub use aggregator::MAX_ROLLOUT_STATE_BYTES;
pub use aggregator::RECENT_ENDED;
pub(crate) use answers::add_dropped;
use answers::build_report;
pub use answers::query_report;
pub use answers::query_report_with;
pub use answers::report_from_db;
pub use answers::rollout_answer;
use answers::rollout_answer_db;
pub use answers::ReportQuery;
pub use answers::MAX_GATE_QUERY_BYTES;
pub use answers::MAX_REPORT_QUERY_BYTES;
use history::history_loop;
pub use history::load_state;
pub use history::load_state_or_set_aside;
use history::open_history;
use history::History;
use ingest::ingest_loop;
use ingest::offer;
use ingest::Input;
use ingest::Receipts;
pub use ingest::MAX_DEFERRED_RECEIPTS;
use live_view::LiveView;
pub use offline::{fleet_db, report_from_db_apart, report_from_state};
use skylane_core::keys;
use skylane_core::wire::MAX_RESEND_REQUEST_BYTES;
use skylane_core::wire::MAX_TELEMETRY_SAMPLE_BYTES;
use std::path::PathBuf;
use std::sync::mpsc::{sync_channel, SyncSender};
use std::sync::Arc;
use std::sync::Mutex;
use std::time::Duration;

/// File name of the JSON state older versions saved in the state folder: imported into the
/// database once on first start, then renamed `fleet-state.json.imported-<time>`.
pub const STATE_FILE: &str = "fleet-state.json";
/// Default interval between two checkpoints.
pub const DEFAULT_CHECKPOINT_INTERVAL: Duration = crate::defaults::CHECKPOINT_INTERVAL;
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
    /// The flight history database failed.
    #[error(transparent)]
    Store(#[from] crate::store::StoreError),
    /// The state file could not be read or written.
    #[error("state {path}: {message}")]
    State {
        /// The file.
        path: PathBuf,
        /// What failed.
        message: String,
    },
    /// A thread or blocking task failed.
    #[error("telemetry task: {0}")]
    Task(String),
}

fn zerr(e: impl std::fmt::Display) -> TelemetryError {
    TelemetryError::Zenoh(e.to_string())
}

/// Settings of the service.
#[derive(Debug)]
pub struct TelemetryConfig {
    /// Zenoh session settings.
    pub zenoh: zenoh::Config,
    /// Route files folder.
    pub routes_dir: PathBuf,
    /// The state folder (the embedded database's file, an older JSON state to import);
    /// none and no `db`: memory only.
    pub state_dir: Option<PathBuf>,
    /// The flight history database (none: `STATE/flights.sqlite`).
    pub db: Option<DbSpec>,
    /// Interval between checkpoints of the flights in progress.
    pub checkpoint_interval: Duration,
    /// How long an ended flight stays in memory after its last sample (for late samples and
    /// the live view) once written.
    pub ended_linger: Duration,
    /// The per-drone rates.
    pub limits: RateLimits,
    /// This service's shard name (its checkpoints and counters in a shared database).
    pub shard: String,
    /// The drone ids this shard takes: a key expression chunk such as `*` (all) or
    /// `east-$*`, appended to the telemetry, liveliness and receipt keys.
    pub drones: String,
    /// The dashboard and the Foxglove feed.
    pub live: LiveConfig,
}

/// The live view's settings: where the dashboard and the Foxglove feed listen (none: off)
/// and the alert thresholds.
#[derive(Debug, Clone, Default)]
pub struct LiveConfig {
    /// The dashboard.
    pub http: Option<crate::http::HttpConfig>,
    /// The Foxglove WebSocket feed's address and door.
    pub foxglove: Option<crate::foxfeed::FeedConfig>,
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

/// The service's aggregator, resumed from its history, and the history writer started.
struct Opened {
    agg: Arc<Mutex<Aggregator>>,
    hist: Option<Arc<History>>,
    history: Option<std::thread::JoinHandle<()>>,
    history_stop: Arc<std::sync::atomic::AtomicBool>,
    receipts: Option<Arc<Receipts>>,
}

/// Opens the history (see [`history::open_history`]), resumes the aggregator from it and
/// starts the history writer.
async fn open(cfg: &TelemetryConfig) -> Result<Opened, TelemetryError> {
    let routes_dir = cfg.routes_dir.clone();
    let state_dir = cfg.state_dir.clone();
    let spec = cfg.db.clone().or_else(|| {
        cfg.state_dir
            .as_ref()
            .map(|d| DbSpec::Sqlite(d.join(crate::defaults::DB_FILE)))
    });
    let (limits, shard) = (cfg.limits, cfg.shard.clone());
    let sp = spec.clone();
    // Opening the database, importing an older state, resuming: file and network work,
    // off the runtime's workers.
    let (agg, store) = tokio::task::spawn_blocking(
        move || -> Result<(Aggregator, Option<Store>), TelemetryError> {
            let mut agg = Aggregator::new(&routes_dir).with_limits(limits);
            if let Some(d) = &state_dir {
                std::fs::create_dir_all(d).map_err(|e| TelemetryError::State {
                    path: d.clone(),
                    message: e.to_string(),
                })?;
            }
            let store = match &sp {
                Some(spec) => open_history(&mut agg, spec, state_dir.as_deref(), &shard)?,
                None => None,
            };
            Ok((agg, store))
        },
    )
    .await
    .map_err(|e| TelemetryError::Task(e.to_string()))??;
    let hist = spec.map(|spec| {
        Arc::new(History {
            status: Mutex::new(crate::report::HistoryStatus {
                db: spec.describe(),
                up: store.is_some(),
                ..Default::default()
            }),
            spec,
            shard: cfg.shard.clone(),
            reader: Mutex::new(None),
        })
    });
    let agg = Arc::new(Mutex::new(agg));
    if let Some(h) = &hist {
        let h = h.clone();
        lock(&agg).set_history_probe(Box::new(move |d: &str, f: &str| {
            h.read(|st| st.has_flight(d, f)).unwrap_or(false)
        }));
    }
    let history_stop = Arc::new(std::sync::atomic::AtomicBool::new(false));
    let mut receipts = None;
    let history = match &hist {
        Some(h) => {
            let (wake_tx, wake_rx) = sync_channel::<()>(1);
            let r = Arc::new(Receipts {
                waiting: Mutex::new(Vec::new()),
                wake: Mutex::new(wake_tx),
            });
            receipts = Some(r.clone());
            let (a, h, stop) = (agg.clone(), h.clone(), history_stop.clone());
            let (shard, every, linger) =
                (cfg.shard.clone(), cfg.checkpoint_interval, cfg.ended_linger);
            Some(
                std::thread::Builder::new()
                    .name("telemetry-history".into())
                    .spawn(move || {
                        history_loop(a, store, h, shard, every, linger, stop, r, wake_rx)
                    })
                    .map_err(|e| TelemetryError::Task(e.to_string()))?,
            )
        }
        None => None,
    };
    Ok(Opened {
        agg,
        hist,
        history,
        history_stop,
        receipts,
    })
}

/// Runs the service until `shutdown` resolves; saves the state a last time on the way out.
pub async fn run(
    cfg: TelemetryConfig,
    shutdown: impl std::future::Future<Output = ()>,
) -> Result<(), TelemetryError> {
    let Opened {
        agg,
        hist,
        history,
        history_stop,
        receipts,
    } = open(&cfg).await?;
    let gate = Arc::new(SampleGate::new(cfg.limits));
    let (tx, rx) = sync_channel::<Input>(INGEST_QUEUE);
    let overflow = Arc::new(std::sync::atomic::AtomicU64::new(0));
    let ingest = {
        let (a, o, g, r) = (
            agg.clone(),
            overflow.clone(),
            gate.clone(),
            receipts.clone(),
        );
        std::thread::Builder::new()
            .name("telemetry-ingest".into())
            .spawn(move || ingest_loop(rx, a, o, &g, r))
            .map_err(|e| TelemetryError::Task(e.to_string()))?
    };
    let session = zenoh::open(cfg.zenoh).await.map_err(zerr)?;

    let (t, o, g) = (tx.clone(), overflow.clone(), gate.clone());
    let telemetry = session
        .declare_subscriber(format!("skylane/telemetry/{}", cfg.drones))
        .callback(move |s| {
            // Only the key and the size are looked at here: a drone over its rate is
            // throttled before the shared queue, a too-big payload is not even copied.
            let drone = s.key_expr().as_str().rsplit('/').next().unwrap_or_default();
            if !g.admit(drone, unix_ms()) {
                return;
            }
            let input = if s.payload().len() > MAX_TELEMETRY_SAMPLE_BYTES {
                Input::Oversized(s.payload().len())
            } else {
                Input::Sample(
                    s.key_expr().as_str().to_string(),
                    s.payload().to_bytes().into_owned(),
                )
            };
            offer(&t, &o, input);
        })
        .await
        .map_err(zerr)?;
    let (t, o) = (tx.clone(), overflow.clone());
    let alive = session
        .liveliness()
        .declare_subscriber(format!("skylane/alive/drone/{}", cfg.drones))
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
            offer(&t, &o, Input::Alive(id, up));
        })
        .await
        .map_err(zerr)?;
    let (t, o) = (tx.clone(), overflow.clone());
    let receipts = session
        .declare_queryable(format!("skylane/receipt/telemetry/{}", cfg.drones))
        .callback(move |q| {
            // Only the size is looked at here; the ingest thread reads it in turn.
            if q.payload()
                .is_none_or(|p| p.len() <= MAX_RESEND_REQUEST_BYTES)
            {
                offer(&t, &o, Input::Receipt(q));
            }
        })
        .await
        .map_err(zerr)?;
    let (uploads_q, upload_thread) =
        take_uploads(&session, cfg.state_dir.clone(), &cfg.drones, &hist).await?;
    let report_q = session
        .declare_queryable(keys::TELEMETRY_REPORT)
        .await
        .map_err(zerr)?;
    let figures_q = session
        .declare_queryable(keys::TELEMETRY_ROLLOUT)
        .await
        .map_err(zerr)?;
    let _rollouts = follow_rollouts(&session, tx.clone(), overflow.clone()).await?;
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
    let panel = hist.clone().map(answers::cached_history_panel);
    let live = LiveView::start(&cfg.live, agg.clone(), thumbs, panel).await?;
    tracing::info!(routes = %cfg.routes_dir.display(), "telemetry listening");

    let mut resend_tick = tokio::time::interval(RESEND_CHECK);
    tokio::pin!(shutdown);
    loop {
        tokio::select! {
            _ = &mut shutdown => break,
            _ = resend_tick.tick() => ask_for_missing(&session, &agg).await,
            q = report_q.recv_async() => {
                let Ok(q) = q else { break };
                answer_report(q, &agg, &hist).await?;
            }
            q = figures_q.recv_async() => {
                let Ok(q) = q else { break };
                answer_rollout(q, &agg, &hist).await?;
            }
        }
    }
    live.stop().await;
    // Stop taking input, let the ingest thread drain, save a last time.
    drop(telemetry);
    drop(receipts);
    drop(uploads_q);
    if let Some(t) = upload_thread {
        let _ = tokio::task::spawn_blocking(move || t.join()).await;
    }
    drop(alive);
    drop(report_q);
    drop(figures_q);
    drop(_rollouts);
    drop(tx);
    session.close().await.map_err(zerr)?;
    let _ = tokio::task::spawn_blocking(move || ingest.join()).await;
    // A last round of the writer: everything ended and every checkpoint.
    history_stop.store(true, std::sync::atomic::Ordering::Relaxed);
    if let Some(h) = history {
        let _ = tokio::task::spawn_blocking(move || h.join()).await;
    }
    // The database connections close off the runtime's threads (the PostgreSQL client
    // blocks on its own runtime when it closes).
    let _ = tokio::task::spawn_blocking(move || drop((agg, hist))).await;
    Ok(())
}

/// Answers the drones' flight-log uploads (`skylane_zenoh::upload`) when the service has
/// a state folder and a flight history: the queryable, and the one thread that verifies
/// and stores ([`crate::upload::Uploads`]) behind a bounded queue (a query that finds it
/// full is dropped unanswered; the drone asks again).
async fn take_uploads(
    session: &zenoh::Session,
    state_dir: Option<PathBuf>,
    drones: &str,
    hist: &Option<Arc<History>>,
) -> Result<
    (
        Option<zenoh::query::Queryable<()>>,
        Option<std::thread::JoinHandle<()>>,
    ),
    TelemetryError,
> {
    let (Some(dir), Some(h)) = (state_dir, hist.clone()) else {
        tracing::info!("no state folder or no flight history: flight-log uploads off");
        return Ok((None, None));
    };
    let (tx, rx) = sync_channel::<zenoh::query::Query>(crate::defaults::UPLOAD_QUEUE);
    let most = skylane_zenoh::defaults::MAX_UPLOAD_OFFER_BYTES
        .max(skylane_zenoh::defaults::MAX_UPLOAD_CHUNK_BYTES as usize);
    let q = session
        .declare_queryable(skylane_zenoh::upload::uploads_of(drones))
        .callback(move |q| {
            let n = q.payload().map_or(0, |p| p.len());
            if n > most {
                tracing::warn!(key = %q.key_expr(), bytes = n, "upload query too big: dropped");
                return;
            }
            if tx.try_send(q).is_err() {
                tracing::debug!("upload queue full: query dropped (the drone asks again)");
            }
        })
        .await
        .map_err(zerr)?;
    let t = std::thread::Builder::new()
        .name("telemetry-uploads".into())
        .spawn(move || {
            use zenoh::Wait;
            let mut uploads = crate::upload::Uploads::new(&dir);
            for q in rx {
                let key = q.key_expr().as_str().to_string();
                let payload = q
                    .payload()
                    .map(|p| p.to_bytes().into_owned())
                    .unwrap_or_default();
                let answer = h
                    .read(|st| Ok(uploads.answer(&key, &payload, st)))
                    .unwrap_or_else(|e| Err(format!("flight history: {e}")));
                let sent = match answer {
                    Ok(status) => match serde_json::to_vec(&status) {
                        Ok(body) => q.reply(q.key_expr().clone(), body).wait(),
                        Err(e) => q.reply_err(e.to_string()).wait(),
                    },
                    Err(why) => {
                        tracing::warn!(%key, "upload refused: {why}");
                        q.reply_err(why).wait()
                    }
                };
                if let Err(e) = sent {
                    tracing::debug!(%key, "upload reply failed: {e}");
                }
            }
        })
        .map_err(|e| TelemetryError::Task(e.to_string()))?;
    Ok((Some(q), Some(t)))
}

/// Follows the registry's rollout states (the subscription, kept while the service runs)
/// and asks for them as they are now (it puts only changes); both go through the ingest
/// queue.
async fn follow_rollouts(
    session: &zenoh::Session,
    t: SyncSender<Input>,
    o: Arc<std::sync::atomic::AtomicU64>,
) -> Result<impl Sized, TelemetryError> {
    let rollout_input = move |key: &str, payload: &zenoh::bytes::ZBytes| {
        if payload.len() <= MAX_ROLLOUT_STATE_BYTES {
            offer(
                &t,
                &o,
                Input::Rollout(key.to_string(), payload.to_bytes().into_owned()),
            );
        } else {
            tracing::warn!(key, bytes = payload.len(), "rollout state too big: dropped");
        }
    };
    let ri = rollout_input.clone();
    let _rollouts = session
        .declare_subscriber(keys::ROLLOUT_ALL)
        .callback(move |s| ri(s.key_expr().as_str(), s.payload()))
        .await
        .map_err(zerr)?;
    // The registry's states as they are now (it puts only changes).
    {
        let ri = rollout_input;
        let sess = session.clone();
        tokio::spawn(async move {
            if let Ok(replies) = sess
                .get(keys::ROLLOUT_ALL)
                .timeout(Duration::from_secs(3))
                .await
            {
                while let Ok(r) = replies.recv_async().await {
                    if let Ok(s) = r.into_result() {
                        ri(s.key_expr().as_str(), s.payload());
                    }
                }
            }
        });
    }
    Ok(_rollouts)
}

/// Answers a fleet report query (see [`ReportQuery`]), or refuses it with the reason.
async fn answer_report(
    q: zenoh::query::Query,
    agg: &Arc<Mutex<Aggregator>>,
    hist: &Option<Arc<History>>,
) -> Result<(), TelemetryError> {
    let payload = q
        .payload()
        .map(|p| p.to_bytes().into_owned())
        .filter(|p| !p.is_empty());
    let rq = match payload {
        None => Ok(ReportQuery {
            filter: FlightFilter {
                paths: true,
                ..Default::default()
            },
            storage: false,
        }),
        Some(p) if p.len() > MAX_REPORT_QUERY_BYTES => Err(format!(
            "report query of {} bytes (the limit is {MAX_REPORT_QUERY_BYTES})",
            p.len()
        )),
        Some(p) => serde_json::from_slice::<ReportQuery>(&p)
            .map_err(|e| format!("not a report query: {e}")),
    };
    match rq {
        Ok(rq) => {
            let (a, h) = (agg.clone(), hist.clone());
            let json = tokio::task::spawn_blocking(move || {
                serde_json::to_string(&build_report(&a, h.as_deref(), &rq))
                    .unwrap_or_else(|_| "{}".into())
            })
            .await
            .map_err(|e| TelemetryError::Task(e.to_string()))?;
            if let Err(e) = q.reply(keys::TELEMETRY_REPORT, json).await {
                tracing::warn!("report reply failed: {e}");
            }
        }
        Err(e) => {
            tracing::warn!("report query refused: {e}");
            let _ = q.reply_err(e).await;
        }
    }
    Ok(())
}

/// Answers a query on `keys::TELEMETRY_ROLLOUT` (see [`rollout_answer`]).
async fn answer_rollout(
    q: zenoh::query::Query,
    agg: &Arc<Mutex<Aggregator>>,
    hist: &Option<Arc<History>>,
) -> Result<(), TelemetryError> {
    let (a, h) = (agg.clone(), hist.clone());
    let payload = q.payload().map(|p| p.to_bytes().into_owned());
    let answer = tokio::task::spawn_blocking(move || {
        rollout_answer_db(&a, h.as_deref(), payload.as_deref())
    })
    .await
    .map_err(|e| TelemetryError::Task(e.to_string()))?;
    match answer {
        Ok(json) => {
            if let Err(e) = q.reply(keys::TELEMETRY_ROLLOUT, json).await {
                tracing::warn!("figures reply failed: {e}");
            }
        }
        Err(e) => {
            tracing::warn!("rollout query refused: {e}");
            if let Err(e) = q.reply_err(e).await {
                tracing::debug!("rollout query error reply failed: {e}");
            }
        }
    }
    Ok(())
}

/// Asks each drone whose flight misses samples to put them again (see
/// [`Aggregator::resend_due`]); the samples come back on the telemetry key and fill the
/// gaps as late samples.
async fn ask_for_missing(session: &zenoh::Session, agg: &Arc<Mutex<Aggregator>>) {
    let a = agg.clone();
    let Ok(due) = tokio::task::spawn_blocking(move || {
        let mut g = lock(&a);
        let now = unix_ms();
        // Flights judged completed whose drone went silent: closed past their grace.
        g.close_waiting(now);
        g.resend_due(now)
    })
    .await
    else {
        return;
    };
    for (drone, req) in due {
        let missing: u64 = req.ranges.iter().map(|[s, e]| e - s).sum();
        tracing::info!(%drone, flight = %req.flight_id, missing, "asking the drone for missing telemetry");
        let Ok(body) = serde_json::to_vec(&req) else {
            continue;
        };
        // Default congestion control (drop when the link is full): the service's loop never
        // waits on a drone, and a lost request is asked again after RESEND_RETRY.
        if let Err(e) = session
            .put(keys::telemetry_resend(&drone), body)
            .encoding(zenoh::bytes::Encoding::APPLICATION_JSON)
            .await
        {
            tracing::warn!(%drone, "resend request not sent: {e}");
        }
    }
}
