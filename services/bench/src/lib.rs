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
pub mod model;
pub mod procfs;
pub mod sim;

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
}
