// The residual sum of a parallel Phi block, `attn + mlp + x`, in one kernel (docs/MODEL.md §1).
//
// Unfused it is two adds and an intermediate [B, L, D] tensor written and read back; here each
// element is read once from each input and written once, summed in fp32. The backward of a sum
// is the identity, so only the forward needs a kernel (csrc/fused_ops.cpp).
#include "fused_add.h"

#include <cuda_bf16.h>
#include <cuda_fp16.h>
#include <cuda_runtime.h>

#include "fused_convert.cuh"

namespace pwm_fused {
namespace {

template <typename T>
__global__ void add3_kernel(int64_t n, const T* __restrict__ a, const T* __restrict__ b, const T* __restrict__ c,
                            T* __restrict__ out) {
  for (int64_t i = int64_t(blockIdx.x) * blockDim.x + threadIdx.x; i < n; i += int64_t(gridDim.x) * blockDim.x) {
    out[i] = from_f<T>(to_f(a[i]) + to_f(b[i]) + to_f(c[i]));
  }
}

template <typename T>
const char* add3_as(int64_t n, const void* a, const void* b, const void* c, void* out, cudaStream_t st) {
  constexpr int kThreads = 256;
  // Grid-stride: enough blocks to fill any card, capped so the block count fits the launch.
  const int64_t blocks = (n + kThreads - 1) / kThreads;
  const unsigned grid = unsigned(blocks < 65536 ? blocks : 65536);
  add3_kernel<T><<<grid, kThreads, 0, st>>>(n, static_cast<const T*>(a), static_cast<const T*>(b),
                                            static_cast<const T*>(c), static_cast<T*>(out));
  const cudaError_t e = cudaGetLastError();
  return e == cudaSuccess ? nullptr : cudaGetErrorString(e);
}

}  // namespace

const char* add3_forward(int dtype, int64_t n, const void* a, const void* b, const void* c, void* out, void* stream) {
  if (n == 0) return nullptr;
  auto st = static_cast<cudaStream_t>(stream);
  switch (dtype) {
    case 0: return add3_as<float>(n, a, b, c, out, st);
    case 1: return add3_as<__nv_bfloat16>(n, a, b, c, out, st);
    case 2: return add3_as<__half>(n, a, b, c, out, st);
    default: return "unsupported dtype (expected fp32, bf16 or fp16)";
  }
}

}  // namespace pwm_fused
