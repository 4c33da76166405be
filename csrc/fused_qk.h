// Launchers of the fused per-head LayerNorm + partial rotary kernels (csrc/fused_qk.cu), called by
// the autograd function in csrc/fused_ops.cpp. Plain pointers and a `cudaStream_t` passed as
// `void*` keep this header free of CUDA and torch headers, so the .cu file compiles without
// libtorch's headers (fast nvcc builds) and the .cpp without the CUDA compiler.
//
// Layout: `x` is a q or k projection `[B, L, H*Dh]`, i.e. `rows = B*L*H` rows of `Dh` values with
// row index ((b*L + l)*H + h); the output is `[B, H, L, Dh]`. `cos`/`sin` are `[Bc, 1, L, R]`
// with Bc = 1 (`cos_batch_stride` 0) or B (`cos_batch_stride` L*R). x's (b, l) rows are
// `x_row_stride` apart (H*Dh when contiguous; more when x is the q or k part of a fused q|k|v
// projection); every other pointer is contiguous, dx included.
// `dtype`: 0 fp32, 1 bf16, 2 fp16, for x, weight, bias, cos, sin, out, grad and dx alike.
// Each launcher returns nullptr, or a static message (invalid argument or a CUDA launch error).
#pragma once

#include <cstdint>
#include <initializer_list>

namespace pwm_fused {

// The largest head dim the kernels take (8 values per lane of a 32-lane warp).
constexpr int kMaxHeadDim = 256;

struct QkShape {
  int64_t rows;
  int64_t seq;    // L
  int64_t heads;  // H
  int head_dim;   // Dh
  int rotary_dim; // R, even, <= Dh
  int64_t cos_batch_stride;
  int64_t x_row_stride;  // elements between x rows (b, l) and (b, l + 1), >= H*Dh
  // The training kernels' vector form (8 values a lane in 16-byte accesses, Dh / 8 lanes a row)
  // instead of one warp a row: set only where `qk_vector_path` holds for the call.
  bool vector = false;
};

// Whether the vector kernels take this call: a 16-bit dtype (1 bf16, 2 fp16), Dh a power of two
// in 8..=256, R a multiple of 16 (a row's rotation partner then sits R / 16 lanes away), x's
// rows a multiple of 8 elements apart, fewer than 2^31 rows, and every pointer 16-byte aligned.
bool qk_vector_path(int dtype, const QkShape& s, std::initializer_list<const void*> pointers);

// out = rotary(LayerNorm(x)); mean and rstd: fp32 [rows], saved for the backward.
const char* qk_norm_rotary_forward(int dtype, const QkShape& s, const void* x, const void* weight, const void* bias,
                                   const void* cos, const void* sin, float eps, void* out, float* mean, float* rstd,
                                   void* stream);

// A decode step's q, k, v from the packed projection qkv [B, T, 3 H*Dh] (rows s.x_row_stride
// >= 3 H*Dh apart): q = rotary(LayerNorm_q(q part)) into q_out [B, H, T, Dh]; and
// rotary(LayerNorm_k(k part)) and the v part into the contiguous caches [B, H, capacity, Dh] at
// positions[t] (int64 [T] on the device). No statistics are saved: inference only.
// With `gelu.in` set, the same launch also writes GELU (tanh approximation) of the MLP's fc1
// output `in` [B, T, width] into `out` [B, T, width] (both of qkv's dtype, rows of (b, t) the
// given strides apart, width contiguous): a packed block's fc1 columns, written into its output
// GEMM's input (src/model/block.rs). `gelu.in` null: no GELU.
struct DecodeGelu {
  const void* in;
  void* out;
  int64_t width, in_row_stride, out_row_stride;
};
const char* qkv_decode(int dtype, const QkShape& s, int64_t capacity, const void* qkv, const void* q_weight,
                       const void* q_bias, const void* k_weight, const void* k_bias, const void* cos, const void* sin,
                       const int64_t* positions, float eps, void* q_out, void* k_cache, void* v_cache, const DecodeGelu& gelu,
                       void* stream);

// The number of blocks `qk_norm_rotary_backward` uses (rows of its dweight/dbias partials): for
// the vector kernels (`s.vector`) as many as are resident on the device at once.
int qk_backward_blocks(const QkShape& s, int device);

// dx ([B, L, H*Dh] like x) from the output gradient `grad` ([B, H, L, Dh]) and the saved mean
// and rstd, and the LayerNorm's dweight and dbias ([Dh], x's dtype): each block writes fp32
// partial sums into `dweight_part` / `dbias_part` ([blocks, Dh] each, a workspace), which a
// second kernel sums in block order (deterministic, no atomics).
const char* qk_norm_rotary_backward(int dtype, const QkShape& s, int blocks, const void* grad, const void* x,
                                    const void* weight, const void* cos, const void* sin, const float* mean,
                                    const float* rstd, void* dx, float* dweight_part, float* dbias_part,
                                    void* dweight, void* dbias, void* stream);

}  // namespace pwm_fused
