// Row-wise cross-entropy of bf16 logits in fp32, forward and backward in one pass each
// (csrc/cross_entropy_ops.cpp wraps them as an autograd function for src/runtime/cross_entropy.rs).
//
// Why: the losses score up to a few thousand rows against the 66 690-word vocabulary a step.
// Composed from libtorch's ops, each 1024-row chunk cast its bf16 logits to fp32 (a 270 MB copy,
// kept for the backward), ran log-softmax forward and backward over that copy and cast the
// gradient back to bf16: about 1 ms a chunk on an H200 (benches/RESULTS.md round 49's
// profile). Here the forward reads the bf16 logits once and keeps one fp32 log-sum-exp a row;
// the backward reads them once more and writes the bf16 gradient, zeros past the vocabulary in
// each row's padding (the LM head's aligned rows).
#include "cross_entropy.h"

#include "fused_convert.cuh"

#include <cuda_bf16.h>
#include <cuda_runtime.h>

#include <cmath>
#include <cstdint>

namespace pwm_fused {
namespace {

using bf16 = __nv_bfloat16;
constexpr int kThreads = 512;
constexpr unsigned kFull = 0xffffffffu;

// A running maximum m and sum s of exp(x - m).
struct MaxSum {
  float m, s;
};

__device__ __forceinline__ MaxSum combine(MaxSum a, MaxSum b) {
  const float m = fmaxf(a.m, b.m);
  if (m == -INFINITY) return {m, 0.f};
  return {m, a.s * __expf(a.m - m) + b.s * __expf(b.m - m)};
}

__device__ __forceinline__ void add(MaxSum& r, float x) {
  if (x > r.m) {
    r.s = r.s * __expf(r.m - x) + 1.f;
    r.m = x;
  } else {
    r.s += __expf(x - r.m);
  }
}

// Whether a row's values can go 8 at a time: the row starts 16-byte aligned.
__device__ __forceinline__ bool vector_row(const void* row) { return (reinterpret_cast<uintptr_t>(row) & 15) == 0; }

// The CTA's combined (m, s) of each thread's `r`, in every thread.
__device__ MaxSum block_max_sum(MaxSum r) {
  __shared__ MaxSum warps[kThreads / 32];
#pragma unroll
  for (int o = 16; o > 0; o /= 2) r = combine(r, {__shfl_xor_sync(kFull, r.m, o), __shfl_xor_sync(kFull, r.s, o)});
  const int warp = threadIdx.x / 32, lane = threadIdx.x % 32;
  if (lane == 0) warps[warp] = r;
  __syncthreads();
  r = lane < kThreads / 32 ? warps[lane] : MaxSum{-INFINITY, 0.f};
#pragma unroll
  for (int o = 16; o > 0; o /= 2) r = combine(r, {__shfl_xor_sync(kFull, r.m, o), __shfl_xor_sync(kFull, r.s, o)});
  return r;
}

// One CTA a row.
__global__ void __launch_bounds__(kThreads) ce_forward_kernel(const bf16* __restrict__ x, int64_t V, int64_t ld,
                                                              const int64_t* __restrict__ labels, int64_t ignore,
                                                              float* __restrict__ loss, float* __restrict__ lse) {
  const int64_t row = blockIdx.x;
  const bf16* p = x + row * ld;
  MaxSum r{-INFINITY, 0.f};
  int64_t scalar_from = 0;
  if (vector_row(p)) {
    const int64_t chunks = V / 8;
    for (int64_t c = threadIdx.x; c < chunks; c += kThreads) {
      float v[8];
      load8(p + 8 * c, v);
      float m = v[0];
#pragma unroll
      for (int i = 1; i < 8; ++i) m = fmaxf(m, v[i]);
      float s = 0.f;
#pragma unroll
      for (int i = 0; i < 8; ++i) s += __expf(v[i] - m);
      r = combine(r, {m, s});
    }
    scalar_from = chunks * 8;
  }
  for (int64_t i = scalar_from + threadIdx.x; i < V; i += kThreads) add(r, __bfloat162float(p[i]));
  r = block_max_sum(r);
  if (threadIdx.x == 0) {
    const float l = r.m + logf(r.s);
    const int64_t label = labels[row];
    lse[row] = l;
    if (label == ignore) {
      loss[row] = 0.f;
    } else if (label < 0 || label >= V) {
      loss[row] = NAN;
    } else {
      loss[row] = l - __bfloat162float(p[label]);
    }
  }
}

__global__ void __launch_bounds__(kThreads) ce_backward_kernel(const bf16* __restrict__ x, int64_t V, int64_t ld,
                                                               const int64_t* __restrict__ labels, int64_t ignore,
                                                               const float* __restrict__ g, const float* __restrict__ lse,
                                                               bf16* __restrict__ dx, int64_t ld_out) {
  const int64_t row = blockIdx.x;
  const bf16* p = x + row * ld;
  bf16* d = dx + row * ld_out;
  const int64_t label = labels[row];
  // An ignored row (or one whose label is out of range, NaN in the forward) passes no gradient.
  const float gr = (label == ignore || label < 0 || label >= V) ? 0.f : g[row];
  const float l = lse[row];
  int64_t scalar_from = 0;
  if (vector_row(p) && vector_row(d)) {
    const int64_t chunks = V / 8;
    for (int64_t c = threadIdx.x; c < chunks; c += kThreads) {
      float v[8];
      load8(p + 8 * c, v);
      uint4 raw;
      __nv_bfloat162* h = reinterpret_cast<__nv_bfloat162*>(&raw);
#pragma unroll
      for (int i = 0; i < 4; ++i) {
        const int64_t col = 8 * c + 2 * i;
        const float a = gr * (__expf(v[2 * i] - l) - (col == label ? 1.f : 0.f));
        const float b = gr * (__expf(v[2 * i + 1] - l) - (col + 1 == label ? 1.f : 0.f));
        h[i] = __floats2bfloat162_rn(a, b);
      }
      *reinterpret_cast<uint4*>(d + 8 * c) = raw;
    }
    scalar_from = chunks * 8;
  }
  for (int64_t i = scalar_from + threadIdx.x; i < ld_out; i += kThreads) {
    const float v = i < V ? gr * (__expf(__bfloat162float(p[i]) - l) - (i == label ? 1.f : 0.f)) : 0.f;
    d[i] = __float2bfloat16(v);
  }
}

const char* launched() {
  const cudaError_t e = cudaGetLastError();
  return e == cudaSuccess ? nullptr : cudaGetErrorString(e);
}

}  // namespace

const char* cross_entropy_forward(const void* x, int64_t rows, int64_t V, int64_t ld, const int64_t* labels,
                                  int64_t ignore_index, float* loss, float* lse, void* stream) {
  if (rows == 0) return nullptr;
  if (rows >= (int64_t(1) << 31)) return "cross-entropy: too many rows for one launch";
  ce_forward_kernel<<<unsigned(rows), kThreads, 0, static_cast<cudaStream_t>(stream)>>>(
      static_cast<const bf16*>(x), V, ld, labels, ignore_index, loss, lse);
  return launched();
}

const char* cross_entropy_backward(const void* x, int64_t rows, int64_t V, int64_t ld, const int64_t* labels,
                                   int64_t ignore_index, const float* g, const float* lse, void* dx, int64_t ld_out,
                                   void* stream) {
  if (rows == 0) return nullptr;
  if (rows >= (int64_t(1) << 31)) return "cross-entropy: too many rows for one launch";
  ce_backward_kernel<<<unsigned(rows), kThreads, 0, static_cast<cudaStream_t>(stream)>>>(
      static_cast<const bf16*>(x), V, ld, labels, ignore_index, g, lse, static_cast<bf16*>(dx), ld_out);
  return launched();
}

}  // namespace pwm_fused
