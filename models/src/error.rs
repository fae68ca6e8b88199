//! Typed errors of the models crate. Every variant says what is wrong and, where there is
//! one, which file or tensor.

use std::path::PathBuf;

/// Why a weights file, a model artifact, a dataset or a training run was refused.
#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    /// A file could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The underlying error.
        source: std::io::Error,
    },
    /// An ONNX file is malformed (bad protobuf, unsupported tensor encoding).
    #[error("ONNX: {0}")]
    Onnx(String),
    /// A weights file lacks a tensor the network needs.
    #[error("weights: missing tensor `{0}`")]
    MissingTensor(String),
    /// A tensor has the wrong shape.
    #[error("weights: tensor `{name}` has shape {found:?}, expected {expected}")]
    Shape {
        /// The tensor.
        name: String,
        /// The shape found.
        found: Vec<usize>,
        /// What was expected, in words.
        expected: String,
    },
    /// A tensor has the wrong element type.
    #[error("weights: tensor `{name}` has dtype {found}, expected float32")]
    Dtype {
        /// The tensor.
        name: String,
        /// The dtype found.
        found: String,
    },
    /// A tensor's data is shorter or longer than its shape says (e.g. a truncated file).
    #[error("weights: tensor `{name}` holds {found} bytes, its shape needs {expected}")]
    Truncated {
        /// The tensor.
        name: String,
        /// Bytes found.
        found: usize,
        /// Bytes needed.
        expected: usize,
    },
    /// A safetensors file could not be parsed.
    #[error("{path}: not a valid safetensors file: {message}")]
    Safetensors {
        /// The file.
        path: PathBuf,
        /// The parser's message.
        message: String,
    },
    /// A weights file of a format this build does not import.
    #[error("{0}: unknown weights format (expected .onnx or .safetensors)")]
    UnknownFormat(PathBuf),
    /// A manifest is invalid or does not match what it is loaded with.
    #[error("manifest {path}: {message}")]
    Manifest {
        /// The manifest file.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
    /// A manifest of a format version this build does not read.
    #[error(transparent)]
    Version(#[from] skylane_core::wire::VersionError),
    /// A head was trained on another backbone than the one it is loaded with.
    #[error("head was trained on backbone sha256 {expected}, but the backbone given is {found}")]
    BackboneMismatch {
        /// sha256 the manifest names.
        expected: String,
        /// sha256 of the backbone given.
        found: String,
    },
    /// A file's content does not match the sha256 recorded for it.
    #[error("{path}: sha256 {found} does not match the recorded {expected}")]
    Checksum {
        /// The file.
        path: PathBuf,
        /// Recorded sha256.
        expected: String,
        /// Computed sha256.
        found: String,
    },
    /// The backbone store has no backbone (run the set-up) or not the one asked for.
    #[error("model store {store}: {message}")]
    Store {
        /// The store's root.
        store: PathBuf,
        /// What is missing.
        message: String,
    },
    /// ONNX Runtime could not be loaded or failed.
    #[error("ONNX Runtime: {0}")]
    Runtime(String),
    /// candle failed.
    #[error("candle: {0}")]
    Candle(#[from] candle_core::Error),
    /// Training data are unusable (empty, no labels, no validation paths...).
    #[error("dataset: {0}")]
    Dataset(String),
    /// A loss became NaN or infinite.
    #[error("training diverged: {what} loss is {value} at epoch {epoch}")]
    NonFinite {
        /// Which loss (train/validation).
        what: &'static str,
        /// The value.
        value: f64,
        /// The epoch (from 1).
        epoch: usize,
    },
    /// An argument is out of range (input size, grid, window...).
    #[error("invalid {what}: {message}")]
    Invalid {
        /// The argument.
        what: &'static str,
        /// Why.
        message: String,
    },
    /// The loss curve could not be plotted.
    #[error("plot: {0}")]
    Plot(String),
}

impl ModelError {
    /// An I/O error on `path`.
    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        ModelError::Io {
            path: path.into(),
            source,
        }
    }
}

impl From<ort::Error> for ModelError {
    fn from(e: ort::Error) -> Self {
        ModelError::Runtime(e.to_string())
    }
}
