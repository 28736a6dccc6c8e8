//! Small f32 kernels on plain row-major buffers, for inference paths whose tensors are too small for libtorch's
//! per-op cost to pay: the DiT's Euler steps at batch 1 are 4–16 rows of width 128–512, where one libtorch op
//! costs ~5 µs of dispatch and allocation against well under a microsecond of arithmetic (BENCHMARKS.md,
//! issue 14). The matrix product runs on AVX2 + FMA where the CPU has them (checked once, at run time) and on
//! portable loops otherwise; everything accumulates in f32.

use crate::layers::Linear;
use crate::{Kind, NnError, Result, Tensor};

/// A tensor's values as a flat row-major f32 vector (any float kind, any device).
pub fn to_vec(t: &Tensor) -> Result<Vec<f32>> {
    let t = t.detach().to_device(crate::Device::Cpu).to_kind(Kind::Float).contiguous().flatten(0, -1);
    Ok(Vec::<f32>::try_from(&t)?)
}

/// A linear layer's parameters copied out of the engine: `w` [out, in] row-major (libtorch's layout), `b` [out].
#[derive(Debug, Clone)]
pub struct DenseLinear {
    pub w: Vec<f32>,
    pub b: Option<Vec<f32>>,
    pub in_dim: usize,
    pub out_dim: usize,
}

impl DenseLinear {
    /// A copy of `l`'s weight and bias.
    pub fn from_linear(l: &Linear) -> Result<Self> {
        Self::from_parts(&l.weight, l.bias.as_ref())
    }

    /// From a weight [out, in] and an optional bias [out].
    pub fn from_parts(w: &Tensor, b: Option<&Tensor>) -> Result<Self> {
        let (out_dim, in_dim) =
            w.size2().map_err(|_| NnError::Shape(format!("weight {:?}: expected [out, in]", w.size())))?;
        let b = b.map(to_vec).transpose()?;
        if b.as_ref().is_some_and(|b| b.len() != out_dim as usize) {
            return Err(NnError::Shape(format!("bias of a [{out_dim}, {in_dim}] weight has another length")));
        }
        Ok(Self { w: to_vec(w)?, b, in_dim: in_dim as usize, out_dim: out_dim as usize })
    }

    /// y [rows, out] = x [rows, in] · wᵀ + b (y is overwritten).
    pub fn forward(&self, x: &[f32], y: &mut [f32]) {
        let rows = x.len() / self.in_dim;
        assert_eq!(x.len(), rows * self.in_dim, "x is not [rows, {}]", self.in_dim);
        assert_eq!(y.len(), rows * self.out_dim, "y is not [{rows}, {}]", self.out_dim);
        matmul_t(x, &self.w, rows, self.in_dim, self.out_dim, y);
        if let Some(b) = &self.b {
            for row in y.chunks_exact_mut(self.out_dim) {
                row.iter_mut().zip(b).for_each(|(y, b)| *y += b);
            }
        }
    }

    /// [`DenseLinear::forward`] into a new buffer.
    pub fn apply(&self, x: &[f32]) -> Vec<f32> {
        let mut y = vec![0.0; x.len() / self.in_dim * self.out_dim];
        self.forward(x, &mut y);
        y
    }
}

/// y [m, n] = x [m, k] · wᵀ, w [n, k] row-major.
pub fn matmul_t(x: &[f32], w: &[f32], m: usize, k: usize, n: usize, y: &mut [f32]) {
    assert!(
        x.len() >= m * k && w.len() >= n * k && y.len() >= m * n,
        "matmul_t: buffers shorter than [{m}, {k}] · [{n}, {k}]ᵀ"
    );
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
        // SAFETY: the CPU has AVX2 and FMA (checked just above); the lengths are checked above.
        unsafe { avx2::matmul_t(x, w, m, k, n, y) };
        return;
    }
    for i in 0..m {
        let xr = &x[i * k..(i + 1) * k];
        for j in 0..n {
            y[i * n + j] = dot(xr, &w[j * k..(j + 1) * k]);
        }
    }
}

/// Σ a·b with eight partial sums (the portable path).
fn dot(a: &[f32], b: &[f32]) -> f32 {
    let mut acc = [0.0f32; 8];
    let (ac, bc) = (a.chunks_exact(8), b.chunks_exact(8));
    let tail: f32 = ac.remainder().iter().zip(bc.remainder()).map(|(a, b)| a * b).sum();
    for (a, b) in ac.zip(bc) {
        for i in 0..8 {
            acc[i] += a[i] * b[i];
        }
    }
    acc.iter().sum::<f32>() + tail
}

#[cfg(target_arch = "x86_64")]
mod avx2 {
    use std::arch::x86_64::*;

    #[target_feature(enable = "avx2,fma")]
    unsafe fn hsum(v: __m256) -> f32 {
        let s = _mm_add_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps(v, 1));
        let s = _mm_add_ps(s, _mm_movehl_ps(s, s));
        let s = _mm_add_ss(s, _mm_shuffle_ps(s, s, 1));
        _mm_cvtss_f32(s)
    }

    /// Blocks of 4 rows × 2 output columns (8 accumulators of 8 lanes), the k tail in scalar; rows and
    /// columns left over take the same loop with fewer of either.
    ///
    /// # Safety
    /// The CPU has AVX2 and FMA; x ≥ m·k, w ≥ n·k and y ≥ m·n elements.
    #[target_feature(enable = "avx2,fma")]
    pub unsafe fn matmul_t(x: &[f32], w: &[f32], m: usize, k: usize, n: usize, y: &mut [f32]) {
        let k8 = k / 8 * 8;
        let (xp, wp, yp) = (x.as_ptr(), w.as_ptr(), y.as_mut_ptr());
        let mut i = 0;
        while i < m {
            let rows = (m - i).min(4);
            let mut j = 0;
            while j < n {
                let cols = (n - j).min(2);
                let mut acc = [[_mm256_setzero_ps(); 2]; 4];
                let mut p = 0;
                while p < k8 {
                    let w0 = _mm256_loadu_ps(wp.add(j * k + p));
                    let w1 = if cols == 2 { _mm256_loadu_ps(wp.add((j + 1) * k + p)) } else { w0 };
                    for (r, a) in acc.iter_mut().enumerate().take(rows) {
                        let xv = _mm256_loadu_ps(xp.add((i + r) * k + p));
                        a[0] = _mm256_fmadd_ps(xv, w0, a[0]);
                        a[1] = _mm256_fmadd_ps(xv, w1, a[1]);
                    }
                    p += 8;
                }
                for (r, a) in acc.iter().enumerate().take(rows) {
                    for (c, &v) in a.iter().enumerate().take(cols) {
                        let mut s = hsum(v);
                        for q in k8..k {
                            s += *xp.add((i + r) * k + q) * *wp.add((j + c) * k + q);
                        }
                        *yp.add((i + r) * n + j + c) = s;
                    }
                }
                j += cols;
            }
            i += rows;
        }
    }
}

/// LayerNorm of every row of x [rows, dim] in place (biased variance, as libtorch), then × weight + bias where
/// given ([dim] each).
pub fn layer_norm(x: &mut [f32], dim: usize, eps: f32, weight: Option<&[f32]>, bias: Option<&[f32]>) {
    for row in x.chunks_exact_mut(dim) {
        let mean = row.iter().sum::<f32>() / dim as f32;
        let var = row.iter().map(|v| (v - mean) * (v - mean)).sum::<f32>() / dim as f32;
        let inv = 1.0 / (var + eps).sqrt();
        for (i, v) in row.iter_mut().enumerate() {
            let mut t = (*v - mean) * inv;
            if let Some(w) = weight {
                t *= w[i];
            }
            if let Some(b) = bias {
                t += b[i];
            }
            *v = t;
        }
    }
}

/// GELU with the tanh approximation (libtorch's `gelu(approximate="tanh")`), in place.
pub fn gelu_tanh(x: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
        // SAFETY: the CPU has AVX2 and FMA (checked just above).
        unsafe { gelu_tanh_avx2(x) };
        return;
    }
    gelu_tanh_loop(x);
}

/// [`gelu_tanh`]'s loop, compiled for AVX2 + FMA so that it vectorises.
///
/// # Safety
/// The CPU has AVX2 and FMA.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn gelu_tanh_avx2(x: &mut [f32]) {
    gelu_tanh_loop(x)
}

#[inline(always)]
fn gelu_tanh_loop(x: &mut [f32]) {
    const C: f32 = 0.797_884_6; // sqrt(2 / π)
    for v in x.iter_mut() {
        let u = *v;
        *v = 0.5 * u * (1.0 + tanh(C * (u + 0.044715 * u * u * u)));
    }
}

/// tanh as 1 − 2 / (e^{2x} + 1) over [`exp`], without branches (so a loop of it vectorises, where libm's
/// `tanhf` is a call per element that cost the DiT's MLPs as much as their matrix products): within 2e-7 of
/// libm's everywhere (absolute; relative only away from 0).
#[inline(always)]
pub fn tanh(x: f32) -> f32 {
    // tanh(±10) is ±1 in f32; clamping keeps e^{2x} finite.
    1.0 - 2.0 / (exp(2.0 * x.clamp(-10.0, 10.0)) + 1.0)
}

/// e^x for x in [−87, 88] (Cephes' `expf`: x = n·ln 2 + r, a degree-6 polynomial in r, 2^n by the exponent
/// bits), branch-free. Relative error ~1e-7.
#[inline(always)]
pub fn exp(x: f32) -> f32 {
    let x = x.clamp(-87.0, 88.0);
    let n = (x * std::f32::consts::LOG2_E + 0.5).floor();
    let r = x - n * 0.693_359_4 + n * 2.121_944_4e-4;
    let mut p = 1.987_569_2e-4f32;
    for c in [1.398_2e-3, 8.333_452e-3, 4.166_579_6e-2, 0.166_666_65, 0.5] {
        p = p * r + c;
    }
    let y = p * r * r + r + 1.0;
    y * f32::from_bits(((n as i32 + 127) as u32) << 23)
}

/// SiLU, x·σ(x), in place.
pub fn silu(x: &mut [f32]) {
    for v in x.iter_mut() {
        *v /= 1.0 + (-*v).exp();
    }
}

/// Softmax attention of one batch row, every head: queries q [n, q_stride] (head h at columns h·hd..), keys
/// and values k, v [m, kv_stride] (head h likewise) -> out [n, heads·hd]. Scaled by 1/√hd, no mask.
#[allow(clippy::too_many_arguments)]
pub fn attention(
    q: &[f32],
    q_stride: usize,
    k: &[f32],
    v: &[f32],
    kv_stride: usize,
    n: usize,
    m: usize,
    heads: usize,
    hd: usize,
    out: &mut [f32],
) {
    let scale = 1.0 / (hd as f32).sqrt();
    let mut s = vec![0.0f32; m];
    let width = heads * hd;
    for h in 0..heads {
        for i in 0..n {
            let qi = &q[i * q_stride + h * hd..i * q_stride + (h + 1) * hd];
            let mut max = f32::NEG_INFINITY;
            for (j, sj) in s.iter_mut().enumerate() {
                let kj = &k[j * kv_stride + h * hd..j * kv_stride + (h + 1) * hd];
                *sj = qi.iter().zip(kj).map(|(a, b)| a * b).sum::<f32>() * scale;
                max = max.max(*sj);
            }
            let mut total = 0.0;
            for sj in s.iter_mut() {
                *sj = (*sj - max).exp();
                total += *sj;
            }
            let o = &mut out[i * width + h * hd..i * width + (h + 1) * hd];
            o.fill(0.0);
            for (j, sj) in s.iter().enumerate() {
                let p = sj / total;
                let vj = &v[j * kv_stride + h * hd..j * kv_stride + (h + 1) * hd];
                o.iter_mut().zip(vj).for_each(|(o, v)| *o += p * v);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::Device;

    fn rand(shape: &[i64]) -> Tensor {
        Tensor::randn(shape, (Kind::Float, Device::Cpu))
    }

    fn max_diff(a: &[f32], t: &Tensor) -> f32 {
        a.iter().zip(to_vec(t).unwrap()).map(|(a, b)| (a - b).abs()).fold(0.0, f32::max)
    }

    #[test]
    fn linear_equals_libtorch_at_every_remainder_of_rows_columns_and_width() {
        crate::manual_seed(1);
        for &(m, k, n) in &[(1, 8, 1), (4, 128, 512), (5, 13, 3), (7, 130, 9), (16, 512, 128), (3, 4, 2)] {
            let (x, w, b) = (rand(&[m, k]), rand(&[n, k]), rand(&[n]));
            let lin = DenseLinear::from_parts(&w, Some(&b)).unwrap();
            let ours = lin.apply(&to_vec(&x).unwrap());
            let d = max_diff(&ours, &x.linear(&w, Some(&b)));
            assert!(d < 1e-4 * (k as f32).sqrt(), "[{m}, {k}] x [{n}, {k}]: max diff {d}");
            let mut portable = vec![0.0; (m * n) as usize];
            for i in 0..m as usize {
                for j in 0..n as usize {
                    portable[i * n as usize + j] = dot(
                        &lin.w[j * k as usize..(j + 1) * k as usize],
                        &to_vec(&x).unwrap()[i * k as usize..(i + 1) * k as usize],
                    ) + lin.b.as_ref().unwrap()[j];
                }
            }
            let d = ours.iter().zip(&portable).map(|(a, b)| (a - b).abs()).fold(0.0, f32::max);
            assert!(d < 1e-4 * (k as f32).sqrt(), "the dispatched and portable paths differ by {d}");
        }
    }

    #[test]
    fn branch_free_exp_and_tanh_are_within_a_few_ulp_of_libm() {
        let (mut worst_exp, mut worst_tanh) = (0.0f32, 0.0f32);
        for i in -120_000..=120_000 {
            let x = i as f32 * 1e-4;
            worst_exp = worst_exp.max((exp(x) - x.exp()).abs() / x.exp());
            worst_tanh = worst_tanh.max((tanh(x) - x.tanh()).abs());
        }
        for x in [-80.0f32, -30.0, 30.0, 80.0] {
            worst_exp = worst_exp.max((exp(x) - x.exp()).abs() / x.exp());
        }
        assert!(worst_exp < 3e-7, "exp: relative error {worst_exp}");
        assert!(worst_tanh < 2e-7, "tanh: absolute error {worst_tanh}");
        assert_eq!((tanh(50.0), tanh(-50.0), tanh(0.0)), (1.0, -1.0, 0.0));
    }

    #[test]
    fn norms_activations_and_attention_equal_libtorch() {
        crate::manual_seed(2);
        let x = rand(&[6, 40]) * 3.0 + 1.0;
        let (w, b) = (rand(&[40]), rand(&[40]));
        let mut ours = to_vec(&x).unwrap();
        layer_norm(&mut ours, 40, 1e-6, Some(&to_vec(&w).unwrap()), Some(&to_vec(&b).unwrap()));
        assert!(max_diff(&ours, &x.layer_norm([40], Some(&w), Some(&b), 1e-6, true)) < 1e-5);
        let mut ours = to_vec(&x).unwrap();
        gelu_tanh(&mut ours);
        assert!(max_diff(&ours, &x.gelu("tanh")) < 1e-5);
        let mut ours = to_vec(&x).unwrap();
        silu(&mut ours);
        assert!(max_diff(&ours, &x.silu()) < 1e-5);

        // 3 heads of 8 over 5 queries and 7 keys, q / kv read out of wider rows (as from a fused projection).
        let (n, m, heads, hd) = (5i64, 7i64, 3i64, 8i64);
        let (q, kv) = (rand(&[n, 40]), rand(&[m, 2 * heads * hd + 4]));
        let view = |t: &Tensor, start: i64, rows: i64| {
            t.narrow(1, start, heads * hd).view([1, rows, heads, hd]).transpose(1, 2)
        };
        let want = Tensor::scaled_dot_product_attention(
            &view(&q, 0, n),
            &view(&kv, 0, m),
            &view(&kv, heads * hd, m),
            None::<&Tensor>,
            0.0,
            false,
            None,
            false,
        )
        .transpose(1, 2)
        .reshape([n, heads * hd]);
        let kvv = to_vec(&kv).unwrap();
        let stride = (2 * heads * hd + 4) as usize;
        let mut out = vec![0.0; (n * heads * hd) as usize];
        let (hd_, width) = (hd as usize, (heads * hd) as usize);
        attention(
            &to_vec(&q).unwrap(),
            40,
            &kvv,
            &kvv[width..],
            stride,
            n as usize,
            m as usize,
            heads as usize,
            hd_,
            &mut out,
        );
        assert!(max_diff(&out, &want) < 1e-5, "attention differs by {}", max_diff(&out, &want));
    }
}
