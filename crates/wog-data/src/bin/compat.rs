//! `wog-data-compat`: the Rust side of tools/lerobot/check_compat.py (LeRobot 0.4.4 loading our datasets).
//!
//! - `wog-data-compat write OUT [--codec h264|av1|png] [--episodes N]` writes a small dataset with
//!   `LeRobotWriter`: two cameras (96x128 and 64x64), a state, an action, three tasks, episodes of uneven
//!   lengths, and data/video files small enough to roll over into several files.
//! - `wog-data-compat dump ROOT OUT --rows 0,5,17` writes what our reader sees: `OUT/meta.json` (episodes,
//!   tasks, fps, feature keys), `OUT/col_<key>.f32` (every numeric column, [total_frames, dim] little-endian
//!   f32) and `OUT/frames_<key>.u8` (the decoded RGB frames of the requested global rows, [rows, H, W, 3]).

use std::io::Write;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use serde_json::json;
use wog_data::lerobot::{EncodeOptions, Feature, Features, ImageStorage, VideoCodec};
use wog_data::sample::{action_chunk, future_indices};
use wog_data::{Image, LeRobotDataset, LeRobotWriter, SampleSpec};

const TASKS: [&str; 3] = ["reach the red goal", "open the top drawer", "press the button from the top"];

/// A smooth picture (survives 4:2:0 subsampling and crf) that encodes (camera, episode, frame).
fn picture(cam: usize, h: usize, w: usize, e: usize, i: usize) -> Image {
    let mut d = Vec::with_capacity(h * w * 3);
    for y in 0..h {
        for x in 0..w {
            d.push((20 + 6 * i + 40 * cam) as u8);
            d.push((30 + (x * 150) / w + 10 * e) as u8);
            d.push((50 + (y * 120) / h) as u8);
        }
    }
    Image::new(h, w, d).expect("sizes match")
}

fn write(out: &Path, codec: &str, episodes: usize) -> Result<()> {
    let storage = match codec {
        "h264" => ImageStorage::Video(EncodeOptions { codec: VideoCodec::H264, crf: 18, gop: 2 }),
        "av1" => ImageStorage::Video(EncodeOptions { codec: VideoCodec::Av1, crf: 20, gop: 2 }),
        "png" => ImageStorage::Png,
        _ => bail!("--codec {codec}: expected h264, av1 or png"),
    };
    let vid =
        |h: usize, w: usize| Feature { dtype: "video".into(), shape: vec![h, w, 3], names: json!(null), info: None };
    let feats = Features(vec![
        ("observation.image".into(), vid(96, 128)),
        ("observation.images.wrist".into(), vid(64, 64)),
        (
            "observation.state".into(),
            Feature { dtype: "float32".into(), shape: vec![4], names: json!(["x", "y", "z", "g"]), info: None },
        ),
        (
            "action".into(),
            Feature { dtype: "float32".into(), shape: vec![4], names: json!(["dx", "dy", "dz", "g"]), info: None },
        ),
    ]);
    let mut w = LeRobotWriter::create(out, feats, 20, storage)?;
    // Small files so that episodes spread over several data and video files (from_timestamp > 0, file_index > 0).
    w.data_file_mb = 0.002;
    w.video_file_mb = 0.005;
    for e in 0..episodes {
        let len = 17 + (e * 7) % 13;
        for i in 0..len {
            let a = [e as f32, i as f32 * 0.5, (i as f32 * 0.3).sin(), if i % 5 == 0 { -1.0 } else { 1.0 }];
            let s = [0.1 * e as f32, 0.01 * i as f32, -(i as f32), 0.5];
            let (c0, c1) = (picture(0, 96, 128, e, i), picture(1, 64, 64, e, i));
            w.add_frame(
                &[("action", &a), ("observation.state", &s)],
                &[("observation.image", &c0), ("observation.images.wrist", &c1)],
            )?;
        }
        w.save_episode(TASKS[(e * 2) % 3])?;
    }
    let root = w.finalize()?;
    println!("wrote {} ({episodes} episodes, codec {codec})", root.display());
    Ok(())
}

fn dump(root: &Path, out: &Path, rows: &[usize]) -> Result<()> {
    let ds = LeRobotDataset::open(root)?;
    std::fs::create_dir_all(out).with_context(|| format!("{}: cannot create", out.display()))?;
    let mut cols = serde_json::Map::new();
    for k in ds.column_names() {
        let c = ds.column(k).expect("listed");
        let mut f = std::fs::File::create(out.join(format!("col_{k}.f32")))?;
        let bytes: Vec<u8> = c.data.iter().flat_map(|v| v.to_le_bytes()).collect();
        f.write_all(&bytes)?;
        cols.insert(k.clone(), json!(c.dim));
    }
    // Global row -> (episode, frame within episode).
    let locate = |g: usize| -> Result<(usize, usize)> {
        let e = ds.episodes().iter().position(|e| g >= e.from && g < e.to);
        let e = e.with_context(|| format!("row {g} outside the dataset ({} frames)", ds.num_frames()))?;
        Ok((e, g - ds.episode(e).from))
    };
    let mut cams = serde_json::Map::new();
    for key in ds.camera_keys() {
        let mut f = std::fs::File::create(out.join(format!("frames_{key}.u8")))?;
        let mut shape = (0, 0);
        for &g in rows {
            let (e, i) = locate(g)?;
            let img = ds.frame(e, i, &key)?;
            shape = (img.height, img.width);
            f.write_all(&img.data)?;
        }
        cams.insert(key.clone(), json!([shape.0, shape.1, 3]));
    }
    // Per row: the instruction and the WoG sample's raw action chunk, its mask, and the future rows (global).
    let spec = SampleSpec::default();
    let (mut instr, mut samples) = (Vec::new(), Vec::new());
    for &g in rows {
        let (e, i) = locate(g)?;
        instr.push(ds.instruction(e, i)?.to_string());
        let ep = ds.episode(e);
        let mut s = json!({});
        if let Some(c) = ds.column(&spec.action_key) {
            let (chunk, mask) = action_chunk(ds.episode_values(e, &spec.action_key)?, c.dim, i, spec.horizon);
            s["actions"] = json!(chunk);
            s["action_mask"] = json!(mask);
        }
        let (fut, clamped) = future_indices(&spec, i, ep.length);
        s["future_rows"] = json!(fut.iter().map(|f| ep.from + f).collect::<Vec<_>>());
        s["future_clamped"] = json!(clamped);
        samples.push(s);
    }
    let eps: Vec<_> = ds
        .episodes()
        .iter()
        .map(|e| json!({"index": e.index, "length": e.length, "from": e.from, "to": e.to, "tasks": e.tasks}))
        .collect();
    let meta = json!({
        "num_episodes": ds.num_episodes(), "num_frames": ds.num_frames(), "fps": ds.fps(),
        "tasks": ds.tasks(), "episodes": eps, "columns": cols, "cameras": cams, "rows": rows, "instructions": instr,
        "samples": samples, "horizon": spec.horizon, "num_future": spec.num_future, "future_stride": spec.future_stride,
    });
    std::fs::write(out.join("meta.json"), serde_json::to_string(&meta)?)?;
    println!("dumped {} rows of {} to {}", rows.len(), root.display(), out.display());
    Ok(())
}

fn main() -> Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let flag = |f: &str| args.iter().position(|a| a == f).and_then(|i| args.get(i + 1)).cloned();
    match args.first().map(String::as_str) {
        Some("write") => {
            let out = PathBuf::from(args.get(1).context("usage: write OUT [--codec C] [--episodes N]")?);
            let episodes = flag("--episodes").map(|v| v.parse()).transpose()?.unwrap_or(8);
            write(&out, &flag("--codec").unwrap_or_else(|| "h264".into()), episodes)
        }
        Some("dump") => {
            let (root, out) = match (args.get(1), args.get(2)) {
                (Some(r), Some(o)) => (PathBuf::from(r), PathBuf::from(o)),
                _ => bail!("usage: dump ROOT OUT --rows 0,5,17"),
            };
            let rows = flag("--rows").unwrap_or_default();
            let rows: Vec<usize> = rows
                .split(',')
                .filter(|s| !s.is_empty())
                .map(|s| s.parse().with_context(|| format!("--rows: '{s}' is not a row number")))
                .collect::<Result<_>>()?;
            dump(&root, &out, &rows)
        }
        _ => bail!("usage: wog-data-compat write OUT [--codec h264|av1|png] | dump ROOT OUT --rows R,R,..."),
    }
}
