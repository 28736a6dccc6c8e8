//! Hugging Face `Dinov2Model` and `Dinov2WithRegistersModel` under their stored tensor names:
//! `embeddings.{cls_token, mask_token, register_tokens, position_embeddings, patch_embeddings.projection}`,
//! `encoder.layer.N.{norm1, attention.attention.{query,key,value}, attention.output.dense, layer_scale1.lambda1,
//! norm2, mlp.fc1, mlp.fc2 | mlp.weights_in, mlp.weights_out, layer_scale2.lambda1}`, `layernorm`.

use crate::checkpoint::{self, sub, Pretrained};
use crate::common::{self, FeatureLayer, LayerScale, SelfAttention, VitOutput};
use crate::{input_err, Result, VisionEncoder, VisionError};
use serde::{Deserialize, Serialize};
use std::path::Path as FsPath;
use wog_nn::conv::Conv2d;
use wog_nn::layers::{Activation, LayerNorm, Linear, Mlp};
use wog_nn::{Device, Init, Path, Tensor};

/// Mirrors HF `Dinov2Config` / `Dinov2WithRegistersConfig` (config.json); defaults are HF's.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct Dinov2Config {
    /// "dinov2" or "dinov2_with_registers" (the latter interpolates with antialiasing, as HF does).
    pub model_type: String,
    pub hidden_size: i64,
    pub num_hidden_layers: i64,
    pub num_attention_heads: i64,
    pub mlp_ratio: f64,
    pub hidden_act: Activation,
    pub layer_norm_eps: f64,
    pub image_size: i64,
    pub patch_size: i64,
    pub num_channels: i64,
    pub qkv_bias: bool,
    pub layerscale_value: f64,
    pub use_swiglu_ffn: bool,
    pub use_mask_token: bool,
    /// Register tokens (0 for plain DINOv2; HF's registers config defaults to 4).
    pub num_register_tokens: i64,
}

impl Default for Dinov2Config {
    fn default() -> Self {
        Self {
            model_type: "dinov2".into(),
            hidden_size: 768,
            num_hidden_layers: 12,
            num_attention_heads: 12,
            mlp_ratio: 4.0,
            hidden_act: Activation::Gelu,
            layer_norm_eps: 1e-6,
            image_size: 224,
            patch_size: 14,
            num_channels: 3,
            qkv_bias: true,
            layerscale_value: 1.0,
            use_swiglu_ffn: false,
            use_mask_token: true,
            num_register_tokens: 0,
        }
    }
}

impl Dinov2Config {
    fn sized(hidden: i64, layers: i64, heads: i64, registers: i64) -> Self {
        Self {
            model_type: if registers > 0 { "dinov2_with_registers" } else { "dinov2" }.into(),
            hidden_size: hidden,
            num_hidden_layers: layers,
            num_attention_heads: heads,
            image_size: 518,
            num_register_tokens: registers,
            ..Self::default()
        }
    }
    /// DINOv2 ViT-S/14 (facebook/dinov2-small, 22M).
    pub fn vit_s14() -> Self {
        Self::sized(384, 12, 6, 0)
    }
    /// DINOv2 ViT-B/14 (86M).
    pub fn vit_b14() -> Self {
        Self::sized(768, 12, 12, 0)
    }
    /// DINOv2 ViT-L/14 (304M).
    pub fn vit_l14() -> Self {
        Self::sized(1024, 24, 16, 0)
    }
    /// DINOv2 ViT-L/14 with 4 registers (facebook/dinov2-with-registers-large; the paper's DINO tower, 304M).
    pub fn vit_l14_reg4() -> Self {
        Self::sized(1024, 24, 16, 4)
    }
    /// DINOv2 ViT-g/14 (SwiGLU FFN, 1.1B).
    pub fn vit_g14() -> Self {
        Self { use_swiglu_ffn: true, ..Self::sized(1536, 40, 24, 0) }
    }
    /// CPU-test size: 32 wide, 2 layers, patch 8 on 32 px.
    pub fn tiny() -> Self {
        Self {
            hidden_size: 32,
            num_hidden_layers: 2,
            num_attention_heads: 2,
            image_size: 32,
            patch_size: 8,
            layerscale_value: 0.5,
            ..Self::default()
        }
    }
    /// [`Dinov2Config::tiny`] with 2 register tokens.
    pub fn tiny_reg() -> Self {
        Self { model_type: "dinov2_with_registers".into(), num_register_tokens: 2, ..Self::tiny() }
    }

    /// Reads an HF config.json (`model_type` "dinov2" or "dinov2_with_registers").
    pub fn from_json_file(path: impl AsRef<FsPath>) -> Result<Self> {
        let path = path.as_ref();
        let mut v = checkpoint::read_json_value(path)?;
        let mt = v.get("model_type").and_then(|m| m.as_str()).unwrap_or("dinov2").to_string();
        if mt != "dinov2" && mt != "dinov2_with_registers" {
            return Err(checkpoint::file_err(
                path,
                format!("model_type `{mt}`: expected dinov2 or dinov2_with_registers"),
            ));
        }
        if mt == "dinov2_with_registers" && v.get("num_register_tokens").is_none() {
            v["num_register_tokens"] = 4.into();
        }
        let cfg: Self =
            serde_json::from_value(v).map_err(|e| checkpoint::file_err(path, format!("bad config: {e}")))?;
        cfg.validate().map_err(|e| checkpoint::file_err(path, e))?;
        Ok(cfg)
    }

    fn validate(&self) -> std::result::Result<(), String> {
        if self.hidden_size <= 0 || self.num_attention_heads <= 0 || self.hidden_size % self.num_attention_heads != 0 {
            return Err(format!(
                "hidden_size {} must be a positive multiple of num_attention_heads {}",
                self.hidden_size, self.num_attention_heads
            ));
        }
        if self.patch_size <= 0 || self.image_size < self.patch_size || self.num_hidden_layers < 1 {
            return Err(format!(
                "need patch_size > 0, image_size ≥ patch_size and ≥ 1 layer (got patch {}, image {}, layers {})",
                self.patch_size, self.image_size, self.num_hidden_layers
            ));
        }
        Ok(())
    }

    /// Registers variant: has `register_tokens`, always a `mask_token`, antialiased interpolation.
    pub fn with_registers(&self) -> bool {
        self.model_type == "dinov2_with_registers" || self.num_register_tokens > 0
    }

    fn has_mask_token(&self) -> bool {
        self.use_mask_token || self.with_registers()
    }

    /// Patches of the stored position grid.
    pub fn num_positions(&self) -> i64 {
        (self.image_size / self.patch_size).pow(2)
    }

    /// Hidden width of the feed-forward (HF: int(hidden * mlp_ratio); SwiGLU keeps 2/3 rounded up to 8).
    pub fn ffn_hidden(&self) -> i64 {
        let h = (self.hidden_size as f64 * self.mlp_ratio) as i64;
        if self.use_swiglu_ffn {
            ((h * 2 / 3) + 7) / 8 * 8
        } else {
            h
        }
    }

    /// Parameter count, computed from the config alone (no allocation).
    pub fn num_params(&self) -> u64 {
        let d = self.hidden_size;
        let p = self.patch_size;
        let mut n = (self.num_channels * p * p * d + d) as u64; // patch projection
                                                                // cls token + position embeddings (patches + cls) + register tokens
        n += d as u64 * (1 + (self.num_positions() + 1) as u64 + self.num_register_tokens as u64);
        if self.has_mask_token() {
            n += d as u64;
        }
        let h = self.ffn_hidden();
        let ffn = if self.use_swiglu_ffn {
            Linear::num_params(d, 2 * h, true) + Linear::num_params(h, d, true)
        } else {
            Linear::num_params(d, h, true) + Linear::num_params(h, d, true)
        };
        let layer = 2 * LayerNorm::num_params(d) + SelfAttention::num_params(d, self.qkv_bias) + 2 * d as u64 + ffn;
        n + self.num_hidden_layers as u64 * layer + LayerNorm::num_params(d)
    }
}

#[derive(Debug)]
enum Ffn {
    /// `mlp.fc1` [h, d], the activation, `mlp.fc2` [d, h].
    Mlp(Mlp),
    /// `weights_in` [2h, d] (first half gated through SiLU, second half linear), `weights_out` [d, h].
    SwiGlu { w_in: Linear, w_out: Linear },
}

impl Ffn {
    fn forward(&self, x: &Tensor) -> Tensor {
        match self {
            Ffn::Mlp(mlp) => mlp.forward(x),
            Ffn::SwiGlu { w_in, w_out } => {
                let h = w_in.forward(x);
                let half = h.size()[h.dim() - 1] / 2;
                w_out.forward(&(h.narrow(-1, 0, half).silu() * h.narrow(-1, half, half)))
            }
        }
    }
}

#[derive(Debug)]
struct Layer {
    norm1: LayerNorm,
    attn: SelfAttention,
    ls1: LayerScale,
    norm2: LayerNorm,
    ffn: Ffn,
    ls2: LayerScale,
}

impl Layer {
    fn new(vs: &Path, cfg: &Dinov2Config) -> Self {
        let d = cfg.hidden_size;
        let eps = cfg.layer_norm_eps;
        let names = ["attention.attention.query", "attention.attention.key", "attention.attention.value"];
        let ffn = if cfg.use_swiglu_ffn {
            let h = cfg.ffn_hidden();
            Ffn::SwiGlu {
                w_in: Linear::new(sub(vs, "mlp.weights_in"), d, 2 * h, true),
                w_out: Linear::new(sub(vs, "mlp.weights_out"), h, d, true),
            }
        } else {
            let h = cfg.ffn_hidden();
            Ffn::Mlp(Mlp::named(sub(vs, "mlp"), "fc1", "fc2", d, h, d, cfg.hidden_act))
        };
        Self {
            norm1: LayerNorm::new(vs / "norm1", d, eps),
            attn: SelfAttention::new(
                vs,
                [names[0], names[1], names[2], "attention.output.dense"],
                d,
                cfg.num_attention_heads,
                cfg.qkv_bias,
            ),
            ls1: LayerScale::new(&(vs / "layer_scale1"), "lambda1", d, cfg.layerscale_value),
            norm2: LayerNorm::new(vs / "norm2", d, eps),
            ffn,
            ls2: LayerScale::new(&(vs / "layer_scale2"), "lambda1", d, cfg.layerscale_value),
        }
    }

    /// [b, n, d] -> [b, n, d]
    fn forward(&self, x: &Tensor) -> Tensor {
        let x = x + self.ls1.forward(&self.attn.forward(&self.norm1.forward(x)));
        &x + self.ls2.forward(&self.ffn.forward(&self.norm2.forward(&x)))
    }
}

/// HF `Dinov2Model` / `Dinov2WithRegistersModel` (no pooling head; pooled = first token of `Last`).
#[derive(Debug)]
pub struct Dinov2Model {
    pub cfg: Dinov2Config,
    cls_token: Tensor,
    /// Kept so checkpoints load completely; unused at inference.
    #[allow(dead_code)]
    mask_token: Option<Tensor>,
    register_tokens: Option<Tensor>,
    position_embeddings: Tensor,
    patch: Conv2d,
    layers: Vec<Layer>,
    layernorm: LayerNorm,
    /// Hidden state that [`VisionEncoder::encode`] returns (default: [`FeatureLayer::Last`]).
    pub feature_layer: FeatureLayer,
    pub image_mean: [f64; 3],
    pub image_std: [f64; 3],
}

impl Dinov2Model {
    /// Allocates the model under `vs` with the HF parameter names.
    pub fn new(vs: Path, cfg: &Dinov2Config) -> Result<Self> {
        cfg.validate().map_err(VisionError::Config)?;
        let d = cfg.hidden_size;
        let emb = &vs / "embeddings";
        let std = Init::Randn { mean: 0.0, stdev: 0.02 };
        let cls_token = emb.var("cls_token", &[1, 1, d], std);
        let mask_token = cfg.has_mask_token().then(|| emb.var("mask_token", &[1, d], Init::Const(0.0)));
        let register_tokens = (cfg.num_register_tokens > 0)
            .then(|| emb.var("register_tokens", &[1, cfg.num_register_tokens, d], Init::Const(0.0)));
        let position_embeddings = emb.var("position_embeddings", &[1, cfg.num_positions() + 1, d], std);
        let patch = Conv2d::patchify(sub(&emb, "patch_embeddings.projection"), cfg.num_channels, d, cfg.patch_size);
        let enc = &vs / "encoder" / "layer";
        let layers = (0..cfg.num_hidden_layers).map(|i| Layer::new(&(&enc / i), cfg)).collect();
        let layernorm = LayerNorm::new(&vs / "layernorm", d, cfg.layer_norm_eps);
        Ok(Self {
            cfg: cfg.clone(),
            cls_token,
            mask_token,
            register_tokens,
            position_embeddings,
            patch,
            layers,
            layernorm,
            feature_layer: FeatureLayer::Last,
            image_mean: common::IMAGENET_MEAN,
            image_std: common::IMAGENET_STD,
        })
    }

    /// Loads an HF checkpoint: a folder with config.json + model.safetensors, or the safetensors file.
    pub fn from_pretrained(dir_or_file: impl AsRef<FsPath>, device: Device) -> Result<Pretrained<Self>> {
        let paths = checkpoint::resolve(dir_or_file)?;
        let cfg = Dinov2Config::from_json_file(&paths.config)?;
        let files = checkpoint::open_all(&paths.weights)?;
        // HF `Dinov2Model` checkpoints have no prefix; task heads (`Dinov2ForImageClassification`) use `dinov2.`.
        let prefix = ["", "dinov2.", "dinov2_with_registers.", "backbone."]
            .into_iter()
            .find(|p| checkpoint::has(&files, &format!("{p}embeddings.cls_token")))
            .unwrap_or("");
        checkpoint::build_and_load(device, &files, prefix, |vs| Self::new(vs, &cfg))
    }

    /// Sets the hidden state [`VisionEncoder::encode`] returns.
    pub fn with_feature_layer(mut self, layer: FeatureLayer) -> Self {
        self.feature_layer = layer;
        self
    }

    /// Class + register tokens before the patches.
    pub fn num_prefix(&self) -> i64 {
        1 + self.cfg.num_register_tokens
    }

    /// Position embeddings for an input of `h`×`w` pixels, interpolated as HF does.
    /// -> [1, 1 + patches, dim]
    fn positions(&self, num_patches: i64, h: i64, w: i64) -> Tensor {
        let n_pos = self.position_embeddings.size()[1] - 1;
        if num_patches == n_pos && h == w {
            return self.position_embeddings.shallow_clone();
        }
        let cls = self.position_embeddings.narrow(1, 0, 1);
        let grid = self.position_embeddings.narrow(1, 1, n_pos);
        let p = self.cfg.patch_size;
        let grid = common::resample_grid(&grid, h / p, w / p, self.cfg.with_registers());
        Tensor::cat(&[cls, grid], 1)
    }

    /// HF `Dinov2Embeddings`: `pixel_values` [b, C, H, W] (already normalised) -> [b, 1 + R + patches, dim]
    pub fn embed(&self, pixel_values: &Tensor) -> Result<Tensor> {
        let p = self.cfg.patch_size;
        common::check_image("pixel_values", pixel_values, self.cfg.num_channels, p)?;
        let (b, _, h, w) = pixel_values.size4().expect("checked");
        let x = self.patch.forward(&pixel_values.to_kind(self.patch.weight.kind()));
        let x = x.flatten(2, -1).transpose(1, 2);
        let n = x.size()[1];
        let x = Tensor::cat(&[self.cls_token.expand([b, 1, -1], false), x], 1);
        let x = &x + self.positions(n, h, w).to_kind(x.kind());
        Ok(match &self.register_tokens {
            Some(r) => {
                let tail = x.narrow(1, 1, n);
                Tensor::cat(&[x.narrow(1, 0, 1), r.expand([b, -1, -1], false).to_kind(x.kind()), tail], 1)
            }
            None => x,
        })
    }

    /// Runs the blocks up to `layer`. `pixel_values`: [b, C, H, W] normalised -> tokens [b, 1 + R + patches, dim]
    pub fn forward(&self, pixel_values: &Tensor, layer: FeatureLayer) -> Result<VitOutput> {
        let (last, norm) = layer.resolve(self.layers.len()).ok_or_else(|| {
            input_err("feature layer", format!("{layer:?} is out of range for {} layers", self.layers.len()))
        })?;
        let mut x = self.embed(pixel_values)?;
        for l in &self.layers[..=last] {
            x = l.forward(&x);
        }
        if norm {
            x = self.layernorm.forward(&x);
        }
        let s = pixel_values.size();
        let p = self.cfg.patch_size;
        Ok(VitOutput { tokens: x, num_prefix: self.num_prefix(), grid: (s[2] / p, s[3] / p) })
    }
}

impl VisionEncoder for Dinov2Model {
    fn encode(&self, pixels01: &Tensor) -> Tensor {
        let x = common::normalize(pixels01, &self.image_mean, &self.image_std);
        match self.forward(&x, self.feature_layer) {
            Ok(out) => out.patch_tokens(),
            Err(e) => panic!("{e}"),
        }
    }
    fn dim(&self) -> i64 {
        self.cfg.hidden_size
    }
    fn num_tokens(&self, h: i64, w: i64) -> i64 {
        (h / self.cfg.patch_size) * (w / self.cfg.patch_size)
    }
    fn name(&self) -> &str {
        if self.cfg.with_registers() {
            "dinov2_with_registers"
        } else {
            "dinov2"
        }
    }
    fn validate(&self, pixels01: &Tensor) -> Result<()> {
        common::check_image("pixels01", pixels01, 3, self.cfg.patch_size)
    }
    fn linears(&self) -> Vec<(String, &Linear)> {
        let mut out = Vec::new();
        for (i, l) in self.layers.iter().enumerate() {
            let a = &l.attn;
            for (n, lin) in [("query", &a.q), ("key", &a.k), ("value", &a.v), ("output", &a.o)] {
                out.push((format!("layer.{i}.attention.{n}"), lin));
            }
            let (n1, n2, l1, l2) = match &l.ffn {
                Ffn::Mlp(mlp) => ("mlp.fc1", "mlp.fc2", &mlp.fc1, &mlp.fc2),
                Ffn::SwiGlu { w_in, w_out } => ("mlp.weights_in", "mlp.weights_out", w_in, w_out),
            };
            out.push((format!("layer.{i}.{n1}"), l1));
            out.push((format!("layer.{i}.{n2}"), l2));
        }
        out
    }
    fn fuse_qkv(&self) -> wog_nn::Result<usize> {
        let mut n = 0;
        for l in &self.layers {
            n += l.attn.fuse_qkv()? as usize;
        }
        Ok(n)
    }
}
