// Programmatic dependent launch (PDL, sm_90 and later) between the kernels of a decode step
// (the few-row GEMMs, the fused q/k/v, the decode attention, the residual norms, the greedy
// head). A text step of the paper model is about 150 small kernels one after another; each
// normally starts only once the one before has finished and its launch has gone through, a few
// microseconds of idle device each. Launched with PDL, a kernel's blocks may be scheduled while
// the previous kernel is still finishing: they wait in `dependency_wait` until that grid has
// completed and its writes are visible, and what needs nothing from it (a GEMM's first weight
// loads) can run before. CUDA graphs keep the dependency as a programmatic edge.
//
// A kernel launched this way must call `dependency_wait()` before it reads anything the
// previous kernel may have written and before it writes anything at all. `dependents_may_launch()`
// lets the next PDL kernel's blocks be scheduled once every block of this grid has called it (or
// exited); that kernel's own wait still holds it until this grid is done. On older cards, and
// for kernels launched the ordinary way, both are no-ops.
#pragma once

#include <cuda_runtime.h>

#include <atomic>
#include <cstdlib>
#include <cstring>
#include <utility>

namespace pwm_fused {

__device__ __forceinline__ void dependency_wait() {
#if defined(__CUDA_ARCH__) && __CUDA_ARCH__ >= 900
  asm volatile("griddepcontrol.wait;" ::: "memory");
#endif
}

__device__ __forceinline__ void dependents_may_launch() {
#if defined(__CUDA_ARCH__) && __CUDA_ARCH__ >= 900
  asm volatile("griddepcontrol.launch_dependents;" ::: "memory");
#endif
}

// Whether launches on `device` use PDL: compute capability 9.0 or later (the A800s of the
// clusters run the ordinary launches), and PWM_PDL not 0 (the A/B switch of the benchmarks).
inline bool pdl_enabled(int device) {
  const char* v = std::getenv("PWM_PDL");
  if (v != nullptr && std::strcmp(v, "0") == 0) return false;
  static std::atomic<int> major[64];  // 0: not asked yet
  if (device < 0 || device >= 64) return false;
  int m = major[device].load(std::memory_order_relaxed);
  if (m == 0) {
    if (cudaDeviceGetAttribute(&m, cudaDevAttrComputeCapabilityMajor, device) != cudaSuccess || m < 1) {
      cudaGetLastError();
      m = 1;
    }
    major[device].store(m, std::memory_order_relaxed);
  }
  return m >= 9;
}

// `kernel<<<grid, block, shared, stream>>>(args...)`, with PDL where `pdl_enabled`.
template <typename... Params, typename... Args>
cudaError_t launch_dependent(void (*kernel)(Params...), dim3 grid, dim3 block, size_t shared, cudaStream_t stream,
                             Args&&... args) {
  int device = 0;
  if (cudaGetDevice(&device) != cudaSuccess) return cudaGetLastError();
  cudaLaunchAttribute attr{};
  attr.id = cudaLaunchAttributeProgrammaticStreamSerialization;
  attr.val.programmaticStreamSerializationAllowed = 1;
  cudaLaunchConfig_t cfg{};
  cfg.gridDim = grid;
  cfg.blockDim = block;
  cfg.dynamicSmemBytes = shared;
  cfg.stream = stream;
  const bool pdl = pdl_enabled(device);
  cfg.attrs = pdl ? &attr : nullptr;
  cfg.numAttrs = pdl ? 1 : 0;
  return cudaLaunchKernelEx(&cfg, kernel, std::forward<Args>(args)...);
}

}  // namespace pwm_fused
