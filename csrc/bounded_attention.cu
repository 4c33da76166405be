// Flash attention with a per-row key bound: query row i of a sample sees keys 0 .. bound[i] - 1,
// which is the PWM mask (every row sees a prefix: up to its frame's end, or up to itself).
// docs/ATTENTION.md has the method and the measurements.
//
// One tile of 128 query rows (forward) or 128 keys (backward) per CTA, 8 warps of 16 rows, tensor cores through `mma.sync.m16n8k16` (bf16 in, fp32 accumulate; sm_80 and sm_90
// alike; csrc/mma_tiles.cuh has the fragments). The forward walks the 64-key tiles up to the
// largest bound of its rows, with an online softmax in base 2; the tiles above every bound are
// never read, a warp skips those above all of its own rows', and only the tiles that cross one of
// a warp's bounds are masked. The backward (FlashAttention-2's) walks, per key
// tile, the query tiles whose largest bound reaches it, recomputes P from the saved log-sum-exp,
// accumulates dK and dV in registers and adds dQ into an fp32 buffer with atomics. Both copy the
// next tile in with cp.async while computing on the current one (double buffering).
#include "bounded_attention.h"

#include "mma_tiles.cuh"
#include "wgmma.cuh"

#include <atomic>
#include <climits>
#include <type_traits>

namespace pwm_fused {
namespace {

using namespace mma_tiles;
constexpr int kTile = kBoundedBlock;  // rows of a query tile = keys of a key tile
constexpr int kWarps = kTile / 16;
constexpr int kThreads = kWarps * 32;
constexpr unsigned kFull = 0xffffffffu;
template <int D>
using KTile = Tile<kTile, D>;

// Starts the copy of rows row0 .. row0 + R - 1 of a [L, D] operand into `t` (zeros past `len`)
// by the CTA's kN threads.
template <int D, int R = kTile, int kN = kThreads, class T>
__device__ __forceinline__ void fetch(T& t, const bf16* src, int64_t ld, int row0, int len, int tid) {
  static_assert(T::kRows == R, "the tile holds R rows");
  load_tile_async<R, D, kN>(t, src, ld, row0, min(R, len - row0), tid);
}

// The forward's CTA: kRows query rows (128 by default, 64 with PWM_BOUNDED_WIDE_FWD=0) against
// 64-key tiles, warps of 16 * kMt rows. Each K and V tile copied in serves all the CTA's rows: on
// an H100 the 64-row version was bound by the L2 traffic of those copies (64 % of its throughput
// against 34 % of the tensor pipe; Nsight Compute, round 29). kMt = 2 (the default with ldmatrix;
// PWM_BOUNDED_FWD_ROWS32=0 keeps 16): every K and V fragment a warp loads from shared memory
// feeds two row tiles' products, halving the shared-memory reads a flop, which bound the
// 16-row warps (each reads the whole K and V tile for 16 rows), as in FlashAttention-2.
template <int kRows, int kMt>
constexpr int fwd_threads() { return kRows / (16 * kMt) * 32; }
// 16-row warps: two CTAs of 128 rows an SM, or four of 64 (128 registers either way). 32-row
// warps hold twice the scores and outputs: two CTAs of 4 warps an SM.
template <int kRows, int kMt>
constexpr int fwd_min_blocks() { return kMt == 1 ? 512 / fwd_threads<kRows, 1>() : 2; }

struct FwdArgs {
  BoundedShape s;
  const bf16 *q, *k, *v;
  BhlStrides qs, ks, vs;
  const int32_t* bounds;
  bf16* out;
  float* lse2;
};

// Shared memory of the forward (dynamic: over the 48 KB of static shared memory at Dh 64): the
// query tile, two K and V tiles (the current one and the next, in flight), the rows' bounds.
template <int D, int kRows>
struct FwdShared {
  Tile<kRows, D> q;
  KTile<D> k[2], v[2];
  int bound[kRows];
  int max_bound;
};

// The online softmax state of one 16-row tile: the thread's rows g ("lo") and g + 8 ("hi").
struct RowPair {
  int bound_lo, bound_hi;
  float m_lo = -INFINITY, m_hi = -INFINITY, l_lo = 0.f, l_hi = 0.f;
};

// Masks the scores past each row's bound, rescales the output, and turns the scores into
// probabilities (in place) for one 16-row tile and a 64-key step at key0.
template <int kN, int kDn>
__device__ __forceinline__ void online_softmax(float s[kN][4], float o[kDn][4], RowPair& r, int key0, bool masked, float sl2, int q) {
  if (masked) {
#pragma unroll
    for (int j = 0; j < kN; ++j) {
#pragma unroll
      for (int e = 0; e < 2; ++e) {
        const int col = key0 + j * 8 + 2 * q + e;
        if (col >= r.bound_lo) s[j][e] = -INFINITY;
        if (col >= r.bound_hi) s[j][2 + e] = -INFINITY;
      }
    }
  }
  // The running maxima stay in raw score units; the scale to base 2 rides on the exponent's
  // multiply-add (one FFMA an element instead of a multiply and a subtraction).
  float mx_lo = r.m_lo, mx_hi = r.m_hi;
#pragma unroll
  for (int j = 0; j < kN; ++j) {
    mx_lo = fmaxf(mx_lo, fmaxf(s[j][0], s[j][1]));
    mx_hi = fmaxf(mx_hi, fmaxf(s[j][2], s[j][3]));
  }
  // The four threads of a row group hold its 64 scores.
  mx_lo = fmaxf(mx_lo, __shfl_xor_sync(kFull, mx_lo, 1));
  mx_lo = fmaxf(mx_lo, __shfl_xor_sync(kFull, mx_lo, 2));
  mx_hi = fmaxf(mx_hi, __shfl_xor_sync(kFull, mx_hi, 1));
  mx_hi = fmaxf(mx_hi, __shfl_xor_sync(kFull, mx_hi, 2));
  // Key 0 is in every row's bound and every warp computes the first tile, so the maxima are
  // finite from the first tile on (and the first alpha is exp2(-inf) = 0).
  const float alpha_lo = exp2_fast((r.m_lo - mx_lo) * sl2), alpha_hi = exp2_fast((r.m_hi - mx_hi) * sl2);
  r.m_lo = mx_lo;
  r.m_hi = mx_hi;
  const float ms_lo = mx_lo * sl2, ms_hi = mx_hi * sl2;
  r.l_lo *= alpha_lo;
  r.l_hi *= alpha_hi;
#pragma unroll
  for (int j = 0; j < kDn; ++j) {
    o[j][0] *= alpha_lo;
    o[j][1] *= alpha_lo;
    o[j][2] *= alpha_hi;
    o[j][3] *= alpha_hi;
  }
#pragma unroll
  for (int j = 0; j < kN; ++j) {
    s[j][0] = exp2_fast(fmaf(s[j][0], sl2, -ms_lo));
    s[j][1] = exp2_fast(fmaf(s[j][1], sl2, -ms_lo));
    s[j][2] = exp2_fast(fmaf(s[j][2], sl2, -ms_hi));
    s[j][3] = exp2_fast(fmaf(s[j][3], sl2, -ms_hi));
    r.l_lo += s[j][0] + s[j][1];
    r.l_hi += s[j][2] + s[j][3];
  }
}

template <int D, bool kLdsm, int kRows, int kMt>
__global__ void __launch_bounds__(fwd_threads<kRows, kMt>(), fwd_min_blocks<kRows, kMt>()) bounded_forward_kernel(FwdArgs a) {
  constexpr int kFwdThreads = fwd_threads<kRows, kMt>();
  constexpr int kN = kTile / 8;   // C tiles across the keys of a step
  constexpr int kDn = D / 8;      // C tiles across the head dim
  constexpr int kDk = D / 16;     // k-steps over the head dim
  extern __shared__ __align__(16) unsigned char smem[];
  FwdShared<D, kRows>& sm = *reinterpret_cast<FwdShared<D, kRows>*>(smem);
  KTile<D>* sK = sm.k;
  KTile<D>* sV = sm.v;
  const int L = a.s.len;
  // Row tiles in blockIdx.y, the last first (they see the most keys), with the heads in x: the
  // costliest CTAs of a sample launch before the cheaper ones of any head, which shortens the
  // tail, and the CTAs in flight share the K and V of one sample's heads in L2.
  const int row0 = (gridDim.y - 1 - blockIdx.y) * kRows;
  const int h = blockIdx.x, b = blockIdx.z;
  const int tid = threadIdx.x, warp = tid / 32, lane = tid % 32, g = lane / 4, q = lane % 4;
  const int rows = min(kRows, L - row0);
  const bf16* kp = a.k + b * a.ks.b + h * a.ks.h;
  const bf16* vp = a.v + b * a.vs.b + h * a.vs.h;
  // Key tile 0 is in every row's bound: its copy starts with Q's, before the bounds are known.
  fetch<D, kRows, kFwdThreads>(sm.q, a.q + b * a.qs.b + h * a.qs.h, a.qs.l, row0, L, tid);
  fetch<D, kTile, kFwdThreads>(sK[0], kp, a.ks.l, 0, L, tid);
  fetch<D, kTile, kFwdThreads>(sV[0], vp, a.vs.l, 0, L, tid);
  async_commit();
  if (tid == 0) sm.max_bound = 1;
  __syncthreads();
  for (int i = tid; i < kRows; i += kFwdThreads) {
    // Rows past the end see key 0 only; they are never written.
    int bound = 1;
    if (i < rows) bound = min(max(a.bounds[int64_t(b) * L + row0 + i], 1), L);
    sm.bound[i] = bound;
    atomicMax(&sm.max_bound, bound);
  }
  async_wait_all();
  __syncthreads();
  const int m0 = warp * 16 * kMt;
  uint32_t qf[kMt][kDk][4];
  RowPair rp[kMt];
  // This warp's widest and narrowest bound (warp-uniform): it skips the key tiles past all of
  // its rows (a 128-row tile's first warps end well before its last ones), and masks only the
  // tiles that cross one of its rows' bounds.
  int warp_max = 1, warp_min = INT_MAX;
#pragma unroll
  for (int t = 0; t < kMt; ++t) {
#pragma unroll
    for (int kk = 0; kk < kDk; ++kk) a_rows<kLdsm>(qf[t][kk], sm.q, m0 + 16 * t, kk * 16, lane);
    rp[t].bound_lo = sm.bound[m0 + 16 * t + g];
    rp[t].bound_hi = sm.bound[m0 + 16 * t + g + 8];
    warp_max = max(warp_max, max(rp[t].bound_lo, rp[t].bound_hi));
    warp_min = min(warp_min, min(rp[t].bound_lo, rp[t].bound_hi));
  }
  const int key_tiles = (sm.max_bound + kTile - 1) / kTile;
#pragma unroll
  for (int o = 16; o > 0; o /= 2) {
    warp_max = max(warp_max, __shfl_xor_sync(kFull, warp_max, o));
    warp_min = min(warp_min, __shfl_xor_sync(kFull, warp_min, o));
  }
  float o[kMt][kDn][4];
#pragma unroll
  for (int t = 0; t < kMt; ++t) zero<kDn>(o[t]);
  const float sl2 = a.s.scale_log2;
  for (int kt = 0; kt < key_tiles; ++kt) {
    const int key0 = kt * kTile, cur = kt & 1;
    if (kt + 1 < key_tiles) {
      // The buffer the previous step read: every warp passed the barrier at that step's end.
      fetch<D, kTile, kFwdThreads>(sK[cur ^ 1], kp, a.ks.l, key0 + kTile, L, tid);
      fetch<D, kTile, kFwdThreads>(sV[cur ^ 1], vp, a.vs.l, key0 + kTile, L, tid);
      async_commit();
    }
    if (key0 < warp_max) {
      // S = Q Kᵀ (this warp's rows x the step's 64 keys).
      float s[kMt][kN][4];
#pragma unroll
      for (int t = 0; t < kMt; ++t) zero<kN>(s[t]);
      mma_rows<kLdsm, true, kMt, kTile, D>(s, [&](uint32_t f[4], int t, int kk) { for (int i = 0; i < 4; ++i) f[i] = qf[t][kk][i]; },
                                           sK[cur], lane, 0);
      // Masking only in the tiles that cross a bound (warp-uniform).
      const bool masked = key0 + kTile > warp_min;
#pragma unroll
      for (int t = 0; t < kMt; ++t) online_softmax<kN, kDn>(s[t], o[t], rp[t], key0, masked, sl2, q);
      // O += P V over the step's 64 keys, 16 at a time.
      mma_rows<kLdsm, false, kMt, D, kTile>(o, [&](uint32_t p[4], int t, int kk) { c_to_a(p, s[t][2 * kk], s[t][2 * kk + 1]); },
                                            sV[cur], lane, 0);
    }
    // The next tile has landed, and no warp reads this one any more.
    async_wait_all();
    __syncthreads();
  }
  const int H = a.s.heads;
#pragma unroll
  for (int t = 0; t < kMt; ++t) {
    RowPair& r = rp[t];
    r.l_lo += __shfl_xor_sync(kFull, r.l_lo, 1);
    r.l_lo += __shfl_xor_sync(kFull, r.l_lo, 2);
    r.l_hi += __shfl_xor_sync(kFull, r.l_hi, 1);
    r.l_hi += __shfl_xor_sync(kFull, r.l_hi, 2);
    const int r_lo = row0 + m0 + 16 * t + g, r_hi = r_lo + 8;
    const float inv_lo = 1.f / r.l_lo, inv_hi = 1.f / r.l_hi;
#pragma unroll
    for (int j = 0; j < kDn; ++j) {
      const int col = j * 8 + 2 * q;
      if (r_lo < L) {
        *reinterpret_cast<uint32_t*>(a.out + ((int64_t(b) * L + r_lo) * H + h) * D + col) = pack_f(o[t][j][0] * inv_lo, o[t][j][1] * inv_lo);
      }
      if (r_hi < L) {
        *reinterpret_cast<uint32_t*>(a.out + ((int64_t(b) * L + r_hi) * H + h) * D + col) = pack_f(o[t][j][2] * inv_hi, o[t][j][3] * inv_hi);
      }
    }
    if (q == 0) {
      float* lse = a.lse2 + (int64_t(b) * H + h) * L;
      if (r_lo < L) lse[r_lo] = r.m_lo * sl2 + log2f(r.l_lo);
      if (r_hi < L) lse[r_hi] = r.m_hi * sl2 + log2f(r.l_hi);
    }
  }
}

struct BwdArgs {
  BoundedShape s;
  const bf16 *q, *k, *v, *dout;
  BhlStrides qs, ks, vs, dos;
  const int32_t *bounds, *block_max, *block_min;
  const float *lse2, *delta;
  float* dq_accum;
  bf16 *dk, *dv;
  BhlStrides dks, dvs;
};

// The query side of one backward step: Q and dO rows (tiles of type QT) and their statistics.
template <class QT>
struct QueryStep {
  QT q, dout;
  float lse[kTile], delta[kTile];
  int bound[kTile];
};

// Shared memory of the backward (dynamic: over the 48 KB of static shared memory at Dh 64): the
// CTA's kKeys keys of K and V, two query steps (the current one and the next, in flight) and dSᵀ
// (keys x queries) of two steps: a step writes one while the slower warps may still read the
// previous step's for dQ, so one barrier a step suffices.
// kSwizzled (the wgmma kernel, Dh 64): K, V, Q and dO in wgmma's swizzled rows.
template <int D, int kKeys, bool kSwizzled>
struct BwdShared {
  using KeyTile = std::conditional_t<kSwizzled, SwizzledTile<kKeys>, Tile<kKeys, D>>;
  using QueryTile = std::conditional_t<kSwizzled, SwizzledTile<kTile>, KTile<D>>;
  KeyTile k, v;
  QueryStep<QueryTile> step[2];
  Tile<kKeys, kTile> ds[2];
};


// The first query tile at or after `qt` with a row whose bound passes key0 (CTA-uniform), or
// `q_tiles` when none is left.
__device__ __forceinline__ int next_query_tile(const int32_t* block_max, int qt, int q_tiles, int key0) {
  while (qt < q_tiles && block_max[qt] <= key0) ++qt;
  return qt;
}

// Starts the copies of query tile `qt` into `st` by the CTA's kN threads; rows past the end get
// bound 0 (no key).
template <int D, int kN, class QT>
__device__ __forceinline__ void fetch_step(QueryStep<QT>& st, const BwdArgs& a, int qt, int64_t bh, int b, int h, int tid) {
  const int L = a.s.len, row0 = qt * kTile;
  fetch<D, kTile, kN>(st.q, a.q + b * a.qs.b + h * a.qs.h, a.qs.l, row0, L, tid);
  fetch<D, kTile, kN>(st.dout, a.dout + b * a.dos.b + h * a.dos.h, a.dos.l, row0, L, tid);
  if (tid < kTile) {
    const bool valid = row0 + tid < L;
    const int64_t r = valid ? row0 + tid : 0;
    copy4_async(&st.lse[tid], a.lse2 + bh * L + r, valid);
    copy4_async(&st.delta[tid], a.delta + bh * L + r, valid);
    copy4_async(&st.bound[tid], a.bounds + int64_t(b) * L + r, valid);
  }
  async_commit();
}

// dq[r_lo][col, col + 1] += c[0], c[1] and dq[r_hi][col, col + 1] += c[2], c[3] (an mma C
// fragment; rows past `len` skipped). With `vec4` on sm_90, the lanes of a row group pair up
// (q = 2m, 2m + 1) and trade halves first, so that each adds four consecutive columns of one row
// with one 16-byte vector atomic: half the L2 requests of two 8-byte ones (the L2 ran at 78 % of
// its throughput in this kernel, Nsight Compute, round 29). Otherwise atomic_add2's 8-byte
// atomics (scalar ones before sm_90); PWM_BOUNDED_DQ_VEC4=0 asks for those, for the A/B.
template <int D>
__device__ __forceinline__ void add_dq(float* dqp, int r_lo, int r_hi, int col, int len, const float c[4], int q, bool vec4) {
#if defined(__CUDA_ARCH__) && __CUDA_ARCH__ >= 900
  if (vec4) {
    const bool even = (q & 1) == 0;
    const float give0 = even ? c[2] : c[0], give1 = even ? c[3] : c[1];
    const float got0 = __shfl_xor_sync(kFull, give0, 1), got1 = __shfl_xor_sync(kFull, give1, 1);
    const int row = even ? r_lo : r_hi, col0 = even ? col : col - 2;
    const float4 v = even ? make_float4(c[0], c[1], got0, got1) : make_float4(got0, got1, c[2], c[3]);
    if (row < len) atomicAdd(reinterpret_cast<float4*>(dqp + int64_t(row) * D + col0), v);
    return;
  }
#endif
  if (r_lo < len) atomic_add2(dqp + int64_t(r_lo) * D + col, c[0], c[1]);
  if (r_hi < len) atomic_add2(dqp + int64_t(r_hi) * D + col, c[2], c[3]);
}

// kKeys keys a CTA, 16 a warp: 128 by default, 64 with PWM_BOUNDED_WIDE_BWD=0. 128: each query
// step's Q and dO copies and its dQ atomics serve twice the keys (both bound the 64-key kernel
// by L2 traffic, Nsight Compute, round 29), at one CTA of 8 warps an SM (246 registers, no
// spills); 1.8 ms faster a fine-tuning step on an H100 (round 30). 64: three CTAs an SM at Dh
// 64 (registers capped at 168, some spilled), 12 warps.
template <int kKeys>
constexpr int bwd_threads() { return kKeys * 2; }

// kWgmma (sm_90a, Dh 64, 128 keys, paired): Sᵀ and dPᵀ by the warpgroups' wgmma straight from
// the swizzled tiles, each warpgroup 64 keys x the step's 64 queries; the other products stay
// mma.sync, reading the same tiles.
// kWgmmaRs (with kWgmma): dV += Pᵀ dO and dK += dSᵀ Q through wgmma too, Pᵀ and dSᵀ from
// registers, dO and Q read down their rows.
template <int D, bool kLdsm, int kKeys, bool kPaired, bool kHoldKV, bool kWgmma, bool kWgmmaRs>
__global__ void __launch_bounds__(bwd_threads<kKeys>(), kKeys == kTile ? 3 : 1) bounded_backward_kernel(BwdArgs a) {
  static_assert(kWgmma || !kWgmmaRs, "the register-A products come with the wgmma kernel");
  static_assert(!kWgmma || (D == 64 && kKeys == 2 * kTile && kPaired && !kHoldKV && kLdsm), "the wgmma kernel's shape");
  constexpr int kN = kTile / 8;  // C tiles across the 64 queries of a step
  constexpr int kDn = D / 8;
  constexpr int kThreadsB = bwd_threads<kKeys>();
  // dQ of a step (64 queries x Dh over the CTA's keys) is split over the warps: 16 query rows
  // and Dh / kSplit columns each.
  constexpr int kSplit = kKeys / kTile;
  constexpr int kDqN = kDn / kSplit;
  // The swizzled tiles start on 1024-byte boundaries: the dynamic shared memory is declared so,
  // and a CTA that found it otherwise would stop rather than compute garbage.
  // (Two names for the one dynamic block: a declaration's alignment is the symbol's.)
  extern __shared__ __align__(16) unsigned char smem[];
  extern __shared__ __align__(1024) unsigned char smem_1024[];
  using Shared = BwdShared<D, kKeys, kWgmma>;
  Shared& sm = *reinterpret_cast<Shared*>(kWgmma ? smem_1024 : smem);
  if constexpr (kWgmma) {
    if (wgmma::shared_addr(smem_1024) % 1024 != 0) __trap();
  }
  const int L = a.s.len, H = a.s.heads;
  // Key tiles in blockIdx.y, the first first (they meet the most query tiles), with the heads in
  // x: the costliest CTAs of a sample launch before the cheaper ones of any head, which shortens
  // the tail, and the CTAs in flight share the Q and dO of one sample's heads in L2.
  const int key0 = blockIdx.y * kKeys;
  const int h = blockIdx.x, b = blockIdx.z;
  const int tid = threadIdx.x, warp = tid / 32, lane = tid % 32, g = lane / 4, q = lane % 4;
  const int64_t bh = int64_t(b) * H + h;
  const int q_tiles = (L + kTile - 1) / kTile;
  const int32_t* block_max = a.block_max + int64_t(b) * q_tiles;
  const int32_t* block_min = a.block_min + int64_t(b) * q_tiles;
  fetch<D, kKeys, kThreadsB>(sm.k, a.k + b * a.ks.b + h * a.ks.h, a.ks.l, key0, L, tid);
  fetch<D, kKeys, kThreadsB>(sm.v, a.v + b * a.vs.b + h * a.vs.h, a.vs.l, key0, L, tid);
  int qt = next_query_tile(block_max, 0, q_tiles, key0);
  if (qt < q_tiles) fetch_step<D, kThreadsB>(sm.step[0], a, qt, bh, b, h, tid);
  else async_commit();
  async_wait_all();
  if constexpr (kWgmma) wgmma::shared_writes_to_async_proxy();
  __syncthreads();
  // This warp's 16 keys: the A operand of Sᵀ = K Qᵀ and dPᵀ = V dOᵀ. kHoldKV holds their
  // fragments for the whole CTA (32 registers: the paired 128-key kernel runs one CTA an SM at
  // 216 without them, so they cost no occupancy, and each step's products start without
  // waiting on shared memory); else they are read at each use (the 64-key kernel runs three
  // CTAs an SM at 168 registers).
  const int n0 = warp * 16;
  constexpr int kDk = D / 16;
  uint32_t kf[kHoldKV ? kDk : 1][4], vf[kHoldKV ? kDk : 1][4];
  if constexpr (kHoldKV) {
#pragma unroll
    for (int kk = 0; kk < kDk; ++kk) {
      a_rows<kLdsm>(kf[kk], sm.k, n0, kk * 16, lane);
      a_rows<kLdsm>(vf[kk], sm.v, n0, kk * 16, lane);
    }
  }
  // This warp's share of dQ: query rows m0 .. m0 + 15, columns d0 .. d0 + Dh / kSplit - 1.
  const int m0 = kSplit == 1 ? warp * 16 : (warp % (kTile / 16)) * 16;
  const int d0 = kSplit == 1 ? 0 : (warp / (kTile / 16)) * (D / kSplit);
  float dk[kDn][4], dv[kDn][4];
  zero<kDn>(dk);
  zero<kDn>(dv);
  const int key_lo = key0 + n0 + g, key_hi = key_lo + 8;
  const float sl2 = a.s.scale_log2;
  float* dqp = a.dq_accum + bh * L * D;
  // The barrier that ends a step (PWM_BOUNDED_ONE_BARRIER=0 restores it): without it, the next
  // step's copies are awaited before dQ's barrier, which then also publishes them.
  const bool end_barrier = !a.s.one_barrier;
  for (int cur = 0; qt < q_tiles; cur ^= 1) {
    const int next = next_query_tile(block_max, qt + 1, q_tiles, key0);
    // Into the buffer the previous step read: every warp passed the barrier at that step's end.
    if (next < q_tiles) fetch_step<D, kThreadsB>(sm.step[cur ^ 1], a, next, bh, b, h, tid);
    const auto& st = sm.step[cur];
    Tile<kKeys, kTile>& sds = sm.ds[end_barrier ? 0 : cur];
    const int row0 = qt * kTile;
    // A warp whose 16 keys no row of the step reaches (near the diagonal of a 128-key CTA) has
    // P = 0 there: nothing to add to dK or dV, and zeros for dQ's product (warp-uniform; with
    // wgmma, warpgroup-uniform: its four warps issue the products together).
    const int skip_key = kWgmma ? key0 + (warp / 4) * 64 : key0 + n0;
    if (skip_key >= block_max[qt]) {
#pragma unroll
      for (int j = 0; j < kN; ++j) {
        *reinterpret_cast<uint32_t*>(&sds.v[n0 + g][j * 8 + 2 * q]) = 0u;
        *reinterpret_cast<uint32_t*>(&sds.v[n0 + g + 8][j * 8 + 2 * q]) = 0u;
      }
    } else {
      // Pᵀ (this warp's 16 keys x the 64 queries), recomputed from the forward's log-sum-exp, and
      // dPᵀ = V dOᵀ. kPaired: the two products in one loop, then dV += Pᵀ dO and dK += dSᵀ Q in
      // another, so that each loop has two independent chains of loads and mmas (the kernel
      // runs 8 warps an SM, and its warps mostly wait on their ldmatrix results: Nsight
      // Compute, round 41); else one product after the other, dV before dPᵀ.
      float pt[kN][4], ds[kN][4];
      zero<kN>(pt);
      zero<kN>(ds);
      auto k_rows = [&](uint32_t a[4], int kk) {
        if constexpr (kHoldKV) {
          for (int i = 0; i < 4; ++i) a[i] = kf[kk][i];
        } else {
          a_rows<kLdsm>(a, sm.k, n0, kk * 16, lane);
        }
      };
      auto v_rows = [&](uint32_t a[4], int kk) {
        if constexpr (kHoldKV) {
          for (int i = 0; i < 4; ++i) a[i] = vf[kk][i];
        } else {
          a_rows<kLdsm>(a, sm.v, n0, kk * 16, lane);
        }
      };
      auto p_frag = [&](uint32_t p[4], int kk) { c_to_a(p, pt[2 * kk], pt[2 * kk + 1]); };
      auto ds_frag = [&](uint32_t p[4], int kk) { c_to_a(p, ds[2 * kk], ds[2 * kk + 1]); };
      if constexpr (kWgmma) {
        // This warpgroup's 64 keys against the step's 64 queries, over the head dim in four
        // k-steps of 16 (32 bytes further along each swizzled row).
        const uint32_t k_at = wgmma::shared_addr(sm.k.addr((warp / 4) * 64, 0)), v_at = wgmma::shared_addr(sm.v.addr((warp / 4) * 64, 0));
        const uint32_t q_at = wgmma::shared_addr(st.q.addr(0, 0)), do_at = wgmma::shared_addr(st.dout.addr(0, 0));
        wgmma::fence();
#pragma unroll
        for (int kk = 0; kk < D / 16; ++kk) {
          wgmma::mma_64x64x16(pt, wgmma::k_major_desc(k_at + 32 * kk), wgmma::k_major_desc(q_at + 32 * kk), kk > 0);
        }
#pragma unroll
        for (int kk = 0; kk < D / 16; ++kk) {
          wgmma::mma_64x64x16(ds, wgmma::k_major_desc(v_at + 32 * kk), wgmma::k_major_desc(do_at + 32 * kk), kk > 0);
        }
        wgmma::commit();
        wgmma::wait<0>();
        wgmma::hold(pt);
        wgmma::hold(ds);
      } else if constexpr (kPaired) {
        mma_two<kLdsm, true, kTile, D>(pt, k_rows, st.q, ds, v_rows, st.dout, lane);
      } else {
        mma_abt<kLdsm, kTile, D>(pt, k_rows, st.q, lane);
      }
      // Where every row of the step reaches past this warp's 16 keys (most steps, away from the
      // diagonal), no element needs its bound tested (warp-uniform).
      const bool masked = !a.s.mask_skip || block_min[qt] < key0 + n0 + 16;
#pragma unroll
      for (int j = 0; j < kN; ++j) {
#pragma unroll
        for (int e = 0; e < 2; ++e) {
          const int r = j * 8 + 2 * q + e;
          const float lse = st.lse[r];
          const float p_lo = exp2_fast(pt[j][e] * sl2 - lse), p_hi = exp2_fast(pt[j][2 + e] * sl2 - lse);
          if (masked) {
            const int bound = st.bound[r];
            pt[j][e] = key_lo < bound ? p_lo : 0.f;
            pt[j][2 + e] = key_hi < bound ? p_hi : 0.f;
          } else {
            pt[j][e] = p_lo;
            pt[j][2 + e] = p_hi;
          }
        }
      }
      if constexpr (!kPaired) {
        mma_ab<kLdsm, D, kTile>(dv, p_frag, st.dout, lane);
        mma_abt<kLdsm, kTile, D>(ds, v_rows, st.dout, lane);
      }
      // dSᵀ = Pᵀ (dPᵀ - delta), in place.
#pragma unroll
      for (int j = 0; j < kN; ++j) {
#pragma unroll
        for (int e = 0; e < 2; ++e) {
          const float dl = st.delta[j * 8 + 2 * q + e];
          ds[j][e] = pt[j][e] * (ds[j][e] - dl);
          ds[j][2 + e] = pt[j][2 + e] * (ds[j][2 + e] - dl);
        }
      }
      // dK += dSᵀ Q (scaled at the end), and dSᵀ to shared memory for dQ.
      if constexpr (kWgmmaRs) {
        // Over the step's 64 queries in four k-steps of 16 rows of dO and Q; waited for at the
        // step's end, so they run beside the dSᵀ stores and dQ's mma.sync.
        const uint32_t q_at = wgmma::shared_addr(st.q.addr(0, 0)), do_at = wgmma::shared_addr(st.dout.addr(0, 0));
        uint32_t pa[kN / 2][4], sa[kN / 2][4];
#pragma unroll
        for (int kk = 0; kk < kN / 2; ++kk) {
          p_frag(pa[kk], kk);
          ds_frag(sa[kk], kk);
        }
        wgmma::fence();
#pragma unroll
        for (int kk = 0; kk < kN / 2; ++kk) wgmma::mma_64x64x16_rs(dv, pa[kk], wgmma::mn_major_desc(do_at + 2048 * kk));
#pragma unroll
        for (int kk = 0; kk < kN / 2; ++kk) wgmma::mma_64x64x16_rs(dk, sa[kk], wgmma::mn_major_desc(q_at + 2048 * kk));
        wgmma::commit();
      } else if constexpr (kPaired) {
        mma_two<kLdsm, false, D, kTile>(dv, p_frag, st.dout, dk, ds_frag, st.q, lane);
      } else {
        mma_ab<kLdsm, D, kTile>(dk, ds_frag, st.q, lane);
      }
#pragma unroll
      for (int j = 0; j < kN; ++j) {
        *reinterpret_cast<uint32_t*>(&sds.v[n0 + g][j * 8 + 2 * q]) = pack_f(ds[j][0], ds[j][1]);
        *reinterpret_cast<uint32_t*>(&sds.v[n0 + g + 8][j * 8 + 2 * q]) = pack_f(ds[j][2], ds[j][3]);
      }
    }
    // With one barrier a step, it publishes dSᵀ and the next step's copies, and says that no
    // warp reads this step's Q and dO any more (dQ reads dSᵀ and K only): the step after next
    // may copy into them, and the next step writes the other dSᵀ. A warp cannot write this
    // dSᵀ again before every warp has passed the next step's barrier, after its dQ here.
    if (!end_barrier) {
      async_wait_all();
      if constexpr (kWgmma) wgmma::shared_writes_to_async_proxy();
    }
    __syncthreads();
    // dQ (this warp's 16 query rows x its Dh / kSplit columns) += dS K over the CTA's keys:
    // A(m = query, k = key) = dSᵀ[key][query], B(k = key, n = d) = K[key][d0 + d].
    float dq[kDqN][4];
    zero<kDqN>(dq);
    mma_ab<kLdsm, D / kSplit, kKeys>(dq, [&](uint32_t p[4], int kk) { a_cols<kLdsm>(p, sds, m0, kk * 16, lane); }, sm.k, lane, d0);
    const int r_lo = row0 + m0 + g, r_hi = r_lo + 8;
#pragma unroll
    for (int j = 0; j < kDqN; ++j) add_dq<D>(dqp, r_lo, r_hi, d0 + j * 8 + 2 * q, L, dq[j], q, a.s.vec4_dq);
    if constexpr (kWgmmaRs) {
      // dV and dK of this step are done (and its Q and dO no longer read) before the next
      // step's copies may overwrite them or its products add to them.
      wgmma::wait<0>();
      wgmma::hold(dv);
      wgmma::hold(dk);
    }
    if (end_barrier) {
      // The next step's copies have landed, and no warp reads this step's buffers or dSᵀ any more.
      async_wait_all();
      if constexpr (kWgmma) wgmma::shared_writes_to_async_proxy();
      __syncthreads();
    }
    qt = next;
  }
  const float scale = a.s.scale;
  bf16* dkp = a.dk + b * a.dks.b + h * a.dks.h;
  bf16* dvp = a.dv + b * a.dvs.b + h * a.dvs.h;
#pragma unroll
  for (int j = 0; j < kDn; ++j) {
    const int col = j * 8 + 2 * q;
    if (key_lo < L) {
      *reinterpret_cast<uint32_t*>(dkp + key_lo * a.dks.l + col) = pack_f(dk[j][0] * scale, dk[j][1] * scale);
      *reinterpret_cast<uint32_t*>(dvp + key_lo * a.dvs.l + col) = pack_f(dv[j][0], dv[j][1]);
    }
    if (key_hi < L) {
      *reinterpret_cast<uint32_t*>(dkp + key_hi * a.dks.l + col) = pack_f(dk[j][2] * scale, dk[j][3] * scale);
      *reinterpret_cast<uint32_t*>(dvp + key_hi * a.dvs.l + col) = pack_f(dv[j][2], dv[j][3]);
    }
  }
}

// The backward's prologue and epilogue, element-wise, kVecRowThreads threads a block.
constexpr int kVecRowThreads = 256;

struct PrepareArgs {
  const bf16 *dout, *out;
  BhlStrides dos, os;
  float *delta, *dq_accum;
  int heads, len;
  uint32_t rows;  // B * H * L
};

// delta = rowsum(dO * O) and the row's dQ accumulator zeroed: D / 8 lanes a row, eight values
// a lane in one 16-byte load of each operand, the row's sum over its lanes by shuffles. Rows past
// the end compute on the last row (the shuffles need every lane) and store nothing.
template <int D>
__global__ void __launch_bounds__(kVecRowThreads) bounded_prepare_kernel(PrepareArgs a) {
  constexpr int kLanes = D / 8, kRows = kVecRowThreads / kLanes;
  const int c0 = (threadIdx.x % kLanes) * 8;
  const uint32_t want = blockIdx.x * kRows + threadIdx.x / kLanes;
  const bool valid = want < a.rows;
  const uint32_t r = valid ? want : a.rows - 1;
  const uint32_t bh = r / uint32_t(a.len), l = r - bh * uint32_t(a.len), b = bh / uint32_t(a.heads), h = bh - b * uint32_t(a.heads);
  const uint4 dov = *reinterpret_cast<const uint4*>(a.dout + b * a.dos.b + h * a.dos.h + l * a.dos.l + c0);
  const uint4 ov = *reinterpret_cast<const uint4*>(a.out + b * a.os.b + h * a.os.h + l * a.os.l + c0);
  const __nv_bfloat162* dp = reinterpret_cast<const __nv_bfloat162*>(&dov);
  const __nv_bfloat162* op = reinterpret_cast<const __nv_bfloat162*>(&ov);
  float acc = 0.f;
#pragma unroll
  for (int i = 0; i < 4; ++i) {
    const float2 d2 = __bfloat1622float2(dp[i]), o2 = __bfloat1622float2(op[i]);
    acc = fmaf(d2.x, o2.x, acc);
    acc = fmaf(d2.y, o2.y, acc);
  }
#pragma unroll
  for (int o = kLanes / 2; o > 0; o /= 2) acc += __shfl_xor_sync(kFull, acc, o);
  if (!valid) return;
  if (c0 == 0) a.delta[r] = acc;
  float4* dq = reinterpret_cast<float4*>(a.dq_accum + int64_t(r) * D + c0);
  dq[0] = make_float4(0.f, 0.f, 0.f, 0.f);
  dq[1] = make_float4(0.f, 0.f, 0.f, 0.f);
}

// dq = scale * dq_accum in bf16, eight values a thread.
__global__ void __launch_bounds__(kVecRowThreads) bounded_finish_dq_kernel(const float4* __restrict__ acc, float scale,
                                                                          uint4* __restrict__ dq, int64_t groups) {
  const int64_t i = int64_t(blockIdx.x) * kVecRowThreads + threadIdx.x;
  if (i >= groups) return;
  const float4 lo = acc[2 * i], hi = acc[2 * i + 1];
  dq[i] = make_uint4(pack_f(lo.x * scale, lo.y * scale), pack_f(lo.z * scale, lo.w * scale),
                     pack_f(hi.x * scale, hi.y * scale), pack_f(hi.z * scale, hi.w * scale));
}

// Whether the current device is compute capability 9.0 (H100, H200), whose code this build
// compiles for sm_90a, the target with wgmma. Cached per device: a driver query.
bool on_sm90() {
  static std::atomic<int> cached[64];  // 0 unknown, 1 no, 2 yes
  int device = 0;
  if (cudaGetDevice(&device) != cudaSuccess || device < 0 || device >= 64) {
    cudaGetLastError();
    return false;
  }
  int known = cached[device].load(std::memory_order_relaxed);
  if (known == 0) {
    int major = 0, minor = 0;
    const bool ok = cudaDeviceGetAttribute(&major, cudaDevAttrComputeCapabilityMajor, device) == cudaSuccess &&
                    cudaDeviceGetAttribute(&minor, cudaDevAttrComputeCapabilityMinor, device) == cudaSuccess;
    if (!ok) cudaGetLastError();
    known = ok && major == 9 && minor == 0 ? 2 : 1;
    cached[device].store(known, std::memory_order_relaxed);
  }
  return known == 2;
}

const char* launched() {
  const cudaError_t e = cudaGetLastError();
  return e == cudaSuccess ? nullptr : cudaGetErrorString(e);
}

// Launches `kernel` with `bytes` of dynamic shared memory, asking for the largest shared-memory
// carve-out (the kernels run several CTAs an SM on shared memory) and, over 48 KB, opting in
// (per device: cheap enough to repeat at every launch).
template <class Args>
const char* launch(void (*kernel)(Args), dim3 grid, int threads, int bytes, cudaStream_t stream, const Args& a) {
  cudaError_t e = cudaFuncSetAttribute(kernel, cudaFuncAttributePreferredSharedMemoryCarveout, cudaSharedmemCarveoutMaxShared);
  if (e == cudaSuccess && bytes > 0) e = cudaFuncSetAttribute(kernel, cudaFuncAttributeMaxDynamicSharedMemorySize, bytes);
  if (e != cudaSuccess) return cudaGetErrorString(e);
  kernel<<<grid, threads, bytes, stream>>>(a);
  return launched();
}

// Calls `f(D, kLdsm, kWide)`, each a compile-time constant (std::integral_constant), for the
// shape's head dim, its fragment loads and `wide` (the 128-row or 128-key CTAs): the kernel
// variant a launch takes.
template <class F>
const char* with_variant(const BoundedShape& s, bool wide, F&& f) {
  auto with_dim = [&](auto d) -> const char* {
    if (s.ldmatrix) return wide ? f(d, std::true_type{}, std::true_type{}) : f(d, std::true_type{}, std::false_type{});
    return wide ? f(d, std::false_type{}, std::true_type{}) : f(d, std::false_type{}, std::false_type{});
  };
  switch (s.head_dim) {
    case 32: return with_dim(std::integral_constant<int, 32>{});
    case 64: return with_dim(std::integral_constant<int, 64>{});
    default: return "bounded attention takes head dims 32 and 64";
  }
}

}  // namespace

const char* bounded_attention_forward(const BoundedShape& s, const void* q, BhlStrides qs, const void* k, BhlStrides ks,
                                      const void* v, BhlStrides vs, const int32_t* bounds, void* out, float* lse2,
                                      void* stream) {
  if (s.batch == 0 || s.heads == 0 || s.len == 0) return nullptr;
  FwdArgs a{s, static_cast<const bf16*>(q), static_cast<const bf16*>(k), static_cast<const bf16*>(v), qs, ks, vs,
            bounds, static_cast<bf16*>(out), lse2};
  return with_variant(s, s.wide_forward, [&](auto d, auto ldsm, auto wide) {
    constexpr int D = decltype(d)::value, kRows = decltype(wide)::value ? 2 * kTile : kTile;
    constexpr bool kLdsm = decltype(ldsm)::value;
    auto go = [&](auto mt) {
      constexpr int kMt = decltype(mt)::value;
      const dim3 grid(s.heads, (s.len + kRows - 1) / kRows, s.batch);
      return launch(bounded_forward_kernel<D, kLdsm, kRows, kMt>, grid, fwd_threads<kRows, kMt>(),
                    int(sizeof(FwdShared<D, kRows>)), static_cast<cudaStream_t>(stream), a);
    };
    // 32-row warps take ldmatrix's fragments and the 128-row CTA (four warps); else 16 rows.
    if constexpr (kLdsm && kRows == 2 * kTile) {
      if (s.forward_rows32) return go(std::integral_constant<int, 2>{});
    }
    return go(std::integral_constant<int, 1>{});
  });
}

const char* bounded_attention_prepare(const BoundedShape& s, const void* dout, BhlStrides dos, const void* out,
                                      BhlStrides os, float* delta, float* dq_accum, void* stream) {
  const int64_t rows = int64_t(s.batch) * s.heads * s.len;
  if (rows == 0) return nullptr;
  if (rows >= (int64_t(1) << 31)) return "bounded attention: too many rows for one launch";
  const PrepareArgs a{static_cast<const bf16*>(dout), static_cast<const bf16*>(out), dos, os, delta, dq_accum,
                      s.heads, s.len, uint32_t(rows)};
  auto st = static_cast<cudaStream_t>(stream);
  auto run = [&](auto kernel, int lanes) {
    const int64_t per_block = kVecRowThreads / lanes;
    kernel<<<unsigned((rows + per_block - 1) / per_block), kVecRowThreads, 0, st>>>(a);
    return launched();
  };
  switch (s.head_dim) {
    case 32: return run(bounded_prepare_kernel<32>, 4);
    case 64: return run(bounded_prepare_kernel<64>, 8);
    default: return "bounded attention takes head dims 32 and 64";
  }
}

const char* bounded_attention_finish_dq(const BoundedShape& s, const float* dq_accum, void* dq, void* stream) {
  const int64_t groups = int64_t(s.batch) * s.heads * s.len * s.head_dim / 8;
  if (groups == 0) return nullptr;
  const int64_t blocks = (groups + kVecRowThreads - 1) / kVecRowThreads;
  bounded_finish_dq_kernel<<<unsigned(blocks), kVecRowThreads, 0, static_cast<cudaStream_t>(stream)>>>(
      reinterpret_cast<const float4*>(dq_accum), s.scale, static_cast<uint4*>(dq), groups);
  return launched();
}

const char* bounded_attention_backward(const BoundedShape& s, const void* q, BhlStrides qs, const void* k,
                                       BhlStrides ks, const void* v, BhlStrides vs, const void* dout, BhlStrides dos,
                                       const int32_t* bounds, const int32_t* block_max, const int32_t* block_min, const float* lse2,
                                       const float* delta, float* dq_accum, void* dk, BhlStrides dks, void* dv,
                                       BhlStrides dvs, void* stream) {
  if (s.batch == 0 || s.heads == 0 || s.len == 0) return nullptr;
  BwdArgs a{s, static_cast<const bf16*>(q), static_cast<const bf16*>(k), static_cast<const bf16*>(v),
            static_cast<const bf16*>(dout), qs, ks, vs, dos, bounds, block_max, block_min, lse2, delta, dq_accum,
            static_cast<bf16*>(dk), static_cast<bf16*>(dv), dks, dvs};
  return with_variant(s, s.wide_backward, [&](auto d, auto ldsm, auto wide) {
    constexpr int D = decltype(d)::value, kKeys = decltype(wide)::value ? 2 * kTile : kTile;
    constexpr bool kLdsm = decltype(ldsm)::value;
    auto go = [&](auto paired, auto hold, auto wg, auto rs) {
      using Shared = BwdShared<D, kKeys, decltype(wg)::value>;
      const dim3 grid(s.heads, (s.len + kKeys - 1) / kKeys, s.batch);
      return launch(bounded_backward_kernel<D, kLdsm, kKeys, decltype(paired)::value, decltype(hold)::value, decltype(wg)::value,
                                            decltype(rs)::value>,
                    grid, bwd_threads<kKeys>(), int(sizeof(Shared)), static_cast<cudaStream_t>(stream), a);
    };
    using no = std::false_type;
    using yes = std::true_type;
    // The wgmma kernel, the paired products and the held K and V fragments on the default path
    // (ldmatrix, 128 keys) only; wgmma at Dh 64 on sm_90 (the build's sm_90a code).
    if constexpr (kLdsm && kKeys == 2 * kTile) {
      if constexpr (D == 64) {
        if (s.wgmma && s.paired_products && on_sm90()) return s.wgmma_rs ? go(yes{}, no{}, yes{}, yes{}) : go(yes{}, no{}, yes{}, no{});
      }
      if (s.paired_products && s.hold_kv) return go(yes{}, yes{}, no{}, no{});
      if (s.paired_products) return go(yes{}, no{}, no{}, no{});
    }
    return go(no{}, no{}, no{}, no{});
  });
}

}  // namespace pwm_fused
