//! # skylane-eval
//!
//! Closed-loop evaluation in the simulator, measured the way the paper's Table 2 is: the
//! drone starts at the route's first waypoint (or displaced, with `random_start`), and each
//! step the camera renders a frame, a [`Pilot`] answers with a yaw command, and the
//! simulator moves the drone; the flight ends by the core crate's completion rule.
//!
//! ```text
//! Route ─▶ World ─▶ SimCamera ──frame──▶ Pilot (model | oracle | dead reckoning)
//!             ▲                                 │ yaw
//!             └──────── SimMotion ◀─────────────┘
//!                          │ pose
//!                          ├─▶ OnlineMetrics (MWMD, MCTD, completion)
//!                          └─▶ flight log (MCAP: /drone/pose, /command)
//! ```
//!
//! Baselines bracket every figure: the [`OraclePilot`] steers with the true pose (the best
//! any controller can do with this motion model), and the [`DeadReckoningPilot`] steers
//! from its start pose with a drifting gyro (what a GPS-denied drone without vision does).

pub mod pilots;
pub mod plot;
pub mod report;
pub mod run;

pub use pilots::{DeadReckoningPilot, ModelPilot, Observation, OraclePilot, Pilot};
pub use report::{EvalReport, PilotReport, RunReport};
pub use run::{fly, start_pose, EvalConfig, FlightOutcome};

/// Errors of closed-loop evaluation.
#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    /// The simulator failed (world generation, rendering).
    #[error(transparent)]
    Sim(#[from] skylane_sim::SimError),
    /// The model failed to load or run.
    #[error(transparent)]
    Model(#[from] skylane_models::ModelError),
    /// Writing the flight log failed.
    #[error(transparent)]
    Log(#[from] skylane_dataset::DatasetError),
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
