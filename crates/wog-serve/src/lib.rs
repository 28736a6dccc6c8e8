//! wog-serve: a policy server that speaks openpi's websocket + msgpack protocol exactly, so the unmodified
//! `openpi-client` (0.1.2) drives it; plus the request decoder/reply encoder and chunk-execution helpers.
//!
//! The policy is behind [`PolicyBackend`]; this crate does not depend on the engine. Wire format
//! (see `openpi_client/msgpack_numpy.py` and `websocket_client_policy.py`):
//! - on accept the server sends one binary msgpack map of metadata ([`ServerMetadata`]);
//! - each binary request is a map with str keys `observation/image` (uint8 `[H, W, 3]`), optional
//!   `observation/wrist_image` and `observation/state`, and `prompt`; arrays are maps with binary keys
//!   `__ndarray__`, `data`, `dtype`, `shape`;
//! - each reply is `{"actions": <float32 [horizon, action_dim]>, "server_timing": {"infer_ms", "prev_total_ms"},
//!   "policy_timing": {"infer_ms"}}` (`prev_total_ms` from the second reply on, as openpi);
//! - a bad request gets one text frame (one line; the client raises `RuntimeError`), then close 1011;
//! - an optional request key `noise_seed` (int) seeds the policy's noise for that request; without it the server
//!   assigns [`request_seed`]`(ServeConfig::noise_seed, connection, request)`, so answers never depend on batching;
//! - `GET /healthz` answers 200; with [`ServeConfig::api_key`] the upgrade needs `Authorization: Api-Key <key>`.

pub mod chunking;
pub mod client;
pub mod config;
pub mod error;
pub mod msgpack;
pub mod ndarray;
pub mod protocol;
pub mod server;
pub mod testing;
pub mod worker;

pub use chunking::{AdaptiveEnsembler, ReplanExecutor};
pub use client::PolicyClient;
pub use config::ServeConfig;
pub use error::{ProtocolError, ServeError};
pub use protocol::{
    decode_observation, decode_reply, encode_metadata, encode_observation, encode_reply, ActionChunk, ImageU8,
    MetaValue, Observation, Reply, ReplyTiming, ServerMetadata,
};
pub use server::{bind, request_seed, serve, serve_blocking, BoundServer, ServerHandle};
pub use worker::{BackendError, PolicyBackend};
