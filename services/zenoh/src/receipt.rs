//! A drone's question at the end of a flight: what of the flight's telemetry does the
//! ground lack? A gap in a flight's sequence numbers shows only when a later sample
//! arrives, so the flight's last samples, if lost, are found only by asking. The drone
//! queries its own `keys::telemetry_receipt` with a [`ReceiptQuery`]; the telemetry service
//! answers with a [`ResendRequest`] naming its gaps and the open range past its newest
//! sample ([`ResendRequest::receipt`]), and the drone puts again what it holds of those.

use skylane_core::keys;
use skylane_core::wire::{ReceiptQuery, ResendRequest};
use std::time::Duration;
use zenoh::Wait;

/// Most receipt queries a drone makes at the end of a flight (each answered by putting
/// again what the ground lacks).
pub const MAX_RECEIPT_ROUNDS: u32 = 3;
/// Longest one receipt query waits for the telemetry service's answer.
pub const RECEIPT_TIMEOUT: Duration = Duration::from_secs(1);

/// Asks the telemetry service what it lacks of `drone_id`'s flight `flight_id`, waiting at
/// most `wait`. The first answer about that flight that parses; `None` when nobody answers
/// (no telemetry service, the router refuses the query, the time is up) or no answer
/// parses. Blocks the calling thread (use `spawn_blocking` from async code).
pub fn ask(
    session: &zenoh::Session,
    drone_id: &str,
    flight_id: &str,
    wait: Duration,
) -> Option<ResendRequest> {
    let body = serde_json::to_vec(&ReceiptQuery::new(flight_id)).ok()?;
    let replies = session
        .get(keys::telemetry_receipt(drone_id))
        .payload(body)
        .timeout(wait)
        .wait()
        .map_err(|e| tracing::debug!(error = %e, "receipt query not sent"))
        .ok()?;
    std::iter::from_fn(|| replies.recv().ok()).find_map(|r| {
        let s = r.into_result().ok()?;
        let p = s.payload();
        // A flood is refused before it is copied out of the transport.
        ResendRequest::check_size(p.len()).ok()?;
        ResendRequest::parse(&p.to_bytes())
            .ok()
            .filter(|req| req.flight_id == flight_id)
    })
}
