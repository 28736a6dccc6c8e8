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
    let c = cfg.vlm.cameras;
    PolicyBatch {
        images: if c == 1 { Tensor::rand([b, 3, s, s], opts) } else { Tensor::rand([b, c, 3, s, s], opts) },
        vision_features: None,
        state: None,
        state_target: None,
        instructions: (0..b).map(|i| format!("pick up the red block number {i} and place it in the bowl")).collect(),
        actions: Tensor::randn([b, cfg.head.horizon, cfg.head.action_dim], opts).clamp(-1.0, 1.0),
        action_mask: Tensor::ones([b, cfg.head.horizon], opts),
        has_actions: Tensor::ones([b], opts),
        future: Some(FutureInput::Frames(Tensor::rand([b, f, 3, s, s], opts))),
    }
}

/// The observation every chunk timing acts on: a fixed s×s pattern image (and, for a model of two cameras, the same
/// pattern mirrored as the wrist image) and one instruction.
fn bench_observation(s: usize, cameras: i64) -> Result<Observation> {
    let pixels: Vec<u8> = (0..s * s * 3).map(|i| (i * 37 % 251) as u8).collect();
    let wrist = (cameras > 1).then(|| ImageU8::new(s, s, pixels.iter().rev().copied().collect()));
    let image = ImageU8::new(s, s, pixels).map_err(TrainError::Config)?;
    let mut obs = Observation::new(image, "pick up the red block and place it in the bowl");
    obs.wrist_image = wrist.transpose().map_err(TrainError::Config)?;
    Ok(obs)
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
    let obs = bench_observation(cfg.vlm.image_size as usize, cfg.vlm.cameras)?;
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

/// One chunk at batch 1 split into its parts, each timed on its own (median ms over `reps` calls after 2
/// warm-ups, under `kind`'s autocast and no_grad), in the order the chunk runs them: the image conversion, the
/// vision tower, projector + LM, the condition embedding, the DiT's per-chunk plan, each Euler step; then the same
/// ten steps through the training path's `velocity` (what the plan saves), and last the whole chunk through
/// [`TrainedPolicy::act`] (what a server calls: all of the above but the training-path row, plus un-normalising).
/// `policy`: a preset's random policy (`Policy::new`) or a trained one (`wog_policy::trained::load_model`).
pub fn chunk_breakdown(policy: Policy, reps: usize, kind: Kind) -> Result<Vec<(String, f64)>> {
    let cfg = policy.cfg.clone();
    let s = cfg.vlm.image_size as i64;
    let obs = bench_observation(s as usize, cfg.vlm.cameras)?;
    let instruction = obs.prompt.clone();
    let steps = cfg.head.sample_steps.max(1);
    let trained = TrainedPolicy::from_policy(policy, None).with_compute(kind);
    let u8_image = trained.images(std::slice::from_ref(&obs))?;
    let mut times: Vec<Vec<f64>> = vec![Vec::new(); 9 + steps];
    // Each rep times the parts, then the whole chunk, so both see the same machine state.
    for rep in 0..reps + 2 {
        let mut lap = Vec::with_capacity(9 + steps);
        {
            let policy = trained.model();
            let _g = wog_nn::no_grad_guard();
            let mut clock = Instant::now();
            let mut mark = |lap: &mut Vec<f64>| {
                lap.push(clock.elapsed().as_secs_f64() * 1e3);
                clock = Instant::now();
            };
            wog_nn::autocast::with_autocast(Device::Cpu, kind, || -> Result<()> {
                let images = policy.prepare_images(&u8_image)?;
                mark(&mut lap);
                let feats = policy.vlm.vision_features(&images)?;
                mark(&mut lap);
                let last_k = cfg.predictor.last_k;
                let out =
                    policy.vlm.forward_features(&feats, Some(&images), std::slice::from_ref(&instruction), last_k)?;
                mark(&mut lap);
                let cond = policy.conditions(&out, None, None);
                mark(&mut lap);
                let plan = policy.head.plan(&cond, steps);
                mark(&mut lap);
                let mut x = policy.chunk_noise(&[0]);
                for i in 0..steps {
                    x = policy.head.plan_step(&plan, &x, i);
                    mark(&mut lap);
                }
                // Reading the result back makes every timed op finish (a no-op on the CPU: ops are synchronous).
                let _ = x.sum(Kind::Float).double_value(&[]);
                mark(&mut lap);
                // The same integration through the training path's velocity (no plan), for what the plan saves.
                let mut x = policy.chunk_noise(&[0]);
                let dt = 1.0 / steps as f64;
                for i in 0..steps {
                    let tau = Tensor::full([1], i as f64 * dt, (Kind::Float, Device::Cpu));
                    x = &x + policy.head.velocity(&x.to_kind(cond.kind()), &tau, &cond).to_kind(Kind::Float) * dt;
                }
                let _ = x.sum(Kind::Float).double_value(&[]);
                mark(&mut lap);
                // What acting integrates with: the native head (f32 on the CPU), else the planned sampler.
                let x = policy.sample(&cond, &policy.chunk_noise(&[0]))?;
                let _ = x.sum(Kind::Float).double_value(&[]);
                mark(&mut lap);
                Ok(())
            })??;
        }
        let t = Instant::now();
        trained.act(&obs)?;
        lap.push(t.elapsed().as_secs_f64() * 1e3);
        if rep >= 2 {
            for (t, v) in times.iter_mut().zip(lap) {
                t.push(v);
            }
        }
    }
    let mut names: Vec<String> =
        ["image u8 -> f32", "vision tower", "projector + LM", "condition embedding", "DiT plan (once a chunk)"]
            .into_iter()
            .map(String::from)
            .collect();
    names.extend((0..steps).map(|i| format!("DiT Euler step {}", i + 1)));
    names.extend(["read back".to_string(), format!("DiT, {steps} steps without the plan (training path)")]);
    names.push(format!(
        "DiT, {steps} steps as acting integrates ({})",
        if trained.model().has_native_head() && kind == Kind::Float { "native, plan included" } else { "planned" }
    ));
    names.push("whole chunk (TrainedPolicy::act)".into());
    Ok(names.into_iter().zip(times.into_iter().map(median)).collect())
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
