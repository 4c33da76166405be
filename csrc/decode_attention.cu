// Split-key decode attention (csrc/decode_attention.h): a few query rows against a long KV cache.
//
// Kernel 1, one CTA per (64-key split, head, sample): scores of all T rows against the split's
// keys (scaled, plus the additive mask), the split's row maxima m and sums l of exp(score - m),
// and the unnormalised partial output P V, all in fp32. The work is T x 64 x Dh multiply-adds
// twice, small enough for the CUDA cores; what matters at batch 1 is that the keys are read by
// hundreds of CTAs at once instead of by one CTA per head.
// Kernel 2, one CTA per (row, head, sample), one thread per head-dim lane: the softmax-weighted
// merge of the splits, out = sum_s e^(m_s - M) o_s / sum_s e^(m_s - M) l_s with M = max_s m_s.
#include "pdl.cuh"
#include "decode_attention.h"

#include <cuda_bf16.h>
#include <cuda_runtime.h>

#include <cmath>
#include <cstdint>

namespace pwm_fused {
namespace {

constexpr int kThreads = 128;
// Resident one-tile (RT = 1) split CTAs an SM must hold, as shared memory allows: at batch 1 a
// 1651-key cache has 26 x 32 = 832 of them, so 6 per SM on 132 SMs is one wave where the
// unbounded 96 registers would allow only 5. (The four-tile variant is held to 5 by its
// shared memory, and bounding its registers would spill.) An A800's 164 KiB of shared memory
// holds 4, which the registers already allow.
#if defined(__CUDA_ARCH__) && __CUDA_ARCH__ >= 900
constexpr int kSplitCtasPerSm = 6;
#else
constexpr int kSplitCtasPerSm = 4;
#endif

__device__ __forceinline__ float load_bf16(const __nv_bfloat16* p) { return __bfloat162float(*p); }

// bf16 per 16-byte load.
constexpr int kVec = 8;

// Eight bf16 (one 16-byte load) as fp32 at `dst` (16-byte aligned).
__device__ __forceinline__ void store8(float* dst, uint4 raw) {
  const __nv_bfloat162* p = reinterpret_cast<const __nv_bfloat162*>(&raw);
  const float2 a = __bfloat1622float2(p[0]), b = __bfloat1622float2(p[1]);
  const float2 c = __bfloat1622float2(p[2]), d = __bfloat1622float2(p[3]);
  reinterpret_cast<float4*>(dst)[0] = make_float4(a.x, a.y, b.x, b.y);
  reinterpret_cast<float4*>(dst)[1] = make_float4(c.x, c.y, d.x, d.y);
}

__device__ __forceinline__ float dot4(float4 a, float4 b, float acc) {
  return fmaf(a.x, b.x, fmaf(a.y, b.y, fmaf(a.z, b.z, fmaf(a.w, b.w, acc))));
}

// A split CTA's global loads, all issued before any is used (at batch 1 the kernels are one
// wave of CTAs, so their time is one CTA's latency, and loads issued back to back overlap where
// a loop of load-convert-store waits for each in turn): the ROWS q rows (zeros from row T on)
// and the split's keys and values (zeros from key `keys` on: columns past the filled length are
// never read), 16-byte loads (the caller's operands have 16-byte aligned rows).
template <int DH, int ROWS, int Q_LOADS, int KV_LOADS>
__device__ __forceinline__ void issue_split_loads(const DecodeShape& s, const __nv_bfloat16* q, const __nv_bfloat16* k,
                                                  const __nv_bfloat16* v, int b, int h, int key0, int keys, int tid,
                                                  uint4 (&qr)[Q_LOADS], uint4 (&kr)[KV_LOADS], uint4 (&vr)[KV_LOADS]) {
  constexpr int N = kDecodeSplitKeys;
  const uint4 zero = make_uint4(0u, 0u, 0u, 0u);
  const __nv_bfloat16* qb = q + b * s.q_b + h * s.q_h;
#pragma unroll
  for (int u = 0; u < Q_LOADS; ++u) {
    const int i = (tid + u * kThreads) * kVec, t = i / DH, d = i % DH;
    qr[u] = (i < ROWS * DH && t < s.rows) ? *reinterpret_cast<const uint4*>(qb + t * s.q_t + d) : zero;
  }
  const __nv_bfloat16* kb = k + b * s.k_b + h * s.k_h + int64_t(key0) * s.k_m;
  const __nv_bfloat16* vb = v + b * s.v_b + h * s.v_h + int64_t(key0) * s.v_m;
#pragma unroll
  for (int u = 0; u < KV_LOADS; ++u) {
    const int i = (tid + u * kThreads) * kVec, j = i / DH, d = i % DH;
    const bool in = i < N * DH && j < keys;
    kr[u] = in ? *reinterpret_cast<const uint4*>(kb + int64_t(j) * s.k_m + d) : zero;
    vr[u] = in ? *reinterpret_cast<const uint4*>(vb + int64_t(j) * s.v_m + d) : zero;
  }
}

// A split's statistics of one row whose 64 scores a warp holds two a lane (keys lane and
// lane + 32): the row maximum m, the probabilities e^(score - m) of the lane's two keys, and
// their sum l over the row. A row that sees none of the split's keys (and a padding row >= T)
// has m = -inf: its probabilities are 0.
struct RowStats {
  float m, l, pa, pc;
};
__device__ __forceinline__ RowStats row_stats(float a, float c) {
  float m = fmaxf(a, c);
  for (int o = 16; o > 0; o /= 2) m = fmaxf(m, __shfl_xor_sync(0xffffffffu, m, o));
  const float pa = m == -INFINITY ? 0.f : __expf(a - m), pc = m == -INFINITY ? 0.f : __expf(c - m);
  float l = pa + pc;
  for (int o = 16; o > 0; o /= 2) l += __shfl_xor_sync(0xffffffffu, l, o);
  return {m, l, pa, pc};
}

// The threads as a 8 x 16 grid: `ty` picks rows ty, ty + 8, ... (RT of them), `tx` picks keys
// tx, tx + 16, tx + 32, tx + 48 for the scores and DH / 16 consecutive head-dim lanes for P V.
// Register tiles of RT x 4 products make each shared-memory load feed several multiply-adds.
// RT = 1 serves up to 8 rows (text tokens, the action queries), RT = 4 up to 32 (a frame).
template <int DH, int RT>
__global__ void __launch_bounds__(kThreads, RT == 1 ? kSplitCtasPerSm : 1) decode_split_kernel(DecodeShape s, const __nv_bfloat16* __restrict__ q,
                                                                 const __nv_bfloat16* __restrict__ k,
                                                                 const __nv_bfloat16* __restrict__ v,
                                                                 const __nv_bfloat16* __restrict__ mask,
                                                                 const int64_t* __restrict__ kv_end,
                                                                 float* __restrict__ partial, float* __restrict__ stats) {
  // PDL (csrc/pdl.cuh): nothing is read or written before the previous kernel is done.
  dependency_wait();
  dependents_may_launch();
  constexpr int N = kDecodeSplitKeys, ROWS = 8 * RT, DT = DH / 16;
  // 16-byte loads a thread issues for the q rows and for each of k and v.
  constexpr int Q_LOADS = (ROWS * DH / kVec + kThreads - 1) / kThreads, KV_LOADS = N * DH / kVec / kThreads;
  static_assert(N * DH % (kVec * kThreads) == 0, "a split's keys must divide into whole loads");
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

  const int tx = tid % 16, ty = tid / 16;
  uint4 qr[Q_LOADS], kr[KV_LOADS], vr[KV_LOADS];
  issue_split_loads<DH, ROWS>(s, q, k, v, b, h, key0, keys, tid, qr, kr, vr);
  // The mask entries of this thread's scores (rows ty + 8 r, keys tx + 16 c); -inf outside.
  const __nv_bfloat16* mb = mask + b * s.mask_b + key0;
  float mk[RT][4];
#pragma unroll
  for (int r = 0; r < RT; ++r)
#pragma unroll
    for (int c = 0; c < 4; ++c) {
      const int t = ty + 8 * r, j = tx + 16 * c;
      mk[r][c] = (t < T && j < keys) ? load_bf16(mb + int64_t(t) * s.mask_t + j) : -INFINITY;
    }
#pragma unroll
  for (int u = 0; u < Q_LOADS; ++u) {
    const int i = (tid + u * kThreads) * kVec;
    if (i < ROWS * DH) store8(&qp[i], qr[u]);
  }
#pragma unroll
  for (int u = 0; u < KV_LOADS; ++u) {
    const int i = (tid + u * kThreads) * kVec, j = i / DH, d = i % DH;
    store8(&ks[j * KP + d], kr[u]);
    store8(&vs[j * DH + d], vr[u]);
  }
  __syncthreads();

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
#pragma unroll
  for (int r = 0; r < RT; ++r) {
    const int t = ty + 8 * r;
#pragma unroll
    for (int c = 0; c < 4; ++c) qp[t * N + tx + 16 * c] = mk[r][c] == -INFINITY ? -INFINITY : fmaf(acc[r][c], s.scale, mk[r][c]);
  }
  __syncthreads();

  // Row statistics: one warp per row, two keys a lane.
  const int warp = tid / 32, lane = tid % 32;
  float* st = stats + ((int64_t(b) * s.heads + h) * gridDim.x + split) * T * 2;
  for (int t = warp; t < ROWS; t += kThreads / 32) {
    const float a = qp[t * N + lane], c = qp[t * N + lane + 32];
    const RowStats rs = row_stats(a, c);
    qp[t * N + lane] = rs.pa;
    qp[t * N + lane + 32] = rs.pc;
    if (lane == 0 && t < T) {
      st[t * 2] = rs.m;
      st[t * 2 + 1] = rs.l;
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

// One m16n8k16 tensor-core product, bf16 operands and fp32 accumulators (sm_80 and later):
// d += a b for a 16 x 16 tile of a (row-major) and a 16 x 8 tile of b (column-major).
__device__ __forceinline__ void mma_bf16(float (&d)[4], const uint32_t (&a)[4], const uint32_t (&b)[2]) {
  asm volatile("mma.sync.aligned.m16n8k16.row.col.f32.bf16.bf16.f32 {%0,%1,%2,%3}, {%4,%5,%6,%7}, {%8,%9}, {%0,%1,%2,%3};\n"
               : "+f"(d[0]), "+f"(d[1]), "+f"(d[2]), "+f"(d[3])
               : "r"(a[0]), "r"(a[1]), "r"(a[2]), "r"(a[3]), "r"(b[0]), "r"(b[1]));
}

// The b operand of an m16n8k16 product from a row-major 16 x 8 tile of shared memory (16 rows
// of 8 bf16, 16-byte aligned): two 8 x 8 matrices loaded transposed, lanes 0-15 naming the rows.
__device__ __forceinline__ void ldmatrix_x2_trans(uint32_t (&b)[2], const __nv_bfloat16* row) {
  const uint32_t addr = static_cast<uint32_t>(__cvta_generic_to_shared(row));
  asm volatile("ldmatrix.sync.aligned.m8n8.x2.trans.shared.b16 {%0,%1}, [%2];\n" : "=r"(b[0]), "=r"(b[1]) : "r"(addr));
}

// Two consecutive bf16 of shared memory as one 32-bit operand register (4-byte aligned).
__device__ __forceinline__ uint32_t pair(const __nv_bfloat16* p) { return *reinterpret_cast<const uint32_t*>(p); }

// The split kernel on the tensor cores: the same split, statistics and partial outputs as
// decode_split_kernel, but S = Q K^T and O = P V as m16n8k16 products (MT tiles of 16 query
// rows; P rounded to bf16 for the second product, as flash attention does), so a 28-row frame
// costs about what loading the split's keys and values costs, where the CUDA-core kernel spends
// most of its time in the multiply-adds. The four warps take the 16 x 8 output tiles in turn.
// Tiles in shared memory are bf16 rows padded by 8 elements, so the fragment loads of a warp
// (8 rows x 4 consecutive pairs) hit 32 distinct banks; P V reads V's operand through
// ldmatrix.trans from the same row-major layout (a transposed copy would cost 8-way
// conflicted two-byte stores).
// Eight resident CTAs an SM (64 registers a thread; 23 KiB of shared memory each at paper
// shapes): 1056 on an H100 or H200, so a 1651-key cache's 832 split CTAs on 32 heads are one
// wave; the A800's 108 SMs take 864.
constexpr int kMmaCtasPerSm = 8;

template <int DH, int MT>
__global__ void __launch_bounds__(kThreads, kMmaCtasPerSm) decode_split_mma_kernel(DecodeShape s, const __nv_bfloat16* __restrict__ q,
                                                                   const __nv_bfloat16* __restrict__ k,
                                                                   const __nv_bfloat16* __restrict__ v,
                                                                   const __nv_bfloat16* __restrict__ mask,
                                                                   const int64_t* __restrict__ kv_end,
                                                                   float* __restrict__ partial, float* __restrict__ stats) {
  // PDL (csrc/pdl.cuh): nothing is read or written before the previous kernel is done.
  dependency_wait();
  dependents_may_launch();
  constexpr int N = kDecodeSplitKeys, ROWS = 16 * MT, WARPS = kThreads / 32;
  constexpr int RS = DH + 8, KS = N + 8, SS = N + 4;  // row strides: q / k tiles, P / V^T, scores
  constexpr int Q_LOADS = (ROWS * DH / kVec + kThreads - 1) / kThreads, KV_LOADS = (N * DH / kVec + kThreads - 1) / kThreads;
  static_assert(N == 64 && DH % 16 == 0 && DH <= 128, "the tiling assumes 64 keys a split and a head dim of 16k <= 128");
  const int split = blockIdx.x, h = blockIdx.y, b = blockIdx.z, tid = threadIdx.x;
  const int key0 = split * N;
  const int64_t end = *kv_end;
  if (key0 >= end) return;  // the merge reads only the splits below the end
  const int64_t stop = end < s.capacity ? end : int64_t(s.capacity);
  const int keys = stop - key0 < N ? int(stop - key0) : N;
  const int T = s.rows;

  // q's tile, then (once the scores are out) P's: both ROWS rows of at most RS bf16. K's tile,
  // then the fp32 scores: sharing the buffers keeps a CTA at 23 KiB (paper shapes), so the
  // 832 CTAs of a 1651-key cache on 32 heads are one wave on 132 SMs (at 32 KiB only 6 fit an
  // SM: two waves).
  constexpr int K_BYTES = N * RS * 2, S_BYTES = ROWS * SS * 4;
  __shared__ __align__(16) __nv_bfloat16 qp[ROWS * (RS > KS ? RS : KS)];
  __shared__ __align__(16) unsigned char k_then_scores[K_BYTES > S_BYTES ? K_BYTES : S_BYTES];
  __shared__ __align__(16) __nv_bfloat16 vs[N * RS];
  __nv_bfloat16* ks = reinterpret_cast<__nv_bfloat16*>(k_then_scores);
  float* sc = reinterpret_cast<float*>(k_then_scores);

  uint4 qr[Q_LOADS], kr[KV_LOADS], vr[KV_LOADS];
  issue_split_loads<DH, ROWS>(s, q, k, v, b, h, key0, keys, tid, qr, kr, vr);
#pragma unroll
  for (int u = 0; u < Q_LOADS; ++u) {
    const int i = (tid + u * kThreads) * kVec, t = i / DH, d = i % DH;
    if (i < ROWS * DH) *reinterpret_cast<uint4*>(&qp[t * RS + d]) = qr[u];
  }
#pragma unroll
  for (int u = 0; u < KV_LOADS; ++u) {
    const int i = (tid + u * kThreads) * kVec, j = i / DH, d = i % DH;
    if (i < N * DH) {
      *reinterpret_cast<uint4*>(&ks[j * RS + d]) = kr[u];
      *reinterpret_cast<uint4*>(&vs[j * RS + d]) = vr[u];
    }
  }
  // The mask entries of this thread's rows in the statistics below (rows warp + 4 r, keys lane
  // and lane + 32), loaded now so that they arrive during the first product; -inf outside.
  const int warp = tid / 32, lane = tid % 32, g = lane / 4, tg = lane % 4;
  constexpr int ROWS_PER_WARP = ROWS / WARPS;
  const __nv_bfloat16* mb = mask + b * s.mask_b + key0;
  __nv_bfloat16 mk[ROWS_PER_WARP][2];
#pragma unroll
  for (int r = 0; r < ROWS_PER_WARP; ++r)
#pragma unroll
    for (int c = 0; c < 2; ++c) {
      const int t = warp + WARPS * r, j = lane + 32 * c;
      mk[r][c] = (t < T && j < keys) ? mb[int64_t(t) * s.mask_t + j] : __float2bfloat16(-INFINITY);
    }
  __syncthreads();

  // S = Q K^T: MT x 8 tiles of 16 rows x 8 keys, held in registers until every warp is done
  // with K (the scores then take K's buffer).
  constexpr int S_TILES = MT * (N / 8) / WARPS;
  static_assert(MT * (N / 8) % WARPS == 0 && ROWS % WARPS == 0, "the warps share the tiles and rows evenly");
  float acc[S_TILES][4];
#pragma unroll
  for (int i = 0; i < S_TILES; ++i) {
    const int tile = warp + WARPS * i, m0 = (tile / (N / 8)) * 16, n0 = (tile % (N / 8)) * 8;
    acc[i][0] = acc[i][1] = acc[i][2] = acc[i][3] = 0.f;
#pragma unroll
    for (int k0 = 0; k0 < DH; k0 += 16) {
      const uint32_t a[4] = {pair(&qp[(m0 + g) * RS + k0 + 2 * tg]), pair(&qp[(m0 + g + 8) * RS + k0 + 2 * tg]),
                             pair(&qp[(m0 + g) * RS + k0 + 2 * tg + 8]), pair(&qp[(m0 + g + 8) * RS + k0 + 2 * tg + 8])};
      const uint32_t bb[2] = {pair(&ks[(n0 + g) * RS + k0 + 2 * tg]), pair(&ks[(n0 + g) * RS + k0 + 2 * tg + 8])};
      mma_bf16(acc[i], a, bb);
    }
  }
  __syncthreads();  // K and q are no longer read
#pragma unroll
  for (int i = 0; i < S_TILES; ++i) {
    const int tile = warp + WARPS * i, m0 = (tile / (N / 8)) * 16, n0 = (tile % (N / 8)) * 8;
    *reinterpret_cast<float2*>(&sc[(m0 + g) * SS + n0 + 2 * tg]) = make_float2(acc[i][0], acc[i][1]);
    *reinterpret_cast<float2*>(&sc[(m0 + g + 8) * SS + n0 + 2 * tg]) = make_float2(acc[i][2], acc[i][3]);
  }
  __syncthreads();  // the scores are out; q's tile takes P

  // Row statistics: one warp per row, two keys a lane; scaled scores plus the mask, -inf for
  // keys past the end and for the padding rows >= T.
  float* st = stats + ((int64_t(b) * s.heads + h) * gridDim.x + split) * T * 2;
#pragma unroll
  for (int r = 0; r < ROWS_PER_WARP; ++r) {
    const int t = warp + WARPS * r;
    const auto score = [&](int cc) {
      const float m = __bfloat162float(mk[r][cc]);
      return m == -INFINITY ? -INFINITY : fmaf(sc[t * SS + lane + 32 * cc], s.scale, m);
    };
    const float a = score(0), c = score(1);
    const RowStats rs = row_stats(a, c);
    qp[t * KS + lane] = __float2bfloat16(rs.pa);
    qp[t * KS + lane + 32] = __float2bfloat16(rs.pc);
    if (lane == 0 && t < T) {
      st[t * 2] = rs.m;
      st[t * 2 + 1] = rs.l;
    }
  }
  __syncthreads();

  // O = P V: MT x DH / 8 tiles of 16 rows x 8 head-dim lanes.
  float* out = partial + ((int64_t(b) * s.heads + h) * gridDim.x + split) * T * DH;
  for (int tile = warp; tile < MT * (DH / 8); tile += WARPS) {
    const int m0 = (tile / (DH / 8)) * 16, n0 = (tile % (DH / 8)) * 8;
    float c[4] = {0.f, 0.f, 0.f, 0.f};
#pragma unroll
    for (int k0 = 0; k0 < N; k0 += 16) {
      const uint32_t a[4] = {pair(&qp[(m0 + g) * KS + k0 + 2 * tg]), pair(&qp[(m0 + g + 8) * KS + k0 + 2 * tg]),
                             pair(&qp[(m0 + g) * KS + k0 + 2 * tg + 8]), pair(&qp[(m0 + g + 8) * KS + k0 + 2 * tg + 8])};
      uint32_t bb[2];
      ldmatrix_x2_trans(bb, &vs[(k0 + lane % 16) * RS + n0]);
      mma_bf16(c, a, bb);
    }
    if (m0 + g < T) *reinterpret_cast<float2*>(&out[(m0 + g) * DH + n0 + 2 * tg]) = make_float2(c[0], c[1]);
    if (m0 + g + 8 < T) *reinterpret_cast<float2*>(&out[(m0 + g + 8) * DH + n0 + 2 * tg]) = make_float2(c[2], c[3]);
  }
}

template <int DH>
__global__ void __launch_bounds__(DH) decode_merge_kernel(DecodeShape s, int splits, const int64_t* __restrict__ kv_end,
                                                          const float* __restrict__ partial,
                                                          const float* __restrict__ stats, __nv_bfloat16* __restrict__ out) {
  // PDL (csrc/pdl.cuh): nothing is read or written before the previous kernel is done.
  dependency_wait();
  dependents_may_launch();
  // The used splits' (m, l) pairs, loaded by all threads at once, then each split's weight
  // e^(m_s - M) computed once: the loops below read shared memory, and the partial outputs
  // (one per thread and split, independent loads) are the only global reads in a chain.
  extern __shared__ float st[];
  const int t = blockIdx.x, h = blockIdx.y, b = blockIdx.z, d = threadIdx.x, T = s.rows;
  const int64_t end = *kv_end < s.capacity ? *kv_end : int64_t(s.capacity);
  const int used = int((end + kDecodeSplitKeys - 1) / kDecodeSplitKeys);
  const int64_t base = (int64_t(b) * s.heads + h) * splits;
  for (int sp = d; sp < used; sp += DH) {
    st[2 * sp] = stats[((base + sp) * T + t) * 2];
    st[2 * sp + 1] = stats[((base + sp) * T + t) * 2 + 1];
  }
  __syncthreads();
  float m_all = -INFINITY;
  for (int sp = 0; sp < used; ++sp) m_all = fmaxf(m_all, st[2 * sp]);
  __syncthreads();
  // Weights in place of the maxima: 0 for a split this row sees no key of (m = -inf).
  for (int sp = d; sp < used; sp += DH) st[2 * sp] = st[2 * sp] == -INFINITY ? 0.f : __expf(st[2 * sp] - m_all);
  __syncthreads();
  float num = 0.f, den = 0.f;
  if (m_all != -INFINITY) {
#pragma unroll 4
    for (int sp = 0; sp < used; ++sp) {
      const float w = st[2 * sp];
      den = fmaf(w, st[2 * sp + 1], den);
      num = fmaf(w, partial[((base + sp) * T + t) * DH + d], num);
    }
  }
  // A row that sees no key at all (never the case in a decode step) comes out as zeros.
  out[int64_t(b) * s.out_b + int64_t(t) * s.out_t + h * DH + d] = __float2bfloat16(den > 0.f ? num / den : 0.f);
}

template <int DH, int RT, bool MMA>
const char* launch(const DecodeShape& s, const void* q, const void* k, const void* v, const void* mask,
                   const int64_t* kv_end, float* partial, float* stats, void* out, cudaStream_t stream) {
  const int splits = (s.capacity + kDecodeSplitKeys - 1) / kDecodeSplitKeys;
  const auto args = [&](auto kernel) {
    launch_dependent(kernel, dim3(splits, s.heads, s.batch), dim3(kThreads), 0, stream,
        s, static_cast<const __nv_bfloat16*>(q), static_cast<const __nv_bfloat16*>(k), static_cast<const __nv_bfloat16*>(v),
        static_cast<const __nv_bfloat16*>(mask), kv_end, partial, stats);
  };
  // RT is the CUDA-core kernel's rows per thread (1: up to 8 rows, 4: up to 32); the tensor-core
  // kernel takes 16-row tiles (1: up to 16 rows, 2: up to 32).
  if constexpr (MMA) {
    args(decode_split_mma_kernel<DH, RT>);
  } else {
    args(decode_split_kernel<DH, RT>);
  }
  launch_dependent(decode_merge_kernel<DH>, dim3(s.rows, s.heads, s.batch), dim3(DH), 2 * splits * sizeof(float), stream, s, splits,
                   kv_end, static_cast<const float*>(partial), static_cast<const float*>(stats), static_cast<__nv_bfloat16*>(out));
  const cudaError_t e = cudaGetLastError();
  return e == cudaSuccess ? nullptr : cudaGetErrorString(e);
}

template <int DH>
const char* launch_rows(const DecodeShape& s, const void* q, const void* k, const void* v, const void* mask,
                        const int64_t* kv_end, float* partial, float* stats, void* out, cudaStream_t stream) {
  if (s.tensor_cores) {
    return s.rows <= 16 ? launch<DH, 1, true>(s, q, k, v, mask, kv_end, partial, stats, out, stream)
                        : launch<DH, 2, true>(s, q, k, v, mask, kv_end, partial, stats, out, stream);
  }
  return s.rows <= 8 ? launch<DH, 1, false>(s, q, k, v, mask, kv_end, partial, stats, out, stream)
                     : launch<DH, 4, false>(s, q, k, v, mask, kv_end, partial, stats, out, stream);
}

}  // namespace

const char* decode_attention(const DecodeShape& s, const void* q, const void* k, const void* v, const void* mask,
                             const int64_t* kv_end, float* partial, float* stats, void* out, void* stream) {
  if (s.rows < 1 || s.rows > kDecodeMaxRows) return "decode attention takes 1 to 32 query rows";
  if (s.batch < 1 || s.heads < 1 || s.capacity < 1) return "decode attention needs a non-empty batch, heads and cache";
  // Eight-element (16-byte) loads of q, k and v rows.
  for (const int64_t stride : {s.q_b, s.q_h, s.q_t, s.k_b, s.k_h, s.k_m, s.v_b, s.v_h, s.v_m}) {
    if (stride % kVec != 0) return "decode attention needs q, k, v strides that are multiples of 8";
  }
  for (const void* p : {q, k, v}) {
    if (reinterpret_cast<uintptr_t>(p) % 16 != 0) return "decode attention needs 16-byte aligned q, k, v";
  }
  // The merge keeps every split's (m, l) in shared memory (48 KiB: up to 6144 splits).
  if ((s.capacity + kDecodeSplitKeys - 1) / kDecodeSplitKeys > 6144) return "decode attention takes caches of up to 393216 keys";
  const auto st = static_cast<cudaStream_t>(stream);
  switch (s.head_dim) {
    case 32: return launch_rows<32>(s, q, k, v, mask, kv_end, partial, stats, out, st);
    case 64: return launch_rows<64>(s, q, k, v, mask, kv_end, partial, stats, out, st);
    default: return "decode attention takes head dims 32 and 64";
  }
}

}  // namespace pwm_fused
