//! `wog bench`: prints (and appends to `--out`) a markdown table of `wog_train::bench`'s training-step and chunk
//! times for a model preset, f32 and bf16, beside the plain-PyTorch reference timed in the same run.

use anyhow::{Context, Result};
use std::path::Path;
use wog_model::PolicyConfig;
use wog_nn::Kind;
use wog_train::bench::{time_preset, torch_reference};

pub struct BenchArgs<'a> {
    pub model: &'a Path,
    pub batch: i64,
    pub steps: usize,
    pub torch: bool,
    pub out: Option<&'a Path>,
}

pub fn run(a: BenchArgs) -> Result<()> {
    let cfg = PolicyConfig::from_file(a.model)?;
    let f32_ = time_preset(&cfg, a.batch, a.steps, Kind::Float)?;
    let (train32, inf32) = (f32_.train_step_ms, f32_.chunk_ms);
    let bf16 = time_preset(&cfg, a.batch, a.steps, Kind::BFloat16).map(|t| (t.train_step_ms, t.chunk_ms));
    let torch = if a.torch { Some(torch_reference(a.model, a.batch, a.steps)?) } else { None };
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
