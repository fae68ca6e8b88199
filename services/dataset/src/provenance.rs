//! Where a dataset's frames came from, when they were not flown along the navigation
//! envelope: a dataset built from flight logs (`skylane dataset from-flights`) names, in its
//! [`DatasetMeta::extra`](crate::DatasetMeta::extra) entry [`META_EXTRA_FLIGHTS`], each flight
//! it labelled and the dataset `path` index its frames carry; a frame's `step` is the step of
//! that flight it was captured at and its `time_s` the flight time. So every frame traces
//! back to one step of one flight log.

use serde::{Deserialize, Serialize};

/// Key in [`DatasetMeta::extra`](crate::DatasetMeta::extra) holding the JSON list of
/// [`FlightSource`]s of a dataset built from flights.
pub const META_EXTRA_FLIGHTS: &str = "flights";
/// Key in [`DatasetMeta::extra`](crate::DatasetMeta::extra) saying what built the dataset
/// (`envelope` for `skylane collect`'s, absent in older ones; `flights` for flight logs).
pub const META_EXTRA_SOURCE: &str = "source";

/// Where the labelled pose of a flight's frames came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PoseSource {
    /// The simulator's true pose (flights flown in simulation: `eval`, a lock-step drone).
    SimulatorTruth,
    /// The pose a real drone logged (its autopilot's estimate). The log carries no quality
    /// figure for it, so these labels are only as good as that estimate.
    AutopilotEstimate,
}

/// One flight log a dataset's frames were taken from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FlightSource {
    /// The dataset `path` index of this flight's frames.
    pub path: u32,
    /// The drone that flew it.
    pub drone_id: String,
    /// The flight id (from the log's `/flight/info`).
    pub flight_id: String,
    /// File name of the flight log when the dataset was built.
    pub log_file: String,
    /// sha256 of the flight log's bytes (hex).
    pub log_sha256: String,
    /// sha256 of the model that flew it (from the log's commands; empty for a baseline).
    pub model_sha256: String,
    /// Frames taken from it.
    pub frames: u64,
    /// Where the labelled poses came from.
    pub pose_source: PoseSource,
    /// The flight log was cut short (a crash or a power cut): only its complete chunks were
    /// read.
    pub truncated: bool,
}

/// The flights of a dataset's metadata, if it was built from flights.
pub fn flight_sources(meta: &crate::DatasetMeta) -> Result<Vec<FlightSource>, String> {
    match meta.extra.get(META_EXTRA_FLIGHTS) {
        None => Ok(Vec::new()),
        Some(json) => serde_json::from_str(json)
            .map_err(|e| format!("dataset metadata `{META_EXTRA_FLIGHTS}`: {e}")),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sources_round_trip_through_the_metadata() {
        let src = FlightSource {
            path: 1,
            drone_id: "d".into(),
            flight_id: "f".into(),
            log_file: "f.mcap".into(),
            log_sha256: "ab".repeat(32),
            model_sha256: "cd".repeat(32),
            frames: 12,
            pose_source: PoseSource::SimulatorTruth,
            truncated: false,
        };
        let mut meta = crate::tests::meta_for_tests();
        assert!(flight_sources(&meta).expect("none").is_empty());
        meta.extra.insert(
            META_EXTRA_FLIGHTS.into(),
            serde_json::to_string(&vec![src.clone()]).expect("json"),
        );
        assert_eq!(flight_sources(&meta).expect("read"), vec![src]);
        meta.extra
            .insert(META_EXTRA_FLIGHTS.into(), "{not json".into());
        let e = flight_sources(&meta).expect_err("bad json");
        assert!(e.contains("flights"), "{e}");
    }
}
