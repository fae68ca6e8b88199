//! # skylane-flywheel
//!
//! The fleet teaches itself (DAgger, Ross, Gordon and Bagnell 2011): a model trained only on
//! the navigation envelope has seen the route from near its paths; once it drifts it sees
//! frames it never trained on. The flywheel labels the states the model itself visits and
//! trains it again on them.
//!
//! ```text
//! flight logs (MCAP: every kept frame, its pose, its command)
//!   ─ flights ─▶ FlightFrames ─ from_flights (label rule on the logged pose) ─▶ dataset (MCAP)
//! envelope dataset + flights datasets ─ skylane_models::pipeline::train_datasets (warm start)
//!   ─▶ model_k+1 ─ iterate: fly, label, retrain, evaluate beside the oracle ─▶ records (JSON)
//! ```
//!
//! - [`flights`]: a flight log's kept frames with their poses and commands;
//! - [`from_flights`]: `skylane dataset from-flights`;
//! - [`iterate`]: `skylane flywheel`, the loop, with its per-iteration records.

pub mod defaults;
pub mod flights;
pub mod from_flights;
pub mod iterate;
pub mod table;

pub use flights::{read_flight_frames, FlightFrames, KeptFrame};
pub use from_flights::{dataset_from_flights, FromFlights};
pub use iterate::{
    flywheel, FlywheelRecord, FlywheelRequest, FlywheelSettings, IterationRecord, Stage,
};

use std::path::PathBuf;

/// Errors of the flywheel.
#[derive(Debug, thiserror::Error)]
pub enum FlywheelError {
    /// File system, on a named path.
    #[error("{path}: {source}")]
    Io {
        /// The path.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// A flight log that cannot be learnt from.
    #[error("flight log {path}: {message}")]
    FlightLog {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
    /// Writing or reading a dataset.
    #[error(transparent)]
    Dataset(#[from] skylane_dataset::DatasetError),
    /// Training or loading a model.
    #[error(transparent)]
    Model(#[from] skylane_models::ModelError),
    /// Flying (evaluation's flights).
    #[error(transparent)]
    Eval(#[from] skylane_eval::EvalError),
    /// The simulator (world, camera).
    #[error(transparent)]
    Sim(#[from] skylane_sim::SimError),
    /// The camera.
    #[error(transparent)]
    Platform(#[from] skylane_flight::PlatformError),
    /// A bad setting or request.
    #[error("{0}")]
    Config(String),
}
