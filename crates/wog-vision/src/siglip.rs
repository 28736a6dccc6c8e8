//! Hugging Face `SiglipVisionModel` under its stored names: `embeddings.{patch_embedding, position_embedding}`,
//! `encoder.layers.N.{layer_norm1, self_attn.{q,k,v,out}_proj, layer_norm2, mlp.fc1, mlp.fc2}`, `post_layernorm`,
//! and the optional pooling `head.*`. transformers 5 stores these bare; transformers 4 (and `SiglipModel`
//! files) put them under `vision_model.`: the loader reads the file to tell.

use crate::checkpoint::{self, sub, Pretrained};
use crate::common::{self, FeatureLayer, VitOutput};
use crate::{input_err, Result, VisionEncoder, VisionError};
use serde::{Deserialize, Serialize};
use std::path::Path as FsPath;
use wog_nn::attention::{Attention, AttnConfig, AttnNames};
use wog_nn::conv::Conv2d;
use wog_nn::layers::{Activation, LayerNorm, Linear, Mlp};
use wog_nn::{Device, Init, Path, Tensor};

/// Mirrors HF `SiglipVisionConfig` (config.json); defaults are HF's.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct SiglipVisionConfig {
    pub hidden_size: i64,
    pub intermediate_size: i64,
    pub num_hidden_layers: i64,
    pub num_attention_heads: i64,
    pub num_channels: i64,
    pub image_size: i64,
    pub patch_size: i64,
    pub hidden_act: Activation,
    pub layer_norm_eps: f64,
    /// Multihead-attention pooling head present.
    pub vision_use_head: bool,
}

impl Default for SiglipVisionConfig {
    fn default() -> Self {
        Self {
            hidden_size: 768,
            intermediate_size: 3072,
            num_hidden_layers: 12,
            num_attention_heads: 12,
            num_channels: 3,
            image_size: 224,
            patch_size: 16,
            hidden_act: Activation::GeluTanh,
            layer_norm_eps: 1e-6,
            vision_use_head: true,
        }
    }
}

impl SiglipVisionConfig {
    /// SigLIP So400m/14 at 224 px (google/siglip-so400m-patch14-224; the paper's SigLIP tower, ≈400M without head).
    pub fn so400m_patch14_224() -> Self {
        Self {
            hidden_size: 1152,
            intermediate_size: 4304,
            num_hidden_layers: 27,
            num_attention_heads: 16,
            patch_size: 14,
            image_size: 224,
            ..Self::default()
        }
    }
    /// SigLIP B/16 at 224 px (google/siglip-base-patch16-224).
    pub fn base_patch16_224() -> Self {
        Self::default()
    }
    /// CPU-test size: 32 wide, 2 layers, patch 8 on 32 px, no head.
    pub fn tiny() -> Self {
        Self {
            hidden_size: 32,
            intermediate_size: 64,
            num_hidden_layers: 2,
            num_attention_heads: 2,
            image_size: 32,
            patch_size: 8,
            vision_use_head: false,
            ..Self::default()
        }
    }

    /// Reads a config.json: a `SiglipVisionConfig` or a `SiglipConfig` (its `vision_config`).
    pub fn from_json_file(path: impl AsRef<FsPath>) -> Result<Self> {
        let path = path.as_ref();
        let mut v = checkpoint::read_json_value(path)?;
        if let Some(vc) = v.get("vision_config") {
            v = vc.clone();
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

    pub fn num_positions(&self) -> i64 {
        (self.image_size / self.patch_size).pow(2)
    }

    /// Parameter count from the config alone (head included when `vision_use_head`).
    pub fn num_params(&self) -> u64 {
        let d = self.hidden_size;
        let p = self.patch_size;
        let mlp = Mlp::num_params(d, self.intermediate_size, d);
        let attn = AttnConfig::self_attn(d, self.num_attention_heads).num_params();
        let layer = 2 * LayerNorm::num_params(d) + attn + mlp;
        let mut n = (self.num_channels * p * p * d + d) as u64 + (self.num_positions() * d) as u64;
        n += self.num_hidden_layers as u64 * layer + LayerNorm::num_params(d);
        if self.vision_use_head {
            n += d as u64 + 3 * (d * d + d) as u64 + Linear::num_params(d, d, true) + LayerNorm::num_params(d) + mlp;
        }
        n
    }
}

#[derive(Debug)]
struct Layer {
    ln1: LayerNorm,
    attn: Attention,
    ln2: LayerNorm,
    mlp: Mlp,
}

/// `head.*`: a learned probe attends over the tokens (torch `nn.MultiheadAttention`), then LN + MLP residual.
#[derive(Debug)]
struct PoolingHead {
    probe: Tensor,
    in_proj_weight: Tensor,
    in_proj_bias: Tensor,
    out_proj: Linear,
    layernorm: LayerNorm,
    mlp: Mlp,
    heads: i64,
}

impl PoolingHead {
    /// [b, n, d] -> [b, d]
    fn forward(&self, x: &Tensor) -> Tensor {
        let (b, n, d) = x.size3().expect("[b, n, d]");
        let hd = d / self.heads;
        let k = x.kind();
        let w = self.in_proj_weight.to_kind(k);
        let bias = self.in_proj_bias.to_kind(k);
        let q = self.probe.to_kind(k).expand([b, 1, d], false).linear(&w.narrow(0, 0, d), Some(bias.narrow(0, 0, d)));
        let kk = x.linear(&w.narrow(0, d, d), Some(bias.narrow(0, d, d)));
        let v = x.linear(&w.narrow(0, 2 * d, d), Some(bias.narrow(0, 2 * d, d)));
        let q = q.view([b, 1, self.heads, hd]).transpose(1, 2);
        let kk = kk.view([b, n, self.heads, hd]).transpose(1, 2);
        let v = v.view([b, n, self.heads, hd]).transpose(1, 2);
        let y = Tensor::scaled_dot_product_attention(&q, &kk, &v, None::<&Tensor>, 0.0, false, None, false);
        let h = self.out_proj.forward(&y.transpose(1, 2).reshape([b, 1, d]));
        let h = &h + self.mlp.forward(&self.layernorm.forward(&h));
        h.select(1, 0)
    }
}

/// HF `SiglipVisionModel`.
#[derive(Debug)]
pub struct SiglipVisionModel {
    pub cfg: SiglipVisionConfig,
    patch: Conv2d,
    /// `embeddings.position_embedding.weight`: [positions, dim]
    position_embedding: Tensor,
    layers: Vec<Layer>,
    post_layernorm: LayerNorm,
    head: Option<PoolingHead>,
    /// Hidden state that [`VisionEncoder::encode`] returns (default: [`FeatureLayer::Last`]).
    pub feature_layer: FeatureLayer,
    pub image_mean: [f64; 3],
    pub image_std: [f64; 3],
}

impl SiglipVisionModel {
    /// Allocates the model under `vs` (pass `vs / "vision_model"` for the transformers-4 layout).
    pub fn new(vs: Path, cfg: &SiglipVisionConfig) -> Result<Self> {
        cfg.validate().map_err(VisionError::Config)?;
        let d = cfg.hidden_size;
        let eps = cfg.layer_norm_eps;
        let emb = &vs / "embeddings";
        let patch = Conv2d::patchify(&emb / "patch_embedding", cfg.num_channels, d, cfg.patch_size);
        let position_embedding = (&emb / "position_embedding").var(
            "weight",
            &[cfg.num_positions(), d],
            Init::Randn { mean: 0.0, stdev: 0.02 },
        );
        let enc = &vs / "encoder" / "layers";
        let layers = (0..cfg.num_hidden_layers)
            .map(|i| {
                let l = &enc / i;
                Layer {
                    ln1: LayerNorm::new(&l / "layer_norm1", d, eps),
                    attn: Attention::new(
                        &l / "self_attn",
                        AttnConfig::self_attn(d, cfg.num_attention_heads),
                        AttnNames::PROJ,
                    ),
                    ln2: LayerNorm::new(&l / "layer_norm2", d, eps),
                    mlp: Mlp::new(&l / "mlp", d, cfg.intermediate_size, cfg.hidden_act),
                }
            })
            .collect();
        let post_layernorm = LayerNorm::new(&vs / "post_layernorm", d, eps);
        let head = cfg.vision_use_head.then(|| {
            let h = &vs / "head";
            let a = &h / "attention";
            PoolingHead {
                probe: h.var("probe", &[1, 1, d], Init::Randn { mean: 0.0, stdev: 1.0 }),
                in_proj_weight: a.var("in_proj_weight", &[3 * d, d], Init::Randn { mean: 0.0, stdev: 0.02 }),
                in_proj_bias: a.var("in_proj_bias", &[3 * d], Init::Const(0.0)),
                out_proj: Linear::new(sub(&a, "out_proj"), d, d, true),
                layernorm: LayerNorm::new(&h / "layernorm", d, eps),
                mlp: Mlp::new(&h / "mlp", d, cfg.intermediate_size, cfg.hidden_act),
                heads: cfg.num_attention_heads,
            }
        });
        Ok(Self {
            cfg: cfg.clone(),
            patch,
            position_embedding,
            layers,
            post_layernorm,
            head,
            feature_layer: FeatureLayer::Last,
            image_mean: common::HALF,
            image_std: common::HALF,
        })
    }

    /// Loads an HF checkpoint (folder or safetensors file), either layout; the pooling head is loaded when the file
    /// has it and left out otherwise.
    pub fn from_pretrained(dir_or_file: impl AsRef<FsPath>, device: Device) -> Result<Pretrained<Self>> {
        let paths = checkpoint::resolve(dir_or_file)?;
        let mut cfg = SiglipVisionConfig::from_json_file(&paths.config)?;
        let files = checkpoint::open_all(&paths.weights)?;
        let key = "embeddings.patch_embedding.weight";
        let prefix = ["", "vision_model."]
            .into_iter()
            .find(|p| checkpoint::has(&files, &format!("{p}{key}")))
            .ok_or_else(|| {
                checkpoint::file_err(&paths.weights[0], format!("tensor `{key}` (or `vision_model.{key}`) is missing"))
            })?;
        cfg.vision_use_head = checkpoint::has(&files, &format!("{prefix}head.probe"));
        checkpoint::build_and_load(device, &files, prefix, |vs| Self::new(vs, &cfg))
    }

    pub fn with_feature_layer(mut self, layer: FeatureLayer) -> Self {
        self.feature_layer = layer;
        self
    }

    pub fn has_head(&self) -> bool {
        self.head.is_some()
    }

    /// HF `SiglipVisionEmbeddings`. `pixel_values` [b, C, H, W] normalised -> [b, patches, dim].
    /// `interpolate_pos_encoding` as in HF; without it the input must have the config's size.
    pub fn embed(&self, pixel_values: &Tensor, interpolate_pos_encoding: bool) -> Result<Tensor> {
        let p = self.cfg.patch_size;
        common::check_image("pixel_values", pixel_values, self.cfg.num_channels, p)?;
        let (_, _, h, w) = pixel_values.size4().expect("checked");
        let x = self.patch.forward(&pixel_values.to_kind(self.patch.weight.kind()));
        let x = x.flatten(2, -1).transpose(1, 2);
        let n = x.size()[1];
        let n_pos = self.cfg.num_positions();
        let pos = if !interpolate_pos_encoding || (n == n_pos && h == w) {
            if n != n_pos {
                return Err(input_err(
                    "pixel_values",
                    format!(
                        "{h}x{w} gives {n} patches but the model has {n_pos} positions ({0}x{0} px); pass interpolate_pos_encoding",
                        self.cfg.image_size
                    ),
                ));
            }
            self.position_embedding.unsqueeze(0)
        } else {
            common::resample_grid(&self.position_embedding.unsqueeze(0), h / p, w / p, false)
        };
        Ok(&x + pos.to_kind(x.kind()))
    }

    /// Runs the blocks up to `layer`. -> tokens [b, patches, dim] (no prefix tokens).
    pub fn forward(
        &self,
        pixel_values: &Tensor,
        layer: FeatureLayer,
        interpolate_pos_encoding: bool,
    ) -> Result<VitOutput> {
        let (last, norm) = layer.resolve(self.layers.len()).ok_or_else(|| {
            input_err("feature layer", format!("{layer:?} is out of range for {} layers", self.layers.len()))
        })?;
        let mut x = self.embed(pixel_values, interpolate_pos_encoding)?;
        for l in &self.layers[..=last] {
            x = &x + l.attn.forward_self(&l.ln1.forward(&x), None);
            x = &x + l.mlp.forward(&l.ln2.forward(&x));
        }
        if norm {
            x = self.post_layernorm.forward(&x);
        }
        let s = pixel_values.size();
        let p = self.cfg.patch_size;
        Ok(VitOutput { tokens: x, num_prefix: 0, grid: (s[2] / p, s[3] / p) })
    }

    /// HF `pooler_output`: the head over `last_hidden_state` [b, patches, dim] -> [b, dim]; `None` without a head.
    pub fn pool(&self, last_hidden_state: &Tensor) -> Option<Tensor> {
        self.head.as_ref().map(|h| h.forward(last_hidden_state))
    }
}

impl VisionEncoder for SiglipVisionModel {
    /// Interpolates the position embeddings when the input size differs from the config's.
    fn encode(&self, pixels01: &Tensor) -> Tensor {
        let x = common::normalize(pixels01, &self.image_mean, &self.image_std);
        match self.forward(&x, self.feature_layer, true) {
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
        "siglip"
    }
    fn validate(&self, pixels01: &Tensor) -> Result<()> {
        common::check_image("pixels01", pixels01, 3, self.cfg.patch_size)
    }
}
