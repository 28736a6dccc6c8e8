//! The condition predictor of stage II (paper §3.3, App. A): learnable queries cross-attend the VLM's
//! last `k` (4) hidden states and are projected to the condition space, trained toward the frozen
//! future encoder's O^c with 1 − cosine similarity.
//!
//! Targets come in groups: one group `oc` of 16×32 for WoG, or one group per frozen encoder of its
//! full, uncompressed feature map for the "w/o future encoder" ablations.

use crate::config::PredictorConfig;
use crate::query::{out_proj, QueryTransformer};
use wog_nn::layers::{LayerNorm, Linear};
use wog_nn::{Kind, Path, Tensor};

/// One group of predicted tokens: name, token count, token width.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TargetGroup {
    pub name: String,
    pub tokens: i64,
    pub dim: i64,
}

#[derive(Debug)]
pub struct ConditionPredictor {
    pub cfg: PredictorConfig,
    pub groups: Vec<TargetGroup>,
    ctx_norm: LayerNorm,
    queries: QueryTransformer,
    heads: Vec<Linear>,
}

impl ConditionPredictor {
    /// `lm_dim`: width of the VLM's hidden states.
    pub fn new(vs: Path, cfg: &PredictorConfig, lm_dim: i64, groups: &[TargetGroup]) -> Self {
        let n: i64 = groups.iter().map(|g| g.tokens).sum();
        let h = cfg.hidden_size;
        Self {
            cfg: cfg.clone(),
            groups: groups.to_vec(),
            ctx_norm: LayerNorm::new(&vs / "ctx_norm", lm_dim, 1e-6),
            queries: QueryTransformer::new(&vs / "queries", n, h, lm_dim, cfg.num_layers, cfg.num_heads, cfg.mlp_ratio),
            heads: groups.iter().map(|g| out_proj(&vs / "out_proj" / &g.name, h, g.dim)).collect(),
        }
    }

    pub fn num_params(cfg: &PredictorConfig, lm_dim: i64, groups: &[TargetGroup]) -> u64 {
        let n: i64 = groups.iter().map(|g| g.tokens).sum();
        LayerNorm::num_params(lm_dim)
            + QueryTransformer::num_params(n, cfg.hidden_size, lm_dim, cfg.num_layers, cfg.mlp_ratio)
            + groups.iter().map(|g| Linear::num_params(cfg.hidden_size, g.dim, true)).sum::<u64>()
    }

    /// last_hidden [b, k, lm_dim] (the VLM's last k positions) -> one [b, tokens_g, dim_g] per group.
    pub fn forward(&self, last_hidden: &Tensor) -> Vec<Tensor> {
        let q = self.queries.forward(&self.ctx_norm.forward(last_hidden));
        let mut out = Vec::with_capacity(self.groups.len());
        let mut start = 0;
        for (g, head) in self.groups.iter().zip(&self.heads) {
            out.push(head.forward(&q.narrow(1, start, g.tokens)));
            start += g.tokens;
        }
        out
    }
}

/// 1 − cosine similarity per token, averaged over tokens, over samples where `weight` [b] is 1.
/// pred, target: [b, n, d]. Returns (loss scalar, per-token cosine [n] averaged over weighted samples).
pub fn cosine_loss(pred: &Tensor, target: &Tensor, weight: &Tensor) -> (Tensor, Tensor) {
    let cos = Tensor::cosine_similarity(&pred.to_kind(Kind::Float), &target.to_kind(Kind::Float), -1, 1e-8);
    let w = weight.to_kind(Kind::Float).unsqueeze(-1);
    let denom = w.sum(Kind::Float).clamp_min(1.0);
    let per_token = (&cos * &w).sum_dim_intlist(0, false, Kind::Float) / &denom;
    let loss = ((cos.ones_like() - &cos) * &w).mean_dim(-1, false, Kind::Float).sum(Kind::Float) / denom;
    (loss, per_token.detach())
}
