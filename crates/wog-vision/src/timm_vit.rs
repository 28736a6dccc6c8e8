//! timm `VisionTransformer` under timm's names (`patch_embed.proj`, `cls_token`, `reg_token`, `pos_embed`,
//! `blocks.N.{norm1, attn.qkv, attn.proj, ls1, norm2, mlp.fc1, mlp.fc2, ls2}`, `norm`), as OpenVLA stores
//! its towers. LayerScale is `lsK.gamma` in timm and `lsK.scale_factor` after Prismatic's patch; both load.

use crate::checkpoint::{self, shape_of};
use crate::common::{self, FeatureLayer, LayerScale, VitOutput};
use crate::{input_err, Result, VisionError};
use serde::{Deserialize, Serialize};
use wog_nn::attention::{Attention, AttnConfig, AttnNames};
use wog_nn::conv::Conv2d;
use wog_nn::io::SafetensorsFile;
use wog_nn::layers::{Activation, LayerNorm, Linear, Mlp};
use wog_nn::{Init, Path, Tensor};

/// Shape of one timm ViT (timm has no config.json: presets by model id, or [`TimmVitConfig::infer`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TimmVitConfig {
    pub embed_dim: i64,
    pub depth: i64,
    pub num_heads: i64,
    /// Width of `mlp.fc1` (timm: int(embed_dim * mlp_ratio)).
    pub mlp_hidden: i64,
    pub patch_size: i64,
    /// Input size the (static) position grid was made for.
    pub img_size: i64,
    pub in_chans: i64,
    pub class_token: bool,
    pub reg_tokens: i64,
    /// Position embeddings cover the patches only (DINOv2 with registers, SigLIP without class token).
    pub no_embed_class: bool,
    /// LayerScale parameter name (`gamma` in timm, `scale_factor` in OpenVLA files); `None` = no LayerScale.
    pub layer_scale: Option<String>,
    pub act: Activation,
    pub qkv_bias: bool,
    pub eps: f64,
    /// Final `norm` present (timm keeps it even when only intermediate layers are used).
    pub final_norm: bool,
}

impl TimmVitConfig {
    /// timm `vit_large_patch14_reg4_dinov2` at `img_size` (OpenVLA's DINO tower at 224: 304M), Prismatic names.
    pub fn vit_large_patch14_reg4_dinov2(img_size: i64) -> Self {
        Self {
            embed_dim: 1024,
            depth: 24,
            num_heads: 16,
            mlp_hidden: 4096,
            patch_size: 14,
            img_size,
            in_chans: 3,
            class_token: true,
            reg_tokens: 4,
            no_embed_class: true,
            layer_scale: Some("scale_factor".into()),
            act: Activation::Gelu,
            qkv_bias: true,
            eps: 1e-6,
            final_norm: true,
        }
    }

    /// timm `vit_so400m_patch14_siglip_224` trunk (OpenVLA's SigLIP tower; exact GELU; `attn_pool` not built).
    pub fn vit_so400m_patch14_siglip(img_size: i64) -> Self {
        Self {
            embed_dim: 1152,
            depth: 27,
            num_heads: 16,
            mlp_hidden: 4304,
            patch_size: 14,
            img_size,
            in_chans: 3,
            class_token: false,
            reg_tokens: 0,
            no_embed_class: false,
            layer_scale: None,
            act: Activation::Gelu,
            qkv_bias: true,
            eps: 1e-6,
            final_norm: true,
        }
    }

    /// CPU-test DINO-like tower: 32 wide, 3 blocks, patch 8 on 32 px, 4 registers.
    pub fn tiny_dino() -> Self {
        Self {
            embed_dim: 32,
            depth: 3,
            num_heads: 2,
            mlp_hidden: 128,
            patch_size: 8,
            ..Self::vit_large_patch14_reg4_dinov2(32)
        }
    }

    /// CPU-test SigLIP-like tower: 48 wide, 3 blocks, patch 8 on 32 px.
    pub fn tiny_siglip() -> Self {
        Self {
            embed_dim: 48,
            depth: 3,
            num_heads: 2,
            mlp_hidden: 179,
            patch_size: 8,
            ..Self::vit_so400m_patch14_siglip(32)
        }
    }

    /// Head count of a known timm model id (the one thing a checkpoint's shapes cannot tell).
    pub fn known_num_heads(model_id: &str) -> Option<i64> {
        let id = model_id.split('.').next().unwrap_or(model_id);
        [
            ("so400m", 16),
            ("vit_giant", 24),
            ("vit_huge", 16),
            ("vit_large", 16),
            ("vit_base", 12),
            ("vit_small", 6),
            ("vit_tiny", 3),
        ]
        .iter()
        .find(|(k, _)| id.contains(k))
        .map(|(_, h)| *h)
    }

    pub fn grid(&self) -> i64 {
        self.img_size / self.patch_size
    }

    pub fn num_prefix(&self) -> i64 {
        self.class_token as i64 + self.reg_tokens
    }

    /// Rows of `pos_embed`.
    pub fn embed_len(&self) -> i64 {
        self.grid().pow(2) + if self.no_embed_class { 0 } else { self.num_prefix() }
    }

    /// Reads the shapes under `prefix` (e.g. `vision_backbone.featurizer.`) of a checkpoint; `num_heads` and
    /// `img_size` come from the caller (config or model id), `act` likewise.
    pub fn infer(
        files: &[SafetensorsFile],
        prefix: &str,
        num_heads: i64,
        img_size: i64,
        act: Activation,
    ) -> Result<Self> {
        let file = files.first().map(|f| f.path.clone()).unwrap_or_default();
        let need = |name: &str| {
            shape_of(files, &format!("{prefix}{name}")).ok_or_else(|| {
                VisionError::Nn(wog_nn::NnError::MissingTensor {
                    file: file.display().to_string(),
                    name: format!("{prefix}{name}"),
                })
            })
        };
        let pe = need("patch_embed.proj.weight")?;
        let (embed_dim, in_chans, patch_size) = (pe[0], pe[1], pe[2]);
        let mut depth = 0;
        while checkpoint::has(files, &format!("{prefix}blocks.{depth}.norm1.weight")) {
            depth += 1;
        }
        if depth == 0 {
            need("blocks.0.norm1.weight")?;
        }
        let mlp_hidden = need("blocks.0.mlp.fc1.weight")?[0];
        let class_token = checkpoint::has(files, &format!("{prefix}cls_token"));
        let reg_tokens = shape_of(files, &format!("{prefix}reg_token")).map(|s| s[1]).unwrap_or(0);
        let layer_scale = ["scale_factor", "gamma"]
            .into_iter()
            .find(|n| checkpoint::has(files, &format!("{prefix}blocks.0.ls1.{n}")))
            .map(String::from);
        if checkpoint::has(files, &format!("{prefix}blocks.0.attn.q_norm.weight")) {
            return Err(checkpoint::file_err(&file, format!("{prefix}: ViTs with q/k norm are not supported")));
        }
        let mut cfg = Self {
            embed_dim,
            depth,
            num_heads,
            mlp_hidden,
            patch_size,
            img_size,
            in_chans,
            class_token,
            reg_tokens,
            no_embed_class: false,
            layer_scale,
            act,
            qkv_bias: checkpoint::has(files, &format!("{prefix}blocks.0.attn.qkv.bias")),
            eps: 1e-6,
            final_norm: checkpoint::has(files, &format!("{prefix}norm.weight")),
        };
        let rows = need("pos_embed")?[1];
        let g2 = cfg.grid().pow(2);
        cfg.no_embed_class = if rows == g2 {
            true
        } else if rows == g2 + cfg.num_prefix() {
            false
        } else {
            return Err(checkpoint::file_err(
                &file,
                format!(
                    "tensor `{prefix}pos_embed` has {rows} rows; expected {g2} or {} for {img_size} px",
                    g2 + cfg.num_prefix()
                ),
            ));
        };
        if embed_dim % num_heads != 0 {
            return Err(checkpoint::file_err(
                &file,
                format!("{prefix}: width {embed_dim} is not a multiple of {num_heads} heads"),
            ));
        }
        Ok(cfg)
    }

    /// Parameter count from the config alone (no MAP pooling head).
    pub fn num_params(&self) -> u64 {
        let d = self.embed_dim;
        let p = self.patch_size;
        let mut n = (self.in_chans * p * p * d + d) as u64 + (self.num_prefix() * d + self.embed_len() * d) as u64;
        let attn = Linear::num_params(d, 3 * d, self.qkv_bias) + Linear::num_params(d, d, true);
        let ls = if self.layer_scale.is_some() { 2 * d as u64 } else { 0 };
        let block = 2 * LayerNorm::num_params(d) + attn + ls + Mlp::num_params(d, self.mlp_hidden, d);
        n += self.depth as u64 * block;
        if self.final_norm {
            n += LayerNorm::num_params(d);
        }
        n
    }
}

#[derive(Debug)]
struct Block {
    norm1: LayerNorm,
    attn: Attention,
    ls1: Option<LayerScale>,
    norm2: LayerNorm,
    mlp: Mlp,
    ls2: Option<LayerScale>,
}

impl Block {
    /// [b, n, d] -> [b, n, d]
    fn forward(&self, x: &Tensor) -> Tensor {
        let ls = |l: &Option<LayerScale>, t: Tensor| match l {
            Some(l) => l.forward(&t),
            None => t,
        };
        let x = x + ls(&self.ls1, self.attn.forward_self(&self.norm1.forward(x), None));
        &x + ls(&self.ls2, self.mlp.forward(&self.norm2.forward(&x)))
    }
}

/// A timm ViT trunk (no pooling head).
#[derive(Debug)]
pub struct TimmVit {
    pub cfg: TimmVitConfig,
    patch: Conv2d,
    cls_token: Option<Tensor>,
    reg_token: Option<Tensor>,
    pos_embed: Tensor,
    blocks: Vec<Block>,
    norm: Option<LayerNorm>,
}

impl TimmVit {
    pub fn new(vs: Path, cfg: &TimmVitConfig) -> Result<Self> {
        let d = cfg.embed_dim;
        if d <= 0 || cfg.num_heads <= 0 || d % cfg.num_heads != 0 || cfg.depth < 1 || cfg.patch_size <= 0 {
            return Err(VisionError::Config(format!("timm ViT: bad sizes {cfg:?}")));
        }
        let std = Init::Randn { mean: 0.0, stdev: 0.02 };
        let patch = Conv2d::patchify(&vs / "patch_embed" / "proj", cfg.in_chans, d, cfg.patch_size);
        let cls_token = cfg.class_token.then(|| vs.var("cls_token", &[1, 1, d], std));
        let reg_token = (cfg.reg_tokens > 0).then(|| vs.var("reg_token", &[1, cfg.reg_tokens, d], std));
        let pos_embed = vs.var("pos_embed", &[1, cfg.embed_len(), d], std);
        let blocks = (0..cfg.depth)
            .map(|i| {
                let b = &vs / "blocks" / i;
                let ls = |k: &str| cfg.layer_scale.as_ref().map(|n| LayerScale::new(&(&b / k), n, d, 1e-5));
                Block {
                    norm1: LayerNorm::new(&b / "norm1", d, cfg.eps),
                    attn: Attention::new(
                        &b / "attn",
                        AttnConfig { qkv_bias: cfg.qkv_bias, ..AttnConfig::self_attn(d, cfg.num_heads) },
                        AttnNames::TIMM,
                    ),
                    ls1: ls("ls1"),
                    norm2: LayerNorm::new(&b / "norm2", d, cfg.eps),
                    mlp: Mlp::new(&b / "mlp", d, cfg.mlp_hidden, cfg.act),
                    ls2: ls("ls2"),
                }
            })
            .collect();
        let norm = cfg.final_norm.then(|| LayerNorm::new(&vs / "norm", d, cfg.eps));
        Ok(Self { cfg: cfg.clone(), patch, cls_token, reg_token, pos_embed, blocks, norm })
    }

    /// timm `_pos_embed` after `patch_embed`. `x` [b, C, H, W] normalised (H = W = img_size) -> [b, prefix + patches, d]
    pub fn embed(&self, x: &Tensor) -> Result<Tensor> {
        common::check_image("pixels", x, self.cfg.in_chans, self.cfg.patch_size)?;
        let (b, _, h, w) = x.size4().expect("checked");
        if h != self.cfg.img_size || w != self.cfg.img_size {
            return Err(input_err(
                "pixels",
                format!("got {h}x{w}, expected {0}x{0} (static timm position grid)", self.cfg.img_size),
            ));
        }
        let t = self.patch.forward(&x.to_kind(self.patch.weight.kind())).flatten(2, -1).transpose(1, 2);
        let kind = t.kind();
        let mut prefix: Vec<Tensor> = Vec::new();
        if let Some(c) = &self.cls_token {
            prefix.push(c.to_kind(kind).expand([b, -1, -1], false));
        }
        if let Some(r) = &self.reg_token {
            prefix.push(r.to_kind(kind).expand([b, -1, -1], false));
        }
        let pos = self.pos_embed.to_kind(kind);
        Ok(if self.cfg.no_embed_class {
            prefix.push(t + pos);
            Tensor::cat(&prefix, 1)
        } else {
            prefix.push(t);
            Tensor::cat(&prefix, 1) + pos
        })
    }

    /// Runs blocks up to `layer` (Penultimate = OpenVLA's `get_intermediate_layers(n={depth-2})`).
    pub fn forward(&self, x: &Tensor, layer: FeatureLayer) -> Result<VitOutput> {
        let (last, norm) = layer.resolve(self.blocks.len()).ok_or_else(|| {
            input_err("feature layer", format!("{layer:?} is out of range for {} blocks", self.blocks.len()))
        })?;
        let mut t = self.embed(x)?;
        for b in &self.blocks[..=last] {
            t = b.forward(&t);
        }
        if norm {
            if let Some(n) = &self.norm {
                t = n.forward(&t);
            }
        }
        let g = self.cfg.grid();
        Ok(VitOutput { tokens: t, num_prefix: self.cfg.num_prefix(), grid: (g, g) })
    }
}
