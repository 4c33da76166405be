// The multiprocessor count of a CUDA device, for the kernels that size their grids to whole
// waves (csrc/fused_qk.cu, csrc/column_sum.cu). Cached per device: the attribute query is a
// driver call.
#pragma once

#include <cuda_runtime.h>

#include <atomic>

namespace pwm_fused {

inline int multiprocessors(int device) {
  static std::atomic<int> cached[64];
  int n = device >= 0 && device < 64 ? cached[device].load(std::memory_order_relaxed) : 0;
  if (n == 0) {
    if (cudaDeviceGetAttribute(&n, cudaDevAttrMultiProcessorCount, device) != cudaSuccess || n < 1) {
      cudaGetLastError();  // clear the error: the fallback count works on any card
      n = 108;
    }
    if (device >= 0 && device < 64) cached[device].store(n, std::memory_order_relaxed);
  }
  return n;
}

}  // namespace pwm_fused
