// The few-row GEMM of a decode step: y = x w^T + bias for 1 to 8 rows of x.
//
// A one-row decode step of the paper-scale model runs two GEMMs a layer, q|k|v|fc1 (14336 x
// 2048) and dense|fc2 (2048 x 10240): 59 + 42 MB of weights read once for a few KB of
// arithmetic. cuBLAS ran them at 3.4 and 2.7 TB/s on an H200 (the second with a split-K
// reduction kernel after it; benches/RESULTS.md, round 22), where a plain stream of the weights
// reaches about 4 TB/s (the greedy head). Here x sits in shared memory and every warp streams
// whole weight rows (csrc/row_dot.cuh). The grid is sized so that all CTAs are resident at
// once and every warp owns the same number of rows: no tail wave.
#include "pdl.cuh"
#include "row_dot.cuh"
#include "row_gemv.h"

#include <cuda_bf16.h>
#include <cuda_runtime.h>

#include <algorithm>

namespace pwm_fused {
namespace {

constexpr int kThreads = 256;
constexpr int kWarps = kThreads / 32;
// CTAs an SM holds at once as far as registers go (__launch_bounds__ caps them at 64 a thread);
// fewer where their x does not fit the SM's shared memory four times (row_gemv).
constexpr int kBlocksPerSm = 4;

// Warp w of CTA c owns rows [(c * kWarps + w) * rows_per_warp, ... + rows_per_warp).
template <int B>
__global__ void __launch_bounds__(kThreads, kBlocksPerSm) row_gemv_kernel(int rows, int64_t n, int dim, const __nv_bfloat16* __restrict__ x, int64_t x_stride, const __nv_bfloat16* __restrict__ w,
                    int64_t w_stride, const __nv_bfloat16* __restrict__ bias, __nv_bfloat16* __restrict__ y, int64_t y_stride,
                    int64_t rows_per_warp) {
  extern __shared__ uint4 x_s[];  // [rows][dim / 8] chunks
  const int warp = threadIdx.x / 32, lane = threadIdx.x % 32;
  const int64_t first = (int64_t(blockIdx.x) * kWarps + warp) * rows_per_warp;
  // The weights owe nothing to the previous kernel: with PDL (csrc/pdl.cuh) their first
  // stretch is on its way into L2 while that kernel finishes; x and y wait for it.
  if (first < n) prefetch_row_l2(w + first * w_stride, dim, lane);
  dependency_wait();
  dependents_may_launch();
  rows_to_shared(x_s, x, x_stride, rows, dim);
  __syncthreads();
  for (int64_t j = first; j < first + rows_per_warp && j < n; ++j) {
    float acc[B];
    lane_dots<B>(reinterpret_cast<const uint4*>(w + j * w_stride), x_s, dim / 8, rows, lane, acc);
    warp_sum<B>(acc);
    const float bias_j = bias ? __bfloat162float(bias[j]) : 0.f;
    // Every lane holds every row's sum: lane b writes row b.
#pragma unroll
    for (int b = 0; b < B; ++b) {
      if (lane == b && b < rows) y[b * y_stride + j] = __float2bfloat16(acc[b] + bias_j);
    }
  }
}

template <int B>
void launch(int64_t blocks, size_t shared, int rows, int64_t n, int dim, const void* x, int64_t x_stride, const void* w, int64_t w_stride,
            const void* bias, void* y, int64_t y_stride, int64_t rows_per_warp, cudaStream_t st) {
  launch_dependent(row_gemv_kernel<B>, dim3(unsigned(blocks)), dim3(kThreads), shared, st, rows, n, dim, static_cast<const __nv_bfloat16*>(x), x_stride,
                                                               static_cast<const __nv_bfloat16*>(w), w_stride,
                                                               static_cast<const __nv_bfloat16*>(bias), static_cast<__nv_bfloat16*>(y),
                                                               y_stride, rows_per_warp);
}

}  // namespace

const char* row_gemv(int rows, int64_t n, int dim, const void* x, int64_t x_stride, const void* w, int64_t w_stride, const void* bias,
                     void* y, int64_t y_stride, void* stream) {
  if (rows < 1 || rows > kRowGemvMaxRows) return "the few-row GEMM takes 1 to 8 rows";
  if (n < 1) return "the few-row GEMM needs at least one weight row";
  if (dim < 8 || dim % 8 != 0 || x_stride % 8 != 0 || w_stride % 8 != 0) return "the few-row GEMM needs a width and row strides that are multiples of 8";
  if (reinterpret_cast<uintptr_t>(x) % 16 != 0 || reinterpret_cast<uintptr_t>(w) % 16 != 0) return "the few-row GEMM needs 16-byte aligned x and w";
  const size_t shared = size_t(rows) * dim * 2;
  if (shared > size_t(kRowGemvSharedBytes)) return "the few-row GEMM keeps x in 48 KiB of shared memory: rows x width must be at most 24576";
  int device = 0, sms = 0, sm_shared = 0;
  if (cudaGetDevice(&device) != cudaSuccess || cudaDeviceGetAttribute(&sms, cudaDevAttrMultiProcessorCount, device) != cudaSuccess ||
      cudaDeviceGetAttribute(&sm_shared, cudaDevAttrMaxSharedMemoryPerMultiprocessor, device) != cudaSuccess || sms < 1) {
    return "the few-row GEMM could not read the device's SM count and shared memory";
  }
  // As few rows a warp as lets every CTA be resident at once, then as few CTAs as that needs
  // (an SM keeps 1 KiB of its shared memory for each CTA).
  const int64_t per_sm = std::max<int64_t>(1, std::min<int64_t>(kBlocksPerSm, sm_shared / int64_t(shared + 1024)));
  const int64_t resident_warps = int64_t(sms) * per_sm * kWarps;
  const int64_t rows_per_warp = (n + resident_warps - 1) / resident_warps;
  const int64_t blocks = (n + rows_per_warp * kWarps - 1) / (rows_per_warp * kWarps);
  const auto st = static_cast<cudaStream_t>(stream);
  // The compiled bound at or above `rows`: 1, 2, 4 or 8 accumulators a lane.
  if (rows == 1) launch<1>(blocks, shared, rows, n, dim, x, x_stride, w, w_stride, bias, y, y_stride, rows_per_warp, st);
  else if (rows == 2) launch<2>(blocks, shared, rows, n, dim, x, x_stride, w, w_stride, bias, y, y_stride, rows_per_warp, st);
  else if (rows <= 4) launch<4>(blocks, shared, rows, n, dim, x, x_stride, w, w_stride, bias, y, y_stride, rows_per_warp, st);
  else launch<8>(blocks, shared, rows, n, dim, x, x_stride, w, w_stride, bias, y, y_stride, rows_per_warp, st);
  const cudaError_t e = cudaGetLastError();
  return e == cudaSuccess ? nullptr : cudaGetErrorString(e);
}

}  // namespace pwm_fused
