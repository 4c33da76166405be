// The residual sum of a parallel Phi block, `attn + mlp + x`, in one kernel (docs/MODEL.md §1).
//
// Unfused it is two adds and an intermediate [B, L, D] tensor written and read back; here each
// element is read once from each input and written once, summed in fp32. The backward of a sum
// is the identity, so only the forward needs a kernel (csrc/fused_ops.cpp).
//
// For inference the sum can also be normalised by the next LayerNorm in the same kernel
// (`add3_layer_norm`): a decode step at batch 1 is a few thousand elements a row, so the two
// launches, not the bytes, are the cost.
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

// The same sum eight 16-bit values a thread, in 16-byte loads and stores (the scalar kernel's
// 2-byte accesses ran the paper's [4, 1651, 2048] sum at about 2 TB/s on an H100, round 28's
// profile); n a multiple of 8 and every pointer 16-byte aligned. The same fp32 arithmetic, so
// the same bits.
template <typename T>
__global__ void add3_vec8_kernel(int64_t groups, const T* __restrict__ a, const T* __restrict__ b,
                                 const T* __restrict__ c, T* __restrict__ out) {
  for (int64_t g = int64_t(blockIdx.x) * blockDim.x + threadIdx.x; g < groups; g += int64_t(gridDim.x) * blockDim.x) {
    float va[8], vb[8], vc[8];
    load8(a + 8 * g, va);
    load8(b + 8 * g, vb);
    load8(c + 8 * g, vc);
#pragma unroll
    for (int i = 0; i < 8; ++i) va[i] = va[i] + vb[i] + vc[i];
    store8(out + 8 * g, va);
  }
}

template <typename T>
bool vec8_aligned(int64_t n, const void* a, const void* b, const void* c, const void* out) {
  if constexpr (sizeof(T) != 2) {
    return false;
  } else {
    auto ok = [](const void* p) { return reinterpret_cast<uintptr_t>(p) % 16 == 0; };
    return n % 8 == 0 && ok(a) && ok(b) && ok(c) && ok(out);
  }
}

template <typename T>
const char* add3_as(int64_t n, const void* a, const void* b, const void* c, void* out, cudaStream_t st) {
  constexpr int kThreads = 256;
  const bool vector = vec8_aligned<T>(n, a, b, c, out);
  // Grid-stride: enough blocks to fill any card, capped so the block count fits the launch.
  const int64_t blocks = ((vector ? n / 8 : n) + kThreads - 1) / kThreads;
  const unsigned grid = unsigned(blocks < 1 ? 1 : (blocks < 65536 ? blocks : 65536));
  if constexpr (sizeof(T) == 2) {
    if (vector) {
      add3_vec8_kernel<T><<<grid, kThreads, 0, st>>>(n / 8, static_cast<const T*>(a), static_cast<const T*>(b),
                                                     static_cast<const T*>(c), static_cast<T*>(out));
      const cudaError_t e = cudaGetLastError();
      return e == cudaSuccess ? nullptr : cudaGetErrorString(e);
    }
  }
  add3_kernel<T><<<grid, kThreads, 0, st>>>(n, static_cast<const T*>(a), static_cast<const T*>(b),
                                            static_cast<const T*>(c), static_cast<T*>(out));
  const cudaError_t e = cudaGetLastError();
  return e == cudaSuccess ? nullptr : cudaGetErrorString(e);
}

// One block of kNormThreads threads per row; a thread keeps kPerThread of the row's values in
// registers (dim <= kNormThreads * kPerThread).
constexpr int kNormThreads = 256;

__device__ float block_sum(float v, float* scratch) {
  for (int o = 16; o > 0; o /= 2) v += __shfl_xor_sync(0xffffffffu, v, o);
  const int warp = threadIdx.x / 32, lane = threadIdx.x % 32;
  __syncthreads();  // scratch may still be read by a previous call
  if (lane == 0) scratch[warp] = v;
  __syncthreads();
  float total = 0.f;
#pragma unroll
  for (int w = 0; w < kNormThreads / 32; ++w) total += scratch[w];
  return total;
}

// x = a + b + c (rounded to T, as `add3` writes it), then h = LayerNorm(x) * w + bias over the
// row, with the statistics of the rounded x in fp32 (what LayerNorm reads in the composition):
// mean, then the mean squared deviation from it (two passes over registers). `b`'s rows are
// `b_row_stride` apart: `dim`, or 0 for one row added to every row (a bias).
template <typename T, int kPerThread>
__global__ void __launch_bounds__(kNormThreads) add3_layer_norm_kernel(int dim, const T* __restrict__ a,
    const T* __restrict__ b, int64_t b_row_stride, const T* __restrict__ c, const T* __restrict__ w,
    const T* __restrict__ bias, float eps, T* __restrict__ x_out, T* __restrict__ h_out) {
  __shared__ float scratch[kNormThreads / 32];
  const int64_t base = int64_t(blockIdx.x) * dim, b_base = int64_t(blockIdx.x) * b_row_stride;
  float v[kPerThread];
  float sum = 0.f;
#pragma unroll
  for (int i = 0; i < kPerThread; ++i) {
    const int d = threadIdx.x + i * kNormThreads;
    v[i] = 0.f;
    if (d < dim) {
      const T x = from_f<T>(to_f(a[base + d]) + to_f(b[b_base + d]) + to_f(c[base + d]));
      x_out[base + d] = x;
      v[i] = to_f(x);
      sum += v[i];
    }
  }
  const float mean = block_sum(sum, scratch) / float(dim);
  float dev = 0.f;
#pragma unroll
  for (int i = 0; i < kPerThread; ++i) {
    const int d = threadIdx.x + i * kNormThreads;
    if (d < dim) dev += (v[i] - mean) * (v[i] - mean);
  }
  const float rstd = rsqrtf(block_sum(dev, scratch) / float(dim) + eps);
#pragma unroll
  for (int i = 0; i < kPerThread; ++i) {
    const int d = threadIdx.x + i * kNormThreads;
    if (d < dim) h_out[base + d] = from_f<T>((v[i] - mean) * rstd * to_f(w[d]) + to_f(bias[d]));
  }
}

template <typename T>
const char* add3_layer_norm_as(int64_t rows, int dim, const void* a, const void* b, int64_t b_row_stride, const void* c,
                               const void* w, const void* bias, float eps, void* x_out, void* h_out, cudaStream_t st) {
  const auto launch = [&](auto kernel) {
    kernel<<<unsigned(rows), kNormThreads, 0, st>>>(dim, static_cast<const T*>(a), static_cast<const T*>(b), b_row_stride,
                                                     static_cast<const T*>(c), static_cast<const T*>(w),
                                                     static_cast<const T*>(bias), eps, static_cast<T*>(x_out),
                                                     static_cast<T*>(h_out));
  };
  // Register footprints for the widths in use (Phi-1.5's 2048; tiny test models).
  if (dim <= 4 * kNormThreads) launch(add3_layer_norm_kernel<T, 4>);
  else if (dim <= 8 * kNormThreads) launch(add3_layer_norm_kernel<T, 8>);
  else launch(add3_layer_norm_kernel<T, 16>);
  const cudaError_t e = cudaGetLastError();
  return e == cudaSuccess ? nullptr : cudaGetErrorString(e);
}

}  // namespace

const char* add3_layer_norm_forward(int dtype, int64_t rows, int64_t dim, const void* a, const void* b, bool b_broadcast,
                                    const void* c, const void* w, const void* bias, float eps, void* x_out, void* h_out,
                                    void* stream) {
  if (dim < 1 || dim > kAdd3NormMaxDim) return "the normalised width must be 1 to 4096";
  const int64_t b_row_stride = b_broadcast ? 0 : dim;
  if (rows > 0x7fffffff) return "too many rows for one launch";
  if (rows == 0) return nullptr;
  auto st = static_cast<cudaStream_t>(stream);
  switch (dtype) {
    case 0: return add3_layer_norm_as<float>(rows, int(dim), a, b, b_row_stride, c, w, bias, eps, x_out, h_out, st);
    case 1: return add3_layer_norm_as<__nv_bfloat16>(rows, int(dim), a, b, b_row_stride, c, w, bias, eps, x_out, h_out, st);
    case 2: return add3_layer_norm_as<__half>(rows, int(dim), a, b, b_row_stride, c, w, bias, eps, x_out, h_out, st);
    default: return "unsupported dtype (expected fp32, bf16 or fp16)";
  }
}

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
