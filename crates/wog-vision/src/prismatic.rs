//! OpenVLA / Prismatic vision backbone: `vision_backbone.featurizer` (timm DINOv2-reg ViT) and, when fused,
//! `vision_backbone.fused_featurizer` (timm SigLIP ViT). 6-channel input (DINO's 3 then SigLIP's 3), patch
//! features of each tower's second-to-last block, concatenated on channels. The projector and the LM are the
//! model crate's.

use crate::checkpoint::{self, Pretrained};
use crate::common::{self, FeatureLayer};
use crate::timm_vit::{TimmVit, TimmVitConfig};
use crate::{input_err, Result, VisionEncoder};
use std::path::Path as FsPath;
use wog_nn::io::SafetensorsFile;
use wog_nn::layers::Activation;
use wog_nn::{Device, Path, Tensor};

/// OpenAI CLIP mean / std (Prismatic's CLIP towers).
const CLIP_MEAN: [f64; 3] = [0.48145466, 0.4578275, 0.40821073];
const CLIP_STD: [f64; 3] = [0.26862954, 0.26130258, 0.27577711];

/// The two towers and their input normalisation.
#[derive(Debug, Clone, PartialEq)]
pub struct PrismaticVisionConfig {
    pub featurizer: TimmVitConfig,
    pub fused_featurizer: Option<TimmVitConfig>,
    /// Per-tower (mean, std) applied by [`VisionEncoder::encode`] to [0, 1] pixels.
    pub featurizer_norm: ([f64; 3], [f64; 3]),
    pub fused_norm: ([f64; 3], [f64; 3]),
    /// Block whose patch tokens are returned (OpenVLA: second-to-last).
    pub feature_layer: FeatureLayer,
}

fn norm_for(model_id: &str) -> ([f64; 3], [f64; 3]) {
    if model_id.contains("siglip") {
        (common::HALF, common::HALF)
    } else if model_id.contains("clip") {
        (CLIP_MEAN, CLIP_STD)
    } else {
        (common::IMAGENET_MEAN, common::IMAGENET_STD)
    }
}

impl PrismaticVisionConfig {
    /// OpenVLA-7B's `dinosiglip-vit-so-224px`: DINOv2 ViT-L/14-reg4 + SigLIP So400m/14, 224 px, 256 patches.
    pub fn dinosiglip_224() -> Self {
        Self {
            featurizer: TimmVitConfig::vit_large_patch14_reg4_dinov2(224),
            fused_featurizer: Some(TimmVitConfig::vit_so400m_patch14_siglip(224)),
            featurizer_norm: (common::IMAGENET_MEAN, common::IMAGENET_STD),
            fused_norm: (common::HALF, common::HALF),
            feature_layer: FeatureLayer::Penultimate,
        }
    }

    /// CPU-test towers (32 + 48 wide, 16 patches of 8 px on 32 px).
    pub fn tiny() -> Self {
        Self {
            featurizer: TimmVitConfig::tiny_dino(),
            fused_featurizer: Some(TimmVitConfig::tiny_siglip()),
            ..Self::dinosiglip_224()
        }
    }

    /// Output width: DINO width + SigLIP width.
    pub fn dim(&self) -> i64 {
        self.featurizer.embed_dim + self.fused_featurizer.as_ref().map_or(0, |c| c.embed_dim)
    }

    pub fn num_params(&self) -> u64 {
        self.featurizer.num_params() + self.fused_featurizer.as_ref().map_or(0, |c| c.num_params())
    }

    /// Builds the config from an OpenVLA `config.json` (`timm_model_ids`, `image_sizes`,
    /// `use_fused_vision_backbone`, `timm_override_act_layers`) and the tower shapes in `files`.
    /// Head counts come from the model ids; `wog_timm_num_heads` (a list) overrides them for unknown ids.
    pub fn from_openvla(config_path: &FsPath, files: &[SafetensorsFile]) -> Result<Self> {
        let v = checkpoint::read_json_value(config_path)?;
        let bad = |m: String| checkpoint::file_err(config_path, m);
        let ids: Vec<String> = v
            .get("timm_model_ids")
            .and_then(|x| serde_json::from_value(x.clone()).ok())
            .ok_or_else(|| bad("`timm_model_ids` missing: expected an OpenVLA/Prismatic config".into()))?;
        let sizes: Vec<i64> = v
            .get("image_sizes")
            .and_then(|x| serde_json::from_value(x.clone()).ok())
            .ok_or_else(|| bad("`image_sizes` missing or not a list of integers".into()))?;
        let fused = v.get("use_fused_vision_backbone").and_then(|x| x.as_bool()).unwrap_or(ids.len() > 1);
        let heads: Option<Vec<i64>> = v.get("wog_timm_num_heads").and_then(|x| serde_json::from_value(x.clone()).ok());
        let acts: Vec<Option<String>> =
            v.get("timm_override_act_layers").and_then(|x| serde_json::from_value(x.clone()).ok()).unwrap_or_default();
        let n_towers = if fused { 2 } else { 1 };
        if ids.len() < n_towers || sizes.len() < n_towers {
            return Err(bad(format!("expected {n_towers} entries in timm_model_ids and image_sizes")));
        }
        let tower = |i: usize, prefix: &str| -> Result<TimmVitConfig> {
            let h = match heads.as_ref().and_then(|h| h.get(i).copied()) {
                Some(h) => h,
                None => TimmVitConfig::known_num_heads(&ids[i])
                    .ok_or_else(|| bad(format!("unknown timm model id `{}`: cannot tell its head count", ids[i])))?,
            };
            let act = match acts.get(i).cloned().flatten().as_deref() {
                None | Some("gelu") => Activation::Gelu,
                Some("gelu_tanh") | Some("gelu_pytorch_tanh") => Activation::GeluTanh,
                Some("quick_gelu") => Activation::QuickGelu,
                Some(a) => return Err(bad(format!("timm_override_act_layers: unsupported `{a}`"))),
            };
            TimmVitConfig::infer(files, prefix, h, sizes[i], act)
        };
        let featurizer = tower(0, "vision_backbone.featurizer.")?;
        let fused_featurizer = if fused { Some(tower(1, "vision_backbone.fused_featurizer.")?) } else { None };
        if let Some(f) = &fused_featurizer {
            if f.grid() != featurizer.grid() {
                return Err(bad(format!("towers have different patch grids ({} vs {})", featurizer.grid(), f.grid())));
            }
        }
        Ok(Self {
            featurizer,
            fused_featurizer,
            featurizer_norm: norm_for(&ids[0]),
            fused_norm: if fused { norm_for(&ids[1]) } else { (common::HALF, common::HALF) },
            feature_layer: FeatureLayer::Penultimate,
        })
    }
}

/// Prismatic's vision backbone.
#[derive(Debug)]
pub struct PrismaticVision {
    pub cfg: PrismaticVisionConfig,
    pub featurizer: TimmVit,
    pub fused_featurizer: Option<TimmVit>,
}

impl PrismaticVision {
    /// Allocates the towers as `vs / "featurizer"` and `vs / "fused_featurizer"` (pass `root / "vision_backbone"`
    /// to match OpenVLA's names).
    pub fn new(vs: Path, cfg: &PrismaticVisionConfig) -> Result<Self> {
        let featurizer = TimmVit::new(&vs / "featurizer", &cfg.featurizer)?;
        let fused_featurizer = match &cfg.fused_featurizer {
            Some(c) => Some(TimmVit::new(&vs / "fused_featurizer", c)?),
            None => None,
        };
        Ok(Self { cfg: cfg.clone(), featurizer, fused_featurizer })
    }

    /// Loads the vision backbone of an OpenVLA checkpoint (folder with config.json and model.safetensors or a
    /// sharded index). Other tensors of the file (projector, language model) are left for their owners.
    pub fn from_pretrained(dir_or_file: impl AsRef<FsPath>, device: Device) -> Result<Pretrained<Self>> {
        let paths = checkpoint::resolve(dir_or_file)?;
        let files = checkpoint::open_all(&paths.weights)?;
        let cfg = PrismaticVisionConfig::from_openvla(&paths.config, &files)?;
        let vs = wog_nn::VarStore::new(device);
        let model = Self::new(vs.root() / "vision_backbone", &cfg)?;
        checkpoint::load(&vs, "", &files, "")?;
        Ok(Pretrained { vs, model })
    }

    pub fn dim(&self) -> i64 {
        self.cfg.dim()
    }

    /// Patches per image.
    pub fn num_patches(&self) -> i64 {
        self.cfg.featurizer.grid().pow(2)
    }

    /// `pixels6`: [B, 6, H, W] (fused; DINO's normalised 3 channels then SigLIP's) or [B, 3, H, W] (single tower)
    /// -> [B, P, D_dino + D_siglip]
    pub fn forward(&self, pixels6: &Tensor) -> Result<Tensor> {
        let want = if self.fused_featurizer.is_some() { 6 } else { 3 };
        common::check_image("pixels6", pixels6, want, self.cfg.featurizer.patch_size)?;
        let layer = self.cfg.feature_layer;
        let a = self.featurizer.forward(&pixels6.narrow(1, 0, 3), layer)?.patch_tokens();
        Ok(match &self.fused_featurizer {
            Some(f) => {
                let b = f.forward(&pixels6.narrow(1, 3, 3), layer)?.patch_tokens();
                Tensor::cat(&[a, b], 2)
            }
            None => a,
        })
    }

    /// [B, 3, H, W] in [0, 1] -> [B, 6 or 3, H, W] normalised per tower.
    pub fn preprocess(&self, pixels01: &Tensor) -> Tensor {
        let (m, s) = &self.cfg.featurizer_norm;
        let a = common::normalize(pixels01, m, s);
        match &self.fused_featurizer {
            Some(_) => {
                let (m, s) = &self.cfg.fused_norm;
                Tensor::cat(&[a, common::normalize(pixels01, m, s)], 1)
            }
            None => a,
        }
    }
}

impl VisionEncoder for PrismaticVision {
    fn encode(&self, pixels01: &Tensor) -> Tensor {
        match self.forward(&self.preprocess(pixels01)) {
            Ok(t) => t,
            Err(e) => panic!("{e}"),
        }
    }
    fn dim(&self) -> i64 {
        self.cfg.dim()
    }
    fn num_tokens(&self, _h: i64, _w: i64) -> i64 {
        self.num_patches()
    }
    fn name(&self) -> &str {
        "prismatic"
    }
    fn validate(&self, pixels01: &Tensor) -> Result<()> {
        common::check_image("pixels01", pixels01, 3, 1)?;
        let s = pixels01.size();
        let want = self.cfg.featurizer.img_size;
        if s[2] != want || s[3] != want {
            return Err(input_err("pixels01", format!("got {}x{}, expected {want}x{want}", s[2], s[3])));
        }
        Ok(())
    }
}
