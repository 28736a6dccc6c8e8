//! Shared helpers of the integration tests: a server on port 0 with the deterministic backend, and a Rust client.
#![allow(dead_code)]

use std::sync::Arc;
use std::time::Duration;

use futures_util::{SinkExt, StreamExt};
use tokio::net::TcpStream;
use tokio_tungstenite::tungstenite::Message;
use tokio_tungstenite::WebSocketStream;
use wog_serve::testing::DeterministicBackend;
use wog_serve::{ImageU8, Observation, ServeConfig, ServerHandle};

pub type Client = WebSocketStream<TcpStream>;

pub async fn start(cfg: ServeConfig, backend: Arc<DeterministicBackend>) -> ServerHandle {
    let cfg = ServeConfig { host: "127.0.0.1".into(), port: 0, ..cfg };
    wog_serve::bind(cfg, backend).await.expect("bind on port 0").spawn()
}

pub async fn connect(addr: std::net::SocketAddr) -> Client {
    let tcp = TcpStream::connect(addr).await.expect("tcp connect");
    let (ws, _) = tokio_tungstenite::client_async(format!("ws://{addr}/"), tcp).await.expect("websocket handshake");
    ws
}

/// Connects and reads the metadata frame.
pub async fn connect_meta(addr: std::net::SocketAddr) -> (Client, Vec<u8>) {
    let mut ws = connect(addr).await;
    match next(&mut ws).await {
        Message::Binary(b) => (ws, b.to_vec()),
        m => panic!("expected a binary metadata frame, got {m:?}"),
    }
}

pub async fn next(ws: &mut Client) -> Message {
    tokio::time::timeout(Duration::from_secs(20), ws.next())
        .await
        .expect("reply within 20 s")
        .expect("stream ended")
        .expect("websocket error")
}

/// Sends `frame` and expects one text error frame then close 1011; returns the error line.
pub async fn expect_error(ws: &mut Client, frame: Vec<u8>) -> String {
    ws.send(Message::Binary(frame.into())).await.expect("send");
    let line = match next(ws).await {
        Message::Text(t) => t.to_string(),
        m => panic!("expected a text error frame, got {m:?}"),
    };
    match next(ws).await {
        Message::Close(Some(f)) => assert_eq!(u16::from(f.code), 1011, "close code"),
        m => panic!("expected close 1011, got {m:?}"),
    }
    assert!(!line.contains('\n'), "error must be one line: {line:?}");
    line
}

/// A reproducible observation of `size`x`size` whose content depends on `seed`.
pub fn obs(seed: u64, size: usize, wrist: bool) -> Observation {
    let pix = |k: u64| -> Vec<u8> {
        (0..size * size * 3).map(|i| ((i as u64).wrapping_mul(31).wrapping_add(seed * 17 + k) % 251) as u8).collect()
    };
    Observation {
        image: ImageU8::new(size, size, pix(0)).unwrap(),
        wrist_image: wrist.then(|| ImageU8::new(size, size, pix(5)).unwrap()),
        state: Some((0..8).map(|i| (seed as f32) * 0.1 + i as f32).collect()),
        prompt: format!("pick up block {seed}"),
        noise_seed: None,
    }
}
