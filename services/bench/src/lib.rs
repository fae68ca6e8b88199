//! skylane's benchmarks: the bodies of `skylane bench drone|sim|model` and `skylane fleet
//! bench ...`, one module per subject. Each prints its figures (and, where asked, one JSON
//! object) and its ratios against a baseline measured in the same run; speed targets live
//! here, never in timed unit tests.
//!
//! The argument structs are clap's (`#[derive(clap::Args)]`), so that the command line's
//! `--help` is written once, next to the code that reads the flags; the `skylane` binary
//! only names them.

pub mod backbone;
pub mod dashboard;
pub mod drone;
pub mod fleet;
pub mod mavlink;
pub mod model;
pub mod procfs;
pub mod sim;
mod step_profile;

use anyhow::{Context, Result};
use std::time::Duration;

/// How long a benchmark waits to reach a service it started.
pub const SERVICE_WAIT: Duration = Duration::from_secs(3);

/// The median of the finite values of `v` (the upper one of an even count); NaN when none
/// is finite.
pub fn median(v: &[f64]) -> f64 {
    let mut s: Vec<f64> = v.iter().copied().filter(|x| x.is_finite()).collect();
    s.sort_by(f64::total_cmp);
    s.get(s.len() / 2).copied().unwrap_or(f64::NAN)
}

/// The `q`-quantile (0 ≤ q ≤ 1) of `sorted` (ascending) by the nearest rank: the value at
/// index round((n − 1)·q); NaN when empty. The benches' one percentile.
pub fn percentile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let i = ((sorted.len() - 1) as f64 * q.clamp(0.0, 1.0)).round() as usize;
    sorted[i.min(sorted.len() - 1)]
}

/// A latency's spread over a run: p50, p99 and the largest of its finite samples (NaN, so
/// `null` in JSON, when there are none).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Spread {
    /// The median ([`percentile`] 0.5).
    pub p50: f64,
    /// [`percentile`] 0.99.
    pub p99: f64,
    /// The largest sample.
    pub max: f64,
    /// How many finite samples.
    pub samples: usize,
}

impl Spread {
    /// The spread of the finite values of `v`.
    pub fn of(v: &[f64]) -> Self {
        let mut s: Vec<f64> = v.iter().copied().filter(|x| x.is_finite()).collect();
        s.sort_by(f64::total_cmp);
        Self {
            p50: percentile(&s, 0.5),
            p99: percentile(&s, 0.99),
            max: s.last().copied().unwrap_or(f64::NAN),
            samples: s.len(),
        }
    }

    /// The same spread with every figure multiplied by `k` (a change of unit).
    pub fn scaled(self, k: f64) -> Self {
        Self {
            p50: self.p50 * k,
            p99: self.p99 * k,
            max: self.max * k,
            ..self
        }
    }

    /// Adds `{name}_p50_{unit}`, `{name}_p99_{unit}`, `{name}_max_{unit}` and
    /// `{name}_samples` to the JSON object `obj` (nothing when `obj` is not an object).
    pub fn put(&self, obj: &mut serde_json::Value, name: &str, unit: &str) {
        if let Some(m) = obj.as_object_mut() {
            m.insert(format!("{name}_p50_{unit}"), serde_json::json!(self.p50));
            m.insert(format!("{name}_p99_{unit}"), serde_json::json!(self.p99));
            m.insert(format!("{name}_max_{unit}"), serde_json::json!(self.max));
            m.insert(format!("{name}_samples"), serde_json::json!(self.samples));
        }
    }
}

/// A Tokio runtime for a benchmark's Zenoh clients.
pub fn runtime() -> Result<tokio::runtime::Runtime> {
    tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .context("tokio runtime")
}

/// A Zenoh session configured by skylane's one builder.
pub async fn open_client(s: &skylane_zenoh::ZenohSettings) -> Result<zenoh::Session> {
    let cfg = s.build()?;
    zenoh::open(cfg)
        .await
        .map_err(|e| anyhow::anyhow!("zenoh: {e}"))
}

#[cfg(test)]
mod tests {
    #[test]
    fn median_is_the_middle_of_the_finite_values() {
        assert_eq!(super::median(&[3.0, 1.0, 2.0]), 2.0);
        assert_eq!(super::median(&[4.0, 1.0, 3.0, 2.0]), 3.0);
        assert_eq!(super::median(&[f64::NAN, 5.0]), 5.0);
        assert!(super::median(&[]).is_nan());
    }

    #[test]
    fn percentile_is_the_nearest_rank() {
        let v: Vec<f64> = (1..=100).map(f64::from).collect();
        assert_eq!(super::percentile(&v, 0.5), 51.0);
        assert_eq!(super::percentile(&v, 0.99), 99.0);
        assert_eq!(super::percentile(&v, 1.0), 100.0);
        assert_eq!(super::percentile(&v, 0.0), 1.0);
        assert_eq!(super::percentile(&[7.0], 0.99), 7.0);
        assert!(super::percentile(&[], 0.5).is_nan());
    }

    #[test]
    fn a_spread_orders_its_figures_and_skips_what_is_not_finite() {
        let s = super::Spread::of(&[5.0, f64::NAN, 1.0, 3.0, f64::INFINITY, 2.0, 4.0]);
        assert_eq!((s.p50, s.p99, s.max, s.samples), (3.0, 5.0, 5.0, 5));
        let ms = s.scaled(0.5);
        assert_eq!((ms.p50, ms.max, ms.samples), (1.5, 2.5, 5));
        let mut o = serde_json::json!({});
        ms.put(&mut o, "lat", "ms");
        assert_eq!(o["lat_p99_ms"], 2.5);
        assert_eq!(o["lat_samples"], 5);
        let mut o = serde_json::json!({});
        super::Spread::of(&[]).put(&mut o, "lat", "ms");
        assert!(o["lat_max_ms"].is_null() && o["lat_samples"] == 0);
    }
}
