// The row-wise cross-entropy of csrc/cross_entropy.cu as a libtorch autograd function, for
// src/runtime/cross_entropy.rs (tch can neither launch custom kernels nor define a backward).
// The forward keeps the bf16 logits themselves and one fp32 log-sum-exp a row; the backward
// writes the gradient with the logits' own row pitch, zeros in the padding past the vocabulary
// (the LM head returns its aligned rows' first V columns, csrc/linear_grad.cpp).
//
// Every entry point catches all C++ exceptions and reports them as a message and status -1.
#include "fused_shim.h"
#include "shim_error.h"

#include "cross_entropy.h"

#include <ATen/ATen.h>
#include <c10/cuda/CUDAGuard.h>
#include <c10/cuda/CUDAStream.h>
#include <torch/csrc/autograd/custom_function.h>

#include <atomic>
#include <cstdint>

namespace {

using torch::autograd::AutogradContext;
using torch::autograd::variable_list;
using namespace pwm_shim;

// Backward passes of the fused cross-entropy (for the tests: that the kernel path runs at all).
std::atomic<int64_t> cross_entropy_backwards{0};

// The rows' pitch the kernels read: the logits' row stride where their columns are contiguous.
int64_t row_pitch(const at::Tensor& x) { return x.size(0) <= 1 ? x.size(1) : x.stride(0); }

struct CrossEntropyRows : public torch::autograd::Function<CrossEntropyRows> {
  static at::Tensor forward(AutogradContext* ctx, const at::Tensor& x_in, const at::Tensor& labels_in, int64_t ignore_index) {
    require(x_in.is_cuda() && x_in.dim() == 2 && x_in.scalar_type() == at::kBFloat16, "the logits must be a bf16 CUDA tensor [N, V]");
    require(labels_in.dim() == 1 && labels_in.size(0) == x_in.size(0) && labels_in.device() == x_in.device(),
            "the labels must be [N] on the logits' device");
    const c10::cuda::CUDAGuard guard(x_in.device());
    const at::Tensor x = x_in.stride(1) == 1 && row_pitch(x_in) >= x_in.size(1) ? x_in : x_in.contiguous();
    const at::Tensor labels = labels_in.to(at::kLong).contiguous();
    const int64_t rows = x.size(0), V = x.size(1);
    at::Tensor loss = at::empty({rows}, x.options().dtype(at::kFloat)), lse = at::empty_like(loss);
    void* stream = c10::cuda::getCurrentCUDAStream(x.device().index()).stream();
    raise_if(pwm_fused::cross_entropy_forward(x.data_ptr(), rows, V, row_pitch(x), labels.data_ptr<int64_t>(), ignore_index,
                                              loss.data_ptr<float>(), lse.data_ptr<float>(), stream),
             "fused cross-entropy");
    ctx->save_for_backward({x, labels, lse});
    ctx->saved_data["ignore"] = ignore_index;
    return loss;
  }

  static variable_list backward(AutogradContext* ctx, variable_list grads) {
    const auto saved = ctx->get_saved_variables();
    const at::Tensor &x = saved[0], &labels = saved[1], &lse = saved[2];
    if (!grads[0].defined()) return {at::Tensor(), at::Tensor(), at::Tensor()};
    const c10::cuda::CUDAGuard guard(x.device());
    const at::Tensor g = grads[0].to(at::kFloat).contiguous();
    const int64_t rows = x.size(0), V = x.size(1), pitch = std::max(row_pitch(x), V);
    at::Tensor dx_padded = at::empty({rows, pitch}, x.options());
    void* stream = c10::cuda::getCurrentCUDAStream(x.device().index()).stream();
    raise_if(pwm_fused::cross_entropy_backward(x.data_ptr(), rows, V, row_pitch(x), labels.data_ptr<int64_t>(),
                                               ctx->saved_data["ignore"].toInt(), g.data_ptr<float>(), lse.data_ptr<float>(),
                                               dx_padded.data_ptr(), pitch, stream),
             "fused cross-entropy backward");
    cross_entropy_backwards.fetch_add(1, std::memory_order_relaxed);
    return {dx_padded.narrow(1, 0, V), at::Tensor(), at::Tensor()};
  }
};

}  // namespace

extern "C" {

// Per-row cross-entropy with autograd: `logits` bf16 [N, V] (an `at::Tensor*`, columns
// contiguous), `labels` integer [N]; on success `*out` is a new fp32 [N] `at::Tensor*` the caller
// owns (0 at `ignore_index`). Returns 0, or -1 with a message in `err`.
int pwm_cross_entropy_rows(void* logits, void* labels, int64_t ignore_index, void** out, char* err, size_t err_len) {
  return guarded(err, err_len, "the fused cross-entropy", [&] {
    at::Tensor y = CrossEntropyRows::apply(*static_cast<at::Tensor*>(logits), *static_cast<at::Tensor*>(labels), ignore_index);
    *out = new at::Tensor(std::move(y));
    return 0;
  });
}

// How many backward passes of the fused cross-entropy ran so far.
int64_t pwm_cross_entropy_backwards() { return cross_entropy_backwards.load(std::memory_order_relaxed); }

}  // extern "C"
