//! The registry of vision encoders: an [`EncoderSpec`]'s `arch` name resolved, by one `match`, to an
//! [`Arch`] holding the architecture's config; everything else (building, counting parameters, output
//! shape, loading weights) asks the `Arch`.

use crate::config::EncoderSpec;
use crate::{PolicyError, Result};
use wog_nn::{Path, VarStore};
use wog_vision::{
    Dinov2Config, Dinov2Model, FeatureLayer, PrismaticVision, PrismaticVisionConfig, SiglipVisionConfig,
    SiglipVisionModel, VisionEncoder, WanVaeConfig, WanVaeEncoder,
};

/// Architecture names the registry knows, with what they are (`wog` help texts and errors list them;
/// [`Arch::resolve`] is the one place that maps each to its config).
pub const ARCHES: &[(&str, &str)] = &[
    ("dinov2-tiny", "DINOv2-type ViT, 32 wide, 2 layers, patch 8 (tests)"),
    ("dinov2-vits14", "DINOv2 ViT-S/14 (22M)"),
    ("dinov2-vitb14", "DINOv2 ViT-B/14 (86M)"),
    ("dinov2-vitl14", "DINOv2 ViT-L/14 (304M)"),
    ("dinov2-vitl14-reg4", "DINOv2 ViT-L/14 with 4 registers (304M): the paper's DINO"),
    ("dinov2-hf", "an HF Dinov2Model folder given by `weights` (its config.json decides the shape)"),
    ("siglip-tiny", "SigLIP-type ViT for tests"),
    ("siglip-b16", "SigLIP ViT-B/16 @224"),
    ("siglip-so400m-14", "SigLIP So400m/14 @224 (≈400M): the paper's SigLIP"),
    ("siglip-hf", "an HF SiglipVisionModel folder given by `weights`"),
    ("wan-vae-tiny", "Wan 2.1 VAE encoder structure at base width 4 (tests)"),
    ("wan-vae-2.1", "the Wan 2.1 VAE encoder (53.6M); takes [current, futures…] as one clip"),
    ("prismatic-tiny", "OpenVLA-layout fused towers (timm DINO-reg + SigLIP) at test width; VLM only"),
    ("prismatic-dinosiglip-224", "OpenVLA-7B's fused DINOv2 ViT-L/14-reg4 + SigLIP So400m/14 @224; VLM only"),
    (
        "prismatic-hf",
        "the towers of an OpenVLA-layout checkpoint given by `weights` (its config.json and tensor shapes decide them); VLM only",
    ),
];

/// A resolved encoder architecture: its family and full config.
#[derive(Debug, Clone)]
pub enum Arch {
    Dinov2(Dinov2Config),
    Siglip(SiglipVisionConfig),
    /// OpenVLA's fused towers (one module, `vision_backbone.{featurizer,fused_featurizer}`).
    Prismatic(PrismaticVisionConfig),
    /// The Wan 2.1 VAE encoder: takes [current, futures…] as one video clip.
    WanVae(WanVaeConfig),
}

impl Arch {
    /// The architecture `spec.arch` names (reading `config.json` of `spec.weights` for the `*-hf` ones).
    pub fn resolve(spec: &EncoderSpec) -> Result<Arch> {
        let needs = |what: &str| {
            PolicyError::Config(format!("encoder `{}`: arch {} needs `weights` ({what})", spec.name, spec.arch))
        };
        Ok(match spec.arch.as_str() {
            "dinov2-tiny" => Arch::Dinov2(Dinov2Config::tiny()),
            "dinov2-vits14" => Arch::Dinov2(Dinov2Config::vit_s14()),
            "dinov2-vitb14" => Arch::Dinov2(Dinov2Config::vit_b14()),
            "dinov2-vitl14" => Arch::Dinov2(Dinov2Config::vit_l14()),
            "dinov2-vitl14-reg4" => Arch::Dinov2(Dinov2Config::vit_l14_reg4()),
            "dinov2-hf" => {
                let dir = spec.weights.as_ref().ok_or_else(|| needs("an HF Dinov2Model folder"))?;
                Arch::Dinov2(Dinov2Config::from_json_file(dir.join("config.json"))?)
            }
            "siglip-tiny" => Arch::Siglip(SiglipVisionConfig::tiny()),
            "siglip-b16" => Arch::Siglip(SiglipVisionConfig::base_patch16_224()),
            "siglip-so400m-14" => Arch::Siglip(SiglipVisionConfig::so400m_patch14_224()),
            "siglip-hf" => {
                let dir = spec.weights.as_ref().ok_or_else(|| needs("an HF SiglipVisionModel folder"))?;
                Arch::Siglip(wog_vision::checkpoint::read_json(dir.join("config.json"))?)
            }
            "wan-vae-tiny" => Arch::WanVae(WanVaeConfig::tiny()),
            "wan-vae-2.1" => Arch::WanVae(WanVaeConfig::wan21()),
            "prismatic-tiny" => Arch::Prismatic(PrismaticVisionConfig::tiny()),
            "prismatic-dinosiglip-224" => Arch::Prismatic(PrismaticVisionConfig::dinosiglip_224()),
            "prismatic-hf" => {
                let w = spec.weights.as_ref().ok_or_else(|| needs("an OpenVLA-layout checkpoint"))?;
                let paths = wog_vision::checkpoint::resolve(w)?;
                let files = wog_vision::checkpoint::open_all(&paths.weights)?;
                Arch::Prismatic(PrismaticVisionConfig::from_openvla(&paths.config, &files)?)
            }
            other => {
                let known: Vec<&str> = ARCHES.iter().map(|a| a.0).collect();
                return Err(PolicyError::Config(format!(
                    "encoder `{}`: unknown arch `{other}` (known: {})",
                    spec.name,
                    known.join(", ")
                )));
            }
        })
    }

    /// Builds the encoder under `vs` with random weights (see [`load_encoder_weights`]); `layer` picks the
    /// block the ViTs' features come from.
    pub fn build(&self, vs: Path, layer: FeatureLayer) -> Result<Box<dyn VisionEncoder>> {
        Ok(match self {
            Arch::Dinov2(c) => Box::new(Dinov2Model::new(vs, c)?.with_feature_layer(layer)),
            Arch::Siglip(c) => Box::new(SiglipVisionModel::new(vs, c)?.with_feature_layer(layer)),
            Arch::Prismatic(c) => Box::new(PrismaticVision::new(vs, c)?),
            Arch::WanVae(c) => Box::new(WanVaeEncoder::new(vs, c)?),
        })
    }

    /// Analytic parameter count (no allocation).
    pub fn num_params(&self) -> u64 {
        match self {
            Arch::Dinov2(c) => c.num_params(),
            Arch::Siglip(c) => c.num_params(),
            Arch::Prismatic(c) => c.num_params(),
            Arch::WanVae(c) => c.num_params(),
        }
    }

    /// (feature width, tokens for a size×size input), without allocating the encoder.
    pub fn shape(&self, size: i64) -> (i64, i64) {
        let grid = |patch: i64| (size / patch) * (size / patch);
        match self {
            Arch::Dinov2(c) => (c.hidden_size, grid(c.patch_size)),
            Arch::Siglip(c) => (c.hidden_size, grid(c.patch_size)),
            Arch::Prismatic(c) => (c.dim(), grid(c.featurizer.patch_size)),
            Arch::WanVae(_) => (16, grid(8)),
        }
    }
}

fn feature_layer(spec: &EncoderSpec) -> Result<FeatureLayer> {
    match (spec.second_to_last, spec.block) {
        (true, Some(_)) => Err(PolicyError::Config(format!(
            "encoder {}: second_to_last and block both pick the feature layer; set one",
            spec.name
        ))),
        (_, Some(b)) if b < 0 => Err(PolicyError::Config(format!("encoder {}: block {b} < 0", spec.name))),
        (_, Some(b)) => Ok(FeatureLayer::Block(b as usize)),
        (true, None) => Ok(FeatureLayer::Penultimate),
        (false, None) => Ok(FeatureLayer::Last),
    }
}

/// Builds one encoder under `vs` (random weights; see [`load_encoder_weights`]).
pub fn build_encoder(vs: Path, spec: &EncoderSpec) -> Result<Box<dyn VisionEncoder>> {
    Arch::resolve(spec)?.build(vs, feature_layer(spec)?)
}

/// Analytic parameter count of an encoder architecture (no allocation).
pub fn encoder_num_params(spec: &EncoderSpec) -> Result<u64> {
    Ok(Arch::resolve(spec)?.num_params())
}

/// (feature width, tokens for a size×size input) of an encoder architecture, without allocating it.
pub fn encoder_shape(spec: &EncoderSpec, size: i64) -> Result<(i64, i64)> {
    Ok(Arch::resolve(spec)?.shape(size))
}

/// Loads `spec.weights` (an HF folder or safetensors file) into the variables under `var_prefix`.
pub fn load_encoder_weights(vs: &VarStore, var_prefix: &str, spec: &EncoderSpec) -> Result<()> {
    let Some(w) = &spec.weights else { return Ok(()) };
    let paths = wog_vision::checkpoint::resolve(w)?;
    let files = wog_vision::checkpoint::open_all(&paths.weights)?;
    if matches!(Arch::resolve(spec)?, Arch::Prismatic(_)) {
        // OpenVLA's names: the towers are `vision_backbone.{featurizer,fused_featurizer}.*` of the file.
        wog_vision::checkpoint::load(vs, var_prefix, &files, "vision_backbone.")?;
        return Ok(());
    }
    let file_prefix = ["", "dinov2.", "backbone.", "vision_model."]
        .into_iter()
        .find(|p| files.iter().any(|f| f.names().iter().any(|n| n.starts_with(p) && n.ends_with("cls_token"))))
        .unwrap_or("");
    wog_vision::checkpoint::load(vs, var_prefix, &files, file_prefix)?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec(arch: &str) -> EncoderSpec {
        EncoderSpec {
            name: "e".into(),
            arch: arch.into(),
            weights: None,
            second_to_last: false,
            block: None,
            image_size: None,
        }
    }

    #[test]
    fn every_listed_arch_resolves_and_nothing_else_does() {
        for (name, _) in ARCHES {
            match Arch::resolve(&spec(name)) {
                Ok(a) => assert!(a.num_params() > 0, "{name}"),
                // The `*-hf` architectures read their shape from the weights they are given.
                Err(e) => {
                    assert!(name.ends_with("-hf"), "{name}: {e}");
                    assert!(e.to_string().contains("needs `weights`"), "{name}: {e}");
                }
            }
        }
        let e = Arch::resolve(&spec("dinov3")).unwrap_err().to_string();
        assert!(e.contains("unknown arch `dinov3`") && e.contains("dinov2-vits14"), "{e}");
    }
}
