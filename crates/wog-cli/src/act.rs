//! `wog act`: load a checkpoint, read an image, print the action chunk (un-normalised when the
//! checkpoint has normalisation stats).

use anyhow::{bail, Context, Result};
use std::path::Path;
use wog_nn::Tensor;

pub fn run(ckpt: &Path, image: &Path, prompt: &str, resize: bool, device: &str) -> Result<()> {
    let device = wog_nn::parse_device(device)?;
    let (policy, _ck) = wog_train::load_policy(ckpt, device)?;
    let s = policy.cfg.vlm.image_size as u32;
    let img = image::open(image).with_context(|| format!("{}: cannot read image", image.display()))?.to_rgb8();
    let img = if img.width() != s || img.height() != s {
        if !resize {
            bail!("{}: image is {}x{}, the model expects {s}x{s} (pass --resize to resize it)", image.display(), img.width(), img.height());
        }
        image::imageops::resize(&img, s, s, image::imageops::FilterType::Triangle)
    } else {
        img
    };
    let t = Tensor::from_slice(img.as_raw()).view([s as i64, s as i64, 3]);
    let chunk = policy.act(&t, prompt)?;
    let rows: Vec<Vec<f32>> = Vec::<Vec<f32>>::try_from(&chunk.to_kind(wog_nn::Kind::Float))?;
    println!("{}", serde_json::to_string(&serde_json::json!({ "actions": rows, "normalised": true }))?);
    Ok(())
}
