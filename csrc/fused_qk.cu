// Fused qk-LayerNorm + partial rotary of attention heads, forward and backward (docs/MODEL.md §1).
//
// Unfused, pwm runs split heads → LayerNorm(Dh) → narrow / rotate-half / cat / mul / add, about ten
// kernels per q or k, and libtorch's LayerNorm takes its slow row-moments path for 64-wide rows.
// Here one warp owns one (b, l, h) row: it reads the row once, keeps the statistics in fp32 and
// writes the rotated row straight into the [B, H, L, Dh] layout SDPA wants. The backward recomputes
// the normalised row from x and the saved mean / rstd (cheaper than storing it), undoes the
// rotation, and emits dx plus per-block fp32 partial sums of dweight and dbias (reduced by the
// caller), so no atomics and a deterministic result.
//
// Lane j of a warp holds the row's elements j, j+32, j+64, … (coalesced loads for any Dh ≤ 256).
// The rotation pairs element d with d ± R/2, which another lane holds, so each warp exchanges its
// row through a Dh-wide slice of shared memory.
#include "pdl.cuh"
#include "fused_qk.h"

#include <cuda_bf16.h>
#include <cuda_fp16.h>
#include <cuda_runtime.h>

#include "fused_convert.cuh"
#include "fused_qk_vec.cuh"
#include "multiprocessors.cuh"

#include <algorithm>
#include <cmath>
#include <type_traits>

namespace pwm_fused {
namespace {

constexpr int kWarp = 32;
// Values per lane: a template parameter (1, 2, 4 or 8, the smallest that covers Dh), so a 64-wide
// head keeps 2 registers per array instead of 8 and more warps fit an SM.
// Warps per block: 8 keeps 256 threads a block and, at Dh = 256, 16 KiB of shared memory.
constexpr int kWarps = 8;

__device__ __forceinline__ float warp_sum(float v) {
#pragma unroll
  for (int o = kWarp / 2; o > 0; o /= 2) v += __shfl_xor_sync(0xffffffffu, v, o);
  return v;
}

// Where row `row` of x goes in the [B, H, L, Dh] output, and where its angles are.
struct RowPlace {
  int64_t out_offset;
  int64_t angle_offset;
};

__device__ __forceinline__ RowPlace place(const QkShape& s, int64_t row) {
  const int64_t h = row % s.heads;
  const int64_t bl = row / s.heads;
  const int64_t l = bl % s.seq;
  const int64_t b = bl / s.seq;
  return {((b * s.heads + h) * s.seq + l) * s.head_dim, b * s.cos_batch_stride + l * s.rotary_dim};
}

// Where row `row` of x starts: its (b, l) row of x, then its head.
__device__ __forceinline__ int64_t x_offset(const QkShape& s, int64_t row) {
  return (row / s.heads) * s.x_row_stride + (row % s.heads) * s.head_dim;
}

// One warp's row: LayerNorm of the Dh values at `xr` (fp32 statistics), then the partial rotary
// with the angles at `c` / `sn`, written to `o`. `y` is the warp's Dh floats of shared memory.
// Returns the row's mean and rstd.
template <typename T, int kPerLane>
__device__ __forceinline__ float2 norm_rotate_row(int dh, int rotary_dim, const T* xr, const T* w, const T* bias,
                                                  const T* c, const T* sn, float eps, float* y, int lane, T* o) {
  const int half = rotary_dim / 2;
  float v[kPerLane];
  float sum = 0.f;
#pragma unroll
  for (int i = 0; i < kPerLane; ++i) {
    const int d = lane + i * kWarp;
    v[i] = d < dh ? to_f(xr[d]) : 0.f;
    sum += v[i];
  }
  const float mean = warp_sum(sum) / dh;
  float sq = 0.f;
#pragma unroll
  for (int i = 0; i < kPerLane; ++i) {
    const int d = lane + i * kWarp;
    const float cen = d < dh ? v[i] - mean : 0.f;
    sq += cen * cen;
  }
  // Biased variance, two-pass in registers (as accurate as libtorch's Welford).
  const float rstd = rsqrtf(warp_sum(sq) / dh + eps);
#pragma unroll
  for (int i = 0; i < kPerLane; ++i) {
    const int d = lane + i * kWarp;
    if (d < dh) y[d] = (v[i] - mean) * rstd * to_f(w[d]) + to_f(bias[d]);
  }
  __syncwarp();
#pragma unroll
  for (int i = 0; i < kPerLane; ++i) {
    const int d = lane + i * kWarp;
    if (d >= dh) continue;
    float r = y[d];
    if (d < rotary_dim) {
      // rotate_half: (x1, x2) → (-x2, x1) over the first R dims.
      const float partner = d < half ? -y[d + half] : y[d - half];
      r = r * to_f(c[d]) + partner * to_f(sn[d]);
    }
    o[d] = from_f<T>(r);
  }
  __syncwarp();  // the next row overwrites y
  return make_float2(mean, rstd);
}

template <typename T, int kPerLane>
__global__ void __launch_bounds__(kWarps * kWarp) qk_forward_kernel(QkShape s, const T* __restrict__ x,
    const T* __restrict__ w, const T* __restrict__ bias, const T* __restrict__ cos, const T* __restrict__ sin, float eps,
    T* __restrict__ out, float* __restrict__ mean_out, float* __restrict__ rstd_out) {
  extern __shared__ float smem[];
  const int warp = threadIdx.x / kWarp, lane = threadIdx.x % kWarp;
  float* y = smem + warp * s.head_dim;
  for (int64_t row = int64_t(blockIdx.x) * kWarps + warp; row < s.rows; row += int64_t(gridDim.x) * kWarps) {
    const RowPlace p = place(s, row);
    const float2 stats = norm_rotate_row<T, kPerLane>(s.head_dim, s.rotary_dim, x + x_offset(s, row), w, bias,
                                                      cos + p.angle_offset, sin + p.angle_offset, eps, y, lane,
                                                      out + p.out_offset);
    if (lane == 0) {
      mean_out[row] = stats.x;
      rstd_out[row] = stats.y;
    }
  }
}

// GELU with the tanh approximation in the order and fp32 arithmetic of libtorch's CUDA kernel
// (`gelu(approximate="tanh")`, HF `gelu_new`), so the fused decode step rounds as the separate op.
__device__ __forceinline__ float gelu_tanh(float x) {
  constexpr float kBeta = float(M_SQRT2 * M_2_SQRTPI * 0.5);
  constexpr float kKappa = 0.044715f;
  const float inner = kBeta * (x + kKappa * (x * x * x));
  return 0.5f * x * (1.f + tanhf(inner));
}

// A decode step's attention inputs from the packed projection qkv [B, T, 3 H Dh] (rows of
// (b, t, h), one warp each): q normalised and rotated into q_out [B, H, T, Dh]; k normalised and
// rotated, and v as it is, written into the contiguous caches [B, H, M, Dh] at position pos[t].
// One launch where the composition takes four (q, k, and the two cache writes). With `g.in`,
// also the MLP's GELU of the same GEMM's fc1 columns (a fifth launch saved).
template <typename T, int kPerLane>
__global__ void __launch_bounds__(kWarps * kWarp) qkv_decode_kernel(QkShape s, int64_t capacity, const T* __restrict__ qkv,
    const T* __restrict__ qw, const T* __restrict__ qb, const T* __restrict__ kw, const T* __restrict__ kb,
    const T* __restrict__ cos, const T* __restrict__ sin, const int64_t* __restrict__ pos, float eps,
    T* __restrict__ q_out, T* __restrict__ k_cache, T* __restrict__ v_cache, DecodeGelu g) {
  // PDL (csrc/pdl.cuh): nothing is read or written before the previous kernel is done.
  dependency_wait();
  dependents_may_launch();
  extern __shared__ float smem[];
  const int warp = threadIdx.x / kWarp, lane = threadIdx.x % kWarp;
  const int dh = s.head_dim;
  const int64_t width = s.heads * dh;
  float* y = smem + warp * dh;
  for (int64_t row = int64_t(blockIdx.x) * kWarps + warp; row < s.rows; row += int64_t(gridDim.x) * kWarps) {
    const RowPlace p = place(s, row);
    const int64_t h = row % s.heads, bl = row / s.heads, l = bl % s.seq, b = bl / s.seq;
    const T* xq = qkv + x_offset(s, row);
    const T* c = cos + p.angle_offset;
    const T* sn = sin + p.angle_offset;
    norm_rotate_row<T, kPerLane>(dh, s.rotary_dim, xq, qw, qb, c, sn, eps, y, lane, q_out + p.out_offset);
    const int64_t slot = ((b * s.heads + h) * capacity + pos[l]) * dh;
    norm_rotate_row<T, kPerLane>(dh, s.rotary_dim, xq + width, kw, kb, c, sn, eps, y, lane, k_cache + slot);
    const T* xv = xq + 2 * width;
#pragma unroll
    for (int i = 0; i < kPerLane; ++i) {
      const int d = lane + i * kWarp;
      if (d < dh) v_cache[slot + d] = xv[d];
    }
  }
  if (g.in == nullptr) return;
  // The GELU rows (b, t): the whole grid, one element a thread at a time.
  const T* gin = static_cast<const T*>(g.in);
  T* gout = static_cast<T*>(g.out);
  const int64_t total = (s.rows / s.heads) * g.width;
  for (int64_t i = int64_t(blockIdx.x) * blockDim.x + threadIdx.x; i < total; i += int64_t(gridDim.x) * blockDim.x) {
    const int64_t r = i / g.width, f = i % g.width;
    gout[r * g.out_row_stride + f] = from_f<T>(gelu_tanh(to_f(gin[r * g.in_row_stride + f])));
  }
}

template <typename T, int kPerLane>
__global__ void __launch_bounds__(kWarps * kWarp) qk_backward_kernel(QkShape s, const T* __restrict__ grad,
    const T* __restrict__ x, const T* __restrict__ w, const T* __restrict__ cos, const T* __restrict__ sin,
    const float* __restrict__ mean_in, const float* __restrict__ rstd_in, T* __restrict__ dx,
    float* __restrict__ dw_part, float* __restrict__ db_part) {
  extern __shared__ float smem[];  // 2 * kWarps * Dh floats
  const int warp = threadIdx.x / kWarp, lane = threadIdx.x % kWarp;
  const int dh = s.head_dim, half = s.rotary_dim / 2;
  float* g = smem + warp * dh;
  float acc_w[kPerLane], acc_b[kPerLane];
#pragma unroll
  for (int i = 0; i < kPerLane; ++i) acc_w[i] = acc_b[i] = 0.f;
  for (int64_t row = int64_t(blockIdx.x) * kWarps + warp; row < s.rows; row += int64_t(gridDim.x) * kWarps) {
    const RowPlace p = place(s, row);
    const T* gr = grad + p.out_offset;
#pragma unroll
    for (int i = 0; i < kPerLane; ++i) {
      const int d = lane + i * kWarp;
      if (d < dh) g[d] = to_f(gr[d]);
    }
    __syncwarp();
    const T* c = cos + p.angle_offset;
    const T* sn = sin + p.angle_offset;
    const T* xr = x + x_offset(s, row);
    const float mean = mean_in[row], rstd = rstd_in[row];
    float xhat[kPerLane], dxhat[kPerLane];
    float sum1 = 0.f, sum2 = 0.f;
#pragma unroll
    for (int i = 0; i < kPerLane; ++i) {
      const int d = lane + i * kWarp;
      xhat[i] = dxhat[i] = 0.f;
      if (d >= dh) continue;
      float dy = g[d];
      if (d < s.rotary_dim) {
        // The transpose of the rotation: out[d] = y[d]c[d] - y[d+R/2]s[d] (d < R/2),
        // out[d] = y[d]c[d] + y[d-R/2]s[d] (R/2 <= d < R).
        dy = d < half ? dy * to_f(c[d]) + g[d + half] * to_f(sn[d + half])
                      : dy * to_f(c[d]) - g[d - half] * to_f(sn[d - half]);
      }
      xhat[i] = (to_f(xr[d]) - mean) * rstd;
      acc_w[i] += dy * xhat[i];
      acc_b[i] += dy;
      dxhat[i] = dy * to_f(w[d]);
      sum1 += dxhat[i];
      sum2 += dxhat[i] * xhat[i];
    }
    const float m1 = warp_sum(sum1) / dh, m2 = warp_sum(sum2) / dh;
    T* dxr = dx + row * dh;
#pragma unroll
    for (int i = 0; i < kPerLane; ++i) {
      const int d = lane + i * kWarp;
      if (d < dh) dxr[d] = from_f<T>(rstd * (dxhat[i] - m1 - xhat[i] * m2));
    }
    __syncwarp();  // the next row overwrites g
  }
  // The block's partial sums of dweight and dbias: the warps' registers through shared memory.
  __syncthreads();
  float* rw = smem;
  float* rb = smem + kWarps * dh;
#pragma unroll
  for (int i = 0; i < kPerLane; ++i) {
    const int d = lane + i * kWarp;
    if (d < dh) {
      rw[warp * dh + d] = acc_w[i];
      rb[warp * dh + d] = acc_b[i];
    }
  }
  __syncthreads();
  for (int d = threadIdx.x; d < dh; d += blockDim.x) {
    float sw = 0.f, sb = 0.f;
    for (int k = 0; k < kWarps; ++k) {
      sw += rw[k * dh + d];
      sb += rb[k * dh + d];
    }
    dw_part[int64_t(blockIdx.x) * dh + d] = sw;
    db_part[int64_t(blockIdx.x) * dh + d] = sb;
  }
}

// dweight and dbias from the backward's per-block partials ([blocks, Dh] each): one block,
// column c of the two (2 Dh <= 512) summed by 512 / (2 Dh) threads over interleaved blocks,
// then those sums in order: the same result at every launch.
constexpr int kParamThreads = 512;
template <typename T>
__global__ void __launch_bounds__(kParamThreads) qk_param_grads_kernel(int blocks, int dh, const float* __restrict__ dw_part,
    const float* __restrict__ db_part, T* __restrict__ dw, T* __restrict__ db) {
  __shared__ float sums[kParamThreads];
  const int cols = 2 * dh, slices = kParamThreads / cols;
  const int col = threadIdx.x % cols, slice = threadIdx.x / cols;
  float acc = 0.f;
  if (slice < slices) {
    const float* src = col < dh ? dw_part + col : db_part + (col - dh);
#pragma unroll 8
    for (int k = slice; k < blocks; k += slices) acc += src[int64_t(k) * dh];
  }
  sums[threadIdx.x] = acc;
  __syncthreads();
  if (threadIdx.x >= cols) return;
  float total = 0.f;
  for (int k = 0; k < slices; ++k) total += sums[k * cols + threadIdx.x];
  if (col < dh) dw[col] = from_f<T>(total);
  else db[col - dh] = from_f<T>(total);
}

const char* check(const QkShape& s) {
  if (s.head_dim < 1 || s.head_dim > kMaxHeadDim) return "the head dim must be within 1..=256";
  if (s.rotary_dim < 0 || s.rotary_dim > s.head_dim || s.rotary_dim % 2 != 0) return "the rotary dim must be even and at most the head dim";
  if (s.rows < 0 || s.seq < 1 || s.heads < 1) return "the row count, sequence length and head count must be positive";
  if (s.x_row_stride < s.heads * s.head_dim) return "x's rows must not overlap (row stride >= H*Dh)";
  return nullptr;
}

const char* launched() {
  const cudaError_t e = cudaGetLastError();
  return e == cudaSuccess ? nullptr : cudaGetErrorString(e);
}

// Rows a block of the forward (and of the backward's first sweep) takes.
int64_t rows_per_block(const QkShape& s) { return s.vector ? kVecThreads / (s.head_dim / 8) : kWarps; }

int64_t forward_blocks(const QkShape& s) { return (s.rows + rows_per_block(s) - 1) / rows_per_block(s); }

// Calls `f(std::integral_constant<int, N>{})` with the lanes a row N = Dh / 8 of the vector
// kernels (Dh a power of two in 8..=256, as `qk_vector_path` requires).
template <typename F>
const char* vec_lanes(int head_dim, F f) {
  switch (head_dim) {
    case 8: return f(std::integral_constant<int, 1>{});
    case 16: return f(std::integral_constant<int, 2>{});
    case 32: return f(std::integral_constant<int, 4>{});
    case 64: return f(std::integral_constant<int, 8>{});
    case 128: return f(std::integral_constant<int, 16>{});
    case 256: return f(std::integral_constant<int, 32>{});
    default: return "the vector qk kernels take head dims 8, 16, 32, 64, 128 and 256";
  }
}

// Calls `f(std::integral_constant<int, N>{})` with the values per lane N for the head dim.
template <typename F>
const char* per_lane(int head_dim, F f) {
  if (head_dim <= 32) return f(std::integral_constant<int, 1>{});
  if (head_dim <= 64) return f(std::integral_constant<int, 2>{});
  if (head_dim <= 128) return f(std::integral_constant<int, 4>{});
  return f(std::integral_constant<int, 8>{});
}

template <typename T>
const char* forward_as(const QkShape& s, const void* x, const void* w, const void* b, const void* cos, const void* sin,
                       float eps, void* out, float* mean, float* rstd, cudaStream_t st) {
  if constexpr (sizeof(T) == 2) {
    if (s.vector) {
      return vec_lanes(s.head_dim, [&](auto n) {
        qk_forward_vec_kernel<T, decltype(n)::value><<<unsigned(forward_blocks(s)), kVecThreads, 0, st>>>(s,
            static_cast<const T*>(x), static_cast<const T*>(w), static_cast<const T*>(b), static_cast<const T*>(cos),
            static_cast<const T*>(sin), eps, static_cast<T*>(out), mean, rstd);
        return launched();
      });
    }
  }
  const size_t shared = size_t(kWarps) * s.head_dim * sizeof(float);
  return per_lane(s.head_dim, [&](auto n) {
    qk_forward_kernel<T, decltype(n)::value><<<unsigned(forward_blocks(s)), kWarps * kWarp, shared, st>>>(s,
        static_cast<const T*>(x), static_cast<const T*>(w), static_cast<const T*>(b), static_cast<const T*>(cos),
        static_cast<const T*>(sin), eps, static_cast<T*>(out), mean, rstd);
    return launched();
  });
}

template <typename T>
const char* qkv_decode_as(const QkShape& s, int64_t capacity, const void* qkv, const void* qw, const void* qb,
                          const void* kw, const void* kb, const void* cos, const void* sin, const int64_t* pos, float eps,
                          void* q_out, void* k_cache, void* v_cache, const DecodeGelu& g, cudaStream_t st) {
  const size_t shared = size_t(kWarps) * s.head_dim * sizeof(float);
  // Enough blocks for the head rows, and for the GELU at one element a thread (a text token's
  // 8192 are then 32 blocks rather than a few threads walking it; capped for long chunks).
  const int64_t gelu_blocks = g.in == nullptr ? 0 : std::min<int64_t>(((s.rows / s.heads) * g.width + kWarps * kWarp - 1) / (kWarps * kWarp), 4096);
  const int64_t blocks = std::max(forward_blocks(s), gelu_blocks);
  return per_lane(s.head_dim, [&](auto n) {
    launch_dependent(qkv_decode_kernel<T, decltype(n)::value>, dim3(unsigned(blocks)), dim3(kWarps * kWarp), shared, st, s, capacity,
        static_cast<const T*>(qkv), static_cast<const T*>(qw), static_cast<const T*>(qb), static_cast<const T*>(kw),
        static_cast<const T*>(kb), static_cast<const T*>(cos), static_cast<const T*>(sin), pos, eps,
        static_cast<T*>(q_out), static_cast<T*>(k_cache), static_cast<T*>(v_cache), g);
    return launched();
  });
}

template <typename T>
const char* backward_as(const QkShape& s, int blocks, const void* grad, const void* x, const void* w, const void* cos,
                        const void* sin, const float* mean, const float* rstd, void* dx, float* dw_part, float* db_part,
                        void* dw, void* db, cudaStream_t st) {
  auto sweep = [&]() -> const char* {
    if constexpr (sizeof(T) == 2) {
      if (s.vector) {
        return vec_lanes(s.head_dim, [&](auto n) {
          qk_backward_vec_kernel<T, decltype(n)::value><<<unsigned(blocks), kVecThreads, 0, st>>>(s,
              static_cast<const T*>(grad), static_cast<const T*>(x), static_cast<const T*>(w),
              static_cast<const T*>(cos), static_cast<const T*>(sin), mean, rstd, static_cast<T*>(dx), dw_part, db_part);
          return launched();
        });
      }
    }
    const size_t shared = 2 * size_t(kWarps) * s.head_dim * sizeof(float);
    return per_lane(s.head_dim, [&](auto n) {
      qk_backward_kernel<T, decltype(n)::value><<<unsigned(blocks), kWarps * kWarp, shared, st>>>(s,
          static_cast<const T*>(grad), static_cast<const T*>(x), static_cast<const T*>(w), static_cast<const T*>(cos),
          static_cast<const T*>(sin), mean, rstd, static_cast<T*>(dx), dw_part, db_part);
      return launched();
    });
  };
  if (const char* e = sweep()) return e;
  qk_param_grads_kernel<T><<<1, kParamThreads, 0, st>>>(blocks, s.head_dim, dw_part, db_part, static_cast<T*>(dw),
                                                         static_cast<T*>(db));
  return launched();
}

}  // namespace

bool qk_vector_path(int dtype, const QkShape& s, std::initializer_list<const void*> pointers) {
  const int dh = s.head_dim;
  const bool shape_ok = (dtype == 1 || dtype == 2) && dh >= 8 && dh <= kMaxHeadDim && (dh & (dh - 1)) == 0 &&
                        s.rotary_dim % 16 == 0 && s.x_row_stride % 8 == 0 && s.rows < (int64_t(1) << 31);
  if (!shape_ok) return false;
  for (const void* p : pointers) {
    if (reinterpret_cast<uintptr_t>(p) % 16 != 0) return false;
  }
  return true;
}

const char* qk_norm_rotary_forward(int dtype, const QkShape& s, const void* x, const void* weight, const void* bias,
                                   const void* cos, const void* sin, float eps, void* out, float* mean, float* rstd,
                                   void* stream) {
  if (const char* e = check(s)) return e;
  if (s.vector && !qk_vector_path(dtype, s, {x, weight, bias, cos, sin, out})) return "the call does not qualify for the vector qk kernels";
  if (s.rows == 0) return nullptr;
  if (forward_blocks(s) > 0x7fffffff) return "too many rows for one launch";
  auto st = static_cast<cudaStream_t>(stream);
  switch (dtype) {
    case 0: return forward_as<float>(s, x, weight, bias, cos, sin, eps, out, mean, rstd, st);
    case 1: return forward_as<__nv_bfloat16>(s, x, weight, bias, cos, sin, eps, out, mean, rstd, st);
    case 2: return forward_as<__half>(s, x, weight, bias, cos, sin, eps, out, mean, rstd, st);
    default: return "unsupported dtype (expected fp32, bf16 or fp16)";
  }
}

const char* qkv_decode(int dtype, const QkShape& s, int64_t capacity, const void* qkv, const void* q_weight,
                       const void* q_bias, const void* k_weight, const void* k_bias, const void* cos, const void* sin,
                       const int64_t* positions, float eps, void* q_out, void* k_cache, void* v_cache, const DecodeGelu& gelu,
                       void* stream) {
  if (const char* e = check(s)) return e;
  if (gelu.in != nullptr && (gelu.out == nullptr || gelu.width < 1)) return "the GELU needs an output and a width";
  if (s.x_row_stride < 3 * s.heads * s.head_dim) return "qkv's rows must not overlap (row stride >= 3 H*Dh)";
  if (capacity < s.seq) return "the cache must hold at least the step's rows";
  if (s.rows == 0) return nullptr;
  if (forward_blocks(s) > 0x7fffffff) return "too many rows for one launch";
  auto st = static_cast<cudaStream_t>(stream);
  switch (dtype) {
    case 0: return qkv_decode_as<float>(s, capacity, qkv, q_weight, q_bias, k_weight, k_bias, cos, sin, positions, eps, q_out, k_cache, v_cache, gelu, st);
    case 1: return qkv_decode_as<__nv_bfloat16>(s, capacity, qkv, q_weight, q_bias, k_weight, k_bias, cos, sin, positions, eps, q_out, k_cache, v_cache, gelu, st);
    case 2: return qkv_decode_as<__half>(s, capacity, qkv, q_weight, q_bias, k_weight, k_bias, cos, sin, positions, eps, q_out, k_cache, v_cache, gelu, st);
    default: return "unsupported dtype (expected fp32, bf16 or fp16)";
  }
}

int qk_backward_blocks(const QkShape& s, int device) {
  // 8 blocks (64 warps) per SM: enough to fill the card, few enough that the partial sums stay small.
  const int n = multiprocessors(device);
  const int64_t needed = forward_blocks(s);
  // The vector kernel's 256-thread blocks are register-heavy (three resident an SM by its launch
  // bounds): one wave of them. The one-warp-a-row kernel's blocks are lighter.
  const int64_t cap = int64_t(n) * (s.vector ? kVecBackwardBlocksPerSm : 8);
  return int(needed < cap ? (needed > 0 ? needed : 1) : cap);
}

const char* qk_norm_rotary_backward(int dtype, const QkShape& s, int blocks, const void* grad, const void* x,
                                    const void* weight, const void* cos, const void* sin, const float* mean,
                                    const float* rstd, void* dx, float* dweight_part, float* dbias_part,
                                    void* dweight, void* dbias, void* stream) {
  if (const char* e = check(s)) return e;
  if (blocks < 1) return "the backward needs at least one block";
  if (s.vector && !qk_vector_path(dtype, s, {grad, x, weight, cos, sin, dx})) return "the call does not qualify for the vector qk kernels";
  auto st = static_cast<cudaStream_t>(stream);
  switch (dtype) {
    case 0: return backward_as<float>(s, blocks, grad, x, weight, cos, sin, mean, rstd, dx, dweight_part, dbias_part, dweight, dbias, st);
    case 1: return backward_as<__nv_bfloat16>(s, blocks, grad, x, weight, cos, sin, mean, rstd, dx, dweight_part, dbias_part, dweight, dbias, st);
    case 2: return backward_as<__half>(s, blocks, grad, x, weight, cos, sin, mean, rstd, dx, dweight_part, dbias_part, dweight, dbias, st);
    default: return "unsupported dtype (expected fp32, bf16 or fp16)";
  }
}

}  // namespace pwm_fused
