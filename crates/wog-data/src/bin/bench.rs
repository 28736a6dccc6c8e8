//! `wog-data-bench [DATASET] [--episodes N] [--frames N] [--batches N] [--batch-size N] [--workers N]
//! [--frame-cache-mb N] [--cache-dir DIR]`: decoded frames/s and batches/s from a LeRobot v3 dataset at 128 px,
//! with and without the frozen-feature cache. Without DATASET, writes a synthetic h264 dataset (50 episodes x 100
//! frames, 128x128) to /tmp/wog-data-bench first. The feature cache goes to `--cache-dir` (default
//! /tmp/wog-data-bench-cache/<dataset folder name>), never into the dataset.

use std::path::PathBuf;
use std::sync::Arc;
use std::time::Instant;

use serde_json::json;
use wog_data::cache::FeatureCache;
use wog_data::lerobot::{EncodeOptions, Feature, Features, ImageStorage, VideoCodec};
use wog_data::{ActionTransform, Image, LeRobotDataset, LeRobotWriter, Loader, LoaderConfig, SampleSpec, Source};

fn synth(root: &PathBuf, episodes: usize, frames: usize) -> wog_data::Result<()> {
    let s = 128;
    let feats = Features(vec![
        (
            "observation.image".into(),
            Feature { dtype: "video".into(), shape: vec![s, s, 3], names: json!(null), info: None },
        ),
        ("action".into(), Feature { dtype: "float32".into(), shape: vec![4], names: json!(null), info: None }),
    ]);
    let opts = EncodeOptions { codec: VideoCodec::H264, crf: 30, gop: 2 };
    let mut w = LeRobotWriter::create(root, feats, 10, ImageStorage::Video(opts))?;
    for e in 0..episodes {
        for i in 0..frames {
            let mut d = vec![0u8; s * s * 3];
            for y in 0..s {
                for x in 0..s {
                    let p = (y * s + x) * 3;
                    d[p] = ((x + 2 * i) % 256) as u8;
                    d[p + 1] = ((y + 3 * e) % 256) as u8;
                    d[p + 2] = (((x + y) / 2 + i) % 256) as u8;
                }
            }
            let img = Image::new(s, s, d)?;
            let a = [e as f32, i as f32 / frames as f32, (i as f32).sin(), 1.0];
            w.add_frame(&[("action", &a)], &[("observation.image", &img)])?;
        }
        w.save_episode(&format!("task {}", e % 10))?;
    }
    w.finalize()?;
    Ok(())
}

fn toy_encoder(frames: &[Image]) -> wog_data::Result<Vec<f32>> {
    // 16 tokens x 64 dims: 4x4 patch means of 3 channels, tiled; stands in for a frozen ViT's output shape.
    let mut out = Vec::with_capacity(frames.len() * 16 * 64);
    for f in frames {
        let ph = f.height / 4;
        let pw = f.width / 4;
        for ty in 0..4 {
            for tx in 0..4 {
                let mut m = [0f32; 3];
                for y in ty * ph..(ty + 1) * ph {
                    for x in tx * pw..(tx + 1) * pw {
                        for c in 0..3 {
                            m[c] += f.data[(y * f.width + x) * 3 + c] as f32;
                        }
                    }
                }
                for k in 0..64 {
                    out.push(m[k % 3] / (ph * pw) as f32 / 255.0 * (1.0 + k as f32 / 64.0));
                }
            }
        }
    }
    Ok(out)
}

fn main() -> wog_data::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let get = |flag: &str, d: usize| {
        args.iter().position(|a| a == flag).and_then(|i| args.get(i + 1)).and_then(|v| v.parse().ok()).unwrap_or(d)
    };
    let episodes = get("--episodes", 50);
    let frames = get("--frames", 100);
    let batches = get("--batches", 40);
    let bs = get("--batch-size", 32);
    let workers = get("--workers", 2);
    let frame_cache = get("--frame-cache-mb", 1024) << 20;
    let root = match args.first().filter(|a| !a.starts_with("--")) {
        Some(p) => PathBuf::from(p),
        None => {
            let r = PathBuf::from("/tmp/wog-data-bench");
            if !r.join("meta/info.json").exists() {
                let _ = std::fs::remove_dir_all(&r);
                let t = Instant::now();
                synth(&r, episodes, frames)?;
                println!(
                    "wrote {} ({episodes} episodes x {frames} frames, 128 px h264) in {:.1}s",
                    r.display(),
                    t.elapsed().as_secs_f64()
                );
            }
            r
        }
    };
    let key = "observation.image";
    // 1. Sequential whole-episode decoding, no frame cache.
    let ds = LeRobotDataset::open_with_cache(&root, 0)?;
    let t = Instant::now();
    let mut n = 0;
    for e in 0..ds.num_episodes().min(20) {
        n += ds.episode_frames(e, key)?.len();
    }
    let seq_fps = n as f64 / t.elapsed().as_secs_f64();
    println!("decode, whole episodes sequentially: {n} frames, {seq_fps:.0} frames/s");
    // 2. Seek + decode the 5 frames of one sample (t, t+4, ..., t+16).
    let t = Instant::now();
    let mut m = 0;
    for k in 0..100 {
        let e = (k * 7) % ds.num_episodes();
        let len = ds.episode(e).length;
        let t0 = (k * 13) % len;
        let idx: Vec<usize> = (0..5).map(|j| (t0 + 4 * j).min(len - 1)).collect();
        let mut idx2 = idx.clone();
        idx2.dedup();
        m += ds.frames_at(e, key, &idx2)?.len();
    }
    let seek_fps = m as f64 / t.elapsed().as_secs_f64();
    println!("decode, seek to one sample's frames: {m} frames, {seek_fps:.0} frames/s (100 samples)");
    let mut rows = vec![
        ("decode whole episodes (frames/s)".to_string(), seq_fps),
        ("decode by seeking, 5 frames/sample (frames/s)".into(), seek_fps),
    ];
    // 3. Loader batches/s: frame cache off (seek each sample's frames), frame cache on (cold: whole episodes decoded
    // on first use), feature cache for the future frames without and with a warm frame cache.
    let spec = SampleSpec::default();
    for (label, cache_bytes, feat, warm) in [
        ("loader, no frame cache (seek 5 frames/sample)", 0usize, false, false),
        ("loader, decoded-episode cache, cold", frame_cache, false, false),
        ("loader, feature cache for future frames, no frame cache (seek 1 frame/sample)", 0, true, false),
        ("loader, feature cache for future frames, warm frame cache", frame_cache, true, true),
    ] {
        let ds = Arc::new(LeRobotDataset::open_with_cache(&root, cache_bytes)?);
        if warm {
            let t = Instant::now();
            for e in 0..ds.num_episodes() {
                ds.episode_frames(e, key)?;
            }
            println!("warmed the frame cache ({} episodes) in {:.1}s", ds.num_episodes(), t.elapsed().as_secs_f64());
        }
        let cache = if feat {
            let name = root.file_name().map(|n| n.to_string_lossy().to_string()).unwrap_or_default();
            let dir = match args.iter().position(|a| a == "--cache-dir").and_then(|i| args.get(i + 1)) {
                Some(d) => PathBuf::from(d),
                None => PathBuf::from("/tmp/wog-data-bench-cache").join(name),
            };
            let t = Instant::now();
            let (c, built) = FeatureCache::open_or_build(
                &dir,
                &ds,
                key,
                "toy",
                "bench",
                (16, 64),
                64,
                None,
                &mut toy_encoder,
                None,
            )?;
            if built {
                println!("built feature cache (16x64 f16 per frame) in {:.1}s", t.elapsed().as_secs_f64());
            }
            Some(Arc::new(c))
        } else {
            None
        };
        let stats = ds.stats().and_then(|s| s.get("action").cloned());
        let src = Source {
            name: "bench".into(),
            dataset: ds,
            spec: spec.clone(),
            has_actions: true,
            transform: ActionTransform::Identity,
            stats,
            cache,
            extra_caches: Vec::new(),
            frames: None,
            cache_current: false,
            draw_views: false,
            current_pixels: false,
            episode_weights: None,
        };
        let cfg = LoaderConfig { batch_size: bs, workers, prefetch: 4, seed: 0, ..Default::default() };
        let mut l = Loader::new(vec![src], vec![1.0], cfg)?;
        let nb = batches;
        let _ = l.next_batch()?;
        let t = Instant::now();
        for _ in 0..nb {
            l.next_batch()?;
        }
        let bps = nb as f64 / t.elapsed().as_secs_f64();
        // Frames each sample delivers decoded: the current one and, without the feature cache, the future ones.
        let fps_per_sample = if feat { 1 } else { 1 + spec.num_future };
        println!(
            "{label}: {bps:.2} batches/s ({:.0} samples/s, {:.0} decoded frames/s delivered, batch {bs}, {workers} workers)",
            bps * bs as f64,
            bps * (bs * fps_per_sample) as f64
        );
        rows.push((format!("{label} (batches/s, batch {bs})"), bps));
    }
    println!("\n| measurement | value |\n| --- | --- |");
    for (k, v) in rows {
        println!("| {k} | {v:.2} |");
    }
    Ok(())
}
