// Flash attention with a per-row key bound: query row i of a sample sees keys 0 .. bound[i] - 1,
// which is the PWM mask (every row sees a prefix: up to its frame's end, or up to itself).
// docs/ATTENTION.md has the method and the measurements.
//
// One tile of 64 query rows (forward) or 64 keys (backward) per CTA, 4 warps of 16 rows each,
// tensor cores through `mma.sync.m16n8k16` (bf16 in, fp32 accumulate; sm_80 and sm_90 alike).
// The forward walks the key tiles up to the largest bound of its rows, with an online softmax in
// base 2; the tiles above every bound are never read, and only the tiles that cross a bound are
// masked. The backward (FlashAttention-2's) walks, per key tile, the query tiles whose largest
// bound reaches it, recomputes P from the saved log-sum-exp, accumulates dK and dV in registers
// and adds dQ into an fp32 buffer with atomics.
//
// Fragment layouts of m16n8k16 (g = lane / 4, t = lane % 4; a register holds two bf16, the lower
// column in the low half): A (16 x 16, row-major) a0 = (g, 2t..2t+1), a1 = (g+8, 2t..),
// a2 = (g, 2t+8..), a3 = (g+8, 2t+8..); B (16 x 8) b0 = (k 2t..2t+1, n g), b1 = (k 2t+8.., n g);
// C (16 x 8, fp32) c0,c1 = (g, 2t..2t+1), c2,c3 = (g+8, 2t..). Two adjacent C tiles of scores
// are therefore exactly the A fragment of the probabilities for the next product.
#include "bounded_attention.h"

#include <cuda_bf16.h>
#include <cuda_runtime.h>

#include <climits>

namespace pwm_fused {
namespace {

using bf16 = __nv_bfloat16;
constexpr int kTile = kBoundedBlock;  // rows of a query tile = keys of a key tile
constexpr int kWarps = kTile / 16;
constexpr int kThreads = kWarps * 32;
constexpr unsigned kFull = 0xffffffffu;

__device__ __forceinline__ void mma(float c[4], const uint32_t a[4], uint32_t b0, uint32_t b1) {
  asm volatile(
      "mma.sync.aligned.m16n8k16.row.col.f32.bf16.bf16.f32 {%0,%1,%2,%3}, {%4,%5,%6,%7}, {%8,%9}, "
      "{%0,%1,%2,%3};\n"
      : "+f"(c[0]), "+f"(c[1]), "+f"(c[2]), "+f"(c[3])
      : "r"(a[0]), "r"(a[1]), "r"(a[2]), "r"(a[3]), "r"(b0), "r"(b1));
}

__device__ __forceinline__ uint32_t pack(bf16 lo, bf16 hi) {
  return uint32_t(__bfloat16_as_ushort(lo)) | (uint32_t(__bfloat16_as_ushort(hi)) << 16);
}
__device__ __forceinline__ uint32_t pack_f(float lo, float hi) { return pack(__float2bfloat16(lo), __float2bfloat16(hi)); }
// Two consecutive bf16 of a row (4-byte aligned: even column, even pitch).
__device__ __forceinline__ uint32_t pair(const bf16* p) { return *reinterpret_cast<const uint32_t*>(p); }

// A shared tile of 64 rows of Dh bf16, padded by 8 so a fragment's rows fall in distinct banks.
template <int D>
struct Tile {
  static constexpr int kPitch = D + 8;
  bf16 v[kTile][kPitch];
};

// Rows row0 .. row0 + 63 of a [L, Dh] operand (row stride `ld` elements) into `t`; rows at or
// past `rows` are zeros (they are masked, and zeros keep NaN out of the products).
template <int D>
__device__ __forceinline__ void load_tile(Tile<D>& t, const bf16* src, int64_t ld, int row0, int rows, int tid) {
  constexpr int kChunks = D / 8;  // 16-byte pieces of a row
  for (int i = tid; i < kTile * kChunks; i += kThreads) {
    const int r = i / kChunks, c = (i % kChunks) * 8;
    uint4 val = make_uint4(0, 0, 0, 0);
    if (r < rows) val = *reinterpret_cast<const uint4*>(src + int64_t(row0 + r) * ld + c);
    *reinterpret_cast<uint4*>(&t.v[r][c]) = val;
  }
}

// The A fragment of rows m0 .. m0 + 15, columns k0 .. k0 + 15 of a row-major tile.
template <int D>
__device__ __forceinline__ void a_rows(uint32_t a[4], const Tile<D>& t, int m0, int k0, int g, int q) {
  a[0] = pair(&t.v[m0 + g][k0 + 2 * q]);
  a[1] = pair(&t.v[m0 + g + 8][k0 + 2 * q]);
  a[2] = pair(&t.v[m0 + g][k0 + 2 * q + 8]);
  a[3] = pair(&t.v[m0 + g + 8][k0 + 2 * q + 8]);
}

// B(k, n) = T[n][k] (the tile holds B's columns as rows: K for Q Kᵀ).
template <int D>
__device__ __forceinline__ void b_rows(uint32_t& b0, uint32_t& b1, const Tile<D>& t, int n0, int k0, int g, int q) {
  b0 = pair(&t.v[n0 + g][k0 + 2 * q]);
  b1 = pair(&t.v[n0 + g][k0 + 2 * q + 8]);
}

// Four 8 x 8 blocks of a row-major bf16 array (`pitch` elements a row), transposed the way
// `ldmatrix.trans` delivers them: r[i] holds block T[row0 + (i & 1) * 8 ..][col0 + (i >> 1) * 8 ..]
// with thread (g, q) getting T[2q][g] (low half) and T[2q + 1][g]. That is B(k, n) = T[k][n] for
// the n-blocks col0 and col0 + 8 (r[0], r[1] and r[2], r[3]), and the transposed A of rows
// col0 .. col0 + 15 (a = r[0], r[2], r[1], r[3]). kLdsm: one `ldmatrix.x4.trans` (rows are
// 16-byte aligned: even pitch of a multiple of 8, col0 a multiple of 8); else eight 16-bit loads.
template <bool kLdsm>
__device__ __forceinline__ void trans_x4(uint32_t r[4], const bf16* base, int pitch, int row0, int col0, int lane) {
  if constexpr (kLdsm) {
    const int i = lane >> 3;
    const bf16* p = base + (row0 + (i & 1) * 8 + (lane & 7)) * pitch + col0 + (i >> 1) * 8;
    const uint32_t addr = static_cast<uint32_t>(__cvta_generic_to_shared(p));
    asm volatile("ldmatrix.sync.aligned.m8n8.x4.trans.shared.b16 {%0,%1,%2,%3}, [%4];\n"
                 : "=r"(r[0]), "=r"(r[1]), "=r"(r[2]), "=r"(r[3])
                 : "r"(addr));
  } else {
    const int g = lane >> 2, q = lane & 3;
#pragma unroll
    for (int i = 0; i < 4; ++i) {
      const int r0 = row0 + (i & 1) * 8 + 2 * q, c = col0 + (i >> 1) * 8 + g;
      r[i] = pack(base[r0 * pitch + c], base[(r0 + 1) * pitch + c]);
    }
  }
}

// B(k, n) = T[k][n] (the tile holds B's rows: V for P V) for the n-blocks n0 and n0 + 8:
// b[0], b[1] and b[2], b[3].
template <int D, bool kLdsm>
__device__ __forceinline__ void b_cols_pair(uint32_t b[4], const Tile<D>& t, int n0, int k0, int lane) {
  trans_x4<kLdsm>(b, &t.v[0][0], Tile<D>::kPitch, k0, n0, lane);
}

struct FwdArgs {
  BoundedShape s;
  const bf16 *q, *k, *v;
  BhlStrides qs, ks, vs;
  const int32_t* bounds;
  bf16* out;
  float* lse2;
};

template <int D, bool kLdsm>
__global__ void __launch_bounds__(kThreads) bounded_forward_kernel(FwdArgs a) {
  constexpr int kN = kTile / 8;   // C tiles across the keys of a step
  constexpr int kDn = D / 8;      // C tiles across the head dim
  constexpr int kDk = D / 16;     // k-steps over the head dim
  __shared__ __align__(16) Tile<D> sQ, sK, sV;
  __shared__ int s_bound[kTile];
  __shared__ int s_max, s_min;
  const int L = a.s.len;
  // The last query tiles see the most keys: launch them first.
  const int row0 = (gridDim.x - 1 - blockIdx.x) * kTile;
  const int h = blockIdx.y, b = blockIdx.z;
  const int tid = threadIdx.x, warp = tid / 32, lane = tid % 32, g = lane / 4, q = lane % 4;
  const int rows = min(kTile, L - row0);
  const bf16* qp = a.q + b * a.qs.b + h * a.qs.h;
  const bf16* kp = a.k + b * a.ks.b + h * a.ks.h;
  const bf16* vp = a.v + b * a.vs.b + h * a.vs.h;
  if (tid == 0) {
    s_max = 1;
    s_min = INT_MAX;
  }
  __syncthreads();
  if (tid < kTile) {
    // Rows past the end see key 0 only; they are never written.
    int bound = 1;
    if (tid < rows) bound = min(max(a.bounds[int64_t(b) * L + row0 + tid], 1), L);
    s_bound[tid] = bound;
    atomicMax(&s_max, bound);
    atomicMin(&s_min, bound);
  }
  load_tile<D>(sQ, qp, a.qs.l, row0, rows, tid);
  __syncthreads();
  const int m0 = warp * 16;
  uint32_t qf[kDk][4];
#pragma unroll
  for (int kk = 0; kk < kDk; ++kk) a_rows<D>(qf[kk], sQ, m0, kk * 16, g, q);
  const int bound_lo = s_bound[m0 + g], bound_hi = s_bound[m0 + g + 8];
  const int key_tiles = (s_max + kTile - 1) / kTile, min_bound = s_min;
  float o[kDn][4];
#pragma unroll
  for (int j = 0; j < kDn; ++j) o[j][0] = o[j][1] = o[j][2] = o[j][3] = 0.f;
  float m_lo = -INFINITY, m_hi = -INFINITY, l_lo = 0.f, l_hi = 0.f;
  const float sl2 = a.s.scale_log2;
  for (int kt = 0; kt < key_tiles; ++kt) {
    const int key0 = kt * kTile;
    __syncthreads();  // every warp is done with the previous K and V
    load_tile<D>(sK, kp, a.ks.l, key0, min(kTile, L - key0), tid);
    load_tile<D>(sV, vp, a.vs.l, key0, min(kTile, L - key0), tid);
    __syncthreads();
    float s[kN][4];
#pragma unroll
    for (int j = 0; j < kN; ++j) {
      s[j][0] = s[j][1] = s[j][2] = s[j][3] = 0.f;
#pragma unroll
      for (int kk = 0; kk < kDk; ++kk) {
        uint32_t b0, b1;
        b_rows<D>(b0, b1, sK, j * 8, kk * 16, g, q);
        mma(s[j], qf[kk], b0, b1);
      }
    }
    // Scale to base 2 and mask the keys past each row's bound (only tiles that cross a bound).
    const bool crosses = key0 + kTile > min_bound;
    float mx_lo = m_lo, mx_hi = m_hi;
#pragma unroll
    for (int j = 0; j < kN; ++j) {
#pragma unroll
      for (int e = 0; e < 2; ++e) {
        const int col = key0 + j * 8 + 2 * q + e;
        s[j][e] = (crosses && col >= bound_lo) ? -INFINITY : s[j][e] * sl2;
        s[j][2 + e] = (crosses && col >= bound_hi) ? -INFINITY : s[j][2 + e] * sl2;
        mx_lo = fmaxf(mx_lo, s[j][e]);
        mx_hi = fmaxf(mx_hi, s[j][2 + e]);
      }
    }
    // The four threads of a row group hold its 64 scores.
    mx_lo = fmaxf(mx_lo, __shfl_xor_sync(kFull, mx_lo, 1));
    mx_lo = fmaxf(mx_lo, __shfl_xor_sync(kFull, mx_lo, 2));
    mx_hi = fmaxf(mx_hi, __shfl_xor_sync(kFull, mx_hi, 1));
    mx_hi = fmaxf(mx_hi, __shfl_xor_sync(kFull, mx_hi, 2));
    // Key 0 is in every row's bound, so the maxima are finite from the first tile on.
    const float alpha_lo = exp2f(m_lo - mx_lo), alpha_hi = exp2f(m_hi - mx_hi);
    m_lo = mx_lo;
    m_hi = mx_hi;
    l_lo *= alpha_lo;
    l_hi *= alpha_hi;
#pragma unroll
    for (int j = 0; j < kDn; ++j) {
      o[j][0] *= alpha_lo;
      o[j][1] *= alpha_lo;
      o[j][2] *= alpha_hi;
      o[j][3] *= alpha_hi;
    }
#pragma unroll
    for (int j = 0; j < kN; ++j) {
      s[j][0] = exp2f(s[j][0] - m_lo);
      s[j][1] = exp2f(s[j][1] - m_lo);
      s[j][2] = exp2f(s[j][2] - m_hi);
      s[j][3] = exp2f(s[j][3] - m_hi);
      l_lo += s[j][0] + s[j][1];
      l_hi += s[j][2] + s[j][3];
    }
    // O += P V over the step's 64 keys, 16 at a time.
#pragma unroll
    for (int kk = 0; kk < kTile / 16; ++kk) {
      const uint32_t p[4] = {pack_f(s[2 * kk][0], s[2 * kk][1]), pack_f(s[2 * kk][2], s[2 * kk][3]),
                             pack_f(s[2 * kk + 1][0], s[2 * kk + 1][1]), pack_f(s[2 * kk + 1][2], s[2 * kk + 1][3])};
#pragma unroll
      for (int j = 0; j < kDn; j += 2) {
        uint32_t bb[4];
        b_cols_pair<D, kLdsm>(bb, sV, j * 8, kk * 16, lane);
        mma(o[j], p, bb[0], bb[1]);
        mma(o[j + 1], p, bb[2], bb[3]);
      }
    }
  }
  l_lo += __shfl_xor_sync(kFull, l_lo, 1);
  l_lo += __shfl_xor_sync(kFull, l_lo, 2);
  l_hi += __shfl_xor_sync(kFull, l_hi, 1);
  l_hi += __shfl_xor_sync(kFull, l_hi, 2);
  const int H = a.s.heads;
  const int r_lo = row0 + m0 + g, r_hi = r_lo + 8;
  const float inv_lo = 1.f / l_lo, inv_hi = 1.f / l_hi;
#pragma unroll
  for (int j = 0; j < kDn; ++j) {
    const int col = j * 8 + 2 * q;
    if (r_lo < L) {
      *reinterpret_cast<uint32_t*>(a.out + ((int64_t(b) * L + r_lo) * H + h) * D + col) = pack_f(o[j][0] * inv_lo, o[j][1] * inv_lo);
    }
    if (r_hi < L) {
      *reinterpret_cast<uint32_t*>(a.out + ((int64_t(b) * L + r_hi) * H + h) * D + col) = pack_f(o[j][2] * inv_hi, o[j][3] * inv_hi);
    }
  }
  if (q == 0) {
    float* lse = a.lse2 + (int64_t(b) * H + h) * L;
    if (r_lo < L) lse[r_lo] = m_lo + log2f(l_lo);
    if (r_hi < L) lse[r_hi] = m_hi + log2f(l_hi);
  }
}

struct BwdArgs {
  BoundedShape s;
  const bf16 *q, *k, *v, *dout;
  BhlStrides qs, ks, vs, dos;
  const int32_t *bounds, *block_max;
  const float *lse2, *delta;
  float* dq_accum;
  bf16 *dk, *dv;
};

// Shared memory of the backward: the key tile's K and V, the query tile's Q and dO, dSᵀ of the
// step (keys x queries) and the query rows' statistics.
template <int D>
struct BwdShared {
  Tile<D> k, v, q, dout;
  bf16 ds[kTile][kTile + 8];
  float lse[kTile], delta[kTile];
  int bound[kTile];
};

template <int D, bool kLdsm>
__global__ void __launch_bounds__(kThreads) bounded_backward_kernel(BwdArgs a) {
  constexpr int kN = kTile / 8;  // C tiles across the 64 queries of a step
  constexpr int kDn = D / 8;
  constexpr int kDk = D / 16;
  __shared__ __align__(16) BwdShared<D> sm;
  const int L = a.s.len, H = a.s.heads;
  const int key0 = blockIdx.x * kTile;
  const int h = blockIdx.y, b = blockIdx.z;
  const int tid = threadIdx.x, warp = tid / 32, lane = tid % 32, g = lane / 4, q = lane % 4;
  const int keys = min(kTile, L - key0);
  const int64_t bh = int64_t(b) * H + h;
  load_tile<D>(sm.k, a.k + b * a.ks.b + h * a.ks.h, a.ks.l, key0, keys, tid);
  load_tile<D>(sm.v, a.v + b * a.vs.b + h * a.vs.h, a.vs.l, key0, keys, tid);
  __syncthreads();
  // This warp's 16 keys as A fragments (for Sᵀ = K Qᵀ and dPᵀ = V dOᵀ).
  const int n0 = warp * 16;
  uint32_t kf[kDk][4], vf[kDk][4];
#pragma unroll
  for (int kk = 0; kk < kDk; ++kk) {
    a_rows<D>(kf[kk], sm.k, n0, kk * 16, g, q);
    a_rows<D>(vf[kk], sm.v, n0, kk * 16, g, q);
  }
  float dk[kDn][4], dv[kDn][4];
#pragma unroll
  for (int j = 0; j < kDn; ++j) {
    dk[j][0] = dk[j][1] = dk[j][2] = dk[j][3] = 0.f;
    dv[j][0] = dv[j][1] = dv[j][2] = dv[j][3] = 0.f;
  }
  const int key_lo = key0 + n0 + g, key_hi = key_lo + 8;
  const float sl2 = a.s.scale_log2;
  const int q_tiles = (L + kTile - 1) / kTile;
  const bf16* qp = a.q + b * a.qs.b + h * a.qs.h;
  const bf16* dop = a.dout + b * a.dos.b + h * a.dos.h;
  for (int qt = 0; qt < q_tiles; ++qt) {
    // Skip the query tiles none of whose rows reaches this key tile (uniform across the CTA).
    if (a.block_max[int64_t(b) * q_tiles + qt] <= key0) continue;
    const int row0 = qt * kTile, rows = min(kTile, L - row0);
    __syncthreads();  // the previous step's readers of q, dout and ds are done
    load_tile<D>(sm.q, qp, a.qs.l, row0, rows, tid);
    load_tile<D>(sm.dout, dop, a.dos.l, row0, rows, tid);
    if (tid < kTile) {
      const bool valid = tid < rows;
      sm.lse[tid] = valid ? a.lse2[bh * L + row0 + tid] : 0.f;
      sm.delta[tid] = valid ? a.delta[bh * L + row0 + tid] : 0.f;
      // A row past the end sees no key: its P is zero.
      sm.bound[tid] = valid ? a.bounds[int64_t(b) * L + row0 + tid] : 0;
    }
    __syncthreads();
    // Pᵀ (this warp's 16 keys x the 64 queries), recomputed from the forward's log-sum-exp.
    float pt[kN][4];
#pragma unroll
    for (int j = 0; j < kN; ++j) {
      pt[j][0] = pt[j][1] = pt[j][2] = pt[j][3] = 0.f;
#pragma unroll
      for (int kk = 0; kk < kDk; ++kk) {
        uint32_t b0, b1;
        b_rows<D>(b0, b1, sm.q, j * 8, kk * 16, g, q);
        mma(pt[j], kf[kk], b0, b1);
      }
#pragma unroll
      for (int e = 0; e < 2; ++e) {
        const int r = j * 8 + 2 * q + e;
        const float lse = sm.lse[r];
        const int bound = sm.bound[r];
        pt[j][e] = key_lo < bound ? exp2f(pt[j][e] * sl2 - lse) : 0.f;
        pt[j][2 + e] = key_hi < bound ? exp2f(pt[j][2 + e] * sl2 - lse) : 0.f;
      }
    }
    // dV += Pᵀ dO.
#pragma unroll
    for (int kk = 0; kk < kTile / 16; ++kk) {
      const uint32_t p[4] = {pack_f(pt[2 * kk][0], pt[2 * kk][1]), pack_f(pt[2 * kk][2], pt[2 * kk][3]),
                             pack_f(pt[2 * kk + 1][0], pt[2 * kk + 1][1]), pack_f(pt[2 * kk + 1][2], pt[2 * kk + 1][3])};
#pragma unroll
      for (int j = 0; j < kDn; j += 2) {
        uint32_t bb[4];
        b_cols_pair<D, kLdsm>(bb, sm.dout, j * 8, kk * 16, lane);
        mma(dv[j], p, bb[0], bb[1]);
        mma(dv[j + 1], p, bb[2], bb[3]);
      }
    }
    // dPᵀ = V dOᵀ, then dSᵀ = Pᵀ (dPᵀ - delta) in place.
    float ds[kN][4];
#pragma unroll
    for (int j = 0; j < kN; ++j) {
      ds[j][0] = ds[j][1] = ds[j][2] = ds[j][3] = 0.f;
#pragma unroll
      for (int kk = 0; kk < kDk; ++kk) {
        uint32_t b0, b1;
        b_rows<D>(b0, b1, sm.dout, j * 8, kk * 16, g, q);
        mma(ds[j], vf[kk], b0, b1);
      }
#pragma unroll
      for (int e = 0; e < 2; ++e) {
        const float dl = sm.delta[j * 8 + 2 * q + e];
        ds[j][e] = pt[j][e] * (ds[j][e] - dl);
        ds[j][2 + e] = pt[j][2 + e] * (ds[j][2 + e] - dl);
      }
    }
    // dK += dSᵀ Q (scaled at the end), and dSᵀ to shared memory for dQ.
#pragma unroll
    for (int kk = 0; kk < kTile / 16; ++kk) {
      const uint32_t p[4] = {pack_f(ds[2 * kk][0], ds[2 * kk][1]), pack_f(ds[2 * kk][2], ds[2 * kk][3]),
                             pack_f(ds[2 * kk + 1][0], ds[2 * kk + 1][1]), pack_f(ds[2 * kk + 1][2], ds[2 * kk + 1][3])};
#pragma unroll
      for (int j = 0; j < kDn; j += 2) {
        uint32_t bb[4];
        b_cols_pair<D, kLdsm>(bb, sm.q, j * 8, kk * 16, lane);
        mma(dk[j], p, bb[0], bb[1]);
        mma(dk[j + 1], p, bb[2], bb[3]);
      }
    }
#pragma unroll
    for (int j = 0; j < kN; ++j) {
      *reinterpret_cast<uint32_t*>(&sm.ds[n0 + g][j * 8 + 2 * q]) = pack_f(ds[j][0], ds[j][1]);
      *reinterpret_cast<uint32_t*>(&sm.ds[n0 + g + 8][j * 8 + 2 * q]) = pack_f(ds[j][2], ds[j][3]);
    }
    __syncthreads();
    // dQ (this warp's 16 query rows x Dh) += dS K over the tile's 64 keys: A(m = query,
    // k = key) = dsᵀ[key][query], B(k = key, n = d) = K[key][d].
    const int m0 = warp * 16;
    float dq[kDn][4];
#pragma unroll
    for (int j = 0; j < kDn; ++j) dq[j][0] = dq[j][1] = dq[j][2] = dq[j][3] = 0.f;
#pragma unroll
    for (int kk = 0; kk < kTile / 16; ++kk) {
      const int k0 = kk * 16;
      uint32_t t4[4];
      trans_x4<kLdsm>(t4, &sm.ds[0][0], kTile + 8, k0, m0, lane);
      const uint32_t p[4] = {t4[0], t4[2], t4[1], t4[3]};
#pragma unroll
      for (int j = 0; j < kDn; j += 2) {
        uint32_t bb[4];
        b_cols_pair<D, kLdsm>(bb, sm.k, j * 8, k0, lane);
        mma(dq[j], p, bb[0], bb[1]);
        mma(dq[j + 1], p, bb[2], bb[3]);
      }
    }
    const int r_lo = row0 + m0 + g, r_hi = r_lo + 8;
    float* dqp = a.dq_accum + bh * L * D;
#pragma unroll
    for (int j = 0; j < kDn; ++j) {
      const int col = j * 8 + 2 * q;
      if (r_lo < L) {
        atomicAdd(dqp + int64_t(r_lo) * D + col, dq[j][0]);
        atomicAdd(dqp + int64_t(r_lo) * D + col + 1, dq[j][1]);
      }
      if (r_hi < L) {
        atomicAdd(dqp + int64_t(r_hi) * D + col, dq[j][2]);
        atomicAdd(dqp + int64_t(r_hi) * D + col + 1, dq[j][3]);
      }
    }
  }
  const float scale = a.s.scale;
#pragma unroll
  for (int j = 0; j < kDn; ++j) {
    const int col = j * 8 + 2 * q;
    if (key_lo < L) {
      *reinterpret_cast<uint32_t*>(a.dk + (bh * L + key_lo) * D + col) = pack_f(dk[j][0] * scale, dk[j][1] * scale);
      *reinterpret_cast<uint32_t*>(a.dv + (bh * L + key_lo) * D + col) = pack_f(dv[j][0], dv[j][1]);
    }
    if (key_hi < L) {
      *reinterpret_cast<uint32_t*>(a.dk + (bh * L + key_hi) * D + col) = pack_f(dk[j][2] * scale, dk[j][3] * scale);
      *reinterpret_cast<uint32_t*>(a.dv + (bh * L + key_hi) * D + col) = pack_f(dv[j][2], dv[j][3]);
    }
  }
}

const char* launched() {
  const cudaError_t e = cudaGetLastError();
  return e == cudaSuccess ? nullptr : cudaGetErrorString(e);
}

}  // namespace

const char* bounded_attention_forward(const BoundedShape& s, const void* q, BhlStrides qs, const void* k, BhlStrides ks,
                                      const void* v, BhlStrides vs, const int32_t* bounds, void* out, float* lse2,
                                      void* stream) {
  if (s.batch == 0 || s.heads == 0 || s.len == 0) return nullptr;
  FwdArgs a{s, static_cast<const bf16*>(q), static_cast<const bf16*>(k), static_cast<const bf16*>(v), qs, ks, vs,
            bounds, static_cast<bf16*>(out), lse2};
  const dim3 grid((s.len + kTile - 1) / kTile, s.heads, s.batch);
  auto st = static_cast<cudaStream_t>(stream);
  switch (s.head_dim * 2 + (s.ldmatrix ? 1 : 0)) {
    case 64: bounded_forward_kernel<32, false><<<grid, kThreads, 0, st>>>(a); break;
    case 65: bounded_forward_kernel<32, true><<<grid, kThreads, 0, st>>>(a); break;
    case 128: bounded_forward_kernel<64, false><<<grid, kThreads, 0, st>>>(a); break;
    case 129: bounded_forward_kernel<64, true><<<grid, kThreads, 0, st>>>(a); break;
    default: return "bounded attention takes head dims 32 and 64";
  }
  return launched();
}

const char* bounded_attention_backward(const BoundedShape& s, const void* q, BhlStrides qs, const void* k,
                                       BhlStrides ks, const void* v, BhlStrides vs, const void* dout, BhlStrides dos,
                                       const int32_t* bounds, const int32_t* block_max, const float* lse2,
                                       const float* delta, float* dq_accum, void* dk, void* dv, void* stream) {
  if (s.batch == 0 || s.heads == 0 || s.len == 0) return nullptr;
  BwdArgs a{s, static_cast<const bf16*>(q), static_cast<const bf16*>(k), static_cast<const bf16*>(v),
            static_cast<const bf16*>(dout), qs, ks, vs, dos, bounds, block_max, lse2, delta, dq_accum,
            static_cast<bf16*>(dk), static_cast<bf16*>(dv)};
  const dim3 grid((s.len + kTile - 1) / kTile, s.heads, s.batch);
  auto st = static_cast<cudaStream_t>(stream);
  switch (s.head_dim * 2 + (s.ldmatrix ? 1 : 0)) {
    case 64: bounded_backward_kernel<32, false><<<grid, kThreads, 0, st>>>(a); break;
    case 65: bounded_backward_kernel<32, true><<<grid, kThreads, 0, st>>>(a); break;
    case 128: bounded_backward_kernel<64, false><<<grid, kThreads, 0, st>>>(a); break;
    case 129: bounded_backward_kernel<64, true><<<grid, kThreads, 0, st>>>(a); break;
    default: return "bounded attention takes head dims 32 and 64";
  }
  return launched();
}

}  // namespace pwm_fused
