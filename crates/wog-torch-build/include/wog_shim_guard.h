// The error convention of wog's C ABIs over libtorch (wog-dist's c10d shim, wog-nn's oneDNN linear): nothing
// throws across the boundary; an entry point returns NULL on success or a malloc'd error string that the Rust
// side frees with its crate's *_string_free.
#pragma once

#include <c10/util/Exception.h>

#include <cstdlib>
#include <cstring>
#include <exception>
#include <string>

namespace wog_shim {

inline char* dup_str(const std::string& s) {
  char* out = static_cast<char*>(std::malloc(s.size() + 1));
  if (out != nullptr) {
    std::memcpy(out, s.c_str(), s.size() + 1);
  }
  return out;
}

// Runs f; NULL when it returns, the exception's message (libtorch's without its C++ backtrace) when it throws.
template <typename F>
char* guarded(F&& f) {
  try {
    f();
    return nullptr;
  } catch (const c10::Error& e) {
    return dup_str(e.what_without_backtrace());
  } catch (const std::exception& e) {
    return dup_str(e.what());
  } catch (...) {
    return dup_str("unknown C++ exception");
  }
}

}  // namespace wog_shim
