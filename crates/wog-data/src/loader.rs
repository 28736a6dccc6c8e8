//! The prefetching loader: worker threads build batches off the training thread. Batch b is a pure function of
//! (seed, b): its RNG is ChaCha8 seeded with `seed` on stream `b`, so the batch sequence does not depend on the
//! number of workers or their timing, and resuming at a position reproduces the uninterrupted run exactly.

use std::collections::BTreeMap;
use std::path::Path;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc::{sync_channel, Receiver};
use std::sync::Arc;
use std::thread::JoinHandle;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::augment::Augment;
use crate::cache::FeatureCache;
use crate::error::{file_err, input_err, Result};
use crate::lerobot::LeRobotDataset;
use crate::mixture::{ActionTransform, MixMode, Mixture};
use crate::norm::{FeatureStats, NormStats};
use crate::sample::{build_sample, SampleSpec};

/// One dataset of the mix, opened.
#[derive(Clone)]
pub struct Source {
    pub name: String,
    pub dataset: Arc<LeRobotDataset>,
    pub spec: SampleSpec,
    pub has_actions: bool,
    pub transform: ActionTransform,
    /// The dataset's own action statistics (None: actions are not normalised).
    pub stats: Option<FeatureStats>,
    /// Future-frame features from a frozen encoder (then future frames are not decoded).
    pub cache: Option<Arc<FeatureCache>>,
    /// With `cache_current`: one cache per camera of `spec.extra_image_keys`, in that order, whose current-frame
    /// features follow the main camera's in `Batch::image_features` (`FeatureCache::camera_dir`).
    pub extra_caches: Vec<Arc<FeatureCache>>,
    /// Global frame indices this source draws from (None: every frame): a train / held-out episode split.
    pub frames: Option<Arc<Vec<usize>>>,
    /// Also serve the current frame's cached features (`Batch::image_features`) instead of decoding it:
    /// for a VLM whose frozen vision tower is the cached encoder. Needs `cache`.
    pub cache_current: bool,
    /// With `cache_current` and a cache of several views (`CacheViews`): each sample's current frame is one of
    /// them drawn at random (training on augmented views); false: view 0, the frame as recorded (held-out
    /// evaluation). Future frames are always view 0.
    pub draw_views: bool,
    /// With `cache_current`: decode the current frame as well (`Batch::images` beside `image_features`), for
    /// a VLM with a keypoint tower (`vlm.keypoints`), which is trained on the pixels.
    pub current_pixels: bool,
    /// [episodes] sampling weight of each episode's frames relative to the others' (None: every frame alike).
    pub episode_weights: Option<Arc<Vec<f64>>>,
}

impl Source {
    /// The frames this source draws from, with the running sum of their weights when episodes are weighted:
    /// what `Shared::batch` searches.
    fn draw_table(&self) -> Result<Option<Vec<f64>>> {
        let Some(w) = &self.episode_weights else { return Ok(None) };
        let ds = &self.dataset;
        if w.len() != ds.num_episodes() {
            return Err(input_err(format!(
                "{}: {} episode weights for {} episodes",
                self.name,
                w.len(),
                ds.num_episodes()
            )));
        }
        let weight = |g: usize| w[ds.episodes().partition_point(|e| e.to <= g)];
        let weights: Vec<f64> = match &self.frames {
            Some(f) => f.iter().map(|&g| weight(g)).collect(),
            None => (0..ds.num_frames()).map(weight).collect(),
        };
        let cum = crate::mixture::cumulative(&weights);
        if !(cum.last().copied().unwrap_or(0.0) > 0.0) {
            return Err(input_err(format!("{}: the task weights give every frame weight 0", self.name)));
        }
        Ok(Some(cum))
    }
}

/// [episodes] each episode's weight: its first task's entry in `task_weights`, 1 for tasks not named. A name
/// that is no task of the dataset, or a weight that is negative or not finite, is an error.
fn episode_weights(ds: &LeRobotDataset, name: &str, task_weights: &BTreeMap<String, f64>) -> Result<Vec<f64>> {
    for (task, w) in task_weights {
        if !(*w >= 0.0) || !w.is_finite() {
            return Err(input_err(format!("{name}: task weight {w} of '{task}' must be >= 0")));
        }
        if !ds.episodes().iter().any(|e| e.tasks.first() == Some(task)) {
            let known: std::collections::BTreeSet<&str> =
                ds.episodes().iter().filter_map(|e| e.tasks.first().map(String::as_str)).collect();
            return Err(input_err(format!(
                "{name}: task_weights names '{task}', which no episode has; its tasks: {known:?}"
            )));
        }
    }
    Ok(ds
        .episodes()
        .iter()
        .map(|e| e.tasks.first().and_then(|t| task_weights.get(t)).copied().unwrap_or(1.0))
        .collect())
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LoaderConfig {
    pub batch_size: usize,
    pub workers: usize,
    /// Batches buffered ahead of the consumer.
    pub prefetch: usize,
    pub seed: u64,
    pub augment: Augment,
}

impl Default for LoaderConfig {
    fn default() -> Self {
        Self { batch_size: 8, workers: 2, prefetch: 4, seed: 0, augment: Augment::default() }
    }
}

/// Where the loader is: enough to resume exactly.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct LoaderState {
    pub seed: u64,
    /// Index of the next batch `next_batch` returns.
    pub position: u64,
}

/// Stacked samples, plain CPU buffers.
#[derive(Clone, Debug, PartialEq)]
pub struct Batch {
    pub index: u64,
    pub batch_size: usize,
    pub height: usize,
    pub width: usize,
    pub horizon: usize,
    pub action_dim: usize,
    pub num_future: usize,
    /// Cameras of the current frame: 1 + `SampleSpec::extra_image_keys`.
    pub cameras: usize,
    /// [B, cameras, H, W, 3] u8
    pub images: Vec<u8>,
    pub instructions: Vec<String>,
    /// [B, horizon, action_dim] f32, normalised
    pub actions: Vec<f32>,
    /// [B, horizon]
    pub action_mask: Vec<bool>,
    /// [B]
    pub has_actions: Vec<bool>,
    /// [B, F, H, W, 3] u8 (empty when every source has a feature cache)
    pub future: Vec<u8>,
    /// [B, F, tokens, feat_dim] f32 from the feature cache (empty without one)
    pub future_features: Vec<f32>,
    /// (tokens, feat_dim) of `future_features`
    pub feature_shape: (usize, usize),
    /// [B, cameras · tokens, feat_dim] f32: cached features of the current frame, camera after camera (empty
    /// unless every source has `cache_current`; `images` is then empty and height/width are 0, unless
    /// `current_pixels`)
    pub image_features: Vec<f32>,
    /// [B, F]
    pub future_clamped: Vec<bool>,
    /// [B, state_dim] normalised state inputs (empty unless the sample spec names a `state_key`)
    pub state: Vec<f32>,
    pub state_dim: usize,
    /// [B, state_target_dim] normalised state targets (empty unless the spec names a `state_target_key`)
    pub state_target: Vec<f32>,
    pub state_target_dim: usize,
    /// [B] index of the source dataset
    pub dataset_ids: Vec<usize>,
    /// [B] (episode, t)
    pub positions: Vec<(usize, usize)>,
}

struct Shared {
    sources: Vec<Source>,
    /// [sources] running weight sums over each weighted source's frames (`Source::draw_table`).
    draw_tables: Vec<Option<Vec<f64>>>,
    probs: Vec<f64>,
    cumulative: Vec<f64>,
    cfg: LoaderConfig,
    /// The training action width of the sources with actions (None: no source has any); samples of
    /// action-free sources, which may have no action column at all, get masked zero actions of this width.
    action_dim: Option<usize>,
}

impl Shared {
    fn pick<R: Rng>(&self, rng: &mut R) -> usize {
        let u: f64 = rng.gen();
        self.cumulative.partition_point(|c| *c <= u).min(self.probs.len() - 1)
    }

    fn batch(&self, b: u64) -> Result<Batch> {
        let mut rng = ChaCha8Rng::seed_from_u64(self.cfg.seed);
        rng.set_stream(b);
        let bs = self.cfg.batch_size;
        let mut out: Option<Batch> = None;
        for _ in 0..bs {
            let si = self.pick(&mut rng);
            let src = &self.sources[si];
            let ds = &src.dataset;
            let i = match &self.draw_tables[si] {
                Some(cum) => {
                    let u = rng.gen::<f64>() * cum[cum.len() - 1];
                    cum.partition_point(|c| *c <= u).min(cum.len() - 1)
                }
                None => rng.gen_range(0..src.frames.as_ref().map_or(ds.num_frames(), |f| f.len())),
            };
            let g = src.frames.as_ref().map_or(i, |f| f[i]);
            let ep = ds.episodes().partition_point(|e| e.to <= g);
            let t = g - ds.episode(ep).from;
            let mut spec = src.spec.clone();
            spec.decode_future = src.cache.is_none();
            spec.decode_current = !(src.cache_current && src.cache.is_some()) || src.current_pixels;
            let mut s = build_sample(ds, &src.name, ep, t, &spec, src.stats.as_ref(), &src.transform, src.has_actions)?;
            if let (false, Some(dim)) = (s.has_actions, self.action_dim) {
                s.actions = vec![0.0; spec.horizon * dim];
                s.action_dim = dim;
            }
            if self.cfg.augment.enabled {
                let d = self.cfg.augment.draw(&mut rng);
                s.image = d.apply(&s.image);
                s.extra_images = s.extra_images.iter().map(|f| d.apply(f)).collect();
                if self.cfg.augment.apply_to_future {
                    s.future = s.future.iter().map(|f| d.apply(f)).collect();
                }
            }
            let o = out.get_or_insert_with(|| Batch {
                index: b,
                batch_size: bs,
                height: s.image.height,
                width: s.image.width,
                horizon: spec.horizon,
                action_dim: s.action_dim,
                num_future: spec.num_future,
                cameras: 1 + spec.extra_image_keys.len(),
                images: Vec::new(),
                instructions: Vec::new(),
                actions: Vec::new(),
                action_mask: Vec::new(),
                has_actions: Vec::new(),
                future: Vec::new(),
                future_features: Vec::new(),
                image_features: Vec::new(),
                feature_shape: src.cache.as_ref().map_or((0, 0), |c| (c.meta.tokens, c.meta.dim)),
                future_clamped: Vec::new(),
                state: Vec::new(),
                state_dim: s.state.len(),
                state_target: Vec::new(),
                state_target_dim: s.state_target.len(),
                dataset_ids: Vec::new(),
                positions: Vec::new(),
            });
            if (s.image.height, s.image.width) != (o.height, o.width) {
                return Err(input_err(format!(
                    "{}: images are {}x{}, the batch's are {}x{}: set sample.image_size",
                    src.name, s.image.height, s.image.width, o.height, o.width
                )));
            }
            if s.action_dim != o.action_dim || spec.horizon != o.horizon || spec.num_future != o.num_future {
                return Err(input_err(format!(
                    "{}: action dim {} / horizon {} / future {} differ from the batch's {} / {} / {}: declare an action_transform",
                    src.name, s.action_dim, spec.horizon, spec.num_future, o.action_dim, o.horizon, o.num_future
                )));
            }
            for (what, got, want) in
                [("state", s.state.len(), o.state_dim), ("state target", s.state_target.len(), o.state_target_dim)]
            {
                if got != want {
                    return Err(input_err(format!("{}: {what} has {got} dims, the batch's {want}", src.name)));
                }
            }
            o.state.extend_from_slice(&s.state);
            o.state_target.extend_from_slice(&s.state_target);
            o.images.extend_from_slice(&s.image.data);
            for f in &s.extra_images {
                if (f.height, f.width) != (o.height, o.width) {
                    return Err(input_err(format!(
                        "{}: cameras differ in image size: set sample.image_size",
                        src.name
                    )));
                }
                o.images.extend_from_slice(&f.data);
            }
            o.instructions.push(s.instruction);
            o.actions.extend_from_slice(&s.actions);
            o.action_mask.extend_from_slice(&s.action_mask);
            o.has_actions.push(s.has_actions);
            match &src.cache {
                Some(c) => {
                    if (c.meta.tokens, c.meta.dim) != o.feature_shape {
                        return Err(input_err(format!("{}: cached features differ in shape across sources", src.name)));
                    }
                    let from = ds.episode(ep).from;
                    if src.cache_current {
                        let v = if src.draw_views && c.meta.views() > 1 { rng.gen_range(0..c.meta.views()) } else { 0 };
                        c.extend_view(from + t, v, &mut o.image_features);
                        for e in &src.extra_caches {
                            e.extend_frame(from + t, &mut o.image_features);
                        }
                    }
                    for &i in &s.future_frame_idx {
                        c.extend_frame(from + i, &mut o.future_features);
                    }
                }
                None => {
                    for f in &s.future {
                        if (f.height, f.width) != (o.height, o.width) {
                            return Err(input_err(format!(
                                "{}: future frame size differs: set sample.image_size",
                                src.name
                            )));
                        }
                        o.future.extend_from_slice(&f.data);
                    }
                }
            }
            o.future_clamped.extend_from_slice(&s.future_clamped);
            o.dataset_ids.push(si);
            o.positions.push((ep, t));
        }
        out.ok_or_else(|| input_err("batch_size must be > 0"))
    }
}

/// Global frame indices of the episodes on one side of a deterministic split: episode `e` is held out when
/// `e % every == every - 1` (every `every`-th episode, so each task of an episode-ordered dataset keeps some).
pub fn episode_split(ds: &LeRobotDataset, every: usize, held_out: bool) -> Vec<usize> {
    (0..ds.num_episodes())
        .filter(|&e| if every <= 1 { !held_out } else { (e % every == every - 1) == held_out })
        .flat_map(|e| {
            let ep = ds.episode(e);
            ep.from..ep.to
        })
        .collect()
}

/// The multi-threaded, deterministic, resumable batch loader.
pub struct Loader {
    shared: Arc<Shared>,
    position: u64,
    rx: Option<Receiver<(u64, Result<Batch>)>>,
    stop: Arc<AtomicBool>,
    workers: Vec<JoinHandle<()>>,
    pending: BTreeMap<u64, Result<Batch>>,
}

impl Loader {
    /// `probs`: per-source sampling probabilities (normalised here).
    pub fn new(sources: Vec<Source>, probs: Vec<f64>, cfg: LoaderConfig) -> Result<Self> {
        if sources.is_empty() || sources.len() != probs.len() {
            return Err(input_err(format!("loader: {} sources and {} probabilities", sources.len(), probs.len())));
        }
        if cfg.batch_size == 0 {
            return Err(input_err("loader: batch_size must be > 0"));
        }
        let cameras = 1 + sources[0].spec.extra_image_keys.len();
        for s in &sources {
            if s.dataset.num_frames() == 0 {
                return Err(input_err(format!("{}: dataset has no frames", s.name)));
            }
            // A batch holds one camera count, and each camera's cached features sit in one [cameras · tokens] row.
            let n = 1 + s.spec.extra_image_keys.len();
            if n != cameras {
                return Err(input_err(format!(
                    "{}: {n} cameras (image_key + extra_image_keys), the first source's {cameras}",
                    s.name
                )));
            }
            if let (Some(c), true) = (&s.cache, s.cache_current) {
                if s.extra_caches.len() != n - 1 {
                    return Err(input_err(format!(
                        "{}: {} extra cameras but {} of their feature caches",
                        s.name,
                        n - 1,
                        s.extra_caches.len()
                    )));
                }
                if s.extra_caches.iter().any(|e| (e.meta.tokens, e.meta.dim) != (c.meta.tokens, c.meta.dim)) {
                    return Err(input_err(format!("{}: the cameras' cached features differ in shape", s.name)));
                }
            }
        }
        let total: f64 = probs.iter().sum();
        let probs: Vec<f64> = probs.iter().map(|p| p / total).collect();
        let cumulative = crate::mixture::cumulative(&probs);
        let action_dim = sources
            .iter()
            .find(|s| s.has_actions)
            .and_then(|s| s.dataset.column(&s.spec.action_key).map(|c| s.transform.out_dim(c.dim)))
            .or_else(|| sources.iter().find_map(|s| s.spec.action_dim));
        let draw_tables = sources.iter().map(Source::draw_table).collect::<Result<Vec<_>>>()?;
        let shared = Arc::new(Shared { sources, draw_tables, probs, cumulative, cfg, action_dim });
        Ok(Self {
            shared,
            position: 0,
            rx: None,
            stop: Arc::new(AtomicBool::new(false)),
            workers: Vec::new(),
            pending: BTreeMap::new(),
        })
    }

    /// Open every dataset of a mixture (`data_root` resolves relative paths), with each one's own stats.
    pub fn from_mixture(mix: &Mixture, data_root: &Path, spec: &SampleSpec, cfg: LoaderConfig) -> Result<Self> {
        let mut sources = Vec::new();
        for (i, d) in mix.config.datasets.iter().enumerate() {
            let root = mix.resolve(i, data_root);
            let mut ds = LeRobotDataset::open(&root)?;
            let mut spec = mix.config.sample.clone().unwrap_or_else(|| spec.clone());
            if let Some(k) = &d.image_key {
                spec.image_key = k.clone();
            }
            if let Some(k) = &d.action_key {
                spec.action_key = k.clone();
            }
            // Normalise with exact statistics of this dataset's frames, not meta/stats.json's averaged
            // per-episode quantiles (see `recompute_stats`); a mixture entry's own `stats` file still wins.
            let mut exact: Vec<&str> =
                spec.state_key.iter().chain(&spec.state_target_key).map(String::as_str).collect();
            if d.has_actions && d.stats.is_none() && ds.column(&spec.action_key).is_some() {
                exact.push(&spec.action_key);
            }
            ds.recompute_stats(&exact)?;
            let episode_weights = if d.task_weights.is_empty() {
                None
            } else {
                Some(Arc::new(episode_weights(&ds, &d.name, &d.task_weights)?))
            };
            let ds = Arc::new(ds);
            let stats = if d.has_actions {
                let (st, origin) = match &d.stats {
                    Some(p) => (NormStats::load(p)?, p.clone()),
                    None => (
                        ds.stats().cloned().ok_or_else(|| file_err(root.join("meta/stats.json"), "missing"))?,
                        root.join("meta/stats.json"),
                    ),
                };
                let dim = ds.column(&spec.action_key).map(|c| c.dim).ok_or_else(|| {
                    file_err(root.join("meta/info.json"), format!("no action feature '{}'", spec.action_key))
                })?;
                Some(st.check(&spec.action_key, dim, &origin)?.clone())
            } else {
                None
            };
            sources.push(Source {
                name: d.name.clone(),
                dataset: ds,
                spec,
                has_actions: d.has_actions,
                transform: d.action_transform.clone(),
                stats,
                cache: None,
                extra_caches: Vec::new(),
                frames: None,
                cache_current: false,
                draw_views: false,
                current_pixels: false,
                episode_weights,
            });
        }
        let probs = match mix.config.mode {
            MixMode::Weights => mix.probs.clone(),
            MixMode::Proportional => {
                let sizes: Vec<usize> = sources.iter().map(|s| s.dataset.num_frames()).collect();
                mix.with_sizes(&sizes)?.probs
            }
        };
        Self::new(sources, probs, cfg)
    }

    pub fn sources(&self) -> &[Source] {
        &self.shared.sources
    }
    pub fn probs(&self) -> &[f64] {
        &self.shared.probs
    }

    /// Batch `b`, built on the calling thread (what the workers compute).
    pub fn batch_at(&self, b: u64) -> Result<Batch> {
        self.shared.batch(b)
    }

    fn start(&mut self) {
        let workers = self.shared.cfg.workers.max(1);
        let (tx, rx) = sync_channel(self.shared.cfg.prefetch.max(1));
        let next = Arc::new(AtomicU64::new(self.position));
        self.stop = Arc::new(AtomicBool::new(false));
        for _ in 0..workers {
            let (tx, next, stop, shared) = (tx.clone(), next.clone(), self.stop.clone(), self.shared.clone());
            self.workers.push(std::thread::spawn(move || {
                while !stop.load(Ordering::Relaxed) {
                    let b = next.fetch_add(1, Ordering::Relaxed);
                    let r = shared.batch(b);
                    if tx.send((b, r)).is_err() {
                        break;
                    }
                }
            }));
        }
        self.rx = Some(rx);
    }

    fn shutdown(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(rx) = self.rx.take() {
            drop(rx);
        }
        for w in self.workers.drain(..) {
            let _ = w.join();
        }
        self.pending.clear();
    }

    /// The next batch in sequence (prefetched by the workers).
    pub fn next_batch(&mut self) -> Result<Batch> {
        if self.rx.is_none() {
            self.start();
        }
        loop {
            if let Some(r) = self.pending.remove(&self.position) {
                self.position += 1;
                return r;
            }
            let rx = self.rx.as_ref().expect("started above");
            match rx.recv() {
                Ok((b, r)) => {
                    self.pending.insert(b, r);
                }
                Err(_) => return Err(input_err("loader workers stopped")),
            }
        }
    }

    pub fn state(&self) -> LoaderState {
        LoaderState { seed: self.shared.cfg.seed, position: self.position }
    }

    /// Continue from a saved state (same sources and config, same seed).
    pub fn restore(&mut self, st: LoaderState) -> Result<()> {
        if st.seed != self.shared.cfg.seed {
            return Err(input_err(format!("loader state has seed {}, the loader {}", st.seed, self.shared.cfg.seed)));
        }
        self.shutdown();
        self.position = st.position;
        Ok(())
    }
}

impl Drop for Loader {
    fn drop(&mut self) {
        self.shutdown();
    }
}
