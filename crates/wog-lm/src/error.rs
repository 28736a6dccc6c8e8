//! The one error type of wog-lm.

use wog_nn::NnError;

/// Everything that can go wrong while loading or running a language model or tokenizer.
/// Every variant prints as one line that names the file (or input) and what was expected.
#[derive(Debug, thiserror::Error)]
pub enum LmError {
    #[error("{file}: {msg}")]
    Config { file: String, msg: String },
    #[error("{file}: {msg}")]
    Gguf { file: String, msg: String },
    #[error("{file}: tensor `{name}` is missing")]
    MissingTensor { file: String, name: String },
    #[error("{file}: tensor `{name}` has shape {got:?}, expected {expected:?}")]
    ShapeMismatch { file: String, name: String, got: Vec<i64>, expected: Vec<i64> },
    #[error("{file}: tensor `{name}`: {msg}")]
    Tensor { file: String, name: String, msg: String },
    #[error("tokenizer {file}: {msg}")]
    Tokenizer { file: String, msg: String },
    #[error("input {what}: {msg}")]
    Input { what: String, msg: String },
    #[error(transparent)]
    Nn(#[from] NnError),
}

pub type Result<T> = std::result::Result<T, LmError>;

pub(crate) fn config_err(file: impl std::fmt::Display, msg: impl Into<String>) -> LmError {
    LmError::Config { file: file.to_string(), msg: msg.into() }
}

pub(crate) fn input_err(what: impl Into<String>, msg: impl Into<String>) -> LmError {
    LmError::Input { what: what.into(), msg: msg.into() }
}
