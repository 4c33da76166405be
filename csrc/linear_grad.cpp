// A linear layer whose backward accumulates the weight gradient straight into the weight's
// `.grad`, for src/runtime/linear_grad.rs.
//
// With the engine's flat gradient buffer every weight's `.grad` is a view into that buffer. A
// plain `linear` backward writes dW into a fresh tensor and autograd's AccumulateGrad then adds
// it into `.grad`: one more pass that reads both and writes one (for the paper model about
// 2.7 GB of weights, three times over, every backward). Here the backward's GEMM does the
// accumulation itself (`grad.addmm_(dyᵀ, x)`, cuBLAS's beta = 1: summed in fp32 and rounded
// once) and returns no gradient for the weight. AccumulateGrad still runs after this backward
// with that undefined gradient: it adds nothing but calls the weight's post-accumulate-grad
// hook (the data-parallel reducer's signal that the gradient is complete), after the GEMM was
// queued; src/runtime/linear_grad.rs's tests pin that. Megatron-LM calls this
// gradient-accumulation fusion.
//
// Where the weight has no `.grad` yet (the first backward, before the engine binds the flat
// buffer) or one of another dtype, shape or layout, the backward returns dW and autograd
// accumulates it as usual.
//
// An output width that is not a multiple of `out_align` (the paper's vocabulary of 66 690 in
// the LM head) gets rows padded to one: the output and, in the backward, a copy of dy live in
// buffers whose row stride is rounded up, so every row starts 16 bytes aligned. cuBLAS picks its
// fastest kernels only for such leading dimensions; with 66 690 it falls back to cutlass's
// `align2` kernels, which ran the head's three GEMMs at about a third of the rate (the round 23
// profile in benches/RESULTS.md). The copy of dy (one read and write of the logits' gradient)
// costs far less than that. Only ATen calls: builds against CPU and CUDA libtorch alike. Every
// entry point catches all C++ exceptions and reports them as a message and status -1.
#include "shim_error.h"

#include <torch/csrc/autograd/custom_function.h>

#include <ATen/ATen.h>

#include <algorithm>
#include <cstring>
#include <atomic>
#include <cstdint>
#include <exception>
#include <optional>
#include <stdexcept>
#include <string>
#include <vector>

namespace {

// Backward passes that added dW in place (for the tests: that the fused path runs at all).
std::atomic<int64_t> accumulated_in_place{0};

using torch::autograd::AutogradContext;
using torch::autograd::variable_list;

using pwm_shim::write_error;

// Whether dW may be added into `grad` in place by one GEMM.
bool accumulable(const at::Tensor& grad, const at::Tensor& weight, const at::Tensor& dy) {
  return grad.defined() && grad.sizes() == weight.sizes() && grad.scalar_type() == dy.scalar_type() &&
         grad.device() == weight.device() && grad.is_contiguous() && !grad.is_sparse();
}

// `n` rounded up to a multiple of `align` (`align` <= 1: `n`).
int64_t padded_width(int64_t n, int64_t align) { return align > 1 ? (n + align - 1) / align * align : n; }

// An uninitialised tensor of `sizes` whose rows (the last dimension, `sizes.back()` wide) start
// `align` elements apart: its own storage, not a view; the padding columns are never read.
at::Tensor empty_padded_rows(at::IntArrayRef sizes, int64_t align, const at::TensorOptions& opts) {
  std::vector<int64_t> strides(sizes.size(), 1);
  int64_t step = padded_width(sizes.back(), align);
  for (int64_t d = static_cast<int64_t>(sizes.size()) - 2; d >= 0; --d) {
    strides[d] = step;
    step *= sizes[d];
  }
  return at::empty_strided(sizes, strides, opts);
}

// `t` as `[rows, n]` rows starting `align` elements apart: itself where its layout already is
// one, else a copy in such a buffer.
at::Tensor with_aligned_rows(const at::Tensor& t, int64_t n, int64_t align) {
  at::Tensor t2 = t.reshape({-1, n});
  if (align <= 1 || (t2.stride(1) == 1 && t2.stride(0) % align == 0)) return t2;
  at::Tensor out = empty_padded_rows(t2.sizes(), align, t2.options());
  out.copy_(t2);
  return out;
}

struct LinearIntoGrad : public torch::autograd::Function<LinearIntoGrad> {
  static at::Tensor forward(AutogradContext* ctx, const at::Tensor& x, const at::Tensor& weight,
                            const std::optional<at::Tensor>& bias, int64_t out_align) {
    if (weight.dim() != 2 || x.dim() < 1 || x.size(-1) != weight.size(1)) {
      throw std::invalid_argument("linear: x [..., " + std::to_string(x.dim() ? x.size(-1) : 0) +
                                  "] does not match a weight of shape " + c10::str(weight.sizes()));
    }
    ctx->save_for_backward({x, weight});
    // The parameter itself (not its saved copy) owns the `.grad` the backward adds into.
    ctx->saved_data["weight"] = weight;
    ctx->saved_data["has_bias"] = bias.has_value();
    const int64_t out = weight.size(0), in = weight.size(1);
    const int64_t align = out % std::max<int64_t>(out_align, 1) == 0 ? 1 : out_align;
    ctx->saved_data["align"] = align;
    if (align == 1) return at::linear(x, weight, bias);
    // The GEMM writes straight into the padded rows (cuBLAS takes the row stride as ldc).
    std::vector<int64_t> sizes = x.sizes().vec();
    sizes.back() = out;
    at::Tensor y = empty_padded_rows(sizes, align, x.options());
    at::Tensor y2 = y.view({-1, out});
    const at::Tensor x2 = x.reshape({-1, in});
    if (bias.has_value()) {
      at::addmm_out(y2, *bias, x2, weight.t());
    } else {
      at::mm_out(y2, x2, weight.t());
    }
    return y;
  }

  static variable_list backward(AutogradContext* ctx, variable_list grads) {
    const auto saved = ctx->get_saved_variables();
    const at::Tensor &x = saved[0], &w = saved[1];
    const at::Tensor& dy = grads[0];
    if (!dy.defined()) return {at::Tensor(), at::Tensor(), at::Tensor(), at::Tensor()};
    const int64_t out = w.size(0), in = w.size(1);
    const at::Tensor dy2 = with_aligned_rows(dy, out, ctx->saved_data["align"].toInt());
    at::Tensor dx, dw, db;
    if (ctx->needs_input_grad(0)) dx = dy2.mm(w).view(x.sizes());
    if (ctx->needs_input_grad(1)) {
      const at::Tensor param = ctx->saved_data["weight"].toTensor();
      at::Tensor grad = param.grad();
      const at::Tensor x2 = x.reshape({-1, in});
      if (accumulable(grad, param, dy)) {
        grad.addmm_(dy2.t(), x2);
        accumulated_in_place.fetch_add(1, std::memory_order_relaxed);
      } else {
        dw = dy2.t().mm(x2);
      }
    }
    if (ctx->saved_data["has_bias"].toBool() && ctx->needs_input_grad(2)) db = dy2.sum(0);
    return {dx, dw, db, at::Tensor()};
  }
};

}  // namespace

extern "C" {

// `y = x Wᵀ + b` of `x` [..., in], `weight` [out, in] and `bias` [out] (`at::Tensor*`; `bias`
// may be null) with the backward above; rows of `y` start `out_align` elements apart where
// `out` is not a multiple of it (1: plain rows). On success `*out` is a new `at::Tensor*` the
// caller owns. Returns 0, or -1 with a message in `err`.
int pwm_linear_into_grad(void* x, void* weight, void* bias, int64_t out_align, void** out, char* err, size_t err_len) {
  try {
    const std::optional<at::Tensor> b =
        bias != nullptr ? std::optional<at::Tensor>(*static_cast<at::Tensor*>(bias)) : std::nullopt;
    at::Tensor y = LinearIntoGrad::apply(*static_cast<at::Tensor*>(x), *static_cast<at::Tensor*>(weight), b, out_align);
    *out = new at::Tensor(std::move(y));
    return 0;
  } catch (const std::exception& e) {
    write_error(err, err_len, e.what());
  } catch (...) {
    write_error(err, err_len, "unknown C++ exception in linear_into_grad");
  }
  return -1;
}

// How many backward passes so far added dW into the weight's `.grad` in place.
int64_t pwm_linear_into_grad_count() { return accumulated_in_place.load(std::memory_order_relaxed); }

}  // extern "C"
