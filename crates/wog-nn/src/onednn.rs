//! oneDNN's prepacked f32 linear: the weight reordered once into oneDNN's blocked layout
//! (`mkldnn::_reorder_linear_weight`), then every call a GEMM on it (`mkldnn::_linear_pointwise`), the pair
//! PyTorch's CPU inductor uses for frozen weights. libtorch's own `linear` repacks the weight inside MKL's sgemm
//! at every call: for the DINOv2-S tower at 82 tokens that packing was ~13 % of a chunk's profile (issue 14), and
//! the prepacked GEMMs ran the tower's 48 matrix products ~20 % faster (BENCHMARKS.md). tch's generated API does
//! not reach these ops; csrc/linear.cpp calls them through libtorch's dispatcher.

use crate::{Device, Kind, NnError, Result, Tensor};
use std::ffi::{c_char, c_int, c_void, CStr};

extern "C" {
    fn wog_nn_string_free(s: *mut c_char);
    fn wog_nn_onednn_linear_available() -> c_int;
    fn wog_nn_onednn_linear_pack(weight: *mut c_void, out: *mut *mut c_void) -> *mut c_char;
    fn wog_nn_onednn_linear(
        x: *mut c_void,
        packed: *mut c_void,
        bias: *mut c_void,
        post: *const c_char,
        algorithm: *const c_char,
        out: *mut *mut c_void,
    ) -> *mut c_char;
}

/// A point-wise function oneDNN applies to a GEMM's output as it writes it, instead of a second pass over the
/// tensor (the DINOv2-S MLP's hidden activations are 82 × 1536 a layer).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PostOp {
    None,
    /// Exact (erf) GELU, what `Tensor::gelu("none")` computes.
    Gelu,
    /// tanh-approximated GELU, `Tensor::gelu("tanh")`.
    GeluTanh,
}

impl PostOp {
    /// The op's attribute and algorithm as `mkldnn::_linear_pointwise` names them.
    fn names(self) -> (&'static CStr, Option<&'static CStr>) {
        match self {
            PostOp::None => (c"none", None),
            PostOp::Gelu => (c"gelu", Some(c"none")),
            PostOp::GeluTanh => (c"gelu", Some(c"tanh")),
        }
    }
}

/// The shim's result: NULL and a new tensor, or an error string (freed here).
fn take(what: &str, err: *mut c_char, out: *mut c_void) -> Result<Tensor> {
    if !err.is_null() {
        // SAFETY: the shim returns NULL or a NUL-terminated malloc'd string it gives up.
        let msg = unsafe { CStr::from_ptr(err) }.to_string_lossy().trim().to_string();
        unsafe { wog_nn_string_free(err) };
        return Err(NnError::Shape(format!("oneDNN {what}: {msg}")));
    }
    // SAFETY: on success `out` is a new'd `at::Tensor*` whose ownership passes to the tch::Tensor.
    Ok(unsafe { Tensor::from_ptr(out as *mut _) })
}

/// Whether this libtorch has the two ops (it is built with oneDNN).
pub fn available() -> bool {
    // SAFETY: a query with no arguments.
    unsafe { wog_nn_onednn_linear_available() != 0 }
}

/// A linear layer's weight in oneDNN's layout, and its bias: y = x Wᵀ + b for f32 x on the CPU.
#[derive(Debug)]
pub struct PackedLinear {
    packed: Tensor,
    bias: Option<Tensor>,
}

impl PackedLinear {
    /// Packs a copy of weight [out, in] (and bias [out]); both are read as f32 on the CPU.
    pub fn new(weight: &Tensor, bias: Option<&Tensor>) -> Result<Self> {
        if !available() {
            return Err(NnError::Shape("this libtorch has no oneDNN linear ops".into()));
        }
        let w = weight.detach().to_device(Device::Cpu).to_kind(Kind::Float).contiguous();
        let mut out = std::ptr::null_mut();
        // SAFETY: `w` is a live tensor for the call; the shim writes `out` only on success.
        let err = unsafe { wog_nn_onednn_linear_pack(w.as_ptr() as *mut c_void, &mut out) };
        let packed = take("weight reorder", err, out)?;
        let bias = bias.map(|b| b.detach().to_device(Device::Cpu).to_kind(Kind::Float).contiguous());
        Ok(Self { packed, bias })
    }

    /// x [.., in] f32 (CPU) -> [.., out].
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.forward_then(x, PostOp::None)
    }

    /// x [.., in] f32 (CPU) -> post(x Wᵀ + b) [.., out], the post-op fused into the GEMM.
    pub fn forward_then(&self, x: &Tensor, post: PostOp) -> Result<Tensor> {
        let x = x.contiguous();
        let bias = self.bias.as_ref().map_or(std::ptr::null_mut(), |b| b.as_ptr() as *mut c_void);
        let (attr, algorithm) = post.names();
        let mut out = std::ptr::null_mut();
        // SAFETY: x, the packed weight and the bias are live tensors for the call; the names are static C strings.
        let err = unsafe {
            wog_nn_onednn_linear(
                x.as_ptr() as *mut c_void,
                self.packed.as_ptr() as *mut c_void,
                bias,
                attr.as_ptr(),
                algorithm.map_or(std::ptr::null(), |a| a.as_ptr()),
                &mut out,
            )
        };
        take("linear", err, out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_prepacked_linear_equals_libtorch_at_every_leading_shape() {
        assert!(available(), "the PyPI libtorch is built with oneDNN");
        crate::manual_seed(3);
        let (w, b) =
            (Tensor::randn([48, 40], (Kind::Float, Device::Cpu)), Tensor::randn([48], (Kind::Float, Device::Cpu)));
        for bias in [Some(&b), None] {
            let p = PackedLinear::new(&w, bias).unwrap();
            for shape in [vec![5, 40], vec![1, 82, 40], vec![2, 3, 40]] {
                let x = Tensor::randn(shape.as_slice(), (Kind::Float, Device::Cpu));
                let (ours, want) = (p.forward(&x).unwrap(), x.linear(&w, bias));
                assert_eq!(ours.size(), want.size());
                let d = f64::try_from((ours - want).abs().max()).unwrap();
                assert!(d < 1e-4, "{shape:?}: differs by {d}");
            }
        }
        let e = p_err();
        assert!(e.contains("oneDNN linear"), "{e}");
    }

    #[test]
    fn a_fused_gelu_equals_the_gelu_of_the_output() {
        crate::manual_seed(4);
        let (w, b) =
            (Tensor::randn([64, 40], (Kind::Float, Device::Cpu)), Tensor::randn([64], (Kind::Float, Device::Cpu)));
        let p = PackedLinear::new(&w, Some(&b)).unwrap();
        let x = Tensor::randn([2, 82, 40], (Kind::Float, Device::Cpu));
        for (post, approx) in [(PostOp::Gelu, "none"), (PostOp::GeluTanh, "tanh")] {
            let (ours, want) = (p.forward_then(&x, post).unwrap(), p.forward(&x).unwrap().gelu(approx));
            let d = f64::try_from((&ours - &want).abs().max()).unwrap();
            assert!(d < 1e-5, "{post:?}: differs by {d}");
            // and it is not the identity: the GELU was applied
            let id = f64::try_from((&ours - p.forward(&x).unwrap()).abs().max()).unwrap();
            assert!(id > 1e-2, "{post:?}: no post-op applied");
        }
        let e = p.forward_then(&Tensor::randn([2, 5], (Kind::Float, Device::Cpu)), PostOp::Gelu).unwrap_err();
        assert!(e.to_string().contains("oneDNN linear"), "{e}");
    }

    /// A shape mismatch comes back as an error, not a C++ abort.
    fn p_err() -> String {
        let p = PackedLinear::new(&Tensor::randn([8, 6], (Kind::Float, Device::Cpu)), None).unwrap();
        p.forward(&Tensor::randn([2, 5], (Kind::Float, Device::Cpu))).unwrap_err().to_string()
    }
}
