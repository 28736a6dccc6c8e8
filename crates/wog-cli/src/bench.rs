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
    /// Comma list of f32, bf16, int8 (with a calibrated checkpoint), auto (auto: f32, and bf16 too where this
    /// machine's bf16 matmul is faster).
    pub dtypes: &'a str,
    /// Time one chunk's parts instead (`--steps` calls each), and write them as JSON here when given.
    pub breakdown: bool,
    pub json: Option<&'a Path>,
    /// With `breakdown`: time this trained checkpoint instead of the preset's random weights.
    pub checkpoint: Option<&'a Path>,
}

/// `wog bench --breakdown`: a table of one batch-1 chunk's parts per dtype (and the JSON `{dtype: {part: ms}}`).
fn breakdown(a: &BenchArgs, cfg: &PolicyConfig, dts: &[&str]) -> Result<()> {
    let mut cols = Vec::new();
    for d in dts {
        let kind = kind_of(d);
        let policy = match a.checkpoint {
            Some(ck) => {
                let (p, ck) = wog_policy::trained::load_model(ck, wog_nn::Device::Cpu)?;
                if *d == "int8" {
                    wog_policy::int8::apply(&p, &wog_policy::int8::read(&ck)?)?;
                }
                p
            }
            None if *d == "int8" => anyhow::bail!("--dtypes int8 needs --checkpoint (calibrated by wog quantize)"),
            None => wog_model::Policy::new(cfg, wog_nn::Device::Cpu, 0)?,
        };
        cols.push(wog_train::bench::chunk_breakdown(policy, a.steps, kind)?);
    }
    let mut md = format!(
        "\n### `{}`: one chunk at batch 1, by part (median of {} calls, {} threads)\n\n| part |{}\n|---|{}\n",
        a.model.display(),
        a.steps,
        wog_nn::get_num_threads(),
        dts.iter().map(|d| format!(" {d} (ms) |")).collect::<String>(),
        "---|".repeat(dts.len())
    );
    for (i, (name, _)) in cols[0].iter().enumerate() {
        md += &format!("| {name} |{}\n", cols.iter().map(|c| format!(" {:.3} |", c[i].1)).collect::<String>());
    }
    println!("{md}");
    if let Some(path) = a.json {
        let obj: serde_json::Map<String, serde_json::Value> = dts
            .iter()
            .zip(&cols)
            .map(|(d, c)| (d.to_string(), c.iter().map(|(n, v)| (n.clone(), serde_json::json!(v))).collect()))
            .collect();
        let doc = serde_json::json!({"threads": wog_nn::get_num_threads(), "calls": a.steps, "parts": obj});
        std::fs::write(path, serde_json::to_string_pretty(&doc)?).with_context(|| path.display().to_string())?;
    }
    Ok(())
}

/// The compute kind of a dtype name from [`dtypes`].
fn kind_of(dtype: &str) -> Kind {
    if dtype == "bf16" {
        Kind::BFloat16
    } else {
        Kind::Float
    }
}

/// The dtypes `--dtypes` names, in order, without repeats.
fn dtypes(list: &str) -> Result<Vec<&'static str>> {
    let mut out: Vec<&'static str> = Vec::new();
    for d in list.split(',').map(str::trim).filter(|d| !d.is_empty()) {
        let add: Vec<&'static str> = match d {
            "f32" => vec!["f32"],
            "bf16" => vec!["bf16"],
            "int8" => vec!["int8"],
            "auto" => {
                let c = wog_nn::autocast::resolve_dtype("auto", wog_nn::Device::Cpu)?;
                tracing::info!("{}", c.reason);
                if c.kind == Kind::BFloat16 {
                    vec!["f32", "bf16"]
                } else {
                    vec!["f32"]
                }
            }
            other => anyhow::bail!("--dtypes: `{other}`: expected a comma list of f32, bf16, int8, auto"),
        };
        for a in add {
            if !out.contains(&a) {
                out.push(a);
            }
        }
    }
    anyhow::ensure!(!out.is_empty(), "--dtypes: name at least one of f32, bf16, auto");
    Ok(out)
}

pub fn run(a: BenchArgs) -> Result<()> {
    let cfg = PolicyConfig::from_file(a.model)?;
    let dts = dtypes(a.dtypes)?;
    anyhow::ensure!(a.breakdown || !dts.contains(&"int8"), "--dtypes int8: only with --breakdown --checkpoint");
    if a.breakdown {
        return breakdown(&a, &cfg, &dts);
    }
    let mut ours = Vec::new();
    for d in &dts {
        let kind = kind_of(d);
        ours.push(time_preset(&cfg, a.batch, a.steps, kind)?);
    }
    let torch = if a.torch { Some(torch_reference(a.model, a.batch, a.steps, &dts.join(","))?) } else { None };
    let cols = |what: &str| dts.iter().map(|d| format!(" {what} {d} (ms) |")).collect::<String>();
    let mut md = format!(
        "\n### `{}` (batch {}, {} timed steps, {} threads)\n\n| impl |{}{}\n|---|{}\n",
        a.model.display(),
        a.batch,
        a.steps,
        wog_nn::get_num_threads(),
        cols("train step"),
        cols("chunk inference"),
        "---|".repeat(2 * dts.len())
    );
    let row = |train: Vec<f64>, chunk: Vec<f64>, fmt: &dyn Fn(f64) -> String| {
        train.into_iter().chain(chunk).map(|v| format!(" {} |", fmt(v))).collect::<String>()
    };
    let ms = |v: f64| format!("{v:.1}");
    let (tw, cw): (Vec<f64>, Vec<f64>) = ours.iter().map(|t| (t.train_step_ms, t.chunk_ms)).unzip();
    md += &format!("| wog (tch) |{}\n", row(tw.clone(), cw.clone(), &ms));
    if let Some(t) = &torch {
        let g = |k: &str, d: &str| t[k][d].as_f64().unwrap_or(f64::NAN);
        let tt: Vec<f64> = dts.iter().map(|d| g("train_step_ms", d)).collect();
        let tc: Vec<f64> = dts.iter().map(|d| g("infer_ms", d)).collect();
        md += &format!("| PyTorch reference |{}\n", row(tt.clone(), tc.clone(), &ms));
        let ratio: Vec<f64> = tw.iter().zip(&tt).chain(cw.iter().zip(&tc)).map(|(a, b)| a / b).collect();
        let (rt, rc) = ratio.split_at(dts.len());
        md += &format!("| ratio wog / PyTorch |{}\n", row(rt.to_vec(), rc.to_vec(), &|v| format!("{v:.2}")));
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
