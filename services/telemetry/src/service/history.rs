//! The flight history as the service holds it: the writer thread (a transaction per round,
//! retried while the database is away), opening it at start (resuming the flights in
//! progress, importing an older JSON state once), and the query connection.

use super::aggregator::unix_ms;
use super::aggregator::worth_logging;
use super::aggregator::Aggregator;
use super::aggregator::ServiceState;
use super::ingest::answer_receipt;
use super::ingest::Receipts;
use super::lock;
use super::TelemetryError;
use super::STATE_FILE;
use crate::report::FleetReport;
use crate::report::FlightReport;
use crate::store::Checkpoint;
use crate::store::DbSpec;
use crate::store::Store;
use std::path::Path;
use std::path::PathBuf;
use std::sync::mpsc::Receiver;
use std::sync::Arc;
use std::sync::Mutex;
use std::time::Duration;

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

/// Reads the saved state to resume from; one that does not parse is moved aside (the reason
/// logged) and the service starts empty. Returns the state and where a corrupt one went.
pub fn load_state_or_set_aside(path: &Path) -> (Option<FleetReport>, Option<PathBuf>) {
    match load_state(path) {
        Ok(r) => (r, None),
        Err(e) => {
            let stamp = std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .map_or(0, |d| d.as_secs());
            let mut aside = path.as_os_str().to_owned();
            aside.push(format!(".corrupt-{stamp}"));
            let aside = PathBuf::from(aside);
            match std::fs::rename(path, &aside) {
                Ok(()) => {
                    tracing::error!(moved_to = %aside.display(), "the saved state does not load ({e}): moved aside, starting empty");
                    (None, Some(aside))
                }
                Err(re) => {
                    tracing::error!("the saved state does not load ({e}) and cannot be moved aside ({re}): starting empty");
                    (None, None)
                }
            }
        }
    }
}

/// The history database as the service holds it: the writer's status, and a connection for
/// queries (reopened when it broke).
pub(super) struct History {
    pub(super) spec: DbSpec,
    /// This service's shard (its name in the reports it answers).
    pub(super) shard: String,
    pub(super) reader: Mutex<Option<Store>>,
    pub(super) status: Mutex<crate::report::HistoryStatus>,
}

impl History {
    /// Runs `f` on the query connection (opening it when needed).
    pub(super) fn read<T>(
        &self,
        f: impl FnOnce(&mut Store) -> Result<T, crate::store::StoreError>,
    ) -> Result<T, crate::store::StoreError> {
        let mut g = self.reader.lock().unwrap_or_else(|p| p.into_inner());
        if g.as_ref().is_none_or(Store::is_broken) {
            *g = Some(Store::open(&self.spec, false)?);
        }
        let Some(st) = g.as_mut() else {
            return Err(crate::store::StoreError::Db {
                db: self.spec.describe(),
                message: "not open".into(),
            });
        };
        let r = f(st);
        if r.is_err() {
            // Reopen on the next query (the database may have gone and come back).
            *g = None;
        }
        r
    }
}

/// One round of the history writer: what is due goes to the database in one transaction;
/// once committed it is marked written, and ended flights quiet long enough leave memory.
/// A failed write leaves everything in memory for the next round (the bounded queue).
pub(super) fn history_round(
    agg: &Mutex<Aggregator>,
    store: &mut Option<Store>,
    hist: &History,
    shard: &str,
    linger_ms: u64,
    receipts: &Receipts,
) {
    let now = unix_ms();
    // The receipts queued before `due` is read: what they answered is in it.
    let answers = receipts.take();
    let due = {
        let mut g = lock(agg);
        g.close_waiting(now);
        g.due(now)
    };
    let nothing = due.rows.is_empty() && due.checkpoints.is_empty() && due.state.is_none();
    if nothing {
        lock(agg).evict(now, linger_ms);
        for (q, a) in answers {
            answer_receipt(&q, a);
        }
        return;
    }
    if store.as_ref().is_none_or(Store::is_broken) {
        match Store::open(&hist.spec, true) {
            Ok(s) => {
                tracing::info!(db = %hist.spec.describe(), "flight history database open");
                *store = Some(s);
            }
            Err(e) => {
                note_failure(hist, &e.to_string());
                // Not answered: the drone asks again (and keeps its samples meanwhile).
                return;
            }
        }
    }
    let Some(st) = store.as_mut() else { return };
    let rows: Vec<FlightReport> = due.rows.iter().map(|(r, _)| r.clone()).collect();
    let cps: Vec<Checkpoint> = due.checkpoints.iter().map(|(c, _)| c.clone()).collect();
    let res = st
        .write(shard, &rows, &cps)
        .and_then(|()| match &due.state {
            Some(state) => {
                let json = serde_json::to_string(state).unwrap_or_else(|_| "{}".into());
                st.set_service_state(shard, &json)
            }
            None => Ok(()),
        });
    match res {
        Ok(()) => {
            let mut g = lock(agg);
            g.mark_written(&due);
            g.evict(now, linger_ms);
            drop(g);
            let mut s = hist.status.lock().unwrap_or_else(|p| p.into_inner());
            if !s.up {
                tracing::info!(db = %hist.spec.describe(), "flight history database back: writing");
            }
            s.up = true;
            s.last_error = None;
            s.written += rows.len() as u64;
            drop(s);
            for (q, a) in answers {
                answer_receipt(&q, a);
            }
        }
        Err(e) => {
            note_failure(hist, &e.to_string());
            *store = None;
        }
    }
}

pub(super) fn note_failure(hist: &History, e: &str) {
    let mut s = hist.status.lock().unwrap_or_else(|p| p.into_inner());
    s.failed_writes += 1;
    if s.up || s.last_error.is_none() || worth_logging(s.failed_writes) {
        tracing::error!("flight history not written (kept in memory, retried): {e}");
    }
    s.up = false;
    s.last_error = Some(e.to_string());
}

/// The history writer thread: a round every `interval` (waiting [`crate::defaults::DB_RETRY`]
/// after a failure), path pruning every [`crate::defaults::PRUNE_EVERY`], and a last round
/// when told to stop.
#[allow(clippy::too_many_arguments)]
pub(super) fn history_loop(
    agg: Arc<Mutex<Aggregator>>,
    mut store: Option<Store>,
    hist: Arc<History>,
    shard: String,
    interval: Duration,
    linger: Duration,
    stop: Arc<std::sync::atomic::AtomicBool>,
    receipts: Arc<Receipts>,
    wake: Receiver<()>,
) {
    let linger_ms = linger.as_millis() as u64;
    let mut last_prune: Option<std::time::Instant> = None;
    loop {
        let stopping = stop.load(std::sync::atomic::Ordering::Relaxed);
        history_round(&agg, &mut store, &hist, &shard, linger_ms, &receipts);
        if stopping {
            break;
        }
        if last_prune.is_none_or(|t| t.elapsed() >= crate::defaults::PRUNE_EVERY) {
            if let Some(st) = store.as_mut() {
                let before =
                    unix_ms().saturating_sub(crate::defaults::PATH_RETENTION.as_millis() as u64);
                match st.prune_paths(before) {
                    Ok(n) if n > 0 => {
                        tracing::info!(paths = n, "pruned flown paths past their retention")
                    }
                    Ok(_) => {}
                    Err(e) => tracing::warn!("pruning paths: {e}"),
                }
                last_prune = Some(std::time::Instant::now());
            }
        }
        let up = hist.status.lock().map(|s| s.up).unwrap_or(true);
        let wait = if up {
            interval
        } else {
            crate::defaults::DB_RETRY.max(interval)
        };
        // Until the interval is over, a receipt wants a commit, or a stop (checked often).
        let until = std::time::Instant::now() + wait;
        while !stop.load(std::sync::atomic::Ordering::Relaxed) {
            let left = until.saturating_duration_since(std::time::Instant::now());
            if left.is_zero() {
                break;
            }
            match wake.recv_timeout(left.min(Duration::from_millis(50))) {
                Ok(()) if up => break,
                Ok(()) | Err(std::sync::mpsc::RecvTimeoutError::Timeout) => {}
                Err(std::sync::mpsc::RecvTimeoutError::Disconnected) => {
                    std::thread::sleep(left.min(Duration::from_millis(50)))
                }
            }
        }
    }
}

/// Opens the history at start: the database (creating the SQLite file), the older JSON
/// state imported once, the flights in progress and the counters resumed. A PostgreSQL that
/// does not answer is retried by the writer meanwhile; any other failure (a file that is not
/// a database, a newer schema, a read-only folder) stops the start, naming the database.
pub(super) fn open_history(
    agg: &mut Aggregator,
    spec: &DbSpec,
    state_dir: Option<&Path>,
    shard: &str,
) -> Result<Option<Store>, TelemetryError> {
    let mut store = match Store::open(spec, true) {
        Ok(s) => s,
        Err(e @ crate::store::StoreError::Db { .. }) if matches!(spec, DbSpec::Postgres(_)) => {
            tracing::error!(
                "{e}: starting without it, retrying every {:?}",
                crate::defaults::DB_RETRY
            );
            return Ok(None);
        }
        Err(e) => return Err(e.into()),
    };
    if let Some(st) = store.service_state(shard)? {
        match serde_json::from_str::<ServiceState>(&st) {
            Ok(s) => agg.restore_state(&s),
            Err(e) => tracing::error!(
                db = store.name(),
                "saved service state does not read, counters start at 0: {e}"
            ),
        }
    }
    let resumed = store.in_progress(shard)?;
    if !resumed.is_empty() {
        tracing::info!(
            flights = resumed.len(),
            db = store.name(),
            "resuming flights in progress"
        );
    }
    for f in &resumed {
        agg.restore_flight(f);
    }
    if let Some(d) = state_dir {
        import_json_state(agg, &mut store, &d.join(STATE_FILE), shard)?;
    }
    Ok(Some(store))
}

/// Imports the JSON state of an older version once: its ended flights become rows, its
/// flights in progress resume in memory, its counters carry on; the file is then renamed
/// `fleet-state.json.imported-<time>` (kept, never deleted). One that does not parse is
/// moved aside as before.
pub(super) fn import_json_state(
    agg: &mut Aggregator,
    store: &mut Store,
    path: &Path,
    shard: &str,
) -> Result<(), TelemetryError> {
    let (Some(saved), _) = load_state_or_set_aside(path) else {
        return Ok(());
    };
    let at = saved.generated_unix_s.saturating_mul(1000);
    let (ended, live): (Vec<FlightReport>, Vec<FlightReport>) = saved
        .flights
        .iter()
        .cloned()
        .map(|mut f| {
            if f.has_ended() || f.state.is_final() {
                f.ended_unix_ms.get_or_insert(at);
            }
            f
        })
        .partition(|f| f.ended_unix_ms.is_some());
    store.write(shard, &ended, &[])?;
    let rest = FleetReport {
        flights: live,
        ..saved.clone()
    };
    agg.restore(&rest);
    let stamp = unix_ms() / 1000;
    let mut to = path.as_os_str().to_owned();
    to.push(format!(".imported-{stamp}"));
    std::fs::rename(path, &to).map_err(|e| TelemetryError::State {
        path: path.into(),
        message: format!("imported into {}, but cannot be renamed: {e}", store.name()),
    })?;
    tracing::info!(
        ended = ended.len(),
        in_progress = rest.flights.len(),
        db = store.name(),
        renamed = %PathBuf::from(&to).display(),
        "imported the JSON state of an older version"
    );
    Ok(())
}
