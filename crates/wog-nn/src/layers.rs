//! Shared layers. Parameter names mirror the Hugging Face / timm checkpoints (`weight`, `bias`).

use crate::int8::{Int8Linear, Int8Ranges, Observer};
use crate::{Init, Kind, Path, Tensor};
use serde::{Deserialize, Serialize};
use std::cell::RefCell;

/// Standard transformer weight init: N(0, 0.02).
pub const INIT_STD: f64 = 0.02;

pub fn normal_init() -> Init {
    Init::Randn { mean: 0.0, stdev: INIT_STD }
}

/// y = x Wᵀ + b. `weight`: [out, in], `bias`: [out].
#[derive(Debug)]
pub struct Linear {
    pub weight: Tensor,
    pub bias: Option<Tensor>,
    /// Inference-only state: int8 (see [`crate::int8`]) or oneDNN's prepacked f32 weight (see
    /// [`crate::onednn`]); off unless a policy is set up to act.
    infer: RefCell<Inference>,
}

#[derive(Debug, Default)]
enum Inference {
    #[default]
    Off,
    /// f32 forward passes that record their activation ranges (calibration).
    Observing(Observer),
    /// The int8 layer, and the ranges it was built from (for a caller that fuses layers).
    On(Int8Linear, Int8Ranges),
    /// A copy of the weight in oneDNN's layout, for f32 inputs on the CPU.
    Packed(crate::onednn::PackedLinear),
}

impl Linear {
    pub fn new(vs: Path, in_dim: i64, out_dim: i64, bias: bool) -> Self {
        Self::with_init(vs, in_dim, out_dim, bias, normal_init())
    }

    pub fn with_init(vs: Path, in_dim: i64, out_dim: i64, bias: bool, init: Init) -> Self {
        let weight = vs.var("weight", &[out_dim, in_dim], init);
        let bias = bias.then(|| vs.var("bias", &[out_dim], Init::Const(0.0)));
        Self { weight, bias, infer: RefCell::default() }
    }

    /// Zero-initialised (DiT adaLN-Zero and final layers).
    pub fn zeros(vs: Path, in_dim: i64, out_dim: i64, bias: bool) -> Self {
        Self::with_init(vs, in_dim, out_dim, bias, Init::Const(0.0))
    }

    pub fn num_params(in_dim: i64, out_dim: i64, bias: bool) -> u64 {
        (in_dim * out_dim + if bias { out_dim } else { 0 }) as u64
    }

    /// [.., in] -> [.., out]. Computes in `x`'s dtype: f32 master weights are cast for a bf16 input
    /// (mixed precision; gradients flow back to the f32 weights). A layer switched to int8
    /// ([`Linear::quantize_int8`]) answers an f32 input with the int8 kernel.
    pub fn forward(&self, x: &Tensor) -> Tensor {
        match &mut *self.infer.borrow_mut() {
            Inference::Off => {}
            Inference::On(q, _) if x.kind() == Kind::Float => return q.forward(x),
            Inference::On(..) => {}
            Inference::Packed(p) if x.kind() == Kind::Float && x.device() == crate::Device::Cpu => {
                return p.forward(x).unwrap_or_else(|e| panic!("{e}"));
            }
            Inference::Packed(_) => {}
            Inference::Observing(obs) => {
                let y = self.forward_float(x);
                obs.record(x, &y);
                return y;
            }
        }
        self.forward_float(x)
    }

    /// act(self.forward(x)); a prepacked layer with an f32 input on the CPU applies a GELU inside its GEMM.
    pub fn forward_then(&self, x: &Tensor, act: Activation) -> Tensor {
        use crate::onednn::PostOp;
        let post = match act {
            Activation::Gelu => Some(PostOp::Gelu),
            Activation::GeluTanh => Some(PostOp::GeluTanh),
            _ => None,
        };
        if let (Inference::Packed(p), Some(post)) = (&*self.infer.borrow(), post) {
            if x.kind() == Kind::Float && x.device() == crate::Device::Cpu {
                return p.forward_then(x, post).unwrap_or_else(|e| panic!("{e}"));
            }
        }
        act.forward(&self.forward(x))
    }

    fn forward_float(&self, x: &Tensor) -> Tensor {
        if x.kind() == self.weight.kind() {
            x.linear(&self.weight, self.bias.as_ref())
        } else {
            let b = self.bias.as_ref().map(|b| b.to_kind(x.kind()));
            x.linear(&self.weight.to_kind(x.kind()), b.as_ref())
        }
    }
}

impl Linear {
    /// Starts recording the activation ranges of the following f32 forward passes (int8 calibration).
    pub fn observe_int8(&self) {
        *self.infer.borrow_mut() = Inference::Observing(Observer::default());
    }

    /// The ranges recorded since [`Linear::observe_int8`] (`None` before any call, or when not observing).
    pub fn observed_int8(&self) -> Option<Int8Ranges> {
        match &*self.infer.borrow() {
            Inference::Observing(o) => o.ranges(),
            _ => None,
        }
    }

    /// Answers f32 inputs with an int8 copy of the current weights at `ranges` from now on (CPU only).
    pub fn quantize_int8(&self, ranges: &Int8Ranges) -> crate::Result<()> {
        let q = Int8Linear::new(&self.weight, self.bias.as_ref(), ranges)?;
        *self.infer.borrow_mut() = Inference::On(q, ranges.clone());
        Ok(())
    }

    /// The ranges an int8 layer was built from (`None` while it computes in f32).
    pub fn int8_ranges(&self) -> Option<Int8Ranges> {
        match &*self.infer.borrow() {
            Inference::On(_, r) => Some(r.clone()),
            _ => None,
        }
    }

    /// Back to the f32 weights (ends calibration, int8 or prepacking).
    pub fn clear_int8(&self) {
        *self.infer.borrow_mut() = Inference::Off;
    }

    pub fn is_int8(&self) -> bool {
        matches!(&*self.infer.borrow(), Inference::On(..))
    }

    /// Answers f32 inputs on the CPU with oneDNN's GEMM on a prepacked copy of the current weights from now on
    /// (inference: later changes to the weights are not seen). Errors where libtorch lacks the ops.
    pub fn prepack_f32(&self) -> crate::Result<()> {
        let p = crate::onednn::PackedLinear::new(&self.weight, self.bias.as_ref())?;
        *self.infer.borrow_mut() = Inference::Packed(p);
        Ok(())
    }

    pub fn is_prepacked(&self) -> bool {
        matches!(&*self.infer.borrow(), Inference::Packed(_))
    }
}

/// LayerNorm with affine `weight`/`bias`.
#[derive(Debug)]
pub struct LayerNorm {
    pub weight: Tensor,
    pub bias: Option<Tensor>,
    pub dim: i64,
    pub eps: f64,
}

impl LayerNorm {
    pub fn new(vs: Path, dim: i64, eps: f64) -> Self {
        Self {
            weight: vs.var("weight", &[dim], Init::Const(1.0)),
            bias: Some(vs.var("bias", &[dim], Init::Const(0.0))),
            dim,
            eps,
        }
    }

    /// A LayerNorm without learnable parameters (DiT's pre-modulation norm).
    pub fn no_affine(dim: i64, eps: f64, device: crate::Device) -> Self {
        let ones = Tensor::ones([dim], (Kind::Float, device));
        Self { weight: ones, bias: None, dim, eps }
    }

    pub fn num_params(dim: i64) -> u64 {
        2 * dim as u64
    }

    /// [.., dim] -> [.., dim]
    pub fn forward(&self, x: &Tensor) -> Tensor {
        let w =
            if self.weight.kind() == x.kind() { self.weight.shallow_clone() } else { self.weight.to_kind(x.kind()) };
        let b = self.bias.as_ref().map(|b| b.to_kind(x.kind()));
        x.layer_norm([self.dim], Some(&w), b.as_ref(), self.eps, true)
    }
}

/// RMSNorm as in Llama: x / rms(x) * weight, computed in f32.
#[derive(Debug)]
pub struct RmsNorm {
    pub weight: Tensor,
    pub eps: f64,
}

impl RmsNorm {
    pub fn new(vs: Path, dim: i64, eps: f64) -> Self {
        Self { weight: vs.var("weight", &[dim], Init::Const(1.0)), eps }
    }

    pub fn num_params(dim: i64) -> u64 {
        dim as u64
    }

    /// [.., dim] -> [.., dim]
    pub fn forward(&self, x: &Tensor) -> Tensor {
        let kind = x.kind();
        let xf = x.to_kind(Kind::Float);
        let var = xf.pow_tensor_scalar(2).mean_dim(-1, true, Kind::Float);
        let normed = xf * (var + self.eps).rsqrt();
        normed.to_kind(kind) * self.weight.to_kind(kind)
    }
}

/// Token embedding table `weight`: [vocab, dim].
#[derive(Debug)]
pub struct Embedding {
    pub weight: Tensor,
}

impl Embedding {
    pub fn new(vs: Path, vocab: i64, dim: i64) -> Self {
        Self { weight: vs.var("weight", &[vocab, dim], normal_init()) }
    }

    /// [..] (i64 ids) -> [.., dim]
    pub fn forward(&self, ids: &Tensor) -> Tensor {
        Tensor::embedding(&self.weight, ids, -1, false, false)
    }
}

/// Point-wise activations used by the checkpoints we load.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum Activation {
    /// Exact (erf) GELU.
    #[default]
    Gelu,
    /// tanh-approximated GELU (`gelu_pytorch_tanh`).
    #[serde(alias = "gelu_pytorch_tanh", alias = "gelu_new")]
    GeluTanh,
    #[serde(alias = "swish")]
    Silu,
    QuickGelu,
    Relu,
}

impl Activation {
    pub fn forward(&self, x: &Tensor) -> Tensor {
        match self {
            Activation::Gelu => x.gelu("none"),
            Activation::GeluTanh => x.gelu("tanh"),
            Activation::Silu => x.silu(),
            Activation::QuickGelu => x * (x * 1.702).sigmoid(),
            Activation::Relu => x.relu(),
        }
    }
}

/// Two-layer MLP `fc1` -> act -> `fc2` (ViT / SigLIP / DiT naming).
#[derive(Debug)]
pub struct Mlp {
    pub fc1: Linear,
    pub fc2: Linear,
    pub act: Activation,
}

impl Mlp {
    pub fn new(vs: Path, dim: i64, hidden: i64, act: Activation) -> Self {
        Self::named(vs, "fc1", "fc2", dim, hidden, dim, act)
    }

    /// Same MLP under other parameter names (`mlp.fc1`/`mlp.fc2`, `intermediate.dense`/`output.dense`, ...).
    pub fn named(vs: Path, n1: &str, n2: &str, dim: i64, hidden: i64, out: i64, act: Activation) -> Self {
        Self { fc1: Linear::new(&vs / n1, dim, hidden, true), fc2: Linear::new(&vs / n2, hidden, out, true), act }
    }

    pub fn num_params(dim: i64, hidden: i64, out: i64) -> u64 {
        Linear::num_params(dim, hidden, true) + Linear::num_params(hidden, out, true)
    }

    /// [.., dim] -> [.., out]
    pub fn forward(&self, x: &Tensor) -> Tensor {
        self.fc2.forward(&self.fc1.forward_then(x, self.act))
    }
}

/// Sinusoidal embedding of a scalar (DiT timestep embedding, "frequency" half cos, half sin).
/// `t`: [batch] -> [batch, dim]
pub fn sinusoidal_embedding(t: &Tensor, dim: i64, max_period: f64) -> Tensor {
    let half = dim / 2;
    let device = t.device();
    let freqs = (Tensor::arange(half, (Kind::Float, device)) * (-(max_period.ln()) / half as f64)).exp();
    let args = t.to_kind(Kind::Float).unsqueeze(-1) * freqs.unsqueeze(0);
    let emb = Tensor::cat(&[args.cos(), args.sin()], -1);
    if dim % 2 == 1 {
        Tensor::cat(&[emb.shallow_clone(), emb.zeros_like().narrow(-1, 0, 1)], -1)
    } else {
        emb
    }
}

/// Average-pools a square grid of tokens to `out × out` (adaptive bins, as `torch.nn.AdaptiveAvgPool2d`):
/// `x` [batch, g·g, dim] -> [batch, out·out, dim], row-major like the input. A grid already at (or
/// under) `out × out` is returned as it is.
pub fn pool_token_grid(x: &Tensor, out: i64) -> crate::Result<Tensor> {
    let s = x.size();
    if s.len() != 3 {
        return Err(crate::NnError::Shape(format!("pool_token_grid: got shape {s:?}, expected [batch, tokens, dim]")));
    }
    let (b, p, d) = (s[0], s[1], s[2]);
    let g = (p as f64).sqrt().round() as i64;
    if g * g != p {
        return Err(crate::NnError::Shape(format!("pool_token_grid: {p} tokens are not a square grid")));
    }
    if out <= 0 {
        return Err(crate::NnError::Shape(format!("pool_token_grid: output grid {out} must be ≥ 1")));
    }
    if g <= out {
        return Ok(x.shallow_clone());
    }
    let grid = x.transpose(1, 2).reshape([b, d, g, g]);
    Ok(grid.adaptive_avg_pool2d([out, out]).reshape([b, d, out * out]).transpose(1, 2))
}
