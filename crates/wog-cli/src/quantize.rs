//! `wog quantize`: calibrates a checkpoint for `--dtype int8` on frames of its data and reports what int8 does
//! to the vision tower's features on other frames of the same episodes.

use anyhow::{Context, Result};
use std::path::Path;
use wog_policy::int8;

pub struct QuantizeArgs<'a> {
    pub checkpoint: &'a Path,
    pub dataset: &'a Path,
    pub frames: usize,
    pub image_key: Option<&'a str>,
}

pub fn run(a: QuantizeArgs) -> Result<()> {
    let (policy, ck) = wog_policy::trained::load_model(a.checkpoint, wog_nn::Device::Cpu)?;
    let size = policy.cfg.vlm.image_size as usize;
    let calib = int8::dataset_frames(a.dataset, a.image_key, a.frames, size, 0.5)?;
    let cal = int8::calibrate(&policy, &calib, 16, &a.dataset.display().to_string())?;
    int8::write(&ck.dir, &cal).context("writing the calibration")?;
    let check = int8::dataset_frames(a.dataset, a.image_key, a.frames, size, 0.25)?;
    let (rel, cos) = int8::feature_error(&policy, &cal, &check)?;
    println!(
        "{}: {} layers calibrated on {} frames of {}",
        ck.dir.join(int8::CALIBRATION_FILE).display(),
        cal.layers.len(),
        cal.frames,
        a.dataset.display()
    );
    println!(
        "int8 vision features on {} other frames: relative error {rel:.4}, mean cosine to f32 {cos:.5}",
        check.size()[0]
    );
    Ok(())
}
