//! Vision encoders of wog, each loading its checkpoint under the checkpoint's own tensor names.
//!
//! - [`dinov2::Dinov2Model`]: Hugging Face `Dinov2Model` / `Dinov2WithRegistersModel`.
//! - [`siglip::SiglipVisionModel`]: Hugging Face `SiglipVisionModel` (with or without `vision_model.`).
//! - [`timm_vit::TimmVit`] and [`prismatic::PrismaticVision`]: timm ViTs as OpenVLA stores them.
//! - [`wan_vae::WanVaeEncoder`]: the encoder half of diffusers' `AutoencoderKLWan` (Wan 2.1).
//!
//! All of them implement [`VisionEncoder`], the interface the policy uses for its frozen future
//! encoders and for the VLM's vision tower.

pub mod checkpoint;
pub mod common;
pub mod dinov2;
pub mod prismatic;
pub mod siglip;
pub mod timm_vit;
pub mod wan_vae;

pub use checkpoint::Pretrained;
pub use common::{FeatureLayer, VitOutput};
pub use dinov2::{Dinov2Config, Dinov2Model};
pub use prismatic::{PrismaticVision, PrismaticVisionConfig};
pub use siglip::{SiglipVisionConfig, SiglipVisionModel};
pub use timm_vit::{TimmVit, TimmVitConfig};
pub use wan_vae::{WanVaeConfig, WanVaeEncoder};

use wog_nn::Tensor;

/// Errors of the vision crate: one line naming the file or input and what was expected.
#[derive(Debug, thiserror::Error)]
pub enum VisionError {
    #[error(transparent)]
    Nn(#[from] wog_nn::NnError),
    #[error("{file}: {msg}")]
    File { file: String, msg: String },
    #[error("{what}: {msg}")]
    Input { what: String, msg: String },
    #[error("config: {0}")]
    Config(String),
}

pub type Result<T> = std::result::Result<T, VisionError>;

pub(crate) fn input_err(what: &str, msg: impl Into<String>) -> VisionError {
    VisionError::Input { what: what.to_string(), msg: msg.into() }
}

/// An image encoder the policy can use as a frozen future encoder or as the VLM's vision tower.
pub trait VisionEncoder: Send {
    /// pixels: [batch, 3, H, W] in [0, 1]; the encoder applies its own mean/std -> patch tokens [batch, N, dim]
    fn encode(&self, pixels01: &Tensor) -> Tensor;
    fn dim(&self) -> i64;
    /// number of output tokens for an H×W input
    fn num_tokens(&self, h: i64, w: i64) -> i64;
    fn name(&self) -> &str;

    /// Checks an input before [`VisionEncoder::encode`]: one error line saying what was expected.
    /// The default accepts any float [batch, 3, H, W]; encoders override it with their own limits.
    fn validate(&self, pixels01: &Tensor) -> Result<()> {
        common::check_image("pixels01", pixels01, 3, 1)
    }

    /// The tower's linear layers by name (what int8 inference quantises, [`wog_nn::int8`]); empty for a tower
    /// that stays in its own dtype.
    fn linears(&self) -> Vec<(String, &wog_nn::layers::Linear)> {
        Vec::new()
    }

    /// After [`VisionEncoder::linears`] were switched to int8 or to prepacked f32: fuses what reads the same input
    /// into one GEMM of that form (a ViT's q, k, v); returns how many fused layers it made (0: nothing to fuse).
    fn fuse_qkv(&self) -> wog_nn::Result<usize> {
        Ok(0)
    }

    /// [`VisionEncoder::validate`] then [`VisionEncoder::encode`]: never panics on a bad input.
    /// pixels: [batch, 3, H, W] in [0, 1] -> [batch, N, dim]
    fn try_encode(&self, pixels01: &Tensor) -> Result<Tensor> {
        self.validate(pixels01)?;
        Ok(self.encode(pixels01))
    }
}

impl<M: VisionEncoder> VisionEncoder for Pretrained<M> {
    fn encode(&self, pixels01: &Tensor) -> Tensor {
        self.model.encode(pixels01)
    }
    fn dim(&self) -> i64 {
        self.model.dim()
    }
    fn num_tokens(&self, h: i64, w: i64) -> i64 {
        self.model.num_tokens(h, w)
    }
    fn name(&self) -> &str {
        self.model.name()
    }
    fn validate(&self, pixels01: &Tensor) -> Result<()> {
        self.model.validate(pixels01)
    }
    fn linears(&self) -> Vec<(String, &wog_nn::layers::Linear)> {
        self.model.linears()
    }
    fn fuse_qkv(&self) -> wog_nn::Result<usize> {
        self.model.fuse_qkv()
    }
}
