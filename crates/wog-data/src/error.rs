//! The crate's one error type: every variant prints as one line naming the file or input and the problem.

use std::fmt::Display;
use std::path::{Path, PathBuf};

#[derive(Debug, thiserror::Error)]
pub enum DataError {
    /// A file (or a directory) is missing, unreadable or does not hold what was expected.
    #[error("{}: {msg}", path.display())]
    File { path: PathBuf, msg: String },
    /// An argument or configuration value is invalid.
    #[error("{0}")]
    Input(String),
    /// A feature cache exists but was built from other weights or another dataset version.
    #[error("{}: stale feature cache ({reason}); rebuild it", path.display())]
    StaleCache { path: PathBuf, reason: String },
    /// The frozen encoder passed to the cache builder failed.
    #[error("encoder '{name}': {msg}")]
    Encoder { name: String, msg: String },
}

pub type Result<T> = std::result::Result<T, DataError>;

/// An error about `path`, one line.
pub(crate) fn file_err(path: impl AsRef<Path>, msg: impl Display) -> DataError {
    DataError::File { path: path.as_ref().to_path_buf(), msg: msg.to_string().replace('\n', " ") }
}

/// An error about an input value, one line.
pub(crate) fn input_err(msg: impl Display) -> DataError {
    DataError::Input(msg.to_string().replace('\n', " "))
}
