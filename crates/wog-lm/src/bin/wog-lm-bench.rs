//! Loader benchmark (not a test): load time, first-forward time, later-forward median and peak RSS of
//! each wog-lm loader on its fixture and on the real SmolLM2-135M-Instruct GGUF.
//!
//!     cargo run --release -p wog-lm --bin wog-lm-bench -- [--out bench/results/lm.md]
//! (or in the dev profile with `--config 'profile.dev.package.wog-lm.opt-level=3'`)
//!
//! Each case runs in a child process of this binary so that its peak RSS (VmHWM) is its own.

use anyhow::{bail, Context, Result};
use std::path::PathBuf;
use std::time::Instant;
use wog_lm::{find_smollm2_gguf, load_gguf, load_hf_dir};
use wog_nn::{Device, Kind, Tensor};

const CASES: [&str; 5] = ["llama_theta", "qwen2_params", "llama3_scaled", "smollm2-gguf-f32", "smollm2-gguf-bf16"];

fn peak_rss_mib() -> f64 {
    let s = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    s.lines()
        .find(|l| l.starts_with("VmHWM:"))
        .and_then(|l| l.split_whitespace().nth(1))
        .and_then(|v| v.parse::<f64>().ok())
        .map(|kb| kb / 1024.0)
        .unwrap_or(f64::NAN)
}

fn ms(t: Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1e3
}

/// Runs one case; prints one markdown row.
fn run_case(case: &str) -> Result<()> {
    let _g = wog_nn::no_grad_guard();
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../fixtures/lm");
    let t0 = Instant::now();
    let (lm, what, seq) = match case {
        "smollm2-gguf-f32" => (load_gguf(find_smollm2_gguf()?, Device::Cpu, Kind::Float)?, "GGUF Q4_1/Q8_0 → f32", 64),
        "smollm2-gguf-bf16" => {
            (load_gguf(find_smollm2_gguf()?, Device::Cpu, Kind::BFloat16)?, "GGUF Q4_1/Q8_0 → bf16", 64)
        }
        name => (load_hf_dir(root.join(name), Device::Cpu, Kind::Float)?, "HF safetensors f32", 16),
    };
    let load = ms(t0);
    let vocab = lm.config.vocab_size;
    let ids = Tensor::arange(seq, (Kind::Int64, Device::Cpu)).remainder(vocab).unsqueeze(0);
    let t1 = Instant::now();
    let _ = lm.lm.forward(&ids, None)?;
    let first = ms(t1);
    let mut later: Vec<f64> = (0..5)
        .map(|_| {
            let t = Instant::now();
            let _ = lm.lm.forward(&ids, None);
            ms(t)
        })
        .collect();
    later.sort_by(|a, b| a.total_cmp(b));
    let t2 = Instant::now();
    let n_new = 16;
    let _ = lm.lm.generate_greedy(&ids, None, n_new, &[])?;
    let tok_s = n_new as f64 / t2.elapsed().as_secs_f64();
    println!(
        "| {case} | {what} | {:.1} M | {load:.0} | 1×{seq} | {first:.1} | {:.1} | {tok_s:.1} | {:.0} |",
        lm.config.num_params() as f64 / 1e6,
        later[2],
        peak_rss_mib()
    );
    Ok(())
}

fn main() -> Result<()> {
    let args: Vec<String> = std::env::args().collect();
    if let Some(i) = args.iter().position(|a| a == "--case") {
        wog_nn::set_num_threads(2);
        return run_case(args.get(i + 1).context("--case needs a name")?);
    }
    let out = args.iter().position(|a| a == "--out").and_then(|i| args.get(i + 1)).cloned();
    let exe = std::env::current_exe()?;
    let mut rows = vec![];
    for case in CASES {
        let o = std::process::Command::new(&exe).args(["--case", case]).output()?;
        if !o.status.success() {
            bail!("case {case} failed: {}", String::from_utf8_lossy(&o.stderr).trim());
        }
        let row = String::from_utf8_lossy(&o.stdout).trim().to_string();
        println!("{row}");
        rows.push(row);
    }
    let table = format!(
        "| case | format | params | load ms | input | first forward ms | later forward ms (median of 5) | greedy tok/s (KV cache) | peak RSS MiB |\n|---|---|---|---|---|---|---|---|---|\n{}\n",
        rows.join("\n")
    );
    if let Some(path) = out {
        let md = format!(
            "# wog-lm loaders\n\nCommand: `cargo run --release -p wog-lm --bin wog-lm-bench -- --out bench/results/lm.md`\n\
             Machine: 2-core CPU, no GPU (libtorch 2.13, 2 intra-op threads). Date: 2026-12-13.\n\
             Each case runs in its own process; peak RSS is that process's VmHWM (libtorch included).\n\n{table}"
        );
        std::fs::write(&path, md).with_context(|| format!("writing {path}"))?;
    }
    Ok(())
}
