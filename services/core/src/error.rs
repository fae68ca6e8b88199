//! Typed errors of the core crate.

use std::path::PathBuf;

/// Why a route could not be loaded or is not valid.
///
/// Every variant names the file (when the route came from one) and the field at fault.
#[derive(Debug, thiserror::Error)]
pub enum RouteError {
    /// The file could not be read (does not exist, no permission, ...).
    #[error("{path}: cannot read route file: {source}")]
    Read {
        /// The route file.
        path: PathBuf,
        /// The underlying I/O error.
        source: std::io::Error,
    },
    /// The file is not valid TOML, or does not match the schema (missing or unknown key,
    /// wrong type, unknown world kind).
    #[error("{path}: {message}")]
    Parse {
        /// The route file.
        path: PathBuf,
        /// The parser's message, which names the key and the line.
        message: String,
    },
    /// The file parsed but a field holds an invalid value.
    #[error("{path}: field `{field}`: {reason}")]
    Invalid {
        /// The route file (or `<inline>` for routes built in code).
        path: PathBuf,
        /// The offending field, e.g. `waypoints[3]`.
        field: String,
        /// What is wrong with it.
        reason: String,
    },
    /// A name that cannot be a route's (a path, an extension, other characters).
    #[error("`{name}` is not a route name (a-z, 0-9, `-` and `_` only)")]
    BadName {
        /// The name given (at most 64 characters of it).
        name: String,
    },
    /// A route name was given that is neither a file nor a route under the routes folder.
    #[error("route `{name}` not found: no such file, and no `{name}.toml` in {dir}")]
    NotFound {
        /// The name or path given.
        name: String,
        /// The routes folder that was searched.
        dir: PathBuf,
    },
}
