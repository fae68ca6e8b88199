//! # skylane-eval
//!
//! Closed-loop evaluation in the simulator, measured the way the paper's Table 2 is, and the
//! whole experiment of `skylane reproduce`. The drone starts at the route's first waypoint
//! (or displaced, with `random_start`), and each step of the one flight loop
//! ([`skylane_flight::fly`]) the camera renders a frame, a [`Pilot`] answers with a yaw
//! command, the simulator moves the drone and tests it against the world; the flight ends by
//! the core crate's strict completion rule (every waypoint in order, no collision, no drift,
//! in time).
//!
//! ```text
//! Route ─▶ World ─▶ SimCamera ──frame──▶ Pilot (model | oracle | dead reckoning)
//!             ▲                                 │ yaw
//!             └──────── SimFlight ◀─────────────┘   (collisions: skylane_sim::Collider)
//!                          │ pose, contact
//!                          ├─▶ OnlineMetrics (MWMD, MCTD, XTD, waypoints, outcome)
//!                          └─▶ flight log (MCAP, the drones' layout)
//! report: per run → SeriesStats (completion rate + Wilson CI, outcomes, means, p50/p90)
//! reproduce: plan → datasets → models → evaluations (cached by code version) → results page
//! ```
//!
//! Baselines bracket every figure: the [`OraclePilot`] steers with the true pose (the best
//! any controller can do with this motion model), and the [`DeadReckoningPilot`] steers
//! from its start pose with a drifting gyro (what a GPS-denied drone without vision does).

pub mod pilots;
pub mod plot;
pub mod report;
pub mod reproduce;
pub mod run;
pub mod stats;

pub use pilots::{DeadReckoningPilot, ModelPilot, Observation, OraclePilot, Pilot};
pub use report::{EvalReport, PilotReport, RunReport, SeriesStats};
pub use run::{fly, start_pose, EvalConfig, FlightOutcome, Judge};

/// The code that flies and judges an evaluation, recorded in every report.
#[derive(Debug, Clone, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct CodeVersion {
    /// sha256 over the sources of the simulator, the flight loop, eval, the core's metrics,
    /// labels, parameters and routes, and the models' inference code (see `build.rs`). Two
    /// evaluations with equal digests were flown by the same code.
    pub flight_code_sha256: String,
    /// The git commit the binary was built from (`+dirty`: with uncommitted changes to those
    /// sources).
    pub git_commit: String,
}

/// Reads a JSON file, naming it in the error.
pub(crate) fn read_json<T: for<'de> serde::Deserialize<'de>>(
    path: &std::path::Path,
) -> Result<T, EvalError> {
    let bytes = std::fs::read(path).map_err(|source| EvalError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    serde_json::from_slice(&bytes)
        .map_err(|e| EvalError::Config(format!("{}: {e}", path.display())))
}

/// Writes pretty JSON through a temporary file and a rename (parent folders created), so a
/// reader never sees half a file.
pub(crate) fn write_json<T: serde::Serialize>(
    path: &std::path::Path,
    v: &T,
) -> Result<(), EvalError> {
    let json = serde_json::to_vec_pretty(v)
        .map_err(|e| EvalError::Config(format!("{}: {e}", path.display())))?;
    write_whole(path, &json)
}

/// Writes a file through a temporary file beside it and a rename (parent folders created),
/// so a reader, or a writer stopped part-way, never leaves half a file.
pub(crate) fn write_whole(path: &std::path::Path, bytes: &[u8]) -> Result<(), EvalError> {
    let io = |source| EvalError::Io {
        path: path.to_path_buf(),
        source,
    };
    if let Some(d) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(d).map_err(io)?;
    }
    let mut tmp = path.as_os_str().to_owned();
    tmp.push(".partial");
    let tmp = std::path::PathBuf::from(tmp);
    std::fs::write(&tmp, bytes).map_err(io)?;
    std::fs::rename(&tmp, path).map_err(io)
}

/// This build's [`CodeVersion`].
pub fn code_version() -> CodeVersion {
    CodeVersion {
        flight_code_sha256: env!("SKYLANE_FLIGHT_CODE_SHA256").to_string(),
        git_commit: env!("SKYLANE_GIT_COMMIT").to_string(),
    }
}

/// Errors of closed-loop evaluation.
#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    /// The simulator failed (world generation, rendering).
    #[error(transparent)]
    Sim(#[from] skylane_sim::SimError),
    /// The model failed to load or run.
    #[error(transparent)]
    Model(#[from] skylane_models::ModelError),
    /// The flight loop failed (camera, motion, flight log).
    #[error(transparent)]
    Flight(#[from] skylane_flight::FlightError),
    /// Camera or motion failed outside a flight.
    #[error(transparent)]
    Platform(#[from] skylane_flight::PlatformError),
    /// The flight log failed.
    #[error(transparent)]
    Log(#[from] skylane_flight::FlightLogError),
    /// File-system error on a named path.
    #[error("{path}: {source}")]
    Io {
        /// The path.
        path: std::path::PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// The model was trained for another route.
    #[error("model {model} was trained for route `{model_route}`, not `{route}`")]
    WrongRoute {
        /// The model's folder.
        model: String,
        /// The route it was trained for.
        model_route: String,
        /// The route asked for.
        route: String,
    },
    /// Plotting failed.
    #[error("plot {path}: {message}")]
    Plot {
        /// The PNG's path.
        path: std::path::PathBuf,
        /// What went wrong.
        message: String,
    },
    /// A bad setting.
    #[error("{0}")]
    Config(String),
}
