// Facts of a CUDA device the launchers ask at every launch, cached per device (each query is a
// driver call): the multiprocessor count, for the kernels that size their grids to whole waves
// (csrc/fused_qk.cu, csrc/column_sum.cu, csrc/bounded_attention.cu), and the compute
// capability, for the kernels built for one architecture only (sm_90a's wgmma).
#pragma once

#include <cuda_runtime.h>

#include <atomic>

namespace pwm_fused {

// `query(device)`'s value (never 0) for `device`, computed once per device into `cache`.
template <class Query>
int cached_per_device(std::atomic<int> (&cache)[64], int device, Query&& query) {
  int n = device >= 0 && device < 64 ? cache[device].load(std::memory_order_relaxed) : 0;
  if (n == 0) {
    n = query(device);
    if (device >= 0 && device < 64) cache[device].store(n, std::memory_order_relaxed);
  }
  return n;
}

inline int multiprocessors(int device) {
  static std::atomic<int> cached[64];
  return cached_per_device(cached, device, [](int d) {
    int n = 0;
    if (cudaDeviceGetAttribute(&n, cudaDevAttrMultiProcessorCount, d) != cudaSuccess || n < 1) {
      cudaGetLastError();  // clear the error: the fallback count works on any card
      n = 108;
    }
    return n;
  });
}

// major * 10 + minor (90 for the H100 and H200), or -1 where the query fails.
inline int compute_capability(int device) {
  static std::atomic<int> cached[64];
  return cached_per_device(cached, device, [](int d) {
    int major = 0, minor = 0;
    if (cudaDeviceGetAttribute(&major, cudaDevAttrComputeCapabilityMajor, d) != cudaSuccess ||
        cudaDeviceGetAttribute(&minor, cudaDevAttrComputeCapabilityMinor, d) != cudaSuccess) {
      cudaGetLastError();
      return -1;
    }
    return major * 10 + minor;
  });
}

}  // namespace pwm_fused
