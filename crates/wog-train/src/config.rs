//! The run configuration (`wog train --config run.toml`). Presets are TOML files under `configs/train/`;
//! a preset may `extends = "other.toml"` (tables merge key by key) and every key can be overridden with
//! `--set section.key=value`. Unknown keys are an error naming the key.

use crate::{Result, TrainError};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use wog_model::{Objective, PolicyConfig};

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainConfig {
    /// Preset name, for logs.
    #[serde(default)]
    pub name: String,
    /// Set by the loader: the preset chain this config came from (informational).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub extends_chain: Vec<String>,
    /// The model preset (a `configs/models/*.toml` path) or an inline table.
    pub model: ModelRef,
    /// Keys merged over the model preset (e.g. `predictor.target = "full-features"`, `future.encoders`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub model_patch: Option<toml::Table>,
    pub objective: Objective,
    pub optim: crate::optim::OptimConfig,
    pub run: RunConfig,
    pub batch: BatchConfig,
    pub data: crate::data::DataConfig,
    #[serde(default)]
    pub ema: Option<EmaConfig>,
}

/// A model preset by path, or inline.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(untagged)]
pub enum ModelRef {
    Path(PathBuf),
    Inline(Box<PolicyConfig>),
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RunConfig {
    /// Optimizer steps.
    pub steps: usize,
    #[serde(default)]
    pub seed: u64,
    /// `cpu`, `cuda`, `cuda:N`, `auto`.
    #[serde(default = "cpu")]
    pub device: String,
    /// Compute dtype: `f32` or `bf16` (f32 master weights either way).
    #[serde(default = "f32")]
    pub dtype: String,
    /// Where checkpoints and metrics go.
    pub out_dir: PathBuf,
    /// Weights to start from (a checkpoint folder or a run's out_dir): stage II starts from stage I.
    #[serde(default)]
    pub init_from: Option<PathBuf>,
    /// Fail before the first step when `init_from` is missing (stage II without stage I).
    #[serde(default)]
    pub require_init: bool,
    #[serde(default = "one")]
    pub log_every: usize,
    /// Steps between checkpoints (0 = only the final one).
    #[serde(default)]
    pub save_every: usize,
    /// Checkpoints kept (the oldest are removed).
    #[serde(default = "three")]
    pub keep_last: usize,
    /// Steps between held-out evaluations (condition cosine per query, losses); 0 = never.
    #[serde(default)]
    pub eval_every: usize,
    #[serde(default = "eight")]
    pub eval_batches: usize,
    /// Intra-op threads for libtorch on CPU (0 = libtorch's default).
    #[serde(default)]
    pub threads: usize,
    /// Stop after this many steps in this process (a deliberate interruption, for resume tests).
    #[serde(default)]
    pub stop_after: Option<usize>,
}

fn cpu() -> String {
    "cpu".into()
}
fn f32() -> String {
    "f32".into()
}
fn one() -> usize {
    1
}
fn three() -> usize {
    3
}
fn eight() -> usize {
    8
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BatchConfig {
    /// Samples per micro-batch.
    pub size: usize,
    /// Micro-batches per optimizer step (global batch = size × accumulation × world size).
    #[serde(default = "one")]
    pub accumulation: usize,
    /// Data-parallel runs: shard the AdamW state across ranks (ZeRO stage 1); checkpoints hold the full state.
    #[serde(default)]
    pub zero1: bool,
    /// Data-parallel runs: gradients are all-reduced in buckets of about this many MB.
    #[serde(default = "bucket_mb")]
    pub bucket_mb: f64,
}

fn bucket_mb() -> f64 {
    25.0
}

/// EMA of every trained parameter (`decay` per optimizer step); checkpoints keep it beside the raw weights
/// (resume continues both) and inference (`load_policy`: serve, act, probe) acts with it.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EmaConfig {
    pub decay: f64,
}

/// Merges `over` into `base` key by key. A table whose enum tag (`kind`, `source`) changes is replaced
/// whole: the keys of the old variant do not belong to the new one.
fn merge(base: &mut toml::Value, over: toml::Value) {
    let tag_changed = |b: &toml::Table, o: &toml::Table| {
        ["kind", "source"].iter().any(|k| matches!((b.get(*k), o.get(*k)), (Some(x), Some(y)) if x != y))
    };
    match (base, over) {
        (toml::Value::Table(b), toml::Value::Table(o)) if tag_changed(b, &o) => *b = o,
        (toml::Value::Table(b), toml::Value::Table(o)) => {
            for (k, v) in o {
                match b.get_mut(&k) {
                    Some(bv) if bv.is_table() && v.is_table() => merge(bv, v),
                    _ => {
                        b.insert(k, v);
                    }
                }
            }
        }
        (b, o) => *b = o,
    }
}

/// Reads a preset file, following `extends` (relative to the file), into one TOML value.
pub fn read_preset(path: &Path) -> Result<toml::Value> {
    read_chain(path, 0)
}

fn read_chain(path: &Path, depth: usize) -> Result<toml::Value> {
    if depth > 8 {
        return Err(TrainError::Config(format!("{}: `extends` nests deeper than 8 (a cycle?)", path.display())));
    }
    // `extends = ["stage1", "encoders/dino-vae"]`: a name without extension means the `.toml` file.
    let with_ext;
    let path = if !path.exists() && path.extension().is_none() {
        with_ext = path.with_extension("toml");
        with_ext.as_path()
    } else {
        path
    };
    let text = std::fs::read_to_string(path).map_err(|e| {
        let known = presets_in(path.parent().unwrap_or(Path::new(".")));
        let hint = if known.is_empty() { String::new() } else { format!(" (presets there: {})", known.join(", ")) };
        TrainError::Config(format!("{}: cannot read preset: {e}{hint}", path.display()))
    })?;
    let mut v: toml::Value =
        toml::from_str(&text).map_err(|e| TrainError::Config(format!("{}: {}", path.display(), e.message())))?;
    let dir = path.parent().unwrap_or(Path::new("."));
    resolve_paths(&mut v, dir);
    if let Some(parents) = v.as_table_mut().and_then(|t| t.remove("extends")) {
        let list: Vec<String> = match parents {
            toml::Value::String(s) => vec![s],
            toml::Value::Array(a) => a.into_iter().filter_map(|x| x.as_str().map(str::to_string)).collect(),
            _ => {
                return Err(TrainError::Config(format!(
                    "{}: `extends` must be a path or a list of paths",
                    path.display()
                )))
            }
        };
        let mut base = toml::Value::Table(Default::default());
        for p in list {
            merge(&mut base, read_chain(&dir.join(p), depth + 1)?);
        }
        merge(&mut base, v);
        return Ok(base);
    }
    Ok(v)
}

/// The preset names (`*.toml` stems) in a folder, sorted; empty when it cannot be read.
fn presets_in(dir: &Path) -> Vec<String> {
    let mut v: Vec<String> = std::fs::read_dir(dir)
        .into_iter()
        .flatten()
        .flatten()
        .filter_map(|e| e.file_name().to_str()?.strip_suffix(".toml").map(str::to_string))
        .collect();
    v.sort();
    v
}

/// Paths in presets are relative to the preset file: `model` (when a string).
fn resolve_paths(v: &mut toml::Value, dir: &Path) {
    if let Some(t) = v.as_table_mut() {
        if let Some(toml::Value::String(m)) = t.get_mut("model") {
            let p = Path::new(m.as_str());
            if p.is_relative() {
                *m = dir.join(p).to_string_lossy().into_owned();
            }
        }
    }
}

/// Parses `a.b.c=value` (value as TOML: numbers, booleans, strings, arrays; bare words are strings).
pub fn apply_override(v: &mut toml::Value, kv: &str) -> Result<()> {
    let (key, raw) = kv
        .split_once('=')
        .ok_or_else(|| TrainError::Config(format!("--set `{kv}`: expected key=value, e.g. optim.lr=3e-4")))?;
    let value: toml::Value = match toml::from_str::<toml::Table>(&format!("x = {raw}")) {
        Ok(mut t) => t.remove("x").expect("parsed"),
        Err(_) => toml::Value::String(raw.to_string()),
    };
    let mut cur = v;
    let parts: Vec<&str> = key.trim().split('.').collect();
    for (i, p) in parts.iter().enumerate() {
        let table = cur
            .as_table_mut()
            .ok_or_else(|| TrainError::Config(format!("--set `{key}`: `{}` is not a table", parts[..i].join("."))))?;
        if i + 1 == parts.len() {
            table.insert((*p).to_string(), value);
            return Ok(());
        }
        cur = table.entry((*p).to_string()).or_insert_with(|| toml::Value::Table(Default::default()));
    }
    Ok(())
}

impl TrainConfig {
    /// Loads a preset (following `extends`) and applies `--set` overrides.
    pub fn load(path: &Path, overrides: &[String]) -> Result<Self> {
        let mut v = read_preset(path)?;
        for o in overrides {
            apply_override(&mut v, o)?;
        }
        Self::from_value(v, &path.display().to_string())
    }

    pub fn from_value(v: toml::Value, origin: &str) -> Result<Self> {
        let text = toml::to_string(&v).map_err(|e| TrainError::Config(format!("{origin}: {e}")))?;
        toml::from_str(&text).map_err(|e| TrainError::Config(format!("{origin}: {}", e.message().trim())))
    }

    /// The model config, resolved (a path is read here, then `model_patch` is merged over it).
    pub fn policy_config(&self) -> Result<PolicyConfig> {
        let mut base = match &self.model {
            ModelRef::Inline(c) => toml::Value::try_from(&**c).map_err(|e| TrainError::Config(e.to_string()))?,
            ModelRef::Path(p) => {
                let text = std::fs::read_to_string(p)
                    .map_err(|e| TrainError::Config(format!("model: {}: cannot read ({e})", p.display())))?;
                toml::from_str(&text).map_err(|e| TrainError::Config(format!("{}: {}", p.display(), e.message())))?
            }
        };
        if let Some(patch) = &self.model_patch {
            merge(&mut base, toml::Value::Table(patch.clone()));
        }
        let text = toml::to_string(&base).map_err(|e| TrainError::Config(e.to_string()))?;
        PolicyConfig::from_toml(&text, "model (after model_patch)").map_err(|e| TrainError::Config(e.to_string()))
    }

    /// The resolved config as TOML, with the model inlined (what a checkpoint stores).
    pub fn resolved_toml(&self) -> Result<String> {
        let mut c = self.clone();
        c.model = ModelRef::Inline(Box::new(self.policy_config()?));
        c.model_patch = None;
        toml::to_string_pretty(&c).map_err(|e| TrainError::Config(e.to_string()))
    }
}
