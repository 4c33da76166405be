// The bounded attention's forward kernel, included by csrc/bounded_attention.cu inside its
// anonymous namespace (after the tile helpers, before the launchers): not a header of its own.
// docs/ATTENTION.md has the method and the measurements.
#pragma once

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
// query tile, two K and V tiles (the current one and the next, in flight), the rows' bounds and
// the largest bound of the CTA and of each 64-row warpgroup. kSwizzled (the wgmma kernel): the
// tiles in wgmma's swizzled rows.
template <int D, int kRows, bool kSwizzled = false>
struct FwdShared {
  std::conditional_t<kSwizzled, SwizzledTile<kRows>, Tile<kRows, D>> q;
  std::conditional_t<kSwizzled, SwizzledTile<kTile>, KTile<D>> k[2], v[2];
  int bound[kRows];
  int max_bound;
  int group_max[(kRows + 63) / 64];
};

// The online softmax state of one 16-row tile: the thread's rows g ("lo") and g + 8 ("hi").
struct RowPair {
  int bound_lo, bound_hi;
  float m_lo = -INFINITY, m_hi = -INFINITY, l_lo = 0.f, l_hi = 0.f;
};

// Masks the scores past each row's bound and turns them into probabilities (in place) for one
// 16-row tile and a 64-key step at key0, updating the rows' running maxima and sums; returns the
// factors (rows lo, hi) by which the output accumulated so far must be rescaled (`rescale`).
template <int kN>
__device__ __forceinline__ float2 softmax_scores(float s[kN][4], RowPair& r, int key0, bool masked, float sl2, int q) {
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
  for (int j = 0; j < kN; ++j) {
    s[j][0] = exp2_fast(fmaf(s[j][0], sl2, -ms_lo));
    s[j][1] = exp2_fast(fmaf(s[j][1], sl2, -ms_lo));
    s[j][2] = exp2_fast(fmaf(s[j][2], sl2, -ms_hi));
    s[j][3] = exp2_fast(fmaf(s[j][3], sl2, -ms_hi));
    r.l_lo += s[j][0] + s[j][1];
    r.l_hi += s[j][2] + s[j][3];
  }
  return make_float2(alpha_lo, alpha_hi);
}

// The output's rows lo and hi times alpha's two factors.
template <int kDn>
__device__ __forceinline__ void rescale(float o[kDn][4], float2 alpha) {
#pragma unroll
  for (int j = 0; j < kDn; ++j) {
    o[j][0] *= alpha.x;
    o[j][1] *= alpha.x;
    o[j][2] *= alpha.y;
    o[j][3] *= alpha.y;
  }
}

// One step of the online softmax: the scores' part, then the output's rescale.
template <int kN, int kDn>
__device__ __forceinline__ void online_softmax(float s[kN][4], float o[kDn][4], RowPair& r, int key0, bool masked, float sl2, int q) {
  rescale<kDn>(o, softmax_scores<kN>(s, r, key0, masked, sl2, q));
}

// The wgmma forward's two products, issued (asynchronous: the caller commits and waits).
// S = Q Kᵀ: the warpgroup's 64 rows of Q against a tile's 64 keys over the head dim in four
// k-steps of 16 (32 bytes further along each swizzled row).
__device__ __forceinline__ void issue_scores(float (&s)[8][4], uint32_t q_at, uint32_t k_at) {
#pragma unroll
  for (int kk = 0; kk < 4; ++kk) wgmma::mma_64x64x16(s, wgmma::k_major_desc(q_at + 32 * kk), wgmma::k_major_desc(k_at + 32 * kk), kk > 0);
}
// The probabilities of a step's 64 keys (the scores' C tiles after the softmax) as the A
// fragments of O += P V, 16 keys each.
__device__ __forceinline__ void to_a_fragments(uint32_t (&pa)[4][4], const float (&s)[8][4]) {
#pragma unroll
  for (int kk = 0; kk < 4; ++kk) c_to_a(pa[kk], s[2 * kk], s[2 * kk + 1]);
}
// O += P V: P from registers (`pa`, mma.sync's A fragments), V read down its rows, 16 keys a step.
__device__ __forceinline__ void issue_values(float (&o)[8][4], const uint32_t (&pa)[4][4], uint32_t v_at) {
#pragma unroll
  for (int kk = 0; kk < 4; ++kk) wgmma::mma_64x64x16_rs(o, pa[kk], wgmma::mn_major_desc(v_at + 2048 * kk));
}

// kWgmma (sm_90a, Dh 64, 128 rows of 16-row warps): S = Q Kᵀ and O += P V through the warpgroups'
// wgmma, each warpgroup 64 rows: Q and K read as K-major tiles, P from registers, V down its rows
// (the backward's products, csrc/wgmma.cuh); a warpgroup skips a key tile only as a whole.
// kOverlap (with kWgmma): the next tile's scores are issued with this tile's O += P V, and their
// softmax runs while the tensor cores work on P V (FlashAttention-3's intra-warpgroup overlap).
template <int D, bool kLdsm, int kRows, int kMt, bool kWgmma, bool kOverlap>
__global__ void __launch_bounds__(fwd_threads<kRows, kMt>(), fwd_min_blocks<kRows, kMt>()) bounded_forward_kernel(FwdArgs a) {
  static_assert(!kWgmma || (D == 64 && kRows == 2 * kTile && kMt == 1 && kLdsm), "the wgmma kernel's shape");
  static_assert(kWgmma || !kOverlap, "the overlap is the wgmma kernel's");
  constexpr int kFwdThreads = fwd_threads<kRows, kMt>();
  constexpr int kN = kTile / 8;   // C tiles across the keys of a step
  constexpr int kDn = D / 8;      // C tiles across the head dim
  constexpr int kDk = D / 16;     // k-steps over the head dim
  auto& sm = dynamic_shared<FwdShared<D, kRows, kWgmma>, kWgmma>();
  auto* sK = sm.k;
  auto* sV = sm.v;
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
  // The overlapped loop issues the scores one tile ahead: key tile 1 comes in with tile 0.
  if (kOverlap && kTile < L) fetch<D, kTile, kFwdThreads>(sK[1], kp, a.ks.l, kTile, L, tid);
  async_commit();
  if (tid == 0) {
    sm.max_bound = 1;
    for (int w = 0; w < (kRows + 63) / 64; ++w) sm.group_max[w] = 1;
  }
  __syncthreads();
  for (int i = tid; i < kRows; i += kFwdThreads) {
    // Rows past the end see key 0 only; they are never written.
    int bound = 1;
    if (i < rows) bound = min(max(a.bounds[int64_t(b) * L + row0 + i], 1), L);
    sm.bound[i] = bound;
    atomicMax(&sm.max_bound, bound);
    atomicMax(&sm.group_max[i / 64], bound);
  }
  async_wait_all();
  if constexpr (kWgmma) wgmma::shared_writes_to_async_proxy();
  __syncthreads();
  const int m0 = warp * 16 * kMt;
  // The A fragments of Q (mma.sync; the wgmma kernel reads Q from shared memory).
  uint32_t qf[kMt][kWgmma ? 1 : kDk][4];
  RowPair rp[kMt];
  // This warp's widest and narrowest bound (warp-uniform): it skips the key tiles past all of
  // its rows (a 128-row tile's first warps end well before its last ones), and masks only the
  // tiles that cross one of its rows' bounds.
  int warp_max = 1, warp_min = INT_MAX;
#pragma unroll
  for (int t = 0; t < kMt; ++t) {
    if constexpr (!kWgmma) {
#pragma unroll
      for (int kk = 0; kk < kDk; ++kk) a_rows<kLdsm>(qf[t][kk], sm.q, m0 + 16 * t, kk * 16, lane);
    }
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
  // The key tiles past every row of this warp (mma.sync) or of its warpgroup (wgmma) are skipped.
  const int skip_from = kWgmma ? sm.group_max[warp / 4] : warp_max;
  float o[kMt][kDn][4];
#pragma unroll
  for (int t = 0; t < kMt; ++t) zero<kDn>(o[t]);
  const float sl2 = a.s.scale_log2;
  if constexpr (kOverlap) {
    // This warpgroup's key tiles (a prefix of the CTA's). Step kt computes O += P_kt V_kt with
    // S_kt+1 = Q K_kt+1ᵀ issued just before it, so the softmax of S_kt+1 runs beside P_kt V_kt;
    // O's rescale waits for the product. Each step's barrier publishes K_kt+1 and V_kt (copied in
    // during the step before) and says that K_kt's and V_kt-1's buffers are free (S_kt and
    // P_kt-1 V_kt-1 are done): the step copies K_kt+2 and V_kt+1 into them.
    const int tiles = min(key_tiles, (skip_from + kTile - 1) / kTile);
    const uint32_t q_at = wgmma::shared_addr(sm.q.addr((warp / 4) * 64, 0));
    uint32_t pa[kN / 2][4];
    {
      float s[kN][4];
      wgmma::fence();
      issue_scores(s, q_at, wgmma::shared_addr(sK[0].addr(0, 0)));
      wgmma::commit();
      wgmma::wait<0>();
      wgmma::hold(s);
      online_softmax<kN, kDn>(s, o[0], rp[0], 0, kTile > warp_min, sl2, q);
      to_a_fragments(pa, s);
    }
    for (int kt = 0; kt < key_tiles; ++kt) {
      // (At kt = 0 the barrier says that both warpgroups' S_0 has read K_0's buffer.)
      async_wait_all();
      wgmma::shared_writes_to_async_proxy();
      __syncthreads();
      if (kt + 2 < key_tiles) fetch<D, kTile, kFwdThreads>(sK[kt & 1], kp, a.ks.l, (kt + 2) * kTile, L, tid);
      if (kt + 1 < key_tiles) fetch<D, kTile, kFwdThreads>(sV[(kt + 1) & 1], vp, a.vs.l, (kt + 1) * kTile, L, tid);
      async_commit();
      if (kt >= tiles) continue;
      // The scores are issued even after the warpgroup's last tile (from a buffer whatever it
      // holds, and never read): ptxas serializes every wgmma of the kernel when one is issued
      // or awaited on a path it cannot prove warpgroup-uniform (C7520), which costs far more
      // than one tile's Q Kᵀ a warpgroup.
      const bool next = kt + 1 < tiles;
      const int key1 = (kt + 1) * kTile;
      float s[kN][4];
      wgmma::fence();
      issue_scores(s, q_at, wgmma::shared_addr(sK[(kt + 1) & 1].addr(0, 0)));
      wgmma::commit();
      issue_values(o[0], pa, wgmma::shared_addr(sV[kt & 1].addr(0, 0)));
      wgmma::commit();
      wgmma::wait<1>();
      wgmma::hold(s);
      float2 alpha = make_float2(1.f, 1.f);
      if (next) alpha = softmax_scores<kN>(s, rp[0], key1, key1 + kTile > warp_min, sl2, q);
      wgmma::wait<0>();
      wgmma::hold(o[0]);
      if (next) {
        rescale<kDn>(o[0], alpha);
        to_a_fragments(pa, s);
      }
    }
  }
  for (int kt = 0; !kOverlap && kt < key_tiles; ++kt) {
    const int key0 = kt * kTile, cur = kt & 1;
    if (kt + 1 < key_tiles) {
      // The buffer the previous step read: every warp passed the barrier at that step's end.
      fetch<D, kTile, kFwdThreads>(sK[cur ^ 1], kp, a.ks.l, key0 + kTile, L, tid);
      fetch<D, kTile, kFwdThreads>(sV[cur ^ 1], vp, a.vs.l, key0 + kTile, L, tid);
      async_commit();
    }
    if (key0 < skip_from) {
      // S = Q Kᵀ (this warp's rows x the step's 64 keys).
      float s[kMt][kN][4];
#pragma unroll
      for (int t = 0; t < kMt; ++t) zero<kN>(s[t]);
      if constexpr (kWgmma) {
        wgmma::fence();
        issue_scores(s[0], wgmma::shared_addr(sm.q.addr((warp / 4) * 64, 0)), wgmma::shared_addr(sK[cur].addr(0, 0)));
        wgmma::commit();
        wgmma::wait<0>();
        wgmma::hold(s[0]);
      } else {
        mma_rows<kLdsm, true, kMt, kTile, D>(s, [&](uint32_t f[4], int t, int kk) { for (int i = 0; i < 4; ++i) f[i] = qf[t][kk][i]; },
                                             sK[cur], lane, 0);
      }
      // Masking only in the tiles that cross a bound (warp-uniform).
      const bool masked = key0 + kTile > warp_min;
#pragma unroll
      for (int t = 0; t < kMt; ++t) online_softmax<kN, kDn>(s[t], o[t], rp[t], key0, masked, sl2, q);
      // O += P V over the step's 64 keys, 16 at a time.
      if constexpr (kWgmma) {
        uint32_t pa[kN / 2][4];
        to_a_fragments(pa, s[0]);
        wgmma::fence();
        issue_values(o[0], pa, wgmma::shared_addr(sV[cur].addr(0, 0)));
        wgmma::commit();
        wgmma::wait<0>();
        wgmma::hold(o[0]);
      } else {
        mma_rows<kLdsm, false, kMt, D, kTile>(o, [&](uint32_t p[4], int t, int kk) { c_to_a(p, s[t][2 * kk], s[t][2 * kk + 1]); },
                                              sV[cur], lane, 0);
      }
    }
    // The next tile has landed, and no warp reads this one any more.
    async_wait_all();
    if constexpr (kWgmma) wgmma::shared_writes_to_async_proxy();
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
