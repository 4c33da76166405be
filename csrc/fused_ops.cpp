// Autograd functions around the fused CUDA kernels of csrc/fused_qk.cu, csrc/fused_add.cu and
// csrc/bounded_attention.cu, the launcher of the optimizer's csrc/fused_adamw.cu and the bias
// gradients' column sums (csrc/column_sum.cu) that csrc/linear_grad.cpp calls, for
// src/runtime/. The inference launchers are csrc/decode_ops.cpp.
//
// tch can neither define autograd functions nor launch custom kernels, so this file wraps the
// kernel launchers in a `torch::autograd::Function`: libtorch's autograd then calls the fused
// backward like any built-in op's, and the result is an ordinary tensor to tch.
//
// Every entry point catches all C++ exceptions and reports them as a message and status -1.
#include "fused_shim.h"
#include "shim_error.h"

#include "bounded_attention.h"
#include "column_sum.h"
#include "fused_adamw.h"
#include "fused_add.h"
#include "fused_qk.h"

#include <ATen/ATen.h>
#include <c10/cuda/CUDAGuard.h>
#include <c10/cuda/CUDAStream.h>
#include <torch/csrc/autograd/custom_function.h>

#include <algorithm>
#include <atomic>
#include <cstdint>
#include <cstdlib>
#include <cstring>
#include <exception>
#include <stdexcept>
#include <string>

namespace {

using torch::autograd::AutogradContext;
using torch::autograd::variable_list;

// The shims' shared helpers (csrc/fused_shim.h) and the error wrapper (csrc/shim_error.h).
using namespace pwm_shim;

// Whether the training qk kernels take their vector form where a call qualifies
// (csrc/fused_qk_vec.cuh): on unless PWM_QK_VECTOR=0, the A/B switch of benches/RESULTS.md.
bool vector_kernels() {
  const char* v = std::getenv("PWM_QK_VECTOR");
  return v == nullptr || std::strcmp(v, "0") != 0;
}

// Forward and backward passes that took the vector kernels (for the tests).
std::atomic<int64_t> qk_vector_passes{0};

// Whether this pass takes the vector kernels (counted).
bool take_vector_path(int dtype, const pwm_fused::QkShape& s, std::initializer_list<const void*> pointers) {
  const bool vector = vector_kernels() && pwm_fused::qk_vector_path(dtype, s, pointers);
  if (vector) qk_vector_passes.fetch_add(1, std::memory_order_relaxed);
  return vector;
}

struct QkNormRotary : public torch::autograd::Function<QkNormRotary> {
  static at::Tensor forward(AutogradContext* ctx, const at::Tensor& x_in, const at::Tensor& w, const at::Tensor& b,
                            const at::Tensor& cos_in, const at::Tensor& sin_in, double eps, int64_t heads,
                            int64_t rotary_dim) {
    pwm_fused::QkShape s = shape_of(x_in, w, b, cos_in, sin_in, heads, rotary_dim);
    const c10::cuda::CUDAGuard guard(x_in.device());
    const auto [x, x_row_stride] = qk_input(x_in);
    s.x_row_stride = x_row_stride;
    const at::Tensor cos = cos_in.contiguous(), sin = sin_in.contiguous();
    const at::Tensor wc = w.contiguous(), bc = b.contiguous();
    const int64_t B = x.size(0), L = x.size(1);
    at::Tensor out = at::empty({B, heads, L, s.head_dim}, x.options());
    at::Tensor mean = at::empty({s.rows}, x.options().dtype(at::kFloat));
    at::Tensor rstd = at::empty({s.rows}, x.options().dtype(at::kFloat));
    s.vector = take_vector_path(dtype_code(x), s, {x.data_ptr(), wc.data_ptr(), bc.data_ptr(), cos.data_ptr(), sin.data_ptr(), out.data_ptr()});
    void* stream = c10::cuda::getCurrentCUDAStream(x.device().index()).stream();
    raise_if(pwm_fused::qk_norm_rotary_forward(dtype_code(x), s, x.data_ptr(), wc.data_ptr(), bc.data_ptr(),
                                               cos.data_ptr(), sin.data_ptr(), float(eps), out.data_ptr(),
                                               mean.data_ptr<float>(), rstd.data_ptr<float>(), stream),
             "fused qk-norm rotary forward");
    ctx->save_for_backward({x, wc, cos, sin, mean, rstd});
    ctx->saved_data["heads"] = heads;
    ctx->saved_data["rotary_dim"] = rotary_dim;
    return out;
  }

  static variable_list backward(AutogradContext* ctx, variable_list grads) {
    const auto saved = ctx->get_saved_variables();
    const at::Tensor &x = saved[0], &w = saved[1], &cos = saved[2], &sin = saved[3], &mean = saved[4], &rstd = saved[5];
    const int64_t heads = ctx->saved_data["heads"].toInt();
    const int64_t rotary_dim = ctx->saved_data["rotary_dim"].toInt();
    pwm_fused::QkShape s = shape_of(x, w, w, cos, sin, heads, rotary_dim);
    s.x_row_stride = qk_input(x).second;  // x was saved as the forward read it
    const c10::cuda::CUDAGuard guard(x.device());
    // The incoming gradient may be a broadcast or a strided view (the kernel reads [B, H, L, Dh]),
    // or undefined where autograd knows it is zero.
    const int64_t B = x.size(0), L = x.size(1);
    const at::Tensor g = grads[0].defined() ? grads[0].to(x.scalar_type()).contiguous()
                                            : at::zeros({B, heads, L, s.head_dim}, x.options());
    const int device = x.device().index();
    at::Tensor dx = at::empty(x.sizes(), x.options());  // contiguous, as the kernel writes it
    s.vector = take_vector_path(dtype_code(x), s, {g.data_ptr(), x.data_ptr(), w.data_ptr(), cos.data_ptr(), sin.data_ptr(), dx.data_ptr()});
    const int blocks = pwm_fused::qk_backward_blocks(s, device);
    // The per-block partial sums (a workspace) and the parameter gradients the kernels form from them.
    at::Tensor parts = at::empty({2, blocks, s.head_dim}, x.options().dtype(at::kFloat));
    at::Tensor dw = at::empty({s.head_dim}, w.options()), db = at::empty({s.head_dim}, w.options());
    void* stream = c10::cuda::getCurrentCUDAStream(device).stream();
    raise_if(pwm_fused::qk_norm_rotary_backward(dtype_code(x), s, blocks, g.data_ptr(), x.data_ptr(), w.data_ptr(),
                                                cos.data_ptr(), sin.data_ptr(), mean.data_ptr<float>(),
                                                rstd.data_ptr<float>(), dx.data_ptr(), parts[0].data_ptr<float>(),
                                                parts[1].data_ptr<float>(), dw.data_ptr(), db.data_ptr(), stream),
             "fused qk-norm rotary backward");
    // No gradient for cos, sin (angles of position ids) nor for the scalars.
    return {dx, dw, db, at::Tensor(), at::Tensor(), at::Tensor(), at::Tensor(), at::Tensor()};
  }
};

// attn + mlp + x in one kernel; the backward of a sum hands the gradient to all three.
struct Add3 : public torch::autograd::Function<Add3> {
  static at::Tensor forward(AutogradContext* /*ctx*/, const at::Tensor& a_in, const at::Tensor& b_in,
                            const at::Tensor& c_in) {
    require(a_in.is_cuda(), "the summands must be CUDA tensors");
    for (const at::Tensor* t : {&b_in, &c_in}) {
      require(t->sizes() == a_in.sizes(), "the summands must have one shape");
      require(t->device() == a_in.device() && t->scalar_type() == a_in.scalar_type(), "the summands must share a device and a dtype");
    }
    const c10::cuda::CUDAGuard guard(a_in.device());
    const at::Tensor a = a_in.contiguous(), b = b_in.contiguous(), c = c_in.contiguous();
    at::Tensor out = at::empty_like(a);
    void* stream = c10::cuda::getCurrentCUDAStream(a.device().index()).stream();
    raise_if(pwm_fused::add3_forward(dtype_code(a), a.numel(), a.data_ptr(), b.data_ptr(), c.data_ptr(), out.data_ptr(), stream),
             "fused residual sum");
    return out;
  }

  static variable_list backward(AutogradContext* /*ctx*/, variable_list grads) {
    return {grads[0], grads[0], grads[0]};
  }
};

// Backward passes of Add3LayerNorm (for the tests: that the training node runs at all).
std::atomic<int64_t> residual_norm_backwards{0};

// Training: x = attn + mlp + residual and h = the next LayerNorm of x as one node (bf16 or fp16,
// csrc/fused_add.cu), one kernel each way. Only x is kept: the backward recomputes the norm's
// statistics from it. x's gradient, its other reader's plus the norm's, is each summand's.
struct Add3LayerNorm : public torch::autograd::Function<Add3LayerNorm> {
  static variable_list forward(AutogradContext* ctx, const at::Tensor& a_in, const at::Tensor& b_in,
                               const at::Tensor& c_in, const at::Tensor& w_in, const at::Tensor& bias_in, double eps) {
    require(a_in.is_cuda() && a_in.dim() >= 1, "the summands must be CUDA tensors [..., D]");
    const int64_t dim = a_in.size(-1);
    require(a_in.scalar_type() == at::kBFloat16 || a_in.scalar_type() == at::kHalf, "the training residual norm takes bf16 or fp16");
    require(dim % 8 == 0 && dim <= pwm_fused::kAdd3NormMaxDim, "the normalised width must be a multiple of 8 up to 4096");
    for (const at::Tensor* t : {&b_in, &c_in}) {
      require(t->sizes() == a_in.sizes(), "the summands must have one shape");
      require(t->device() == a_in.device() && t->scalar_type() == a_in.scalar_type(), "the summands must share a device and a dtype");
    }
    for (const at::Tensor* t : {&w_in, &bias_in}) {
      require(t->dim() == 1 && t->size(0) == dim && t->device() == a_in.device() && t->scalar_type() == a_in.scalar_type(),
              "the LayerNorm weight and bias must be [D] of the summands' dtype and device");
    }
    const c10::cuda::CUDAGuard guard(a_in.device());
    const at::Tensor a = a_in.contiguous(), b = b_in.contiguous(), c = c_in.contiguous();
    const at::Tensor w = w_in.contiguous(), bias = bias_in.contiguous();
    at::Tensor x = at::empty_like(a), h = at::empty_like(a);
    void* stream = c10::cuda::getCurrentCUDAStream(a.device().index()).stream();
    raise_if(pwm_fused::add3_layer_norm_forward(dtype_code(a), a.numel() / dim, dim, a.data_ptr(), b.data_ptr(), false,
                                                c.data_ptr(), w.data_ptr(), bias.data_ptr(), float(eps), x.data_ptr(),
                                                h.data_ptr(), stream),
             "training residual sum + LayerNorm");
    ctx->save_for_backward({x, w});
    ctx->saved_data["eps"] = eps;
    // An output no loss reads keeps an undefined gradient (the last block's x).
    ctx->set_materialize_grads(false);
    return {x, h};
  }

  static variable_list backward(AutogradContext* ctx, variable_list grads) {
    const at::Tensor &dx_in = grads[0], &dh_in = grads[1];
    if (!dh_in.defined()) return {dx_in, dx_in, dx_in, at::Tensor(), at::Tensor(), at::Tensor()};
    const auto saved = ctx->get_saved_variables();
    const at::Tensor &x = saved[0], &w = saved[1];
    const c10::cuda::CUDAGuard guard(x.device());
    const int64_t dim = x.size(-1), rows = x.numel() / dim;
    const at::Tensor dh = dh_in.contiguous(), dx = dx_in.defined() ? dx_in.contiguous() : at::Tensor();
    const int device = x.device().index();
    const int splits = pwm_fused::add3_layer_norm_backward_splits(rows, device);
    at::Tensor g = at::empty_like(x);
    at::Tensor parts = at::empty({2, splits, dim}, x.options().dtype(at::kFloat));
    at::Tensor sums = at::empty({2, dim}, x.options().dtype(at::kFloat));
    void* stream = c10::cuda::getCurrentCUDAStream(device).stream();
    raise_if(pwm_fused::add3_layer_norm_backward(dtype_code(x), rows, dim, x.data_ptr(), w.data_ptr(), dh.data_ptr(),
                                                 dx.defined() ? dx.data_ptr() : nullptr, float(ctx->saved_data["eps"].toDouble()),
                                                 g.data_ptr(), splits, parts[0].data_ptr<float>(), parts[1].data_ptr<float>(),
                                                 sums[0].data_ptr<float>(), sums[1].data_ptr<float>(), stream),
             "training residual sum + LayerNorm backward");
    residual_norm_backwards.fetch_add(1, std::memory_order_relaxed);
    return {g, g, g, sums[0].to(w.scalar_type()), sums[1].to(w.scalar_type()), at::Tensor()};
  }
};

// Attention of q, k, v [B, H, L, Dh] (bf16, one CUDA device) where row i of sample b sees keys
// 0 .. bounds[b][i] - 1 (int32 [B, L], each in 1 ..= L). The output is a [B, H, L, Dh] view of a
// [B, L, H, Dh] tensor, so merging the heads afterwards is free.
struct BoundedAttention : public torch::autograd::Function<BoundedAttention> {
  static at::Tensor forward(AutogradContext* ctx, const at::Tensor& q_in, const at::Tensor& k_in,
                            const at::Tensor& v_in, const at::Tensor& bounds, double scale) {
    require(q_in.is_cuda() && q_in.dim() == 4, "q must be a CUDA tensor [B, H, L, Dh]");
    require(k_in.sizes() == q_in.sizes() && v_in.sizes() == q_in.sizes(), "q, k and v must have one shape [B, H, L, Dh]");
    for (const at::Tensor* t : {&q_in, &k_in, &v_in}) {
      require(t->device() == q_in.device() && t->scalar_type() == at::kBFloat16, "q, k and v must be bf16 on one device");
    }
    const int64_t B = q_in.size(0), H = q_in.size(1), L = q_in.size(2), D = q_in.size(3);
    require(D == 32 || D == 64, "bounded attention takes head dims 32 and 64");
    require(bounds.device() == q_in.device() && bounds.scalar_type() == at::kInt && bounds.dim() == 2 &&
                bounds.size(0) == B && bounds.size(1) == L && bounds.is_contiguous(),
            "the bounds must be contiguous int32 [B, L] on q's device");
    const c10::cuda::CUDAGuard guard(q_in.device());
    const at::Tensor q = attention_operand(q_in), k = attention_operand(k_in), v = attention_operand(v_in);
    const pwm_fused::BoundedShape s = shape(q, scale);
    at::Tensor out = at::empty({B, L, H, D}, q.options());
    at::Tensor lse2 = at::empty({B, H, L}, q.options().dtype(at::kFloat));
    void* stream = c10::cuda::getCurrentCUDAStream(q.device().index()).stream();
    raise_if(pwm_fused::bounded_attention_forward(s, q.data_ptr(), strides_of(q), k.data_ptr(), strides_of(k), v.data_ptr(),
                                                  strides_of(v), bounds.data_ptr<int32_t>(), out.data_ptr(),
                                                  lse2.data_ptr<float>(), stream),
             "bounded attention forward");
    at::Tensor o = out.permute({0, 2, 1, 3});
    // The largest bound of each row block, which the backward's tile skipping reads, and the
    // smallest, which says where it can leave the mask out (a partial last block gets 0: masked).
    const int64_t blk = pwm_fused::kBoundedBlock, tiles = (L + blk - 1) / blk;
    const auto [block_min, block_max] = at::aminmax(at::constant_pad_nd(bounds, {0, tiles * blk - L}, 0).view({B, tiles, blk}), -1);
    ctx->save_for_backward({q, k, v, o, lse2});
    ctx->saved_data["bounds"] = bounds;
    ctx->saved_data["block_max"] = block_max.contiguous();
    ctx->saved_data["block_min"] = block_min.contiguous();
    ctx->saved_data["scale"] = scale;
    return o;
  }

  static variable_list backward(AutogradContext* ctx, variable_list grads) {
    const auto saved = ctx->get_saved_variables();
    const at::Tensor &q = saved[0], &k = saved[1], &v = saved[2], &o = saved[3], &lse2 = saved[4];
    const at::Tensor bounds = ctx->saved_data["bounds"].toTensor();
    const at::Tensor block_max = ctx->saved_data["block_max"].toTensor();
    const at::Tensor block_min = ctx->saved_data["block_min"].toTensor();
    const double scale = ctx->saved_data["scale"].toDouble();
    const c10::cuda::CUDAGuard guard(q.device());
    if (!grads[0].defined()) return {at::Tensor(), at::Tensor(), at::Tensor(), at::Tensor(), at::Tensor()};
    const at::Tensor dout = attention_operand(grads[0].to(at::kBFloat16));
    const pwm_fused::BoundedShape s = shape(q, scale);
    void* stream = c10::cuda::getCurrentCUDAStream(q.device().index()).stream();
    const int64_t B = q.size(0), H = q.size(1), L = q.size(2), D = q.size(3);
    const bool fused = fused_passes();
    at::Tensor delta, dq_accum, dq;
    if (fused) {
      delta = at::empty({B, H, L}, q.options().dtype(at::kFloat));
      dq_accum = at::empty(q.sizes(), q.options().dtype(at::kFloat));
      raise_if(pwm_fused::bounded_attention_prepare(s, dout.data_ptr(), strides_of(dout), o.data_ptr(), strides_of(o),
                                                    delta.data_ptr<float>(), dq_accum.data_ptr<float>(), stream),
               "bounded attention backward's row statistics");
    } else {
      delta = (dout.to(at::kFloat) * o.to(at::kFloat)).sum(-1).contiguous();
      dq_accum = at::zeros(q.sizes(), q.options().dtype(at::kFloat));
    }
    // dV in the [B, L, H, Dh] layout v came from (the heads of the q|k|v projection), so the
    // view back to [B, L, H*Dh] costs no copy; dK in [B, H, L, Dh], as the qk backward reads it.
    at::Tensor dk = at::empty(q.sizes(), q.options());
    at::Tensor dv = fused ? at::empty({B, L, H, D}, q.options()).permute({0, 2, 1, 3}) : at::empty(q.sizes(), q.options());
    raise_if(pwm_fused::bounded_attention_backward(s, q.data_ptr(), strides_of(q), k.data_ptr(), strides_of(k),
                                                   v.data_ptr(), strides_of(v), dout.data_ptr(), strides_of(dout),
                                                   bounds.data_ptr<int32_t>(), block_max.data_ptr<int32_t>(),
                                                   block_min.data_ptr<int32_t>(), lse2.data_ptr<float>(), delta.data_ptr<float>(),
                                                   dq_accum.data_ptr<float>(), dk.data_ptr(), strides_of(dk),
                                                   dv.data_ptr(), strides_of(dv), stream),
             "bounded attention backward");
    if (fused) {
      dq = at::empty(q.sizes(), q.options());
      raise_if(pwm_fused::bounded_attention_finish_dq(s, dq_accum.data_ptr<float>(), dq.data_ptr(), stream),
               "bounded attention backward's dQ");
    } else {
      dq = dq_accum.mul(scale).to(at::kBFloat16);
    }
    return {dq, dk, dv, at::Tensor(), at::Tensor()};
  }

  // The backward's row statistics, dQ conversion and dV layout in pwm's own passes
  // (bounded_attention_prepare / _finish_dq); PWM_BOUNDED_PREP=0 keeps libtorch's five
  // element-wise ops and a contiguous dV (the A/B of benches/RESULTS.md).
  static bool fused_passes() {
    const char* v = std::getenv("PWM_BOUNDED_PREP");
    return v == nullptr || std::strcmp(v, "0") != 0;
  }

  static pwm_fused::BoundedShape shape(const at::Tensor& q, double scale) {
    pwm_fused::BoundedShape s;
    s.batch = int(q.size(0));
    s.heads = int(q.size(1));
    s.len = int(q.size(2));
    s.head_dim = int(q.size(3));
    s.scale = float(scale);
    s.scale_log2 = float(scale * 1.4426950408889634);
    auto on = [](const char* name) {
      const char* v = std::getenv(name);
      return v == nullptr || std::strcmp(v, "0") != 0;
    };
    s.ldmatrix = on("PWM_BOUNDED_LDMATRIX");
    s.wide_forward = on("PWM_BOUNDED_WIDE_FWD");
    s.vec4_dq = on("PWM_BOUNDED_DQ_VEC4");
    s.wide_backward = on("PWM_BOUNDED_WIDE_BWD");
    const char* rows32 = std::getenv("PWM_BOUNDED_FWD_ROWS32");
    s.forward_rows32 = rows32 == nullptr ? 1 : std::atoi(rows32);
    s.one_barrier = on("PWM_BOUNDED_ONE_BARRIER");
    s.mask_skip = on("PWM_BOUNDED_MASK_SKIP");
    s.paired_products = on("PWM_BOUNDED_BWD_PAIRED");
    s.hold_kv = on("PWM_BOUNDED_BWD_HOLD_KV");
    s.wgmma = on("PWM_BOUNDED_WGMMA");
    s.wgmma_rs = on("PWM_BOUNDED_WGMMA_RS");
    s.wgmma_dq = on("PWM_BOUNDED_WGMMA_DQ");
    s.backward_ahead = on("PWM_BOUNDED_BWD_AHEAD");
    s.wgmma_forward = on("PWM_BOUNDED_WGMMA_FWD");
    // Off unless asked for: one layer's attention was 0.920 ms with it and 0.900 without in
    // round 51's call (H200, benches/RESULTS.md).
    const char* overlap = std::getenv("PWM_BOUNDED_FWD_OVERLAP");
    s.forward_overlap = overlap != nullptr && std::strcmp(overlap, "0") != 0;
    return s;
  }
};

// Whether the bias gradients take the column-sum kernel: on unless PWM_BIAS_COLUMN_SUM=0 (the
// A/B of benches/RESULTS.md).
bool column_sum_enabled() {
  const char* v = std::getenv("PWM_BIAS_COLUMN_SUM");
  return v == nullptr || std::strcmp(v, "0") != 0;
}

// csrc/linear_grad.cpp's `ColumnSum`: Σ_rows dy2 ([rows, cols] bf16, width contiguous) into
// `into` ([cols] bf16, contiguous, dy2's device), added to its values when `accumulate`. False
// (nothing done) where the kernel does not take the operands.
bool column_sum_into(const at::Tensor& dy2, const at::Tensor& into, bool accumulate) {
  const int64_t cols = dy2.dim() == 2 ? dy2.size(1) : 0;
  const bool ok = column_sum_enabled() && dy2.is_cuda() && dy2.scalar_type() == at::kBFloat16 && dy2.dim() == 2 &&
                  dy2.stride(1) == 1 && cols % 8 == 0 && dy2.stride(0) % 8 == 0 && dy2.stride(0) >= cols &&
                  reinterpret_cast<uintptr_t>(dy2.data_ptr()) % 16 == 0 && into.scalar_type() == at::kBFloat16 &&
                  into.is_contiguous() && into.numel() == cols && into.device() == dy2.device();
  if (!ok) return false;
  const c10::cuda::CUDAGuard guard(dy2.device());
  const int device = dy2.device().index();
  const int splits = pwm_fused::column_sum_splits(dy2.size(0), cols, device);
  at::Tensor partial = at::empty({splits, cols}, dy2.options().dtype(at::kFloat));
  void* stream = c10::cuda::getCurrentCUDAStream(device).stream();
  raise_if(pwm_fused::column_sum_bf16(dy2.data_ptr(), dy2.size(0), cols, dy2.stride(0), splits, partial.data_ptr<float>(),
                                      into.data_ptr(), accumulate, stream),
           "bias gradient column sums");
  return true;
}

}  // namespace

extern "C" {

// The column sums of the bias gradients, for pwm_linear_grad_use_column_sum (csrc/linear_grad.cpp).
void* pwm_fused_column_sum() { return reinterpret_cast<void*>(&column_sum_into); }

// How many qk-norm rotary passes took the vector kernels so far.
int64_t pwm_qk_vector_passes() { return qk_vector_passes.load(std::memory_order_relaxed); }

// a + b + c with autograd (three `at::Tensor*` of one shape, dtype and CUDA device); on success
// `*out` is a new `at::Tensor*` the caller owns. Returns 0, or -1 with a message in `err`.
int pwm_add3(void* a, void* b, void* c, void** out, char* err, size_t err_len) {
  return guarded(err, err_len, "the fused residual sum", [&] {
    at::Tensor y = Add3::apply(*static_cast<at::Tensor*>(a), *static_cast<at::Tensor*>(b), *static_cast<at::Tensor*>(c));
    *out = new at::Tensor(std::move(y));
    return 0;
  });
}

// Training: (x, h) = (a + b + c, LayerNorm(x) * weight + bias) with autograd (Add3LayerNorm):
// `at::Tensor*` handles; on success `*x_out` and `*h_out` are new `at::Tensor*` the caller owns.
// Returns 0, or -1 with a message in `err`.
int pwm_add3_layer_norm_train(void* a, void* b, void* c, void* weight, void* bias, double eps, void** x_out, void** h_out,
                              char* err, size_t err_len) {
  return guarded(err, err_len, "the training residual sum + LayerNorm", [&] {
    auto t = [](void* p) -> const at::Tensor& { return *static_cast<at::Tensor*>(p); };
    variable_list xh = Add3LayerNorm::apply(t(a), t(b), t(c), t(weight), t(bias), eps);
    *x_out = new at::Tensor(std::move(xh[0]));
    *h_out = new at::Tensor(std::move(xh[1]));
    return 0;
  });
}

// How many backward passes of the training residual sum + LayerNorm so far.
int64_t pwm_residual_norm_backwards() { return residual_norm_backwards.load(std::memory_order_relaxed); }

// rotary(LayerNorm(split_heads(x))) with autograd: `x`, `weight`, `bias`, `cos`, `sin` are
// `at::Tensor*` as tch hands them out; on success `*out` is a new `at::Tensor*` [B, H, L, Dh]
// that the caller owns. Returns 0, or -1 with a message in `err`.
int pwm_qk_norm_rotary(void* x, void* weight, void* bias, void* cos, void* sin, double eps, int64_t heads,
                       int64_t rotary_dim, void** out, char* err, size_t err_len) {
  return guarded(err, err_len, "the fused qk-norm rotary op", [&] {
    at::Tensor y = QkNormRotary::apply(*static_cast<at::Tensor*>(x), *static_cast<at::Tensor*>(weight),
                                       *static_cast<at::Tensor*>(bias), *static_cast<at::Tensor*>(cos),
                                       *static_cast<at::Tensor*>(sin), eps, heads, rotary_dim);
    *out = new at::Tensor(std::move(y));
    return 0;
  });
}

// One AdamW step over a shard (src/optim/adamw.rs) on `grad` × `grad_scale`: `grad`, `master`, `exp_avg`, `exp_avg_sq` and
// `param_out` (nullptr when the master is the parameter buffer) are `at::Tensor*` of one length on
// one CUDA device, contiguous; the moments and the master fp32. Updates them in place on the
// current stream, on at most `max_blocks` blocks when > 0 (pwm_fused::adamw_step). Returns 0,
// or -1 with a message in `err`.
int pwm_adamw_step(void* grad, void* master, void* exp_avg, void* exp_avg_sq, void* param_out, int64_t decay_end,
                   double lr, double beta1, double beta2, double eps, double weight_decay, double bias_correction1,
                   double bias_correction2_sqrt, double grad_scale, int64_t max_blocks, char* err, size_t err_len) {
  return guarded(err, err_len, "the fused AdamW step", [&] {
    const at::Tensor& g = *static_cast<at::Tensor*>(grad);
    const at::Tensor& p = *static_cast<at::Tensor*>(master);
    const at::Tensor& m = *static_cast<at::Tensor*>(exp_avg);
    const at::Tensor& v = *static_cast<at::Tensor*>(exp_avg_sq);
    const at::Tensor* out = static_cast<at::Tensor*>(param_out);
    require(p.is_cuda(), "the master weights must be a CUDA tensor");
    for (const at::Tensor* t : {&g, &p, &m, &v}) {
      require(t->device() == p.device() && t->dim() == 1 && t->numel() == p.numel() && t->is_contiguous(),
              "gradient, master and moments must be contiguous [n] on one device");
    }
    for (const at::Tensor* t : {&p, &m, &v}) require(t->scalar_type() == at::kFloat, "the master and the moments must be fp32");
    if (out != nullptr) {
      require(out->device() == p.device() && out->numel() == p.numel() && out->is_contiguous(),
              "the parameter copy must be contiguous [n] on the master's device");
    }
    const c10::cuda::CUDAGuard guard(p.device());
    pwm_fused::AdamWScalars s;
    s.n = p.numel();
    s.decay_end = decay_end;
    s.decay_factor = float(1.0 - lr * weight_decay);
    s.lerp_weight = float(1.0 - beta1);
    s.beta2 = float(beta2);
    s.one_minus_beta2 = float(1.0 - beta2);
    s.inv_bias_correction2 = float(1.0) / float(bias_correction2_sqrt);
    s.eps = float(eps);
    s.neg_step_size = float(-(lr / bias_correction1));
    s.grad_scale = float(grad_scale);
    void* stream = c10::cuda::getCurrentCUDAStream(p.device().index()).stream();
    raise_if(pwm_fused::adamw_step(dtype_code(g), out != nullptr ? dtype_code(*out) : 0, s, g.data_ptr(),
                                   p.data_ptr<float>(), m.data_ptr<float>(), v.data_ptr<float>(),
                                   out != nullptr ? out->data_ptr() : nullptr, max_blocks, stream),
             "fused AdamW step");
    return 0;
  });
}

// Bounded attention with autograd (csrc/bounded_attention.cu): `q`, `k`, `v` `at::Tensor*` bf16
// [B, H, L, Dh], `bounds` int32 [B, L]; on success `*out` is a new `at::Tensor*` [B, H, L, Dh]
// that the caller owns. Returns 0, or -1 with a message in `err`.
int pwm_bounded_attention(void* q, void* k, void* v, void* bounds, double scale, void** out, char* err, size_t err_len) {
  return guarded(err, err_len, "bounded attention", [&] {
    at::Tensor y = BoundedAttention::apply(*static_cast<at::Tensor*>(q), *static_cast<at::Tensor*>(k),
                                           *static_cast<at::Tensor*>(v), *static_cast<at::Tensor*>(bounds), scale);
    *out = new at::Tensor(std::move(y));
    return 0;
  });
}

}  // extern "C"
