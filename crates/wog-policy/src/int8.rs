//! Int8 inference for a trained policy (`--dtype int8`, CPU): the VLM's vision tower — 97 % of a Meta-World
//! chunk's FLOPs — runs its linear layers through fbgemm's int8 GEMM ([`wog_nn::int8`]); the projector, the LM,
//! the DiT and everything else stay f32.
//!
//! The activation ranges are calibrated once per checkpoint on frames of the policy's own data
//! (`wog quantize --checkpoint RUN --dataset DATA`), written as [`CALIBRATION_FILE`] into the checkpoint folder,
//! and read back whenever the checkpoint acts in int8.

use crate::{Checkpoint, PolicyError, Result};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::Path;
use wog_model::Policy;
use wog_nn::int8::Int8Ranges;
use wog_nn::layers::Linear;
use wog_nn::{Kind, Tensor};

/// Where a checkpoint keeps its int8 calibration.
pub const CALIBRATION_FILE: &str = "int8_calibration.json";

/// The calibrated activation ranges of every quantised layer, and what they were measured on.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Int8Calibration {
    /// Where the frames came from (a dataset path, or what a caller names).
    pub source: String,
    pub frames: usize,
    /// Layer name (`vlm.vision.<tower>.<layer>`) -> ranges.
    pub layers: BTreeMap<String, Int8Ranges>,
}

/// The linear layers int8 inference quantises: every VLM vision tower's, by name.
pub fn quantisable_linears(policy: &Policy) -> Vec<(String, &Linear)> {
    let mut out = Vec::new();
    for (t, tower) in policy.vlm.vision.iter().enumerate() {
        for (name, lin) in tower.linears() {
            out.push((format!("vlm.vision.{t}.{name}"), lin));
        }
    }
    out
}

/// Runs the policy's vision towers in f32 over `images` (uint8 [n, H, W, 3] at the model's size, `batch` at a
/// time) and records the ranges of every quantisable layer; the policy is left in f32.
pub fn calibrate(policy: &Policy, images: &Tensor, batch: i64, source: &str) -> Result<Int8Calibration> {
    let layers = quantisable_linears(policy);
    if layers.is_empty() {
        return Err(PolicyError::Checkpoint(
            "int8: this policy's vision towers have no quantisable layers (int8 covers DINOv2 towers)".into(),
        ));
    }
    let n = images.size().first().copied().unwrap_or(0);
    if n == 0 {
        return Err(PolicyError::Checkpoint("int8: calibration needs at least one frame".into()));
    }
    layers.iter().for_each(|(_, l)| l.observe_int8());
    let _g = wog_nn::no_grad_guard();
    let run = || -> Result<()> {
        let mut i = 0;
        while i < n {
            let m = batch.max(1).min(n - i);
            let px = policy.prepare_frames(&images.narrow(0, i, m))?;
            let _ = policy.vlm.tower_features(&px)?;
            i += m;
        }
        Ok(())
    };
    let ran = run();
    let seen: BTreeMap<String, Int8Ranges> =
        layers.iter().filter_map(|(name, l)| l.observed_int8().map(|r| (name.clone(), r))).collect();
    layers.iter().for_each(|(_, l)| l.clear_int8());
    ran?;
    if seen.len() != layers.len() {
        return Err(PolicyError::Checkpoint(format!(
            "int8: calibration saw {} of {} layers run",
            seen.len(),
            layers.len()
        )));
    }
    Ok(Int8Calibration { source: source.into(), frames: n as usize, layers: seen })
}

/// Switches every quantisable layer to int8 at its calibrated ranges; returns how many. Every layer must have
/// ranges (a calibration of another model is refused, not half applied).
pub fn apply(policy: &Policy, cal: &Int8Calibration) -> Result<usize> {
    let layers = quantisable_linears(policy);
    if let Some((name, _)) = layers.iter().find(|(name, _)| !cal.layers.contains_key(name)) {
        return Err(PolicyError::Checkpoint(format!("int8 calibration has no ranges for layer `{name}`")));
    }
    if cal.layers.len() != layers.len() {
        return Err(PolicyError::Checkpoint(format!(
            "int8 calibration names {} layers, this policy has {}",
            cal.layers.len(),
            layers.len()
        )));
    }
    for (name, l) in &layers {
        l.quantize_int8(&cal.layers[name])?;
    }
    for tower in &policy.vlm.vision {
        tower.fuse_qkv()?;
    }
    Ok(layers.len())
}

/// The calibration stored in a checkpoint folder, or an error that says how to make one.
pub fn read(ck: &Checkpoint) -> Result<Int8Calibration> {
    let text = ck.read_text(CALIBRATION_FILE)?.ok_or_else(|| {
        PolicyError::Checkpoint(format!(
            "{}: no {CALIBRATION_FILE}; calibrate it first: wog quantize --checkpoint {} --dataset <its training data>",
            ck.dir.display(),
            ck.dir.display()
        ))
    })?;
    serde_json::from_str(&text).map_err(|e| PolicyError::Checkpoint(format!("{CALIBRATION_FILE}: {e}")))
}

/// Writes `cal` into the checkpoint folder `dir`.
pub fn write(dir: &Path, cal: &Int8Calibration) -> Result<()> {
    let path = dir.join(CALIBRATION_FILE);
    let text = serde_json::to_string_pretty(cal).map_err(|e| PolicyError::Checkpoint(e.to_string()))?;
    std::fs::write(&path, text).map_err(|e| PolicyError::Checkpoint(format!("{}: {e}", path.display())))
}

/// `frames` frames spread evenly over a LeRobot dataset's episodes (camera `image_key`, or its first camera),
/// resized to `size`: uint8 [n, size, size, 3]. `phase` in [0, 1) places each pick inside its stretch of an
/// episode (another phase gives other frames of the same episodes: a check set beside the calibration set).
pub fn dataset_frames(root: &Path, image_key: Option<&str>, frames: usize, size: usize, phase: f64) -> Result<Tensor> {
    let bad = |e: wog_data::DataError| PolicyError::Checkpoint(format!("{}: {e}", root.display()));
    let ds = wog_data::lerobot::LeRobotDataset::open(root).map_err(bad)?;
    let key = match image_key {
        Some(k) => k.to_string(),
        None => ds
            .camera_keys()
            .into_iter()
            .next()
            .ok_or_else(|| PolicyError::Checkpoint(format!("{}: the dataset has no camera", root.display())))?,
    };
    let eps = ds.num_episodes();
    if eps == 0 || frames == 0 {
        return Err(PolicyError::Checkpoint(format!("{}: no frames to calibrate on", root.display())));
    }
    let rounds = frames.div_ceil(eps);
    let mut px = Vec::with_capacity(frames * size * size * 3);
    let mut n = 0;
    for k in 0..frames {
        // Frame k of the calibration set: episode k mod E, at a position that walks through each episode.
        let episode = ds.episode_frames(k % eps, &key).map_err(bad)?;
        if episode.is_empty() {
            continue;
        }
        let idx = (((k / eps) as f64 + phase) / rounds as f64 * episode.len() as f64) as usize;
        let img = &episode[idx.min(episode.len() - 1)];
        if (img.height, img.width) == (size, size) {
            px.extend_from_slice(&img.data);
        } else {
            px.extend_from_slice(&img.resize(size, size).data);
        }
        n += 1;
    }
    Ok(Tensor::from_slice(&px).view([n as i64, size as i64, size as i64, 3]))
}

/// How far the int8 towers' features are from f32's on `images` (uint8 [n, H, W, 3]): (relative L2 error,
/// mean cosine per token). Switches the layers to int8 at `cal` for the comparison and leaves them so.
pub fn feature_error(policy: &Policy, cal: &Int8Calibration, images: &Tensor) -> Result<(f64, f64)> {
    let _g = wog_nn::no_grad_guard();
    let px = policy.prepare_frames(images)?;
    quantisable_linears(policy).iter().for_each(|(_, l)| l.clear_int8());
    let want = policy.vlm.tower_features(&px)?;
    apply(policy, cal)?;
    let got = policy.vlm.tower_features(&px)?;
    let rel = (&got - &want).norm().double_value(&[]) / want.norm().double_value(&[]).max(1e-12);
    let cos = Tensor::cosine_similarity(&got, &want, -1, 1e-8).mean(Kind::Float).double_value(&[]);
    Ok((rel, cos))
}
