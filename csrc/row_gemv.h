// Launcher of the few-row GEMM of a decode step (csrc/row_gemv.cu), called by csrc/fused_ops.cpp
// for src/runtime/row_gemv.rs: y = x w^T + bias for 1 to 8 rows of x, streaming w once.
#pragma once

#include <cstdint>

namespace pwm_fused {

// The most rows of x one launch takes.
constexpr int kRowGemvMaxRows = 8;
// The rows of x, times their width, times 2 bytes, must fit this much shared memory (the
// default a CTA gets without opting in).
constexpr int kRowGemvSharedBytes = 48 * 1024;

// y[b, j] = bf16(x[b] . w[j] + bias[j]) for b < rows, j < n: dot products in fp32, the bias
// (nullptr: none) added in fp32, rounded once, as `linear` computes it in bf16 (up to the
// order of the sums).
// x: bf16 [rows, dim] rows `x_stride` apart; w: bf16 [n, dim] rows `w_stride` apart; y: bf16
// [rows, n] rows `y_stride` apart. dim, x_stride and w_stride multiples of 8; x and w 16-byte
// aligned; rows * dim * 2 <= kRowGemvSharedBytes. Returns nullptr, or a static message
// (unsupported shape or a CUDA launch error).
const char* row_gemv(int rows, int64_t n, int dim, const void* x, int64_t x_stride, const void* w, int64_t w_stride, const void* bias,
                     void* y, int64_t y_stride, void* stream);

}  // namespace pwm_fused
