//! Server and request-validation settings.

/// Settings of [`crate::serve`] and of [`crate::decode_observation`].
#[derive(Debug, Clone)]
pub struct ServeConfig {
    /// Interface to bind (`127.0.0.1` by default; `0.0.0.0` for every interface).
    pub host: String,
    /// TCP port; 0 asks the OS for a free one (see [`crate::bind`] to learn it).
    pub port: u16,
    /// When set, the websocket handshake must carry `Authorization: Api-Key <key>` (openpi_client's header).
    pub api_key: Option<String>,
    /// Largest websocket message accepted, in bytes; a larger one gets an error frame and close 1011.
    pub max_frame_bytes: usize,
    /// Most observations (from different clients) fused into one `infer_batch` call; 1 disables batching.
    pub max_batch: usize,
    /// How long the inference worker waits for more requests to fill a batch, after the first arrives.
    pub batch_timeout_ms: u64,
    /// Resize (keeping aspect ratio, zero padding, as openpi's `image_tools.resize_with_pad`) images whose size
    /// differs from `expected_image`, instead of refusing them.
    pub resize_images: bool,
    /// Required image size `(height, width)` of `observation/image` and `observation/wrist_image`; `None`: any.
    pub expected_image: Option<(usize, usize)>,
    /// Required length of `observation/state`; `None`: any.
    pub expected_state_dim: Option<usize>,
    /// Prompt used when a request has no `prompt`; `None`: `prompt` is required.
    pub default_prompt: Option<String>,
    /// Concurrent websocket connections allowed; further ones wait in the accept queue.
    pub max_connections: usize,
    /// Requests queued for the inference worker before new ones are refused as overloaded.
    pub queue_capacity: usize,
    /// Tokio I/O threads used by [`crate::serve_blocking`] (inference has its own thread). 1 measured best on 2 cores.
    pub io_threads: usize,
    /// The server seed: a request without `noise_seed` gets [`crate::request_seed`]`(noise_seed, connection,
    /// request)`, connection = accept order from 0, request = index on that connection from 0.
    pub noise_seed: u64,
}

impl Default for ServeConfig {
    fn default() -> Self {
        Self {
            host: "127.0.0.1".into(),
            port: 8000,
            api_key: None,
            max_frame_bytes: 16 << 20,
            max_batch: 1,
            batch_timeout_ms: 2,
            resize_images: false,
            expected_image: None,
            expected_state_dim: None,
            default_prompt: None,
            max_connections: 256,
            queue_capacity: 1024,
            io_threads: 1,
            noise_seed: 0,
        }
    }
}
