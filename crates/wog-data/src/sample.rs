//! WoG samples: for timestep t of an episode, the current frame, the instruction, the action chunk A[t:t+H]
//! (padded past the episode's end by repeating its last action, with a mask; never wrapped into the next
//! episode), and the future frames at t+s, t+2s, ..., t+F*s clamped to the episode's last frame (clamps recorded).

use serde::{Deserialize, Serialize};

use crate::error::{input_err, Result};
use crate::image::Image;
use crate::lerobot::LeRobotDataset;
use crate::mixture::ActionTransform;
use crate::norm::{normalise, FeatureStats, NormMode};

/// Sampling parameters (TOML `[data.sample]` or a mixture's `[sample]`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SampleSpec {
    /// Action chunk length H (16).
    pub horizon: usize,
    /// Number of future frames F (4).
    pub num_future: usize,
    /// Steps between future frames (4): frames t+4, t+8, t+12, t+16.
    pub future_stride: usize,
    /// Visual feature used as the camera image (the main camera: the future frames are its frames).
    pub image_key: String,
    /// Further cameras of the current frame, in this order (e.g. `["observation.images.wrist"]`), for a VLM that
    /// reads several (`vlm.cameras` = 1 + their number). Only the current frame is read from them.
    pub extra_image_keys: Vec<String>,
    /// Numeric feature used as the action.
    pub action_key: String,
    /// Resize every image to [height, width] (None: keep the dataset's size).
    pub image_size: Option<[usize; 2]>,
    /// Action normalisation.
    pub norm: NormMode,
    /// Decode the future frames (false when a feature cache supplies them).
    pub decode_future: bool,
    /// Decode the current frame (false when a feature cache supplies the VLM's features of it: the
    /// sample's `image` is then 0x0).
    pub decode_current: bool,
    /// Numeric feature given to the policy as its state input at frame t (e.g. `observation.state`,
    /// the proprioception pi0 / SmolVLA take), normalised with the dataset's stats of it in `norm`'s mode.
    /// None: the policy sees RGB only (the paper's setting).
    pub state_key: Option<String>,
    /// Numeric feature at frame t that a policy with a `state_decoder` regresses during training
    /// (e.g. `observation.environment_state`), normalised like `state_key`; never a policy input. Every
    /// source of the mixture must have it.
    pub state_target_key: Option<String>,
    /// The dims of `state_target_key` that are the target, in this order (None: all of them), e.g. `[36, 37, 38]`
    /// for Meta-World's goal position alone.
    pub state_target_dims: Option<Vec<usize>>,
    /// Width of the masked zero actions of action-free samples when no source of the mixture has actions (a
    /// mixture of videos only: condition-space diagnostics, or the condition loss alone). With a labelled
    /// source its action width is used.
    pub action_dim: Option<usize>,
}

impl Default for SampleSpec {
    fn default() -> Self {
        Self {
            horizon: 16,
            num_future: 4,
            future_stride: 4,
            image_key: "observation.image".into(),
            extra_image_keys: Vec::new(),
            action_key: "action".into(),
            image_size: None,
            norm: NormMode::BoundsQ99,
            decode_future: true,
            decode_current: true,
            state_key: None,
            state_target_key: None,
            state_target_dims: None,
            action_dim: None,
        }
    }
}

/// One training sample.
#[derive(Clone, Debug)]
pub struct Sample {
    pub dataset: String,
    pub episode: usize,
    pub t: usize,
    /// Current frame [H, W, 3] u8 (0x0 when `decode_current` is off).
    pub image: Image,
    /// [extra_image_keys] the further cameras' current frames (empty when `decode_current` is off).
    pub extra_images: Vec<Image>,
    pub instruction: String,
    /// [horizon, action_dim], normalised (zeros when `has_actions` is false).
    pub actions: Vec<f32>,
    pub action_dim: usize,
    /// [horizon]: false past the episode's end (and everywhere when the dataset has no actions).
    pub action_mask: Vec<bool>,
    pub has_actions: bool,
    /// [num_future] frames [H, W, 3] (empty when `decode_future` is off).
    pub future: Vec<Image>,
    /// [num_future]: true where the wanted index was past the last frame.
    pub future_clamped: Vec<bool>,
    /// [num_future] frame indices within the episode actually used.
    pub future_frame_idx: Vec<usize>,
    /// [state_dim] the normalised `state_key` feature at t (empty without one).
    pub state: Vec<f32>,
    /// [state_target_dim] the normalised `state_target_key` feature at t (empty without one).
    pub state_target: Vec<f32>,
}

impl Sample {
    /// The frames for a VAE-type encoder: the current frame first, then the future frames.
    pub fn vae_frames(&self) -> Vec<&Image> {
        std::iter::once(&self.image).chain(self.future.iter()).collect()
    }
}

/// Future frame indices and clamp flags for timestep `t` of an episode of `len` frames.
pub fn future_indices(spec: &SampleSpec, t: usize, len: usize) -> (Vec<usize>, Vec<bool>) {
    (1..=spec.num_future)
        .map(|j| {
            let want = t + j * spec.future_stride;
            (want.min(len - 1), want > len - 1)
        })
        .unzip()
}

/// The action chunk A[t:t+H] of an episode's [len, dim] actions: padded by repeating the last action.
pub fn action_chunk(actions: &[f32], dim: usize, t: usize, horizon: usize) -> (Vec<f32>, Vec<bool>) {
    let len = actions.len() / dim;
    let mut out = Vec::with_capacity(horizon * dim);
    let mut mask = Vec::with_capacity(horizon);
    for k in 0..horizon {
        let i = (t + k).min(len - 1);
        out.extend_from_slice(&actions[i * dim..(i + 1) * dim]);
        mask.push(t + k < len);
    }
    (out, mask)
}

/// Build the sample for (episode, t) of `ds`.
/// `stats`: the dataset's own action statistics (normalisation happens in the dataset's action space, then
/// `transform` maps to the training action space). `has_actions == false` gives zero actions, all-false mask.
#[allow(clippy::too_many_arguments)]
pub fn build_sample(
    ds: &LeRobotDataset,
    name: &str,
    episode: usize,
    t: usize,
    spec: &SampleSpec,
    stats: Option<&FeatureStats>,
    transform: &ActionTransform,
    has_actions: bool,
) -> Result<Sample> {
    if episode >= ds.num_episodes() {
        return Err(input_err(format!("{name}: episode {episode} out of range (0..{})", ds.num_episodes())));
    }
    let len = ds.episode(episode).length;
    if t >= len {
        return Err(input_err(format!("{name}: t={t} out of range for episode {episode} ({len} frames)")));
    }
    let (future_frame_idx, future_clamped) = future_indices(spec, t, len);
    let fit = |img: &Image| match spec.image_size {
        Some([h, w]) => img.resize(h, w),
        None => img.clone(),
    };
    let empty = || Image { height: 0, width: 0, data: Vec::new() };
    let mut want = Vec::new();
    if spec.decode_current {
        want.push(t);
    }
    if spec.decode_future {
        want.extend_from_slice(&future_frame_idx);
    }
    let (image, future) = if want.is_empty() {
        (empty(), Vec::new())
    } else {
        let frames = ds.frames_for(episode, &spec.image_key, &want)?;
        let mut it = frames.iter();
        let image = if spec.decode_current { fit(it.next().expect("asked for t")) } else { empty() };
        (image, it.map(fit).collect())
    };
    let extra_images = if spec.decode_current {
        let one = |k: &String| Ok(fit(&ds.frames_for(episode, k, &[t])?.remove(0)));
        spec.extra_image_keys.iter().map(one).collect::<Result<Vec<_>>>()?
    } else {
        Vec::new()
    };
    let instruction = ds.instruction(episode, t)?.to_string();
    let (actions, action_mask, action_dim) = if has_actions {
        let col = ds.column(&spec.action_key).ok_or_else(|| {
            input_err(format!("{name}: no action feature '{}' (set has_actions = false?)", spec.action_key))
        })?;
        let dim = col.dim;
        let (mut a, mask) = action_chunk(ds.episode_values(episode, &spec.action_key)?, dim, t, spec.horizon);
        if let Some(s) = stats {
            if s.dim() != dim {
                return Err(input_err(format!(
                    "{name}: action statistics have {} dims, '{}' has {dim}",
                    s.dim(),
                    spec.action_key
                )));
            }
            normalise(s, spec.norm, None, &mut a)?;
        }
        let (a, out_dim) = transform.apply_rows(&a, dim)?;
        (a, mask, out_dim)
    } else {
        let dim = transform.out_dim(ds.column(&spec.action_key).map_or(0, |c| c.dim));
        (vec![0.0; spec.horizon * dim], vec![false; spec.horizon], dim)
    };
    let state = match &spec.state_key {
        Some(key) => state_at(ds, name, episode, t, key, spec.norm)?,
        None => Vec::new(),
    };
    let state_target = match &spec.state_target_key {
        Some(key) => {
            let v = state_at(ds, name, episode, t, key, spec.norm)?;
            match &spec.state_target_dims {
                None => v,
                Some(dims) => dims
                    .iter()
                    .map(|&i| {
                        v.get(i).copied().ok_or_else(|| {
                            input_err(format!(
                                "{name}: state_target_dims names dim {i} of '{key}', which has {}",
                                v.len()
                            ))
                        })
                    })
                    .collect::<Result<_>>()?,
            }
        }
        None => Vec::new(),
    };
    Ok(Sample {
        state,
        state_target,
        dataset: name.to_string(),
        episode,
        t,
        image,
        extra_images,
        instruction,
        actions,
        action_dim,
        action_mask,
        has_actions,
        future,
        future_clamped,
        future_frame_idx,
    })
}

/// The raw `key` feature of frame t of an episode, [dim].
pub fn feature_row(ds: &LeRobotDataset, name: &str, episode: usize, t: usize, key: &str) -> Result<Vec<f32>> {
    let dim = ds.column(key).ok_or_else(|| input_err(format!("{name}: no state feature '{key}'")))?.dim;
    Ok(ds.episode_values(episode, key)?[t * dim..(t + 1) * dim].to_vec())
}

/// The `key` feature of frame t, normalised with the dataset's own statistics of it (`mode`).
fn state_at(ds: &LeRobotDataset, name: &str, episode: usize, t: usize, key: &str, mode: NormMode) -> Result<Vec<f32>> {
    let mut v = feature_row(ds, name, episode, t, key)?;
    let stats = ds
        .stats()
        .and_then(|s| s.get(key))
        .ok_or_else(|| input_err(format!("{name}: meta/stats.json has no statistics for state feature '{key}'")))?;
    normalise(stats, mode, None, &mut v)?;
    Ok(v)
}
