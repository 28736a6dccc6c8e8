//! Vision encoders and the VLM built from them, one file per job:
//!
//! - [`registry`]: architecture names → [`Arch`] (one `match`), and what an architecture is without allocating it;
//! - [`frozen`]: the frozen encoders of the future branch ([`FrozenEncoders`]), fingerprinted for the feature cache;
//! - [`assembly`]: the VLM assembled and loaded from its config (towers, projector, LM, tokenizer).

pub mod assembly;
pub mod frozen;
pub mod registry;

pub use assembly::{build_vlm, gguf_path, lm_config, load_vlm_weights, openvla_vlm_config, tokenizer, VlmWeights};
pub use frozen::{resize, FrozenEncoders};
pub use registry::{build_encoder, encoder_num_params, encoder_shape, load_encoder_weights, Arch, ARCHES};
