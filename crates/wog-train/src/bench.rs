//! `wog bench`'s measurements: the median time of one training step (forward + backward + AdamW) of a model
//! preset on a random stage-I batch, and of one batch-1 chunk through [`TrainedPolicy::act`] (the path every
//! server and client takes), in a compute dtype; and the plain-PyTorch reference (`bench/torch_reference.py`)
//! timed on the same preset.

use crate::optim::{AdamW, OptimConfig};
use crate::{Result, TrainError};
use std::path::Path;
use std::time::Instant;
use wog_model::{FutureInput, Objective, Policy, PolicyBatch, PolicyConfig};
use wog_nn::{Device, Kind, Tensor};
use wog_policy::{ImageU8, Observation, TrainedPolicy};

/// Median milliseconds of one training step and of one chunk.
#[derive(Debug, Clone, Copy)]
pub struct Timing {
    pub train_step_ms: f64,
    pub chunk_ms: f64,
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

/// A random stage-I batch of `b` samples for `cfg` (images, futures, actions in [-1, 1]).
pub fn random_batch(cfg: &PolicyConfig, b: i64) -> PolicyBatch {
    let s = cfg.vlm.image_size;
    let f = cfg.future.num_frames as i64;
    let opts = (Kind::Float, Device::Cpu);
    PolicyBatch {
        images: Tensor::rand([b, 3, s, s], opts),
        vision_features: None,
        state: None,
        instructions: (0..b).map(|i| format!("pick up the red block number {i} and place it in the bowl")).collect(),
        actions: Tensor::randn([b, cfg.head.horizon, cfg.head.action_dim], opts).clamp(-1.0, 1.0),
        action_mask: Tensor::ones([b, cfg.head.horizon], opts),
        has_actions: Tensor::ones([b], opts),
        future: Some(FutureInput::Frames(Tensor::rand([b, f, 3, s, s], opts))),
    }
}

/// Times `steps` training steps at batch `b` and `steps` chunks (after 2 warm-up calls each). `kind` is the
/// compute dtype: f32, or bf16 by libtorch's autocast from the f32 weights, as `run.dtype = "bf16"` trains and
/// as the PyTorch reference runs; backward runs outside autocast.
pub fn time_preset(cfg: &PolicyConfig, b: i64, steps: usize, kind: Kind) -> Result<Timing> {
    let policy = Policy::new(cfg, Device::Cpu, 0)?;
    let obj = Objective::stage1();
    policy.apply_objective(&obj);
    let params: Vec<(String, Tensor)> =
        wog_nn::io::named_variables(&policy.vs).into_iter().filter(|(_, t)| t.requires_grad()).collect();
    let ocfg: OptimConfig =
        toml::from_str("lr = 1e-4\nweight_decay = 0.0").map_err(|e| TrainError::Config(e.to_string()))?;
    let mut opt = AdamW::new(&ocfg, params);
    let batch = random_batch(cfg, b);
    let mut train = Vec::new();
    for i in 0..steps + 2 {
        let t = Instant::now();
        let out = wog_nn::autocast::with_autocast(Device::Cpu, kind, || policy.loss(&batch, &obj))??;
        out.total.backward();
        opt.step(1e-4);
        opt.zero_grad();
        if i >= 2 {
            train.push(t.elapsed().as_secs_f64() * 1e3);
        }
    }
    let s = cfg.vlm.image_size as usize;
    let pixels: Vec<u8> = (0..s * s * 3).map(|i| (i * 37 % 251) as u8).collect();
    let image = ImageU8::new(s, s, pixels).map_err(TrainError::Config)?;
    let obs = Observation::new(image, "pick up the red block and place it in the bowl");
    let trained = TrainedPolicy::from_policy(policy, None).with_compute(kind);
    let mut chunk = Vec::new();
    for i in 0..steps + 2 {
        let t = Instant::now();
        let c = trained.act(&obs)?;
        if c.data.iter().any(|v| !v.is_finite()) {
            return Err(TrainError::Config(format!("{kind:?} chunk inference gave a non-finite action")));
        }
        if i >= 2 {
            chunk.push(t.elapsed().as_secs_f64() * 1e3);
        }
    }
    Ok(Timing { train_step_ms: median(train), chunk_ms: median(chunk) })
}

/// Runs `bench/torch_reference.py` (under `$WOG_ROOT`) on the same preset in `dtypes` (comma list of f32, bf16):
/// its JSON line (`train_step_ms` / `infer_ms`, each by dtype).
pub fn torch_reference(model: &Path, batch: i64, steps: usize, dtypes: &str) -> Result<serde_json::Value> {
    let root = std::env::var("WOG_ROOT").unwrap_or_else(|_| ".".into());
    let py = Path::new(&root).join(".venv/bin/python");
    let script = Path::new(&root).join("bench/torch_reference.py");
    let out = std::process::Command::new(&py)
        .arg(&script)
        .args(["--preset", &model.display().to_string(), "--batch", &batch.to_string(), "--steps", &steps.to_string()])
        .args(["--dtypes", dtypes])
        .output()
        .map_err(TrainError::io(&py))?;
    if !out.status.success() {
        return Err(TrainError::Config(format!(
            "{} failed: {}",
            script.display(),
            String::from_utf8_lossy(&out.stderr)
        )));
    }
    let text = String::from_utf8_lossy(&out.stdout);
    let line = text
        .lines()
        .rev()
        .find(|l| l.trim_start().starts_with('{'))
        .ok_or_else(|| TrainError::Config(format!("{}: no JSON line in its output", script.display())))?;
    serde_json::from_str(line).map_err(|e| TrainError::Config(format!("{}: {e}", script.display())))
}
