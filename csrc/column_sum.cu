// Column sums of a bf16 matrix: the bias gradients of the linear layers, db = Σ_rows dy
// (csrc/linear_grad.cpp reaches this through csrc/fused_ops.cpp).
//
// libtorch's reduction ran the paper's [6604, 2048] and [6604, 8192] sums at 1.1-2.2 TB/s on an
// H100 (149 a fine-tuning step, 4.1 ms; round 25's profile in benches/RESULTS.md). Here the rows
// are split into chunks, one CTA a chunk and 2048 columns, eight columns a thread in 16-byte
// loads, four rows in flight; a second kernel sums the chunks' fp32 partials in chunk order and
// rounds once, adding into the gradient that is already there where asked (so autograd's add
// of a fresh db into `.grad` goes too).
#include "column_sum.h"

#include <cuda_bf16.h>
#include <cuda_runtime.h>

#include "fused_convert.cuh"
#include "multiprocessors.cuh"

namespace pwm_fused {
namespace {

constexpr int kThreads = 256;
constexpr int kColsPerThread = 8;
constexpr int kColsPerTile = kThreads * kColsPerThread;
// The finishing kernel: 32 columns a block, each summed by 8 warps over interleaved chunks.
constexpr int kFinishSlices = kThreads / 32;

__global__ void __launch_bounds__(kThreads) column_partials_kernel(const __nv_bfloat16* __restrict__ x, int64_t rows,
                                                                  int64_t cols, int64_t ld, int64_t chunk,
                                                                  float* __restrict__ partial) {
  const int64_t c0 = (int64_t(blockIdx.x) * kThreads + threadIdx.x) * kColsPerThread;
  if (c0 >= cols) return;
  const int64_t r0 = int64_t(blockIdx.y) * chunk, r1 = r0 + chunk < rows ? r0 + chunk : rows;
  float acc[8] = {0.f, 0.f, 0.f, 0.f, 0.f, 0.f, 0.f, 0.f};
  int64_t r = r0;
  for (; r + 4 <= r1; r += 4) {
    float v[4][8];
#pragma unroll
    for (int k = 0; k < 4; ++k) load8(x + (r + k) * ld + c0, v[k]);
#pragma unroll
    for (int k = 0; k < 4; ++k) {
#pragma unroll
      for (int i = 0; i < 8; ++i) acc[i] += v[k][i];
    }
  }
  for (; r < r1; ++r) {
    float v[8];
    load8(x + r * ld + c0, v);
#pragma unroll
    for (int i = 0; i < 8; ++i) acc[i] += v[i];
  }
  float4* out = reinterpret_cast<float4*>(partial + int64_t(blockIdx.y) * cols + c0);
  out[0] = make_float4(acc[0], acc[1], acc[2], acc[3]);
  out[1] = make_float4(acc[4], acc[5], acc[6], acc[7]);
}

__global__ void __launch_bounds__(kThreads) column_finish_kernel(const float* __restrict__ partial, int splits,
                                                                int64_t cols, __nv_bfloat16* __restrict__ out,
                                                                bool accumulate) {
  __shared__ float sums[kFinishSlices][32];
  const int lane = threadIdx.x % 32, slice = threadIdx.x / 32;
  const int64_t c = int64_t(blockIdx.x) * 32 + lane;
  float acc = 0.f;
  if (c < cols) {
#pragma unroll 4
    for (int s = slice; s < splits; s += kFinishSlices) acc += partial[int64_t(s) * cols + c];
  }
  sums[slice][lane] = acc;
  __syncthreads();
  if (slice != 0 || c >= cols) return;
  float total = accumulate ? __bfloat162float(out[c]) : 0.f;
  float chunks = 0.f;
#pragma unroll
  for (int k = 0; k < kFinishSlices; ++k) chunks += sums[k][lane];
  out[c] = __float2bfloat16(total + chunks);
}

const char* launched() {
  const cudaError_t e = cudaGetLastError();
  return e == cudaSuccess ? nullptr : cudaGetErrorString(e);
}

}  // namespace

int column_sum_splits(int64_t rows, int64_t cols, int device) {
  const int n = multiprocessors(device);
  // About four CTAs an SM over the column tiles, and chunks of at least 8 rows.
  const int64_t tiles = (cols + kColsPerTile - 1) / kColsPerTile;
  int64_t splits = (int64_t(n) * 4 + tiles - 1) / tiles;
  const int64_t most = (rows + 7) / 8;
  if (splits > most) splits = most;
  if (splits > 65535) splits = 65535;
  return int(splits < 1 ? 1 : splits);
}

const char* column_sum_bf16(const void* x, int64_t rows, int64_t cols, int64_t ld, int splits, float* partial,
                            void* out, bool accumulate, void* stream) {
  if (cols % kColsPerThread != 0 || ld % kColsPerThread != 0 || ld < cols) return "column sums take cols and a row stride that are multiples of 8";
  if (splits < 1) return "column sums need at least one chunk";
  if (cols == 0) return nullptr;
  auto st = static_cast<cudaStream_t>(stream);
  const int64_t chunk = rows > 0 ? (rows + splits - 1) / splits : 0;
  const dim3 grid(unsigned((cols + kColsPerTile - 1) / kColsPerTile), unsigned(splits));
  column_partials_kernel<<<grid, kThreads, 0, st>>>(static_cast<const __nv_bfloat16*>(x), rows, cols, ld, chunk, partial);
  if (const char* e = launched()) return e;
  column_finish_kernel<<<unsigned((cols + 31) / 32), kThreads, 0, st>>>(partial, splits, cols,
                                                                        static_cast<__nv_bfloat16*>(out), accumulate);
  return launched();
}

}  // namespace pwm_fused
