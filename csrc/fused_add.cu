// The residual sum of a parallel Phi block, `attn + mlp + x`, in one kernel (docs/MODEL.md §1).
//
// Unfused it is two adds and an intermediate [B, L, D] tensor written and read back; here each
// element is read once from each input and written once, summed in fp32. The backward of a sum
// is the identity, so only the forward needs a kernel (csrc/fused_ops.cpp).
//
// The sum can also be normalised by the next LayerNorm in the same kernel (`add3_layer_norm`):
// at inference a decode step at batch 1 is a few thousand elements a row, so the two launches,
// not the bytes, are the cost; in training the pair is one autograd node whose backward is one
// pass too (`add3_layer_norm_backward`).
#include "pdl.cuh"
#include "fused_add.h"

#include <cuda_bf16.h>
#include <cuda_fp16.h>
#include <cuda_runtime.h>

#include "fused_convert.cuh"
#include "multiprocessors.cuh"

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
  // PDL (csrc/pdl.cuh): nothing is read or written before the previous kernel is done.
  dependency_wait();
  dependents_may_launch();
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
    launch_dependent(kernel, dim3(unsigned(rows)), dim3(kNormThreads), 0, st, dim, static_cast<const T*>(a), static_cast<const T*>(b), b_row_stride,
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

// ---- Training: the residual sum and the next block's LayerNorm as one autograd node ---------
//
// The backward of (x, h) = (a + b + c, LayerNorm(x) * w + bias): the gradient at x is the one
// from x's other reader (`dx`, the next residual sum; may be absent) plus LayerNorm's backward
// of `dh`, and it is each summand's gradient. One pass reads x, dh and dx once and writes that
// gradient; the statistics are recomputed from x as the forward computed them (in fp32, two
// passes over registers), so nothing but x is kept from the forward. Unfused this was
// LayerNorm's two backward kernels and autograd's add of the two gradients at x, about
// 2.3 ms a fine-tuning step (benches/RESULTS.md round 31).
//
// A block walks rows blockIdx.x, + gridDim.x, ..., a thread holding eight contiguous values in
// each of kChunks 16-byte pieces of a row, and sums dh·x̂ and dh for the norm's weight and bias
// gradients over its rows; a second kernel adds the blocks' sums in block order (the same
// result at every launch).
constexpr int kNormBwdThreads = 256;
// Blocks resident on an SM at once (registers capped to fit them): a block walks its rows one
// after another with three block-wide sums a row, so it is latency-bound, and a grid of
// exactly one wave has no tail.
constexpr int kNormBwdBlocksPerSm = 4;

__device__ float2 block_sum2(float2 v, float2* scratch) {
  for (int o = 16; o > 0; o /= 2) {
    v.x += __shfl_xor_sync(0xffffffffu, v.x, o);
    v.y += __shfl_xor_sync(0xffffffffu, v.y, o);
  }
  const int warp = threadIdx.x / 32, lane = threadIdx.x % 32;
  __syncthreads();  // scratch may still be read by a previous call
  if (lane == 0) scratch[warp] = v;
  __syncthreads();
  float2 total = make_float2(0.f, 0.f);
#pragma unroll
  for (int w = 0; w < kNormBwdThreads / 32; ++w) {
    total.x += scratch[w].x;
    total.y += scratch[w].y;
  }
  return total;
}

template <typename T, int kChunks>
__global__ void __launch_bounds__(kNormBwdThreads, kNormBwdBlocksPerSm) add3_layer_norm_backward_kernel(int64_t rows, int dim,
    const T* __restrict__ x, const T* __restrict__ w, const T* __restrict__ dh, const T* __restrict__ dx, float eps,
    T* __restrict__ g_out, float* __restrict__ part_w, float* __restrict__ part_b) {
  __shared__ float2 scratch[kNormBwdThreads / 32];
  float wv[kChunks][8], acc_w[kChunks][8], acc_b[kChunks][8];
#pragma unroll
  for (int j = 0; j < kChunks; ++j) {
    const int col = (j * kNormBwdThreads + threadIdx.x) * 8;
#pragma unroll
    for (int i = 0; i < 8; ++i) acc_w[j][i] = acc_b[j][i] = wv[j][i] = 0.f;
    if (col < dim) load8(w + col, wv[j]);
  }
  const float inv_dim = 1.f / float(dim);
  for (int64_t r = blockIdx.x; r < rows; r += gridDim.x) {
    const int64_t base = r * dim;
    float xv[kChunks][8], gv[kChunks][8];
    float sum = 0.f;
#pragma unroll
    for (int j = 0; j < kChunks; ++j) {
      const int col = (j * kNormBwdThreads + threadIdx.x) * 8;
#pragma unroll
      for (int i = 0; i < 8; ++i) xv[j][i] = gv[j][i] = 0.f;
      if (col < dim) {
        load8(x + base + col, xv[j]);
        load8(dh + base + col, gv[j]);
      }
#pragma unroll
      for (int i = 0; i < 8; ++i) sum += xv[j][i];
    }
    const float mean = block_sum2(make_float2(sum, 0.f), scratch).x * inv_dim;
    float dev = 0.f;
#pragma unroll
    for (int j = 0; j < kChunks; ++j) {
      const int col = (j * kNormBwdThreads + threadIdx.x) * 8;
      if (col < dim) {
#pragma unroll
        for (int i = 0; i < 8; ++i) dev += (xv[j][i] - mean) * (xv[j][i] - mean);
      }
    }
    const float rstd = rsqrtf(block_sum2(make_float2(dev, 0.f), scratch).x * inv_dim + eps);
    // x̂ in place of x; s = (Σ dh·w, Σ dh·w·x̂).
    float2 s = make_float2(0.f, 0.f);
#pragma unroll
    for (int j = 0; j < kChunks; ++j) {
#pragma unroll
      for (int i = 0; i < 8; ++i) {
        xv[j][i] = (xv[j][i] - mean) * rstd;
        const float gw = gv[j][i] * wv[j][i];
        s.x += gw;
        s.y += gw * xv[j][i];
      }
    }
    s = block_sum2(s, scratch);
    const float c1 = s.x * inv_dim, c2 = s.y * inv_dim;
#pragma unroll
    for (int j = 0; j < kChunks; ++j) {
      const int col = (j * kNormBwdThreads + threadIdx.x) * 8;
      if (col >= dim) continue;
      float out[8], other[8];
      if (dx != nullptr) {
        load8(dx + base + col, other);
      } else {
#pragma unroll
        for (int i = 0; i < 8; ++i) other[i] = 0.f;
      }
#pragma unroll
      for (int i = 0; i < 8; ++i) {
        out[i] = rstd * (gv[j][i] * wv[j][i] - c1 - xv[j][i] * c2) + other[i];
        acc_w[j][i] += gv[j][i] * xv[j][i];
        acc_b[j][i] += gv[j][i];
      }
      store8(g_out + base + col, out);
    }
  }
#pragma unroll
  for (int j = 0; j < kChunks; ++j) {
    const int col = (j * kNormBwdThreads + threadIdx.x) * 8;
    if (col >= dim) continue;
#pragma unroll
    for (int i = 0; i < 8; ++i) {
      part_w[int64_t(blockIdx.x) * dim + col + i] = acc_w[j][i];
      part_b[int64_t(blockIdx.x) * dim + col + i] = acc_b[j][i];
    }
  }
}

// dw[c], db[c] = the blocks' partial sums of column c: a CTA takes 32 columns, its eight warps
// every eighth block's partials each, in block order, and then the eight warps' sums in warp
// order (the same result at every launch). One thread a column summing all the blocks in turn
// ran at 0.4 TB/s (22 µs a call, benches/RESULTS.md round 37).
constexpr int kFinishWarps = 8;

__global__ void __launch_bounds__(kFinishWarps * 32) norm_param_grads_kernel(int splits, int dim,
    const float* __restrict__ part_w, const float* __restrict__ part_b, float* __restrict__ dw, float* __restrict__ db) {
  __shared__ float2 sums[kFinishWarps][32];
  const int lane = threadIdx.x % 32, warp = threadIdx.x / 32;
  const int c = blockIdx.x * 32 + lane;
  float2 acc = make_float2(0.f, 0.f);
  if (c < dim) {
    for (int s = warp; s < splits; s += kFinishWarps) {
      acc.x += part_w[int64_t(s) * dim + c];
      acc.y += part_b[int64_t(s) * dim + c];
    }
  }
  sums[warp][lane] = acc;
  __syncthreads();
  if (warp != 0 || c >= dim) return;
  float2 total = make_float2(0.f, 0.f);
#pragma unroll
  for (int k = 0; k < kFinishWarps; ++k) {
    total.x += sums[k][lane].x;
    total.y += sums[k][lane].y;
  }
  dw[c] = total.x;
  db[c] = total.y;
}

template <typename T>
const char* add3_layer_norm_backward_as(int64_t rows, int dim, const void* x, const void* w, const void* dh,
                                        const void* dx, float eps, void* g_out, int splits, float* part_w,
                                        float* part_b, float* dw, float* db, cudaStream_t st) {
  const auto launch = [&](auto kernel) {
    kernel<<<unsigned(splits), kNormBwdThreads, 0, st>>>(rows, dim, static_cast<const T*>(x), static_cast<const T*>(w),
                                                          static_cast<const T*>(dh), static_cast<const T*>(dx), eps,
                                                          static_cast<T*>(g_out), part_w, part_b);
  };
  if (dim <= 8 * kNormBwdThreads) launch(add3_layer_norm_backward_kernel<T, 1>);
  else launch(add3_layer_norm_backward_kernel<T, 2>);
  cudaError_t e = cudaGetLastError();
  if (e != cudaSuccess) return cudaGetErrorString(e);
  norm_param_grads_kernel<<<unsigned((dim + 31) / 32), kFinishWarps * 32, 0, st>>>(splits, dim, part_w, part_b, dw, db);
  e = cudaGetLastError();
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

int add3_layer_norm_backward_splits(int64_t rows, int device) {
  // One wave of kNormBwdBlocksPerSm blocks an SM, each over at least 4 rows.
  int64_t splits = int64_t(multiprocessors(device)) * kNormBwdBlocksPerSm;
  const int64_t most = (rows + 3) / 4;
  if (splits > most) splits = most;
  return int(splits < 1 ? 1 : splits);
}

const char* add3_layer_norm_backward(int dtype, int64_t rows, int64_t dim, const void* x, const void* w, const void* dh,
                                     const void* dx, float eps, void* g_out, int splits, float* part_w, float* part_b,
                                     float* dw, float* db, void* stream) {
  if (dim < 8 || dim > kAdd3NormMaxDim || dim % 8 != 0) return "the normalised width must be a multiple of 8 from 8 to 4096";
  if (splits < 1) return "the backward needs at least one block";
  if (rows == 0) return nullptr;
  auto st = static_cast<cudaStream_t>(stream);
  switch (dtype) {
    case 1: return add3_layer_norm_backward_as<__nv_bfloat16>(rows, int(dim), x, w, dh, dx, eps, g_out, splits, part_w, part_b, dw, db, st);
    case 2: return add3_layer_norm_backward_as<__half>(rows, int(dim), x, w, dh, dx, eps, g_out, splits, part_w, part_b, dw, db, st);
    default: return "the training residual norm takes bf16 or fp16";
  }
}

}  // namespace pwm_fused
