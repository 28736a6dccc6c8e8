//! Shared by the tests: a plain Adam step over raw tensors (tests that exercise one module without the trainer),
//! the tiny preset and a random training batch for it.
#![allow(dead_code)] // each test binary uses its own subset
use std::path::Path;
use wog_model::config::PolicyConfig;
use wog_model::{FutureInput, Policy, PolicyBatch};
use wog_nn::{Device, Kind, Tensor};

/// The tiny preset (configs/models/tiny.toml).
pub fn tiny() -> PolicyConfig {
    PolicyConfig::from_file(&Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs/models/tiny.toml")).unwrap()
}

/// A random batch of `b` samples for `cfg`, with future frames. Drawn holding the global generator, so building
/// it on one test thread never shifts another's seeded build.
pub fn batch(cfg: &PolicyConfig, b: i64) -> PolicyBatch {
    wog_nn::with_global_rng(|| random_batch(cfg, b))
}

fn random_batch(cfg: &PolicyConfig, b: i64) -> PolicyBatch {
    let s = cfg.vlm.image_size;
    let o = (Kind::Float, Device::Cpu);
    PolicyBatch {
        images: Tensor::rand([b, 3, s, s], o),
        vision_features: None,
        state: None,
        state_target: None,
        instructions: (0..b).map(|i| format!("task number {i}")).collect(),
        actions: Tensor::rand([b, 16, cfg.head.action_dim], o) * 2.0 - 1.0,
        action_mask: Tensor::ones([b, 16], o),
        has_actions: Tensor::ones([b], o),
        future: Some(FutureInput::Frames(Tensor::rand([b, 4, 3, s, s], o))),
    }
}

pub struct Adam {
    params: Vec<Tensor>,
    m: Vec<Tensor>,
    v: Vec<Tensor>,
    t: i32,
    lr: f64,
}

impl Adam {
    pub fn new(params: Vec<Tensor>, lr: f64) -> Self {
        let m = params.iter().map(|p| p.zeros_like()).collect();
        let v = params.iter().map(|p| p.zeros_like()).collect();
        Self { params, m, v, t: 0, lr }
    }

    pub fn zero_grad(&self) {
        for p in &self.params {
            let mut g = p.grad();
            if g.defined() {
                let _ = g.zero_();
            }
        }
    }

    /// One update with betas (0.9, 0.99); parameters without a gradient are skipped.
    pub fn step(&mut self) {
        let (b1, b2) = (0.9, 0.99);
        self.t += 1;
        let t = self.t;
        wog_nn::no_grad(|| {
            for ((p, m), v) in self.params.iter().zip(self.m.iter_mut()).zip(self.v.iter_mut()) {
                let g = p.grad();
                if !g.defined() {
                    continue;
                }
                *m = &*m * b1 + &g * (1.0 - b1);
                *v = &*v * b2 + g.pow_tensor_scalar(2) * (1.0 - b2);
                let mh = &*m / (1.0 - f64::powi(b1, t));
                let vh = &*v / (1.0 - f64::powi(b2, t));
                let mut p = p.shallow_clone();
                let _ = p.g_sub_(&(mh / (vh.sqrt() + 1e-8) * self.lr));
            }
        });
    }
}

/// Perturbs the head's zero-initialised (adaLN-Zero, final layer) weights, so its chunk depends on the
/// conditions (image, prompt, state), not only on the noise.
pub fn wake_head(p: &Policy) {
    p.perturb_head(7, 0.05);
}

pub fn max_diff(a: &Tensor, b: &Tensor) -> f64 {
    f64::try_from((a - b).abs().max()).unwrap()
}
