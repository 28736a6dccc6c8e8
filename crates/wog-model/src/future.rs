//! The future encoder of stage I (paper §3.2, App. A): features of the future frames from frozen
//! vision foundation models, one linear projection per encoder into the Q-Former width, stacked, and
//! a Q-Former whose N = 16 queries compress them to the condition tokens O^c [batch, 16, 32].
//!
//! Frozen encoders are not part of this module (they live in [`crate::encoders::FrozenEncoders`], outside
//! the trainable store); this module sees their features, from the cache or computed on the fly.

use crate::config::FutureConfig;
use crate::query::{out_proj, QueryTransformer};
use crate::{PolicyError, Result};
use wog_nn::layers::{sinusoidal_embedding, LayerNorm, Linear};
use wog_nn::{Init, Path, Tensor};

/// Features of one frozen encoder for the future frames: [batch, frames, tokens, dim].
/// For per-frame encoders (DINOv2, SigLIP) `frames` = the future frames; for the Wan VAE it is the
/// latent frames of the clip [current, futures…] and `tokens` the latent positions (h·w).
pub type EncoderFeatures = Tensor;

#[derive(Debug)]
pub struct FutureEncoder {
    pub cfg: FutureConfig,
    /// One projection per encoder, `proj.<name>`: dim_e -> hidden.
    proj: Vec<(String, Linear)>,
    /// [num_encoders, hidden]: which encoder a token came from.
    type_embed: Tensor,
    /// [max_frames, hidden]: which (latent) frame a token came from.
    frame_embed: Tensor,
    ctx_norm: LayerNorm,
    qformer: QueryTransformer,
    out_proj: Linear,
}

/// Most frames any encoder can present (the VAE sees current + futures).
fn max_frames(cfg: &FutureConfig) -> i64 {
    cfg.num_frames as i64 + 1
}

/// Fixed (parameter-free) position of each token inside its frame, [tokens, hidden]: a 2-D sinusoid
/// (half the channels for the row, half for the column) when the tokens form a square grid, else 1-D.
/// The Q-Former's cross-attention is blind to token order, so without this it cannot tell where in
/// the frame a feature sits, and motion (where the scene goes between future frames) is invisible.
fn spatial_embedding(tokens: i64, hidden: i64, device: wog_nn::Device) -> Tensor {
    let idx = Tensor::arange(tokens, (wog_nn::Kind::Float, device));
    let g = (tokens as f64).sqrt().round() as i64;
    if g * g == tokens && hidden % 4 == 0 {
        let (row, col) = ((&idx / g as f64).floor(), idx.fmod(g as f64));
        let half = hidden / 2;
        Tensor::cat(&[sinusoidal_embedding(&row, half, 100.0), sinusoidal_embedding(&col, half, 100.0)], -1)
    } else {
        sinusoidal_embedding(&idx, hidden, 1000.0)
    }
}

impl FutureEncoder {
    /// `dims[i]`: feature width of `cfg.encoders[i]`.
    pub fn new(vs: Path, cfg: &FutureConfig, dims: &[i64]) -> Self {
        let q = &cfg.qformer;
        let h = q.hidden_size;
        let init = Init::Randn { mean: 0.0, stdev: 0.02 };
        let proj = cfg
            .encoders
            .iter()
            .zip(dims)
            .map(|(e, &d)| (e.name.clone(), Linear::new(&vs / "proj" / &e.name, d, h, true)))
            .collect();
        Self {
            cfg: cfg.clone(),
            proj,
            type_embed: vs.var("type_embed", &[cfg.encoders.len() as i64, h], init),
            frame_embed: vs.var("frame_embed", &[max_frames(cfg), h], init),
            ctx_norm: LayerNorm::new(&vs / "ctx_norm", h, 1e-6),
            qformer: QueryTransformer::new(
                &vs / "qformer",
                q.num_queries,
                h,
                h,
                q.num_layers,
                q.num_heads,
                q.mlp_ratio,
            ),
            out_proj: out_proj(&vs / "qformer" / "out_proj", h, q.out_dim),
        }
    }

    pub fn num_params(cfg: &FutureConfig, dims: &[i64]) -> u64 {
        let q = &cfg.qformer;
        let h = q.hidden_size;
        dims.iter().map(|&d| Linear::num_params(d, h, true)).sum::<u64>()
            + (cfg.encoders.len() as i64 * h + max_frames(cfg) * h) as u64
            + LayerNorm::num_params(h)
            + QueryTransformer::num_params(q.num_queries, h, h, q.num_layers, q.mlp_ratio)
            + Linear::num_params(h, q.out_dim, true)
    }

    /// Projected, typed and stacked tokens: features[i] [b, f_i, p_i, dim_i] -> [b, Σ f_i·p_i, hidden].
    pub fn stack(&self, features: &[EncoderFeatures]) -> Result<Tensor> {
        if features.len() != self.proj.len() {
            return Err(PolicyError::Input(format!(
                "future features: got {} encoders' features, expected {} ({})",
                features.len(),
                self.proj.len(),
                self.proj.iter().map(|p| p.0.as_str()).collect::<Vec<_>>().join(", ")
            )));
        }
        let mut parts = Vec::with_capacity(features.len());
        for (i, (f, (name, proj))) in features.iter().zip(&self.proj).enumerate() {
            let s = f.size();
            if s.len() != 4 || s[3] != proj.weight.size()[1] || s[1] > max_frames(&self.cfg) {
                return Err(PolicyError::Input(format!(
                    "future features of `{name}`: got shape {s:?}, expected [batch, frames ≤ {}, tokens, {}]",
                    max_frames(&self.cfg),
                    proj.weight.size()[1]
                )));
            }
            let (b, fr) = (s[0], s[1]);
            let f = match self.cfg.pool {
                Some(g) => {
                    let pooled = wog_nn::layers::pool_token_grid(&f.reshape([b * fr, s[2], s[3]]), g)?;
                    pooled.view([b, fr, -1, s[3]])
                }
                None => f.shallow_clone(),
            };
            let p = f.size()[2];
            let h = proj.weight.size()[0];
            let x = proj.forward(&f.to_kind(proj.weight.kind()))
                + spatial_embedding(p, h, f.device()).to_kind(proj.weight.kind()).view([1, 1, p, h])
                + self.type_embed.get(i as i64).view([1, 1, 1, -1])
                + self.frame_embed.narrow(0, 0, fr).view([1, fr, 1, -1]);
            parts.push(x.reshape([b, fr * p, -1]));
        }
        Ok(Tensor::cat(&parts, 1))
    }

    /// O^c [b, N, D] from the frozen encoders' features of the future frames.
    pub fn forward(&self, features: &[EncoderFeatures]) -> Result<Tensor> {
        let ctx = self.ctx_norm.forward(&self.stack(features)?);
        Ok(self.out_proj.forward(&self.qformer.forward(&ctx)))
    }
}
