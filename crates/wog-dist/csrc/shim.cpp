// wog-dist: a thin C ABI over libtorch's c10d (TCPStore + ProcessGroupGloo, and ProcessGroupNCCL when built
// with it). Nothing throws across this boundary: every entry point catches and returns an error string
// (malloc'd, freed with wog_dist_string_free) or NULL on success. Tensors arrive as `at::Tensor*`, which is
// what torch-sys's libtch hands out as `tensor` (tch::Tensor::as_ptr()).
#include <torch/csrc/distributed/c10d/ProcessGroupGloo.hpp>
#include <torch/csrc/distributed/c10d/TCPStore.hpp>

#include "wog_shim_guard.h"

#include <chrono>
#include <cstdlib>
#include <cstring>
#include <exception>
#include <string>
#include <vector>

namespace wog_dist {
// Defined in shim_nccl.cpp when the NCCL path is built; otherwise below.
c10::intrusive_ptr<c10d::Backend> make_nccl(const c10::intrusive_ptr<c10d::Store>& store, int rank, int world,
                                            std::chrono::milliseconds timeout);
bool nccl_built();
} // namespace wog_dist

#ifndef WOG_DIST_HAVE_NCCL
namespace wog_dist {
c10::intrusive_ptr<c10d::Backend> make_nccl(const c10::intrusive_ptr<c10d::Store>&, int, int,
                                            std::chrono::milliseconds) {
  throw std::runtime_error("wog-dist was built without NCCL (no libtorch_cuda, CUDA or NCCL headers at build time)");
}
bool nccl_built() { return false; }
} // namespace wog_dist
#endif

namespace {

struct Group {
  c10::intrusive_ptr<c10d::Store> store;
  c10::intrusive_ptr<c10d::Backend> backend;
  int backend_kind;  // 0 gloo, 1 nccl
  std::chrono::milliseconds timeout;
};

using wog_shim::guarded;

std::vector<at::Tensor> tensors_of(void** ptrs, size_t n) {
  std::vector<at::Tensor> out;
  out.reserve(n);
  for (size_t i = 0; i < n; ++i) {
    out.push_back(*static_cast<at::Tensor*>(ptrs[i]));  // shallow copy: shares storage, in-place ops land there
  }
  return out;
}

void wait_work(const c10::intrusive_ptr<c10d::Work>& work, std::chrono::milliseconds timeout) {
  if (!work->wait(timeout)) {
    throw std::runtime_error("collective did not complete within " + std::to_string(timeout.count()) + " ms");
  }
}

}  // namespace

extern "C" {

int wog_dist_nccl_built() { return wog_dist::nccl_built() ? 1 : 0; }

void wog_dist_string_free(char* s) { std::free(s); }

// backend: 0 = Gloo, 1 = NCCL. gloo_iface / gloo_host: at most one non-empty; both empty = Gloo's default
// device (this machine's hostname, falling back to loopback).
char* wog_dist_group_new(int backend, const char* master_addr, int master_port, int rank, int world,
                         int64_t timeout_ms, const char* gloo_iface, const char* gloo_host, void** out) {
  *out = nullptr;
  return guarded([&] {
    auto timeout = std::chrono::milliseconds(timeout_ms);
    c10d::TCPStoreOptions opts;
    opts.port = static_cast<std::uint16_t>(master_port);
    opts.isServer = rank == 0;
    opts.numWorkers = static_cast<std::size_t>(world);
    opts.waitWorkers = true;
    opts.timeout = timeout;
    c10::intrusive_ptr<c10d::Store> store = c10::make_intrusive<c10d::TCPStore>(std::string(master_addr), opts);
    store->setTimeout(timeout);
    auto group = std::make_unique<Group>();
    group->store = store;
    group->backend_kind = backend;
    group->timeout = timeout;
    if (backend == 0) {
      auto gopts = c10d::ProcessGroupGloo::Options::create(timeout);
      std::string iface = gloo_iface == nullptr ? "" : gloo_iface;
      std::string host = gloo_host == nullptr ? "" : gloo_host;
      if (!iface.empty()) {
        gopts->devices.push_back(c10d::ProcessGroupGloo::createDeviceForInterface(iface));
      } else if (!host.empty()) {
        gopts->devices.push_back(c10d::ProcessGroupGloo::createDeviceForHostname(host));
      } else {
        gopts->devices.push_back(c10d::ProcessGroupGloo::createDefaultDevice());
      }
      gopts->threads = 2;
      group->backend = c10::make_intrusive<c10d::ProcessGroupGloo>(store, rank, world, gopts);
    } else if (backend == 1) {
      group->backend = wog_dist::make_nccl(store, rank, world, timeout);
    } else {
      throw std::runtime_error("unknown backend id " + std::to_string(backend));
    }
    *out = group.release();
  });
}

void wog_dist_group_free(void* g) { delete static_cast<Group*>(g); }

// op: 0 sum, 1 avg (NCCL only; Gloo has no AVG), 2 max, 3 min.
char* wog_dist_all_reduce(void* g, void** tensors, size_t n, int op) {
  return guarded([&] {
    auto* group = static_cast<Group*>(g);
    auto ts = tensors_of(tensors, n);
    c10d::AllreduceOptions opts;
    switch (op) {
      case 0: opts.reduceOp = c10d::ReduceOp::SUM; break;
      case 1: opts.reduceOp = c10d::ReduceOp::AVG; break;
      case 2: opts.reduceOp = c10d::ReduceOp::MAX; break;
      case 3: opts.reduceOp = c10d::ReduceOp::MIN; break;
      default: throw std::runtime_error("unknown reduce op id " + std::to_string(op));
    }
    opts.timeout = group->timeout;
    wait_work(group->backend->allreduce(ts, opts), group->timeout);
  });
}

char* wog_dist_broadcast(void* g, void** tensors, size_t n, int root) {
  return guarded([&] {
    auto* group = static_cast<Group*>(g);
    auto ts = tensors_of(tensors, n);
    c10d::BroadcastOptions opts;
    opts.rootRank = root;
    opts.rootTensor = 0;
    opts.timeout = group->timeout;
    wait_work(group->backend->broadcast(ts, opts), group->timeout);
  });
}

char* wog_dist_barrier(void* g) {
  return guarded([&] {
    auto* group = static_cast<Group*>(g);
    c10d::BarrierOptions opts;
    opts.timeout = group->timeout;
    wait_work(group->backend->barrier(opts), group->timeout);
  });
}

// outputs: `world` tensors shaped like `input`; on return outputs[r] holds rank r's input.
char* wog_dist_all_gather(void* g, void** outputs, size_t n_out, void* input) {
  return guarded([&] {
    auto* group = static_cast<Group*>(g);
    std::vector<std::vector<at::Tensor>> outs{tensors_of(outputs, n_out)};
    std::vector<at::Tensor> in{*static_cast<at::Tensor*>(input)};
    c10d::AllgatherOptions opts;
    opts.timeout = group->timeout;
    wait_work(group->backend->allgather(outs, in, opts), group->timeout);
  });
}

}  // extern "C"
