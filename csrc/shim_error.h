// How the C++ shims' entry points report an error to Rust (csrc/*.cpp, src/runtime/): the
// message copied into the caller's buffer, truncated to fit and NUL-terminated, and status -1;
// no C++ exception crosses into Rust.
#pragma once

#include <cstddef>
#include <cstring>
#include <exception>
#include <string>

namespace pwm_shim {

inline void write_error(char* err, size_t err_len, const char* msg) {
  if (err != nullptr && err_len > 0) {
    std::strncpy(err, msg, err_len - 1);
    err[err_len - 1] = '\0';
  }
}

// Runs `body` (which returns the entry point's status) and turns any C++ exception into status
// -1 with its message in `err`; `what` names the operation in the message of an exception that
// is not a `std::exception`.
template <typename F>
int guarded(char* err, size_t err_len, const char* what, F&& body) {
  try {
    return body();
  } catch (const std::exception& e) {
    write_error(err, err_len, e.what());
  } catch (...) {
    write_error(err, err_len, (std::string("unknown C++ exception (") + what + ")").c_str());
  }
  return -1;
}

}  // namespace pwm_shim
