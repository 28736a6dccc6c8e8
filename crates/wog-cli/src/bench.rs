//! `wog bench`: training-step time (forward + backward + AdamW) and 16-step chunk inference latency of a
//! model preset, f32 and bf16, beside the plain-PyTorch reference (`bench/torch_reference.py`) timed in
//! the same run. Prints a markdown table (and appends it to `--out`).

use anyhow::{Context, Result};
use std::path::Path;
use std::time::Instant;
use wog_model::{FutureInput, Objective, Policy, PolicyBatch, PolicyConfig};
use wog_nn::{Device, Kind, Tensor};

pub struct BenchArgs<'a> {
    pub model: &'a Path,
    pub batch: i64,
    pub steps: usize,
    pub torch: bool,
    pub out: Option<&'a Path>,
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.partial_cmp(b).unwrap());
    v[v.len() / 2]
}

fn random_batch(cfg: &PolicyConfig, b: i64) -> PolicyBatch {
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

/// Median ms of one stage-I training step and of one batch-1 chunk inference. `kind` is the compute dtype:
/// f32, or bf16 by libtorch's autocast from the f32 weights, as `run.dtype = "bf16"` trains and as the
/// PyTorch reference runs (`torch.autocast("cpu", dtype=torch.bfloat16)`); backward runs outside autocast.
fn time_ours(cfg: &PolicyConfig, b: i64, steps: usize, kind: Kind) -> Result<(f64, f64)> {
    let policy = Policy::new(cfg, Device::Cpu, 0)?;
    let obj = Objective::stage1();
    policy.apply_objective(&obj);
    let params: Vec<(String, Tensor)> =
        wog_nn::io::named_variables(&policy.vs).into_iter().filter(|(_, t)| t.requires_grad()).collect();
    let ocfg: wog_train::optim::OptimConfig = toml::from_str("lr = 1e-4\nweight_decay = 0.0")?;
    let mut opt = wog_train::optim::AdamW::new(&ocfg, params);
    let batch = random_batch(cfg, b);
    let mut times = Vec::new();
    for i in 0..steps + 2 {
        let t = Instant::now();
        let out = wog_nn::autocast::with_autocast(Device::Cpu, kind, || policy.loss(&batch, &obj))??;
        out.total.backward();
        opt.step(1e-4);
        opt.zero_grad();
        if i >= 2 {
            times.push(t.elapsed().as_secs_f64() * 1e3);
        }
    }
    let img = Tensor::randint(255, [cfg.vlm.image_size, cfg.vlm.image_size, 3], (Kind::Uint8, Device::Cpu));
    let mut inf = Vec::new();
    for i in 0..steps + 2 {
        let t = Instant::now();
        let chunk = wog_nn::autocast::with_autocast(Device::Cpu, kind, || {
            policy.act(&img, "pick up the red block and place it in the bowl")
        })??;
        anyhow::ensure!(
            chunk.isfinite().all().int64_value(&[]) == 1,
            "{kind:?} chunk inference gave a non-finite action"
        );
        if i >= 2 {
            inf.push(t.elapsed().as_secs_f64() * 1e3);
        }
    }
    Ok((median(times), median(inf)))
}

pub fn run(a: BenchArgs) -> Result<()> {
    let cfg = PolicyConfig::from_file(a.model)?;
    let (train32, inf32) = time_ours(&cfg, a.batch, a.steps, Kind::Float)?;
    let bf16 = time_ours(&cfg, a.batch, a.steps, Kind::BFloat16).map_err(|e| e.to_string());
    let torch = if a.torch { Some(run_torch(a.model, a.batch, a.steps)?) } else { None };
    let mut md = format!(
        "\n### `{}` (batch {}, {} timed steps, {} threads)\n\n| impl | train step f32 (ms) | train step bf16 (ms) | chunk inference f32 (ms) | chunk inference bf16 (ms) |\n|---|---|---|---|---|\n",
        a.model.display(),
        a.batch,
        a.steps,
        wog_nn::get_num_threads()
    );
    let (tb, ib) = match &bf16 {
        Ok((t, i)) => (format!("{t:.1}"), format!("{i:.1}")),
        Err(e) => (format!("n/a ({e})"), "n/a".into()),
    };
    md += &format!("| wog (tch) | {train32:.1} | {tb} | {inf32:.1} | {ib} |\n");
    if let Some(t) = &torch {
        let g = |k: &str, d: &str| t[k][d].as_f64().unwrap_or(f64::NAN);
        md += &format!(
            "| PyTorch reference | {:.1} | {:.1} | {:.1} | {:.1} |\n| ratio wog / PyTorch | {:.2} | {} | {:.2} | {} |\n",
            g("train_step_ms", "f32"),
            g("train_step_ms", "bf16"),
            g("infer_ms", "f32"),
            g("infer_ms", "bf16"),
            train32 / g("train_step_ms", "f32"),
            bf16.as_ref().map(|(t, _)| format!("{:.2}", t / g("train_step_ms", "bf16"))).unwrap_or("n/a".into()),
            inf32 / g("infer_ms", "f32"),
            bf16.as_ref().map(|(_, i)| format!("{:.2}", i / g("infer_ms", "bf16"))).unwrap_or("n/a".into()),
        );
    }
    println!("{md}");
    if let Some(out) = a.out {
        use std::io::Write;
        let mut f = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(out)
            .with_context(|| out.display().to_string())?;
        f.write_all(md.as_bytes())?;
    }
    Ok(())
}

fn run_torch(model: &Path, batch: i64, steps: usize) -> Result<serde_json::Value> {
    let root = std::env::var("WOG_ROOT").unwrap_or_else(|_| ".".into());
    let py = Path::new(&root).join(".venv/bin/python");
    let script = Path::new(&root).join("bench/torch_reference.py");
    let out = std::process::Command::new(&py)
        .arg(&script)
        .args(["--preset", &model.display().to_string(), "--batch", &batch.to_string(), "--steps", &steps.to_string()])
        .output()
        .with_context(|| format!("running {} {}", py.display(), script.display()))?;
    if !out.status.success() {
        anyhow::bail!("{} failed: {}", script.display(), String::from_utf8_lossy(&out.stderr));
    }
    let text = String::from_utf8_lossy(&out.stdout);
    let line = text
        .lines()
        .rev()
        .find(|l| l.trim_start().starts_with('{'))
        .context("no JSON line from the PyTorch reference")?;
    Ok(serde_json::from_str(line)?)
}
