// The few-row GEMM on the tensor cores: y = x w^T + bias for 9 to 32 rows of x (a frame step
// of the decoder: 28 to 30 rows), streaming w once.
//
// A frame step of the paper-scale model runs the two packed GEMMs of every layer (q|k|v|fc1,
// 14336 x 2048, and dense|fc2, 2048 x 10240: 101 MB of weights) on about 30 rows: cuBLAS's
// small-M kernels take some 33 us a layer for them (about 3 TB/s; benches/RESULTS.md, round
// 22's profile). At 30 rows each weight is used 30 times, too many multiply-adds for the CUDA
// cores at the memory's rate (csrc/row_gemv.cu stops at 8 rows), so the products run as
// m16n8k16 `mma.sync` tiles with w as the A operand (16 weight rows) and x as B (8 rows of x).
//
// W goes from global memory into A's registers in 16-byte loads, with no shared-memory staging:
// a lane's A registers of one k16 product hold four columns of two rows (2t, 2t+1, 2t+8, 2t+9
// for t = lane % 4), which are not contiguous, but the sum over k does not care which physical
// column a fragment slot holds as long as A and B agree. Lane t loads the eight columns
// 8t .. 8t+7 of a 32-column chunk, of its W rows and of its x row alike; the first four feed
// the slots of the chunk's first product, the last four those of its second. The 4 lanes of a
// group cover the chunk's 32 columns exactly once.
//
// A CTA owns 32 weight rows (two m16 tiles); its 8 warps split the CTA's share of K and sum
// their fp32 tiles through shared memory in warp order. Where too few CTAs would cover the
// SMs (dense|fc2 has 64 row tiles), K is also split over `k_split` CTAs: each writes its fp32
// tile to a workspace and the last of them to finish (a counter per row tile, which it resets
// to zero) sums the tiles in split order, so the result does not depend on the timing.
#include "mma_tiles.cuh"
#include "row_gemv.h"

#include <cuda_bf16.h>
#include <cuda_runtime.h>

#include <mutex>

namespace pwm_fused {
namespace {

using mma_tiles::bf16;
constexpr int kThreads = 256;
constexpr int kWarps = kThreads / 32;
constexpr int kTileRows = 32;  // weight rows a CTA: two m16 tiles
constexpr int kChunk = 32;     // columns a warp consumes a step: two k16 products
constexpr int kRedPitch = 33;  // floats a row of the reduction buffer (odd: no bank conflicts)

// One step's operands of a lane: w[m][h] = 8 columns of weight row 16m + 8h + g of the tile,
// x[j] = 8 columns of x row 8j + g (zeros past the last row).
template <int NT>
struct Chunk {
  uint4 w[2][2];
  uint4 x[NT];
};

template <int NT>
__device__ __forceinline__ void load_chunk(Chunk<NT>& c, const bf16* __restrict__ w_tile, int64_t w_stride, const bf16* __restrict__ x,
                                           int64_t x_stride, int rows, int64_t col, int g) {
#pragma unroll
  for (int m = 0; m < 2; ++m) {
#pragma unroll
    for (int h = 0; h < 2; ++h) {
      // Read once a step: stream past the caches (x, read by every CTA, stays in L1).
      c.w[m][h] = __ldcs(reinterpret_cast<const uint4*>(w_tile + (16 * m + 8 * h + g) * w_stride + col));
    }
  }
#pragma unroll
  for (int j = 0; j < NT; ++j) {
    const int r = 8 * j + g;
    c.x[j] = r < rows ? __ldg(reinterpret_cast<const uint4*>(x + r * x_stride + col)) : make_uint4(0, 0, 0, 0);
  }
}

template <int NT>
__device__ __forceinline__ void multiply(const Chunk<NT>& c, float (&acc)[2][NT][4]) {
#pragma unroll
  for (int m = 0; m < 2; ++m) {
    const uint32_t first[4] = {c.w[m][0].x, c.w[m][1].x, c.w[m][0].y, c.w[m][1].y};
    const uint32_t second[4] = {c.w[m][0].z, c.w[m][1].z, c.w[m][0].w, c.w[m][1].w};
#pragma unroll
    for (int j = 0; j < NT; ++j) {
      mma_tiles::mma(acc[m][j], first, c.x[j].x, c.x[j].y);
      mma_tiles::mma(acc[m][j], second, c.x[j].z, c.x[j].w);
    }
  }
}

// grid (n / 32, k_split); CTA (i, s) computes weight rows [32 i, 32 i + 32) over columns
// [s * dim / k_split, (s + 1) * dim / k_split); warp w takes the w-th eighth of that.
template <int NT>
__global__ void __launch_bounds__(kThreads, 2) row_mma_kernel(int rows, int64_t n, int dim, const bf16* __restrict__ x, int64_t x_stride,
                                                              const bf16* __restrict__ w, int64_t w_stride, const bf16* __restrict__ bias,
                                                              bf16* __restrict__ y, int64_t y_stride, float* __restrict__ partial,
                                                              unsigned* __restrict__ counters) {
  __shared__ float red[kWarps][kTileRows][kRedPitch];
  __shared__ bool last;
  const int warp = threadIdx.x / 32, lane = threadIdx.x % 32, g = lane / 4, t = lane % 4;
  const int k_split = gridDim.y;
  const int64_t per_warp = dim / (int64_t(k_split) * kWarps);
  const int64_t begin = (int64_t(blockIdx.y) * kWarps + warp) * per_warp, end = begin + per_warp;
  const int64_t row0 = int64_t(blockIdx.x) * kTileRows;
  const bf16* w_tile = w + row0 * w_stride;

  float acc[2][NT][4];
#pragma unroll
  for (int m = 0; m < 2; ++m)
#pragma unroll
    for (int j = 0; j < NT; ++j)
#pragma unroll
      for (int e = 0; e < 4; ++e) acc[m][j][e] = 0.f;
  // Double-buffered: the next step's loads are in flight while this one multiplies.
  Chunk<NT> cur, next;
  load_chunk<NT>(cur, w_tile, w_stride, x, x_stride, rows, begin + 8 * t, g);
  for (int64_t col = begin; col < end; col += kChunk) {
    if (col + kChunk < end) load_chunk<NT>(next, w_tile, w_stride, x, x_stride, rows, col + kChunk + 8 * t, g);
    multiply<NT>(cur, acc);
    cur = next;
  }

  // C fragment: acc[m][j][0..1] = (weight row 16m + g, x rows 8j + 2t, 8j + 2t + 1), [2..3] the
  // same 8 weight rows further down.
#pragma unroll
  for (int m = 0; m < 2; ++m)
#pragma unroll
    for (int j = 0; j < NT; ++j)
#pragma unroll
      for (int e = 0; e < 4; ++e) red[warp][16 * m + g + 8 * (e / 2)][8 * j + 2 * t + e % 2] = acc[m][j][e];
  __syncthreads();

  // Thread i sums element (x row i / 32 + 8 k, weight row i % 32) over the warps, in warp order;
  // consecutive threads hold consecutive weight rows, so the stores below are coalesced.
  constexpr int kOut = kTileRows * 8 * NT;
  float sum[kOut / kThreads];
#pragma unroll
  for (int k = 0; k < kOut / kThreads; ++k) {
    const int e = threadIdx.x + k * kThreads, r = e % kTileRows, b = e / kTileRows;
    float s = 0.f;
#pragma unroll
    for (int v = 0; v < kWarps; ++v) s += red[v][r][b];
    sum[k] = s;
  }
  if (k_split > 1) {
    // Publish this split's tile, then the last split of the row tile sums all of them.
#pragma unroll
    for (int k = 0; k < kOut / kThreads; ++k) {
      const int e = threadIdx.x + k * kThreads, r = e % kTileRows, b = e / kTileRows;
      if (b < rows) partial[(int64_t(blockIdx.y) * kRowMmaMaxRows + b) * n + row0 + r] = sum[k];
    }
    __threadfence();
    __syncthreads();
    if (threadIdx.x == 0) last = atomicAdd(&counters[blockIdx.x], 1u) == unsigned(k_split - 1);
    __syncthreads();
    if (!last) return;
    __threadfence();
#pragma unroll
    for (int k = 0; k < kOut / kThreads; ++k) {
      const int e = threadIdx.x + k * kThreads, r = e % kTileRows, b = e / kTileRows;
      float s = 0.f;
      if (b < rows) {
        for (int q = 0; q < k_split; ++q) s += __ldcg(partial + (int64_t(q) * kRowMmaMaxRows + b) * n + row0 + r);
      }
      sum[k] = s;
    }
    if (threadIdx.x == 0) counters[blockIdx.x] = 0;  // ready for the next launch
  }
#pragma unroll
  for (int k = 0; k < kOut / kThreads; ++k) {
    const int e = threadIdx.x + k * kThreads, r = e % kTileRows, b = e / kTileRows;
    if (b < rows) y[b * y_stride + row0 + r] = __float2bfloat16(sum[k] + (bias ? __bfloat162float(bias[row0 + r]) : 0.f));
  }
}

template <int NT>
void launch(dim3 grid, int rows, int64_t n, int dim, const void* x, int64_t x_stride, const void* w, int64_t w_stride, const void* bias,
            void* y, int64_t y_stride, float* partial, unsigned* counters, cudaStream_t st) {
  row_mma_kernel<NT><<<grid, kThreads, 0, st>>>(rows, n, dim, static_cast<const bf16*>(x), x_stride, static_cast<const bf16*>(w), w_stride,
                                                static_cast<const bf16*>(bias), static_cast<bf16*>(y), y_stride, partial, counters);
}

// The split kernels' per-tile counters of each device: allocated and zeroed on first use
// (never freed: CUDA graphs captured since hold their address), then kept at zero by the
// kernels themselves. Null where they do not exist yet and `st` is capturing a graph (an
// allocation cannot be captured) or the allocation failed.
unsigned* tile_counters(cudaStream_t st) {
  constexpr int kDevices = 64;
  static std::mutex mu;
  static unsigned* by_device[kDevices] = {};
  int device = 0;
  if (cudaGetDevice(&device) != cudaSuccess || device < 0 || device >= kDevices) return nullptr;
  const std::lock_guard<std::mutex> lock(mu);
  if (by_device[device] != nullptr) return by_device[device];
  cudaStreamCaptureStatus capture = cudaStreamCaptureStatusNone;
  if (cudaStreamIsCapturing(st, &capture) != cudaSuccess || capture != cudaStreamCaptureStatusNone) return nullptr;
  void* p = nullptr;
  const size_t bytes = size_t(kRowMmaMaxTiles) * sizeof(unsigned);
  if (cudaMalloc(&p, bytes) != cudaSuccess || cudaMemsetAsync(p, 0, bytes, st) != cudaSuccess) {
    (void)cudaGetLastError();
    if (p != nullptr) (void)cudaFree(p);
    return nullptr;
  }
  by_device[device] = static_cast<unsigned*>(p);
  return by_device[device];
}

}  // namespace

int row_mma_k_split(int64_t n, int dim) {
  int device = 0, sms = 0;
  // Only the split choice depends on it: where the query fails, an H100's count is a fair guess.
  if (cudaGetDevice(&device) != cudaSuccess || cudaDeviceGetAttribute(&sms, cudaDevAttrMultiProcessorCount, device) != cudaSuccess) sms = 132;
  const int64_t tiles = n / kTileRows, steps = dim / (int64_t(kChunk) * kWarps);
  // The fewest splits that give every SM two CTAs (the most it holds at once), among those
  // that divide the warps' columns evenly.
  for (int s = 1; s <= kRowMmaMaxSplit; ++s) {
    if (steps % s == 0 && tiles * s >= 2 * int64_t(sms)) return s;
  }
  for (int s = kRowMmaMaxSplit; s > 1; --s) {
    if (steps % s == 0) return s;
  }
  return 1;
}

const char* row_mma(int rows, int64_t n, int dim, const void* x, int64_t x_stride, const void* w, int64_t w_stride, const void* bias,
                    void* y, int64_t y_stride, int k_split, float* partial, void* stream) {
  if (rows <= kRowGemvMaxRows || rows > kRowMmaMaxRows) return "the tensor-core few-row GEMM takes 9 to 32 rows";
  if (n < kTileRows || n % kTileRows != 0) return "the tensor-core few-row GEMM needs a multiple of 32 weight rows";
  if (dim % (kChunk * kWarps) != 0 || x_stride % 8 != 0 || w_stride % 8 != 0) {
    return "the tensor-core few-row GEMM needs a width that is a multiple of 256 and row strides that are multiples of 8";
  }
  if (reinterpret_cast<uintptr_t>(x) % 16 != 0 || reinterpret_cast<uintptr_t>(w) % 16 != 0) return "the tensor-core few-row GEMM needs 16-byte aligned x and w";
  if (k_split < 1 || k_split > kRowMmaMaxSplit || (dim / (kChunk * kWarps)) % k_split != 0) return "the tensor-core few-row GEMM got a K split that does not divide its width";
  if (k_split > 1 && partial == nullptr) return "a split tensor-core few-row GEMM needs a workspace";
  if (n / kTileRows > kRowMmaMaxTiles) return "the tensor-core few-row GEMM takes at most 131072 weight rows";
  const auto st = static_cast<cudaStream_t>(stream);
  unsigned* counters = k_split > 1 ? tile_counters(st) : nullptr;
  if (counters == nullptr) k_split = 1;
  const dim3 grid(unsigned(n / kTileRows), unsigned(k_split));
  // x rows in tiles of 8: 2, 3 or 4 of them.
  if (rows <= 16) launch<2>(grid, rows, n, dim, x, x_stride, w, w_stride, bias, y, y_stride, partial, counters, st);
  else if (rows <= 24) launch<3>(grid, rows, n, dim, x, x_stride, w, w_stride, bias, y, y_stride, partial, counters, st);
  else launch<4>(grid, rows, n, dim, x, x_stride, w, w_stride, bias, y, y_stride, partial, counters, st);
  const cudaError_t e = cudaGetLastError();
  return e == cudaSuccess ? nullptr : cudaGetErrorString(e);
}

}  // namespace pwm_fused
