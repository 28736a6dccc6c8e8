//! LeRobot datasets and mixtures as a training source, through `wog-data`'s prefetching loader.

use crate::data::{BatchSource, HostBatch, HostFeatures, HostFrames};
use crate::{Result, TrainError};
use serde::{Deserialize, Serialize};
use std::path::PathBuf;
use std::sync::Arc;
use wog_data::{Loader, LoaderConfig, Mixture, MixtureConfig, SampleSpec};
use wog_policy::{ActionNorm, StateNorm};

/// `[data] kind = "lerobot"`: one dataset (`dataset`) or a mixture file (`mixture`).
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LerobotConfig {
    /// A single LeRobot dataset root.
    #[serde(default)]
    pub dataset: Option<PathBuf>,
    /// A mixture TOML (`configs/mixtures/*.toml`); relative dataset paths resolve against `data_root`.
    #[serde(default)]
    pub mixture: Option<PathBuf>,
    #[serde(default)]
    pub data_root: Option<PathBuf>,
    #[serde(default)]
    pub sample: SampleSpec,
    #[serde(default)]
    pub loader: LoaderConfig,
    /// Read the future frames' frozen features from the cache `wog cache build` wrote (keyed by the
    /// model's frozen-encoder fingerprint); a missing or stale cache stops the run before the first step.
    #[serde(default)]
    pub feature_cache: bool,
    /// With `feature_cache`: also read the current frame's features from the cache instead of decoding
    /// it, for a VLM whose single vision tower is the cached encoder, frozen (checked before the first
    /// step). Inference still encodes the live frame with the tower. Image augmentation then needs
    /// `cache_views`, except for a model with a keypoint tower (`vlm.keypoints`): `loader.augment` then
    /// augments the pixels that tower reads, and the cached features are of the frame as recorded.
    #[serde(default)]
    pub cache_current_frame: bool,
    /// With `cache_current_frame` and `loader.augment` on: the cache holds this many views of every frame (the
    /// frame and `cache_views − 1` crops / colour jitters drawn from `loader.augment`; `wog cache build --views N`),
    /// and each training sample reads one of them at random; the held-out split reads the frames as recorded.
    /// 0 or 1: one view, no augmentation.
    #[serde(default)]
    pub cache_views: usize,
    /// Hold out every N-th episode of each dataset (N ≥ 2) for evaluation (held-out flow loss and the
    /// per-query condition cosine every `run.eval_every` steps); 0 trains on every episode.
    #[serde(default)]
    pub held_out_every: usize,
    /// With `dataset`: each task's sampling weight within it, keyed by its task string (tasks not named
    /// weigh 1). A mixture gives them per entry (`[[datasets]] task_weights`).
    #[serde(default)]
    pub task_weights: std::collections::BTreeMap<String, f64>,
    /// Set by the trainer, not in TOML: the model has a keypoint tower (`vlm.keypoints`), so the current
    /// frame is decoded beside its cached features.
    #[serde(skip)]
    pub current_pixels: bool,
}

pub struct LerobotSource {
    loader: Loader,
    batches: u64,
    batch_size: usize,
    /// The held-out episodes' sources (and their probabilities), when `held_out_every` splits the data.
    held: Option<(Vec<wog_data::Source>, Vec<f64>, LoaderConfig)>,
}

impl LerobotSource {
    /// `cache_key`: (encoder name, weights fingerprint) of the model's single frozen encoder.
    pub fn open(cfg: &LerobotConfig, seed: u64, batch_size: usize, cache_key: Option<(&str, &str)>) -> Result<Self> {
        let mix = match (&cfg.dataset, &cfg.mixture) {
            (Some(d), None) => {
                let mut entry: wog_data::DatasetEntry =
                    toml::from_str(&format!("name = {:?}\npath = {:?}", dataset_name(d), d.display().to_string()))
                        .map_err(|e| TrainError::Config(e.to_string()))?;
                entry.task_weights = cfg.task_weights.clone();
                Mixture::new(
                    MixtureConfig {
                        name: d.display().to_string(),
                        description: String::new(),
                        mode: Default::default(),
                        sample: None,
                        datasets: vec![entry],
                    },
                    None,
                )?
            }
            (None, Some(_)) if !cfg.task_weights.is_empty() => {
                return Err(TrainError::Config(
                    "data.task_weights is for data.dataset; a mixture gives them per [[datasets]] entry".into(),
                ))
            }
            (None, Some(m)) => Mixture::load(m)?,
            _ => return Err(TrainError::Config("data: give exactly one of data.dataset or data.mixture".into())),
        };
        let root = cfg.data_root.clone().unwrap_or_else(|| PathBuf::from("."));
        let mut lc = cfg.loader.clone();
        lc.batch_size = batch_size;
        lc.seed = seed;
        let views = cache_views(cfg)?;
        if views.is_some() {
            // The augmentation is in the cache's views; the loader has no pixels to augment.
            lc.augment.enabled = false;
        }
        let mut loader = Loader::from_mixture(&mix, &root, &cfg.sample, lc.clone())?;
        if cfg.cache_current_frame && !cfg.feature_cache {
            return Err(TrainError::Config("data.cache_current_frame needs data.feature_cache = true".into()));
        }
        if cfg.feature_cache {
            let (enc, hash) = cache_key.ok_or_else(|| {
                TrainError::Config(
                    "data.feature_cache needs a model whose future branch has exactly one per-frame frozen encoder"
                        .into(),
                )
            })?;
            loader = attach_cache(
                loader,
                enc,
                hash,
                cfg.cache_current_frame,
                cfg.current_pixels,
                views.as_ref(),
                lc.clone(),
            )?;
        }
        let mut held = None;
        if cfg.held_out_every > 0 {
            if cfg.held_out_every < 2 {
                return Err(TrainError::Config("data.held_out_every: give 0 (no split) or N ≥ 2".into()));
            }
            let split = |held_out: bool| -> Result<Vec<wog_data::Source>> {
                loader
                    .sources()
                    .iter()
                    .map(|s| {
                        let f = wog_data::episode_split(&s.dataset, cfg.held_out_every, held_out);
                        if f.is_empty() {
                            return Err(TrainError::Config(format!(
                                "data.held_out_every = {}: dataset {} has only {} episodes",
                                cfg.held_out_every,
                                s.name,
                                s.dataset.num_episodes()
                            )));
                        }
                        // The held-out side is evaluated on the frames as recorded, never an augmented view.
                        let draw_views = s.draw_views && !held_out;
                        Ok(wog_data::Source { frames: Some(Arc::new(f)), draw_views, ..s.clone() })
                    })
                    .collect()
            };
            let (train, held_out) = (split(false)?, split(true)?);
            let probs = loader.probs().to_vec();
            held = Some((held_out, probs.clone(), lc.clone()));
            drop(loader);
            loader = Loader::new(train, probs, lc)?;
        }
        Ok(Self { loader, batches: 0, batch_size, held })
    }
}

fn dataset_name(p: &std::path::Path) -> String {
    p.file_name().map(|s| s.to_string_lossy().into_owned()).unwrap_or_else(|| "dataset".into())
}

/// The augmented views the config asks the cache for (None: one view, the frame as recorded).
fn cache_views(cfg: &LerobotConfig) -> Result<Option<wog_data::CacheViews>> {
    let aug = &cfg.loader.augment;
    match (cfg.cache_current_frame, aug.enabled, cfg.cache_views > 1) {
        // A keypoint tower reads the decoded pixels, which the loader augments; the cached features stay as recorded.
        (_, _, false) if cfg.cache_current_frame && aug.enabled && !cfg.current_pixels => Err(TrainError::Config(
            "data.cache_current_frame reads precomputed features: turn off data.loader.augment, or cache augmented \
             views of every frame (data.cache_views = N, built by `wog cache build --views N`)"
                .into(),
        )),
        (_, _, false) => Ok(None),
        (false, _, true) | (_, false, true) => Err(TrainError::Config(
            "data.cache_views needs data.cache_current_frame = true and data.loader.augment.enabled = true (the views \
             are drawn from it)"
                .into(),
        )),
        (true, true, true) if aug.apply_to_future => Err(TrainError::Config(
            "data.cache_views: cached future frames are the frames as recorded; set data.loader.augment.apply_to_future = false"
                .into(),
        )),
        (true, true, true) => Ok(Some(wog_data::CacheViews::new(cfg.cache_views, aug, 0)?)),
    }
}

/// Re-creates the loader with every source reading its future frames from its feature cache (with `views`, the
/// cache of that many views per frame, from which training samples draw their current frame).
fn attach_cache(
    loader: Loader,
    encoder: &str,
    hash: &str,
    current: bool,
    current_pixels: bool,
    views: Option<&wog_data::CacheViews>,
    lc: LoaderConfig,
) -> Result<Loader> {
    let probs = loader.probs().to_vec();
    let mut sources = Vec::new();
    for s in loader.sources() {
        let dir = wog_data::FeatureCache::views_dir(&s.dataset, encoder, hash, views);
        let build = match views {
            Some(v) => {
                format!(" --views {} (the augmentation of this run's data.loader.augment: --train-config)", v.count)
            }
            None => String::new(),
        };
        let cache = wog_data::FeatureCache::open(&dir, &s.dataset, encoder, hash, views).map_err(|e| {
            TrainError::Config(format!(
                "{e} — build it first: wog cache build --dataset {} --model <this run's model preset>{build}",
                s.dataset.root().display()
            ))
        })?;
        let draw_views = views.is_some();
        let mut extra_caches = Vec::new();
        if current {
            for key in &s.spec.extra_image_keys {
                if views.is_some() {
                    return Err(TrainError::Config(format!(
                        "data.cache_views: the cache of camera {key} holds the frames as recorded; augmented views are \
                         for a single camera"
                    )));
                }
                let cdir = wog_data::FeatureCache::camera_dir(&dir, key);
                let c = wog_data::FeatureCache::open(&cdir, &s.dataset, encoder, hash, None)
                    .and_then(|c| {
                        if c.meta.image_key == *key {
                            Ok(c)
                        } else {
                            Err(wog_data::DataError::StaleCache {
                                path: cdir.clone(),
                                reason: format!("holds camera {}, wanted {key}", c.meta.image_key),
                            })
                        }
                    })
                    .map_err(|e| {
                        TrainError::Config(format!(
                            "{e} — build it first: wog cache build --dataset {} --model <this run's model preset> \
                             --extra-image-key {key}",
                            s.dataset.root().display()
                        ))
                    })?;
                extra_caches.push(Arc::new(c));
            }
        }
        sources.push(wog_data::Source {
            cache: Some(Arc::new(cache)),
            extra_caches,
            cache_current: current,
            current_pixels,
            draw_views,
            ..s.clone()
        });
    }
    drop(loader);
    Ok(Loader::new(sources, probs, lc)?)
}

impl BatchSource for LerobotSource {
    fn next_batch(&mut self, size: usize) -> Result<HostBatch> {
        if size != self.batch_size {
            return Err(TrainError::Config(format!(
                "lerobot source: batch size {size} != the loader's {}",
                self.batch_size
            )));
        }
        let b = self.loader.next_batch()?;
        self.batches += 1;
        let n = b.batch_size;
        let (tokens, dim) = b.feature_shape;
        let future_frames = (!b.future.is_empty()).then(|| HostFrames { frames: b.num_future, data: b.future });
        let future_features = (!b.future_features.is_empty()).then(|| HostFeatures {
            frames: b.num_future,
            tokens,
            dim,
            data: b.future_features,
        });
        let image_features = (!b.image_features.is_empty()).then(|| HostFeatures {
            frames: 1,
            tokens: b.cameras * tokens,
            dim,
            data: b.image_features,
        });
        Ok(HostBatch {
            batch: n,
            height: b.height,
            width: b.width,
            cameras: b.cameras,
            horizon: b.horizon,
            action_dim: b.action_dim,
            images: b.images,
            instructions: b.instructions,
            actions: b.actions,
            action_mask: b.action_mask.iter().map(|&m| m as u8 as f32).collect(),
            has_actions: b.has_actions.iter().map(|&m| m as u8 as f32).collect(),
            future_frames,
            future_features,
            image_features,
            state: b.state,
            state_dim: b.state_dim,
            state_target: b.state_target,
            state_target_dim: b.state_target_dim,
            dataset: b.dataset_ids,
        })
    }

    fn position(&self) -> u64 {
        self.batches * self.batch_size as u64
    }

    fn seek(&mut self, position: u64) -> Result<()> {
        self.batches = position / self.batch_size.max(1) as u64;
        let seed = self.loader.state().seed;
        Ok(self.loader.restore(wog_data::LoaderState { seed, position: self.batches })?)
    }

    fn dataset_names(&self) -> Vec<String> {
        self.loader.sources().iter().map(|s| s.name.clone()).collect()
    }

    fn held_out(&self) -> Option<Box<dyn BatchSource>> {
        let (sources, probs, lc) = self.held.as_ref()?;
        let loader = Loader::new(sources.clone(), probs.clone(), lc.clone()).ok()?;
        Some(Box::new(Self { loader, batches: 0, batch_size: self.batch_size, held: None }))
    }

    fn norm_stats_json(&self) -> Option<String> {
        let s = self.loader.sources().iter().find(|s| s.stats.is_some())?;
        let state = s
            .spec
            .state_key
            .as_ref()
            .and_then(|k| Some(StateNorm { key: k.clone(), stats: s.dataset.stats()?.get(k)?.clone() }));
        let n = ActionNorm {
            dataset: s.name.clone(),
            action_key: s.spec.action_key.clone(),
            mode: s.spec.norm,
            stats: s.stats.clone()?,
            state,
        };
        serde_json::to_string_pretty(&n).ok()
    }
}
