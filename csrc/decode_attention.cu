// Split-key decode attention (csrc/decode_attention.h): a few query rows against a long KV cache.
//
// Kernel 1, one CTA per (64-key split, head, sample): scores of all T rows against the split's
// keys (scaled, plus the additive mask), the split's row maxima m and sums l of exp(score - m),
// and the unnormalised partial output P V, all in fp32. The work is T x 64 x Dh multiply-adds
// twice, small enough for the CUDA cores; what matters at batch 1 is that the keys are read by
// hundreds of CTAs at once instead of by one CTA per head.
// Kernel 2, one CTA per (row, head, sample), one thread per head-dim lane: the softmax-weighted
// merge of the splits, out = sum_s e^(m_s - M) o_s / sum_s e^(m_s - M) l_s with M = max_s m_s.
#include "decode_attention.h"

#include <cuda_bf16.h>
#include <cuda_runtime.h>

#include <cmath>

namespace pwm_fused {
namespace {

constexpr int kThreads = 128;

__device__ __forceinline__ float load_bf16(const __nv_bfloat16* p) { return __bfloat162float(*p); }

template <int DH>
__global__ void __launch_bounds__(kThreads) decode_split_kernel(DecodeShape s, const __nv_bfloat16* __restrict__ q,
                                                                 const __nv_bfloat16* __restrict__ k,
                                                                 const __nv_bfloat16* __restrict__ v,
                                                                 const __nv_bfloat16* __restrict__ mask,
                                                                 const int64_t* __restrict__ kv_end,
                                                                 float* __restrict__ partial, float* __restrict__ stats) {
  constexpr int N = kDecodeSplitKeys;
  const int split = blockIdx.x, h = blockIdx.y, b = blockIdx.z, tid = threadIdx.x;
  const int key0 = split * N;
  const int64_t end = *kv_end;
  // The merge reads only the splits below the end, so a split past it writes nothing.
  if (key0 >= end) return;
  const int64_t stop = end < s.capacity ? end : int64_t(s.capacity);
  const int keys = stop - key0 < N ? int(stop - key0) : N;
  const int T = s.rows;

  // q rows as fp32, reused as the probabilities once the scores are taken; K padded by one
  // column so the lanes of a warp (consecutive keys) read distinct banks.
  __shared__ float qp[kDecodeMaxRows * (DH > N ? DH : N)];
  __shared__ float ks[N][DH + 1];
  __shared__ float vs[N][DH];
  __shared__ float row_m[kDecodeMaxRows];

  const __nv_bfloat16* qb = q + b * s.q_b + h * s.q_h;
  for (int i = tid; i < T * DH; i += kThreads) qp[i] = load_bf16(qb + (i / DH) * s.q_t + i % DH);
  const __nv_bfloat16* kb = k + b * s.k_b + h * s.k_h + int64_t(key0) * s.k_m;
  const __nv_bfloat16* vb = v + b * s.v_b + h * s.v_h + int64_t(key0) * s.v_m;
  for (int i = tid; i < N * DH; i += kThreads) {
    const int j = i / DH, d = i % DH;
    ks[j][d] = j < keys ? load_bf16(kb + int64_t(j) * s.k_m + d) : 0.f;
    vs[j][d] = j < keys ? load_bf16(vb + int64_t(j) * s.v_m + d) : 0.f;
  }
  __syncthreads();

  // Scores: lane j of a warp takes key j of one row (q broadcast, K conflict-free).
  float score[kDecodeMaxRows * N / kThreads];
  const __nv_bfloat16* mb = mask + b * s.mask_b + key0;
#pragma unroll
  for (int r = 0; r < kDecodeMaxRows * N / kThreads; ++r) {
    const int p = tid + r * kThreads, t = p / N, j = p % N;
    float acc = -INFINITY;
    if (t < T && j < keys) {
      acc = 0.f;
#pragma unroll
      for (int d = 0; d < DH; ++d) acc = fmaf(qp[t * DH + d], ks[j][d], acc);
      acc = acc * s.scale + load_bf16(mb + int64_t(t) * s.mask_t + j);
    }
    score[r] = acc;
  }
  __syncthreads();  // q is no longer read: its buffer takes the scores
#pragma unroll
  for (int r = 0; r < kDecodeMaxRows * N / kThreads; ++r) qp[tid + r * kThreads] = score[r];
  __syncthreads();

  // Row statistics: one warp per row, two keys a lane.
  const int warp = tid / 32, lane = tid % 32;
  float* st = stats + ((int64_t(b) * s.heads + h) * gridDim.x + split) * T * 2;
  for (int t = warp; t < T; t += kThreads / 32) {
    float a = qp[t * N + lane], c = qp[t * N + lane + 32];
    float m = fmaxf(a, c);
    for (int o = 16; o > 0; o /= 2) m = fmaxf(m, __shfl_xor_sync(0xffffffffu, m, o));
    // A row that sees none of the split's keys has m = -inf: its probabilities are 0.
    const float pa = m == -INFINITY ? 0.f : __expf(a - m), pc = m == -INFINITY ? 0.f : __expf(c - m);
    qp[t * N + lane] = pa;
    qp[t * N + lane + 32] = pc;
    float l = pa + pc;
    for (int o = 16; o > 0; o /= 2) l += __shfl_xor_sync(0xffffffffu, l, o);
    if (lane == 0) {
      row_m[t] = m;
      st[t * 2] = m;
      st[t * 2 + 1] = l;
    }
  }
  __syncthreads();

  // Partial output P V: lane d of a warp takes head-dim lane d of one row (P broadcast, V rows
  // contiguous).
  float* out = partial + ((int64_t(b) * s.heads + h) * gridDim.x + split) * T * DH;
  for (int i = tid; i < T * DH; i += kThreads) {
    const int t = i / DH, d = i % DH;
    float acc = 0.f;
#pragma unroll 8
    for (int j = 0; j < N; ++j) acc = fmaf(qp[t * N + j], vs[j][d], acc);
    out[i] = acc;
  }
}

template <int DH>
__global__ void __launch_bounds__(DH) decode_merge_kernel(DecodeShape s, int splits, const int64_t* __restrict__ kv_end,
                                                          const float* __restrict__ partial,
                                                          const float* __restrict__ stats, __nv_bfloat16* __restrict__ out) {
  const int t = blockIdx.x, h = blockIdx.y, b = blockIdx.z, d = threadIdx.x, T = s.rows;
  const int64_t end = *kv_end < s.capacity ? *kv_end : int64_t(s.capacity);
  const int used = int((end + kDecodeSplitKeys - 1) / kDecodeSplitKeys);
  const int64_t base = (int64_t(b) * s.heads + h) * splits;
  float m_all = -INFINITY;
  for (int sp = 0; sp < used; ++sp) m_all = fmaxf(m_all, stats[((base + sp) * T + t) * 2]);
  float num = 0.f, den = 0.f;
  if (m_all != -INFINITY) {
    for (int sp = 0; sp < used; ++sp) {
      const float* st = stats + ((base + sp) * T + t) * 2;
      const float w = st[0] == -INFINITY ? 0.f : __expf(st[0] - m_all);
      den = fmaf(w, st[1], den);
      num = fmaf(w, partial[((base + sp) * T + t) * DH + d], num);
    }
  }
  // A row that sees no key at all (never the case in a decode step) comes out as zeros.
  out[((int64_t(b) * T + t) * s.heads + h) * DH + d] = __float2bfloat16(den > 0.f ? num / den : 0.f);
}

template <int DH>
const char* launch(const DecodeShape& s, const void* q, const void* k, const void* v, const void* mask,
                   const int64_t* kv_end, float* partial, float* stats, void* out, cudaStream_t stream) {
  const int splits = (s.capacity + kDecodeSplitKeys - 1) / kDecodeSplitKeys;
  decode_split_kernel<DH><<<dim3(splits, s.heads, s.batch), kThreads, 0, stream>>>(
      s, static_cast<const __nv_bfloat16*>(q), static_cast<const __nv_bfloat16*>(k), static_cast<const __nv_bfloat16*>(v),
      static_cast<const __nv_bfloat16*>(mask), kv_end, partial, stats);
  decode_merge_kernel<DH><<<dim3(s.rows, s.heads, s.batch), DH, 0, stream>>>(s, splits, kv_end, partial, stats,
                                                                            static_cast<__nv_bfloat16*>(out));
  const cudaError_t e = cudaGetLastError();
  return e == cudaSuccess ? nullptr : cudaGetErrorString(e);
}

}  // namespace

const char* decode_attention(const DecodeShape& s, const void* q, const void* k, const void* v, const void* mask,
                             const int64_t* kv_end, float* partial, float* stats, void* out, void* stream) {
  if (s.rows < 1 || s.rows > kDecodeMaxRows) return "decode attention takes 1 to 32 query rows";
  if (s.batch < 1 || s.heads < 1 || s.capacity < 1) return "decode attention needs a non-empty batch, heads and cache";
  const auto st = static_cast<cudaStream_t>(stream);
  switch (s.head_dim) {
    case 32: return launch<32>(s, q, k, v, mask, kv_end, partial, stats, out, st);
    case 64: return launch<64>(s, q, k, v, mask, kv_end, partial, stats, out, st);
    default: return "decode attention takes head dims 32 and 64";
  }
}

}  // namespace pwm_fused
