//! AdamW with parameter groups (per-group learning-rate scale and weight decay), global-norm gradient
//! clipping, and a state that round-trips through safetensors for exact resume.

use serde::{Deserialize, Serialize};
use wog_nn::{Kind, Tensor};

/// One parameter group: the parameters whose name starts with one of `prefixes`.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct ParamGroup {
    pub prefixes: Vec<String>,
    /// Multiplies the scheduled learning rate.
    #[serde(default = "one")]
    pub lr_scale: f64,
    #[serde(default)]
    pub weight_decay: Option<f64>,
}

fn one() -> f64 {
    1.0
}

/// AdamW hyper-parameters.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct OptimConfig {
    pub lr: f64,
    #[serde(default = "beta1")]
    pub beta1: f64,
    #[serde(default = "beta2")]
    pub beta2: f64,
    #[serde(default = "eps")]
    pub eps: f64,
    #[serde(default)]
    pub weight_decay: f64,
    /// Clip the global gradient norm to this value (0 = no clipping).
    #[serde(default = "clip")]
    pub grad_clip: f64,
    #[serde(default)]
    pub warmup_steps: usize,
    /// Cosine decay to `lr · min_lr_ratio` at the last step (1.0 = constant after warm-up).
    #[serde(default = "min_ratio")]
    pub min_lr_ratio: f64,
    /// Groups matched in order; the first group whose prefix matches a parameter's name wins.
    #[serde(default)]
    pub groups: Vec<ParamGroup>,
    /// No weight decay on biases, norms, embeddings-like vectors (1-D parameters).
    #[serde(default = "yes")]
    pub no_decay_1d: bool,
}

fn beta1() -> f64 {
    0.9
}
fn beta2() -> f64 {
    0.95
}
fn eps() -> f64 {
    1e-8
}
fn clip() -> f64 {
    1.0
}
fn min_ratio() -> f64 {
    0.1
}
fn yes() -> bool {
    true
}

impl OptimConfig {
    /// Learning rate at `step` (0-based) of `total`: linear warm-up then cosine decay.
    pub fn lr_at(&self, step: usize, total: usize) -> f64 {
        if step < self.warmup_steps {
            return self.lr * (step + 1) as f64 / self.warmup_steps as f64;
        }
        let span = total.saturating_sub(self.warmup_steps).max(1) as f64;
        let p = ((step - self.warmup_steps) as f64 / span).min(1.0);
        let min = self.lr * self.min_lr_ratio;
        min + (self.lr - min) * 0.5 * (1.0 + (std::f64::consts::PI * p).cos())
    }
}

struct Slot {
    name: String,
    param: Tensor,
    m: Tensor,
    v: Tensor,
    lr_scale: f64,
    wd: f64,
}

/// AdamW over named parameters. Parameters whose `requires_grad` is off, or that got no gradient,
/// are left untouched (bit-identical).
pub struct AdamW {
    cfg: OptimConfig,
    slots: Vec<Slot>,
    /// Number of updates done.
    pub step: u64,
}

impl AdamW {
    /// `params`: (name, tensor) of every parameter that may train.
    pub fn new(cfg: &OptimConfig, params: Vec<(String, Tensor)>) -> Self {
        let slots = params
            .into_iter()
            .map(|(name, param)| {
                let g = cfg.groups.iter().find(|g| g.prefixes.iter().any(|p| name.starts_with(p.as_str())));
                let mut wd = g.and_then(|g| g.weight_decay).unwrap_or(cfg.weight_decay);
                if cfg.no_decay_1d && param.dim() <= 1 {
                    wd = 0.0;
                }
                let lr_scale = g.map(|g| g.lr_scale).unwrap_or(1.0);
                let m = param.zeros_like().to_kind(Kind::Float);
                let v = param.zeros_like().to_kind(Kind::Float);
                Slot { name, param, m, v, lr_scale, wd }
            })
            .collect();
        Self { cfg: cfg.clone(), slots, step: 0 }
    }

    /// Sets all gradients to zero (drops them).
    pub fn zero_grad(&mut self) {
        for s in &mut self.slots {
            let mut g = s.param.grad();
            if g.defined() {
                let _ = g.zero_();
            }
        }
    }

    /// Global L2 norm of the current gradients (before clipping).
    pub fn grad_norm(&self) -> f64 {
        let mut sq = 0.0;
        for s in &self.slots {
            let g = s.param.grad();
            if g.defined() && s.param.requires_grad() {
                sq += f64::try_from(g.to_kind(Kind::Float).pow_tensor_scalar(2).sum(Kind::Float)).unwrap_or(f64::NAN);
            }
        }
        sq.sqrt()
    }

    /// One update at learning rate `lr`; clips by global norm first. Returns the pre-clip norm.
    pub fn step(&mut self, lr: f64) -> f64 {
        let norm = self.grad_norm();
        let clip = if self.cfg.grad_clip > 0.0 && norm > self.cfg.grad_clip {
            self.cfg.grad_clip / (norm + 1e-6)
        } else {
            1.0
        };
        self.step += 1;
        let t = self.step as f64;
        let (b1, b2) = (self.cfg.beta1, self.cfg.beta2);
        let bc1 = 1.0 - b1.powf(t);
        let bc2 = 1.0 - b2.powf(t);
        let _guard = wog_nn::no_grad_guard();
        for s in &mut self.slots {
            let g = s.param.grad();
            if !g.defined() || !s.param.requires_grad() {
                continue;
            }
            let g = g.to_kind(Kind::Float) * clip;
            let _ = s.m.g_mul_scalar_(b1).g_add_(&(&g * (1.0 - b1)));
            let _ = s.v.g_mul_scalar_(b2).g_add_(&(g.pow_tensor_scalar(2) * (1.0 - b2)));
            let lr_p = lr * s.lr_scale;
            let denom = (&s.v / bc2).sqrt() + self.cfg.eps;
            let update = (&s.m / bc1) / denom;
            if s.wd > 0.0 {
                let _ = s.param.g_mul_scalar_(1.0 - lr_p * s.wd);
            }
            let _ = s.param.g_sub_(&(update * lr_p).to_kind(s.param.kind()));
        }
        norm
    }

    /// The optimizer state as named tensors (`m.<param>`, `v.<param>`) for a checkpoint.
    pub fn state_tensors(&self) -> Vec<(String, Tensor)> {
        let mut out = Vec::with_capacity(2 * self.slots.len());
        for s in &self.slots {
            out.push((format!("m.{}", s.name), s.m.shallow_clone()));
            out.push((format!("v.{}", s.name), s.v.shallow_clone()));
        }
        out
    }

    /// Restores the state saved by [`AdamW::state_tensors`]; `get` returns a saved tensor by name.
    pub fn load_state(&mut self, step: u64, get: impl Fn(&str) -> Option<Tensor>) -> crate::Result<()> {
        let _guard = wog_nn::no_grad_guard();
        for s in &mut self.slots {
            for (k, dst) in [("m", &mut s.m), ("v", &mut s.v)] {
                let key = format!("{k}.{}", s.name);
                let Some(src) = get(&key) else { return Err(crate::TrainError::MissingState { key }) };
                if src.size() != dst.size() {
                    return Err(crate::TrainError::StateShape { key, got: src.size(), expected: dst.size() });
                }
                dst.copy_(&src.to_kind(Kind::Float));
            }
        }
        self.step = step;
        Ok(())
    }
}
