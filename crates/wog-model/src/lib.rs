//! The WoG policy (paper Figure 2), one module per box:
//!
//! - [`vlm`]: Prismatic VLM backbone → z (cognition token) and the last hidden states;
//! - [`encoders`]: the encoder registry, the frozen vision foundation models of the future branch, and the VLM's assembly;
//! - [`future`]: the future encoder — projections + Q-Former → O^c (stage I);
//! - [`keypoints`]: an optional trainable CNN over the pixels, read out as spatial-softmax keypoints (beside the towers);
//! - [`head`]: the DiT action head, rectified flow (τ = 0 noise → τ = 1 actions);
//! - [`predictor`]: the condition predictor of stage II, 1 − cos toward O^c;
//! - [`state_decoder`]: an optional training-only head regressing privileged state from z or the keypoints (an auxiliary loss);
//! - [`losses`]: the objectives (L_I, L_II, vanilla, ablations) and which parameters train under each;
//! - [`policy`]: composes them; `Policy::act` acts from the current frame only;
//! - [`params`]: parameter counts per box from a config alone (`wog params`).

pub mod config;
pub mod encoders;
pub mod future;
pub mod head;
pub mod keypoints;
pub mod losses;
pub mod params;
pub mod policy;
pub mod predictor;
mod query;
pub mod state_decoder;
pub mod vlm;

pub use config::PolicyConfig;
pub use losses::{LossOutput, Objective};
pub use policy::{FutureInput, Policy, PolicyBatch};

/// Errors of the policy: bad configuration, bad input (naming the input and what was expected), engine errors.
#[derive(Debug, thiserror::Error)]
pub enum PolicyError {
    #[error("config: {0}")]
    Config(String),
    #[error("bad input: {0}")]
    Input(String),
    #[error(transparent)]
    Nn(#[from] wog_nn::NnError),
    #[error(transparent)]
    Lm(#[from] wog_lm::LmError),
    #[error(transparent)]
    Vision(#[from] wog_vision::VisionError),
    #[error("{0}")]
    Io(String),
}

pub type Result<T> = std::result::Result<T, PolicyError>;
