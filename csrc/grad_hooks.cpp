// Post-accumulate-grad hooks on parameters, for reducing gradient buckets during backward.
//
// tch exposes no autograd hooks. libtorch calls a tensor's post-accumulate-grad hook right after
// autograd has added that backward's gradient into the tensor's `.grad` (for pwm: a view into the
// flat gradient buffer), which is the moment a data-parallel trainer may start reducing the
// bucket holding it. This file installs such a hook that calls back into Rust with the
// parameter's index, removes it again, and sets a parameter's `.grad` to a given view (so the
// flat gradient buffer is in place before the first backward). Only libtorch_cpu's headers are needed.
//
// Every entry point catches all C++ exceptions and reports them as a message and status -1.
#include "shim_error.h"

#include <torch/csrc/autograd/function_hook.h>
#include <torch/csrc/autograd/variable.h>

#include <cstdint>
#include <cstring>
#include <exception>
#include <memory>

extern "C" {
// Called with the hook's context and the parameter index it was installed with.
typedef void (*pwm_grad_ready_fn)(void* ctx, int64_t index);
}

namespace {

using pwm_shim::guarded;
using pwm_shim::write_error;

struct RustGradReadyHook : torch::autograd::PostAccumulateGradHook {
  RustGradReadyHook(pwm_grad_ready_fn fn, void* ctx, int64_t index) : fn_(fn), ctx_(ctx), index_(index) {}
  void operator()(const torch::autograd::Variable& /*tensor*/) override { fn_(ctx_, index_); }

  pwm_grad_ready_fn fn_;
  void* ctx_;
  int64_t index_;
};

}  // namespace

extern "C" {

// Installs on `tensor` (an `at::Tensor*`, as tch hands it out: a leaf that requires grad) a hook
// that calls `fn(ctx, index)` after each backward's accumulation into its gradient. Replaces any
// hook installed before. Returns 0, or -1 with a message in `err`.
int pwm_grad_hook_set(void* tensor, pwm_grad_ready_fn fn, void* ctx, int64_t index, char* err, size_t err_len) {
  return guarded(err, err_len, "installing a gradient hook", [&] {
    const auto& t = *static_cast<at::Tensor*>(tensor);
    if (!t.requires_grad() || !t.is_leaf()) {
      write_error(err, err_len, "the tensor is not a leaf that requires grad");
      return -1;
    }
    torch::autograd::impl::set_post_acc_grad_hooks(t, std::make_unique<RustGradReadyHook>(fn, ctx, index));
    return 0;
  });
}

// Removes the hook `pwm_grad_hook_set` installed on `tensor`. Returns 0, or -1 with a message.
int pwm_grad_hook_clear(void* tensor, char* err, size_t err_len) {
  return guarded(err, err_len, "removing a gradient hook", [&] {
    const auto& t = *static_cast<at::Tensor*>(tensor);
    torch::autograd::impl::set_post_acc_grad_hooks(t, nullptr);
    return 0;
  });
}

// Makes `grad` (an `at::Tensor*` of the same shape, dtype and device) the `.grad` of `tensor`,
// so backward accumulates into it in place from the first pass on. Returns 0, or -1.
int pwm_grad_set(void* tensor, void* grad, char* err, size_t err_len) {
  return guarded(err, err_len, "setting a gradient", [&] {
    const auto& t = *static_cast<at::Tensor*>(tensor);
    const auto& g = *static_cast<at::Tensor*>(grad);
    if (t.sizes() != g.sizes() || t.scalar_type() != g.scalar_type() || t.device() != g.device()) {
      write_error(err, err_len, "the gradient's shape, dtype or device differs from the tensor's");
      return -1;
    }
    t.mutable_grad() = g;
    return 0;
  });
}

}  // extern "C"
