//! The frozen-feature cache of a dataset (`wog cache build`): the model's frozen encoder over every frame, written
//! by `wog_data::cli::cache_build` where the loader finds it.

use crate::{Result, TrainError};
use std::path::{Path, PathBuf};
use wog_data::{DataError, Image};
use wog_model::encoders::FrozenEncoders;
use wog_model::PolicyConfig;
use wog_nn::{Kind, Tensor};

/// Options of `wog cache build`.
pub struct CacheArgs<'a> {
    pub dataset: &'a Path,
    pub model: &'a Path,
    pub seed: u64,
    pub image_key: &'a str,
    /// Further cameras to cache beside `image_key` (a model with `vlm.cameras` > 1).
    pub extra_image_keys: &'a [String],
    pub batch: usize,
    pub device: &'a str,
    /// Views of every frame (≥ 2: the frame and `views − 1` augmented copies, `wog_data::CacheViews`; 0 or 1: the
    /// frame alone).
    pub views: usize,
    /// With `views`: the training preset whose `data.loader.augment` draws the views (default: the loader's
    /// default augmentation, OpenVLA's crop and colour jitter).
    pub train_config: Option<&'a Path>,
}

/// The views `a` asks for, drawn as the training run that reads them will expect (`data.cache_views`).
fn views(a: &CacheArgs<'_>) -> Result<Option<wog_data::CacheViews>> {
    if a.views <= 1 {
        return Ok(None);
    }
    let augment = match a.train_config {
        None => wog_data::Augment::default(),
        Some(p) => match crate::config::TrainConfig::load(p, &[])?.data {
            crate::data::DataConfig::Lerobot(l) => l.loader.augment,
            _ => return Err(TrainError::Config(format!("{}: not a LeRobot training preset", p.display()))),
        },
    };
    Ok(Some(wog_data::CacheViews::new(a.views, &augment, 0)?))
}

/// The model's single per-frame frozen encoder, built exactly as `Policy::new` builds it for `seed`, run once
/// over every frame of the dataset (`wog cache build`); returns the cache folder.
pub fn build(a: CacheArgs<'_>) -> Result<PathBuf> {
    let views = views(&a)?;
    let device = wog_nn::parse_device(a.device)?;
    let cfg = PolicyConfig::from_file(a.model)?;
    let frozen = FrozenEncoders::for_policy(&cfg, device, a.seed)?;
    let Some((name, hash)) = frozen.cache_key() else {
        return Err(TrainError::Config(format!(
            "{}: the feature cache needs exactly one per-frame frozen encoder in [future.encoders], found {:?}",
            a.model.display(),
            frozen.names()
        )));
    };
    let (_, _, tokens, dim) = frozen.shapes(1).remove(0);
    let mut encode = |frames: &[Image]| -> wog_data::Result<Vec<f32>> {
        let err = |msg: String| DataError::Encoder { name: name.clone(), msg };
        let Some(first) = frames.first() else { return Ok(Vec::new()) };
        let (h, w) = (first.height, first.width);
        let mut px = Vec::with_capacity(frames.len() * h * w * 3);
        for f in frames {
            if (f.height, f.width) != (h, w) {
                // One batch must stack; bring odd frames to the batch's size first.
                px.extend_from_slice(&f.resize(h, w).data);
            } else {
                px.extend_from_slice(&f.data);
            }
        }
        let x = Tensor::from_slice(&px)
            .view([frames.len() as i64, h as i64, w as i64, 3])
            .to_device(device)
            .permute([0, 3, 1, 2])
            .to_kind(Kind::Float)
            / 255.0;
        let feats = frozen.encode_frames(&x).map_err(|e| err(e.to_string()))?;
        wog_nn::cpu::to_vec(&feats).map_err(|e| err(e.to_string()))
    };
    let dir = wog_data::cli::cache_build(
        a.dataset,
        a.image_key,
        a.extra_image_keys,
        &name,
        &hash,
        (tokens as usize, dim as usize),
        a.batch.max(1),
        views.as_ref(),
        &mut encode,
    )?;
    Ok(dir)
}
