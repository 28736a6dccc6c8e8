//! The crate's error types: [`ProtocolError`] for one bad request (sent back as the error frame) and
//! [`ServeError`] for the server itself.

use crate::msgpack::DecodeError;

/// Why one request frame was refused; its `Display` is the single line sent in the error text frame.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ProtocolError {
    #[error("bad request: {0}")]
    Msgpack(DecodeError),
    #[error("bad request: expected a msgpack map of str keys (observation/image, prompt, ...), got {0}")]
    NotAMap(String),
    #[error(
        "bad request: missing key '{0}' (expected observation/image: uint8 [H, W, 3], prompt: str; optional \
         observation/wrist_image, observation/state)"
    )]
    MissingKey(String),
    #[error("bad request: '{key}': {msg}")]
    BadValue { key: String, msg: String },
    #[error(
        "bad request: frame of {size} bytes exceeds the server's limit of {max} bytes (ServeConfig.max_frame_bytes)"
    )]
    TooLarge { size: usize, max: usize },
    #[error("bad request: expected a binary msgpack frame, got a text frame")]
    TextFrame,
}

/// Errors of the server as a whole (binding, configuration) and of inference.
#[derive(Debug, thiserror::Error)]
pub enum ServeError {
    #[error("cannot bind {addr}: {source}")]
    Bind { addr: String, source: std::io::Error },
    #[error("invalid serve config: {0}")]
    Config(String),
    #[error("accept failed: {0}")]
    Accept(std::io::Error),
    #[error("inference failed: {0}")]
    Inference(String),
    #[error("server overloaded: {0} requests already queued for inference")]
    Overloaded(usize),
    #[error("inference worker stopped")]
    WorkerGone,
    #[error("chunk execution: {0}")]
    Chunk(String),
    /// The server answered with an error line (a text frame), as openpi_client's `RuntimeError`.
    #[error("server error: {0}")]
    Remote(String),
    /// The client side of [`crate::client::PolicyClient`] failed (connect, handshake, socket, bad reply).
    #[error("client: {0}")]
    Client(String),
}

/// Makes client-supplied text safe for a one-line error: control characters escaped, at most `max` chars.
pub fn one_line(s: &str, max: usize) -> String {
    let mut out = String::new();
    for (i, c) in s.chars().enumerate() {
        if i == max {
            out.push('…');
            break;
        }
        if c.is_control() {
            out.extend(c.escape_default());
        } else {
            out.push(c);
        }
    }
    out
}
