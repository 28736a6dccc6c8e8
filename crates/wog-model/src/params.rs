//! Parameter counts of a policy config per box of Figure 2 (`wog params`), analytic: nothing is allocated.

use crate::config::{ConditionTarget, PolicyConfig};
use crate::encoders;
use crate::future::FutureEncoder;
use crate::head::DitHead;
use crate::predictor::{ConditionPredictor, TargetGroup};
use crate::state_decoder::StateDecoder;
use crate::Result;

/// Parameter counts per box of Figure 2, computed from the config alone (nothing is allocated, so the
/// paper-size presets can be counted on any machine).
#[derive(Debug, Clone, PartialEq)]
pub struct ParamCount {
    /// One entry per VLM vision tower.
    pub vision: Vec<u64>,
    pub projector: u64,
    /// The LM body (`model.*`), without the LM head.
    pub lm: u64,
    /// The LM head a causal-LM checkpoint carries (not used by the policy).
    pub lm_head: u64,
    pub cognition: u64,
    /// The keypoint tower (`vlm.keypoints`; 0 without one).
    pub keypoints: u64,
    /// The training-only state decoder (`state_decoder`; 0 without one).
    pub state_decoder: u64,
    pub future: u64,
    pub head: u64,
    pub predictor: u64,
    /// The frozen encoders of the future branch (not trained, not saved with the policy).
    pub frozen: u64,
}

impl ParamCount {
    /// What the policy's VLM allocates: towers + projector + LM body + cognition token + keypoint tower.
    pub fn vlm(&self) -> u64 {
        self.vision.iter().sum::<u64>() + self.projector + self.lm + self.cognition + self.keypoints
    }
    /// An OpenVLA-style checkpoint of this VLM: towers + projector + LM with its head.
    pub fn openvla_checkpoint(&self) -> u64 {
        self.vision.iter().sum::<u64>() + self.projector + self.lm + self.lm_head
    }
    /// All trainable parameters of the policy.
    pub fn trainable(&self) -> u64 {
        self.vlm() + self.future + self.head + self.predictor + self.state_decoder
    }
}

/// Counts every module of a config analytically.
pub fn count_params(cfg: &PolicyConfig) -> Result<ParamCount> {
    let vision: Vec<u64> = cfg.vlm.vision.iter().map(encoders::encoder_num_params).collect::<Result<_>>()?;
    let vision_dim: i64 = cfg
        .vlm
        .vision
        .iter()
        .map(|s| encoders::encoder_shape(s, cfg.vlm.image_size).map(|x| x.0))
        .sum::<Result<i64>>()?;
    let lm_cfg = encoders::lm_config(&cfg.vlm.lm)?;
    let d = lm_cfg.hidden_size;
    let image_tokens = match cfg.vlm.vision.first() {
        Some(s) => {
            cfg.vlm.cameras
                * crate::vlm::lm_image_tokens(encoders::encoder_shape(s, cfg.vlm.image_size)?.1, cfg.vlm.vision_pool)
        }
        None => 0,
    };
    let mut dims = Vec::new();
    let mut groups = Vec::new();
    let mut frozen = 0;
    for spec in &cfg.future.encoders {
        let size = spec.image_size.unwrap_or(cfg.vlm.image_size);
        let (dim, tokens) = encoders::encoder_shape(spec, size)?;
        dims.push(dim);
        groups.push(TargetGroup { name: spec.name.clone(), tokens: tokens * cfg.future.num_frames as i64, dim });
        frozen += encoders::encoder_num_params(spec)?;
    }
    if cfg.predictor.target == ConditionTarget::Compressed {
        groups = vec![TargetGroup {
            name: "oc".into(),
            tokens: cfg.future.qformer.num_queries,
            dim: cfg.future.qformer.out_dim,
        }];
    }
    Ok(ParamCount {
        vision,
        projector: crate::vlm::Projector::num_params(cfg.vlm.projector, vision_dim, d),
        lm: lm_cfg.num_params_model(),
        lm_head: lm_cfg.num_params() - lm_cfg.num_params_model(),
        cognition: d as u64,
        keypoints: cfg.vlm.keypoints.as_ref().map_or(0, |k| crate::keypoints::KeypointTower::num_params(k, d)),
        state_decoder: match &cfg.state_decoder {
            Some(c) => StateDecoder::num_params(c, d, cfg.vlm.keypoints.as_ref().map(|k| k.keypoints))?,
            None => 0,
        },
        future: FutureEncoder::num_params(&cfg.future, &dims),
        head: DitHead::num_params(
            &cfg.head,
            d,
            cfg.future.qformer.out_dim,
            cfg.future.qformer.num_queries,
            image_tokens,
        ),
        predictor: ConditionPredictor::num_params(&cfg.predictor, d, &groups),
        frozen,
    })
}
