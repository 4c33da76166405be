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
#include <cstdint>

namespace pwm_fused {
namespace {

constexpr int kThreads = 128;

__device__ __forceinline__ float load_bf16(const __nv_bfloat16* p) { return __bfloat162float(*p); }

// Four bf16 at `p` (8-byte aligned) as fp32.
__device__ __forceinline__ float4 load4(const __nv_bfloat16* p) {
  const uint2 raw = *reinterpret_cast<const uint2*>(p);
  const float2 a = __bfloat1622float2(*reinterpret_cast<const __nv_bfloat162*>(&raw.x));
  const float2 b = __bfloat1622float2(*reinterpret_cast<const __nv_bfloat162*>(&raw.y));
  return make_float4(a.x, a.y, b.x, b.y);
}

__device__ __forceinline__ float dot4(float4 a, float4 b, float acc) {
  return fmaf(a.x, b.x, fmaf(a.y, b.y, fmaf(a.z, b.z, fmaf(a.w, b.w, acc))));
}

// The threads as a 8 x 16 grid: `ty` picks rows ty, ty + 8, ... (RT of them), `tx` picks keys
// tx, tx + 16, tx + 32, tx + 48 for the scores and DH / 16 consecutive head-dim lanes for P V.
// Register tiles of RT x 4 products make each shared-memory load feed several multiply-adds.
// RT = 1 serves up to 8 rows (text tokens, the action queries), RT = 4 up to 32 (a frame).
template <int DH, int RT>
__global__ void __launch_bounds__(kThreads) decode_split_kernel(DecodeShape s, const __nv_bfloat16* __restrict__ q,
                                                                 const __nv_bfloat16* __restrict__ k,
                                                                 const __nv_bfloat16* __restrict__ v,
                                                                 const __nv_bfloat16* __restrict__ mask,
                                                                 const int64_t* __restrict__ kv_end,
                                                                 float* __restrict__ partial, float* __restrict__ stats) {
  constexpr int N = kDecodeSplitKeys, ROWS = 8 * RT, DT = DH / 16;
  // K rows padded by four floats: 16-byte aligned, and consecutive keys four banks apart.
  constexpr int KP = DH + 4;
  static_assert(N == 64 && DH % 16 == 0 && DH <= N, "the tiling assumes 64 keys a split and DH <= 64");
  const int split = blockIdx.x, h = blockIdx.y, b = blockIdx.z, tid = threadIdx.x;
  const int key0 = split * N;
  const int64_t end = *kv_end;
  // The merge reads only the splits below the end, so a split past it writes nothing.
  if (key0 >= end) return;
  const int64_t stop = end < s.capacity ? end : int64_t(s.capacity);
  const int keys = stop - key0 < N ? int(stop - key0) : N;
  const int T = s.rows;

  // q rows as fp32, reused for the scores and then the probabilities (ROWS x N >= ROWS x DH).
  __shared__ __align__(16) float qp[ROWS * N];
  __shared__ __align__(16) float ks[N * KP];
  __shared__ __align__(16) float vs[N * DH];

  const __nv_bfloat16* qb = q + b * s.q_b + h * s.q_h;
  for (int i = tid * 4; i < ROWS * DH; i += kThreads * 4) {
    const int t = i / DH, d = i % DH;
    *reinterpret_cast<float4*>(&qp[i]) = t < T ? load4(qb + t * s.q_t + d) : make_float4(0.f, 0.f, 0.f, 0.f);
  }
  const __nv_bfloat16* kb = k + b * s.k_b + h * s.k_h + int64_t(key0) * s.k_m;
  const __nv_bfloat16* vb = v + b * s.v_b + h * s.v_h + int64_t(key0) * s.v_m;
  for (int i = tid * 4; i < N * DH; i += kThreads * 4) {
    const int j = i / DH, d = i % DH;
    const float4 zero = make_float4(0.f, 0.f, 0.f, 0.f);
    *reinterpret_cast<float4*>(&ks[j * KP + d]) = j < keys ? load4(kb + int64_t(j) * s.k_m + d) : zero;
    *reinterpret_cast<float4*>(&vs[j * DH + d]) = j < keys ? load4(vb + int64_t(j) * s.v_m + d) : zero;
  }
  __syncthreads();

  const int tx = tid % 16, ty = tid / 16;
  float acc[RT][4];
#pragma unroll
  for (int r = 0; r < RT; ++r)
#pragma unroll
    for (int c = 0; c < 4; ++c) acc[r][c] = 0.f;
#pragma unroll 4
  for (int d = 0; d < DH; d += 4) {
    float4 qv[RT], kv[4];
#pragma unroll
    for (int r = 0; r < RT; ++r) qv[r] = *reinterpret_cast<const float4*>(&qp[(ty + 8 * r) * DH + d]);
#pragma unroll
    for (int c = 0; c < 4; ++c) kv[c] = *reinterpret_cast<const float4*>(&ks[(tx + 16 * c) * KP + d]);
#pragma unroll
    for (int r = 0; r < RT; ++r)
#pragma unroll
      for (int c = 0; c < 4; ++c) acc[r][c] = dot4(qv[r], kv[c], acc[r][c]);
  }
  __syncthreads();  // q is no longer read: its buffer takes the scores
  const __nv_bfloat16* mb = mask + b * s.mask_b + key0;
#pragma unroll
  for (int r = 0; r < RT; ++r) {
    const int t = ty + 8 * r;
#pragma unroll
    for (int c = 0; c < 4; ++c) {
      const int j = tx + 16 * c;
      qp[t * N + j] = (t < T && j < keys) ? acc[r][c] * s.scale + load_bf16(mb + int64_t(t) * s.mask_t + j) : -INFINITY;
    }
  }
  __syncthreads();

  // Row statistics: one warp per row, two keys a lane.
  const int warp = tid / 32, lane = tid % 32;
  float* st = stats + ((int64_t(b) * s.heads + h) * gridDim.x + split) * T * 2;
  for (int t = warp; t < ROWS; t += kThreads / 32) {
    const float a = qp[t * N + lane], c = qp[t * N + lane + 32];
    float m = fmaxf(a, c);
    for (int o = 16; o > 0; o /= 2) m = fmaxf(m, __shfl_xor_sync(0xffffffffu, m, o));
    // A row that sees none of the split's keys (and the padding rows >= T) has m = -inf:
    // its probabilities are 0.
    const float pa = m == -INFINITY ? 0.f : __expf(a - m), pc = m == -INFINITY ? 0.f : __expf(c - m);
    qp[t * N + lane] = pa;
    qp[t * N + lane + 32] = pc;
    float l = pa + pc;
    for (int o = 16; o > 0; o /= 2) l += __shfl_xor_sync(0xffffffffu, l, o);
    if (lane == 0 && t < T) {
      st[t * 2] = m;
      st[t * 2 + 1] = l;
    }
  }
  __syncthreads();

  // Partial output P V over the split's keys.
  float o[RT][DT];
#pragma unroll
  for (int r = 0; r < RT; ++r)
#pragma unroll
    for (int e = 0; e < DT; ++e) o[r][e] = 0.f;
#pragma unroll 8
  for (int j = 0; j < N; ++j) {
    float vv[DT];
    if constexpr (DT == 4) {
      const float4 x = *reinterpret_cast<const float4*>(&vs[j * DH + tx * DT]);
      vv[0] = x.x, vv[1] = x.y, vv[2] = x.z, vv[3] = x.w;
    } else {
#pragma unroll
      for (int e = 0; e < DT; ++e) vv[e] = vs[j * DH + tx * DT + e];
    }
#pragma unroll
    for (int r = 0; r < RT; ++r) {
      const float p = qp[(ty + 8 * r) * N + j];
#pragma unroll
      for (int e = 0; e < DT; ++e) o[r][e] = fmaf(p, vv[e], o[r][e]);
    }
  }
  float* out = partial + ((int64_t(b) * s.heads + h) * gridDim.x + split) * T * DH;
#pragma unroll
  for (int r = 0; r < RT; ++r) {
    const int t = ty + 8 * r;
    if (t < T) {
#pragma unroll
      for (int e = 0; e < DT; ++e) out[t * DH + tx * DT + e] = o[r][e];
    }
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

template <int DH, int RT>
const char* launch(const DecodeShape& s, const void* q, const void* k, const void* v, const void* mask,
                   const int64_t* kv_end, float* partial, float* stats, void* out, cudaStream_t stream) {
  const int splits = (s.capacity + kDecodeSplitKeys - 1) / kDecodeSplitKeys;
  decode_split_kernel<DH, RT><<<dim3(splits, s.heads, s.batch), kThreads, 0, stream>>>(
      s, static_cast<const __nv_bfloat16*>(q), static_cast<const __nv_bfloat16*>(k), static_cast<const __nv_bfloat16*>(v),
      static_cast<const __nv_bfloat16*>(mask), kv_end, partial, stats);
  decode_merge_kernel<DH><<<dim3(s.rows, s.heads, s.batch), DH, 0, stream>>>(s, splits, kv_end, partial, stats,
                                                                            static_cast<__nv_bfloat16*>(out));
  const cudaError_t e = cudaGetLastError();
  return e == cudaSuccess ? nullptr : cudaGetErrorString(e);
}

template <int DH>
const char* launch_rows(const DecodeShape& s, const void* q, const void* k, const void* v, const void* mask,
                        const int64_t* kv_end, float* partial, float* stats, void* out, cudaStream_t stream) {
  return s.rows <= 8 ? launch<DH, 1>(s, q, k, v, mask, kv_end, partial, stats, out, stream)
                     : launch<DH, 4>(s, q, k, v, mask, kv_end, partial, stats, out, stream);
}

}  // namespace

const char* decode_attention(const DecodeShape& s, const void* q, const void* k, const void* v, const void* mask,
                             const int64_t* kv_end, float* partial, float* stats, void* out, void* stream) {
  if (s.rows < 1 || s.rows > kDecodeMaxRows) return "decode attention takes 1 to 32 query rows";
  if (s.batch < 1 || s.heads < 1 || s.capacity < 1) return "decode attention needs a non-empty batch, heads and cache";
  // Four-element (8-byte) loads of q, k and v rows.
  for (const int64_t stride : {s.q_b, s.q_h, s.q_t, s.k_b, s.k_h, s.k_m, s.v_b, s.v_h, s.v_m}) {
    if (stride % 4 != 0) return "decode attention needs q, k, v strides that are multiples of 4";
  }
  for (const void* p : {q, k, v}) {
    if (reinterpret_cast<uintptr_t>(p) % 8 != 0) return "decode attention needs 8-byte aligned q, k, v";
  }
  const auto st = static_cast<cudaStream_t>(stream);
  switch (s.head_dim) {
    case 32: return launch_rows<32>(s, q, k, v, mask, kv_end, partial, stats, out, st);
    case 64: return launch_rows<64>(s, q, k, v, mask, kv_end, partial, stats, out, st);
    default: return "decode attention takes head dims 32 and 64";
  }
}

}  // namespace pwm_fused
