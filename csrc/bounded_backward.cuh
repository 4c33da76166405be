// The bounded attention's backward kernel (FlashAttention-2's, with the sm_90 wgmma products),
// included by csrc/bounded_attention.cu inside its anonymous namespace (after the tile helpers,
// before the launchers): not a header of its own. docs/ATTENTION.md has the method and the
// measurements.
#pragma once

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
// CTA's kKeys keys of K and V, kSteps query steps (the current one and the next, in flight; with
// the wgmma products that read Q and dO asynchronously, a third: see the kernel) and dSᵀ
// (keys x queries) of two steps: a step writes one while the slower warps may still read the
// previous step's for dQ, so one barrier a step suffices.
// kSwizzled (the wgmma kernel, Dh 64): K, V, Q, dO and dSᵀ in wgmma's swizzled rows.
template <int D, int kKeys, bool kSwizzled, int kSteps = 2>
struct BwdShared {
  using KeyTile = std::conditional_t<kSwizzled, SwizzledTile<kKeys>, Tile<kKeys, D>>;
  using QueryTile = std::conditional_t<kSwizzled, SwizzledTile<kTile>, KTile<D>>;
  KeyTile k, v;
  QueryStep<QueryTile> step[kSteps];
  std::conditional_t<kSwizzled, SwizzledTile<kKeys>, Tile<kKeys, kTile>> ds[2];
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

// The query-step buffers: two (the step and the next, in flight), or three where dV and dK go
// through wgmma. Those products read the step's Q and dO asynchronously, and a warpgroup may
// still be reading them when the other one, past the step's barrier and its own wait, starts
// the copy of the step after next: that copy goes into a third buffer, which every warpgroup
// finished reading a step earlier.
template <bool kWgmmaRs>
constexpr int bwd_steps() { return kWgmmaRs ? 3 : 2; }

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
// kWgmmaDq (with kWgmmaRs): dQ = dS K as well, both operands read down the rows of the dSᵀ and K
// tiles, each warpgroup 32 of the head dim's columns over all the CTA's keys (the warps' dQ
// shares of the mma.sync path, so the atomics are the same).
// kAhead (with kWgmmaDq, one barrier a step): the next step's Sᵀ and dPᵀ are issued right after
// this step's dQ, so the tensor cores work on them during dQ's atomics and the loop's turn.
template <int D, bool kLdsm, int kKeys, bool kPaired, bool kHoldKV, bool kWgmma, bool kWgmmaRs, bool kWgmmaDq, bool kAhead>
__global__ void __launch_bounds__(bwd_threads<kKeys>(), kKeys == kTile ? 3 : 1) bounded_backward_kernel(BwdArgs a) {
  static_assert(kWgmma || !kWgmmaRs, "the register-A products come with the wgmma kernel");
  static_assert(kWgmmaRs || !kWgmmaDq, "dQ through wgmma comes with dV and dK through it");
  static_assert(!kWgmma || (D == 64 && kKeys == 2 * kTile && kPaired && !kHoldKV && kLdsm), "the wgmma kernel's shape");
  constexpr int kN = kTile / 8;  // C tiles across the 64 queries of a step
  constexpr int kDn = D / 8;
  constexpr int kThreadsB = bwd_threads<kKeys>();
  // dQ of a step (64 queries x Dh over the CTA's keys) is split over the warps: 16 query rows
  // and Dh / kSplit columns each.
  constexpr int kSplit = kKeys / kTile;
  constexpr int kDqN = kDn / kSplit;
  static_assert(kWgmmaDq || !kAhead, "the products ahead come with dQ through wgmma");
  constexpr int kSteps = bwd_steps<kWgmmaRs>();
  auto& sm = dynamic_shared<BwdShared<D, kKeys, kWgmma, kSteps>, kWgmma>();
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
  // step's copies are awaited before dQ's barrier, which then also publishes them. The products
  // ahead read the next step's tiles right after that barrier: they need it (the launcher).
  const bool end_barrier = !kAhead && !a.s.one_barrier;
  // Pᵀ and dPᵀ of a step (this warp's 16 keys x the 64 queries): with kAhead, issued by the step
  // before (the first step's here, before the loop), awaited at the top of the step's turn. The
  // products are issued whatever the step holds (a step this warpgroup skips, or past the last
  // one, from a buffer whatever it holds, never read): ptxas serializes every wgmma of a kernel
  // that issues or awaits one on a path it cannot prove warpgroup-uniform (C7520).
  float pt[kN][4], ds[kN][4];
  auto issue_scores = [&](const QueryStep<typename BwdShared<D, kKeys, kWgmma, kSteps>::QueryTile>& st) {
    const uint32_t k_at = wgmma::shared_addr(sm.k.addr((warp / 4) * 64, 0)), v_at = wgmma::shared_addr(sm.v.addr((warp / 4) * 64, 0));
    const uint32_t q_at = wgmma::shared_addr(st.q.addr(0, 0)), do_at = wgmma::shared_addr(st.dout.addr(0, 0));
#pragma unroll
    for (int kk = 0; kk < D / 16; ++kk) {
      wgmma::mma_64x64x16(pt, wgmma::k_major_desc(k_at + 32 * kk), wgmma::k_major_desc(q_at + 32 * kk), kk > 0);
    }
#pragma unroll
    for (int kk = 0; kk < D / 16; ++kk) {
      wgmma::mma_64x64x16(ds, wgmma::k_major_desc(v_at + 32 * kk), wgmma::k_major_desc(do_at + 32 * kk), kk > 0);
    }
  };
  if constexpr (kAhead) {
    wgmma::fence();
    issue_scores(sm.step[0]);
    wgmma::commit();
  }
  for (int it = 0; qt < q_tiles; ++it) {
    const int next = next_query_tile(block_max, qt + 1, q_tiles, key0);
    // Into the buffer that every warp finished reading (bwd_steps).
    if (next < q_tiles) fetch_step<D, kThreadsB>(sm.step[(it + 1) % kSteps], a, next, bh, b, h, tid);
    const auto& st = sm.step[it % kSteps];
    auto& sds = sm.ds[end_barrier ? 0 : it & 1];
    if constexpr (kAhead) {
      wgmma::wait<0>();
      wgmma::hold(pt);
      wgmma::hold(ds);
    }
    const int row0 = qt * kTile;
    // A warp whose 16 keys no row of the step reaches (near the diagonal of a 128-key CTA) has
    // P = 0 there: nothing to add to dK or dV, and zeros for dQ's product (warp-uniform; with
    // wgmma, warpgroup-uniform: its four warps issue the products together).
    const int skip_key = kWgmma ? key0 + (warp / 4) * 64 : key0 + n0;
    if (skip_key >= block_max[qt]) {
#pragma unroll
      for (int j = 0; j < kN; ++j) {
        *reinterpret_cast<uint32_t*>(sds.addr(n0 + g, j * 8 + 2 * q)) = 0u;
        *reinterpret_cast<uint32_t*>(sds.addr(n0 + g + 8, j * 8 + 2 * q)) = 0u;
      }
    } else {
      // Pᵀ (this warp's 16 keys x the 64 queries), recomputed from the forward's log-sum-exp, and
      // dPᵀ = V dOᵀ. kPaired: the two products in one loop, then dV += Pᵀ dO and dK += dSᵀ Q in
      // another, so that each loop has two independent chains of loads and mmas (the kernel
      // runs 8 warps an SM, and its warps mostly wait on their ldmatrix results: Nsight
      // Compute, round 41); else one product after the other, dV before dPᵀ.
      if constexpr (!kWgmma) {
        zero<kN>(pt);
        zero<kN>(ds);
      }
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
      if constexpr (kAhead) {
        // Issued by the step before, awaited above.
      } else if constexpr (kWgmma) {
        // This warpgroup's 64 keys against the step's 64 queries, over the head dim in four
        // k-steps of 16 (32 bytes further along each swizzled row).
        wgmma::fence();
        issue_scores(st);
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
        *reinterpret_cast<uint32_t*>(sds.addr(n0 + g, j * 8 + 2 * q)) = pack_f(ds[j][0], ds[j][1]);
        *reinterpret_cast<uint32_t*>(sds.addr(n0 + g + 8, j * 8 + 2 * q)) = pack_f(ds[j][2], ds[j][3]);
      }
    }
    // With one barrier a step, it publishes dSᵀ and the next step's copies, and says that no
    // warp reads this step's Q and dO any more (dQ reads dSᵀ and K only): the step after next
    // may copy into them, and the next step writes the other dSᵀ. A warp cannot write this
    // dSᵀ again before every warp has passed the next step's barrier, after its dQ here.
    // dSᵀ's stores reach the async proxy before the barrier for dQ's wgmma.
    if (!end_barrier) async_wait_all();
    if constexpr (kWgmma) {
      if (!end_barrier || kWgmmaDq) wgmma::shared_writes_to_async_proxy();
    }
    __syncthreads();
    // dQ (this warp's 16 query rows x its Dh / kSplit columns) += dS K over the CTA's keys:
    // A(m = query, k = key) = dSᵀ[key][query], B(k = key, n = d) = K[key][d0 + d].
    float dq[kDqN][4];
    if constexpr (kWgmmaDq) {
      static_assert(kDqN == 4, "each warpgroup's dQ is 64 x 32");
      // Over the CTA's keys, 16 rows of dSᵀ and K a k-step (2048 bytes); this warpgroup's 32
      // columns start 64 bytes into K's rows.
      const uint32_t ds_at = wgmma::shared_addr(sds.addr(0, 0)), k_at = wgmma::shared_addr(sm.k.addr(0, 0)) + 64 * (warp / 4);
      wgmma::fence();
#pragma unroll
      for (int kk = 0; kk < kKeys / 16; ++kk) {
        wgmma::mma_64x32x16_mn(dq, wgmma::mn_major_desc(ds_at + 2048 * kk), wgmma::mn_major_desc(k_at + 2048 * kk), kk > 0);
      }
      wgmma::commit();
      if constexpr (kAhead) {
        // The next step's Sᵀ and dPᵀ behind dQ (its tiles landed before this step's barrier);
        // waiting for all but them leaves them running through the atomics.
        issue_scores(sm.step[(it + 1) % kSteps]);
        wgmma::commit();
        wgmma::wait<1>();
      } else {
        wgmma::wait<0>();
      }
      wgmma::hold(dq);
    } else {
      zero<kDqN>(dq);
      mma_ab<kLdsm, D / kSplit, kKeys>(dq, [&](uint32_t p[4], int kk) { a_cols<kLdsm>(p, sds, m0, kk * 16, lane); }, sm.k, lane, d0);
    }
    const int r_lo = row0 + m0 + g, r_hi = r_lo + 8;
#pragma unroll
    for (int j = 0; j < kDqN; ++j) add_dq<D>(dqp, r_lo, r_hi, d0 + j * 8 + 2 * q, L, dq[j], q, a.s.vec4_dq);
    if constexpr (kWgmmaRs) {
      // dV and dK of this step are done before the next step's products add to them (with
      // kAhead, the wait above covered them: they were committed before dQ).
      if constexpr (!kAhead) wgmma::wait<0>();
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
  // The products issued past the last step (never read).
  if constexpr (kAhead) wgmma::wait<0>();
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
