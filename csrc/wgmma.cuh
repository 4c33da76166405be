// sm_90's warpgroup matrix multiply (`wgmma.mma_async`) for the bounded backward
// (csrc/bounded_attention.cu): four warps issue one 64 x 64 x 16 product whose operands the tensor
// cores read from shared memory themselves, where `mma.sync` needs each warp to load its
// fragments into registers first (`ldmatrix`). Only in code built for sm_90a (the H100 and H200:
// `PWM_WGMMA_BUILT`); elsewhere the callers take the `mma.sync` path.
//
// Operands are SwizzledTile rows (csrc/mma_tiles.cuh): 64 bf16 = 128 bytes a row, 128-byte
// swizzle, K-major (the contraction dimension contiguous), tiles aligned to 1024 bytes. The
// accumulator of a 64 x 64 product is 32 fp32 a thread in exactly the order of `mma.sync`'s
// m16n8 C tiles: warp w of the warpgroup holds rows 16w .. 16w + 15, c[j] the columns
// 8j .. 8j + 7 (PTX ISA, "wgmma register fragments"), so the code around it is unchanged.
#pragma once

#include <cstdint>

#if defined(__CUDA_ARCH_FEAT_SM90_ALL)
#define PWM_WGMMA_BUILT 1
#endif

namespace pwm_fused {
namespace wgmma {

// The shared-memory descriptor of a K-major operand in 128-byte-swizzled rows of 64 bf16, whose
// first row (and k offset: +32 bytes a k-step of 16) is at shared address `addr`: start address
// (bits 0-13, in 16-byte units), leading byte offset (unused by swizzled K-major layouts: 1),
// stride byte offset 1024 (bits 32-45: from one 8-row group of the tile to the next), 128-byte
// swizzle (bits 62-63 = 1). Base offset 0: the tiles start on the swizzle's 1024-byte period.
__device__ __forceinline__ uint64_t k_major_desc(uint32_t addr) {
  return uint64_t((addr & 0x3FFFF) >> 4) | (uint64_t(1) << 16) | (uint64_t(1024 >> 4) << 32) | (uint64_t(1) << 62);
}

__device__ __forceinline__ uint32_t shared_addr(const void* p) { return static_cast<uint32_t>(__cvta_generic_to_shared(p)); }

// Orders this thread's generic-proxy writes to shared memory (cp.async copies, stores) before
// the tensor cores' reads of it through the async proxy; a barrier after it publishes everyone's.
__device__ __forceinline__ void shared_writes_to_async_proxy() {
#ifdef PWM_WGMMA_BUILT
  asm volatile("fence.proxy.async.shared::cta;\n" ::: "memory");
#endif
}

// Keeps the compiler from moving this thread's reads and writes of the accumulator `c` across
// the asynchronous product (its registers belong to the tensor cores in between).
template <int N>
__device__ __forceinline__ void hold(float (&c)[N][4]) {
#pragma unroll
  for (int j = 0; j < N; ++j) {
#pragma unroll
    for (int e = 0; e < 4; ++e) asm volatile("" : "+f"(c[j][e])::"memory");
  }
}

// c (+)= A Bᵀ over 16 of k: A = 64 rows of the tile at descriptor `a`, B = 64 rows at `b`, both
// K-major (Sᵀ = K Qᵀ and dPᵀ = V dOᵀ: each row's head dim contiguous). `accumulate` false
// overwrites c. Asynchronous: fence() before the first, commit() and wait() after the last.
__device__ __forceinline__ void mma_64x64x16(float (&c)[8][4], uint64_t a, uint64_t b, bool accumulate) {
#ifdef PWM_WGMMA_BUILT
  asm volatile(
      "{\n"
      ".reg .pred p;\n"
      "setp.ne.b32 p, %34, 0;\n"
      "wgmma.mma_async.sync.aligned.m64n64k16.f32.bf16.bf16 "
      "{%0, %1, %2, %3, %4, %5, %6, %7, %8, %9, %10, %11, %12, %13, %14, %15, "
      "%16, %17, %18, %19, %20, %21, %22, %23, %24, %25, %26, %27, %28, %29, %30, %31}, "
      "%32, %33, p, 1, 1, 0, 0;\n"
      "}\n"
      : "+f"(c[0][0]), "+f"(c[0][1]), "+f"(c[0][2]), "+f"(c[0][3]), "+f"(c[1][0]), "+f"(c[1][1]), "+f"(c[1][2]),
        "+f"(c[1][3]), "+f"(c[2][0]), "+f"(c[2][1]), "+f"(c[2][2]), "+f"(c[2][3]), "+f"(c[3][0]), "+f"(c[3][1]),
        "+f"(c[3][2]), "+f"(c[3][3]), "+f"(c[4][0]), "+f"(c[4][1]), "+f"(c[4][2]), "+f"(c[4][3]), "+f"(c[5][0]),
        "+f"(c[5][1]), "+f"(c[5][2]), "+f"(c[5][3]), "+f"(c[6][0]), "+f"(c[6][1]), "+f"(c[6][2]), "+f"(c[6][3]),
        "+f"(c[7][0]), "+f"(c[7][1]), "+f"(c[7][2]), "+f"(c[7][3])
      : "l"(a), "l"(b), "r"(int(accumulate)));
#else
  __trap();
#endif
}

// The descriptor of an MN-major operand in the same swizzled rows, 64 wide (one swizzle atom):
// B of dV = Pᵀ dO and dK = dSᵀ Q, whose contraction runs down the tile's rows (a k-step of 16
// rows is 2048 bytes further on) and whose n dimension runs along them. Both byte offsets are
// 1024: one is the stride of the 8-row groups, the other (between 64-wide atoms along n) is
// unused at this width.
__device__ __forceinline__ uint64_t mn_major_desc(uint32_t addr) {
  return uint64_t((addr & 0x3FFFF) >> 4) | (uint64_t(1024 >> 4) << 16) | (uint64_t(1024 >> 4) << 32) | (uint64_t(1) << 62);
}

// c += A B over 16 of k: A from registers (this warp's 16 rows of the warpgroup's 64, as
// mma.sync's A fragment: probabilities packed to bf16), B = 64 columns of the MN-major tile at
// descriptor `b`. The A registers stay the tensor cores' until wait().
__device__ __forceinline__ void mma_64x64x16_rs(float (&c)[8][4], const uint32_t a[4], uint64_t b) {
#ifdef PWM_WGMMA_BUILT
  asm volatile(
      "{\n"
      ".reg .pred p;\n"
      "setp.ne.b32 p, 1, 0;\n"
      "wgmma.mma_async.sync.aligned.m64n64k16.f32.bf16.bf16 "
      "{%0, %1, %2, %3, %4, %5, %6, %7, %8, %9, %10, %11, %12, %13, %14, %15, "
      "%16, %17, %18, %19, %20, %21, %22, %23, %24, %25, %26, %27, %28, %29, %30, %31}, "
      "{%32, %33, %34, %35}, %36, p, 1, 1, 1;\n"
      "}\n"
      : "+f"(c[0][0]), "+f"(c[0][1]), "+f"(c[0][2]), "+f"(c[0][3]), "+f"(c[1][0]), "+f"(c[1][1]), "+f"(c[1][2]), "+f"(c[1][3]), "+f"(c[2][0]), "+f"(c[2][1]), "+f"(c[2][2]), "+f"(c[2][3]), "+f"(c[3][0]), "+f"(c[3][1]), "+f"(c[3][2]), "+f"(c[3][3]), "+f"(c[4][0]), "+f"(c[4][1]), "+f"(c[4][2]), "+f"(c[4][3]), "+f"(c[5][0]), "+f"(c[5][1]), "+f"(c[5][2]), "+f"(c[5][3]), "+f"(c[6][0]), "+f"(c[6][1]), "+f"(c[6][2]), "+f"(c[6][3]), "+f"(c[7][0]), "+f"(c[7][1]), "+f"(c[7][2]), "+f"(c[7][3])
      : "r"(a[0]), "r"(a[1]), "r"(a[2]), "r"(a[3]), "l"(b));
#else
  __trap();
#endif
}

// c (+)= A B over 16 of k, 64 x 32: A and B both MN-major (A's m and B's n contiguous along the
// swizzled rows, the contraction down them): dQ = dS K of the backward, with A = dS read from
// the dSᵀ tile (a row a key, its 64 queries along it) and B = 32 of K's head-dim columns (the
// descriptor's start 64 bytes into each row for the upper half: the swizzle is a function of
// the address, as the K-major k-steps' 32-byte offsets rely on too). The accumulator is 16 fp32
// a thread, mma.sync's C-tile order over 32 columns. `accumulate` false overwrites c.
__device__ __forceinline__ void mma_64x32x16_mn(float (&c)[4][4], uint64_t a, uint64_t b, bool accumulate) {
#ifdef PWM_WGMMA_BUILT
  asm volatile(
      "{\n"
      ".reg .pred p;\n"
      "setp.ne.b32 p, %18, 0;\n"
      "wgmma.mma_async.sync.aligned.m64n32k16.f32.bf16.bf16 "
      "{%0, %1, %2, %3, %4, %5, %6, %7, %8, %9, %10, %11, %12, %13, %14, %15}, "
      "%16, %17, p, 1, 1, 1, 1;\n"
      "}\n"
      : "+f"(c[0][0]), "+f"(c[0][1]), "+f"(c[0][2]), "+f"(c[0][3]), "+f"(c[1][0]), "+f"(c[1][1]), "+f"(c[1][2]),
        "+f"(c[1][3]), "+f"(c[2][0]), "+f"(c[2][1]), "+f"(c[2][2]), "+f"(c[2][3]), "+f"(c[3][0]), "+f"(c[3][1]),
        "+f"(c[3][2]), "+f"(c[3][3])
      : "l"(a), "l"(b), "r"(int(accumulate)));
#else
  __trap();
#endif
}

__device__ __forceinline__ void fence() {
#ifdef PWM_WGMMA_BUILT
  asm volatile("wgmma.fence.sync.aligned;\n" ::: "memory");
#endif
}
__device__ __forceinline__ void commit() {
#ifdef PWM_WGMMA_BUILT
  asm volatile("wgmma.commit_group.sync.aligned;\n" ::: "memory");
#endif
}
// Waits until no more than N committed groups of this warpgroup are in flight.
template <int N>
__device__ __forceinline__ void wait() {
#ifdef PWM_WGMMA_BUILT
  asm volatile("wgmma.wait_group.sync.aligned %0;\n" ::"n"(N) : "memory");
#endif
}

}  // namespace wgmma
}  // namespace pwm_fused
