//! Serving benchmark tool (not a test): `server` runs wog-serve with the deterministic test backend; `load` is a
//! websocket load generator for any openpi-protocol server (ours or openpi's Python design), measuring round trips.
//!
//! ```text
//! wog-serve-bench server [--port 8000] [--max-batch 1] [--batch-timeout-ms 2] [--delay-ms 0]
//! wog-serve-bench load --url ws://127.0.0.1:8000 [--clients 1] [--requests 200] [--warmup 10] [--size 224]
//! ```
//! `load` prints one JSON line: clients, requests, p50_ms, p99_ms, mean_ms, throughput_rps.

use std::sync::Arc;
use std::time::{Duration, Instant};

use futures_util::{SinkExt, StreamExt};
use tokio_tungstenite::tungstenite::Message;
use wog_serve::testing::DeterministicBackend;
use wog_serve::{decode_reply, encode_observation, ImageU8, Observation, ServeConfig};

fn arg<T: std::str::FromStr>(args: &[String], name: &str, default: T) -> Result<T, String> {
    match args.iter().position(|a| a == name) {
        None => Ok(default),
        Some(i) => args
            .get(i + 1)
            .ok_or_else(|| format!("{name} needs a value"))?
            .parse()
            .map_err(|_| format!("{name}: cannot parse '{}'", args[i + 1])),
    }
}

fn observation(seed: u64, size: usize) -> Observation {
    let pix = |k: u64| (0..size * size * 3).map(|i| ((i as u64 * 31 + seed * 17 + k) % 251) as u8).collect();
    Observation {
        image: ImageU8::new(size, size, pix(0)).expect("size"),
        wrist_image: Some(ImageU8::new(size, size, pix(5)).expect("size")),
        state: Some((0..8).map(|i| i as f32 * 0.1).collect()),
        prompt: "put the red block in the drawer".into(),
        noise_seed: None,
    }
}

async fn one_client(
    url: String,
    seed: u64,
    size: usize,
    warmup: usize,
    n: usize,
    start: Arc<tokio::sync::Barrier>,
) -> Result<Vec<(f64, f64)>, String> {
    let hostport = url.trim_start_matches("ws://").split('/').next().unwrap_or_default().to_string();
    let tcp = tokio::net::TcpStream::connect(&hostport).await.map_err(|e| format!("connect {hostport}: {e}"))?;
    tcp.set_nodelay(true).map_err(|e| e.to_string())?;
    let (mut ws, _) =
        tokio_tungstenite::client_async(url.as_str(), tcp).await.map_err(|e| format!("handshake {url}: {e}"))?;
    match ws.next().await {
        Some(Ok(Message::Binary(_))) => {}
        other => return Err(format!("expected metadata, got {other:?}")),
    }
    let frame: Vec<u8> = encode_observation(&observation(seed, size));
    let mut lat = Vec::with_capacity(n);
    for i in 0..warmup + n {
        if i == warmup {
            start.wait().await;
        }
        let t0 = Instant::now();
        ws.send(Message::Binary(frame.clone().into())).await.map_err(|e| e.to_string())?;
        let policy_ms = match ws.next().await {
            Some(Ok(Message::Binary(b))) => {
                let r = decode_reply(&b).map_err(|e| e.to_string())?;
                if r.actions.data.is_empty() {
                    return Err("empty actions".into());
                }
                r.timing.policy_infer_ms.unwrap_or(f64::NAN)
            }
            other => return Err(format!("expected a reply, got {other:?}")),
        };
        if i >= warmup {
            lat.push((t0.elapsed().as_secs_f64() * 1e3, policy_ms));
        }
    }
    let _ = ws.close(None).await;
    Ok(lat)
}

fn pct(sorted: &[f64], p: f64) -> f64 {
    let i = ((sorted.len() as f64 - 1.0) * p).round() as usize;
    sorted[i.min(sorted.len() - 1)]
}

fn load(args: &[String]) -> Result<(), String> {
    let url: String = arg(args, "--url", "ws://127.0.0.1:8000".to_string())?;
    let clients: usize = arg(args, "--clients", 1)?;
    let requests: usize = arg(args, "--requests", 200)?;
    let warmup: usize = arg(args, "--warmup", 10)?;
    let size: usize = arg(args, "--size", 224)?;
    // One thread for the load generator so it takes at most one of the machine's cores.
    let rt = tokio::runtime::Builder::new_current_thread().enable_all().build().map_err(|e| e.to_string())?;
    rt.block_on(async {
        let start = Arc::new(tokio::sync::Barrier::new(clients + 1));
        let tasks: Vec<_> = (0..clients)
            .map(|c| tokio::spawn(one_client(url.clone(), c as u64, size, warmup, requests, start.clone())))
            .collect();
        start.wait().await;
        let t0 = Instant::now();
        let mut all = vec![];
        for t in tasks {
            all.extend(t.await.map_err(|e| e.to_string())??);
        }
        let wall = t0.elapsed().as_secs_f64();
        // The server's own forward-pass time of each reply (`policy_timing.infer_ms`; NaN where it sent none).
        let mut policy: Vec<f64> = all.iter().map(|l| l.1).filter(|v| v.is_finite()).collect();
        policy.sort_by(f64::total_cmp);
        let mut all: Vec<f64> = all.into_iter().map(|l| l.0).collect();
        all.sort_by(|a, b| a.partial_cmp(b).expect("finite latencies"));
        let mean = all.iter().sum::<f64>() / all.len() as f64;
        let policy_p50 = if policy.is_empty() { "null".to_string() } else { format!("{:.3}", pct(&policy, 0.5)) };
        println!(
            "{{\"url\": \"{url}\", \"clients\": {clients}, \"requests\": {}, \"size\": {size}, \"p50_ms\": {:.3}, \"p99_ms\": {:.3}, \"mean_ms\": {:.3}, \"throughput_rps\": {:.1}, \"policy_p50_ms\": {policy_p50}}}",
            all.len(),
            pct(&all, 0.5),
            pct(&all, 0.99),
            mean,
            all.len() as f64 / wall
        );
        Ok(())
    })
}

fn server(args: &[String]) -> Result<(), String> {
    let cfg = ServeConfig {
        host: arg(args, "--host", "127.0.0.1".to_string())?,
        port: arg(args, "--port", 8000)?,
        max_batch: arg(args, "--max-batch", 1)?,
        batch_timeout_ms: arg(args, "--batch-timeout-ms", 2)?,
        io_threads: arg(args, "--io-threads", 1)?,
        ..ServeConfig::default()
    };
    let backend = DeterministicBackend {
        batch_delay: Duration::from_micros((arg::<f64>(args, "--delay-ms", 0.0)? * 1e3) as u64),
        ..DeterministicBackend::new(arg(args, "--horizon", 16)?, arg(args, "--action-dim", 7)?)
    };
    wog_serve::serve_blocking(cfg, Arc::new(backend)).map_err(|e| e.to_string())
}

/// CPU cost of the protocol alone: decode one request + encode one reply, in-process, no sockets.
fn codec(args: &[String]) -> Result<(), String> {
    let size: usize = arg(args, "--size", 224)?;
    let n: usize = arg(args, "--iters", 2000)?;
    let frame = encode_observation(&observation(1, size));
    let cfg = ServeConfig::default();
    let backend = DeterministicBackend::new(16, 7);
    let chunk = backend.expected(&observation(1, size));
    let timing = wog_serve::ReplyTiming { infer_ms: 1.0, prev_total_ms: Some(2.0), policy_infer_ms: Some(0.5) };
    let mut times = Vec::with_capacity(n);
    let mut sink = 0usize;
    for _ in 0..n + n / 10 {
        let t0 = Instant::now();
        let obs = wog_serve::decode_observation(&frame, &cfg).map_err(|e| e.to_string())?;
        let reply = wog_serve::encode_reply(&chunk, &timing);
        sink += obs.image.data.len() + reply.len();
        times.push(t0.elapsed().as_secs_f64() * 1e6);
    }
    let mut times = times.split_off(n / 10);
    times.sort_by(|a, b| a.partial_cmp(b).expect("finite"));
    println!(
        "{{\"codec\": \"wog-serve (Rust)\", \"size\": {size}, \"frame_bytes\": {}, \"iters\": {n}, \"p50_us\": {:.1}, \"mean_us\": {:.1}, \"sink\": {}}}",
        frame.len(),
        pct(&times, 0.5),
        times.iter().sum::<f64>() / n as f64,
        sink % 7
    );
    Ok(())
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let res = match args.get(1).map(String::as_str) {
        Some("server") => server(&args[2..]),
        Some("load") => load(&args[2..]),
        Some("codec") => codec(&args[2..]),
        _ => Err("usage: wog-serve-bench server [--port P] [--max-batch N] | load --url ws://H:P [--clients N]".into()),
    };
    if let Err(e) = res {
        eprintln!("wog-serve-bench: {e}");
        std::process::exit(1);
    }
}
