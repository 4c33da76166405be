// The greedy text head of a decode step: the next token of each batch row as the argmax of its
// logits over the text rows of the LM head, in two kernels and without the logits.
//
// At batch 1 a text token's head is a GEMV over 50295 rows of 2048 bf16 weights (206 MB), then
// an argmax over the logits. cuBLAS runs that GEMV at about 1.9 TB/s on an H200 (106 us a token,
// benches/RESULTS.md); it is a pure stream of the weights, so here every warp scores rows with
// 16-byte loads, eight in flight per lane (csrc/row_dot.cuh), keeps the best (value, index) of its rows, and each
// CTA writes one pair per batch row; a second kernel picks the best pair. The comparison is on
// the logit rounded to bf16 with ties to the lower index: what `linear` then `argmax` do in bf16
// (the fp32 dot products are summed in another order than cuBLAS's, so a near-tie may resolve
// to the other of two logits one bf16 step apart; a NaN logit is never picked, where argmax
// would pick it).
#include "pdl.cuh"
#include "greedy_head.h"
#include "row_dot.cuh"

#include <cuda_bf16.h>
#include <cuda_runtime.h>

#include <climits>
#include <cmath>

namespace pwm_fused {
namespace {

constexpr int kThreads = 256;
constexpr int kWarps = kThreads / 32;
constexpr int kRowsPerWarp = kGreedyRowsPerBlock / kWarps;

// Whether (v, i) beats (bv, bi) as torch.argmax chooses: the larger value, the lower index on a tie.
__device__ __forceinline__ bool better(float v, int i, float bv, int bi) { return v > bv || (v == bv && i < bi); }

// One CTA scores kGreedyRowsPerBlock rows for every batch row (B is the compiled bound, `batch`
// the rows in use): h sits in shared memory, each warp takes every kWarps-th row of the block.
template <int B>
__global__ void __launch_bounds__(kThreads) greedy_score_kernel(int batch, int64_t n, int dim, const __nv_bfloat16* __restrict__ h,
                                                               int64_t h_stride, const __nv_bfloat16* __restrict__ w,
                                                               int64_t w_stride, const __nv_bfloat16* __restrict__ bias,
                                                               float* __restrict__ partial_val, int* __restrict__ partial_idx) {
  // PDL (csrc/pdl.cuh): nothing is read or written before the previous kernel is done.
  dependency_wait();
  dependents_may_launch();
  extern __shared__ uint4 h_s[];  // [batch][dim / 8] chunks
  __shared__ float warp_val[kWarps][B];
  __shared__ int warp_idx[kWarps][B];
  rows_to_shared(h_s, h, h_stride, batch, dim);
  __syncthreads();
  const int warp = threadIdx.x / 32, lane = threadIdx.x % 32;
  float best_v[B];
  int best_i[B];
#pragma unroll
  for (int b = 0; b < B; ++b) best_v[b] = -INFINITY, best_i[b] = INT_MAX;
  for (int r = 0; r < kRowsPerWarp; ++r) {
    const int64_t row = int64_t(blockIdx.x) * kGreedyRowsPerBlock + r * kWarps + warp;
    if (row >= n) break;
    float acc[B];
    lane_dots<B>(reinterpret_cast<const uint4*>(w + row * w_stride), h_s, dim / 8, batch, lane, acc);
    warp_sum<B>(acc);
    const float bias_r = __bfloat162float(bias[row]);
#pragma unroll
    for (int b = 0; b < B; ++b) {
      // The logit as `linear` writes it in bf16.
      const float v = __bfloat162float(__float2bfloat16(acc[b] + bias_r));
      if (better(v, int(row), best_v[b], best_i[b])) best_v[b] = v, best_i[b] = int(row);
    }
  }
  if (lane == 0) {
#pragma unroll
    for (int b = 0; b < B; ++b) warp_val[warp][b] = best_v[b], warp_idx[warp][b] = best_i[b];
  }
  __syncthreads();
  if (threadIdx.x < batch) {
    const int b = threadIdx.x;
    float v = warp_val[0][b];
    int i = warp_idx[0][b];
    for (int k = 1; k < kWarps; ++k) {
      if (better(warp_val[k][b], warp_idx[k][b], v, i)) v = warp_val[k][b], i = warp_idx[k][b];
    }
    partial_val[int64_t(b) * gridDim.x + blockIdx.x] = v;
    partial_idx[int64_t(b) * gridDim.x + blockIdx.x] = i;
  }
}

// One CTA per batch row: the best of the score kernel's `blocks` pairs, as lo + index.
__global__ void __launch_bounds__(kThreads) greedy_pick_kernel(int blocks, const float* __restrict__ partial_val,
                                                              const int* __restrict__ partial_idx, int64_t lo,
                                                              int64_t* __restrict__ ids) {
  // PDL (csrc/pdl.cuh): nothing is read or written before the previous kernel is done.
  dependency_wait();
  dependents_may_launch();
  __shared__ float vals[kWarps];
  __shared__ int idxs[kWarps];
  const int b = blockIdx.x, warp = threadIdx.x / 32, lane = threadIdx.x % 32;
  float v = -INFINITY;
  int i = INT_MAX;
  for (int k = threadIdx.x; k < blocks; k += kThreads) {
    const float kv = partial_val[int64_t(b) * blocks + k];
    const int ki = partial_idx[int64_t(b) * blocks + k];
    if (better(kv, ki, v, i)) v = kv, i = ki;
  }
  for (int o = 16; o > 0; o /= 2) {
    const float ov = __shfl_xor_sync(0xffffffffu, v, o);
    const int oi = __shfl_xor_sync(0xffffffffu, i, o);
    if (better(ov, oi, v, i)) v = ov, i = oi;
  }
  if (lane == 0) vals[warp] = v, idxs[warp] = i;
  __syncthreads();
  if (threadIdx.x == 0) {
    for (int k = 1; k < kWarps; ++k) {
      if (better(vals[k], idxs[k], v, i)) v = vals[k], i = idxs[k];
    }
    ids[b] = lo + i;
  }
}

template <int B>
void score(unsigned blocks, size_t shared, int batch, int64_t n, int dim, const void* h, int64_t h_stride, const void* w,
           int64_t w_stride, const void* bias, float* partial_val, int* partial_idx, cudaStream_t st) {
  launch_dependent(greedy_score_kernel<B>, dim3(blocks), dim3(kThreads), shared, st, batch, n, dim, static_cast<const __nv_bfloat16*>(h), h_stride,
                                                          static_cast<const __nv_bfloat16*>(w), w_stride,
                                                          static_cast<const __nv_bfloat16*>(bias), partial_val, partial_idx);
}

}  // namespace

const char* greedy_head(int batch, int64_t n, int dim, const void* h, int64_t h_stride, const void* w, int64_t w_stride,
                        const void* bias, int64_t lo, float* partial_val, int* partial_idx, int64_t* ids, void* stream) {
  if (batch < 1 || batch > kGreedyMaxBatch) return "the greedy head takes 1 to 8 batch rows";
  if (n < 1 || n > INT_MAX) return "the greedy head takes 1 to 2^31 - 1 rows";
  if (dim < 8 || dim % 8 != 0 || h_stride % 8 != 0 || w_stride % 8 != 0) return "the greedy head needs a width and row strides that are multiples of 8";
  if (reinterpret_cast<uintptr_t>(h) % 16 != 0 || reinterpret_cast<uintptr_t>(w) % 16 != 0) return "the greedy head needs 16-byte aligned h and w";
  // h in shared memory: at most 8 rows of 2048 (32 KiB) fit the default 48 KiB.
  const size_t shared = size_t(batch) * dim * 2;
  if (shared > 48 * 1024) return "the greedy head keeps h in 48 KiB of shared memory: batch x width must be at most 24576";
  const auto st = static_cast<cudaStream_t>(stream);
  const int64_t blocks64 = (n + kGreedyRowsPerBlock - 1) / kGreedyRowsPerBlock;
  const unsigned blocks = unsigned(blocks64);
  // The compiled batch bound at or above `batch`: 1, 2, 4 or 8 accumulators a lane.
  if (batch == 1) score<1>(blocks, shared, batch, n, dim, h, h_stride, w, w_stride, bias, partial_val, partial_idx, st);
  else if (batch == 2) score<2>(blocks, shared, batch, n, dim, h, h_stride, w, w_stride, bias, partial_val, partial_idx, st);
  else if (batch <= 4) score<4>(blocks, shared, batch, n, dim, h, h_stride, w, w_stride, bias, partial_val, partial_idx, st);
  else score<8>(blocks, shared, batch, n, dim, h, h_stride, w, w_stride, bias, partial_val, partial_idx, st);
  launch_dependent(greedy_pick_kernel, dim3(unsigned(batch)), dim3(kThreads), 0, st, int(blocks), static_cast<const float*>(partial_val),
                   static_cast<const int*>(partial_idx), lo, ids);
  const cudaError_t e = cudaGetLastError();
  return e == cudaSuccess ? nullptr : cudaGetErrorString(e);
}

}  // namespace pwm_fused
