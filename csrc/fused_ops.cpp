// Autograd functions around the fused CUDA kernels of csrc/fused_qk.cu, csrc/fused_add.cu and
// csrc/bounded_attention.cu, and the launchers of the optimizer's csrc/fused_adamw.cu and of the
// decode steps' csrc/decode_attention.cu, csrc/greedy_head.cu and csrc/row_gemv.cu, for
// src/runtime/.
//
// tch can neither define autograd functions nor launch custom kernels, so this file wraps the
// kernel launchers in a `torch::autograd::Function`: libtorch's autograd then calls the fused
// backward like any built-in op's, and the result is an ordinary tensor to tch.
//
// Every entry point catches all C++ exceptions and reports them as a message and status -1.
#include "shim_error.h"

#include "bounded_attention.h"
#include "decode_attention.h"
#include "fused_adamw.h"
#include "fused_add.h"
#include "fused_qk.h"
#include "greedy_head.h"
#include "row_gemv.h"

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

using pwm_shim::guarded;
using pwm_shim::write_error;

int dtype_code(const at::Tensor& t) {
  switch (t.scalar_type()) {
    case at::kFloat: return 0;
    case at::kBFloat16: return 1;
    case at::kHalf: return 2;
    default: throw std::invalid_argument(std::string("dtype ") + c10::toString(t.scalar_type()) + " is not fp32, bf16 or fp16");
  }
}

void require(bool ok, const std::string& what) {
  if (!ok) throw std::invalid_argument(what);
}

void raise_if(const char* launch_error, const char* what) {
  if (launch_error != nullptr) throw std::runtime_error(std::string(what) + ": " + launch_error);
}

// Checks the inputs of the forward and returns the kernels' view of the shapes.
pwm_fused::QkShape shape_of(const at::Tensor& x, const at::Tensor& w, const at::Tensor& b, const at::Tensor& cos,
                            const at::Tensor& sin, int64_t heads, int64_t rotary_dim) {
  require(x.is_cuda() && x.dim() == 3, "x must be a CUDA tensor [B, L, H*Dh]");
  require(heads > 0 && x.size(2) % heads == 0, "the width of x must be a multiple of the head count");
  const int64_t dh = x.size(2) / heads;
  require(dh <= pwm_fused::kMaxHeadDim, "the head dim must be at most 256");
  require(rotary_dim >= 0 && rotary_dim <= dh && rotary_dim % 2 == 0, "the rotary dim must be even and at most the head dim");
  for (const at::Tensor* t : {&w, &b, &cos, &sin}) {
    require(t->device() == x.device(), "every input must be on x's device");
    require(t->scalar_type() == x.scalar_type(), "weight, bias, cos and sin must have x's dtype");
  }
  require(w.dim() == 1 && w.size(0) == dh && b.dim() == 1 && b.size(0) == dh, "weight and bias must be [Dh]");
  require(cos.sizes() == sin.sizes(), "cos and sin must have the same shape");
  const int64_t B = x.size(0), L = x.size(1);
  require(cos.dim() == 4 && (cos.size(0) == 1 || cos.size(0) == B) && cos.size(1) == 1 && cos.size(2) == L &&
              cos.size(3) == rotary_dim,
          "cos and sin must be [B or 1, 1, L, R]");
  pwm_fused::QkShape s;
  s.rows = B * L * heads;
  s.seq = L;
  s.heads = heads;
  s.head_dim = int(dh);
  s.rotary_dim = int(rotary_dim);
  s.cos_batch_stride = cos.size(0) == 1 ? 0 : L * rotary_dim;
  s.x_row_stride = x.size(2);  // the caller passes x as the kernels read it (qk_input)
  return s;
}

// x as the qk kernels read it: [B, L, H*Dh] whose (b, l) rows are evenly spaced with the width
// contiguous (the q or k columns of a fused q|k|v projection are, at a row stride of 3 H*Dh),
// else a contiguous copy. Returns the stride between rows.
std::pair<at::Tensor, int64_t> qk_input(const at::Tensor& x) {
  const int64_t L = x.size(1), row = x.stride(1);
  const bool rows_ok = x.stride(2) == 1 && row >= x.size(2) && (x.size(0) == 1 || x.stride(0) == L * row);
  if (rows_ok) return {x, row};
  at::Tensor c = x.contiguous();
  return {c, c.size(2)};
}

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

// A [B, H, L, Dh] bf16 operand as the attention kernels read it: head dim contiguous and every
// row 16-byte aligned, else a contiguous copy.
at::Tensor attention_operand(const at::Tensor& t) {
  const bool ok = t.stride(3) == 1 && t.stride(2) % 8 == 0 && t.stride(1) % 8 == 0 && t.stride(0) % 8 == 0 &&
                  reinterpret_cast<uintptr_t>(t.data_ptr()) % 16 == 0;
  return ok ? t : t.contiguous();
}

pwm_fused::BhlStrides strides_of(const at::Tensor& t) { return {t.stride(0), t.stride(1), t.stride(2)}; }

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
    // The largest bound of each row block, which the backward's tile skipping reads.
    const int64_t blk = pwm_fused::kBoundedBlock, tiles = (L + blk - 1) / blk;
    at::Tensor block_max = at::constant_pad_nd(bounds, {0, tiles * blk - L}, 0).view({B, tiles, blk}).amax(-1).contiguous();
    ctx->save_for_backward({q, k, v, o, lse2});
    ctx->saved_data["bounds"] = bounds;
    ctx->saved_data["block_max"] = block_max;
    ctx->saved_data["scale"] = scale;
    return o;
  }

  static variable_list backward(AutogradContext* ctx, variable_list grads) {
    const auto saved = ctx->get_saved_variables();
    const at::Tensor &q = saved[0], &k = saved[1], &v = saved[2], &o = saved[3], &lse2 = saved[4];
    const at::Tensor bounds = ctx->saved_data["bounds"].toTensor();
    const at::Tensor block_max = ctx->saved_data["block_max"].toTensor();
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
                                                   lse2.data_ptr<float>(), delta.data_ptr<float>(),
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
    const char* ldsm = std::getenv("PWM_BOUNDED_LDMATRIX");
    s.ldmatrix = ldsm == nullptr || std::strcmp(ldsm, "0") != 0;
    return s;
  }
};

}  // namespace

extern "C" {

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

// Inference only (no autograd): `x_out` = a + b + c and `h_out` = LayerNorm(x_out) with `weight`
// and `bias` [D] and `eps`, where a, b, c are `at::Tensor*` of one shape [..., D], dtype and CUDA
// device (b may instead be one row [D], added to every row), and `x_out`, `h_out` contiguous
// tensors of that shape the caller allocated (written in place). Returns 0, or -1 with a message
// in `err`.
int pwm_add3_layer_norm(void* a_in, void* b_in, void* c_in, void* w_in, void* bias_in, double eps, void* x_out_in,
                        void* h_out_in, char* err, size_t err_len) {
  return guarded(err, err_len, "the fused residual sum + LayerNorm", [&] {
    const at::Tensor& a_t = *static_cast<at::Tensor*>(a_in);
    const at::Tensor& b_t = *static_cast<at::Tensor*>(b_in);
    const at::Tensor& c_t = *static_cast<at::Tensor*>(c_in);
    const at::Tensor& w_t = *static_cast<at::Tensor*>(w_in);
    const at::Tensor& bias_t = *static_cast<at::Tensor*>(bias_in);
    at::Tensor& x_out = *static_cast<at::Tensor*>(x_out_in);
    at::Tensor& h_out = *static_cast<at::Tensor*>(h_out_in);
    require(a_t.is_cuda() && a_t.dim() >= 1, "the summands must be CUDA tensors [..., D]");
    const int64_t dim = a_t.size(-1);
    // b: a summand of a's shape, or one row [D] added to every row (a bias).
    const bool b_broadcast = b_t.dim() == 1 && a_t.dim() > 1;
    require(b_t.sizes() == a_t.sizes() || (b_broadcast && b_t.size(0) == dim), "b must have the summands' shape or be one row [D]");
    for (const at::Tensor* t : std::initializer_list<const at::Tensor*>{&b_t, &c_t, &x_out, &h_out}) {
      require(t == &b_t || t->sizes() == a_t.sizes(), "the summands and the outputs must have one shape");
      require(t->device() == a_t.device() && t->scalar_type() == a_t.scalar_type(), "the summands and the outputs must share a device and a dtype");
    }
    for (const at::Tensor* t : {&w_t, &bias_t}) {
      require(t->dim() == 1 && t->size(0) == dim && t->device() == a_t.device() && t->scalar_type() == a_t.scalar_type(),
              "the LayerNorm weight and bias must be [D] of the summands' dtype and device");
    }
    require(x_out.is_contiguous() && h_out.is_contiguous(), "the outputs must be contiguous");
    require(!at::GradMode::is_enabled() || !(a_t.requires_grad() || b_t.requires_grad() || c_t.requires_grad() || w_t.requires_grad()),
            "the fused residual sum + LayerNorm has no backward: run it under no_grad");
    const c10::cuda::CUDAGuard guard(a_t.device());
    const at::Tensor a = a_t.contiguous(), b = b_t.contiguous(), c = c_t.contiguous();
    const at::Tensor w = w_t.contiguous(), bias = bias_t.contiguous();
    void* stream = c10::cuda::getCurrentCUDAStream(a.device().index()).stream();
    raise_if(pwm_fused::add3_layer_norm_forward(dtype_code(a), a.numel() / std::max<int64_t>(dim, 1), dim, a.data_ptr(), b.data_ptr(),
                                                b_broadcast, c.data_ptr(), w.data_ptr(), bias.data_ptr(), float(eps),
                                                x_out.data_ptr(), h_out.data_ptr(), stream),
             "fused residual sum + LayerNorm");
    return 0;
  });
}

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

// A decode step's q, k, v (csrc/fused_qk.h `qkv_decode`, no autograd: decoding runs under
// no_grad): `qkv` [B, T, 3 H*Dh] the packed projection (width contiguous, rows evenly spaced:
// contiguous, or the leading columns of a block's q|k|v|fc1 GEMM), the q and k LayerNorms' weight and bias
// [Dh], `cos` / `sin` [B or 1, 1, T, R], `positions` int64 [T], and the layer's caches `k_cache`,
// `v_cache` [B, H, M, Dh] (contiguous), written in place at the positions. `gelu_in`,
// `gelu_out`: null, or [B, T, F] tensors of qkv's dtype (width contiguous, rows evenly spaced):
// the kernel also writes GELU(tanh) of the first into the second. On success `*out` is a new
// `at::Tensor*`: q [B, H, T, Dh]. Returns 0, or -1 with a message in `err`.
int pwm_qkv_decode(void* qkv_in, void* qw, void* qb, void* kw, void* kb, void* cos_in, void* sin_in, void* pos_in,
                   double eps, int64_t heads, int64_t rotary_dim, void* k_cache_in, void* v_cache_in, void* gelu_in,
                   void* gelu_out, void** out, char* err, size_t err_len) {
  return guarded(err, err_len, "the fused decode q/k/v op", [&] {
    const at::Tensor& qkv = *static_cast<at::Tensor*>(qkv_in);
    const at::Tensor& pos = *static_cast<at::Tensor*>(pos_in);
    at::Tensor& k_cache = *static_cast<at::Tensor*>(k_cache_in);
    at::Tensor& v_cache = *static_cast<at::Tensor*>(v_cache_in);
    require(qkv.is_cuda() && qkv.dim() == 3 && qkv.size(2) % 3 == 0 && qkv.stride(2) == 1 && qkv.stride(1) >= qkv.size(2) &&
                (qkv.size(0) == 1 || qkv.stride(0) == qkv.size(1) * qkv.stride(1)),
            "qkv must be a CUDA tensor [B, T, 3 H*Dh] with its width contiguous and its rows evenly spaced");
    require(!at::GradMode::is_enabled() || !qkv.requires_grad(), "the fused decode q/k/v op has no backward: run it under no_grad");
    const int64_t B = qkv.size(0), T = qkv.size(1), width = qkv.size(2) / 3;
    // The q part's view, for the checks and the shape the qk kernels share.
    const at::Tensor q_part = qkv.narrow(2, 0, width);
    const at::Tensor& qwt = *static_cast<at::Tensor*>(qw);
    const at::Tensor& qbt = *static_cast<at::Tensor*>(qb);
    const at::Tensor& kwt = *static_cast<at::Tensor*>(kw);
    const at::Tensor& kbt = *static_cast<at::Tensor*>(kb);
    const at::Tensor cos = static_cast<at::Tensor*>(cos_in)->contiguous(), sin = static_cast<at::Tensor*>(sin_in)->contiguous();
    pwm_fused::QkShape s = shape_of(q_part, qwt, qbt, cos, sin, heads, rotary_dim);
    shape_of(q_part, kwt, kbt, cos, sin, heads, rotary_dim);
    s.x_row_stride = qkv.stride(1);
    for (const at::Tensor* c : {&k_cache, &v_cache}) {
      require(c->device() == qkv.device() && c->scalar_type() == qkv.scalar_type() && c->is_contiguous() && c->dim() == 4 &&
                  c->size(0) == B && c->size(1) == heads && c->size(3) == s.head_dim,
              "the caches must be contiguous [B, H, M, Dh] of qkv's dtype and device");
    }
    require(k_cache.sizes() == v_cache.sizes(), "the k and v caches must have one shape");
    require(pos.device() == qkv.device() && pos.scalar_type() == at::kLong && pos.dim() == 1 && pos.size(0) == T && pos.is_contiguous(),
            "positions must be contiguous int64 [T] on qkv's device");
    const c10::cuda::CUDAGuard guard(qkv.device());
    const at::Tensor wq = qwt.contiguous(), bq = qbt.contiguous(), wk = kwt.contiguous(), bk = kbt.contiguous();
    pwm_fused::DecodeGelu gelu{nullptr, nullptr, 0, 0, 0};
    require((gelu_in == nullptr) == (gelu_out == nullptr), "the GELU needs both its input and its output");
    if (gelu_in != nullptr) {
      const at::Tensor& gi = *static_cast<at::Tensor*>(gelu_in);
      const at::Tensor& go = *static_cast<at::Tensor*>(gelu_out);
      // Rows (b, t) one stride apart: t's stride, or b's where a sample has one row.
      const auto row_stride = [&](const at::Tensor& t) { return T > 1 ? t.stride(1) : B > 1 ? t.stride(0) : t.size(2); };
      for (const at::Tensor* t : {&gi, &go}) {
        require(t->device() == qkv.device() && t->scalar_type() == qkv.scalar_type() && t->dim() == 3 && t->size(0) == B &&
                    t->size(1) == T && t->size(2) == gi.size(2) && t->stride(2) == 1 && row_stride(*t) >= t->size(2) &&
                    (B == 1 || T == 1 || t->stride(0) == T * t->stride(1)),
                "the GELU's input and output must be [B, T, F] of qkv's dtype and device, width contiguous, rows evenly spaced");
      }
      gelu = {gi.data_ptr(), go.data_ptr(), gi.size(2), row_stride(gi), row_stride(go)};
    }
    at::Tensor q = at::empty({B, heads, T, s.head_dim}, qkv.options());
    void* stream = c10::cuda::getCurrentCUDAStream(qkv.device().index()).stream();
    raise_if(pwm_fused::qkv_decode(dtype_code(qkv), s, k_cache.size(2), qkv.data_ptr(), wq.data_ptr(), bq.data_ptr(), wk.data_ptr(),
                                   bk.data_ptr(), cos.data_ptr(), sin.data_ptr(), pos.data_ptr<int64_t>(), float(eps),
                                   q.data_ptr(), k_cache.data_ptr(), v_cache.data_ptr(), gelu, stream),
             "fused decode q/k/v");
    *out = new at::Tensor(std::move(q));
    return 0;
  });
}

// One AdamW step over a shard (src/optim/adamw.rs) on `grad` × `grad_scale`: `grad`, `master`, `exp_avg`, `exp_avg_sq` and
// `param_out` (nullptr when the master is the parameter buffer) are `at::Tensor*` of one length on
// one CUDA device, contiguous; the moments and the master fp32. Updates them in place on the
// current stream. Returns 0, or -1 with a message in `err`.
int pwm_adamw_step(void* grad, void* master, void* exp_avg, void* exp_avg_sq, void* param_out, int64_t decay_end,
                   double lr, double beta1, double beta2, double eps, double weight_decay, double bias_correction1,
                   double bias_correction2_sqrt, double grad_scale, char* err, size_t err_len) {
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
                                   out != nullptr ? out->data_ptr() : nullptr, stream),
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

// Decode attention (csrc/decode_attention.cu, no autograd: decoding runs under no_grad): `q`
// [B, H, T, Dh] against the whole cache `k`, `v` [B, H, M, Dh] with the additive `mask`
// [B or 1, 1, T, M], all bf16 on one CUDA device; `kv_end` an int64 scalar there, the first key
// column no row sees. `dest`: null, or an `at::Tensor*` bf16 [B, T, H*Dh] (last dim contiguous,
// e.g. the leading columns of a wider buffer) the result is written into. On success `*out` is a
// new `at::Tensor*` the caller owns: `dest`'s tensor, or a [B, H, T, Dh] view of a new
// [B, T, H, Dh] one. Returns 0, or -1 with a message in `err`.
int pwm_decode_attention(void* q_in, void* k_in, void* v_in, void* mask_in, void* kv_end_in, double scale, int tensor_cores,
                         void* dest_in, void** out, char* err, size_t err_len) {
  return guarded(err, err_len, "decode attention", [&] {
    const at::Tensor& q0 = *static_cast<at::Tensor*>(q_in);
    const at::Tensor& k0 = *static_cast<at::Tensor*>(k_in);
    const at::Tensor& v0 = *static_cast<at::Tensor*>(v_in);
    const at::Tensor& mask0 = *static_cast<at::Tensor*>(mask_in);
    const at::Tensor& kv_end = *static_cast<at::Tensor*>(kv_end_in);
    require(q0.is_cuda() && q0.dim() == 4 && k0.dim() == 4 && k0.sizes() == v0.sizes(),
            "q must be a CUDA tensor [B, H, T, Dh] and k, v [B, H, M, Dh] of one shape");
    const int64_t B = q0.size(0), H = q0.size(1), T = q0.size(2), D = q0.size(3), M = k0.size(2);
    require(k0.size(0) == B && k0.size(1) == H && k0.size(3) == D, "k and v must match q in batch, heads and head dim");
    for (const at::Tensor* t : {&q0, &k0, &v0, &mask0}) {
      require(t->device() == q0.device() && t->scalar_type() == at::kBFloat16, "q, k, v and the mask must be bf16 on one device");
    }
    require(mask0.dim() == 4 && (mask0.size(0) == 1 || mask0.size(0) == B) && mask0.size(1) == 1 && mask0.size(2) == T &&
                mask0.size(3) == M,
            "the mask must be [B or 1, 1, T, M]");
    require(kv_end.device() == q0.device() && kv_end.scalar_type() == at::kLong && kv_end.numel() == 1,
            "kv_end must be an int64 scalar on q's device");
    // q, k and v as the bounded kernel takes them (rows 16-byte aligned: more than the decode
    // kernel's 8-byte loads need); the mask only needs its key dim contiguous.
    const auto inner = [](const at::Tensor& t) { return t.stride(-1) == 1 ? t : t.contiguous(); };
    const at::Tensor q = attention_operand(q0), k = attention_operand(k0), v = attention_operand(v0), mask = inner(mask0);
    const c10::cuda::CUDAGuard guard(q.device());
    pwm_fused::DecodeShape s;
    s.batch = int(B), s.heads = int(H), s.rows = int(T), s.capacity = int(M), s.head_dim = int(D);
    s.scale = float(scale);
    s.tensor_cores = tensor_cores;
    s.q_b = q.stride(0), s.q_h = q.stride(1), s.q_t = q.stride(2);
    s.k_b = k.stride(0), s.k_h = k.stride(1), s.k_m = k.stride(2);
    s.v_b = v.stride(0), s.v_h = v.stride(1), s.v_m = v.stride(2);
    s.mask_b = mask.size(0) == 1 ? 0 : mask.stride(0), s.mask_t = mask.stride(2);
    const int64_t splits = (M + pwm_fused::kDecodeSplitKeys - 1) / pwm_fused::kDecodeSplitKeys;
    const auto f32 = q.options().dtype(at::kFloat);
    at::Tensor partial = at::empty({B, H, splits, T, D}, f32);
    at::Tensor stats = at::empty({B, H, splits, T, 2}, f32);
    // The output: the caller's [B, T, H*Dh] (heads side by side, rows anywhere apart), or a new
    // [B, T, H, Dh] handed back as its [B, H, T, Dh] view.
    at::Tensor o;
    if (dest_in != nullptr) {
      o = *static_cast<at::Tensor*>(dest_in);
      require(o.device() == q.device() && o.scalar_type() == at::kBFloat16 && o.dim() == 3 && o.size(0) == B && o.size(1) == T &&
                  o.size(2) == H * D && o.stride(2) == 1,
              "the output must be bf16 [B, T, H*Dh] on q's device with its last dim contiguous");
    } else {
      o = at::empty({B, T, H * D}, q.options());
    }
    s.out_b = o.stride(0), s.out_t = o.stride(1);
    void* stream = c10::cuda::getCurrentCUDAStream(q.device().index()).stream();
    raise_if(pwm_fused::decode_attention(s, q.data_ptr(), k.data_ptr(), v.data_ptr(), mask.data_ptr(),
                                         kv_end.data_ptr<int64_t>(), partial.data_ptr<float>(), stats.data_ptr<float>(),
                                         o.data_ptr(), stream),
             "decode attention");
    *out = new at::Tensor(dest_in != nullptr ? o : o.view({B, T, H, D}).permute({0, 2, 1, 3}));
    return 0;
  });
}

// The greedy text head (csrc/greedy_head.cu, no autograd: decoding runs under no_grad): `h`
// bf16 [B, D] (D contiguous, rows evenly spaced), `w` [n, D] (the head's rows, D contiguous) and
// `bias` [n] on one CUDA device. On success `*out` is a new `at::Tensor*` int64 [B]: `lo` plus
// each row's argmax of `h w^T + bias` in bf16. Returns 0, or -1 with a message in `err`.
int pwm_greedy_head(void* h_in, void* w_in, void* bias_in, int64_t lo, void** out, char* err, size_t err_len) {
  return guarded(err, err_len, "the greedy head", [&] {
    const at::Tensor& h0 = *static_cast<at::Tensor*>(h_in);
    const at::Tensor& w = *static_cast<at::Tensor*>(w_in);
    const at::Tensor& bias0 = *static_cast<at::Tensor*>(bias_in);
    require(h0.is_cuda() && h0.dim() == 2 && w.dim() == 2 && bias0.dim() == 1 && w.size(1) == h0.size(1) && bias0.size(0) == w.size(0),
            "h must be a CUDA tensor [B, D], w [n, D] and bias [n]");
    for (const at::Tensor* t : {&h0, &w, &bias0}) {
      require(t->device() == h0.device() && t->scalar_type() == at::kBFloat16, "h, w and bias must be bf16 on one device");
    }
    require(w.stride(1) == 1, "w's rows must be contiguous");
    require(!at::GradMode::is_enabled() || !(h0.requires_grad() || w.requires_grad()), "the greedy head has no backward: run it under no_grad");
    const at::Tensor h = h0.stride(1) == 1 ? h0 : h0.contiguous(), bias = bias0.contiguous();
    const c10::cuda::CUDAGuard guard(h.device());
    const int64_t B = h.size(0), n = w.size(0), blocks = (n + pwm_fused::kGreedyRowsPerBlock - 1) / pwm_fused::kGreedyRowsPerBlock;
    at::Tensor partial_val = at::empty({B, blocks}, h.options().dtype(at::kFloat));
    at::Tensor partial_idx = at::empty({B, blocks}, h.options().dtype(at::kInt));
    at::Tensor ids = at::empty({B}, h.options().dtype(at::kLong));
    void* stream = c10::cuda::getCurrentCUDAStream(h.device().index()).stream();
    raise_if(pwm_fused::greedy_head(int(std::min<int64_t>(B, INT32_MAX)), n, int(std::min<int64_t>(h.size(1), INT32_MAX)), h.data_ptr(),
                                    B > 1 ? h.stride(0) : h.size(1), w.data_ptr(), n > 1 ? w.stride(0) : w.size(1), bias.data_ptr(), lo,
                                    partial_val.data_ptr<float>(), partial_idx.data_ptr<int>(), ids.data_ptr<int64_t>(), stream),
             "greedy head");
    *out = new at::Tensor(std::move(ids));
    return 0;
  });
}

// The few-row GEMM of a decode step (csrc/row_gemv.cu up to 8 rows, csrc/row_mma.cu up to 32;
// no autograd): x [rows, D] (contiguous rows), w [n, D] (contiguous rows), bias [n] or null ->
// a new y [rows, n].
int pwm_row_gemv(void* x_in, void* w_in, void* bias_in, void** out, char* err, size_t err_len) {
  return guarded(err, err_len, "the few-row GEMM", [&] {
    const at::Tensor& x = *static_cast<at::Tensor*>(x_in);
    const at::Tensor& w = *static_cast<at::Tensor*>(w_in);
    const at::Tensor* bias = static_cast<at::Tensor*>(bias_in);
    require(x.is_cuda() && x.dim() == 2 && w.dim() == 2 && w.size(1) == x.size(1), "x must be a CUDA tensor [rows, D] and w [n, D]");
    require(bias == nullptr || (bias->dim() == 1 && bias->size(0) == w.size(0) && bias->is_contiguous()), "bias must be a contiguous [n]");
    for (const at::Tensor* t : {&x, &w, bias}) {
      if (t != nullptr) require(t->device() == x.device() && t->scalar_type() == at::kBFloat16, "x, w and bias must be bf16 on one device");
    }
    require(x.stride(1) == 1 && w.stride(1) == 1, "x's and w's rows must be contiguous");
    require(!at::GradMode::is_enabled() || !(x.requires_grad() || w.requires_grad()), "the few-row GEMM has no backward: run it under no_grad");
    const c10::cuda::CUDAGuard guard(x.device());
    const int64_t rows = x.size(0), n = w.size(0);
    at::Tensor y = at::empty({rows, n}, x.options());
    void* stream = c10::cuda::getCurrentCUDAStream(x.device().index()).stream();
    const int r = int(std::min<int64_t>(rows, INT32_MAX)), dim = int(std::min<int64_t>(x.size(1), INT32_MAX));
    const int64_t xs = rows > 1 ? x.stride(0) : x.size(1), ws = n > 1 ? w.stride(0) : w.size(1);
    const void* b = bias != nullptr ? bias->data_ptr() : nullptr;
    if (rows <= pwm_fused::kRowGemvMaxRows) {
      raise_if(pwm_fused::row_gemv(r, n, dim, x.data_ptr(), xs, w.data_ptr(), ws, b, y.data_ptr(), n, stream), "few-row GEMM");
    } else {
      // 9 to 32 rows on the tensor cores; a K split sums its CTAs' tiles through this workspace.
      const int split = pwm_fused::row_mma_k_split(n, dim);
      at::Tensor partial = at::empty({split > 1 ? split * pwm_fused::kRowMmaMaxRows * n : 0}, x.options().dtype(at::kFloat));
      raise_if(pwm_fused::row_mma(r, n, dim, x.data_ptr(), xs, w.data_ptr(), ws, b, y.data_ptr(), n, split,
                                  split > 1 ? partial.data_ptr<float>() : nullptr, stream),
               "few-row GEMM (tensor cores)");
    }
    *out = new at::Tensor(std::move(y));
    return 0;
  });
}

}  // extern "C"
