//! Objectives and the one place that decides which parameters train.
//!
//! | objective            | head conditions | condition loss          | future encoder |
//! |----------------------|-----------------|-------------------------|----------------|
//! | stage I (L_I)        | [z; O^c]        | –                       | trains         |
//! | stage II (L_II)      | [z]             | 1 − cos(pred, O^c)      | frozen         |
//! | vanilla              | [z]             | –                       | unused         |
//! | no-cotrain stage II  | [z]             | –                       | unused         |
//! | w/o future encoder   | [z]             | 1 − cos(pred, features) | unused         |

use serde::{Deserialize, Serialize};
use wog_nn::Tensor;

/// What one training step optimises. Presets set these in TOML.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Objective {
    /// Stage I: the DiT cross-attends [z; O^c] and the future encoder (projections + Q-Former) trains.
    #[serde(default)]
    pub future_in_head: bool,
    /// Train the condition predictor toward its target (the predictor's `target`: O^c or full features).
    #[serde(default)]
    pub condition_loss: bool,
    #[serde(default = "one")]
    pub flow_weight: f64,
    #[serde(default = "one")]
    pub condition_weight: f64,
    /// Weight of the state decoder's loss (a model with `state_decoder`; its data names the target).
    #[serde(default = "one")]
    pub state_weight: f64,
    /// Keep the VLM's vision towers frozen (the LM and projector still train).
    #[serde(default)]
    pub freeze_vision: bool,
    /// Keep the whole VLM frozen (a head-only probe).
    #[serde(default)]
    pub freeze_vlm: bool,
}

fn one() -> f64 {
    1.0
}

impl Objective {
    pub fn stage1() -> Self {
        Self { future_in_head: true, condition_loss: false, ..Self::vanilla() }
    }
    pub fn stage2() -> Self {
        Self { condition_loss: true, ..Self::vanilla() }
    }
    pub fn vanilla() -> Self {
        Self {
            future_in_head: false,
            condition_loss: false,
            flow_weight: 1.0,
            condition_weight: 1.0,
            state_weight: 1.0,
            freeze_vision: false,
            freeze_vlm: false,
        }
    }

    /// Whether the frozen future features are needed for this objective.
    pub fn needs_future(&self) -> bool {
        self.future_in_head || self.condition_loss
    }

    /// The single rule for which parameters receive updates, by variable name.
    pub fn trainable(&self, name: &str) -> bool {
        let top = name.split('.').next().unwrap_or("");
        match top {
            // Projections + Q-Former: trained in stage I only, frozen afterwards.
            "future" => self.future_in_head,
            "predictor" => self.condition_loss,
            "head" => true,
            "state_decoder" => self.state_weight > 0.0,
            "vlm" if self.freeze_vlm => false,
            "vlm" => !(self.freeze_vision && name.starts_with("vlm.vision_backbone.")),
            _ => false,
        }
    }
}

/// Losses of one step.
#[derive(Debug)]
pub struct LossOutput {
    /// The optimised scalar: flow_weight·flow + condition_weight·condition + state_weight·state.
    pub total: Tensor,
    /// Rectified-flow velocity MSE over supervised action entries.
    pub flow: Tensor,
    /// 1 − cos toward the target (present when the objective has a condition loss).
    pub condition: Option<Tensor>,
    /// MSE of the state decoder toward the normalised state target (a model with `state_decoder`).
    pub state: Option<Tensor>,
    /// [tokens]: cosine between predicted and target condition per query token (detached).
    pub condition_cos_per_token: Option<Tensor>,
}
