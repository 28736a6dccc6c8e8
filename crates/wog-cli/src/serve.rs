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
    /// Loads `checkpoint` (a checkpoint folder, its `checkpoints/` parent or a run's out_dir) on `device`.
    pub fn load(checkpoint: &Path, device: &str) -> Result<Self> {
        let device = wog_nn::parse_device(device)?;
        let (policy, ck) = wog_train::load_policy(checkpoint, device)
            .with_context(|| format!("{}: cannot load the checkpoint", checkpoint.display()))?;
        let norm = match ck.read_text("norm_stats.json")? {
            Some(t) => Some(serde_json::from_str::<ActionNorm>(&t).with_context(|| {
                format!("{}: not a valid norm_stats.json", ck.dir.join("norm_stats.json").display())
            })?),
            None => None,
        };
        Ok(Self::from_policy(policy, norm))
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
            state_dim: None,
            extras: vec![],
        };
        Self { policy: Mutex::new(policy), norm, meta, calls: AtomicUsize::new(0), rows: AtomicUsize::new(0) }
    }

    /// (forward passes, observations answered) so far: rows / calls is the mean fused batch size.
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
        let out = {
            let policy = self.policy.lock().map_err(|_| anyhow::anyhow!("the policy lock is poisoned"))?;
            policy.act_batch_seeded(&images, &prompts, &seeds)?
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
pub struct ServeArgs {
    pub checkpoint: PathBuf,
    pub host: String,
    pub port: u16,
    pub api_key: Option<String>,
    pub max_batch: usize,
    pub resize: bool,
    pub device: String,
}

pub fn run(a: ServeArgs) -> Result<()> {
    let backend = WogBackend::load(&a.checkpoint, &a.device)?;
    let meta = backend.metadata();
    let cfg = ServeConfig {
        host: a.host.clone(),
        port: a.port,
        api_key: a.api_key,
        max_batch: a.max_batch.max(1),
        resize_images: a.resize,
        expected_image: meta.image_size,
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

/// `wog act`: one chunk for one image file through the same backend as the server.
pub fn act(checkpoint: &Path, image: &Path, prompt: &str, resize: bool, device: &str) -> Result<()> {
    let backend = WogBackend::load(checkpoint, device)?;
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
    let obs = Observation { image: img, wrist_image: None, state: None, prompt: prompt.to_string(), noise_seed: None };
    let chunk = backend.infer(std::slice::from_ref(&obs))?.remove(0);
    let rows: Vec<&[f32]> = (0..chunk.horizon).map(|t| chunk.row(t)).collect();
    println!("{}", serde_json::to_string(&serde_json::json!({ "actions": rows, "normalised": backend.normalised() }))?);
    Ok(())
}
