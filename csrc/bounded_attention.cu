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
#include "multiprocessors.cuh"
#include "wgmma.cuh"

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

// The CTA's dynamic shared memory as an S. kSwizzled: the wgmma kernels' swizzled tiles start on
// 1024-byte boundaries; the block is declared so, and a CTA that found it otherwise stops rather
// than computing garbage. (Two names for the one dynamic block: a declaration's alignment is
// the symbol's.)
template <class S, bool kSwizzled>
__device__ __forceinline__ S& dynamic_shared() {
  extern __shared__ __align__(16) unsigned char smem[];
  extern __shared__ __align__(1024) unsigned char smem_1024[];
  if constexpr (kSwizzled) {
    if (wgmma::shared_addr(smem_1024) % 1024 != 0) __trap();
    return *reinterpret_cast<S*>(smem_1024);
  } else {
    return *reinterpret_cast<S*>(smem);
  }
}

#include "bounded_forward.cuh"
#include "bounded_backward.cuh"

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
// compiles for sm_90a, the target with wgmma.
bool on_sm90() {
  int device = 0;
  if (cudaGetDevice(&device) != cudaSuccess) {
    cudaGetLastError();
    return false;
  }
  return compute_capability(device) == 90;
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
    auto go = [&](auto mt, auto wg, auto overlap) {
      constexpr int kMt = decltype(mt)::value;
      constexpr bool kWg = decltype(wg)::value;
      const dim3 grid(s.heads, (s.len + kRows - 1) / kRows, s.batch);
      return launch(bounded_forward_kernel<D, kLdsm, kRows, kMt, kWg, decltype(overlap)::value>, grid, fwd_threads<kRows, kMt>(),
                    int(sizeof(FwdShared<D, kRows, kWg>)), static_cast<cudaStream_t>(stream), a);
    };
    using one = std::integral_constant<int, 1>;
    using two = std::integral_constant<int, 2>;
    if constexpr (kLdsm && kRows == 2 * kTile) {
      // On sm_90 at Dh 64 the wgmma kernel, whatever the grid (8-warp CTAs).
      if constexpr (D == 64) {
        if (s.wgmma_forward && on_sm90()) {
          return s.forward_overlap ? go(one{}, std::true_type{}, std::true_type{}) : go(one{}, std::true_type{}, std::false_type{});
        }
      }
      // Else 32-row warps, which take ldmatrix's fragments and the 128-row CTA (four warps), on a
      // grid of at least four waves of their two CTAs an SM: a 4-warp CTA takes longer than an
      // 8-warp one, and a grid of a wave or two (a plan's prefill at batch 1: 320 CTAs) waits on
      // its last CTAs (round 44: the prefill 1.7 ms slower on an H200). Else 16 rows.
      int device = 0;
      cudaGetDevice(&device);
      const int64_t ctas = int64_t(s.heads) * ((s.len + kRows - 1) / kRows) * s.batch;
      const bool waves = ctas >= int64_t(4) * 2 * multiprocessors(device);
      if (s.forward_rows32 == 2 || (s.forward_rows32 == 1 && waves)) return go(two{}, std::false_type{}, std::false_type{});
    }
    return go(one{}, std::false_type{}, std::false_type{});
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
    auto go = [&](auto paired, auto hold, auto wg, auto rs, auto dq, auto ahead) {
      using Shared = BwdShared<D, kKeys, decltype(wg)::value, bwd_steps<decltype(rs)::value>()>;
      const dim3 grid(s.heads, (s.len + kKeys - 1) / kKeys, s.batch);
      return launch(bounded_backward_kernel<D, kLdsm, kKeys, decltype(paired)::value, decltype(hold)::value, decltype(wg)::value,
                                            decltype(rs)::value, decltype(dq)::value, decltype(ahead)::value>,
                    grid, bwd_threads<kKeys>(), int(sizeof(Shared)), static_cast<cudaStream_t>(stream), a);
    };
    using no = std::false_type;
    using yes = std::true_type;
    // The wgmma kernel, the paired products and the held K and V fragments on the default path
    // (ldmatrix, 128 keys) only; wgmma at Dh 64 on sm_90 (the build's sm_90a code).
    if constexpr (kLdsm && kKeys == 2 * kTile) {
      if constexpr (D == 64) {
        if (s.wgmma && s.paired_products && on_sm90()) {
          if (!s.wgmma_rs) return go(yes{}, no{}, yes{}, no{}, no{}, no{});
          if (!s.wgmma_dq) return go(yes{}, no{}, yes{}, yes{}, no{}, no{});
          // The products ahead need one barrier a step (the kernel).
          return s.backward_ahead && s.one_barrier ? go(yes{}, no{}, yes{}, yes{}, yes{}, yes{}) : go(yes{}, no{}, yes{}, yes{}, yes{}, no{});
        }
      }
      if (s.paired_products && s.hold_kv) return go(yes{}, yes{}, no{}, no{}, no{}, no{});
      if (s.paired_products) return go(yes{}, no{}, no{}, no{}, no{}, no{});
    }
    return go(no{}, no{}, no{}, no{}, no{}, no{});
  });
}

}  // namespace pwm_fused
