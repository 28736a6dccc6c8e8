//! The state decoder: an auxiliary head that regresses privileged state (e.g. Meta-World's
//! `observation.environment_state`: hand, object and goal positions) from z, or from the keypoint tower's
//! coordinates, during training only.
//!
//! Why it exists (issue 12): on reach, the flow loss over 20 demonstrated goals does not teach the VLM to
//! put the goal into z (ridge R² ≈ 0.2), although a CNN regressed on the goal from the same frames finds it
//! (R² 0.5–0.96). This head supplies that signal as a loss beside the flow loss. It never runs at inference
//! (the policy still acts from RGB alone) and is off unless `state_decoder` is set in the model config and
//! the data names `data.sample.state_target_key`.

use crate::config::{StateDecoderConfig, StateDecoderInput};
use crate::vlm::VlmOutput;
use crate::{PolicyError, Result};
use wog_nn::layers::Linear;
use wog_nn::{Path, Tensor};

#[derive(Debug)]
pub struct StateDecoder {
    fc1: Linear,
    fc2: Linear,
    pub dim: i64,
    input: StateDecoderInput,
}

impl StateDecoder {
    /// `vs`: the policy's `state_decoder` path; `z_dim`: the LM width; `keypoints`: the keypoint tower's map
    /// count (`vlm.keypoints`), if it has one.
    pub fn new(vs: Path, cfg: &StateDecoderConfig, z_dim: i64, keypoints: Option<i64>) -> Result<Self> {
        if cfg.dim < 1 || cfg.hidden < 1 {
            return Err(PolicyError::Config("state_decoder: dim and hidden must be ≥ 1".into()));
        }
        let in_dim = Self::in_dim(cfg, z_dim, keypoints)?;
        Ok(Self {
            fc1: Linear::new(&vs / "fc1", in_dim, cfg.hidden, true),
            fc2: Linear::new(&vs / "fc2", cfg.hidden, cfg.dim, true),
            dim: cfg.dim,
            input: cfg.input,
        })
    }

    fn in_dim(cfg: &StateDecoderConfig, z_dim: i64, keypoints: Option<i64>) -> Result<i64> {
        match (cfg.input, keypoints) {
            (StateDecoderInput::Z, _) => Ok(z_dim),
            (StateDecoderInput::Keypoints, Some(k)) => Ok(2 * k),
            (StateDecoderInput::Keypoints, None) => Err(PolicyError::Config(
                "state_decoder.input = \"keypoints\" reads the keypoint tower: set vlm.keypoints".into(),
            )),
        }
    }

    pub fn num_params(cfg: &StateDecoderConfig, z_dim: i64, keypoints: Option<i64>) -> Result<u64> {
        let in_dim = Self::in_dim(cfg, z_dim, keypoints)?;
        Ok(Linear::num_params(in_dim, cfg.hidden, true) + Linear::num_params(cfg.hidden, cfg.dim, true))
    }

    /// The VLM's output -> [b, dim], the predicted normalised state (from z or the keypoints, by `input`).
    pub fn forward(&self, out: &VlmOutput) -> Tensor {
        let x = match self.input {
            StateDecoderInput::Z => &out.z,
            StateDecoderInput::Keypoints => out.keypoints.as_ref().expect("checked at construction: a keypoint tower"),
        };
        self.fc2.forward(&self.fc1.forward(x).gelu("none"))
    }

    /// Mean squared error of the prediction against the normalised target [b, dim].
    pub fn loss(&self, out: &VlmOutput, target: &Tensor) -> Tensor {
        (self.forward(out) - target).square().mean(None)
    }
}
