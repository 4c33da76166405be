// Tensor-core building blocks of the attention kernels (csrc/bounded_attention.cu): bf16 tiles in
// shared memory, their `mma.sync.m16n8k16` fragments, and asynchronous global -> shared copies.
// Plain CUDA C++ with inline PTX, for sm_80 and sm_90 alike.
//
// Fragment layouts of m16n8k16 (g = lane / 4, t = lane % 4; a register holds two bf16, the lower
// column in the low half): A (16 x 16, row-major) a0 = (g, 2t..2t+1), a1 = (g+8, 2t..),
// a2 = (g, 2t+8..), a3 = (g+8, 2t+8..); B (16 x 8) b0 = (k 2t..2t+1, n g), b1 = (k 2t+8.., n g);
// C (16 x 8, fp32) c0,c1 = (g, 2t..2t+1), c2,c3 = (g+8, 2t..). Two adjacent C tiles of scores
// are therefore exactly the A fragment of the probabilities for the next product.
#pragma once

#include <cuda_bf16.h>
#include <cuda_runtime.h>

#include <cstdint>

namespace pwm_fused {
namespace mma_tiles {

using bf16 = __nv_bfloat16;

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

// A shared tile of R rows of D bf16, padded by 8 so the 8 rows of a fragment fall in distinct banks
// (a row is then 16 bytes past a multiple of 128: the rows of an `ldmatrix` hit distinct banks).
template <int R, int D>
struct Tile {
  static constexpr int kRows = R;
  static constexpr int kPitch = D + 8;
  bf16 v[R][kPitch];
  __device__ __forceinline__ const bf16* addr(int r, int c) const { return &v[r][c]; }
  __device__ __forceinline__ bf16* addr(int r, int c) { return &v[r][c]; }
};

// A tile of R rows of 64 bf16 in the layout of wgmma's 128-byte swizzle (sm_90): row r is the
// 128 bytes at r * 128, its 16-byte chunk c stored at chunk c ^ (r % 8), so the 8 rows of an
// `ldmatrix` block fall in distinct banks without padding, and the tensor cores read the tile
// straight from shared memory (csrc/wgmma.cuh). Aligned to the swizzle's 1024-byte period.
template <int R>
struct SwizzledTile {
  static constexpr int kRows = R;
  alignas(1024) bf16 v[R][64];
  __device__ __forceinline__ static int chunk_col(int r, int c) { return ((((c >> 3) ^ r) & 7) << 3) | (c & 7); }
  __device__ __forceinline__ const bf16* addr(int r, int c) const { return &v[r][chunk_col(r, c)]; }
  __device__ __forceinline__ bf16* addr(int r, int c) { return &v[r][chunk_col(r, c)]; }
};

// Four 8 x 8 blocks of a bf16 tile (Tile or SwizzledTile, addressed through its `addr`): r[i] is the block at rows
// row0 + (i & 1) * 8, columns col0 + (i >> 1) * 8 (kDownFirst), else at rows row0 + (i >> 1) * 8,
// columns col0 + (i & 1) * 8. Thread (g, q) gets, as stored, the block's (g, 2q), (g, 2q + 1);
// with kTrans, transposed, its (2q, g) in the low half and (2q + 1, g). The order is chosen so
// that r is the operand registers of the products as they are (an `mma` takes its A as four
// consecutive registers and each B as two): reordering them would cost a move per register.
// kLdsm: one `ldmatrix.x4` (rows 16-byte aligned: a pitch and col0 that are multiples of 8);
// else 32-bit (as stored) or 16-bit (transposed) shared loads, kept for the A/B of
// benches/RESULTS.md (PWM_BOUNDED_LDMATRIX=0).
template <bool kLdsm, bool kTrans, bool kDownFirst, class T>
__device__ __forceinline__ void blocks_x4(uint32_t r[4], const T& t, int row0, int col0, int lane) {
  // Block i's offset: (down, across) in units of 8.
  auto down = [](int i) { return kDownFirst ? (i & 1) : (i >> 1); };
  auto across = [](int i) { return kDownFirst ? (i >> 1) : (i & 1); };
  if constexpr (kLdsm) {
    const int i = lane >> 3;
    const bf16* p = t.addr(row0 + down(i) * 8 + (lane & 7), col0 + across(i) * 8);
    const uint32_t addr = static_cast<uint32_t>(__cvta_generic_to_shared(p));
    if constexpr (kTrans) {
      asm volatile("ldmatrix.sync.aligned.m8n8.x4.trans.shared.b16 {%0,%1,%2,%3}, [%4];\n"
                   : "=r"(r[0]), "=r"(r[1]), "=r"(r[2]), "=r"(r[3])
                   : "r"(addr));
    } else {
      asm volatile("ldmatrix.sync.aligned.m8n8.x4.shared.b16 {%0,%1,%2,%3}, [%4];\n"
                   : "=r"(r[0]), "=r"(r[1]), "=r"(r[2]), "=r"(r[3])
                   : "r"(addr));
    }
  } else {
    const int g = lane >> 2, q = lane & 3;
#pragma unroll
    for (int i = 0; i < 4; ++i) {
      const int r0 = row0 + down(i) * 8, c0 = col0 + across(i) * 8;
      if constexpr (kTrans) {
        r[i] = pack(*t.addr(r0 + 2 * q, c0 + g), *t.addr(r0 + 2 * q + 1, c0 + g));
      } else {
        r[i] = pair(t.addr(r0 + g, c0 + 2 * q));
      }
    }
  }
}

// The A fragment of rows m0 .. m0 + 15, columns k0 .. k0 + 15 of a row-major tile.
template <bool kLdsm, class T>
__device__ __forceinline__ void a_rows(uint32_t a[4], const T& t, int m0, int k0, int lane) {
  blocks_x4<kLdsm, false, true>(a, t, m0, k0, lane);
}

// The A fragment of A(m, k) = T[k0 + k][m0 + m]: a transposed tile (dSᵀ for dQ = dS K).
template <bool kLdsm, class T>
__device__ __forceinline__ void a_cols(uint32_t a[4], const T& t, int m0, int k0, int lane) {
  blocks_x4<kLdsm, true, false>(a, t, k0, m0, lane);
}

// B(k, n) = T[n][k] (the tile holds B's columns as rows: K for Q Kᵀ) for the n-blocks n0 and
// n0 + 8 over k0 .. k0 + 15: b[0], b[1] for n0 and b[2], b[3] for n0 + 8.
template <bool kLdsm, class T>
__device__ __forceinline__ void b_rows_pair(uint32_t b[4], const T& t, int n0, int k0, int lane) {
  blocks_x4<kLdsm, false, false>(b, t, n0, k0, lane);
}

// B(k, n) = T[k][n] (the tile holds B's rows: V for P V), the same n-blocks and order.
template <bool kLdsm, class T>
__device__ __forceinline__ void b_cols_pair(uint32_t b[4], const T& t, int n0, int k0, int lane) {
  blocks_x4<kLdsm, true, true>(b, t, k0, n0, lane);
}

// C(16 x 16) += A(16 x 16k) B(16k x 16): the two C tiles n0 / 8 and n0 / 8 + 1 of `c`.
__device__ __forceinline__ void mma_pair(float c0[4], float c1[4], const uint32_t a[4], const uint32_t b[4]) {
  mma(c0, a, b[0], b[1]);
  mma(c1, a, b[2], b[3]);
}

// The A fragment of 16 rows x 16 columns of probabilities held as the C tiles 2kk and 2kk + 1.
__device__ __forceinline__ void c_to_a(uint32_t a[4], const float lo[4], const float hi[4]) {
  a[0] = pack_f(lo[0], lo[1]);
  a[1] = pack_f(lo[2], lo[3]);
  a[2] = pack_f(hi[0], hi[1]);
  a[3] = pack_f(hi[2], hi[3]);
}

// 2^x by the SFU alone (`ex2.approx.ftz`): exp2f adds a rescaling around it for results below
// 2^-126, which the softmax rounds to zero anyway. -inf gives 0.
__device__ __forceinline__ float exp2_fast(float x) {
  float y;
  asm("ex2.approx.ftz.f32 %0, %1;\n" : "=f"(y) : "f"(x));
  return y;
}

template <int N>
__device__ __forceinline__ void zero(float c[N][4]) {
#pragma unroll
  for (int j = 0; j < N; ++j) c[j][0] = c[j][1] = c[j][2] = c[j][3] = 0.f;
}

// The warp-level products of the attention kernels, C (kM row tiles of 16, each as N / 8 C tiles)
// += A B over K: `a_frag(a, m, kk)` writes the A fragment of row tile m, A's columns
// kk * 16 .. kk * 16 + 15 (from registers, probabilities held as C tiles, or a shared tile). Each
// B fragment is loaded once for the kM row tiles: a warp of 32 rows reads half the shared memory
// a flop of one of 16 rows does. The loops are unrolled, so a_frag's copies cost nothing.
// - mma_abt: B = Tᵀ, T's rows 0 .. N - 1 holding B's columns (Q Kᵀ, K Qᵀ, V dOᵀ);
// - mma_ab: B = T, T's rows 0 .. K - 1 holding B's rows (P V, Pᵀ dO, dSᵀ Q, dS K).
// `n_off`: B's columns start at that column of T (a warp's share of a wider product).
template <bool kLdsm, bool kBt, int kM, int N, int K, class T, class AFrag>
__device__ __forceinline__ void mma_rows(float c[kM][N / 8][4], AFrag&& a_frag, const T& t, int lane, int n_off) {
#pragma unroll
  for (int kk = 0; kk < K / 16; ++kk) {
    uint32_t a[kM][4];
#pragma unroll
    for (int m = 0; m < kM; ++m) a_frag(a[m], m, kk);
#pragma unroll
    for (int j = 0; j < N / 8; j += 2) {
      uint32_t b[4];
      if constexpr (kBt) {
        b_rows_pair<kLdsm>(b, t, n_off + j * 8, kk * 16, lane);
      } else {
        b_cols_pair<kLdsm>(b, t, n_off + j * 8, kk * 16, lane);
      }
#pragma unroll
      for (int m = 0; m < kM; ++m) mma_pair(c[m][j], c[m][j + 1], a[m], b);
    }
  }
}
// One row tile of 16: `a_frag(a, kk)`.
template <bool kLdsm, bool kBt, int N, int K, class T, class AFrag>
__device__ __forceinline__ void mma_product(float c[N / 8][4], AFrag&& a_frag, const T& t, int lane, int n_off) {
  mma_rows<kLdsm, kBt, 1, N, K>(reinterpret_cast<float(*)[N / 8][4]>(c), [&](uint32_t a[4], int, int kk) { a_frag(a, kk); },
                                t, lane, n_off);
}
template <bool kLdsm, int N, int K, class T, class AFrag>
__device__ __forceinline__ void mma_abt(float c[N / 8][4], AFrag&& a_frag, const T& t, int lane, int n_off = 0) {
  mma_product<kLdsm, true, N, K>(c, a_frag, t, lane, n_off);
}
template <bool kLdsm, int N, int K, class T, class AFrag>
__device__ __forceinline__ void mma_ab(float c[N / 8][4], AFrag&& a_frag, const T& t, int lane, int n_off = 0) {
  mma_product<kLdsm, false, N, K>(c, a_frag, t, lane, n_off);
}

// Two independent products in one loop, C1 += A1 B1 and C2 += A2 B2 (both N wide over K, B1
// and B2 both Tᵀ or both T as kBt says): each step loads both pairs of B fragments and issues
// both pairs of mmas, so a warp has two chains in flight to cover its loads' latency.
template <bool kLdsm, bool kBt, int N, int K, class T1, class F1, class T2, class F2>
__device__ __forceinline__ void mma_two(float c1[N / 8][4], F1&& a1_frag, const T1& t1, float c2[N / 8][4], F2&& a2_frag,
                                        const T2& t2, int lane) {
#pragma unroll
  for (int kk = 0; kk < K / 16; ++kk) {
    uint32_t a1[4], a2[4];
    a1_frag(a1, kk);
    a2_frag(a2, kk);
#pragma unroll
    for (int j = 0; j < N / 8; j += 2) {
      uint32_t b1[4], b2[4];
      if constexpr (kBt) {
        b_rows_pair<kLdsm>(b1, t1, j * 8, kk * 16, lane);
        b_rows_pair<kLdsm>(b2, t2, j * 8, kk * 16, lane);
      } else {
        b_cols_pair<kLdsm>(b1, t1, j * 8, kk * 16, lane);
        b_cols_pair<kLdsm>(b2, t2, j * 8, kk * 16, lane);
      }
      mma_pair(c1[j], c1[j + 1], a1, b1);
      mma_pair(c2[j], c2[j + 1], a2, b2);
    }
  }
}

// cp.async: 16 (or 4) bytes global -> shared without passing through registers; `valid` false
// writes zeros and reads nothing (the source must still be a mapped address).
__device__ __forceinline__ void copy16_async(void* dst, const void* src, bool valid) {
  const uint32_t s = static_cast<uint32_t>(__cvta_generic_to_shared(dst));
  asm volatile("cp.async.cg.shared.global [%0], [%1], 16, %2;\n" ::"r"(s), "l"(src), "r"(valid ? 16 : 0));
}
__device__ __forceinline__ void copy4_async(void* dst, const void* src, bool valid) {
  const uint32_t s = static_cast<uint32_t>(__cvta_generic_to_shared(dst));
  asm volatile("cp.async.ca.shared.global [%0], [%1], 4, %2;\n" ::"r"(s), "l"(src), "r"(valid ? 4 : 0));
}
__device__ __forceinline__ void async_commit() { asm volatile("cp.async.commit_group;\n" ::); }
// Waits for this thread's copies; a __syncthreads() after it publishes everyone's.
__device__ __forceinline__ void async_wait_all() { asm volatile("cp.async.wait_group 0;\n" ::: "memory"); }

// Starts copying rows row0 .. row0 + R - 1 of a [L, D] operand (row stride `ld` elements, rows
// 16-byte aligned) into `t`; rows at or past `rows` become zeros (they are masked, and zeros keep
// NaN out of the products).
template <int R, int D, int kThreads, class T>
__device__ __forceinline__ void load_tile_async(T& t, const bf16* src, int64_t ld, int row0, int rows, int tid) {
  constexpr int kChunks = D / 8;  // 16-byte pieces of a row
  static_assert(R * kChunks % kThreads == 0, "every thread copies the same number of pieces");
  // A trip count known at compile time (the loop unrolls without remainder code).
#pragma unroll
  for (int it = 0; it < R * kChunks / kThreads; ++it) {
    const int i = tid + it * kThreads;
    const int r = i / kChunks, c = (i % kChunks) * 8;
    const bool valid = r < rows;
    copy16_async(t.addr(r, c), valid ? src + int64_t(row0 + r) * ld + c : src, valid);
  }
}

// dst[0 .. 1] += (x, y) in global memory: one vector atomic on sm_90, two scalar ones before.
__device__ __forceinline__ void atomic_add2(float* dst, float x, float y) {
#if defined(__CUDA_ARCH__) && __CUDA_ARCH__ >= 900
  atomicAdd(reinterpret_cast<float2*>(dst), make_float2(x, y));
#else
  atomicAdd(dst, x);
  atomicAdd(dst + 1, y);
#endif
}

}  // namespace mma_tiles
}  // namespace pwm_fused
