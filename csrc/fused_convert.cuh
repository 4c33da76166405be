// fp32 <-> storage dtype conversions shared by the fused kernels (csrc/fused_*.cu): every kernel
// loads its operands to fp32, computes there, and rounds once on the store.
#pragma once

#include <cuda_bf16.h>
#include <cuda_fp16.h>

namespace pwm_fused {
namespace {

__device__ __forceinline__ float to_f(float v) { return v; }
__device__ __forceinline__ float to_f(__nv_bfloat16 v) { return __bfloat162float(v); }
__device__ __forceinline__ float to_f(__half v) { return __half2float(v); }
template <typename T> __device__ __forceinline__ T from_f(float v);
template <> __device__ __forceinline__ float from_f<float>(float v) { return v; }
template <> __device__ __forceinline__ __nv_bfloat16 from_f<__nv_bfloat16>(float v) { return __float2bfloat16(v); }
template <> __device__ __forceinline__ __half from_f<__half>(float v) { return __float2half(v); }

// Eight 16-bit values (bf16 or fp16) at a 16-byte aligned address, as fp32: one vector load.
template <typename T>
__device__ __forceinline__ void load8(const T* p, float (&v)[8]) {
  static_assert(sizeof(T) == 2, "load8 takes 16-bit values");
  const uint4 raw = *reinterpret_cast<const uint4*>(p);
  const T* e = reinterpret_cast<const T*>(&raw);
#pragma unroll
  for (int i = 0; i < 8; ++i) v[i] = to_f(e[i]);
}

// Eight fp32 values rounded to a 16-bit dtype and stored at a 16-byte aligned address at once.
template <typename T>
__device__ __forceinline__ void store8(T* p, const float (&v)[8]) {
  static_assert(sizeof(T) == 2, "store8 takes 16-bit values");
  uint4 raw;
  T* e = reinterpret_cast<T*>(&raw);
#pragma unroll
  for (int i = 0; i < 8; ++i) e[i] = from_f<T>(v[i]);
  *reinterpret_cast<uint4*>(p) = raw;
}

}  // namespace
}  // namespace pwm_fused
