//! Convolutions: 2-D (patch embeddings, Wan-VAE spatial resampling and 1×1 attention projections) and 3-D
//! (Wan-VAE video convolutions). Parameter names `weight`/`bias` as in PyTorch's `nn.Conv2d`/`nn.Conv3d`.

use crate::layers::normal_init;
use crate::{Init, Path, Tensor};

/// 2-D convolution. `weight`: [out, in, kh, kw], `bias`: [out].
#[derive(Debug)]
pub struct Conv2d {
    pub weight: Tensor,
    pub bias: Option<Tensor>,
    pub stride: [i64; 2],
    pub padding: [i64; 2],
}

impl Conv2d {
    pub fn new(
        vs: Path,
        in_ch: i64,
        out_ch: i64,
        kernel: [i64; 2],
        stride: [i64; 2],
        padding: [i64; 2],
        bias: bool,
    ) -> Self {
        Self::with_init(vs, in_ch, out_ch, kernel, stride, padding, bias, normal_init())
    }

    /// The same with the weight drawn from `init` (e.g. He-normal for a ReLU network trained from scratch).
    #[allow(clippy::too_many_arguments)]
    pub fn with_init(
        vs: Path,
        in_ch: i64,
        out_ch: i64,
        kernel: [i64; 2],
        stride: [i64; 2],
        padding: [i64; 2],
        bias: bool,
        init: Init,
    ) -> Self {
        let weight = vs.var("weight", &[out_ch, in_ch, kernel[0], kernel[1]], init);
        let bias = bias.then(|| vs.var("bias", &[out_ch], Init::Const(0.0)));
        Self { weight, bias, stride, padding }
    }

    /// A patch embedding: kernel = stride = `patch`, no padding.
    pub fn patchify(vs: Path, in_ch: i64, out_ch: i64, patch: i64) -> Self {
        Self::new(vs, in_ch, out_ch, [patch, patch], [patch, patch], [0, 0], true)
    }

    pub fn num_params(in_ch: i64, out_ch: i64, kernel: [i64; 2], bias: bool) -> u64 {
        (out_ch * in_ch * kernel[0] * kernel[1] + if bias { out_ch } else { 0 }) as u64
    }

    /// [b, in, h, w] -> [b, out, h', w']. Computes in `x`'s dtype (weights cast when they differ).
    pub fn forward(&self, x: &Tensor) -> Tensor {
        let (w, b) = cast(&self.weight, self.bias.as_ref(), x);
        x.conv2d(&w, b.as_ref(), self.stride, self.padding, [1, 1], 1)
    }
}

/// 3-D convolution over [time, height, width]. `weight`: [out, in, kt, kh, kw], `bias`: [out].
#[derive(Debug)]
pub struct Conv3d {
    pub weight: Tensor,
    pub bias: Option<Tensor>,
    pub stride: [i64; 3],
    pub padding: [i64; 3],
}

impl Conv3d {
    pub fn new(
        vs: Path,
        in_ch: i64,
        out_ch: i64,
        kernel: [i64; 3],
        stride: [i64; 3],
        padding: [i64; 3],
        bias: bool,
    ) -> Self {
        let weight = vs.var("weight", &[out_ch, in_ch, kernel[0], kernel[1], kernel[2]], normal_init());
        let bias = bias.then(|| vs.var("bias", &[out_ch], Init::Const(0.0)));
        Self { weight, bias, stride, padding }
    }

    pub fn num_params(in_ch: i64, out_ch: i64, kernel: [i64; 3], bias: bool) -> u64 {
        (out_ch * in_ch * kernel[0] * kernel[1] * kernel[2] + if bias { out_ch } else { 0 }) as u64
    }

    /// Kernel size [kt, kh, kw].
    pub fn kernel(&self) -> [i64; 3] {
        let s = self.weight.size();
        [s[2], s[3], s[4]]
    }

    /// [b, in, t, h, w] -> [b, out, t', h', w']. Computes in `x`'s dtype (weights cast when they differ).
    pub fn forward(&self, x: &Tensor) -> Tensor {
        let (w, b) = cast(&self.weight, self.bias.as_ref(), x);
        x.conv3d(&w, b.as_ref(), self.stride, self.padding, [1, 1, 1], 1)
    }
}

fn cast(w: &Tensor, b: Option<&Tensor>, x: &Tensor) -> (Tensor, Option<Tensor>) {
    if w.kind() == x.kind() {
        (w.shallow_clone(), b.map(|b| b.shallow_clone()))
    } else {
        (w.to_kind(x.kind()), b.map(|b| b.to_kind(x.kind())))
    }
}
