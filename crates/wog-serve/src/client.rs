//! A Rust client of the openpi protocol (what `openpi_client.WebsocketClientPolicy` does, in tokio): connect, read
//! the metadata frame, then one reply per observation; an error text frame from the server becomes
//! [`ServeError::Remote`]. Used by tests and benchmarks; it talks to any openpi-protocol server.

use futures_util::{SinkExt, StreamExt};
use tokio::net::TcpStream;
use tokio_tungstenite::tungstenite::client::IntoClientRequest;
use tokio_tungstenite::tungstenite::Message;
use tokio_tungstenite::WebSocketStream;

use crate::error::ServeError;
use crate::protocol::{decode_reply, encode_observation, Observation, Reply};

/// One websocket connection to a policy server.
pub struct PolicyClient {
    ws: WebSocketStream<TcpStream>,
    /// The server's metadata frame, as sent (a msgpack map; decode with [`crate::msgpack::decode`]).
    pub metadata: Vec<u8>,
}

fn client_err(what: &str, e: impl std::fmt::Display) -> ServeError {
    ServeError::Client(format!("{what}: {e}"))
}

impl PolicyClient {
    /// Connects to `host:port` (as `ws://host:port/`), sending `Authorization: Api-Key <key>` when given, and
    /// reads the metadata frame.
    pub async fn connect(addr: &str, api_key: Option<&str>) -> Result<Self, ServeError> {
        let tcp = TcpStream::connect(addr).await.map_err(|e| client_err(&format!("connect {addr}"), e))?;
        tcp.set_nodelay(true).map_err(|e| client_err("set_nodelay", e))?;
        let url = format!("ws://{addr}/");
        let mut req = url.as_str().into_client_request().map_err(|e| client_err(&url, e))?;
        if let Some(k) = api_key {
            let v = format!("Api-Key {k}").parse().map_err(|e| client_err("api key header", e))?;
            req.headers_mut().insert("authorization", v);
        }
        let (mut ws, _) =
            tokio_tungstenite::client_async(req, tcp).await.map_err(|e| client_err(&format!("handshake {url}"), e))?;
        let metadata = match ws.next().await {
            Some(Ok(Message::Binary(b))) => b.to_vec(),
            Some(Ok(Message::Text(t))) => return Err(ServeError::Remote(t.to_string())),
            other => return Err(ServeError::Client(format!("{url}: expected a binary metadata frame, got {other:?}"))),
        };
        Ok(Self { ws, metadata })
    }

    /// Sends one observation and waits for its reply.
    pub async fn infer(&mut self, obs: &Observation) -> Result<Reply, ServeError> {
        self.infer_frame(encode_observation(obs)).await
    }

    /// Sends one pre-encoded request frame and waits for its reply.
    pub async fn infer_frame(&mut self, frame: Vec<u8>) -> Result<Reply, ServeError> {
        self.ws.send(Message::Binary(frame.into())).await.map_err(|e| client_err("send", e))?;
        loop {
            match self.ws.next().await {
                Some(Ok(Message::Binary(b))) => {
                    return decode_reply(&b).map_err(|e| client_err("reply", e));
                }
                Some(Ok(Message::Text(t))) => return Err(ServeError::Remote(t.to_string())),
                Some(Ok(Message::Ping(_) | Message::Pong(_) | Message::Frame(_))) => continue,
                Some(Ok(Message::Close(f))) => return Err(ServeError::Client(format!("server closed: {f:?}"))),
                Some(Err(e)) => return Err(client_err("receive", e)),
                None => return Err(ServeError::Client("connection ended before the reply".into())),
            }
        }
    }

    /// Closes the connection politely.
    pub async fn close(mut self) {
        let _ = self.ws.close(None).await;
    }
}
