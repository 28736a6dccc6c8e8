//! `wog act`: load a checkpoint, read an image, print the action chunk as JSON — through the same backend as
//! `wog serve`, so it is un-normalised exactly as the server's replies (`"normalised": true` only when the
//! checkpoint has no `norm_stats.json`).

use anyhow::Result;
use std::path::Path;

pub fn run(
    ckpt: &Path,
    image: &Path,
    prompt: &str,
    resize: bool,
    device: &str,
    dtype: &str,
    seed: Option<u64>,
) -> Result<()> {
    crate::serve::act(ckpt, image, prompt, resize, device, dtype, seed)
}
