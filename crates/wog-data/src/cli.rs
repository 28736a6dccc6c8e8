//! Functions behind `wog dataset info`, `wog dataset stats` and `wog cache build` (the binary wires clap).

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use indicatif::{ProgressBar, ProgressStyle};
use serde_json::json;

use crate::cache::{CacheViews, FeatureCache};
use crate::error::Result;
use crate::image::Image;
use crate::lerobot::{stats, video, writer, LeRobotDataset};
use crate::norm::NormStats;

fn fmt_vec(v: &[f64]) -> String {
    let s: Vec<String> = v.iter().take(8).map(|x| format!("{x:.4}")).collect();
    if v.len() > 8 {
        format!("[{}, ... {} dims]", s.join(", "), v.len())
    } else {
        format!("[{}]", s.join(", "))
    }
}

/// `wog dataset info PATH [--json]`: episodes, frames, fps, features (name, dtype, shape, codec), tasks, stats.
pub fn dataset_info(path: &Path, as_json: bool) -> Result<String> {
    let ds = LeRobotDataset::open(path)?;
    let info = ds.info();
    let mut feats = Vec::new();
    for (k, f) in info.features.iter() {
        let codec = if f.is_video() {
            f.codec().or_else(|| {
                let seg = ds.episodes().first()?.videos.get(k)?;
                video::probe(&seg.path).ok().map(|p| p.codec)
            })
        } else if f.is_image() {
            Some("png".into())
        } else {
            None
        };
        feats.push((k.clone(), f.dtype.clone(), f.shape.clone(), codec));
    }
    let stats = ds.stats();
    if as_json {
        let v = json!({
            "path": path.display().to_string(),
            "codebase_version": info.codebase_version,
            "robot_type": info.robot_type,
            "episodes": ds.num_episodes(),
            "frames": ds.num_frames(),
            "fps": info.fps,
            "features": feats.iter().map(|(k, d, s, c)| json!({"name": k, "dtype": d, "shape": s, "codec": c})).collect::<Vec<_>>(),
            "tasks": ds.tasks(),
            "stats": stats.map(|s| serde_json::to_value(s).unwrap_or_default()),
        });
        return Ok(serde_json::to_string_pretty(&v).unwrap_or_default());
    }
    let mut o = String::new();
    let _ = writeln!(o, "dataset   {}", path.display());
    let _ = writeln!(o, "version   {}", info.codebase_version);
    let _ = writeln!(o, "episodes  {}", ds.num_episodes());
    let _ = writeln!(o, "frames    {}", ds.num_frames());
    let _ = writeln!(o, "fps       {}", info.fps);
    let _ = writeln!(o, "features");
    for (k, d, s, c) in &feats {
        let _ = writeln!(o, "  {k:<28} {d:<8} {s:?}{}", c.as_ref().map(|c| format!("  codec={c}")).unwrap_or_default());
    }
    let _ = writeln!(o, "tasks ({})", ds.tasks().len());
    for (i, t) in ds.tasks().iter().enumerate() {
        let _ = writeln!(o, "  {i:>4}  {t}");
    }
    match stats {
        Some(s) => {
            let _ = writeln!(o, "stats");
            for (k, f) in &s.features {
                let _ = writeln!(o, "  {k}");
                let _ = writeln!(o, "    mean {}  std {}", fmt_vec(&f.mean), fmt_vec(&f.std));
                let _ = writeln!(o, "    min  {}  max {}", fmt_vec(&f.min), fmt_vec(&f.max));
                if !f.q01.is_empty() {
                    let _ = writeln!(o, "    q01  {}  q99 {}", fmt_vec(&f.q01), fmt_vec(&f.q99));
                }
            }
        }
        None => {
            let _ = writeln!(o, "stats     none (run `wog dataset stats {}`)", path.display());
        }
    }
    Ok(o)
}

/// `wog dataset stats PATH`: recompute every numeric feature's statistics (streaming) and write meta/stats.json;
/// visual features keep their existing entries.
pub fn dataset_stats(path: &Path) -> Result<NormStats> {
    let ds = LeRobotDataset::open(path)?;
    let mut fresh = stats::compute(path)?;
    if let Some(old) = ds.stats() {
        for (k, v) in &old.features {
            if ds.info().features.get(k).is_some_and(|f| f.is_visual()) {
                fresh.features.insert(k.clone(), v.clone());
            }
        }
    }
    writer::write_stats(&fresh, ds.info(), &path.join("meta/stats.json"))?;
    Ok(fresh)
}

/// `wog cache build --dataset PATH --model ... [--views N] [--extra-image-key K]...`: run one frozen encoder over
/// every frame (each of its `views`, when given) with a progress bar, unless a valid cache exists; then over every
/// frame of each further camera in `extra_image_keys` (as recorded, into [`FeatureCache::camera_dir`]); returns the
/// main camera's cache folder. `encoder` maps [n] images to [n, tokens, dim].
#[allow(clippy::too_many_arguments)]
pub fn cache_build(
    path: &Path,
    image_key: &str,
    extra_image_keys: &[String],
    encoder_name: &str,
    weights_hash: &str,
    shape: (usize, usize),
    batch: usize,
    views: Option<&CacheViews>,
    encoder: &mut dyn FnMut(&[Image]) -> Result<Vec<f32>>,
) -> Result<PathBuf> {
    let ds = LeRobotDataset::open(path)?;
    let dir = FeatureCache::views_dir(&ds, encoder_name, weights_hash, views);
    let pb = ProgressBar::new(ds.num_frames() as u64);
    pb.set_style(
        ProgressStyle::with_template("{prefix} [{bar:40}] {pos}/{len} frames {per_sec} eta {eta}")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    // The main camera (with its views), then each further camera's frames as recorded.
    let main = (dir.clone(), image_key, format!("cache {encoder_name}"), views);
    let extra = extra_image_keys
        .iter()
        .map(|k| (FeatureCache::camera_dir(&dir, k), k.as_str(), format!("cache {encoder_name} {k}"), None));
    for (cdir, key, prefix, views) in std::iter::once(main).chain(extra) {
        pb.reset();
        pb.set_prefix(prefix);
        let (cache, built) = FeatureCache::open_or_build(
            &cdir,
            &ds,
            key,
            encoder_name,
            weights_hash,
            shape,
            batch,
            views,
            encoder,
            Some(&pb),
        )?;
        pb.finish_and_clear();
        tracing::info!("feature cache {} {}", cache.dir().display(), if built { "built" } else { "up to date" });
    }
    Ok(dir)
}
