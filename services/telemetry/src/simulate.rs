//! A stand-in fleet for tests and benchmarks: publishes [`TelemetrySample`]s of N drones
//! flying along a route's polyline (with a small deterministic weave) at a fixed rate, each
//! with its liveliness token, exactly as the drone side's publisher does on the wire.
//!
//! It can also stand in for a lossy link ([`SimSpec::lose`]): the samples named are not put
//! the first time, and are put when the ground asks for them again
//! (`skylane_core::wire::ResendRequest` on `keys::telemetry_resend`), as a drone answers;
//! at the end each drone asks the ground what it still lacks
//! (`skylane_zenoh::receipt::ask`), as a drone closing its link does, which brings the lost
//! samples after the last one put (no later sample shows them missing).

use skylane_core::keys;
use skylane_core::wire::{FlightState, ResendRequest, TelemetrySample, TELEMETRY_VERSION};
use skylane_core::{Pose, Route};
use skylane_zenoh::receipt::{MAX_RECEIPT_ROUNDS, RECEIPT_TIMEOUT};
use std::time::{Duration, Instant};
use zenoh::qos::CongestionControl;

/// Amplitude of the weave across the route, metres.
pub const WEAVE_AMPLITUDE_M: f64 = 0.5;

/// What to simulate.
#[derive(Debug, Clone)]
pub struct SimSpec {
    /// Drone ids.
    pub drones: Vec<String>,
    /// The route flown.
    pub route: Route,
    /// Flight id (the same for every drone; ids differ per drone anyway).
    pub flight_id: String,
    /// Samples per second per drone.
    pub rate_hz: f64,
    /// Sequence numbers to send: `first_seq..end_seq`.
    pub first_seq: u64,
    /// One past the last sequence number.
    pub end_seq: u64,
    /// Mark the last sample `Done`.
    pub finish: bool,
    /// Registry version and sha256 to report, if any.
    pub model: Option<(u64, String)>,
    /// Before the first sample, wait up to this long until every drone's publisher has a
    /// matching subscriber (so a test's first samples are not sent into the void).
    pub wait_for_subscriber: Option<Duration>,
    /// Sequence numbers not put the first time (every drone's), only when the ground asks
    /// for them again; after the last sample the run waits up to [`RESEND_ANSWER_WAIT`]
    /// until each followed by a sample put was asked for, then asks for a receipt (at most
    /// [`MAX_RECEIPT_ROUNDS`] times) for the rest.
    pub lose: Vec<u64>,
}

/// Longest a run with [`SimSpec::lose`] waits after its last sample for the ground to ask
/// for the samples it lost.
pub const RESEND_ANSWER_WAIT: Duration = Duration::from_secs(15);

/// Position at arc length `s` along the route, with the weave.
pub fn position(route: &Route, s: f64) -> (f64, f64, f64) {
    let mut left = s.max(0.0);
    let w = &route.waypoints;
    let legs = w.len().saturating_sub(1);
    for (i, seg) in w.windows(2).enumerate() {
        let d = seg[1] - seg[0];
        let len = d.norm();
        if left <= len || i + 1 == legs {
            let t = if len > 0.0 {
                (left / len).min(1.0)
            } else {
                0.0
            };
            let p = seg[0] + d * t;
            let n = if len > 0.0 {
                nalgebra::Vector2::new(d.y, -d.x) / len
            } else {
                nalgebra::Vector2::zeros()
            };
            let off = WEAVE_AMPLITUDE_M * (s * 0.7).sin();
            let yaw = d.x.atan2(d.y);
            return (p.x + n.x * off, p.y + n.y * off, yaw);
        }
        left -= len;
    }
    (w[0].x, w[0].y, 0.0)
}

/// The sample of `drone` at `seq`.
pub fn sample(spec: &SimSpec, drone: &str, seq: u64) -> TelemetrySample {
    let t = seq as f64 / spec.rate_hz.max(1e-9);
    let (x, y, yaw) = position(&spec.route, t * spec.route.speed_mps);
    let last = seq + 1 == spec.end_seq;
    TelemetrySample {
        format_version: TELEMETRY_VERSION,
        drone_id: drone.into(),
        flight_id: spec.flight_id.clone(),
        route: spec.route.name.clone(),
        seq,
        time_s: t,
        pose: Pose::new(x, y, spec.route.altitude_m, yaw),
        last_command_rad: Some(0.0),
        model_sha256: spec.model.as_ref().map(|m| m.1.clone()),
        model_version: spec.model.as_ref().map(|m| m.0),
        model_status: Default::default(),
        outcome: None,
        state: if last && spec.finish {
            FlightState::Done
        } else {
            FlightState::Flying
        },
    }
}

/// Figures of a simulation run.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SimStats {
    /// Samples published.
    pub published: u64,
    /// Wall time, seconds.
    pub elapsed_s: f64,
    /// Ticks that started late by more than one period (the publisher fell behind).
    pub late_ticks: u64,
    /// Lost samples put again because the ground asked for them (either way).
    pub resent: u64,
    /// Of those, the ones put again after a receipt query.
    pub resent_at_receipt: u64,
}

/// Publishes the simulated fleet on `session` (liveliness tokens held while it runs).
pub async fn run(session: &zenoh::Session, spec: &SimSpec) -> Result<SimStats, zenoh::Error> {
    let mut tokens = Vec::new();
    let mut pubs = Vec::new();
    let mut asks = Vec::new();
    for d in &spec.drones {
        if !spec.lose.is_empty() {
            asks.push(
                session
                    .declare_subscriber(keys::telemetry_resend(d))
                    .await?,
            );
        }
        tokens.push(
            session
                .liveliness()
                .declare_token(keys::drone_alive(d))
                .await?,
        );
        pubs.push(
            session
                .declare_publisher(keys::telemetry(d))
                .congestion_control(CongestionControl::Block)
                .await?,
        );
    }
    if let Some(limit) = spec.wait_for_subscriber {
        let deadline = Instant::now() + limit;
        for p in &pubs {
            while !p.matching_status().await?.matching() && Instant::now() < deadline {
                tokio::time::sleep(Duration::from_millis(20)).await;
            }
        }
    }
    let period = Duration::from_secs_f64(1.0 / spec.rate_hz.max(1e-9));
    let start = Instant::now();
    let mut published = 0u64;
    let mut late_ticks = 0u64;
    for (k, seq) in (spec.first_seq..spec.end_seq).enumerate() {
        let due = start + period * k as u32;
        let now = Instant::now();
        if due > now {
            tokio::time::sleep(due - now).await;
        } else if now - due > period {
            late_ticks += 1;
        }
        if spec.lose.contains(&seq) {
            continue;
        }
        for (d, p) in spec.drones.iter().zip(&pubs) {
            put_sample(p, spec, d, seq).await?;
            published += 1;
        }
    }
    let elapsed_s = start.elapsed().as_secs_f64();
    let (resent_on_request, mut owed) = answer_resends(spec, &pubs, &asks).await?;
    let resent_at_receipt = answer_receipts(session, spec, &pubs, &mut owed).await?;
    drop(tokens);
    Ok(SimStats {
        published,
        elapsed_s,
        late_ticks,
        resent: resent_on_request + resent_at_receipt,
        resent_at_receipt,
    })
}

/// Puts `drone`'s sample `seq` on its publisher, as JSON.
async fn put_sample(
    p: &zenoh::pubsub::Publisher<'_>,
    spec: &SimSpec,
    drone: &str,
    seq: u64,
) -> Result<(), zenoh::Error> {
    let json = serde_json::to_vec(&sample(spec, drone, seq))
        .map_err(|e| zenoh::Error::from(e.to_string()))?;
    p.put(json).await
}

/// Puts the samples `owed` that `req` asks for, and forgets them; returns how many.
async fn put_owed(
    p: &zenoh::pubsub::Publisher<'_>,
    spec: &SimSpec,
    drone: &str,
    owed: &mut Vec<u64>,
    req: &ResendRequest,
) -> Result<u64, zenoh::Error> {
    let mut n = 0;
    for seq in owed.iter().copied().filter(|s| req.wants(*s)) {
        put_sample(p, spec, drone, seq).await?;
        n += 1;
    }
    owed.retain(|s| !req.wants(*s));
    Ok(n)
}

/// Puts each lost sample again when the ground asks for it, until each drone's that a
/// later sample shows missing were asked for or [`RESEND_ANSWER_WAIT`] passed; returns how
/// many were put and what each drone still owes.
async fn answer_resends(
    spec: &SimSpec,
    pubs: &[zenoh::pubsub::Publisher<'_>],
    asks: &[zenoh::pubsub::Subscriber<
        zenoh::handlers::FifoChannelHandler<zenoh::sample::Sample>,
    >],
) -> Result<(u64, Vec<Vec<u64>>), zenoh::Error> {
    let mut resent = 0u64;
    let deadline = Instant::now() + RESEND_ANSWER_WAIT;
    // The ground can see a gap only below the last sample put.
    let last_put = (spec.first_seq..spec.end_seq)
        .rev()
        .find(|s| !spec.lose.contains(s));
    let visible = |s: &u64| last_put.is_some_and(|l| *s < l);
    let mut all_owed = Vec::new();
    for ((d, p), ask) in spec.drones.iter().zip(pubs).zip(asks) {
        let mut owed: Vec<u64> = spec
            .lose
            .iter()
            .copied()
            .filter(|s| (spec.first_seq..spec.end_seq).contains(s))
            .collect();
        owed.sort_unstable();
        owed.dedup();
        while owed.iter().any(visible) && Instant::now() < deadline {
            let left = deadline.saturating_duration_since(Instant::now());
            let Ok(Ok(q)) = tokio::time::timeout(left, ask.recv_async()).await else {
                break;
            };
            // `parse` refuses an oversized request before reading it.
            let Ok(req) = ResendRequest::parse(&q.payload().to_bytes()) else {
                continue;
            };
            if req.flight_id != spec.flight_id {
                continue;
            }
            resent += put_owed(p, spec, d, &mut owed, &req).await?;
        }
        all_owed.push(owed);
    }
    Ok((resent, all_owed))
}

/// Each drone that still owes samples asks the ground what it lacks and puts what it owes
/// of that, until the ground lacks nothing owed, nobody answers, or [`MAX_RECEIPT_ROUNDS`];
/// returns how many were put.
async fn answer_receipts(
    session: &zenoh::Session,
    spec: &SimSpec,
    pubs: &[zenoh::pubsub::Publisher<'_>],
    owed: &mut [Vec<u64>],
) -> Result<u64, zenoh::Error> {
    let mut resent = 0u64;
    for ((d, p), owed) in spec.drones.iter().zip(pubs).zip(owed.iter_mut()) {
        for _ in 0..MAX_RECEIPT_ROUNDS {
            if owed.is_empty() {
                break;
            }
            let (s, drone, flight) = (session.clone(), d.clone(), spec.flight_id.clone());
            let answer = tokio::task::spawn_blocking(move || {
                skylane_zenoh::receipt::ask(&s, &drone, &flight, RECEIPT_TIMEOUT)
            })
            .await
            .map_err(|e| zenoh::Error::from(e.to_string()))?;
            let Some(req) = answer else { break };
            if !owed.iter().any(|s| req.wants(*s)) {
                break;
            }
            resent += put_owed(p, spec, d, owed, &req).await?;
        }
    }
    Ok(resent)
}
