//! The ingest thread: what Zenoh's callbacks queue (samples, liveliness, rollout states,
//! receipt queries) taken into the aggregator in order, and the receipt answers deferred
//! until the history has committed what they cover.

use super::aggregator::worth_logging;
use super::aggregator::Aggregator;
use super::aggregator::SampleError;
use super::lock;
use crate::fair::SampleGate;
use skylane_core::keys;
use skylane_core::wire::ReceiptQuery;
use std::sync::mpsc::Receiver;
use std::sync::mpsc::SyncSender;
use std::sync::mpsc::TrySendError;
use std::sync::Arc;
use std::sync::Mutex;
use std::time::Duration;
use zenoh::Wait as _;

/// What Zenoh's callbacks hand the ingest thread.
pub(super) enum Input {
    Sample(String, Vec<u8>),
    /// A sample over the size limit (its size; the bytes are not copied).
    Oversized(usize),
    Alive(String, bool),
    /// A rollout state from the registry (key, payload).
    Rollout(String, Vec<u8>),
    /// A drone's receipt query (answered in order behind the samples before it).
    Receipt(zenoh::query::Query),
}

/// Queues `input`; counts it when the queue is full (Zenoh's threads never wait).
pub(super) fn offer(tx: &SyncSender<Input>, overflow: &std::sync::atomic::AtomicU64, input: Input) {
    if let Err(TrySendError::Full(_)) = tx.try_send(input) {
        let n = overflow.fetch_add(1, std::sync::atomic::Ordering::Relaxed) + 1;
        if worth_logging(n) {
            tracing::warn!(dropped = n, "telemetry ingest queue full: samples dropped");
        }
    }
}

/// The ingest thread: drains the queue into the aggregator until every sender is gone.
pub(super) fn ingest_loop(
    rx: Receiver<Input>,
    agg: Arc<Mutex<Aggregator>>,
    overflow: Arc<std::sync::atomic::AtomicU64>,
    gate: &SampleGate,
    receipts: Option<Arc<Receipts>>,
) {
    let mut last_throttle_check = std::time::Instant::now();
    for input in rx {
        let mut g = lock(&agg);
        let lost = overflow.swap(0, std::sync::atomic::Ordering::Relaxed);
        if lost > 0 {
            g.count_overload(lost);
        }
        if last_throttle_check.elapsed() >= Duration::from_millis(100) {
            last_throttle_check = std::time::Instant::now();
            for (drone, n) in gate.take_throttled() {
                g.count_throttled(&drone, n);
            }
        }
        match input {
            Input::Sample(key, payload) => {
                let _ = g.ingest_bytes(&key, &payload);
            }
            Input::Oversized(bytes) => {
                let _ = g.drop_sample(SampleError::TooLarge { bytes });
            }
            Input::Alive(id, up) => {
                tracing::info!(drone = %id, alive = up, "liveliness");
                g.set_alive(&id, up);
            }
            Input::Rollout(key, payload) => {
                if let Err(e) = g.set_rollout(&key, &payload) {
                    tracing::warn!(key, "rollout state refused: {e}");
                }
            }
            Input::Receipt(q) => {
                let answer = receipt_answer(&g, &q);
                drop(g);
                match &receipts {
                    // Answered once what it covers is committed: a drone told "nothing
                    // missing" never has its flight lost by a crash of the service.
                    Some(r) if r.defer(q.clone(), answer.clone()) => {}
                    _ => answer_receipt(&q, answer),
                }
            }
        }
    }
}

/// Most receipt answers waiting for a commit; beyond, one is answered at once.
pub const MAX_DEFERRED_RECEIPTS: usize = 4096;

/// Receipt answers waiting for the history writer's next commit, and the wake-up that makes
/// it commit at once.
/// A receipt query and the answer (or the refusal) it gets once the history has committed.
pub(super) type DeferredReceipt = (zenoh::query::Query, Result<Vec<u8>, String>);

pub(super) struct Receipts {
    pub(super) waiting: Mutex<Vec<DeferredReceipt>>,
    pub(super) wake: Mutex<SyncSender<()>>,
}

impl Receipts {
    /// Queues an answer for after the next commit and wakes the writer; false when the
    /// queue is full (answer it now).
    pub(super) fn defer(&self, q: zenoh::query::Query, answer: Result<Vec<u8>, String>) -> bool {
        let mut w = self.waiting.lock().unwrap_or_else(|p| p.into_inner());
        if w.len() >= MAX_DEFERRED_RECEIPTS {
            return false;
        }
        w.push((q, answer));
        drop(w);
        let _ = self
            .wake
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .try_send(());
        true
    }

    /// The answers queued so far.
    pub(super) fn take(&self) -> Vec<(zenoh::query::Query, Result<Vec<u8>, String>)> {
        std::mem::take(&mut *self.waiting.lock().unwrap_or_else(|p| p.into_inner()))
    }
}

/// The answer to a drone's receipt query, or why there is none. The drone is the one the
/// key names (the router lets each drone query only its own key).
pub(super) fn receipt_answer(agg: &Aggregator, q: &zenoh::query::Query) -> Result<Vec<u8>, String> {
    let key = q.key_expr().as_str();
    let drone = key
        .strip_prefix(keys::TELEMETRY_RECEIPT_ALL.trim_end_matches('*'))
        .filter(|d| !d.is_empty() && !d.contains(['/', '*', '$']))
        .ok_or_else(|| format!("receipt query on {key:?}: not one drone's key"))?;
    let payload = q.payload().map(|p| p.to_bytes()).unwrap_or_default();
    let rq = ReceiptQuery::parse(&payload).map_err(|e| e.to_string())?;
    serde_json::to_vec(&agg.receipt(drone, &rq.flight_id)).map_err(|e| e.to_string())
}

/// Replies to a receipt query (from the ingest thread; a reply is one message, not a wait).
pub(super) fn answer_receipt(q: &zenoh::query::Query, answer: Result<Vec<u8>, String>) {
    match answer {
        Ok(body) => {
            if let Err(e) = q.reply(q.key_expr().clone(), body).wait() {
                tracing::debug!("receipt reply failed: {e}");
            }
        }
        Err(e) => tracing::debug!("receipt query ignored: {e}"),
    }
}
