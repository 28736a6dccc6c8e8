//! `wog params`: per-module parameter counts of a model preset, computed without allocating it.

use anyhow::Result;
use std::path::Path;
use wog_model::PolicyConfig;

fn human(n: u64) -> String {
    match n {
        n if n >= 1_000_000_000 => format!("{:.3}B", n as f64 / 1e9),
        n if n >= 1_000_000 => format!("{:.2}M", n as f64 / 1e6),
        n if n >= 1_000 => format!("{:.1}K", n as f64 / 1e3),
        n => n.to_string(),
    }
}

pub fn run(model: &Path, json: bool) -> Result<()> {
    let cfg = PolicyConfig::from_file(model)?;
    let c = wog_model::params::count_params(&cfg)?;
    let rows: Vec<(String, u64)> = cfg
        .vlm
        .vision
        .iter()
        .zip(&c.vision)
        .map(|(s, n)| (format!("vlm.vision_backbone ({}: {})", s.name, s.arch), *n))
        .chain([
            ("vlm.projector".to_string(), c.projector),
            ("vlm.language_model".to_string(), c.lm),
            ("vlm.cognition_token".to_string(), c.cognition),
            ("vlm.keypoint_tower".to_string(), c.keypoints),
            ("future (projections + Q-Former)".to_string(), c.future),
            ("head (DiT)".to_string(), c.head),
            ("predictor".to_string(), c.predictor),
            ("state_decoder (training only)".to_string(), c.state_decoder),
            ("= trainable policy".to_string(), c.trainable()),
            ("frozen future encoders".to_string(), c.frozen),
            ("OpenVLA-style VLM checkpoint (with LM head)".to_string(), c.openvla_checkpoint()),
        ])
        .collect();
    if json {
        let m: serde_json::Map<String, serde_json::Value> =
            rows.iter().map(|(k, v)| (k.clone(), (*v).into())).collect();
        println!("{}", serde_json::Value::Object(m));
    } else {
        println!("| module ({}) | parameters | |\n|---|---:|---:|", cfg.name);
        for (k, v) in rows {
            println!("| {k} | {v} | {} |", human(v));
        }
    }
    Ok(())
}
