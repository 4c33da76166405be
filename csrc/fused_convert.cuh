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

}  // namespace
}  // namespace pwm_fused
