//! A synthetic task whose actions are shown by the future: a square "dot" moves in one of four directions;
//! the chunk's actions are that direction. The future frames show where the dot goes; the current frame
//! shows a colour cue of the direction only with probability `cue_prob` (so a policy without the
//! future branch must learn the cue, and the future branch makes the action exact).
//!
//! The dot is 13 px on a 32 px frame by default, so it covers several of the frozen encoder's patches. A
//! 5 px dot sits in about one patch token of 64 (16 per frame × 4 frames): a Q-Former trained from scratch
//! needs ~1200 steps to find that needle even when supervised directly with the direction label (5 px:
//! chance at 300 steps; 9 px: 59%; 13 px: 99% by step 250), and through the flow loss stage I then stays at
//! the unconditional mixture for the test's budget.

use crate::data::{BatchSource, HostBatch, HostFrames};
use crate::Result;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SyntheticConfig {
    #[serde(default = "size")]
    pub image_size: usize,
    #[serde(default = "sixteen")]
    pub horizon: usize,
    /// 2 (direction) + optional gripper-like dims that are constant 0.
    #[serde(default = "two")]
    pub action_dim: usize,
    #[serde(default = "four")]
    pub num_future: usize,
    #[serde(default = "four")]
    pub future_stride: usize,
    /// Pixels the dot moves per step.
    #[serde(default = "speed")]
    pub speed: f32,
    /// Side of the square dot, in pixels (odd; 13 by default, see the module's documentation).
    #[serde(default = "dot")]
    pub dot_size: usize,
    /// Probability that the dot's colour reveals the direction in the current frame.
    #[serde(default = "cue")]
    pub cue_prob: f64,
    /// Fraction of samples without actions (a stand-in for human videos: action loss masked).
    #[serde(default)]
    pub no_action_frac: f64,
    /// Probability that a sample sits near the end of its episode (chunk padded, mask 0 past the end).
    #[serde(default)]
    pub episode_end_frac: f64,
}

fn size() -> usize {
    32
}
fn sixteen() -> usize {
    16
}
fn two() -> usize {
    2
}
fn four() -> usize {
    4
}
fn speed() -> f32 {
    0.75
}
fn dot() -> usize {
    13
}
fn cue() -> f64 {
    1.0
}

impl Default for SyntheticConfig {
    fn default() -> Self {
        toml::from_str("").expect("all defaults")
    }
}

const DIRS: [(f32, f32); 4] = [(1.0, 0.0), (-1.0, 0.0), (0.0, 1.0), (0.0, -1.0)];
const COLOURS: [[u8; 3]; 4] = [[255, 60, 60], [60, 255, 60], [60, 120, 255], [255, 230, 40]];
const NEUTRAL: [u8; 3] = [200, 200, 200];
const INSTRUCTIONS: [&str; 3] = ["follow the dot", "track the moving dot", "move along with the dot"];

/// The synthetic source: sample `i` is a pure function of (seed, i).
pub struct SyntheticSource {
    cfg: SyntheticConfig,
    seed: u64,
    pos: u64,
    held_out: bool,
}

impl SyntheticSource {
    pub fn new(cfg: SyntheticConfig, seed: u64, held_out: bool) -> Self {
        Self { cfg, seed, pos: 0, held_out }
    }

    fn draw(&self, i: u64, out: &mut HostBatch) {
        let c = &self.cfg;
        let salt = if self.held_out { 0x9e37_79b9_7f4a_7c15 } else { 0 };
        let mut rng = ChaCha8Rng::seed_from_u64(self.seed.wrapping_mul(1_000_003) ^ i ^ salt);
        let s = c.image_size as f32;
        let travel = c.speed * (c.num_future * c.future_stride) as f32;
        let border = (c.dot_size / 2) as f32 + 1.0;
        let dir = rng.gen_range(0..4usize);
        let (dx, dy) = DIRS[dir];
        // Start where the whole motion stays inside the image (the dot's half-size + 1 px border).
        let start = |rng: &mut ChaCha8Rng, d: f32| {
            let lo = border + if d < 0.0 { travel } else { 0.0 };
            let hi = s - border - if d > 0.0 { travel } else { 0.0 };
            rng.gen_range(lo..hi.max(lo + 1.0))
        };
        let x0 = start(&mut rng, dx);
        let y0 = start(&mut rng, dy);
        let colour = if rng.gen_bool(c.cue_prob) { COLOURS[dir] } else { NEUTRAL };
        let has_actions = !rng.gen_bool(c.no_action_frac);
        let valid = if rng.gen_bool(c.episode_end_frac) { rng.gen_range(1..=c.horizon) } else { c.horizon };
        draw_dot(&mut out.images, c.image_size, c.dot_size, x0, y0, colour);
        if let Some(HostFrames { data: frames, .. }) = out.future_frames.as_mut() {
            for k in 1..=c.num_future {
                // Past the episode's end the future frame is clamped to the last frame.
                let steps = (k * c.future_stride).min(valid) as f32;
                draw_dot(
                    frames,
                    c.image_size,
                    c.dot_size,
                    x0 + dx * c.speed * steps,
                    y0 + dy * c.speed * steps,
                    colour,
                );
            }
        }
        for h in 0..c.horizon {
            let live = h < valid;
            let row = [dx * 0.8, dy * 0.8];
            for d in 0..c.action_dim {
                out.actions.push(if live && d < 2 { row[d] } else { 0.0 });
            }
            out.action_mask.push(live as u8 as f32);
        }
        out.has_actions.push(has_actions as u8 as f32);
        out.instructions.push(INSTRUCTIONS[rng.gen_range(0..INSTRUCTIONS.len())].to_string());
        out.dataset.push(if has_actions { 0 } else { 1 });
    }
}

/// Appends one S×S×3 frame with a `dot`×`dot` square at (x, y) on a dark background.
fn draw_dot(buf: &mut Vec<u8>, s: usize, dot: usize, x: f32, y: f32, colour: [u8; 3]) {
    let start = buf.len();
    buf.resize(start + s * s * 3, 12);
    let (cx, cy) = (x.round() as i64, y.round() as i64);
    let r = (dot / 2) as i64;
    for yy in cy - r..=cy + r {
        for xx in cx - r..=cx + r {
            if (0..s as i64).contains(&xx) && (0..s as i64).contains(&yy) {
                let o = start + (yy as usize * s + xx as usize) * 3;
                buf[o..o + 3].copy_from_slice(&colour);
            }
        }
    }
}

impl BatchSource for SyntheticSource {
    fn next_batch(&mut self, size: usize) -> Result<HostBatch> {
        let c = &self.cfg;
        let mut b = HostBatch {
            batch: size,
            height: c.image_size,
            width: c.image_size,
            cameras: 1,
            horizon: c.horizon,
            action_dim: c.action_dim,
            images: Vec::with_capacity(size * c.image_size * c.image_size * 3),
            instructions: Vec::with_capacity(size),
            actions: Vec::with_capacity(size * c.horizon * c.action_dim),
            action_mask: Vec::with_capacity(size * c.horizon),
            has_actions: Vec::with_capacity(size),
            future_frames: Some(HostFrames { frames: c.num_future, data: Vec::new() }),
            future_features: None,
            image_features: None,
            state: Vec::new(),
            state_dim: 0,
            state_target: Vec::new(),
            state_target_dim: 0,
            dataset: Vec::with_capacity(size),
        };
        for _ in 0..size {
            self.draw(self.pos, &mut b);
            self.pos += 1;
        }
        Ok(b)
    }

    fn position(&self) -> u64 {
        self.pos
    }

    fn seek(&mut self, position: u64) -> Result<()> {
        self.pos = position;
        Ok(())
    }

    /// Draws only this rank's samples: sample `i` is a pure function of (seed, i).
    fn next_shard(&mut self, size: usize, rank: usize, world: usize) -> Result<HostBatch> {
        let end = self.pos + (size * world.max(1)) as u64;
        self.pos += (rank * size) as u64;
        let b = self.next_batch(size);
        self.pos = end;
        b
    }

    fn dataset_names(&self) -> Vec<String> {
        vec!["synthetic".into(), "synthetic-no-actions".into()]
    }

    fn held_out(&self) -> Option<Box<dyn BatchSource>> {
        Some(Box::new(SyntheticSource::new(self.cfg.clone(), self.seed, true)))
    }
}
