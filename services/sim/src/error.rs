//! The simulator's typed errors.

use std::path::PathBuf;

/// Everything that can go wrong in the simulator.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    /// No graphics adapter (GPU or CPU driver) could be opened.
    #[error(
        "no graphics adapter found for the renderer ({detail}); on a machine without a GPU \
         install Mesa's CPU Vulkan driver: `sudo apt-get install mesa-vulkan-drivers` \
         (Debian/Ubuntu), then retry"
    )]
    NoAdapter {
        /// What wgpu said.
        detail: String,
    },
    /// The adapter was found but a device could not be created on it.
    #[error("the graphics adapter `{adapter}` refused to open a device: {detail}")]
    Device {
        /// The adapter's name.
        adapter: String,
        /// What wgpu said.
        detail: String,
    },
    /// A rendering or read-back step failed.
    #[error("rendering failed: {0}")]
    Render(String),
    /// The camera size is zero, too large or of an absurd aspect ratio.
    #[error("invalid camera size {width}x{height}: {reason}")]
    InvalidCamera {
        /// Requested width, pixels.
        width: u32,
        /// Requested height, pixels.
        height: u32,
        /// Why it is refused.
        reason: String,
    },
    /// The route does not fit the world generator's limits.
    #[error("route `{route}` does not fit in a world: {reason}")]
    RouteTooLarge {
        /// The route's name.
        route: String,
        /// Why.
        reason: String,
    },
    /// A pose lies outside the generated world.
    #[error(
        "position ({x:.2}, {y:.2}) lies outside the world of route `{route}` \
         (x in [{min_x:.1}, {max_x:.1}], y in [{min_y:.1}, {max_y:.1}])"
    )]
    OutsideWorld {
        /// The route's name.
        route: String,
        /// East, metres.
        x: f64,
        /// North, metres.
        y: f64,
        /// World bounds.
        min_x: f64,
        /// World bounds.
        max_x: f64,
        /// World bounds.
        min_y: f64,
        /// World bounds.
        max_y: f64,
    },
    /// A pose has a non-finite component.
    #[error("pose is not finite: {0:?}")]
    NonFinitePose(skylane_core::Pose),
    /// An invalid configuration value.
    #[error("invalid configuration: {0}")]
    Config(String),
    /// Writing an output file failed.
    #[error("cannot write {path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// Writing the dataset failed.
    #[error("dataset: {0}")]
    Dataset(String),
}

/// The simulator's result type.
pub type Result<T, E = SimError> = std::result::Result<T, E>;
