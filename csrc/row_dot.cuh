// Dot products of a bf16 weight row with up to B short bf16 rows held in shared memory, the
// inner loop of the kernels that stream a weight matrix once per decode step
// (csrc/greedy_head.cu, csrc/row_gemv.cu). Each lane of a warp takes every 32nd 16-byte chunk
// of the row, with kRowDotChunksInFlight loads in flight before it multiplies: a weight row is
// read exactly once a step, so the loads stream past the caches (__ldcs).
#pragma once

#include <cuda_bf16.h>
#include <cuda_runtime.h>

namespace pwm_fused {

// 16-byte chunks a lane loads before it multiplies (a 2048-wide row is 256 chunks: eight a lane).
constexpr int kRowDotChunksInFlight = 8;

// acc + the dot product of eight bf16 pairs, in fp32.
__device__ __forceinline__ float dot8(const uint4& a, const uint4& b, float acc) {
  const __nv_bfloat162* x = reinterpret_cast<const __nv_bfloat162*>(&a);
  const __nv_bfloat162* y = reinterpret_cast<const __nv_bfloat162*>(&b);
#pragma unroll
  for (int k = 0; k < 4; ++k) {
    const float2 xf = __bfloat1622float2(x[k]), yf = __bfloat1622float2(y[k]);
    acc = fmaf(xf.x, yf.x, acc);
    acc = fmaf(xf.y, yf.y, acc);
  }
  return acc;
}

// acc[b] = this lane's share of w_row . x_s[b] for b < batch: x_s holds `batch` rows of
// `chunks` 16-byte chunks each; the lanes' shares still have to be summed (warp_sum).
template <int B>
__device__ __forceinline__ void lane_dots(const uint4* __restrict__ w_row, const uint4* x_s, int chunks, int batch, int lane, float (&acc)[B]) {
#pragma unroll
  for (int b = 0; b < B; ++b) acc[b] = 0.f;
  for (int c0 = 0; c0 < chunks; c0 += 32 * kRowDotChunksInFlight) {
    uint4 wv[kRowDotChunksInFlight];
#pragma unroll
    for (int k = 0; k < kRowDotChunksInFlight; ++k) {
      const int c = c0 + k * 32 + lane;
      wv[k] = c < chunks ? __ldcs(w_row + c) : make_uint4(0, 0, 0, 0);
    }
#pragma unroll
    for (int k = 0; k < kRowDotChunksInFlight; ++k) {
      const int c = c0 + k * 32 + lane;
      if (c < chunks) {
#pragma unroll
        for (int b = 0; b < B; ++b) {
          if (b < batch) acc[b] = dot8(wv[k], x_s[b * chunks + c], acc[b]);
        }
      }
    }
  }
}

// Asks L2 for a weight row of `dim` bf16 (16-byte aligned), the warp's lanes taking every 32nd
// 128-byte line: no registers held, nothing waited for (csrc/row_gemv.cu issues it before its
// dependency wait).
__device__ __forceinline__ void prefetch_row_l2(const __nv_bfloat16* row, int dim, int lane) {
  const char* p = reinterpret_cast<const char*>(row);
  for (int off = lane * 128; off < dim * 2; off += 32 * 128) asm volatile("prefetch.global.L2 [%0];" ::"l"(p + off));
}

// Every lane ends with the warp's sum of acc[b].
template <int B>
__device__ __forceinline__ void warp_sum(float (&acc)[B]) {
#pragma unroll
  for (int b = 0; b < B; ++b) {
    for (int o = 16; o > 0; o /= 2) acc[b] += __shfl_xor_sync(0xffffffffu, acc[b], o);
  }
}

// Copies `batch` rows of `dim` bf16 (dim a multiple of 8, rows `stride` apart, 16-byte aligned)
// into x_s as 16-byte chunks, with the whole CTA; the caller syncs.
__device__ __forceinline__ void rows_to_shared(uint4* x_s, const __nv_bfloat16* __restrict__ x, int64_t stride, int batch, int dim) {
  const int chunks = dim / 8;
  for (int i = threadIdx.x; i < batch * chunks; i += blockDim.x) {
    const int b = i / chunks, c = i % chunks;
    x_s[i] = *reinterpret_cast<const uint4*>(x + b * stride + int64_t(c) * 8);
  }
}

}  // namespace pwm_fused
