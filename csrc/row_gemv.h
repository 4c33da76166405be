// Launchers of the few-row GEMMs of a decode step, called by csrc/fused_ops.cpp for
// src/runtime/row_gemv.rs: y = x w^T + bias for 1 to 8 rows of x on the CUDA cores
// (csrc/row_gemv.cu) and for 9 to 32 rows on the tensor cores (csrc/row_mma.cu), streaming w
// once.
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

// The most rows of x the tensor-core kernel takes, the most CTAs it splits K over and the most
// 32-row weight tiles (131072 rows) one launch takes.
constexpr int kRowMmaMaxRows = 32;
constexpr int kRowMmaMaxSplit = 16;
constexpr int kRowMmaMaxTiles = 4096;

// How many CTAs row_mma splits K over for an [n, dim] weight on the current device (1 where
// the 32-row tiles alone give every SM two CTAs); `partial` must then hold
// k_split * kRowMmaMaxRows * n floats.
int row_mma_k_split(int64_t n, int dim);

// row_gemv's product for 9 to 32 rows on the tensor cores (the same rounding: fp32 sums, the
// bias added in fp32, one bf16 rounding). n a multiple of 32; dim a multiple of 256; strides
// multiples of 8; x and w 16-byte aligned. With k_split > 1, `partial` is a workspace (above)
// and the launch uses counters of its own that it keeps at zero between launches, so launches
// on one device must not run concurrently on several streams; where the counters do not exist
// yet and the stream is being captured into a CUDA graph, it runs unsplit instead. Returns
// nullptr, or a static message.
const char* row_mma(int rows, int64_t n, int dim, const void* x, int64_t x_stride, const void* w, int64_t w_stride, const void* bias,
                    void* y, int64_t y_stride, int k_split, float* partial, void* stream);

}  // namespace pwm_fused
