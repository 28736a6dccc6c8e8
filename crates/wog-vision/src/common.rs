//! Pieces shared by the ViT encoders: which block's output to take, image checks and normalisation,
//! position-embedding resampling, and attention with the checkpoints' own projection names.

use crate::checkpoint::sub;
use crate::{input_err, Result};
use wog_nn::layers::Linear;
use wog_nn::{Kind, Path, Tensor};

/// Which hidden state a ViT returns.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum FeatureLayer {
    /// Output of the last block followed by the final norm (HF `last_hidden_state`).
    #[default]
    Last,
    /// Output of the second-to-last block, no final norm (OpenVLA / Prismatic: HF `hidden_states[-2]`,
    /// timm `get_intermediate_layers(n={depth - 2})`).
    Penultimate,
    /// Output of block `i` (0-based), no final norm (HF `hidden_states[i + 1]`).
    Block(usize),
}

impl FeatureLayer {
    /// Index of the last block to run, and whether the final norm follows it; `None` when out of range.
    pub fn resolve(self, depth: usize) -> Option<(usize, bool)> {
        match self {
            FeatureLayer::Last => depth.checked_sub(1).map(|i| (i, true)),
            FeatureLayer::Penultimate => depth.checked_sub(2).map(|i| (i, false)),
            FeatureLayer::Block(i) => (i < depth).then_some((i, false)),
        }
    }
}

/// Tokens of a ViT forward: `tokens` [batch, num_prefix + patches, dim], prefix = class + register tokens.
#[derive(Debug)]
pub struct VitOutput {
    /// [batch, num_prefix + patches, dim]
    pub tokens: Tensor,
    pub num_prefix: i64,
    /// Patch grid (rows, cols).
    pub grid: (i64, i64),
}

impl VitOutput {
    /// [batch, patches, dim]
    pub fn patch_tokens(&self) -> Tensor {
        let n = self.tokens.size()[1];
        self.tokens.narrow(1, self.num_prefix, n - self.num_prefix)
    }

    /// [batch, dim] (the first token), when there is a class token.
    pub fn cls_token(&self) -> Option<Tensor> {
        (self.num_prefix > 0).then(|| self.tokens.select(1, 0))
    }
}

/// Checks `t` is a float [batch, channels, H, W] with H, W ≥ `min_hw`.
pub fn check_image(what: &str, t: &Tensor, channels: i64, min_hw: i64) -> Result<()> {
    let s = t.size();
    if s.len() != 4 || s[1] != channels {
        return Err(input_err(what, format!("got shape {s:?}, expected [batch, {channels}, H, W]")));
    }
    if s[0] < 1 || s[2] < min_hw || s[3] < min_hw {
        return Err(input_err(what, format!("got shape {s:?}, expected batch ≥ 1 and H, W ≥ {min_hw}")));
    }
    if !matches!(t.kind(), Kind::Float | Kind::BFloat16 | Kind::Half | Kind::Double) {
        return Err(input_err(what, format!("got dtype {:?}, expected a float tensor", t.kind())));
    }
    Ok(())
}

/// (x - mean) / std per channel. `x`: [batch, C, H, W], `mean`/`std`: C values.
pub fn normalize(x: &Tensor, mean: &[f64], std: &[f64]) -> Tensor {
    let opts = (Kind::Float, x.device());
    let c = mean.len() as i64;
    let m = Tensor::from_slice(mean).to_kind(Kind::Float).to_device(x.device()).view([1, c, 1, 1]);
    let s = Tensor::from_slice(std).to_kind(Kind::Float).to_device(x.device()).view([1, c, 1, 1]);
    let _ = opts;
    ((x.to_kind(Kind::Float) - m) / s).to_kind(x.kind())
}

/// ImageNet mean / std (DINOv2).
pub const IMAGENET_MEAN: [f64; 3] = [0.485, 0.456, 0.406];
pub const IMAGENET_STD: [f64; 3] = [0.229, 0.224, 0.225];
/// SigLIP's mean / std.
pub const HALF: [f64; 3] = [0.5, 0.5, 0.5];

/// Bicubic resampling of a square grid of position embeddings, computed in f32 as transformers and timm do.
/// `pos`: [1, g*g, dim] -> [1, rows*cols, dim] (`align_corners=False`; `antialias` as the reference does).
pub fn resample_grid(pos: &Tensor, rows: i64, cols: i64, antialias: bool) -> Tensor {
    let (n, dim) = (pos.size()[1], pos.size()[2]);
    let g = (n as f64).sqrt().round() as i64;
    let kind = pos.kind();
    let grid = pos.to_kind(Kind::Float).reshape([1, g, g, dim]).permute([0, 3, 1, 2]);
    let out = if antialias {
        grid.internal_upsample_bicubic2d_aa([rows, cols], false, None, None)
    } else {
        grid.upsample_bicubic2d([rows, cols], false, None, None)
    };
    out.to_kind(kind).permute([0, 2, 3, 1]).reshape([1, rows * cols, dim])
}

/// Multi-head self-attention with separate q/k/v/o projections under arbitrary dotted names
/// (`attention.attention.query`, `attention.output.dense`, ...). Scale head_dim^-0.5.
#[derive(Debug)]
pub struct SelfAttention {
    pub q: Linear,
    pub k: Linear,
    pub v: Linear,
    pub o: Linear,
    pub heads: i64,
    /// q, k and v as one GEMM ([`SelfAttention::fuse_qkv`]); used while the three layers are in that form.
    qkv: std::cell::RefCell<Option<FusedQkv>>,
}

/// q, k and v's weights concatenated into one layer of the form the three are in.
#[derive(Debug)]
enum FusedQkv {
    Int8(wog_nn::int8::Int8Linear),
    Packed(wog_nn::onednn::PackedLinear),
}

impl SelfAttention {
    #[allow(clippy::too_many_arguments)]
    pub fn new(vs: &Path, names: [&str; 4], dim: i64, heads: i64, qkv_bias: bool) -> Self {
        Self {
            q: Linear::new(sub(vs, names[0]), dim, dim, qkv_bias),
            k: Linear::new(sub(vs, names[1]), dim, dim, qkv_bias),
            v: Linear::new(sub(vs, names[2]), dim, dim, qkv_bias),
            o: Linear::new(sub(vs, names[3]), dim, dim, true),
            heads,
            qkv: Default::default(),
        }
    }

    /// Once q, k and v are all int8 ([`Linear::quantize_int8`]) or all on oneDNN's prepacked f32 weights
    /// ([`Linear::prepack_f32`]), computes the three as one GEMM of that form over their concatenated weights (one
    /// kernel call, and for int8 one input quantisation, instead of three). Returns whether it fused; a later
    /// return of the layers to plain f32 stops the fused path too.
    pub fn fuse_qkv(&self) -> wog_nn::Result<bool> {
        let fused = if let (Some(rq), Some(rk), Some(rv)) =
            (self.q.int8_ranges(), self.k.int8_ranges(), self.v.int8_ranges())
        {
            let part = |l: &'_ Linear, r| (l.weight.shallow_clone(), l.bias.as_ref().map(Tensor::shallow_clone), r);
            let parts = [part(&self.q, rq), part(&self.k, rk), part(&self.v, rv)];
            let refs: Vec<_> = parts.iter().map(|(w, b, r)| (w, b.as_ref(), r)).collect();
            FusedQkv::Int8(wog_nn::int8::Int8Linear::fused(&refs)?)
        } else if [&self.q, &self.k, &self.v].iter().all(|l| l.is_prepacked()) {
            let w = Tensor::cat(&[&self.q.weight, &self.k.weight, &self.v.weight], 0);
            let bias = |l: &Linear| match &l.bias {
                Some(b) => b.shallow_clone(),
                None => Tensor::zeros([l.weight.size()[0]], (l.weight.kind(), l.weight.device())),
            };
            let b = Tensor::cat(&[bias(&self.q), bias(&self.k), bias(&self.v)], 0);
            FusedQkv::Packed(wog_nn::onednn::PackedLinear::new(&w, Some(&b))?)
        } else {
            return Ok(false);
        };
        *self.qkv.borrow_mut() = Some(fused);
        Ok(true)
    }

    pub fn num_params(dim: i64, qkv_bias: bool) -> u64 {
        3 * Linear::num_params(dim, dim, qkv_bias) + Linear::num_params(dim, dim, true)
    }

    /// [b, n, dim] -> [b, n, dim]
    pub fn forward(&self, x: &Tensor) -> Tensor {
        let (b, n, d) = x.size3().expect("[b, n, d]");
        let hd = d / self.heads;
        let split = |t: Tensor| t.view([b, n, self.heads, hd]).transpose(1, 2);
        let f32_cpu = x.kind() == wog_nn::Kind::Float && x.device() == wog_nn::Device::Cpu;
        let fused = match &*self.qkv.borrow() {
            Some(FusedQkv::Int8(f)) if f32_cpu && self.q.is_int8() => Some(f.forward(x)),
            Some(FusedQkv::Packed(f)) if f32_cpu && self.q.is_prepacked() => {
                Some(f.forward(x).unwrap_or_else(|e| panic!("{e}")))
            }
            _ => None,
        };
        let (q, k, v) = match fused {
            Some(y) => (split(y.narrow(-1, 0, d)), split(y.narrow(-1, d, d)), split(y.narrow(-1, 2 * d, d))),
            None => (split(self.q.forward(x)), split(self.k.forward(x)), split(self.v.forward(x))),
        };
        let y = Tensor::scaled_dot_product_attention(&q, &k, &v, None::<&Tensor>, 0.0, false, None, false);
        self.o.forward(&y.transpose(1, 2).reshape([b, n, d]))
    }
}

/// Per-channel scale `x * lambda` (DINOv2 LayerScale, timm `ls1.gamma` / OpenVLA `ls1.scale_factor`).
#[derive(Debug)]
pub struct LayerScale {
    pub scale: Tensor,
}

impl LayerScale {
    pub fn new(vs: &Path, name: &str, dim: i64, init: f64) -> Self {
        Self { scale: vs.var(name, &[dim], wog_nn::Init::Const(init)) }
    }

    /// [.., dim] -> [.., dim]
    pub fn forward(&self, x: &Tensor) -> Tensor {
        x * self.scale.to_kind(x.kind())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use wog_nn::{Device, VarStore};

    /// q, k and v fused into one GEMM answer what the three separate layers answer: as prepacked f32 (to f32
    /// rounding) and as int8 (to the int8 error of the separate int8 layers, which read the same ranges).
    #[test]
    fn fused_qkv_equals_the_three_layers_in_each_form() {
        wog_nn::manual_seed(5);
        let vs = VarStore::new(Device::Cpu);
        let names = ["q", "k", "v", "o"];
        let attn = SelfAttention::new(&vs.root(), names, 48, 4, true);
        wog_nn::no_grad(|| {
            for l in [&attn.q, &attn.k, &attn.v] {
                let mut b = l.bias.as_ref().unwrap().shallow_clone();
                b.copy_(&(Tensor::randn([48], (Kind::Float, Device::Cpu)) * 0.1));
            }
        });
        let x = Tensor::randn([2, 7, 48], (Kind::Float, Device::Cpu));
        let plain = attn.forward(&x);
        assert!(!attn.fuse_qkv().unwrap(), "plain f32 layers have nothing to fuse");

        for l in [&attn.q, &attn.k, &attn.v, &attn.o] {
            l.prepack_f32().unwrap();
        }
        let separate = attn.forward(&x);
        assert!(attn.fuse_qkv().unwrap(), "three prepacked layers fuse");
        let fused = attn.forward(&x);
        let d = f64::try_from((&fused - &plain).abs().max()).unwrap();
        assert!(d <= 1e-5, "prepacked fused q/k/v differ from plain f32 by {d}");
        assert!(f64::try_from((&fused - &separate).abs().max()).unwrap() <= 1e-5);

        for l in [&attn.q, &attn.k, &attn.v, &attn.o] {
            l.observe_int8();
        }
        attn.forward(&x);
        let ranges = [&attn.q, &attn.k, &attn.v, &attn.o].map(|l| l.observed_int8().unwrap());
        for (l, r) in [&attn.q, &attn.k, &attn.v, &attn.o].iter().zip(&ranges) {
            l.quantize_int8(r).unwrap();
        }
        let separate = attn.forward(&x);
        assert!(attn.fuse_qkv().unwrap(), "three int8 layers fuse");
        let fused = attn.forward(&x);
        let [e_sep, e_fused] = [&separate, &fused].map(|y| f64::try_from((y - &plain).abs().max()).unwrap());
        assert!(e_fused > 0.0 && e_fused < 0.1, "int8 fused q/k/v: {e_fused} from f32");
        assert!(e_fused <= 2.0 * e_sep + 1e-3, "fused int8 {e_fused} against separate {e_sep}");

        // Back to plain f32: the fused layer is left unused.
        for l in [&attn.q, &attn.k, &attn.v, &attn.o] {
            l.clear_int8();
        }
        let back = attn.forward(&x);
        assert!(f64::try_from((&back - &plain).abs().max()).unwrap() <= 1e-6);
    }
}
