// How the C++ shims' entry points report an error to Rust (csrc/*.cpp, src/runtime/): the
// message copied into the caller's buffer, truncated to fit and NUL-terminated.
#pragma once

#include <cstddef>
#include <cstring>

namespace pwm_shim {

inline void write_error(char* err, size_t err_len, const char* msg) {
  if (err != nullptr && err_len > 0) {
    std::strncpy(err, msg, err_len - 1);
    err[err_len - 1] = '\0';
  }
}

}  // namespace pwm_shim
