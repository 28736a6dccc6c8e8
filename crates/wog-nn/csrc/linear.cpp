// wog-nn: oneDNN's prepacked f32 linear (the `mkldnn::_reorder_linear_weight` / `mkldnn::_linear_pointwise` ops
// libtorch registers, which PyTorch's CPU inductor calls and tch's generated API does not reach). A thin C ABI:
// tensors cross as `at::Tensor*` (what tch::Tensor::as_ptr() hands out); results are new'd `at::Tensor`s that
// tch::Tensor::from_ptr takes ownership of. Nothing throws across it: every entry point returns NULL on success
// or an error string (malloc'd, freed with wog_nn_string_free).
#include <ATen/ATen.h>
#include <ATen/core/dispatch/Dispatcher.h>
#include <ATen/core/stack.h>

#include "wog_shim_guard.h"

#include <cstdlib>
#include <string>

namespace {

using wog_shim::guarded;

c10::OperatorHandle op(const char* name) {
  return c10::Dispatcher::singleton().findSchemaOrThrow(name, "");
}

}  // namespace

extern "C" {

void wog_nn_string_free(char* s) { std::free(s); }

// Whether this libtorch registers the two ops (built with oneDNN): 1 or 0.
int wog_nn_onednn_linear_available() {
  auto& d = c10::Dispatcher::singleton();
  return d.findSchema({"mkldnn::_reorder_linear_weight", ""}).has_value() &&
         d.findSchema({"mkldnn::_linear_pointwise", ""}).has_value();
}

// weight [out, in] f32 -> *out: the weight reordered into oneDNN's blocked layout (an MKLDNN tensor).
char* wog_nn_onednn_linear_pack(void* weight, void** out) {
  return guarded([&] {
    torch::jit::Stack s{*static_cast<at::Tensor*>(weight), c10::IValue()};
    static const c10::OperatorHandle reorder = op("mkldnn::_reorder_linear_weight");
    reorder.callBoxed(&s);
    *out = new at::Tensor(s.at(0).toTensor());
  });
}

// x [.., in] f32, packed (from wog_nn_onednn_linear_pack), bias [out] or NULL -> *out = post(x Wᵀ + b) [.., out].
// post: oneDNN's point-wise post-op, applied inside the GEMM's output loop ("none", or "gelu" with algorithm
// "none" (erf) or "tanh"); algorithm NULL passes None.
char* wog_nn_onednn_linear(void* x, void* packed, void* bias, const char* post, const char* algorithm,
                           void** out) {
  return guarded([&] {
    c10::IValue b = bias ? c10::IValue(*static_cast<at::Tensor*>(bias)) : c10::IValue();
    c10::IValue algo = algorithm ? c10::IValue(std::string(algorithm)) : c10::IValue();
    torch::jit::Stack s{*static_cast<at::Tensor*>(x), *static_cast<at::Tensor*>(packed), b,
                        c10::IValue(std::string(post)), c10::IValue(c10::List<std::optional<at::Scalar>>()),
                        algo};
    static const c10::OperatorHandle linear = op("mkldnn::_linear_pointwise");
    linear.callBoxed(&s);
    *out = new at::Tensor(s.at(0).toTensor());
  });
}

}  // extern "C"
