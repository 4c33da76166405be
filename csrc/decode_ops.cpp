// The inference launchers of the fused kernels (no autograd: decoding runs under no_grad), for
// src/runtime/: a decode step's q/k/v (csrc/fused_qk.cu), the residual sum with the next
// LayerNorm (csrc/fused_add.cu), decode attention (csrc/decode_attention.cu), the greedy text
// head (csrc/greedy_head.cu) and the few-row GEMMs (csrc/row_gemv.cu, csrc/row_mma.cu). The
// training side is csrc/fused_ops.cpp.
//
// Every entry point catches all C++ exceptions and reports them as a message and status -1.
#include "fused_shim.h"
#include "shim_error.h"

#include "decode_attention.h"
#include "fused_add.h"
#include "greedy_head.h"
#include "row_gemv.h"

#include <ATen/ATen.h>
#include <ATen/core/grad_mode.h>
#include <c10/cuda/CUDAGuard.h>
#include <c10/cuda/CUDAStream.h>

#include <algorithm>
#include <cstdint>
#include <initializer_list>

// The shims' shared helpers (csrc/fused_shim.h) and the error wrapper (csrc/shim_error.h).
using namespace pwm_shim;

extern "C" {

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
