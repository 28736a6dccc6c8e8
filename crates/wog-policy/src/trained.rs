//! [`TrainedPolicy`]: a checkpoint loaded for acting — the model (with its EMA weights when it was trained with
//! one), its normalisation, and the inference dtype — answering observations with chunks in the robot's units.

use crate::{ActionNorm, Checkpoint, PolicyError, Result};
use std::path::Path;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Mutex, MutexGuard};
use wog_model::{Policy, PolicyConfig};
use wog_nn::{Kind, Tensor};
use wog_serve::{ActionChunk, BackendError, Observation, PolicyBackend, ServeConfig, ServerMetadata};

/// `--dtype auto` (CPU) picks bf16 only where the policy's median chunk takes at most this fraction of f32's.
pub const AUTO_CHUNK_BF16_MAX_RATIO: f64 = 0.9;
/// Timed chunks per dtype of the `--dtype auto` probe (after one warm-up each).
pub const AUTO_PROBE_ROUNDS: usize = 3;

/// Loads `model.safetensors` of a checkpoint into the policy: every tensor whose name and shape match.
/// The VLM, future encoder and head must all be present; the predictor is taken when it fits (`strict`: always).
pub fn load_weights(policy: &Policy, ckpt: &Checkpoint, strict: bool) -> Result<usize> {
    let file = ckpt.model()?;
    let names: std::collections::HashSet<String> = file.names().into_iter().collect();
    let vars = policy.vs.variables();
    let report = wog_nn::io::load_mapped(&policy.vs, std::slice::from_ref(&file), |n| {
        let fits = names.contains(n) && file.shape(n).as_deref() == Some(&vars[n].size()[..]);
        let required = strict || !n.starts_with("predictor.");
        (fits || required).then(|| n.to_string())
    })?;
    Ok(report.loaded)
}

/// A checkpoint trained with `[ema]` acts with the EMA weights (stored as `ema.<name>` in its optimizer file);
/// returns how many tensors were replaced (0 without an EMA, or without an optimizer file).
pub fn apply_ema(policy: &Policy, ck: &Checkpoint) -> Result<usize> {
    if !ck.dir.join("optimizer.safetensors").exists() {
        return Ok(0);
    }
    let opt = ck.optimizer()?;
    let vars = policy.vs.variables();
    let _g = wog_nn::no_grad_guard();
    let mut n = 0;
    for name in opt.names() {
        let Some(target) = name.strip_prefix("ema.") else { continue };
        if let Some(v) = vars.get(target) {
            let t = opt.get(&name)?;
            v.shallow_clone().copy_(&t.to_device(v.device()).to_kind(v.kind()));
            n += 1;
        }
    }
    Ok(n)
}

/// Which weights of a checkpoint act.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub enum Weights {
    /// The EMA weights when the run kept one (`[ema]`), else the trained weights.
    #[default]
    Ema,
    /// The optimizer's weights at the checkpoint's step, ignoring any EMA (to measure what the EMA buys).
    Raw,
}

/// The model of a checkpoint folder (a `step-N` folder, its `checkpoints/` parent or a run's out_dir), with its
/// weights and EMA applied, and the opened checkpoint.
pub fn load_model(path: &Path, device: wog_nn::Device) -> Result<(Policy, Checkpoint)> {
    load_model_with(path, device, Weights::Ema)
}

/// [`load_model`] with the choice of [`Weights`].
pub fn load_model_with(path: &Path, device: wog_nn::Device, weights: Weights) -> Result<(Policy, Checkpoint)> {
    let ck = Checkpoint::open(path)?;
    let text = ck
        .read_text("policy.toml")?
        .ok_or_else(|| PolicyError::Checkpoint(format!("{}: policy.toml is missing", ck.dir.display())))?;
    let cfg = PolicyConfig::from_toml(&text, &ck.dir.join("policy.toml").display().to_string())?;
    let policy = Policy::new(&cfg, device, ck.state.seed)?;
    load_weights(&policy, &ck, true)?;
    if weights == Weights::Ema {
        let n = apply_ema(&policy, &ck)?;
        if n > 0 {
            tracing::info!("acting with the EMA of {n} trained tensors");
        }
    }
    Ok((policy, ck))
}

/// The seed an observation without `noise_seed` gets: the server's default for the first request of its first
/// connection, so `wog act` answers exactly what a fresh `wog serve` answers its first request.
pub fn default_seed() -> u64 {
    wog_serve::request_seed(ServeConfig::default().noise_seed, 0, 0)
}

/// A trained policy: observations in, `[horizon, action_dim]` chunks in the robot's units out.
///
/// Row i of a batch depends only on observation i and its `noise_seed` (see [`Policy::act_batch_seeded`]), so
/// batching requests never changes an answer. Without a `norm_stats.json` in the checkpoint chunks stay in the
/// normalised space ([`TrainedPolicy::normalised`]).
pub struct TrainedPolicy {
    /// libtorch modules are not `Sync`; callers act from one thread at a time, the lock only makes it sound.
    policy: Mutex<Policy>,
    norm: Option<ActionNorm>,
    meta: ServerMetadata,
    /// Cameras the model reads (`vlm.cameras`): 1, or 2 with `observation/wrist_image` as the second.
    cameras: usize,
    /// Compute dtype: f32, or bf16 by libtorch's autocast from the f32 weights (as `run.dtype` trains).
    compute: Kind,
    /// Forward passes run and observations answered.
    calls: AtomicUsize,
    rows: AtomicUsize,
}

impl TrainedPolicy {
    /// Loads a checkpoint (a `step-N` folder, its `checkpoints/` parent or a run's out_dir) on `device`
    /// (`cpu`, `cuda`, `cuda:N`) to act in `dtype`: `f32`, `bf16` (autocast from the f32 weights), `int8` (the
    /// vision tower's linear layers in int8 on the CPU, at the ranges `wog quantize` calibrated into the
    /// checkpoint), or `auto` (on the CPU, bf16 only where this policy's own chunk is faster in it: a few
    /// chunks timed in each at load, [`TrainedPolicy::probe_chunk_dtype`]; elsewhere a short matmul probe; the
    /// log says which and why). An explicit `bf16` on a CPU without fast bf16 is warned about with the measured
    /// ratio.
    pub fn load(path: &Path, device: &str, dtype: &str) -> Result<Self> {
        Self::load_with(path, device, dtype, Weights::Ema)
    }

    /// [`TrainedPolicy::load`] with the choice of [`Weights`] (`wog serve --raw-weights`).
    pub fn load_with(path: &Path, device: &str, dtype: &str, weights: Weights) -> Result<Self> {
        /// How the dtype is settled: known before loading, or by timing the loaded policy.
        enum Compute {
            Int8,
            Probe,
            Fixed(Kind),
        }
        let device = wog_nn::parse_device(device)?;
        // Settled before the weights are read where it can be, so a dtype the device cannot run fails fast.
        let plan = match dtype {
            "int8" if device != wog_nn::Device::Cpu => {
                return Err(PolicyError::Dtype("int8 (the int8 kernels run on the CPU only)".into()))
            }
            "int8" => Compute::Int8,
            "auto" if device == wog_nn::Device::Cpu => Compute::Probe,
            _ => {
                let choice =
                    wog_nn::autocast::resolve_dtype(dtype, device).map_err(|_| PolicyError::Dtype(dtype.into()))?;
                // A measured choice is logged (a slow bf16 as a warning); an explicit f32 is not news.
                match choice.bf16_over_f32 {
                    Some(r) if choice.kind == Kind::BFloat16 && r > 1.0 => tracing::warn!("{}", choice.reason),
                    Some(_) => tracing::info!("{}", choice.reason),
                    None => tracing::debug!("{}", choice.reason),
                }
                Compute::Fixed(choice.kind)
            }
        };
        let (policy, ck) = load_model_with(path, device, weights)?;
        if let Compute::Int8 = plan {
            // The vision tower's linear layers in int8 at the checkpoint's calibrated ranges ([`crate::int8`]),
            // everything else f32; before wrapping, which prepacks the layers left in f32.
            let cal = crate::int8::read(&ck)?;
            let n = crate::int8::apply(&policy, &cal)?;
            tracing::info!(
                "dtype int8: {n} vision-tower linear layers in int8 (calibrated on {} frames of {})",
                cal.frames,
                cal.source
            );
        }
        let mut tp = Self::from_policy(policy, ActionNorm::from_checkpoint(&ck)?);
        tp.compute = match plan {
            Compute::Int8 => Kind::Float,
            Compute::Fixed(kind) => kind,
            Compute::Probe => match tp.probe_chunk_dtype() {
                Ok((kind, reason)) => {
                    tracing::info!("{reason}");
                    kind
                }
                Err(e) => {
                    tracing::warn!("dtype auto: f32 (the chunk probe failed: {e})");
                    Kind::Float
                }
            },
        };
        Ok(tp)
    }

    /// Wraps a policy already in memory (`norm`: how to un-normalise its chunks; `None` leaves them normalised).
    /// Its head's weights are copied for the native sampler ([`Policy::compile_native_head`]) and, on the CPU, its
    /// vision towers' f32 linear layers are prepacked for oneDNN
    /// ([`wog_nn::layers::Linear::prepack_f32`]): change the weights before wrapping, not after.
    pub fn from_policy(mut policy: Policy, norm: Option<ActionNorm>) -> Self {
        if let Err(e) = policy.compile_native_head() {
            tracing::warn!("the DiT head integrates through libtorch: its native copy failed ({e})");
        }
        let towers = crate::int8::quantisable_linears(&policy);
        if policy.device() == wog_nn::Device::Cpu {
            // The vision towers' f32 linears (those not in int8) on oneDNN's prepacked weights: on two threads the
            // DINOv2-S tower took 38 ms against 44 (Zen 3, medians of four alternating runs); on one thread it was
            // level there (62 against 60), and 29.7 against 60-90 ms on a Zen 5 (three alternating pairs;
            // BENCHMARKS.md), so every thread count prepacks.
            if let Err(e) = towers.iter().filter(|(_, l)| !l.is_int8()).try_for_each(|(_, l)| l.prepack_f32()) {
                tracing::warn!("the vision towers' linear layers stay on libtorch's linear: {e}");
                towers.iter().filter(|(_, l)| l.is_prepacked()).for_each(|(_, l)| l.clear_int8());
            } else if let Err(e) = policy.vlm.vision.iter().try_for_each(|t| t.fuse_qkv().map(drop)) {
                // q, k and v as one prepacked GEMM of 3 x dim outputs; without it each runs alone, same result.
                tracing::warn!("the vision towers' q, k and v stay three GEMMs: {e}");
            }
        }
        let count = |f: fn(&wog_nn::layers::Linear) -> bool| towers.iter().filter(|(_, l)| f(l)).count();
        let (int8, packed) = (count(|l| l.is_int8()), count(|l| l.is_prepacked()));
        tracing::info!(
            "acting path: DiT head {}; vision towers' linear layers: {int8} int8, {packed} f32 on oneDNN's prepacked \
             weights, {} f32 through libtorch",
            if policy.has_native_head() { "native (f32 on the CPU)" } else { "through libtorch" },
            towers.len() - int8 - packed
        );
        let s = policy.cfg.vlm.image_size as usize;
        let meta = ServerMetadata {
            model: policy.cfg.name.clone(),
            action_dim: policy.cfg.head.action_dim as usize,
            action_horizon: policy.cfg.head.horizon as usize,
            norm_key: norm.as_ref().map(|n| n.dataset.clone()),
            image_size: Some((s, s)),
            state_dim: policy.cfg.head.state_dim.map(|d| d as usize),
            // A model of two cameras also needs observation/wrist_image: say which it reads.
            extras: match policy.cfg.vlm.cameras {
                1 => vec![],
                _ => vec![(
                    "image_keys".into(),
                    wog_serve::protocol::MetaValue::List(
                        [wog_serve::protocol::KEY_IMAGE, wog_serve::protocol::KEY_WRIST]
                            .map(|k| wog_serve::protocol::MetaValue::Str(k.into()))
                            .into(),
                    ),
                )],
            },
        };
        let cameras = policy.cfg.vlm.cameras.max(1) as usize;
        Self { policy: Mutex::new(policy), norm, meta, cameras, compute: Kind::Float, calls: 0.into(), rows: 0.into() }
    }

    /// `--dtype auto` on the CPU: times this policy's batch-1 chunk in f32 and in bf16 (autocast) on a grey frame,
    /// one warm-up each and then [`AUTO_PROBE_ROUNDS`] alternating rounds, and returns bf16 only where its median
    /// chunk takes at most [`AUTO_CHUNK_BF16_MAX_RATIO`] of f32's (bf16 changes the actions a little; a smaller gain
    /// is not worth it), with the reason to log. The chunk, not a matmul: on an AVX512-BF16 Zen 5 a bf16 matmul ran
    /// at 0.25x the f32 time while the policy's chunk was slower in bf16 (its casts, softmax and small GEMMs;
    /// bench/results/inference.md). The counters of [`TrainedPolicy::stats`] start from zero after it.
    pub fn probe_chunk_dtype(&mut self) -> Result<(Kind, String)> {
        let s = self.image_size();
        let frame = wog_serve::ImageU8::new(s, s, vec![128; s * s * 3]).map_err(PolicyError::Output)?;
        let mut obs = Observation::new(frame.clone(), "probe the dtype");
        obs.wrist_image = (self.cameras == 2).then_some(frame);
        obs.state = self.meta.state_dim.map(|d| vec![0.0; d]);
        obs.noise_seed = Some(0);
        let mut chunk = |kind: Kind| -> Result<f64> {
            self.compute = kind;
            let t0 = std::time::Instant::now();
            self.act(&obs)?;
            Ok(t0.elapsed().as_secs_f64() * 1e3)
        };
        let (mut f32_ms, mut bf16_ms) = (Vec::new(), Vec::new());
        chunk(Kind::Float)?;
        chunk(Kind::BFloat16)?;
        for _ in 0..AUTO_PROBE_ROUNDS {
            f32_ms.push(chunk(Kind::Float)?);
            bf16_ms.push(chunk(Kind::BFloat16)?);
        }
        self.compute = Kind::Float;
        self.calls.store(0, Ordering::Relaxed);
        self.rows.store(0, Ordering::Relaxed);
        let median = |v: &mut Vec<f64>| {
            v.sort_by(f64::total_cmp);
            v[v.len() / 2]
        };
        let (f, b) = (median(&mut f32_ms), median(&mut bf16_ms));
        let threads = wog_nn::get_num_threads();
        Ok(if b <= AUTO_CHUNK_BF16_MAX_RATIO * f {
            (
                Kind::BFloat16,
                format!("dtype auto: bf16 (a chunk took {b:.1} ms in bf16 against {f:.1} in f32 on {threads} threads)"),
            )
        } else {
            (
                Kind::Float,
                format!("dtype auto: f32 (a chunk took {f:.1} ms in f32 against {b:.1} in bf16 on {threads} threads)"),
            )
        })
    }

    /// The compute dtype the policy acts in (f32, or bf16 by autocast; int8's layers are within f32).
    pub fn compute(&self) -> Kind {
        self.compute
    }

    /// Acts in `kind` (f32, or bf16 by autocast).
    pub fn with_compute(self, kind: Kind) -> Self {
        Self { compute: kind, ..self }
    }

    /// Samples chunks with the initial noise scaled by `scale` (the head's `sample_noise`: 1 = as trained, 0 =
    /// deterministic from the noise mean), overriding the checkpoint's value.
    pub fn with_sample_noise(self, scale: f64) -> Self {
        self.model().cfg.head.sample_noise = scale;
        self
    }

    /// What a server announces to its clients: model name, action shape, image size, state size.
    pub fn metadata(&self) -> &ServerMetadata {
        &self.meta
    }

    pub fn norm(&self) -> Option<&ActionNorm> {
        self.norm.as_ref()
    }

    /// Whether the chunks are still in the normalised space (the checkpoint has no `norm_stats.json`).
    pub fn normalised(&self) -> bool {
        self.norm.is_none()
    }

    /// The model's square input size in pixels.
    pub fn image_size(&self) -> usize {
        self.meta.image_size.map(|s| s.0).unwrap_or(0)
    }

    /// The model itself (for probes that need its parts: z, the head's conditions).
    pub fn model(&self) -> MutexGuard<'_, Policy> {
        self.policy.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// (forward passes, observations answered) so far: rows / calls is the mean fused batch size.
    pub fn stats(&self) -> (usize, usize) {
        (self.calls.load(Ordering::Relaxed), self.rows.load(Ordering::Relaxed))
    }

    /// One chunk for one observation (its noise from `noise_seed`, else [`default_seed`]).
    pub fn act(&self, obs: &Observation) -> Result<ActionChunk> {
        Ok(self.act_batch(std::slice::from_ref(obs))?.remove(0))
    }

    /// The observations' camera images as the model's uint8 input, checked against its size and camera count:
    /// [n, s, s, 3], or [n, 2, s, s, 3] (observation/image, then observation/wrist_image) for a model of two.
    pub fn images(&self, obs: &[Observation]) -> Result<Tensor> {
        let s = self.image_size();
        let bad = |index: usize, msg: String| PolicyError::Observation { index, msg };
        let cameras = self.cameras;
        let mut pixels = Vec::with_capacity(obs.len() * cameras * s * s * 3);
        for (i, o) in obs.iter().enumerate() {
            // Camera 0 is observation/image; camera 1 (a model of two cameras) observation/wrist_image.
            let wrist = match (cameras, &o.wrist_image) {
                (1, _) => None,
                (2, Some(w)) => Some(w),
                (2, None) => {
                    return Err(bad(i, "this model reads two cameras: observation/wrist_image is missing".into()))
                }
                (c, _) => {
                    return Err(bad(i, format!("this model reads {c} cameras; an observation carries two at most")))
                }
            };
            for (key, img) in std::iter::once(("image", &o.image)).chain(wrist.map(|w| ("wrist_image", w))) {
                if img.height != s || img.width != s {
                    return Err(bad(
                        i,
                        format!("observation/{key} is {}x{}, the model expects {s}x{s}", img.height, img.width),
                    ));
                }
                pixels.extend_from_slice(&img.data);
            }
        }
        Ok(match cameras {
            1 => Tensor::from_slice(&pixels).view([obs.len() as i64, s as i64, s as i64, 3]),
            c => Tensor::from_slice(&pixels).view([obs.len() as i64, c as i64, s as i64, s as i64, 3]),
        })
    }

    /// One forward pass for several observations: one chunk each, in order.
    pub fn act_batch(&self, obs: &[Observation]) -> Result<Vec<ActionChunk>> {
        let bad = |index: usize, msg: String| PolicyError::Observation { index, msg };
        let prompts: Vec<String> = obs.iter().map(|o| o.prompt.clone()).collect();
        let seeds: Vec<u64> = obs.iter().map(|o| o.noise_seed.unwrap_or_else(default_seed)).collect();
        let (h, d) = (self.meta.action_horizon, self.meta.action_dim);
        let images = self.images(obs)?;
        let state = match self.meta.state_dim {
            None => None,
            Some(sd) => {
                let mut v = Vec::with_capacity(obs.len() * sd);
                for (i, o) in obs.iter().enumerate() {
                    match &o.state {
                        Some(st) if st.len() == sd => v.extend_from_slice(st),
                        Some(st) => {
                            return Err(bad(
                                i,
                                format!("observation/state has {} values, the model takes {sd}", st.len()),
                            ))
                        }
                        None => return Err(bad(i, format!("this model needs observation/state ({sd} values)"))),
                    }
                }
                let norm = self
                    .norm
                    .as_ref()
                    .ok_or_else(|| PolicyError::Norm("a state-input checkpoint needs its norm_stats.json".into()))?;
                norm.normalise_state(&mut v)?;
                Some(Tensor::from_slice(&v).view([obs.len() as i64, sd as i64]))
            }
        };
        let out = {
            let policy = self.model();
            // Autocast is thread-local: it is switched on here, in the thread that runs the forward pass.
            wog_nn::autocast::with_autocast(policy.device(), self.compute, || {
                policy.act_batch_seeded(&images, state.as_ref(), &prompts, &seeds)
            })??
        };
        self.calls.fetch_add(1, Ordering::Relaxed);
        self.rows.fetch_add(obs.len(), Ordering::Relaxed);
        let flat = wog_nn::cpu::to_vec(&out)?;
        if flat.len() != obs.len() * h * d {
            return Err(PolicyError::Output(format!(
                "the policy returned {} values, expected {}x{h}x{d}",
                flat.len(),
                obs.len()
            )));
        }
        flat.chunks(h * d)
            .map(|c| {
                let mut c = c.to_vec();
                if let Some(n) = &self.norm {
                    n.unnormalise(&mut c)?;
                }
                ActionChunk::new(h, d, c).map_err(PolicyError::Output)
            })
            .collect()
    }
}

impl PolicyBackend for TrainedPolicy {
    fn metadata(&self) -> ServerMetadata {
        self.meta.clone()
    }

    /// All observations stacked into one [b, H, W, 3] uint8 tensor, one forward pass.
    fn infer_batch(&self, obs: &[Observation]) -> std::result::Result<Vec<ActionChunk>, BackendError> {
        Ok(self.act_batch(obs)?)
    }
}
