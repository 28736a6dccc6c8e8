//! Frozen-feature cache: a frozen encoder runs once per frame of a dataset (not once per sample); its features
//! are stored as f16 [frames, tokens, dim] in one memory-mapped file, keyed by dataset + encoder + weights hash.
//! A cache built from other weights, another encoder, or another version of the dataset (its metadata, and the
//! size and head/tail bytes of every data and video file) is reported stale and rebuilt, never silently reused.
//!
//! A cache may hold several **views** of each frame ([`CacheViews`]): view 0 the frame as recorded, views 1.. the
//! frame under a seeded random crop and colour jitter ([`Augment`]), so a run that reads cached features can still
//! train on augmented images (the loader picks one view per sample); the file is then [frames, views, tokens, dim].

use std::io::{Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

use half::f16;
use indicatif::ProgressBar;
use memmap2::Mmap;
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::augment::Augment;
use crate::error::{file_err, DataError, Result};
use crate::image::Image;
use crate::lerobot::LeRobotDataset;

const FORMAT: u32 = 1;

/// `meta.json` beside `features.f16`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CacheMeta {
    pub format: u32,
    pub dataset_fingerprint: String,
    pub encoder: String,
    pub weights_hash: String,
    pub image_key: String,
    pub frames: usize,
    pub tokens: usize,
    pub dim: usize,
    pub dtype: String,
    /// Augmented views beside each frame (absent: the frame alone, one view).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub views: Option<CacheViews>,
}

/// `count` views of every frame: view 0 the frame itself, view v ≥ 1 the frame under `augment` drawn from a
/// ChaCha8 generator seeded with `seed` on stream `frame * count + v` (the same views on every machine).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CacheViews {
    pub count: usize,
    pub augment: Augment,
    pub seed: u64,
}

impl CacheViews {
    /// `count` views under `augment` (its crop and jitter; `enabled` and `apply_to_future` are not part of a view).
    pub fn new(count: usize, augment: &Augment, seed: u64) -> Result<Self> {
        if count < 2 {
            return Err(DataError::Input(format!(
                "cache views: {count} views, need at least 2 (view 0 is the frame itself)"
            )));
        }
        Ok(Self { count, augment: Augment { enabled: true, apply_to_future: false, ..augment.clone() }, seed })
    }

    /// The folder of this view set beside the one-view cache `base`: `<base>-views<count>-<8 hex of the augment>`.
    pub fn dir(&self, base: &Path) -> PathBuf {
        let key = serde_json::to_string(self).unwrap_or_default();
        let hex = format!("{:x}", Sha256::digest(key.as_bytes()));
        let name = base.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
        base.with_file_name(format!("{name}-views{}-{}", self.count, &hex[..8]))
    }

    /// The `count` images of one frame (global index `g`): the frame, then its augmented views.
    pub fn images(&self, g: usize, frame: &Image) -> Vec<Image> {
        let mut out = vec![frame.clone()];
        for v in 1..self.count {
            let mut rng = ChaCha8Rng::seed_from_u64(self.seed);
            rng.set_stream((g * self.count + v) as u64);
            out.push(self.augment.draw(&mut rng).apply(frame));
        }
        out
    }
}

impl CacheMeta {
    /// Views per frame (1 without augmented views).
    pub fn views(&self) -> usize {
        self.views.as_ref().map_or(1, |v| v.count)
    }
}

/// A built cache, memory-mapped.
pub struct FeatureCache {
    dir: PathBuf,
    pub meta: CacheMeta,
    map: Mmap,
}

fn walk(dir: &Path, out: &mut Vec<PathBuf>) {
    if let Ok(rd) = std::fs::read_dir(dir) {
        for e in rd.flatten() {
            let p = e.path();
            if p.is_dir() {
                walk(&p, out);
            } else {
                out.push(p);
            }
        }
    }
}

/// A content fingerprint of a dataset version: all of `meta/`, and for each data/video file its path, size and
/// first and last 64 KiB. Cheap for large datasets; any re-encode or re-write changes it.
pub fn dataset_fingerprint(root: &Path) -> Result<String> {
    let mut h = Sha256::new();
    let mut files = Vec::new();
    for sub in ["meta", "data", "videos"] {
        walk(&root.join(sub), &mut files);
    }
    files.retain(|p| !p.components().any(|c| c.as_os_str() == "cache"));
    files.sort();
    for p in files {
        let rel = p.strip_prefix(root).unwrap_or(&p);
        h.update(rel.to_string_lossy().as_bytes());
        let mut f = std::fs::File::open(&p).map_err(|e| file_err(&p, format!("cannot read: {e}")))?;
        let len = f.metadata().map(|m| m.len()).unwrap_or(0);
        h.update(len.to_le_bytes());
        let whole = rel.starts_with("meta");
        let mut buf = Vec::new();
        if whole || len <= 128 << 10 {
            f.read_to_end(&mut buf).map_err(|e| file_err(&p, format!("cannot read: {e}")))?;
        } else {
            buf.resize(64 << 10, 0);
            f.read_exact(&mut buf).map_err(|e| file_err(&p, format!("cannot read: {e}")))?;
            h.update(&buf);
            f.seek(SeekFrom::End(-(64 << 10))).map_err(|e| file_err(&p, format!("cannot read: {e}")))?;
            f.read_exact(&mut buf).map_err(|e| file_err(&p, format!("cannot read: {e}")))?;
        }
        h.update(&buf);
    }
    Ok(format!("{:x}", h.finalize()))
}

/// SHA-256 of a file (e.g. an encoder's weights), hex.
pub fn hash_file(path: &Path) -> Result<String> {
    let mut f = std::fs::File::open(path).map_err(|e| file_err(path, format!("cannot read: {e}")))?;
    let mut h = Sha256::new();
    let mut buf = vec![0u8; 1 << 20];
    loop {
        let n = f.read(&mut buf).map_err(|e| file_err(path, format!("cannot read: {e}")))?;
        if n == 0 {
            break;
        }
        h.update(&buf[..n]);
    }
    Ok(format!("{:x}", h.finalize()))
}

impl FeatureCache {
    /// The default cache folder: `<dataset>/cache/<encoder>-<first 16 hex of the weights hash>`.
    pub fn default_dir(ds: &LeRobotDataset, encoder: &str, weights_hash: &str) -> PathBuf {
        let short: String = weights_hash.chars().take(16).collect();
        ds.root().join("cache").join(format!("{encoder}-{short}"))
    }

    /// The folder of the cache with `views` (None: [`Self::default_dir`]; else beside it, [`CacheViews::dir`]).
    pub fn views_dir(ds: &LeRobotDataset, encoder: &str, weights_hash: &str, views: Option<&CacheViews>) -> PathBuf {
        let base = Self::default_dir(ds, encoder, weights_hash);
        views.map_or_else(|| base.clone(), |v| v.dir(&base))
    }

    /// The cache of a further camera `image_key` (`SampleSpec::extra_image_keys`) beside the main camera's cache in
    /// `dir`: `<dir>@<image_key>`. It holds the frames as recorded (view 0).
    pub fn camera_dir(dir: &Path, image_key: &str) -> PathBuf {
        let mut name = dir.file_name().map(|n| n.to_os_string()).unwrap_or_default();
        name.push(format!("@{image_key}"));
        dir.with_file_name(name)
    }

    /// Open an existing cache; `StaleCache` when it was built for other weights, another encoder, another
    /// dataset version, or other augmented `views` than these; `File` when missing or incomplete.
    pub fn open(
        dir: &Path,
        ds: &LeRobotDataset,
        encoder: &str,
        weights_hash: &str,
        views: Option<&CacheViews>,
    ) -> Result<Self> {
        let mpath = dir.join("meta.json");
        let text = std::fs::read_to_string(&mpath).map_err(|e| file_err(&mpath, format!("no feature cache: {e}")))?;
        let meta: CacheMeta =
            serde_json::from_str(&text).map_err(|e| file_err(&mpath, format!("bad cache metadata: {e}")))?;
        let stale = |reason: String| DataError::StaleCache { path: dir.to_path_buf(), reason };
        if meta.format != FORMAT {
            return Err(stale(format!("format {} (expected {FORMAT})", meta.format)));
        }
        if meta.encoder != encoder {
            return Err(stale(format!("built by encoder '{}', wanted '{encoder}'", meta.encoder)));
        }
        if meta.weights_hash != weights_hash {
            return Err(stale(format!(
                "built from weights {}, wanted {}",
                short(&meta.weights_hash),
                short(weights_hash)
            )));
        }
        if meta.views.as_ref() != views {
            return Err(stale(format!(
                "built with {} view(s) of each frame, wanted {} (or other augmentation)",
                meta.views(),
                views.map_or(1, |v| v.count)
            )));
        }
        let fp = dataset_fingerprint(ds.root())?;
        if meta.dataset_fingerprint != fp || meta.frames != ds.num_frames() {
            return Err(stale(format!("dataset {} changed since the cache was built", ds.root().display())));
        }
        let fpath = dir.join("features.f16");
        let f = std::fs::File::open(&fpath).map_err(|e| file_err(&fpath, format!("cannot open: {e}")))?;
        // SAFETY: the file is only ever replaced by rename, never written in place, while mapped.
        let map = unsafe { Mmap::map(&f) }.map_err(|e| file_err(&fpath, format!("cannot map: {e}")))?;
        let want = meta.frames * meta.views() * meta.tokens * meta.dim * 2;
        if map.len() != want {
            return Err(file_err(&fpath, format!("{} bytes, expected {want} (truncated cache)", map.len())));
        }
        Ok(Self { dir: dir.to_path_buf(), meta, map })
    }

    /// Run `encoder` over every frame of `image_key` (batches of `batch` images, [n, tokens, dim] f32 out; with
    /// `views`, over each frame's views) and write the cache atomically (temp files, then rename).
    #[allow(clippy::too_many_arguments)]
    pub fn build(
        dir: &Path,
        ds: &LeRobotDataset,
        image_key: &str,
        encoder_name: &str,
        weights_hash: &str,
        (tokens, dim): (usize, usize),
        batch: usize,
        views: Option<&CacheViews>,
        encoder: &mut dyn FnMut(&[Image]) -> Result<Vec<f32>>,
        progress: Option<&ProgressBar>,
    ) -> Result<Self> {
        std::fs::create_dir_all(dir).map_err(|e| file_err(dir, format!("cannot create: {e}")))?;
        let fpath = dir.join("features.f16");
        let tmp = temp_path(&fpath);
        let file = std::fs::File::create(&tmp).map_err(|e| file_err(&tmp, format!("cannot create: {e}")))?;
        let mut w = std::io::BufWriter::new(file);
        let per = tokens * dim;
        let count = views.map_or(1, |v| v.count);
        // Frames a batch: each brings `count` images to the encoder.
        let per_batch = batch.div_ceil(count).max(1);
        let mut written = 0;
        for ep in 0..ds.num_episodes() {
            let frames = ds.episode_frames(ep, image_key)?;
            let from = ds.episode(ep).from;
            for (c, frames) in frames.chunks(per_batch).enumerate() {
                let g0 = from + c * per_batch;
                let chunk: Vec<Image> = match views {
                    Some(v) => frames.iter().enumerate().flat_map(|(i, f)| v.images(g0 + i, f)).collect(),
                    None => frames.to_vec(),
                };
                let out = encoder(&chunk)?;
                if out.len() != chunk.len() * per {
                    return Err(DataError::Encoder {
                        name: encoder_name.into(),
                        msg: format!(
                            "returned {} values for {} frames, expected {tokens}x{dim} each",
                            out.len(),
                            chunk.len()
                        ),
                    });
                }
                if out.iter().any(|x| !x.is_finite()) {
                    return Err(DataError::Encoder { name: encoder_name.into(), msg: "returned NaN/inf".into() });
                }
                let mut bytes = Vec::with_capacity(out.len() * 2);
                for v in out {
                    bytes.extend_from_slice(&f16::from_f32(v).to_bits().to_le_bytes());
                }
                w.write_all(&bytes).map_err(|e| file_err(&tmp, format!("cannot write: {e}")))?;
                written += frames.len();
                if let Some(p) = progress {
                    p.inc(frames.len() as u64);
                }
            }
        }
        let file = w.into_inner().map_err(|e| file_err(&tmp, format!("cannot write: {e}")))?;
        file.sync_all().map_err(|e| file_err(&tmp, format!("cannot sync: {e}")))?;
        std::fs::rename(&tmp, &fpath).map_err(|e| file_err(&fpath, format!("cannot write: {e}")))?;
        let meta = CacheMeta {
            format: FORMAT,
            dataset_fingerprint: dataset_fingerprint(ds.root())?,
            encoder: encoder_name.into(),
            weights_hash: weights_hash.into(),
            image_key: image_key.into(),
            frames: written,
            tokens,
            dim,
            dtype: "f16".into(),
            views: views.cloned(),
        };
        let mpath = dir.join("meta.json");
        let mtmp = temp_path(&mpath);
        let text = serde_json::to_string_pretty(&meta).map_err(|e| file_err(&mpath, e))?;
        std::fs::write(&mtmp, text).map_err(|e| file_err(&mtmp, format!("cannot write: {e}")))?;
        std::fs::rename(&mtmp, &mpath).map_err(|e| file_err(&mpath, format!("cannot write: {e}")))?;
        Self::open(dir, ds, encoder_name, weights_hash, views)
    }

    /// Open, or (re)build when missing or stale. Returns the cache and whether it was (re)built.
    #[allow(clippy::too_many_arguments)]
    pub fn open_or_build(
        dir: &Path,
        ds: &LeRobotDataset,
        image_key: &str,
        encoder_name: &str,
        weights_hash: &str,
        shape: (usize, usize),
        batch: usize,
        views: Option<&CacheViews>,
        encoder: &mut dyn FnMut(&[Image]) -> Result<Vec<f32>>,
        progress: Option<&ProgressBar>,
    ) -> Result<(Self, bool)> {
        match Self::open(dir, ds, encoder_name, weights_hash, views) {
            Ok(c) if (c.meta.tokens, c.meta.dim) == shape && c.meta.image_key == image_key => Ok((c, false)),
            Ok(_) | Err(DataError::StaleCache { .. }) | Err(DataError::File { .. }) => {
                tracing::info!("feature cache {}: building", dir.display());
                let cache = Self::build(
                    dir,
                    ds,
                    image_key,
                    encoder_name,
                    weights_hash,
                    shape,
                    batch,
                    views,
                    encoder,
                    progress,
                )?;
                Ok((cache, true))
            }
            Err(e) => Err(e),
        }
    }

    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// [tokens, dim] features of global frame `g` (its view 0, the frame as recorded), as f32.
    pub fn frame(&self, g: usize) -> Vec<f32> {
        let mut out = Vec::with_capacity(self.meta.tokens * self.meta.dim);
        self.extend_view(g, 0, &mut out);
        out
    }

    /// Append [tokens, dim] features of global frame `g` (view 0) to `out`.
    pub fn extend_frame(&self, g: usize, out: &mut Vec<f32>) {
        self.extend_view(g, 0, out);
    }

    /// Append [tokens, dim] features of view `v` (< `meta.views()`) of global frame `g` to `out`.
    pub fn extend_view(&self, g: usize, v: usize, out: &mut Vec<f32>) {
        let per = self.meta.tokens * self.meta.dim;
        let at = (g * self.meta.views() + v) * per * 2;
        let b = &self.map[at..at + per * 2];
        out.extend(b.chunks_exact(2).map(|c| f16::from_bits(u16::from_le_bytes([c[0], c[1]])).to_f32()));
    }
}

fn short(h: &str) -> String {
    h.chars().take(12).collect()
}

/// A temporary file beside `path`, of this build alone: two builds of one cache at once (two runs started on one
/// dataset) each write their own and the last rename wins, where a shared name let one truncate the other's file.
fn temp_path(path: &Path) -> std::path::PathBuf {
    static BUILDS: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
    let n = BUILDS.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    let mut name = path.file_name().unwrap_or_default().to_os_string();
    name.push(format!(".tmp.{}.{n}", std::process::id()));
    path.with_file_name(name)
}
