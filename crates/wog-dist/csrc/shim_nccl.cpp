// wog-dist: the NCCL half of the shim, compiled only when build.rs finds libtorch_cuda plus the CUDA and NCCL
// headers (the CUDA wheels ship them as nvidia-* packages). See shim.cpp for the C ABI.
#include <torch/csrc/distributed/c10d/ProcessGroupNCCL.hpp>

#include <chrono>

namespace wog_dist {

c10::intrusive_ptr<c10d::Backend> make_nccl(const c10::intrusive_ptr<c10d::Store>& store, int rank, int world,
                                            std::chrono::milliseconds timeout) {
  auto opts = c10d::ProcessGroupNCCL::Options::create();
  opts->timeout = timeout;
  return c10::make_intrusive<c10d::ProcessGroupNCCL>(store, rank, world, opts);
}

bool nccl_built() { return true; }

}  // namespace wog_dist
