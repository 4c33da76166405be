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
// On CUDA the bias gradients' column sums run in pwm's kernel (csrc/column_sum.cu, handed over
// as a function pointer since this file builds without CUDA) and are added into the bias's
// `.grad` the same way.
//
// SharedInputLinears does the same for the four layers of a block that read one input (q, k, v
// and fc1), and also sums their input gradients inside the GEMMs that form them. Given the MLP's
// second layer too it runs the whole MLP, fc2(gelu(fc1(x))), with the GELU and its derivative in
// the epilogues of cuBLASLt's GEMMs on CUDA (csrc/gelu_gemm.cpp, handed over like the column
// sums) instead of two passes of their own over the [rows, F] activations.
//
// A gradient the engine registered for the step (csrc/deferred_zero.h: deferred, or zeroed) is
// overwritten by its first GEMM of the step (beta = 0) instead of added into.
//
// Where the weight has no `.grad` yet (the first backward, before the engine binds the flat
// buffer) or one of another dtype, shape or layout, the backward returns dW and autograd
// accumulates it as usual.
//
// An output width that is not a multiple of `out_align` (the paper's vocabulary of 66 690 in
// the LM head) is padded to one: the forward multiplies by a copy of the weight with zero rows
// appended and returns the first `out` columns of the product (rows `padded` elements apart),
// and the backward pads dy with zero columns the same way. cuBLAS picks its fast kernels only
// where the GEMM's extents and leading dimensions are multiples of 8; with 66 690 it fell back
// to cutlass's `align2` kernels, which ran the head's GEMMs at about a third of the rate (the
// round 23 and 24 profiles in benches/RESULTS.md). The copies (the weight once a forward, dy
// once a backward) cost far less than that.
//
// Only ATen calls: builds against CPU and CUDA libtorch alike. Every entry point catches all
// C++ exceptions and reports them as a message and status -1.
#include "deferred_zero.h"
#include "shim_error.h"

#include <torch/csrc/autograd/custom_function.h>

#include <ATen/ATen.h>

#include <algorithm>
#include <array>
#include <cstring>
#include <atomic>
#include <cstdint>
#include <cstdlib>
#include <exception>
#include <optional>
#include <stdexcept>
#include <string>
#include <tuple>
#include <utility>
#include <vector>

namespace {

// Backward passes that added dW in place (for the tests: that the fused path runs at all).
std::atomic<int64_t> accumulated_in_place{0};
// Backward passes of SharedInputLinears (likewise).
std::atomic<int64_t> shared_input_backwards{0};
// Padded-row backward passes that took the gradient's own padded storage (padded_gradient).
std::atomic<int64_t> padded_gradients_in_place{0};
// In-place gradient writes that overwrote a registered gradient (beta = 0; for the tests).
std::atomic<int64_t> deferred_overwrites{0};

using torch::autograd::AutogradContext;
using torch::autograd::variable_list;

using pwm_shim::guarded;

// The GPU column sums of the bias gradients (csrc/column_sum.cu through csrc/fused_ops.cpp,
// which builds only against CUDA libtorch: src/runtime/linear_grad.rs hands its entry point
// over at first use). It writes Σ_rows dy2 into `into` (adding to its values when `accumulate`)
// and returns false where it does not take the operands, which then go to libtorch's sum.
using ColumnSum = bool (*)(const at::Tensor& dy2, const at::Tensor& into, bool accumulate);
std::atomic<ColumnSum> column_sum{nullptr};
// Bias gradients the column-sum kernel added into `.grad` in place (for the tests).
std::atomic<int64_t> bias_sums_in_place{0};

// The GPU GEMMs with the MLP's GELU in their epilogue (csrc/gelu_gemm.cpp, handed over like the
// column sums): g = gelu(x2 w1ᵀ + b1) with a = x2 w1ᵀ + b1 alongside, and da = gelu'(a) ⊙ (dy2 w2).
// Each returns false, having done nothing, where it does not take the operands.
using GeluLinear = bool (*)(const at::Tensor& x2, const at::Tensor& w1, const at::Tensor& b1, const at::Tensor& g_out,
                            const at::Tensor& a_out);
// The backward's may also form fc1's bias gradient into `db_out` (when defined): it returns 0
// (declined), 1 (da_out) or 2 (da_out and db_out).
using DgeluLinear = int (*)(const at::Tensor& dy2, const at::Tensor& w2, const at::Tensor& a, const at::Tensor& da_out,
                            const at::Tensor& db_out);
std::atomic<GeluLinear> gelu_linear{nullptr};
std::atomic<DgeluLinear> dgelu_linear{nullptr};

// (a, g) of the MLP's first layer for x2 [rows, in]: a = x2 w1ᵀ + b1 and g = gelu(a) (tanh
// approximation, the model's), through the epilogue GEMM where it takes them.
std::pair<at::Tensor, at::Tensor> fc1_gelu(const at::Tensor& x2, const at::Tensor& w1, const at::Tensor& b1) {
  const GeluLinear fused = gelu_linear.load(std::memory_order_acquire);
  if (fused != nullptr && x2.is_cuda()) {
    at::Tensor a = at::empty({x2.size(0), w1.size(0)}, x2.options()), g = at::empty_like(a);
    if (fused(x2, w1, b1, g, a)) return {a, g};
  }
  at::Tensor a = at::linear(x2, w1, b1);
  return {a, at::gelu(a, "tanh")};
}

// The gradient at the pre-activation `a` from dy2 [rows, out], the gradient at fc2's output:
// gelu'(a) ⊙ (dy2 w2), through the epilogue GEMM where it takes them; with `want_db`, also
// fc1's bias gradient Σ_rows da where that epilogue formed it (else undefined: the caller sums).
std::pair<at::Tensor, at::Tensor> dgelu(const at::Tensor& dy2, const at::Tensor& w2, const at::Tensor& a, bool want_db) {
  const DgeluLinear fused = dgelu_linear.load(std::memory_order_acquire);
  if (fused != nullptr && dy2.is_cuda()) {
    at::Tensor da = at::empty_like(a);
    at::Tensor db = want_db ? at::empty({a.size(1)}, a.options()) : at::Tensor();
    const int done = fused(dy2.contiguous(), w2, a, da, db);
    if (done == 2) return {da, db};
    if (done == 1) return {da, at::Tensor()};
  }
  return {at::gelu_backward(dy2.mm(w2), a, "tanh"), at::Tensor()};
}

// Whether dW may be added into `grad` in place by one GEMM.
bool accumulable(const at::Tensor& grad, const at::Tensor& weight, const at::Tensor& dy) {
  return grad.defined() && grad.sizes() == weight.sizes() && grad.scalar_type() == dy.scalar_type() &&
         grad.device() == weight.device() && grad.is_contiguous() && !grad.is_sparse();
}

// grad [out, in] += dy2ᵀ x2. On CUDA an `out` that is not a multiple of 8 (the LM head's 66 690
// words) splits into the rows up to its last multiple of 8 and the few after: cuBLAS runs its
// sm90 kernels only where every extent is a multiple of 8, and ran the LM head's whole product
// as an sm80 CUTLASS kernel at about half their rate (1.5 ms a fine-tuning step on an H100,
// benches/RESULTS.md round 41). The leading part keeps dy2's and grad's 16-byte aligned
// starts. PWM_WGRAD_SPLIT=0 keeps one GEMM.
void add_weight_grad(at::Tensor& grad, const at::Tensor& dy2, const at::Tensor& x2, double beta) {
  const char* v = std::getenv("PWM_WGRAD_SPLIT");
  const bool split = v == nullptr || std::strcmp(v, "0") != 0;
  const int64_t out = grad.size(0), head = out / 8 * 8;
  if (!split || !dy2.is_cuda() || head == out || head == 0) {
    grad.addmm_(dy2.t(), x2, beta);
    return;
  }
  grad.narrow(0, 0, head).addmm_(dy2.narrow(1, 0, head).t(), x2, beta);
  grad.narrow(0, head, out - head).addmm_(dy2.narrow(1, head, out - head).t(), x2, beta);
}

// Whether the in-place write about to go into `grad` overwrites it (a registered gradient's
// first write of the step), counted for the tests.
bool overwrites(const at::Tensor& grad) {
  const bool first = deferred_zero::overwrite(grad);
  if (first) deferred_overwrites.fetch_add(1, std::memory_order_relaxed);
  return first;
}

// dW = dy2ᵀ x2 of the parameter `param` ([rows, out] and [rows, in] operands): added into its
// `.grad` in place where that can take it (an undefined result: nothing for autograd to add),
// else returned for autograd to accumulate.
at::Tensor weight_grad(const at::Tensor& param, const at::Tensor& dy2, const at::Tensor& x2) {
  at::Tensor grad = param.grad();
  if (!accumulable(grad, param, dy2)) {
    deferred_zero::before_autograd_adds(grad);
    return dy2.t().mm(x2);
  }
  add_weight_grad(grad, dy2, x2, overwrites(grad) ? 0.0 : 1.0);
  accumulated_in_place.fetch_add(1, std::memory_order_relaxed);
  return at::Tensor();
}

// db = Σ_rows dy2 of the bias `param`: on the GPU through the column-sum kernel, added into its
// `.grad` in place where that can take it (an undefined result, as for dW), else a new tensor;
// libtorch's reduction where the kernel is not registered or does not take dy2.
at::Tensor bias_grad(const at::Tensor& param, const at::Tensor& dy2) {
  const ColumnSum sum = column_sum.load(std::memory_order_acquire);
  if (sum != nullptr && dy2.is_cuda()) {
    at::Tensor grad = param.grad();
    if (accumulable(grad, param, dy2)) {
      // Only a registered gradient's first write overwrites; the kernel either writes or declines
      // having done nothing, so a decline leaves the registration to the fallback below.
      const bool first = deferred_zero::overwrite(grad);
      if (sum(dy2, grad, !first)) {
        if (first) deferred_overwrites.fetch_add(1, std::memory_order_relaxed);
        bias_sums_in_place.fetch_add(1, std::memory_order_relaxed);
        return at::Tensor();
      }
      if (first) grad.zero_();
    } else {
      at::Tensor db = at::empty({dy2.size(1)}, dy2.options());
      if (sum(dy2, db, false)) {
        deferred_zero::before_autograd_adds(grad);
        return db;
      }
    }
  }
  deferred_zero::before_autograd_adds(param.grad());
  return dy2.sum(0);
}

// A bias gradient `db` formed elsewhere (fc1's, in the backward GEMM's epilogue): added into its
// `.grad` in place where that can take it (an undefined result), else returned.
at::Tensor bias_grad_formed(const at::Tensor& param, const at::Tensor& db) {
  at::Tensor grad = param.grad();
  if (!accumulable(grad, param, db)) {
    deferred_zero::before_autograd_adds(grad);
    return db;
  }
  if (overwrites(grad)) {
    grad.copy_(db);
  } else {
    grad.add_(db);
  }
  return at::Tensor();
}

// `n` rounded up to a multiple of `align` (`align` <= 1: `n`).
int64_t padded_width(int64_t n, int64_t align) { return align > 1 ? (n + align - 1) / align * align : n; }

// `t` in the leading part of a new tensor `size` long along `dim` (at least t's size there),
// the rest of which is zero.
at::Tensor zero_padded(const at::Tensor& t, int64_t dim, int64_t size) {
  std::vector<int64_t> sizes = t.sizes().vec();
  sizes[dim] = size;
  at::Tensor out = at::empty(sizes, t.options());
  out.narrow(dim, 0, t.size(dim)).copy_(t);
  out.narrow(dim, t.size(dim), size - t.size(dim)).zero_();
  return out;
}

// dy2 [rows, out] as the first `out` columns of a [rows, padded] gradient whose other columns
// are zero. Where dy2 already lies that way in its storage (rows `padded` apart from the
// storage's start, with room for every padded row: the fused cross-entropy's gradient,
// csrc/cross_entropy_ops.cpp, which writes the LM head's logits' own pitch), the padded view of
// that storage, its trailing columns zeroed (they are outside every view of the gradient);
// else a zero-padded copy (PWM_PADDED_GRAD_IN_PLACE=0 always copies, for the A/B).
at::Tensor padded_gradient(const at::Tensor& dy2, int64_t padded) {
  const char* v = std::getenv("PWM_PADDED_GRAD_IN_PLACE");
  const bool allowed = v == nullptr || std::strcmp(v, "0") != 0;
  const int64_t rows = dy2.size(0), out = dy2.size(1);
  const bool in_place = allowed && dy2.dim() == 2 && rows > 0 && dy2.stride(1) == 1 && dy2.stride(0) == padded &&
                        dy2.storage_offset() == 0 && dy2.has_storage() &&
                        dy2.storage().nbytes() >= size_t(rows * padded) * dy2.element_size();
  if (!in_place) return zero_padded(dy2, 1, padded);
  at::Tensor dy_p = dy2.as_strided({rows, padded}, {padded, 1});
  dy_p.narrow(1, out, padded - out).zero_();
  padded_gradients_in_place.fetch_add(1, std::memory_order_relaxed);
  return dy_p;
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
    if (bias.has_value()) ctx->saved_data["bias"] = *bias;
    const int64_t out = weight.size(0), in = weight.size(1);
    const int64_t align = out % std::max<int64_t>(out_align, 1) == 0 ? 1 : out_align;
    ctx->saved_data["align"] = align;
    if (align == 1) return at::linear(x, weight, bias);
    // The product against the weight padded with zero rows to a multiple of `align`: every
    // extent and leading dimension of the GEMM is then a multiple of 8 (cuBLAS's fast kernels
    // need the extents too, not only the strides). The output is a view of its first `out`
    // columns; the padded weight is kept for the backward's dx.
    const int64_t padded = padded_width(out, align);
    const at::Tensor w_p = zero_padded(weight, 0, padded);
    const at::Tensor x2 = x.reshape({-1, in});
    const at::Tensor y_p = bias.has_value() ? at::addmm(zero_padded(*bias, 0, padded), x2, w_p.t()) : x2.mm(w_p.t());
    ctx->saved_data["padded_weight"] = w_p;
    std::vector<int64_t> sizes = x.sizes().vec();
    sizes.back() = padded;
    return y_p.view(sizes).narrow(-1, 0, out);
  }

  static variable_list backward(AutogradContext* ctx, variable_list grads) {
    const auto saved = ctx->get_saved_variables();
    const at::Tensor &x = saved[0], &w = saved[1];
    const at::Tensor& dy = grads[0];
    if (!dy.defined()) return {at::Tensor(), at::Tensor(), at::Tensor(), at::Tensor()};
    const int64_t out = w.size(0), in = w.size(1), align = ctx->saved_data["align"].toInt();
    at::Tensor dy2 = dy.reshape({-1, out}), dx, dw, db;
    if (align > 1) {
      // dy with zero columns against the padded weight's zero rows (aligned extents again);
      // dW and db read its first `out` columns, rows `padded` apart.
      const at::Tensor dy_p = padded_gradient(dy2, padded_width(out, align));
      if (ctx->needs_input_grad(0)) dx = dy_p.mm(ctx->saved_data["padded_weight"].toTensor()).view(x.sizes());
      dy2 = dy_p.narrow(1, 0, out);
    } else if (ctx->needs_input_grad(0)) {
      dx = dy2.mm(w).view(x.sizes());
    }
    if (ctx->needs_input_grad(1)) dw = weight_grad(ctx->saved_data["weight"].toTensor(), dy2, x.reshape({-1, in}));
    if (ctx->saved_data["has_bias"].toBool() && ctx->needs_input_grad(2)) db = bias_grad(ctx->saved_data["bias"].toTensor(), dy2);
    return {dx, dw, db, at::Tensor()};
  }
};

// The four linear layers that read one input (a Phi block's q, k, v and fc1 all read the
// normalised block input) as one autograd node. Their forwards are four plain GEMMs; the
// backward forms dx with the first GEMM and adds the other three products into it with
// `addmm_` (beta = 1), where autograd would write four products and sum them with three more
// passes over dx; each dW goes into its weight's `.grad` as in LinearIntoGrad.
//
// With the MLP's second layer (`w_out`, `b_out` defined) the fourth output is the MLP's,
// fc2(gelu(fc1(x))): the forward keeps a = fc1(x) and g = gelu(a) for the backward (as the
// separate nodes would), and the GELU runs in the epilogues of the GEMMs either side of it
// where the GPU GEMMs take them (fc1_gelu, dgelu).
struct SharedInputLinears : public torch::autograd::Function<SharedInputLinears> {
  static constexpr int kLayers = 4;
  // Inputs: x, the four weights, the four biases, then fc2's weight and bias.
  static constexpr int kInputs = 1 + 2 * kLayers + 2;

  static variable_list forward(AutogradContext* ctx, const at::Tensor& x, const at::Tensor& w0, const at::Tensor& w1,
                               const at::Tensor& w2, const at::Tensor& w3, const at::Tensor& b0, const at::Tensor& b1,
                               const at::Tensor& b2, const at::Tensor& b3, const std::optional<at::Tensor>& w_out_opt,
                               const std::optional<at::Tensor>& b_out_opt) {
    const std::array<const at::Tensor*, kLayers> ws{&w0, &w1, &w2, &w3}, bs{&b0, &b1, &b2, &b3};
    const bool mlp = w_out_opt.has_value() && b_out_opt.has_value();
    const at::Tensor w_out = mlp ? *w_out_opt : at::Tensor(), b_out = mlp ? *b_out_opt : at::Tensor();
    for (int i = 0; i < kLayers; ++i) {
      const at::Tensor &w = *ws[i], &b = *bs[i];
      if (w.dim() != 2 || x.dim() < 1 || x.size(-1) != w.size(1) || b.dim() != 1 || b.size(0) != w.size(0)) {
        throw std::invalid_argument("shared-input linears: x [..., " + std::to_string(x.dim() ? x.size(-1) : 0) +
                                    "] does not match layer " + std::to_string(i) + "'s weight " + c10::str(w.sizes()) +
                                    " and bias " + c10::str(b.sizes()));
      }
      ctx->saved_data["weight" + std::to_string(i)] = w;
      ctx->saved_data["bias" + std::to_string(i)] = b;
    }
    if (mlp && (w_out.dim() != 2 || w_out.size(1) != w3.size(0) || b_out.dim() != 1 ||
                b_out.size(0) != w_out.size(0))) {
      throw std::invalid_argument("shared-input linears: the MLP's second layer (weight " + c10::str(w_out.sizes()) +
                                  ") does not follow its first (weight " + c10::str(w3.sizes()) + ")");
    }
    variable_list ys;
    for (int i = 0; i < kLayers - (mlp ? 1 : 0); ++i) ys.push_back(at::linear(x, *ws[i], *bs[i]));
    ctx->saved_data["mlp"] = mlp;
    if (!mlp) {
      ctx->save_for_backward({x, w0, w1, w2, w3});
    } else {
      const int64_t in = x.size(-1);
      auto [a, g] = fc1_gelu(x.reshape({-1, in}), w3, b3);
      std::vector<int64_t> sizes = x.sizes().vec();
      sizes.back() = w_out.size(0);
      ys.push_back(at::linear(g, w_out, b_out).view(sizes));
      ctx->saved_data["weight_out"] = w_out;
      ctx->saved_data["bias_out"] = b_out;
      ctx->save_for_backward({x, w0, w1, w2, w3, w_out, a, g});
    }
    // An output no loss reads keeps an undefined gradient (no GEMMs over zeros for it).
    ctx->set_materialize_grads(false);
    return ys;
  }

  static variable_list backward(AutogradContext* ctx, variable_list grads) {
    const auto saved = ctx->get_saved_variables();
    const at::Tensor& x = saved[0];
    const int64_t in = x.size(-1);
    const at::Tensor x2 = x.reshape({-1, in});
    variable_list out(kInputs);
    const bool mlp = ctx->saved_data["mlp"].toBool();
    // The gradient at each layer's output ([rows, out]); with the MLP, the fourth comes from the
    // MLP output's below.
    std::array<at::Tensor, kLayers> dys;
    at::Tensor fc1_db;  // fc1's bias gradient where the MLP's backward GEMM formed it
    for (int i = 0; i < kLayers - (mlp ? 1 : 0); ++i) {
      if (grads[i].defined()) dys[i] = grads[i].reshape({-1, saved[1 + i].size(0)});
    }
    if (mlp && grads[kLayers - 1].defined()) {
      // fc2's gradients from dy at the MLP's output, then the gradient at fc1's output.
      const at::Tensor &w_out = saved[5], &a = saved[6], &g = saved[7];
      const at::Tensor dy2 = grads[kLayers - 1].reshape({-1, w_out.size(0)});
      if (ctx->needs_input_grad(kInputs - 2)) out[kInputs - 2] = weight_grad(ctx->saved_data["weight_out"].toTensor(), dy2, g);
      if (ctx->needs_input_grad(kInputs - 1)) out[kInputs - 1] = bias_grad(ctx->saved_data["bias_out"].toTensor(), dy2);
      std::tie(dys[kLayers - 1], fc1_db) = dgelu(dy2, w_out, a, ctx->needs_input_grad(2 * kLayers));
    }
    at::Tensor dx;
    for (int i = 0; i < kLayers; ++i) {
      const at::Tensor& dy2 = dys[i];
      if (!dy2.defined()) continue;
      const at::Tensor& w = saved[1 + i];
      if (ctx->needs_input_grad(0)) {
        if (dx.defined()) {
          dx.addmm_(dy2, w);
        } else {
          dx = dy2.mm(w);
        }
      }
      if (ctx->needs_input_grad(1 + i)) out[1 + i] = weight_grad(ctx->saved_data["weight" + std::to_string(i)].toTensor(), dy2, x2);
      if (ctx->needs_input_grad(1 + kLayers + i)) {
        const at::Tensor bias = ctx->saved_data["bias" + std::to_string(i)].toTensor();
        out[1 + kLayers + i] = i == kLayers - 1 && fc1_db.defined() ? bias_grad_formed(bias, fc1_db) : bias_grad(bias, dy2);
      }
    }
    if (dx.defined()) out[0] = dx.view(x.sizes());
    shared_input_backwards.fetch_add(1, std::memory_order_relaxed);
    return out;
  }
};

}  // namespace

extern "C" {

// `y = x Wᵀ + b` of `x` [..., in], `weight` [out, in] and `bias` [out] (`at::Tensor*`; `bias`
// may be null) with the backward above; rows of `y` start `out_align` elements apart where
// `out` is not a multiple of it (1: plain rows). On success `*out` is a new `at::Tensor*` the
// caller owns. Returns 0, or -1 with a message in `err`.
int pwm_linear_into_grad(void* x, void* weight, void* bias, int64_t out_align, void** out, char* err, size_t err_len) {
  return guarded(err, err_len, "linear_into_grad", [&] {
    const std::optional<at::Tensor> b =
        bias != nullptr ? std::optional<at::Tensor>(*static_cast<at::Tensor*>(bias)) : std::nullopt;
    at::Tensor y = LinearIntoGrad::apply(*static_cast<at::Tensor*>(x), *static_cast<at::Tensor*>(weight), b, out_align);
    *out = new at::Tensor(std::move(y));
    return 0;
  });
}

// q, k, v and fc1 of one block (SharedInputLinears): `x` and the four `weights` / `biases`
// (`at::Tensor*` each) give four new `at::Tensor*` in `outs`, which the caller owns; with fc2's
// `w_out` and `b_out` (both non-null) the fourth is the MLP's output. Returns 0, or -1 with a
// message in `err`.
int pwm_shared_input_linears(void* x, void* const* weights, void* const* biases, void* w_out, void* b_out, void** outs,
                             char* err, size_t err_len) {
  return guarded(err, err_len, "shared_input_linears", [&] {
    auto t = [](void* const* p, int i) -> const at::Tensor& { return *static_cast<at::Tensor*>(p[i]); };
    const bool mlp = w_out != nullptr && b_out != nullptr;
    auto maybe = [mlp](void* p) { return mlp ? std::optional<at::Tensor>(*static_cast<at::Tensor*>(p)) : std::nullopt; };
    variable_list ys = SharedInputLinears::apply(*static_cast<at::Tensor*>(x), t(weights, 0), t(weights, 1), t(weights, 2),
                                                 t(weights, 3), t(biases, 0), t(biases, 1), t(biases, 2), t(biases, 3),
                                                 maybe(w_out), maybe(b_out));
    for (int i = 0; i < SharedInputLinears::kLayers; ++i) outs[i] = new at::Tensor(std::move(ys[i]));
    return 0;
  });
}

// How many padded-row backward passes so far took their gradient's own padded storage.
int64_t pwm_linear_padded_gradients_in_place() { return padded_gradients_in_place.load(std::memory_order_relaxed); }

// How many backward passes so far added dW into the weight's `.grad` in place.
int64_t pwm_linear_into_grad_count() { return accumulated_in_place.load(std::memory_order_relaxed); }

// Hands over the GPU column sums of the bias gradients (a `ColumnSum`; null: libtorch's sum).
void pwm_linear_grad_use_column_sum(void* f) { column_sum.store(reinterpret_cast<ColumnSum>(f), std::memory_order_release); }

// Hands over the GPU GEMMs with the GELU epilogues (a `GeluLinear` and a `DgeluLinear`; null:
// the composition).
void pwm_linear_grad_use_gelu_gemms(void* forward, void* backward) {
  gelu_linear.store(reinterpret_cast<GeluLinear>(forward), std::memory_order_release);
  dgelu_linear.store(reinterpret_cast<DgeluLinear>(backward), std::memory_order_release);
}

// Registers the `n` gradients `grads` (`at::Tensor*` each, views into a flat gradient buffer)
// for the coming step, each deferred (csrc/deferred_zero.h: its first in-place write overwrites)
// where `defer[i]` is non-zero. Returns 0, or -1 with a message in `err`.
int pwm_grad_zero_watch(void* const* grads, const uint8_t* defer, size_t n, char* err, size_t err_len) {
  return guarded(err, err_len, "deferred gradient zeroing", [&] {
    for (size_t i = 0; i < n; ++i) deferred_zero::watch(*static_cast<at::Tensor*>(grads[i]), defer[i] != 0);
    return 0;
  });
}

// After a backward: zeroes the watched gradients among `grads` that are still deferred (nothing
// wrote them), unregisters all of them and sets `in_place[i]` to whether gradient i was written
// this step, only in place by this shim. `*zeroed` counts the zeroed ones. Returns 0, or -1
// with a message in `err`.
int pwm_grad_zero_settle(void* const* grads, uint8_t* in_place, size_t n, int64_t* zeroed, char* err, size_t err_len) {
  return guarded(err, err_len, "deferred gradient zeroing", [&] {
    *zeroed = 0;
    for (size_t i = 0; i < n; ++i) in_place[i] = deferred_zero::settle(*static_cast<at::Tensor*>(grads[i]), zeroed) ? 1 : 0;
    return 0;
  });
}

// How many in-place gradient writes so far overwrote a registered gradient (beta = 0).
int64_t pwm_grad_zero_overwrites() { return deferred_overwrites.load(std::memory_order_relaxed); }

// How many bias gradients the column-sum kernel added into `.grad` in place so far.
int64_t pwm_bias_sums_in_place() { return bias_sums_in_place.load(std::memory_order_relaxed); }

// How many backward passes of the shared-input node so far.
int64_t pwm_shared_input_backward_count() { return shared_input_backwards.load(std::memory_order_relaxed); }

}  // extern "C"
