// Helpers shared by the fused kernels' two shims, csrc/fused_ops.cpp (training: autograd
// functions, AdamW, the bias column sums) and csrc/decode_ops.cpp (inference launchers): dtype
// codes, argument checks that throw, launch errors as exceptions, and the operand layouts the
// qk and attention kernels read. Both files build only against CUDA libtorch.
#pragma once

#include "bounded_attention.h"
#include "fused_qk.h"

#include <ATen/ATen.h>

#include <cstdint>
#include <stdexcept>
#include <string>
#include <utility>

namespace pwm_shim {

inline int dtype_code(const at::Tensor& t) {
  switch (t.scalar_type()) {
    case at::kFloat: return 0;
    case at::kBFloat16: return 1;
    case at::kHalf: return 2;
    default: throw std::invalid_argument(std::string("dtype ") + c10::toString(t.scalar_type()) + " is not fp32, bf16 or fp16");
  }
}

inline void require(bool ok, const std::string& what) {
  if (!ok) throw std::invalid_argument(what);
}

inline void raise_if(const char* launch_error, const char* what) {
  if (launch_error != nullptr) throw std::runtime_error(std::string(what) + ": " + launch_error);
}

// Checks the inputs of the forward and returns the kernels' view of the shapes.
inline pwm_fused::QkShape shape_of(const at::Tensor& x, const at::Tensor& w, const at::Tensor& b, const at::Tensor& cos,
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
inline std::pair<at::Tensor, int64_t> qk_input(const at::Tensor& x) {
  const int64_t L = x.size(1), row = x.stride(1);
  const bool rows_ok = x.stride(2) == 1 && row >= x.size(2) && (x.size(0) == 1 || x.stride(0) == L * row);
  if (rows_ok) return {x, row};
  at::Tensor c = x.contiguous();
  return {c, c.size(2)};
}

// A [B, H, L, Dh] bf16 operand as the attention kernels read it: head dim contiguous and every
// row 16-byte aligned, else a contiguous copy.
inline at::Tensor attention_operand(const at::Tensor& t) {
  const bool ok = t.stride(3) == 1 && t.stride(2) % 8 == 0 && t.stride(1) % 8 == 0 && t.stride(0) % 8 == 0 &&
                  reinterpret_cast<uintptr_t>(t.data_ptr()) % 16 == 0;
  return ok ? t : t.contiguous();
}

inline pwm_fused::BhlStrides strides_of(const at::Tensor& t) { return {t.stride(0), t.stride(1), t.stride(2)}; }

}  // namespace pwm_shim
