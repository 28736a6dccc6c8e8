//! `LlamaConfig`: the HF `config.json` of Llama-family causal LMs (Llama, Qwen2), both the
//! transformers-4 form (`rope_theta`, `rope_scaling`) and the transformers-5 form
//! (`rope_parameters {rope_theta, rope_type, ..}`).

use crate::error::{config_err, Result};
use serde::{Deserialize, Serialize};
use std::path::Path as FsPath;
use wog_nn::layers::{Activation, Linear, RmsNorm};

/// Which HF architecture the weights follow.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum ModelType {
    /// Llama / Llama-2 / SmolLM2 / Mistral-without-sliding-window: biases only with `attention_bias`.
    #[default]
    Llama,
    /// Qwen2: q/k/v projections always carry biases, o_proj never.
    Qwen2,
}

/// How the rotary frequencies are scaled (HF `rope_type`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "rope_type", rename_all = "lowercase")]
pub enum RopeScaling {
    /// Plain RoPE: inv_freq = theta^(-2i/d).
    Default,
    /// Positions divided by `factor`.
    Linear { factor: f64 },
    /// Llama-3.1 frequency-dependent scaling.
    Llama3 { factor: f64, low_freq_factor: f64, high_freq_factor: f64, original_max_position_embeddings: f64 },
}

/// A resolved Llama-family configuration. Deserialises from HF `config.json` (see [`LlamaConfig::from_json`]);
/// serialises back in the transformers-4 form (top-level `rope_theta`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "RawConfig")]
pub struct LlamaConfig {
    pub model_type: ModelType,
    pub vocab_size: i64,
    pub hidden_size: i64,
    pub intermediate_size: i64,
    pub num_hidden_layers: i64,
    pub num_attention_heads: i64,
    pub num_key_value_heads: i64,
    pub head_dim: i64,
    pub rms_norm_eps: f64,
    pub max_position_embeddings: i64,
    pub tie_word_embeddings: bool,
    pub attention_bias: bool,
    pub mlp_bias: bool,
    pub hidden_act: Activation,
    pub rope_theta: f64,
    pub rope_scaling: RopeScaling,
    pub bos_token_id: Option<i64>,
    pub eos_token_id: Vec<i64>,
}

/// `rope_parameters` of transformers 5 (also the shape of transformers-4 `rope_scaling`).
#[derive(Debug, Deserialize)]
struct RawRope {
    rope_theta: Option<f64>,
    #[serde(alias = "type")]
    rope_type: Option<String>,
    factor: Option<f64>,
    low_freq_factor: Option<f64>,
    high_freq_factor: Option<f64>,
    original_max_position_embeddings: Option<f64>,
}

#[derive(Debug, Deserialize)]
#[serde(untagged)]
enum IdOrIds {
    One(i64),
    Many(Vec<i64>),
}

/// The config.json as written by transformers 4 or 5 (unknown keys ignored).
#[derive(Debug, Deserialize)]
struct RawConfig {
    model_type: Option<String>,
    vocab_size: i64,
    hidden_size: i64,
    intermediate_size: i64,
    num_hidden_layers: i64,
    num_attention_heads: i64,
    num_key_value_heads: Option<i64>,
    head_dim: Option<i64>,
    #[serde(default = "default_eps")]
    rms_norm_eps: f64,
    #[serde(default = "default_max_pos")]
    max_position_embeddings: i64,
    #[serde(default)]
    tie_word_embeddings: bool,
    #[serde(default)]
    attention_bias: bool,
    #[serde(default)]
    mlp_bias: bool,
    hidden_act: Option<String>,
    rope_theta: Option<f64>,
    rope_scaling: Option<RawRope>,
    rope_parameters: Option<RawRope>,
    #[serde(default)]
    use_sliding_window: bool,
    bos_token_id: Option<IdOrIds>,
    eos_token_id: Option<IdOrIds>,
}

fn default_eps() -> f64 {
    1e-6
}
fn default_max_pos() -> i64 {
    2048
}

impl TryFrom<RawConfig> for LlamaConfig {
    type Error = String;

    fn try_from(r: RawConfig) -> std::result::Result<Self, String> {
        let model_type = match r.model_type.as_deref() {
            None | Some("llama") => ModelType::Llama,
            Some("qwen2") => ModelType::Qwen2,
            Some(other) => return Err(format!("unknown model_type `{other}`: expected `llama` or `qwen2`")),
        };
        if r.use_sliding_window {
            return Err("use_sliding_window = true is not supported (only full causal attention)".into());
        }
        let hidden_act = match r.hidden_act.as_deref() {
            None | Some("silu") | Some("swish") => Activation::Silu,
            Some(a) => return Err(format!("hidden_act `{a}` is not supported: expected `silu`")),
        };
        // rope_theta: transformers 4 has it at the top level, transformers 5 inside rope_parameters.
        let nested_theta = r.rope_parameters.as_ref().and_then(|p| p.rope_theta);
        let rope_theta = match (r.rope_theta, nested_theta) {
            (Some(a), Some(b)) if (a - b).abs() > 1e-9 * a.abs() => {
                return Err(format!("rope_theta = {a} disagrees with rope_parameters.rope_theta = {b}"))
            }
            (Some(a), _) => a,
            (None, Some(b)) => b,
            (None, None) if r.rope_parameters.is_some() => {
                return Err("rope_parameters has no rope_theta (refusing to guess 10000)".into())
            }
            (None, None) => {
                // transformers itself defaults LlamaConfig.rope_theta to 10000 when the key is absent (Llama-1 files).
                tracing::warn!("config has neither rope_theta nor rope_parameters: using transformers' default 10000");
                10000.0
            }
        };
        let rope_scaling = match r.rope_parameters.as_ref().or(r.rope_scaling.as_ref()) {
            Some(p) => parse_scaling(p)?,
            None => RopeScaling::Default,
        };
        if r.hidden_size <= 0 || r.num_attention_heads <= 0 || r.num_hidden_layers < 0 || r.vocab_size <= 0 {
            return Err("hidden_size, num_attention_heads and vocab_size must be positive".into());
        }
        let num_key_value_heads = r.num_key_value_heads.unwrap_or(r.num_attention_heads);
        if num_key_value_heads <= 0 || r.num_attention_heads % num_key_value_heads != 0 {
            return Err(format!(
                "num_attention_heads = {} is not a multiple of num_key_value_heads = {num_key_value_heads}",
                r.num_attention_heads
            ));
        }
        let head_dim = r.head_dim.unwrap_or(r.hidden_size / r.num_attention_heads);
        if head_dim <= 0 || head_dim % 2 != 0 {
            return Err(format!("head_dim = {head_dim} must be positive and even for RoPE"));
        }
        let ids = |v: Option<IdOrIds>| match v {
            None => vec![],
            Some(IdOrIds::One(i)) => vec![i],
            Some(IdOrIds::Many(v)) => v,
        };
        Ok(LlamaConfig {
            model_type,
            vocab_size: r.vocab_size,
            hidden_size: r.hidden_size,
            intermediate_size: r.intermediate_size,
            num_hidden_layers: r.num_hidden_layers,
            num_attention_heads: r.num_attention_heads,
            num_key_value_heads,
            head_dim,
            rms_norm_eps: r.rms_norm_eps,
            max_position_embeddings: r.max_position_embeddings,
            tie_word_embeddings: r.tie_word_embeddings,
            attention_bias: r.attention_bias,
            mlp_bias: r.mlp_bias,
            hidden_act,
            rope_theta,
            rope_scaling,
            bos_token_id: ids(r.bos_token_id).first().copied(),
            eos_token_id: ids(r.eos_token_id),
        })
    }
}

fn parse_scaling(p: &RawRope) -> std::result::Result<RopeScaling, String> {
    let need = |v: Option<f64>, name: &str| v.ok_or_else(|| format!("rope scaling is missing `{name}`"));
    match p.rope_type.as_deref() {
        None | Some("default") => Ok(RopeScaling::Default),
        Some("linear") => Ok(RopeScaling::Linear { factor: need(p.factor, "factor")? }),
        Some("llama3") => Ok(RopeScaling::Llama3 {
            factor: need(p.factor, "factor")?,
            low_freq_factor: need(p.low_freq_factor, "low_freq_factor")?,
            high_freq_factor: need(p.high_freq_factor, "high_freq_factor")?,
            original_max_position_embeddings: need(
                p.original_max_position_embeddings,
                "original_max_position_embeddings",
            )?,
        }),
        Some(t) => Err(format!("rope_type `{t}` is not supported: expected default, linear or llama3")),
    }
}

impl LlamaConfig {
    /// Parses a config.json text; `file` names it in errors.
    pub fn from_json(text: &str, file: &str) -> Result<Self> {
        serde_json::from_str(text).map_err(|e| config_err(file, format!("bad config.json: {e}")))
    }

    /// The LM of an OpenVLA / Prismatic `config.json`: its `text_config` object laid over transformers'
    /// `LlamaConfig` defaults (OpenVLA-7B stores only `model_type`, `vocab_size`, `pad_token_id` there and
    /// relies on the Llama-2-7B defaults: 4096 wide, 32 layers, 32 heads, intermediate 11008, eps 1e-6).
    pub fn from_openvla_file(path: impl AsRef<FsPath>) -> Result<Self> {
        let path = path.as_ref();
        let file = path.display().to_string();
        let text = std::fs::read_to_string(path).map_err(|e| config_err(&file, format!("cannot read: {e}")))?;
        let v: serde_json::Value =
            serde_json::from_str(&text).map_err(|e| config_err(&file, format!("bad JSON: {e}")))?;
        let Some(tc) = v.get("text_config").and_then(|t| t.as_object()) else {
            return Err(config_err(&file, "no `text_config` object: expected an OpenVLA / Prismatic config.json"));
        };
        let mut merged: serde_json::Map<String, serde_json::Value> = serde_json::json!({
            "model_type": "llama",
            "vocab_size": 32000,
            "hidden_size": 4096,
            "intermediate_size": 11008,
            "num_hidden_layers": 32,
            "num_attention_heads": 32,
            "rms_norm_eps": 1e-6,
            "max_position_embeddings": 2048,
            "tie_word_embeddings": false,
            "bos_token_id": 1,
            "eos_token_id": 2,
        })
        .as_object()
        .cloned()
        .unwrap_or_default();
        if !tc.contains_key("rope_theta") && !tc.contains_key("rope_parameters") {
            merged.insert("rope_theta".into(), 10000.0.into());
        }
        for (k, val) in tc {
            if !val.is_null() {
                merged.insert(k.clone(), val.clone());
            }
        }
        serde_json::from_value(serde_json::Value::Object(merged))
            .map_err(|e| config_err(&file, format!("bad text_config: {e}")))
    }

    /// Reads and parses a config.json file.
    pub fn from_file(path: impl AsRef<FsPath>) -> Result<Self> {
        let path = path.as_ref();
        let text =
            std::fs::read_to_string(path).map_err(|e| config_err(path.display(), format!("cannot read: {e}")))?;
        Self::from_json(&text, &path.display().to_string())
    }

    /// q/k/v projections carry biases.
    pub fn qkv_bias(&self) -> bool {
        self.attention_bias || self.model_type == ModelType::Qwen2
    }

    /// o_proj carries a bias.
    pub fn o_bias(&self) -> bool {
        self.attention_bias && self.model_type == ModelType::Llama
    }

    /// Parameters of the `model.*` part (embeddings, layers, final norm).
    pub fn num_params_model(&self) -> u64 {
        let (h, i) = (self.hidden_size, self.intermediate_size);
        let q = self.num_attention_heads * self.head_dim;
        let kv = self.num_key_value_heads * self.head_dim;
        let attn = Linear::num_params(h, q, self.qkv_bias())
            + 2 * Linear::num_params(h, kv, self.qkv_bias())
            + Linear::num_params(q, h, self.o_bias());
        let mlp = 2 * Linear::num_params(h, i, self.mlp_bias) + Linear::num_params(i, h, self.mlp_bias);
        let layer = attn + mlp + 2 * RmsNorm::num_params(h);
        (self.vocab_size * h) as u64 + self.num_hidden_layers as u64 * layer + RmsNorm::num_params(h)
    }

    /// Parameters of the whole causal LM (the untied `lm_head` included), computed without allocating.
    pub fn num_params(&self) -> u64 {
        let head = if self.tie_word_embeddings { 0 } else { (self.vocab_size * self.hidden_size) as u64 };
        self.num_params_model() + head
    }

    fn base(model_type: ModelType) -> Self {
        LlamaConfig {
            model_type,
            vocab_size: 0,
            hidden_size: 0,
            intermediate_size: 0,
            num_hidden_layers: 0,
            num_attention_heads: 0,
            num_key_value_heads: 0,
            head_dim: 0,
            rms_norm_eps: 1e-5,
            max_position_embeddings: 2048,
            tie_word_embeddings: false,
            attention_bias: false,
            mlp_bias: false,
            hidden_act: Activation::Silu,
            rope_theta: 10000.0,
            rope_scaling: RopeScaling::Default,
            bos_token_id: None,
            eos_token_id: vec![],
        }
    }

    /// CPU-tiny preset: 2 layers, width 64, 4 heads / 2 kv heads, the byte tokenizer's vocabulary (259).
    pub fn tiny() -> Self {
        LlamaConfig {
            vocab_size: crate::tokenizer::ByteTokenizer::VOCAB_SIZE,
            hidden_size: 64,
            intermediate_size: 176,
            num_hidden_layers: 2,
            num_attention_heads: 4,
            num_key_value_heads: 2,
            head_dim: 16,
            rms_norm_eps: 1e-6,
            max_position_embeddings: 1024,
            tie_word_embeddings: true,
            bos_token_id: Some(crate::tokenizer::ByteTokenizer::BOS),
            eos_token_id: vec![crate::tokenizer::ByteTokenizer::EOS],
            ..Self::base(ModelType::Llama)
        }
    }

    /// Llama-2-7B (`meta-llama/Llama-2-7b-hf`): 6,738,415,616 parameters.
    pub fn llama2_7b() -> Self {
        LlamaConfig {
            vocab_size: 32000,
            hidden_size: 4096,
            intermediate_size: 11008,
            num_hidden_layers: 32,
            num_attention_heads: 32,
            num_key_value_heads: 32,
            head_dim: 128,
            max_position_embeddings: 4096,
            bos_token_id: Some(1),
            eos_token_id: vec![2],
            ..Self::base(ModelType::Llama)
        }
    }

    /// SmolLM2-135M(-Instruct) (`HuggingFaceTB/SmolLM2-135M-Instruct`).
    pub fn smollm2_135m() -> Self {
        LlamaConfig {
            vocab_size: 49152,
            hidden_size: 576,
            intermediate_size: 1536,
            num_hidden_layers: 30,
            num_attention_heads: 9,
            num_key_value_heads: 3,
            head_dim: 64,
            max_position_embeddings: 8192,
            tie_word_embeddings: true,
            rope_theta: 100000.0,
            bos_token_id: Some(1),
            eos_token_id: vec![2],
            ..Self::base(ModelType::Llama)
        }
    }
}
