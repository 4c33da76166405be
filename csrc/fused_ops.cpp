// Autograd functions around the fused CUDA kernels of csrc/fused_qk.cu and csrc/fused_add.cu, and
// the launcher of the optimizer's csrc/fused_adamw.cu, for src/runtime/fused_ops.rs.
//
// tch can neither define autograd functions nor launch custom kernels, so this file wraps the
// kernel launchers in a `torch::autograd::Function`: libtorch's autograd then calls the fused
// backward like any built-in op's, and the result is an ordinary tensor to tch.
//
// Every entry point catches all C++ exceptions and reports them as a message and status -1.
#include "fused_adamw.h"
#include "fused_add.h"
#include "fused_qk.h"

#include <c10/cuda/CUDAGuard.h>
#include <c10/cuda/CUDAStream.h>
#include <torch/csrc/autograd/custom_function.h>

#include <cstring>
#include <exception>
#include <stdexcept>
#include <string>

namespace {

using torch::autograd::AutogradContext;
using torch::autograd::variable_list;

void write_error(char* err, size_t err_len, const char* msg) {
  if (err != nullptr && err_len > 0) {
    std::strncpy(err, msg, err_len - 1);
    err[err_len - 1] = '\0';
  }
}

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
  return s;
}

struct QkNormRotary : public torch::autograd::Function<QkNormRotary> {
  static at::Tensor forward(AutogradContext* ctx, const at::Tensor& x_in, const at::Tensor& w, const at::Tensor& b,
                            const at::Tensor& cos_in, const at::Tensor& sin_in, double eps, int64_t heads,
                            int64_t rotary_dim) {
    const pwm_fused::QkShape s = shape_of(x_in, w, b, cos_in, sin_in, heads, rotary_dim);
    const c10::cuda::CUDAGuard guard(x_in.device());
    const at::Tensor x = x_in.contiguous(), cos = cos_in.contiguous(), sin = sin_in.contiguous();
    const at::Tensor wc = w.contiguous(), bc = b.contiguous();
    const int64_t B = x.size(0), L = x.size(1);
    at::Tensor out = at::empty({B, heads, L, s.head_dim}, x.options());
    at::Tensor mean = at::empty({s.rows}, x.options().dtype(at::kFloat));
    at::Tensor rstd = at::empty({s.rows}, x.options().dtype(at::kFloat));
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
    const pwm_fused::QkShape s = shape_of(x, w, w, cos, sin, heads, rotary_dim);
    const c10::cuda::CUDAGuard guard(x.device());
    // The incoming gradient may be a broadcast or a strided view (the kernel reads [B, H, L, Dh]),
    // or undefined where autograd knows it is zero.
    const int64_t B = x.size(0), L = x.size(1);
    const at::Tensor g = grads[0].defined() ? grads[0].to(x.scalar_type()).contiguous()
                                            : at::zeros({B, heads, L, s.head_dim}, x.options());
    const int device = x.device().index();
    const int blocks = pwm_fused::qk_backward_blocks(s, device);
    at::Tensor dx = at::empty_like(x);
    at::Tensor dw_part = at::empty({blocks, s.head_dim}, x.options().dtype(at::kFloat));
    at::Tensor db_part = at::empty({blocks, s.head_dim}, x.options().dtype(at::kFloat));
    void* stream = c10::cuda::getCurrentCUDAStream(device).stream();
    raise_if(pwm_fused::qk_norm_rotary_backward(dtype_code(x), s, blocks, g.data_ptr(), x.data_ptr(), w.data_ptr(),
                                                cos.data_ptr(), sin.data_ptr(), mean.data_ptr<float>(),
                                                rstd.data_ptr<float>(), dx.data_ptr(), dw_part.data_ptr<float>(),
                                                db_part.data_ptr<float>(), stream),
             "fused qk-norm rotary backward");
    at::Tensor dw = dw_part.sum(0).to(w.scalar_type());
    at::Tensor db = db_part.sum(0).to(w.scalar_type());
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

}  // namespace

extern "C" {

// a + b + c with autograd (three `at::Tensor*` of one shape, dtype and CUDA device); on success
// `*out` is a new `at::Tensor*` the caller owns. Returns 0, or -1 with a message in `err`.
int pwm_add3(void* a, void* b, void* c, void** out, char* err, size_t err_len) {
  try {
    at::Tensor y = Add3::apply(*static_cast<at::Tensor*>(a), *static_cast<at::Tensor*>(b), *static_cast<at::Tensor*>(c));
    *out = new at::Tensor(std::move(y));
    return 0;
  } catch (const std::exception& e) {
    write_error(err, err_len, e.what());
  } catch (...) {
    write_error(err, err_len, "unknown C++ exception in the fused residual sum");
  }
  return -1;
}

// rotary(LayerNorm(split_heads(x))) with autograd: `x`, `weight`, `bias`, `cos`, `sin` are
// `at::Tensor*` as tch hands them out; on success `*out` is a new `at::Tensor*` [B, H, L, Dh]
// that the caller owns. Returns 0, or -1 with a message in `err`.
int pwm_qk_norm_rotary(void* x, void* weight, void* bias, void* cos, void* sin, double eps, int64_t heads,
                       int64_t rotary_dim, void** out, char* err, size_t err_len) {
  try {
    at::Tensor y = QkNormRotary::apply(*static_cast<at::Tensor*>(x), *static_cast<at::Tensor*>(weight),
                                       *static_cast<at::Tensor*>(bias), *static_cast<at::Tensor*>(cos),
                                       *static_cast<at::Tensor*>(sin), eps, heads, rotary_dim);
    *out = new at::Tensor(std::move(y));
    return 0;
  } catch (const std::exception& e) {
    write_error(err, err_len, e.what());
  } catch (...) {
    write_error(err, err_len, "unknown C++ exception in the fused qk-norm rotary op");
  }
  return -1;
}

// One AdamW step over a shard (src/optim/adamw.rs): `grad`, `master`, `exp_avg`, `exp_avg_sq` and
// `param_out` (nullptr when the master is the parameter buffer) are `at::Tensor*` of one length on
// one CUDA device, contiguous; the moments and the master fp32. Updates them in place on the
// current stream. Returns 0, or -1 with a message in `err`.
int pwm_adamw_step(void* grad, void* master, void* exp_avg, void* exp_avg_sq, void* param_out, int64_t decay_end,
                   double lr, double beta1, double beta2, double eps, double weight_decay, double bias_correction1,
                   double bias_correction2_sqrt, char* err, size_t err_len) {
  try {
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
    void* stream = c10::cuda::getCurrentCUDAStream(p.device().index()).stream();
    raise_if(pwm_fused::adamw_step(dtype_code(g), out != nullptr ? dtype_code(*out) : 0, s, g.data_ptr(),
                                   p.data_ptr<float>(), m.data_ptr<float>(), v.data_ptr<float>(),
                                   out != nullptr ? out->data_ptr() : nullptr, stream),
             "fused AdamW step");
    return 0;
  } catch (const std::exception& e) {
    write_error(err, err_len, e.what());
  } catch (...) {
    write_error(err, err_len, "unknown C++ exception in the fused AdamW step");
  }
  return -1;
}

}  // extern "C"
