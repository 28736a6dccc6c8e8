//! A checkpoint's `norm_stats.json`: how the trainer normalised actions (and a state input), so inference
//! un-normalises chunks into the robot's units and normalises states exactly as training did.

use crate::{Checkpoint, PolicyError, Result};
use serde::{Deserialize, Serialize};
use wog_data::{FeatureStats, NormMode};

/// The normalisation a checkpoint carries (`norm_stats.json`).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct ActionNorm {
    pub dataset: String,
    pub action_key: String,
    pub mode: NormMode,
    pub stats: FeatureStats,
    /// The state input's feature and statistics, for a policy trained with `data.sample.state_key`
    /// (absent in RGB-only checkpoints, which read as before).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub state: Option<StateNorm>,
}

/// How a checkpoint's state input was normalised (same mode as its actions).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct StateNorm {
    pub key: String,
    pub stats: FeatureStats,
}

impl ActionNorm {
    /// The checkpoint's `norm_stats.json` (None when it has none: its chunks stay normalised).
    pub fn from_checkpoint(ck: &Checkpoint) -> Result<Option<Self>> {
        let Some(text) = ck.read_text("norm_stats.json")? else { return Ok(None) };
        serde_json::from_str(&text).map(Some).map_err(|e| {
            PolicyError::Checkpoint(format!(
                "{}: not a valid norm_stats.json ({e})",
                ck.dir.join("norm_stats.json").display()
            ))
        })
    }

    /// Un-normalises rows of actions in place.
    pub fn unnormalise(&self, x: &mut [f32]) -> Result<()> {
        wog_data::norm::unnormalise(&self.stats, self.mode, None, x).map_err(|e| PolicyError::Norm(e.to_string()))
    }

    /// Normalises rows of raw state inputs in place, as training did.
    pub fn normalise_state(&self, x: &mut [f32]) -> Result<()> {
        let s = self.state.as_ref().ok_or_else(|| PolicyError::Norm("this checkpoint has no state input".into()))?;
        wog_data::norm::normalise(&s.stats, self.mode, None, x).map_err(|e| PolicyError::Norm(e.to_string()))
    }
}
