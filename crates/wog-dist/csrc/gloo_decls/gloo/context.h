#pragma once
// Declarations only (see README.md): ProcessGroupGloo.hpp holds contexts behind shared_ptr and names
// setTimeout in an inline member this shim never calls.
#include <chrono>
namespace gloo {
class Context {
 public:
  void setTimeout(std::chrono::milliseconds timeout);
};
} // namespace gloo
