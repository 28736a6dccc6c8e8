//! What the trainer reads: host-side batches from a source (the synthetic task or LeRobot mixtures),
//! deterministic in (seed, position) and resumable at a position.

use crate::synthetic::{SyntheticConfig, SyntheticSource};
use crate::{Result, TrainError};
use serde::{Deserialize, Serialize};
use wog_model::{FutureInput, PolicyBatch};
use wog_nn::{Device, Kind, Tensor};

/// Where samples come from.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "kebab-case", deny_unknown_fields)]
pub enum DataConfig {
    /// The built-in synthetic task (tests, benchmarks): a moving dot whose motion the future frames show.
    Synthetic(SyntheticConfig),
    /// LeRobot v3.0/v2.1 datasets or a weighted mixture of them.
    Lerobot(crate::lerobot::LerobotConfig),
}

/// One batch on the host, row-major.
#[derive(Debug, Clone)]
pub struct HostBatch {
    pub batch: usize,
    pub height: usize,
    pub width: usize,
    /// Cameras of the current frame (1 + the data's `extra_image_keys`).
    pub cameras: usize,
    pub horizon: usize,
    pub action_dim: usize,
    /// [b, cameras, H, W, 3] (empty, with H = W = 0, when `image_features` carries the current frame)
    pub images: Vec<u8>,
    pub instructions: Vec<String>,
    /// [b, horizon, action_dim], normalised.
    pub actions: Vec<f32>,
    /// [b, horizon]
    pub action_mask: Vec<f32>,
    /// [b]
    pub has_actions: Vec<f32>,
    /// Future frames, when the source provides them.
    pub future_frames: Option<HostFrames>,
    /// Cached frozen features of the future frames, instead.
    pub future_features: Option<HostFeatures>,
    /// Cached frozen features of the current frame for the VLM's tower (`frames` = 1; `tokens`: every camera's,
    /// camera after camera).
    pub image_features: Option<HostFeatures>,
    /// [b, state_dim]: the normalised state input (empty, state_dim 0, when the data names no `state_key`).
    pub state: Vec<f32>,
    pub state_dim: usize,
    /// [b, state_target_dim]: the normalised state target of a `state_decoder` (empty without `state_target_key`).
    pub state_target: Vec<f32>,
    pub state_target_dim: usize,
    /// Dataset index of every sample (for per-dataset loss shares).
    pub dataset: Vec<usize>,
}

/// Decoded frames of every sample: `data` is [b, frames, H, W, 3] uint8 (H, W: the batch's image size).
#[derive(Debug, Clone)]
pub struct HostFrames {
    pub frames: usize,
    pub data: Vec<u8>,
}

/// Frozen-encoder features of every sample: `data` is [b, frames, tokens, dim] f32.
#[derive(Debug, Clone)]
pub struct HostFeatures {
    pub frames: usize,
    pub tokens: usize,
    pub dim: usize,
    pub data: Vec<f32>,
}

impl HostFeatures {
    fn rows(&self, start: usize, len: usize) -> Self {
        let per = self.frames * self.tokens * self.dim;
        Self { data: self.data[start * per..(start + len) * per].to_vec(), ..*self }
    }
}

impl HostBatch {
    /// Rows `[start, start + len)` of this batch (a data-parallel rank's share): every per-sample field sliced
    /// alike, the shape fields copied (a per-sample field added to `HostBatch` must be sliced here too).
    pub fn rows(&self, start: usize, len: usize) -> HostBatch {
        let n = self.batch.max(1);
        fn cut<T: Clone>(v: &[T], n: usize, start: usize, len: usize) -> Vec<T> {
            let per = v.len() / n;
            v[start * per..(start + len) * per].to_vec()
        }
        HostBatch {
            batch: len,
            images: cut(&self.images, n, start, len),
            instructions: self.instructions[start..start + len].to_vec(),
            actions: cut(&self.actions, n, start, len),
            action_mask: cut(&self.action_mask, n, start, len),
            has_actions: cut(&self.has_actions, n, start, len),
            future_frames: self
                .future_frames
                .as_ref()
                .map(|f| HostFrames { frames: f.frames, data: cut(&f.data, n, start, len) }),
            future_features: self.future_features.as_ref().map(|f| f.rows(start, len)),
            image_features: self.image_features.as_ref().map(|f| f.rows(start, len)),
            state: cut(&self.state, n, start, len),
            state_target: cut(&self.state_target, n, start, len),
            dataset: self.dataset[start..start + len].to_vec(),
            ..self.clone()
        }
    }

    /// Moves the batch to `device` as the policy's input; images become [b, 3, H, W] in [0, 1] (one camera) or
    /// [b, cameras, 3, H, W].
    pub fn to_policy_batch(&self, device: Device) -> PolicyBatch {
        let (b, h, w) = (self.batch as i64, self.height as i64, self.width as i64);
        let img = |data: &[u8], n: i64| {
            Tensor::from_slice(data).view([n, h, w, 3]).to_device(device).permute([0, 3, 1, 2]).to_kind(Kind::Float)
                / 255.0
        };
        let c = self.cameras.max(1) as i64;
        let images = if c > 1 { img(&self.images, b * c).view([b, c, 3, h, w]) } else { img(&self.images, b) };
        let future = match (&self.future_features, &self.future_frames) {
            (Some(x), _) => Some(FutureInput::Features(vec![Tensor::from_slice(&x.data)
                .view([b, x.frames as i64, x.tokens as i64, x.dim as i64])
                .to_device(device)])),
            (None, Some(x)) => {
                let f = x.frames as i64;
                Some(FutureInput::Frames(img(&x.data, b * f).view([b, f, 3, h, w])))
            }
            (None, None) => None,
        };
        let vision_features = self
            .image_features
            .as_ref()
            .map(|x| Tensor::from_slice(&x.data).view([b, x.tokens as i64, x.dim as i64]).to_device(device));
        let state = (self.state_dim > 0)
            .then(|| Tensor::from_slice(&self.state).view([b, self.state_dim as i64]).to_device(device));
        let state_target = (self.state_target_dim > 0)
            .then(|| Tensor::from_slice(&self.state_target).view([b, self.state_target_dim as i64]).to_device(device));
        PolicyBatch {
            images,
            vision_features,
            state,
            state_target,
            instructions: self.instructions.clone(),
            actions: Tensor::from_slice(&self.actions)
                .view([b, self.horizon as i64, self.action_dim as i64])
                .to_device(device),
            action_mask: Tensor::from_slice(&self.action_mask).view([b, self.horizon as i64]).to_device(device),
            has_actions: Tensor::from_slice(&self.has_actions).to_device(device),
            future,
        }
    }
}

/// A deterministic stream of batches. `position` counts samples drawn; `seek` restores it exactly.
pub trait BatchSource: Send {
    fn next_batch(&mut self, size: usize) -> Result<HostBatch>;
    fn position(&self) -> u64;
    fn seek(&mut self, position: u64) -> Result<()>;
    /// Rank `rank` of `world`'s rows of the next global batch of `size × world` samples, rows
    /// `[rank·size, (rank+1)·size)`; `position` advances by `size × world` (it counts global samples, so
    /// one `seek` restores every rank). The ranks' shards are disjoint and their union, in rank order, is
    /// `next_batch(size × world)`. This default draws the whole global batch and keeps its rows (right for
    /// any deterministic source, at `world` times the data work); a source whose samples are a pure
    /// function of their index overrides it to make only its own.
    fn next_shard(&mut self, size: usize, rank: usize, world: usize) -> Result<HostBatch> {
        if world <= 1 {
            return self.next_batch(size);
        }
        Ok(self.next_batch(size * world)?.rows(rank * size, size))
    }
    /// Names of the datasets, indexed by `HostBatch::dataset`.
    fn dataset_names(&self) -> Vec<String>;
    /// A source over held-out samples (for evaluation), if the data has a split.
    fn held_out(&self) -> Option<Box<dyn BatchSource>>;
    /// Normalisation statistics to store with checkpoints (JSON), if any.
    fn norm_stats_json(&self) -> Option<String> {
        None
    }
}

/// Builds the source a config names. `cache_key`: (encoder, fingerprint) of the model's frozen encoder.
pub fn open_source(
    cfg: &DataConfig,
    seed: u64,
    batch_size: usize,
    cache_key: Option<(&str, &str)>,
) -> Result<Box<dyn BatchSource>> {
    match cfg {
        DataConfig::Synthetic(c) => Ok(Box::new(SyntheticSource::new(c.clone(), seed, false))),
        DataConfig::Lerobot(c) => Ok(Box::new(crate::lerobot::LerobotSource::open(c, seed, batch_size, cache_key)?)),
    }
}

/// Checks that the source's shapes fit the model before the first step.
pub fn check_fits(batch: &HostBatch, model: &wog_model::PolicyConfig) -> Result<()> {
    if batch.image_features.is_none()
        && (batch.height as i64 != model.vlm.image_size || batch.width as i64 != model.vlm.image_size)
    {
        return Err(TrainError::Config(format!(
            "data gives {}x{} images but the model expects {s}x{s} (set vlm.image_size or the data's image size)",
            batch.height,
            batch.width,
            s = model.vlm.image_size
        )));
    }
    if batch.action_dim as i64 != model.head.action_dim || batch.horizon as i64 != model.head.horizon {
        return Err(TrainError::Config(format!(
            "data gives actions [{}, {}] but the model's head expects [{}, {}] (horizon, action_dim)",
            batch.horizon, batch.action_dim, model.head.horizon, model.head.action_dim
        )));
    }
    Ok(())
}
