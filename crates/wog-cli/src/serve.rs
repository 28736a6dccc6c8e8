//! `wog serve` and `wog act`: argument parsing and printing around [`wog_policy::TrainedPolicy`], which both
//! use (so a one-off prediction un-normalises exactly as the server does).

use anyhow::{bail, Context, Result};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use wog_policy::TrainedPolicy;
use wog_serve::{ImageU8, Observation, ServeConfig};

/// Options of `wog serve`.
#[derive(clap::Args)]
pub struct ServeArgs {
    #[arg(long)]
    pub checkpoint: PathBuf,
    #[arg(long, default_value_t = 8000)]
    pub port: u16,
    #[arg(long, default_value = "127.0.0.1")]
    pub host: String,
    /// Require `Authorization: Api-Key KEY` on the websocket handshake.
    #[arg(long)]
    pub api_key: Option<String>,
    /// Fuse up to N requests from different clients into one forward pass.
    #[arg(long, default_value_t = 1)]
    pub max_batch: usize,
    /// Resize (with padding) images of another size instead of refusing them.
    #[arg(long)]
    pub resize: bool,
    #[arg(long, default_value = "cpu")]
    pub device: String,
    /// Inference dtype: auto (on the CPU bf16 where this policy's chunk, timed in both at start-up, is at least
    /// 10 % faster in it, else f32; the log says which and why), f32, or bf16 (libtorch's autocast from the f32
    /// weights: 1.6x faster chunks on one AVX512-BF16 CPU, slower on a Zen 5 with it, ~100x slower on a CPU
    /// without fast bf16, BENCHMARKS.md), or int8 (the vision tower's linear layers in int8
    /// on the CPU, at the ranges `wog quantize` stored in the checkpoint; an opt-in with a measured effect).
    #[arg(long, default_value = "auto")]
    pub dtype: String,
    /// Server seed: request r of connection c samples its noise from seed mix(N, c, r) unless the
    /// request carries `noise_seed`, so answers never depend on batching.
    #[arg(long, default_value_t = 0)]
    pub noise_seed: u64,
    /// How long the batcher waits for more requests to fuse (with --max-batch > 1).
    #[arg(long)]
    pub batch_timeout_ms: Option<u64>,
    /// libtorch intra-op threads (default: OMP_NUM_THREADS, else every core but one).
    #[arg(long)]
    pub threads: Option<usize>,
    /// Scale of the flow's initial noise (default: the checkpoint's `head.sample_noise`, 1 unless set): 0
    /// integrates every chunk from the noise mean (deterministic), values in between lower the temperature.
    #[arg(long)]
    pub sample_noise: Option<f64>,
    /// Act with the optimizer's weights even when the checkpoint keeps an EMA of them (the default acts with the EMA).
    #[arg(long)]
    pub raw_weights: bool,
}

/// libtorch intra-op threads while serving: `OMP_NUM_THREADS` when set, else every core but one (left to the
/// websocket I/O thread). Measured with the tiny policy on the loaded 2-core box (bench/results/serve.md): 2 threads
/// gave a 168 ms p50 round trip (6 s p99), 1 thread 12 ms, because spinning intra-op workers starve the I/O thread.
/// On a quiet box two threads are faster (Meta-World preset, 1 client: 59.7 vs 74.6 ms p50,
/// bench/results/inference.md): pass `--threads` on a machine that serves and does nothing else.
fn serving_threads() -> Option<usize> {
    if std::env::var_os("OMP_NUM_THREADS").is_some() {
        return None;
    }
    Some(std::thread::available_parallelism().map(|n| n.get()).unwrap_or(2).saturating_sub(1).max(1))
}

pub fn run(a: ServeArgs) -> Result<()> {
    if let Some(n) = a.threads.or_else(serving_threads) {
        wog_nn::set_num_threads(n);
    }
    tracing::info!("libtorch intra-op threads: {}", wog_nn::get_num_threads());
    let weights = if a.raw_weights { wog_policy::Weights::Raw } else { wog_policy::Weights::Ema };
    // Loaded on a thread of its own that ends before serving: the libtorch work of loading (prepacking, warm-up)
    // gives the calling thread an OpenMP team, which libgomp keeps while that thread lives. With the main thread's
    // team beside the inference thread's, libgomp manages more threads than there are cores and throttles every
    // worker's spin between parallel regions to ~100 turns, so the workers sleep and wake around each of a chunk's
    // hundreds of ops: a 2-thread chunk took 75-96 ms served against 24 ms in `wog bench` on a 2-core Zen 5.
    let mut backend = std::thread::scope(|s| {
        s.spawn(|| TrainedPolicy::load_with(&a.checkpoint, &a.device, &a.dtype, weights)).join()
    })
    .map_err(|_| anyhow::anyhow!("{}: loading the checkpoint panicked", a.checkpoint.display()))?
    .with_context(|| format!("{}: cannot load the checkpoint", a.checkpoint.display()))?;
    if let Some(scale) = a.sample_noise {
        backend = backend.with_sample_noise(scale);
        tracing::info!("initial noise scaled by {scale}");
    }
    let meta = backend.metadata().clone();
    let cfg = ServeConfig {
        host: a.host.clone(),
        port: a.port,
        api_key: a.api_key,
        max_batch: a.max_batch.max(1),
        resize_images: a.resize,
        expected_image: meta.image_size,
        noise_seed: a.noise_seed,
        batch_timeout_ms: a.batch_timeout_ms.unwrap_or(ServeConfig::default().batch_timeout_ms),
        ..ServeConfig::default()
    };
    let rt = tokio_rt(cfg.io_threads)?;
    rt.block_on(async move {
        let bound = wog_serve::bind(cfg, Arc::new(backend)).await?;
        eprintln!("serving {} on ws://{}", meta.model, bound.local_addr());
        bound.run().await
    })?;
    Ok(())
}

fn tokio_rt(threads: usize) -> Result<tokio::runtime::Runtime> {
    tokio::runtime::Builder::new_multi_thread()
        .worker_threads(threads.max(1))
        .thread_name("wog-serve-io")
        .enable_all()
        .build()
        .context("cannot start the tokio runtime")
}

/// `wog act`: one chunk for one image file, printed as JSON, through the same backend as the server, so it is
/// un-normalised exactly as the server's replies (`"normalised": true` only when the checkpoint has no
/// `norm_stats.json`).
#[allow(clippy::too_many_arguments)]
pub fn act(
    checkpoint: &Path,
    image: &Path,
    wrist_image: Option<&Path>,
    prompt: &str,
    resize: bool,
    device: &str,
    dtype: &str,
    seed: Option<u64>,
) -> Result<()> {
    let backend = TrainedPolicy::load(checkpoint, device, dtype)
        .with_context(|| format!("{}: cannot load the checkpoint", checkpoint.display()))?;
    let s = backend.image_size();
    let load = |path: &Path| -> Result<ImageU8> {
        let img = ImageU8::load(path).map_err(anyhow::Error::msg)?;
        if img.height == s && img.width == s {
            return Ok(img);
        }
        if !resize {
            bail!(
                "{}: image is {}x{}, the model expects {s}x{s} (pass --resize to resize it)",
                path.display(),
                img.width,
                img.height
            );
        }
        Ok(img.resize_with_pad(s, s))
    };
    let obs = Observation {
        image: load(image)?,
        wrist_image: wrist_image.map(load).transpose()?,
        state: None,
        prompt: prompt.to_string(),
        noise_seed: seed,
    };
    let chunk = backend.act(&obs)?;
    let rows: Vec<&[f32]> = (0..chunk.horizon).map(|t| chunk.row(t)).collect();
    println!("{}", serde_json::to_string(&serde_json::json!({ "actions": rows, "normalised": backend.normalised() }))?);
    Ok(())
}

#[cfg(test)]
mod tests {
    //! Batching through the real server with a real (tiny, random) policy does not change any client's answer.
    use super::*;
    use wog_model::Policy;
    use wog_nn::Kind;
    use wog_serve::{ActionChunk, PolicyClient};

    /// Batched kernels reassociate float sums (GEMM blocking for b = 1 vs b = 6, masked left padding of shorter
    /// prompts), so chunks agree to this absolute tolerance on normalised actions of magnitude ~1 (measured: at
    /// most 3.6e-7).
    const TOL: f32 = 1e-5;

    fn backend() -> Arc<TrainedPolicy> {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs/models/tiny.toml");
        let cfg = wog_model::PolicyConfig::from_file(&path).unwrap();
        // Both tests build two backends and compare them: the global generator is held from seeding to the last
        // draw, or the other test's draws interleave and the "same" weights differ.
        let policy = wog_nn::with_global_rng(|| {
            let policy = Policy::new(&cfg, wog_nn::Device::Cpu, 5).unwrap();
            // The head's adaLN-Zero / final layers start at zero; perturb them so chunks depend on image and prompt.
            policy.perturb_head(9, 0.05);
            policy
        });
        Arc::new(TrainedPolicy::from_policy(policy, None))
    }

    fn observations() -> Vec<Observation> {
        let prompts = ["push", "open the drawer", "pick up the red block and put it in the bowl", "reach", "a", "b c"];
        prompts
            .iter()
            .enumerate()
            .map(|(i, p)| {
                let data = (0..32 * 32 * 3).map(|k| ((k * (i + 3) * 7 + i * 13) % 256) as u8).collect();
                Observation {
                    image: ImageU8::new(32, 32, data).unwrap(),
                    wrist_image: None,
                    state: None,
                    prompt: p.to_string(),
                    noise_seed: Some(100 + i as u64),
                }
            })
            .collect()
    }

    fn max_diff(a: &ActionChunk, b: &ActionChunk) -> f32 {
        assert_eq!((a.horizon, a.action_dim), (b.horizon, b.action_dim));
        a.data.iter().zip(&b.data).map(|(x, y)| (x - y).abs()).fold(0.0, f32::max)
    }

    #[test]
    fn batched_and_one_by_one_replies_agree_through_the_server() {
        let obs = observations();
        let rt = tokio_rt(2).unwrap();
        rt.block_on(async {
            // One by one: max_batch 1, a single client sending the requests in turn.
            let solo = backend();
            let cfg = ServeConfig { port: 0, max_batch: 1, ..ServeConfig::default() };
            let server = wog_serve::bind(cfg, solo.clone()).await.unwrap().spawn();
            let addr = server.local_addr().to_string();
            let mut c = PolicyClient::connect(&addr, None).await.unwrap();
            // Without a noise_seed, the first request of the first connection gets `wog act`'s default seed.
            let unseeded = Observation { noise_seed: None, ..obs[0].clone() };
            let first = c.infer(&unseeded).await.unwrap().actions;
            let direct = solo.act(&unseeded).unwrap();
            assert!(max_diff(&first, &direct) <= TOL, "default seed differs from wog act's");
            let mut alone = vec![];
            for o in &obs {
                alone.push(c.infer(o).await.unwrap().actions);
            }
            c.close().await;
            server.shutdown().await.unwrap();
            assert_eq!(solo.stats(), (8, 8), "1 unseeded + 1 direct + 6, one forward pass each");

            // Batched: 6 clients send at once; the worker waits up to 300 ms to fuse them.
            let fused = backend();
            let cfg = ServeConfig { port: 0, max_batch: 8, batch_timeout_ms: 300, ..ServeConfig::default() };
            let server = wog_serve::bind(cfg, fused.clone()).await.unwrap().spawn();
            let addr = server.local_addr().to_string();
            let mut clients = vec![];
            for _ in &obs {
                clients.push(PolicyClient::connect(&addr, None).await.unwrap());
            }
            let tasks: Vec<_> = clients
                .into_iter()
                .zip(obs.clone())
                .map(|(mut c, o)| tokio::spawn(async move { c.infer(&o).await.unwrap().actions }))
                .collect();
            let mut together = vec![];
            for t in tasks {
                together.push(t.await.unwrap());
            }
            server.shutdown().await.unwrap();
            let (calls, rows) = fused.stats();
            assert_eq!(rows, obs.len());
            assert!(calls < rows, "the 6 requests were never fused ({calls} forward passes)");
            for (i, (a, b)) in alone.iter().zip(&together).enumerate() {
                let d = max_diff(a, b);
                eprintln!("client {i}: max |batched - one by one| = {d:e}");
                assert!(d <= TOL, "client {i}: batched reply differs from the one-by-one reply by {d:e} (> {TOL:e})");
            }
            // Not vacuous: different requests get different chunks.
            assert!(max_diff(&alone[0], &alone[1]) > 1e-3);
        });
    }

    #[test]
    fn bf16_inference_runs_in_bf16_and_stays_close_to_f32() {
        let obs = observations();
        let f32_chunks = backend().act_batch(&obs).unwrap();
        // `backend()` reseeds and perturbs identically, so the two backends hold the same weights.
        let bf16 = Arc::try_unwrap(backend()).ok().unwrap().with_compute(Kind::BFloat16);
        let bf16_chunks = bf16.act_batch(&obs).unwrap();
        let mut worst: f32 = 0.0;
        for (i, (a, b)) in f32_chunks.iter().zip(&bf16_chunks).enumerate() {
            assert!(b.data.iter().all(|v| v.is_finite()), "observation {i}: bf16 chunk is not finite");
            worst = worst.max(max_diff(a, b));
        }
        eprintln!("max |bf16 - f32| over {} chunks = {worst:e}", obs.len());
        // bf16 keeps 8 bits of mantissa: a relative error of ~0.4% per matmul, through the VLM, the head and 10 Euler
        // steps on actions of magnitude ~1. Different from f32 at all shows the matmuls really ran in bf16.
        assert!(worst > 1e-5, "bf16 chunks equal the f32 ones ({worst:e}): autocast did not engage");
        assert!(worst < 0.1, "bf16 chunks differ from f32 by {worst:e}");
    }
}
