//! Multi-head attention: self- and cross-attention, grouped-query heads, fused or separate projections.

use crate::layers::Linear;
use crate::{Path, Tensor};

/// Parameter names of the projections, so each checkpoint family loads without renaming.
#[derive(Debug, Clone, Copy)]
pub struct AttnNames<'a> {
    /// `Some("qkv")` for a fused [3·dim, dim] projection (timm); then `q`, `k`, `v` are ignored.
    pub qkv: Option<&'a str>,
    pub q: &'a str,
    pub k: &'a str,
    pub v: &'a str,
    pub o: &'a str,
}

impl AttnNames<'static> {
    /// `q_proj`, `k_proj`, `v_proj`, `out_proj` (SigLIP, CLIP, BLIP-2 style, wog's own modules).
    pub const PROJ: AttnNames<'static> = AttnNames { qkv: None, q: "q_proj", k: "k_proj", v: "v_proj", o: "out_proj" };
    /// Llama / Qwen2: `o_proj` for the output.
    pub const LLAMA: AttnNames<'static> = AttnNames { qkv: None, q: "q_proj", k: "k_proj", v: "v_proj", o: "o_proj" };
    /// timm ViT: fused `qkv` and `proj`.
    pub const TIMM: AttnNames<'static> = AttnNames { qkv: Some("qkv"), q: "", k: "", v: "", o: "proj" };
}

/// Shape of one attention layer.
#[derive(Debug, Clone, Copy)]
pub struct AttnConfig {
    /// Width of the queries' stream (and of the output).
    pub dim: i64,
    /// Width of the keys/values' stream (= `dim` for self-attention).
    pub kv_dim: i64,
    pub num_heads: i64,
    /// Number of key/value heads (< `num_heads` for grouped-query attention).
    pub num_kv_heads: i64,
    pub head_dim: i64,
    pub qkv_bias: bool,
    pub out_bias: bool,
}

impl AttnConfig {
    pub fn self_attn(dim: i64, num_heads: i64) -> Self {
        Self {
            dim,
            kv_dim: dim,
            num_heads,
            num_kv_heads: num_heads,
            head_dim: dim / num_heads,
            qkv_bias: true,
            out_bias: true,
        }
    }

    pub fn cross_attn(dim: i64, kv_dim: i64, num_heads: i64) -> Self {
        Self { kv_dim, ..Self::self_attn(dim, num_heads) }
    }

    pub fn num_params(&self) -> u64 {
        let q = self.num_heads * self.head_dim;
        let kv = self.num_kv_heads * self.head_dim;
        Linear::num_params(self.dim, q, self.qkv_bias)
            + 2 * Linear::num_params(self.kv_dim, kv, self.qkv_bias)
            + Linear::num_params(q, self.dim, self.out_bias)
    }
}

#[derive(Debug)]
enum Proj {
    Fused(Linear),
    Separate { q: Linear, k: Linear, v: Linear },
}

/// Multi-head attention with optional grouped-query heads.
#[derive(Debug)]
pub struct Attention {
    proj: Proj,
    pub o: Linear,
    pub cfg: AttnConfig,
}

impl Attention {
    pub fn new(vs: Path, cfg: AttnConfig, names: AttnNames) -> Self {
        let q_out = cfg.num_heads * cfg.head_dim;
        let kv_out = cfg.num_kv_heads * cfg.head_dim;
        let proj = match names.qkv {
            Some(n) => Proj::Fused(Linear::new(&vs / n, cfg.dim, q_out + 2 * kv_out, cfg.qkv_bias)),
            None => Proj::Separate {
                q: Linear::new(&vs / names.q, cfg.dim, q_out, cfg.qkv_bias),
                k: Linear::new(&vs / names.k, cfg.kv_dim, kv_out, cfg.qkv_bias),
                v: Linear::new(&vs / names.v, cfg.kv_dim, kv_out, cfg.qkv_bias),
            },
        };
        let o = Linear::new(&vs / names.o, q_out, cfg.dim, cfg.out_bias);
        Self { proj, o, cfg }
    }

    /// Projects to heads. `x`: [b, n, dim], `ctx`: [b, m, kv_dim] ->
    /// q [b, heads, n, hd], k/v [b, kv_heads, m, hd].
    pub fn project(&self, x: &Tensor, ctx: &Tensor) -> (Tensor, Tensor, Tensor) {
        match &self.proj {
            Proj::Fused(qkv) => {
                // Fused weights are self-attention's: q, k and v all come from x.
                let y = qkv.forward(x);
                let (q_out, kv_out) =
                    (self.cfg.num_heads * self.cfg.head_dim, self.cfg.num_kv_heads * self.cfg.head_dim);
                (
                    self.heads(y.narrow(-1, 0, q_out), self.cfg.num_heads),
                    self.heads(y.narrow(-1, q_out, kv_out), self.cfg.num_kv_heads),
                    self.heads(y.narrow(-1, q_out + kv_out, kv_out), self.cfg.num_kv_heads),
                )
            }
            Proj::Separate { q, .. } => {
                let (k, v) = self.project_kv(ctx);
                (self.heads(q.forward(x), self.cfg.num_heads), k, v)
            }
        }
    }

    /// [b, n, heads·hd] -> [b, heads, n, hd]
    fn heads(&self, t: Tensor, heads: i64) -> Tensor {
        let (b, n) = (t.size()[0], t.size()[1]);
        t.view([b, n, heads, self.cfg.head_dim]).transpose(1, 2)
    }

    /// Attends projected heads and applies the output projection.
    /// `mask`: boolean, broadcastable to [b, heads, n, m], true = attend.
    pub fn attend(&self, q: &Tensor, k: &Tensor, v: &Tensor, mask: Option<&Tensor>, causal: bool) -> Tensor {
        let (b, _, n, _) = q.size4().expect("q is [b, h, n, d]");
        let gqa = self.cfg.num_kv_heads != self.cfg.num_heads;
        let (k, v) = if gqa {
            let rep = self.cfg.num_heads / self.cfg.num_kv_heads;
            (k.repeat_interleave_self_int(rep, 1, None), v.repeat_interleave_self_int(rep, 1, None))
        } else {
            (k.shallow_clone(), v.shallow_clone())
        };
        let y = Tensor::scaled_dot_product_attention(q, &k, &v, mask, 0.0, causal && mask.is_none(), None, false);
        self.o.forward(&y.transpose(1, 2).reshape([b, n, self.cfg.num_heads * self.cfg.head_dim]))
    }

    /// The q, k and v projections as one [q + 2·kv, dim] weight (and bias), for a caller that runs the same
    /// self-attention many times ([`Attention::forward_self_fused`]): one matmul instead of three.
    pub fn fused_qkv(&self) -> (Tensor, Option<Tensor>) {
        match &self.proj {
            Proj::Fused(qkv) => (qkv.weight.shallow_clone(), qkv.bias.as_ref().map(Tensor::shallow_clone)),
            Proj::Separate { q, k, v } => {
                let w = Tensor::cat(&[&q.weight, &k.weight, &v.weight], 0).detach();
                let b = match (&q.bias, &k.bias, &v.bias) {
                    (Some(a), Some(b), Some(c)) => Some(Tensor::cat(&[a, b, c], 0).detach()),
                    _ => None,
                };
                (w, b)
            }
        }
    }

    /// [`Attention::forward_self`] with the projections of [`Attention::fused_qkv`]. `x`: [b, n, dim] -> [b, n, dim].
    pub fn forward_self_fused(&self, x: &Tensor, qkv: &(Tensor, Option<Tensor>)) -> Tensor {
        let y = x.linear(&qkv.0, qkv.1.as_ref());
        let (q_out, kv_out) = (self.cfg.num_heads * self.cfg.head_dim, self.cfg.num_kv_heads * self.cfg.head_dim);
        let q = self.heads(y.narrow(-1, 0, q_out), self.cfg.num_heads);
        let k = self.heads(y.narrow(-1, q_out, kv_out), self.cfg.num_kv_heads);
        let v = self.heads(y.narrow(-1, q_out + kv_out, kv_out), self.cfg.num_kv_heads);
        self.attend(&q, &k, &v, None, false)
    }

    /// Self-attention. `x`: [b, n, dim] -> [b, n, dim].
    pub fn forward_self(&self, x: &Tensor, mask: Option<&Tensor>) -> Tensor {
        let (q, k, v) = self.project(x, x);
        self.attend(&q, &k, &v, mask, false)
    }

    /// Cross-attention. `x`: [b, n, dim], `ctx`: [b, m, kv_dim] -> [b, n, dim].
    pub fn forward_cross(&self, x: &Tensor, ctx: &Tensor, mask: Option<&Tensor>) -> Tensor {
        let (q, k, v) = self.project(x, ctx);
        self.attend(&q, &k, &v, mask, false)
    }

    /// The keys and values of a context, to reuse over several queries of the same context
    /// ([`Attention::forward_cross_kv`]). `ctx`: [b, m, kv_dim] -> k/v [b, kv_heads, m, hd].
    pub fn project_kv(&self, ctx: &Tensor) -> (Tensor, Tensor) {
        let kv_out = self.cfg.num_kv_heads * self.cfg.head_dim;
        let (k, v) = match &self.proj {
            Proj::Fused(qkv) => {
                let y = qkv.forward(ctx);
                let q_out = self.cfg.num_heads * self.cfg.head_dim;
                (y.narrow(-1, q_out, kv_out), y.narrow(-1, q_out + kv_out, kv_out))
            }
            Proj::Separate { k, v, .. } => (k.forward(ctx), v.forward(ctx)),
        };
        (self.heads(k, self.cfg.num_kv_heads), self.heads(v, self.cfg.num_kv_heads))
    }

    /// Cross-attention to keys/values from [`Attention::project_kv`]. `x`: [b, n, dim] -> [b, n, dim].
    pub fn forward_cross_kv(&self, x: &Tensor, k: &Tensor, v: &Tensor, mask: Option<&Tensor>) -> Tensor {
        let q = match &self.proj {
            Proj::Fused(qkv) => qkv.forward(x).narrow(-1, 0, self.cfg.num_heads * self.cfg.head_dim),
            Proj::Separate { q, .. } => q.forward(x),
        };
        self.attend(&self.heads(q, self.cfg.num_heads), k, v, mask, false)
    }

    /// The output of attending to a single key/value token, whatever the queries: softmax over one key is
    /// exactly 1, so the result is the output projection of that value. `v` [b, kv_heads, 1, hd] (from
    /// [`Attention::project_kv`]) -> [b, 1, dim].
    pub fn single_token_output(&self, v: &Tensor) -> Tensor {
        let b = v.size()[0];
        let rep = self.cfg.num_heads / self.cfg.num_kv_heads;
        let v = if rep > 1 { v.repeat_interleave_self_int(rep, 1, None) } else { v.shallow_clone() };
        self.o.forward(&v.transpose(1, 2).reshape([b, 1, self.cfg.num_heads * self.cfg.head_dim]))
    }
}

/// Rotary position embedding tables (Llama, "rotate_half" convention of HF).
#[derive(Debug)]
pub struct Rope {
    inv_freq: Tensor,
}

impl Rope {
    /// `head_dim` rotated with base `theta`.
    pub fn new(head_dim: i64, theta: f64, device: crate::Device) -> Self {
        let idx = Tensor::arange_start_step(0, head_dim, 2, (crate::Kind::Double, device));
        let inv_freq = (idx * (-theta.ln() / head_dim as f64)).exp().to_kind(crate::Kind::Float);
        Self { inv_freq }
    }

    /// `positions`: [b, n] (i64) -> (cos, sin) each [b, 1, n, head_dim].
    pub fn tables(&self, positions: &Tensor) -> (Tensor, Tensor) {
        let freqs = positions.to_kind(crate::Kind::Float).unsqueeze(-1) * self.inv_freq.to_device(positions.device());
        let emb = Tensor::cat(&[&freqs, &freqs], -1).unsqueeze(1);
        (emb.cos(), emb.sin())
    }

    /// Applies the rotation to `x`: [b, heads, n, head_dim].
    pub fn apply(x: &Tensor, cos: &Tensor, sin: &Tensor) -> Tensor {
        let hd = x.size()[3];
        let x1 = x.narrow(-1, 0, hd / 2);
        let x2 = x.narrow(-1, hd / 2, hd / 2);
        let rot = Tensor::cat(&[-x2, x1], -1);
        let (cos, sin) = (cos.to_kind(x.kind()), sin.to_kind(x.kind()));
        x * cos + rot * sin
    }
}
