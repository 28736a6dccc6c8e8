//! Learnable-query transformers, shared by the Q-Former (future encoder) and the condition predictor.
//! A block is pre-norm: self-attention among the queries, cross-attention to a context, MLP.

use wog_nn::attention::{Attention, AttnConfig, AttnNames};
use wog_nn::layers::{Activation, LayerNorm, Linear, Mlp};
use wog_nn::{Init, Path, Tensor};

#[derive(Debug)]
pub(crate) struct QueryBlock {
    norm1: LayerNorm,
    self_attn: Attention,
    norm2: LayerNorm,
    cross_attn: Attention,
    norm3: LayerNorm,
    mlp: Mlp,
}

impl QueryBlock {
    pub(crate) fn new(vs: Path, dim: i64, ctx_dim: i64, heads: i64, mlp_ratio: f64) -> Self {
        Self {
            norm1: LayerNorm::new(&vs / "norm1", dim, 1e-6),
            self_attn: Attention::new(&vs / "self_attn", AttnConfig::self_attn(dim, heads), AttnNames::PROJ),
            norm2: LayerNorm::new(&vs / "norm2", dim, 1e-6),
            cross_attn: Attention::new(
                &vs / "cross_attn",
                AttnConfig::cross_attn(dim, ctx_dim, heads),
                AttnNames::PROJ,
            ),
            norm3: LayerNorm::new(&vs / "norm3", dim, 1e-6),
            mlp: Mlp::new(&vs / "mlp", dim, (dim as f64 * mlp_ratio) as i64, Activation::Gelu),
        }
    }

    pub(crate) fn num_params(dim: i64, ctx_dim: i64, mlp_ratio: f64) -> u64 {
        3 * LayerNorm::num_params(dim)
            + AttnConfig::self_attn(dim, 1).num_params()
            + AttnConfig::cross_attn(dim, ctx_dim, 1).num_params()
            + Mlp::num_params(dim, (dim as f64 * mlp_ratio) as i64, dim)
    }

    /// q [b, n, dim], ctx [b, m, ctx_dim] -> [b, n, dim]
    pub(crate) fn forward(&self, q: &Tensor, ctx: &Tensor) -> Tensor {
        let q = q + self.self_attn.forward_self(&self.norm1.forward(q), None);
        let q = &q + self.cross_attn.forward_cross(&self.norm2.forward(&q), ctx, None);
        &q + self.mlp.forward(&self.norm3.forward(&q))
    }
}

/// N learnable queries → L query blocks over a context → final norm → output projection per group.
#[derive(Debug)]
pub(crate) struct QueryTransformer {
    /// [1, n, dim]
    query_tokens: Tensor,
    layers: Vec<QueryBlock>,
    norm: LayerNorm,
}

impl QueryTransformer {
    pub(crate) fn new(vs: Path, n: i64, dim: i64, ctx_dim: i64, layers: i64, heads: i64, mlp_ratio: f64) -> Self {
        Self {
            query_tokens: vs.var("query_tokens", &[1, n, dim], Init::Randn { mean: 0.0, stdev: 0.02 }),
            layers: (0..layers).map(|i| QueryBlock::new(&vs / "layers" / i, dim, ctx_dim, heads, mlp_ratio)).collect(),
            norm: LayerNorm::new(&vs / "norm", dim, 1e-6),
        }
    }

    pub(crate) fn num_params(n: i64, dim: i64, ctx_dim: i64, layers: i64, mlp_ratio: f64) -> u64 {
        (n * dim) as u64 + layers as u64 * QueryBlock::num_params(dim, ctx_dim, mlp_ratio) + LayerNorm::num_params(dim)
    }

    /// ctx [b, m, ctx_dim] -> [b, n, dim]
    pub(crate) fn forward(&self, ctx: &Tensor) -> Tensor {
        let b = ctx.size()[0];
        let mut q = self.query_tokens.expand([b, -1, -1], false).to_kind(ctx.kind());
        for l in &self.layers {
            q = l.forward(&q, ctx);
        }
        self.norm.forward(&q)
    }
}

/// Linear output projection, `out_proj`.
pub(crate) fn out_proj(vs: Path, dim: i64, out: i64) -> Linear {
    Linear::new(vs, dim, out, true)
}
