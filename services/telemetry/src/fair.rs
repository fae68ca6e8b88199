//! Fair ingest: every drone gets its own token bucket for samples, ahead of the shared
//! ingest queue (Zenoh's callback takes a token or drops the sample and counts it against
//! that drone), and one for new flights. A drone over its rate is throttled, counted and
//! alerted (logged), never cut off: its bucket refills at its rate. One drone flooding its
//! key fills only its own bucket, so the shared queue keeps room for every other drone.

use crate::defaults::{
    FLIGHTS_PER_HOUR_PER_DRONE, FLIGHT_BURST_PER_DRONE, MAX_RATE_BUCKETS, SAMPLE_BURST_PER_DRONE,
    SAMPLE_RATE_PER_DRONE,
};
use std::collections::HashMap;
use std::sync::Mutex;

/// The per-drone rates.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RateLimits {
    /// Samples per second per drone, sustained.
    pub samples_per_s: f64,
    /// Samples at once above it.
    pub sample_burst: f64,
    /// New flights per hour per drone, sustained.
    pub flights_per_hour: f64,
    /// New flights at once above it.
    pub flight_burst: f64,
}

impl Default for RateLimits {
    fn default() -> Self {
        Self {
            samples_per_s: SAMPLE_RATE_PER_DRONE,
            sample_burst: SAMPLE_BURST_PER_DRONE,
            flights_per_hour: FLIGHTS_PER_HOUR_PER_DRONE,
            flight_burst: FLIGHT_BURST_PER_DRONE,
        }
    }
}

/// A token bucket: `burst` tokens at most, refilled at `rate` per second.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Bucket {
    tokens: f64,
    last_ms: u64,
    per_ms: f64,
    burst: f64,
}

impl Bucket {
    /// A full bucket.
    pub fn new(rate_per_s: f64, burst: f64, now_ms: u64) -> Self {
        let burst = burst.max(1.0);
        Self {
            tokens: burst,
            last_ms: now_ms,
            per_ms: rate_per_s.max(0.0) / 1000.0,
            burst,
        }
    }

    /// Takes one token at `now_ms`; false when there is none (the caller throttles).
    pub fn take(&mut self, now_ms: u64) -> bool {
        let dt = now_ms.saturating_sub(self.last_ms) as f64;
        self.last_ms = self.last_ms.max(now_ms);
        self.tokens = (self.tokens + dt * self.per_ms).min(self.burst);
        if self.tokens >= 1.0 {
            self.tokens -= 1.0;
            true
        } else {
            false
        }
    }
}

/// One drone's sample bucket and what it throttled.
#[derive(Debug)]
struct DroneRate {
    bucket: Bucket,
    throttled: u64,
}

/// The sample buckets of every drone, shared by Zenoh's callbacks.
#[derive(Debug)]
pub struct SampleGate {
    limits: RateLimits,
    drones: Mutex<HashMap<String, DroneRate>>,
    /// Throttled samples not yet handed to the aggregator, per drone.
    pending: Mutex<HashMap<String, u64>>,
}

/// The bucket shared by drones past [`MAX_RATE_BUCKETS`].
const OVERFLOW_BUCKET: &str = "\u{0}overflow";

impl SampleGate {
    /// Buckets at `limits`.
    pub fn new(limits: RateLimits) -> Self {
        Self {
            limits,
            drones: Mutex::new(HashMap::new()),
            pending: Mutex::new(HashMap::new()),
        }
    }

    /// Whether drone `drone`'s sample at `now_ms` may go to the shared queue; a throttled
    /// one is counted against the drone.
    pub fn admit(&self, drone: &str, now_ms: u64) -> bool {
        let mut m = self.drones.lock().unwrap_or_else(|p| p.into_inner());
        let key = if m.contains_key(drone) || m.len() < MAX_RATE_BUCKETS {
            drone
        } else {
            OVERFLOW_BUCKET
        };
        let l = self.limits;
        let r = m.entry(key.to_string()).or_insert_with(|| DroneRate {
            bucket: Bucket::new(l.samples_per_s, l.sample_burst, now_ms),
            throttled: 0,
        });
        if r.bucket.take(now_ms) {
            return true;
        }
        r.throttled += 1;
        let n = r.throttled;
        drop(m);
        if n.is_power_of_two() {
            tracing::warn!(
                drone = %drone.chars().take(64).collect::<String>(),
                throttled = n,
                rate = l.samples_per_s,
                burst = l.sample_burst,
                "drone over its sample rate: throttled"
            );
        }
        *self
            .pending
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .entry(key.to_string())
            .or_default() += 1;
        false
    }

    /// The throttled counts since the last call, per drone.
    pub fn take_throttled(&self) -> HashMap<String, u64> {
        std::mem::take(&mut *self.pending.lock().unwrap_or_else(|p| p.into_inner()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_bucket_allows_its_burst_then_its_rate() {
        let mut b = Bucket::new(10.0, 5.0, 0);
        assert_eq!((0..8).filter(|_| b.take(0)).count(), 5);
        // 100 ms at 10/s: one more.
        assert!(b.take(100));
        assert!(!b.take(100));
        // Never more than the burst after a long pause.
        assert_eq!((0..20).filter(|_| b.take(1_000_000)).count(), 5);
    }

    #[test]
    fn a_flooding_drone_is_throttled_alone_and_recovers() {
        let g = SampleGate::new(RateLimits {
            samples_per_s: 40.0,
            sample_burst: 100.0,
            ..Default::default()
        });
        // 20x its rate for 5 s: 800 samples/s from d1, 4/s from d2.
        let (mut d1, mut d2) = (0u64, 0u64);
        for ms in (0..5_000u64).step_by(1) {
            if ms % 10 < 8 && g.admit("d1", ms) {
                d1 += 1;
            }
            if ms % 250 == 0 && g.admit("d2", ms) {
                d2 += 1;
            }
        }
        assert_eq!(d2, 20, "the other drone loses nothing");
        // d1 got its burst and its rate, no more.
        assert!((299..=301).contains(&d1), "{d1}");
        let t = g.take_throttled();
        assert_eq!(t.get("d1").copied(), Some(4000 - d1));
        assert!(!t.contains_key("d2"));
        // Once it slows down it is admitted again.
        assert!(g.admit("d1", 10_000));
    }
}
