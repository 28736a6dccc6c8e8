//! The websocket server: openpi's `WebsocketPolicyServer` behaviour, in tokio.
//!
//! Per connection: optional API-key check on the HTTP upgrade, one binary metadata frame, then for each binary
//! observation frame one binary reply. Any bad frame gets one text frame holding one error line, then close
//! code 1011 (as openpi's server does); other connections are unaffected. `GET /healthz` on the same port
//! answers `200 OK`.

use std::net::SocketAddr;
use std::pin::Pin;
use std::sync::Arc;
use std::task::{Context, Poll};
use std::time::{Duration, Instant};

use futures_util::{SinkExt, StreamExt};
use tokio::io::{AsyncRead, AsyncReadExt, AsyncWrite, AsyncWriteExt, ReadBuf};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::{oneshot, Semaphore};
use tokio_tungstenite::tungstenite::error::{CapacityError, Error as WsError};
use tokio_tungstenite::tungstenite::protocol::frame::coding::CloseCode;
use tokio_tungstenite::tungstenite::protocol::{CloseFrame, WebSocketConfig};
use tokio_tungstenite::tungstenite::Message;
use tokio_tungstenite::WebSocketStream;

use crate::config::ServeConfig;
use crate::error::{ProtocolError, ServeError};
use crate::protocol::{decode_observation, encode_metadata, encode_reply, ReplyTiming};
use crate::worker::{InferenceQueue, PolicyBackend};

const MAX_HEAD_BYTES: usize = 16 * 1024;

/// splitmix64's finaliser: a bijective 64-bit mix.
fn mix64(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9e3779b97f4a7c15);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58476d1ce4e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d049bb133111eb);
    z ^ (z >> 31)
}

/// The noise seed the server gives request number `request` (from 0) of connection number `connection` (accept
/// order, from 0) when the request carries no `noise_seed`: `mix(mix(mix(server_seed) ^ connection) ^ request)`
/// with splitmix64's `mix`. It depends on neither timing nor batching, so a run is reproducible from the server
/// seed and the order clients connect in.
pub fn request_seed(server_seed: u64, connection: u64, request: u64) -> u64 {
    mix64(mix64(mix64(server_seed) ^ connection) ^ request)
}
const HEAD_TIMEOUT: Duration = Duration::from_secs(10);

/// A bound, not yet running server (lets tests bind port 0 and learn the port).
pub struct BoundServer {
    listener: TcpListener,
    addr: SocketAddr,
    cfg: Arc<ServeConfig>,
    backend: Arc<dyn PolicyBackend>,
    metadata: Arc<Vec<u8>>,
}

/// A server running on the tokio runtime; dropping the handle does not stop it, [`ServerHandle::shutdown`] does.
pub struct ServerHandle {
    addr: SocketAddr,
    stop: Option<oneshot::Sender<()>>,
    join: tokio::task::JoinHandle<Result<(), ServeError>>,
}

impl ServerHandle {
    pub fn local_addr(&self) -> SocketAddr {
        self.addr
    }

    /// Stops accepting connections (open ones finish on their own) and waits for the accept loop to end.
    pub async fn shutdown(mut self) -> Result<(), ServeError> {
        if let Some(s) = self.stop.take() {
            let _ = s.send(());
        }
        self.join.await.map_err(|e| ServeError::Config(format!("server task failed: {e}")))?
    }
}

/// Binds `cfg.host:cfg.port` (port 0: a free one). `expected_image` / `expected_state_dim` left at `None` take the
/// backend metadata's `image_size` / `state_dim`.
pub async fn bind(mut cfg: ServeConfig, backend: Arc<dyn PolicyBackend>) -> Result<BoundServer, ServeError> {
    let meta = backend.metadata();
    cfg.expected_image = cfg.expected_image.or(meta.image_size);
    cfg.expected_state_dim = cfg.expected_state_dim.or(meta.state_dim);
    if cfg.max_batch == 0 || cfg.max_connections == 0 || cfg.max_frame_bytes == 0 {
        return Err(ServeError::Config("max_batch, max_connections and max_frame_bytes must be >= 1".into()));
    }
    let want = format!("{}:{}", cfg.host, cfg.port);
    let listener = TcpListener::bind(&want).await.map_err(|source| ServeError::Bind { addr: want.clone(), source })?;
    let addr = listener.local_addr().map_err(|source| ServeError::Bind { addr: want, source })?;
    let metadata = Arc::new(encode_metadata(&meta));
    Ok(BoundServer { listener, addr, cfg: Arc::new(cfg), backend, metadata })
}

/// Binds and serves forever.
pub async fn serve(cfg: ServeConfig, backend: Arc<dyn PolicyBackend>) -> Result<(), ServeError> {
    bind(cfg, backend).await?.run().await
}

/// Builds a tokio runtime with `cfg.io_threads` I/O threads and serves forever (for binaries without tokio).
pub fn serve_blocking(cfg: ServeConfig, backend: Arc<dyn PolicyBackend>) -> Result<(), ServeError> {
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(cfg.io_threads.max(1))
        .thread_name("wog-serve-io")
        .enable_all()
        .build()
        .map_err(|e| ServeError::Config(format!("cannot start the tokio runtime: {e}")))?;
    rt.block_on(serve(cfg, backend))
}

impl BoundServer {
    pub fn local_addr(&self) -> SocketAddr {
        self.addr
    }

    /// Serves until the process ends.
    pub async fn run(self) -> Result<(), ServeError> {
        let (_keep, stop) = oneshot::channel();
        self.run_until(stop).await
    }

    /// Runs the server as a tokio task.
    pub fn spawn(self) -> ServerHandle {
        let addr = self.addr;
        let (tx, rx) = oneshot::channel();
        let join = tokio::spawn(self.run_until(rx));
        ServerHandle { addr, stop: Some(tx), join }
    }

    async fn run_until(self, mut stop: oneshot::Receiver<()>) -> Result<(), ServeError> {
        let cfg = self.cfg;
        // Each connection has at most one request in flight, so this capacity is never hit by well-behaved clients.
        let capacity = cfg.queue_capacity.max(cfg.max_connections);
        let batch_timeout = Duration::from_millis(cfg.batch_timeout_ms);
        let queue = InferenceQueue::start(self.backend.clone(), cfg.max_batch, batch_timeout, capacity);
        let metadata = self.metadata;
        let permits = Arc::new(Semaphore::new(cfg.max_connections));
        let mut connection: u64 = 0;
        tracing::info!("wog-serve listening on ws://{} (max_batch {})", self.addr, cfg.max_batch);
        loop {
            let permit = tokio::select! {
                p = permits.clone().acquire_owned() => p.expect("semaphore never closed"),
                _ = &mut stop => return Ok(()),
            };
            let (stream, peer) = tokio::select! {
                r = self.listener.accept() => match r {
                    Ok(x) => x,
                    Err(e) => {
                        tracing::warn!("accept failed: {e}");
                        tokio::time::sleep(Duration::from_millis(50)).await;
                        continue;
                    }
                },
                _ = &mut stop => return Ok(()),
            };
            let (cfg, queue, metadata) = (cfg.clone(), queue.clone(), metadata.clone());
            let conn = Conn { peer, index: connection };
            connection += 1;
            tokio::spawn(async move {
                let _permit = permit;
                let _ = stream.set_nodelay(true);
                handle_connection(stream, conn, cfg, queue, metadata).await;
            });
        }
    }
}

/// A stream that first yields bytes already read (the HTTP head we parsed), then the socket's.
pub struct Prefixed<S> {
    prefix: Vec<u8>,
    pos: usize,
    inner: S,
}

impl<S: AsyncRead + Unpin> AsyncRead for Prefixed<S> {
    fn poll_read(mut self: Pin<&mut Self>, cx: &mut Context<'_>, buf: &mut ReadBuf<'_>) -> Poll<std::io::Result<()>> {
        if self.pos < self.prefix.len() {
            let n = buf.remaining().min(self.prefix.len() - self.pos);
            let start = self.pos;
            buf.put_slice(&self.prefix[start..start + n]);
            self.pos += n;
            return Poll::Ready(Ok(()));
        }
        Pin::new(&mut self.inner).poll_read(cx, buf)
    }
}

impl<S: AsyncWrite + Unpin> AsyncWrite for Prefixed<S> {
    fn poll_write(mut self: Pin<&mut Self>, cx: &mut Context<'_>, buf: &[u8]) -> Poll<std::io::Result<usize>> {
        Pin::new(&mut self.inner).poll_write(cx, buf)
    }
    fn poll_flush(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<std::io::Result<()>> {
        Pin::new(&mut self.inner).poll_flush(cx)
    }
    fn poll_shutdown(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<std::io::Result<()>> {
        Pin::new(&mut self.inner).poll_shutdown(cx)
    }
}

/// Reads until the end of the HTTP request head; returns every byte read (head and anything after it).
async fn read_head(stream: &mut TcpStream) -> Result<Vec<u8>, String> {
    let mut buf = Vec::with_capacity(1024);
    let mut chunk = [0u8; 2048];
    loop {
        let n = stream.read(&mut chunk).await.map_err(|e| format!("read: {e}"))?;
        if n == 0 {
            return Err("connection closed during the HTTP request head".into());
        }
        buf.extend_from_slice(&chunk[..n]);
        if buf.windows(4).any(|w| w == b"\r\n\r\n") {
            return Ok(buf);
        }
        if buf.len() > MAX_HEAD_BYTES {
            return Err(format!("HTTP request head longer than {MAX_HEAD_BYTES} bytes"));
        }
    }
}

async fn respond(stream: &mut TcpStream, status: &str, body: &str) {
    let resp = format!(
        "HTTP/1.1 {status}\r\nContent-Type: text/plain; charset=utf-8\r\nContent-Length: {}\r\nConnection: close\r\n\r\n{body}",
        body.len()
    );
    let _ = stream.write_all(resp.as_bytes()).await;
    let _ = stream.shutdown().await;
}

/// Constant-time comparison of the API key.
fn same_key(a: &[u8], b: &[u8]) -> bool {
    a.len() == b.len() && a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

enum Head {
    Health,
    Upgrade,
    Reject(&'static str, String),
}

fn classify_head(buf: &[u8], cfg: &ServeConfig) -> Head {
    let mut headers = [httparse::EMPTY_HEADER; 64];
    let mut req = httparse::Request::new(&mut headers);
    match req.parse(buf) {
        Ok(httparse::Status::Complete(_)) => {}
        _ => return Head::Reject("400 Bad Request", "malformed HTTP request\n".into()),
    }
    let path = req.path.unwrap_or("/");
    let path = path.split('?').next().unwrap_or(path);
    if req.method == Some("GET") && path == "/healthz" {
        return Head::Health;
    }
    let header = |name: &str| {
        req.headers.iter().find(|h| h.name.eq_ignore_ascii_case(name)).map(|h| String::from_utf8_lossy(h.value))
    };
    if let Some(key) = &cfg.api_key {
        let ok = header("authorization")
            .and_then(|v| v.strip_prefix("Api-Key ").map(|k| same_key(k.trim().as_bytes(), key.as_bytes())))
            .unwrap_or(false);
        if !ok {
            return Head::Reject(
                "401 Unauthorized",
                "missing or wrong API key (expected header 'Authorization: Api-Key <key>')\n".into(),
            );
        }
    }
    if !header("upgrade").is_some_and(|u| u.eq_ignore_ascii_case("websocket")) {
        return Head::Reject(
            "426 Upgrade Required",
            "this is a websocket policy server (openpi protocol); GET /healthz for a health check\n".into(),
        );
    }
    Head::Upgrade
}

type Ws = WebSocketStream<Prefixed<TcpStream>>;

/// Who a connection is: its peer address and its accept index (for [`request_seed`]).
struct Conn {
    peer: SocketAddr,
    index: u64,
}

async fn handle_connection(
    mut stream: TcpStream,
    conn: Conn,
    cfg: Arc<ServeConfig>,
    queue: InferenceQueue,
    metadata: Arc<Vec<u8>>,
) {
    let peer = conn.peer;
    let head = match tokio::time::timeout(HEAD_TIMEOUT, read_head(&mut stream)).await {
        Ok(Ok(h)) => h,
        Ok(Err(e)) => {
            tracing::debug!("{peer}: {e}");
            return;
        }
        Err(_) => {
            tracing::debug!("{peer}: no HTTP request head within {HEAD_TIMEOUT:?}");
            return;
        }
    };
    match classify_head(&head, &cfg) {
        Head::Health => return respond(&mut stream, "200 OK", "OK\n").await,
        Head::Reject(status, body) => {
            tracing::info!("{peer}: refused: {status}");
            return respond(&mut stream, status, &body).await;
        }
        Head::Upgrade => {}
    }
    let ws_cfg = WebSocketConfig::default()
        .max_message_size(Some(cfg.max_frame_bytes))
        .max_frame_size(Some(cfg.max_frame_bytes));
    let stream = Prefixed { prefix: head, pos: 0, inner: stream };
    let mut ws = match tokio_tungstenite::accept_async_with_config(stream, Some(ws_cfg)).await {
        Ok(ws) => ws,
        Err(e) => {
            tracing::info!("{peer}: websocket handshake failed: {e}");
            return;
        }
    };
    tracing::info!("connection from {peer} opened");
    if ws.send(Message::Binary(metadata.as_ref().clone().into())).await.is_err() {
        return;
    }
    let mut prev_total_ms: Option<f64> = None;
    let mut request: u64 = 0;
    loop {
        let start = Instant::now();
        let msg = match ws.next().await {
            None => break,
            Some(Ok(m)) => m,
            Some(Err(WsError::Capacity(CapacityError::MessageTooLong { size, max_size }))) => {
                let e = ProtocolError::TooLarge { size, max: max_size };
                tracing::warn!("{peer}: {e}");
                send_error_after_drain(&mut ws, &e.to_string(), size).await;
                return;
            }
            Some(Err(e)) => {
                tracing::info!("{peer}: websocket error: {e}");
                fail(&mut ws, &format!("bad request: websocket protocol error: {e}"), false).await;
                return;
            }
        };
        let bytes = match msg {
            Message::Binary(b) => b,
            Message::Text(_) => {
                fail(&mut ws, &ProtocolError::TextFrame.to_string(), true).await;
                return;
            }
            Message::Close(_) => break,
            Message::Ping(_) | Message::Pong(_) | Message::Frame(_) => continue,
        };
        let mut obs = match decode_observation(&bytes, &cfg) {
            Ok(o) => o,
            Err(e) => {
                tracing::info!("{peer}: {e}");
                fail(&mut ws, &e.to_string(), true).await;
                return;
            }
        };
        drop(bytes);
        obs.noise_seed = Some(obs.noise_seed.unwrap_or_else(|| request_seed(cfg.noise_seed, conn.index, request)));
        request += 1;
        let t_submit = Instant::now();
        let result = match queue.submit(obs) {
            Ok(rx) => rx.await.unwrap_or(Err(ServeError::WorkerGone)),
            Err(e) => Err(e),
        };
        let (chunk, policy_ms) = match result {
            Ok(x) => x,
            Err(e) => {
                tracing::warn!("{peer}: {e}");
                fail(&mut ws, &e.to_string(), true).await;
                return;
            }
        };
        let timing = ReplyTiming {
            infer_ms: t_submit.elapsed().as_secs_f64() * 1e3,
            prev_total_ms,
            policy_infer_ms: Some(policy_ms),
        };
        if ws.send(Message::Binary(encode_reply(&chunk, &timing).into())).await.is_err() {
            break;
        }
        prev_total_ms = Some(start.elapsed().as_secs_f64() * 1e3);
    }
    tracing::info!("connection from {peer} closed");
}

fn close_frame() -> Message {
    Message::Close(Some(CloseFrame {
        code: CloseCode::Error,
        reason: "request error; message in previous frame".into(),
    }))
}

/// One error line as a text frame, then close 1011; when the stream is still readable, waits briefly for the
/// client's close reply so the text frame is not lost to a TCP reset.
async fn fail(ws: &mut Ws, line: &str, readable: bool) {
    let line = line.replace(['\n', '\r'], " ");
    if ws.send(Message::Text(line.into())).await.is_err() {
        return;
    }
    if ws.send(close_frame()).await.is_err() || !readable {
        return;
    }
    let _ = tokio::time::timeout(Duration::from_secs(2), async { while let Some(Ok(_)) = ws.next().await {} }).await;
}

/// For a too-large frame: the client is still sending its payload (and a blocking client only reads our reply once
/// it has sent it all), so send the error line, discard up to `size` more raw bytes (until the client goes quiet),
/// then close 1011.
async fn send_error_after_drain(ws: &mut Ws, line: &str, size: usize) {
    if ws.send(Message::Text(line.to_string().into())).await.is_err() {
        return;
    }
    let budget = size.saturating_add(1 << 16);
    let deadline = Instant::now() + Duration::from_secs(30);
    let mut chunk = vec![0u8; 1 << 16];
    let mut drained = 0usize;
    while drained < budget && Instant::now() < deadline {
        match tokio::time::timeout(Duration::from_millis(300), ws.get_mut().read(&mut chunk)).await {
            Ok(Ok(n)) if n > 0 => drained += n,
            _ => break,
        }
    }
    let _ = ws.send(close_frame()).await;
    let _ = tokio::time::timeout(Duration::from_millis(500), async {
        while let Ok(Ok(n)) = tokio::time::timeout(Duration::from_millis(200), ws.get_mut().read(&mut chunk)).await {
            if n == 0 {
                break;
            }
        }
    })
    .await;
}
