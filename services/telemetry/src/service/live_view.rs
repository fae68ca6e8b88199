//! The live view as the service runs it: the tick thread that reads the aggregator into the
//! live model, the dashboard and the Foxglove feed.

use super::aggregator::unix_ms;
use super::aggregator::Aggregator;
use super::lock;
use super::LiveAddresses;
use super::LiveConfig;
use super::TelemetryError;
use crate::foxfeed::FoxgloveFeed;
use crate::http::Dashboard;
use crate::http::HttpServer;
use crate::live::LiveModel;
use crate::thumbs::Thumbnails;
use std::collections::HashMap;
use std::sync::Arc;
use std::sync::Mutex;
use std::time::Duration;

/// The running live view: the tick thread, the dashboard and the Foxglove feed.
pub(super) struct LiveView {
    stop: Arc<std::sync::atomic::AtomicBool>,
    ticker: Option<std::thread::JoinHandle<()>>,
    http_stop: Option<tokio::sync::oneshot::Sender<()>>,
    http_task: Option<tokio::task::JoinHandle<()>>,
    feed: Option<Arc<FoxgloveFeed>>,
}

impl LiveView {
    /// Starts what `cfg` asks for (nothing when both are off) and prints where it listens.
    pub(super) async fn start(
        cfg: &LiveConfig,
        agg: Arc<Mutex<Aggregator>>,
        thumbs: Arc<Thumbnails>,
        history: Option<crate::http::HistoryPanelFn>,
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
        if let Some(a) = &cfg.foxglove {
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
                    history,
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

    pub(super) async fn stop(mut self) {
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
pub(super) fn tick_loop(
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
