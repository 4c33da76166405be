// The vector form of the training qk kernels (csrc/fused_qk.cu includes it once): the same
// per-head LayerNorm + partial rotary, forward and backward, with eight values a lane in one
// 16-byte access and Dh / 8 consecutive lanes a row (8 lanes, 4 rows a warp at Dh 64).
//
// Why: the one-warp-a-row kernels ran the paper's q and k at about a quarter of the card's
// bandwidth (83 µs forward and 114 µs backward a call for 27 MB each way on an H100, round 25's
// profile in benches/RESULTS.md): two-byte loads, 64-bit index divisions and a trip through
// shared memory for every row. Here a row's sums are shuffles within its lanes, the rotation's
// partner values (R / 2 columns, i.e. R / 16 lanes away) come by one shuffle each, and the row's
// place is worked out in 32-bit arithmetic: 27 and 41 µs a call on the same card (round 28).
// `qk_vector_path` (csrc/fused_qk.h) says which calls qualify; the others keep the
// one-warp-a-row kernels.
#pragma once

#include "fused_convert.cuh"
#include "fused_qk.h"

#include <cstdint>

namespace pwm_fused {
namespace {

constexpr int kVecThreads = 256;
// The backward's blocks resident an SM, which its launch bounds promise (at most 85 registers).
constexpr int kVecBackwardBlocksPerSm = 3;
constexpr unsigned kAllLanes = 0xffffffffu;

// The sum of `v` over the kLanes consecutive lanes of a row (kLanes a power of two <= 32).
template <int kLanes>
__device__ __forceinline__ float row_sum(float v) {
#pragma unroll
  for (int o = kLanes / 2; o > 0; o /= 2) v += __shfl_xor_sync(kAllLanes, v, o);
  return v;
}

// Element offsets of a lane's eight values of row (b, l, h): in x (rows `x_row_stride` apart), in
// the [B, H, L, Dh] output (and its gradient), in dx ([B, L, H*Dh] contiguous) and in the angles.
struct VecPlace {
  int64_t x, out, dx, angle;
};

__device__ __forceinline__ VecPlace vec_place(const QkShape& s, uint32_t row, int c0) {
  const uint32_t heads = uint32_t(s.heads), seq = uint32_t(s.seq);
  const uint32_t bl = row / heads, h = row - bl * heads, b = bl / seq, l = bl - b * seq;
  return {int64_t(bl) * s.x_row_stride + int64_t(h) * s.head_dim + c0,
          ((int64_t(b) * heads + h) * seq + l) * s.head_dim + c0, int64_t(row) * s.head_dim + c0,
          int64_t(b) * s.cos_batch_stride + int64_t(l) * s.rotary_dim + c0};
}

// The lane holding the rotation partner of this lane's columns c0 .. c0 + 7 (itself outside the
// rotated columns): columns d < R/2 pair with d + R/2, and R/2 <= d < R with d - R/2.
__device__ __forceinline__ int partner_lane(int rotary_dim, int c0, int lane) {
  const int half = rotary_dim / 2, away = rotary_dim / 16;
  return c0 < half ? lane + away : (c0 < rotary_dim ? lane - away : lane);
}

// One thread group of kLanes lanes a row, one row a group. Rows past the end compute on the last
// row (every lane must take part in the shuffles) and store nothing.
template <typename T, int kLanes>
__global__ void __launch_bounds__(kVecThreads) qk_forward_vec_kernel(QkShape s, const T* __restrict__ x,
    const T* __restrict__ w, const T* __restrict__ bias, const T* __restrict__ cos, const T* __restrict__ sin, float eps,
    T* __restrict__ out, float* __restrict__ mean_out, float* __restrict__ rstd_out) {
  constexpr int kRows = kVecThreads / kLanes;
  const int lane = threadIdx.x % 32, sub = threadIdx.x % kLanes, c0 = sub * 8;
  const int R = s.rotary_dim, dh = s.head_dim;
  const int64_t want = int64_t(blockIdx.x) * kRows + threadIdx.x / kLanes;
  const bool valid = want < s.rows;
  const uint32_t row = uint32_t(valid ? want : s.rows - 1);
  const VecPlace p = vec_place(s, row, c0);
  float v[8];
  load8(x + p.x, v);
  float sum = 0.f;
#pragma unroll
  for (int i = 0; i < 8; ++i) sum += v[i];
  const float mean = row_sum<kLanes>(sum) / dh;
  float sq = 0.f;
#pragma unroll
  for (int i = 0; i < 8; ++i) sq += (v[i] - mean) * (v[i] - mean);
  // Biased variance, two-pass in registers, as the one-warp-a-row kernel.
  const float rstd = rsqrtf(row_sum<kLanes>(sq) / dh + eps);
  float wv[8], bv[8], y[8];
  load8(w + c0, wv);
  load8(bias + c0, bv);
#pragma unroll
  for (int i = 0; i < 8; ++i) y[i] = (v[i] - mean) * rstd * wv[i] + bv[i];
  if (R > 0) {
    const int src = partner_lane(R, c0, lane);
    float partner[8];
#pragma unroll
    for (int i = 0; i < 8; ++i) partner[i] = __shfl_sync(kAllLanes, y[i], src);
    if (c0 < R) {
      // rotate_half: (x1, x2) -> (-x2, x1) over the first R dims, then y c + rotated s.
      float cv[8], sv[8];
      load8(cos + p.angle, cv);
      load8(sin + p.angle, sv);
      const float sign = c0 < R / 2 ? -1.f : 1.f;
#pragma unroll
      for (int i = 0; i < 8; ++i) y[i] = y[i] * cv[i] + sign * partner[i] * sv[i];
    }
  }
  if (!valid) return;
  store8(out + p.out, y);
  if (sub == 0) {
    mean_out[row] = mean;
    rstd_out[row] = rstd;
  }
}

// A grid-stride loop over blocks of rows (uniform across the block, so the shuffles see every
// lane); each lane accumulates dweight and dbias for its eight columns, and the block sums its
// groups in shared memory into one row of the partials.
template <typename T, int kLanes>
__global__ void __launch_bounds__(kVecThreads, kVecBackwardBlocksPerSm) qk_backward_vec_kernel(QkShape s, const T* __restrict__ grad,
    const T* __restrict__ x, const T* __restrict__ w, const T* __restrict__ cos, const T* __restrict__ sin,
    const float* __restrict__ mean_in, const float* __restrict__ rstd_in, T* __restrict__ dx,
    float* __restrict__ dw_part, float* __restrict__ db_part) {
  constexpr int kRows = kVecThreads / kLanes;
  constexpr int kDh = 8 * kLanes;
  __shared__ float red_w[kRows][kDh], red_b[kRows][kDh];
  const int lane = threadIdx.x % 32, sub = threadIdx.x % kLanes, c0 = sub * 8, group = threadIdx.x / kLanes;
  const int R = s.rotary_dim;
  const int src = partner_lane(R, c0, lane);
  const float sign = c0 < R / 2 ? 1.f : -1.f;
  float acc_w[8], acc_b[8];
#pragma unroll
  for (int i = 0; i < 8; ++i) acc_w[i] = acc_b[i] = 0.f;
  for (int64_t base = int64_t(blockIdx.x) * kRows; base < s.rows; base += int64_t(gridDim.x) * kRows) {
    const int64_t want = base + group;
    const bool valid = want < s.rows;
    const uint32_t row = uint32_t(valid ? want : s.rows - 1);
    const VecPlace p = vec_place(s, row, c0);
    float g[8], xv[8];
    load8(grad + p.out, g);
    load8(x + p.x, xv);
    const float mean = mean_in[row], rstd = rstd_in[row];
    if (R > 0) {
      // The transpose of the rotation: dy[d] = g[d] c[d] + g[d + R/2] s[d + R/2] (d < R/2),
      // dy[d] = g[d] c[d] - g[d - R/2] s[d - R/2] (R/2 <= d < R); the partner sends its g s.
      // Column i of every lane in one step: each sends its own g s before updating its g.
      float cv[8], sv[8];
      if (c0 < R) {
        load8(cos + p.angle, cv);
        load8(sin + p.angle, sv);
      }
#pragma unroll
      for (int i = 0; i < 8; ++i) {
        const float from_partner = __shfl_sync(kAllLanes, c0 < R ? g[i] * sv[i] : 0.f, src);
        if (c0 < R) g[i] = g[i] * cv[i] + sign * from_partner;
      }
    }
    // The weight again each row (an L1 hit): held across the loop it cost spills at 64 registers.
    float wv[8];
    load8(w + c0, wv);
    float xhat[8], dxhat[8], sum1 = 0.f, sum2 = 0.f;
#pragma unroll
    for (int i = 0; i < 8; ++i) {
      xhat[i] = (xv[i] - mean) * rstd;
      dxhat[i] = g[i] * wv[i];
      sum1 += dxhat[i];
      sum2 += dxhat[i] * xhat[i];
      if (valid) {
        acc_w[i] += g[i] * xhat[i];
        acc_b[i] += g[i];
      }
    }
    const float m1 = row_sum<kLanes>(sum1) / kDh, m2 = row_sum<kLanes>(sum2) / kDh;
    float d[8];
#pragma unroll
    for (int i = 0; i < 8; ++i) d[i] = rstd * (dxhat[i] - m1 - xhat[i] * m2);
    if (valid) store8(dx + p.dx, d);
  }
#pragma unroll
  for (int i = 0; i < 8; ++i) {
    red_w[group][c0 + i] = acc_w[i];
    red_b[group][c0 + i] = acc_b[i];
  }
  __syncthreads();
  for (int c = threadIdx.x; c < 2 * kDh; c += kVecThreads) {
    const bool is_w = c < kDh;
    const int col = is_w ? c : c - kDh;
    float total = 0.f;
    for (int k = 0; k < kRows; ++k) total += is_w ? red_w[k][col] : red_b[k][col];
    (is_w ? dw_part : db_part)[int64_t(blockIdx.x) * kDh + col] = total;
  }
}

}  // namespace
}  // namespace pwm_fused
