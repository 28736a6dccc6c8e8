//! The server over real sockets with a Rust websocket client: metadata, replies, health check, API key,
//! malformed frames (each gets an error line + close 1011 and the server keeps serving), a 100 MB frame,
//! 32 concurrent clients, cross-client batching that does not change any answer, and per-request noise seeds.

mod common;

use std::sync::Arc;
use std::time::Duration;

use futures_util::SinkExt;
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio_tungstenite::tungstenite::Message;
use wog_serve::msgpack::{self, Writer};
use wog_serve::ndarray::write_array;
use wog_serve::testing::DeterministicBackend;
use wog_serve::{decode_reply, encode_observation, ServeConfig};

use common::{connect_meta, expect_error, next, obs, start};

async fn infer(ws: &mut common::Client, o: &wog_serve::Observation) -> wog_serve::Reply {
    ws.send(Message::Binary(encode_observation(o).into())).await.unwrap();
    match next(ws).await {
        Message::Binary(b) => decode_reply(&b).unwrap(),
        m => panic!("expected a binary reply, got {m:?}"),
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn metadata_then_correct_replies() {
    let backend = Arc::new(DeterministicBackend::new(16, 7));
    let server = start(ServeConfig::default(), backend.clone()).await;
    let (mut ws, meta) = connect_meta(server.local_addr()).await;
    let m = msgpack::decode(&meta).unwrap();
    assert_eq!(m.get_any("action_dim"), Some(&msgpack::Value::Int(7)));
    assert_eq!(m.get_any("action_horizon"), Some(&msgpack::Value::Int(16)));
    for seed in 0..3 {
        let o = obs(seed, 32, seed == 1);
        let r = infer(&mut ws, &o).await;
        assert_eq!(r.actions, backend.expected(&o));
        assert!(r.timing.infer_ms >= 0.0);
        // openpi's server reports prev_total_ms from the second reply on.
        assert_eq!(r.timing.prev_total_ms.is_some(), seed > 0);
    }
    server.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn metadata_image_size_is_enforced_by_default() {
    let backend = Arc::new(DeterministicBackend { image_size: Some((24, 24)), ..DeterministicBackend::new(16, 7) });
    let server = start(ServeConfig::default(), backend.clone()).await;
    let (mut ws, meta) = connect_meta(server.local_addr()).await;
    let m = msgpack::decode(&meta).unwrap();
    assert_eq!(
        m.get_any("image_size"),
        Some(&msgpack::Value::Array(vec![msgpack::Value::Int(24), msgpack::Value::Int(24)]))
    );
    let o = obs(1, 24, false);
    assert_eq!(infer(&mut ws, &o).await.actions, backend.expected(&o));
    let line = expect_error(&mut ws, encode_observation(&obs(1, 32, false))).await;
    assert!(line.contains("expected image size 24x24 (HxW), got 32x32"), "{line}");
    server.shutdown().await.unwrap();
}

async fn http_get(addr: std::net::SocketAddr, path: &str) -> String {
    let mut s = tokio::net::TcpStream::connect(addr).await.unwrap();
    s.write_all(format!("GET {path} HTTP/1.1\r\nHost: x\r\n\r\n").as_bytes()).await.unwrap();
    let mut out = String::new();
    tokio::time::timeout(Duration::from_secs(5), s.read_to_string(&mut out)).await.unwrap().unwrap();
    out
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn healthz_and_api_key() {
    let backend = Arc::new(DeterministicBackend::new(4, 2));
    let cfg = ServeConfig { api_key: Some("s3cret".into()), ..ServeConfig::default() };
    let server = start(cfg, backend).await;
    let addr = server.local_addr();
    let health = http_get(addr, "/healthz").await;
    assert!(health.starts_with("HTTP/1.1 200 OK") && health.ends_with("OK\n"), "{health}");
    assert!(http_get(addr, "/").await.starts_with("HTTP/1.1 401"));
    // Without the key the upgrade is refused; with it the client gets metadata.
    let tcp = tokio::net::TcpStream::connect(addr).await.unwrap();
    let url = format!("ws://{addr}/");
    assert!(tokio_tungstenite::client_async(url.as_str(), tcp).await.is_err());
    let tcp = tokio::net::TcpStream::connect(addr).await.unwrap();
    let mut req = tokio_tungstenite::tungstenite::client::IntoClientRequest::into_client_request(url.as_str()).unwrap();
    req.headers_mut().insert("Authorization", "Api-Key s3cret".parse().unwrap());
    let (mut ws, _) = tokio_tungstenite::client_async(req, tcp).await.unwrap();
    assert!(matches!(next(&mut ws).await, Message::Binary(_)));
    server.shutdown().await.unwrap();
}

fn array_frame(dtype: &str, shape: &[usize], data: &[u8]) -> Vec<u8> {
    let mut w = Writer::new();
    w.map_len(2);
    w.str("observation/image");
    write_array(&mut w, dtype, shape, data);
    w.str("prompt");
    w.str("go");
    w.into_bytes()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn malformed_frames_get_one_error_line_and_server_survives() {
    let backend = Arc::new(DeterministicBackend::new(16, 7));
    let cfg = ServeConfig { expected_image: Some((32, 32)), max_frame_bytes: 8 << 20, ..ServeConfig::default() };
    let server = start(cfg, backend.clone()).await;
    let addr = server.local_addr();
    let mut rng_state = 12345u64;
    let random: Vec<u8> = (0..4096)
        .map(|_| {
            rng_state = rng_state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            (rng_state >> 56) as u8
        })
        .collect();
    let good = encode_observation(&obs(7, 32, false));
    let mut str_keyed = Writer::new();
    str_keyed.map_len(2);
    str_keyed.str("observation/image");
    str_keyed.map_len(4);
    str_keyed.str("__ndarray__");
    str_keyed.bool(true);
    str_keyed.str("data");
    str_keyed.bin(&[0; 32 * 32 * 3]);
    str_keyed.str("dtype");
    str_keyed.str("|u1");
    str_keyed.str("shape");
    str_keyed.array_len(3);
    [32u64, 32, 3].iter().for_each(|&d| str_keyed.uint(d));
    str_keyed.str("prompt");
    str_keyed.str("go");
    let cases: Vec<(&str, Vec<u8>, &str)> = vec![
        ("random bytes", random, "bad request"),
        ("truncated msgpack", good[..good.len() / 2].to_vec(), "truncated"),
        ("string-keyed array", str_keyed.into_bytes(), "str keys"),
        ("object dtype", array_frame("|O", &[2], &[0; 16]), "object dtype '|O'"),
        ("wrong dtype", array_frame("<f4", &[32, 32, 3], &[0; 32 * 32 * 12]), "expected dtype |u1"),
        ("wrong size", encode_observation(&obs(1, 16, false)), "expected image size 32x32"),
        (
            "failing backend",
            encode_observation(&wog_serve::Observation { prompt: "__fail__".into(), ..obs(2, 32, false) }),
            "inference failed",
        ),
    ];
    for (name, frame, want) in cases {
        let (mut ws, _) = connect_meta(addr).await;
        let line = expect_error(&mut ws, frame).await;
        assert!(line.contains(want), "{name}: {line:?} should contain {want:?}");
        // A fresh client is still served correctly.
        let (mut ok, _) = connect_meta(addr).await;
        let o = obs(9, 32, true);
        assert_eq!(infer(&mut ok, &o).await.actions, backend.expected(&o), "after {name}");
    }
    // A text frame instead of binary.
    let (mut ws, _) = connect_meta(addr).await;
    ws.send(Message::Text("hello".into())).await.unwrap();
    assert!(matches!(next(&mut ws).await, Message::Text(t) if t.contains("got a text frame")));
    server.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn hundred_megabyte_frame_is_refused_without_buffering() {
    let backend = Arc::new(DeterministicBackend::new(16, 7));
    let server = start(ServeConfig::default(), backend.clone()).await;
    let addr = server.local_addr();
    let (mut ws, _) = connect_meta(addr).await;
    let huge = vec![7u8; 100 << 20];
    let (r1, r2) = tokio::join!(expect_error(&mut ws, huge), async {
        // Meanwhile, another client is served.
        let (mut ok, _) = connect_meta(addr).await;
        let o = obs(4, 32, false);
        infer(&mut ok, &o).await.actions == backend.expected(&o)
    });
    assert!(r1.contains("exceeds the server's limit of 16777216 bytes"), "{r1}");
    assert!(r2);
    // The server still serves the next client.
    let (mut ok, _) = connect_meta(addr).await;
    let o = obs(5, 32, false);
    assert_eq!(infer(&mut ok, &o).await.actions, backend.expected(&o));
    server.shutdown().await.unwrap();
}

async fn run_clients(addr: std::net::SocketAddr, clients: u64, requests: u64, backend: Arc<DeterministicBackend>) {
    let mut tasks = vec![];
    for c in 0..clients {
        let backend = backend.clone();
        tasks.push(tokio::spawn(async move {
            let (mut ws, _) = connect_meta(addr).await;
            for r in 0..requests {
                let o = obs(c * 1000 + r, 24, r % 2 == 0);
                let got = infer(&mut ws, &o).await;
                assert_eq!(got.actions, backend.expected(&o), "client {c} request {r}");
            }
        }));
    }
    for t in tasks {
        t.await.expect("client task");
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn thirty_two_concurrent_clients_unbatched_and_batched() {
    for max_batch in [1usize, 8] {
        let backend = Arc::new(DeterministicBackend {
            per_item_delay: Duration::from_micros(200),
            ..DeterministicBackend::new(16, 7)
        });
        let cfg = ServeConfig { max_batch, batch_timeout_ms: 3, ..ServeConfig::default() };
        let server = start(cfg, backend.clone()).await;
        run_clients(server.local_addr(), 32, 10, backend.clone()).await;
        let sizes = backend.batch_sizes.lock().unwrap().clone();
        assert_eq!(sizes.iter().sum::<usize>(), 320);
        assert!(sizes.iter().all(|&s| s <= max_batch), "batch sizes {sizes:?} exceed {max_batch}");
        if max_batch > 1 {
            assert!(sizes.iter().any(|&s| s > 1), "32 clients never shared a batch: {sizes:?}");
        }
        server.shutdown().await.unwrap();
    }
}

/// Panics on prompt "boom", otherwise answers like the deterministic backend.
struct PanickyBackend(DeterministicBackend);

impl wog_serve::PolicyBackend for PanickyBackend {
    fn metadata(&self) -> wog_serve::ServerMetadata {
        self.0.metadata()
    }
    fn infer_batch(
        &self,
        obs: &[wog_serve::Observation],
    ) -> Result<Vec<wog_serve::ActionChunk>, wog_serve::BackendError> {
        if obs.iter().any(|o| o.prompt == "boom") {
            panic!("backend exploded");
        }
        self.0.infer_batch(obs)
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn panicking_backend_fails_one_request_and_worker_survives() {
    let inner = DeterministicBackend::new(16, 7);
    let reference = DeterministicBackend::new(16, 7);
    let cfg = ServeConfig { host: "127.0.0.1".into(), port: 0, ..ServeConfig::default() };
    let server = wog_serve::bind(cfg, Arc::new(PanickyBackend(inner))).await.unwrap().spawn();
    let (mut ws, _) = connect_meta(server.local_addr()).await;
    let bad = wog_serve::Observation { prompt: "boom".into(), ..obs(1, 16, false) };
    let line = expect_error(&mut ws, encode_observation(&bad)).await;
    assert!(line.contains("policy backend panicked: backend exploded"), "{line}");
    let (mut ok, _) = connect_meta(server.local_addr()).await;
    let o = obs(2, 16, false);
    assert_eq!(infer(&mut ok, &o).await.actions, reference.expected(&o));
    server.shutdown().await.unwrap();
}

/// Echoes each observation's `noise_seed` as its chunk: [4, 1], 16 bits per value (exact in f32), high bits first.
struct SeedEcho(std::sync::Mutex<Vec<usize>>);

impl wog_serve::PolicyBackend for SeedEcho {
    fn metadata(&self) -> wog_serve::ServerMetadata {
        wog_serve::ServerMetadata {
            model: "seed-echo".into(),
            action_dim: 1,
            action_horizon: 4,
            norm_key: None,
            image_size: None,
            state_dim: None,
            extras: vec![],
        }
    }
    fn infer_batch(
        &self,
        obs: &[wog_serve::Observation],
    ) -> Result<Vec<wog_serve::ActionChunk>, wog_serve::BackendError> {
        self.0.lock().unwrap().push(obs.len());
        obs.iter()
            .map(|o| -> Result<_, wog_serve::BackendError> {
                let s = o.noise_seed.ok_or("the server passed an observation without a noise_seed")?;
                let data = (0..4).map(|i| ((s >> (48 - 16 * i)) & 0xffff) as f32).collect();
                Ok(wog_serve::ActionChunk::new(4, 1, data)?)
            })
            .collect()
    }
}

fn echoed(r: &wog_serve::Reply) -> u64 {
    r.actions.data.iter().fold(0u64, |acc, &v| (acc << 16) | v as u64)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_request_gets_a_batch_independent_noise_seed() {
    for max_batch in [1usize, 8] {
        let backend = Arc::new(SeedEcho(Default::default()));
        let cfg = ServeConfig {
            host: "127.0.0.1".into(),
            port: 0,
            max_batch,
            batch_timeout_ms: 30,
            noise_seed: 7,
            ..ServeConfig::default()
        };
        let server = wog_serve::bind(cfg, backend.clone()).await.unwrap().spawn();
        let addr = server.local_addr();
        // Connect in a known order (connection index = accept order), then send concurrently.
        let mut clients = vec![];
        for _ in 0..4 {
            clients.push(connect_meta(addr).await.0);
        }
        let tasks: Vec<_> = clients
            .into_iter()
            .enumerate()
            .map(|(c, mut ws)| {
                tokio::spawn(async move {
                    for r in 0..3u64 {
                        let own = (r == 1).then_some(1_000_000_007 * (c as u64 + 1));
                        let o = wog_serve::Observation { noise_seed: own, ..obs(r, 8, false) };
                        let want = own.unwrap_or_else(|| wog_serve::request_seed(7, c as u64, r));
                        assert_eq!(echoed(&infer(&mut ws, &o).await), want, "client {c} request {r}");
                    }
                })
            })
            .collect();
        for t in tasks {
            t.await.expect("client task");
        }
        let sizes = backend.0.lock().unwrap().clone();
        assert_eq!(sizes.iter().sum::<usize>(), 12);
        if max_batch > 1 {
            assert!(sizes.iter().any(|&s| s > 1), "4 concurrent clients never shared a batch: {sizes:?}");
        }
        // A seed that is not a non-negative integer is one error line.
        let (mut ws, _) = connect_meta(addr).await;
        let mut w = Writer::new();
        w.map_len(3);
        w.str("observation/image");
        write_array(&mut w, "|u1", &[2, 2, 3], &[0; 12]);
        w.str("prompt");
        w.str("go");
        w.str("noise_seed");
        w.int(-3);
        let line = expect_error(&mut ws, w.into_bytes()).await;
        assert!(line.contains("'noise_seed': expected a non-negative integer, got -3"), "{line}");
        server.shutdown().await.unwrap();
    }
    // The documented derivation: distinct per connection and per request, fixed by the server seed.
    let s: std::collections::HashSet<u64> =
        (0..4).flat_map(|c| (0..100).map(move |r| wog_serve::request_seed(7, c, r))).collect();
    assert_eq!(s.len(), 400);
    assert_ne!(wog_serve::request_seed(7, 0, 0), wog_serve::request_seed(8, 0, 0));
}
