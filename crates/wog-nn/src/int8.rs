//! Int8 inference for [`Linear`](crate::layers::Linear) layers on the CPU: fbgemm's u8 × s8 GEMM as libtorch
//! exposes it (`_wrapped_linear_prepack` / `_wrapped_quantized_linear_prepacked`), the path PyTorch's own
//! static post-training quantisation takes.
//!
//! What the kernel computes, and what this module adds around it:
//! - **weights**: s8 with one scale per tensor; **activations**: u8 with one scale and zero point per tensor, for the
//!   input *and* the output (the kernel requantises its result before returning f32).
//! - the ranges are *static*, measured by running the f32 layer on real inputs first ([`Observer`],
//!   [`Int8Ranges`]): a policy is calibrated once on a few dozen frames of its own data (`wog quantize`), then acts
//!   with those ranges;
//! - two exact rescalings make the per-tensor kernel behave per channel ([`Int8Linear`]): SmoothQuant's migration
//!   of the inputs' channel spread into the weights, and a per-row scale shared by the weight and output levels.
//!
//! The result differs from f32 by that rounding: DINOv2-S's features come out 6.5 % (relative L2) from f32's
//! (BENCHMARKS.md, inference). It is an opt-in inference dtype whose closed-loop effect is measured, never the
//! default, and never used while training.

use crate::cpu::to_vec;
use crate::{Device, Kind, NnError, Result, Tensor};
use serde::{Deserialize, Serialize};

/// A span of values to quantise to u8.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Range {
    pub min: f32,
    pub max: f32,
}

impl Range {
    /// Asymmetric u8 quantisation parameters (scale, zero point) covering this range and 0 (so that 0 is exact,
    /// as the padding-free GEMM needs).
    pub fn u8_params(self) -> (f64, i64) {
        let lo = (self.min as f64).min(0.0);
        let hi = (self.max as f64).max(0.0);
        let scale = ((hi - lo) / 255.0).max(1e-8);
        let zp = (-lo / scale).round().clamp(0.0, 255.0) as i64;
        (scale, zp)
    }
}

/// What a layer saw during calibration, per channel: the min and max of each input feature and of each output
/// feature over every token of every call.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Int8Ranges {
    pub input_min: Vec<f32>,
    pub input_max: Vec<f32>,
    pub output_min: Vec<f32>,
    pub output_max: Vec<f32>,
}

/// Accumulates [`Int8Ranges`] over the f32 forward passes of one layer.
#[derive(Debug, Default)]
pub struct Observer {
    /// [in] / [out] running min and max.
    seen: Option<[Tensor; 4]>,
}

fn channel_min_max(t: &Tensor) -> (Tensor, Tensor) {
    let c = *t.size().last().expect("a feature axis");
    t.detach().to_kind(Kind::Float).reshape([-1, c]).aminmax(Some(0), false)
}

impl Observer {
    /// Records one call: `x` [.., in] the input, `y` [.., out] the f32 output.
    pub fn record(&mut self, x: &Tensor, y: &Tensor) {
        let _g = crate::no_grad_guard();
        let (xl, xh) = channel_min_max(x);
        let (yl, yh) = channel_min_max(y);
        self.seen = Some(match self.seen.take() {
            None => [xl, xh, yl, yh],
            Some([a, b, c, d]) => [a.minimum(&xl), b.maximum(&xh), c.minimum(&yl), d.maximum(&yh)],
        });
    }

    pub fn ranges(&self) -> Option<Int8Ranges> {
        self.seen.as_ref().map(|[a, b, c, d]| Int8Ranges {
            input_min: to_vec(a).expect("f32 vector"),
            input_max: to_vec(b).expect("f32 vector"),
            output_min: to_vec(c).expect("f32 vector"),
            output_max: to_vec(d).expect("f32 vector"),
        })
    }
}

/// SmoothQuant's migration strength: how much of the activations' channel spread moves into the weights
/// (0.7 measured best of 0.3 / 0.5 / 0.7 on DINOv2-S's features).
pub const SMOOTH_ALPHA: f64 = 0.7;

/// An inference-only int8 copy of a linear layer: weights pre-packed for fbgemm, activation ranges fixed.
///
/// Two exact rescalings spread the kernel's 256 levels over where the values are (what per-channel
/// quantisation would do, with a kernel that takes one scale per tensor):
/// - input channel k is divided by `smooth[k]` = max|x_k|^α / max|w_·k|^(1−α) and the weight's column k
///   multiplied by it (SmoothQuant's migration, α = [`SMOOTH_ALPHA`]): the few wide channels of a ViT's
///   activations stop setting the step of all the others;
/// - output row n of the weight and the bias are divided by `col[n]` (the geometric mean of the row's largest
///   weight and its largest calibrated output) and the kernel's output multiplied by it again, so the rows share
///   the weights' and the output's 256 levels evenly.
///
/// Clipping the calibrated ranges (a shrink of 0.7) made the features 3x worse: the outliers matter.
#[derive(Debug)]
pub struct Int8Linear {
    packed: Tensor,
    /// [in]: 1 / smooth.
    inv_smooth: Tensor,
    in_scale: Tensor,
    in_zp: Tensor,
    out_scale: Tensor,
    out_zp: Tensor,
    /// [out]: the rows' scales the kernel's output is multiplied by.
    col: Tensor,
    out_features: i64,
}

impl Int8Linear {
    /// Packs `weight` [out, in] (and `bias` [out]) for the CPU kernel with the calibrated `ranges`.
    pub fn new(weight: &Tensor, bias: Option<&Tensor>, ranges: &Int8Ranges) -> Result<Self> {
        if weight.device() != Device::Cpu {
            return Err(NnError::Shape("int8 linear: the fbgemm kernel runs on the CPU only".into()));
        }
        let _g = crate::no_grad_guard();
        let w = weight.detach().to_kind(Kind::Float);
        let (out_features, in_features) = (w.size()[0], w.size()[1]);
        let vec = |v: &[f32], n: i64, what: &str| -> Result<Tensor> {
            if v.len() as i64 != n {
                return Err(NnError::Shape(format!("int8 ranges: {what} has {} values, the layer {n}", v.len())));
            }
            Ok(Tensor::from_slice(v))
        };
        let (xl, xh) = (vec(&ranges.input_min, in_features, "input")?, vec(&ranges.input_max, in_features, "input")?);
        let (yl, yh) =
            (vec(&ranges.output_min, out_features, "output")?, vec(&ranges.output_max, out_features, "output")?);
        let positive = |t: Tensor| t.where_self(&t.gt(1e-8), &t.ones_like());
        let x_abs = xl.abs().maximum(&xh.abs());
        let w_abs = w.abs().amax([0], false);
        let smooth = positive(
            positive(x_abs).pow_tensor_scalar(SMOOTH_ALPHA) / positive(w_abs).pow_tensor_scalar(1.0 - SMOOTH_ALPHA),
        );
        let w_s = &w * smooth.unsqueeze(0);
        // Between the weight rows' scale (the weight's resolution) and the outputs' (the output's): their
        // geometric mean measured best on DINOv2-S (vision features 6.5 % from f32 against 7.4 % and 14 %).
        let w_row = positive(w_s.abs().amax([1], false));
        let y_row = positive(yl.abs().maximum(&yh.abs()));
        let col = (w_row * y_row).sqrt();
        let w_eq = &w_s / col.unsqueeze(1);
        let b_eq = match bias {
            Some(b) => b.detach().to_kind(Kind::Float) / &col,
            None => Tensor::zeros([out_features], (Kind::Float, Device::Cpu)),
        };
        let scalar_f = |v: f64| Tensor::from(v as f32);
        let scalar_i = |v: i64| Tensor::from(v);
        let packed = Tensor::f_internal_wrapped_linear_prepack(&w_eq, &scalar_f(1.0 / 127.0), &scalar_i(0), &b_eq)?;
        let span = |lo: Tensor, hi: Tensor| Range {
            min: lo.min().double_value(&[]) as f32,
            max: hi.max().double_value(&[]) as f32,
        };
        let (is, iz) = span(&xl / &smooth, &xh / &smooth).u8_params();
        let (os, oz) = span(&yl / &col, &yh / &col).u8_params();
        Ok(Self {
            packed,
            inv_smooth: smooth.reciprocal(),
            in_scale: scalar_f(is),
            in_zp: scalar_i(iz),
            out_scale: scalar_f(os),
            out_zp: scalar_i(oz),
            col,
            out_features,
        })
    }

    /// One int8 layer computing several layers that read the same input (a ViT's q, k and v), their outputs
    /// concatenated: one GEMM instead of several. `parts`: (weight [out_i, in], bias, ranges) each.
    pub fn fused(parts: &[(&Tensor, Option<&Tensor>, &Int8Ranges)]) -> Result<Self> {
        let Some(first) = parts.first() else { return Err(NnError::Shape("int8 fused: no layers".into())) };
        let w = Tensor::cat(&parts.iter().map(|p| p.0.detach()).collect::<Vec<_>>(), 0);
        let b = Tensor::cat(
            &parts
                .iter()
                .map(|p| match p.1 {
                    Some(b) => b.detach(),
                    None => Tensor::zeros([p.0.size()[0]], (Kind::Float, Device::Cpu)),
                })
                .collect::<Vec<_>>(),
            0,
        );
        let mut r = first.2.clone();
        for p in &parts[1..] {
            r.input_min.iter_mut().zip(&p.2.input_min).for_each(|(a, b)| *a = a.min(*b));
            r.input_max.iter_mut().zip(&p.2.input_max).for_each(|(a, b)| *a = a.max(*b));
            r.output_min.extend_from_slice(&p.2.output_min);
            r.output_max.extend_from_slice(&p.2.output_max);
        }
        Self::new(&w, Some(&b), &r)
    }

    /// [.., in] (f32) -> [.., out] (f32)
    pub fn forward(&self, x: &Tensor) -> Tensor {
        let x = if x.dim() < 2 { x.unsqueeze(0) } else { x.shallow_clone() };
        let y = (x * &self.inv_smooth).internal_wrapped_quantized_linear_prepacked(
            &self.in_scale,
            &self.in_zp,
            &self.packed,
            &self.out_scale,
            &self.out_zp,
            self.out_features,
        );
        y * &self.col
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn int8_linear_follows_f32_within_quantisation_error_and_is_not_f32() {
        let opts = (Kind::Float, Device::Cpu);
        // Deterministic stand-ins for N(0, 1) draws (the tests of a binary share libtorch's global RNG).
        let mut seed = 0.0;
        let mut randn = |shape: &[i64]| {
            seed += 1.0;
            let n: i64 = shape.iter().product();
            ((Tensor::arange(n, opts) + seed * 1000.0) * 12.9898).sin().multiply_scalar(43758.5453).frac().view(shape)
                * 3.4641
                - 1.7320
        };
        // Rows of very different magnitude, and inputs with two wide channels (as a ViT's normalised
        // activations have): the two rescalings must keep the small rows and the narrow channels accurate.
        let w = randn(&[96, 64]) * Tensor::linspace(0.01, 1.0, 96, opts).unsqueeze(1);
        let b = randn(&[96]) * 0.1;
        let wide = Tensor::ones([64], opts).index_fill(0, &Tensor::from_slice(&[3i64, 40]), 20.0);
        let calib = randn(&[4, 20, 64]) * &wide;
        let mut obs = Observer::default();
        obs.record(&calib, &calib.linear(&w, Some(&b)));
        let q = Int8Linear::new(&w, Some(&b), &obs.ranges().unwrap()).unwrap();
        let x = randn(&[2, 20, 64]) * 0.9 * &wide;
        let (want, got) = (x.linear(&w, Some(&b)), q.forward(&x));
        assert_eq!(got.size(), want.size());
        let rel = |a: &Tensor, b: &Tensor| (a - b).norm().double_value(&[]) / b.norm().double_value(&[]);
        let e = rel(&got, &want);
        assert!(e > 1e-5, "the int8 path returned the f32 result ({e})");
        // Plain per-tensor quantisation of input, weight and output (what the kernel does without the two
        // rescalings), emulated in f32: the rescalings share the 256 levels between the rows, so the small rows
        // must come out far better than there, at a small cost to the large ones.
        let fake = |t: &Tensor, r: Range, levels: f64| {
            let (lo, hi) = ((r.min as f64).min(0.0), (r.max as f64).max(0.0));
            let step = (hi - lo) / levels;
            ((t.clamp(lo, hi) - lo) / step).round() * step + lo
        };
        let span = |t: &Tensor| Range { min: t.min().double_value(&[]) as f32, max: t.max().double_value(&[]) as f32 };
        let wm = w.abs().max().double_value(&[]) as f32;
        let wq = fake(&w, Range { min: -wm, max: wm }, 254.0);
        let naive =
            fake(&fake(&x, span(&calib), 255.0).linear(&wq, Some(&b)), span(&calib.linear(&w, Some(&b))), 255.0);
        let e_naive = rel(&naive, &want);
        assert!(e < 0.03 && e < 2.0 * e_naive, "int8 relative error {e}, plain per-tensor {e_naive}");
        // The smallest rows (1 % of the largest) stay accurate relative to their own size.
        let small = rel(&got.narrow(-1, 0, 8), &want.narrow(-1, 0, 8));
        let small_naive = rel(&naive.narrow(-1, 0, 8), &want.narrow(-1, 0, 8));
        assert!(small < 0.1 && small < 0.3 * small_naive, "small rows: {small}, plain per-tensor {small_naive}");
        // Ranges of another layer's shape are refused.
        let mut other = obs.ranges().unwrap();
        other.input_min.pop();
        assert!(Int8Linear::new(&w, Some(&b), &other).is_err());
    }

    #[test]
    fn u8_params_cover_zero_and_the_range() {
        let (s, z) = Range { min: -1.0, max: 3.0 }.u8_params();
        assert!((s - 4.0 / 255.0).abs() < 1e-9 && z == 64, "{s} {z}");
        let (s, z) = Range { min: 0.5, max: 2.0 }.u8_params();
        assert!((s - 2.0 / 255.0).abs() < 1e-9 && z == 0, "{s} {z}");
    }
}
