//! `wog serve`: a trained checkpoint behind wog-serve's openpi-compatible websocket server, and the backend
//! `wog act` shares (so a one-off prediction un-normalises exactly as the server does).

use anyhow::{bail, Context, Result};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use wog_model::Policy;
use wog_nn::{Kind, Tensor};
use wog_serve::{ActionChunk, ImageU8, Observation, PolicyBackend, ServeConfig, ServerMetadata};
use wog_train::lerobot::ActionNorm;

/// A loaded checkpoint as a [`PolicyBackend`]: one `act_batch_seeded` per fused batch (each row's noise from its
/// observation's `noise_seed`, so fusing requests never changes an answer), then per-chunk un-normalisation with
/// the checkpoint's `norm_stats.json` when it has one.
pub struct WogBackend {
    /// libtorch modules are not `Sync`; the server calls from one inference thread, the lock only makes it sound.
    policy: Mutex<Policy>,
    norm: Option<ActionNorm>,
    meta: ServerMetadata,
    /// Compute dtype of inference: f32, or bf16 by libtorch's autocast from the f32 weights (as `run.dtype` trains).
    compute: Kind,
    /// Forward passes run and observations answered (for tests and the benchmark).
    calls: AtomicUsize,
    rows: AtomicUsize,
}

/// The seed an observation without `noise_seed` gets here: the server's default for the first request of its first
/// connection, so `wog act` answers exactly what a fresh `wog serve` answers its first request.
pub fn default_seed() -> u64 {
    wog_serve::request_seed(ServeConfig::default().noise_seed, 0, 0)
}

impl WogBackend {
    /// Loads `checkpoint` (a checkpoint folder, its `checkpoints/` parent or a run's out_dir) on `device`, to
    /// infer in `dtype` (`f32` or `bf16`).
    pub fn load(checkpoint: &Path, device: &str, dtype: &str) -> Result<Self> {
        let compute = wog_nn::autocast::compute_kind(dtype)
            .ok_or_else(|| anyhow::anyhow!("--dtype: got `{dtype}`, expected f32 or bf16"))?;
        let device = wog_nn::parse_device(device)?;
        let (policy, ck) = wog_train::load_policy(checkpoint, device)
            .with_context(|| format!("{}: cannot load the checkpoint", checkpoint.display()))?;
        let norm = ActionNorm::from_checkpoint(&ck)?;
        Ok(Self::from_policy(policy, norm).with_compute(compute))
    }

    /// Infers in `kind` (f32, or bf16 by autocast).
    pub fn with_compute(self, kind: Kind) -> Self {
        Self { compute: kind, ..self }
    }

    /// Wraps a policy already in memory (`norm`: how to un-normalise its chunks; `None` leaves them normalised).
    pub fn from_policy(policy: Policy, norm: Option<ActionNorm>) -> Self {
        let s = policy.cfg.vlm.image_size as usize;
        let meta = ServerMetadata {
            model: policy.cfg.name.clone(),
            action_dim: policy.cfg.head.action_dim as usize,
            action_horizon: policy.cfg.head.horizon as usize,
            norm_key: norm.as_ref().map(|n| n.dataset.clone()),
            image_size: Some((s, s)),
            state_dim: policy.cfg.head.state_dim.map(|d| d as usize),
            extras: vec![],
        };
        Self {
            policy: Mutex::new(policy),
            norm,
            meta,
            compute: Kind::Float,
            calls: AtomicUsize::new(0),
            rows: AtomicUsize::new(0),
        }
    }

    /// (forward passes, observations answered) so far: rows / calls is the mean fused batch size.
    #[cfg_attr(not(test), allow(dead_code))]
    pub fn stats(&self) -> (usize, usize) {
        (self.calls.load(Ordering::Relaxed), self.rows.load(Ordering::Relaxed))
    }

    /// Whether the chunks this backend returns are still in the normalised space (no `norm_stats.json`).
    pub fn normalised(&self) -> bool {
        self.norm.is_none()
    }

    /// The model's square input size.
    pub fn image_size(&self) -> usize {
        self.meta.image_size.map(|s| s.0).unwrap_or(0)
    }

    fn infer(&self, obs: &[Observation]) -> Result<Vec<ActionChunk>> {
        let s = self.image_size();
        let mut pixels = Vec::with_capacity(obs.len() * s * s * 3);
        for (i, o) in obs.iter().enumerate() {
            if o.image.height != s || o.image.width != s {
                bail!("observation {i}: image is {}x{}, the model expects {s}x{s}", o.image.height, o.image.width);
            }
            pixels.extend_from_slice(&o.image.data);
        }
        let prompts: Vec<String> = obs.iter().map(|o| o.prompt.clone()).collect();
        let seeds: Vec<u64> = obs.iter().map(|o| o.noise_seed.unwrap_or_else(default_seed)).collect();
        let (h, d) = (self.meta.action_horizon, self.meta.action_dim);
        let images = Tensor::from_slice(&pixels).view([obs.len() as i64, s as i64, s as i64, 3]);
        let state = match self.meta.state_dim {
            None => None,
            Some(d) => {
                let mut v = Vec::with_capacity(obs.len() * d);
                for (i, o) in obs.iter().enumerate() {
                    match &o.state {
                        Some(st) if st.len() == d => v.extend_from_slice(st),
                        Some(st) => {
                            bail!("observation {i}: observation/state has {} values, the model takes {d}", st.len())
                        }
                        None => bail!("observation {i}: this model needs observation/state ({d} values)"),
                    }
                }
                let norm = self.norm.as_ref().context("a state-input checkpoint needs its norm_stats.json")?;
                norm.normalise_state(&mut v)?;
                Some(Tensor::from_slice(&v).view([obs.len() as i64, d as i64]))
            }
        };
        let out = {
            let policy = self.policy.lock().map_err(|_| anyhow::anyhow!("the policy lock is poisoned"))?;
            // Autocast is thread-local: it is switched on here, in the thread that runs the forward pass.
            wog_nn::autocast::with_autocast(policy.device(), self.compute, || {
                policy.act_batch_seeded(&images, state.as_ref(), &prompts, &seeds)
            })??
        };
        self.calls.fetch_add(1, Ordering::Relaxed);
        self.rows.fetch_add(obs.len(), Ordering::Relaxed);
        let flat: Vec<f32> =
            Vec::<f32>::try_from(&out.to_kind(Kind::Float).to_device(wog_nn::Device::Cpu).flatten(0, -1))?;
        if flat.len() != obs.len() * h * d {
            bail!("the policy returned {} values, expected {}x{h}x{d}", flat.len(), obs.len());
        }
        flat.chunks(h * d)
            .map(|c| {
                let mut c = c.to_vec();
                if let Some(n) = &self.norm {
                    n.unnormalise(&mut c)?;
                }
                ActionChunk::new(h, d, c).map_err(anyhow::Error::msg)
            })
            .collect()
    }
}

impl PolicyBackend for WogBackend {
    fn metadata(&self) -> ServerMetadata {
        self.meta.clone()
    }

    /// All observations stacked into one [b, H, W, 3] uint8 tensor, one forward pass.
    fn infer_batch(&self, obs: &[Observation]) -> std::result::Result<Vec<ActionChunk>, String> {
        self.infer(obs).map_err(|e| format!("{e:#}"))
    }
}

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
    /// Inference dtype: f32, or bf16 (libtorch's autocast from the f32 weights; 1.6x faster chunks at the
    /// Meta-World size on this CPU, BENCHMARKS.md).
    #[arg(long, default_value = "f32")]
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
}

/// libtorch intra-op threads while serving: `OMP_NUM_THREADS` when set, else every core but one (left to the
/// websocket I/O thread). Measured with the tiny policy on the loaded 2-core box (bench/results/serve.md): 2 threads
/// gave a 168 ms p50 round trip (6 s p99), 1 thread 12 ms, because spinning intra-op workers starve the I/O thread.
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
    let backend = WogBackend::load(&a.checkpoint, &a.device, &a.dtype)?;
    let meta = backend.metadata();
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
pub fn act(
    checkpoint: &Path,
    image: &Path,
    prompt: &str,
    resize: bool,
    device: &str,
    dtype: &str,
    seed: Option<u64>,
) -> Result<()> {
    let backend = WogBackend::load(checkpoint, device, dtype)?;
    let s = backend.image_size();
    let img = ImageU8::load(image).map_err(anyhow::Error::msg)?;
    let img = if img.height != s || img.width != s {
        if !resize {
            bail!(
                "{}: image is {}x{}, the model expects {s}x{s} (pass --resize to resize it)",
                image.display(),
                img.width,
                img.height
            );
        }
        img.resize_with_pad(s, s)
    } else {
        img
    };
    let obs = Observation { image: img, wrist_image: None, state: None, prompt: prompt.to_string(), noise_seed: seed };
    let chunk = backend.infer(std::slice::from_ref(&obs))?.remove(0);
    let rows: Vec<&[f32]> = (0..chunk.horizon).map(|t| chunk.row(t)).collect();
    println!("{}", serde_json::to_string(&serde_json::json!({ "actions": rows, "normalised": backend.normalised() }))?);
    Ok(())
}

#[cfg(test)]
mod tests {
    //! Batching through the real server with a real (tiny, random) policy does not change any client's answer.
    use super::*;
    use wog_serve::{ImageU8, PolicyClient};

    /// Batched kernels reassociate float sums (GEMM blocking for b = 1 vs b = 6, masked left padding of shorter
    /// prompts), so chunks agree to this absolute tolerance on normalised actions of magnitude ~1 (measured: at
    /// most 3.6e-7).
    const TOL: f32 = 1e-5;

    fn backend() -> Arc<WogBackend> {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs/models/tiny.toml");
        let cfg = wog_model::PolicyConfig::from_file(&path).unwrap();
        let policy = Policy::new(&cfg, wog_nn::Device::Cpu, 5).unwrap();
        // The head's adaLN-Zero / final layers start at zero; perturb them so chunks depend on image and prompt.
        wog_nn::manual_seed(9);
        wog_nn::no_grad(|| {
            for (name, mut t) in wog_nn::io::named_variables(&policy.vs) {
                if name.starts_with("head.") {
                    let _ = t.g_add_(&(t.randn_like() * 0.05));
                }
            }
        });
        Arc::new(WogBackend::from_policy(policy, None))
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
            let direct = solo.infer(std::slice::from_ref(&unseeded)).unwrap().remove(0);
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
        let f32_chunks = backend().infer(&obs).unwrap();
        // `backend()` reseeds and perturbs identically, so the two backends hold the same weights.
        let bf16 = Arc::try_unwrap(backend()).ok().unwrap().with_compute(Kind::BFloat16);
        let bf16_chunks = bf16.infer(&obs).unwrap();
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
